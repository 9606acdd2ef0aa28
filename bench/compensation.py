"""Model error of the compensation methods (METHOD.md §6): exact corners, no noise.

For each scenario, every frame's exact corner projections go through :class:`Compensator` with the methods
``none`` (Eq. 2), ``paper`` (§3) and ``full_pose`` (§4); the RMSE and maximum error of the measuring targets'
x/y displacement against the truth are tabulated (and z for full pose), with the reduction
``1 - corrected / uncorrected``. Scenarios come from :mod:`bridgecam.sim.scenarios` (exact corners from
``Scene.corners_series_px``, truth from ``Scene.displacement_m``, site from ``scene_site_config``).

Usage::

    .venv/bin/python bench/compensation.py [--frames 300] [--scenarios slide-x,roll] [--out bench/results/compensation.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bridgecam.app.evaluate import with_methods
from bridgecam.compensate.compensator import Compensator
from bridgecam.schemas.site import SiteConfig
from bridgecam.schemas.types import FrameObservations, TargetObservation, TargetStatus

log = logging.getLogger("bench.compensation")

DEFAULT_SCENARIOS = [
    "slide-x",
    "slide-y",
    "slide-rot-y",
    "slide-rot-x",
    "outdoor-50-20",
    "outdoor-50-40",
    "outdoor-50-80",
    "outdoor-80-20",
    "outdoor-80-40",
    "outdoor-80-80",
    "bridge-model",
    "roll",
    "z-motion",
    "out-of-plane",
    "tilt-left",
    "both-sides",
    "three-refs",
    "two-span",
    "clear-two-ref",
    "out-of-plane-roll",
]
METHODS = ["none", "paper", "full_pose"]


def _with_methods(
    site: SiteConfig, out_of_plane: bool | str | None = None, out_of_plane_window_s: float | None = None
) -> SiteConfig:
    """full_pose with paper and none beside; ``out_of_plane`` / the window None keep the site's (default) values."""
    extra: dict[str, object] = {}
    if out_of_plane is not None:
        extra["out_of_plane"] = out_of_plane
    if out_of_plane_window_s is not None:
        extra["out_of_plane_window_s"] = out_of_plane_window_s
    return with_methods(site, "full_pose", ["paper", "none"], **extra)


def run_series(
    site: SiteConfig,
    corners: dict[str, np.ndarray],
    truth_mm: dict[str, np.ndarray],
    sigma_px: float = 1e-3,
    out_of_plane: bool | str | None = None,
    out_of_plane_window_s: float | None = None,
    t_ns: np.ndarray | None = None,
) -> dict[str, Any]:
    """Feed exact corners ``(F, 2, 2)`` per target through a Compensator; error statistics per method.

    ``out_of_plane`` / ``out_of_plane_window_s`` set the full-pose out-of-plane option (None: the site's default);
    ``t_ns`` are the frames' capture times (default: the frame index, in ns).
    """
    comp = Compensator(_with_methods(site, out_of_plane, out_of_plane_window_s))
    n_frames = next(iter(corners.values())).shape[0]
    errs: dict[str, list[np.ndarray]] = {m: [] for m in METHODS}
    errz: list[float] = []
    flagged = 0
    for i in range(n_frames):
        targets = {
            tid: TargetObservation(tid, TargetStatus.OK, corners_xy_px=c[i], sigma_xy_px=np.full((2, 2), sigma_px))
            for tid, c in corners.items()
        }
        t_i = i if t_ns is None else int(t_ns[i])
        res = comp.process(FrameObservations(seq=i, t_capture_ns=t_i, targets=targets))
        for d in res.displacements:
            if d.role != "measuring":
                continue
            true = truth_mm[d.target_id][i] - truth_mm[d.target_id][0]
            errs[d.method].append(np.array([d.dx_mm - true[0], d.dy_mm - true[1]]))
            if d.method == "full_pose":
                errz.append(d.dz_mm - true[2])
                flagged += int(d.flags != 0)
    out: dict[str, Any] = {"n_frames": n_frames}
    for m in METHODS:
        e = np.array(errs[m])
        ok = np.all(np.isfinite(e), axis=1)
        e = e[ok]
        out[m] = {
            "rmse_x_mm": float(np.sqrt(np.mean(e[:, 0] ** 2))) if len(e) else float("nan"),
            "rmse_y_mm": float(np.sqrt(np.mean(e[:, 1] ** 2))) if len(e) else float("nan"),
            "max_mm": float(np.abs(e).max()) if len(e) else float("nan"),
            "n_nan": int((~ok).sum()),
        }
    ez = np.array(errz)
    out["full_pose"]["rmse_z_mm"] = float(np.sqrt(np.nanmean(ez**2))) if np.isfinite(ez).any() else float("nan")
    out["full_pose"]["n_flagged"] = flagged
    for m in ("paper", "full_pose"):
        for ax in ("x", "y"):
            u = out["none"][f"rmse_{ax}_mm"]
            out[m][f"reduction_{ax}"] = float(1.0 - out[m][f"rmse_{ax}_mm"] / u) if u > 0 else float("nan")
    return out


