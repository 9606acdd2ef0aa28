"""The central router of the documented secure topology (``deploy/profiles/central.json5``, its generated ACL)
refuses what a pier or a viewer may not do — run as a real ``bridgecam router`` process with real certificates
(tests/tls_fixtures.py) on loopback (issue 10 §8).

A pier certificate may not put displacements (nor corners, motion), may not send ``bridgecam rebaseline``'s query,
may not serve the ``history`` queryable, and may not put on another bridge's keys; a viewer may not send the
re-baseline query either. Every refusal is checked next to a positive control on the same router (the same
client doing what it may), so a test cannot pass because nothing was routed at all. The wrong CA, the expired
certificate and the unknown user on ``central.json5`` are in tests/test_secure_streams.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from tls_fixtures import make_pki, tls_client_cfg
from zenoh_fixtures import running, subprocess_env, wait_for_port, wait_until

from bridgecam.app.supervisor import spawn, terminate
from bridgecam.common.net import free_port
from bridgecam.common.runtime import Service
from bridgecam.common.status import StatusBoard, StatusMonitor
from bridgecam.common.zconfig import zenoh_config
from bridgecam.schemas import messages as m
from bridgecam.schemas.keys import Keys

pytestmark = pytest.mark.timeout(300)

CENTRAL = Path(__file__).resolve().parent.parent / "deploy" / "profiles" / "central.json5"


@dataclass(frozen=True)
class Central:
    tls: Path  # the PKI
    wan: str  # tls/127.0.0.1:<port>: piers and viewers (mTLS)
    local: str  # tcp/127.0.0.1:<port>: central services on this host


@pytest.fixture(scope="module")
def central(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Central]:
    tls = make_pki(tmp_path_factory.mktemp("pki"))
    wan, local = free_port(), free_port()
    certs = {"root_ca_certificate": "ca.pem", "listen_private_key": "router.key", "listen_certificate": "router.pem"}
    cfg = [f"transport/link/tls/{k}:{json.dumps(str(tls / v))}" for k, v in certs.items()]
    argv = [sys.executable, "-m", "bridgecam.common.router", "--config", str(CENTRAL), "--log-level", "WARNING"]
    argv += ["--listen", f"tls/127.0.0.1:{wan}", "--listen", f"tcp/127.0.0.1:{local}"]
    for item in cfg:
        argv += ["--cfg", item]
    proc = spawn(argv, env=subprocess_env(), stdout=subprocess.DEVNULL)
    try:
        wait_for_port(local, proc)
        wait_for_port(wan, proc)
        yield Central(tls, f"tls/127.0.0.1:{wan}", f"tcp/127.0.0.1:{local}")
    finally:
        terminate(proc, 15.0, "router")


def _conf(endpoint: str, tls: Path | None = None, cert: str | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    items: dict[str, object] = {
        "mode": "client",
        "connect/endpoints": [endpoint],
        "connect/timeout_ms": 30000,
        "connect/exit_on_failure": True,
        "scouting/multicast/enabled": False,
    }
    if tls is not None and cert is not None:
        items |= {
            "transport/link/tls/root_ca_certificate": str(tls / "ca.pem"),
            "transport/link/tls/enable_mtls": True,
            "transport/link/tls/connect_private_key": str(tls / f"{cert}.key"),
            "transport/link/tls/connect_certificate": str(tls / f"{cert}.pem"),
        }
    for key, value in items.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def pier(c: Central, cert: str = "bridge-b01") -> zenoh.Session:
    return zenoh.open(_conf(c.wan, c.tls, cert))


def local(c: Central) -> zenoh.Session:
    return zenoh.open(_conf(c.local))


class Seen:
    """Keys a subscriber received, thread-safe."""

    def __init__(self) -> None:
        self._keys: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._keys.append(str(sample.key_expr))

    def keys(self) -> set[str]:
        with self._lock:
            return set(self._keys)


def test_a_pier_may_not_put_displacements_corners_or_motion(central: Central) -> None:
    forged = [f"bridgecam/b01/cam0/{s}" for s in ("displacements", "corners", "motion")]
    seen = Seen()
    with local(central) as store, pier(central) as b01, store.declare_subscriber("bridgecam/**", seen):
        # each round: the forged puts first, then what a pier produces, on one session and priority (in order):
        # had a forged put passed, it would be here before the events
        def round_trip() -> bool:
            for key in forged:
                b01.put(key, b"forged")
            b01.put("bridgecam/b01/cam0/events", b"own")
            return "bridgecam/b01/cam0/events" in seen.keys()

        assert wait_until(round_trip)
        for key in forged:
            b01.put(key, b"forged")
        b01.put("bridgecam/b01/cam0/thumbnails", b"own")
        assert wait_until(lambda: "bridgecam/b01/cam0/thumbnails" in seen.keys())
        assert not set(forged) & seen.keys()


def test_a_pier_certificate_may_not_put_on_another_bridges_keys(central: Central) -> None:
    seen = Seen()
    with local(central) as store, pier(central, "bridge-b02") as b02, store.declare_subscriber("bridgecam/**", seen):

        def round_trip() -> bool:
            b02.put("bridgecam/b01/cam0/events", b"forged by b02")  # a b01 key with b02's certificate
            b02.put("bridgecam/b01/cam0/rois", b"forged by b02")
            b02.put("bridgecam/b02/cam0/events", b"own")
            return "bridgecam/b02/cam0/events" in seen.keys()

        assert wait_until(round_trip)
        assert not {"bridgecam/b01/cam0/events", "bridgecam/b01/cam0/rois"} & seen.keys()


def test_a_pier_that_runs_detect_sends_its_corners_and_its_regions_never_cross_the_link(central: Central) -> None:
    """Bridge b03 runs detect at its pier (``detect = "pier"`` in deploy/inventory.toml): its corners reach a
    central subscriber; its regions do not, and the central subscription to them is not even let out to the
    pier, so the pier's publisher of regions has no match and zenoh drops them at the source (no link bytes)."""
    seen = Seen()
    with (
        local(central) as store,
        pier(central, "bridge-b03") as b03,
        store.declare_subscriber("bridgecam/b03/cam0/corners", seen),
        store.declare_subscriber("bridgecam/b03/cam0/rois", seen),
        store.declare_subscriber("bridgecam/b03/cam0/displacements", seen),
        b03.declare_publisher("bridgecam/b03/cam0/rois") as rois,
        b03.declare_publisher("bridgecam/b03/cam0/corners") as corners,
    ):
        assert wait_until(lambda: corners.matching_status.matching)  # the central corners subscription is known
        assert not rois.matching_status.matching  # ... and the one to the regions never came out to the pier

        def round_trip() -> bool:
            rois.put(b"regions")
            b03.put("bridgecam/b03/cam0/displacements", b"forged")
            corners.put(b"own")
            return "bridgecam/b03/cam0/corners" in seen.keys()

        assert wait_until(round_trip)
        assert seen.keys() == {"bridgecam/b03/cam0/corners"}
    with local(central) as store, pier(central) as b01, store.declare_subscriber("bridgecam/b01/cam0/rois", seen):
        with b01.declare_publisher("bridgecam/b01/cam0/rois") as b01_rois:  # control: b01's detect is central
            assert wait_until(lambda: b01_rois.matching_status.matching)


