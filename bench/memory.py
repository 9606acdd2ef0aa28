"""Memory of compensate over a long run: does it grow without bound, or only until its publishers' caches are full?

compensate publishes displacements, motion and events through zenoh-ext advanced publishers, each with a cache of
the last 1,024 messages (``bridgecam.common.qos``) for consumers that restart. Until a cache is full its memory
grows with every message; after that it should stay flat. The 10-minute soak of ``bench/faults.py`` ran at about
2 frames/s, so it ended before the displacements cache (one message a frame) was full, and it saw compensate
grow by ~0.7 MB a minute. This bench feeds one compensate (a real process, through a real router) thousands of
frames, several times the cache, and samples its resident memory against the frames it has handled.

The bench plays detect with the exact scene of the compensation tests (``tests/compensate_scene.py``: four
targets, two methods), paced at ``--rate-hz``, and counts the frames handled from the displacements it receives.

    .venv/bin/python bench/memory.py [--frames 6000] [--rate-hz 200]

Prints a table (frames handled, RSS) and the growth per 1,000 frames before and after the cache is full; writes
bench/results/memory.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))  # the exact synthetic scene of the compensation tests
sys.path.insert(0, str(HERE))  # faults: the same /proc reader as the fault matrix's RSS series

from compensate_scene import SLIDE, observe, pose, site, world_corners  # noqa: E402
from faults import _peak_rss_mb  # noqa: E402

from bridgecam.app.supervisor import spawn, terminate, wait_listening  # noqa: E402
from bridgecam.common.net import free_port  # noqa: E402
from bridgecam.common.qos import QOS  # noqa: E402
from bridgecam.common.runtime import Message, Service  # noqa: E402
from bridgecam.common.zconfig import zenoh_config  # noqa: E402
from bridgecam.schemas import messages as m  # noqa: E402
from bridgecam.schemas.keys import Keys  # noqa: E402

RESULTS = HERE / "results" / "memory.json"


def _slope(points: list[tuple[int, float]], lo: int, hi: int) -> float | None:
    """Least-squares growth in MB per 1,000 frames handled, over the samples with lo <= frames < hi."""
    sel = [(f, r) for f, r in points if lo <= f < hi]
    if len(sel) < 3:
        return None
    f, r = np.array(sel, dtype=float).T
    return float(np.polyfit(f / 1000.0, r, 1)[0])


def run(frames: int, rate_hz: float) -> dict[str, object]:
    cache = QOS["displacements"].cache_samples
    with tempfile.TemporaryDirectory(prefix="memory-") as tmp:
        work = Path(tmp)
        cfg = site(["A", "B"], ["P1", "P2"], also=["paper"])
        site_path = work / "site.toml"
        site_path.write_text(cfg.to_toml())
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        cli = [sys.executable, "-m", "bridgecam.common.cli"]
        with open(work / "router.log", "wb") as f:
            router = spawn([*cli, "router", "--listen", endpoint], stdout=f, stderr=subprocess.STDOUT)
        comp = None
        try:
            wait_listening(endpoint, router)
            with open(work / "compensate.log", "wb") as f:
                comp = spawn(
                    [*cli, "compensate", str(site_path), "--connect", endpoint, "--state-dir", str(work / "state")],
                    stdout=f,
                    stderr=subprocess.STDOUT,
                )
            keys = Keys(cfg.bridge, cfg.camera.id)
            conf = zenoh_config({"connect": [endpoint]}, env={})
            handled = {"seq": -1}
            lock = threading.Lock()
            samples: list[tuple[float, int, float]] = []
            with Service("detect", keys, conf, instance="bench") as det:

                def on_disp(msg: Message) -> None:
                    s = int(max(msg.batch.column("seq").to_pylist()))
                    with lock:
                        handled["seq"] = max(handled["seq"], s)

                det.subscribe("displacements", on_disp, history=False)
                worker = threading.Thread(target=det.run, daemon=True)
                worker.start()
                pub = det.publisher("corners")
                if not det.wait_for_service("compensate", 120.0):
                    raise RuntimeError("compensate did not come up")
                corners_w = world_corners(SLIDE)
                R, t = pose()
                rng = np.random.default_rng(1)
                t0 = time.monotonic()
                stop = threading.Event()

                def sample() -> None:  # every second, through the publishing and the tail
                    while True:
                        with lock:
                            done = handled["seq"] + 1
                        if (r := _peak_rss_mb(comp.pid, "VmRSS")) is not None:
                            samples.append((time.monotonic() - t0, done, r))
                        if stop.wait(1.0):
                            return

                sampler = threading.Thread(target=sample, daemon=True)
                sampler.start()
                for seq in range(frames):
                    moves = {"P1": (0.002 * np.sin(seq / 50), 0.001 * np.cos(seq / 70), 0.0)}
                    obs = observe(corners_w, R, t, seq=seq, moves_m=moves, noise_px=0.01, rng=rng)
                    pub.put(m.corners_table(obs, cfg.bridge, cfg.camera.id))
                    delay = t0 + (seq + 1) / rate_hz - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                while True:  # the tail: until every frame is handled
                    with lock:
                        done = handled["seq"] + 1
                    if done >= frames or comp.poll() is not None:
                        break
                    time.sleep(0.2)
                stop.set()
                sampler.join()
                det.stop()
                worker.join(30.0)
        finally:
            if comp is not None:
                terminate(comp, 60.0, "compensate")
            terminate(router, 30.0, "router")
    points = [(f, r) for _, f, r in samples]
    return {
        "frames": frames,
        "rate_hz": rate_hz,
        "cache_messages": cache,
        "handled": done,
        "samples": [{"t_s": round(t, 1), "frames_handled": f, "rss_mb": round(r, 2)} for t, f, r in samples],
        "growth_mb_per_1000_frames_while_filling": _slope(points, 100, cache),
        "growth_mb_per_1000_frames_after_full": _slope(points, 2 * cache, frames + 1),
        "rss_mb_at_start": points[0][1] if points else None,
        "rss_mb_when_full": next((r for f, r in points if f >= 2 * cache), None),
        "rss_mb_at_end": points[-1][1] if points else None,
        "rss_mb_max": max((r for _, r in points), default=None),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=6000)
    p.add_argument("--rate-hz", type=float, default=200.0)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args()
    res = run(args.frames, args.rate_hz)
    print(f"compensate, {res['frames']} frames at {res['rate_hz']:g} Hz, caches of {res['cache_messages']} messages")
    print(f"{'t (s)':>7} {'frames handled':>15} {'RSS (MB)':>9}")
    last = -1000
    for s in res["samples"]:  # type: ignore[union-attr]
        if s["frames_handled"] - last >= 250 or s is res["samples"][-1]:  # type: ignore[index]
            print(f"{s['t_s']:>7.1f} {s['frames_handled']:>15d} {s['rss_mb']:>9.1f}")
            last = s["frames_handled"]
    fill, after = res["growth_mb_per_1000_frames_while_filling"], res["growth_mb_per_1000_frames_after_full"]
    fmt = lambda v: "n/a" if v is None else f"{v:+.2f}"  # noqa: E731
    print(f"growth while the caches fill (frames 100..{res['cache_messages']}): {fmt(fill)} MB per 1,000 frames")
    print(f"growth once they are full (frames {2 * res['cache_messages']}..): {fmt(after)} MB per 1,000 frames")
    print(
        f"RSS MB: at start {res['rss_mb_at_start']:.1f}, at frame {2 * res['cache_messages']} {res['rss_mb_when_full']:.1f}, "
        f"at the end {res['rss_mb_at_end']:.1f}, largest {res['rss_mb_max']:.1f}"
    )
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
