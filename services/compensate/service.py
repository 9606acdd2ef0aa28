"""compensate service: corner observations in; displacements, camera motion and events out.

The numbers come from :class:`bridgecam.compensate.compensator.Compensator`, the same core
``bridgecam process`` runs; threshold alarms from :mod:`bridgecam.compensate.alarms`.

Datum (DESIGN.md rule 15, :mod:`bridgecam.compensate.datumstate`): loaded at start from
``<state-dir>/datum-<bridge>-<camera>.json``; a new one is written there before its ``datum_set`` event is
published; it changes only when ``bridgecam rebaseline`` asks, by a query on
``bridgecam/<bridge>/<camera>/compensate/rebaseline`` (:func:`rebaseline_key`).
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections import deque
from typing import Any

import zenoh

from bridgecam.common.identity import check_identity
from bridgecam.common.runtime import Message, Service
from bridgecam.common.svcargs import EXIT_CONFIG, add_service_arguments, load_site_or_exit, make_service
from bridgecam.compensate.alarms import AlarmState
from bridgecam.compensate.compensator import Compensator, CompensatorSettings
from bridgecam.compensate.datum import DatumError
from bridgecam.compensate.datumstate import SEVERITY as DATUM_SEVERITY
from bridgecam.compensate.datumstate import DatumState, start_compensator, state_path
from bridgecam.compensate.posekernel import warm_up
from bridgecam.compensate.resume import ProgressFile, Resume, progress_path, recover, store_fetch
from bridgecam.schemas import messages
from bridgecam.schemas.keys import Keys

log = logging.getLogger("bridgecam.compensate")

_SEVERITY = {
    "degenerate_unit": "error",
    "target_lost": "warning",
    "target_doubtful": "warning",
    "reference_missing": "warning",
    "reference_disagrees": "warning",
    "tilt_mismatch": "warning",
    "haze": "warning",
    "resume_gap": "warning",
    **DATUM_SEVERITY,
}


def rebaseline_key(keys: Keys) -> str:
    """The key compensate answers re-baseline queries on."""
    return f"{keys.base}/compensate/rebaseline"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p)
    p.add_argument(
        "--state-dir",
        default="data/compensate",
        help="folder of the state files datum-<bridge>-<camera>.json and progress-<bridge>-<camera>.json "
        "(default data/compensate)",
    )
    p.add_argument(
        "--resume-wait-s",
        type=float,
        default=60.0,
        help="after a restart, how long to ask the store for frames the producer's cache no longer holds (default 60)",
    )


class _Rebaseliner:
    """Re-baseline queries: received on their own thread, answered on the service's worker."""

    def __init__(self, svc: Service, comp: Compensator) -> None:
        self.svc = svc
        self.comp = comp
        self._queries: deque[Any] = deque(maxlen=64)
        self._q = svc.session.declare_queryable(rebaseline_key(svc.keys), zenoh.handlers.FifoChannel(16))
        threading.Thread(target=self._receive, name="rebaseline", daemon=True).start()
        svc.every(0.1, self.answer, "rebaseline")

    def _receive(self) -> None:
        while True:
            try:
                query = self._q.recv()
            except Exception:
                return
            self._queries.append(query)

    def answer(self) -> None:
        while self._queries:
            query = self._queries.popleft()
            try:
                params = dict(p.split("=", 1) for p in str(query.parameters).split(";") if "=" in p)
                units = [u for u in params.get("unit", "").split(",") if u] or None
                by = params.get("by", "") or "?"
                try:
                    asked = self.comp.rebaseline(units)
                except DatumError as exc:
                    log.warning("rebaseline asked by %s refused: %s", by, exc)
                    query.reply_err(json.dumps({"error": str(exc)}))
                    continue
                frames = self.comp.settings.datum_frames
                text = (
                    f"re-baseline of unit(s) {', '.join(asked)} asked by {by}: the new datum is the mean of the next "
                    f"{frames} frame(s) with every target OK; records stay on the old datum until then"
                )
                log.warning("%s", text)
                for u in asked:
                    self.svc.event("rebaseline_requested", u, text, severity="info")
                answer = {"units": asked, "datum_frames": frames, "by": by, "instance": self.svc.instance}
                query.reply(rebaseline_key(self.svc.keys), json.dumps(answer))
            except Exception as exc:
                log.warning("rebaseline query failed: %s", exc)
                try:
                    query.reply_err(f"{type(exc).__name__}: {exc}")
                except Exception:
                    pass
            finally:
                query.drop()


