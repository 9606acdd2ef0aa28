"""Find 3x2 checkerboard targets: saddle detection, pairing of the two inner X-corners, verification.

1. Saddle response ``S = Ixy**2 - Ixx * Iyy`` (= -det Hessian, > 0 at a saddle) of the image smoothed at a scale
   tied to the square size (``sigma_H ~ 0.2 * square``, on a downsampled image for large squares).
   For an ideal X-corner of contrast A, ``pi * sigma_t**2 * sqrt(S) ~ A`` (``sigma_t`` the total smoothing),
   which turns the response into a contrast estimate in DN and the threshold into ``min_contrast_dn``.
   ``sign(Ixy)`` is the corner polarity (+1: quadrant below-right bright, see :mod:`.xcorner`).
2. Pairing: a left corner of polarity -1 and a right corner of polarity +1, side by side (baseline within
   30 degrees of horizontal) at the square spacing (METHOD.md §1: the inner corners are 100 mm apart).
3. Verification: the six square centres implied by the pair must read dark-bright-dark over bright-dark-bright;
   the score is the smallest bright-dark difference (DN). L-corners and T-junctions of the plate border and pairs
   across different boards fail this test.
4. Optional refinement of both corners with :func:`.xcorner.fit_xcorners`.
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np
from numpy.typing import NDArray

from bridgecam.detect.xcorner import auto_half_window_px, fit_xcorners
from bridgecam.schemas.regions import clip_region

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)

_MAX_BASELINE_TILT_RAD = math.radians(30.0)
_SPACING_TOL = 0.3  # accepted spacing range around the hint, relative
_MAX_CANDIDATES = 400


def _to_float(image: NDArray[np.generic]) -> NDArray[np.float32]:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.shape[2] == 3 else img[..., 0]
    return np.ascontiguousarray(img, dtype=np.float32)


def saddle_candidates(
    image_f32: NDArray[np.float32], sigma_px: float, min_contrast_dn: float
) -> tuple[F64, F64, NDArray[np.int64], NDArray[np.float32]]:
    """Saddle points of one image at one smoothing scale.

    Returns
    -------
    xy_px : (M, 2) positions (local maxima of the saddle response, parabola-refined), px in ``image_f32``.
    contrast_dn : (M,) contrast estimate ``pi * sigma_t**2 * sqrt(S)``.
    polarity : (M,) ``sign(Ixy)``.
    smooth : the smoothed image (used for the square-centre verification).
    """
    sm = cv2.GaussianBlur(image_f32, (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE)
    ixx = cv2.Sobel(sm, cv2.CV_32F, 2, 0, ksize=3, scale=0.25, borderType=cv2.BORDER_REPLICATE)
    iyy = cv2.Sobel(sm, cv2.CV_32F, 0, 2, ksize=3, scale=0.25, borderType=cv2.BORDER_REPLICATE)
    ixy = cv2.Sobel(sm, cv2.CV_32F, 1, 1, ksize=3, scale=0.25, borderType=cv2.BORDER_REPLICATE)
    resp = ixy * ixy - ixx * iyy
    np.maximum(resp, 0.0, out=resp)
    sig_t2 = sigma_px**2 + 1.0  # the 3x3 Sobel adds roughly unit variance of smoothing; blur is unknown
    thr = (min_contrast_dn / (math.pi * sig_t2)) ** 2
    k = max(3, 2 * int(round(sigma_px)) + 1)
    dil = cv2.dilate(resp, np.ones((k, k), np.uint8))
    h, w = resp.shape
    b = max(2, int(math.ceil(2 * sigma_px)))
    mask = (resp >= dil) & (resp > thr)
    mask[:b, :] = False
    mask[-b:, :] = False
    mask[:, :b] = False
    mask[:, -b:] = False
    ys, xs = np.nonzero(mask)
    if ys.size > _MAX_CANDIDATES:
        order = np.argsort(resp[ys, xs])[::-1][:_MAX_CANDIDATES]
        ys, xs = ys[order], xs[order]
    r0 = resp[ys, xs].astype(np.float64)
    # 3-point parabola per axis for a sub-pixel start
    rxm, rxp = resp[ys, xs - 1].astype(np.float64), resp[ys, xs + 1].astype(np.float64)
    rym, ryp = resp[ys - 1, xs].astype(np.float64), resp[ys + 1, xs].astype(np.float64)
    denx = rxm - 2 * r0 + rxp
    deny = rym - 2 * r0 + ryp
    ddx = np.where(denx < 0, 0.5 * (rxm - rxp) / np.where(denx < 0, denx, -1.0), 0.0).clip(-0.5, 0.5)
    ddy = np.where(deny < 0, 0.5 * (rym - ryp) / np.where(deny < 0, deny, -1.0), 0.0).clip(-0.5, 0.5)
    xy = np.column_stack([xs + ddx, ys + ddy])
    contrast = math.pi * sig_t2 * np.sqrt(r0)
    pol = np.where(ixy[ys, xs] > 0, 1, -1).astype(np.int64)
    return xy, contrast, pol, sm


def _sample(img: NDArray[np.float32], xy: F64) -> F64:
    """Bilinear samples of ``img`` at (K, 2) points; NaN outside."""
    h, w = img.shape
    x, y = xy[:, 0], xy[:, 1]
    out = np.full(len(xy), np.nan)
    ok = (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    if np.any(ok):
        x0 = np.minimum(np.floor(x[ok]).astype(int), w - 2)
        y0 = np.minimum(np.floor(y[ok]).astype(int), h - 2)
        fx, fy = x[ok] - x0, y[ok] - y0
        out[ok] = (
            img[y0, x0] * (1 - fx) * (1 - fy)
            + img[y0, x0 + 1] * fx * (1 - fy)
            + img[y0 + 1, x0] * (1 - fx) * fy
            + img[y0 + 1, x0 + 1] * fx * fy
        )
    return out


def _pair_scores(
    xy: F64, contrast: F64, pol: NDArray[np.int64], smooth: NDArray[np.float32], spacing_range: tuple[float, float]
) -> list[tuple[float, int, int]]:
    """All verified (score_dn, left index, right index) pairs, best first."""
    left = np.flatnonzero(pol < 0)
    right = np.flatnonzero(pol > 0)
    if left.size == 0 or right.size == 0:
        return []
    v = xy[right][None, :, :] - xy[left][:, None, :]  # (L, R, 2)
    d = np.hypot(v[..., 0], v[..., 1])
    ang = np.abs(np.arctan2(v[..., 1], v[..., 0]))
    ok = (d >= spacing_range[0]) & (d <= spacing_range[1]) & (ang < _MAX_BASELINE_TILT_RAD) & (v[..., 0] > 0)
    li, ri = np.nonzero(ok)
    out: list[tuple[float, int, int]] = []
    if li.size == 0:
        return out
    p = xy[left[li]]
    q = xy[right[ri]]
    D = d[li, ri][:, None]
    u = (q - p) / D
    n = np.column_stack([-u[:, 1], u[:, 0]])  # points down for a level baseline
    m = 0.5 * (p + q)
    half = 0.5 * D
    dark = [p - u * half - n * half, m + n * half, q + u * half - n * half]
    bright = [m - n * half, p - u * half + n * half, q + u * half + n * half]
    dv = np.stack([_sample(smooth, c) for c in dark], axis=1)
    bv = np.stack([_sample(smooth, c) for c in bright], axis=1)
    score = np.nanmin(bv, axis=1) - np.nanmax(dv, axis=1)
    score = np.where(np.all(np.isfinite(dv), axis=1) & np.all(np.isfinite(bv), axis=1), score, np.nan)
    est = np.minimum(contrast[left[li]], contrast[right[ri]])
    good = np.isfinite(score) & (score > 0.35 * est)
    for k in np.flatnonzero(good):
        out.append((float(score[k]), int(left[li[k]]), int(right[ri[k]])))
    out.sort(key=lambda t: -t[0])
    return out


def _level_for(square_px: float) -> tuple[int, float]:
    """Integer downsampling factor and smoothing sigma (px at that factor) for a square size."""
    f = max(1, int(square_px // 24))
    sigma = float(np.clip(0.2 * square_px / f, 1.2, 6.0))
    return f, sigma


def _downsample(img: NDArray[np.float32], f: int) -> NDArray[np.float32]:
    if f == 1:
        return img
    h, w = img.shape
    h2, w2 = h // f, w // f
    return cv2.resize(img[: h2 * f, : w2 * f], (w2, h2), interpolation=cv2.INTER_AREA)


_SWEEP_SQUARES_PX = (12.0, 24.0, 48.0, 96.0, 192.0, 384.0)


def _detect_pairs(
    img: NDArray[np.float32], square_px: float | None, min_contrast_dn: float, min_square_px: float = 10.0
) -> list[tuple[float, F64]]:
    """Verified corner pairs (score, (2,2) px in ``img``) at one square size, or an octave sweep when None."""
    sizes = [square_px] if square_px is not None else [s for s in _SWEEP_SQUARES_PX if 1.45 * s >= min_square_px]
    found: list[tuple[float, F64]] = []
    for sq in sizes:
        f, sigma = _level_for(sq)
        lev = _downsample(img, f)
        if min(lev.shape) < 8 * sigma:
            continue
        xy, con, pol, sm = saddle_candidates(lev, sigma, min_contrast_dn)
        if len(xy) < 2:
            continue
        lo, hi = ((1 - _SPACING_TOL) * sq / f, (1 + _SPACING_TOL) * sq / f)
        if square_px is None:
            lo, hi = 0.6 * sq / f, 1.45 * sq / f
        for score, i, j in _pair_scores(xy, con, pol, sm, (lo, hi)):
            corners = np.stack([xy[i], xy[j]]) * f + 0.5 * (f - 1)
            found.append((score, corners))
    # non-maximum suppression: each corner belongs to one pair
    found.sort(key=lambda t: -t[0])
    kept: list[tuple[float, F64]] = []
    for score, c in found:
        D = float(np.hypot(*(c[1] - c[0])))
        if all(np.min(np.hypot(*(c[:, None, :] - k[None, :, :]).transpose(2, 0, 1))) > 0.3 * D for _, k in kept):
            kept.append((score, c))
    return kept


def _refine(image: NDArray[np.float32], corners: F64, origin: tuple[int, int]) -> F64 | None:
    D = float(np.hypot(*(corners[1] - corners[0])))
    R = auto_half_window_px(D)
    fit = fit_xcorners(image, corners, R, origin_xy_px=origin, max_iter=20)
    if not np.all(fit.converged) or fit.polarity[0] != -1 or fit.polarity[1] != 1:
        return None
    if np.max(np.hypot(*(fit.xy_px - corners).T)) > 0.25 * D:
        return None
    return fit.xy_px


def acquire_target(
    image: NDArray[np.generic],
    pattern_square_px_hint: float | None,
    search_region: tuple[int, int, int, int] | None = None,
    approx_xy: tuple[float, float] | None = None,
    *,
    origin_xy_px: tuple[int, int] = (0, 0),
    min_contrast_dn: float = 15.0,
    refine: bool = True,
) -> tuple[F64 | None, float]:
    """Find the two inner X-corners of one 3x2 target.

    Parameters
    ----------
    image : (H, W) grey (or BGR) image; its top-left pixel is ``origin_xy_px`` in full-image px.
    pattern_square_px_hint : approximate square side in px (spacing of the two corners), or None (scale sweep).
    search_region : (x0, y0, w, h) in full-image px to search, or None for the whole ``image``.
    approx_xy : approximate target centre; among verified pairs the one nearest to it wins (score ties broken).
    origin_xy_px : full-image coordinates of ``image[0, 0]``.
    min_contrast_dn : smallest black-white contrast to detect.
    refine : refine both corners with the sub-pixel fit (pairs whose fit fails are dropped).

    Returns
    -------
    (corners_xy_px (2, 2) [corner 0 left] or None, score_dn)
        ``score_dn`` is the smallest bright-minus-dark difference over the six squares (0 when not found).
    """
    img = _to_float(image)
    ox, oy = int(origin_xy_px[0]), int(origin_xy_px[1])
    region = (0, 0, img.shape[1], img.shape[0])
    if search_region is not None:
        sx, sy, sw, sh = (int(v) for v in search_region)
        region = (sx - ox, sy - oy, sw, sh)
    clipped = clip_region(region, (img.shape[0], img.shape[1]))
    if clipped is None or clipped[2] - clipped[0] < 8 or clipped[3] - clipped[1] < 8:
        return None, 0.0
    x0, y0, x1, y1 = clipped
    sub = img[y0:y1, x0:x1]
    pairs = _detect_pairs(sub, pattern_square_px_hint, min_contrast_dn)
    if not pairs:
        return None, 0.0
    if approx_xy is not None:
        a = np.asarray(approx_xy, dtype=np.float64) - (ox + x0, oy + y0)
        best_score = pairs[0][0]
        # keep pairs whose score is within half the best, then take the nearest to the hint
        cand = [p for p in pairs if p[0] >= 0.5 * best_score]
        cand.sort(key=lambda p: float(np.hypot(*(p[1].mean(axis=0) - a))))
        pairs = cand + [p for p in pairs if p not in cand]
    for score, c in pairs:
        corners = c + (ox + x0, oy + y0)
        if not refine:
            return corners, score
        r = _refine(img, corners, (ox, oy))
        if r is not None:
            return r, score
    return None, 0.0


def find_all_targets(
    image: NDArray[np.generic],
    n_expected: int | None = None,
    *,
    min_square_px: float = 12.0,
    min_contrast_dn: float = 15.0,
    refine: bool = True,
) -> list[F64]:
    """All 3x2 targets in a whole frame, best first (at most ``n_expected``), each as (2, 2) corners, px.

    Squares from ``min_square_px`` up are searched on a downsampled pyramid (one level per octave of square
    size), so a 4096x2160 frame costs a few hundred ms, not seconds; found pairs are refined at full resolution.
    """
    img = _to_float(image)
    found = _detect_pairs(img, None, min_contrast_dn, min_square_px)
    kept: list[tuple[float, F64]] = []
    for score, c in found:
        D = float(np.hypot(*(c[1] - c[0])))
        if any(np.min(np.hypot(*(c[:, None, :] - k[None, :, :]).transpose(2, 0, 1))) < 0.3 * D for _, k in kept):
            continue
        if refine:
            r = _refine(img, c, (0, 0))
            if r is None:
                continue
            c = r
        kept.append((score, c))
        if n_expected is not None and len(kept) >= n_expected:
            break
    return [c for _, c in kept]


def candidate_pairs(
    image: NDArray[np.generic],
    pattern_square_px_hint: float | None,
    search_region: tuple[int, int, int, int] | None = None,
    *,
    origin_xy_px: tuple[int, int] = (0, 0),
    min_contrast_dn: float = 15.0,
) -> list[tuple[float, F64]]:
    """Every verified target in a region: ``[(score_dn, corners (2, 2) full-image px)]``, best first.

    The same detection as :func:`acquire_target` (one scale around the hint, or the octave sweep), without
    choosing: the caller matches candidates to configured targets (:mod:`.tracker`).
    """
    img = _to_float(image)
    ox, oy = int(origin_xy_px[0]), int(origin_xy_px[1])
    region = (0, 0, img.shape[1], img.shape[0])
    if search_region is not None:
        sx, sy, sw, sh = (int(v) for v in search_region)
        region = (sx - ox, sy - oy, sw, sh)
    clipped = clip_region(region, (img.shape[0], img.shape[1]))
    if clipped is None or clipped[2] - clipped[0] < 8 or clipped[3] - clipped[1] < 8:
        return []
    x0, y0, x1, y1 = clipped
    pairs = _detect_pairs(img[y0:y1, x0:x1], pattern_square_px_hint, min_contrast_dn)
    return [(score, c + (ox + x0, oy + y0)) for score, c in pairs]
