"""Zoomed per-target crops for the inspection view: where to cut, what to draw, and a bounded pending store.

Pure numpy (no rerun, no Zenoh). The view gets pixels before the corners fitted on them (capture publishes
``rois`` or ``frames``, detect answers with ``corners`` later), so :class:`PendingCrops` keeps a few
decimated crops per target until the corners of the same ``seq`` arrive; :func:`overlay` then maps the fitted
corners, both fitted edge lines through each corner and the corner-fit windows into crop pixels.

Pixel conventions: bridgecam pixel centres are integers (pixel ``i`` covers ``[i - 0.5, i + 0.5)``); rerun puts
pixel ``i``'s centre at ``i + 0.5``. A full-frame point ``x_px`` in a crop whose pixel ``[0, 0]`` is full-frame
pixel ``(x0, y0)`` is drawn at ``x_px - x0 + 0.5``.

The corner-fit window is the one detect fits (services/detect/xcorner.py ``auto_half_window_px`` and
``_window_origin``): ``(2R+1)^2`` pixels centred on the rounded corner, with
``R = min(0.4 D, D / 2 - 3, 24)``, at least 4, where ``D`` is the corner spacing in px (or the site's
``detect.half_window_px``). The view cannot import detect (services never import each other), so the formula
is repeated here; detect centres its window on the *predicted* corner, so the drawn window is where the fit
would sit for the fitted position, within the tracker's prediction error (a fraction of a pixel when tracking).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Crop",
    "CropMatcher",
    "Overlay",
    "PendingCrops",
    "corner_half_window_px",
    "cut_region",
    "overlay",
    "target_region",
]

F64 = NDArray[np.float64]


def corner_half_window_px(spacing_px: float, half_window_px: int | None = None) -> int:
    """Half-size ``R`` of detect's corner-fit window for a corner spacing of ``spacing_px`` (see module doc)."""
    if half_window_px is not None:
        return int(half_window_px)
    if not math.isfinite(spacing_px):
        return 4
    r = min(0.4 * spacing_px, 0.5 * spacing_px - 3.0, 24.0)
    return int(max(4, math.floor(r)))


def target_region(
    corners_xy_px: F64, half_window_px: int, margin_px: int, frame_hw: tuple[int, int]
) -> tuple[int, int, int, int] | None:
    """``(x0, y0, w, h)`` around both corner windows plus ``margin_px``, clipped to the frame; None if empty."""
    c = np.asarray(corners_xy_px, dtype=np.float64).reshape(2, 2)
    if not np.all(np.isfinite(c)):
        return None
    m = int(half_window_px) + int(margin_px)
    lo = np.rint(c).min(axis=0).astype(np.int64) - m
    hi = np.rint(c).max(axis=0).astype(np.int64) + m + 1
    h, w = frame_hw
    x0, y0 = max(0, int(lo[0])), max(0, int(lo[1]))
    x1, y1 = min(w, int(hi[0])), min(h, int(hi[1]))
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1 - x0, y1 - y0


def cut_region(image: NDArray[Any], x0: int, y0: int, region: tuple[int, int, int, int]) -> NDArray[Any] | None:
    """Copy ``region`` (full-frame ``x0, y0, w, h``) out of ``image`` whose pixel [0, 0] is full-frame ``(x0, y0)``.

    The region is clipped to the image; None when nothing of it is inside. Always a copy (never a view into a
    received buffer that the caller may release).
    """
    rx, ry, rw, rh = region
    ih, iw = image.shape[:2]
    a0, b0 = max(0, rx - x0), max(0, ry - y0)
    a1, b1 = min(iw, rx - x0 + rw), min(ih, ry - y0 + rh)
    if a1 <= a0 or b1 <= b0:
        return None
    return np.array(image[b0:b1, a0:a1], copy=True)


@dataclass
class Crop:
    """Pixels of one target in one frame; ``x0, y0`` = full-frame position of ``pixels[0, 0]``."""

    seq: int
    t_capture_ns: int
    target_id: str
    x0: int
    y0: int
    pixels: NDArray[Any]


@dataclass(frozen=True)
class Overlay:
    """What is drawn on a crop, in rerun crop coordinates (pixel ``i`` centre at ``i + 0.5``)."""

    corners_xy: F64  # (2, 2): left, right corner
    edges_xy: F64  # (n, 2, 2): line segments; see :func:`overlay`
    window_mins_xy: F64  # (2, 2): top-left of each corner-fit window
    window_size_px: float  # side of each window, 2R + 1
    fitted_edges: bool  # True: each corner's two fitted edges; False: the line through both corners


def _clip_line(p: F64, q: F64, w: float, h: float) -> F64 | None:
    """The segment of the infinite line through p and q inside [0, w] x [0, h] (Liang-Barsky); None if outside."""
    d = q - p
    t0, t1 = -math.inf, math.inf
    for pk, dk, lo, hi in ((p[0], d[0], 0.0, w), (p[1], d[1], 0.0, h)):
        if abs(dk) < 1e-12:
            if pk < lo or pk > hi:
                return None
            continue
        a, b = (lo - pk) / dk, (hi - pk) / dk
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    if not (math.isfinite(t0) and math.isfinite(t1)) or t1 < t0:
        return None
    return np.array([p + t0 * d, p + t1 * d])


