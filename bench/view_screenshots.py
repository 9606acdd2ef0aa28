"""Check the rerun inspection view in a real browser and make the README picture.

Serves a recording with the rerun CLI's web viewer (``rerun --serve-web FILE.rrd``), opens it in headless
Chromium (Debian's ``chromium`` package), takes a screenshot, and checks that every view of the default
blueprint rendered: the viewport is cut into the blueprint's grid (the top row and one row per target, with the
blueprint's row and column shares) and each cell must show more than a blank panel (pixel standard deviation and
the share of pixels that differ from the panel background). Prints a table, writes
``bench/results/view_screenshots.json`` and, with ``--picture``, the screenshot (``docs/rerun-view.png``).

    .venv/bin/python bench/view_screenshots.py --rrd data/demo/bridgecam.rrd --picture docs/rerun-view.png
    .venv/bin/python bench/view_screenshots.py --synthetic /tmp/view.rrd      # a small made-up recording

The viewer is a WebGL/wasm page: Chromium runs it on its software rasteriser (SwiftShader), and the page is
screenshotted through the DevTools protocol once it has drawn (``--screenshot`` fires at the page's load event,
before the wasm viewer has drawn anything: a blank image, measured), at most ``--wait-s`` seconds.
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

log = logging.getLogger("view_screenshots")

REPO = Path(__file__).resolve().parents[1]
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--hide-scrollbars",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout_s: float) -> None:
    """Readiness: wait until something accepts connections on ``port`` (the served viewer)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return
        except OSError:
            time.sleep(0.2)
    raise TimeoutError(f"nothing listens on port {port} after {timeout_s} s")


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        raise FileNotFoundError("chromium not found: apt-get update && apt-get install -y chromium")
    return exe


# --------------------------------------------------------------------------------------------- recording


