"""Corner fit under model mismatch (sim.optics): bias against the exact rendered truth stays within 0.002 px."""

from __future__ import annotations

import numpy as np
import pytest

from bridgecam.detect.xcorner import (
    MIN_CONTRAST_DN,
    fit_xcorners,
    full_scale_dn,
    noise_model_from_fit,
)
from bridgecam.sim.optics import PSF, Optics, Sensor, render_optics
from bridgecam.sim.render import board_facing

SHAPE = (130, 200)
CENTRE = (100.0, 65.0)
SQUARE_PX = 60.0
R = 20
BIAS_LIMIT_PX = 0.002


def _board(rng, blur=1.0, white=220.0, black=30.0, origin=(0.0, 0.0)):
    c = np.asarray(CENTRE) + origin + rng.uniform(-0.5, 0.5, 2)
    return board_facing(c, SQUARE_PX, angle_deg=rng.uniform(-3, 3), black_dn=black, white_dn=white, blur_sigma_px=blur)


def _bias(optics: Optics, rng, n=2, blur=1.0, white=220.0, sensor: Sensor | None = None, frames=1, origin=(0, 0)):
    """Mean error (2,) and max |error| of the fitted corners over n boards (frames noisy exposures each)."""
    errs = []
    for _ in range(n):
        b = _board(rng, blur=blur, white=white, origin=origin)
        irr = render_optics(SHAPE, [b], optics, origin_xy_px=origin)
        truth = b.inner_corners_px()
        for _ in range(frames):
            img = irr if sensor is None else sensor.expose(irr, rng)
            guess = truth + rng.uniform(-1, 1, truth.shape)
            fit = fit_xcorners(img, guess, R, noise_model="auto", origin_xy_px=origin)
            assert fit.converged.all()
            errs.append(fit.xy_px - truth)
    e = np.concatenate(errs)
    return e.mean(axis=0), float(np.max(np.abs(e))), e


@pytest.mark.parametrize("gradient_dn_per_px", [0.1, 0.2])
def test_illumination_gradient_on_the_object_gives_no_bias(gradient_dn_per_px):
    rng = np.random.default_rng(1)
    ang = 0.6
    g = gradient_dn_per_px / 125.0 * np.array([np.cos(ang), np.sin(ang)])  # 125 DN: the window's mean level
    optics = Optics(illumination_gradient_per_px=(float(g[0]), float(g[1])), illumination_origin_xy_px=CENTRE)
    for blur in (1.0, 2.0):
        _, worst, _ = _bias(optics, rng, blur=blur)
        assert worst < BIAS_LIMIT_PX


def test_the_rendered_illumination_gradient_is_as_large_as_specified():
    """Guards the tests above: the rendered gradient is the 0.2 DN/px the limit is stated for."""
    rng = np.random.default_rng(2)
    b = _board(rng)
    flat = render_optics(SHAPE, [b], Optics())
    lit = render_optics(
        SHAPE, [b], Optics(illumination_gradient_per_px=(0.2 / 125, 0.0), illumination_origin_xy_px=CENTRE)
    )
    rows = slice(int(CENTRE[1]) - 2, int(CENTRE[1]) + 3)
    assert np.ptp((lit - flat)[rows, :]) > 2 * R * 0.15  # > 0.15 DN/px across the window


def test_vignetting_gives_no_bias():
    rng = np.random.default_rng(3)
    # a strong lens: 50 % falloff at the corner of a 4096 x 2160 frame; a target near that corner
    _, worst, _ = _bias(Optics(vignetting=0.5), rng, origin=(3600, 1800))
    assert worst < BIAS_LIMIT_PX


@pytest.mark.parametrize(
    "psf",
    [PSF.defocus_disk(2.0, n_rings=3), PSF.astigmatic(1.0, 0.0), PSF.astigmatic(1.0, 45.0), PSF.motion(3.0, 0.0)],
    ids=["defocus", "astig-0", "astig-45", "motion-x"],
)
def test_non_gaussian_psf_gives_no_bias(psf):
    rng = np.random.default_rng(4)
    _, worst, _ = _bias(Optics(psf=psf), rng, n=1)
    assert worst < BIAS_LIMIT_PX


def test_partial_saturation_is_left_out_of_the_fit():
    rng = np.random.default_rng(5)
    sensor = Sensor(bits=8, read_noise_dn=0.0)
    b = _board(rng, white=320.0)
    irr = render_optics(SHAPE, [b], Optics())
    img = sensor.expose(irr, rng)
    assert np.mean(img == 255) > 0.2  # the white squares clip
    truth = b.inner_corners_px()
    fit = fit_xcorners(img, truth, R)
    assert fit.converged.all()
    assert np.max(np.abs(fit.xy_px - truth)) < 0.01  # quantised, noise-free: the rounding pattern is the only error
    # averaged over sub-pixel positions the rounding error cancels; the clipping adds no bias
    mean, _, _ = _bias(Optics(), rng, n=6, white=320.0, sensor=Sensor(bits=8, read_noise_dn=2.0))
    assert np.all(np.abs(mean) < BIAS_LIMIT_PX + 0.002)


