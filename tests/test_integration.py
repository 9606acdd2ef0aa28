"""The system as users run it: a router and the services as real processes on loopback, real Parquet read back by
DuckDB, a real .rrd read back by rerun's own reader. No mocks."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import duckdb
import numpy as np
import polars as pl
import pytest
import zenoh

from bridgecam.app.supervisor import spawn, terminate
from bridgecam.common.net import free_port
from bridgecam.common.zconfig import zenoh_config
from bridgecam.schemas.site import load_site, parse_site
from bridgecam.sim.export import export_scenario

pytestmark = pytest.mark.timeout(1800)  # hang guard; a loaded machine is slow, not broken

PY = sys.executable


def wait_until(pred, timeout_s: float = 600.0, step_s: float = 0.2) -> bool:  # type: ignore[no-untyped-def]
    """Poll a condition; the timeout is a hang guard for a loaded machine, not a readiness deadline."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


ENV = {**os.environ, "CI": "1", "BRIDGECAM_LOG": "INFO"}


def _bc(*args: str, timeout: float = 1200, check: bool = True) -> subprocess.CompletedProcess[str]:
    p = subprocess.run(
        [PY, "-m", "bridgecam.common.cli", *args], capture_output=True, text=True, timeout=timeout, env=ENV
    )
    if check and p.returncode != 0:
        raise AssertionError(
            f"bridgecam {' '.join(args)} exited {p.returncode}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
        )
    return p


