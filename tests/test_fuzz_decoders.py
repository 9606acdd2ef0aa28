"""Property-based fuzzing of every message decoder (issue 10, "bad input"): whatever bytes or values arrive —
truncated, oversized, another schema or version, NaN and infinities, negative sizes, sizes disagreeing with the
header, sequence numbers going backwards — decoding raises :class:`MessageError` or succeeds, never another
exception.

Examples per schema and strategy come from the hypothesis profile: ``dev`` (default, 100) or ``ci``
(``HYPOTHESIS_PROFILE=ci``: 10,000 per schema, for the nightly/CI job).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridgecam.schemas import messages as m
from bridgecam.schemas import wire
from bridgecam.schemas.codec import MessageError, decode, encode
from bridgecam.schemas.messages import Event, RoiCrop, RoiRequest
from bridgecam.schemas.types import (
    CameraMotion,
    Displacement,
    FrameObservations,
    TargetObservation,
    TargetStatus,
)

settings.register_profile(
    "dev", max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
settings.register_profile(
    "ci", max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))

pytestmark = pytest.mark.timeout(1800)


def _obs(seq: int) -> FrameObservations:
    t = TargetObservation(
        target_id="T1", status=TargetStatus.OK, corners_xy_px=np.ones((2, 2)), sigma_xy_px=np.full((2, 2), 0.01)
    )
    return FrameObservations(seq=seq, t_capture_ns=seq * 1000, targets={"T1": t})


def _disp(seq: int) -> Displacement:
    return Displacement(seq, seq, "T1", "U1", "measuring", "paper", 0.1, 0.2, 0.3, 0.4, np.nan, 0.0, 0.0, 0.5, 0.5, 0)


def _motion(seq: int) -> CameraMotion:
    n = len(CameraMotion.__dataclass_fields__)
    vals: list[Any] = [seq, seq, "U1", "paper"] + [0.0] * (n - 4)
    fields = list(CameraMotion.__dataclass_fields__.values())
    for i, f in enumerate(fields[4:], start=4):
        if "int" in str(f.type) and "float" not in str(f.type):
            vals[i] = 0
        elif "str" in str(f.type):
            vals[i] = ""
    return CameraMotion(*vals)


# schema name -> (build a valid batch for seq, the decoder the services call on a decoded batch)
SAMPLES: dict[str, tuple[Callable[[int], pa.RecordBatch], Callable[[pa.RecordBatch], Any]]] = {
    "frame": (lambda s: m.frame_batch(np.arange(80, dtype=np.uint8).reshape(8, 10), s, s, "cam0"), m.image_from_frame),
    "roi_frame": (
        lambda s: m.roi_batch([RoiCrop("r0", 2, 3, np.ones((4, 5), np.uint8))], s, s, "cam0", 100, 80),
        m.crops_from_roi,
    ),
    "roi_request": (lambda s: m.roi_request_batch([RoiRequest(s, "T1", 1, 2, 30, 40)]), m.roi_requests_from),
    "corners": (lambda s: m.corners_table(_obs(s), "b01", "cam0"), m.observations_from_table),
    "displacements": (lambda s: m.displacements_table([_disp(s)], "b01", "cam0"), m.displacements_from_table),
    "motion": (lambda s: m.motion_table([_motion(s)], "b01", "cam0"), m.motion_from_table),
    "events": (
        lambda s: m.events_table([Event("k", "s", "msg", "info", s, s)], "b01", "cam0", "x"),
        m.events_from_table,
    ),
    "thumbnail": (lambda s: m.thumbnail_batch(b"\xff\xd8jpeg", s, s, "cam0", 100, 80, 0.5), m.thumbnail_from_batch),
}


def _schema_names() -> list[str]:
    return [messages_name for messages_name in SAMPLES]


def _check(payload: bytes, name: str) -> None:
    """Decode as a service does: codec, then the schema's decoder. Only MessageError may come out."""
    try:
        dec = decode(payload, expected=name)
        SAMPLES[name][1](dec.batch)
    except MessageError:
        pass


