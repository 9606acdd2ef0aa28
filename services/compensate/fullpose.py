"""Full-pose camera-motion compensation (METHOD.md §4 "Full-pose compensation" and "Out-of-plane motion").

1. **Reference-frame reconstruction.** Every target's two corners are back-projected with the tilted model at
   the depth given by their separation (plate perpendicular to the optical axis, corners ``D`` apart:
   :func:`~bridgecam.compensate.scale.back_project_corners_m`). The world frame is the camera frame
   of the reference image.
2. **Pose per frame.** The camera's pose change ``X_cam = R X_world + t`` is estimated by Gauss-Newton on the
   reprojection error of all corners of all usable reference targets (any number >= 2) through
   :meth:`CameraModel.project_with_jacobian` (analytic Jacobian), each residual weighted by its corner
   standard uncertainty, warm-started from the previous frame's pose.
3. **Robustness.** With >= 3 references, when the weighted residual fails a chi-square test, each reference is
   left out in turn; if the best subset passes, the left-out reference is rejected
   (``DispFlag.REFERENCE_DISAGREES``).
4. **Targets.** Each target's 3-D translation ``d`` is solved from its two corners under the estimated pose:
   4 equations, 3 unknowns; the corner separation carries ``d_z`` (out-of-plane correction), the centre ``d_x,
   d_y``. With ``out_of_plane=False`` ``d_z`` is held at 0.
5. **Uncertainty.** ``Cov(d) = N^-1 + (A J_pose) Cov(pose) (A J_pose)^T`` with ``N = J_d^T W J_d``,
   ``A = N^-1 J_d^T W``, ``Cov(pose) = (J^T W J + P)^-1``; the reference image's own corner noise adds the
   same expression evaluated at the reference pose (:func:`reference_covariance`), since to first order a
   displacement is a difference of current and reference measurements.

Conditioning with two references
--------------------------------
Two references give 4 points, 8 equations for 6 unknowns. Centre shifts of the two references (4 equations)
fix ``t_x, t_y, rot_x, rot_y`` (separated by the references' depth difference, as in the paper); the two
segment angles fix roll; the two separations fix ``t_z``. ``t_z`` is by far the weakest direction: it is seen
only through the relative change of the separations (``dd/d = -dt_z/z``) and through off-axis parallax, so its
standard uncertainty is about ``z * sigma_sep / d_px / sqrt(2)`` (0.2 mm at 6 m with 0.02 px corners, tens of
mm at 80 m) and it leaks into a target's ``d_x`` as ``tan(psi_T) * dt_z`` (psi_T <= 3 deg for a 135 mm lens on
4096 px, so <= 5 % of the ``t_z`` error). The pose is regularised with a zero-motion prior of tiny weight
(``prior_sigma_rad`` = 0.1 rad, ``prior_sigma_m`` = 1 m per component, 1e-8..1e-12 of the data information
in normal cases) so that an exactly degenerate configuration still has a finite solution; the propagated
pose covariance then reports the weak direction honestly and the condition number of the column-scaled
whitened Jacobian is returned with each pose (``PoseEstimate.condition``). References at nearly the same
depth make ``t_x``/``rot_y`` and ``t_y``/``rot_x`` inseparable: check with :func:`depth_spread_ratio`.

Implementation
--------------
:func:`estimate_pose` and :func:`solve_target_displacement` run as compiled kernels
(:mod:`bridgecam.compensate.posekernel`: the same projection, Jacobians, normal equations and tests in scalar
loops; on these 8-equation problems numpy's per-call overhead cost ~0.4-1 ms per solve, the kernels ~15-50 us).
:func:`pose_jacobian` is the numpy formulation of the pose Jacobian, kept for checks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation
from scipy.stats import chi2 as _chi2

from bridgecam.compensate import posekernel
from bridgecam.compensate.scale import back_project_corners_m
from bridgecam.schemas.camera import CameraModel

F64 = NDArray[np.float64]
_EYE = np.eye(3)
_ZERO = np.zeros(3)
_ZERO66 = np.zeros((6, 6))  # read by the kernels only

DEFAULT_SIGMA_PX = 0.05
"""Corner standard uncertainty used when an observation carries none (NaN)."""
SIGMA_FLOOR_PX = 1e-3
"""Smallest corner standard uncertainty used as weight (exact synthetic corners report 0)."""
ROLL = 2
"""Index of the rotation about the optical axis (roll) in the pose vector ``(rot_x, rot_y, rot_z, t_x, t_y, t_z)``."""
TZ = 5
"""Index of the translation along the optical axis."""
HELD_COMPONENTS = (ROLL, TZ)
"""The pose components a two-reference unit observes only weakly; each is held at 0 unless the data show it."""
OUTLIER_P = 1e-6
"""Tail probability of the chi-square residual test of a pose (consistency of the references)."""


def clean_sigma_px(sigma_xy_px: F64, default_px: float = DEFAULT_SIGMA_PX, floor_px: float = SIGMA_FLOOR_PX) -> F64:
    """Replace NaN uncertainties by ``default_px`` and clip to ``floor_px`` (same shape)."""
    s = np.asarray(sigma_xy_px, dtype=np.float64)
    s = np.where(np.isfinite(s), s, default_px)
    return np.asarray(np.maximum(s, floor_px), dtype=np.float64)


def reconstruct_targets(camera: CameraModel, corners_ref_xy_px: F64, corner_spacing_mm: float = 100.0) -> F64:
    """3-D corner points ``(n, 2, 3)`` (m, reference camera frame = world) from the reference image."""
    return back_project_corners_m(camera, corners_ref_xy_px, corner_spacing_mm)


def depth_spread_ratio(points_m: F64) -> float:
    """``(max z - min z) / mean z`` over the targets' centres ``(n, 2, 3) -> float`` (degenerate-unit test)."""
    z = np.asarray(points_m, dtype=np.float64)[..., 2].mean(axis=-1)
    return float((z.max() - z.min()) / z.mean())


