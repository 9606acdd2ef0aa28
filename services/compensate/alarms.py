"""Threshold alarms from the site configuration: absolute displacement and rate, per target.

Pure: :class:`AlarmState` sees every displacement of the primary method and returns events on the transitions
(raised, cleared), so an alarm is published once, not on every frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from bridgecam.schemas.site import AlarmConfig
from bridgecam.schemas.types import Displacement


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

    def update(self, d: Displacement) -> list[tuple[str, str, str, str]]:
        """Events ``(kind, severity, subject, message)`` raised or cleared by this record."""
        out: list[tuple[str, str, str, str]] = []
        for st in self._by_target.get(d.target_id, []):
            if not (math.isfinite(d.dx_mm) and math.isfinite(d.dy_mm)):
                continue
            a = st.cfg
            if a.max_abs_mm is not None:
                mag = max(abs(d.dx_mm), abs(d.dy_mm))
                if not st.abs_on and mag > a.max_abs_mm:
                    st.abs_on = True
                    out.append(
                        (
                            "alarm_displacement",
                            "alarm",
                            d.target_id,
                            f"|d| = {mag:.3f} mm exceeds {a.max_abs_mm:g} mm (dx {d.dx_mm:.3f}, dy {d.dy_mm:.3f})",
                        )
                    )
                elif st.abs_on and mag < a.max_abs_mm * self.hysteresis:
                    st.abs_on = False
                    out.append(
                        ("alarm_cleared", "info", d.target_id, f"|d| = {mag:.3f} mm back below {a.max_abs_mm:g} mm")
                    )
            if a.max_rate_mm_per_s is not None and st.last is not None:
                dt = (d.t_capture_ns - st.last[0]) * 1e-9
                if dt > 0:
                    rate = max(abs(d.dx_mm - st.last[1]), abs(d.dy_mm - st.last[2])) / dt
                    if not st.rate_on and rate > a.max_rate_mm_per_s:
                        st.rate_on = True
                        out.append(
                            (
                                "alarm_rate",
                                "alarm",
                                d.target_id,
                                f"rate {rate:.2f} mm/s exceeds {a.max_rate_mm_per_s:g} mm/s",
                            )
                        )
                    elif st.rate_on and rate < a.max_rate_mm_per_s * self.hysteresis:
                        st.rate_on = False
                        out.append(("alarm_cleared", "info", d.target_id, f"rate {rate:.2f} mm/s back below limit"))
            st.last = (d.t_capture_ns, d.dx_mm, d.dy_mm)
        return out
