"""Exact synthetic scenes for the compensation tests (world = camera frame at the reference pose, metres).

Targets face the camera (plate perpendicular to z); each target is its two inner corners, 100 mm apart
horizontally. Corners are projected exactly with :meth:`CameraModel.project_world`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from bridgecam.schemas.camera import CameraModel
from bridgecam.schemas.site import SiteConfig, parse_site
from bridgecam.schemas.types import FrameObservations, TargetObservation, TargetStatus

F64 = NDArray[np.float64]

CAM = CameraModel.from_physical(135.0, 3.45, 4096, 2160, 5.1, "right")

# slide table (METHOD.md §5.1): four targets 0.6 m apart in depth, nearest at 6.1 m, on one line
SLIDE = {
    "A": (-0.22, 0.010, 6.1),
    "P1": (-0.06, -0.005, 6.7),
    "P2": (0.09, 0.005, 7.3),
    "B": (0.25, -0.010, 7.9),
}


def plate_corners(centre_m: tuple[float, float, float] | F64) -> F64:
    c = np.asarray(centre_m, dtype=np.float64)
    return np.array([c + [-0.05, 0.0, 0.0], c + [0.05, 0.0, 0.0]])


def world_corners(layout: dict[str, tuple[float, float, float]]) -> dict[str, F64]:
    return {k: plate_corners(v) for k, v in layout.items()}


def pose(
    rot_deg_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0), centre_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> tuple[F64, F64]:
    """OpenCV pose (R_cam_from_world, t) of a camera rotated by the xyz Euler angles about its own centre and
    with its centre moved to ``centre_m``."""
    R = Rotation.from_euler("xyz", rot_deg_xyz, degrees=True).as_matrix()
    return R, -R @ np.asarray(centre_m, dtype=np.float64)


def observe(
    corners_w: dict[str, F64],
    R: F64,
    t: F64,
    seq: int = 0,
    cam: CameraModel = CAM,
    sigma_px: float = 0.01,
    moves_m: dict[str, tuple[float, float, float]] | None = None,
    noise_px: float = 0.0,
    rng: np.random.Generator | None = None,
    status: dict[str, TargetStatus] | None = None,
) -> FrameObservations:
    """Exact (optionally noisy) observations of every target."""
    targets = {}
    for k, cw in corners_w.items():
        pts = cw + (np.asarray(moves_m[k]) if moves_m and k in moves_m else 0.0)
        px = cam.project_world(pts, R, t)
        if noise_px > 0:
            assert rng is not None
            px = px + rng.normal(0.0, noise_px, px.shape)
        st = (status or {}).get(k, TargetStatus.OK)
        if st in (TargetStatus.LOST, TargetStatus.OUT_OF_IMAGE, TargetStatus.NOT_ACQUIRED):
            px = np.full((2, 2), np.nan)
        targets[k] = TargetObservation(target_id=k, status=st, corners_xy_px=px, sigma_xy_px=np.full((2, 2), sigma_px))
    return FrameObservations(seq=seq, t_capture_ns=seq * 10_000_000, targets=targets)


def site(
    refs: list[str],
    measuring: list[str],
    method: str = "full_pose",
    also: list[str] | None = None,
    tilt_deg: float = 5.1,
    tilt_direction: str = "right",
    units: list[dict[str, object]] | None = None,
    **compensation: object,
) -> SiteConfig:
    ids = list(dict.fromkeys(refs + measuring))
    comp: dict[str, object] = {"method": method, "also_compute": also or []}
    comp.update(compensation)
    return parse_site(
        {
            "bridge": "test",
            "camera": {
                "focal_length_mm": 135.0,
                "pixel_pitch_um": 3.45,
                "width_px": 4096,
                "height_px": 2160,
                "tilt_deg": tilt_deg,
                "tilt_direction": tilt_direction,
            },
            "targets": [{"id": i, "role": "reference" if i in refs else "measuring"} for i in ids],
            "units": units or [{"id": "u1", "references": refs, "measuring": measuring}],
            "compensation": comp,
        }
    )
