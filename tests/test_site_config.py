"""Site configuration: every invalid file is rejected with a message naming the field and why."""

from pathlib import Path

import pytest

from bridgecam.schemas.site import SiteConfigError, load_site, parse_site

EXAMPLE = Path(__file__).parent.parent / "examples" / "site-folder.toml"


def _base() -> dict:
    return {
        "bridge": "b1",
        "camera": {
            "focal_length_mm": 135,
            "pixel_pitch_um": 3.45,
            "width_px": 4096,
            "height_px": 2160,
            "tilt_deg": 5.1,
        },
        "targets": [
            {"id": "A", "role": "reference", "distance_m": 50},
            {"id": "M", "role": "measuring"},
            {"id": "B", "role": "reference", "distance_m": 80},
        ],
        "units": [{"id": "u", "references": ["A", "B"], "measuring": ["M"]}],
    }


def test_documented_example_loads_and_round_trips(tmp_path: Path) -> None:
    site = load_site(EXAMPLE)
    assert site.bridge == "river-crossing-07"
    assert site.source.kind == "folder"
    assert [t.id for t in site.targets] == ["P1", "M1", "M2", "P2"]
    out = tmp_path / "again.toml"
    out.write_text(site.to_toml())
    assert load_site(out) == site


def test_camera_model_from_config_has_the_configured_tilt() -> None:
    cam = parse_site(_base()).camera.model()
    assert cam.tau_y_rad == pytest.approx(0.0890118, rel=1e-5)
    assert cam.fx == pytest.approx(135 / 0.00345)


@pytest.mark.parametrize(
    "mutate,field,reason",
    [
        (lambda d: d["camera"].update(focal_length_mm=-1), "camera.focal_length_mm", "greater than 0"),
        (lambda d: d["camera"].update(tilt_direction="up"), "camera.tilt_direction", "'left' or 'right'"),
        (lambda d: d["targets"].append({"id": "A", "role": "measuring"}), "", "duplicate target id"),
        (lambda d: d["units"][0].update(references=["A", "X"]), "", "unknown target 'X'"),
        (lambda d: d["units"][0].update(references=["A", "M"], measuring=[]), "", "has role measuring"),
        (lambda d: d["targets"][2].update(distance_m=50.4), "", "degenerate unit"),
        (lambda d: d["targets"][0].update(approx_xy_px=[5000, 10]), "", "outside the 4096x2160 image"),
        (lambda d: d["targets"][0].update(id="a/b"), "targets.0.id", "pattern"),
        (lambda d: d["units"][0].update(references=["A"]), "units.0.references", "at least 2"),
        (lambda d: d.update(source={"kind": "folder"}), "source", "needs 'path'"),
        (lambda d: d.update(colour="blue"), "colour", "Extra inputs are not permitted"),
        (lambda d: d["targets"][0].update(search_region_px=[0, 0, -5, 10]), "targets.0", "width > 0"),
    ],
)
def test_invalid_config_is_rejected_naming_field_and_reason(mutate, field: str, reason: str) -> None:
    d = _base()
    mutate(d)
    with pytest.raises(SiteConfigError) as exc:
        parse_site(d)
    msg = str(exc.value)
    assert field in msg
    assert reason in msg


def test_unreadable_or_malformed_file_gives_clear_error(tmp_path: Path) -> None:
    with pytest.raises(SiteConfigError, match="cannot read"):
        load_site(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("bridge = [unclosed\n")
    with pytest.raises(SiteConfigError, match="not valid TOML"):
        load_site(bad)


def test_site_config_reference_doc_is_generated_from_the_current_models() -> None:
    from bridgecam.schemas.site_doc import render

    doc = Path(__file__).parent.parent / "docs" / "site-config.md"
    assert doc.read_text() == render(), "regenerate: python -m bridgecam.schemas.site_doc > docs/site-config.md"
