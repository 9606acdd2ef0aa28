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
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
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
WIDTH, HEIGHT = 1400, 1000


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


def synthetic_recording(path: Path, n_frames: int = 90) -> list[str]:
    """A small recording with every entity of the view (5 targets, crops at 6 Hz, a thumbnail per second,
    an alarm); returns the target ids."""
    import cv2

    from bridgecam.view.crops import Crop
    from bridgecam.view.recorder import ViewRecorder, quality_of

    targets = [("P1", "reference"), ("M1", "measuring"), ("M2", "measuring"), ("M3", "measuring"), ("P2", "reference")]
    t0, dt_ns, scale = 1_797_300_000_000_000_000, 33_333_333, 0.1
    rec = ViewRecorder("b01", "cam0", targets, f"rrd:{path}", units=["u1"], method="full_pose")
    base = {tid: np.array([[300.0 + 700 * k, 540.0], [380.0 + 700 * k, 540.0]]) for k, (tid, _) in enumerate(targets)}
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
                rec.log_crop(Crop(seq, t, tid, x0, y0, _board(120, 200, c, x0, y0)), c, status[tid])
        rows = []
        for k, (tid, role) in enumerate(targets):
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


def targets_of(rrd: Path) -> list[str]:
    """Target ids of the first camera in a recording (from its crop or series entities)."""
    import rerun as rr

    found: list[str] = []
    for ch in rr.chunk.RrdReader(rrd).store().stream():
        parts = ch.entity_path.strip("/").split("/")
        if len(parts) >= 6 and parts[0] == "bridge" and parts[4] == "target" and parts[5] not in found:
            found.append(parts[5])
    return found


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


