"""Capture's outbox: sends its frame messages through the on-disk spool, live while the central consumers are
reachable, spooled while they are not, replayed in order when they are back (issue 10 §5). Pure (no Zenoh):
the service gives it a ``send`` function and tells it, at each pump, whether the consumers are reachable.

See :mod:`bridgecam.capture.spool` for the spool itself (bounds, drop policy, tail window, restarts).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from bridgecam.capture.spool import Spool, SpoolRecord

log = logging.getLogger(__name__)

__all__ = ["Outbox", "SpoolEvent"]


@dataclass(frozen=True)
class SpoolEvent:
    """What the service publishes as an ``events`` record: a cut noticed, a backlog sent, messages dropped."""

    kind: str  # "spool" (cut noticed / caught up) or "spool_dropped"
    message: str
    severity: str
    seq: int  # the frame it happened at (-1 unknown)


class Outbox:
    """Live / spooling / replaying, decided at each :meth:`pump` from whether the consumers are reachable.

    Parameters
    ----------
    spool : the on-disk spool every message goes through.
    send : publishes one record; returns False when it was refused (the record stays, sent again later).
    on_event : receives the :class:`SpoolEvent` s to publish.
    clock : monotonic seconds.
    resend_s : go-back-N: once the consumer has reported no progress for this long while frames after the last
        one it reported were sent, those are sent again (:meth:`Spool.rewind_after`). "Reachable" is only what
        this end knows: after a link returns, a subscriber that is not the consumer (the view) can be matched,
        and the consumer's liveliness token known, before the consumer's own subscription has reached this
        end, and what is sent meanwhile is lost on the way.
    """

    def __init__(
        self,
        spool: Spool,
        send: Callable[[SpoolRecord], bool],
        on_event: Callable[[SpoolEvent], None],
        clock: Callable[[], float] = time.monotonic,
        resend_s: float = 4.0,
    ) -> None:
        self.spool = spool
        self._send = send
        self._on_event = on_event
        self._clock = clock
        self.linked = True
        self.replaying = spool.pending > 0  # a reopened spool: its backlog goes first
        self._t_cut: float | None = None
        self.t_back: float | None = None
        self._last_seq = -1
        self._dropped_reported = spool.counters.dropped
        self._cut_rewound = 0
        self.cuts = 0
        self.send_failures = 0
        self.spooled = 0  # records written while the consumers were unreachable or a backlog was being sent
        self.resend_s = float(resend_s)
        self.sent_seq = -1  # the highest frame sent
        self._acked = -1  # the highest frame the consumer reported processed
        self._t_progress = clock()  # when it last advanced, or when a resend or a return restarted the wait
        self.resends = 0  # go-back-N rewinds
        self.resent = 0  # records they put back
        # after a return, one probe: the first new frame goes alone until the consumer reports it processed
        self._probing = False
        self._probe_seq: int | None = None
        self.probes = 0  # returns that waited on a probe

    def put(self, record: SpoolRecord) -> None:
        """Write ``record`` behind everything queued (it is sent by :meth:`pump`)."""
        self.spool.append(record)
        if self.replaying or not self.linked:
            self.spooled += 1
        self._last_seq = max(self._last_seq, record.frame_seq)
        dropped = self.spool.counters.dropped
        if dropped > self._dropped_reported:
            c = self.spool.counters
            self._on_event(
                SpoolEvent(
                    "spool_dropped",
                    f"spool full ({self.spool.max_bytes} bytes): {dropped - self._dropped_reported} unsent messages "
                    f"dropped (oldest segment first); {c.dropped} messages, {c.dropped_frames} frames dropped in all",
                    "warning",
                    record.frame_seq,
                )
            )
            self._dropped_reported = dropped

    def pump(
        self, linked: bool, until: float | None = None, max_seq: int | None = None, acked: int | None = None
    ) -> int:
        """Send what is queued, in order, while ``linked`` — until everything is sent, or until the monotonic
        time ``until`` once at least one record went (so a paced source keeps its rate while it replays), or
        until the next record's frame is past ``max_seq`` (flow control: how far ahead of the consumer's
        progress capture may be; None: no limit). ``acked``: the last frame the consumer reported processed
        (None: it reports nothing to go by; no resend). Returns how many were sent. A change of ``linked`` is
        noticed here: a cut rewinds the spool over its tail window (:meth:`Spool.rewind`); a return starts the
        replay; no progress for ``resend_s`` sends again what went after ``acked``."""
        now = self._clock()
        if acked is not None and acked > self._acked:
            self._acked, self._t_progress = acked, now
        if not linked:
            if self.linked:
                self.linked = False
                self.cuts += 1
                self._t_cut = now
                self._cut_rewound = self.spool.rewind()
                self.replaying = True
                self._on_event(
                    SpoolEvent(
                        "spool",
                        f"central consumers unreachable after frame {self._last_seq}: spooling to {self.spool.dir} "
                        f"(up to {self.spool.max_bytes} bytes); the last {self._cut_rewound} messages sent "
                        f"(within {self.spool.tail_s:g} s) will be sent again",
                        "warning",
                        self._last_seq,
                    )
                )
            return 0
        if not self.linked:
            self.linked = True
            self.t_back = self._t_progress = now
            self._probing, self._probe_seq = True, None
            self.probes += 1
            log.info("central consumers reachable again: replaying %d spooled messages", self.spool.pending)
        elif acked is not None and self.sent_seq > acked and now - self._t_progress > self.resend_s:
            n = self.spool.rewind_after(acked)
            self._t_progress = now
            if n:
                self.resends += 1
                self.resent += n
                self.sent_seq = acked
                log.warning(
                    "no progress reported past frame %d for %.1f s: sending the %d messages after it again",
                    acked,
                    self.resend_s,
                    n,
                )
        if self._probing and (acked is None or (self._probe_seq is not None and self._acked >= self._probe_seq)):
            self._probing = False  # the probe was processed (or the consumer reports nothing to wait on)
        sent = 0
        while (rec := self.spool.peek()) is not None:
            if max_seq is not None and rec.frame_seq > max_seq:
                break
            if self._probing and rec.frame_seq > self._acked:
                # the probe (module docstring): frames the consumer has processed go as they are (copies); the
                # first new one goes alone, and the rest waits until it is reported processed, so nothing is sent
                # into a route that is not there yet (detect's subscription can reach this end after its token
                # and after another subscriber's, and detect measures each frame number once, in order: frames
                # lost before a later one arrived could not be taken any more). No report for resend_s: sent again.
                if self._probe_seq is None:
                    self._probe_seq = rec.frame_seq
                elif rec.frame_seq > self._probe_seq:
                    break
            if not self._send(rec):
                self.send_failures += 1
                break
            self.spool.commit(replayed=self.replaying, frame_seq=rec.frame_seq)
            self.sent_seq = max(self.sent_seq, rec.frame_seq)
            sent += 1
            if until is not None and self._clock() >= until:
                break
        if self.replaying and self.spool.pending == 0:
            self.replaying = False
            c = self.spool.counters
            down = f" after {self.t_back - self._t_cut:.1f} s unreachable" if self._t_cut and self.t_back else ""
            self._on_event(
                SpoolEvent(
                    "spool",
                    f"spool caught up at frame {self._last_seq}{down}: {c.replayed} messages replayed in all "
                    f"({self._cut_rewound} sent again from the tail window), {c.dropped} dropped "
                    f"({c.dropped_frames} frames), {c.rejected} unreadable on reopen",
                    "warning" if c.dropped or c.rejected else "info",
                    self._last_seq,
                )
            )
        return sent

    def counters(self) -> dict[str, Any]:
        """Capture's health ``extra``: the spool's counters and state."""
        c = self.spool.counters
        return {
            "spool": {
                **vars(c),
                "spooled": self.spooled,
                "pending": self.spool.pending,
                "bytes": self.spool.nbytes,
                "linked": self.linked,
                "cuts": self.cuts,
                "send_failures": self.send_failures,
                "resends": self.resends,
                "resent": self.resent,
                "probes": self.probes,
            }
        }
