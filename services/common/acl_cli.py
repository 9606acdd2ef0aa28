"""``bridgecam acl INVENTORY.toml``: the router's access control for N bridges, generated from an inventory."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bridgecam.common.acl import InventoryError, load_inventory, render


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inventory", help="network inventory (TOML; see bridgecam.common.acl)")
    p.add_argument("--output", "-o", default=None, help="write here (default stdout)")


def run(args: argparse.Namespace) -> int:
    try:
        text = render(load_inventory(args.inventory))
    except InventoryError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.output:
        Path(args.output).write_text(text + "\n")
    else:
        sys.stdout.write(text + "\n")
    return 0
