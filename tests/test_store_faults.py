"""Storage faults (issue 10, §5): the S3 endpoint down or hanging, the store's disk full.

Real resources throughout: moto's S3 server on loopback behind a TCP relay (cut, replaced by a listener that
never answers, listening again on the same port), a small tmpfs filled to ENOSPC, and the Parquet files read
back with pyarrow (not the store's code). The last tests run the real processes of bench/store_faults.py in
short versions.
"""

from __future__ import annotations

import contextlib
import io
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import boto3
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest
from store_testdata import displacement_batch
from zenoh_fixtures import wait_until

from bridgecam.store.core import Store
from bridgecam.store.fs import filesystem_for
from bridgecam.store.journal import Journal, JournalError, read_segment
from bridgecam.store.parquet_sink import STAGING_DIR, ParquetSink

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
from store_faults import fill, run_store_fault, s3_endpoint, small_disk

pytestmark = pytest.mark.timeout(1200)

KEY, SECRET, REGION, BUCKET = "k", "s", "us-east-1", "bridgecam"
TARGETS = ("R1", "R2", "M1")
SOURCE = "b01/cam0/compensate"


class _Appender:
    """Appends one frame's displacements every ``period_s`` on a thread of its own, like the store's worker."""

    def __init__(self, store: Store, period_s: float = 0.005) -> None:
        self.store, self.period_s = store, period_s
        self.seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.store.append("displacements", SOURCE, displacement_batch(self.seq, TARGETS))
            self.seq += 1
            self._stop.wait(self.period_s)

    def stop(self) -> int:
        self._stop.set()
        self._thread.join()
        return self.seq


class _Events(list[tuple[str, str]]):
    def __call__(self, kind: str, subject: str, message: str, severity: str) -> None:
        self.append((kind, message))

    def kinds(self) -> list[str]:
        return [k for k, _ in self]