def rotation_from_rotvec(rotvec_rad: F64) -> F64:
    """Rodrigues' formula ``Exp([w]x)`` (3x3) for one rotation vector (rad); series for tiny angles."""
    wx, wy, wz = (float(v) for v in rotvec_rad)
    th2 = wx * wx + wy * wy + wz * wz
    if th2 < 1e-8:  # |theta| < 1e-4: the truncated series are exact in double precision
        a = 1.0 - th2 / 6.0 * (1.0 - th2 / 20.0)
        b = 0.5 - th2 / 24.0 * (1.0 - th2 / 30.0)
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    return np.array(
        [
            [1.0 - b * (wy * wy + wz * wz), b * wx * wy - a * wz, b * wx * wz + a * wy],
            [b * wx * wy + a * wz, 1.0 - b * (wx * wx + wz * wz), b * wy * wz - a * wx],
            [b * wx * wz - a * wy, b * wy * wz + a * wx, 1.0 - b * (wx * wx + wy * wy)],
        ]
    )


def rotvec_from_rotation(R: F64) -> F64:
    """Rotation vector (rad) of a rotation matrix, the inverse of :func:`rotation_from_rotvec`.

    ``theta = atan2(|v|, (tr R - 1) / 2)`` with ``v`` the axial vector of ``(R - R^T) / 2``; near ``pi``
    (where that is ill-conditioned) it defers to ``scipy.spatial.transform.Rotation``.
    """
    vx = 0.5 * (R[2, 1] - R[1, 2])
    vy = 0.5 * (R[0, 2] - R[2, 0])
    vz = 0.5 * (R[1, 0] - R[0, 1])
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    s = math.sqrt(vx * vx + vy * vy + vz * vz)
    if c < -0.9:
        return np.asarray(Rotation.from_matrix(R).as_rotvec(), dtype=np.float64)
    th = math.atan2(s, c)
    k = 1.0 + th * th / 6.0 * (1.0 + 7.0 * th * th / 60.0) if th < 1e-4 else th / s
    return np.array([k * vx, k * vy, k * vz])


