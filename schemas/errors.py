"""The one error type of the wire contracts: a payload that is not a valid bridgecam message.

It stands in its own module so that :mod:`bridgecam.schemas.messages` (the converters) and
:mod:`bridgecam.schemas.codec` (the framing) both raise it without importing each other.
"""

from __future__ import annotations

MESSAGE_ERROR_KINDS = frozenset(
    {
        "not_arrow",  # does not start like an Arrow IPC stream
        "truncated",  # starts like one but ends before the end-of-stream marker
        "corrupt",  # framed like a stream but unreadable (bad flatbuffers, out-of-bounds buffers, ...)
        "empty",  # a stream without a record batch (or a batch a converter needs rows in)
        "unknown_schema",  # no or unknown ``bridgecam.schema`` metadata
        "wrong_version",  # known schema, other ``bridgecam.version``
        "schema_mismatch",  # fields differ from the registered schema
        "unexpected_schema",  # a valid message, but not one the receiver accepts here
        "bad_content",  # matches the schema but the values are unusable (nulls, wrong pixel count, ...)
    }
)


class MessageError(ValueError):
    """A payload that is not a valid bridgecam message.

    Attributes
    ----------
    kind : str
        One of :data:`MESSAGE_ERROR_KINDS`.
    reason : str
        Human-readable detail.
    """

    def __init__(self, kind: str, reason: str) -> None:
        if kind not in MESSAGE_ERROR_KINDS:
            raise ValueError(f"unknown MessageError kind {kind!r}")
        super().__init__(f"{kind}: {reason}")
        self.kind = kind
        self.reason = reason
