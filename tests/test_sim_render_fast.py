"""The fast renderer's shortcuts are exact: Owen's T, the band series and the fused kernel (METHOD.md §6 truth)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import ndtr
from scipy.special import owens_t as scipy_owens_t

from bridgecam.sim.render import (
    CUT_SIGMA,
    RenderError,
    _band_coefficients,
    _band_sum,
    _ccw,
    _edge_frame,
    _gl_offsets,
    blurred_polygon,
    board_facing,
    gauss_legendre_order,
    owens_t,
    polygon_coverage,
)


def _oracle_blurred(points: np.ndarray, poly: np.ndarray, sigma: float) -> np.ndarray:
    """Blurred indicator of a convex polygon from scipy's Owen's T, every edge, no cut (module docstring formula)."""
    poly = _ccw(poly)
    inside = np.ones(len(points), dtype=bool)
    corr = np.zeros(len(points))
    for k in range(len(poly)):
        a, b = poly[k], poly[(k + 1) % len(poly)]
        d = b - a
        length = np.hypot(*d)
        u = d / length
        rx, ry = points[:, 0] - a[0], points[:, 1] - a[1]
        t = rx * u[0] + ry * u[1]
        hs = u[0] * ry - u[1] * rx
        inside &= hs >= 0
        h = np.maximum(np.abs(hs), 1e-300)
        s = np.where(hs >= 0, 1.0, -1.0)
        corr += s * (scipy_owens_t(h / sigma, (length - t) / h) - scipy_owens_t(h / sigma, -t / h))
    return inside - corr


def _oracle_coverage(poly: np.ndarray, sigma: float, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    off, w = _gl_offsets(gauss_legendre_order(sigma))
    X, Y = np.meshgrid(xs, ys, indexing="xy")
    nodes = (np.column_stack([X.ravel(), Y.ravel()])[:, None, :] + off[None]).reshape(-1, 2)
    return (_oracle_blurred(nodes, poly, sigma).reshape(-1, len(w)) @ w).reshape(X.shape)


# ---------------------------------------------------------------------------------------------- Owen's T
def test_owens_t_matches_scipy_to_1e_15_on_a_dense_grid_with_its_limits() -> None:
    h = np.concatenate(
        [[0.0, 1e-300, 1e-15, 1e-8, 1e-4], np.linspace(0.0, 12.0, 601), np.geomspace(1e-6, 40.0, 120), [-0.3, -5.0]]
    )
    rule_edges = np.arange(1, 11) / 10.0
    a = np.concatenate(
        [
            [0.0, 1e-300, 1e-13, 1e-7],
            np.linspace(-3.0, 3.0, 601),
            np.geomspace(1e-8, 1e15, 200),
            -np.geomspace(1e-3, 1e9, 40),
            rule_edges,
            np.nextafter(rule_edges, 2.0),
            [np.inf, -np.inf],
        ]
    )
    H, A = np.meshgrid(h, a)
    err = np.abs(owens_t(H, A) - scipy_owens_t(H, A))
    assert err.max() <= 1e-15, (err.max(), H.flat[err.argmax()], A.flat[err.argmax()])


def test_owens_t_closed_forms_and_nan() -> None:
    h = np.linspace(0.0, 9.0, 91)
    # T(0, a) = atan(a) / 2 pi;  T(h, 0) = 0;  T(h, 1) = Phi(h) Phi(-h) / 2;  T(h, inf) = Phi(-h) / 2
    a = np.geomspace(1e-6, 1e6, 61)
    np.testing.assert_allclose(owens_t(0.0, a), np.arctan(a) / (2 * np.pi), rtol=0, atol=2e-16)
    assert np.all(owens_t(h, 0.0) == 0.0)
    np.testing.assert_allclose(owens_t(h, 1.0), 0.5 * ndtr(h) * ndtr(-h), rtol=0, atol=2e-16)
    np.testing.assert_allclose(owens_t(h, np.inf), 0.5 * ndtr(-h), rtol=0, atol=2e-16)
    # odd in a, even in h, broadcasting keeps the shape
    np.testing.assert_array_equal(owens_t(-h[:, None], -a[None, :]), -owens_t(h[:, None], a[None, :]))
    assert owens_t(h[:, None], a[None, :]).shape == (91, 61)
    assert np.isnan(owens_t(np.nan, 0.5)) and np.isnan(owens_t(0.5, np.nan))


# ---------------------------------------------------------------------------------------------- band series
@pytest.mark.parametrize("sigma", [0.3, 0.5, 0.8, 1.2, 3.0])
def test_band_series_equals_the_node_sum_it_replaces(sigma: float) -> None:
    """Along an edge the kernel replaces sum_k w_k Phi(-(x + d_k)) by a Hermite series; both must agree."""
    off, w = _gl_offsets(gauss_legendre_order(sigma))
    angles = np.deg2rad([0.0, 7.0, 33.0, 45.0, 81.0])
    poly = np.array([[0.0, 0.0]] + [[100 * np.cos(t), 100 * np.sin(t)] for t in angles[1:]] + [[0.0, 100.0]])
    poly = np.ascontiguousarray(_ccw(poly))
    E = _edge_frame(poly)
    coef, nterms = _band_coefficients(E, off, w, sigma)
    assert np.all(nterms >= 1)
    x = np.linspace(-CUT_SIGMA - 1.0, CUT_SIGMA + 1.0, 301)
    for e in range(len(poly)):
        n = np.array([-E[e, 6], E[e, 5]])
        d = off @ n / sigma
        direct = (w[None, :] * ndtr(-(x[:, None] + d[None, :]))).sum(axis=1)
        series = np.array([_band_sum(float(xi), coef, e, int(nterms[e]), float(w.sum())) for xi in x])
        assert np.max(np.abs(series - direct)) < 1e-15
    # truncated to a third of its terms the series is visibly off: the terms matter (the test can fail)
    e = 0
    short = np.array([_band_sum(float(xi), coef, e, int(nterms[e]) // 3, float(w.sum())) for xi in x])
    d = off @ np.array([-E[e, 6], E[e, 5]]) / sigma
    direct = (w[None, :] * ndtr(-(x[:, None] + d[None, :]))).sum(axis=1)
    assert np.max(np.abs(short - direct)) > 1e-13


def test_band_series_is_disabled_when_blur_is_too_small_for_it() -> None:
    sigma = 0.15
    off, w = _gl_offsets(gauss_legendre_order(sigma))
    E = _edge_frame(np.ascontiguousarray(_ccw(np.array([[0.0, 0.0], [40.0, 0.0], [0.0, 40.0]]))))
    _, nterms = _band_coefficients(E, off, w, sigma)
    assert np.all(nterms == -1)


# ---------------------------------------------------------------------------------------------- fused kernel
@pytest.mark.parametrize("sigma", [0.15, 0.4, 0.8, 1.3, 2.5])
def test_coverage_kernel_equals_a_cut_free_scipy_oracle(sigma: float) -> None:
    """The kernel (cut, tails, band series, node loops) against every edge with scipy's Owen's T everywhere."""
    rng = np.random.default_rng(int(sigma * 100))
    c = np.array([31.3, 24.6]) + rng.uniform(-0.5, 0.5, 2)
    ang = rng.uniform(0, 2 * np.pi)
    R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    quad = np.array([[-19.0, -11.0], [17.5, -13.0], [21.0, 12.5], [-15.0, 10.0]]) @ R.T + c  # convex, no symmetry
    origin = (2.0, 1.5)
    shape = (52, 60)
    rs, cs, cov = polygon_coverage(quad, sigma, origin, shape)
    xs = origin[0] + np.arange(cs.start, cs.stop, dtype=float)
    ys = origin[1] + np.arange(rs.start, rs.stop, dtype=float)
    if sigma < 0.3:  # the oracle is slow for the 27x27 rule: check a band of rows through two edges and a vertex
        ys = ys[:14]
        cov = cov[:14]
    ref = _oracle_coverage(quad, sigma, xs, ys)
    # the cut neglects < Phi(-7) = 1.3e-12 per edge
    assert np.max(np.abs(cov - ref)) < 1e-11
    assert np.any((cov > 0.01) & (cov < 0.99)) and cov.max() > 0.99  # edges and the inside are in view


def test_blurred_polygon_equals_the_scipy_oracle_at_points() -> None:
    board = board_facing((20.0, 15.0), 9.0, angle_deg=17.0, skew_deg=5.0)
    pts = np.random.default_rng(5).uniform(-5.0, 45.0, (4000, 2))
    for poly in [board.plate_polygon_px(), *board.white_polygons_px()]:
        for sigma in [0.2, 1.0, 3.5]:
            got = blurred_polygon(pts, poly, sigma)
            assert np.max(np.abs(got - _oracle_blurred(pts, poly, sigma))) < 1e-11


def test_degenerate_polygons_are_typed_errors() -> None:
    with pytest.raises(RenderError):
        polygon_coverage(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [0.0, 10.0]]), 1.0, (0.0, 0.0), (20, 20))
    with pytest.raises(RenderError):
        blurred_polygon(np.zeros((1, 2)), np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]), 1.0)
    with pytest.raises(RenderError):
        polygon_coverage(np.array([[0.0, 0.0], [np.inf, 0.0], [0.0, 1.0]]), 1.0, (0.0, 0.0), (5, 5))
    with pytest.raises(RenderError):
        blurred_polygon(np.zeros((1, 2)), np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), 0.0)
