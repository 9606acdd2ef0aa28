"""Fault matrix: inject one fault while records stream, then count what the store kept.

A router, the store and compensate run as real processes; this script plays detect, publishing corner
observations of a still slide-table scene at ``--rate-hz``. For each fault it reports, from the Parquet files
read back after a clean stop:

- ``lost``: frames published whose displacements are missing from the store;
- ``dup``: displacement rows stored more than once (same seq, target, unit, method);
- ``recovery_s``: from the fault to the first stored-side delivery (seen by a watcher subscribed to the
  displacements) of a frame published after the fault.

Faults: ``none``, ``kill-compensate``, ``kill-store``, ``kill-router`` (SIGKILL, restarted at once; the
supervisor's job in production), ``router-down`` (SIGKILL, restarted after ``--down-s``), ``slow-view`` (a
best-effort subscriber 10x too slow beside the store), and ``link-cut``: the pier–central link cut for
``--cut-s`` (default 60 s; 600 for the 10-minute version) while capture streams at the camera's rate, on the
pier/central split (pier: router + capture with its on-disk spool; central: router, detect, compensate,
store; the routers linked through a TCP proxy of this script that closes and refuses connections during the
cut). It also reports the frames the spool dropped (counted by its drop policy), what capture spooled, the
copies detect dropped as duplicates, ``recovery_s`` (from the link's return to the central arrival of the
frame at which capture's spool caught up) and each process's peak RSS (``VmHWM``). ``s3-down`` and ``disk-full``
(the store's storage, ``--storage-down-s``, default 60 s) run through bench/store_faults.py and print its table.

    python bench/faults.py                    # all faults, 20 s each (link cut: 60 s)
    python bench/faults.py --faults kill-store --seconds 10
    python bench/faults.py --faults link-cut --cut-s 600

Prints a table; writes bench/results/faults.json.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))  # the exact synthetic scene of the compensation tests
sys.path.insert(0, str(HERE))  # store_faults

from compensate_scene import SLIDE, observe, pose, site, world_corners  # noqa: E402

from bridgecam.app.supervisor import spawn, terminate, wait_listening  # noqa: E402
from bridgecam.common.net import free_port  # noqa: E402
from bridgecam.common.runtime import Message, Service, best_effort  # noqa: E402
from bridgecam.common.zconfig import zenoh_config  # noqa: E402
from bridgecam.schemas import messages as m  # noqa: E402
from bridgecam.schemas.keys import Keys  # noqa: E402

FAULTS = ("none", "kill-compensate", "kill-store", "kill-router", "router-down", "slow-view", "link-cut")
STORAGE_FAULTS = ("s3-down", "disk-full")  # bench/store_faults.py (disk-full mounts a small tmpfs: root)
log = logging.getLogger("faults")
ROWS_PER_FRAME = 8  # 4 targets x 2 methods


@dataclass
class FaultResult:
    fault: str
    frames: int
    stored_frames: int
    lost: int
    dup: int
    recovery_s: float | None
    missing: list[int]  # the first missing frames (for diagnosis)


class _Procs:
    def __init__(self, work: Path, site_path: Path, port: int) -> None:
        self.work, self.site, self.port = work, site_path, port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        (work / "logs").mkdir(parents=True, exist_ok=True)

    def start(self, name: str) -> None:
        cli = [sys.executable, "-m", "bridgecam.common.cli"]
        args = {
            "router": ["router", "--listen", self.endpoint],
            "store": ["store", str(self.site), "--connect", self.endpoint, "--root", str(self.work / "store"),
                      "--journal", str(self.work / "journal"), "--commit-s", "2"],
            "compensate": ["compensate", str(self.site), "--connect", self.endpoint,
                           "--state-dir", str(self.work / "compensate")],
        }[name]  # fmt: skip
        with open(self.work / "logs" / f"{name}.log", "ab") as f:
            self.procs[name] = spawn([*cli, *args], stdout=f, stderr=subprocess.STDOUT)
        if name == "router":
            wait_listening(self.endpoint, self.procs[name])

    def kill(self, name: str) -> None:
        p = self.procs.pop(name)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()

    def stop_all(self) -> dict[str, int]:
        return {n: terminate(self.procs.pop(n), 60.0, n) for n in ("compensate", "store", "router") if n in self.procs}


def _stored(root: Path) -> tuple[set[int], int, int]:
    import duckdb

    try:
        rows = duckdb.sql(
            f"select seq, target_id, unit_id, method from read_parquet('{root}/stream=displacements/**/*.parquet', "
            f"hive_partitioning=true)"
        ).fetchall()
    except duckdb.Error:
        return set(), 0, 0
    return {r[0] for r in rows}, len(rows), len(set(rows))


def _measured_share(root: Path) -> float | None:
    """Share of the stored displacement rows with a finite value (a lost target is stored as NaN)."""
    import duckdb

    try:
        n, ok = duckdb.sql(
            f"select count(*), count(*) filter (where isfinite(dx_mm)) from read_parquet("
            f"'{root}/stream=displacements/**/*.parquet', hive_partitioning=true)"
        ).fetchone()  # type: ignore[misc]
    except duckdb.Error:
        return None
    return round(ok / n, 4) if n else None


def _stored_events(root: Path, kind: str) -> int:
    import duckdb

    try:
        return int(
            duckdb.sql(
                f"select count(*) from read_parquet('{root}/stream=events/**/*.parquet', hive_partitioning=true) "
                f"where kind = '{kind}'"
            ).fetchone()[0]  # type: ignore[index]
        )
    except duckdb.Error:
        return 0


def run_fault(fault: str, seconds: float = 20.0, rate_hz: float = 50.0, down_s: float = 10.0) -> FaultResult:
    """Run one fault and return its figures (see the module docstring)."""
    with tempfile.TemporaryDirectory(prefix=f"faults-{fault}-") as tmp:
        work = Path(tmp)
        cfg = site(["A", "B"], ["P1", "P2"], also=["paper"])
        site_path = work / "site.toml"
        site_path.write_text(cfg.to_toml())
        procs = _Procs(work, site_path, free_port())
        for name in ("router", "store", "compensate"):
            procs.start(name)
        keys = Keys(cfg.bridge, cfg.camera.id)
        n = int(seconds * rate_hz)
        fault_at = n // 3
        seen_after: dict[str, float] = {}
        t_fault = [0.0]
        lock = threading.Lock()

        def on_disp(msg: Message) -> None:
            seq = int(msg.batch.column("seq")[0].as_py())
            with lock:
                if t_fault[0] and seq > fault_at and "t" not in seen_after:
                    seen_after["t"] = time.monotonic()

        corners_w, (R, t) = world_corners(SLIDE), pose()
        rng = np.random.default_rng(0)
        conf = zenoh_config({"connect": [procs.endpoint]}, env={})
        with Service("detect", keys, conf, instance="bench") as det, Service("watch", keys, conf) as watch:
            watch.subscribe("displacements", on_disp)
            slow = None
            if fault == "slow-view":
                slow = Service("view", keys, conf, instance="slow")
                slow.open()
                slow.subscribe(
                    "displacements", lambda msg: time.sleep(10.0 / rate_hz), qos=best_effort("displacements")
                )
                threading.Thread(target=slow.run, daemon=True).start()
            threading.Thread(target=watch.run, daemon=True).start()
            pub = det.publisher("corners")
            det.wait_for_service("compensate")
            det.wait_for_service("store")
            t_next = time.monotonic()
            for seq in range(n):
                obs = observe(corners_w, R, t, seq=seq, noise_px=0.01, rng=rng)
                pub.put(m.corners_table(obs, cfg.bridge, cfg.camera.id))
                if seq == fault_at:
                    with lock:
                        t_fault[0] = time.monotonic()
                    _inject(procs, fault)
                if fault == "router-down" and seq == fault_at + int(down_s * rate_hz):
                    procs.start("router")  # from this thread: a child dies with the thread that spawned it
                t_next += 1.0 / rate_hz
                time.sleep(max(0.0, t_next - time.monotonic()))
            # drain: wait until the stored count stops growing (bounded by a generous hang guard)
            want = n * ROWS_PER_FRAME
            guard = time.monotonic() + 300.0
            while time.monotonic() < guard and _stored(work / "store")[2] < want:
                time.sleep(1.0)
            if slow is not None:
                slow.stop()
                slow.close()
            watch.stop()
        procs.stop_all()
        seqs, rows, distinct = _stored(work / "store")
        rec = seen_after["t"] - t_fault[0] if "t" in seen_after and fault != "none" else None
        missing = sorted(set(range(n)) - seqs)[:10]
        return FaultResult(fault, n, len(seqs), n - len(seqs & set(range(n))), rows - distinct, rec, missing)


def _inject(procs: _Procs, fault: str) -> None:
    if fault == "kill-compensate":
        procs.kill("compensate")
        procs.start("compensate")
    elif fault == "kill-store":
        procs.kill("store")
        procs.start("store")
    elif fault == "kill-router":
        procs.kill("router")
        procs.start("router")
    elif fault == "router-down":
        procs.kill("router")  # restarted by the publishing loop after down_s


# --------------------------------------------------------------------------------------------- link cut


class CutProxy:
    """A TCP proxy on loopback between the pier router and the central router, a thread of this process.

    :meth:`cut` closes every connection through it and refuses new ones (accepted, then closed at once) until
    :meth:`restore`: to both routers the WAN link is gone, bytes in flight included. ``blackhole=True`` cuts
    like a dead WAN path instead: the connections stay open and everything sent into them is discarded, so
    the routers notice only when their lease runs out (Zenoh: 10 s); new connections are refused meanwhile."""

    def __init__(self, target_port: int, blackhole: bool = False) -> None:
        self.blackhole = blackhole
        self.target = ("127.0.0.1", target_port)
        self._srv = socket.create_server(("127.0.0.1", 0))
        self._srv.settimeout(0.2)
        self.port = int(self._srv.getsockname()[1])
        self._cut = threading.Event()
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._conns: list[socket.socket] = []
        self.accepted = 0
        self.refused = 0
        self.bytes = {"up": 0, "down": 0}  # relayed pier -> central ("up") and central -> pier, TLS included
        self._thread = threading.Thread(target=self._accept, name="cut-proxy", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                a, _ = self._srv.accept()
            except (TimeoutError, OSError):
                continue
            if self._cut.is_set():
                self.refused += 1
                a.close()
                continue
            try:
                b = socket.create_connection(self.target, timeout=5.0)
            except OSError:
                a.close()
                continue
            self.accepted += 1
            for s in (a, b):
                s.settimeout(None)
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._conns += [a, b]
            threading.Thread(target=self._pump, args=(a, b, "up"), daemon=True).start()
            threading.Thread(target=self._pump, args=(b, a, "down"), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, direction: str) -> None:
        try:
            while data := src.recv(1 << 16):
                if self._cut.is_set():
                    continue  # black hole: read and discard (a closed connection ends this loop instead)
                dst.sendall(data)
                with self._lock:
                    self.bytes[direction] += len(data)
        except OSError:
            pass
        for s in (src, dst):
            _close(s)

    def cut(self) -> None:
        self._cut.set()
        if self.blackhole and not self._closed.is_set():
            return
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            _close(s)

    def restore(self) -> None:
        if self.blackhole:  # what is left of the black-holed connections goes; the routers dial again
            with self._lock:
                conns, self._conns = self._conns, []
            for s in conns:
                _close(s)
        self._cut.clear()

    def close(self) -> None:
        self._closed.set()
        self.cut()
        self._srv.close()
        self._thread.join(timeout=2.0)


def _close(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    s.close()


@dataclass
class LinkCutResult:
    fault: str
    frames: int
    stored_frames: int
    lost: int
    dup: int
    frames_dropped: int | None  # counted by capture's spool (its drop policy), from its last health record
    spooled: int | None  # frame messages capture spooled while the link was down
    resent_dup: int | None  # copies detect dropped as duplicates (the tail window sent again)
    recovery_s: float | None
    peak_rss_mb: dict[str, float]
    spool_peak_mb: float | None  # the most capture's spool held on disk (its health records)
    capture_exit: int  # capture's exit status (0: it finished its source and saw its last frame processed)
    spool_events: int  # "spool" events (cut noticed, caught up) seen centrally
    stored_spool_events: int  # the same, read back from the store's events
    missing: list[int]
    live_during: float | None = None  # share of the frames captured during the fault that arrived meanwhile
    measured: float | None = None  # share of the stored displacement rows with a value (not a lost target)
    detect_at: str = "central"  # where detect ran: "central" (capture sends regions) or "pier" (corners)
    targets: int = 0
    link_bytes_up: int | None = None  # pier -> central through the link's proxy (TLS records included)
    link_bytes_down: int | None = None
    fps: float | None = None
    rss_series_mb: dict[str, list[tuple[float, float]]] | None = None  # every RSS_SERIES_S: (s, current RSS MB)

    @property
    def link_bytes_per_target_frame(self) -> float | None:
        """Pier -> central bytes on the link per target and frame: everything, thumbnails, health and events too."""
        if self.link_bytes_up is None or not self.frames or not self.targets:
            return None
        return self.link_bytes_up / self.frames / self.targets


def _link_site(work: Path, fps: float, bridge: str = "cut") -> Path:
    """The demo's scene (bridge model sampled at pixel centres, ROI mode), paced at ``fps`` by capture."""
    from bridgecam.schemas.site import parse_site
    from bridgecam.sim.scenarios import get_scenario, scene_site_config

    scene = get_scenario("bridge-model-point")
    data = scene_site_config(scene, bridge=bridge, method="full_pose").model_dump(mode="json", exclude_none=True)
    data["compensation"]["also_compute"] = ["paper"]
    data["source"] = {"kind": "synthetic", "scenario": "bridge-model-point", "pace": "realtime"}
    data["camera"]["fps"] = fps
    data["detect"] = {**data.get("detect", {}), "roi_margin_px": 24}
    data["alarms"] = []
    path = work / "site.toml"
    path.write_text(parse_site(data).to_toml())
    return path


