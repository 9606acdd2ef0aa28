"""Decoded messages, bounded inboxes between a receive thread and the worker, subscriptions and timers."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import pyarrow as pa

from bridgecam.common.health import StreamCounters
from bridgecam.common.qos import StreamQos
from bridgecam.common.stamps import Stamp

log = logging.getLogger(__name__)

# -------------------------------------------------------------------------------------------- messages


@dataclass(frozen=True)
class Message:
    """A decoded message handed to a handler (on the worker thread)."""

    key: str
    stream: str
    name: str  # schema name
    batch: pa.RecordBatch  # read-only views into ``payload``
    stamp: Stamp | None
    t_received_ns: int
    payload: bytes = field(repr=False)
    t_queued_ns: int = 0  # when it entered its inbox queue (under the inbox's lock: orders it against the worker)


Handler = Callable[[Message], None]


@dataclass
class _Item:
    sub: _Subscription
    key: str
    payload: bytes
    stamp: Stamp | None
    t_received_ns: int
    t_queued_ns: int = 0


OTHER_SOURCES = "(other sources)"
"""The shared queue of the sources beyond ``max_sources``, and the drop counter beyond ``max_counted``."""


def source_of(item: _Item) -> str:
    """Who an item is accounted to: its stamp's ``<service>/<instance>``, or its key when it has no stamp."""
    return item.stamp.source if item.stamp is not None else item.key


class _Inbox:
    """Bounded queues between a receive thread and the worker, one per source, served round-robin (issue 10 §7).

    One misbehaving publisher must not starve the others: with a single queue, a flood fills it, so every other
    source's message waits behind the whole flood (fifo) or is dropped to make room for it (ring). Here each
    source (:func:`source_of`) has its own queue of ``capacity`` and the worker takes one message per source in
    turn, so a flood waits behind itself. When a source's queue is full, a ring drops *that source's* oldest
    message (counted against it in :attr:`dropped_by_source`), and a fifo waits for room (back-pressure, as
    before: nothing accepted is lost; the flooder is held to the worker's pace). Order is kept per source.

    Bounded: at most ``max_sources`` sources have queues of their own and further ones share one more
    (:data:`OTHER_SOURCES`), so an inbox holds at most ``capacity * (max_sources + 1)`` messages however many
    sources a publisher invents; likewise at most ``max_counted`` sources have their own drop counter.
    """

    def __init__(
        self,
        policy: Literal["ring", "fifo"],
        capacity: int,
        cv: threading.Condition,
        max_sources: int = 16,
        max_counted: int = 64,
    ) -> None:
        if capacity < 1 or max_sources < 1:
            raise ValueError("inbox capacity and max_sources must be >= 1")
        self.policy = policy
        self.capacity = capacity
        self.max_sources = max_sources
        self.max_counted = max_counted
        self._queues: dict[str, deque[_Item]] = {}  # sources with pending items only
        self._turn: deque[str] = deque()  # round-robin order of the sources in _queues
        self._n = 0
        self.dropped_by_source: dict[str, int] = {}  # ring drops, per source (read with the condition held)
        self._cv = cv

    def __len__(self) -> int:
        return self._n

    def depth(self, source: str) -> int:
        """Items of ``source`` waiting (called with the condition held)."""
        q = self._queues.get(source)
        return len(q) if q is not None else 0

    def _queue_of(self, source: str) -> tuple[str, deque[_Item]]:
        if source not in self._queues and len(self._queues) >= self.max_sources:
            source = OTHER_SOURCES
        q = self._queues.get(source)
        if q is None:
            q = self._queues[source] = deque()
            self._turn.append(source)
        return source, q

    def put(self, item: _Item, stopped: threading.Event) -> bool:
        """Enqueue; returns True if an old item of the same source was dropped (ring). A fifo waits for room in
        its source's queue (or stop)."""
        dropped = False
        src = source_of(item)
        with self._cv:
            queue, q = self._queue_of(src)
            if self.policy == "ring":
                if len(q) >= self.capacity:
                    q.popleft()
                    self._n -= 1
                    dropped = True
                    # the shared queue's drops are the shared queue's; a source with its own queue pays its own
                    known = queue in self.dropped_by_source or len(self.dropped_by_source) < self.max_counted
                    counted = queue if queue != OTHER_SOURCES and known else OTHER_SOURCES
                    self.dropped_by_source[counted] = self.dropped_by_source.get(counted, 0) + 1
            else:
                while len(q) >= self.capacity and not stopped.is_set():
                    self._cv.wait(0.1)
                    _, q = self._queue_of(src)  # the worker may have emptied (and removed) it meanwhile
            item.t_queued_ns = time.time_ns()
            q.append(item)
            self._n += 1
            self._cv.notify_all()
        return dropped

    def pop(self) -> _Item | None:
        """The next source's oldest item, round-robin over the sources (called with the condition held)."""
        if not self._turn:
            return None
        src = self._turn.popleft()
        q = self._queues[src]
        item = q.popleft()
        self._n -= 1
        if q:
            self._turn.append(src)
        else:
            del self._queues[src]
        return item


@dataclass
class _Subscription:
    key: str
    stream: str
    handler: Handler
    expected: frozenset[str] | None
    qos: StreamQos
    inbox: _Inbox
    counters: StreamCounters
    zsub: Any = None
    thread: threading.Thread | None = None


@dataclass
class _Timer:
    period_s: float
    fn: Callable[[], None]
    name: str
    due: float
