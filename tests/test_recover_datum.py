"""`bridgecam recover-datum`'s core: each unit's datum from its latest datum event (the end-to-end recovery from a
real store is in tests/test_datum_restart.py)."""

from __future__ import annotations

import json

import numpy as np

from bridgecam.compensate.datum import Datum
from bridgecam.compensate.recover import latest_datums


def _datum(unit: str, first: int, x: float) -> Datum:
    corners = np.full((2, 2, 2), x)
    return Datum(unit, ("A", "B"), first * 1000, tuple(range(first, first + 3)), corners, np.full((2, 2, 2), 0.01))


def test_the_latest_datum_event_of_each_unit_wins_whatever_the_row_order() -> None:
    set_u1, set_u2 = _datum("u1", 0, 1.0), _datum("u2", 0, 2.0)
    new_u1 = _datum("u1", 50, 3.0)
    rows = [
        (300, "rebaseline", json.dumps({"unit_id": "u1", "old": set_u1.to_dict(), "new": new_u1.to_dict()})),
        (100, "datum_set", set_u1.to_json()),
        (100, "datum_set", set_u2.to_json()),
        (400, "alarm_displacement", "not a datum"),
    ]
    datums, problems = latest_datums(rows)
    assert problems == [] and sorted(datums) == ["u1", "u2"]
    assert datums["u1"].seqs == (50, 51, 52) and float(datums["u1"].corners_xy_px[0, 0, 0]) == 3.0
    assert datums["u2"].seqs == (0, 1, 2)


def test_an_unreadable_event_is_reported_and_an_older_one_still_gives_the_datum() -> None:
    good = _datum("u1", 0, 1.0)
    rows = [
        (100, "datum_set", good.to_json()),
        (200, "rebaseline", '{"new": {"version": 99}}'),
        (300, "datum_set", "{"),
    ]
    datums, problems = latest_datums(rows)
    assert datums["u1"].seqs == (0, 1, 2)
    assert len(problems) == 2 and all("t_ns" in p for p in problems)


def test_no_datum_event_gives_nothing() -> None:
    assert latest_datums([(1, "reference_set", "x")]) == ({}, [])
