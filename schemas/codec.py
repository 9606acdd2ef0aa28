"""Wire codec: one message = one Arrow IPC *stream* (schema, one record batch, end-of-stream marker).

DESIGN.md rule 6: messages are self-describing — the schema travels with each message and names itself
with the ``bridgecam.schema`` / ``bridgecam.version`` metadata of :mod:`bridgecam.schemas.messages`.
Decoding is zero-copy: ``pa.ipc.open_stream(pa.py_buffer(payload))`` gives arrays whose buffers lie inside
``payload``.

A message that has a packed layout (:mod:`bridgecam.schemas.wire`: ``corners``) is sent in it and unpacked on
decode, so a receiver always gets the logical schema.

Every way a payload can be wrong ends in :class:`MessageError` with a ``kind`` a service can count, never in
another exception type.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import pyarrow as pa

from bridgecam.schemas.errors import MESSAGE_ERROR_KINDS, MessageError
from bridgecam.schemas.messages import LEGACY_SCHEMAS, SCHEMA_KEY, SCHEMA_VERSIONS, SCHEMAS, VERSION_KEY, upgrade
from bridgecam.schemas.wire import LAYOUT_KEY, PACKED, PACKED_SCHEMAS, is_packed, pack, unpack

__all__ = ["ENCODING", "MESSAGE_ERROR_KINDS", "Decoded", "MessageError", "decode", "encode"]

ENCODING = "application/vnd.apache.arrow.stream"
"""Media type of every bus payload (the schema name goes into the Zenoh encoding's schema suffix)."""

_CONTINUATION = b"\xff\xff\xff\xff"
_EOS = b"\xff\xff\xff\xff\x00\x00\x00\x00"


@dataclass(frozen=True)
class Decoded:
    """A decoded message: schema ``name``, the ``version`` it was sent in and the record ``batch`` (views into the
    payload), always in the current schema of ``name`` (an older version is upgraded: messages.upgrade)."""

    name: str
    version: str
    batch: pa.RecordBatch


def _identify(schema: pa.Schema) -> tuple[str, str]:
    meta = schema.metadata or {}
    raw_name, raw_version = meta.get(SCHEMA_KEY), meta.get(VERSION_KEY)
    if raw_name is None:
        raise MessageError("unknown_schema", "schema metadata has no bridgecam.schema key")
    name = raw_name.decode("utf-8", "replace")
    if name not in SCHEMAS:
        raise MessageError("unknown_schema", f"unknown schema {name[:64]!r}")
    version = raw_version.decode("utf-8", "replace") if raw_version is not None else ""
    if is_packed(schema):
        if meta[LAYOUT_KEY] != PACKED or (name, version) not in PACKED_SCHEMAS:
            layout = meta[LAYOUT_KEY].decode("utf-8", "replace")[:16]
            raise MessageError("schema_mismatch", f"{name} version {version[:16]!r} has no layout {layout!r}")
        registered = PACKED_SCHEMAS[(name, version)]
    elif version == SCHEMA_VERSIONS[name]:
        registered = SCHEMAS[name]
    elif (name, version) in LEGACY_SCHEMAS:
        registered = LEGACY_SCHEMAS[(name, version)]
    else:
        readable = sorted([SCHEMA_VERSIONS[name], *(v for n, v in LEGACY_SCHEMAS if n == name)])
        raise MessageError("wrong_version", f"{name} version {version[:16]!r}, this build reads {readable}")
    if not schema.equals(registered, check_metadata=False):
        expected = ", ".join(f"{f.name}:{f.type}" for f in registered)
        got = ", ".join(f"{f.name}:{f.type}" for f in schema)
        raise MessageError("schema_mismatch", f"{name} fields [{got}] != registered [{expected}]")
    return name, version


def encode(batch: pa.RecordBatch) -> bytes:
    """Serialise one message batch to an Arrow IPC stream.

    Raises MessageError (``unknown_schema``/``wrong_version``/``schema_mismatch``) if the batch is not a
    registered message, so nothing unreadable is ever published. A batch of an older version that this build
    still reads is sent as it is (a test stands in for an older producer that way); a message with a packed
    layout is sent packed.
    """
    _identify(batch.schema)
    batch = pack(batch) or batch
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, batch.schema) as writer:
        writer.write_batch(batch)
    return sink.getvalue().to_pybytes()


def decode(payload: bytes | bytearray | memoryview, expected: str | Collection[str] | None = None) -> Decoded:
    """Parse and validate one message.

    Parameters
    ----------
    payload : bytes, bytearray or memoryview
        The received bytes; the returned batch references them (keep them alive, do not mutate them).
    expected : str or collection of str, optional
        Schema names accepted here; any other valid message raises ``unexpected_schema``.

    Returns
    -------
    Decoded

    Raises
    ------
    MessageError
        For every invalid payload (see :data:`MESSAGE_ERROR_KINDS`).
    """
    try:
        buf = pa.py_buffer(payload)
    except TypeError as exc:
        raise MessageError("not_arrow", f"payload is not a bytes-like object: {exc}") from None
    if buf.size == 0:
        raise MessageError("empty", "empty payload")
    if buf.size < len(_CONTINUATION) or buf.slice(0, len(_CONTINUATION)).to_pybytes() != _CONTINUATION:
        raise MessageError("not_arrow", "payload does not start with an Arrow IPC continuation marker")
    if buf.size < len(_EOS) or buf.slice(buf.size - len(_EOS)).to_pybytes() != _EOS:
        raise MessageError("truncated", f"payload of {buf.size} B does not end with the end-of-stream marker")
    try:
        return _decode_stream(buf, expected)
    except MessageError:
        raise
    except Exception as exc:
        raise MessageError("corrupt", f"unreadable stream: {type(exc).__name__}: {exc}") from None


def _decode_stream(buf: pa.Buffer, expected: str | Collection[str] | None) -> Decoded:
    try:
        reader = pa.ipc.open_stream(buf)
    except Exception as exc:
        raise MessageError("corrupt", f"unreadable schema message: {exc}") from None
    name, version = _identify(reader.schema)
    if expected is not None:
        allowed = {expected} if isinstance(expected, str) else set(expected)
        if name not in allowed:
            raise MessageError("unexpected_schema", f"got {name!r}, expected one of {sorted(allowed)}")
    try:
        batch = reader.read_next_batch()
    except StopIteration:
        raise MessageError("empty", f"{name} stream has no record batch") from None
    except Exception as exc:
        raise MessageError("corrupt", f"unreadable {name} record batch: {exc}") from None
    try:
        reader.read_next_batch()
    except StopIteration:
        pass
    except Exception as exc:
        raise MessageError("corrupt", f"{name} stream has trailing garbage: {exc}") from None
    else:
        raise MessageError("bad_content", f"{name} stream has more than one record batch")
    try:
        batch.validate(full=True)
    except Exception as exc:
        raise MessageError("corrupt", f"invalid {name} batch: {exc}") from None
    for field, column in zip(batch.schema, batch.columns, strict=True):
        if column.null_count:
            raise MessageError("bad_content", f"{name}.{field.name} has {column.null_count} null(s)")
    if is_packed(batch.schema):
        batch = unpack(batch)
    elif version != SCHEMA_VERSIONS[name]:
        batch = upgrade(batch, name)
    return Decoded(name=name, version=version, batch=batch)
