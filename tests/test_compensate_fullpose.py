"""Full-pose compensation (METHOD.md §4): reconstruction, pose, robust references, target solve, uncertainty."""

from __future__ import annotations

import numpy as np
import pytest
from compensate_scene import CAM, SLIDE, plate_corners, pose, world_corners

from bridgecam.compensate import fullpose, paper, scale

REFS = ["A", "B"]
IDS = list(SLIDE)


def _run(layout, R, t, refs, moves=None, noise=0.0, rng=None, sigma=0.01, out_of_plane=True):
    """Full-pose displacements (mm) of every target + the pose; also the paper's result and the uncorrected one."""
    ids = list(layout)
    cw = world_corners(layout)
    c0 = np.array([CAM.project_world(cw[i], *pose()) for i in ids])
    c1 = np.array(
        [CAM.project_world(cw[i] + (np.asarray(moves[i]) if moves and i in moves else 0.0), R, t) for i in ids]
    )
    if noise:
        c1 = c1 + rng.normal(0, noise, c1.shape)
    P = fullpose.reconstruct_targets(CAM, c0)
    sig = np.full(c1.shape, sigma)
    ri = [ids.index(r) for r in refs]
    est = fullpose.estimate_pose_robust(CAM, P[ri], c1[ri], sig[ri])
    d, cov = fullpose.solve_target_displacement(
        CAM, est.R_cam_from_world, est.t_cam_m, P, c1, sig, est.cov, out_of_plane
    )
    s = scale.scale_factor_mm_per_px(c0)
    M = scale.uncorrected_displacement_mm(scale.target_centre_xy_px(c1), scale.target_centre_xy_px(c0), s)
    g = paper.scheimpflug_gain(scale.target_centre_xy_px(c0), 4096, 2160, 135.0, 3.45, CAM.tau_y_rad)
    m = paper.paper_compensate(M[None], s, g, ri).m_mm[0]
    return d * 1e3, cov * 1e6, est, m, M


def test_reference_frame_reconstruction_is_exact() -> None:
    cw = world_corners(SLIDE)
    c0 = np.array([CAM.project_world(cw[i], *pose()) for i in IDS])
    np.testing.assert_allclose(fullpose.reconstruct_targets(CAM, c0), np.array([cw[i] for i in IDS]), atol=1e-12)


@pytest.mark.parametrize(
    "rot_deg, centre_m",
    [
        ((0, 0, 0), (0.01, 0, 0)),
        ((0, 0, 0), (0, 0.01, 0)),
        ((0, 0.3, 0), (0, 0, 0)),
        ((0.3, 0, 0), (0, 0, 0)),
        ((0.5, -1.0, 0.8), (0.01, -0.02, 0.03)),
    ],
    ids=["tx10mm", "ty10mm", "rot_y0.3", "rot_x0.3", "large-mixed"],
)
def test_full_pose_residual_below_0p01_percent_and_pose_recovered(rot_deg, centre_m) -> None:
    R, t = pose(rot_deg, centre_m)
    d, _, est, _, M = _run(SLIDE, R, t, REFS)
    meas = [1, 2]
    assert np.abs(d[meas, :2]).max() <= 1e-4 * np.abs(M[meas]).max()
    np.testing.assert_allclose(est.camera_centre_m, centre_m, atol=1e-6)
    np.testing.assert_allclose(est.R_cam_from_world, R, atol=1e-8)


@pytest.mark.parametrize(
    "rot_deg, centre_m, moves",
    [
        ((0, 0, 1.0), (0, 0, 0), None),  # camera roll
        ((0, 0, 0), (0, 0, 0.05), None),  # camera translation along z
        ((0, 0.1, 0), (0.002, 0, 0), {"P1": (0.0, 0.0, 0.05)}),  # out-of-plane target motion (+ a little camera motion)
    ],
    ids=["roll1deg", "tz50mm", "target-z50mm"],
)
def test_full_pose_handles_roll_z_motion_and_out_of_plane_where_paper_fails(rot_deg, centre_m, moves) -> None:
    R, t = pose(rot_deg, centre_m)
    d, _, _, m, _ = _run(SLIDE, R, t, REFS, moves)
    truth = np.zeros((4, 3))
    if moves:
        truth[IDS.index("P1")] = np.asarray(moves["P1"]) * 1e3
    meas = [1, 2]
    assert np.abs(d[meas] - truth[meas]).max() <= 0.01
    assert np.abs(m[meas] - truth[meas, :2]).max() > 0.1  # the paper's model ignores these motions


def test_two_references_conditioning_weakest_direction_is_z_translation() -> None:
    R, t = pose((0, 0.2, 0))
    _, _, est, _, _ = _run(SLIDE, R, t, REFS)
    assert np.isfinite(est.condition) and est.condition < 1e4
    sd = np.sqrt(np.diag(est.cov))
    assert np.argmax(sd[3:]) == 2  # t_z worst-determined translation


def test_depth_spread_ratio_flags_references_at_one_distance() -> None:
    same = np.array([plate_corners((-0.2, 0, 7.0)), plate_corners((0.2, 0, 7.05))])
    assert fullpose.depth_spread_ratio(same) < 0.02
    cw = world_corners(SLIDE)
    assert fullpose.depth_spread_ratio(np.array([cw["A"], cw["B"]])) > 0.2


def test_one_bad_reference_of_three_is_rejected_and_result_stays_correct() -> None:
    R, t = pose((0, 0.3, 0), (0.005, 0, 0))
    moves = {"P2": (0.004, -0.003, 0.0)}  # "P2" plays a third reference that moved (bad)
    d, _, est, _, _ = _run(SLIDE, R, t, ["A", "P2", "B"], moves)
    assert est.rejected == [1]
    assert est.used == [0, 2]
    assert np.abs(d[IDS.index("P1")]).max() < 1e-3
    # and without the bad one, three consistent references are all kept
    _, _, est_ok, _, _ = _run(SLIDE, R, t, ["A", "P2", "B"])
    assert est_ok.rejected == [] and not est_ok.inconsistent


def test_propagated_uncertainty_matches_monte_carlo() -> None:
    rng = np.random.default_rng(7)
    R, t = pose((0.1, 0.3, 0.2), (0.003, 0.002, 0.01))
    noise = 0.02
    samples = []
    pred = None
    for _ in range(200):
        d, cov, _, _, _ = _run(SLIDE, R, t, REFS, noise=noise, rng=rng, sigma=noise)
        samples.append(d)
        pred = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    assert pred is not None
    mc = np.array(samples).std(axis=0)
    for k in (1, 2):  # measuring targets, x, y, z
        np.testing.assert_allclose(mc[k], pred[k], rtol=0.2)


def test_without_out_of_plane_dz_is_held_and_reported_nan() -> None:
    R, t = pose((0, 0.3, 0))
    d, cov, _, _, _ = _run(SLIDE, R, t, REFS, out_of_plane=False)
    assert np.all(np.isnan(d[:, 2]))
    assert np.abs(d[1:3, :2]).max() < 1e-3
    assert np.all(np.isfinite(cov[:, :2, :2]))
