"""The stateful compensation core shared by the live service and ``bridgecam process`` (METHOD.md §2-4).

:class:`Compensator` takes one :class:`~bridgecam.schemas.types.FrameObservations` at a time and returns a
:class:`~bridgecam.schemas.types.FrameResult`: per measuring unit, one :class:`~bridgecam.schemas.types.Displacement` per
(target, method) for the primary method and every method of ``compensation.also_compute`` (reference
targets included: their residual, ~0, is a noise/haze indicator), one :class:`~bridgecam.schemas.types.CameraMotion`
per (unit, method) except ``none``, and events ``(kind, subject, message)``.

Datum (reference epoch, :mod:`bridgecam.compensate.datum`): per unit, the mean corners over the first
``datum_frames`` frames in which all its references and measuring targets are OK (never DOUBTFUL), or a datum
loaded with :meth:`Compensator.set_datum` (a restart, ``bridgecam process --datum``: no new reference is taken,
the values continue on the same zero). Until it is set the unit's records are NaN + ``REFERENCE_MISSING``; a unit
in ``hold`` (its saved datum could not be used) takes none by itself. A datum changes only by
:meth:`Compensator.rebaseline`: the records stay on the old datum until the next ``datum_frames`` all-OK frames
are averaged into the new one, then a ``rebaseline`` event carries both.

Full pose, model selection (METHOD.md §4; :mod:`bridgecam.compensate.modelselect`): the camera's roll and its
translation along the optical axis are estimated only while the data show them beyond their noise (else held at
0, the paper's assumption; ``weak_components``). Each target's motion along the bridge (``out_of_plane =
"auto"``) goes through its own Kalman filter, fed every frame (:mod:`bridgecam.compensate.dzfilter`), and is
estimated while the filter's likelihood ratio says the target moves. What was estimated is recorded per record in
the flags ``ROLL_ESTIMATED``,
``TZ_ESTIMATED``, ``DZ_ESTIMATED`` (model bits, not quality). A pose that does not converge or whose residual
fails the chi-square consistency test (also with two references: their two redundant degrees of freedom) gives
NaN + ``POSE_FAILED`` and one ``pose_failed`` event per episode.

Rules (DESIGN.md): a lost or doubtful target gives NaN with ``TARGET_LOST`` / ``TARGET_DOUBTFUL``, never a held
value; a unit with fewer than two usable references gives NaN + ``REFERENCE_MISSING`` for the compensated
methods; a degenerate unit gives NaN + ``DEGENERATE_UNIT`` and one ``degenerate_unit`` event.

Event kinds: ``datum_set`` (a new datum; message: its JSON, :meth:`Datum.to_json`), ``datum_loaded`` (a datum
given to :meth:`set_datum`; its JSON), ``rebaseline`` (message: ``{"unit_id", "old", "new"}`` with both datums),
``pose_failed``, ``degenerate_unit``, ``target_lost``, ``target_doubtful``, ``target_recovered``, ``reference_missing``, ``reference_disagrees``, ``tilt_mismatch``, ``tilt_unchecked``,
``haze``, ``haze_cleared``. State changes are reported once, on the transition.

Haze indicator (METHOD.md §4): per unit, the rolling standard deviation over ``haze_window_frames`` of the
reference targets' jitter components: their compensated residual (dx, dy) under the primary method and the
camera-motion-free corner-pair jitter ``s_T ((c_1 - c_0)(i) - (c_1 - c_0)(ref)) / sqrt(2)``. The latter is
needed because with exactly two references the pose (or ``K``, ``Delta``) absorbs the references' centre
jitter completely. Above ``haze_threshold_mm`` the unit's records carry ``HAZE``.
"""

from __future__ import annotations

import json
import logging
import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bridgecam.compensate import dzfilter, fullpose, modelselect, paper, scale, tiltcheck
from bridgecam.compensate.datum import Datum, average_datum
from bridgecam.schemas.camera import CameraModel
from bridgecam.schemas.site import CompensationConfig, CompensationMethod, SiteConfig, TargetConfig, UnitConfig
from bridgecam.schemas.types import CameraMotion, DispFlag, Displacement, FrameObservations, FrameResult, TargetStatus

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)

Event = tuple[str, str, str]

_MethodResult = tuple[F64, F64, F64, F64, int, NDArray[np.int_]]  # d_mm, sigma_mm, dz_mm, scale_xy, unit, target flags


def paper_gain(camera: CameraModel, centre_ref_xy_px: F64) -> F64:
    """The paper's Scheimpflug gain (METHOD.md §3) from the camera model: ``p / f = 1 / f_x`` and ``tau_y``.

    With a calibration, ``f_x`` (px) and ``tau_y`` both come from the calibration, so the paper path uses one
    consistent camera; without one they are the configured focal length / pixel pitch and tilt.
    """
    pitch_um = 1.0  # only p / f enters: express f in units of one pixel pitch
    return paper.scheimpflug_gain(
        centre_ref_xy_px, camera.width_px, camera.height_px, camera.fx * pitch_um * 1e-3, pitch_um, camera.tau_y_rad
    )


