"""Corner-localisation benchmark: bridgecam's X-corner fit against the Cramér-Rao bound and three peers.

Run:  NUMBA_NUM_THREADS=1 .venv/bin/python bench/corners.py [--quick]

Prints tables and writes bench/results/corners.json:
  (a) accuracy at the reference condition (noise 2 DN, blur 1 px, contrast 190 DN, 80 px squares, random
      sub-pixel positions and rotations within +-3 deg): RMS error vs exact truth (per axis and radial), RMS
      displacement error between frames with a known shift, the CRB of the same window, the ratio to it, for
      bridgecam, cv2.cornerSubPix (window sweep), chess-corners 1.6 (ChESS + saddle-point refiner, radius sweep)
      and pyidi 1.4's compiled Lucas-Kanade (21x21 ROI, displacement only);
  (b) a one-at-a-time sweep of noise (1-8 DN), blur (0.5-2.5 px) and contrast (40-200 DN) with the bound;
  (c) speed, single thread: us per corner (20 corners batched), and frames/s of Tracker.process for 10 targets;
  (d) model mismatch (sim/optics.py): illumination gradients, vignetting, defocus / astigmatic / motion PSFs,
      saturation, 10/12/16-bit and float images, shot noise (weighted fit), JPEG 90 and H.264 (no limit): RMS over
      the CRB (with nuisance parameters), the noise-free systematic error, mean error and coverage per condition
      (also alone: --mismatch, writes bench/results/corners_mismatch.json). --speed: only Tracker.process frames/s.

Frames come from bridgecam.sim.render (exact: Gaussian PSF before pixel-area integration), quantised to uint8.
All methods see the same frames. Error convention: pixel centres at integer coordinates.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import json
import logging
import math
import sys
import tempfile
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridgecam.detect.frameview import FullFrame
from bridgecam.detect.tracker import Tracker
from bridgecam.detect.xcorner import (
    auto_half_window_px,
    crb_xcorner_closed_form_px,
    crb_xcorner_px,
    fit_xcorners,
)
from bridgecam.sim.render import board_facing, render

log = logging.getLogger("bench.corners")
cv2.setNumThreads(1)
OUT = Path(__file__).resolve().parent / "results" / "corners.json"
CROP_HW = (220, 320)  # one board per rendered frame (80 px squares: plate 240 x 160)
SUBPIX_WINDOWS = (5, 8, 11, 15)
CHESS_RADII = (2, 3, 4)
LK_ROI = 21


# ------------------------------------------------------------------------------------------------- scenes
def make_sequences(
    n_seq: int, n_frames: int, rng: np.random.Generator, *, square_px=80.0, noise=2.0, blur=1.0, black=30.0, white=220.0
):
    """n_seq sequences of n_frames frames: one board at a random sub-pixel position and rotation, then shifted
    by known random sub-pixel amounts (frame 0 is the reference of the displacements)."""
    seqs = []
    for _ in range(n_seq):
        centre = np.array([CROP_HW[1] / 2, CROP_HW[0] / 2]) + rng.uniform(-0.5, 0.5, 2)
        angle = rng.uniform(-3.0, 3.0)
        shifts = np.vstack([np.zeros(2), rng.uniform(-2.0, 2.0, (n_frames - 1, 2))])
        frames, truth = [], []
        for s in shifts:
            b = board_facing(centre + s, square_px, angle_deg=angle, black_dn=black, white_dn=white, blur_sigma_px=blur)
            frames.append(render(CROP_HW, [b], read_noise_dn=noise, rng=rng))
            truth.append(b.inner_corners_px())
        seqs.append(
            {
                "frames": frames,
                "truth": np.array(truth),
                "centre": centre,
                "angle": angle,
                "shifts": shifts,
                "params": dict(square_px=square_px, blur=blur, black=black, white=white),
            }
        )
    return seqs


def guesses(truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return truth + rng.uniform(-1.0, 1.0, truth.shape)


# ------------------------------------------------------------------------------------------------- methods
def run_bridgecam(seqs, R, rng):
    out = []
    for s in seqs:
        pos = []
        prev = None
        for f, t in zip(s["frames"], s["truth"]):
            fit = fit_xcorners(f, guesses(t, rng), R, init=prev)
            prev = fit
            pos.append(fit.xy_px)
        out.append(np.array(pos))
    return out


def run_subpix(seqs, win, rng):
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-5)
    out = []
    for s in seqs:
        pos = []
        for f, t in zip(s["frames"], s["truth"]):
            c = guesses(t, rng).astype(np.float32).reshape(-1, 1, 2)
            r = cv2.cornerSubPix(f, c, (win, win), (-1, -1), crit)
            pos.append(r.reshape(-1, 2).astype(np.float64))
        out.append(np.array(pos))
    return out


def chess_detector(radius: int):
    import chess_corners as cc

    cfg = cc.DetectorConfig.from_dict(
        {
            "strategy": {
                "chess": {
                    "refiner": {
                        "saddle_point": {"radius": radius, "det_margin": 0.001, "max_offset": 1.5, "min_abs_det": 1e-4}
                    },
                    "ring": "canonical",
                }
            }
        }
    )
    return cc.Detector(cfg)


def run_chess(seqs, radius, rng, half=20):
    det = chess_detector(radius)
    out = []
    for s in seqs:
        pos = []
        for f, t in zip(s["frames"], s["truth"]):
            row = []
            for g in guesses(t, rng):
                x0, y0 = int(round(g[0])) - half, int(round(g[1])) - half
                crop = np.ascontiguousarray(f[y0 : y0 + 2 * half + 1, x0 : x0 + 2 * half + 1])
                xy = np.asarray(det.detect(crop).xy, dtype=np.float64).reshape(-1, 2) + (x0, y0)
                if len(xy) == 0:
                    row.append([np.nan, np.nan])
                    continue
                row.append(xy[np.argmin(np.hypot(*(xy - g).T))])
            pos.append(row)
        out.append(np.array(pos))
    return out


def run_pyidi(seqs):
    """pyidi 1.4 LucasKanade (compiled kernel), ROI 21x21, frame 0 as the reference: displacements only."""
    import pyidi

    out = []
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for s in seqs:
            video = pyidi.VideoReader(np.array(s["frames"]), root=tmp)
            lk = pyidi.LucasKanade(video)
            lk.configure(roi_size=(LK_ROI, LK_ROI), verbose=0, show_pbar=False, processes=1, use_compiled_kernel=True)
            t0 = s["truth"][0]
            lk.set_points(np.rint(t0[:, ::-1]).astype(np.int64))  # (row, col)
            d = lk.get_displacements(autosave=False)  # (points, frames, (dy, dx))
            out.append(np.transpose(d[:, :, ::-1], (1, 0, 2)))  # (frames, points, (dx, dy))
    return out


# ------------------------------------------------------------------------------------------------- metrics
def metrics(seqs, pos, displacement_only=False):
    err, derr = [], []
    for s, p in zip(seqs, pos):
        t = s["truth"]
        if not displacement_only:
            err.append((p - t).reshape(-1, 2))
        dp = p[1:] - (p[0] if not displacement_only else 0.0)
        dt = t[1:] - t[0]
        derr.append((dp - dt).reshape(-1, 2))
    res = {}
    if err:
        e = np.concatenate(err)
        ok = np.all(np.isfinite(e), axis=1)
        res["rms_axis_px"] = float(np.sqrt(np.mean(e[ok] ** 2)))
        res["rms_radial_px"] = float(np.sqrt(np.mean(np.sum(e[ok] ** 2, axis=1))))
        res["bias_xy_px"] = [float(v) for v in np.mean(e[ok], axis=0)]
        res["failures"] = int(np.sum(~ok))
    d = np.concatenate(derr)
    ok = np.all(np.isfinite(d), axis=1)
    res["disp_rms_axis_px"] = float(np.sqrt(np.mean(d[ok] ** 2)))
    res["disp_rms_radial_px"] = float(np.sqrt(np.mean(np.sum(d[ok] ** 2, axis=1))))
    res["n_corners"] = int(sum(p.shape[0] * p.shape[1] for p in pos))
    return res


def numeric_crb(seqs, R, noise, n_sub):
    """Mean per-axis CRB over a subset of corners (finite differences of the renderer, same window)."""
    vals = []
    for s in seqs[:n_sub]:
        pr = s["params"]

        def rend(dx, dy, s=s, pr=pr):
            b = board_facing(
                s["centre"] + (dx, dy),
                pr["square_px"],
                angle_deg=s["angle"],
                black_dn=pr["black"],
                white_dn=pr["white"],
                blur_sigma_px=pr["blur"],
            )
            return render(CROP_HW, [b], quantize=False)

        for c in s["truth"][0]:
            vals.append(crb_xcorner_px(rend, c, R, noise))
    return float(np.sqrt(np.mean(np.square(vals))))


# ------------------------------------------------------------------------------------------------- parts
def part_a(rng, n_seq, n_frames):
    R = auto_half_window_px(80.0)
    seqs = make_sequences(n_seq, n_frames, rng)
    crb = numeric_crb(seqs, R, 2.0, n_sub=min(6, n_seq))
    crb_closed = crb_xcorner_closed_form_px(190.0, 2.0, 1.0, R)
    rows = {}
    rows["bridgecam"] = {
        **metrics(seqs, run_bridgecam(seqs, R, rng)),
        "window": f"R={R} ({2 * R + 1}x{2 * R + 1})",
        "crb_axis_px": crb,
    }
    best = None
    for w in SUBPIX_WINDOWS:
        m = metrics(seqs, run_subpix(seqs, w, rng))
        m["window"] = f"winSize={w} ({2 * w + 1}x{2 * w + 1})"
        m["crb_axis_px"] = numeric_crb(seqs, w, 2.0, n_sub=min(3, n_seq))
        rows[f"cornerSubPix w={w}"] = m
        if best is None or m["disp_rms_axis_px"] < rows[best]["disp_rms_axis_px"]:
            best = f"cornerSubPix w={w}"
    bestc = None
    for r in CHESS_RADII:
        m = metrics(seqs, run_chess(seqs, r, rng))
        m["window"] = f"ChESS + saddle_point radius={r}"
        m["crb_axis_px"] = float("nan")
        rows[f"chess-corners r={r}"] = m
        if bestc is None or m["disp_rms_axis_px"] < rows[bestc]["disp_rms_axis_px"]:
            bestc = f"chess-corners r={r}"
    m = metrics(seqs, run_pyidi(seqs), displacement_only=True)
    m["window"] = f"LK roi {LK_ROI}x{LK_ROI}"
    m["crb_axis_px"] = numeric_crb(seqs, LK_ROI // 2, 2.0, n_sub=min(3, n_seq))
    rows["pyidi LK"] = m
    for k, v in rows.items():
        c = v["crb_axis_px"]
        v["ratio_to_crb"] = v["rms_axis_px"] / c if "rms_axis_px" in v and c == c else float("nan")
        v["disp_ratio_to_crb"] = v["disp_rms_axis_px"] / (math.sqrt(2) * c) if c == c else float("nan")
    return {
        "R": R,
        "crb_axis_px": crb,
        "crb_closed_form_axis_px": crb_closed,
        "rows": rows,
        "best_subpix": best,
        "best_chess": bestc,
        "n_seq": n_seq,
        "n_frames": n_frames,
    }


def part_b(rng, n_seq, n_frames):
    R = auto_half_window_px(80.0)
    cells = [("noise_dn", v, dict(noise=v)) for v in (1.0, 2.0, 4.0, 8.0)]
    cells += [("blur_px", v, dict(blur=v)) for v in (0.5, 1.0, 1.5, 2.5)]
    cells += [("contrast_dn", v, dict(black=125.0 - v / 2, white=125.0 + v / 2)) for v in (40.0, 100.0, 200.0)]
    out = []
    for name, val, kw in cells:
        seqs = make_sequences(n_seq, n_frames, rng, **kw)
        noise = kw.get("noise", 2.0)
        m = metrics(seqs, run_bridgecam(seqs, R, rng))
        sp = metrics(seqs, run_subpix(seqs, 11, rng))
        crb = numeric_crb(seqs, R, noise, n_sub=2)
        contrast = kw.get("white", 220.0) - kw.get("black", 30.0)
        # reported uncertainty (mean of the fit's sigma) on the reference frames
        sig = float(np.nanmean([fit_xcorners(s["frames"][0], s["truth"][0], R).sigma_xy_px for s in seqs]))
        out.append(
            {
                "param": name,
                "value": val,
                "bridgecam_rms_axis_px": m["rms_axis_px"],
                "bridgecam_disp_rms_axis_px": m["disp_rms_axis_px"],
                "bridgecam_failures": m["failures"],
                "reported_sigma_px": sig,
                "crb_axis_px": crb,
                "crb_closed_form_axis_px": crb_xcorner_closed_form_px(contrast, noise, kw.get("blur", 1.0), R),
                "ratio_to_crb": m["rms_axis_px"] / crb,
                "subpix11_rms_axis_px": sp["rms_axis_px"],
            }
        )
    return {"R": R, "cells": out, "n_seq": n_seq, "n_frames": n_frames}


def part_c(rng):
    import pyidi

    R = auto_half_window_px(80.0)
    W, H = 1800, 540
    grid = [(i, j) for i in range(5) for j in range(2)]
    centres = [np.array([200.0 + 330 * i, 140.0 + 260 * j]) + rng.uniform(-0.5, 0.5, 2) for i, j in grid]
    boards = [board_facing(c, 80.0, black_dn=30, white_dn=220, blur_sigma_px=1.0) for c in centres]
    frames = [render((H, W), boards, read_noise_dn=2.0, rng=rng) for _ in range(4)]
    truth = np.concatenate([b.inner_corners_px() for b in boards])
    n = len(truth)
    res = {"n_corners": n, "R": R}
    g = truth + rng.uniform(-0.5, 0.5, truth.shape)
    prev = fit_xcorners(frames[0], g, R)
    reps = 60
    t = time.perf_counter()
    for k in range(reps):
        prev = fit_xcorners(frames[k % 4], prev.xy_px, R, init=prev)
    res["bridgecam_warm_us_per_corner"] = (time.perf_counter() - t) / reps / n * 1e6
    t = time.perf_counter()
    for k in range(reps // 3):
        fit_xcorners(frames[k % 4], g, R)
    res["bridgecam_cold_us_per_corner"] = (time.perf_counter() - t) / (reps // 3) / n * 1e6
    # the same window as pyidi's LK roi (LK_ROI x LK_ROI), for the per-point cost comparison
    r_lk = LK_ROI // 2
    prev = fit_xcorners(frames[0], g, r_lk)
    t = time.perf_counter()
    for k in range(reps):
        prev = fit_xcorners(frames[k % 4], prev.xy_px, r_lk, init=prev)
    res["bridgecam_warm_lk_window_us_per_corner"] = (time.perf_counter() - t) / reps / n * 1e6
    res["lk_window"] = f"{LK_ROI}x{LK_ROI}"
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-5)
    t = time.perf_counter()
    for k in range(reps):
        cv2.cornerSubPix(frames[k % 4], g.astype(np.float32).reshape(-1, 1, 2), (11, 11), (-1, -1), crit)
    res["cornerSubPix11_us_per_corner"] = (time.perf_counter() - t) / reps / n * 1e6
    det = chess_detector(3)
    crops = [np.ascontiguousarray(frames[0][int(y) - 20 : int(y) + 21, int(x) - 20 : int(x) + 21]) for x, y in g]
    t = time.perf_counter()
    for _ in range(reps):
        for c in crops:
            det.detect(c)
    res["chess_corners_us_per_corner"] = (time.perf_counter() - t) / reps / n * 1e6
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        nf = 40
        video = pyidi.VideoReader(np.array([frames[k % 4] for k in range(nf)]), root=tmp)
        lk = pyidi.LucasKanade(video)
        lk.configure(roi_size=(LK_ROI, LK_ROI), verbose=0, show_pbar=False, processes=1, use_compiled_kernel=True)
        lk.set_points(np.rint(truth[:, ::-1]).astype(np.int64))
        lk.get_displacements(autosave=False)  # compile
        t = time.perf_counter()
        lk.get_displacements(autosave=False)
        res["pyidi_lk_us_per_corner"] = (time.perf_counter() - t) / (nf - 1) / n * 1e6
    res.update(tracker_speed(rng))
    return res


def tracker_speed(rng, n_frames: int = 150) -> dict:
    """Frames/s of Tracker.process for 10 targets (20 corners) on 1800x540 frames, one thread."""
    from bridgecam.schemas.site import parse_site

    R = auto_half_window_px(80.0)
    W, H = 1800, 540
    grid = [(i, j) for i in range(5) for j in range(2)]
    centres = [np.array([200.0 + 330 * i, 140.0 + 260 * j]) + rng.uniform(-0.5, 0.5, 2) for i, j in grid]
    boards = [board_facing(c, 80.0, black_dn=30, white_dn=220, blur_sigma_px=1.0) for c in centres]
    frames = [render((H, W), boards, read_noise_dn=2.0, rng=rng) for _ in range(4)]
    n = 2 * len(boards)
    res: dict = {"R": R}

    site = parse_site(
        {
            "bridge": "bench",
            "camera": {"focal_length_mm": 50, "pixel_pitch_um": 3.45, "width_px": W, "height_px": H, "tilt_deg": 5},
            "targets": [
                {
                    "id": f"T{k}",
                    "role": "reference" if k < 2 else "measuring",
                    "approx_xy_px": (float(c[0]) + 8, float(c[1]) - 5),
                }
                for k, c in enumerate(centres)
            ],
            "units": [{"id": "u", "references": ["T0", "T1"], "measuring": [f"T{k}" for k in range(2, 10)]}],
        }
    )
    tr = Tracker(site)
    tr.process(FullFrame(frames[0]), 0, 0)
    nfr = n_frames
    views = [FullFrame(f) for f in frames]
    t = time.perf_counter()
    for k in range(1, nfr + 1):
        fo = tr.process(views[k % 4], k, k)
    dt = time.perf_counter() - t
    res["tracker_fps_10_targets"] = nfr / dt
    res["tracker_us_per_corner_all_in"] = dt / nfr / n * 1e6
    res["tracker_all_ok"] = all(o.status.name == "OK" for o in fo.targets.values())
    return res


# ------------------------------------------------------------------------------------------------- part d
D_SHAPE = (130, 200)  # one board of 60 px squares per rendered crop
D_SQUARE_PX = 60.0
D_ORIGIN = (1800.0, 900.0)  # the crop's place in a 4096 x 2160 frame (vignetting is about the frame centre)
D_CORNER_ORIGIN = (3600.0, 1800.0)  # a crop near the frame's corner (strongest vignetting gradient)
RMS_OVER_CRB_LIMIT = 1.5
BIAS_LIMIT_PX = 0.002


def _d_conditions():
    """(name, optics, sensor, board kwargs, origin, post) per model-mismatch condition; post: "jpeg90" / "h264"."""
    from bridgecam.sim.optics import PSF, Optics, Sensor

    s8 = Sensor(bits=8, read_noise_dn=2.0)
    ang = math.radians(35.0)

    def grad(dn_per_px):  # DN/px across the window at its mean level (125 DN)
        return (dn_per_px / 125.0 * math.cos(ang), dn_per_px / 125.0 * math.sin(ang))

    c = []
    c.append(("reference (Gaussian PSF, 8 bit)", Optics(), s8, {}, D_ORIGIN, None))
    for g in (0.1, 0.2):
        o = Optics(
            illumination_gradient_per_px=grad(g), illumination_origin_xy_px=(D_ORIGIN[0] + 100, D_ORIGIN[1] + 65)
        )
        c.append((f"illumination gradient {g} DN/px", o, s8, {}, D_ORIGIN, None))
    c.append(("vignetting 50 % at the frame corner", Optics(vignetting=0.5), s8, {}, D_CORNER_ORIGIN, None))
    c.append(("defocus disk r = 2 px", Optics(psf=PSF.defocus_disk(2.0, n_rings=3)), s8, {}, D_ORIGIN, None))
    c.append(("astigmatism +1 px along x", Optics(psf=PSF.astigmatic(1.0, 0.0)), s8, {}, D_ORIGIN, None))
    c.append(("astigmatism +1 px at 45 deg", Optics(psf=PSF.astigmatic(1.0, 45.0)), s8, {}, D_ORIGIN, None))
    c.append(("motion blur 3 px along x", Optics(psf=PSF.motion(3.0, 0.0)), s8, {}, D_ORIGIN, None))
    c.append(("saturation (white 320 DN -> 255)", Optics(), s8, {"white": 320.0}, D_ORIGIN, None))
    for bits in (10, 12, 16):
        c.append((f"{bits}-bit data", Optics(), Sensor(bits=bits, read_noise_dn=2.0), {}, D_ORIGIN, None))
    c.append(("float image in [0, 1]", Optics(), Sensor(bits=0, read_noise_dn=2.0), {}, D_ORIGIN, None))
    shot = Sensor(bits=8, read_noise_dn=0.5, shot_noise_gain=0.5)
    c.append(("shot noise (gain 0.5 DN, read 0.5 DN)", Optics(), shot, {}, D_ORIGIN, None))
    c.append(("JPEG quality 90 (no limit)", Optics(), s8, {}, D_ORIGIN, "jpeg90"))
    c.append(("H.264 video (no limit)", Optics(), s8, {}, D_ORIGIN, "h264"))
    return c


H264_CRF = 23
"""x264's default constant rate factor ("typical bitrate": what a camera or recorder left at its defaults gives)."""


