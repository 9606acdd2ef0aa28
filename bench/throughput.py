"""Streaming throughput and latency of the live pipeline: router + detect + compensate + store as real processes.

The bench process plays capture: it pre-renders ROI frames of a scenario (so rendering does not limit the
figures), publishes them over Zenoh (TCP loopback through a router) as fast as the pipeline accepts them
(BLOCK back-pressure) and then paced at given rates, and receives the displacements. It prints, per run:
frames sent and received, throughput (frames/s), latency from publication (the capture time) to the
displacement record received, p50 / p99 / max, the time to a committed Parquet row (the store's files
polled every 0.2 s), CPU-seconds per frame of every service process (from /proc), bytes on the wire per
frame of every stream (payloads seen by a subscriber), and the services' RSS over the run; writes
bench/results/throughput.json. The machine is shared (2 cores, other sessions running): figures are
pessimistic.

    .venv/bin/python bench/throughput.py [--frames 400] [--scenario two-span] [--rates 90 180]
    .venv/bin/python bench/throughput.py --full --frames 200 --rates 90     # full frames over shared memory

``--full`` sends whole 4096x2160 frames (``frames`` stream) instead of regions: on one host zenoh passes them
through shared memory (the services' implicit SHM for messages of 512 KiB and more, the router's too). The
copies of one frame's pixels on that path, from the code: capture's Arrow IPC writer (1) and ``to_pybytes`` (2),
zenoh-python's payload (3), the implicit SHM buffer (4), detect's ``payload.to_bytes()`` out of it (5); decoding
is zero-copy (views into the received bytes).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from bridgecam.capture.producer import Producer
from bridgecam.common.net import free_port
from bridgecam.common.runtime import Message, Service
from bridgecam.common.zconfig import zenoh_config
from bridgecam.detect.frameview import RoiFrame
from bridgecam.detect.tracker import Tracker
from bridgecam.schemas import messages
from bridgecam.schemas.codec import encode
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.site import SiteConfig, parse_site
from bridgecam.sim.scenarios import get_scenario, scene_site_config

RESULTS = Path(__file__).parent / "results" / "throughput.json"


FULL_FRAME_COPIES = 5
"""Copies of a frame's pixels from capture's image to detect's decoded view (module docstring)."""


def _bench_site(scenario: str) -> tuple[SiteConfig, Path]:
    """The scenario's site config (bridge ``bench``, full pose with the paper's method beside), written to a file."""
    site = scene_site_config(get_scenario(scenario), bridge="bench", method="full_pose")
    data = site.model_dump(mode="json", exclude_none=True)
    data["compensation"]["also_compute"] = ["paper"]
    site = parse_site(data)
    path = Path("/tmp") / f"bridgecam-bench-{os.getpid()}.toml"
    path.write_text(site.to_toml())
    return site, path


def prerender_full(scenario: str, n: int) -> tuple[SiteConfig, list[tuple[int, int, np.ndarray]], Path]:
    """Whole frames as capture renders them in full mode: (seq, t_capture_ns, image)."""
    site, path = _bench_site(scenario)
    prod = Producer(site, n_frames=n, roi=False)
    frames = []
    while (cap := prod.next(None)) is not None:
        frames.append((cap.seq, cap.t_capture_ns, cap.image))
    return site, frames, path


def prerender(scenario: str, n: int) -> tuple[SiteConfig, list[messages.RoiFrame], Path]:
    """ROI frames exactly as capture would send them (regions from a tracker run over the same frames)."""
    site, path = _bench_site(scenario)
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
    return site, frames, path


