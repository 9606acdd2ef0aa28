"""Tilted-sensor (Scheimpflug) pinhole camera, exactly OpenCV's 14-coefficient model (METHOD.md §1).

Axes: x right, y down, z forward (depth). Pixel centres sit at integer coordinates (OpenCV convention).
World points are in metres; camera poses follow OpenCV: ``X_cam = R_cam_from_world @ X_world + t``.
The sensor tilt about the vertical axis is ``tau_y``; ``tilt_direction == "right"`` means ``tau_y = +alpha``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def _cv2() -> Any:
    """OpenCV, imported on first use: only lens-distortion inversion and the reference projection need it, so the
    contracts install without it (``bridgecam-schemas[opencv]`` brings it; capture, detect, compensate and sim
    depend on that)."""
    try:
        import cv2
    except ImportError as e:
        raise ImportError("a camera with lens distortion needs OpenCV: pip install 'bridgecam-schemas[opencv]'") from e
    return cv2


def tilt_matrix(tau_x_rad: float, tau_y_rad: float) -> F64:
    """OpenCV's ``computeTiltProjectionMatrix``: ``matProjZ @ R_y(tau_y) @ R_x(tau_x)`` (3x3)."""
    cx, sx = np.cos(tau_x_rad), np.sin(tau_x_rad)
    cy, sy = np.cos(tau_y_rad), np.sin(tau_y_rad)
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, cx, sx], [0.0, -sx, cx]])
    rot_y = np.array([[cy, 0.0, -sy], [0.0, 1.0, 0.0], [sy, 0.0, cy]])
    rot = rot_y @ rot_x
    proj_z = np.array([[rot[2, 2], 0.0, -rot[0, 2]], [0.0, rot[2, 2], -rot[1, 2]], [0.0, 0.0, 1.0]])
    return proj_z @ rot


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics ``K`` (3x3, px), 14 distortion coefficients and the image size.

    ``dist`` is ``(k1,k2,p1,p2,k3,k4,k5,k6,s1,s2,s3,s4,tau_x,tau_y)``, tau in radians.
    """

    K: F64
    dist: F64
    width_px: int
    height_px: int
    _tilt: F64 = field(init=False, repr=False, compare=False)
    _tilt_inv: F64 = field(init=False, repr=False, compare=False)
    _lens: bool = field(init=False, repr=False, compare=False)
    _fast: tuple[F64, ...] = field(init=False, repr=False, compare=False)  # constants of project_with_jacobian

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        dist = np.zeros(14, dtype=np.float64)
        d = np.asarray(self.dist, dtype=np.float64).ravel()
        dist[: d.size] = d
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        tilt = tilt_matrix(dist[12], dist[13])
        object.__setattr__(self, "_tilt", tilt)
        object.__setattr__(self, "_tilt_inv", np.linalg.inv(tilt))
        object.__setattr__(self, "_lens", bool(np.any(dist[:12] != 0.0)))
        fast = (tilt[:, :2].T.copy(), tilt[:, 2].copy(), tilt[:2, :2].copy(), tilt[2, :2].copy(),
                np.array([K[0, 0], K[1, 1]]), np.array([K[0, 2], K[1, 2]]))  # fmt: skip
        object.__setattr__(self, "_fast", fast)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_physical(
        cls,
        focal_length_mm: float,
        pixel_pitch_um: float,
        width_px: int,
        height_px: int,
        tilt_deg: float = 0.0,
        tilt_direction: str = "right",
    ) -> CameraModel:
        """Ideal camera: principal point at the image centre, square pixels, only the sensor tilt."""
        f_px = focal_length_mm / (pixel_pitch_um * 1e-3)
        K = np.array([[f_px, 0.0, (width_px - 1) / 2.0], [0.0, f_px, (height_px - 1) / 2.0], [0.0, 0.0, 1.0]])
        dist = np.zeros(14)
        dist[13] = np.deg2rad(tilt_deg) * (1.0 if tilt_direction == "right" else -1.0)
        return cls(K=K, dist=dist, width_px=width_px, height_px=height_px)

    def with_tilt(self, tilt_deg: float, tilt_direction: str = "right") -> CameraModel:
        """The same camera with another sensor tilt (used for tilt-sensitivity checks)."""
        dist = self.dist.copy()
        dist[13] = np.deg2rad(tilt_deg) * (1.0 if tilt_direction == "right" else -1.0)
        return CameraModel(K=self.K.copy(), dist=dist, width_px=self.width_px, height_px=self.height_px)

    # ------------------------------------------------------------------ properties
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def tau_y_rad(self) -> float:
        return float(self.dist[13])

    @property
    def has_lens_distortion(self) -> bool:
        return bool(np.any(self.dist[:12] != 0.0))

    # ------------------------------------------------------------------ projection
    def distort_normalized(self, xy: F64) -> F64:
        """Radial, tangential and thin-prism distortion of normalised coordinates ``(N,2)``."""
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = self.dist[:12]
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        r4 = r2 * r2
        r6 = r4 * r2
        radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
        return np.stack([xd, yd], axis=1)

    def project(self, points_cam_m: F64) -> F64:
        """Project camera-frame points ``(N,3)`` (metres, z > 0) to pixels ``(N,2)``."""
        p = np.asarray(points_cam_m, dtype=np.float64).reshape(-1, 3)
        xy = p[:, :2] / p[:, 2:3]
        if self.has_lens_distortion:
            xy = self.distort_normalized(xy)
        h = np.column_stack([xy, np.ones(len(xy))]) @ self._tilt.T
        xt = h[:, 0] / h[:, 2]
        yt = h[:, 1] / h[:, 2]
        return np.column_stack([self.K[0, 0] * xt + self.K[0, 2], self.K[1, 1] * yt + self.K[1, 2]])

    def project_world(self, points_world_m: F64, R_cam_from_world: F64, t_cam_m: F64) -> F64:
        """Project world points with an OpenCV-style pose (``X_cam = R X_world + t``)."""
        pw = np.asarray(points_world_m, dtype=np.float64).reshape(-1, 3)
        pc = pw @ np.asarray(R_cam_from_world).T + np.asarray(t_cam_m).reshape(1, 3)
        return self.project(pc)

    def project_cv2(self, points_world_m: F64, rvec: F64, tvec: F64) -> F64:
        """Reference projection through ``cv2.projectPoints`` (for tests and cross-checks)."""
        cv2 = _cv2()
        img, _ = cv2.projectPoints(
            np.asarray(points_world_m, dtype=np.float64).reshape(-1, 1, 3),
            np.asarray(rvec, dtype=np.float64).reshape(3, 1),
            np.asarray(tvec, dtype=np.float64).reshape(3, 1),
            self.K,
            self.dist,
        )
        return img.reshape(-1, 2)

    def normalize(self, px: F64) -> F64:
        """Inverse of :meth:`project` up to depth: pixels ``(N,2)`` to normalised ``(x/z, y/z)``."""
        uv = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        if self.has_lens_distortion:
            cv2 = _cv2()
            out = cv2.undistortPoints(
                uv.reshape(-1, 1, 2),
                self.K,
                self.dist,
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14),
            )
            return out.reshape(-1, 2)
        yt = (uv[:, 1] - self.K[1, 2]) / self.K[1, 1]
        xt = (uv[:, 0] - self.K[0, 2]) / self.K[0, 0]
        h = np.column_stack([xt, yt, np.ones(len(xt))]) @ self._tilt_inv.T
        return h[:, :2] / h[:, 2:3]

    def back_project(self, px: F64, depth_m: F64) -> F64:
        """Camera-frame points ``(N,3)`` on the rays through ``px`` at depth ``z = depth_m``."""
        xy = self.normalize(px)
        z = np.broadcast_to(np.asarray(depth_m, dtype=np.float64), (len(xy),))
        return np.column_stack([xy * z[:, None], z])

    def projection_jacobian(self, points_cam_m: F64, eps_m: float = 1e-6) -> F64:
        """d(pixel)/d(point) for camera-frame points: ``(N,2,3)`` px per metre (central differences)."""
        p = np.asarray(points_cam_m, dtype=np.float64).reshape(-1, 3)
        jac = np.empty((len(p), 2, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = eps_m
            jac[:, :, k] = (self.project(p + d) - self.project(p - d)) / (2 * eps_m)
        return jac

    def _distort_with_jacobian(self, xy: F64) -> tuple[F64, F64]:
        """:meth:`distort_normalized` ``(N,2)`` and its analytic Jacobian ``d(x_d, y_d)/d(x, y)`` ``(N,2,2)``."""
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = self.dist[:12]
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        r4 = r2 * r2
        num = 1 + k1 * r2 + k2 * r4 + k3 * r4 * r2
        den = 1 + k4 * r2 + k5 * r4 + k6 * r4 * r2
        radial = num / den
        d_radial = ((k1 + 2 * k2 * r2 + 3 * k3 * r4) - radial * (k4 + 2 * k5 * r2 + 3 * k6 * r4)) / den  # d/d(r2)
        xd = np.empty_like(xy)
        xd[:, 0] = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
        xd[:, 1] = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
        jx = s1 + 2 * s2 * r2
        jy = s3 + 2 * s4 * r2
        cross = 2 * x * y * d_radial + 2 * p1 * x + 2 * p2 * y
        jac = np.empty((len(xy), 2, 2))
        jac[:, 0, 0] = radial + 2 * x * x * d_radial + 2 * p1 * y + 6 * p2 * x + 2 * x * jx
        jac[:, 0, 1] = cross + 2 * y * jx
        jac[:, 1, 0] = cross + 2 * x * jy
        jac[:, 1, 1] = radial + 2 * y * y * d_radial + 6 * p1 * y + 2 * p2 * x + 2 * y * jy
        return xd, jac

    def project_with_jacobian(self, points_cam_m: F64) -> tuple[F64, F64]:
        """Pixels ``(N,2)`` of camera-frame points ``(N,3)`` and ``d(pixel)/d(point)`` ``(N,2,3)`` px per metre.

        Analytic, by the chain rule through the model of :meth:`project`: normalisation
        ``d(x, y)/dP = [[1, 0, -x], [0, 1, -y]] / z``; lens distortion (:meth:`distort_normalized`, skipped
        when all its coefficients are 0); the tilt ``h = T (x_d, y_d, 1)``, ``x_t = h_0 / h_2`` with
        ``d(x_t)/d(x_d, y_d) = (T_0 - x_t T_2)_{xy} / h_2`` (rows ``T_i`` of ``T``, the same for ``y_t``);
        ``u = f_x x_t + c_x``. Agrees with ``cv2.projectPoints``' Jacobian and with the central differences of
        :meth:`projection_jacobian`; the pixels agree with :meth:`project` to ~1e-11 px (rounding order).
        The model is treated as immutable (``dist`` is read at construction).
        """
        p = np.asarray(points_cam_m, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2:3]
        xn = p[:, :2] / z
        xy, jd = self._distort_with_jacobian(xn) if self._lens else (xn, None)
        t_xy, t_c, t_top, t_bottom, f, c = self._fast
        h = xy @ t_xy + t_c  # T (x_d, y_d, 1)
        inv = 1.0 / h[:, 2:3]
        xyt = h[:, :2] * inv
        px = xyt * f + c
        jt = (t_top - xyt[:, :, None] * t_bottom) * (f * inv)[:, :, None]  # d(u, v)/d(x_d, y_d)
        if jd is not None:
            jt = jt @ jd  # d(u, v)/d(x, y)
        jac = np.empty((len(p), 2, 3))
        jac[:, :, :2] = jt / z[:, :, None]
        jac[:, :, 2] = -(jt[:, :, 0] * xn[:, 0:1] + jt[:, :, 1] * xn[:, 1:2]) / z
        return px, jac
