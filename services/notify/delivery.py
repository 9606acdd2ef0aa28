"""Delivery of notifications to sinks, with retries and exponential back-off, and a dead-letter file.

:func:`retry_delays` is the schedule (pure). :class:`Courier` owns one sink: a bounded queue drained by its own
thread, so a slow or dead endpoint never holds the service's worker nor the other sinks. A failed attempt is
retried after the next delay of the schedule; a notification that still fails after the last attempt, or whose
failure is permanent (an HTTP 4xx other than 408/429: retrying cannot help), is appended to the dead-letter
file (JSON lines, fsynced) with the reason, and counted. Sinks: :class:`WebhookSink` (HTTP POST of the JSON body,
``urllib``), :class:`SmtpSink` (``smtplib``); the Zenoh sink lives in ``service.py`` (it needs the session).
"""

from __future__ import annotations

import json
import logging
import os
import smtplib
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from bridgecam.notify import message
from bridgecam.notify.episodes import Notification

log = logging.getLogger(__name__)


def retry_delays(attempts: int, initial_s: float, max_s: float, factor: float = 2.0) -> list[float]:
    """Waits between ``attempts`` tries: ``initial_s``, then ×``factor`` each time, capped at ``max_s``.

    ``retry_delays(5, 1, 5) == [1, 2, 4, 5]``: one fewer than the attempts (none after the last).
    """
    if attempts < 1:
        raise ValueError("attempts must be >= 1")
    return [min(initial_s * factor**k, max_s) for k in range(attempts - 1)]


def redact(url: str) -> str:
    """``url`` without credentials and query (tokens often travel there), for logs and the dead-letter file."""
    parts = urllib.parse.urlsplit(url)
    host = parts.hostname or ""
    netloc = f"{host}:{parts.port}" if parts.port else host
    return urllib.parse.urlunsplit((parts.scheme, netloc, parts.path, "", ""))


class DeliveryError(RuntimeError):
    """One attempt failed; ``permanent`` when retrying cannot help."""

    def __init__(self, reason: str, permanent: bool = False) -> None:
        super().__init__(reason)
        self.permanent = permanent


class Sink(Protocol):
    name: str

    def send(self, n: Notification) -> None:
        """Deliver once or raise :class:`DeliveryError`."""


@dataclass
class WebhookSink:
    """HTTP POST of :func:`bridgecam.notify.message.body` as JSON; success is any 2xx answer."""

    url: str
    timeout_s: float = 5.0
    name: str = ""

    def __post_init__(self) -> None:
        self.name = self.name or f"webhook {redact(self.url)}"

    def send(self, n: Notification) -> None:
        data = json.dumps(message.body(n), sort_keys=True).encode()
        req = urllib.request.Request(
            self.url,
            data=data,
            method="POST",
            headers={"Content-Type": "application/json", "Idempotency-Key": n.dedup_key, "User-Agent": "bridgecam"},
        )
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                resp.read()
        except urllib.error.HTTPError as exc:
            permanent = 400 <= exc.code < 500 and exc.code not in (408, 429)
            raise DeliveryError(f"HTTP {exc.code} {exc.reason}", permanent=permanent) from None
        except (urllib.error.URLError, OSError, TimeoutError) as exc:
            reason = getattr(exc, "reason", exc)
            raise DeliveryError(f"{type(exc).__name__}: {reason}") from None


@dataclass
class SmtpSink:
    """One e-mail per notification over SMTP (optional STARTTLS and login)."""

    host: str
    port: int
    sender: str
    recipients: list[str]
    starttls: bool = False
    user: str | None = None
    password: str | None = None
    timeout_s: float = 10.0
    name: str = ""

    def __post_init__(self) -> None:
        self.name = self.name or f"smtp {self.host}:{self.port}"

    def send(self, n: Notification) -> None:
        msg = message.email(n, self.sender, self.recipients)
        try:
            with smtplib.SMTP(self.host, self.port, timeout=self.timeout_s) as smtp:
                if self.starttls:
                    smtp.starttls()
                if self.user:
                    smtp.login(self.user, self.password or "")
                refused = smtp.send_message(msg)
        except smtplib.SMTPRecipientsRefused as exc:
            raise DeliveryError(f"recipients refused: {sorted(exc.recipients)}", permanent=True) from None
        except smtplib.SMTPAuthenticationError as exc:
            raise DeliveryError(f"authentication failed: {exc.smtp_code}", permanent=True) from None
        except (smtplib.SMTPException, OSError) as exc:
            raise DeliveryError(f"{type(exc).__name__}: {exc}") from None
        if refused:
            log.warning("notify: %s refused %s", self.name, sorted(refused))


