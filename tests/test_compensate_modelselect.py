"""Model selection (METHOD.md §4): weakly observed quantities estimated only when the data show them; the default
never worse than the paper's method on a clear two-reference site; NaN + POSE_FAILED for an inconsistent pose;
the datum from OK frames only, averaged, and persisted."""

from __future__ import annotations

import numpy as np
import pytest
from compensate_scene import SLIDE, observe, pose, site, world_corners

from bridgecam.app.evaluate import clear_two_reference_scene, with_methods
from bridgecam.compensate import datum as datum_mod
from bridgecam.compensate.compensator import Compensator
from bridgecam.compensate.modelselect import WeakTest
from bridgecam.schemas.types import DispFlag, FrameObservations, TargetObservation, TargetStatus
from bridgecam.sim.scenarios import scene_site_config


def test_weak_test_holds_pure_noise_and_estimates_a_real_varying_signal() -> None:
    rng = np.random.default_rng(0)
    noise, signal = WeakTest(100), WeakTest(100)
    held = [noise.update(float(v), 1.0, 1.0) for v in rng.normal(0.0, 1.0, 400) + 1.5]  # + a datum-like offset
    # a motion whose mean square (8) is 4x the error variance of estimating it (frame 1 + datum 1)
    est = [signal.update(float(v), 1.0, 1.0) for v in rng.normal(0.0, 1.0, 400) + 4.0 * np.sin(np.arange(400) / 9)]
    assert sum(held) < 8 and sum(est[50:]) > 340


def _run(scene, site_cfg, noise_px, rng, step=3):
    comp = Compensator(site_cfg)
    idx = list(range(0, scene.n_frames, step))
    corners = scene.corners_series_px(idx)
    err: dict[str, list[tuple[float, float]]] = {}
    flags = set()
    for j, i in enumerate(idx):
        targets = {
            t: TargetObservation(t, TargetStatus.OK, c[j] + rng.normal(0, noise_px, (2, 2)), np.full((2, 2), noise_px))
            for t, c in corners.items()
        }
        res = comp.process(FrameObservations(i, scene.t_ns(i), targets))
        if j == 0:
            continue
        for d in res.displacements:
            if d.role == "measuring":
                true = scene.displacement_m(d.target_id, i) * 1e3
                err.setdefault(d.method, []).append((d.dx_mm - true[0], d.dy_mm - true[1]))
                if d.method == "full_pose":
                    flags.add(d.flags)
    return {m: np.sqrt(np.mean(np.square(v), axis=0)) for m, v in err.items()}, flags


def test_default_is_not_worse_than_the_paper_on_a_clear_two_reference_site() -> None:
    scene = clear_two_reference_scene(n_frames=300, seed=11)
    base = scene_site_config(scene)
    auto, flags = _run(scene, with_methods(base, "full_pose", ["paper"]), 0.005, np.random.default_rng(11))
    six, _ = _run(
        scene, with_methods(base, "full_pose", [], weak_components="estimate"), 0.005, np.random.default_rng(11)
    )
    assert np.all(auto["full_pose"] <= 1.05 * auto["paper"]), (auto["full_pose"], auto["paper"])
    assert np.all(six["full_pose"] > 3 * auto["paper"])  # the 6-DoF pose: roll and t_z noise reach the targets
    assert flags == {0}  # roll, t_z, d_z held throughout (no model bit set)


def test_real_roll_is_estimated_and_recorded_in_the_flags() -> None:
    cw = world_corners(SLIDE)
    comp = Compensator(site(["A", "B"], ["P1", "P2"]))
    comp.process(observe(cw, *pose(), 0))
    for i in range(1, 6):
        res = comp.process(observe(cw, *pose((0.0, 0.1 * i, 0.05 * i)), i))
    rec = [d for d in res.displacements if d.method == "full_pose" and d.target_id == "P1"][0]
    assert rec.flags & DispFlag.ROLL_ESTIMATED and abs(rec.dx_mm) < 1e-3 and abs(rec.dy_mm) < 1e-3


