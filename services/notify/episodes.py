"""Alarm episodes: from ``events`` records to notifications, once per episode and once on clearing.

Pure (no Zenoh, no I/O but the optional state file): :class:`EpisodeBook` sees every event and returns the
:class:`Notification` rows to deliver. An *episode* is one alarm of one target, from the event that raised it to the
event that clears it. Events say so themselves (``events`` schema version 2: ``alarm`` = ``raised`` /
``cleared`` and ``alarm_kind`` = which alarm, e.g. ``displacement`` or ``rate``); events of an older producer
(version 1, empty ``alarm``) are read by their kind (``alarm_displacement``, ``alarm_rate``, ``alarm_cleared``)
and, for a clearing, compensate's wording (:func:`alarm_of_clear`).

- **One notification per episode** (``raised``) and one when it ends (``cleared``).
- **De-duplication by a stable id**: the episode id is derived from the raising event itself (bridge, camera,
  target, alarm, event time), so the same event delivered twice — a replay of the publisher's cache after a
  restart, or a second subscriber path — maps to the same episode and notifies nobody again. Events older than
  the episode they would change are ignored, so a replayed ``alarm_cleared`` never ends a newer episode.
- **Hysteresis in time** (``clear_hold_s``): compensate already clears an alarm only below 90 % of its threshold;
  on top of that, an alarm raised again within ``clear_hold_s`` of clearing continues the same episode (a
  flapping alarm is one episode), and the ``cleared`` notification goes out when the hold has passed
  (:meth:`EpisodeBook.tick`).
- **Acknowledgement** (:meth:`EpisodeBook.acknowledge`): recorded, notified once (``acknowledged``) and it stops
  the optional ``reminder`` notifications of an open episode.

The book is persisted (:meth:`EpisodeBook.save` / :meth:`EpisodeBook.load`, a small JSON file written
atomically) so a restart neither repeats nor forgets an episode.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from bridgecam.common.atomic import write_text_atomic
from bridgecam.schemas.messages import Event

log = logging.getLogger(__name__)

RAISE_KINDS = {"alarm_displacement": "displacement", "alarm_rate": "rate"}
CLEAR_KIND = "alarm_cleared"
NotificationType = Literal["raised", "cleared", "acknowledged", "reminder"]
STATE_VERSION = 1


def episode_id(bridge: str, camera: str, target: str, alarm: str, t_ns: int) -> str:
    """Stable id of the episode raised by the event ``(bridge, camera, target, alarm, t_ns)``: 12 hex digits."""
    text = f"{bridge}/{camera}/{target}/{alarm}/{int(t_ns)}"
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def alarm_of_clear(message: str) -> str | None:
    """Which alarm a version-1 ``alarm_cleared`` message ends (compensate's wording: ``rate …`` or ``|d| = …``);
    a version-2 event names it in ``alarm_kind``."""
    text = message.strip().lower()
    if text.startswith("rate"):
        return "rate"
    if text.startswith("|d|"):
        return "displacement"
    return None


@dataclass
class Episode:
    """One alarm episode; times are the events' own (ns since the Unix epoch)."""

    id: str
    bridge: str
    camera: str
    target: str
    alarm: str  # displacement | rate
    severity: str
    message: str  # of the raising event
    t_raised_ns: int
    t_last_raise_ns: int  # the latest raising event merged into this episode
    raises: int = 1  # raising events merged (flaps, restarts)
    t_clear_ns: int | None = None  # clearing seen (pending until the hold has passed)
    clear_message: str = ""
    closed: bool = False
    acked: bool = False
    acked_by: str = ""
    t_acked_ns: int | None = None
    t_last_notice_ns: int = 0  # last raised/reminder notification, for reminders
    aliases: list[str] = field(default_factory=list)  # ids of raising events merged into this one

    @property
    def state(self) -> str:
        if self.closed:
            return "cleared"
        return "clearing" if self.t_clear_ns is not None else "open"


@dataclass(frozen=True)
class Notification:
    """What the sinks deliver: one transition of one episode."""

    type: NotificationType
    episode: str
    bridge: str
    camera: str
    target: str
    alarm: str
    severity: str
    message: str
    t_raised_ns: int
    t_ns: int  # when this transition happened (event time, or the tick / ack time)
    t_cleared_ns: int | None = None
    acked: bool = False
    acked_by: str = ""

    @property
    def dedup_key(self) -> str:
        """``<episode>-<type>`` (``-<t_ns>`` for reminders): receivers may dedupe on it (``Idempotency-Key``)."""
        return f"{self.episode}-{self.type}" + (f"-{self.t_ns}" if self.type == "reminder" else "")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _notice(ep: Episode, kind: NotificationType, t_ns: int, message: str | None = None) -> Notification:
    return Notification(
        type=kind,
        episode=ep.id,
        bridge=ep.bridge,
        camera=ep.camera,
        target=ep.target,
        alarm=ep.alarm,
        severity="info" if kind == "cleared" else ep.severity,
        message=ep.message if message is None else message,
        t_raised_ns=ep.t_raised_ns,
        t_ns=t_ns,
        t_cleared_ns=ep.t_clear_ns if kind == "cleared" else None,
        acked=ep.acked,
        acked_by=ep.acked_by,
    )


@dataclass
class EpisodeBook:
    """Every episode seen, and the rules that turn events into notifications (module docstring).

    Parameters
    ----------
    clear_hold_s : float
        A clearing becomes final (and is notified) this long after its event; an alarm raised again before
        that continues the episode. 0: at once.
    reminder_s : float or None
        Re-notify an open, unacknowledged episode this often (None: never).
    keep_closed : int
        Closed episodes remembered (for de-duplication of replays); the oldest are forgotten first.
    """

    clear_hold_s: float = 0.0
    reminder_s: float | None = None
    keep_closed: int = 10_000
    episodes: dict[str, Episode] = field(default_factory=dict)
    _alias: dict[str, str] = field(default_factory=dict)  # raising-event id -> episode id
    suppressed: int = 0  # events that changed nothing (duplicates, replays, unmatched clearings)

    # ------------------------------------------------------------------------------------------ queries

    def current(self, bridge: str, camera: str, target: str, alarm: str) -> Episode | None:
        """The open (or clearing) episode of this alarm, if any."""
        for ep in self.episodes.values():
            if not ep.closed and (ep.bridge, ep.camera, ep.target, ep.alarm) == (bridge, camera, target, alarm):
                return ep
        return None

    def find(self, episode: str) -> Episode | None:
        """An episode by its id or the id of any raising event merged into it (a unique prefix also works)."""
        eid = self._alias.get(episode, episode)
        if eid in self.episodes:
            return self.episodes[eid]
        hits = [e for e in self.episodes.values() if e.id.startswith(episode)] if len(episode) >= 4 else []
        return hits[0] if len(hits) == 1 else None

    def open_episodes(self) -> list[Episode]:
        return sorted((e for e in self.episodes.values() if not e.closed), key=lambda e: e.t_raised_ns)

    # ------------------------------------------------------------------------------------------ updates

    def on_events(self, events: Iterable[Event], bridge: str, camera: str) -> list[Notification]:
        """Notifications caused by ``events`` of one camera (in their order)."""
        out: list[Notification] = []
        for ev in events:
            out += self.on_event(ev, bridge, camera)
        return out

    def on_event(self, ev: Event, bridge: str, camera: str) -> list[Notification]:
        if ev.alarm == "raised" and ev.alarm_kind:
            return self._raise(ev, bridge, camera, ev.alarm_kind)
        if ev.alarm == "cleared":
            return self._clear(ev, bridge, camera, ev.alarm_kind or None)
        if ev.alarm:
            self.suppressed += 1  # a transition without the alarm it belongs to: nothing to match it to
            return []
        # an older producer (events version 1): the transition is in the kind, the cleared alarm in the wording
        if ev.kind in RAISE_KINDS:
            return self._raise(ev, bridge, camera, RAISE_KINDS[ev.kind])
        if ev.kind == CLEAR_KIND:
            return self._clear(ev, bridge, camera, alarm_of_clear(ev.message))
        return []

    def _raise(self, ev: Event, bridge: str, camera: str, alarm: str) -> list[Notification]:
        eid = episode_id(bridge, camera, ev.subject, alarm, ev.t_ns)
        if eid in self._alias:  # this very event was seen before: a duplicate or a replay
            self.suppressed += 1
            return []
        ep = self.current(bridge, camera, ev.subject, alarm)
        if ep is not None:
            if ev.t_ns < ep.t_last_raise_ns:
                self.suppressed += 1  # an older raise replayed after a newer one
                self._alias[eid] = ep.id
                ep.aliases.append(eid)
                return []
            # raised again while open (a restarted compensate) or within the hold after clearing: same episode
            ep.raises += 1
            ep.t_last_raise_ns = ev.t_ns
            ep.t_clear_ns, ep.clear_message = None, ""
            self._alias[eid] = ep.id
            ep.aliases.append(eid)
            self.suppressed += 1
            return []
        if any(
            e.closed
            and (e.bridge, e.camera, e.target, e.alarm) == (bridge, camera, ev.subject, alarm)
            and e.t_clear_ns is not None
            and ev.t_ns < e.t_clear_ns
            for e in self.episodes.values()
        ):
            self.suppressed += 1  # a replayed raise of an episode whose id was forgotten; it ended already
            return []
        ep = Episode(
            id=eid,
            bridge=bridge,
            camera=camera,
            target=ev.subject,
            alarm=alarm,
            severity=ev.severity,
            message=ev.message,
            t_raised_ns=ev.t_ns,
            t_last_raise_ns=ev.t_ns,
            t_last_notice_ns=ev.t_ns,
        )
        self.episodes[eid] = ep
        self._alias[eid] = eid
        return [_notice(ep, "raised", ev.t_ns)]

    def _clear(self, ev: Event, bridge: str, camera: str, alarm: str | None) -> list[Notification]:
        candidates = [
            e
            for e in self.episodes.values()
            if not e.closed
            and (e.bridge, e.camera, e.target) == (bridge, camera, ev.subject)
            and (alarm is None or e.alarm == alarm)
        ]
        if len(candidates) != 1:
            self.suppressed += 1
            return []
        ep = candidates[0]
        if ev.t_ns <= ep.t_last_raise_ns or ep.t_clear_ns is not None:
            self.suppressed += 1  # an old clearing replayed, or a second one
            return []
        ep.t_clear_ns, ep.clear_message = ev.t_ns, ev.message
        return self.tick(ev.t_ns) if self.clear_hold_s <= 0 else []

    def tick(self, now_ns: int | None = None) -> list[Notification]:
        """Clearings whose hold has passed, and reminders that are due, at ``now_ns`` (default now)."""
        now = time.time_ns() if now_ns is None else int(now_ns)
        out: list[Notification] = []
        for ep in list(self.episodes.values()):
            if ep.closed:
                continue
            if ep.t_clear_ns is not None:
                if now - ep.t_clear_ns >= self.clear_hold_s * 1e9:
                    ep.closed = True
                    out.append(_notice(ep, "cleared", ep.t_clear_ns, ep.clear_message))
            elif self.reminder_s is not None and not ep.acked and now - ep.t_last_notice_ns >= self.reminder_s * 1e9:
                ep.t_last_notice_ns = now
                out.append(_notice(ep, "reminder", now))
        self._forget_old()
        return out

    def acknowledge(
        self, episode: str, by: str = "", now_ns: int | None = None
    ) -> tuple[Episode | None, list[Notification]]:
        """Acknowledge ``episode`` (id, alias or unique prefix); the first acknowledgement is notified."""
        ep = self.find(episode)
        if ep is None:
            return None, []
        if ep.acked:
            return ep, []
        ep.acked, ep.acked_by = True, by
        ep.t_acked_ns = time.time_ns() if now_ns is None else int(now_ns)
        return ep, [_notice(ep, "acknowledged", ep.t_acked_ns, f"acknowledged by {by or 'an operator'}")]

    def _forget_old(self) -> None:
        closed = [e for e in self.episodes.values() if e.closed]
        if len(closed) <= self.keep_closed:
            return
        for ep in sorted(closed, key=lambda e: e.t_raised_ns)[: len(closed) - self.keep_closed]:
            del self.episodes[ep.id]
            for a in [ep.id, *ep.aliases]:
                self._alias.pop(a, None)

    # ------------------------------------------------------------------------------------------ state file

    def to_json(self) -> dict[str, Any]:
        return {"version": STATE_VERSION, "episodes": [asdict(e) for e in self.episodes.values()]}

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the state atomically (temporary file, fsync, rename)."""
        write_text_atomic(path, json.dumps(self.to_json(), indent=1, sort_keys=True))

    def load(self, path: str | os.PathLike[str]) -> int:
        """Read the state saved by :meth:`save` (a missing file is an empty book); returns episodes loaded.

        An unreadable file is moved aside (``<name>.bad``) and logged, never fatal: the book starts empty.
        """
        p = Path(path)
        if not p.exists():
            return 0
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
            if data.get("version") != STATE_VERSION:
                raise ValueError(f"state version {data.get('version')!r}, expected {STATE_VERSION}")
            episodes = [Episode(**e) for e in data["episodes"]]
        except (OSError, ValueError, TypeError, KeyError) as exc:
            bad = p.with_suffix(p.suffix + ".bad")
            log.error("notify: state file %s unreadable (%s); moved to %s, starting empty", p, exc, bad)
            os.replace(p, bad)
            return 0
        for ep in episodes:
            self.episodes[ep.id] = ep
            for a in [ep.id, *ep.aliases]:
                self._alias[a] = ep.id
        return len(episodes)