def _pose_jacobian_from(jp: F64, rx: F64) -> F64:
    """Pose Jacobian ``(m, 2, 6)`` from the projection Jacobian ``jp`` ``(m, 2, 3)`` at ``R X + t`` and ``R X``.

    ``d(Exp(w) R X)/dw = -[R X]x``, so the rotation columns of a pixel row ``j`` are ``(R X) x j``.
    """
    out = np.empty((jp.shape[0], 2, 6))
    a0, a1, a2 = rx[:, 0:1], rx[:, 1:2], rx[:, 2:3]
    j0, j1, j2 = jp[:, :, 0], jp[:, :, 1], jp[:, :, 2]
    out[:, :, 0] = a1 * j2 - a2 * j1
    out[:, :, 1] = a2 * j0 - a0 * j2
    out[:, :, 2] = a0 * j1 - a1 * j0
    out[:, :, 3:] = jp
    return out


def pose_jacobian(camera: CameraModel, R: F64, t: F64, points_world_m: F64) -> tuple[F64, F64]:
    """Projected pixels ``(m, 2)`` and their Jacobian ``(m, 2, 6)`` w.r.t. the pose update ``(d_omega, d_t)``.

    The update is ``R <- Exp(d_omega) R``, ``t <- t + d_t`` (rotation about the current camera centre).
    The projection Jacobian is :meth:`CameraModel.project_with_jacobian` (analytic without lens distortion).
    """
    rx = points_world_m @ R.T
    proj, jp = camera.project_with_jacobian(rx + t)
    return proj, _pose_jacobian_from(jp, rx)


@lru_cache(maxsize=256)
def chi2_limit(outlier_p: float, dof: int) -> float:
    """Upper ``outlier_p`` quantile of the chi-square distribution with ``dof`` degrees of freedom (cached)."""
    return float(_chi2.isf(outlier_p, dof))


@dataclass
class PoseEstimate:
    """Camera pose of one frame relative to the reference image."""

    R_cam_from_world: F64
    t_cam_m: F64
    cov: F64  # (6, 6) in (d_omega rad, d_t m)
    rms_px: float  # RMS reprojection residual over the used reference corners
    chi2: float
    dof: int
    condition: float  # condition number of the column-scaled whitened Jacobian
    used: list[int] = field(default_factory=list)  # indices of the references used
    rejected: list[int] = field(default_factory=list)  # references rejected as outliers
    inconsistent: bool = False  # residual test failed and no single reference could be blamed
    converged: bool = True
    n_iter: int = 0  # Gauss-Newton updates applied
    held: tuple[int, ...] = ()  # pose components held at 0 (indices into rot_x, rot_y, rot_z, t_x, t_y, t_z)

    @property
    def camera_centre_m(self) -> F64:
        """Camera centre in the world (= reference camera) frame: ``C = -R^T t``."""
        return np.asarray(-self.R_cam_from_world.T @ self.t_cam_m, dtype=np.float64)

    @property
    def camera_rotation_deg(self) -> F64:
        """Rotation vector (deg) of the camera's orientation change ``R^T`` about the reference camera axes."""
        return np.asarray(np.rad2deg(rotvec_from_rotation(self.R_cam_from_world.T)), dtype=np.float64)


