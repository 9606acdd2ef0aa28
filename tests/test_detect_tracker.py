"""Frame-to-frame tracking of targets (bridgecam.detect.tracker / frameview) on rendered frames."""

from __future__ import annotations

import numpy as np
import pytest

from bridgecam.detect.frameview import FrameDtypeError, FrameShapeError, FullFrame, RoiFrame
from bridgecam.detect.tracker import Tracker
from bridgecam.schemas.site import SiteConfig, parse_site
from bridgecam.schemas.types import TargetStatus
from bridgecam.sim.render import board_facing, render

H, W = 360, 720
CENTRES = [np.array([180.0, 180.0]), np.array([520.0, 170.0])]
SQUARE = 60.0


def _site(hints: bool = True, **detect: float) -> SiteConfig:
    targets = []
    for k, c in enumerate(CENTRES):
        t: dict[str, object] = {"id": f"T{k}", "role": "reference"}
        if hints:
            t["approx_xy_px"] = (float(c[0]) + 12.0, float(c[1]) - 9.0)
        targets.append(t)
    return parse_site(
        {
            "bridge": "b",
            "camera": {"focal_length_mm": 50, "pixel_pitch_um": 3.45, "width_px": W, "height_px": H, "tilt_deg": 5},
            "targets": targets,
            "units": [{"id": "u", "references": ["T0", "T1"]}],
            "detect": detect,
        }
    )


def _frame(offsets, rng, occlude: int | None = None):
    boards = [
        board_facing(c + o, SQUARE, black_dn=30, white_dn=220, blur_sigma_px=1.0) for c, o in zip(CENTRES, offsets)
    ]
    img = render((H, W), boards, read_noise_dn=2.0, rng=rng)
    if occlude is not None:  # a passing vehicle covers the whole target
        cx, cy = (CENTRES[occlude] + offsets[occlude]).astype(int)
        img[cy - 80 : cy + 80, cx - 120 : cx + 120] = 95
    return img, [b.inner_corners_px() for b in boards]


def _err(obs, truth) -> float:
    return float(np.max(np.abs(obs.corners_xy_px - truth)))


def test_acquires_from_approximate_positions_and_tracks_slow_motion_subpixel():
    rng = np.random.default_rng(0)
    tr = Tracker(_site())
    for seq in range(5):
        offs = [np.array([0.37 * seq, -0.21 * seq]), np.array([-0.15 * seq, 0.4 * seq])]
        img, truth = _frame(offs, rng)
        fo = tr.process(FullFrame(img), seq, 1000 * seq)
        assert fo.seq == seq and fo.t_capture_ns == 1000 * seq
        for k in range(2):
            o = fo.targets[f"T{k}"]
            assert o.status is TargetStatus.OK
            assert _err(o, truth[k]) < 0.03
            assert np.all(o.sigma_xy_px < 0.02) and np.all(o.contrast_dn > 150)
    assert tr.state() == {"T0": "OK", "T1": "OK"}


def test_survives_a_60px_jump_between_frames():
    rng = np.random.default_rng(1)
    tr = Tracker(_site())
    offs = [np.zeros(2), np.zeros(2)]
    img, _ = _frame(offs, rng)
    tr.process(img, 0, 0)
    offs = [np.array([60.0, 12.0]), np.array([-8.0, -55.0])]
    img, truth = _frame(offs, rng)
    fo = tr.process(img, 1, 0)
    for k in range(2):
        assert fo.targets[f"T{k}"].status is TargetStatus.OK
        assert _err(fo.targets[f"T{k}"], truth[k]) < 0.03


def test_occlusion_gives_lost_with_nan_then_reacquires():
    rng = np.random.default_rng(2)
    tr = Tracker(_site())
    zero = [np.zeros(2), np.zeros(2)]
    statuses = []
    for seq in range(6):
        img, truth = _frame(zero, rng, occlude=0 if seq in (2, 3) else None)
        fo = tr.process(img, seq, 0)
        o = fo.targets["T0"]
        statuses.append(o.status)
        if o.status is TargetStatus.LOST:
            assert np.all(np.isnan(o.corners_xy_px)) and not o.usable  # never the last value
        else:
            assert _err(o, truth[0]) < 0.03
        assert fo.targets["T1"].status is TargetStatus.OK
    ok, lost = TargetStatus.OK, TargetStatus.LOST
    assert statuses == [ok, ok, lost, lost, ok, ok]