def test_a_pier_may_not_serve_the_history_queryable_but_serves_roi_fetch(central: Central) -> None:
    asked: list[str] = []

    def fake(query: zenoh.Query) -> None:
        asked.append(str(query.key_expr))
        query.reply(query.key_expr, b"fake history")

    with (
        local(central) as viewer,
        pier(central) as b01,
        b01.declare_queryable("bridgecam/b01/cam0/history", fake),
        b01.declare_queryable("bridgecam/b01/cam0/roi_fetch", fake),
    ):
        # positive control: a queryable the pier may serve is routed and answers
        def fetch() -> bool:
            return any(r.ok is not None for r in viewer.get("bridgecam/b01/cam0/roi_fetch", timeout=2.0))

        assert wait_until(fetch)
        replies = [r for r in viewer.get("bridgecam/b01/cam0/history", timeout=3.0) if r.ok is not None]
        assert replies == []
        assert "bridgecam/b01/cam0/history" not in asked  # the query never reached the pier either


def _rebaseline(endpoint: str, cfg: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "bridgecam.common.cli", "rebaseline", "--bridge", "b01", "--camera", "cam0"]
    argv += ["--by", "test", "--timeout-s", str(timeout_s), "--connect", endpoint]
    for item in cfg:
        argv += ["--cfg", item]
    return subprocess.run(argv, capture_output=True, text=True, timeout=120, env=subprocess_env())


