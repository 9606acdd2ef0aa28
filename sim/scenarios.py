"""The paper's experiments (METHOD.md §5) and the cases beyond it (§4), as synthetic scenes with exact truth.

Every scenario is a cheap function returning a :class:`~bridgecam.sim.scene.Scene` (no rendering at construction).
``get_scenario(name, **overrides)`` builds one; common overrides: ``n_frames``, ``fps``, ``seed``, ``motion_scale``,
``haze`` (True, False or a :class:`HazeModel`), ``read_noise_dn``, ``tilt_deg``.

Layout. Targets face the camera. Their reference image positions are chosen first (to the side of and below the
image centre, like a deck seen obliquely from beside it, near targets farther from the centre, no two targets
overlapping), then back-projected to their depths; so the target line runs at an angle to the optical axis, as a
bridge does. The paper's camera (4096x2160 px, 3.45 um, 135 mm, tilt right 5.1 deg) is used unless a scenario says
otherwise.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridgecam.schemas.camera import CameraModel
from bridgecam.schemas.site import SiteConfig, parse_site
from bridgecam.sim.motion import (
    CameraMotionSeries,
    HazeModel,
    band_noise,
    earthquake,
    slow_drift,
    staircase,
    traffic_bursts,
)
from bridgecam.sim.scene import CameraSpec, Scene, SceneError, SimTarget, UnitSpec

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)

PAPER_UNCORRECTED_RMSE_MM: dict[tuple[int, int], tuple[float, float]] = {
    (50, 20): (3.44, 2.63),
    (50, 40): (1.97, 3.12),
    (50, 80): (2.01, 7.13),
    (80, 20): (1.78, 4.25),
    (80, 40): (1.31, 3.43),
    (80, 80): (2.31, 8.27),
}
"""METHOD.md §5 Table 1, "without compensation" column: RMSE (x, y) mm of the measuring targets."""

PAPER_CORRECTED_RMSE_MM: dict[tuple[int, int], tuple[float, float]] = {
    (50, 20): (0.14, 0.09),
    (50, 40): (0.27, 0.14),
    (50, 80): (0.21, 0.20),
    (80, 20): (0.21, 0.19),
    (80, 40): (0.50, 0.29),
    (80, 80): (0.33, 0.54),
}
"""METHOD.md §5 Table 1, "with compensation" column (for comparison in benchmarks)."""

DEFAULT_HAZE = HazeModel(std_px_at_ref=0.1, ref_distance_m=50.0, exponent=0.5, corr_time_s=0.15)


# ---------------------------------------------------------------------------------------------- helpers
def _targets_from_layout(
    spec: CameraSpec,
    ids: Sequence[str],
    roles: Sequence[str],
    depths_m: Sequence[float],
    image_xy_px: Sequence[tuple[float, float]],
) -> list[SimTarget]:
    """Targets whose centres appear at ``image_xy_px`` at the reference pose, at depths ``depths_m``."""
    cam = spec.model()
    pts = cam.back_project(np.asarray(image_xy_px, dtype=np.float64), np.asarray(depths_m, dtype=np.float64))
    return [SimTarget(i, r, p) for i, r, p in zip(ids, roles, pts)]


def _haze(h: bool | HazeModel | None) -> HazeModel | None:
    if h is True:
        return DEFAULT_HAZE
    if h is False or h is None:
        return None
    return h


def _line_layout(
    n: int,
    spec: CameraSpec,
    side: str = "right",
    x_span: tuple[float, float] = (0.40, 0.055),
    y_span: tuple[float, float] = (0.28, 0.10),
) -> list[tuple[float, float]]:
    """Image positions for ``n`` targets near -> far: from far off-centre towards the centre (fractions of W, H)."""
    W, H = spec.width_px, spec.height_px
    cx, cy = (W - 1) / 2.0, (H - 1) / 2.0
    sgn = 1.0 if side == "right" else -1.0
    fx = np.linspace(x_span[0], x_span[1], n)
    fy = np.linspace(y_span[0], y_span[1], n)
    return [(cx + sgn * a * W, cy + b * H) for a, b in zip(fx, fy)]


def _unit_rms(x: F64) -> F64:
    x = x - x[0]
    rms = float(np.sqrt(np.mean(x * x)))
    return x / rms if rms > 0 else x


# ---------------------------------------------------------------------------------------------- slide table
SLIDE_SPEC = CameraSpec(focal_length_mm=25.0, tilt_deg=5.1, tilt_direction="right")


def slide_table(
    axis: str,
    *,
    amplitude: float | None = None,
    n_frames: int = 150,
    fps: float = 2.0,
    seed: int = 1,
    tilt_deg: float = 5.1,
    haze: bool | HazeModel | None = False,
    motion_scale: float = 1.0,
    **kw: Any,
) -> Scene:
    """Slide-table runs (METHOD.md §5.1): camera on a six-axis table, four static targets along depth.

    Nearest target at 6.1 m, 0.6 m apart (6.1, 6.7, 7.3, 7.9 m); targets 1 and 4 are references; tilt right
    5.1 deg; 2 fps, 150 frames. The table moves in a staircase up to ``amplitude`` and back: ``axis`` "x" / "y"
    translate (default 10 mm), "rot-y" / "rot-x" rotate (default 1.2 deg, > 25 mm apparent error) about the
    table's centre 0.15 m below the camera.

    Lens: the paper's 135 mm lens would make a 300 mm plate at 6.1 m about 1900 px wide, so four targets cannot
    share the 4096 px image; this scenario uses a **25 mm** lens (about 360 px per plate at 6.1 m) on the
    same sensor. The apparent error in mm of a rotation does not depend on the focal length.
    """
    spec = CameraSpec(focal_length_mm=25.0, tilt_deg=tilt_deg, tilt_direction="right")
    depths = [6.1, 6.7, 7.3, 7.9]
    ids = ["T1", "T2", "T3", "T4"]
    roles = ["reference", "measuring", "measuring", "reference"]
    W, H = spec.width_px, spec.height_px
    cx, cy = (W - 1) / 2.0, (H - 1) / 2.0
    layout = [(cx + 1620.0, cy + 220.0), (cx + 1180.0, cy + 170.0), (cx + 750.0, cy + 120.0), (cx + 330.0, cy + 70.0)]
    targets = _targets_from_layout(spec, ids, roles, depths, layout)
    rot = np.zeros((n_frames, 3))
    tr = np.zeros((n_frames, 3))
    if axis in ("x", "y"):
        a = (0.010 if amplitude is None else amplitude) * motion_scale
        tr[:, 0 if axis == "x" else 1] = staircase(n_frames, a)
        motion = CameraMotionSeries(rot, tr)
    elif axis in ("rot-y", "rot-x"):
        a = math.radians(1.2 if amplitude is None else amplitude) * motion_scale
        rot[:, 1 if axis == "rot-y" else 0] = staircase(n_frames, a)
        motion = CameraMotionSeries(rot, tr).about_pivot(np.array([0.0, 0.15, 0.0]))
    else:
        raise SceneError(f"slide-table axis must be x, y, rot-y or rot-x, got {axis!r}")
    return Scene(
        camera=spec.model(),
        fps=fps,
        n_frames=n_frames,
        targets=targets,
        camera_motion=motion,
        haze=_haze(haze),
        seed=seed,
        name=f"slide-{axis}",
        camera_spec=spec,
        units=[UnitSpec("U1", ("T1", "T4"), ("T2", "T3"))],
        description=slide_table.__doc__ or "",
        **kw,
    )


# ---------------------------------------------------------------------------------------------- outdoor
def _outdoor_motion(n: int, fps: float, rng: np.random.Generator) -> tuple[F64, F64]:
    """Unit-RMS camera motion shapes: rotations (n,3) and translations (n,3) (traffic + wind + drift)."""
    rot = np.zeros((n, 3))
    tr = np.zeros((n, 3))
    for k in range(3):
        x = 0.45 * traffic_bursts(n, fps, rng)[:, 0] + 0.6 * band_noise(n, fps, 0.05, 2.0, rng)[:, 0]
        x += 0.65 * slow_drift(n, fps, rng)[:, 0]
        rot[:, k] = _unit_rms(x)
        y = 0.5 * traffic_bursts(n, fps, rng)[:, 0] + 0.7 * band_noise(n, fps, 0.05, 2.0, rng)[:, 0]
        y += 0.5 * slow_drift(n, fps, rng)[:, 0]
        tr[:, k] = _unit_rms(y)
    return rot, tr


def outdoor(
    d_m: int,
    L_m: int,
    *,
    n_frames: int = 9000,
    fps: float = 90.0,
    seed: int | None = None,
    motion_scale: float = 1.0,
    haze: bool | HazeModel | None = False,
    tilt_deg: float = 5.1,
    tilt_direction: str = "right",
    side: str | None = None,
    translation_rms_mm: float = 0.3,
    roll_fraction: float = 0.15,
    extra_rot_rms_rad: tuple[float, float, float] = (0.0, 0.0, 0.0),
    extra_translation_rms_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    scheimpflug: bool = True,
    focus_m: float | None = None,
    name: str | None = None,
    **kw: Any,
) -> Scene:
    """Outdoor static runs (METHOD.md §5.2): five static targets along a road, camera on a 1.0 m tripod.

    Camera to target 1: ``d_m``; target 1 to target 5: ``L_m``; targets 1 and 5 are references; 90 fps, 100 s
    (9000 frames; callers subsample). Camera motion = traffic vibration bursts + wind buffeting + slow drift,
    rotations about the tripod foot 1.0 m below the camera plus small direct translations
    (``translation_rms_mm``). The rotation amplitudes are sized from the exact projection so that the uncorrected
    RMSE of the measuring targets (Eq. 1-2) matches the paper's "without compensation" column for (d, L)
    (:data:`PAPER_UNCORRECTED_RMSE_MM`), times ``motion_scale``; check with :func:`uncorrected_rmse_mm`.
    """
    if (d_m, L_m) not in PAPER_UNCORRECTED_RMSE_MM and motion_scale != 0:
        target_x, target_y = 2.0, 4.0
    else:
        target_x, target_y = PAPER_UNCORRECTED_RMSE_MM.get((d_m, L_m), (2.0, 4.0))
    seed = (1000 + d_m * 7 + L_m) if seed is None else seed
    spec = CameraSpec(tilt_deg=tilt_deg, tilt_direction=tilt_direction)  # type: ignore[arg-type]
    side = tilt_direction if side is None else side
    depths = [d_m + L_m * k / 4.0 for k in range(5)]
    ids = [f"T{k + 1}" for k in range(5)]
    roles = ["reference", "measuring", "measuring", "measuring", "reference"]
    if side == "both":
        base = _line_layout(5, spec, "right")
        cx = (spec.width_px - 1) / 2.0
        layout = [(cx + (x - cx) * (1 if k % 2 == 0 else -1), y) for k, (x, y) in enumerate(base)]
    else:
        layout = _line_layout(5, spec, side)
    targets = _targets_from_layout(spec, ids, roles, depths, layout)
    scene = Scene(
        camera=spec.model(),
        fps=fps,
        n_frames=n_frames,
        targets=targets,
        camera_motion=CameraMotionSeries.static(n_frames),
        haze=_haze(haze),
        seed=seed,
        name=name or f"outdoor-{d_m}-{L_m}",
        camera_spec=spec,
        units=[UnitSpec("U1", ("T1", "T5"), ("T2", "T3", "T4"))],
        scheimpflug=scheimpflug,
        focus_m=focus_m,
        description=outdoor.__doc__ or "",
        **kw,
    )
    rng = np.random.default_rng(seed)
    rot_u, tr_u = _outdoor_motion(n_frames, fps, rng)
    extra_rot = np.column_stack(
        [_unit_rms(band_noise(n_frames, fps, 0.02, 1.0, rng)[:, 0]) * r for r in extra_rot_rms_rad]
    )
    extra_tr = np.column_stack(
        [_unit_rms(band_noise(n_frames, fps, 0.02, 1.0, rng)[:, 0]) * t for t in extra_translation_rms_m]
    )
    pivot = np.array([0.0, 1.0, 0.0])  # tripod foot, 1.0 m below the camera (y down)
    # sized without the extra (beyond-the-paper) terms, which then come on top
    gx, gy = _size_rotation_gains(
        scene, rot_u, tr_u * translation_rms_mm * 1e-3, pivot, (target_x, target_y), roll_fraction
    )
    g = np.array([gx, gy, roll_fraction * 0.5 * (gx + gy)]) * motion_scale
    rot = rot_u * g + extra_rot
    tr = tr_u * translation_rms_mm * 1e-3 * motion_scale + extra_tr
    rot[0] = 0.0
    tr[0] = 0.0
    scene.camera_motion = CameraMotionSeries(rot, tr).about_pivot(pivot)
    return scene


def _motion_jacobians(scene: Scene, pivot_m: F64) -> F64:
    """d(M_T)/d(rx, ry, rz, tx, ty, tz) (mm per rad / per m), ``(n_measuring, 2, 6)``, at the reference pose.

    Rotations are about ``pivot_m`` (the tripod foot), as in the scene's motion; from exact projections by central
    differences.
    """
    meas = [t for t in scene.targets if t.role == "measuring"]
    cw = np.concatenate([scene.corners_world_m(0)[t.id] for t in meas])
    cam = scene.camera
    c0 = cam.project_world(cw, np.eye(3), np.zeros(3)).reshape(-1, 2, 2)
    s = scene.square_mm / np.linalg.norm(c0[:, 1] - c0[:, 0], axis=1)
    J = np.zeros((len(meas), 2, 6))
    for k in range(6):
        cols = []
        for sgn in (1.0, -1.0):
            q = np.zeros(6)
            q[k] = sgn * 1e-6
            mo = CameraMotionSeries(q[None, :3], q[None, 3:]).about_pivot(pivot_m)
            R, t = mo.pose(0)
            cols.append(cam.project_world(cw, R, t).reshape(-1, 2, 2).mean(axis=1))
        J[:, :, k] = s[:, None] * (cols[0] - cols[1]) / 2e-6
    return J


def _size_rotation_gains(
    scene: Scene,
    rot_u: F64,
    tr: F64,
    pivot_m: F64,
    target_rmse_mm: tuple[float, float],
    roll_fraction: float,
) -> tuple[float, float]:
    """Rotation RMS gains (about x, about y; rad) giving the target uncorrected RMSE (x, y) of the measuring targets.

    Uses the linearised exact projection (:func:`_motion_jacobians`) of the whole motion series, including the
    fixed translation and its sample correlation with the rotations.
    """
    from scipy.optimize import least_squares

    J = _motion_jacobians(scene, pivot_m)
    fixed = np.column_stack([np.zeros_like(tr), tr])  # (n, 6)
    Mf = np.einsum("tak,nk->tna", J, fixed)  # (T, n, 2)
    Mx = np.einsum("ta,n->tna", J[:, :, 0], rot_u[:, 0])
    My = np.einsum("ta,n->tna", J[:, :, 1], rot_u[:, 1])
    Mz = np.einsum("ta,n->tna", J[:, :, 2], rot_u[:, 2])

    def rmse(g: F64) -> F64:
        M = Mf + g[0] * Mx + g[1] * My + roll_fraction * 0.5 * (g[0] + g[1]) * Mz
        return np.sqrt(np.mean(M.reshape(-1, 2) ** 2, axis=0))

    tx, ty = target_rmse_mm
    rms_y_per_rx = max(float(np.sqrt(np.mean(Mx[..., 1] ** 2))), 1e-12)
    rms_x_per_ry = max(float(np.sqrt(np.mean(My[..., 0] ** 2))), 1e-12)
    g0 = np.array([ty / rms_y_per_rx, tx / rms_x_per_ry])
    sol = least_squares(lambda g: rmse(g) - np.array([tx, ty]), g0, bounds=(0.0, np.inf), x_scale=g0)
    return float(sol.x[0]), float(sol.x[1])


# ---------------------------------------------------------------------------------------------- bridge model
def bridge_model(
    *,
    n_frames: int = 1200,
    fps: float = 60.0,
    seed: int = 7,
    motion_scale: float = 1.0,
    haze: bool | HazeModel | None = False,
    tilt_deg: float = 5.1,
    peak_x_mm: float = 5.14,
    peak_y_mm: float = 1.79,
    camera_rot_rms_rad: float = 60e-6,
    camera_translation_rms_m: float = 0.4e-3,
    **kw: Any,
) -> Scene:
    """Bridge model on shake tables (METHOD.md §5.3): 38.8 m truss, five targets, earthquake-like motion.

    Camera 10.8 m from target 1; target 1 is 0.1 m before the model and target 5 is 5.2 m past its end (both
    static references, at 10.8 m and 54.9 m); targets 2-4 sit at the model's quarter points (20.6, 30.3, 40.0 m).
    60 fps, 20 s. Target 3 follows an earthquake-like record with peaks ``peak_x_mm`` (x) and ``peak_y_mm`` (y);
    targets 2 and 4 follow it scaled by the first mode shape sin(pi * xi) = 0.707. The camera also shakes
    (band-limited rotation and translation, ``motion_scale``).

    Lens: with the paper's 135 mm lens target 1 at 10.8 m would be about 1090 px wide; this scenario uses a
    **50 mm** lens (about 400 px at 10.8 m, 80 px at 54.9 m).
    """
    spec = CameraSpec(focal_length_mm=50.0, tilt_deg=tilt_deg, tilt_direction="right")
    start = 10.9
    depths = [10.8, start + 38.8 * 0.25, start + 38.8 * 0.5, start + 38.8 * 0.75, start + 38.8 + 5.2]
    ids = [f"T{k + 1}" for k in range(5)]
    roles = ["reference", "measuring", "measuring", "measuring", "reference"]
    W, H = spec.width_px, spec.height_px
    cx, cy = (W - 1) / 2.0, (H - 1) / 2.0
    offsets = [(1550, 550), (1050, 420), (720, 330), (480, 260), (280, 200)]
    layout = [(cx + dx, cy + dy) for dx, dy in offsets]
    targets = _targets_from_layout(spec, ids, roles, depths, layout)
    rng = np.random.default_rng(seed)
    ex = earthquake(n_frames, fps, rng)
    ey = earthquake(n_frames, fps, rng, f_g_hz=4.0)
    shape = {"T2": math.sin(math.pi * 0.25), "T3": 1.0, "T4": math.sin(math.pi * 0.75)}
    tm = {}
    for tid, phi in shape.items():
        m = np.zeros((n_frames, 3))
        m[:, 0] = ex * peak_x_mm * 1e-3 * phi
        m[:, 1] = ey * peak_y_mm * 1e-3 * phi
        tm[tid] = m
    rot = np.column_stack([_unit_rms(band_noise(n_frames, fps, 0.3, 12.0, rng)[:, 0]) for _ in range(3)])
    rot *= camera_rot_rms_rad * motion_scale * np.array([1.0, 1.0, 0.2])
    tr = np.column_stack([_unit_rms(band_noise(n_frames, fps, 0.3, 12.0, rng)[:, 0]) for _ in range(3)])
    tr *= camera_translation_rms_m * motion_scale * np.array([1.0, 1.0, 0.3])
    rot[0] = 0.0
    tr[0] = 0.0
    return Scene(
        camera=spec.model(),
        fps=fps,
        n_frames=n_frames,
        targets=targets,
        camera_motion=CameraMotionSeries(rot, tr),
        target_motion=tm,
        haze=_haze(haze),
        seed=seed,
        **{"name": "bridge-model", **kw},
        camera_spec=spec,
        units=[UnitSpec("U1", ("T1", "T5"), ("T2", "T3", "T4"))],
        description=bridge_model.__doc__ or "",
    )


# ---------------------------------------------------------------------------------------------- beyond the paper
def _beyond(name: str, n_frames: int, **kw: Any) -> Scene:
    return outdoor(50, 40, n_frames=n_frames, name=name, **kw)


def roll(*, n_frames: int = 1800, roll_rms_rad: float = 1.5e-3, **kw: Any) -> Scene:
    """Camera rotation about z (roll) on top of the outdoor-50-40 motion: outside the paper's model (§3)."""
    return _beyond("roll", n_frames, extra_rot_rms_rad=(0.0, 0.0, roll_rms_rad), **kw)


