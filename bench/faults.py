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
best-effort subscriber 10x too slow beside the store). The pier-central link cut, the store's disk full and
an S3 outage are not in this matrix yet.

    python bench/faults.py                    # all faults, 20 s each
    python bench/faults.py --faults kill-store --seconds 10

Prints a table; writes bench/results/faults.json.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))  # the exact synthetic scene of the compensation tests

from compensate_scene import SLIDE, observe, pose, site, world_corners  # noqa: E402

from bridgecam.app.supervisor import spawn, terminate, wait_listening  # noqa: E402
from bridgecam.common.net import free_port  # noqa: E402
from bridgecam.common.runtime import Message, Service, best_effort  # noqa: E402
from bridgecam.common.zconfig import zenoh_config  # noqa: E402
from bridgecam.schemas import messages as m  # noqa: E402
from bridgecam.schemas.keys import Keys  # noqa: E402

FAULTS = ("none", "kill-compensate", "kill-store", "kill-router", "router-down", "slow-view")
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--faults", default=",".join(FAULTS))
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--down-s", type=float, default=10.0)
    p.add_argument("--out", default=str(HERE / "results" / "faults.json"))
    a = p.parse_args(argv)
    results = []
    print(f"{'fault':16} {'frames':>7} {'stored':>7} {'lost':>5} {'dup':>5} {'recovery_s':>10}")
    for f in a.faults.split(","):
        r = run_fault(f, a.seconds, a.rate_hz, a.down_s)
        results.append(r)
        rec = f"{r.recovery_s:10.2f}" if r.recovery_s is not None else f"{'-':>10}"
        miss = f"  missing {r.missing}" if r.missing else ""
        print(f"{r.fault:16} {r.frames:7d} {r.stored_frames:7d} {r.lost:5d} {r.dup:5d} {rec}{miss}", flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"args": vars(a), "results": [asdict(r) for r in results]}, indent=2))
    return 0 if all(r.lost == 0 and r.dup == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
