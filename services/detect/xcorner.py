"""Sub-pixel X-corner localisation by a maximum-likelihood fit of a blurred-corner model (METHOD.md §6).

Model of one corner, over a square window of half-size ``R`` around a guess::

    I(p) = b + g_b . w(p) + (a + g_a . w(p)) * E1(p) * E2(p),    E_k = erf(d_k(p) / (sqrt(2) * s))
    d_k(p) = -(x - cx) * sin(theta_k) + (y - cy) * cos(theta_k)

``d_k`` is the signed distance from pixel centre ``p = (x, y)`` to edge line ``k`` through the corner
``(cx, cy)`` at angle ``theta_k``; ``s`` is the edge blur, which absorbs the pixel-area integration
(``s**2 ~ sigma_blur**2 + 1/12``); ``w(p)`` is the pixel's offset from the window centre, ``g_b`` and ``g_a``
the gradients of the offset and of the contrast over the window (illumination, vignetting, flare: real light is
never uniform, and a 0.1 DN/px gradient the model did not have biased the corners by 0.025 px). The eleven
parameters ``(cx, cy, theta1, theta2, s, a, b, g_b, g_a)`` are fitted by Levenberg-Marquardt, one numba kernel
accumulating ``J^T W J`` and ``J^T W r`` per corner without storing the Jacobian (the "parametric blurred
X-corner model" of the research note, after Yang et al. 2018). The model is point-symmetric about the corner, so
the position is unbiased even when the two edges are not orthogonal. An illumination gradient on the object
(before the blur) moves the blurred corner by ``-s**2 g_a / a``; the reported position is corrected for it.

Real sensors: the fit is weighted by ``1 / var(I)`` with ``var = read + gain * I`` when a noise model is given or
estimated (shot-noise-dominated images, :func:`noise_model_from_fit`); clipped pixels (0 and full scale,
saturation) are left out; thresholds in DN scale with the image's full scale (:func:`full_scale_dn`: 8-, 10-,
12-, 16-bit and float images in [0, 1]).

Under Gaussian noise this (weighted) least-squares fit is the maximum-likelihood estimator; its covariance is
``(J^T W J)^-1 * chi2 / dof``, which is what :class:`CornerFit` reports. :func:`crb_xcorner_px` gives the Cramér-Rao bound for the same window (METHOD.md §6).

Conventions: pixel centres at integer coordinates (OpenCV); angles normalised so that ``theta1`` is the
more horizontal edge in ``(-pi/2, pi/2]`` and ``theta2`` the more vertical one in ``(-pi, 0]`` (so that
``d1 ~ y - cy`` and ``d2 ~ x - cx`` for an upright board); ``polarity = sign(a)`` is then +1 when the
quadrant below-right of the corner is bright. On the 3x2 target the left inner corner has polarity -1, the
right one +1 (METHOD.md §1: row 0 is black-white-black).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)

N_PARAMS = 11  # cx, cy, theta1, theta2, s, a, b, and the offset and amplitude gradients (x, y)
_SQRT2 = math.sqrt(2.0)
_INV_SQRT2 = 1.0 / _SQRT2
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_TWO_OVER_SQRTPI = 2.0 / math.sqrt(math.pi)
_U_CUT = 5.5  # |erf argument| beyond which erf = +-1 to 1e-14 and its derivative is 0 (symmetric: keeps the model odd)
_STEP_TOL_PX = 2e-3  # a position step below this is applied without re-evaluating and ends the iteration;
# Gauss-Newton converges fast, so the error left after applying it is far below the ~3e-3 px noise floor
_MIN_BLUR_PX = 0.25
MIN_CONTRAST_DN = 1.0  # a fitted contrast 2|a| below this is no corner
MIN_CONTRAST_TO_RESIDUAL = 1.5  # ... nor one below 1.5 x the RMS residual (noise-only windows)
_RECENTRE_PX = 1.0  # refit on a recentred window when the fit moves this far from the window centre

# kernel status codes
_ST_OK = 0
_ST_MAXITER = 1
_ST_DIVERGED = 2
_ST_NONFINITE = 3
_ST_LEFT_WINDOW = 4


@dataclass
class CornerFit:
    """Result of :func:`fit_xcorners` for N corners (all arrays indexed by corner).

    Attributes
    ----------
    xy_px : (N, 2) fitted corner positions, px, full-image coordinates (NaN when not converged).
    sigma_xy_px : (N, 2) standard uncertainty of x and y: sqrt of the diagonal of ``(J^T J)^-1 * sigma_r**2``.
    angles_rad : (N, 2) edge angles ``theta1`` (more horizontal) and ``theta2`` (more vertical).
    blur_px : (N,) fitted edge blur ``s`` (includes pixel integration, ``s**2 ~ sigma_b**2 + 1/12``).
    contrast_dn : (N,) black-white amplitude ``2|a|``, DN.
    offset_dn : (N,) mean level ``b``, DN.
    residual_dn : (N,) RMS fit residual, DN.
    gradient_dn_per_px : (N, 4) fitted gradients of the offset (x, y) and of the contrast half-amplitude
        (x, y) over the window, DN/px (illumination, vignetting).
    level_stats : (N, 5) ``(sum r^2, sum I r^2, sum I, sum I^2, n)`` of the residuals against the model level
        (for :func:`noise_model_from_fit`).
    converged : (N,) bool.
    iterations : (N,) int, model evaluations used.
    polarity : (N,) int, +1 when the quadrant below-right of the corner is bright, -1 otherwise (0 if failed).
    """

    xy_px: F64
    sigma_xy_px: F64
    angles_rad: F64
    blur_px: F64
    contrast_dn: F64
    offset_dn: F64
    residual_dn: F64
    gradient_dn_per_px: F64
    level_stats: F64
    converged: NDArray[np.bool_]
    iterations: NDArray[np.int64]
    polarity: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.xy_px.shape[0])

    def take(self, index: NDArray[np.int64] | list[int] | slice) -> CornerFit:
        """The sub-result of the selected corners (copies)."""
        return CornerFit(**{k: np.array(getattr(self, k)[index]) for k in self.__dataclass_fields__})

    @staticmethod
    def empty(n: int) -> CornerFit:
        """N failed corners: NaN everywhere, not converged."""
        nan2 = np.full((n, 2), np.nan)
        nan1 = np.full(n, np.nan)
        return CornerFit(
            xy_px=nan2.copy(),
            sigma_xy_px=nan2.copy(),
            angles_rad=nan2.copy(),
            blur_px=nan1.copy(),
            contrast_dn=nan1.copy(),
            offset_dn=nan1.copy(),
            residual_dn=nan1.copy(),
            gradient_dn_per_px=np.full((n, 4), np.nan),
            level_stats=np.full((n, 5), np.nan),
            converged=np.zeros(n, dtype=bool),
            iterations=np.zeros(n, dtype=np.int64),
            polarity=np.zeros(n, dtype=np.int64),
        )

    @staticmethod
    def concatenate(fits: list[CornerFit]) -> CornerFit:
        """Stack several results corner-wise."""
        if not fits:
            return CornerFit.empty(0)
        return CornerFit(**{k: np.concatenate([getattr(f, k) for f in fits]) for k in CornerFit.__dataclass_fields__})


# ---------------------------------------------------------------------------------------------------- kernels
# Abramowitz & Stegun 7.1.26: erf(x) = 1 - t (a1 + t (a2 + ... a5)) exp(-x^2), t = 1 / (1 + p x), |error| <= 1.5e-7.
# It shares exp(-x^2) with the derivative (2/sqrt(pi)) exp(-x^2), halving the transcendental cost of the fit;
# evaluated on |x| with the sign restored, so the model stays exactly odd (point-symmetric corner).
_AS_P = 0.3275911
_AS_A1, _AS_A2, _AS_A3, _AS_A4, _AS_A5 = 0.254829592, -0.284496736, 1.421413741, -1.453152027, 1.061405429


@nb.njit(cache=True, fastmath=False, inline="always")
def _erf_and_slope(u: float) -> tuple[float, float]:
    """``(erf(u), d erf / du)`` with one exp (A&S 7.1.26, absolute error <= 1.5e-7)."""
    ex = math.exp(-u * u)
    au = abs(u)
    t = 1.0 / (1.0 + _AS_P * au)
    e = 1.0 - t * (_AS_A1 + t * (_AS_A2 + t * (_AS_A3 + t * (_AS_A4 + t * _AS_A5)))) * ex
    if u < 0.0:
        e = -e
    return e, _TWO_OVER_SQRTPI * ex


@nb.njit(cache=True, fastmath=False, inline="always")
def _edge_profile(u: float) -> tuple[float, float]:
    """``(erf(u), d erf / du)``, exactly +-1 and 0 beyond the cut (keeps the model odd)."""
    if u > _U_CUT:
        return 1.0, 0.0
    if u < -_U_CUT:
        return -1.0, 0.0
    return _erf_and_slope(u)


@nb.njit(cache=True, fastmath=False, inline="always")
def _pixel_model(p: F64, dx: float, dy: float, wx: float, wy: float, geo: tuple[float, float, float, float, float]):
    """Model value and the pieces of its Jacobian at one pixel.

    ``dx, dy``: pixel minus corner; ``wx, wy``: pixel minus window centre (the gradients' origin);
    ``geo = (cos th1, sin th1, cos th2, sin th2, 1 / (sqrt2 s))``. Returns ``(I, E, A1, A2, d1, d2, t1, t2)``
    with ``E = E1 E2`` and ``A_k = dI / dd_k`` (0 away from both edges).
    """
    c1, s1, c2, s2, k = geo
    d1 = -dx * s1 + dy * c1
    d2 = -dx * s2 + dy * c2
    e1, q1 = _edge_profile(d1 * k)
    e2, q2 = _edge_profile(d2 * k)
    e12 = e1 * e2
    amp = p[5] + p[9] * wx + p[10] * wy  # local black-white half-amplitude
    model = p[6] + p[7] * wx + p[8] * wy + amp * e12
    ak = amp * k
    A1 = ak * q1 * e2
    A2 = ak * e1 * q2
    t1 = dx * c1 + dy * s1
    t2 = dx * c2 + dy * s2
    return model, e12, A1, A2, d1, d2, t1, t2


@nb.njit(cache=True, fastmath=False)
def _censored_terms(z: float) -> tuple[float, float]:
    """``(-log Q(z), phi(z) / Q(z))`` of the standard normal tail ``Q(z) = P(N(0, 1) > z)``, stable for large z."""
    if z < 30.0:
        q = 0.5 * math.erfc(z * _INV_SQRT2)
        phi = math.exp(-0.5 * z * z) * _INV_SQRT_2PI
        return -math.log(q), phi / q
    # asymptotic tail: Q(z) ~ phi(z) / z (1 - 1/z^2 + 3/z^4 - 15/z^6)
    u = 1.0 / (z * z)
    series = u * (-1.0 + u * (3.0 - 15.0 * u))
    return 0.5 * z * z + math.log(z) + _LOG_SQRT_2PI - math.log1p(series), z / (1.0 + series)


@nb.njit(cache=True, fastmath=False)
def _normal_equations(
    patch: F64,
    ox: float,
    oy: float,
    p: F64,
    H: F64,
    g: F64,
    W: F64,
    fill_w: bool,
    censor: F64,
    half_q: float,
    stats: F64,
) -> tuple[float, float, int]:
    """Accumulate the weighted ``J^T W J`` (H, 11x11) and ``J^T W r`` (g) of the corner model over one patch.

    Pixel weights ``W`` (patch-shaped): when ``fill_w``, ``W`` holds ``(read variance, gain)`` in its first two
    entries on entry and receives ``w = 1 / (read + gain * max(I_model, 0))`` at the current parameters (the
    weights then stay fixed for the rest of the fit, an iteratively reweighted fit with one reweighting, so the
    Levenberg-Marquardt steps decrease one fixed objective). Pixels at or beyond the censoring levels
    ``censor = (lo, hi)`` (clipped: saturated or black) are censored observations: with ``half_q >= 0`` each enters
    by its censored likelihood (Tobit), ``-2 log Q(z)`` with ``z = (hi - half_q - I_model) / sigma`` (from below
    ``(I_model - lo - half_q) / sigma``), ``half_q`` half the quantisation step (a reading at full scale says only
    that the level was at least ``hi - half_q``), so a pixel near the clip is neither trusted as a reading nor thrown
    away; with ``half_q < 0`` (no noise model: sigma unknown) they are left out. Returns ``(objective, SSR,
    n_used)`` (the objective is chi-square plus the censored terms); ``stats`` receives ``(sum r^2, sum I r^2,
    sum I, sum I^2, n)`` of the unclipped pixels (:func:`noise_model_from_fit`).

    The 66 products of the symmetric 11x11 matrix are scalar accumulators (registers, not memory: 2.5x faster
    than an array); the geometric rows (0-4) are skipped away from both edges, where they vanish.
    """
    cx, cy, s = p[0], p[1], p[4]
    geo = (math.cos(p[2]), math.sin(p[2]), math.cos(p[3]), math.sin(p[3]), 1.0 / (_SQRT2 * s))
    inv_s = 1.0 / s
    h0_0 = h0_1 = h0_2 = h0_3 = h0_4 = h0_5 = h0_6 = h0_7 = h0_8 = h0_9 = h0_10 = 0.0
    h1_1 = h1_2 = h1_3 = h1_4 = h1_5 = h1_6 = h1_7 = h1_8 = h1_9 = h1_10 = h2_2 = 0.0
    h2_3 = h2_4 = h2_5 = h2_6 = h2_7 = h2_8 = h2_9 = h2_10 = h3_3 = h3_4 = h3_5 = 0.0
    h3_6 = h3_7 = h3_8 = h3_9 = h3_10 = h4_4 = h4_5 = h4_6 = h4_7 = h4_8 = h4_9 = 0.0
    h4_10 = h5_5 = h5_6 = h5_7 = h5_8 = h5_9 = h5_10 = h6_6 = h6_7 = h6_8 = h6_9 = 0.0
    h6_10 = h7_7 = h7_8 = h7_9 = h7_10 = h8_8 = h8_9 = h8_10 = h9_9 = h9_10 = h10_10 = 0.0
    g0 = g1 = g2 = g3 = g4 = g5 = g6 = g7 = g8 = g9 = g10 = 0.0
    s_r2 = s_ir2 = s_i = s_ii = 0.0
    chi2 = 0.0
    ssr = 0.0
    n_used = 0
    nh, nw = patch.shape
    wcx = ox + 0.5 * (nw - 1)
    wcy = oy + 0.5 * (nh - 1)
    lo, hi = censor[0], censor[1]
    read_var, gain = W[0, 0], W[0, 1]
    for i in range(nh):
        dy = oy + i - cy
        wy = oy + i - wcy
        for j in range(nw):
            v = patch[i, j]
            cens = 0
            if v <= lo:
                if half_q < 0.0:
                    continue
                cens = -1
            elif v >= hi:
                if half_q < 0.0:
                    continue
                cens = 1
            dx = ox + j - cx
            wx = ox + j - wcx
            model, e12, A1, A2, d1, d2, t1, t2 = _pixel_model(p, dx, dy, wx, wy, geo)
            if fill_w:
                w = 1.0 / (read_var + gain * max(model, 0.0))
                W[i, j] = w
            else:
                w = W[i, j]
            if cens == 0:
                r = v - model
                wr = w * r
                chi2 += wr * r
                ssr += r * r
                n_used += 1
                r2 = r * r
                s_r2 += r2
                s_ir2 += model * r2
                s_i += model
                s_ii += model * model
            else:
                sd = 1.0 / math.sqrt(w)
                z = (hi - half_q - model) / sd if cens > 0 else (model - lo - half_q) / sd
                if z < -8.0:
                    continue  # far beyond the clip: the reading was certain, it carries no information
                nlq, lam = _censored_terms(z)
                chi2 += 2.0 * nlq
                wc = lam * (lam - z) * w  # the censored pixel's information about its level
                if not wc > 0.0:
                    continue
                r = (lam / sd if cens > 0 else -lam / sd) / wc  # so that wc * r is half the objective's slope
                w = wc
            # linear columns: b, a, offset gradient (x, y), amplitude gradient (x, y)
            J5 = e12
            J7 = wx
            J8 = wy
            J9 = wx * e12
            J10 = wy * e12
            w5 = w * J5
            g5 += w5 * r
            h5_5 += w5 * J5
            h5_6 += w5
            h5_7 += w5 * J7
            h5_8 += w5 * J8
            h5_9 += w5 * J9
            h5_10 += w5 * J10
            w6 = w
            g6 += w6 * r
            h6_6 += w6
            h6_7 += w6 * J7
            h6_8 += w6 * J8
            h6_9 += w6 * J9
            h6_10 += w6 * J10
            w7 = w * J7
            g7 += w7 * r
            h7_7 += w7 * J7
            h7_8 += w7 * J8
            h7_9 += w7 * J9
            h7_10 += w7 * J10
            w8 = w * J8
            g8 += w8 * r
            h8_8 += w8 * J8
            h8_9 += w8 * J9
            h8_10 += w8 * J10
            w9 = w * J9
            g9 += w9 * r
            h9_9 += w9 * J9
            h9_10 += w9 * J10
            w10 = w * J10
            g10 += w10 * r
            h10_10 += w10 * J10
            if A1 == 0.0 and A2 == 0.0:
                continue  # away from both edges the geometric columns vanish
            J0 = A1 * geo[1] + A2 * geo[3]
            J1 = -(A1 * geo[0] + A2 * geo[2])
            J2 = -A1 * t1
            J3 = -A2 * t2
            J4 = -(A1 * d1 + A2 * d2) * inv_s
            w0 = w * J0
            g0 += w0 * r
            h0_0 += w0 * J0
            h0_1 += w0 * J1
            h0_2 += w0 * J2
            h0_3 += w0 * J3
            h0_4 += w0 * J4
            h0_5 += w0 * J5
            h0_6 += w0
            h0_7 += w0 * J7
            h0_8 += w0 * J8
            h0_9 += w0 * J9
            h0_10 += w0 * J10
            w1 = w * J1
            g1 += w1 * r
            h1_1 += w1 * J1
            h1_2 += w1 * J2
            h1_3 += w1 * J3
            h1_4 += w1 * J4
            h1_5 += w1 * J5
            h1_6 += w1
            h1_7 += w1 * J7
            h1_8 += w1 * J8
            h1_9 += w1 * J9
            h1_10 += w1 * J10
            w2 = w * J2
            g2 += w2 * r
            h2_2 += w2 * J2
            h2_3 += w2 * J3
            h2_4 += w2 * J4
            h2_5 += w2 * J5
            h2_6 += w2
            h2_7 += w2 * J7
            h2_8 += w2 * J8
            h2_9 += w2 * J9
            h2_10 += w2 * J10
            w3 = w * J3
            g3 += w3 * r
            h3_3 += w3 * J3
            h3_4 += w3 * J4
            h3_5 += w3 * J5
            h3_6 += w3
            h3_7 += w3 * J7
            h3_8 += w3 * J8
            h3_9 += w3 * J9
            h3_10 += w3 * J10
            w4 = w * J4
            g4 += w4 * r
            h4_4 += w4 * J4
            h4_5 += w4 * J5
            h4_6 += w4
            h4_7 += w4 * J7
            h4_8 += w4 * J8
            h4_9 += w4 * J9
            h4_10 += w4 * J10
    stats[0], stats[1], stats[2], stats[3], stats[4] = s_r2, s_ir2, s_i, s_ii, n_used
    H[0, 0] = H[0, 0] = h0_0
    H[0, 1] = H[1, 0] = h0_1
    H[0, 2] = H[2, 0] = h0_2
    H[0, 3] = H[3, 0] = h0_3
    H[0, 4] = H[4, 0] = h0_4
    H[0, 5] = H[5, 0] = h0_5
    H[0, 6] = H[6, 0] = h0_6
    H[0, 7] = H[7, 0] = h0_7
    H[0, 8] = H[8, 0] = h0_8
    H[0, 9] = H[9, 0] = h0_9
    H[0, 10] = H[10, 0] = h0_10
    H[1, 1] = H[1, 1] = h1_1
    H[1, 2] = H[2, 1] = h1_2
    H[1, 3] = H[3, 1] = h1_3
    H[1, 4] = H[4, 1] = h1_4
    H[1, 5] = H[5, 1] = h1_5
    H[1, 6] = H[6, 1] = h1_6
    H[1, 7] = H[7, 1] = h1_7
    H[1, 8] = H[8, 1] = h1_8
    H[1, 9] = H[9, 1] = h1_9
    H[1, 10] = H[10, 1] = h1_10
    H[2, 2] = H[2, 2] = h2_2
    H[2, 3] = H[3, 2] = h2_3
    H[2, 4] = H[4, 2] = h2_4
    H[2, 5] = H[5, 2] = h2_5
    H[2, 6] = H[6, 2] = h2_6
    H[2, 7] = H[7, 2] = h2_7
    H[2, 8] = H[8, 2] = h2_8
    H[2, 9] = H[9, 2] = h2_9
    H[2, 10] = H[10, 2] = h2_10
    H[3, 3] = H[3, 3] = h3_3
    H[3, 4] = H[4, 3] = h3_4
    H[3, 5] = H[5, 3] = h3_5
    H[3, 6] = H[6, 3] = h3_6
    H[3, 7] = H[7, 3] = h3_7
    H[3, 8] = H[8, 3] = h3_8
    H[3, 9] = H[9, 3] = h3_9
    H[3, 10] = H[10, 3] = h3_10
    H[4, 4] = H[4, 4] = h4_4
    H[4, 5] = H[5, 4] = h4_5
    H[4, 6] = H[6, 4] = h4_6
    H[4, 7] = H[7, 4] = h4_7
    H[4, 8] = H[8, 4] = h4_8
    H[4, 9] = H[9, 4] = h4_9
    H[4, 10] = H[10, 4] = h4_10
    H[5, 5] = H[5, 5] = h5_5
    H[5, 6] = H[6, 5] = h5_6
    H[5, 7] = H[7, 5] = h5_7
    H[5, 8] = H[8, 5] = h5_8
    H[5, 9] = H[9, 5] = h5_9
    H[5, 10] = H[10, 5] = h5_10
    H[6, 6] = H[6, 6] = h6_6
    H[6, 7] = H[7, 6] = h6_7
    H[6, 8] = H[8, 6] = h6_8
    H[6, 9] = H[9, 6] = h6_9
    H[6, 10] = H[10, 6] = h6_10
    H[7, 7] = H[7, 7] = h7_7
    H[7, 8] = H[8, 7] = h7_8
    H[7, 9] = H[9, 7] = h7_9
    H[7, 10] = H[10, 7] = h7_10
    H[8, 8] = H[8, 8] = h8_8
    H[8, 9] = H[9, 8] = h8_9
    H[8, 10] = H[10, 8] = h8_10
    H[9, 9] = H[9, 9] = h9_9
    H[9, 10] = H[10, 9] = h9_10
    H[10, 10] = H[10, 10] = h10_10
    g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9], g[10] = g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10
    return chi2, ssr, n_used


@nb.njit(cache=True, fastmath=False)
def _cholesky_solve(A: F64, rhs: F64, out: F64, L: F64) -> bool:
    """Solve the SPD system ``A x = rhs`` (7x7) by Cholesky; False when not positive definite."""
    n = A.shape[0]
    for i in range(n):
        for j in range(i + 1):
            acc = A[i, j]
            for m in range(j):
                acc -= L[i, m] * L[j, m]
            if i == j:
                if not acc > 0.0:
                    return False
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    for i in range(n):  # forward
        acc = rhs[i]
        for m in range(i):
            acc -= L[i, m] * out[m]
        out[i] = acc / L[i, i]
    for i in range(n - 1, -1, -1):  # backward
        acc = out[i]
        for m in range(i + 1, n):
            acc -= L[m, i] * out[m]
        out[i] = acc / L[i, i]
    return True


@nb.njit(cache=True, fastmath=False)
def _cold_start(patch: F64, ox: float, oy: float, gx: float, gy: float, p: F64) -> None:
    """Initial (theta, s, a, b) from the second angular harmonic of the window around the guess."""
    nh, nw = patch.shape
    r_max = 0.5 * min(nh, nw)
    r_min = 0.25 * r_max
    mean = 0.0
    for i in range(nh):
        for j in range(nw):
            mean += patch[i, j]
    mean /= nh * nw
    C = 0.0
    S = 0.0
    for i in range(nh):
        dy = oy + i - gy
        for j in range(nw):
            dx = ox + j - gx
            rr = math.sqrt(dx * dx + dy * dy)
            if rr < r_min or rr > r_max:
                continue
            v = patch[i, j] - mean
            cphi = dx / rr
            sphi = dy / rr
            C += v * (cphi * cphi - sphi * sphi)  # cos 2phi
            S += v * 2.0 * sphi * cphi  # sin 2phi
    # ring profile of an upright corner with bright lower-right quadrant ~ +sin(2 phi) (y down)
    two_theta = math.atan2(-C, S)
    th = 0.5 * two_theta
    p[0] = gx
    p[1] = gy
    p[2] = th
    p[3] = th - 0.5 * math.pi
    p[4] = 1.5
    # linear LS for (a, b) given the geometry
    k = 1.0 / (_SQRT2 * p[4])
    c1, s1 = math.cos(p[2]), math.sin(p[2])
    c2, s2 = math.cos(p[3]), math.sin(p[3])
    see = 0.0
    se = 0.0
    sv = 0.0
    sve = 0.0
    n = 0.0
    for i in range(nh):
        dy = oy + i - gy
        for j in range(nw):
            dx = ox + j - gx
            e = math.erf((-dx * s1 + dy * c1) * k) * math.erf((-dx * s2 + dy * c2) * k)
            v = patch[i, j]
            see += e * e
            se += e
            sv += v
            sve += v * e
            n += 1.0
    det = see * n - se * se
    if det > 0.0:
        p[5] = (sve * n - se * sv) / det
        p[6] = (sv - p[5] * se) / n
    else:
        p[5] = 0.0
        p[6] = mean
    for i in range(7, N_PARAMS):
        p[i] = 0.0


@nb.njit(cache=True, fastmath=False)
def _lm_fit_one(
    patch: F64, ox: float, oy: float, p: F64, max_iter: int, noise: F64, censor: F64, half_q: float, ws: F64, W: F64
) -> tuple:
    """Levenberg-Marquardt fit of one patch from the start ``p`` (updated in place).

    ``ws`` is a workspace ``(6 + 2 * 11, 11)``. Returns ``(status, chi2, ssr, n_used, evaluations)``; on
    return ``ws[0:11]`` holds the normal matrix at the solution and ``ws[22:23, 0:5]`` the level statistics.
    """
    n = N_PARAMS
    H = ws[0:n]
    Hn = ws[n : 2 * n]
    A = ws[2 * n : 3 * n]
    L = ws[3 * n : 4 * n]
    g, gn, delta, pn = ws[4 * n], ws[4 * n + 1], ws[4 * n + 2], ws[4 * n + 3]
    stats, stats_n = ws[4 * n + 5], ws[4 * n + 6]
    nh, nw = patch.shape
    wcx = ox + 0.5 * (nw - 1)
    wcy = oy + 0.5 * (nh - 1)
    half = 0.5 * min(nh, nw)
    status = _ST_MAXITER
    W[0, 0] = noise[0]
    W[0, 1] = noise[1]
    chi2, ssr, npix = _normal_equations(patch, ox, oy, p, H, g, W, True, censor, half_q, stats)
    evals = 1
    lam = 1e-3
    if not math.isfinite(chi2):
        return _ST_NONFINITE, chi2, ssr, npix, evals
    while evals <= max_iter + 1:
        for i in range(n):
            for j in range(n):
                A[i, j] = H[i, j]
            A[i, i] = H[i, i] * (1.0 + lam) + 1e-12
        if not _cholesky_solve(A, g, delta, L):
            lam *= 10.0
            if lam > 1e8:
                status = _ST_DIVERGED
                break
            continue
        step_xy = math.sqrt(delta[0] * delta[0] + delta[1] * delta[1])
        if step_xy < _STEP_TOL_PX and abs(delta[4]) < 1e-2 and lam < 1e-1:
            for i in range(n):
                p[i] += delta[i]
            status = _ST_OK
            break
        if evals > max_iter:
            break
        for i in range(n):
            pn[i] = p[i] + delta[i]
        if pn[4] < _MIN_BLUR_PX:
            pn[4] = _MIN_BLUR_PX
        chi2_n, ssr_n, npix_n = _normal_equations(patch, ox, oy, pn, Hn, gn, W, False, censor, half_q, stats_n)
        evals += 1
        if math.isfinite(chi2_n) and chi2_n <= chi2:
            for i in range(n):
                p[i] = pn[i]
                g[i] = gn[i]
                for j in range(n):
                    H[i, j] = Hn[i, j]
            for i in range(5):
                stats[i] = stats_n[i]
            chi2, ssr, npix = chi2_n, ssr_n, npix_n
            lam = max(lam * 0.1, 1e-7)
        else:
            lam *= 10.0
            if lam > 1e8:
                status = _ST_DIVERGED
                break
    if status == _ST_OK:
        if not (abs(p[0] - wcx) < half - 1.0 and abs(p[1] - wcy) < half - 1.0):
            status = _ST_LEFT_WINDOW
        elif not (p[4] < half and math.isfinite(p[0]) and math.isfinite(p[1])):
            status = _ST_DIVERGED
    return status, chi2, ssr, npix, evals


@nb.njit(cache=True, fastmath=False)
def _fit_batch(
    patches: F64,
    origins: F64,
    params: F64,
    cold: NDArray[np.bool_],
    max_iter: int,
    noise: F64,
    censor: F64,
    half_q: float,
    cov_xy: F64,
    fit_out: F64,
    iters_out: NDArray[np.int64],
    status_out: NDArray[np.int64],
) -> None:
    """Fit every patch (:func:`_lm_fit_one`); ``params`` (N, 11) holds the start and receives the result.

    ``noise`` (N, 2) and ``censor`` (N, 2) per patch, ``half_q`` for all (:func:`_normal_equations`); ``fit_out`` (N, 8) receives
    ``(chi2, SSR, n_used, sum r^2, sum I r^2, sum I, sum I^2, n)``; ``cov_xy`` (N, 2, 2) the (cx, cy) block of
    ``H^-1`` (unscaled).
    """
    n = N_PARAMS
    ws = np.empty((4 * n + 7, n))
    W = np.empty((patches.shape[1], patches.shape[2]))
    e = np.empty(n)
    col = np.empty(n)
    for c in range(patches.shape[0]):
        patch = patches[c]
        ox = origins[c, 0]
        oy = origins[c, 1]
        p = params[c]
        if cold[c]:
            _cold_start(patch, ox, oy, p[0], p[1], p)
        status, chi2, ssr, npix, evals = _lm_fit_one(patch, ox, oy, p, max_iter, noise[c], censor[c], half_q, ws, W)
        # covariance of (cx, cy): columns 0 and 1 of H^-1
        H = ws[0:n]
        L = ws[3 * n : 4 * n]
        for k in range(2):
            for i in range(n):
                e[i] = 0.0
            e[k] = 1.0
            if not _cholesky_solve(H, e, col, L):
                cov_xy[c, :, :] = np.nan
                if status == _ST_OK:
                    status = _ST_DIVERGED
                break
            cov_xy[c, 0, k] = col[0]
            cov_xy[c, 1, k] = col[1]
        fit_out[c, 0] = chi2
        fit_out[c, 1] = ssr
        fit_out[c, 2] = npix
        for i in range(5):
            fit_out[c, 3 + i] = ws[4 * n + 5, i]
        iters_out[c] = evals
        status_out[c] = status


# ---------------------------------------------------------------------------------------------------- helpers
def auto_half_window_px(square_px: float, blur_px: float = 1.0, cap_px: int = 24) -> int:
    """Window half-size for a given square size (px): as large as the square allows minus a blur margin.

    ``R = min(0.4 * square_px, square_px / 2 - 3 * blur_px, cap_px)``, at least 4. The window then holds
    only the two edges through the corner (METHOD.md §6: the bound assumes nothing else in the window);
    the cap keeps the per-corner cost bounded (cost ~ (2R+1)^2).
    """
    r = min(0.4 * square_px, 0.5 * square_px - 3.0 * blur_px, float(cap_px))
    return int(max(4, math.floor(r)))


def _normalise(params: F64) -> tuple[F64, NDArray[np.int64]]:
    """Canonical angles (theta1 ~ horizontal in (-pi/2, pi/2], theta2 ~ vertical in (-pi, 0]); flip a as needed."""
    p = params.copy()
    th1 = p[:, 2].copy()
    th2 = p[:, 3].copy()
    swap = np.abs(np.cos(th1)) < np.abs(np.cos(th2))
    th1[swap], th2[swap] = p[swap, 3], p[swap, 2]
    # theta1 into (-pi/2, pi/2], theta2 into (-pi, 0]; each half-turn of an edge flips the sign of the amplitude
    k1 = np.ceil((th1 - np.pi / 2) / np.pi)
    th1 = th1 - k1 * np.pi
    k2 = np.ceil(th2 / np.pi)
    th2 = th2 - k2 * np.pi
    flip = np.where(np.mod(k1 + k2, 2) != 0, -1.0, 1.0)
    p[:, 2], p[:, 3] = th1, th2
    p[:, 5] *= flip
    p[:, 9:11] *= flip[:, None]
    a = p[:, 5]
    pol = np.where(a > 0, 1, np.where(a < 0, -1, 0)).astype(np.int64)
    return p, pol


def _window_origin(guess_xy_px: F64, half_window_px: int) -> NDArray[np.int64]:
    """Integer top-left corner of the (2R+1)^2 window centred on the rounded guess."""
    return (np.rint(guess_xy_px).astype(np.int64) - half_window_px).astype(np.int64)


def _start_params(n: int, guesses: F64, init: CornerFit | None) -> tuple[F64, NDArray[np.bool_]]:
    """Start parameters (N, 11) and which corners start cold (no converged ``init``)."""
    params = np.zeros((n, N_PARAMS))
    params[:, 0:2] = guesses
    cold = np.ones(n, dtype=bool)
    if init is not None and len(init) == n:
        warm = init.converged & np.isfinite(init.blur_px) & np.all(np.isfinite(init.angles_rad), axis=1)
        params[warm, 2:4] = init.angles_rad[warm]
        params[warm, 4] = init.blur_px[warm]
        params[warm, 5] = 0.5 * init.contrast_dn[warm] * init.polarity[warm]
        params[warm, 6] = init.offset_dn[warm]
        grad = np.nan_to_num(init.gradient_dn_per_px[warm])
        params[warm, 7:9] = grad[:, 0:2]
        params[warm, 9:11] = grad[:, 2:4] * init.polarity[warm, None]
        cold = ~warm
    return params, cold


def _per_patch(value: F64 | tuple[float, float] | None, n: int, default: tuple[float, float]) -> F64:
    """A (2,) setting broadcast to (n, 2) float64, C-contiguous."""
    v = np.asarray(default if value is None else value, dtype=np.float64)
    return np.ascontiguousarray(np.broadcast_to(v.reshape(-1, 2), (n, 2)))


def _illumination_shift(pn: F64, origins: F64, size: F64) -> F64:
    """Apparent corner shift, px (N, 2), from an illumination gradient on the object (applied before the blur).

    For a linear illumination ``L`` and blur variance ``s**2``, ``blur(L R) = L blur(R) + s**2 grad L . grad
    blur(R)``: to first order the blurred corner moves by ``-s**2 grad L / L`` (towards the dark side). The fit
    measures ``grad L / L`` as the amplitude gradient over the local amplitude; the fitted position plus
    ``s**2 grad L / L`` is the geometric corner. (An additive gradient, e.g. flare, changes only the offset and
    needs no correction.)
    """
    wc = origins + 0.5 * (size[:, None] - 1.0)
    amp = pn[:, 5] + np.sum(pn[:, 9:11] * (pn[:, 0:2] - wc), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = pn[:, 9:11] / amp[:, None]
    return (pn[:, 4] ** 2)[:, None] * rel


def _store_results(
    out: CornerFit,
    idx: NDArray[np.int64],
    pp: F64,
    origins: F64,
    window_px: float,
    cov: F64,
    stats: F64,
    iters: NDArray[np.int64],
    status: NDArray[np.int64],
    min_contrast_dn: float,
) -> None:
    """Write the kernel's results for corners ``idx`` into ``out``: canonical angles, the illumination
    correction, uncertainty scaled by the reduced chi^2, and the acceptance tests (converged, significant)."""
    m = idx.size
    size = np.full(m, window_px)
    shift = _illumination_shift(pp, origins, size)
    pn, pol = _normalise(pp)
    npix = stats[:, 2]
    dof = np.maximum(npix - N_PARAMS, 1)
    var_r = stats[:, 1] / dof  # RMS residual (DN)
    scale = stats[:, 0] / dof  # reduced chi^2 (1 when the noise model is right)
    # a flat or noise-only window "fits" a vanishing corner: demand a contrast above the residual level
    significant = 2.0 * np.abs(pn[:, 5]) >= np.maximum(min_contrast_dn, MIN_CONTRAST_TO_RESIDUAL * np.sqrt(var_r))
    ok = (status == _ST_OK) & significant & np.all(np.isfinite(shift), axis=1)
    sig = np.sqrt(np.stack([cov[:, 0, 0], cov[:, 1, 1]], axis=1) * scale[:, None])
    okf = ok[:, None]
    out.xy_px[idx] = np.where(okf, pn[:, 0:2] + shift, np.nan)
    out.sigma_xy_px[idx] = np.where(okf, sig, np.nan)
    out.angles_rad[idx] = np.where(okf, pn[:, 2:4], np.nan)
    out.blur_px[idx] = np.where(ok, pn[:, 4], np.nan)
    out.contrast_dn[idx] = np.where(ok, 2.0 * np.abs(pn[:, 5]), np.nan)
    out.offset_dn[idx] = np.where(ok, pn[:, 6], np.nan)
    grad = np.column_stack([pn[:, 7:9], pn[:, 9:11] * pol[:, None]])
    out.gradient_dn_per_px[idx] = np.where(okf, grad, np.nan)
    out.residual_dn[idx] = np.where(ok, np.sqrt(var_r), np.nan)
    out.level_stats[idx] = np.where(okf, stats[:, 3:8], np.nan)
    out.converged[idx] = ok
    out.iterations[idx] = iters
    out.polarity[idx] = np.where(ok, pol, 0)


def fit_xcorner_patches(
    patches: F64,
    patch_origins_xy_px: NDArray[np.int64] | F64,
    guesses_xy_px: F64,
    *,
    init: CornerFit | None = None,
    max_iter: int = 8,
    valid: NDArray[np.bool_] | None = None,
    noise_model: F64 | tuple[float, float] | None = None,
    censor_dn: F64 | tuple[float, float] | None = None,
    min_contrast_dn: float = MIN_CONTRAST_DN,
    quantum_dn: float | None = None,
) -> CornerFit:
    """Fit the corner model to pre-cut windows (the batched core of :func:`fit_xcorners`).

    Parameters
    ----------
    patches : (N, W, W) float64 windows (DN).
    patch_origins_xy_px : (N, 2) full-image coordinates of each window's top-left pixel centre.
    guesses_xy_px : (N, 2) starting positions, px.
    init : previous result for the same corners (warm start of angles, blur, contrast, offset, gradients);
        corners whose ``init`` is not converged start cold.
    max_iter : maximum number of model evaluations after the first one.
    valid : (N,) windows that may be fitted; the others come back NaN, not converged.
    noise_model : ``(read variance DN**2, shot-noise gain DN)`` of the pixel variance
        ``var = read + gain * I``, (2,) or (N, 2); the fit is then weighted by ``1 / var`` (maximum likelihood
        under level-dependent noise). None: unweighted (constant variance). See :func:`noise_model_from_fit`.
    censor_dn : ``(lo, hi)``, (2,) or (N, 2): pixels ``<= lo`` or ``>= hi`` are clipped (black or saturated) and
        censored. None: ``(-inf, inf)``. See :func:`censor_levels`.
    min_contrast_dn : a fitted contrast ``2|a|`` below this is no corner (scale it with the bit depth).
    quantum_dn : the data's quantisation step (1 for integer images, 0 for float ones). Given, and with a
        ``noise_model``, clipped pixels enter the fit by their censored likelihood (maximum likelihood for clipped
        data: :func:`_normal_equations`); else, or without a noise model (the noise level unknown), they are left
        out.

    Returns
    -------
    CornerFit
    """
    n = patches.shape[0]
    if valid is None:
        valid = np.ones(n, dtype=bool)
    guesses = np.asarray(guesses_xy_px, dtype=np.float64).reshape(n, 2)
    valid = valid & np.all(np.isfinite(guesses), axis=1)
    params, cold = _start_params(n, guesses, init)
    noise = _per_patch(noise_model, n, (1.0, 0.0))
    censor = _per_patch(censor_dn, n, (-np.inf, np.inf))
    out = CornerFit.empty(n)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return out
    m = idx.size
    pp = np.ascontiguousarray(params[idx])
    cov = np.empty((m, 2, 2))
    stats = np.empty((m, 8))
    iters = np.empty(m, dtype=np.int64)
    status = np.empty(m, dtype=np.int64)
    sub = patches if m == n else patches[idx]
    origins = np.ascontiguousarray(np.asarray(patch_origins_xy_px, dtype=np.float64)[idx])
    _fit_batch(
        np.ascontiguousarray(sub, dtype=np.float64),
        origins,
        pp,
        np.ascontiguousarray(cold[idx]),
        int(max_iter),
        np.ascontiguousarray(noise[idx]),
        np.ascontiguousarray(censor[idx]),
        0.5 * float(quantum_dn) if (quantum_dn is not None and noise_model is not None) else -1.0,
        cov,
        stats,
        iters,
        status,
    )
    _store_results(out, idx, pp, origins, float(patches.shape[1]), cov, stats, iters, status, min_contrast_dn)
    return out


def noise_model_from_fit(fit: CornerFit, *, min_read_var_dn2: float = 1e-12) -> tuple[float, float] | None:
    """Level-dependent noise ``var = read + gain * I`` pooled over the converged corners of a fit.

    A least-squares line through the squared residuals against the model level (``level_stats``). None when
    there are too few corners or levels to tell. The estimate only sets weights: an error in it costs precision,
    not bias.
    """
    s = fit.level_stats[fit.converged]
    if s.shape[0] == 0:
        return None
    S_r2, S_Ir2, S_I, S_II, N = (float(v) for v in np.nansum(s, axis=0))
    if N < 50:
        return None
    mI, mr2 = S_I / N, S_r2 / N
    var_I = S_II / N - mI * mI
    if not var_I > 1e-12 * max(mI * mI, 1e-300):
        return (max(mr2, min_read_var_dn2), 0.0)
    gain = (S_Ir2 / N - mI * mr2) / var_I
    gain = max(gain, 0.0)
    read = max(mr2 - gain * mI, min_read_var_dn2, 0.01 * mr2)
    return (read, gain)


def quantum_of(dtype: np.dtype | type) -> float:
    """Quantisation step of an image type in its own units: 1 for integers, 0 for floats (not quantised)."""
    return 1.0 if np.issubdtype(np.dtype(dtype), np.integer) else 0.0


def full_scale_dn(dtype: np.dtype | type, max_value: float) -> float:
    """Full scale (saturation code) of an image of ``dtype`` whose largest value is ``max_value``.

    uint8: 255. Other integers: the smallest ``2**k - 1`` (k = 10, 12, 14, 16) that holds ``max_value`` (a 10-,
    12-, 14- or 16-bit sensor in a 16-bit container). Floats: 1.0 when ``max_value <= 1`` (normalised images),
    255 when within [0, 255] (8-bit DN), else as for integers. Thresholds given in 8-bit DN scale with
    ``full_scale_dn / 255``; pixels at 0 or at full scale are clipped and left out of the fit (``censor_dn``).
    """
    dt = np.dtype(dtype)
    if dt == np.uint8:
        return 255.0
    mx = float(max_value) if math.isfinite(float(max_value)) else 0.0
    if np.issubdtype(dt, np.floating):
        if mx <= 1.0:
            return 1.0
        if mx <= 255.0:
            return 255.0
    for k in (10, 12, 14, 16):
        if mx <= 2**k - 1:
            return float(2**k - 1)
    return mx


def image_full_scale_dn(image: NDArray[np.generic]) -> float:
    """:func:`full_scale_dn` of an image (its maximum over every 4th row and column)."""
    img = np.asarray(image)
    if img.dtype == np.uint8 or img.size == 0:
        return 255.0
    sub = img if img.size <= 65536 else img[::4, ::4]
    if np.issubdtype(img.dtype, np.floating):
        finite = sub[np.isfinite(sub)]
        mx = float(finite.max()) if finite.size else 0.0
    else:
        mx = float(sub.max())
    return full_scale_dn(img.dtype, mx)


def _cut_patches(
    image: NDArray[np.generic], origins: NDArray[np.int64], size: int, image_origin_xy: tuple[int, int]
) -> tuple[F64, NDArray[np.bool_]]:
    """Copy (N, size, size) windows out of ``image``; windows not fully inside are marked invalid."""
    n = origins.shape[0]
    h, w = image.shape
    out = np.zeros((n, size, size))
    valid = np.zeros(n, dtype=bool)
    for c in range(n):
        x0 = int(origins[c, 0]) - image_origin_xy[0]
        y0 = int(origins[c, 1]) - image_origin_xy[1]
        if x0 < 0 or y0 < 0 or x0 + size > w or y0 + size > h:
            continue
        out[c] = image[y0 : y0 + size, x0 : x0 + size]
        valid[c] = True
    return out, valid


def fit_xcorners(
    image: NDArray[np.generic],
    guesses_xy_px: F64,
    half_window_px: int = 12,
    *,
    init: CornerFit | None = None,
    max_iter: int = 8,
    origin_xy_px: tuple[int, int] = (0, 0),
    noise_model: tuple[float, float] | str | None = None,
    full_scale: float | None = None,
    quantum_dn: float | str | None = "auto",
) -> CornerFit:
    """Localise N X-corners to sub-pixel accuracy by a batched ML fit of the blurred-corner model.

    Parameters
    ----------
    image : (H, W) uint8, uint16 or float array (DN); a crop whose top-left pixel is ``origin_xy_px``.
    guesses_xy_px : (N, 2) approximate corner positions in full-image px (within ~R/3 of the truth when cold).
    half_window_px : window half-size R; the window is ``(2R+1)^2`` pixels centred on the rounded guess.
        See :func:`auto_half_window_px`.
    init : previous frame's result for the same corners (warm start: 2-3 evaluations instead of 5-10).
    max_iter : maximum number of Levenberg-Marquardt steps per corner.
    origin_xy_px : full-image coordinates of ``image[0, 0]``.
    noise_model : ``(read variance, shot-noise gain)`` for a weighted fit, ``"auto"`` to estimate it from a
        first unweighted fit (:func:`noise_model_from_fit`) and refit weighted, or None (unweighted).
    full_scale : the image's full scale (:func:`full_scale_dn`); from its dtype and values when None. Sets the
        contrast floor (``MIN_CONTRAST_DN`` at 8 bits, scaled) and the clipping levels.
    quantum_dn : quantisation step for the censored likelihood of clipped pixels (:func:`fit_xcorner_patches`);
        ``"auto"``: from the dtype (:func:`quantum_of`); None: clipped pixels are left out.

    Returns
    -------
    CornerFit
        Corners whose window leaves the image, or whose fit does not converge, are NaN with
        ``converged = False``. A fit that ends more than 1 px from its window centre is refitted once on a
        recentred window.

    Notes
    -----
    METHOD.md §6. The uncertainty is ``sqrt(diag((J^T J)^-1)) * sigma_r`` (inverse Fisher information
    scaled by the residual variance), so low contrast, heavy blur and noise all raise it.
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"fit_xcorners: image must be 2-D, got shape {img.shape}")
    guesses = np.asarray(guesses_xy_px, dtype=np.float64).reshape(-1, 2)
    R = int(half_window_px)
    if R < 3:
        raise ValueError(f"fit_xcorners: half_window_px must be >= 3, got {half_window_px}")
    size = 2 * R + 1
    finite = np.all(np.isfinite(guesses), axis=1)
    safe = np.where(finite[:, None], guesses, -1e9)
    origins = _window_origin(safe, R)
    patches, valid = _cut_patches(img, origins, size, (int(origin_xy_px[0]), int(origin_xy_px[1])))
    valid &= finite
    fs = image_full_scale_dn(img) if full_scale is None else float(full_scale)
    kw = dict(
        censor_dn=(0.0, fs),
        min_contrast_dn=MIN_CONTRAST_DN * fs / 255.0,
        quantum_dn=quantum_of(img.dtype) if quantum_dn == "auto" else quantum_dn,
    )
    weights = None if isinstance(noise_model, str) else noise_model
    fit = fit_xcorner_patches(
        patches, origins, guesses, init=init, max_iter=max_iter, valid=valid, noise_model=weights, **kw
    )
    # one recentring pass for fits that ended far from their window centre
    centre = origins + R
    off = np.abs(fit.xy_px - centre)
    redo = np.flatnonzero(fit.converged & np.any(off > _RECENTRE_PX, axis=1))
    if redo.size:
        g2 = fit.xy_px[redo]
        o2 = _window_origin(g2, R)
        p2, v2 = _cut_patches(img, o2, size, (int(origin_xy_px[0]), int(origin_xy_px[1])))
        f2 = fit_xcorner_patches(
            p2, o2, g2, init=fit.take(redo), max_iter=max_iter, valid=v2, noise_model=weights, **kw
        )
        for name in CornerFit.__dataclass_fields__:
            getattr(fit, name)[redo] = getattr(f2, name)
    if noise_model == "auto":
        est = noise_model_from_fit(fit)
        if est is not None:
            o3 = np.where(fit.converged[:, None], _window_origin(np.nan_to_num(fit.xy_px), R), origins)
            p3, v3 = _cut_patches(img, o3, size, (int(origin_xy_px[0]), int(origin_xy_px[1])))
            g3 = np.where(fit.converged[:, None], fit.xy_px, guesses)
            fit = fit_xcorner_patches(p3, o3, g3, init=fit, max_iter=max_iter, valid=v3 & finite, noise_model=est, **kw)
    return fit


