"""Publishers of one stream: encode, stamp, publish with the stream's QoS (advanced for record streams)."""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import zenoh.ext as zext

from bridgecam.common.qos import StreamQos, zenoh_encoding
from bridgecam.common.stamps import Stamp
from bridgecam.schemas import messages
from bridgecam.schemas.codec import MessageError, encode

if TYPE_CHECKING:
    from bridgecam.common.service import Service

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------- publishers


class ServiceError(RuntimeError):
    """The service cannot start or run (session cannot be opened, bad wiring)."""


class MessagePublisher:
    """Publishes message batches of one schema on one key with the stream's QoS and a :class:`Stamp`."""

    def __init__(
        self, svc: Service, key: str, stream: str, schema_name: str, qos: StreamQos, source: str, epoch: int
    ) -> None:
        self.key = key
        self.stream = stream
        self.schema_name = schema_name
        self.qos = qos
        self._svc = svc
        self._source = source
        self._epoch = epoch
        self._seq = 0
        self._lock = threading.Lock()
        self.published = 0
        kwargs: dict[str, Any] = {
            "encoding": zenoh_encoding(schema_name),
            "congestion_control": qos.congestion_control,
            "priority": qos.priority,
            "express": qos.express,
            "reliability": qos.reliability,
        }
        session = svc.session
        if qos.advanced:
            self._pub: Any = zext.declare_advanced_publisher(
                session,
                key,
                cache=zext.CacheConfig(
                    qos.cache_samples,
                    replies_config=zext.RepliesConfig(
                        congestion_control=qos.congestion_control, priority=qos.priority, express=qos.express
                    ),
                ),
                # periodic, not sporadic: a sporadic heartbeat is sent once after the last change, and when that one is
                # lost with the samples before it (a link closed under load) the subscriber never learns of the miss
                sample_miss_detection=zext.MissDetectionConfig(heartbeat=qos.heartbeat_s),
                publisher_detection=True,
                **kwargs,
            )
        else:
            self._pub = session.declare_publisher(key, **kwargs)

    @property
    def next_seq(self) -> int:
        return self._seq

    def put(self, batch: pa.RecordBatch, *, seq: int | None = None) -> bool:
        """Encode and publish ``batch``; returns False (counted, logged) if zenoh refused it.

        ``seq`` overrides the publisher's own counter (the next messages continue from it); leave it None.
        Raises MessageError if ``batch`` is not a registered message of this publisher's schema (a bug).
        """
        name = messages.schema_name(batch.schema)
        if name != self.schema_name:
            raise MessageError("unexpected_schema", f"publisher of {self.schema_name!r} got a {name!r} batch")
        return self.put_encoded(encode(batch), self.stamp(seq).to_bytes())

    def stamp(self, seq: int | None = None) -> Stamp:
        """Take the next stamp of this publisher (its sequence number), for a message published later with
        :meth:`put_encoded` — capture's spool writes a message to disk with its stamp before sending it."""
        with self._lock:
            if seq is not None:
                self._seq = int(seq)
            stamp = Stamp(self._source, self._epoch, self._seq, time.time_ns())
            self._seq += 1
        return stamp

    def put_encoded(self, payload: bytes, attachment: bytes) -> bool:
        """Publish an encoded message with the stamp it was given (:meth:`stamp`); False (counted, logged) if
        zenoh refused it. A message sent again keeps its first stamp, so a receiver drops the copy it already
        has as a duplicate (:class:`~bridgecam.common.stamps.SeqTracker`)."""
        try:
            self._pub.put(payload, attachment=attachment)
        except Exception as exc:
            self._svc._publish_failed(self, exc)
            return False
        self.published += 1
        if self.stream != "health":
            with self._svc.stats.lock:
                self._svc.stats.published += 1
        return True

    @property
    def matching(self) -> bool:
        """Whether a subscriber matches this key now (always True for advanced publishers, whose cache serves
        late joiners). Through routers it turns False once the router has lost the link to the subscribers."""
        status = getattr(self._pub, "matching_status", None)
        return True if status is None else bool(status.matching)

    def wait_matching(self, timeout_s: float | None = None) -> bool:
        """Wait until a subscriber matches this key (plain publishers; advanced ones return True at once,
        their cache serves late joiners). ``timeout_s`` None waits as long as it takes (until the service
        stops). Returns whether one matched."""
        status = getattr(self._pub, "matching_status", None)
        if status is None:
            return True
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._pub.matching_status.matching:
            if (deadline is not None and time.monotonic() > deadline) or self._svc.stopping:
                return False
            time.sleep(0.01)
        return True

    def undeclare(self) -> None:
        try:
            self._pub.undeclare()
        except Exception as exc:
            log.debug("undeclare publisher %s: %s", self.key, exc)
