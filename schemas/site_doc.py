"""Generates ``docs/site-config.md`` from the pydantic models, so the reference cannot drift from the code.

``python -m bridgecam.schemas.site_doc > docs/site-config.md``; a test checks the file is current.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel
from pydantic.fields import FieldInfo

from bridgecam.schemas import site as s

SECTIONS: list[tuple[str, type[BaseModel], str]] = [
    ("(top level)", s.SiteConfig, "One bridge, one camera."),
    ("[camera]", s.CameraConfig, "The camera and its Scheimpflug adapter (METHOD.md §1)."),
    ("[camera.calibration]", s.Calibration, "Optional full OpenCV calibration; replaces the ideal model."),
    ("[[targets]]", s.TargetConfig, "One entry per target plate."),
    ("pattern = { … }", s.Pattern, "The target's checkerboard (inline table of a target)."),
    ("[[units]]", s.UnitConfig, "Measuring units (METHOD.md §1 roles)."),
    ("[[alarms]]", s.AlarmConfig, "Threshold alarms, published as events by compensate."),
    ("[source]", s.SourceConfig, "Where frames come from."),
    ("[detect]", s.DetectConfig, "Detection and tracking."),
    ("[compensation]", s.CompensationConfig, "Camera-motion compensation (METHOD.md §3–4)."),
    ("[notify]", s.NotifyConfig, "Alarm notifications: webhooks, e-mail, a Zenoh key (`bridgecam notify`)."),
]


def _type_name(f: FieldInfo) -> str:
    ann: Any = f.annotation
    text = getattr(ann, "__name__", None) or str(ann)
    return text.replace("typing.", "").replace("bridgecam.schemas.site.", "")


def _constraints(f: FieldInfo) -> str:
    parts = []
    for m in f.metadata:
        for key in ("gt", "ge", "lt", "le", "min_length", "max_length", "pattern"):
            v = getattr(m, key, None)
            if v is not None:
                parts.append(f"{key} {v}")
    return ", ".join(parts)


def _default(f: FieldInfo) -> str:
    if f.is_required():
        return "**required**"
    if f.default_factory is not None:
        return "`[]`" if f.default_factory is list else "(defaults)"
    d = f.default
    if isinstance(d, BaseModel):
        return "(defaults)"
    if hasattr(d, "value"):
        d = d.value
    return f"`{d!r}`" if d is not None else "unset"


def render() -> str:
    out = [
        "# Site configuration reference",
        "",
        "A site file is TOML; `bridgecam` validates it on load and rejects an invalid one with a message that names",
        "the field and the reason (`bridgecam.schemas.site.SiteConfigError`). A commented example for an image-folder",
        "source is `examples/site-folder.toml`. This page is generated from the code by",
        "`python -m bridgecam.schemas.site_doc`.",
        "",
        "Cross-field rules: target ids are unique; every unit names existing targets; unit references have role",
        "`reference` and measuring targets role `measuring`; a unit whose references have `distance_m` within",
        "`compensation.degenerate_ratio` of each other is degenerate (camera translation and rotation cannot be",
        "separated) and rejected; `approx_xy_px` and `search_region_px` lie inside the image; an alarm names a target",
        "and at least one threshold. Ids may hold letters, digits, `_`, `-` and `.` (they become Zenoh key chunks",
        "and Parquet partition values).",
    ]
    for title, model, blurb in SECTIONS:
        out += [
            "",
            f"## `{title}`",
            "",
            blurb,
            "",
            "| field | type | default | constraints | meaning |",
            "|---|---|---|---|---|",
        ]
        for name, f in model.model_fields.items():
            if name.startswith("_"):
                continue
            desc = (f.description or "").replace("|", "\\|")
            typ = _type_name(f).replace("|", "\\|")
            out.append(f"| `{name}` | {typ} | {_default(f)} | {_constraints(f)} | {desc} |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    print(render(), end="")