def z_motion(*, n_frames: int = 1800, tz_rms_m: float = 0.05, **kw: Any) -> Scene:
    """Camera translation along z (tens of mm) on top of the outdoor-50-40 motion: changes every scale factor."""
    return _beyond("z-motion", n_frames, extra_translation_rms_m=(0.0, 0.0, tz_rms_m), **kw)


def out_of_plane(*, n_frames: int = 1800, amplitude_z_m: float = 0.04, **kw: Any) -> Scene:
    """Measuring targets move along the bridge (z) by tens of mm plus a few mm in x/y (METHOD.md §4 item 2)."""
    scene = _beyond("out-of-plane", n_frames, **kw)
    t = np.arange(n_frames) / scene.fps
    for k, tg in enumerate(scene.targets):
        if tg.role != "measuring":
            continue
        m = np.zeros((n_frames, 3))
        f = 0.05 + 0.02 * k
        m[:, 2] = amplitude_z_m * np.sin(2 * np.pi * f * t) ** 2 * (1 if k % 2 else -1)
        m[:, 0] = 2e-3 * np.sin(2 * np.pi * 0.1 * t + k)
        m[:, 1] = 3e-3 * np.sin(2 * np.pi * 0.07 * t + 2 * k) ** 2
        scene.target_motion[tg.id] = m - m[0]
    return scene


