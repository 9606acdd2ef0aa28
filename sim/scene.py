"""A synthetic Scheimpflug scene with exact truth: camera, targets, motion, blur, noise (METHOD.md §1, §5).

World frame = the camera's reference pose: origin at the camera centre, x right, y down, z along the optical axis
(depth, along the bridge), metres. Targets face the camera: each plate lies in a plane ``z = const`` (before its own
displacement), target-plane x along world x and target-plane y along world y. A target's centre (the mean of its
two inner corners, METHOD.md §1) is ``center_world_m`` plus its displacement at the frame.

Truth is the exact projection of the corners with :meth:`CameraModel.project_world` (OpenCV convention, pixel
centres at integers). The rendered image of each board uses the homography that the same camera and pose induce
on the target plane, so truth and image agree exactly (a tilted pinhole without lens distortion maps planes
projectively). Heat-haze jitter moves the image but not the truth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

from bridgecam.schemas.camera import CameraModel, tilt_matrix
from bridgecam.sim.motion import CameraMotionSeries, HazeModel
from bridgecam.sim.render import BoardSpec, render, render_points

F64 = NDArray[np.float64]


class SceneError(ValueError):
    """An inconsistent scene (bad shapes, unknown target, target behind the camera, lens distortion)."""


# ---------------------------------------------------------------------------------------------- blur
def defocus_blur_px(
    depth_m: float | F64,
    *,
    scheimpflug: bool = True,
    focus_m: float | None = None,
    focal_length_mm: float = 135.0,
    f_number: float = 8.0,
    pixel_pitch_um: float = 3.45,
    base_sigma_px: float = 0.8,
    depth_range_m: tuple[float, float] | None = None,
    scheimpflug_residual_px: float = 0.4,
) -> F64:
    """Gaussian PSF sigma (px) of a target at ``depth_m`` (METHOD.md §1: why the sensor is tilted).

    Scheimpflug camera (``scheimpflug=True``): the plane of sharp focus runs along the bridge, so every target is
    nearly sharp; the sigma grows linearly from ``base_sigma_px`` at the near end of ``depth_range_m`` to
    ``base_sigma_px + scheimpflug_residual_px`` at the far end (residual focus error, optics; 0.8-1.2 px by default).

    Conventional camera focused at ``focus_m``: thin-lens circle of confusion of diameter
    ``c = (f / N) * f * |d - d_f| / (d * (d_f - f))``; a uniform disk of diameter c has per-axis std ``c / 4``,
    added in quadrature to ``base_sigma_px``.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    if scheimpflug:
        if depth_range_m is None:
            return np.full(d.shape, base_sigma_px)
        near, far = depth_range_m
        u = np.clip((d - near) / max(far - near, 1e-9), 0.0, 1.0)
        return base_sigma_px + scheimpflug_residual_px * u
    if focus_m is None:
        raise SceneError("a conventional camera needs focus_m")
    f_m = focal_length_mm * 1e-3
    aperture_m = f_m / f_number
    coc_m = aperture_m * f_m * np.abs(d - focus_m) / (d * (focus_m - f_m))
    coc_px = coc_m / (pixel_pitch_um * 1e-6)
    return np.sqrt(base_sigma_px**2 + (coc_px / 4.0) ** 2)


@lru_cache(maxsize=16)
def _quantised_gaussian_lut(mean_dn: float, std_dn: float) -> NDArray[np.uint8]:
    """65536-entry table mapping a uniform uint16 to ``clip(round(N(mean, std)), 0, 255)`` (inverse CDF)."""
    edges = np.arange(256) + 0.5  # value k covers (k - 0.5, k + 0.5]
    cdf = ndtr((edges - mean_dn) / std_dn)  # P(X <= k + 0.5)
    u = (np.arange(65536) + 0.5) / 65536.0
    lut = np.searchsorted(cdf, u).clip(0, 255).astype(np.uint8)
    lut.setflags(write=False)
    return lut


# ---------------------------------------------------------------------------------------------- scene parts
@dataclass(frozen=True)
class CameraSpec:
    """Physical camera data (what a site config records); ``.model()`` gives the ideal :class:`CameraModel`."""

    focal_length_mm: float = 135.0
    pixel_pitch_um: float = 3.45
    width_px: int = 4096
    height_px: int = 2160
    tilt_deg: float = 5.1
    tilt_direction: Literal["left", "right"] = "right"

    def model(self) -> CameraModel:
        return CameraModel.from_physical(
            self.focal_length_mm, self.pixel_pitch_um, self.width_px, self.height_px, self.tilt_deg, self.tilt_direction
        )

    @property
    def focal_length_px(self) -> float:
        return self.focal_length_mm / (self.pixel_pitch_um * 1e-3)


