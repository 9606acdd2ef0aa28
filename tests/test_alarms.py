"""Threshold alarms: raised once when a limit is crossed, cleared with hysteresis, NaN never alarms."""

import math

from bridgecam.compensate.alarms import AlarmState
from bridgecam.schemas.site import AlarmConfig
from bridgecam.schemas.types import Displacement


def _d(seq: int, dx: float, dy: float = 0.0, target: str = "M1", fps: float = 10.0) -> Displacement:
    return Displacement(
        seq, int(seq * 1e9 / fps), target, "u", "measuring", "full_pose", dx, dy, dx, dy, math.nan, 0.01, 0.01,
        0.1, 0.1, 0,
    )  # fmt: skip


def test_absolute_alarm_is_raised_once_and_cleared_below_the_hysteresis_band() -> None:
    st = AlarmState([AlarmConfig(target="M1", max_abs_mm=5.0)])
    series = [0.0, 4.0, 5.5, 6.0, 4.8, 4.4, 5.2]
    kinds = [[e[0] for e in st.update(_d(i, v))] for i, v in enumerate(series)]
    assert kinds == [[], [], ["alarm_displacement"], [], [], ["alarm_cleared"], ["alarm_displacement"]]


def test_rate_alarm_uses_capture_time_and_y_counts_too() -> None:
    st = AlarmState([AlarmConfig(target="M1", max_rate_mm_per_s=10.0)])
    assert st.update(_d(0, 0.0)) == []
    assert st.update(_d(1, 0.5)) == []  # 5 mm/s at 10 fps
    ev = st.update(_d(2, 0.5, dy=2.0))  # 20 mm/s in y
    assert [e[0] for e in ev] == ["alarm_rate"] and ev[0][1] == "alarm" and ev[0][2] == "M1"


def test_lost_values_and_other_targets_never_alarm() -> None:
    st = AlarmState([AlarmConfig(target="M1", max_abs_mm=1.0)])
    assert st.update(_d(0, math.nan)) == []
    assert st.update(_d(1, 50.0, target="M2")) == []


def test_alarm_transitions_name_themselves_in_the_event_fields() -> None:
    from bridgecam.schemas import messages

    st = AlarmState([AlarmConfig(target="M1", max_abs_mm=1.0, max_rate_mm_per_s=1000.0)])
    (raised,) = st.update(_d(0, 1.5))
    ev = raised.event(seq=0, t_ns=5)
    assert (ev.kind, ev.alarm, ev.alarm_kind, ev.alarm_threshold, ev.alarm_unit) == (
        "alarm_displacement", "raised", "displacement", 1.0, "mm",
    )  # fmt: skip
    (cleared,) = st.update(_d(1, 0.5))
    assert (cleared.alarm, cleared.alarm_kind, cleared.threshold, cleared.unit) == (
        "cleared",
        "displacement",
        1.0,
        "mm",
    )
    kind, severity, subject, message = cleared  # still the tuple the compensate service unpacks
    assert (kind, severity, subject) == ("alarm_cleared", "info", "M1")
    back = messages.events_from_table(messages.events_table([cleared.event(1, 7)], "b", "c", "compensate"))
    assert back[0].alarm == "cleared" and back[0].alarm_kind == "displacement"
