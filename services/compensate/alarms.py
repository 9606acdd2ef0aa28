"""Threshold alarms from the site configuration: absolute displacement and rate, per target.

Pure: :class:`AlarmState` sees every displacement of the primary method and returns events on the transitions
(raised, cleared), so an alarm is published once, not on every frame. Each transition is an :class:`AlarmEvent`
that names itself (``raised`` / ``cleared``, which alarm, its threshold and unit: the ``events`` fields of schema
version 2, :meth:`AlarmEvent.event`); it still unpacks as the ``(kind, severity, subject, message)`` it was.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

from bridgecam.schemas.messages import Event
from bridgecam.schemas.site import AlarmConfig
from bridgecam.schemas.types import Displacement


@dataclass(frozen=True)
class AlarmEvent:
    """One alarm transition: the event's kind, severity, subject (target) and message, and what it is."""

    kind: str
    severity: str
    subject: str
    message: str
    alarm: str  # "raised" | "cleared"
    alarm_kind: str  # "displacement" | "rate"
    threshold: float
    unit: str  # of the threshold: "mm" | "mm/s"

    def __iter__(self) -> Iterator[str]:
        """``(kind, severity, subject, message)``, the tuple :meth:`AlarmState.update` returned before."""
        return iter((self.kind, self.severity, self.subject, self.message))

    def __getitem__(self, i: int) -> str:
        return (self.kind, self.severity, self.subject, self.message)[i]

    def __len__(self) -> int:
        return 4

    def event(self, seq: int = -1, t_ns: int = 0) -> Event:
        """The ``events`` row of this transition (``t_ns == 0``: now, when the table is built)."""
        return Event(
            self.kind, self.subject, self.message, self.severity, seq, t_ns,
            alarm=self.alarm, alarm_kind=self.alarm_kind, alarm_threshold=self.threshold, alarm_unit=self.unit,
        )  # fmt: skip


@dataclass
class _TargetAlarm:
    cfg: AlarmConfig
    last: tuple[int, float, float] | None = None  # t_ns, dx, dy
    abs_on: bool = False
    rate_on: bool = False


@dataclass
class AlarmState:
    alarms: list[AlarmConfig]
    hysteresis: float = 0.9  # an alarm clears below this fraction of its threshold
    _by_target: dict[str, list[_TargetAlarm]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for a in self.alarms:
            self._by_target.setdefault(a.target, []).append(_TargetAlarm(a))

    def update(self, d: Displacement) -> list[AlarmEvent]:
        """Alarm transitions (raised or cleared) caused by this record; each unpacks as
        ``(kind, severity, subject, message)``."""
        out: list[AlarmEvent] = []
        for st in self._by_target.get(d.target_id, []):
            if not (math.isfinite(d.dx_mm) and math.isfinite(d.dy_mm)):
                continue
            a = st.cfg
            if a.max_abs_mm is not None:
                mag = max(abs(d.dx_mm), abs(d.dy_mm))
                if not st.abs_on and mag > a.max_abs_mm:
                    st.abs_on = True
                    out.append(
                        AlarmEvent(
                            "alarm_displacement",
                            "alarm",
                            d.target_id,
                            f"|d| = {mag:.3f} mm exceeds {a.max_abs_mm:g} mm (dx {d.dx_mm:.3f}, dy {d.dy_mm:.3f})",
                            "raised",
                            "displacement",
                            float(a.max_abs_mm),
                            "mm",
                        )  # fmt: skip
                    )
                elif st.abs_on and mag < a.max_abs_mm * self.hysteresis:
                    st.abs_on = False
                    out.append(
                        AlarmEvent(
                            "alarm_cleared",
                            "info",
                            d.target_id,
                            f"|d| = {mag:.3f} mm back below {a.max_abs_mm:g} mm",
                            "cleared",
                            "displacement",
                            float(a.max_abs_mm),
                            "mm",
                        )  # fmt: skip
                    )
            if a.max_rate_mm_per_s is not None and st.last is not None:
                dt = (d.t_capture_ns - st.last[0]) * 1e-9
                if dt > 0:
                    rate = max(abs(d.dx_mm - st.last[1]), abs(d.dy_mm - st.last[2])) / dt
                    if not st.rate_on and rate > a.max_rate_mm_per_s:
                        st.rate_on = True
                        out.append(
                            AlarmEvent(
                                "alarm_rate",
                                "alarm",
                                d.target_id,
                                f"rate {rate:.2f} mm/s exceeds {a.max_rate_mm_per_s:g} mm/s",
                                "raised",
                                "rate",
                                float(a.max_rate_mm_per_s),
                                "mm/s",
                            )  # fmt: skip
                        )
                    elif st.rate_on and rate < a.max_rate_mm_per_s * self.hysteresis:
                        st.rate_on = False
                        out.append(
                            AlarmEvent(
                                "alarm_cleared",
                                "info",
                                d.target_id,
                                f"rate {rate:.2f} mm/s back below limit",
                                "cleared",
                                "rate",
                                float(a.max_rate_mm_per_s),
                                "mm/s",
                            )  # fmt: skip
                        )
            st.last = (d.t_capture_ns, d.dx_mm, d.dy_mm)
        return out