def h264_round_trip(frames: list[np.ndarray], crf: int = H264_CRF, fps: float = 30.0) -> tuple[list[np.ndarray], float]:
    """Encode 8-bit grey ``frames`` as one H.264 clip (libx264 through PyAV, yuv420p, ``crf``, preset medium: inter
    frames predicted from the ones before, as a camera's stream is) and decode it. Returns the decoded frames and
    the stream's bits per pixel. OpenCV's pip wheels ship no H.264 encoder; PyAV's wheels carry FFmpeg with x264
    (``av`` in bench/requirements.txt)."""
    import io

    import av

    h, w = frames[0].shape
    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4") as out:
        st = out.add_stream("libx264", rate=int(fps))
        st.width, st.height, st.pix_fmt = w, h, "yuv420p"
        st.options = {"crf": str(crf), "preset": "medium"}
        for f in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f, dtype=np.uint8), format="gray")
            for pkt in st.encode(vf.reformat(format="yuv420p")):
                out.mux(pkt)
        for pkt in st.encode():
            out.mux(pkt)
    size_bits = 8 * buf.getbuffer().nbytes
    buf.seek(0)
    with av.open(buf) as inp:
        decoded = [fr.to_ndarray(format="gray") for fr in inp.decode(video=0)]
    if len(decoded) != len(frames):
        raise RuntimeError(f"H.264 round trip gave {len(decoded)} frames for {len(frames)}")
    return decoded, size_bits / (w * h * len(frames))