def _board(h: int, w: int, corners: np.ndarray, x0: int, y0: int) -> np.ndarray:
    """A 3x2 checkerboard crop whose two X-corners sit at ``corners`` (full-frame px), blurred edges."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    xx += x0
    yy += y0
    (lx, ly), (rx, _) = corners
    s = rx - lx
    col = np.floor((xx - lx) / s)
    row = np.floor((yy - ly) / s)
    inside = (col >= -1) & (col <= 1) & (row >= -1) & (row <= 0)
    dark = ((col + row) % 2 == 0) & inside
    img = np.where(dark, 40.0, 210.0)
    img = np.where(inside, img, 150.0)
    k = np.ones(3) / 3
    img = np.apply_along_axis(lambda r: np.convolve(r, k, mode="same"), 1, img)
    img = np.apply_along_axis(lambda c: np.convolve(c, k, mode="same"), 0, img)
    rng = np.random.default_rng(int(x0 + y0))
    return np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)


def synthetic_recording(path: Path, n_frames: int = 90, silent: Sequence[str] = ()) -> list[str]:
    """A small recording with every entity of the view (5 targets, crops at 6 Hz with both fitted edges per
    corner, a thumbnail per second, an alarm); returns the target ids. Targets named in ``silent`` are in the
    site (and the blueprint) but log nothing: their views must come out empty (the check can fail)."""
    import cv2

    from bridgecam.view.crops import Crop
    from bridgecam.view.recorder import ViewRecorder, quality_of

    targets = [("P1", "reference"), ("M1", "measuring"), ("M2", "measuring"), ("M3", "measuring"), ("P2", "reference")]
    targets += [(t, "measuring") for t in silent if t not in dict(targets)]
    t0, dt_ns, scale = 1_797_300_000_000_000_000, 33_333_333, 0.1
    rec = ViewRecorder("b01", "cam0", targets, f"rrd:{path}", units=["u1"], method="full_pose")
    base = {
        tid: np.array([[300.0 + 700 * k, 540.0], [380.0 + 700 * k, 540.0]])
        for k, (tid, _) in enumerate(targets)
        if tid not in silent
    }
    angles = np.array([[0.0, -np.pi / 2], [0.0, -np.pi / 2]])  # the board's edges: horizontal and vertical
    for seq in range(n_frames):
        t = t0 + seq * dt_ns
        wobble = 0.8 * np.sin(2 * np.pi * 1.3 * seq / 30)
        corners = {tid: c + np.array([0.0, wobble * (0.2 if tid.startswith("P") else 1.0)]) for tid, c in base.items()}
        status = {tid: "ok" for tid in corners}
        if seq % 30 == 0:
            thumb = np.full((108, 384), 150, np.uint8)
            for c in corners.values():
                cv2.rectangle(thumb, (int(c[0, 0] * scale) - 8, 46), (int(c[1, 0] * scale) + 8, 62), 60, -1)
            ok, jpg = cv2.imencode(".jpg", thumb)
            rec.log_thumbnail(seq, t, jpg.tobytes(), 3840, 1080, scale)
        quality = {
            tid: quality_of(
                np.full((2, 2), 0.02 + 0.002 * np.sin(seq / 5)), np.array([170.0, 168.0]) - 0.1 * seq,
                np.array([1.1, 1.2]), np.array([2.0, 2.1]) + 0.01 * seq,
            )
            for tid in corners
        }  # fmt: skip
        rec.log_corners(seq, t, corners, status, scale, quality=quality)
        if seq % 5 == 0:
            for tid, c in corners.items():
                x0, y0 = int(c[0, 0]) - 60, int(c[0, 1]) - 60
                crop = Crop(seq, t, tid, x0, y0, _board(120, 200, c, x0, y0))
                rec.log_crop(crop, c, status[tid], angles_rad=angles)
        rows = []
        for k, (tid, role) in enumerate(targets):
            if tid in silent:
                continue
            raw = wobble * (0.5 if role == "reference" else 1.5) + 0.1 * k
            rows.append(
                {"target_id": tid, "unit_id": "u1", "method": "full_pose", "raw_dx_mm": 0.3 * raw,
                 "raw_dy_mm": raw, "dx_mm": 0.05 * k, "dy_mm": raw - 0.5 * wobble, "dz_mm": 0.0}
            )  # fmt: skip
        rec.log_displacements(seq, t, rows)
        rec.log_motion(
            seq, t, [{"unit_id": "u1", "method": "full_pose", "delta_x_mm": 0.1 * wobble, "delta_y_mm": 0.5 * wobble,
                      "delta_z_mm": 0.0, "rot_x_deg": 0.001 * wobble, "reference_rms_px": 0.02}]
        )  # fmt: skip
        if seq == 45:
            rec.log_event(t, "threshold", "alarm", "M2", "|dy| above 1.0 mm", seq=seq)
        if seq == 10:
            rec.log_event(t, "start", "info", "", "pipeline up", seq=seq)
    rec.close()
    return [t for t, _ in targets]


def cameras_of(rrd: Path) -> list[tuple[str, str, list[str], list[str]]]:
    """``(bridge, camera, targets, units)`` of every camera in a recording, in first-seen order (from its
    ``bridge/<b>/camera/<c>/target/<t>/…`` and ``…/unit/<u>/…`` entities; the targets in site order, the
    blueprint's, from the camera's static site document)."""
    import rerun as rr

    cams: dict[tuple[str, str], tuple[list[str], list[str]]] = {}
    in_site_order: dict[tuple[str, str], list[str]] = {}
    for ch in rr.chunk.RrdReader(rrd).store().stream():
        parts = ch.entity_path.strip("/").split("/")
        if len(parts) < 4 or parts[0] != "bridge" or parts[2] != "camera":
            continue
        targets, units = cams.setdefault((parts[1], parts[3]), ([], []))
        if len(parts) == 5 and parts[4] == "site":  # the static site document: "| T1 | reference |" rows
            rb = ch.to_record_batch()
            for text in rb.column("TextDocument:text").to_pylist() if "TextDocument:text" in rb.schema.names else []:
                rows = [r.strip("|").split("|") for r in "".join(text or []).splitlines() if r.startswith("| ")]
                ids = [r[0].strip() for r in rows if len(r) >= 2 and r[0].strip() not in ("target", "---")]
                in_site_order[(parts[1], parts[3])] = ids
        if len(parts) >= 6 and parts[4] == "target" and parts[5] not in targets:
            targets.append(parts[5])
        if len(parts) >= 6 and parts[4] == "unit" and parts[5] not in units:
            units.append(parts[5])
    return [(b, c, in_site_order.get((b, c)) or t, u) for (b, c), (t, u) in cams.items()]


# --------------------------------------------------------------------------------------------- screenshot


class _Cdp:
    """The few Chrome DevTools Protocol calls needed, over a stdlib WebSocket (RFC 6455, client side)."""

    def __init__(self, ws_url: str) -> None:
        u = urllib.parse.urlparse(ws_url)
        self.sock = socket.create_connection((u.hostname, u.port), timeout=300)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET {u.path} HTTP/1.1\r\nHost: {u.hostname}:{u.port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("devtools closed during the handshake")
            head += chunk
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"devtools refused the websocket: {head[:80]!r}")
        self._buf = head.split(b"\r\n\r\n", 1)[1]
        self._id = 0

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("devtools closed the websocket")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _frame(self) -> tuple[int, bytes]:
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._read(8))[0]
        return b0 & 0x0F, self._read(n)

    def call(self, method: str, **params: object) -> dict[str, object]:
        self._id += 1
        data = json.dumps({"id": self._id, "method": method, "params": params}).encode()
        mask = os.urandom(4)
        n = len(data)
        header = bytes([0x81]) + (
            bytes([0x80 | n])
            if n < 126
            else bytes([0x80 | 126]) + struct.pack(">H", n)
            if n < 65536
            else bytes([0x80 | 127]) + struct.pack(">Q", n)
        )
        self.sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))
        message = b""
        while True:
            opcode, payload = self._frame()
            if opcode in (0x1, 0x0):
                message += payload
                try:
                    reply = json.loads(message)
                except ValueError:
                    continue  # a fragmented message: read on
                message = b""
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"devtools {method}: {reply['error']}")
                    return dict(reply.get("result", {}))
            elif opcode == 0x8:
                raise ConnectionError("devtools closed the websocket")

    def close(self) -> None:
        self.sock.close()


def _png_std(png: bytes) -> float:
    """Pixel std of the lower half of a screenshot: ~0 while the viewer shows its welcome page or nothing."""
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    return 0.0 if img is None else float(img[img.shape[0] // 2 :].std())


class _CorsFiles:
    """Serve the files of one directory over HTTP on loopback with ``Access-Control-Allow-Origin: *`` (the web
    viewer, on another port, fetches the recording from here), on a thread of this process."""

    def __init__(self, directory: Path) -> None:
        import functools
        import http.server
        import threading

        class Handler(http.server.SimpleHTTPRequestHandler):
            def end_headers(self) -> None:
                self.send_header("Access-Control-Allow-Origin", "*")
                super().end_headers()

            def log_message(self, format: str, *args: object) -> None:
                log.debug("http: %s", format % args)

        self.server = http.server.ThreadingHTTPServer(
            ("127.0.0.1", 0), functools.partial(Handler, directory=str(directory))
        )
        self.port = int(self.server.server_address[1])
        self.thread = threading.Thread(target=self.server.serve_forever, name="rrd-http", daemon=True)
        self.thread.start()

    def url(self, name: str) -> str:
        return f"http://127.0.0.1:{self.port}/{name}"

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def screenshot(
    rrd: Path,
    out_png: Path,
    targets: Sequence[str],
    wait_s: float,
    expected: Callable[[str], bool] = lambda view: True,
    window: tuple[int, int] = (1400, 1000),
) -> tuple[float, int, list[dict[str, object]]]:
    """Serve ``rrd`` to the rerun web viewer (bundled in rerun-sdk: ``rerun --serve-web URL`` hosts only the
    viewer, which fetches the recording over HTTP from a second loopback server here), open it in headless
    Chromium (``window`` px) and screenshot it through the DevTools protocol until it has drawn: a screenshot
    in which exactly the views ``expected`` says are rendered (:func:`check_image`) and that differs by less
    than 0.5 grey levels on average from the one before (the viewer loads and draws progressively, and plays
    the recording from its start), or ``wait_s`` runs out. The recording's own default blueprint is used, as a
    user opening it sees it.

    Returns the seconds waited, the number of screenshots taken and the last check."""
    import cv2

    web, devtools = free_port(), free_port()
    files = Path(tempfile.mkdtemp(prefix="view-serve-"))
    (files / "view.rrd").symlink_to(rrd.resolve())
    http = _CorsFiles(files)
    env = {**os.environ, "CI": "1"}  # no rerun analytics
    import rerun_cli

    from bridgecam.app.supervisor import spawn

    # the viewer binary itself (the `rerun` entry point is a Python wrapper that would outlive a SIGKILL), in its
    # own process group and killed with this process (PR_SET_PDEATHSIG): a test's timeout leaves no orphan
    rerun = Path(rerun_cli.__file__).parent / "rerun"
    server = spawn(
        [str(rerun), "--serve-web", "--web-viewer-port", str(web), http.url("view.rrd")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    browser: subprocess.Popen[bytes] | None = None
    profile = tempfile.mkdtemp(prefix="chromium-")
    shots = 0
    rows: list[dict[str, object]] = []
    try:
        wait_port(web, 60)
        url = f"http://127.0.0.1:{web}/?{urllib.parse.urlencode([('url', http.url('view.rrd'))])}"
        cmd = [
            chromium(),
            *CHROMIUM_FLAGS,
            f"--user-data-dir={profile}",
            f"--window-size={window[0]},{window[1]}",
            f"--remote-debugging-port={devtools}",
            url,
        ]
        log.info("chromium: %s", " ".join(cmd))
        browser = spawn(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        wait_port(devtools, 60)
        pages: list[dict[str, str]] = []
        deadline = time.monotonic() + 60
        while not pages and time.monotonic() < deadline:
            with urllib.request.urlopen(f"http://127.0.0.1:{devtools}/json/list", timeout=10) as r:
                pages = [p for p in json.load(r) if p.get("type") == "page"]
            time.sleep(0.5)
        if not pages:
            raise RuntimeError("chromium opened no page")
        cdp = _Cdp(pages[0]["webSocketDebuggerUrl"])
        t0 = time.monotonic()
        last: np.ndarray | None = None
        while time.monotonic() - t0 < wait_s:
            time.sleep(2.0)
            t_shot = time.monotonic()
            png = base64.b64decode(str(cdp.call("Page.captureScreenshot", format="png")["data"]))
            shots += 1
            img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                continue
            out_png.write_bytes(png)  # the latest, also when the wait runs out
            if os.environ.get("VIEW_SHOTS_KEEP"):
                (out_png.parent / f"shot-{shots:03d}.png").write_bytes(png)
            grey = img.mean(axis=2)
            diff = math.inf if last is None or last.shape != grey.shape else float(np.mean(np.abs(grey - last)))
            rows = check_image(img, targets)
            done = {str(r["view"]) for r in rows if r["rendered"]}
            log.info(
                "screenshot after %.0f s (took %.1f s): %d of %d views rendered, change %.2f",
                time.monotonic() - t0, time.monotonic() - t_shot, len(done), len(rows), diff,
            )  # fmt: skip
            if done == {str(r["view"]) for r in rows if expected(str(r["view"]))} and diff < 0.5:
                break
            last = grey
        cdp.close()
        return time.monotonic() - t0, shots, rows
    finally:
        if browser is not None:
            os.killpg(browser.pid, signal.SIGTERM)
            browser.wait(timeout=30)
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)
        http.close()
        shutil.rmtree(profile, ignore_errors=True)
        shutil.rmtree(files, ignore_errors=True)


SEPARATOR_TOLERANCE = 3.0  # grey levels: egui draws panel and view separators as 1-px lines of one grey


def _separators(grey: np.ndarray, coverage: float) -> list[int]:
    """Rows at least ``coverage`` of whose pixels have one (non-white, non-black) grey: separator lines."""
    out = []
    for y in range(grey.shape[0]):
        r = grey[y]
        v = float(np.median(r))
        if 120.0 < v < 250.0 and np.mean(np.abs(r - v) < SEPARATOR_TOLERANCE) >= coverage:
            out.append(y)
    return out


def viewport(img: np.ndarray) -> tuple[int, int, int, int] | None:
    """``(x0, y0, x1, y1)`` of the viewer's viewport, found from egui's separator lines: the top bar and the
    time panel are bounded by lines across the whole window; the lines between the blueprint's rows run
    exactly across the viewport, between the side panels (when they are shown). None while no layout of
    rows is drawn (the page loading, the welcome screen)."""
    grey = img[..., :3].mean(axis=2)
    h, w = grey.shape
    full = _separators(grey, 0.95)
    top = next((y for y in full if y < 0.2 * h), 0)
    bottom = next((y for y in full if y > top + 0.3 * h), h)
    inner = [y for y in _separators(grey[:, :], 0.3) if top + 5 < y < bottom - 5 and y not in full]
    lefts, rights = [], []
    for y in inner:
        r = grey[y]
        xs = np.flatnonzero(np.abs(r - np.median(r)) < SEPARATOR_TOLERANCE)
        lefts.append(int(xs.min()))
        rights.append(int(xs.max()))
    if not lefts:
        return None
    return int(np.median(lefts)), top + 1, int(np.median(rights)), bottom


def _cells(targets: Sequence[str], box: tuple[int, int, int, int]) -> dict[str, tuple[str, tuple[int, int, int, int]]]:
    """Expected views ``name -> (kind, (x0, y0, x1, y1))`` inside the viewport ``box``, from the blueprint's
    shares (bridgecam.view.blueprint.camera_layout: a top row of share 1.6 with five equal columns, then a row
    per target of share 1 with columns 2 : 3 : 2.5 : 2.5); each rectangle leaves out the view's title bar."""
    x0, y0, x1, y1 = box
    shares = [1.6] + [1.0] * len(targets)
    tops = y0 + np.r_[0, np.cumsum(np.array(shares) / sum(shares) * (y1 - y0))]
    out: dict[str, tuple[str, tuple[int, int, int, int]]] = {}

    def row(views: list[tuple[str, str]], col_shares: list[float], top: float, bottom: float) -> None:
        lefts = x0 + np.r_[0, np.cumsum(np.array(col_shares) / sum(col_shares) * (x1 - x0))]
        for k, (name, kind) in enumerate(views):
            out[name] = (kind, (int(lefts[k] + 6), int(top + 26), int(lefts[k + 1] - 6), int(bottom - 4)))

    top_views = [("frame", "image"), ("events", "log"), ("corrected dx", "series"), ("corrected dy", "series"),
                 ("camera motion", "series")]  # fmt: skip
    row(top_views, [2, 2, 2, 2, 2], tops[0], tops[1])
    for i, t in enumerate(targets):
        views = [(f"{t} crop", "image"), (f"{t} dx dy", "series"), (f"{t} sigma blur", "series"),
                 (f"{t} contrast residual", "series")]  # fmt: skip
        row(views, [2, 3, 2.5, 2.5], tops[i + 1], tops[i + 2])
    return out


