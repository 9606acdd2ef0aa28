"""One compensate and one store process serve many cameras (issue 9 item 3), each camera as if it had processes of
its own: its own datum and progress files, its tokens, health records and events on its own keys, its history
query, and exactly-once storage across a SIGKILL and restart of the many-camera compensate — also for the camera
whose frames during the outage outran detect's cache (they come from the store's corners, resume.py) while the
others come back from the cache. Real processes: a router, the store and compensate; the test plays the three
cameras' detects (one session, three publishers)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
from compensate_scene import SLIDE, observe, pose, site, world_corners
from store_testdata import lake_rows
from zenoh_fixtures import RouterProcess, client_config, start_cli, wait_until

from bridgecam.app.supervisor import terminate
from bridgecam.common.history_client import history_replies
from bridgecam.common.runtime import Service
from bridgecam.schemas import messages as m
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.site import SiteConfig, parse_site

pytest_plugins = ["zenoh_fixtures"]
pytestmark = pytest.mark.timeout(900)

CAMERAS = (("ba", "cam0"), ("ba", "cam1"), ("bb", "cam0"))
CACHE = 1024  # the corners publisher's cache (qos.py)
BEFORE = 300  # frames of every camera before the kill
DOWN = {("ba", "cam0"): CACHE + 150, ("ba", "cam1"): 80, ("bb", "cam0"): 80}  # frames while compensate is down
AFTER = 150  # frames of every camera after the restart
METHODS = ("full_pose", "paper")
TARGETS = 4


def _site(bridge: str, camera: str) -> SiteConfig:
    data = site(["A", "B"], ["P1", "P2"], also=["paper"]).model_dump(mode="json", exclude_none=True)
    data["bridge"] = bridge
    data["camera"]["id"] = camera
    return parse_site(data)


def _wait_tokens(det: Service, name: str, keys: list[Keys], proc: subprocess.Popen[bytes], logs: Path) -> None:
    """Every camera's token of ``name``, as long as it takes, but not after ``proc`` has exited."""
    for k in keys:
        while not det.wait_for_service(name, 1.0, keys=k):
            assert proc.poll() is None, (logs / f"{name}.log").read_text()[-3000:]


def _n_frames(cam: tuple[str, str]) -> int:
    return BEFORE + DOWN[cam] + AFTER


