"""Access control for a network of bridges, generated from an inventory (``bridgecam acl INVENTORY.toml``).

Least privilege per stream and direction (issue 10, DESIGN.md rule 12). Identities are certificate Common
Names (mTLS); ZIDs are not authenticated and never used. Keys: ``bridgecam/<bridge>/<camera>/<stream>``.

- **pier** of bridge B (CN ``bridge-B`` by default): may *put* only what a pier produces — ``frames``,
  ``rois``, ``thumbnails``, ``events``, ``health/capture`` of B — and receive only ``roi_requests`` of B. It
  may not put corners, displacements or motion, nor declare a queryable outside its own advanced publishers'
  ``@adv`` cache space and capture's ``roi_fetch`` (so never the ``history`` queryable), nor send a query
  other than its advanced subscriber's cache queries (so never ``compensate/rebaseline`` or ``notify/ack``).
  Its liveliness tokens are capture's only.
- **pier with detect** (``detect = "pier"`` in the bridge's inventory entry; docs/deployment.md section 2b):
  capture and detect run at the pier, and only what detect and capture produce for central crosses the link —
  ``corners``, ``thumbnails``, ``events``, ``health/capture``, ``health/detect``, with the ``@adv`` cache space of
  corners and events and the liveliness tokens of both. Regions, frames and ``roi_requests`` stay on the pier:
  a central subscription to them is not let out to the pier, so a viewer asking for crops costs the link
  nothing (``roi_fetch`` is asked at the pier too, and is not granted over the link).
- **central** (compute, store; CN ``bridgecam-central`` by default, or the loopback ``tcp`` interface): all
  of ``bridgecam/**``.
- **viewer** / analytics: read-only — subscribe, query the store's ``history``, liveliness queries; never put,
  serve, or send a command query (re-baseline, alarm acknowledgement).

``@`` chunks are verbatim (``**`` does not match them): every grant lists the ``@live`` liveliness space and
zenoh-ext's ``@adv`` space (cache queries, heartbeats, publisher detection) explicitly, and only for the keys
a role needs.

The deployed router configs carry the generated section: ``bridgecam acl deploy/inventory.toml --update
deploy/profiles/central.json5 --update deploy/router/router-tls-acl.json5`` rewrites their ``access_control``
(:func:`update_config_text`), and a test fails when a committed config differs from what the committed
inventory generates.

Inventory (TOML)::

    [central]
    cert_common_names = ["bridgecam-central"]
    loopback_tcp = false            # true: local services on 127.0.0.1 over tcp are central too

    [[bridges]]
    id = "b01"                      # pier CN defaults to "bridge-b01"
    detect = "central"              # or "pier": detect runs at the pier and only corners cross the link

    [[viewers]]
    id = "ops"
    cert_common_names = ["view-ops"]
    bridges = ["b01"]               # default: every bridge
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridgecam.schemas.keys import validate_id

PIER_SERVICES = ("capture",)  # the services that run at a pier (docs/deployment.md section 2)
PIER_PUTS = ("frames", "rois", "thumbnails", "events", *(f"health/{s}" for s in PIER_SERVICES))
PIER_RECEIVES = ("roi_requests",)
PIER_ADVANCED = ("events", "roi_requests")  # the pier's advanced publisher (events) and subscriber (roi_requests)
LIVE = ("liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
DETECT_AT = ("central", "pier")


@dataclass(frozen=True)
class PierRole:
    """What a pier runs and what crosses its link, by where detect runs (``detect`` in the inventory)."""

    services: tuple[str, ...]
    puts: tuple[str, ...]  # streams the pier publishes to central
    receives: tuple[str, ...]  # streams central publishes to the pier
    advanced: tuple[str, ...]  # streams whose zenoh-ext advanced publisher or subscriber is at the pier
    fetch: bool  # whether central asks the pier's capture for more pixels (detect central)

    @property
    def own_advanced(self) -> tuple[str, ...]:
        return tuple(s for s in self.advanced if s in self.puts)


PIER_ROLES: dict[str, PierRole] = {
    "central": PierRole(PIER_SERVICES, PIER_PUTS, PIER_RECEIVES, PIER_ADVANCED, fetch=True),
    "pier": PierRole(
        ("capture", "detect"),
        ("corners", "thumbnails", "events", "health/capture", "health/detect"),
        (),
        ("corners", "events"),
        fetch=False,
    ),
}


class InventoryError(ValueError):
    """An inventory that cannot be turned into an ACL; the message says which entry and why."""


@dataclass
class Inventory:
    bridges: list[str]
    pier_cns: dict[str, list[str]]
    central_cns: list[str]
    central_loopback: bool = False
    viewers: list[tuple[str, list[str], list[str]]] = field(default_factory=list)  # id, CNs, bridges
    detect_at: dict[str, str] = field(default_factory=dict)  # bridge -> "central" (default) or "pier"


def load_inventory(path: str | Path) -> Inventory:
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InventoryError(f"{path}: {exc}") from None
    return parse_inventory(data)


def parse_inventory(data: dict[str, Any]) -> Inventory:
    bridges: list[str] = []
    pier_cns: dict[str, list[str]] = {}
    detect_at: dict[str, str] = {}
    for i, b in enumerate(data.get("bridges", [])):
        try:
            bid = validate_id(str(b["id"]), "bridge")
        except (KeyError, ValueError) as exc:
            raise InventoryError(f"bridges[{i}]: {exc}") from None
        if bid in pier_cns:
            raise InventoryError(f"bridges[{i}]: bridge {bid!r} listed twice")
        bridges.append(bid)
        pier_cns[bid] = list(b.get("cert_common_names", [f"bridge-{bid}"]))
        where = b.get("detect", "central")
        if where not in DETECT_AT:
            raise InventoryError(f"bridges[{i}]: detect = {where!r}, expected one of {list(DETECT_AT)}")
        detect_at[bid] = where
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
        detect_at,
    )


def _rule(rid: str, flows: list[str], messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}


def _pier_rules(b: str, role: PierRole) -> list[dict[str, Any]]:
    """The rules of bridge ``b``'s pier (subject ``pier-<b>``) in ``role``."""
    base = f"bridgecam/{b}/*"
    adv = [f"{base}/{s}/@adv/**" for s in role.advanced]
    live = [f"{base}/@live/**"]
    own_tokens = [f"{base}/@live/{s}/*" for s in role.services]
    p = f"pier-{b}"
    if role.fetch:  # detect central: every central subscription of the bridge goes out (rois, frames, ...)
        declare_out = [f"bridgecam/{b}/**"]
    else:  # detect at the pier: only subscriptions to what the pier sends; rois stay on the pier
        declare_out = [f"{base}/{s}" for s in role.puts]
    rules = [
        _rule(f"{p}-put", ["ingress"], ["put", "delete"], [f"{base}/{s}" for s in role.puts]),
        _rule(f"{p}-receive", ["egress"], ["put"], [f"{base}/{s}" for s in role.receives]),
        # an advanced publisher answers a cache query with the samples on their own key, not under @adv
        _rule(f"{p}-replay", ["ingress"], ["reply"], [f"{base}/{s}" for s in role.own_advanced]),
        _rule(f"{p}-replayed", ["egress"], ["reply"], [f"{base}/{s}" for s in role.advanced if s in role.receives]),
        # subscriptions: the pier's own in, the central ones for what the pier produces out
        _rule(f"{p}-declare", ["ingress"], ["declare_subscriber"], [f"bridgecam/{b}/**"]),
        _rule(f"{p}-declare-out", ["egress"], ["declare_subscriber"], declare_out),
        # central subscribers over every bridge (``bridgecam status``: bridgecam/*/*/health/*, .../events):
        # the ACL matches a declaration by inclusion, and a pier that never hears of a subscriber drops its
        # puts at the source; only the wildcard forms of what the pier produces go out, no other bridge's name
        _rule(
            f"{p}-declare-any",
            ["egress"],
            ["declare_subscriber"],
            [*(f"bridgecam/*/*/{s}" for s in role.puts), "bridgecam/*/*/health/*"],
        ),
        _rule(
            f"{p}-ask-any",
            ["egress"],
            ["declare_subscriber", "query"],
            [f"bridgecam/*/*/{s}/@adv/**" for s in role.own_advanced],
        ),
        # advanced publishers (events, corners) / subscriber (roi_requests): cache queries, replies, heartbeats
        _rule(
            f"{p}-adv",
            ["ingress", "egress"],
            ["put", "declare_subscriber", "declare_queryable", "query", "reply", *LIVE],
            adv,
        ),
        # liveliness: the pier declares only its own services' tokens, and sees and asks about its bridge's
        _rule(f"{p}-token", ["ingress"], ["liveliness_token"], own_tokens),
        _rule(f"{p}-live-ask", ["ingress"], ["liveliness_query", "declare_liveliness_subscriber"], live),
        _rule(f"{p}-live", ["egress"], list(LIVE), live),
    ]
    if role.fetch:  # capture's queryable for more pixels of a held frame: declared and answered by the pier only
        rules += [
            _rule(f"{p}-fetch", ["ingress"], ["declare_queryable", "reply"], [f"{base}/roi_fetch"]),
            _rule(f"{p}-fetch-in", ["egress"], ["query"], [f"{base}/roi_fetch"]),
        ]
    return [r for r in rules if r["key_exprs"]]  # a rule without keys (nothing received) is left out


