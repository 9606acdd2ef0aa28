"""The view's memory stays bounded on a long ``rrd`` run: rerun keeps every chunk's metadata for a file's footer
until the file is closed (bench/view_memory.py measured the view growing with it), so the recorder closes its file
after ``rrd_segment_chunks`` chunks and goes on in the next segment. Each segment is a whole recording that rerun's
reader and ``rerun rrd verify`` accept, and together they hold every row once."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
import rerun as rr
from test_view_rrd import (
    DT_NS,
    RERUN_CLI,
    SCALE,
    T0_NS,
    TARGETS,
    P,
    _corners,
    _crop,
    _disp_rows,
    _jpeg,
    _motion_rows,
    _quality,
)

from bridgecam.view.recorder import ViewRecorder, segment_path

BUDGET = 300
FRAMES = 60


def _log_frames(rec: ViewRecorder, n: int) -> list[int]:
    """The test_view_rrd mix for ``n`` frames; returns the recorder's chunk count after every call."""
    after: list[int] = []
    for seq in range(n):
        t = T0_NS + seq * DT_NS
        if seq % 5 == 0:
            rec.log_thumbnail(seq, t, _jpeg(seq), 1920, 1080, SCALE)
            after.append(rec.chunks)
        corners, status = _corners(seq)
        rec.log_corners(seq, t, corners, status, SCALE, quality={tid: _quality(seq) for tid, _ in TARGETS})
        after.append(rec.chunks)
        if seq % 3 == 0:
            for tid, _ in TARGETS:
                rec.log_crop(_crop(tid, seq, corners[tid]), corners[tid], status[tid])
                after.append(rec.chunks)
        rec.log_displacements(seq, t, _disp_rows(seq))
        after.append(rec.chunks)
        rec.log_motion(seq, t, _motion_rows(seq))
        after.append(rec.chunks)
        if seq % 10 == 4:
            rec.log_event(t, "alarm", "alarm", "M1", f"over at {seq}", seq=seq)
            after.append(rec.chunks)
    return after


@pytest.fixture(scope="module")
def segments(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Path], list[int], ViewRecorder]:
    path = tmp_path_factory.mktemp("segments") / "view.rrd"
    stale, other = path.with_name("view.9.rrd"), path.with_name("view.old.rrd")
    stale.write_bytes(b"from an earlier run")
    other.write_bytes(b"not a segment")
    # small series batches: many chunks per frame, so a few dozen frames fill several segments
    rec = ViewRecorder(
        "b01",
        "cam0",
        TARGETS,
        f"rrd:{path}",
        units=["u1", "u2"],
        series_batch_frames=2,
        series_max_latency_s=3600,
        rrd_segment_chunks=BUDGET,
    )
    assert not stale.exists() and other.exists()  # the sink's own old segments go, nothing else
    after = _log_frames(rec, FRAMES)
    rec.close()
    return [Path(p) for p in rec.segments], after, rec


def test_the_chunks_held_for_the_footer_stay_under_the_budget(
    segments: tuple[list[Path], list[int], ViewRecorder],
) -> None:
    files, after, rec = segments
    assert len(files) >= 4, f"{rec.chunks_total} chunks in {len(files)} segments"
    assert max(after) < BUDGET  # after every call: the open segment never reaches its budget
    assert rec.chunks_total > 3 * BUDGET
    assert files == [Path(segment_path(str(files[0]), k)) for k in range(len(files))]
    assert [f.name for f in files[:3]] == ["view.rrd", "view.1.rrd", "view.2.rrd"]


def test_every_segment_verifies_and_is_a_whole_recording(segments: tuple[list[Path], list[int], ViewRecorder]) -> None:
    files, _, _ = segments
    env = {**os.environ, "CI": "1"}
    for f in files:
        res = subprocess.run(
            [str(RERUN_CLI), "rrd", "verify", str(f)], capture_output=True, text=True, env=env, timeout=60, check=False
        )
        assert res.returncode == 0, (f.name, res.stderr)
        reader = rr.chunk.RrdReader(f)
        assert [r.recording_id for r in reader.recordings()] == ["b01/cam0"]
        assert len(reader.blueprints()) == 1
        cols = set(reader.store().schema().column_names())
        # the static data every segment needs to be shown alone: site, annotations, styles of its series
        assert f"/{P.site}:TextDocument:text" in cols, f.name
        assert f"/{P.image}:AnnotationContext:context" in cols, f.name
        if f"/{P.target('M1')}/corrected/dx_mm:Scalars:scalars" in cols:
            assert f"/{P.target('M1')}/corrected/dx_mm:SeriesLines:names" in cols, f.name
        if f"/{P.crop('M1')}/fit:Points2D:positions" in cols:
            assert f"/{P.crop('M1')}/fit:Points2D:radii" in cols, f.name


def _frames(f: Path, entity: str, column: str) -> list[int]:
    out: list[int] = []
    for ch in rr.chunk.RrdReader(f).store().stream():
        if ch.entity_path != "/" + entity:
            continue
        rb = ch.to_record_batch()
        if "frame" in rb.schema.names and column in rb.schema.names:
            out += rb.column("frame").to_pylist()
    return out


def test_the_segments_hold_every_row_once(segments: tuple[list[Path], list[int], ViewRecorder]) -> None:
    files, _, rec = segments
    for entity, column in (
        (f"{P.target('M1')}/corrected/dx_mm", "Scalars:scalars"),
        (P.quality_series("P2", "sigma_px", 1), "Scalars:scalars"),
        (f"{P.prefix}/unit/u1/motion/translation/delta_x_mm", "Scalars:scalars"),
        (P.corners, "Points2D:positions"),
    ):
        frames = [s for f in files for s in _frames(f, entity, column)]
        assert sorted(frames) == list(range(FRAMES)), entity
    crops = sorted(s for f in files for s in _frames(f, P.crop("M2"), "Image:buffer"))
    assert crops == list(range(0, FRAMES, 3))
    events = sorted(s for f in files for s in _frames(f, P.events, "TextLog:text"))
    assert events == list(range(4, FRAMES, 10))
    assert rec.pending_rows == 0


def test_each_segment_names_the_method_in_use(segments: tuple[list[Path], list[int], ViewRecorder]) -> None:
    files, _, _ = segments
    for f in files[:-1]:  # the last one may have begun after the last frame's rows
        assert _frames(f, P.method_log("u1"), "TextLog:text"), f.name


def test_zero_keeps_one_file(tmp_path: Path) -> None:
    rec = ViewRecorder(
        "b01", "cam0", TARGETS, f"rrd:{tmp_path / 'one.rrd'}", series_batch_frames=2, rrd_segment_chunks=0
    )
    after = _log_frames(rec, 20)
    rec.close()
    assert rec.segments == [str(tmp_path / "one.rrd")] and max(after) == rec.chunks_total > BUDGET