@contextlib.contextmanager
def hanging_endpoint(port: int) -> Iterator[None]:
    """A listener on ``127.0.0.1:port`` that accepts connections and never answers: an S3 endpoint that hangs
    (a stalled network path), which is worse for a committer than one that refuses at once."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen(64)
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        srv.settimeout(0.1)
        while not stop.is_set():
            try:
                held.append(srv.accept()[0])
            except OSError:
                continue

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join()
        for c in held:
            c.close()
        srv.close()


def _s3_rows(url: str, prefix: str) -> list[tuple[int, str]]:
    """(seq, target) of every stored displacement row, read object by object with boto3 + pyarrow."""
    s3 = boto3.client("s3", endpoint_url=url, aws_access_key_id=KEY, aws_secret_access_key=SECRET, region_name=REGION)
    rows: list[tuple[int, str]] = []
    for page in s3.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=prefix + "/"):
        for o in page.get("Contents", []):
            if o["Key"].endswith(".parquet"):
                body = s3.get_object(Bucket=BUCKET, Key=o["Key"])["Body"].read()
                t = pq.read_table(io.BytesIO(body), columns=["seq", "target_id"])
                rows += list(zip(t["seq"].to_pylist(), t["target_id"].to_pylist(), strict=True))
    return rows


def _local_rows(root: Path) -> list[tuple[int, str]]:
    t = ds.dataset(root / "stream=displacements", format="parquet", partitioning="hive").to_table(
        columns=["seq", "target_id"]
    )
    return list(zip(t["seq"].to_pylist(), t["target_id"].to_pylist(), strict=True))


def _expected(n: int) -> list[tuple[int, str]]:
    return sorted((s, tg) for s in range(n) for tg in TARGETS)


# ---------------------------------------------------------------------------------------------------- S3
def test_an_s3_outage_does_not_stop_journaling_and_every_row_is_committed_once_when_s3_is_back(
    tmp_path: Path,
) -> None:
    with s3_endpoint() as (direct, url, link):
        boto3.client(
            "s3", endpoint_url=direct, aws_access_key_id=KEY, aws_secret_access_key=SECRET, region_name=REGION
        ).create_bucket(Bucket=BUCKET)
        fs, root = filesystem_for(
            f"s3://{BUCKET}/{tmp_path.name}", s3_endpoint=url, access_key=KEY, secret_key=SECRET, region=REGION
        )
        events = _Events()
        store = Store(ParquetSink(root, fs), tmp_path / "journal", "interval", retry_max_s=0.5, on_event=events)
        store.recover()
        store.start_committing(0.2, 3600.0)
        app = _Appender(store)
        try:
            assert wait_until(lambda: store.counters.commits_ok >= 2 and len(_s3_rows(direct, tmp_path.name)) > 0)
            link.down()  # S3 gone: connections reset, then refused
            assert wait_until(lambda: store.counters.commit_failures >= 1)
            with hanging_endpoint(link.port):  # then S3 hangs: a commit blocks inside the S3 client
                hung_at = app.seq
                assert wait_until(lambda: store.counters.commit_failures >= 2)
                # journaling went on meanwhile, at its own pace: the S3 stall is off the journaling path
                assert wait_until(lambda: app.seq >= hung_at + 200)
                journaled_while_down = store.counters.rows_journaled
            link.up()  # back, on the same port
            n = app.seq + 50
            assert wait_until(lambda: app.seq >= n)
        finally:
            n = app.stop()
            store.close()
        c = store.counters
        assert c.commit_outages == 1 and c.commit_failures >= 2 and c.last_commit_outage_s > 0
        assert c.last_commit_recovered_ns > 0 and c.commit_failing_since_ns == 0 and c.pending_segments == 0
        assert journaled_while_down >= (hung_at + 200) * len(TARGETS)
        assert events.kinds()[:2] == ["store_commit_failed", "store_commit_recovered"]
        rows = _s3_rows(direct, tmp_path.name)
    assert sorted(rows) == _expected(n)  # none lost, none twice
    assert not list((tmp_path / "journal").glob("*.arrows*"))  # every segment committed and removed


def test_a_store_that_starts_while_s3_is_down_starts_and_commits_its_journal_later(tmp_path: Path) -> None:
    with s3_endpoint() as (direct, url, link):
        boto3.client(
            "s3", endpoint_url=direct, aws_access_key_id=KEY, aws_secret_access_key=SECRET, region_name=REGION
        ).create_bucket(Bucket=BUCKET)
        with Journal(tmp_path / "journal", "displacements", SOURCE) as j:  # left by a previous run
            for seq in range(20):
                j.append(displacement_batch(seq, TARGETS))
        link.down()
        fs, root = filesystem_for(
            f"s3://{BUCKET}/{tmp_path.name}", s3_endpoint=url, access_key=KEY, secret_key=SECRET, region=REGION
        )
        store = Store(ParquetSink(root, fs), tmp_path / "journal", "interval", retry_max_s=0.5)
        store.recover()  # does not raise: the segments wait in the journal
        assert store.counters.commit_failures == 1 and store.counters.pending_segments == 1
        store.start_committing(0.2, 3600.0)
        link.up()
        assert wait_until(lambda: store.counters.commit_failing_since_ns == 0)
        store.close()
        assert sorted(_s3_rows(direct, tmp_path.name)) == _expected(20)


# ----------------------------------------------------------------------------------------------- disk full
@pytest.fixture
def disk(tmp_path: Path) -> Iterator[Path]:
    with small_disk(tmp_path / "disk", size_mib=4) as d:
        yield d


def test_a_journal_append_on_a_full_disk_raises_and_leaves_no_torn_bytes(disk: Path) -> None:
    j = Journal(disk / "journal", "displacements", SOURCE, fsync="always")
    for seq in range(10):
        j.append(displacement_batch(seq, TARGETS))
    fill(disk / "fill")
    failed = 0
    seq = 10
    while failed == 0:  # the last page of the open segment may still take a few batches
        try:
            j.append(displacement_batch(seq, TARGETS))
            seq += 1
        except JournalError:
            failed += 1
    with pytest.raises(JournalError):
        j.append(displacement_batch(seq, TARGETS))  # a new segment cannot start either
    (disk / "fill").unlink()
    j.append(displacement_batch(seq, TARGETS))
    j.close()
    segments = sorted((disk / "journal").glob("*.arrows"))
    contents = [read_segment(p) for p in segments]
    assert not list((disk / "journal").glob("*.part"))
    assert [c.torn_bytes for c in contents] == [0] * len(contents) and all(c.eos for c in contents)
    got = pa.concat_tables(pa.Table.from_batches(c.batches) for c in contents)
    assert sorted(got["seq"].to_pylist()) == sorted(s for s in range(seq + 1) for _ in TARGETS)


def test_a_full_disk_keeps_the_records_pushes_back_when_full_and_commits_each_once_when_space_returns(
    disk: Path,
) -> None:
    events = _Events()
    store = Store(
        ParquetSink(disk / "lake"),
        disk / "journal",
        "interval",
        retry_max_s=0.5,
        backlog_max_bytes=256 * 1024,
        reserve_bytes=256 * 1024,
        on_event=events,
    )
    store.recover()
    store.start_committing(0.2, 3600.0)
    app = _Appender(store, period_s=0.002)
    try:
        assert wait_until(lambda: store.counters.commits_ok >= 2 and (disk / "lake").exists())
        fill(disk / "fill")
        assert wait_until(lambda: store.counters.journal_failures >= 1)
        assert wait_until(lambda: store.counters.backpressure_waits >= 1)  # the backlog reached its bound
        held = app.seq
        time.sleep(0.5)  # a window in which a store without back-pressure would take more batches
        assert app.seq <= held + 1 and store.counters.backlog_bytes >= 256 * 1024
        # nothing half-written: no torn journal bytes, no staging leftovers, every Parquet file readable
        assert all(read_segment(p).torn_bytes == 0 for p in (disk / "journal").glob("*.arrows"))
        assert not list((disk / "lake" / STAGING_DIR).glob("*.tmp"))
        for p in (disk / "lake").rglob("*.parquet"):
            pq.read_table(p)
        (disk / "fill").unlink()
        assert wait_until(lambda: app.seq >= held + 100 and store.counters.backlog_rows == 0)
    finally:
        (disk / "fill").unlink(missing_ok=True)  # an appender held by back-pressure must be able to finish
        n = app.stop()
        store.close()
    c = store.counters
    assert c.journal_outages >= 1 and c.last_journal_outage_s > 0 and c.rows_lost == 0
    assert "store_journal_failed" in events.kinds() and "store_journal_recovered" in events.kinds()
    assert c.backlog_peak_bytes >= 256 * 1024
    assert sorted(_local_rows(disk / "lake")) == _expected(n)
    assert not list((disk / "journal").glob("*.arrows*"))


def test_the_journal_leaves_room_for_commits_so_a_disk_it_filled_empties_again(disk: Path) -> None:
    # a journal allowed to take the last byte would block every commit for good: a commit needs room for its
    # Parquet file before it can delete the segment it came from
    store = Store(ParquetSink(disk / "lake"), disk / "journal", "interval", retry_max_s=0.5, reserve_bytes=1024 * 1024)
    store.recover()
    seq = 0
    while store.counters.journal_failures == 0:  # no commits yet: the journal grows to the reserve
        store.append("displacements", SOURCE, displacement_batch(seq, TARGETS))
        seq += 1
    for _ in range(50):  # kept in memory, behind the batch that did not fit
        store.append("displacements", SOURCE, displacement_batch(seq, TARGETS))
        seq += 1
    assert store.counters.backlog_rows == 51 * len(TARGETS)
    store.start_committing(0.2, 3600.0)
    assert wait_until(lambda: store.commit() and store.counters.backlog_rows == 0)
    store.close()
    assert store.counters.rows_lost == 0 and store.counters.commit_failures == 0
    assert sorted(_local_rows(disk / "lake")) == _expected(seq)


# ------------------------------------------------------------------------------ real processes (bench, short)
@pytest.mark.parametrize("fault", ["s3-down", "disk-full"])
def test_a_storage_fault_while_streaming_loses_duplicates_and_corrupts_nothing(fault: str) -> None:
    r = run_store_fault(fault, down_s=4.0, seconds=14.0, rate_hz=20.0)
    assert (r.lost, r.dup, r.corrupt) == (0, 0, 0), r
    assert r.stored_frames == r.frames and r.recovery_s is not None, r
    assert r.failures > 0 and r.during_frames > 0, r  # counted; the displacements went on
    assert r.store_exit == 0, r
    if fault == "s3-down":  # journaled locally meanwhile
        assert r.journaled_during > 0 and {"store_commit_failed", "store_commit_recovered"} <= set(r.events), r
    else:  # kept in memory meanwhile
        assert r.backlog_peak_bytes > 0 and {"store_journal_failed", "store_journal_recovered"} <= set(r.events), r