@dataclass
class _UnitState:
    """Per-unit state fixed at the unit's reference frame."""

    unit: UnitConfig
    ids: list[str]  # references first, then measuring targets
    n_ref: int
    ref_seq: int | None = None
    datum: Datum | None = None
    pending: list[tuple[int, int, F64, F64]] = field(default_factory=list)  # (seq, t_ns, corners, sigma) to average
    rebaselining: bool = False  # collecting a new datum while the records stay on the old one
    hold: bool = False  # no datum and none to be taken until rebaseline() (a saved datum could not be used)
    corners_ref: F64 = field(default_factory=lambda: np.zeros((0, 2, 2)))
    sigma_ref: F64 = field(default_factory=lambda: np.zeros((0, 2, 2)))
    centre_ref: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    sep_ref: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    s_mm_per_px: F64 = field(default_factory=lambda: np.zeros(0))
    sxy_mm_per_px: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    gain: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    points_m: F64 = field(default_factory=lambda: np.zeros((0, 2, 3)))
    ref_cov_m2: dict[tuple[tuple[int, ...], bool], F64] = field(default_factory=dict)  # (held, d_z solved) -> cov
    ref_pose_cov: F64 = field(default_factory=lambda: np.zeros((6, 6)))  # 6-DoF pose covariance of the datum
    warm: dict[tuple[int, ...], tuple[F64, F64]] = field(default_factory=dict)  # held -> previous pose
    weak: dict[int, modelselect.WeakTest] = field(default_factory=dict)  # pose component -> test
    pose_failed: bool = False
    fp_degenerate: str = ""
    degenerate_reported: bool = False
    tilt_deg: float = float("nan")
    tilt_mismatch: bool = False
    haze_buf: F64 = field(default_factory=lambda: np.zeros((0, 0)))  # ring buffer (haze_window, 4 n_ref)
    haze_count: int = 0  # rows filled (<= haze_window)
    haze_next: int = 0  # next row to overwrite
    haze_on: bool = False
    paper_ops: dict[tuple[int, ...], paper.PaperOperator | str] = field(default_factory=dict)  # refs -> op or error
    disagreeing: set[str] = field(default_factory=set)
    missing_reported: bool = False
    dz_hist: dict[str, _DzHistory] = field(default_factory=dict)  # id -> (t_s, dz_m, var) rows in the window
    dz_filters: dict[str, dzfilter.DzFilter] = field(default_factory=dict)  # id -> d_z Kalman filter (auto)
    dz_held: tuple[int, ...] | None = None  # the pose model (held components) the filters' series is solved under
    dz_detect: dict[str, dzfilter.DzFilter] = field(default_factory=dict)  # id -> filter of the 6-DoF d_z
    full: fullpose.PoseEstimate | None = None  # this frame's 6-DoF pose


class _DzHistory:
    """The ``(t_s, dz_m, var_m2)`` rows of one target inside the out-of-plane window (a growable numpy FIFO)."""

    def __init__(self, capacity: int = 64) -> None:
        self.buf = np.empty((capacity, 3))
        self.start = 0
        self.end = 0

    def append(self, t_s: float, dz_m: float, var_m2: float, t_min_s: float) -> None:
        """Append one row, then drop the oldest rows while they are older than ``t_min_s``."""
        if self.end == len(self.buf):
            live = self.buf[self.start : self.end]
            if self.start < len(self.buf) // 2:
                self.buf = np.empty((2 * len(self.buf), 3))
            self.buf[: len(live)] = live.copy()
            self.start, self.end = 0, len(live)
        self.buf[self.end] = (t_s, dz_m, var_m2)
        self.end += 1
        while self.start < self.end and self.buf[self.start, 0] < t_min_s:
            self.start += 1

    def rows(self) -> F64:
        return self.buf[self.start : self.end]


def smooth_dz(hist: deque[tuple[float, float, float]] | F64, t_s: float) -> tuple[float, float]:
    """Causal local-linear fit of the out-of-plane series, evaluated at ``t_s`` (no lag for a linear trend).

    Out-of-plane motion (along the bridge: thermal, longitudinal) is slow, while the per-frame estimate from the
    corner separation is noisy (METHOD.md §4); the fit averages it over the window. ``hist`` holds
    ``(t_s, dz_m, var_m2)`` rows (a sequence of tuples or an ``(m, 3)`` array). Returns (dz_m, variance m^2).
    """
    arr = hist if isinstance(hist, np.ndarray) else np.array(hist, dtype=np.float64)
    ts, zs, vs = arr[:, 0], arr[:, 1], arr[:, 2]
    good = np.isfinite(zs) & np.isfinite(vs) & (vs > 0)
    ts, zs, vs = ts[good], zs[good], vs[good]
    if len(ts) == 0:
        return float("nan"), float("nan")
    w = 1.0 / vs
    if len(ts) < 3 or np.ptp(ts) <= 0:
        z = float(np.sum(w * zs) / np.sum(w))
        return z, float(1.0 / np.sum(w))
    A = np.column_stack([np.ones_like(ts), ts - t_s])
    N = A.T @ (A * w[:, None])
    coef = np.linalg.solve(N, A.T @ (w * zs))
    cov = np.linalg.inv(N)
    return float(coef[0]), float(cov[0, 0])


@dataclass(frozen=True)
class CompensatorSettings:
    """What the compensator needs to know about a site: the camera model, the units, the targets (``id``,
    ``role``, ``pattern``) and the ``[compensation]`` table."""

    camera: CameraModel
    units: tuple[UnitConfig, ...]
    targets: tuple[TargetConfig, ...]
    compensation: CompensationConfig

    @staticmethod
    def from_site(site: SiteConfig) -> CompensatorSettings:
        return CompensatorSettings(
            camera=site.camera.model(),
            units=tuple(site.units),
            targets=tuple(site.targets),
            compensation=site.compensation,
        )


