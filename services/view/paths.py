"""Rerun entity paths and timelines of the bridgecam view, in one place (the recorder writes them, the
blueprint and the tests read them).

Every camera lives under its own prefix, so several bridges and cameras share one viewer (and one recording)
and a network operator navigates the entity tree by bridge, then camera (STYLE.md "rerun model")::

    bridge/<b>/camera/<c>/site                         TextDocument, static: bridge, camera, target list
    bridge/<b>/camera/<c>/image                        EncodedImage (JPEG thumbnail of the whole frame)
    bridge/<b>/camera/<c>/image/corners                Points2D, thumbnail px, labels "<target>.L|R"
    bridge/<b>/camera/<c>/events                       TextLog with level (alarms, lost targets, haze, …)
    …/target/<t>/crop                                  Image: the pixels the target was measured on (lossless)
    …/target/<t>/crop/fit                              Points2D fitted corners, LineStrips2D the edge through them,
                                                       Boxes2D the corner-fit windows (crop px)
    …/target/<t>/raw/dx_mm|dy_mm                       Scalars: uncorrected displacement (METHOD.md Eq. 2)
    …/target/<t>/corrected/dx_mm|dy_mm|dz_mm           Scalars: compensated displacement, primary method
    …/target/<t>/alt/<method>/corrected/dx_mm|…        the same target by another method (also_compute)
    …/target/<t>/units/<unit>/<method>/…               a target that belongs to a second unit
    …/target/<t>/fit/sigma_px|blur_px/c0|c1            Scalars: corner-fit uncertainty and edge blur (px)
    …/target/<t>/fit/contrast_dn|residual_dn/c0|c1     Scalars: corner contrast and fit RMS residual (DN)
    …/unit/<u>/motion/translation/delta_x_mm|…         Scalars: camera motion, primary method
    …/unit/<u>/motion/rotation/rot_x_deg|…
    …/unit/<u>/motion/paper/k_x_px|k_y_px
    …/unit/<u>/motion/quality/reference_rms_px|tilt_estimate_deg
    …/unit/<u>/motion/alt/<method>/<group>/<field>
    …/unit/<u>/method                                  TextLog: the method chosen for the unit's records

Timelines: ``frame`` (sequence = the capture sequence number) and ``capture_time`` (timestamp); events sit on
``capture_time`` (and ``frame`` when they name one), so selecting an event moves the time cursor of every series.
"""

from __future__ import annotations

__all__ = [
    "MOTION_FIELDS",
    "QUALITY_FIELDS",
    "TIMELINE_CAPTURE",
    "TIMELINE_FRAME",
    "CameraPaths",
]

TIMELINE_FRAME = "frame"
TIMELINE_CAPTURE = "capture_time"

MOTION_FIELDS: dict[str, str] = {
    "delta_x_mm": "translation",
    "delta_y_mm": "translation",
    "delta_z_mm": "translation",
    "rot_x_deg": "rotation",
    "rot_y_deg": "rotation",
    "rot_z_deg": "rotation",
    "k_x_px": "paper",
    "k_y_px": "paper",
    "reference_rms_px": "quality",
    "tilt_estimate_deg": "quality",
}
"""Camera-motion fields (bridgecam.schemas.types.CameraMotion) and the group each is shown under."""

QUALITY_FIELDS: dict[str, str] = {"sigma_px": "px", "blur_px": "px", "contrast_dn": "dn", "residual_dn": "dn"}
"""Per-corner fit quality series (``corners`` stream) and the view they share: px-valued or DN-valued."""


class CameraPaths:
    """Entity paths of one camera, all under ``bridge/<b>/camera/<c>``."""

    def __init__(self, bridge: str, camera: str) -> None:
        self.bridge = bridge
        self.camera = camera
        self.prefix = f"bridge/{bridge}/camera/{camera}"
        self.site = f"{self.prefix}/site"
        self.image = f"{self.prefix}/image"
        self.corners = f"{self.image}/corners"
        self.events = f"{self.prefix}/events"

    def target(self, target_id: str) -> str:
        return f"{self.prefix}/target/{target_id}"

    def crop(self, target_id: str) -> str:
        """The zoomed crop image (its child ``fit`` holds the overlay)."""
        return f"{self.target(target_id)}/crop"

    def crop_fit(self, target_id: str) -> str:
        """The overlay of a crop: fitted corners (Points2D), edge line (LineStrips2D), windows (Boxes2D)."""
        return f"{self.crop(target_id)}/fit"

    def target_series(
        self, target_id: str, kind: str, axis: str, *, method: str | None = None, unit: str | None = None
    ) -> str:
        """Entity path of one displacement series.

        ``kind`` is ``raw`` or ``corrected``; ``axis`` is ``dx_mm``, ``dy_mm`` or ``dz_mm``. ``method`` (not the
        primary one) and ``unit`` (not the target's first unit) move the series out of the way of the primary one.
        """
        base = self.target(target_id)
        if unit is not None:
            return f"{base}/units/{unit}/{method or 'primary'}/{kind}/{axis}"
        if method is not None:
            return f"{base}/alt/{method}/{kind}/{axis}"
        return f"{base}/{kind}/{axis}"

    def quality_series(self, target_id: str, field: str, corner: int) -> str:
        """``…/target/<t>/fit/<field>/c0|c1`` (field a key of :data:`QUALITY_FIELDS`)."""
        if field not in QUALITY_FIELDS:
            raise KeyError(field)
        return f"{self.target(target_id)}/fit/{field}/c{int(corner)}"

    def unit(self, unit_id: str) -> str:
        return f"{self.prefix}/unit/{unit_id}"

    def motion_prefix(self, unit_id: str, method: str | None = None) -> str:
        """Entity prefix of one unit's camera motion (``method`` None: the primary method)."""
        base = f"{self.unit(unit_id)}/motion"
        return base if method is None else f"{base}/alt/{method}"

    def motion_series(self, unit_id: str, field: str, method: str | None = None) -> str:
        """Entity path of one camera-motion field, e.g. ``…/unit/u1/motion/translation/delta_x_mm``."""
        return f"{self.motion_prefix(unit_id, method)}/{MOTION_FIELDS[field]}/{field}"

    def method_log(self, unit_id: str) -> str:
        return f"{self.unit(unit_id)}/method"