@dataclass
class SimTarget:
    """One target: id, role (``"reference"`` or ``"measuring"``), centre at the reference pose (world, m)."""

    id: str
    role: str
    center_world_m: F64
    blur_sigma_px: float | None = None

    def __post_init__(self) -> None:
        self.center_world_m = np.asarray(self.center_world_m, dtype=np.float64).reshape(3)
        if self.role not in ("reference", "measuring"):
            raise SceneError(f"target {self.id}: role must be 'reference' or 'measuring', got {self.role!r}")


@dataclass(frozen=True)
class UnitSpec:
    """A measuring unit (METHOD.md §1): reference target ids (>= 2) and the measuring targets between them."""

    id: str
    references: tuple[str, ...]
    measuring: tuple[str, ...]


@dataclass(frozen=True)
class FrameTruth:
    """Exact truth of one frame.

    ``corners_xy_px[id]`` (2,2): exact projections of the two inner corners (corner 0 left), OpenCV convention.
    ``displacement_mm[id]`` (3,): the target's true displacement (x, y, z) from its reference position, mm.
    ``cam_rotvec_rad`` / ``cam_translation_m`` (3,): camera motion (see :mod:`bridgecam.sim.motion`).
    ``haze_px[id]`` (2,): heat-haze image shift applied when rendering; an error source, not part of the truth.
    """

    seq: int
    t_ns: int
    corners_xy_px: dict[str, F64]
    displacement_mm: dict[str, F64]
    cam_rotvec_rad: F64
    cam_translation_m: F64
    haze_px: dict[str, F64]


