"""Input handling of ``bridgecam process`` and the file sources: pixel types, folder order, video time stamps."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import polars as pl
import pytest

from bridgecam.capture.sources import folder_frames, natural_key, video_frames
from bridgecam.schemas.site import load_site, parse_site
from bridgecam.schemas.types import TargetStatus
from bridgecam.sim.export import export_scenario

pytestmark = pytest.mark.timeout(240)


def test_image_folders_are_read_in_natural_order(tmp_path: Path) -> None:
    for k in (10, 2, 1, 33, 100):
        cv2.imwrite(str(tmp_path / f"frame_{k}.png"), np.full((20, 30), k, np.uint8))
    names = [f.name for f in folder_frames(tmp_path, 10.0)]
    assert names == ["frame_1.png", "frame_2.png", "frame_10.png", "frame_33.png", "frame_100.png"]
    assert sorted(["b10", "a2", "a10", "a1b", "a1a"], key=natural_key) == ["a1a", "a1b", "a2", "a10", "b10"]


def test_video_time_stamps_come_from_the_container_not_the_site_rate(tmp_path: Path) -> None:
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48), False)
    assert w.isOpened()
    for k in range(6):
        w.write(np.full((48, 64), 30 * k, np.uint8))
    w.release()
    frames = list(video_frames(str(path), fps=30.0, t0_ns=1_000))  # the site claims 30 fps; the file is 10 fps
    assert len(frames) == 6
    t = np.array([f.t_capture_ns for f in frames])
    assert t[0] == 1_000
    np.testing.assert_allclose(np.diff(t), 100e6, atol=1e3)  # 100 ms: the container's time stamps


def test_process_measures_16_bit_and_float_frames_and_rejects_a_wrong_type_without_stopping(tmp_path: Path) -> None:
    src = tmp_path / "rec"
    export_scenario("bridge-model", src, frames=6)
    site = load_site(src / "site.toml")
    data = site.model_dump(mode="json", exclude_none=True)
    data["source"] = {"kind": "folder", "path": str(src), "pace": "fast"}
    (tmp_path / "site.toml").write_text(parse_site(data).to_toml())
    pngs = sorted(src.glob("*.png"), key=lambda p: natural_key(p.name))
    assert len(pngs) == 6
    img = cv2.imread(str(pngs[2]), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(pngs[2]), img.astype(np.uint16) * 257)  # 16-bit PNG
    img = cv2.imread(str(pngs[3]), cv2.IMREAD_UNCHANGED)
    pngs[3].unlink()
    cv2.imwrite(str(pngs[3].with_suffix(".tiff")), img.astype(np.float32) / 255.0)  # float TIFF in [0, 1]
    img = cv2.imread(str(pngs[4]), cv2.IMREAD_UNCHANGED)
    pngs[4].unlink()
    cv2.imwrite(str(pngs[4].with_suffix(".tiff")), img.astype(np.int16))  # signed 16-bit: not a pixel type we take
    assert cv2.imread(str(pngs[4].with_suffix(".tiff")), cv2.IMREAD_UNCHANGED).dtype == np.int16
    env = {**os.environ, "CI": "1"}
    p = subprocess.run(
        [sys.executable, "-m", "bridgecam.common.cli", "process", str(tmp_path / "site.toml"), "--source", str(src),
         "--out", str(tmp_path / "out")],
        capture_output=True, text=True, timeout=200, env=env,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    assert "processed 5 frames" in p.stdout and "1 rejected" in p.stdout, p.stdout
    ev = pl.read_parquet(tmp_path / "out" / "events.parquet").filter(pl.col("kind") == "bad_frame")
    assert ev.height == 1 and "int16" in ev["message"][0]
    corners = pl.read_parquet(tmp_path / "out" / "corners.parquet")
    for seq in (2, 3):  # the 16-bit and the float frame are measured like the 8-bit ones
        rows = corners.filter(pl.col("seq") == seq)
        assert rows.height > 0 and (rows["status"] == int(TargetStatus.OK)).all(), rows
    assert 4 not in corners["seq"].to_list()
