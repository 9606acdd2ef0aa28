"""Delivery against real local servers: webhooks over HTTP (retries with back-off, permanent failures, the
dead-letter file when the endpoint stays down) and e-mail over SMTP (aiosmtpd); then the whole service on a real
router: every alarm of a run arrives once at the webhook, the e-mail server and the Zenoh key, a restart's replay
notifies nobody again, and `bridgecam notify --ack` is honoured."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
from notify_servers import SmtpServer, WebhookServer, wait_until
from zenoh_fixtures import client_config, subprocess_env

from bridgecam.common.net import free_port
from bridgecam.common.runtime import Service
from bridgecam.notify.delivery import Courier, DeadLetters, SmtpSink, WebhookSink
from bridgecam.notify.episodes import EpisodeBook
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.messages import Event
from bridgecam.schemas.site import parse_site

pytest_plugins = ["zenoh_fixtures"]
S = 1_000_000_000


def _notice(t_s: float = 1.0, target: str = "T3") -> Any:
    ev = Event("alarm_displacement", target, "|d| = 4.2 mm exceeds 4 mm", "alarm", t_ns=int(t_s * S))
    (n,) = EpisodeBook().on_event(ev, "b01", "cam0")
    return n


class RecordingSleep:
    """Records the back-off waits instead of sleeping them (the schedule itself is the point)."""

    def __init__(self) -> None:
        self.waits: list[float] = []

    def __call__(self, seconds: float, stop: threading.Event) -> bool:
        self.waits.append(seconds)
        return stop.is_set()


def test_a_webhook_gets_the_json_body_after_retries_with_back_off(tmp_path: Path) -> None:
    sleep = RecordingSleep()
    with WebhookServer(fail_first=2, fail_status=503) as hook:
        dead = DeadLetters(tmp_path / "dead.jsonl")
        c = Courier(WebhookSink(hook.url, 2.0), dead, [0.5, 1.0, 2.0], sleep=sleep).start()
        n = _notice()
        c.put(n)
        assert c.drain(20.0)
        c.stop()
    assert hook.requests == 3 and sleep.waits == [0.5, 1.0]
    (body,) = hook.bodies()
    assert body["episode"] == n.episode and body["type"] == "raised" and body["target"] == "T3"
    assert hook.headers[0]["Idempotency-Key"] == f"{n.episode}-raised"
    assert c.stats.delivered == 1 and c.stats.retries == 2 and dead.read() == []


def test_an_endpoint_that_stays_down_ends_in_the_dead_letter_file(tmp_path: Path) -> None:
    sleep = RecordingSleep()
    dead = DeadLetters(tmp_path / "dead.jsonl")
    url = f"http://127.0.0.1:{free_port()}/hook"  # nothing listens there
    c = Courier(WebhookSink(url, 1.0), dead, [0.1, 0.2, 0.4], sleep=sleep).start()
    n1, n2 = _notice(1.0), _notice(2.0, "T4")
    c.put(n1)
    c.put(n2)
    assert c.drain(30.0)
    c.stop()
    rows = dead.read()
    assert [r["notification"]["episode"] for r in rows] == [n1.episode, n2.episode]
    assert all(r["attempts"] == 4 and r["sink"] == f"webhook {url}" for r in rows)
    assert "Connection refused" in rows[0]["reason"] or "URLError" in rows[0]["reason"]
    assert sleep.waits == [0.1, 0.2, 0.4] * 2


def test_a_client_error_is_permanent_and_not_retried(tmp_path: Path) -> None:
    with WebhookServer(fail_first=10, fail_status=404) as hook:
        dead = DeadLetters(tmp_path / "dead.jsonl")
        c = Courier(WebhookSink(hook.url, 2.0), dead, [0.1, 0.1], sleep=RecordingSleep()).start()
        c.put(_notice())
        assert c.drain(20.0)
        c.stop()
    assert hook.requests == 1
    assert dead.read()[0]["reason"].startswith("HTTP 404")


def test_email_over_smtp_reaches_the_server(tmp_path: Path) -> None:
    with SmtpServer() as smtp:
        dead = DeadLetters(tmp_path / "dead.jsonl")
        sink = SmtpSink("127.0.0.1", smtp.port, "bridgecam@example.org", ["ops@example.org", "eng@example.org"])
        c = Courier(sink, dead, [0.1]).start()
        n = _notice()
        c.put(n)
        assert c.drain(20.0)
        c.stop()
        wait_until(lambda: len(smtp.messages) == 1, what="the e-mail")
    sender, rcpts, raw = smtp.messages[0]
    assert sender == "bridgecam@example.org" and rcpts == ["ops@example.org", "eng@example.org"]
    assert f"X-Bridgecam-Id: {n.episode}-raised" in raw and "Subject: [bridgecam] ALARM b01/cam0 T3" in raw
    assert dead.read() == []


# ------------------------------------------------------------------------------------------- the service


def _site_file(tmp_path: Path, webhook: str, smtp_port: int) -> Path:
    site = parse_site(
        {
            "bridge": "b01",
            "camera": {"focal_length_mm": 50, "pixel_pitch_um": 3.45, "width_px": 640, "height_px": 480, "tilt_deg": 2},
            "targets": [
                {"id": "R1", "role": "reference", "distance_m": 10},
                {"id": "R2", "role": "reference", "distance_m": 50},
                {"id": "T3", "role": "measuring", "distance_m": 30},
            ],
            "units": [{"id": "U1", "references": ["R1", "R2"], "measuring": ["T3"]}],
            "notify": {
                "webhooks": [webhook],
                "smtp_host": "127.0.0.1",
                "smtp_port": smtp_port,
                "smtp_from": "bridgecam@example.org",
                "smtp_to": ["ops@example.org"],
                "retry_initial_s": 0.2,
                "retry_max_s": 1.0,
            },
        }
    )
    path = tmp_path / "site.toml"
    path.write_text(site.to_toml())
    return path


def _bridgecam(*args: str) -> list[str]:
    return [sys.executable, "-m", "bridgecam.common.cli", *args]


def _start_notify(site: Path, endpoint: str, state: Path, log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        _bridgecam("notify", str(site), "--connect", endpoint, "--state-dir", str(state), "--health-period-s", "0.5"),
        env=subprocess_env(),
        stdout=open(log, "ab"),
        stderr=subprocess.STDOUT,
    )


def _wait_token(session: zenoh.Session, key: str, present: bool = True, timeout_s: float = 60.0) -> None:
    wait_until(lambda: bool(list(session.liveliness().get(key, timeout=1.0))) == present, timeout_s, f"token {key}")


def test_the_service_delivers_every_alarm_once_survives_a_replay_and_honours_an_ack(
    tmp_path: Path, router_endpoint: str
) -> None:
    keys = Keys("b01", "cam0")
    state, log = tmp_path / "state", tmp_path / "notify.log"
    with WebhookServer(fail_first=1) as hook, SmtpServer() as smtp:
        site = _site_file(tmp_path, hook.url, smtp.port)
        zenoh_got: list[dict[str, Any]] = []
        with Service("compensate", keys, client_config(router_endpoint), instance="fake") as comp:
            watch = comp.session.declare_subscriber(
                f"{keys.base}/notifications", lambda s: zenoh_got.append(json.loads(s.payload.to_string()))
            )
            proc = _start_notify(site, router_endpoint, state, log)
            try:
                _wait_token(comp.session, keys.live("notify"))
                # an alarm episode with a flap the clearing hold does not merge (hold 0), a rate alarm, and a
                # duplicated raise (the same event twice): 3 episodes, 3 clearings
                t = time.time_ns()
                events = [
                    Event("alarm_displacement", "T3", "|d| = 4.3 mm exceeds 4 mm", "alarm", 10, t),
                    Event("alarm_displacement", "T3", "|d| = 4.3 mm exceeds 4 mm", "alarm", 10, t),
                    Event("alarm_rate", "T3", "rate 450 mm/s exceeds 400 mm/s", "alarm", 11, t + 1),
                    Event("alarm_cleared", "T3", "rate 80.00 mm/s back below limit", "info", 12, t + 2),
                    Event("alarm_cleared", "T3", "|d| = 3.1 mm back below 4 mm", "info", 20, t + 3),
                    Event("alarm_displacement", "T3", "|d| = 4.8 mm exceeds 4 mm", "alarm", 30, t + 4),
                ]
                for ev in events:
                    comp._publish_events([ev])
                wait_until(lambda: len(hook.bodies()) == 5, what="5 webhook notifications")
                wait_until(lambda: len(smtp.messages) == 5, what="5 e-mails")
                wait_until(lambda: len(zenoh_got) == 5, what="5 notifications on the Zenoh key")
                got = [(b["type"], b["alarm"]) for b in hook.bodies()]
                assert got == [
                    ("raised", "displacement"),
                    ("raised", "rate"),
                    ("cleared", "rate"),
                    ("cleared", "displacement"),
                    ("raised", "displacement"),
                ]
                assert hook.requests == 6  # the first attempt failed (503) and was retried
                open_ep = hook.bodies()[-1]["episode"]
                # restart: the new notify gets the publisher's cached events again (late joiner) and stays quiet
                proc.send_signal(signal.SIGTERM)
                assert proc.wait(30) == 0
                _wait_token(comp.session, keys.live("notify"), present=False)
                restart_at = log.stat().st_size
                proc = _start_notify(site, router_endpoint, state, log)
                _wait_token(comp.session, keys.live("notify"))
                # it did get the replay (6 events, all ignored), and notified nobody
                wait_until(lambda: "6 in all" in log.read_text()[restart_at:], what="the replayed events")
                assert len(hook.bodies()) == 5
                # the acknowledgement goes through the running service (it waits for its token, then asks)
                ack = subprocess.run(
                    _bridgecam("notify", str(site), "--connect", router_endpoint, "--ack", open_ep, "--by", "alice"),
                    env=subprocess_env(),
                    capture_output=True,
                    text=True,
                    timeout=60,
                )
                assert ack.returncode == 0, ack.stderr
                assert json.loads(ack.stdout) == {"episode": open_ep, "acked": True, "by": "alice"}
                wait_until(lambda: len(hook.bodies()) == 6, what="the acknowledgement notification")
                comp._publish_events([Event("alarm_cleared", "T3", "|d| = 2 mm back below 4 mm", "info", 40, t + 5)])
                wait_until(lambda: len(hook.bodies()) == 7, what="the last clearing")
                bad = subprocess.run(
                    _bridgecam("notify", str(site), "--connect", router_endpoint, "--ack", "ffffffffffff"),
                    env=subprocess_env(),
                    capture_output=True,
                    text=True,
                    timeout=60,
                )
                assert bad.returncode == 1 and "unknown episode" in bad.stderr
            finally:
                proc.send_signal(signal.SIGTERM)
                proc.wait(30)
                watch.undeclare()
    bodies = hook.bodies()
    assert [b["type"] for b in bodies[5:]] == ["acknowledged", "cleared"]
    assert bodies[6]["acked"] is True and bodies[6]["acked_by"] == "alice"
    keys_seen = [b["id"] for b in bodies]
    assert len(keys_seen) == len(set(keys_seen)), "a notification was delivered twice"
    assert not (state / "dead-letter.jsonl").exists()
    listing = subprocess.run(
        _bridgecam("notify", str(site), "--list", "--state-dir", str(state)),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert listing.returncode == 0 and listing.stdout.count("cleared") == 3, listing.stdout
    assert os.path.getsize(state / "episodes.json") > 0
