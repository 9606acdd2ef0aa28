"""No orphans (issue 10): what ``bridgecam demo`` and ``bridgecam run`` start dies with them — on SIGINT and
SIGTERM (a clean stop in pipeline order) and on SIGKILL of the parent (PR_SET_PDEATHSIG in each child)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bridgecam.common.net import free_port
from bridgecam.schemas.site import load_site, parse_site
from bridgecam.sim.export import export_scenario

pytestmark = pytest.mark.timeout(300)

PY = sys.executable
ENV = {**os.environ, "CI": "1"}


def wait_until(pred, timeout_s: float = 180.0, step_s: float = 0.1) -> bool:  # type: ignore[no-untyped-def]
    """Poll a condition; the timeout is a hang guard for a loaded machine, not a readiness deadline."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


def children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(x) for x in out.stdout.split()]


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie waiting for a reaper that is not ours counts as dead)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state not in ("Z", "X")


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("orphans")
    export_scenario("bridge-model", out / "frames", frames=4)
    data = load_site(out / "frames" / "site.toml").model_dump(mode="json", exclude_none=True)
    data["source"] = {"kind": "folder", "path": str(out / "frames"), "pace": "realtime"}
    (out / "site.toml").write_text(parse_site(data).to_toml())
    return out / "site.toml"


def _run(site: Path, tmp: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [PY, "-m", "bridgecam.common.cli", "run", str(site), "--router", f"tcp/127.0.0.1:{free_port()}",
         "--root", str(tmp / "store"), "--logs", str(tmp / "logs"), "--sink", f"rrd:{tmp / 'v.rrd'}"],
        env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


def default_sigint() -> None:
    """In the child before exec: SIGINT to its default, which Python turns into KeyboardInterrupt. A test run
    from a shell's background job inherits SIGINT ignored (POSIX, without job control), and a Python process that
    starts with SIGINT ignored keeps ignoring it: such a demo ran to its end and exited 0."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _demo(tmp: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [PY, "-m", "bridgecam.common.cli", "demo", "--seconds", "20", "--out", str(tmp / "demo")],
        env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=default_sigint,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("command", "sig"),
    [("run", signal.SIGKILL), ("run", signal.SIGTERM), ("demo", signal.SIGINT), ("demo", signal.SIGKILL)],
)
def test_no_child_survives_its_parent(site: Path, tmp_path: Path, command: str, sig: signal.Signals) -> None:
    parent = _run(site, tmp_path) if command == "run" else _demo(tmp_path)
    try:
        # router + store + view + compensate + detect (+ capture): wait until they all run
        assert wait_until(lambda: len(children(parent.pid)) >= 5 or parent.poll() is not None)
        assert parent.poll() is None, "the parent exited early"
        kids = children(parent.pid)
        os.kill(parent.pid, sig)
        parent.wait(timeout=180)
        assert wait_until(lambda: not any(alive(k) for k in kids)), [k for k in kids if alive(k)]
        if sig == signal.SIGINT:
            assert parent.returncode != 0  # the demo was interrupted: not a success
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        for k in children(parent.pid):
            os.kill(k, signal.SIGKILL)
