"""The stateful Compensator (METHOD.md §2-4): records, reference frame, NaN + flags, events, tilt, haze, sigma."""

from __future__ import annotations

import math

import numpy as np
from compensate_scene import SLIDE, observe, pose, site, world_corners

from bridgecam.compensate.compensator import Compensator
from bridgecam.schemas.types import DispFlag, TargetStatus

CW = world_corners(SLIDE)
TILTED_LAYOUT = {"A": (-0.22, 0.12, 6.1), "P1": (-0.06, -0.10, 6.7), "P2": (0.09, 0.05, 7.3), "B": (0.25, -0.14, 7.9)}


def _rec(res, target, method):
    (d,) = [d for d in res.displacements if d.target_id == target and d.method == method]
    return d


def test_one_record_per_target_unit_method_and_reference_residual_near_zero() -> None:
    comp = Compensator(site(["A", "B"], ["P1", "P2"], method="full_pose", also=["paper", "none"]))
    comp.process(observe(CW, *pose(), 0))
    res = comp.process(observe(CW, *pose((0, 0.3, 0), (0.004, 0.002, 0)), 1))
    keys = [(d.target_id, d.unit_id, d.method) for d in res.displacements]
    assert len(keys) == len(set(keys)) == 4 * 3
    assert {m.method for m in res.motion} == {"paper", "full_pose"}
    for tid in ("A", "B"):
        for m in ("paper", "full_pose"):
            r = _rec(res, tid, m)
            assert r.role == "reference" and abs(r.dx_mm) < 1e-4 and abs(r.dy_mm) < 1e-4
    none = _rec(res, "P1", "none")
    assert none.dx_mm == none.raw_dx_mm and abs(none.dx_mm) > 10  # "none" = Eq. 2 only
    fp = _rec(res, "P1", "full_pose")
    assert abs(fp.dx_mm) < 1e-3 and abs(fp.dy_mm) < 1e-3
    assert np.isnan(fp.dz_mm)  # out-of-plane correction is off by default: d_z is not estimated
    assert fp.raw_dx_mm == none.raw_dx_mm
    assert fp.scale_x_mm_per_px != fp.scale_y_mm_per_px  # camera-model scales (tilted sensor)
    assert 0 < fp.sigma_dx_mm < 0.1 and fp.flags == 0
    motion = next(m for m in res.motion if m.method == "full_pose")
    assert math.isclose(motion.delta_x_mm, 4.0, abs_tol=1e-3)
    assert math.isclose(motion.rot_y_deg, -0.3, abs_tol=1e-6)  # camera orientation change R^T about y


def test_reference_frame_waits_for_a_complete_unit_and_reset_reference() -> None:
    comp = Compensator(site(["A", "B"], ["P1", "P2"]))
    res = comp.process(observe(CW, *pose(), 0, status={"P2": TargetStatus.NOT_ACQUIRED}))
    assert all(math.isnan(d.dx_mm) and d.flags & DispFlag.REFERENCE_MISSING for d in res.displacements)
    assert comp.reference_seq == {"u1": None}
    R, t = pose((0, 0.2, 0))
    comp.process(observe(CW, R, t, 1))  # this (moved) frame becomes the reference
    assert comp.reference_seq == {"u1": 1}
    res = comp.process(observe(CW, R, t, 2, moves_m={"P1": (0.002, 0, 0)}))
    assert math.isclose(_rec(res, "P1", "full_pose").dx_mm, 2.0, abs_tol=1e-3)
    comp.reset_reference()
    assert comp.reference_seq == {"u1": None}
    res = comp.process(observe(CW, R, t, 3, moves_m={"P1": (0.002, 0, 0)}))
    assert comp.reference_seq == {"u1": 3} and abs(_rec(res, "P1", "full_pose").dx_mm) < 1e-9


