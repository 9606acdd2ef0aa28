"""`bridgecam demo --notify-webhook URL --notify-smtp HOST:PORT` against a real local HTTP server and a real local
SMTP server (aiosmtpd): every alarm of the demo's alarm target arrives once by each (one ``raised`` per episode,
one ``cleared`` when it ends, nothing twice), as the events the demo stored say it should; the demo's store also
keeps per-target crops that `bridgecam view --from-store` shows, and its recording renders in a real browser."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pyarrow.dataset as ds
import pytest
import rerun as rr
from notify_servers import SmtpServer, WebhookServer, wait_until

from bridgecam.notify.episodes import CLEAR_KIND, RAISE_KINDS, EpisodeBook
from bridgecam.schemas import messages
from bridgecam.schemas.site import load_site

PY = sys.executable
pytestmark = pytest.mark.timeout(3600)  # a demo plus a browser on a software renderer: minutes
ENV = {**os.environ, "CI": "1"}
SECONDS = "4"  # the smallest demo whose alarm target raises an alarm (measured: |d| = 4.2 mm > 4 mm at about 3 s)


def _bc(*args: str, timeout: float = 1500) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, "-m", "bridgecam.common.cli", *args], capture_output=True, text=True, env=ENV, timeout=timeout
    )


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, WebhookServer, SmtpServer, str]]:
    """One short demo with a webhook receiver, shared by the tests below (the server stays up for them)."""
    out = tmp_path_factory.mktemp("demo") / "demo"
    with WebhookServer() as hook, SmtpServer() as smtp:
        p = _bc(
            "demo", "--seconds", SECONDS, "--out", str(out), "--notify-webhook", hook.url,
            "--notify-smtp", f"127.0.0.1:{smtp.port}", "--notify-email", "ops@example.org",
        )  # fmt: skip
        # the demo ran to its end (its exit code also counts frames lost, which tests/test_integration.py checks)
        assert "frames processed" in p.stdout, (p.stdout[-3000:], p.stderr[-3000:])
        yield out, hook, smtp, p.stdout


def test_every_alarm_of_the_demo_reaches_the_webhook_once_and_crops_are_kept(
    demo: tuple[Path, WebhookServer, SmtpServer, str], tmp_path: Path
) -> None:
    out, hook, smtp, stdout = demo
    site = load_site(out / "site.toml")
    (alarm,) = site.alarms
    table = ds.dataset(out / "store" / "stream=events", format="parquet", partitioning="hive").to_table()
    events = sorted(
        (
            e
            for b in table.to_batches()
            for e in messages.events_from_table(messages.upgrade(b, "events"))
            if e.subject == alarm.target and (e.alarm or e.kind in RAISE_KINDS or e.kind == CLEAR_KIND)
        ),
        key=lambda e: e.t_ns,
    )
    raised = [e for e in events if e.alarm == "raised" or e.kind in RAISE_KINDS]
    assert raised, f"the {SECONDS} s demo raised no alarm on {alarm.target}: {stdout[-2000:]}"
    # events v2 name the alarm (once compensate publishes AlarmEvent.event rows; older ones go by kind)
    assert all(e.alarm_kind in ("displacement", "rate") and e.alarm_threshold > 0 for e in events if e.alarm)
    # what the stored events call for, by the notify core's own rules (an episode per alarm, one clearing)
    expected = Counter(
        (n.type, n.episode)
        for n in EpisodeBook().on_events(events, site.bridge, site.camera.id)
        if n.type in ("raised", "cleared")
    )
    wait_until(lambda: len(hook.bodies()) >= sum(expected.values()), 60, "the webhook deliveries")
    got = Counter((b["type"], b["episode"]) for b in hook.bodies() if b["target"] == alarm.target)
    assert got == expected  # every alarm once, every clearing once, nothing twice
    assert all(n == 1 for n in got.values())
    assert {b["alarm"] for b in hook.bodies() if b["type"] == "raised"} <= {"displacement", "rate"}
    # and the same, once each, by e-mail through the real SMTP server (X-Bridgecam-Id: <episode>-<type>)
    wait_until(lambda: len(smtp.messages) >= sum(expected.values()), 60, "the e-mails")
    mails = Counter(
        tuple(line.split(": ", 1)[1].strip().rsplit("-", 1)[::-1])
        for _, rcpts, raw in smtp.messages
        for line in raw.splitlines()
        if line.startswith("X-Bridgecam-Id: ") and rcpts == ["ops@example.org"]
    )
    assert mails == expected, (mails, expected)
    # the store kept crops of every target, a few a second, and the replay from the lake alone shows them
    crops = ds.dataset(out / "store" / "stream=crops", format="parquet", partitioning="hive").to_table()
    per_target = Counter(crops.column("target_id").to_pylist())
    assert set(per_target) == {t.id for t in site.targets}
    assert all(2 <= n <= 2 * float(SECONDS) + 2 for n in per_target.values()), per_target  # 2 Hz
    rrd = tmp_path / "replay.rrd"
    r = _bc(
        "view", "--from-store", str(out / "store"), "--bridge", site.bridge,
        "--from", "1970-01-01T00:00:00Z", "--to", "2100-01-01T00:00:00Z", "--sink", f"rrd:{rrd}",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    crop_entities = {
        ch.entity_path
        for ch in rr.chunk.RrdReader(rrd).store().stream()
        if ch.entity_path.endswith("/crop") and "Image:buffer" in ch.to_record_batch().schema.names
    }
    assert len(crop_entities) == len(site.targets)


def test_every_view_of_the_demo_recording_renders_in_headless_chromium(
    demo: tuple[Path, WebhookServer, SmtpServer, str], tmp_path: Path
) -> None:
    """The web viewer's screenshot of the demo's own recording (bench/view_screenshots.py, the recording's own
    blueprint, in Debian's headless chromium, which `make test` installs): every view present and drawn, the
    crops with their fit included (tests/test_view_screenshots.py shows the check failing on views without
    data)."""
    assert shutil.which("chromium"), "Debian's chromium is needed: `make test` installs it (apt-get install chromium)"
    out, _, _, _ = demo
    res_path = tmp_path / "result.json"
    cmd = [
        PY, str(Path(__file__).resolve().parents[1] / "bench" / "view_screenshots.py"),
        "--rrd", str(out / "bridgecam.rrd"), "--window", "1200x900", "--out", str(res_path),
        "--wait-s", "1500",
    ]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=1800)
    assert res_path.exists(), p.stderr[-3000:]
    res = json.loads(res_path.read_text())
    site = load_site(out / "site.toml")
    assert res["targets"] == [t.id for t in site.targets]
    missing = [v["view"] for v in res["views"] if not v["rendered"]]
    assert not missing and p.returncode == 0, (missing, p.stdout[-3000:], p.stderr[-3000:])
    assert len(res["views"]) == 5 + 4 * len(site.targets)
