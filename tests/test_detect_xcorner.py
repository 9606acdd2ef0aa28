"""Sub-pixel X-corner fit (bridgecam.detect.xcorner) on exactly rendered corners with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from bridgecam.detect.acquire import acquire_target, find_all_targets
from bridgecam.detect.xcorner import (
    CornerFit,
    auto_half_window_px,
    crb_xcorner_closed_form_px,
    crb_xcorner_px,
    fit_xcorners,
)
from bridgecam.sim.render import board_facing, render

SHAPE = (200, 300)


def _scene(centre, square_px=80.0, *, angle_deg=0.0, skew_deg=0.0, black=30.0, white=220.0, blur=1.0):
    return board_facing(
        centre, square_px, angle_deg=angle_deg, skew_deg=skew_deg, black_dn=black, white_dn=white, blur_sigma_px=blur
    )


def _noisy(board, noise_dn, rng, quantize=True):
    return render(SHAPE, [board], read_noise_dn=noise_dn, rng=rng, quantize=quantize)


def test_fit_recovers_subpixel_positions_within_reported_uncertainty():
    rng = np.random.default_rng(10)
    for centre in [(150.0, 100.0), (150.37, 100.81), (149.52, 99.5), (150.9, 100.13)]:
        b = _scene(centre, angle_deg=rng.uniform(-3, 3))
        truth = b.inner_corners_px()
        img = _noisy(b, 2.0, rng)
        guess = truth + rng.uniform(-1.0, 1.0, truth.shape)
        fit = fit_xcorners(img, guess, 20)
        assert fit.converged.all()
        err = fit.xy_px - truth
        assert np.all(np.abs(err) < 0.02)
        assert np.all(np.abs(err) < 5 * fit.sigma_xy_px)
        assert np.allclose(fit.contrast_dn, 190.0, atol=3.0)
        assert np.all(np.abs(fit.blur_px - np.sqrt(1.0 + 1.0 / 12.0)) < 0.05)


def test_cold_start_from_a_rough_guess_converges():
    b = _scene((150.3, 100.6))
    truth = b.inner_corners_px()
    img = _noisy(b, 2.0, np.random.default_rng(1))
    fit = fit_xcorners(img, truth + np.array([[3.0, -2.5], [-2.8, 3.0]]), 16)
    assert fit.converged.all()
    assert np.max(np.abs(fit.xy_px - truth)) < 0.02


def test_polarity_left_corner_minus_right_corner_plus():
    b = _scene((150.0, 100.0))
    fit = fit_xcorners(_noisy(b, 1.0, np.random.default_rng(2)), b.inner_corners_px(), 16)
    assert fit.polarity.tolist() == [-1, 1]


@pytest.mark.parametrize("angle_deg,skew_deg", [(25.0, 0.0), (-10.0, 20.0), (5.0, -30.0)])
def test_rotated_and_non_orthogonal_corners_are_unbiased(angle_deg, skew_deg):
    # noise-free float image: any error left is model bias; the point-symmetric model keeps it tiny
    b = _scene((150.3, 100.45), 70.0, angle_deg=angle_deg, skew_deg=skew_deg)
    truth = b.inner_corners_px()
    img = render(SHAPE, [b], quantize=False)
    fit = fit_xcorners(img, np.rint(truth), 14)
    assert fit.converged.all()
    assert np.max(np.abs(fit.xy_px - truth)) < 2e-3


def test_uncertainty_grows_with_noise_blur_and_low_contrast():
    rng = np.random.default_rng(3)

    def sigma(noise=2.0, blur=1.0, black=30.0, white=220.0):
        b = _scene((150.2, 100.3), black=black, white=white, blur=blur)
        fit = fit_xcorners(_noisy(b, noise, rng), b.inner_corners_px(), 16)
        assert fit.converged.all()
        assert np.all(np.abs(fit.xy_px - b.inner_corners_px()) < 6 * fit.sigma_xy_px)
        return float(fit.sigma_xy_px.mean())

    base = sigma()
    assert sigma(noise=8.0) > 3.0 * base
    assert sigma(blur=2.5) > 1.3 * base
    assert sigma(black=110.0, white=150.0) > 3.0 * base  # 40 DN instead of 190 DN


def test_window_leaving_the_image_gives_nan_not_an_exception():
    b = _scene((150.0, 100.0))
    img = _noisy(b, 1.0, np.random.default_rng(4))
    guesses = np.array([[5.0, 100.0], [150.0, 195.0], [np.nan, 3.0], *b.inner_corners_px()])
    fit = fit_xcorners(img, guesses, 16)
    assert fit.converged.tolist() == [False, False, False, True, True]
    assert np.all(np.isnan(fit.xy_px[:3])) and np.all(np.isnan(fit.sigma_xy_px[:3]))


def test_flat_or_corrupt_window_is_not_converged():
    flat = np.full(SHAPE, 77, dtype=np.uint8)
    nan_img = np.full(SHAPE, np.nan)
    for img in (flat, nan_img):
        fit = fit_xcorners(img, np.array([[150.0, 100.0]]), 12)
        assert not fit.converged[0] or fit.contrast_dn[0] < 1.0
        assert not np.isfinite(fit.xy_px[0]).all() or fit.sigma_xy_px[0].max() > 1.0


def test_warm_start_needs_few_evaluations_and_agrees_with_cold_start():
    rng = np.random.default_rng(5)
    b = _scene((150.4, 100.2))
    img = _noisy(b, 2.0, rng)
    cold = fit_xcorners(img, b.inner_corners_px() + 0.05, 16)  # same window as below
    warm = fit_xcorners(img, b.inner_corners_px() - 0.3, 16, init=cold)
    assert np.all(warm.iterations <= 3)
    assert np.max(np.abs(warm.xy_px - cold.xy_px)) < 3e-4  # far below the 3.5e-3 px noise


def test_integer_dtypes_give_the_same_result():
    b = _scene((150.1, 100.7))
    img8 = _noisy(b, 2.0, np.random.default_rng(6))
    f8 = fit_xcorners(img8, b.inner_corners_px(), 16)
    f16 = fit_xcorners(img8.astype(np.uint16), b.inner_corners_px(), 16)
    np.testing.assert_allclose(f8.xy_px, f16.xy_px, atol=1e-12)


def test_crop_origin_is_honoured():
    b = _scene((150.1, 100.7))
    img = _noisy(b, 1.0, np.random.default_rng(7))
    full = fit_xcorners(img, b.inner_corners_px(), 16)
    crop = fit_xcorners(img[40:170, 50:260], b.inner_corners_px(), 16, origin_xy_px=(50, 40))
    np.testing.assert_allclose(full.xy_px, crop.xy_px, atol=1e-12)


def test_numeric_crb_agrees_with_closed_form_and_model_path():
    c = np.array([150.3, 100.2])

    def rend(dx, dy):
        return render(SHAPE, [_scene(c + (dx, dy))], quantize=False)

    truth = _scene(c).inner_corners_px()[0]
    fd = crb_xcorner_px(rend, truth, 16, 2.0)
    model = crb_xcorner_px(rend(0.0, 0.0), truth, 16, 2.0)
    closed = crb_xcorner_closed_form_px(190.0, 2.0, 1.0, 16)
    np.testing.assert_allclose(fd, model, rtol=0.02)
    np.testing.assert_allclose(fd, closed, rtol=0.1)
    assert crb_xcorner_px(rend, truth, 16, 4.0)[0] == pytest.approx(2 * fd[0], rel=0.02)


def test_rms_error_is_close_to_the_cramer_rao_bound():
    rng = np.random.default_rng(8)
    R = 16
    errs, crbs = [], []
    for _ in range(25):
        b = _scene((150.0, 100.0) + rng.uniform(-0.5, 0.5, 2), angle_deg=rng.uniform(-2, 2))
        truth = b.inner_corners_px()
        fit = fit_xcorners(_noisy(b, 2.0, rng), truth + rng.uniform(-0.5, 0.5, (2, 2)), R)
        errs.append(fit.xy_px - truth)
    rms = float(np.sqrt(np.mean(np.square(errs))))
    crb = crb_xcorner_closed_form_px(190.0, 2.0, 1.0, R)
    assert rms < 1.4 * crb  # 100 samples: the RMS itself is known to ~7 %


def test_auto_half_window_scales_with_the_square_and_is_capped():
    assert auto_half_window_px(30.0) == 12
    assert auto_half_window_px(80.0) == 24
    assert auto_half_window_px(400.0) == 24
    assert auto_half_window_px(400.0, cap_px=16) == 16
    assert auto_half_window_px(8.0) == 4


def test_corner_fit_helpers():
    e = CornerFit.empty(3)
    assert len(e) == 3 and not e.converged.any()
    both = CornerFit.concatenate([e, e.take([0])])
    assert len(both) == 4


def test_acquire_finds_the_pair_left_first_and_rejects_an_empty_region():
    rng = np.random.default_rng(9)
    b = _scene((150.3, 100.2), 60.0, angle_deg=4.0)
    img = _noisy(b, 2.0, rng)
    corners, score = acquire_target(img, 60.0)
    assert corners is not None and score > 100
    np.testing.assert_allclose(corners, b.inner_corners_px(), atol=0.03)
    corners, _ = acquire_target(img, None, search_region=(0, 0, 300, 200), approx_xy=(150, 100))
    assert corners is not None and np.max(np.abs(corners - b.inner_corners_px())) < 0.03
    none, score = acquire_target(np.full(SHAPE, 100, np.uint8), 60.0)
    assert none is None and score == 0.0
    found = find_all_targets(img)
    assert len(found) == 1 and np.max(np.abs(found[0] - b.inner_corners_px())) < 0.03


def test_warm_up_fits_its_exactly_known_corner():
    """The warm-up a service runs before declaring itself ready really runs the fit kernels."""
    from bridgecam.detect.xcorner import warm_up

    fit = warm_up()
    assert fit.converged[0]
    np.testing.assert_allclose(fit.xy_px[0], [20.3, 19.6], atol=1e-3)