def test_lost_target_gives_nan_and_flag_never_its_last_value_and_events() -> None:
    comp = Compensator(site(["A", "B"], ["P1", "P2"], also=["paper"]))
    comp.process(observe(CW, *pose(), 0))
    comp.process(observe(CW, *pose(), 1, moves_m={"P1": (0.003, 0, 0)}))
    res = comp.process(observe(CW, *pose(), 2, status={"P1": TargetStatus.LOST}))
    for m in ("full_pose", "paper"):
        r = _rec(res, "P1", m)
        assert math.isnan(r.dx_mm) and math.isnan(r.raw_dx_mm) and r.flags & DispFlag.TARGET_LOST
        assert not math.isnan(_rec(res, "P2", m).dx_mm)
    assert ("target_lost", "P1") in [(k, s) for k, s, _ in res.events]
    res = comp.process(observe(CW, *pose(), 3, status={"P1": TargetStatus.DOUBTFUL}))
    r = _rec(res, "P1", "full_pose")
    assert math.isnan(r.dx_mm) and r.flags & DispFlag.TARGET_DOUBTFUL
    res = comp.process(observe(CW, *pose(), 4))
    assert ("target_recovered", "P1") in [(k, s) for k, s, _ in res.events]
    assert abs(_rec(res, "P1", "full_pose").dx_mm) < 1e-6


def test_unit_without_two_usable_references_gives_nan_reference_missing() -> None:
    comp = Compensator(site(["A", "B"], ["P1", "P2"], also=["paper", "none"]))
    comp.process(observe(CW, *pose(), 0))
    res = comp.process(observe(CW, *pose(), 1, status={"B": TargetStatus.OUT_OF_IMAGE}))
    for m in ("full_pose", "paper"):
        r = _rec(res, "P1", m)
        assert math.isnan(r.dx_mm) and r.flags & DispFlag.REFERENCE_MISSING
    assert not math.isnan(_rec(res, "P1", "none").dx_mm)  # uncorrected still available
    assert "reference_missing" in [k for k, _, _ in res.events]


def test_degenerate_unit_flags_and_reports_once_never_a_number() -> None:
    layout = {"A": (-0.2, 0.0, 7.0), "P1": (0.0, 0.0, 7.5), "B": (0.2, 0.0, 7.05)}
    cw = world_corners(layout)
    comp = Compensator(site(["A", "B"], ["P1"], also=["paper"]))
    res0 = comp.process(observe(cw, *pose(), 0))
    res1 = comp.process(observe(cw, *pose((0, 0.1, 0)), 1))
    for m in ("full_pose", "paper"):
        r = _rec(res1, "P1", m)
        assert math.isnan(r.dx_mm) and r.flags & DispFlag.DEGENERATE_UNIT
    kinds = [k for k, _, _ in res0.events + res1.events]
    assert kinds.count("degenerate_unit") == 1


def test_three_references_one_bad_is_flagged_and_still_correct() -> None:
    comp = Compensator(site(["A", "P2", "B"], ["P1"]))
    comp.process(observe(CW, *pose(), 0))
    res = comp.process(observe(CW, *pose((0, 0.3, 0), (0.005, 0, 0)), 1, moves_m={"P2": (0.004, -0.003, 0.0)}))
    r = _rec(res, "P1", "full_pose")
    assert r.flags & DispFlag.REFERENCE_DISAGREES
    assert abs(r.dx_mm) < 1e-3 and abs(r.dy_mm) < 1e-3
    assert _rec(res, "P2", "full_pose").flags & DispFlag.REFERENCE_DISAGREES
    assert ("reference_disagrees", "P2") in [(k, s) for k, s, _ in res.events]


