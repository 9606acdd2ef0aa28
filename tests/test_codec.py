"""Message schemas, converters and the Arrow IPC codec (DESIGN.md rule 6)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from bridgecam.schemas import codec, wire
from bridgecam.schemas import messages as m
from bridgecam.schemas.codec import MessageError
from bridgecam.schemas.types import CameraMotion, Displacement, FrameObservations, TargetObservation, TargetStatus


def _observations() -> FrameObservations:
    ok = TargetObservation(
        target_id="T1",
        status=TargetStatus.OK,
        corners_xy_px=np.array([[100.125, 200.5], [301.0000001, 199.75]]),
        sigma_xy_px=np.array([[0.01, 0.02], [0.015, 0.025]]),
        contrast_dn=np.array([120.0, 118.5]),
        blur_px=np.array([0.8, 0.81]),
        residual_dn=np.array([1.5, np.nan]),
    )
    lost = TargetObservation(target_id="R1", status=TargetStatus.LOST)  # all NaN
    return FrameObservations(seq=42, t_capture_ns=1_700_000_000_123_456_789, targets={"T1": ok, "R1": lost})


def _displacements() -> list[Displacement]:
    return [
        Displacement(
            7, 1000, "T1", "U1", "measuring", "paper", 0.1, -0.2, 0.3, 0.4, float("nan"), 0.01, 0.02, 0.5, 0.51, 0
        ),
        Displacement(
            7, 1000, "R1", "U1", "reference", "paper", 1e-300, 2.5, np.nan, np.nan, np.nan, 1.0, 1.0, 0.49, 0.5, 5
        ),
    ]


def _motion() -> list[CameraMotion]:
    return [CameraMotion(7, 1000, "U1", "paper", 0.1, 0.2, np.nan, 0.01, 0.02, 0.03, 1.5, -1.5, 0.05, 30.0)]


def sample_batches() -> dict[str, pa.RecordBatch]:
    """One valid batch of every schema in SCHEMAS."""
    rng = np.random.default_rng(1)
    crops = [
        m.RoiCrop("T1", 10, 20, rng.integers(0, 4096, (8, 12), dtype=np.uint16)),
        m.RoiCrop("T2", 500, 30, rng.integers(0, 255, (5, 7), dtype=np.uint8)),
    ]
    out = {
        "frame": m.frame_batch(rng.integers(0, 255, (6, 9), dtype=np.uint8), 3, 99, "cam0"),
        "roi_frame": m.roi_batch(crops, 3, 99, "cam0", 640, 480),
        "roi_request": m.roi_request_batch([m.RoiRequest(4, "T1", 1, 2, 30, 40)]),
        "corners": m.corners_table(_observations(), "b01", "cam0", t_detect_ns=5),
        "displacements": m.displacements_table(_displacements(), "b01", "cam0", t_compute_ns=6),
        "motion": m.motion_table(_motion(), "b01", "cam0"),
        "events": m.events_table([("target_lost", "T1", "not found")], "b01", "cam0", "detect", seq=3),
        "health": m.health_batch({"service": "detect", "instance": "i0", "received": 5, "extra": {"a": 1}}),
        "thumbnail": m.thumbnail_batch(b"\xff\xd8jpeg\xff\xd9", 3, 99, "cam0", 640, 480, 0.25),
    }
    assert set(out) == set(m.SCHEMAS)
    return out


def _replace_metadata(batch: pa.RecordBatch, **meta: bytes) -> pa.RecordBatch:
    md = dict(batch.schema.metadata)
    md.update({k.replace("_", ".").encode(): v for k, v in meta.items()})
    return pa.RecordBatch.from_arrays(batch.columns, schema=batch.schema.with_metadata(md))


def _raw_stream(batch: pa.RecordBatch) -> bytes:
    """Serialise without the encoder's checks (to produce invalid messages)."""
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, batch.schema) as w:
        w.write_batch(batch)
    return sink.getvalue().to_pybytes()


