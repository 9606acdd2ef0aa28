"""End-to-end accuracy against exact synthetic truth (METHOD.md §6).

Renders a scenario frame by frame (only the regions the tracker asks for, as capture does in region-of-interest
mode), runs the measurement chain (:class:`bridgecam.app.pipeline.MeasurementPipeline`, the same code as the live
services), and compares every displacement with the scene's exact truth.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridgecam.app.pipeline import MeasurementPipeline
from bridgecam.capture.producer import initial_regions, merge_regions
from bridgecam.compensate.compensator import Compensator
from bridgecam.detect.frameview import FullFrame, RoiFrame
from bridgecam.schemas.site import SiteConfig
from bridgecam.schemas.types import Displacement, FrameObservations, FrameResult
from bridgecam.sim.scene import Scene


@dataclass
class SeriesErrors:
    """Errors (estimate - truth, mm) of one target and method over the evaluated frames."""

    raw_x: list[float] = field(default_factory=list)
    raw_y: list[float] = field(default_factory=list)
    cor_x: list[float] = field(default_factory=list)
    cor_y: list[float] = field(default_factory=list)
    nan: int = 0
    seq: list[int] = field(default_factory=list)  # frame of each finite entry above


@dataclass
class EvalResult:
    scenario: str
    frames: int
    errors: dict[tuple[str, str], SeriesErrors]  # (target_id, method) -> errors; measuring targets only
    lost_frames: dict[str, int]
    roles: dict[str, str]
    observations: list[FrameObservations] = field(default_factory=list)  # kept on request (``keep_observations``)
    results: list[FrameResult] = field(default_factory=list)  # kept with the observations

    def rmse(self, method: str, which: str = "cor", skip_seqs: Collection[int] = ()) -> tuple[float, float]:
        """RMSE (x, y) in mm over all measuring targets and frames of ``method`` (``which``: "raw" or "cor").

        Frames in ``skip_seqs`` are left out (e.g. the reference frame, whose error is 0 by construction).
        """
        xs: list[float] = []
        ys: list[float] = []
        for (_tid, m), e in self.errors.items():
            if m != method:
                continue
            keep = [k for k, q in enumerate(e.seq) if q not in skip_seqs] if skip_seqs else range(len(e.seq))
            vx, vy = getattr(e, f"{which}_x"), getattr(e, f"{which}_y")
            xs += [vx[k] for k in keep]
            ys += [vy[k] for k in keep]
        if not xs:
            return float("nan"), float("nan")
        return float(np.sqrt(np.nanmean(np.square(xs)))), float(np.sqrt(np.nanmean(np.square(ys))))

    def max_abs(self, method: str, which: str = "cor") -> float:
        """Largest absolute error (x or y, mm) of ``method`` over all measuring targets and frames."""
        vals = [
            abs(v)
            for (tid, m), e in self.errors.items()
            if m == method
            for v in getattr(e, f"{which}_x") + getattr(e, f"{which}_y")
        ]
        return float(np.nanmax(vals)) if vals else float("nan")

    def nan_count(self, method: str) -> int:
        """Number of (measuring target, frame) records of ``method`` that came back NaN."""
        return sum(e.nan for (tid, m), e in self.errors.items() if m == method)

    def per_target(self, method: str) -> dict[str, tuple[float, float, float, float]]:
        """target -> (raw rmse x, raw rmse y, corrected rmse x, corrected rmse y), mm."""
        out = {}
        for (tid, m), e in self.errors.items():
            if m == method and e.cor_x:
                r = [float(np.sqrt(np.nanmean(np.square(getattr(e, k))))) for k in ("raw_x", "raw_y", "cor_x", "cor_y")]
                out[tid] = (r[0], r[1], r[2], r[3])
        return out


def evaluate_scene(
    scene: Scene,
    site: SiteConfig,
    frames: Sequence[int],
    roi: bool = True,
    progress: Callable[[int, int], None] | None = None,
    keep_observations: bool = False,
) -> EvalResult:
    """Run the pipeline over ``frames`` of ``scene`` (frame 0 should come first: it is the reference).

    With ``keep_observations`` the tracker's :class:`FrameObservations` (and the compensator's results) of every
    frame are kept in the result, so the compensation can be re-run without re-rendering (:func:`recompensate`).
    """
    pipe = MeasurementPipeline(site)
    shape = (site.camera.height_px, site.camera.width_px)
    roles = {t.id: t.role.value for t in site.targets}
    errors: dict[tuple[str, str], SeriesErrors] = {}
    regions = initial_regions(site)
    kept_obs: list[FrameObservations] = []
    kept_res: list[FrameResult] = []
    for k, i in enumerate(frames):
        rng = np.random.default_rng([scene.seed, 7919, i])
        if roi:
            images = scene.render_regions(i, regions, rng=rng) if regions else []
            crops = [(x0, y0, img) for (x0, y0, _, _), img in zip(regions, images)]

            def fetch(region: tuple[int, int, int, int], i: int = i) -> list[tuple[int, int, object]]:
                # what live capture does for a frame it still holds: render the region asked for, its own noise
                img = scene.render_regions(i, [region], rng=np.random.default_rng([scene.seed, 7919, i, 1]))[0]
                return [(region[0], region[1], img)]

            view: RoiFrame | FullFrame = RoiFrame(crops, shape, fetch=fetch)
        else:
            view = FullFrame(scene.render(i, rng=rng))
        obs, result = pipe.step(view, i, scene.t_ns(i))
        if keep_observations:
            kept_obs.append(obs)
            kept_res.append(result)
        regions = merge_regions([(x0, y0, w, h) for (_tid, x0, y0, w, h) in pipe.tracker.rois()])
        truth = scene.truth(i)
        for d in result.displacements:
            if d.role != "measuring":
                continue
            _add(errors, d, truth.displacement_mm[d.target_id])
        if progress is not None:
            progress(k + 1, len(frames))
    return EvalResult(scene.name, len(frames), errors, dict(pipe.counts.lost), roles, kept_obs, kept_res)


def recompensate(observations: Sequence[FrameObservations], site: SiteConfig, scene: Scene) -> EvalResult:
    """Run a new :class:`Compensator` for ``site`` over kept observations and score it against ``scene``'s truth.

    Detection is not repeated: the observations come from :func:`evaluate_scene` with ``keep_observations``. Use it
    to ask how compensation settings (e.g. the configured tilt, :func:`with_tilt`) change the results (METHOD.md
    §5.1: results within 0.01 mm for alpha 4.9-5.3 deg). ``lost_frames`` counts unusable observations.
    """
    comp = Compensator(site)
    roles = {t.id: t.role.value for t in site.targets}
    errors: dict[tuple[str, str], SeriesErrors] = {}
    lost: dict[str, int] = {}
    results: list[FrameResult] = []
    for obs in observations:
        result = comp.process(obs)
        results.append(result)
        for tid, t in obs.targets.items():
            if not t.usable:
                lost[tid] = lost.get(tid, 0) + 1
        truth = scene.truth(obs.seq)
        for d in result.displacements:
            if d.role == "measuring":
                _add(errors, d, truth.displacement_mm[d.target_id])
    return EvalResult(scene.name, len(observations), errors, lost, roles, list(observations), results)


def _add(errors: dict[tuple[str, str], SeriesErrors], d: Displacement, truth_mm: np.ndarray) -> None:
    e = errors.setdefault((d.target_id, d.method), SeriesErrors())
    if not np.isfinite(d.dx_mm) or not np.isfinite(d.dy_mm):
        e.nan += 1
        return
    e.seq.append(d.seq)
    e.raw_x.append(d.raw_dx_mm - float(truth_mm[0]))
    e.raw_y.append(d.raw_dy_mm - float(truth_mm[1]))
    e.cor_x.append(d.dx_mm - float(truth_mm[0]))
    e.cor_y.append(d.dy_mm - float(truth_mm[1]))


def subsample(n_frames: int, count: int) -> list[int]:
    """``count`` frame indices spread evenly over ``n_frames``, frame 0 first."""
    if count >= n_frames:
        return list(range(n_frames))
    return sorted(set(np.linspace(0, n_frames - 1, count).round().astype(int).tolist()))


def with_methods(site: SiteConfig, method: str, also: Sequence[str] = (), **compensation: object) -> SiteConfig:
    """The same site with another primary compensation method, extra methods recorded beside it, and any other
    ``[compensation]`` fields overridden (e.g. ``out_of_plane=True``)."""
    from bridgecam.schemas.site import parse_site

    data = site.model_dump(mode="json")
    data["compensation"].update(compensation, method=method, also_compute=list(also))
    return parse_site(data, origin="<with_methods>")


def with_tilt(site: SiteConfig, tilt_deg: float) -> SiteConfig:
    """The same site with the camera's configured Scheimpflug tilt set to ``tilt_deg`` (direction unchanged)."""
    from bridgecam.schemas.site import parse_site

    data = site.model_dump(mode="json")
    data["camera"]["tilt_deg"] = float(tilt_deg)
    return parse_site(data, origin="<with_tilt>")


# ------------------------------------------------------------------------------------------------- scenes
def clear_two_reference_scene(**kw: Any) -> Scene:
    """Issue 8's clear two-reference site: :func:`bridgecam.sim.scenarios.clear_two_ref` (scenario "clear-two-ref")."""
    from bridgecam.sim.scenarios import clear_two_ref

    return clear_two_ref(**kw)


def out_of_plane_roll_scene(**kw: Any) -> Scene:
    """Issue 8's out-of-plane scene: :func:`bridgecam.sim.scenarios.out_of_plane_roll` ("out-of-plane-roll")."""
    from bridgecam.sim.scenarios import out_of_plane_roll

    return out_of_plane_roll(**kw)
