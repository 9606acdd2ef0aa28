"""The store on S3-compatible storage: a real HTTP S3 server (moto's ThreadedMotoServer) on loopback.

pyarrow's S3FileSystem writes; boto3, Polars (its own S3 client) and DuckDB read back. DuckDB reads
straight from S3 with its httpfs extension, installed as the Python package of DuckDB's version and loaded by
path (no download at run time), through a pyarrow dataset, and from a downloaded copy.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import boto3
import duckdb
import moto.server as moto_server
import polars as pl
import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq
import pytest
from store_testdata import (
    DOC_COPY,
    DOC_ENDPOINT,
    S_NS,
    T0_NS,
    displacement_batch,
    keys_of,
    run_doc_example,
)

from bridgecam.store.fs import filesystem_for, polars_storage_options
from bridgecam.store.history import query_history
from bridgecam.store.journal import Journal
from bridgecam.store.parquet_sink import STAGING_DIR, ParquetSink

KEY, SECRET, REGION = "minio", "minio-secret", "us-east-1"
BUCKET = "bridgecam"
TARGETS = ("R1", "R2", "M1")
N_SEQ = 16


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()  # a server that cannot start fails the tests (moto[server] is a test dependency)
    host, port = server.get_host_and_port()
    url = f"http://{host}:{port}"
    s3 = boto3.client("s3", endpoint_url=url, aws_access_key_id=KEY, aws_secret_access_key=SECRET, region_name=REGION)
    s3.create_bucket(Bucket=BUCKET)
    yield url
    server.stop()


def _fs(endpoint: str, prefix: str) -> tuple[pafs.FileSystem, str]:
    return filesystem_for(
        f"s3://{BUCKET}/{prefix}", s3_endpoint=endpoint, access_key=KEY, secret_key=SECRET, region=REGION
    )


def _keys(endpoint: str, prefix: str) -> list[str]:
    s3 = boto3.client(
        "s3", endpoint_url=endpoint, aws_access_key_id=KEY, aws_secret_access_key=SECRET, region_name=REGION
    )
    pages = s3.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=prefix + "/")
    return sorted(o["Key"] for page in pages for o in page.get("Contents", []))


def _fill(tmp_path: Path, sink: ParquetSink, seqs: range, source: str = "b01/cam0/compensate-0") -> None:
    with Journal(tmp_path / "journal", "displacements", source) as j:
        for seq in seqs:
            j.append(displacement_batch(seq, TARGETS))
        sink.flush(j)


@pytest.fixture(scope="module")
def store(endpoint: str, tmp_path_factory: pytest.TempPathFactory) -> str:
    """s3://bridgecam/store with 16 frames of displacements across midnight (the docs' example store)."""
    fs, root = _fs(endpoint, "store")
    sink = ParquetSink(root, fs)
    _fill(tmp_path_factory.mktemp("s3journal"), sink, range(N_SEQ))
    assert sink.stats.rows_written == N_SEQ * len(TARGETS)
    return root


def test_filesystem_for_parses_s3_uris_and_endpoints(endpoint: str) -> None:
    fs, root = _fs(endpoint, "some/prefix/")
    assert isinstance(fs, pafs.S3FileSystem) and root == f"{BUCKET}/some/prefix"
    assert fs.get_file_info(f"{BUCKET}").type == pafs.FileType.Directory


def test_objects_follow_the_layout_and_read_back_with_pyarrow(endpoint: str, store: str) -> None:
    keys = _keys(endpoint, "store")
    assert [k.rsplit("/", 2)[1] for k in keys] == ["date=2026-12-14", "date=2026-12-15"]
    assert all(k.startswith("store/stream=displacements/bridge=b01/camera=cam0/") for k in keys)
    assert not any(STAGING_DIR in k or k.endswith(".tmp") for k in keys)  # no temporary objects on S3
    fs, _ = _fs(endpoint, "store")
    table = pa.concat_tables([pq.read_table(k, filesystem=fs) for k in (f"{BUCKET}/{k}" for k in keys)])
    assert keys_of(table) == sorted((s, t) for s in range(N_SEQ) for t in TARGETS)


def test_polars_reads_s3_with_its_own_client(endpoint: str, store: str) -> None:
    opts = polars_storage_options(endpoint, KEY, SECRET, REGION)
    df = pl.scan_parquet(
        f"s3://{BUCKET}/store/stream=displacements/**/*.parquet", hive_partitioning=True, storage_options=opts
    ).collect()
    assert df.height == N_SEQ * len(TARGETS) and df["date"].dtype == pl.Date
    assert sorted(zip(df["seq"], df["target_id"], strict=True)) == sorted((s, t) for s in range(N_SEQ) for t in TARGETS)
    result = run_doc_example("polars-s3", {f"http://{DOC_ENDPOINT}": endpoint})
    assert isinstance(result, pl.DataFrame)
    assert result["target_id"].to_list() == sorted(TARGETS) and result["n"].to_list() == [N_SEQ - 10] * 3


def test_duckdb_reads_s3_through_pyarrow_and_from_a_copy(endpoint: str, store: str, tmp_path: Path) -> None:
    rows = run_doc_example("duckdb-s3-pyarrow", {f"http://{DOC_ENDPOINT}": endpoint})
    assert [(str(d), t, n) for d, t, n in rows] == [  # type: ignore[attr-defined]
        (d, t, n) for d, n in (("2026-12-14", 10), ("2026-12-15", N_SEQ - 10)) for t in sorted(TARGETS)
    ]
    rows = run_doc_example("duckdb-s3-copy", {f"http://{DOC_ENDPOINT}": endpoint, DOC_COPY: str(tmp_path / "copy")})
    assert rows == [(N_SEQ * len(TARGETS),)]