def tilt_left(*, n_frames: int = 1800, **kw: Any) -> Scene:
    """Sensor tilted to the left, targets on the left half of the image (the mirror case of the paper's runs)."""
    return _beyond("tilt-left", n_frames, tilt_direction="left", **kw)


def both_sides(*, n_frames: int = 1800, **kw: Any) -> Scene:
    """Targets alternately on both sides of the image centre (exercises the side sign sigma_T of §3)."""
    return _beyond("both-sides", n_frames, side="both", **kw)


def conventional(*, n_frames: int = 900, f_number: float = 8.0, **kw: Any) -> Scene:
    """Untilted camera focused at target 1 (outdoor-50-80 geometry): blur grows with depth (why the tilt matters)."""
    return outdoor(
        50,
        80,
        n_frames=n_frames,
        tilt_deg=0.0,
        scheimpflug=False,
        focus_m=50.0,
        f_number=f_number,
        name="conventional",
        **kw,
    )


def three_refs(*, n_frames: int = 1800, seed: int = 3103, motion_scale: float = 1.0, **kw: Any) -> Scene:
    """One unit with three reference targets (T1, T5 on the piers and R3 on a separate support above the deck)."""
    base = outdoor(50, 40, n_frames=n_frames, seed=seed, motion_scale=motion_scale, name="three-refs", **kw)
    spec = base.camera_spec
    cx, cy = (spec.width_px - 1) / 2.0, (spec.height_px - 1) / 2.0
    extra = _targets_from_layout(spec, ["R3"], ["reference"], [65.0], [(cx + 900.0, cy - 450.0)])[0]
    extra.blur_sigma_px = base.targets[3].blur_sigma_px
    base.targets.append(extra)
    base.units = [UnitSpec("U1", ("T1", "T5", "R3"), ("T2", "T3", "T4"))]
    return base


