"""Compaction: one file per stream, camera and hour; exactly-once through a crash at every step."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from store_testdata import S_NS, T0_NS, displacement_batch, health_batch, keys_of

from bridgecam.store import compaction
from bridgecam.store.compaction import compact
from bridgecam.store.journal import Journal
from bridgecam.store.parquet_sink import META_SOURCES, STAGING_DIR, ParquetSink, parse_part_name

SOURCE = "b01/cam0/compensate-0"
TARGETS = ("R1", "R2", "M1")
HOUR_NS = 3600 * S_NS
# 2026-12-14T22:59:50Z + k s: the first ten rows fall in hour 22, the rest in hour 23 (all on one date)
T_HOUR_NS = T0_NS - HOUR_NS


def _parts(root: Path, stream: str = "displacements") -> list[Path]:
    return sorted((root / f"stream={stream}").rglob("*.parquet"))


def _read_all(root: Path, stream: str = "displacements") -> pa.Table:
    return pa.concat_tables([pq.ParquetFile(p).read() for p in _parts(root, stream)])


def _fill(root: Path, tmp_path: Path, seqs: range, per_file: int = 4, source: str = SOURCE) -> None:
    """Commit rows of ``seqs`` (one per second from T_HOUR_NS) in files of ``per_file`` frames each."""
    sink = ParquetSink(root)
    with Journal(tmp_path / "journal", "displacements", source) as j:
        for k, seq in enumerate(seqs):
            j.append(displacement_batch(seq, TARGETS, t_ns=T_HOUR_NS + seq * S_NS))
            if (k + 1) % per_file == 0:
                sink.flush(j)
        sink.flush(j)


def _duckdb_keys(root: Path) -> list[tuple[object, ...]]:
    glob = f"{root}/stream=displacements/**/*.parquet"
    return sorted(duckdb.sql(f"select seq, target_id from read_parquet('{glob}', hive_partitioning=true)").fetchall())


def _expected(seqs: range) -> list[tuple[object, ...]]:
    return sorted((s, t) for s in seqs for t in TARGETS)


def test_small_files_merge_into_one_file_per_hour_with_every_row_once(tmp_path: Path) -> None:
    root = tmp_path / "store"
    _fill(root, tmp_path, range(40))
    assert len(_parts(root)) == 10
    rep = compact(ParquetSink(root))
    names = [parse_part_name(p.name) for p in _parts(root)]
    assert sorted(n.hour for n in names if n is not None) == [22, 23]  # one file per hour
    assert rep.files_in == 10 and rep.files_out == 2 and rep.rows_out == 120 and rep.duplicates_dropped == 0
    assert _duckdb_keys(root) == _expected(range(40))
    for p in _parts(root):
        pf = pq.ParquetFile(p)
        t = pf.read()
        pairs = list(zip(t.column("target_id").to_pylist(), t.column("seq").to_pylist(), strict=True))
        assert pairs == sorted(pairs)  # clustered by target, then in sequence order
        idx = pf.schema_arrow.get_field_index("target_id")
        stats = [pf.metadata.row_group(g).column(idx).statistics for g in range(pf.metadata.num_row_groups)]
        assert pf.metadata.num_row_groups == len(TARGETS) and all(st.min == st.max for st in stats)
        hours = {(v // HOUR_NS) % 24 for v in t.column("t_capture_ns").to_pylist()}
        assert hours == {parse_part_name(p.name).hour}
        assert json.loads(t.schema.metadata[META_SOURCES])[SOURCE][0] >= 0
    assert compact(ParquetSink(root)).files_in == 0  # nothing left to do
    assert not [d for d in (root / STAGING_DIR).iterdir() if d.is_dir()]


def test_only_hours_with_new_files_are_rewritten(tmp_path: Path) -> None:
    root = tmp_path / "store"
    _fill(root, tmp_path, range(40))
    compact(ParquetSink(root))
    hour22 = next(p for p in _parts(root) if p.name.endswith("-c22.parquet"))
    inode = hour22.stat().st_ino
    _fill(root, tmp_path, range(40, 48))  # hour 23 only
    rep = compact(ParquetSink(root))
    assert rep.files_in == 3 and rep.files_out == 1
    assert hour22.stat().st_ino == inode  # hour 22 untouched
    assert len(_parts(root)) == 2 and _duckdb_keys(root) == _expected(range(48))


def test_redelivery_after_compaction_adds_no_rows(tmp_path: Path) -> None:
    root = tmp_path / "store"
    _fill(root, tmp_path, range(20))
    compact(ParquetSink(root))
    sink = ParquetSink(root)
    again = pa.Table.from_batches([displacement_batch(s, TARGETS, t_ns=T_HOUR_NS + s * S_NS) for s in range(5, 15)])
    r = sink.commit_table(again, "displacements", SOURCE)
    assert r.rows_written == 0 and r.duplicates_dropped == 30
    assert _duckdb_keys(root) == _expected(range(20))


def test_health_of_many_sources_is_kept_in_one_file_per_hour(tmp_path: Path) -> None:
    root = tmp_path / "store"
    sink = ParquetSink(root)
    for k in range(30):
        for inst in ("capture", "detect", "store"):
            sink.commit_table(
                health_batch(T0_NS - 2 * HOUR_NS + 20 * S_NS + k * S_NS, inst), "health", f"b01/cam0/{inst}-0"
            )
    assert len(_parts(root, "health")) == 90
    compact(sink)
    [merged] = _parts(root, "health")
    t = pq.ParquetFile(merged).read()
    assert t.num_rows == 90 and len(json.loads(t.schema.metadata[META_SOURCES])) == 3
    # a late redelivery from one of the sources is still recognised
    r = sink.commit_table(
        health_batch(T0_NS - 2 * HOUR_NS + 20 * S_NS + 3 * S_NS, "detect"), "health", "b01/cam0/detect-0"
    )
    assert r.rows_written == 0 and r.duplicates_dropped == 1


class Crash(Exception):
    pass


@pytest.mark.parametrize("step", ["staged", "swapped"])
def test_a_failure_between_steps_loses_and_duplicates_nothing(tmp_path: Path, step: str) -> None:
    root = tmp_path / "store"
    _fill(root, tmp_path, range(40))
    before = sorted(p.name for p in _parts(root))

    def fault(s: str) -> None:
        if s == step:
            raise Crash(s)

    with pytest.raises(Crash):
        compact(ParquetSink(root), fault=fault)
    after = sorted(p.name for p in _parts(root))
    assert (after == before) if step == "staged" else (len(after) == 2)  # the old set or the new, never both
    assert _duckdb_keys(root) == _expected(range(40))
    [left] = [d for d in (root / STAGING_DIR).iterdir() if d.is_dir()]  # the staging directory left behind
    sink = ParquetSink(root)  # a new writer recovers first
    assert not left.exists() and compaction.recover(sink) == 0
    compact(sink)
    assert len(_parts(root)) == 2 and _duckdb_keys(root) == _expected(range(40))


_KILL = """
import os, signal, sys
from bridgecam.store.compaction import compact
from bridgecam.store.parquet_sink import ParquetSink
step = sys.argv[2]
def fault(s):
    if s == step:
        os.kill(os.getpid(), signal.SIGKILL)
