"""Short versions of the fault matrix (bench/faults.py): a fault while records stream loses and duplicates
nothing in the store."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
from faults import run_fault

pytestmark = pytest.mark.timeout(1200)


@pytest.mark.parametrize("fault", ["kill-compensate", "kill-router", "router-down", "slow-view"])
def test_a_fault_while_streaming_loses_and_duplicates_no_record(fault: str) -> None:
    r = run_fault(fault, seconds=5.0, rate_hz=20.0, down_s=3.0)
    assert (r.lost, r.dup) == (0, 0), r
    assert r.stored_frames == r.frames
