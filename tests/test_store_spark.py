"""Spark (pyspark, local mode, Java 17) reads the compacted lake as plain Hive-partitioned Parquet.

One small Spark session for the module (one core, one shuffle partition, no UI): the same rows, columns and
types as DuckDB and Polars read, before and after compaction.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import duckdb
import polars as pl
import pytest
from store_testdata import S_NS, T0_NS, displacement_batch, health_batch

from bridgecam.store.compaction import compact
from bridgecam.store.journal import Journal
from bridgecam.store.parquet_sink import ParquetSink

TARGETS = ("R1", "R2", "M1")
N_SEQ = 20  # 23:59:50Z + k s: two dates


@pytest.fixture(scope="module")
def spark() -> Iterator[Any]:
    from pyspark.sql import SparkSession

    session = (
        SparkSession.builder.master("local[1]")
        .appName("bridgecam-test")
        .config("spark.ui.enabled", "false")
        .config("spark.sql.shuffle.partitions", "1")
        .config("spark.driver.memory", "512m")
        .config("spark.sql.session.timeZone", "UTC")
        .getOrCreate()
    )
    session.sparkContext.setLogLevel("ERROR")
    yield session
    session.stop()


@pytest.fixture(scope="module")
def lake(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("spark")
    root = base / "store"
    sink = ParquetSink(root)
    with Journal(base / "journal", "displacements", "b01/cam0/compensate-0") as j:
        for seq in range(N_SEQ):
            j.append(displacement_batch(seq, TARGETS))
            if seq % 3 == 2:
                sink.flush(j)
        sink.flush(j)
    for k in range(10):
        for svc in ("detect", "store"):
            sink.commit_table(health_batch(T0_NS - 7200 * S_NS + k * S_NS, svc), "health", f"b01/cam0/{svc}")
    return root


def _spark_rows(spark: Any, root: Path, stream: str) -> list[tuple[object, ...]]:
    df = spark.read.option("basePath", str(root)).parquet(str(root / f"stream={stream}"))
    if stream == "displacements":
        df = df.select("seq", "target_id", "bridge", "camera", "date")
    else:
        df = df.select("t_ns", "instance", "date")
    return sorted(tuple(str(v) if k == len(r) - 1 else v for k, v in enumerate(r)) for r in df.collect())


def test_spark_reads_the_lake_before_and_after_compaction_like_duckdb_and_polars(spark: Any, lake: Path) -> None:
    glob = f"{lake}/stream=displacements/**/*.parquet"
    duck = sorted(
        (s, t, b, c, str(d))
        for s, t, b, c, d in duckdb.sql(
            f"select seq, target_id, bridge, camera, date from read_parquet('{glob}', hive_partitioning=true)"
        ).fetchall()
    )
    expected = sorted(
        (s, t, "b01", "cam0", "2026-12-14" if s < 10 else "2026-12-15") for s in range(N_SEQ) for t in TARGETS
    )
    assert duck == expected
    before = _spark_rows(spark, lake, "displacements")
    assert before == expected
    health_before = _spark_rows(spark, lake, "health")
    assert len(list(lake.rglob("*.parquet"))) > 4
    compact(ParquetSink(lake))
    assert _spark_rows(spark, lake, "displacements") == expected
    assert _spark_rows(spark, lake, "health") == health_before and len(health_before) == 20
    polars_n = pl.scan_parquet(glob, hive_partitioning=True).select(pl.len()).collect().item()
    assert polars_n == len(expected)


def test_spark_sees_ids_as_strings_and_date_as_a_date(spark: Any, lake: Path) -> None:
    df = spark.read.option("basePath", str(lake)).parquet(str(lake / "stream=displacements"))
    types = dict(df.dtypes)
    assert types["bridge"] == "string" and types["camera"] == "string" and types["target_id"] == "string"
    assert types["seq"] == "bigint" and types["t_capture_ns"] == "bigint" and types["dx_mm"] == "double"
    assert types["date"] == "date"
