"""Streaming throughput and latency of the live pipeline: router + detect + compensate as real processes.

The bench process plays capture: it pre-renders ROI frames of a scenario (so rendering does not limit the
figures), publishes them over Zenoh (TCP loopback through a router) as fast as the pipeline accepts them
(BLOCK back-pressure) and then paced at the scenario's frame rate, and receives the displacements. It prints,
per run: frames sent and received, throughput (frames/s), and end-to-end latency (ROI frame published ->
displacement record received) p50 / p95 / max, and writes bench/results/throughput.json.

    .venv/bin/python bench/throughput.py [--frames 400] [--scenario outdoor-50-20]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bridgecam.capture.producer import Producer
from bridgecam.common.net import free_port
from bridgecam.common.runtime import Message, Service
from bridgecam.common.zconfig import zenoh_config
from bridgecam.detect.frameview import RoiFrame
from bridgecam.detect.tracker import Tracker
from bridgecam.schemas import messages
from bridgecam.schemas.keys import Keys
from bridgecam.sim.scenarios import get_scenario, scene_site_config

RESULTS = Path(__file__).parent / "results" / "throughput.json"


def prerender(scenario: str, n: int) -> tuple[object, list[messages.RoiFrame], Path]:
    """ROI frames exactly as capture would send them (regions from a tracker run over the same frames)."""
    scene = get_scenario(scenario)
    site = scene_site_config(scene, bridge="bench", method="full_pose")
    data = site.model_dump(mode="json", exclude_none=True)
    data["compensation"]["also_compute"] = ["paper"]
    from bridgecam.schemas.site import parse_site

    site = parse_site(data)
    prod = Producer(site, n_frames=n, roi=True)
    tracker = Tracker(site)
    frames = []
    regions = None
    while (cap := prod.next(regions)) is not None:
        frames.append(
            messages.RoiFrame(
                "bench", cap.seq, cap.t_capture_ns, site.camera.width_px, site.camera.height_px, cap.crops or []
            )
        )
        tracker.process(
            RoiFrame([(c.x0, c.y0, c.pixels) for c in cap.crops or []], (site.camera.height_px, site.camera.width_px)),
            cap.seq,
            cap.t_capture_ns,
        )
        regions = [r[1:] for r in tracker.rois()]
    path = Path("/tmp") / f"bridgecam-bench-{os.getpid()}.toml"
    path.write_text(site.to_toml())
    return site, frames, path


def run_once(site, frames, site_path: Path, paced_fps: float | None) -> dict[str, float]:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "BRIDGECAM_LOG": "WARNING"}
    procs = [subprocess.Popen([sys.executable, "-m", "bridgecam.common.cli", "router", "--listen", ep], env=env)]
    time.sleep(0.5)
    for name in ("compensate", "detect"):
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "bridgecam.common.cli", name, str(site_path), "--connect", ep], env=env
            )
        )
    keys = Keys(site.bridge, site.camera.id)
    sent_ns: dict[int, int] = {}
    got_ns: dict[int, int] = {}
    lock = threading.Lock()
    try:
        with Service("benchcap", keys, zenoh_config({"connect": [ep]}), health_period_s=10.0) as svc:

            def on_disp(msg: Message) -> None:
                now = time.time_ns()
                with lock:
                    for s in set(msg.batch.column("seq").to_pylist()):
                        got_ns.setdefault(int(s), now)

            svc.subscribe("displacements", on_disp)
            pub = svc.publisher("rois")
            batches = [
                messages.roi_batch(f.crops, f.seq, f.t_capture_ns, "bench", f.frame_width, f.frame_height)
                for f in frames
            ]
            t_start = [0.0]
            state = {"i": 0, "t_next": 0.0}

            def loop() -> bool:
                i = state["i"]
                if i == 0:
                    # wait until detect's subscriber matches and compensate is up (liveliness)
                    if not pub.wait_matching(30.0):
                        raise RuntimeError("detect never subscribed")
                    time.sleep(1.0)
                    t_start[0] = time.monotonic()
                    state["t_next"] = t_start[0]
                if i < len(batches):
                    if paced_fps:
                        d = state["t_next"] - time.monotonic()
                        if d > 0:
                            time.sleep(d)
                        state["t_next"] += 1.0 / paced_fps
                    with lock:
                        sent_ns[frames[i].seq] = time.time_ns()
                    pub.put(batches[i])
                    state["i"] += 1
                    return True
                with lock:
                    done = len(got_ns) >= len(frames)
                if done or time.monotonic() - t_start[0] > 120:
                    return False
                time.sleep(0.01)
                return True

            svc.run(loop)
            t_total = max(got_ns.values()) / 1e9 - min(sent_ns.values()) / 1e9 if got_ns else float("nan")
    finally:
        for p in procs[::-1]:
            p.terminate()
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
    lat = np.array([(got_ns[s] - sent_ns[s]) / 1e6 for s in got_ns if s in sent_ns])
    return {
        "frames_sent": len(sent_ns),
        "frames_received": len(got_ns),
        "throughput_fps": len(got_ns) / t_total if t_total > 0 else float("nan"),
        "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "latency_p95_ms": float(np.percentile(lat, 95)) if lat.size else float("nan"),
        "latency_max_ms": float(lat.max()) if lat.size else float("nan"),
        "roi_bytes_per_frame": float(np.mean([sum(c.pixels.nbytes for c in f.crops) for f in frames])),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--scenario", default="outdoor-50-20")
    ns = ap.parse_args(argv)
    site, frames, path = prerender(ns.scenario, ns.frames)
    fps = float(site.camera.fps)
    rows = {
        "as fast as accepted": run_once(site, frames, path, None),
        f"paced at {fps:g} fps": run_once(site, frames, path, fps),
    }
    print(
        f"\nStreaming pipeline: router + detect + compensate processes on TCP loopback, {ns.scenario}, "
        f"{len(site.targets)} targets ({2 * len(site.targets)} corners), ROI frames of "
        f"{rows['as fast as accepted']['roi_bytes_per_frame'] / 1024:.0f} KiB, methods full_pose + paper, 2 cores"
    )
    print(f"{'run':24} {'sent':>6} {'received':>9} {'frames/s':>9} {'p50 ms':>8} {'p95 ms':>8} {'max ms':>8}")
    for name, r in rows.items():
        print(
            f"{name:24} {r['frames_sent']:6d} {r['frames_received']:9d} {r['throughput_fps']:9.1f} "
            f"{r['latency_p50_ms']:8.1f} {r['latency_p95_ms']:8.1f} {r['latency_max_ms']:8.1f}"
        )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"scenario": ns.scenario, "frames": ns.frames, "runs": rows}, indent=1))
    path.unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
