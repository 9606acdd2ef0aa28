"""A unit's datum (reference epoch) as data (DESIGN.md rule 15): build, serialise, persist, load.

Every displacement of a unit is relative to its datum: the corner positions of all its targets at the reference
epoch, averaged over ``datum_frames`` frames in which every target of the unit was OK. The compensate service
writes it to a local state file when it is set (atomic: temporary file, fsync, rename, fsync of the directory)
and publishes it as an event the store keeps (``datum_set``, whose message is the datum's JSON); a restarted
compensate, or ``bridgecam process --datum FILE``, loads it instead of taking a new reference (``datum_loaded``),
so a restart never moves the zero. It changes only by an explicit re-baseline (``bridgecam rebaseline``), which
writes a ``rebaseline`` event with the old and the new datum and rewrites the state file.

State file: JSON ``{"version": 1, "units": {unit_id: datum}}``; a datum is ``{"version", "unit_id",
"target_ids", "t_capture_ns", "seqs", "corners_xy_px", "sigma_xy_px"}`` (corners ``(n, 2, 2)`` px, targets in
the unit's order: references first). ``bridgecam process --save-datum`` writes the same format.

Loading (:func:`plan_datums`, the one path of the service and ``process``) sorts each configured unit into
*loaded* (a usable datum), *missing* (no file, or no entry for the unit: a new datum is taken and announced by
``datum_set``) or *invalid* (the file or the entry cannot be used — unreadable, not JSON, wrong version, other
targets: no new zero is taken silently; the unit waits for an explicit re-baseline).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridgecam.common.atomic import write_text_atomic

F64 = NDArray[np.float64]

DATUM_VERSION = 1


class DatumError(ValueError):
    """A datum or state file that cannot be used (unreadable, wrong version, wrong targets); names the reason."""


@dataclass(frozen=True)
class Datum:
    """One unit's datum.

    Attributes
    ----------
    unit_id : str
    target_ids : tuple of str
        The unit's targets, references first (the compensator's order).
    t_capture_ns : int
        Capture time of the first frame used.
    seqs : tuple of int
        The frames averaged.
    corners_xy_px : (n, 2, 2) float
        Mean corner positions per target.
    sigma_xy_px : (n, 2, 2) float
        Standard uncertainty of the means (per-frame uncertainty / sqrt(frames)).
    """

    unit_id: str
    target_ids: tuple[str, ...]
    t_capture_ns: int
    seqs: tuple[int, ...]
    corners_xy_px: F64
    sigma_xy_px: F64
    version: int = DATUM_VERSION

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": self.version,
            "unit_id": self.unit_id,
            "target_ids": list(self.target_ids),
            "t_capture_ns": int(self.t_capture_ns),
            "seqs": [int(s) for s in self.seqs],
            "corners_xy_px": np.asarray(self.corners_xy_px, dtype=np.float64).tolist(),
            "sigma_xy_px": np.asarray(self.sigma_xy_px, dtype=np.float64).tolist(),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Datum:
        try:
            version = int(d["version"])
            if version != DATUM_VERSION:
                raise DatumError(f"datum version {version}, this build reads {DATUM_VERSION}")
            ids = tuple(str(i) for i in d["target_ids"])
            c = np.asarray(d["corners_xy_px"], dtype=np.float64)
            s = np.asarray(d["sigma_xy_px"], dtype=np.float64)
            seqs = tuple(int(q) for q in d["seqs"])
            out = cls(str(d["unit_id"]), ids, int(d["t_capture_ns"]), seqs, c, s, version)
        except DatumError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise DatumError(f"malformed datum: {exc!r}") from None
        if c.shape != (len(ids), 2, 2) or s.shape != c.shape:
            raise DatumError(f"datum of unit {out.unit_id}: corners {c.shape} / sigma {s.shape} for {len(ids)} targets")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(s)) and np.all(s >= 0)) or not seqs:
            raise DatumError(f"datum of unit {out.unit_id}: non-finite corners or uncertainties, or no frames")
        return out

    def check_unit(self, unit_id: str, target_ids: Sequence[str]) -> None:
        """Raise :class:`DatumError` unless this datum belongs to ``unit_id`` with exactly ``target_ids``."""
        if self.unit_id != unit_id or tuple(target_ids) != self.target_ids:
            raise DatumError(
                f"datum of unit {self.unit_id} with targets {list(self.target_ids)} does not match unit {unit_id} "
                f"with targets {list(target_ids)}: re-baseline explicitly to change a unit"
            )


def average_datum(
    unit_id: str,
    target_ids: Sequence[str],
    seqs: Sequence[int],
    t_capture_ns: Sequence[int],
    corners_xy_px: Sequence[F64],
    sigma_xy_px: Sequence[F64],
) -> Datum:
    """The datum from ``m`` frames: the mean corners ``(n, 2, 2)`` and the uncertainty of the mean.

    ``sigma`` of the mean is ``rms(sigma_frame) / sqrt(m)`` per coordinate (independent frames); NaN per-frame
    uncertainties count as 0.05 px (the compensator's default).
    """
    c = np.asarray(corners_xy_px, dtype=np.float64)
    s = np.asarray(sigma_xy_px, dtype=np.float64)
    s = np.where(np.isfinite(s), s, 0.05)
    m = c.shape[0]
    return Datum(
        unit_id=unit_id,
        target_ids=tuple(target_ids),
        t_capture_ns=int(t_capture_ns[0]),
        seqs=tuple(int(q) for q in seqs),
        corners_xy_px=c.mean(axis=0),
        sigma_xy_px=np.sqrt(np.mean(s**2, axis=0) / m),
    )


def write_state(path: str | Path, datums: Mapping[str, Datum]) -> None:
    """Write all units' datums to ``path`` atomically (temporary file, fsync, rename, fsync of the directory)."""
    text = json.dumps({"version": DATUM_VERSION, "units": {u: d.to_dict() for u, d in sorted(datums.items())}})
    write_text_atomic(path, text)


def read_state_units(path: str | Path) -> tuple[dict[str, Datum], dict[str, str]]:
    """Read a state file: the usable datums and, per unit whose entry cannot be used, the reason.

    A missing file is an empty state. Raises :class:`DatumError` when the file as a whole cannot be used
    (unreadable, not JSON, another version or layout).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        return {}, {}
    except (OSError, UnicodeDecodeError) as exc:
        raise DatumError(f"cannot read datum file {p}: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DatumError(f"datum file {p} is not valid JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("version") != DATUM_VERSION or not isinstance(data.get("units"), dict):
        raise DatumError(f"datum file {p}: expected {{'version': {DATUM_VERSION}, 'units': {{...}}}}")
    out: dict[str, Datum] = {}
    errors: dict[str, str] = {}
    for unit_id, d in data["units"].items():
        try:
            if not isinstance(d, Mapping):
                raise DatumError(f"entry {unit_id!r} is not an object")
            datum = Datum.from_dict(d)
            if datum.unit_id != unit_id:
                raise DatumError(f"entry {unit_id!r} holds the datum of unit {datum.unit_id!r}")
        except DatumError as exc:
            errors[str(unit_id)] = f"datum file {p}: {exc}"
            continue
        out[unit_id] = datum
    return out, errors


def read_state(path: str | Path) -> dict[str, Datum]:
    """Read a state file written by :func:`write_state`; a missing file is an empty state; any unusable entry
    raises :class:`DatumError`."""
    out, errors = read_state_units(path)
    if errors:
        raise DatumError("; ".join(errors.values()))
    return out


@dataclass
class DatumPlan:
    """What a state file gives the configured units (see the module docstring).

    Attributes
    ----------
    loaded : dict unit id -> Datum
        Usable datums, to start from.
    missing : list of str
        Units with no saved datum: they take a new one (``datum_set``).
    invalid : dict unit id -> reason
        Units whose saved datum cannot be used: they take none until an explicit re-baseline.
    file_error : str
        Why the file as a whole could not be used ("" when it could, or when there is none).
    exists : bool
        Whether the file exists.
    ignored : list of str
        Entries for units the site does not have (kept out of the compensator, logged).
    """

    path: Path
    loaded: dict[str, Datum] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    invalid: dict[str, str] = field(default_factory=dict)
    file_error: str = ""
    exists: bool = False
    ignored: list[str] = field(default_factory=list)


def plan_datums(path: str | Path, unit_targets: Mapping[str, Sequence[str]]) -> DatumPlan:
    """Match the datums of the state file ``path`` against the units ``unit_id -> target ids`` (references first,
    :attr:`Compensator.unit_targets`): never raises for a bad file, the plan says why."""
    p = Path(path)
    plan = DatumPlan(path=p, exists=p.exists())
    try:
        datums, errors = read_state_units(p)
    except DatumError as exc:
        plan.file_error = str(exc)
        plan.invalid = {u: str(exc) for u in unit_targets}
        return plan
    for unit_id, ids in unit_targets.items():
        if unit_id in errors:
            plan.invalid[unit_id] = errors[unit_id]
        elif unit_id not in datums:
            plan.missing.append(unit_id)
        else:
            try:
                datums[unit_id].check_unit(unit_id, ids)
            except DatumError as exc:
                plan.invalid[unit_id] = f"datum file {p}: {exc}"
                continue
            plan.loaded[unit_id] = datums[unit_id]
    plan.ignored = sorted((set(datums) | set(errors)) - set(unit_targets))
    return plan
