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

Noise model: Gaussian read noise, shot noise with variance ``gain * signal``, then rounding and clipping to 0..255.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr, owens_t

F64 = NDArray[np.float64]

CUT_SIGMA = 7.0
"""Edges farther than this many sigma from a point are ignored (neglected mass < Phi(-7) = 1.3e-12)."""

MIN_BLUR_SIGMA_PX = 0.15
"""Smallest supported PSF sigma; below it the Gauss-Legendre order needed grows without bound."""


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
        w, h = self.cols * self.square_mm, self.rows * self.square_mm
        return self.map_mm(np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]))

    def white_polygons_px(self) -> list[F64]:
        """The white squares in the image, each ``(4, 2)`` px (square (i, j) is white when i + j is odd)."""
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
    x, y = poly[:, 0], poly[:, 1]
    area2 = float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    if area2 == 0.0:
        raise RenderError("degenerate polygon (zero area)")
    return poly if area2 > 0 else poly[::-1].copy()


def polygon_area_px2(poly: F64) -> float:
    """Unsigned area of a polygon ``(V,2)`` px (shoelace)."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)))


def _owen_tail(h_s: F64, l_px: F64, h_px: F64, sigma: float, cut: float) -> F64:
    """``T(h_s, l/h)``, with the closed form ``sign(l) * Phi(-h_s)/2`` once ``|l| / sigma`` exceeds ``cut``."""
    out = np.sign(l_px) * 0.5 * ndtr(-h_s)
    m = np.abs(l_px) < cut * sigma
    if np.any(m):
        out[m] = owens_t(h_s[m], l_px[m] / h_px[m])
    return out


def _edge_correction(P: F64, a: F64, b: F64, sigma: float, cut: float) -> tuple[F64, NDArray[np.bool_]]:
    """Owen's-T term of one directed edge ``a -> b`` (ccw polygon) at points ``P (N,2)``; also ``hs >= 0``.

    Returns ``(corr, on_inner_side)``: the blurred indicator is ``w - sum_edges corr``.
    """
    d = b - a
    length = float(np.hypot(d[0], d[1]))
    u = d / length
    rx, ry = P[:, 0] - a[0], P[:, 1] - a[1]
    t = rx * u[0] + ry * u[1]
    hs = u[0] * ry - u[1] * rx  # > 0 on the polygon's inner side for ccw orientation
    inner = hs >= 0.0
    h = np.abs(hs)
    dseg = np.where(t < 0.0, np.hypot(rx, ry), np.where(t > length, np.hypot(rx - d[0], ry - d[1]), h))
    m = dseg < cut * sigma
    corr = np.zeros(len(P))
    if np.any(m):
        hm = np.maximum(h[m], 1e-12 * sigma)
        hsig = hm / sigma
        tm = t[m]
        s = np.where(inner[m], 1.0, -1.0)
        corr[m] = s * (_owen_tail(hsig, length - tm, hm, sigma, cut) - _owen_tail(hsig, -tm, hm, sigma, cut))
    return corr, inner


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
    P = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    poly = _ccw(np.asarray(poly_xy, dtype=np.float64).reshape(-1, 2))
    inside = np.ones(len(P), dtype=bool)
    corr = np.zeros(len(P))
    for k in range(len(poly)):
        c, inner = _edge_correction(P, poly[k], poly[(k + 1) % len(poly)], sigma, cut)
        inside &= inner
        corr += c
    return inside.astype(np.float64) - corr


def _segment_distance(X: F64, Y: F64, a: F64, b: F64) -> F64:
    """Distance from points (any shape) to the segment ``a b``."""
    d = b - a
    rx, ry = X - a[0], Y - a[1]
    t = np.clip((rx * d[0] + ry * d[1]) / float(d @ d), 0.0, 1.0)
    return np.hypot(rx - t * d[0], ry - t * d[1])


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
    if not sigma >= MIN_BLUR_SIGMA_PX:
        raise RenderError(f"blur_sigma_px must be >= {MIN_BLUR_SIGMA_PX} (got {sigma})")
    poly = _ccw(np.asarray(poly_xy, dtype=np.float64).reshape(-1, 2))
    ox, oy = origin_xy_px
    H, W = shape_hw
    margin = cut * sigma + 1.0
    c0 = max(0, int(math.floor(poly[:, 0].min() - margin - ox)))
    c1 = min(W, int(math.ceil(poly[:, 0].max() + margin - ox)) + 1)
    r0 = max(0, int(math.floor(poly[:, 1].min() - margin - oy)))
    r1 = min(H, int(math.ceil(poly[:, 1].max() + margin - oy)) + 1)
    if c0 >= c1 or r0 >= r1:
        return None
    xs = ox + np.arange(c0, c1, dtype=np.float64)
    ys = oy + np.arange(r0, r1, dtype=np.float64)
    X, Y = np.meshgrid(xs, ys, indexing="xy")
    n = gauss_legendre_order(sigma) if n_gl is None else int(n_gl)
    off, wts = _gl_offsets(n)
    edges = [(poly[k], poly[(k + 1) % len(poly)]) for k in range(len(poly))]
    cov = np.ones(X.shape)
    dist = []
    for a, b in edges:
        u = (b - a) / np.hypot(*(b - a))
        cov[(u[0] * (Y - a[1]) - u[1] * (X - a[0])) < 0.0] = 0.0
        dist.append(_segment_distance(X, Y, a, b))
    # pixels an edge passes through: integrate the winding number on the nodes
    crossed = np.minimum.reduce(dist) < 0.7072
    if np.any(crossed):
        nodes = (np.column_stack([X[crossed], Y[crossed]])[:, None, :] + off[None, :, :]).reshape(-1, 2)
        inside = np.ones(len(nodes), dtype=bool)
        for a, b in edges:
            u = (b - a) / np.hypot(*(b - a))
            inside &= (u[0] * (nodes[:, 1] - a[1]) - u[1] * (nodes[:, 0] - a[0])) >= 0.0
        cov[crossed] = inside.reshape(-1, len(wts)).astype(np.float64) @ wts
    for (a, b), de in zip(edges, dist):
        near = de < cut * sigma + 0.7072
        if not np.any(near):
            continue
        nodes = (np.column_stack([X[near], Y[near]])[:, None, :] + off[None, :, :]).reshape(-1, 2)
        corr, _ = _edge_correction(nodes, a, b, sigma, cut)
        cov[near] -= corr.reshape(-1, len(wts)) @ wts
    return slice(r0, r1), slice(c0, c1), cov


# ---------------------------------------------------------------------------------------------- image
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
        b = board
        if jitter_xy_px is not None:
            dx, dy = jitter_xy_px[k]
            if dx != 0.0 or dy != 0.0:
                b = board.shifted(float(dx), float(dy))
        sig = float(b.blur_sigma_px)
        plate = polygon_coverage(b.plate_polygon_px(), sig, origin, (H, W), n_gl)
        if plate is None:
            continue
        rs, cs, cov = plate
        sub = img[rs, cs]
        sub *= 1.0 - cov
        sub += b.black_dn * cov
        for poly in b.white_polygons_px():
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
