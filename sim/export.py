"""``bridgecam sim SCENARIO OUTDIR``: write a scenario's frames, exact truth and site config to a folder.

Layout of OUTDIR: ``frame_000000.png`` ... (8-bit grey, cv2.imwrite), ``truth.parquet`` (one row per frame and
target: seq, t_ns, target_id, role, corner0_x_px, corner0_y_px, corner1_x_px, corner1_y_px, dx_mm, dy_mm, dz_mm,
cam_rx_rad, cam_ry_rad, cam_rz_rad, cam_tx_m, cam_ty_m, cam_tz_m, haze_dx_px, haze_dy_px) and ``site.toml``
(:func:`bridgecam.sim.scenarios.scene_site_config`, loadable by ``load_site``). The folder is what the ``folder``
capture source reads.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bridgecam.sim.scenarios import SCENARIOS, get_scenario, scene_site_config
from bridgecam.sim.scene import Scene

log = logging.getLogger(__name__)

TRUTH_SCHEMA = pa.schema(
    [
        ("seq", pa.int64()),
        ("t_ns", pa.int64()),
        ("target_id", pa.string()),
        ("role", pa.string()),
        ("corner0_x_px", pa.float64()),
        ("corner0_y_px", pa.float64()),
        ("corner1_x_px", pa.float64()),
        ("corner1_y_px", pa.float64()),
        ("dx_mm", pa.float64()),
        ("dy_mm", pa.float64()),
        ("dz_mm", pa.float64()),
        ("cam_rx_rad", pa.float64()),
        ("cam_ry_rad", pa.float64()),
        ("cam_rz_rad", pa.float64()),
        ("cam_tx_m", pa.float64()),
        ("cam_ty_m", pa.float64()),
        ("cam_tz_m", pa.float64()),
        ("haze_dx_px", pa.float64()),
        ("haze_dy_px", pa.float64()),
    ],
    metadata={"schema": "bridgecam.sim.truth", "version": "1"},
)


def frame_indices(scene: Scene, frames: None | int | slice | Sequence[int] = None, every: int = 1) -> list[int]:
    """Frames to export: all (None), the first N (int), a slice, or explicit indices; then every ``every``-th."""
    if every < 1:
        raise ValueError("every must be >= 1")
    if frames is None:
        idx = list(range(scene.n_frames))
    elif isinstance(frames, int):
        idx = list(range(min(frames, scene.n_frames)))
    elif isinstance(frames, slice):
        idx = list(range(scene.n_frames))[frames]
    else:
        idx = [int(i) for i in frames]
    return idx[::every]


def truth_table(scene: Scene, idx: Sequence[int]) -> pa.Table:
    """The truth rows (:data:`TRUTH_SCHEMA`) of frames ``idx``."""
    cols: dict[str, list[object]] = {f.name: [] for f in TRUTH_SCHEMA}
    for i in idx:
        tr = scene.truth(i)
        for t in scene.targets:
            c = tr.corners_xy_px[t.id]
            d = tr.displacement_mm[t.id]
            h = tr.haze_px[t.id]
            row = [
                i,
                tr.t_ns,
                t.id,
                t.role,
                c[0, 0],
                c[0, 1],
                c[1, 0],
                c[1, 1],
                d[0],
                d[1],
                d[2],
                *tr.cam_rotvec_rad,
                *tr.cam_translation_m,
                h[0],
                h[1],
            ]
            for name, v in zip(cols, row):
                cols[name].append(v.item() if isinstance(v, np.generic) else v)
    return pa.table(cols, schema=TRUTH_SCHEMA)


def export_scenario(
    name: str,
    outdir: str | Path,
    frames: None | int | slice | Sequence[int] = None,
    every: int = 1,
    region: tuple[int, int, int, int] | None = None,
    progress: Callable[[int, int], None] | None = None,
    **overrides: object,
) -> Path:
    """Write scenario ``name`` to ``outdir`` (module docstring); returns the folder.

    ``region = (x0, y0, w, h)`` writes crops instead of full frames (the truth stays in full-image pixels).
    ``progress(done, total)`` is called after each frame. ``overrides`` go to :func:`get_scenario`.
    """
    scene = get_scenario(name, **overrides)
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    idx = frame_indices(scene, frames, every)
    for k, i in enumerate(idx):
        img = scene.render(i, region=region)
        path = out / f"frame_{i:06d}.png"
        if not cv2.imwrite(str(path), img):
            raise OSError(f"cannot write {path}")
        if progress is not None:
            progress(k + 1, len(idx))
    pq.write_table(truth_table(scene, idx), out / "truth.parquet")
    (out / "site.toml").write_text(scene_site_config(scene).to_toml(), encoding="utf-8")
    log.info("exported %d frames of %s to %s", len(idx), name, out)
    return out


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """Arguments of ``bridgecam sim`` (the CLI dispatcher's ``add_arguments`` hook)."""
    ap.add_argument("scenario", nargs="?", help="scenario name (see --list)")
    ap.add_argument("outdir", nargs="?", help="output folder")
    ap.add_argument("--frames", type=int, default=None, help="export only the first N frames")
    ap.add_argument("--every", type=int, default=1, help="keep every K-th frame")
    ap.add_argument("--region", type=int, nargs=4, metavar=("X0", "Y0", "W", "H"), default=None, help="crop")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--list", action="store_true", help="list the scenarios and exit")


def run(args: argparse.Namespace) -> int:
    """Run ``bridgecam sim`` with parsed arguments (the CLI dispatcher's ``run`` hook)."""
    if args.list:
        for n, f in SCENARIOS.items():
            doc = (f.__doc__ or "").strip().splitlines()
            print(f"{n:22s} {doc[0] if doc else ''}")
        return 0
    if not args.scenario or not args.outdir:
        raise SystemExit("bridgecam sim: SCENARIO and OUTDIR are required (or --list)")
    if args.scenario not in SCENARIOS:
        raise SystemExit(f"bridgecam sim: unknown scenario {args.scenario!r}; use --list")
    overrides = {} if args.seed is None else {"seed": args.seed}

    bar = _progress(args.scenario)

    def report(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.set(done)
        elif done == total or done % 50 == 0:
            log.info("frame %d/%d", done, total)

    region = tuple(args.region) if args.region else None
    export_scenario(
        args.scenario, args.outdir, frames=args.frames, every=args.every, region=region, progress=report, **overrides
    )
    if bar is not None:
        bar.close()
    return 0


def _progress(desc: str) -> Any:
    """The shared progress bar of ``bridgecam-common`` (installed with the ``bridgecam`` command), else None."""
    try:
        from bridgecam.common.progress import Progress
    except ImportError:
        return None
    return Progress(None, f"sim {desc}", unit="frame", logger=log)


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry: ``python -m bridgecam.sim.export SCENARIO OUTDIR [--frames N] [--every K] [--list]``."""
    ap = argparse.ArgumentParser(prog="bridgecam sim", description=__doc__.splitlines()[0] if __doc__ else None)
    add_arguments(ap)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
