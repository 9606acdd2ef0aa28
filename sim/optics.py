"""What real cameras bring that the ideal renderer does not: non-Gaussian blur, uneven light, a real sensor.

The corner model of :mod:`bridgecam.detect.xcorner` assumes a Gaussian edge profile, uniform light and
constant noise. This module renders the departures from that, still with exact truth (the geometric corners of
:meth:`BoardSpec.inner_corners_px`), so that the detector can be measured against them (bench/corners.py, part d):

- **Point-spread functions** (:class:`PSF`): a point-symmetric mixture of shifted isotropic Gaussians of the
  board's ``blur_sigma_px``. Each component is rendered exactly by :func:`bridgecam.sim.render.render` (the board
  shifted by the component's offset) and the image is their weighted sum, so the image is the exact image of that
  PSF. Built-ins: a defocus disk (rings of points filling a disk), astigmatism (a Gauss-Hermite line along one
  axis: an elliptical blur) and linear motion blur (a uniform line).
- **Illumination on the object** (``illumination_gradient_per_px``): the scene radiance times
  ``L(p) = 1 + g . (p - p0)``, applied *before* the blur. For a Gaussian component of variance ``s0**2`` and a
  linear ``L``, ``G * (L R) = L (G * R) + s0**2 g . grad(G * R)`` exactly; the pixel integral of ``L B`` adds
  ``g . grad(B) / 12``. Gradients come from central differences of the exact renderer (shifted by +-1e-3 px).
- **Vignetting** (``vignetting``): the sensor irradiance times ``V(p) = 1 - k (r / r_max)**2`` about the image
  centre, applied after the blur (a lens property at the image plane), with the same 1/12 pixel term.
- **Sensor** (:class:`Sensor`): shot noise of variance ``gain * I`` plus read noise (8-bit DN units),
  conversion to ``bits`` (8, 10, 12, 16) with clipping at full scale (saturation), or a float image in [0, 1].

All grey levels are given in 8-bit DN; the sensor scales them to its bit depth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bridgecam.sim.render import BoardSpec, render

F64 = NDArray[np.float64]
_FD_STEP_PX = 1e-3


@dataclass(frozen=True)
class PSF:
    """A point-spread function as a mixture of isotropic Gaussians (the board's ``blur_sigma_px``) at offsets.

    ``offsets_px`` (K, 2) and ``weights`` (K,) summing to 1; point-symmetric (each offset's negative has the same
    weight), so a corner's image stays centred on the geometric corner.
    """

    offsets_px: F64 = field(default_factory=lambda: np.zeros((1, 2)))
    weights: F64 = field(default_factory=lambda: np.ones(1))
    name: str = "gaussian"

    @staticmethod
    def gaussian() -> PSF:
        return PSF()

    @staticmethod
    def defocus_disk(radius_px: float, n_rings: int = 4) -> PSF:
        """A uniform disk of ``radius_px`` (defocus), sampled by rings of points equally spaced in angle."""
        pts, w = [np.zeros(2)], [1.0]
        for i in range(1, n_rings + 1):
            r = radius_px * i / n_rings
            m = 6 * i  # even: point-symmetric
            ang = 2 * np.pi * (np.arange(m) + 0.5 * (i % 2)) / m
            pts.extend(np.column_stack([r * np.cos(ang), r * np.sin(ang)]))
            w.extend([float(i)] * m)  # area of the annulus ~ radius
        weights = np.array(w) / np.sum(w)
        return PSF(np.array(pts), weights, f"defocus disk r={radius_px:g} px")

    @staticmethod
    def astigmatic(extra_sigma_px: float, angle_deg: float = 0.0, n: int = 9) -> PSF:
        """An elliptical blur: the isotropic blur convolved with a 1-D Gaussian of ``extra_sigma_px`` along
        ``angle_deg`` (Gauss-Hermite nodes)."""
        x, w = np.polynomial.hermite_e.hermegauss(n)
        u = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
        return PSF(
            np.outer(x * extra_sigma_px, u), w / w.sum(), f"astigmatic +{extra_sigma_px:g} px at {angle_deg:g} deg"
        )

    @staticmethod
    def motion(length_px: float, angle_deg: float = 0.0, n: int | None = None) -> PSF:
        """Linear motion blur: a uniform line of ``length_px`` along ``angle_deg``."""
        k = n if n is not None else max(3, 2 * math.ceil(2.0 * length_px) + 1)
        t = np.linspace(-0.5, 0.5, k) * length_px
        u = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
        return PSF(np.outer(t, u), np.full(k, 1.0 / k), f"motion {length_px:g} px at {angle_deg:g} deg")


@dataclass(frozen=True)
class Sensor:
    """A sensor: noise in 8-bit DN units, then conversion to ``bits`` with clipping, or a float image in [0, 1].

    ``bits = 0`` gives float64 in [0, 1] (``I / 255``, clipped, not quantised).
    """

    bits: int = 8
    read_noise_dn: float = 2.0
    shot_noise_gain: float = 0.0

    @property
    def full_scale(self) -> float:
        return 1.0 if self.bits == 0 else float(2**self.bits - 1)

    def expose(self, irradiance_dn: F64, rng: np.random.Generator) -> NDArray[np.generic]:
        """Noise, scaling, clipping, quantisation of an irradiance image (8-bit DN units)."""
        img = np.asarray(irradiance_dn, dtype=np.float64)
        var = self.read_noise_dn**2 + self.shot_noise_gain * np.maximum(img, 0.0)
        img = img + rng.standard_normal(img.shape) * np.sqrt(var)
        if self.bits == 0:
            return np.clip(img / 255.0, 0.0, 1.0)
        scaled = img * (self.full_scale / 255.0)
        dtype = np.uint8 if self.bits <= 8 else np.uint16
        return np.clip(np.rint(scaled), 0, self.full_scale).astype(dtype)

    def variance_out(self, irradiance_dn: F64) -> F64:
        """Per-pixel noise variance in output units (for the Cramér-Rao bound), quantisation included."""
        k = (1.0 / 255.0) if self.bits == 0 else self.full_scale / 255.0
        var = self.read_noise_dn**2 + self.shot_noise_gain * np.maximum(irradiance_dn, 0.0)
        return var * k * k + (0.0 if self.bits == 0 else 1.0 / 12.0)


@dataclass(frozen=True)
class Optics:
    """Model mismatch of one camera (module docstring). The default is the ideal renderer's camera."""

    psf: PSF = field(default_factory=PSF)
    illumination_gradient_per_px: tuple[float, float] = (0.0, 0.0)
    illumination_origin_xy_px: tuple[float, float] = (0.0, 0.0)
    vignetting: float = 0.0
    image_size_wh: tuple[int, int] = (4096, 2160)


def _shifted(board: BoardSpec, dx: float, dy: float) -> BoardSpec:
    return board.shifted(dx, dy) if (dx != 0.0 or dy != 0.0) else board


def _render_shift(
    shape_hw: tuple[int, int], boards: Sequence[BoardSpec], bg: float, origin: tuple[float, float], dx: float, dy: float
) -> F64:
    """Exact render of the scene (boards and background) translated by (dx, dy); the background is uniform."""
    return np.asarray(render(shape_hw, [_shifted(b, dx, dy) for b in boards], bg, origin_xy_px=origin, quantize=False))


def render_optics(
    shape_hw: tuple[int, int],
    boards: Sequence[BoardSpec],
    optics: Optics,
    background_dn: float = 120.0,
    *,
    origin_xy_px: tuple[float, float] = (0.0, 0.0),
) -> F64:
    """Noise-free sensor irradiance (8-bit DN, float64) of boards seen through ``optics`` (module docstring)."""
    H, W = int(shape_hw[0]), int(shape_hw[1])
    ox, oy = float(origin_xy_px[0]), float(origin_xy_px[1])
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    X, Y = xx + ox, yy + oy
    g = np.asarray(optics.illumination_gradient_per_px, dtype=np.float64)
    p0 = np.asarray(optics.illumination_origin_xy_px, dtype=np.float64)
    lit = bool(np.any(g != 0.0))
    h = _FD_STEP_PX
    out = np.zeros((H, W))
    grad_x = np.zeros((H, W))
    grad_y = np.zeros((H, W))
    for (dx, dy), w in zip(optics.psf.offsets_px, optics.psf.weights):
        B = _render_shift((H, W), boards, background_dn, (ox, oy), float(dx), float(dy))
        if not lit:
            out += w * B
            continue
        L = 1.0 + g[0] * (X - dx - p0[0]) + g[1] * (Y - dy - p0[1])
        out += w * L * B
        gx = (
            _render_shift((H, W), boards, background_dn, (ox, oy), dx - h, dy)
            - _render_shift((H, W), boards, background_dn, (ox, oy), dx + h, dy)
        ) / (2 * h)  # d/dx of B(p) = -d/d(shift)
        gy = (
            _render_shift((H, W), boards, background_dn, (ox, oy), dx, dy - h)
            - _render_shift((H, W), boards, background_dn, (ox, oy), dx, dy + h)
        ) / (2 * h)
        s0 = max(float(b.blur_sigma_px) for b in boards) if boards else 0.0
        out += w * (s0**2 + 1.0 / 12.0) * (g[0] * gx + g[1] * gy)
        grad_x += w * gx
        grad_y += w * gy
    if optics.vignetting:
        cw, ch = 0.5 * (optics.image_size_wh[0] - 1), 0.5 * (optics.image_size_wh[1] - 1)
        r2max = cw * cw + ch * ch
        V = 1.0 - optics.vignetting * ((X - cw) ** 2 + (Y - ch) ** 2) / r2max
        dVx = -2.0 * optics.vignetting * (X - cw) / r2max
        dVy = -2.0 * optics.vignetting * (Y - ch) / r2max
        if not lit:  # image gradient for the pixel-area term
            grad_x = (np.roll(out, -1, 1) - np.roll(out, 1, 1)) / 2.0
            grad_y = (np.roll(out, -1, 0) - np.roll(out, 1, 0)) / 2.0
        out = V * out + (dVx * grad_x + dVy * grad_y) / 12.0
    return out
