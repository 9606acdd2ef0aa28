"""capture service: reads the site's source, publishes full frames or regions of interest, and thumbnails.

Full frames (``…/frames``) suit a capture and a detect on one host (shared memory); in region-of-interest mode
(``--roi``) only the crops around the targets cross the network (``…/rois``), following detect's requests
(``…/roi_requests``). A thumbnail of the whole frame goes to ``…/thumbnails`` about once a second for the view.
An unreadable frame is counted and published as a ``bad_frame`` event, never silently skipped.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

import zenoh

from bridgecam.capture.producer import CaptureSettings, Producer, Region, requests_by_target, thumbnail_jpeg
from bridgecam.common.runtime import EXIT_ERROR, Message, Service, zenoh_encoding
from bridgecam.common.svcargs import EXIT_CONFIG, add_service_arguments, load_site_or_exit, make_service
from bridgecam.schemas import messages
from bridgecam.schemas.codec import MessageError, decode, encode
from bridgecam.schemas.messages import RoiCrop

log = logging.getLogger("bridgecam.capture")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p)
    p.add_argument("--roi", action="store_true", help="publish only regions of interest that follow the targets")
    p.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--pace", choices=["realtime", "fast"], default=None, help="override the site's source pace")
    p.add_argument("--thumbnail-hz", type=float, default=1.0, help="thumbnail rate (0: none)")
    p.add_argument("--thumbnail-width", type=int, default=640, help="thumbnail width in px")
    p.add_argument(
        "--wait-detect-s",
        type=float,
        default=None,
        help="wait at most this long for a detect service to appear (default: as long as it takes)",
    )
    p.add_argument(
        "--hold-frames",
        type=int,
        default=16,
        help="ROI mode: the last frames kept for detect to fetch more of (a target that jumped); 0: none",
    )
    p.add_argument("--source-id", default=None, help="source id stamped on frames (default the camera id)")


def run(args: argparse.Namespace) -> int:
    site = load_site_or_exit(args.site)
    if site is None:
        return EXIT_CONFIG
    try:
        producer = Producer(
            CaptureSettings.from_site(site), n_frames=args.frames, roi=args.roi, hold_frames=args.hold_frames
        )
    except Exception as exc:  # SourceError, unknown scenario: a clear message, no traceback
        print(f"error: cannot open the source: {exc}", file=sys.stderr, flush=True)
        return EXIT_CONFIG
    pace = args.pace or site.source.pace
    period_s = 1.0 / site.camera.fps
    source_id = args.source_id or site.camera.id
    shape_hw = producer.shape_hw
    requested: dict[str, list[Region]] = {}  # target id -> its regions (one per corner window, or a search region)

    with make_service("capture", site, args) as svc:
        frames_pub = svc.publisher("frames")
        rois_pub = svc.publisher("rois")
        thumbs_pub = svc.publisher("thumbnails")

        def on_roi_requests(msg: Message) -> None:
            requested.update(requests_by_target(messages.roi_requests_from(msg.batch)))

        svc.subscribe("roi_requests", on_roi_requests)
        if args.roi and args.hold_frames > 0:
            _serve_fetch(svc, producer, source_id, shape_hw)
        # readiness, not a deadline (DESIGN.md rule 14): detect's liveliness token, then its subscription
        if svc.wait_for_service("detect", args.wait_detect_s):
            (rois_pub if args.roi else frames_pub).wait_matching(timeout_s=args.wait_detect_s)
        else:
            log.warning("no detect service appeared within %s s; publishing anyway", args.wait_detect_s)

        state = {"t_next": time.monotonic(), "t_thumb": -1e18, "n": 0}

        def loop() -> bool:
            if pace == "realtime":
                delay = state["t_next"] - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                state["t_next"] = max(state["t_next"] + period_s, time.monotonic() - period_s)
            cap = producer.next([r for regs in list(requested.values()) for r in regs] if args.roi else None)
            if cap is None:
                svc.event(
                    "source_finished",
                    source_id,
                    f"{producer.frames} frames published, {producer.bad} unreadable",
                    seq=producer.frames + producer.bad - 1,
                )
                log.info("source finished: %d frames, %d unreadable", producer.frames, producer.bad)
                return False
            if cap.bad is not None:
                svc.event("bad_frame", source_id, cap.bad, severity="warning", seq=cap.seq)
                return True
            if cap.image is not None:
                frames_pub.put(messages.frame_batch(cap.image, cap.seq, cap.t_capture_ns, source_id))
            elif cap.crops:
                crops = [RoiCrop(c.target_id, c.x0, c.y0, c.pixels) for c in cap.crops]
                rois_pub.put(messages.roi_batch(crops, cap.seq, cap.t_capture_ns, source_id, shape_hw[1], shape_hw[0]))
            if args.thumbnail_hz > 0 and cap.t_capture_ns - state["t_thumb"] >= 1e9 / args.thumbnail_hz:
                state["t_thumb"] = cap.t_capture_ns
                bg = int(producer.scene.background_dn) if producer.scene is not None else 0
                jpeg, scale = thumbnail_jpeg(cap, shape_hw, args.thumbnail_width, background_dn=bg)
                thumbs_pub.put(
                    messages.thumbnail_batch(
                        jpeg, cap.seq, cap.t_capture_ns, source_id, shape_hw[1], shape_hw[0], scale
                    )
                )
            state["n"] += 1
            return True

        try:
            return svc.run(loop)
        except Exception:
            log.exception("capture failed")
            return EXIT_ERROR


def _serve_fetch(svc: Service, producer: Producer, source_id: str, shape_hw: tuple[int, int]) -> None:
    """Capture's ``roi_fetch`` queryable, answered on its own thread: the query's payload is a ``roi_request``
    batch for one held frame; the reply its ``roi_frame``, or an error once the frame is no longer held."""
    q = svc.session.declare_queryable(svc.keys.roi_fetch, zenoh.handlers.FifoChannel(8))

    def serve() -> None:
        while True:
            try:
                query = q.recv()
            except Exception:
                return
            try:
                if query.payload is None:
                    raise MessageError("bad_content", "roi_fetch needs a roi_request batch as payload")
                reqs = messages.roi_requests_from(decode(query.payload.to_bytes(), expected="roi_request").batch)
                seqs = {r.seq_from for r in reqs}
                if len(seqs) != 1:
                    raise MessageError("bad_content", f"roi_fetch asks for one frame, got {sorted(seqs)}")
                seq = seqs.pop()
                crops = producer.fetch(seq, [(r.x0, r.y0, r.w, r.h) for r in reqs])
                if crops is None:
                    query.reply_err(f"frame {seq} is no longer held")
                    continue
                t_ns = 0  # the fetch answers pixels; the frame's time came with its regions
                batch = messages.roi_batch(crops, seq, t_ns, source_id, shape_hw[1], shape_hw[0])
                query.reply(svc.keys.roi_fetch, encode(batch), encoding=zenoh_encoding("roi_frame"))
                log.debug("roi_fetch: %d regions of frame %d", len(crops), seq)
            except Exception as exc:
                log.warning("roi_fetch %s refused: %s", query.selector, exc)
                try:
                    query.reply_err(f"{type(exc).__name__}: {exc}")
                except Exception:
                    pass
            finally:
                query.drop()

    threading.Thread(target=serve, name="roi_fetch", daemon=True).start()