# ----------------------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("name", sorted(m.SCHEMAS))
def test_every_schema_round_trips_with_its_metadata(name: str) -> None:
    batch = sample_batches()[name]
    payload = codec.encode(batch)
    dec = codec.decode(payload)
    assert dec.name == name and dec.version == m.SCHEMA_VERSIONS[name]
    assert dec.batch.schema.equals(m.SCHEMAS[name], check_metadata=True)
    assert dec.batch.serialize().equals(batch.serialize())  # bitwise (RecordBatch.equals has NaN != NaN)


def test_decode_accepts_memoryview_and_bytearray() -> None:
    payload = codec.encode(sample_batches()["corners"])
    assert codec.decode(memoryview(payload)).name == "corners"
    assert codec.decode(bytearray(payload)).name == "corners"


def test_corners_round_trip_is_exact_including_nan() -> None:
    obs = _observations()
    back = m.observations_from_table(codec.decode(codec.encode(m.corners_table(obs, "b01", "cam0"))).batch)
    assert back.seq == obs.seq and back.t_capture_ns == obs.t_capture_ns
    assert list(back.targets) == list(obs.targets)
    for tid, t in obs.targets.items():
        b = back.targets[tid]
        assert b.status == t.status and isinstance(b.status, TargetStatus)
        for attr in ("corners_xy_px", "sigma_xy_px", "contrast_dn", "blur_px", "residual_dn"):
            np.testing.assert_array_equal(getattr(b, attr), getattr(t, attr))  # NaN == NaN here, bitwise values
            assert getattr(b, attr).shape == getattr(t, attr).shape


def test_corners_status_name_column_matches_code() -> None:
    batch = m.corners_table(_observations(), "b01", "cam0")
    assert batch.column("status_name").to_pylist() == ["OK", "LOST"]


def test_displacements_and_motion_round_trip_exactly() -> None:
    d = _displacements()
    back = m.displacements_from_table(codec.decode(codec.encode(m.displacements_table(d, "b", "c"))).batch)
    assert len(back) == 2
    for a, b in zip(d, back, strict=True):
        for k, v in vars(a).items():
            w = getattr(b, k)
            assert (np.isnan(v) and np.isnan(w)) if isinstance(v, float) and np.isnan(v) else v == w, k
    mo = _motion()
    mback = m.motion_from_table(codec.decode(codec.encode(m.motion_table(mo, "b", "c"))).batch)
    assert mback[0].unit_id == "U1" and np.isnan(mback[0].delta_z_mm) and mback[0].tilt_estimate_deg == 30.0


def test_frame_decodes_to_a_read_only_zero_copy_view() -> None:
    img = np.random.default_rng(2).integers(0, 65535, (30, 40), dtype=np.uint16)
    payload = codec.encode(m.frame_batch(img, 1, 2, "cam0"))
    dec = codec.decode(payload)
    view = m.image_from_frame(dec.batch)
    np.testing.assert_array_equal(view, img)
    assert view.dtype == np.uint16 and not view.flags.writeable
    # the view points into the received payload buffer: no copy on decode
    buf = dec.batch.column("pixels").buffers()[2]
    assert buf.address <= view.__array_interface__["data"][0] < buf.address + buf.size
    with pytest.raises(ValueError):
        view[0, 0] = 1
    info = m.frame_info(dec.batch)
    assert (info.width, info.height, info.channels, info.dtype) == (40, 30, 1, "uint16")


def test_colour_frame_keeps_its_channels() -> None:
    img = np.random.default_rng(3).integers(0, 255, (4, 5, 3), dtype=np.uint8)
    view = m.image_from_frame(codec.decode(codec.encode(m.frame_batch(img, 1, 2, "c"))).batch)
    np.testing.assert_array_equal(view, img)


def test_frame_batch_rejects_float_images() -> None:
    with pytest.raises(ValueError, match="uint8 or uint16"):
        m.frame_batch(np.zeros((2, 2), np.float32), 1, 2, "c")


