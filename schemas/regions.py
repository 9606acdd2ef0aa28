"""Image regions ``(x0, y0, w, h)`` in full-frame pixels: clipping, cutting and merging, shared by every service.

Capture cuts the regions it sends, detect cuts its corner windows and search regions out of full frames or of
those crops; both use these functions, so a region means the same pixels everywhere.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from numpy.typing import NDArray

Region = tuple[int, int, int, int]
"""``(x0, y0, w, h)``: top-left corner and size, px, full frame."""


def clip_region(region: Sequence[int], shape_hw: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """The part of ``region`` inside an image of ``shape_hw`` as ``(xa, ya, xb, yb)`` (exclusive ends), or None."""
    x0, y0, w, h = (int(v) for v in region)
    xa, ya = max(0, x0), max(0, y0)
    xb, yb = min(int(shape_hw[1]), x0 + w), min(int(shape_hw[0]), y0 + h)
    if xb <= xa or yb <= ya:
        return None
    return xa, ya, xb, yb


def cut_region(image: NDArray[Any], region: Sequence[int]) -> tuple[NDArray[Any], tuple[int, int]] | None:
    """The part of ``region`` inside ``image`` as a view, with its top-left pixel ``(xa, ya)``; None if outside."""
    c = clip_region(region, (int(image.shape[0]), int(image.shape[1])))
    if c is None:
        return None
    xa, ya, xb, yb = c
    return image[ya:yb, xa:xb], (xa, ya)


def merge_regions(regions: Sequence[Region]) -> list[Region]:
    """Drop empty regions and regions lying wholly inside another (several targets asking for the same area)."""
    out: list[Region] = []
    for r in sorted(set(regions), key=lambda r: -(r[2] * r[3])):
        x0, y0, w, h = r
        if w <= 0 or h <= 0:
            continue
        if any(x0 >= a and y0 >= b and x0 + w <= a + c and y0 + h <= b + d for (a, b, c, d) in out):
            continue
        out.append(r)
    return out
