"""Replay a stored period of one bridge from the Parquet lake into the inspection view (``--from-store``).

Reads the Hive-partitioned lake of docs/storage.md (``<root>/stream=<s>/bridge=<b>/camera=<c>/date=<d>/*.parquet``)
with pyarrow.dataset directly (services never import each other, so not through ``bridgecam.store``): only the
``date=`` folders of the period are visited (partition pruning on ``date``), the time filter is pushed down to
the Parquet statistics, and every stream is streamed in record batches of at most ``batch_rows`` rows with no
read-ahead, each sent to rerun with ``send_columns`` and flushed before the next is read. Memory therefore
stays bounded by a few batches whatever the period's length (tests/test_view_replay.py measures it).

Streams used: ``displacements`` (raw and corrected series, the chosen method), ``motion``, ``corners``
(per-corner fit quality; the overlay of stored crops: corners, both fitted edges, windows), ``events`` (the
log), and, where the store kept them, ``thumbnails`` (thumbnail schema) and ``crops`` (the per-target PNG crops
the store keeps at a few Hz, bridgecam.store.crops, schema messages.TARGET_CROP), decimated further to
``crop_rate_hz`` per target. Without stored pixels the series still replay.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.fs as pafs

from bridgecam.schemas.png import decode_png
from bridgecam.view.crops import Crop, PendingCrops
from bridgecam.view.paths import MOTION_FIELDS, QUALITY_FIELDS
from bridgecam.view.recorder import CHOSEN_METHOD_KEYS, ViewRecorder

__all__ = ["ReplayError", "ReplayReport", "discover_cameras", "replay_store"]

log = logging.getLogger(__name__)

NS_PER_DAY = 86_400 * 1_000_000_000
_TIME_COLUMN = {
    "corners": "t_capture_ns",
    "displacements": "t_capture_ns",
    "motion": "t_capture_ns",
    "events": "t_ns",
    "thumbnails": "t_capture_ns",
    "crops": "t_capture_ns",
}
_PARTITIONING = ds.partitioning(pa.schema([("date", pa.date32())]), flavor="hive")


class ReplayError(ValueError):
    """The replay cannot run as asked (no such store, bridge or camera, bad period)."""


@dataclass
class ReplayReport:
    """What a replay sent, per stream (rows read) and in total."""

    cameras: list[str] = field(default_factory=list)
    rows: dict[str, int] = field(default_factory=dict)
    series_rows: int = 0
    crops: int = 0
    thumbnails: int = 0
    events: int = 0
    batches: int = 0

    def add_rows(self, stream: str, n: int) -> None:
        self.rows[stream] = self.rows.get(stream, 0) + n


def _fs_root(root: str | os.PathLike[str]) -> tuple[pafs.FileSystem, str]:
    text = os.fspath(root)
    if "://" in text and not text.startswith("file://"):
        fs, path = pafs.FileSystem.from_uri(text)
        return fs, path.rstrip("/")
    return pafs.LocalFileSystem(), os.path.abspath(text.removeprefix("file://"))


def _subdirs(fs: pafs.FileSystem, base: str, prefix: str) -> list[str]:
    infos = fs.get_file_info(pafs.FileSelector(base, allow_not_found=True))
    return sorted(
        i.base_name[len(prefix) :]
        for i in infos
        if i.type == pafs.FileType.Directory and i.base_name.startswith(prefix)
    )


def discover_cameras(root: str | os.PathLike[str], bridge: str) -> list[str]:
    """Cameras of ``bridge`` that have any record stream in the lake (sorted)."""
    fs, base = _fs_root(root)
    cams: set[str] = set()
    for stream in ("displacements", "corners", "motion", "events"):
        cams.update(_subdirs(fs, f"{base}/stream={stream}/bridge={bridge}", "camera="))
    return sorted(cams)


def _day(t_ns: int) -> dt.date:
    return dt.date(1970, 1, 1) + dt.timedelta(days=t_ns // NS_PER_DAY)


def _batches(
    fs: pafs.FileSystem,
    base: str,
    stream: str,
    bridge: str,
    camera: str,
    t_from_ns: int,
    t_to_ns: int,
    columns: Sequence[str] | None,
    batch_rows: int,
) -> Iterator[pa.RecordBatch]:
    """Record batches of one stream of one camera with ``t_from_ns <= t < t_to_ns``, in file order, bounded."""
    directory = f"{base}/stream={stream}/bridge={bridge}/camera={camera}"
    info = fs.get_file_info(directory)
    if info.type != pafs.FileType.Directory:
        return
    dataset = ds.dataset(directory, filesystem=fs, format="parquet", partitioning=_PARTITIONING)
    tcol = _TIME_COLUMN[stream]
    names = set(dataset.schema.names)
    if tcol not in names:
        log.warning("replay: %s has no %s column; skipped", directory, tcol)
        return
    cols = None if columns is None else [c for c in columns if c in names]
    flt = (
        (ds.field("date") >= pa.scalar(_day(t_from_ns), pa.date32()))
        & (ds.field("date") <= pa.scalar(_day(max(t_from_ns, t_to_ns - 1)), pa.date32()))
        & (ds.field(tcol) >= t_from_ns)
        & (ds.field(tcol) < t_to_ns)
    )
    scanner = dataset.scanner(
        columns=cols,
        filter=flt,
        batch_size=batch_rows,
        batch_readahead=0,
        fragment_readahead=0,
        use_threads=False,
        # pre_buffer (the default) reads ahead every selected row group of a file: memory then grows with the
        # file, measured here (+26 MB over six 1,000-frame rois files, +6 MB without)
        fragment_scan_options=ds.ParquetFragmentScanOptions(pre_buffer=False),
    )
    for batch in scanner.to_batches():
        if batch.num_rows:
            yield batch


def _np(batch: pa.RecordBatch, name: str, dtype: type = np.float64) -> np.ndarray:
    col = batch.column(name)
    if pa.types.is_floating(col.type):
        return col.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    return np.asarray(col.fill_null(0).to_numpy(zero_copy_only=False), dtype=dtype)


def _strings(batch: pa.RecordBatch, name: str) -> np.ndarray:
    return np.asarray(batch.column(name).to_pylist(), dtype=object)


class _CameraReplay:
    """Replay of one camera's streams into a shared recorder."""

    def __init__(
        self,
        rec: ViewRecorder,
        fs: pafs.FileSystem,
        base: str,
        bridge: str,
        camera: str,
        period: tuple[int, int],
        batch_rows: int,
        crop_rate_hz: float,
        report: ReplayReport,
    ) -> None:
        self.rec, self.fs, self.base = rec, fs, base
        self.bridge, self.camera = bridge, camera
        self.t0, self.t1 = period
        self.batch_rows = batch_rows
        self.crop_interval_ns = int(1e9 / crop_rate_hz) if crop_rate_hz > 0 else 0
        self.report = report
        self.kw = {"bridge": bridge, "camera": camera}
        self.primary_unit: dict[str, str] = {}
        self.method: str | None = None

    def batches(self, stream: str, columns: Sequence[str] | None = None) -> Iterator[pa.RecordBatch]:
        for b in _batches(
            self.fs, self.base, stream, self.bridge, self.camera, self.t0, self.t1, columns, self.batch_rows
        ):
            self.report.add_rows(stream, b.num_rows)
            self.report.batches += 1
            yield b

    def _send(
        self, path: str, seq: np.ndarray, t: np.ndarray, v: np.ndarray, name: str, tid: str | None, thin: bool = False
    ) -> None:
        self.rec.style_series(path, name, target_id=tid, thin=thin, **self.kw)
        self.report.series_rows += self.rec.send_series(path, seq, t, v)

    def displacements(self) -> None:
        p = self.rec.paths_of(**self.kw)
        for b in self.batches("displacements"):
            seq, t = _np(b, "seq", np.int64), _np(b, "t_capture_ns", np.int64)
            tids, units, methods = _strings(b, "target_id"), _strings(b, "unit_id"), _strings(b, "method")
            chosen = methods
            for key in CHOSEN_METHOD_KEYS:  # a per-record choice column, when the store has one
                if key in b.schema.names:
                    alt = _strings(b, key)
                    chosen = np.where([bool(x) for x in alt], alt, methods)
                    break
            if self.method is None:
                self.method = str(methods[0])
            for tid, unit, method in sorted(set(zip(tids, units, methods, strict=True))):
                m = (tids == tid) & (units == unit) & (methods == method)
                first = self.primary_unit.setdefault(tid, unit)
                if unit != first:
                    kinds, a_method, a_unit = ("corrected",), method, unit
                elif method != self.method:
                    kinds, a_method, a_unit = ("corrected",), method, None
                else:
                    kinds, a_method, a_unit = ("raw", "corrected"), None, None
                for kind in kinds:
                    for axis in ("dx_mm", "dy_mm", "dz_mm"):
                        col = f"raw_{axis}" if kind == "raw" else axis
                        if col not in b.schema.names:
                            continue
                        path = p.target_series(tid, kind, axis, method=a_method, unit=a_unit)
                        label = " ".join(x for x in (tid, a_unit, a_method, kind, axis) if x)
                        self._send(path, seq[m], t[m], _np(b, col)[m], label, tid, thin=kind == "raw")
            prim = methods == self.method
            for unit in np.unique(units[prim]):
                mu = prim & (units == unit)
                s_u, t_u, c_u = seq[mu], t[mu], chosen[mu]
                change = np.flatnonzero(np.r_[True, c_u[1:] != c_u[:-1]])
                for k in change:
                    self.rec.log_chosen_method(int(s_u[k]), int(t_u[k]), str(unit), str(c_u[k]), **self.kw)
            self.rec.flush()

    def motion(self) -> None:
        p = self.rec.paths_of(**self.kw)
        for b in self.batches("motion"):
            seq, t = _np(b, "seq", np.int64), _np(b, "t_capture_ns", np.int64)
            units, methods = _strings(b, "unit_id"), _strings(b, "method")
            if self.method is None:
                self.method = str(methods[0])
            for unit in np.unique(units):
                for method in np.unique(methods[units == unit]):
                    m = (units == unit) & (methods == method)
                    alt = None if method == self.method else str(method)
                    for fld in MOTION_FIELDS:
                        if fld in b.schema.names:
                            path = p.motion_series(str(unit), fld, alt)
                            name = " ".join(x for x in (str(unit), alt, fld) if x)
                            self._send(path, seq[m], t[m], _np(b, fld)[m], name, None)
            self.rec.flush()

    def corners(self) -> None:
        """Per-corner fit quality series of every target (sigma radial, blur, contrast, residual)."""
        p = self.rec.paths_of(**self.kw)
        for b in self.batches("corners"):
            seq, t = _np(b, "seq", np.int64), _np(b, "t_capture_ns", np.int64)
            tids = _strings(b, "target_id")
            values: dict[tuple[str, int], np.ndarray] = {}
            for k in (0, 1):
                values[("sigma_px", k)] = np.hypot(_np(b, f"c{k}_sx_px"), _np(b, f"c{k}_sy_px"))
                for fld in ("blur_px", "contrast_dn", "residual_dn"):
                    values[(fld, k)] = _np(b, f"c{k}_{fld}")
            for tid in np.unique(tids):
                m = tids == tid
                for fld in QUALITY_FIELDS:
                    for k in (0, 1):
                        self._send(
                            p.quality_series(str(tid), fld, k),
                            seq[m],
                            t[m],
                            values[(fld, k)][m],
                            f"{fld} c{k}",
                            str(tid),
                        )
            self.rec.flush()

    def events(self) -> None:
        for b in self.batches("events"):
            rows = b.to_pylist()
            for r in rows:
                sev = str(r.get("severity") or "info")
                seq = r.get("seq")
                self.rec.log_event(
                    int(r["t_ns"]),
                    str(r.get("kind") or ""),
                    sev if sev in ("debug", "info", "warning", "alarm", "error", "critical") else "info",
                    str(r.get("subject") or ""),
                    str(r.get("message") or ""),
                    seq=int(seq) if seq is not None and seq >= 0 else None,
                    **self.kw,
                )
                self.report.events += 1
            self.rec.flush()

    def thumbnails(self) -> None:
        for b in self.batches("thumbnails", ["seq", "t_capture_ns", "width", "height", "jpeg", "scale"]):
            for r in b.to_pylist():
                try:
                    self.rec.log_thumbnail(
                        int(r["seq"]),
                        int(r["t_capture_ns"]),
                        r["jpeg"],
                        int(r["width"]),
                        int(r["height"]),
                        float(r["scale"]),
                        **self.kw,
                    )
                    self.report.thumbnails += 1
                except ValueError as exc:
                    log.warning("replay: stored thumbnail seq %s rejected: %s", r.get("seq"), exc)
            self.rec.flush()

    def _corner_lookup(self) -> Iterator[dict[tuple[int, str], tuple[np.ndarray, str, np.ndarray]]]:
        """Per batch of stored corners: (seq, target) -> (corners (2, 2) px, status, edge angles (2, 2) rad; NaN
        in a lake written before ``corners`` version 2)."""
        xy_cols = ["c0_x_px", "c0_y_px", "c1_x_px", "c1_y_px"]
        angle_cols = ["c0_theta1_rad", "c0_theta2_rad", "c1_theta1_rad", "c1_theta2_rad"]
        cols = ["seq", "target_id", "status_name", *xy_cols, *angle_cols]
        for b in _batches(
            self.fs, self.base, "corners", self.bridge, self.camera, self.t0, self.t1, cols, self.batch_rows
        ):
            seq = _np(b, "seq", np.int64)
            xy = np.stack([_np(b, c) for c in xy_cols], axis=1).reshape(-1, 2, 2)
            nan = np.full(b.num_rows, np.nan)
            names = b.schema.names
            ang = np.stack([_np(b, c) if c in names else nan for c in angle_cols], axis=1).reshape(-1, 2, 2)
            tids, st = _strings(b, "target_id"), _strings(b, "status_name")
            yield {(int(seq[i]), str(tids[i])): (xy[i], str(st[i]), ang[i]) for i in range(b.num_rows)}

    def crops(self) -> None:
        """Stored crops (``crops``), decimated per target, each drawn with the corners fitted on it.

        A merge join on ``seq`` of two ascending streams: at most one batch of corners and one of crops is held
        at a time, and a crop is decoded only when it is shown.
        """
        pending = PendingCrops(self.crop_interval_ns, max_pending=1)
        lookup_iter = self._corner_lookup()
        lookup: dict[tuple[int, str], tuple[np.ndarray, str, np.ndarray]] = {}
        max_seq = -1
        cols = ["seq", "t_capture_ns", "target_id", "x0", "y0", "w", "h", "dtype", "png"]
        for b in self.batches("crops", cols):
            seqs, ts, tids = _np(b, "seq", np.int64), _np(b, "t_capture_ns", np.int64), _strings(b, "target_id")
            for i in range(b.num_rows):
                tid, seq, t = str(tids[i]), int(seqs[i]), int(ts[i])
                if not pending.wants(tid, t):
                    continue  # decided before any pixel is decoded
                crop = _crop_of(b, i, tid, seq, t)
                if crop is None:
                    continue
                pending.offer(crop)
                pending.take(tid, seq)
                while max_seq < seq:
                    nxt = next(lookup_iter, None)
                    if nxt is None:
                        max_seq = math.inf  # type: ignore[assignment]
                        break
                    lookup = nxt
                    max_seq = max((s for s, _ in lookup), default=max_seq)
                corners, status, angles = lookup.get((seq, tid), (None, "lost", None))
                self.rec.log_crop(crop, corners, status, angles_rad=angles, **self.kw)
                self.report.crops += 1
            self.rec.flush()


