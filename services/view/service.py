"""view service: the live rerun view — thumbnails with corner overlays, raw and corrected series, camera motion,
events — to a spawned viewer, a gRPC URL, a served web viewer or an ``.rrd`` file (``--sink``).

Rerun is a best-effort side channel (DESIGN rule 11): bounded memory, JPEG thumbnails, batched series.
"""

from __future__ import annotations

import argparse
import logging

from bridgecam.common.runtime import Message, best_effort
from bridgecam.common.svcargs import EXIT_CONFIG, add_service_arguments, load_site_or_exit, make_service
from bridgecam.schemas import messages
from bridgecam.schemas.types import TargetStatus
from bridgecam.view.recorder import ViewRecorder

log = logging.getLogger("bridgecam.view")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p)
    p.add_argument(
        "--sink",
        default="rrd:data/bridgecam.rrd",
        help="spawn | rrd:PATH | grpc:rerun+http://HOST:PORT/proxy | web | serve (default rrd:data/bridgecam.rrd)",
    )
    p.add_argument("--web-port", type=int, default=None, help="port of the served web viewer (sink web)")
    p.add_argument("--grpc-port", type=int, default=None, help="port of the gRPC server (sinks web, serve)")
    p.add_argument("--memory-limit", default="256MiB", help="server memory limit of serving sinks")
    p.add_argument("--open-browser", action="store_true")


def run(args: argparse.Namespace) -> int:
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
    )
    if rec.uri:
        log.info("rerun sink %s at %s", args.sink, rec.uri)
    with make_service("view", site, args) as svc:

        def on_thumb(msg: Message) -> None:
            th = messages.thumbnail_from_batch(msg.batch)
            scale["s"] = th.scale
            rec.log_thumbnail(th.seq, th.t_capture_ns, th.jpeg, th.width, th.height, th.scale)

        def on_corners(msg: Message) -> None:
            obs = messages.observations_from_table(msg.batch)
            corners = {tid: t.corners_xy_px for tid, t in obs.targets.items() if t.usable}
            status = {tid: TargetStatus(t.status).name for tid, t in obs.targets.items()}
            rec.log_corners(obs.seq, obs.t_capture_ns, corners, status, scale["s"])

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
        svc.subscribe("corners", on_corners, qos=best_effort("corners"))
        svc.subscribe("displacements", on_disp, qos=best_effort("displacements"))
        svc.subscribe("motion", on_motion, qos=best_effort("motion"))
        svc.subscribe("events", on_event, qos=best_effort("events"))
        svc.on_stop(rec.close)
        return svc.run()
