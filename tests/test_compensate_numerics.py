"""Numerics of the fast compensation path (METHOD.md §3-4): convergence at far range, warm starts, the
rotation helpers, the cached paper operator and the out-of-plane history buffer.

The far-range layout is the outdoor geometry (references at 50 and 70 m, a measuring target at 60 m) where a
pose is seen through ~2e7 whitened px per radian: the Gauss-Newton update cannot get below ~1e-8 whitened
units there, so a convergence test tighter than that floor reports "not converged" (and LARGE_UNCERTAINTY) by
chance.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from compensate_scene import CAM, observe, pose, site, world_corners
from scipy.spatial.transform import Rotation

from bridgecam.compensate import fullpose, paper, scale
from bridgecam.compensate.compensator import Compensator, _DzHistory, smooth_dz
from bridgecam.schemas.types import DispFlag

FAR = {"A": (-1.6, 0.4, 50.0), "P": (0.3, 0.2, 60.0), "B": (2.2, -0.3, 70.0)}
CW = world_corners(FAR)


def _far_frame(rot_deg, centre_m, noise_px, rng):
    c0 = np.array([CAM.project_world(CW[k], *pose()) for k in ("A", "B")])
    c1 = np.array([CAM.project_world(CW[k], *pose(rot_deg, centre_m)) for k in ("A", "B")])
    c1 = c1 + rng.normal(0.0, noise_px, c1.shape)
    return fullpose.reconstruct_targets(CAM, c0), c1, np.full(c1.shape, 0.004)


@pytest.mark.parametrize("noise_px", [0.0, 0.01])
def test_far_range_pose_converges_and_a_warm_start_needs_fewer_steps_for_the_same_pose(noise_px) -> None:
    rng = np.random.default_rng(7)
    P, c1, sig = _far_frame((0.01, -0.02, 0.005), (0.002, -0.001, 0.003), noise_px, rng)
    cold = fullpose.estimate_pose_robust(CAM, P, c1, sig)
    assert cold.converged and cold.n_iter <= 5
    warm = fullpose.estimate_pose_robust(CAM, P, c1, sig, cold.R_cam_from_world, cold.t_cam_m)
    assert warm.converged and warm.n_iter <= 2
    np.testing.assert_allclose(warm.R_cam_from_world, cold.R_cam_from_world, rtol=0, atol=1e-14)
    np.testing.assert_allclose(warm.t_cam_m, cold.t_cam_m, rtol=0, atol=1e-12)


def test_far_range_noisy_frames_are_not_flagged_large_uncertainty() -> None:
    comp = Compensator(site(["A", "B"], ["P"], also=["paper"]))
    rng = np.random.default_rng(3)
    comp.process(observe(CW, *pose(), 0, sigma_px=0.01))
    for i in range(1, 12):
        R, t = pose((0.002 * i, -0.003 * i, 0.001), (0.0005 * i, 0.0, -0.001 * i))
        res = comp.process(observe(CW, R, t, i, sigma_px=0.01, noise_px=0.01, rng=rng))
        fp = [d for d in res.displacements if d.method == "full_pose"]
        assert len(fp) == 3 and all(np.isfinite(d.dx_mm) for d in fp)
        assert all(d.flags & DispFlag.LARGE_UNCERTAINTY == 0 for d in fp), [d.flags for d in fp]


@pytest.mark.parametrize("angle_rad", [0.0, 1e-12, 3e-5, 2e-3, 0.4, 2.0, 2.8, 3.1])
def test_rotation_helpers_agree_with_scipy(angle_rad) -> None:
    rng = np.random.default_rng(int(angle_rad * 1e6) + 1)
    axis = rng.normal(size=3)
    w = axis / np.linalg.norm(axis) * angle_rad
    R = fullpose.rotation_from_rotvec(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        fullpose.rotvec_from_rotation(R), Rotation.from_matrix(R).as_rotvec(), rtol=0, atol=1e-14
    )
    np.testing.assert_allclose(fullpose.rotvec_from_rotation(R), w, rtol=0, atol=1e-12)


@pytest.mark.parametrize("refs", [[0, 3], [0, 2, 3]])
def test_cached_paper_operator_reproduces_paper_compensate_exactly(refs) -> None:
    rng = np.random.default_rng(5)
    s = np.array([1.0, 1.1, 1.2, 1.3])
    gain = 1.0 + rng.uniform(0.0, 0.05, (4, 2))
    M = rng.normal(0.0, 3.0, (6, 4, 2))
    sol = paper.paper_compensate(M, s, gain, refs)
    op = paper.paper_operator(s, gain, refs)
    m, k, delta = paper.apply_paper(op, M)
    assert np.array_equal(m, sol.m_mm) and np.array_equal(k, sol.k_px) and np.array_equal(delta, sol.delta_mm)
    sm = rng.uniform(0.01, 0.1, (4, 2))
    assert np.array_equal(paper.paper_sigma_from_operator(op, sm), paper.paper_sigma_mm(sm, sol.weights, refs))
    with pytest.raises(paper.DegenerateUnitError):
        paper.paper_operator(np.ones(4), np.ones((4, 2)), refs)


def test_dz_history_keeps_the_window_and_smooths_like_the_tuple_history() -> None:
    rng = np.random.default_rng(2)
    window_s = 0.5
    hist = _DzHistory(capacity=4)  # small: forces both compaction and growth
    ref: deque[tuple[float, float, float]] = deque()
    for i in range(300):
        t_s = i / 90.0 + (0.2 if i > 150 else 0.0)  # a gap drops many rows at once
        row = (t_s, float(rng.normal(0.01, 0.002)), 4e-6)
        hist.append(*row, t_s - window_s)
        ref.append(row)
        while ref and ref[0][0] < t_s - window_s:
            ref.popleft()
        assert np.array_equal(hist.rows(), np.array(ref))
        assert smooth_dz(hist.rows(), t_s) == smooth_dz(ref, t_s)


def test_scale_and_reconstruction_are_unchanged_by_the_fast_path() -> None:
    # the reference-frame constants still use CameraModel.projection_jacobian (finite differences)
    c0 = np.array([CAM.project_world(CW[k], *pose()) for k in FAR])
    sxy = scale.camera_scale_xy_mm_per_px(CAM, c0)
    centre = fullpose.reconstruct_targets(CAM, c0).mean(axis=1)
    _, jac = CAM.project_with_jacobian(centre)
    np.testing.assert_allclose(sxy[:, 0], 1e3 / jac[:, 0, 0], rtol=1e-8)
    np.testing.assert_allclose(sxy[:, 1], 1e3 / jac[:, 1, 1], rtol=1e-8)
