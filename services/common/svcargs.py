"""Flags and start-up shared by every service command (written once, like zenoh-python's examples/common).

A service that can serve several cameras from one process (compensate, store, detect: the central side of many
bridges) takes ``add_service_arguments(p, multi=True)``: any number of site files and ``--sites DIR`` (every
``*.toml`` in it), loaded by :func:`load_sites_or_exit` and served by one :class:`Service` of
:func:`make_service` (one session, one worker, a token, health record and events per camera).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from bridgecam.common.runtime import Service
from bridgecam.common.zconfig import add_zenoh_args, zenoh_config
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.site import SiteConfig, SiteConfigError, load_site

log = logging.getLogger(__name__)

EXIT_CONFIG = 2


def add_service_arguments(p: argparse.ArgumentParser, *, multi: bool = False) -> None:
    if multi:
        p.add_argument(
            "site",
            nargs="*",
            help="site configuration(s) (TOML): one per camera served by this process",
        )
        p.add_argument(
            "--sites",
            default=None,
            metavar="DIR",
            help="serve every camera of DIR/*.toml too (one process for many cameras)",
        )
    else:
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


def site_paths(args: argparse.Namespace) -> list[str]:
    """The site files of a ``multi`` command line: the ones named, then ``--sites DIR``'s ``*.toml`` (sorted);
    a file named twice (also in the folder) counts once."""
    named = [args.site] if isinstance(args.site, str) else list(args.site or [])
    if getattr(args, "sites", None):
        named += [str(p) for p in sorted(Path(args.sites).glob("*.toml"))]
    out: dict[Path, str] = {}
    for path in named:
        out.setdefault(Path(path).resolve(), path)
    return list(out.values())


def load_sites_or_exit(args: argparse.Namespace) -> list[SiteConfig] | None:
    """Every site of the command line (:func:`site_paths`); None (the reason printed) when one does not load,
    when none is given, or when two name the same bridge and camera."""
    paths = site_paths(args)
    if not paths:
        print("error: no site configuration given (SITE ... or --sites DIR)", file=sys.stderr)
        return None
    sites: list[SiteConfig] = []
    seen: dict[tuple[str, str], str] = {}
    for path in paths:
        site = load_site_or_exit(path)
        if site is None:
            return None
        ident = (site.bridge, site.camera.id)
        if ident in seen:
            print(f"error: {path} and {seen[ident]} are both bridge {ident[0]!r} camera {ident[1]!r}", file=sys.stderr)
            return None
        seen[ident] = path
        sites.append(site)
    return sites


def make_service(name: str, site: SiteConfig | Sequence[SiteConfig], args: argparse.Namespace) -> Service:
    sites = [site] if isinstance(site, SiteConfig) else list(site)
    return Service(
        name,
        [Keys(s.bridge, s.camera.id) for s in sites],
        zenoh_config(args),
        instance=args.instance,
        health_period_s=args.health_period_s,
        announce_on_run=True,  # ready = subscribed: the token comes when the service starts running
    )
