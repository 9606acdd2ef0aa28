"""The command line: complete --help for every subcommand; a bad site config is a clear message and exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bridgecam.cli import COMMANDS, build_parser


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_subcommand_has_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert f"bridgecam {command}" in out
    assert COMMANDS[command][1].split(":")[0] in out  # the description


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
        [sys.executable, "-m", "bridgecam.cli", command, str(bad), *extra], capture_output=True, text=True, timeout=60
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
            "bridgecam.cli",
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
