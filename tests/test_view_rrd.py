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
from bridgecam.view.crops import Crop
from bridgecam.view.paths import CameraPaths
from bridgecam.view.recorder import ViewInputError, ViewRecorder, ViewSinkError, parse_sink, quality_of

RERUN_CLI = Path(sys.executable).parent / "rerun"
TARGETS = [("P1", "reference"), ("M1", "measuring"), ("M2", "measuring"), ("P2", "reference")]
T0_NS = 1_765_700_000_000_000_000
DT_NS = 16_666_667
SCALE = 0.1
P = CameraPaths("b01", "cam0")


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


def _quality(seq: int) -> dict[str, np.ndarray]:
    return quality_of(
        np.array([[0.03, 0.04], [0.06, 0.08]]) * (1 + seq),
        np.array([120.0, 110.0 + seq]),
        np.array([1.2, 1.3]),
        np.array([2.0, 2.5]),
    )


def _crop(tid: str, seq: int, corners: np.ndarray) -> Crop:
    """A 64 x 48 crop whose pixel [0, 0] sits 20 px left of and 24 px above the left corner (rounded)."""
    c = corners if np.all(np.isfinite(corners)) else np.array([[100.0, 500.0], [200.0, 500.0]])
    x0, y0 = int(round(c[0, 0])) - 20, int(round(c[0, 1])) - 24
    return Crop(seq, T0_NS + seq * DT_NS, tid, x0, y0, np.full((48, 64), 30 + seq, np.uint8))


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
        corners, status = _corners(seq)
        quality = {tid: _quality(seq) for tid, _ in TARGETS}
        rec.log_corners(seq, t, corners, status, SCALE, quality=quality)
        if seq % 3 == 0:
            for tid, _ in TARGETS:
                rec.log_crop(_crop(tid, seq, corners[tid]), corners[tid], status[tid])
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
        f"/{P.image}:EncodedImage:blob",
        f"/{P.image}:AnnotationContext:context",
        f"/{P.corners}:Points2D:positions",
        f"/{P.corners}:Points2D:class_ids",
        f"/{P.events}:TextLog:text",
        f"/{P.events}:TextLog:level",
        f"/{P.site}:TextDocument:text",
        f"/{P.prefix}/unit/u1/motion/translation/delta_x_mm:Scalars:scalars",
        f"/{P.prefix}/unit/u1/motion/rotation/rot_x_deg:Scalars:scalars",
        f"/{P.prefix}/unit/u1/motion/quality/reference_rms_px:Scalars:scalars",
    }
    for tid, _ in TARGETS:
        for kind in ("raw", "corrected"):
            for axis in ("dx_mm", "dy_mm"):
                expected.add(f"/{P.target(tid)}/{kind}/{axis}:Scalars:scalars")
                expected.add(f"/{P.target(tid)}/{kind}/{axis}:SeriesLines:names")
        expected.add(f"/{P.target(tid)}/corrected/dz_mm:Scalars:scalars")
    assert expected <= cols, sorted(expected - cols)
    for tid, _ in TARGETS:
        for field in ("sigma_px", "blur_px", "contrast_dn", "residual_dn"):
            expected.add(f"/{P.quality_series(tid, field, 1)}:Scalars:scalars")
        expected |= {
            f"/{P.crop(tid)}:Image:buffer",
            f"/{P.crop(tid)}/fit:Points2D:positions",
            f"/{P.crop(tid)}/fit:LineStrips2D:strips",
            f"/{P.crop(tid)}/fit:Boxes2D:half_sizes",
        }
    expected.add(f"/{P.method_log('u1')}:TextLog:text")
    assert {"frame", "capture_time"} <= cols


def test_rerun_cli_verifies_the_file(rrd: Path) -> None:
    env = {**os.environ, "CI": "1"}  # CI set: rerun's analytics pipeline stays off (re_analytics)
    res = subprocess.run(
        [str(RERUN_CLI), "rrd", "verify", str(rrd)], capture_output=True, text=True, env=env, timeout=60, check=False
    )
    assert res.returncode == 0, res.stderr


