"""The datum across a restart and a re-baseline, on real processes (DESIGN.md rule 15, issue 10 item 1).

A router, the store and compensate run as processes on loopback; the test plays detect. A SIGKILL of compensate
past the corners cache leaves the datum where it was (state file and events), stores every record once, and a
still target's displacement continues within 2 sigma; ``bridgecam rebaseline`` is the only way the zero moves; a
corrupt state file neither crashes compensate nor gives a silent new zero.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import duckdb
import numpy as np
import pytest
from compensate_scene import SLIDE, observe, pose, site, world_corners
from store_testdata import lake_rows
from zenoh_fixtures import RouterProcess, client_config, start_cli, subprocess_env, wait_until

from bridgecam.app.supervisor import terminate
from bridgecam.common.runtime import Message, Service
from bridgecam.compensate.datum import Datum, read_state
from bridgecam.compensate.datumstate import state_path
from bridgecam.schemas import messages as m
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.types import DispFlag

pytest_plugins = ["zenoh_fixtures"]
pytestmark = pytest.mark.timeout(900)

N_FRAMES = 1500  # more than the 1024-message cache of the corners publisher
KILL_AT = 1100
STILL_FROM = 60  # P2 moves 1 mm once, then stays: before the replayed cache begins (~ seq 77)
P2_MOVE_M = (0.001, 0.0005, 0.0)
METHODS = ("full_pose", "paper")


def test_sigkill_of_compensate_past_the_cache_keeps_the_datum_and_a_still_target_within_2_sigma(
    router: RouterProcess, tmp_path: Path
) -> None:
    cfg = site(["A", "B"], ["P1", "P2"], also=["paper"], datum_frames=10)
    site_path = tmp_path / "site.toml"
    site_path.write_text(cfg.to_toml())
    logs = tmp_path / "logs"
    logs.mkdir()
    root = tmp_path / "store"
    conn = ["--connect", router.endpoint]
    state = ["--state-dir", str(tmp_path / "compensate")]
    state_file = state_path(tmp_path / "compensate", cfg.bridge, cfg.camera.id)
    store = start_cli("store", str(site_path), *conn, "--root", str(root), "--commit-s", "1", logs=logs)
    comp = start_cli("compensate", str(site_path), *conn, *state, logs=logs)
    corners_w = world_corners(SLIDE)
    R, t = pose()
    rng = np.random.default_rng(5)
    keys = Keys(cfg.bridge, cfg.camera.id)
    saved_before = b""
    done = [-1]  # the highest seq compensate has published displacements for

    def on_disp(msg: Message) -> None:
        done[0] = max(done[0], max(msg.batch.column("seq").to_pylist(), default=-1))

    try:
        with Service("detect", keys, client_config(router.endpoint), instance="test") as det:
            det.subscribe("displacements", on_disp, history=False)
            pub = det.publisher("corners")
            assert det.wait_for_service("compensate") and det.wait_for_service("store")
            worker = threading.Thread(target=det.run, daemon=True)  # runs on_disp
            worker.start()
            for seq in range(N_FRAMES):
                moves = {"P1": (0.002 * np.sin(seq / 50), 0.001 * np.cos(seq / 70), 0.0)}
                if seq >= STILL_FROM:
                    moves["P2"] = P2_MOVE_M
                obs = observe(corners_w, R, t, seq=seq, moves_m=moves, noise_px=0.01, rng=rng)
                assert pub.put(m.corners_table(obs, cfg.bridge, cfg.camera.id))
                if seq == KILL_AT:
                    # compensate has caught up (its records up to here are from before the crash), a few in flight
                    assert wait_until(lambda: done[0] >= KILL_AT - 20, 600.0), done
                    assert wait_until(state_file.exists, 120.0)
                    saved_before = state_file.read_bytes()
                    os.kill(comp.pid, signal.SIGKILL)  # a crash while records are in flight
                    comp.wait()
                    comp = start_cli("compensate", str(site_path), *conn, *state, logs=logs)
                if KILL_AT < seq < KILL_AT + 50:
                    time.sleep(0.005)  # 50 frames published while compensate is down or starting
                if seq == KILL_AT + 50:
                    assert det.wait_for_service("compensate")
            n_expected = N_FRAMES * 4 * len(METHODS)
            assert wait_until(lambda: len(lake_rows(root, "displacements", "seq")) >= n_expected, 600.0)
            det.stop()
            worker.join(30)
    finally:
        terminate(comp, 60.0, "compensate")
        assert terminate(store, 60.0, "store") == 0, (logs / "store.log").read_text()[-3000:]
    # the still target continues on the same zero: before the crash vs computed by the restarted compensate
    for method in METHODS:
        p2 = duckdb.sql(
            f"select seq, dx_mm, dy_mm, flags from read_parquet('{root}/stream=displacements/**/*.parquet', "
            f"hive_partitioning=true) where target_id = 'P2' and method = '{method}' order by seq"
        ).fetchnumpy()
        seq, flags = p2["seq"], p2["flags"]
        assert not np.any(flags[seq >= 10] & int(DispFlag.REFERENCE_MISSING))
        before = (seq >= KILL_AT - 300) & (seq <= KILL_AT - 30)  # computed before the crash
        after = seq >= KILL_AT + 60
        for col in ("dx_mm", "dy_mm"):
            v = p2[col]
            sigma = float(np.std(v[before]))
            step = abs(float(np.mean(v[after]) - np.mean(v[before])))
            print(f"{method} P2 {col}: step across the restart {step:.5f} mm, sigma {sigma:.5f} mm")
            assert step <= 2 * sigma, (method, col, step, sigma)
        assert abs(float(np.mean(p2["dx_mm"][after])) - 1e3 * P2_MOVE_M[0]) < 0.1  # still 1 mm off the datum

    log_text = (logs / "compensate.log").read_text()
    assert "datum loaded from" in log_text, log_text[-3000:]

    # the datum did not move: the state file is the one written before the crash, and no second datum was taken
    assert state_file.read_bytes() == saved_before
    datum = read_state(state_file)["u1"]
    assert datum.seqs == tuple(range(10))
    ev = lake_rows(root, "events", "kind, subject, message")
    kinds = [k for k, _, _ in ev]
    assert kinds.count("datum_set") == 1 and "reference_set" not in kinds and "rebaseline" not in kinds, kinds
    assert kinds.count("datum_loaded") >= 1  # the restart announced the datum it continues on
    (set_msg,) = [msg for k, _, msg in ev if k == "datum_set"]
    np.testing.assert_array_equal(Datum.from_dict(json.loads(set_msg)).corners_xy_px, datum.corners_xy_px)

    # zero duplicates, zero gaps
    rows = lake_rows(root, "displacements", "seq, target_id, unit_id, method")
    assert len(rows) == len(set(rows)) == N_FRAMES * 4 * len(METHODS)
    assert {r[0] for r in rows} == set(range(N_FRAMES))

    # the state folder lost: the datum comes back from the store's events, the same one
    recovered = tmp_path / "recovered" / "datum.json"
    r = _bc(
        "recover-datum", "--root", str(root), "--bridge", cfg.bridge, "--camera", cfg.camera.id, "--out", str(recovered)
    )
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(read_state(recovered)["u1"].corners_xy_px, datum.corners_xy_px)
    assert read_state(recovered)["u1"].seqs == datum.seqs
    again = _bc("recover-datum", "--root", str(root), "--bridge", cfg.bridge, "--camera", cfg.camera.id,
                "--state-dir", str(tmp_path / "compensate"))  # fmt: skip
    assert again.returncode == 2 and "exists" in again.stderr  # an existing state file is not overwritten


def _bc(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "bridgecam.common.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        env=subprocess_env(),
    )


def test_a_corrupt_state_file_waits_for_rebaseline_and_rebaseline_reports_the_old_and_new_datum(
    router: RouterProcess, tmp_path: Path
) -> None:
    cfg = site(["A", "B"], ["P1", "P2"], datum_frames=3)
    site_path = tmp_path / "site.toml"
    site_path.write_text(cfg.to_toml())
    logs = tmp_path / "logs"
    logs.mkdir()
    state_dir = tmp_path / "compensate"
    state_file = state_path(state_dir, cfg.bridge, cfg.camera.id)
    state_dir.mkdir()
    state_file.write_text('{"version": 1, "units": ')  # a torn write of some other tool
    comp = start_cli(
        "compensate", str(site_path), "--connect", router.endpoint, "--state-dir", str(state_dir), logs=logs
    )
    keys = Keys(cfg.bridge, cfg.camera.id)
    events: list[m.Event] = []
    disp: dict[int, dict[str, float]] = {}
    flags: dict[int, int] = {}

    def on_events(msg: Message) -> None:
        events.extend(m.events_from_table(msg.batch))

    def on_disp(msg: Message) -> None:
        t = msg.batch.to_pydict()
        for s, tid, meth, dx, fl in zip(t["seq"], t["target_id"], t["method"], t["dx_mm"], t["flags"], strict=True):
            if meth == "full_pose":
                disp.setdefault(s, {})[tid] = dx
                flags[s] = flags.get(s, 0) | fl

    def kinds() -> list[str]:
        return [e.kind for e in list(events)]

    cw = world_corners(SLIDE)
    conn = ["--connect", router.endpoint]
    try:
        with Service("detect", keys, client_config(router.endpoint), instance="test") as det:
            det.subscribe("events", on_events)
            det.subscribe("displacements", on_disp)
            pub = det.publisher("corners")
            assert det.wait_for_service("compensate")
            worker = threading.Thread(target=det.run, daemon=True)  # runs the two handlers
            worker.start()

            def put(seq: int, p1_mm: float) -> None:
                assert pub.put(
                    m.corners_table(
                        observe(cw, *pose(), seq, moves_m={"P1": (p1_mm / 1e3, 0, 0)}), cfg.bridge, cfg.camera.id
                    )
                )

            # readiness: compensate publishes its start-up events from its loop, after it subscribed to corners
            assert wait_until(lambda: "datum_invalid" in kinds(), 120.0), kinds()
            for seq in range(5):
                put(seq, 0.0)
            assert wait_until(lambda: len(disp) >= 5, 120.0), (sorted(disp), kinds())
            # not a crash, not a silent new zero: NaN + REFERENCE_MISSING, the file untouched
            assert comp.poll() is None and "datum_set" not in kinds()
            assert all(np.isnan(v) for s in range(5) for v in disp[s].values())
            assert all(flags[s] & int(DispFlag.REFERENCE_MISSING) for s in range(5))
            assert state_file.read_text() == '{"version": 1, "units": '
            (inv,) = [e for e in events if e.kind == "datum_invalid"]
            assert inv.severity == "error" and "rebaseline" in inv.message

            refused = _bc("rebaseline", "--bridge", cfg.bridge, "--camera", cfg.camera.id, "--unit", "nope", *conn)
            assert refused.returncode == 1 and "unknown unit" in refused.stderr, refused.stderr
            first = _bc("rebaseline", "--bridge", cfg.bridge, "--camera", cfg.camera.id, "--by", "tester", *conn)
            assert first.returncode == 0, first.stderr
            assert json.loads(first.stdout)["units"] == ["u1"]
            for seq in range(5, 8):
                put(seq, 0.0)
            assert wait_until(lambda: "rebaseline" in kinds(), 120.0), kinds()
            one = json.loads(next(e.message for e in events if e.kind == "rebaseline"))
            assert one["old"] is None and Datum.from_dict(one["new"]).seqs == (5, 6, 7)
            assert read_state(state_file)["u1"].seqs == (5, 6, 7)
            assert len(list(state_dir.glob("*.invalid-*"))) == 1  # the unusable file is kept for inspection

            for seq in range(8, 10):  # P1 moves by 2 mm: measured from the datum of frames 5-7
                put(seq, 2.0)
            assert wait_until(lambda: 9 in disp, 120.0)
            assert abs(disp[9]["P1"] - 2.0) < 1e-2
            second = _bc("rebaseline", "--bridge", cfg.bridge, "--camera", cfg.camera.id, "--unit", "u1", *conn)
            assert second.returncode == 0, second.stderr
            for seq in range(10, 14):
                put(seq, 2.0)
            assert wait_until(lambda: kinds().count("rebaseline") == 2 and 13 in disp, 120.0), kinds()
            two = json.loads([e.message for e in events if e.kind == "rebaseline"][1])
            assert Datum.from_dict(two["old"]).seqs == (5, 6, 7)
            assert Datum.from_dict(two["new"]).seqs in ((10, 11, 12), (11, 12, 13))
            new = Datum.from_dict(two["new"])
            np.testing.assert_array_equal(read_state(state_file)["u1"].corners_xy_px, new.corners_xy_px)
            assert abs(disp[13]["P1"]) < 1e-2  # on the new zero
            assert kinds().count("rebaseline_requested") == 2 and "datum_set" not in kinds()
            det.stop()
            worker.join(30)
    finally:
        assert terminate(comp, 60.0, "compensate") == 0, (logs / "compensate.log").read_text()[-3000:]
