"""Scale factors and uncorrected displacement (METHOD.md §2, Eqs. 1-2; §4 "Separate x and y scale").

All functions are vectorised: a leading ``...`` axis may hold targets and/or frames. Corner arrays are
``(..., 2, 2)`` = (corner, xy) with corner 0 the left one; pixel centres at integer coordinates.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from bridgecam.schemas.camera import CameraModel

F64 = NDArray[np.float64]


def target_centre_xy_px(corners_xy_px: F64) -> F64:
    """Target centre = mean of its two X-corners (METHOD.md §1).

    Parameters
    ----------
    corners_xy_px : (..., 2, 2) float
        Corner positions, px.

    Returns
    -------
    (..., 2) float, px.
    """
    return np.asarray(corners_xy_px, dtype=np.float64).mean(axis=-2)


def corner_separation_px(corners_xy_px: F64) -> F64:
    """Pixel distance ``d_T`` between the two corners of each target, ``(...)``."""
    c = np.asarray(corners_xy_px, dtype=np.float64)
    return np.asarray(np.linalg.norm(c[..., 1, :] - c[..., 0, :], axis=-1), dtype=np.float64)


def scale_factor_mm_per_px(corners_ref_xy_px: F64, corner_spacing_mm: float = 100.0) -> F64:
    """Eq. 1: ``s_T = D / d_T`` (mm per px) from the reference image; the paper takes ``s_x = s_y = s_T``.

    Parameters
    ----------
    corners_ref_xy_px : (..., 2, 2) float
        Corners in the reference image, px.
    corner_spacing_mm : float
        D, the physical corner spacing (``Pattern.corner_spacing_mm``, 100 mm).

    Returns
    -------
    (...) float, mm/px; NaN where the corners are not finite or coincide.
    """
    d = corner_separation_px(corners_ref_xy_px)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = corner_spacing_mm / d
    return np.asarray(np.where(d > 0, s, np.nan), dtype=np.float64)


def uncorrected_displacement_mm(centre_xy_px: F64, centre_ref_xy_px: F64, scale_mm_per_px: F64) -> F64:
    """Eq. 2: ``M_T = s_T * (c_T(i) - c_T(ref))`` per axis.

    Parameters
    ----------
    centre_xy_px : (..., 2) float
        Target centre in frame i, px.
    centre_ref_xy_px : (..., 2) float
        Target centre in the reference image (broadcast against ``centre_xy_px``), px.
    scale_mm_per_px : (...) float
        ``s_T`` of Eq. 1 (or an array ``(..., 2)`` holding separate x/y scales).

    Returns
    -------
    (..., 2) float, mm.
    """
    s = np.asarray(scale_mm_per_px, dtype=np.float64)
    dc = np.asarray(centre_xy_px, dtype=np.float64) - np.asarray(centre_ref_xy_px, dtype=np.float64)
    if s.ndim == dc.ndim and s.shape[-1:] == (2,):
        return dc * s
    return dc * s[..., None]


def target_depth_m(camera: CameraModel, corners_xy_px: F64, corner_spacing_mm: float = 100.0) -> F64:
    """Depth ``z`` (m) of each target, assuming its plate is perpendicular to the optical axis.

    Both corners are then at the same depth ``z`` and ``D`` apart, so ``z = D / |n_1 - n_0|`` with ``n`` the
    normalised (tilt-removed) image coordinates of the corners (METHOD.md §4).

    Parameters
    ----------
    camera : CameraModel
    corners_xy_px : (..., 2, 2) float
    corner_spacing_mm : float

    Returns
    -------
    (...) float, m; NaN for non-finite corners.
    """
    c = np.asarray(corners_xy_px, dtype=np.float64)
    lead = c.shape[:-2]
    flat = c.reshape(-1, 2)
    ok = np.all(np.isfinite(flat), axis=1)
    n = np.full_like(flat, np.nan)
    if ok.any():
        n[ok] = camera.normalize(flat[ok])
    n = n.reshape(*lead, 2, 2)
    sep = np.linalg.norm(n[..., 1, :] - n[..., 0, :], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (corner_spacing_mm * 1e-3) / sep
    return np.asarray(np.where(sep > 0, z, np.nan), dtype=np.float64)


def back_project_corners_m(camera: CameraModel, corners_xy_px: F64, corner_spacing_mm: float = 100.0) -> F64:
    """Camera-frame 3-D corner points ``(..., 2, 3)`` (m), both corners at the depth of :func:`target_depth_m`."""
    c = np.asarray(corners_xy_px, dtype=np.float64)
    lead = c.shape[:-2]
    z = target_depth_m(camera, c, corner_spacing_mm)
    flat = c.reshape(-1, 2)
    zf = np.repeat(z.reshape(-1), 2)
    ok = np.all(np.isfinite(flat), axis=1) & np.isfinite(zf)
    out = np.full((flat.shape[0], 3), np.nan)
    if ok.any():
        out[ok] = camera.back_project(flat[ok], zf[ok])
    return out.reshape(*lead, 2, 3)


def camera_scale_xy_mm_per_px(camera: CameraModel, corners_ref_xy_px: F64, corner_spacing_mm: float = 100.0) -> F64:
    """Separate horizontal and vertical scale factors from the camera model (METHOD.md §4).

    The target is back-projected (depth from the corner separation, plate perpendicular to the optical axis)
    and ``s_x = 1 / (du/dX)``, ``s_y = 1 / (dv/dY)`` at its centre, from
    :meth:`CameraModel.projection_jacobian`. With a tilted sensor these differ from each other and from
    Eq. 1 by up to about ``tan(alpha) * |psi|`` (psi the off-axis angle).

    Parameters
    ----------
    camera : CameraModel
    corners_ref_xy_px : (..., 2, 2) float
    corner_spacing_mm : float

    Returns
    -------
    (..., 2) float, (s_x, s_y) in mm/px; NaN for non-finite input.
    """
    pts = back_project_corners_m(camera, corners_ref_xy_px, corner_spacing_mm)
    lead = pts.shape[:-2]
    centre = pts.mean(axis=-2).reshape(-1, 3)
    out = np.full((centre.shape[0], 2), np.nan)
    ok = np.all(np.isfinite(centre), axis=1)
    if ok.any():
        jac = camera.projection_jacobian(centre[ok])  # px per m
        out[ok, 0] = 1e3 / jac[:, 0, 0]
        out[ok, 1] = 1e3 / jac[:, 1, 1]
    return out.reshape(*lead, 2)
