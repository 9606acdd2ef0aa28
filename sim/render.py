"""Exact rendering of checkerboard targets: Gaussian PSF, then pixel-area integration (METHOD.md §1, §6).

A target is a plate (``cols x rows`` squares of ``square_mm``; the paper's 3x2 board of 100 mm squares) mapped
into the image by a homography ``H_img_from_target`` (target-plane mm, origin at the plate's top-left, x right,
y down -> image px, pixel centres at integer coordinates). For a pinhole camera with a tilted sensor and no lens
distortion the plane-to-image map is exactly projective, so every square is a convex quadrilateral in the image.

The image of one board is ``background + (black - background) * [plate] + (white - black) * [white squares]``,
where ``[P]`` is the indicator of polygon ``P`` blurred by the Gaussian PSF and then integrated over each pixel's
area. The blurred indicator is evaluated in closed form: split the polygon into the triangles
``(p, v_i, v_{i+1})`` and each triangle at the foot of the perpendicular from ``p`` into two right triangles;
a right triangle with its apex at the Gaussian's centre, adjacent leg ``h`` and opposite leg ``l`` carries the mass
``atan(l/h)/(2 pi) - T(h/sigma, l/h)`` with Owen's T function. The atan parts add up to the winding number, so

    [P]_sigma(p) = w(p) - sum_edges s_e * (T(h_e/sigma, l_b/h_e) - T(h_e/sigma, l_a/h_e))

and only edges closer than ``cut_sigma * sigma`` to ``p`` contribute. Pixel integration uses a tensor
Gauss-Legendre rule on the (smooth) blurred field; no sampling lattice is aligned to the edges and no
already-integrated image is blurred (both bias corner positions by 0.005-0.02 px).

Implementation (numba): one kernel per polygon walks the pixels of its footprint and, per pixel, only the edges
within the cut, summing the Gauss-Legendre nodes in place. Along an edge, away from its ends, every node's term
is ``Phi(-h/sigma)`` and the node sum collapses to a short Hermite series in the pixel centre's distance (exact
to ~1e-16, :func:`_band_coefficients`); only pixels near a vertex evaluate Owen's T per node (:func:`owens_t`,
Gauss-Legendre on its defining integral, equal to ``scipy.special.owens_t`` to ~2e-16).

Noise model: Gaussian read noise, shot noise with variance ``gain * signal``, then rounding and clipping to 0..255.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

CUT_SIGMA = 7.0
"""Edges farther than this many sigma from a point are ignored (neglected mass < Phi(-7) = 1.3e-12)."""

MIN_BLUR_SIGMA_PX = 0.15
"""Smallest supported PSF sigma; below it the Gauss-Legendre order needed grows without bound."""

_HALF_DIAG_PX = 0.7072
"""Just over half a pixel diagonal: no Gauss-Legendre node is farther than this from its pixel centre."""


class RenderError(ValueError):
    """Bad rendering input (non-finite homography, board behind the camera, blur too small, bad shape)."""


# ---------------------------------------------------------------------------------------------- board geometry
@dataclass(frozen=True)
class BoardSpec:
    """One checkerboard target as seen in the image (METHOD.md §1).

    Parameters
    ----------
    H_img_from_target : (3, 3) float64
        Homography from target-plane mm (origin at the plate's top-left, x right, y down) to image px.
    black_dn, white_dn : float
        Grey levels of the black and white squares (DN, before noise).
    blur_sigma_px : float
        Gaussian PSF sigma in px, applied before pixel integration.
    cols, rows, square_mm : int, int, float
        Board layout; row 0 starts with a black square (black-white-black for the 3x2 board).
    """

    H_img_from_target: F64
    black_dn: float = 30.0
    white_dn: float = 220.0
    blur_sigma_px: float = 1.0
    cols: int = 3
    rows: int = 2
    square_mm: float = 100.0
    _H: F64 = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        H = np.asarray(self.H_img_from_target, dtype=np.float64).reshape(3, 3).copy()
        if not np.all(np.isfinite(H)):
            raise RenderError("H_img_from_target must be finite")
        H.setflags(write=False)
        object.__setattr__(self, "H_img_from_target", H)
        object.__setattr__(self, "_H", H)

    def map_mm(self, xy_mm: F64) -> F64:
        """Apply ``H_img_from_target`` to target-plane points ``(N,2)`` mm; returns image px ``(N,2)``."""
        p = np.asarray(xy_mm, dtype=np.float64).reshape(-1, 2)
        q = np.column_stack([p, np.ones(len(p))]) @ self._H.T
        if np.any(q[:, 2] <= 0):
            raise RenderError("board point maps behind the camera (homography w <= 0)")
        return q[:, :2] / q[:, 2:3]

    def inner_corners_px(self) -> F64:
        """Exact image positions of the inner X-corners, row-major; ``(2, 2)`` for the 3x2 board (corner 0 left)."""
        s = self.square_mm
        pts = [(i * s, j * s) for j in range(1, self.rows) for i in range(1, self.cols)]
        return self.map_mm(np.array(pts, dtype=np.float64))

    def plate_polygon_px(self) -> F64:
        """The plate outline in the image, ``(4, 2)`` px."""
        return self._plate_px.copy()

    def white_polygons_px(self) -> list[F64]:
        """The white squares in the image, each ``(4, 2)`` px (square (i, j) is white when i + j is odd)."""
        return [p.copy() for p in self._whites_px]

    @cached_property
    def _plate_px(self) -> F64:
        w, h = self.cols * self.square_mm, self.rows * self.square_mm
        return self.map_mm(np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]))

    @cached_property
    def _whites_px(self) -> list[F64]:
        s = self.square_mm
        out = []
        for j in range(self.rows):
            for i in range(self.cols):
                if (i + j) % 2 == 1:
                    sq = [[i * s, j * s], [(i + 1) * s, j * s], [(i + 1) * s, (j + 1) * s], [i * s, (j + 1) * s]]
                    out.append(self.map_mm(np.array(sq)))
        return out

    def shifted(self, dx_px: float, dy_px: float) -> BoardSpec:
        """The same board with its image translated by ``(dx, dy)`` px (heat-haze jitter)."""
        T = np.array([[1.0, 0.0, dx_px], [0.0, 1.0, dy_px], [0.0, 0.0, 1.0]])
        return BoardSpec(
            T @ self._H, self.black_dn, self.white_dn, self.blur_sigma_px, self.cols, self.rows, self.square_mm
        )


def board_facing(
    center_xy_px: Sequence[float],
    square_px: float,
    angle_deg: float = 0.0,
    skew_deg: float = 0.0,
    **kw: float,
) -> BoardSpec:
    """A board seen face-on: an affine map with the plate centre at ``center_xy_px`` (convenience for tests).

    Parameters
    ----------
    center_xy_px : (2,)
        Image position of the plate centre (mean of the two inner corners of the 3x2 board).
    square_px : float
        Side of one square in px.
    angle_deg : float
        Rotation of the board in the image (positive turns x towards y, i.e. clockwise on screen).
    skew_deg : float
        Shear: target-plane y is tilted by this angle towards image x.
    **kw
        Passed on to :class:`BoardSpec` (``black_dn``, ``white_dn``, ``blur_sigma_px``, ``cols``, ``rows``,
        ``square_mm``).
    """
    square_mm = float(kw.get("square_mm", 100.0))
    cols = int(kw.get("cols", 3))
    rows = int(kw.get("rows", 2))
    k = square_px / square_mm
    a, sk = math.radians(angle_deg), math.tan(math.radians(skew_deg))
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    A = k * R @ np.array([[1.0, sk], [0.0, 1.0]])
    m = np.array([cols * square_mm / 2.0, rows * square_mm / 2.0])
    c = np.asarray(center_xy_px, dtype=np.float64).reshape(2)
    H = np.eye(3)
    H[:2, :2] = A
    H[:2, 2] = c - A @ m
    return BoardSpec(H, **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- exact maths
def gauss_legendre_order(blur_sigma_px: float) -> int:
    """Per-axis Gauss-Legendre order for pixel integration of a field blurred by ``blur_sigma_px``.

    ``max(4, ceil(4 / sigma))``; tests check that it agrees with a much higher order to < 1e-7 of the contrast.
    """
    return max(4, math.ceil(4.0 / blur_sigma_px))


@lru_cache(maxsize=64)
def _gl_offsets(n: int) -> tuple[F64, F64]:
    """Node offsets ``(n*n, 2)`` in px within a pixel ``[-0.5, 0.5]^2`` and their weights ``(n*n,)`` summing to 1."""
    x, w = np.polynomial.legendre.leggauss(n)
    x = 0.5 * x
    w = 0.5 * w
    ox, oy = np.meshgrid(x, x, indexing="xy")
    wx, wy = np.meshgrid(w, w, indexing="xy")
    off = np.column_stack([ox.ravel(), oy.ravel()])
    ww = (wx * wy).ravel()
    off.setflags(write=False)
    ww.setflags(write=False)
    return off, ww


def _ccw(poly: F64) -> F64:
    """The polygon with counter-clockwise orientation in the (x right, y down) frame's cross-product sense."""
    if not np.all(np.isfinite(poly)):
        raise RenderError("polygon vertices must be finite")
    nxt = np.concatenate([poly[1:], poly[:1]])
    area2 = float(np.sum(poly[:, 0] * nxt[:, 1] - nxt[:, 0] * poly[:, 1]))
    if area2 == 0.0:
        raise RenderError("degenerate polygon (zero area)")
    if ((poly[:, 0] == nxt[:, 0]) & (poly[:, 1] == nxt[:, 1])).any():
        raise RenderError("degenerate polygon (repeated vertex)")
    return poly if area2 > 0 else poly[::-1].copy()


def polygon_area_px2(poly: F64) -> float:
    """Unsigned area of a polygon ``(V,2)`` px (shoelace)."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)))


# ---------------------------------------------------------------------------------------------- Owen's T
# T(h, a) = (1/2 pi) int_0^a exp(-h^2 (1 + x^2) / 2) / (1 + x^2) dx. For 0 <= a <= 1 the integrand is entire in
# h and analytic in x except for the poles at x = +-i, so a Gauss-Legendre rule on [-a, a] (even integrand: half
# the nodes) converges geometrically, the faster the smaller a. The rule for a in ((i-1)/10, i/10] has
# _OT_RULE_M[i-1] positive nodes, enough for an absolute error at the rounding level (~1e-16) for every h >= 0
# (found on a dense grid against scipy.special.owens_t; tests repeat the comparison).
_INV_2PI = 1.0 / (2.0 * math.pi)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_OT_RULE_M = np.array([3, 4, 5, 6, 7, 8, 8, 9, 10, 11], dtype=np.int64)


def _owen_rules(ms: NDArray[np.int64]) -> tuple[NDArray[np.int64], F64, F64]:
    """Start index per rule, squared positive nodes and weights / (2 pi) of the ``2m``-point Gauss-Legendre
    rules on [-1, 1], concatenated."""
    start, x2, wt = [], [], []
    k = 0
    for m in ms:
        x, w = np.polynomial.legendre.leggauss(2 * int(m))
        start.append(k)
        x2.append(x[m:] ** 2)
        wt.append(w[m:] * _INV_2PI)
        k += int(m)
    return np.array(start, dtype=np.int64), np.concatenate(x2), np.concatenate(wt)


_OT_START, _OT_X2, _OT_W = _owen_rules(_OT_RULE_M)


@nb.njit(cache=True, fastmath=False, inline="always")
def _norm_sf(x: float) -> float:
    """Standard normal upper tail ``Phi(-x) = erfc(x / sqrt 2) / 2`` (accurate far into the tail)."""
    return 0.5 * math.erfc(x * _INV_SQRT2)


@nb.njit(cache=True, fastmath=False)
def _owens_t_unit(h: float, a: float) -> float:
    """``T(h, a)`` for ``0 <= a <= 1``: a Gauss-Legendre rule on the defining integral, its order set by ``a``."""
    i = min(max(math.ceil(a * 10.0) - 1, 0), 9)
    k0 = _OT_START[i]
    nhh = -0.5 * h * h
    aa = a * a
    s = 0.0
    for k in range(k0, k0 + _OT_RULE_M[i]):
        r = 1.0 + aa * _OT_X2[k]
        s += _OT_W[k] * math.exp(nhh * r) / r
    return a * s


@nb.njit(cache=True, fastmath=False)
def _owens_t_q(h: float, a: float, q_h: float) -> float:
    """Owen's T ``T(h, a)`` for any real ``h, a``; ``q_h`` is ``Phi(-|h|)`` when the caller has it, else < 0.

    ``T(-h, a) = T(h, a)``, ``T(h, -a) = -T(h, a)``, and for ``a > 1``, ``h >= 0``
    ``T(h, a) = [Phi(-h) + Phi(-a h)] / 2 - Phi(-h) Phi(-a h) - T(a h, 1/a)`` (Owen 1956).
    """
    if math.isnan(h) or math.isnan(a):
        return math.nan
    h = abs(h)
    fa = abs(a)
    if math.isinf(h):
        res = 0.0
    elif fa <= 1.0:
        res = _owens_t_unit(h, fa)
    else:
        qh = q_h if q_h >= 0.0 else _norm_sf(h)
        if math.isinf(fa):
            res = 0.5 * qh
        else:
            lam = fa * h
            ql = _norm_sf(lam)
            res = 0.5 * (qh + ql) - qh * ql - _owens_t_unit(lam, 1.0 / fa)
    return -res if a < 0.0 else res


@nb.njit(cache=True, fastmath=False)
def _owens_t_array(h: F64, a: F64) -> F64:
    """Elementwise :func:`_owens_t_q` over two equal-length 1-d arrays."""
    out = np.empty(h.size)
    for i in range(h.size):
        out[i] = _owens_t_q(h[i], a[i], -1.0)
    return out


def owens_t(h: ArrayLike, a: ArrayLike) -> F64:
    """Owen's T function, elementwise with broadcasting (drop-in for ``scipy.special.owens_t``, float64).

    ``T(h, a)`` is the probability that ``X > h`` and ``0 < Y < a X`` for independent standard normals; the
    Gaussian mass of a right triangle with its apex at the Gaussian's centre is ``atan(a)/(2 pi) - T(h, a)``
    (module docstring). Absolute error ~1e-16 (tests compare with scipy on a dense grid).
    """
    hb, ab = np.broadcast_arrays(np.asarray(h, dtype=np.float64), np.asarray(a, dtype=np.float64))
    out = _owens_t_array(np.ascontiguousarray(hb).ravel(), np.ascontiguousarray(ab).ravel())
    return out.reshape(hb.shape)


# ---------------------------------------------------------------------------------------------- kernels
@nb.njit(cache=True, fastmath=False, inline="always")
def _edge_term(
    px: float, py: float, ax: float, ay: float, dx: float, dy: float, length: float, ux: float, uy: float,
    sigma: float, cut_px: float,
) -> tuple[float, bool]:  # fmt: skip
    """Owen's-T term of the directed edge ``a -> a + d`` (ccw polygon) at point ``p``, and whether ``p`` is on its
    inner side.

    The term is ``s * (T(h/sigma, l_b/h) - T(h/sigma, l_a/h))`` with ``h`` the distance to the edge's line, ``l_a``
    and ``l_b`` the signed offsets of the edge's ends from the foot of the perpendicular and ``s = +1`` on the inner
    side; 0 when the segment is farther than ``cut_px``. ``T(h/sigma, l/h)`` becomes its limit
    ``sign(l) Phi(-h/sigma) / 2`` once ``|l| >= cut_px``. The blurred indicator is ``w - sum_edges term``.
    """
    rx = px - ax
    ry = py - ay
    t = rx * ux + ry * uy
    hs = ux * ry - uy * rx  # > 0 on the polygon's inner side for ccw orientation
    inner = hs >= 0.0
    h = abs(hs)
    if t < 0.0:
        dseg2 = rx * rx + ry * ry
    elif t > length:
        dseg2 = (rx - dx) * (rx - dx) + (ry - dy) * (ry - dy)
    else:
        dseg2 = h * h
    if not dseg2 < cut_px * cut_px:
        return 0.0, inner
    hm = max(h, 1e-12 * sigma)
    hsig = hm / sigma
    lb = length - t
    la = -t
    exact_b = abs(lb) < cut_px
    exact_a = abs(la) < cut_px
    q = _norm_sf(hsig) if not (exact_b and exact_a) else -1.0  # Phi(-hsig): the tails, or T's a > 1 identity
    if exact_b:
        tb = _owens_t_q(hsig, lb / hm, q)
    else:
        tb = 0.5 * q if lb > 0.0 else -0.5 * q
    if exact_a:
        ta = _owens_t_q(hsig, la / hm, q)
    else:
        ta = 0.5 * q if la > 0.0 else -0.5 * q
    return (tb - ta if inner else ta - tb), inner


@nb.njit(cache=True, fastmath=False)
def _edge_frame(poly: F64) -> F64:
    """Per-edge constants ``(V, 8)``: ``ax, ay, dx, dy, length, ux, uy, |d|^2`` of edge ``k -> k+1``."""
    V = poly.shape[0]
    out = np.empty((V, 8))
    for k in range(V):
        j = (k + 1) % V
        dx = poly[j, 0] - poly[k, 0]
        dy = poly[j, 1] - poly[k, 1]
        length = math.hypot(dx, dy)
        out[k, 0] = poly[k, 0]
        out[k, 1] = poly[k, 1]
        out[k, 2] = dx
        out[k, 3] = dy
        out[k, 4] = length
        out[k, 5] = dx / length
        out[k, 6] = dy / length
        out[k, 7] = dx * dx + dy * dy
    return out


@nb.njit(cache=True, fastmath=False)
def _blurred_points(P: F64, poly: F64, sigma: float, cut: float) -> F64:
    """Kernel of :func:`blurred_polygon`: ``w(p) - sum_edges term_e(p)`` at each point."""
    E = _edge_frame(poly)
    V = E.shape[0]
    cut_px = cut * sigma
    out = np.empty(P.shape[0])
    for i in range(P.shape[0]):
        inside = True
        corr = 0.0
        for e in range(V):
            c, inner = _edge_term(P[i, 0], P[i, 1], E[e, 0], E[e, 1], E[e, 2], E[e, 3], E[e, 4], E[e, 5], E[e, 6],
                                  sigma, cut_px)  # fmt: skip
            inside &= inner
            corr += c
        out[i] = (1.0 if inside else 0.0) - corr
    return out


_BAND_MAX_TERMS = 30
"""Most even Taylor terms used for an edge's band pixels; edges needing more (very small blur) use the nodes."""

_BAND_TOL = 1e-18
"""Bound on the first neglected Taylor term of a band pixel's node sum (coverage units)."""


@nb.njit(cache=True, fastmath=False)
def _band_coefficients(E: F64, off: F64, wts: F64, sigma: float) -> tuple[F64, NDArray[np.int64]]:
    """Per-edge Taylor coefficients ``c_j = sum_k w_k d_k^(2j) / (2j)!`` of the nodes' normal offsets.

    ``d_k = n . off_k / sigma`` with ``n`` the edge's inner unit normal. Inside an edge's band (every node of the
    pixel within the cut of the edge's line and farther than the cut from both ends) the node sum of the edge's
    term is ``sum_k w_k Phi(-(x + d_k))`` with ``x`` the pixel centre's signed distance in sigma; expanding
    ``Phi(-(x + d)) = Phi(-x) + phi(x) sum_n He_(n-1)(x) (-d)^n / n!`` (Hermite polynomials) and using the nodes'
    point symmetry (odd moments vanish) gives ``W Phi(-x) + phi(x) sum_j He_(2j-1)(x) c_j``. The number of terms
    ``J`` per edge follows from Cramer's bound ``|He_n(x)| exp(-x^2/4) <= 1.0865 sqrt(n!)``; ``J = -1`` (no band
    shortcut) when more than :data:`_BAND_MAX_TERMS` would be needed.
    """
    V = E.shape[0]
    coef = np.zeros((V, _BAND_MAX_TERMS + 1))
    nterms = np.full(V, -1, dtype=np.int64)
    for e in range(V):
        nx = -E[e, 6]
        ny = E[e, 5]
        dmax = 0.0
        for k in range(wts.shape[0]):
            dmax = max(dmax, abs(nx * off[k, 0] + ny * off[k, 1]) / sigma)
        J = -1
        for j in range(1, _BAND_MAX_TERMS + 2):
            n = 2 * j
            # bound on the n-th term: 1.0865/sqrt(2 pi) sqrt((n-1)!) dmax^n / n!
            lg = math.log(0.4335) + 0.5 * math.lgamma(n) - math.lgamma(n + 1.0)
            lg += n * math.log(dmax) if dmax > 0.0 else -math.inf
            if lg < math.log(_BAND_TOL):
                J = j - 1
                break
        if J < 0:
            continue  # too many terms needed: nodes only
        fact = 1.0
        for j in range(1, J + 1):
            fact *= (2 * j - 1) * (2 * j)
            s = 0.0
            for k in range(wts.shape[0]):
                d = (nx * off[k, 0] + ny * off[k, 1]) / sigma
                s += wts[k] * d ** (2 * j)
            coef[e, j] = s / fact
        nterms[e] = J
    return coef, nterms


@nb.njit(cache=True, fastmath=False, inline="always")
def _band_sum(x: float, coef: F64, e: int, J: int, w_sum: float) -> float:
    """``W Phi(-x) + phi(x) sum_{j=1..J} He_(2j-1)(x) c_j`` (see :func:`_band_coefficients`)."""
    he_prev = 1.0  # He_(m-1)
    he = x  # He_m, m odd
    s = 0.0
    m = 1
    for j in range(1, J + 1):
        s += he * coef[e, j]
        he_even = x * he - m * he_prev  # He_(m+1) = x He_m - m He_(m-1)
        he_prev = he_even
        he = x * he_even - (m + 1) * he
        m += 2
    return w_sum * _norm_sf(x) + math.exp(-0.5 * x * x) * _INV_SQRT_2PI * s


@nb.njit(cache=True, fastmath=False)
def _coverage_kernel(
    poly: F64, ox: float, oy: float, r0: int, r1: int, c0: int, c1: int, off: F64, wts: F64, sigma: float,
    cut: float,
) -> F64:  # fmt: skip
    """Kernel of :func:`polygon_coverage` on rows ``r0:r1``, columns ``c0:c1`` (pixel centre ``(ox + c, oy + r)``).

    Per pixel: the winding number at the centre, or its node average where an edge passes within a half
    diagonal; minus, for each edge whose segment is within ``cut * sigma + sqrt(2)/2`` of the centre, the node
    average of that edge's Owen's-T term.
    """
    E = _edge_frame(poly)
    V = E.shape[0]
    n_nodes = wts.shape[0]
    cut_px = cut * sigma
    near2 = (cut_px + _HALF_DIAG_PX) ** 2
    coef, nterms = _band_coefficients(E, off, wts, sigma)
    w_sum = 0.0
    for k in range(n_nodes):
        w_sum += wts[k]
    cov = np.empty((r1 - r0, c1 - c0))
    dist2 = np.empty(V)
    for r in range(r0, r1):
        Y = oy + r
        for c in range(c0, c1):
            X = ox + c
            inside = True
            dmin2 = np.inf
            for e in range(V):
                rx = X - E[e, 0]
                ry = Y - E[e, 1]
                if E[e, 5] * ry - E[e, 6] * rx < 0.0:
                    inside = False
                s = min(max((rx * E[e, 2] + ry * E[e, 3]) / E[e, 7], 0.0), 1.0)
                qx = rx - s * E[e, 2]
                qy = ry - s * E[e, 3]
                d2 = qx * qx + qy * qy
                dist2[e] = d2
                dmin2 = min(dmin2, d2)
            v = 1.0 if inside else 0.0
            if dmin2 < _HALF_DIAG_PX * _HALF_DIAG_PX:
                v = 0.0  # an edge crosses the pixel: integrate the winding number on the nodes
                for k in range(n_nodes):
                    nx = X + off[k, 0]
                    ny = Y + off[k, 1]
                    ins = True
                    for e in range(V):
                        if not E[e, 5] * (ny - E[e, 1]) - E[e, 6] * (nx - E[e, 0]) >= 0.0:
                            ins = False
                            break
                    if ins:
                        v += wts[k]
            for e in range(V):
                if not dist2[e] < near2:
                    continue
                J = nterms[e]
                if J >= 0:
                    rx = X - E[e, 0]
                    ry = Y - E[e, 1]
                    hc = E[e, 5] * ry - E[e, 6] * rx
                    tc = rx * E[e, 5] + ry * E[e, 6]
                    m = _HALF_DIAG_PX  # every node within m of the centre: all in the band or none
                    if abs(hc) + m < cut_px and tc - m >= cut_px and tc + m <= E[e, 4] - cut_px:
                        # band pixel: every node's term is sign * Phi(-|h|/sigma) = Phi(-h/sigma) - [h < 0]
                        g = _band_sum(hc / sigma, coef, e, J, w_sum)
                        if abs(hc) < _HALF_DIAG_PX:
                            for k in range(n_nodes):
                                hk = E[e, 5] * (Y + off[k, 1] - E[e, 1]) - E[e, 6] * (X + off[k, 0] - E[e, 0])
                                if hk < 0.0:
                                    g -= wts[k]
                        elif hc < 0.0:
                            g -= w_sum
                        v -= g
                        continue
                acc = 0.0
                for k in range(n_nodes):
                    term, _ = _edge_term(X + off[k, 0], Y + off[k, 1], E[e, 0], E[e, 1], E[e, 2], E[e, 3], E[e, 4],
                                         E[e, 5], E[e, 6], sigma, cut_px)  # fmt: skip
                    acc += wts[k] * term
                v -= acc
            cov[r - r0, c - c0] = v
    return cov


# ---------------------------------------------------------------------------------------------- exact blur
def blurred_polygon(points_xy: F64, poly_xy: F64, sigma: float, cut: float = CUT_SIGMA) -> F64:
    """Gaussian-blurred indicator of a convex polygon at points, exact (Owen's T decomposition).

    Parameters
    ----------
    points_xy : (N, 2) float64
        Evaluation points, px.
    poly_xy : (V, 2) float64
        Convex polygon vertices, px (either orientation).
    sigma : float
        PSF sigma, px.
    cut : float
        Edges farther than ``cut * sigma`` are neglected (error < ``Phi(-cut)`` per edge).

    Returns
    -------
    (N,) float64 in [0, 1].
    """
    if not (sigma > 0.0 and math.isfinite(sigma)):
        raise RenderError(f"sigma must be positive and finite (got {sigma})")
    P = np.ascontiguousarray(np.asarray(points_xy, dtype=np.float64).reshape(-1, 2))
    poly = np.ascontiguousarray(_ccw(np.asarray(poly_xy, dtype=np.float64).reshape(-1, 2)))
    return _blurred_points(P, poly, float(sigma), float(cut))


def polygon_coverage(
    poly_xy: F64,
    sigma: float,
    origin_xy_px: tuple[float, float],
    shape_hw: tuple[int, int],
    n_gl: int | None = None,
    cut: float = CUT_SIGMA,
) -> tuple[slice, slice, F64] | None:
    """Pixel-integrated blurred indicator of a convex polygon on the part of the grid it touches.

    The grid has ``shape_hw`` pixels whose top-left pixel centre is at ``origin_xy_px``. Returns
    ``(row_slice, col_slice, coverage)`` with ``coverage`` in [0, 1], or ``None`` if the polygon's blurred
    footprint misses the grid. The pixel integral of ``w - sum_e corr_e`` is taken term by term on one
    ``n_gl x n_gl`` Gauss-Legendre rule: ``w`` only at pixels an edge crosses, each edge's Owen's-T term only at
    pixels within ``cut * sigma + sqrt(2)/2`` of that edge (everywhere else it is below ``Phi(-cut)``).
    """
    if not (sigma >= MIN_BLUR_SIGMA_PX and math.isfinite(sigma)):
        raise RenderError(f"blur_sigma_px must be finite and >= {MIN_BLUR_SIGMA_PX} (got {sigma})")
    poly = np.ascontiguousarray(_ccw(np.asarray(poly_xy, dtype=np.float64).reshape(-1, 2)))
    ox, oy = float(origin_xy_px[0]), float(origin_xy_px[1])
    H, W = shape_hw
    margin = cut * sigma + 1.0
    c0 = max(0, int(math.floor(poly[:, 0].min() - margin - ox)))
    c1 = min(W, int(math.ceil(poly[:, 0].max() + margin - ox)) + 1)
    r0 = max(0, int(math.floor(poly[:, 1].min() - margin - oy)))
    r1 = min(H, int(math.ceil(poly[:, 1].max() + margin - oy)) + 1)
    if c0 >= c1 or r0 >= r1:
        return None
    n = gauss_legendre_order(sigma) if n_gl is None else int(n_gl)
    off, wts = _gl_offsets(n)
    cov = _coverage_kernel(poly, ox, oy, r0, r1, c0, c1, off, wts, float(sigma), float(cut))
    return slice(r0, r1), slice(c0, c1), cov


# ---------------------------------------------------------------------------------------------- image
def _jittered(board: BoardSpec, jitter_xy_px: Sequence[Sequence[float]] | None, k: int) -> BoardSpec:
    """Board ``k`` shifted by its haze jitter, if any."""
    if jitter_xy_px is not None:
        dx, dy = jitter_xy_px[k]
        if dx != 0.0 or dy != 0.0:
            return board.shifted(float(dx), float(dy))
    return board


def render(
    shape_hw: tuple[int, int],
    boards: Sequence[BoardSpec],
    background_dn: float = 120.0,
    *,
    origin_xy_px: tuple[float, float] = (0.0, 0.0),
    read_noise_dn: float = 0.0,
    shot_noise_gain: float = 0.0,
    rng: np.random.Generator | None = None,
    quantize: bool = True,
    jitter_xy_px: Sequence[Sequence[float]] | None = None,
    n_gl: int | None = None,
) -> NDArray[np.uint8] | F64:
    """Render boards onto a constant background, exactly (module docstring), then add noise.

    Parameters
    ----------
    shape_hw : (int, int)
        Output height and width in px.
    boards : sequence of BoardSpec
        Boards in painting order (later boards cover earlier ones: pass them far to near).
    background_dn : float
        Background grey level.
    origin_xy_px : (float, float)
        Full-image coordinates of the output's top-left pixel centre (crop/region renders).
    read_noise_dn : float
        Gaussian read-noise sigma, DN.
    shot_noise_gain : float
        Shot-noise variance per DN of signal (variance = gain * signal).
    rng : numpy Generator, optional
        Noise source; a fresh unseeded one when noise is requested and none is given.
    quantize : bool
        True: round and clip to 0..255 and return uint8. False: return the float64 image.
    jitter_xy_px : sequence of (2,), optional
        Per-board image shift (dx, dy) px, e.g. heat haze.
    n_gl : int, optional
        Gauss-Legendre order override (default from each board's blur, :func:`gauss_legendre_order`).

    Returns
    -------
    (H, W) uint8 or float64 image.
    """
    H, W = int(shape_hw[0]), int(shape_hw[1])
    if H <= 0 or W <= 0:
        raise RenderError(f"shape_hw must be positive, got {shape_hw}")
    if jitter_xy_px is not None and len(jitter_xy_px) != len(boards):
        raise RenderError("jitter_xy_px needs one (dx, dy) per board")
    origin = (float(origin_xy_px[0]), float(origin_xy_px[1]))
    img = np.full((H, W), float(background_dn))
    for k, board in enumerate(boards):
        b = _jittered(board, jitter_xy_px, k)
        sig = float(b.blur_sigma_px)
        plate_px = b._plate_px
        reach = CUT_SIGMA * sig + 1.0  # the blurred footprint's reach beyond the plate
        if (
            plate_px[:, 0].max() + reach < origin[0]
            or plate_px[:, 0].min() - reach > origin[0] + W - 1
            or plate_px[:, 1].max() + reach < origin[1]
            or plate_px[:, 1].min() - reach > origin[1] + H - 1
        ):
            continue  # misses the grid (a region render of a far-away board)
        plate = polygon_coverage(plate_px, sig, origin, (H, W), n_gl)
        if plate is None:
            continue
        rs, cs, cov = plate
        sub = img[rs, cs]
        sub *= 1.0 - cov
        sub += b.black_dn * cov
        for poly in b._whites_px:
            white = polygon_coverage(poly, sig, origin, (H, W), n_gl)
            if white is not None:
                wr, wc, wcov = white
                img[wr, wc] += (b.white_dn - b.black_dn) * wcov
    if read_noise_dn > 0.0 or shot_noise_gain > 0.0:
        if read_noise_dn < 0.0 or shot_noise_gain < 0.0:
            raise RenderError("noise parameters must be >= 0")
        rng = np.random.default_rng() if rng is None else rng
        var = read_noise_dn**2 + shot_noise_gain * np.maximum(img, 0.0)
        img = img + rng.standard_normal(img.shape) * np.sqrt(var)
    if not quantize:
        return img
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------- points
def render_points(
    points_xy: F64,
    boards: Sequence[BoardSpec],
    background_dn: float = 120.0,
    *,
    jitter_xy_px: Sequence[Sequence[float]] | None = None,
) -> F64:
    """The blurred irradiance of the boards at arbitrary points ``(N, 2)`` (px of the boards' image), noise-free.

    A point-aperture sensor samples exactly this at its pixel centres; with lens distortion
    (:meth:`bridgecam.sim.scene.Scene.render_regions`) the points are the pixel centres mapped into the
    undistorted image. Boards are painted in order, as :func:`render` paints them.
    """
    P = np.ascontiguousarray(np.asarray(points_xy, dtype=np.float64).reshape(-1, 2))
    if jitter_xy_px is not None and len(jitter_xy_px) != len(boards):
        raise RenderError("jitter_xy_px needs one (dx, dy) per board")
    img = np.full(len(P), float(background_dn))
    for k, board in enumerate(boards):
        b = _jittered(board, jitter_xy_px, k)
        sig = float(b.blur_sigma_px)
        if not (sig >= MIN_BLUR_SIGMA_PX and math.isfinite(sig)):
            raise RenderError(f"blur_sigma_px must be finite and >= {MIN_BLUR_SIGMA_PX} (got {sig})")
        plate = b._plate_px
        reach = CUT_SIGMA * sig + 1.0
        near = (
            (P[:, 0] >= plate[:, 0].min() - reach)
            & (P[:, 0] <= plate[:, 0].max() + reach)
            & (P[:, 1] >= plate[:, 1].min() - reach)
            & (P[:, 1] <= plate[:, 1].max() + reach)
        )
        if not near.any():
            continue
        Q = np.ascontiguousarray(P[near])
        cov = blurred_polygon(Q, plate, sig)
        val = img[near] * (1.0 - cov) + b.black_dn * cov
        for poly in b._whites_px:
            val += (b.white_dn - b.black_dn) * blurred_polygon(Q, poly, sig)
        img[near] = val
    return img


# ---------------------------------------------------------------------------------------------- warm-up
def warm_up() -> F64:
    """Compile (or load from numba's cache) the rendering kernels on one small board; returns its float image."""
    H = np.array([[0.3, 0.0, 2.0], [0.0, 0.3, 2.0], [0.0, 0.0, 1.0]])
    img = render((64, 94), [BoardSpec(H, blur_sigma_px=1.0)], quantize=False)
    assert isinstance(img, np.ndarray)
    return img
