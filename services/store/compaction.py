"""Compaction: merge a partition's small Parquet files into one file per stream, camera and UTC hour.

The sink (:mod:`bridgecam.store.parquet_sink`) writes one file per journal segment, i.e. one every commit
interval per source; a day at the service default (10 s) is 8,640 files per stream and source. Compaction
rewrites each ``stream=/bridge=/camera=/date=`` partition so that every UTC hour holds **one** file
``part-<stream>-<first>-<last>-<src>-c<HH>.parquet`` with the rows of that hour from every source, sorted by
``target_id`` (for streams that have one) and then the order column, with no row group spanning two targets
(so a reader's ``target_id = …`` filter skips the others by their statistics), row groups otherwise sized
in bytes like the sink's, duplicate rows (same
``(bridge, camera, key columns)``) dropped. Its Arrow schema metadata keeps ``bridgecam.store.sources``,
a JSON map ``{source key: [first, last]}``, so the sink still deduplicates a late redelivery against it.

Only hours that need it are rewritten: an hour touched by two or more files (a file touches every hour
between the smallest and largest value of its time column), closed over the files that span several hours.
An hour already held by one file is left alone, so compacting a full day again costs only its new hour.

Exactly-once through a crash (a reader never sees the small files and the merged file as live data together):

- **local store**: the new partition is built beside the old one, in ``<root>/_staging/compact-<id>/``: a
  hard link of every file that stays, plus the merged files, each fsynced. One ``renameat2(RENAME_EXCHANGE)``
  then swaps the two directories atomically, and the old one (now in staging) is deleted. A crash before the
  swap leaves the partition as it was; a crash after it leaves it compacted; either way the staging
  directory is garbage that :func:`recover` removes. Commits take the same lock
  (:func:`~bridgecam.store.parquet_sink.commit_lock`), so no file lands in the old directory meanwhile.
- **S3** (no rename, no multi-object transaction): an intent ``<root>/_compaction/<id>.json`` naming the
  inputs and outputs is written first, then the merged files are uploaded (an upload is visible only once
  complete), then the inputs deleted, then the intent. :func:`recover` rolls an intent forward (every output
  exists: delete the inputs left) or back (delete the outputs). A plain-glob reader can see both for the
  duration of the deletes; the next compaction removes any duplicate row that a crash left (the merge
  deduplicates).

The ``fault`` hook (``fault(step)`` called after ``"staged"``, ``"swapped"`` / ``"uploaded"``) lets a test
stop a compaction between steps, as a crash would.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import json
import logging
import os
import shutil
import uuid
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from bridgecam.store.fs import fsync_dir, join
from bridgecam.store.parquet_sink import (
    MAX_ROWS_PER_GROUP,
    META_SOURCE,
    META_SOURCES,
    SEQ_DIGITS,
    STAGING_DIR,
    TIME_DIGITS,
    ParquetSink,
    PartName,
    _time_ns,
    commit_lock,
    layout_for,
    parse_part_name,
    part_file_name,
    source_hash,
    write_parquet,
)

log = logging.getLogger(__name__)

NS_PER_HOUR = 3_600 * 1_000_000_000
READ_THREADS = 4  # files read in parallel (pyarrow releases the GIL; S3 reads overlap their latency)
INTENT_DIR = "_compaction"
STAGED_PREFIX = "compact-"
_RENAME_EXCHANGE = 2
Fault = Callable[[str], None]


class CompactionError(RuntimeError):
    """A compaction that could not complete; the partition is left as it was (or as the recovery leaves it)."""


@dataclass
class CompactionReport:
    """What one :func:`compact` call did."""

    partitions: int = 0
    files_in: int = 0
    files_out: int = 0
    rows_in: int = 0
    rows_out: int = 0
    duplicates_dropped: int = 0
    paths: list[str] = field(default_factory=list)

    def add(self, other: CompactionReport) -> None:
        """Accumulate ``other`` into this report."""
        for name in ("partitions", "files_in", "files_out", "rows_in", "rows_out", "duplicates_dropped"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.paths.extend(other.paths)


@dataclass(frozen=True)
class _File:
    path: str
    name: PartName
    hours: tuple[int, ...]  # absolute hours (ns // NS_PER_HOUR) the file's rows touch


class _NoExchange(OSError):
    """The filesystem cannot swap two directories atomically."""


_EXCHANGE_WORKS: dict[str, bool] = {}


def _no_fault(step: str) -> None:
    return None


def _exchange(a: str, b: str) -> None:
    """Atomically swap two directories (Linux ``renameat2(RENAME_EXCHANGE)``)."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    at_fdcwd = -100
    if libc.renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"renameat2(RENAME_EXCHANGE) {a} <-> {b}: {os.strerror(err)}")