def test_duckdb_reads_s3_directly_with_httpfs_from_its_python_package(endpoint: str, store: str) -> None:
    import duckdb_extension_httpfs

    ext = Path(duckdb_extension_httpfs.__file__).parent / "extensions" / f"v{duckdb.__version__}"
    assert (ext / "httpfs.duckdb_extension").is_file(), "duckdb and duckdb-extension-httpfs versions differ"
    rows = run_doc_example("duckdb-s3-httpfs", {DOC_ENDPOINT: endpoint.removeprefix("http://")})
    assert [(str(d), n) for d, n in rows] == [("2026-12-14", 30), ("2026-12-15", (N_SEQ - 10) * 3)]  # type: ignore[attr-defined]


def test_replay_on_s3_adds_no_objects_and_no_rows(endpoint: str, tmp_path: Path) -> None:
    fs, root = _fs(endpoint, "replay")
    sink = ParquetSink(root, fs)
    j = Journal(tmp_path / "journal", "displacements", "src")
    for seq in range(6):
        j.append(displacement_batch(seq))
    seg = j.seal()
    assert seg is not None
    assert sink.commit_segment(seg, delete=False).rows_written == 18
    before = _keys(endpoint, "replay")
    again = sink.commit_segment(seg)
    assert again.rows_written == 0 and again.duplicates_dropped == 18 and _keys(endpoint, "replay") == before
    for seq in range(4, 9):  # an overlapping redelivery through a new sink
        j.append(displacement_batch(seq))
    r = ParquetSink(root, fs).flush(j)
    assert r.duplicates_dropped == 6 and r.rows_written == 9
    hist = query_history(root, fs, "displacements", "b01", "cam0", columns=["seq", "target_id"])
    assert keys_of(hist) == sorted((s, t) for s in range(9) for t in TARGETS)
    j.close()


def test_truncated_object_under_the_final_key_is_replaced(endpoint: str) -> None:
    """An object cut short (pyarrow completes an upload even when the writer failed) is overwritten."""
    fs, root = _fs(endpoint, "torn")
    sink = ParquetSink(root, fs)
    r = sink.commit_table(displacement_batch(3), "displacements", "src")
    [path] = r.paths
    with fs.open_input_stream(path) as f:
        data = f.read()
    with fs.open_output_stream(path) as out:
        out.write(data[: len(data) // 2])
    r2 = ParquetSink(root, fs).commit_table(displacement_batch(3), "displacements", "src")
    assert r2.rows_written == 3 and r2.paths == [path]
    assert pq.read_table(path, filesystem=fs).num_rows == 3


def test_history_query_on_s3_filters_target_and_time(endpoint: str, store: str) -> None:
    fs, root = _fs(endpoint, "store")
    t = query_history(
        root, fs, "displacements", "b01", "cam0", target_id="M1", t_from_ns=T0_NS + 9 * S_NS, t_to_ns=T0_NS + 11 * S_NS
    )
    assert t.column("seq").to_pylist() == [9, 10] and set(t.column("target_id").to_pylist()) == {"M1"}


class _Crash(Exception):
    pass


def _compacted_fill(endpoint: str, tmp_path: Path, prefix: str) -> tuple[pafs.FileSystem, str]:
    fs, root = _fs(endpoint, prefix)
    sink = ParquetSink(root, fs)
    for start in range(0, 8, 2):  # four small files, all on 2026-12-14 (seq 0-7: 23:59:50-57Z)
        _fill(tmp_path / f"j{start}", sink, range(start, start + 2))
    return fs, root


def _seq_target(fs: pafs.FileSystem, root: str) -> list[tuple[object, ...]]:
    t = query_history(root, fs, "displacements", "b01", "cam0", columns=["seq", "target_id"])
    return keys_of(t)


def test_compaction_on_s3_merges_files_and_survives_a_crash_after_the_upload(endpoint: str, tmp_path: Path) -> None:
    from bridgecam.store.compaction import INTENT_DIR, compact

    fs, root = _compacted_fill(endpoint, tmp_path, "compact")
    expected = sorted((s, t) for s in range(8) for t in TARGETS)
    assert len(_keys(endpoint, "compact")) == 4

    def crash(step: str) -> None:
        if step == "uploaded":
            raise _Crash(step)

    with pytest.raises(_Crash):
        compact(ParquetSink(root, fs), fault=crash)
    assert any(INTENT_DIR in k for k in _keys(endpoint, "compact"))  # the intent survives the crash
    sink = ParquetSink(root, fs)  # a new writer rolls the intent forward
    keys = _keys(endpoint, "compact")
    assert not any(INTENT_DIR in k and k.endswith(".json") for k in keys), keys
    [merged] = [k for k in keys if k.endswith(".parquet")]
    assert merged.endswith("-c23.parquet") and _seq_target(fs, root) == expected
    assert compact(sink).files_in == 0
    # a redelivery after compaction adds nothing
    r = sink.commit_table(
        pa.Table.from_batches([displacement_batch(s) for s in range(3, 6)]), "displacements", "b01/cam0/compensate-0"
    )
    assert r.rows_written == 0 and r.duplicates_dropped == 9
