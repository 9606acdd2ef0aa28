"""`bridgecam view --from-store` replays a stored period of a bridge from the Parquet lake alone: every camera
in one recording, series per target, the event log, stored thumbnails and crops with their fitted corners,
only the rows of the period, and a peak memory that does not grow with the period's length."""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from bridgecam.schemas import messages
from bridgecam.schemas.types import FrameObservations, TargetObservation, TargetStatus
from bridgecam.store.crops import CropKeeper
from bridgecam.store.parquet_sink import ParquetSink
from bridgecam.view.paths import CameraPaths

PY = sys.executable
ENV = {**os.environ, "CI": "1"}
T0_NS = int(dt.datetime(2026, 12, 15, 10, 0, tzinfo=dt.UTC).timestamp()) * 1_000_000_000
DT_NS = 40_000_000  # 25 fps
TARGETS = {"cam0": [("R1", "reference"), ("M1", "measuring"), ("R2", "reference")], "cam1": [("M7", "measuring")]}


def _with_ids(batch: pa.RecordBatch, bridge: str, camera: str) -> pa.Table:
    t = pa.Table.from_batches([batch])
    if "bridge" not in t.schema.names:
        t = t.append_column("bridge", pa.array([bridge] * t.num_rows, pa.string()))
        t = t.append_column("camera", pa.array([camera] * t.num_rows, pa.string()))
    return t


def _corner_xy(k: int, seq: int) -> np.ndarray:
    return np.array([[200.0 + 300 * k + 0.01 * seq, 400.25], [300.0 + 300 * k + 0.01 * seq, 400.25]])