def access_control(inv: Inventory, loopback: bool | None = None) -> dict[str, Any]:
    """The ``access_control`` section of a zenoh router config (default deny).

    ``loopback`` overrides the inventory's ``central.loopback_tcp``: a router without a tcp listener (the
    TLS-only ``router-tls-acl.json5``) gets no ``lo``/``tcp`` subject, which could never match there.
    """
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for b in inv.bridges:
        rules += (pier_rules := _pier_rules(b, PIER_ROLES[inv.detect_at.get(b, "central")]))
        p = f"pier-{b}"
        subjects.append({"id": p, "cert_common_names": inv.pier_cns[b]})
        policies.append({"id": p, "rules": [r["id"] for r in pier_rules], "subjects": [p]})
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
    if inv.central_loopback if loopback is None else loopback:
        subjects.append({"id": "central-local", "interfaces": ["lo"], "link_protocols": ["tcp"]})
        central_subjects.append("central-local")
    policies.append({"id": "central", "rules": ["central-all"], "subjects": central_subjects})
    for vid, cns, vbridges in inv.viewers:
        v = f"viewer-{vid}"
        see = [
            k for b in vbridges for k in (f"bridgecam/{b}/**", f"bridgecam/{b}/*/@live/**", f"bridgecam/{b}/**/@adv/**")
        ]
        # queries: the store's history and advanced subscribers' cache queries only — a query on
        # compensate/rebaseline or notify/ack is a command, not a read
        ask = [k for b in vbridges for k in (f"bridgecam/{b}/*/history", f"bridgecam/{b}/**/@adv/**")]
        rules += [
            _rule(f"{v}-subscribe", ["ingress"], ["declare_subscriber", "liveliness_query", "declare_liveliness_subscriber"], see),
            _rule(f"{v}-ask", ["ingress"], ["query"], ask),
            _rule(f"{v}-receive", ["egress"], ["put", "reply", "liveliness_token", "declare_queryable"], see),
        ]  # fmt: skip
        subjects.append({"id": v, "cert_common_names": cns})
        policies.append({"id": v, "rules": [f"{v}-subscribe", f"{v}-ask", f"{v}-receive"], "subjects": [v]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def render(inv: Inventory, loopback: bool | None = None) -> str:
    """JSON (valid JSON5) of the ``access_control`` section, to paste into or ``--cfg`` a router config."""
    return json.dumps(access_control(inv, loopback), indent=2)


GENERATED = "// Generated by `bridgecam acl deploy/inventory.toml --update <this file>`; edit the inventory, not this."
_SECTION = re.compile(r"^([ \t]*)(?://[ ]Generated by `bridgecam acl[^\n]*\n[ \t]*)?access_control\s*:\s*\{", re.M)


def _json5(value: Any, indent: str) -> str:
    """Compact JSON: objects one key per line, lists of strings on one line when short (valid JSON5)."""
    inner = indent + "  "
    if isinstance(value, dict):
        items = [f"{inner}{k}: {_json5(v, inner)}," for k, v in value.items()]
        return "{\n" + "\n".join(items) + f"\n{indent}}}"
    if isinstance(value, list):
        flat = "[" + ", ".join(json.dumps(v) for v in value) + "]"
        if all(not isinstance(v, dict | list) for v in value) and len(inner) + len(flat) <= 100:
            return flat
        return "[\n" + "\n".join(f"{inner}{_json5(v, inner)}," for v in value) + f"\n{indent}]"
    return json.dumps(value)


def _closing_brace(text: str, open_at: int) -> int:
    """Index of the ``}`` matching the ``{`` at ``open_at``, skipping strings and ``//`` / ``/* */`` comments."""
    depth, i = 0, open_at
    while i < len(text):
        c = text[i]
        if c in "\"'":
            i += 1
            while i < len(text) and text[i] != c:
                i += 2 if text[i] == "\\" else 1
        elif text.startswith("//", i):
            i = text.find("\n", i)
            i = len(text) if i < 0 else i
        elif text.startswith("/*", i):
            i = text.index("*/", i) + 1
        elif c == "{":
            depth += 1
        elif c == "}":
            depth -= 1
            if depth == 0:
                return i
        i += 1
    raise InventoryError("the config's access_control section has no closing brace")


def update_config_text(text: str, section: dict[str, Any]) -> str:
    """``text`` (a JSON5 router config) with its ``access_control`` section replaced by ``section``, under a
    comment that says it is generated; everything else (comments included) is kept byte for byte. A config
    without the section gets it before its final ``}``. Applying it twice changes nothing (drift test)."""
    m = _SECTION.search(text)
    if m is None:
        end = text.rstrip().rindex("}")
        start, indent, rest = end, "  ", text[end:]
        prefix = text[:end].rstrip() + "\n\n"
    else:
        close = _closing_brace(text, m.end() - 1)
        tail = close + 1 + (text[close + 1 : close + 2] == ",")
        start, indent, rest = m.start(), m.group(1), text[tail:]
        prefix = text[:start]
    block = f"{indent}{GENERATED}\n{indent}access_control: {_json5(section, indent)},"
    return prefix + block + ("\n" + rest.lstrip("\n") if m is None else rest)