# What "rendered" means per kind of view (measured on the viewer's empty views: "No data available." covers about
# 2 % of an image view; an empty plot draws grey axes and grid only; an empty text log only its header row):
IMAGE_MIN_SHARE = 0.08  # image views: share of pixels away from the view's background by > 25 grey levels
SERIES_MIN_SHARE = 0.03  # plots: share of dark pixels (grey < 170): an empty plot's axes and tick labels make
# about 1.2 %, its series lines and legend (reference targets are drawn in grey, so not colour) 5-10 %
LOG_MIN_SHARE = 0.01  # text logs: share of dark pixels (grey < 150) below the header row: the log lines
LOG_HEADER_PX = 50


def check_image(img: np.ndarray, targets: Sequence[str]) -> list[dict[str, object]]:
    """Per view of the blueprint: the measure of its kind and whether it rendered (see the constants above)."""

    found = viewport(img)
    box = found or (0, 0, 0, 0)
    grey = img[..., :3].mean(axis=2)
    rows: list[dict[str, object]] = []
    for name, (kind, (x0, y0, x1, y1)) in _cells(targets, box).items():
        cell = grey[y0:y1, x0:x1] if found is not None and x1 > x0 and y1 > y0 else grey[:0, :0]
        if cell.size == 0:  # no layout drawn yet (loading, welcome screen), or a view too small to hold anything
            rows.append(
                {"view": name, "kind": kind, "box": [x0, y0, x1, y1], "measure": 0.0, "rendered": False,
                 "viewport": None if found is None else list(found)}
            )  # fmt: skip
            continue
        if kind == "image":
            values, counts = np.unique(np.rint(cell), return_counts=True)
            bg = float(values[np.argmax(counts)])
            measure, limit = float(np.mean(np.abs(cell - bg) > 25)), IMAGE_MIN_SHARE
        elif kind == "series":
            measure, limit = float(np.mean(cell < 170)), SERIES_MIN_SHARE
        else:
            body = grey[y0 + LOG_HEADER_PX : y1, x0:x1]
            measure, limit = (float(np.mean(body < 150)) if body.size else 0.0), LOG_MIN_SHARE
        rows.append(
            {"view": name, "kind": kind, "box": [x0, y0, x1, y1], "measure": round(measure, 4),
             "limit": limit, "rendered": measure >= limit, "viewport": None if found is None else list(found)}
        )  # fmt: skip
    return rows


