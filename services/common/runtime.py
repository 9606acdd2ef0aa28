"""The runtime every service shares: session, QoS per stream, bounded inboxes, one worker, health, shutdown.

A service is a few typed handlers wired by :class:`Service`::

    with Service("detect", Keys("b01", "cam0"), zenoh_config(args)) as svc:
        corners = svc.publisher("corners")
        svc.subscribe("frames", lambda msg: corners.put(detect(msg.batch)))
        sys.exit(svc.run())

What the runtime guarantees (DESIGN.md rules 1–4, 9; STYLE.md arroyo model):

- **QoS per stream** (:data:`QOS`): frames, ROI frames and thumbnails BLOCK on ``DATA_LOW``; records
  (corners, displacements, motion, events, ROI requests) BLOCK on ``DATA_HIGH``; health DROP on
  ``BACKGROUND``; history replies BLOCK on ``DATA``. No priority carries both BLOCK and DROP traffic. Every
  QoS field is set explicitly.
- **Record streams survive a router restart**: they use ``zenoh.ext`` AdvancedPublisher (cache, sporadic
  heartbeat miss detection, publisher detection) and AdvancedSubscriber (heartbeat recovery, late-joiner
  history). Frames use plain pub/sub: a lost frame is counted, not recovered.
- **Sequence numbers end to end**: every message carries a :class:`Stamp` attachment (source, epoch,
  sequence, publish time); :class:`SeqTracker` counts gaps and duplicates per (source, stream); duplicates
  are skipped.
- **Heavy work off zenoh threads**: each subscription has a Rust ``FifoChannel`` (zenoh never needs the
  GIL on its network threads) drained by one receive thread into a bounded Python inbox — a ring for
  frames (oldest dropped and counted), a FIFO for records (blocks, back-pressuring zenoh). One worker
  thread runs all handlers, timers and the optional producer loop, so handlers need no locks.
- **Bad messages are data**: a :class:`~bridgecam.schemas.codec.MessageError` is counted, logged
  (rate-limited) and reported as an ``events`` record of kind ``rejected_message``; an unexpected handler
  exception likewise as ``handler_error``. A circuit breaker stops a service whose last
  ``max_consecutive_failures`` messages all failed (exit code :data:`EXIT_CIRCUIT_OPEN`).
- **Visible**: a liveliness token ``…/@live/<service>/<instance>`` and a ``health`` record every
  ``health_period_s`` on ``…/health/<service>``.
- **Clean shutdown** on SIGINT/SIGTERM: stop the loop, drain the inboxes (bounded time), run the stop
  hooks (flush), publish a last health record, undeclare, close; :meth:`Service.run` returns 0.

Why not a ``RingChannel`` handler read directly by the worker: its drops are invisible (no counter), a
blocking ``recv()`` holds the handler so ``undeclare()`` fails with "Already borrowed" [measured,
zenoh-python 1.10.2], and one worker over several channels would have to poll. ``session.close()`` does
end a blocked ``recv()`` ("channel is empty and closed"), which is how receive threads stop.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import Enum
from types import FrameType, TracebackType
from typing import Any, Literal, Self

import pyarrow as pa
import zenoh
import zenoh.ext as zext

from bridgecam.common.health import HealthStats, StreamCounters
from bridgecam.schemas import messages
from bridgecam.schemas.codec import ENCODING, MessageError, decode, encode
from bridgecam.schemas.keys import ID_PATTERN, STREAM_SCHEMA, Keys, validate_id

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_CIRCUIT_OPEN = 3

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
    heartbeat_s: float = 0.5  # sporadic heartbeat period of advanced publishers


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
    capacity=1024,
)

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
    return zenoh.Encoding(ENCODING).with_schema(f"{schema_name};v={messages.SCHEMA_VERSION}")


# ------------------------------------------------------------------------------------------------- stamps

_STAMP = struct.Struct("<4sQQQ")
_STAMP_MAGIC = b"BCS1"


@dataclass(frozen=True)
class Stamp:
    """Attachment of every message: who published it (``source``, ``epoch`` = its start time, ns), its
    per-publisher sequence number and the publication time (ns since the epoch)."""

    source: str
    epoch: int
    seq: int
    t_pub_ns: int

    def to_bytes(self) -> bytes:
        return _STAMP.pack(_STAMP_MAGIC, self.seq, self.t_pub_ns, self.epoch) + self.source.encode()

    @classmethod
    def from_bytes(cls, raw: bytes | None) -> Stamp | None:
        """Parse an attachment; None for a missing or foreign one."""
        if raw is None or len(raw) < _STAMP.size or raw[:4] != _STAMP_MAGIC:
            return None
        _, seq, t_pub_ns, epoch = _STAMP.unpack_from(raw)
        try:
            source = raw[_STAMP.size :].decode("utf-8")
        except UnicodeDecodeError:
            return None
        return cls(source=source, epoch=epoch, seq=seq, t_pub_ns=t_pub_ns)


# --------------------------------------------------------------------------------------------- SeqTracker


class SeqResult(Enum):
    FIRST = "first"  # first message of this source and stream
    OK = "ok"  # seq == last + 1
    GAP = "gap"  # seq > last + 1: ``missing`` messages lost
    LATE = "late"  # a seq reported missing earlier arrived after all (recovery); processed
    DUPLICATE = "duplicate"  # already seen: skip
    RESET = "reset"  # the publisher restarted (new epoch) or went back far: tracking restarts


@dataclass(frozen=True)
class SeqObservation:
    result: SeqResult
    missing: int = 0

    @property
    def process(self) -> bool:
        """Whether the message should be handled (everything but duplicates)."""
        return self.result is not SeqResult.DUPLICATE


@dataclass
class _SeqState:
    epoch: int
    last: int
    missing: set[int] = field(default_factory=set)


class SeqTracker:
    """Gap and duplicate detection per (source, stream) from per-publisher sequence numbers (DESIGN.md rule 3).

    Parameters
    ----------
    reset_threshold : int
        A sequence number this far *below* the last one is taken as a publisher restart, not a duplicate.
    missing_window : int
        How many recent missing numbers are remembered so that a late (recovered) one is recognised.
    """

    def __init__(self, reset_threshold: int = 1000, missing_window: int = 4096) -> None:
        self._state: dict[tuple[str, str], _SeqState] = {}
        self._lock = threading.Lock()
        self.reset_threshold = reset_threshold
        self.missing_window = missing_window

    def observe(self, source: str, stream: str, seq: int, epoch: int = 0) -> SeqObservation:
        key = (source, stream)
        with self._lock:
            st = self._state.get(key)
            if st is None:
                self._state[key] = _SeqState(epoch, seq)
                return SeqObservation(SeqResult.FIRST)
            if epoch != st.epoch or st.last - seq > self.reset_threshold:
                self._state[key] = _SeqState(epoch, seq)
                return SeqObservation(SeqResult.RESET)
            if seq == st.last + 1:
                st.last = seq
                return SeqObservation(SeqResult.OK)
            if seq > st.last + 1:
                missing = seq - st.last - 1
                st.missing.update(range(max(st.last + 1, seq - self.missing_window), seq))
                st.last = seq
                if len(st.missing) > self.missing_window:
                    floor = seq - self.missing_window
                    st.missing = {s for s in st.missing if s >= floor}
                return SeqObservation(SeqResult.GAP, missing)
            if seq in st.missing:
                st.missing.discard(seq)
                return SeqObservation(SeqResult.LATE)
            return SeqObservation(SeqResult.DUPLICATE)

    def forget(self, source: str | None = None) -> None:
        """Drop the state of ``source`` (all when None)."""
        with self._lock:
            for k in [k for k in self._state if source is None or k[0] == source]:
                del self._state[k]


# --------------------------------------------------------------------------------------------- logging


def setup_logging(level: int | str = "INFO", service: str | None = None) -> None:
    """Configure root logging once for a service process: ``time level service logger: message``."""
    name = f" {service}" if service else ""
    logging.basicConfig(
        level=level if isinstance(level, int) else getattr(logging, str(level).upper(), logging.INFO),
        format=f"%(asctime)s %(levelname)s{name} %(name)s: %(message)s",
        force=True,
    )
    logging.getLogger("zenoh").setLevel(logging.WARNING)


class RateLimiter:
    """Allows one action per ``period_s`` and key; reports how many were suppressed in between."""

    def __init__(self, period_s: float = 5.0) -> None:
        self.period_s = period_s
        self._last: dict[Any, float] = {}
        self._suppressed: dict[Any, int] = {}
        self._lock = threading.Lock()

    def allow(self, key: Any, now: float | None = None) -> tuple[bool, int]:
        now = time.monotonic() if now is None else now
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return False, 0
            self._last[key] = now
            return True, self._suppressed.pop(key, 0)


def default_instance() -> str:
    """``<host>-<pid>`` reduced to a valid id chunk."""
    host = "".join(c if c.isalnum() or c in "_.-" else "-" for c in socket.gethostname()).strip("-.") or "host"
    inst = f"{host[:50]}-{os.getpid()}"
    return inst if ID_PATTERN.match(inst) else f"i-{os.getpid()}"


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


# --------------------------------------------------------------------------------------------- Service


class Service:
    """One service process: a Zenoh session plus the worker that runs its handlers.

    Parameters
    ----------
    name : str
        Service name (``capture``, ``detect``, ...): a valid id.
    keys : Keys
        Bridge and camera key space.
    conf : zenoh.Config
        From :func:`bridgecam.common.zconfig.zenoh_config`.
    instance : str, optional
        Instance id (default ``<host>-<pid>``).
    health_period_s : float
        Period of health records (default 2 s).
    max_consecutive_failures : int
        Circuit breaker: stop after more than this many messages in a row were rejected or failed.
    drain_timeout_s : float
        On stop, at most this long is spent handling what is still queued.
    reject_log_period_s : float
        Rate limit of reject / error logs and events per stream and kind.
    """

    def __init__(
        self,
        name: str,
        keys: Keys,
        conf: zenoh.Config,
        *,
        instance: str | None = None,
        health_period_s: float = 2.0,
        max_consecutive_failures: int = 1000,
        drain_timeout_s: float = 2.0,
        reject_log_period_s: float = 5.0,
    ) -> None:
        self.name = validate_id(name, "service")
        self.instance = validate_id(instance or default_instance(), "instance")
        self.keys = keys
        self.conf = conf
        self.health_period_s = health_period_s
        self.max_consecutive_failures = max_consecutive_failures
        self.drain_timeout_s = drain_timeout_s
        self.source = f"{self.name}/{self.instance}"
        self.epoch = time.time_ns()
        self.stats = HealthStats(keys.bridge, keys.camera, self.name, self.instance)
        self.tracker = SeqTracker()
        self.exit_code = EXIT_OK
        self.stop_reason = ""
        self._stop = threading.Event()
        self._cv = threading.Condition()
        self._subs: list[_Subscription] = []
        self._pubs: list[MessagePublisher] = []
        self._timers: list[_Timer] = []
        self._stop_hooks: list[Callable[[], None]] = []
        self._limiter = RateLimiter(reject_log_period_s)
        self._pending_events: deque[messages.Event] = deque(maxlen=1000)
        self._session: zenoh.Session | None = None
        self._token: Any = None
        self._health_pub: MessagePublisher | None = None
        self._events_pub: MessagePublisher | None = None
        self._health_thread: threading.Thread | None = None
        self._rr = 0  # round-robin start index over inboxes
        self._closed = False

    # ------------------------------------------------------------------------------------------ lifecycle

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise ServiceError("the session is not open: use 'with Service(...) as svc'")
        return self._session

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def open(self) -> None:
        """Open the session, declare the token, health and events.

        No start-up deadline (DESIGN.md rule 14): a client waits for its router as long as it takes, with
        Zenoh's own connect retry (``connect/timeout_ms = -1``, ``exit_on_failure = false``, set by
        :func:`~bridgecam.common.zconfig.zenoh_config`); peers are known to be up from their liveliness tokens
        (:meth:`wait_for_service`), not from a sleep.
        """
        try:
            self._session = zenoh.open(self.conf)
        except Exception as exc:
            raise ServiceError(f"{self.source}: cannot open zenoh session: {exc}") from None
        self._token = self.session.liveliness().declare_token(self.keys.live(self.name, self.instance))
        self._health_pub = self.publisher("health", key=self.keys.health(self.name))
        self._events_pub = self.publisher("events")
        log.info(
            "%s: session %s open, token %s",
            self.source,
            self.session.info.zid(),
            self.keys.live(self.name, self.instance),
        )

    def wait_for_service(self, service: str, timeout_s: float | None = None) -> bool:
        """Wait until a liveliness token of ``service`` (any instance, this camera) exists — as long as it
        takes when ``timeout_s`` is None, or until this service is stopped. Returns whether it appeared."""
        found = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                found.set()

        sub = self.session.liveliness().declare_subscriber(self.keys.live(service), on_token, history=True)
        try:
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while not found.wait(0.05):
                if self._stop.is_set() or (deadline is not None and time.monotonic() > deadline):
                    return found.is_set()
            return True
        finally:
            try:
                sub.undeclare()
            except Exception as exc:
                log.debug("undeclare liveliness subscriber: %s", exc)

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._health_thread is not None:
            self._health_thread.join(timeout=self.health_period_s + 1.0)
        for pub in self._pubs:
            pub.undeclare()
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception as exc:
                log.debug("undeclare token: %s", exc)
        if self._session is not None:
            # ends the blocking recv() of the receive threads ("channel is empty and closed")
            self._session.close()
        for sub in self._subs:
            if sub.thread is not None:
                sub.thread.join(timeout=2.0)
        log.info("%s: closed (%s)", self.source, self.stop_reason or "done")

    def stop(self, code: int = EXIT_OK, reason: str = "") -> None:
        """Ask the worker to stop; the first non-zero ``code`` wins. Safe from any thread and signal handlers."""
        if code and not self.exit_code:
            self.exit_code = code
        if reason and not self.stop_reason:
            self.stop_reason = reason
        self._stop.set()

    # --------------------------------------------------------------------------------------------- wiring

    def publisher(self, stream: str, *, key: str | None = None, qos: StreamQos | None = None) -> MessagePublisher:
        """Declare a publisher of ``stream`` (a key of :data:`QOS`) on ``key`` (default: this camera's)."""
        if stream not in STREAM_SCHEMA:
            raise ServiceError(f"unknown stream {stream!r}; one of {sorted(STREAM_SCHEMA)}")
        q = qos or QOS[stream]
        k = key or (self.keys.health(self.name) if stream == "health" else self.keys.stream(stream))
        pub = MessagePublisher(self, k, stream, STREAM_SCHEMA[stream], q, self.source, self.epoch)
        self._pubs.append(pub)
        return pub

    def subscribe(
        self,
        stream: str,
        handler: Handler,
        *,
        key: str | None = None,
        qos: StreamQos | None = None,
        expected: str | set[str] | None = None,
        history: bool = True,
    ) -> None:
        """Subscribe ``handler`` to ``stream`` (on ``key``, default this camera's; wildcards allowed).

        ``expected`` are the schema names accepted (default the stream's schema; ``"*"`` any registered
        one, e.g. for a store subscribed to ``bridgecam/b/c/**``). ``history`` asks the publishers' caches
        of advanced streams for what they still hold when this subscriber starts (late joiner).
        """
        if stream not in STREAM_SCHEMA:
            raise ServiceError(f"unknown stream {stream!r}; one of {sorted(STREAM_SCHEMA)}")
        q = qos or QOS[stream]
        k = key or self.keys.stream(stream)
        if expected == "*":
            exp: frozenset[str] | None = None
        elif expected is None:
            exp = frozenset({STREAM_SCHEMA[stream]})
        else:
            exp = frozenset({expected} if isinstance(expected, str) else expected)
        sub = _Subscription(
            k, stream, handler, exp, q, _Inbox(q.inbox, q.capacity, self._cv), self.stats.stream(stream)
        )
        # zenoh-side FIFO, drained at once by the receive thread; small so frames cannot pile up there
        channel: Any = zenoh.handlers.FifoChannel(max(2, min(q.capacity, 256)))
        if q.advanced:
            sub.zsub = zext.declare_advanced_subscriber(
                self.session,
                k,
                channel,
                history=zext.HistoryConfig(detect_late_publishers=True, max_samples=q.cache_samples)
                if history
                else None,
                recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            )
        else:
            sub.zsub = self.session.declare_subscriber(k, channel)
        sub.thread = threading.Thread(target=self._receive, args=(sub,), name=f"rx-{stream}", daemon=True)
        self._subs.append(sub)
        sub.thread.start()

    def every(self, period_s: float, fn: Callable[[], None], name: str = "") -> None:
        """Run ``fn`` on the worker thread every ``period_s`` (first run after one period)."""
        if period_s <= 0:
            raise ValueError("timer period must be positive")
        self._timers.append(_Timer(period_s, fn, name or getattr(fn, "__name__", "timer"), time.monotonic() + period_s))

    def on_stop(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` on the worker thread at shutdown, after the inboxes are drained (e.g. flush a journal)."""
        self._stop_hooks.append(fn)

    def event(self, kind: str, subject: str, message: str, severity: str = "info", seq: int = -1) -> None:
        """Publish one ``events`` record (from the worker thread; other threads queue it)."""
        ev = messages.Event(kind, subject, message, severity, seq, time.time_ns())
        if threading.current_thread() is self._worker_thread:
            self._publish_events([ev])
        else:
            self._pending_events.append(ev)

    # -------------------------------------------------------------------------------------------- running

    _worker_thread: threading.Thread | None = None

    def run(self, loop: Callable[[], bool | None] | None = None) -> int:
        """Run the worker on this thread until stopped; returns the exit code.

        ``loop`` (optional, e.g. capture's read-and-publish) is called repeatedly between messages; it
        returning False stops the service normally (end of the source). SIGINT/SIGTERM stop it when
        ``run`` is called on the main thread.
        """
        self._worker_thread = threading.current_thread()
        restore = self._install_signals()
        self._health_thread = threading.Thread(target=self._health_loop, name="health", daemon=True)
        self._health_thread.start()
        try:
            while not self._stop.is_set():
                handled = self._handle_pending(limit=64)
                self._run_timers()
                self._flush_pending_events()
                if loop is not None:
                    try:
                        if loop() is False:
                            self.stop(EXIT_OK, "source finished")
                    except Exception:
                        log.exception("%s: producer loop failed", self.source)
                        self.stop(EXIT_ERROR, "producer loop failed")
                elif not handled:
                    self._wait(self._next_timer_in())
            self._shutdown()
        finally:
            restore()
        return self.exit_code

    def _install_signals(self) -> Callable[[], None]:
        if threading.current_thread() is not threading.main_thread():
            return lambda: None

        def on_signal(signum: int, frame: FrameType | None) -> None:
            self.stop(EXIT_OK, f"signal {signal.Signals(signum).name}")

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

        def restore() -> None:
            for s, h in old.items():
                signal.signal(s, h)

        return restore

    def _shutdown(self) -> None:
        log.info("%s: stopping (%s)", self.source, self.stop_reason or "stop requested")
        deadline = time.monotonic() + self.drain_timeout_s
        while time.monotonic() < deadline and self._handle_pending(limit=64, draining=True):
            pass
        for hook in self._stop_hooks:
            try:
                hook()
            except Exception:
                log.exception("%s: stop hook %s failed", self.source, getattr(hook, "__name__", hook))
                if not self.exit_code:
                    self.exit_code = EXIT_ERROR
        self._flush_pending_events()
        self._publish_health()

    def _wait(self, timeout_s: float) -> None:
        with self._cv:
            if not any(len(s.inbox) for s in self._subs) and not self._stop.is_set():
                self._cv.wait(timeout=max(0.0, min(timeout_s, 0.1)))

    def _next_timer_in(self) -> float:
        if not self._timers:
            return 0.1
        return max(0.0, min(t.due for t in self._timers) - time.monotonic())

    def _run_timers(self) -> None:
        now = time.monotonic()
        for t in self._timers:
            if now >= t.due:
                t.due = max(t.due + t.period_s, now)
                try:
                    t.fn()
                except Exception:
                    log.exception("%s: timer %s failed", self.source, t.name)

    def _handle_pending(self, limit: int, draining: bool = False) -> int:
        """Handle up to ``limit`` queued messages, round-robin over the inboxes; returns how many."""
        done = 0
        while done < limit and (draining or not self._stop.is_set()):
            item = None
            with self._cv:
                n = len(self._subs)
                for i in range(n):
                    sub = self._subs[(self._rr + i) % n]
                    item = sub.inbox.pop()
                    if item is not None:
                        self._rr = (self._rr + i + 1) % n
                        self._cv.notify_all()  # room for a waiting fifo producer
                        break
            if item is None:
                break
            self._handle(item)
            done += 1
        return done

    def _handle(self, item: _Item) -> None:
        sub = item.sub
        try:
            dec = decode(item.payload, expected=sub.expected)
            msg = Message(item.key, sub.stream, dec.name, dec.batch, item.stamp, item.t_received_ns, item.payload)
            sub.handler(msg)
        except MessageError as exc:
            self._failed(sub, item, "rejected", exc.kind, str(exc), exc_info=False)
            return
        except Exception as exc:
            self._failed(sub, item, "errors", "handler_error", f"{type(exc).__name__}: {exc}", exc_info=True)
            return
        with self.stats.lock:
            sub.counters.handled += 1
            self.stats.consecutive_failures = 0
        if item.stamp is not None:
            self.stats.latency.add((time.time_ns() - item.stamp.t_pub_ns) / 1e6)

    def _failed(self, sub: _Subscription, item: _Item, counter: str, kind: str, reason: str, exc_info: bool) -> None:
        with self.stats.lock:
            setattr(sub.counters, counter, getattr(sub.counters, counter) + 1)
            self.stats.consecutive_failures += 1
            consecutive = self.stats.consecutive_failures
        event_kind = "rejected_message" if counter == "rejected" else "handler_error"
        allowed, suppressed = self._limiter.allow((sub.stream, kind))
        if allowed:
            more = f" (+{suppressed} more since last report)" if suppressed else ""
            src = item.stamp.source if item.stamp else "unknown source"
            log.warning(
                "%s: %s on %s from %s: %s%s", self.source, event_kind, item.key, src, reason, more, exc_info=exc_info
            )
            self.event(event_kind, item.key, f"{reason}{more}"[:1000], severity="warning")
        if consecutive > self.max_consecutive_failures:
            msg = f"{consecutive} consecutive messages failed; last: {reason}"
            log.error("%s: circuit breaker open: %s", self.source, msg)
            self.event("circuit_open", self.source, msg[:1000], severity="error")
            self.stop(EXIT_CIRCUIT_OPEN, "circuit breaker open")

    # -------------------------------------------------------------------------------------------- receive

    def _receive(self, sub: _Subscription) -> None:
        """Receive thread: zenoh FifoChannel -> sequence tracking -> bounded inbox."""
        while True:
            try:
                sample = sub.zsub.recv()
            except Exception:
                return
            try:
                self._on_sample(sub, sample)
            except Exception:
                log.exception("%s: receive on %s failed", self.source, sub.key)

    def _on_sample(self, sub: _Subscription, sample: zenoh.Sample) -> None:
        t_recv = time.time_ns()
        if sample.kind != zenoh.SampleKind.PUT:
            return
        att = sample.attachment
        stamp = Stamp.from_bytes(att.to_bytes() if att is not None else None)
        key = str(sample.key_expr)
        c = sub.counters
        with self.stats.lock:
            c.received += 1
        if stamp is not None:
            obs = self.tracker.observe(stamp.source, key, stamp.seq, stamp.epoch)
            if obs.result is SeqResult.GAP:
                with self.stats.lock:
                    c.gaps += obs.missing
                    c.gap_events += 1
                allowed, suppressed = self._limiter.allow((sub.stream, "gap"))
                if allowed:
                    more = f" (+{suppressed} more gaps since last report)" if suppressed else ""
                    text = f"{obs.missing} message(s) from {stamp.source} missing before seq {stamp.seq}{more}"
                    log.warning("%s: gap on %s: %s", self.source, key, text)
                    self.event("sequence_gap", key, text, severity="warning")
            elif obs.result is SeqResult.LATE:
                with self.stats.lock:
                    c.gaps -= 1
            elif obs.result is SeqResult.DUPLICATE:
                with self.stats.lock:
                    c.duplicates += 1
                return
            elif obs.result is SeqResult.RESET:
                with self.stats.lock:
                    c.resets += 1
                log.info("%s: %s restarted publishing on %s", self.source, stamp.source, key)
        item = _Item(sub, key, sample.payload.to_bytes(), stamp, t_recv)
        if sub.inbox.put(item, self._stop):
            with self.stats.lock:
                c.queue_dropped += 1

    # ------------------------------------------------------------------------------------ events / health

    def _publish_events(self, events: list[messages.Event]) -> None:
        if self._events_pub is None or not events:
            return
        try:
            self._events_pub.put(messages.events_table(events, self.keys.bridge, self.keys.camera, self.name))
        except Exception:
            log.exception("%s: cannot publish events", self.source)

    def _flush_pending_events(self) -> None:
        events: list[messages.Event] = []
        while self._pending_events:
            events.append(self._pending_events.popleft())
        self._publish_events(events)

    def _publish_failed(self, pub: MessagePublisher, exc: Exception) -> None:
        with self.stats.lock:
            self.stats.publish_errors += 1
        allowed, suppressed = self._limiter.allow(("publish", pub.key))
        if allowed:
            log.warning("%s: publish on %s failed: %s (+%d suppressed)", self.source, pub.key, exc, suppressed)

    def queue_depth(self) -> int:
        with self._cv:
            return sum(len(s.inbox) for s in self._subs)

    def health_row(self) -> dict[str, Any]:
        return self.stats.row(self.queue_depth(), extra={"stopping": self._stop.is_set()})

    def _publish_health(self) -> None:
        if self._health_pub is None:
            return
        try:
            self._health_pub.put(messages.health_batch(self.health_row()))
        except Exception:
            log.exception("%s: cannot publish health", self.source)

    def _health_loop(self) -> None:
        while not self._stop.wait(self.health_period_s):
            self._publish_health()
