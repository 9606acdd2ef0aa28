"""Short versions of the fault matrix (bench/faults.py): a fault while records stream loses and duplicates
nothing in the store (the link cut: tests/test_link_cut.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
from faults import run_fault, run_pipeline

pytestmark = pytest.mark.timeout(1200)


@pytest.mark.parametrize("fault", ["kill-compensate", "kill-router", "router-down", "slow-view"])
def test_a_fault_while_streaming_loses_and_duplicates_no_record(fault: str) -> None:
    r = run_fault(fault, seconds=5.0, rate_hz=20.0, down_s=3.0)
    assert (r.lost, r.dup) == (0, 0), r
    assert r.stored_frames == r.frames


@pytest.mark.parametrize("fault", ["kill-capture", "kill-detect", "kill-router-central"])
def test_a_fault_on_the_secure_pier_central_pipeline_loses_and_duplicates_no_record(fault: str) -> None:
    """The whole pipeline (capture at the pier; detect, compensate, store, view centrally) on the documented
    secure topology (pier.json5, central.json5: TLS, mutual certificates, the generated ACL): capture SIGKILLed
    and restarted replays its source, which the consumers drop as copies; detect SIGKILLed: capture spools
    until a detect is back (the view's subscription to the same regions does not count); the central router
    SIGKILLed and restarted takes the pier's link and every central session back. Every frame is stored once."""
    r = run_pipeline(fault, secure=True, before_s=4.0, after_s=4.0)
    assert (r.lost, r.dup) == (0, 0), r
    assert r.stored_frames == r.frames and r.capture_exit == 0, r
    assert r.recovery_s is not None, r
    assert set(r.peak_rss_mb) == {"capture", "detect", "compensate", "store", "view", "router-pier", "router-central"}


def test_with_detect_at_the_pier_only_corners_cross_the_secure_link_and_nothing_is_lost() -> None:
    """docs/deployment.md 2b: capture and detect at the pier (bridge b03, ``detect = "pier"`` in the inventory),
    compensate, store and view centrally, on the secure topology with the generated ACL and no shared memory
    between the routers (two hosts). Every frame is stored once with a value, and the link carries corners,
    thumbnails, events and health only: in ROI mode the regions alone are ~7.5 KB per target per frame here
    (bench/scale.py wire), and everything measured through the link's proxy, TLS included, is < 2 KB."""
    r = run_pipeline("none", secure=True, wan=True, detect_at="pier", before_s=4.0, after_s=4.0)
    assert (r.lost, r.dup) == (0, 0), r
    assert r.stored_frames == r.frames and r.capture_exit == 0 and r.measured == 1.0, r
    assert r.link_bytes_per_target_frame is not None and r.link_bytes_per_target_frame < 2000, r