@pytest.mark.parametrize("bits", [10, 12, 16, 0], ids=["10-bit", "12-bit", "16-bit", "float"])
def test_bit_depths_and_float_images_fit_like_8_bit(bits):
    rng = np.random.default_rng(6)
    sensor = Sensor(bits=bits, read_noise_dn=0.5)
    b = _board(rng)
    img = sensor.expose(render_optics(SHAPE, [b], Optics()), rng)
    assert img.dtype == (np.float64 if bits == 0 else np.uint16)
    fs = full_scale_dn(img.dtype, float(img.max()))
    assert fs == (1.0 if bits == 0 else 2**bits - 1)
    truth = b.inner_corners_px()
    fit = fit_xcorners(img, truth + 0.7, R)
    assert fit.converged.all()
    assert np.max(np.abs(fit.xy_px - truth)) < 0.01
    assert np.allclose(fit.contrast_dn / fs * 255.0, 190.0, rtol=0.03)
    assert MIN_CONTRAST_DN < 190.0


def test_float_image_in_unit_range_is_not_rejected_as_low_contrast():
    rng = np.random.default_rng(7)
    b = _board(rng)
    img = Sensor(bits=0, read_noise_dn=0.0).expose(render_optics(SHAPE, [b], Optics()), rng)
    assert img.max() <= 1.0
    fit = fit_xcorners(img, b.inner_corners_px(), R)
    assert fit.converged.all()
    assert np.max(np.abs(fit.xy_px - b.inner_corners_px())) < BIAS_LIMIT_PX


def test_shot_noise_weighted_fit_is_unbiased_and_estimates_the_gain():
    rng = np.random.default_rng(8)
    sensor = Sensor(bits=8, read_noise_dn=0.5, shot_noise_gain=0.5)
    b = _board(rng)
    irr = render_optics(SHAPE, [b], Optics())
    truth = b.inner_corners_px()
    errs = []
    for _ in range(12):
        img = sensor.expose(irr, rng)
        f0 = fit_xcorners(img, truth, R)
        est = noise_model_from_fit(f0)
        assert est is not None and 0.3 < est[1] < 0.7  # the shot-noise gain, DN
        fit = fit_xcorners(img, truth, R, noise_model="auto")
        errs.append(fit.xy_px - truth)
    e = np.concatenate(errs)
    rms = float(np.sqrt(np.mean(e**2)))
    assert np.all(np.abs(e.mean(axis=0)) < BIAS_LIMIT_PX + 3 * rms / np.sqrt(len(e)))


def test_censored_tail_terms_match_the_normal_distribution():
    """-log Q(z) and phi(z) / Q(z) of the censored likelihood, across the switch to the asymptotic tail."""
    from scipy.special import log_ndtr
    from scipy.stats import norm

    from bridgecam.detect.xcorner import _censored_terms

    for z in (-8.0, -3.0, -0.5, 0.0, 0.7, 4.0, 12.0, 29.9, 30.1, 45.0):
        nlq, lam = _censored_terms(z)
        ref_nlq = -float(log_ndtr(-z))
        ref_lam = float(np.exp(norm.logpdf(z) - log_ndtr(-z)))
        assert abs(nlq - ref_nlq) <= 1e-9 * max(1.0, ref_nlq)
        assert abs(lam - ref_lam) <= 1e-6 * max(1.0, ref_lam)


def test_clipped_pixels_enter_by_their_censored_likelihood():
    """Blurred edges that run into the clip: the censored fit (clipped pixels say "at least full scale") is less
    noisy than leaving them out, on the same noisy frames, and unbiased."""
    rng = np.random.default_rng(8)
    sensor = Sensor(bits=8, read_noise_dn=2.0)
    errs = {True: [], False: []}
    for _ in range(3):
        b = _board(rng, white=400.0, blur=3.0)
        irr = render_optics(SHAPE, [b], Optics())
        truth = b.inner_corners_px()
        for _ in range(30):
            img = sensor.expose(irr, rng)
            assert np.mean(img == 255) > 0.2
            guess = truth + rng.uniform(-1, 1, truth.shape)
            first = fit_xcorners(img, guess, R)  # unweighted: the clipped pixels are left out
            noise = noise_model_from_fit(first)
            for censored in (True, False):
                fit = fit_xcorners(img, guess, R, noise_model=noise, quantum_dn=1.0 if censored else None)
                assert fit.converged.all()
                errs[censored].append(fit.xy_px - truth)
    rms = {k: float(np.sqrt(np.mean(np.square(np.concatenate(v))))) for k, v in errs.items()}
    assert rms[True] < 0.99 * rms[False], rms
    assert np.all(np.abs(np.concatenate(errs[True]).mean(axis=0)) < BIAS_LIMIT_PX)