def test_roi_frames_give_the_same_corners_as_full_frames():
    rng = np.random.default_rng(3)
    full, roi = Tracker(_site()), Tracker(_site())
    for seq in range(3):
        offs = [np.array([0.5 * seq, 0.2 * seq]), np.array([0.1 * seq, -0.3 * seq])]
        img, _ = _frame(offs, rng)
        regions = roi.rois()
        assert {r[0] for r in regions} == {"T0", "T1"} and all(w * h < H * W for _, _, _, w, h in regions)
        crops = [(x0, y0, img[y0 : y0 + h, x0 : x0 + w].copy()) for _, x0, y0, w, h in regions]
        a = full.process(FullFrame(img), seq, 0)
        b = roi.process(RoiFrame(crops, (H, W)), seq, 0)
        for k in a.targets:
            assert b.targets[k].status is TargetStatus.OK
            np.testing.assert_allclose(b.targets[k].corners_xy_px, a.targets[k].corners_xy_px, atol=1e-5)


def test_roi_margin_narrows_while_the_prediction_holds_and_widens_after_a_jump():
    """Steady tracking asks for one tight window per corner; a jump widens the margin again, lossless."""
    rng = np.random.default_rng(6)
    tr = Tracker(_site(roi_margin_px=40, roi_min_margin_px=3))
    R = tr._half_window(SQUARE)
    statuses, margins, areas = [], [], []
    for seq in range(30):
        shift = 0.2 * seq + (20.0 if seq >= 20 else 0.0)  # slow drift, then a 20 px jump of T0 at frame 20
        img, truth = _frame([np.array([shift, 0.0]), np.array([0.1 * seq, 0.0])], rng)
        regions = tr.rois()
        crops = [(x0, y0, img[y0 : y0 + h, x0 : x0 + w].copy()) for _, x0, y0, w, h in regions]
        fo = tr.process(RoiFrame(crops, (H, W)) if seq else FullFrame(img), seq, 0)
        statuses.append(fo.targets["T0"].status)
        margins.append(tr.roi_margin_px("T0"))
        areas.append(sum(w * h for tid, _, _, w, h in tr.rois() if tid == "T0"))
        if fo.targets["T0"].status is TargetStatus.OK:
            assert _err(fo.targets["T0"], truth[0]) < 0.05
    assert margins[5] == 40  # settling after acquisition: the widest margin
    assert margins[19] == 3  # the prediction holds: the narrowest
    # two corner windows (each at most 2 (R + 2 + 3) + 2 px wide), not the box around the target
    assert areas[19] <= 2 * (2 * (R + 2 + 3) + 2) ** 2 and areas[19] < areas[5] / 2
    assert 20 < 40 + R  # the jump stays inside the window of the widest margin only ...
    lost_after_jump = [s for s in statuses[20:] if s is not TargetStatus.OK]
    assert margins[21] == 40  # ... and a jump (or a loss) widens it again
    assert statuses[-1] is TargetStatus.OK and len(lost_after_jump) <= 1


def test_a_50_px_shock_costs_no_frame_when_capture_still_holds_it():
    """Tight regions, then a 50 px jump: detect fetches the jump-search region of the same frame and measures it."""
    rng = np.random.default_rng(7)
    tr = Tracker(_site(roi_margin_px=40, roi_min_margin_px=3))
    fetched = []
    for seq in range(26):
        shift = 0.1 * seq + (50.0 if seq >= 20 else 0.0)
        img, truth = _frame([np.array([shift, 0.0]), np.array([0.0, 0.1 * seq])], rng)
        crops = [(x0, y0, img[y0 : y0 + h, x0 : x0 + w].copy()) for _, x0, y0, w, h in tr.rois()]

        def fetch(region, img=img):  # what capture answers from the frame it holds
            x0, y0, w, h = region
            fetched.append(region)
            return [(x0, y0, img[y0 : y0 + h, x0 : x0 + w].copy())]

        view = RoiFrame(crops, (H, W), fetch=fetch) if seq else FullFrame(img)
        fo = tr.process(view, seq, 0)
        for k in range(2):
            assert fo.targets[f"T{k}"].status is TargetStatus.OK, (seq, k)
            assert _err(fo.targets[f"T{k}"], truth[k]) < 0.05
        if seq == 19:
            assert tr.roi_margin_px("T0") == 3 and not fetched  # steady: tight windows, nothing fetched
    assert fetched  # the jump was measured from fetched pixels ...
    assert tr.roi_margin_px("T0") == 40  # ... and the margin widened again


