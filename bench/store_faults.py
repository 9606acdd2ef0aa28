"""Storage faults while records stream: the S3 endpoint down, the store's disk full (issue 10, §5).

A router, the store and compensate run as real processes; this script plays detect, publishing corner
observations of a still slide-table scene at ``--rate-hz``, and injects one fault for ``--down-s`` seconds:

- ``s3-down``: the store commits to an S3-compatible endpoint (moto's ``ThreadedMotoServer`` on loopback, in
  this process) through a TCP relay; the relay is cut (every connection reset, the port closed: connections
  refused), then listens again on the same port.
- ``disk-full``: the store's journal and local Parquet root live on a 16 MiB tmpfs (``mount -t tmpfs``, so
  this needs root; the store keeps ``--reserve-mib 4`` of it for commits); a file fills it to ``ENOSPC``,
  then is deleted.

For each fault it prints one line, from the Parquet files read back with pyarrow (not the store's code):

- ``frames``: frames published; ``lost``: frames whose displacements are missing; ``dup``: displacement rows
  stored more than once (same seq, target, unit, method); ``corrupt``: Parquet files that cannot be read;
- ``recovery_s``: from the end of the fault (S3 back, space freed) until every frame published before it is
  in the Parquet store (this includes compensate's lag on a loaded machine); ``store_s``: until the store
  reports its first successful commit / journal write (health ``last_*_recovered_ns``; negative when the
  store already recovered before the fault ended, e.g. a commit that went through once committed segments
  were deleted and freed space);
- ``during``: displacement frames a watcher received while the fault lasted (the other streams go on), next
  to ``of``, the frames published meanwhile (the watcher, in this process, lags on a loaded machine), and
  ``journaled``: rows the store journaled meanwhile (from its health record);
- ``failures``: failed commit attempts + failed journal writes the store counted (health ``extra.store``);
  ``backlog_kib``: the most the store held in memory while its journal could not write;
- ``rss_mib``: the store's peak resident memory (``VmHWM``).

    python bench/store_faults.py --faults s3-down,disk-full --down-s 60
    python bench/store_faults.py --faults disk-full --down-s 5 --seconds 20

Prints a table; writes bench/results/store_faults.json.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import io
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
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))  # the exact synthetic scene of the compensation tests

from compensate_scene import SLIDE, observe, pose, site, world_corners  # noqa: E402

from bridgecam.app.supervisor import spawn, terminate, wait_listening  # noqa: E402
from bridgecam.common.net import free_port  # noqa: E402
from bridgecam.common.runtime import Message, Service  # noqa: E402
from bridgecam.common.zconfig import zenoh_config  # noqa: E402
from bridgecam.schemas import messages as m  # noqa: E402
from bridgecam.schemas.keys import Keys  # noqa: E402

FAULTS = ("s3-down", "disk-full")
ROWS_PER_FRAME = 8  # 4 targets x 2 methods
KEY, SECRET, REGION, BUCKET = "bench", "bench-secret", "us-east-1", "bridgecam"
DISK_MIB = 16


@dataclass
class StoreFaultResult:
    fault: str
    frames: int
    stored_frames: int
    lost: int
    dup: int
    corrupt: int
    recovery_s: float | None
    store_recovered_s: float | None  # end of the fault to the store's own "commits/writes again" (health)
    fault_frames: int  # frames published while the fault lasted
    during_frames: int  # displacement frames delivered to a watcher while the fault lasted
    journaled_during: int  # rows the store journaled while the fault lasted
    failures: int  # commit failures + journal failures counted by the store
    backlog_peak_bytes: int  # records held in the store's memory while the journal could not take them
    store_rss_mib: float
    store_exit: int
    events: list[str] = field(default_factory=list)  # the store's outage events (kinds)
    missing: list[int] = field(default_factory=list)


# ------------------------------------------------------------------------------------------- the lake
class _Lake:
    """Reads the displacements back: from S3 with boto3 (each object once) or from a local directory."""

    def __init__(self, root: Path | None = None, s3: Any = None, prefix: str = "") -> None:
        self.root, self.s3, self.prefix = root, s3, prefix
        self._cache: dict[str, list[tuple[int, str, str, str]]] = {}
        self.corrupt: set[str] = set()

    def _objects(self) -> Iterator[tuple[str, Callable[[], bytes]]]:
        if self.s3 is not None:
            pages = self.s3.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=self.prefix)
            for page in pages:
                for o in page.get("Contents", []):
                    k = o["Key"]
                    if "stream=displacements/" in k and k.endswith(".parquet"):
                        yield k, lambda k=k: self.s3.get_object(Bucket=BUCKET, Key=k)["Body"].read()
        elif self.root is not None and (self.root / "stream=displacements").exists():
            for p in (self.root / "stream=displacements").rglob("*.parquet"):
                yield str(p), p.read_bytes

    def rows(self) -> list[tuple[int, str, str, str]]:
        """Every stored displacement key (seq, target, unit, method); files are read once (names are unique per
        content: a compacted partition gets new names)."""
        out: list[tuple[int, str, str, str]] = []
        seen = set()
        for name, read in self._objects():
            seen.add(name)
            if name not in self._cache:
                try:
                    t = pq.read_table(io.BytesIO(read()), columns=["seq", "target_id", "unit_id", "method"])
                except Exception:
                    self.corrupt.add(name)
                    continue
                self.corrupt.discard(name)
                self._cache[name] = list(
                    zip(*(t.column(c).to_pylist() for c in ("seq", "target_id", "unit_id", "method")), strict=True)
                )
            out += self._cache[name]
        for gone in set(self._cache) - seen:
            del self._cache[gone]
        return out


# ------------------------------------------------------------------------------------------ processes
class _Procs:
    def __init__(self, work: Path, site_path: Path, store_args: list[str], env: dict[str, str]) -> None:
        self.work, self.site, self.store_args, self.env = work, site_path, store_args, env
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        (work / "logs").mkdir(parents=True, exist_ok=True)

    def start(self, name: str) -> None:
        cli = [sys.executable, "-m", "bridgecam.common.cli"]
        args = {
            "router": ["router", "--listen", self.endpoint],
            "store": ["store", str(self.site), "--connect", self.endpoint, "--commit-s", "2", "--health-period-s",
                      "0.5", *self.store_args],
            "compensate": ["compensate", str(self.site), "--connect", self.endpoint,
                           "--state-dir", str(self.work / "compensate")],
        }[name]  # fmt: skip
        with open(self.work / "logs" / f"{name}.log", "ab") as f:
            self.procs[name] = spawn([*cli, *args], stdout=f, stderr=subprocess.STDOUT, env=self.env)
        if name == "router":
            wait_listening(self.endpoint, self.procs[name])

    def peak_rss_mib(self, name: str) -> float:
        for line in Path(f"/proc/{self.procs[name].pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
        return float("nan")

    def stop_all(self) -> dict[str, int]:
        return {n: terminate(self.procs.pop(n), 120.0, n) for n in ("compensate", "store", "router") if n in self.procs}


# ---------------------------------------------------------------------------------------------- faults
class TcpProxy:
    """A TCP relay ``127.0.0.1:port`` -> ``127.0.0.1:target_port`` that can be cut, like a network path.

    :meth:`down` closes the listening socket and every relayed connection (a client sees connection reset,
    then refused), :meth:`up` listens again on the same port. Stopping an HTTP server is not enough to make
    it unreachable: its open keep-alive connections go on serving requests.
    """

    def __init__(self, target_port: int, port: int = 0) -> None:
        self.target_port = target_port
        self.port = port or free_port()
        self._lock = threading.Lock()
        self._conns: set[socket.socket] = set()
        self._listener: socket.socket | None = None

    def up(self) -> None:
        with self._lock:
            if self._listener is not None:
                return
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind(("127.0.0.1", self.port))
            srv.listen(64)
            self._listener = srv
        threading.Thread(target=self._accept, args=(srv,), daemon=True).start()

    def down(self) -> None:
        with self._lock:
            srv, self._listener = self._listener, None
            conns, self._conns = self._conns, set()
        for s in ([srv] if srv is not None else []) + list(conns):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def _accept(self, srv: socket.socket) -> None:
        while True:
            try:
                client, _ = srv.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port))
            except OSError:
                client.close()
                continue
            with self._lock:
                if self._listener is not srv:
                    client.close()
                    upstream.close()
                    return
                self._conns |= {client, upstream}
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            with contextlib.suppress(OSError):
                dst.shutdown(socket.SHUT_WR)


@contextlib.contextmanager
def s3_endpoint() -> Iterator[tuple[str, str, TcpProxy]]:
    """A moto S3 server on loopback behind a :class:`TcpProxy`: yields ``(direct_url, proxied_url, proxy)``;
    the store is given the proxied URL, readers the direct one."""
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    proxy = None
    try:
        host, port = server.get_host_and_port()
        proxy = TcpProxy(port)
        proxy.up()
        yield f"http://{host}:{port}", f"http://127.0.0.1:{proxy.port}", proxy
    finally:
        if proxy is not None:
            proxy.down()
        server.stop()


@contextlib.contextmanager
def small_disk(path: Path, size_mib: int = DISK_MIB) -> Iterator[Path]:
    """A tmpfs of ``size_mib`` mounted on ``path`` (needs root), unmounted on every exit path."""
    path.mkdir(parents=True, exist_ok=True)
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mib}m", "tmpfs", str(path)], capture_output=True)
    if p.returncode != 0:
        raise RuntimeError(f"cannot mount a tmpfs on {path} (needs root): {p.stderr.decode().strip()}")
    try:
        yield path
    finally:
        if subprocess.run(["umount", str(path)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


def fill(path: Path) -> int:
    """Write zeros to ``path`` until the filesystem is full (ENOSPC); returns the bytes written."""
    written = 0
    with open(path, "wb", buffering=0) as f:
        for chunk in (1 << 20, 1 << 12, 1):
            block = b"\0" * chunk
            while True:
                try:
                    written += f.write(block) or 0
                except OSError as exc:
                    if exc.errno != errno.ENOSPC:
                        raise
                    break
    return written


def run_store_fault(
    fault: str,
    down_s: float = 60.0,
    seconds: float | None = None,
    rate_hz: float = 50.0,
    work_dir: Path | None = None,
) -> StoreFaultResult:
    """Run one storage fault and return its figures (see the module docstring).

    ``seconds``: length of the whole stream (default ``down_s`` + 20 s); the fault starts after a third of it
    or 5 s, whichever is shorter, and lasts ``down_s``. ``work_dir``: keep the logs and data there (default a
    temporary directory, removed).
    """
    if fault not in FAULTS:
        raise ValueError(f"unknown fault {fault!r}; one of {', '.join(FAULTS)}")
    total_s = seconds if seconds is not None else down_s + 20.0
    with contextlib.ExitStack() as stack:
        if work_dir is None:
            work = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix=f"store-faults-{fault}-")))
        else:
            work = Path(work_dir)
            work.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "AWS_ACCESS_KEY_ID": KEY, "AWS_SECRET_ACCESS_KEY": SECRET, "AWS_DEFAULT_REGION": REGION}
        if fault == "s3-down":
            import boto3

            direct, url, proxy = stack.enter_context(s3_endpoint())
            s3 = boto3.client(
                "s3", endpoint_url=direct, aws_access_key_id=KEY, aws_secret_access_key=SECRET, region_name=REGION
            )
            s3.create_bucket(Bucket=BUCKET)
            lake = _Lake(s3=s3, prefix="lake/")
            store_args = ["--root", f"s3://{BUCKET}/lake", "--s3-endpoint", url, "--journal", str(work / "journal")]

            def inject(on: bool) -> None:
                proxy.down() if on else proxy.up()
        else:
            disk = stack.enter_context(small_disk(work / "disk"))
            lake = _Lake(root=disk / "lake")
            store_args = ["--root", str(disk / "lake"), "--journal", str(disk / "journal"), "--reserve-mib", "4"]
            filler = disk / "fill"

            def inject(on: bool) -> None:
                if on:
                    fill(filler)
                else:
                    filler.unlink()

        cfg = site(["A", "B"], ["P1", "P2"], also=["paper"])
        site_path = work / "site.toml"
        site_path.write_text(cfg.to_toml())
        procs = _Procs(work, site_path, store_args, env)
        try:
            for name in ("router", "store", "compensate"):
                procs.start(name)
            return _stream(fault, procs, cfg, lake, inject, total_s, down_s, rate_hz)
        finally:
            procs.stop_all()


def _stream(
    fault: str,
    procs: _Procs,
    cfg: Any,
    lake: _Lake,
    inject: Callable[[bool], None],
    total_s: float,
    down_s: float,
    rate_hz: float,
) -> StoreFaultResult:
    keys = Keys(cfg.bridge, cfg.camera.id)
    n = int(total_s * rate_hz)
    fault_at = min(n // 3, int(5 * rate_hz))
    back_at = fault_at + int(down_s * rate_hz)
    lock = threading.Lock()
    during: set[int] = set()
    state: dict[str, Any] = {"fault": False, "health": {}, "events": []}

    def on_disp(msg: Message) -> None:
        with lock:
            if state["fault"]:
                during.add(int(msg.batch.column("seq")[0].as_py()))

    def on_health(msg: Message) -> None:
        row = m.health_from_batch(msg.batch)
        with lock:
            state["health"] = row["extra"].get("store", {})

    def on_event(msg: Message) -> None:
        with lock:
            state["events"] += [k for k in msg.batch.column("kind").to_pylist() if k.startswith("store_")]

    corners_w, (R, t) = world_corners(SLIDE), pose()
    rng = np.random.default_rng(0)
    conf = zenoh_config({"connect": [procs.endpoint]}, env={})
    with Service("detect", keys, conf, instance="bench") as det, Service("watch", keys, conf) as watch:
        watch.subscribe("displacements", on_disp)
        watch.subscribe("health", on_health, key=keys.health("store"))
        watch.subscribe("events", on_event)
        threading.Thread(target=watch.run, daemon=True).start()
        pub = det.publisher("corners")
        det.wait_for_service("compensate")
        det.wait_for_service("store")
        journaled = {"start": 0, "end": 0}
        t_back = 0.0
        t_back_ns = 0
        before = set(range(min(back_at, n)))
        guard = time.monotonic() + total_s + 300.0
        recovered: dict[str, float] = {}

        def watch_recovery() -> None:
            """From the end of the fault: poll the lake until every frame published before it is there."""
            while time.monotonic() < guard:
                if before <= {r[0] for r in lake.rows()}:
                    recovered["s"] = time.monotonic() - t_back
                    return
                time.sleep(1.0)

        poller = threading.Thread(target=watch_recovery, daemon=True)

        def end_fault() -> None:
            """Lift the fault, note when, and start watching the recovery."""
            nonlocal t_back, t_back_ns
            inject(False)
            t_back = time.monotonic()
            t_back_ns = time.time_ns()
            poller.start()
            with lock:
                state["fault"] = False
                journaled["end"] = int(state["health"].get("rows_journaled", 0))

        t_next = time.monotonic()
        for seq in range(n):
            obs = observe(corners_w, R, t, seq=seq, noise_px=0.01, rng=rng)
            pub.put(m.corners_table(obs, cfg.bridge, cfg.camera.id))
            if seq == fault_at:
                with lock:
                    journaled["start"] = int(state["health"].get("rows_journaled", 0))
                    state["fault"] = True
                inject(True)
            if seq == back_at:
                end_fault()
            t_next += 1.0 / rate_hz
            time.sleep(max(0.0, t_next - time.monotonic()))
        if not t_back:  # the stream ended before the fault's end
            end_fault()
        while poller.is_alive():  # ends when recovered, or at the (generous) hang guard
            poller.join(0.5)
        recovery = recovered.get("s")
        want = n * ROWS_PER_FRAME
        while time.monotonic() < guard and len(set(lake.rows())) < want:
            time.sleep(0.5)
        rss = procs.peak_rss_mib("store")
        with lock:
            health = dict(state["health"])
        watch.stop()
    codes = procs.stop_all()
    rows = lake.rows()
    seqs = {r[0] for r in rows}
    failures = int(health.get("commit_failures", 0)) + int(health.get("journal_failures", 0))
    back_ns = max(int(health.get("last_commit_recovered_ns", 0)), int(health.get("last_journal_recovered_ns", 0)))
    return StoreFaultResult(
        fault=fault,
        frames=n,
        stored_frames=len(seqs & set(range(n))),
        lost=n - len(seqs & set(range(n))),
        dup=len(rows) - len(set(rows)),
        corrupt=len(lake.corrupt),
        recovery_s=recovery,
        store_recovered_s=(back_ns - t_back_ns) / 1e9 if back_ns else None,
        fault_frames=min(back_at, n) - fault_at,
        during_frames=len(during),
        journaled_during=journaled["end"] - journaled["start"],
        failures=failures,
        backlog_peak_bytes=int(health.get("backlog_peak_bytes", 0)),
        store_rss_mib=rss,
        store_exit=codes.get("store", -1),
        events=sorted(set(state["events"])),
        missing=sorted(set(range(n)) - seqs)[:10],
    )


HEADER = (
    f"{'fault':10} {'frames':>7} {'lost':>5} {'dup':>5} {'corrupt':>7} {'recovery_s':>10} {'store_s':>7} {'during':>7} {'of':>5} "
    f"{'journaled':>9} {'failures':>8} {'backlog_kib':>11} {'rss_mib':>8}"
)


def table_line(r: StoreFaultResult) -> str:
    rec = f"{r.recovery_s:10.2f}" if r.recovery_s is not None else f"{'-':>10}"
    rec += f" {r.store_recovered_s:7.2f}" if r.store_recovered_s is not None else f" {'-':>7}"
    miss = f"  missing {r.missing}" if r.missing else ""
    return (
        f"{r.fault:10} {r.frames:7d} {r.lost:5d} {r.dup:5d} {r.corrupt:7d} {rec} {r.during_frames:7d} {r.fault_frames:5d} "
        f"{r.journaled_during:9d} {r.failures:8d} {r.backlog_peak_bytes / 1024:11.0f} {r.store_rss_mib:8.1f}{miss}"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--faults", default=",".join(FAULTS))
    p.add_argument("--down-s", type=float, default=60.0, help="how long the fault lasts")
    p.add_argument("--seconds", type=float, default=None, help="length of the stream (default down-s + 20)")
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--out", default=str(HERE / "results" / "store_faults.json"))
    p.add_argument("--work", default=None, help="keep logs and data under this directory")
    a = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))  # unwind: stop, unmount
    results = []
    print(HEADER, flush=True)
    for f in a.faults.split(","):
        work = Path(a.work) / f if a.work else None
        r = run_store_fault(f, a.down_s, a.seconds, a.rate_hz, work)
        results.append(r)
        print(table_line(r), flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"args": vars(a), "results": [asdict(r) for r in results]}, indent=2))
    return 0 if all(r.lost == 0 and r.dup == 0 and r.corrupt == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
