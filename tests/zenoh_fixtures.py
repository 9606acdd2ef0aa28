"""Reusable Zenoh test fixtures: a real router in a subprocess on a free loopback port, client configs.

Use from a test module (tests/ is on ``sys.path`` under pytest's default import mode)::

    from zenoh_fixtures import client_config

    pytest_plugins = ["zenoh_fixtures"]  # registers the ``router`` and ``router_endpoint`` fixtures

    def test_x(router_endpoint: str) -> None:
        with zenoh.open(client_config(router_endpoint)) as session: ...

Nothing here uses multicast scouting, so concurrent test runs on one machine never see each other.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from bridgecam.app.supervisor import spawn, terminate
from bridgecam.common.net import free_port
from bridgecam.common.runtime import Service
from bridgecam.common.zconfig import zenoh_config

REPO = Path(__file__).resolve().parents[1]


def wait_for_port(port: int, proc: subprocess.Popen[bytes] | None = None) -> None:
    """Wait until something accepts TCP connections on 127.0.0.1:``port`` — as long as it takes, but not
    after ``proc`` (the process that should listen) has exited. No deadline (DESIGN.md rule 14): a hung start
    is caught by the test's own pytest timeout."""
    while True:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"router exited with {proc.returncode} before listening")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.05)


def wait_until(pred: Callable[[], bool], timeout_s: float = 120.0, step_s: float = 0.02) -> bool:
    """Poll ``pred`` until it holds (returns True) or ``timeout_s`` passes (returns its last value).

    The timeout is a hang guard for a test that would otherwise never end, not a readiness deadline: it is
    generous enough for a fully loaded machine, and tests assert on the condition, never on the time taken.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


def start_cli(name: str, *args: str, logs: Path) -> subprocess.Popen[bytes]:
    """``bridgecam NAME ARGS...`` as a real process, its output appended to ``logs/NAME.log``."""
    with open(logs / f"{name}.log", "ab") as f:
        return spawn(
            [sys.executable, "-m", "bridgecam.common.cli", name, *args],
            stdout=f,
            stderr=subprocess.STDOUT,
            env=subprocess_env(),
        )


def client_config(endpoint: str, **flags: object) -> zenoh.Config:
    """A client config connecting to ``endpoint`` with the bridgecam defaults (no scouting, SHM on)."""
    return zenoh_config({"connect": [endpoint], **flags}, env={})


def subprocess_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BRIDGECAM_ZENOH")}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


class RouterProcess:
    """``python -m bridgecam.common.router`` on a fixed loopback port; can be restarted."""

    def __init__(self, port: int | None = None) -> None:
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> RouterProcess:
        """Start the router and wait until it listens (no deadline; fails if the process exits)."""
        self.proc = spawn(
            [
                sys.executable,
                "-m",
                "bridgecam.common.router",
                "--listen",
                self.endpoint,
                "--log-level",
                "WARNING",
            ],
            env=subprocess_env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            wait_for_port(self.port, self.proc)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self, timeout_s: float = 15.0) -> int | None:
        if self.proc is None:
            return None
        proc, self.proc = self.proc, None
        code = terminate(proc, timeout_s, "router")
        if proc.stderr is not None:
            proc.stderr.close()
        return code

    def kill(self) -> None:
        """SIGKILL the router (a crash)."""
        if self.proc is not None:
            proc, self.proc = self.proc, None
            proc.kill()
            proc.wait()
            if proc.stderr is not None:
                proc.stderr.close()

    def restart(self) -> None:
        self.stop()
        self.start()


@pytest.fixture
def router() -> Iterator[RouterProcess]:
    """A running router process (stopped at teardown)."""
    r = RouterProcess().start()
    try:
        yield r
    finally:
        r.stop()


@pytest.fixture
def router_endpoint(router: RouterProcess) -> str:
    """The endpoint (``tcp/127.0.0.1:<port>``) of a running router."""
    return router.endpoint


@contextmanager
def running(svc: Service) -> Iterator[None]:
    """``svc.run`` on a thread for the block; then stop it, join the thread and close the service."""
    t = threading.Thread(target=svc.run, daemon=True)
    t.start()
    try:
        yield
    finally:
        svc.stop()
        t.join(30)
        svc.close()
