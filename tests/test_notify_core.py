"""The notification core without the bus: episodes (one per alarm, one clearing, de-duplicated replays, hysteresis in
time, acknowledgements, reminders), the state file, the retry schedule and the message texts."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from bridgecam.notify import message
from bridgecam.notify.delivery import redact, retry_delays
from bridgecam.notify.episodes import EpisodeBook, alarm_of_clear, episode_id
from bridgecam.schemas.messages import Event
from bridgecam.schemas.site import SiteConfigError, parse_site

S = 1_000_000_000
B, C = "b01", "cam0"


def raised(t_s: float, target: str = "T3", kind: str = "alarm_displacement") -> Event:
    text = (
        "|d| = 4.200 mm exceeds 4 mm (dx 0.1, dy 4.2)"
        if kind == "alarm_displacement"
        else "rate 512 mm/s exceeds 400 mm/s"
    )
    return Event(kind, target, text, "alarm", seq=int(t_s * 60), t_ns=int(t_s * S))


def cleared(t_s: float, target: str = "T3", alarm: str = "displacement") -> Event:
    text = "|d| = 3.500 mm back below 4 mm" if alarm == "displacement" else "rate 100.00 mm/s back below limit"
    return Event("alarm_cleared", target, text, "info", seq=int(t_s * 60), t_ns=int(t_s * S))


def types(notices: list) -> list[str]:
    return [n.type for n in notices]


def test_one_notification_per_episode_and_one_on_clearing() -> None:
    book = EpisodeBook()
    out = book.on_events([raised(10), raised(10.5), cleared(12), raised(20), cleared(25)], B, C)
    assert types(out) == ["raised", "cleared", "raised", "cleared"]
    assert out[0].episode == out[1].episode != out[2].episode == out[3].episode
    assert out[0].episode == episode_id(B, C, "T3", "displacement", 10 * S)
    assert out[1].t_cleared_ns == 12 * S and out[1].severity == "info"


def test_the_same_events_replayed_after_a_restart_notify_nobody() -> None:
    events = [raised(10), cleared(12), raised(20)]
    book = EpisodeBook()
    first = book.on_events(events, B, C)
    assert types(first) == ["raised", "cleared", "raised"]
    assert book.on_events(events, B, C) == []  # replayed in order
    assert book.on_events(list(reversed(events)), B, C) == []  # and out of order: an old clearing ends nothing
    assert book.current(B, C, "T3", "displacement") is not None  # the episode raised at 20 s is still open
    assert book.suppressed == 6


def test_replays_are_suppressed_across_a_restart_through_the_state_file(tmp_path: Path) -> None:
    state = tmp_path / "episodes.json"
    book = EpisodeBook()
    book.on_events([raised(10), cleared(12), raised(20)], B, C)
    book.save(state)
    again = EpisodeBook()
    assert again.load(state) == 2
    assert again.on_events([raised(10), cleared(12), raised(20)], B, C) == []
    assert types(again.on_events([cleared(30)], B, C)) == ["cleared"]


def test_a_corrupt_state_file_is_moved_aside_and_the_book_starts_empty(tmp_path: Path) -> None:
    state = tmp_path / "episodes.json"
    state.write_text("{not json")
    book = EpisodeBook()
    assert book.load(state) == 0
    assert (tmp_path / "episodes.json.bad").exists()
    assert types(book.on_events([raised(1)], B, C)) == ["raised"]


def test_displacement_and_rate_alarms_are_separate_episodes_cleared_by_their_own_message() -> None:
    book = EpisodeBook()
    out = book.on_events([raised(1), raised(1.5, kind="alarm_rate"), cleared(2, alarm="rate"), cleared(3)], B, C)
    assert [(n.type, n.alarm) for n in out] == [
        ("raised", "displacement"),
        ("raised", "rate"),
        ("cleared", "rate"),
        ("cleared", "displacement"),
    ]
    assert alarm_of_clear("rate 1 mm/s back below limit") == "rate"
    assert alarm_of_clear("|d| = 1 mm back below 4 mm") == "displacement"
    assert alarm_of_clear("something else") is None


def test_targets_and_cameras_do_not_share_episodes() -> None:
    book = EpisodeBook()
    out = book.on_events([raised(1, "T2"), raised(1, "T3")], B, C) + book.on_events([raised(1, "T3")], B, "cam1")
    assert types(out) == ["raised"] * 3
    assert len({n.episode for n in out}) == 3


def test_an_alarm_flapping_within_the_hold_is_one_episode_cleared_after_the_hold() -> None:
    book = EpisodeBook(clear_hold_s=5.0)
    out = book.on_events([raised(10), cleared(11), raised(12), cleared(13), raised(14), cleared(15)], B, C)
    assert types(out) == ["raised"]
    assert book.tick(19 * S) == []  # 4 s after the last clearing: still held
    done = book.tick(20 * S)
    assert types(done) == ["cleared"] and done[0].t_cleared_ns == 15 * S
    assert book.episodes[out[0].episode].raises == 3
    assert types(book.on_events([raised(30)], B, C)) == ["raised"]  # after the hold: a new episode


def test_acknowledgement_is_notified_once_and_stops_reminders() -> None:
    book = EpisodeBook(reminder_s=60.0)
    (n,) = book.on_events([raised(0)], B, C)
    assert types(book.tick(59 * S)) == []
    assert types(book.tick(60 * S)) == ["reminder"]
    ep, acks = book.acknowledge(n.episode[:6], by="alice", now_ns=70 * S)  # a unique prefix is enough
    assert ep is not None and types(acks) == ["acknowledged"] and acks[0].acked_by == "alice"
    assert book.acknowledge(n.episode, by="bob")[1] == []  # second ack: nothing new
    assert book.tick(500 * S) == []  # no reminders once acknowledged
    assert book.acknowledge("ffffffffffff")[0] is None
    (c,) = book.on_events([cleared(600)], B, C)
    assert c.type == "cleared" and c.acked


def test_retry_schedule_doubles_up_to_the_cap() -> None:
    assert retry_delays(1, 1.0, 60.0) == []
    assert retry_delays(6, 1.0, 10.0) == [1.0, 2.0, 4.0, 8.0, 10.0]
    assert retry_delays(4, 0.5, 60.0, factor=3.0) == [0.5, 1.5, 4.5]
    with pytest.raises(ValueError):
        retry_delays(0, 1.0, 1.0)


def test_message_texts_name_the_bridge_target_episode_and_how_to_acknowledge() -> None:
    (n,) = EpisodeBook().on_events([raised(1_797_292_800)], B, C)
    assert message.subject(n).startswith("[bridgecam] ALARM b01/cam0 T3 displacement: |d| = 4.200 mm")
    body = message.body(n)
    assert body["schema"] == "bridgecam.notification" and body["id"] == f"{n.episode}-raised"
    assert body["raised_at"] == "2026-12-15T00:00:00.000Z"
    json.dumps(body)  # serialisable
    text = message.text(n)
    assert f"--ack {n.episode}" in text and "target:   T3" in text
    mail = message.email(n, "bridgecam@example.org", ["ops@example.org"])
    assert mail["X-Bridgecam-Id"] == f"{n.episode}-raised" and mail["To"] == "ops@example.org"


def _site(notify: dict[str, object]) -> dict[str, object]:
    return {
        "bridge": "b01",
        "camera": {"focal_length_mm": 50, "pixel_pitch_um": 3.45, "width_px": 640, "height_px": 480, "tilt_deg": 2},
        "targets": [
            {"id": "R1", "role": "reference", "distance_m": 10},
            {"id": "R2", "role": "reference", "distance_m": 50},
        ],
        "units": [{"id": "U1", "references": ["R1", "R2"]}],
        "notify": notify,
    }


def test_the_notify_section_is_validated() -> None:
    ok = parse_site(
        _site(
            {
                "webhooks": ["http://127.0.0.1:8080/hook"],
                "smtp_host": "mail",
                "smtp_from": "a@b",
                "smtp_to": ["ops@example.org"],
                "zenoh_key": "ops/alarms/b01",
            }
        )
    )
    assert ok.notify.webhooks == ["http://127.0.0.1:8080/hook"] and ok.notify.retry_attempts == 6
    assert parse_site(_site({})).notify.zenoh  # the defaults: only the Zenoh key
    for bad, field in [
        ({"webhooks": ["ftp://x/y"]}, "notify.webhooks"),
        ({"smtp_host": "mail"}, "notify"),
        ({"smtp_host": "mail", "smtp_from": "a@b", "smtp_to": ["nobody"]}, "notify.smtp_to"),
        ({"zenoh_key": "ops/**"}, "notify.zenoh_key"),
        ({"retry_initial_s": 10, "retry_max_s": 1}, "notify"),
        ({"retry_attempts": 0}, "notify.retry_attempts"),
    ]:
        with pytest.raises(SiteConfigError, match=field.replace(".", r"\.")):
            parse_site(_site(bad))


def test_webhook_credentials_never_reach_logs_or_the_dead_letter_file() -> None:
    assert (
        redact("https://user:s3cret@hooks.example.org:8443/b01/hook?token=abc")
        == "https://hooks.example.org:8443/b01/hook"
    )
    assert redact("http://127.0.0.1:8080/hook") == "http://127.0.0.1:8080/hook"


def test_version_2_events_name_the_alarm_so_no_wording_is_read() -> None:
    """An events-v2 transition says what it is (``alarm``, ``alarm_kind``): a clearing in any wording ends the
    alarm it names, and a raise of an alarm kind notify has no name for still opens an episode."""
    book = EpisodeBook()
    up_rate = Event("alarm_rate", "T3", "rate 512 mm/s exceeds 400 mm/s", "alarm", 600, 10 * S, "raised", "rate", 400.0,
                    "mm/s")  # fmt: skip
    up_disp = Event("alarm_displacement", "T3", "|d| = 4.2 mm", "alarm", 600, 10 * S, "raised", "displacement", 4.0,
                    "mm")  # fmt: skip
    down_rate = Event("alarm_cleared", "T3", "the rate is fine again", "info", 720, 12 * S, "cleared", "rate", 400.0,
                      "mm/s")  # fmt: skip
    out = book.on_events([up_rate, up_disp, down_rate], B, C)
    assert [(n.type, n.alarm) for n in out] == [("raised", "rate"), ("raised", "displacement"), ("cleared", "rate")]
    assert alarm_of_clear(down_rate.message) is None  # the wording alone could not have told which one
    tilt = Event("alarm_tilt", "T3", "tilt above 0.5 deg", "alarm", 800, 14 * S, "raised", "tilt", 0.5, "deg")
    assert [(n.type, n.alarm) for n in book.on_event(tilt, B, C)] == [("raised", "tilt")]
    # a clearing that does not say which alarm, with two open on the target, changes nothing (counted)
    before = book.suppressed
    assert (
        book.on_event(Event("alarm_cleared", "T3", "?", "info", 900, 15 * S, "cleared", "", math.nan, ""), B, C) == []
    )
    assert book.suppressed == before + 1
