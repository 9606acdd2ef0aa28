"""The pier–central link cut while capture streams (issue 10 §5): real routers, a pier and a central one, linked
through a TCP proxy of the test that closes and refuses connections; capture (synthetic source paced at the
camera's rate, spool on) at the pier, detect, compensate and store centrally. Short versions of
``bench/faults.py --faults link-cut``: a 10 s cut that closes the connections (noticed at once), and a 20 s
black hole (noticed only when Zenoh's 10 s lease runs out: what was sent into it comes back from the spool's
tail window). Both on the documented secure topology: deploy/profiles/pier.json5 and central.json5, TLS with
mutual certificates and the generated ACL. Nothing stored is lost or duplicated, the spool says so in the stored events, and the copies
the spool sent again were dropped by detect as duplicates."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
from faults import run_link_cut

pytestmark = pytest.mark.timeout(1200)


@pytest.mark.parametrize(("cut_s", "blackhole"), [(10.0, False), (20.0, True)], ids=["closed", "blackhole"])
def test_a_cut_pier_central_link_loses_and_duplicates_no_frame_and_the_spool_reports_it(
    cut_s: float, blackhole: bool
) -> None:
    r = run_link_cut(cut_s=cut_s, before_s=5.0, after_s=5.0, blackhole=blackhole, secure=True)
    assert (r.lost, r.dup) == (0, 0), r
    assert r.stored_frames == r.frames and r.capture_exit == 0, r
    assert r.frames_dropped == 0, r  # the spool had room: nothing dropped by its policy
    assert r.spooled is not None and r.spooled >= 10 * 5, r  # about 10 s of frames at the run's rate went to disk
    assert r.resent_dup is not None and r.resent_dup > 0, r  # the tail window was sent again, dropped as duplicates
    assert r.stored_spool_events >= 2, r  # "unreachable, spooling" and "caught up"
