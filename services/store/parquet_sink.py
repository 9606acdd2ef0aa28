"""Commit sealed journal segments to an idempotent, Hive-partitioned Parquet dataset (DESIGN rules 7-8).

Layout under the store root (a local directory or an S3 prefix, see :mod:`bridgecam.store.fs`)::

    stream=<stream>/bridge=<bridge>/camera=<camera>/date=<YYYY-MM-DD>/part-<stream>-<first>-<last>-<src>.parquet

``date`` is the UTC day of each row's time column (``t_capture_ns`` for corners, displacements, motion;
``t_ns`` for events, health), so a segment that spans midnight is split into two files. ``first``/``last``
are the smallest and largest value of the stream's *order column* in the file (``seq``, 12 digits, for
corners/displacements/motion; the time column, 19 digits, for events and health, whose ``seq`` may be -1);
``src`` is the first 8 hex digits of the SHA-1 of the source key (the producer whose sequence numbers the
rows carry). A file name that already exists with different rows gets a ``-<n>`` suffix.

Commit of one segment:

1. read its intact batches (:func:`~bridgecam.store.journal.read_segment`); rows without a valid
   bridge/camera id, time or order value are *rejected* (written to ``rejected/`` beside the segment as an
   Arrow IPC stream, counted, logged) instead of blocking the sink;
2. drop duplicate rows, i.e. rows with the same (bridge, camera, stream key) as an earlier row of the segment
   or as a row already committed from the same source whose file's range overlaps (read back from
   those files); the stream key is :data:`STREAM_LAYOUTS` ``key_columns`` (e.g. ``seq, t_capture_ns,
   target_id, unit_id, method`` for displacements); duplicates are counted;
3. per (bridge, camera, date) write one file, rows sorted by the order column, zstd, statistics and page
   index on, the Arrow schema stored (types and schema metadata round-trip), row groups sized in **bytes**
   (``row_group_bytes``, default 64 MiB, converted to rows from the in-memory row size);
   local: written under ``<root>/_staging/<name>.<random>.tmp``, fsynced, renamed into place, directory
   fsynced; S3 (no rename): the whole file is built in memory and uploaded to its final key, which becomes
   visible only once the upload completes, then its size is checked;
4. only when every file of the segment is committed, delete the segment.

Replaying a segment (a crash after step 3, or the same data arriving again) therefore adds no rows.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import hashlib
import json
import logging
import os
import re
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from bridgecam.schemas.ids import ID_PATTERN
from bridgecam.store.fs import filesystem_for, fsync_dir, is_local, join
from bridgecam.store.journal import Journal, parse_segment_name, read_segment

log = logging.getLogger(__name__)

MiB = 1024 * 1024
NS_PER_DAY = 86_400 * 1_000_000_000
MAX_ROWS_PER_GROUP = 64 * MiB  # pyarrow's cap on row_group_size
STAGING_DIR = "_staging"
REJECTED_DIR = "rejected"
SEQ_DIGITS = 12
TIME_DIGITS = 19
META_SOURCE = b"bridgecam.store.source"
META_SOURCES = b"bridgecam.store.sources"  # compacted files: JSON {source key: [first, last]}
COMMIT_LOCK = ".commit.lock"  # in the staging directory: commits into a partition and compaction exclude each other

_PART_RE = re.compile(
    r"^part-(?P<stream>[a-z][a-z0-9_]*)-(?P<first>\d+)-(?P<last>\d+)-(?P<src>[0-9a-f]{8})"
    r"(?:-(?P<n>\d+))?(?:-c(?P<hour>\d{2}))?\.parquet$"
)


class StoreInputError(ValueError):
    """A segment or table that cannot be stored as it is (missing required columns)."""


class StoreCommitError(RuntimeError):
    """A commit failed on the storage side (I/O error, incomplete upload); the segment is kept for a retry."""


@dataclass(frozen=True)
class StreamLayout:
    """How one stream is partitioned, named and deduplicated."""

    time_column: str  # gives the date partition (ns since the Unix epoch, UTC)
    order_column: str  # sorts rows in a file and gives the first/last numbers of its name
    key_columns: tuple[str, ...]  # with bridge and camera: the identity of a row within one source


# the capture time is part of every key: a producer restart that reuses sequence numbers is new data, not a
# redelivery (a redelivered row carries the same capture time)
STREAM_LAYOUTS: dict[str, StreamLayout] = {
    "corners": StreamLayout("t_capture_ns", "seq", ("seq", "t_capture_ns", "target_id")),
    "displacements": StreamLayout("t_capture_ns", "seq", ("seq", "t_capture_ns", "target_id", "unit_id", "method")),
    "motion": StreamLayout("t_capture_ns", "seq", ("seq", "t_capture_ns", "unit_id", "method")),
    # events may carry seq = -1 (not tied to a frame): ordered by time, identical rows are duplicates
    "events": StreamLayout("t_ns", "t_ns", ("t_ns", "seq", "kind", "severity", "subject", "message", "service")),
    "health": StreamLayout("t_ns", "t_ns", ("t_ns", "service", "instance")),
    # per-target crops kept for replay (bridgecam.store.crops; schema messages.TARGET_CROP)
    "crops": StreamLayout("t_capture_ns", "seq", ("seq", "t_capture_ns", "target_id")),
}
"""Layouts of the record streams of :data:`bridgecam.schemas.messages.SCHEMAS` that the store keeps."""


def _scalar_key_type(t: pa.DataType) -> bool:
    return bool(
        pa.types.is_integer(t)
        or pa.types.is_string(t)
        or pa.types.is_large_string(t)
        or pa.types.is_boolean(t)
        or pa.types.is_timestamp(t)
        or pa.types.is_date(t)
    )


def layout_for(stream: str, schema: pa.Schema) -> StreamLayout:
    """The layout of ``stream`` for batches of ``schema``.

    A known stream whose schema lacks one of its key columns, and any unknown stream, is deduplicated on
    every integer/string/bool/time column (only rows identical in all of them are duplicates), ordered by
    ``seq`` if present, else by its time column (``t_capture_ns`` or ``t_ns``).

    Raises
    ------
    StoreInputError
        If bridge, camera or a time column is missing.
    """
    names = set(schema.names)
    missing = {"bridge", "camera"} - names
    if missing:
        raise StoreInputError(f"stream {stream!r}: required column(s) {sorted(missing)} missing")
    known = STREAM_LAYOUTS.get(stream)
    if known is not None and {known.time_column, known.order_column} <= names:
        if set(known.key_columns) <= names:
            return known
        log.warning(
            "stream %s: key columns %s not all present; deduplicating on all scalar columns", stream, known.key_columns
        )
        time_col, order_col = known.time_column, known.order_column
    else:
        time_col = next((c for c in ("t_capture_ns", "t_ns") if c in names), "")
        if not time_col:
            raise StoreInputError(f"stream {stream!r}: no time column (t_capture_ns or t_ns)")
        order_col = "seq" if "seq" in names else time_col
    keys = tuple(f.name for f in schema if f.name not in ("bridge", "camera") and _scalar_key_type(f.type))
    return StreamLayout(time_col, order_col, keys)


def source_hash(source_key: str) -> str:
    """8 hex digits identifying a source in file names (SHA-1 of the key)."""
    return hashlib.sha1(source_key.encode()).hexdigest()[:8]


def partition_dir(root: str, stream: str, bridge: str, camera: str, date: dt.date) -> str:
    """``<root>/stream=<s>/bridge=<b>/camera=<c>/date=<YYYY-MM-DD>``."""
    return join(root, f"stream={stream}", f"bridge={bridge}", f"camera={camera}", f"date={date.isoformat()}")


@dataclass(frozen=True)
class PartName:
    """The parts of a committed file name."""

    stream: str
    first: int
    last: int
    src: str
    n: int
    hour: int | None = None  # UTC hour of day of a compacted file (None: a file committed from a segment)


def part_file_name(
    stream: str,
    first: int,
    last: int,
    src: str,
    n: int = 0,
    *,
    digits: int = SEQ_DIGITS,
    hour: int | None = None,
) -> str:
    """``part-<stream>-<first>-<last>-<src>[-<n>][-c<HH>].parquet`` (first/last zero-padded to ``digits``).

    ``-c<HH>`` marks a file written by compaction (:mod:`bridgecam.store.compaction`) holding the rows of
    UTC hour ``HH``; its ``src`` is the hash of its sources' keys joined by newlines, sorted.
    """
    suffix = f"-{n}" if n else ""
    if hour is not None:
        suffix += f"-c{hour:02d}"
    return f"part-{stream}-{first:0{digits}d}-{last:0{digits}d}-{src}{suffix}.parquet"


def parse_part_name(name: str) -> PartName | None:
    """Inverse of :func:`part_file_name`; None for any other file."""
    m = _PART_RE.match(name)
    if m is None:
        return None
    hour = int(m["hour"]) if m["hour"] is not None else None
    return PartName(m["stream"], int(m["first"]), int(m["last"]), m["src"], int(m["n"] or 0), hour)


@dataclass
class CommitReport:
    """Counts of one commit (or, summed, of a sink's lifetime: :attr:`ParquetSink.stats`)."""

    segments: int = 0
    rows_in: int = 0
    rows_written: int = 0
    duplicates_dropped: int = 0
    rows_rejected: int = 0
    files_written: int = 0
    files_skipped: int = 0  # (bridge, camera, date) groups whose rows were all committed already
    torn_bytes: int = 0
    paths: list[str] = field(default_factory=list)

    def add(self, other: CommitReport) -> None:
        """Accumulate ``other`` into this report."""
        for name in (
            "segments",
            "rows_in",
            "rows_written",
            "duplicates_dropped",
            "rows_rejected",
            "files_written",
            "files_skipped",
            "torn_bytes",
        ):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.paths.extend(other.paths)


def _time_ns(col: pa.ChunkedArray) -> pa.ChunkedArray:
    if pa.types.is_timestamp(col.type):
        return pc.cast(pc.cast(col, pa.timestamp("ns", col.type.tz)), pa.int64())
    return pc.cast(col, pa.int64())


def _valid_ids(col: pa.ChunkedArray | pa.Array) -> pa.Array:
    """True where ``col`` holds a valid id (checked once per distinct value; null is invalid)."""
    distinct = pc.unique(col).drop_null().to_pylist()
    good = pa.array([v for v in distinct if ID_PATTERN.match(v)], col.type)
    return pc.fill_null(pc.is_in(col, value_set=good), False)


def _valid_rows(table: pa.Table, layout: StreamLayout) -> pa.ChunkedArray:
    ok = pc.and_(_valid_ids(table["bridge"]), _valid_ids(table["camera"]))
    for name in {layout.time_column, layout.order_column}:
        col = _time_ns(table[name]) if name == layout.time_column else pc.cast(table[name], pa.int64())
        ok = pc.and_(ok, pc.fill_null(pc.greater_equal(col, 0), False))
    return ok


def _group_bounds(table: pa.Table, columns: Sequence[str]) -> list[tuple[int, int]]:
    """``(start, stop)`` of the runs of equal values of ``columns`` in a table sorted by them."""
    n = table.num_rows
    if n == 0:
        return []
    change = np.zeros(n, dtype=bool)
    change[0] = True
    for c in columns:
        col = table[c].combine_chunks()
        change[1:] |= pc.not_equal(col.slice(1), col.slice(0, n - 1)).to_numpy(zero_copy_only=False)
    starts = np.flatnonzero(change)
    stops = np.append(starts[1:], n)
    return [(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


class ParquetSink:
    """Turns sealed journal segments into Parquet files, idempotently (DESIGN rules 7-8).

    Parameters
    ----------
    root : str
        Store root: a local path, ``file://…`` or ``s3://bucket/prefix`` (then ``filesystem`` should come
        from :func:`~bridgecam.store.fs.filesystem_for` with the endpoint and credentials), or the
        root *inside* ``filesystem`` as returned by ``filesystem_for``.
    filesystem : pyarrow.fs.FileSystem, optional
        Where ``root`` lives; derived from ``root`` if None.
    row_group_bytes : int
        Target uncompressed size of a row group (default 64 MiB).
    compression : str
        Parquet codec (``zstd``, ``snappy``, ``lz4``, ``gzip``, ``none``).
    compression_level : int, optional
        Codec level (None: the codec's default).
    dedup_keys : mapping, optional
        Per-stream override of :data:`STREAM_LAYOUTS` key columns.
    rejected_dir : str or Path, optional
        Where rejected rows go (default: ``rejected/`` beside each segment).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        filesystem: pafs.FileSystem | None = None,
        *,
        row_group_bytes: int = 64 * MiB,
        compression: str = "zstd",
        compression_level: int | None = None,
        dedup_keys: Mapping[str, Sequence[str]] | None = None,
        rejected_dir: str | os.PathLike[str] | None = None,
    ) -> None:
        if filesystem is None:
            filesystem, root_path = filesystem_for(root)
        else:
            text = os.fspath(root)
            root_path = text.removeprefix("s3://").rstrip("/") if not is_local(filesystem) else os.path.abspath(text)
        if row_group_bytes <= 0:
            raise ValueError(f"row_group_bytes must be > 0, got {row_group_bytes}")
        self.fs = filesystem
        self.root = root_path
        self.local = is_local(filesystem)
        self.row_group_bytes = int(row_group_bytes)
        self.compression = compression
        self.compression_level = compression_level
        self.dedup_keys = {k: tuple(v) for k, v in (dedup_keys or {}).items()}
        self.rejected_dir = Path(rejected_dir) if rejected_dir is not None else None
        self.stats = CommitReport()
        self._recovered = False
        try:
            self.ensure_recovered()
        except StoreCommitError as exc:  # the store unreachable at start-up (S3 down): checked again before a commit
            log.error("store: %s; checked again before the first commit", exc)

    def ensure_recovered(self) -> None:
        """Finish or undo a compaction a crash interrupted (once, before anything is committed).

        Raises
        ------
        StoreCommitError
            If the store cannot be read (an S3 endpoint down); the next commit tries again.
        """
        if self._recovered:
            return
        from bridgecam.store.compaction import recover  # imports this module

        try:
            recover(self)
        except (OSError, pa.ArrowException) as exc:
            raise StoreCommitError(f"cannot check {self.root} for an interrupted compaction: {exc}") from exc
        self._recovered = True

    # ------------------------------------------------------------------ public API

    def commit_segment(self, segment: str | os.PathLike[str], *, delete: bool = True) -> CommitReport:
        """Commit one sealed segment; delete it afterwards unless ``delete`` is False.

        A segment that cannot be stored at all (missing bridge/camera/time columns) is moved to the rejected
        directory, counted and logged. Storage failures raise :class:`StoreCommitError` and keep the segment.
        """
        self.ensure_recovered()
        path = Path(segment)
        contents = read_segment(path)
        report = CommitReport(segments=1, torn_bytes=contents.torn_bytes)
        parsed = parse_segment_name(path.name)
        stream = contents.stream or (parsed[0] if parsed else "")
        source_key = contents.source_key or (parsed[1] if parsed else path.name)
        if contents.schema is not None and contents.rows:
            table = pa.Table.from_batches(contents.batches, schema=contents.schema)
            try:
                sub, rejected = self._commit_table(table, stream, source_key)
            except StoreInputError as exc:
                log.error("store: rejecting segment %s: %s", path, exc)
                sub, rejected = CommitReport(rows_in=table.num_rows), table
            report.add(sub)
            if rejected is not None and rejected.num_rows:
                self._write_rejected(path, rejected)
                report.rows_rejected += rejected.num_rows
        if delete:
            path.unlink()
            fsync_dir(path.parent)
        log.info(
            "store: committed %s: %d rows in, %d written, %d duplicates, %d rejected, %d files",
            path.name,
            report.rows_in,
            report.rows_written,
            report.duplicates_dropped,
            report.rows_rejected,
            report.files_written,
        )
        self.stats.add(report)
        return report

    def commit_table(self, table: pa.Table | pa.RecordBatch, stream: str, source_key: str) -> CommitReport:
        """Commit rows that did not come through a journal (same naming and deduplication).

        Rejected rows are counted and logged but not kept; journal them first if they must survive.
        """
        self.ensure_recovered()
        if isinstance(table, pa.RecordBatch):
            table = pa.Table.from_batches([table])
        report, rejected = self._commit_table(table, stream, source_key)
        if rejected is not None and rejected.num_rows:
            log.error(
                "store: %d %s row(s) from %s rejected (invalid id, time or order value)",
                rejected.num_rows,
                stream,
                source_key,
            )
            report.rows_rejected += rejected.num_rows
        self.stats.add(report)
        return report

    def commit_sealed(self, journal: Journal) -> CommitReport:
        """Commit every sealed segment of ``journal``, oldest first."""
        total = CommitReport()
        for seg in journal.sealed_segments():
            total.add(self.commit_segment(seg))
        return total

    def commit_pending(self, directory: str | os.PathLike[str]) -> CommitReport:
        """Commit every sealed segment in a journal directory (any stream and source), oldest first per file name."""
        total = CommitReport()
        segs = sorted(p for p in Path(directory).iterdir() if (n := parse_segment_name(p.name)) and n[3])
        for seg in segs:
            total.add(self.commit_segment(seg))
        return total

    def flush(self, journal: Journal) -> CommitReport:
        """Seal ``journal``'s open segment and commit everything sealed (used at shutdown)."""
        journal.seal()
        return self.commit_sealed(journal)

    # ------------------------------------------------------------------ internals

    def _layout(self, stream: str, schema: pa.Schema) -> StreamLayout:
        layout = layout_for(stream, schema)
        override = self.dedup_keys.get(stream)
        if override is not None:
            missing = set(override) - set(schema.names)
            if missing:
                raise StoreInputError(f"stream {stream!r}: dedup key column(s) {sorted(missing)} missing")
            layout = StreamLayout(layout.time_column, layout.order_column, override)
        return layout

    def _commit_table(self, table: pa.Table, stream: str, source_key: str) -> tuple[CommitReport, pa.Table | None]:
        report = CommitReport(rows_in=table.num_rows)
        if table.num_rows == 0:
            return report, None
        layout = self._layout(stream, table.schema)
        schema = table.schema
        table = table.combine_chunks()  # a segment holds one small batch per append: compute on one chunk
        valid = _valid_rows(table, layout)
        rejected = table.filter(pc.invert(valid))
        table = table.filter(valid)
        n = table.num_rows
        if n == 0:
            return report, rejected
        bytes_per_row = max(1.0, table.nbytes / n)
        days = np.floor_divide(_time_ns(table[layout.time_column]).to_numpy(), NS_PER_DAY)
        work = table.append_column("__date", pa.array(days.astype("datetime64[D]"), pa.date32()))
        work = work.append_column("__row", pa.array(np.arange(n, dtype=np.int64)))
        keys = list(dict.fromkeys(["bridge", "camera", *layout.key_columns]))
        first = work.group_by(keys, use_threads=False).aggregate([("__row", "min")])["__row_min"]
        keep = np.sort(first.to_numpy())
        report.duplicates_dropped += n - len(keep)
        work = work.take(pa.array(keep))
        work = work.sort_by([(c, "ascending") for c in ("bridge", "camera", "__date", layout.order_column, "__row")])
        src = source_hash(source_key)
        digits = SEQ_DIGITS if layout.order_column == "seq" else TIME_DIGITS
        for start, stop in _group_bounds(work, ("bridge", "camera", "__date")):
            group = work.slice(start, stop - start)
            bridge, camera = group["bridge"][0].as_py(), group["camera"][0].as_py()
            date = group["__date"][0].as_py()
            directory = partition_dir(self.root, stream, bridge, camera, date)
            group, dups, taken = self._drop_committed(group, directory, stream, src, layout, keys)
            report.duplicates_dropped += dups
            if group.num_rows == 0:
                report.files_skipped += 1
                continue
            order = pc.cast(group[layout.order_column], pa.int64())
            lo, hi = pc.min(order).as_py(), pc.max(order).as_py()
            k = 0
            while part_file_name(stream, lo, hi, src, k, digits=digits) in taken:
                k += 1
            name = part_file_name(stream, lo, hi, src, k, digits=digits)
            out = group.drop_columns(["__date", "__row"])
            meta = dict(schema.metadata or {})
            meta[META_SOURCE] = source_key.encode()
            out = out.cast(schema).replace_schema_metadata(meta)
            rows_per_group = int(min(MAX_ROWS_PER_GROUP, max(1, self.row_group_bytes // bytes_per_row)))
            final = join(directory, name)
            self._write_file(out, final, rows_per_group, layout.order_column)
            report.rows_written += out.num_rows
            report.files_written += 1
            report.paths.append(final)
        return report, rejected

    def _list_parts(self, directory: str) -> list[tuple[str, PartName]]:
        infos = self.fs.get_file_info(pafs.FileSelector(directory, allow_not_found=True))
        out = []
        for info in infos:
            if info.type == pafs.FileType.File and (p := parse_part_name(info.base_name)) is not None:
                out.append((info.path, p))
        return out

    def _drop_committed(
        self, group: pa.Table, directory: str, stream: str, src: str, layout: StreamLayout, keys: list[str]
    ) -> tuple[pa.Table, int, set[str]]:
        """Remove rows already committed from the same source; also return the names that are taken.

        Only files of the same stream and source whose order range overlaps the group's are read (their key
        columns only). A file that cannot be read (an upload cut off by a crash) is not taken: it is
        overwritten, and it does not count for deduplication.
        """
        order = pc.cast(group[layout.order_column], pa.int64())
        lo, hi = pc.min(order).as_py(), pc.max(order).as_py()
        taken: set[str] = set()
        committed: list[pa.Table] = []
        for path, part in self._list_parts(directory):
            if part.stream != stream or part.last < lo or part.first > hi:
                taken.add(path.rsplit("/", 1)[-1])
                continue
            if part.src != src and not (part.hour is not None and self._holds_source(path, src, lo, hi)):
                taken.add(path.rsplit("/", 1)[-1])
                continue
            try:
                with self.fs.open_input_file(path) as f:
                    committed.append(pq.ParquetFile(f).read(columns=keys))
            except (OSError, pa.ArrowException) as exc:
                log.warning("store: %s is unreadable (%s); it will be overwritten", path, exc)
                continue
            taken.add(path.rsplit("/", 1)[-1])
        if not committed:
            return group, 0, taken
        new = group.select(keys).append_column("__src", pa.array(np.ones(group.num_rows, dtype=np.int8)))
        new = new.append_column("__pos", pa.array(np.arange(group.num_rows, dtype=np.int64)))
        old = [
            t.append_column("__src", pa.array(np.zeros(t.num_rows, dtype=np.int8))).append_column(
                "__pos", pa.array(np.full(t.num_rows, -1, dtype=np.int64))
            )
            for t in committed
        ]
        both = pa.concat_tables([*old, new], promote_options="permissive")
        agg = both.group_by(keys, use_threads=False).aggregate([("__src", "min"), ("__pos", "max")])
        fresh = agg.filter(pc.equal(agg["__src_min"], 1))["__pos_max"].to_numpy()
        fresh = np.sort(fresh)
        return group.take(pa.array(fresh)), group.num_rows - len(fresh), taken

    def _holds_source(self, path: str, src: str, lo: int, hi: int) -> bool:
        """True if the compacted file ``path`` holds rows of source ``src`` in the order range [lo, hi]."""
        try:
            with self.fs.open_input_file(path) as f:
                meta = pq.ParquetFile(f).schema_arrow.metadata or {}
        except (OSError, pa.ArrowException):
            return False
        for key, (first, last) in json.loads(meta.get(META_SOURCES, b"{}")).items():
            if source_hash(key) == src and not (last < lo or first > hi):
                return True
        return False

    def _parquet_options(self, schema: pa.Schema, order_column: str, cluster: str | None = None) -> dict[str, object]:
        first = [cluster] if cluster else []
        return {
            "compression": self.compression,
            "compression_level": self.compression_level,
            "use_dictionary": True,
            "write_statistics": True,
            "write_page_index": True,
            "store_schema": True,
            "sorting_columns": [pq.SortingColumn(schema.get_field_index(c)) for c in [*first, order_column]],
        }

    def _write_file(
        self,
        table: pa.Table,
        final: str,
        rows_per_group: int,
        order_column: str,
        *,
        cluster: str | None = None,
        lock: bool = True,
    ) -> None:
        """Write ``table`` to ``final`` durably; ``cluster``: rows sorted by it, one row group per value run.

        ``lock=False``: the caller holds :func:`commit_lock` already (compaction).
        """
        opts = self._parquet_options(table.schema, order_column, cluster)
        try:
            if self.local:
                staging = Path(self.root) / STAGING_DIR
                staging.mkdir(parents=True, exist_ok=True)
                tmp = staging / f"{final.rsplit('/', 1)[-1]}.{uuid.uuid4().hex[:12]}.tmp"
                try:
                    with open(tmp, "wb") as f:
                        write_parquet(table, f, rows_per_group, opts, cluster)
                        f.flush()
                        os.fsync(f.fileno())
                    target = Path(final)
                    with commit_lock(self.root) if lock else contextlib.nullcontext():
                        _makedirs_durable(target.parent)
                        os.replace(tmp, target)
                        fsync_dir(target.parent)
                finally:
                    tmp.unlink(missing_ok=True)
            else:
                # no rename on S3: build the complete file first, then one upload to the final key; an upload
                # becomes visible only when complete, but pyarrow completes it even when a writer raises
                # midway, so nothing is streamed from the Parquet writer itself
                sink = pa.BufferOutputStream()
                write_parquet(table, sink, rows_per_group, opts, cluster)
                data = sink.getvalue()
                out = self.fs.open_output_stream(final)
                out.write(data)
                out.close()
                size = self.fs.get_file_info(final).size
                if size != data.size:
                    self.fs.delete_file(final)
                    raise StoreCommitError(f"upload of {final} incomplete: {size} of {data.size} bytes")
        except (OSError, pa.ArrowException) as exc:
            raise StoreCommitError(f"could not commit {final}: {exc}") from exc

    def _write_rejected(self, segment: Path, rejected: pa.Table) -> None:
        directory = self.rejected_dir or segment.parent / REJECTED_DIR
        directory.mkdir(parents=True, exist_ok=True)
        target = directory / segment.name
        k = 0
        while target.exists():
            k += 1
            target = directory / f"{segment.name}.{k}"
        with open(target, "wb") as f:
            with pa.ipc.new_stream(f, rejected.schema) as w:
                w.write_table(rejected)
            f.flush()
            os.fsync(f.fileno())
        fsync_dir(directory)
        log.error(
            "store: %d row(s) of %s rejected (invalid id, time or order value) -> %s",
            rejected.num_rows,
            segment.name,
            target,
        )


def write_parquet(
    table: pa.Table, where: object, rows_per_group: int, opts: dict[str, object], cluster: str | None = None
) -> None:
    """``pq.write_table``; with ``cluster`` (rows sorted by that column), a row group never spans two values,
    so a reader's filter on it skips the other values' row groups by their statistics."""
    if cluster is None:
        pq.write_table(table, where, row_group_size=rows_per_group, **opts)  # type: ignore[arg-type]
        return
    with pq.ParquetWriter(where, table.schema, **opts) as w:  # type: ignore[arg-type]
        for start, stop in _group_bounds(table, (cluster,)):
            w.write_table(table.slice(start, stop - start), row_group_size=rows_per_group)


@contextlib.contextmanager
def commit_lock(root: str) -> Iterator[None]:
    """Exclusive lock of a local store root: a commit into a partition and a compaction never overlap.

    Compaction (:mod:`bridgecam.store.compaction`) replaces a whole partition directory at once; a file
    renamed into the old directory meanwhile would be lost with it. The lock is an ``flock`` on
    ``<root>/_staging/.commit.lock``, so it also holds between processes on one host.
    """
    staging = Path(root) / STAGING_DIR
    staging.mkdir(parents=True, exist_ok=True)
    fd = os.open(staging / COMMIT_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _makedirs_durable(path: Path) -> None:
    """``mkdir -p`` that fsyncs the parent of every directory it creates (so the new entries survive a crash)."""
    missing = []
    p = path
    while not p.exists():
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        try:
            d.mkdir()
        except FileExistsError:
            continue
        fsync_dir(d.parent)
