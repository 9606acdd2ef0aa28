"""Counters and latency percentiles a service reports in its ``health`` records (schema ``health``).

Thread-safe: receive threads, the worker and the health thread update and read them concurrently.
Latency is measured from the publisher's stamp (attachment ``t_pub_ns``) to the end of handling on this
service: transport plus queueing plus processing, in ms. Across hosts it includes their clock offset.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class StreamCounters:
    """Counters of one subscribed stream."""

    received: int = 0  # samples that arrived (before the inbox)
    handled: int = 0  # messages the handler processed without error
    gaps: int = 0  # messages missing according to the publisher's sequence numbers
    gap_events: int = 0  # number of jumps
    duplicates: int = 0  # repeated or old sequence numbers (skipped)
    resets: int = 0  # publisher restarts (new epoch) or sequence going backwards far
    rejected: int = 0  # invalid messages (MessageError)
    errors: int = 0  # handler raised an unexpected exception
    queue_dropped: int = 0  # dropped oldest from a ring inbox


class LatencyWindow:
    """The last ``size`` latencies; percentiles over them (NaN when empty)."""

    def __init__(self, size: int = 1024) -> None:
        self._values: deque[float] = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, latency_ms: float) -> None:
        with self._lock:
            self._values.append(latency_ms)

    def percentiles(self, *q: float) -> list[float]:
        with self._lock:
            values = np.array(self._values, dtype=np.float64)
        if values.size == 0:
            return [float("nan")] * len(q)
        return [float(v) for v in np.percentile(values, q)]


@dataclass
class HealthStats:
    """Everything a service reports; :meth:`row` gives the dict for :func:`messages.health_batch`."""

    bridge: str
    camera: str
    service: str
    instance: str
    t_start_ns: int = field(default_factory=time.time_ns)
    published: int = 0
    publish_errors: int = 0
    consecutive_failures: int = 0
    streams: dict[str, StreamCounters] = field(default_factory=dict)
    latency: LatencyWindow = field(default_factory=LatencyWindow)
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def stream(self, name: str) -> StreamCounters:
        with self.lock:
            return self.streams.setdefault(name, StreamCounters())

    def total(self, counter: str) -> int:
        with self.lock:
            return int(sum(getattr(c, counter) for c in self.streams.values()))

    def row(self, queue_depth: int, extra: dict[str, Any] | None = None, t_ns: int | None = None) -> dict[str, Any]:
        """One health row (fields of ``messages.HEALTH``)."""
        now = time.time_ns() if t_ns is None else t_ns
        p50, p95 = self.latency.percentiles(50.0, 95.0)
        with self.lock:
            per_stream = {k: vars(v).copy() for k, v in self.streams.items()}
            published, pub_err, consec = self.published, self.publish_errors, self.consecutive_failures

        def tot(counter: str) -> int:
            return int(sum(s[counter] for s in per_stream.values()))

        return {
            "bridge": self.bridge,
            "camera": self.camera,
            "service": self.service,
            "instance": self.instance,
            "t_ns": now,
            "uptime_s": (now - self.t_start_ns) / 1e9,
            "received": tot("received"),
            "published": published,
            "gaps": tot("gaps"),
            "rejected": tot("rejected"),
            "duplicates": tot("duplicates"),
            "queue_depth": int(queue_depth),
            "queue_dropped": tot("queue_dropped"),
            "latency_p50_ms": p50,
            "latency_p95_ms": p95,
            "extra": {
                "errors": tot("errors"),
                "publish_errors": pub_err,
                "consecutive_failures": consec,
                "streams": per_stream,
                **(extra or {}),
            },
        }
