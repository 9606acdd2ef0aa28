"""The datum as data (DESIGN.md rule 15), without the bus: what the compensator does with a given, held or
re-baselined datum, and what a state file gives the units (missing, corrupt, other targets)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from compensate_scene import SLIDE, observe, pose, site, world_corners

from bridgecam.compensate.compensator import Compensator, CompensatorSettings
from bridgecam.compensate.datum import Datum, plan_datums, read_state, write_state
from bridgecam.compensate.datumstate import DatumState, start_compensator
from bridgecam.schemas.types import DispFlag

CW = world_corners(SLIDE)
UNITS = {"u1": ("A", "B", "P1", "P2")}


def _dx(res, target: str, method: str = "full_pose") -> float:
    (d,) = [d for d in res.displacements if d.target_id == target and d.method == method]
    return d.dx_mm


def _kinds(res) -> list[str]:
    return [k for k, _, _ in res.events]


def test_a_new_datum_is_announced_once_and_a_loaded_one_continues_on_the_same_zero_without_a_new_one() -> None:
    cfg = site(["A", "B"], ["P1", "P2"], datum_frames=2)
    comp = Compensator(cfg)
    kinds = _kinds(comp.process(observe(CW, *pose(), 0))) + _kinds(comp.process(observe(CW, *pose(), 1)))
    assert kinds.count("datum_set") == 1 and "reference_set" not in kinds
    moved = {"P1": (0.003, 0.0, 0.0)}
    a = comp.process(observe(CW, *pose(), 2, moves_m=moved))
    again = Compensator(cfg)
    events = again.set_datum(comp.datums["u1"])
    assert [k for k, _, _ in events][0] == "datum_loaded"
    b = again.process(observe(CW, *pose(), 2, moves_m=moved))  # the first frame after a restart
    assert math.isclose(_dx(b, "P1"), 3.0, abs_tol=1e-3) and math.isclose(_dx(a, "P1"), _dx(b, "P1"), abs_tol=1e-9)
    for seq in range(3, 8):
        assert "datum_set" not in _kinds(again.process(observe(CW, *pose(), seq, moves_m=moved)))


def test_rebaseline_keeps_the_old_zero_until_the_new_datum_is_averaged_then_reports_old_and_new() -> None:
    comp = Compensator(site(["A", "B"], ["P1", "P2"], datum_frames=3))
    for seq in range(3):
        comp.process(observe(CW, *pose(), seq))
    old = comp.datums["u1"]
    moved = {"P1": (0.002, 0.0, 0.0)}
    assert comp.rebaseline() == ["u1"]
    for seq in (3, 4):  # collecting: still measured from the old datum
        res = comp.process(observe(CW, *pose(), seq, moves_m=moved))
        assert math.isclose(_dx(res, "P1"), 2.0, abs_tol=1e-3) and "rebaseline" not in _kinds(res)
    res = comp.process(observe(CW, *pose(), 5, moves_m=moved))  # the third frame: the new datum is set
    ((kind, subject, message),) = [e for e in res.events if e[0] == "rebaseline"]
    body = json.loads(message)
    assert subject == body["unit_id"] == "u1" and "datum_set" not in _kinds(res)
    assert Datum.from_dict(body["old"]).seqs == old.seqs == (0, 1, 2)
    assert Datum.from_dict(body["new"]).seqs == (3, 4, 5) == comp.datums["u1"].seqs
    assert abs(_dx(res, "P1")) < 1e-3  # measured from the new zero


def test_a_held_unit_takes_no_datum_by_itself_until_rebaseline() -> None:
    comp = Compensator(site(["A", "B"], ["P1", "P2"]), hold=["u1"])
    for seq in range(5):
        res = comp.process(observe(CW, *pose(), seq))
        assert all(math.isnan(d.dx_mm) and d.flags & DispFlag.REFERENCE_MISSING for d in res.displacements)
    assert comp.datums == {}
    comp.rebaseline(["u1"])
    res = comp.process(observe(CW, *pose(), 5))
    assert json.loads(_msg(res, "rebaseline"))["old"] is None
    assert comp.datums["u1"].seqs == (5,)


def _msg(res, kind: str) -> str:
    return next(m for k, _, m in res.events if k == kind)


def test_a_state_file_sorts_units_into_loaded_missing_and_invalid(tmp_path: Path) -> None:
    comp = Compensator(site(["A", "B"], ["P1", "P2"]))
    comp.process(observe(CW, *pose(), 0))
    path = tmp_path / "state.json"
    assert plan_datums(path, UNITS).missing == ["u1"] and not plan_datums(path, UNITS).exists
    write_state(path, comp.datums)
    assert plan_datums(path, UNITS).loaded["u1"].seqs == (0,)
    other = plan_datums(path, {"u1": ("A", "B", "P1")})  # the site's unit has other targets now
    assert "u1" in other.invalid and "re-baseline" in other.invalid["u1"] and not other.loaded
    assert plan_datums(path, {"u2": ("A", "B")}).ignored == ["u1"]
    path.write_text('{"version": 1, "units": {"u1": {"version": 1, "unit_id": "u1"}}}')  # a broken entry
    assert "malformed" in plan_datums(path, UNITS).invalid["u1"]
    path.write_text("{not json")
    bad = plan_datums(path, UNITS)
    assert "not valid JSON" in bad.file_error and list(bad.invalid) == ["u1"] and not bad.missing


def test_a_corrupt_state_file_holds_the_unit_and_is_kept_aside_when_a_rebaseline_rewrites_it(tmp_path: Path) -> None:
    cfg = CompensatorSettings.from_site(site(["A", "B"], ["P1", "P2"]))
    path = tmp_path / "datum-test-cam0.json"
    path.write_text("{truncated")
    comp, plan, events = start_compensator(cfg, path)
    assert [k for k, _, _ in events] == ["datum_invalid"] and "bridgecam rebaseline" in events[0][2]
    state = DatumState(comp, path, plan)
    for seq in range(3):
        res = comp.process(observe(CW, *pose(), seq))
        assert state.after(res.events) == [] and comp.datums == {}  # no silent new zero
    assert path.read_text() == "{truncated"
    comp.rebaseline()
    res = comp.process(observe(CW, *pose(), 3))
    assert state.after(res.events) == []
    assert read_state(path)["u1"].seqs == (3,)
    (aside,) = tmp_path.glob("datum-test-cam0.json.invalid-*")
    assert aside.read_text() == "{truncated"


def test_a_missing_state_file_takes_a_new_datum_announced_and_written(tmp_path: Path) -> None:
    cfg = CompensatorSettings.from_site(site(["A", "B"], ["P1", "P2"]))
    path = tmp_path / "sub" / "datum.json"
    comp, plan, events = start_compensator(cfg, path)
    assert [k for k, _, _ in events] == ["datum_missing"]
    state = DatumState(comp, path, plan)
    res = comp.process(observe(CW, *pose(), 0))
    assert "datum_set" in _kinds(res) and state.after(res.events) == []
    saved = read_state(path)["u1"]
    np.testing.assert_array_equal(saved.corners_xy_px, comp.datums["u1"].corners_xy_px)
    comp2, _, events2 = start_compensator(cfg, path)  # the restart
    assert [k for k, _, _ in events2][0] == "datum_loaded" and comp2.datums["u1"].seqs == (0,)