def _crop_of(b: pa.RecordBatch, i: int, tid: str, seq: int, t: int) -> Crop | None:
    """Row ``i`` of a stored ``crops`` batch as a Crop, None (logged) when its PNG is bad or disagrees with its
    stored size or dtype."""
    w, h = (int(b.column(n)[i].as_py()) for n in ("w", "h"))
    dtype = str(b.column("dtype")[i].as_py())
    raw = b.column("png")[i].as_py()
    try:
        px = decode_png(raw or b"")
    except ValueError as exc:
        log.warning("replay: stored crop of %s at seq %d is not a readable PNG (%s); skipped", tid, seq, exc)
        return None
    if px.shape[:2] != (h, w) or px.dtype.name != dtype:
        log.warning("replay: stored crop of %s at seq %d is %s %s, not %dx%d %s; skipped",
                    tid, seq, px.shape, px.dtype, h, w, dtype)  # fmt: skip
        return None
    return Crop(seq, t, tid, int(b.column("x0")[i].as_py()), int(b.column("y0")[i].as_py()), px)


def _discover_targets(
    fs: pafs.FileSystem, base: str, bridge: str, camera: str, t0: int, t1: int, batch_rows: int
) -> tuple[list[tuple[str, str]], list[str]]:
    """(target, role) in first-seen order and unit ids, from the period's displacements and corners."""
    targets: dict[str, str] = {}
    units: dict[str, None] = {}
    for b in _batches(fs, base, "displacements", bridge, camera, t0, t1, ["target_id", "role", "unit_id"], batch_rows):
        for tid, role, unit in zip(*(b.column(n).to_pylist() for n in ("target_id", "role", "unit_id")), strict=True):
            targets.setdefault(str(tid), str(role or "measuring"))
            units.setdefault(str(unit))
    for b in _batches(fs, base, "corners", bridge, camera, t0, t1, ["target_id"], batch_rows):
        for tid in pc.unique(b.column("target_id")).to_pylist():
            targets.setdefault(str(tid), "measuring")
    return list(targets.items()), list(units)


