"""Key expressions: one layout for every stream, ids validated as key chunks."""

from __future__ import annotations

import pytest
import zenoh

from bridgecam.schemas import keys
from bridgecam.schemas.keys import InvalidKeyError, Keys, all_bridges, all_live, parse_key, validate_id
from bridgecam.schemas.messages import SCHEMAS


def _ke(s: str) -> zenoh.KeyExpr:
    return zenoh.KeyExpr(s)


def test_stream_keys_follow_the_layout() -> None:
    k = Keys("b01", "cam0")
    assert k.frames == "bridgecam/b01/cam0/frames"
    assert k.rois == "bridgecam/b01/cam0/rois"
    assert k.roi_requests == "bridgecam/b01/cam0/roi_requests"
    assert k.corners == "bridgecam/b01/cam0/corners"
    assert k.displacements == "bridgecam/b01/cam0/displacements"
    assert k.motion == "bridgecam/b01/cam0/motion"
    assert k.events == "bridgecam/b01/cam0/events"
    assert k.thumbnails == "bridgecam/b01/cam0/thumbnails"
    assert k.query == "bridgecam/b01/cam0/history"
    assert k.health("detect") == "bridgecam/b01/cam0/health/detect"
    assert k.live("detect", "i0") == "bridgecam/b01/cam0/@live/detect/i0"
    assert all_bridges("displacements") == "bridgecam/*/*/displacements"


def test_every_key_is_a_valid_zenoh_key_expression() -> None:
    k = Keys("b-01", "cam.0")
    for stream in keys.STREAMS:
        _ke(k.stream(stream))
        _ke(all_bridges(stream))
    _ke(k.live())
    _ke(all_live())


def test_wildcards_match_what_they_should() -> None:
    k = Keys("b01", "cam0")
    assert _ke(all_bridges("corners")).intersects(_ke(k.corners))
    assert not _ke(all_bridges("corners")).intersects(_ke(k.displacements))
    assert _ke(k.health()).intersects(_ke(k.health("store")))
    assert _ke(all_bridges("health")).intersects(_ke(Keys("x", "y").health("view")))
    assert _ke(all_live()).intersects(_ke(k.live("detect", "i0")))
    assert _ke(k.live("detect")).intersects(_ke(k.live("detect", "i7")))
    assert not _ke(k.live("detect")).intersects(_ke(k.live("store", "i7")))


def test_stream_wildcard_of_a_camera_does_not_match_liveliness_keys() -> None:
    """'@live' is a verbatim chunk: a store subscribing to bridgecam/b/c/** must not see tokens."""
    k = Keys("b01", "cam0")
    assert _ke(k.all).intersects(_ke(k.corners))
    assert not _ke(k.all).intersects(_ke(k.live("detect", "i0")))


@pytest.mark.parametrize("bad", ["", "a/b", "*", "a*", "x$y", "q?", "#", "-lead", "a b", "a=b", "x" * 65, "é"])
def test_invalid_ids_are_rejected(bad: str) -> None:
    with pytest.raises(InvalidKeyError):
        validate_id(bad)
    with pytest.raises(InvalidKeyError):
        Keys(bad, "cam0")
    with pytest.raises(InvalidKeyError):
        Keys("b01", "cam0").live("svc", bad)


def test_unknown_stream_is_rejected() -> None:
    with pytest.raises(InvalidKeyError):
        all_bridges("framez")
    with pytest.raises(InvalidKeyError):
        Keys("b", "c").stream("nope")


def test_parse_key_inverts_the_builders() -> None:
    k = Keys("b01", "cam0")
    assert parse_key(k.corners) == keys.ParsedKey("b01", "cam0", "corners")
    assert parse_key(k.health("detect")) == keys.ParsedKey("b01", "cam0", "health", "detect")
    assert parse_key(k.live("detect", "i0")) == keys.ParsedKey("b01", "cam0", "@live", "detect", "i0")
    assert parse_key(k.corners).keys == k
    for bad in [
        "other/b01/cam0/corners",
        "bridgecam/b01/cam0",
        "bridgecam/b01/cam0/corners/x",
        "bridgecam/b01/cam0/health",
        "bridgecam/b01/cam0/bogus",
        "bridgecam/b01/cam0/@live/x",
    ]:
        with pytest.raises(InvalidKeyError):
            parse_key(bad)


def test_every_published_stream_names_a_registered_schema() -> None:
    assert set(keys.STREAM_SCHEMA.values()) == set(SCHEMAS)
    assert set(keys.STREAM_SCHEMA) == set(keys.STREAMS) - {"history", "roi_fetch"}  # the two queryables
