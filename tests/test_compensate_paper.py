"""Scale factors (Eqs. 1-2, separate x/y scale) and the paper's two-reference compensation (METHOD.md §2-3)."""

from __future__ import annotations

import numpy as np
import pytest
from compensate_scene import CAM, SLIDE, plate_corners, pose, world_corners

from bridgecam.compensate import paper, scale


def _project(corners_w: dict[str, np.ndarray], R: np.ndarray, t: np.ndarray, ids: list[str]) -> np.ndarray:
    return np.array([CAM.project_world(corners_w[i], R, t) for i in ids])


def _paper_on_scene(
    layout: dict[str, tuple[float, float, float]],
    R: np.ndarray,
    t: np.ndarray,
    refs: list[str],
    literal: bool = False,
    cam=CAM,
):
    ids = list(layout)
    cw = world_corners(layout)
    c0 = np.array([cam.project_world(cw[i], *pose()) for i in ids])
    c1 = np.array([cam.project_world(cw[i], R, t) for i in ids])
    s = scale.scale_factor_mm_per_px(c0)
    M = scale.uncorrected_displacement_mm(scale.target_centre_xy_px(c1), scale.target_centre_xy_px(c0), s)
    g = paper.scheimpflug_gain(scale.target_centre_xy_px(c0), 4096, 2160, 135.0, 3.45, cam.tau_y_rad, literal)
    sol = paper.paper_compensate(M[None], s, g, [ids.index(r) for r in refs])
    meas = [k for k, i in enumerate(ids) if i not in refs]
    return M[meas], sol.m_mm[0, meas]


def test_eq1_scale_is_spacing_over_pixel_distance() -> None:
    corners = np.array([[[100.0, 50.0], [400.0, 450.0]], [[0.0, 0.0], [0.0, 0.0]]])
    s = scale.scale_factor_mm_per_px(corners, 100.0)
    assert s[0] == pytest.approx(100.0 / 500.0)
    assert np.isnan(s[1])  # coincident corners: not a number, not an exception


def test_eq2_uncorrected_displacement_is_scale_times_centre_shift() -> None:
    M = scale.uncorrected_displacement_mm(np.array([[12.0, -3.0]]), np.array([[10.0, 1.0]]), np.array([0.25]))
    np.testing.assert_allclose(M, [[0.5, -1.0]])


def test_depth_and_back_projection_from_corner_separation_are_exact() -> None:
    cw = plate_corners((0.3, -0.1, 7.3))
    px = CAM.project_world(cw, *pose())
    assert scale.target_depth_m(CAM, px) == pytest.approx(7.3, rel=1e-12)
    np.testing.assert_allclose(scale.back_project_corners_m(CAM, px), cw, atol=1e-12)


def test_camera_scale_xy_matches_projected_1mm_moves_and_differs_with_tilt() -> None:
    cw = plate_corners((-0.3, 0.12, 6.1))  # left of centre: there s_x/s_y - 1 = -0.83 % at 5.1 deg tilt
    px = CAM.project_world(cw, *pose())
    sx, sy = scale.camera_scale_xy_mm_per_px(CAM, px)
    centre = cw.mean(axis=0)
    du = np.diff(CAM.project(np.array([centre - [5e-4, 0, 0], centre + [5e-4, 0, 0]]))[:, 0])[0]  # px per mm
    dv = np.diff(CAM.project(np.array([centre - [0, 5e-4, 0], centre + [0, 5e-4, 0]]))[:, 1])[0]
    assert sx == pytest.approx(1.0 / du, rel=1e-6)
    assert sy == pytest.approx(1.0 / dv, rel=1e-6)
    assert abs(sx / sy - 1.0) > 5e-3  # tilted sensor: horizontal and vertical magnification differ
    untilted = CAM.with_tilt(0.0)
    sx0, sy0 = scale.camera_scale_xy_mm_per_px(
        untilted, untilted.project_world(plate_corners((0.0, 0.0, 6.1)), *pose())
    )
    assert sx0 == pytest.approx(sy0, rel=1e-9)


def test_hand_worked_two_reference_example() -> None:
    # x: q = s g = 0.1, 0.2 (A, B); K = (1.5 - 1.0) / (0.2 - 0.1) = 5 px; Delta = 1.0 - 0.1*5 = 0.5 mm;
    #    P: m = 2.0 - 0.5 - 0.15*5 = 0.75 mm
    # y: g = 1.02, 1.05, 1.03 -> q = 0.102, 0.21, 0.1545; K = (0.84 - 0.3) / 0.108 = 5; Delta = 0.3 - 0.51 = -0.21;
    #    P: m = 1.0 + 0.21 - 0.1545*5 = 0.4375 mm
    s = np.array([0.1, 0.2, 0.15])
    g = np.array([[1.0, 1.02], [1.0, 1.05], [1.0, 1.03]])
    M = np.array([[[1.0, 0.3], [1.5, 0.84], [2.0, 1.0]]])
    sol = paper.paper_compensate(M, s, g, [0, 1])
    np.testing.assert_allclose(sol.k_px[0], [5.0, 5.0])
    np.testing.assert_allclose(sol.delta_mm[0], [0.5, -0.21])
    np.testing.assert_allclose(sol.m_mm[0, 2], [0.75, 0.4375])
    np.testing.assert_allclose(sol.m_mm[0, :2], 0.0, atol=1e-15)  # references: residual 0


