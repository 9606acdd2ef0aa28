"""The deployment files load in the pinned zenoh and do what their comments say: the plain router serves
clients; the TLS router refuses clients without a certificate and its ACL confines each bridge (by
certificate common name) to its own key space; the pier/central pair forwards regions of interest but not
full frames. Compose/k8s YAML and systemd units are at least well-formed and use the bridgecam CLI."""

from __future__ import annotations

import configparser
import datetime as dt
import ipaddress
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from bridgecam.common.net import free_port

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
JSON5_FILES = [
    DEPLOY / "router" / "router.json5",
    DEPLOY / "router" / "router-tls-acl.json5",
    DEPLOY / "profiles" / "pier.json5",
    DEPLOY / "profiles" / "central.json5",
]
SERVICES = ("capture", "detect", "compensate", "store", "view")


def test_plain_tcp_listeners_of_the_deploy_configs_are_on_loopback_only() -> None:
    """Routers listen on loopback unless told otherwise (issue 10, least privilege): a plain TCP listener has no
    authentication, so only TLS listeners (mutual TLS and ACL) face other hosts."""
    for path in JSON5_FILES:
        endpoints = json.loads(zenoh.Config.from_file(str(path)).get_json("listen/endpoints"))
        assert endpoints, path
        for ep in endpoints:
            proto, _, addr = ep.partition("/")
            assert proto in ("tcp", "tls"), (path, ep)
            if proto == "tcp":
                assert addr.startswith(("127.0.0.1:", "[::1]:", "localhost:")), (path, ep)


# ---------------------------------------------------------------------------------------------- helpers
def _set(conf: zenoh.Config, key: str, value: object) -> None:
    conf.insert_json5(key, json.dumps(value))


def _client(endpoint: str, tls_dir: Path | None = None, cn: str | None = None, timeout_ms: int = 5000) -> zenoh.Session:
    conf = zenoh.Config()
    _set(conf, "mode", "client")
    _set(conf, "connect/endpoints", [endpoint])
    _set(conf, "connect/timeout_ms", timeout_ms)
    _set(conf, "connect/exit_on_failure", True)
    _set(conf, "scouting/multicast/enabled", False)
    if tls_dir is not None:
        _set(conf, "transport/link/tls/root_ca_certificate", str(tls_dir / "ca.pem"))
        _set(conf, "transport/link/tls/enable_mtls", True)
        if cn is not None:
            _set(conf, "transport/link/tls/connect_private_key", str(tls_dir / f"{cn}.key"))
            _set(conf, "transport/link/tls/connect_certificate", str(tls_dir / f"{cn}.pem"))
    return zenoh.open(conf)


