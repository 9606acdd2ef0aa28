"""The accuracy benchmark (METHOD.md §6): corner localisation, compensation model error, end to end.

Run:  .venv/bin/python bench/accuracy.py [--quick] [--only corners,compensation,e2e] [--workers 2]

Prints tables with PASS/FAIL against the requirements and writes bench/results/accuracy.json. Work is split into
independent tasks (one per corner part, compensation scenario and end-to-end run) spread over a process pool
(``--workers``, default 2), longest first; each worker is single-threaded (NUMBA_NUM_THREADS=1, cv2 one thread).

1. Corner localisation: bench/corners.py's (a) reference condition (bridgecam vs cornerSubPix, chess-corners,
   pyidi LK) and (b) noise/blur/contrast sweep, each with the Cramér-Rao bound beside. This is a refiner
   micro-benchmark: its guesses are truth +- 1 px. Part 3 uses the tracker's own guesses.
2. Compensation model error: bench/compensation.py with exact corners (no noise, no rendering), the site's default
   [compensation]. Requirements: paper <= 0.1 % and full pose <= 0.01 % of the uncorrected error (radial RMSE
   ratio) on the slide-table, outdoor, bridge-model and clear two-reference scenarios; full pose max |error| <=
   0.01 mm on roll, z-motion, out-of-plane and out-of-plane-roll (where the paper's method fails). The two
   out-of-plane rows are fed every frame of their run (the d_z Kalman filter must be fed every frame to be judged
   as `bridgecam process` runs it), the others frames spread over their run.
3. End to end (bridgecam.app.evaluate: render -> Tracker -> Compensator, the code path of `bridgecam process`),
   frames subsampled evenly over each run, frame 0 (the datum) first, except the runs beyond the paper's model
   (roll, z-motion, out-of-plane, out-of-plane-roll: every frame, since the d_z Kalman filter must be fed every
   frame to be judged as `bridgecam process` runs it; a few minutes); ``lens-distortion`` renders through a lens
   (about 8 px of distortion at the image edge) and its site config carries the full calibration. Site configs carry only what an installer
   knows (sim.scenarios.installer_site_config: approximate positions off by up to +-30 px, seeded; no search
   regions); the tracker acquires the plates and guesses every corner itself. Primary method = the site default
   (full_pose, model selection auto) with also_compute paper and none; beside it the floors it does not define:
   the paper's method on the same detector corners and on the exact corners (truth projection). Coverage (share of
   frames with a finite value) beside every RMSE. Requirements: default <= 1.05 x the paper's RMSE on the same
   corners (pooled over the measuring targets, x and y) on every run; coverage >= 99 % for every measuring target
   (every scene keeps its plates visible); out-of-plane runs <= 0.05 mm per target and axis; reduction >= 97 %
   on the outdoor runs without haze; <= 0.01 mm change for the configured tilt off by +-0.2 deg. The outdoor
   uncorrected RMSE against the paper's "without" column is the scenes' calibration (their motion is sized to
   it), printed as such.

Exit status 1 when any check fails. Default frame counts keep the whole bench to ~10 minutes on 2 busy cores;
``--long`` runs 4x the frames.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import json
import logging
import math
import multiprocessing as mp
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH.parent))
sys.path.insert(0, str(BENCH))

import compensation as comp_bench  # noqa: E402
import corners as corners_bench  # noqa: E402

from bridgecam.app.evaluate import (  # noqa: E402
    evaluate_scene,
    recompensate,
    subsample,
    with_methods,
    with_tilt,
)
from bridgecam.schemas.types import FrameResult  # noqa: E402
from bridgecam.sim.scenarios import (  # noqa: E402
    PAPER_CORRECTED_RMSE_MM,
    PAPER_UNCORRECTED_RMSE_MM,
    get_scenario,
    installer_site_config,
    uncorrected_rmse_mm,
)

log = logging.getLogger("bench.accuracy")
OUT = BENCH / "results" / "accuracy.json"

OUTDOOR = [f"outdoor-{d}-{L}" for d, L in PAPER_UNCORRECTED_RMSE_MM]
SLIDE = ["slide-x", "slide-y", "slide-rot-y", "slide-rot-x"]
BRIDGE = ["bridge-model"]
CLEAR = ["clear-two-ref"]  # issue 8's clear outdoor two-reference site
LENS = ["lens-distortion"]  # outdoor-50-40 through a lens with distortion, the full calibration in the site config
BEYOND = ["roll", "z-motion", "out-of-plane", "out-of-plane-roll"]  # outside the paper's model
OUT_OF_PLANE = ["out-of-plane", "out-of-plane-roll"]
COMP_RATIO_ROWS = SLIDE + OUTDOOR + BRIDGE + CLEAR
COMP_ABS_ROWS = BEYOND
E2E_ROWS = SLIDE + OUTDOOR + BRIDGE + CLEAR + LENS + BEYOND
METHODS = ("full_pose", "paper")  # compensated methods; "none" gives the uncorrected error
PRIMARY = "full_pose"

PAPER_RATIO_LIMIT = 1e-3  # paper: corrected <= 0.1 % of the uncorrected error (exact corners)
FULL_RATIO_LIMIT = 1e-4  # full pose: <= 0.01 %
FULL_ABS_LIMIT_MM = 0.01  # full pose on roll / z-motion / out-of-plane
UNCORR_TOL = 0.20  # uncorrected RMSE within +-20 % of the paper's "without"
REDUCTION_MIN = 0.97
PAPER_FACTOR = 1.05  # default method: corrected RMSE <= 1.05 x the paper's on the same corners (x and y)
COVERAGE_MIN = 0.99  # share of frames with a finite value, wherever the scene keeps the plates visible
OOP_LIMIT_MM = 0.05  # out-of-plane scenes, default site config: corrected RMSE per target and axis
TILT_DELTA_DEG = 0.2
ALL_FRAMES = 1_000_000  # a frame count past every run's length: subsample() then gives every frame
TILT_LIMIT_MM = 0.01
PAPER_SLIDE_TEXT = "max <= 0.01"  # METHOD.md §5.1: largest error after compensation
PAPER_BRIDGE_RMSE_MM = (0.16, 0.11)  # METHOD.md §5.3, against laser vibrometers (hot-air turbulence)


# ------------------------------------------------------------------------------------------------- tasks
@dataclass(frozen=True)
class Task:
    """One unit of work for the pool: ``kind`` selects the runner, ``cost_s`` orders the queue (longest first)."""

    kind: str
    key: str
    params: dict[str, Any] = field(default_factory=dict)
    cost_s: float = 1.0


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("bridgecam").setLevel(logging.WARNING)


def _run_task(task: Task) -> tuple[str, str, dict[str, Any], float]:
    t0 = time.perf_counter()
    runners: dict[str, Callable[..., dict[str, Any]]] = {
        "corners_a": _corners_a,
        "corners_b": _corners_b,
        "comp": _comp,
        "e2e": _e2e,
    }
    out = runners[task.kind](**task.params)
    return task.kind, task.key, out, time.perf_counter() - t0


def _corners_a(seed: int, n_seq: int, n_frames: int) -> dict[str, Any]:
    return corners_bench.part_a(np.random.default_rng(seed), n_seq, n_frames)


def _corners_b(seed: int, n_seq: int, n_frames: int) -> dict[str, Any]:
    return corners_bench.part_b(np.random.default_rng(seed), n_seq, n_frames)


def _comp(name: str, frames: int, out_of_plane: bool | str | None, window_s: float | None) -> dict[str, Any]:
    r = comp_bench.sim_scenario(name, frames, spread=True, out_of_plane=out_of_plane, out_of_plane_window_s=window_s)
    r["out_of_plane"] = out_of_plane
    r["out_of_plane_window_s"] = window_s
    return r


def _values(results: list[FrameResult]) -> dict[tuple[int, str, str], tuple[float, float]]:
    """(seq, target, method) -> corrected (dx, dy) mm of the measuring targets."""
    return {
        (d.seq, d.target_id, d.method): (d.dx_mm, d.dy_mm)
        for r in results
        for d in r.displacements
        if d.role == "measuring"
    }


def _max_diff(
    a: dict[tuple[int, str, str], tuple[float, float]], b: dict[tuple[int, str, str], tuple[float, float]], method: str
) -> tuple[float, int]:
    """Largest |a - b| (mm, x or y) over the records of ``method``, and how many records differ in NaN-ness."""
    worst, mismatch = 0.0, 0
    for k, va in a.items():
        if k[2] != method:
            continue
        vb = b.get(k, (math.nan, math.nan))
        for x, y in zip(va, vb):
            if math.isfinite(x) and math.isfinite(y):
                worst = max(worst, abs(x - y))
            elif math.isfinite(x) != math.isfinite(y):
                mismatch += 1
    return worst, mismatch


def _stats(err: dict[str, list[tuple[float, float]]], n_eval: int) -> dict[str, Any]:
    """Per target and pooled: RMSE x/y (finite records only) and coverage (finite share of ``n_eval`` frames)."""
    out: dict[str, Any] = {"per_target": {}}
    pool: list[tuple[float, float]] = []
    n_fin = 0
    for tid in sorted(err):
        e = np.array(err[tid], dtype=np.float64).reshape(-1, 2)
        fin = e[np.all(np.isfinite(e), axis=1)]
        pool += fin.tolist()
        n_fin += len(fin)
        rm = np.sqrt(np.mean(fin**2, axis=0)) if len(fin) else np.full(2, np.nan)
        out["per_target"][tid] = {
            "rmse_x_mm": float(rm[0]),
            "rmse_y_mm": float(rm[1]),
            "max_abs_mm": float(np.abs(fin).max()) if len(fin) else math.nan,
            "coverage": len(fin) / n_eval if n_eval else math.nan,
            "n_finite": len(fin),
        }
    pa = np.array(pool).reshape(-1, 2)
    rm = np.sqrt(np.mean(pa**2, axis=0)) if len(pa) else np.full(2, np.nan)
    out.update(
        rmse_x_mm=float(rm[0]),
        rmse_y_mm=float(rm[1]),
        max_abs_mm=float(np.abs(pa).max()) if len(pa) else math.nan,
        coverage=n_fin / (n_eval * max(len(err), 1)) if n_eval else math.nan,
    )
    return out


def _errors_by_target(
    results: list[FrameResult], scene: Any, skip: int, method: str, raw: bool = False
) -> dict[str, list[tuple[float, float]]]:
    """target -> (error x, error y) mm per frame of ``method`` (NaN kept), frame ``skip`` (the datum) left out."""
    out: dict[str, list[tuple[float, float]]] = {}
    for r in results:
        if r.seq == skip:
            continue
        truth = scene.truth(r.seq).displacement_mm
        for d in r.displacements:
            if d.role != "measuring" or d.method != method:
                continue
            vx, vy = (d.raw_dx_mm, d.raw_dy_mm) if raw else (d.dx_mm, d.dy_mm)
            out.setdefault(d.target_id, []).append(
                (vx - float(truth[d.target_id][0]), vy - float(truth[d.target_id][1]))
            )
    return out


def _flag_share(results: list[FrameResult], skip: int, method: str) -> dict[str, float]:
    """Share of the measuring targets' finite records of ``method`` with each model bit (what auto estimated)."""
    from bridgecam.schemas.types import DispFlag

    bits = {"roll": DispFlag.ROLL_ESTIMATED, "t_z": DispFlag.TZ_ESTIMATED, "d_z": DispFlag.DZ_ESTIMATED}
    n = 0
    cnt = dict.fromkeys(bits, 0)
    for r in results:
        if r.seq == skip:
            continue
        for d in r.displacements:
            if d.role == "measuring" and d.method == method and math.isfinite(d.dx_mm):
                n += 1
                for k, b in bits.items():
                    cnt[k] += int(bool(d.flags & b))
    return {k: v / n if n else math.nan for k, v in cnt.items()}


