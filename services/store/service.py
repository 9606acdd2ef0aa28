"""store service: journals every record stream it receives, commits Parquet files, answers history queries.

Journal first (an fsynced Arrow IPC segment per stream and source), then Parquet (``ParquetSink``: Hive
partitions, deterministic names, idempotent), on a local path or an S3-compatible bucket. A Zenoh queryable on
``bridgecam/<bridge>/<camera>/history`` answers ``?stream=displacements;target=T3;from=<ns>;to=<ns>;limit=N``
with Arrow IPC messages of the stream's schema.

One process stores one camera (one site file) or many (``bridgecam store a.toml b.toml ...`` or ``--sites DIR``):
one journal and one sink for all of them (the journal's and the lake's keys already carry bridge and camera), a
subscription per camera and stream (each camera's inbox served in turn by the one worker), a history queryable,
liveliness token and health record per camera, and one thread answering every camera's history queries.
"""

from __future__ import annotations

import argparse
import logging
import queue
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa

from bridgecam.common.identity import check_identity
from bridgecam.common.runtime import QOS, Message, Service, best_effort, zenoh_encoding
from bridgecam.common.svcargs import EXIT_CONFIG, add_service_arguments, load_sites_or_exit, make_service
from bridgecam.schemas import messages
from bridgecam.schemas.codec import encode
from bridgecam.schemas.errors import MessageError
from bridgecam.schemas.keys import Keys
from bridgecam.store.core import Store
from bridgecam.store.crops import CropKeeper
from bridgecam.store.fs import filesystem_for
from bridgecam.store.history import iter_history, query_history
from bridgecam.store.parquet_sink import ParquetSink

log = logging.getLogger("bridgecam.store")

STREAMS = ("corners", "displacements", "motion", "events", "health")
REPLY_ROWS = 50_000


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p, multi=True)
    p.add_argument("--root", default="data/store", help="store root: a local path or s3://bucket/prefix")
    p.add_argument(
        "--journal", default=None, help="local journal directory (default <root>/../journal or ./data/journal)"
    )
    p.add_argument("--commit-s", type=float, default=10.0, help="commit journal segments to Parquet this often")
    p.add_argument("--compact-s", type=float, default=600.0, help="compact the lake this often (and at shutdown)")
    p.add_argument("--fsync", choices=["always", "interval"], default="interval", help="journal fsync policy")
    p.add_argument(
        "--commit-retry-max-s",
        type=float,
        default=5.0,
        help="while commits fail (S3 down, disk full), retry after 1, 2, 4, ... s, at most this long",
    )
    p.add_argument(
        "--reserve-mib",
        type=float,
        default=256.0,
        help="free space the journal leaves on its disk for Parquet commits and compaction",
    )
    p.add_argument(
        "--backlog-max-mib",
        type=float,
        default=64.0,
        help="records the journal cannot write (disk full) wait in memory up to this size, then the store "
        "pushes back on its inbox",
    )
    p.add_argument("--s3-endpoint", default=None, help="S3-compatible endpoint, e.g. http://127.0.0.1:9000")
    p.add_argument("--s3-region", default=None)
    p.add_argument("--s3-access-key", default=None, help="(default: $AWS_ACCESS_KEY_ID)")
    p.add_argument("--s3-secret-key", default=None, help="(default: $AWS_SECRET_ACCESS_KEY)")
    p.add_argument("--streams", default=",".join(STREAMS), help="comma-separated record streams to store")
    p.add_argument(
        "--crop-rate-hz",
        type=float,
        default=2.0,
        help="keep per-target crops from capture's rois at this rate per target (stream crops, PNG) for "
        "`bridgecam view --from-store`; 0 keeps none",
    )
    p.add_argument("--crop-max-side-px", type=int, default=256, help="larger crops (search regions) are not kept")


def logical_source(bridge: str, camera: str, msg: Message) -> str:
    """The journal / Parquet source key of a message: ``<bridge>/<camera>/<service>`` — the producing
    *service*, never its instance (DESIGN.md rule 16).

    Record identity is logical: the sink deduplicates a row against the rows of the same source key on its
    stream key (e.g. seq, capture time, target, unit, method for displacements, see
    :data:`~bridgecam.store.parquet_sink.STREAM_LAYOUTS`). With the instance out of the key, the rows a
    restarted producer sends again (a compensate that recomputes what its predecessor already published, an
    advanced publisher's cache replayed to a restarted store) are dropped as duplicates, whoever sent them,
    and each record is stored exactly once. Health rows keep their instance in their own key columns.
    """
    service = msg.stamp.source.split("/", 1)[0] if msg.stamp is not None and msg.stamp.source else "unknown"
    return f"{bridge}/{camera}/{service}"