def check(png: Path, targets: Sequence[str]) -> list[dict[str, object]]:
    """:func:`check_image` of a PNG file."""
    import cv2

    img = cv2.imread(str(png), cv2.IMREAD_COLOR)
    if img is None:
        raise RuntimeError(f"cannot read {png}")
    return check_image(img, targets)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--rrd", type=Path, help="a recording, e.g. the demo's data/demo/bridgecam.rrd")
    src.add_argument("--synthetic", type=Path, help="write a small synthetic recording here and use it")
    p.add_argument(
        "--silent-target", action="append", default=[], help="(--synthetic) a target in the site that logs nothing: "
        "its views must come out not rendered, the others rendered"
    )  # fmt: skip
    p.add_argument("--picture", type=Path, default=None, help="also copy the screenshot here (docs/rerun-view.png)")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "view_screenshots.json")
    p.add_argument("--wait-s", type=float, default=600.0, help="real time given to the viewer to load and draw")
    p.add_argument("--window", default="1400x1000", help="browser window, WIDTHxHEIGHT px")
    p.add_argument("--frames", type=int, default=90, help="(--synthetic) frames of the recording (30 fps)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    # a SIGTERM (a test's timeout) unwinds like Ctrl-C, so the browser and the viewer server are stopped too
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    silent = list(args.silent_target)
    if args.synthetic:
        rrd = args.synthetic
        tids = synthetic_recording(rrd, args.frames, silent=silent)
    else:
        rrd = args.rrd
        cams = cameras_of(rrd)
        if not cams:
            log.error("%s holds no bridge/<b>/camera/<c> entities", rrd)
            return 2
        tids = cams[0][2]  # the first camera's tab is the one shown
    png = Path(tempfile.mkdtemp(prefix="view-shot-")) / "view.png"
    t = time.monotonic()

    def wanted(view: str) -> bool:
        return not any(view.startswith(f"{s} ") for s in silent)

    w, h = (int(x) for x in args.window.lower().split("x"))
    waited_s, shots, rows = screenshot(rrd, png, tids, args.wait_s, wanted, (w, h))
    print(f"{'view':<28} {'kind':<7} {'measure':>8} {'limit':>7}  rendered  expected")
    ok = bool(rows)
    for r in rows:
        expected = wanted(str(r["view"]))
        r["expected"] = expected
        ok &= bool(r["rendered"]) == expected
        print(f"{r['view']:<28} {r['kind']:<7} {r['measure']:>8.4f} {r.get('limit', 0):>7.3f}  "
              f"{r['rendered']!s:<8}  {expected}")  # fmt: skip
    n = sum(bool(r["rendered"]) for r in rows)
    print(f"{n} of {len(rows)} views rendered, {'as expected' if ok else 'NOT as expected'} "
          f"({shots} screenshots, {waited_s:.0f} s in the browser, {time.monotonic() - t:.0f} s in all)")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "rrd": str(rrd),
        "targets": tids,
        "silent_targets": silent,
        "waited_s": round(waited_s, 1),
        "screenshots": shots,
        "screenshot": str(png),
        "viewport": rows[0]["viewport"] if rows else None,
        "views": rows,
        "as_expected": ok,
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    if args.picture and png.exists():
        args.picture.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(png, args.picture)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