def test_roi_crops_round_trip_with_positions() -> None:
    batch = sample_batches()["roi_frame"]
    roi = m.roi_frame_from_batch(codec.decode(codec.encode(batch)).batch)
    assert (roi.seq, roi.frame_width, roi.frame_height, roi.source_id) == (3, 640, 480, "cam0")
    assert [(c.target_id, c.x0, c.y0, c.w, c.h) for c in roi.crops] == [("T1", 10, 20, 12, 8), ("T2", 500, 30, 7, 5)]
    assert roi.crops[0].pixels.dtype == np.uint16 and roi.crops[1].pixels.dtype == np.uint8
    assert not roi.crops[0].pixels.flags.writeable


def test_roi_requests_round_trip() -> None:
    reqs = [m.RoiRequest(4, "T1", 1, 2, 30, 40), m.RoiRequest(4, "T2", 0, 0, 8, 8)]
    assert m.roi_requests_from(codec.decode(codec.encode(m.roi_request_batch(reqs))).batch) == reqs


def test_events_health_thumbnail_round_trip() -> None:
    b = sample_batches()
    ev = m.events_from_table(codec.decode(codec.encode(b["events"])).batch)
    assert ev[0].kind == "target_lost" and ev[0].seq == 3 and ev[0].severity == "info" and ev[0].t_ns > 0
    h = m.health_from_batch(codec.decode(codec.encode(b["health"])).batch)
    assert h["received"] == 5 and h["gaps"] == 0 and h["extra"] == {"a": 1} and np.isnan(h["latency_p50_ms"])
    th = m.thumbnail_from_batch(codec.decode(codec.encode(b["thumbnail"])).batch)
    assert th.jpeg.startswith(b"\xff\xd8") and th.scale == 0.25


def test_events_reject_unknown_severity() -> None:
    with pytest.raises(ValueError, match="severity"):
        m.events_table([m.Event("x", "y", "z", severity="panic")], "b", "c", "s")


def test_health_rejects_unknown_fields() -> None:
    with pytest.raises(ValueError, match="unknown health fields"):
        m.health_batch({"recieved": 1})


# ------------------------------------------------------------------------------------------------ rejections


def _rejected(payload: bytes | bytearray | memoryview) -> MessageError:
    try:
        codec.decode(payload)
    except MessageError as exc:
        return exc
    except Exception as exc:
        pytest.fail(f"decode raised {type(exc).__name__}: {exc}, not MessageError")
    pytest.fail("decode accepted an invalid payload")


def test_wrong_version_is_rejected() -> None:
    batch = _replace_metadata(sample_batches()["corners"], bridgecam_version=b"99")
    assert _rejected(_raw_stream(batch)).kind == "wrong_version"
    with pytest.raises(MessageError):
        codec.encode(batch)


def test_unknown_schema_name_and_missing_metadata_are_rejected() -> None:
    batch = _replace_metadata(sample_batches()["corners"], bridgecam_schema=b"cornerz")
    assert _rejected(_raw_stream(batch)).kind == "unknown_schema"
    plain = pa.RecordBatch.from_pydict({"a": [1]})
    assert _rejected(_raw_stream(plain)).kind == "unknown_schema"


def test_schema_mismatch_is_rejected() -> None:
    good = sample_batches()["displacements"]
    # same name/version metadata, one column with another type
    cols = list(good.columns)
    idx = good.schema.get_field_index("flags")
    cols[idx] = pa.array([0.0] * good.num_rows, pa.float64())
    fields = list(good.schema)
    fields[idx] = pa.field("flags", pa.float64())
    bad = pa.RecordBatch.from_arrays(cols, schema=pa.schema(fields, metadata=good.schema.metadata))
    assert _rejected(_raw_stream(bad)).kind == "schema_mismatch"
    # a missing column
    dropped = good.drop_columns(["dz_mm"])
    assert _rejected(_raw_stream(dropped)).kind == "schema_mismatch"


def test_nulls_are_rejected_as_bad_content() -> None:
    good = sample_batches()["motion"]
    cols = list(good.columns)
    cols[good.schema.get_field_index("unit_id")] = pa.array([None], pa.string())
    bad = pa.RecordBatch.from_arrays(cols, schema=good.schema)
    assert _rejected(_raw_stream(bad)).kind == "bad_content"


