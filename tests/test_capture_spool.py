"""Capture's on-disk spool (services/capture/spool.py): bounded, drops oldest whole segments (counted), sends in
order, rewinds over the tail window, survives a reopen, and cuts off a corrupt tail with a counted rejection."""

from __future__ import annotations

from pathlib import Path

import pytest

from bridgecam.capture.outbox import Outbox, SpoolEvent
from bridgecam.capture.spool import Spool, SpoolError, SpoolRecord


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def rec(i: int, size: int = 100, stream: str = "rois") -> SpoolRecord:
    return SpoolRecord(stream, f"att{i}".encode(), bytes([i % 251]) * size, frame_seq=i)


def drain(sp: Spool) -> list[SpoolRecord]:
    out = []
    while (r := sp.peek()) is not None:
        out.append(r)
        sp.commit()
    return out


def test_records_come_back_whole_and_in_the_order_they_were_written(tmp_path: Path) -> None:
    sp = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=4096)
    sent = [rec(i, size=37 * (i % 5)) for i in range(200)]
    for r in sent[:120]:
        sp.append(r)
    got = drain(sp)
    for r in sent[120:]:
        sp.append(r)
    got += drain(sp)
    assert got == sent
    assert sp.pending == 0 and sp.counters.sent == 200 and sp.counters.dropped == 0
    assert len(list(tmp_path.glob("*.spool"))) > 1  # several segments were written


def test_a_full_spool_drops_its_oldest_whole_segments_and_counts_the_dropped_frames(tmp_path: Path) -> None:
    sp = Spool(tmp_path, max_bytes=16384, segment_bytes=4096)
    n = 400
    for i in range(n):
        sp.append(rec(i, stream="rois" if i % 4 else "thumbnails"))  # every 4th is not a frame
        assert sp.nbytes <= 16384
        assert sum(p.stat().st_size for p in tmp_path.glob("*.spool")) == sp.nbytes
    left = drain(sp)
    c = sp.counters
    assert c.dropped > 0 and c.dropped_segments > 0
    assert c.dropped + len(left) == n  # every record is either sent or counted as dropped
    seqs = [r.frame_seq for r in left]
    assert seqs == list(range(n - len(left), n))  # what is left is the newest, contiguous: oldest dropped
    dropped = range(n - len(left))
    assert c.dropped_frames == sum(1 for i in dropped if i % 4)


def test_live_sending_keeps_the_disk_bounded_and_drops_nothing(tmp_path: Path) -> None:
    clock = Clock()
    sp = Spool(tmp_path, max_bytes=16384, segment_bytes=4096, tail_s=1.0, clock=clock)
    for i in range(1000):  # live: each record written then sent; disk stays bounded without dropping anything
        sp.append(rec(i))
        r = sp.peek()
        assert r is not None and r.frame_seq == i
        sp.commit()
        clock.t += 0.1
    assert sp.counters.dropped == 0 and sp.counters.sent == 1000
    assert sp.nbytes <= 16384


def test_rewind_sends_again_what_was_sent_within_the_tail_window_in_order(tmp_path: Path) -> None:
    clock = Clock()
    sp = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=2048, tail_s=5.05, tail_max=1000, clock=clock)
    for i in range(100):
        sp.append(rec(i))
        sp.peek()
        sp.commit()
        clock.t += 0.1  # the last 50 were sent in the last 5 s
    for i in range(100, 110):  # written while the link is down
        sp.append(rec(i))
    assert sp.rewind() == 50
    assert [r.frame_seq for r in drain(sp)] == list(range(50, 110))
    assert sp.rewind() == 60  # what was just sent is the new tail
    clock.t += 10.0
    assert sp.rewind() == 0  # nothing sent within the window


def test_rewind_goes_back_at_most_tail_max_records(tmp_path: Path) -> None:
    clock = Clock()
    sp = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=2048, tail_s=60.0, tail_max=30, clock=clock)
    for i in range(100):
        sp.append(rec(i))
        sp.peek()
        sp.commit()
    assert sp.rewind() == 30
    assert [r.frame_seq for r in drain(sp)] == list(range(70, 100))


def test_rewind_after_puts_back_only_what_went_after_the_consumers_last_frame(tmp_path: Path) -> None:
    clock = Clock()
    sp = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=2048, tail_s=60.0, clock=clock)
    for i in range(20):
        sp.append(rec(i))
        sp.peek()
        sp.commit(frame_seq=i)
    assert sp.rewind_after(11) == 8
    assert [r.frame_seq for r in drain(sp)] == list(range(12, 20))
    assert sp.rewind_after(30) == 0  # nothing went after it
    assert sp.counters.rewound == 8


