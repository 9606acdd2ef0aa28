"""Views of one camera frame: the whole image, or only the regions of interest capture sent (DESIGN.md).

Both answer ``get(x0, y0, w, h)`` with the available part of a region in full-image pixel coordinates, so the
tracker runs the same code on full frames (same host) and on region-of-interest frames (over a network).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

from bridgecam.schemas.regions import clip_region, cut_region

Image = NDArray[np.generic]
_ACCEPTED_DTYPES = (np.uint8, np.uint16, np.float32, np.float64)


class FrameError(ValueError):
    """A frame that cannot be processed (bad shape, dtype or content); the message says why."""


class FrameShapeError(FrameError):
    """A frame (or crop) whose size does not match the camera, or that is not a 2-D image."""


class FrameDtypeError(FrameError):
    """A frame whose pixel type is not uint8, uint16 or float (DN)."""


def as_gray(image: object, what: str = "frame") -> Image:
    """Validate an image and return it as a 2-D grey array (BGR and BGRA are converted; mono is not copied).

    Accepted: 2-D uint8 / uint16 / float32 / float64 (DN), or (H, W, 3|4) uint8/uint16 BGR(A).

    Raises
    ------
    FrameShapeError : not an array of 2 dimensions (or 3 with 3-4 channels), or empty.
    FrameDtypeError : another pixel type (bool, signed int, complex, object, ...).
    """
    if not isinstance(image, np.ndarray):
        raise FrameDtypeError(f"{what}: expected a numpy array, got {type(image).__name__}")
    if image.dtype.type not in _ACCEPTED_DTYPES:
        raise FrameDtypeError(f"{what}: pixel type {image.dtype} not accepted (uint8, uint16, float32, float64)")
    if image.ndim == 3 and image.shape[2] in (3, 4) and image.dtype.type in (np.uint8, np.uint16):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return cv2.cvtColor(np.ascontiguousarray(image), code)
    if image.ndim != 2:
        raise FrameShapeError(f"{what}: expected a 2-D mono (or HxWx3 BGR) image, got shape {image.shape}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise FrameShapeError(f"{what}: empty image {image.shape}")
    return image


@runtime_checkable
class FrameView(Protocol):
    """What the tracker needs from a frame."""

    @property
    def shape_hw(self) -> tuple[int, int]:
        """Full-frame (height, width), px."""
        ...

    def get(self, x0: int, y0: int, w: int, h: int) -> tuple[Image, tuple[int, int]] | None:
        """The available part of region ``(x0, y0, w, h)`` and its top-left full-image pixel, or None."""
        ...


class FullFrame:
    """A whole frame; ``get`` returns views (no copies)."""

    def __init__(self, image: object) -> None:
        self.image = as_gray(image)

    @property
    def shape_hw(self) -> tuple[int, int]:
        return (int(self.image.shape[0]), int(self.image.shape[1]))

    def get(self, x0: int, y0: int, w: int, h: int) -> tuple[Image, tuple[int, int]] | None:
        return cut_region(self.image, (x0, y0, w, h))


Fetch = Callable[[tuple[int, int, int, int]], "list[tuple[int, int, object]] | None"]
"""More crops ``[(x0, y0, array), ...]`` of the same frame for a region, or None (the frame is gone)."""


class RoiFrame:
    """The crops capture sends in region-of-interest mode: ``[(x0, y0, array), ...]`` in full-image px.

    ``get`` answers from the one crop that holds the largest part of the requested region. With ``fetch``, a
    region that no crop holds whole is asked for (a target that jumped out of its regions: the frame costs a
    round trip to capture, not the measurement), at most ``max_fetches`` times and ``max_fetch_px`` pixels in
    all per frame.
    """

    def __init__(
        self,
        crops: list[tuple[int, int, object]],
        shape_hw: tuple[int, int],
        fetch: Fetch | None = None,
        max_fetches: int = 32,
        max_fetch_px: int = 4_000_000,
    ) -> None:
        self._shape = (int(shape_hw[0]), int(shape_hw[1]))
        self.crops: list[tuple[int, int, Image]] = []
        self._fetch = fetch
        self._fetches_left = int(max_fetches)
        self._fetch_px_left = int(max_fetch_px)
        self.fetched = 0  # crops obtained through ``fetch``
        self._add(crops)

    def _add(self, crops: list[tuple[int, int, object]]) -> None:
        for k, (x0, y0, arr) in enumerate(crops):
            a = as_gray(arr, f"crop {k}")
            if x0 < 0 or y0 < 0 or x0 + a.shape[1] > self._shape[1] or y0 + a.shape[0] > self._shape[0]:
                raise FrameShapeError(
                    f"crop {k}: {a.shape[1]}x{a.shape[0]} at ({x0}, {y0}) extends outside the "
                    f"{self._shape[1]}x{self._shape[0]} frame"
                )
            self.crops.append((int(x0), int(y0), a))

    @property
    def shape_hw(self) -> tuple[int, int]:
        return self._shape

    def get(self, x0: int, y0: int, w: int, h: int) -> tuple[Image, tuple[int, int]] | None:
        got = self._best(x0, y0, w, h)
        if self._fetch is None or self._fetches_left <= 0:
            return got
        whole = clip_region((x0, y0, w, h), self._shape)
        if whole is None:
            return got
        xa, ya, xb, yb = whole
        if got is not None and got[0].shape[0] * got[0].shape[1] >= (xb - xa) * (yb - ya):
            return got
        if (xb - xa) * (yb - ya) > self._fetch_px_left:
            return got
        self._fetches_left -= 1
        self._fetch_px_left -= (xb - xa) * (yb - ya)
        more = self._fetch((xa, ya, xb - xa, yb - ya))
        if not more:
            self._fetches_left = 0  # the frame is no longer held (or capture is away): stop asking
            return got
        self._add(more)
        self.fetched += len(more)
        return self._best(x0, y0, w, h)

    def _best(self, x0: int, y0: int, w: int, h: int) -> tuple[Image, tuple[int, int]] | None:
        best: tuple[int, tuple[int, int, int, int, int]] | None = None
        x0, y0, w, h = int(x0), int(y0), int(w), int(h)
        for k, (cx, cy, a) in enumerate(self.crops):
            # clip_region((x0 - cx, y0 - cy, w, h), a.shape) inlined: this loop runs for every crop on every
            # window of every frame (420 times a frame with 10 targets; 8 % of detect's time as a call)
            rx, ry = x0 - cx, y0 - cy
            xa, ya = max(0, rx), max(0, ry)
            xb, yb = min(a.shape[1], rx + w), min(a.shape[0], ry + h)
            if xb <= xa or yb <= ya:
                continue
            area = (xb - xa) * (yb - ya)
            if best is None or area > best[0]:
                best = (area, (k, xa, ya, xb, yb))
        if best is None:
            return None
        k, xa, ya, xb, yb = best[1]
        cx, cy, a = self.crops[k]
        return a[ya:yb, xa:xb], (cx + xa, cy + ya)
