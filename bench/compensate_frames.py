"""compensate's core alone: CPU ms per frame of ``Compensator.process`` on a scenario's corners, in this process.

The streaming bench (``throughput.py``) measures the whole service on busy shared cores; this isolates the
numbers' part (no Zenoh, no Arrow): the scenario's exact corners plus Gaussian noise, with the site of
``throughput.py`` (full pose, the paper's method beside it), frame after frame as the service sees them.

    .venv/bin/python bench/compensate_frames.py [--scenario three-span] [--frames 400] [--profile 25]

Prints CPU ms per frame (``time.thread_time``, the frames after the datum's, median of 3 passes over fresh
compensators); ``--profile N`` adds the N functions with the most own time under cProfile (one more pass).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import statistics
import time

import numpy as np

from bridgecam.compensate.compensator import Compensator, CompensatorSettings
from bridgecam.compensate.posekernel import warm_up
from bridgecam.schemas.site import parse_site
from bridgecam.schemas.types import FrameObservations, TargetObservation, TargetStatus
from bridgecam.sim.scenarios import get_scenario, scene_site_config


def _frames(scenario: str, n: int, noise_px: float, seed: int) -> tuple[object, list[FrameObservations]]:
    scene = get_scenario(scenario, n_frames=n)
    site = scene_site_config(scene, bridge="bench", method="full_pose")
    data = site.model_dump(mode="json", exclude_none=True)
    data["compensation"]["also_compute"] = ["paper"]
    site = parse_site(data)
    corners = scene.corners_series_px(list(range(n)))
    rng = np.random.default_rng(seed)
    sig = np.full((2, 2), noise_px)
    frames = []
    for i in range(n):
        targets = {
            tid: TargetObservation(
                tid, TargetStatus.OK, corners_xy_px=c[i] + rng.normal(0, noise_px, (2, 2)), sigma_xy_px=sig
            )
            for tid, c in corners.items()
        }
        frames.append(FrameObservations(seq=i, t_capture_ns=int(scene.t_ns(i)), targets=targets))
    return site, frames


def _pass(site: object, frames: list[FrameObservations]) -> tuple[float, int]:
    comp = Compensator(CompensatorSettings.from_site(site))
    t0 = None
    done = 0
    records = 0
    for obs in frames:
        res = comp.process(obs)
        if t0 is None and any(np.isfinite(d.dx_mm) for d in res.displacements if d.method == "full_pose"):
            t0 = time.thread_time()  # the datum is in: every later frame is a measured one
            continue
        if t0 is not None:
            done += 1
            records += len(res.displacements)
    assert t0 is not None and done > 0, "no frame was compensated"
    return (time.thread_time() - t0) / done * 1e3, records // done


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="three-span")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--noise-px", type=float, default=0.02)
    ap.add_argument("--profile", type=int, default=0, metavar="N")
    args = ap.parse_args()
    warm_up()
    site, frames = _frames(args.scenario, args.frames, args.noise_px, 7)
    runs = [_pass(site, frames) for _ in range(3)]
    ms = statistics.median(r[0] for r in runs)
    n_targets = len(frames[0].targets)
    print(f"{args.scenario}: {n_targets} targets, {args.frames} frames, corner noise {args.noise_px} px")
    print(f"Compensator.process CPU ms/frame: {ms:.3f} (passes {', '.join(f'{r[0]:.3f}' for r in runs)}), "
          f"{runs[0][1]} records/frame")  # fmt: skip
    if args.profile:
        prof = cProfile.Profile()
        prof.enable()
        _pass(site, frames)
        prof.disable()
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(args.profile)
        print(out.getvalue())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