def _spans(
    ids: list[str],
    depth_range_m: tuple[float, float],
    layout_kw: dict[str, Any],
    *,
    name: str,
    description: str,
    n_frames: int,
    seed: int,
    motion_scale: float,
    haze: bool | HazeModel | None,
    **kw: Any,
) -> Scene:
    """Spans along one line, near to far: ids ``P*`` are the pier references, each span the measuring plates between
    two of them (one unit per span, a pier shared by its two spans); the camera moves as outdoor-50-40."""
    spec = CameraSpec()
    depths = list(np.linspace(*depth_range_m, len(ids)))
    roles = ["reference" if i.startswith("P") else "measuring" for i in ids]
    layout = _line_layout(len(ids), spec, "right", **layout_kw)
    targets = _targets_from_layout(spec, ids, roles, depths, layout)
    piers = [k for k, i in enumerate(ids) if i.startswith("P")]
    units = [
        UnitSpec(f"S{u + 1}", (ids[a], ids[b]), tuple(ids[a + 1 : b])) for u, (a, b) in enumerate(zip(piers, piers[1:]))
    ]
    ref = outdoor(50, 40, n_frames=n_frames, seed=seed, motion_scale=motion_scale)
    return Scene(
        camera=spec.model(),
        fps=ref.fps,
        n_frames=n_frames,
        targets=targets,
        camera_motion=ref.camera_motion,
        haze=_haze(haze),
        seed=seed,
        name=name,
        camera_spec=spec,
        units=units,
        description=description,
        **kw,
    )


