"""capture service: reads the site's source, publishes full frames or regions of interest, and thumbnails.

Full frames (``…/frames``) suit a capture and a detect on one host (shared memory); in region-of-interest mode
(``--roi``) only the crops around the targets cross the network (``…/rois``), following detect's requests
(``…/roi_requests``). A thumbnail of the whole frame goes to ``…/thumbnails`` about once a second for the view.
An unreadable frame is counted and published as a ``bad_frame`` event, never silently skipped.

With ``--spool-dir`` (the pier's setting) the frame messages go through an on-disk spool
(:mod:`bridgecam.capture.spool`, :mod:`bridgecam.capture.outbox`): while no subscriber of them is reachable (the
pier–central link is cut, or detect is down) they are kept on disk, bounded, and sent in order when the
subscribers are back, the last seconds sent before the cut was noticed included. A source that can wait (a
synthetic, folder or video source paced ``fast``) waits instead of filling the spool.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from typing import Any

import zenoh

from bridgecam.capture.outbox import Outbox, SpoolEvent
from bridgecam.capture.producer import CaptureSettings, Producer, Region, requests_by_target, thumbnail_jpeg
from bridgecam.capture.seqstate import SeqReserve, SeqStateError, seq_state_path
from bridgecam.capture.spool import DEFAULT_MAX_BYTES, DEFAULT_SEGMENT_BYTES, DEFAULT_TAIL_S, Spool, SpoolRecord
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
    p.add_argument(
        "--state-dir",
        default="data/capture",
        help="a live camera's frame numbering, seq-<bridge>-<camera>.json, so that a restart never reuses a number "
        "(default data/capture)",
    )
    p.add_argument(
        "--spool-dir",
        default=None,
        help="send frame messages through an on-disk spool here, so a cut link to detect loses nothing (default: none)",
    )
    p.add_argument(
        "--spool-max-bytes",
        type=int,
        default=DEFAULT_MAX_BYTES,
        help=f"bound of the spool on disk; when full its oldest segment is dropped, counted (default {DEFAULT_MAX_BYTES})",
    )
    p.add_argument(
        "--spool-segment-bytes", type=int, default=DEFAULT_SEGMENT_BYTES, help="size of one spool segment file"
    )
    p.add_argument(
        "--spool-window",
        type=int,
        default=32,
        help="spool: send at most this many frames ahead of the last one detect reported processed",
    )
    p.add_argument(
        "--spool-stall-s",
        type=float,
        default=10.0,
        help="spool: no limit (and no wait at the end) once detect has reported no progress for this long",
    )
    p.add_argument(
        "--spool-resend-s",
        type=float,
        default=4.0,
        help="spool: send again what went after the last frame detect reported processed, once it has reported "
        "no progress for this long (a return of the link can be known here before detect's subscription is)",
    )
    p.add_argument(
        "--spool-tail-s",
        type=float,
        default=DEFAULT_TAIL_S,
        help="after a cut is noticed, what was sent in the last this many seconds is sent again (default %(default)s)",
    )


def run(args: argparse.Namespace) -> int:
    site = load_site_or_exit(args.site)
    if site is None:
        return EXIT_CONFIG
    seqs: SeqReserve | None = None
    if site.source.kind == "camera":  # the other sources number their frames by position, the same in every run
        try:
            seqs = SeqReserve(seq_state_path(args.state_dir, site.bridge, site.camera.id))
        except SeqStateError as exc:
            print(f"error: {exc}", file=sys.stderr, flush=True)
            return EXIT_CONFIG
    try:
        producer = Producer(
            CaptureSettings.from_site(site),
            n_frames=args.frames,
            roi=args.roi,
            hold_frames=args.hold_frames,
            next_seq=seqs.next_seq if seqs is not None else None,
        )
    except Exception as exc:  # SourceError, unknown scenario: a clear message, no traceback
        print(f"error: cannot open the source: {exc}", file=sys.stderr, flush=True)
        return EXIT_CONFIG
    pace = args.pace or site.source.pace
    period_s = 1.0 / site.camera.fps
    source_id = args.source_id or site.camera.id
    shape_hw = producer.shape_hw
    requested: dict[str, list[Region]] = {}  # target id -> its regions (one per corner window, or a search region)

    spool: Spool | None = None
    if args.spool_dir:  # before the session: a bad setting is an error at once, not after the router answers
        try:
            spool = Spool(args.spool_dir, args.spool_max_bytes, args.spool_segment_bytes, tail_s=args.spool_tail_s)
        except (ValueError, OSError) as exc:  # bad bounds, a directory that cannot be written
            print(f"error: cannot open the spool {args.spool_dir}: {exc}", file=sys.stderr, flush=True)
            return EXIT_CONFIG
    threads: list[threading.Thread] = []
    try:
        return _run(args, site, producer, pace, period_s, source_id, shape_hw, requested, threads, spool)
    finally:
        # the session is closed by now, which ends the fetch thread's recv(): let it finish before the interpreter
        # does (a daemon thread leaving zenoh's code during finalisation aborts the process, exit -6)
        for t in threads:
            t.join(timeout=5.0)


def _run(
    args: argparse.Namespace,
    site: Any,
    producer: Producer,
    pace: str,
    period_s: float,
    source_id: str,
    shape_hw: tuple[int, int],
    requested: dict[str, list[Region]],
    threads: list[threading.Thread],
    spool: Spool | None,
) -> int:
    with make_service("capture", site, args) as svc:
        frames_pub = svc.publisher("frames")
        rois_pub = svc.publisher("rois")
        thumbs_pub = svc.publisher("thumbnails")

        progress = {"acked": -1, "t": time.monotonic()}  # detect's progress: the last frame it processed

        def on_roi_requests(msg: Message) -> None:
            reqs = messages.roi_requests_from(msg.batch)
            requested.update(requests_by_target(reqs))
            done = max((r.seq_from - 1 for r in reqs), default=-1)
            if done > progress["acked"]:
                progress["acked"], progress["t"] = done, time.monotonic()

        def stalled() -> bool:
            """detect has reported no progress for ``--spool-stall-s``, counted from the link's return when it
            came back since (a long cut is not a stall; nor is the moment of the return, before the outbox has
            noticed it)."""
            if outbox is not None and not outbox.linked:
                return False
            since = max(progress["t"], outbox.t_back if outbox is not None and outbox.t_back else 0.0)
            return time.monotonic() - since > args.spool_stall_s

        data_pub = rois_pub if args.roi else frames_pub
        outbox: Outbox | None = None
        if spool is not None:

            def send(rec: SpoolRecord) -> bool:
                return data_pub.put_encoded(rec.payload, rec.attachment)

            def on_spool_event(ev: SpoolEvent) -> None:
                (log.warning if ev.severity == "warning" else log.info)("%s", ev.message)
                svc.event(ev.kind, source_id, ev.message[:1000], severity=ev.severity, seq=ev.seq)

            outbox = Outbox(spool, send, on_spool_event, resend_s=args.spool_resend_s)
            svc.add_health(outbox.counters)
            svc.on_stop(spool.close)
        can_wait = producer.scene is not None or site.source.kind in ("folder", "video")

        # The consumers are reachable when detect is (its token) and the data has a subscriber. The subscriber
        # alone is not enough: the view subscribes to the same regions, and frames sent live while detect is
        # down (killed, restarting) would reach only the view; with detect gone they stay in the spool.
        detect_seen = svc.watch_service("detect")

        def reachable() -> bool:
            return data_pub.matching and detect_seen.alive

        def pump(until: float | None = None) -> None:
            """Send from the spool. Flow control: at most ``--spool-window`` frames ahead of what detect reported
            processed (its ``roi_requests`` name the next frame), so a replayed backlog waits on disk, not in
            the network's buffers, and what went after it is sent again after ``--spool-resend-s`` without
            progress; no limit (and no resend) while detect reports nothing (no target tracked) for a while
            after the link was last seen back."""
            assert outbox is not None
            linked = reachable()
            acked = None if stalled() else progress["acked"]
            window = None if acked is None else acked + args.spool_window
            outbox.pump(linked, until=until, max_seq=window, acked=acked)

        svc.subscribe("roi_requests", on_roi_requests)
        if args.roi and args.hold_frames > 0:
            threads.append(_serve_fetch(svc, producer, source_id, shape_hw))
        # readiness, not a deadline (DESIGN.md rule 14): detect's liveliness token, then its subscription
        if svc.wait_for_service("detect", args.wait_detect_s):
            (rois_pub if args.roi else frames_pub).wait_matching(timeout_s=args.wait_detect_s)
        else:
            log.warning("no detect service appeared within %s s; publishing anyway", args.wait_detect_s)

        state = {"t_next": time.monotonic(), "t_thumb": -1e18, "n": 0, "done": False}

        def publish(stream: str, batch: Any, seq: int) -> None:  # a frame or roi_frame batch
            if outbox is None:
                data_pub.put(batch)
                return
            payload = encode(batch)
            outbox.put(SpoolRecord(stream, data_pub.stamp().to_bytes(), payload, seq))
            pump(until=state["t_next"] if pace == "realtime" else None)

        def loop() -> bool:
            if outbox is not None:
                if state["done"] or (pace == "fast" and can_wait and not reachable()):
                    # the source finished with a backlog left (sent, then processed by detect), or it can wait
                    # for the consumers to come back
                    pump()
                    if state["done"] and outbox.spool.pending == 0:
                        last = producer.frames + producer.bad - 1
                        if progress["acked"] >= last or stalled():
                            return False
                    time.sleep(0.02)
                    return True
            if pace == "realtime":
                delay = state["t_next"] - time.monotonic()
                if delay > 0 and outbox is not None:
                    # a backlog uses the time between frames
                    pump(until=state["t_next"])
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
                if outbox is not None:
                    state["done"] = True  # send the backlog, and see it processed, before stopping
                    return True
                return False
            if cap.bad is not None:
                svc.event("bad_frame", source_id, cap.bad, severity="warning", seq=cap.seq)
                return True
            if cap.image is not None:
                publish("frames", messages.frame_batch(cap.image, cap.seq, cap.t_capture_ns, source_id), cap.seq)
            elif cap.crops:
                crops = [RoiCrop(c.target_id, c.x0, c.y0, c.pixels) for c in cap.crops]
                roi = messages.roi_batch(crops, cap.seq, cap.t_capture_ns, source_id, shape_hw[1], shape_hw[0])
                publish("rois", roi, cap.seq)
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


def _serve_fetch(svc: Service, producer: Producer, source_id: str, shape_hw: tuple[int, int]) -> threading.Thread:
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

    thread = threading.Thread(target=serve, name="roi_fetch", daemon=True)
    thread.start()
    return thread
