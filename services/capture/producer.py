"""Capture core: turns a source into published frames — the full image, or only the regions detect asked for.

Pure (no Zenoh). In region-of-interest mode a 4096x2160 frame leaves the pier as a few crops around the targets
(``roi_frame`` messages) instead of 8.8 MB; before detect has asked for regions, the configured search regions
are sent (or the whole frame when a target has no configured position).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from bridgecam.capture.sources import BadFrame, Frame, open_source
from bridgecam.schemas.messages import RoiCrop, RoiRequest
from bridgecam.schemas.regions import Region, merge_regions
from bridgecam.schemas.site import SiteConfig, SourceConfig, TargetConfig

__all__ = [
    "CaptureSettings",
    "Captured",
    "Producer",
    "Region",
    "initial_regions",
    "merge_regions",
    "requests_by_target",
    "thumbnail_jpeg",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CaptureSettings:
    """What capture needs to know about a site: its source, the camera's size and rate, and the targets (their
    search regions or approximate positions, for the regions sent before detect asks for any)."""

    source: SourceConfig
    width_px: int
    height_px: int
    fps: float
    targets: tuple[TargetConfig, ...]

    @staticmethod
    def from_site(site: SiteConfig) -> CaptureSettings:
        cam = site.camera
        return CaptureSettings(site.source, int(cam.width_px), int(cam.height_px), float(cam.fps), tuple(site.targets))


def initial_regions(settings: CaptureSettings | SiteConfig, margin_px: int = 400) -> list[Region]:
    """Regions sent before detect has asked for any: each target's search region (or approx position +- margin).

    A target with neither gives the whole frame (acquisition from the whole image).
    """
    if isinstance(settings, SiteConfig):
        settings = CaptureSettings.from_site(settings)
    W, H = settings.width_px, settings.height_px
    out: list[Region] = []
    for t in settings.targets:
        if t.search_region_px is not None:
            x0, y0, w, h = (int(v) for v in t.search_region_px)
            out.append((x0, y0, w, h))
        elif t.approx_xy_px is not None:
            x, y = t.approx_xy_px
            x0, y0 = max(0, int(x - margin_px)), max(0, int(y - margin_px))
            out.append((x0, y0, min(W, int(x + margin_px)) - x0, min(H, int(y + margin_px)) - y0))
        else:
            return [(0, 0, W, H)]
    return merge_regions(out)


@dataclass
class Captured:
    seq: int
    t_capture_ns: int
    image: NDArray[Any] | None = None  # full frame (full mode)
    crops: list[RoiCrop] | None = None  # region-of-interest mode
    bad: str | None = None  # why the frame could not be read


class Producer:
    """Frames of the site's source, as full images or as crops of requested regions."""

    def __init__(
        self,
        settings: CaptureSettings | SiteConfig,
        n_frames: int | None = None,
        roi: bool = False,
        seed: int = 0,
        hold_frames: int = 16,
        next_seq: Callable[[], int] | None = None,
    ) -> None:
        if isinstance(settings, SiteConfig):
            settings = CaptureSettings.from_site(settings)
        self.settings = settings
        self.roi = roi
        self.shape_hw = (settings.height_px, settings.width_px)
        self.frames = 0
        self.bad = 0
        self._scene: Any = None
        self._it: Iterator[Frame | BadFrame] | None = None
        # ROI mode: the last frames stay available for more pixels (fetch); for a real source the images,
        # for a synthetic one only their index (a fetched region is rendered on demand)
        self._held: OrderedDict[int, NDArray[Any] | None] = OrderedDict()
        self._hold = max(0, int(hold_frames)) if roi else 0
        self._lock = threading.Lock()
        src = settings.source
        if n_frames is None and src.duration_s is not None:
            n_frames = int(round(src.duration_s * settings.fps))
        if src.kind == "synthetic":
            from bridgecam.sim.scenarios import get_scenario

            self._scene = get_scenario(src.scenario)
            self.n_frames = self._scene.n_frames if n_frames is None else min(n_frames, self._scene.n_frames)
            self._seed = seed
            # synthetic capture times start now (the scene's own clock is relative), like a live camera's
            self._t_offset_ns = time.time_ns() - int(self._scene.t_ns(0))
        else:
            self._it = open_source(src, settings.fps, n_frames, next_seq=next_seq)
            self.n_frames = n_frames if n_frames is not None else -1
        self._i = 0

    @property
    def scene(self) -> Any:
        """The synthetic scene (None for real sources)."""
        return self._scene

    def next(self, regions: Sequence[Region] | None) -> Captured | None:
        """The next frame (None at the end of the source); ``regions`` are used in ROI mode."""
        regs = merge_regions(regions) if regions else None
        if self._scene is not None:
            return self._next_synthetic(regs)
        assert self._it is not None
        try:
            item = next(self._it)
        except StopIteration:
            return None
        if isinstance(item, BadFrame):
            self.bad += 1
            return Captured(item.seq, item.t_capture_ns, bad=item.reason)
        if item.image.shape[:2] != self.shape_hw:
            self.bad += 1
            h, w = item.image.shape[:2]
            return Captured(
                item.seq,
                item.t_capture_ns,
                bad=f"frame is {w}x{h}, the site's camera is {self.shape_hw[1]}x{self.shape_hw[0]}",
            )
        self.frames += 1
        if not self.roi:
            return Captured(item.seq, item.t_capture_ns, image=item.image)
        self._keep(item.seq, item.image)
        crops = [
            RoiCrop(f"r{k}", x0, y0, np.ascontiguousarray(item.image[y0 : y0 + h, x0 : x0 + w]))
            for k, (x0, y0, w, h) in enumerate(regs or initial_regions(self.settings))
        ]
        return Captured(item.seq, item.t_capture_ns, crops=crops)

    def _next_synthetic(self, regs: list[Region] | None) -> Captured | None:
        i = self._i
        if i >= self.n_frames:
            return None
        self._i += 1
        self.frames += 1
        scene = self._scene
        t = int(scene.t_ns(i)) + self._t_offset_ns
        rng = np.random.default_rng([self._seed, 7919, i])
        if not self.roi:
            return Captured(i, t, image=scene.render(i, rng=rng))
        self._keep(i, None)
        boxes = regs or initial_regions(self.settings)
        images = scene.render_regions(i, boxes, rng=rng)  # only what is sent is rendered
        crops = [RoiCrop(f"r{k}", x0, y0, img) for k, ((x0, y0, _, _), img) in enumerate(zip(boxes, images))]
        return Captured(i, t, crops=crops)

    def _keep(self, seq: int, image: NDArray[Any] | None) -> None:
        if self._hold == 0:
            return
        with self._lock:
            self._held[seq] = image
            while len(self._held) > self._hold:
                self._held.popitem(last=False)

    def fetch(self, seq: int, regions: Sequence[Region]) -> list[RoiCrop] | None:
        """More regions of frame ``seq`` if it is still held (the last ``hold_frames`` frames), else None.

        Detect asks for them when a target jumped out of the regions it had asked for: the frame then costs a
        round trip, not a measurement. Safe to call from another thread than :meth:`next`.
        """
        with self._lock:
            if seq not in self._held:
                return None
            image = self._held[seq]
        boxes = [clipped for r in regions if (clipped := _clip(r, self.shape_hw)) is not None]
        if self._scene is not None:
            rng = np.random.default_rng([self._seed, 7919, seq, 1])  # the fetched pixels' own noise
            images = self._scene.render_regions(seq, boxes, rng=rng) if boxes else []
        else:
            assert image is not None
            images = [np.ascontiguousarray(image[y0 : y0 + h, x0 : x0 + w]) for x0, y0, w, h in boxes]
        return [RoiCrop(f"f{k}", b[0], b[1], img) for k, (b, img) in enumerate(zip(boxes, images))]


