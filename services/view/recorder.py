"""Rerun inspection view of one or more cameras: per-target crops with the fit drawn on them, fit quality and
displacement series, camera motion, the chosen method, events; thumbnails with corner overlays.

Pure rerun-sdk 0.41 (no Zenoh; ``service.py`` feeds it from the bus). Rerun is a best-effort side channel
(DESIGN.md rule 11, note §4 and rules 19-20):

- a dedicated :class:`rerun.RecordingStream`, never the global one;
- JPEG thumbnails (``EncodedImage``), never raw frames;
- displacement and motion series are buffered per entity and sent with ``send_columns`` every
  ``series_batch_frames`` frames or ``series_max_latency_s`` seconds, whichever comes first. Measured on
  this machine (10 targets x 4 series, 600 frames, file sink): per-row ``log`` 1.7 ms/frame, ``send_columns``
  every 30 frames 0.21 ms/frame, every 60 frames 0.12 ms/frame; every frame 5.9 ms/frame and a 29 MB file
  (one chunk per call), so small batches are the worst choice. The whole recorder (10 targets: corners,
  5 displacement series each, 8 motion series, a thumbnail per second) cost 12.3 / 1.0 / 0.35 ms per frame
  with batches of 1 / 30 / 300 frames (``/tmp`` bench, 1200 frames, file sink);
- the recorder's own buffer is bounded (at most ``series_batch_frames`` rows per series and
  ``max_pending_rows`` in total); serving sinks keep at most ``server_memory_limit`` for late viewers.
  Known limit: a ``grpc:`` sink whose server is unreachable buffers inside rerun without bound
  (rerun#11519); :meth:`ViewRecorder.flush` waits at most ``flush_timeout_s``.
- an ``rrd`` file gets a footer (a manifest of every chunk, which ``rerun rrd verify`` and
  ``rr.chunk.RrdReader.store`` need), and rerun keeps each chunk's manifest entry in memory until the file is
  closed: ~4 KB per chunk, the view's whole growth on a long run (issue 9, ``bench/view_memory.py``: the
  same run without the footer stays flat, and the Python heap is flat either way). So the recorder closes
  its file every ``rrd_segment_chunks`` chunks and goes on in the next segment (``view.rrd``, ``view.1.rrd``,
  …), each a whole recording with its static data and blueprint, which bounds that memory.

Pixel convention: bridgecam pixel centres are integers; rerun puts pixel ``i``'s centre at ``i + 0.5``.
A full-frame corner ``x_px`` is therefore drawn at ``(x_px + 0.5) * scale`` in thumbnail space (``scale`` =
thumbnail width / full width, the ``cv2.resize`` convention).

The rerun viewer's anonymous analytics only run in the viewer (``spawn``/``web``), never in this SDK
process; disable them per host with ``rerun analytics disable`` (or ``CI=1`` in the environment).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from bridgecam.view import paths
from bridgecam.view.blueprint import CameraSpec, default_blueprint
from bridgecam.view.crops import Crop, overlay
from bridgecam.view.paths import QUALITY_FIELDS, CameraPaths

__all__ = [
    "CHOSEN_METHOD_KEYS",
    "DEFAULT_RRD_SEGMENT_CHUNKS",
    "SinkSpec",
    "ViewInputError",
    "ViewRecorder",
    "ViewSinkError",
    "chosen_method",
    "parse_sink",
    "quality_of",
    "segment_path",
]

log = logging.getLogger(__name__)

_DRAWN_STATUSES = frozenset({"ok", "doubtful"})
_LEVELS = {
    "debug": rr.TextLogLevel.DEBUG,
    "info": rr.TextLogLevel.INFO,
    "warning": rr.TextLogLevel.WARN,
    "alarm": rr.TextLogLevel.ERROR,
    "error": rr.TextLogLevel.ERROR,
    "critical": rr.TextLogLevel.CRITICAL,
}
# Measuring targets get distinct colours (tab10 without grey); references grey-blue tones.
_MEASURING_RGB = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
]
_REFERENCE_RGB = [(120, 120, 120), (90, 110, 140), (150, 150, 170), (70, 80, 90)]
_DOUBTFUL_RGB = (255, 210, 0)
_DOUBTFUL_CLASS_OFFSET = 1000
_WINDOW_RGB = (0, 220, 255)
_QUALITY_RGB: dict[str, tuple[tuple[int, int, int], tuple[int, int, int]]] = {
    "sigma_px": ((31, 119, 180), (174, 199, 232)),
    "blur_px": ((255, 127, 14), (255, 187, 120)),
    "contrast_dn": ((44, 160, 44), (152, 223, 138)),
    "residual_dn": ((214, 39, 40), (255, 152, 150)),
}
CHOSEN_METHOD_KEYS = ("chosen_method", "chosen_model")
"""Per-record fields that name the method chosen for a displacement record, looked up before ``method``."""
DEFAULT_RRD_SEGMENT_CHUNKS = 10_000
"""Chunks per ``rrd`` segment (see :class:`ViewRecorder`); rerun keeps ~4 KB a chunk until the file closes
(bench/view_memory.py): about 40 MB for a whole segment."""
_EVENT_RGB = {"alarm": (230, 40, 40), "error": (230, 40, 40), "warning": (240, 170, 0)}


class ViewSinkError(ValueError):
    """An invalid ``sink`` specification."""


class ViewInputError(ValueError):
    """Data handed to the recorder is malformed (missing key, bad JPEG, bad shape); the message says which."""


@dataclass(frozen=True)
class SinkSpec:
    """A parsed sink: ``kind`` is spawn | rrd | grpc | web | serve; ``target`` the path or URL ('' if none)."""

    kind: str
    target: str = ""


def parse_sink(sink: str) -> SinkSpec:
    """Parse ``"spawn" | "rrd:PATH" | "grpc:URL" | "web" | "serve"``.

    Raises
    ------
    ViewSinkError
        Unknown kind, missing path, or a gRPC URL not of the form ``rerun[+http|+https]://host:port/proxy``.
    """
    kind, _, target = sink.partition(":")
    kind = kind.strip().lower()
    if kind in ("spawn", "web", "serve"):
        if target:
            raise ViewSinkError(f"sink '{kind}' takes no argument (got {sink!r}); use web_port/grpc_port")
        return SinkSpec(kind)
    if kind == "rrd":
        if not target:
            raise ViewSinkError("sink 'rrd:PATH' needs a file path")
        return SinkSpec(kind, target)
    if kind == "grpc":
        if not target.startswith(("rerun://", "rerun+http://", "rerun+https://")) or not target.rstrip("/").endswith(
            "/proxy"
        ):
            raise ViewSinkError(f"sink 'grpc:URL' needs a URL like rerun+http://127.0.0.1:9876/proxy, got {target!r}")
        return SinkSpec(kind, target)
    raise ViewSinkError(f"unknown view sink {sink!r}; expected spawn, rrd:PATH, grpc:URL, web or serve")


def _ts(t_ns: int) -> np.datetime64:
    return np.datetime64(int(t_ns), "ns")


def _f(row: Mapping[str, object], key: str) -> float:
    """A float field of a row; None becomes NaN (unmeasurable), a missing key is an input error."""
    try:
        v = row[key]
    except KeyError:
        raise ViewInputError(f"row has no {key!r} (keys: {sorted(row)})") from None
    return math.nan if v is None else float(v)  # type: ignore[arg-type]


class _SeriesBuffer:
    """Bounded per-entity column buffer for ``send_columns`` (one scalar per row)."""

    def __init__(self, batch_frames: int, max_latency_s: float, max_pending_rows: int) -> None:
        self.batch_frames = batch_frames
        self.max_latency_s = max_latency_s
        self.max_pending_rows = max_pending_rows
        self._seq: dict[str, list[int]] = {}
        self._t_ns: dict[str, list[int]] = {}
        self._val: dict[str, list[float]] = {}
        self.pending_rows = 0
        self._first_monotonic: float | None = None

    def add(self, path: str, seq: int, t_ns: int, value: float) -> None:
        if path not in self._seq:
            self._seq[path], self._t_ns[path], self._val[path] = [], [], []
        self._seq[path].append(int(seq))
        self._t_ns[path].append(int(t_ns))
        self._val[path].append(value)
        self.pending_rows += 1
        if self._first_monotonic is None:
            self._first_monotonic = time.monotonic()

    def due(self) -> bool:
        if self.pending_rows == 0:
            return False
        if self.pending_rows >= self.max_pending_rows:
            return True
        if any(len(v) >= self.batch_frames for v in self._seq.values()):
            return True
        assert self._first_monotonic is not None
        return time.monotonic() - self._first_monotonic >= self.max_latency_s

    def drain(self, send_columns: Callable[..., None]) -> int:
        """Send everything buffered (one ``send_columns`` call per series); return the number of rows sent."""
        sent = 0
        for path, seqs in self._seq.items():
            if not seqs:
                continue
            seq_arr = np.asarray(seqs, dtype=np.int64)
            ts_arr = np.asarray(self._t_ns[path], dtype=np.int64).astype("datetime64[ns]")
            send_columns(
                path,
                indexes=[
                    rr.TimeColumn(paths.TIMELINE_FRAME, sequence=seq_arr),
                    rr.TimeColumn(paths.TIMELINE_CAPTURE, timestamp=ts_arr),
                ],
                columns=rr.Scalars.columns(scalars=np.asarray(self._val[path], dtype=np.float64)),
            )
            sent += len(seqs)
            seqs.clear()
            self._t_ns[path].clear()
            self._val[path].clear()
        self.pending_rows = 0
        self._first_monotonic = None
        return sent


def segment_path(path: str, k: int) -> str:
    """The ``k``-th file of an ``rrd:PATH`` sink: PATH itself for 0, then ``<stem>.<k><suffix>`` beside it
    (``view.rrd``, ``view.1.rrd``, ``view.2.rrd``, …; every segment holds the same recording id, so the viewer
    opened on all of them shows one recording)."""
    if k == 0:
        return path
    p = Path(path)
    return str(p.with_name(f"{p.stem}.{k}{p.suffix}"))


def _stale_segments(path: str) -> list[Path]:
    """Segment files ``<stem>.<k><suffix>`` (k >= 1) of an earlier run beside ``path``."""
    p = Path(path)
    if not p.parent.is_dir():
        return []
    out = []
    for f in p.parent.iterdir():
        name = f.name
        if name.startswith(f"{p.stem}.") and name.endswith(p.suffix) and f.is_file():
            middle = name[len(p.stem) + 1 : len(name) - len(p.suffix)]
            if middle.isdigit() and int(middle) >= 1:
                out.append(f)
    return out


def chosen_method(row: Mapping[str, object]) -> str:
    """The method chosen for one displacement record: a per-record choice field when the record has one
    (:data:`CHOSEN_METHOD_KEYS`, e.g. a model-selection result), else its ``method`` column."""
    for key in CHOSEN_METHOD_KEYS:
        v = row.get(key)
        if v:
            return str(v)
    return str(row["method"])


class _Camera:
    """Per-camera state of the recorder (paths, colours, annotation classes, primary method and unit)."""

    def __init__(
        self,
        bridge: str,
        camera: str,
        targets: Sequence[tuple[str, str]],
        units: Sequence[str] | None,
        method: str | None,
        half_window_px: int | None,
        site_info: Mapping[str, str] | None = None,
    ) -> None:
        self.paths = CameraPaths(bridge, camera)
        self.site_info = dict(site_info or {})
        self.bridge, self.camera = bridge, camera
        self.targets = [(str(t), str(r)) for t, r in targets]
        self.units = list(units or [])
        self.method = method
        self.half_window_px = half_window_px
        self.primary_unit: dict[str, str] = {}
        self.chosen: dict[str, str] = {}  # unit -> last chosen method logged
        self.colors = _assign_colors(self.targets)
        self.class_ids = {tid: k for k, (tid, _) in enumerate(self.targets)}

    def color(self, target_id: str) -> tuple[int, int, int]:
        if target_id not in self.colors:  # a target the site did not list: still shown
            self.colors[target_id] = _MEASURING_RGB[len(self.colors) % len(_MEASURING_RGB)]
        return self.colors[target_id]

    def spec(self) -> CameraSpec:
        return CameraSpec(self.bridge, self.camera, [t for t, _ in self.targets], self.units)


def _assign_colors(targets: Sequence[tuple[str, str]]) -> dict[str, tuple[int, int, int]]:
    colors: dict[str, tuple[int, int, int]] = {}
    n_ref = n_meas = 0
    for tid, role in targets:
        if role == "reference":
            colors[tid] = _REFERENCE_RGB[n_ref % len(_REFERENCE_RGB)]
            n_ref += 1
        else:
            colors[tid] = _MEASURING_RGB[n_meas % len(_MEASURING_RGB)]
            n_meas += 1
    return colors


class ViewRecorder:
    """Write the inspection view of one or more cameras to a rerun sink (one recording).

    Parameters
    ----------
    bridge, camera
        Site ids of the first camera. Every camera's entities live under ``bridge/<b>/camera/<c>``
        (:class:`~bridgecam.view.paths.CameraPaths`); add more cameras with :meth:`add_camera`.
    targets
        ``(target_id, role)`` pairs in site order; role is ``reference`` or ``measuring``.
    sink
        ``"spawn"`` (start a native viewer), ``"rrd:PATH"`` (write a file), ``"grpc:URL"`` (stream to a running
        viewer or server, ``rerun+http://host:port/proxy``), ``"web"`` (host a gRPC server plus the web viewer)
        or ``"serve"`` (gRPC server only; connect with ``rerun rerun+http://host:port/proxy``).
    server_memory_limit
        Memory the gRPC server (``web``, ``serve``, ``spawn``) keeps for late viewers; the oldest data is
        dropped beyond it, static data never.
    application_id
        Rerun application id.
    web_port, grpc_port
        Ports for ``web``/``serve``/``spawn`` (rerun defaults 9090 / 9876 when None).
    open_browser
        ``web`` only: open the viewer in the local browser.
    units
        Measuring-unit ids, for the camera-motion views of the default blueprint (optional).
    method
        The primary compensation method whose corrected series go to ``…/target/<tid>/corrected``; None: the
        first method seen. Other methods go to ``…/target/<tid>/alt/<method>``.
    series_batch_frames, series_max_latency_s, max_pending_rows
        Series batching (see the module docstring): send after this many frames or seconds, whichever comes
        first. Defaults: 30 frames / 0.5 s for live sinks, 300 frames / 10 s for ``rrd`` (each
        ``send_columns`` call is one chunk with ~2 KB of schema, so files want large batches). The buffer
        never holds more than ``max_pending_rows``.
    window_s
        Visible time window of the default blueprint's series views; None shows everything. Default: 120 s
        for live sinks, everything for ``rrd``.
    flush_timeout_s
        Upper bound on :meth:`flush` / :meth:`close` waiting for the sink.
    site_info
        Extra ``key: value`` lines for the static ``site`` document (e.g. camera model, location).
    recording_id
        Rerun recording id; default ``<bridge>/<camera>`` (several processes logging the same camera share one
        recording). A replay of a whole bridge uses ``<bridge>``.
    half_window_px
        The site's ``detect.half_window_px`` (corner-fit window half-size) when configured; None: detect's
        automatic size from the corner spacing (:func:`bridgecam.view.crops.corner_half_window_px`).
    rrd_segment_chunks
        ``rrd`` only: after this many calls into rerun (``log`` / ``send_columns``, each at most one chunk) the
        file is closed (rerun writes its footer) and the recording goes on in the next segment,
        ``<stem>.1<suffix>``, ``<stem>.2<suffix>``, … beside it (:func:`segment_path`), with the static data and
        the blueprint sent again, so each segment is a whole recording that ``rerun rrd verify`` accepts. This
        bounds the footer's per-chunk metadata that rerun keeps in memory until a file is closed (see the
        module docstring). None or 0: one file, whose memory grows with every chunk logged.

    Raises
    ------
    ViewSinkError
        The sink specification is invalid.
    """

    def __init__(
        self,
        bridge: str,
        camera: str,
        targets: list[tuple[str, str]],
        sink: str,
        server_memory_limit: str = "256MiB",
        application_id: str = "bridgecam",
        web_port: int | None = None,
        grpc_port: int | None = None,
        open_browser: bool = False,
        *,
        units: Sequence[str] | None = None,
        method: str | None = None,
        series_batch_frames: int | None = None,
        series_max_latency_s: float | None = None,
        max_pending_rows: int = 100_000,
        window_s: float | None | str = "auto",
        flush_timeout_s: float = 2.0,
        viewer_memory_limit: str = "2GiB",
        site_info: Mapping[str, str] | None = None,
        recording_id: str | None = None,
        half_window_px: int | None = None,
        rrd_segment_chunks: int | None = DEFAULT_RRD_SEGMENT_CHUNKS,
    ) -> None:
        self.spec = parse_sink(sink)
        to_file = self.spec.kind == "rrd"
        batch = series_batch_frames if series_batch_frames is not None else (300 if to_file else 30)
        latency_s = series_max_latency_s if series_max_latency_s is not None else (10.0 if to_file else 0.5)
        if batch < 1 or max_pending_rows < 1 or latency_s <= 0:
            raise ValueError("series_batch_frames and max_pending_rows must be >= 1, series_max_latency_s > 0")
        self.bridge = bridge
        self.camera = camera
        self._cams: dict[tuple[str, str], _Camera] = {}
        self._styled: set[str] = set()
        self._lock = threading.Lock()
        self._closed = False
        self._buffer = _SeriesBuffer(batch, latency_s, max_pending_rows)
        self.flush_timeout_s = flush_timeout_s
        self.uri: str | None = None  # gRPC URL of a served sink (web, serve, spawn), for logs and tests
        self.rows_sent = 0
        self.crops_logged = 0
        self.chunks = 0  # calls into rerun in the current rrd segment (an upper bound on its chunks)
        self.chunks_total = 0
        self.segments: list[str] = []  # rrd files written, in order (the last one is open)
        if rrd_segment_chunks is not None and rrd_segment_chunks < 0:
            raise ValueError("rrd_segment_chunks must be >= 0 (0 or None: one file)")
        self._segment_chunks = int(rrd_segment_chunks or 0) if to_file else 0
        if window_s == "auto":
            self._window: float | None = None if self.spec.kind == "rrd" else 120.0
        else:
            self._window = None if window_s is None else float(window_s)
        first = _Camera(bridge, camera, targets, units, method, half_window_px, site_info)
        self._cams[(bridge, camera)] = first
        self.blueprint = default_blueprint([first.spec()], window_s=self._window, follow=True)
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id or f"{bridge}/{camera}")
        self._open_sink(server_memory_limit, web_port, grpc_port, open_browser, viewer_memory_limit)
        self._log_static(first)
        log.info("rerun view %s/%s -> %s%s", bridge, camera, self.spec.kind, f" ({self.uri})" if self.uri else "")

    @property
    def targets(self) -> list[tuple[str, str]]:
        """The first camera's targets."""
        return self._cams[(self.bridge, self.camera)].targets

    def paths_of(self, bridge: str | None = None, camera: str | None = None) -> CameraPaths:
        """Entity paths of a camera (default: the first one)."""
        return self._cam(bridge, camera).paths

    def add_camera(
        self,
        bridge: str,
        camera: str,
        targets: Sequence[tuple[str, str]],
        *,
        units: Sequence[str] | None = None,
        method: str | None = None,
        site_info: Mapping[str, str] | None = None,
        half_window_px: int | None = None,
    ) -> None:
        """Add another camera (of this or another bridge) to the recording and re-send the default blueprint,
        which then has one tab per camera."""
        key = (bridge, camera)
        if key in self._cams:
            return
        cam = _Camera(bridge, camera, targets, units, method, half_window_px, site_info)
        self._cams[key] = cam
        self.blueprint = default_blueprint([c.spec() for c in self._cams.values()], window_s=self._window, follow=True)
        with self._lock:
            self._check_open()
            self.rec.send_blueprint(self.blueprint, make_active=False, make_default=True)
        self._log_static(cam)

    def _cam(self, bridge: str | None, camera: str | None) -> _Camera:
        key = (bridge or self.bridge, camera or self.camera)
        try:
            return self._cams[key]
        except KeyError:
            raise ViewInputError(f"camera {key[0]}/{key[1]} was not added to the view (add_camera)") from None

    # ------------------------------------------------------------------ setup
    def _open_sink(
        self,
        server_memory_limit: str,
        web_port: int | None,
        grpc_port: int | None,
        open_browser: bool,
        viewer_memory_limit: str,
    ) -> None:
        spec, bp = self.spec, self.blueprint
        if spec.kind == "rrd":
            Path(spec.target).parent.mkdir(parents=True, exist_ok=True)
            for stale in _stale_segments(spec.target):  # the sink overwrites its file, so its old segments too
                stale.unlink()
            self.rec.save(spec.target, default_blueprint=bp)
            self.segments.append(spec.target)
        elif spec.kind == "grpc":
            self.rec.connect_grpc(spec.target, default_blueprint=bp)
            self.uri = spec.target
        elif spec.kind in ("serve", "web"):
            self.uri = self.rec.serve_grpc(
                grpc_port=grpc_port, default_blueprint=bp, server_memory_limit=server_memory_limit
            )
            if spec.kind == "web":
                rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=self.uri)
        elif spec.kind == "spawn":
            port = 9876 if grpc_port is None else grpc_port
            rr.spawn(
                port=port,
                memory_limit=viewer_memory_limit,
                server_memory_limit=server_memory_limit,
                default_blueprint=bp,
                recording=self.rec,
            )
            self.uri = f"rerun+http://127.0.0.1:{port}/proxy"
        else:  # pragma: no cover - parse_sink rejects everything else
            raise ViewSinkError(spec.kind)

    def _log_static(self, cam: _Camera) -> None:
        with self._lock:
            self._log_static_locked(cam)

    def _log_static_locked(self, cam: _Camera) -> None:
        """The camera's static data: site document, annotation context, overlay and series styles."""
        lines = [f"# {cam.bridge} / {cam.camera}", ""]
        lines += [f"- **{k}**: {v}" for k, v in cam.site_info.items()]
        lines += ["", "| target | role |", "|---|---|"] + [f"| {t} | {r} |" for t, r in cam.targets]
        p = cam.paths
        self._log(p.site, rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)
        self._log_annotations(cam)
        self._log(p.corners, rr.Points2D.from_fields(radii=rr.Radius.ui_points(4.0), show_labels=True), static=True)
        for tid, _ in cam.targets:
            self._style_target(cam, tid)

    def _log(self, path: str, *components: Any, static: bool = False) -> None:
        """``rec.log``, counted: each call is at most one chunk in the sink (caller holds the lock)."""
        self.rec.log(path, *components, static=static)
        self.chunks += 1
        self.chunks_total += 1

    def _send_columns(self, path: str, *, indexes: Any, columns: Any) -> None:
        """``rec.send_columns``, counted: each call is one chunk (caller holds the lock)."""
        self.rec.send_columns(path, indexes=indexes, columns=columns)
        self.chunks += 1
        self.chunks_total += 1

    def _maybe_rotate(self) -> None:
        """Go on in the next rrd segment once this one holds ``rrd_segment_chunks`` (caller holds the lock)."""
        if not self._segment_chunks or self.chunks < self._segment_chunks:
            return
        self.rows_sent += self._buffer.drain(self._send_columns)  # this segment's rows end in it
        self.rec.flush(timeout_sec=self.flush_timeout_s)
        path = segment_path(self.spec.target, len(self.segments))
        # the new file sink replaces the old one, which rerun closes with its footer (and frees its manifest)
        self.rec.save(path, default_blueprint=self.blueprint)
        self.segments.append(path)
        self.chunks = 0
        self._styled.clear()
        for cam in self._cams.values():
            cam.chosen.clear()  # each segment names the method in use from its start
            self._log_static_locked(cam)
        log.info("rerun view %s/%s: rrd segment %d: %s", self.bridge, self.camera, len(self.segments) - 1, path)

    def _style_target(self, cam: _Camera, tid: str) -> None:
        """Static styles of a target's series and crop overlay (caller holds the lock)."""
        p = cam.paths
        if p.crop(tid) in self._styled:
            return
        self._styled.add(p.crop(tid))
        for kind in ("raw", "corrected"):
            for axis in ("dx_mm", "dy_mm"):
                self._style(p.target_series(tid, kind, axis), cam.color(tid), f"{tid} {kind} {axis}", kind == "raw")
        for field in QUALITY_FIELDS:
            for k in (0, 1):
                self._style(p.quality_series(tid, field, k), _QUALITY_RGB[field][k], f"{field} c{k}")
        self._log(
            p.crop_fit(tid),
            rr.Points2D.from_fields(radii=rr.Radius.ui_points(5.0), show_labels=True),
            rr.LineStrips2D.from_fields(radii=rr.Radius.ui_points(1.0), colors=[cam.color(tid)]),
            rr.Boxes2D.from_fields(radii=rr.Radius.ui_points(1.0), colors=[_WINDOW_RGB]),
            static=True,
        )

    def _log_annotations(self, cam: _Camera) -> None:
        """Static annotation context at the camera's ``image``: one class per target (and a yellow 'doubtful'
        twin), keypoints 0/1 = left/right corner joined by a line (caller holds the lock)."""
        classes = []
        for tid, cid in cam.class_ids.items():
            for offset, label, color in (
                (0, tid, cam.color(tid)),
                (_DOUBTFUL_CLASS_OFFSET, f"{tid}?", _DOUBTFUL_RGB),
            ):
                classes.append(
                    rr.ClassDescription(
                        info=rr.AnnotationInfo(id=cid + offset, label=label, color=color),
                        keypoint_annotations=[rr.AnnotationInfo(id=0, label="L"), rr.AnnotationInfo(id=1, label="R")],
                        keypoint_connections=[(0, 1)],
                    )
                )
        self._log(cam.paths.image, rr.AnnotationContext(classes), static=True)

    def _class_id(self, cam: _Camera, target_id: str) -> int:
        """Annotation class of a target (its index); a target the site did not list gets a new class."""
        if target_id not in cam.class_ids:  # caller holds the lock
            cam.class_ids[target_id] = len(cam.class_ids)
            self._log_annotations(cam)
        return cam.class_ids[target_id]

    def _style(self, path: str, color: tuple[int, int, int] | None, name: str, thin: bool = False) -> None:
        """Log the static SeriesLines style of a series once (caller holds the lock)."""
        if path in self._styled:
            return
        self._styled.add(path)
        kwargs: dict[str, object] = {"names": name, "widths": 1.0 if thin else 2.0}
        if color is not None:
            kwargs["colors"] = [color]
        self._log(path, rr.SeriesLines(**kwargs), static=True)  # type: ignore[arg-type]

    def _set_frame_time(self, seq: int, t_capture_ns: int) -> None:
        self.rec.set_time(paths.TIMELINE_FRAME, sequence=int(seq))
        self.rec.set_time(paths.TIMELINE_CAPTURE, timestamp=_ts(t_capture_ns))

    def _maybe_drain(self) -> None:
        if self._buffer.due():
            self.rows_sent += self._buffer.drain(self._send_columns)
        self._maybe_rotate()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("ViewRecorder is closed")

    @property
    def pending_rows(self) -> int:
        """Series rows buffered and not yet handed to rerun (bounded by ``max_pending_rows``)."""
        return self._buffer.pending_rows

    # ------------------------------------------------------------------ data
    def log_thumbnail(
        self,
        seq: int,
        t_capture_ns: int,
        jpeg: bytes,
        full_width: int,
        full_height: int,
        scale: float,
        *,
        bridge: str | None = None,
        camera: str | None = None,
    ) -> None:
        """Log a JPEG thumbnail of the whole frame at the camera's ``image``.

        ``full_width`` x ``full_height`` is the full frame in px and ``scale`` the thumbnail / full size ratio;
        both are logged next to the image (``AnyValues``) so overlays can be mapped back to full-frame px.

        Raises
        ------
        ViewInputError
            ``jpeg`` is empty or not a JPEG (no SOI marker), or ``scale`` is not in (0, 1].
        """
        data = bytes(jpeg)
        if len(data) < 4 or data[:2] != b"\xff\xd8":
            raise ViewInputError("thumbnail is not a JPEG (missing FFD8 start-of-image marker)")
        if not (0.0 < scale <= 1.0):
            raise ViewInputError(f"thumbnail scale must be in (0, 1], got {scale}")
        cam = self._cam(bridge, camera)
        with self._lock:
            self._check_open()
            self._set_frame_time(seq, t_capture_ns)
            self._log(
                cam.paths.image,
                rr.EncodedImage(contents=data, media_type="image/jpeg"),
                rr.AnyValues(
                    full_width_px=int(full_width), full_height_px=int(full_height), thumbnail_scale=float(scale)
                ),
            )
            self._maybe_drain()

    def log_corners(
        self,
        seq: int,
        t_capture_ns: int,
        corners: Mapping[str, NDArray[np.float64]],
        status: Mapping[str, str],
        scale: float,
        *,
        quality: Mapping[str, Mapping[str, NDArray[np.float64]]] | None = None,
        bridge: str | None = None,
        camera: str | None = None,
    ) -> None:
        """Log the corner overlay on the thumbnail and buffer the per-corner fit-quality series.

        Parameters
        ----------
        corners
            target id -> (2, 2) full-frame px, row 0 the left corner (bridgecam.schemas.types.TargetObservation).
        status
            target id -> status name (TargetStatus names, any case; a target missing here counts as ``ok``).
            Only ``ok`` and ``doubtful`` targets with finite corners are drawn; doubtful ones in yellow. Lost
            targets are not drawn, and a frame without drawable targets clears the overlay (never an old
            position).
        scale
            Thumbnail / full-frame size ratio.
        quality
            target id -> ``{"sigma_px", "blur_px", "contrast_dn", "residual_dn"}`` -> (2,) per corner
            (:func:`quality_of`); logged as ``…/target/<t>/fit/<field>/c0|c1`` (NaN kept as a gap).
        """
        cam = self._cam(bridge, camera)
        with self._lock:
            self._check_open()
            pos: list[NDArray[np.float64]] = []
            class_ids: list[int] = []
            for tid, xy in corners.items():
                arr = np.asarray(xy, dtype=np.float64)
                if arr.shape != (2, 2):
                    raise ViewInputError(f"corners of {tid!r} must have shape (2, 2), got {arr.shape}")
                st = str(status.get(tid, "ok")).lower()
                if st not in _DRAWN_STATUSES or not np.all(np.isfinite(arr)):
                    continue
                pos.append((arr + 0.5) * float(scale))
                class_ids.append(self._class_id(cam, tid) + (_DOUBTFUL_CLASS_OFFSET if st == "doubtful" else 0))
            positions = np.concatenate(pos) if pos else np.zeros((0, 2))
            self._set_frame_time(seq, t_capture_ns)
            # Label and colour come from the static annotation context (class = target, keypoint = L/R),
            # so a frame costs positions + two small ids per corner.
            self._log(
                cam.paths.corners,
                rr.Points2D(
                    positions,
                    class_ids=np.repeat(np.asarray(class_ids, dtype=np.uint16), 2),
                    keypoint_ids=np.tile(np.array([0, 1], dtype=np.uint16), len(class_ids)),
                ),
            )
            for tid, fields in (quality or {}).items():
                self._style_target(cam, tid)
                for field in QUALITY_FIELDS:
                    vals = np.asarray(fields.get(field, (math.nan, math.nan)), dtype=np.float64).reshape(-1)
                    if vals.shape != (2,):
                        raise ViewInputError(f"quality {field!r} of {tid!r} must have two values, got {vals.shape}")
                    for k in (0, 1):
                        self._buffer.add(cam.paths.quality_series(tid, field, k), seq, t_capture_ns, float(vals[k]))
            self._maybe_drain()

    def log_crop(
        self,
        crop: Crop,
        corners_xy_px: NDArray[np.float64] | None,
        status: str = "ok",
        *,
        angles_rad: NDArray[np.float64] | None = None,
        bridge: str | None = None,
        camera: str | None = None,
    ) -> None:
        """Log a target's crop (lossless ``Image``) with its fitted corners, edge lines and corner-fit windows.

        ``corners_xy_px``: the corners fitted on this frame (full-frame px) or None; ``angles_rad`` (2, 2): each
        corner's two fitted edge angles (``corners`` fields ``c<k>_theta1_rad, c<k>_theta2_rad``), drawn as both
        edges through each corner (:func:`bridgecam.view.crops.overlay`). Only ``ok`` / ``doubtful`` targets get
        an overlay (doubtful in yellow); otherwise the overlay is cleared, never held.
        """
        px = np.asarray(crop.pixels)
        if px.ndim not in (2, 3) or px.size == 0 or px.dtype not in (np.uint8, np.uint16):
            raise ViewInputError(f"crop of {crop.target_id!r} must be a non-empty uint8/uint16 image, got {px.dtype}")
        cam = self._cam(bridge, camera)
        st = str(status).lower()
        ov = overlay(crop, corners_xy_px, cam.half_window_px, angles_rad) if corners_xy_px is not None else None
        if st not in _DRAWN_STATUSES:
            ov = None
        base = cam.paths.crop(crop.target_id)
        with self._lock:
            self._check_open()
            self._style_target(cam, crop.target_id)
            self._set_frame_time(crop.seq, crop.t_capture_ns)
            self._log(base, rr.Image(px), rr.AnyValues(x0_px=int(crop.x0), y0_px=int(crop.y0), status=st))
            # the whole fit in one entity and one call (each rr.log costs ~1 ms here): corners, edge, windows
            if ov is None:
                fit: list[object] = [
                    rr.Points2D(np.zeros((0, 2))),
                    rr.LineStrips2D([]),
                    rr.Boxes2D(mins=np.zeros((0, 2)), sizes=np.zeros((0, 2))),
                ]
            else:
                rgb = _DOUBTFUL_RGB if st == "doubtful" else cam.color(crop.target_id)
                color = np.array([[*rgb, 255], [*rgb, 255]], dtype=np.uint8)
                fit = [
                    rr.Points2D(ov.corners_xy, labels=["L", "R"], colors=color),
                    rr.LineStrips2D(list(ov.edges_xy), colors=np.array([[*rgb, 255]], dtype=np.uint8)),
                    rr.Boxes2D(mins=ov.window_mins_xy, sizes=np.full((2, 2), ov.window_size_px)),
                ]
            self._log(cam.paths.crop_fit(crop.target_id), *fit)  # type: ignore[arg-type]
            self.crops_logged += 1
            self._maybe_drain()

    def log_displacements(
        self,
        seq: int,
        t_capture_ns: int,
        rows: Sequence[Mapping[str, object]],
        *,
        bridge: str | None = None,
        camera: str | None = None,
    ) -> None:
        """Buffer one frame's displacement rows (Displacement fields) as raw and corrected series.

        Each row needs ``target_id, unit_id, method, raw_dx_mm, raw_dy_mm, dx_mm, dy_mm`` (``dz_mm`` optional).
        The primary method's rows of a target's first unit go to ``…/target/<tid>/raw|corrected/<axis>``;
        other methods to ``…/target/<tid>/alt/<method>/corrected/<axis>``; a second unit of the same target to
        ``…/target/<tid>/units/<unit>/<method>/…``. NaN (or None) values are kept as NaN: a gap, not a value.
        The method chosen for each unit's records (:func:`chosen_method`) goes to ``…/unit/<u>/method`` as a
        text log line whenever it changes.

        Raises
        ------
        ViewInputError
            A row lacks a required key.
        """
        cam = self._cam(bridge, camera)
        p = cam.paths
        with self._lock:
            self._check_open()
            for row in rows:
                try:
                    tid, unit, method = str(row["target_id"]), str(row["unit_id"]), str(row["method"])
                except KeyError as exc:
                    raise ViewInputError(f"displacement row has no {exc.args[0]!r}") from None
                if cam.method is None:
                    cam.method = method
                first_unit = cam.primary_unit.setdefault(tid, unit)
                kinds: tuple[str, ...]
                if unit != first_unit:
                    kinds, alt_method, alt_unit = ("corrected",), method, unit
                elif method != cam.method:
                    kinds, alt_method, alt_unit = ("corrected",), method, None
                else:
                    kinds, alt_method, alt_unit = ("raw", "corrected"), None, None
                if method == cam.method:
                    self._log_chosen(cam, seq, t_capture_ns, unit, chosen_method(row))
                axes = ("dx_mm", "dy_mm", "dz_mm") if "dz_mm" in row else ("dx_mm", "dy_mm")
                for kind in kinds:
                    for axis in axes:
                        if kind == "raw" and axis == "dz_mm":
                            continue
                        value = _f(row, f"raw_{axis}" if kind == "raw" else axis)
                        path = p.target_series(tid, kind, axis, method=alt_method, unit=alt_unit)
                        label = " ".join(x for x in (tid, alt_unit, alt_method, kind, axis) if x)
                        self._style(path, cam.color(tid), label, thin=kind == "raw")
                        self._buffer.add(path, seq, t_capture_ns, value)
            self._maybe_drain()

    def _log_chosen(self, cam: _Camera, seq: int, t_capture_ns: int, unit: str, method: str) -> None:
        """A text line on ``…/unit/<u>/method`` when the unit's chosen method changes (caller holds the lock)."""
        if cam.chosen.get(unit) == method:
            return
        previous = cam.chosen.get(unit)
        cam.chosen[unit] = method
        self._set_frame_time(seq, t_capture_ns)
        text = f"{unit}: {method}" if previous is None else f"{unit}: {previous} -> {method}"
        self._log(cam.paths.method_log(unit), rr.TextLog(text, level=rr.TextLogLevel.INFO))

    def log_motion(
        self,
        seq: int,
        t_capture_ns: int,
        rows: Sequence[Mapping[str, object]],
        *,
        bridge: str | None = None,
        camera: str | None = None,
    ) -> None:
        """Buffer one frame's camera-motion rows (CameraMotion fields) under ``…/unit/<u>/motion/…``.

        Each row needs ``unit_id`` and ``method``; every CameraMotion float field present is logged (grouped
        as translation, rotation, paper K terms and fit quality, see :data:`paths.MOTION_FIELDS`).
        """
        cam = self._cam(bridge, camera)
        with self._lock:
            self._check_open()
            for row in rows:
                try:
                    unit, method = str(row["unit_id"]), str(row["method"])
                except KeyError as exc:
                    raise ViewInputError(f"motion row has no {exc.args[0]!r}") from None
                if cam.method is None:
                    cam.method = method
                alt = None if method == cam.method else method
                for field in paths.MOTION_FIELDS:
                    if field not in row:
                        continue
                    path = cam.paths.motion_series(unit, field, alt)
                    self._style(path, None, " ".join(x for x in (unit, alt, field) if x))
                    self._buffer.add(path, seq, t_capture_ns, _f(row, field))
            self._maybe_drain()

    def log_event(
        self,
        t_ns: int,
        kind: str,
        severity: str,
        subject: str,
        message: str,
        *,
        seq: int | None = None,
        bridge: str | None = None,
        camera: str | None = None,
    ) -> None:
        """Log one event (alarm, lost target, degenerate unit, haze, …) to the camera's ``events`` TextLog.

        ``severity`` is info | warning | alarm | error (also debug, critical); alarms show as ERROR level.
        The event sits on the capture-time timeline at ``t_ns`` (the series' timeline, so selecting it moves
        the cursor of every plot) and, when ``seq`` is given (>= 0), on the frame timeline too.

        Raises
        ------
        ViewInputError
            Unknown severity.
        """
        sev = severity.lower()
        if sev not in _LEVELS:
            raise ViewInputError(f"unknown event severity {severity!r}; expected one of {sorted(_LEVELS)}")
        cam = self._cam(bridge, camera)
        text = f"[{kind}] {subject}: {message}" if subject else f"[{kind}] {message}"
        with self._lock:
            self._check_open()
            self.rec.reset_time()  # no stale frame number from the previous log call on this thread
            if seq is not None and seq >= 0:
                self.rec.set_time(paths.TIMELINE_FRAME, sequence=int(seq))
            self.rec.set_time(paths.TIMELINE_CAPTURE, timestamp=_ts(t_ns))
            self._log(cam.paths.events, rr.TextLog(text, level=_LEVELS[sev], color=_EVENT_RGB.get(sev)))
            self._maybe_rotate()

    def send_series(
        self, path: str, seq: NDArray[np.int64], t_capture_ns: NDArray[np.int64], values: NDArray[Any]
    ) -> int:
        """Send one series' columns at once (the replay path: arrays straight from Parquet batches).

        NaN is kept; returns the number of rows sent. The caller styles the series (see :meth:`style_series`).
        """
        s = np.asarray(seq, dtype=np.int64)
        if s.size == 0:
            return 0
        with self._lock:
            self._check_open()
            self._send_columns(
                path,
                indexes=[
                    rr.TimeColumn(paths.TIMELINE_FRAME, sequence=s),
                    rr.TimeColumn(
                        paths.TIMELINE_CAPTURE, timestamp=np.asarray(t_capture_ns, np.int64).astype("datetime64[ns]")
                    ),
                ],
                columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
            )
            self.rows_sent += int(s.size)
            self._maybe_rotate()
        return int(s.size)

    def style_series(
        self,
        path: str,
        name: str,
        *,
        target_id: str | None = None,
        thin: bool = False,
        bridge: str | None = None,
        camera: str | None = None,
    ) -> None:
        """Static name and colour of a series sent with :meth:`send_series` (once per path)."""
        cam = self._cam(bridge, camera)
        with self._lock:
            if target_id is not None:
                self._style_target(cam, target_id)
            self._style(path, cam.color(target_id) if target_id is not None else None, name, thin)

    def log_chosen_method(
        self,
        seq: int,
        t_capture_ns: int,
        unit: str,
        method: str,
        *,
        bridge: str | None = None,
        camera: str | None = None,
    ) -> None:
        """Log the method chosen for a unit's record when it differs from the last one (replay path)."""
        cam = self._cam(bridge, camera)
        with self._lock:
            self._check_open()
            self._log_chosen(cam, seq, t_capture_ns, unit, method)
            self._maybe_rotate()

    # ------------------------------------------------------------------ lifetime
    def flush(self) -> None:
        """Send buffered series and wait (at most ``flush_timeout_s``) until the sink has the data."""
        with self._lock:
            if self._closed:
                return
            self.rows_sent += self._buffer.drain(self._send_columns)
            self.rec.flush(timeout_sec=self.flush_timeout_s)

    def close(self) -> None:
        """Flush and disconnect (this shuts down a served gRPC server). Idempotent."""
        if self._closed:
            return
        self.flush()
        with self._lock:
            self._closed = True
            self.rec.disconnect()
        log.info("rerun view %s/%s closed (%d series rows sent)", self.bridge, self.camera, self.rows_sent)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def quality_of(
    sigma_xy_px: NDArray[np.float64],
    contrast_dn: NDArray[np.float64],
    blur_px: NDArray[np.float64],
    residual_dn: NDArray[np.float64],
) -> dict[str, NDArray[np.float64]]:
    """Per-corner quality fields of one target observation (``corners`` stream) for :meth:`ViewRecorder.log_corners`.

    ``sigma_px`` is the radial 1-sigma of each corner, ``sqrt(sx^2 + sy^2)`` (px), from the (2, 2) ``sigma_xy_px``.
    """
    s = np.asarray(sigma_xy_px, dtype=np.float64).reshape(2, 2)
    return {
        "sigma_px": np.hypot(s[:, 0], s[:, 1]),
        "contrast_dn": np.asarray(contrast_dn, dtype=np.float64).reshape(2),
        "blur_px": np.asarray(blur_px, dtype=np.float64).reshape(2),
        "residual_dn": np.asarray(residual_dn, dtype=np.float64).reshape(2),
    }