def test_every_registered_schema_is_fuzzed() -> None:
    from bridgecam.schemas.keys import STREAM_SCHEMA

    assert set(STREAM_SCHEMA.values()) - {"health"} <= set(SAMPLES), set(STREAM_SCHEMA.values()) - set(SAMPLES)
    for name, (build, read) in SAMPLES.items():
        read(decode(encode(build(7)), expected=name).batch)  # the samples themselves are valid


@pytest.mark.parametrize("name", _schema_names())
@given(data=st.data())
def test_mutated_bytes_raise_only_message_error(name: str, data: st.DataObject) -> None:
    payload = bytearray(encode(SAMPLES[name][0](data.draw(st.integers(-(2**40), 2**40)))))
    op = data.draw(st.sampled_from(["truncate", "flip", "splice", "extend", "zero_run"]))
    if op == "truncate":
        payload = payload[: data.draw(st.integers(0, len(payload)))]
    elif op == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(payload) - 1))
            payload[i] = data.draw(st.integers(0, 255))
    elif op == "splice":
        i = data.draw(st.integers(0, len(payload)))
        payload[i:i] = data.draw(st.binary(max_size=64))
    elif op == "extend":
        payload += data.draw(st.binary(min_size=1, max_size=4096))
    else:
        i = data.draw(st.integers(0, len(payload) - 1))
        n = data.draw(st.integers(1, 64))
        payload[i : i + n] = bytes(min(n, len(payload) - i))
    _check(bytes(payload), name)


_VALUES = st.one_of(
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([-1, 0, 1, 2**31 - 1, -(2**31), 10**12]),
    st.text(max_size=20),
    st.binary(max_size=64),
)


@pytest.mark.parametrize("name", _schema_names())
@given(data=st.data())
def test_wrong_values_in_a_well_formed_message_raise_only_message_error(name: str, data: st.DataObject) -> None:
    """Column values replaced (NaN/inf, negative or disagreeing sizes, seq backwards, another type), schema
    name or version changed, rows duplicated or dropped: the Arrow stream is valid, its content may not be."""
    batch = SAMPLES[name][0](data.draw(st.integers(-(2**40), 2**40)))
    if name == "corners" and data.draw(st.booleans()):
        batch = wire.pack(batch) or batch  # the layout corners travel in (bridgecam.schemas.wire)
    cols = list(batch.columns)
    fields = list(batch.schema)
    for _ in range(data.draw(st.integers(1, 3))):
        k = data.draw(st.integers(0, len(cols) - 1))
        value = data.draw(_VALUES)
        try:
            arr = pa.array([value] * len(batch), type=fields[k].type)
        except (pa.ArrowException, OverflowError, TypeError, ValueError):
            arr = pa.array([value] * len(batch))  # another type: the schema no longer matches
            fields[k] = pa.field(fields[k].name, arr.type)
        cols[k] = arr
    meta = dict(batch.schema.metadata or {})
    change = data.draw(st.sampled_from(["none", "name", "version", "layout", "drop_meta"]))
    if change == "name":
        meta[b"bridgecam.schema"] = data.draw(st.sampled_from([b"displacements", b"corners", b"frame", b"nope", b""]))
    elif change == "version":
        meta[b"bridgecam.version"] = data.draw(st.sampled_from([b"0", b"2", b"-1", b"x", b""]))
    elif change == "layout":
        meta[wire.LAYOUT_KEY] = data.draw(st.sampled_from([wire.PACKED, b"x", b""]))
    elif change == "drop_meta":
        meta = {}
    schema = pa.schema(fields, metadata=meta)
    out = pa.RecordBatch.from_arrays(cols, schema=schema)
    rows = data.draw(st.sampled_from(["same", "none", "twice"]))
    if rows == "none":
        out = out.slice(0, 0)
    elif rows == "twice":
        out = pa.Table.from_batches([out, out]).combine_chunks().to_batches()[0]
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, out.schema) as w:
        w.write_batch(out)
    _check(sink.getvalue().to_pybytes(), name)
