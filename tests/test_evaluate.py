"""End-to-end evaluation (bridgecam.app.evaluate): rendered frames -> Tracker -> Compensator -> error vs exact truth."""

from __future__ import annotations

import numpy as np
import pytest

from bridgecam.app.evaluate import evaluate_scene, recompensate, subsample, with_methods, with_tilt
from bridgecam.sim.scenarios import get_scenario, scene_site_config


@pytest.fixture(scope="module")
def run():
    """Six frames spread over an outdoor run, all three methods, observations kept."""
    scene = get_scenario("outdoor-50-40")
    site = with_methods(scene_site_config(scene), "full_pose", ["paper", "none"])
    frames = subsample(scene.n_frames, 6)
    return scene, site, frames, evaluate_scene(scene, site, frames, keep_observations=True)


def test_compensation_reduces_the_camera_motion_error_end_to_end(run):
    _, _, frames, r = run
    raw = r.rmse("none", "raw", skip_seqs={frames[0]})
    assert min(raw) > 0.5  # the camera shakes by millimetres: the uncorrected error is large
    for method in ("full_pose", "paper"):
        cor = r.rmse(method, "cor", skip_seqs={frames[0]})
        assert np.all(np.isfinite(cor)), method
        assert cor[0] < raw[0] and cor[1] < raw[1], (method, cor, raw)
    assert r.nan_count("full_pose") == 0 and not r.lost_frames


def test_recompensate_reproduces_the_run_from_kept_observations(run):
    scene, site, frames, r = run
    assert [o.seq for o in r.observations] == frames
    again = recompensate(r.observations, site, scene)
    for key, e in r.errors.items():
        assert again.errors[key].cor_x == e.cor_x and again.errors[key].cor_y == e.cor_y, key


def test_recompensate_with_another_tilt_changes_the_paper_results(run):
    scene, site, _, r = run
    tilted = with_tilt(site, site.camera.tilt_deg + 2.0)
    assert tilted.camera.tilt_deg == pytest.approx(site.camera.tilt_deg + 2.0)
    other = recompensate(r.observations, tilted, scene)
    diffs = [abs(a - b) for k, e in r.errors.items() if k[1] == "paper" for a, b in zip(e.cor_x, other.errors[k].cor_x)]
    assert max(diffs) > 0.0  # the Scheimpflug gain g_T depends on the configured tilt


def test_skip_seqs_leaves_out_the_reference_frame(run):
    _, _, frames, r = run
    all_x = r.rmse("none", "raw")[0]
    skipped_x = r.rmse("none", "raw", skip_seqs={frames[0]})[0]
    n = len(frames)
    # the reference frame's error is zero, so leaving it out raises the RMSE by sqrt(n / (n - 1))
    assert skipped_x == pytest.approx(all_x * np.sqrt(n / (n - 1)), rel=1e-9)
