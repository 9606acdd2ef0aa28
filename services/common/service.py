"""The service loop: session, liveliness, subscriptions with receive threads, one worker for handlers and
timers, events, health, circuit breaker, clean shutdown (see :mod:`bridgecam.common.runtime`)."""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from types import FrameType, TracebackType
from typing import Any, Self

import zenoh
import zenoh.ext as zext

from bridgecam.common.health import HealthStats
from bridgecam.common.inbox import Handler, Message, _Inbox, _Item, _Subscription, _Timer
from bridgecam.common.logutil import RateLimiter, default_instance
from bridgecam.common.publisher import MessagePublisher, ServiceError
from bridgecam.common.qos import QOS, StreamQos
from bridgecam.common.stamps import SeqResult, SeqTracker, Stamp
from bridgecam.schemas import messages
from bridgecam.schemas.codec import MessageError, decode
from bridgecam.schemas.keys import STREAM_SCHEMA, Keys, validate_id

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_CIRCUIT_OPEN = 3


# --------------------------------------------------------------------------------------------- Service


class ServiceWatch:
    """The live instances of one service, from their liveliness tokens (:meth:`Service.watch_service`)."""

    def __init__(self) -> None:
        self._live: set[str] = set()
        self._lock = threading.Lock()
        self.seen = threading.Event()  # set once any instance has been seen

    def on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live.add(key)
                self.seen.set()
            else:
                self._live.discard(key)

    @property
    def alive(self) -> bool:
        with self._lock:
            return bool(self._live)


@dataclass(eq=False)
class _CamSubscription(_Subscription):
    cam: Camera | None = None  # the camera this subscription counts for (its health record, its events)


class Camera:
    """The per-camera part of a service: keys, health counters, liveliness token, health and events publishers.

    A service serves one camera (a site) or several (a central compensate or store: one process, one session,
    one worker for many cameras). Everything a camera's users see is this camera's own: its token
    ``bridgecam/<b>/<c>/@live/<service>/<instance>``, its health record on ``.../health/<service>`` counting
    only its subscriptions, its events on ``.../events``. It is also what a :class:`MessagePublisher` counts
    its published messages on (the attributes ``session``, ``stats``, ``stopping``, ``_publish_failed``).
    """

    def __init__(self, svc: Service, keys: Keys) -> None:
        self.svc = svc
        self.keys = keys
        self.stats = HealthStats(keys.bridge, keys.camera, svc.name, svc.instance)
        self.token: Any = None
        self.health_pub: MessagePublisher | None = None
        self.events_pub: MessagePublisher | None = None
        self.health_extras: list[Callable[[], dict[str, Any]]] = []

    @property
    def session(self) -> zenoh.Session:
        return self.svc.session

    @property
    def stopping(self) -> bool:
        return self.svc.stopping

    def _publish_failed(self, pub: MessagePublisher, exc: Exception) -> None:
        with self.stats.lock:
            self.stats.publish_errors += 1
        self.svc._publish_failed_log(pub, exc)


