"""Out-of-plane target motion (METHOD.md §4): detected from the data and corrected without lag by the default site
config; the clear two-reference default never worse than the paper's method (issue 8)."""

from __future__ import annotations

import numpy as np

from bridgecam.app.evaluate import with_methods
from bridgecam.compensate.compensator import Compensator
from bridgecam.compensate.modelselect import WeakTest
from bridgecam.schemas.types import DispFlag, FrameObservations, TargetObservation, TargetStatus
from bridgecam.sim.scenarios import get_scenario, scene_site_config


def test_a_strong_motion_is_estimated_within_a_few_frames_and_pure_noise_is_held() -> None:
    rng = np.random.default_rng(3)
    moving, still = WeakTest(300), WeakTest(300)
    t = np.arange(200)
    est = [moving.update(float(v), 1.0, 1.0) for v in 30.0 * np.sin(2 * np.pi * t / 100) + rng.normal(0, 1, 200)]
    held = [still.update(float(v), 1.0, 1.0) for v in rng.normal(0, 1, 200)]
    assert all(est[6:]) and not any(held)


def _series(scene, cfg, idx, noise_px, seed):
    rng = np.random.default_rng(seed)
    comp = Compensator(cfg)
    corners = scene.corners_series_px(idx)
    out = []
    for j, i in enumerate(idx):
        targets = {
            t: TargetObservation(t, TargetStatus.OK, c[j] + rng.normal(0, noise_px, (2, 2)), np.full((2, 2), noise_px))
            for t, c in corners.items()
        }
        res = comp.process(FrameObservations(i, scene.t_ns(i), targets))
        out.append({d.target_id: d for d in res.displacements if d.role == "measuring" and d.method == "full_pose"})
    return out


def test_out_of_plane_motion_is_tracked_without_lag_by_the_default() -> None:
    scene = get_scenario("out-of-plane-roll", n_frames=60)
    base = scene_site_config(scene)
    idx = list(range(60))
    auto = _series(scene, with_methods(base, "full_pose", ["paper"]), idx, 0.002, 4)  # the default site config
    per_frame = _series(scene, with_methods(base, "full_pose", [], out_of_plane=True), idx, 0.002, 4)
    # each plate's d_z is estimated from the data once its motion stands out of the corner-separation noise (a few
    # frames; T2, whose first excursion is ~3 sigma, within 12) and then on every frame, with no
    # smoothing (so no lag): the records are then the per-frame estimate's
    first = {tid: min(k for k in range(60) if auto[k][tid].flags & DispFlag.DZ_ESTIMATED) for tid in auto[0]}
    assert max(first.values()) <= 12 and min(first.values()) <= 6, first
    for k in range(24, 60):
        for tid, d in auto[k].items():
            assert d.flags & DispFlag.DZ_ESTIMATED, (k, tid)
            assert abs(d.dx_mm - per_frame[k][tid].dx_mm) < 1e-9 and abs(d.dy_mm - per_frame[k][tid].dy_mm) < 1e-9
    # no lag: the error does not follow the motion (the paper's method, which ignores d_z, leaves mm)
    err = np.array(
        [
            (d.dx_mm - scene.displacement_m(tid, i)[0] * 1e3, d.dy_mm - scene.displacement_m(tid, i)[1] * 1e3)
            for i, rec in zip(idx[24:], auto[24:])
            for tid, d in rec.items()
        ]
    )
    sig = np.array([(d.sigma_dx_mm, d.sigma_dy_mm) for rec in auto[24:] for d in rec.values()])
    assert np.sqrt(np.mean((err / sig) ** 2)) < 2.0  # errors at the propagated noise, no lag term


def test_the_clear_two_reference_default_holds_roll_and_t_z_and_records_it() -> None:
    scene = get_scenario("clear-two-ref", n_frames=120)
    cfg = with_methods(scene_site_config(scene), "full_pose", ["paper"])
    recs = _series(scene, cfg, list(range(0, 120, 2)), 0.005, 11)
    bits = DispFlag.ROLL_ESTIMATED | DispFlag.TZ_ESTIMATED | DispFlag.DZ_ESTIMATED
    assert all(not (d.flags & bits) for rec in recs[1:] for d in rec.values())
