"""Append-only Arrow IPC journal: the store writes here first and acknowledges only after fsync (DESIGN rule 7).

One :class:`Journal` holds the record batches of one stream from one source (for example the displacements
published by one compensate instance). Batches are appended to the open *segment*, an Arrow IPC **stream**
file named ``<stream>+<source>+<segno>.arrows.part``; :meth:`Journal.append` returns only after the bytes are
written and, under the default fsync policy, fsynced. A segment is *sealed* (end-of-stream marker written,
fsynced, renamed to ``….arrows``, directory fsynced) when it reaches ``roll_bytes``, when it is older than
``roll_seconds``, when the schema of the incoming batches changes, or on :meth:`Journal.seal` /
:meth:`Journal.close`. Sealed segments are committed to Parquet by
:class:`bridgecam.store.parquet_sink.ParquetSink`, which deletes them once the Parquet file is
committed.

Crash recovery: a journal opened on a directory that holds an open segment from a previous run (the process
died while writing) reads it message by message, keeps the intact prefix, truncates the torn tail (a partly
written last message), counts and logs the torn bytes, writes the end-of-stream marker and seals it. It never
raises on a torn file. A segment without a single intact batch is removed.

A sealed segment is a plain Arrow IPC stream: ``pa.ipc.open_stream(path).read_all()`` reads it. The schema
carries the original batch metadata plus ``bridgecam.journal.stream`` / ``bridgecam.journal.source``, which
:func:`read_segment` strips again.
"""

from __future__ import annotations

import fcntl
import io
import logging
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from types import TracebackType
from typing import Self
from urllib.parse import quote, unquote

import pyarrow as pa

from bridgecam.store.fs import fsync_dir

log = logging.getLogger(__name__)

MiB = 1024 * 1024

SEALED_SUFFIX = ".arrows"
OPEN_SUFFIX = ".arrows.part"
EOS_MARKER = b"\xff\xff\xff\xff\x00\x00\x00\x00"  # IPC continuation token + zero metadata length
META_STREAM = b"bridgecam.journal.stream"
META_SOURCE = b"bridgecam.journal.source"
JOURNAL_META_KEYS = (META_STREAM, META_SOURCE)

STREAM_RE = re.compile(r"^[a-z][a-z0-9_]{0,63}$")
_SEGMENT_RE = re.compile(
    r"^(?P<stream>[a-z][a-z0-9_]*)\+(?P<source>[^+/]+)\+(?P<segno>\d{10})\.arrows(?P<part>\.part)?$"
)


class JournalError(RuntimeError):
    """The journal cannot be used as asked (bad stream name, directory locked by another journal, closed)."""


class FsyncPolicy(str, Enum):
    """When appended bytes are forced to disk.

    ``always``: every :meth:`Journal.append` fsyncs before returning, so a returned append is durable.
    ``interval``: an append fsyncs only if the last fsync is at least ``fsync_interval_ms`` old; the
    :class:`AppendResult` says whether this append is durable yet, and :meth:`Journal.sync` /
    :meth:`Journal.sync_if_due` make the rest durable (group commit: acknowledge a batch only once it is).
    """

    ALWAYS = "always"
    INTERVAL = "interval"


@dataclass(frozen=True)
class AppendResult:
    """Where one appended batch went and whether it is on stable storage yet."""

    segment: Path  # the segment file the batch went to (its open name)
    batch_index: int  # position of the batch in that segment
    rows: int
    bytes_written: int
    durable: bool  # True once fsynced: only then may the batch be acknowledged upstream
    sealed: Path | None = None  # set when this append made the segment roll; the sealed file's path


@dataclass(frozen=True)
class SegmentContents:
    """What :func:`read_segment` recovered from one segment file."""

    path: Path
    stream: str
    source_key: str
    schema: pa.Schema | None  # None if not even the schema message is intact
    batches: list[pa.RecordBatch]
    rows: int
    intact_bytes: int  # length of the intact prefix: the schema and whole batches (without the EOS marker)
    torn_bytes: int  # bytes after the prefix (and its EOS marker, if any) that could not be read
    eos: bool  # an end-of-stream marker follows the last batch


@dataclass
class RecoveryReport:
    """What :class:`Journal` found and repaired when it opened its directory."""

    open_segments_found: int = 0
    segments_recovered: int = 0  # open segments sealed with their intact prefix
    segments_removed: int = 0  # open segments without one intact batch, deleted
    batches_recovered: int = 0
    rows_recovered: int = 0
    torn_bytes: int = 0
    sealed_segments_found: int = 0


