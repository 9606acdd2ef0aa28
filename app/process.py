"""``bridgecam process SITE.toml --source DIR_OR_VIDEO --out OUTDIR``: offline detection + compensation.

Runs the same cores as the live services (:class:`bridgecam.app.pipeline.MeasurementPipeline`) over recorded frames
(an image folder in frame order, or a video file) and writes Parquet files into OUTDIR:
``displacements.parquet``, ``corners.parquet``, ``motion.parquet``, ``events.parquet`` (the column sets of the
``displacements``, ``corners``, ``motion`` and ``events`` message schemas, ``docs/storage.md``).
Unreadable frames and frames of the wrong size or pixel type (anything but 8/16-bit integer or float mono/BGR)
are counted, logged and recorded as events; they never stop the run. 16-bit and float frames are measured, with
the contrast thresholds scaled to their full scale.

Datum (DESIGN.md rule 15): ``--datum FILE`` starts from the datums of FILE (a compensate state file, or one
written by ``--save-datum``), loaded by the same code as the live service
(:func:`bridgecam.compensate.datumstate.start_compensator`), so recordings of different days share one zero; a
file that cannot be used, or whose datum does not match the site's unit, is an error (exit 2), never a silent new
zero. ``--save-datum FILE`` writes the datums in use at the end (those loaded or the ones this run set).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from bridgecam.app.pipeline import MeasurementPipeline
from bridgecam.capture.sources import IMAGE_SUFFIXES, BadFrame, Frame, SourceError, folder_frames, video_frames
from bridgecam.common.progress import Progress
from bridgecam.compensate.compensator import CompensatorSettings
from bridgecam.compensate.datum import DatumError, write_state
from bridgecam.compensate.datumstate import start_compensator
from bridgecam.detect.frameview import FrameError, FullFrame
from bridgecam.schemas import messages
from bridgecam.schemas.site import SiteConfig, SiteConfigError, load_site

log = logging.getLogger("bridgecam.app.process")


class _TableWriter:
    """Streams record batches of one schema into one Parquet file."""

    def __init__(self, path: Path, schema: pa.Schema) -> None:
        self.path = path
        self.schema = schema
        self.writer: pq.ParquetWriter | None = None
        self.pending: list[pa.RecordBatch] = []
        self.rows = 0

    def add(self, batch: pa.RecordBatch) -> None:
        if batch.num_rows == 0:
            return
        self.pending.append(batch)
        self.rows += batch.num_rows
        if sum(b.num_rows for b in self.pending) >= 50_000:
            self._flush()

    def _flush(self) -> None:
        if not self.pending:
            return
        table = pa.Table.from_batches(self.pending, schema=self.schema)
        if self.writer is None:
            self.writer = pq.ParquetWriter(self.path, self.schema, compression="zstd")
        self.writer.write_table(table, row_group_size=256_000)
        self.pending.clear()

    def close(self) -> None:
        self._flush()
        if self.writer is None:  # an empty file with the schema, so readers see the columns
            pq.write_table(self.schema.empty_table(), self.path)
        else:
            self.writer.close()


@dataclass
class ProcessSummary:
    frames: int
    bad_frames: int
    displacement_rows: int
    corner_rows: int
    event_rows: int
    seconds: float
    lost: dict[str, int]
    datum_units: list[str]


def frames_from(source: str, fps: float) -> Iterator[Frame | BadFrame]:
    p = Path(source)
    if p.is_dir():
        return folder_frames(p, fps)
    return video_frames(str(p), fps)


def count_frames(source: str) -> int | None:
    """Frames of an image folder, for the progress bar's ETA; None for a video (its rate is still shown)."""
    p = Path(source)
    if p.is_dir():
        return sum(1 for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES) or None
    return None