def _pump_until_sent(ob: Outbox, heard: list[int], clock: Clock, window: int) -> None:
    """Pump a linked outbox, the consumer reporting the last frame it heard, until the spool is empty (at most
    1,000 pumps of 0.1 s: bounded, so a window that never opens again fails the test instead of hanging it)."""
    for _ in range(1000):
        if not ob.spool.pending:
            return
        acked = heard[-1]
        ob.pump(True, max_seq=acked + window, acked=acked)
        clock.t += 0.1


def test_the_outbox_sends_again_what_went_where_no_consumer_heard_it(tmp_path: Path) -> None:
    """Go-back-N: after a return, this end can know a subscriber (the view's) and detect's token before detect's
    own subscription has reached it; what is sent meanwhile is lost on the way. With the window (flow control)
    only that much goes; after ``resend_s`` without progress it is sent again, and the consumer gets every
    frame once, in order."""
    clock = Clock()
    heard: list[int] = []  # what the consumer processed (it drops a frame at or below its newest: a copy)
    deaf = [False]

    def send(r: SpoolRecord) -> bool:
        if not deaf[0] and (not heard or r.frame_seq > heard[-1]):
            heard.append(r.frame_seq)
        return True  # the publisher cannot tell

    ob = Outbox(
        Spool(tmp_path, 1 << 20, 4096, tail_s=60.0, clock=clock), send, lambda e: None, clock=clock, resend_s=2.0
    )
    for i in range(60):
        deaf[0] = 10 <= i < 25  # frames 10.. go nowhere until the consumer's subscription arrives, at frame 25
        ob.put(rec(i))
        acked = heard[-1] if heard else -1
        ob.pump(True, max_seq=acked + 3, acked=acked)
        clock.t += 0.1
    _pump_until_sent(ob, heard, clock, window=3)  # without the resend the window never opens again
    assert heard == list(range(60))
    c = ob.counters()["spool"]
    assert c["resends"] >= 1 and c["resent"] >= 3, c  # frames 10..12 (the window) went nowhere: sent again


def test_a_reopened_spool_sends_everything_still_on_disk_again_in_order(tmp_path: Path) -> None:
    sp = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=2048)
    for i in range(50):
        sp.append(rec(i))
    sp.close()
    again = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=2048)
    assert again.counters.reopened == 50 and again.counters.rejected == 0
    for i in range(50, 60):
        again.append(rec(i))
    assert [r.frame_seq for r in drain(again)] == list(range(60))


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_a_corrupt_tail_record_is_cut_off_counted_and_never_sent(tmp_path: Path, damage: str) -> None:
    sp = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=1 << 16)
    for i in range(20):
        sp.append(rec(i))
    sp.close()
    (seg,) = tmp_path.glob("*.spool")
    data = bytearray(seg.read_bytes())
    if damage == "truncate":
        data = data[:-30]  # a torn last write
    else:
        data[-5] ^= 0x40  # a flipped bit in the last payload
    seg.write_bytes(bytes(data))
    again = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=1 << 16)
    assert (again.counters.rejected, again.counters.reopened) == (1, 19)
    assert again.counters.rejected_bytes > 0
    again.append(rec(99))  # appends after the cut-off part read back whole
    assert [r.frame_seq for r in drain(again)] == [*range(19), 99]
    third = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=1 << 16)
    assert third.counters.rejected == 0  # the bad bytes were cut off the file, not only skipped


def test_a_file_that_is_not_a_segment_is_rejected_and_counted(tmp_path: Path) -> None:
    (tmp_path / f"{0:020d}.spool").write_bytes(b"garbage, not a spool")
    sp = Spool(tmp_path, max_bytes=1 << 20, segment_bytes=2048)
    assert sp.counters.rejected == 1 and sp.peek() is None


def test_a_record_larger_than_the_spool_is_refused(tmp_path: Path) -> None:
    sp = Spool(tmp_path, max_bytes=8192, segment_bytes=4096)
    with pytest.raises(SpoolError):
        sp.append(rec(0, size=5000))
    with pytest.raises(ValueError):
        Spool(tmp_path / "x", max_bytes=4096, segment_bytes=4096)