def _exact_results(scene: Any, site: Any, frames: list[int]) -> list[FrameResult]:
    """The paper's method (and none) on the exact corners of ``frames`` (no detector noise): the exact floor."""
    from bridgecam.app.evaluate import with_methods as _wm
    from bridgecam.compensate.compensator import Compensator
    from bridgecam.schemas.types import FrameObservations, TargetObservation, TargetStatus

    comp = Compensator(_wm(site, "paper", ["none"]))
    corners = scene.corners_series_px(frames)
    out = []
    for j, i in enumerate(frames):
        targets = {t: TargetObservation(t, TargetStatus.OK, c[j], np.full((2, 2), 1e-3)) for t, c in corners.items()}
        out.append(comp.process(FrameObservations(i, scene.t_ns(i), targets)))
    return out


def _e2e(name: str, overrides: dict[str, Any], count: int, tilt: bool, site_seed: int) -> dict[str, Any]:
    """One end-to-end run (module docstring): the installer's site config, the tracker's own guesses, the default
    method beside the paper's on the same (detector) corners and on the exact corners; with ``tilt`` also the
    +-0.2 deg re-compensation."""
    scene = get_scenario(name, **overrides)
    site = with_methods(installer_site_config(scene, seed=site_seed), PRIMARY, ["paper", "none"])
    frames = subsample(scene.n_frames, count)
    t0 = time.perf_counter()
    r = evaluate_scene(scene, site, frames, roi=True, keep_observations=True)
    eval_s = time.perf_counter() - t0
    ref = frames[0]
    n_eval = len(frames) - 1
    exact = _exact_results(scene, site, frames)
    methods = {m: _stats(_errors_by_target(r.results, scene, ref, m), n_eval) for m in ("none",) + METHODS}
    methods["paper_exact"] = _stats(_errors_by_target(exact, scene, ref, "paper"), n_eval)
    methods["none_exact"] = _stats(_errors_by_target(exact, scene, ref, "none"), n_eval)
    if name in BEYOND:  # the full pose's per-frame information limit on the same corners (everything estimated)
        six = with_methods(site, PRIMARY, [], weak_components="estimate", out_of_plane=True, out_of_plane_window_s=0.0)
        again = recompensate(r.observations, six, scene).results
        methods["six_dof_per_frame"] = _stats(_errors_by_target(again, scene, ref, PRIMARY), n_eval)
    for m in METHODS:
        for ax in ("x", "y"):
            u = methods["none"][f"rmse_{ax}_mm"]
            methods[m][f"reduction_{ax}"] = 1.0 - methods[m][f"rmse_{ax}_mm"] / u if u > 0 else math.nan
    # corner error of the tracker's observations against the exact truth (what the floors differ by)
    cerr = [
        o.targets[t].corners_xy_px - scene.truth(o.seq).corners_xy_px[t]
        for o in r.observations
        for t in o.targets
        if o.targets[t].usable
    ]
    ce = np.array(cerr).reshape(-1, 2) if cerr else np.full((1, 2), np.nan)
    out: dict[str, Any] = {
        "scenario": name,
        "overrides": overrides,
        "site": "installer_site_config: approx positions +-30 px (seeded), no search regions",
        "site_seed": site_seed,
        "scenario_n_frames": scene.n_frames,
        "fps": scene.fps,
        "n_eval_frames": len(frames),
        "frame_indices": frames,
        "frame_spacing_s": (frames[-1] - frames[0]) / max(len(frames) - 1, 1) / scene.fps,
        "eval_s": eval_s,
        "s_per_frame": eval_s / len(frames),
        "lost_frames": r.lost_frames,
        "corner_rms_px": [float(v) for v in np.sqrt(np.nanmean(ce**2, axis=0))],
        "corner_bias_px": [float(v) for v in np.nanmean(ce, axis=0)],
        "methods": methods,
        "model_bits": _flag_share(r.results, ref, PRIMARY),
        "exact_uncorrected_rmse_mm_eval_frames": list(uncorrected_rmse_mm(scene, frames[1:])),
    }
    if name in OUTDOOR:  # the scene's calibration is over all its frames
        out["exact_uncorrected_rmse_mm_all_frames"] = list(uncorrected_rmse_mm(scene))
    if tilt:
        base = _values(r.results)
        alpha = site.camera.tilt_deg
        again = _values(recompensate(r.observations, site, scene).results)
        out["tilt"] = {"alpha_deg": alpha, "recompute_max_diff_mm": max(_max_diff(base, again, m)[0] for m in METHODS)}
        for dd in (-TILT_DELTA_DEG, TILT_DELTA_DEG):
            other = _values(recompensate(r.observations, with_tilt(site, alpha + dd), scene).results)
            out["tilt"][f"{dd:+.1f}"] = {
                m: dict(zip(("max_diff_mm", "nan_mismatch"), _max_diff(base, other, m))) for m in METHODS
            }
    return out


