"""A flood from one misbehaving publisher does not starve the others (issue 10 §7): the inbox keeps one bounded
queue per source and serves them round-robin; a full ring drops the flooder's own oldest, charged to it.
Pure tests of the inbox, then real sessions through a real router."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import pytest
from zenoh_fixtures import client_config, running, wait_until

from bridgecam.common.inbox import OTHER_SOURCES, _Inbox, _Item
from bridgecam.common.qos import QOS
from bridgecam.common.runtime import Message, Service
from bridgecam.common.stamps import Stamp
from bridgecam.schemas import messages as m
from bridgecam.schemas.keys import Keys

pytest_plugins = ["zenoh_fixtures"]  # the router / router_endpoint fixtures
pytestmark = pytest.mark.timeout(300)

KEYS = Keys("b01", "cam0")


def item(source: str, seq: int) -> _Item:
    return _Item(None, "bridgecam/b01/cam0/events", bytes([seq % 256]), Stamp(source, 1, seq, 0), seq)  # type: ignore[arg-type]


def drain(inbox: _Inbox, cv: threading.Condition) -> list[tuple[str, int]]:
    out = []
    with cv:
        while (it := inbox.pop()) is not None:
            assert it.stamp is not None
            out.append((it.stamp.source, it.stamp.seq))
    return out


# ---------------------------------------------------------------------------------------------- pure inbox
def test_sources_are_served_in_turn_and_each_in_its_own_order() -> None:
    cv, stop = threading.Condition(), threading.Event()
    inbox = _Inbox("fifo", 8, cv)
    for seq in range(6):
        inbox.put(item("flood/1", seq), stop)
    inbox.put(item("normal/1", 0), stop)
    inbox.put(item("normal/1", 1), stop)
    assert len(inbox) == 8
    # the normal source's first message comes second, not after the whole flood
    assert drain(inbox, cv) == [
        ("flood/1", 0), ("normal/1", 0), ("flood/1", 1), ("normal/1", 1), ("flood/1", 2), ("flood/1", 3),
        ("flood/1", 4), ("flood/1", 5),
    ]  # fmt: skip
    assert len(inbox) == 0


def test_a_full_ring_drops_the_oldest_of_the_flooding_source_only_and_charges_it() -> None:
    cv, stop = threading.Condition(), threading.Event()
    inbox = _Inbox("ring", 4, cv)
    inbox.put(item("normal/1", 0), stop)
    dropped = [inbox.put(item("flood/1", seq), stop) for seq in range(100)]
    inbox.put(item("normal/1", 1), stop)
    assert sum(dropped) == 96 and inbox.dropped_by_source == {"flood/1": 96}
    got = drain(inbox, cv)
    assert [s for src, s in got if src == "normal/1"] == [0, 1]  # nothing of the normal source lost
    assert [s for src, s in got if src == "flood/1"] == [96, 97, 98, 99]  # the flood's newest kept


def test_a_fifo_source_waits_only_for_room_in_its_own_queue() -> None:
    cv, stop = threading.Condition(), threading.Event()
    inbox = _Inbox("fifo", 2, cv)
    inbox.put(item("flood/1", 0), stop)
    inbox.put(item("flood/1", 1), stop)
    inbox.put(item("normal/1", 0), stop)  # another source still has room: does not wait
    done = threading.Event()
    th = threading.Thread(target=lambda: (inbox.put(item("flood/1", 2), stop), done.set()), daemon=True)
    th.start()
    assert not done.wait(0.3)  # the flooder's queue is full: it waits (back-pressure), nothing is dropped
    with cv:
        assert inbox.pop() is not None  # flood/1 0
        cv.notify_all()
    assert done.wait(30.0)
    th.join(30.0)
    assert drain(inbox, cv) == [("normal/1", 0), ("flood/1", 1), ("flood/1", 2)]


def test_invented_sources_share_one_queue_so_the_inbox_stays_bounded() -> None:
    cv, stop = threading.Condition(), threading.Event()
    inbox = _Inbox("ring", 2, cv, max_sources=3)
    for i in range(1000):
        inbox.put(item(f"fake/{i}", i), stop)
    assert len(inbox) <= 2 * (3 + 1)
    assert set(inbox.dropped_by_source) == {OTHER_SOURCES}  # the shared queue's drops, not an invented name's
    assert sum(inbox.dropped_by_source.values()) + len(inbox) == 1000


# ---------------------------------------------------------------------------------------------- real sessions
def probes(seq: int) -> m.pa.RecordBatch:
    return m.events_table([m.Event("probe", "T1", "x", "info", seq, seq + 1)], KEYS.bridge, KEYS.camera, "capture")


@pytest.mark.parametrize("policy", ["ring", "fifo"])
def test_a_flooding_publisher_does_not_starve_a_normal_one(router_endpoint: str, policy: str) -> None:
    """``flood`` publishes 3,000 messages as fast as it can, ``normal`` 60 at a paced rate, both on the events
    key of one consumer whose handler is slower than the flood. The normal publisher loses nothing; on a ring
    only the flood's messages are dropped (charged to it, in the health record); and the consumer handles at
    most a few flood messages between a normal message's arrival and its handling (with one queue it waits
    behind the whole backlog)."""
    handled: list[tuple[str, int, int, int]] = []  # source, seq, t_queued_ns, t_handled_ns (handling order)
    lock = threading.Lock()

    def slow(msg: Message) -> None:
        t = time.time_ns()
        assert msg.stamp is not None
        with lock:
            handled.extend(
                (msg.stamp.source, int(s), msg.t_queued_ns, t)
                for k, s in zip(msg.batch.column("kind").to_pylist(), msg.batch.column("seq").to_pylist(), strict=True)
                if k == "probe"
            )
        time.sleep(0.002)  # the consumer's pace: slower than the flood

    consumer = Service("store", KEYS, client_config(router_endpoint), instance="c")
    flood = Service("capture", KEYS, client_config(router_endpoint), instance="flood")
    normal = Service("capture", KEYS, client_config(router_endpoint), instance="normal")
    n_flood, n_normal = 3000, 60
    try:
        for s in (consumer, flood, normal):
            s.open()
        consumer.subscribe("events", slow, qos=replace(QOS["events"], inbox=policy, capacity=16), history=False)
        fpub, npub = flood.publisher("events"), normal.publisher("events")
        with running(consumer):
            assert fpub.wait_matching(60.0) and npub.wait_matching(60.0)
            flooding = threading.Thread(target=lambda: [fpub.put(probes(i)) for i in range(n_flood)], daemon=True)
            flooding.start()
            paced = threading.Event()
            for i in range(n_normal):
                npub.put(probes(i))
                paced.wait(0.02)  # a normal publisher's rate (pacing the producer, not waiting for a result)
            flooding.join(240)
            assert not flooding.is_alive()

            def normal_seqs() -> list[int]:
                with lock:
                    return [s for src, s, _, _ in handled if src == normal.source]

            assert wait_until(lambda: normal_seqs() == list(range(n_normal))), normal_seqs()
            assert wait_until(lambda: consumer.queue_depth() == 0)
            health = consumer.health_row()
    finally:
        for s in (flood, normal, consumer):
            s.close()
    by_source = health["extra"]["dropped_by_source"].get("events", {})
    assert normal.source not in by_source  # the normal publisher lost nothing
    with lock:
        flood_handled = sum(1 for src, *_ in handled if src == flood.source)
        order = list(handled)
    if policy == "ring":
        assert by_source.get(flood.source, 0) > 0  # the flood overflowed its own queue, charged to it
        assert flood_handled + by_source[flood.source] == n_flood
    else:
        assert by_source == {} and flood_handled == n_flood  # a fifo pushes back: nothing dropped
    # fairness: flood messages handled while a normal message waited in the inbox, from its entry into its queue
    # (stamped under the inbox's lock, so ordered against the worker's pops; the receive time is not: on a busy
    # machine the receive thread can wait for the GIL between the two while the worker goes on). Round-robin
    # serves one flood message per normal message ahead of it in its own queue (a busy moment delivers several
    # normal ones at once), so count the excess over those: one flood message ahead of it in turn and one in
    # the worker's hands, 2 by construction (3 allowed); with one queue it waits behind the whole backlog (16).

    def handled_between(source: str, t_from: int, t_to: int) -> int:
        return sum(1 for src2, _, _, t2 in order if src2 == source and t_from < t2 < t_to)

    excess = [
        handled_between(flood.source, t_queued, t_done) - handled_between(normal.source, t_queued, t_done)
        for src, _, t_queued, t_done in order
        if src == normal.source
    ]
    assert max(excess) <= 3, excess
