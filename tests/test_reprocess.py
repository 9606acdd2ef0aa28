"""``bridgecam reprocess``: an archive of recordings on a real local Dask cluster (worker processes), one task per
recording, gives exactly what ``bridgecam process`` gives for each; a broken recording is reported, not fatal
(issue 9 §5)."""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from bridgecam.app.process import process
from bridgecam.app.reprocess import recordings, run
from bridgecam.schemas.site import load_site
from bridgecam.sim.export import export_scenario

pytestmark = pytest.mark.timeout(600)

FRAMES = 5


@pytest.fixture(scope="module")
def archive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("archive")
    for name in ("slide-x", "slide-y"):
        export_scenario(name, root / f"day-{name}", frames=FRAMES)
    broken = root / "day-broken"
    broken.mkdir()
    (broken / "site.toml").write_text('bridge = "b01"\n[camera]\nfocal_length_mm = -1\n')
    (root / "not-a-recording").mkdir()  # no site.toml: not part of the archive
    return root


def _sorted_rows(path: Path) -> list[dict]:
    """Rows in a fixed order, NaN as "nan" (so equal rows compare equal), without the compute time stamp."""
    t = pq.read_table(path).drop_columns(["t_compute_ns"])
    rows = [{k: "nan" if isinstance(v, float) and math.isnan(v) else v for k, v in r.items()} for r in t.to_pylist()]
    return sorted(rows, key=lambda r: (r["seq"], r["target_id"], r["method"]))


def test_an_archive_reprocessed_on_dask_gives_what_process_gives_for_each_recording(
    archive: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    args = argparse.Namespace(archive=archive, out=out, scheduler=None, workers=2, max_frames=None)
    assert run(args) == 1  # one recording failed, so the exit status says so
    assert [r.name for r in recordings(archive)] == ["day-broken", "day-slide-x", "day-slide-y"]
    manifest = {o["recording"]: o for o in json.loads((out / "reprocess.json").read_text())}
    assert set(manifest) == {"day-broken", "day-slide-x", "day-slide-y"}
    assert not manifest["day-broken"]["ok"] and "focal_length_mm" in manifest["day-broken"]["error"]
    for name in ("day-slide-x", "day-slide-y"):
        o = manifest[name]
        assert o["ok"] and o["frames"] == FRAMES and o["displacement_rows"] > 0, o
        assert not o["worker"].endswith(f":{os.getpid()}")  # ran in a Dask worker process, not here
        direct = tmp_path / "direct" / name
        process(load_site(archive / name / "site.toml"), str(archive / name), direct)
        for table in ("displacements", "corners", "motion"):
            got, want = out / name / f"{table}.parquet", direct / f"{table}.parquet"
            if table == "displacements":
                assert _sorted_rows(got) == _sorted_rows(want)
            else:
                assert pq.read_table(got).num_rows == pq.read_table(want).num_rows


def test_bad_arguments_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    args = argparse.Namespace(archive=empty, out=tmp_path / "o", scheduler=None, workers=2, max_frames=None)
    assert run(args) == 2 and "no recording" in capsys.readouterr().err
    args.archive = tmp_path / "missing"
    assert run(args) == 2
