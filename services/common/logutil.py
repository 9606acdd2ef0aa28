"""Logging set-up, rate-limited reporting and instance ids shared by every service."""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from typing import Any

from bridgecam.schemas.keys import ID_PATTERN

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------- logging


def setup_logging(level: int | str = "INFO", service: str | None = None) -> None:
    """Configure root logging once for a service process: ``time level service logger: message``."""
    name = f" {service}" if service else ""
    logging.basicConfig(
        level=level if isinstance(level, int) else getattr(logging, str(level).upper(), logging.INFO),
        format=f"%(asctime)s %(levelname)s{name} %(name)s: %(message)s",
        force=True,
    )
    logging.getLogger("zenoh").setLevel(logging.WARNING)


class RateLimiter:
    """Allows one action per ``period_s`` and key; reports how many were suppressed in between."""

    def __init__(self, period_s: float = 5.0) -> None:
        self.period_s = period_s
        self._last: dict[Any, float] = {}
        self._suppressed: dict[Any, int] = {}
        self._lock = threading.Lock()

    def allow(self, key: Any, now: float | None = None) -> tuple[bool, int]:
        now = time.monotonic() if now is None else now
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return False, 0
            self._last[key] = now
            return True, self._suppressed.pop(key, 0)


def default_instance() -> str:
    """``<host>-<pid>`` reduced to a valid id chunk."""
    host = "".join(c if c.isalnum() or c in "_.-" else "-" for c in socket.gethostname()).strip("-.") or "host"
    inst = f"{host[:50]}-{os.getpid()}"
    return inst if ID_PATTERN.match(inst) else f"i-{os.getpid()}"
