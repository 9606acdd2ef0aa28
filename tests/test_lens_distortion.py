"""A calibrated camera with lens distortion, end to end (issue 8 §4): the renderer draws the scene through the lens
(pixel centres mapped into the undistorted image, where the boards are exact polygons), and the full calibration
(K and 14 coefficients) in the site config drives detection's consumers: corners agree with the distorted truth,
both methods compensate, and the depth (so the mm per px) comes out right only with the lens terms."""

from __future__ import annotations

import numpy as np
import pytest

from bridgecam.app.evaluate import evaluate_scene, subsample, with_methods
from bridgecam.compensate.scale import target_depth_m
from bridgecam.schemas.site import parse_site
from bridgecam.sim.render import render, render_points
from bridgecam.sim.scenarios import get_scenario, scene_site_config
from bridgecam.sim.scene import SceneError


def test_points_sample_exactly_what_the_point_aperture_grid_renders() -> None:
    scene = get_scenario("bridge-model-point", n_frames=3, read_noise_dn=0.0, shot_noise_gain=0.0)
    boards = scene.boards(1)
    c = scene.truth(1).corners_xy_px["T2"][0]
    x0, y0 = int(c[0]) - 30, int(c[1]) - 20
    grid = render((40, 60), boards, scene.background_dn, origin_xy_px=(x0, y0), quantize=False, n_gl=1)
    ys, xs = np.mgrid[y0 : y0 + 40, x0 : x0 + 60]
    pts = render_points(np.column_stack([xs.ravel(), ys.ravel()]).astype(float), boards, scene.background_dn)
    np.testing.assert_allclose(pts.reshape(40, 60), grid, atol=1e-9)
    assert grid.max() - grid.min() > 100  # the window holds the corner, not only background


def test_a_lens_is_rendered_with_the_point_aperture_only() -> None:
    with pytest.raises(SceneError, match="pixel_aperture='point'"):
        get_scenario("lens-distortion", n_frames=10, pixel_aperture="area")


@pytest.fixture(scope="module")
def lens_run():
    scene = get_scenario("lens-distortion")
    site = with_methods(scene_site_config(scene), "full_pose", ["paper", "none"])
    frames = subsample(scene.n_frames, 6)
    return scene, site, frames, evaluate_scene(scene, site, frames, keep_observations=True)


def test_the_site_config_of_a_lens_scene_carries_the_full_calibration(lens_run) -> None:
    scene, site, _, _ = lens_run
    cal = site.camera.calibration
    assert cal is not None and len(cal.dist_coeffs) == 14
    np.testing.assert_array_equal(site.camera.model().dist, scene.camera.dist)
    assert scene.camera.has_lens_distortion


def test_detected_corners_match_the_distorted_truth(lens_run) -> None:
    scene, _, _, r = lens_run
    errs, lens_shift = [], []
    for o in r.observations:
        truth = scene.truth(o.seq).corners_xy_px
        for tid, t in o.targets.items():
            errs.append(t.corners_xy_px - truth[tid])
            lens_shift.append(np.abs(truth[tid] - scene._image_to_ideal(truth[tid])).max())
    e = np.asarray(errs)
    assert np.isfinite(e).all()
    assert np.sqrt(np.mean(e**2)) <= 0.01, np.sqrt(np.mean(e**2))  # px, against ~8 px of distortion
    assert np.abs(e.mean(axis=(0, 1))).max() <= 0.002
    assert max(lens_shift) > 8.0  # the lens is really in the image: T1 sits 9 px from the ideal projection


def test_both_methods_compensate_through_the_calibrated_lens(lens_run) -> None:
    _, _, frames, r = lens_run
    raw = r.rmse("none", "raw", skip_seqs={frames[0]})
    assert min(raw) > 1.0
    for method in ("full_pose", "paper"):
        cor = r.rmse(method, "cor", skip_seqs={frames[0]})
        assert max(cor) <= 0.02, (method, cor)
        assert r.nan_count(method) == 0


def test_the_depth_and_so_the_scale_come_out_right_only_with_the_lens_terms(lens_run) -> None:
    scene, site, _, r = lens_run
    data = site.model_dump(mode="json", exclude_none=True)
    data["camera"]["calibration"]["dist_coeffs"] = [0.0] * 12 + data["camera"]["calibration"]["dist_coeffs"][12:]
    no_lens = parse_site(data).camera.model()
    o = r.observations[0]
    with_lens, without = {}, {}
    for tid, t in o.targets.items():
        z = float(scene.target(tid).center_world_m[2])
        with_lens[tid] = float(target_depth_m(site.camera.model(), t.corners_xy_px)) / z - 1
        without[tid] = float(target_depth_m(no_lens, t.corners_xy_px)) / z - 1
    assert max(abs(v) for v in with_lens.values()) < 5e-4, with_lens
    assert abs(without["T1"]) > 0.01, without  # 1.6 % off at the image edge: mm per px off by as much