# ------------------------------------------------------------------------------------------------- plan
@dataclass
class Plan:
    quick: bool
    corners_a: tuple[int, int]
    corners_b: tuple[int, int]
    comp_frames: int
    frames: dict[str, int]  # group -> frames per run
    seed: int
    haze: bool = True


GROUPS = ("outdoor", "slide", "bridge", "clear", "beyond")


def make_plan(args: argparse.Namespace) -> Plan:
    if args.quick:
        plan = Plan(True, (6, 4), (3, 3), 40, dict.fromkeys(GROUPS, 8), args.seed)
    else:
        f = {"outdoor": 16, "slide": 12, "bridge": 16, "clear": 60, "beyond": ALL_FRAMES}
        plan = Plan(False, (24, 6), (10, 4), 200, f, args.seed)
    if args.long:
        plan.frames = {g: min(4 * v, ALL_FRAMES) for g, v in plan.frames.items()}
        plan.comp_frames *= 3
    for g in GROUPS:
        v = getattr(args, f"frames_{g}")
        if v is not None:
            plan.frames[g] = v
    plan.haze = not args.no_haze
    return plan


def _group(name: str) -> str:
    if name.startswith("slide"):
        return "slide"
    if name.startswith("bridge"):
        return "bridge"
    if name in CLEAR:
        return "clear"
    if name in BEYOND:
        return "beyond"
    return "outdoor"


