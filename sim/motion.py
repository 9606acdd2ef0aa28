"""Motion series for the synthetic scenes: camera 6-DoF motion, target motion, heat-haze jitter (METHOD.md §5).

Everything here is a deterministic function of its arguments and a ``numpy.random.Generator``; nothing renders.

Camera-motion convention (used by :class:`bridgecam.sim.scene.Scene` and the exported truth): at frame ``i`` the
camera's pose relative to its reference pose (= the world frame, camera at the origin looking along +z) is the
rotation ``R_i = Rodrigues(rotvec_rad[i])`` of its axes and the position ``translation_m[i]`` of its centre, both
expressed in world coordinates: ``X_world = R_i @ X_cam + translation_m[i]``. Hence
``R_cam_from_world = R_i.T`` and ``t_cam = -R_i.T @ translation_m[i]`` (OpenCV pose).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

F64 = NDArray[np.float64]


def rodrigues(rotvec_rad: F64) -> F64:
    """Rotation matrix (3x3) of a rotation vector (axis * angle, rad)."""
    r = np.asarray(rotvec_rad, dtype=np.float64).reshape(3)
    th = float(np.linalg.norm(r))
    if th < 1e-300:
        return np.eye(3)
    k = r / th
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(th) * Kx + (1.0 - np.cos(th)) * (Kx @ Kx)


@dataclass(frozen=True)
class CameraMotionSeries:
    """Per-frame camera motion relative to the reference pose (module docstring for the convention).

    Attributes
    ----------
    rotvec_rad : (n, 3) float64
        Rotation vector of the camera's axes (rx, ry, rz), rad.
    translation_m : (n, 3) float64
        Camera-centre position (tx, ty, tz), m, world axes (x right, y down, z depth).
    """

    rotvec_rad: F64
    translation_m: F64

    def __post_init__(self) -> None:
        r = np.asarray(self.rotvec_rad, dtype=np.float64).reshape(-1, 3)
        t = np.asarray(self.translation_m, dtype=np.float64).reshape(-1, 3)
        if len(r) != len(t):
            raise ValueError("rotvec_rad and translation_m need the same number of frames")
        object.__setattr__(self, "rotvec_rad", r)
        object.__setattr__(self, "translation_m", t)

    @classmethod
    def static(cls, n_frames: int) -> CameraMotionSeries:
        return cls(np.zeros((n_frames, 3)), np.zeros((n_frames, 3)))

    def __len__(self) -> int:
        return len(self.rotvec_rad)

    def pose(self, i: int) -> tuple[F64, F64]:
        """OpenCV pose ``(R_cam_from_world, t_cam_m)`` at frame ``i``."""
        R = rodrigues(self.rotvec_rad[i])
        return R.T, -R.T @ self.translation_m[i]

    def rotations(self) -> F64:
        """All ``R_i`` (n, 3, 3): camera axes in world coordinates."""
        return np.asarray(Rotation.from_rotvec(self.rotvec_rad).as_matrix(), dtype=np.float64).reshape(-1, 3, 3)

    def scaled(self, factor: float) -> CameraMotionSeries:
        return CameraMotionSeries(self.rotvec_rad * factor, self.translation_m * factor)

    def about_pivot(self, pivot_m: F64) -> CameraMotionSeries:
        """The same rotations performed about ``pivot_m`` (world, m) instead of the camera centre.

        E.g. a tripod sways about its foot 1.0 m below the camera: ``pivot_m = (0, +1.0, 0)`` (y down). The camera
        centre then moves by ``(R_i - I) @ (0 - pivot)`` in addition to ``translation_m``.
        """
        p = np.asarray(pivot_m, dtype=np.float64).reshape(3)
        extra = Rotation.from_rotvec(self.rotvec_rad).apply(-p) + p
        return CameraMotionSeries(self.rotvec_rad.copy(), self.translation_m + extra)


# ---------------------------------------------------------------------------------------------- building blocks
def ar1(n: int, fps: float, tau_s: float, std: float, rng: np.random.Generator, dims: int = 1) -> F64:
    """Stationary AR(1) series ``(n, dims)`` with correlation time ``tau_s`` and marginal std ``std``."""
    phi = float(np.exp(-1.0 / (fps * tau_s))) if tau_s > 0 else 0.0
    e = rng.standard_normal((n, dims)) * std * np.sqrt(1.0 - phi * phi)
    x0 = rng.standard_normal((1, dims)) * std
    out = lfilter([1.0], [1.0, -phi], e, axis=0, zi=phi * x0)[0]
    return np.asarray(out, dtype=np.float64)


def band_noise(n: int, fps: float, f_lo_hz: float, f_hi_hz: float, rng: np.random.Generator, dims: int = 1) -> F64:
    """Gaussian noise ``(n, dims)`` with a flat spectrum between ``f_lo_hz`` and ``f_hi_hz`` and unit RMS."""
    spec = rng.standard_normal((n // 2 + 1, dims)) + 1j * rng.standard_normal((n // 2 + 1, dims))
    f = np.fft.rfftfreq(n, 1.0 / fps)
    spec[(f < f_lo_hz) | (f > f_hi_hz)] = 0.0
    x = np.fft.irfft(spec, n=n, axis=0)
    rms = np.sqrt(np.mean(x * x, axis=0, keepdims=True))
    return np.asarray(x / np.where(rms > 0, rms, 1.0), dtype=np.float64)


def traffic_bursts(
    n: int,
    fps: float,
    rng: np.random.Generator,
    rate_hz: float = 0.15,
    freq_hz: tuple[float, float] = (2.5, 8.0),
    damping: float = 0.04,
    dims: int = 1,
) -> F64:
    """Vehicle-induced vibration: Poisson bursts of damped sinusoids (tripod/deck modes), unit RMS ``(n, dims)``."""
    t = np.arange(n) / fps
    out = np.zeros((n, dims))
    duration_s = n / fps
    n_events = max(1, rng.poisson(rate_hz * duration_s))
    for _ in range(n_events):
        t0 = rng.uniform(0.0, duration_s)
        f = rng.uniform(*freq_hz)
        amp = rng.lognormal(0.0, 0.5)
        tt = t - t0
        m = tt >= 0
        env = np.exp(-damping * 2 * np.pi * f * tt[m]) * (1.0 - np.exp(-tt[m] / 0.3))
        for d in range(dims):
            out[m, d] += amp * rng.uniform(0.3, 1.0) * env * np.sin(2 * np.pi * f * tt[m] + rng.uniform(0, 2 * np.pi))
    rms = np.sqrt(np.mean(out * out, axis=0, keepdims=True))
    return out / np.where(rms > 0, rms, 1.0)


def slow_drift(n: int, fps: float, rng: np.random.Generator, dims: int = 1) -> F64:
    """Thermal / self-weight drift: a smooth random ramp plus a long-period term, unit RMS ``(n, dims)``."""
    t = np.arange(n) / fps
    T = max(t[-1], 1.0 / fps) if n > 1 else 1.0
    out = np.zeros((n, dims))
    for d in range(dims):
        a, b = rng.normal(0, 1, 2)
        out[:, d] = a * (t / T) + b * np.sin(np.pi * t / T) ** 2
    rms = np.sqrt(np.mean(out * out, axis=0, keepdims=True))
    return out / np.where(rms > 0, rms, 1.0)


def staircase(n: int, amplitude: float, steps: int = 5) -> F64:
    """Slide-table schedule ``(n,)``: up in ``steps`` equal steps to ``amplitude`` and back down, held between."""
    levels = np.concatenate([np.arange(0, steps + 1), np.arange(steps - 1, -1, -1)]) / steps
    idx = np.minimum((np.arange(n) * len(levels)) // max(n, 1), len(levels) - 1)
    return amplitude * levels[idx]


def earthquake(n: int, fps: float, rng: np.random.Generator, f_g_hz: float = 2.5, zeta_g: float = 0.6) -> F64:
    """Earthquake-like ground motion ``(n,)``: Kanai-Tajimi filtered noise under a build-up/strong/decay envelope.

    Normalised to peak |x| = 1. Built in the frequency domain (displacement = acceleration / -w^2, with the
    lowest frequencies removed so the record starts and ends at rest).
    """
    t = np.arange(n) / fps
    T = n / fps
    f = np.fft.rfftfreq(n, 1.0 / fps)
    w, wg = 2 * np.pi * f, 2 * np.pi * f_g_hz
    kt = (wg**4 + (2 * zeta_g * wg * w) ** 2) / ((wg**2 - w**2) ** 2 + (2 * zeta_g * wg * w) ** 2)
    acc = np.fft.rfft(rng.standard_normal(n)) * np.sqrt(kt)
    disp = np.zeros_like(acc)
    ok = f > 0.3
    disp[ok] = -acc[ok] / w[ok] ** 2
    x = np.fft.irfft(disp, n=n)
    t1, t2 = 0.15 * T, 0.55 * T
    env = np.where(t < t1, (t / t1) ** 2, np.where(t < t2, 1.0, np.exp(-3.0 * (t - t2) / (T - t2))))
    x = x * env
    x -= x[0]
    peak = np.max(np.abs(x))
    return x / peak if peak > 0 else x


# ---------------------------------------------------------------------------------------------- haze
@dataclass(frozen=True)
class HazeModel:
    """Heat-haze image jitter per target (an error source, not truth; METHOD.md §4 "heat haze").

    Each target's image is shifted by an AR(1) series (correlation time ``corr_time_s``), independent in x and y
    and between targets, with std ``std_px_at_ref * (distance / ref_distance_m) ** exponent`` px.
    """

    std_px_at_ref: float = 0.05
    ref_distance_m: float = 50.0
    exponent: float = 1.0
    corr_time_s: float = 0.15

    def std_px(self, distance_m: float) -> float:
        return float(self.std_px_at_ref * (distance_m / self.ref_distance_m) ** self.exponent)

    def series(self, distances_m: list[float], n: int, fps: float, rng: np.random.Generator) -> F64:
        """Jitter ``(n_targets, n, 2)`` px."""
        return np.stack([ar1(n, fps, self.corr_time_s, self.std_px(d), rng, dims=2) for d in distances_m])