def two_span(
    *,
    n_frames: int = 1800,
    seed: int = 2207,
    motion_scale: float = 1.0,
    haze: bool | HazeModel | None = False,
    **kw: Any,
) -> Scene:
    """Two spans, two units sharing the pier target P2: P1 | A1 A2 | P2 | B1 B2 | P3 at 50 ... 90 m."""
    return _spans(
        "P1 A1 A2 P2 B1 B2 P3".split(),
        (50.0, 90.0),
        dict(x_span=(0.44, 0.05), y_span=(0.30, 0.06)),
        name="two-span",
        description=two_span.__doc__ or "",
        n_frames=n_frames,
        seed=seed,
        motion_scale=motion_scale,
        haze=haze,
        **kw,
    )


def three_span(
    *,
    n_frames: int = 1800,
    seed: int = 2311,
    motion_scale: float = 1.0,
    haze: bool | HazeModel | None = False,
    **kw: Any,
) -> Scene:
    """Ten targets (issue 9's load): three spans, four pier references, two measuring plates per span, at
    40 ... 100 m: P1 | A1 A2 | P2 | B1 B2 | P3 | C1 C2 | P4."""
    return _spans(
        "P1 A1 A2 P2 B1 B2 P3 C1 C2 P4".split(),
        (40.0, 100.0),
        dict(x_span=(0.45, 0.0), y_span=(0.40, -0.40)),
        name="three-span",
        description=three_span.__doc__ or "",
        n_frames=n_frames,
        seed=seed,
        motion_scale=motion_scale,
        haze=haze,
        **kw,
    )


