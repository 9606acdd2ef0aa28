"""Plain data passed between the measurement cores (detect -> compensate), independent of the bus.

Arrays use the units in their names; a value that could not be measured is NaN with a status code,
never an old value.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum, IntFlag

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


class TargetStatus(IntEnum):
    """Detection status of one target in one frame."""

    OK = 0
    DOUBTFUL = 1  # located, but quality below thresholds (low contrast, large residual, large uncertainty)
    LOST = 2  # not found where expected (occlusion, fit failure)
    OUT_OF_IMAGE = 3  # predicted position outside the image / ROI not available
    NOT_ACQUIRED = 4  # never found yet


class DispFlag(IntFlag):
    """Status flags of one displacement record (bitwise)."""

    OK = 0
    TARGET_LOST = 1
    TARGET_DOUBTFUL = 2
    REFERENCE_MISSING = 4  # too few usable references in the unit: not compensated (NaN)
    DEGENERATE_UNIT = 8
    REFERENCE_DISAGREES = 16  # a reference was rejected as an outlier (full pose with >= 3 references)
    TILT_MISMATCH = 32  # estimated tilt disagrees with the configured one
    HAZE = 64  # reference jitter above the haze threshold
    LARGE_UNCERTAINTY = 128
    # model bits (what full pose estimated in this record; information, not quality): METHOD.md §4
    ROLL_ESTIMATED = 256  # camera roll estimated (else held at 0, the paper's assumption)
    TZ_ESTIMATED = 512  # camera translation along the optical axis estimated (else held at 0)
    DZ_ESTIMATED = 1024  # the target's motion along the bridge (out of plane) estimated (else held at 0)
    POSE_FAILED = 2048  # the camera pose did not converge or failed the consistency test: NaN


QUALITY_FLAGS = ~(DispFlag.ROLL_ESTIMATED | DispFlag.TZ_ESTIMATED | DispFlag.DZ_ESTIMATED) & 0xFFFF
"""Mask of the flags that describe quality: ``flags & QUALITY_FLAGS == 0`` is a clean record."""


@dataclass
class TargetObservation:
    """Both X-corners of one target in one frame (corner 0 is the left one)."""

    target_id: str
    status: TargetStatus
    corners_xy_px: F64 = field(default_factory=lambda: np.full((2, 2), np.nan))  # (corner, xy)
    sigma_xy_px: F64 = field(default_factory=lambda: np.full((2, 2), np.nan))  # standard uncertainty
    contrast_dn: F64 = field(default_factory=lambda: np.full(2, np.nan))  # black-white amplitude
    blur_px: F64 = field(default_factory=lambda: np.full(2, np.nan))  # fitted edge blur sigma
    residual_dn: F64 = field(default_factory=lambda: np.full(2, np.nan))  # RMS fit residual
    # fitted edge angles (corner, [theta1 more horizontal, theta2 more vertical]), rad, image axes (x right, y down)
    angles_rad: F64 = field(default_factory=lambda: np.full((2, 2), np.nan))

    @property
    def centre_xy_px(self) -> F64:
        return self.corners_xy_px.mean(axis=0)

    @property
    def usable(self) -> bool:
        return self.status in (TargetStatus.OK, TargetStatus.DOUBTFUL) and bool(np.all(np.isfinite(self.corners_xy_px)))


@dataclass
class FrameObservations:
    """All targets of one frame."""

    seq: int
    t_capture_ns: int
    targets: dict[str, TargetObservation]


@dataclass
class Displacement:
    """One target's displacement in one frame (METHOD.md §2-4)."""

    seq: int
    t_capture_ns: int
    target_id: str
    unit_id: str
    role: str  # "reference" | "measuring"
    method: str  # "none" | "paper" | "full_pose"
    raw_dx_mm: float  # Eq. 2, uncorrected
    raw_dy_mm: float
    dx_mm: float  # corrected (true displacement estimate)
    dy_mm: float
    dz_mm: float  # along the bridge (out of plane), NaN when not estimated
    sigma_dx_mm: float
    sigma_dy_mm: float
    scale_x_mm_per_px: float
    scale_y_mm_per_px: float
    flags: int  # DispFlag bits


@dataclass
class CameraMotion:
    """Estimated camera motion of one frame in one unit (or the whole site for full pose)."""

    seq: int
    t_capture_ns: int
    unit_id: str
    method: str
    delta_x_mm: float  # paper: translation term per axis; full pose: camera translation
    delta_y_mm: float
    delta_z_mm: float
    rot_x_deg: float
    rot_y_deg: float
    rot_z_deg: float
    k_x_px: float  # paper's rotation term K per axis (NaN for full pose)
    k_y_px: float
    reference_rms_px: float  # reprojection residual over the reference corners
    tilt_estimate_deg: float


@dataclass
class FrameResult:
    """What compensation produces from one frame."""

    seq: int
    t_capture_ns: int
    displacements: list[Displacement]
    motion: list[CameraMotion]
    events: list[tuple[str, str, str]] = field(default_factory=list)  # (kind, target_or_unit, message)
