"""Out-of-plane target motion (METHOD.md §4): detected from the data and corrected without lag by the default site
config (the d_z Kalman filter, :mod:`bridgecam.compensate.dzfilter`); a still target gains no noise; the clear
two-reference default never worse than the paper's method (issue 8)."""

from __future__ import annotations

from collections import deque

import numpy as np

from bridgecam.app.evaluate import with_methods
from bridgecam.compensate.compensator import Compensator, smooth_dz
from bridgecam.compensate.dzfilter import DzFilter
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


def _filter_run(z_m, t_s, sigma_m, offset_m, seed):
    """Feed ``z + offset + noise`` (the per-frame d_z: the datum's offset in every frame) to a DzFilter; also the
    causal 2 s local-linear smoother of the same values (the issue's shortest window)."""
    rng = np.random.default_rng(seed)
    f = DzFilter(float(t_s[0]), sigma_m**2)
    out, moving, smooth = [], [], []
    hist: deque[tuple[float, float, float]] = deque()
    for t, z in zip(t_s[1:], z_m[1:]):
        y = float(z + offset_m + rng.normal(0, sigma_m))
        out.append(f.update(float(t), y, sigma_m**2)[0])
        moving.append(f.moving)
        hist.append((float(t), y, sigma_m**2))
        while hist[0][0] < t - 2.0:
            hist.popleft()
        smooth.append(smooth_dz(hist, float(t))[0])
    return np.array(out), np.array(moving), f, np.array(smooth)


def test_the_dz_filter_follows_60_mm_at_0_3_hz_and_learns_part_of_the_datum_offset() -> None:
    t = np.arange(600) / 30.0  # 20 s at 30 fps, 2.4 mm per-frame noise (a plate ~30 m away, 0.004 px corners)
    z = 0.060 * np.sin(2 * np.pi * 0.3 * t + 1.0)
    z -= z[0]
    sigma = 2.4e-3
    errs, raws, smooth_errs = [], [], []
    for seed in range(6):
        offset = float(np.random.default_rng(100 + seed).normal(0, sigma))  # the datum frame's own noise
        est, moving, _, smooth = _filter_run(z, t, sigma, offset, seed)
        assert moving[20:].all()  # detected within 0.7 s, then estimated on every frame
        errs.append(est[30:] - z[31:])
        smooth_errs.append(smooth[30:] - z[31:])
        raws.append(np.full(len(z) - 31, offset))
    e = np.concatenate(errs)
    # below the per-frame estimate's error (its white noise + the datum offset it carries), and far below the lag
    # of a 2 s causal smoother (which real motion exposes)
    per_frame_rms = np.sqrt(sigma**2 + np.mean(np.concatenate(raws) ** 2))
    assert np.sqrt(np.mean(e**2)) < 0.75 * per_frame_rms
    assert np.sqrt(np.mean(e**2)) < 0.2 * np.sqrt(np.mean(np.concatenate(smooth_errs) ** 2))


def test_the_dz_filter_keeps_a_still_target_still_even_with_a_large_datum_offset() -> None:
    t = np.arange(1800) / 90.0
    for seed, offset_sigmas in ((1, 0.0), (2, 3.0), (3, -3.0)):
        _, moving, f, _ = _filter_run(np.zeros(1800), t, 2e-3, offset_sigmas * 2e-3, seed)
        assert not moving.any(), seed
        assert 0.8 < f.noise_scale < 1.25  # the measured scatter matches the reported noise


def test_the_dz_filter_measures_exact_corners_as_exact() -> None:
    t = np.arange(300) / 90.0
    z = 0.02 * np.sin(2 * np.pi * 0.2 * t) ** 2
    f = DzFilter(0.0, 1e-6)
    for ti, zi in zip(t[1:], z[1:]):
        f.update(float(ti), float(zi), 1e-6)  # reported 1 mm, exact values
    assert f.noise_scale < 0.02 and f.moving
    assert abs(f.dz[0] - z[-1]) < 1e-4  # 0.1 mm after 3 s: the bandwidth rises as the scatter falls


def _rmse(scene, recs, idx):
    err: dict[str, list[tuple[float, float]]] = {}
    for i, rec in zip(idx[1:], recs[1:]):
        for tid, d in rec.items():
            tr = scene.displacement_m(tid, i) * 1e3
            err.setdefault(tid, []).append((d.dx_mm - tr[0], d.dy_mm - tr[1]))
    return {tid: np.sqrt(np.mean(np.array(e) ** 2, axis=0)) for tid, e in err.items()}


def test_out_of_plane_motion_is_followed_by_the_default_without_lag() -> None:
    scene = get_scenario("out-of-plane-roll", n_frames=300)  # +-60 mm at 0.3 Hz, camera roll and t_z, 30 fps
    base = scene_site_config(scene)
    idx = list(range(300))
    auto_cfg = with_methods(base, "full_pose", ["paper"])  # the default site config
    # exact corners (the model error): every target and axis within 0.05 mm
    exact = _series(scene, auto_cfg, idx, 0.0, 4)
    assert max(float(v.max()) for v in _rmse(scene, exact, idx).values()) <= 0.05
    # 0.001 px corners: d_z estimated on every frame after the first few, and the filtered records well below the
    # per-frame estimate's error (the filter's noise, not the motion's lag)
    auto = _series(scene, auto_cfg, idx, 0.001, 4)
    per_frame = _series(scene, with_methods(base, "full_pose", [], out_of_plane=True), idx, 0.001, 4)
    assert all(d.flags & DispFlag.DZ_ESTIMATED for rec in auto[10:] for d in rec.values())
    ra, rp = _rmse(scene, auto, idx), _rmse(scene, per_frame, idx)
    assert all(float(np.max(ra[t] / rp[t])) < 1.0 for t in ra), (ra, rp)
    pooled = np.sqrt(np.mean([v**2 for v in ra.values()]) / np.mean([v**2 for v in rp.values()]))
    assert pooled < 0.8, (ra, rp)
    assert max(float(v.max()) for v in ra.values()) < 0.08


def test_a_still_target_gains_no_noise_from_the_default() -> None:
    scene = get_scenario("out-of-plane-roll", n_frames=300, target_z_amplitude_m=0.0)  # camera moves, plates not
    base = scene_site_config(scene)
    idx = list(range(300))
    auto = _series(scene, with_methods(base, "full_pose", []), idx, 0.004, 4)
    off = _series(scene, with_methods(base, "full_pose", [], out_of_plane=False), idx, 0.004, 4)
    assert not any(d.flags & DispFlag.DZ_ESTIMATED for rec in auto for d in rec.values())
    ra, ro = _rmse(scene, auto, idx), _rmse(scene, off, idx)
    assert all(float(np.max(ra[t] / ro[t])) <= 1.0 + 1e-9 for t in ra), (ra, ro)


def test_the_clear_two_reference_default_holds_roll_and_t_z_and_records_it() -> None:
    scene = get_scenario("clear-two-ref", n_frames=120)
    cfg = with_methods(scene_site_config(scene), "full_pose", ["paper"])
    recs = _series(scene, cfg, list(range(0, 120, 2)), 0.005, 11)
    bits = DispFlag.ROLL_ESTIMATED | DispFlag.TZ_ESTIMATED | DispFlag.DZ_ESTIMATED
    assert all(not (d.flags & bits) for rec in recs[1:] for d in rec.values())