def _d_board(centre, angle_deg, skew_deg=0.0, white=220.0, black=30.0, blur=1.0):
    return board_facing(
        centre, D_SQUARE_PX, angle_deg=angle_deg, skew_deg=skew_deg, black_dn=black, white_dn=white, blur_sigma_px=blur
    )


def censored_information(mean: np.ndarray, sigma: np.ndarray, full_scale: float, quantum: float) -> np.ndarray:
    """Share of a pixel's Gaussian Fisher information about its mean that survives clipping at 0 and full scale.

    A pixel reads ``clip(round(X), 0, full_scale)``, ``X ~ N(mean, sigma^2)``: a reading at full scale says only
    ``X >= full_scale - quantum / 2`` (a censored observation, Tobit). Its information about the mean is
    ``(Phi(z) - z phi(z) + phi(z)^2 / Q(z)) / sigma^2`` with ``z = (c - mean) / sigma`` at the clipping level ``c``
    (and the same from below at ``quantum / 2``): 1 far below the clip, 0 far above it, in between near it. Clipped
    pixels are not worthless near the edge and unclipped ones near the clip carry less than a free pixel.
    """
    from scipy.special import log_ndtr, ndtr

    def share(z: np.ndarray) -> np.ndarray:
        log_phi = -0.5 * z * z - 0.5 * math.log(2.0 * math.pi)
        return ndtr(z) - z * np.exp(log_phi) + np.exp(2.0 * log_phi - log_ndtr(-z))

    hi = share((full_scale - 0.5 * quantum - mean) / sigma)
    lo = share((mean - 0.5 * quantum) / sigma)
    return np.clip(hi * lo, 0.0, 1.0)


