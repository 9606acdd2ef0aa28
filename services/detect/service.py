"""detect service: full frames or ROI frames in, corner observations and ROI requests out.

The numbers come from :class:`bridgecam.detect.tracker.Tracker`, the same core ``bridgecam process``
runs. A frame of the wrong size or dtype is rejected (counted, logged, an event); it never stops the service.

One process serves one camera (one site file) or many (``bridgecam detect a.toml b.toml ...`` or ``--sites DIR``:
a central detect for the regions of many cameras): each camera has its own tracker, publishers, token, health
record and events on its own keys, its own watch of its capture; one session and one worker take the cameras'
frames in turn.
"""

from __future__ import annotations

import argparse
import logging
import time

import zenoh

from bridgecam.common.runtime import Message, Service
from bridgecam.common.svcargs import EXIT_CONFIG, add_service_arguments, load_sites_or_exit, make_service
from bridgecam.detect.frameview import FrameError, FullFrame, RoiFrame
from bridgecam.detect.tracker import Tracker, TrackerSettings
from bridgecam.detect.xcorner import warm_up
from bridgecam.schemas import messages
from bridgecam.schemas.codec import MessageError, decode, encode
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.site import SiteConfig

FETCH_QUIET_S = 30.0  # after a fetch without any answer, none for this long

log = logging.getLogger("bridgecam.detect")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p, multi=True)
    p.add_argument(
        "--fetch-timeout-s",
        type=float,
        default=2.0,
        help="ROI mode: how long to wait for capture to answer a fetch of more pixels of a frame (0: never fetch)",
    )


def run(args: argparse.Namespace) -> int:
    sites = load_sites_or_exit(args)
    if sites is None:
        return EXIT_CONFIG
    # readiness means able to keep up: compile the fit kernels before the liveliness token says "ready", so that
    # capture (which waits for that token) sends no frame while the compiler runs
    t0 = time.monotonic()
    warm_up()
    log.info("fit kernels ready in %.1f s", time.monotonic() - t0)
    with make_service("detect", sites, args) as svc:
        for site in sites:
            _serve_camera(svc, site, args)
        if len(sites) > 1:
            log.info("detect: serving %d cameras", len(sites))
        return svc.run()


