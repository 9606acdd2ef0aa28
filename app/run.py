"""``bridgecam run SITE.toml``: every service of a site as a separate supervised process.

Starts (optionally) a router, then store, view, compensate, detect and capture (and notify when the site's
``[notify]`` table names a webhook or an SMTP server), each ``bridgecam <service>``
in its own process talking over Zenoh. A crashed service is restarted with back-off and the restart is published
as an ``events`` record (kind ``service_restarted``) by the supervisor's own Zenoh session, so the store keeps it.
SIGINT/SIGTERM stop the services in pipeline order (capture first) so each drains its queue and flushes.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from bridgecam.app.supervisor import (
    ServiceSpec,
    Supervisor,
    bridgecam_argv,
    sigterm_as_interrupt,
    wait_listening,
)
from bridgecam.common.svcargs import EXIT_CONFIG, add_service_arguments, load_site_or_exit, make_service
from bridgecam.schemas.site import SiteConfig

log = logging.getLogger("bridgecam.run")

PIPELINE = ("capture", "detect", "compensate", "store", "view")
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p)
    p.add_argument(
        "--router",
        default=None,
        metavar="ENDPOINT",
        help="also start a router listening here and connect everything to it "
        "(default when --connect is not given: tcp/127.0.0.1:7447)",
    )
    p.add_argument("--roi", action="store_true", help="capture publishes regions of interest instead of full frames")
    p.add_argument("--sink", default="rrd:data/bridgecam.rrd", help="view sink (see bridgecam view --help)")
    p.add_argument("--root", default="data/store", help="store root (local path or s3://bucket/prefix)")
    p.add_argument("--s3-endpoint", default=None)
    p.add_argument(
        "--state-dir",
        default=None,
        help="compensate's datum folder (default beside a local --root: <root>/../compensate, else data/compensate)",
    )
    p.add_argument("--frames", type=int, default=None, help="capture stops after this many frames")
    p.add_argument("--pace", choices=["realtime", "fast"], default=None)
    p.add_argument("--no-view", action="store_true", help="do not start the view service")
    p.add_argument("--logs", default="data/logs", help="folder for each service's log file")
    p.add_argument(
        "--exit-when-done",
        action="store_true",
        help="stop everything once the source is finished and the pipeline has drained",
    )


def state_dir(args: argparse.Namespace, service: str = "compensate") -> str:
    """A service's state folder (compensate's datum, capture's frame numbering): ``--state-dir`` (compensate
    only), else beside a local store root (``<root>/../<service>``), else ``data/<service>``."""
    given = getattr(args, "state_dir", None) if service == "compensate" else None
    if given:
        return str(given)
    root = str(getattr(args, "root", "") or "")
    return str(Path(root).parent / service) if root and "://" not in root else f"data/{service}"


def service_specs(
    site_path: str,
    endpoint: str,
    args: argparse.Namespace,
    logs: Path | None,
    extra: dict[str, list[str]] | None = None,
) -> list[ServiceSpec]:
    """Command lines of the pipeline's services (shared by ``run`` and ``demo``)."""
    common = ["--connect", endpoint]
    extra = extra or {}
    per = {
        "store": ["--root", args.root] + (["--s3-endpoint", args.s3_endpoint] if args.s3_endpoint else []),
        "view": ["--sink", args.sink],
        "compensate": ["--state-dir", state_dir(args)],
        "detect": [],
        "capture": ["--state-dir", state_dir(args, "capture")]
        + (["--roi"] if args.roi else [])
        + (["--frames", str(args.frames)] if args.frames else [])
        + (["--pace", args.pace] if args.pace else []),
    }
    order = {"capture": 0, "detect": 1, "compensate": 2, "store": 3, "view": 4}
    specs = []
    for name in ("store", "view", "compensate", "detect", "capture"):
        if name == "view" and getattr(args, "no_view", False):
            continue
        specs.append(
            ServiceSpec(
                name,
                bridgecam_argv(name, site_path, *common, *per[name], *extra.get(name, [])),
                restart=name != "capture",
                stop_order=order[name],
                log_path=(logs / f"{name}.log") if logs else None,
            )
        )
    return specs


def run(args: argparse.Namespace) -> int:
    site = load_site_or_exit(args.site)
    if site is None:
        return EXIT_CONFIG
    logs = Path(args.logs)
    logs.mkdir(parents=True, exist_ok=True)
    if not args.router and not args.connect:
        args.router = DEFAULT_ROUTER  # no router given: start one on the default loopback port
    routers: list[ServiceSpec] = []
    if args.router:
        routers.append(
            ServiceSpec("router", bridgecam_argv("router", "--listen", args.router), log_path=logs / "router.log")
        )
        endpoint = args.router.replace("[::]", "127.0.0.1").replace("0.0.0.0", "127.0.0.1")
        args.connect = [endpoint]
    else:
        endpoint = args.connect[0]
    # every exit path stops what was started; children die with a SIGKILLed parent (bridgecam.app.supervisor)
    with sigterm_as_interrupt(), Supervisor(routers) as router:
        router.start()
        if routers:
            wait_listening(endpoint, router.proc("router"))
        return supervise(site, args, endpoint, logs)


def supervise(site: SiteConfig, args: argparse.Namespace, endpoint: str, logs: Path) -> int:
    specs = service_specs(args.site, endpoint, args, logs)
    if site.notify.webhooks or site.notify.smtp_host:  # alarms reach people: bridgecam notify (services/notify)
        notify = bridgecam_argv("notify", args.site, "--connect", endpoint)
        specs.append(ServiceSpec("notify", notify, stop_order=5, log_path=logs / "notify.log"))
    with make_service("supervisor", site, args) as svc:
        sup = Supervisor(
            specs,
            on_event=lambda k, s, m: svc.event(
                k, s, m, severity="warning" if "restart" in k or "fail" in k else "info"
            ),
        )
        with sup:
            sup.start()
            state = {"done_at": None}

            def loop() -> bool:
                sup.poll()
                if args.exit_when_done and "capture" not in sup.alive():
                    if state["done_at"] is None:
                        state["done_at"] = time.monotonic()
                    elif time.monotonic() - state["done_at"] > 5.0:
                        return False
                time.sleep(0.2)
                return True

            code = svc.run(loop)
            stop_pipeline(sup)
    return code


def stop_pipeline(sup: Supervisor, pause_s: float = 1.0) -> dict[str, int | None]:
    """Stop the services in pipeline order, pausing so what is in flight reaches the next one."""
    codes: dict[str, int | None] = {}
    for name in PIPELINE:
        if name in sup.alive() or sup.pid(name) is not None:
            codes.update(sup.stop(names=[name]))
            time.sleep(pause_s)
    codes.update(sup.stop())
    return codes