def run(args: argparse.Namespace) -> int:
    site = load_site_or_exit(args.site)
    if site is None:
        return EXIT_CONFIG
    bridge, camera = site.bridge, site.camera.id
    # readiness means able to keep up: load (or, without numba's cache, compile) the full-pose kernels before the
    # liveliness token says "ready", so that no frame waits on the compiler
    t0 = time.monotonic()
    warm_up()
    log.info("pose kernels ready in %.1f s", time.monotonic() - t0)
    path = state_path(args.state_dir, bridge, camera)
    comp, plan, start_events = start_compensator(CompensatorSettings.from_site(site), path)
    state = DatumState(comp, path, plan)
    alarms = AlarmState(list(site.alarms))
    with make_service("compensate", site, args) as svc:
        disp_pub = svc.publisher("displacements")
        motion_pub = svc.publisher("motion")
        for kind, subject, text in start_events:
            svc.event(kind, subject, text, severity=_SEVERITY.get(kind, "info"))

        progress = ProgressFile(progress_path(args.state_dir, bridge, camera))
        last, problem = progress.load()
        if problem:
            log.warning("%s", problem)
            svc.event("resume_gap", camera, problem, severity="warning")
        resume = Resume(last)
        counts = {"resumed_from_store": 0, "resume_gaps": 0}

        def handle(batch: Any) -> None:
            obs = messages.observations_from_table(batch)
            res = comp.process(obs)
            events = res.events + state.after(res.events)  # the file first: an event never gets ahead of it
            if res.displacements:
                disp_pub.put(messages.displacements_table(res.displacements, bridge, camera))
            if res.motion:
                motion_pub.put(messages.motion_table(res.motion, bridge, camera))
            for kind, subject, text in events:
                svc.event(kind, subject, text, severity=_SEVERITY.get(kind, "info"), seq=res.seq, t_ns=res.t_capture_ns)
            for d in res.displacements:
                if d.method != comp.primary:
                    continue
                for a in alarms.update(d):  # alarm transitions with their alarm fields (events v2)
                    svc.publish_event(a.event(seq=res.seq, t_ns=res.t_capture_ns))
            progress.handled(res.seq, res.t_capture_ns)

        def catch_up(seq: int, t_ns: int) -> None:
            """The frames between the predecessor's last and this first new one, from the store (resume.py)."""
            gap = resume.first(seq, t_ns)
            if gap is None:
                return
            log.info(
                "resume: frames %d..%d are no longer in detect's cache; asking the store", gap.seq_from, gap.seq_to
            )
            with zenoh.open(svc.conf) as side:  # not the session the corners arrive on (resume.store_fetch)
                frames, problem = recover(gap, store_fetch(side, svc.keys.query), args.resume_wait_s)
            for b in frames:
                handle(b)
            counts["resumed_from_store"] += len(frames)
            log.info("resume: %d frame(s) of %d..%d handled from the store", len(frames), gap.seq_from, gap.seq_to)
            if problem:
                counts["resume_gaps"] += 1
                log.warning("resume: %s", problem)
                svc.event("resume_gap", camera, problem, severity="warning", seq=gap.seq_from)

        def on_corners(msg: Message) -> None:
            check_identity(msg.key, msg.batch, msg.stamp.source if msg.stamp else None)  # bridge/camera = the key's
            if resume.pending and msg.batch.num_rows:
                catch_up(int(msg.batch.column("seq")[0].as_py()), int(msg.batch.column("t_capture_ns")[0].as_py()))
            handle(msg.batch)

        svc.every(0.5, progress.tick, "progress")
        svc.on_stop(progress.close)
        svc.add_health(lambda: dict(counts))
        _Rebaseliner(svc, comp)
        svc.subscribe("corners", on_corners)
        return svc.run()