def _serve_camera(svc: Service, site: SiteConfig, args: argparse.Namespace) -> None:
    """One camera's tracker, publishers and subscriptions on the service."""
    tracker = Tracker(TrackerSettings.from_site(site))
    bridge, camera = site.bridge, site.camera.id
    keys = Keys(bridge, camera)
    shape_hw = (site.camera.height_px, site.camera.width_px)
    corners_pub = svc.publisher("corners", keys=keys)
    requests_pub = svc.publisher("roi_requests", keys=keys)
    last_state: dict[str, str] = {}
    newest = [-1]  # the highest frame number measured

    def send_requests(seq: int) -> None:
        reqs = [messages.RoiRequest(seq + 1, tid, x0, y0, w, h) for (tid, x0, y0, w, h) in tracker.rois()]
        if reqs:
            requests_pub.put(messages.roi_request_batch(reqs))

    def handle(view: FullFrame | RoiFrame, seq: int, t_capture_ns: int, stream: str) -> None:
        # Each frame number is measured once. A camera's numbers only rise (capture's --state-dir keeps
        # them rising across its restarts), so a frame at or below the newest one measured is a copy: a
        # restarted capture whose file or synthetic source replays from its start (new stamps, new capture
        # times, so neither the stamp's sequence nor the store would know it). Counted as a duplicate.
        if seq <= newest[0]:
            stats = svc.camera(keys).stats
            c = stats.stream(stream)
            with stats.lock:
                c.duplicates += 1
            log.debug("frame %d: at or below frame %d, already measured: a copy, dropped", seq, newest[0])
            send_requests(newest[0])  # a replaying capture still learns where the regions are
            return
        newest[0] = seq
        obs = tracker.process(view, seq, t_capture_ns)
        corners_pub.put(messages.corners_table(obs, bridge, camera))
        send_requests(seq)
        state = tracker.state()
        for tid, st in state.items():
            if last_state.get(tid) != st:
                log.info("target %s: %s (frame %d)", tid, st, seq)
        last_state.update(state)

    def on_frame(msg: Message) -> None:
        info = messages.frame_info(msg.batch)
        if (info.height, info.width) != shape_hw:
            raise MessageError(
                "bad_content",
                f"frame {info.seq} is {info.width}x{info.height}, the site's camera is {shape_hw[1]}x{shape_hw[0]}",
            )
        try:
            view = FullFrame(messages.image_from_frame(msg.batch))
        except FrameError as exc:  # wrong dtype or channels: a rejected message, counted, not a crash
            raise MessageError("bad_content", f"frame {info.seq}: {exc}") from None
        handle(view, info.seq, info.t_capture_ns, "frames")

    capture_seen = svc.watch_service("capture", keys=keys)
    quiet_until = [0.0]  # no fetch before this (monotonic s): the last one got no answer at all

    def fetch(seq: int, region: tuple[int, int, int, int]) -> list[tuple[int, int, object]] | None:
        """More pixels of frame ``seq`` from capture's ``roi_fetch`` queryable (None: not held, no answer).
        Not asked while no capture is alive (a backlog replayed after capture finished, or a cut link), nor
        for FETCH_QUIET_S after a query that got no answer at all: each would wait its whole timeout, and a
        backlog of frames whose targets left their regions would be replayed at one frame per timeout."""
        if not capture_seen.alive or time.monotonic() < quiet_until[0]:
            return None
        answered = False
        payload = encode(messages.roi_request_batch([messages.RoiRequest(seq, "fetch", *region)]))
        try:
            for reply in svc.session.get(keys.roi_fetch, payload=payload, timeout=args.fetch_timeout_s):
                if reply.ok is None:
                    why = reply.err.payload.to_string()
                    if why == "Timeout":  # zenoh's own error reply when nobody answered in time
                        break
                    answered = True
                    log.info("frame %d: capture cannot fetch %s: %s", seq, region, why)
                    return None
                answered = True
                rf = messages.roi_frame_from_batch(decode(reply.ok.payload.to_bytes(), "roi_frame").batch)
                if rf.seq != seq:
                    return None
                log.info("frame %d: fetched %s from capture (a target left its regions)", seq, region)
                return [(c.x0, c.y0, c.pixels) for c in rf.crops]
        except (MessageError, zenoh.ZError) as exc:
            log.warning("frame %d: roi_fetch failed: %s", seq, exc)
        if not answered:
            quiet_until[0] = time.monotonic() + FETCH_QUIET_S
            log.warning("frame %d: capture did not answer a fetch; none for %.0f s", seq, FETCH_QUIET_S)
        return None

    def on_rois(msg: Message) -> None:
        rf = messages.roi_frame_from_batch(msg.batch)
        if (rf.frame_height, rf.frame_width) != shape_hw:
            raise MessageError(
                "bad_content",
                f"ROI frame {rf.seq} is from a {rf.frame_width}x{rf.frame_height} frame, the site's camera is "
                f"{shape_hw[1]}x{shape_hw[0]}",
            )
        try:
            view = RoiFrame(
                [(c.x0, c.y0, c.pixels) for c in rf.crops],
                shape_hw,
                fetch=(lambda region: fetch(rf.seq, region)) if args.fetch_timeout_s > 0 else None,
            )
        except FrameError as exc:  # a crop outside the frame
            raise MessageError("bad_content", f"ROI frame {rf.seq}: {exc}") from None
        handle(view, rf.seq, rf.t_capture_ns, "rois")

    svc.subscribe("frames", on_frame, keys=keys)
    svc.subscribe("rois", on_rois, keys=keys)
