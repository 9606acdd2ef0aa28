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
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from bridgecam.common.net import free_port
from bridgecam.common.zconfig import zenoh_config

REPO = Path(__file__).resolve().parents[1]


def wait_for_port(port: int, timeout_s: float = 10.0, proc: subprocess.Popen[bytes] | None = None) -> None:
    """Wait until something accepts TCP connections on 127.0.0.1:``port``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"router exited with {proc.returncode} before listening")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout_s} s")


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

    def start(self, timeout_s: float = 10.0) -> RouterProcess:
        self.proc = subprocess.Popen(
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
        wait_for_port(self.port, timeout_s, self.proc)
        return self

    def stop(self, timeout_s: float = 5.0) -> int | None:
        if self.proc is None:
            return None
        proc, self.proc = self.proc, None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout_s)
        if proc.stderr is not None:
            proc.stderr.close()
        return proc.returncode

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