class DeadLetters:
    """Append-only JSON-lines file of notifications that could not be delivered (thread-safe)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self.count = 0

    def add(self, sink: str, n: Notification, reason: str, attempts: int) -> None:
        row = {
            "sink": sink,
            "reason": reason,
            "attempts": attempts,
            "t_ns": time.time_ns(),
            "notification": n.to_json(),
        }
        with self._lock:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a", encoding="utf-8") as f:
                f.write(json.dumps(row, sort_keys=True) + "\n")
                f.flush()
                os.fsync(f.fileno())
            self.count += 1

    def read(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        return [json.loads(line) for line in self.path.read_text(encoding="utf-8").splitlines() if line.strip()]


@dataclass
class CourierStats:
    delivered: int = 0
    attempts: int = 0
    retries: int = 0
    dead_lettered: int = 0
    last_error: str = ""


@dataclass
class Courier:
    """Delivers to one sink on its own thread: in order, retried on :func:`retry_delays`, else dead-lettered.

    ``sleep(seconds, stop_event)`` waits between attempts (the default is the stop event's wait, so stopping
    interrupts a back-off at once).
    """

    sink: Sink
    dead: DeadLetters
    delays: list[float]
    capacity: int = 1000
    sleep: Callable[[float, threading.Event], bool] = field(default=lambda s, ev: ev.wait(s))
    stats: CourierStats = field(default_factory=CourierStats)
    _q: deque[Notification] = field(default_factory=deque)
    _cv: threading.Condition = field(default_factory=threading.Condition)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _busy: bool = False

    def start(self) -> Courier:
        self._thread = threading.Thread(target=self._run, name=f"courier-{self.sink.name}", daemon=True)
        self._thread.start()
        return self

    def put(self, n: Notification) -> None:
        """Queue ``n``; when the queue is full the oldest is dead-lettered (counted), never silently lost."""
        dropped = None
        with self._cv:
            if len(self._q) >= self.capacity:
                dropped = self._q.popleft()
            self._q.append(n)
            self._cv.notify_all()
        if dropped is not None:
            self._dead(dropped, "queue full", 0)

    def pending(self) -> int:
        with self._cv:
            return len(self._q) + (1 if self._busy else 0)

    def drain(self, timeout_s: float) -> bool:
        """Wait until everything queued was delivered or dead-lettered; returns whether it was."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._q or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.1))
        return True

    def stop(self, drain_s: float = 5.0) -> None:
        """Deliver what is queued for at most ``drain_s``, then dead-letter the rest (reason ``stopped``)."""
        self.drain(drain_s)
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=self.sink_timeout() + 1.0)
        with self._cv:
            rest = list(self._q)
            self._q.clear()
        for n in rest:
            self._dead(n, "stopped before delivery", 0)

    def sink_timeout(self) -> float:
        return float(getattr(self.sink, "timeout_s", 5.0))

    def _dead(self, n: Notification, reason: str, attempts: int) -> None:
        self.stats.dead_lettered += 1
        log.error(
            "notify: %s: %s %s not delivered after %d attempt(s): %s",
            self.sink.name,
            n.type,
            n.episode,
            attempts,
            reason,
        )
        self.dead.add(self.sink.name, n, reason, attempts)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._stop.is_set():
                    self._cv.wait(0.5)
                if self._stop.is_set():
                    return
                n = self._q.popleft()
                self._busy = True
            try:
                self._deliver(n)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def _deliver(self, n: Notification) -> None:
        attempt = 0
        while True:
            attempt += 1
            self.stats.attempts += 1
            try:
                self.sink.send(n)
            except DeliveryError as exc:
                self.stats.last_error = str(exc)
                if exc.permanent or attempt > len(self.delays):
                    self._dead(n, str(exc), attempt)
                    return
                delay = self.delays[attempt - 1]
                log.warning("notify: %s: attempt %d failed (%s); retry in %.1f s", self.sink.name, attempt, exc, delay)
                self.stats.retries += 1
                if self.sleep(delay, self._stop):
                    self._dead(n, f"stopped while retrying: {exc}", attempt)
                    return
                continue
            except Exception as exc:  # a bug in a sink must not kill the courier
                log.exception("notify: %s: unexpected failure", self.sink.name)
                self._dead(n, f"{type(exc).__name__}: {exc}", attempt)
                return
            self.stats.delivered += 1
            log.info("notify: %s: delivered %s %s", self.sink.name, n.type, n.episode)
            return