def test_series_values_arrive_per_frame_with_nan_gaps_kept(rrd: Path) -> None:
    got = _series(rrd, f"{P.target('M1')}/corrected/dx_mm")
    assert sorted(got) == list(range(12))
    for seq, v in got.items():
        want = _dx("M1", seq)
        assert (math.isnan(v) and math.isnan(want)) or v == pytest.approx(want)
    raw = _series(rrd, f"{P.target('M1')}/raw/dx_mm")
    assert raw[2] == pytest.approx(2 * _dx("M1", 2))
    dy = _series(rrd, f"{P.target('P1')}/corrected/dy_mm")
    assert math.isnan(dy[3]) and dy[4] == pytest.approx(0.25)  # None in the row -> NaN, not dropped or held


def test_other_methods_and_second_units_get_their_own_series(rrd: Path) -> None:
    assert set(_series(rrd, f"{P.target('M1')}/alt/paper/corrected/dx_mm").values()) == {9.0}
    assert set(_series(rrd, f"{P.target('P2')}/units/u2/full_pose/corrected/dx_mm").values()) == {7.0}
    # the primary series of those targets are untouched by the extra rows
    assert _series(rrd, f"{P.target('M1')}/corrected/dx_mm")[2] == pytest.approx(_dx("M1", 2))
    assert _series(rrd, f"{P.target('P2')}/corrected/dx_mm")[2] == pytest.approx(_dx("P2", 2))


def test_lost_targets_are_not_drawn_and_an_all_lost_frame_clears_the_overlay(rrd: Path) -> None:
    per_frame: dict[int, tuple[list, list]] = {}
    for ch in _chunks(rrd, P.corners):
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
    for ch in _chunks(rrd, P.events):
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
        assert f"+ /{P.target(tid)}/corrected/dx_mm" in queries
        assert f"+ /{P.target(tid)}/raw/dy_mm" in queries
    assert f"+ /{P.prefix}/unit/u2/motion/translation/**" in queries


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
    assert sorted(_series(path, f"{P.target('M2')}/corrected/dz_mm")) == list(range(23))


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


def _rows(path: Path, entity: str, column: str) -> dict[int, object]:
    """frame -> the value of ``column`` logged at ``entity`` (the static row left out)."""
    out: dict[int, object] = {}
    for ch in _chunks(path, entity):
        rb = ch.to_record_batch()
        if "frame" not in rb.schema.names or column not in rb.schema.names:
            continue
        for f, v in zip(rb.column("frame").to_pylist(), rb.column(column).to_pylist()):
            out[f] = v
    return out


def test_crops_carry_fitted_corners_edge_and_corner_windows_in_crop_pixels(rrd: Path) -> None:
    crop = P.crop("M1")
    images = _rows(rrd, crop, "Image:buffer")
    assert sorted(images) == [0, 3, 6, 9]  # every third frame, as logged
    pts = _rows(rrd, f"{crop}/fit", "Points2D:positions")
    c = _corners(3)[0]["M1"]
    x0, y0 = round(c[0, 0]) - 20, round(c[0, 1]) - 24
    # full-frame px -> crop px with rerun's pixel centre at i + 0.5
    np.testing.assert_allclose(
        pts[3], [[c[0, 0] - x0 + 0.5, c[0, 1] - y0 + 0.5], [c[1, 0] - x0 + 0.5, c[1, 1] - y0 + 0.5]]
    )
    # the corner-fit window of detect: (2R+1)^2 px centred on the rounded corner, R = min(0.4 D, D/2 - 3, 24)
    half = _rows(rrd, f"{crop}/fit", "Boxes2D:half_sizes")[3]
    centres = _rows(rrd, f"{crop}/fit", "Boxes2D:centers")[3]
    np.testing.assert_allclose(half, [[24.5, 24.5], [24.5, 24.5]])  # D = 100 px -> R = 24
    np.testing.assert_allclose(centres[0], [round(c[0, 0]) - x0 + 0.5, round(c[0, 1]) - y0 + 0.5])
    # the edge through both corners, clipped to the 64 x 48 crop
    strip = _rows(rrd, f"{crop}/fit", "LineStrips2D:strips")[3][0]
    np.testing.assert_allclose(strip, [[0.0, 24.5], [64.0, 24.5]])


def test_a_lost_target_crop_is_shown_bare_never_with_old_corners(rrd: Path) -> None:
    crop = P.crop("M2")  # M2 is lost on seq % 4 == 1: seq 9 is a crop frame
    assert 9 in _rows(rrd, crop, "Image:buffer")
    assert _rows(rrd, f"{crop}/fit", "Points2D:positions")[9] == []
    assert _rows(rrd, f"{crop}/fit", "Boxes2D:half_sizes")[9] == []
    assert len(_rows(rrd, f"{crop}/fit", "Points2D:positions")[6]) == 2


