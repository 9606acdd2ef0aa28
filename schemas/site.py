"""Site configuration: one bridge, one camera, its targets and measuring units (pydantic, TOML file).

The format is documented field by field in ``docs/site-config.md`` and by the commented example
``examples/site-folder.toml``. Every invalid file is rejected with :class:`SiteConfigError`, whose message
names the field and the reason.
"""

from __future__ import annotations

import math
import tomllib
from enum import Enum
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from bridgecam.schemas.camera import CameraModel
from bridgecam.schemas.ids import ID_REGEX

ID = Annotated[str, Field(pattern=ID_REGEX)]
"""Ids become Zenoh key chunks and Parquet partition values: no '/', '*', '$', '?', '#', '=' or spaces."""


class SiteConfigError(ValueError):
    """An invalid site configuration; the message names the field and why."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Role(str, Enum):
    reference = "reference"
    measuring = "measuring"


class CompensationMethod(str, Enum):
    none = "none"
    paper = "paper"
    full_pose = "full_pose"


class Calibration(_Strict):
    """Full OpenCV intrinsics from ``cv2.calibrateCamera(flags=CALIB_TILTED_MODEL)``."""

    camera_matrix: list[list[float]] = Field(description="3x3 K matrix, px")
    dist_coeffs: list[float] = Field(description="up to 14 coefficients (k1,k2,p1,p2,k3,k4,k5,k6,s1..s4,tau_x,tau_y)")

    @field_validator("camera_matrix")
    @classmethod
    def _k_shape(cls, v: list[list[float]]) -> list[list[float]]:
        if len(v) != 3 or any(len(r) != 3 for r in v):
            raise ValueError("must be a 3x3 matrix")
        if v[0][0] <= 0 or v[1][1] <= 0:
            raise ValueError("focal lengths fx, fy must be positive")
        return v

    @field_validator("dist_coeffs")
    @classmethod
    def _dist_len(cls, v: list[float]) -> list[float]:
        if len(v) not in (4, 5, 8, 12, 14):
            raise ValueError("OpenCV accepts 4, 5, 8, 12 or 14 distortion coefficients")
        return v


class CameraConfig(_Strict):
    id: ID = Field(default="cam0", description="camera id (a Zenoh key chunk and Parquet partition)")
    focal_length_mm: float = Field(gt=0, description="lens focal length f")
    pixel_pitch_um: float = Field(gt=0, description="sensor pixel pitch p")
    width_px: int = Field(gt=16, le=65536, description="image width W")
    height_px: int = Field(gt=16, le=65536, description="image height H")
    tilt_deg: float = Field(ge=0, lt=30, description="Scheimpflug tilt alpha, read off the adapter")
    tilt_direction: Literal["left", "right"] = "right"
    fps: float = Field(default=30.0, gt=0, le=10000, description="frame rate (pacing, time stamps of recorded frames)")
    calibration: Calibration | None = Field(default=None, description="optional [camera.calibration] table")

    def model(self) -> CameraModel:
        """The camera model: the calibration when given, else the ideal camera from the physical data."""
        if self.calibration is not None:
            return CameraModel(
                K=np.array(self.calibration.camera_matrix, dtype=float),
                dist=np.array(self.calibration.dist_coeffs, dtype=float),
                width_px=self.width_px,
                height_px=self.height_px,
            )
        return CameraModel.from_physical(
            self.focal_length_mm, self.pixel_pitch_um, self.width_px, self.height_px, self.tilt_deg, self.tilt_direction
        )

    @property
    def focal_length_px(self) -> float:
        return self.focal_length_mm / (self.pixel_pitch_um * 1e-3)


class Pattern(_Strict):
    """The target's checkerboard; the default is the paper's 3x2 board of 100 mm squares (two X-corners)."""

    cols: int = Field(default=3, ge=3, le=3, description="squares across (only 3x2 boards are supported)")
    rows: int = Field(default=2, ge=2, le=2, description="squares down")
    square_mm: float = Field(default=100.0, gt=1, le=2000)

    @property
    def corner_spacing_mm(self) -> float:
        """D of Eq. 1: distance between the two X-corners."""
        return self.square_mm


class TargetConfig(_Strict):
    id: ID = Field(description="target id")
    role: Role = Field(description="reference (static, on a pier) or measuring (on the deck)")
    pattern: Pattern = Field(default=Pattern(), description="checkerboard geometry")
    approx_xy_px: tuple[float, float] | None = Field(default=None, description="approximate target centre in the image")
    search_region_px: tuple[int, int, int, int] | None = Field(default=None, description="x0, y0, width, height")
    distance_m: float | None = Field(default=None, gt=0, description="approximate camera distance (survey)")

    @model_validator(mode="after")
    def _where(self) -> TargetConfig:
        if self.search_region_px is not None:
            x0, y0, w, h = self.search_region_px
            if w <= 0 or h <= 0 or x0 < 0 or y0 < 0:
                raise ValueError("search_region_px must be x0 >= 0, y0 >= 0, width > 0, height > 0")
        return self


class UnitConfig(_Strict):
    """A measuring unit: two reference targets on adjacent piers and the measuring targets between them."""

    id: ID = Field(description="unit id")
    references: list[ID] = Field(min_length=2, description="reference target ids; the paper uses exactly two")
    measuring: list[ID] = Field(default_factory=list, description="measuring target ids between the references")

    @model_validator(mode="after")
    def _distinct(self) -> UnitConfig:
        if len(set(self.references)) != len(self.references):
            raise ValueError("references must be distinct targets")
        if set(self.references) & set(self.measuring):
            raise ValueError("a target cannot be both a reference and a measuring target of one unit")
        return self


class AlarmConfig(_Strict):
    target: ID = Field(description="target id")
    max_abs_mm: float | None = Field(default=None, gt=0, description="alarm when |d| exceeds this (x or y)")
    max_rate_mm_per_s: float | None = Field(default=None, gt=0, description="alarm when |dd/dt| exceeds this")


class SourceConfig(_Strict):
    kind: Literal["synthetic", "folder", "video", "camera"] = Field(default="synthetic", description="source kind")
    scenario: str = Field(default="bridge-model", description="synthetic scenario name (bridgecam sim --list)")
    path: str | None = Field(default=None, description="folder, video file, device index, URL or GStreamer pipeline")
    duration_s: float | None = Field(default=None, gt=0, description="stop after this long (frames = duration * fps)")
    pace: Literal["realtime", "fast"] = Field(
        default="realtime", description="realtime: at camera.fps; fast: as fast as possible"
    )

    @model_validator(mode="after")
    def _path(self) -> SourceConfig:
        if self.kind in ("folder", "video", "camera") and not self.path:
            raise ValueError(f"source kind '{self.kind}' needs 'path'")
        return self


class DetectConfig(_Strict):
    half_window_px: int | None = Field(
        default=None, ge=4, le=64, description="corner-fit window half-size; auto when unset"
    )
    search_margin_px: int = Field(default=80, ge=8, description="jump-search margin around the prediction")
    roi_margin_px: int = Field(
        default=64,
        ge=4,
        le=2000,
        description=(
            "ROI mode: the widest margin around a tracked target's corner-fit windows in the regions capture sends "
            "(right after acquisition or a jump; it narrows while the prediction is good)"
        ),
    )
    roi_min_margin_px: int = Field(
        default=4,
        ge=1,
        le=2000,
        description="ROI mode: the narrowest margin, while the constant-velocity prediction is good",
    )
    min_contrast_dn: float = Field(default=15.0, gt=0, description="doubtful below this black-white contrast")
    max_sigma_px: float = Field(default=0.25, gt=0, description="doubtful when a corner's uncertainty is above this")


class CompensationConfig(_Strict):
    method: CompensationMethod = Field(default=CompensationMethod.full_pose, description="primary method")
    also_compute: list[CompensationMethod] = Field(
        default_factory=list, description="extra methods recorded side by side"
    )
    degenerate_ratio: float = Field(
        default=0.02, gt=0, lt=1, description="|s_B g_B - s_A g_A| / mean below this is degenerate"
    )
    tilt_check_tolerance_deg: float = Field(default=0.5, gt=0, description="warn when the estimated tilt differs more")
    weak_components: Literal["auto", "estimate", "hold"] = Field(
        default="auto",
        description=(
            "full pose: camera roll and translation along the optical axis, which two references observe only "
            "weakly. auto: each is estimated only while the data show it beyond its noise (METHOD.md §4, model "
            "selection), else held at 0 as the paper does; estimate: always (6-DoF); hold: never (4-DoF)"
        ),
    )
    out_of_plane: bool | Literal["auto"] = Field(
        default="auto",
        description=(
            "full pose: solve each target's motion along the bridge (d_z) from its corner separation. auto: per "
            "target, a Kalman filter fed every frame (docs/method.md), its value used while the data show the "
            "target moving beyond its noise; true: the per-frame value on every frame; false: never (d_z = 0)"
        ),
    )
    out_of_plane_window_s: float = Field(
        default=0.0,
        ge=0,
        le=600,
        description=(
            "out_of_plane = true only: causal local-linear smoothing window of the per-frame d_z; 0 = per frame "
            "(a window lags real motion; auto uses its Kalman filter instead)"
        ),
    )
    model_window_frames: int = Field(
        default=300, ge=1, le=100_000, description="frames over which auto decides what is estimated"
    )
    model_burst_z: float = Field(
        default=6.0, gt=0, description="auto: an offset or a frame beyond this many sigma is estimated at once"
    )
    datum_frames: int = Field(
        default=1,
        ge=1,
        le=10_000,
        description="frames (all targets of the unit OK) averaged into a unit's datum (reference epoch)",
    )


_KEY_FORBIDDEN = set("*$?#")


class NotifyConfig(_Strict):
    """Where alarms go (``bridgecam notify``): webhooks, e-mail over SMTP and a Zenoh key, with retries."""

    webhooks: list[str] = Field(default_factory=list, description="http(s) URLs that get a JSON POST per notification")
    webhook_timeout_s: float = Field(default=5.0, gt=0, le=120, description="timeout of one webhook request")
    smtp_host: str | None = Field(default=None, description="SMTP server; e-mail is off when unset")
    smtp_port: int = Field(default=25, ge=1, le=65535, description="SMTP port")
    smtp_from: str | None = Field(default=None, description="sender address (required with smtp_host)")
    smtp_to: list[str] = Field(default_factory=list, description="recipients (at least one with smtp_host)")
    smtp_starttls: bool = Field(default=False, description="upgrade the connection with STARTTLS")
    smtp_user: str | None = Field(default=None, description="SMTP login user (password from smtp_password_env)")
    smtp_password_env: str | None = Field(default=None, description="environment variable holding the password")
    zenoh: bool = Field(default=True, description="also publish each notification as JSON on zenoh_key")
    zenoh_key: str | None = Field(
        default=None, description="Zenoh key of the notifications (default bridgecam/<bridge>/<camera>/notifications)"
    )
    retry_attempts: int = Field(default=6, ge=1, le=100, description="delivery attempts per notification and sink")
    retry_initial_s: float = Field(default=1.0, gt=0, le=3600, description="first retry delay; doubles each time")
    retry_max_s: float = Field(default=60.0, gt=0, le=86400, description="longest retry delay")
    clear_hold_s: float = Field(
        default=0.0, ge=0, le=86400, description="an alarm raised again within this long after clearing is one episode"
    )
    reminder_s: float | None = Field(
        default=None, gt=0, description="repeat an open, unacknowledged episode this often (off when unset)"
    )

    @field_validator("webhooks")
    @classmethod
    def _urls(cls, v: list[str]) -> list[str]:
        for url in v:
            scheme, sep, rest = url.partition("://")
            if scheme not in ("http", "https") or not sep or not rest.split("/")[0]:
                raise ValueError(f"webhook {url!r} is not an http:// or https:// URL with a host")
        return v

    @field_validator("smtp_to")
    @classmethod
    def _addresses(cls, v: list[str]) -> list[str]:
        for a in v:
            if "@" not in a or a.startswith("@") or a.endswith("@") or " " in a:
                raise ValueError(f"{a!r} is not an e-mail address")
        return v

    @field_validator("zenoh_key")
    @classmethod
    def _key(cls, v: str | None) -> str | None:
        if v is not None and (not v or set(v) & _KEY_FORBIDDEN or v.startswith("/") or v.endswith("/") or "//" in v):
            raise ValueError(f"{v!r} is not a concrete Zenoh key (no wildcards, no empty chunks)")
        return v

    @model_validator(mode="after")
    def _smtp(self) -> NotifyConfig:
        if self.smtp_host is not None and (not self.smtp_from or not self.smtp_to):
            raise ValueError("smtp_host needs smtp_from and at least one smtp_to address")
        if self.smtp_from is not None and "@" not in self.smtp_from:
            raise ValueError(f"smtp_from {self.smtp_from!r} is not an e-mail address")
        if self.retry_initial_s > self.retry_max_s:
            raise ValueError("retry_initial_s must not exceed retry_max_s")
        return self


class SiteConfig(_Strict):
    bridge: ID = Field(description="bridge id (a Zenoh key chunk and Parquet partition)")
    camera: CameraConfig = Field(description="[camera] table")
    targets: list[TargetConfig] = Field(min_length=2, description="[[targets]] array")
    units: list[UnitConfig] = Field(min_length=1, description="[[units]] array")
    alarms: list[AlarmConfig] = Field(default_factory=list, description="[[alarms]] array")
    source: SourceConfig = Field(default=SourceConfig(), description="[source] table")
    detect: DetectConfig = Field(default=DetectConfig(), description="[detect] table")
    compensation: CompensationConfig = Field(default=CompensationConfig(), description="[compensation] table")
    notify: NotifyConfig = Field(default=NotifyConfig(), description="[notify] table (bridgecam notify)")

    @model_validator(mode="after")
    def _consistent(self) -> SiteConfig:
        ids = [t.id for t in self.targets]
        dup = {i for i in ids if ids.count(i) > 1}
        if dup:
            raise ValueError(f"targets: duplicate target id(s) {sorted(dup)}")
        by_id = {t.id: t for t in self.targets}
        unit_ids = [u.id for u in self.units]
        if len(set(unit_ids)) != len(unit_ids):
            raise ValueError("units: duplicate unit id")
        for k, u in enumerate(self.units):
            for tid in u.references + u.measuring:
                if tid not in by_id:
                    raise ValueError(f"units[{k}] ({u.id}): unknown target '{tid}'")
            for tid in u.references:
                if by_id[tid].role is not Role.reference:
                    raise ValueError(f"units[{k}] ({u.id}): '{tid}' is used as a reference but has role measuring")
            for tid in u.measuring:
                if by_id[tid].role is not Role.measuring:
                    raise ValueError(f"units[{k}] ({u.id}): '{tid}' is used as measuring but has role reference")
            dists = [by_id[t].distance_m for t in u.references]
            if all(d is not None for d in dists):
                ds = [float(d) for d in dists if d is not None]
                if (max(ds) - min(ds)) / (sum(ds) / len(ds)) < self.compensation.degenerate_ratio:
                    raise ValueError(
                        f"units[{k}] ({u.id}): degenerate unit, references {u.references} are at nearly the same "
                        f"distance ({', '.join(f'{d:g} m' for d in ds)}); camera translation and rotation cannot be separated"
                    )
        for k, a in enumerate(self.alarms):
            if a.target not in by_id:
                raise ValueError(f"alarms[{k}]: unknown target '{a.target}'")
            if a.max_abs_mm is None and a.max_rate_mm_per_s is None:
                raise ValueError(f"alarms[{k}]: set max_abs_mm or max_rate_mm_per_s")
        w, h = self.camera.width_px, self.camera.height_px
        for k, t in enumerate(self.targets):
            if t.approx_xy_px is not None:
                x, y = t.approx_xy_px
                if not (0 <= x < w and 0 <= y < h) or not (math.isfinite(x) and math.isfinite(y)):
                    raise ValueError(
                        f"targets[{k}] ({t.id}).approx_xy_px: {t.approx_xy_px} is outside the {w}x{h} image"
                    )
            if t.search_region_px is not None:
                x0, y0, sw, sh = t.search_region_px
                if x0 + sw > w or y0 + sh > h:
                    raise ValueError(f"targets[{k}] ({t.id}).search_region_px: extends outside the {w}x{h} image")
        return self

    # ------------------------------------------------------------------ helpers
    def target(self, target_id: str) -> TargetConfig:
        for t in self.targets:
            if t.id == target_id:
                return t
        raise KeyError(target_id)

    def unit_of(self, target_id: str) -> list[UnitConfig]:
        return [u for u in self.units if target_id in u.references or target_id in u.measuring]

    @property
    def reference_ids(self) -> list[str]:
        return [t.id for t in self.targets if t.role is Role.reference]

    def to_toml(self) -> str:
        """Serialise to TOML (the inverse of :func:`load_site`)."""
        return _to_toml(self.model_dump(mode="json", exclude_none=True))


def parse_site(data: dict[str, object], origin: str = "<dict>") -> SiteConfig:
    """Validate a parsed mapping; raise :class:`SiteConfigError` naming every bad field."""
    try:
        return SiteConfig.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
            msg = err["msg"].removeprefix("Value error, ")
            lines.append(f"  {loc}: {msg}")
        raise SiteConfigError(f"invalid site config {origin}:\n" + "\n".join(lines)) from None


def load_site(path: str | Path) -> SiteConfig:
    """Read and validate a site TOML file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SiteConfigError(f"cannot read site config {p}: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SiteConfigError(f"invalid site config {p}: not valid TOML ({exc})") from None
    return parse_site(data, str(p))


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def _to_toml(d: dict[str, object]) -> str:
    out: list[str] = []
    scalars = {
        k: v
        for k, v in d.items()
        if not isinstance(v, (dict, list)) or (isinstance(v, list) and v and not isinstance(v[0], dict))
    }
    for k, v in scalars.items():
        out.append(f"{k} = {_toml_value(v)}")
    for k, v in d.items():
        if k in scalars:
            continue
        if isinstance(v, dict):
            out.append(f"\n[{k}]")
            for kk, vv in v.items():
                out.append(f"{kk} = {_toml_value(vv)}")
        elif isinstance(v, list):
            for item in v:
                out.append(f"\n[[{k}]]")
                assert isinstance(item, dict)
                for kk, vv in item.items():
                    out.append(f"{kk} = {_toml_value(vv)}")
    return "\n".join(out) + "\n"