def parse_parameters(text: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for part in text.split(";") if text else []:
        if not part:
            continue
        k, _, v = part.partition("=")
        out[k.strip()] = v.strip()
    return out


def history_batches(root: str, fs: Any, bridge: str, camera: str, params: dict[str, str]) -> Iterator[pa.RecordBatch]:
    """Answer one history query with message batches of the stream's registered schema (at least one batch).

    Without ``limit`` the answer is streamed file by file (:func:`~bridgecam.store.history.iter_history`),
    so its size is not bounded by memory; with ``limit`` the earliest ``limit`` rows are read at once.
    """
    stream = params.get("stream", "displacements")
    if stream not in STREAMS:
        raise ValueError(f"unknown stream {stream!r}; one of {', '.join(STREAMS)}")
    target = params.get("target") or None
    t_from = int(params["from"]) if params.get("from") else None
    t_to = int(params["to"]) if params.get("to") else None
    schema = messages.SCHEMAS[stream]
    if params.get("limit"):
        table = query_history(root, fs, stream, bridge, camera, target, t_from, t_to, limit=int(params["limit"]))
        source: Iterator[pa.RecordBatch] = iter(table.combine_chunks().to_batches(max_chunksize=REPLY_ROWS))
    else:
        source = iter_history(root, fs, stream, bridge, camera, target, t_from, t_to, batch_rows=REPLY_ROWS)
    sent = False
    for batch in source:
        if batch.num_rows == 0:
            continue
        # files written before a schema's newer version lack its new fields: upgraded to the current schema
        batch = messages.upgrade(batch.combine_chunks() if isinstance(batch, pa.Table) else batch, stream)
        table = pa.Table.from_batches([batch]).select([f.name for f in schema]).cast(schema)
        yield from table.combine_chunks().to_batches(max_chunksize=REPLY_ROWS)
        sent = True
    if not sent:
        yield pa.RecordBatch.from_pylist([], schema=schema)


def run(args: argparse.Namespace) -> int:
    sites = load_sites_or_exit(args)
    if sites is None:
        return EXIT_CONFIG
    try:
        fs, root = filesystem_for(
            args.root,
            s3_endpoint=args.s3_endpoint,
            access_key=args.s3_access_key,
            secret_key=args.s3_secret_key,
            region=args.s3_region,
        )
    except Exception as exc:  # StoreLocationError
        print(f"error: store root {args.root}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    journal_dir = (
        Path(args.journal)
        if args.journal
        else (Path(args.root).parent / "journal" if not args.root.startswith("s3://") else Path("data/journal"))
    )
    store = Store(
        ParquetSink(root, fs),
        journal_dir,
        args.fsync,
        retry_max_s=args.commit_retry_max_s,
        backlog_max_bytes=int(args.backlog_max_mib * 1024 * 1024),
        reserve_bytes=int(args.reserve_mib * 1024 * 1024),
    )
    store.recover()
    streams = [s for s in args.streams.split(",") if s]

    with make_service("store", sites, args) as svc:
        _report_storage(svc, store)
        for keys in svc.cameras:
            keeper = CropKeeper(args.crop_rate_hz, args.crop_max_side_px) if args.crop_rate_hz > 0 else None
            _subscribe_camera(svc, store, keys, streams, keeper)
        store.start_committing(args.commit_s, args.compact_s)
        svc.on_stop(store.close)
        _serve_history(svc, root, fs, store=store)
        if len(svc.cameras) > 1:
            log.info("store: serving %d cameras", len(svc.cameras))
        code = svc.run()
    log.info("store: %d rows journaled; sink %s", store.rows, store.sink.stats)
    return code


def _subscribe_camera(svc: Service, store: Store, keys: Keys, streams: list[str], keeper: CropKeeper | None) -> None:
    """One camera's record streams into the store (and its crops, with a keeper)."""
    for stream in streams:
        key = keys.health() if stream == "health" else None

        def on_msg(msg: Message, stream: str = stream) -> None:
            # bridge and camera from the key the ACL bound to the sender's certificate, never from the payload
            ident = check_identity(msg.key, msg.batch, msg.stamp.source if msg.stamp else None)
            store.append(stream, logical_source(ident.bridge, ident.camera, msg), msg.batch)
            if keeper is not None and stream == "corners":
                keeper.on_corners(msg.batch)  # where each target is, for the crops

        svc.subscribe(stream, on_msg, key=key, keys=keys)
    if keeper is not None and "corners" in streams:
        _keep_crops(svc, store, keys, keeper)


def _report_storage(svc: Service, store: Store) -> None:
    """Storage outages become events (queued from the commit thread, published by the worker) and the
    store's counters go into its health record under ``extra.store``."""

    def on_event(kind: str, subject: str, message: str, severity: str) -> None:
        for keys in svc.cameras:  # an outage of the storage is every served camera's
            svc.event(kind, subject, message, severity, keys=keys)

    store.on_event = on_event
    store.is_stopping = lambda: svc.stopping
    svc.add_health(lambda: {"store": store.health()})


def _keep_crops(svc: Service, store: Store, keys: Keys, keeper: CropKeeper) -> None:
    """Journal decimated per-target crops of capture's ``rois`` as the ``crops`` stream (bridgecam.store.crops);
    the keeper learns where the targets are from the ``corners`` this store journals.

    Best effort, like the view: a ring inbox that drops its oldest message rather than pushing back on the
    frames; a crop batch whose pixels do not match its header is counted and logged, never stored."""

    def on_rois(msg: Message) -> None:
        ident = check_identity(msg.key, msg.batch, msg.stamp.source if msg.stamp else None)
        try:
            batch = keeper.take(msg.batch, ident.bridge, ident.camera)
        except MessageError as exc:
            log.warning("rois seq %s: crops not kept: %s", msg.stamp.seq if msg.stamp else "?", exc)
            return
        if batch is not None:
            store.append("crops", logical_source(ident.bridge, ident.camera, msg), batch)

    svc.subscribe("rois", on_rois, qos=best_effort("rois"), history=False, keys=keys)


def _serve_history(svc: Service, root: str, fs: Any, store: Store | None = None) -> None:
    """History queryables of every camera served, answered on one thread of their own (never on a Zenoh thread:
    Zenoh's callback only queues the query).

    Every reply goes on the same key, so a getter must ask for ``ConsolidationMode.NONE`` (DESIGN.md rule 13;
    ``bridgecam query`` does). Before answering, the journal's tail is committed, so the answer includes every
    row received so far; while commits fail (S3 down, disk full) it holds what is committed, and the failed
    commit is counted like any other (:mod:`bridgecam.store.core`).
    """
    queries: queue.Queue[tuple[Keys, Any] | None] = queue.Queue(maxsize=16 * len(svc.cameras))

    def on_query(keys: Keys, query: Any) -> None:
        try:
            queries.put_nowait((keys, query))
        except queue.Full:
            query.reply_err("the store's history queue is full: ask again")
            query.drop()

    qs = [svc.session.declare_queryable(keys.query, lambda q, k=keys: on_query(k, q)) for keys in svc.cameras]
    qos = QOS["history"]

    def serve() -> None:
        held = qs  # the queryables live as long as this thread
        while held and not svc._closed:
            try:
                got = queries.get(timeout=0.2)
            except queue.Empty:
                continue
            if got is None:
                return
            keys, query = got
            t0 = time.monotonic()
            try:
                params = parse_parameters(str(query.parameters))
                if store is not None:
                    store.commit()  # the uncommitted tail becomes Parquet (idempotent), then it is answered too
                rows = 0
                for b in history_batches(root, fs, keys.bridge, keys.camera, params):
                    rows += b.num_rows
                    query.reply(
                        keys.query,
                        encode(b),
                        encoding=zenoh_encoding(messages.schema_name(b.schema) or ""),
                        congestion_control=qos.congestion_control,
                        priority=qos.priority,
                        express=qos.express,
                    )
                log.info(
                    "history %s %s: %d rows in %.0f ms",
                    keys.base,
                    params,
                    rows,
                    (time.monotonic() - t0) * 1e3,
                )
            except Exception as exc:
                log.warning("history query %s failed: %s", query.selector, exc)
                try:
                    query.reply_err(f"{type(exc).__name__}: {exc}")
                except Exception:
                    pass
            finally:
                query.drop()

    threading.Thread(target=serve, name="history", daemon=True).start()