def make_tasks(plan: Plan, parts: set[str], s_per_frame: float) -> list[Task]:
    tasks: list[Task] = []
    if "corners" in parts:
        n, f = plan.corners_a
        tasks.append(Task("corners_a", "a", {"seed": plan.seed, "n_seq": n, "n_frames": f}, 0.2 * n * f))
        n, f = plan.corners_b
        tasks.append(Task("corners_b", "b", {"seed": plan.seed + 1, "n_seq": n, "n_frames": f}, 1.5 * n * f))
    if "compensation" in parts:
        for name in COMP_RATIO_ROWS + COMP_ABS_ROWS:
            # the site's default [compensation] (out_of_plane = "auto"): what a user gets; the out-of-plane rows on
            # every frame (the d_z filter is fed every frame), unless --quick
            n = ALL_FRAMES if name in OUT_OF_PLANE and not plan.quick else plan.comp_frames
            params = {"name": name, "frames": n, "out_of_plane": None, "window_s": None}
            tasks.append(Task("comp", name, params, 0.02 * min(n, 2000)))
    if "e2e" in parts:
        names = E2E_ROWS + ([f"{n}-haze" for n in OUTDOOR] if plan.haze else [])
        for k, name in enumerate(names):
            n = plan.frames[_group(name)]
            c = min(n, 2000) * s_per_frame * (1.3 if name.startswith("slide") else 1.0)
            tilt = name in SLIDE + OUTDOOR + BRIDGE + CLEAR
            params = {"name": name, "overrides": {}, "count": n, "tilt": tilt, "site_seed": plan.seed + k}
            tasks.append(Task("e2e", name, params, c))
    return sorted(tasks, key=lambda t: -t.cost_s)


def run_tasks(tasks: list[Task], workers: int) -> dict[str, dict[str, Any]]:
    done: dict[str, dict[str, Any]] = {"corners": {}, "comp": {}, "e2e": {}, "task_wall_s": {}}
    t0 = time.perf_counter()

    def record(kind: str, key: str, out: dict[str, Any], wall: float, k: int) -> None:
        part = "corners" if kind.startswith("corners") else kind
        done[part][key] = out
        done["task_wall_s"][f"{kind}:{key}"] = wall
        log.info("[%2d/%d] %-10s %-24s %6.1f s (t = %5.0f s)", k, len(tasks), kind, key, wall, time.perf_counter() - t0)

    if workers <= 1:
        _worker_init()
        for k, t in enumerate(tasks, 1):
            record(*_run_task(t), k)
        return done
    ctx = mp.get_context("fork")
    with ctx.Pool(workers, initializer=_worker_init) as pool:
        for k, res in enumerate(pool.imap_unordered(_run_task, tasks, chunksize=1), 1):
            record(*res, k)
    return done


# ------------------------------------------------------------------------------------------------- checks
Check = dict[str, Any]


def report_speed(c: dict[str, Any], checks: list[Check]) -> list[str]:
    """Detection speed, one thread: frames/s of Tracker.process for 10 targets, us per corner beside the peers."""
    lines = [
        f"\n(c) speed, one thread (NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS')}, cv2 1 thread), "
        f"{c['n_corners']} corners per frame, bridgecam window R = {c['R']}"
    ]
    for k in (
        "bridgecam_warm_us_per_corner",
        "bridgecam_cold_us_per_corner",
        "bridgecam_warm_lk_window_us_per_corner",
        "tracker_us_per_corner_all_in",
        "cornerSubPix11_us_per_corner",
        "chess_corners_us_per_corner",
        "pyidi_lk_us_per_corner",
    ):
        lines.append(f"    {k:40s} {c[k]:9.1f} us")
    fps = c["tracker_fps_10_targets"]
    ok_fps = fps >= 180 and c["tracker_all_ok"]
    lines.append(f"    Tracker.process, 10 targets (20 corners): {fps:.0f} frames/s (>= 180) {_pf(ok_fps)}")
    checks.append(_check("speed", "Tracker.process 10 targets frames/s", fps, ">= 180", ok_fps))
    ours, lk = c["bridgecam_warm_lk_window_us_per_corner"], c["pyidi_lk_us_per_corner"]
    ok_lk = ours < lk
    lines.append(
        f"    bridgecam vs pyidi LK at the same {c['lk_window']} window: {ours:.1f} vs {lk:.1f} us per point and "
        f"frame {_pf(ok_lk)}"
    )
    checks.append(
        _check("speed", f"bridgecam us/corner at pyidi's {c['lk_window']} window", ours, f"< {lk:.1f}", ok_lk)
    )
    return lines


