"""view service: the rerun inspection view — per-target crops with the fitted corners, edge and corner windows,
fit-quality and raw/corrected series, camera motion and chosen method, events — live from the bus, or replayed
from the Parquet lake (``--from-store``), to a spawned viewer, a gRPC URL, a served web viewer or an ``.rrd``.

Rerun is a best-effort side channel (DESIGN rule 11): bounded memory, JPEG thumbnails, small lossless crops at a
few Hz per target, batched series. Pixels come from ``rois`` (ROI mode, default) or, with ``--crops frames`` on the
capture host, from full ``frames``; both are received into a ring that drops the oldest (the view never pushes
back on capture) and only the target windows of the decimated frames are kept.
"""

from __future__ import annotations

import argparse
import datetime as dt
import logging
import sys
from dataclasses import replace

import numpy as np

from bridgecam.common.runtime import QOS, Message, best_effort
from bridgecam.common.svcargs import EXIT_CONFIG, add_service_arguments, load_site_or_exit, make_service
from bridgecam.schemas import messages
from bridgecam.schemas.types import TargetStatus
from bridgecam.view.crops import CropMatcher
from bridgecam.view.recorder import DEFAULT_RRD_SEGMENT_CHUNKS, ViewInputError, ViewRecorder, quality_of
from bridgecam.view.replay import ReplayError, replay_store

log = logging.getLogger("bridgecam.view")

# best effort for pixels: drop the oldest (counted in health), never back-pressure capture
_PIXELS_QOS = {s: replace(QOS[s], inbox="ring", capacity=2) for s in ("rois", "frames")}


