"""The default rerun layout of the inspection view (rerun-sdk 0.41 blueprint API), one per bridge and camera.

Per camera (a tab per camera when the recording holds several):

- a top row: the whole-frame thumbnail with the corner overlay, the log of events, alarms and chosen methods,
  the corrected dx and dy of every target, and the camera motion of every unit;
- one row per target: its zoomed crop with the fitted corners, the edge line and the corner-fit windows; its
  raw (thin) and corrected dx/dy; its corner-fit quality in px (sigma, blur) and in DN (contrast, residual).

Every series view and the logs share the ``capture_time`` timeline, so selecting an event moves the time
cursor of every plot and crop. Entity paths are the ones :class:`bridgecam.view.paths.CameraPaths` gives.

Rerun view contents accept only a ``/**`` suffix as wildcard ("other uses of * are not (yet) supported",
rerun ``QueryExpression`` docs), so views that pick one axis out of every target list the targets explicitly;
that is why the blueprint is built from the site's target (and unit) ids.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import rerun.blueprint as rrb

from bridgecam.view import paths
from bridgecam.view.paths import QUALITY_FIELDS, CameraPaths

__all__ = ["CameraSpec", "camera_layout", "default_blueprint"]


@dataclass(frozen=True)
class CameraSpec:
    """What the blueprint of one camera needs: its ids, its targets in site order and its units."""

    bridge: str
    camera: str
    targets: Sequence[str]
    units: Sequence[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return f"{self.bridge}/{self.camera}"


def _time_ranges(window_s: float | None) -> rrb.VisibleTimeRange | None:
    """A scrolling window of the last ``window_s`` seconds on the capture-time timeline (None: everything)."""
    if window_s is None:
        return None
    return rrb.VisibleTimeRange(
        paths.TIMELINE_CAPTURE,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-float(window_s)),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )


def _series_view(name: str, entities: Sequence[str], window_s: float | None, legend: bool = True) -> rrb.TimeSeriesView:
    contents = [f"+ /{e}" for e in entities] or ["- /**"]  # an empty view rather than "everything"
    return rrb.TimeSeriesView(
        name=name,
        origin="/",
        contents=contents,
        plot_legend=rrb.PlotLegend(visible=legend),
        time_ranges=_time_ranges(window_s),
    )


def camera_layout(cam: CameraSpec, *, window_s: float | None = None) -> rrb.Container:
    """The layout of one camera (see the module docstring)."""
    p = CameraPaths(cam.bridge, cam.camera)
    tids = list(cam.targets)
    image = rrb.Spatial2DView(name=f"{cam.name} frame", origin=f"/{p.image}", contents=["+ $origin/**"])
    log_view = rrb.TextLogView(
        name="events, alarms, method",
        origin="/",
        contents=[f"+ /{p.events}"] + [f"+ /{p.method_log(u)}" for u in cam.units],
    )
    corrected = [
        _series_view(f"corrected {axis} (mm)", [p.target_series(t, "corrected", axis) for t in tids], window_s)
        for axis in ("dx_mm", "dy_mm")
    ]
    if cam.units:
        motion: rrb.View | rrb.Container = rrb.Tabs(
            _series_view(
                "camera translation (mm)", [f"{p.motion_prefix(u)}/translation/**" for u in cam.units], window_s
            ),
            _series_view("camera rotation (deg)", [f"{p.motion_prefix(u)}/rotation/**" for u in cam.units], window_s),
            _series_view("motion fit quality", [f"{p.motion_prefix(u)}/quality/**" for u in cam.units], window_s),
            name="camera motion",
        )
    else:
        motion = _series_view("camera motion", [f"{p.prefix}/unit/**"], window_s)
    top = rrb.Horizontal(image, log_view, *corrected, motion, column_shares=[2, 2, 2, 2, 2])
    rows: list[rrb.Container] = []
    for t in tids:
        crop = rrb.Spatial2DView(name=f"{t} crop", origin=f"/{p.crop(t)}", contents=["+ $origin/**"])
        disp = _series_view(
            f"{t} dx, dy (mm)",
            [p.target_series(t, kind, axis) for kind in ("raw", "corrected") for axis in ("dx_mm", "dy_mm")],
            window_s,
        )
        q_px = _series_view(
            f"{t} sigma, blur (px)",
            [p.quality_series(t, f, k) for f, unit in QUALITY_FIELDS.items() if unit == "px" for k in (0, 1)],
            window_s,
        )
        q_dn = _series_view(
            f"{t} contrast, residual (DN)",
            [p.quality_series(t, f, k) for f, unit in QUALITY_FIELDS.items() if unit == "dn" for k in (0, 1)],
            window_s,
        )
        rows.append(rrb.Horizontal(crop, disp, q_px, q_dn, column_shares=[2, 3, 2.5, 2.5]))
    return rrb.Vertical(top, *rows, row_shares=[1.6] + [1.0] * len(rows), name=cam.name)


def default_blueprint(
    cameras: Sequence[CameraSpec],
    *,
    window_s: float | None = None,
    collapse_panels: bool = False,
    follow: bool = False,
) -> rrb.Blueprint:
    """Build the default layout: one camera's layout, or a tab per camera (bridge/camera) for several.

    Parameters
    ----------
    cameras
        The cameras of the recording, in the order of their tabs.
    window_s
        Visible time window of the series views, in seconds of capture time before the time cursor
        (a scrolling live view); None shows the whole recording.
    collapse_panels
        Hide the blueprint, selection and time panels (kiosk display).
    follow
        Start with the time cursor following the latest data (a recording opens showing all of it) instead of
        rerun's default of playing it from the start.

    Returns
    -------
    rerun.blueprint.Blueprint
        Pass as ``default_blueprint=`` to a sink or to ``RecordingStream.send_blueprint``.
    """
    if not cameras:
        raise ValueError("default_blueprint needs at least one camera")
    layouts = [camera_layout(c, window_s=window_s) for c in cameras]
    root = layouts[0] if len(layouts) == 1 else rrb.Tabs(*layouts, name="cameras")
    return rrb.Blueprint(
        root,
        rrb.TimePanel(
            timeline=paths.TIMELINE_CAPTURE,
            state="collapsed" if collapse_panels else None,
            play_state="following" if follow else None,
        ),
        collapse_panels=collapse_panels,
    )
