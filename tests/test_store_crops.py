"""The store keeps per-target crops for replay: decimated per target, lossless PNG, search regions left out;
the PNG codec reads back exactly what it wrote and rejects anything else; the view draws both fitted edges
through each corner on a crop."""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

from bridgecam.schemas import messages
from bridgecam.schemas.png import decode_png, encode_png
from bridgecam.schemas.types import FrameObservations, TargetObservation, TargetStatus
from bridgecam.store.crops import CropKeeper
from bridgecam.view.crops import Crop, overlay


@pytest.mark.parametrize(
    "img",
    [
        np.random.default_rng(0).integers(0, 256, (7, 11), dtype=np.uint8),
        np.random.default_rng(1).integers(0, 65536, (5, 3), dtype=np.uint16),
        np.random.default_rng(2).integers(0, 256, (4, 6, 3), dtype=np.uint8),
        np.zeros((1, 1), np.uint8),
    ],
)
def test_png_round_trip_is_exact(img: np.ndarray) -> None:
    data = encode_png(img)
    assert data.startswith(b"\x89PNG\r\n\x1a\n")
    back = decode_png(data)
    assert back.dtype == img.dtype and back.shape == img.shape
    np.testing.assert_array_equal(back, img)


def test_png_decoder_rejects_what_it_did_not_write() -> None:
    good = encode_png(np.arange(12, dtype=np.uint8).reshape(3, 4))
    with pytest.raises(ValueError, match="signature"):
        decode_png(b"GIF89a" + good[6:])
    with pytest.raises(ValueError):
        decode_png(good[:-20])  # truncated
    bad_crc = bytearray(good)
    bad_crc[40] ^= 0xFF
    with pytest.raises(ValueError):
        decode_png(bytes(bad_crc))
    # a valid PNG using the Sub filter (type 1), which this codec does not write
    raw = b"".join(b"\x01" + bytes([1, 1, 1, 1]) for _ in range(3))
    ihdr = (4).to_bytes(4, "big") + (3).to_bytes(4, "big") + bytes([8, 0, 0, 0, 0])

    def chunk(kind: bytes, body: bytes) -> bytes:
        return len(body).to_bytes(4, "big") + kind + body + (zlib.crc32(kind + body) & 0xFFFFFFFF).to_bytes(4, "big")

    sub = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
    with pytest.raises(ValueError, match="filter"):
        decode_png(sub)
    with pytest.raises(ValueError):
        encode_png(np.zeros((2, 2), np.float32))


def _corners(seq: int, t_ns: int, where: dict[str, tuple[float, float]]) -> object:
    obs = FrameObservations(seq, t_ns, {
        tid: TargetObservation(tid, TargetStatus.OK, np.array([[x, y], [x + 60.0, y]])) for tid, (x, y) in where.items()
    })  # fmt: skip
    return messages.corners_table(obs, "b01", "cam0")


def test_crop_keeper_keeps_a_few_per_second_per_target_losslessly_from_capture_regions() -> None:
    """Capture sends merged regions named r0, r1, ...: each known target is cut out of the region that holds it,
    a few times a second, losslessly; a region with no known target in it (a search region) is never kept."""
    keeper = CropKeeper(rate_hz=2.0)
    where = {"M1": (140.0, 120.0), "M2": (1040.0, 130.0)}  # 60 px apart: R = min(24, 27, 24) = 24, margin 8
    kept: dict[str, list[int]] = {}
    for seq in range(60):  # 2 s at 30 fps
        t = 1_000_000_000 + seq * 33_333_333
        rng = np.random.default_rng(seq)
        regions = [(60, 40, 300, 200), (950, 60, 250, 160), (2000, 1000, 900, 600)]
        crops = [
            messages.RoiCrop(f"r{k}", x0, y0, rng.integers(0, 4096, (h, w), dtype=np.uint16))
            for k, (x0, y0, w, h) in enumerate(regions)
        ]
        if seq == 0:  # no corners yet: nothing is known to cut
            assert keeper.take(messages.roi_batch(crops, seq, t, "cap", 4096, 2160), "b01", "cam0") is None
        keeper.on_corners(_corners(seq, t, where))
        out = keeper.take(messages.roi_batch(crops, seq, t, "cap", 4096, 2160), "b01", "cam0")
        if out is None:
            continue
        assert out.schema.equals(messages.TARGET_CROP, check_metadata=True)
        for row in out.to_pylist():
            kept.setdefault(row["target_id"], []).append(row["seq"])
            x, y = where[row["target_id"]]
            # the two corner windows plus the margin: 24 + 8 px around both corners
            assert (row["x0"], row["y0"]) == (round(x) - 32, round(y) - 32)
            assert (row["w"], row["h"], row["dtype"]) == (60 + 65, 65, "uint16")
            src = next(c for c in crops if c.x0 <= row["x0"] < c.x0 + c.w and c.y0 <= row["y0"] < c.y0 + c.h)
            expect = src.pixels[
                row["y0"] - src.y0 : row["y0"] - src.y0 + 65, row["x0"] - src.x0 : row["x0"] - src.x0 + 125
            ]
            np.testing.assert_array_equal(decode_png(row["png"]), expect)
    # 2 Hz of capture time per target: frame 15 is 499,999,995 ns after frame 0, frame 16 the first due
    assert kept == {"M1": [0, 16, 32, 48], "M2": [0, 16, 32, 48]}
    assert keeper.kept == 8
    with pytest.raises(ValueError):
        CropKeeper(rate_hz=0)