def estimate_pose(
    camera: CameraModel,
    points_world_m: F64,
    obs_xy_px: F64,
    sigma_xy_px: F64,
    R0: F64 | None = None,
    t0: F64 | None = None,
    prior_sigma_rad: float = 0.1,
    prior_sigma_m: float = 1.0,
    max_iter: int = 20,
    tol: float = 1e-6,
    held: tuple[int, ...] = (),
) -> PoseEstimate:
    """Weighted Gauss-Newton pose from 3-D/2-D correspondences with the tilted model.

    Parameters
    ----------
    camera : CameraModel
    points_world_m : (m, 3) float
    obs_xy_px : (m, 2) float
    sigma_xy_px : (m, 2) float
        Per-coordinate standard uncertainty (already cleaned, > 0).
    R0, t0 : initial pose (identity, zero by default); the previous frame's pose is a good warm start.
    prior_sigma_rad, prior_sigma_m : float
        Zero-motion prior per rotation / translation component (tiny weight; see module docstring).
    max_iter : int
    tol : float
        Converged when every component of the update, scaled by the norm of its column of the whitened
        Jacobian (i.e. in whitened-residual units), is below ``max(tol, 64 eps max|column|)``. The second
        term is the floating-point floor of the update: a rotation known to 1e-16 rad moves whitened
        residuals by ``1e-16 |column|``, about 1e-8 at 50 m with 0.004 px corners, so a tighter tolerance
        is passed only by chance (the former default 1e-9 flagged most far-range frames as not converged).
    held : tuple of int
        Pose components held at 0 (reference pose), indices into ``(rot_x, rot_y, rot_z, t_x, t_y, t_z)``: the
        rotation vector of ``R`` and the camera centre ``-R^T t``; e.g. ``(ROLL,)`` or ``(ROLL, TZ)``
        (:data:`HELD_COMPONENTS`). Their rows and columns of ``cov`` are 0.

    Returns
    -------
    PoseEstimate
    """
    arg = posekernel.as_arg
    pts = arg(points_world_m, (-1, 3))
    obs = arg(obs_xy_px, (-1, 2))
    wsq = 1.0 / arg(sigma_xy_px, (-1, 2))
    free, prior_w2, n_free = posekernel.pose_model(tuple(held), float(prior_sigma_rad), float(prior_sigma_m))
    R0 = _EYE if R0 is None else arg(R0, (3, 3))
    t0 = _ZERO if t0 is None else arg(t0, (3,))
    R, t, cov, rms, chi2, cond, converged, n_iter, status = posekernel.estimate_pose(
        posekernel.camera_constants(camera), pts, obs, wsq, R0, t0, free, prior_w2, int(max_iter), float(tol)
    )
    if status == posekernel.NOT_FINITE:
        raise np.linalg.LinAlgError("SVD did not converge")
    if status == posekernel.SINGULAR:
        raise np.linalg.LinAlgError("Singular matrix")
    return PoseEstimate(
        R_cam_from_world=R,
        t_cam_m=t,
        cov=cov,
        rms_px=float(rms),
        chi2=float(chi2),
        dof=int(obs.size - n_free),
        condition=float(cond),
        converged=bool(converged),
        n_iter=int(n_iter),
        held=tuple(held),
    )


def estimate_pose_robust(
    camera: CameraModel,
    ref_points_m: F64,
    ref_obs_xy_px: F64,
    ref_sigma_xy_px: F64,
    R0: F64 | None = None,
    t0: F64 | None = None,
    outlier_p: float = OUTLIER_P,
    **kwargs: Any,
) -> PoseEstimate:
    """Pose from r >= 2 reference targets, rejecting one disagreeing reference when r >= 3.

    Parameters
    ----------
    camera : CameraModel
    ref_points_m : (r, 2, 3) float
        Reconstructed reference corners (:func:`reconstruct_targets`).
    ref_obs_xy_px, ref_sigma_xy_px : (r, 2, 2) float
        Current corners and their (cleaned) uncertainties.
    R0, t0 : initial pose.
    outlier_p : float
        Tail probability of the chi-square residual test (weighted residuals).
    **kwargs
        Passed to :func:`estimate_pose`.

    Returns
    -------
    PoseEstimate with ``used`` / ``rejected`` / ``inconsistent`` set.
    """
    P = np.asarray(ref_points_m, dtype=np.float64)
    obs = np.asarray(ref_obs_xy_px, dtype=np.float64)
    sig = np.asarray(ref_sigma_xy_px, dtype=np.float64)
    r = P.shape[0]

    def fit(idx: list[int]) -> PoseEstimate:
        est = estimate_pose(
            camera, P[idx].reshape(-1, 3), obs[idx].reshape(-1, 2), sig[idx].reshape(-1, 2), R0, t0, **kwargs
        )
        est.used = list(idx)
        return est

    full = fit(list(range(r)))
    if r < 3 or full.dof <= 0 or full.chi2 <= chi2_limit(outlier_p, full.dof):
        return full
    best: PoseEstimate | None = None
    best_out = -1
    for k in range(r):
        sub = fit([j for j in range(r) if j != k])
        if best is None or sub.chi2 < best.chi2:
            best, best_out = sub, k
    assert best is not None
    if best.dof > 0 and best.chi2 <= chi2_limit(outlier_p, best.dof):
        best.rejected = [best_out]
        return best
    full.inconsistent = True
    return full


