"""End-to-end accuracy against exact synthetic truth (METHOD.md §6).

Renders a scenario frame by frame (only the regions the tracker asks for, as capture does in region-of-interest
mode), runs the measurement chain (:class:`bridgecam.pipeline.MeasurementPipeline`, the same code as the live
services), and compares every displacement with the scene's exact truth.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from bridgecam.pipeline import MeasurementPipeline
from bridgecam.schemas.site import SiteConfig
from bridgecam.services.capture.producer import initial_regions, merge_regions
from bridgecam.services.detect.frameview import FullFrame, RoiFrame
from bridgecam.sim.scene import Scene
from bridgecam.types import Displacement


@dataclass
class SeriesErrors:
    """Errors (estimate - truth, mm) of one target and method over the evaluated frames."""

    raw_x: list[float] = field(default_factory=list)
    raw_y: list[float] = field(default_factory=list)
    cor_x: list[float] = field(default_factory=list)
    cor_y: list[float] = field(default_factory=list)
    nan: int = 0


@dataclass
class EvalResult:
    scenario: str
    frames: int
    errors: dict[tuple[str, str], SeriesErrors]  # (target_id, method) -> errors; measuring targets only
    lost_frames: dict[str, int]
    roles: dict[str, str]

    def rmse(self, method: str, which: str = "cor") -> tuple[float, float]:
        """RMSE (x, y) in mm over all measuring targets and frames of ``method`` (``which``: "raw" or "cor")."""
        xs: list[float] = []
        ys: list[float] = []
        for (tid, m), e in self.errors.items():
            if m != method:
                continue
            xs += getattr(e, f"{which}_x")
            ys += getattr(e, f"{which}_y")
        if not xs:
            return float("nan"), float("nan")
        return float(np.sqrt(np.nanmean(np.square(xs)))), float(np.sqrt(np.nanmean(np.square(ys))))

    def max_abs(self, method: str) -> float:
        vals = [abs(v) for (tid, m), e in self.errors.items() if m == method for v in e.cor_x + e.cor_y]
        return float(np.nanmax(vals)) if vals else float("nan")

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
) -> EvalResult:
    """Run the pipeline over ``frames`` of ``scene`` (frame 0 should come first: it is the reference)."""
    pipe = MeasurementPipeline(site)
    shape = (site.camera.height_px, site.camera.width_px)
    roles = {t.id: t.role.value for t in site.targets}
    errors: dict[tuple[str, str], SeriesErrors] = {}
    regions = initial_regions(site)
    for k, i in enumerate(frames):
        rng = np.random.default_rng([scene.seed, 7919, i])
        if roi:
            crops = [(x0, y0, scene.render(i, region=(x0, y0, w, h), rng=rng)) for (x0, y0, w, h) in regions]
            view: RoiFrame | FullFrame = RoiFrame(crops, shape)
        else:
            view = FullFrame(scene.render(i, rng=rng))
        _, result = pipe.step(view, i, scene.t_ns(i))
        regions = merge_regions([(x0, y0, w, h) for (_tid, x0, y0, w, h) in pipe.tracker.rois()])
        truth = scene.truth(i)
        for d in result.displacements:
            if d.role != "measuring":
                continue
            _add(errors, d, truth.displacement_mm[d.target_id])
        if progress is not None:
            progress(k + 1, len(frames))
    return EvalResult(scene.name, len(frames), errors, dict(pipe.counts.lost), roles)


def _add(errors: dict[tuple[str, str], SeriesErrors], d: Displacement, truth_mm: np.ndarray) -> None:
    e = errors.setdefault((d.target_id, d.method), SeriesErrors())
    if not np.isfinite(d.dx_mm) or not np.isfinite(d.dy_mm):
        e.nan += 1
        return
    e.raw_x.append(d.raw_dx_mm - float(truth_mm[0]))
    e.raw_y.append(d.raw_dy_mm - float(truth_mm[1]))
    e.cor_x.append(d.dx_mm - float(truth_mm[0]))
    e.cor_y.append(d.dy_mm - float(truth_mm[1]))


def subsample(n_frames: int, count: int) -> list[int]:
    """``count`` frame indices spread evenly over ``n_frames``, frame 0 first."""
    if count >= n_frames:
        return list(range(n_frames))
    return sorted(set(np.linspace(0, n_frames - 1, count).round().astype(int).tolist()))


def with_methods(site: SiteConfig, method: str, also: Sequence[str] = ()) -> SiteConfig:
    """The same site with another primary compensation method and extra methods recorded beside it."""
    from bridgecam.schemas.site import parse_site

    data = site.model_dump(mode="json")
    data["compensation"]["method"] = method
    data["compensation"]["also_compute"] = list(also)
    return parse_site(data, origin="<with_methods>")