def test_bridgecam_rebaseline_from_a_pier_or_a_viewer_certificate_is_refused(central: Central) -> None:
    """The real command: from the central host it reaches compensate's queryable; with a pier's or a viewer's
    certificate the router drops the query, so compensate never sees it and the command gives up."""
    asked: list[str] = []
    lock = threading.Lock()

    def compensate(query: zenoh.Query) -> None:
        with lock:
            asked.append(str(query.parameters))
        query.reply(query.key_expr, json.dumps({"units": ["U1"], "frames": 10}))

    with (
        local(central) as comp,
        comp.liveliness().declare_token("bridgecam/b01/cam0/@live/compensate/t0"),
        comp.declare_queryable("bridgecam/b01/cam0/compensate/rebaseline", compensate),
    ):
        ok = _rebaseline(central.local, [], 60.0)
        assert ok.returncode == 0, ok.stderr
        assert wait_until(lambda: len(asked) == 1)
        for cert in ("bridge-b01", "view-ops"):
            p = _rebaseline(central.wan, tls_client_cfg(central.tls, cert), 6.0)
            # "did not answer": it saw compensate's token (it may), sent the query, and no reply came
            assert p.returncode == 1 and "did not answer" in p.stderr, (cert, p.returncode, p.stderr)
        with lock:
            assert len(asked) == 1  # only the central one ever reached compensate


def test_bridgecam_status_on_the_central_host_sees_a_piers_capture_its_health_and_its_alarm(central: Central) -> None:
    """``bridgecam status`` subscribes over every bridge (``bridgecam/*/*/health/*``, ``.../events``). The ACL
    matches a declaration by inclusion, so a pier must be told of such wildcard subscribers, or it drops its puts
    at the source and the operator sees its capture up (the token) but never its health or alarms."""
    board = StatusBoard()
    with local(central) as ops:
        monitor = StatusMonitor(ops, board).start()
        capture = Service("capture", Keys("b01", "cam0"), zenoh_config(
            {"connect": [central.wan], "cfg": tls_client_cfg(central.tls, "bridge-b01")}, env={}
        ), instance="pier")  # fmt: skip
        try:
            capture.open()
            with running(capture):
                alarm = capture.publisher("events")
                assert wait_until(lambda: any(s["uptime_s"] is not None for s in board.snapshot()["services"]))
                ev = m.Event("alarm_displacement", "T3", "dy 5.1 mm", "warning")
                alarm.put(m.events_table([ev], "b01", "cam0", "capture"))
                assert wait_until(lambda: any("last_alarm" in c for c in board.snapshot()["cameras"]))
            snap = board.snapshot()
            (row,) = snap["services"]
            assert (row["bridge"], row["service"], row["instance"]) == ("b01", "capture", "pier")
            assert snap["cameras"][0]["last_alarm"]["target"] == "T3"
        finally:
            capture.close()
            monitor.stop()
