"""First acquisition never swaps identities: sizes from distance_m, approximate positions, ambiguity, occlusion."""

from __future__ import annotations

import numpy as np

from bridgecam.detect.tracker import Tracker
from bridgecam.schemas.site import SiteConfig, parse_site
from bridgecam.schemas.types import TargetStatus
from bridgecam.sim.render import board_facing, render

H, W = 360, 720
F_MM, PITCH_UM = 50.0, 3.45
F_PX = F_MM / (PITCH_UM * 1e-3)


def _distance_m(spacing_px: float) -> float:
    return F_PX * 100.0 / spacing_px / 1000.0


def _site(targets: list[dict[str, object]]) -> SiteConfig:
    return parse_site(
        {
            "bridge": "b",
            "camera": {
                "focal_length_mm": F_MM,
                "pixel_pitch_um": PITCH_UM,
                "width_px": W,
                "height_px": H,
                "tilt_deg": 5,
            },
            "targets": targets,
            "units": [{"id": "u", "references": [t["id"] for t in targets[:2]]}],
        }
    )


def _frame(boards, rng, occlude=None):
    img = render((H, W), boards, read_noise_dn=2.0, rng=rng)
    if occlude is not None:  # (x, y): a square patch hides one corner
        x, y = int(occlude[0]), int(occlude[1])
        img[y - 22 : y + 23, x - 22 : x + 23] = 120
    return img


def _boards(specs):
    return [board_facing(c, sq, black_dn=30, white_dn=220, blur_sigma_px=1.0) for c, sq in specs]


def _err(o, b) -> float:
    return float(np.max(np.abs(o.corners_xy_px - b.inner_corners_px())))


def test_near_and_far_plates_without_positions_are_identified_by_their_size_not_their_order():
    # the near plate (90 px squares) is on the right, the far one (40 px) on the left; the config lists near first,
    # so a reading-order assignment would swap them
    rng = np.random.default_rng(0)
    boards = _boards([((200.0, 180.0), 40.0), ((500.0, 180.0), 90.0)])
    site = _site(
        [
            {"id": "NEAR", "role": "reference", "distance_m": _distance_m(90.0)},
            {"id": "FAR", "role": "reference", "distance_m": _distance_m(40.0)},
        ]
    )
    tr = Tracker(site)
    fo = tr.process(_frame(boards, rng), 0, 0)
    assert fo.targets["FAR"].status is TargetStatus.OK and _err(fo.targets["FAR"], boards[0]) < 0.05
    assert fo.targets["NEAR"].status is TargetStatus.OK and _err(fo.targets["NEAR"], boards[1]) < 0.05


def test_plates_of_different_sizes_and_depths_with_rough_positions_keep_their_ids():
    rng = np.random.default_rng(1)
    specs = [((130.0, 120.0), 36.0), ((330.0, 200.0), 60.0), ((560.0, 170.0), 95.0)]
    boards = _boards(specs)
    offsets = [(28.0, -25.0), (-30.0, 22.0), (25.0, 27.0)]  # an installer's positions, off by up to 30 px
    targets = [
        {
            "id": f"T{k}",
            "role": "reference" if k < 2 else "measuring",
            "approx_xy_px": (c[0] + o[0], c[1] + o[1]),
            "distance_m": _distance_m(sq),
        }
        for k, ((c, sq), o) in enumerate(zip(specs, offsets))
    ]
    tr = Tracker(_site(targets))
    for seq in range(3):
        fo = tr.process(_frame(boards, rng), seq, 0)
        for k, b in enumerate(boards):
            o = fo.targets[f"T{k}"]
            assert o.status is TargetStatus.OK and _err(o, b) < 0.05, (seq, k, o.status)
    assert tr.reasons() == {}


def test_an_approximate_position_between_two_plates_is_ambiguous_and_stays_not_acquired():
    rng = np.random.default_rng(2)
    boards = _boards([((250.0, 180.0), 50.0), ((420.0, 180.0), 50.0)])
    site = _site(
        [
            {"id": "A", "role": "reference", "approx_xy_px": (335.0, 180.0), "distance_m": _distance_m(50.0)},
            {"id": "B", "role": "reference", "approx_xy_px": (600.0, 60.0)},  # nothing there
        ]
    )
    tr = Tracker(site)
    for seq in range(2):
        fo = tr.process(_frame(boards, rng), seq, 0)
        assert fo.targets["A"].status is TargetStatus.NOT_ACQUIRED
        assert not np.any(np.isfinite(fo.targets["A"].corners_xy_px))
    assert "ambiguous" in tr.reasons()["A"]


def test_two_targets_with_the_same_best_plate_are_not_both_given_it():
    rng = np.random.default_rng(3)
    boards = _boards([((300.0, 180.0), 50.0)])
    site = _site(
        [
            {"id": "A", "role": "reference", "approx_xy_px": (290.0, 175.0)},
            {"id": "B", "role": "reference", "approx_xy_px": (312.0, 186.0)},
        ]
    )
    tr = Tracker(site)
    fo = tr.process(_frame(boards, rng), 0, 0)
    usable = [tid for tid, o in fo.targets.items() if o.usable]
    assert usable == []  # which one is it? not decided by configuration order
    assert all("ambiguous" in r for r in tr.reasons().values())


def test_one_hidden_corner_gives_lost_never_a_neighbours_plate_and_the_target_comes_back():
    rng = np.random.default_rng(4)
    specs = [((200.0, 180.0), 60.0), ((420.0, 180.0), 60.0)]
    boards = _boards(specs)
    site = _site(
        [{"id": f"T{k}", "role": "reference", "approx_xy_px": (c[0] + 10, c[1] - 8)} for k, (c, _) in enumerate(specs)]
    )
    tr = Tracker(site)
    assert all(o.status is TargetStatus.OK for o in tr.process(_frame(boards, rng), 0, 0).targets.values())
    hidden = boards[1].inner_corners_px()[1]  # the right corner of T1
    for seq in (1, 2, 3):
        fo = tr.process(_frame(boards, rng, occlude=hidden), seq, 0)
        assert fo.targets["T1"].status is TargetStatus.LOST
        assert not np.any(np.isfinite(fo.targets["T1"].corners_xy_px))
        assert fo.targets["T0"].status is TargetStatus.OK and _err(fo.targets["T0"], boards[0]) < 0.05
    fo = tr.process(_frame(boards, rng), 4, 0)
    assert fo.targets["T1"].status is TargetStatus.OK and _err(fo.targets["T1"], boards[1]) < 0.05


def test_a_plate_with_a_hidden_corner_at_start_is_not_acquired_until_it_is_seen_whole():
    rng = np.random.default_rng(5)
    specs = [((200.0, 180.0), 60.0), ((420.0, 180.0), 60.0)]
    boards = _boards(specs)
    site = _site(
        [{"id": f"T{k}", "role": "reference", "approx_xy_px": (c[0] - 12, c[1] + 9)} for k, (c, _) in enumerate(specs)]
    )
    tr = Tracker(site)
    hidden = boards[0].inner_corners_px()[0]
    fo = tr.process(_frame(boards, rng, occlude=hidden), 0, 0)
    assert fo.targets["T0"].status is TargetStatus.NOT_ACQUIRED  # not T1's plate, not a half plate
    assert fo.targets["T1"].status is TargetStatus.OK and _err(fo.targets["T1"], boards[1]) < 0.05
    fo = tr.process(_frame(boards, rng), 1, 0)
    assert fo.targets["T0"].status is TargetStatus.OK and _err(fo.targets["T0"], boards[0]) < 0.05
