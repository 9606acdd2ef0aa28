"""A record's source identity is bound to its key, which the router's ACL binds to the authenticated identity.

Issue 10 §8: a record's identity is logical (bridge, camera, stream, seq, target, unit, method), and the store
drops a row whose identity it already holds. The bridge and camera columns of a payload are written by its
publisher, so a forged payload that *claims* another bridge or camera could get true rows of that bridge dropped
as duplicates. The key a sample arrives on is different: the router lets a pier certificate put only on its own
bridge's keys (``bridgecam.common.acl``). So consumers take bridge and camera from the key, and reject — as a
counted, logged :class:`~bridgecam.schemas.errors.MessageError` (kind ``bad_content``) — a payload whose own
bridge or camera disagrees with its key, or whose ``service`` column (events, health) disagrees with the
publisher named in its stamp or, for health, with its key's ``health/<service>`` chunk.
"""

from __future__ import annotations

import pyarrow as pa
import pyarrow.compute as pc

from bridgecam.schemas.errors import MessageError
from bridgecam.schemas.keys import InvalidKeyError, ParsedKey, parse_key


def _disagrees(batch: pa.RecordBatch, column: str, expected: str) -> list[str] | None:
    """The distinct values of ``column`` when some row is not ``expected`` (nulls included), else None."""
    if column not in batch.schema.names or batch.num_rows == 0:
        return None
    col = batch.column(column)
    if col.null_count == 0 and pc.all(pc.equal(col, expected)).as_py():
        return None
    return sorted({str(v) for v in col.to_pylist()})[:5]


def check_identity(key: str, batch: pa.RecordBatch, stamp_source: str | None = None) -> ParsedKey:
    """The bridge and camera of a message, from its ``key``; raise when the payload claims another identity.

    Parameters
    ----------
    key : str
        The concrete key the sample arrived on (``Message.key``).
    batch : pa.RecordBatch
        The decoded payload; its ``bridge`` / ``camera`` / ``service`` columns, where present, are checked.
    stamp_source : str, optional
        The stamp's ``<service>/<instance>``; None for a message without a stamp (its ``service`` is not checked).

    Raises
    ------
    MessageError
        ``bad_content``: the key is not a bridgecam key, or a column disagrees with the key or the stamp.
    """
    try:
        pk = parse_key(key)
    except InvalidKeyError as exc:
        raise MessageError("bad_content", f"source identity: {exc}") from None
    for column, expected in (("bridge", pk.bridge), ("camera", pk.camera)):
        bad = _disagrees(batch, column, expected)
        if bad is not None:
            raise MessageError("bad_content", f"source identity: {column} {bad} on a key of {column} {expected!r}")
    service = stamp_source.split("/", 1)[0] if stamp_source else None
    if pk.service is not None and (bad := _disagrees(batch, "service", pk.service)) is not None:
        raise MessageError("bad_content", f"source identity: service {bad} on the health key of {pk.service!r}")
    if service is not None and (bad := _disagrees(batch, "service", service)) is not None:
        raise MessageError("bad_content", f"source identity: service {bad} published by {service!r}")
    return pk
