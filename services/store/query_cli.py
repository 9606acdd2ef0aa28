"""``bridgecam query``: history from the store — over Zenoh from a running store, or straight from the files."""

from __future__ import annotations

import argparse
import sys

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import zenoh

from bridgecam.common.history_client import history_replies
from bridgecam.common.zconfig import add_zenoh_args, zenoh_config
from bridgecam.schemas.keys import Keys
from bridgecam.store.fs import filesystem_for
from bridgecam.store.history import query_history


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bridge", required=True)
    p.add_argument("--camera", default="cam0")
    p.add_argument(
        "--stream", default="displacements", choices=["displacements", "corners", "motion", "events", "health"]
    )
    p.add_argument("--target", default=None)
    p.add_argument("--from-ns", type=int, default=None, help="window start, capture time in ns (inclusive)")
    p.add_argument("--to-ns", type=int, default=None, help="window end (exclusive)")
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--root", default=None, help="read the files under this store root instead of asking over Zenoh")
    p.add_argument("--format", choices=["table", "csv", "parquet"], default="table")
    p.add_argument("--output", default=None, help="file for csv/parquet (default stdout for csv)")
    p.add_argument(
        "--timeout-s",
        type=float,
        default=120.0,
        help="give up when the whole answer has not arrived after this long (a hang guard, not a start-up wait)",
    )
    add_zenoh_args(p)


def fetch_over_zenoh(args: argparse.Namespace) -> pa.Table:
    keys = Keys(args.bridge, args.camera)
    params: dict[str, object] = {"stream": args.stream}
    for name, value in (("target", args.target), ("from", args.from_ns), ("to", args.to_ns), ("limit", args.limit)):
        if value is not None and value != "":
            params[name] = value
    with zenoh.open(zenoh_config(args)) as session:
        batches = list(history_replies(session, keys.query, params, args.stream, args.timeout_s))
    if not batches:
        raise RuntimeError(f"no store answered on {keys.query} within {args.timeout_s:g} s")
    return pa.Table.from_batches(batches)


def run(args: argparse.Namespace) -> int:
    try:
        if args.root:
            fs, root = filesystem_for(args.root)
            table = query_history(
                root, fs, args.stream, args.bridge, args.camera, args.target, args.from_ns, args.to_ns, limit=args.limit
            )
        else:
            table = fetch_over_zenoh(args)
    except Exception as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.format == "parquet":
        pq.write_table(table, args.output or "history.parquet")
    elif args.format == "csv":
        if args.output:
            pacsv.write_csv(table, args.output)
        else:
            pacsv.write_csv(table, sys.stdout.buffer)
    else:
        print(table.to_pandas().to_string() if _has_pandas() else table.to_string(preview_cols=12))
    print(f"{table.num_rows} rows", file=sys.stderr)
    return 0


def _has_pandas() -> bool:
    try:
        import pandas  # noqa: F401
    except ImportError:
        return False
    return True
