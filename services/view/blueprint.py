"""The default rerun layout of the live view (rerun-sdk 0.41 blueprint API).

Left: the camera thumbnail with the corner overlay above the event log. Right: corrected displacement per
axis (the numbers that matter), raw (uncorrected, METHOD.md Eq. 2) displacement per axis in tabs, and the
estimated camera motion. Entity paths are the ones :mod:`bridgecam.view.recorder` writes.

Rerun view contents accept only a ``/**`` suffix as wildcard ("other uses of * are not (yet) supported",
rerun ``QueryExpression`` docs), so views that pick one axis out of every target list the targets
explicitly; that is why the blueprint is built from the site's target (and unit) ids.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

from bridgecam.view import paths

__all__ = ["default_blueprint"]


def _time_ranges(window_s: float | None) -> rrb.VisibleTimeRange | None:
    """A scrolling window of the last ``window_s`` seconds on the capture-time timeline (None: everything)."""
    if window_s is None:
        return None
    return rrb.VisibleTimeRange(
        paths.TIMELINE_CAPTURE,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-float(window_s)),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )


def _series_view(name: str, entities: Sequence[str], window_s: float | None) -> rrb.TimeSeriesView:
    contents = [f"+ /{e}" for e in entities] or ["- /**"]  # an empty view rather than "everything"
    return rrb.TimeSeriesView(
        name=name,
        origin="/",
        contents=contents,
        plot_legend=rrb.PlotLegend(visible=True),
        time_ranges=_time_ranges(window_s),
    )


def default_blueprint(
    target_ids: Sequence[str],
    unit_ids: Sequence[str] | None = None,
    *,
    window_s: float | None = None,
    collapse_panels: bool = False,
) -> rrb.Blueprint:
    """Build the default layout.

    Parameters
    ----------
    target_ids
        All target ids, in site order (references and measuring targets).
    unit_ids
        Measuring-unit ids. When given, camera motion is split into a translation (mm) and a rotation (deg)
        view per unit; when None, one view shows everything under ``camera_motion``.
    window_s
        Visible time window of the series views, in seconds of capture time before the time cursor
        (a scrolling live view); None shows the whole recording.
    collapse_panels
        Hide the blueprint, selection and time panels (kiosk display).

    Returns
    -------
    rerun.blueprint.Blueprint
        Pass as ``default_blueprint=`` to a sink or to ``RecordingStream.send_blueprint``.
    """
    tids = list(target_ids)
    image = rrb.Spatial2DView(name="camera", origin=f"/{paths.IMAGE}", contents=["+ $origin/**"])
    events = rrb.TextLogView(name="events", origin=f"/{paths.EVENTS}")
    site = rrb.TextDocumentView(name="site", origin=f"/{paths.SITE}")
    corrected = [
        _series_view(f"corrected {axis} (mm)", [paths.target_series(t, "corrected", axis) for t in tids], window_s)
        for axis in ("dx_mm", "dy_mm")
    ]
    raw = rrb.Tabs(
        *[
            _series_view(f"raw {axis} (mm)", [paths.target_series(t, "raw", axis) for t in tids], window_s)
            for axis in ("dx_mm", "dy_mm")
        ],
        name="raw (uncorrected)",
    )
    if unit_ids:
        motion: rrb.Container | rrb.TimeSeriesView = rrb.Tabs(
            _series_view(
                "camera translation (mm)",
                [f"{paths.motion_prefix(u)}/translation/**" for u in unit_ids],
                window_s,
            ),
            _series_view(
                "camera rotation (deg)",
                [f"{paths.motion_prefix(u)}/rotation/**" for u in unit_ids],
                window_s,
            ),
            _series_view("fit quality", [f"{paths.motion_prefix(u)}/quality/**" for u in unit_ids], window_s),
            name="camera motion",
        )
    else:
        motion = rrb.TimeSeriesView(name="camera motion", origin=f"/{paths.MOTION}", time_ranges=_time_ranges(window_s))
    left = rrb.Vertical(image, rrb.Tabs(events, site), row_shares=[3, 1])
    right = rrb.Vertical(*corrected, raw, motion, row_shares=[2, 2, 1.5, 1.5])
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[2, 3]),
        rrb.TimePanel(timeline=paths.TIMELINE_CAPTURE),
        collapse_panels=collapse_panels,
    )
