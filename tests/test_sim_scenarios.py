"""Synthetic scenes: exact truth, the paper's experiment sizes (METHOD.md §5), export round trip."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from bridgecam.schemas.site import load_site
from bridgecam.sim.export import TRUTH_SCHEMA, export_scenario, main
from bridgecam.sim.motion import CameraMotionSeries, rodrigues
from bridgecam.sim.scenarios import (
    PAPER_UNCORRECTED_RMSE_MM,
    SCENARIOS,
    get_scenario,
    scene_site_config,
    uncorrected_displacement_mm,
    uncorrected_rmse_mm,
)
from bridgecam.sim.scene import SceneError, defocus_blur_px


def test_truth_is_the_exact_projection_and_matches_the_rendered_boards() -> None:
    scene = get_scenario("out-of-plane", n_frames=200)
    for i in (0, 57, 199):
        R, t = scene.pose(i)
        tr = scene.truth(i)
        cw = scene.corners_world_m(i)
        for tg in scene.targets:
            np.testing.assert_allclose(tr.corners_xy_px[tg.id], scene.camera.project_world(cw[tg.id], R, t), atol=1e-9)
            rvec = cv2.Rodrigues(R)[0]
            np.testing.assert_allclose(tr.corners_xy_px[tg.id], scene.camera.project_cv2(cw[tg.id], rvec, t), atol=1e-6)
        boards = scene.boards(i)
        for k, b in zip(scene.board_order(), boards):
            np.testing.assert_allclose(b.inner_corners_px(), tr.corners_xy_px[scene.targets[k].id], atol=1e-8)
        series = scene.corners_series_px([i])
        for tg in scene.targets:
            np.testing.assert_allclose(series[tg.id][0], tr.corners_xy_px[tg.id], atol=1e-9)
    # the camera really moved and the measuring targets really moved along z
    assert np.ptp(scene.camera_motion.rotvec_rad[:, 1]) > 1e-5
    assert np.ptp(scene.target_motion["T3"][:, 2]) > 0.01


def test_camera_motion_convention_rotation_turns_the_view() -> None:
    # camera axes rotated by +ry: its z axis turns towards world +x, so a target on the axis moves left in the image
    mo = CameraMotionSeries(np.array([[0.0, 0.01, 0.0]]), np.zeros((1, 3)))
    R, t = mo.pose(0)
    np.testing.assert_allclose(R, rodrigues(np.array([0.0, 0.01, 0.0])).T)
    scene = get_scenario("slide-x", n_frames=10)
    p = scene.camera.project_world(np.array([[0.0, 0.0, 10.0]]), R, t)
    assert p[0, 0] < scene.camera.cx - 10


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenario_starts_at_rest_and_has_a_valid_site_config(name: str) -> None:
    scene = get_scenario(name, n_frames=120) if name != "bridge-model" else get_scenario(name)
    tr = scene.truth(0)
    for tid, d in tr.displacement_mm.items():
        np.testing.assert_array_equal(d, 0.0)
    np.testing.assert_array_equal(tr.cam_rotvec_rad, 0.0)
    np.testing.assert_array_equal(tr.cam_translation_m, 0.0)
    cfg = scene_site_config(scene)
    assert {t.id for t in cfg.targets} == set(scene.target_ids)
    W, H = scene.camera.width_px, scene.camera.height_px
    boxes = []
    for b in scene.boards(0):
        p = b.plate_polygon_px()
        assert p[:, 0].min() > 0 and p[:, 0].max() < W - 1 and p[:, 1].min() > 0 and p[:, 1].max() < H - 1
        boxes.append((p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()))
    for a in range(len(boxes)):
        for c in range(a + 1, len(boxes)):
            A, B = boxes[a], boxes[c]
            assert not (A[0] < B[2] and B[0] < A[2] and A[1] < B[3] and B[1] < A[3]), "targets overlap in the image"


@pytest.mark.parametrize("d_L", sorted(PAPER_UNCORRECTED_RMSE_MM))
def test_outdoor_uncorrected_rmse_matches_the_paper_column_within_20_percent(d_L: tuple[int, int]) -> None:
    d, L = d_L
    scene = get_scenario(f"outdoor-{d}-{L}")
    assert scene.n_frames == 9000 and scene.fps == 90.0
    rx, ry = uncorrected_rmse_mm(scene)
    px, py = PAPER_UNCORRECTED_RMSE_MM[d_L]
    assert abs(rx / px - 1) < 0.2, (rx, px)
    assert abs(ry / py - 1) < 0.2, (ry, py)
    # motion_scale scales it
    half = get_scenario(f"outdoor-{d}-{L}", motion_scale=0.5, n_frames=900)
    full = get_scenario(f"outdoor-{d}-{L}", n_frames=900)
    assert uncorrected_rmse_mm(half)[1] < 0.6 * uncorrected_rmse_mm(full)[1]


def test_slide_table_runs_have_the_paper_sizes() -> None:
    for name, axis in [("slide-x", 0), ("slide-y", 1)]:
        s = get_scenario(name)
        assert s.n_frames == 150 and s.fps == 2.0 and abs(s.camera.tau_y_rad - np.deg2rad(5.1)) < 1e-12
        assert abs(np.max(np.abs(s.camera_motion.translation_m[:, axis])) - 0.010) < 1e-12
        depths = sorted(t.center_world_m[2] for t in s.targets)
        np.testing.assert_allclose(depths, [6.1, 6.7, 7.3, 7.9], atol=1e-9)
    for name, axis in [("slide-rot-y", 0), ("slide-rot-x", 1)]:
        s = get_scenario(name)
        M = uncorrected_displacement_mm(s)
        assert max(np.max(np.abs(M[t][:, axis])) for t in ("T2", "T3")) > 25.0
        assert np.max(np.abs(s.camera_motion.rotvec_rad)) > np.deg2rad(1.0)


def test_bridge_model_motion_peaks_and_mode_shape() -> None:
    s = get_scenario("bridge-model")
    assert s.n_frames == 1200 and s.fps == 60.0
    t3 = s.target_motion["T3"] * 1e3
    assert abs(np.max(np.abs(t3[:, 0])) - 5.14) < 1e-9 and abs(np.max(np.abs(t3[:, 1])) - 1.79) < 1e-9
    np.testing.assert_allclose(s.target_motion["T2"], s.target_motion["T3"] * np.sin(np.pi / 4), atol=1e-15)
    assert "T1" not in s.target_motion and "T5" not in s.target_motion
    z = {t.id: t.center_world_m[2] for t in s.targets}
    assert abs(z["T1"] - 10.8) < 1e-9 and abs(z["T5"] - (10.9 + 38.8 + 5.2)) < 1e-9
    tr = s.truth(int(np.argmax(np.abs(t3[:, 0]))))
    assert abs(abs(tr.displacement_mm["T3"][0]) - 5.14) < 1e-9


def test_haze_moves_the_image_not_the_truth_and_grows_with_distance() -> None:
    clean = get_scenario("outdoor-80-80", n_frames=300)
    hazy = get_scenario("outdoor-80-80", n_frames=300, haze=True)
    for i in (0, 150):
        a, b = clean.truth(i), hazy.truth(i)
        for tid in clean.target_ids:
            np.testing.assert_array_equal(a.corners_xy_px[tid], b.corners_xy_px[tid])
    hz = hazy.haze_px()
    assert hz is not None and hz.shape == (5, 300, 2)
    std = hz.std(axis=(1, 2))
    assert std[-1] > std[0] > 0
    # the jitter is temporally correlated (AR(1) at the frame rate)
    x = hz[2, :, 0]
    assert np.corrcoef(x[:-1], x[1:])[0, 1] > 0.5
    quiet = dict(read_noise_dn=0.0, shot_noise_gain=0.0)
    c = get_scenario("outdoor-80-80", n_frames=300, **quiet)
    h = get_scenario("outdoor-80-80", n_frames=300, haze=True, **quiet)
    ctr = c.truth(150).corners_xy_px["T5"].mean(0).astype(int)
    reg = (ctr[0] - 40, ctr[1] - 30, 80, 60)
    assert np.any(c.render(150, region=reg) != h.render(150, region=reg))


def test_blur_model_scheimpflug_small_everywhere_conventional_grows_with_depth() -> None:
    sch = defocus_blur_px(np.array([50.0, 90.0, 130.0]), scheimpflug=True, depth_range_m=(50.0, 130.0))
    assert np.all((sch >= 0.8 - 1e-12) & (sch <= 1.2 + 1e-12)) and sch[-1] > sch[0]
    conv = defocus_blur_px(np.array([50.0, 90.0, 130.0]), scheimpflug=False, focus_m=50.0, f_number=8.0)
    assert conv[0] == pytest.approx(0.8) and conv[1] > 1.3 and conv[2] > conv[1]
    s = get_scenario("conventional", n_frames=10)
    assert s.camera.tau_y_rad == 0.0
    sig = [t.blur_sigma_px for t in sorted(s.targets, key=lambda t: t.center_world_m[2])]
    assert sig[-1] > 1.8 > 1.2 > sig[0] - 0.5
    with pytest.raises(SceneError):
        defocus_blur_px(60.0, scheimpflug=False)


def test_region_render_is_the_crop_of_the_full_frame_when_noise_free() -> None:
    s = get_scenario("bridge-model", n_frames=5, read_noise_dn=0.0, shot_noise_gain=0.0)
    full = s.render(3)
    assert full.shape == (2160, 4096) and full.dtype == np.uint8
    c = s.truth(3).corners_xy_px["T2"].mean(0).astype(int)
    x0, y0 = c[0] - 70, c[1] - 50
    crop = s.render(3, region=(x0, y0, 140, 100))
    np.testing.assert_array_equal(crop, full[y0 : y0 + 100, x0 : x0 + 140])
    noisy = get_scenario("bridge-model", n_frames=5).render(3)
    assert noisy[:50, :50].std() > 1.0  # full frames carry noise everywhere, not only at the targets


def test_export_round_trip(tmp_path: Path) -> None:
    out = export_scenario("slide-x", tmp_path / "run", frames=3)
    pngs = sorted(out.glob("frame_*.png"))
    assert [p.name for p in pngs] == ["frame_000000.png", "frame_000001.png", "frame_000002.png"]
    scene = get_scenario("slide-x")
    img = cv2.imread(str(pngs[1]), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(img, scene.render(1))
    table = pq.read_table(out / "truth.parquet")
    assert table.schema.names == TRUTH_SCHEMA.names and table.num_rows == 3 * 4
    rows = table.to_pylist()
    r = next(x for x in rows if x["seq"] == 2 and x["target_id"] == "T2")
    tr = scene.truth(2)
    assert r["corner1_x_px"] == tr.corners_xy_px["T2"][1, 0] and r["cam_tx_m"] == tr.cam_translation_m[0]
    assert r["role"] == "measuring" and r["t_ns"] == scene.t_ns(2)
    cfg = load_site(out / "site.toml")
    assert cfg.camera.focal_length_mm == 25.0 and cfg.source.scenario == "slide-x"
    assert cfg.units[0].references == ["T1", "T4"]


def test_cli_lists_and_rejects_unknown(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--list"]) == 0
    assert "outdoor-80-80" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["no-such-scenario", str(tmp_path)])
    with pytest.raises(SceneError):
        get_scenario("no-such-scenario")