def _peak_rss_mb(pid: int, field: str = "VmHWM") -> float | None:
    """A process's peak resident memory (``VmHWM``), or its current one (``field="VmRSS"``), MB."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


RSS_SERIES_S = 10.0
"""How often each process's current RSS is sampled into :attr:`LinkCutResult.rss_series_mb`, s."""


PIPELINE_FAULTS = (
    "none", "link-cut", "kill-capture", "kill-detect", "kill-compensate", "kill-store", "kill-view", "kill-router-pier",
    "kill-router-central", "router-down", "slow-store", "slow-view",
)  # fmt: skip
ROOT = HERE.parent


def _secure_router_args(
    tls: Path, role: str, listen: list[str], connect: str | None, cert: str = "bridge-b01"
) -> list[str]:
    """``bridgecam router`` arguments for the deploy/ profile of ``role`` (pier, central) with the test PKI; the pier
    presents certificate ``cert``."""
    conf = ROOT / "deploy" / "profiles" / f"{role}.json5"
    certs = (
        {"root_ca_certificate": "ca.pem", "listen_private_key": "router.key", "listen_certificate": "router.pem"}
        if role == "central"
        else {"root_ca_certificate": "ca.pem", "connect_private_key": f"{cert}.key",
              "connect_certificate": f"{cert}.pem"}
    )  # fmt: skip
    args = ["router", "--config", str(conf)]
    for ep in listen:
        args += ["--listen", ep]
    if connect:
        args += ["--connect", connect]
    for k, v in certs.items():
        args += ["--cfg", f"transport/link/tls/{k}:{json.dumps(str(tls / v))}"]
    return args