def sim_scenario(
    name: str,
    frames: int,
    spread: bool = False,
    out_of_plane: bool | str | None = None,
    out_of_plane_window_s: float | None = None,
) -> dict[str, Any]:
    """Model error of scenario ``name`` from exact corners (:func:`run_series`).

    ``spread=False`` (the CLI): the scenario is built with ``n_frames=frames``. ``spread=True``: the scenario at
    its own length, ``frames`` frames spread evenly over it (frame 0 first), so slow drift is included.
    """
    from bridgecam.app.evaluate import subsample
    from bridgecam.sim.scenarios import get_scenario, scene_site_config

    scene = get_scenario(name) if spread else get_scenario(name, n_frames=frames)
    site = scene_site_config(scene)
    idx = subsample(scene.n_frames, frames) if spread else list(range(scene.n_frames))
    corners = scene.corners_series_px(idx)
    truth = {t.id: np.array([scene.displacement_m(t.id, i) * 1e3 for i in idx]) for t in scene.targets}
    t_ns = np.array([scene.t_ns(i) for i in idx], dtype=np.int64)
    out = run_series(
        site,
        corners,
        truth,
        out_of_plane=out_of_plane,
        out_of_plane_window_s=out_of_plane_window_s,
        t_ns=t_ns if spread else None,
    )
    # the full pose's own model (6-DoF, d_z on every frame): the model error without the noise-driven selection
    six = run_series(
        with_methods(site, "full_pose", [], weak_components="estimate"),
        corners,
        truth,
        out_of_plane=True,
        out_of_plane_window_s=0.0,
        t_ns=t_ns if spread else None,
    )
    out["full_pose_6dof"] = six["full_pose"]
    if spread:
        out["frame_indices"] = [int(i) for i in idx]
        out["scenario_n_frames"] = scene.n_frames
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames per scenario (n_frames override)")
    ap.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS))
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "compensation.json"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    results: dict[str, Any] = {}
    rows = []
    for name in [s for s in args.scenarios.split(",") if s]:
        t0 = time.perf_counter()
        r = sim_scenario(name, args.frames)
        r["wall_s"] = time.perf_counter() - t0
        results[name] = r
        rows.append(
            f"{name:16s} {r['none']['rmse_x_mm']:8.3f} {r['none']['rmse_y_mm']:8.3f} | "
            f"{r['paper']['rmse_x_mm']:8.4f} {r['paper']['rmse_y_mm']:8.4f} {r['paper']['max_mm']:8.4f} | "
            f"{r['full_pose']['rmse_x_mm']:9.6f} {r['full_pose']['rmse_y_mm']:9.6f} {r['full_pose']['max_mm']:9.6f} "
            f"{r['full_pose']['rmse_z_mm']:8.4f}"
        )
    header = (
        f"{'scenario':16s} {'none x':>8s} {'none y':>8s} | {'paper x':>8s} {'paper y':>8s} {'paper max':>8s} | "
        f"{'full x':>9s} {'full y':>9s} {'full max':>9s} {'full z':>8s}   (RMSE / max, mm; exact corners)"
    )
    sys.stdout.write(header + "\n" + "\n".join(rows) + "\n")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"frames": args.frames, "scenarios": results}, indent=2))
    sys.stdout.write(f"wrote {out}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
