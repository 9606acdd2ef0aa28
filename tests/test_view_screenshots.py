"""The browser check of the inspection view (bench/view_screenshots.py) can fail: on real headless-Chromium
screenshots made by that script, it finds exactly the views that have no data empty, and nothing rendered while
the viewer is still loading. (tests/test_demo_notify.py runs the browser itself on the demo's recording.)

The two screenshots in tests/data were taken by

    python bench/view_screenshots.py --synthetic view.rrd --frames 30 --window 1200x900 --silent-target X9

on a machine with two CPU-burning processes beside it: the final one (``view-silent-target-x9.png``: target X9 is
in the site and the blueprint but logs nothing) and one taken while the viewer was loading the recording
(``view-loading.png``)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"
TARGETS = ["P1", "M1", "M2", "M3", "P2", "X9"]


@pytest.fixture(scope="module")
def shots() -> ModuleType:
    """The bench script, as a module."""
    spec = importlib.util.spec_from_file_location("view_screenshots", REPO / "bench" / "view_screenshots.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["view_screenshots"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_the_check_finds_exactly_the_views_without_data_empty(shots: ModuleType) -> None:
    rows = shots.check(DATA / "view-silent-target-x9.png", TARGETS)
    assert len(rows) == 5 + 4 * len(TARGETS)
    empty = {str(r["view"]) for r in rows if not r["rendered"]}
    assert empty == {"X9 crop", "X9 dx dy", "X9 sigma blur", "X9 contrast residual"}


def test_nothing_counts_as_rendered_while_the_viewer_is_loading(shots: ModuleType) -> None:
    rows = shots.check(DATA / "view-loading.png", TARGETS)
    assert rows and not any(r["rendered"] for r in rows)