def _edge_in_box(p: F64, theta_rad: float, lo: F64, size: float) -> F64 | None:
    """The segment of the line through ``p`` at angle ``theta_rad`` (direction ``(cos, sin)``, image axes) inside
    the square ``[lo, lo + size]``."""
    seg = _clip_line(p - lo, p - lo + np.array([math.cos(theta_rad), math.sin(theta_rad)]), size, size)
    return None if seg is None else seg + lo


def overlay(
    crop: Crop, corners_xy_px: F64, half_window_px: int | None = None, angles_rad: F64 | None = None
) -> Overlay | None:
    """Corners, edge lines and corner-fit windows of ``corners_xy_px`` (full-frame px) drawn on ``crop``.

    ``angles_rad`` (2, 2): per corner the two fitted edge angles ``theta1, theta2`` of detect's X-corner model
    (services/detect/xcorner.py: edge ``k`` is ``-(x - cx) sin(theta_k) + (y - cy) cos(theta_k) = 0``). Each
    corner then gets both its fitted edges, drawn across its corner-fit window (four segments). Without finite
    angles (an older detect, ``corners`` version 1) the one line through both corners is drawn instead,
    across the crop.

    None when a corner is not finite (a lost target is drawn as its bare crop, never with old positions).
    """
    c = np.asarray(corners_xy_px, dtype=np.float64).reshape(2, 2)
    if not np.all(np.isfinite(c)):
        return None
    offset = np.array([crop.x0, crop.y0], dtype=np.float64)
    pts = c - offset + 0.5
    R = corner_half_window_px(float(np.hypot(*(c[1] - c[0]))), half_window_px)
    mins = np.rint(c) - R - offset  # left edge of pixel round(c) - R, in rerun coordinates
    size = float(2 * R + 1)
    h, w = crop.pixels.shape[:2]
    a = None if angles_rad is None else np.asarray(angles_rad, dtype=np.float64).reshape(2, 2)
    segments: list[F64] = []
    fitted = a is not None and bool(np.all(np.isfinite(a)))
    if fitted:
        assert a is not None
        for k in (0, 1):
            for j in (0, 1):
                seg = _edge_in_box(pts[k], float(a[k, j]), mins[k], size)
                if seg is not None:
                    segments.append(seg)
    else:
        edge = _clip_line(pts[0], pts[1], float(w), float(h)) if np.any(pts[1] != pts[0]) else None
        segments.append(pts.copy() if edge is None else edge)
    return Overlay(
        corners_xy=pts,
        edges_xy=np.array(segments, dtype=np.float64).reshape(-1, 2, 2),
        window_mins_xy=mins,
        window_size_px=size,
        fitted_edges=fitted,
    )


@dataclass
class PendingCrops:
    """Decimated crops waiting for their corners: at most ``max_pending`` per target, at most one every
    ``min_interval_ns`` of capture time per target.

    ``offer`` decides *before* anything is copied, so a dropped crop costs nothing; ``take`` hands over the
    crop of ``(target, seq)`` and forgets every older one of that target (its corners will not come: records
    arrive in order).
    """

    min_interval_ns: int
    max_pending: int = 4
    dropped: int = 0  # pending crops evicted before their corners came (counted, not an error)
    _pending: dict[str, OrderedDict[int, Crop]] = field(default_factory=dict)
    _last_t: dict[str, int] = field(default_factory=dict)

    def wants(self, target_id: str, t_capture_ns: int) -> bool:
        """True when a crop of ``target_id`` at this capture time would be kept (the decimation test)."""
        last = self._last_t.get(target_id)
        return last is None or t_capture_ns - last >= self.min_interval_ns or t_capture_ns < last

    def offer(self, crop: Crop) -> bool:
        """Keep ``crop`` if it passes the decimation (the caller has already copied it); returns kept."""
        if not self.wants(crop.target_id, crop.t_capture_ns):
            return False
        q = self._pending.setdefault(crop.target_id, OrderedDict())
        q[crop.seq] = crop
        self._last_t[crop.target_id] = crop.t_capture_ns
        while len(q) > self.max_pending:
            q.popitem(last=False)
            self.dropped += 1
        return True

    def take(self, target_id: str, seq: int) -> Crop | None:
        q = self._pending.get(target_id)
        if not q:
            return None
        while q:
            s = next(iter(q))
            if s > seq:
                return None
            crop = q.pop(s)
            if s == seq:
                return crop
            self.dropped += 1
        return None

    @property
    def pending(self) -> int:
        return sum(len(q) for q in self._pending.values())