def segment_name(stream: str, source_key: str, segno: int, *, sealed: bool) -> str:
    """File name of a journal segment (the source key is percent-encoded, so any string is allowed)."""
    suffix = SEALED_SUFFIX if sealed else OPEN_SUFFIX
    return f"{stream}+{quote(source_key, safe='')}+{segno:010d}{suffix}"


def parse_segment_name(name: str) -> tuple[str, str, int, bool] | None:
    """``(stream, source_key, segno, sealed)`` of a segment file name, or None if it is not one."""
    m = _SEGMENT_RE.match(name)
    if m is None:
        return None
    return m["stream"], unquote(m["source"]), int(m["segno"]), m["part"] is None


def strip_journal_metadata(schema: pa.Schema) -> pa.Schema:
    """The batch schema as the producer sent it (journal bookkeeping keys removed)."""
    meta = {k: v for k, v in (schema.metadata or {}).items() if k not in JOURNAL_META_KEYS}
    return schema.with_metadata(meta) if meta else schema.remove_metadata()


def read_segment(path: str | Path) -> SegmentContents:
    """Read every intact batch of a segment, tolerating a torn tail.

    Parameters
    ----------
    path : str or Path
        A sealed (``.arrows``) or open (``.arrows.part``) segment.

    Returns
    -------
    SegmentContents
        The batches of the intact prefix (schema metadata without the journal keys), the prefix length and the
        number of torn bytes after it. Never raises for damaged content; only for a missing file.
    """
    path = Path(path)
    size = path.stat().st_size
    parsed = parse_segment_name(path.name)
    stream, source_key = (parsed[0], parsed[1]) if parsed else ("", "")
    batches: list[pa.RecordBatch] = []
    schema: pa.Schema | None = None
    intact = 0
    eos_bytes = 0
    with pa.OSFile(str(path), "rb") as src:
        try:
            reader = pa.ipc.open_stream(src)
            schema = reader.schema
            intact = src.tell()
            while True:
                try:
                    batch = reader.read_next_batch()
                except StopIteration:
                    # an end-of-stream marker moves the position past it (8 bytes, or 4 zero bytes in the
                    # legacy format); a bare end of file does not
                    eos_bytes = src.tell() - intact
                    break
                batch.validate(full=True)
                batches.append(batch)
                intact = src.tell()
        except (pa.ArrowException, OSError) as exc:
            log.warning("journal segment %s: unreadable after byte %d of %d: %s", path, intact, size, exc)
    if schema is not None:
        meta = schema.metadata or {}
        stream = meta.get(META_STREAM, stream.encode()).decode()
        source_key = meta.get(META_SOURCE, source_key.encode()).decode()
        schema = strip_journal_metadata(schema)
        batches = [b.replace_schema_metadata(schema.metadata) for b in batches]
    torn = size - intact - eos_bytes
    if torn:
        log.warning("journal segment %s: %d torn byte(s) after the intact prefix of %d bytes", path, torn, intact)
    return SegmentContents(
        path=path,
        stream=stream,
        source_key=source_key,
        schema=schema,
        batches=batches,
        rows=sum(b.num_rows for b in batches),
        intact_bytes=intact,
        torn_bytes=torn,
        eos=eos_bytes > 0,
    )


def read_segment_table(path: str | Path) -> pa.Table:
    """All intact rows of a segment as one table (empty table with the schema if there are none)."""
    contents = read_segment(path)
    if contents.schema is None:
        return pa.table({})
    return pa.Table.from_batches(contents.batches, schema=contents.schema)