# ---------------------------------------------------------------------------------------------------- bounds
def xcorner_model(
    shape_hw: tuple[int, int],
    corner_xy_px: tuple[float, float],
    angles_rad: tuple[float, float],
    blur_px: float,
    amplitude_dn: float,
    offset_dn: float,
    origin_xy_px: tuple[int, int] = (0, 0),
) -> F64:
    """Evaluate the corner model ``b + a*E1*E2`` on a pixel grid (for tests and the closed-form bound)."""
    from scipy.special import erf

    y, x = np.mgrid[0 : shape_hw[0], 0 : shape_hw[1]].astype(np.float64)
    dx = x + origin_xy_px[0] - corner_xy_px[0]
    dy = y + origin_xy_px[1] - corner_xy_px[1]
    k = 1.0 / (_SQRT2 * blur_px)
    e = np.ones_like(dx)
    for th in angles_rad:
        e = e * erf((-dx * math.sin(th) + dy * math.cos(th)) * k)
    return offset_dn + amplitude_dn * e


def crb_xcorner_closed_form_px(
    contrast_dn: float, noise_sigma_dn: float, blur_px: float, half_window_px: float, *, quantized: bool = True
) -> float:
    """Per-axis Cramér-Rao bound of an orthogonal X-corner, closed form (METHOD.md §6, note §4.2).

    ``sigma >= (sigma_n / A) * sqrt(sqrt(pi) * s / R)`` with ``s = sqrt(sigma_b**2 + 1/12)``,
    ``sigma_n**2 (+ 1/12 DN**2 when quantised)``, A the black-white contrast and ``R`` the window half-size
    (the edges crossing the ``(2R+1)``-px window have length ``2R+1``, so ``R + 1/2`` is used).
    """
    s = math.sqrt(blur_px**2 + 1.0 / 12.0)
    sn = math.sqrt(noise_sigma_dn**2 + (1.0 / 12.0 if quantized else 0.0))
    return (sn / contrast_dn) * math.sqrt(math.sqrt(math.pi) * s / (half_window_px + 0.5))