def _d_crb(centre, angle_deg, white, optics, sensor, origin, R):
    """Per-axis CRB (2 corners, 2 axes) px, with the nuisance parameters known and unknown.

    Fisher information of the exact optics render over each corner's window, from central differences in the
    position (x, y) and, for the nuisance version, in black, white, blur, rotation and skew; the sensor's
    level-dependent variance (read + shot + 1/12 quantisation); near and beyond the clipping levels each pixel
    carries its censored share (:func:`censored_information`).
    ``crb_grad``: the illumination's offset and contrast gradients (x, y) unknown as well, the bound for a
    detector that does not assume a flat illumination (what the gradient and vignetting conditions demand).
    Returns ``(crb_known (2, 2), crb_nuisance (2, 2), crb_grad (2, 2))``.
    """
    from bridgecam.sim.optics import render_optics

    base = dict(centre=np.asarray(centre, float), angle_deg=angle_deg, skew_deg=0.0, white=white, black=30.0, blur=1.0)
    steps = {"x": 1e-3, "y": 1e-3, "black": 0.05, "white": 0.05, "blur": 1e-3, "angle_deg": 1e-3, "skew_deg": 1e-3}

    def rend(name, h):
        kw = dict(base)
        if name == "x":
            kw["centre"] = kw["centre"] + (h, 0.0)
        elif name == "y":
            kw["centre"] = kw["centre"] + (0.0, h)
        else:
            kw[name] = kw[name] + h
        return render_optics(D_SHAPE, [_d_board(**kw)], optics, origin_xy_px=origin)

    k = (1.0 / 255.0) if sensor.bits == 0 else sensor.full_scale / 255.0
    board = _d_board(**base)
    I0 = render_optics(D_SHAPE, [board], optics, origin_xy_px=origin)
    G = {n: (rend(n, h) - rend(n, -h)) / (2 * h) * k for n, h in steps.items()}
    var = sensor.variance_out(I0)
    info = censored_information(I0 * k, np.sqrt(var), sensor.full_scale, quantum=0.0 if sensor.bits == 0 else 1.0)
    # rotation and skew move the corners (they turn about the plate centre): per corner, the derivative about the
    # corner itself is the one with the corner's own motion removed
    dc = {}
    for n in ("angle_deg", "skew_deg"):
        kw_p, kw_m = dict(base), dict(base)
        kw_p[n] += steps[n]
        kw_m[n] -= steps[n]
        dc[n] = (_d_board(**kw_p).inner_corners_px() - _d_board(**kw_m).inner_corners_px()) / (2 * steps[n])
    known, nuis, grad = [], [], []
    for ci, c in enumerate(board.inner_corners_px()):
        x0 = int(np.rint(c[0])) - R - int(origin[0])
        y0 = int(np.rint(c[1])) - R - int(origin[1])
        sl = (slice(y0, y0 + 2 * R + 1), slice(x0, x0 + 2 * R + 1))
        w = (info[sl] / var[sl]).ravel()
        cols = []
        for n in steps:
            col = G[n][sl].ravel()
            if n in dc:
                col = col - dc[n][ci, 0] * G["x"][sl].ravel() - dc[n][ci, 1] * G["y"][sl].ravel()
            cols.append(col)
        J = np.stack(cols, axis=1)
        F = J.T @ (J * w[:, None])
        known.append(np.sqrt(np.diag(np.linalg.inv(F[:2, :2]))))
        nuis.append(np.sqrt(np.diag(np.linalg.inv(F))[:2]))
        # the illumination unknown too: offset and contrast gradients across the window, x and y
        yy, xx = np.mgrid[sl[0], sl[1]]
        wx = (xx + origin[0] - c[0]).ravel().astype(float)
        wy = (yy + origin[1] - c[1]).ravel().astype(float)
        level = (I0[sl].ravel() - 0.5 * (white + base["black"])) * k
        Jg = np.concatenate([J, np.stack([wx, wy, wx * level, wy * level], axis=1)], axis=1)
        Fg = Jg.T @ (Jg * w[:, None])
        grad.append(np.sqrt(np.diag(np.linalg.inv(Fg))[:2]))
    return np.array(known), np.array(nuis), np.array(grad)


