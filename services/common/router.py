"""A Zenoh router in a Python process (``bridgecam router``): joins the services of a host or a site.

Production sites may run ``zenohd`` with the configs in ``deploy/`` instead; this one needs nothing but
the ``eclipse-zenoh`` wheel and is what the tests start. Multicast scouting is off unless the config or
flags turn it on (see :mod:`bridgecam.common.zconfig`).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

import zenoh

from bridgecam.common.runtime import setup_logging
from bridgecam.common.zconfig import add_zenoh_args, zenoh_config

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"  # loopback unless told otherwise (issue 10)


def run_router(
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config: str | None = None,
    *,
    cfg: Sequence[str] | None = None,
    multicast_scouting: bool | None = None,
    shm: bool | None = None,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
) -> int:
    """Run a router until SIGINT/SIGTERM (or ``stop`` is set); returns the exit code (0).

    Parameters
    ----------
    listen : endpoints to listen on (default ``tcp/127.0.0.1:7447``, loopback, unless the config file sets them).
    connect : other routers to join (a multi-site tree).
    config : zenoh JSON5 file (TLS, ACL, downsampling ... see ``deploy/``).
    cfg : extra ``KEY:VALUE`` overrides.
    multicast_scouting, shm : None keeps the bridgecam default (off / on) or the config file's value.
    stop, ready : for in-process use: ``ready`` is set once the router is open.
    """
    args: dict[str, Any] = {
        "mode": "router",
        "listen": list(listen) if listen else ([DEFAULT_LISTEN] if not config else None),
        "connect": list(connect) if connect else None,
        "zenoh_config": config,
        "cfg": list(cfg) if cfg else None,
        "multicast_scouting": multicast_scouting,
        "shm": shm,
    }
    conf = zenoh_config(args)
    stop = stop or threading.Event()
    restore: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            restore[sig] = signal.signal(sig, lambda signum, frame: stop.set())
    try:
        with zenoh.open(conf) as session:
            log.info("router %s listening on %s", session.info.zid(), conf.get_json("listen/endpoints"))
            if ready is not None:
                ready.set()
            while not stop.wait(0.2):
                pass
            log.info("router stopping")
    finally:
        for sig_num, handler in restore.items():
            signal.signal(sig_num, handler)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m bridgecam.common.router --listen tcp/127.0.0.1:7447``."""
    parser = argparse.ArgumentParser(prog="bridgecam router", description=__doc__)
    add_zenoh_args(parser)
    parser.add_argument("--log-level", default="INFO")
    ns = parser.parse_args(argv)
    setup_logging(ns.log_level, "router")
    if ns.mode not in (None, "router"):
        parser.error("the router runs in mode router")
    return run_router(
        ns.listen, ns.connect, ns.zenoh_config, cfg=ns.cfg, multicast_scouting=ns.multicast_scouting, shm=ns.shm
    )


if __name__ == "__main__":
    sys.exit(main())