def _check(part: str, name: str, value: float, limit: str, ok: bool) -> Check:
    return {"part": part, "name": name, "value": value, "limit": limit, "pass": bool(ok)}


def _pf(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def _f(v: float, nd: int = 3) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


def _xy(x: float, y: float, nd: int = 3) -> str:
    return f"{_f(x, nd)}/{_f(y, nd)}"


def _pct(v: float, nd: int = 1) -> str:
    return "-" if not math.isfinite(v) else f"{100 * v:.{nd}f}"


def _radial(r: dict[str, Any]) -> float:
    return math.hypot(r["rmse_x_mm"], r["rmse_y_mm"])


def report_corners(res: dict[str, Any]) -> list[str]:
    lines = ["\n=== 1. Corner localisation (bench/corners.py parts a and b; error vs exact truth, CRB beside) ==="]
    if "a" in res:
        lines.append(corners_bench.format_part_a(res["a"]))
    if "b" in res:
        lines.append(corners_bench.format_part_b(res["b"]))
    return lines


def report_compensation(res: dict[str, Any], checks: list[Check]) -> list[str]:
    pairs = sorted({(r["scenario_n_frames"], r["n_frames"]) for r in res.values()})
    counts = [f"{n} of {total}" for total, n in pairs]
    every = [n for n in OUT_OF_PLANE if n in res and res[n]["n_frames"] == res[n]["scenario_n_frames"]]
    lines = [
        "\n=== 2. Compensation model error (exact corners, reported sigma 1e-3 px; bench/compensation.py) ===",
        f"Frames spread evenly over each whole run, frame 0 first ({', '.join(counts)}); "
        f"every frame for {', '.join(every) or 'none'} (the default's d_z filter is fed every frame, as "
        "`bridgecam process` runs it). RMSE mm x/y of the "
        "measuring targets vs truth; ratio = corrected radial RMSE / uncorrected radial RMSE.",
        "'6-DoF' = the full pose's own model (roll, t_z and d_z estimated on every frame): its model error. "
        "'default' = the site's default (model selection auto): it holds what 1e-3 px corners do not show beyond "
        "their noise, so its error is the held quantities' (below that noise) rather than 0.",
        f"Limits: paper <= {PAPER_RATIO_LIMIT:.1%}, 6-DoF <= {FULL_RATIO_LIMIT:.2%} of uncorrected; "
        f"{', '.join(COMP_ABS_ROWS)} (the paper's model fails): 6-DoF and default max |err| <= {FULL_ABS_LIMIT_MM} mm. "
        "nan = records without a finite value (default/paper).",
        f"{'scenario':17s} {'none x/y':>13s} | {'paper x/y':>15s} {'max':>7s} {'ratio %':>8s} {'':4s} | "
        f"{'6-DoF x/y':>17s} {'max':>8s} {'ratio %':>8s} {'':4s} | {'default x/y':>15s} {'max':>7s} "
        f"{'ratio %':>8s} {'':4s} nan",
    ]
    for name in COMP_RATIO_ROWS + COMP_ABS_ROWS:
        if name not in res:
            continue
        r = res[name]
        six, dflt = r["full_pose_6dof"], r["full_pose"]
        u = _radial(r["none"])
        pr, sr, dr = _radial(r["paper"]) / u, _radial(six) / u, _radial(dflt) / u
        if name in COMP_RATIO_ROWS:
            okp, oks = pr <= PAPER_RATIO_LIMIT, sr <= FULL_RATIO_LIMIT
            checks.append(_check("compensation", f"{name} paper ratio", pr, f"<= {PAPER_RATIO_LIMIT}", okp))
            checks.append(_check("compensation", f"{name} 6-DoF ratio", sr, f"<= {FULL_RATIO_LIMIT}", oks))
            pp, ps, pd = _pf(okp), _pf(oks), ""
        else:
            oks = six["max_mm"] <= FULL_ABS_LIMIT_MM
            okd = dflt["max_mm"] <= FULL_ABS_LIMIT_MM
            checks.append(
                _check("compensation", f"{name} 6-DoF max abs mm", six["max_mm"], f"<= {FULL_ABS_LIMIT_MM}", oks)
            )
            checks.append(
                _check("compensation", f"{name} default max abs mm", dflt["max_mm"], f"<= {FULL_ABS_LIMIT_MM}", okd)
            )
            pp, ps, pd = "", _pf(oks), _pf(okd)
        lines.append(
            f"{name:17s} {_xy(r['none']['rmse_x_mm'], r['none']['rmse_y_mm'], 3):>13s} | "
            f"{_xy(r['paper']['rmse_x_mm'], r['paper']['rmse_y_mm'], 5):>15s} {_f(r['paper']['max_mm'], 4):>7s} "
            f"{_pct(pr, 4):>8s} {pp:4s} | {_xy(six['rmse_x_mm'], six['rmse_y_mm'], 6):>17s} "
            f"{_f(six['max_mm'], 6):>8s} {_pct(sr, 5):>8s} {ps:4s} | "
            f"{_xy(dflt['rmse_x_mm'], dflt['rmse_y_mm'], 5):>15s} {_f(dflt['max_mm'], 4):>7s} {_pct(dr, 4):>8s} "
            f"{pd:4s} {dflt['n_nan']}/{r['paper']['n_nan']}"
        )
    return lines


def _frames_note(runs: dict[str, Any], names: list[str]) -> str:
    r = [runs[n] for n in names if n in runs]
    if not r:
        return ""
    a = r[0]
    step = (a["frame_indices"][-1] - a["frame_indices"][0]) / max(a["n_eval_frames"] - 1, 1)
    return (
        f"{a['n_eval_frames']} of {a['scenario_n_frames']} frames per run ({a['fps']:g} fps), every ~{step:.0f}th "
        f"frame, {a['frame_spacing_s']:.2f} s apart"
    )


def _cov(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{100 * v:.0f}"


def report_e2e(runs: dict[str, Any], checks: list[Check]) -> list[str]:
    lines = ["\n=== 3. End to end: rendered frames -> Tracker -> Compensator (bridgecam.app.evaluate), RMSE mm x/y ==="]
    lines.append(
        "Site configs carry only what an installer knows (installer_site_config: approximate positions off by up to "
        "+-30 px, seeded; no search regions); the tracker acquires every plate itself and its own corners are the "
        "guesses of the next frame (the code path of `bridgecam process`). Frame 0 is the datum; errors and coverage "
        "over frames 1..N-1."
    )
    lines.append(
        "'default' = the site's default method (full_pose, weak_components = auto, out_of_plane = auto); "
        "floors that it does not define: 'pm det' = the paper's method on the same detector corners, 'pm exact' = "
        "the paper's method on the exact corners (truth projection, no detector noise). cov = share of frames "
        "with a finite value, %."
    )
    groups = (("outdoor", OUTDOOR), ("slide", SLIDE), ("bridge", BRIDGE), ("clear", CLEAR), ("lens", LENS))
    for g, names in (*groups, ("beyond", BEYOND)):
        note = _frames_note(runs, names)
        if note:
            lines.append(f"Frames, {g}: {note}.")
    # ---- per target table
    lines.append(
        f"\n(3a) Per target: default beside the paper's floors; ratio = default / pm det (limit {PAPER_FACTOR} "
        f"pooled over the measuring targets, x and y); coverage >= {COVERAGE_MIN:.0%}"
    )
    hdr = (
        f"{'run':19s} {'target':6s} | {'default x/y':>13s} {'cov':>4s} | {'pm det x/y':>13s} {'cov':>4s} | "
        f"{'pm exact x/y':>13s} | {'ratio x/y':>11s} | {'without x/y':>13s}"
    )
    lines.append(hdr)
    names = [n for n in E2E_ROWS + [f"{n}-haze" for n in OUTDOOR] if n in runs]
    for name in names:
        m = runs[name]["methods"]
        d, p, e, u = m[PRIMARY], m["paper"], m["paper_exact"], m["none"]
        for tid in list(d["per_target"]) + ["all"]:
            if tid == "all":
                dt, pt, et, ut = d, p, e, u
            else:
                dt, pt = d["per_target"][tid], p["per_target"].get(tid, {})
                et, ut = e["per_target"].get(tid, {}), u["per_target"].get(tid, {})
            rx = dt["rmse_x_mm"] / pt.get("rmse_x_mm", math.nan) if pt else math.nan
            ry = dt["rmse_y_mm"] / pt.get("rmse_y_mm", math.nan) if pt else math.nan
            lines.append(
                f"{name if tid in ('all', next(iter(d['per_target']))) else '':19s} {tid:6s} | "
                f"{_xy(dt['rmse_x_mm'], dt['rmse_y_mm'], 4):>13s} {_cov(dt['coverage']):>4s} | "
                f"{_xy(pt.get('rmse_x_mm', math.nan), pt.get('rmse_y_mm', math.nan), 4):>13s} "
                f"{_cov(pt.get('coverage', math.nan)):>4s} | "
                f"{_xy(et.get('rmse_x_mm', math.nan), et.get('rmse_y_mm', math.nan), 4):>13s} | "
                f"{_xy(rx, ry, 2):>11s} | {_xy(ut.get('rmse_x_mm', math.nan), ut.get('rmse_y_mm', math.nan), 3):>13s}"
            )
        six = m.get("six_dof_per_frame")
        if six is not None:
            per = " ".join(f"{tid} {_xy(v['rmse_x_mm'], v['rmse_y_mm'], 4)}" for tid, v in six["per_target"].items())
            lines.append(
                f"{'':19s} {'':6s}   6-DoF + d_z per frame on the same corners (the information limit): {per}; "
                f"all {_xy(six['rmse_x_mm'], six['rmse_y_mm'], 4)}"
            )
        bits = runs[name]["model_bits"]
        cr = runs[name]["corner_rms_px"]
        lines.append(
            f"{'':19s} {'':6s}   corners vs truth {cr[0]:.4f}/{cr[1]:.4f} px rms; default estimated roll "
            f"{_pct(bits['roll'], 0)} %, t_z {_pct(bits['t_z'], 0)} %, d_z {_pct(bits['d_z'], 0)} % of records; "
            f"lost {sum(runs[name]['lost_frames'].values())}"
        )
    # ---- checks
    lines.append(
        f"\n(3b) Requirements: default <= {PAPER_FACTOR} x pm det (pooled, x and y) on every run; coverage >= "
        f"{COVERAGE_MIN:.0%} for every measuring target of default and pm det (every scene keeps the plates "
        f"visible); out-of-plane runs: default <= {OOP_LIMIT_MM} mm per target and axis; outdoor without haze: "
        f"reduction >= {REDUCTION_MIN:.0%} (x and y)"
    )
    lines.append(
        f"{'run':19s} {'default/pm x/y':>15s} {'':4s} | {'min cov d/pm':>12s} {'':4s} | {'oop max':>8s} {'':4s} | "
        f"{'red. x/y %':>11s} {'':4s}"
    )
    for name in names:
        m = runs[name]["methods"]
        d, p = m[PRIMARY], m["paper"]
        q = (d["rmse_x_mm"] / p["rmse_x_mm"], d["rmse_y_mm"] / p["rmse_y_mm"])
        okq = all(v <= PAPER_FACTOR for v in q)
        checks.append(_check("e2e", f"{name} default / paper (max of x, y)", max(q), f"<= {PAPER_FACTOR}", okq))
        covs = [t["coverage"] for mm in (d, p) for t in mm["per_target"].values()]
        cmin_d = min(t["coverage"] for t in d["per_target"].values())
        cmin_p = min(t["coverage"] for t in p["per_target"].values())
        okc = min(covs) >= COVERAGE_MIN
        checks.append(
            _check("e2e", f"{name} coverage (min over targets, methods)", min(covs), f">= {COVERAGE_MIN}", okc)
        )
        cells = [f"{name:19s} {_xy(*q, 2):>15s} {_pf(okq):4s} | {_cov(cmin_d):>5s}/{_cov(cmin_p):<6s} {_pf(okc):4s} |"]
        if name in OUT_OF_PLANE:
            worst = max(max(t["rmse_x_mm"], t["rmse_y_mm"]) for t in d["per_target"].values())
            oko = worst <= OOP_LIMIT_MM
            checks.append(
                _check("e2e", f"{name} default max RMSE per target/axis mm", worst, f"<= {OOP_LIMIT_MM}", oko)
            )
            cells.append(f"{_f(worst, 4):>8s} {_pf(oko):4s} |")
        else:
            cells.append(f"{'':8s} {'':4s} |")
        if name in OUTDOOR:
            red = min(d["reduction_x"], d["reduction_y"])
            okr = red >= REDUCTION_MIN
            checks.append(_check("e2e", f"{name} default reduction (min of x, y)", red, f">= {REDUCTION_MIN}", okr))
            cells.append(f"{_pct(d['reduction_x'])}/{_pct(d['reduction_y']):>5s} {_pf(okr):4s}")
        lines.append(" ".join(cells).rstrip(" |"))
    # ---- the scene's calibration
    outd = [n for n in OUTDOOR if n in runs]
    if outd:
        lines.append(
            "\n(3c) Scene calibration, not a result: the outdoor scenes' camera motion is sized so that the "
            "uncorrected RMSE from the exact projection over all its frames matches the paper's 'without' column "
            f"(METHOD.md §5.2, Table 1; checked within +-{UNCORR_TOL:.0%}). Beside: the evaluated frames' exact and "
            "detected uncorrected RMSE (sampling vs detection). The paper's 'with compensation' column is for "
            "reference only (a real site, haze included)."
        )
        lines.append(
            f"{'d, L':12s}| {'paper with':>10s} {'without':>10s} | {'scene all':>11s} {'ratio x/y':>10s} {'':4s} | "
            f"{'eval exact':>11s} {'detected':>11s} {'det/exact':>11s}"
        )
        for (dd, L), name in zip(PAPER_UNCORRECTED_RMSE_MM, OUTDOOR):
            if name not in runs:
                continue
            u = runs[name]["methods"]["none"]
            pw, pwo = PAPER_CORRECTED_RMSE_MM[(dd, L)], PAPER_UNCORRECTED_RMSE_MM[(dd, L)]
            ex_all = runs[name]["exact_uncorrected_rmse_mm_all_frames"]
            ex = runs[name]["exact_uncorrected_rmse_mm_eval_frames"]
            q = (ex_all[0] / pwo[0], ex_all[1] / pwo[1])
            ok = all(abs(v - 1) <= UNCORR_TOL for v in q)
            checks.append(
                _check(
                    "calibration",
                    f"{name} scene uncorrected / paper 'without'",
                    max(q, key=lambda v: abs(v - 1)),
                    f"1 +- {UNCORR_TOL}",
                    ok,
                )
            )
            qd = (u["rmse_x_mm"] / ex[0], u["rmse_y_mm"] / ex[1])
            lines.append(
                f"{f'{dd} m, {L} m':12s}| {_xy(*pw, 2):>10s} {_xy(*pwo, 2):>10s} | {_xy(ex_all[0], ex_all[1], 2):>11s} "
                f"{_xy(*q, 2):>10s} {_pf(ok):4s} | {_xy(ex[0], ex[1], 2):>11s} {_xy(u['rmse_x_mm'], u['rmse_y_mm'], 2):>11s} "
                f"{_xy(*qd, 3):>11s}"
            )
    # ---- tilt
    tilt = [n for n in names if "tilt" in runs[n]]
    if tilt:
        lines.append(
            f"\n(3d) Tilt sensitivity: the kept observations re-compensated with the configured tilt alpha "
            f"+-{TILT_DELTA_DEG} deg (no re-rendering); max |change| of any corrected dx/dy, mm "
            f"(limit {TILT_LIMIT_MM} mm)"
        )
        lines.append(
            f"{'run':19s} {'alpha':>5s} | {'def -0.2':>8s} {'def +0.2':>8s} {'':4s} | {'pm -0.2':>8s} "
            f"{'pm +0.2':>8s} {'':4s} | recompute"
        )
        for name in tilt:
            t = runs[name]["tilt"]
            cells = [f"{name:19s} {t['alpha_deg']:5.2f} |"]
            for m in METHODS:
                vals = [t[f"{dd:+.1f}"][m]["max_diff_mm"] for dd in (-TILT_DELTA_DEG, TILT_DELTA_DEG)]
                mism = sum(t[f"{dd:+.1f}"][m]["nan_mismatch"] for dd in (-TILT_DELTA_DEG, TILT_DELTA_DEG))
                ok = max(vals) <= TILT_LIMIT_MM and mism == 0
                checks.append(
                    _check(
                        "e2e", f"{name} {m} tilt +-{TILT_DELTA_DEG} max change mm", max(vals), f"<= {TILT_LIMIT_MM}", ok
                    )
                )
                cells.append(f"{_f(vals[0], 4):>8s} {_f(vals[1], 4):>8s} {_pf(ok):4s} |")
            cells.append(f"{t['recompute_max_diff_mm']:.1e}")
            lines.append(" ".join(cells))
    return lines


# ------------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke version (< 2 min): fewer samples and frames")
    ap.add_argument("--only", default="corners,compensation,e2e", help="comma list of parts to run")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--seed", type=int, default=2024, help="seed of the corner benchmark")
    ap.add_argument("--long", action="store_true", help="4x the frames per run (and 3x the compensation frames)")
    ap.add_argument("--no-haze", action="store_true", help="leave out the outdoor runs with heat haze")
    for g, dflt in (("outdoor", "16"), ("slide", "12"), ("bridge", "16"), ("clear", "60"), ("beyond", "all")):
        ap.add_argument(f"--frames-{g}", type=int, default=None, help=f"frames per {g} run (default {dflt}; quick 8)")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    for name in ("bridgecam",):
        logging.getLogger(name).setLevel(logging.WARNING)
    parts = {p.strip() for p in args.only.split(",") if p.strip()}
    unknown = parts - {"corners", "compensation", "e2e"}
    if unknown:
        ap.error(f"--only: unknown part(s) {sorted(unknown)}")
    plan = make_plan(args)
    t0 = time.perf_counter()
    s_per_frame = 0.2  # only orders the queue (longest first)
    tasks = make_tasks(plan, parts, s_per_frame)
    log.info(
        "%d tasks on %d workers (NUMBA_NUM_THREADS=%s)", len(tasks), args.workers, os.environ.get("NUMBA_NUM_THREADS")
    )
    done = run_tasks(tasks, args.workers)
    speed = None
    if "corners" in parts:
        # speed is measured alone, after the pool, on one thread (the "on one core")
        log.info("corner speed (one thread)")
        speed = corners_bench.part_c(np.random.default_rng(plan.seed + 2))
    wall = time.perf_counter() - t0

    checks: list[Check] = []
    lines = [f"bridgecam accuracy benchmark ({'quick' if plan.quick else 'full'}; {args.workers} workers)"]
    if "corners" in parts:
        lines += report_corners(done["corners"])
    if speed is not None:
        lines += report_speed(speed, checks)
    if "compensation" in parts:
        lines += report_compensation(done["comp"], checks)
    if "e2e" in parts:
        lines += report_e2e(done["e2e"], checks)
    n_fail = sum(not c["pass"] for c in checks)
    lines.append(
        f"\n=== Summary: {len(checks) - n_fail} PASS, {n_fail} FAIL of {len(checks)} checks; wall time {wall:.0f} s ==="
    )
    for c in checks:
        if not c["pass"]:
            lines.append(f"    FAIL {c['part']:12s} {c['name']:50s} {c['value']:.6g} (limit {c['limit']})")
    e2e_frames = sum(r["n_eval_frames"] for r in done["e2e"].values())
    e2e_s = sum(r["eval_s"] for r in done["e2e"].values())
    if e2e_frames:
        lines.append(
            f"    end to end: {e2e_frames} frames rendered and measured in {e2e_s:.0f} worker-s "
            f"({e2e_s / e2e_frames:.3f} s/frame incl. tracking and compensation)"
        )
    print("\n".join(lines))
    res = {
        "speed": speed,
        "quick": plan.quick,
        "workers": args.workers,
        "parts": sorted(parts),
        "plan": {
            "corners_a": plan.corners_a,
            "corners_b": plan.corners_b,
            "compensation_frames": plan.comp_frames,
            "e2e_frames_per_run": plan.frames,
            "corner_seed": plan.seed,
            "subsampling": "frames spread evenly over each run with bridgecam.app.evaluate.subsample, frame 0 first; "
            "RMSE excludes frame 0",
        },
        "limits": {
            "paper_ratio": PAPER_RATIO_LIMIT,
            "full_pose_ratio": FULL_RATIO_LIMIT,
            "full_pose_abs_mm": FULL_ABS_LIMIT_MM,
            "uncorrected_tolerance": UNCORR_TOL,
            "reduction_min": REDUCTION_MIN,
            "paper_factor": PAPER_FACTOR,
            "coverage_min": COVERAGE_MIN,
            "out_of_plane_limit_mm": OOP_LIMIT_MM,
            "tilt_delta_deg": TILT_DELTA_DEG,
            "tilt_limit_mm": TILT_LIMIT_MM,
        },
        "corners": done["corners"],
        "compensation": done["comp"],
        "e2e": done["e2e"],
        "checks": checks,
        "n_pass": len(checks) - n_fail,
        "n_fail": n_fail,
        "task_wall_s": done["task_wall_s"],
        "wall_s": wall,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1, default=float))
    print(f"wrote {out}")
    return 1 if n_fail else 0


if __name__ == "__main__":
    raise SystemExit(main())
