"""``bridgecam demo``: the whole system on the synthetic bridge model, then accuracy against exact truth.

A router and the five services run as separate processes talking over TCP loopback: capture renders the
synthetic bridge-model scene (5 targets, 60 fps, 20 s) and sends regions of interest, detect follows the targets,
compensate removes the camera motion, store writes Parquet under ``./data/demo/store`` and view writes
``./data/demo/bridgecam.rrd`` (``--web`` serves the web viewer instead). The demo ends by itself and prints, per
target, the RMSE against truth before and after compensation, frames processed and frames lost.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds

from bridgecam.app.run import service_specs, stop_pipeline
from bridgecam.app.supervisor import (
    ServiceSpec,
    Supervisor,
    bridgecam_argv,
    sigterm_as_interrupt,
    wait_listening,
)
from bridgecam.common.net import free_port
from bridgecam.common.progress import Progress
from bridgecam.common.runtime import Message, Service
from bridgecam.common.zconfig import zenoh_config
from bridgecam.schemas import messages
from bridgecam.schemas.keys import Keys
from bridgecam.sim.scenarios import get_scenario, scene_site_config

log = logging.getLogger("bridgecam.app.demo")

STALL_S = 30.0  # after the source finished and capture exited: this long without a new frame means frames were lost


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="data/demo", help="output folder (cleaned first)")
    p.add_argument(
        "--scenario",
        default="bridge-model-point",
        help="synthetic scenario (default: the bridge model, its sensor sampling at pixel centres: exact and fast)",
    )
    p.add_argument("--seconds", type=float, default=20.0, help="seconds of data")
    p.add_argument("--full-frames", action="store_true", help="send full frames instead of regions of interest")
    p.add_argument("--web", action="store_true", help="serve the rerun web viewer instead of writing an .rrd")
    p.add_argument("--web-port", type=int, default=9090)
    p.add_argument(
        "--timeout-s",
        type=float,
        default=None,
        help="give up waiting for the pipeline after this (default: wait until every frame is in or the source "
        "finished and nothing more arrives; a busy machine is slow, not broken)",
    )
    p.add_argument("--notify-webhook", metavar="URL", default=None, help="also run notify, alarms POSTed to URL")
    p.add_argument(
        "--notify-smtp", metavar="HOST:PORT", default=None, help="also run notify, alarms e-mailed through this "
        "SMTP server (to --notify-email)"
    )  # fmt: skip
    p.add_argument("--notify-email", metavar="ADDRESS", default="operator@localhost", help="recipient of the e-mails")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    (out / "logs").mkdir(parents=True)
    scene = get_scenario(args.scenario)
    n_frames = min(scene.n_frames, int(round(args.seconds * scene.fps)))
    site = scene_site_config(scene, bridge="demo-bridge", method="full_pose")
    data = site.model_dump(mode="json", exclude_none=True)
    data["compensation"]["also_compute"] = ["paper", "none"]
    data["source"] = {"kind": "synthetic", "scenario": args.scenario, "pace": "fast"}
    # the bridge model moves smoothly (no shocks): a small ROI margin keeps the crops, and the rendering, small
    data["detect"] = {**data.get("detect", {}), "roi_margin_px": 24}
    meas = [t.id for t in site.targets if t.role.value == "measuring"]
    data["alarms"] = [{"target": meas[len(meas) // 2], "max_abs_mm": 4.0, "max_rate_mm_per_s": 400.0}] if meas else []
    notify = bool(args.notify_webhook or args.notify_smtp)
    if notify:
        data["notify"] = {"webhooks": [args.notify_webhook] if args.notify_webhook else [], "retry_initial_s": 0.5,
                          "retry_max_s": 4.0}  # fmt: skip
    if args.notify_smtp:
        host, _, port = args.notify_smtp.rpartition(":")
        if not host or not port.isdigit():
            raise SystemExit(f"--notify-smtp wants HOST:PORT, got {args.notify_smtp!r}")
        data["notify"] |= {"smtp_host": host, "smtp_port": int(port), "smtp_from": "bridgecam-demo@localhost",
                           "smtp_to": [args.notify_email]}  # fmt: skip
    from bridgecam.schemas.site import parse_site

    site = parse_site(data)
    site_path = out / "site.toml"
    site_path.write_text(site.to_toml())

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    sink = "web" if args.web else f"rrd:{out / 'bridgecam.rrd'}"
    ns = argparse.Namespace(
        root=str(out / "store"),
        s3_endpoint=None,
        sink=sink,
        roi=not args.full_frames,
        frames=n_frames,
        pace="fast",
        no_view=False,
    )
    extra = {"store": ["--commit-s", "2", "--journal", str(out / "journal")], "view": []}
    if args.web:
        extra["view"] = ["--web-port", str(args.web_port)]
    specs = service_specs(str(site_path), endpoint, ns, out / "logs", extra)
    if notify:  # alarms to a person: bridgecam notify, its state beside the demo's data
        argv = bridgecam_argv("notify", str(site_path), "--connect", endpoint, "--state-dir", str(out / "notify"))
        specs.append(ServiceSpec("notify", argv, stop_order=5, log_path=out / "logs" / "notify.log"))
    print(
        f"bridgecam demo: router on {endpoint}; services: {', '.join(s.name for s in specs)}; "
        f"{n_frames} frames of '{args.scenario}' ({n_frames / scene.fps:.0f} s at {scene.fps:g} fps)",
        flush=True,
    )
    router = Supervisor(
        [ServiceSpec("router", bridgecam_argv("router", "--listen", endpoint), log_path=out / "logs" / "router.log")]
    )
    sup = Supervisor(specs)
    t0 = time.monotonic()
    events: list[messages.Event] = []
    # every exit path (end, exception, SIGINT or SIGTERM to this process) stops what was started; a SIGKILL of
    # this process kills the children too (PR_SET_PDEATHSIG, see bridgecam.app.supervisor)
    with sigterm_as_interrupt(), router, sup:
        router.start()
        router_proc = router.proc("router")
        wait_listening(endpoint, router_proc)  # readiness: the router accepts connections (or it died: error)
        codes, completed = _watch(args, site, endpoint, sup, n_frames, t0, events)
    elapsed = time.monotonic() - t0
    code = 0
    bad = {k: v for k, v in codes.items() if v not in (0, None)}
    if bad:
        print(f"services exited with errors: {bad} (logs in {out / 'logs'})")
        code = 1
    if not completed:
        print("interrupted before the pipeline finished")
        code = 1
    lost, dups = report(out, scene, site, n_frames, elapsed, events)
    if lost or dups:
        print(f"FAILED: {lost} frames lost, {dups} duplicate rows")
        code = 1
    return code


def _watch(
    args: argparse.Namespace,
    site: object,
    endpoint: str,
    sup: Supervisor,
    n_frames: int,
    t0: float,
    events: list[messages.Event],
) -> tuple[dict[str, int | None], bool]:
    """Start the services and follow the displacements until every frame is in (or the source finished and
    nothing more arrives); then stop the pipeline in order. Returns the exit codes and whether it completed."""
    seen: set[int] = set()
    lock = threading.Lock()
    keys = Keys(site.bridge, site.camera.id)  # type: ignore[attr-defined]
    conf = zenoh_config({"connect": [endpoint]})
    with Service("demo", keys, conf, health_period_s=5.0) as watcher:

        def on_disp(msg: Message) -> None:
            with lock:
                seen.update(int(s) for s in msg.batch.column("seq").to_pylist())

        def on_event(msg: Message) -> None:
            with lock:
                events.extend(messages.events_from_table(msg.batch))

        watcher.subscribe("displacements", on_disp)
        watcher.subscribe("events", on_event)
        sup.start()
        state = {"last_print": 0.0, "last_count": -1, "stall_since": time.monotonic(), "completed": False}
        bar = Progress(n_frames, "demo", unit="frame", logger=log, log_every_s=3.0)

        def loop() -> bool:
            sup.poll()
            now = time.monotonic()
            with lock:
                n = len(seen)
                finished = any(e.kind == "source_finished" for e in events)
            bar.set(n)
            if n != state["last_count"]:
                state["last_count"], state["stall_since"] = n, now
            if n >= n_frames:
                state["completed"] = True
                return False
            if finished and "capture" not in sup.alive() and now - state["stall_since"] > STALL_S:
                state["completed"] = True
                return False  # the source is done and nothing more arrives: some frames were lost
            if sup.failed():
                print(f"  services failed for good: {', '.join(sup.failed())}", flush=True)
                return False
            if args.timeout_s is not None and now - t0 > args.timeout_s:
                print("  timed out waiting for the pipeline", flush=True)
                return False
            time.sleep(0.1)
            return True

        watcher.run(loop)
        bar.close()
        if args.web and state["completed"]:
            print(f"serving the rerun web viewer on http://127.0.0.1:{args.web_port} — Ctrl-C to stop", flush=True)
            try:
                while True:
                    time.sleep(1.0)
            except KeyboardInterrupt:
                pass
        if state["completed"]:
            proc = sup.proc("capture")
            if proc is not None:
                proc.wait()  # it exits by itself once its source is finished and its queue is sent
        codes = stop_pipeline(sup, pause_s=0.5)
    return codes, bool(state["completed"])


def report(out: Path, scene: object, site: object, n_frames: int, elapsed_s: float, events: list) -> tuple[int, int]:
    """Per-target RMSE against truth, read back from the stored Parquet files; returns (frames lost, duplicates)."""
    root = out / "store" / "stream=displacements"
    if not root.exists():
        print("no displacements were stored")
        return n_frames, 0
    table = ds.dataset(root, format="parquet", partitioning="hive").to_table()
    rows = table.to_pydict()
    truth_cache: dict[int, dict[str, np.ndarray]] = {}
    per: dict[tuple[str, str], list[tuple[float, float, float, float]]] = {}
    for k in range(table.num_rows):
        seq = int(rows["seq"][k])
        if seq not in truth_cache:
            truth_cache[seq] = scene.truth(seq).displacement_mm  # type: ignore[attr-defined]
        tr = truth_cache[seq][rows["target_id"][k]]
        per.setdefault((rows["target_id"][k], rows["method"][k]), []).append(
            (
                rows["raw_dx_mm"][k] - tr[0],
                rows["raw_dy_mm"][k] - tr[1],
                rows["dx_mm"][k] - tr[0],
                rows["dy_mm"][k] - tr[1],
            )
        )
    seqs = set(int(s) for s in rows["seq"])
    n_dup = table.num_rows - len(set(zip(rows["seq"], rows["target_id"], rows["unit_id"], rows["method"])))
    print()
    print(
        f"bridgecam demo — {scene.name}: {len(seqs)} of {n_frames} frames processed, "  # type: ignore[attr-defined]
        f"{n_frames - len(seqs)} lost, {n_dup} duplicate rows, in {elapsed_s:.0f} s"
    )
    print("RMSE against exact truth, mm (x / y); 'before' = Eq. 2 without compensation")
    print(f"{'target':8} {'role':10} {'before':>17} {'after: paper':>17} {'after: full pose':>17}")
    for t in site.targets:  # type: ignore[attr-defined]

        def rm(method: str, i: int, j: int, tid: str = t.id) -> str:
            v = np.array(per.get((tid, method), []), dtype=float)
            if v.size == 0:
                return "—"
            a, b = v[:, i], v[:, j]
            return f"{np.sqrt(np.nanmean(a * a)):7.3f} / {np.sqrt(np.nanmean(b * b)):6.3f}"

        print(f"{t.id:8} {t.role.value:10} {rm('none', 0, 1):>17} {rm('paper', 2, 3):>17} {rm('full_pose', 2, 3):>17}")
    kinds: dict[str, int] = {}
    for e in events:
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
    print("events:", ", ".join(f"{k} x{v}" for k, v in sorted(kinds.items())) or "none")
    print(f"Parquet: {out / 'store'}   rerun recording: {out / 'bridgecam.rrd'}   logs: {out / 'logs'}")
    print(
        f"query:  duckdb -c \"select target_id, method, avg(dx_mm) from read_parquet('{out}/store/"
        f"stream=displacements/**/*.parquet', hive_partitioning=true) group by all\""
    )
    return n_frames - len(seqs & set(range(n_frames))), n_dup
