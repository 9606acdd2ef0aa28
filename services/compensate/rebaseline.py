"""``bridgecam rebaseline``: ask the running compensate of one camera to take a new datum (the only way the zero moves).

    bridgecam rebaseline --bridge b01 --camera cam0 [--unit U1] --connect tcp/ROUTER:7447

Waits for compensate's liveliness token, sends a query to ``bridgecam/<bridge>/<camera>/compensate/rebaseline``
and prints the answer (the units asked and how many frames the new datum averages). compensate logs the request
(event ``rebaseline_requested``), keeps the records on the old datum until the new one is averaged, then emits a
``rebaseline`` event carrying the old and the new datum and rewrites its state file.
Exit status: 0 accepted, 1 refused (unknown unit) or no answer within ``--timeout-s``.
"""

from __future__ import annotations

import argparse
import getpass
import logging
import sys
import time

import zenoh

from bridgecam.common.zconfig import ZenohConfigError, add_zenoh_args, zenoh_config
from bridgecam.compensate.service import rebaseline_key
from bridgecam.schemas.keys import Keys

log = logging.getLogger("bridgecam.compensate.rebaseline")

EXIT_REFUSED = 1


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bridge", required=True, help="bridge id (the site's `bridge`)")
    p.add_argument("--camera", required=True, help="camera id (the site's `camera.id`)")
    p.add_argument("--unit", action="append", default=None, help="unit to re-baseline (repeatable; default all)")
    p.add_argument("--by", default=None, help="who asks (logged with the request; default the user name)")
    p.add_argument("--timeout-s", type=float, default=30.0, help="give up when compensate has not answered by then")
    add_zenoh_args(p)


def _user() -> str:
    try:
        return getpass.getuser()
    except Exception:
        return ""


def run(args: argparse.Namespace) -> int:
    try:
        keys = Keys(args.bridge, args.camera)
        conf = zenoh_config(args)
    except (ValueError, ZenohConfigError) as exc:
        print(f"bridgecam rebaseline: {exc}", file=sys.stderr)
        return 2
    by = "".join(c for c in str(args.by if args.by is not None else _user()) if c.isalnum() or c in "._-@")
    units = ",".join(args.unit or [])
    if any(not u or any(c in u for c in ";=,?") for u in args.unit or []):
        print("bridgecam rebaseline: a unit id may not contain ';', '=', ',' or '?'", file=sys.stderr)
        return 2
    selector = f"{rebaseline_key(keys)}?by={by}" + (f";unit={units}" if units else "")
    deadline = time.monotonic() + args.timeout_s
    with zenoh.open(conf) as session:
        while not list(session.liveliness().get(keys.live("compensate"), timeout=1.0)):
            if time.monotonic() > deadline:
                print(f"bridgecam rebaseline: no compensate service of {keys.base} is running", file=sys.stderr)
                return EXIT_REFUSED
            time.sleep(0.2)
        while time.monotonic() < deadline:
            for reply in session.get(selector, timeout=10.0):
                if reply.ok is not None:
                    text = reply.ok.payload.to_string()
                    log.info("rebaseline of %s accepted: %s", keys.base, text)
                    print(text)
                    return 0
                print(f"bridgecam rebaseline: refused: {reply.err.payload.to_string()}", file=sys.stderr)
                return EXIT_REFUSED
            time.sleep(0.2)
    print("bridgecam rebaseline: compensate did not answer", file=sys.stderr)
    return EXIT_REFUSED
