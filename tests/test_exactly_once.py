"""Exactly once across restarts (DESIGN.md rule 16, issue 10): record identity is logical, so the records a
restarted compensate computes again from its subscription's replayed history are stored once, and nothing the
restart missed is lost — also what detect's cache no longer holds, which the restarted compensate reads from the
store's corners (services/compensate/resume.py). Real processes: a router, the store and compensate; the test
plays detect."""

from __future__ import annotations

import os
import re
import signal
from pathlib import Path

import duckdb
import numpy as np
import pytest
from compensate_scene import SLIDE, observe, pose, site, world_corners
from zenoh_fixtures import RouterProcess, client_config, start_cli, wait_until

from bridgecam.app.supervisor import terminate
from bridgecam.common.runtime import Service
from bridgecam.schemas import messages as m
from bridgecam.schemas.keys import Keys

pytest_plugins = ["zenoh_fixtures"]
pytestmark = pytest.mark.timeout(600)

CACHE = 1024  # the corners publisher's cache (qos.py)
KILL_AT = 1100  # published as fast as possible: compensate is hundreds of frames behind when it is killed
DOWN = CACHE + 200  # frames published while compensate is down: more than the cache holds
N_FRAMES = KILL_AT + 1 + DOWN + 300
METHODS = ("full_pose", "paper")


def _rows(root: Path, stream: str) -> list[tuple]:
    try:
        return duckdb.sql(
            f"select seq, target_id, {'unit_id, method' if stream == 'displacements' else 'NULL, NULL'} "
            f"from read_parquet('{root}/stream={stream}/**/*.parquet', hive_partitioning=true)"
        ).fetchall()
    except duckdb.Error:
        return []


def test_sigkill_of_compensate_past_the_cache_stores_every_record_exactly_once(
    router: RouterProcess, tmp_path: Path
) -> None:
    cfg = site(["A", "B"], ["P1", "P2"], also=["paper"])
    site_path = tmp_path / "site.toml"
    site_path.write_text(cfg.to_toml())
    logs = tmp_path / "logs"
    logs.mkdir()
    root = tmp_path / "store"
    conn = ["--connect", router.endpoint]
    store = start_cli("store", str(site_path), *conn, "--root", str(root), "--commit-s", "1", logs=logs)
    state = ["--state-dir", str(tmp_path / "compensate")]
    comp = start_cli("compensate", str(site_path), *conn, *state, logs=logs)
    corners_w = world_corners(SLIDE)
    R, t = pose()
    rng = np.random.default_rng(3)
    keys = Keys(cfg.bridge, cfg.camera.id)
    try:
        with Service("detect", keys, client_config(router.endpoint), instance="test") as det:
            pub = det.publisher("corners")
            assert det.wait_for_service("compensate") and det.wait_for_service("store")
            for seq in range(N_FRAMES):
                moves = {"P1": (0.002 * np.sin(seq / 50), 0.001 * np.cos(seq / 70), 0.0)}
                obs = observe(corners_w, R, t, seq=seq, moves_m=moves, noise_px=0.01, rng=rng)
                assert pub.put(m.corners_table(obs, cfg.bridge, cfg.camera.id))
                if seq == KILL_AT:
                    os.kill(comp.pid, signal.SIGKILL)  # a crash while records are in flight
                    comp.wait()
                if seq == KILL_AT + DOWN:
                    comp = start_cli("compensate", str(site_path), *conn, *state, logs=logs)
                    assert det.wait_for_service("compensate")  # the restarted one (the old token is gone)
            n_expected = N_FRAMES * 4 * len(METHODS)
            assert wait_until(lambda: len(set(_rows(root, "displacements"))) >= n_expected, 300.0), len(
                set(_rows(root, "displacements"))
            )
    finally:
        terminate(comp, 60.0, "compensate")
        assert terminate(store, 60.0, "store") == 0, (logs / "store.log").read_text()[-3000:]
    rows = _rows(root, "displacements")
    keyset = set(rows)
    assert len(rows) == len(keyset) == N_FRAMES * 4 * len(METHODS)  # zero duplicates
    assert {r[0] for r in rows} == set(range(N_FRAMES))  # zero gaps
    corners = _rows(root, "corners")
    assert len(corners) == len(set(corners)) == N_FRAMES * 4
    ev = duckdb.sql(
        f"select kind from read_parquet('{root}/stream=events/**/*.parquet', hive_partitioning=true)"
    ).fetchall()
    assert ev  # compensate's events were stored too
    # the frames detect's cache no longer held came from the store (the path under test was taken)
    recovered = [int(x) for x in re.findall(r"resume: (\d+) frame\(s\) of", (logs / "compensate.log").read_text())]
    assert recovered and recovered[0] >= DOWN - CACHE, recovered
    assert "resume_gap" not in {k for (k,) in ev}