def test_gain_formula_and_our_sign_convention() -> None:
    c = np.array([[2048.0 + 1000.0, 1080.0 - 500.0], [2048.0 - 800.0, 1080.0 + 300.0]])
    a = np.deg2rad(5.1)
    phx = np.arctan(np.array([1000.0, 800.0]) * 3.45e-3 / 135.0)
    phy = np.arctan(np.array([500.0, 300.0]) * 3.45e-3 / 135.0)
    # our tau_y > 0 ("right") is the paper's "left": sigma = -1 on the right half, +1 on the left half
    g = paper.scheimpflug_gain(c, 4096, 2160, 135.0, 3.45, +a)
    np.testing.assert_allclose(g[:, 0], 1 / np.cos(phx + np.array([-1, 1]) * a))
    np.testing.assert_allclose(g[:, 1], 1 / np.cos(phy + np.array([-1, 1]) * a))
    lit = paper.scheimpflug_gain(c, 4096, 2160, 135.0, 3.45, +a, literal=True)
    np.testing.assert_allclose(lit[:, 0], 1 / np.cos(phx + np.array([1, -1]) * a))


@pytest.mark.parametrize("direction", ["right", "left"])
def test_our_sigma_convention_beats_the_literal_reading_under_rotation(direction: str) -> None:
    cam = CAM.with_tilt(5.1, direction)
    layout = {"A": (-0.25, 0.0, 6.1), "P": (0.02, 0.0, 9.5), "B": (0.45, 0.0, 7.9)}  # P off the reference line
    R, t = pose((0.0, 0.3, 0.0))
    _, ours = _paper_on_scene(layout, R, t, ["A", "B"], literal=False, cam=cam)
    _, lit = _paper_on_scene(layout, R, t, ["A", "B"], literal=True, cam=cam)
    assert abs(ours[0, 0]) < 0.5 * abs(lit[0, 0])


@pytest.mark.parametrize(
    "rot_deg, centre_m",
    [
        ((0, 0, 0), (0.01, 0, 0)),
        ((0, 0, 0), (0, 0.01, 0)),
        ((0, 0.3, 0), (0, 0, 0)),
        ((0.3, 0, 0), (0, 0, 0)),
        ((0, 1.0, 0), (0, 0, 0)),
    ],
    ids=["tx10mm", "ty10mm", "rot_y0.3", "rot_x0.3", "rot_y1"],
)
def test_paper_residual_below_0p1_percent_on_slide_table(rot_deg, centre_m) -> None:
    R, t = pose(rot_deg, centre_m)
    M, m = _paper_on_scene(SLIDE, R, t, ["A", "B"])
    uncorrected = np.abs(M).max()
    assert uncorrected > 5.0
    assert np.abs(m).max() <= 1e-3 * uncorrected


def test_vectorised_over_frames_equals_frame_by_frame() -> None:
    rng = np.random.default_rng(1)
    M = rng.normal(0, 3, (5, 4, 2))
    s = np.array([0.15, 0.17, 0.19, 0.2])
    g = 1.0 + rng.uniform(0, 0.01, (4, 2))
    allf = paper.paper_compensate(M, s, g, [0, 3]).m_mm
    for f in range(5):
        np.testing.assert_allclose(allf[f], paper.paper_compensate(M[f], s, g, [0, 3]).m_mm[0])


def test_three_references_least_squares_reduces_to_exact_when_consistent() -> None:
    R, t = pose((0, 0.3, 0), (0.004, 0, 0))
    ids = list(SLIDE)
    cw = world_corners(SLIDE)
    c0 = _project(cw, *pose(), ids)
    c1 = _project(cw, R, t, ids)
    s = scale.scale_factor_mm_per_px(c0)
    M = scale.uncorrected_displacement_mm(scale.target_centre_xy_px(c1), scale.target_centre_xy_px(c0), s)
    g = paper.scheimpflug_gain(scale.target_centre_xy_px(c0), 4096, 2160, 135.0, 3.45, CAM.tau_y_rad)
    m = paper.paper_compensate(M, s, g, [0, 2, 3]).m_mm[0]
    assert np.abs(m[1]).max() < 1e-3 * np.abs(M).max()


def test_degenerate_unit_raises_typed_error() -> None:
    s = np.array([0.15, 0.1502, 0.2])
    g = np.ones((3, 2))
    with pytest.raises(paper.DegenerateUnitError, match="degenerate"):
        paper.paper_compensate(np.zeros((1, 3, 2)), s, g, [0, 1], degenerate_ratio_min=0.02)
    with pytest.raises(paper.DegenerateUnitError):
        paper.check_unit(np.array([[0.1, 0.1]]), 0.02)  # one reference only
    paper.paper_compensate(np.zeros((1, 3, 2)), s, g, [0, 2], degenerate_ratio_min=0.02)  # fine


def test_paper_sigma_propagation_matches_monte_carlo() -> None:
    rng = np.random.default_rng(3)
    s = np.array([0.15, 0.2, 0.17])
    g = np.ones((3, 2))
    sig = np.array([[0.01, 0.02], [0.03, 0.01], [0.02, 0.02]])
    sol = paper.paper_compensate(np.zeros((1, 3, 2)), s, g, [0, 1])
    pred = paper.paper_sigma_mm(sig, sol.weights, [0, 1])
    M = rng.normal(0, 1, (4000, 3, 2)) * sig
    mc = paper.paper_compensate(M, s, g, [0, 1]).m_mm.std(axis=0)
    np.testing.assert_allclose(mc[2], pred[2], rtol=0.05)
