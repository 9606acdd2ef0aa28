"""``bridgecam acl INVENTORY.toml``: the router's access control for N bridges, generated from an inventory.

Without options it prints the ``access_control`` section. ``--update CONFIG.json5`` (repeatable) rewrites that
section in a router config in place, keeping everything else; the ``lo``/``tcp`` subject for central services
on the router's host is written only into configs that listen on ``tcp/``. ``--check`` changes nothing and
exits 1 when a config differs from what the inventory generates.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import zenoh

from bridgecam.common.acl import Inventory, InventoryError, access_control, load_inventory, render, update_config_text


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inventory", help="network inventory (TOML; see bridgecam.common.acl, deploy/inventory.toml)")
    p.add_argument("--output", "-o", default=None, help="write the section here (default stdout)")
    p.add_argument(
        "--update", action="append", default=[], metavar="CONFIG", help="rewrite CONFIG's access_control section"
    )
    p.add_argument("--check", action="store_true", help="with --update: change nothing, exit 1 on a difference")


def listens_on_tcp(config_text: str) -> bool:
    """Whether a router config has a ``tcp/`` listener (then local services may be central by interface)."""
    conf = zenoh.Config.from_json5(config_text)
    return any(str(e).startswith("tcp/") for e in json.loads(conf.get_json("listen/endpoints")))


def updated(path: Path, inv: Inventory) -> tuple[str, str]:
    """The config's text now and with the generated section."""
    text = path.read_text()
    loopback = inv.central_loopback and listens_on_tcp(text)
    return text, update_config_text(text, access_control(inv, loopback))


def run(args: argparse.Namespace) -> int:
    try:
        inv = load_inventory(args.inventory)
        if not args.update:
            text = render(inv)
            if args.output:
                Path(args.output).write_text(text + "\n")
            else:
                sys.stdout.write(text + "\n")
            return 0
        stale = []
        for name in args.update:
            old, new = updated(Path(name), inv)
            zenoh.Config.from_json5(new)  # the router must accept what is written
            if old != new:
                stale.append(name)
                if not args.check:
                    Path(name).write_text(new)
    except (InventoryError, OSError, zenoh.ZError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for name in stale:
        print(f"{name}: {'differs from the inventory' if args.check else 'access_control rewritten'}", file=sys.stderr)
    return 1 if args.check and stale else 0