@dataclass
class Scene:
    """A synthetic scene: camera + targets + per-frame motion + image model (module docstring)."""

    camera: CameraModel
    fps: float
    n_frames: int
    targets: list[SimTarget]
    camera_motion: CameraMotionSeries
    target_motion: dict[str, F64] = field(default_factory=dict)
    black_dn: float = 30.0
    white_dn: float = 220.0
    background_dn: float = 120.0
    read_noise_dn: float = 1.5
    shot_noise_gain: float = 0.02
    haze: HazeModel | None = None
    seed: int = 0
    name: str = "custom"
    camera_spec: CameraSpec = field(default_factory=CameraSpec)
    units: list[UnitSpec] = field(default_factory=list)
    scheimpflug: bool = True
    focus_m: float | None = None
    f_number: float = 8.0
    base_sigma_px: float = 0.8
    square_mm: float = 100.0
    t0_ns: int = 1_700_000_000_000_000_000
    description: str = ""
    pixel_aperture: Literal["area", "point"] = "area"
    """How a pixel samples the PSF-blurred irradiance: ``"area"`` integrates it over the pixel (100 % fill
    factor, the default); ``"point"`` samples it at the pixel centre, the exact image of a sensor with small
    apertures (the optics' Gaussian PSF is then the whole PSF). Both are exact; ``"point"`` renders several
    times faster (one evaluation per pixel instead of a Gauss-Legendre grid). A camera with lens distortion
    (``camera.dist[:12]``) needs ``"point"``: each pixel centre is mapped into the undistorted image (the
    camera without its lens terms, :meth:`ideal_camera`), where the boards are exact projective polygons, and
    the blurred irradiance is sampled there; the truth is the distorted projection, so the image and the truth
    agree to the PSF's own shape (a Gaussian in the undistorted image, stretched by the lens' local scale)."""
    _haze_cache: F64 | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.camera.has_lens_distortion and self.pixel_aperture != "point":
            raise SceneError(
                "a camera with lens distortion renders with pixel_aperture='point' only (the pixel centres are "
                "mapped into the undistorted image; an area integral over a curved pixel would not be exact)"
            )
        if len(self.camera_motion) != self.n_frames:
            raise SceneError(f"camera_motion has {len(self.camera_motion)} frames, scene has {self.n_frames}")
        ids = [t.id for t in self.targets]
        if len(set(ids)) != len(ids):
            raise SceneError("duplicate target ids")
        for tid, m in list(self.target_motion.items()):
            if tid not in ids:
                raise SceneError(f"target_motion for unknown target {tid!r}")
            arr = np.asarray(m, dtype=np.float64)
            if arr.shape != (self.n_frames, 3):
                raise SceneError(f"target_motion[{tid!r}] must be ({self.n_frames}, 3) m, got {arr.shape}")
            self.target_motion[tid] = arr
        depths = [float(t.center_world_m[2]) for t in self.targets]
        if min(depths) <= 0:
            raise SceneError("every target must be in front of the camera (z > 0)")
        sig = defocus_blur_px(
            np.array(depths),
            scheimpflug=self.scheimpflug,
            focus_m=self.focus_m,
            focal_length_mm=self.camera_spec.focal_length_mm,
            f_number=self.f_number,
            pixel_pitch_um=self.camera_spec.pixel_pitch_um,
            base_sigma_px=self.base_sigma_px,
            depth_range_m=(min(depths), max(depths)),
        )
        for t, s in zip(self.targets, sig):
            if t.blur_sigma_px is None:
                t.blur_sigma_px = float(s)

    # ------------------------------------------------------------------ lookup
    def target(self, target_id: str) -> SimTarget:
        for t in self.targets:
            if t.id == target_id:
                return t
        raise KeyError(target_id)

    @property
    def target_ids(self) -> list[str]:
        return [t.id for t in self.targets]

    def t_ns(self, i: int) -> int:
        return self.t0_ns + int(round(i * 1e9 / self.fps))

    # ------------------------------------------------------------------ geometry
    def pose(self, i: int) -> tuple[F64, F64]:
        """OpenCV pose ``(R_cam_from_world, t_cam_m)`` of frame ``i``."""
        return self.camera_motion.pose(i)

    def displacement_m(self, target_id: str, i: int) -> F64:
        m = self.target_motion.get(target_id)
        return np.zeros(3) if m is None else m[i].copy()

    def _plate_origin_world_m(self, t: SimTarget, i: int) -> F64:
        """World position of the plate's top-left (target-plane origin) at frame ``i``."""
        s_m = self.square_mm * 1e-3
        return t.center_world_m + self.displacement_m(t.id, i) - np.array([1.5 * s_m, 1.0 * s_m, 0.0])

    def corners_world_m(self, i: int) -> dict[str, F64]:
        """Inner-corner world positions ``(2,3)`` m per target at frame ``i`` (corner 0 left)."""
        s_m = self.square_mm * 1e-3
        out = {}
        for t in self.targets:
            o = self._plate_origin_world_m(t, i)
            out[t.id] = np.array([o + [s_m, s_m, 0.0], o + [2 * s_m, s_m, 0.0]])
        return out

    def haze_px(self) -> F64 | None:
        """Heat-haze jitter ``(n_targets, n_frames, 2)`` px (cached), or None without haze."""
        if self.haze is None:
            return None
        if self._haze_cache is None:
            rng = np.random.default_rng([self.seed, 0x4A2E])
            d = [float(t.center_world_m[2]) for t in self.targets]
            self._haze_cache = self.haze.series(d, self.n_frames, self.fps, rng)
        return self._haze_cache

    def truth(self, i: int) -> FrameTruth:
        """Exact truth of frame ``i`` (:class:`FrameTruth`)."""
        self._check_frame(i)
        R, t = self.pose(i)
        cw = self.corners_world_m(i)
        corners = {tid: self.camera.project_world(p, R, t) for tid, p in cw.items()}
        disp = {tg.id: self.displacement_m(tg.id, i) * 1e3 for tg in self.targets}
        hz = self.haze_px()
        haze = {tg.id: (hz[k, i].copy() if hz is not None else np.zeros(2)) for k, tg in enumerate(self.targets)}
        return FrameTruth(
            seq=i,
            t_ns=self.t_ns(i),
            corners_xy_px=corners,
            displacement_mm=disp,
            cam_rotvec_rad=self.camera_motion.rotvec_rad[i].copy(),
            cam_translation_m=self.camera_motion.translation_m[i].copy(),
            haze_px=haze,
        )

    def corners_series_px(self, frames: F64 | list[int] | range) -> dict[str, F64]:
        """Exact corner projections ``(n, 2, 2)`` per target for many frames (vectorised)."""
        idx = np.asarray(list(frames), dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_frames):
            raise SceneError(f"frames outside 0..{self.n_frames - 1}")
        s_m = self.square_mm * 1e-3
        rel = np.array([[-0.5 * s_m, 0.0, 0.0], [0.5 * s_m, 0.0, 0.0]])  # corners relative to the plate centre
        pts = []
        for t in self.targets:
            m = self.target_motion.get(t.id)
            disp = np.zeros((len(idx), 3)) if m is None else m[idx]
            pts.append((t.center_world_m + disp)[:, None, :] + rel[None, :, :])
        P = np.stack(pts, axis=1)  # (n, T, 2, 3) world
        Rw = CameraMotionSeries(self.camera_motion.rotvec_rad[idx], self.camera_motion.translation_m[idx]).rotations()
        C = self.camera_motion.translation_m[idx]
        rel_w = P - C[:, None, None, :]
        Xc = np.einsum("nji,ntkj->ntki", Rw, rel_w)  # R_i.T @ (X - C_i)
        px = self.camera.project(Xc.reshape(-1, 3)).reshape(len(idx), len(self.targets), 2, 2)
        return {t.id: px[:, k] for k, t in enumerate(self.targets)}

    def _homography(self, t: SimTarget, R: F64, tc: F64, i: int) -> F64:
        """``H_img_from_target`` (target-plane mm -> px) for target ``t`` under pose ``(R, tc)`` at frame ``i``."""
        o = self._plate_origin_world_m(t, i)
        M = np.column_stack([R[:, 0] * 1e-3, R[:, 1] * 1e-3, R @ o + tc])  # camera-frame point of (x_mm, y_mm, 1)
        cam = self.camera
        Kp = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
        H = Kp @ tilt_matrix(float(cam.dist[12]), float(cam.dist[13])) @ M
        return H / H[2, 2]

    def boards(self, i: int) -> list[BoardSpec]:
        """Boards of frame ``i`` in painting order (far to near), one per target; see :meth:`board_order`."""
        self._check_frame(i)
        R, tc = self.pose(i)
        out = []
        for k in self.board_order():
            t = self.targets[k]
            H = self._homography(t, R, tc, i)
            out.append(
                BoardSpec(
                    H,
                    self.black_dn,
                    self.white_dn,
                    float(t.blur_sigma_px or self.base_sigma_px),
                    square_mm=self.square_mm,
                )
            )
        return out

    def ideal_camera(self) -> CameraModel:
        """The camera without its lens-distortion terms (the sensor tilt kept): the image the boards are drawn in."""
        dist = self.camera.dist.copy()
        dist[:12] = 0.0
        return CameraModel(
            K=self.camera.K.copy(), dist=dist, width_px=self.camera.width_px, height_px=self.camera.height_px
        )

    def _image_to_ideal(self, px: F64) -> F64:
        """Image pixels ``(N, 2)`` (with the lens' distortion) to the undistorted image of :meth:`ideal_camera`."""
        n = self.camera.normalize(px)
        return self.ideal_camera().project(np.column_stack([n, np.ones(len(n))]))

    def _ideal_to_image(self, px: F64) -> F64:
        """Inverse of :meth:`_image_to_ideal`."""
        n = self.ideal_camera().normalize(px)
        return self.camera.project(np.column_stack([n, np.ones(len(n))]))

    def board_order(self) -> list[int]:
        """Target indices far to near (the painting order of :meth:`boards`)."""
        return sorted(range(len(self.targets)), key=lambda k: -float(self.targets[k].center_world_m[2]))

    # ------------------------------------------------------------------ images
    def render(
        self, i: int, region: tuple[int, int, int, int] | None = None, rng: np.random.Generator | None = None
    ) -> NDArray[np.uint8]:
        """Render frame ``i`` as uint8: the full frame, or the crop ``region = (x0, y0, w, h)`` px.

        Only the targets' footprints are rendered exactly; the rest is the constant background. Noise (read +
        shot, then quantisation) covers the whole output. The default noise generator is seeded by
        ``(seed, i)``, so a frame and any crop of it carry the same noise only when rendered the same way.
        """
        W, H = self.camera.width_px, self.camera.height_px
        return self.render_regions(i, [(0, 0, W, H) if region is None else region], rng=rng)[0]

    def render_regions(
        self, i: int, regions: Sequence[tuple[int, int, int, int]], rng: np.random.Generator | None = None
    ) -> list[NDArray[np.uint8]]:
        """Render the crops ``regions`` (each ``(x0, y0, w, h)`` px) of frame ``i``, exactly as :meth:`render`
        renders each one, with the frame's geometry computed once (region-of-interest capture renders only what
        it sends)."""
        self._check_frame(i)
        boxes = [tuple(int(v) for v in r) for r in regions]
        for r in boxes:
            if r[2] <= 0 or r[3] <= 0:
                raise SceneError(f"region {r}: width and height must be positive")
        rng = np.random.default_rng([self.seed, i]) if rng is None else rng
        boards = self.boards(i)
        hz = self.haze_px()
        jitter = None if hz is None else [tuple(hz[k, i]) for k in self.board_order()]
        footprints = []
        for k, b in enumerate(boards):
            dx, dy = jitter[k] if jitter is not None else (0.0, 0.0)
            poly = b.plate_polygon_px() + np.array([dx, dy])
            m = 7.0 * b.blur_sigma_px + 2.0
            if self.camera.has_lens_distortion:  # the plate's outline in the distorted image, edges sampled densely
                edge = np.linspace(0.0, 1.0, 17)[:-1, None]
                dense = np.concatenate([a + edge * (c - a) for a, c in zip(poly, np.roll(poly, -1, axis=0))])
                poly = self._ideal_to_image(dense)
                m += 2.0
            footprints.append(
                (
                    int(math.floor(poly[:, 0].min() - m)),
                    int(math.floor(poly[:, 1].min() - m)),
                    int(math.ceil(poly[:, 0].max() + m)) + 1,
                    int(math.ceil(poly[:, 1].max() + m)) + 1,
                )
            )
        if self.camera.has_lens_distortion:
            return [self._render_box_distorted(box, boards, footprints, jitter, rng) for box in boxes]
        return [self._render_box(box, boards, footprints, jitter, rng) for box in boxes]

    def _render_box(
        self,
        box: tuple[int, ...],
        boards: list[BoardSpec],
        footprints: list[tuple[int, int, int, int]],
        jitter: list[tuple[float, float]] | None,
        rng: np.random.Generator,
    ) -> NDArray[np.uint8]:
        x0, y0, w, h = box
        bg = float(self.background_dn)
        out = self._background(h, w, rng)
        # each target's footprint: exact render (noise-free float) then its own noise, pasted over the background
        for fx0, fy0, fx1, fy1 in footprints:
            bx0, by0 = max(x0, fx0), max(y0, fy0)
            bx1, by1 = min(x0 + w, fx1), min(y0 + h, fy1)
            if bx0 >= bx1 or by0 >= by1:
                continue
            # include every board overlapping this box so overlaps are painted in order
            sub = render(
                (by1 - by0, bx1 - bx0),
                boards,
                bg,
                origin_xy_px=(bx0, by0),
                read_noise_dn=self.read_noise_dn,
                shot_noise_gain=self.shot_noise_gain,
                rng=rng,
                quantize=True,
                jitter_xy_px=jitter,
                n_gl=1 if self.pixel_aperture == "point" else None,
            )
            out[by0 - y0 : by1 - y0, bx0 - x0 : bx1 - x0] = sub
        return out

    def _background(self, h: int, w: int, rng: np.random.Generator) -> NDArray[np.uint8]:
        """The noisy background of an ``(h, w)`` box: a quantised Gaussian drawn through a 16-bit inverse-CDF
        lookup table (vectorised)."""
        bg = float(self.background_dn)
        std_bg = math.sqrt(self.read_noise_dn**2 + self.shot_noise_gain * max(bg, 0.0))
        if std_bg > 0:
            return _quantised_gaussian_lut(bg, std_bg)[rng.integers(0, 65536, size=(h, w), dtype=np.uint16)]
        return np.full((h, w), int(np.clip(round(bg), 0, 255)), dtype=np.uint8)

    def _render_box_distorted(
        self,
        box: tuple[int, ...],
        boards: list[BoardSpec],
        footprints: list[tuple[int, int, int, int]],
        jitter: list[tuple[float, float]] | None,
        rng: np.random.Generator,
    ) -> NDArray[np.uint8]:
        """:meth:`_render_box` through the lens: the footprint's pixel centres sampled in the undistorted image."""
        x0, y0, w, h = box
        out = self._background(h, w, rng)
        for fx0, fy0, fx1, fy1 in footprints:
            bx0, by0 = max(x0, fx0), max(y0, fy0)
            bx1, by1 = min(x0 + w, fx1), min(y0 + h, fy1)
            if bx0 >= bx1 or by0 >= by1:
                continue
            ys, xs = np.mgrid[by0:by1, bx0:bx1]
            centres = np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64)
            img = render_points(self._image_to_ideal(centres), boards, self.background_dn, jitter_xy_px=jitter)
            var = self.read_noise_dn**2 + self.shot_noise_gain * np.maximum(img, 0.0)
            if np.any(var > 0):
                img = img + rng.standard_normal(img.shape) * np.sqrt(var)
            sub = np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(by1 - by0, bx1 - bx0)
            out[by0 - y0 : by1 - y0, bx0 - x0 : bx1 - x0] = sub
        return out

    def _check_frame(self, i: int) -> None:
        if not 0 <= i < self.n_frames:
            raise SceneError(f"frame {i} outside 0..{self.n_frames - 1}")
