"""Per-target crops kept in the lake for replay (stream ``crops``): decimated ``rois`` crops as small PNGs.

Pure (no Zenoh): :class:`CropKeeper` sees the ``corners`` detect publishes (where each target is) and every
``roi_frame`` batch capture publishes, and returns, for the targets that are due (at most ``rate_hz`` per target
and second of capture time), a ``target_crop`` batch (bridgecam.schemas.messages.TARGET_CROP) with each target's
crop (its two corner-fit windows plus ``margin_px``, cut from the region that overlaps it most; capture names
its merged regions ``r0, r1, …``, not after targets) and its position in the frame, the pixels as a lossless
PNG (bridgecam.schemas.png). A target whose corners are not known yet (never acquired, lost) is not kept. The store journals and commits it like any record stream, partitioned like the
others (``stream=crops/bridge=/camera=/date=``), so ``bridgecam view --from-store`` shows the pixels each
number was measured on. The corner-fit window is detect's (``R = min(0.4 D, D / 2 - 3, 24)``, at least 4, for a corner spacing of
``D`` px; repeated from services/view/crops.py, services never import each other).

Cost, at the defaults (2 Hz, 5 targets of about 130 x 90 px, 8 bit): about 10 crops a second of roughly 5-10 KB
each, against 60 frames a second of ``rois``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from bridgecam.schemas import messages
from bridgecam.schemas.png import encode_png

__all__ = ["CropKeeper"]


def _half_window_px(spacing_px: float) -> int:
    if not math.isfinite(spacing_px):
        return 4
    return int(max(4, math.floor(min(0.4 * spacing_px, 0.5 * spacing_px - 3.0, 24.0))))


@dataclass
class CropKeeper:
    """Decimate per-target crops out of ``rois`` and encode the kept ones (see the module docstring)."""

    rate_hz: float = 2.0
    max_side_px: int = 256
    margin_px: int = 8
    kept: int = 0
    skipped: int = 0  # a due target none of whose region is in the frame's crops
    _last_t: dict[str, int] = field(default_factory=dict)
    _corners: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0 or self.max_side_px < 1:
            raise ValueError("rate_hz must be > 0 and max_side_px >= 1")
        self._interval_ns = int(1e9 / self.rate_hz)

    def _due(self, target_id: str, t_ns: int) -> bool:
        last = self._last_t.get(target_id)
        return last is None or t_ns - last >= self._interval_ns or t_ns < last

    def on_corners(self, corners: pa.RecordBatch) -> None:
        """Remember where each usable target is (a ``corners`` batch); a lost one is forgotten."""
        obs = messages.observations_from_table(corners)
        for tid, t in obs.targets.items():
            if t.usable:
                self._corners[tid] = np.asarray(t.corners_xy_px, dtype=np.float64).copy()
            else:
                self._corners.pop(tid, None)

    def _region(self, c: np.ndarray) -> tuple[int, int, int, int]:
        m = _half_window_px(float(np.hypot(*(c[1] - c[0])))) + self.margin_px
        lo = np.rint(c).min(axis=0).astype(np.int64) - m
        hi = np.rint(c).max(axis=0).astype(np.int64) + m + 1
        w, h = int(hi[0] - lo[0]), int(hi[1] - lo[1])
        return int(lo[0]), int(lo[1]), min(w, self.max_side_px), min(h, self.max_side_px)

    def take(self, roi: pa.RecordBatch, bridge: str, camera: str) -> pa.RecordBatch | None:
        """The crops of the due targets cut from one ``roi_frame`` batch, as a ``target_crop`` batch; None when
        no target is due (or known).

        Raises MessageError (from the decoder) for a batch whose pixels do not match its header.
        """
        due = [tid for tid in self._corners if self._due(tid, int(roi.column("t_capture_ns")[0].as_py()))]
        if not due:
            return None  # decided before any pixel is touched
        frame = messages.roi_frame_from_batch(roi)
        rows: list[tuple[str, int, int, int, int, str, bytes]] = []
        for tid in due:
            rx, ry, rw, rh = self._region(self._corners[tid])
            best, area = None, 0
            for c in frame.crops:
                ow = min(rx + rw, c.x0 + c.w) - max(rx, c.x0)
                oh = min(ry + rh, c.y0 + c.h) - max(ry, c.y0)
                if ow > 0 and oh > 0 and ow * oh > area:
                    best, area = c, ow * oh
            if best is None:
                self.skipped += 1
                continue
            xa, ya = max(rx, best.x0), max(ry, best.y0)
            xb, yb = min(rx + rw, best.x0 + best.w), min(ry + rh, best.y0 + best.h)
            px = best.pixels[ya - best.y0 : yb - best.y0, xa - best.x0 : xb - best.x0]
            if px.ndim == 3 and px.shape[2] != 3:
                px = px[..., 0]
            rows.append((tid, xa, ya, xb - xa, yb - ya, str(np.dtype(px.dtype).name), encode_png(px)))
            self._last_t[tid] = frame.t_capture_ns
        if not rows:
            return None
        self.kept += len(rows)
        n = len(rows)
        cols = list(zip(*rows, strict=True))
        return pa.RecordBatch.from_arrays(
            [
                pa.array([bridge] * n, pa.string()),
                pa.array([camera] * n, pa.string()),
                pa.array([int(frame.seq)] * n, pa.int64()),
                pa.array([int(frame.t_capture_ns)] * n, pa.int64()),
                pa.array(cols[0], pa.string()),
                *[pa.array(cols[k], pa.int32()) for k in (1, 2, 3, 4)],
                pa.array(cols[5], pa.string()),
                pa.array(cols[6], pa.binary()),
            ],
            schema=messages.TARGET_CROP,
        )