compact(ParquetSink(sys.argv[1]), fault=fault)
"""


@pytest.mark.parametrize("step", ["staged", "swapped"])
def test_a_killed_compaction_process_loses_and_duplicates_nothing(tmp_path: Path, step: str) -> None:
    root = tmp_path / "store"
    _fill(root, tmp_path, range(40))
    proc = subprocess.run([sys.executable, "-c", _KILL, str(root), step], capture_output=True, timeout=120)
    assert proc.returncode == -9, proc.stderr.decode()
    assert _duckdb_keys(root) == _expected(range(40))
    assert len(_parts(root)) in (10, 2)
    ParquetSink(root)  # a new writer recovers first
    assert not [d for d in (root / STAGING_DIR).iterdir() if d.is_dir()]
    compact(ParquetSink(root))
    assert _duckdb_keys(root) == _expected(range(40)) and len(_parts(root)) == 2


def test_a_reader_during_compaction_sees_every_row_exactly_once(tmp_path: Path) -> None:
    root = tmp_path / "store"
    expected = _expected(range(0))
    counts: list[int] = []
    stop = threading.Event()

    def read() -> None:
        while not stop.is_set():
            try:
                counts.append(len(_duckdb_keys(root)))
            except duckdb.Error:  # a file removed between listing and opening: an error, never a wrong count
                continue

    rounds = 6
    _fill(root, tmp_path, range(12))
    t = threading.Thread(target=read)
    t.start()
    try:
        for _ in range(rounds):
            compact(ParquetSink(root))
    finally:
        stop.set()
        t.join()
    expected = _expected(range(12))
    assert counts and set(counts) == {len(expected)}
    assert _duckdb_keys(root) == expected


def test_commits_and_compaction_of_one_store_exclude_each_other(tmp_path: Path) -> None:
    root = tmp_path / "store"
    _fill(root, tmp_path, range(8))
    errors: list[BaseException] = []

    def commit_more() -> None:
        try:
            _fill(root, tmp_path / "j2", range(8, 48), per_file=2)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    t = threading.Thread(target=commit_more)
    t.start()
    while t.is_alive():
        compact(ParquetSink(root))
    t.join()
    assert not errors
    compact(ParquetSink(root))
    assert _duckdb_keys(root) == _expected(range(48)) and len(_parts(root)) == 2
    assert keys_of(_read_all(root)) == _expected(range(48))
    assert os.listdir(root / STAGING_DIR) == [".commit.lock"]


def test_a_crowded_partition_is_compacted_after_a_commit(tmp_path: Path) -> None:
    root = tmp_path / "store"
    _fill(root, tmp_path, range(12), per_file=1)  # 12 files: 10 in hour 22, 2 in hour 23
    sink = ParquetSink(root)
    paths = [str(p) for p in _parts(root)]
    assert compaction.compact_crowded(sink, paths, max_files=12).files_in == 0
    rep = compaction.compact_crowded(sink, paths, max_files=8)
    assert rep.partitions == 1 and len(_parts(root)) == 2 and _duckdb_keys(root) == _expected(range(12))


def test_without_an_atomic_directory_swap_the_intent_log_keeps_every_row_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "store"
    _fill(root, tmp_path, range(40))

    def no_exchange(a: str, b: str) -> None:
        raise OSError(22, "renameat2(RENAME_EXCHANGE): Invalid argument")  # EINVAL, as on a filesystem without it

    monkeypatch.setattr(compaction, "_exchange", no_exchange)
    monkeypatch.setattr(compaction, "_EXCHANGE_WORKS", {})
    compact(ParquetSink(root))
    assert len(_parts(root)) == 2 and _duckdb_keys(root) == _expected(range(40))
    assert not [d for d in (root / STAGING_DIR).iterdir() if d.is_dir()]
    assert not list((root / compaction.INTENT_DIR).glob("*.json"))
