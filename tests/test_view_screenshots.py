"""The inspection view in a real browser: bench/view_screenshots.py serves a small recording to the rerun web
viewer bundled in rerun-sdk, screenshots it in headless Chromium (Debian's ``chromium``; ``make test`` installs it
when it is missing) and checks every view of the default blueprint. One target of the site logs nothing, so the
check has to find exactly its four views empty and every other view drawn: a check that passes on a blank or
half-loaded viewer fails here."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(1500)  # a browser on a software renderer: minutes on a busy machine


def test_every_view_of_the_blueprint_renders_in_headless_chromium(tmp_path: Path) -> None:
    assert shutil.which("chromium"), "Debian's chromium is needed: `make test` installs it (apt-get install chromium)"
    out = tmp_path / "result.json"
    cmd = [
        sys.executable, str(REPO / "bench" / "view_screenshots.py"),
        "--synthetic", str(tmp_path / "view.rrd"), "--frames", "30", "--window", "1200x900",
        "--silent-target", "X9", "--out", str(out), "--picture", str(tmp_path / "view.png"),
    ]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "CI": "1"}, timeout=1200)
    assert out.exists(), p.stderr[-3000:]
    res = json.loads(out.read_text())
    views = {v["view"]: v for v in res["views"]}
    assert res["viewport"] is not None, "the viewer never drew the blueprint's layout"
    assert len(views) == 5 + 4 * 6  # the top row and a row of four per target (P1 M1 M2 M3 P2 X9)
    silent = {v for v in views if v.startswith("X9 ")}
    assert {v for v, r in views.items() if not r["rendered"]} == silent, (p.stdout[-4000:], p.stderr[-2000:])
    assert p.returncode == 0 and res["as_expected"]
    assert (tmp_path / "view.png").stat().st_size > 10_000
