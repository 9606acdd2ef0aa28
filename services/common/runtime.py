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
- **Record streams survive a router restart**: they use ``zenoh.ext`` AdvancedPublisher (cache, periodic
  heartbeat miss detection, publisher detection) and AdvancedSubscriber (heartbeat recovery, late-joiner
  history). Frames use plain pub/sub: a lost frame is counted, not recovered.
- **Sequence numbers end to end**: every message carries a :class:`Stamp` attachment (source, epoch,
  sequence, publish time); :class:`SeqTracker` counts gaps and duplicates per (source, stream); duplicates
  are skipped.
- **Heavy work off zenoh threads**: each subscription has a Rust ``FifoChannel`` (zenoh never needs the
  GIL on its network threads) drained by one receive thread into a bounded Python inbox — a ring for
  frames (oldest dropped and counted), a FIFO for records (blocks, back-pressuring zenoh); one queue per
  source, served in turn, so a flooding publisher waits behind itself (drops charged to it). One worker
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

Since the split, each concern lives in its own module — :mod:`~bridgecam.common.qos`,
:mod:`~bridgecam.common.stamps` (stamps and sequence tracking), :mod:`~bridgecam.common.inbox`,
:mod:`~bridgecam.common.publisher`, :mod:`~bridgecam.common.service` (the loop) and
:mod:`~bridgecam.common.logutil`; this module re-exports them, so ``bridgecam.common.runtime`` stays the one
import of a service.
"""

from __future__ import annotations

from bridgecam.common.inbox import Handler, Message, _Inbox, _Item, _Subscription, _Timer
from bridgecam.common.logutil import RateLimiter, default_instance, setup_logging
from bridgecam.common.publisher import MessagePublisher, ServiceError
from bridgecam.common.qos import CC, PRIO, QOS, StreamQos, best_effort, zenoh_encoding
from bridgecam.common.service import EXIT_CIRCUIT_OPEN, EXIT_ERROR, EXIT_OK, Service
from bridgecam.common.stamps import SeqObservation, SeqResult, SeqTracker, Stamp

__all__ = [
    "CC", "EXIT_CIRCUIT_OPEN", "EXIT_ERROR", "EXIT_OK", "PRIO", "QOS", "Handler", "Message", "MessagePublisher",
    "RateLimiter", "SeqObservation", "SeqResult", "SeqTracker", "Service", "ServiceError", "Stamp", "StreamQos",
    "_Inbox", "_Item", "_Subscription", "_Timer", "best_effort", "default_instance", "setup_logging",
    "zenoh_encoding",
]  # fmt: skip