def test_the_outbox_spools_while_unlinked_then_replays_the_tail_and_backlog_before_live_messages(
    tmp_path: Path,
) -> None:
    clock = Clock()
    wire: list[int] = []
    events: list[SpoolEvent] = []

    def send(r: SpoolRecord) -> bool:
        wire.append(r.frame_seq)
        return True

    ob = Outbox(Spool(tmp_path, 1 << 20, 4096, tail_s=1.05, clock=clock), send, events.append, clock=clock)
    linked = True
    for i in range(60):
        if i == 30:
            linked = False  # cut noticed at frame 30; frames 20..29 (the last second) may be lost on the way
        if i == 45:
            linked = True
        ob.put(rec(i))
        ob.pump(linked)
        clock.t += 0.1
    assert wire == [*range(30), *range(20, 60)]  # the tail again, then the backlog, then live, in order
    assert [e.kind for e in events] == ["spool", "spool"]  # cut noticed, caught up
    assert "caught up" in events[1].message and events[1].seq == 45
    c = ob.counters()["spool"]
    assert (c["spooled"], c["rewound"], c["dropped"], c["pending"], c["cuts"]) == (15, 10, 0, 0, 1)


def test_the_outbox_reports_what_a_full_spool_dropped_as_an_event(tmp_path: Path) -> None:
    events: list[SpoolEvent] = []
    ob = Outbox(Spool(tmp_path, 16384, 4096), lambda r: True, events.append)
    ob.pump(False)
    for i in range(400):
        ob.put(rec(i))
    dropped = [e for e in events if e.kind == "spool_dropped"]
    assert dropped and all(e.severity == "warning" for e in dropped)
    assert ob.counters()["spool"]["dropped_frames"] == ob.spool.counters.dropped > 0
    ob.pump(True)
    assert "dropped" in events[-1].message and events[-1].severity == "warning"


def test_capture_refuses_a_spool_bound_smaller_than_two_segments_with_a_clear_error(tmp_path: Path) -> None:
    import subprocess
    import sys

    from bridgecam.sim.scenarios import get_scenario, scene_site_config

    site = tmp_path / "site.toml"
    site.write_text(scene_site_config(get_scenario("bridge-model-point")).to_toml())
    p = subprocess.run(
        [sys.executable, "-m", "bridgecam.common.cli", "capture", str(site), "--connect", "tcp/127.0.0.1:9"]
        + ["--spool-dir", str(tmp_path / "spool"), "--spool-max-bytes", "100"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2, p.stderr
    assert "cannot open the spool" in p.stderr and "Traceback" not in p.stderr


def test_after_a_return_only_a_probe_goes_until_the_consumer_reports_it_so_no_frame_is_lost_behind_a_later_one(
    tmp_path: Path,
) -> None:
    """A central router restarted: the link is back and detect's token known before detect's subscription has
    reached this end. With a wide window, frames sent then were lost while later ones arrived, and detect, which
    measures each frame number once and in order, could not take them any more (seen: 9 frames lost in a secure
    kill-router-central run). After a return the first new frame goes alone until detect reports it processed,
    and it is sent again after ``resend_s`` without a report: every frame arrives, in order."""
    clock = Clock()
    heard: list[int] = []  # the consumer drops a frame at or below its newest (a copy)
    deaf_until = [0.0]

    def send(r: SpoolRecord) -> bool:
        if clock.t >= deaf_until[0] and (not heard or r.frame_seq > heard[-1]):
            heard.append(r.frame_seq)
        return True  # the publisher cannot tell

    ob = Outbox(
        Spool(tmp_path, 1 << 20, 4096, tail_s=60.0, clock=clock), send, lambda e: None, clock=clock, resend_s=2.0
    )
    linked = True
    for i in range(120):
        if i == 40:
            linked = False  # the central router is killed
        if i == 45:
            linked = True  # ... and back: its routes to detect come 1.5 s later
            deaf_until[0] = clock.t + 1.5
        ob.put(rec(i))
        acked = heard[-1] if heard else -1
        ob.pump(linked, max_seq=acked + 100, acked=acked)
        clock.t += 0.1
    _pump_until_sent(ob, heard, clock, window=100)
    assert heard == list(range(120))
    c = ob.counters()["spool"]
    assert c["probes"] == 1 and c["resends"] >= 1, c  # the probe went nowhere once and was sent again
