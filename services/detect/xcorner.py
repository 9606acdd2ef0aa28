"""Sub-pixel X-corner localisation by a maximum-likelihood fit of a blurred-corner model (METHOD.md §6).

Model of one corner, over a square window of half-size ``R`` around a guess::

    I(p) = b + a * E1(p) * E2(p),    E_k = erf(d_k(p) / (sqrt(2) * s))
    d_k(p) = -(x - cx) * sin(theta_k) + (y - cy) * cos(theta_k)

``d_k`` is the signed distance from pixel centre ``p = (x, y)`` to edge line ``k`` through the corner
``(cx, cy)`` at angle ``theta_k``; ``s`` is the edge blur, which absorbs the pixel-area integration
(``s**2 ~ sigma_blur**2 + 1/12``). The seven parameters ``(cx, cy, theta1, theta2, s, a, b)`` are fitted by
Levenberg-Marquardt, one numba kernel accumulating ``J^T J`` and ``J^T r`` per corner without storing the
Jacobian (the "parametric blurred X-corner model" of the research note, after Yang et al. 2018). The model is
point-symmetric about the corner, so the position is unbiased even when the two edges are not orthogonal.

Under white Gaussian noise this least-squares fit is the maximum-likelihood estimator; its covariance is
``(J^T J)^-1 * sigma_r**2`` with ``sigma_r**2`` the residual variance, which is what :class:`CornerFit`
reports. :func:`crb_xcorner_px` gives the Cramér-Rao bound for the same window (METHOD.md §6).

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

N_PARAMS = 7
_SQRT2 = math.sqrt(2.0)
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


@nb.njit(cache=True, fastmath=False)
def _normal_equations(patch: F64, ox: float, oy: float, p: F64, H: F64, g: F64) -> tuple[float, int]:
    """Accumulate ``J^T J`` (H, 7x7) and ``J^T r`` (g) of the corner model over one patch; return (SSR, n)."""
    cx, cy, th1, th2, s, a, b = p[0], p[1], p[2], p[3], p[4], p[5], p[6]
    c1, s1 = math.cos(th1), math.sin(th1)
    c2, s2 = math.cos(th2), math.sin(th2)
    k = 1.0 / (_SQRT2 * s)
    inv_s = 1.0 / s
    ak = a * k
    for i in range(N_PARAMS):
        g[i] = 0.0
        for j in range(N_PARAMS):
            H[i, j] = 0.0
    h00 = h01 = h02 = h03 = h04 = h05 = h06 = 0.0
    h11 = h12 = h13 = h14 = h15 = h16 = 0.0
    h22 = h23 = h24 = h25 = h26 = 0.0
    h33 = h34 = h35 = h36 = 0.0
    h44 = h45 = h46 = 0.0
    h55 = h56 = 0.0
    h66 = 0.0
    g0 = g1_ = g2_ = g3 = g4 = g5 = g6 = 0.0
    ssr = 0.0
    nh, nw = patch.shape
    for i in range(nh):
        dy = oy + i - cy
        for j in range(nw):
            dx = ox + j - cx
            d1 = -dx * s1 + dy * c1
            d2 = -dx * s2 + dy * c2
            u1 = d1 * k
            u2 = d2 * k
            if u1 > _U_CUT:
                e1 = 1.0
                q1 = 0.0
            elif u1 < -_U_CUT:
                e1 = -1.0
                q1 = 0.0
            else:
                e1, q1 = _erf_and_slope(u1)
            if u2 > _U_CUT:
                e2 = 1.0
                q2 = 0.0
            elif u2 < -_U_CUT:
                e2 = -1.0
                q2 = 0.0
            else:
                e2, q2 = _erf_and_slope(u2)
            e12 = e1 * e2
            r = patch[i, j] - (b + a * e12)
            ssr += r * r
            # J_b = 1, J_a = e12 always; the rest vanish away from both edges
            h55 += e12 * e12
            h56 += e12
            h66 += 1.0
            g5 += e12 * r
            g6 += r
            if q1 == 0.0 and q2 == 0.0:
                continue
            A1 = ak * q1 * e2  # dI/dd1
            A2 = ak * e1 * q2  # dI/dd2
            t1 = dx * c1 + dy * s1
            t2 = dx * c2 + dy * s2
            J0 = A1 * s1 + A2 * s2
            J1 = -(A1 * c1 + A2 * c2)
            J2 = -A1 * t1
            J3 = -A2 * t2
            J4 = -(A1 * d1 + A2 * d2) * inv_s
            h00 += J0 * J0
            h01 += J0 * J1
            h02 += J0 * J2
            h03 += J0 * J3
            h04 += J0 * J4
            h05 += J0 * e12
            h06 += J0
            h11 += J1 * J1
            h12 += J1 * J2
            h13 += J1 * J3
            h14 += J1 * J4
            h15 += J1 * e12
            h16 += J1
            h22 += J2 * J2
            h23 += J2 * J3
            h24 += J2 * J4
            h25 += J2 * e12
            h26 += J2
            h33 += J3 * J3
            h34 += J3 * J4
            h35 += J3 * e12
            h36 += J3
            h44 += J4 * J4
            h45 += J4 * e12
            h46 += J4
            g0 += J0 * r
            g1_ += J1 * r
            g2_ += J2 * r
            g3 += J3 * r
            g4 += J4 * r
    H[0, 0], H[0, 1], H[0, 2], H[0, 3], H[0, 4], H[0, 5], H[0, 6] = h00, h01, h02, h03, h04, h05, h06
    H[1, 1], H[1, 2], H[1, 3], H[1, 4], H[1, 5], H[1, 6] = h11, h12, h13, h14, h15, h16
    H[2, 2], H[2, 3], H[2, 4], H[2, 5], H[2, 6] = h22, h23, h24, h25, h26
    H[3, 3], H[3, 4], H[3, 5], H[3, 6] = h33, h34, h35, h36
    H[4, 4], H[4, 5], H[4, 6] = h44, h45, h46
    H[5, 5], H[5, 6] = h55, h56
    H[6, 6] = h66
    for i in range(N_PARAMS):
        for j in range(i):
            H[i, j] = H[j, i]
    g[0], g[1], g[2], g[3], g[4], g[5], g[6] = g0, g1_, g2_, g3, g4, g5, g6
    return ssr, nh * nw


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


@nb.njit(cache=True, fastmath=False)
def _fit_batch(
    patches: F64,
    origins: F64,
    params: F64,
    cold: NDArray[np.bool_],
    max_iter: int,
    cov_xy: F64,
    ssr_out: F64,
    n_out: NDArray[np.int64],
    iters_out: NDArray[np.int64],
    status_out: NDArray[np.int64],
) -> None:
    """Levenberg-Marquardt fit of every patch; ``params`` (N, 7) holds the start and receives the result."""
    n_corners = patches.shape[0]
    H = np.empty((N_PARAMS, N_PARAMS))
    Hn = np.empty((N_PARAMS, N_PARAMS))
    A = np.empty((N_PARAMS, N_PARAMS))
    L = np.empty((N_PARAMS, N_PARAMS))
    g = np.empty(N_PARAMS)
    gn = np.empty(N_PARAMS)
    delta = np.empty(N_PARAMS)
    pn = np.empty(N_PARAMS)
    Hinv_col = np.empty(N_PARAMS)
    e = np.empty(N_PARAMS)
    for c in range(n_corners):
        patch = patches[c]
        ox = origins[c, 0]
        oy = origins[c, 1]
        p = params[c]
        nh, nw = patch.shape
        wcx = ox + 0.5 * (nw - 1)
        wcy = oy + 0.5 * (nh - 1)
        half = 0.5 * min(nh, nw)
        if cold[c]:
            _cold_start(patch, ox, oy, p[0], p[1], p)
        status = _ST_MAXITER
        ssr, npix = _normal_equations(patch, ox, oy, p, H, g)
        evals = 1
        lam = 1e-3
        if not math.isfinite(ssr):
            status = _ST_NONFINITE
        else:
            while evals <= max_iter + 1:
                for i in range(N_PARAMS):
                    for j in range(N_PARAMS):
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
                    for i in range(N_PARAMS):
                        p[i] += delta[i]
                    status = _ST_OK
                    break
                if evals > max_iter:
                    break
                for i in range(N_PARAMS):
                    pn[i] = p[i] + delta[i]
                if pn[4] < _MIN_BLUR_PX:
                    pn[4] = _MIN_BLUR_PX
                ssr_n, _ = _normal_equations(patch, ox, oy, pn, Hn, gn)
                evals += 1
                if math.isfinite(ssr_n) and ssr_n <= ssr:
                    for i in range(N_PARAMS):
                        p[i] = pn[i]
                        g[i] = gn[i]
                        for j in range(N_PARAMS):
                            H[i, j] = Hn[i, j]
                    ssr = ssr_n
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
        # covariance of (cx, cy): columns 0 and 1 of H^-1
        ok_inv = True
        for col in range(2):
            for i in range(N_PARAMS):
                e[i] = 0.0
            e[col] = 1.0
            if not _cholesky_solve(H, e, Hinv_col, L):
                ok_inv = False
                break
            cov_xy[c, 0, col] = Hinv_col[0]
            cov_xy[c, 1, col] = Hinv_col[1]
        if not ok_inv:
            cov_xy[c, :, :] = np.nan
            if status == _ST_OK:
                status = _ST_DIVERGED
        ssr_out[c] = ssr
        n_out[c] = npix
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
    a = p[:, 5].copy()
    # theta1 into (-pi/2, pi/2]
    k1 = np.ceil((th1 - np.pi / 2) / np.pi)
    th1 = th1 - k1 * np.pi
    a = np.where(np.mod(k1, 2) != 0, -a, a)
    # theta2 into (-pi, 0]
    k2 = np.ceil(th2 / np.pi)
    th2 = th2 - k2 * np.pi
    a = np.where(np.mod(k2, 2) != 0, -a, a)
    p[:, 2], p[:, 3], p[:, 5] = th1, th2, a
    pol = np.where(a > 0, 1, np.where(a < 0, -1, 0)).astype(np.int64)
    return p, pol


def _window_origin(guess_xy_px: F64, half_window_px: int) -> NDArray[np.int64]:
    """Integer top-left corner of the (2R+1)^2 window centred on the rounded guess."""
    return (np.rint(guess_xy_px).astype(np.int64) - half_window_px).astype(np.int64)


def fit_xcorner_patches(
    patches: F64,
    patch_origins_xy_px: NDArray[np.int64] | F64,
    guesses_xy_px: F64,
    *,
    init: CornerFit | None = None,
    max_iter: int = 8,
    valid: NDArray[np.bool_] | None = None,
) -> CornerFit:
    """Fit the corner model to pre-cut windows (the batched core of :func:`fit_xcorners`).

    Parameters
    ----------
    patches : (N, W, W) float64 windows (DN).
    patch_origins_xy_px : (N, 2) full-image coordinates of each window's top-left pixel centre.
    guesses_xy_px : (N, 2) starting positions, px.
    init : previous result for the same corners (warm start of angles, blur, contrast, offset); corners whose
        ``init`` is not converged start cold.
    max_iter : maximum number of model evaluations after the first one.
    valid : (N,) windows that may be fitted; the others come back NaN, not converged.

    Returns
    -------
    CornerFit
    """
    n = patches.shape[0]
    if valid is None:
        valid = np.ones(n, dtype=bool)
    guesses = np.asarray(guesses_xy_px, dtype=np.float64).reshape(n, 2)
    valid = valid & np.all(np.isfinite(guesses), axis=1)
    params = np.zeros((n, N_PARAMS))
    params[:, 0:2] = guesses
    cold = np.ones(n, dtype=bool)
    if init is not None and len(init) == n:
        warm = init.converged & np.isfinite(init.blur_px) & np.all(np.isfinite(init.angles_rad), axis=1)
        params[warm, 2:4] = init.angles_rad[warm]
        params[warm, 4] = init.blur_px[warm]
        params[warm, 5] = 0.5 * init.contrast_dn[warm] * init.polarity[warm]
        params[warm, 6] = init.offset_dn[warm]
        cold = ~warm
    out = CornerFit.empty(n)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return out
    pp = np.ascontiguousarray(params[idx])
    cov = np.empty((idx.size, 2, 2))
    ssr = np.empty(idx.size)
    npix = np.empty(idx.size, dtype=np.int64)
    iters = np.empty(idx.size, dtype=np.int64)
    status = np.empty(idx.size, dtype=np.int64)
    sub = patches if idx.size == n else patches[idx]
    _fit_batch(
        np.ascontiguousarray(sub, dtype=np.float64),
        np.ascontiguousarray(np.asarray(patch_origins_xy_px, dtype=np.float64)[idx]),
        pp,
        np.ascontiguousarray(cold[idx]),
        int(max_iter),
        cov,
        ssr,
        npix,
        iters,
        status,
    )
    pn, pol = _normalise(pp)
    dof = np.maximum(npix - N_PARAMS, 1)
    var_r = ssr / dof
    # a flat or noise-only window "fits" a vanishing corner: demand a contrast above the residual level
    significant = 2.0 * np.abs(pn[:, 5]) >= np.maximum(MIN_CONTRAST_DN, MIN_CONTRAST_TO_RESIDUAL * np.sqrt(var_r))
    ok = (status == _ST_OK) & significant
    sig = np.sqrt(np.stack([cov[:, 0, 0], cov[:, 1, 1]], axis=1) * var_r[:, None])
    okf = ok[:, None]
    out.xy_px[idx] = np.where(okf, pn[:, 0:2], np.nan)
    out.sigma_xy_px[idx] = np.where(okf, sig, np.nan)
    out.angles_rad[idx] = np.where(okf, pn[:, 2:4], np.nan)
    out.blur_px[idx] = np.where(ok, pn[:, 4], np.nan)
    out.contrast_dn[idx] = np.where(ok, 2.0 * np.abs(pn[:, 5]), np.nan)
    out.offset_dn[idx] = np.where(ok, pn[:, 6], np.nan)
    out.residual_dn[idx] = np.where(ok, np.sqrt(var_r), np.nan)
    out.converged[idx] = ok
    out.iterations[idx] = iters
    out.polarity[idx] = np.where(ok, pol, 0)
    return out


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
    fit = fit_xcorner_patches(patches, origins, guesses, init=init, max_iter=max_iter, valid=valid)
    # one recentring pass for fits that ended far from their window centre
    centre = origins + R
    off = np.abs(fit.xy_px - centre)
    redo = np.flatnonzero(fit.converged & np.any(off > _RECENTRE_PX, axis=1))
    if redo.size:
        g2 = fit.xy_px[redo]
        o2 = _window_origin(g2, R)
        p2, v2 = _cut_patches(img, o2, size, (int(origin_xy_px[0]), int(origin_xy_px[1])))
        f2 = fit_xcorner_patches(p2, o2, g2, init=fit.take(redo), max_iter=max_iter, valid=v2)
        for name in CornerFit.__dataclass_fields__:
            getattr(fit, name)[redo] = getattr(f2, name)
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
