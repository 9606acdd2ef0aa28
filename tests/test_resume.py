"""The pure parts of a restarted compensate's resume (services/compensate/resume.py): the progress file, the
decision on the first frame, the store's answer grouped into frames, and the wait for a store that lags. The
whole of it with real processes: tests/test_exactly_once.py."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from compensate_scene import SLIDE, observe, pose, world_corners

from bridgecam.compensate.resume import Gap, Progress, ProgressFile, Resume, frames_in, recover
from bridgecam.schemas import messages as m

T0 = 1_000_000_000
DT = 10_000_000


def _corners(seqs: list[int]) -> pa.Table:
    corners_w = world_corners(SLIDE)
    R, t = pose()
    rng = np.random.default_rng(0)
    batches = [m.corners_table(observe(corners_w, R, t, seq=s, noise_px=0.01, rng=rng), "b", "c") for s in seqs]
    return pa.Table.from_batches(batches)


def test_the_progress_file_claims_only_what_was_handled_a_tick_ago(tmp_path: Path) -> None:
    path = tmp_path / "progress.json"
    p = ProgressFile(path)
    assert p.load() == (None, None)
    p.handled(10, T0)  # a first run writes the frame before its first one at once
    assert json.loads(path.read_text()) == {"seq": 9, "t_ns": T0 - 1}
    p.handled(11, T0 + DT)
    p.tick()  # the previous tick had handled nothing yet
    assert json.loads(path.read_text())["seq"] == 9
    p.handled(12, T0 + 2 * DT)
    p.tick()  # what was handled at the tick before: 11
    assert json.loads(path.read_text()) == {"seq": 11, "t_ns": T0 + DT}
    p.close()  # a clean stop: everything handled
    assert json.loads(path.read_text())["seq"] == 12
    again = ProgressFile(path)
    assert again.load() == (Progress(12, T0 + 2 * DT), None)
    again.handled(13, T0 + 3 * DT)  # a restart does not claim the frame before its first one
    assert json.loads(path.read_text())["seq"] == 12


@pytest.mark.parametrize("text", ["", "{", '{"seq": "x", "t_ns": 1}', '{"t_ns": 1}', "[1, 2]"])
def test_a_corrupt_progress_file_means_no_resume_with_a_reason_not_a_crash(tmp_path: Path, text: str) -> None:
    path = tmp_path / "progress.json"
    path.write_text(text)
    last, problem = ProgressFile(path).load()
    assert last is None and problem is not None and str(path) in problem


def test_the_first_new_frame_decides_whether_frames_are_missing() -> None:
    last = Progress(100, T0 + 100 * DT)
    r = Resume(last)
    assert r.first(90, T0 + 90 * DT) is None and r.pending  # a cache replay of a handled frame does not decide
    assert r.first(101, T0 + 101 * DT) is None and not r.pending  # the next frame: nothing missing
    r = Resume(last)
    assert r.first(140, T0 + 140 * DT) == Gap(101, 139, T0 + 100 * DT + 1, T0 + 140 * DT)
    assert not r.pending and r.first(150, T0 + 150 * DT) is None  # decided once
    r = Resume(last)
    assert r.first(3, T0 + 500 * DT) is None and not r.pending  # a new sequence (capture's state was reset)
    assert Resume(None).first(5, T0) is None  # a first run


def test_a_store_answer_becomes_whole_frames_in_order_without_duplicates() -> None:
    table = _corners([7, 5, 6, 6, 9, 4])
    frames = frames_in(table, Gap(5, 8, 0, 10**18))
    assert [b.column("seq")[0].as_py() for b in frames] == [5, 6, 7]
    for b in frames:
        obs = m.observations_from_table(b)  # one frame each, every target once
        assert len(obs.targets) == len(world_corners(SLIDE))
    assert frames_in(table.slice(0, 0), Gap(5, 8, 0, 1)) == []


def test_recover_waits_for_a_lagging_store_and_reports_what_it_could_not_get() -> None:
    gap = Gap(5, 8, 0, 10**18)
    answers = [_corners([5, 6]), _corners([5, 6, 7, 8, 9])]  # the store reaches frame 9 at the second ask
    frames, problem = recover(gap, lambda g: answers.pop(0), 60.0, pause_s=0.0)
    assert problem is None and [b.column("seq")[0].as_py() for b in frames] == [5, 6, 7, 8]

    now = [0.0]

    def clock() -> float:
        now[0] += 1.0
        return now[0]

    frames, problem = recover(gap, lambda g: _corners([5, 6]), 3.0, clock=clock, pause_s=0.0)
    assert [b.column("seq")[0].as_py() for b in frames] == [5, 6]
    assert problem is not None and "had not reached frame 9" in problem and "up to 6" in problem
    frames, problem = recover(gap, lambda g: None, 3.0, clock=clock, pause_s=0.0)
    assert frames == [] and problem is not None and "no store answered" in problem and "5..8" in problem
