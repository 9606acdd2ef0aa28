"""Memory of the view over a long run with its default ``.rrd`` sink: which side grows, and what bounds it.

The 10-minute soak of ``bench/faults.py`` (the demo scene at 2 frames/s) saw the view grow by ~3.7 MB a minute
while every other service stayed flat. This bench runs the view as a real process (``bridgecam view``, an
``rrd:`` sink, through a real router on loopback) and plays capture, detect and compensate to it with the demo
scene's streams, faster than 2 frames/s: per frame the ROI crops of its five targets, their corners (with fit
quality and edge angles), ten displacement rows (two methods) and two motion rows, a thumbnail every second and
an event every 200 frames of the scene's 60 Hz capture clock, so each frame carries what it carried in the soak.
The view's resident memory (RSS, ``/proc``) is sampled every second against the frames it has handled and the
chunks it has handed to rerun (both from its health records), and the view runs under ``tracemalloc``, so the
Python heap is sampled with it: RSS growing while the Python heap stays flat is native (rerun's Rust side).

Variants, each a fresh view process:

- ``one-file``: ``--rrd-segment-chunks 0``, the view before issue 9's fix (one ``.rrd`` for the whole run);
- ``no-footer``: the same, with rerun's file sink told not to write the file's footer (``write_footer=False``,
  patched in by this bench's wrapper: a diagnosis, not an option of the view; such a file fails
  ``rerun rrd verify``);
- ``tick-10s``: ``one-file`` with rerun's chunk batcher flushing every 10 s (``RERUN_FLUSH_TICK_SECS``), i.e.
  fewer, larger chunks from the same data;
- ``segments``: the view as shipped (``--rrd-segment-chunks``, default 10,000): a new ``.rrd`` segment after
  that many chunks.

Every ``.rrd`` written is checked with ``rerun rrd verify`` and its chunks counted with rerun's reader.

    .venv/bin/python bench/view_memory.py [--frames 6000] [--rate-hz 40] [--variants one-file,no-footer,segments]
        [--soak-frames 120]

Prints a table per variant and the growth per 1,000 frames and per 1,000 chunks; writes
bench/results/view_memory.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # faults: the same /proc reader as the fault matrix's RSS series

from faults import _link_site, _peak_rss_mb  # noqa: E402

from bridgecam.app.supervisor import spawn, terminate, wait_listening  # noqa: E402
from bridgecam.common.net import free_port  # noqa: E402
from bridgecam.common.runtime import Message, Service  # noqa: E402
from bridgecam.common.zconfig import zenoh_config  # noqa: E402
from bridgecam.schemas import messages as m  # noqa: E402
from bridgecam.schemas.keys import Keys  # noqa: E402
from bridgecam.schemas.site import load_site  # noqa: E402
from bridgecam.schemas.types import (  # noqa: E402
    CameraMotion,
    Displacement,
    FrameObservations,
    TargetObservation,
    TargetStatus,
)
from bridgecam.view.recorder import DEFAULT_RRD_SEGMENT_CHUNKS  # noqa: E402

RESULTS = HERE / "results" / "view_memory.json"
RERUN_CLI = Path(sys.executable).parent / "rerun"
SCENE_FPS = 60.0  # the demo scene's capture clock (thumbnails at 1 Hz and crops at 4 Hz of it)
VARIANTS = ("one-file", "no-footer", "tick-10s", "segments")

# The view under tracemalloc (one frame per trace), its traced Python heap to OUT.jsonl every half second; on a
# request file OUT.<name>.req a snapshot is dumped to OUT.<name>.snap (and freed) and the request renamed to
# OUT.<name>.done. argv: OUT NOFOOTER VIEW-ARGS...
_WRAPPER = r"""
import ctypes, json, os, sys, threading, time, tracemalloc
tracemalloc.start(1)
out, nofooter, argv = sys.argv[1], sys.argv[2] == "1", sys.argv[3:]
if nofooter:
    import rerun as rr
    _save = rr.RecordingStream.save
    def save(self, path, default_blueprint=None, **kw):
        return _save(self, path, default_blueprint, write_footer=False)
    rr.RecordingStream.save = save
def sample():
    with open(out + ".jsonl", "a") as f:
        while True:
            cur, _ = tracemalloc.get_traced_memory()
            f.write(json.dumps({"t": time.time(), "py_heap_mb": cur / 2**20}) + "\n")
            f.flush()
            for name in ("first", "last"):
                if os.path.exists(f"{out}.{name}.req"):
                    snap = tracemalloc.take_snapshot()
                    snap.dump(f"{out}.{name}.snap")
                    del snap
                    ctypes.CDLL("libc.so.6").malloc_trim(0)  # the snapshot's own memory back to the system
                    os.replace(f"{out}.{name}.req", f"{out}.{name}.done")
            time.sleep(0.5)
