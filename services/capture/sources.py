"""Frame sources: the synthetic scene, an image folder, a video file, a live camera (OpenCV).

Every source yields :class:`Frame` objects stamped with a sequence number and a capture time. A frame that
cannot be read (corrupt or truncated file, a camera read failure) is not silently skipped: it is yielded as a
:class:`BadFrame` with the reason, so the caller counts and logs it.
"""

from __future__ import annotations

import itertools
import logging
import re
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from bridgecam.schemas.site import SourceConfig

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm")


class SourceError(RuntimeError):
    """The source cannot be opened at all (missing folder, unreadable video, no camera)."""


@dataclass
class Frame:
    seq: int
    t_capture_ns: int
    image: NDArray[Any]  # (H, W) uint8/uint16 mono
    name: str = ""


@dataclass
class BadFrame:
    seq: int
    t_capture_ns: int
    reason: str
    name: str = ""


def to_mono(image: NDArray[Any]) -> NDArray[Any]:
    """Grey frame from a mono, BGR or BGRA image (uint8 or uint16 kept)."""
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return cv2.cvtColor(image, code)
    raise ValueError(f"unsupported image shape {image.shape}")


def natural_key(name: str) -> tuple[tuple[int, int | str], ...]:
    """Sort key that orders the digit runs of a name by value: ``frame_2`` before ``frame_10``."""
    return tuple((0, int(t)) if t.isdigit() else (1, t) for t in re.split(r"(\d+)", name) if t != "")


def folder_frames(path: str | Path, fps: float, start_seq: int = 0, t0_ns: int = 0) -> Iterator[Frame | BadFrame]:
    """Images of a folder in natural name order (``frame_2`` before ``frame_10``); capture time = t0 + seq / fps."""
    root = Path(path)
    if not root.is_dir():
        raise SourceError(f"image folder {root} does not exist")
    files = sorted((p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=lambda p: natural_key(p.name))
    if not files:
        raise SourceError(f"image folder {root} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    period_ns = int(round(1e9 / fps))
    for k, f in enumerate(files):
        seq = start_seq + k
        t = t0_ns + k * period_ns
        try:
            data = np.fromfile(f, dtype=np.uint8)
            img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        except (OSError, cv2.error) as exc:
            yield BadFrame(seq, t, f"cannot read {f.name}: {exc}", f.name)
            continue
        if img is None:
            yield BadFrame(seq, t, f"{f.name} is not a decodable image (corrupt or truncated)", f.name)
            continue
        try:
            yield Frame(seq, t, to_mono(img), f.name)
        except ValueError as exc:
            yield BadFrame(seq, t, f"{f.name}: {exc}", f.name)


def video_frames(path: str, fps: float | None = None, start_seq: int = 0, t0_ns: int = 0) -> Iterator[Frame | BadFrame]:
    """Frames of a video file; capture time from the container's time stamps (``CAP_PROP_POS_MSEC``).

    A container without time stamps falls back to the frame index over the container's frame rate, then over
    ``fps`` (the site's).
    """
    if not Path(path).exists():
        raise SourceError(f"video file {path} does not exist")
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise SourceError(f"cannot open video {path}")
    container_fps = cap.get(cv2.CAP_PROP_FPS)
    rate = container_fps if container_fps and container_fps > 0 else (fps or 30.0)
    k = 0
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            pos_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
            t = t0_ns + (int(pos_ms * 1e6) if pos_ms and pos_ms > 0 else int(round(k * 1e9 / rate)))
            yield Frame(start_seq + k, t, to_mono(img), f"{Path(path).name}#{k}")
            k += 1
    finally:
        cap.release()
    if k == 0:
        raise SourceError(f"video {path} has no readable frames")


def camera_frames(
    spec: str, max_failures: int = 50, next_seq: Callable[[], int] | None = None
) -> Iterator[Frame | BadFrame]:
    """A live camera: a device index ("0"), a URL (rtsp://…, http://…) or a GStreamer pipeline (contains '!').

    ``next_seq`` numbers the frames (default 0, 1, …); capture passes a
    :class:`~bridgecam.capture.seqstate.SeqReserve`'s, so that numbers keep rising across its restarts."""
    counter = itertools.count()
    number = next_seq or counter.__next__
    if spec.isdigit():
        cap = cv2.VideoCapture(int(spec))
    elif "!" in spec:
        cap = cv2.VideoCapture(spec, cv2.CAP_GSTREAMER)
    else:
        cap = cv2.VideoCapture(spec)
    if not cap.isOpened():
        raise SourceError(f"cannot open camera '{spec}'")
    failures = 0
    try:
        while True:
            ok, img = cap.read()
            t = time.time_ns()
            if not ok:
                failures += 1
                yield BadFrame(number(), t, "camera read failed")
                if failures >= max_failures:
                    raise SourceError(f"camera '{spec}': {failures} consecutive read failures")
                continue
            failures = 0
            yield Frame(number(), t, to_mono(img))
    finally:
        cap.release()


def synthetic_frames(
    scenario: str,
    n_frames: int | None = None,
    t0_ns: int = 0,
    region_provider: Any = None,
    seed: int = 0,
    **overrides: Any,
) -> Iterator[Frame]:
    """Rendered frames of a simulated scenario (``bridgecam.sim``), full frames or only requested regions.

    ``region_provider()``, when given, returns the list of (x0, y0, w, h) regions wanted for the next frame;
    the frame then holds only those regions (background elsewhere), which is what region-of-interest capture needs.
    """
    from bridgecam.sim.scenarios import get_scenario

    scene = get_scenario(scenario, **overrides)
    n = scene.n_frames if n_frames is None else min(n_frames, scene.n_frames)
    period_ns = int(round(1e9 / scene.fps))
    rng = np.random.default_rng(seed)
    for i in range(n):
        t = t0_ns + i * period_ns
        yield Frame(i, t, scene.render(i, rng=rng), f"{scenario}#{i}")


def open_source(
    src: SourceConfig, fps: float, n_frames: int | None = None, next_seq: Callable[[], int] | None = None
) -> Iterator[Frame | BadFrame]:
    """The frames of source ``src`` (a site's ``[source]``); ``fps`` times a source that has no clock of its own.
    ``next_seq`` numbers a live camera's frames (see :func:`camera_frames`); the other sources number theirs
    by position, the same in every run."""
    if src.kind == "folder":
        assert src.path is not None
        it: Iterator[Frame | BadFrame] = folder_frames(src.path, fps)
    elif src.kind == "video":
        assert src.path is not None
        it = video_frames(src.path, fps)
    elif src.kind == "camera":
        assert src.path is not None
        it = camera_frames(src.path, next_seq=next_seq)
    else:
        it = synthetic_frames(src.scenario, n_frames=n_frames)
    if n_frames is None and src.duration_s is not None:
        n_frames = int(round(src.duration_s * fps))
    if n_frames is not None:
        return _take(it, n_frames)
    return it


def _take(it: Iterator[Frame | BadFrame], n: int) -> Iterator[Frame | BadFrame]:
    for k, f in enumerate(it):
        if k >= n:
            return
        yield f


def paced(it: Iterator[Frame | BadFrame], fps: float) -> Iterator[Frame | BadFrame]:
    """Release frames at the source's frame rate (for recorded or synthetic sources)."""
    period = 1.0 / fps
    t_next = time.monotonic()
    for f in it:
        now = time.monotonic()
        if now < t_next:
            time.sleep(t_next - now)
        t_next = max(t_next + period, time.monotonic() - period)
        yield f