def test_stream_without_batch_and_with_two_batches_are_rejected() -> None:
    good = sample_batches()["events"]
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, good.schema):
        pass
    assert _rejected(sink.getvalue().to_pybytes()).kind == "empty"
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, good.schema) as w:
        w.write_batch(good)
        w.write_batch(good)
    assert _rejected(sink.getvalue().to_pybytes()).kind == "bad_content"


def test_expected_schema_filter() -> None:
    payload = codec.encode(sample_batches()["corners"])
    assert codec.decode(payload, expected={"corners", "events"}).name == "corners"
    with pytest.raises(MessageError) as info:
        codec.decode(payload, expected="frame")
    assert info.value.kind == "unexpected_schema"


@pytest.mark.parametrize("name", sorted(m.SCHEMAS))
def test_every_truncation_is_rejected(name: str) -> None:
    payload = codec.encode(sample_batches()[name])
    for cut in range(0, len(payload), 37):
        _rejected(payload[:cut])
    _rejected(payload[:-1])


def test_tiny_payloads_are_rejected() -> None:
    payload = codec.encode(sample_batches()["events"])
    for n in range(17):
        _rejected(payload[:n])
        _rejected(b"\xff" * n)
        _rejected(b"\x00" * n)


def test_random_bytes_are_rejected() -> None:
    for seed in range(300):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(0, 3000))
        payload = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        if seed % 3 == 0 and n >= 8:  # random body framed like a stream: reaches the IPC parser
            payload = b"\xff\xff\xff\xff" + payload[4:-8] + b"\xff\xff\xff\xff\x00\x00\x00\x00"
        _rejected(payload)


_CONVERTERS = {
    "frame": m.image_from_frame,
    "roi_frame": m.roi_frame_from_batch,
    "roi_request": m.roi_requests_from,
    "corners": m.observations_from_table,
    "displacements": m.displacements_from_table,
    "motion": m.motion_from_table,
    "events": m.events_from_table,
    "health": m.health_from_batch,
    "thumbnail": m.thumbnail_from_batch,
}


@pytest.mark.parametrize("name", sorted(m.SCHEMAS))
def test_bit_flips_never_raise_anything_but_message_error(name: str) -> None:
    """A corrupted message is rejected with MessageError by decode or by its converter, or still reads."""
    payload = codec.encode(sample_batches()[name])
    rng = np.random.default_rng(7)
    for _ in range(150):
        b = bytearray(payload)
        for pos in rng.integers(0, len(b), int(rng.integers(1, 4))):
            b[pos] ^= 1 << int(rng.integers(0, 8))
        try:
            dec = codec.decode(bytes(b))
            _CONVERTERS[dec.name](dec.batch)  # a flip inside a value can survive: it must still convert
        except MessageError:
            pass


def test_frame_with_wrong_pixel_count_is_bad_content() -> None:
    good = m.frame_batch(np.zeros((4, 4), np.uint8), 1, 2, "c")
    cols = list(good.columns)
    cols[good.schema.get_field_index("width")] = pa.array([5], pa.int32())
    bad = pa.RecordBatch.from_arrays(cols, schema=good.schema)
    dec = codec.decode(_raw_stream(bad))
    with pytest.raises(MessageError) as info:
        m.image_from_frame(dec.batch)
    assert info.value.kind == "bad_content"


def test_converters_reject_batches_of_another_schema() -> None:
    with pytest.raises(MessageError) as info:
        m.observations_from_table(sample_batches()["displacements"])
    assert info.value.kind == "unexpected_schema"


def test_message_error_kind_is_checked() -> None:
    with pytest.raises(ValueError):
        MessageError("whatever", "x")


# ------------------------------------------------------------------------------------- versions (per schema)


def _as_version_1(batch: pa.RecordBatch, name: str) -> pa.RecordBatch:
    """What an older producer sends: the version-1 fields only, under the version-1 schema."""
    old = m.LEGACY_SCHEMAS[(name, "1")]
    return pa.RecordBatch.from_arrays([batch.column(f.name) for f in old], schema=old)


