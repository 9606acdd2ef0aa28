"""Per-target crops kept in the lake for replay (stream ``crops``): decimated ``rois`` crops as small PNGs.

Pure (no Zenoh): :class:`CropKeeper` sees every ``roi_frame`` batch capture publishes and returns, for the
targets that are due (at most ``rate_hz`` per target and second of capture time), a ``target_crop`` batch
(bridgecam.schemas.messages.TARGET_CROP) with the crop's position in the frame and its pixels as a lossless
PNG (bridgecam.schemas.png). The store journals and commits it like any record stream, partitioned like the
others (``stream=crops/bridge=/camera=/date=``), so ``bridgecam view --from-store`` shows the pixels each
number was measured on. A crop larger than ``max_side_px`` on a side (a search region while a target is being
acquired, or a whole frame) is not kept: it is not a target crop, and it would cost far more than the rest.

Cost, at the defaults (2 Hz, 5 targets of about 130 x 90 px, 8 bit): about 10 crops a second of roughly 5-10 KB
each, against 60 frames a second of ``rois``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from bridgecam.schemas import messages
from bridgecam.schemas.png import encode_png

__all__ = ["CropKeeper"]


@dataclass
class CropKeeper:
    """Decimate ``rois`` crops per target and encode the kept ones (see the module docstring)."""

    rate_hz: float = 2.0
    max_side_px: int = 256
    kept: int = 0
    skipped_large: int = 0
    _last_t: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0 or self.max_side_px < 1:
            raise ValueError("rate_hz must be > 0 and max_side_px >= 1")
        self._interval_ns = int(1e9 / self.rate_hz)

    def _due(self, target_id: str, t_ns: int) -> bool:
        last = self._last_t.get(target_id)
        return last is None or t_ns - last >= self._interval_ns or t_ns < last

    def take(self, roi: pa.RecordBatch, bridge: str, camera: str) -> pa.RecordBatch | None:
        """The crops of one ``roi_frame`` batch that are due, as a ``target_crop`` batch; None when none is.

        Raises MessageError (from the decoder) for a batch whose pixels do not match its header.
        """
        frame = messages.roi_frame_from_batch(roi)
        rows: list[tuple[str, int, int, int, int, str, bytes]] = []
        for c in frame.crops:
            if not self._due(c.target_id, frame.t_capture_ns):
                continue  # decided before any pixel is touched
            if max(c.w, c.h) > self.max_side_px:
                self.skipped_large += 1  # counted at the keeping rate, not once per frame
                self._last_t[c.target_id] = frame.t_capture_ns
                continue
            px = c.pixels if c.pixels.ndim == 2 or c.pixels.shape[2] == 3 else c.pixels[..., 0]
            rows.append((c.target_id, c.x0, c.y0, c.w, c.h, str(np.dtype(px.dtype).name), encode_png(px)))
            self._last_t[c.target_id] = frame.t_capture_ns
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
