"""The accuracy benchmark (METHOD.md §6): corner localisation, compensation model error, end to end.

Run:  .venv/bin/python bench/accuracy.py [--quick] [--only corners,compensation,e2e] [--workers 2]

Prints tables with PASS/FAIL against the requirements and writes bench/results/accuracy.json. Work is split into
independent tasks (one per corner part, compensation scenario and end-to-end run) spread over a process pool
(``--workers``, default 2), longest first; each worker is single-threaded (NUMBA_NUM_THREADS=1, cv2 one thread).

1. Corner localisation: bench/corners.py's (a) reference condition (bridgecam vs cornerSubPix, chess-corners,
   pyidi LK) and (b) noise/blur/contrast sweep, each with the Cramér-Rao bound beside.
2. Compensation model error: bench/compensation.py with exact corners (no noise, no rendering). Requirements:
   paper <= 0.1 % and full pose <= 0.01 % of the uncorrected error (radial RMSE ratio) on the slide-table, outdoor
   and bridge-model scenarios; full pose max |error| <= 0.01 mm on roll, z-motion and out-of-plane (the last with
   out_of_plane=True, out_of_plane_window_s=0).
3. End to end (bridgecam.app.evaluate: render -> Tracker -> Compensator, the live services' code), frames subsampled
   evenly over each run, frame 0 (the reference) first; RMSE over all measuring targets and all frames but the
   reference frame. Primary method full_pose with also_compute paper and none (one run gives all three).
   Requirements: uncorrected RMSE of each outdoor run within +-20 % of the paper's "without" column; reduction
   >= 97 % in x and y in every outdoor run without haze; corrected RMSE <= 1.2 x the corrected RMSE of the same
   scene with a still camera (``motion_scale=0``: same targets, seed, noise draws and frames); results change by
   <= 0.01 mm when the configured tilt is off by +-0.2 deg (compensation re-run on the kept observations).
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
    EvalResult,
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
    scene_site_config,
    uncorrected_rmse_mm,
)

log = logging.getLogger("bench.accuracy")
OUT = BENCH / "results" / "accuracy.json"

OUTDOOR = [f"outdoor-{d}-{L}" for d, L in PAPER_UNCORRECTED_RMSE_MM]
SLIDE = ["slide-x", "slide-y", "slide-rot-y", "slide-rot-x"]
BRIDGE = ["bridge-model"]
COMP_RATIO_ROWS = SLIDE + OUTDOOR + BRIDGE
COMP_ABS_ROWS = ["roll", "z-motion", "out-of-plane"]
METHODS = ("full_pose", "paper")  # compensated methods; "none" gives the uncorrected error
PRIMARY = "full_pose"

PAPER_RATIO_LIMIT = 1e-3  # paper: corrected <= 0.1 % of the uncorrected error (exact corners)
FULL_RATIO_LIMIT = 1e-4  # full pose: <= 0.01 %
FULL_ABS_LIMIT_MM = 0.01  # full pose on roll / z-motion / out-of-plane
UNCORR_TOL = 0.20  # uncorrected RMSE within +-20 % of the paper's "without"
REDUCTION_MIN = 0.97
FLOOR_FACTOR = 1.2
TILT_DELTA_DEG = 0.2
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


def _comp(name: str, frames: int, out_of_plane: bool, window_s: float | None) -> dict[str, Any]:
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


def _summarise(r: EvalResult, ref_seq: int) -> dict[str, Any]:
    skip = {ref_seq}
    out: dict[str, Any] = {}
    for m in ("none",) + METHODS:
        cx, cy = r.rmse(m, "cor", skip)
        rx, ry = r.rmse(m, "raw", skip)
        out[m] = {
            "rmse_x_mm": cx,
            "rmse_y_mm": cy,
            "raw_rmse_x_mm": rx,
            "raw_rmse_y_mm": ry,
            "max_abs_mm": r.max_abs(m),
            "n_nan": r.nan_count(m),
            "per_target": {k: list(v) for k, v in r.per_target(m).items()},
        }
        if m != "none":
            for ax, c, u in (("x", cx, rx), ("y", cy, ry)):
                out[m][f"reduction_{ax}"] = 1.0 - c / u if u > 0 else math.nan
    return out


def _e2e(name: str, overrides: dict[str, Any], count: int, tilt: bool) -> dict[str, Any]:
    """One end-to-end run (see the module docstring); with ``tilt`` also the +-0.2 deg re-compensation."""
    scene = get_scenario(name, **overrides)
    site = with_methods(scene_site_config(scene), PRIMARY, ["paper", "none"])
    frames = subsample(scene.n_frames, count)
    t0 = time.perf_counter()
    r = evaluate_scene(scene, site, frames, roi=True, keep_observations=tilt)
    eval_s = time.perf_counter() - t0
    out: dict[str, Any] = {
        "scenario": name,
        "overrides": overrides,
        "scenario_n_frames": scene.n_frames,
        "fps": scene.fps,
        "n_eval_frames": len(frames),
        "frame_indices": frames,
        "frame_spacing_s": (frames[-1] - frames[0]) / max(len(frames) - 1, 1) / scene.fps,
        "eval_s": eval_s,
        "s_per_frame": eval_s / len(frames),
        "lost_frames": r.lost_frames,
        "methods": _summarise(r, frames[0]),
        "exact_uncorrected_rmse_mm_eval_frames": list(uncorrected_rmse_mm(scene, frames[1:])),
        "exact_uncorrected_rmse_mm_all_frames": list(uncorrected_rmse_mm(scene)),
    }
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
    frames: dict[str, int]  # group -> frames per run (outdoor, slide, bridge)
    seed: int


def make_plan(args: argparse.Namespace) -> Plan:
    if args.quick:
        plan = Plan(True, (6, 4), (3, 3), 40, {"outdoor": 8, "slide": 8, "bridge": 8}, args.seed)
    else:
        plan = Plan(False, (24, 6), (10, 4), 200, {"outdoor": 80, "slide": 50, "bridge": 80}, args.seed)
    for g in ("outdoor", "slide", "bridge"):
        v = getattr(args, f"frames_{g}")
        if v is not None:
            plan.frames[g] = v
    return plan


def _group(name: str) -> str:
    return "slide" if name.startswith("slide") else "bridge" if name.startswith("bridge") else "outdoor"


def make_tasks(plan: Plan, parts: set[str], s_per_frame: float) -> list[Task]:
    tasks: list[Task] = []
    if "corners" in parts:
        n, f = plan.corners_a
        tasks.append(Task("corners_a", "a", {"seed": plan.seed, "n_seq": n, "n_frames": f}, 0.2 * n * f))
        n, f = plan.corners_b
        tasks.append(Task("corners_b", "b", {"seed": plan.seed + 1, "n_seq": n, "n_frames": f}, 1.5 * n * f))
    if "compensation" in parts:
        for name in COMP_RATIO_ROWS + COMP_ABS_ROWS:
            oop = name == "out-of-plane"
            tasks.append(
                Task(
                    "comp",
                    name,
                    {"name": name, "frames": plan.comp_frames, "out_of_plane": oop, "window_s": 0.0 if oop else None},
                    0.02 * plan.comp_frames,
                )
            )
    if "e2e" in parts:
        for name in SLIDE + OUTDOOR + BRIDGE:
            n = plan.frames[_group(name)]
            c = n * s_per_frame * (1.3 if name.startswith("slide") else 1.0)
            tasks.append(Task("e2e", name, {"name": name, "overrides": {}, "count": n, "tilt": True}, c * 1.1))
            tasks.append(
                Task(
                    "e2e",
                    f"{name}@still",
                    {"name": name, "overrides": {"motion_scale": 0.0}, "count": n, "tilt": False},
                    c,
                )
            )
        for name in OUTDOOR:
            n = plan.frames["outdoor"]
            tasks.append(
                Task(
                    "e2e",
                    f"{name}-haze",
                    {"name": f"{name}-haze", "overrides": {}, "count": n, "tilt": False},
                    n * s_per_frame,
                )
            )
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
    lines = [
        "\n=== 2. Compensation model error (exact corners, no noise; bench/compensation.py) ===",
        f"Frames spread evenly over each whole run, frame 0 first ({', '.join(counts)}). RMSE mm x/y of the "
        "measuring targets vs truth; ratio = corrected radial RMSE / uncorrected radial RMSE.",
        f"Limits: paper <= {PAPER_RATIO_LIMIT:.1%}, full pose <= {FULL_RATIO_LIMIT:.2%} of uncorrected; "
        f"roll / z-motion / out-of-plane: full pose max |err| <= {FULL_ABS_LIMIT_MM} mm "
        "(out-of-plane: out_of_plane=True, window 0 s; others out_of_plane=False).",
        f"{'scenario':14s} {'none x/y':>15s} | {'paper x/y':>17s} {'max':>7s} {'ratio':>8s} {'':4s} | "
        f"{'full_pose x/y':>19s} {'max':>9s} {'ratio':>9s} {'':4s} {'z rmse':>7s}",
    ]
    for name in COMP_RATIO_ROWS + COMP_ABS_ROWS:
        if name not in res:
            continue
        r = res[name]
        u = _radial(r["none"])
        pr, fr = _radial(r["paper"]) / u, _radial(r["full_pose"]) / u
        if name in COMP_RATIO_ROWS:
            okp, okf = pr <= PAPER_RATIO_LIMIT, fr <= FULL_RATIO_LIMIT
            checks.append(_check("compensation", f"{name} paper ratio", pr, f"<= {PAPER_RATIO_LIMIT}", okp))
            checks.append(_check("compensation", f"{name} full_pose ratio", fr, f"<= {FULL_RATIO_LIMIT}", okf))
            pp, pfl = _pf(okp), _pf(okf)
        else:
            okf = r["full_pose"]["max_mm"] <= FULL_ABS_LIMIT_MM
            checks.append(
                _check(
                    "compensation",
                    f"{name} full_pose max abs mm",
                    r["full_pose"]["max_mm"],
                    f"<= {FULL_ABS_LIMIT_MM}",
                    okf,
                )
            )
            pp, pfl = "", _pf(okf)
        lines.append(
            f"{name:14s} {_xy(r['none']['rmse_x_mm'], r['none']['rmse_y_mm'], 3):>15s} | "
            f"{_xy(r['paper']['rmse_x_mm'], r['paper']['rmse_y_mm'], 5):>17s} {_f(r['paper']['max_mm'], 4):>7s} "
            f"{_pct(pr, 4):>7s}% {pp:4s} | "
            f"{_xy(r['full_pose']['rmse_x_mm'], r['full_pose']['rmse_y_mm'], 6):>19s} "
            f"{_f(r['full_pose']['max_mm'], 6):>9s} {_pct(fr, 5):>8s}% {pfl:4s} "
            f"{_f(r['full_pose']['rmse_z_mm'], 4):>7s}"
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
        f"frame, {a['frame_spacing_s']:.2f} s apart, frame 0 (reference) first; errors over frames 1..N-1"
    )


def report_e2e(runs: dict[str, Any], checks: list[Check]) -> list[str]:
    lines = ["\n=== 3. End to end: rendered frames -> Tracker -> Compensator (bridgecam.app.evaluate), RMSE mm x/y ==="]
    lines.append(
        "RMSE over all measuring targets and frames (frame 0 excluded: zero by construction). "
        "'fp' = full_pose (primary), 'pm' = the paper's method (also_compute), "
        "'without' = method none (Eq. 2)."
    )
    lines.append("Frames: outdoor " + _frames_note(runs, OUTDOOR) + ".")
    lines.append("        slide   " + _frames_note(runs, SLIDE) + ".")
    lines.append("        bridge  " + _frames_note(runs, BRIDGE) + ".")
    # ---- Table 1
    lines.append("\n(3a) Table 1 layout (METHOD.md §5.2): outdoor static runs, no heat haze")
    hdr = (
        f"{'d, L':12s}| {'paper: with':>11s} {'without':>10s} {'red. %':>7s} | {'fp with':>11s} {'pm with':>11s} "
        f"{'without':>11s} {'(exact)':>11s} {'fp red. %':>11s} {'pm red. %':>11s} lost"
    )
    lines.append(hdr)
    for (d, L), name in zip(PAPER_UNCORRECTED_RMSE_MM, OUTDOOR):
        if name not in runs:
            continue
        r = runs[name]["methods"]
        pw, pwo = PAPER_CORRECTED_RMSE_MM[(d, L)], PAPER_UNCORRECTED_RMSE_MM[(d, L)]
        pred = (1 - pw[0] / pwo[0], 1 - pw[1] / pwo[1])
        ex = runs[name]["exact_uncorrected_rmse_mm_eval_frames"]
        lines.append(
            f"{f'{d} m, {L} m':12s}| {_xy(*pw, 2):>11s} {_xy(*pwo, 2):>10s} "
            f"{_pct(pred[0], 0):>3s}/{_pct(pred[1], 0):<3s} | "
            f"{_xy(r['full_pose']['rmse_x_mm'], r['full_pose']['rmse_y_mm']):>11s} "
            f"{_xy(r['paper']['rmse_x_mm'], r['paper']['rmse_y_mm']):>11s} "
            f"{_xy(r['none']['rmse_x_mm'], r['none']['rmse_y_mm'], 2):>11s} {_xy(ex[0], ex[1], 2):>11s} "
            f"{_pct(r['full_pose']['reduction_x']):>5s}/{_pct(r['full_pose']['reduction_y']):<5s} "
            f"{_pct(r['paper']['reduction_x']):>5s}/{_pct(r['paper']['reduction_y']):<5s} "
            f"{sum(runs[name]['lost_frames'].values())}"
        )
    lines.append("    (exact) = uncorrected RMSE from exact projections over the same frames (sampling vs detection).")
    # ---- slide + bridge
    lines.append("\n(3b) Slide table (METHOD.md §5.1) and bridge model (§5.3)")
    lines.append(
        f"{'run':14s}| {'paper':>14s} | {'fp with':>11s} {'fp max':>7s} {'pm with':>11s} {'pm max':>7s} "
        f"{'without':>12s} {'fp red. %':>11s} {'pm red. %':>11s} lost"
    )
    for name in SLIDE + BRIDGE:
        if name not in runs:
            continue
        r = runs[name]["methods"]
        ptxt = PAPER_SLIDE_TEXT if name in SLIDE else _xy(*PAPER_BRIDGE_RMSE_MM, 2) + " LDV"
        lines.append(
            f"{name:14s}| {ptxt:>14s} | {_xy(r['full_pose']['rmse_x_mm'], r['full_pose']['rmse_y_mm']):>11s} "
            f"{_f(r['full_pose']['max_abs_mm']):>7s} {_xy(r['paper']['rmse_x_mm'], r['paper']['rmse_y_mm']):>11s} "
            f"{_f(r['paper']['max_abs_mm']):>7s} {_xy(r['none']['rmse_x_mm'], r['none']['rmse_y_mm'], 2):>12s} "
            f"{_pct(r['full_pose']['reduction_x']):>5s}/{_pct(r['full_pose']['reduction_y']):<5s} "
            f"{_pct(r['paper']['reduction_x']):>5s}/{_pct(r['paper']['reduction_y']):<5s} "
            f"{sum(runs[name]['lost_frames'].values())}"
        )
    lines.append(
        "    reduction is meaningless on an axis the run does not move (uncorrected ~0.01 mm, at the noise floor)."
    )
    # ---- requirement checks
    lines.append(
        f"\n(3c) Requirements. uncorr = measured uncorrected / paper's 'without' (within +-{UNCORR_TOL:.0%}); "
        f"reduction >= {REDUCTION_MIN:.0%} (outdoor, both axes); floor = corrected / still-camera corrected "
        f"(<= {FLOOR_FACTOR}, both axes)"
    )
    lines.append(
        f"{'run':14s} {'uncorr x/y':>11s} {'':4s} | {'fp red.':7s} {'pm red.':7s} | "
        f"{'fp still x/y':>13s} {'fp floor x/y':>12s} {'':4s} | {'pm still x/y':>13s} {'pm floor x/y':>12s}"
    )
    for name in SLIDE + OUTDOOR + BRIDGE:
        if name not in runs:
            continue
        r = runs[name]["methods"]
        cells = [f"{name:14s}"]
        if name in OUTDOOR:
            key = tuple(int(v) for v in name.split("-")[1:3])
            pwo = PAPER_UNCORRECTED_RMSE_MM[key]  # type: ignore[index]
            q = (r["none"]["rmse_x_mm"] / pwo[0], r["none"]["rmse_y_mm"] / pwo[1])
            ok = all(abs(v - 1) <= UNCORR_TOL for v in q)
            checks.append(
                _check(
                    "e2e",
                    f"{name} uncorrected / paper (x, y)",
                    max(q, key=lambda v: abs(v - 1)),
                    f"1 +- {UNCORR_TOL}",
                    ok,
                )
            )
            cells.append(f"{_xy(*q, 2):>11s} {_pf(ok):4s} |")
            for m in METHODS:
                red = min(r[m]["reduction_x"], r[m]["reduction_y"])
                okr = red >= REDUCTION_MIN
                checks.append(_check("e2e", f"{name} {m} reduction (min of x, y)", red, f">= {REDUCTION_MIN}", okr))
                cells.append(f"{_pf(okr):7s}")
            cells.append("|")
        else:
            cells.append(f"{'':11s} {'':4s} | {'':7s} {'':7s} |")
        still = runs.get(f"{name}@still")
        for m in METHODS:
            if still is None:
                cells.append(f"{'-':>13s} {'-':>12s} {'':4s} |")
                continue
            s = still["methods"][m]
            f = (r[m]["rmse_x_mm"] / s["rmse_x_mm"], r[m]["rmse_y_mm"] / s["rmse_y_mm"])
            ok = all(v <= FLOOR_FACTOR for v in f)
            checks.append(
                _check("e2e", f"{name} {m} corrected / still (max of x, y)", max(f), f"<= {FLOOR_FACTOR}", ok)
            )
            cells.append(f"{_xy(s['rmse_x_mm'], s['rmse_y_mm'], 4):>13s} {_xy(*f, 2):>12s} {_pf(ok):4s} |")
        lines.append(" ".join(cells).rstrip(" |"))
    # ---- haze
    haze = [n for n in OUTDOOR if f"{n}-haze" in runs]
    if haze:
        lines.append(
            "\n(3d) Outdoor runs with heat haze (DEFAULT_HAZE: 0.1 px rms at 50 m, ~sqrt(distance), 0.15 s), "
            "beside the paper's 'with compensation' column"
        )
        lines.append(
            f"{'d, L':12s}| {'paper with':>10s} | {'fp with':>11s} {'pm with':>11s} {'without':>11s} "
            f"{'fp red. %':>11s} {'pm red. %':>11s} {'fp/paper':>9s} lost"
        )
        for (d, L), name in zip(PAPER_UNCORRECTED_RMSE_MM, OUTDOOR):
            if name not in haze:
                continue
            r = runs[f"{name}-haze"]["methods"]
            pw = PAPER_CORRECTED_RMSE_MM[(d, L)]
            lines.append(
                f"{f'{d} m, {L} m':12s}| {_xy(*pw, 2):>10s} | "
                f"{_xy(r['full_pose']['rmse_x_mm'], r['full_pose']['rmse_y_mm']):>11s} "
                f"{_xy(r['paper']['rmse_x_mm'], r['paper']['rmse_y_mm']):>11s} "
                f"{_xy(r['none']['rmse_x_mm'], r['none']['rmse_y_mm'], 2):>11s} "
                f"{_pct(r['full_pose']['reduction_x']):>5s}/{_pct(r['full_pose']['reduction_y']):<5s} "
                f"{_pct(r['paper']['reduction_x']):>5s}/{_pct(r['paper']['reduction_y']):<5s} "
                f"{_xy(r['full_pose']['rmse_x_mm'] / pw[0], r['full_pose']['rmse_y_mm'] / pw[1], 2):>9s} "
                f"{sum(runs[f'{name}-haze']['lost_frames'].values())}"
            )
    # ---- tilt
    tilt = [n for n in SLIDE + OUTDOOR + BRIDGE if n in runs and "tilt" in runs[n]]
    if tilt:
        lines.append(
            f"\n(3e) Tilt sensitivity: the kept observations re-compensated with the configured tilt alpha "
            f"+-{TILT_DELTA_DEG} deg (no re-rendering); max |change| of any corrected dx/dy, mm "
            f"(limit {TILT_LIMIT_MM} mm)"
        )
        lines.append(
            f"{'run':14s} {'alpha':>5s} | {'fp -0.2':>8s} {'fp +0.2':>8s} {'':4s} | {'pm -0.2':>8s} "
            f"{'pm +0.2':>8s} {'':4s} | recompute"
        )
        for name in tilt:
            t = runs[name]["tilt"]
            cells = [f"{name:14s} {t['alpha_deg']:5.2f} |"]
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
    ap.add_argument("--frames-outdoor", type=int, default=None, help="frames per outdoor run (default 80; quick 8)")
    ap.add_argument("--frames-slide", type=int, default=None, help="frames per slide-table run (default 50; quick 8)")
    ap.add_argument("--frames-bridge", type=int, default=None, help="frames per bridge-model run (default 80; quick 8)")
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
            "floor_factor": FLOOR_FACTOR,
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
