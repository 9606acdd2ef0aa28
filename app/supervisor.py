"""Process supervision: start services as separate OS processes, restart a crashed one, stop all cleanly.

Pure process management (no Zenoh): :class:`Supervisor` calls ``on_event(kind, subject, message)`` for every
start, crash and restart so the caller can log it and publish it as an ``events`` record.

No orphans: every child runs in its own process group and, on Linux, with ``PR_SET_PDEATHSIG`` = SIGKILL, so it
dies with its parent even when the parent is SIGKILLed; :meth:`Supervisor.stop` stops each child (SIGTERM, then
SIGKILL of its whole group). Callers stop the supervisor in a ``finally`` (or use it as a context manager).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

EventFn = Callable[[str, str, str], None]

_PR_SET_PDEATHSIG = 1
_LIBC = ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None


def die_with_parent_preexec() -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the child get SIGKILL when this process dies (Linux; None elsewhere).

    The death signal follows the *thread* that forked the child, so spawn from a long-lived thread (the main
    thread here). A parent that died between fork and ``prctl`` is caught by comparing the parent pid.
    """
    if _LIBC is None:
        return None
    parent = os.getpid()
    libc = _LIBC

    def preexec() -> None:
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != parent:
            os._exit(1)

    return preexec


def spawn(argv: Sequence[str], **kwargs: object) -> subprocess.Popen[bytes]:
    """``subprocess.Popen`` in a new process group that dies with this process (see the module docstring)."""
    return subprocess.Popen(list(argv), process_group=0, preexec_fn=die_with_parent_preexec(), **kwargs)  # type: ignore[call-overload]


def terminate(proc: subprocess.Popen[bytes], timeout_s: float = 15.0, name: str = "") -> int:
    """SIGTERM ``proc``, wait up to ``timeout_s``, then SIGKILL its process group; returns the exit code."""
    if proc.poll() is None:
        try:
            proc.send_signal(signal.SIGTERM)
        except ProcessLookupError:
            pass
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        log.error("%s did not stop within %.0f s; killing it", name or proc.pid, timeout_s)
    _kill_group(proc)
    return proc.wait()


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM raises KeyboardInterrupt (like SIGINT), so ``finally`` clauses stop children.

    A no-op off the main thread. (A :class:`~bridgecam.common.runtime.Service` run loop installs its own
    handlers while it runs: there a signal ends the loop normally, and the caller's clean-up follows.)
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def wait_listening(endpoint: str, proc: subprocess.Popen[bytes] | None = None) -> None:
    """Wait until something accepts TCP connections at ``endpoint`` (``tcp/HOST:PORT`` or ``tls/HOST:PORT``)
    — as long as it takes (no deadline, DESIGN.md rule 14), but raise once ``proc`` (the process that should
    listen) has exited."""
    import socket

    _, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    host = host.strip("[]")
    host = {"": "127.0.0.1", "0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host)
    while True:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the process that should listen on {endpoint} exited with {proc.returncode}")
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return
        except OSError:
            time.sleep(0.05)


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        try:
            proc.kill()
        except ProcessLookupError:
            pass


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
    _failed: list[str] = field(default_factory=list)

    def _spawn(self, spec: ServiceSpec) -> subprocess.Popen[bytes]:
        env = dict(os.environ)
        env.update(self.env)
        out = open(spec.log_path, "ab") if spec.log_path else None
        try:
            return spawn(spec.argv, env=env, stdout=out or None, stderr=subprocess.STDOUT if out else None)
        finally:
            if out is not None:
                out.close()  # the child holds its own descriptor

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Start every spec; if one cannot be started, stop the ones already running and re-raise."""
        try:
            for spec in self.specs:
                proc = self._spawn(spec)
                self._running[spec.name] = _Running(spec, proc, time.monotonic())
                log.info("started %s (pid %d)", spec.name, proc.pid)
                self.on_event("service_started", spec.name, f"pid {proc.pid}")
        except BaseException:
            self.stop(timeout_s=5.0)
            raise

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
                self._failed.append(name)
                del self._running[name]
                continue
            time.sleep(r.backoff_s)
            proc = self._spawn(r.spec)
            log.warning("%s crashed (exit code %d); restarted as pid %d", name, code, proc.pid)
            self.on_event("service_restarted", name, f"crashed with exit code {code}; restarted as pid {proc.pid}")
            self._running[name] = _Running(r.spec, proc, time.monotonic(), r.restarts + 1, min(r.backoff_s * 2, 10.0))

    def failed(self) -> list[str]:
        """Services that crashed more than ``max_restarts`` times (no longer restarted)."""
        return list(self._failed)

    def alive(self) -> list[str]:
        return [n for n, r in self._running.items() if r.proc.poll() is None]

    def proc(self, name: str) -> subprocess.Popen[bytes] | None:
        r = self._running.get(name)
        return r.proc if r else None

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

    def stop(self, timeout_s: float = 60.0, names: Sequence[str] | None = None) -> dict[str, int | None]:
        """SIGTERM in stop order, wait for each to flush and exit; SIGKILL what does not."""
        self._stopping = True
        codes: dict[str, int | None] = {}
        order = sorted(self._running.values(), key=lambda r: r.spec.stop_order)
        for r in order:
            if names is not None and r.spec.name not in names:
                continue
            codes[r.spec.name] = terminate(r.proc, timeout_s, r.spec.name)
            self._running.pop(r.spec.name, None)
        if names is not None:
            self._stopping = False
        return codes


def bridgecam_argv(*args: str) -> list[str]:
    """Command line that runs ``bridgecam ARGS`` with this interpreter (works without the console script)."""
    return [sys.executable, "-m", "bridgecam.common.cli", *args]
