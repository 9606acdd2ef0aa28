"""``bridgecam notify``: delivers alarm events to people and other systems (webhook, e-mail, a Zenoh key).

    bridgecam notify SITE.toml --connect tcp/ROUTER:7447 [--state-dir DIR] [--webhook URL]
    bridgecam notify SITE.toml --connect tcp/ROUTER:7447 --ack EPISODE [--by NAME]
    bridgecam notify SITE.toml --list [--state-dir DIR]

The service subscribes to the camera's ``events`` (with the publishers' cached history, so a restarted notify
sees what it missed), turns them into one notification per alarm episode and one on clearing
(:mod:`bridgecam.notify.episodes`), and hands each to every sink of the site's ``[notify]`` table: webhooks and
SMTP through their own delivery threads with retries (:mod:`bridgecam.notify.delivery`), and the JSON body on the
Zenoh key ``bridgecam/<bridge>/<camera>/notifications`` (or ``notify.zenoh_key``). The episode book is saved in
``<state-dir>/episodes.json`` after every change; undeliverable notifications go to
``<state-dir>/dead-letter.jsonl``. ``--ack`` asks the running service (a Zenoh query on
``bridgecam/<bridge>/<camera>/notify/ack``) to acknowledge an episode; it answers once the acknowledgement is
saved.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import zenoh
import zenoh.ext as zext

from bridgecam.common.runtime import Message, Service
from bridgecam.common.svcargs import EXIT_CONFIG, add_service_arguments, load_site_or_exit, make_service
from bridgecam.common.zconfig import zenoh_config
from bridgecam.notify import message
from bridgecam.notify.delivery import Courier, DeadLetters, SmtpSink, WebhookSink, retry_delays
from bridgecam.notify.episodes import EpisodeBook, Notification
from bridgecam.schemas import messages
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.site import NotifyConfig, SiteConfig

log = logging.getLogger("bridgecam.notify")

EXIT_NO_ANSWER = 1


def notifications_key(keys: Keys, cfg: NotifyConfig) -> str:
    return cfg.zenoh_key or f"{keys.base}/notifications"


def ack_key(keys: Keys) -> str:
    return f"{keys.base}/notify/ack"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p)
    p.add_argument("--state-dir", default="data/notify", help="episode book and dead-letter file (default data/notify)")
    p.add_argument("--webhook", action="append", default=[], metavar="URL", help="another webhook (repeatable)")
    p.add_argument("--ack", metavar="EPISODE", default=None, help="acknowledge an episode in the running service")
    p.add_argument("--by", default=os.environ.get("USER", ""), help="who acknowledges (with --ack)")
    p.add_argument("--list", action="store_true", help="print the episodes of the state file and exit")
    p.add_argument("--timeout-s", type=float, default=15.0, help="--ack: how long to wait for the service")


def run(args: argparse.Namespace) -> int:
    site = load_site_or_exit(args.site)
    if site is None:
        return EXIT_CONFIG
    if args.list:
        return list_episodes(Path(args.state_dir))
    if args.ack:
        return send_ack(site, args)
    cfg = site.notify
    if args.webhook:
        try:
            cfg = NotifyConfig.model_validate({**cfg.model_dump(), "webhooks": [*cfg.webhooks, *args.webhook]})
        except ValueError as exc:
            print(f"bridgecam notify: {exc}", file=sys.stderr)
            return EXIT_CONFIG
    with make_service("notify", site, args) as svc:
        return Notifier(svc, site, cfg, Path(args.state_dir)).run()


def build_couriers(cfg: NotifyConfig, dead: DeadLetters) -> list[Courier]:
    """One courier per webhook and one for SMTP, from the ``[notify]`` table."""
    delays = retry_delays(cfg.retry_attempts, cfg.retry_initial_s, cfg.retry_max_s)
    sinks: list[Any] = [WebhookSink(url, cfg.webhook_timeout_s) for url in cfg.webhooks]
    if cfg.smtp_host:
        password = os.environ.get(cfg.smtp_password_env) if cfg.smtp_password_env else None
        sinks.append(
            SmtpSink(
                cfg.smtp_host,
                cfg.smtp_port,
                cfg.smtp_from or "",
                list(cfg.smtp_to),
                starttls=cfg.smtp_starttls,
                user=cfg.smtp_user,
                password=password,
            )
        )
    return [Courier(s, dead, delays).start() for s in sinks]


class Notifier:
    """The wiring: events in, the episode book, the sinks, the acknowledgement queryable."""

    def __init__(self, svc: Service, site: SiteConfig, cfg: NotifyConfig, state_dir: Path) -> None:
        self.svc = svc
        self.site = site
        self.cfg = cfg
        self.state_path = state_dir / "episodes.json"
        self.book = EpisodeBook(clear_hold_s=cfg.clear_hold_s, reminder_s=cfg.reminder_s)
        n = self.book.load(self.state_path)
        self.dead = DeadLetters(state_dir / "dead-letter.jsonl")
        self.couriers = build_couriers(cfg, self.dead)
        self.sent = 0
        self._acks: deque[Any] = deque(maxlen=256)
        self._zpub: Any = None
        if cfg.zenoh:
            self._zpub = zext.declare_advanced_publisher(
                svc.session,
                notifications_key(svc.keys, cfg),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                cache=zext.CacheConfig(256),
                sample_miss_detection=zext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=0.5),
                publisher_detection=True,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.DATA_HIGH,
                express=True,
                reliability=zenoh.Reliability.RELIABLE,
            )
        log.info(
            "notify: %d episode(s) from %s; sinks: %s%s",
            n,
            self.state_path,
            ", ".join(c.sink.name for c in self.couriers) or "none",
            f", zenoh {notifications_key(svc.keys, cfg)}" if self._zpub is not None else "",
        )

    def run(self) -> int:
        svc = self.svc
        svc.subscribe("events", self.on_events)
        svc.every(0.5, self.on_tick, "tick")
        svc.on_stop(self.close)
        q = svc.session.declare_queryable(ack_key(svc.keys), zenoh.handlers.FifoChannel(16))
        threading.Thread(target=self._receive_acks, args=(q,), name="acks", daemon=True).start()
        return svc.run()

    # ------------------------------------------------------------------------------------------ handlers

    def on_events(self, msg: Message) -> None:
        bridge = msg.batch.column("bridge")[0].as_py() if msg.batch.num_rows else self.svc.keys.bridge
        camera = msg.batch.column("camera")[0].as_py() if msg.batch.num_rows else self.svc.keys.camera
        before = self.book.suppressed
        self.dispatch(self.book.on_events(messages.events_from_table(msg.batch), bridge, camera))
        if self.book.suppressed > before:
            log.info(
                "notify: %d alarm event(s) ignored (seen before, or older than their episode); %d in all",
                self.book.suppressed - before,
                self.book.suppressed,
            )

    def on_tick(self) -> None:
        self.dispatch(self.book.tick())
        while self._acks:
            self._answer_ack(self._acks.popleft())

    def dispatch(self, notices: list[Notification]) -> None:
        """Save the book, then hand each notification to every sink (the book is saved first: a crash after it
        loses a notification rather than repeating it)."""
        if not notices:
            return
        self.book.save(self.state_path)
        for n in notices:
            self.sent += 1
            log.info("notify: %s", message.subject(n))
            for c in self.couriers:
                c.put(n)
            if self._zpub is not None:
                try:
                    self._zpub.put(json.dumps(message.body(n), sort_keys=True))
                except Exception as exc:
                    log.warning("notify: zenoh publish of %s failed: %s", n.dedup_key, exc)

    def close(self) -> None:
        for c in self.couriers:
            c.stop(drain_s=5.0)
        self.book.save(self.state_path)
        if self._zpub is not None:
            try:
                self._zpub.undeclare()
            except Exception as exc:
                log.debug("undeclare notifications publisher: %s", exc)
        stats = {c.sink.name: vars(c.stats) for c in self.couriers}
        log.info("notify: %d notification(s); %s; %d dead-lettered", self.sent, stats, self.dead.count)

    # ------------------------------------------------------------------------------------------ acks

    def _receive_acks(self, q: Any) -> None:
        while True:
            try:
                query = q.recv()
            except Exception:
                return
            self._acks.append(query)  # answered on the worker (on_tick), never on this thread

    def _answer_ack(self, query: Any) -> None:
        try:
            params = dict(p.split("=", 1) for p in str(query.parameters).split(";") if "=" in p)
            episode = params.get("episode", "")
            ep, notices = self.book.acknowledge(episode, by=params.get("by", ""))
            if ep is None:
                query.reply_err(json.dumps({"episode": episode, "error": "unknown episode"}))
                return
            self.book.save(self.state_path)
            self.dispatch(notices)
            log.info("notify: episode %s acknowledged by %s", ep.id, ep.acked_by or "?")
            query.reply(ack_key(self.svc.keys), json.dumps({"episode": ep.id, "acked": True, "by": ep.acked_by}))
        except Exception as exc:
            log.warning("notify: ack query failed: %s", exc)
            try:
                query.reply_err(f"{type(exc).__name__}: {exc}")
            except Exception:
                pass
        finally:
            query.drop()


def send_ack(site: SiteConfig, args: argparse.Namespace) -> int:
    """``--ack EPISODE``: wait for the notify service's token, ask it to acknowledge, print its answer."""
    keys = Keys(site.bridge, site.camera.id)
    deadline = time.monotonic() + args.timeout_s
    by = "".join(c for c in str(args.by) if c.isalnum() or c in "._-@")
    with zenoh.open(zenoh_config(args)) as session:
        while not list(session.liveliness().get(keys.live("notify"), timeout=1.0)):
            if time.monotonic() > deadline:
                print(f"bridgecam notify: no notify service of {keys.base} is running", file=sys.stderr)
                return EXIT_NO_ANSWER
            time.sleep(0.2)
        while time.monotonic() < deadline:
            for reply in session.get(f"{ack_key(keys)}?episode={args.ack};by={by}", timeout=5.0):
                if reply.ok is not None:
                    print(reply.ok.payload.to_string())
                    return 0
                print(f"bridgecam notify: {reply.err.payload.to_string()}", file=sys.stderr)
                return EXIT_NO_ANSWER
            time.sleep(0.2)
    print("bridgecam notify: the notify service did not answer", file=sys.stderr)
    return EXIT_NO_ANSWER


def list_episodes(state_dir: Path) -> int:
    book = EpisodeBook()
    book.load(state_dir / "episodes.json")
    print(f"{'episode':12}  {'state':9} {'ack':3}  {'raised (UTC)':24} {'bridge/camera':22} {'target':8} alarm")
    for ep in sorted(book.episodes.values(), key=lambda e: e.t_raised_ns):
        print(
            f"{ep.id:12}  {ep.state:9} {'yes' if ep.acked else 'no':3}  {message.iso_utc(ep.t_raised_ns) or '':24} "
            f"{ep.bridge + '/' + ep.camera:22} {ep.target:8} {ep.alarm}"
        )
    return 0
