"""Flags and start-up shared by every service command (written once, like zenoh-python's examples/common)."""

from __future__ import annotations

import argparse
import logging
import sys

from bridgecam.common.runtime import Service
from bridgecam.common.zconfig import add_zenoh_args, zenoh_config
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.site import SiteConfig, SiteConfigError, load_site

log = logging.getLogger(__name__)

EXIT_CONFIG = 2


def add_service_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("site", help="site configuration (TOML)")
    add_zenoh_args(p)
    p.add_argument("--instance", default=None, help="instance id (default <host>-<pid>)")
    p.add_argument("--health-period-s", type=float, default=2.0, help="period of health records")
    p.add_argument(
        "--profile",
        default=None,
        metavar="PATH",
        help="profile the worker thread (cProfile) and write its statistics (pstats) to PATH at exit",
    )


def load_site_or_exit(path: str) -> SiteConfig | None:
    try:
        return load_site(path)
    except SiteConfigError as exc:
        print(exc, file=sys.stderr)
        return None


def make_service(name: str, site: SiteConfig, args: argparse.Namespace) -> Service:
    return Service(
        name,
        Keys(site.bridge, site.camera.id),
        zenoh_config(args),
        instance=args.instance,
        health_period_s=args.health_period_s,
        announce_on_run=True,  # ready = subscribed: the token comes when the service starts running
    )