def write_lake(root: Path, n_frames: int, *, pixels: bool, cameras: tuple[str, ...] = ("cam0", "cam1")) -> int:
    """A lake of ``n_frames`` per camera through the store's own ParquetSink (small row groups); returns rows."""
    sink = ParquetSink(root, row_group_bytes=256 * 1024)
    total = 0
    seq = np.arange(n_frames, dtype=np.int64)
    t = T0_NS + seq * DT_NS
    for cam in cameras:
        src = f"b01/{cam}/test"
        tids = TARGETS[cam]
        n = len(tids)
        disp_cols: dict[str, object] = {
            "bridge": ["b01"] * (2 * n * n_frames),
            "camera": [cam] * (2 * n * n_frames),
        }
        rows = []
        for method, gain in (("full_pose", 1.0), ("none", 2.0)):
            for k, (tid, role) in enumerate(tids):
                rows.append((method, tid, role, gain * (0.001 * seq + k)))
        disp = {
            "seq": np.concatenate([seq] * len(rows)),
            "t_capture_ns": np.concatenate([t] * len(rows)),
            "target_id": sum(([r[1]] * n_frames for r in rows), []),
            "unit_id": ["u1"] * (len(rows) * n_frames),
            "role": sum(([r[2]] * n_frames for r in rows), []),
            "method": sum(([r[0]] * n_frames for r in rows), []),
        }
        values = np.concatenate([r[3] for r in rows])
        table_cols = []
        for f in messages.DISPLACEMENTS:
            if f.name in disp_cols:
                table_cols.append(pa.array(disp_cols[f.name], f.type))
            elif f.name in disp:
                table_cols.append(pa.array(disp[f.name], f.type))
            elif f.name in ("dx_mm", "raw_dx_mm"):
                table_cols.append(pa.array(values * (2.0 if f.name == "raw_dx_mm" else 1.0), f.type))
            elif pa.types.is_floating(f.type):
                table_cols.append(pa.array(np.full(values.size, 0.5), f.type))
            else:
                table_cols.append(pa.array(np.zeros(values.size, np.int64), f.type))
        total += sink.commit_table(
            pa.Table.from_arrays(table_cols, schema=messages.DISPLACEMENTS), "displacements", src
        ).rows_written
        mcols = []
        for f in messages.MOTION:
            if f.name == "bridge":
                mcols.append(pa.array(["b01"] * n_frames, f.type))
            elif f.name == "camera":
                mcols.append(pa.array([cam] * n_frames, f.type))
            elif f.name == "seq":
                mcols.append(pa.array(seq, f.type))
            elif f.name == "t_capture_ns":
                mcols.append(pa.array(t, f.type))
            elif f.name == "unit_id":
                mcols.append(pa.array(["u1"] * n_frames, f.type))
            elif f.name == "method":
                mcols.append(pa.array(["full_pose"] * n_frames, f.type))
            else:
                mcols.append(pa.array(0.01 * seq, f.type))
        total += sink.commit_table(pa.Table.from_arrays(mcols, schema=messages.MOTION), "motion", src).rows_written
        ccols = []
        nc = n * n_frames
        for f in messages.CORNERS:
            name = f.name
            if name in ("bridge", "camera"):
                ccols.append(pa.array([{"bridge": "b01", "camera": cam}[name]] * nc, f.type))
            elif name == "seq":
                ccols.append(pa.array(np.repeat(seq, n), f.type))
            elif name in ("t_capture_ns", "t_detect_ns"):
                ccols.append(pa.array(np.repeat(t, n), f.type))
            elif name == "target_id":
                ccols.append(pa.array([tid for _ in range(n_frames) for tid, _ in tids], f.type))
            elif name == "status":
                ccols.append(pa.array(np.zeros(nc, np.int8), f.type))
            elif name == "status_name":
                ccols.append(pa.array([TargetStatus.OK.name] * nc, f.type))
            elif name.endswith(("_x_px", "_y_px")) and not name[3:].startswith("s"):
                corner, axis = int(name[1]), 0 if "_x_" in name else 1
                xy = np.array([_corner_xy(k, s)[corner, axis] for s in seq for k in range(n)])
                ccols.append(pa.array(xy, f.type))
            elif name.endswith("contrast_dn"):
                ccols.append(pa.array(np.full(nc, 100.0 + int(name[1])), f.type))
            else:
                ccols.append(pa.array(np.full(nc, 0.02), f.type))
        total += sink.commit_table(pa.Table.from_arrays(ccols, schema=messages.CORNERS), "corners", src).rows_written
        ev = messages.events_table(
            [
                messages.Event(
                    "alarm", tids[0][0], "|dx| above 5 mm", "alarm", seq=n_frames // 2, t_ns=int(t[n_frames // 2])
                )
            ],
            "b01",
            cam,
            "compensate",
        )
        total += sink.commit_table(ev, "events", src).rows_written
        if pixels and cam == "cam0":
            jpeg = bytes.fromhex("ffd8ffe000104a46494600010100000100010000ffd9")
            for s in range(0, n_frames, 30):
                th = messages.thumbnail_batch(jpeg, s, int(t[s]), "cap", 1920, 1080, 0.1)
                total += sink.commit_table(_with_ids(th, "b01", cam), "thumbnails", src).rows_written
            # the crops the store keeps: capture's rois through the store's own CropKeeper (every frame here, 25 Hz;
            # noise, so the PNGs do not compress away and the pixels dominate the lake)
            keeper = CropKeeper(rate_hz=25.0)
            rng = np.random.default_rng(3)
            for s0 in range(0, n_frames, 1000):  # committed in pieces: the writer's memory stays small too
                crops_rows = []
                for s in range(s0, min(n_frames, s0 + 1000)):
                    crops = []
                    for k, (tid, _) in enumerate(tids):
                        c = _corner_xy(k, s)
                        px = rng.integers(40 + k, 60 + k, (30, 140), dtype=np.uint8)
                        crops.append(messages.RoiCrop(tid, int(c[0, 0]) - 20, 385, px))
                    obs = FrameObservations(s, int(t[s]), {
                        tid: TargetObservation(tid, TargetStatus.OK, _corner_xy(k, s)) for k, (tid, _) in enumerate(tids)
                    })  # fmt: skip
                    keeper.on_corners(messages.corners_table(obs, "b01", cam))
                    crops = [
                        messages.RoiCrop(f"r{k}", c.x0, c.y0, c.pixels) for k, c in enumerate(crops)
                    ]  # capture's ids
                    kept = keeper.take(messages.roi_batch(crops, s, int(t[s]), "cap", 1920, 1080), "b01", cam)
                    assert kept is not None and kept.num_rows == n
                    crops_rows.append(pa.Table.from_batches([kept]))
                total += sink.commit_table(pa.concat_tables(crops_rows), "crops", src).rows_written
    return total


