"""The rerun view core writes a recording that rerun's own reader and `rerun rrd verify` accept, with the
image, corner overlay, displacement, motion and event entities where the blueprint expects them."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import rerun as rr

from bridgecam.common.net import free_port
from bridgecam.view import paths
from bridgecam.view.recorder import ViewInputError, ViewRecorder, ViewSinkError, parse_sink

RERUN_CLI = Path(sys.executable).parent / "rerun"
TARGETS = [("P1", "reference"), ("M1", "measuring"), ("M2", "measuring"), ("P2", "reference")]
T0_NS = 1_765_700_000_000_000_000
DT_NS = 16_666_667
SCALE = 0.1


def _jpeg(seq: int) -> bytes:
    img = np.full((108, 192), 40 + seq % 200, np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def _corners(seq: int) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    corners = {
        tid: np.array([[100.0 + 300 * k, 500.0 + seq], [200.0 + 300 * k, 500.0 + seq]])
        for k, (tid, _) in enumerate(TARGETS)
    }
    status = {tid: "OK" for tid, _ in TARGETS}
    status["M2"] = "LOST" if seq % 4 == 1 else "ok"
    corners["M2"] = np.full((2, 2), np.nan) if seq % 4 == 1 else corners["M2"]
    status["P2"] = "doubtful"
    if seq == 7:  # every target lost: the overlay must be cleared, not held
        status = {tid: "lost" for tid, _ in TARGETS}
    return corners, status


def _dx(tid: str, seq: int) -> float:
    return math.nan if (tid == "M1" and seq == 5) else 0.01 * seq + len(tid)


def _disp_rows(seq: int) -> list[dict[str, object]]:
    rows: list[dict[str, object]] = [
        {
            "target_id": tid,
            "unit_id": "u1",
            "method": "full_pose",
            "raw_dx_mm": 2.0 * _dx(tid, seq),
            "raw_dy_mm": -0.5,
            "dx_mm": _dx(tid, seq),
            "dy_mm": None if seq == 3 else 0.25,
            "dz_mm": 1.5,
            "flags": 0,
        }
        for tid, _ in TARGETS
    ]
    # the same target by a second method, and a reference shared with a second unit
    rows.append({**rows[1], "method": "paper", "dx_mm": 9.0})
    rows.append({**rows[3], "unit_id": "u2", "dx_mm": 7.0})
    return rows


def _motion_rows(seq: int) -> list[dict[str, object]]:
    return [
        {
            "unit_id": "u1",
            "method": "full_pose",
            "delta_x_mm": 0.1 * seq,
            "delta_y_mm": 0.2,
            "delta_z_mm": 0.0,
            "rot_x_deg": 0.001,
            "rot_y_deg": 0.0,
            "rot_z_deg": 0.0,
            "reference_rms_px": 0.03,
            "tilt_estimate_deg": 5.1,
        }
    ]


def _record(path: Path, n_frames: int = 12, **kwargs: object) -> ViewRecorder:
    rec = ViewRecorder("b01", "cam0", TARGETS, f"rrd:{path}", units=["u1", "u2"], **kwargs)  # type: ignore[arg-type]
    for seq in range(n_frames):
        t = T0_NS + seq * DT_NS
        if seq % 5 == 0:
            rec.log_thumbnail(seq, t, _jpeg(seq), 1920, 1080, SCALE)
        rec.log_corners(seq, t, *_corners(seq), SCALE)
        rec.log_displacements(seq, t, _disp_rows(seq))
        rec.log_motion(seq, t, _motion_rows(seq))
    rec.log_event(T0_NS + 4 * DT_NS, "alarm", "alarm", "M1", "|dx| above 5 mm", seq=4)
    rec.log_event(T0_NS + 9 * DT_NS, "haze", "warning", "u1", "reference jitter high")
    rec.close()
    return rec


@pytest.fixture(scope="module")
def rrd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("view") / "view.rrd"
    _record(path)
    return path


def _chunks(path: Path, entity: str) -> list:
    return [ch for ch in rr.chunk.RrdReader(path).store().stream() if ch.entity_path == "/" + entity]


def _series(path: Path, entity: str) -> dict[int, float]:
    out: dict[int, float] = {}
    for ch in _chunks(path, entity):
        rb = ch.to_record_batch()
        if "frame" not in rb.schema.names:
            continue  # the static SeriesLines style
        for f, v in zip(rb.column("frame").to_pylist(), rb.column("Scalars:scalars").to_pylist()):
            out[f] = v[0]
    return out


def test_rrd_holds_one_recording_and_the_default_blueprint(rrd: Path) -> None:
    reader = rr.chunk.RrdReader(rrd)
    recs = reader.recordings()
    assert [(r.kind, r.application_id, r.recording_id) for r in recs] == [("recording", "bridgecam", "b01/cam0")]
    bps = reader.blueprints()
    assert len(bps) == 1 and bps[0].kind == "blueprint"


def test_schema_has_image_overlay_series_motion_and_event_columns(rrd: Path) -> None:
    cols = set(rr.chunk.RrdReader(rrd).store().schema().column_names())
    expected = {
        f"/{paths.IMAGE}:EncodedImage:blob",
        f"/{paths.IMAGE}:AnnotationContext:context",
        f"/{paths.CORNERS}:Points2D:positions",
        f"/{paths.CORNERS}:Points2D:class_ids",
        f"/{paths.EVENTS}:TextLog:text",
        f"/{paths.EVENTS}:TextLog:level",
        f"/{paths.SITE}:TextDocument:text",
        "/camera_motion/u1/translation/delta_x_mm:Scalars:scalars",
        "/camera_motion/u1/rotation/rot_x_deg:Scalars:scalars",
        "/camera_motion/u1/quality/reference_rms_px:Scalars:scalars",
    }
    for tid, _ in TARGETS:
        for kind in ("raw", "corrected"):
            for axis in ("dx_mm", "dy_mm"):
                expected.add(f"/targets/{tid}/{kind}/{axis}:Scalars:scalars")
                expected.add(f"/targets/{tid}/{kind}/{axis}:SeriesLines:names")
        expected.add(f"/targets/{tid}/corrected/dz_mm:Scalars:scalars")
    assert expected <= cols, sorted(expected - cols)
    assert {"frame", "capture_time"} <= cols


def test_rerun_cli_verifies_the_file(rrd: Path) -> None:
    env = {**os.environ, "CI": "1"}  # CI set: rerun's analytics pipeline stays off (re_analytics)
    res = subprocess.run(
        [str(RERUN_CLI), "rrd", "verify", str(rrd)], capture_output=True, text=True, env=env, timeout=60, check=False
    )
    assert res.returncode == 0, res.stderr


def test_series_values_arrive_per_frame_with_nan_gaps_kept(rrd: Path) -> None:
    got = _series(rrd, "targets/M1/corrected/dx_mm")
    assert sorted(got) == list(range(12))
    for seq, v in got.items():
        want = _dx("M1", seq)
        assert (math.isnan(v) and math.isnan(want)) or v == pytest.approx(want)
    raw = _series(rrd, "targets/M1/raw/dx_mm")
    assert raw[2] == pytest.approx(2 * _dx("M1", 2))
    dy = _series(rrd, "targets/P1/corrected/dy_mm")
    assert math.isnan(dy[3]) and dy[4] == pytest.approx(0.25)  # None in the row -> NaN, not dropped or held


def test_other_methods_and_second_units_get_their_own_series(rrd: Path) -> None:
    assert set(_series(rrd, "targets/M1/alt/paper/corrected/dx_mm").values()) == {9.0}
    assert set(_series(rrd, "targets/P2/units/u2/full_pose/corrected/dx_mm").values()) == {7.0}
    # the primary series of those targets are untouched by the extra rows
    assert _series(rrd, "targets/M1/corrected/dx_mm")[2] == pytest.approx(_dx("M1", 2))
    assert _series(rrd, "targets/P2/corrected/dx_mm")[2] == pytest.approx(_dx("P2", 2))


def test_lost_targets_are_not_drawn_and_an_all_lost_frame_clears_the_overlay(rrd: Path) -> None:
    per_frame: dict[int, tuple[list, list]] = {}
    for ch in _chunks(rrd, paths.CORNERS):
        rb = ch.to_record_batch()
        if "frame" not in rb.schema.names:
            continue
        for f, p, c in zip(
            rb.column("frame").to_pylist(),
            rb.column("Points2D:positions").to_pylist(),
            rb.column("Points2D:class_ids").to_pylist(),
        ):
            per_frame[f] = (p, c)
    assert sorted(per_frame) == list(range(12))
    pos1, cls1 = per_frame[1]  # M2 lost
    assert len(pos1) == 6 and 2 not in cls1
    pos2, cls2 = per_frame[2]
    assert len(pos2) == 8 and cls2.count(1003) == 2  # P2 doubtful: the yellow twin class
    assert per_frame[7][0] == []  # all lost: an empty overlay, never the previous positions
    # full-frame px (integer pixel centres) -> thumbnail space where rerun puts pixel i's centre at i + 0.5
    assert pos2[0] == pytest.approx([(100.0 + 0.5) * SCALE, (502.0 + 0.5) * SCALE])


def test_events_carry_level_and_only_the_frame_they_were_given(rrd: Path) -> None:
    rows = []
    for ch in _chunks(rrd, paths.EVENTS):
        rb = ch.to_record_batch()
        frames = rb.column("frame").to_pylist() if "frame" in rb.schema.names else [None] * rb.num_rows
        rows += list(zip(frames, rb.column("TextLog:text").to_pylist(), rb.column("TextLog:level").to_pylist()))
    rows.sort(key=lambda r: r[1][0])
    assert ([4], ["[alarm] M1: |dx| above 5 mm"], ["ERROR"]) in [
        (None if f is None else [f], t, lv) for f, t, lv in rows
    ]
    haze = [r for r in rows if "haze" in r[1][0]]
    assert haze and haze[0][0] is None and haze[0][2] == ["WARN"]  # no stale frame number from the last frame


def test_blueprint_views_list_every_target_per_axis(rrd: Path) -> None:
    reader = rr.chunk.RrdReader(rrd)
    queries: list[str] = []
    for ch in reader.store(store=reader.blueprints()[0]).stream():
        rb = ch.to_record_batch()
        for name in rb.schema.names:
            if name.endswith("ViewContents:query"):
                for q in rb.column(name).to_pylist():
                    queries += q or []
    for tid, _ in TARGETS:
        assert f"+ /targets/{tid}/corrected/dx_mm" in queries
        assert f"+ /targets/{tid}/raw/dy_mm" in queries
    assert "+ /camera_motion/u2/translation/**" in queries


def test_series_buffer_stays_bounded_and_loses_nothing(tmp_path: Path) -> None:
    path = tmp_path / "small-batches.rrd"
    rec = ViewRecorder("b01", "cam0", TARGETS, f"rrd:{path}", series_batch_frames=4, series_max_latency_s=3600)
    n_series = 4 * 5  # 4 targets x (raw dx, dy + corrected dx, dy, dz)
    peak = 0
    for seq in range(23):
        rec.log_displacements(seq, T0_NS + seq * DT_NS, _disp_rows(seq)[:4])
        peak = max(peak, rec.pending_rows)
    assert 0 < peak <= 4 * n_series
    rec.close()
    assert rec.pending_rows == 0 and rec.rows_sent == 23 * n_series
    assert sorted(_series(path, "targets/M2/corrected/dz_mm")) == list(range(23))


def test_total_pending_rows_cap_forces_a_send(tmp_path: Path) -> None:
    rec = ViewRecorder(
        "b01",
        "cam0",
        TARGETS,
        f"rrd:{tmp_path / 'cap.rrd'}",
        series_batch_frames=10_000,
        series_max_latency_s=3600,
        max_pending_rows=50,
    )
    for seq in range(10):
        rec.log_displacements(seq, T0_NS + seq * DT_NS, _disp_rows(seq)[:4])
        assert rec.pending_rows < 50
    rec.close()


@pytest.mark.parametrize(
    "sink", ["", "rrd:", "grpc:http://host:9876", "grpc:rerun+http://h:1/other", "web:9090", "mqtt:x"]
)
def test_invalid_sinks_are_rejected(sink: str) -> None:
    with pytest.raises(ViewSinkError):
        parse_sink(sink)


def test_valid_sinks_parse() -> None:
    assert parse_sink("rrd:/tmp/x.rrd").target == "/tmp/x.rrd"
    assert parse_sink("grpc:rerun+http://10.0.0.5:9876/proxy").kind == "grpc"
    assert [parse_sink(s).kind for s in ("spawn", "web", "serve")] == ["spawn", "web", "serve"]


def test_bad_input_raises_typed_errors(tmp_path: Path) -> None:
    with ViewRecorder("b01", "cam0", TARGETS, f"rrd:{tmp_path / 'bad.rrd'}") as rec:
        with pytest.raises(ViewInputError, match="JPEG"):
            rec.log_thumbnail(0, T0_NS, b"\x89PNG....", 1920, 1080, 0.1)
        with pytest.raises(ViewInputError, match="dx_mm"):
            rec.log_displacements(
                0,
                T0_NS,
                [{"target_id": "M1", "unit_id": "u1", "method": "paper", "raw_dx_mm": 0, "raw_dy_mm": 0, "dy_mm": 0}],
            )
        with pytest.raises(ViewInputError, match="shape"):
            rec.log_corners(0, T0_NS, {"M1": np.zeros(4)}, {"M1": "ok"}, 0.1)
        with pytest.raises(ViewInputError, match="severity"):
            rec.log_event(T0_NS, "alarm", "panic", "M1", "x")


def test_serve_sink_hosts_a_grpc_server_until_closed() -> None:
    port = free_port()
    rec = ViewRecorder("b01", "cam0", TARGETS, "serve", grpc_port=port, server_memory_limit="32MiB")
    assert rec.uri is not None and f":{port}/proxy" in rec.uri
    with socket.create_connection(("127.0.0.1", port), timeout=2):
        pass  # something listens
    rec.log_displacements(0, T0_NS, _disp_rows(0))
    rec.log_event(T0_NS, "start", "info", "", "view up")
    rec.close()
    rec.close()  # idempotent
