"""History queries over the Parquet store: one stream of one camera, filtered by target and time.

:func:`query_history` is what the store's Zenoh queryable answers with. It reads only the partitions that can
hold matching rows: the directory ``stream=<s>/bridge=<b>/camera=<c>/`` is fixed by the arguments, and the
``date=YYYY-MM-DD`` directories are pruned to the UTC days of the time range (listed, or enumerated when the
range is bounded); inside them pyarrow.dataset applies the target/time filter using the Parquet statistics
and page index written by :class:`~bridgecam.store.parquet_sink.ParquetSink`.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
from collections.abc import Iterator, Sequence

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.fs as pafs

from bridgecam.schemas.ids import ID_REGEX
from bridgecam.store.fs import filesystem_for, join
from bridgecam.store.parquet_sink import NS_PER_DAY, layout_for, parse_part_name

log = logging.getLogger(__name__)

MAX_ENUMERATED_DAYS = 400  # a bounded range longer than this lists the camera directory instead
_KEEP_META = (b"bridgecam.schema", b"bridgecam.version")
_PARTITIONING = ds.partitioning(pa.schema([("date", pa.date32())]), flavor="hive")


class StoreQueryError(ValueError):
    """A history query that cannot be answered as asked (bad id, unknown column, filter on a missing column)."""


def _day(t_ns: int) -> dt.date:
    return dt.date(1970, 1, 1) + dt.timedelta(days=t_ns // NS_PER_DAY)


def _date_dirs(fs: pafs.FileSystem, base: str, t_from_ns: int | None, t_to_ns: int | None) -> list[str]:
    """The ``date=`` directories under ``base`` that can hold rows with t_from_ns <= t < t_to_ns."""
    d0 = _day(t_from_ns) if t_from_ns is not None else None
    d1 = _day(t_to_ns - 1) if t_to_ns is not None else None
    if d0 is not None and d1 is not None:
        if d1 < d0:
            return []
        if (d1 - d0).days < MAX_ENUMERATED_DAYS:
            return [join(base, f"date={(d0 + dt.timedelta(days=k)).isoformat()}") for k in range((d1 - d0).days + 1)]
    out = []
    for info in fs.get_file_info(pafs.FileSelector(base, allow_not_found=True)):
        name = info.base_name
        if info.type != pafs.FileType.Directory or not name.startswith("date="):
            continue
        try:
            day = dt.date.fromisoformat(name[5:])
        except ValueError:
            continue
        if (d0 is None or day >= d0) and (d1 is None or day <= d1):
            out.append(info.path)
    return sorted(out)


def _part_files(fs: pafs.FileSystem, directories: Sequence[str]) -> list[str]:
    files: list[str] = []
    for d in directories:
        infos = fs.get_file_info(pafs.FileSelector(d, allow_not_found=True))
        files.extend(i.path for i in infos if i.type == pafs.FileType.File and parse_part_name(i.base_name))
    return sorted(files)


def query_history(
    root: str | os.PathLike[str],
    fs: pafs.FileSystem | None,
    stream: str,
    bridge: str,
    camera: str,
    target_id: str | None = None,
    t_from_ns: int | None = None,
    t_to_ns: int | None = None,
    columns: Sequence[str] | None = None,
    limit: int | None = None,
    *,
    newest_first: bool = False,
) -> pa.Table:
    """Rows of one stream of one camera, optionally one target and a time window, in time order.

    Parameters
    ----------
    root : str or PathLike
        Store root inside ``fs`` (as returned by :func:`~bridgecam.store.fs.filesystem_for`), or a
        path/URI when ``fs`` is None.
    fs : pyarrow.fs.FileSystem or None
        The store's filesystem; None derives it from ``root``.
    stream : str
        ``displacements``, ``corners``, ``motion``, ``events``, ``health`` (or any stored stream).
    bridge, camera : str
        Partition ids.
    target_id : str, optional
        Keep only rows of this target (the stream must have a ``target_id`` column).
    t_from_ns, t_to_ns : int, optional
        Half-open window ``t_from_ns <= t < t_to_ns`` on the stream's time column (``t_capture_ns`` or
        ``t_ns``), ns since the Unix epoch (UTC).
    columns : sequence of str, optional
        Columns to return (default: all stored columns; ``date``, the partition, only if asked for).
    limit : int, optional
        At most this many rows: the earliest ones, or the latest ones with ``newest_first``.
    newest_first : bool
        Return rows in descending time order.

    Returns
    -------
    pyarrow.Table
        Sorted by time (then ``seq`` if present). With no stored file, an empty table with the stream's
        schema from :data:`bridgecam.schemas.messages.SCHEMAS` if it has one, else with no columns.

    Raises
    ------
    StoreQueryError
        Invalid bridge/camera id, unknown column, or ``target_id`` on a stream without that column.
    """
    if fs is None:
        fs, root = filesystem_for(root)
    root = os.fspath(root)
    pat = pc.match_substring_regex(pa.array([bridge, camera]), ID_REGEX).to_pylist()
    if not all(pat):
        raise StoreQueryError(f"invalid bridge/camera id {bridge!r}/{camera!r}")
    if limit is not None and limit < 0:
        raise StoreQueryError(f"limit must be >= 0, got {limit}")
    base = join(root, f"stream={stream}", f"bridge={bridge}", f"camera={camera}")
    files = _part_files(fs, _date_dirs(fs, base, t_from_ns, t_to_ns))
    if not files:
        return _empty(stream, columns)
    factory = ds.FileSystemDatasetFactory(
        fs,
        files,
        ds.ParquetFileFormat(),
        ds.FileSystemFactoryOptions(partition_base_dir=base, partitioning=_PARTITIONING),
    )
    dataset = factory.finish(factory.inspect(promote_options="permissive"))
    schema = dataset.schema
    layout = layout_for(stream, schema)
    time_col = layout.time_column
    expr: ds.Expression | None = None

    def _and(e: ds.Expression) -> None:
        nonlocal expr
        expr = e if expr is None else expr & e

    if target_id is not None:
        if "target_id" not in schema.names:
            raise StoreQueryError(f"stream {stream!r} has no target_id column")
        _and(ds.field("target_id") == target_id)
    if t_from_ns is not None:
        _and(ds.field(time_col) >= pa.scalar(int(t_from_ns), schema.field(time_col).type))
    if t_to_ns is not None:
        _and(ds.field(time_col) < pa.scalar(int(t_to_ns), schema.field(time_col).type))
    wanted = list(columns) if columns is not None else [n for n in schema.names if n != "date"]
    unknown = [c for c in wanted if c not in schema.names]
    if unknown:
        raise StoreQueryError(f"stream {stream!r} has no column(s) {unknown}")
    sort_cols = [c for c in (time_col, "seq") if c in schema.names]
    read_cols = list(dict.fromkeys([*wanted, *sort_cols]))
    table = dataset.to_table(columns=read_cols, filter=expr)
    order = "descending" if newest_first else "ascending"
    table = table.sort_by([(c, order) for c in sort_cols])
    if limit is not None:
        table = table.slice(0, limit)
    table = table.select(wanted)
    meta = schema.metadata or {}
    # keep the message name and version; drop per-file provenance (which source wrote the first file)
    return table.replace_schema_metadata({k: v for k, v in meta.items() if k in _KEEP_META})


def iter_history(
    root: str | os.PathLike[str],
    fs: pafs.FileSystem | None,
    stream: str,
    bridge: str,
    camera: str,
    target_id: str | None = None,
    t_from_ns: int | None = None,
    t_to_ns: int | None = None,
    *,
    batch_rows: int = 50_000,
) -> Iterator[pa.RecordBatch]:
    """The rows of :func:`query_history` (no limit) streamed in bounded memory: one Parquet file at a time.

    Files are visited day by day and, within a day, in the order of their names (the first sequence number or
    time of their rows, zero-padded); each file's matching rows come sorted by time (then ``seq``), in batches
    of at most ``batch_rows`` rows. Memory is bounded by one file (a journal segment), not by the answer.
    Yields nothing when nothing is stored.

    Raises
    ------
    StoreQueryError
        As :func:`query_history`.
    """
    if fs is None:
        fs, root = filesystem_for(root)
    root = os.fspath(root)
    pat = pc.match_substring_regex(pa.array([bridge, camera]), ID_REGEX).to_pylist()
    if not all(pat):
        raise StoreQueryError(f"invalid bridge/camera id {bridge!r}/{camera!r}")
    base = join(root, f"stream={stream}", f"bridge={bridge}", f"camera={camera}")
    for directory in _date_dirs(fs, base, t_from_ns, t_to_ns):
        for path in _part_files(fs, [directory]):
            table = query_history_files(fs, base, [path], stream, target_id, t_from_ns, t_to_ns)
            if table.num_rows:
                yield from table.combine_chunks().to_batches(max_chunksize=batch_rows)


def query_history_files(
    fs: pafs.FileSystem,
    base: str,
    files: Sequence[str],
    stream: str,
    target_id: str | None,
    t_from_ns: int | None,
    t_to_ns: int | None,
) -> pa.Table:
    """Matching rows of the given part files (all stored columns), sorted by time then ``seq``."""
    factory = ds.FileSystemDatasetFactory(
        fs,
        list(files),
        ds.ParquetFileFormat(),
        ds.FileSystemFactoryOptions(partition_base_dir=base, partitioning=_PARTITIONING),
    )
    dataset = factory.finish(factory.inspect(promote_options="permissive"))
    schema = dataset.schema
    time_col = layout_for(stream, schema).time_column
    expr: ds.Expression | None = None
    if target_id is not None:
        if "target_id" not in schema.names:
            raise StoreQueryError(f"stream {stream!r} has no target_id column")
        expr = ds.field("target_id") == target_id
    for op, bound in ((">=", t_from_ns), ("<", t_to_ns)):
        if bound is None:
            continue
        scalar = pa.scalar(int(bound), schema.field(time_col).type)
        e = ds.field(time_col) >= scalar if op == ">=" else ds.field(time_col) < scalar
        expr = e if expr is None else expr & e
    wanted = [n for n in schema.names if n != "date"]
    table = dataset.to_table(columns=wanted, filter=expr)
    sort_cols = [c for c in (time_col, "seq") if c in schema.names]
    table = table.sort_by([(c, "ascending") for c in sort_cols])
    meta = schema.metadata or {}
    return table.replace_schema_metadata({k: v for k, v in meta.items() if k in _KEEP_META})


def _empty(stream: str, columns: Sequence[str] | None) -> pa.Table:
    try:
        from bridgecam.schemas.messages import SCHEMAS
    except ImportError:  # pragma: no cover - the schema module is part of the package
        SCHEMAS = {}
    schema = SCHEMAS.get(stream)
    if schema is None:
        return pa.table({})
    table = schema.empty_table()
    if columns is not None:
        unknown = [c for c in columns if c not in schema.names]
        if unknown:
            raise StoreQueryError(f"stream {stream!r} has no column(s) {unknown}")
        table = table.select(list(columns))
    return table