def test_events_of_an_older_producer_decode_with_empty_alarm_fields() -> None:
    new = m.events_table([m.Event("alarm_cleared", "M1", "rate 1.00 mm/s back below limit", t_ns=5)], "b", "c", "s")
    payload = codec.encode(_as_version_1(new, "events"))
    dec = codec.decode(payload)
    assert (dec.name, dec.version) == ("events", "1")
    assert dec.batch.schema.equals(m.EVENTS, check_metadata=True)
    (ev,) = m.events_from_table(dec.batch)
    assert (ev.kind, ev.subject, ev.alarm, ev.alarm_kind, ev.alarm_unit) == ("alarm_cleared", "M1", "", "", "")
    assert np.isnan(ev.alarm_threshold)


def test_alarm_fields_round_trip_in_version_2() -> None:
    ev = m.Event("alarm_rate", "M1", "rate 12 mm/s", "alarm", 7, 9, "raised", "rate", 10.0, "mm/s")
    dec = codec.decode(codec.encode(m.events_table([ev], "b", "c", "compensate")))
    assert dec.version == m.SCHEMA_VERSIONS["events"] == "2"
    assert m.events_from_table(dec.batch) == [ev]
    with pytest.raises(ValueError, match="alarm must be one of"):
        m.events_table([m.Event("x", "M1", "", alarm="maybe")], "b", "c", "s")


def test_corners_of_an_older_producer_decode_with_nan_edge_angles() -> None:
    obs = _observations()
    dec = codec.decode(codec.encode(_as_version_1(m.corners_table(obs, "b", "c", t_detect_ns=1), "corners")))
    assert dec.version == "1"
    back = m.observations_from_table(dec.batch)
    for tid, t in obs.targets.items():
        np.testing.assert_array_equal(back.targets[tid].corners_xy_px, t.corners_xy_px)
        assert np.all(np.isnan(back.targets[tid].angles_rad))


def test_edge_angles_round_trip_exactly() -> None:
    obs = _observations()
    obs.targets["T1"].angles_rad[:] = [[0.01, -1.55], [0.02, -1.56]]
    back = m.observations_from_table(codec.decode(codec.encode(m.corners_table(obs, "b", "c"))).batch)
    np.testing.assert_array_equal(back.targets["T1"].angles_rad, obs.targets["T1"].angles_rad)


def test_upgrade_rejects_a_batch_missing_an_original_field() -> None:
    old = m.LEGACY_SCHEMAS[("events", "1")]
    batch = m.events_table([m.Event("k", "s", "m", t_ns=1)], "b", "c", "svc").drop_columns(["message"])
    with pytest.raises(ValueError, match="lacks field 'message'"):
        m.upgrade(batch, "events")
    assert "message" in old.names


def test_upgrade_fills_the_new_fields_of_older_rows_read_together_with_newer_ones() -> None:
    new = m.events_table([m.Event("k", "s", "m", t_ns=1, alarm="raised", alarm_kind="rate")], "b", "c", "svc")
    old = _as_version_1(m.events_table([m.Event("k", "s", "m", t_ns=2)], "b", "c", "svc"), "events")
    both = pa.concat_tables(
        [pa.Table.from_batches([new]), pa.Table.from_batches([old])], promote_options="permissive"
    ).combine_chunks()
    up = m.upgrade(both.to_batches()[0], "events")
    assert up.column("alarm").to_pylist() == ["raised", ""]
    assert up.column("alarm_threshold").null_count == 0
    assert codec.decode(codec.encode(up)).batch.num_rows == 2


# ------------------------------------------------------------------------------------------- packed layout


def _ten_targets() -> FrameObservations:
    rng = np.random.default_rng(3)
    targets = {}
    for i in range(10):
        tid = f"T{i + 1:02d}"
        targets[tid] = TargetObservation(
            target_id=tid,
            status=TargetStatus.OK if i else TargetStatus.LOST,
            corners_xy_px=rng.uniform(0, 4096, (2, 2)),
            sigma_xy_px=rng.uniform(0.001, 0.01, (2, 2)),
            contrast_dn=rng.uniform(40, 200, 2),
            blur_px=rng.uniform(0.5, 2.5, 2),
            residual_dn=rng.uniform(0.5, 3, 2),
            angles_rad=rng.uniform(-3.1, 3.1, (2, 2)),
        )
    return FrameObservations(seq=2**40 + 7, t_capture_ns=1_766_390_000_123_456_789, targets=targets)