def screenshot(rrd: Path, out_png: Path, wait_s: float) -> float:
    """Serve ``rrd`` with the rerun web viewer, open it in headless Chromium and screenshot it once it has
    drawn (readiness: two screenshots 3 s apart that are not blank and nearly equal); returns the seconds waited."""
    web, grpc, devtools = free_port(), free_port(), free_port()
    env = {**os.environ, "CI": "1"}  # no rerun analytics
    rerun = Path(sys.executable).parent / "rerun"
    server = subprocess.Popen(
        [str(rerun), "--serve-web", "--web-viewer-port", str(web), "--port", str(grpc), str(rrd)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    browser: subprocess.Popen[bytes] | None = None
    profile = tempfile.mkdtemp(prefix="chromium-")
    try:
        wait_port(web, 60)
        wait_port(grpc, 60)
        proxy = urllib.parse.quote(f"rerun+http://localhost:{grpc}/proxy", safe="")
        url = f"http://127.0.0.1:{web}?url={proxy}"  # the form `rerun --serve-web` prints
        cmd = [
            chromium(),
            *CHROMIUM_FLAGS,
            f"--user-data-dir={profile}",
            f"--window-size={WIDTH},{HEIGHT}",
            f"--remote-debugging-port={devtools}",
            url,
        ]
        log.info("chromium: %s", " ".join(cmd))
        browser = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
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
        last: bytes | None = None
        png = b""
        while time.monotonic() - t0 < wait_s:
            time.sleep(3.0)
            t_shot = time.monotonic()
            png = base64.b64decode(str(cdp.call("Page.captureScreenshot", format="png")["data"]))
            log.info(
                "screenshot after %.0f s took %.1f s, std %.1f",
                time.monotonic() - t0,
                time.monotonic() - t_shot,
                _png_std(png),
            )
            out_png.write_bytes(png)  # the latest, also when the wait runs out
            if last is not None and _png_std(png) > 10.0 and abs(_png_std(png) - _png_std(last)) < 0.2:
                break
            last = png
        cdp.close()
        out_png.write_bytes(png)
        return time.monotonic() - t0
    finally:
        if browser is not None:
            browser.terminate()
            browser.wait(timeout=30)
        server.terminate()
        server.wait(timeout=30)
        shutil.rmtree(profile, ignore_errors=True)


def _cells(n_targets: int, box: tuple[int, int, int, int]) -> dict[str, tuple[int, int, int, int]]:
    """Expected view rectangles ``(x0, y0, x1, y1)`` inside the viewport ``box``, from the blueprint shares
    (bridgecam.view.blueprint.camera_layout: a top row of share 1.6 with five equal columns, then a row per
    target of share 1 with columns 2 : 3 : 2.5 : 2.5)."""
    x0, y0, x1, y1 = box
    shares = [1.6] + [1.0] * n_targets
    heights = np.array(shares) / sum(shares) * (y1 - y0)
    tops = y0 + np.r_[0, np.cumsum(heights)]
    out: dict[str, tuple[int, int, int, int]] = {}

    def row(names: list[str], col_shares: list[float], top: float, bottom: float) -> None:
        widths = np.array(col_shares) / sum(col_shares) * (x1 - x0)
        lefts = x0 + np.r_[0, np.cumsum(widths)]
        for k, name in enumerate(names):
            # the inner part of each view: leave out its title bar and borders
            out[name] = (int(lefts[k] + 6), int(top + 24), int(lefts[k + 1] - 6), int(bottom - 6))

    row(["frame", "events", "corrected dx", "corrected dy", "camera motion"], [2, 2, 2, 2, 2], tops[0], tops[1])
    for i in range(n_targets):
        row(
            [f"T{i} crop", f"T{i} dx dy", f"T{i} sigma blur", f"T{i} contrast residual"],
            [2, 3, 2.5, 2.5],
            tops[i + 1],
            tops[i + 2],
        )
    return out


def _viewport(img: np.ndarray) -> tuple[int, int, int, int]:
    """The viewport between the viewer's top bar, side panels and time panel: the largest block of rows and
    columns whose mean differs from the panels' chrome is approximated by fixed margins of the 0.41 layout,
    refined by looking for the panel separators (long uniform lines)."""
    h, w = img.shape[:2]
    grey = img[..., :3].mean(axis=2)
    # columns/rows that are nearly uniform over most of their length are separators or empty chrome
    col_std = grey[int(0.1 * h) : int(0.7 * h)].std(axis=0)
    row_std = grey[:, int(0.3 * w) : int(0.7 * w)].std(axis=1)
    left = next((x for x in range(int(0.35 * w), 0, -1) if col_std[x] < 1.0), 0)
    right = next((x for x in range(int(0.65 * w), w) if col_std[x] < 1.0), w)
    top = next((y for y in range(0, int(0.2 * h)) if row_std[y] > 5.0), 0)
    bottom = next((y for y in range(int(0.95 * h), int(0.5 * h), -1) if row_std[y] > 5.0), h)
    return left, top, right, bottom


def check(png: Path, n_targets: int) -> list[dict[str, object]]:
    """Per expected view: pixel std and share of pixels away from the panel background; rendered or not."""
    import cv2

    img = cv2.imread(str(png), cv2.IMREAD_COLOR)
    if img is None:
        raise RuntimeError(f"cannot read {png}")
    box = _viewport(img)
    grey = img.mean(axis=2)
    rows = []
    for name, (x0, y0, x1, y1) in _cells(n_targets, box).items():
        cell = grey[y0:y1, x0:x1]
        bg = float(np.median(cell)) if cell.size else 0.0
        busy = float(np.mean(np.abs(cell - bg) > 12)) if cell.size else 0.0
        std = float(cell.std()) if cell.size else 0.0
        rows.append(
            {
                "view": name,
                "box": [x0, y0, x1, y1],
                "std": round(std, 2),
                "busy": round(busy, 4),
                "rendered": std > 3.0 and busy > 0.002,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--rrd", type=Path, help="a recording, e.g. the demo's data/demo/bridgecam.rrd")
    src.add_argument("--synthetic", type=Path, help="write a small synthetic recording here and use it")
    p.add_argument("--picture", type=Path, default=None, help="also copy the screenshot here (docs/rerun-view.png)")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "view_screenshots.json")
    p.add_argument("--wait-s", type=float, default=40.0, help="real time given to the viewer to load and draw")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.synthetic:
        rrd = args.synthetic
        tids = synthetic_recording(rrd)
    else:
        rrd = args.rrd
        tids = targets_of(rrd)
    png = Path(tempfile.mkdtemp(prefix="view-shot-")) / "view.png"
    t = time.monotonic()
    waited_s = screenshot(rrd, png, args.wait_s)
    rows = check(png, len(tids))
    print(f"{'view':<28} {'std':>7} {'busy':>7}  rendered")
    for r in rows:
        print(f"{r['view']:<28} {r['std']:>7.2f} {r['busy']:>7.4f}  {r['rendered']}")
    ok = all(r["rendered"] for r in rows)
    print(f"{sum(bool(r['rendered']) for r in rows)} of {len(rows)} views rendered ({time.monotonic() - t:.0f} s)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "rrd": str(rrd),
        "targets": tids,
        "waited_s": round(waited_s, 1),
        "screenshot": str(png),
        "views": rows,
        "all_rendered": ok,
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    if args.picture:
        args.picture.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(png, args.picture)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
