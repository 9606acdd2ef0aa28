"""Record streams through the TLS + ACL router configs that deployments use (DESIGN.md rule 12, issue 10):
zenoh-ext history and recovery work through the ACL (it grants the ``@adv`` space), and the router refuses a
wrong CA, an expired certificate and an unknown user — on ``router-tls-acl.json5`` and ``central.json5``."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh
from tls_fixtures import make_pki, router_conf, tls_client_cfg
from zenoh_fixtures import running, wait_until

from bridgecam.common.net import free_port
from bridgecam.common.runtime import Message, Service
from bridgecam.common.zconfig import zenoh_config
from bridgecam.schemas import messages as m
from bridgecam.schemas.keys import Keys

pytestmark = pytest.mark.timeout(300)

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
TLS_ACL = DEPLOY / "router" / "router-tls-acl.json5"
CENTRAL = DEPLOY / "profiles" / "central.json5"
KEYS = Keys("b01", "cam0")


@pytest.fixture(scope="module")
def tls_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_pki(tmp_path_factory.mktemp("pki"))


@contextmanager
def tls_router(config: Path, tls_dir: Path, port: int) -> Iterator[str]:
    with zenoh.open(router_conf(config, tls_dir, [f"tls/127.0.0.1:{port}"])):
        yield f"tls/127.0.0.1:{port}"


def service(name: str, endpoint: str, tls_dir: Path, cert: str) -> Service:
    conf = zenoh_config({"connect": [endpoint], "cfg": tls_client_cfg(tls_dir, cert)}, env={})
    svc = Service(name, KEYS, conf, instance="t0")
    svc.open()
    return svc


def probe(seq: int) -> m.Event:
    return m.Event("probe", "T1", f"event {seq}", "info", seq, t_ns=seq + 1)


def test_late_subscriber_gets_history_and_recovers_a_router_restart_through_the_tls_acl(tls_dir: Path) -> None:
    """The pier's own record stream (capture's events, an advanced publisher) through the generated ACL."""
    port = free_port()
    got: list[int] = []
    lock = threading.Lock()

    def on_events(msg: Message) -> None:
        with lock:
            kinds, seqs = msg.batch.column("kind").to_pylist(), msg.batch.column("seq").to_pylist()
            got.extend(int(q) for k, q in zip(kinds, seqs, strict=True) if k == "probe")

    def unique() -> list[int]:
        with lock:
            return sorted(set(got))

    router = zenoh.open(router_conf(TLS_ACL, tls_dir, [f"tls/127.0.0.1:{port}"]))
    ep = f"tls/127.0.0.1:{port}"
    producer = service("capture", ep, tls_dir, "bridge-b01")  # the pier-side producer of bridge b01
    consumer = service("store", ep, tls_dir, "bridgecam-central")
    try:
        with running(producer):
            for seq in range(20):
                producer.publish_event(probe(seq))
            assert wait_until(lambda: producer.stats.published >= 1)
            consumer.subscribe("events", on_events)  # joins late
            with running(consumer):
                assert wait_until(lambda: unique() == list(range(20))), got  # history through the ACL
                for seq in range(20, 25):
                    producer.publish_event(probe(seq))
                assert wait_until(lambda: unique() == list(range(25))), got
                router.close()
                # the router is down: what is published now waits in the publisher's cache
                for seq in range(25, 35):
                    producer.publish_event(probe(seq))
                with tls_router(TLS_ACL, tls_dir, port):
                    # both clients reconnect by themselves (zenoh's connect retry); recovery fetches the missed ones
                    assert wait_until(lambda: unique() == list(range(35)), 180.0), unique()
                    for seq in range(35, 40):
                        producer.publish_event(probe(seq))
                    assert wait_until(lambda: unique() == list(range(40))), unique()
    finally:
        producer.close()
        consumer.close()
        router.close()
    assert len(got) == 40  # exactly once: nothing recovered twice


def _client_conf(endpoint: str, tls_dir: Path, cert: str, ca: str = "ca.pem") -> zenoh.Config:
    """A client that gives up after 2 s (a refusal must fail, not wait forever)."""
    conf = zenoh.Config()
    for key, value in {
        "mode": "client",
        "connect/endpoints": [endpoint],
        "connect/timeout_ms": 2000,
        "connect/exit_on_failure": True,
        "scouting/multicast/enabled": False,
        "transport/link/tls/root_ca_certificate": str(tls_dir / ca),
        "transport/link/tls/enable_mtls": True,
        "transport/link/tls/connect_private_key": str(tls_dir / f"{cert}.key"),
        "transport/link/tls/connect_certificate": str(tls_dir / f"{cert}.pem"),
    }.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


@pytest.mark.parametrize("config", [TLS_ACL, CENTRAL], ids=lambda p: p.name)
@pytest.mark.parametrize("cert", ["rogue-bridge-b01", "expired-bridge-b01"])
def test_the_router_refuses_a_certificate_of_another_ca_or_an_expired_one(
    tls_dir: Path, config: Path, cert: str
) -> None:
    with tls_router(config, tls_dir, free_port()) as ep:
        with zenoh.open(_client_conf(ep, tls_dir, "bridge-b01")):
            pass  # the same client with a good certificate connects
        with pytest.raises(zenoh.ZError):
            zenoh.open(_client_conf(ep, tls_dir, cert))


@pytest.mark.parametrize("config", [TLS_ACL, CENTRAL], ids=lambda p: p.name)
def test_an_unknown_user_connects_but_may_neither_put_nor_subscribe(tls_dir: Path, config: Path) -> None:
    seen_by_b01: list[str] = []
    seen_by_stranger: list[str] = []
    with (
        tls_router(config, tls_dir, free_port()) as ep,
        zenoh.open(_client_conf(ep, tls_dir, "bridge-b01")) as b01,
        zenoh.open(_client_conf(ep, tls_dir, "stranger")) as stranger,
        b01.declare_subscriber("bridgecam/b01/**", lambda s: seen_by_b01.append(str(s.key_expr))),
        stranger.declare_subscriber("bridgecam/**", lambda s: seen_by_stranger.append(str(s.key_expr))),
    ):
        for _ in range(3):
            stranger.put("bridgecam/b01/cam0/displacements", b"forged")
        # b01's own traffic flows (its subscription is routed): the router is up and the ACL lets b01 in
        assert wait_until(
            lambda: b01.put("bridgecam/b01/cam0/probe", b"p") or "bridgecam/b01/cam0/probe" in seen_by_b01
        )
        assert "bridgecam/b01/cam0/displacements" not in seen_by_b01  # the stranger's puts were denied
        # and it receives nothing from the router (its own puts reach its own subscriber inside its session)
        assert set(seen_by_stranger) <= {"bridgecam/b01/cam0/displacements"}