def part_d(rng, n_boards, n_frames):
    """Model mismatch: RMS / CRB, bias and coverage per condition against the exact rendered truth."""
    from bridgecam.sim.optics import render_optics

    R = auto_half_window_px(D_SQUARE_PX)
    rows = []
    h264_note = None
    for name, optics, sensor, bkw, origin, post in _d_conditions():
        errs, crbs, crbs_n, crbs_g, sys_errs, n_total, n_ok = [], [], [], [], [], 0, 0
        bpp: list[float] = []
        t0 = time.perf_counter()
        for _ in range(n_boards):
            centre = np.array(origin) + (100.0, 65.0) + rng.uniform(-0.5, 0.5, 2)
            angle = rng.uniform(-3.0, 3.0)
            white = bkw.get("white", 220.0)
            board = _d_board(centre, angle, white=white)
            irr = render_optics(D_SHAPE, [board], optics, origin_xy_px=origin)
            truth = board.inner_corners_px()
            ck, cn, cg = _d_crb(centre, angle, white, optics, sensor, origin, R)
            crbs_g.append(cg)
            crbs.append(ck)
            crbs_n.append(cn)
            # systematic error: the noise-free irradiance through the sensor's scale and clipping, not rounded
            k = (1 / 255.0) if sensor.bits == 0 else sensor.full_scale / 255.0
            clean = np.clip(irr * k, 0, sensor.full_scale)
            o_px = (int(origin[0]), int(origin[1]))
            f0 = fit_xcorners(clean, truth, R, origin_xy_px=o_px, full_scale=sensor.full_scale)
            sys_errs.append(f0.xy_px - truth)
            images = [sensor.expose(irr, rng) for _ in range(n_frames)]
            if post == "jpeg90":
                images = [
                    cv2.imdecode(cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 90])[1], -1) for im in images
                ]
            elif post == "h264":
                images, b = h264_round_trip(images)
                bpp.append(b)
                h264_note = f"libx264 crf {H264_CRF} preset medium, yuv420p, {n_frames}-frame clips"
            for img in images:
                guess = truth + rng.uniform(-1.0, 1.0, truth.shape)
                fit = fit_xcorners(img, guess, R, origin_xy_px=(int(origin[0]), int(origin[1])), noise_model="auto")
                n_total += 2
                n_ok += int(np.sum(fit.converged))
                errs.append(fit.xy_px - truth)
        e = np.concatenate(errs)
        ok = np.all(np.isfinite(e), axis=1)
        rms = float(np.sqrt(np.mean(e[ok] ** 2)))
        crb = float(np.sqrt(np.mean(np.square(crbs))))
        crb_n = float(np.sqrt(np.mean(np.square(crbs_n))))
        crb_g = float(np.sqrt(np.mean(np.square(crbs_g))))
        bias = np.mean(e[ok], axis=0)
        sys_e = np.concatenate(sys_errs)
        sys_max = float(np.nanmax(np.abs(sys_e))) if np.any(np.isfinite(sys_e)) else float("nan")
        limit = post is None
        rows.append(
            {
                "condition": name,
                "rms_axis_px": rms,
                "crb_axis_px": crb,
                "crb_nuisance_axis_px": crb_n,
                "ratio_to_crb": rms / crb_n,
                "crb_gradient_axis_px": crb_g,
                "ratio_to_crb_gradient": rms / crb_g,
                "systematic_max_abs_px": sys_max,
                "bias_xy_px": [float(v) for v in bias],
                "bias_se_px": rms / math.sqrt(max(int(ok.sum()), 1)),
                "coverage": n_ok / max(n_total, 1),
                "n_corners": n_total,
                "limit": limit,
                "pass": bool(rms / crb_n <= RMS_OVER_CRB_LIMIT and sys_max <= BIAS_LIMIT_PX) if limit else None,
                "seconds": time.perf_counter() - t0,
                **({"h264_bits_per_pixel": float(np.mean(bpp))} if bpp else {}),
            }
        )
    return {"R": R, "rows": rows, "n_boards": n_boards, "n_frames": n_frames, "h264": h264_note}


