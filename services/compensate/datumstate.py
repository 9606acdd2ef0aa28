"""Where the datums come from and go to, shared by the compensate service and ``bridgecam process`` (one path).

:func:`start_compensator` builds the :class:`~bridgecam.compensate.compensator.Compensator` from a state file
(:func:`~bridgecam.compensate.datum.plan_datums`): usable datums are loaded (``datum_loaded``: no new reference,
the values continue on the same zero), units without a saved datum take a new one (``datum_missing`` now,
``datum_set`` when it is set), units whose saved datum cannot be used take none (``datum_invalid``, severity
error; NaN + ``REFERENCE_MISSING`` until ``bridgecam rebaseline``). :class:`DatumState` rewrites the file after
every ``datum_set`` / ``rebaseline``; the first rewrite of a file that could not be used keeps it beside, as
``<name>.invalid-<t_ns>``, for inspection.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

from bridgecam.compensate.compensator import Compensator, CompensatorSettings, Event
from bridgecam.compensate.datum import DatumPlan, plan_datums, write_state

log = logging.getLogger("bridgecam.compensate.datum")

CHANGED = ("datum_set", "rebaseline")  # events after which the state file is rewritten

SEVERITY = {
    "datum_invalid": "error",
    "datum_write_failed": "error",
    "datum_missing": "info",
    "datum_loaded": "info",
    "datum_set": "info",
    "rebaseline": "info",
    "rebaseline_requested": "info",
}


def state_path(state_dir: str | Path, bridge: str, camera: str) -> Path:
    """The state file of one camera's compensate: ``<state_dir>/datum-<bridge>-<camera>.json``."""
    return Path(state_dir) / f"datum-{bridge}-{camera}.json"


def start_compensator(
    settings: CompensatorSettings, path: str | Path | None, **kwargs: Any
) -> tuple[Compensator, DatumPlan | None, list[Event]]:
    """The compensator started from the state file ``path`` (None: no file, every unit takes a new datum),
    the plan, and the events that say what was loaded, missing or unusable (also logged)."""
    if path is None:
        return Compensator(settings, **kwargs), None, []
    units = {u.id: tuple(u.references) + tuple(u.measuring) for u in settings.units}  # Compensator.unit_targets
    plan = plan_datums(path, units)
    comp = Compensator(settings, hold=list(plan.invalid), **kwargs)
    events: list[Event] = []
    if plan.file_error:
        log.error("%s; units %s take no datum until `bridgecam rebaseline`", plan.file_error, sorted(plan.invalid))
    for unit_id, why in sorted(plan.invalid.items()):
        msg = f"unit {unit_id}: saved datum not usable ({why}); records are NaN until `bridgecam rebaseline`"
        if not plan.file_error:
            log.error("%s", msg)
        events.append(("datum_invalid", unit_id, msg))
    for unit_id in plan.missing:
        where = f"no entry in {plan.path}" if plan.exists else f"no datum file {plan.path}"
        msg = f"unit {unit_id}: {where}; a new datum is taken from the first {settings.compensation.datum_frames} frame(s) with every target OK"
        log.info("%s", msg)
        events.append(("datum_missing", unit_id, msg))
    for unit_id in plan.ignored:
        log.warning("datum file %s: entry %r is not a unit of this site; ignored", plan.path, unit_id)
    for datum in plan.loaded.values():
        evs = comp.set_datum(datum)
        log.info(
            "unit %s: datum loaded from %s (set at t_capture_ns %d from %d frame(s), seqs %d..%d)",
            datum.unit_id,
            plan.path,
            datum.t_capture_ns,
            len(datum.seqs),
            datum.seqs[0],
            datum.seqs[-1],
        )
        events.extend(evs)
    return comp, plan, events


class DatumState:
    """Keeps the state file in step with the compensator's datums."""

    def __init__(self, comp: Compensator, path: str | Path, plan: DatumPlan | None = None) -> None:
        self.comp = comp
        self.path = Path(path)
        self._keep_aside = plan is not None and plan.exists and bool(plan.invalid)
        self.writes = 0

    def after(self, events: list[Event]) -> list[Event]:
        """Rewrite the file when ``events`` (one frame's) set or changed a datum; returns failure events.

        Called before the frame's events are published, so an event never announces a datum the file lacks.
        """
        if not any(kind in CHANGED for kind, _, _ in events):
            return []
        return self.write()

    def write(self) -> list[Event]:
        try:
            if self._keep_aside and self.path.exists():
                aside = self.path.with_name(f"{self.path.name}.invalid-{time.time_ns()}")
                os.replace(self.path, aside)
                log.warning("datum file %s could not be used: kept as %s", self.path, aside)
            self._keep_aside = False
            write_state(self.path, self.comp.datums)
        except OSError as exc:
            msg = f"cannot write datum file {self.path}: {exc}; the datum lives only in memory and in the events"
            log.error("%s", msg)
            return [("datum_write_failed", str(self.path), msg)]
        self.writes += 1
        log.info("datum file %s written (units %s)", self.path, sorted(self.comp.datums))
        return []
