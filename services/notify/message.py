"""Notification texts: the JSON body of webhooks and the Zenoh key, the e-mail subject and body. Pure."""

from __future__ import annotations

import datetime as dt
from email.message import EmailMessage
from typing import Any

from bridgecam.notify.episodes import Notification

_VERB = {
    "raised": "ALARM",
    "cleared": "cleared",
    "acknowledged": "acknowledged",
    "reminder": "still in alarm",
}


def iso_utc(t_ns: int | None) -> str | None:
    """``2026-12-16T16:12:03.250Z`` for a time in ns since the Unix epoch (None stays None)."""
    if t_ns is None:
        return None
    t = dt.datetime.fromtimestamp(t_ns / 1e9, tz=dt.UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"


def body(n: Notification) -> dict[str, Any]:
    """The JSON document sent to webhooks and published on the Zenoh key (``schema: bridgecam.notification``)."""
    doc = n.to_json()
    doc.update(
        schema="bridgecam.notification",
        version=1,
        id=n.dedup_key,
        summary=subject(n),
        time=iso_utc(n.t_ns),
        raised_at=iso_utc(n.t_raised_ns),
        cleared_at=iso_utc(n.t_cleared_ns),
    )
    return doc


def subject(n: Notification) -> str:
    """One line: ``[bridgecam] ALARM demo-bridge/cam0 T3 displacement: |d| = 4.2 mm exceeds 4 mm``."""
    return f"[bridgecam] {_VERB[n.type]} {n.bridge}/{n.camera} {n.target} {n.alarm}: {n.message}"


def text(n: Notification) -> str:
    """The e-mail body: what happened, when, and how to acknowledge."""
    lines = [
        subject(n),
        "",
        f"bridge:   {n.bridge}",
        f"camera:   {n.camera}",
        f"target:   {n.target}",
        f"alarm:    {n.alarm} ({n.severity})",
        f"raised:   {iso_utc(n.t_raised_ns)}",
    ]
    if n.t_cleared_ns is not None:
        lines.append(f"cleared:  {iso_utc(n.t_cleared_ns)}")
    lines += [f"episode:  {n.episode}", f"message:  {n.message}"]
    if n.acked:
        lines.append(f"acknowledged by {n.acked_by or 'an operator'}")
    elif n.type in ("raised", "reminder"):
        lines += ["", f"Acknowledge with: bridgecam notify SITE.toml --ack {n.episode}"]
    return "\n".join(lines) + "\n"


def email(n: Notification, sender: str, recipients: list[str]) -> EmailMessage:
    """The e-mail of one notification; ``Message-ID``-like ``X-Bridgecam-Id`` carries the dedup key."""
    msg = EmailMessage()
    msg["Subject"] = subject(n)
    msg["From"] = sender
    msg["To"] = ", ".join(recipients)
    msg["X-Bridgecam-Id"] = n.dedup_key
    msg.set_content(text(n))
    return msg