class CropMatcher:
    """Live crops: decimate incoming pixels (``rois`` crops or full ``frames``) per target, keep a few pending,
    and hand each one back with the corners fitted on the same frame.

    Parameters
    ----------
    rate_hz
        Crops kept per target and second of capture time.
    max_pending
        Pending crops per target (bounded memory: ``max_pending x targets`` small crops, never a full frame).
    half_window_px
        The site's ``detect.half_window_px`` or None (automatic, :func:`corner_half_window_px`).
    margin_px
        Margin around the two corner windows when cutting from a full frame or from an oversized ROI.
    max_side_px
        Kept for compatibility; every crop is now cut around the target's last fitted corners.
    """

    def __init__(
        self,
        rate_hz: float = 4.0,
        max_pending: int = 4,
        half_window_px: int | None = None,
        margin_px: int = 8,
        max_side_px: int = 256,
    ) -> None:
        if rate_hz <= 0 or max_pending < 1:
            raise ValueError("rate_hz must be > 0 and max_pending >= 1")
        self.pending = PendingCrops(int(1e9 / rate_hz), max_pending)
        self.half_window_px = half_window_px
        self.margin_px = margin_px
        self.max_side_px = max_side_px
        self.skipped = 0  # crops not kept because nothing is known of where the target is
        self._last: dict[str, F64] = {}  # last fitted corners per target (full-frame px)

    def _region(self, tid: str, frame_hw: tuple[int, int]) -> tuple[int, int, int, int] | None:
        c = self._last.get(tid)
        if c is None:
            return None
        R = corner_half_window_px(float(np.hypot(*(c[1] - c[0]))), self.half_window_px)
        return target_region(c, R, self.margin_px, frame_hw)

    def on_rois(
        self,
        seq: int,
        t_capture_ns: int,
        frame_hw: tuple[int, int],
        crops: Sequence[tuple[str, int, int, NDArray[Any]]],
    ) -> int:
        """Offer one frame's ROI crops ``(roi_id, x0, y0, pixels)``; returns how many were kept (copied).

        Capture names its regions ``r0, r1, …`` after merging the regions detect asked for (one region may hold
        several targets), so a crop is not a target's: each target whose corners are known and that is due is cut
        (its corner windows plus ``margin_px``) out of the crop that overlaps its region most, clipped to it.
        """
        kept = 0
        for tid in list(self._last):
            if not self.pending.wants(tid, t_capture_ns):
                continue
            region = self._region(tid, frame_hw)
            best, best_area = None, 0
            for _rid, x0, y0, px in crops if region is not None else ():
                assert region is not None
                h, w = px.shape[:2]
                ow = min(region[0] + region[2], int(x0) + w) - max(region[0], int(x0))
                oh = min(region[1] + region[3], int(y0) + h) - max(region[1], int(y0))
                if ow > 0 and oh > 0 and ow * oh > best_area:
                    best, best_area = (int(x0), int(y0), px), ow * oh
            if best is None or region is None:
                self.skipped += 1
                continue
            x0, y0, px = best
            cut = cut_region(px, x0, y0, region)
            if cut is None:
                self.skipped += 1
                continue
            cx0, cy0 = max(region[0], x0), max(region[1], y0)
            kept += self.pending.offer(Crop(int(seq), int(t_capture_ns), tid, cx0, cy0, cut))
        return kept

    def on_frame(self, seq: int, t_capture_ns: int, image: NDArray[Any]) -> int:
        """Offer a full frame: only the windows of targets whose position is known and that are due are cut
        (copies of a few KB each); the frame itself is never kept. Returns how many crops were kept."""
        kept = 0
        hw = (int(image.shape[0]), int(image.shape[1]))
        for tid in list(self._last):
            if not self.pending.wants(tid, t_capture_ns):
                continue
            region = self._region(tid, hw)
            cut = None if region is None else cut_region(image, 0, 0, region)
            if cut is None or region is None:
                self.skipped += 1
                continue
            kept += self.pending.offer(Crop(int(seq), int(t_capture_ns), tid, region[0], region[1], cut))
        return kept

    def on_corners(
        self, seq: int, corners: Mapping[str, F64], status: Mapping[str, str]
    ) -> list[tuple[Crop, F64 | None, str]]:
        """The pending crops of frame ``seq`` with the corners fitted on them, ready for ``log_crop``.

        Also remembers each usable target's corners, which is where the next full-frame crop is cut.
        """
        out: list[tuple[Crop, F64 | None, str]] = []
        for tid, xy in corners.items():
            c = np.asarray(xy, dtype=np.float64).reshape(2, 2)
            st = str(status.get(tid, "ok")).lower()
            usable = st in ("ok", "doubtful") and bool(np.all(np.isfinite(c)))
            if usable:
                self._last[tid] = c.copy()
            crop = self.pending.take(tid, int(seq))
            if crop is not None:
                out.append((crop, c if usable else None, st))
        for tid in set(status) - set(corners):
            crop = self.pending.take(tid, int(seq))
            if crop is not None:
                out.append((crop, None, str(status[tid]).lower()))
        return out
