"""compensate service: corner observations in; displacements, camera motion and events out.

The numbers come from :class:`bridgecam.compensate.compensator.Compensator`, the same core
``bridgecam process`` runs; threshold alarms from :mod:`bridgecam.compensate.alarms`.

One process serves one camera (one site file) or many (``bridgecam compensate a.toml b.toml ...`` or
``--sites DIR``: the central side of many bridges whose detect runs at the piers). Each camera keeps all of its
own state, as if it had a process of its own: its Compensator, datum file, progress file and resume, alarms,
re-baseline queryable, liveliness token, health record and events on its own keys; they share the session and the
worker thread, which takes the cameras' corners in turn (:meth:`bridgecam.common.service.Service._handle_pending`).

Datum (DESIGN.md rule 15, :mod:`bridgecam.compensate.datumstate`): loaded at start from
``<state-dir>/datum-<bridge>-<camera>.json``; a new one is written there before its ``datum_set`` event is
published; it changes only when ``bridgecam rebaseline`` asks, by a query on
``bridgecam/<bridge>/<camera>/compensate/rebaseline`` (:func:`rebaseline_key`).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections import deque
from typing import Any

import zenoh

from bridgecam.common.identity import check_identity
from bridgecam.common.runtime import Message, Service
from bridgecam.common.svcargs import EXIT_CONFIG, add_service_arguments, load_sites_or_exit, make_service
from bridgecam.compensate.alarms import AlarmState
from bridgecam.compensate.compensator import Compensator, CompensatorSettings
from bridgecam.compensate.datum import DatumError
from bridgecam.compensate.datumstate import SEVERITY as DATUM_SEVERITY
from bridgecam.compensate.datumstate import DatumState, start_compensator, state_path
from bridgecam.compensate.posekernel import warm_up
from bridgecam.compensate.resume import ProgressFile, Resume, progress_path, recover, store_fetch
from bridgecam.schemas import messages
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.site import SiteConfig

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
    add_service_arguments(p, multi=True)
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
    """Re-baseline queries of every camera served: received by Zenoh's callback into one queue (no work there),
    answered on the service's worker by that camera's compensator."""

    def __init__(self, svc: Service) -> None:
        self.svc = svc
        self._queries: deque[tuple[Keys, Any]] = deque(maxlen=64 * len(svc.cameras))
        self._comps: dict[Keys, Compensator] = {}
        self._qs: list[Any] = []
        svc.every(0.1, self.answer, "rebaseline")

    def add(self, keys: Keys, comp: Compensator) -> None:
        self._comps[keys] = comp
        self._qs.append(
            self.svc.session.declare_queryable(rebaseline_key(keys), lambda q, k=keys: self._queries.append((k, q)))
        )

    def answer(self) -> None:
        while self._queries:
            keys, query = self._queries.popleft()
            comp = self._comps[keys]
            try:
                params = dict(p.split("=", 1) for p in str(query.parameters).split(";") if "=" in p)
                units = [u for u in params.get("unit", "").split(",") if u] or None
                by = params.get("by", "") or "?"
                try:
                    asked = comp.rebaseline(units)
                except DatumError as exc:
                    log.warning("%s: rebaseline asked by %s refused: %s", keys.base, by, exc)
                    query.reply_err(json.dumps({"error": str(exc)}))
                    continue
                frames = comp.settings.datum_frames
                text = (
                    f"re-baseline of unit(s) {', '.join(asked)} asked by {by}: the new datum is the mean of the next "
                    f"{frames} frame(s) with every target OK; records stay on the old datum until then"
                )
                log.warning("%s: %s", keys.base, text)
                for u in asked:
                    self.svc.event("rebaseline_requested", u, text, severity="info", keys=keys)
                answer = {"units": asked, "datum_frames": frames, "by": by, "instance": self.svc.instance}
                query.reply(rebaseline_key(keys), json.dumps(answer))
            except Exception as exc:
                log.warning("rebaseline query failed: %s", exc)
                try:
                    query.reply_err(f"{type(exc).__name__}: {exc}")
                except Exception:
                    pass
            finally:
                query.drop()


class _CameraState:
    """Everything compensate keeps for one camera: its compensator and datum, alarms, progress and resume."""

    def __init__(self, svc: Service, site: SiteConfig, args: argparse.Namespace) -> None:
        self.svc = svc
        self.args = args
        self.keys = Keys(site.bridge, site.camera.id)
        path = state_path(args.state_dir, site.bridge, site.camera.id)
        self.comp, plan, self.start_events = start_compensator(CompensatorSettings.from_site(site), path)
        self.state = DatumState(self.comp, path, plan)
        self.alarms = AlarmState(list(site.alarms))
        self.progress = ProgressFile(progress_path(args.state_dir, site.bridge, site.camera.id))
        self.counts = {"resumed_from_store": 0, "resume_gaps": 0}
        self.resume: Resume = Resume(None)
        self.disp_pub: Any = None
        self.motion_pub: Any = None

    def start(self, rebase: _Rebaseliner) -> None:
        """Declare this camera's publishers, report its start, load its progress, subscribe its corners."""
        svc, keys = self.svc, self.keys
        self.disp_pub = svc.publisher("displacements", keys=keys)
        self.motion_pub = svc.publisher("motion", keys=keys)
        for kind, subject, text in self.start_events:
            svc.event(kind, subject, text, severity=_SEVERITY.get(kind, "info"), keys=keys)
        last, problem = self.progress.load()
        if problem:
            log.warning("%s", problem)
            svc.event("resume_gap", keys.camera, problem, severity="warning", keys=keys)
        self.resume = Resume(last)
        svc.add_health(lambda: dict(self.counts), keys=keys)
        rebase.add(keys, self.comp)
        svc.subscribe("corners", self.on_corners, keys=keys)

    def handle(self, batch: Any) -> None:
        bridge, camera = self.keys.bridge, self.keys.camera
        comp, svc = self.comp, self.svc
        obs = messages.observations_from_table(batch)
        res = comp.process(obs)
        events = res.events + self.state.after(res.events)  # the file first: an event never gets ahead of it
        if res.displacements:
            self.disp_pub.put(messages.displacements_table(res.displacements, bridge, camera))
        if res.motion:
            self.motion_pub.put(messages.motion_table(res.motion, bridge, camera))
        for kind, subject, text in events:
            svc.event(
                kind,
                subject,
                text,
                severity=_SEVERITY.get(kind, "info"),
                seq=res.seq,
                t_ns=res.t_capture_ns,
                keys=self.keys,
            )
        for d in res.displacements:
            if d.method != comp.primary:
                continue
            for a in self.alarms.update(d):  # alarm transitions with their alarm fields (events v2)
                svc.publish_event(a.event(seq=res.seq, t_ns=res.t_capture_ns), keys=self.keys)
        self.progress.handled(res.seq, res.t_capture_ns)

    def catch_up(self, seq: int, t_ns: int) -> None:
        """The frames between the predecessor's last and this first new one, from the store (resume.py)."""
        gap = self.resume.first(seq, t_ns)
        if gap is None:
            return
        where = self.keys.base
        log.info(
            "resume %s: frames %d..%d are no longer in detect's cache; asking the store",
            where,
            gap.seq_from,
            gap.seq_to,
        )
        with zenoh.open(self.svc.conf) as side:  # not the session the corners arrive on (resume.store_fetch)
            frames, problem = recover(gap, store_fetch(side, self.keys.query), self.args.resume_wait_s)
        for b in frames:
            self.handle(b)
        self.counts["resumed_from_store"] += len(frames)
        log.info(
            "resume: %d frame(s) of %d..%d handled from the store (%s)", len(frames), gap.seq_from, gap.seq_to, where
        )
        if problem:
            self.counts["resume_gaps"] += 1
            log.warning("resume %s: %s", where, problem)
            self.svc.event(
                "resume_gap", self.keys.camera, problem, severity="warning", seq=gap.seq_from, keys=self.keys
            )

    def on_corners(self, msg: Message) -> None:
        check_identity(msg.key, msg.batch, msg.stamp.source if msg.stamp else None)  # bridge/camera = the key's
        if self.resume.pending and msg.batch.num_rows:
            self.catch_up(int(msg.batch.column("seq")[0].as_py()), int(msg.batch.column("t_capture_ns")[0].as_py()))
        self.handle(msg.batch)


def run(args: argparse.Namespace) -> int:
    sites = load_sites_or_exit(args)
    if sites is None:
        return EXIT_CONFIG
    # readiness means able to keep up: load (or, without numba's cache, compile) the full-pose kernels before the
    # liveliness tokens say "ready", so that no frame waits on the compiler
    t0 = time.monotonic()
    warm_up()
    log.info("pose kernels ready in %.1f s", time.monotonic() - t0)
    with make_service("compensate", sites, args) as svc:
        cams = [_CameraState(svc, site, args) for site in sites]
        rebase = _Rebaseliner(svc)
        for cam in cams:
            cam.start(rebase)

        def tick() -> None:
            for cam in cams:
                cam.progress.tick()

        def close() -> None:
            for cam in cams:
                cam.progress.close()

        svc.every(0.5, tick, "progress")
        svc.on_stop(close)
        if len(cams) > 1:
            log.info("compensate: serving %d cameras", len(cams))
        return svc.run()