def test_tilt_self_check_detects_one_degree_misconfiguration() -> None:
    cw = world_corners(TILTED_LAYOUT)  # targets spread in image height; true tilt 5.1 deg right
    bad = Compensator(site(["A", "B"], ["P1", "P2"], tilt_deg=6.1))
    res = bad.process(observe(cw, *pose(), 0))
    assert "tilt_mismatch" in [k for k, _, _ in res.events]
    assert all(d.flags & DispFlag.TILT_MISMATCH for d in res.displacements)
    assert math.isclose(res.motion[0].tilt_estimate_deg, 5.1, abs_tol=0.05)
    good = Compensator(site(["A", "B"], ["P1", "P2"], tilt_deg=5.1))
    res = good.process(observe(cw, *pose(), 0))
    assert "tilt_mismatch" not in [k for k, _, _ in res.events]
    assert not any(d.flags & DispFlag.TILT_MISMATCH for d in res.displacements)
    # targets all at one height: too weakly determined -> not checked, no false alarm
    flat = Compensator(site(["A", "B"], ["P1", "P2"], tilt_deg=6.1))
    res = flat.process(observe(CW, *pose(), 0))
    assert "tilt_unchecked" in [k for k, _, _ in res.events] and "tilt_mismatch" not in [k for k, _, _ in res.events]


def test_haze_flag_from_reference_jitter() -> None:
    rng = np.random.default_rng(5)
    comp = Compensator(site(["A", "B"], ["P1", "P2"]), haze_window_frames=20, haze_threshold_mm=0.1)
    comp.process(observe(CW, *pose(), 0))
    quiet = [comp.process(observe(CW, *pose((0, 0.01 * i, 0)), i, noise_px=0.005, rng=rng)) for i in range(1, 25)]
    assert not any(d.flags & DispFlag.HAZE for d in quiet[-1].displacements)
    hazy = [comp.process(observe(CW, *pose(), i, noise_px=2.0, rng=rng)) for i in range(25, 50)]
    assert "haze" in [k for r in hazy for k, _, _ in r.events]
    assert all(d.flags & DispFlag.HAZE for d in hazy[-1].displacements)


def test_reported_sigma_matches_monte_carlo_with_noisy_reference_image() -> None:
    rng = np.random.default_rng(11)
    R, t = pose((0.1, 0.3, 0.1), (0.003, 0.001, 0.0))
    noise = 0.02
    vals, sig = [], []
    for _ in range(120):
        comp = Compensator(site(["A", "B"], ["P1", "P2"], also=["paper"]))
        comp.process(observe(CW, *pose(), 0, noise_px=noise, sigma_px=noise, rng=rng))
        res = comp.process(observe(CW, R, t, 1, noise_px=noise, sigma_px=noise, rng=rng))
        vals.append([[_rec(res, "P1", m).dx_mm, _rec(res, "P1", m).dy_mm] for m in ("full_pose", "paper")])
        sig.append([[_rec(res, "P1", m).sigma_dx_mm, _rec(res, "P1", m).sigma_dy_mm] for m in ("full_pose", "paper")])
    mc = np.array(vals).std(axis=0)
    pred = np.array(sig).mean(axis=0)
    np.testing.assert_allclose(mc, pred, rtol=0.2)


def test_smoothed_out_of_plane_follows_a_linear_trend_without_lag_and_averages_noise() -> None:
    from collections import deque

    from bridgecam.compensate.compensator import smooth_dz

    rng = np.random.default_rng(1)
    t = np.arange(200) / 90.0
    truth = 0.01 + 0.02 * t  # m, a slow drift along the bridge
    noisy = truth + rng.normal(0, 0.005, t.size)
    hist = deque((float(a), float(b), 0.005**2) for a, b in zip(t, noisy))
    z, var = smooth_dz(hist, float(t[-1]))
    assert abs(z - truth[-1]) < 4 * np.sqrt(var)
    assert np.sqrt(var) < 0.005 / 4  # far better than one frame
    assert smooth_dz(deque([(0.0, float("nan"), 1.0)]), 0.0)[0] != smooth_dz(deque([(0.0, 0.1, 1.0)]), 0.0)[0]
