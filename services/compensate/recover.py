"""``bridgecam recover-datum``: rebuild compensate's state file from the datum events in the Parquet store.

    bridgecam recover-datum --root data/store --bridge b01 --camera cam0 --state-dir /var/lib/bridgecam/compensate

The datum of each unit is written to compensate's state file when it is set, and announced in an event that the
store keeps: ``datum_set`` (its message is the datum) and ``rebaseline`` (``{"old": …, "new": …}``). When the
state folder is lost (a new disk, a pod without a volume), this command takes each unit's latest such event from
the store and writes the state file from it, so the restarted compensate continues on the same zero instead of
taking a new one. It refuses to overwrite an existing state file unless ``--force``; ``--out FILE`` writes the
file elsewhere (for ``bridgecam process --datum FILE``). Exit status: 0 written, 1 no datum event found, 2 bad
arguments or an unreadable store.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Iterable
from pathlib import Path

from bridgecam.compensate.datum import Datum, DatumError, write_state
from bridgecam.compensate.datumstate import state_path

log = logging.getLogger("bridgecam.compensate.recover")

EXIT_NONE = 1
EXIT_USAGE = 2
DATUM_KINDS = ("datum_set", "rebaseline")


def latest_datums(events: Iterable[tuple[int, str, str]]) -> tuple[dict[str, Datum], list[str]]:
    """Each unit's datum from its latest ``datum_set`` or ``rebaseline`` event, given ``(t_ns, kind, message)``
    rows in any order; also the problems with rows that could not be read (skipped, not fatal: an older event
    may still give the unit's datum). Pure."""
    best: dict[str, tuple[int, Datum]] = {}
    problems: list[str] = []
    for t_ns, kind, message in events:
        if kind not in DATUM_KINDS:
            continue
        try:
            body = json.loads(message)
            datum = Datum.from_dict(body["new"] if kind == "rebaseline" else body)
        except (ValueError, KeyError, TypeError, DatumError) as exc:
            problems.append(f"{kind} event at t_ns {t_ns}: {exc}")
            continue
        if datum.unit_id not in best or t_ns >= best[datum.unit_id][0]:
            best[datum.unit_id] = (int(t_ns), datum)
    return {u: d for u, (_, d) in sorted(best.items())}, problems


def read_datum_events(root: str, bridge: str, camera: str) -> list[tuple[int, str, str]]:
    """``(t_ns, kind, message)`` of the datum events of one camera in the store at ``root`` (a path or a URI that
    pyarrow understands, e.g. ``s3://bucket/prefix``)."""
    import pyarrow.compute as pc
    import pyarrow.dataset as ds
    import pyarrow.fs as pafs

    fs, base = pafs.FileSystem.from_uri(root) if "://" in root else (pafs.LocalFileSystem(), str(Path(root).resolve()))
    where = f"{base.rstrip('/')}/stream=events/bridge={bridge}/camera={camera}"
    if fs.get_file_info(where).type == pafs.FileType.NotFound:
        return []
    dataset = ds.dataset(where, filesystem=fs, format="parquet", partitioning="hive")
    table = dataset.to_table(columns=["t_ns", "kind", "message"], filter=pc.field("kind").isin(list(DATUM_KINDS)))
    return list(zip(*(table.column(c).to_pylist() for c in ("t_ns", "kind", "message")), strict=True))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", required=True, help="the store's root: a directory or s3://bucket/prefix")
    p.add_argument("--bridge", required=True, help="bridge id (the site's `bridge`)")
    p.add_argument("--camera", required=True, help="camera id (the site's `camera.id`)")
    dest = p.add_mutually_exclusive_group(required=True)
    dest.add_argument("--state-dir", help="compensate's --state-dir: write its state file there")
    dest.add_argument("--out", help="write the datum file here instead (for `bridgecam process --datum`)")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")


def run(args: argparse.Namespace) -> int:
    target = Path(args.out) if args.out else state_path(args.state_dir, args.bridge, args.camera)
    if target.exists() and not args.force:
        print(f"recover-datum: {target} exists; give --force to overwrite it", file=sys.stderr)
        return EXIT_USAGE
    try:
        rows = read_datum_events(args.root, args.bridge, args.camera)
    except (OSError, ValueError) as exc:  # pyarrow raises these for missing or unreadable stores
        print(f"recover-datum: cannot read the events of {args.root}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    datums, problems = latest_datums(rows)
    for p in problems:
        log.warning("skipped %s", p)
    if not datums:
        print(f"recover-datum: no datum event of {args.bridge}/{args.camera} in {args.root}", file=sys.stderr)
        return EXIT_NONE
    target.parent.mkdir(parents=True, exist_ok=True)
    write_state(target, datums)
    for d in datums.values():
        print(
            f"unit {d.unit_id}: datum of frames {d.seqs[0]}..{d.seqs[-1]} (t_capture_ns {d.t_capture_ns}) -> {target}"
        )
    return 0
