"""compensate service: corner observations in; displacements, camera motion and events out.

The numbers come from :class:`bridgecam.compensate.compensator.Compensator`, the same core
``bridgecam process`` runs; threshold alarms from :mod:`bridgecam.compensate.alarms`.
"""

from __future__ import annotations

import argparse
import logging

from bridgecam.common.runtime import Message
from bridgecam.common.svcargs import EXIT_CONFIG, add_service_arguments, load_site_or_exit, make_service
from bridgecam.compensate.alarms import AlarmState
from bridgecam.compensate.compensator import Compensator, CompensatorSettings
from bridgecam.schemas import messages

log = logging.getLogger("bridgecam.compensate")

_SEVERITY = {
    "degenerate_unit": "error",
    "target_lost": "warning",
    "target_doubtful": "warning",
    "reference_missing": "warning",
    "reference_disagrees": "warning",
    "tilt_mismatch": "warning",
    "haze": "warning",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p)


def run(args: argparse.Namespace) -> int:
    site = load_site_or_exit(args.site)
    if site is None:
        return EXIT_CONFIG
    comp = Compensator(CompensatorSettings.from_site(site))
    alarms = AlarmState(list(site.alarms))
    bridge, camera = site.bridge, site.camera.id
    with make_service("compensate", site, args) as svc:
        disp_pub = svc.publisher("displacements")
        motion_pub = svc.publisher("motion")

        def on_corners(msg: Message) -> None:
            obs = messages.observations_from_table(msg.batch)
            res = comp.process(obs)
            if res.displacements:
                disp_pub.put(messages.displacements_table(res.displacements, bridge, camera))
            if res.motion:
                motion_pub.put(messages.motion_table(res.motion, bridge, camera))
            for kind, subject, text in res.events:
                svc.event(kind, subject, text, severity=_SEVERITY.get(kind, "info"), seq=res.seq)
            for d in res.displacements:
                if d.method != comp.primary:
                    continue
                for kind, severity, subject, text in alarms.update(d):
                    svc.event(kind, subject, text, severity=severity, seq=res.seq)

        svc.subscribe("corners", on_corners)
        return svc.run()
