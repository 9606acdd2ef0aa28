"""The client side of the store's history queryable (``bridgecam/<bridge>/<camera>/history``), shared by
``bridgecam query`` and a restarted compensate's catch-up (:mod:`bridgecam.compensate.resume`)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import pyarrow as pa
import zenoh

from bridgecam.schemas.codec import MessageError, decode

__all__ = ["HistoryError", "history_replies"]


class HistoryError(RuntimeError):
    """The store answered with an error, or with a message that does not decode as the stream asked for."""


def history_replies(
    session: zenoh.Session, query_key: str, params: Mapping[str, object], stream: str, timeout_s: float
) -> Iterator[pa.RecordBatch]:
    """The batches of one history query (``stream=...;from=...`` from ``params``), as they arrive.

    The store answers in several replies on one key: without ``ConsolidationMode.NONE`` zenoh keeps only the
    latest (DESIGN.md rule 13). The replies come through a bounded FIFO channel, so they are streamed, not
    buffered by zenoh. Nothing at all means no store answered within ``timeout_s``; raises :class:`HistoryError`.
    """
    replies = session.get(
        f"{query_key}?{';'.join(f'{k}={v}' for k, v in params.items())}",
        zenoh.handlers.FifoChannel(64),
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
    )
    for reply in replies:
        if reply.ok is None:
            raise HistoryError(f"store answered with an error: {reply.err.payload.to_string()}")
        try:
            yield decode(reply.ok.payload.to_bytes(), expected=stream).batch
        except MessageError as exc:
            raise HistoryError(f"bad reply: {exc}") from None
