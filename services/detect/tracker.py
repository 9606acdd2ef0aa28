"""Follow every target of a site from frame to frame and localise its two X-corners (DESIGN.md: detect).

Per target: acquire (configured search region / approximate position, else the whole frame), then track with a
constant-velocity prediction and one batched, warm-started corner fit of all targets' corners
(:func:`.xcorner.fit_xcorner_patches`). A fit that fails, or gives corners whose spacing, polarity or baseline
disagree with the reference, triggers a search of a larger region (:func:`.acquire.acquire_target`) and a
refit, so a jump of tens of pixels is survived. A target that is not found is LOST (NaN, never the last value)
and searched for in every following frame; a target whose prediction leaves the image is OUT_OF_IMAGE; a
located target below the quality thresholds of ``site.detect`` is DOUBTFUL.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bridgecam.detect.acquire import acquire_target, candidate_pairs, find_all_targets
from bridgecam.detect.frameview import FrameShapeError, FrameView, FullFrame, RoiFrame
from bridgecam.detect.xcorner import (
    MIN_CONTRAST_DN,
    CornerFit,
    auto_half_window_px,
    fit_xcorner_patches,
    image_full_scale_dn,
    noise_model_from_fit,
    quantum_of,
)
from bridgecam.schemas.site import DetectConfig, SiteConfig, TargetConfig
from bridgecam.schemas.types import FrameObservations, TargetObservation, TargetStatus

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)

SPACING_TOLERANCE = 0.2  # corner spacing must stay within 20 % of the reference spacing
MAX_BASELINE_TURN_RAD = math.radians(10.0)  # baseline direction change vs the reference
APPROX_SEARCH_HALF_PX = 300  # half-size of the first search around approx_xy_px when no region is configured
APPROX_TOLERANCE_PX = 30.0  # how far an installer's approximate position may be off
APPROX_GATE_PX = 120.0  # a plate farther than this (or 1.5 spacings) from the approximate position is not the target
SIZE_TOLERANCE = 0.35  # a plate's corner spacing within +-35 % of the one expected from distance_m
MAX_LOCATED_SIGMA_PX = 1.0  # a fit with a larger uncertainty is not a located corner at all
_VELOCITY_GAIN = 0.7  # weight of the newest velocity measurement (alpha-beta style smoothing)
_NOISE_GAIN = 0.1  # weight of the newest frame in the running level-dependent noise estimate
_PRED_ERR_GAIN = 0.2  # weight of the newest prediction error in its running estimate (ROI margin)
MAX_PREDICT_FRAMES = 30  # beyond this gap in frame numbers, predict the last position (no velocity)
ROI_MARGIN_PER_ERR = 6.0  # ROI margin per px of running prediction error (a 6-sigma-like allowance)
ROI_SETTLE_FRAMES = 8  # frames after an acquisition or a jump that keep the widest ROI margin


@dataclass
class _Track:
    cfg: TargetConfig
    status: TargetStatus = TargetStatus.NOT_ACQUIRED
    corners: F64 | None = None  # last located corners (2, 2)
    velocity: F64 = field(default_factory=lambda: np.zeros((2, 2)))  # px per frame
    last_seq: int | None = None
    ref_spacing_px: float | None = None
    ref_angle_rad: float | None = None
    fit: CornerFit | None = None  # last converged fit (warm start)
    search_region: tuple[int, int, int, int] | None = None  # region searched while lost / not acquired
    pred_err_px: float = 0.0  # running estimate of the constant-velocity prediction's error, px
    settled: int = 0  # frames tracked in a row since the last acquisition or jump

    @property
    def tracking(self) -> bool:
        return self.status in (TargetStatus.OK, TargetStatus.DOUBTFUL) and self.corners is not None


def _bbox_region(
    corners: F64, margin_x: float, margin_y: float, shape_hw: tuple[int, int]
) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) around the corners, clipped to the image."""
    x0 = int(math.floor(np.min(corners[:, 0]) - margin_x))
    x1 = int(math.ceil(np.max(corners[:, 0]) + margin_x)) + 1
    y0 = int(math.floor(np.min(corners[:, 1]) - margin_y))
    y1 = int(math.ceil(np.max(corners[:, 1]) + margin_y)) + 1
    x0, y0 = max(0, x0), max(0, y0)
    x1, y1 = min(shape_hw[1], x1), min(shape_hw[0], y1)
    return x0, y0, max(0, x1 - x0), max(0, y1 - y0)


