"""Region-of-interest capture renders only what it sends, exactly; requests keep every window of a target."""

from __future__ import annotations

import numpy as np

from bridgecam.capture.producer import requests_by_target
from bridgecam.schemas.messages import RoiRequest
from bridgecam.sim.render import blurred_polygon
from bridgecam.sim.scenarios import get_scenario


def test_a_request_batch_keeps_both_corner_windows_of_a_target():
    first = requests_by_target([RoiRequest(5, "T1", 0, 0, 10, 10), RoiRequest(5, "T1", 50, 0, 10, 10)])
    assert first == {"T1": [(0, 0, 10, 10), (50, 0, 10, 10)]}
    held = dict(first)
    held.update(requests_by_target([RoiRequest(6, "T2", 9, 9, 4, 4)]))  # another target: T1 keeps its windows
    assert held["T1"] == [(0, 0, 10, 10), (50, 0, 10, 10)] and held["T2"] == [(9, 9, 4, 4)]
    held.update(requests_by_target([RoiRequest(7, "T1", 200, 0, 30, 30)]))  # T1 lost: its search region only
    assert held["T1"] == [(200, 0, 30, 30)]


def test_region_renders_equal_the_same_crops_of_the_full_frame_without_noise():
    scene = get_scenario("bridge-model", n_frames=3, read_noise_dn=0.0, shot_noise_gain=0.0)
    corners = scene.truth(1).corners_xy_px
    regions = [(int(c[0]) - 20, int(c[1]) - 15, 41, 31) for cs in corners.values() for c in cs]
    full = scene.render(1)
    for (x0, y0, w, h), crop in zip(regions, scene.render_regions(1, regions)):
        np.testing.assert_array_equal(crop, full[y0 : y0 + h, x0 : x0 + w])


def test_point_aperture_pixels_are_the_blurred_scene_at_pixel_centres():
    """The point-aperture sensor samples the PSF-blurred irradiance at each pixel centre, exactly."""
    scene = get_scenario("bridge-model-point", n_frames=2, read_noise_dn=0.0, shot_noise_gain=0.0)
    board = scene.boards(0)[0]
    c = board.inner_corners_px()[0]
    x0, y0, w, h = int(c[0]) - 12, int(c[1]) - 10, 25, 21
    yy, xx = np.mgrid[y0 : y0 + h, x0 : x0 + w]
    pts = np.column_stack([xx.ravel(), yy.ravel()]).astype(np.float64)
    s = board.blur_sigma_px
    bg = scene.background_dn
    value = bg + (board.black_dn - bg) * blurred_polygon(pts, board.plate_polygon_px(), s)
    for poly in board.white_polygons_px():
        value += (board.white_dn - board.black_dn) * blurred_polygon(pts, poly, s)
    crop = scene.render_regions(0, [(x0, y0, w, h)])[0]
    np.testing.assert_array_equal(crop, np.clip(np.rint(value.reshape(h, w)), 0, 255).astype(np.uint8))
    area = get_scenario("bridge-model", n_frames=2, read_noise_dn=0.0, shot_noise_gain=0.0)
    assert not np.array_equal(area.render_regions(0, [(x0, y0, w, h)])[0], crop)  # the pixel model differs


def test_capture_holds_its_last_frames_for_detect_to_fetch_more_of():
    from bridgecam.capture.producer import Producer
    from bridgecam.schemas.site import parse_site
    from bridgecam.sim.scenarios import scene_site_config

    scene = get_scenario("bridge-model-point", n_frames=10)
    data = scene_site_config(scene, bridge="b").model_dump(mode="json", exclude_none=True)
    data["source"] = {"kind": "synthetic", "scenario": "bridge-model-point"}
    prod = Producer(parse_site(data), n_frames=10, roi=True, hold_frames=2)
    c = prod.scene.truth(2).corners_xy_px["T1"][0]
    region = (int(c[0]) - 30, int(c[1]) - 30, 61, 61)
    for _ in range(3):
        assert prod.next([region]) is not None
    assert prod.fetch(0, [region]) is None  # no longer held
    (crop,) = prod.fetch(2, [(region[0] - 100, region[1], 300, 61)])
    assert (crop.x0, crop.y0, crop.pixels.shape) == (region[0] - 100, region[1], (61, 300))
    # the same scene pixels: only the noise differs (sigma ~2 DN) from a render of that region
    ref = prod.scene.render_regions(2, [(crop.x0, crop.y0, 300, 61)])[0].astype(float)
    assert np.abs(crop.pixels.astype(float) - ref).mean() < 3.0 and np.ptp(crop.pixels) > 100
    edge = prod.fetch(2, [(-20, -20, 50, 40)])  # clipped to the frame
    assert edge is not None and (edge[0].x0, edge[0].y0, edge[0].pixels.shape) == (0, 0, (20, 30))
