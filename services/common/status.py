"""``bridgecam status``: every live service of every bridge and camera, from liveliness tokens and health records.

    bridgecam status --connect tcp/ROUTER:7447            # one table, then exit
    bridgecam status --connect tcp/ROUTER:7447 --watch    # refreshed every --interval-s; a dead service shows "down"
    bridgecam status --connect tcp/ROUTER:7447 --json     # one JSON document (with --watch: one per line)
    bridgecam status --bridge b01                          # only this bridge

Sources (DESIGN.md rule 9): the liveliness tokens ``bridgecam/<b>/<c>/@live/<service>/<instance>`` (a query for the
present ones, then a subscriber for changes: a process that dies loses its token as soon as the router sees its
session close, so it shows ``down`` within seconds), the health records ``bridgecam/<b>/<c>/health/<service>``
(rate from two successive records, lag = latency p50/p95, gaps, drops = queue_dropped, rejects, queue depth)
and the ``events`` streams (the last alarm of each camera, with the publishers' cached history). A service whose
token is present but whose health is older than ``--stale-s`` shows ``stale``.

:class:`StatusBoard` is the pure state (fed by tokens, health rows and events); :class:`StatusMonitor` wires it
to a Zenoh session.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh
import zenoh.ext as zext

from bridgecam.common.zconfig import add_zenoh_args, zenoh_config
from bridgecam.schemas import messages
from bridgecam.schemas.codec import MessageError, decode
from bridgecam.schemas.keys import PREFIX, InvalidKeyError, all_bridges, all_live, parse_key

log = logging.getLogger("bridgecam.status")

ALARM_KINDS = ("alarm_displacement", "alarm_rate", "alarm_cleared")


@dataclass
class ServiceRow:
    bridge: str
    camera: str
    service: str
    instance: str
    state: str = "up"  # up | down | stale (up, but no recent health)
    since_ns: int = 0  # when the state last changed (token seen or lost)
    health: dict[str, Any] | None = None
    t_health_ns: int = 0  # local receive time of the latest health
    in_per_s: float = float("nan")
    out_per_s: float = float("nan")

    def to_json(self, now_ns: int) -> dict[str, Any]:
        h = self.health or {}
        extra = h.get("extra") or {}
        return {
            "bridge": self.bridge,
            "camera": self.camera,
            "service": self.service,
            "instance": self.instance,
            "state": self.state,
            "since_s": (now_ns - self.since_ns) / 1e9 if self.since_ns else None,
            "health_age_s": (now_ns - self.t_health_ns) / 1e9 if self.t_health_ns else None,
            "uptime_s": _num(h.get("uptime_s")),
            "in_per_s": _num(self.in_per_s),
            "out_per_s": _num(self.out_per_s),
            "lag_p50_ms": _num(h.get("latency_p50_ms")),
            "lag_p95_ms": _num(h.get("latency_p95_ms")),
            "received": h.get("received"),
            "published": h.get("published"),
            "gaps": h.get("gaps"),
            "drops": h.get("queue_dropped"),
            "rejects": h.get("rejected"),
            "errors": extra.get("errors"),
            "queue_depth": h.get("queue_depth"),
        }


def _num(v: Any) -> float | None:
    return None if v is None or not isinstance(v, int | float) or not math.isfinite(v) else float(v)


@dataclass
class StatusBoard:
    """What is known of every service instance and camera; thread-safe."""

    stale_s: float = 10.0
    rows: dict[tuple[str, str, str, str], ServiceRow] = field(default_factory=dict)
    last_alarm: dict[tuple[str, str], dict[str, Any]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def token(self, key: str, alive: bool, now_ns: int | None = None) -> None:
        """A liveliness token appeared (``alive``) or disappeared."""
        now = time.time_ns() if now_ns is None else now_ns
        try:
            k = parse_key(key)
        except InvalidKeyError:
            return
        if k.service is None or k.instance is None:
            return
        ident = (k.bridge, k.camera, k.service, k.instance)
        with self.lock:
            row = self.rows.get(ident)
            if row is None:
                if not alive:
                    return
                self.rows[ident] = ServiceRow(*ident, state="up", since_ns=now)
            elif alive and row.state == "down":
                row.state, row.since_ns = "up", now
            elif not alive and row.state != "down":
                row.state, row.since_ns = "down", now

    def health(self, h: dict[str, Any], now_ns: int | None = None) -> None:
        """A health record (:func:`bridgecam.schemas.messages.health_from_batch`)."""
        now = time.time_ns() if now_ns is None else now_ns
        ident = (h["bridge"], h["camera"], h["service"], h["instance"])
        with self.lock:
            row = self.rows.get(ident)
            if row is None:  # health before (or without) its token: known, but not proven alive
                row = self.rows[ident] = ServiceRow(*ident, state="up", since_ns=now)
            prev = row.health
            if prev is not None and h["t_ns"] > prev["t_ns"]:
                dt_s = (h["t_ns"] - prev["t_ns"]) / 1e9
                row.in_per_s = (h["received"] - prev["received"]) / dt_s
                row.out_per_s = (h["published"] - prev["published"]) / dt_s
            elif prev is None and h.get("uptime_s") and h["uptime_s"] > 0:
                row.in_per_s = h["received"] / h["uptime_s"]  # average since start until a second record comes
                row.out_per_s = h["published"] / h["uptime_s"]
            row.health, row.t_health_ns = h, now

    def event(self, bridge: str, camera: str, ev: messages.Event) -> None:
        if ev.kind not in ALARM_KINDS:
            return
        with self.lock:
            last = self.last_alarm.get((bridge, camera))
            if last is None or ev.t_ns >= last["t_ns"]:
                self.last_alarm[(bridge, camera)] = {
                    "t_ns": ev.t_ns,
                    "kind": ev.kind,
                    "target": ev.subject,
                    "message": ev.message,
                }

    def snapshot(self, now_ns: int | None = None, bridge: str | None = None) -> dict[str, Any]:
        """The JSON document of ``--json``: services and cameras, sorted."""
        now = time.time_ns() if now_ns is None else now_ns
        with self.lock:
            for row in self.rows.values():
                if row.state != "down":
                    fresh = row.t_health_ns and (now - row.t_health_ns) / 1e9 <= self.stale_s
                    young = (now - row.since_ns) / 1e9 <= self.stale_s
                    row.state = "up" if fresh or (young and not row.t_health_ns) else "stale"
            rows = [r.to_json(now) for k, r in sorted(self.rows.items()) if bridge is None or k[0] == bridge]
            alarms = dict(self.last_alarm)
        cams: dict[tuple[str, str], dict[str, Any]] = {}
        for r in rows:
            c = cams.setdefault(
                (r["bridge"], r["camera"]),
                {"bridge": r["bridge"], "camera": r["camera"], "up": 0, "stale": 0, "down": 0},
            )
            c[r["state"]] += 1
        for (b, c), a in alarms.items():
            if bridge is None or b == bridge:
                cam = cams.setdefault((b, c), {"bridge": b, "camera": c, "up": 0, "stale": 0, "down": 0})
                cam["last_alarm"] = {**a, "age_s": (now - a["t_ns"]) / 1e9}
        for cam in cams.values():
            cam["state"] = "up" if cam["up"] else ("stale" if cam["stale"] else "down")
        return {"t_ns": now, "services": rows, "cameras": [cams[k] for k in sorted(cams)]}


def _cell(v: Any, fmt: str = "") -> str:
    if v is None:
        return "-"
    return format(v, fmt) if fmt else str(v)


def render_table(snap: dict[str, Any]) -> str:
    """The text table of a :meth:`StatusBoard.snapshot`: one block per bridge and camera."""
    head = (
        f"{'service':11} {'instance':22} {'state':6} {'for':>7} {'in/s':>7} {'out/s':>7} {'lag p50/p95 ms':>15} "
        f"{'gaps':>5} {'drops':>5} {'rej':>5} {'queue':>5}"
    )
    out = []
    if not snap["cameras"]:
        return "no bridgecam service is live\n"
    for cam in snap["cameras"]:
        alarm = cam.get("last_alarm")
        a = (
            f"last alarm: {alarm['kind']} {alarm['target']} {alarm['age_s']:.0f} s ago ({alarm['message']})"
            if alarm
            else "last alarm: none"
        )
        out.append(
            f"{cam['bridge']}/{cam['camera']}: {cam['state']} — {cam['up']} up, {cam['stale']} stale, "
            f"{cam['down']} down; {a}"
        )
        out.append("  " + head)
        for r in snap["services"]:
            if (r["bridge"], r["camera"]) != (cam["bridge"], cam["camera"]):
                continue
            lag = (
                f"{_cell(r['lag_p50_ms'], '.1f')}/{_cell(r['lag_p95_ms'], '.1f')}"
                if r["lag_p50_ms"] is not None
                else "-"
            )
            out.append(
                f"  {r['service']:11} {r['instance'][:22]:22} {r['state']:6} {_cell(r['since_s'], '.0f'):>6}s "
                f"{_cell(r['in_per_s'], '.1f'):>7} {_cell(r['out_per_s'], '.1f'):>7} {lag:>15} {_cell(r['gaps']):>5} "
                f"{_cell(r['drops']):>5} {_cell(r['rejects']):>5} {_cell(r['queue_depth']):>5}"
            )
        out.append("")
    return "\n".join(out)


class StatusMonitor:
    """Feeds a :class:`StatusBoard` from a Zenoh session: tokens, health, events (receive threads, not callbacks)."""

    def __init__(self, session: zenoh.Session, board: StatusBoard, bridge: str | None = None) -> None:
        self.session = session
        self.board = board
        b = bridge or "*"
        self._live_key = f"{PREFIX}/{b}/*/@live/*/*" if bridge else all_live()
        self._health_key = f"{PREFIX}/{b}/*/health/*" if bridge else all_bridges("health")
        self._events_key = f"{PREFIX}/{b}/*/events" if bridge else all_bridges("events")
        self._subs: list[Any] = []
        self._threads: list[threading.Thread] = []

    def start(self) -> StatusMonitor:
        liveliness = self.session.liveliness()
        live_sub = liveliness.declare_subscriber(self._live_key, zenoh.handlers.FifoChannel(1024), history=True)
        for reply in liveliness.get(self._live_key, timeout=2.0):  # the tokens present now, before anything else
            if reply.ok is not None:
                self.board.token(str(reply.ok.key_expr), True)
        health_sub = self.session.declare_subscriber(self._health_key, zenoh.handlers.FifoChannel(1024))
        events_sub = zext.declare_advanced_subscriber(
            self.session,
            self._events_key,
            zenoh.handlers.FifoChannel(1024),
            history=zext.HistoryConfig(detect_late_publishers=True, max_samples=64),
        )
        self._subs = [live_sub, health_sub, events_sub]
        for sub, fn in ((live_sub, self._on_token), (health_sub, self._on_health), (events_sub, self._on_events)):
            t = threading.Thread(target=self._drain, args=(sub, fn), daemon=True, name="status-rx")
            t.start()
            self._threads.append(t)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Undeclare the subscribers (which ends their channels) and join the receive threads, before the session
        closes: a thread still blocked in ``recv`` at interpreter exit aborts the process."""
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception as exc:
                log.debug("status: undeclare: %s", exc)
        for t in self._threads:
            t.join(timeout_s)

    def _drain(self, sub: Any, fn: Any) -> None:
        while True:
            try:
                sample = sub.recv()
            except Exception:
                return
            try:
                fn(sample)
            except Exception:
                log.exception("status: cannot read a sample on %s", sample.key_expr)

    def _on_token(self, sample: zenoh.Sample) -> None:
        self.board.token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _on_health(self, sample: zenoh.Sample) -> None:
        try:
            self.board.health(messages.health_from_batch(decode(sample.payload.to_bytes(), expected="health").batch))
        except MessageError as exc:
            log.debug("status: bad health record on %s: %s", sample.key_expr, exc)

    def _on_events(self, sample: zenoh.Sample) -> None:
        try:
            k = parse_key(str(sample.key_expr))
            batch = decode(sample.payload.to_bytes(), expected="events").batch
            for ev in messages.events_from_table(batch):
                self.board.event(k.bridge, k.camera, ev)
        except (MessageError, InvalidKeyError) as exc:
            log.debug("status: bad events record on %s: %s", sample.key_expr, exc)

    def wait_for_health(self, timeout_s: float) -> None:
        """Until every live instance has sent a health record, or ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.board.lock:
                if all(r.health is not None for r in self.board.rows.values() if r.state != "down"):
                    return
            time.sleep(0.05)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_args(p)
    p.add_argument("--bridge", default=None, help="only this bridge")
    p.add_argument("--watch", action="store_true", help="refresh until Ctrl-C")
    p.add_argument("--json", action="store_true", help="JSON (with --watch: one document per line)")
    p.add_argument("--interval-s", type=float, default=1.0, help="--watch refresh period (default 1 s)")
    p.add_argument("--wait-s", type=float, default=3.0, help="wait this long for health records (default 3 s)")
    p.add_argument("--stale-s", type=float, default=10.0, help="health older than this: stale (default 10 s)")


def run(args: argparse.Namespace) -> int:
    board = StatusBoard(stale_s=args.stale_s)
    with zenoh.open(zenoh_config(args)) as session:
        mon = StatusMonitor(session, board, args.bridge).start()
        try:
            mon.wait_for_health(args.wait_s)
            while True:
                snap = board.snapshot(bridge=args.bridge)
                if args.json:
                    sys.stdout.write(json.dumps(snap, sort_keys=True) + "\n")
                else:
                    if args.watch and sys.stdout.isatty():
                        sys.stdout.write("\x1b[H\x1b[2J")
                    sys.stdout.write(render_table(snap) + "\n")
                sys.stdout.flush()
                if not args.watch:
                    return 0
                time.sleep(args.interval_s)
        finally:
            mon.stop()