@dataclass(frozen=True)
class TrackerSettings:
    """What the tracker needs to know about a site: its targets, the detection settings and the camera geometry.

    ``targets`` uses ``id``, ``approx_xy_px``, ``search_region_px``, ``distance_m`` and ``pattern``; ``detect`` the
    ``[detect]`` table; ``focal_length_px`` turns a target's ``distance_m`` into its expected size in the image.
    """

    targets: tuple[TargetConfig, ...]
    detect: DetectConfig
    width_px: int
    height_px: int
    focal_length_px: float
    camera_id: str = "cam0"

    @staticmethod
    def from_site(site: SiteConfig) -> TrackerSettings:
        cam = site.camera
        return TrackerSettings(
            targets=tuple(site.targets),
            detect=site.detect,
            width_px=int(cam.width_px),
            height_px=int(cam.height_px),
            focal_length_px=float(cam.focal_length_px),
            camera_id=cam.id,
        )


class Tracker:
    """Acquire and follow the targets of one camera (METHOD.md §1, §6).

    Parameters
    ----------
    settings : TrackerSettings (or a SiteConfig, reduced to one with :meth:`TrackerSettings.from_site`)
    """

    def __init__(self, settings: TrackerSettings | SiteConfig) -> None:
        if isinstance(settings, SiteConfig):
            settings = TrackerSettings.from_site(settings)
        self.settings = settings
        self.shape_hw = (settings.height_px, settings.width_px)
        self.detect = settings.detect
        self._tracks: dict[str, _Track] = {t.id: _Track(cfg=t) for t in settings.targets}
        self._full_scale: float | None = None  # full scale of the current frames (bit depth), DN
        self._full_scale_by_dtype: dict[str, float] = {}  # latched per pixel type
        self._dtype: str | None = None
        self._focal_px = settings.focal_length_px
        self._reasons: dict[str, str] = {}  # why a target is not acquired
        self._noise: tuple[float, float] | None = None  # running (read variance, shot gain) for the weighted fit

    # ------------------------------------------------------------------ public API
    def process(self, frame: FrameView | NDArray[np.generic], seq: int, t_capture_ns: int) -> FrameObservations:
        """Locate every target in one frame.

        Parameters
        ----------
        frame : FrameView (FullFrame / RoiFrame) or a bare 2-D image (wrapped in FullFrame).
        seq : frame sequence number (the constant-velocity prediction scales with its increments).
        t_capture_ns : capture time stamp, passed through.

        Raises
        ------
        FrameShapeError : the frame's size differs from the camera's, or it is not a 2-D image.
        FrameDtypeError : unsupported pixel type.
        """
        if not isinstance(frame, FullFrame) and isinstance(frame, np.ndarray):
            frame = FullFrame(frame)
        if not isinstance(frame, FrameView):
            raise FrameShapeError(f"expected a FrameView or a 2-D image, got {type(frame).__name__}")
        if tuple(frame.shape_hw) != self.shape_hw:
            raise FrameShapeError(
                f"frame is {frame.shape_hw[1]}x{frame.shape_hw[0]} px but camera "
                f"'{self.settings.camera_id}' is {self.shape_hw[1]}x{self.shape_hw[0]} px"
            )
        self._update_full_scale(frame)
        obs: dict[str, TargetObservation] = {}
        tracked = [tr for tr in self._tracks.values() if tr.tracking]
        self._track_batch(frame, seq, tracked, obs)
        pending = []
        for tr in self._tracks.values():
            if tr.cfg.id in obs:
                continue
            if tr.status is TargetStatus.NOT_ACQUIRED and tr.corners is None and self._has_hint(tr):
                pending.append(tr)
            else:
                self._search(frame, seq, tr, obs)
        self._acquire_pending(frame, seq, pending, obs)
        self._auto_acquire(frame, seq, obs)
        for tr in self._tracks.values():
            if tr.cfg.id not in obs:  # not found anywhere
                obs[tr.cfg.id] = TargetObservation(tr.cfg.id, tr.status)
        ordered = {t.id: obs[t.id] for t in self.settings.targets}
        return FrameObservations(seq=seq, t_capture_ns=t_capture_ns, targets=ordered)

    def rois(self) -> list[tuple[str, int, int, int, int]]:
        """Regions ``(target_id, x0, y0, w, h)`` wanted from capture for the next frame (clipped to the image).

        A tracked target asks for its two corner-fit windows around the predicted corners plus a margin (one
        region per corner; capture merges overlapping ones). The margin adapts: the widest, ``roi_margin_px``,
        for :data:`ROI_SETTLE_FRAMES` frames after an acquisition or a jump; then
        ``ROI_MARGIN_PER_ERR`` times the running prediction error, at least ``roi_min_margin_px``. A lost
        target asks for its search region; a target never acquired and without a configured position for the
        whole frame.
        """
        out: list[tuple[str, int, int, int, int]] = []
        for tr in self._tracks.values():
            if tr.tracking and tr.corners is not None and tr.ref_spacing_px is not None:
                pred = tr.corners + tr.velocity
                m = self._half_window(tr.ref_spacing_px) + 2 + self.roi_margin_px(tr.cfg.id)
                for c in range(2):
                    region = _bbox_region(pred[c : c + 1], m, m, self.shape_hw)
                    if region[2] > 0 and region[3] > 0:
                        out.append((tr.cfg.id, *region))
                continue
            region = self._search_region(tr)
            if region[2] > 0 and region[3] > 0:
                out.append((tr.cfg.id, *region))
        return out

    def roi_margin_px(self, target_id: str) -> int:
        """The ROI margin (px) beyond the fit windows that target ``target_id`` asks for now (see :meth:`rois`)."""
        tr = self._tracks[target_id]
        wide, narrow = self.detect.roi_margin_px, min(self.detect.roi_min_margin_px, self.detect.roi_margin_px)
        if tr.settled < ROI_SETTLE_FRAMES:
            return int(wide)
        return int(min(wide, max(narrow, math.ceil(ROI_MARGIN_PER_ERR * tr.pred_err_px))))

    def state(self) -> dict[str, str]:
        """Current status name of every target."""
        return {tid: tr.status.name for tid, tr in self._tracks.items()}

    # ------------------------------------------------------------------ first acquisition (matching)
    def expected_spacing_px(self, cfg: TargetConfig) -> float | None:
        """Corner spacing (px) a target should show from its ``distance_m`` and the camera's focal length.

        Plates face the camera (METHOD.md §1): ``f_px * D / distance``; the sensor tilt changes it by a few %.
        None when the distance is not configured.
        """
        if cfg.distance_m is None:
            return None
        return self._focal_px * cfg.pattern.corner_spacing_mm / (float(cfg.distance_m) * 1000.0)

    def reasons(self) -> dict[str, str]:
        """Why each target that is not acquired is not (ambiguous match, no plate of the expected size, ...)."""
        return dict(self._reasons)

    def _set_reason(self, tr: _Track, reason: str | None) -> None:
        tid = tr.cfg.id
        if reason is None:
            self._reasons.pop(tid, None)
        elif self._reasons.get(tid) != reason:
            log.warning("target %s not acquired: %s", tid, reason)
            self._reasons[tid] = reason

    def _claimed(self, corners: F64, obs: dict[str, TargetObservation], spacing_px: float) -> str | None:
        """The id of a target located in this frame on (about) the same plate, or None."""
        for tid, o in obs.items():
            if o.usable and float(np.min(np.hypot(*(o.corners_xy_px - corners).T))) < 0.5 * spacing_px:
                return tid
        return None

    def _plates_for(
        self, frame: FrameView, tr: _Track, obs: dict[str, TargetObservation]
    ) -> tuple[list[tuple[float, F64]], str | None]:
        """Unclaimed plates of a plausible size in a target's search region: ``[(cost_px, corners)]``, best first.

        Cost: distance of the plate centre from the configured approximate position (px); without one, the size
        mismatch ``|ln(d / d_expected)|`` (or 0 when no distance is configured either).
        """
        expected = self.expected_spacing_px(tr.cfg)
        region = self._search_region(tr)
        got = frame.get(*region)
        if got is None or min(got[0].shape) < 16:
            return [], "search region outside the frame"
        img, origin = got
        pairs = candidate_pairs(
            img, expected, origin_xy_px=origin, min_contrast_dn=self.detect.min_contrast_dn * self.dn_scale
        )
        if not pairs:
            return [], "no target found in the search region"
        approx = None if tr.cfg.approx_xy_px is None else np.asarray(tr.cfg.approx_xy_px, dtype=np.float64)
        out: list[tuple[float, F64]] = []
        n_size = n_near = 0
        for _score, c in pairs:
            d = float(np.hypot(*(c[1] - c[0])))
            size_err = abs(math.log(d / expected)) if expected is not None else 0.0
            if size_err > math.log(1.0 + SIZE_TOLERANCE):
                continue
            n_size += 1
            cost = float(np.hypot(*(c.mean(axis=0) - approx))) if approx is not None else size_err
            if approx is not None and cost > max(APPROX_GATE_PX, 1.5 * d):
                continue  # too far from the configured position to be this target
            n_near += 1
            if self._claimed(c, obs, d) is not None:
                continue
            out.append((cost, c))
        out.sort(key=lambda t: t[0])
        if not out:
            size = f" ({expected:.0f} px spacing from distance_m)" if expected is not None else ""
            if n_size == 0:
                return [], f"no target of the expected size{size} in the search region"
            if n_near == 0:
                return [], f"no target of the expected size{size} near the approximate position"
            return [], "the plate at the approximate position is another target's"
        return out, None

    def _acquire_pending(
        self, frame: FrameView, seq: int, pending: list[_Track], obs: dict[str, TargetObservation]
    ) -> None:
        """First acquisition of targets with a configured position or region, never a swapped identity.

        Each target's plates are ranked (:meth:`_plates_for`). A target takes its best plate only when the match
        is clear: with an approximate position, the next plate is at least ``2 * APPROX_TOLERANCE_PX`` farther
        (installer positions are off by up to ``APPROX_TOLERANCE_PX``); without one, it is the only plate of the
        expected size in the region; and no other pending target wants the same plate as clearly. Otherwise the
        target stays NOT_ACQUIRED, with the reason in :meth:`reasons` and the log; a plate claimed by a target
        acquired in this frame is excluded in the next frame, so a clear neighbour is then taken.
        """
        choice: dict[str, tuple[float, F64, bool]] = {}
        for tr in pending:
            plates, why = self._plates_for(frame, tr, obs)
            if not plates:
                self._set_reason(tr, why)
                continue
            cost, c = plates[0]
            if len(plates) > 1:
                margin = 2.0 * APPROX_TOLERANCE_PX if tr.cfg.approx_xy_px is not None else math.inf
                clear = plates[1][0] - cost >= margin
            else:
                clear = True
            if not clear:
                n = len(plates)
                what = "approximate position" if tr.cfg.approx_xy_px is not None else "expected size and region"
                self._set_reason(
                    tr, f"ambiguous: {n} plates match its {what} (the nearest {plates[1][0] - cost:.0f} px apart)"
                )
                continue
            choice[tr.cfg.id] = (cost, c, clear)
        for tr in pending:
            if tr.cfg.id not in choice:
                continue
            cost, c, _ = choice[tr.cfg.id]
            rivals = [
                tid for tid, (k, c2, _) in choice.items()
                if tid != tr.cfg.id and float(np.max(np.hypot(*(c2 - c).T))) < 0.5 * float(np.hypot(*(c[1] - c[0])))
            ]  # fmt: skip
            if rivals:
                self._set_reason(tr, f"ambiguous: the same plate is the best match of {', '.join(sorted(rivals))}")
                continue
            f = self._fit_region(frame, tr, c, None)
            if not self._consistent(tr, f, None):
                self._set_reason(tr, "the corner fit failed on the matched plate")
                continue
            self._set_reason(tr, None)
            log.info("target %s acquired at %s", tr.cfg.id, np.round(f.xy_px, 1).tolist())
            self._accept(tr, f, seq, obs, jumped=True)

    # ------------------------------------------------------------------ internals
    def _update_full_scale(self, frame: FrameView) -> None:
        """Latch the frames' full scale (8-bit, 10/12/16-bit, float in [0, 1]) from the pixel type and values.

        The largest full scale seen so far per pixel type is kept (a dark frame does not lower it). When the
        pixel type changes, the warm starts and the noise estimate (in the old units) are dropped.
        """
        if isinstance(frame, FullFrame):
            arrays = [frame.image]
        elif isinstance(frame, RoiFrame):
            arrays = [a for _, _, a in frame.crops]
        else:
            arrays = []
        if not arrays:
            return
        dtype = arrays[0].dtype.str
        fs = max(image_full_scale_dn(a) for a in arrays)
        if dtype != self._dtype:
            if self._dtype is not None:
                log.info("pixel type changed from %s to %s", self._dtype, dtype)
                self._noise = None
                for tr in self._tracks.values():
                    tr.fit = None
            self._dtype = dtype
        self._full_scale_by_dtype[dtype] = max(self._full_scale_by_dtype.get(dtype, 0.0), fs)
        self._full_scale = self._full_scale_by_dtype[dtype]

    @property
    def dn_scale(self) -> float:
        """Factor from the configured 8-bit DN thresholds to the frames' units (1 for 8-bit, 1/255 for [0, 1])."""
        return (255.0 if self._full_scale is None else self._full_scale) / 255.0

    def _fit_kw(self) -> dict[str, object]:
        fs = 255.0 if self._full_scale is None else self._full_scale
        return {
            "censor_dn": (0.0, fs),
            "min_contrast_dn": MIN_CONTRAST_DN * self.dn_scale,
            "noise_model": self._noise,
            "quantum_dn": None if self._dtype is None else quantum_of(self._dtype),
        }

    def _update_noise(self, fit: CornerFit) -> None:
        est = noise_model_from_fit(fit)
        if est is None:
            return
        if self._noise is None:
            self._noise = est
        else:
            k = _NOISE_GAIN
            self._noise = ((1 - k) * self._noise[0] + k * est[0], (1 - k) * self._noise[1] + k * est[1])

    def _half_window(self, spacing_px: float) -> int:
        if self.detect.half_window_px is not None:
            return int(self.detect.half_window_px)
        return auto_half_window_px(spacing_px)

    def _track_batch(self, frame: FrameView, seq: int, tracks: list[_Track], obs: dict[str, TargetObservation]) -> None:
        """Predict, then fit every tracked target's corners in one batch per window size."""
        if not tracks:
            return
        groups: dict[int, list[tuple[_Track, F64]]] = {}
        H, W = self.shape_hw
        for tr in tracks:
            assert tr.corners is not None and tr.ref_spacing_px is not None
            pred = _predict(tr, seq)
            R = self._half_window(tr.ref_spacing_px)
            if (
                np.any(pred[:, 0] < R)
                or np.any(pred[:, 0] > W - 1 - R)
                or np.any(pred[:, 1] < R)
                or np.any(pred[:, 1] > H - 1 - R)
            ):
                self._set_out_of_image(tr, pred, obs)
                continue
            groups.setdefault(R, []).append((tr, pred))
        for R, items in groups.items():
            size = 2 * R + 1
            n = 2 * len(items)
            patches = np.empty((n, size, size))
            origins = np.empty((n, 2), dtype=np.int64)
            valid = np.zeros(n, dtype=bool)
            guesses = np.empty((n, 2))
            inits: list[CornerFit] = []
            for k, (tr, pred) in enumerate(items):
                inits.append(tr.fit if tr.fit is not None and len(tr.fit) == 2 else CornerFit.empty(2))
                for c in range(2):
                    i = 2 * k + c
                    o = np.rint(pred[c]).astype(np.int64) - R
                    origins[i] = o
                    guesses[i] = pred[c]
                    got = frame.get(int(o[0]), int(o[1]), size, size)
                    if got is not None and got[0].shape == (size, size):
                        patches[i] = got[0]
                        valid[i] = True
                    else:
                        patches[i] = 0.0
            fit = fit_xcorner_patches(
                patches, origins, guesses, init=CornerFit.concatenate(inits), valid=valid, **self._fit_kw()
            )
            self._update_noise(fit)
            for k, (tr, pred) in enumerate(items):
                f = fit.take([2 * k, 2 * k + 1])
                if self._consistent(tr, f, pred):
                    self._accept(tr, f, seq, obs, jumped=False)
                else:
                    self._jump_search(frame, seq, tr, pred, obs)

    def _consistent(self, tr: _Track, f: CornerFit, pred: F64 | None) -> bool:
        """Both corners converged, left -1 / right +1 polarity, spacing and baseline as at acquisition."""
        if not np.all(f.converged) or f.polarity[0] != -1 or f.polarity[1] != 1:
            return False
        # a flat (occluded) window can "converge" to a vanishing corner: demand a real contrast and a finite,
        # sub-pixel uncertainty (DOUBTFUL is for located corners of poor quality, not for absent ones)
        if np.any(f.contrast_dn < 0.5 * self.detect.min_contrast_dn * self.dn_scale):
            return False
        if not np.all(f.sigma_xy_px < MAX_LOCATED_SIGMA_PX):
            return False
        v = f.xy_px[1] - f.xy_px[0]
        d = float(np.hypot(v[0], v[1]))
        if tr.ref_spacing_px is not None and abs(d - tr.ref_spacing_px) > SPACING_TOLERANCE * tr.ref_spacing_px:
            return False
        if tr.ref_angle_rad is not None:
            turn = abs((math.atan2(v[1], v[0]) - tr.ref_angle_rad + math.pi) % (2 * math.pi) - math.pi)
            if turn > MAX_BASELINE_TURN_RAD:
                return False
        if pred is not None and tr.ref_spacing_px is not None:
            # the fit may not wander off to a different structure (it cannot leave its window anyway)
            gate = max(0.25 * tr.ref_spacing_px, float(self._half_window(tr.ref_spacing_px)))
            if float(np.max(np.hypot(*(f.xy_px - pred).T))) > gate:
                return False
        return True

    def _fit_region(self, frame: FrameView, tr: _Track, corners: F64, init: CornerFit | None) -> CornerFit:
        """Fit two corners on the frame (windows fetched one by one; used after acquisition)."""
        D = float(np.hypot(*(corners[1] - corners[0]))) if tr.ref_spacing_px is None else tr.ref_spacing_px
        R = self._half_window(D)
        size = 2 * R + 1
        patches = np.zeros((2, size, size))
        origins = np.rint(corners).astype(np.int64) - R
        valid = np.zeros(2, dtype=bool)
        for c in range(2):
            got = frame.get(int(origins[c, 0]), int(origins[c, 1]), size, size)
            if got is not None and got[0].shape == (size, size):
                patches[c] = got[0]
                valid[c] = True
        fit = fit_xcorner_patches(patches, origins, corners, init=init, max_iter=20, valid=valid, **self._fit_kw())
        # recentre once if the fit moved off its window centre (acquisition positions are rough)
        if np.all(fit.converged) and np.any(np.abs(fit.xy_px - (origins + R)) > 1.0):
            return self._fit_region_once(frame, fit, R)
        return fit

    def _fit_region_once(self, frame: FrameView, prev: CornerFit, R: int) -> CornerFit:
        size = 2 * R + 1
        origins = np.rint(prev.xy_px).astype(np.int64) - R
        patches = np.zeros((2, size, size))
        valid = np.zeros(2, dtype=bool)
        for c in range(2):
            got = frame.get(int(origins[c, 0]), int(origins[c, 1]), size, size)
            if got is not None and got[0].shape == (size, size):
                patches[c] = got[0]
                valid[c] = True
        return fit_xcorner_patches(patches, origins, prev.xy_px, init=prev, max_iter=20, valid=valid, **self._fit_kw())

    def _acquire_in(
        self, frame: FrameView, tr: _Track, region: tuple[int, int, int, int], approx: F64 | None
    ) -> CornerFit | None:
        """Acquire in a region of the frame, refine, check consistency; the fit or None."""
        got = frame.get(*region)
        if got is None or min(got[0].shape) < 16:
            return None
        img, origin = got
        corners, _score = acquire_target(
            img,
            tr.ref_spacing_px,
            None,
            None if approx is None else (float(approx[0]), float(approx[1])),
            origin_xy_px=origin,
            min_contrast_dn=self.detect.min_contrast_dn * self.dn_scale,
            refine=False,
        )
        if corners is None:
            return None
        f = self._fit_region(frame, tr, corners, None)
        if not self._consistent(tr, f, None):
            return None
        return f

    def _jump_search(
        self, frame: FrameView, seq: int, tr: _Track, pred: F64, obs: dict[str, TargetObservation]
    ) -> None:
        assert tr.ref_spacing_px is not None
        m = tr.ref_spacing_px + self.detect.search_margin_px
        around = pred if tr.corners is None else np.vstack([pred, tr.corners])  # prediction and last position
        region = _bbox_region(around, m, m, self.shape_hw)
        f = self._acquire_in(frame, tr, region, pred.mean(axis=0))
        if f is not None and self._claimed(f.xy_px, obs, tr.ref_spacing_px) is not None:
            f = None  # another target's plate: never take over an identity
        if f is None:
            self._set_lost(tr, region, obs)
            return
        log.info("target %s re-located by search (jump of %.1f px)", tr.cfg.id, float(np.max(np.abs(f.xy_px - pred))))
        self._accept(tr, f, seq, obs, jumped=True)

    def _search_region(self, tr: _Track) -> tuple[int, int, int, int]:
        if tr.search_region is not None:
            return tr.search_region
        cfg = tr.cfg
        if cfg.search_region_px is not None:
            return tuple(int(v) for v in cfg.search_region_px)  # type: ignore[return-value]
        if cfg.approx_xy_px is not None:
            a = np.asarray(cfg.approx_xy_px, dtype=np.float64)[None]
            return _bbox_region(a, APPROX_SEARCH_HALF_PX, APPROX_SEARCH_HALF_PX, self.shape_hw)
        return (0, 0, self.shape_hw[1], self.shape_hw[0])

    def _has_hint(self, tr: _Track) -> bool:
        return tr.search_region is not None or tr.cfg.search_region_px is not None or tr.cfg.approx_xy_px is not None

    def _search(self, frame: FrameView, seq: int, tr: _Track, obs: dict[str, TargetObservation]) -> None:
        """Acquire a target that is not tracked (never acquired, lost or out of the image)."""
        if not self._has_hint(tr):
            return  # handled by the whole-frame acquisition
        region = self._search_region(tr)
        approx = None
        if tr.corners is not None:
            approx = tr.corners.mean(axis=0)
        elif tr.cfg.approx_xy_px is not None:
            approx = np.asarray(tr.cfg.approx_xy_px, dtype=np.float64)
        f = self._acquire_in(frame, tr, region, approx)
        if f is not None and self._claimed(f.xy_px, obs, float(np.hypot(*(f.xy_px[1] - f.xy_px[0])))) is not None:
            f = None  # another target's plate: never take over an identity
        if f is None:
            if tr.status is TargetStatus.OUT_OF_IMAGE:
                obs[tr.cfg.id] = TargetObservation(tr.cfg.id, TargetStatus.OUT_OF_IMAGE)
                return
            if tr.status is not TargetStatus.NOT_ACQUIRED:
                tr.status = TargetStatus.LOST
            obs[tr.cfg.id] = TargetObservation(tr.cfg.id, tr.status)
            return
        log.info("target %s acquired at %s", tr.cfg.id, np.round(f.xy_px, 1).tolist())
        self._accept(tr, f, seq, obs, jumped=True)

    def _auto_acquire(self, frame: FrameView, seq: int, obs: dict[str, TargetObservation]) -> None:
        """Whole-frame acquisition for targets with no configured position.

        Found targets not claimed by another track are assigned in configuration order, in reading order
        (columns one spacing wide from left to right, top to bottom within a column).
        """
        pending = [tr for tr in self._tracks.values() if tr.cfg.id not in obs and not self._has_hint(tr)]
        if not pending:
            return
        got = frame.get(0, 0, self.shape_hw[1], self.shape_hw[0])
        if got is None:
            return
        img, origin = got
        found = find_all_targets(img, None, min_contrast_dn=self.detect.min_contrast_dn * self.dn_scale, refine=False)
        taken = [tr.corners for tr in self._tracks.values() if tr.corners is not None and tr.cfg.id in obs]
        free: list[F64] = []
        for c in found:
            c = c + origin
            D = float(np.hypot(*(c[1] - c[0])))
            if any(float(np.min(np.hypot(*(c - t).T))) < 0.5 * D for t in taken if t is not None):
                continue
            free.append(c)
        # reading order: left to right by plate columns (one spacing wide), top to bottom within a column
        free.sort(key=lambda c: (round(float(c[:, 0].mean()) / float(np.hypot(*(c[1] - c[0])))), float(c[:, 1].mean())))
        sized = [tr for tr in pending if self.expected_spacing_px(tr.cfg) is not None]
        for tr in sized:  # a configured distance identifies a plate by its size, when only one fits
            exp = self.expected_spacing_px(tr.cfg)
            assert exp is not None
            fits = [
                k for k, c in enumerate(free)
                if abs(math.log(float(np.hypot(*(c[1] - c[0]))) / exp)) <= math.log(1.0 + SIZE_TOLERANCE)
            ]  # fmt: skip
            if len(fits) != 1:
                what = "no plate" if not fits else f"{len(fits)} plates"
                self._set_reason(tr, f"{what} of the expected size ({exp:.0f} px spacing) and no approximate position")
                continue
            f = self._fit_region(frame, tr, free[fits[0]], None)
            if self._consistent(tr, f, None):
                free.pop(fits[0])
                self._set_reason(tr, None)
                self._accept(tr, f, seq, obs, jumped=True)
        pending = [tr for tr in pending if tr not in sized]
        for tr in pending:  # no position and no distance: the documented reading-order convention
            for k, c in enumerate(free):
                f = self._fit_region(frame, tr, c, None)
                if self._consistent(tr, f, None):
                    free.pop(k)
                    self._accept(tr, f, seq, obs, jumped=True)
                    break

    def _accept(self, tr: _Track, f: CornerFit, seq: int, obs: dict[str, TargetObservation], jumped: bool) -> None:
        xy = f.xy_px.copy()
        v = xy[1] - xy[0]
        if tr.ref_spacing_px is None:
            tr.ref_spacing_px = float(np.hypot(v[0], v[1]))
            tr.ref_angle_rad = math.atan2(v[1], v[0])
        if tr.tracking and tr.corners is not None and tr.last_seq is not None:
            # also after a jump search: a step then decays out of the velocity within a few frames, while fast
            # steady motion is picked up (and a target heading out of the image is seen to leave it)
            dseq = max(1, seq - tr.last_seq)
            err = float(np.max(np.hypot(*(xy - _predict(tr, seq)).T)))
            if jumped:
                tr.settled, tr.pred_err_px = 0, err
            else:
                tr.settled += 1
                tr.pred_err_px = max(err, _PRED_ERR_GAIN * err + (1.0 - _PRED_ERR_GAIN) * tr.pred_err_px)
            if dseq <= MAX_PREDICT_FRAMES:
                meas = (xy - tr.corners) / dseq
                tr.velocity = _VELOCITY_GAIN * meas + (1.0 - _VELOCITY_GAIN) * tr.velocity
            else:  # after a long gap the motion in between is unknown: start the velocity again
                tr.velocity = np.zeros((2, 2))
        else:
            tr.velocity = np.zeros((2, 2))
            tr.settled, tr.pred_err_px = 0, 0.0
        tr.corners = xy
        tr.last_seq = seq
        tr.fit = f
        tr.search_region = None
        doubtful = bool(
            np.any(f.contrast_dn < self.detect.min_contrast_dn * self.dn_scale)
            or np.any(f.sigma_xy_px > self.detect.max_sigma_px)
        )
        tr.status = TargetStatus.DOUBTFUL if doubtful else TargetStatus.OK
        obs[tr.cfg.id] = TargetObservation(
            target_id=tr.cfg.id,
            status=tr.status,
            corners_xy_px=xy,
            sigma_xy_px=f.sigma_xy_px.copy(),
            contrast_dn=f.contrast_dn.copy(),
            blur_px=f.blur_px.copy(),
            residual_dn=f.residual_dn.copy(),
            angles_rad=f.angles_rad.copy(),
        )

    def _set_lost(self, tr: _Track, region: tuple[int, int, int, int], obs: dict[str, TargetObservation]) -> None:
        log.info("target %s lost", tr.cfg.id)
        tr.status = TargetStatus.LOST
        tr.velocity = np.zeros((2, 2))
        tr.fit = None
        tr.search_region = region
        obs[tr.cfg.id] = TargetObservation(tr.cfg.id, TargetStatus.LOST)

    def _set_out_of_image(self, tr: _Track, pred: F64, obs: dict[str, TargetObservation]) -> None:
        log.info("target %s predicted outside the image", tr.cfg.id)
        tr.status = TargetStatus.OUT_OF_IMAGE
        tr.velocity = np.zeros((2, 2))
        tr.fit = None
        assert tr.ref_spacing_px is not None
        m = tr.ref_spacing_px + self.detect.search_margin_px
        H, W = self.shape_hw
        clipped = np.column_stack([np.clip(pred[:, 0], 0, W - 1), np.clip(pred[:, 1], 0, H - 1)])
        tr.search_region = _bbox_region(clipped, m, m, self.shape_hw)
        obs[tr.cfg.id] = TargetObservation(tr.cfg.id, TargetStatus.OUT_OF_IMAGE)


def _predict(tr: _Track, seq: int) -> F64:
    """Where ``tr``'s corners are expected in frame ``seq``: constant velocity over a few frames; across a long
    gap in frame numbers (a restarted capture skips the rest of its reserved block) the last position, which
    the tracking window or the jump search then corrects."""
    assert tr.corners is not None
    dseq = max(1, seq - (tr.last_seq if tr.last_seq is not None else seq - 1))
    return tr.corners + tr.velocity * dseq if dseq <= MAX_PREDICT_FRAMES else tr.corners.copy()