def format_part_d(d: dict) -> str:
    lines = [
        f"\n(d) model mismatch (sim/optics.py), exact rendered truth; 60 px squares, R = {d['R']}, read noise 2 DN "
        f"(8-bit units), blur 1 px; {d['n_boards']} boards x {d['n_frames']} frames x 2 corners per condition; "
        f"weighted fit with the noise estimated from the data (noise_model='auto'). Limits: RMS <= "
        f"{RMS_OVER_CRB_LIMIT} x CRB, |bias| <= {BIAS_LIMIT_PX} px",
        f"{'condition':40s} {'rms/axis':>9s} {'CRB':>8s} {'CRB_nui':>8s} {'ratio':>6s} {'sys|max|':>8s} "
        f"{'bias x':>8s} {'bias y':>8s} {'(se)':>7s} {'cover':>6s} result     {'CRB_ill':>8s} {'ratio':>6s}",
    ]
    for r in d["rows"]:
        if "skipped" in r:
            lines.append(f"{r['condition']:40s} not measured: {r['skipped']}")
            continue
        res = "PASS" if r["pass"] else ("FAIL" if r["limit"] else "(no limit)")
        lines.append(
            f"{r['condition']:40s} {r['rms_axis_px']:9.5f} {r['crb_axis_px']:8.5f} {r['crb_nuisance_axis_px']:8.5f} "
            f"{r['ratio_to_crb']:6.2f} {r['systematic_max_abs_px']:8.5f} {r['bias_xy_px'][0]:+8.5f} {r['bias_xy_px'][1]:+8.5f} {r['bias_se_px']:7.5f} "
            f"{100 * r['coverage']:5.1f}% {res:10s} {r['crb_gradient_axis_px']:8.5f} {r['ratio_to_crb_gradient']:6.2f}"
        )
    lines += [
        "    CRB: Fisher information of the exact render (finite differences) with the sensor's variance (read + shot",
        "    + 1/12 DN^2 quantisation), clipped pixels by their censored share; CRB with the position alone unknown, CRB_nui with black,",
        "    white, blur, rotation and skew unknown too (the bound for a detector that does not know them; the two agree",
        "    unless clipping breaks the corner's symmetry). ratio = rms / CRB_nui. sys|max| = largest error on the",
        "    noise-free image (scaled and clipped, not rounded): the model-mismatch bias, limit 0.002 px. bias x/y",
        "    (se) = mean error of the noisy corners and its standard error. JPEG/H.264: CRB of the uncompressed frame.",
        "    CRB_ill (no limit) = CRB_nui with the illumination unknown too (offset and contrast gradients across the",
        "    window, x and y), the bound for a detector that does not assume a flat illumination, as the gradient and",
        "    vignetting conditions require; the limit stays on CRB_nui. Where the white squares are clipped the",
        "    gradients are seen only on the black squares and the edges, so that bound is far above CRB_nui.",
    ]
    h264 = [r for r in d["rows"] if "h264_bits_per_pixel" in r]
    if h264:
        lines.append(f"    H.264: {d['h264']}, {h264[0]['h264_bits_per_pixel']:.3f} bits per pixel.")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------- main
