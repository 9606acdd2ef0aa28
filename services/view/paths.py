"""Rerun entity paths and timelines of the bridgecam view, in one place (the recorder writes them, the
blueprint and the tests read them).

Layout (nested like the data, STYLE.md "rerun model")::

    site                                   TextDocument, static: bridge, camera, target list
    camera/image                           EncodedImage (JPEG thumbnail)
    camera/image/corners                   Points2D, thumbnail pixel space, labels "<target>.L|R"
    targets/<tid>/raw/dx_mm|dy_mm          Scalars: uncorrected displacement (METHOD.md Eq. 2)
    targets/<tid>/corrected/dx_mm|dy_mm|dz_mm   Scalars: compensated displacement, primary method
    targets/<tid>/alt/<method>/dx_mm|…     Scalars: the same target by another method (also_compute)
    targets/<tid>/units/<unit>/<method>/…  Scalars: a target that belongs to a second unit
    camera_motion/<unit>/translation/delta_x_mm|…   Scalars, primary method
    camera_motion/<unit>/rotation/rot_x_deg|…
    camera_motion/<unit>/paper/k_x_px|k_y_px
    camera_motion/<unit>/quality/reference_rms_px|tilt_estimate_deg
    camera_motion/<unit>/alt/<method>/<group>/<field>
    events                                 TextLog with level

Timelines: ``frame`` (sequence = the capture sequence number) and ``capture_time`` (timestamp).
"""

from __future__ import annotations

__all__ = [
    "CORNERS",
    "EVENTS",
    "IMAGE",
    "MOTION",
    "MOTION_FIELDS",
    "SITE",
    "TARGETS",
    "TIMELINE_CAPTURE",
    "TIMELINE_FRAME",
    "motion_prefix",
    "motion_series",
    "target_series",
]

TIMELINE_FRAME = "frame"
TIMELINE_CAPTURE = "capture_time"

SITE = "site"
IMAGE = "camera/image"
CORNERS = "camera/image/corners"
TARGETS = "targets"
MOTION = "camera_motion"
EVENTS = "events"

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


def target_series(target_id: str, kind: str, axis: str, *, method: str | None = None, unit: str | None = None) -> str:
    """Entity path of one displacement series.

    ``kind`` is ``raw`` or ``corrected``; ``axis`` is ``dx_mm``, ``dy_mm`` or ``dz_mm``. ``method`` (not the
    primary one) and ``unit`` (not the target's first unit) move the series out of the way of the primary one.
    """
    base = f"{TARGETS}/{target_id}"
    if unit is not None:
        return f"{base}/units/{unit}/{method or 'primary'}/{kind}/{axis}"
    if method is not None:
        return f"{base}/alt/{method}/{kind}/{axis}"
    return f"{base}/{kind}/{axis}"


def motion_prefix(unit_id: str, method: str | None = None) -> str:
    """Entity prefix of one unit's camera motion (``method`` None: the primary method)."""
    base = f"{MOTION}/{unit_id}"
    return base if method is None else f"{base}/alt/{method}"


def motion_series(unit_id: str, field: str, method: str | None = None) -> str:
    """Entity path of one camera-motion field, e.g. ``camera_motion/u1/translation/delta_x_mm``."""
    return f"{motion_prefix(unit_id, method)}/{MOTION_FIELDS[field]}/{field}"
