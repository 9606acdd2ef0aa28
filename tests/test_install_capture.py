"""A pier install: ``services/capture`` alone in a fresh virtual environment runs ``bridgecam capture`` on an image
folder against a real router, without numba, scipy, rerun, polars or any other central-host package.

The environment is built by ``deploy/install.py capture`` (``pip install ./services/capture ./services/common
./schemas``) from the same files a pier host gets; pip takes the wheels of numpy, OpenCV, pyarrow, pydantic and
Zenoh from its cache where ``make test`` already fetched them.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh
from zenoh_fixtures import REPO, RouterProcess, client_config

from bridgecam.schemas import messages
from bridgecam.schemas.codec import decode
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.site import load_site, parse_site
from bridgecam.sim.export import export_scenario

# building a fresh environment with pip takes minutes on a busy machine: a condition (pip done), not a deadline
pytestmark = pytest.mark.timeout(1800)

HEAVY = ("numba", "llvmlite", "scipy", "rerun", "polars", "duckdb", "bridgecam.sim", "bridgecam.detect")
N_FRAMES = 4


@pytest.fixture(scope="module")
def capture_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    venv = tmp_path_factory.mktemp("pier") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    p = subprocess.run(
        [sys.executable, str(REPO / "deploy" / "install.py"), "capture", "--python", str(py), "--quiet"],
        capture_output=True,
        text=True,
        timeout=900,
        env=_clean_env(),
    )
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return venv


def _clean_env() -> dict[str, str]:
    """The environment without this test run's interpreter paths, so the new venv sees only its own packages."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV") and "BRIDGECAM" not in k}


def test_the_capture_install_holds_none_of_the_central_packages(capture_venv: Path) -> None:
    probe = "import importlib.util as u, sys; print(' '.join(m for m in sys.argv[1:] if u.find_spec(m)))"
    p = subprocess.run(
        [str(capture_venv / "bin" / "python"), "-c", probe, *HEAVY],
        capture_output=True,
        text=True,
        env=_clean_env(),
        cwd=capture_venv,
        check=True,
    )
    assert p.stdout.split() == []
    # ...and its `bridgecam` command knows capture and router, and says where the others come from
    bc = str(capture_venv / "bin" / "bridgecam")
    p = subprocess.run([bc, "detect", "site.toml"], capture_output=True, text=True, env=_clean_env(), cwd=capture_venv)
    assert p.returncode == 2 and "pip install ./services/detect" in p.stderr


def test_the_capture_install_publishes_an_image_folder_through_a_router(capture_venv: Path, tmp_path: Path) -> None:
    frames = export_scenario("bridge-model", tmp_path / "frames", frames=N_FRAMES)
    data = load_site(frames / "site.toml").model_dump(mode="json", exclude_none=True)
    data["source"] = {"kind": "folder", "path": str(frames), "pace": "fast"}
    site = parse_site(data)
    (tmp_path / "site.toml").write_text(site.to_toml())
    keys = Keys(site.bridge, site.camera.id)

    router = RouterProcess().start()
    got: list[int] = []
    finished = threading.Event()
    try:
        with zenoh.open(client_config(router.endpoint)) as session:

            def on_frame(sample: zenoh.Sample) -> None:
                got.append(messages.frame_info(decode(bytes(sample.payload.to_bytes()), "frame").batch).seq)

            def on_event(sample: zenoh.Sample) -> None:
                events = messages.events_from_table(decode(bytes(sample.payload.to_bytes()), "events").batch)
                if any(e.kind == "source_finished" for e in events):
                    finished.set()

            with (
                session.declare_subscriber(keys.stream("frames"), on_frame),
                session.declare_subscriber(keys.stream("events"), on_event),
            ):
                p = subprocess.run(
                    [
                        str(capture_venv / "bin" / "bridgecam"),
                        "capture",
                        str(tmp_path / "site.toml"),
                        "--connect",
                        router.endpoint,
                        "--wait-detect-s",
                        "0",
                        "--thumbnail-hz",
                        "0",
                    ],
                    capture_output=True,
                    text=True,
                    timeout=300,
                    env=_clean_env(),
                    cwd=tmp_path,
                )
                assert p.returncode == 0, p.stderr[-3000:]
                assert finished.wait(60), "no source_finished event from the capture service"
    finally:
        router.stop()
    assert sorted(got) == list(range(N_FRAMES))