LENS_DISTORTION = (-3.0, 40.0, 2e-4, -1e-4)
"""k1, k2, p1, p2 of :func:`lens_distortion`: about 0.8 % barrel at the image corners (some 8 px), a little
decentring; the size of a real telephoto lens' distortion."""


def lens_distortion(*, n_frames: int = 1800, **kw: Any) -> Scene:
    """outdoor-50-40 through a lens with distortion (:data:`LENS_DISTORTION`), rendered exactly with a
    point-aperture sensor; its site config carries the full calibration (K and 14 coefficients), so the
    calibrated path runs end to end."""
    base = outdoor(50, 40, n_frames=n_frames, **{"pixel_aperture": "point", "name": "lens-distortion", **kw})
    dist = base.camera.dist.copy()
    dist[:4] = LENS_DISTORTION
    cam = CameraModel(K=base.camera.K.copy(), dist=dist, width_px=base.camera.width_px, height_px=base.camera.height_px)
    return dataclasses.replace(base, camera=cam, description=lens_distortion.__doc__ or "")


def clear_two_ref(
    *,
    n_frames: int = 900,
    fps: float = 90.0,
    seed: int = 11,
    depths_m: Sequence[float] = (80.0, 90.0, 100.0, 110.0, 120.0),
    lateral_m: float | Sequence[float] = (1.5, -1.5, 1.5, -1.5, 1.5),
    height_m: float = 1.5,
    pitch_rms_rad: float = 40e-6,
    motion_scale: float = 1.0,
    haze: bool | HazeModel | None = False,
    **kw: Any,
) -> Scene:
    """A clear outdoor site with two references (issue 8's table): five plates ``depths_m`` away, ``lateral_m`` to the
    side of (one value or one per plate; default alternately +-1.5 m, so the plates are not on one line) and
    ``height_m`` below the optical axis (1.5 m: the plates of one side are then apart in the image, none hides
    another), references first and last; no heat haze;
    the camera's pitch drifts and passing cars shake it (rotations about a tripod foot 1 m below the camera, small
    yaw and roll). The paper's 135 mm camera, tilt 5.1 deg right."""
    spec = CameraSpec()
    rng = np.random.default_rng(seed)
    ids = [f"T{k + 1}" for k in range(len(depths_m))]
    roles = ["reference"] + ["measuring"] * (len(ids) - 2) + ["reference"]
    lat = np.broadcast_to(np.asarray(lateral_m, dtype=np.float64), (len(ids),))
    targets = [SimTarget(i, r, np.array([x, height_m, z])) for i, r, x, z in zip(ids, roles, lat, depths_m)]
    pitch = 0.7 * slow_drift(n_frames, fps, rng)[:, 0] + 0.5 * traffic_bursts(n_frames, fps, rng)[:, 0]
    yaw = 0.3 * slow_drift(n_frames, fps, rng)[:, 0] + 0.3 * traffic_bursts(n_frames, fps, rng)[:, 0]
    rollz = 0.1 * traffic_bursts(n_frames, fps, rng)[:, 0]
    rot = np.column_stack([pitch, yaw, rollz]) * pitch_rms_rad * motion_scale
    rot -= rot[0]
    motion = CameraMotionSeries(rot, np.zeros((n_frames, 3))).about_pivot(np.array([0.0, 1.0, 0.0]))
    return Scene(
        camera=spec.model(),
        fps=fps,
        n_frames=n_frames,
        targets=targets,
        camera_motion=motion,
        haze=_haze(haze),
        seed=seed,
        name="clear-two-ref",
        camera_spec=spec,
        units=[UnitSpec("U1", (ids[0], ids[-1]), tuple(ids[1:-1]))],
        description=clear_two_ref.__doc__ or "",
        **kw,
    )


