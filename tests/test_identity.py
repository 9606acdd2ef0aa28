"""A record's source identity is bound to its key, which the ACL binds to the sender's certificate (issue 10 §8):
the pure check, and a forged payload on a real TLS router (central.json5's generated ACL) rejected and counted."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import zenoh
from tls_fixtures import make_pki, router_conf, tls_client_cfg
from zenoh_fixtures import running, wait_until

from bridgecam.common.identity import check_identity
from bridgecam.common.net import free_port
from bridgecam.common.runtime import Message, Service
from bridgecam.common.zconfig import zenoh_config
from bridgecam.schemas import messages as m
from bridgecam.schemas.errors import MessageError
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.types import Displacement

pytestmark = pytest.mark.timeout(300)

CENTRAL = Path(__file__).resolve().parent.parent / "deploy" / "profiles" / "central.json5"


def disp(bridge: str, camera: str, seq: int = 1) -> pa.RecordBatch:
    d = Displacement(seq, seq, "T1", "U1", "measuring", "paper", 0.1, 0.2, 0.3, 0.4, np.nan, 0.0, 0.0, 0.5, 0.5, 0)
    return m.displacements_table([d], bridge, camera)


def events(bridge: str, service: str) -> pa.RecordBatch:
    return m.events_table([m.Event("probe", "T1", "x", "info", 1, 1)], bridge, "cam0", service)


# ---------------------------------------------------------------------------------------------- pure check
def test_a_payload_whose_bridge_and_camera_match_its_key_is_accepted_with_the_keys_identity() -> None:
    pk = check_identity("bridgecam/b01/cam0/displacements", disp("b01", "cam0"), "compensate/i1")
    assert (pk.bridge, pk.camera, pk.stream) == ("b01", "cam0", "displacements")
    # a payload without identity columns (frames, rois) takes the key's
    assert check_identity("bridgecam/b01/cam0/frames", pa.record_batch({"seq": [1]})).bridge == "b01"


@pytest.mark.parametrize(
    ("key", "bridge", "camera", "what"),
    [
        ("bridgecam/b01/cam0/displacements", "b02", "cam0", "bridge"),
        ("bridgecam/b01/cam0/displacements", "b01", "cam1", "camera"),
    ],
)
def test_a_payload_claiming_another_bridge_or_camera_than_its_key_is_rejected(
    key: str, bridge: str, camera: str, what: str
) -> None:
    with pytest.raises(MessageError, match=f"source identity: {what}") as exc:
        check_identity(key, disp(bridge, camera))
    assert exc.value.kind == "bad_content"


def test_one_forged_row_among_true_ones_or_a_null_identity_is_rejected() -> None:
    mixed = pa.concat_batches([disp("b01", "cam0", 1), disp("b02", "cam0", 2)])
    with pytest.raises(MessageError, match="bridge"):
        check_identity("bridgecam/b01/cam0/displacements", mixed)
    nulls = pa.record_batch({"bridge": pa.array([None], pa.string()), "camera": ["cam0"]})
    with pytest.raises(MessageError, match="bridge"):
        check_identity("bridgecam/b01/cam0/displacements", nulls)


def test_an_event_or_health_row_naming_another_service_than_its_publisher_or_key_is_rejected() -> None:
    assert check_identity("bridgecam/b01/cam0/events", events("b01", "capture"), "capture/i1").bridge == "b01"
    with pytest.raises(MessageError, match="published by 'capture'"):
        check_identity("bridgecam/b01/cam0/events", events("b01", "compensate"), "capture/i1")
    health = pa.record_batch({"bridge": ["b01"], "camera": ["cam0"], "service": ["compensate"]})
    with pytest.raises(MessageError, match="health key of 'capture'"):
        check_identity("bridgecam/b01/cam0/health/capture", health)
    with pytest.raises(MessageError, match="not a bridgecam key"):
        check_identity("other/b01/cam0/events", events("b01", "capture"))


# ---------------------------------------------------------------------------------------------- real router
def test_a_forged_payload_is_refused_by_the_router_or_rejected_and_counted_by_the_consumer(tmp_path: Path) -> None:
    """b02's certificate cannot put on bridgecam/b01/... at all (the ACL); what it may put on its own key but
    claims for b01 reaches the consumer, which rejects it (counted, an event) and keeps the true rows."""
    tls = make_pki(tmp_path / "pki")
    port, lo = free_port(), free_port()
    router = zenoh.open(router_conf(CENTRAL, tls, [f"tls/127.0.0.1:{port}", f"tcp/127.0.0.1:{lo}"]))
    kept: list[tuple[str, str]] = []
    lock = threading.Lock()

    def store_like(msg: Message) -> None:  # what the store's handler does before journaling
        ident = check_identity(msg.key, msg.batch, msg.stamp.source if msg.stamp else None)
        rows = zip(msg.batch.column("kind").to_pylist(), msg.batch.column("bridge").to_pylist(), strict=True)
        with lock:  # the probes only (the services' own events, e.g. the rejection, arrive here too)
            kept.extend((ident.bridge, b) for k, b in rows if k == "probe")

    def conf(cert: str) -> zenoh.Config:
        return zenoh_config({"connect": [f"tls/127.0.0.1:{port}"], "cfg": tls_client_cfg(tls, cert)}, env={})

    consumer = Service("store", Keys("b02", "cam0"), zenoh_config({"connect": [f"tcp/127.0.0.1:{lo}"]}, env={}))
    b02 = Service("capture", Keys("b02", "cam0"), conf("bridge-b02"), instance="pier")
    at_b01: list[str] = []
    try:
        consumer.open()
        b02.open()
        consumer.subscribe("events", store_like)  # its own unit's key, as the store subscribes
        with (
            running(consumer),
            consumer.session.declare_subscriber("bridgecam/b01/**", lambda s: at_b01.append(str(s.key_expr))),
        ):
            forged_key = b02.publisher("events", key="bridgecam/b01/cam0/events")  # denied by the router
            own = b02.publisher("events", key="bridgecam/b02/cam0/events")
            # readiness: b02 has learnt of the consumer's subscriber through the router (a put before is dropped)
            probe = b02.session.declare_publisher("bridgecam/b02/cam0/events")
            assert wait_until(lambda: probe.matching_status.matching)
            probe.undeclare()
            forged_key.put(events("b01", "capture"))
            own.put(events("b01", "capture"))  # b02's own key, but claims bridge b01: rejected by the consumer
            own.put(events("b02", "capture"))  # true
            assert wait_until(lambda: ("b02", "b02") in kept)
            assert wait_until(lambda: consumer.stats.stream("events").rejected == 1)
            assert kept == [("b02", "b02")]
            assert at_b01 == []  # the forged key never reached anyone
    finally:
        b02.close()
        consumer.close()
        router.close()
    health = consumer.health_row()
    assert health["rejected"] == 1 and health["extra"]["streams"]["events"]["rejected"] == 1
