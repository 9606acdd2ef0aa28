"""Process supervision: start services as separate OS processes, restart a crashed one, stop all cleanly.

Pure process management (no Zenoh): :class:`Supervisor` calls ``on_event(kind, subject, message)`` for every
start, crash and restart so the caller can log it and publish it as an ``events`` record.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

EventFn = Callable[[str, str, str], None]


@dataclass
class ServiceSpec:
    name: str
    argv: list[str]  # full command line
    restart: bool = True
    stop_order: int = 0  # lower stops first (capture before detect before compensate before store)
    log_path: Path | None = None


@dataclass
class _Running:
    spec: ServiceSpec
    proc: subprocess.Popen[bytes]
    started: float
    restarts: int = 0
    backoff_s: float = 0.5
    log_file: object | None = None


@dataclass
class Supervisor:
    specs: Sequence[ServiceSpec]
    on_event: EventFn = lambda kind, subject, message: None
    max_restarts: int = 5
    env: dict[str, str] = field(default_factory=dict)
    _running: dict[str, _Running] = field(default_factory=dict)
    _stopping: bool = False

    def _spawn(self, spec: ServiceSpec) -> subprocess.Popen[bytes]:
        env = dict(os.environ)
        env.update(self.env)
        out = open(spec.log_path, "ab") if spec.log_path else None
        proc = subprocess.Popen(spec.argv, env=env, stdout=out or None, stderr=subprocess.STDOUT if out else None)
        return proc

    def start(self) -> None:
        for spec in self.specs:
            proc = self._spawn(spec)
            self._running[spec.name] = _Running(spec, proc, time.monotonic())
            log.info("started %s (pid %d)", spec.name, proc.pid)
            self.on_event("service_started", spec.name, f"pid {proc.pid}")

    def poll(self) -> None:
        """Check every child once; restart a crashed one (with backoff) unless we are stopping."""
        for name, r in list(self._running.items()):
            code = r.proc.poll()
            if code is None or self._stopping:
                continue
            if code == 0 or not r.spec.restart:
                log.info("%s exited with code %d", name, code)
                self.on_event("service_exited", name, f"exit code {code}")
                del self._running[name]
                continue
            if r.restarts >= self.max_restarts:
                log.error("%s crashed %d times; giving up", name, r.restarts + 1)
                self.on_event("service_failed", name, f"exit code {code}; {r.restarts} restarts, giving up")
                del self._running[name]
                continue
            time.sleep(r.backoff_s)
            proc = self._spawn(r.spec)
            log.warning("%s crashed (exit code %d); restarted as pid %d", name, code, proc.pid)
            self.on_event("service_restarted", name, f"crashed with exit code {code}; restarted as pid {proc.pid}")
            self._running[name] = _Running(r.spec, proc, time.monotonic(), r.restarts + 1, min(r.backoff_s * 2, 10.0))

    def alive(self) -> list[str]:
        return [n for n, r in self._running.items() if r.proc.poll() is None]

    def pid(self, name: str) -> int | None:
        r = self._running.get(name)
        return r.proc.pid if r else None

    def wait_exit(self, name: str, timeout_s: float) -> int | None:
        r = self._running.get(name)
        if r is None:
            return None
        try:
            return r.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout_s: float = 15.0, names: Sequence[str] | None = None) -> dict[str, int | None]:
        """SIGTERM in stop order, wait for each to flush and exit; SIGKILL what does not."""
        self._stopping = True
        codes: dict[str, int | None] = {}
        order = sorted(self._running.values(), key=lambda r: r.spec.stop_order)
        for r in order:
            if names is not None and r.spec.name not in names:
                continue
            if r.proc.poll() is None:
                r.proc.send_signal(signal.SIGTERM)
            try:
                codes[r.spec.name] = r.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                log.error("%s did not stop within %.0f s; killing it", r.spec.name, timeout_s)
                r.proc.kill()
                codes[r.spec.name] = r.proc.wait(timeout=5)
            self._running.pop(r.spec.name, None)
        if names is not None:
            self._stopping = False
        return codes


def bridgecam_argv(*args: str) -> list[str]:
    """Command line that runs ``bridgecam ARGS`` with this interpreter (works without the console script)."""
    return [sys.executable, "-m", "bridgecam.common.cli", *args]