def out_of_plane_roll(
    *,
    n_frames: int = 600,
    fps: float = 30.0,
    seed: int = 12,
    depths_m: Sequence[float] = (20.0, 25.0, 30.0, 35.0, 40.0),
    roll_deg: float = 0.08,
    tz_amplitude_m: float = 0.040,
    target_z_amplitude_m: float = 0.060,
    target_z_hz: float = 0.3,
    motion_scale: float = 1.0,
    haze: bool | HazeModel | None = False,
    **kw: Any,
) -> Scene:
    """Issue 8's out-of-plane scene: camera roll ``roll_deg``, camera motion along the optical axis
    +-``tz_amplitude_m``, measuring targets moving +-``target_z_amplitude_m`` along the bridge at ``target_z_hz``
    (two references, ``depths_m``), plus a little pitch/yaw; a 50 mm lens so that the near plates fit."""
    spec = CameraSpec(focal_length_mm=50.0)
    cam = spec.model()
    rng = np.random.default_rng(seed)
    ids = [f"T{k + 1}" for k in range(len(depths_m))]
    roles = ["reference"] + ["measuring"] * (len(ids) - 2) + ["reference"]
    W, H = spec.width_px, spec.height_px
    n = len(ids)
    xs = np.linspace(0.40, 0.08, n) * W + (W - 1) / 2.0
    ys = np.linspace(0.25, 0.08, n) * H + (H - 1) / 2.0
    pts = cam.back_project(np.column_stack([xs, ys]), np.asarray(depths_m, dtype=np.float64))
    targets = [SimTarget(i, r, p) for i, r, p in zip(ids, roles, pts)]
    t = np.arange(n_frames) / fps
    rot = np.zeros((n_frames, 3))
    rot[:, 2] = np.deg2rad(roll_deg) * np.sin(2 * np.pi * 0.11 * t)
    rot[:, 0] = 50e-6 * band_noise(n_frames, fps, 0.05, 2.0, rng)[:, 0]
    rot[:, 1] = 50e-6 * band_noise(n_frames, fps, 0.05, 2.0, rng)[:, 0]
    tr = np.zeros((n_frames, 3))
    tr[:, 2] = tz_amplitude_m * np.sin(2 * np.pi * 0.07 * t)
    rot = (rot - rot[0]) * motion_scale
    tr *= motion_scale
    tm = {}
    for k, tid in enumerate(ids):
        if roles[k] != "measuring":
            continue
        m = np.zeros((n_frames, 3))
        m[:, 2] = target_z_amplitude_m * np.sin(2 * np.pi * target_z_hz * t + k)
        m[:, 0] = 1e-3 * np.sin(2 * np.pi * 0.2 * t + 2 * k)
        m[:, 1] = 2e-3 * np.sin(2 * np.pi * 0.15 * t + k)
        tm[tid] = m - m[0]
    return Scene(
        camera=cam,
        fps=fps,
        n_frames=n_frames,
        targets=targets,
        camera_motion=CameraMotionSeries(rot, tr),
        target_motion=tm,
        haze=_haze(haze),
        seed=seed,
        name="out-of-plane-roll",
        camera_spec=spec,
        units=[UnitSpec("U1", (ids[0], ids[-1]), tuple(ids[1:-1]))],
        description=out_of_plane_roll.__doc__ or "",
        **kw,
    )


def _outdoor_factory(d: int, L: int, haze: bool = False) -> Callable[..., Scene]:
    def make(**kw: Any) -> Scene:
        kw.setdefault("haze", haze)
        kw.setdefault("name", f"outdoor-{d}-{L}" + ("-haze" if kw["haze"] else ""))
        return outdoor(d, L, **kw)

    extra = " with heat haze" if haze else ""
    make.__doc__ = f"Outdoor static run d = {d} m, L = {L} m{extra} (see outdoor())."
    return make


def _slide_factory(axis: str) -> Callable[..., Scene]:
    def make(**kw: Any) -> Scene:
        return slide_table(axis, **kw)

    make.__doc__ = f"Slide-table run '{axis}' (see slide_table())."
    return make


SCENARIOS: dict[str, Callable[..., Scene]] = {
    "slide-x": _slide_factory("x"),
    "slide-y": _slide_factory("y"),
    "slide-rot-y": _slide_factory("rot-y"),
    "slide-rot-x": _slide_factory("rot-x"),
    **{f"outdoor-{d}-{L}": _outdoor_factory(d, L) for d, L in PAPER_UNCORRECTED_RMSE_MM},
    **{f"outdoor-{d}-{L}-haze": _outdoor_factory(d, L, haze=True) for d, L in PAPER_UNCORRECTED_RMSE_MM},
    "bridge-model": bridge_model,
    "roll": roll,
    "z-motion": z_motion,
    "out-of-plane": out_of_plane,
    "tilt-left": tilt_left,
    "both-sides": both_sides,
    "three-refs": three_refs,
    "two-span": two_span,
    "three-span": three_span,
    "lens-distortion": lens_distortion,
    "conventional": conventional,
    "clear-two-ref": clear_two_ref,
    "out-of-plane-roll": out_of_plane_roll,
    # the bridge model seen by a sensor that samples at pixel centres: exact, and fast enough for the live demo
    "bridge-model-point": lambda **kw: bridge_model(**{"pixel_aperture": "point", "name": "bridge-model-point", **kw}),
}
"""Scenario name -> factory; every factory takes keyword overrides only."""


def get_scenario(name: str, **overrides: Any) -> Scene:
    """Build scenario ``name`` with keyword ``overrides`` (e.g. ``n_frames=300, haze=True, seed=5``)."""
    try:
        factory = SCENARIOS[name]
    except KeyError:
        raise SceneError(f"unknown scenario {name!r}; known: {', '.join(sorted(SCENARIOS))}") from None
    return factory(**overrides)


