"""A tiny example service on the shared runtime, run as a subprocess by tests/test_runtime_zenoh.py.

It subscribes to ``corners`` and publishes one ``events`` record (kind ``seen``) per frame; it shows the
whole wiring a real ``services/<name>/service.py`` needs::

    python tests/example_service.py --connect tcp/127.0.0.1:7447 --bridge b01 --camera cam0
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from bridgecam.common.runtime import Message, Service, setup_logging
from bridgecam.common.zconfig import add_zenoh_args, zenoh_config
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.messages import observations_from_table

log = logging.getLogger("example")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    add_zenoh_args(parser)
    parser.add_argument("--bridge", default="b01")
    parser.add_argument("--camera", default="cam0")
    parser.add_argument("--instance", default="ex0")
    parser.add_argument("--health-period-s", type=float, default=0.5)
    ns = parser.parse_args(argv)
    setup_logging("INFO", "example")
    with Service(
        "example",
        Keys(ns.bridge, ns.camera),
        zenoh_config(ns),
        instance=ns.instance,
        health_period_s=ns.health_period_s,
    ) as svc:

        def on_corners(msg: Message) -> None:
            obs = observations_from_table(msg.batch)
            svc.event("seen", "corners", f"frame {obs.seq} with {len(obs.targets)} targets", seq=obs.seq)

        svc.subscribe("corners", on_corners)
        svc.on_stop(lambda: log.info("example: flushed"))
        return svc.run()


if __name__ == "__main__":
    sys.exit(main())
