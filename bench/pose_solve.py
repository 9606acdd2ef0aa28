"""Micro-benchmark of the full-pose solves (``bridgecam.compensate.fullpose``): CPU microseconds per call.

The calls compensate makes per unit and frame (METHOD.md §4): the robust 6-DoF pose from the references, the
pose with roll and t_z held, each target's displacement under it (with the pose covariance, d_z solved or held,
or fixed at a smoothed value), and the datum's reference covariance (once per model, cached by compensate). One
unit: two references (8 equations) and a few measuring targets at 20-60 m, a camera with the Scheimpflug tilt,
with and without lens distortion, small random camera motion and 0.01 px corner noise; each call warm-started
like the service's.

    .venv/bin/python bench/pose_solve.py [--repeat 2000] [--targets 4]

CPU time of this thread (``time.thread_time``), median over 5 batches of ``--repeat`` calls (the machine is
shared, so wall time is noisier); the first call of each is made before timing (a compiled kernel is loaded then).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bridgecam.compensate import fullpose
from bridgecam.schemas.camera import CameraModel

OUT = Path(__file__).resolve().parent / "results" / "pose_solve.json"


def _camera(lens: bool) -> CameraModel:
    cam = CameraModel.from_physical(135.0, 3.45, 4096, 2160, 5.1, "right")
    if not lens:
        return cam
    dist = cam.dist.copy()
    dist[:5] = [-0.08, 0.03, 2e-4, -1e-4, -0.005]
    return CameraModel(K=cam.K, dist=dist, width_px=cam.width_px, height_px=cam.height_px)


def _unit(cam: CameraModel, n_targets: int, rng: np.random.Generator) -> dict[str, Any]:
    """A unit's reconstructed corners, one frame's corners and uncertainties, and a warm start."""
    z = np.concatenate([[20.0, 60.0], rng.uniform(25.0, 55.0, n_targets - 2)])
    centres = np.column_stack([np.linspace(-1.2, 1.6, n_targets) * z / 40.0, rng.uniform(-0.3, 0.3, n_targets), z])
    world = np.stack([centres + [-0.05, 0, 0], centres + [0.05, 0, 0]], axis=1)
    c0 = cam.project(world.reshape(-1, 3)).reshape(n_targets, 2, 2)
    P = fullpose.reconstruct_targets(cam, c0)
    R = fullpose.rotation_from_rotvec(np.deg2rad([0.01, -0.02, 0.005]))
    t = -R @ np.array([0.002, -0.001, 0.003])
    c1 = cam.project_world(P.reshape(-1, 3), R, t).reshape(n_targets, 2, 2) + rng.normal(0, 0.01, (n_targets, 2, 2))
    sig = np.full(c1.shape, 0.01)
    warm = fullpose.estimate_pose_robust(cam, P[:2], c1[:2], sig[:2])
    held = fullpose.estimate_pose(
        cam, P[:2].reshape(-1, 3), c1[:2].reshape(-1, 2), sig[:2].reshape(-1, 2), held=fullpose.HELD_COMPONENTS
    )
    return {"P": P, "c": c1, "sig": sig, "warm": warm, "held": held}


def _calls(cam: CameraModel, u: dict[str, Any]) -> dict[str, Callable[[], object]]:
    P, c, sig, warm, held = u["P"], u["c"], u["sig"], u["warm"], u["held"]
    R0, t0 = warm.R_cam_from_world, warm.t_cam_m
    pts, obs, sg = P[:2].reshape(-1, 3), c[:2].reshape(-1, 2), sig[:2].reshape(-1, 2)
    n = P.shape[0]
    dz = np.zeros(n)
    return {
        "estimate_pose_robust (6-DoF, 2 refs)": lambda: fullpose.estimate_pose_robust(
            cam, P[:2], c[:2], sig[:2], R0, t0
        ),
        "estimate_pose held (roll, t_z)": lambda: fullpose.estimate_pose(
            cam, pts, obs, sg, held.R_cam_from_world, held.t_cam_m, held=fullpose.HELD_COMPONENTS
        ),
        "estimate_pose 6-DoF, cold start": lambda: fullpose.estimate_pose(cam, pts, obs, sg),
        f"solve_target_displacement {n} targets, d_z": lambda: fullpose.solve_target_displacement(
            cam, R0, t0, P, c, sig, warm.cov, True
        ),
        f"solve_target_displacement {n} targets, no d_z": lambda: fullpose.solve_target_displacement(
            cam, R0, t0, P, c, sig, warm.cov, False
        ),
        f"solve_target_displacement {n} targets, d_z fixed": lambda: fullpose.solve_target_displacement(
            cam, R0, t0, P, c, sig, warm.cov, True, dz_fixed_m=dz, dz_var_m2=dz + 1e-8
        ),
        "reference_covariance": lambda: fullpose.reference_covariance(cam, P, sig, [0, 1], True),
    }


def _time_us(fn: Callable[[], object], repeat: int) -> float:
    fn()
    batches = []
    for _ in range(5):
        t0 = time.thread_time()
        for _ in range(repeat):
            fn()
        batches.append((time.thread_time() - t0) / repeat * 1e6)
    return statistics.median(batches)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2000)
    ap.add_argument("--targets", type=int, default=4, help="targets of the unit, the first two references")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    rng = np.random.default_rng(1)
    rows: dict[str, dict[str, float]] = {}
    for lens in (False, True):
        cam = _camera(lens)
        unit = _unit(cam, args.targets, rng)
        for name, fn in _calls(cam, unit).items():
            rows.setdefault(name, {})["lens" if lens else "tilt only"] = _time_us(fn, args.repeat)
    print(f"CPU us per call, median of 5 x {args.repeat} calls (time.thread_time)")
    print(f"{'call':<48} {'tilt only':>10} {'tilt+lens':>10}")
    for name, r in rows.items():
        print(f"{name:<48} {r['tilt only']:>10.1f} {r['lens']:>10.1f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"repeat": args.repeat, "targets": args.targets, "cpu_us_per_call": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