def crb_xcorner_px(
    image_float_noise_free: F64 | Callable[[float, float], F64],
    corner_xy: tuple[float, float] | F64,
    half_window_px: int,
    noise_sigma_dn: float,
    *,
    quantized: bool = True,
    step_px: float = 1e-3,
    origin_xy_px: tuple[int, int] = (0, 0),
    nuisance: bool = False,
) -> F64:
    """Numerical Cramér-Rao bound (per-axis standard deviation, px) of a corner's position (METHOD.md §6).

    Fisher information ``F = sum_p (dI/dc)(dI/dc)^T / sigma_n**2`` over the same ``(2R+1)^2`` window that
    :func:`fit_xcorners` uses (centred on the rounded corner); quantisation adds 1/12 DN**2 to ``sigma_n**2``.
    Returns ``sqrt(diag(F^-1))`` as ``(sigma_x, sigma_y)``.

    Parameters
    ----------
    image_float_noise_free : either a callable ``render(dx_px, dy_px) -> image`` that renders the noise-free
        scene with the corner shifted by ``(dx, dy)`` (the derivative is then a central finite difference of
        the renderer, the reference method), or the noise-free image itself, in which case the corner model is
        fitted to it and the derivative is the model's analytic one (semi-closed form).
    corner_xy : the corner's true position, full-image px.
    half_window_px : R.
    noise_sigma_dn : per-pixel noise standard deviation, DN.
    quantized : add the 1/12 DN**2 of integer quantisation.
    step_px : finite-difference step.
    origin_xy_px : full-image coordinates of ``image[0, 0]``.
    nuisance : with the model path, bound the position jointly with the 5 shape parameters (>= the 2x2 bound).
    """
    R = int(half_window_px)
    cxy = np.asarray(corner_xy, dtype=np.float64).reshape(2)
    x0 = int(np.rint(cxy[0])) - R - origin_xy_px[0]
    y0 = int(np.rint(cxy[1])) - R - origin_xy_px[1]
    sl = (slice(y0, y0 + 2 * R + 1), slice(x0, x0 + 2 * R + 1))
    var = noise_sigma_dn**2 + (1.0 / 12.0 if quantized else 0.0)
    if callable(image_float_noise_free):
        render = image_float_noise_free
        h = float(step_px)
        dIdx = (np.asarray(render(h, 0.0), float)[sl] - np.asarray(render(-h, 0.0), float)[sl]) / (2 * h)
        dIdy = (np.asarray(render(0.0, h), float)[sl] - np.asarray(render(0.0, -h), float)[sl]) / (2 * h)
        G = np.stack([dIdx.ravel(), dIdy.ravel()], axis=1)
    else:
        img = np.asarray(image_float_noise_free, dtype=np.float64)
        fit = fit_xcorners(img, cxy[None], R, origin_xy_px=origin_xy_px, max_iter=30)
        if not fit.converged[0]:
            return np.full(2, np.nan)
        params = np.array(
            [
                *fit.xy_px[0],
                *fit.angles_rad[0],
                fit.blur_px[0],
                0.5 * fit.contrast_dn[0] * fit.polarity[0],
                fit.offset_dn[0],
            ]
        )
        G = _model_jacobian(params, x0 + origin_xy_px[0], y0 + origin_xy_px[1], 2 * R + 1)
        if not nuisance:
            G = G[:, :2]
    if G.shape[0] != (2 * R + 1) ** 2:
        return np.full(2, np.nan)
    F = G.T @ G / var
    cov = np.linalg.inv(F)
    return np.sqrt(np.diag(cov)[:2])


