"""The synthetic renderer is exact: corners, edges, quadrature and mass (METHOD.md §6 needs exact truth)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.special import ndtr

from bridgecam.sim.render import (
    BoardSpec,
    RenderError,
    blurred_polygon,
    board_facing,
    gauss_legendre_order,
    polygon_area_px2,
    render,
)


def _phi_pdf(t: np.ndarray) -> np.ndarray:
    return np.exp(-0.5 * t * t) / np.sqrt(2 * np.pi)


def _pixel_integrated_step(x: np.ndarray, edge: float, sigma: float) -> np.ndarray:
    """Exact pixel integral of Phi((x - edge)/sigma) over [x-1/2, x+1/2].

    It is sigma * [psi(t+) - psi(t-)] with psi(t) = t Phi(t) + phi(t).
    """

    def psi(t: np.ndarray) -> np.ndarray:
        return t * ndtr(t) + _phi_pdf(t)

    return sigma * (psi((x + 0.5 - edge) / sigma) - psi((x - 0.5 - edge) / sigma))


def _gl(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * x, 0.5 * w


def _xcorner_model(params: np.ndarray, X: np.ndarray, Y: np.ndarray, n: int = 8) -> np.ndarray:
    """Independent model of a blurred, pixel-integrated orthogonal X-corner (white where u*v < 0).

    For orthogonal edges the Gaussian blur is separable in the rotated frame: the blurred white indicator is
    Phi(u)Phi(-v) + Phi(-u)Phi(v). Pixel integration by an n x n Gauss-Legendre rule.
    """
    x0, y0, theta, sigma, a, b = params
    c, s = np.cos(theta), np.sin(theta)
    gx, gw = _gl(n)
    out = np.zeros(X.shape)
    for ox, wx in zip(gx, gw):
        for oy, wy in zip(gx, gw):
            dx, dy = X + ox - x0, Y + oy - y0
            u = (c * dx + s * dy) / sigma
            v = (-s * dx + c * dy) / sigma
            q = ndtr(u) * ndtr(-v) + ndtr(-u) * ndtr(v)
            out += wx * wy * q
    return a + b * out


@pytest.mark.parametrize("sigma", [0.6, 1.0, 1.7])
def test_independent_xcorner_fit_recovers_analytic_corner_to_a_thousandth_px(sigma: float) -> None:
    board = board_facing((160.37, 90.81), 60.0, angle_deg=11.3, blur_sigma_px=sigma)
    truth = board.inner_corners_px()
    img = render((180, 320), [board], quantize=False)
    for k in range(2):
        cx, cy = np.rint(truth[k]).astype(int)
        R = 12
        ys, xs = np.mgrid[cy - R : cy + R + 1, cx - R : cx + R + 1].astype(float)
        data = img[cy - R : cy + R + 1, cx - R : cx + R + 1]
        a0, b0 = (25.0, 200.0) if k == 0 else (225.0, -200.0)
        p0 = np.array([cx + 0.3, cy - 0.4, np.deg2rad(9.0), sigma * 1.2, a0, b0])

        def resid(p: np.ndarray) -> np.ndarray:
            return (_xcorner_model(p, xs, ys) - data).ravel()

        fit = least_squares(resid, p0, xtol=1e-14, ftol=1e-14, gtol=1e-14)
        err = np.hypot(fit.x[0] - truth[k, 0], fit.x[1] - truth[k, 1])
        assert err < 1e-3, (k, err)
        assert abs(abs(fit.x[3]) - sigma) < 1e-3  # the model is even in sigma
        # corner 0 has white top-right/bottom-left (the model's white), corner 1 the opposite
        a_dn, b_dn = (30.0, 190.0) if k == 0 else (220.0, -190.0)
        assert abs(fit.x[4] - a_dn) < 1e-2 and abs(fit.x[5] - b_dn) < 1e-2


def test_projective_board_fit_by_homography_recovers_corners_to_a_thousandth_px() -> None:
    """Fit the 8 homography parameters of a perspective board with the renderer itself as the model."""
    H = np.array([[0.30, 0.05, 20.3], [-0.02, 0.28, 15.7], [2.0e-4, -1.0e-4, 1.0]])
    board = BoardSpec(H, blur_sigma_px=0.9)
    truth = board.inner_corners_px()
    shape = (90, 130)
    data = render(shape, [board], quantize=False)

    def model(p: np.ndarray) -> np.ndarray:
        Hp = np.append(p, 1.0).reshape(3, 3)
        return render(shape, [BoardSpec(Hp, blur_sigma_px=0.9)], quantize=False)

    p_true = H.ravel()[:8]
    p0 = p_true * (1.0 + np.array([3e-3, -2e-3, 2e-3, 1e-3, -3e-3, 2e-3, 1e-2, -1e-2]))
    p0[2] += 0.4
    p0[5] -= 0.3
    fit = least_squares(lambda p: (model(p) - data).ravel(), p0, x_scale=np.abs(p_true) + 1e-6, xtol=1e-13, ftol=1e-13)
    got = BoardSpec(np.append(fit.x, 1.0).reshape(3, 3)).inner_corners_px()
    assert np.max(np.hypot(*(got - truth).T)) < 1e-3
    start = BoardSpec(np.append(p0, 1.0).reshape(3, 3)).inner_corners_px()
    assert np.max(np.hypot(*(start - truth).T)) > 0.2  # the fit had work to do


@pytest.mark.parametrize("sigma", [0.3, 0.7, 1.0, 2.5])
def test_quadrature_order_converges(sigma: float) -> None:
    board = board_facing((35.2, 25.6), 16.0, angle_deg=23.0, skew_deg=4.0, blur_sigma_px=sigma)
    shape = (50, 70)
    default = render(shape, [board], quantize=False)
    high = render(shape, [board], quantize=False, n_gl=gauss_legendre_order(sigma) + 8)
    low = render(shape, [board], quantize=False, n_gl=1)
    contrast = 190.0
    assert np.max(np.abs(default - high)) < 1e-6 * contrast
    assert np.max(np.abs(low - high)) > 1e-3 * contrast  # a 1-point rule is visibly wrong: the test can fail


@pytest.mark.parametrize("sigma", [0.3, 1.0, 2.2])
def test_half_plane_is_exactly_phi_of_distance(sigma: float) -> None:
    # a huge plate whose left edge is the vertical line x = 40.237; background 120, black 30
    edge = 40.237
    H = np.array([[1.0, 0.0, edge], [0.0, 1.0, -5000.0], [0.0, 0.0, 1.0]])
    board = BoardSpec(H, square_mm=10000.0, blur_sigma_px=sigma)
    img = render((6, 80), [board], quantize=False)
    x = np.arange(80.0)
    expect = 120.0 + (30.0 - 120.0) * _pixel_integrated_step(x, edge, sigma)
    assert np.max(np.abs(img[3] - expect)) < 1e-6
    # point values of the blurred indicator: Phi(d / sigma), for a rotated edge too
    a = np.deg2rad(33.0)
    n = np.array([np.cos(a), np.sin(a)])
    t = np.array([-np.sin(a), np.cos(a)])
    big = 1e5
    poly = np.array([n * 0 - t * big, -t * big - n * big, t * big - n * big, t * big])  # half-plane n.x <= 0
    d = np.linspace(-5, 5, 41) * sigma
    pts = np.outer(-d, n) + 3.0 * t
    np.testing.assert_allclose(blurred_polygon(pts, poly, sigma), ndtr(d / sigma), atol=1e-13)


def test_total_intensity_equals_unblurred_polygon_areas() -> None:
    H = np.array([[0.45, 0.08, 40.3], [-0.05, 0.41, 30.9], [3.0e-4, 1.0e-4, 1.0]])
    board = BoardSpec(H, blur_sigma_px=1.3)
    img = render((170, 230), [board], background_dn=120.0, quantize=False)
    area_plate = polygon_area_px2(board.plate_polygon_px())
    area_white = sum(polygon_area_px2(p) for p in board.white_polygons_px())
    expect = (30.0 - 120.0) * area_plate + (220.0 - 30.0) * area_white
    assert abs((img - 120.0).sum() - expect) < 1e-6 * abs(expect)
    assert abs((img - 120.0).sum()) > 1000  # the board is really there


def test_region_render_equals_crop_of_full_render_and_pixel_centres_are_integers() -> None:
    board = board_facing((60.0, 40.0), 20.0, blur_sigma_px=0.8)
    full = render((80, 120), [board], quantize=False)
    crop = render((30, 25), [board], origin_xy_px=(37, 21), quantize=False)
    np.testing.assert_allclose(crop, full[21:51, 37:62], atol=1e-12)
    # a face-on 3x2 board is mirror-symmetric about its centre's vertical line; centre x = 60 is a pixel centre,
    # so column 60 - k must equal column 60 + k (a half-pixel convention slip breaks this)
    left = full[:, 40:60][:, ::-1]
    right = full[:, 61:81]
    np.testing.assert_allclose(left, right, atol=1e-9)


def test_jitter_shifts_corners_and_noise_has_requested_statistics() -> None:
    board = board_facing((60.0, 40.0), 20.0, blur_sigma_px=0.8)
    moved = render((80, 120), [board], quantize=False, jitter_xy_px=[(1.0, 2.0)])
    base = render((80, 120), [board], quantize=False)
    np.testing.assert_allclose(moved[2:, 1:], base[:-2, :-1], atol=1e-9)
    rng = np.random.default_rng(3)
    flat = render((200, 200), [], background_dn=100.0, read_noise_dn=2.0, shot_noise_gain=0.04, rng=rng, quantize=False)
    assert abs(flat.std() - np.sqrt(4.0 + 0.04 * 100.0)) < 0.1
    q = render((50, 50), [board], read_noise_dn=1.0, rng=np.random.default_rng(0))
    assert q.dtype == np.uint8
    clipped = render((4, 4), [], background_dn=300.0)
    assert np.all(clipped == 255)


def test_bad_input_is_a_typed_error() -> None:
    with pytest.raises(RenderError):
        render((10, 10), [board_facing((5, 5), 3, blur_sigma_px=0.01)])
    with pytest.raises(RenderError):
        BoardSpec(np.full((3, 3), np.nan))
    with pytest.raises(RenderError):
        render((10, 10), [board_facing((5, 5), 3)], jitter_xy_px=[])
