"""Zenoh connection flags, written once for every service and the router (STYLE.md, zenoh-python examples).

Resolution order (later wins): a JSON5 file (``--config`` or ``$BRIDGECAM_ZENOH_CONFIG``), the bridgecam
defaults (applied only when no file is given), environment variables, command-line flags, then each
``--cfg KEY:VALUE``.

bridgecam defaults, chosen for services on a shared machine:

- mode ``client`` when a connect endpoint is given, else ``peer``;
- multicast scouting **off**, so tests and unrelated deployments never discover each other;
- shared memory **on** (implicit SHM for large messages between co-located processes, DESIGN.md rule 5), for
  messages of :data:`SHM_MIN_BYTES` and more (frames, not records).

Always (also over a config file; ``--cfg`` can still override): wait for the endpoints to connect as long as it
takes, with Zenoh's own retry — ``connect/timeout_ms = -1``, ``connect/exit_on_failure = false``, retry period
capped at :data:`RETRY_MAX_MS` — so no client races its router's start-up (DESIGN.md rule 14).

Environment variables: ``BRIDGECAM_ZENOH_CONFIG`` (file), ``BRIDGECAM_ZENOH_MODE``,
``BRIDGECAM_ZENOH_CONNECT`` and ``BRIDGECAM_ZENOH_LISTEN`` (comma-separated endpoints); flags override them.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import zenoh

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")
ENV_CONFIG = "BRIDGECAM_ZENOH_CONFIG"
ENV_MODE = "BRIDGECAM_ZENOH_MODE"
ENV_CONNECT = "BRIDGECAM_ZENOH_CONNECT"
ENV_LISTEN = "BRIDGECAM_ZENOH_LISTEN"
RETRY_MAX_MS = 1000  # longest pause between two connection attempts


class ZenohConfigError(ValueError):
    """Invalid connection settings; the message names the flag or variable and why."""


def add_zenoh_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the shared Zenoh connection flags to ``parser`` (in an argument group) and return it."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=MODES, default=None, help="zenoh mode (default: client with --connect, else peer)")
    g.add_argument(
        "--connect",
        "-e",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen", "-l", action="append", default=None, metavar="ENDPOINT", help="endpoint to listen on (repeatable)"
    )
    g.add_argument("--config", dest="zenoh_config", default=None, metavar="FILE", help="zenoh JSON5 configuration file")
    g.add_argument(
        "--cfg",
        action="append",
        default=None,
        metavar="KEY:VALUE",
        help="set one zenoh config key to a JSON5 value, e.g. 'transport/link/tx/queue/size/data:4' "
        "(repeatable; applied last)",
    )
    g.add_argument(
        "--multicast-scouting",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="UDP multicast scouting (default: off)",
    )
    g.add_argument(
        "--shm",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="shared-memory transport between co-located processes (default: on)",
    )
    return parser


def _get(args: argparse.Namespace | Mapping[str, Any] | None, name: str) -> Any:
    if args is None:
        return None
    if isinstance(args, Mapping):
        return args.get(name)
    return getattr(args, name, None)


def _split_env(value: str | None) -> list[str] | None:
    if not value:
        return None
    return [v.strip() for v in value.split(",") if v.strip()]


BLOCK_WAIT_US = 300_000_000
"""How long a BLOCK send may wait for the link before zenoh closes it, µs (zenoh's default: 5 s)."""


SHM_MIN_BYTES = 512 * 1024
"""Smallest message sent through implicit shared memory (zenoh's default: 3 KiB). Frames (MBs) use it; records do
not: a record can wait minutes in a cache, a FIFO and a busy consumer's inbox, and corner messages that waited
4.7 min for a CPU-starved compensate arrived corrupt out of the 16 MiB SHM pool ("not_arrow", 155 in a row,
tests/test_datum_restart.py under two CPU burners); a copy of a few KB costs nothing beside that."""


QUERY_TIMEOUT_MS = 600_000
"""Default timeout of the session's queries, ms (zenoh's default: 10 s), advanced subscribers' history included.
A restarted consumer's history query is answered at the pace the consumer handles the replies (they share its
back-pressured inbox): a thousand samples to a CPU-starved compensate took more than the 60 s this was before,
and the live samples held behind the timed-out query were lost (tests/test_datum_restart.py, two CPU burners)."""


def _insert(conf: zenoh.Config, key: str, value: Any, origin: str) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except Exception as exc:
        raise ZenohConfigError(f"{origin}: cannot set {key!r} to {value!r}: {exc}") from None


def parse_cfg_item(item: str) -> tuple[str, str]:
    """Split ``KEY:VALUE`` (the value is JSON5; the key is the part before the first ':')."""
    key, sep, value = item.partition(":")
    if not sep or not key or not value:
        raise ZenohConfigError(f"--cfg {item!r}: expected KEY:VALUE, e.g. 'scouting/multicast/enabled:false'")
    return key, value


def zenoh_config(
    args: argparse.Namespace | Mapping[str, Any] | None = None, env: Mapping[str, str] | None = None
) -> zenoh.Config:
    """Build the :class:`zenoh.Config` for a service or router.

    Parameters
    ----------
    args : argparse.Namespace or mapping, optional
        Values of the flags of :func:`add_zenoh_args` (a mapping may use the same names: ``mode``,
        ``connect``, ``listen``, ``zenoh_config`` or ``config``, ``cfg``, ``multicast_scouting``, ``shm``).
    env : mapping, optional
        Environment (default ``os.environ``).

    Raises
    ------
    ZenohConfigError
        For an unreadable file, an unknown mode or a bad ``--cfg`` item.
    """
    env = os.environ if env is None else env
    path = _get(args, "zenoh_config") or _get(args, "config") or env.get(ENV_CONFIG)
    if path:
        try:
            conf = zenoh.Config.from_file(str(Path(path)))
        except Exception as exc:
            raise ZenohConfigError(f"zenoh config file {path!r}: {exc}") from None
    else:
        conf = zenoh.Config()

    connect = _get(args, "connect") or _split_env(env.get(ENV_CONNECT))
    listen = _get(args, "listen") or _split_env(env.get(ENV_LISTEN))
    mode = _get(args, "mode") or env.get(ENV_MODE) or None
    if mode is None and not path:
        mode = "client" if connect else "peer"
    if mode is not None:
        if mode not in MODES:
            raise ZenohConfigError(f"zenoh mode {mode!r}: expected one of {MODES}")
        _insert(conf, "mode", mode, "mode")
    if connect:
        _insert(conf, "connect/endpoints", list(connect), "connect")
    if listen:
        _insert(conf, "listen/endpoints", list(listen), "listen")
    _insert(conf, "connect/timeout_ms", -1, "connect retry")
    _insert(conf, "connect/exit_on_failure", False, "connect retry")
    _insert(
        conf,
        "connect/retry",
        {"period_init_ms": 100, "period_max_ms": RETRY_MAX_MS, "period_increase_factor": 2},
        "connect retry",
    )

    # BLOCK (frames, records) pushes back on the producer; zenoh closes a link whose BLOCK send has waited longer
    # than this (default 5 s), losing what was in flight. A consumer that pauses longer (a first JIT compile, a
    # busy machine) must slow the producer, not cut the link: wait up to 5 min (--cfg can change it).
    _insert(conf, "transport/link/tx/queue/congestion_control/block/wait_before_close", BLOCK_WAIT_US, "block wait")
    # an advanced subscriber's history and recovery queries (a restarted store fetching what it missed from a
    # publisher's cache) use the session's default query timeout (zenoh: 10 s); on a busy machine an answer of
    # a thousand samples can take longer, and what a timed-out query missed is lost: wait up to a minute
    _insert(conf, "queries_default_timeout", QUERY_TIMEOUT_MS, "query timeout")

    scouting = _get(args, "multicast_scouting")
    if scouting is None and not path:
        scouting = False
    if scouting is not None:
        _insert(conf, "scouting/multicast/enabled", bool(scouting), "multicast scouting")

    shm = _get(args, "shm")
    if shm is None and not path:
        shm = True
    if shm is not None:
        _insert(conf, "transport/shared_memory/enabled", bool(shm), "shm")
    if shm:
        _insert(
            conf, "transport/shared_memory/transport_optimization/message_size_threshold", SHM_MIN_BYTES, "shm size"
        )

    for item in _get(args, "cfg") or []:
        key, value = parse_cfg_item(item)
        try:
            conf.insert_json5(key, value)
        except Exception as exc:
            raise ZenohConfigError(f"--cfg {item!r}: {exc}") from None
    log.debug("zenoh config: mode=%s connect=%s listen=%s", mode, connect, listen)
    return conf