class _Throttle:
    """A consumer made ``factor`` times too slow for real: SIGSTOP / SIGCONT in a duty cycle of 1 s."""

    def __init__(self, pid: int, factor: float = 10.0) -> None:
        self.pid, self.run_s = pid, 1.0 / factor
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True, name="throttle")
        self._t.start()

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                os.kill(self.pid, signal.SIGSTOP)
                self._stop.wait(1.0 - self.run_s)
                os.kill(self.pid, signal.SIGCONT)
                self._stop.wait(self.run_s)
        except ProcessLookupError:
            pass

    def end(self) -> None:
        self._stop.set()
        self._t.join()
        try:
            os.kill(self.pid, signal.SIGCONT)
        except ProcessLookupError:
            pass


def _log_warnings(logs: Path, per_log: int = 15) -> None:
    """The last ``per_log`` warning and error lines of every service's log (a failed run's diagnosis in the
    test's captured log, when its folder is deleted)."""
    for f in sorted(logs.glob("*.log")):
        try:
            lines = [ln for ln in f.read_text(errors="replace").splitlines() if " WARNING " in ln or " ERROR " in ln]
        except OSError:
            continue
        if lines:
            log.warning("%s, its last warnings:\n%s", f.name, "\n".join(lines[-per_log:]))


def run_pipeline(
    fault: str = "link-cut",
    fault_s: float = 60.0,
    *,
    secure: bool = False,
    fps: float | None = None,
    before_s: float = 8.0,
    after_s: float = 8.0,
    spool_max_bytes: int | None = None,
    work_dir: Path | None = None,
    spool: bool = True,
    blackhole: bool = False,
    tail_s: float | None = None,
    detect_at: str = "central",
    wan: bool = False,
) -> LinkCutResult:
    """One fault on the whole pier/central pipeline while capture streams at the camera's rate.

    Pier: a router and capture (ROI mode, spool on). Central: a router, detect, compensate, store and view
    (an ``.rrd`` sink). The routers are linked through a :class:`CutProxy`. ``secure`` runs the documented
    secure topology: the routers use ``deploy/profiles/pier.json5`` and ``central.json5`` (TLS with mutual
    certificates, the generated ACL) with a throw-away PKI (tests/tls_fixtures.py), the pier as ``bridge-b01``.

    Faults (``fault_s`` long where a duration applies): ``link-cut`` (the pier–central link; ``blackhole``: as a
    dead WAN path, see :class:`CutProxy`), ``kill-<service>`` and ``kill-router-pier|central`` (SIGKILL, restarted
    at once: the supervisor's job in production; a restarted synthetic capture replays its source from the
    start, as a file source would), ``router-down`` (the central router SIGKILLed, restarted after ``fault_s``),
    ``slow-store`` / ``slow-view`` (the consumer 10x too slow for ``fault_s``: stopped 90 % of every second).
    ``fps`` (default: as fast as the 1,200-frame scene allows for the run, at most 10) is capture's pace.
    Figures from the Parquet files read back after a clean stop; ``recovery_s`` from the fault's end to the
    central arrival of the frame captured then (link cut: the frame at which capture's spool caught up);
    ``live_during`` the share of the frames captured during the fault that reached the central watcher then.
    ``spool=False`` runs capture without its spool (what a cut loses). ``work_dir`` keeps logs and data.
    ``detect_at="pier"`` runs detect at the pier too (docs/deployment.md section 2b; secure: as bridge ``b03``,
    which the inventory gives that role), so only corners, thumbnails, events and health cross the link; fault
    ``none`` streams without a fault. The proxy counts the link's bytes both ways. ``wan`` turns shared memory
    off in both routers, as it is between two hosts: on one host zenoh hands a large message (ROI frames) from
    router to router through shared memory, and only a reference crosses the link.
    """
    if detect_at not in ("central", "pier"):
        raise ValueError(f"detect_at must be 'central' or 'pier', not {detect_at!r}")
    if fault not in PIPELINE_FAULTS:
        raise ValueError(f"unknown pipeline fault {fault!r}; one of {PIPELINE_FAULTS}")
    timed = fault in ("link-cut", "router-down", "slow-store", "slow-view")
    fault_len = fault_s if timed else 0.0
    n_scene = 1200
    total_s = before_s + fault_len + after_s
    fps = fps or min(10.0, (n_scene - 1) / total_s)
    n = min(n_scene, int(total_s * fps))
    with tempfile.TemporaryDirectory(prefix=f"faults-{fault}-") as tmp:
        work = Path(work_dir or tmp)
        (work / "logs").mkdir(parents=True)
        # the inventory's bridges (deploy/inventory.toml): b01 sends regions, b03 runs detect at its pier
        bridge = ("b03" if detect_at == "pier" else "b01") if secure else "cut"
        site_path = _link_site(work, fps, bridge)
        central, central_lo, pier = free_port(), free_port(), free_port()
        proxy = CutProxy(central, blackhole=blackhole)
        procs: dict[str, subprocess.Popen[bytes]] = {}
        peak: dict[str, float] = {}
        cli = [sys.executable, "-m", "bridgecam.common.cli"]
        p_ep = f"tcp/127.0.0.1:{pier}"
        if secure:
            from tls_fixtures import make_pki

            tls = make_pki(work / "pki")
            c_ep = f"tcp/127.0.0.1:{central_lo}"  # the central services: loopback TCP (the ACL's local subject)
            router_args = {
                "router-central": _secure_router_args(tls, "central", [f"tls/127.0.0.1:{central}", c_ep], None),
                "router-pier": _secure_router_args(
                    tls, "pier", [p_ep], f"tls/localhost:{proxy.port}", cert=f"bridge-{bridge}"
                ),
            }
            if wan:
                for args in router_args.values():
                    args += ["--cfg", "transport/shared_memory/enabled:false"]
        else:
            c_ep = f"tcp/127.0.0.1:{central}"
            router_args = {
                "router-central": ["router", "--listen", c_ep],
                "router-pier": ["router", "--listen", p_ep, "--connect", f"tcp/127.0.0.1:{proxy.port}"],
            }
        site_s = str(site_path)
        max_bytes = [] if spool_max_bytes is None else ["--spool-max-bytes", str(spool_max_bytes)]
        if tail_s is not None:
            max_bytes += ["--spool-tail-s", str(tail_s)]
        service_args = {
            **router_args,
            "store": ["store", site_s, "--connect", c_ep, "--root", str(work / "store"), "--commit-s", "2",
                      "--journal", str(work / "journal")],
            "compensate": ["compensate", site_s, "--connect", c_ep, "--state-dir", str(work / "compensate")],
            "detect": ["detect", site_s, "--connect", p_ep if detect_at == "pier" else c_ep],
            "view": ["view", site_s, "--connect", c_ep, "--sink", f"rrd:{work / 'view.rrd'}"],
            "capture": ["capture", site_s, "--connect", p_ep, "--roi", "--frames", str(n), "--pace", "realtime",
                        "--state-dir", str(work / "capture"),
                        *(["--spool-dir", str(work / "spool")] if spool else []), *max_bytes],
        }  # fmt: skip
        from bridgecam.schemas.site import load_site

        n_targets = len(load_site(site_path).targets)

        def start(name: str) -> None:
            with open(work / "logs" / f"{name}.log", "ab") as f:
                procs[name] = spawn([*cli, *service_args[name]], stdout=f, stderr=subprocess.STDOUT)
            if name.startswith("router-"):
                wait_listening(p_ep if name == "router-pier" else c_ep, procs[name])

        def kill(name: str) -> None:
            p = procs[name]
            os.kill(p.pid, signal.SIGKILL)
            p.wait()

        stop_rss = threading.Event()

        series: dict[str, list[tuple[float, float]]] = {}  # name -> (s since start, current RSS MB)
        t_watch = time.monotonic()

        def watch_rss() -> None:
            next_sample = 0.0
            while not stop_rss.wait(0.5):
                now = time.monotonic() - t_watch
                for name, p in list(procs.items()):
                    if p.poll() is None and (v := _peak_rss_mb(p.pid)) is not None:
                        peak[name] = max(peak.get(name, 0.0), v)
                    if now >= next_sample and p.poll() is None and (r := _peak_rss_mb(p.pid, "VmRSS")) is not None:
                        series.setdefault(name, []).append((round(now, 1), round(r, 1)))
                if now >= next_sample:
                    next_sample += RSS_SERIES_S

        threading.Thread(target=watch_rss, daemon=True).start()
        got: dict[int, float] = {}  # displacement seq -> first arrival (monotonic), seen centrally
        health: dict[str, dict] = {}
        spool_events: list[tuple[float, str, int]] = []
        spool_peak = [0]
        lock = threading.Lock()
        keys = Keys(bridge, "cam0")
        throttle: _Throttle | None = None
        try:
            start("router-central")
            start("router-pier")
            for name in ("store", "compensate", "detect", "view"):
                start(name)
            keys = Keys(load_site(site_path).bridge, load_site(site_path).camera.id)
            conf = zenoh_config({"connect": [c_ep]}, env={})
            with Service("watch", keys, conf, instance="faults") as watch:

                def on_disp(msg: Message) -> None:
                    now = time.monotonic()
                    with lock:
                        for s in set(msg.batch.column("seq").to_pylist()):
                            got.setdefault(int(s), now)

                def on_health(msg: Message) -> None:
                    row = m.health_from_batch(msg.batch)
                    with lock:
                        health[row["service"]] = row
                        b = ((row.get("extra") or {}).get("spool") or {}).get("bytes")
                        if b is not None:
                            spool_peak[0] = max(spool_peak[0], int(b))

                def on_events(msg: Message) -> None:
                    for ev in msg.batch.to_pylist():
                        if ev.get("kind") == "spool":
                            with lock:
                                spool_events.append((time.monotonic(), ev["message"], int(ev["seq"])))

                watch.subscribe("displacements", on_disp, qos=best_effort("displacements"))
                watch.subscribe("events", on_events, qos=best_effort("events"))
                for svc_name in ("capture", "detect"):
                    watch.subscribe("health", on_health, key=keys.health(svc_name))
                threading.Thread(target=watch.run, daemon=True).start()
                for svc_name in ("detect", "store", "compensate", "view"):
                    assert watch.wait_for_service(svc_name), svc_name
                start("capture")
                t_first = _wait(lambda: 0 in got, 600.0, procs["capture"])
                time.sleep(max(0.0, before_s - (time.monotonic() - t_first)))  # stream before the fault
                t_fault = time.monotonic()
                if fault == "link-cut":
                    proxy.cut()
                elif fault.startswith("kill-"):
                    target = fault.removeprefix("kill-")
                    kill(target)
                    start(target)  # from this thread: a child dies with the thread that spawned it
                elif fault == "router-down":
                    kill("router-central")
                elif fault in ("slow-store", "slow-view"):
                    throttle = _Throttle(procs[fault.removeprefix("slow-")].pid)
                time.sleep(fault_len)
                if fault == "link-cut":
                    proxy.restore()
                elif fault == "router-down":
                    start("router-central")
                elif throttle is not None:
                    throttle.end()
                    throttle = None
                t_restore = time.monotonic()
                seq_restore = int((t_restore - t_first) * fps)  # capture is paced: the frame captured now
                capture_exit = procs["capture"].wait(timeout=max(600.0, 20 * total_s))
                if capture_exit != 0:
                    log.warning(
                        "capture exited %d: %s", capture_exit, (work / "logs" / "capture.log").read_text()[-2000:]
                    )
                try:
                    if spool:
                        _wait_growing(lambda: len(got), n)
                        _wait_growing(lambda: len(_stored(work / "store")[0]), n)
                    else:  # what was lost does not come: wait until the store has what arrived
                        _wait(lambda: len(_stored(work / "store")[0]) >= len(got) > 0, 300.0)
                except TimeoutError as exc:  # frames that never come are lost: reported as such below
                    log.warning("%s: the pipeline stopped short: %s (logs in %s)", fault, exc, work / "logs")
                    _log_warnings(work / "logs")  # the logs go with a temporary folder: their warnings, for a diagnosis
                with lock:
                    if fault == "link-cut":
                        caught = [e for e in spool_events if e[0] > t_restore and "caught up" in e[1]]
                        seq_restore = caught[0][2] if caught else n - 1
                    t_up = min((t for s, t in got.items() if s >= seq_restore and t >= t_restore), default=None)
                    s0, s1 = int((t_fault - t_first) * fps), int((t_restore - t_first) * fps)
                    during = [s for s in range(s0, s1) if s in got and got[s] <= t_restore]
                    live = len(during) / (s1 - s0) if s1 > s0 else None
                    cap_extra = (health.get("capture") or {}).get("extra") or {}
                    det = health.get("detect") or {}
                    n_spool_events = len(spool_events)
                log.info("fault at %.1f s, over at %.1f s", t_fault - t_first, t_restore - t_first)
        finally:
            if throttle is not None:
                throttle.end()
            stop_rss.set()
            for name in ("capture", "detect", "compensate", "store", "view", "router-pier", "router-central"):
                if name in procs:
                    terminate(procs[name], 60.0, name)
            proxy.close()
        seqs, rows, distinct = _stored(work / "store")
        sp = cap_extra.get("spool") or {}
        stored_spool = _stored_events(work / "store", "spool")
        name = fault + (f"-{fault_s:g}s" if timed else "")
        name += ("-blackhole" if blackhole else "") + ("" if spool else "-nospool") + ("-secure" if secure else "")
        name += ("-pier-detect" if detect_at == "pier" else "") + ("-wan" if wan else "")
        return LinkCutResult(
            fault=name,
            frames=n,
            stored_frames=len(seqs),
            lost=n - len(seqs & set(range(n))),
            dup=rows - distinct,
            frames_dropped=sp.get("dropped_frames"),
            spooled=sp.get("spooled"),
            resent_dup=det.get("duplicates"),
            recovery_s=(t_up - t_restore) if t_up is not None else None,
            peak_rss_mb={k: round(v, 1) for k, v in sorted(peak.items())},
            spool_peak_mb=round(spool_peak[0] / 2**20, 1) if spool else None,
            capture_exit=capture_exit,
            spool_events=n_spool_events,
            stored_spool_events=stored_spool,
            missing=sorted(set(range(n)) - seqs)[:10],
            live_during=round(live, 3) if live is not None else None,
            measured=_measured_share(work / "store"),
            detect_at=detect_at,
            targets=n_targets,
            link_bytes_up=proxy.bytes["up"],
            link_bytes_down=proxy.bytes["down"],
            fps=fps,
            rss_series_mb=series,
        )