def process(
    site: SiteConfig,
    source: str,
    out: Path,
    max_frames: int | None = None,
    datum: Path | None = None,
    save_datum: Path | None = None,
) -> ProcessSummary:
    """Detect and compensate every frame of ``source``; write Parquet to ``out``.

    ``datum``: start from the datums of this state file (raises :class:`DatumError` when it is missing or any of
    its datums cannot be used for the site); ``save_datum``: write the datums in use there at the end.
    """
    bridge, camera = site.bridge, site.camera.id
    start_events: list[tuple[str, str, str]] = []
    if datum is not None:
        if not Path(datum).is_file():
            raise DatumError(f"datum file {datum} does not exist")
        comp, plan, start_events = start_compensator(CompensatorSettings.from_site(site), datum)
        assert plan is not None
        if plan.invalid:
            raise DatumError("; ".join(sorted(set(plan.invalid.values()))))
        for unit_id in plan.missing:
            log.warning("datum file %s has no datum for unit %s: this run sets a new one", datum, unit_id)
    else:
        comp, _, _ = start_compensator(CompensatorSettings.from_site(site), None)
    out.mkdir(parents=True, exist_ok=True)
    pipe = MeasurementPipeline(site, compensator=comp)
    writers = {
        name: _TableWriter(out / f"{name}.parquet", messages.SCHEMAS[name])
        for name in ("displacements", "corners", "motion", "events")
    }
    t0 = time.monotonic()
    n_bad = 0
    n = 0

    def reject(item: Frame | BadFrame, reason: str) -> None:
        log.warning("frame %d rejected: %s", item.seq, reason)
        writers["events"].add(
            messages.events_table(
                [("bad_frame", item.name or str(item.seq), reason)],
                bridge,
                camera,
                t_ns=item.t_capture_ns,
                seq=item.seq,
                service="process",
                severity="warning",
            )
        )

    if start_events:
        writers["events"].add(messages.events_table(start_events, bridge, camera, service="process"))
    bar = Progress(max_frames or count_frames(source), "process", unit="frame", logger=log)
    for item in frames_from(source, site.camera.fps):
        if max_frames is not None and n + n_bad >= max_frames:
            break
        bar.update(1, rejected=n_bad)
        if isinstance(item, BadFrame):
            n_bad += 1
            reject(item, item.reason)
            continue
        try:
            obs, result = pipe.step(FullFrame(item.image), item.seq, item.t_capture_ns)
        except FrameError as exc:  # wrong size, channels or pixel type: rejected and counted, never the end of the run
            n_bad += 1
            reject(item, str(exc))
            continue
        n += 1
        writers["corners"].add(messages.corners_table(obs, bridge, camera))
        writers["displacements"].add(messages.displacements_table(result.displacements, bridge, camera))
        writers["motion"].add(messages.motion_table(result.motion, bridge, camera))
        if result.events:
            writers["events"].add(
                messages.events_table(
                    result.events, bridge, camera, t_ns=result.t_capture_ns, seq=result.seq, service="process"
                )
            )
    bar.close()
    for w in writers.values():
        w.close()
    if save_datum is not None:
        if comp.datums:
            write_state(save_datum, comp.datums)
            log.info("datums of unit(s) %s written to %s", sorted(comp.datums), save_datum)
        else:
            log.warning("no datum was set (no frame with every target of a unit OK): %s not written", save_datum)
    summary = ProcessSummary(
        frames=n,
        bad_frames=n_bad,
        displacement_rows=writers["displacements"].rows,
        corner_rows=writers["corners"].rows,
        event_rows=writers["events"].rows,
        seconds=time.monotonic() - t0,
        lost=dict(pipe.counts.lost),
        datum_units=sorted(comp.datums),
    )
    return summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("site", help="site configuration (TOML)")
    p.add_argument("--source", required=True, help="image folder (frames in name order) or video file")
    p.add_argument("--out", required=True, type=Path, help="output folder for the Parquet files")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument(
        "--datum", type=Path, default=None, metavar="FILE", help="start from the datums of FILE (no new reference)"
    )
    p.add_argument(
        "--save-datum", type=Path, default=None, metavar="FILE", help="write the datums in use to FILE at the end"
    )


def run(args: argparse.Namespace) -> int:
    try:
        site = load_site(args.site)
    except SiteConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    try:
        s = process(
            site, args.source, args.out, max_frames=args.max_frames, datum=args.datum, save_datum=args.save_datum
        )
    except (SourceError, DatumError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(
        f"processed {s.frames} frames in {s.seconds:.1f} s ({s.frames / max(s.seconds, 1e-9):.1f} frames/s), "
        f"{s.bad_frames} rejected; wrote {s.displacement_rows} displacement rows, {s.corner_rows} corner rows, "
        f"{s.event_rows} events to {args.out}"
    )
    for tid, k in sorted(s.lost.items()):
        print(f"  target {tid}: not usable in {k} frames")
    return 0
