"""``bridgecam process --datum / --save-datum``: recordings processed apart share one zero (DESIGN.md rule 15).

One recording of the bridge model, split in two folders: part 1 processed with ``--save-datum``, part 2 with
``--datum`` gives the displacements of the whole recording processed in one run; part 2 alone (a new zero) does
not. A datum file that is missing or unusable is an error, never a silent new zero.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from bridgecam.capture.sources import natural_key
from bridgecam.compensate.datum import Datum, read_state
from bridgecam.schemas.site import load_site, parse_site
from bridgecam.sim.export import export_scenario

pytestmark = pytest.mark.timeout(600)

ENV = {**os.environ, "CI": "1"}


def _process(site: Path, source: Path, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "bridgecam.common.cli", "process", str(site), "--source", str(source),
         "--out", str(out), *extra],
        capture_output=True, text=True, timeout=500, env=ENV,
    )  # fmt: skip


def _disp(out: Path) -> pl.DataFrame:
    return pl.read_parquet(out / "displacements.parquet").sort(["seq", "target_id", "method"])


def test_a_recording_split_in_two_runs_shares_the_zero_of_the_whole_with_save_datum_and_datum(tmp_path: Path) -> None:
    src = tmp_path / "rec"
    export_scenario("bridge-model", src, frames=slice(0, 1200, 100))  # 12 frames over the whole motion
    site = load_site(src / "site.toml")
    data = site.model_dump(mode="json", exclude_none=True)
    data["compensation"]["also_compute"] = ["paper", "none"]
    site_path = tmp_path / "site.toml"
    site_path.write_text(parse_site(data).to_toml())
    pngs = sorted(src.glob("*.png"), key=lambda p: natural_key(p.name))
    parts = [tmp_path / "part1", tmp_path / "part2"]
    for k, part in enumerate(parts):
        part.mkdir()
        for f in pngs[6 * k : 6 * (k + 1)]:
            shutil.copy(f, part / f.name)
    datum_file = tmp_path / "datum.json"

    whole = _process(site_path, src, tmp_path / "whole")
    first = _process(site_path, parts[0], tmp_path / "p1", "--save-datum", str(datum_file))
    second = _process(site_path, parts[1], tmp_path / "p2", "--datum", str(datum_file))
    alone = _process(site_path, parts[1], tmp_path / "alone")
    for p in (whole, first, second, alone):
        assert p.returncode == 0, p.stderr[-3000:]

    # the saved datum is the whole run's: the same frame, the same corners
    (saved,) = read_state(datum_file).values()
    ev_whole = pl.read_parquet(tmp_path / "whole" / "events.parquet")
    (msg,) = ev_whole.filter(pl.col("kind") == "datum_set")["message"].to_list()
    np.testing.assert_allclose(saved.corners_xy_px, Datum.from_dict(json.loads(msg)).corners_xy_px, atol=1e-9)
    kinds = pl.read_parquet(tmp_path / "p2" / "events.parquet")["kind"].to_list()
    assert "datum_loaded" in kinds and "datum_set" not in kinds

    w = _disp(tmp_path / "whole").filter(pl.col("seq") >= 6).with_columns(pl.col("seq") - 6)
    b, c = _disp(tmp_path / "p2"), _disp(tmp_path / "alone")
    assert w.select("seq", "target_id", "method").equals(b.select("seq", "target_id", "method"))
    meas = (w["role"] == "measuring").to_numpy()
    for method in ("none", "paper", "full_pose"):
        sel = meas & (w["method"] == method).to_numpy()
        for col in ("dx_mm", "dy_mm"):
            wv, bv, cv = (x[col].to_numpy()[sel] for x in (w, b, c))
            sigma = w[col.replace("d", "sigma_d", 1)].to_numpy()[sel]  # the tracker restarts: detection noise
            same = np.abs(bv - wv)
            assert np.all(same <= 2 * sigma), (method, col, same.max(), sigma.min())
            # part 2 on its own zero is off by the motion between the two zeros: far more than the noise
            print(
                f"{method} {col}: |split - whole| <= {same.max():.4f} mm; |alone - whole| up to {np.abs(cv - wv).max():.3f} mm"
            )
            assert np.max(np.abs(cv - wv)) > 20 * float(same.max()), (method, col, np.abs(cv - wv).max())


def test_a_missing_or_unusable_datum_file_is_an_error_not_a_new_zero(tmp_path: Path) -> None:
    src = tmp_path / "rec"
    export_scenario("bridge-model", src, frames=2)
    site = src / "site.toml"
    missing = _process(site, src, tmp_path / "o1", "--datum", str(tmp_path / "nope.json"))
    assert missing.returncode == 2 and "does not exist" in missing.stderr
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    corrupt = _process(site, src, tmp_path / "o2", "--datum", str(bad))
    assert corrupt.returncode == 2 and "not valid JSON" in corrupt.stderr
    other = tmp_path / "other.json"  # a datum of the same unit with other targets
    units = load_site(site).units
    u = units[0]
    ids = list(u.references) + list(u.measuring)
    d = Datum(u.id, tuple(ids[:-1]), 0, (0,), np.zeros((len(ids) - 1, 2, 2)), np.zeros((len(ids) - 1, 2, 2)))
    other.write_text(json.dumps({"version": 1, "units": {u.id: d.to_dict()}}))
    mismatch = _process(site, src, tmp_path / "o3", "--datum", str(other))
    assert mismatch.returncode == 2 and "re-baseline" in mismatch.stderr, mismatch.stderr
    assert not (tmp_path / "o3" / "displacements.parquet").exists()
