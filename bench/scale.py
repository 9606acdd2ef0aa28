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

``cameras``: many cameras through one central compensate and one store (issue 9 item 3, detection at the piers:
corners in). One router, one ``bridgecam compensate --sites DIR`` and one ``bridgecam store --sites DIR`` as real
processes on TCP loopback; N generated sites (bridges ``b000``... with camera ``cam0``, the ``three-span`` scene:
10 targets); this script plays every camera's detect (one session, one corners publisher per camera) with the
scene's exact corners, each camera at the given rate, the cameras spread evenly over each frame period, a
frame's capture time taken when it is sent. It reports per N: corner frames sent, displacement records expected
(the Compensator run offline over the same frames: one code path) and committed, lost and duplicated (the Parquet
read back with DuckDB after a clean stop of the store), the rate really sent, latency from capture time to the
displacement received by a subscriber of this script (p50 / p99 / max, and the worst camera's p99), CPU seconds
per second (from the first frame sent to the last displacement received: the run waits until every frame's
displacements arrived, or nothing new came for 60 s) and RSS (peak ``VmHWM``) of compensate, store and the
router, their threads, and each service's start-up (spawn to every camera's token). The store runs with its
default commit interval (10 s) and ``--crop-rate-hz 0`` (no regions reach it).
Prints a table and writes ``bench/results/scale_cameras.json``.

    .venv/bin/python bench/scale.py cameras [--cameras 1 10 25 50] [--fps 2] [--seconds 30]
    .venv/bin/python bench/scale.py cameras --cameras 200 --fps 10 --seconds 20 --out scale_cameras_200.json
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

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