def run_once(
    site, frames, site_path: Path, paced_fps: float | None, profile_dir: Path | None = None
) -> dict[str, float]:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "BRIDGECAM_LOG": "WARNING"}
    procs = [subprocess.Popen([sys.executable, "-m", "bridgecam.common.cli", "router", "--listen", ep], env=env)]
    time.sleep(0.5)
    store_root = Path(tempfile.mkdtemp(prefix="bridgecam-bench-store-"))
    extra = {
        "store": ["--root", str(store_root / "store"), "--journal", str(store_root / "journal"), "--commit-s", "1"],
        "compensate": ["--state-dir", str(store_root / "compensate")],
    }
    if profile_dir is not None:  # the worker thread of detect and compensate under cProfile
        for name in ("detect", "compensate"):
            extra[name] = [*extra.get(name, []), "--profile", str(profile_dir / f"{name}.pstats")]
    names = ("store", "compensate", "detect")
    for name in names:
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "bridgecam.common.cli",
                    name,
                    str(site_path),
                    "--connect",
                    ep,
                    *extra.get(name, []),
                ],
                env=env,
            )
        )
    pids = dict(zip(names, [p.pid for p in procs[1:]], strict=True))
    wire: dict[str, int] = {}
    rss: list[dict[str, float]] = []
    committed: list[tuple[int, int]] = []  # (time ns, highest committed seq)
    stop_poll = threading.Event()

    def poll() -> None:
        last = -1
        while not stop_poll.wait(0.2):
            now = time.time_ns()
            rss.append({"t_s": now / 1e9, **{n: _rss_mib(pid) for n, pid in pids.items()}})
            try:
                top = _max_committed_seq(store_root / "store")
            except Exception:  # a file being swapped by compaction: next poll
                continue
            if top > last:
                committed.append((now, top))
                last = top

    poller = threading.Thread(target=poll, daemon=True)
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
                    wire["displacements"] = wire.get("displacements", 0) + len(msg.payload)

            def counter(stream: str) -> Callable[[Message], None]:
                def on(msg: Message) -> None:
                    with lock:
                        wire[stream] = wire.get(stream, 0) + len(msg.payload)

                return on

            svc.subscribe("displacements", on_disp)
            for stream in ("corners", "motion", "roi_requests"):
                svc.subscribe(stream, counter(stream))
            full = not isinstance(frames[0], messages.RoiFrame)
            stream = "frames" if full else "rois"
            pub = svc.publisher(stream)
            if full:
                batches = [messages.frame_batch(img, seq, t, "bench") for seq, t, img in frames]
                frames = [_Seq(seq) for seq, _, _ in frames]
            else:
                batches = [
                    messages.roi_batch(f.crops, f.seq, f.t_capture_ns, "bench", f.frame_width, f.frame_height)
                    for f in frames
                ]
            sizes = [len(encode(b)) for b in batches]  # the payload of each message, as put on the wire
            cpu0: dict[str, float] = {}
            t_start = [0.0]
            state = {"i": 0, "t_next": 0.0}

            def loop() -> bool:
                i = state["i"]
                if i == 0:
                    # readiness (DESIGN.md rule 14): every service's liveliness token, which each declares once
                    # subscribed; a matching subscriber alone is not enough (the store also subscribes to regions,
                    # for crops, and under load it came up long before detect, which then missed every frame)
                    for name in names:
                        if not svc.wait_for_service(name, 300.0):
                            raise RuntimeError(f"{name} did not come up")
                    if not pub.wait_matching(60.0):
                        raise RuntimeError("detect never subscribed")
                    cpu0.update({n: _cpu_s(pid) for n, pid in pids.items()})
                    poller.start()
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
                    wire[stream] = wire.get(stream, 0) + sizes[i]
                    state["i"] += 1
                    return True
                with lock:
                    done = len(got_ns) >= len(frames)
                if done and committed and committed[-1][1] >= frames[-1].seq:
                    return False
                if time.monotonic() - t_start[0] > 180:
                    return False
                time.sleep(0.01)
                return True

            svc.run(loop)
            cpu1 = {n: _cpu_s(pid) for n, pid in pids.items()}
            t_total = max(got_ns.values()) / 1e9 - min(sent_ns.values()) / 1e9 if got_ns else float("nan")
    finally:
        stop_poll.set()
        for p in procs[::-1]:
            p.terminate()
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
    shutil.rmtree(store_root, ignore_errors=True)
    lat = np.array([(got_ns[s] - sent_ns[s]) / 1e6 for s in got_ns if s in sent_ns])
    commit_t = np.array([t for t, _ in committed], dtype=np.int64)
    commit_seq = np.array([q for _, q in committed], dtype=np.int64)
    to_row = []
    for s, t_sent in sent_ns.items():
        k = int(np.searchsorted(commit_seq, s))  # first poll that saw seq s committed
        if k < len(commit_t):
            to_row.append((commit_t[k] - t_sent) / 1e6)
    row = np.array(to_row)
    n = max(1, len(got_ns))
    nan = float("nan")
    return {
        "frames_sent": len(sent_ns),
        "frames_received": len(got_ns),
        "frames_committed": int(commit_seq[-1] + 1 - frames[0].seq) if commit_seq.size else 0,
        "throughput_fps": len(got_ns) / t_total if t_total > 0 else nan,
        "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else nan,
        "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else nan,
        "latency_max_ms": float(lat.max()) if lat.size else nan,
        "to_parquet_p50_ms": float(np.percentile(row, 50)) if row.size else nan,
        "to_parquet_p99_ms": float(np.percentile(row, 99)) if row.size else nan,
        "cpu_ms_per_frame": {k: (cpu1[k] - cpu0.get(k, cpu1[k])) * 1e3 / n for k in pids},
        "wire_bytes_per_frame": {k: v / n for k, v in sorted(wire.items())},
        "rss_mib": {k: [r[k] for r in rss] for k in pids},
        "roi_bytes_per_frame": float(np.mean(sizes)),
        "mode": "full frames (shared memory)" if full else "regions of interest",
        **({"copies_per_frame": FULL_FRAME_COPIES} if full else {}),
    }


