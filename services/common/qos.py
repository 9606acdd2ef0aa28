"""QoS of every stream (DESIGN.md rules 1-4): congestion control, priority, express, reliability, advanced
pub/sub and the receive policy (inbox kind and size). Invariant (tested): one congestion control per priority."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Literal

import zenoh

from bridgecam.schemas import messages
from bridgecam.schemas.codec import ENCODING

log = logging.getLogger(__name__)


CC = zenoh.CongestionControl
PRIO = zenoh.Priority


# ------------------------------------------------------------------------------------------------------ QoS


@dataclass(frozen=True)
class StreamQos:
    """Publication QoS and receive policy of one stream (DESIGN.md rules 1–4)."""

    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool
    reliability: zenoh.Reliability  # always RELIABLE here (hop-by-hop TCP); explicit, DESIGN.md rule 2
    advanced: bool = False  # zenoh.ext AdvancedPublisher/AdvancedSubscriber (cache + recovery)
    cache_samples: int = 0  # AdvancedPublisher cache per key (the outage it survives, in messages)
    inbox: Literal["ring", "fifo"] = "fifo"  # ring: drop oldest (counted); fifo: block (back-pressure)
    capacity: int = 256  # inbox capacity, messages
    heartbeat_s: float = 0.5  # periodic heartbeat of advanced publishers (a lost last sample is detected)


_RELIABLE = zenoh.Reliability.RELIABLE
_FRAMES = StreamQos(CC.BLOCK, PRIO.DATA_LOW, express=False, reliability=_RELIABLE, inbox="ring", capacity=2)
_RECORDS = StreamQos(
    CC.BLOCK,
    PRIO.DATA_HIGH,
    express=True,
    reliability=_RELIABLE,
    advanced=True,
    cache_samples=1024,
    inbox="fifo",
    capacity=256,
)
"""Records: a restarted consumer recovers from the producer's cache what its predecessor had received but not
handled, so the cache must hold the whole backlog a consumer can have in flight — its inbox, what Zenoh buffers
on the way (BLOCK stops the producer once these are full) and what is published while it restarts. The inbox is
therefore a quarter of the cache (tested); with the two equal, a compensate killed with a full inbox lost frames
older than the cache."""

QOS: dict[str, StreamQos] = {
    # frames and ROI frames: a bounded FIFO that pushes back on capture (BLOCK) so no accepted frame is dropped;
    # a live camera then drops at the source, where it is counted. Thumbnails are best effort (ring).
    "frames": replace(_FRAMES, inbox="fifo", capacity=4),
    "rois": replace(_FRAMES, inbox="fifo", capacity=8),
    "thumbnails": replace(_FRAMES, capacity=4),
    "roi_requests": replace(_RECORDS, cache_samples=16, capacity=64),
    "corners": _RECORDS,
    "displacements": _RECORDS,
    "motion": _RECORDS,
    "events": _RECORDS,
    "health": StreamQos(CC.DROP, PRIO.BACKGROUND, express=False, reliability=_RELIABLE, inbox="ring", capacity=256),
    "history": StreamQos(
        CC.BLOCK, PRIO.DATA, express=False, reliability=_RELIABLE
    ),  # replies of the store's history queryable
}
"""QoS of every stream. Invariant (tested): one congestion control per priority."""


def best_effort(stream: str) -> StreamQos:
    """Receive policy of a best-effort observer (the view): a ring inbox that drops its oldest message (counted)
    instead of blocking the receive thread, so a slow observer never pushes back into Zenoh and the router,
    and never stalls the other consumers of the stream (issue 10)."""
    q = QOS[stream]
    return replace(q, inbox="ring", capacity=max(q.capacity, 64))


def zenoh_encoding(schema_name: str) -> zenoh.Encoding:
    """``application/vnd.apache.arrow.stream;<schema>;v=<version>`` for a publisher of ``schema_name``."""
    return zenoh.Encoding(ENCODING).with_schema(
        f"{schema_name};v={messages.SCHEMA_VERSIONS.get(schema_name, messages.SCHEMA_VERSION)}"
    )