def _fmt(v, nd=4):
    return "   -   " if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def format_part_a(a: dict) -> str:
    """Table (a) of :func:`part_a`'s result: every method at the reference condition, CRB beside."""
    n_a, f_a = a["n_seq"], a["n_frames"]
    lines = [
        f"\n(a) reference condition: noise 2 DN, blur 1 px, contrast 190 DN, squares 80 px, rotations +-3 deg; "
        f"{n_a} sequences x {f_a} frames x 2 corners = {2 * n_a * f_a} corners, {2 * n_a * (f_a - 1)} displacements "
        f"(shifts up to +-2 px). bridgecam window R = {a['R']} px (auto: min(0.4*square, square/2 - 3 blur, 24)).",
        f"    CRB per axis for R={a['R']}: numeric {a['crb_axis_px']:.5f} px (renderer finite differences, "
        f"{min(6, n_a) * 2} corners), closed form {a['crb_closed_form_axis_px']:.5f} px",
        f"{'method':24s} {'window':34s} {'rms/axis':>9s} {'radial':>9s} {'disp/axis':>9s} {'CRB/axis':>9s} "
        f"{'ratio':>6s} {'dratio':>6s} fail",
    ]
    for k, v in a["rows"].items():
        lines.append(
            f"{k:24s} {v['window']:34s} {_fmt(v.get('rms_axis_px'))} {_fmt(v.get('rms_radial_px'))} "
            f"{_fmt(v['disp_rms_axis_px'])} {_fmt(v['crb_axis_px'], 5)} {_fmt(v['ratio_to_crb'], 2):>6s} "
            f"{_fmt(v['disp_ratio_to_crb'], 2):>6s} {v.get('failures', 0)}"
        )
    lines.append(
        "    ratio = rms/axis / CRB of that method's window; dratio = disp/axis / (sqrt2 * CRB); "
        "pyidi gives displacements only"
    )
    return "\n".join(lines)