def test_one_compensate_and_one_store_serve_three_cameras_exactly_once_across_a_sigkill(
    router: RouterProcess, tmp_path: Path
) -> None:
    sites_dir = tmp_path / "sites"
    sites_dir.mkdir()
    cfgs = {c: _site(*c) for c in CAMERAS}
    for (b, c), cfg in cfgs.items():
        (sites_dir / f"{b}-{c}.toml").write_text(cfg.to_toml())
    logs = tmp_path / "logs"
    logs.mkdir()
    root = tmp_path / "store"
    state_dir = tmp_path / "compensate"
    conn = ["--connect", router.endpoint]
    first, *rest = sorted(sites_dir.glob("*.toml"))
    # both ways of naming the sites: the store gets a folder, compensate files and a folder with the same files
    store = start_cli("store", "--sites", str(sites_dir), *conn, "--root", str(root), "--commit-s", "1", logs=logs)
    comp_args = [str(first), "--sites", str(sites_dir), *conn, "--state-dir", str(state_dir)]
    comp = start_cli("compensate", *[str(p) for p in rest], *comp_args, logs=logs)
    corners_w = world_corners(SLIDE)
    R, t = pose()
    rng = np.random.default_rng(5)
    keys = [Keys(*c) for c in CAMERAS]
    try:
        with Service("detect", keys, client_config(router.endpoint), instance="test") as det:
            pubs = {c: det.publisher("corners", keys=k) for c, k in zip(CAMERAS, keys, strict=True)}
            _wait_tokens(det, "store", keys, store, logs)  # each camera's own tokens
            _wait_tokens(det, "compensate", keys, comp, logs)
            seq = dict.fromkeys(CAMERAS, 0)

            def publish(cam: tuple[str, str], n: int) -> None:
                for _ in range(n):
                    s = seq[cam]
                    moves = {"P1": (0.002 * np.sin(s / 50), 0.001 * np.cos(s / 70), 0.0)}
                    obs = observe(corners_w, R, t, seq=s, moves_m=moves, noise_px=0.01, rng=rng)
                    assert pubs[cam].put(m.corners_table(obs, *cam))
                    seq[cam] += 1

            for _ in range(BEFORE // 10):  # the cameras interleaved, as a central site receives them
                for cam in CAMERAS:
                    publish(cam, 10)
            os.kill(comp.pid, signal.SIGKILL)  # a crash while records of every camera are in flight
            comp.wait()
            for cam in CAMERAS:
                publish(cam, DOWN[cam])
            comp = start_cli("compensate", *[str(p) for p in rest], *comp_args, logs=logs)
            _wait_tokens(det, "compensate", keys, comp, logs)  # the restarted one's (the old ones are gone)
            for _ in range(AFTER // 10):
                for cam in CAMERAS:
                    publish(cam, 10)
            n_expected = sum(_n_frames(c) for c in CAMERAS) * TARGETS * len(METHODS)

            def stored() -> int:
                return len(set(lake_rows(root, "displacements", "bridge, camera, seq, target_id, method")))

            assert wait_until(lambda: stored() >= n_expected, 400.0), (stored(), n_expected)
            # the history query of each camera answers with that camera's rows only
            for cam, k in zip(CAMERAS, keys, strict=True):
                batches = list(history_replies(det.session, k.query, {"stream": "corners"}, "corners", 60.0))
                got = {(r["bridge"], r["camera"]) for b in batches for r in b.select(["bridge", "camera"]).to_pylist()}
                n = sum(b.num_rows for b in batches)
                assert got == {cam} and n == _n_frames(cam) * TARGETS, (cam, got, n)
    finally:
        terminate(comp, 60.0, "compensate")
        assert terminate(store, 60.0, "store") == 0, (logs / "store.log").read_text()[-3000:]
    rows = lake_rows(root, "displacements", "bridge, camera, seq, target_id, unit_id, method")
    assert len(rows) == len(set(rows)) == n_expected  # zero duplicates
    for cam in CAMERAS:
        mine = [r for r in rows if (r[0], r[1]) == cam]
        assert len(mine) == _n_frames(cam) * TARGETS * len(METHODS), cam
        assert {r[2] for r in mine} == set(range(_n_frames(cam))), cam  # zero gaps
    corners = lake_rows(root, "corners", "bridge, camera, seq, target_id")
    assert len(corners) == len(set(corners)) == sum(_n_frames(c) for c in CAMERAS) * TARGETS
    # each camera's own state files, its health records and events on its own keys
    for b, c in CAMERAS:
        datum = json.loads((state_dir / f"datum-{b}-{c}.json").read_text())
        assert datum
        progress = json.loads((state_dir / f"progress-{b}-{c}.json").read_text())
        assert progress["seq"] == _n_frames((b, c)) - 1  # a clean stop writes the last frame handled
    health = set(lake_rows(root, "health", "bridge, camera, service"))
    assert {(b, c, s) for b, c in CAMERAS for s in ("compensate", "store")} <= health
    events = set(lake_rows(root, "events", "bridge, camera, kind"))
    assert {(b, c, "datum_set") for b, c in CAMERAS} <= events, events
    assert not {e for e in events if e[2] == "resume_gap"}
    # the camera whose outage outran the cache was caught up from the store, the others from the cache alone
    text = (logs / "compensate.log").read_text()
    from_store = re.findall(
        r"resume: (\d+) frame\(s\) of \d+\.\.\d+ handled from the store \(bridgecam/(\w+)/(\w+)\)", text
    )
    assert {(b, c) for _, b, c in from_store} == {("ba", "cam0")}, from_store
    assert int(from_store[0][0]) >= DOWN[("ba", "cam0")] - CACHE


def test_one_detect_measures_two_cameras_regions_each_on_its_own_keys(router: RouterProcess, tmp_path: Path) -> None:
    """ROI mode, central detect: two captures (two bridges, the same recorded frames) through one detect process
    and one store; every frame of each camera is measured once and stored on that camera's keys."""
    from bridgecam.schemas.site import load_site
    from bridgecam.sim.export import export_scenario

    n = 6
    export_scenario("bridge-model", tmp_path / "frames", frames=n)
    base = load_site(tmp_path / "frames" / "site.toml").model_dump(mode="json", exclude_none=True)
    base["source"] = {"kind": "folder", "path": str(tmp_path / "frames"), "pace": "fast"}
    sites_dir = tmp_path / "sites"
    sites_dir.mkdir()
    cams = (("ma", "cam0"), ("mb", "cam0"))
    for b, c in cams:
        data = {**base, "bridge": b, "camera": {**base["camera"], "id": c}}
        (sites_dir / f"{b}.toml").write_text(parse_site(data).to_toml())
    n_targets = len(base["targets"])
    logs = tmp_path / "logs"
    logs.mkdir()
    root = tmp_path / "store"
    conn = ["--connect", router.endpoint]
    store = start_cli("store", "--sites", str(sites_dir), *conn, "--root", str(root), "--commit-s", "1", logs=logs)
    detect = start_cli("detect", "--sites", str(sites_dir), *conn, logs=logs)
    captures: list[subprocess.Popen[bytes]] = []
    keys = [Keys(*c) for c in cams]
    try:
        with Service("watch", keys, client_config(router.endpoint), instance="test") as w:
            _wait_tokens(w, "store", keys, store, logs)
            _wait_tokens(w, "detect", keys, detect, logs)
        for b, _ in cams:
            captures.append(start_cli("capture", str(sites_dir / f"{b}.toml"), *conn, "--roi", logs=logs))
        for cap in captures:
            assert cap.wait(timeout=600) == 0, (logs / "capture.log").read_text()[-3000:]

        def stored() -> int:
            return len(set(lake_rows(root, "corners", "bridge, camera, seq, target_id")))

        assert wait_until(lambda: stored() >= len(cams) * n * n_targets, 300.0), stored()
    finally:
        for cap in captures:
            terminate(cap, 30.0, "capture")
        assert terminate(detect, 60.0, "detect") == 0, (logs / "detect.log").read_text()[-3000:]
        assert terminate(store, 60.0, "store") == 0, (logs / "store.log").read_text()[-3000:]
    rows = lake_rows(root, "corners", "bridge, camera, seq, target_id, status")
    assert len(rows) == len({r[:4] for r in rows}) == len(cams) * n * n_targets  # once each
    for b, c in cams:
        mine = [r for r in rows if (r[0], r[1]) == (b, c)]
        assert {r[2] for r in mine} == set(range(n)), (b, c)
        assert sum(1 for r in mine if r[4] == 0) >= n_targets * (n - 1), (b, c)  # measured, not only lost
    health = set(lake_rows(root, "health", "bridge, camera, service"))
    assert {(b, c, "detect") for b, c in cams} <= health