threading.Thread(target=sample, daemon=True).start()
from bridgecam.common.cli import main
sys.exit(main(argv))
"""


class Feed:
    """The demo scene's streams as capture, detect and compensate publish them, frame by frame."""

    def __init__(self, site_path: Path) -> None:
        from bridgecam.sim.scenarios import get_scenario

        self.site = load_site(site_path)
        scene = get_scenario("bridge-model-point")
        self.n_scene = scene.n_frames
        self.corners = scene.corners_series_px(range(self.n_scene))  # target -> (n, 2, 2)
        self.targets = [(t.id, t.role.value) for t in self.site.targets]
        self.hw = (self.site.camera.height_px, self.site.camera.width_px)
        rng = np.random.default_rng(9)
        self.margin = 48
        self.pixels = {}  # one ROI per target around its corners; the pixels do not matter, their size does
        for tid, _ in self.targets:
            c = self.corners[tid][0]
            w = int(np.ptp(c[:, 0]) + 2 * self.margin)
            h = int(np.ptp(c[:, 1]) + 2 * self.margin)
            self.pixels[tid] = rng.integers(20, 230, (h, w), dtype=np.uint8)
        import cv2

        thumb = np.full((338, 640), 40, np.uint8)  # as capture's ROI-mode thumbnail: the crops on a flat canvas
        for k in range(len(self.targets)):
            thumb[200 + 10 * k : 230 + 10 * k, 100 * k + 50 : 100 * k + 80] = 200
        ok, buf = cv2.imencode(".jpg", thumb, [cv2.IMWRITE_JPEG_QUALITY, 80])
        assert ok
        self.jpeg = buf.tobytes()
        self.t0 = time.time_ns()
        self.rng = rng

    def t_ns(self, seq: int) -> int:
        return self.t0 + int(round(seq * 1e9 / SCENE_FPS))

    def frame(self, seq: int) -> list[tuple[str, Any]]:
        """The messages of frame ``seq``: (stream, batch)."""
        b, cam = self.site.bridge, self.site.camera.id
        t = self.t_ns(seq)
        i = seq % self.n_scene
        out: list[tuple[str, Any]] = []
        crops = []
        for tid, _ in self.targets:
            c = self.corners[tid][i]
            x0, y0 = int(c[:, 0].min()) - self.margin, int(c[:, 1].min()) - self.margin
            crops.append(m.RoiCrop(f"r{len(crops)}", x0, y0, self.pixels[tid]))
        out.append(("rois", m.roi_batch(crops, seq, t, "bench", self.hw[1], self.hw[0])))
        if seq % int(SCENE_FPS) == 0:
            scale = 640 / self.hw[1]
            out.append(("thumbnails", m.thumbnail_batch(self.jpeg, seq, t, "bench", self.hw[1], self.hw[0], scale)))
        noise = self.rng.normal(0.0, 0.01, (len(self.targets), 2, 2))
        obs = FrameObservations(
            seq,
            t,
            {
                tid: TargetObservation(
                    tid,
                    TargetStatus.OK,
                    self.corners[tid][i] + noise[k],
                    np.full((2, 2), 0.02),
                    np.array([110.0, 112.0]),
                    np.array([1.1, 1.2]),
                    np.array([2.0, 2.1]),
                    np.array([[0.01, 1.58], [0.01, 1.58]]),
                )
                for k, (tid, _) in enumerate(self.targets)
            },
        )
        out.append(("corners", m.corners_table(obs, b, cam)))
        unit = self.site.units[0].id
        disp = []
        for k, (tid, role) in enumerate(self.targets):
            raw_dx, raw_dy = 0.01 * np.sin(seq / 50 + k) + noise[k, 0]
            for method in ("full_pose", "paper"):
                disp.append(Displacement(seq, t, tid, unit, role, method, raw_dx, raw_dy, 0.9 * raw_dx, 0.9 * raw_dy,
                                         0.0, 0.02, 0.02, 1.3, 1.3, 0))  # fmt: skip
        out.append(("displacements", m.displacements_table(disp, b, cam)))
        motion = [
            CameraMotion(seq, t, unit, method, 0.01, 0.02, 0.0, 0.001, 0.0, 0.0, 0.5, 0.4, 0.03, 5.1)
            for method in ("full_pose", "paper")
        ]
        out.append(("motion", m.motion_table(motion, b, cam)))
        if seq % 200 == 199:
            ev = m.Event("bench", "T2", f"frame {seq}", "info", seq, t)
            out.append(("events", m.events_table([ev], b, cam, "compensate")))
        return out