def test_corners_travel_packed_and_decode_to_the_logical_schema_bit_for_bit() -> None:
    batch = m.corners_table(_ten_targets(), "b01", "cam0", t_detect_ns=11)
    payload = codec.encode(batch)
    on_wire = pa.ipc.open_stream(pa.py_buffer(payload)).read_all()  # what an independent reader sees
    assert on_wire.schema.metadata[wire.LAYOUT_KEY] == wire.PACKED
    assert on_wire.schema.metadata[m.SCHEMA_KEY] == b"corners"
    assert "values" in on_wire.schema.names and "status_name" not in on_wire.schema.names
    dec = codec.decode(payload)
    assert dec.name == "corners" and dec.version == m.SCHEMA_VERSIONS["corners"]
    assert dec.batch.schema.equals(m.CORNERS, check_metadata=True)
    assert dec.batch.serialize().equals(batch.serialize())  # bitwise, NaN included, status_name rebuilt
    assert len(payload) < len(_raw_stream(batch))


def test_a_ten_target_corners_message_is_under_400_bytes_per_target() -> None:
    """Issue 9: pier-side detect sends corner observations, <= 400 B per target per frame with 10 targets."""
    payload = codec.encode(m.corners_table(_ten_targets(), "b01", "cam0"))
    assert len(payload) / 10 <= 400, len(payload)


def test_the_unpacked_layout_still_decodes() -> None:
    """A producer that sends the logical layout (an older build) is read the same."""
    batch = m.corners_table(_observations(), "b01", "cam0", t_detect_ns=5)
    dec = codec.decode(_raw_stream(batch))
    assert dec.batch.serialize().equals(batch.serialize())


def test_a_packed_message_with_a_null_value_or_an_unknown_status_is_bad_content() -> None:
    packed = wire.pack(m.corners_table(_observations(), "b01", "cam0", t_detect_ns=5))
    assert packed is not None
    values = packed.column("values")
    flat = values.flatten().to_pylist()
    flat[3] = None
    with_null = pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float64()), len(wire.PACKED_VALUES))
    cols = list(packed.columns)
    cols[packed.schema.get_field_index("values")] = with_null
    assert _rejected(_raw_stream(pa.RecordBatch.from_arrays(cols, schema=packed.schema))).kind == "bad_content"
    cols = list(packed.columns)
    cols[packed.schema.get_field_index("status")] = pa.array([0, 99], pa.int8())
    assert _rejected(_raw_stream(pa.RecordBatch.from_arrays(cols, schema=packed.schema))).kind == "bad_content"


def test_an_unknown_layout_or_a_packed_old_version_is_rejected() -> None:
    packed = wire.pack(m.corners_table(_observations(), "b01", "cam0", t_detect_ns=5))
    assert packed is not None
    assert _rejected(_raw_stream(_replace_metadata(packed, bridgecam_layout=b"zipped"))).kind == "schema_mismatch"
    assert _rejected(_raw_stream(_replace_metadata(packed, bridgecam_version=b"1"))).kind == "schema_mismatch"
    logical = m.corners_table(_observations(), "b01", "cam0", t_detect_ns=5)
    assert _rejected(_raw_stream(_replace_metadata(logical, bridgecam_layout=b"packed"))).kind == "schema_mismatch"


def test_only_a_valid_current_corners_batch_is_packed() -> None:
    assert wire.pack(sample_batches()["displacements"]) is None
    old = _as_version_1(m.corners_table(_observations(), "b", "c", t_detect_ns=1), "corners")
    assert wire.pack(old) is None
    good = m.corners_table(_observations(), "b", "c", t_detect_ns=1)
    cols = list(good.columns)
    cols[good.schema.get_field_index("c0_x_px")] = pa.array([None, 1.0], pa.float64())
    with_null = pa.RecordBatch.from_arrays(cols, schema=good.schema)
    assert wire.pack(with_null) is None
    assert _rejected(codec.encode(with_null)).kind == "bad_content"  # sent as it is, so the receiver rejects it