def run_link_cut(cut_s: float = 60.0, **kw: Any) -> LinkCutResult:
    """The pier–central link cut for ``cut_s`` (:func:`run_pipeline`'s ``link-cut``)."""
    return run_pipeline("link-cut", cut_s, **kw)


def _wait_growing(count: Callable[[], int], target: int, stall_s: float = 120.0) -> None:
    """Wait until ``count()`` reaches ``target``, as long as it keeps growing (a hang guard of ``stall_s``
    without progress, not a deadline)."""
    last, t_last = count(), time.monotonic()
    while last < target:
        time.sleep(0.2)
        now = count()
        if now > last:
            last, t_last = now, time.monotonic()
        elif time.monotonic() - t_last > stall_s:
            raise TimeoutError(f"stuck at {last} of {target}")


def _wait(pred: Callable[[], bool], timeout_s: float, proc: subprocess.Popen[bytes] | None = None) -> float:
    """Poll ``pred`` (a hang guard, not a deadline); returns when it held. Raises if ``proc`` died first."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"process exited with {proc.returncode} while waiting")
        if time.monotonic() > deadline:
            raise TimeoutError("condition not reached")
        time.sleep(0.05)
    return time.monotonic()


def _as_row(r: FaultResult | LinkCutResult) -> dict[str, Any]:
    row = asdict(r)
    if isinstance(r, LinkCutResult):
        row["link_bytes_per_target_frame"] = r.link_bytes_per_target_frame
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--faults", default=None, help="comma-separated (default: every fault of the chosen topology)")
    p.add_argument(
        "--pipeline", action="store_true", help="every fault on the whole pier/central pipeline (run_pipeline)"
    )
    p.add_argument(
        "--secure", action="store_true", help="the pipeline on deploy/profiles/pier.json5 + central.json5 (TLS, ACL)"
    )
    p.add_argument("--slow-s", type=float, default=20.0, help="slow-store, slow-view: how long the consumer is slow")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--down-s", type=float, default=10.0)
    p.add_argument("--cut-s", type=float, default=60.0, help="link-cut: how long the link is down (600: 10 min)")
    p.add_argument("--no-spool", action="store_true", help="link-cut: capture without its spool (the baseline)")
    p.add_argument("--blackhole", action="store_true", help="link-cut: discard traffic instead of closing the link")
    p.add_argument("--tail-s", type=float, default=None, help="link-cut: capture's --spool-tail-s")
    p.add_argument("--wan", action="store_true", help="pipeline: no shared memory between the routers (two hosts)")
    p.add_argument("--before-s", type=float, default=8.0, help="pipeline: streaming before the fault")
    p.add_argument("--after-s", type=float, default=8.0, help="pipeline: streaming after the fault")
    p.add_argument(
        "--detect-at",
        choices=["central", "pier"],
        default="central",
        help="pipeline: where detect runs (pier: only corners cross the link; docs/deployment.md 2b)",
    )
    p.add_argument("--storage-down-s", type=float, default=60.0, help="s3-down, disk-full: how long the fault lasts")
    p.add_argument("--out", default=str(HERE / "results" / "faults.json"))
    p.add_argument("--keep", default=None, help="pipeline faults: keep each run's logs and data in KEEP/<fault>")
    a = p.parse_args(argv)
    pipeline = a.pipeline or a.secure
    if a.faults is None:
        a.faults = ",".join(PIPELINE_FAULTS if pipeline else FAULTS + STORAGE_FAULTS)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    results: list[FaultResult | LinkCutResult] = []
    storage: list[Any] = []
    print(f"{'fault':16} {'frames':>7} {'stored':>7} {'lost':>5} {'dup':>5} {'recovery_s':>10}")
    for f in a.faults.split(","):
        if f in STORAGE_FAULTS:  # the store's disk or S3 endpoint: its own table (bench/store_faults.py)
            from store_faults import HEADER, run_store_fault, table_line

            sr = run_store_fault(f, a.storage_down_s, None, a.rate_hz)
            storage.append(sr)
            print(f"{'':16} {HEADER.strip()}\n{'':16} {table_line(sr)}", flush=True)
            continue
        if pipeline or f == "link-cut":
            fault_s = {"link-cut": a.cut_s, "router-down": a.down_s}.get(f, a.slow_s)
            keep = Path(a.keep) / f if a.keep else None
            r: FaultResult | LinkCutResult = run_pipeline(
                f, fault_s, secure=a.secure, spool=not a.no_spool, blackhole=a.blackhole, tail_s=a.tail_s,
                work_dir=keep, detect_at=a.detect_at, wan=a.wan, before_s=a.before_s, after_s=a.after_s,
            )  # fmt: skip
        else:
            r = run_fault(f, a.seconds, a.rate_hz, a.down_s)
        results.append(r)
        rec = f"{r.recovery_s:10.2f}" if r.recovery_s is not None else f"{'-':>10}"
        miss = f"  missing {r.missing}" if r.missing else ""
        more = ""
        if isinstance(r, LinkCutResult):
            rss = " ".join(f"{k}={v:.0f}" for k, v in r.peak_rss_mb.items())
            flat = " ".join(
                f"{k}={v[0][1]:.0f}->{max(x for _, x in v):.0f}->{v[-1][1]:.0f}"
                for k, v in (r.rss_series_mb or {}).items()
                if v
            )
            more = (
                f"  rss-MB first->max->last {flat}"
                f"  dropped(counted) {r.frames_dropped}  spooled {r.spooled}  resent-dup {r.resent_dup}"
                f"  spool-events {r.spool_events}  spool-peak-MB {r.spool_peak_mb}  live-during {r.live_during}"
                f"  measured {r.measured}"
                f"  link-up B/target/frame {r.link_bytes_per_target_frame or 0:.0f}"
                f"  peak-rss-MB {rss}"
            )
        print(f"{r.fault:16} {r.frames:7d} {r.stored_frames:7d} {r.lost:5d} {r.dup:5d} {rec}{miss}{more}", flush=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # the faults not run this time keep their last results (a link cut of 10 min runs alone)
    old = json.loads(out.read_text()).get("results", []) if out.exists() else []
    ran = {r.fault for r in results} | {r.fault for r in storage}
    kept = [r for r in old if r.get("fault") not in ran]
    new = [_as_row(r) for r in results] + [asdict(r) for r in storage]
    out.write_text(json.dumps({"args": vars(a), "results": kept + new}, indent=2))
    ok = all(r.lost == 0 and r.dup == 0 for r in results) and all(r.lost == 0 and r.dup == 0 for r in storage)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