def test_inconsistent_two_reference_pose_is_nan_with_its_own_flag() -> None:
    cw = world_corners(SLIDE)
    comp = Compensator(site(["A", "B"], ["P1", "P2"]))
    comp.process(observe(cw, *pose(), 0, sigma_px=0.001))
    bent = dict(cw)
    bent["A"] = cw["A"] + np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.3]])  # one plate turned: its corners disagree
    res = comp.process(observe(bent, *pose(), 1, sigma_px=0.001))
    fp = [d for d in res.displacements if d.method == "full_pose"]
    assert all(np.isnan(d.dx_mm) and d.flags & DispFlag.POSE_FAILED for d in fp)
    assert any(k == "pose_failed" for k, _, _ in res.events)


def test_datum_uses_only_ok_frames_averaged_and_a_restart_from_the_saved_datum_keeps_the_zero(tmp_path) -> None:
    cw = world_corners(SLIDE)
    cfg = site(["A", "B"], ["P1", "P2"], datum_frames=3)
    rng = np.random.default_rng(4)
    comp = Compensator(cfg)
    comp.process(observe(cw, *pose(), 0, status={"P1": TargetStatus.DOUBTFUL}))  # not OK: not in the datum
    for i in range(1, 4):
        comp.process(observe(cw, *pose(), i, noise_px=0.01, rng=rng))
    (d,) = comp.datums.values()
    assert d.seqs == (1, 2, 3)
    path = tmp_path / "datum.json"
    datum_mod.write_state(path, comp.datums)
    again = Compensator(cfg, datums=datum_mod.read_state(path))
    frame = observe(cw, *pose((0, 0.2, 0)), 10, noise_px=0.01, rng=rng)
    a = {r.target_id: r for r in comp.process(frame).displacements if r.method == "full_pose"}
    b = {r.target_id: r for r in again.process(frame).displacements if r.method == "full_pose"}
    for tid in ("P1", "P2"):
        assert abs(a[tid].dx_mm - b[tid].dx_mm) <= 2 * a[tid].sigma_dx_mm
        assert abs(a[tid].dy_mm - b[tid].dy_mm) <= 2 * a[tid].sigma_dy_mm


def test_the_running_window_sums_equal_a_direct_computation_over_the_window() -> None:
    """WeakTest keeps sum v, sum v^2 and sum var over its ring instead of reducing the window every frame; they
    stay equal to the window's own mean and variance (to rounding) through wraps, skipped non-finite frames and
    values far from zero."""
    rng = np.random.default_rng(5)
    for window, offset in ((2, 0.0), (7, 1e-3), (300, 0.0), (50, 25.0)):
        w = WeakTest(window)
        for k in range(2000):
            value = offset + rng.normal(0.0, 1e-4) if rng.random() > 0.02 else float("nan")
            w.update(value, 1e-8 * rng.uniform(0.5, 2.0), 1e-9)
            m = w.count
            if m == 0:
                continue
            v, vf = w.values[:m], w.var_frame[:m]
            assert w._s / m == pytest.approx(v.mean(), rel=1e-9, abs=1e-15)
            assert w._sf / m == pytest.approx(vf.mean(), rel=1e-9)
            var = max(w._s2 / m - (w._s / m) ** 2, 0.0)
            assert var == pytest.approx(v.var(), rel=1e-6, abs=1e-12 * max(1.0, offset * offset))


def test_weak_test_estimates_pure_noise_with_a_datum_offset_in_under_one_percent_of_the_frames() -> None:
    # docs/method.md: with PERSIST_FRAMES = 1 about 0.8 % (each such frame costs at most the break-even)
    rng = np.random.default_rng(0)
    n_est = n = 0
    for _ in range(40):
        w = WeakTest(300, 6.0)
        offset = rng.normal(0.0, 1.0)  # the datum's own noise, one per run
        for v in rng.normal(0.0, 1.0, 2000) + offset:
            n_est += w.update(float(v), 1.0, 1.0)
            n += 1
    assert n_est / n < 0.01
