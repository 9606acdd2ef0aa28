"""Parquet sink (DESIGN rules 7-8): layout, idempotent replay, deduplication, row groups, commit protocol."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from store_testdata import (
    S_NS,
    T0_NS,
    T_MIDNIGHT_NS,
    corners_batch,
    displacement_batch,
    events_batch,
    health_batch,
    keys_of,
)

from bridgecam.schemas.messages import SCHEMAS
from bridgecam.store.journal import Journal, segment_name
from bridgecam.store.parquet_sink import (
    COMMIT_LOCK,
    STAGING_DIR,
    ParquetSink,
    parse_part_name,
    part_file_name,
    source_hash,
)

SOURCE = "b01/cam0/compensate-0"
DISP_KEY = ("seq", "t_capture_ns", "target_id", "unit_id", "method")


def _parts(root: Path, stream: str = "displacements") -> list[Path]:
    return sorted((root / f"stream={stream}").rglob("*.parquet"))


def _read_all(root: Path, stream: str = "displacements") -> pa.Table:
    tables = [pq.ParquetFile(p).read() for p in _parts(root, stream)]
    return pa.concat_tables(tables) if tables else pa.table({})


def _journal(tmp_path: Path, stream: str = "displacements", source: str = SOURCE) -> Journal:
    return Journal(tmp_path / "journal", stream, source)


def test_layout_hive_partitions_and_deterministic_names(tmp_path: Path) -> None:
    root = tmp_path / "store"
    j = _journal(tmp_path)
    for seq in range(5):  # T0 + 0..4 s, all before midnight
        j.append(displacement_batch(seq))
    report = ParquetSink(root).flush(j)
    assert report.files_written == 1 and report.rows_written == 15
    [path] = _parts(root)
    rel = path.relative_to(root).as_posix()
    assert rel == (
        "stream=displacements/bridge=b01/camera=cam0/date=2026-12-14/"
        f"part-displacements-000000000000-000000000004-{source_hash(SOURCE)}.parquet"
    )
    assert parse_part_name(path.name).first == 0  # type: ignore[union-attr]
    assert j.sealed_segments() == []  # committed segments are deleted
    assert [p.name for p in (root / STAGING_DIR).iterdir()] == [COMMIT_LOCK]  # no temporary file left behind
    j.close()


def test_segment_spanning_midnight_is_split_by_utc_date(tmp_path: Path) -> None:
    root = tmp_path / "store"
    j = _journal(tmp_path)
    for seq in range(20):  # T0 = 23:59:50Z, so seq 10.. are on the next day
        j.append(displacement_batch(seq))
    ParquetSink(root).flush(j)
    by_date = {p.parent.name: pq.read_table(p).column("seq").to_pylist() for p in _parts(root)}
    assert sorted(by_date) == ["date=2026-12-14", "date=2026-12-15"]
    assert set(by_date["date=2026-12-14"]) == set(range(10))
    assert set(by_date["date=2026-12-15"]) == set(range(10, 20))
    assert T0_NS + 10 * S_NS == T_MIDNIGHT_NS
    j.close()


def test_replaying_the_same_segments_adds_no_rows(tmp_path: Path) -> None:
    """A crash after the Parquet rename but before the segment delete replays the segment: no duplicates."""
    root = tmp_path / "store"
    j = _journal(tmp_path)
    for seq in range(12):
        j.append(displacement_batch(seq))
    seg = j.seal()
    assert seg is not None
    backup = tmp_path / "backup.arrows"
    shutil.copy(seg, backup)
    sink = ParquetSink(root)
    first = sink.commit_segment(seg, delete=False)  # "crash" before the delete
    names = [p.name for p in _parts(root)]
    again = sink.commit_segment(seg)  # restart: the same segment is committed again
    assert first.rows_written == 36 and again.rows_written == 0 and again.duplicates_dropped == 36
    assert again.files_skipped == 2 and [p.name for p in _parts(root)] == names
    shutil.copy(backup, seg)  # and once more from a copy, through a new sink
    assert ParquetSink(root).commit_segment(seg).rows_written == 0
    table = _read_all(root)
    assert keys_of(table) == sorted((s, t) for s in range(12) for t in ("R1", "R2", "M1"))
    j.close()


def test_overlapping_redelivery_is_deduplicated_and_counted(tmp_path: Path) -> None:
    """Rows re-sent after a reconnect (same source, seq, target, unit, method) are dropped, new ones kept."""
    root = tmp_path / "store"
    sink = ParquetSink(root)
    j = _journal(tmp_path)
    for seq in range(8):
        j.append(displacement_batch(seq))
    sink.flush(j)
    for seq in range(5, 12):  # 5..7 again, then 8..11 new; and one duplicate inside this segment
        j.append(displacement_batch(seq))
    j.append(displacement_batch(11))
    # a second method for the same frames is not a duplicate
    j.append(displacement_batch(3, method="full_pose"))
    r = sink.flush(j)
    assert r.duplicates_dropped == 3 * 3 + 3
    assert r.rows_written == 4 * 3 + 3
    table = _read_all(root)
    keys = keys_of(table, DISP_KEY)
    assert len(keys) == len(set(keys)) == 12 * 3 + 3
    assert sink.stats.rows_written == 8 * 3 + 15 and sink.stats.duplicates_dropped == 12
    j.close()


def test_reused_sequence_numbers_with_new_capture_times_are_kept(tmp_path: Path) -> None:
    """A capture restart numbers frames from 0 again: same seq and target, later time, so new data."""
    root = tmp_path / "store"
    sink = ParquetSink(root)
    sink.commit_table(displacement_batch(0), "displacements", SOURCE)
    sink.commit_table(displacement_batch(1), "displacements", SOURCE)
    later = T0_NS + 3600 * S_NS
    r = sink.commit_table(displacement_batch(0, t_ns=later), "displacements", SOURCE)
    assert r.rows_written == 3 and r.duplicates_dropped == 0
    assert sink.commit_table(displacement_batch(0, t_ns=later), "displacements", SOURCE).duplicates_dropped == 3
    table = _read_all(root)
    assert sorted(set(zip(table["seq"].to_pylist(), table["t_capture_ns"].to_pylist(), strict=True))) == [
        (0, T0_NS),
        (0, later),
        (1, T0_NS + S_NS),
    ]


def test_different_sources_are_never_duplicates_of_each_other(tmp_path: Path) -> None:
    root = tmp_path / "store"
    sink = ParquetSink(root)
    for source in ("compensate-0", "compensate-1"):
        j = Journal(tmp_path / "journal", "displacements", source)
        for seq in range(3):
            j.append(displacement_batch(seq))
        sink.flush(j)
        j.close()
    assert len(_parts(root)) == 2 and _read_all(root).num_rows == 18
    assert {parse_part_name(p.name).src for p in _parts(root)} == {  # type: ignore[union-attr]
        source_hash("compensate-0"),
        source_hash("compensate-1"),
    }


def test_same_range_with_new_rows_gets_a_suffixed_name(tmp_path: Path) -> None:
    """Seq 5 committed for R1 only (torn segment), later R2 for seq 5: a second file, nothing overwritten."""
    root = tmp_path / "store"
    sink = ParquetSink(root)
    sink.commit_table(displacement_batch(5, ("R1",)), "displacements", SOURCE)
    sink.commit_table(displacement_batch(5, ("R1", "R2")), "displacements", SOURCE)
    names = {p.name for p in _parts(root)}
    src = source_hash(SOURCE)
    assert names == {part_file_name("displacements", 5, 5, src), part_file_name("displacements", 5, 5, src, 1)}
    assert keys_of(_read_all(root)) == [(5, "R1"), (5, "R2")]


def test_unreadable_file_with_the_target_name_is_overwritten(tmp_path: Path) -> None:
    """An upload cut off by a crash (a truncated file under the final name) does not block or poison the commit."""
    root = tmp_path / "store"
    batch = displacement_batch(1)
    ParquetSink(root).commit_table(batch, "displacements", SOURCE)
    [path] = _parts(root)
    path.write_bytes(path.read_bytes()[:200])
    r = ParquetSink(root).commit_table(batch, "displacements", SOURCE)
    assert r.rows_written == 3 and r.duplicates_dropped == 0
    assert [p.name for p in _parts(root)] == [path.name]
    assert pq.read_table(path).num_rows == 3


def test_row_groups_are_sized_in_bytes(tmp_path: Path) -> None:
    j = _journal(tmp_path)
    batch = displacement_batch(0, [f"T{k:03d}" for k in range(200)], t_ns=T0_NS - 3600 * S_NS)
    j.append(batch)
    bytes_per_row = batch.nbytes / batch.num_rows
    target = 8192
    ParquetSink(tmp_path / "store", row_group_bytes=target).flush(j)
    [path] = _parts(tmp_path / "store")
    md = pq.ParquetFile(path).metadata
    rows = [md.row_group(i).num_rows for i in range(md.num_row_groups)]
    expected_rows = target / bytes_per_row  # about 54 rows of ~150 B
    assert md.num_row_groups > 1 and sum(rows) == 200
    assert abs(rows[0] - expected_rows) <= 1.5  # rows per group follow from bytes, not a row count
    # and the default (64 MiB) keeps 200 rows in one group instead of counting rows
    j.append(batch)
    ParquetSink(tmp_path / "store2").flush(j)
    assert pq.ParquetFile(_parts(tmp_path / "store2")[0]).metadata.num_row_groups == 1
    j.close()


def test_files_carry_compression_statistics_sorting_and_the_arrow_schema(tmp_path: Path) -> None:
    root = tmp_path / "store"
    j = _journal(tmp_path)
    for seq in (3, 1, 2, 0):  # out of order: stored sorted by seq
        j.append(displacement_batch(seq))
    ParquetSink(root, compression="snappy").flush(j)
    [path] = _parts(root)
    pf = pq.ParquetFile(path)
    col = pf.metadata.row_group(0).column(pf.schema_arrow.get_field_index("seq"))
    assert col.compression == "SNAPPY" and col.statistics.has_min_max
    assert (col.statistics.min, col.statistics.max) == (0, 3)
    assert pf.read().column("seq").to_pylist() == [0] * 3 + [1] * 3 + [2] * 3 + [3] * 3
    assert pf.metadata.row_group(0).sorting_columns[0].column_index == pf.schema_arrow.get_field_index("seq")
    schema = pf.schema_arrow
    assert schema.equals(SCHEMAS["displacements"])  # same fields and types
    assert schema.metadata[b"bridgecam.schema"] == b"displacements"
    assert schema.metadata[b"bridgecam.version"] == b"1"
    assert schema.metadata[b"bridgecam.store.source"] == SOURCE.encode()
    ParquetSink(tmp_path / "z").commit_table(displacement_batch(0), "displacements", SOURCE)
    zpf = pq.ParquetFile(_parts(tmp_path / "z")[0])
    assert zpf.metadata.row_group(0).column(0).compression == "ZSTD"  # the default codec
    j.close()


def test_time_ordered_streams_events_and_health(tmp_path: Path) -> None:
    root = tmp_path / "store"
    sink = ParquetSink(root)
    jev = _journal(tmp_path, "events")
    jev.append(events_batch([T0_NS + 5 * S_NS, T0_NS + 1 * S_NS], ["target_lost", "haze"]))
    jev.append(events_batch([T0_NS + 5 * S_NS], ["target_lost"]))  # the same event again
    jev.append(events_batch([T0_NS + 5 * S_NS], ["threshold"]))  # another event at the same time
    r = sink.flush(jev)
    assert r.duplicates_dropped == 1 and r.rows_written == 3
    [ev] = _parts(root, "events")
    assert ev.name == part_file_name("events", T0_NS + S_NS, T0_NS + 5 * S_NS, source_hash(SOURCE), digits=19)
    assert pq.read_table(ev).column("kind").to_pylist() == ["haze", "target_lost", "threshold"]
    jh = _journal(tmp_path, "health")
    for k in range(3):
        jh.append(health_batch(T_MIDNIGHT_NS - S_NS + k * S_NS))
    sink.flush(jh)
    assert [p.parent.name for p in _parts(root, "health")] == ["date=2026-12-14", "date=2026-12-15"]
    jev.close()
    jh.close()


def test_invalid_rows_go_to_the_rejected_file_and_do_not_block(tmp_path: Path) -> None:
    j = _journal(tmp_path)
    good = displacement_batch(1)
    bad_bridge = displacement_batch(2, bridge="b 01/x")  # not an id: would break the partition path
    negative = displacement_batch(-4)
    j.append(good)
    j.append(bad_bridge)
    j.append(negative)
    seg = j.seal()
    assert seg is not None
    r = ParquetSink(tmp_path / "store").commit_segment(seg)
    assert r.rows_written == 3 and r.rows_rejected == 6
    rejected = pa.ipc.open_stream(pa.OSFile(str(tmp_path / "journal" / "rejected" / seg.name))).read_all()
    assert sorted(set(rejected.column("seq").to_pylist())) == [-4, 2]
    assert not seg.exists()
    j.close()


def test_segment_missing_required_columns_is_rejected_whole(tmp_path: Path) -> None:
    j = _journal(tmp_path, "motion")
    j.append(pa.record_batch({"seq": [1, 2], "value": [0.5, 0.25]}))
    seg = j.seal()
    assert seg is not None
    r = ParquetSink(tmp_path / "store").commit_segment(seg)
    assert r.rows_rejected == 2 and r.files_written == 0
    assert (tmp_path / "journal" / "rejected" / seg.name).exists()
    j.close()


def test_torn_sealed_segment_commits_its_intact_prefix(tmp_path: Path) -> None:
    j = _journal(tmp_path)
    for seq in range(3):
        j.append(displacement_batch(seq))
    seg = j.seal()
    assert seg is not None
    data = seg.read_bytes()
    seg.write_bytes(data[: len(data) - 8 - 10])  # lose the EOS marker and the end of the last batch
    r = ParquetSink(tmp_path / "store").commit_segment(seg)
    assert r.rows_written == 6 and r.torn_bytes > 0
    j.close()


def test_commit_pending_commits_every_sealed_segment_in_a_directory(tmp_path: Path) -> None:
    for stream, mk in (("displacements", displacement_batch), ("corners", corners_batch)):
        with Journal(tmp_path / "journal", stream, SOURCE) as j:
            j.append(mk(0))
    part = tmp_path / "journal" / segment_name("displacements", SOURCE, 5, sealed=False)
    part.write_bytes(b"")  # an open segment of a running journal is left alone
    r = ParquetSink(tmp_path / "store").commit_pending(tmp_path / "journal")
    assert r.segments == 2 and r.rows_written == 6
    assert part.exists()


def test_bad_dedup_override_raises(tmp_path: Path) -> None:
    sink = ParquetSink(tmp_path / "store", dedup_keys={"displacements": ("seq", "nope")})
    with pytest.raises(ValueError, match="nope"):
        sink.commit_table(displacement_batch(0), "displacements", SOURCE)