class Service:
    """One service process: a Zenoh session plus the worker that runs its handlers, for one camera or several.

    Parameters
    ----------
    name : str
        Service name (``capture``, ``detect``, ...): a valid id.
    keys : Keys or sequence of Keys
        Bridge and camera key space; several (distinct) for a service serving many cameras from one process
        (:class:`Camera`: a token, health record and events per camera). The first is :attr:`keys`, the
        default camera of every method.
    conf : zenoh.Config
        From :func:`bridgecam.common.zconfig.zenoh_config`.
    instance : str, optional
        Instance id (default ``<host>-<pid>``).
    health_period_s : float
        Period of health records (default 2 s).
    max_consecutive_failures : int
        Circuit breaker: stop after more than this many messages in a row were rejected or failed (in a row
        over every camera: one camera's bad stream among good ones does not stop the others).
    drain_timeout_s : float
        On stop, at most this long is spent handling what is still queued.
    reject_log_period_s : float
        Rate limit of reject / error logs and events per stream and kind.
    """

    def __init__(
        self,
        name: str,
        keys: Keys | Sequence[Keys],
        conf: zenoh.Config,
        *,
        instance: str | None = None,
        health_period_s: float = 2.0,
        max_consecutive_failures: int = 1000,
        drain_timeout_s: float = 2.0,
        reject_log_period_s: float = 5.0,
        announce_on_run: bool = False,
    ) -> None:
        self.name = validate_id(name, "service")
        # True: the liveliness token ("ready") is declared when :meth:`run` starts, after every subscription of
        # the service exists, so a producer that waits for it loses nothing to a subscriber not yet declared
        self.announce_on_run = announce_on_run
        self.instance = validate_id(instance or default_instance(), "instance")
        all_keys = [keys] if isinstance(keys, Keys) else list(keys)
        if not all_keys:
            raise ServiceError(f"{name}: no camera to serve")
        if len(set(all_keys)) != len(all_keys):
            raise ServiceError(f"{name}: a camera is given twice: {[k.base for k in all_keys]}")
        self.keys = all_keys[0]
        self.conf = conf
        self.health_period_s = health_period_s
        self.max_consecutive_failures = max_consecutive_failures
        self.drain_timeout_s = drain_timeout_s
        self.source = f"{self.name}/{self.instance}"
        self.epoch = time.time_ns()
        self.cameras: dict[Keys, Camera] = {k: Camera(self, k) for k in all_keys}
        self.stats = self.cameras[self.keys].stats  # the first camera's (the only one of a one-camera service)
        self.tracker = SeqTracker()
        self.exit_code = EXIT_OK
        self.stop_reason = ""
        self._stop = threading.Event()
        self._cv = threading.Condition()
        self._subs: list[_CamSubscription] = []
        self._ready: deque[_CamSubscription] = deque()  # subscriptions with queued items, in turn (under _cv)
        self._in_ready: set[int] = set()  # id() of the subscriptions in _ready
        self._pubs: list[MessagePublisher] = []
        self._watches: list[Any] = []  # liveliness subscribers of watch_service
        self._timers: list[_Timer] = []
        self._stop_hooks: list[Callable[[], None]] = []
        self._limiter = RateLimiter(reject_log_period_s)
        self._pending_events: deque[tuple[Keys, messages.Event]] = deque(maxlen=1000 * len(all_keys))
        self._consecutive_failures = 0  # over every camera (the circuit breaker's)
        self._session: zenoh.Session | None = None
        self._health_thread: threading.Thread | None = None
        self._closed = False

    def camera(self, keys: Keys | None = None) -> Camera:
        """The served camera of ``keys`` (default the first)."""
        try:
            return self.cameras[self.keys if keys is None else keys]
        except KeyError:
            raise ServiceError(f"{self.source}: camera {keys} is not served here") from None

    # ------------------------------------------------------------------------------------------ lifecycle

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise ServiceError("the session is not open: use 'with Service(...) as svc'")
        return self._session

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def _token(self) -> Any:  # the first camera's (kept for callers of the one-camera service)
        return self.cameras[self.keys].token

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def open(self) -> None:
        """Open the session, declare the tokens, health and events (of every camera).

        No start-up deadline (DESIGN.md rule 14): a client waits for its router as long as it takes, with
        Zenoh's own connect retry (``connect/timeout_ms = -1``, ``exit_on_failure = false``, set by
        :func:`~bridgecam.common.zconfig.zenoh_config`); peers are known to be up from their liveliness tokens
        (:meth:`wait_for_service`), not from a sleep.
        """
        try:
            self._session = zenoh.open(self.conf)
        except Exception as exc:
            raise ServiceError(f"{self.source}: cannot open zenoh session: {exc}") from None
        if not self.announce_on_run:
            self._announce()
        for cam in self.cameras.values():
            cam.health_pub = self.publisher("health", key=cam.keys.health(self.name), keys=cam.keys)
            cam.events_pub = self.publisher("events", keys=cam.keys)
        more = f" (+{len(self.cameras) - 1} more cameras)" if len(self.cameras) > 1 else ""
        log.info(
            "%s: session %s open, token %s%s",
            self.source,
            self.session.info.zid(),
            self.keys.live(self.name, self.instance),
            more,
        )

    def watch_service(self, service: str, keys: Keys | None = None) -> ServiceWatch:
        """Follow the liveliness tokens of ``service`` (any instance, this camera: ``keys``, default the first)
        for the life of this service: :attr:`ServiceWatch.alive` says whether one exists now."""
        w = ServiceWatch()
        k = self.keys if keys is None else keys
        sub = self.session.liveliness().declare_subscriber(k.live(service), w.on_token, history=True)
        self._watches.append(sub)
        return w

    def wait_for_service(self, service: str, timeout_s: float | None = None, keys: Keys | None = None) -> bool:
        """Wait until a liveliness token of ``service`` (any instance, this camera: ``keys``, default the first)
        exists — as long as it takes when ``timeout_s`` is None, or until this service is stopped. Returns
        whether it appeared."""
        w = ServiceWatch()
        k = self.keys if keys is None else keys
        sub = self.session.liveliness().declare_subscriber(k.live(service), w.on_token, history=True)
        try:
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while not w.seen.wait(0.05):
                if self._stop.is_set() or (deadline is not None and time.monotonic() > deadline):
                    return w.seen.is_set()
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
        for w in self._watches:
            try:
                w.undeclare()
            except Exception as exc:
                log.debug("undeclare liveliness subscriber: %s", exc)
        for cam in self.cameras.values():
            if cam.token is not None:
                try:
                    cam.token.undeclare()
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

    def publisher(
        self, stream: str, *, key: str | None = None, qos: StreamQos | None = None, keys: Keys | None = None
    ) -> MessagePublisher:
        """Declare a publisher of ``stream`` (a key of :data:`QOS`) on ``key`` (default: the camera's, ``keys``,
        default the first); its messages are counted in that camera's health record."""
        if stream not in STREAM_SCHEMA:
            raise ServiceError(f"unknown stream {stream!r}; one of {sorted(STREAM_SCHEMA)}")
        cam = self.camera(keys)
        q = qos or QOS[stream]
        k = key or (cam.keys.health(self.name) if stream == "health" else cam.keys.stream(stream))
        pub = MessagePublisher(cam, k, stream, STREAM_SCHEMA[stream], q, self.source, self.epoch)  # type: ignore[arg-type]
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
        keys: Keys | None = None,
    ) -> None:
        """Subscribe ``handler`` to ``stream`` (on ``key``, default the camera's, ``keys``, default the first;
        wildcards allowed), counted in that camera's health record.

        ``expected`` are the schema names accepted (default the stream's schema; ``"*"`` any registered
        one, e.g. for a store subscribed to ``bridgecam/b/c/**``). ``history`` asks the publishers' caches
        of advanced streams for what they still hold when this subscriber starts (late joiner).
        """
        if stream not in STREAM_SCHEMA:
            raise ServiceError(f"unknown stream {stream!r}; one of {sorted(STREAM_SCHEMA)}")
        cam = self.camera(keys)
        q = qos or QOS[stream]
        k = key or cam.keys.stream(stream)
        if expected == "*":
            exp: frozenset[str] | None = None
        elif expected is None:
            exp = frozenset({STREAM_SCHEMA[stream]})
        else:
            exp = frozenset({expected} if isinstance(expected, str) else expected)
        sub = _CamSubscription(
            k, stream, handler, exp, q, _Inbox(q.inbox, q.capacity, self._cv), cam.stats.stream(stream), cam=cam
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
        with self._cv:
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

    def event(
        self,
        kind: str,
        subject: str,
        message: str,
        severity: str = "info",
        seq: int = -1,
        t_ns: int | None = None,
        keys: Keys | None = None,
    ) -> None:
        """Publish one ``events`` record on the camera's events (``keys``, default the first) — from the worker
        thread; other threads queue it.

        ``t_ns`` (default now): an event found in a frame's data carries that frame's capture time, so the
        same frame processed again (a restarted service replaying its input) gives the same row, which the
        store keeps once.
        """
        ev = messages.Event(kind, subject, message, severity, seq, time.time_ns() if t_ns is None else int(t_ns))
        self._emit(self.camera(keys).keys, ev)

    def publish_event(self, ev: messages.Event, keys: Keys | None = None) -> None:
        """Publish one whole ``events`` row on the camera's events (``keys``, default the first), e.g. an alarm
        transition with its alarm fields (bridgecam.compensate.alarms.AlarmEvent.event); ``t_ns == 0`` is
        stamped now."""
        if not ev.t_ns:
            ev = replace(ev, t_ns=time.time_ns())
        self._emit(self.camera(keys).keys, ev)

    def _emit(self, keys: Keys, ev: messages.Event) -> None:
        if threading.current_thread() is self._worker_thread:
            self._publish_events([ev], keys)
        else:
            self._pending_events.append((keys, ev))

    # -------------------------------------------------------------------------------------------- running

    _worker_thread: threading.Thread | None = None

    def _announce(self) -> None:
        for cam in self.cameras.values():
            cam.token = self.session.liveliness().declare_token(cam.keys.live(self.name, self.instance))

    def run(self, loop: Callable[[], bool | None] | None = None) -> int:
        """Run the worker on this thread until stopped; returns the exit code.

        ``loop`` (optional, e.g. capture's read-and-publish) is called repeatedly between messages; it
        returning False stops the service normally (end of the source). SIGINT/SIGTERM stop it when
        ``run`` is called on the main thread.
        """
        self._worker_thread = threading.current_thread()
        if self._token is None:
            self._announce()  # announce_on_run: every subscription is declared by now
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
            if not self._ready and not self._stop.is_set():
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

    def _mark_ready(self, sub: _CamSubscription) -> None:
        """Put ``sub`` in the turn of subscriptions with queued items (called with ``_cv`` held)."""
        if id(sub) not in self._in_ready:
            self._in_ready.add(id(sub))
            self._ready.append(sub)
            self._cv.notify_all()

    def _handle_pending(self, limit: int, draining: bool = False) -> int:
        """Handle up to ``limit`` queued messages, one per subscription with queued items in turn (round-robin
        over the subscriptions, so over the cameras of a many-camera service: each one's inbox waits behind
        itself only, and finding the next one costs the same with 1 or 1,000 subscriptions); returns how many."""
        done = 0
        while done < limit and (draining or not self._stop.is_set()):
            item = None
            with self._cv:
                while self._ready:
                    sub = self._ready.popleft()
                    item = sub.inbox.pop()
                    if item is not None and len(sub.inbox):
                        self._ready.append(sub)  # more queued: its next turn after the others'
                    else:
                        self._in_ready.discard(id(sub))
                    if item is not None:
                        self._cv.notify_all()  # room for a waiting fifo producer
                        break
            if item is None:
                break
            self._handle(item)
            done += 1
        return done

    def _handle(self, item: _Item) -> None:
        sub = item.sub
        stats = sub.cam.stats if isinstance(sub, _CamSubscription) and sub.cam is not None else self.stats
        try:
            dec = decode(item.payload, expected=sub.expected)
            msg = Message(
                item.key,
                sub.stream,
                dec.name,
                dec.batch,
                item.stamp,
                item.t_received_ns,
                item.payload,
                item.t_queued_ns,
            )
            sub.handler(msg)
        except MessageError as exc:
            self._failed(sub, item, "rejected", exc.kind, str(exc), exc_info=False)
            return
        except Exception as exc:
            self._failed(sub, item, "errors", "handler_error", f"{type(exc).__name__}: {exc}", exc_info=True)
            return
        with stats.lock:
            sub.counters.handled += 1
            stats.consecutive_failures = 0
        self._consecutive_failures = 0
        if item.stamp is not None:
            stats.latency.add((time.time_ns() - item.stamp.t_pub_ns) / 1e6)

    def _cam_of(self, sub: _Subscription) -> Camera:
        cam = sub.cam if isinstance(sub, _CamSubscription) else None
        return cam if cam is not None else self.cameras[self.keys]

    def _failed(self, sub: _Subscription, item: _Item, counter: str, kind: str, reason: str, exc_info: bool) -> None:
        cam = self._cam_of(sub)
        with cam.stats.lock:
            setattr(sub.counters, counter, getattr(sub.counters, counter) + 1)
            cam.stats.consecutive_failures += 1
        self._consecutive_failures += 1
        consecutive = self._consecutive_failures
        event_kind = "rejected_message" if counter == "rejected" else "handler_error"
        allowed, suppressed = self._limiter.allow((sub.key, sub.stream, kind))
        if allowed:
            more = f" (+{suppressed} more since last report)" if suppressed else ""
            src = item.stamp.source if item.stamp else "unknown source"
            log.warning(
                "%s: %s on %s from %s: %s%s", self.source, event_kind, item.key, src, reason, more, exc_info=exc_info
            )
            self.event(event_kind, item.key, f"{reason}{more}"[:1000], severity="warning", keys=cam.keys)
        if consecutive > self.max_consecutive_failures:
            msg = f"{consecutive} consecutive messages failed; last: {reason}"
            log.error("%s: circuit breaker open: %s", self.source, msg)
            self.event("circuit_open", self.source, msg[:1000], severity="error", keys=cam.keys)
            self.stop(EXIT_CIRCUIT_OPEN, "circuit breaker open")

    # -------------------------------------------------------------------------------------------- receive

    def _receive(self, sub: _CamSubscription) -> None:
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

    def _on_sample(self, sub: _CamSubscription, sample: zenoh.Sample) -> None:
        t_recv = time.time_ns()
        if sample.kind != zenoh.SampleKind.PUT:
            return
        att = sample.attachment
        stamp = Stamp.from_bytes(att.to_bytes() if att is not None else None)
        key = str(sample.key_expr)
        c = sub.counters
        cam = self._cam_of(sub)
        lock = cam.stats.lock
        with lock:
            c.received += 1
        if stamp is not None:
            obs = self.tracker.observe(stamp.source, key, stamp.seq, stamp.epoch)
            if obs.result is SeqResult.GAP:
                with lock:
                    c.gaps += obs.missing
                    c.gap_events += 1
                allowed, suppressed = self._limiter.allow((sub.key, sub.stream, "gap"))
                if allowed:
                    more = f" (+{suppressed} more gaps since last report)" if suppressed else ""
                    text = f"{obs.missing} message(s) from {stamp.source} missing before seq {stamp.seq}{more}"
                    log.warning("%s: gap on %s: %s", self.source, key, text)
                    self.event("sequence_gap", key, text, severity="warning", keys=cam.keys)
            elif obs.result is SeqResult.LATE:
                with lock:
                    c.gaps -= 1
            elif obs.result is SeqResult.DUPLICATE:
                with lock:
                    c.duplicates += 1
                return
            elif obs.result is SeqResult.RESET:
                with lock:
                    c.resets += 1
                log.info("%s: %s restarted publishing on %s", self.source, stamp.source, key)
        item = _Item(sub, key, sample.payload.to_bytes(), stamp, t_recv)
        dropped = sub.inbox.put(item, self._stop)  # a full ring drops the oldest of the same source (inbox.py)
        with self._cv:
            self._mark_ready(sub)
        if dropped:
            with lock:
                c.queue_dropped += 1
            allowed, suppressed = self._limiter.allow((sub.key, sub.stream, "queue_dropped"))
            if allowed:
                more = f" (+{suppressed} more since last report)" if suppressed else ""
                src = stamp.source if stamp is not None else key
                log.warning("%s: inbox of %s full for %s: dropped its oldest%s", self.source, key, src, more)

    # ------------------------------------------------------------------------------------ events / health

    def _publish_events(self, events: list[messages.Event], keys: Keys | None = None) -> None:
        cam = self.camera(keys)
        keys = cam.keys
        if cam.events_pub is None or not events:
            return
        try:
            cam.events_pub.put(messages.events_table(events, keys.bridge, keys.camera, self.name))
        except Exception:
            log.exception("%s: cannot publish events of %s", self.source, keys.base)

    def _flush_pending_events(self) -> None:
        if not self._pending_events:
            return
        by_cam: dict[Keys, list[messages.Event]] = {}
        while self._pending_events:
            keys, ev = self._pending_events.popleft()
            by_cam.setdefault(keys, []).append(ev)
        for keys, events in by_cam.items():
            self._publish_events(events, keys)

    def _publish_failed(self, pub: MessagePublisher, exc: Exception) -> None:
        self.cameras[self.keys]._publish_failed(pub, exc)

    def _publish_failed_log(self, pub: MessagePublisher, exc: Exception) -> None:
        allowed, suppressed = self._limiter.allow(("publish", pub.key))
        if allowed:
            log.warning("%s: publish on %s failed: %s (+%d suppressed)", self.source, pub.key, exc, suppressed)

    def queue_depth(self, keys: Keys | None = None) -> int:
        """Messages queued in the inboxes (of camera ``keys``; None: of every camera)."""
        with self._cv:
            return sum(len(s.inbox) for s in self._subs if keys is None or self._cam_of(s).keys == keys)

    def add_health(self, fn: Callable[[], dict[str, Any]], keys: Keys | None = None) -> None:
        """Add ``fn()``'s counters to the ``extra`` of the health records of camera ``keys`` (None: of every
        camera served, e.g. capture's spool or the store's own counters)."""
        for cam in self.cameras.values() if keys is None else [self.camera(keys)]:
            cam.health_extras.append(fn)

    def dropped_by_source(self, keys: Keys | None = None) -> dict[str, dict[str, int]]:
        """Ring-inbox drops per stream and source (of camera ``keys``; None: every camera): a flood is charged
        to the publisher that sent it."""
        out: dict[str, dict[str, int]] = {}
        with self._cv:
            for sub in self._subs:
                if keys is not None and self._cam_of(sub).keys != keys:
                    continue
                per = out.setdefault(sub.stream, {})
                for src, n in sub.inbox.dropped_by_source.items():
                    per[src] = per.get(src, 0) + n
        return {k: v for k, v in out.items() if v}

    def health_row(self, keys: Keys | None = None) -> dict[str, Any]:
        """The health record of camera ``keys`` (default the first): its own subscriptions' counters."""
        cam = self.camera(keys)
        extra: dict[str, Any] = {
            "stopping": self._stop.is_set(),
            "dropped_by_source": self.dropped_by_source(cam.keys),
        }
        if len(self.cameras) > 1:
            extra["cameras_served"] = len(self.cameras)
        for fn in cam.health_extras:
            extra.update(fn())
        return cam.stats.row(self.queue_depth(cam.keys), extra=extra)

    def _publish_health(self) -> None:
        for cam in self.cameras.values():
            if cam.health_pub is None:
                continue
            try:
                cam.health_pub.put(messages.health_batch(self.health_row(cam.keys)))
            except Exception:
                log.exception("%s: cannot publish health of %s", self.source, cam.keys.base)

    def _health_loop(self) -> None:
        while not self._stop.wait(self.health_period_s):
            self._publish_health()
