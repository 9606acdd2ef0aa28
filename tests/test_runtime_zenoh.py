"""The shared service runtime on real Zenoh sessions over loopback (router subprocess + client sessions)."""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

pytest.register_assert_rewrite("zenoh_fixtures")  # before the import: it is also loaded as a plugin below
from zenoh_fixtures import RouterProcess, client_config, subprocess_env

from bridgecam.common import runtime as rt
from bridgecam.common.runtime import (
    EXIT_CIRCUIT_OPEN,
    QOS,
    Message,
    SeqResult,
    SeqTracker,
    Service,
    Stamp,
)
from bridgecam.common.zconfig import ZenohConfigError, add_zenoh_args, zenoh_config
from bridgecam.schemas import codec
from bridgecam.schemas import messages as m
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.types import Displacement, FrameObservations, TargetObservation, TargetStatus

pytest_plugins = ["zenoh_fixtures"]  # the router / router_endpoint fixtures

KEYS = Keys("b01", "cam0")
HERE = Path(__file__).resolve().parent


def wait_until(pred: Callable[[], bool], timeout_s: float = 120.0, step_s: float = 0.02) -> bool:
    """Poll until ``pred`` holds; the timeout is a hang guard for a loaded machine, not a readiness deadline."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


def disp_batch(seq: int) -> m.pa.RecordBatch:
    d = Displacement(
        seq, seq * 1000, "T1", "U1", "measuring", "paper", 0.1, 0.2, 0.3, 0.4, np.nan, 0.01, 0.01, 0.5, 0.5, 0
    )
    return m.displacements_table([d], KEYS.bridge, KEYS.camera)


def corners_batch(seq: int) -> m.pa.RecordBatch:
    obs = FrameObservations(seq, seq * 1000, {"T1": TargetObservation("T1", TargetStatus.OK)})
    return m.corners_table(obs, KEYS.bridge, KEYS.camera)


@contextmanager
def running(svc: Service, loop: Callable[[], bool | None] | None = None) -> Iterator[dict[str, int]]:
    """Run ``svc`` (already opened) on a thread; stop and close it on exit. Yields {'code': exit code}."""
    result: dict[str, int] = {}
    t = threading.Thread(target=lambda: result.__setitem__("code", svc.run(loop)), daemon=True)
    t.start()
    try:
        yield result
    finally:
        svc.stop()
        t.join(10)
        svc.close()
        assert not t.is_alive(), "worker did not stop"


def make(name: str, endpoint: str, **kw: object) -> Service:
    svc = Service(name, KEYS, client_config(endpoint), instance="t0", **kw)  # type: ignore[arg-type]
    svc.open()
    return svc


# ------------------------------------------------------------------------------------------ pure parts


def test_an_advanced_stream_caches_far_more_than_a_consumer_can_hold_in_its_inbox() -> None:
    for name, q in QOS.items():
        if q.advanced and q.inbox == "fifo" and name != "roi_requests":  # requests: only the latest one matters
            assert q.cache_samples >= 4 * q.capacity, name


def test_qos_never_mixes_block_and_drop_on_one_priority() -> None:
    """DESIGN.md rule 1: a BLOCK message can stall same-priority DROP traffic for seconds (zenoh#2584)."""
    by_priority: dict[str, set[str]] = {}  # zenoh enums are not hashable: key by name
    for q in QOS.values():
        by_priority.setdefault(str(q.priority), set()).add(str(q.congestion_control))
        assert q.reliability == zenoh.Reliability.RELIABLE
    assert all(len(ccs) == 1 for ccs in by_priority.values()), by_priority
    assert QOS["frames"].congestion_control == zenoh.CongestionControl.BLOCK
    assert QOS["frames"].priority == zenoh.Priority.DATA_LOW and QOS["frames"].inbox == "fifo"
    assert QOS["thumbnails"].inbox == "ring"
    assert QOS["corners"].priority == zenoh.Priority.DATA_HIGH and QOS["corners"].advanced
    assert QOS["health"].congestion_control == zenoh.CongestionControl.DROP


def test_stamp_round_trip_and_foreign_attachments() -> None:
    s = Stamp("detect/i0", 123, 7, 456)
    assert Stamp.from_bytes(s.to_bytes()) == s
    assert Stamp.from_bytes(None) is None
    assert Stamp.from_bytes(b"something else entirely") is None


def test_seq_tracker_counts_gaps_duplicates_late_and_resets() -> None:
    t = SeqTracker(reset_threshold=100)
    assert t.observe("a", "k", 5).result is SeqResult.FIRST  # a late joiner does not count earlier messages
    assert t.observe("a", "k", 6).result is SeqResult.OK
    gap = t.observe("a", "k", 10)
    assert gap.result is SeqResult.GAP and gap.missing == 3
    assert t.observe("a", "k", 8).result is SeqResult.LATE  # recovered
    assert t.observe("a", "k", 8).result is SeqResult.DUPLICATE
    assert t.observe("a", "k", 10).result is SeqResult.DUPLICATE
    assert not t.observe("a", "k", 6).process
    assert t.observe("a", "k", 0, epoch=1).result is SeqResult.RESET  # publisher restarted
    assert t.observe("a", "k", 1, epoch=1).result is SeqResult.OK
    assert t.observe("b", "k", 0).result is SeqResult.FIRST  # per source
    assert t.observe("a", "other", 0).result is SeqResult.FIRST  # per stream


def test_ring_inbox_drops_oldest_and_fifo_blocks_until_room() -> None:
    cv = threading.Condition()
    stop = threading.Event()
    ring = rt._Inbox("ring", 2, cv)
    items = [rt._Item(None, "k", bytes([i]), None, i) for i in range(3)]  # type: ignore[arg-type]
    assert [ring.put(it, stop) for it in items] == [False, False, True]
    with cv:
        assert [ring.pop().payload for _ in range(2)] == [b"\x01", b"\x02"]  # type: ignore[union-attr]
    fifo = rt._Inbox("fifo", 1, cv)
    fifo.put(items[0], stop)
    done = threading.Event()
    th = threading.Thread(target=lambda: (fifo.put(items[1], stop), done.set()), daemon=True)
    th.start()
    assert not done.wait(0.3)  # full: the producer waits (back-pressure)
    with cv:
        fifo.pop()
        cv.notify_all()
    assert done.wait(2.0)


def test_zenoh_config_defaults_and_overrides() -> None:
    conf = zenoh_config({"connect": ["tcp/127.0.0.1:7999"]}, env={})
    assert conf.get_json("mode") == '"client"'
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("transport/shared_memory/enabled") == "true"
    assert zenoh_config({}, env={}).get_json("mode") == '"peer"'
    env_conf = zenoh_config({}, env={"BRIDGECAM_ZENOH_CONNECT": "tcp/127.0.0.1:1,tcp/127.0.0.1:2"})
    assert env_conf.get_json("connect/endpoints") == '["tcp/127.0.0.1:1","tcp/127.0.0.1:2"]'
    parser = add_zenoh_args(argparse.ArgumentParser())
    ns = parser.parse_args(
        [
            "--mode",
            "peer",
            "--listen",
            "tcp/127.0.0.1:0",
            "--no-shm",
            "--multicast-scouting",
            "--cfg",
            "transport/link/tx/queue/congestion_control/drop/wait_before_drop:50000",
        ]
    )
    conf = zenoh_config(ns, env={})
    assert conf.get_json("mode") == '"peer"'
    assert conf.get_json("transport/shared_memory/enabled") == "false"
    assert conf.get_json("scouting/multicast/enabled") == "true"
    assert conf.get_json("transport/link/tx/queue/congestion_control/drop/wait_before_drop") == "50000"
    with pytest.raises(ZenohConfigError):
        zenoh_config({"cfg": ["no-colon"]}, env={})
    with pytest.raises(ZenohConfigError):
        zenoh_config({"cfg": ["not/a/key:1"]}, env={})
    with pytest.raises(ZenohConfigError):
        zenoh_config({"zenoh_config": "/nonexistent.json5"}, env={})


def test_a_service_started_before_its_router_waits_for_it_and_then_works() -> None:
    """No start-up deadline (DESIGN.md rule 14): the session opens once the router listens, however late."""
    router = RouterProcess()
    opened = threading.Event()
    svc = Service("x", KEYS, client_config(router.endpoint), instance="t0")

    def open_it() -> None:
        svc.open()
        opened.set()

    t = threading.Thread(target=open_it, daemon=True)
    t.start()
    try:
        assert not opened.wait(1.5)  # still waiting: nothing listens yet
        router.start()
        assert opened.wait(120.0)
        got: list[int] = []
        watcher = make("watcher", router.endpoint)
        watcher.subscribe("displacements", lambda msg: got.append(m.displacements_from_table(msg.batch)[0].seq))
        pub = svc.publisher("displacements")
        with running(watcher):
            assert watcher.wait_for_service("x", 120.0)
            pub.put(disp_batch(0))
            assert wait_until(lambda: got == [0])
    finally:
        svc.close()
        router.stop()


def test_the_connection_waits_with_zenohs_own_retry() -> None:
    conf = zenoh_config({"connect": ["tcp/127.0.0.1:1"]}, env={})
    assert conf.get_json("connect/timeout_ms") == "-1"
    assert conf.get_json("connect/exit_on_failure") == "false"


# ------------------------------------------------------------------------------------------ on the bus


def test_records_arrive_all_in_order_without_gaps(router_endpoint: str) -> None:
    got: list[int] = []
    consumer = make("consumer", router_endpoint)
    consumer.subscribe("displacements", lambda msg: got.append(m.displacements_from_table(msg.batch)[0].seq))
    producer = make("producer", router_endpoint)
    pub = producer.publisher("displacements")
    n = 200
    with running(consumer), running(producer):
        for i in range(n):
            assert pub.put(disp_batch(i))
        assert wait_until(lambda: len(got) >= n)
        time.sleep(0.2)
    assert got == list(range(n))
    st = consumer.stats.streams["displacements"]
    assert (st.received, st.handled, st.gaps, st.duplicates, st.rejected) == (n, n, 0, 0, 0)
    assert producer.stats.published == n


def test_a_sequence_jump_is_counted_as_a_gap_and_reported(router_endpoint: str) -> None:
    got: list[int] = []
    events: list[m.Event] = []
    consumer = make("consumer", router_endpoint)
    consumer.subscribe("corners", lambda msg: got.append(msg.stamp.seq if msg.stamp else -1))
    watcher = make("watcher", router_endpoint)
    watcher.subscribe("events", lambda msg: events.extend(m.events_from_table(msg.batch)))
    producer = make("producer", router_endpoint)
    pub = producer.publisher("corners")
    with running(consumer), running(watcher), running(producer):
        for seq in (0, 1, 2):
            pub.put(corners_batch(seq))
        pub.put(corners_batch(10), seq=10)  # 7 messages "lost" (3..9)
        pub.put(corners_batch(11))
        assert wait_until(lambda: len(got) == 5)
        assert wait_until(lambda: any(e.kind == "sequence_gap" for e in events))
    assert got == [0, 1, 2, 10, 11]
    st = consumer.stats.streams["corners"]
    assert st.gaps == 7 and st.gap_events == 1
    gap = next(e for e in events if e.kind == "sequence_gap")
    assert "7 message(s)" in gap.message and gap.severity == "warning"


def test_corrupt_payloads_are_rejected_counted_reported_and_do_not_stop_the_worker(router_endpoint: str) -> None:
    got: list[int] = []
    events: list[m.Event] = []
    consumer = make("consumer", router_endpoint, reject_log_period_s=0.0)
    consumer.subscribe("corners", lambda msg: got.append(m.observations_from_table(msg.batch).seq))
    watcher = make("watcher", router_endpoint)
    watcher.subscribe("events", lambda msg: events.extend(m.events_from_table(msg.batch)))
    producer = make("producer", router_endpoint)
    pub = producer.publisher("corners")
    valid = codec.encode(corners_batch(99))
    with running(consumer), running(watcher), running(producer):
        pub.put(corners_batch(0))
        assert wait_until(lambda: got == [0])
        bad = [b"", b"garbage", valid[:-9], codec.encode(disp_batch(1))]  # last: valid but wrong schema
        for payload in bad:
            producer.session.put(KEYS.corners, payload if payload else b"\x00")
        assert wait_until(lambda: consumer.stats.streams["corners"].rejected == len(bad))
        assert consumer.stats.consecutive_failures == len(bad)
        pub.put(corners_batch(1))  # the worker still handles valid messages (after the bad ones)
        assert wait_until(lambda: got == [0, 1])
        assert wait_until(lambda: sum(e.kind == "rejected_message" for e in events) == len(bad))
        assert not consumer.stopping
    kinds = {e.message.split(":")[0] for e in events if e.kind == "rejected_message"}
    assert kinds == {"not_arrow", "truncated", "unexpected_schema"}
    assert consumer.stats.consecutive_failures == 0  # reset by the valid message after the bad ones


def test_health_records_are_published_with_counters(router_endpoint: str) -> None:
    rows: list[dict[str, object]] = []
    watcher = make("watcher", router_endpoint)
    watcher.subscribe("health", lambda msg: rows.append(m.health_from_batch(msg.batch)), key=KEYS.health())
    svc = make("detect", router_endpoint, health_period_s=0.2)
    svc.subscribe("corners", lambda msg: None)
    producer = make("producer", router_endpoint)
    pub = producer.publisher("corners")
    with running(watcher), running(svc), running(producer):
        for i in range(5):
            pub.put(corners_batch(i))
        assert wait_until(lambda: any(r["service"] == "detect" and r["received"] == 5 for r in rows))
    row = next(r for r in rows if r["service"] == "detect" and r["received"] == 5)
    assert row["bridge"] == "b01" and row["instance"] == "t0" and row["gaps"] == 0 and row["rejected"] == 0
    assert row["latency_p50_ms"] >= 0.0 and row["uptime_s"] > 0.0  # type: ignore[operator]
    assert row["extra"]["streams"]["corners"]["handled"] == 5  # type: ignore[index]


def test_circuit_breaker_stops_a_service_that_rejects_everything(router_endpoint: str) -> None:
    consumer = make("consumer", router_endpoint, max_consecutive_failures=5)
    consumer.subscribe("corners", lambda msg: None)
    producer = make("producer", router_endpoint)
    with running(consumer) as result, running(producer):
        time.sleep(0.3)  # let the subscription reach the router
        for _ in range(20):
            producer.session.put(KEYS.corners, b"not arrow at all")
        assert wait_until(lambda: consumer.stopping)
        wait_until(lambda: "code" in result)
    assert result["code"] == EXIT_CIRCUIT_OPEN
    assert consumer.stats.streams["corners"].rejected >= 6


def test_handler_exceptions_are_counted_and_the_service_keeps_running(router_endpoint: str) -> None:
    seen: list[int] = []

    def handler(msg: Message) -> None:
        seq = m.observations_from_table(msg.batch).seq
        seen.append(seq)
        if seq == 1:
            raise RuntimeError("boom")

    consumer = make("consumer", router_endpoint)
    consumer.subscribe("corners", handler)
    producer = make("producer", router_endpoint)
    pub = producer.publisher("corners")
    with running(consumer), running(producer):
        for i in range(3):
            pub.put(corners_batch(i))
        assert wait_until(lambda: seen == [0, 1, 2])
    st = consumer.stats.streams["corners"]
    assert st.errors == 1 and st.handled == 2 and not consumer.exit_code


def test_a_ring_inbox_drops_oldest_under_a_slow_handler_and_counts_it(router_endpoint: str) -> None:
    from dataclasses import replace

    handled: list[int] = []

    def slow(msg: Message) -> None:
        handled.append(m.frame_info(msg.batch).seq)
        time.sleep(0.05)

    consumer = make("detect", router_endpoint)
    consumer.subscribe("frames", slow, qos=replace(QOS["frames"], inbox="ring", capacity=2))
    producer = make("capture", router_endpoint)
    pub = producer.publisher("frames")
    img = np.zeros((480, 640), np.uint8)
    n = 40
    with running(consumer), running(producer):
        assert pub.wait_matching(5.0)
        for i in range(n):
            pub.put(m.frame_batch(img, i, i, "cam0"))
        assert wait_until(lambda: consumer.queue_depth() == 0 and len(handled) > 0, 10.0)
        time.sleep(0.2)
    st = consumer.stats.streams["frames"]
    assert st.received == n and st.gaps == 0  # nothing lost on the wire
    assert st.queue_dropped > 0 and st.handled + st.queue_dropped == n  # the rest dropped locally, counted
    assert handled == sorted(handled) and handled[-1] == n - 1  # newest kept, order kept


def test_a_producer_loop_runs_on_the_worker_and_ends_the_service(router_endpoint: str) -> None:
    got: list[int] = []
    consumer = make("consumer", router_endpoint)
    consumer.subscribe("corners", lambda msg: got.append(m.observations_from_table(msg.batch).seq))
    producer = make("capture", router_endpoint)
    pub = producer.publisher("corners")
    counter = iter(range(10))

    def loop() -> bool:
        seq = next(counter, None)
        if seq is None:
            return False
        pub.put(corners_batch(seq))
        return True

    with running(consumer), running(producer, loop) as result:
        assert wait_until(lambda: "code" in result)
        assert wait_until(lambda: len(got) == 10)
    assert result["code"] == 0 and got == list(range(10))


def test_example_service_exits_0_on_sigterm_and_withdraws_its_token(router_endpoint: str) -> None:
    alive: list[tuple[str, zenoh.SampleKind]] = []
    events: list[m.Event] = []
    with zenoh.open(client_config(router_endpoint)) as session:
        live_sub = session.liveliness().declare_subscriber(
            KEYS.live("example"), lambda s: alive.append((str(s.key_expr), s.kind)), history=True
        )
        ev_sub = session.declare_subscriber(
            KEYS.events, lambda s: events.extend(m.events_from_table(codec.decode(s.payload.to_bytes()).batch))
        )
        proc = subprocess.Popen(
            [sys.executable, str(HERE / "example_service.py"), "--connect", router_endpoint, "--instance", "ex0"],
            env=subprocess_env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            assert wait_until(lambda: (KEYS.live("example", "ex0"), zenoh.SampleKind.PUT) in alive, 10.0)
            pub = session.declare_publisher(
                KEYS.corners,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.DATA_HIGH,
                express=True,
                reliability=zenoh.Reliability.RELIABLE,
            )
            assert wait_until(lambda: pub.matching_status.matching, 5.0)
            pub.put(codec.encode(corners_batch(5)))
            assert wait_until(lambda: any(e.kind == "seen" and e.seq == 5 for e in events), 10.0)
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(10)
            err = proc.stderr.read().decode() if proc.stderr else ""
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
        assert rc == 0, err
        assert "stopping (signal SIGTERM)" in err and "example: flushed" in err
        assert wait_until(lambda: (KEYS.live("example", "ex0"), zenoh.SampleKind.DELETE) in alive, 5.0)
        pub.undeclare()
        live_sub.undeclare()
        ev_sub.undeclare()


def test_record_streams_lose_nothing_across_a_router_restart(router: RouterProcess) -> None:
    """DESIGN.md rule 3: AdvancedPublisher cache + AdvancedSubscriber recovery fill the outage."""
    got: list[int] = []
    consumer = make("store", router.endpoint)
    consumer.subscribe("displacements", lambda msg: got.append(m.displacements_from_table(msg.batch)[0].seq))
    producer = make("compensate", router.endpoint)
    pub = producer.publisher("displacements")
    n = 150
    with running(consumer), running(producer):
        for i in range(n):
            pub.put(disp_batch(i))
            if i == 40:
                router.stop()
            if i == 80:
                router.start()
            time.sleep(0.01)
        assert wait_until(lambda: len(got) >= n, 15.0), f"received {len(got)} of {n}"
    assert got == list(range(n))
    assert consumer.stats.streams["displacements"].gaps == 0


def test_frames_are_not_dropped_under_a_slow_handler_the_fifo_pushes_back(router_endpoint: str) -> None:
    handled: list[int] = []

    def slow(msg: Message) -> None:
        handled.append(m.frame_info(msg.batch).seq)
        time.sleep(0.02)

    consumer = make("detect", router_endpoint)
    consumer.subscribe("frames", slow)
    producer = make("capture", router_endpoint)
    pub = producer.publisher("frames")
    img = np.zeros((480, 640), np.uint8)
    n = 30
    with running(consumer), running(producer):
        assert pub.wait_matching(5.0)
        for i in range(n):
            pub.put(m.frame_batch(img, i, i, "cam0"))
        assert wait_until(lambda: len(handled) == n, 15.0)
    st = consumer.stats.streams["frames"]
    assert st.queue_dropped == 0 and handled == list(range(n))
