"""Decoded messages, bounded inboxes between a receive thread and the worker, subscriptions and timers."""

from __future__ import annotations

import logging
import threading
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


Handler = Callable[[Message], None]


@dataclass
class _Item:
    sub: _Subscription
    key: str
    payload: bytes
    stamp: Stamp | None
    t_received_ns: int


class _Inbox:
    """Bounded queue between a receive thread and the worker (shares the service's condition)."""

    def __init__(self, policy: Literal["ring", "fifo"], capacity: int, cv: threading.Condition) -> None:
        if capacity < 1:
            raise ValueError("inbox capacity must be >= 1")
        self.policy = policy
        self.capacity = capacity
        self._q: deque[_Item] = deque()
        self._cv = cv

    def __len__(self) -> int:
        return len(self._q)

    def put(self, item: _Item, stopped: threading.Event) -> bool:
        """Enqueue; returns True if an old item was dropped (ring). A fifo waits for room (or stop)."""
        dropped = False
        with self._cv:
            if self.policy == "ring":
                if len(self._q) >= self.capacity:
                    self._q.popleft()
                    dropped = True
            else:
                while len(self._q) >= self.capacity and not stopped.is_set():
                    self._cv.wait(0.1)
            self._q.append(item)
            self._cv.notify_all()
        return dropped

    def pop(self) -> _Item | None:
        """Called with the condition held."""
        return self._q.popleft() if self._q else None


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
