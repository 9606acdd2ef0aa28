"""Reprocessing an archive on Dask (``bridgecam reprocess``): wall time against the number of worker processes.

Exports ``--recordings`` synthetic recordings of ``--frames`` full frames each (alternating slide-x and slide-y,
PNG files with their site.toml, as ``bridgecam sim`` writes them), then reprocesses the archive on a local Dask
cluster of 1, 2, ... workers (one task per recording) and prints the wall time, frames/s and speed-up; writes
bench/results/reprocess.json. On this 2-core machine more than 2 workers cannot go faster.

    .venv/bin/python bench/reprocess.py [--recordings 4] [--frames 30] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from bridgecam.app.reprocess import reprocess
from bridgecam.schemas.site import load_site
from bridgecam.sim.export import export_scenario

RESULTS = Path(__file__).parent / "results" / "reprocess.json"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recordings", type=int, default=4)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bridgecam-reprocess-"))
    try:
        archive = tmp / "archive"
        for k in range(a.recordings):
            export_scenario(("slide-x", "slide-y")[k % 2], archive / f"rec-{k:02d}", frames=a.frames)
        rows = []
        for n in a.workers:
            t0 = time.monotonic()
            outcomes = reprocess(archive, tmp / f"out-{n}", workers=n)
            wall = time.monotonic() - t0
            frames = sum(o.frames for o in outcomes)
            rows.append(
                {
                    "workers": n,
                    "recordings": len(outcomes),
                    "failed": sum(not o.ok for o in outcomes),
                    "frames": frames,
                    "wall_s": wall,
                    "frames_per_s": frames / wall,
                    "task_s": [o.seconds for o in outcomes],
                    "distinct_worker_processes": len({o.worker for o in outcomes}),
                }
            )
        base = rows[0]["wall_s"]
        cam = load_site(archive / "rec-00" / "site.toml")
        size = f"{cam.camera.width_px}x{cam.camera.height_px}, {len(cam.targets)} targets"
        print(f"{a.recordings} recordings x {a.frames} full frames ({size}), local Dask cluster")
        print(f"{'workers':>7} {'wall s':>7} {'frames/s':>8} {'speed-up':>8} {'processes':>9} {'failed':>6}")
        for r in rows:
            print(
                f"{r['workers']:7d} {r['wall_s']:7.1f} {r['frames_per_s']:8.2f} {base / r['wall_s']:8.2f}"
                f" {r['distinct_worker_processes']:9d} {r['failed']:6d}"
            )
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps({"args": vars(a), "rows": rows}, indent=1))
        return 0 if all(r["failed"] == 0 for r in rows) else 1
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())