def test_without_the_frame_held_a_shock_costs_one_frame_only():
    rng = np.random.default_rng(8)
    tr = Tracker(_site(roi_margin_px=40, roi_min_margin_px=3))
    statuses = []
    for seq in range(26):
        shift = 0.1 * seq + (50.0 if seq >= 20 else 0.0)
        img, _ = _frame([np.array([shift, 0.0]), np.zeros(2)], rng)
        crops = [(x0, y0, img[y0 : y0 + h, x0 : x0 + w].copy()) for _, x0, y0, w, h in tr.rois()]
        view = RoiFrame(crops, (H, W), fetch=lambda region: None) if seq else FullFrame(img)
        statuses.append(tr.process(view, seq, 0).targets["T0"].status)
    assert statuses[20] is TargetStatus.LOST and all(s is TargetStatus.OK for s in statuses[21:])


def test_acquires_without_configured_positions_from_the_whole_frame():
    rng = np.random.default_rng(4)
    tr = Tracker(_site(hints=False))
    img, truth = _frame([np.zeros(2), np.zeros(2)], rng)
    fo = tr.process(img, 0, 0)
    for k in range(2):  # assigned left to right
        assert fo.targets[f"T{k}"].status is TargetStatus.OK
        assert _err(fo.targets[f"T{k}"], truth[k]) < 0.03


def test_target_moving_out_of_the_image_is_out_of_image():
    rng = np.random.default_rng(5)
    tr = Tracker(_site())
    status = None
    for seq in range(12):
        offs = [np.array([-16.0 * seq, 0.0]), np.zeros(2)]
        img, _ = _frame(offs, rng)
        fo = tr.process(img, seq, 0)
        status = fo.targets["T0"].status
        if status is TargetStatus.OUT_OF_IMAGE:
            assert np.all(np.isnan(fo.targets["T0"].corners_xy_px))
            break
        assert status is TargetStatus.OK
    assert status is TargetStatus.OUT_OF_IMAGE


def test_quality_thresholds_mark_doubtful():
    rng = np.random.default_rng(6)
    tr = Tracker(_site(max_sigma_px=0.001))  # tighter than the ~0.004 px this frame allows
    img, truth = _frame([np.zeros(2), np.zeros(2)], rng)
    fo = tr.process(img, 0, 0)
    assert fo.targets["T0"].status is TargetStatus.DOUBTFUL
    assert fo.targets["T0"].usable and _err(fo.targets["T0"], truth[0]) < 0.03


def test_rejects_frames_of_the_wrong_size_shape_or_dtype():
    tr = Tracker(_site())
    with pytest.raises(FrameShapeError):
        tr.process(np.zeros((H, W + 1), np.uint8), 0, 0)
    with pytest.raises(FrameShapeError):
        tr.process(np.zeros((H, W, 2), np.uint8), 0, 0)
    with pytest.raises(FrameShapeError):
        tr.process(np.zeros((W,), np.uint8), 0, 0)
    with pytest.raises(FrameDtypeError):
        tr.process(np.zeros((H, W), np.int32), 0, 0)
    with pytest.raises(FrameDtypeError):
        tr.process(np.zeros((H, W), bool), 0, 0)
    with pytest.raises(FrameShapeError):
        RoiFrame([(W - 10, 0, np.zeros((20, 20), np.uint8))], (H, W))
    with pytest.raises(ValueError):  # both are ValueErrors for callers that do not care which
        tr.process([[0]], 0, 0)  # type: ignore[arg-type]


def test_bgr_and_uint16_frames_are_accepted():
    rng = np.random.default_rng(7)
    img, truth = _frame([np.zeros(2), np.zeros(2)], rng)
    bgr = np.repeat(img[:, :, None], 3, axis=2)
    fo = Tracker(_site()).process(bgr, 0, 0)
    assert _err(fo.targets["T0"], truth[0]) < 0.03
    fo16 = Tracker(_site()).process(img.astype(np.uint16) * 256, 0, 0)
    assert _err(fo16.targets["T0"], truth[0]) < 0.03


