"""Tilt self-check: estimate the sensor tilt alpha from the data (METHOD.md §4 "Tilt self-check").

Principle: each target's two X-corners are level (same world y) and at the same depth (plate facing the
camera). In normalised, tilt-removed coordinates the segment joining them is then horizontal up to the
camera roll ``rho`` (common to all targets of a frame). A wrong tilt leaves a perspective shear: with the
sensor tilted about the vertical axis a level segment at normalised height ``y_n`` appears with a slope of
about ``y_n * tan(tau_y)``, so a tilt error ``e`` makes the segment angles vary across targets by about
``y_n * e``. The estimate minimises, over the signed ``tau_y`` and one roll per frame,
``sum_f,T w_fT (theta_fT(tau_y) - rho_f)^2`` with ``theta`` the segment angle in normalised coordinates and
``w = 1/sigma_theta^2``.

It needs targets at different image heights; its standard uncertainty is about
``sigma_theta / (std(y_n) sqrt(n))``. When that exceeds ``max_sigma_deg`` the estimate is NaN with a reason
instead of a wrong number. Caveat: a plate yawed by ``beta`` about the vertical (not facing the camera)
produces the same slope pattern as a tilt error of ``beta`` (``y_n sin(beta)``): the check assumes the same
plate orientation as the depth reconstruction, so use the reference image (camera at rest).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize_scalar

from bridgecam.schemas.camera import CameraModel

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class TiltEstimate:
    """Result of :func:`estimate_tilt`; angles in degrees, ``tau_y_deg`` signed in OUR convention
    (``> 0`` = ``tilt_direction="right"``)."""

    tau_y_deg: float
    sigma_deg: float
    n_targets: int
    reason: str = ""  # why the estimate is NaN, empty otherwise

    @property
    def tilt_deg(self) -> float:
        return abs(self.tau_y_deg)

    @property
    def direction(self) -> str:
        return "right" if self.tau_y_deg >= 0 else "left"


def _with_tau(camera: CameraModel, tau_y_rad: float) -> CameraModel:
    dist = camera.dist.copy()
    dist[13] = tau_y_rad
    return CameraModel(K=camera.K.copy(), dist=dist, width_px=camera.width_px, height_px=camera.height_px)


def _angles(camera: CameraModel, corners: F64) -> F64:
    flat = corners.reshape(-1, 2)
    n = camera.normalize(flat).reshape(corners.shape)
    d = n[..., 1, :] - n[..., 0, :]
    return np.asarray(np.arctan2(d[..., 1], d[..., 0]), dtype=np.float64)


def estimate_tilt(
    camera: CameraModel,
    corners_xy_px: F64,
    sigma_xy_px: F64 | None = None,
    max_sigma_deg: float = 0.2,
    search_deg: float = 15.0,
) -> TiltEstimate:
    """Estimate the signed sensor tilt ``tau_y`` from level targets.

    Parameters
    ----------
    camera : CameraModel
        The configured camera (its ``tau_y`` is only the starting point of the search).
    corners_xy_px : (F, n, 2, 2) or (n, 2, 2) float
        Corners of n targets in F frames (NaN rows are ignored).
    sigma_xy_px : same shape or None
        Corner standard uncertainties (0.05 px when None/NaN, floored at 1e-3 px).
    max_sigma_deg : float
        Return NaN with a reason when the standard uncertainty exceeds this.
    search_deg : float
        Search range ``|tau_y| <= search_deg``.

    Returns
    -------
    TiltEstimate
    """
    c = np.asarray(corners_xy_px, dtype=np.float64)
    if c.ndim == 3:
        c = c[None]
    sig = np.full(c.shape, 0.05) if sigma_xy_px is None else np.asarray(sigma_xy_px, dtype=np.float64).reshape(c.shape)
    sig = np.maximum(np.where(np.isfinite(sig), sig, 0.05), 1e-3)
    ok = np.all(np.isfinite(c), axis=(2, 3))
    n_targets = int(ok.sum(axis=1).max()) if ok.size else 0
    frames = ok.sum(axis=1) >= 2
    if not frames.any():
        return TiltEstimate(np.nan, np.nan, n_targets, "fewer than two usable targets in any frame")
    c, sig, ok = c[frames], sig[frames], ok[frames]
    sep = np.linalg.norm(c[..., 1, :] - c[..., 0, :], axis=-1)
    sig_theta = np.sqrt(sig[..., 0, 1] ** 2 + sig[..., 1, 1] ** 2) / np.where(sep > 0, sep, np.nan)
    w = np.where(ok, 1.0 / np.where(ok, sig_theta, 1.0) ** 2, 0.0)
    c_filled = np.where(ok[..., None, None], c, 0.0)

    def resid(tau: float) -> F64:
        th = _angles(_with_tau(camera, tau), c_filled)
        rho = np.sum(w * th, axis=1, keepdims=True) / np.sum(w, axis=1, keepdims=True)
        return np.asarray(np.where(ok, th - rho, 0.0), dtype=np.float64)

    def cost(tau: float) -> float:
        return float(np.sum(w * resid(tau) ** 2))

    lim = np.deg2rad(search_deg)
    grid = np.linspace(-lim, lim, 61)
    costs = [cost(g) for g in grid]
    k = int(np.argmin(costs))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    opt = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-9})
    tau = float(opt.x)
    h = 1e-5
    dr = (resid(tau + h) - resid(tau - h)) / (2 * h)
    info = float(np.sum(w * dr**2))
    sigma = float(np.rad2deg(1.0 / np.sqrt(info))) if info > 0 else float("inf")
    if not np.isfinite(sigma) or sigma > max_sigma_deg:
        return TiltEstimate(
            np.nan,
            sigma,
            n_targets,
            f"tilt too weakly determined (standard uncertainty {sigma:.3g} deg > {max_sigma_deg:g} deg): "
            "targets need more spread in image height or closer range",
        )
    if abs(abs(tau) - lim) < 1e-6:
        return TiltEstimate(np.nan, sigma, n_targets, f"tilt estimate at the search limit {search_deg:g} deg")
    return TiltEstimate(float(np.rad2deg(tau)), sigma, n_targets)


def tilt_mismatch(estimate: TiltEstimate, camera: CameraModel, tolerance_deg: float) -> bool:
    """True when a determined estimate disagrees with the configured signed tilt by more than the tolerance."""
    if not np.isfinite(estimate.tau_y_deg):
        return False
    return bool(abs(estimate.tau_y_deg - np.rad2deg(camera.tau_y_rad)) > tolerance_deg)
