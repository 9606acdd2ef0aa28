"""``bridgecam reprocess ARCHIVE --out OUTDIR``: reprocess an archive of recordings on Dask, one task per recording.

An archive is a folder of recordings; a recording is a folder with its ``site.toml`` and its frames (images in
frame order, as ``bridgecam sim`` or a camera's recorder writes them, or one video file). Each recording is one
Dask task running :func:`bridgecam.app.process.process`, the code path of ``bridgecam process`` and of the live
services, into ``OUTDIR/<recording>/`` (``displacements.parquet``, ``corners.parquet``, ``motion.parquet``,
``events.parquet``). ``OUTDIR/reprocess.json`` lists every recording with its outcome, counts, time and worker.

The same command runs on a laptop and on a cluster: without ``--scheduler`` it starts a local Dask cluster of
``--workers`` processes (one thread each: the detector's kernels are single-threaded); with
``--scheduler tcp://HOST:8786`` it submits to an existing one (every worker needs bridgecam installed and the
archive and OUTDIR on a shared file system). Dask (``dask.distributed``) is the engine: a scheduler with work
stealing, retries of a task whose worker died, a dashboard, and deployments from ``dask-ssh`` to Kubernetes and
HPC job queues, none of which this project should write again.

A recording that cannot be processed (no site file, an invalid one, an unreadable source) is reported with its
error and the others go on; the exit status is 1 when any failed, 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from bridgecam.capture.sources import IMAGE_SUFFIXES

log = logging.getLogger("bridgecam.app.reprocess")

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov")


@dataclass
class Outcome:
    """What one recording's task did."""

    recording: str
    ok: bool
    error: str = ""
    frames: int = 0
    bad_frames: int = 0
    displacement_rows: int = 0
    seconds: float = 0.0
    worker: str = ""  # host:pid of the process that ran it


def recordings(archive: Path) -> list[Path]:
    """The recordings of ``archive``: its sub-folders that hold a ``site.toml``, in name order."""
    return sorted(p for p in archive.iterdir() if p.is_dir() and (p / "site.toml").is_file())


def source_of(recording: Path) -> Path:
    """The frames of a recording: the folder itself when it holds images, else its one video file."""
    if any(p.suffix.lower() in IMAGE_SUFFIXES for p in recording.iterdir()):
        return recording
    videos = sorted(p for p in recording.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
    if len(videos) != 1:
        raise ValueError(f"{recording}: no images, and {len(videos)} video files (need exactly one)")
    return videos[0]


def process_recording(recording: str, out: str, max_frames: int | None = None) -> Outcome:
    """One task: ``bridgecam process`` of one recording into ``out``; never raises (the error is the outcome)."""
    from bridgecam.app.process import process
    from bridgecam.schemas.site import load_site

    rec = Path(recording)
    worker = f"{socket.gethostname()}:{os.getpid()}"
    t0 = time.monotonic()
    try:
        site = load_site(rec / "site.toml")
        s = process(site, str(source_of(rec)), Path(out), max_frames=max_frames)
    except Exception as exc:  # a bad recording is reported, the archive goes on
        return Outcome(rec.name, False, f"{type(exc).__name__}: {exc}", seconds=time.monotonic() - t0, worker=worker)
    return Outcome(rec.name, True, "", s.frames, s.bad_frames, s.displacement_rows, time.monotonic() - t0, worker)


def reprocess(
    archive: Path,
    out: Path,
    *,
    scheduler: str | None = None,
    workers: int = 2,
    max_frames: int | None = None,
) -> list[Outcome]:
    """Submit one task per recording of ``archive`` to Dask and gather their outcomes (in the archive's order)."""
    from dask.distributed import Client, LocalCluster, as_completed

    recs = recordings(archive)
    out.mkdir(parents=True, exist_ok=True)
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    try:
        with Client(scheduler or cluster) as client:
            futures = {
                client.submit(process_recording, str(r), str(out / r.name), max_frames, key=f"recording-{r.name}"): r
                for r in recs
            }
            done: dict[str, Outcome] = {}
            for fut in as_completed(futures):
                o = fut.result()
                done[o.recording] = o
                log.info(
                    "%s: %s (%d frames, %.1f s, on %s)",
                    o.recording,
                    "ok" if o.ok else o.error,
                    o.frames,
                    o.seconds,
                    o.worker,
                )
    finally:
        if cluster is not None:
            cluster.close()
    outcomes = [done[r.name] for r in recs]
    (out / "reprocess.json").write_text(json.dumps([asdict(o) for o in outcomes], indent=1))
    return outcomes


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", type=Path, help="folder of recordings (each a folder with site.toml and its frames)")
    p.add_argument("--out", required=True, type=Path, help="output folder (one sub-folder per recording)")
    p.add_argument("--scheduler", default=None, help="an existing Dask scheduler (tcp://HOST:8786); default: local")
    p.add_argument("--workers", type=int, default=2, help="local cluster: worker processes (default 2)")
    p.add_argument("--max-frames", type=int, default=None, help="stop each recording after this many frames")


def run(args: argparse.Namespace) -> int:
    if not args.archive.is_dir():
        print(f"error: {args.archive} is not a folder", file=sys.stderr)
        return 2
    if not recordings(args.archive):
        print(f"error: {args.archive} holds no recording (a sub-folder with a site.toml)", file=sys.stderr)
        return 2
    if args.workers < 1:
        print("error: --workers must be at least 1", file=sys.stderr)
        return 2
    outcomes = reprocess(
        args.archive, args.out, scheduler=args.scheduler, workers=args.workers, max_frames=args.max_frames
    )
    for o in outcomes:
        state = f"{o.frames} frames, {o.displacement_rows} displacement rows" if o.ok else f"FAILED: {o.error}"
        print(f"{o.recording}: {state} ({o.seconds:.1f} s on {o.worker})")
    failed = sum(not o.ok for o in outcomes)
    print(f"{len(outcomes) - failed} of {len(outcomes)} recordings processed into {args.out}")
    return 1 if failed else 0
