"""Throw-away PKI for the TLS + ACL tests (``cryptography``): a CA, leaf certificates by Common Name for
localhost / 127.0.0.1, an expired one, and a rogue CA with a certificate of its own."""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
from collections.abc import Iterable
from pathlib import Path

import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

LEAVES = ("router", "bridge-b01", "bridge-b02", "bridge-b03", "bridgecam-central", "view-ops", "stranger")


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )


def _ca(name: str, now: dt.datetime) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(days=3))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def _leaf(
    out: Path, file_stem: str, cn: str, ca: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey, start: dt.datetime,
    end: dt.datetime,
) -> None:  # fmt: skip
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    (out / f"{file_stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(out / f"{file_stem}.key", key)


def make_pki(out: Path, leaves: Iterable[str] = LEAVES) -> Path:
    """Write ``ca.pem`` and ``<cn>.pem``/``<cn>.key`` per leaf, plus ``expired-bridge-b01`` (same CA, expired
    yesterday) and ``rogue-bridge-b01`` (CN bridge-b01 signed by another CA, ``rogue-ca.pem``). Returns ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC)
    ca, ca_key = _ca("bridgecam-test-ca", now)
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for cn in leaves:
        _leaf(out, cn, cn, ca, ca_key, now - dt.timedelta(hours=1), now + dt.timedelta(days=1))
    _leaf(out, "expired-bridge-b01", "bridge-b01", ca, ca_key, now - dt.timedelta(days=2), now - dt.timedelta(days=1))
    rogue, rogue_key = _ca("rogue-ca", now)
    (out / "rogue-ca.pem").write_bytes(rogue.public_bytes(serialization.Encoding.PEM))
    _leaf(
        out, "rogue-bridge-b01", "bridge-b01", rogue, rogue_key, now - dt.timedelta(hours=1), now + dt.timedelta(days=1)
    )
    return out


def tls_client_cfg(tls_dir: Path, cert: str) -> list[str]:
    """``--cfg`` items for a bridgecam client that presents ``<cert>.pem`` (mTLS) and trusts ``ca.pem``."""
    items = {
        "transport/link/tls/root_ca_certificate": str(tls_dir / "ca.pem"),
        "transport/link/tls/enable_mtls": True,
        "transport/link/tls/connect_private_key": str(tls_dir / f"{cert}.key"),
        "transport/link/tls/connect_certificate": str(tls_dir / f"{cert}.pem"),
    }
    return [f"{k}:{json.dumps(v)}" for k, v in items.items()]


def router_conf(config_file: Path, tls_dir: Path, listen: list[str]) -> zenoh.Config:
    """A deploy/ router config with the test's endpoints and certificates."""
    conf = zenoh.Config.from_file(str(config_file))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    for key, name in {
        "root_ca_certificate": "ca.pem",
        "listen_private_key": "router.key",
        "listen_certificate": "router.pem",
        "connect_private_key": "router.key",
        "connect_certificate": "router.pem",
    }.items():
        try:
            conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(tls_dir / name)))
        except zenoh.ZError:
            pass
    return conf
