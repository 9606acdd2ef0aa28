"""Packed wire layouts: the same message in fewer Arrow fields, for pier links where every byte counts (issue 9).

A ``corners`` message has 26 fields, and an Arrow IPC stream describes each field twice: once in its schema and
once, with its buffers, in the record-batch header. For ten targets those headers (about 3 KB) weigh more than
the rows. The packed layout keeps the message self-describing (a whole Arrow IPC stream with its schema, its
``bridgecam.schema`` name and ``bridgecam.version``, DESIGN.md rule 6) and names itself with a third metadata key,
``bridgecam.layout = packed``:

- the float64 fields of a row (:data:`PACKED_VALUES`, in the schema's order) go into one fixed-size list
  ``values``;
- ``status_name`` is left out: it is the name of ``status`` (:class:`~bridgecam.schemas.types.TargetStatus`),
  and is rebuilt from it.

The codec packs on :func:`~bridgecam.schemas.codec.encode` and unpacks on decode, so every consumer, the store
and Parquet see the logical schema of :data:`~bridgecam.schemas.messages.SCHEMAS`; values round-trip bit for bit,
NaN included. Measured by ``bench/scale.py wire`` (10 targets, with the stamp): 506 → 330 bytes per target.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from bridgecam.schemas.errors import MessageError
from bridgecam.schemas.messages import CORNERS, SCHEMA_KEY, SCHEMA_VERSIONS, VERSION_KEY
from bridgecam.schemas.types import TargetStatus

LAYOUT_KEY = b"bridgecam.layout"
PACKED = b"packed"

_DERIVED = ("status_name",)  # rebuilt from ``status``
PACKED_VALUES: tuple[str, ...] = tuple(f.name for f in CORNERS if f.type == pa.float64())
"""The ``corners`` fields that travel in the packed ``values`` list, in this order."""
_KEPT = [f for f in CORNERS if f.type != pa.float64() and f.name not in _DERIVED]
_VALUES_TYPE = pa.list_(pa.float64(), len(PACKED_VALUES))

PACKED_CORNERS = pa.schema(
    [*_KEPT, pa.field("values", _VALUES_TYPE)],
    metadata={SCHEMA_KEY: b"corners", VERSION_KEY: SCHEMA_VERSIONS["corners"].encode(), LAYOUT_KEY: PACKED},
)

PACKED_SCHEMAS: dict[tuple[str, str], pa.Schema] = {("corners", SCHEMA_VERSIONS["corners"]): PACKED_CORNERS}
"""The packed layout of each (name, version) that has one."""

_STATUS_NAMES = {int(s): s.name for s in TargetStatus}


def is_packed(schema: pa.Schema) -> bool:
    """Whether ``schema`` names the packed layout (any other ``bridgecam.layout`` value is not a layout we know)."""
    return LAYOUT_KEY in (schema.metadata or {})


def pack(batch: pa.RecordBatch) -> pa.RecordBatch | None:
    """``batch`` in its packed layout, or None where there is none (another schema or version, or nulls, which
    the receiver must see to reject them)."""
    if not batch.schema.equals(CORNERS, check_metadata=True) or any(c.null_count for c in batch.columns):
        return None
    n = batch.num_rows
    values = np.empty((n, len(PACKED_VALUES)), dtype=np.float64)
    for k, name in enumerate(PACKED_VALUES):
        values[:, k] = batch.column(name).to_numpy(zero_copy_only=False)
    packed = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float64()), len(PACKED_VALUES))
    return pa.RecordBatch.from_arrays([*(batch.column(f.name) for f in _KEPT), packed], schema=PACKED_CORNERS)


def unpack(batch: pa.RecordBatch) -> pa.RecordBatch:
    """The logical ``corners`` batch of a packed one (already matched against :data:`PACKED_CORNERS`).

    Raises MessageError (``bad_content``) for a null inside ``values`` or a status code without a name.
    """
    column = batch.column("values")
    flat = column.flatten()
    if flat.null_count:
        raise MessageError("bad_content", f"corners.values has {flat.null_count} null(s)")
    values = flat.to_numpy(zero_copy_only=False).reshape(batch.num_rows, len(PACKED_VALUES))
    codes = batch.column("status").to_pylist()
    try:
        names = [_STATUS_NAMES[c] for c in codes]
    except KeyError as exc:
        raise MessageError("bad_content", f"unknown corners status code {exc.args[0]}") from None
    floats = {name: pa.array(np.ascontiguousarray(values[:, k]), pa.float64()) for k, name in enumerate(PACKED_VALUES)}
    cols = []
    for f in CORNERS:
        if f.name == "status_name":
            cols.append(pa.array(names, f.type))
        elif f.name in floats:
            cols.append(floats[f.name])
        else:
            cols.append(batch.column(f.name))
    return pa.RecordBatch.from_arrays(cols, schema=CORNERS)
