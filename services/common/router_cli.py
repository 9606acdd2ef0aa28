"""``bridgecam router``: a Zenoh router (mode router) that joins services and sites; configs in ``deploy/router``."""

from __future__ import annotations

import argparse
import sys

from bridgecam.common.router import run_router
from bridgecam.common.zconfig import add_zenoh_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_args(p)


def run(args: argparse.Namespace) -> int:
    if args.mode not in (None, "router"):
        print("error: the router runs in mode router", file=sys.stderr)
        return 2
    return run_router(
        args.listen,
        args.connect,
        args.zenoh_config,
        cfg=args.cfg,
        multicast_scouting=args.multicast_scouting,
        shm=args.shm,
    )
