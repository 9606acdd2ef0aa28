"""Access control for a network of bridges, generated from an inventory (``bridgecam acl INVENTORY.toml``).

Least privilege per stream and direction (issue 10, DESIGN.md rule 12). Identities are certificate Common
Names (mTLS); ZIDs are not authenticated and never used. Keys: ``bridgecam/<bridge>/<camera>/<stream>``.

- **pier** of bridge B (CN ``bridge-B`` by default): may *put* only what a pier produces — ``frames``,
  ``rois``, ``thumbnails``, ``events``, ``health/*`` of B — and receive only ``roi_requests`` of B. It may not
  put corners, displacements or motion, nor declare a queryable outside its own advanced publishers' ``@adv``
  cache space (so never the ``history`` queryable).
- **central** (compute, store; CN ``bridgecam-central`` by default, or the loopback ``tcp`` interface): all
  of ``bridgecam/**``.
- **viewer** / analytics: read-only — subscribe, query, liveliness queries; never put or serve.

``@`` chunks are verbatim (``**`` does not match them): every grant lists the ``@live`` liveliness space and
zenoh-ext's ``@adv`` space (cache queries, heartbeats, publisher detection) explicitly, and only for the keys
a role needs.

Inventory (TOML)::

    [central]
    cert_common_names = ["bridgecam-central"]
    loopback_tcp = false            # true: local services on 127.0.0.1 over tcp are central too

    [[bridges]]
    id = "b01"                      # pier CN defaults to "bridge-b01"

    [[viewers]]
    id = "ops"
    cert_common_names = ["view-ops"]
    bridges = ["b01"]               # default: every bridge
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridgecam.schemas.keys import validate_id

PIER_PUTS = ("frames", "rois", "thumbnails", "events", "health/*")
PIER_RECEIVES = ("roi_requests",)
PIER_ADVANCED = ("events", "roi_requests")  # the pier's advanced publisher (events) and subscriber (roi_requests)
LIVE = ("liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


class InventoryError(ValueError):
    """An inventory that cannot be turned into an ACL; the message says which entry and why."""


@dataclass
class Inventory:
    bridges: list[str]
    pier_cns: dict[str, list[str]]
    central_cns: list[str]
    central_loopback: bool = False
    viewers: list[tuple[str, list[str], list[str]]] = field(default_factory=list)  # id, CNs, bridges


def load_inventory(path: str | Path) -> Inventory:
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InventoryError(f"{path}: {exc}") from None
    return parse_inventory(data)


def parse_inventory(data: dict[str, Any]) -> Inventory:
    bridges: list[str] = []
    pier_cns: dict[str, list[str]] = {}
    for i, b in enumerate(data.get("bridges", [])):
        try:
            bid = validate_id(str(b["id"]), "bridge")
        except (KeyError, ValueError) as exc:
            raise InventoryError(f"bridges[{i}]: {exc}") from None
        if bid in pier_cns:
            raise InventoryError(f"bridges[{i}]: bridge {bid!r} listed twice")
        bridges.append(bid)
        pier_cns[bid] = list(b.get("cert_common_names", [f"bridge-{bid}"]))
    if not bridges:
        raise InventoryError("the inventory lists no [[bridges]]")
    central = data.get("central", {})
    viewers = []
    for i, v in enumerate(data.get("viewers", [])):
        try:
            vid = validate_id(str(v["id"]), "viewer")
            cns = list(v["cert_common_names"])
        except (KeyError, ValueError) as exc:
            raise InventoryError(f"viewers[{i}]: {exc}") from None
        vb = list(v.get("bridges", bridges))
        unknown = set(vb) - set(bridges)
        if unknown:
            raise InventoryError(f"viewers[{i}]: unknown bridge(s) {sorted(unknown)}")
        viewers.append((vid, cns, vb))
    return Inventory(
        bridges,
        pier_cns,
        list(central.get("cert_common_names", ["bridgecam-central"])),
        bool(central.get("loopback_tcp", False)),
        viewers,
    )


def _rule(rid: str, flows: list[str], messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}


def access_control(inv: Inventory) -> dict[str, Any]:
    """The ``access_control`` section of a zenoh router config (default deny)."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for b in inv.bridges:
        base = f"bridgecam/{b}/*"
        adv = [f"{base}/{s}/@adv/**" for s in PIER_ADVANCED]
        live = [f"{base}/@live/**"]
        ids = [f"pier-{b}-put", f"pier-{b}-receive", f"pier-{b}-declare", f"pier-{b}-adv", f"pier-{b}-live"]
        ids.append(f"pier-{b}-fetch")
        rules += [
            _rule(ids[0], ["ingress"], ["put", "delete"], [f"{base}/{s}" for s in PIER_PUTS]),
            _rule(ids[1], ["egress"], ["put"], [f"{base}/{s}" for s in PIER_RECEIVES]),
            # subscriptions: the pier's own (roi_requests) in, the central ones for what the pier produces out
            _rule(ids[2], ["ingress", "egress"], ["declare_subscriber"], [f"bridgecam/{b}/**"]),
            # advanced publisher (events) / subscriber (roi_requests): cache queries, replies, heartbeats, tokens
            _rule(
                ids[3],
                ["ingress", "egress"],
                ["put", "declare_subscriber", "declare_queryable", "query", "reply", *LIVE],
                adv,
            ),
            _rule(ids[4], ["ingress", "egress"], list(LIVE), live),
            # capture's queryable for more pixels of a held frame: declared and answered by the pier only
            _rule(ids[5], ["ingress"], ["declare_queryable", "reply"], [f"{base}/roi_fetch"]),
            _rule(f"pier-{b}-fetch-in", ["egress"], ["query"], [f"{base}/roi_fetch"]),
        ]
        ids.append(f"pier-{b}-fetch-in")
        subjects.append({"id": f"pier-{b}", "cert_common_names": inv.pier_cns[b]})
        policies.append({"id": f"pier-{b}", "rules": ids, "subjects": [f"pier-{b}"]})
    everything = [
        "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", *LIVE,
    ]  # fmt: skip
    rules.append(
        _rule(
            "central-all",
            ["ingress", "egress"],
            everything,
            ["bridgecam/**", "bridgecam/*/*/@live/**", "bridgecam/**/@adv/**"],
        )
    )
    central_subjects = ["central"]
    subjects.append({"id": "central", "cert_common_names": inv.central_cns})
    if inv.central_loopback:
        subjects.append({"id": "central-local", "interfaces": ["lo"], "link_protocols": ["tcp"]})
        central_subjects.append("central-local")
    policies.append({"id": "central", "rules": ["central-all"], "subjects": central_subjects})
    for vid, cns, vbridges in inv.viewers:
        keys = [
            k for b in vbridges for k in (f"bridgecam/{b}/**", f"bridgecam/{b}/*/@live/**", f"bridgecam/{b}/**/@adv/**")
        ]
        rules += [
            _rule(f"viewer-{vid}-ask", ["ingress"], ["declare_subscriber", "query", "liveliness_query", "declare_liveliness_subscriber"], keys),
            _rule(f"viewer-{vid}-receive", ["egress"], ["put", "reply", "liveliness_token", "declare_queryable"], keys),
        ]  # fmt: skip
        subjects.append({"id": f"viewer-{vid}", "cert_common_names": cns})
        policies.append(
            {
                "id": f"viewer-{vid}",
                "rules": [f"viewer-{vid}-ask", f"viewer-{vid}-receive"],
                "subjects": [f"viewer-{vid}"],
            }
        )
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def render(inv: Inventory) -> str:
    """JSON (valid JSON5) of the ``access_control`` section, to paste into or ``--cfg`` a router config."""
    return json.dumps(access_control(inv), indent=2)