@dataclass(frozen=True)
class _Seq:
    seq: int


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (from /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_mib(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _max_committed_seq(root: Path) -> int:
    files = list((root / "stream=displacements").rglob("*.parquet"))
    top = -1
    for f in files:
        md = pq.ParquetFile(f).metadata
        idx = md.schema.to_arrow_schema().get_field_index("seq")
        for g in range(md.num_row_groups):
            st = md.row_group(g).column(idx).statistics
            if st is not None and st.has_min_max:
                top = max(top, int(st.max))
    return top


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--scenario", default="two-span")
    ap.add_argument("--rates", type=float, nargs="*", default=[90.0, 180.0], help="paced runs (frames/s)")
    ap.add_argument("--full", action="store_true", help="whole frames over shared memory instead of regions")
    ap.add_argument(
        "--profile",
        action="store_true",
        help="one run as fast as accepted with detect's and compensate's worker threads under cProfile: the top "
        "functions of each by own time (bench/results/profile.txt); cProfile slows them, so no other figure",
    )
    ns = ap.parse_args(argv)
    site, frames, path = (prerender_full if ns.full else prerender)(ns.scenario, ns.frames)
    if ns.profile:
        return _profile(site, frames, path, ns)
    rows = {"as fast as accepted": run_once(site, frames, path, None)}
    for fps in ns.rates:
        rows[f"paced at {fps:g} fps"] = run_once(site, frames, path, fps)
    print(
        f"\nStreaming pipeline: router + detect + compensate + store processes on TCP loopback, {ns.scenario}, "
        f"{len(site.targets)} targets ({2 * len(site.targets)} corners), "
        + (f"full frames over shared memory ({FULL_FRAME_COPIES} copies each) of " if ns.full else "ROI frames of ")
        + f"{rows['as fast as accepted']['roi_bytes_per_frame'] / 1024:.0f} KiB, methods full_pose + paper, 2 cores"
    )
    print(
        f"{'run':24} {'sent':>6} {'received':>9} {'committed':>9} {'frames/s':>9} {'p50 ms':>8} {'p99 ms':>8}"
        f" {'max ms':>8} {'->parquet p50':>13} {'p99 ms':>8}"
    )
    for name, r in rows.items():
        print(
            f"{name:24} {r['frames_sent']:6d} {r['frames_received']:9d} {r['frames_committed']:9d}"
            f" {r['throughput_fps']:9.1f} {r['latency_p50_ms']:8.1f} {r['latency_p99_ms']:8.1f}"
            f" {r['latency_max_ms']:8.1f} {r['to_parquet_p50_ms']:13.0f} {r['to_parquet_p99_ms']:8.0f}"
        )
    print("\ncost per frame (CPU ms of each service process; bytes on the wire of each stream)")
    for name, r in rows.items():
        cpu = ", ".join(f"{k} {v:.2f}" for k, v in r["cpu_ms_per_frame"].items())
        w = ", ".join(f"{k} {v:.0f}" for k, v in r["wire_bytes_per_frame"].items())
        print(f"{name:24} CPU ms/frame: {cpu}\n{'':24} bytes/frame: {w}")
    print("\nRSS MiB over each run (first / max / last sample, every 0.2 s)")
    for name, r in rows.items():
        parts = []
        for k, series in r["rss_mib"].items():
            if series:
                parts.append(f"{k} {series[0]:.0f}/{max(series):.0f}/{series[-1]:.0f}")
        print(f"{name:24} " + ", ".join(parts))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    out = RESULTS.with_name("throughput_full.json") if ns.full else RESULTS
    out.write_text(json.dumps({"scenario": ns.scenario, "frames": ns.frames, "full": ns.full, "runs": rows}, indent=1))
    path.unlink(missing_ok=True)
    return 0


def _profile(site, frames, path: Path, ns: argparse.Namespace) -> int:
    """Hot paths: the functions with the most own time in detect's and compensate's worker threads."""
    import io
    import pstats

    with tempfile.TemporaryDirectory(prefix="bridgecam-profile-") as tmp:
        r = run_once(site, frames, path, None, profile_dir=Path(tmp))
        out = io.StringIO()
        out.write(
            f"Hot paths, {ns.scenario}, {len(site.targets)} targets, {r['frames_received']} of {r['frames_sent']} "
            f"frames as fast as accepted, worker threads under cProfile (which slows them); "
            f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs\n"
        )
        for name in ("detect", "compensate"):
            st = pstats.Stats(str(Path(tmp) / f"{name}.pstats"), stream=out)
            total = sum(v[2] for v in st.stats.values())  # type: ignore[attr-defined]
            out.write(
                f"\n{name}: {total / max(r['frames_received'], 1) * 1e3:.2f} ms of worker time per frame, idle waits included\n"
            )
            st.sort_stats("tottime").print_stats(14)
    text = out.getvalue()
    text = "\n".join(line for line in text.splitlines() if not line.startswith(("   Ordered by", "   List reduced")))
    print(text)
    (RESULTS.parent / "profile.txt").write_text(text + "\n")
    path.unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
