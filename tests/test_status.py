"""`bridgecam status` with real processes: a router and two services on two bridges show up with their health;
one killed with SIGKILL shows as down within seconds (waited for, not slept); the one-shot table and the pure
board."""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from notify_servers import wait_until
from zenoh_fixtures import REPO, subprocess_env

from bridgecam.common.status import StatusBoard, render_table
from bridgecam.schemas.messages import Event

pytest_plugins = ["zenoh_fixtures"]
S = 1_000_000_000


def _service(endpoint: str, bridge: str, instance: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [
            sys.executable,
            str(REPO / "tests" / "example_service.py"),
            "--connect",
            endpoint,
            "--bridge",
            bridge,
            "--instance",
            instance,
            "--health-period-s",
            "0.3",
        ],
        env=subprocess_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


class JsonLines:
    """The documents a `bridgecam status --watch --json` process prints, read on a thread."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.q: queue.Queue[dict[str, Any]] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.last: dict[str, Any] = {}

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.strip():
                self.q.put(json.loads(line))

    def until(self, cond: Any, timeout_s: float = 60.0) -> dict[str, Any]:
        def check() -> bool:
            while not self.q.empty():
                self.last = self.q.get_nowait()
                if cond(self.last):
                    return True
            return False

        wait_until(check, timeout_s, "a status document")
        return self.last


def _state(doc: dict[str, Any], instance: str) -> str | None:
    return next((s["state"] for s in doc["services"] if s["instance"] == instance), None)


@pytest.fixture
def services(router_endpoint: str) -> Iterator[dict[str, subprocess.Popen[bytes]]]:
    procs = {"ex-a": _service(router_endpoint, "b01", "ex-a"), "ex-b": _service(router_endpoint, "b02", "ex-b")}
    try:
        yield procs
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            p.wait(30)


def test_status_shows_live_services_and_a_killed_one_as_down(
    router_endpoint: str, services: dict[str, subprocess.Popen[bytes]]
) -> None:
    watch = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bridgecam.common.cli",
            "status",
            "--connect",
            router_endpoint,
            "--watch",
            "--json",
            "--interval-s",
            "0.2",
            "--wait-s",
            "0",
        ],
        env=subprocess_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        # SIGINT to its default in the child: a test run from a shell's background job inherits it ignored, and
        # then Ctrl-C (below) would not stop `status --watch`
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        docs = JsonLines(watch)
        doc = docs.until(
            lambda d: (
                _state(d, "ex-a") == "up"
                and _state(d, "ex-b") == "up"
                and all(s["uptime_s"] is not None for s in d["services"] if s["service"] == "example")
            )
        )
        row = next(s for s in doc["services"] if s["instance"] == "ex-a")
        assert (row["bridge"], row["camera"], row["service"]) == ("b01", "cam0", "example")
        assert row["gaps"] == 0 and row["rejects"] == 0 and row["queue_depth"] == 0
        assert {(c["bridge"], c["state"]) for c in doc["cameras"]} == {("b01", "up"), ("b02", "up")}
        services["ex-a"].send_signal(signal.SIGKILL)  # no clean shutdown: the token goes with the session
        services["ex-a"].wait(10)
        doc = docs.until(lambda d: _state(d, "ex-a") == "down", timeout_s=30.0)
        assert _state(doc, "ex-b") == "up"
        assert {(c["bridge"], c["state"]) for c in doc["cameras"]} == {("b01", "down"), ("b02", "up")}
    finally:
        watch.send_signal(signal.SIGINT)
        watch.wait(30)
    table = subprocess.run(
        [sys.executable, "-m", "bridgecam.common.cli", "status", "--connect", router_endpoint, "--bridge", "b02"],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert table.returncode == 0, table.stderr
    assert "b02/cam0: up" in table.stdout and "ex-b" in table.stdout and "b01" not in table.stdout


def test_the_board_computes_rates_staleness_and_the_last_alarm() -> None:
    board = StatusBoard(stale_s=5.0)
    key = "bridgecam/b01/cam0/@live/detect/d0"
    board.token(key, True, now_ns=0)
    h = {
        "bridge": "b01",
        "camera": "cam0",
        "service": "detect",
        "instance": "d0",
        "t_ns": 10 * S,
        "uptime_s": 10.0,
        "received": 600,
        "published": 590,
        "gaps": 2,
        "rejected": 1,
        "queue_dropped": 0,
        "queue_depth": 3,
        "latency_p50_ms": 4.0,
        "latency_p95_ms": 9.5,
        "extra": {"errors": 0},
    }
    board.health(h, now_ns=10 * S)
    row = board.snapshot(now_ns=10 * S)["services"][0]
    assert row["in_per_s"] == pytest.approx(60.0) and row["state"] == "up"  # the average until a second record
    board.health({**h, "t_ns": 12 * S, "received": 720, "published": 700}, now_ns=12 * S)
    board.event("b01", "cam0", Event("alarm_rate", "T3", "rate 500 mm/s exceeds 400", "alarm", 1, 11 * S))
    board.event("b01", "cam0", Event("target_lost", "T2", "lost", "warning", 2, 11 * S))
    snap = board.snapshot(now_ns=13 * S)
    row = snap["services"][0]
    assert row["in_per_s"] == pytest.approx(60.0) and row["out_per_s"] == pytest.approx(55.0)
    assert (row["gaps"], row["rejects"], row["queue_depth"], row["lag_p95_ms"]) == (2, 1, 3, 9.5)
    assert snap["cameras"][0]["last_alarm"]["kind"] == "alarm_rate"
    assert board.snapshot(now_ns=30 * S)["services"][0]["state"] == "stale"  # token there, health too old
    board.token(key, False, now_ns=31 * S)
    snap = board.snapshot(now_ns=32 * S)
    assert snap["services"][0]["state"] == "down" and snap["cameras"][0]["state"] == "down"
    text = render_table(snap)
    assert "b01/cam0: down" in text and "detect" in text and "alarm_rate T3" in text
    board.token("not/a/bridgecam/key", True)  # ignored, not a crash
    assert render_table(StatusBoard().snapshot()) == "no bridgecam service is live\n"


def test_help_of_the_new_commands(tmp_path: Path) -> None:
    for cmd in ("status", "notify", "report"):
        p = subprocess.run(
            [sys.executable, "-m", "bridgecam.common.cli", cmd, "--help"],
            env=subprocess_env(),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert p.returncode == 0 and "usage: bridgecam" in p.stdout, (cmd, p.stderr)
