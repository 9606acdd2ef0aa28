"""``bridgecam`` command line: one subcommand per service, plus demo, run, router, process, sim and query."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Callable, Sequence

# (module, description). Each module has ``add_arguments(parser)`` and ``run(args) -> int``.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("bridgecam.demo", "run the whole system on the synthetic bridge model, then print accuracy"),
    "run": ("bridgecam.services.supervisor", "run all services of a site as supervised processes"),
    "capture": ("bridgecam.services.capture.service", "capture service: publish frames or regions of interest"),
    "detect": ("bridgecam.services.detect.service", "detect service: find, track and localise target corners"),
    "compensate": ("bridgecam.services.compensate.service", "compensate service: corrected displacements + events"),
    "store": ("bridgecam.services.store.service", "store service: journal, Parquet files, history queries"),
    "view": ("bridgecam.services.view.service", "view service: live rerun view (viewer, gRPC, web or .rrd)"),
    "router": ("bridgecam.services.common.router_cli", "a Zenoh router (joins sites and services)"),
    "process": ("bridgecam.process", "offline: detect + compensate recorded frames, write Parquet"),
    "sim": ("bridgecam.sim.export", "render a synthetic scenario to PNG frames + truth + site config"),
    "query": ("bridgecam.services.store.query_cli", "history from the store (over Zenoh or from the files)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bridgecam",
        description="Multi-point bridge displacement monitoring with one Scheimpflug camera.",
    )
    parser.add_argument("--log-level", default=os.environ.get("BRIDGECAM_LOG", "INFO"), help="DEBUG, INFO, WARNING")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod = importlib.import_module(module)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    run: Callable[[argparse.Namespace], int] = args._run
    try:
        return int(run(args) or 0)
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