def _slope(xs: list[float], ys: list[float]) -> float | None:
    """Least-squares growth of ys per 1,000 of xs."""
    if len(xs) < 3 or max(xs) - min(xs) <= 0:
        return None
    return float(np.polyfit(np.asarray(xs) / 1000.0, np.asarray(ys), 1)[0])


def _last_line(path: Path) -> dict[str, Any] | None:
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        try:
            return json.loads(line)  # type: ignore[no-any-return]
        except json.JSONDecodeError:
            continue
    return None


def _check_rrd(path: Path) -> dict[str, Any]:
    """``rerun rrd verify`` of one file and its chunk count (rerun's reader)."""
    import rerun as rr

    env = {**os.environ, "CI": "1"}
    res = subprocess.run(
        [str(RERUN_CLI), "rrd", "verify", str(path)], capture_output=True, text=True, env=env, timeout=600, check=False
    )
    try:
        reader = rr.chunk.RrdReader(path)
        chunks = sum(1 for _ in reader.store().stream())
    except Exception:  # a file without footer: the reader can only stream it
        chunks = None
    return {"file": path.name, "mb": round(path.stat().st_size / 1e6, 2), "verified": res.returncode == 0,
            "chunks": chunks, "verify_error": None if res.returncode == 0 else res.stderr.strip()[-200:]}  # fmt: skip


def _python_growth(trace: Path, top: int = 8) -> list[dict[str, Any]]:
    """The lines whose Python allocations grew most from the first snapshot to the last (tracemalloc)."""
    import tracemalloc

    first, last = trace.with_suffix(".first.snap"), trace.with_suffix(".last.snap")
    if not (first.exists() and last.exists()):
        return []
    diff = tracemalloc.Snapshot.load(str(last)).compare_to(tracemalloc.Snapshot.load(str(first)), "lineno")
    return [{"where": str(d.traceback), "grown_kb": round(d.size_diff / 1024, 1), "kb": round(d.size / 1024, 1)}
            for d in diff[:top]]  # fmt: skip


