"""Scale of the lake: a generated store of >= 50 million displacement rows, queried "one target, one day".

The lake is written by the store's own writer (``ParquetSink._write_file`` with the sink's Parquet options:
zstd, statistics, page index, row groups sized in bytes, clustered by target) in the shape compaction leaves: one file
``part-displacements-<first>-<last>-<src>-c<HH>.parquet`` per camera and UTC hour. The deduplicating commit
path is skipped (generated rows have no duplicates; it would triple the build time). Then
:func:`~bridgecam.store.compaction.compact` runs over it (a no-op when every hour already has one file: it
must rewrite nothing). Values are smooth series plus noise rounded to 1 um, as a real record is. DuckDB then
answers, cold and warm:

- one target, one day (``bridge``/``camera``/``date`` prune partitions, ``target_id`` row-group statistics),
- one target, one hour (``t_capture_ns`` row-group statistics within the day's files),
- a whole day's mean per target (the full-scan figure for comparison).

Results are fetched as Arrow (``to_arrow_table()``), as an analyst pulls rows into pandas or Polars; ``fetchall()``
(250,000 Python tuples) adds about 1.5 s of Python object creation to the first query on this machine.

Prints a table and writes ``bench/results/scale_lake.json``.

    .venv/bin/python bench/scale.py lake [--rows 50_000_000] [--root data/bench/lake]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from bridgecam.schemas.messages import SCHEMAS
from bridgecam.store.compaction import compact
from bridgecam.store.fs import join
from bridgecam.store.parquet_sink import (
    META_SOURCE,
    META_SOURCES,
    ParquetSink,
    part_file_name,
    partition_dir,
    source_hash,
)

RESULTS = Path(__file__).parent / "results"
NS_PER_S = 1_000_000_000
DAY0 = dt.datetime(2026, 12, 1, tzinfo=dt.UTC)
TARGETS = tuple(f"T{k}" for k in range(1, 11))
METHODS = ("paper", "fullpose")
ROLES = ("reference",) + ("measuring",) * 8 + ("reference",)


def hour_table(bridge: str, camera: str, day: int, hour: int, frames: int, seq0: int) -> pa.Table:
    """``frames`` frames of displacements (10 targets x 2 methods), evenly spread over one UTC hour."""
    schema = SCHEMAS["displacements"]
    t0 = int((DAY0 + dt.timedelta(days=day, hours=hour)).timestamp()) * NS_PER_S
    nt, nm = len(TARGETS), len(METHODS)
    n = frames * nt * nm
    frame = np.repeat(np.arange(frames, dtype=np.int64), nt * nm)
    t = t0 + frame * (3600 * NS_PER_S // frames)
    target = np.tile(np.repeat(np.arange(nt), nm), frames)
    rng = np.random.default_rng(seq0)
    cols: dict[str, pa.Array] = {
        "bridge": pa.array(np.full(n, bridge), pa.string()),
        "camera": pa.array(np.full(n, camera), pa.string()),
        "seq": pa.array(seq0 + frame),
        "t_capture_ns": pa.array(t),
        "target_id": pa.DictionaryArray.from_arrays(pa.array(target.astype(np.int32)), pa.array(TARGETS)).cast(
            pa.string()
        ),
        "unit_id": pa.array(np.full(n, "U1"), pa.string()),
        "role": pa.DictionaryArray.from_arrays(pa.array(target.astype(np.int32)), pa.array(ROLES)).cast(pa.string()),
        "method": pa.array(np.tile(np.array(METHODS), frames * nt), pa.string()),
        "flags": pa.array(np.zeros(n, np.int32)),
        "t_compute_ns": pa.array(t + 5_000_000),
    }
    phase = 2 * np.pi * (t - t0) / (3600 * NS_PER_S)
    for k, f in enumerate(schema):
        if f.name not in cols:
            smooth = (1 + k) * 0.1 * np.sin(phase * (1 + target) + k)
            cols[f.name] = pa.array((smooth + rng.normal(0.0, 0.01, n)).round(3), f.type)
    return pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)


def shifted(template: pa.Table, day: int, hour: int, seq0: int) -> pa.Table:
    """The template hour moved to another day, hour and first sequence number (values repeat hourly)."""
    dt_ns = int(dt.timedelta(days=day, hours=hour).total_seconds()) * NS_PER_S
    out = template
    for name, add in (("seq", seq0), ("t_capture_ns", dt_ns), ("t_compute_ns", dt_ns)):
        i = out.schema.get_field_index(name)
        out = out.set_column(i, out.schema.field(i), pc.add(out[name], add))
    return out


def write_hour(sink: ParquetSink, table: pa.Table, source: str, first: int, last: int, hour: int) -> int:
    """One compacted-shape file of an hour's rows; returns the rows written."""
    meta = dict(table.schema.metadata or {})
    meta[META_SOURCE] = source.encode()
    meta[META_SOURCES] = json.dumps({source: [first, last]}).encode()
    table = table.replace_schema_metadata(meta)
    day = dt.datetime.fromtimestamp(int(table["t_capture_ns"][0].as_py()) // NS_PER_S, dt.UTC).date()
    directory = partition_dir(sink.root, "displacements", table["bridge"][0].as_py(), table["camera"][0].as_py(), day)
    name = part_file_name("displacements", first, last, source_hash(source), hour=hour)
    per_group = int(max(1, sink.row_group_bytes // (table.nbytes / table.num_rows)))
    table = table.sort_by([("target_id", "ascending"), ("seq", "ascending")])
    sink._write_file(table, join(directory, name), per_group, "seq", cluster="target_id")
    return table.num_rows


def build(root: Path, rows: int, cameras: int, days: int) -> dict[str, float]:
    """Write the lake; returns rows, files, bytes and seconds."""
    if root.exists():
        shutil.rmtree(root)
    sink = ParquetSink(root)
    hours = cameras * days * 24
    frames = -(-rows // (hours * len(TARGETS) * len(METHODS)))
    t0 = time.perf_counter()
    total = 0
    for c in range(cameras):
        template = hour_table("b01", f"cam{c}", 0, 0, frames, 0)
        seq = 0
        for d in range(days):
            for h in range(24):
                table = shifted(template, d, h, seq)
                total += write_hour(sink, table, f"b01/cam{c}/compensate-0", seq, seq + frames - 1, h)
                seq += frames
    build_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    rep = compact(sink)
    files = list(root.rglob("*.parquet"))
    return {
        "rows": total,
        "files": len(files),
        "bytes": sum(p.stat().st_size for p in files),
        "build_s": build_s,
        "compact_noop_s": time.perf_counter() - t1,
        "compact_files_in": rep.files_in,
    }


def timed(con: object, sql: str, repeats: int) -> tuple[list[float], list[float], object]:
    """Wall seconds and CPU seconds (this process, all threads) of each of ``repeats`` runs, and the result."""
    wall, cpu = [], []
    result = None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        result = con.sql(sql).to_arrow_table()  # type: ignore[attr-defined]  # columnar, as Polars users fetch
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return wall, cpu, result


def queries(root: Path, repeats: int) -> list[dict[str, object]]:
    import duckdb

    glob = f"{root}/stream=displacements/**/*.parquet"
    day = (DAY0 + dt.timedelta(days=1)).date().isoformat()
    hour_lo = int((DAY0 + dt.timedelta(days=1, hours=12)).timestamp()) * NS_PER_S
    src = f"read_parquet('{glob}', hive_partitioning = true)"
    cases = {
        "one target, one day": f"""SELECT t_capture_ns, dx_mm, dy_mm FROM {src}
            WHERE bridge = 'b01' AND camera = 'cam0' AND date = DATE '{day}' AND target_id = 'T5'
              AND method = 'fullpose'""",
        "one target, one hour": f"""SELECT t_capture_ns, dx_mm, dy_mm FROM {src}
            WHERE bridge = 'b01' AND camera = 'cam0' AND date = DATE '{day}' AND target_id = 'T5'
              AND t_capture_ns >= {hour_lo} AND t_capture_ns < {hour_lo + 3600 * NS_PER_S}""",
        "one day, mean per target (scan)": f"""SELECT target_id, count(*), avg(dy_mm) FROM {src}
            WHERE bridge = 'b01' AND camera = 'cam0' AND date = DATE '{day}' GROUP BY target_id""",
        "whole lake count(*)": f"SELECT count(*) FROM {src}",
    }
    out = []
    for name, sql in cases.items():
        con = duckdb.connect()  # cold: a new connection (no cached metadata); OS page cache stays warm
        cold, _, result = timed(con, sql, 1)
        warm, warm_cpu, _ = timed(con, sql, repeats)
        out.append(
            {
                "query": name,
                "rows_returned": result.num_rows if name != "whole lake count(*)" else result.column(0)[0].as_py(),  # type: ignore[attr-defined]
                "cold_s": cold[0],
                "warm_median_s": float(np.median(warm)),
                "warm_max_s": float(np.max(warm)),
                "warm_cpu_median_s": float(np.median(warm_cpu)),
            }
        )
    return out


def lake(args: argparse.Namespace) -> int:
    root = Path(args.root)
    if args.reuse and root.exists():
        files = list(root.rglob("*.parquet"))
        built: dict[str, float] = {"files": len(files), "bytes": sum(p.stat().st_size for p in files)}
    else:
        built = build(root, args.rows, args.cameras, args.days)
    results = queries(root, args.repeats)
    load = os.getloadavg()
    print(f"lake: {built}; load average during the queries {load[0]:.1f} on {os.cpu_count()} cores (shared)")
    print(
        f"{'query':36s} {'rows':>10s} {'cold s':>8s} {'warm med s':>10s} {'warm max s':>10s} {'CPU med s':>9s}"
        f" {'<= 1 s':>6s}"
    )
    for r in results:
        ok = "PASS" if r["cold_s"] <= 1.0 and r["warm_max_s"] <= 1.0 else "FAIL"  # type: ignore[operator]
        if not str(r["query"]).startswith("one target"):
            ok = "-"
        print(
            f"{r['query']:36s} {r['rows_returned']:>10d} {r['cold_s']:8.3f} {r['warm_median_s']:10.3f}"
            f" {r['warm_max_s']:10.3f} {r['warm_cpu_median_s']:9.3f} {ok:>6s}"
        )
    RESULTS.mkdir(exist_ok=True)
    out = {
        "lake": built,
        "queries": results,
        "cpus": os.cpu_count(),
        "loadavg": load,
        "note": "machine shared with other sessions",
    }
    (RESULTS / "scale_lake.json").write_text(json.dumps(out, indent=2))
    return 0


# uplink figures for comparison, as commonly quoted (not measured here): sustained LTE uplink per device in the
# field, the Cat 4 peak, and a 5 GHz point-to-point radio link
UPLINKS_MBIT_S = {"LTE uplink, typical field": 5.0, "LTE Cat 4 uplink, peak": 50.0, "5 GHz PtP radio": 100.0}


def _ipc_stream(batch: pa.RecordBatch) -> bytes:
    """``batch`` as one Arrow IPC stream in its own layout (what the codec sends for a message without a packed one)."""
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, batch.schema) as writer:
        writer.write_batch(batch)
    return sink.getvalue().to_pybytes()


def wire(args: argparse.Namespace) -> int:
    """Bytes on the wire per target per frame: ROI messages at several margins, and corner observations."""
    from bridgecam.capture.producer import Producer
    from bridgecam.common.stamps import Stamp
    from bridgecam.detect.frameview import RoiFrame
    from bridgecam.detect.tracker import ROI_SETTLE_FRAMES, Tracker
    from bridgecam.schemas import messages
    from bridgecam.schemas.codec import encode
    from bridgecam.schemas.site import parse_site
    from bridgecam.sim.scenarios import get_scenario, scene_site_config

    # every message also carries its stamp as the Zenoh attachment (source "detect/<instance>", seq, times)
    stamp_b = len(Stamp("detect/" + "0" * 12, 1, 1, 1).to_bytes())
    scene = get_scenario(args.scenario, n_frames=args.frames)
    base = scene_site_config(scene, bridge="bench").model_dump(mode="json", exclude_none=True)
    rows = []
    for margin in args.margins:
        data = {**base, "detect": {**base.get("detect", {}), "roi_margin_px": margin}}
        site = parse_site(data)
        prod, tracker = Producer(site, n_frames=args.frames, roi=True), Tracker(site)
        n_t = len(site.targets)
        roi_b, roi_zstd, corner_b, corner_logical, corner_ok, lost, margins = [], [], [], [], [], 0, []
        regions = None
        shape_hw = (site.camera.height_px, site.camera.width_px)
        while (cap := prod.next(regions)) is not None:
            crops = cap.crops or []
            msg = encode(messages.roi_batch(crops, cap.seq, cap.t_capture_ns, "cam0", shape_hw[1], shape_hw[0]))
            obs = tracker.process(
                RoiFrame([(c.x0, c.y0, c.pixels) for c in crops], shape_hw), cap.seq, cap.t_capture_ns
            )
            # steady: after acquisition and the settling frames that keep the widest margin (ROI_SETTLE_FRAMES)
            steady = regions is not None and cap.seq >= 3 + ROI_SETTLE_FRAMES
            found = sum(1 for o in obs.targets.values() if np.isfinite(o.corners_xy_px).all())
            if steady:
                margins.extend(tracker.roi_margin_px(t.id) for t in site.targets)
                roi_b.append(len(msg))
                roi_zstd.append(len(pa.Codec("zstd", 1).compress(msg)))
                lost += n_t - found
            corners = messages.corners_table(obs, "bench", "cam0")
            corner_b.append(len(encode(corners)) + stamp_b)
            corner_logical.append(len(_ipc_stream(corners)) + stamp_b)
            corner_ok.append(found)
            regions = [r[1:] for r in tracker.rois()]
        per_t = float(np.mean(roi_b)) / n_t
        rows.append(
            {
                "margin_px": margin,
                "steady_margin_px_mean": float(np.mean(margins)),
                "targets": n_t,
                "frames_steady": len(roi_b),
                "roi_bytes_per_target_frame": per_t,
                "roi_zstd1_bytes_per_target_frame": float(np.mean(roi_zstd)) / n_t,
                "corner_bytes_per_target_frame": float(np.mean(corner_b)) / n_t,
                "corner_logical_layout_bytes_per_target_frame": float(np.mean(corner_logical)) / n_t,
                "target_frames_lost_steady": lost,
                "roi_MB_s_at_90fps": per_t * n_t * 90 / 1e6,
            }
        )
    print(f"scenario {args.scenario}: {rows[0]['targets']} targets, {args.frames} frames, steady tracking")
    print(
        f"{'margin px':>9s} {'steady':>6s} {'ROI B/target':>12s} {'zstd-1 B/t':>10s} {'corners B/t':>11s} {'lost':>5s}"
        f" {'ROI Mbit/s @90fps':>18s} {'zstd Mbit/s':>11s} {'corners Mbit/s':>14s}"
    )
    for r in rows:
        k = r["targets"] * 90 * 8 / 1e6
        print(
            f"{r['margin_px']:9d} {r['steady_margin_px_mean']:6.1f} {r['roi_bytes_per_target_frame']:12.0f} {r['roi_zstd1_bytes_per_target_frame']:10.0f}"
            f" {r['corner_bytes_per_target_frame']:11.0f} {r['target_frames_lost_steady']:5d}"
            f" {r['roi_bytes_per_target_frame'] * k:18.1f} {r['roi_zstd1_bytes_per_target_frame'] * k:11.1f}"
            f" {r['corner_bytes_per_target_frame'] * k:14.2f}"
        )
    print(
        f"corners in the logical 26-field layout (not packed, schemas/wire.py): "
        f"{rows[0]['corner_logical_layout_bytes_per_target_frame']:.0f} B/target"
    )
    print("uplinks (quoted, not measured): " + ", ".join(f"{k} {v:.0f} Mbit/s" for k, v in UPLINKS_MBIT_S.items()))
    RESULTS.mkdir(exist_ok=True)
    out = {"scenario": args.scenario, "frames": args.frames, "rows": rows, "uplinks_mbit_s": UPLINKS_MBIT_S}
    (RESULTS / "scale_wire.json").write_text(json.dumps(out, indent=2))
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    pl = sub.add_parser("lake", help="generated >= 50 M-row lake, DuckDB 'one target, one day'")
    pl.add_argument("--rows", type=int, default=50_000_000)
    pl.add_argument("--cameras", type=int, default=2)
    pl.add_argument("--days", type=int, default=5)
    pl.add_argument("--root", default="data/bench/lake")
    pl.add_argument("--repeats", type=int, default=5)
    pl.add_argument("--reuse", action="store_true", help="query an existing lake instead of building it")
    pl.set_defaults(fn=lake)
    pw = sub.add_parser("wire", help="bytes per target per frame on the wire: ROI at several margins, corners")
    pw.add_argument("--scenario", default="three-span", help="three-span: 10 targets")
    pw.add_argument("--frames", type=int, default=60)
    pw.add_argument(
        "--margins", type=int, nargs="+", default=[64, 24], help="widest ROI margins (roi_margin_px) to compare"
    )
    pw.set_defaults(fn=wire)
    args = p.parse_args()
    return int(args.fn(args))


if __name__ == "__main__":
    raise SystemExit(main())