def solve_target_displacement(
    camera: CameraModel,
    R: F64,
    t: F64,
    points_m: F64,
    obs_xy_px: F64,
    sigma_xy_px: F64,
    pose_cov: F64 | None = None,
    out_of_plane: bool = True,
    n_iter: int = 6,
    dz_fixed_m: F64 | None = None,
    dz_var_m2: F64 | None = None,
) -> tuple[F64, F64]:
    """Each target's 3-D translation ``d`` from its two corners under a known pose (METHOD.md §4).

    Solves ``project(R (P_k + d) + t) = c_k`` for k = 0, 1 by Gauss-Newton (4 equations, 3 unknowns; the
    separation gives ``d_z``).

    Parameters
    ----------
    camera : CameraModel
    R, t : (3, 3), (3,) pose of the frame.
    points_m : (n, 2, 3) float
        Reference-frame corner points of the targets.
    obs_xy_px, sigma_xy_px : (n, 2, 2) float
        Current corners and their (cleaned) standard uncertainties.
    pose_cov : (6, 6) float or None
        Pose covariance to propagate (None: corner noise only).
    out_of_plane : bool
        False holds ``d_z = 0``.
    n_iter : int
    dz_fixed_m, dz_var_m2 : (n,) float or None
        Hold ``d_z`` at these values (e.g. a temporally smoothed out-of-plane estimate) with this variance, and
        solve only ``d_x, d_y``; the variance is propagated to them through d(d_xy)/d(d_z).

    Returns
    -------
    d_m : (n, 3) float, metres (d_z = NaN when ``out_of_plane`` is False).
    cov_m2 : (n, 3, 3) float, m^2 (NaN row/column for a held d_z).
    """
    arg = posekernel.as_arg
    P = arg(points_m, (-1, 2, 3))
    n = P.shape[0]
    obs = arg(obs_xy_px, (n, 4))
    w = 1.0 / arg(sigma_xy_px, (n, 4))
    fixed = dz_fixed_m is not None
    k = 3 if (out_of_plane and not fixed) else 2
    none = np.zeros(n)
    d, cov, status = posekernel.solve_targets(
        posekernel.camera_constants(camera),
        arg(R, (3, 3)),
        arg(t, (3,)),
        P,
        obs,
        w,
        _ZERO66 if pose_cov is None else arg(pose_cov, (6, 6)),
        pose_cov is not None,
        k,
        int(n_iter),
        fixed,
        arg(dz_fixed_m, (n,)) if fixed else none,
        dz_var_m2 is not None,
        none if dz_var_m2 is None else arg(dz_var_m2, (n,)),
    )
    if status == posekernel.SINGULAR:
        raise np.linalg.LinAlgError("Singular matrix")
    if not out_of_plane and not fixed:
        d[:, 2] = np.nan
    return d, cov


def reference_covariance(
    camera: CameraModel,
    points_m: F64,
    ref_sigma_xy_px: F64,
    ref_index: list[int],
    out_of_plane: bool = True,
    **kwargs: Any,
) -> F64:
    """Covariance ``(n, 3, 3)`` that the reference image's own corner noise adds to every later displacement.

    Evaluated at the reference pose (identity): the same expression as the per-frame covariance, with the
    reference image's uncertainties (first-order: ``d ~ h(c_i) - h(c_ref)``).
    """
    P = np.asarray(points_m, dtype=np.float64)
    sig = np.asarray(ref_sigma_xy_px, dtype=np.float64)
    obs = camera.project(P.reshape(-1, 3)).reshape(P.shape[0], 2, 2)
    pose = estimate_pose(
        camera, P[ref_index].reshape(-1, 3), obs[ref_index].reshape(-1, 2), sig[ref_index].reshape(-1, 2), **kwargs
    )
    _, cov = solve_target_displacement(camera, np.eye(3), np.zeros(3), P, obs, sig, pose.cov, out_of_plane)
    return cov