def _clip(region: Region, shape_hw: tuple[int, int]) -> Region | None:
    x0, y0, w, h = (int(v) for v in region)
    x1, y1 = min(shape_hw[1], x0 + w), min(shape_hw[0], y0 + h)
    x0, y0 = max(0, x0), max(0, y0)
    return (x0, y0, x1 - x0, y1 - y0) if x1 > x0 and y1 > y0 else None


def requests_by_target(requests: Iterable[RoiRequest]) -> dict[str, list[Region]]:
    """The regions of one request batch per target: a target named in it gets all its new regions (one per
    corner window, or its search region), replacing the ones it had."""
    out: dict[str, list[Region]] = {}
    for r in requests:
        out.setdefault(r.target_id, []).append((r.x0, r.y0, r.w, r.h))
    return out


def thumbnail_jpeg(
    captured: Captured, shape_hw: tuple[int, int], width_px: int = 640, quality: int = 80, background_dn: int = 0
) -> tuple[bytes, float]:
    """A small JPEG of the whole frame (ROI mode: the crops pasted on a flat canvas). Returns (jpeg, scale)."""
    H, W = shape_hw
    scale = min(1.0, width_px / W)
    tw, th = max(1, int(round(W * scale))), max(1, int(round(H * scale)))
    if captured.image is not None:
        small = cv2.resize(captured.image, (tw, th), interpolation=cv2.INTER_AREA)
    else:
        small = np.full((th, tw), background_dn, dtype=np.uint8)
        for c in captured.crops or []:
            x0, y0 = int(c.x0 * scale), int(c.y0 * scale)
            cw, ch = max(1, int(round(c.w * scale))), max(1, int(round(c.h * scale)))
            patch = cv2.resize(c.pixels, (cw, ch), interpolation=cv2.INTER_AREA)
            patch = patch[: th - y0, : tw - x0]
            small[y0 : y0 + patch.shape[0], x0 : x0 + patch.shape[1]] = patch
    if small.dtype != np.uint8:
        small = (small / 256).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), scale
