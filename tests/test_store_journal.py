"""Journal (DESIGN rule 7): fsync before acknowledge, rolling, and crash recovery with a torn tail."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pyarrow as pa
import pytest
from store_testdata import displacement_batch

from bridgecam.store.journal import (
    EOS_MARKER,
    FsyncPolicy,
    Journal,
    JournalError,
    parse_segment_name,
    read_segment,
    segment_name,
)

STREAM = "displacements"
SOURCE = "b01/cam0/compensate-0"


class FakeClock:
    """A monotonic clock the test moves by hand (no sleeping, no wall-clock assertions)."""

    def __init__(self) -> None:
        self.now_ns = 0

    def __call__(self) -> int:
        return self.now_ns

    def advance(self, seconds: float) -> None:
        self.now_ns += int(seconds * 1e9)


def _seqs(batches: list[pa.RecordBatch]) -> list[int]:
    return [s for b in batches for s in b.column("seq").to_pylist()]


def test_sealed_segment_is_a_plain_arrow_stream_with_every_batch_in_order(tmp_path: Path) -> None:
    with Journal(tmp_path, STREAM, SOURCE) as j:
        for seq in range(5):
            assert j.append(displacement_batch(seq)).durable
        sealed = j.seal()
    assert sealed is not None and sealed.name == segment_name(STREAM, SOURCE, 0, sealed=True)
    table = pa.ipc.open_stream(pa.OSFile(str(sealed))).read_all()  # an independent reader
    assert table.column("seq").to_pylist() == [s for s in range(5) for _ in range(3)]
    contents = read_segment(sealed)
    assert contents.eos and contents.torn_bytes == 0 and contents.rows == 15
    assert (contents.stream, contents.source_key) == (STREAM, SOURCE)
    # the producer's schema metadata comes back without the journal's bookkeeping keys
    assert contents.schema is not None and contents.schema.equals(displacement_batch(0).schema, check_metadata=True)


def test_torn_last_message_keeps_intact_prefix_and_counts_torn_bytes(tmp_path: Path) -> None:
    """Cut the last batch inside its prefix, its metadata and its body: the earlier batches always survive."""
    crashed = tmp_path / "crashed"
    crashed.mkdir()
    j = Journal(tmp_path / "live", STREAM, SOURCE)
    ends = []
    for seq in range(4):
        j.append(displacement_batch(seq))
        ends.append(os.path.getsize(j.open_segment))  # type: ignore[arg-type]
    data = Path(j.open_segment).read_bytes()  # type: ignore[arg-type]
    j.close()
    start_last = ends[2]
    for k, cut in enumerate([start_last + 3, start_last + 12, ends[3] - 5]):
        d = crashed / str(k)
        d.mkdir()
        (d / segment_name(STREAM, SOURCE, 7, sealed=False)).write_bytes(data[:cut])
        rec = Journal(d, STREAM, SOURCE)
        assert rec.recovery.segments_recovered == 1
        assert rec.recovery.batches_recovered == 3
        assert rec.recovery.torn_bytes == cut - start_last
        [sealed] = rec.sealed_segments()
        assert parse_segment_name(sealed.name) == (STREAM, SOURCE, 7, True)
        assert _seqs(pa.ipc.open_stream(pa.OSFile(str(sealed))).read_all().to_batches()) == [0] * 3 + [1] * 3 + [2] * 3
        assert sealed.read_bytes().endswith(EOS_MARKER)
        # new appends go to a new segment after the recovered one
        r = rec.append(displacement_batch(9))
        assert parse_segment_name(r.segment.name) == (STREAM, SOURCE, 8, False)
        rec.close()


@pytest.mark.parametrize("tail", [b"\x00" * 100, b"\xff\xff\xff\xff" + os.urandom(60), b"\xff\xff"])
def test_garbage_after_last_batch_is_dropped_not_fatal(tmp_path: Path, tail: bytes) -> None:
    live = tmp_path / "live"
    with Journal(live, STREAM, SOURCE) as j:
        j.append(displacement_batch(0))
        j.append(displacement_batch(1))
        data = Path(j.open_segment).read_bytes()  # type: ignore[arg-type]
    d = tmp_path / "crashed"
    d.mkdir()
    (d / segment_name(STREAM, SOURCE, 0, sealed=False)).write_bytes(data + tail)
    rec = Journal(d, STREAM, SOURCE)
    assert rec.recovery.rows_recovered == 6
    assert rec.recovery.torn_bytes >= len(tail) - 4  # 4 zero bytes read as a legacy end-of-stream marker
    assert rec.recovery.torn_bytes <= len(tail)
    assert _seqs(read_segment(rec.sealed_segments()[0]).batches) == [0, 0, 0, 1, 1, 1]


def test_open_segment_without_a_whole_batch_is_removed(tmp_path: Path) -> None:
    with Journal(tmp_path / "live", STREAM, SOURCE) as j:
        j.append(displacement_batch(0))
        data = Path(j.open_segment).read_bytes()  # type: ignore[arg-type]
    d = tmp_path / "crashed"
    d.mkdir()
    (d / segment_name(STREAM, SOURCE, 0, sealed=False)).write_bytes(data[:100])  # inside the schema message
    rec = Journal(d, STREAM, SOURCE)
    assert rec.recovery.segments_removed == 1 and rec.recovery.torn_bytes == 100
    assert rec.sealed_segments() == [] and not any(p.name.endswith(".part") for p in d.iterdir())


def test_every_acknowledged_batch_survives_a_killed_process(tmp_path: Path) -> None:
    """A child appends, prints each acknowledged seq, and SIGKILLs itself mid-segment (no close, no seal)."""
    code = textwrap.dedent(
        f"""
        import os, signal, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from store_testdata import displacement_batch
        from bridgecam.store.journal import Journal
        j = Journal({str(tmp_path)!r}, {STREAM!r}, {SOURCE!r}, roll_bytes=4000)
        for seq in range(25):
            if j.append(displacement_batch(seq)).durable:
                print(seq, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    acked = [int(x) for x in proc.stdout.split()]
    assert acked == list(range(25))
    j = Journal(tmp_path, STREAM, SOURCE)
    assert j.recovery.open_segments_found == 1 and j.recovery.torn_bytes == 0
    segs = j.sealed_segments()
    assert len(segs) > 2  # it rolled by size before the kill
    got = [s for p in segs for s in _seqs(read_segment(p).batches)]
    assert got == [s for s in acked for _ in range(3)]


def test_fsync_of_the_written_bytes_happens_before_append_returns(tmp_path: Path) -> None:
    events: list[tuple[str, str, int]] = []

    def recording_fsync(fd: int) -> None:
        os.fsync(fd)
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"), os.fstat(fd).st_size))

    j = Journal(tmp_path, STREAM, SOURCE, fsync=FsyncPolicy.ALWAYS, fsync_fn=recording_fsync)
    for seq in range(4):
        r = j.append(displacement_batch(seq))
        events.append(("ack", str(r.segment), os.path.getsize(r.segment)))
    j.close()
    acks = [i for i, e in enumerate(events) if e[0] == "ack"]
    assert len(acks) == 4
    for i in acks:
        kind, path, size = events[i - 1]
        # the event right before each acknowledgement is an fsync of that segment covering every byte
        assert (kind, path, size) == ("fsync", events[i][1], events[i][2])


def test_interval_policy_reports_durability_and_sync_makes_it_durable(tmp_path: Path) -> None:
    clock = FakeClock()
    synced: list[int] = []

    def counting_fsync(fd: int) -> None:
        os.fsync(fd)
        synced.append(fd)

    j = Journal(
        tmp_path, STREAM, SOURCE, fsync="interval", fsync_interval_ms=100, clock_ns=clock, fsync_fn=counting_fsync
    )
    first = j.append(displacement_batch(0))
    n_after_open = len(synced)  # the directory fsync of the new segment
    clock.advance(0.05)
    second = j.append(displacement_batch(1))
    assert not first.durable and not second.durable and len(synced) == n_after_open
    assert j.durable_batches == 0 and j.appended_batches == 2
    assert not j.sync_if_due()
    clock.advance(0.06)
    assert j.sync_if_due() and j.durable_batches == 2
    third = j.append(displacement_batch(2))
    assert not third.durable
    clock.advance(0.2)
    assert j.append(displacement_batch(3)).durable  # the interval elapsed: this append fsyncs
    j.append(displacement_batch(4))
    j.sync()
    assert j.durable_batches == j.appended_batches == 5
    j.close()


def test_rolls_by_size_by_age_and_on_schema_change(tmp_path: Path) -> None:
    clock = FakeClock()
    size = len(displacement_batch(0).schema.serialize()) + 2 * displacement_batch(0).nbytes
    j = Journal(tmp_path, STREAM, SOURCE, roll_bytes=size, roll_seconds=60, clock_ns=clock)
    rolled = [j.append(displacement_batch(s)).sealed for s in range(6)]
    assert sum(r is not None for r in rolled) >= 2  # size rolls
    n_size = len(j.sealed_segments())
    j.roll_bytes = 10**9
    j.append(displacement_batch(10))
    assert j.roll_if_due() is None
    clock.advance(61)
    assert j.roll_if_due() is not None and len(j.sealed_segments()) == n_size + 1
    j.append(displacement_batch(11))
    clock.advance(61)
    assert j.append(displacement_batch(12)).sealed is not None  # age checked on append too
    j.append(displacement_batch(13))
    other = displacement_batch(14).replace_schema_metadata(
        {b"bridgecam.schema": b"displacements", b"bridgecam.version": b"2"}
    )
    j.append(other)  # a new schema version seals the segment with the old one
    assert len(j.sealed_segments()) == n_size + 3
    j.close()
    segs = j.sealed_segments()
    assert read_segment(segs[-1]).schema.metadata[b"bridgecam.version"] == b"2"  # type: ignore[union-attr]
    assert {read_segment(p).schema.metadata[b"bridgecam.version"] for p in segs[:-1]} == {b"1"}  # type: ignore[union-attr]
    all_seqs = [s for p in segs for s in _seqs(read_segment(p).batches)]
    assert all_seqs == [s for s in [0, 1, 2, 3, 4, 5, 10, 11, 12, 13, 14] for _ in range(3)]


def test_one_writer_per_stream_and_source(tmp_path: Path) -> None:
    j = Journal(tmp_path, STREAM, SOURCE)
    with pytest.raises(JournalError):
        Journal(tmp_path, STREAM, SOURCE)
    Journal(tmp_path, STREAM, "another-source").close()  # different source in the same directory is fine
    j.close()
    Journal(tmp_path, STREAM, SOURCE).close()  # the lock is released on close


def test_bad_arguments_raise_typed_errors(tmp_path: Path) -> None:
    with pytest.raises(JournalError):
        Journal(tmp_path, "Bad/Stream", SOURCE)
    with pytest.raises(JournalError):
        Journal(tmp_path, STREAM, "")
    j = Journal(tmp_path, STREAM, SOURCE)
    j.close()
    with pytest.raises(JournalError):
        j.append(displacement_batch(0))


def test_empty_batches_write_nothing_and_segment_numbers_continue_after_restart(tmp_path: Path) -> None:
    with Journal(tmp_path, STREAM, SOURCE) as j:
        assert j.append(displacement_batch(0).slice(0, 0)).rows == 0
        assert j.open_segment is None
        j.append(displacement_batch(0))
    shutil.copy(tmp_path / segment_name(STREAM, SOURCE, 0, sealed=True), tmp_path / "copy.bin")
    with Journal(tmp_path, STREAM, SOURCE) as j:
        assert j.recovery.sealed_segments_found == 1
        assert parse_segment_name(j.append(displacement_batch(1)).segment.name) == (STREAM, SOURCE, 1, False)


def test_failed_fsync_rejects_that_batch_and_keeps_the_earlier_ones(tmp_path: Path) -> None:
    """EIO on fsync: the append raises (not acknowledged), earlier batches are sealed, the next append works."""
    fail_next = [False]

    def flaky_fsync(fd: int) -> None:
        if fail_next[0] and not os.path.isdir(os.readlink(f"/proc/self/fd/{fd}")):
            fail_next[0] = False
            raise OSError(5, "Input/output error")
        os.fsync(fd)

    j = Journal(tmp_path, STREAM, SOURCE, fsync_fn=flaky_fsync)
    j.append(displacement_batch(0))
    j.append(displacement_batch(1))
    fail_next[0] = True
    with pytest.raises(JournalError, match="not journaled"):
        j.append(displacement_batch(2))
    r = j.append(displacement_batch(3))
    assert r.durable and parse_segment_name(r.segment.name) == (STREAM, SOURCE, 1, False)
    j.close()
    segs = j.sealed_segments()
    assert [_seqs(read_segment(p).batches) for p in segs] == [[0] * 3 + [1] * 3, [3] * 3]
    assert all(read_segment(p).torn_bytes == 0 for p in segs)