def run_variant(
    variant: str, frames: int, rate_hz: float, segment_chunks: int | None, window: int = 4
) -> dict[str, Any]:
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; one of {VARIANTS}")
    with tempfile.TemporaryDirectory(prefix=f"view-memory-{variant}-") as tmp:
        work = Path(tmp)
        site_path = _link_site(work, 2.0, "b01")
        feed = Feed(site_path)
        keys = Keys(feed.site.bridge, feed.site.camera.id)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        cli = [sys.executable, "-m", "bridgecam.common.cli"]
        env = {k: v for k, v in os.environ.items() if not k.startswith(("BRIDGECAM_ZENOH", "RERUN_"))}
        env["CI"] = "1"
        if variant == "tick-10s":
            env["RERUN_FLUSH_TICK_SECS"] = "10"
        seg = (segment_chunks or DEFAULT_RRD_SEGMENT_CHUNKS) if variant == "segments" else 0
        view_args = ["view", str(site_path), "--connect", endpoint, "--sink", f"rrd:{work / 'view.rrd'}",
                     "--health-period-s", "0.1", "--rrd-segment-chunks", str(seg)]  # fmt: skip
        trace = work / "trace"
        with open(work / "router.log", "wb") as f:
            router = spawn([*cli, "router", "--listen", endpoint], stdout=f, stderr=subprocess.STDOUT, env=env)
        view = None
        health: dict[str, Any] = {}
        lock = threading.Lock()
        samples: list[dict[str, Any]] = []
        dropped: dict[str, int] = {}
        try:
            wait_listening(endpoint, router)
            with open(work / "view.log", "wb") as f:
                view = spawn(
                    [sys.executable, "-c", _WRAPPER, str(trace), "1" if variant == "no-footer" else "0", *view_args],
                    stdout=f,
                    stderr=subprocess.STDOUT,
                    env=env,
                )
            conf = zenoh_config({"connect": [endpoint]}, env={})
            with Service("capture", keys, conf, instance="bench") as svc:

                def on_health(msg: Message) -> None:
                    h = m.health_from_batch(msg.batch)
                    with lock:
                        health.update(h)

                svc.subscribe("health", on_health, key=keys.health("view"))
                worker = threading.Thread(target=svc.run, daemon=True)
                worker.start()
                pubs = {
                    s: svc.publisher(s) for s in ("rois", "thumbnails", "corners", "displacements", "motion", "events")
                }
                if not svc.wait_for_service("view", 180.0):
                    raise RuntimeError(f"the view did not come up (log: {(work / 'view.log').read_text()[-2000:]})")
                stop = threading.Event()
                t0 = time.monotonic()

                def counters() -> dict[str, int]:
                    with lock:
                        extra = health.get("extra", {})
                        corners = extra.get("streams", {}).get("corners", {})
                        return {
                            "frames_handled": int(corners.get("handled", 0)),
                            "frames_dropped": int(corners.get("queue_dropped", 0)),
                            "chunks": int(extra.get("chunks", 0)),
                            "segments": int(extra.get("rrd_segments", 0)),
                            "queue_dropped": int(health.get("queue_dropped", 0)),
                        }

                def dropped_per_stream() -> dict[str, int]:
                    with lock:
                        st = health.get("extra", {}).get("streams", {})
                        return {k: int(v.get("queue_dropped", 0)) for k, v in st.items()}

                snaps: dict[str, float] = {}  # snapshot name -> bench time it was dumped

                def snapshot(name: str) -> None:
                    snaps[f"{name}_requested"] = time.monotonic() - t0
                    trace.with_suffix(f".{name}.req").touch()
                    while not trace.with_suffix(f".{name}.done").exists():
                        if view.poll() is not None:
                            raise RuntimeError(f"the view exited ({view.returncode})")
                        time.sleep(0.1)
                    snaps[name] = time.monotonic() - t0

                def sample() -> None:
                    while True:
                        cnt = counters()
                        rss = _peak_rss_mb(view.pid, "VmRSS")
                        py = _last_line(trace.with_suffix(".jsonl"))
                        if rss is not None:
                            samples.append({"t_s": round(time.monotonic() - t0, 1), **cnt, "rss_mb": round(rss, 2),
                                            "py_heap_mb": None if py is None else round(py["py_heap_mb"], 2)})  # fmt: skip
                        if stop.wait(1.0):
                            return

                sampler = threading.Thread(target=sample, daemon=True)
                sampler.start()
                warm_frames = min(300, frames // 5)
                for seq in range(frames):
                    # closed loop: at most ``window`` frames ahead of what the view has handled (its inboxes drop
                    # the oldest rather than push back, and a loaded machine may not give it the rate asked for)
                    while seq - counters()["frames_handled"] - counters()["frames_dropped"] > window:
                        if view.poll() is not None:
                            raise RuntimeError(f"the view exited ({view.returncode})")
                        time.sleep(0.02)
                    if "first" not in snaps and counters()["frames_handled"] >= warm_frames:
                        snapshot("first")
                    for stream, batch in feed.frame(seq):
                        pubs[stream].put(batch)
                    delay = t0 + (seq + 1) / rate_hz - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                while True:  # the tail: until the view has handled (or dropped) the last frame's corners
                    cnt = counters()
                    if cnt["frames_handled"] + cnt["frames_dropped"] >= frames or view.poll() is not None:
                        break
                    time.sleep(0.2)
                snapshot("last")
                n = len(samples)
                while len(samples) <= n:  # one more RSS sample with the final counters
                    time.sleep(0.1)
                stop.set()
                sampler.join()
                dropped = dropped_per_stream()
                svc.stop()
                worker.join(30.0)
        finally:
            if view is not None:
                terminate(view, 120.0, "view")
            terminate(router, 30.0, "router")
        files = sorted(work.glob("view*.rrd"), key=lambda p: (len(p.name), p.name))
        checks = [_check_rrd(p) for p in files]
        top = _python_growth(trace)
        view_exit = view.returncode if view is not None else None
    # the growth after the warm-up, from the first RSS sample after the first snapshot was dumped (its own cost in
    # RSS is not growth)
    t_warm = snaps.get("first", 0.0)
    warm = [s for s in samples if s["t_s"] > t_warm]
    f = [float(s["frames_handled"]) for s in warm]
    c = [float(s["chunks"]) for s in warm]
    r = [float(s["rss_mb"]) for s in warm]
    py = [float(s["py_heap_mb"]) for s in warm if s["py_heap_mb"] is not None]
    last = samples[-1] if samples else {}
    return {
        "variant": variant,
        "frames": frames,
        "rate_hz": rate_hz,
        "rrd_segment_chunks": seg,
        "view_exit": view_exit,
        "frames_handled": last.get("frames_handled"),
        "frames_dropped": last.get("frames_dropped"),
        "queue_dropped": last.get("queue_dropped"),
        "dropped_per_stream": dropped,
        "run_s": last.get("t_s"),
        "chunks": last.get("chunks"),
        "chunks_per_frame": round(last["chunks"] / last["frames_handled"], 2) if last.get("frames_handled") else None,
        "rss_mb_first": samples[0]["rss_mb"] if samples else None,
        "rss_mb_warm": r[0] if r else None,
        "rss_mb_end": r[-1] if r else None,
        # the largest before the last snapshot was asked for (taking it costs the view memory of its own)
        "rss_mb_max": max(
            (x["rss_mb"] for x in samples if x["t_s"] < snaps.get("last_requested", math.inf)), default=None
        ),
        "t_warm_s": t_warm,
        "py_heap_mb_warm": py[0] if py else None,
        "py_heap_mb_end": py[-1] if py else None,
        "rss_growth_mb_per_1000_frames": _slope(f, r),
        "rss_growth_mb_per_1000_chunks": _slope(c, r),
        "py_heap_growth_mb_per_1000_frames": _slope(f[: len(py)], py) if len(py) == len(f) else None,
        "files": checks,
        "tracemalloc_top_growth": top,
        "samples": samples,
    }


def _print(res: dict[str, Any]) -> None:
    fmt = lambda v, spec="+.2f": "n/a" if v is None else format(v, spec)  # noqa: E731
    print(
        f"\n{res['variant']}: {res['frames']} frames at {res['rate_hz']:g} Hz, rrd_segment_chunks {res['rrd_segment_chunks']}"
    )
    print(f"{'t (s)':>7} {'frames':>7} {'chunks':>7} {'segments':>8} {'RSS (MB)':>9} {'py heap (MB)':>12}")
    step = max(1, len(res["samples"]) // 12)
    for k, s in enumerate(res["samples"]):
        if k % step == 0 or k == len(res["samples"]) - 1:
            print(f"{s['t_s']:>7.1f} {s['frames_handled']:>7d} {s['chunks']:>7d} {s['segments']:>8d} "
                  f"{s['rss_mb']:>9.1f} {fmt(s['py_heap_mb'], '.2f'):>12}")  # fmt: skip
    print(f"RSS {fmt(res['rss_growth_mb_per_1000_frames'])} MB per 1,000 frames, "
          f"{fmt(res['rss_growth_mb_per_1000_chunks'])} MB per 1,000 chunks; Python heap "
          f"{fmt(res['py_heap_growth_mb_per_1000_frames'])} MB per 1,000 frames; RSS max {fmt(res['rss_mb_max'], '.1f')} MB; "
          f"{res['chunks_per_frame']} chunks per frame; dropped {res['dropped_per_stream']}")  # fmt: skip
    for fc in res["files"]:
        print(f"  {fc['file']}: {fc['mb']} MB, {fc['chunks']} chunks, verify {'ok' if fc['verified'] else 'FAILED'}")
    for t in res["tracemalloc_top_growth"][:3]:
        print(f"  python growth {t['grown_kb']:+.1f} KB at {t['where']}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=6000)
    p.add_argument("--rate-hz", type=float, default=40.0, help="frames per second fed to the view")
    p.add_argument(
        "--variants",
        default="one-file,no-footer,segments",
        help=f"comma-separated, of {VARIANTS}; segments:N for N chunks per segment",
    )
    p.add_argument(
        "--segment-chunks", type=int, default=None, help="segments: --rrd-segment-chunks (default the view's)"
    )
    p.add_argument(
        "--soak-frames",
        type=int,
        default=0,
        help="first run one-file at the soak's 2 frames/s for this many frames (its chunks per frame; 0: skip)",
    )
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args()
    runs: list[tuple[str, int, float, int | None]] = []
    if args.soak_frames:
        runs.append(("one-file", args.soak_frames, 2.0, None))
    for v in args.variants.split(","):
        name, _, chunks = v.strip().partition(":")  # segments:N: that many chunks per segment
        runs.append((name, args.frames, args.rate_hz, int(chunks) if chunks else args.segment_chunks))
    results = []
    for name, n, rate, chunks in runs:
        res = run_variant(name, n, rate, chunks)
        _print(res)
        results.append(res)
    out = {"command": " ".join(["bench/view_memory.py", *sys.argv[1:]]), "load_avg": os.getloadavg(), "runs": results}
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
