"""Operating figures: how fast `status` sees a killed service, how fast an alarm reaches a webhook, and what
`bridgecam report` costs (time, peak memory) as the period grows.

1. **down detection**: a router and an example service (real processes); a :class:`StatusMonitor` in this process;
   the service is killed with SIGKILL and the time until the board shows it ``down`` is measured (``--kills``
   times).
2. **alarm -> webhook**: a router and ``bridgecam notify`` (real processes), a local HTTP server in this process;
   alarm events are published one by one and the time from publication to the webhook's receipt is measured.
3. **report cost**: lakes of one target at 50 Hz (two modes + noise) of growing length, written with the store's
   ParquetSink; ``build_report`` is timed and its peak RSS (``ru_maxrss`` of a child process) recorded.

    .venv/bin/python bench/operate.py [--kills 5] [--alarms 20] [--hours 0.5 2 4]

Prints tables and writes bench/results/operate.json.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from zenoh_fixtures import RouterProcess, client_config, subprocess_env  # noqa: E402

from bridgecam.common.runtime import Service  # noqa: E402
from bridgecam.common.status import StatusBoard, StatusMonitor  # noqa: E402
from bridgecam.schemas.keys import Keys  # noqa: E402
from bridgecam.schemas.messages import Event  # noqa: E402

RESULTS = REPO / "bench" / "results" / "operate.json"


def _wait(cond, timeout_s: float = 60.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met")
        time.sleep(0.002)


def down_detection(kills: int) -> list[float]:
    router = RouterProcess().start()
    out = []
    try:
        with zenoh.open(client_config(router.endpoint)) as session:
            board = StatusBoard()
            StatusMonitor(session, board).start()
            for k in range(kills):
                inst = f"victim-{k}"
                proc = subprocess.Popen(
                    [
                        sys.executable,
                        str(REPO / "tests" / "example_service.py"),
                        "--connect",
                        router.endpoint,
                        "--instance",
                        inst,
                        "--health-period-s",
                        "0.5",
                    ],
                    env=subprocess_env(),
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )

                def state(inst: str = inst) -> str | None:
                    rows = [r for r in board.snapshot()["services"] if r["instance"] == inst]
                    return rows[0]["state"] if rows else None

                _wait(lambda: state() == "up")
                t0 = time.monotonic()
                proc.send_signal(signal.SIGKILL)
                _wait(lambda: state() == "down")
                out.append(time.monotonic() - t0)
                proc.wait(10)
    finally:
        router.stop()
    return out


def alarm_latency(n: int) -> list[float]:
    received: dict[str, float] = {}
    lock = threading.Lock()

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self) -> None:
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            with lock:
                received.setdefault(body["message"], time.monotonic())
            self.send_response(200)
            self.send_header("Content-Length", "0")
            self.end_headers()

        def log_message(self, *args: object) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/hook"
    router = RouterProcess().start()
    tmp = Path(tempfile.mkdtemp(prefix="bench-notify-"))
    site = tmp / "site.toml"
    site.write_text(
        'bridge = "b01"\n[camera]\nfocal_length_mm = 50\npixel_pitch_um = 3.45\nwidth_px = 640\nheight_px = 480\n'
        'tilt_deg = 2\n[[targets]]\nid = "R1"\nrole = "reference"\ndistance_m = 10\n[[targets]]\nid = "R2"\n'
        'role = "reference"\ndistance_m = 50\n[[units]]\nid = "U1"\nreferences = ["R1", "R2"]\n'
        f'[notify]\nwebhooks = ["{url}"]\n'
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bridgecam.common.cli",
            "notify",
            str(site),
            "--connect",
            router.endpoint,
            "--state-dir",
            str(tmp / "state"),
        ],
        env=subprocess_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    sent: dict[str, float] = {}
    try:
        with Service("compensate", Keys("b01", "cam0"), client_config(router.endpoint), instance="bench") as comp:
            _wait(lambda: bool(list(comp.session.liveliness().get("bridgecam/b01/cam0/@live/notify/*", timeout=1.0))))
            for k in range(n):
                text = f"|d| = {4 + k * 0.01:.2f} mm exceeds 4 mm (bench {k})"
                with lock:
                    sent[text] = time.monotonic()
                comp._publish_events([Event("alarm_displacement", f"T{k}", text, "alarm", k, time.time_ns())])
                _wait(lambda text=text: text in received, 30.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        router.stop()
        server.shutdown()
    return [received[m] - sent[m] for m in sent]


_REPORT_CHILD = r"""
import json, resource, sys, time
from pathlib import Path
from bridgecam.app.report import build_report
root, t0, t1, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4])
s = time.monotonic()
reps = build_report(root, "b01", t0, t1, out, window_s=600.0)
print(json.dumps({"seconds": time.monotonic() - s, "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "modes_hz": reps["M1"].modes_hz}))
"""


def report_cost(hours: list[float]) -> list[dict[str, float]]:
    import pyarrow as pa

    from bridgecam.schemas import messages
    from bridgecam.store.parquet_sink import ParquetSink

    fs_hz, t0 = 50.0, 1_797_292_800 * 10**9
    out = []
    for h in hours:
        tmp = Path(tempfile.mkdtemp(prefix="bench-report-"))
        sink = ParquetSink(tmp / "store")
        rng = np.random.default_rng(1)
        n_total = int(h * 3600 * fs_hz)
        chunk = int(600 * fs_hz)
        for start in range(0, n_total, chunk):
            k = np.arange(start, min(start + chunk, n_total))
            t = k / fs_hz
            dy = np.sin(2 * np.pi * 1.7 * t) + 0.4 * np.sin(2 * np.pi * 4.3 * t) + rng.normal(0, 0.1, k.size)
            n = k.size
            cols = {
                "bridge": ["b01"] * n,
                "camera": ["cam0"] * n,
                "seq": k,
                "t_capture_ns": t0 + (k * 20_000_000),
                "target_id": ["M1"] * n,
                "unit_id": ["U1"] * n,
                "role": ["measuring"] * n,
                "method": ["full_pose"] * n,
                "raw_dx_mm": dy * 0.1,
                "raw_dy_mm": dy,
                "dx_mm": dy * 0.1,
                "dy_mm": dy,
                "dz_mm": np.full(n, np.nan),
                "sigma_dx_mm": np.full(n, 0.02),
                "sigma_dy_mm": np.full(n, 0.03),
                "scale_x_mm_per_px": np.full(n, 0.5),
                "scale_y_mm_per_px": np.full(n, 0.5),
                "flags": np.zeros(n, np.int32),
                "t_compute_ns": np.zeros(n, np.int64),
            }
            sink.commit_table(pa.table(cols, schema=messages.DISPLACEMENTS), "displacements", "b01/cam0/compensate-0")
        t1 = t0 + n_total * 20_000_000
        p = subprocess.run(
            [sys.executable, "-c", _REPORT_CHILD, str(tmp / "store"), str(t0), str(t1), str(tmp / "report")],
            env=subprocess_env(),
            capture_output=True,
            text=True,
            check=True,
        )
        row = json.loads(p.stdout.strip().splitlines()[-1])
        row.update(hours=h, rows=n_total, rows_per_s=n_total / row["seconds"])
        out.append(row)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=5)
    ap.add_argument("--alarms", type=int, default=20)
    ap.add_argument("--hours", type=float, nargs="*", default=[0.5, 2.0, 4.0])
    args = ap.parse_args()
    results: dict[str, object] = {}
    down = down_detection(args.kills)
    results["status_down_s"] = down
    print(
        f"status: SIGKILL -> 'down' on the board, {len(down)} kills: "
        f"median {np.median(down):.3f} s, max {max(down):.3f} s"
    )
    lat = alarm_latency(args.alarms)
    results["alarm_to_webhook_s"] = lat
    print(
        f"notify: alarm event published -> webhook received, {len(lat)} alarms: "
        f"median {1e3 * np.median(lat):.1f} ms, p95 {1e3 * np.percentile(lat, 95):.1f} ms, max {1e3 * max(lat):.1f} ms"
    )
    rep = report_cost(args.hours)
    results["report"] = rep
    print(f"{'period (h)':>10} {'rows':>10} {'seconds':>8} {'rows/s':>9} {'peak RSS (MB)':>14}  modes (Hz)")
    for r in rep:
        print(
            f"{r['hours']:>10g} {r['rows']:>10d} {r['seconds']:>8.1f} {r['rows_per_s']:>9.0f} {r['max_rss_mb']:>14.0f}  "
            + ", ".join(f"{m:.3f}" for m in r["modes_hz"])
        )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=1))
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
