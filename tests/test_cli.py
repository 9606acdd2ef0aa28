"""The command line: complete --help for every subcommand; a bad site config is a clear message and exit 2."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from bridgecam.common.cli import PROVIDER, build_parser, describe, installed_commands, main

ALL_COMMANDS = sorted(PROVIDER)


def test_every_command_of_the_repository_is_installed_by_the_dev_install() -> None:
    assert sorted(installed_commands()) == ALL_COMMANDS


@pytest.mark.parametrize("command", ALL_COMMANDS)
def test_every_subcommand_has_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser(command).parse_args([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert f"bridgecam {command}" in out
    module = importlib.import_module(installed_commands()[command])
    assert describe(module).split(":")[0].split()[0] in out  # the description


def test_a_command_that_is_not_installed_names_its_distribution(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    only_capture = {"capture": "bridgecam.capture.service"}
    monkeypatch.setattr("bridgecam.common.cli.installed_commands", lambda: only_capture)
    assert main(["demo"]) == 2
    assert "pip install ./app" in capsys.readouterr().err
    assert main(["--log-level", "INFO", "view", "site.toml"]) == 2
    assert "pip install ./services/view" in capsys.readouterr().err


SERVICE_COMMANDS = ["capture", "detect", "compensate", "store", "view", "run", "process"]


@pytest.mark.parametrize("command", SERVICE_COMMANDS)
def test_invalid_site_config_gives_a_clear_message_and_a_nonzero_exit(command: str, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'bridge = "b1"\n[camera]\nfocal_length_mm = -5\npixel_pitch_um = 3.45\nwidth_px = 4096\nheight_px = 2160\n'
        'tilt_deg = 5\n[[targets]]\nid = "A"\nrole = "reference"\n[[targets]]\nid = "B"\nrole = "reference"\n'
        '[[units]]\nid = "u"\nreferences = ["A", "B"]\n'
    )
    extra = ["--source", str(tmp_path), "--out", str(tmp_path / "o")] if command == "process" else []
    p = subprocess.run(
        [sys.executable, "-m", "bridgecam.common.cli", command, str(bad), *extra],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2
    text = p.stdout + p.stderr
    assert "camera.focal_length_mm" in text and "greater than 0" in text
    assert "Traceback" not in text


def test_process_reports_a_missing_source_folder_clearly(tmp_path: Path) -> None:
    site = Path(__file__).parent.parent / "examples" / "site-folder.toml"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "bridgecam.common.cli",
            "process",
            str(site),
            "--source",
            str(tmp_path / "nope"),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2 and "does not exist" in p.stderr and "Traceback" not in p.stderr


def test_profile_writes_the_worker_threads_statistics_on_every_exit(tmp_path: Path) -> None:
    """``--profile PATH`` (every service): cProfile statistics that pstats reads, also when the service exits
    with an error (here a bad site config)."""
    import pstats

    bad = tmp_path / "bad.toml"
    bad.write_text('bridge = "b1"\n')
    out = tmp_path / "compensate.pstats"
    p = subprocess.run(
        [sys.executable, "-m", "bridgecam.common.cli", "compensate", str(bad), "--profile", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2, p.stderr
    stats = pstats.Stats(str(out))
    assert any(fn == "load_site_or_exit" for (_, _, fn) in stats.stats)  # type: ignore[attr-defined]