def _model_jacobian(p: F64, ox: int, oy: int, size: int) -> F64:
    """Analytic Jacobian (n_pix, 7) of the corner model over a window (numpy; for the bound, not the fit)."""
    from scipy.special import erf

    cx, cy, th1, th2, s, a, _b = p
    y, x = np.mgrid[0:size, 0:size].astype(np.float64)
    dx = (x + ox - cx).ravel()
    dy = (y + oy - cy).ravel()
    k = 1.0 / (_SQRT2 * s)
    c1, s1, c2, s2 = math.cos(th1), math.sin(th1), math.cos(th2), math.sin(th2)
    d1 = -dx * s1 + dy * c1
    d2 = -dx * s2 + dy * c2
    e1, e2 = erf(d1 * k), erf(d2 * k)
    q1 = _TWO_OVER_SQRTPI * np.exp(-((d1 * k) ** 2))
    q2 = _TWO_OVER_SQRTPI * np.exp(-((d2 * k) ** 2))
    A1 = a * k * q1 * e2
    A2 = a * k * e1 * q2
    t1 = dx * c1 + dy * s1
    t2 = dx * c2 + dy * s2
    return np.stack(
        [
            A1 * s1 + A2 * s2,
            -(A1 * c1 + A2 * c2),
            -A1 * t1,
            -A2 * t2,
            -(A1 * d1 + A2 * d2) / s,
            e1 * e2,
            np.ones_like(dx),
        ],
        axis=1,
    )


# ---------------------------------------------------------------------------------------------------- warm-up
def warm_up() -> CornerFit:
    """Compile (or load from numba's cache) the fitting kernels by fitting one exactly known corner.

    The first fit of a process otherwise pays the compilation: about a minute on an idle core, several under
    load. A service calls this before it declares itself ready, so no frame waits on the compiler. Returns the
    fit (its corner is at (20.3, 19.6) px, for a check that the kernels run and converge).
    """
    y, x = np.mgrid[0:41, 0:41].astype(np.float64)
    erf = np.vectorize(math.erf)
    k = 1.0 / (_SQRT2 * 1.2)
    image = 120.0 + 80.0 * erf((y - 19.6) * k) * erf((x - 20.3) * k)
    return fit_xcorners(image, np.array([[20.0, 20.0]]), 12)