def replay_store(
    root: str | os.PathLike[str],
    bridge: str,
    t_from_ns: int,
    t_to_ns: int,
    sink: str,
    *,
    cameras: Sequence[str] | None = None,
    batch_rows: int = 8192,
    crop_rate_hz: float = 2.0,
    **recorder_kwargs: object,
) -> ReplayReport:
    """Replay ``bridge``'s stored period ``[t_from_ns, t_to_ns)`` into ``sink`` (one recording ``<bridge>``,
    one blueprint tab per camera).

    Parameters
    ----------
    root
        Store root (local path or a pyarrow filesystem URI such as ``s3://bucket/prefix``).
    cameras
        Cameras to replay (default: every camera of the bridge in the lake).
    batch_rows
        Rows per record batch read (the memory bound: a few batches of this size are held at once).
    crop_rate_hz
        Stored crops shown per target and second of capture time (0: every stored crop).
    recorder_kwargs
        Passed to :class:`~bridgecam.view.recorder.ViewRecorder` (e.g. ``server_memory_limit``).

    Raises
    ------
    ReplayError
        Empty period, missing store, or no camera of ``bridge`` in it.
    """
    if t_to_ns <= t_from_ns:
        raise ReplayError(f"empty period: --to ({t_to_ns}) must be after --from ({t_from_ns})")
    if batch_rows < 1:
        raise ReplayError("batch_rows must be >= 1")
    fs, base = _fs_root(root)
    if fs.get_file_info(base).type != pafs.FileType.Directory:
        raise ReplayError(f"no store at {root}")
    cams = list(cameras) if cameras else discover_cameras(root, bridge)
    if not cams:
        raise ReplayError(f"bridge {bridge!r} has no data in the store {root}")
    # each batch is flushed before the next is read; the flush must really wait (a live view gives up after 2 s)
    # or a sink slower than the reader piles the period up in rerun's queue
    recorder_kwargs.setdefault("flush_timeout_s", 120.0)
    report = ReplayReport(cameras=cams)
    rec: ViewRecorder | None = None
    try:
        for cam in cams:
            targets, units = _discover_targets(fs, base, bridge, cam, t_from_ns, t_to_ns, batch_rows)
            if rec is None:
                rec = ViewRecorder(bridge, cam, targets, sink, units=units, recording_id=bridge, **recorder_kwargs)  # type: ignore[arg-type]
            else:
                rec.add_camera(bridge, cam, targets, units=units)
        assert rec is not None
        for cam in cams:
            r = _CameraReplay(rec, fs, base, bridge, cam, (t_from_ns, t_to_ns), batch_rows, crop_rate_hz, report)
            r.displacements()
            r.motion()
            r.corners()
            r.events()
            r.thumbnails()
            r.crops()
            log.info("replayed %s/%s: %s", bridge, cam, report.rows)
    finally:
        if rec is not None:
            rec.close()
    return report
