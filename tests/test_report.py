"""`bridgecam report` against a simulated bridge whose modes are known: displacement records with modal
frequencies 1.7 Hz and 4.3 Hz (plus noise, drift, lost frames and a gap) written into a real Parquet lake with
the store's ParquetSink, read back by the report; the picked and the tracked frequencies must be within half the
Welch resolution. The tracking core must follow a mode whose frequency drops half-way through."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from zenoh_fixtures import subprocess_env

from bridgecam.app import modal
from bridgecam.app.report import ReportError, build_report, parse_time
from bridgecam.schemas import messages
from bridgecam.store.parquet_sink import ParquetSink

FS_HZ = 50.0
T0_NS = parse_time("2026-12-15T10:00:00Z")
MODES_HZ = (1.7, 4.3)


def _rows(
    target: str, role: str, t_s: np.ndarray, dx: np.ndarray, dy: np.ndarray, methods: tuple[str, ...]
) -> pa.Table:
    n = t_s.size
    cols: dict[str, list[object]] = {f.name: [] for f in messages.DISPLACEMENTS}
    for m in methods:
        noise_raw = 0.3 if m == "none" else 0.0
        cols["bridge"] += ["b01"] * n
        cols["camera"] += ["cam0"] * n
        cols["seq"] += list(range(n))
        cols["t_capture_ns"] += list((T0_NS + np.round(t_s * 1e9)).astype(np.int64))
        cols["target_id"] += [target] * n
        cols["unit_id"] += ["U1"] * n
        cols["role"] += [role] * n
        cols["method"] += [m] * n
        cols["raw_dx_mm"] += list(dx + noise_raw)
        cols["raw_dy_mm"] += list(dy + 0.5 * np.sin(2 * np.pi * 0.05 * t_s))  # camera drift left in raw
        cols["dx_mm"] += list(dx)
        cols["dy_mm"] += list(dy)
        cols["dz_mm"] += [float("nan")] * n
        cols["sigma_dx_mm"] += [0.02] * n
        cols["sigma_dy_mm"] += [0.03] * n
        cols["scale_x_mm_per_px"] += [0.5] * n
        cols["scale_y_mm_per_px"] += [0.5] * n
        cols["flags"] += [0] * n
        cols["t_compute_ns"] += [0] * n
    return pa.table(cols, schema=messages.DISPLACEMENTS)


@pytest.fixture(scope="module")
def lake(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    """20 min at 50 Hz of a deck target with two modes, a static reference, and an alarm event."""
    root = tmp_path_factory.mktemp("lake") / "store"
    rng = np.random.default_rng(7)
    duration_s = 1200.0
    t = np.arange(int(duration_s * FS_HZ)) / FS_HZ
    t = t + rng.normal(0, 0.0005, t.size)  # capture-time jitter
    keep = rng.random(t.size) > 0.02  # 2 % of the frames lost
    keep &= ~((t > 300) & (t < 305))  # and a 5 s outage
    t = t[keep]
    dy = 1.2 * np.sin(2 * np.pi * MODES_HZ[0] * t) + 0.4 * np.sin(2 * np.pi * MODES_HZ[1] * t + 1.0)
    dy += rng.normal(0, 0.08, t.size)
    dx = 0.15 * np.sin(2 * np.pi * MODES_HZ[1] * t) + rng.normal(0, 0.05, t.size)
    dy[rng.random(t.size) < 0.001] = np.nan  # a few unmeasurable frames
    dy[(t > 900) & (t < 900.2)] += 8.0  # one exceedance of 4 mm
    sink = ParquetSink(root)
    sink.commit_table(
        _rows("M1", "measuring", t, dx, dy, ("full_pose", "none")), "displacements", "b01/cam0/compensate-0"
    )
    ref = rng.normal(0, 0.02, t.size)
    sink.commit_table(
        _rows("R1", "reference", t, ref, ref, ("full_pose", "none")), "displacements", "b01/cam0/compensate-0"
    )
    ev = messages.events_table(
        [messages.Event("alarm_displacement", "M1", "|d| = 5.2 mm exceeds 4 mm", "alarm", 45000, T0_NS + 900 * 10**9)],
        "b01",
        "cam0",
        "compensate",
    )
    sink.commit_table(ev, "events", "b01/cam0/compensate-0")
    return root, duration_s


def test_the_report_picks_the_known_modal_frequencies(lake: tuple[Path, float], tmp_path: Path) -> None:
    root, duration_s = lake
    out = tmp_path / "report"
    reports = build_report(
        str(root), "b01", T0_NS, T0_NS + int(duration_s * 1e9), out, threshold_mm=4.0, window_s=300.0, n_modes=3
    )
    assert sorted(reports) == ["M1", "R1"]
    m1 = reports["M1"]
    res = m1.resolution_hz
    assert res == pytest.approx(0.05, rel=0.01) and m1.method == "full_pose"
    # mode 1 lies at 1.60 Hz for half the period and 1.70 Hz for the other: both show; mode 2 at 4.3 Hz
    picked = m1.modes_hz
    assert len(picked) == 2, picked  # two modes, no spurious third peak
    for f, f_true in zip(picked, MODES_HZ):
        assert abs(f - f_true) <= 0.5 * res, (picked, MODES_HZ)
    # tracked per 5-min window (the lost frames and the 5 s outage included)
    track = np.array([w["modes_hz"] for w in m1.tracking])
    assert track.shape == (4, 2)
    assert np.all(np.abs(track - np.array(MODES_HZ)) <= 0.5 * res), track
    # peaks, RMS, exceedances; the uncertainty
    dy = m1.stats["dy_mm"]
    assert dy["exceedances"] == 1 and 0.1 <= dy["time_above_s"] <= 0.3
    assert dy["peak_mm"] > 6.0 and dy["rms_mm"] == pytest.approx(np.sqrt(1.2**2 / 2 + 0.4**2 / 2 + 0.08**2), rel=0.05)
    assert dy["missing"] > 0 and m1.mean_sigma_mm["dy"] == pytest.approx(0.03)
    assert reports["R1"].modes_hz == []  # noise only: no natural frequency claimed
    assert [a["kind"] for a in m1.alarms] == ["alarm_displacement"]
    # self-contained HTML with inline images, an index and the JSON
    page = Path(m1.html_path).read_text()
    assert page.count('src="data:image/png;base64,') == 3
    assert not re.search(r'(src|href)="(https?:)?//', page)
    assert "4.30" in page and "alarm_displacement" in page
    assert "b01_cam0_M1.html" in (out / "index.html").read_text()
    doc = json.loads((out / "report.json").read_text())
    assert doc["targets"]["M1"]["modes_hz"] == pytest.approx(picked)


def test_the_report_command_writes_pages_and_rejects_an_empty_period(lake: tuple[Path, float], tmp_path: Path) -> None:
    root, _ = lake
    cmd = [sys.executable, "-m", "bridgecam.common.cli", "report", "--root", str(root), "--bridge", "b01"]
    ok = subprocess.run(
        [
            *cmd,
            "--from",
            "2026-12-15T10:00:00Z",
            "--to",
            "2026-12-15T10:10:00Z",
            "--out",
            str(tmp_path / "r"),
            "--targets",
            "M1",
        ],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ok.returncode == 0, ok.stderr
    assert "M1" in ok.stdout and (tmp_path / "r" / "b01_cam0_M1.html").exists()
    assert not (tmp_path / "r" / "b01_cam0_R1.html").exists()
    empty = subprocess.run(
        [*cmd, "--from", "2026-12-16T10:00:00Z", "--to", "2026-12-16T11:00:00Z", "--out", str(tmp_path / "e")],
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert empty.returncode == 2 and "no displacements" in empty.stderr
    with pytest.raises(ReportError, match="ISO 8601"):
        parse_time("yesterday")


def test_uniform_resampling_fills_lost_frames_and_flags_long_gaps() -> None:
    t = (np.arange(1000) * 20_000_000).astype(np.int64)  # 50 Hz
    x = np.sin(2 * np.pi * 2.0 * t * 1e-9)
    keep = np.ones(t.size, bool)
    keep[100:103] = False  # 3 frames lost: interpolated
    keep[500:600] = False  # 2 s gap: filled with the mean
    u = modal.uniform(t[keep], x[keep])
    assert u is not None and u.values.size == 1000 and u.dt_s == pytest.approx(0.02)
    assert abs(u.values[101] - x[101]) < 0.05
    assert np.allclose(u.values[510:590], np.mean(x[keep]))
    assert u.filled == pytest.approx(0.103, abs=0.002)
    assert modal.uniform(t[:5], x[:5]) is None


def test_running_stats_counts_exceedances_across_chunks() -> None:
    x = np.array([0, 5, 6, 0, 0, -7, 0, 5], dtype=float)
    t = np.arange(x.size, dtype=np.int64)
    whole = modal.series_stats(t, x, threshold=4.0)
    parts = modal.RunningStats(4.0)
    parts.add(t[:2], x[:2])
    parts.add(t[2:], x[2:])  # an exceedance running across the chunk boundary counts once
    for s in (whole, parts):
        assert (s.exceedances, s.samples_above, s.peak, s.min, s.max) == (3, 4, 7.0, -7.0, 6.0)
    assert whole.rms == pytest.approx(np.sqrt(np.mean(x * x)))


def test_tracking_follows_a_mode_whose_frequency_drops() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(int(600 * FS_HZ)) / FS_HZ
    f1 = np.where(t < 300, 1.70, 1.60)  # e.g. stiffness lost half-way
    phase = np.cumsum(2 * np.pi * f1 / FS_HZ)
    x = np.sin(phase) + rng.normal(0, 0.05, t.size)
    nper = modal.nperseg_for(FS_HZ, 0.05, t.size)
    tracked = []
    for k in range(4):  # 150 s windows
        f, p = modal.spectrum(x[k * 7500 : (k + 1) * 7500], FS_HZ, nper)
        tracked += modal.track_modes(f, p, [1.7], band_hz=0.15)
    assert np.allclose(tracked, [1.7, 1.7, 1.6, 1.6], atol=0.025), tracked
