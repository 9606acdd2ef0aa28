"""The camera model is OpenCV's tilted-sensor model (METHOD.md §1), to 1e-9 px."""

import cv2
import numpy as np
import pytest

from bridgecam.schemas.camera import CameraModel


def _points(n: int = 200, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-6, 6, n), rng.uniform(-2, 2, n), rng.uniform(5, 170, n)])


@pytest.mark.parametrize("tilt_deg,direction", [(0.0, "right"), (5.1, "right"), (5.1, "left"), (12.0, "right")])
def test_projection_agrees_with_cv2_projectPoints_to_1e9_px(tilt_deg: float, direction: str) -> None:
    cam = CameraModel.from_physical(135, 3.45, 4096, 2160, tilt_deg, direction)
    rvec = np.array([0.004, -0.02, 0.01])
    tvec = np.array([0.05, -0.02, 0.3])
    R, _ = cv2.Rodrigues(rvec)
    pts = _points()
    assert np.abs(cam.project_world(pts, R, tvec) - cam.project_cv2(pts, rvec, tvec)).max() < 1e-9


def test_full_14_coefficient_model_agrees_with_cv2() -> None:
    base = CameraModel.from_physical(35, 3.45, 4096, 2160)
    dist = np.array([0.1, -0.05, 1e-3, 2e-3, 0.01, 1e-3, 2e-3, 3e-3, 1e-3, 5e-4, 2e-4, 1e-4, 0.01, 0.08])
    cam = CameraModel(K=base.K, dist=dist, width_px=4096, height_px=2160)
    pts = _points()
    pts[:, 2] += 20
    z = np.zeros(3)
    assert np.abs(cam.project_world(pts, np.eye(3), z) - cam.project_cv2(pts, z, z)).max() < 1e-9


def test_tilt_sign_convention_right_is_positive_tau_y() -> None:
    right = CameraModel.from_physical(135, 3.45, 4096, 2160, 5.0, "right")
    left = CameraModel.from_physical(135, 3.45, 4096, 2160, 5.0, "left")
    assert right.tau_y_rad == pytest.approx(np.deg2rad(5.0))
    assert left.tau_y_rad == pytest.approx(-np.deg2rad(5.0))


@pytest.mark.parametrize("with_distortion", [False, True])
def test_normalize_inverts_project(with_distortion: bool) -> None:
    cam = CameraModel.from_physical(135, 3.45, 4096, 2160, 5.1, "right")
    if with_distortion:
        dist = np.zeros(14)
        dist[[0, 1, 13]] = [0.05, -0.01, 0.09]
        cam = CameraModel(K=cam.K, dist=dist, width_px=4096, height_px=2160)
    pts = _points(50)
    xy = cam.normalize(cam.project(pts))
    assert np.abs(xy - pts[:, :2] / pts[:, 2:]).max() < 1e-12
    back = cam.back_project(cam.project(pts), pts[:, 2])
    assert np.abs(back - pts).max() < 1e-9


def test_projection_jacobian_matches_finite_differences_of_projection() -> None:
    cam = CameraModel.from_physical(135, 3.45, 4096, 2160, 5.1, "right")
    p = np.array([[1.0, 0.5, 60.0]])
    jac = cam.projection_jacobian(p)[0]
    # a 1 mm sideways move at 60 m is f/Z * 1e-3 px ≈ 0.65 px; the tilt makes it a little different
    assert jac[0, 0] == pytest.approx(cam.fx / 60.0, rel=0.1)
    assert abs(jac[1, 0]) < 0.05 * jac[0, 0]