def partitions(sink: ParquetSink, streams: Iterable[str] | None = None) -> list[str]:
    """Every ``date=`` partition directory under the store root (of ``streams`` only, if given)."""
    out: list[str] = []

    def children(path: str, prefix: str) -> list[str]:
        infos = sink.fs.get_file_info(pafs.FileSelector(path, allow_not_found=True))
        return sorted(i.path for i in infos if i.type == pafs.FileType.Directory and i.base_name.startswith(prefix))

    wanted = set(streams) if streams is not None else None
    for s in children(sink.root, "stream="):
        if wanted is not None and s.rsplit("=", 1)[-1] not in wanted:
            continue
        for b in children(s, "bridge="):
            for c in children(b, "camera="):
                out.extend(children(c, "date="))
    return out


def _stream_of(partition: str) -> str:
    for part in partition.split("/"):
        if part.startswith("stream="):
            return part.removeprefix("stream=")
    raise ValueError(f"not a partition directory: {partition}")


def _read(sink: ParquetSink, path: str) -> pa.Table:
    with sink.fs.open_input_file(path) as fh:
        return pq.ParquetFile(fh).read()


def _hours_of(stream: str, name: PartName, table: pa.Table | None) -> tuple[int, ...]:
    """Absolute hours a file's rows touch (a compacted file: ``-1 - HH``, resolved in :func:`_plan`)."""
    if name.hour is not None or table is None:
        return (-1 - (name.hour or 0),)
    t = _time_ns(table[layout_for(stream, table.schema).time_column]).to_numpy()
    return tuple(range(int(t.min()) // NS_PER_HOUR, int(t.max()) // NS_PER_HOUR + 1))


def _plan(files: list[_File], day_hour0: int) -> tuple[list[_File], set[int]]:
    """The files to merge and the hours to write: hours touched by >= 2 files, closed over spanning files."""
    resolved = [_File(f.path, f.name, tuple(day_hour0 + (-1 - h) if h < 0 else h for h in f.hours)) for f in files]
    count: dict[int, int] = {}
    for f in resolved:
        for h in f.hours:
            count[h] = count.get(h, 0) + 1
    hours = {h for h, n in count.items() if n >= 2}
    chosen: list[_File] = []
    while True:
        chosen = [f for f in resolved if hours.intersection(f.hours)]
        more = {h for f in chosen for h in f.hours} - hours
        if not more:
            return chosen, hours
        hours |= more


def _merge(
    sink: ParquetSink, stream: str, files: list[_File], loaded: dict[str, pa.Table]
) -> tuple[pa.Table, dict[str, list[int]], int]:
    """Rows of ``files`` deduplicated, with the per-source order ranges; also the number of duplicates."""
    tables = []
    sources: dict[str, list[int]] = {}
    missing = [f.path for f in files if f.path not in loaded]
    with ThreadPoolExecutor(READ_THREADS) as pool:
        loaded = {**loaded, **dict(zip(missing, pool.map(lambda p: _read(sink, p), missing), strict=True))}
    for f in files:
        t = loaded[f.path]
        meta = t.schema.metadata or {}
        if META_SOURCES in meta:
            for key, (lo, hi) in json.loads(meta[META_SOURCES]).items():
                _widen(sources, key, lo, hi)
        elif META_SOURCE in meta:
            _widen(sources, meta[META_SOURCE].decode(), f.name.first, f.name.last)
        tables.append(t)
    metadata = dict(tables[-1].schema.metadata or {})
    table = pa.concat_tables([t.replace_schema_metadata(None) for t in tables], promote_options="permissive")
    layout = sink._layout(stream, table.schema)
    keys = list(dict.fromkeys(["bridge", "camera", *layout.key_columns]))
    n = table.num_rows
    table = table.combine_chunks().append_column("__row", pa.array(np.arange(n, dtype=np.int64)))
    keep = np.sort(table.group_by(keys, use_threads=False).aggregate([("__row", "min")])["__row_min"].to_numpy())
    table = table.take(pa.array(keep)).drop_columns(["__row"])
    metadata.pop(META_SOURCE, None)
    if len(sources) == 1:
        metadata[META_SOURCE] = next(iter(sources)).encode()
    metadata[META_SOURCES] = json.dumps(sources, sort_keys=True).encode()
    return table.replace_schema_metadata(metadata), sources, n - len(keep)


def _widen(sources: dict[str, list[int]], key: str, lo: int, hi: int) -> None:
    cur = sources.get(key)
    sources[key] = [lo, hi] if cur is None else [min(cur[0], lo), max(cur[1], hi)]


Output = tuple[str, pa.Table, int, str, str | None]  # file name, rows, rows per group, order column, cluster
CLUSTER_COLUMN = "target_id"  # compacted files of streams that have it: sorted by it, one row group per target


def _outputs(sink: ParquetSink, stream: str, table: pa.Table, hours: set[int]) -> list[Output]:
    """``(file name, rows, rows per group, order column)`` per hour of ``hours``, rows sorted by the order column."""
    layout = sink._layout(stream, table.schema)
    hour_of = np.floor_divide(_time_ns(table[layout.time_column]).to_numpy(), NS_PER_HOUR)
    digits = SEQ_DIGITS if layout.order_column == "seq" else TIME_DIGITS
    bytes_per_row = max(1.0, table.nbytes / max(1, table.num_rows))
    rows_per_group = int(min(MAX_ROWS_PER_GROUP, max(1, sink.row_group_bytes // bytes_per_row)))
    sources = json.loads(table.schema.metadata[META_SOURCES])
    src = source_hash("\n".join(sorted(sources)))
    out = []
    for h in sorted(hours):
        rows = table.filter(pa.array(hour_of == h))
        if rows.num_rows == 0:
            continue
        cluster = CLUSTER_COLUMN if CLUSTER_COLUMN in rows.schema.names else None
        by = [c for c in (cluster, layout.order_column, layout.time_column) if c]
        rows = rows.sort_by([(c, "ascending") for c in dict.fromkeys(by)])
        order = pc.cast(rows[layout.order_column], pa.int64())
        name = part_file_name(
            stream, pc.min(order).as_py(), pc.max(order).as_py(), src, digits=digits, hour=int(h % 24)
        )
        out.append((name, rows, rows_per_group, layout.order_column, cluster))
    return out


def compact_partition(sink: ParquetSink, partition: str, *, fault: Fault = _no_fault) -> CompactionReport:
    """Compact one ``date=`` partition (see the module docstring); a no-op if every hour has one file."""
    stream = _stream_of(partition)
    report = CompactionReport()
    lock = commit_lock(sink.root) if sink.local else _null_lock()
    with lock:
        infos = sink.fs.get_file_info(pafs.FileSelector(partition, allow_not_found=True))
        parts = [(i.path, p) for i in infos if i.type == pafs.FileType.File and (p := parse_part_name(i.base_name))]
        if len(parts) < 2:
            return report
        day = np.datetime64(partition.rsplit("date=", 1)[-1], "D").astype(np.int64)
        small = [path for path, name in parts if name.hour is None]  # read once (threads), hours from the rows
        with ThreadPoolExecutor(READ_THREADS) as pool:
            loaded = dict(zip(small, pool.map(lambda p: _read(sink, p), small), strict=True))
        files = [_File(path, name, _hours_of(stream, name, loaded.get(path))) for path, name in parts]
        chosen, hours = _plan(files, int(day) * 24)
        if not chosen:
            return report
        table, _sources, dups = _merge(sink, stream, chosen, loaded)
        outputs = _outputs(sink, stream, table, hours)
        report = CompactionReport(
            partitions=1,
            files_in=len(chosen),
            files_out=len(outputs),
            rows_in=table.num_rows + dups,
            rows_out=sum(o[1].num_rows for o in outputs),
            duplicates_dropped=dups,
            paths=[join(partition, name) for name, *_ in outputs],
        )
        if report.rows_out != table.num_rows:
            raise CompactionError(f"{partition}: {table.num_rows} rows merged but {report.rows_out} placed in hours")
        if sink.local and _EXCHANGE_WORKS.get(sink.root, True):
            try:
                _swap_local(sink, partition, chosen, outputs, fault)
            except _NoExchange as exc:  # e.g. a filesystem without RENAME_EXCHANGE: the intent-log path
                log.warning("compaction: %s; using the intent log (a reader may briefly see both sets)", exc)
                _EXCHANGE_WORKS[sink.root] = False
                _replace_remote(sink, partition, chosen, outputs, fault)
        else:
            _replace_remote(sink, partition, chosen, outputs, fault)
    log.info(
        "compaction %s: %d files -> %d, %d rows, %d duplicates dropped",
        partition,
        report.files_in,
        report.files_out,
        report.rows_out,
        report.duplicates_dropped,
    )
    return report


class _null_lock:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def _swap_local(sink: ParquetSink, partition: str, chosen: list[_File], outputs: list[Output], fault: Fault) -> None:
    staging = Path(sink.root) / STAGING_DIR
    new = staging / f"{STAGED_PREFIX}{uuid.uuid4().hex[:12]}"
    new.mkdir(parents=True)
    fsync_dir(staging)
    gone = {f.path.rsplit("/", 1)[-1] for f in chosen}
    for entry in os.scandir(partition):
        if entry.is_file() and entry.name not in gone:
            os.link(entry.path, new / entry.name)
    for name, rows, per_group, order_column, cluster in outputs:
        tmp = new / f".{name}.tmp"
        opts = sink._parquet_options(rows.schema, order_column, cluster)
        with open(tmp, "wb") as fh:
            write_parquet(rows, fh, per_group, opts, cluster)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, new / name)
    fsync_dir(new)
    fault("staged")
    try:
        _exchange(str(new), partition)
    except OSError as exc:
        shutil.rmtree(new, ignore_errors=True)
        if exc.errno in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EXDEV):
            raise _NoExchange(str(exc)) from exc
        raise
    fsync_dir(Path(partition).parent)
    fsync_dir(staging)
    fault("swapped")
    shutil.rmtree(new)  # the old partition, now in staging
    fsync_dir(staging)


def _replace_remote(
    sink: ParquetSink, partition: str, chosen: list[_File], outputs: list[Output], fault: Fault
) -> None:
    intents = join(sink.root, INTENT_DIR)
    intent_path = join(intents, f"{uuid.uuid4().hex}.json")
    intent = {
        "partition": partition,
        "inputs": [f.path for f in chosen],
        "outputs": [join(partition, name) for name, *_ in outputs],
    }
    if sink.local:  # the fallback for a local filesystem without RENAME_EXCHANGE: the intent must be durable
        Path(intents).mkdir(parents=True, exist_ok=True)
        with open(intent_path, "wb") as fh:
            fh.write(json.dumps(intent).encode())
            fh.flush()
            os.fsync(fh.fileno())
        fsync_dir(intents)
    else:
        with sink.fs.open_output_stream(intent_path) as f:
            f.write(json.dumps(intent).encode())
    for name, rows, per_group, order_column, cluster in outputs:
        sink._write_file(rows, join(partition, name), per_group, order_column, cluster=cluster, lock=False)
    fault("uploaded")
    _delete(sink.fs, [p for p in intent["inputs"] if p not in intent["outputs"]])
    sink.fs.delete_file(intent_path)


def _delete(fs: pafs.FileSystem, paths: list[str]) -> None:
    for p in paths:
        try:
            fs.delete_file(p)
        except FileNotFoundError:
            continue


def recover(sink: ParquetSink) -> int:
    """Finish or undo compactions a crash interrupted; returns how many it found (module docstring)."""
    found = 0
    if sink.local and (Path(sink.root) / STAGING_DIR).is_dir():
        staging = Path(sink.root) / STAGING_DIR
        with commit_lock(sink.root):  # never the staging directory of a compaction still running elsewhere
            for d in staging.iterdir():
                if d.is_dir() and d.name.startswith(STAGED_PREFIX):
                    log.warning("compaction: removing %s left by an interrupted compaction", d)
                    shutil.rmtree(d)
                    found += 1
            if found:
                fsync_dir(staging)
    intents = join(sink.root, INTENT_DIR)
    infos = sink.fs.get_file_info(pafs.FileSelector(intents, allow_not_found=True))
    for info in infos:
        if info.type != pafs.FileType.File or not info.base_name.endswith(".json"):
            continue
        found += 1
        with sink.fs.open_input_stream(info.path) as f:
            intent = json.loads(f.read())
        outputs = intent["outputs"]
        present = [i.type == pafs.FileType.File for i in sink.fs.get_file_info(outputs)]
        if all(present):
            log.warning("compaction: rolling forward %s (deleting its inputs)", intent["partition"])
            _delete(sink.fs, [p for p in intent["inputs"] if p not in outputs])
        else:
            log.warning("compaction: rolling back %s (deleting its outputs)", intent["partition"])
            _delete(sink.fs, [p for p, ok in zip(outputs, present, strict=True) if ok])
        sink.fs.delete_file(info.path)
    return found


def compact(sink: ParquetSink, streams: Iterable[str] | None = None, *, fault: Fault = _no_fault) -> CompactionReport:
    """Recover interrupted compactions, then compact every partition of the store (of ``streams`` if given)."""
    recover(sink)
    total = CompactionReport()
    for p in partitions(sink, streams):
        total.add(compact_partition(sink, p, fault=fault))
    return total


def compact_crowded(sink: ParquetSink, paths: Iterable[str], max_files: int = 64) -> CompactionReport:
    """Compact the partitions of ``paths`` (files just committed) that hold more than ``max_files`` files.

    Called after every commit, it bounds the number of files a partition holds at any time (so a commit's
    listing and a reader's open stay cheap) and leaves little for the shutdown compaction to do.
    """
    total = CompactionReport()
    paths = list(paths)
    if paths:
        sink.ensure_recovered()
    for partition in sorted({p.rsplit("/", 1)[0] for p in paths}):
        infos = sink.fs.get_file_info(pafs.FileSelector(partition, allow_not_found=True))
        if sum(1 for i in infos if parse_part_name(i.base_name) is not None) > max_files:
            total.add(compact_partition(sink, partition))
    return total