class _Collector:
    """Thread-safe (key, payload size) log of a subscriber, with a bounded wait."""

    def __init__(self) -> None:
        self.items: list[tuple[str, int]] = []
        self._cv = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cv:
            self.items.append((str(sample.key_expr), len(sample.payload.to_bytes())))
            self._cv.notify_all()

    def seen(self) -> set[str]:
        with self._cv:
            return {k for k, _ in self.items}

    def wait_for(self, pred: Callable[[set[str]], bool], timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while not pred({k for k, _ in self.items}):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
            return True


def _wait_routed(pub: zenoh.Session, key: str, sink: _Collector, timeout_s: float = 5.0) -> None:
    """Declarations propagate asynchronously: put a probe until it arrives (bounded), so the real
    assertions do not depend on a sleep."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pub.put(key, b"probe")
        if sink.wait_for(lambda ks: key in ks, 0.2):
            return
    raise AssertionError(f"route for {key} never came up")


@pytest.fixture(scope="module")
def tls_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A throw-away CA and leaf certificates (EC P-256) for localhost / 127.0.0.1."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out = tmp_path_factory.mktemp("tls")
    now = dt.datetime.now(dt.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "bridgecam-test-ca")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(hours=1))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for cn in ("router", "bridge-b01", "bridge-b02", "bridgecam-central"):
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(hours=1))
            .not_valid_after(now + dt.timedelta(days=1))
            .add_extension(
                x509.SubjectAlternativeName(
                    [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
                ),
                critical=False,
            )
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        (out / f"{cn}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        (out / f"{cn}.key").write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            )
        )
    return out


# ---------------------------------------------------------------------------------------------- files load
@pytest.mark.parametrize("path", JSON5_FILES, ids=lambda p: p.name)
def test_router_configs_load_in_the_pinned_zenoh(path: Path) -> None:
    conf = zenoh.Config.from_file(str(path))  # strict: an unknown or misspelt key raises
    assert json.loads(conf.get_json("mode")) == "router"


def test_tls_config_is_tls_only_mtls_and_deny_by_default() -> None:
    conf = zenoh.Config.from_file(str(DEPLOY / "router" / "router-tls-acl.json5"))
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all("zids" not in s or not s["zids"] for s in acl["subjects"])  # zids are not authenticated
    assert all(s.get("cert_common_names") for s in acl["subjects"])


# ---------------------------------------------------------------------------------------------- plain router
def test_plain_router_opens_on_a_loopback_port_and_routes(tmp_path: Path) -> None:
    port = free_port()
    conf = zenoh.Config.from_file(str(DEPLOY / "router" / "router.json5"))
    _set(conf, "listen/endpoints", [f"tcp/127.0.0.1:{port}"])
    with zenoh.open(conf) as router:
        assert str(router.info.zid())
        with _client(f"tcp/127.0.0.1:{port}") as pub, _client(f"tcp/127.0.0.1:{port}") as sub:
            got = _Collector()
            with sub.declare_subscriber("bridgecam/b01/cam0/corners", got):
                _wait_routed(pub, "bridgecam/b01/cam0/corners", got)


# ---------------------------------------------------------------------------------------------- TLS + ACL
@pytest.fixture()
def tls_router(tls_dir: Path) -> Iterator[str]:
    port = free_port()
    conf = zenoh.Config.from_file(str(DEPLOY / "router" / "router-tls-acl.json5"))
    _set(conf, "listen/endpoints", [f"tls/127.0.0.1:{port}"])
    for key, name in {
        "root_ca_certificate": "ca.pem",
        "listen_private_key": "router.key",
        "listen_certificate": "router.pem",
        "connect_private_key": "router.key",
        "connect_certificate": "router.pem",
    }.items():
        _set(conf, f"transport/link/tls/{key}", str(tls_dir / name))
    with zenoh.open(conf):
        yield f"tls/127.0.0.1:{port}"


def test_tls_router_refuses_a_client_without_certificate(tls_router: str, tls_dir: Path) -> None:
    with pytest.raises(zenoh.ZError):
        _client(tls_router, tls_dir, cn=None, timeout_ms=1000)


def test_tls_router_plain_tcp_client_cannot_connect(tls_router: str) -> None:
    with pytest.raises(zenoh.ZError):
        _client(tls_router.replace("tls/", "tcp/"), timeout_ms=1000)


def test_acl_confines_each_bridge_to_its_own_key_space(tls_router: str, tls_dir: Path) -> None:
    with (
        _client(tls_router, tls_dir, "bridgecam-central") as central,
        _client(tls_router, tls_dir, "bridge-b01") as b01,
        _client(tls_router, tls_dir, "bridge-b02") as b02,
    ):
        at_central, at_b02 = _Collector(), _Collector()
        with central.declare_subscriber("bridgecam/**", at_central), b02.declare_subscriber("bridgecam/**", at_b02):
            _wait_routed(b01, "bridgecam/b01/cam0/thumbnails", at_central)  # a pier may put what it produces
            _wait_routed(b02, "bridgecam/b02/cam0/thumbnails", at_central)
            b01.put("bridgecam/b02/cam0/rois", b"forged by b01")  # another bridge's key: denied
            b01.put("bridgecam/b01/cam0/rois", b"own")
            b02.put("bridgecam/b02/cam0/events", b"own")
            assert at_central.wait_for(lambda ks: {"bridgecam/b01/cam0/rois", "bridgecam/b02/cam0/events"} <= ks)
            # b02 subscribed to everything but only sees its own space; the forged put never arrived anywhere
            assert "bridgecam/b02/cam0/rois" not in at_central.seen()
            assert all(k.startswith("bridgecam/b02/") for k in at_b02.seen())
            assert "bridgecam/b01/cam0/rois" not in at_b02.seen()

        # liveliness: '@live' is a verbatim chunk, granted explicitly per bridge
        own = b01.liveliness().declare_token("bridgecam/b01/cam0/@live/capture/i1")
        forged = b01.liveliness().declare_token("bridgecam/b02/cam0/@live/capture/intruder")
        deadline, live = time.monotonic() + 5.0, set()
        while time.monotonic() < deadline and "bridgecam/b01/cam0/@live/capture/i1" not in live:
            live = {str(r.ok.key_expr) for r in central.liveliness().get("bridgecam/*/*/@live/**", timeout=1.0) if r.ok}
        assert live == {"bridgecam/b01/cam0/@live/capture/i1"}
        own.undeclare()
        forged.undeclare()


# ---------------------------------------------------------------------------------------------- pier/central
def test_pier_central_split_forwards_rois_not_full_frames(tls_dir: Path) -> None:
    wan, central_lo, pier_lo = free_port(), free_port(), free_port()
    cconf = zenoh.Config.from_file(str(DEPLOY / "profiles" / "central.json5"))
    _set(cconf, "listen/endpoints", [f"tls/127.0.0.1:{wan}", f"tcp/127.0.0.1:{central_lo}"])
    for key, name in {
        "root_ca_certificate": "ca.pem",
        "listen_private_key": "router.key",
        "listen_certificate": "router.pem",
    }.items():
        _set(cconf, f"transport/link/tls/{key}", str(tls_dir / name))
    pconf = zenoh.Config.from_file(str(DEPLOY / "profiles" / "pier.json5"))
    _set(pconf, "listen/endpoints", [f"tcp/127.0.0.1:{pier_lo}"])
    _set(pconf, "connect/endpoints", [f"tls/127.0.0.1:{wan}"])
    for key, name in {
        "root_ca_certificate": "ca.pem",
        "connect_private_key": "bridge-b01.key",
        "connect_certificate": "bridge-b01.pem",
    }.items():
        _set(pconf, f"transport/link/tls/{key}", str(tls_dir / name))
    with (
        zenoh.open(cconf),
        zenoh.open(pconf),
        _client(f"tcp/127.0.0.1:{pier_lo}") as capture,
        _client(f"tcp/127.0.0.1:{central_lo}") as detect,
    ):
        at_central, at_pier = _Collector(), _Collector()
        # central services subscribe per bridge: the ACL lets only b01 declarations reach the b01 pier
        with (
            detect.declare_subscriber("bridgecam/b01/cam0/*", at_central),
            capture.declare_subscriber("bridgecam/b01/cam0/roi_requests", at_pier),
        ):
            _wait_routed(capture, "bridgecam/b01/cam0/events", at_central)
            _wait_routed(detect, "bridgecam/b01/cam0/roi_requests", at_pier)
            block = zenoh.CongestionControl.BLOCK
            capture.put("bridgecam/b01/cam0/frames", b"f" * 2_000_000, congestion_control=block)  # > 1 MiB
            capture.put("bridgecam/b01/cam0/thumbnails", b"t" * 600_000, congestion_control=block)  # < 1 MiB
            capture.put("bridgecam/b01/cam0/rois", b"r" * 4_000, congestion_control=block)
            assert at_central.wait_for(lambda ks: {"bridgecam/b01/cam0/rois", "bridgecam/b01/cam0/thumbnails"} <= ks)
            # same session and priority, so in order: had the frame passed, it would be here before the rois
            assert "bridgecam/b01/cam0/frames" not in at_central.seen()  # dropped on the pier's WAN egress


# ---------------------------------------------------------------------------------------------- other files
def test_compose_and_k8s_yaml_parse_and_run_bridgecam_commands() -> None:
    import yaml

    compose = yaml.safe_load((DEPLOY / "compose" / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"router", *SERVICES} <= set(services)
    for name in SERVICES:
        cmd = services[name]["command"]
        assert cmd[0] == name and any(c.endswith(".toml") for c in cmd), cmd
    assert services["router"]["command"][0] == "router"
    docs = list(yaml.safe_load_all((DEPLOY / "k8s" / "central.yaml").read_text()))
    assert {d["kind"] for d in docs} >= {"Deployment", "Service", "ConfigMap"}


def test_systemd_units_are_well_formed_and_use_the_cli() -> None:
    for name in ("bridgecam-router.service", "bridgecam@.service"):
        unit = configparser.ConfigParser(strict=False, interpolation=None)
        unit.optionxform = str  # type: ignore[assignment,method-assign]
        unit.read_string((DEPLOY / "systemd" / name).read_text())
        assert {"Unit", "Service", "Install"} <= set(unit.sections())
        exec_start = unit["Service"]["ExecStart"]
        assert "bridgecam " in exec_start
    template = (DEPLOY / "systemd" / "bridgecam@.service").read_text()
    assert "bridgecam %i" in template  # one unit per service: bridgecam@capture, bridgecam@detect, ...