def test_corrupt_frames_give_lost_not_exceptions():
    rng = np.random.default_rng(8)
    tr = Tracker(_site())
    img, _ = _frame([np.zeros(2), np.zeros(2)], rng)
    tr.process(img, 0, 0)
    for seq, bad in enumerate([np.full((H, W), np.nan), np.zeros((H, W), np.uint8), np.full((H, W), np.inf)], 1):
        fo = tr.process(bad, seq, 0)
        assert all(o.status is TargetStatus.LOST and not o.usable for o in fo.targets.values())
    img, truth = _frame([np.zeros(2), np.zeros(2)], rng)
    fo = tr.process(img, 9, 0)
    assert fo.targets["T1"].status is TargetStatus.OK and _err(fo.targets["T1"], truth[1]) < 0.03


@pytest.mark.parametrize("bits", [10, 12, 16, 0], ids=["10-bit", "12-bit", "16-bit", "float-0-1"])
def test_10_12_16_bit_and_float_frames_are_acquired_and_tracked(bits):
    """Contrast thresholds are in 8-bit DN and scale with the frames' full scale: no silent NOT_ACQUIRED."""
    from bridgecam.sim.optics import Sensor

    rng = np.random.default_rng(9)
    sensor = Sensor(bits=bits, read_noise_dn=2.0)
    tr = Tracker(_site())
    for seq in range(3):
        boards = [board_facing(c, SQUARE, black_dn=30, white_dn=220, blur_sigma_px=1.0) for c in CENTRES]
        img = sensor.expose(render((H, W), boards, quantize=False), rng)
        fo = tr.process(img, seq, 0)
        for k, b in enumerate(boards):
            o = fo.targets[f"T{k}"]
            assert o.status is TargetStatus.OK, (bits, seq, o.status)
            assert _err(o, b.inner_corners_px()) < 0.03
    assert tr.dn_scale == pytest.approx(1 / 255 if bits == 0 else (2**bits - 1) / 255)


def test_contrast_threshold_of_a_float_frame_is_in_8_bit_units():
    """A float frame in [0, 1] with a 10-DN-equivalent contrast is below min_contrast_dn = 15 (8-bit DN)."""
    from bridgecam.sim.optics import Sensor

    rng = np.random.default_rng(10)
    boards = [board_facing(c, SQUARE, black_dn=110, white_dn=122, blur_sigma_px=1.0) for c in CENTRES]
    img = Sensor(bits=0, read_noise_dn=0.3).expose(render((H, W), boards, quantize=False), rng)
    tr = Tracker(_site(min_contrast_dn=8.0))
    fo = tr.process(img, 0, 0)
    assert all(o.status is TargetStatus.OK for o in fo.targets.values())
    tr2 = Tracker(_site(min_contrast_dn=20.0))
    fo2 = tr2.process(img, 0, 0)
    assert all(o.status is not TargetStatus.OK for o in fo2.targets.values())


def test_a_long_gap_in_frame_numbers_predicts_the_last_position_not_velocity_times_the_gap():
    """A restarted capture continues its numbering above a reserved block (services/capture/seqstate.py): the
    next frame may be 1,000 numbers on. 0.2 px/frame times 1,025 would put the windows 205 px off."""
    rng = np.random.default_rng(9)
    tr = Tracker(_site(roi_margin_px=40, roi_min_margin_px=3))
    for seq in range(25):
        img, _ = _frame([np.array([0.2 * seq, 0.0]), np.array([0.0, 0.2 * seq])], rng)
        regions = tr.rois()
        crops = [(x0, y0, img[y0 : y0 + h, x0 : x0 + w].copy()) for _, x0, y0, w, h in regions]
        tr.process(RoiFrame(crops, (H, W)) if seq else FullFrame(img), seq, 0)
    assert tr.roi_margin_px("T0") == 3  # tight windows
    img, truth = _frame([np.array([0.2 * 24, 0.0]), np.array([0.0, 0.2 * 24])], rng)  # still, 1,025 frames on
    crops = [(x0, y0, img[y0 : y0 + h, x0 : x0 + w].copy()) for _, x0, y0, w, h in tr.rois()]
    fo = tr.process(RoiFrame(crops, (H, W)), 24 + 1025, 0)
    for k in range(2):
        assert fo.targets[f"T{k}"].status is TargetStatus.OK
        assert _err(fo.targets[f"T{k}"], truth[k]) < 0.05