def format_part_b(b: dict) -> str:
    """Table (b) of :func:`part_b`'s result: the one-at-a-time sweep with the CRB (numeric and closed form)."""
    lines = [
        f"\n(b) sweep around the reference (one parameter at a time), bridgecam R = {b['R']}, "
        f"{b['n_seq']} sequences x {b['n_frames']} frames per cell",
        f"{'param':12s} {'value':>6s} {'rms/axis':>9s} {'disp/axis':>9s} {'sigma_rep':>9s} {'CRB':>9s} "
        f"{'CRB_cf':>9s} {'ratio':>6s} {'subpix11':>9s} fail",
    ]
    for c in b["cells"]:
        lines.append(
            f"{c['param']:12s} {c['value']:6.1f} {_fmt(c['bridgecam_rms_axis_px'])} "
            f"{_fmt(c['bridgecam_disp_rms_axis_px'])} "
            f"{_fmt(c['reported_sigma_px'])} {_fmt(c['crb_axis_px'], 5)} {_fmt(c['crb_closed_form_axis_px'], 5)} "
            f"{c['ratio_to_crb']:6.2f} {_fmt(c['subpix11_rms_axis_px'])} {c['bridgecam_failures']}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples (smoke run)")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--speed", action="store_true", help="only Tracker.process frames/s for 10 targets")
    ap.add_argument("--mismatch", action="store_true", help="only part (d): model mismatch (optics, sensor)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    rng = np.random.default_rng(args.seed)
    if args.mismatch:
        d = part_d(rng, *((2, 4) if args.quick else (4, 30)))
        print(format_part_d(d))
        out = OUT.parent / "corners_mismatch.json"
        out.write_text(json.dumps({"d_mismatch": d, "seed": args.seed, "quick": args.quick}, indent=1, default=float))
        print(f"\nwrote {out}")
        return 0
    if args.speed:
        runs = [tracker_speed(rng, 300)["tracker_fps_10_targets"] for _ in range(3)]
        print(
            f"Tracker.process, 10 targets (1800x540 frames), 3 runs of 300 frames: "
            f"{', '.join(f'{v:.0f}' for v in runs)} frames/s (best {max(runs):.0f})"
        )
        return 0
    n_a, f_a = (6, 4) if args.quick else (24, 6)
    n_b, f_b = (3, 3) if args.quick else (10, 4)
    t0 = time.perf_counter()
    a = part_a(rng, n_a, f_a)
    print(format_part_a(a))
    b = part_b(rng, n_b, f_b)
    print(format_part_b(b))
    c = part_c(rng)
    print(
        f"\n(c) speed, one thread (NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS')}, cv2.setNumThreads(1)), "
        f"{c['n_corners']} corners per frame, R = {c['R']}"
    )
    for k in (
        "bridgecam_warm_us_per_corner",
        "bridgecam_cold_us_per_corner",
        "bridgecam_warm_lk_window_us_per_corner",
        "cornerSubPix11_us_per_corner",
        "chess_corners_us_per_corner",
        "pyidi_lk_us_per_corner",
        "tracker_us_per_corner_all_in",
    ):
        print(f"    {k:34s} {c[k]:9.1f} us")
    print(
        f"    Tracker.process, 10 targets (1800x540 frames): {c['tracker_fps_10_targets']:.0f} frames/s "
        f"(all OK: {c['tracker_all_ok']})"
    )
    print(
        "    chess-corners: detector + refiner on a 41x41 crop per corner; "
        "pyidi: per point per frame incl. its frame loop"
    )
    d = part_d(rng, *((2, 4) if args.quick else (4, 30)))
    print(format_part_d(d))
    res = {
        "a_accuracy": a,
        "b_sweep": b,
        "c_speed": c,
        "d_mismatch": d,
        "seed": args.seed,
        "quick": args.quick,
        "runtime_s": time.perf_counter() - t0,
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(res, indent=1, default=float))
    print(f"\nwrote {OUT} in {res['runtime_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
