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
                sample_miss_detection=zext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=qos.heartbeat_s),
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
        payload = encode(batch)
        with self._lock:
            if seq is not None:
                self._seq = int(seq)
            stamp = Stamp(self._source, self._epoch, self._seq, time.time_ns())
            self._seq += 1
        try:
            self._pub.put(payload, attachment=stamp.to_bytes())
        except Exception as exc:
            self._svc._publish_failed(self, exc)
            return False
        self.published += 1
        if self.stream != "health":
            with self._svc.stats.lock:
                self._svc.stats.published += 1
        return True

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