def parse_time_ns(text: str) -> int:
    """``--from`` / ``--to``: ISO 8601 (``2026-12-15T00:00:05Z``; naive means UTC) or integer ns since the epoch."""
    t = text.strip()
    if t.lstrip("-").isdigit():
        return int(t)
    try:
        d = dt.datetime.fromisoformat(t.replace("Z", "+00:00"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an ISO 8601 time or integer ns: {text!r}") from None
    if d.tzinfo is None:
        d = d.replace(tzinfo=dt.UTC)
    return int(d.timestamp()) * 1_000_000_000 + d.microsecond * 1000


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p)
    for action in p._actions:  # the site file is not needed to replay from the store
        if action.dest == "site":
            action.nargs, action.default = "?", None
    p.add_argument(
        "--sink",
        default="rrd:data/bridgecam.rrd",
        help="spawn | rrd:PATH | grpc:rerun+http://HOST:PORT/proxy | web | serve (default rrd:data/bridgecam.rrd)",
    )
    p.add_argument("--web-port", type=int, default=None, help="port of the served web viewer (sink web)")
    p.add_argument("--grpc-port", type=int, default=None, help="port of the gRPC server (sinks web, serve)")
    p.add_argument("--memory-limit", default="256MiB", help="server memory limit of serving sinks")
    p.add_argument(
        "--rrd-segment-chunks",
        type=int,
        default=DEFAULT_RRD_SEGMENT_CHUNKS,
        help="rrd sink: go on in PATH-stem.1.rrd, .2.rrd, ... after this many chunks, which bounds the memory "
        f"rerun keeps for the file's footer (0: one file, growing memory; default {DEFAULT_RRD_SEGMENT_CHUNKS})",
    )
    p.add_argument("--open-browser", action="store_true")
    p.add_argument(
        "--crops",
        choices=("rois", "frames", "off"),
        default="rois",
        help="where per-target crops come from: capture's ROI crops (default), full frames (same host only), or none",
    )
    p.add_argument("--crop-rate-hz", type=float, default=4.0, help="crops per target and second (default 4)")
    g = p.add_argument_group("replay from the Parquet lake (no bus)")
    g.add_argument("--from-store", metavar="ROOT", default=None, help="store root to replay (docs/storage.md)")
    g.add_argument("--bridge", default=None, help="bridge to replay (every camera of it)")
    g.add_argument("--camera", action="append", default=None, help="only this camera (repeatable)")
    g.add_argument("--from", dest="t_from", type=parse_time_ns, default=None, help="start (ISO 8601 UTC or ns)")
    g.add_argument("--to", dest="t_to", type=parse_time_ns, default=None, help="end, exclusive (ISO 8601 UTC or ns)")
    g.add_argument("--batch-rows", type=int, default=8192, help="rows per batch read (bounds the memory)")


def _replay(args: argparse.Namespace) -> int:
    if not args.bridge or args.t_from is None or args.t_to is None:
        print("--from-store needs --bridge, --from and --to", file=sys.stderr)
        return EXIT_CONFIG
    try:
        report = replay_store(
            args.from_store,
            args.bridge,
            args.t_from,
            args.t_to,
            args.sink,
            cameras=args.camera,
            batch_rows=args.batch_rows,
            crop_rate_hz=args.crop_rate_hz,
            server_memory_limit=args.memory_limit,
            web_port=args.web_port,
            grpc_port=args.grpc_port,
            open_browser=args.open_browser,
            rrd_segment_chunks=args.rrd_segment_chunks,
        )
    except (ReplayError, ValueError) as exc:
        print(f"view --from-store: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    log.info(
        "replayed %s (%s): %d series rows, %d crops, %d thumbnails, %d events, rows read %s",
        args.bridge,
        ", ".join(report.cameras),
        report.series_rows,
        report.crops,
        report.thumbnails,
        report.events,
        report.rows,
    )
    return 0


def run(args: argparse.Namespace) -> int:
    if args.from_store:
        return _replay(args)
    if args.site is None:
        print("view: a site file is needed (or --from-store ROOT to replay)", file=sys.stderr)
        return EXIT_CONFIG
    site = load_site_or_exit(args.site)
    if site is None:
        return EXIT_CONFIG
    targets = [(t.id, t.role.value) for t in site.targets]
    scale = {"s": 1.0}
    rec = ViewRecorder(
        site.bridge,
        site.camera.id,
        targets,
        args.sink,
        server_memory_limit=args.memory_limit,
        web_port=args.web_port,
        grpc_port=args.grpc_port,
        open_browser=args.open_browser,
        units=[u.id for u in site.units],
        method=site.compensation.method.value,
        half_window_px=site.detect.half_window_px,
        rrd_segment_chunks=args.rrd_segment_chunks,
    )
    matcher = CropMatcher(rate_hz=args.crop_rate_hz, half_window_px=site.detect.half_window_px)
    if rec.uri:
        log.info("rerun sink %s at %s", args.sink, rec.uri)
    with make_service("view", site, args) as svc:

        def on_thumb(msg: Message) -> None:
            th = messages.thumbnail_from_batch(msg.batch)
            scale["s"] = th.scale
            rec.log_thumbnail(th.seq, th.t_capture_ns, th.jpeg, th.width, th.height, th.scale)

        def on_rois(msg: Message) -> None:
            rf = messages.roi_frame_from_batch(msg.batch)
            crops = [(c.target_id, c.x0, c.y0, c.pixels) for c in rf.crops]
            matcher.on_rois(rf.seq, rf.t_capture_ns, (rf.frame_height, rf.frame_width), crops)

        def on_frame(msg: Message) -> None:
            info = messages.frame_info(msg.batch)
            matcher.on_frame(info.seq, info.t_capture_ns, messages.image_from_frame(msg.batch))

        def on_corners(msg: Message) -> None:
            obs = messages.observations_from_table(msg.batch)
            corners = {tid: t.corners_xy_px for tid, t in obs.targets.items()}
            status = {tid: TargetStatus(t.status).name for tid, t in obs.targets.items()}
            quality = {
                tid: quality_of(t.sigma_xy_px, t.contrast_dn, t.blur_px, t.residual_dn)
                for tid, t in obs.targets.items()
            }
            drawn = {tid: c for tid, c in corners.items() if obs.targets[tid].usable}
            rec.log_corners(obs.seq, obs.t_capture_ns, drawn, status, scale["s"], quality=quality)
            for crop, xy, st in matcher.on_corners(obs.seq, corners, status):
                t = obs.targets.get(crop.target_id)
                try:
                    rec.log_crop(
                        crop, None if xy is None else np.asarray(xy), st, angles_rad=None if t is None else t.angles_rad
                    )
                except ViewInputError as exc:
                    log.warning("crop of %s at seq %d not shown: %s", crop.target_id, crop.seq, exc)

        def on_disp(msg: Message) -> None:
            rows = msg.batch.to_pylist()
            if rows:
                rec.log_displacements(int(rows[0]["seq"]), int(rows[0]["t_capture_ns"]), rows)

        def on_motion(msg: Message) -> None:
            rows = msg.batch.to_pylist()
            if rows:
                rec.log_motion(int(rows[0]["seq"]), int(rows[0]["t_capture_ns"]), rows)

        def on_event(msg: Message) -> None:
            for e in messages.events_from_table(msg.batch):
                rec.log_event(e.t_ns, e.kind, e.severity, e.subject, e.message, seq=e.seq if e.seq >= 0 else None)

        svc.subscribe("thumbnails", on_thumb, qos=best_effort("thumbnails"))
        if args.crops == "rois":
            svc.subscribe("rois", on_rois, qos=_PIXELS_QOS["rois"])
        elif args.crops == "frames":
            svc.subscribe("frames", on_frame, qos=_PIXELS_QOS["frames"])
        svc.subscribe("corners", on_corners, qos=best_effort("corners"))
        svc.subscribe("displacements", on_disp, qos=best_effort("displacements"))
        svc.subscribe("motion", on_motion, qos=best_effort("motion"))
        svc.subscribe("events", on_event, qos=best_effort("events"))
        svc.add_health(
            lambda: {
                "rows_sent": rec.rows_sent,
                "crops_logged": rec.crops_logged,
                "chunks": rec.chunks_total,
                "rrd_segments": len(rec.segments),
                "crops_pending": matcher.pending.pending,
            }
        )
        svc.on_stop(rec.close)
        return svc.run()