class Journal:
    """Append-only, fsynced, rolling Arrow IPC journal of one stream from one source (DESIGN rule 7).

    Parameters
    ----------
    directory : str or Path
        Local directory of the segments (created if missing). Several journals (different stream or source)
        may share one directory; one (stream, source) pair may be open by only one journal at a time.
    stream : str
        Stream name (``displacements``, ``corners``, …): lowercase letters, digits, ``_``.
    source_key : str
        Id of the producer whose sequence numbers the rows carry (any string; percent-encoded in file names).
    roll_bytes : int
        Seal the open segment once it holds at least this many bytes.
    roll_seconds : float
        Seal the open segment once its first batch is this old (checked on append and by :meth:`roll_if_due`).
    fsync : FsyncPolicy or str
        ``"always"`` (default) or ``"interval"``; see :class:`FsyncPolicy`.
    fsync_interval_ms : float
        Group-commit interval of the ``interval`` policy.
    clock_ns : callable
        Monotonic clock for segment age and the fsync interval (injectable so tests need not sleep).
    fsync_fn : callable
        The function that forces a file descriptor to disk (``os.fsync``); a wrapper may observe the calls.
    """

    def __init__(
        self,
        directory: str | Path,
        stream: str,
        source_key: str,
        *,
        roll_bytes: int = 64 * MiB,
        roll_seconds: float = 600.0,
        fsync: FsyncPolicy | str = FsyncPolicy.ALWAYS,
        fsync_interval_ms: float = 100.0,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        fsync_fn: Callable[[int], None] = os.fsync,
    ) -> None:
        if not STREAM_RE.match(stream):
            raise JournalError(f"stream name {stream!r} must match {STREAM_RE.pattern}")
        if not source_key:
            raise JournalError("source_key must not be empty")
        if roll_bytes <= 0 or roll_seconds <= 0:
            raise JournalError(f"roll_bytes ({roll_bytes}) and roll_seconds ({roll_seconds}) must be > 0")
        self.directory = Path(directory)
        self.stream = stream
        self.source_key = source_key
        self.roll_bytes = int(roll_bytes)
        self.roll_seconds = float(roll_seconds)
        self.fsync_policy = FsyncPolicy(fsync)
        self.fsync_interval_ns = int(fsync_interval_ms * 1e6)
        self._clock_ns = clock_ns
        self._fsync = fsync_fn
        self.directory.mkdir(parents=True, exist_ok=True)
        self._lock_fd = self._acquire_lock()
        self._file: io.FileIO | None = None  # the unbuffered file of the open segment
        self._fd = -1
        self._writer: pa.ipc.RecordBatchStreamWriter | None = None
        self._writer_schema: pa.Schema = pa.schema([])  # producer schema + journal metadata keys
        self._schema: pa.Schema | None = None  # producer schema of the open segment
        self._open_path: Path | None = None
        self._open_segno = -1
        self._opened_ns = 0
        self._batches_in_segment = 0
        self._intact_bytes = 0  # length of the open segment up to its last whole, written batch
        self._unsealed: list[tuple[Path, int, int]] = []  # segments a failed write left open: (path, segno, bytes)
        self._last_sync_ns = clock_ns()
        self._unsynced_batches = 0
        self.appended_batches = 0
        self.durable_batches = 0
        self.closed = False
        self.recovery = self._recover()

    # ------------------------------------------------------------------ public API

    def append(self, batch: pa.RecordBatch | pa.Table) -> AppendResult:
        """Append one batch; returns after the bytes are written (and, per the fsync policy, fsynced).

        Acknowledge the batch upstream only if ``result.durable`` (always true under ``FsyncPolicy.ALWAYS``).
        A batch whose schema (including its metadata) differs from the open segment's seals that segment
        and starts a new one, so every segment has one schema. A table is appended as its batches, atomically
        with respect to the fsync (one fsync after all of them).
        """
        if self.closed:
            raise JournalError("journal is closed")
        candidates = batch.combine_chunks().to_batches() if isinstance(batch, pa.Table) else [batch]
        batches = [b for b in candidates if b.num_rows > 0]
        if not batches:
            return AppendResult(self._open_path or self.directory, self._batches_in_segment, 0, 0, True)
        schema = batch.schema
        if (
            self._writer is not None
            and self._schema is not None
            and not schema.equals(self._schema, check_metadata=True)
        ):
            log.info("journal %s/%s: schema changed, sealing segment %s", self.stream, self.source_key, self._open_path)
            self.seal()
        if self._writer is None:
            self._open_segment(schema)
        assert self._writer is not None and self._open_path is not None
        path = self._open_path
        before = os.fstat(self._fd).st_size
        index = self._batches_in_segment
        rows = 0
        now = self._clock_ns()
        fsync_now = self.fsync_policy is FsyncPolicy.ALWAYS or now - self._last_sync_ns >= self.fsync_interval_ns
        try:
            for b in batches:
                self._writer.write_batch(b.replace_schema_metadata(self._writer_schema.metadata))
                self._batches_in_segment += 1
                rows += b.num_rows
            written = os.fstat(self._fd).st_size - before
            if fsync_now:
                self._fsync(self._fd)
            self._intact_bytes = before + written
        except (OSError, pa.ArrowException) as exc:
            # the bytes of this batch are in an unknown state (disk full, EIO on fsync): cut them off, seal what
            # was there before and start the next append in a new segment; this batch is not journaled
            self._batches_in_segment = index
            self._abandon_segment(before)
            raise JournalError(f"append to {path} failed, the batch was not journaled: {exc}") from exc
        self.appended_batches += 1
        self._unsynced_batches += 1
        if fsync_now:
            self._last_sync_ns = now
            self.durable_batches = self.appended_batches
            self._unsynced_batches = 0
        durable = self._unsynced_batches == 0
        sealed = None
        if before + written >= self.roll_bytes or now - self._opened_ns >= self.roll_seconds * 1e9:
            sealed = self.seal()
        return AppendResult(path, index, rows, written, durable, sealed)

    def sync(self) -> None:
        """Force everything appended so far to disk (a no-op when nothing is pending)."""
        if self._writer is not None and self._unsynced_batches:
            self._sync_open(self._clock_ns())

    def sync_if_due(self) -> bool:
        """Under the ``interval`` policy, fsync if the interval has elapsed; True if it fsynced."""
        now = self._clock_ns()
        if self._writer is not None and self._unsynced_batches and now - self._last_sync_ns >= self.fsync_interval_ns:
            self._sync_open(now)
            return True
        return False

    def roll_if_due(self) -> Path | None:
        """Seal the open segment if it is older than ``roll_seconds``; returns the sealed path or None."""
        if self._writer is not None and self._clock_ns() - self._opened_ns >= self.roll_seconds * 1e9:
            return self.seal()
        return None

    def seal(self) -> Path | None:
        """Seal the open segment (EOS marker, fsync, rename, directory fsync); None if nothing is open."""
        self._retry_unsealed()
        if self._writer is None or self._open_path is None:
            return None
        try:
            self._writer.close()  # writes the end-of-stream marker
            self._fsync(self._fd)
        except (OSError, pa.ArrowException) as exc:
            # disk full or EIO while writing the marker: cut back to the last whole batch and seal that
            log.error("journal %s/%s: sealing %s failed (%s)", self.stream, self.source_key, self._open_path, exc)
            return self._abandon_segment(self._intact_bytes)
        self._close_file()
        sealed = self._open_path.with_name(segment_name(self.stream, self.source_key, self._open_segno, sealed=True))
        os.replace(self._open_path, sealed)
        self._fsync_dir()
        self.durable_batches = self.appended_batches
        self._unsynced_batches = 0
        log.debug("journal: sealed %s (%d batches)", sealed, self._batches_in_segment)
        self._writer = None
        self._schema = None
        self._open_path = None
        return sealed

    def sealed_segments(self) -> list[Path]:
        """Sealed segments of this (stream, source), oldest first."""
        self._retry_unsealed()
        return [p for _, p in self._segments(sealed=True)]

    @property
    def open_segment(self) -> Path | None:
        """Path of the segment being appended to, if any."""
        return self._open_path

    def close(self) -> None:
        """Seal the open segment and release the directory lock."""
        if self.closed:
            return
        self.seal()
        os.close(self._lock_fd)
        self.closed = True

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _acquire_lock(self) -> int:
        lock_path = self.directory / f".{self.stream}+{quote(self.source_key, safe='')}.lock"
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            os.close(fd)
            raise JournalError(
                f"journal {self.stream}/{self.source_key} in {self.directory} is open elsewhere"
            ) from exc
        return fd

    def _segments(self, *, sealed: bool) -> list[tuple[int, Path]]:
        found = []
        for entry in os.scandir(self.directory):
            parsed = parse_segment_name(entry.name)
            if parsed and parsed[0] == self.stream and parsed[1] == self.source_key and parsed[3] == sealed:
                found.append((parsed[2], Path(entry.path)))
        return sorted(found)

    def _recover(self) -> RecoveryReport:
        report = RecoveryReport()
        for _, path in self._segments(sealed=False):
            report.open_segments_found += 1
            contents = read_segment(path)
            report.torn_bytes += contents.torn_bytes
            if not contents.batches:
                log.warning(
                    "journal: removing open segment %s without an intact batch (%d bytes)", path, path.stat().st_size
                )
                path.unlink()
                report.segments_removed += 1
                continue
            with open(path, "r+b", buffering=0) as f:
                f.truncate(contents.intact_bytes)
                f.seek(contents.intact_bytes)
                f.write(EOS_MARKER)
                self._fsync(f.fileno())
            parsed = parse_segment_name(path.name)
            assert parsed is not None
            os.replace(path, path.with_name(segment_name(self.stream, self.source_key, parsed[2], sealed=True)))
            report.segments_recovered += 1
            report.batches_recovered += len(contents.batches)
            report.rows_recovered += contents.rows
            log.warning(
                "journal: recovered %s: %d batches, %d rows kept, %d torn bytes dropped",
                path.name,
                len(contents.batches),
                contents.rows,
                contents.torn_bytes,
            )
        if report.open_segments_found:
            self._fsync_dir()
        sealed = self._segments(sealed=True)
        report.sealed_segments_found = len(sealed)
        self._next_segno = max((n for n, _ in sealed), default=-1) + 1
        return report

    def _open_segment(self, schema: pa.Schema) -> None:
        segno = self._next_segno
        self._next_segno += 1
        path = self.directory / segment_name(self.stream, self.source_key, segno, sealed=False)
        meta = dict(schema.metadata or {})
        meta[META_STREAM] = self.stream.encode()
        meta[META_SOURCE] = self.source_key.encode()
        self._writer_schema = schema.with_metadata(meta)
        try:
            f = io.FileIO(path, "xb")  # unbuffered: every write reaches the OS before the fsync
        except OSError as exc:
            raise JournalError(f"cannot create segment {path}: {exc}") from exc
        try:
            writer = pa.ipc.new_stream(f, self._writer_schema)
            self._fsync_dir()  # the new directory entry must survive a crash too
        except (OSError, pa.ArrowException) as exc:
            # a full disk: no half-written schema is left behind for the next append or for recovery
            f.close()
            path.unlink(missing_ok=True)
            raise JournalError(f"cannot start segment {path}: {exc}") from exc
        self._file = f
        self._fd = f.fileno()
        self._writer = writer
        self._intact_bytes = 0
        self._schema = schema
        self._open_path = path
        self._open_segno = segno
        self._opened_ns = self._clock_ns()
        self._batches_in_segment = 0

    def _abandon_segment(self, keep_bytes: int) -> Path | None:
        """After a failed write: truncate the open segment to ``keep_bytes`` and seal it (or drop it if empty).

        Truncating frees the torn bytes, so the 8-byte end-of-stream marker nearly always fits even on a full
        disk; if it does not, the segment is kept open on disk and sealed by a later :meth:`seal` (or by
        recovery at the next start). Returns the sealed path, or None.
        """
        path, segno, n = self._open_path, self._open_segno, self._batches_in_segment
        assert path is not None
        try:
            if self._writer is not None:
                self._writer.close()
        except (OSError, pa.ArrowException):
            pass  # the end-of-stream marker is rewritten below
        self._writer = None
        self._schema = None
        self._open_path = None
        self._close_file()
        return self._seal_by_repair(path, segno, keep_bytes if n else 0)

    def _seal_by_repair(self, path: Path, segno: int, keep_bytes: int) -> Path | None:
        sealed = path.with_name(segment_name(self.stream, self.source_key, segno, sealed=True))
        try:
            if keep_bytes == 0:
                path.unlink(missing_ok=True)
            else:
                with open(path, "r+b", buffering=0) as f:
                    f.truncate(keep_bytes)
                    f.seek(keep_bytes)
                    f.write(EOS_MARKER)
                    self._fsync(f.fileno())
                os.replace(path, sealed)
            self._fsync_dir()
            self.durable_batches = self.appended_batches
            self._unsynced_batches = 0
        except OSError as exc:
            log.error("journal: could not seal %s after a failed write (%s); retried at the next seal", path, exc)
            self._unsealed.append((path, segno, keep_bytes))
            return None
        return sealed if keep_bytes else None

    def _retry_unsealed(self) -> None:
        """Seal the segments a failed write left open (their intact prefix is known)."""
        todo, self._unsealed = self._unsealed, []
        for path, segno, keep_bytes in todo:
            self._seal_by_repair(path, segno, keep_bytes)

    def _sync_open(self, now_ns: int) -> None:
        self._fsync(self._fd)
        self._last_sync_ns = now_ns
        self.durable_batches = self.appended_batches
        self._unsynced_batches = 0

    def _close_file(self) -> None:
        if self._file is not None:
            self._file.close()
        self._file = None
        self._fd = -1

    def _fsync_dir(self) -> None:
        fsync_dir(self.directory, self._fsync)