def _proc_status(pid: int, field: str) -> float:
    """A /proc/<pid>/status field in MiB (``VmRSS``, ``VmHWM``), NaN when the process is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _threads(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("Threads:"):
                return int(line.split()[1])
    except OSError:
        pass
    return -1


def _expected_rows(site: object, corners: dict[str, np.ndarray], n: int) -> set[tuple[int, str, str, str]]:
    """(seq, target, unit, method) of every displacement record the central compensate must commit for one camera:
    the same Compensator over the same frames, offline."""
    from bridgecam.compensate.compensator import Compensator, CompensatorSettings
    from bridgecam.schemas import messages

    comp = Compensator(CompensatorSettings.from_site(site))  # type: ignore[arg-type]
    out: set[tuple[int, str, str, str]] = set()
    for seq in range(n):
        res = comp.process(messages.observations_from_table(_corners_batch(corners, seq, 0, "x", "cam0")))
        out |= {(d.seq, d.target_id, d.unit_id, d.method) for d in res.displacements}
    return out


def _corners_batch(corners: dict[str, np.ndarray], seq: int, t_ns: int, bridge: str, camera: str) -> pa.RecordBatch:
    from bridgecam.schemas import messages
    from bridgecam.schemas.types import FrameObservations, TargetObservation, TargetStatus

    sigma = np.full((2, 2), 0.02)
    targets = {
        tid: TargetObservation(
            tid, TargetStatus.OK, px[seq], sigma, np.full(2, 120.0), np.full(2, 1.2), np.full(2, 1.0)
        )
        for tid, px in corners.items()
    }
    return messages.corners_table(FrameObservations(seq, t_ns, targets), bridge, camera)


def cameras_run(n_cams: int, fps: float, seconds: float, method: str, work: Path) -> dict[str, Any]:
    """One run: N cameras at ``fps`` for ``seconds`` through one compensate and one store (module docstring)."""
    import duckdb
    from throughput import _cpu_s  # the streaming bench's CPU reader (/proc)

    from bridgecam.app.supervisor import spawn, terminate, wait_listening
    from bridgecam.common.net import free_port
    from bridgecam.common.runtime import Message, Service
    from bridgecam.common.zconfig import zenoh_config
    from bridgecam.schemas.keys import Keys
    from bridgecam.sim.scenarios import get_scenario, scene_site_config

    n_frames = max(1, int(round(fps * seconds)))
    scene = get_scenario("three-span", n_frames=n_frames)
    corners = scene.corners_series_px(range(n_frames))
    sites_dir = work / "sites"
    sites_dir.mkdir(parents=True)
    bridges = [f"b{i:03d}" for i in range(n_cams)]
    site0 = None
    for b in bridges:
        site = scene_site_config(scene, bridge=b, method=method)
        site0 = site0 or site
        (sites_dir / f"{b}.toml").write_text(site.to_toml())
    expected = _expected_rows(site0, corners, n_frames)
    rows_per_camera = len(expected)

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "BRIDGECAM_LOG": "WARNING"}
    cli = [sys.executable, "-m", "bridgecam.common.cli"]
    logs = work / "logs"
    logs.mkdir()
    procs: dict[str, Any] = {}
    files = []

    def start(name: str, *args: str) -> None:
        f = open(logs / f"{name}.log", "ab")  # closed after the run
        files.append(f)
        procs[name] = spawn([*cli, name, *args], env=env, stdout=f, stderr=subprocess.STDOUT)

    root = work / "store"
    t_spawn = time.monotonic()
    start("router", "--listen", ep)
    wait_listening(ep, procs["router"])
    conn = ["--sites", str(sites_dir), "--connect", ep]
    start(
        "store", *conn, "--root", str(root), "--journal", str(work / "journal"),
        "--crop-rate-hz", "0",
    )  # fmt: skip
    start("compensate", *conn, "--state-dir", str(work / "compensate"))
    pids = {k: p.pid for k, p in procs.items()}
    keys = [Keys(b, "cam0") for b in bridges]
    got: dict[tuple[str, int], float] = {}  # (bridge, seq) -> latency ms (first arrival)
    lock = threading.Lock()
    rss: dict[str, list[float]] = {k: [] for k in pids}
    stop_poll = threading.Event()
    startup_s: dict[str, float] = {}
    try:
        with Service(
            "detect", keys, zenoh_config({"connect": [ep]}, env={}), instance="bench", health_period_s=30.0
        ) as det:
            with Service("watch", keys[0], zenoh_config({"connect": [ep]}, env={}), health_period_s=30.0) as watch:

                def on_disp(msg: Message) -> None:
                    now = time.time_ns()
                    b = msg.batch
                    bridge = str(b.column("bridge")[0].as_py())
                    seq = int(b.column("seq")[0].as_py())
                    t_cap = int(b.column("t_capture_ns")[0].as_py())
                    with lock:
                        got.setdefault((bridge, seq), (now - t_cap) / 1e6)

                store_handled: dict[str, int] = {}  # bridge -> min(corners, displacements) messages the store handled

                def on_store_health(msg: Message) -> None:
                    from bridgecam.schemas.messages import health_from_batch

                    row = health_from_batch(msg.batch)
                    streams = row["extra"].get("streams", {})
                    done = min(int(streams.get(k, {}).get("handled", 0)) for k in ("corners", "displacements"))
                    with lock:
                        store_handled[str(row["bridge"])] = done

                watch.subscribe("displacements", on_disp, key="bridgecam/*/*/displacements")
                watch.subscribe("health", on_store_health, key="bridgecam/*/*/health/store")
                watcher = threading.Thread(target=watch.run, daemon=True)
                watcher.start()
                pubs = [det.publisher("corners", keys=k) for k in keys]
                for name in ("store", "compensate"):
                    for k in keys:
                        if not det.wait_for_service(name, 900.0, keys=k):
                            raise RuntimeError(f"{name} of {k.base} did not come up: see {logs}")
                    startup_s[name] = time.monotonic() - t_spawn

                def poll() -> None:
                    while not stop_poll.wait(0.5):
                        for k, pid in pids.items():
                            rss[k].append(_proc_status(pid, "VmRSS"))

                threading.Thread(target=poll, daemon=True).start()
                cpu0 = {k: _cpu_s(pid) for k, pid in pids.items()}
                cpu0["bench"] = time.process_time()
                t0 = time.monotonic()
                period = 1.0 / fps
                late_max = 0.0
                for seq in range(n_frames):
                    for i, (b, pub) in enumerate(zip(bridges, pubs, strict=True)):
                        due = t0 + seq * period + i * period / n_cams
                        d = due - time.monotonic()
                        if d > 0:
                            time.sleep(d)
                        else:
                            late_max = max(late_max, -d)
                        pub.put(_corners_batch(corners, seq, time.time_ns(), b, "cam0"))
                t_sent = time.monotonic()
                # until every frame's displacements arrived (compensate catches up with its queue), or nothing new
                # came for 60 s (a stall, reported as frames missing), with a hang guard of 1,800 s
                want = n_cams * n_frames
                last_n, last_t = -1, time.monotonic()
                while time.monotonic() - t_sent < 1800.0:
                    with lock:
                        n_got = len(got)
                    if n_got >= want:
                        break
                    if n_got != last_n:
                        last_n, last_t = n_got, time.monotonic()
                    elif time.monotonic() - last_t > 60.0:
                        break
                    time.sleep(0.1)
                t_end = time.monotonic()
                cpu1 = {k: _cpu_s(pid) for k, pid in pids.items()}
                # the store stopped before it handled everything would leave the rest to its restart (its journal
                # and the publishers' caches): wait until its health says every camera's corners and displacements
                # messages were handled, or nothing new came for 60 s
                last_n, last_t = -1, time.monotonic()
                while True:
                    with lock:
                        n_done = sum(min(store_handled.get(b, 0), n_frames) for b in bridges)
                    if n_done >= want:
                        break
                    if n_done != last_n:
                        last_n, last_t = n_done, time.monotonic()
                    elif time.monotonic() - last_t > 60.0:
                        break
                    time.sleep(0.2)
                t_store = time.monotonic()
                cpu1["bench"] = time.process_time()  # this script: the cameras' publishers and the watcher
                hwm = {k: _proc_status(pid, "VmHWM") for k, pid in pids.items()}
                threads = {k: _threads(pid) for k, pid in pids.items()}
                watch.stop()
                watcher.join(30.0)
        stop_poll.set()
        codes = {name: terminate(procs.pop(name), 300.0, name) for name in ("compensate", "store")}
        tails = {
            name: (logs / f"{name}.log").read_text(errors="replace")[-4000:] for name, c in codes.items() if c != 0
        }
    finally:
        stop_poll.set()
        for name, p in list(procs.items())[::-1]:
            terminate(p, 30.0, name)
        for f in files:
            f.close()
    glob = f"{root}/stream=displacements/**/*.parquet"
    con = duckdb.connect()
    committed = con.sql(
        f"select bridge, seq, target_id, unit_id, method from read_parquet('{glob}', hive_partitioning=true)"
    ).fetchall()
    distinct = set(committed)
    want_rows = {(b, *e) for b in bridges for e in expected}
    corner_rows = con.sql(
        f"select count(*), count(distinct (bridge, seq, target_id)) from "
        f"read_parquet('{root}/stream=corners/**/*.parquet', hive_partitioning=true)"
    ).fetchone()
    lat = np.array(list(got.values()))
    per_cam: dict[str, list[float]] = {}
    for (b, _), v in got.items():
        per_cam.setdefault(b, []).append(v)
    cam_p99 = [float(np.percentile(v, 99)) for v in per_cam.values()]
    wall = t_end - t0
    send_s = t_sent - t0
    return {
        "cameras": n_cams,
        "fps": fps,
        "seconds": seconds,
        "method": method,
        "targets_per_camera": len(corners),
        "frames_sent": n_cams * n_frames,
        "sent_frames_per_s": n_cams * n_frames / send_s if send_s > 0 else float("nan"),
        "sender_late_max_s": late_max,
        "displacement_records_expected": len(want_rows),
        "displacement_records_committed": len(distinct & want_rows),
        "displacement_rows_in_lake": len(committed),
        "lost": len(want_rows - distinct),
        "duplicated": len(committed) - len(distinct),
        "unexpected": len(distinct - want_rows),
        "committed_records_per_s": len(distinct & want_rows) / wall if wall > 0 else float("nan"),
        "corner_rows_committed": int(corner_rows[0]) if corner_rows else 0,
        "corner_rows_distinct": int(corner_rows[1]) if corner_rows else 0,
        "rows_per_camera": rows_per_camera,
        "frames_with_displacement_received": len(got),
        "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
        "latency_max_ms": float(lat.max()) if lat.size else float("nan"),
        "latency_p99_best_camera_ms": min(cam_p99) if cam_p99 else float("nan"),
        "latency_p99_worst_camera_ms": max(cam_p99) if cam_p99 else float("nan"),
        "wall_s": wall,
        "send_s": send_s,
        "catch_up_after_send_s": t_end - t_sent,
        "cpu_s_per_s": {k: (cpu1[k] - cpu0[k]) / wall for k in cpu1},
        "rss_mib_max": {k: float(np.nanmax(v)) if v else float("nan") for k, v in rss.items()},
        "rss_mib_peak_hwm": hwm,
        "startup_s": startup_s,
        "threads": threads,
        "exit_codes": codes,
        "store_handled_all_after_send_s": t_store - t_sent,
        "log_tails_of_failed_exits": tails,
    }


def cameras(args: argparse.Namespace) -> int:
    import tempfile

    runs = []
    for n in args.cameras:
        with tempfile.TemporaryDirectory(prefix=f"bridgecam-scale-{n}-") as tmp:
            r = cameras_run(n, args.fps, args.seconds, args.method, Path(tmp))
        runs.append(r)
        print(
            f"{n} cameras: {r['frames_sent']} frames sent, {r['displacement_records_committed']} of "
            f"{r['displacement_records_expected']} records committed, lost {r['lost']}, dup {r['duplicated']}",
            flush=True,
        )
    load = os.getloadavg()
    print(
        f"\nMany cameras through one compensate and one store process ({runs[0]['method']}, three-span: 10 targets "
        f"per camera, {args.fps:g} fps, {args.seconds:g} s); load average {load[0]:.1f} on {os.cpu_count()} cores"
    )
    print(
        f"{'cams':>4} {'sent':>6} {'sent/s':>7} {'records':>8} {'commit':>8} {'lost':>5} {'dup':>4} {'rec/s':>7}"
        f" {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'worst cam p99':>13} {'comp CPU/s':>10} {'store CPU/s':>11}"
        f" {'router CPU/s':>12} {'bench CPU/s':>11} {'comp MiB':>8} {'store MiB':>9} {'threads c/s':>11} {'start s':>7}"
    )
    for r in runs:
        c, m = r["cpu_s_per_s"], r["rss_mib_peak_hwm"]
        print(
            f"{r['cameras']:4d} {r['frames_sent']:6d} {r['sent_frames_per_s']:7.1f} {r['displacement_records_expected']:8d}"
            f" {r['displacement_records_committed']:8d} {r['lost']:5d} {r['duplicated']:4d}"
            f" {r['committed_records_per_s']:7.0f} {r['latency_p50_ms']:8.1f} {r['latency_p99_ms']:8.1f}"
            f" {r['latency_max_ms']:8.1f} {r['latency_p99_worst_camera_ms']:13.1f} {c['compensate']:10.2f}"
            f" {c['store']:11.2f} {c['router']:12.2f} {c['bench']:11.2f} {m['compensate']:8.0f} {m['store']:9.0f}"
            f" {r['threads']['compensate']:>5d}/{r['threads']['store']:<5d} {max(r['startup_s'].values()):7.1f}"
        )
    RESULTS.mkdir(exist_ok=True)
    out = {"runs": runs, "cpus": os.cpu_count(), "loadavg_end": load, "note": "machine shared with other sessions"}
    (RESULTS / args.out).write_text(json.dumps(out, indent=2))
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
    pc_ = sub.add_parser("cameras", help="N cameras' corners through one central compensate and one store process")
    pc_.add_argument("--cameras", type=int, nargs="+", default=[1, 10, 25, 50])
    pc_.add_argument("--fps", type=float, default=2.0, help="frames per second of every camera")
    pc_.add_argument("--seconds", type=float, default=30.0, help="length of each run")
    pc_.add_argument("--method", default="full_pose", help="the sites' compensation method (full_pose, paper)")
    pc_.add_argument("--out", default="scale_cameras.json", help="file name under bench/results/")
    pc_.set_defaults(fn=cameras)
    args = p.parse_args()
    return int(args.fn(args))


if __name__ == "__main__":
    raise SystemExit(main())