def test_fit_quality_series_per_target_and_corner(rrd: Path) -> None:
    sig = _series(rrd, P.quality_series("M1", "sigma_px", 1))
    assert sorted(sig) == list(range(12))
    assert sig[2] == pytest.approx(3 * math.hypot(0.06, 0.08))
    assert _series(rrd, P.quality_series("P1", "contrast_dn", 1))[5] == pytest.approx(115.0)
    assert set(_series(rrd, P.quality_series("M2", "residual_dn", 0)).values()) == {2.0}


def test_chosen_method_is_logged_per_unit_when_it_changes(rrd: Path) -> None:
    texts = _rows(rrd, P.method_log("u1"), "TextLog:text")
    assert texts == {0: ["u1: full_pose"]}  # once: the method never changed


def test_a_per_record_chosen_method_field_is_used_when_present(tmp_path: Path) -> None:
    path = tmp_path / "chosen.rrd"
    with ViewRecorder("b01", "cam0", TARGETS, f"rrd:{path}", units=["u1"], method="full_pose") as rec:
        for seq in range(4):
            rows = _disp_rows(seq)[:4]
            chosen = "paper" if seq >= 2 else "full_pose"
            rec.log_displacements(seq, T0_NS + seq * DT_NS, [{**r, "chosen_method": chosen} for r in rows])
    assert _rows(path, P.method_log("u1"), "TextLog:text") == {0: ["u1: full_pose"], 2: ["u1: full_pose -> paper"]}


def test_several_bridges_and_cameras_share_one_recording_with_a_tab_each(tmp_path: Path) -> None:
    path = tmp_path / "network.rrd"
    with ViewRecorder("b01", "cam0", TARGETS, f"rrd:{path}", units=["u1"], recording_id="network") as rec:
        rec.add_camera("b01", "cam1", [("R1", "reference"), ("M9", "measuring")], units=["u9"])
        rec.add_camera("b02", "cam0", [("M1", "measuring")])
        for seq in range(3):
            t = T0_NS + seq * DT_NS
            rec.log_displacements(seq, t, _disp_rows(seq)[:4])
            rec.log_displacements(seq, t, [{**_disp_rows(seq)[1], "target_id": "M9", "unit_id": "u9"}], camera="cam1")
            rec.log_displacements(seq, t, [{**_disp_rows(seq)[1], "dx_mm": 42.0}], bridge="b02", camera="cam0")
        rec.log_event(t, "alarm", "alarm", "M1", "over", seq=2, bridge="b02", camera="cam0")
        with pytest.raises(ViewInputError, match="b03/cam0"):
            rec.log_event(t, "alarm", "alarm", "M1", "over", bridge="b03", camera="cam0")
    reader = rr.chunk.RrdReader(path)
    assert [r.recording_id for r in reader.recordings()] == ["network"]
    b02 = CameraPaths("b02", "cam0")
    assert set(_series(path, b02.target_series("M1", "corrected", "dx_mm")).values()) == {42.0}
    assert sorted(_series(path, CameraPaths("b01", "cam1").target_series("M9", "raw", "dx_mm"))) == [0, 1, 2]
    assert _rows(path, b02.events, "TextLog:text") == {2: ["[alarm] M1: over"]}
    entities = {ch.entity_path for ch in reader.store().stream()}
    assert {e.split("/")[2] for e in entities if e.startswith("/bridge/")} == {"b01", "b02"}
    # the last blueprint sent has a tab per camera, each with the camera's own crop views
    names: list[str] = []
    queries: list[str] = []
    for bp in reader.blueprints():
        for ch in reader.store(store=bp).stream():
            rb = ch.to_record_batch()
            for n in rb.schema.names:
                if n.endswith(":display_name"):
                    names += [x[0] if isinstance(x, list) else x for x in rb.column(n).to_pylist() if x]
                if n.endswith("ViewContents:query"):
                    for q in rb.column(n).to_pylist():
                        queries += q or []
    assert {"b01/cam0", "b01/cam1", "b02/cam0"} <= set(names)
    assert f"+ /{CameraPaths('b01', 'cam1').crop('M9')}/**" not in queries  # crop views use $origin
    assert any(q == "+ $origin/**" for q in queries)
