"""CameraModel.project_with_jacobian (METHOD.md §1): analytic pixels and d(pixel)/d(point) of the tilted model.

The analytic Jacobian replaces six projections of central differences in every Gauss-Newton step of the
full-pose compensation; it must agree with OpenCV's own derivatives (``cv2.projectPoints`` Jacobian w.r.t.
``tvec`` = w.r.t. the camera-frame point when ``rvec = 0``), with the finite differences of
:meth:`CameraModel.projection_jacobian`, and its pixels with :meth:`CameraModel.project`.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from bridgecam.schemas.camera import CameraModel

TILTED = CameraModel.from_physical(135.0, 3.45, 4096, 2160, 5.1, "right")


def _with_lens(cam: CameraModel, seed: int = 0) -> CameraModel:
    """The same camera with every distortion coefficient (radial, tangential, thin prism, tau_x) non-zero."""
    rng = np.random.default_rng(seed)
    dist = cam.dist.copy()
    dist[:12] = rng.normal(0.0, 0.05, 12)
    dist[12] = 0.01
    return CameraModel(K=cam.K, dist=dist, width_px=cam.width_px, height_px=cam.height_px)


CAMERAS = {
    "tilt-right": TILTED,
    "tilt-left": TILTED.with_tilt(7.0, "left"),
    "no-tilt": TILTED.with_tilt(0.0),
    "lens-distortion": _with_lens(TILTED),
}


def _points(n: int = 40, seed: int = 1) -> np.ndarray:
    """Camera-frame points across the field of view from 4 to 90 m."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(4.0, 90.0, n)
    return np.column_stack([rng.uniform(-0.05, 0.05, n) * z, rng.uniform(-0.03, 0.03, n) * z, z])


@pytest.mark.parametrize("name", list(CAMERAS))
def test_analytic_jacobian_equals_opencv_projectpoints_jacobian(name: str) -> None:
    cam = CAMERAS[name]
    p = _points()
    px, jac = cam.project_with_jacobian(p)
    img, jcv = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)
    jt = jcv[:, 3:6].reshape(-1, 2, 3)  # d(pixel)/d(tvec) = d(pixel)/d(point) at rvec = 0
    scale = np.abs(jt).max(axis=2, keepdims=True)
    assert np.max(np.abs(jac - jt) / scale) < 1e-9
    assert np.abs(px - img.reshape(-1, 2)).max() < 1e-9


@pytest.mark.parametrize("name", list(CAMERAS))
def test_analytic_jacobian_matches_central_differences_to_1e6_relative(name: str) -> None:
    cam = CAMERAS[name]
    p = _points()
    _, jac = cam.project_with_jacobian(p)
    fd = cam.projection_jacobian(p)
    # relative to each pixel row's magnitude (f/z): the small off-diagonal terms carry the FD rounding
    rel = np.abs(jac - fd) / np.abs(fd).max(axis=2, keepdims=True)
    assert rel.max() < 1e-6


@pytest.mark.parametrize("name", list(CAMERAS))
def test_pixels_of_project_with_jacobian_equal_project(name: str) -> None:
    cam = CAMERAS[name]
    p = _points()
    px, _ = cam.project_with_jacobian(p)
    assert np.abs(px - cam.project(p)).max() < 1e-9


def test_jacobian_has_the_pinhole_form_on_the_axis_without_tilt() -> None:
    cam = TILTED.with_tilt(0.0)
    _, jac = cam.project_with_jacobian(np.array([[0.0, 0.0, 50.0]]))
    expected = np.array([[cam.fx / 50.0, 0.0, 0.0], [0.0, cam.fy / 50.0, 0.0]])
    np.testing.assert_allclose(jac[0], expected, rtol=0, atol=1e-12)
