"""Arrow schemas of every bus message and the converters between them and the in-process types.

Each message is one Arrow record batch whose schema carries two metadata keys, ``bridgecam.schema`` (the
message name, a key of :data:`SCHEMAS`) and ``bridgecam.version`` (its entry in :data:`SCHEMA_VERSIONS`); the
codec (:mod:`bridgecam.schemas.codec`) sends it as a self-describing Arrow IPC stream (DESIGN.md rule 6).

Versions are per schema. A new version only appends fields with a neutral default (NaN, ``""``); the schema of
every older version a build still reads stays in :data:`LEGACY_SCHEMAS`, and :func:`upgrade` turns such a batch
into the current schema (the defaults appended), so a newer consumer reads an older producer's messages. An
older consumer rejects a newer message (``wrong_version``): upgrade consumers (store, view, notify) first.
:data:`SCHEMAS` is the single source of truth for field names and types: the store writes Parquet with it
and the docs are generated from it.

Conventions: units are in the field names (``_px``, ``_mm``, ``_ns``, ``_deg``, ``_dn``); unmeasurable
values are NaN with a status (``status`` / ``flags``), never null. Pixel buffers are raw, row-major,
C-contiguous, little-endian; decoding gives read-only numpy views into the received buffer (no copy).

Decoders raise :class:`~bridgecam.schemas.errors.MessageError` (kind ``bad_content`` or ``empty``) when
a batch that matches its schema still cannot be read (e.g. a pixel buffer of the wrong length); builders
raise ``ValueError`` for wrong arguments, which is a bug in the caller.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray

from bridgecam.schemas.errors import MessageError
from bridgecam.schemas.types import CameraMotion, Displacement, FrameObservations, TargetObservation, TargetStatus

SCHEMA_KEY = b"bridgecam.schema"
VERSION_KEY = b"bridgecam.version"
SCHEMA_VERSION = "1"
"""The version of every schema that has never changed (see :data:`SCHEMA_VERSIONS`)."""

PIXEL_DTYPES: dict[str, np.dtype[Any]] = {"uint8": np.dtype("u1"), "uint16": np.dtype("<u2")}
SEVERITIES = ("info", "warning", "alarm", "error")

_S = pa.string()
_I8 = pa.int8()
_I32 = pa.int32()
_I64 = pa.int64()
_F64 = pa.float64()
_BIN = pa.binary()


def _bad(reason: str, kind: str = "bad_content") -> Exception:
    return MessageError(kind, reason)


def _schema(name: str, fields: Sequence[tuple[str, pa.DataType]], version: str = SCHEMA_VERSION) -> pa.Schema:
    return pa.schema(
        [pa.field(n, t) for n, t in fields],
        metadata={SCHEMA_KEY: name.encode(), VERSION_KEY: version.encode()},
    )


FRAME = _schema(
    "frame",
    [
        ("source_id", _S),
        ("seq", _I64),
        ("t_capture_ns", _I64),
        ("width", _I32),
        ("height", _I32),
        ("channels", _I8),
        ("dtype", _S),
        ("pixels", _BIN),
    ],
)

ROI_FRAME = _schema(
    "roi_frame",
    [
        ("source_id", _S),
        ("seq", _I64),
        ("t_capture_ns", _I64),
        ("frame_width", _I32),
        ("frame_height", _I32),
        ("target_id", _S),
        ("x0", _I32),
        ("y0", _I32),
        ("w", _I32),
        ("h", _I32),
        ("channels", _I8),
        ("dtype", _S),
        ("pixels", _BIN),
    ],
)

ROI_REQUEST = _schema(
    "roi_request",
    [("seq_from", _I64), ("target_id", _S), ("x0", _I32), ("y0", _I32), ("w", _I32), ("h", _I32)],
)

_CORNER_FLOATS = (
    "c0_x_px",
    "c0_y_px",
    "c1_x_px",
    "c1_y_px",
    "c0_sx_px",
    "c0_sy_px",
    "c1_sx_px",
    "c1_sy_px",
    "c0_contrast_dn",
    "c1_contrast_dn",
    "c0_blur_px",
    "c1_blur_px",
    "c0_residual_dn",
    "c1_residual_dn",
)
_CORNER_ANGLES = ("c0_theta1_rad", "c0_theta2_rad", "c1_theta1_rad", "c1_theta2_rad")
"""Version 2: the two fitted edge angles of each corner (services/detect/xcorner.py; NaN when not fitted)."""

_CORNERS_V1 = [
    ("bridge", _S),
    ("camera", _S),
    ("seq", _I64),
    ("t_capture_ns", _I64),
    ("target_id", _S),
    ("status", _I8),
    ("status_name", _S),
    *[(n, _F64) for n in _CORNER_FLOATS],
    ("t_detect_ns", _I64),
]
CORNERS = _schema("corners", [*_CORNERS_V1, *[(n, _F64) for n in _CORNER_ANGLES]], "2")

_DISP_FLOATS = (
    "raw_dx_mm",
    "raw_dy_mm",
    "dx_mm",
    "dy_mm",
    "dz_mm",
    "sigma_dx_mm",
    "sigma_dy_mm",
    "scale_x_mm_per_px",
    "scale_y_mm_per_px",
)

DISPLACEMENTS = _schema(
    "displacements",
    [
        ("bridge", _S),
        ("camera", _S),
        ("seq", _I64),
        ("t_capture_ns", _I64),
        ("target_id", _S),
        ("unit_id", _S),
        ("role", _S),
        ("method", _S),
        *[(n, _F64) for n in _DISP_FLOATS],
        ("flags", _I32),
        ("t_compute_ns", _I64),
    ],
)

_MOTION_FLOATS = (
    "delta_x_mm",
    "delta_y_mm",
    "delta_z_mm",
    "rot_x_deg",
    "rot_y_deg",
    "rot_z_deg",
    "k_x_px",
    "k_y_px",
    "reference_rms_px",
    "tilt_estimate_deg",
)

MOTION = _schema(
    "motion",
    [
        ("bridge", _S),
        ("camera", _S),
        ("seq", _I64),
        ("t_capture_ns", _I64),
        ("unit_id", _S),
        ("method", _S),
        *[(n, _F64) for n in _MOTION_FLOATS],
    ],
)

_EVENTS_V1 = [
    ("bridge", _S),
    ("camera", _S),
    ("t_ns", _I64),
    ("seq", _I64),
    ("kind", _S),
    ("severity", _S),
    ("subject", _S),
    ("message", _S),
    ("service", _S),
]
ALARM_TRANSITIONS = ("", "raised", "cleared")
"""``events.alarm``: empty for an event that is not an alarm transition."""
EVENTS = _schema(
    "events",
    [
        *_EVENTS_V1,
        # version 2: what an alarm transition is, without reading its message
        ("alarm", _S),  # "raised", "cleared" or "" (not an alarm)
        ("alarm_kind", _S),  # which alarm: "displacement", "rate", ... ("" if not an alarm)
        ("alarm_threshold", _F64),  # its threshold, in alarm_unit (NaN if none)
        ("alarm_unit", _S),  # "mm", "mm/s", ...
    ],
    "2",
)

_HEALTH_COUNTERS = ("received", "published", "gaps", "rejected", "duplicates", "queue_depth", "queue_dropped")

HEALTH = _schema(
    "health",
    [
        ("bridge", _S),
        ("camera", _S),
        ("service", _S),
        ("instance", _S),
        ("t_ns", _I64),
        ("uptime_s", _F64),
        *[(n, _I64) for n in _HEALTH_COUNTERS],
        ("latency_p50_ms", _F64),
        ("latency_p95_ms", _F64),
        ("extra", _S),
    ],
)

THUMBNAIL = _schema(
    "thumbnail",
    [
        ("source_id", _S),
        ("seq", _I64),
        ("t_capture_ns", _I64),
        ("width", _I32),
        ("height", _I32),
        ("jpeg", _BIN),
        ("scale", _F64),
    ],
)

TARGET_CROP = _schema(
    "target_crop",
    [
        ("bridge", _S),
        ("camera", _S),
        ("seq", _I64),
        ("t_capture_ns", _I64),
        ("target_id", _S),
        ("x0", _I32),  # full-frame column of the crop's pixel [0, 0], px
        ("y0", _I32),
        ("w", _I32),
        ("h", _I32),
        ("dtype", _S),  # of the pixels: uint8 | uint16
        ("png", _BIN),  # lossless PNG (bridgecam.schemas.png)
    ],
)
"""A per-target crop kept in the lake (stream ``crops``, written by the store at a few Hz from ``rois``); not a
bus message, so not in :data:`SCHEMAS`."""

LAKE_SCHEMAS: dict[str, pa.Schema] = {"crops": TARGET_CROP}
"""Streams the store derives and keeps that are not bus messages, by stream name."""

SCHEMAS: dict[str, pa.Schema] = {
    "frame": FRAME,
    "roi_frame": ROI_FRAME,
    "roi_request": ROI_REQUEST,
    "corners": CORNERS,
    "displacements": DISPLACEMENTS,
    "motion": MOTION,
    "events": EVENTS,
    "health": HEALTH,
    "thumbnail": THUMBNAIL,
}
"""Every message schema by name, at its current version; the single source of truth for field names and types."""

SCHEMA_VERSIONS: dict[str, str] = {n: (sc.metadata or {})[VERSION_KEY].decode() for n, sc in SCHEMAS.items()}
"""The current version of each schema."""

LEGACY_SCHEMAS: dict[tuple[str, str], pa.Schema] = {
    ("corners", "1"): _schema("corners", _CORNERS_V1),
    ("events", "1"): _schema("events", _EVENTS_V1),
}
"""Older versions still read (and upgraded by :func:`upgrade`), by (name, version)."""


def _default_column(t: pa.DataType, n: int) -> pa.Array:
    if pa.types.is_floating(t):
        return pa.array(np.full(n, np.nan), t)
    if pa.types.is_string(t):
        return pa.array([""] * n, t)
    if pa.types.is_integer(t):
        return pa.array(np.zeros(n, dtype=np.int64), t)
    raise TypeError(f"no default for an appended field of type {t}")  # pragma: no cover - a schema bug


def upgrade(batch: pa.RecordBatch, name: str | None = None) -> pa.RecordBatch:
    """``batch`` in the current schema of its message: an older version gets the fields appended since, with
    their defaults (NaN, ``""``); a current one is returned as it is. Works for tables read back from Parquet
    too (columns matched by name, metadata replaced by the current schema's).

    Raises ValueError for an unknown schema or a field missing that no newer version added.
    """
    name = name or schema_name(batch.schema)
    if name not in SCHEMAS:
        raise ValueError(f"unknown schema {name!r}")
    target = SCHEMAS[name]
    if batch.schema.equals(target, check_metadata=True) and not any(c.null_count for c in batch.columns):
        return batch
    names = set(batch.schema.names)
    n = batch.num_rows
    cols = []
    for f in target:
        appended = any(f.name not in old.names for (nm, _), old in LEGACY_SCHEMAS.items() if nm == name)
        if f.name in names:
            col = batch.column(f.name).cast(f.type)
            if appended and col.null_count:  # rows of older files read together with newer ones (a dataset)
                col = pc.if_else(pc.is_null(col), _default_column(f.type, n), col)
            cols.append(col)
        elif appended:
            cols.append(_default_column(f.type, n))
        else:
            raise ValueError(f"{name} batch lacks field {f.name!r}")
    return pa.RecordBatch.from_arrays(cols, schema=target)


def schema_name(schema: pa.Schema) -> str | None:
    """The ``bridgecam.schema`` metadata value of ``schema`` or None."""
    meta = schema.metadata or {}
    raw = meta.get(SCHEMA_KEY)
    return raw.decode("utf-8", "replace") if raw is not None else None


def _col(batch: pa.RecordBatch, name: str) -> list[Any]:
    return batch.column(name).to_pylist()


def _floats(batch: pa.RecordBatch, name: str) -> NDArray[np.float64]:
    return np.asarray(batch.column(name).to_numpy(zero_copy_only=False), dtype=np.float64)


def _check_schema(batch: pa.RecordBatch, name: str) -> None:
    got = schema_name(batch.schema)
    if got != name:
        raise _bad(f"expected a {name!r} batch, got {got!r}", "unexpected_schema")


def _now_ns() -> int:
    return time.time_ns()


# --------------------------------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class FrameInfo:
    """Header of one full frame (everything but the pixels)."""

    source_id: str
    seq: int
    t_capture_ns: int
    width: int
    height: int
    channels: int
    dtype: str


def _pixel_dtype(image: NDArray[Any]) -> tuple[str, np.dtype[Any]]:
    kind = image.dtype
    for name, dt in PIXEL_DTYPES.items():
        if kind.kind == dt.kind and kind.itemsize == dt.itemsize:
            return name, dt
    raise ValueError(f"pixel dtype must be uint8 or uint16, got {image.dtype}")


def _image_shape(image: NDArray[Any]) -> tuple[int, int, int]:
    if image.ndim == 2:
        return int(image.shape[0]), int(image.shape[1]), 1
    if image.ndim == 3 and 1 <= image.shape[2] <= 4:
        return int(image.shape[0]), int(image.shape[1]), int(image.shape[2])
    raise ValueError(f"image must be (H, W) or (H, W, C) with C <= 4, got shape {image.shape}")


def _pixels_array(images: Sequence[NDArray[Any]]) -> pa.Array:
    """A binary array whose values are the raw bytes of ``images``; one copy for >1 image, none for 1."""
    if len(images) == 1:
        data = pa.py_buffer(images[0])  # shares the numpy memory
        offsets = np.array([0, data.size], dtype=np.int32)
    else:
        sizes = np.array([im.nbytes for im in images], dtype=np.int64)
        offsets64 = np.concatenate([[0], np.cumsum(sizes)])
        if offsets64[-1] > np.iinfo(np.int32).max:
            raise ValueError("pixel payload larger than 2 GiB")
        offsets = offsets64.astype(np.int32)
        flat = [im.reshape(-1).view(np.uint8) for im in images]
        data = pa.py_buffer(np.concatenate(flat) if flat else np.zeros(0, np.uint8))
    return pa.Array.from_buffers(_BIN, len(images), [None, pa.py_buffer(offsets), data])


def _contiguous(image: NDArray[Any]) -> tuple[NDArray[Any], str]:
    name, dt = _pixel_dtype(image)
    return np.ascontiguousarray(image, dtype=dt), name


def frame_batch(image: NDArray[Any], seq: int, t_capture_ns: int, source_id: str) -> pa.RecordBatch:
    """One full frame as a ``frame`` batch (DESIGN.md, capture).

    Parameters
    ----------
    image : ndarray, (H, W) or (H, W, C), uint8 or uint16
        The frame; not copied when already C-contiguous little-endian (the batch shares its memory, so do
        not modify it until the batch is encoded).
    seq : int
        Frame sequence number of the source.
    t_capture_ns : int
        Capture time, ns since the Unix epoch (UTC).
    source_id : str
        Id of the producing source (camera or file).
    """
    img, dtype_name = _contiguous(image)
    h, w, c = _image_shape(img)
    return pa.RecordBatch.from_arrays(
        [
            pa.array([source_id], _S),
            pa.array([int(seq)], _I64),
            pa.array([int(t_capture_ns)], _I64),
            pa.array([w], _I32),
            pa.array([h], _I32),
            pa.array([c], _I8),
            pa.array([dtype_name], _S),
            _pixels_array([img]),
        ],
        schema=FRAME,
    )


def _view(pixels: pa.BinaryArray, row: int, h: int, w: int, c: int, dtype_name: str) -> NDArray[Any]:
    """Read-only numpy view of one binary value, shaped (h, w) or (h, w, c); no copy."""
    dt = PIXEL_DTYPES.get(dtype_name)
    if dt is None:
        raise _bad(f"unknown pixel dtype {dtype_name!r}")
    if h < 0 or w < 0 or c < 1:
        raise _bad(f"invalid image shape h={h} w={w} c={c}")
    offsets_buf, data_buf = pixels.buffers()[1], pixels.buffers()[2]
    offs = np.frombuffer(offsets_buf, dtype=np.int32, count=len(pixels) + 1 + pixels.offset)
    start, stop = int(offs[pixels.offset + row]), int(offs[pixels.offset + row + 1])
    expected = h * w * c * dt.itemsize
    if stop - start != expected:
        raise _bad(f"pixel buffer has {stop - start} bytes, expected {expected} for {h}x{w}x{c} {dtype_name}")
    if data_buf is None:  # all-empty binary array
        arr = np.zeros(0, dtype=dt)
    else:
        arr = np.frombuffer(data_buf, dtype=dt, count=h * w * c, offset=start)
    arr = arr.reshape((h, w) if c == 1 else (h, w, c))
    arr.flags.writeable = False
    return arr


def frame_info(batch: pa.RecordBatch) -> FrameInfo:
    """The header of a ``frame`` batch (raises MessageError unless it has exactly one row)."""
    _check_schema(batch, "frame")
    if batch.num_rows != 1:
        raise _bad(f"a frame batch has exactly one row, got {batch.num_rows}")
    r = {n: batch.column(n)[0].as_py() for n in FRAME.names if n != "pixels"}
    return FrameInfo(**r)


def image_from_frame(batch: pa.RecordBatch) -> NDArray[Any]:
    """The pixels of a ``frame`` batch as a read-only (H, W) or (H, W, C) view into the batch (no copy)."""
    info = frame_info(batch)
    return _view(batch.column("pixels"), 0, info.height, info.width, info.channels, info.dtype)


# ------------------------------------------------------------------------------------------------ ROI frames


@dataclass(frozen=True)
class RoiCrop:
    """One region of interest cut from a frame; ``pixels`` is (h, w) or (h, w, c)."""

    target_id: str
    x0: int  # column of pixels[0, 0] in the full frame, px
    y0: int  # row of pixels[0, 0] in the full frame, px
    pixels: NDArray[Any]

    @property
    def w(self) -> int:
        return int(self.pixels.shape[1])

    @property
    def h(self) -> int:
        return int(self.pixels.shape[0])


@dataclass(frozen=True)
class RoiFrame:
    """All crops of one frame plus the frame header."""

    source_id: str
    seq: int
    t_capture_ns: int
    frame_width: int
    frame_height: int
    crops: list[RoiCrop]


def roi_batch(
    crops: Sequence[RoiCrop],
    seq: int,
    t_capture_ns: int,
    source_id: str,
    frame_width: int,
    frame_height: int,
) -> pa.RecordBatch:
    """The crops of one frame as a ``roi_frame`` batch, one row per crop (pixels copied once).

    A frame with no crops gives a zero-row batch, which :func:`roi_frame_from_batch` rejects (its
    header would be lost): publish nothing instead.
    """
    imgs: list[NDArray[Any]] = []
    dtypes: list[str] = []
    chans: list[int] = []
    for crop in crops:
        img, name = _contiguous(crop.pixels)
        _, _, c = _image_shape(img)
        imgs.append(img)
        dtypes.append(name)
        chans.append(c)
    n = len(crops)
    return pa.RecordBatch.from_arrays(
        [
            pa.array([source_id] * n, _S),
            pa.array([int(seq)] * n, _I64),
            pa.array([int(t_capture_ns)] * n, _I64),
            pa.array([int(frame_width)] * n, _I32),
            pa.array([int(frame_height)] * n, _I32),
            pa.array([c.target_id for c in crops], _S),
            pa.array([int(c.x0) for c in crops], _I32),
            pa.array([int(c.y0) for c in crops], _I32),
            pa.array([int(im.shape[1]) for im in imgs], _I32),
            pa.array([int(im.shape[0]) for im in imgs], _I32),
            pa.array(chans, _I8),
            pa.array(dtypes, _S),
            _pixels_array(imgs),
        ],
        schema=ROI_FRAME,
    )


def roi_frame_from_batch(batch: pa.RecordBatch) -> RoiFrame:
    """Decode a ``roi_frame`` batch; crop pixels are read-only views into the batch."""
    _check_schema(batch, "roi_frame")
    if batch.num_rows == 0:
        raise _bad("roi_frame batch has no rows", "empty")
    heads = {n: _col(batch, n) for n in ("source_id", "seq", "t_capture_ns", "frame_width", "frame_height")}
    for n, vals in heads.items():
        if any(v != vals[0] for v in vals):
            raise _bad(f"roi_frame rows disagree on {n}")
    pixels = batch.column("pixels")
    tids, x0s, y0s = _col(batch, "target_id"), _col(batch, "x0"), _col(batch, "y0")
    ws, hs, cs, dts = _col(batch, "w"), _col(batch, "h"), _col(batch, "channels"), _col(batch, "dtype")
    crops = [
        RoiCrop(tids[i], x0s[i], y0s[i], _view(pixels, i, hs[i], ws[i], cs[i], dts[i])) for i in range(batch.num_rows)
    ]
    return RoiFrame(
        source_id=heads["source_id"][0],
        seq=heads["seq"][0],
        t_capture_ns=heads["t_capture_ns"][0],
        frame_width=heads["frame_width"][0],
        frame_height=heads["frame_height"][0],
        crops=crops,
    )


def crops_from_roi(batch: pa.RecordBatch) -> list[RoiCrop]:
    """The crops of a ``roi_frame`` batch (see :func:`roi_frame_from_batch` for the header)."""
    return roi_frame_from_batch(batch).crops


# ---------------------------------------------------------------------------------------------- ROI requests


@dataclass(frozen=True)
class RoiRequest:
    """Detect asks capture to cut this region for ``target_id`` from frame ``seq_from`` on (px)."""

    seq_from: int
    target_id: str
    x0: int
    y0: int
    w: int
    h: int


def roi_request_batch(requests: Sequence[RoiRequest]) -> pa.RecordBatch:
    """``roi_request`` batch, one row per target."""
    for r in requests:
        if r.w <= 0 or r.h <= 0:
            raise ValueError(f"ROI of {r.target_id!r} must have positive size, got {r.w}x{r.h}")
    return pa.RecordBatch.from_arrays(
        [
            pa.array([int(r.seq_from) for r in requests], _I64),
            pa.array([r.target_id for r in requests], _S),
            *[pa.array([int(getattr(r, k)) for r in requests], _I32) for k in ("x0", "y0", "w", "h")],
        ],
        schema=ROI_REQUEST,
    )


def roi_requests_from(batch: pa.RecordBatch) -> list[RoiRequest]:
    """Decode a ``roi_request`` batch (rejects non-positive sizes)."""
    _check_schema(batch, "roi_request")
    cols = {n: _col(batch, n) for n in ROI_REQUEST.names}
    out = [RoiRequest(**{n: cols[n][i] for n in ROI_REQUEST.names}) for i in range(batch.num_rows)]
    for r in out:
        if r.w <= 0 or r.h <= 0:
            raise _bad(f"ROI of {r.target_id!r} has non-positive size {r.w}x{r.h}")
    return out


# --------------------------------------------------------------------------------------------------- corners


def corners_table(obs: FrameObservations, bridge: str, camera: str, t_detect_ns: int | None = None) -> pa.RecordBatch:
    """The observations of one frame as a ``corners`` batch, one row per target (METHOD.md §1, detect).

    ``t_detect_ns`` (time the detection finished, ns since the epoch) defaults to now. Rows follow the
    insertion order of ``obs.targets``.
    """
    targets = list(obs.targets.values())
    n = len(targets)
    t_det = _now_ns() if t_detect_ns is None else int(t_detect_ns)
    cx = np.array([t.corners_xy_px for t in targets], dtype=np.float64).reshape(n, 2, 2)
    sg = np.array([t.sigma_xy_px for t in targets], dtype=np.float64).reshape(n, 2, 2)
    ct = np.array([t.contrast_dn for t in targets], dtype=np.float64).reshape(n, 2)
    bl = np.array([t.blur_px for t in targets], dtype=np.float64).reshape(n, 2)
    rs = np.array([t.residual_dn for t in targets], dtype=np.float64).reshape(n, 2)
    an = np.array([t.angles_rad for t in targets], dtype=np.float64).reshape(n, 2, 2)
    floats = {
        "c0_x_px": cx[:, 0, 0],
        "c0_y_px": cx[:, 0, 1],
        "c1_x_px": cx[:, 1, 0],
        "c1_y_px": cx[:, 1, 1],
        "c0_sx_px": sg[:, 0, 0],
        "c0_sy_px": sg[:, 0, 1],
        "c1_sx_px": sg[:, 1, 0],
        "c1_sy_px": sg[:, 1, 1],
        "c0_contrast_dn": ct[:, 0],
        "c1_contrast_dn": ct[:, 1],
        "c0_blur_px": bl[:, 0],
        "c1_blur_px": bl[:, 1],
        "c0_residual_dn": rs[:, 0],
        "c1_residual_dn": rs[:, 1],
        "c0_theta1_rad": an[:, 0, 0],
        "c0_theta2_rad": an[:, 0, 1],
        "c1_theta1_rad": an[:, 1, 0],
        "c1_theta2_rad": an[:, 1, 1],
    }
    statuses = [TargetStatus(t.status) for t in targets]
    return pa.RecordBatch.from_arrays(
        [
            pa.array([bridge] * n, _S),
            pa.array([camera] * n, _S),
            pa.array([int(obs.seq)] * n, _I64),
            pa.array([int(obs.t_capture_ns)] * n, _I64),
            pa.array([t.target_id for t in targets], _S),
            pa.array([int(s) for s in statuses], _I8),
            pa.array([s.name for s in statuses], _S),
            *[pa.array(floats[k], _F64) for k in _CORNER_FLOATS],
            pa.array([t_det] * n, _I64),
            *[pa.array(floats[k], _F64) for k in _CORNER_ANGLES],
        ],
        schema=CORNERS,
    )


def observations_from_table(batch: pa.RecordBatch) -> FrameObservations:
    """Inverse of :func:`corners_table`; exact (bit-for-bit floats, NaN included). A version-1 batch (no edge
    angles) reads with NaN angles.

    Raises MessageError for a zero-row batch (``empty``), rows of different frames, unknown status codes
    or duplicate target ids (``bad_content``).
    """
    _check_schema(batch, "corners")
    if batch.num_rows == 0:
        raise _bad("corners batch has no rows", "empty")
    seqs, ts = _col(batch, "seq"), _col(batch, "t_capture_ns")
    if any(s != seqs[0] for s in seqs) or any(t != ts[0] for t in ts):
        raise _bad("corners rows belong to different frames")
    batch = upgrade(batch, "corners")
    f = {k: _floats(batch, k) for k in (*_CORNER_FLOATS, *_CORNER_ANGLES)}
    ids, codes = _col(batch, "target_id"), _col(batch, "status")
    if len(set(ids)) != len(ids):
        raise _bad("duplicate target ids in corners batch")
    targets: dict[str, TargetObservation] = {}
    for i, tid in enumerate(ids):
        try:
            status = TargetStatus(codes[i])
        except ValueError:
            raise _bad(f"unknown target status {codes[i]} for {tid!r}") from None
        targets[tid] = TargetObservation(
            target_id=tid,
            status=status,
            corners_xy_px=np.array([[f["c0_x_px"][i], f["c0_y_px"][i]], [f["c1_x_px"][i], f["c1_y_px"][i]]]),
            sigma_xy_px=np.array([[f["c0_sx_px"][i], f["c0_sy_px"][i]], [f["c1_sx_px"][i], f["c1_sy_px"][i]]]),
            contrast_dn=np.array([f["c0_contrast_dn"][i], f["c1_contrast_dn"][i]]),
            blur_px=np.array([f["c0_blur_px"][i], f["c1_blur_px"][i]]),
            residual_dn=np.array([f["c0_residual_dn"][i], f["c1_residual_dn"][i]]),
            angles_rad=np.array(
                [[f["c0_theta1_rad"][i], f["c0_theta2_rad"][i]], [f["c1_theta1_rad"][i], f["c1_theta2_rad"][i]]]
            ),
        )
    return FrameObservations(seq=seqs[0], t_capture_ns=ts[0], targets=targets)


# --------------------------------------------------------------------------------------------- displacements

_DISP_STR = ("target_id", "unit_id", "role", "method")


def displacements_table(
    displacements: Sequence[Displacement], bridge: str, camera: str, t_compute_ns: int | None = None
) -> pa.RecordBatch:
    """``displacements`` batch, one row per :class:`~bridgecam.schemas.types.Displacement` (METHOD.md §2–4).

    ``t_compute_ns`` (when compensation finished, ns since the epoch) defaults to now.
    """
    n = len(displacements)
    t_c = _now_ns() if t_compute_ns is None else int(t_compute_ns)
    return pa.RecordBatch.from_arrays(
        [
            pa.array([bridge] * n, _S),
            pa.array([camera] * n, _S),
            pa.array([int(d.seq) for d in displacements], _I64),
            pa.array([int(d.t_capture_ns) for d in displacements], _I64),
            *[pa.array([getattr(d, k) for d in displacements], _S) for k in _DISP_STR],
            *[pa.array(np.array([getattr(d, k) for d in displacements], dtype=np.float64), _F64) for k in _DISP_FLOATS],
            pa.array([int(d.flags) for d in displacements], _I32),
            pa.array([t_c] * n, _I64),
        ],
        schema=DISPLACEMENTS,
    )


def displacements_from_table(batch: pa.RecordBatch) -> list[Displacement]:
    """Inverse of :func:`displacements_table` (floats exact, NaN kept)."""
    _check_schema(batch, "displacements")
    ints = {k: _col(batch, k) for k in ("seq", "t_capture_ns", "flags")}
    strs = {k: _col(batch, k) for k in _DISP_STR}
    flt = {k: _floats(batch, k) for k in _DISP_FLOATS}
    out: list[Displacement] = []
    for i in range(batch.num_rows):
        kw: dict[str, Any] = {k: strs[k][i] for k in _DISP_STR}
        kw.update({k: float(flt[k][i]) for k in _DISP_FLOATS})
        out.append(Displacement(seq=ints["seq"][i], t_capture_ns=ints["t_capture_ns"][i], flags=ints["flags"][i], **kw))
    return out


# ---------------------------------------------------------------------------------------------------- motion


def motion_table(motion: Sequence[CameraMotion], bridge: str, camera: str) -> pa.RecordBatch:
    """``motion`` batch, one row per :class:`~bridgecam.schemas.types.CameraMotion` (METHOD.md §3–4)."""
    n = len(motion)
    return pa.RecordBatch.from_arrays(
        [
            pa.array([bridge] * n, _S),
            pa.array([camera] * n, _S),
            pa.array([int(m.seq) for m in motion], _I64),
            pa.array([int(m.t_capture_ns) for m in motion], _I64),
            pa.array([m.unit_id for m in motion], _S),
            pa.array([m.method for m in motion], _S),
            *[pa.array(np.array([getattr(m, k) for m in motion], dtype=np.float64), _F64) for k in _MOTION_FLOATS],
        ],
        schema=MOTION,
    )


def motion_from_table(batch: pa.RecordBatch) -> list[CameraMotion]:
    """Inverse of :func:`motion_table`."""
    _check_schema(batch, "motion")
    seq, ts = _col(batch, "seq"), _col(batch, "t_capture_ns")
    uid, meth = _col(batch, "unit_id"), _col(batch, "method")
    flt = {k: _floats(batch, k) for k in _MOTION_FLOATS}
    return [
        CameraMotion(
            seq=seq[i],
            t_capture_ns=ts[i],
            unit_id=uid[i],
            method=meth[i],
            **{k: float(flt[k][i]) for k in _MOTION_FLOATS},
        )
        for i in range(batch.num_rows)
    ]


# ---------------------------------------------------------------------------------------------------- events


@dataclass(frozen=True)
class Event:
    """One event record; ``t_ns == 0`` means "now" when the table is built, ``seq == -1`` no frame.

    An alarm transition says so in ``alarm`` (``raised`` / ``cleared``), with which alarm (``alarm_kind``, e.g.
    ``displacement`` or ``rate``), its threshold and the threshold's unit; other events leave them empty.
    """

    kind: str
    subject: str
    message: str
    severity: str = "info"
    seq: int = -1
    t_ns: int = 0
    alarm: str = ""
    alarm_kind: str = ""
    alarm_threshold: float = float("nan")
    alarm_unit: str = ""


def events_table(
    events: Iterable[Event | tuple[str, str, str]],
    bridge: str,
    camera: str,
    service: str,
    *,
    seq: int = -1,
    severity: str = "info",
    t_ns: int | None = None,
) -> pa.RecordBatch:
    """``events`` batch from :class:`Event` rows or ``(kind, subject, message)`` tuples.

    Tuples (as in :attr:`bridgecam.schemas.types.FrameResult.events`) take ``seq``, ``severity`` and ``t_ns``
    (default now) from the keyword arguments; ``Event`` rows keep their own, with ``t_ns == 0`` replaced.
    """
    now = _now_ns() if t_ns is None else int(t_ns)
    rows: list[Event] = []
    for e in events:
        if isinstance(e, Event):
            rows.append(e if e.t_ns else replace(e, t_ns=now))
        else:
            kind, subject, message = e
            rows.append(Event(kind, subject, message, severity, seq, now))
    for r in rows:
        if r.severity not in SEVERITIES:
            raise ValueError(f"severity must be one of {SEVERITIES}, got {r.severity!r}")
        if r.alarm not in ALARM_TRANSITIONS:
            raise ValueError(f"alarm must be one of {ALARM_TRANSITIONS}, got {r.alarm!r}")
    n = len(rows)
    return pa.RecordBatch.from_arrays(
        [
            pa.array([bridge] * n, _S),
            pa.array([camera] * n, _S),
            pa.array([r.t_ns for r in rows], _I64),
            pa.array([int(r.seq) for r in rows], _I64),
            pa.array([r.kind for r in rows], _S),
            pa.array([r.severity for r in rows], _S),
            pa.array([r.subject for r in rows], _S),
            pa.array([r.message for r in rows], _S),
            pa.array([service] * n, _S),
            pa.array([r.alarm for r in rows], _S),
            pa.array([r.alarm_kind for r in rows], _S),
            pa.array([float(r.alarm_threshold) for r in rows], _F64),
            pa.array([r.alarm_unit for r in rows], _S),
        ],
        schema=EVENTS,
    )


def events_from_table(batch: pa.RecordBatch) -> list[Event]:
    """Inverse of :func:`events_table` (bridge, camera and service stay in the batch); a version-1 batch reads
    with empty alarm fields."""
    _check_schema(batch, "events")
    batch = upgrade(batch, "events")
    c = {
        k: _col(batch, k)
        for k in ("kind", "subject", "message", "severity", "seq", "t_ns", "alarm", "alarm_kind", "alarm_unit")
    }
    c["alarm_threshold"] = [float(x) for x in _floats(batch, "alarm_threshold")]
    out = [Event(**{k: v[i] for k, v in c.items()}) for i in range(batch.num_rows)]
    for e in out:
        if e.severity not in SEVERITIES:
            raise _bad(f"unknown event severity {e.severity!r}")
    return out


# ---------------------------------------------------------------------------------------------------- health

_HEALTH_DEFAULTS: dict[str, Any] = {
    "bridge": "",
    "camera": "",
    "service": "",
    "instance": "",
    "t_ns": 0,
    "uptime_s": float("nan"),
    **{k: 0 for k in _HEALTH_COUNTERS},
    "latency_p50_ms": float("nan"),
    "latency_p95_ms": float("nan"),
    "extra": "{}",
}


def health_batch(values: Mapping[str, Any]) -> pa.RecordBatch:
    """One ``health`` row from a dict of :data:`HEALTH` fields.

    Missing counters are 0, missing latencies and uptime NaN, ``t_ns`` defaults to now; ``extra`` may be a
    dict (JSON-encoded here) or a JSON string. Unknown keys raise ValueError.
    """
    unknown = set(values) - set(HEALTH.names)
    if unknown:
        raise ValueError(f"unknown health fields {sorted(unknown)}")
    row = {**_HEALTH_DEFAULTS, **values}
    if not row["t_ns"]:
        row["t_ns"] = _now_ns()
    if not isinstance(row["extra"], str):
        row["extra"] = json.dumps(row["extra"], sort_keys=True, default=str)
    return pa.RecordBatch.from_arrays([pa.array([row[f.name]], f.type) for f in HEALTH], schema=HEALTH)


def health_from_batch(batch: pa.RecordBatch) -> dict[str, Any]:
    """The single row of a ``health`` batch as a dict; ``extra`` is parsed from JSON."""
    _check_schema(batch, "health")
    if batch.num_rows != 1:
        raise _bad(f"a health batch has exactly one row, got {batch.num_rows}")
    row: dict[str, Any] = {n: batch.column(n)[0].as_py() for n in HEALTH.names}
    try:
        row["extra"] = json.loads(row["extra"]) if row["extra"] else {}
    except json.JSONDecodeError as exc:
        raise _bad(f"health extra is not JSON: {exc}") from None
    return row


# ------------------------------------------------------------------------------------------------- thumbnail


@dataclass(frozen=True)
class Thumbnail:
    """A JPEG thumbnail of a full frame; ``width``/``height`` are of the full frame, ``scale`` thumb/full."""

    source_id: str
    seq: int
    t_capture_ns: int
    width: int
    height: int
    jpeg: bytes
    scale: float


def thumbnail_batch(
    jpeg: bytes, seq: int, t_capture_ns: int, source_id: str, width: int, height: int, scale: float
) -> pa.RecordBatch:
    """One ``thumbnail`` row (``jpeg``: encoded bytes; ``scale``: thumbnail size / frame size)."""
    return pa.RecordBatch.from_arrays(
        [
            pa.array([source_id], _S),
            pa.array([int(seq)], _I64),
            pa.array([int(t_capture_ns)], _I64),
            pa.array([int(width)], _I32),
            pa.array([int(height)], _I32),
            pa.array([bytes(jpeg)], _BIN),
            pa.array([float(scale)], _F64),
        ],
        schema=THUMBNAIL,
    )


def thumbnail_from_batch(batch: pa.RecordBatch) -> Thumbnail:
    """Decode a ``thumbnail`` batch (``jpeg`` copied to bytes)."""
    _check_schema(batch, "thumbnail")
    if batch.num_rows != 1:
        raise _bad(f"a thumbnail batch has exactly one row, got {batch.num_rows}")
    return Thumbnail(**{n: batch.column(n)[0].as_py() for n in THUMBNAIL.names})
