"""Progress with rate and ETA: the plain line (no terminal), the bar on a terminal, and `bridgecam process` /
`bridgecam sim` reporting it in their logs."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest
from zenoh_fixtures import subprocess_env

from bridgecam.common import progress
from bridgecam.common.progress import Progress, format_eta, progress_line


def test_the_plain_line_has_count_percent_rate_and_eta() -> None:
    assert progress_line("process", 300, 1200, 6.0, "frame") == (
        "process: 300/1200 frames (25%), 50.0 frames/s, ETA 0:00:18"
    )
    assert progress_line("sim", 10, None, 2.0, "frame", rejected=1) == "sim: 10 frames, 5.0 frames/s, rejected 1"
    assert format_eta(3725) == "1:02:05" and format_eta(float("inf")) == "?" and format_eta(float("nan")) == "?"


def test_without_a_terminal_it_logs_lines(caplog: pytest.LogCaptureFixture) -> None:
    assert not progress.use_bar()  # pytest captures stderr: not a terminal
    with caplog.at_level(logging.INFO):
        with Progress(4, "job", unit="frame", log_every_s=0.0) as p:
            for _ in range(4):
                p.update(1)
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0].startswith("job: 1/4 frames (25%)") and "ETA" in lines[0]
    assert lines[-1].startswith("job: 4/4 frames (100%)") and lines[-1].endswith("(done)")


def test_on_a_terminal_it_draws_a_tqdm_bar(tmp_path: Path) -> None:
    out = tmp_path / "bar.txt"
    with open(out, "w") as f:
        with Progress(10, "job", unit="frame", stream=f, bar=True) as p:
            p.update(10, rejected=0)
    text = out.read_text()
    assert "job" in text and "10/10" in text and "frame/s" in text


def test_sim_and_process_report_progress_in_their_logs(tmp_path: Path) -> None:
    cli = [sys.executable, "-m", "bridgecam.common.cli"]
    sim = subprocess.run(
        [*cli, "sim", "slide-x", str(tmp_path / "frames"), "--frames", "3"],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert sim.returncode == 0, sim.stderr
    assert "sim slide-x: 3/3 frames (100%)" in sim.stderr
    proc = subprocess.run(
        [
            *cli,
            "process",
            str(tmp_path / "frames" / "site.toml"),
            "--source",
            str(tmp_path / "frames"),
            "--out",
            str(tmp_path / "out"),
        ],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "process: 3/3 frames (100%)" in proc.stderr and "ETA" in proc.stderr