def test_overlay_draws_both_fitted_edges_through_each_corner_across_its_window() -> None:
    crop = Crop(0, 0, "M1", 100, 200, np.zeros((80, 160), np.uint8))
    corners = np.array([[130.0, 240.0], [230.0, 241.0]])  # 100 px apart: R = 24, windows of 49 px
    angles = np.array([[0.01, -math.pi / 2 + 0.02], [0.01, -math.pi / 2 + 0.03]])
    ov = overlay(crop, corners, angles_rad=angles)
    assert ov is not None and ov.fitted_edges and ov.edges_xy.shape == (4, 2, 2)
    for k in (0, 1):
        p = corners[k] - [100, 200] + 0.5
        lo, hi = ov.window_mins_xy[k], ov.window_mins_xy[k] + ov.window_size_px
        for j in (0, 1):
            a, b = ov.edges_xy[2 * k + j]
            d = b - a
            assert math.atan2(d[1], d[0]) % math.pi == pytest.approx(angles[k, j] % math.pi)
            assert abs(d[0] * (p - a)[1] - d[1] * (p - a)[0]) / np.hypot(*d) < 1e-9  # through the corner
            assert np.all(a >= lo - 1e-9) and np.all(b <= hi + 1e-9) or np.all(b >= lo - 1e-9)
            # the segment ends on the window's border
            for q in (a, b):
                assert min(abs(q - lo).min(), abs(q - hi).min()) < 1e-9
    # without angles (a corners message of version 1): the one line through both corners, across the crop
    plain = overlay(crop, corners)
    assert plain is not None and not plain.fitted_edges and plain.edges_xy.shape == (1, 2, 2)
    assert plain.edges_xy[0][:, 0].tolist() == [0.0, 160.0]


def test_live_view_cuts_each_target_out_of_capture_regions_named_r0_r1() -> None:
    from bridgecam.view.crops import CropMatcher

    m = CropMatcher(rate_hz=4.0, margin_px=8)
    img = np.random.default_rng(0).integers(0, 255, (400, 1400), dtype=np.uint8)
    regions = [(60, 40, 300, 200), (950, 60, 250, 160)]
    rois = [(f"r{k}", x0, y0, img[y0 : y0 + h, x0 : x0 + w]) for k, (x0, y0, w, h) in enumerate(regions)]
    corners = {"M1": np.array([[140.0, 120.0], [200.0, 120.0]]), "M2": np.array([[1040.0, 130.0], [1100.0, 130.0]])}
    assert m.on_rois(0, 0, (400, 1400), rois) == 0  # nothing known yet
    m.on_corners(0, corners, {"M1": "ok", "M2": "ok"})
    assert m.on_rois(1, 10, (400, 1400), rois) == 2
    out = {c.target_id: (c, xy) for c, xy, _ in m.on_corners(1, corners, {"M1": "ok", "M2": "ok"})}
    assert set(out) == {"M1", "M2"}
    for tid, (crop, xy) in out.items():
        assert (crop.x0, crop.y0) == (round(corners[tid][0, 0]) - 32, round(corners[tid][0, 1]) - 32)
        np.testing.assert_array_equal(crop.pixels, img[crop.y0 : crop.y0 + 65, crop.x0 : crop.x0 + 125])
        np.testing.assert_array_equal(xy, corners[tid])
