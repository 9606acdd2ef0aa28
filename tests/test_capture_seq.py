"""A live camera's frame numbers keep rising across restarts of capture (services/capture/seqstate.py).

A frame's seq is part of every record's logical identity; detect and the store drop a second record of the
same identity as a copy. A camera counts from 0 in each process, so without the persisted numbering a restarted
capture's new frames would all be dropped as copies of old ones until the count passed the old one."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from zenoh_fixtures import subprocess_env, wait_until

from bridgecam.capture.producer import Producer
from bridgecam.capture.seqstate import SeqReserve, SeqStateError, seq_state_path
from bridgecam.common.runtime import Message, Service
from bridgecam.common.svcargs import EXIT_CONFIG
from bridgecam.common.zconfig import zenoh_config
from bridgecam.schemas.keys import Keys
from bridgecam.schemas.site import load_site, parse_site

pytestmark = pytest.mark.timeout(300)
pytest_plugins = ["zenoh_fixtures"]

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "site-folder.toml"


def test_numbers_rise_across_restarts_and_are_written_once_per_block(tmp_path: Path) -> None:
    path = tmp_path / "seq.json"
    first = SeqReserve(path, block=10)
    used = [first.next_seq() for _ in range(25)]
    assert used == list(range(25)) and first.writes == 3  # blocks [0,10) [10,20) [20,30), each written before use
    assert json.loads(path.read_text()) == {"next_seq": 30}
    second = SeqReserve(path, block=10)  # a crash after 25: the rest of the block is skipped, never reused
    assert [second.next_seq() for _ in range(3)] == [30, 31, 32]
    third = SeqReserve(path, block=10)
    assert third.next_seq() == 40


@pytest.mark.parametrize("text", ["", "{not json", '{"next": 3}', '{"next_seq": -1}', '{"next_seq": "7"}'])
def test_an_unreadable_state_file_is_a_clear_error_not_a_restart_from_zero(tmp_path: Path, text: str) -> None:
    path = tmp_path / "seq.json"
    path.write_text(text)
    with pytest.raises(SeqStateError, match=str(path)):
        SeqReserve(path)


def _camera_site(tmp_path: Path, n: int = 6, size: tuple[int, int] | None = None) -> Path:
    """A site whose "camera" is a video file (OpenCV opens a path as a capture device the same way)."""
    base = load_site(EXAMPLE)
    w, h = size or (base.camera.width_px, base.camera.height_px)
    video = tmp_path / "cam.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h), False)
    assert writer.isOpened()
    for k in range(n):
        writer.write(np.full((h, w), 20 + 10 * k, np.uint8))
    writer.release()
    data = base.model_dump(mode="json", exclude_none=True)
    data["source"] = {"kind": "camera", "path": str(video), "pace": "fast"}
    data["alarms"] = []
    site = tmp_path / "site.toml"
    site.write_text(parse_site(data).to_toml())
    return site


def test_a_new_producer_on_the_same_state_continues_above_the_last_number(tmp_path: Path) -> None:
    site = load_site(_camera_site(tmp_path, n=4, size=(64, 48)))
    state = seq_state_path(tmp_path / "state", site.bridge, site.camera.id)
    seqs: list[list[int]] = []
    for _ in range(2):
        prod = Producer(site, n_frames=4, next_seq=SeqReserve(state).next_seq)  # a camera has no end
        run = []
        while (cap := prod.next(None)) is not None:
            run.append(cap.seq)
        seqs.append(run)
    assert len(seqs[0]) == len(seqs[1]) == 4
    assert seqs[0] == [0, 1, 2, 3] and min(seqs[1]) > max(seqs[0]) and seqs[1] == sorted(seqs[1])


def test_a_restarted_capture_process_never_sends_a_frame_number_again(tmp_path: Path, router_endpoint: str) -> None:
    site_path = _camera_site(tmp_path, n=3)
    site = load_site(site_path)
    got: list[int] = []
    lock = threading.Lock()

    def on_frame(msg: Message) -> None:
        with lock:
            got.extend(int(s) for s in msg.batch.column("seq").to_pylist())

    argv = [sys.executable, "-m", "bridgecam.common.cli", "capture", str(site_path), "--connect", router_endpoint]
    argv += ["--state-dir", str(tmp_path / "state"), "--thumbnail-hz", "0", "--frames", "3"]
    keys = Keys(site.bridge, site.camera.id)
    with Service("detect", keys, zenoh_config({"connect": [router_endpoint]}, env={}), instance="probe") as det:
        det.subscribe("frames", on_frame)
        threading.Thread(target=det.run, daemon=True).start()
        for run in (1, 2):
            p = subprocess.run(argv, env=subprocess_env(), capture_output=True, text=True, timeout=240)
            assert p.returncode == 0, p.stderr[-3000:]
            assert wait_until(lambda run=run: len(got) == 3 * run), got
        det.stop()
    assert len(set(got)) == 6 and got[:3] == [0, 1, 2] and min(got[3:]) > 2, got
    # a corrupt state file: capture refuses to start, with the file named, instead of counting from 0 again
    seq_state_path(tmp_path / "state", site.bridge, site.camera.id).write_text("garbage")
    p = subprocess.run(argv, env=subprocess_env(), capture_output=True, text=True, timeout=120)
    assert p.returncode == EXIT_CONFIG and "seq-" in p.stderr and "not a sequence state file" in p.stderr, p.stderr
