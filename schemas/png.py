"""A minimal PNG codec for the small per-target crops the store keeps (lossless, numpy + zlib only).

Writes greyscale or RGB, 8 or 16 bits, every row with PNG filter type 2 ("Up", which suits smooth crops), and
reads back exactly what it writes (filter types 0 and 2, no interlace); any other PNG is rejected with
ValueError, never misread. The files are ordinary PNGs: any image tool opens them.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["decode_png", "encode_png"]

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOUR_TYPES = {1: 0, 3: 2}  # channels -> PNG colour type (grey, RGB)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(image: NDArray[Any], level: int = 6) -> bytes:
    """``image`` (H, W) or (H, W, 3), uint8 or uint16, as PNG bytes (lossless)."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in _COLOUR_TYPES or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"PNG crops are (H, W) or (H, W, 3), got shape {np.asarray(image).shape}")
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"PNG crops are uint8 or uint16, got {img.dtype}")
    h, w, c = img.shape
    rows = np.ascontiguousarray(img, dtype=">u2" if img.dtype == np.uint16 else np.uint8).view(np.uint8)
    rows = rows.reshape(h, -1)
    up = rows.copy()
    up[1:] -= rows[:-1]  # filter "Up": each byte minus the one above (mod 256)
    raw = np.concatenate([np.full((h, 1), 2, np.uint8), up], axis=1).tobytes()
    ihdr = struct.pack(">IIBBBBB", w, h, 8 * img.dtype.itemsize, _COLOUR_TYPES[c], 0, 0, 0)
    return _SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(raw, level)) + _chunk(b"IEND", b"")


def decode_png(data: bytes) -> NDArray[Any]:
    """The image of PNG bytes written by :func:`encode_png`: (H, W) or (H, W, 3), uint8 or uint16.

    Raises ValueError for anything else (another filter, interlacing, palette, a truncated or corrupt file).
    """
    buf = bytes(data)
    if not buf.startswith(_SIGNATURE):
        raise ValueError("not a PNG (bad signature)")
    pos, ihdr, idat = len(_SIGNATURE), b"", []
    while pos + 8 <= len(buf):
        (n,), kind = struct.unpack(">I", buf[pos : pos + 4]), buf[pos + 4 : pos + 8]
        body = buf[pos + 8 : pos + 8 + n]
        if len(body) != n or len(buf) < pos + 12 + n:
            raise ValueError("truncated PNG chunk")
        if struct.unpack(">I", buf[pos + 8 + n : pos + 12 + n])[0] != zlib.crc32(kind + body) & 0xFFFFFFFF:
            raise ValueError(f"PNG chunk {kind!r} fails its CRC")
        if kind == b"IHDR":
            ihdr = body
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + n
    if len(ihdr) != 13 or not idat:
        raise ValueError("PNG without IHDR or IDAT")
    w, h, depth, colour, comp, flt, interlace = struct.unpack(">IIBBBBB", ihdr)
    channels = {v: k for k, v in _COLOUR_TYPES.items()}.get(colour)
    if channels is None or depth not in (8, 16) or comp or flt or interlace:
        raise ValueError(f"unsupported PNG (depth {depth}, colour type {colour}, interlace {interlace})")
    stride = w * channels * depth // 8
    try:
        raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8)
    except zlib.error as exc:
        raise ValueError(f"corrupt PNG data: {exc}") from None
    if raw.size != h * (stride + 1):
        raise ValueError(f"PNG data has {raw.size} bytes, expected {h * (stride + 1)}")
    rows = raw.reshape(h, stride + 1)
    kinds = rows[:, 0]
    if np.any((kinds != 0) & (kinds != 2)):
        raise ValueError("PNG rows use a filter other than None or Up")
    out = rows[:, 1:].copy()
    for y in range(1, h):  # undo "Up" row by row (None rows stand as they are)
        if kinds[y] == 2:
            out[y] += out[y - 1]
    dtype = np.dtype(">u2") if depth == 16 else np.dtype(np.uint8)
    img = out.reshape(-1).view(dtype).reshape(h, w, channels).astype(dtype.newbyteorder("="))
    return img[..., 0] if channels == 1 else img