# ---------------------------------------------------------------------------------------------- checks
def uncorrected_displacement_mm(
    scene: Scene, frames: Sequence[int] | range | None = None, ref_frame: int = 0
) -> dict[str, F64]:
    """Uncorrected displacement ``M_T`` (Eqs. 1-2) from exact projections, ``(n, 2)`` mm (x, y) per target.

    ``s_T = D / d_T`` with ``d_T`` the corner distance in the reference image (frame ``ref_frame``),
    ``M_T = s_T * (c_T(i) - c_T(ref))`` with ``c_T`` the mean of the two corners.
    """
    idx = list(range(scene.n_frames)) if frames is None else list(frames)
    ref = scene.corners_series_px([ref_frame])
    series = scene.corners_series_px(idx)
    out = {}
    for tid, c in series.items():
        r = ref[tid][0]
        s = scene.square_mm / float(np.linalg.norm(r[1] - r[0]))
        out[tid] = s * (c.mean(axis=1) - r.mean(axis=0))
    return out


def uncorrected_rmse_mm(scene: Scene, frames: Sequence[int] | range | None = None) -> tuple[float, float]:
    """RMSE (x, y) mm of the uncorrected displacement of all measuring targets against their true displacement."""
    idx = list(range(scene.n_frames)) if frames is None else list(frames)
    M = uncorrected_displacement_mm(scene, idx)
    errs = []
    for t in scene.targets:
        if t.role != "measuring":
            continue
        true = np.array([scene.displacement_m(t.id, i)[:2] * 1e3 for i in idx])
        errs.append(M[t.id] - true)
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(e[:, 0] ** 2))), float(np.sqrt(np.mean(e[:, 1] ** 2)))


# ---------------------------------------------------------------------------------------------- site config
def scene_site_config(
    scene: Scene,
    bridge: str = "sim",
    method: str = "full_pose",
    margin_px: int | None = None,
    *,
    approx_error_px: float = 0.0,
    search_regions: bool = True,
    seed: int | None = None,
) -> SiteConfig:
    """A site configuration matching ``scene``: camera, targets (approx position from frame 0, distance), units.

    ``search_region_px`` is the plate's bounding box in frame 0 grown by ``margin_px`` (default: 40 px or half
    the plate width, whichever is larger) and clipped to the image; ``search_regions=False`` leaves it out.
    ``approx_error_px`` > 0 moves each approximate position by a seeded random offset, uniform in
    ``[-approx_error_px, approx_error_px]`` per axis (``seed``, default the scene's): what an installer knows.
    See :func:`installer_site_config`.
    """
    spec = scene.camera_spec
    W, H = spec.width_px, spec.height_px
    truth = scene.truth(0)
    boards = {scene.targets[k].id: b for k, b in zip(scene.board_order(), scene.boards(0))}
    rng = np.random.default_rng([scene.seed if seed is None else seed, 30])
    targets = []
    for t in scene.targets:
        c = truth.corners_xy_px[t.id].mean(axis=0)
        if approx_error_px > 0:
            c = c + rng.uniform(-approx_error_px, approx_error_px, 2)
        poly = boards[t.id].plate_polygon_px()
        width = float(poly[:, 0].max() - poly[:, 0].min())
        m = max(40, int(0.5 * width)) if margin_px is None else margin_px
        x0 = int(max(0, math.floor(poly[:, 0].min() - m)))
        y0 = int(max(0, math.floor(poly[:, 1].min() - m)))
        x1 = int(min(W, math.ceil(poly[:, 0].max() + m)))
        y1 = int(min(H, math.ceil(poly[:, 1].max() + m)))
        entry: dict[str, object] = {
            "id": t.id,
            "role": t.role,
            "pattern": {"cols": 3, "rows": 2, "square_mm": scene.square_mm},
            "approx_xy_px": [float(c[0]), float(c[1])],
            "distance_m": float(np.linalg.norm(t.center_world_m)),
        }
        if search_regions:
            entry["search_region_px"] = [x0, y0, x1 - x0, y1 - y0]
        targets.append(entry)
    data: dict[str, object] = {
        "bridge": bridge,
        "camera": {
            "id": "cam0",
            "focal_length_mm": spec.focal_length_mm,
            "pixel_pitch_um": spec.pixel_pitch_um,
            "width_px": W,
            "height_px": H,
            "tilt_deg": spec.tilt_deg,
            "tilt_direction": spec.tilt_direction,
            "fps": scene.fps,
            # a lens with distortion: the full calibration (as cv2.calibrateCamera with CALIB_TILTED_MODEL gives it)
            **(
                {"calibration": {"camera_matrix": scene.camera.K.tolist(), "dist_coeffs": scene.camera.dist.tolist()}}
                if scene.camera.has_lens_distortion
                else {}
            ),
        },
        "targets": targets,
        "units": [{"id": u.id, "references": list(u.references), "measuring": list(u.measuring)} for u in scene.units],
        "source": {"kind": "synthetic", "scenario": scene.name},
        "compensation": {"method": method},
    }
    return parse_site(data, origin=f"<scene {scene.name}>")


INSTALLER_APPROX_ERROR_PX = 30.0
"""How far an installer's approximate target positions may be off (px, per axis)."""


def installer_site_config(
    scene: Scene, seed: int | None = None, method: str = "full_pose", approx_error_px: float = INSTALLER_APPROX_ERROR_PX
) -> SiteConfig:
    """A site configuration carrying only what an installer knows: the camera, the plates' distances, layout and
    roles, and approximate positions off by up to +-``approx_error_px`` (seeded random offsets); no search regions.

    The tracker must then find every plate itself, as on a real site (``bridgecam process``).
    """
    return scene_site_config(scene, method=method, approx_error_px=approx_error_px, search_regions=False, seed=seed)