def _iso(t_ns: int) -> str:
    """ISO 8601 UTC with microseconds, computed in integers (a float timestamp loses the last digits)."""
    s, ns = divmod(t_ns, 1_000_000_000)
    assert ns % 1000 == 0
    return dt.datetime.fromtimestamp(s, dt.UTC).replace(microsecond=ns // 1000).isoformat().replace("+00:00", "Z")


def _view(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, "-m", "bridgecam.common.cli", "view", *args], capture_output=True, text=True, env=ENV, timeout=300
    )


@pytest.fixture(scope="module")
def replayed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("replay")
    write_lake(work / "store", 90, pixels=True)
    out = work / "replay.rrd"
    # the period: frames 15 .. 74 (2.4 s at 25 fps), the lake holds 0 .. 89
    p = _view(
        "--from-store", str(work / "store"), "--bridge", "b01",
        "--from", _iso(T0_NS + 15 * DT_NS), "--to", str(T0_NS + 75 * DT_NS),
        "--sink", f"rrd:{out}", "--crop-rate-hz", "2",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    return out


def _frames(path: Path, entity: str, column: str = "Scalars:scalars") -> dict[int, object]:
    out: dict[int, object] = {}
    for ch in rr.chunk.RrdReader(path).store().stream():
        if ch.entity_path != "/" + entity:
            continue
        rb = ch.to_record_batch()
        if "frame" in rb.schema.names and column in rb.schema.names:
            for f, v in zip(rb.column("frame").to_pylist(), rb.column(column).to_pylist()):
                out[f] = v
    return out


def test_replay_holds_every_camera_of_the_bridge_in_one_recording(replayed: Path) -> None:
    reader = rr.chunk.RrdReader(replayed)
    assert [r.recording_id for r in reader.recordings()] == ["b01"]
    res = subprocess.run([str(Path(PY).parent / "rerun"), "rrd", "verify", str(replayed)], capture_output=True, env=ENV)
    assert res.returncode == 0, res.stderr
    for cam, tids in TARGETS.items():
        p = CameraPaths("b01", cam)
        for tid, _ in tids:
            got = _frames(replayed, p.target_series(tid, "corrected", "dx_mm"))
            assert sorted(got) == list(range(15, 75)), (cam, tid)  # only the period
            assert sorted(_frames(replayed, p.quality_series(tid, "sigma_px", 0))) == list(range(15, 75))


def test_replayed_values_are_the_stored_ones(replayed: Path) -> None:
    p = CameraPaths("b01", "cam0")
    dx = _frames(replayed, p.target_series("M1", "corrected", "dx_mm"))
    raw = _frames(replayed, p.target_series("M1", "raw", "dx_mm"))
    assert dx[20] == [pytest.approx(0.001 * 20 + 1)]
    assert raw[20] == [pytest.approx(2 * (0.001 * 20 + 1))]  # raw of the primary (first stored) method
    alt = _frames(replayed, p.target_series("M1", "corrected", "dx_mm", method="none"))
    assert alt[20] == [pytest.approx(2.0 * (0.001 * 20 + 1))]
    assert _frames(replayed, p.quality_series("M1", "sigma_px", 1))[30] == [pytest.approx(math.hypot(0.02, 0.02))]
    assert _frames(replayed, p.quality_series("M1", "contrast_dn", 1))[30] == [pytest.approx(101.0)]
    assert _frames(replayed, p.motion_series("u1", "delta_x_mm"))[40] == [pytest.approx(0.4)]
    assert _frames(replayed, p.method_log("u1"), "TextLog:text") == {15: ["u1: full_pose"]}


def test_replay_logs_events_on_the_series_timeline(replayed: Path) -> None:
    p = CameraPaths("b01", "cam1")
    assert _frames(replayed, p.events, "TextLog:text") == {45: ["[alarm] M7: |dx| above 5 mm"]}


def test_stored_crops_are_decimated_and_drawn_with_the_corners_of_their_frame(replayed: Path) -> None:
    p = CameraPaths("b01", "cam0")
    crops = _frames(replayed, p.crop("M1"), "Image:buffer")
    assert sorted(crops) == [15, 28, 41, 54, 67]  # one per >= 0.5 s of capture time (2 Hz) from frame 15
    pts = _frames(replayed, p.crop_fit("M1"), "Points2D:positions")
    c = _corner_xy(1, 41)
    x0, y0 = int(c[0, 0]) - 20, 385
    np.testing.assert_allclose(
        pts[41], [[c[0, 0] - x0 + 0.5, c[0, 1] - y0 + 0.5], [c[1, 0] - x0 + 0.5, c[1, 1] - y0 + 0.5]]
    )
    assert len(np.asarray(crops[15]).reshape(-1)) == 30 * 140  # the stored crop, whole
    # both fitted edges through each corner (the lake's corners carry angles of 0.02 rad): four segments, each
    # across its corner-fit window, through its corner
    strips = _frames(replayed, p.crop_fit("M1"), "LineStrips2D:strips")[41]
    assert len(strips) == 4
    for k, seg in enumerate(strips):
        a, b = np.asarray(seg, dtype=np.float64)
        corner = np.asarray(pts[41][k // 2])
        d = b - a
        # through the corner, at the stored angle (rerun keeps float32 positions)
        assert abs(d[0] * (corner - a)[1] - d[1] * (corner - a)[0]) / np.hypot(*d) < 1e-3
        assert math.atan2(d[1], d[0]) % math.pi == pytest.approx(0.02, abs=1e-5)
    assert sorted(_frames(replayed, p.image, "EncodedImage:blob")) == [30, 60]
    # cam1 kept no pixels: its series replay all the same
    assert _frames(replayed, CameraPaths("b01", "cam1").crop("M7"), "Image:buffer") == {}


def test_bad_replay_arguments_are_clear_errors(tmp_path: Path) -> None:
    write_lake(tmp_path / "store", 3, pixels=False, cameras=("cam1",))
    p = _view("--from-store", str(tmp_path / "store"), "--bridge", "b09", "--from", "0", "--to", "10")
    assert p.returncode != 0 and "b09" in p.stderr
    p = _view("--from-store", str(tmp_path / "store"), "--bridge", "b01", "--from", "10", "--to", "5")
    assert p.returncode != 0 and "empty period" in p.stderr
    p = _view("--from-store", str(tmp_path / "store"), "--bridge", "b01", "--from", "yesterday", "--to", "5")
    assert p.returncode != 0 and "ISO 8601" in p.stderr


_MEASURE = """
import json, resource, sys
from bridgecam.view.replay import replay_store
r = replay_store(sys.argv[1], "b01", 0, 2**62, "rrd:" + sys.argv[2], batch_rows=2048, crop_rate_hz=2)
print(json.dumps({"maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "rows": r.rows}))
"""


def _measure(root: Path, out: Path) -> dict[str, object]:
    p = subprocess.run([PY, "-c", _MEASURE, str(root), str(out)], capture_output=True, text=True, env=ENV, timeout=600)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_replay_memory_does_not_grow_with_the_period(tmp_path: Path) -> None:
    small_n, big_n = 600, 6_000
    write_lake(tmp_path / "small", small_n, pixels=True, cameras=("cam0",))
    write_lake(tmp_path / "big", big_n, pixels=True, cameras=("cam0",))
    small = _measure(tmp_path / "small", tmp_path / "small.rrd")
    big = _measure(tmp_path / "big", tmp_path / "big.rrd")
    assert big["rows"]["displacements"] == 6 * big_n and big["rows"]["crops"] == 3 * big_n  # everything was read
    # loaded whole, the big lake's streams would take ~10x the small one's memory (crops alone: 3 PNGs of
    # about 4 KB per frame = 70 MB); the replay's peak grows by less than a few batches
    grown_mb = (int(big["maxrss_kb"]) - int(small["maxrss_kb"])) / 1024
    assert grown_mb < 40, (small, big)
