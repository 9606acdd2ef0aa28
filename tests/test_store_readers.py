"""The committed store read by independent readers (DuckDB, Polars) and by the history query.

DuckDB and Polars share no Parquet code with pyarrow, so these tests check the files themselves: the
documented columns and types, every appended row exactly once after a replay, one folder per UTC date.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import duckdb
import polars as pl
import pyarrow as pa
import pytest
from store_testdata import (
    DOC_ROOT,
    S_NS,
    T0_NS,
    T_MIDNIGHT_NS,
    corners_batch,
    displacement_batch,
    doc_schema_lines,
    events_batch,
    health_batch,
    motion_batch,
    run_doc_example,
)

from bridgecam.schemas.messages import SCHEMAS
from bridgecam.store.fs import filesystem_for
from bridgecam.store.history import StoreQueryError, query_history
from bridgecam.store.journal import Journal
from bridgecam.store.parquet_sink import ParquetSink

STORED = ("corners", "displacements", "motion", "events", "health")
TARGETS = ("R1", "R2", "M1")
N_SEQ = 20  # 1 Hz from 23:59:50Z: seq 0-9 on 2026-12-14, 10-19 on 2026-12-15

DUCKDB_TYPES = {"string": "VARCHAR", "int64": "BIGINT", "int32": "INTEGER", "int8": "TINYINT", "double": "DOUBLE"}
POLARS_TYPES = {"string": pl.String, "int64": pl.Int64, "int32": pl.Int32, "int8": pl.Int8, "double": pl.Float64}


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store with every stored stream; displacements are replayed once (no duplicates expected)."""
    base = tmp_path_factory.mktemp("readers")
    root = base / "store"
    sink = ParquetSink(root)
    jd = Journal(base / "journal", "displacements", "b01/cam0/compensate-0", roll_bytes=6000)
    for seq in range(N_SEQ):
        jd.append(displacement_batch(seq, TARGETS))
    for seq in range(0, N_SEQ, 5):
        jd.append(displacement_batch(seq, ("M1",), method="full_pose"))
    jd.seal()
    copies = base / "copies"
    copies.mkdir()
    for seg in jd.sealed_segments():
        shutil.copy(seg, copies / seg.name)
    sink.commit_sealed(jd)
    for seg in copies.iterdir():  # replay every segment
        shutil.move(seg, base / "journal" / seg.name)
    assert sink.commit_pending(base / "journal").rows_written == 0
    jd.close()
    for stream, batches in (
        ("corners", [corners_batch(s) for s in range(N_SEQ)]),
        ("motion", [motion_batch(s, ("U1", "U2")) for s in range(N_SEQ)]),
        ("events", [events_batch([T0_NS + 3 * S_NS, T0_NS + 12 * S_NS], ["target_lost", "haze"])]),
        ("health", [health_batch(T0_NS + k * S_NS) for k in range(0, N_SEQ, 4)]),
    ):
        with Journal(base / "journal", stream, "b01/cam0/svc") as j:
            for b in batches:
                j.append(b)
            sink.flush(j)
    return root


def _rows(sql: str) -> list[tuple[Any, ...]]:
    rel = duckdb.sql(sql)
    assert rel is not None
    return rel.fetchall()


def _glob(root: Path, stream: str) -> str:
    return f"{root}/stream={stream}/**/*.parquet"


@pytest.mark.parametrize("stream", STORED)
def test_duckdb_sees_the_documented_columns_and_types(store: Path, stream: str) -> None:
    rows = _rows(f"DESCRIBE SELECT * FROM read_parquet('{_glob(store, stream)}', hive_partitioning = true)")
    got = {name: typ for name, typ, *_ in rows}
    expected = {f.name: DUCKDB_TYPES[str(f.type)] for f in SCHEMAS[stream]}
    assert {k: got[k] for k in expected} == expected
    assert got["date"] == "DATE"
    assert set(got) - set(expected) == {"date", "stream"}  # hive columns from the path, nothing else


@pytest.mark.parametrize("stream", STORED)
def test_polars_sees_the_documented_columns_and_types(store: Path, stream: str) -> None:
    schema = pl.scan_parquet(f"{store}/stream={stream}/", hive_partitioning=True).collect_schema()
    expected = {f.name: POLARS_TYPES[str(f.type)] for f in SCHEMAS[stream]}
    assert dict(schema) == {**expected, "date": pl.Date}


def test_docs_column_lists_match_the_message_schemas() -> None:
    doc = doc_schema_lines()
    assert set(doc) == set(STORED)
    for stream, cols in doc.items():
        assert cols == [(f.name, str(f.type)) for f in SCHEMAS[stream]]


def test_every_appended_row_is_present_exactly_once(store: Path) -> None:
    q = f"""SELECT count(*), count(DISTINCT (seq, target_id, unit_id, method))
            FROM read_parquet('{_glob(store, "displacements")}', hive_partitioning = true)"""
    [(n, distinct)] = _rows(q)
    assert n == distinct == N_SEQ * len(TARGETS) + N_SEQ // 5
    df = pl.scan_parquet(f"{store}/stream=displacements/", hive_partitioning=True).collect()
    got = sorted(zip(df["seq"], df["target_id"], df["method"], strict=True))
    want = sorted(
        [(s, t, "paper") for s in range(N_SEQ) for t in TARGETS] + [(s, "M1", "full_pose") for s in range(0, N_SEQ, 5)]
    )
    assert got == want
    # values survive exactly (the builder derives every float from seq and target)
    row = df.filter((pl.col("seq") == 7) & (pl.col("target_id") == "R2") & (pl.col("method") == "paper"))
    assert row["raw_dx_mm"].item() == displacement_batch(7, TARGETS).column("raw_dx_mm")[1].as_py()