def _displacements(root: Path):
    return duckdb.sql(
        f"select * from read_parquet('{root}/stream=displacements/**/*.parquet', hive_partitioning=true)"
    ).pl()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Eight frames of the bridge model exported as PNGs, with a folder-source site config."""
    out = tmp_path_factory.mktemp("rec")
    export_scenario("bridge-model", out / "frames", frames=8)
    site = load_site(out / "frames" / "site.toml")
    data = site.model_dump(mode="json", exclude_none=True)
    data["source"] = {"kind": "folder", "path": str(out / "frames"), "pace": "fast"}
    data["compensation"]["also_compute"] = ["paper"]
    (out / "site.toml").write_text(parse_site(data).to_toml())
    return out


def _run_site(site: Path, work: Path, *extra: str) -> Path:
    port = free_port()
    _bc(
        "run",
        str(site),
        "--router",
        f"tcp/127.0.0.1:{port}",
        "--exit-when-done",
        "--root",
        str(work / "store"),
        "--sink",
        f"rrd:{work / 'view.rrd'}",
        "--logs",
        str(work / "logs"),
        *extra,
    )
    return work / "store"


def test_demo_runs_router_and_five_services_and_accounts_for_every_frame(tmp_path: Path) -> None:
    p = _bc("demo", "--seconds", "1", "--out", str(tmp_path / "demo"))
    assert "60 of 60 frames processed, 0 lost, 0 duplicate rows" in p.stdout, p.stdout
    df = _displacements(tmp_path / "demo" / "store")
    # every frame, target and method exactly once
    assert df.height == 60 * 5 * 3
    assert df.group_by(["seq", "target_id", "unit_id", "method"]).len()["len"].max() == 1
    assert sorted(df["seq"].unique().to_list()) == list(range(60))
    assert set(df["method"].to_list()) == {"full_pose", "paper", "none"}
    meas = df.filter((pl.col("role") == "measuring") & (pl.col("method") == "full_pose"))
    raw = df.filter((pl.col("role") == "measuring") & (pl.col("method") == "none"))
    assert meas["sigma_dx_mm"].abs().max() < 1.0
    assert meas["dx_mm"].is_finite().all() and raw["dx_mm"].std() > 0
    # the .rrd passes rerun's own reader and holds the image, corner and series entities
    import rerun as rr

    rrd = tmp_path / "demo" / "bridgecam.rrd"
    reader = rr.chunk.RrdReader(str(rrd))
    cols = " ".join(str(c) for c in reader.store().schema())
    assert "EncodedImage" in cols or "Image" in cols
    assert "Points2D" in cols and "Scalars" in cols
    verify = subprocess.run([str(Path(PY).parent / "rerun"), "rrd", "verify", str(rrd)], capture_output=True, env=ENV)
    assert verify.returncode == 0, verify.stderr


def test_region_of_interest_mode_gives_the_same_displacements_as_full_frames(recorded: Path, tmp_path: Path) -> None:
    full = _displacements(_run_site(recorded / "site.toml", tmp_path / "full"))
    roi = _displacements(_run_site(recorded / "site.toml", tmp_path / "roi", "--roi"))
    key = ["seq", "target_id", "unit_id", "method"]
    full = full.sort(key)
    roi = roi.sort(key)
    assert full.height == roi.height == 8 * 5 * 2
    assert full.select(key).equals(roi.select(key))
    for col in ("dx_mm", "dy_mm", "raw_dx_mm", "raw_dy_mm"):
        np.testing.assert_allclose(roi[col].to_numpy(), full[col].to_numpy(), atol=1e-4, equal_nan=True)


def test_pier_and_central_routers_linked_carry_regions_of_interest_to_the_central_services(
    recorded: Path, tmp_path: Path
) -> None:
    pier, central = free_port(), free_port()
    site = str(recorded / "site.toml")
    logs = tmp_path / "logs"
    logs.mkdir()
    procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(name: str, *args: str) -> None:
        with open(logs / f"{name}.log", "wb") as f:
            procs[name] = spawn([PY, "-m", "bridgecam.common.cli", *args], stdout=f, stderr=subprocess.STDOUT, env=ENV)

    try:
        start("router-central", "router", "--listen", f"tcp/127.0.0.1:{central}")
        start("router-pier", "router", "--listen", f"tcp/127.0.0.1:{pier}", "--connect", f"tcp/127.0.0.1:{central}")
        # no waiting here: every client waits for its router with zenoh's own retry (DESIGN.md rule 14)
        c = ["--connect", f"tcp/127.0.0.1:{central}"]
        start("store", "store", site, *c, "--root", str(tmp_path / "store"), "--commit-s", "1")
        start("compensate", "compensate", site, *c, "--state-dir", str(tmp_path / "compensate"))
        start("detect", "detect", site, *c)
        # readiness: compensate and the store subscribed (their tokens come after their subscriptions). detect
        # does not wait for compensate, and a compensate that joined after detect's first corners missed them
        # although they were in detect's cache (zenoh-ext history of a late joiner; seen once in a fresh clone)
        with zenoh.open(zenoh_config({"connect": [f"tcp/127.0.0.1:{central}"]}, env={})) as z:
            for service in ("compensate", "store"):
                key = f"bridgecam/sim/cam0/@live/{service}/**"
                assert wait_until(lambda k=key: bool(list(z.liveliness().get(k, timeout=2.0)))), service
        start("capture", "capture", site, "--connect", f"tcp/127.0.0.1:{pier}", "--roi")
        assert procs["capture"].wait(timeout=900) == 0
        # the store's history queryable answers over Zenoh (through the central router), journal tail included

        def query() -> subprocess.CompletedProcess[str]:
            return _bc(
                "query",
                "--bridge",
                "sim",
                "--stream",
                "displacements",
                "--target",
                "T3",
                "--format",
                "csv",
                "--output",
                str(tmp_path / "h.csv"),
                "--connect",
                f"tcp/127.0.0.1:{central}",
                check=False,
            )

        assert wait_until(lambda: query().returncode == 0 and pl.read_csv(tmp_path / "h.csv").height == 8 * 2)
        hist = pl.read_csv(tmp_path / "h.csv")
        assert set(hist["target_id"].to_list()) == {"T3"} and hist.height == 8 * 2
    finally:
        for name in ("capture", "detect", "compensate", "store", "router-pier", "router-central"):
            p = procs.get(name)
            if p is not None:
                terminate(p, 60.0, name)
    for name in ("detect", "compensate", "store"):
        assert procs[name].returncode == 0, (logs / f"{name}.log").read_text()[-3000:]
    df = _displacements(tmp_path / "store")
    assert sorted(df["seq"].unique().to_list()) == list(range(8))
    assert df.group_by(["seq", "target_id", "unit_id", "method"]).len()["len"].max() == 1


def test_a_crashed_service_is_restarted_and_the_restart_is_stored_as_an_event(recorded: Path, tmp_path: Path) -> None:
    port = free_port()
    logs = tmp_path / "logs"
    proc = subprocess.Popen(
        [
            PY,
            "-m",
            "bridgecam.common.cli",
            "run",
            str(recorded / "site.toml"),
            "--router",
            f"tcp/127.0.0.1:{port}",
            "--root",
            str(tmp_path / "store"),
            "--sink",
            f"rrd:{tmp_path / 'v.rrd'}",
            "--logs",
            str(logs),
            "--pace",
            "realtime",
            "--no-view",
        ],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )

    def compensate_pids() -> list[int]:
        out = subprocess.run(
            ["pgrep", "-f", f"bridgecam.common.cli compensate {recorded / 'site.toml'}"], capture_output=True, text=True
        )
        return [int(x) for x in out.stdout.split()]

    def has_restart_event() -> bool:
        try:
            ev = duckdb.sql(
                f"select kind, subject from read_parquet('{tmp_path}/store/stream=events/**/*.parquet', "
                f"hive_partitioning=true)"
            ).fetchall()
        except duckdb.Error:
            return False
        return ("service_restarted", "compensate") in ev

    try:
        assert wait_until(lambda: bool(compensate_pids())), "compensate never started"
        (pid,) = compensate_pids()
        os.kill(pid, signal.SIGKILL)
        assert wait_until(lambda: compensate_pids() not in ([], [pid]))  # restarted as a new process
        assert wait_until(has_restart_event)  # committed by the store (it commits every 10 s)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out[-3000:]
    ev = duckdb.sql(
        f"select kind, subject, message from read_parquet('{tmp_path}/store/stream=events/**/*.parquet', "
        f"hive_partitioning=true)"
    ).fetchall()
    restarts = [e for e in ev if e[0] == "service_restarted" and e[1] == "compensate"]
    assert restarts, ev


def test_process_offline_writes_the_same_numbers_as_the_services(recorded: Path, tmp_path: Path) -> None:
    _bc("process", str(recorded / "site.toml"), "--source", str(recorded / "frames"), "--out", str(tmp_path / "off"))
    off = pl.read_parquet(tmp_path / "off" / "displacements.parquet")
    live = _displacements(_run_site(recorded / "site.toml", tmp_path / "live"))
    key = ["seq", "target_id", "unit_id", "method"]
    off = off.sort(key)
    live = live.sort(key)
    assert off.height == live.height == 8 * 5 * 2
    np.testing.assert_allclose(off["dx_mm"].to_numpy(), live["dx_mm"].to_numpy(), atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(off["dy_mm"].to_numpy(), live["dy_mm"].to_numpy(), atol=1e-9, equal_nan=True)


def test_process_counts_and_reports_a_corrupt_frame_and_keeps_going(recorded: Path, tmp_path: Path) -> None:
    import shutil

    frames = tmp_path / "frames"
    shutil.copytree(recorded / "frames", frames)
    pngs = sorted(frames.glob("*.png"))
    pngs[3].write_bytes(pngs[3].read_bytes()[:200])  # truncated file
    (frames / "frame_000004.png").write_bytes(b"not an image at all")
    p = _bc("process", str(recorded / "site.toml"), "--source", str(frames), "--out", str(tmp_path / "o"))
    assert "2 rejected" in p.stdout, p.stdout
    ev = pl.read_parquet(tmp_path / "o" / "events.parquet")
    bad = ev.filter(pl.col("kind") == "bad_frame")
    assert bad.height == 2 and "corrupt or truncated" in bad["message"][0]
    disp = pl.read_parquet(tmp_path / "o" / "displacements.parquet")
    assert sorted(disp["seq"].unique().to_list()) == [0, 1, 2, 5, 6, 7]  # the others are kept, none invented


def test_detect_service_rejects_bad_frames_counts_them_and_keeps_working(recorded: Path, tmp_path: Path) -> None:
    import threading

    import cv2

    from bridgecam.common.runtime import Service
    from bridgecam.common.zconfig import zenoh_config
    from bridgecam.schemas import messages as m
    from bridgecam.schemas.keys import Keys

    site = load_site(recorded / "site.toml")
    ep = f"tcp/127.0.0.1:{free_port()}"
    logs = tmp_path / "logs"
    logs.mkdir()
    procs = []
    for name, args in (
        ("router", ["router", "--listen", ep]),
        ("detect", ["detect", str(recorded / "site.toml"), "--connect", ep]),
    ):
        with open(logs / f"{name}.log", "wb") as f:
            procs.append(spawn([PY, "-m", "bridgecam.common.cli", *args], stdout=f, stderr=subprocess.STDOUT, env=ENV))
    events: list[m.Event] = []
    corners: list[int] = []
    lock = threading.Lock()
    imgs = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted((recorded / "frames").glob("*.png"))[:2]]
    try:
        with Service("tester", Keys(site.bridge, site.camera.id), zenoh_config({"connect": [ep]})) as svc:

            def on_events(msg: object) -> None:
                with lock:
                    events.extend(m.events_from_table(msg.batch))  # type: ignore[attr-defined]

            def on_corners(msg: object) -> None:
                with lock:
                    corners.append(m.observations_from_table(msg.batch).seq)  # type: ignore[attr-defined]

            svc.subscribe("events", on_events)
            svc.subscribe("corners", on_corners)
            pub = svc.publisher("frames")
            raw = svc.session.declare_publisher(svc.keys.frames)
            state = {"step": 0, "t": time.monotonic()}

            def loop() -> bool:
                if state["step"] == 0:
                    assert svc.wait_for_service("detect") and pub.wait_matching()
                    pub.put(m.frame_batch(imgs[0], 0, 0, "cam0"))
                    pub.put(m.frame_batch(np.zeros((100, 120), np.uint8), 1, 1, "cam0"))  # wrong size
                    raw.put(b"\x00garbage that is not an Arrow stream")  # not a message at all
                    pub.put(m.frame_batch(imgs[1], 2, 2, "cam0"))
                state["step"] += 1
                with lock:
                    done = 2 in corners and sum(e.kind == "rejected_message" for e in events) >= 2
                if done or time.monotonic() - state["t"] > 180:  # hang guard
                    return False
                time.sleep(0.05)
                return True

            svc.run(loop)
            raw.undeclare()
    finally:
        for p in procs[::-1]:
            terminate(p, 60.0)
    rejected = [e for e in events if e.kind == "rejected_message"]
    assert any("120x100" in e.message for e in rejected), rejected
    assert len(rejected) >= 2
    assert corners[:1] == [0] and 2 in corners and 1 not in corners  # the good frames before and after
    assert procs[1].returncode == 0


def test_the_whole_pipeline_stores_into_s3_compatible_object_storage(recorded: Path, tmp_path: Path) -> None:
    import boto3
    import moto.server as moto_server

    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    try:
        host, port = server.get_host_and_port()
        url = f"http://{host}:{port}"
        creds = {"AWS_ACCESS_KEY_ID": "k", "AWS_SECRET_ACCESS_KEY": "s", "AWS_DEFAULT_REGION": "us-east-1"}
        s3 = boto3.client(
            "s3", endpoint_url=url, region_name="us-east-1", aws_access_key_id="k", aws_secret_access_key="s"
        )
        s3.create_bucket(Bucket="bridgecam")
        env = {**ENV, **creds}
        p = subprocess.run(
            [PY, "-m", "bridgecam.common.cli", "run", str(recorded / "site.toml"), "--router", f"tcp/127.0.0.1:{free_port()}",
             "--exit-when-done", "--root", "s3://bridgecam/prod", "--s3-endpoint", url, "--no-view",
             "--logs", str(tmp_path / "logs")],
            capture_output=True, text=True, timeout=1200, env=env,
        )  # fmt: skip
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
        keys = [o["Key"] for o in s3.list_objects_v2(Bucket="bridgecam", Prefix="prod/")["Contents"]]
        assert any("stream=displacements/bridge=sim/camera=cam0/date=" in k and k.endswith(".parquet") for k in keys)
        import pyarrow.fs as pafs

        from bridgecam.store.history import query_history

        fs = pafs.S3FileSystem(access_key="k", secret_key="s", endpoint_override=url, scheme="http", region="us-east-1")
        table = query_history("bridgecam/prod", fs, "displacements", "sim", "cam0")
        assert table.num_rows == 8 * 5 * 2
        assert sorted(set(table.column("seq").to_pylist())) == list(range(8))
    finally:
        server.stop()