class Compensator:
    """Scale factors, uncorrected displacement, paper and full-pose compensation, per unit, frame by frame.

    Parameters
    ----------
    settings : CompensatorSettings (or a SiteConfig, reduced with :meth:`CompensatorSettings.from_site`)
        Camera model, units, targets and ``compensation`` (method, also_compute, degenerate_ratio, tilt_check_tolerance_deg,
        weak_components, out_of_plane, out_of_plane_window_s, model_window_frames, model_burst_z, datum_frames).
    camera : CameraModel or None
        Overrides ``settings.camera`` (the evaluation's exact camera, for example).
    haze_window_frames : int
        Rolling window of the haze indicator.
    haze_threshold_mm : float
        Reference jitter (standard deviation, mm) above which records are flagged ``HAZE``.
    large_sigma_mm : float
        ``LARGE_UNCERTAINTY`` when a corrected displacement's standard uncertainty (x or y) exceeds this.
    use_doubtful : bool
        Use DOUBTFUL observations as if OK (flagged ``TARGET_DOUBTFUL``); default False: NaN + flag. The datum
        never uses them.
    datums : mapping of unit id to Datum, optional
        Datums to start from (a restart; :meth:`set_datum`).
    hold : iterable of unit ids
        Units that take no datum by themselves (their saved one was unusable) until :meth:`rebaseline`.
    """

    def __init__(
        self,
        settings: CompensatorSettings | SiteConfig,
        camera: CameraModel | None = None,
        haze_window_frames: int = 30,
        haze_threshold_mm: float = 0.2,
        large_sigma_mm: float = 2.0,
        use_doubtful: bool = False,
        datums: Mapping[str, Datum] | None = None,
        hold: Iterable[str] = (),
    ) -> None:
        if isinstance(settings, SiteConfig):
            settings = CompensatorSettings.from_site(settings)
        self.config = settings
        self.camera = camera if camera is not None else settings.camera
        comp = settings.compensation
        methods = [comp.method.value] + [m.value for m in comp.also_compute]
        self.methods: list[str] = list(dict.fromkeys(methods))
        self.settings = comp
        self.degenerate_ratio = comp.degenerate_ratio
        self.tilt_tolerance_deg = comp.tilt_check_tolerance_deg
        self.out_of_plane = comp.out_of_plane
        self.out_of_plane_window_s = comp.out_of_plane_window_s
        self.primary = comp.method.value
        self.haze_window = int(haze_window_frames)
        self.haze_threshold_mm = float(haze_threshold_mm)
        self.large_sigma_mm = float(large_sigma_mm)
        self.use_doubtful = use_doubtful
        self._role = {t.id: t.role.value for t in settings.targets}
        self._spacing = {t.id: t.pattern.corner_spacing_mm for t in settings.targets}
        self._target_state: dict[str, str] = {}
        self.reset_reference()
        for d in (datums or {}).values():
            self.set_datum(d)
        held = set(hold)
        for st in self._units:
            st.hold = st.unit.id in held and st.datum is None

    # ------------------------------------------------------------------ state
    def reset_reference(self) -> None:
        """Forget every unit's datum; the next ``datum_frames`` frames where a unit is all OK become its datum."""
        self._units = [
            _UnitState(unit=u, ids=list(u.references) + list(u.measuring), n_ref=len(u.references))
            for u in self.config.units
        ]

    @property
    def reference_seq(self) -> dict[str, int | None]:
        """Sequence number of the last frame of each unit's datum (None while not yet set)."""
        return {st.unit.id: st.ref_seq for st in self._units}

    @property
    def unit_targets(self) -> dict[str, tuple[str, ...]]:
        """Each unit's targets in the datum's order (references first)."""
        return {st.unit.id: tuple(st.ids) for st in self._units}

    @property
    def datums(self) -> dict[str, Datum]:
        """The units' datums set so far."""
        return {st.unit.id: st.datum for st in self._units if st.datum is not None}

    def set_datum(self, datum: Datum) -> list[Event]:
        """Use ``datum`` for its unit from now on (a loaded or re-baselined datum); returns the events.

        Raises :class:`~bridgecam.compensate.datum.DatumError` when no unit has that id and those targets.
        """
        from bridgecam.compensate.datum import DatumError

        for st in self._units:
            if st.unit.id == datum.unit_id:
                datum.check_unit(st.unit.id, st.ids)
                events: list[Event] = []
                st.hold = st.rebaselining = False
                self._set_reference(st, datum, events, "datum_loaded")
                return events
        raise DatumError(f"datum for unknown unit {datum.unit_id!r}")

    def rebaseline(self, unit_ids: Iterable[str] | None = None) -> list[str]:
        """Take a new datum for ``unit_ids`` (default every unit) from the next ``datum_frames`` all-OK frames.

        Until then the records stay on the old datum; when the new one is set, a ``rebaseline`` event carries the
        old and the new datum. Returns the units asked; raises :class:`~bridgecam.compensate.datum.DatumError`
        for an unknown unit (and then changes nothing).
        """
        from bridgecam.compensate.datum import DatumError

        by_id = {st.unit.id: st for st in self._units}
        ids = list(by_id) if unit_ids is None else list(dict.fromkeys(unit_ids))
        unknown = [u for u in ids if u not in by_id]
        if unknown:
            raise DatumError(f"unknown unit(s) {unknown}; units are {sorted(by_id)}")
        for u in ids:
            st = by_id[u]
            st.rebaselining, st.hold, st.pending = True, False, []
        return ids

    # ------------------------------------------------------------------ per frame
    def process(self, obs: FrameObservations) -> FrameResult:
        """Compensate one frame (see the module docstring)."""
        events: list[Event] = []
        states = {t.id: self._status(obs, t.id) for t in self.config.targets}
        self._target_events(obs, states, events)
        disp: list[Displacement] = []
        motion: list[CameraMotion] = []
        for st in self._units:
            self._process_unit(st, obs, states, disp, motion, events)
        for kind, subject, msg in events:
            log.info("%s %s: %s", kind, subject, msg if len(msg) < 300 else msg[:300] + "...")
        return FrameResult(seq=obs.seq, t_capture_ns=obs.t_capture_ns, displacements=disp, motion=motion, events=events)

    def _status(self, obs: FrameObservations, tid: str) -> str:
        o = obs.targets.get(tid)
        if o is None or not o.usable:
            return "lost"
        return "doubtful" if o.status is TargetStatus.DOUBTFUL else "ok"

    def _target_events(self, obs: FrameObservations, states: dict[str, str], events: list[Event]) -> None:
        for t in self.config.targets:
            new = states[t.id]
            old = self._target_state.get(t.id)
            if old is None:
                self._target_state[t.id] = new if new != "lost" else "never"
                continue
            if old == "never":
                if new != "lost":
                    self._target_state[t.id] = new
                continue
            if new != old:
                o = obs.targets.get(t.id)
                status = o.status.name if o is not None else "MISSING"
                if new == "lost":
                    events.append(("target_lost", t.id, f"target {t.id} lost (status {status})"))
                elif new == "doubtful":
                    events.append(("target_doubtful", t.id, f"target {t.id} doubtful: not used"))
                else:
                    events.append(("target_recovered", t.id, f"target {t.id} recovered"))
                self._target_state[t.id] = new

    def _collect_datum(
        self, st: _UnitState, obs: FrameObservations, states: dict[str, str], events: list[Event]
    ) -> None:
        """Add this frame to the unit's datum when all its targets are OK; set the datum when enough frames."""
        if not all(states[i] == "ok" for i in st.ids):
            return
        c = np.array([obs.targets[i].corners_xy_px for i in st.ids], dtype=np.float64)
        sg = np.array([obs.targets[i].sigma_xy_px for i in st.ids], dtype=np.float64)
        st.pending.append((obs.seq, obs.t_capture_ns, c, sg))
        if len(st.pending) < self.settings.datum_frames:
            return
        seqs, ts, cs, sgs = zip(*st.pending)
        st.pending = []
        old, rebaselining = st.datum, st.rebaselining
        st.rebaselining = False
        new = average_datum(st.unit.id, st.ids, seqs, ts, cs, sgs)
        self._set_reference(st, new, events, "rebaseline" if rebaselining else "datum_set", old)

    def _set_reference(
        self, st: _UnitState, datum: Datum, events: list[Event], kind: str, old: Datum | None = None
    ) -> None:
        cam = self.camera
        c = np.asarray(datum.corners_xy_px, dtype=np.float64)
        spacing = np.array([self._spacing[i] for i in st.ids])
        st.datum = datum
        st.pending = []
        st.ref_seq = datum.seqs[-1]
        st.corners_ref = c
        st.sigma_ref = fullpose.clean_sigma_px(datum.sigma_xy_px)
        st.centre_ref = scale.target_centre_xy_px(c)
        st.sep_ref = c[:, 1, :] - c[:, 0, :]
        st.s_mm_per_px = np.array([scale.scale_factor_mm_per_px(c[k], spacing[k]) for k in range(len(st.ids))])
        st.sxy_mm_per_px = np.array(
            [scale.camera_scale_xy_mm_per_px(cam, c[k], spacing[k]) for k in range(len(st.ids))]
        )
        st.gain = paper_gain(cam, st.centre_ref)
        st.points_m = np.array([fullpose.reconstruct_targets(cam, c[k], spacing[k]) for k in range(len(st.ids))])
        refs = list(range(st.n_ref))
        ratio = fullpose.depth_spread_ratio(st.points_m[refs])
        st.fp_degenerate = ""
        if ratio < self.degenerate_ratio:
            st.fp_degenerate = (
                f"references' depths differ by {ratio:.4f} of their mean < degenerate_ratio {self.degenerate_ratio}"
            )
        proj = cam.project(st.points_m[refs].reshape(-1, 3))
        st.ref_pose_cov = fullpose.estimate_pose(
            cam, st.points_m[refs].reshape(-1, 3), proj, st.sigma_ref[refs].reshape(-1, 2)
        ).cov
        st.ref_cov_m2 = {}
        st.warm = {}
        window, burst = self.settings.model_window_frames, self.settings.model_burst_z
        st.weak = {k: modelselect.WeakTest(window, burst) for k in fullpose.HELD_COMPONENTS}
        st.dz_hist = {}
        st.dz_filters = {}
        st.dz_detect = {}
        st.dz_held = None
        st.pose_failed = False
        st.haze_buf = np.full((max(self.haze_window, 1), 4 * st.n_ref), np.nan)
        st.haze_count = st.haze_next = 0
        st.haze_on = False
        st.paper_ops = {}
        if kind == "rebaseline":
            both = {"unit_id": st.unit.id, "old": old.to_dict() if old else None, "new": datum.to_dict()}
            events.append((kind, st.unit.id, json.dumps(both, separators=(",", ":"))))
        else:
            events.append((kind, st.unit.id, datum.to_json()))
        self._tilt_check(st, c, datum.sigma_xy_px, events)

    def _tilt_check(self, st: _UnitState, corners: F64, sigma: F64, events: list[Event]) -> None:
        """Tilt self-check (METHOD.md §4) on the datum's corners of the unit's targets."""
        cam = self.camera
        est = tiltcheck.estimate_tilt(cam, corners, sigma, max_sigma_deg=self.tilt_tolerance_deg / 2.0)
        st.tilt_deg = est.tilt_deg
        st.tilt_mismatch = False
        configured = float(np.rad2deg(cam.tau_y_rad))
        if not np.isfinite(est.tau_y_deg):
            events.append(("tilt_unchecked", st.unit.id, f"unit {st.unit.id}: tilt not checked: {est.reason}"))
        elif tiltcheck.tilt_mismatch(est, cam, self.tilt_tolerance_deg):
            st.tilt_mismatch = True
            msg = (
                f"unit {st.unit.id}: estimated tilt {est.tilt_deg:.2f} deg {est.direction} (+-{est.sigma_deg:.2f}) "
                f"disagrees with configured {abs(configured):.2f} deg {'right' if configured >= 0 else 'left'} "
                f"by more than {self.tilt_tolerance_deg:g} deg"
            )
            events.append(("tilt_mismatch", st.unit.id, msg))

    def _process_unit(
        self,
        st: _UnitState,
        obs: FrameObservations,
        states: dict[str, str],
        disp: list[Displacement],
        motion: list[CameraMotion],
        events: list[Event],
    ) -> None:
        state = [states[i] for i in st.ids]
        if st.datum is None or st.rebaselining:
            if not st.hold:
                self._collect_datum(st, obs, states, events)
            if st.datum is None:
                for k, tid in enumerate(st.ids):
                    flags = int(DispFlag.REFERENCE_MISSING) | int(self._target_flag(state[k]))
                    for m in self.methods:
                        disp.append(self._nan_record(obs, st, tid, m, int(flags)))
                return
        valid, c, sig = self._frame_corners(st, obs, state)
        base = np.array([int(self._target_flag(s)) for s in state])
        if st.tilt_mismatch:
            base |= int(DispFlag.TILT_MISMATCH)
        raw, sigma_raw = self._uncorrected(st, c, sig)
        refs_ok = self._usable_references(st, valid, events)
        results: dict[str, _MethodResult] = {}
        for m in self.methods:
            if m == CompensationMethod.none.value:
                n = len(st.ids)
                sxy = np.column_stack([st.s_mm_per_px] * 2)
                results[m] = (raw, sigma_raw, np.full(n, np.nan), sxy, 0, np.zeros(n, dtype=int))
            elif m == CompensationMethod.paper.value:
                results[m] = self._paper(st, obs, raw, sigma_raw, refs_ok, motion, events)
            else:
                results[m] = self._full_pose(st, obs, c, sig, refs_ok, valid, motion, events)
        self._haze(st, c, valid, results[self.primary][0], events)
        if st.haze_on:
            base |= int(DispFlag.HAZE)
        for m in self.methods:
            self._emit(st, obs, m, raw, valid, base, results[m], disp)

    def _frame_corners(
        self, st: _UnitState, obs: FrameObservations, state: list[str]
    ) -> tuple[NDArray[np.bool_], F64, F64]:
        """Usable mask, corners and cleaned uncertainties ``(n, 2, 2)`` of the unit's targets (NaN if unusable)."""
        n = len(st.ids)
        valid = np.array([s == "ok" or (s == "doubtful" and self.use_doubtful) for s in state])
        c = np.full((n, 2, 2), np.nan)
        sig = np.full((n, 2, 2), np.nan)
        for k, tid in enumerate(st.ids):
            if valid[k]:
                c[k] = obs.targets[tid].corners_xy_px
                sig[k] = obs.targets[tid].sigma_xy_px
        return valid, c, fullpose.clean_sigma_px(sig)

    @staticmethod
    def _uncorrected(st: _UnitState, c: F64, sig: F64) -> tuple[F64, F64]:
        """Eq. 2 and its uncertainty (current and datum image noise), ``(n, 2)`` mm each."""
        raw = scale.uncorrected_displacement_mm(scale.target_centre_xy_px(c), st.centre_ref, st.s_mm_per_px)
        sc_cur = np.sqrt(np.sum(sig**2, axis=1)) / 2.0
        sc_ref = np.sqrt(np.sum(st.sigma_ref**2, axis=1)) / 2.0
        return raw, st.s_mm_per_px[:, None] * np.sqrt(sc_cur**2 + sc_ref**2)

    @staticmethod
    def _usable_references(st: _UnitState, valid: NDArray[np.bool_], events: list[Event]) -> list[int]:
        refs_ok = [k for k in range(st.n_ref) if valid[k]]
        if len(refs_ok) < 2 and not st.missing_reported:
            events.append(
                ("reference_missing", st.unit.id, f"unit {st.unit.id}: only {len(refs_ok)} usable reference(s)")
            )
            st.missing_reported = True
        elif len(refs_ok) >= 2:
            st.missing_reported = False
        return refs_ok

    def _emit(
        self,
        st: _UnitState,
        obs: FrameObservations,
        method: str,
        raw: F64,
        valid: NDArray[np.bool_],
        base: NDArray[np.int_],
        result: _MethodResult,
        disp: list[Displacement],
    ) -> None:
        """One :class:`Displacement` per target of the unit for ``method``."""
        d_mm, s_mm, dz_mm, sxy, uflags, tflags = result
        ok = valid & np.all(np.isfinite(d_mm), axis=1)
        flags = base | uflags | tflags
        if method != CompensationMethod.none.value:
            with np.errstate(invalid="ignore"):
                large = ok & (np.fmax(s_mm[:, 0], s_mm[:, 1]) > self.large_sigma_mm)
            flags = np.where(large, flags | int(DispFlag.LARGE_UNCERTAINTY), flags)
        raw_l, d_l, s_l, dz_l, sxy_l = raw.tolist(), d_mm.tolist(), s_mm.tolist(), dz_mm.tolist(), sxy.tolist()
        nan = float("nan")
        for k, tid in enumerate(st.ids):
            good = bool(ok[k])
            disp.append(
                Displacement(
                    seq=obs.seq,
                    t_capture_ns=obs.t_capture_ns,
                    target_id=tid,
                    unit_id=st.unit.id,
                    role=self._role[tid],
                    method=method,
                    raw_dx_mm=raw_l[k][0],
                    raw_dy_mm=raw_l[k][1],
                    dx_mm=d_l[k][0] if good else nan,
                    dy_mm=d_l[k][1] if good else nan,
                    dz_mm=dz_l[k] if good else nan,
                    sigma_dx_mm=s_l[k][0] if good else nan,
                    sigma_dy_mm=s_l[k][1] if good else nan,
                    scale_x_mm_per_px=sxy_l[k][0],
                    scale_y_mm_per_px=sxy_l[k][1],
                    flags=int(flags[k]),
                )
            )

    # ------------------------------------------------------------------ methods
    def _paper(
        self,
        st: _UnitState,
        obs: FrameObservations,
        raw: F64,
        sigma_raw: F64,
        refs_ok: list[int],
        motion: list[CameraMotion],
        events: list[Event],
    ) -> _MethodResult:
        n = len(st.ids)
        nan2 = np.full((n, 2), np.nan)
        sxy = np.column_stack([st.s_mm_per_px] * 2)
        tflags = np.zeros(n, dtype=int)
        k_px = np.full(2, np.nan)
        delta = np.full(2, np.nan)
        out: _MethodResult
        if len(refs_ok) < 2:
            out = (nan2, nan2, np.full(n, np.nan), sxy, int(DispFlag.REFERENCE_MISSING), tflags)
        else:
            key = tuple(refs_ok)
            op = st.paper_ops.get(key)
            if op is None:  # the operator depends only on the datum and the usable references
                try:
                    op = paper.paper_operator(st.s_mm_per_px, st.gain, refs_ok, self.degenerate_ratio, st.unit.id)
                except paper.DegenerateUnitError as exc:
                    op = str(exc)
                st.paper_ops[key] = op
            if isinstance(op, str):
                if not st.degenerate_reported:
                    events.append(("degenerate_unit", st.unit.id, f"paper method: {op}"))
                    st.degenerate_reported = True
                out = (nan2, nan2, np.full(n, np.nan), sxy, int(DispFlag.DEGENERATE_UNIT), tflags)
            else:
                m_mm, k_all, delta_all = paper.apply_paper(op, raw)
                sm = paper.paper_sigma_from_operator(op, np.where(np.isfinite(sigma_raw), sigma_raw, 0.0))
                k_px, delta = k_all[0], delta_all[0]
                out = (m_mm[0], sm, np.full(n, np.nan), sxy, 0, tflags)
        motion.append(
            CameraMotion(
                seq=obs.seq,
                t_capture_ns=obs.t_capture_ns,
                unit_id=st.unit.id,
                method="paper",
                delta_x_mm=float(delta[0]),
                delta_y_mm=float(delta[1]),
                delta_z_mm=float("nan"),
                rot_x_deg=float("nan"),
                rot_y_deg=float("nan"),
                rot_z_deg=float("nan"),
                k_x_px=float(k_px[0]),
                k_y_px=float(k_px[1]),
                reference_rms_px=float("nan"),
                tilt_estimate_deg=st.tilt_deg,
            )
        )
        return out

    def _full_pose(
        self,
        st: _UnitState,
        obs: FrameObservations,
        c: F64,
        sig: F64,
        refs_ok: list[int],
        valid: NDArray[np.bool_],
        motion: list[CameraMotion],
        events: list[Event],
    ) -> _MethodResult:
        n = len(st.ids)
        nan2 = np.full((n, 2), np.nan)
        tflags = np.zeros(n, dtype=int)
        uflags = 0
        d_mm, s_mm, dz = nan2, nan2, np.full(n, np.nan)
        est: fullpose.PoseEstimate | None = None
        if len(refs_ok) < 2:
            uflags = int(DispFlag.REFERENCE_MISSING)
        elif st.fp_degenerate:
            uflags = int(DispFlag.DEGENERATE_UNIT)
            if not st.degenerate_reported:
                events.append(("degenerate_unit", st.unit.id, f"unit {st.unit.id}, full pose: {st.fp_degenerate}"))
                st.degenerate_reported = True
        else:
            est, uflags = self._pose(st, c, sig, refs_ok, events)
            if est is not None:
                d_mm, s_mm, dz, tflags = self._targets(st, obs, est, c, sig, valid)
                for j in est.rejected:
                    tflags[refs_ok[j]] |= int(DispFlag.REFERENCE_DISAGREES)
        motion.append(self._pose_record(st, obs, est))
        return d_mm, s_mm, dz, st.sxy_mm_per_px, uflags, tflags

    def _pose(
        self, st: _UnitState, c: F64, sig: F64, refs_ok: list[int], events: list[Event]
    ) -> tuple[fullpose.PoseEstimate | None, int]:
        """The frame's pose under the selected model and the unit flags; None (+ ``POSE_FAILED``) when it failed.

        The 6-DoF pose is always solved: its residual is the consistency test and its roll / t_z feed the model
        selection (:mod:`bridgecam.compensate.modelselect`); the held model is then solved warm-started.
        """
        cam = self.camera
        R0, t0 = st.warm.get((), (np.eye(3), np.zeros(3)))
        full = fullpose.estimate_pose_robust(cam, st.points_m[refs_ok], c[refs_ok], sig[refs_ok], R0, t0)
        uflags = self._rejections(st, full, refs_ok, events)
        inconsistent = full.inconsistent or (
            len(refs_ok) == 2 and self._two_references_disagree(st, full, sig, refs_ok)
        )
        if not full.converged or inconsistent:
            if not st.pose_failed:
                why = (
                    "did not converge"
                    if not full.converged
                    else f"is inconsistent (chi2 {full.chi2:.1f}, dof {full.dof})"
                )
                events.append(("pose_failed", st.unit.id, f"unit {st.unit.id}: camera pose {why}: records are NaN"))
            st.pose_failed = True
            return None, uflags | int(DispFlag.POSE_FAILED)
        st.pose_failed = False
        st.warm[()] = (full.R_cam_from_world, full.t_cam_m)
        st.full = full
        held = self._held_components(st, full)
        est = full
        if held:
            R0, t0 = st.warm.get(held, (np.eye(3), np.zeros(3)))
            pts, obs, sg = st.points_m[refs_ok][full.used], c[refs_ok][full.used], sig[refs_ok][full.used]
            est = fullpose.estimate_pose(
                cam, pts.reshape(-1, 3), obs.reshape(-1, 2), sg.reshape(-1, 2), R0, t0, held=held
            )
            est.used, est.rejected = full.used, full.rejected
            if not est.converged:
                return None, uflags | int(DispFlag.POSE_FAILED)
            st.warm[held] = (est.R_cam_from_world, est.t_cam_m)
        if fullpose.ROLL not in held:
            uflags |= int(DispFlag.ROLL_ESTIMATED)
        if fullpose.TZ not in held:
            uflags |= int(DispFlag.TZ_ESTIMATED)
        return est, uflags

    @staticmethod
    def _two_references_disagree(st: _UnitState, full: fullpose.PoseEstimate, sig: F64, refs_ok: list[int]) -> bool:
        """Chi-square test of the two redundant degrees of freedom of a two-reference 6-DoF pose.

        The residual holds the datum's corner noise as well as the frame's; the chi-square of the fit (weighted by
        the frame's uncertainties only) is scaled by ``mean(sigma_frame^2) / mean(sigma_frame^2 + sigma_datum^2)``.
        """
        if full.dof <= 0:
            return False
        s2 = float(np.mean(sig[refs_ok] ** 2))
        scale = s2 / (s2 + float(np.mean(st.sigma_ref[refs_ok] ** 2)))
        return full.chi2 * scale > fullpose.chi2_limit(fullpose.OUTLIER_P, full.dof)

    def _held_components(self, st: _UnitState, full: fullpose.PoseEstimate) -> tuple[int, ...]:
        """Pose components held at 0 in this frame (``weak_components``; METHOD.md §4 model selection)."""
        mode = self.settings.weak_components
        if mode == "estimate":
            return ()
        if mode == "hold":
            return fullpose.HELD_COMPONENTS
        x = np.concatenate([fullpose.rotvec_from_rotation(full.R_cam_from_world), full.camera_centre_m])
        var, var_datum = np.diagonal(full.cov), np.diagonal(st.ref_pose_cov)
        held = []
        for k in fullpose.HELD_COMPONENTS:
            if not st.weak[k].update(float(x[k]), float(var[k]), float(var_datum[k])):
                held.append(k)
        return tuple(held)

    def _rejections(self, st: _UnitState, est: fullpose.PoseEstimate, refs_ok: list[int], events: list[Event]) -> int:
        """Events and flags for references the robust pose rejected (>= 3 references)."""
        rejected = {st.ids[refs_ok[j]] for j in est.rejected}
        for rid in sorted(rejected - st.disagreeing):
            events.append(
                ("reference_disagrees", rid, f"unit {st.unit.id}: reference {rid} disagrees with the others; rejected")
            )
        if est.inconsistent and "*" not in st.disagreeing:
            events.append(
                ("reference_disagrees", st.unit.id, f"unit {st.unit.id}: references inconsistent, none singled out")
            )
        if est.inconsistent:
            rejected.add("*")
        st.disagreeing = rejected
        return int(DispFlag.REFERENCE_DISAGREES) if rejected else 0

    def _targets(
        self,
        st: _UnitState,
        obs: FrameObservations,
        est: fullpose.PoseEstimate,
        c: F64,
        sig: F64,
        valid: NDArray[np.bool_],
    ) -> tuple[F64, F64, F64, NDArray[np.int_]]:
        """Every usable target's displacement under the pose: ``d_mm (n, 2)``, ``sigma (n, 2)``, ``dz_mm (n,)``,
        target flags; ``d_z`` is solved for the targets the out-of-plane setting selects."""
        n = len(st.ids)
        idx = np.flatnonzero(valid)
        R, t, P = est.R_cam_from_world, est.t_cam_m, st.points_m[idx]
        mode = self.out_of_plane
        d, cov = fullpose.solve_target_displacement(self.camera, R, t, P, c[idx], sig[idx], est.cov, mode is True)
        dz_on = np.full(len(idx), mode is True)
        if mode == "auto":
            d, cov, dz_on = self._filtered_out_of_plane(st, obs, idx, est, c, sig, d, cov)
        elif dz_on.any() and self.out_of_plane_window_s > 0:
            d, cov = self._smoothed_out_of_plane(st, obs, idx, d, cov, est, c, sig)
        # the datum's own noise: for a filtered d_z its offset is inside the filter's variance (a state)
        ref_cov = np.where(
            (dz_on & (mode is True))[:, None, None],
            self._ref_cov(st, est.held, True)[idx],
            self._ref_cov(st, est.held, False)[idx],
        )
        cov = np.nan_to_num(cov) + np.nan_to_num(ref_cov)
        d_mm = np.full((n, 2), np.nan)
        s_mm = np.full((n, 2), np.nan)
        dz = np.full(n, np.nan)
        d_mm[idx] = d[:, :2] * 1e3
        s_mm[idx] = np.sqrt(np.stack([cov[:, 0, 0], cov[:, 1, 1]], axis=1)) * 1e3
        dz[idx] = np.where(dz_on, d[:, 2] * 1e3, np.nan)
        tflags = np.zeros(n, dtype=int)
        tflags[idx[dz_on]] |= int(DispFlag.DZ_ESTIMATED)
        return d_mm, s_mm, dz, tflags

    def _ref_cov(self, st: _UnitState, held: tuple[int, ...], dz: bool) -> F64:
        """Covariance the datum's own corner noise adds to every displacement, for one model (cached)."""
        key = (held, dz)
        cov = st.ref_cov_m2.get(key)
        if cov is None:
            refs = list(range(st.n_ref))
            cov = fullpose.reference_covariance(self.camera, st.points_m, st.sigma_ref, refs, dz, held=held)
            st.ref_cov_m2[key] = cov
        return cov

    def _pose_record(self, st: _UnitState, obs: FrameObservations, est: fullpose.PoseEstimate | None) -> CameraMotion:
        centre = est.camera_centre_m * 1e3 if est is not None else np.full(3, np.nan)
        rot = est.camera_rotation_deg if est is not None else np.full(3, np.nan)
        return CameraMotion(
            seq=obs.seq,
            t_capture_ns=obs.t_capture_ns,
            unit_id=st.unit.id,
            method="full_pose",
            delta_x_mm=float(centre[0]),
            delta_y_mm=float(centre[1]),
            delta_z_mm=float(centre[2]),
            rot_x_deg=float(rot[0]),
            rot_y_deg=float(rot[1]),
            rot_z_deg=float(rot[2]),
            k_x_px=float("nan"),
            k_y_px=float("nan"),
            reference_rms_px=est.rms_px if est is not None else float("nan"),
            tilt_estimate_deg=st.tilt_deg,
        )

    # ------------------------------------------------------------------ helpers
    def _filtered_out_of_plane(
        self,
        st: _UnitState,
        obs: FrameObservations,
        idx: NDArray[np.intp],
        est: fullpose.PoseEstimate,
        c: F64,
        sig: F64,
        d: F64,
        cov: F64,
    ) -> tuple[F64, F64, NDArray[np.bool_]]:
        """``out_of_plane = "auto"``: each target's per-frame d_z feeds its Kalman filter
        (:mod:`bridgecam.compensate.dzfilter`); d_z is estimated (the filtered value, d_x and d_y re-solved under it)
        while the target moves: the likelihood ratio of a moving over a still target (``DzFilter.moving``) of a
        second filter, fed the d_z solved under the frame's 6-DoF pose (the target's own motion: under a held
        camera t_z, the camera's motion would show in every target's d_z). Else d_z is held at 0 (``d``, ``cov``:
        the held solution).

        The per-frame d_z depends on the pose model (a held camera t_z moves every target's d_z by the camera's
        motion): when the model selection changes the held components, the filters' states are moved by the frame's
        difference of the two models' per-frame d_z (:meth:`_model_shift`), so the series stays continuous. Where
        the filtered value is less certain than the per-frame one (its first frames), the latter is used.
        """
        cam, R, t, P = self.camera, est.R_cam_from_world, est.t_cam_m, st.points_m[idx]
        ci, si = c[idx], sig[idx]
        d3, cov3 = fullpose.solve_target_displacement(cam, R, t, P, ci, si, est.cov, True)
        var_datum_est = self._ref_cov(st, est.held, True)[idx, 2, 2]
        var_datum = var_datum_est.tolist()
        if est.held and st.full is not None:  # the target's own motion: d_z under the 6-DoF pose, for the detection
            full = st.full
            d6, cov6 = fullpose.solve_target_displacement(
                cam, full.R_cam_from_world, full.t_cam_m, P, ci, si, full.cov, True
            )
            y6, v6 = d6[:, 2].tolist(), cov6[:, 2, 2].tolist()
            vd6 = self._ref_cov(st, (), True)[idx, 2, 2].tolist()
        else:
            y6, v6, vd6 = d3[:, 2].tolist(), cov3[:, 2, 2].tolist(), var_datum
        t_s = obs.t_capture_ns * 1e-9
        t0_s = st.datum.t_capture_ns * 1e-9 if st.datum is not None else t_s
        n = len(idx)
        on, filt = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        zf, vf = np.zeros(n), np.zeros(n)
        dz_l, var_l = d3[:, 2].tolist(), cov3[:, 2, 2].tolist()
        if st.dz_held is not None and st.dz_held != est.held and st.dz_filters:
            self._model_shift(st, est, idx, ci, si, d3[:, 2], cov3[:, 2, 2])
        st.dz_held = est.held
        for j, k in enumerate(idx.tolist()):
            tid = st.ids[k]
            f = st.dz_filters.get(tid)
            if f is None:
                f = st.dz_filters[tid] = dzfilter.DzFilter(t0_s, var_datum[j])
            zf[j], vf[j] = f.update(t_s, dz_l[j], var_l[j])
            g = st.dz_detect.get(tid)
            if g is None:
                g = st.dz_detect[tid] = dzfilter.DzFilter(t0_s, vd6[j])
            g.update(t_s, y6[j], v6[j])
            on[j] = f.n_updates > 0 and g.moving
            filt[j] = vf[j] < (cov3[j, 2, 2] + var_datum_est[j]) * f.noise_scale
        use = on & filt
        d, cov = d.copy(), cov.copy()
        if use.any():
            d_s, cov_s = fullpose.solve_target_displacement(
                cam, R, t, P[use], ci[use], si[use], est.cov, True, dz_fixed_m=zf[use], dz_var_m2=vf[use]
            )
            d[use], cov[use] = d_s, cov_s
        raw = on & ~filt
        d[raw], cov[raw] = (
            d3[raw],
            cov3[raw] + self._ref_cov(st, est.held, True)[idx[raw]] - self._ref_cov(st, est.held, False)[idx[raw]],
        )
        return d, cov, on

    def _model_shift(
        self,
        st: _UnitState,
        est: fullpose.PoseEstimate,
        idx: NDArray[np.intp],
        ci: F64,
        si: F64,
        dz_new: F64,
        var_new: F64,
    ) -> None:
        """Move the d_z filters from the series of the previous pose model (``st.dz_held``) to this frame's one."""
        old = st.dz_held if st.dz_held is not None else ()
        refs = [k for k in range(st.n_ref) if k in set(idx.tolist())]
        rows = [int(np.flatnonzero(idx == k)[0]) for k in refs]
        R0, t0 = st.warm.get(old, (est.R_cam_from_world, est.t_cam_m))
        pose = fullpose.estimate_pose(
            self.camera,
            st.points_m[refs].reshape(-1, 3),
            ci[rows].reshape(-1, 2),
            si[rows].reshape(-1, 2),
            R0,
            t0,
            held=old,
        )
        if not pose.converged:
            return
        d_old, cov_old = fullpose.solve_target_displacement(
            self.camera, pose.R_cam_from_world, pose.t_cam_m, st.points_m[idx], ci, si, pose.cov, True
        )
        for j, k in enumerate(idx.tolist()):
            f = st.dz_filters.get(st.ids[k])
            step = float(dz_new[j] - d_old[j, 2])
            if f is not None and math.isfinite(step):
                # nested least squares: the variance of the difference of the two models' estimates is the
                # difference of their variances
                f.shift(step, abs(float(var_new[j]) - float(cov_old[j, 2, 2])))

    def _smoothed_out_of_plane(
        self,
        st: _UnitState,
        obs: FrameObservations,
        idx: NDArray[np.intp],
        d: F64,
        cov: F64,
        est: fullpose.PoseEstimate,
        c: F64,
        sig: F64,
    ) -> tuple[F64, F64]:
        """``out_of_plane = true`` with a window: replace the per-frame d_z by its causal local-linear fit over
        ``out_of_plane_window_s``; re-solve d_x, d_y."""
        t_s = obs.t_capture_ns * 1e-9
        dz_s = np.full(len(idx), np.nan)
        var_s = np.full(len(idx), np.nan)
        dz_l, var_l = d[:, 2].tolist(), cov[:, 2, 2].tolist()
        for j, k in enumerate(idx):
            tid = st.ids[k]
            h = st.dz_hist.get(tid)
            if h is None:
                h = st.dz_hist[tid] = _DzHistory()
            h.append(t_s, dz_l[j], var_l[j], t_s - self.out_of_plane_window_s)
            dz_s[j], var_s[j] = smooth_dz(h.rows(), t_s)
        ok = np.isfinite(dz_s)
        if not np.any(ok):
            return d, cov
        dz_s[~ok] = d[~ok, 2]
        var_s[~ok] = cov[~ok, 2, 2]
        return fullpose.solve_target_displacement(
            self.camera,
            est.R_cam_from_world,
            est.t_cam_m,
            st.points_m[idx],
            c[idx],
            sig[idx],
            est.cov,
            True,
            dz_fixed_m=dz_s,
            dz_var_m2=var_s,
        )

    def _haze(self, st: _UnitState, c: F64, valid: NDArray[np.bool_], primary_mm: F64, events: list[Event]) -> None:
        nr = st.n_ref
        jit = st.s_mm_per_px[:nr, None] * ((c[:nr, 1] - c[:nr, 0]) - st.sep_ref[:nr]) / np.sqrt(2.0)
        row = np.concatenate([jit, primary_mm[:nr]], axis=1)  # (n_ref, 4)
        row[~valid[:nr]] = np.nan
        st.haze_buf[st.haze_next] = row.reshape(-1)
        st.haze_next = (st.haze_next + 1) % len(st.haze_buf)
        st.haze_count = min(st.haze_count + 1, len(st.haze_buf))
        if st.haze_count < max(3, self.haze_window // 2):
            return
        arr = st.haze_buf[: st.haze_count]
        fin = np.isfinite(arr)
        if fin.all():
            stds = arr.std(axis=0).tolist()
        else:
            cols = np.flatnonzero(fin.sum(axis=0) >= 3)
            stds = [float(np.std(arr[fin[:, j], j])) for j in cols]
        metric = max(stds) if stds else float("nan")
        on = bool(np.isfinite(metric) and metric > self.haze_threshold_mm)
        if on and not st.haze_on:
            events.append(
                (
                    "haze",
                    st.unit.id,
                    f"unit {st.unit.id}: reference jitter {metric:.3f} mm > {self.haze_threshold_mm:g} mm",
                )
            )
        elif st.haze_on and not on:
            events.append(("haze_cleared", st.unit.id, f"unit {st.unit.id}: reference jitter back to {metric:.3f} mm"))
        st.haze_on = on

    @staticmethod
    def _target_flag(state: str) -> DispFlag:
        if state == "lost":
            return DispFlag.TARGET_LOST
        if state == "doubtful":
            return DispFlag.TARGET_DOUBTFUL
        return DispFlag.OK

    def _nan_record(self, obs: FrameObservations, st: _UnitState, tid: str, method: str, flags: int) -> Displacement:
        nan = float("nan")
        return Displacement(
            seq=obs.seq,
            t_capture_ns=obs.t_capture_ns,
            target_id=tid,
            unit_id=st.unit.id,
            role=self._role[tid],
            method=method,
            raw_dx_mm=nan,
            raw_dy_mm=nan,
            dx_mm=nan,
            dy_mm=nan,
            dz_mm=nan,
            sigma_dx_mm=nan,
            sigma_dy_mm=nan,
            scale_x_mm_per_px=nan,
            scale_y_mm_per_px=nan,
            flags=flags,
        )