def test_rows_are_partitioned_by_utc_date(store: Path) -> None:
    q = f"""SELECT date, min(seq), max(seq), min(t_capture_ns) >= {T_MIDNIGHT_NS}
            FROM read_parquet('{_glob(store, "corners")}', hive_partitioning = true) GROUP BY date ORDER BY date"""
    assert [(str(d), lo, hi, after) for d, lo, hi, after in _rows(q)] == [
        ("2026-12-14", 0, 9, False),
        ("2026-12-15", 10, 19, True),
    ]
    events = _rows(
        f"SELECT date, kind FROM read_parquet('{_glob(store, 'events')}', hive_partitioning = true) ORDER BY t_ns"
    )
    assert [(str(d), k) for d, k in events] == [("2026-12-14", "target_lost"), ("2026-12-15", "haze")]


def test_docs_local_examples_run(store: Path) -> None:
    repl = {DOC_ROOT: str(store)}
    rows = run_doc_example("duckdb-local", repl)
    assert [(str(d), t, n) for d, t, n, *_ in rows] == [  # type: ignore[attr-defined]
        (d, t, 10) for d in ("2026-12-14", "2026-12-15") for t in sorted(TARGETS)
    ]
    df = run_doc_example("polars-local", repl)
    assert isinstance(df, pl.DataFrame) and df.columns == ["date", "seq", "t_capture_ns", "dx_mm", "dy_mm", "flags"]
    assert df.height == N_SEQ + N_SEQ // 5 and df["t_capture_ns"].is_sorted()
    table = run_doc_example("history-local", repl)
    assert isinstance(table, pa.Table)
    assert table.column("seq").to_pylist() == [5, 5, 6, 7, 8, 9, 10, 10, 11, 12, 13, 14]  # seq 5, 10: two methods


# ---------------------------------------------------------------------------------------------- history


def test_history_filters_by_target_and_half_open_time_window(store: Path) -> None:
    fs, root = filesystem_for(store)
    t = query_history(
        root, fs, "displacements", "b01", "cam0", target_id="R2", t_from_ns=T0_NS + 8 * S_NS, t_to_ns=T0_NS + 12 * S_NS
    )
    assert t.column("seq").to_pylist() == [8, 9, 10, 11]  # 12 excluded: the window is half-open
    assert set(t.column("target_id").to_pylist()) == {"R2"}
    assert t.schema.names == SCHEMAS["displacements"].names  # no partition column unless asked for
    assert t.schema.metadata[b"bridgecam.schema"] == b"displacements"


def test_history_columns_limit_and_order(store: Path) -> None:
    fs, root = filesystem_for(store)
    t = query_history(root, fs, "corners", "b01", "cam0", target_id="M1", columns=["seq", "date"], limit=3)
    assert t.schema.names == ["seq", "date"] and t.column("seq").to_pylist() == [0, 1, 2]
    assert t.schema.field("date").type == pa.date32()
    last = query_history(
        root, fs, "corners", "b01", "cam0", target_id="M1", columns=["seq"], limit=2, newest_first=True
    )
    assert last.column("seq").to_pylist() == [19, 18]
    h = query_history(root, fs, "health", "b01", "cam0", t_from_ns=T_MIDNIGHT_NS)
    assert h.column("t_ns").to_pylist() == [T0_NS + k * S_NS for k in (12, 16)]


def test_history_reads_only_the_dates_of_the_window(store: Path, tmp_path: Path) -> None:
    """A damaged file on another day does not matter: that date folder is never opened."""
    root = tmp_path / "copy"
    shutil.copytree(store, root)
    day1 = root / "stream=motion/bridge=b01/camera=cam0/date=2026-12-14"
    for p in day1.glob("*.parquet"):
        p.write_bytes(b"not parquet")
    fs, r = filesystem_for(root)
    t = query_history(r, fs, "motion", "b01", "cam0", t_from_ns=T_MIDNIGHT_NS, t_to_ns=T_MIDNIGHT_NS + 3 * S_NS)
    assert t.column("seq").to_pylist() == [10, 10, 11, 11, 12, 12]
    with pytest.raises((OSError, pa.ArrowException)):
        query_history(r, fs, "motion", "b01", "cam0", t_from_ns=T0_NS, t_to_ns=T_MIDNIGHT_NS + 3 * S_NS)


def test_history_of_unknown_camera_is_empty_with_the_stream_schema(store: Path) -> None:
    t = query_history(store, None, "displacements", "b01", "cam9")
    assert t.num_rows == 0 and t.schema.names == SCHEMAS["displacements"].names
    assert query_history(store, None, "events", "b01", "cam0", t_from_ns=T0_NS, t_to_ns=T0_NS).num_rows == 0


def test_history_rejects_bad_queries(store: Path) -> None:
    with pytest.raises(StoreQueryError):
        query_history(store, None, "displacements", "b01/../x", "cam0")
    with pytest.raises(StoreQueryError):
        query_history(store, None, "motion", "b01", "cam0", target_id="M1")  # motion has no target_id
    with pytest.raises(StoreQueryError):
        query_history(store, None, "displacements", "b01", "cam0", columns=["nope"])
