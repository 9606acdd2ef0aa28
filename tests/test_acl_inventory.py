"""``bridgecam acl``: the ACL for N bridges generated from an inventory gives each role least privilege per
stream and direction (issue 10) — checked on a real TLS router with the generated rules."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from tls_fixtures import make_pki, router_conf
from zenoh_fixtures import wait_until

from bridgecam.common.acl import InventoryError, access_control, parse_inventory
from bridgecam.common.net import free_port

pytestmark = pytest.mark.timeout(300)

TLS_ACL = Path(__file__).resolve().parent.parent / "deploy" / "router" / "router-tls-acl.json5"
INVENTORY = """
[central]
cert_common_names = ["bridgecam-central"]

[[bridges]]
id = "b01"

[[bridges]]
id = "b02"

[[viewers]]
id = "ops"
cert_common_names = ["view-ops"]
"""


def _client(endpoint: str, tls_dir: Path, cert: str) -> zenoh.Session:
    conf = zenoh.Config()
    for key, value in {
        "mode": "client",
        "connect/endpoints": [endpoint],
        "connect/timeout_ms": 10000,
        "connect/exit_on_failure": True,
        "scouting/multicast/enabled": False,
        "transport/link/tls/root_ca_certificate": str(tls_dir / "ca.pem"),
        "transport/link/tls/enable_mtls": True,
        "transport/link/tls/connect_private_key": str(tls_dir / f"{cert}.key"),
        "transport/link/tls/connect_certificate": str(tls_dir / f"{cert}.pem"),
    }.items():
        conf.insert_json5(key, json.dumps(value))
    return zenoh.open(conf)


def test_the_command_writes_a_valid_access_control_for_every_bridge(tmp_path: Path) -> None:
    inv = tmp_path / "network.toml"
    inv.write_text(INVENTORY)
    p = subprocess.run(
        [sys.executable, "-m", "bridgecam.common.cli", "acl", str(inv)], capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 0, p.stderr
    acl = json.loads(p.stdout)
    assert acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == {"pier-b01", "pier-b02", "central", "viewer-ops"}
    conf = zenoh.Config.from_file(str(TLS_ACL))
    conf.insert_json5("access_control", p.stdout)  # the router accepts it
    bad = tmp_path / "bad.toml"
    bad.write_text('[[bridges]]\nid = "no spaces allowed"\n')
    p = subprocess.run([sys.executable, "-m", "bridgecam.common.cli", "acl", str(bad)], capture_output=True, text=True)
    assert p.returncode == 2 and "bridges[0]" in p.stderr


def test_an_inventory_without_bridges_or_with_an_unknown_viewer_bridge_is_refused() -> None:
    with pytest.raises(InventoryError, match="no"):
        parse_inventory({})
    with pytest.raises(InventoryError, match="unknown bridge"):
        parse_inventory(
            {"bridges": [{"id": "b01"}], "viewers": [{"id": "v", "cert_common_names": ["x"], "bridges": ["b9"]}]}
        )


def test_a_pier_that_runs_detect_is_granted_its_corners_and_no_regions() -> None:
    with pytest.raises(InventoryError, match="detect = 'both'"):
        parse_inventory({"bridges": [{"id": "b01", "detect": "both"}]})
    acl = access_control(parse_inventory({"bridges": [{"id": "b01"}, {"id": "b03", "detect": "pier"}]}))
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["pier-b03-put"]["key_exprs"] == [
        f"bridgecam/b03/*/{s}" for s in ("corners", "thumbnails", "events", "health/capture", "health/detect")
    ]
    assert "bridgecam/b03/*/@live/detect/*" in rules["pier-b03-token"]["key_exprs"]
    assert "bridgecam/b03/*/corners/@adv/**" in rules["pier-b03-adv"]["key_exprs"]
    # nothing is sent to it, nothing asks its capture for pixels, and no central subscription to regions goes out
    assert not {"pier-b03-receive", "pier-b03-fetch", "pier-b03-fetch-in"} & set(rules)
    assert "bridgecam/b03/*/rois" not in rules["pier-b03-declare-out"]["key_exprs"]
    assert rules["pier-b01-declare-out"]["key_exprs"] == ["bridgecam/b01/**"]  # detect central: all of it
    assert {"pier-b01-receive", "pier-b01-fetch"} <= set(rules)


def test_each_role_may_do_only_what_it_needs(tmp_path: Path) -> None:
    import tomllib

    tls = make_pki(tmp_path / "pki")
    conf = router_conf(TLS_ACL, tls, [f"tls/127.0.0.1:{free_port()}"])
    conf.insert_json5("access_control", json.dumps(access_control(parse_inventory(tomllib.loads(INVENTORY)))))
    ep = json.loads(conf.get_json("listen/endpoints"))[0]
    seen: list[str] = []
    seen_by_view: list[str] = []
    with (
        zenoh.open(conf),
        _client(ep, tls, "bridgecam-central") as central,
        _client(ep, tls, "bridge-b01") as pier,
        _client(ep, tls, "view-ops") as view,
        central.declare_subscriber("bridgecam/**", lambda s: seen.append(str(s.key_expr))),
        view.declare_subscriber("bridgecam/b01/**", lambda s: seen_by_view.append(str(s.key_expr))),
    ):
        forged = [
            (pier, "bridgecam/b01/cam0/displacements"),  # a pier may not put what compute produces
            (pier, "bridgecam/b01/cam0/corners"),
            (pier, "bridgecam/b02/cam0/rois"),  # nor another bridge's streams
            (view, "bridgecam/b01/cam0/events"),  # the viewer is read-only
        ]
        for session, key in forged:
            session.put(key, b"forged")
        # what a pier produces flows to central and to the viewer
        assert wait_until(lambda: pier.put("bridgecam/b01/cam0/rois", b"r") or "bridgecam/b01/cam0/rois" in seen)
        assert wait_until(lambda: "bridgecam/b01/cam0/rois" in seen_by_view)
        assert not {k for _, k in forged} & set(seen)
        # a pier may not serve the history queryable; central may
        with pier.declare_queryable("bridgecam/b01/cam0/history", lambda q: q.reply(q.key_expr, b"fake")):
            replies = [r for r in central.get("bridgecam/b01/cam0/history", timeout=2.0) if r.ok is not None]
        assert replies == []
        # a pier receives what compute asks of it (roi_requests)
        at_pier: list[str] = []
        with pier.declare_subscriber("bridgecam/b01/cam0/roi_requests", lambda s: at_pier.append(str(s.key_expr))):
            assert wait_until(lambda: central.put("bridgecam/b01/cam0/roi_requests", b"q") or bool(at_pier), 60.0)


DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
DEPLOYED = {DEPLOY / "router" / "router-tls-acl.json5": False, DEPLOY / "profiles" / "central.json5": True}


@pytest.mark.parametrize("config", list(DEPLOYED), ids=lambda p: p.name)
def test_the_committed_configs_carry_exactly_what_the_committed_inventory_generates(config: Path) -> None:
    from bridgecam.common.acl import load_inventory, update_config_text
    from bridgecam.common.acl_cli import listens_on_tcp

    inv = load_inventory(DEPLOY / "inventory.toml")
    text = config.read_text()
    assert listens_on_tcp(text) is DEPLOYED[config]  # the lo/tcp subject only where a tcp listener exists
    expected = access_control(inv, loopback=DEPLOYED[config])
    assert update_config_text(text, expected) == text, (
        f"regenerate: bridgecam acl deploy/inventory.toml --update {config}"
    )
    # and the router reads back the same section (the file is not only textually stable)
    got = json.loads(zenoh.Config.from_file(str(config)).get_json("access_control"))
    assert [r["id"] for r in got["rules"]] == [r["id"] for r in expected["rules"]]
    assert {s["id"]: s.get("cert_common_names") for s in got["subjects"]} == {
        s["id"]: s.get("cert_common_names") for s in expected["subjects"]
    }
    for g, e in zip(got["rules"], expected["rules"], strict=True):
        assert (sorted(g["messages"]), sorted(g["key_exprs"]), sorted(g["flows"])) == (
            sorted(e["messages"]), sorted(e["key_exprs"]), sorted(e["flows"])
        )  # fmt: skip


def test_check_reports_a_config_that_drifted_and_update_repairs_it(tmp_path: Path) -> None:
    config = tmp_path / "central.json5"
    config.write_text((DEPLOY / "profiles" / "central.json5").read_text().replace('"bridge-b02"', '"bridge-bXX"'))
    cli = [sys.executable, "-m", "bridgecam.common.cli", "acl", str(DEPLOY / "inventory.toml"), "--update", str(config)]
    p = subprocess.run([*cli, "--check"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "differs" in p.stderr
    p = subprocess.run(cli, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert config.read_text() == (DEPLOY / "profiles" / "central.json5").read_text()
    assert subprocess.run([*cli, "--check"], capture_output=True, text=True, timeout=60).returncode == 0


def test_update_keeps_the_rest_of_a_config_and_adds_a_missing_section() -> None:
    from bridgecam.common.acl import update_config_text

    inv = parse_inventory({"bridges": [{"id": "b01"}]})
    text = '// head {not a brace}\n{\n  mode: "router", // "}"\n  access_control: { enabled: false, rules: [{ id: "x" }] },\n  scouting: { gossip: { enabled: true } },\n}\n'
    out = update_config_text(text, access_control(inv))
    assert out.startswith('// head {not a brace}\n{\n  mode: "router", // "}"\n  // Generated by')
    assert out.endswith("  },\n  scouting: { gossip: { enabled: true } },\n}\n") and '"x"' not in out
    assert json.loads(zenoh.Config.from_json5(out).get_json("access_control"))["default_permission"] == "deny"
    assert update_config_text(out, access_control(inv)) == out
    bare = update_config_text('{\n  mode: "router",\n}\n', access_control(inv))
    assert json.loads(zenoh.Config.from_json5(bare).get_json("access_control"))["enabled"] is True
