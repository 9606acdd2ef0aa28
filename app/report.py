"""``bridgecam report``: per target of a bridge, a self-contained HTML report of a period, read from the Parquet lake.

    bridgecam report --root data/demo/store --bridge demo-bridge --from 2026-12-16T10:00Z --to 2026-12-16T11:00Z \\
        --out data/report [--camera cam0] [--targets T2 T3] [--method full_pose] [--threshold-mm 4]

Each target's page (``<out>/<bridge>_<camera>_<target>.html``, images inline as PNG, nothing fetched) shows the
raw and corrected displacement (x and y) with the uncertainty band (±2σ from ``sigma_dx_mm``/``sigma_dy_mm``),
the Welch spectrum with the first natural frequencies picked, those frequencies tracked window by window over the
period, a table of peaks, RMS and exceedances, and the target's alarm events. ``index.html`` links the pages and
``report.json`` holds every number for scripts. The lake is read one window (``--window-s``) at a time through
the store's history reader (:func:`bridgecam.store.history.query_history`), so memory stays bounded by the window
and the plot resolution, not by the period. The analysis is :mod:`bridgecam.app.modal`.
"""

from __future__ import annotations

import argparse
import base64
import datetime as dt
import html
import io
import json
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pyarrow.fs as pafs

from bridgecam.app import modal
from bridgecam.common.progress import Progress
from bridgecam.store.fs import filesystem_for, join
from bridgecam.store.history import StoreQueryError, query_history

log = logging.getLogger("bridgecam.app.report")

COLUMNS = [
    "t_capture_ns",
    "target_id",
    "role",
    "method",
    "raw_dx_mm",
    "raw_dy_mm",
    "dx_mm",
    "dy_mm",
    "sigma_dx_mm",
    "sigma_dy_mm",
]
SERIES = ("raw_dx_mm", "raw_dy_mm", "dx_mm", "dy_mm")
METHOD_PREFERENCE = ("full_pose", "paper", "none")


class ReportError(ValueError):
    """The report cannot be made as asked (no data, bad time, unknown camera)."""


def parse_time(text: str) -> int:
    """ns since the Unix epoch from an integer (ns) or an ISO 8601 time (``Z`` or an offset; naive is UTC)."""
    t = text.strip()
    if t.lstrip("-").isdigit():
        return int(t)
    try:
        d = dt.datetime.fromisoformat(t.replace("Z", "+00:00"))
    except ValueError:
        raise ReportError(f"{text!r} is neither ns since the epoch nor an ISO 8601 time") from None
    if d.tzinfo is None:
        d = d.replace(tzinfo=dt.UTC)
    return int(round(d.timestamp() * 1e9))


# ----------------------------------------------------------------------------------------------- accumulation


class Envelope:
    """Min, max and mean of a series in ``n`` equal time buckets over ``[t0, t1)``: the plotted curve."""

    def __init__(self, t0_ns: int, t1_ns: int, n: int = 1500) -> None:
        self.t0, self.t1, self.n = t0_ns, t1_ns, n
        self.lo = np.full(n, np.inf)
        self.hi = np.full(n, -np.inf)
        self.sum = np.zeros(n)
        self.count = np.zeros(n)

    def add(self, t_ns: np.ndarray, x: np.ndarray) -> None:
        ok = np.isfinite(x)
        if not ok.any():
            return
        k = ((t_ns[ok] - self.t0) * self.n // max(self.t1 - self.t0, 1)).astype(np.int64).clip(0, self.n - 1)
        np.minimum.at(self.lo, k, x[ok])
        np.maximum.at(self.hi, k, x[ok])
        np.add.at(self.sum, k, x[ok])
        np.add.at(self.count, k, 1)

    def curves(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(t_ns, lo, mean, hi)`` of the buckets that hold data."""
        m = self.count > 0
        t = self.t0 + (np.arange(self.n) + 0.5) * (self.t1 - self.t0) / self.n
        return t[m], self.lo[m], self.sum[m] / self.count[m], self.hi[m]


@dataclass
class TargetAccumulator:
    target: str
    role: str
    t0_ns: int
    t1_ns: int
    threshold_mm: float | None
    stats: dict[str, modal.RunningStats] = field(default_factory=dict)
    env: dict[str, Envelope] = field(default_factory=dict)
    windows: list[tuple[int, int, float]] = field(default_factory=list)  # t_start_ns, samples, fs_hz
    psds: list[np.ndarray] = field(default_factory=list)  # per window: PSD(dx) + PSD(dy)
    psd_x: list[np.ndarray] = field(default_factory=list)
    psd_y: list[np.ndarray] = field(default_factory=list)
    f_hz: np.ndarray | None = None
    filled: list[float] = field(default_factory=list)
    sigma_sum: dict[str, float] = field(default_factory=lambda: {"x": 0.0, "y": 0.0})
    sigma_n: dict[str, int] = field(default_factory=lambda: {"x": 0, "y": 0})

    def __post_init__(self) -> None:
        for s in SERIES:
            self.stats[s] = modal.RunningStats(self.threshold_mm if not s.startswith("raw") else None)
            self.env[s] = Envelope(self.t0_ns, self.t1_ns)
        for s in ("band_dx", "band_dy"):
            self.env[s] = Envelope(self.t0_ns, self.t1_ns)

    def add_window(self, t_start_ns: int, cols: dict[str, np.ndarray], resolution_hz: float) -> None:
        t = cols["t_capture_ns"]
        for s in SERIES:
            self.stats[s].add(t, cols[s])
            self.env[s].add(t, cols[s])
        for ax in ("x", "y"):
            sig = cols[f"sigma_d{ax}_mm"]
            ok = np.isfinite(sig)
            self.sigma_sum[ax] += float(sig[ok].sum())
            self.sigma_n[ax] += int(ok.sum())
            self.env[f"band_d{ax}"].add(t, 2.0 * sig)
        ux = modal.uniform(t, cols["dx_mm"])
        uy = modal.uniform(t, cols["dy_mm"])
        if ux is None or uy is None:
            return
        n = min(ux.values.size, uy.values.size)
        if self.f_hz is None:
            nper = modal.nperseg_for(ux.fs_hz, resolution_hz, n)
            if n < nper:
                return
        else:
            nper = 2 * (self.f_hz.size - 1)
            if n < nper:
                return  # a short last window: too few samples for one segment at the chosen resolution
        fx, px = modal.spectrum(ux.values[:n], ux.fs_hz, nper)
        _, py = modal.spectrum(uy.values[:n], uy.fs_hz, nper)
        if self.f_hz is None:
            self.f_hz = fx
        elif fx.size != self.f_hz.size or not np.allclose(fx, self.f_hz):
            px, py = np.interp(self.f_hz, fx, px), np.interp(self.f_hz, fx, py)
        self.psd_x.append(px)
        self.psd_y.append(py)
        self.psds.append(px + py)
        self.windows.append((t_start_ns, n, ux.fs_hz))
        self.filled.append(ux.filled)

    def sigma_median_like(self, ax: str) -> float:
        n = self.sigma_n[ax]
        return self.sigma_sum[ax] / n if n else float("nan")


@dataclass
class TargetReport:
    target: str
    role: str
    method: str
    modes_hz: list[float]
    resolution_hz: float
    tracking: list[dict[str, Any]]
    stats: dict[str, dict[str, float | int]]
    mean_sigma_mm: dict[str, float]
    filled_fraction: float
    alarms: list[dict[str, Any]]
    html_path: str


# ------------------------------------------------------------------------------------------------ reading


def cameras_of(fs: pafs.FileSystem, root: str, bridge: str) -> list[str]:
    base = join(root, "stream=displacements", f"bridge={bridge}")
    infos = fs.get_file_info(pafs.FileSelector(base, allow_not_found=True))
    return sorted(
        i.base_name[7:] for i in infos if i.type == pafs.FileType.Directory and i.base_name.startswith("camera=")
    )


def _choose_method(methods: set[str], asked: str | None) -> str:
    if asked is not None:
        if asked not in methods:
            raise ReportError(f"no rows of method {asked!r} in the first window with data (found {sorted(methods)})")
        return asked
    for m in METHOD_PREFERENCE:
        if m in methods:
            return m
    return sorted(methods)[0]


def build_report(
    root: str,
    bridge: str,
    t_from_ns: int,
    t_to_ns: int,
    out: Path,
    *,
    camera: str | None = None,
    targets: list[str] | None = None,
    method: str | None = None,
    threshold_mm: float | None = None,
    window_s: float = 600.0,
    resolution_hz: float = 0.05,
    n_modes: int = 3,
    f_min_hz: float = 0.2,
    f_max_hz: float | None = None,
    fs: pafs.FileSystem | None = None,
) -> dict[str, TargetReport]:
    """Write the reports of one camera of ``bridge`` for ``[t_from_ns, t_to_ns)``; returns them by target."""
    if t_to_ns <= t_from_ns:
        raise ReportError("--to must be after --from")
    if fs is None:
        fs, root = filesystem_for(root)
    cams = cameras_of(fs, root, bridge)
    if camera is None:
        if not cams:
            raise ReportError(f"no displacements of bridge {bridge!r} under {root}")
        camera = cams[0]
        if len(cams) > 1:
            log.info("bridge %s has cameras %s; reporting %s (use --camera)", bridge, cams, camera)
    elif camera not in cams:
        raise ReportError(f"no displacements of {bridge}/{camera} under {root} (cameras: {cams})")
    step = int(window_s * 1e9)
    starts = list(range(t_from_ns, t_to_ns, step))
    acc: dict[str, TargetAccumulator] = {}
    chosen: str | None = None
    bar = Progress(len(starts), "report", unit="window", logger=log)
    for w0 in starts:
        w1 = min(w0 + step, t_to_ns)
        table = query_history(root, fs, "displacements", bridge, camera, None, w0, w1, columns=COLUMNS)
        bar.update(1)
        if table.num_rows == 0:
            continue
        if chosen is None:  # the first window with data decides; later windows without that method add nothing
            chosen = _choose_method(set(table.column("method").unique().to_pylist()), method)
        table = table.filter(pc.equal(table.column("method"), chosen))
        for tid in table.column("target_id").unique().to_pylist():
            if targets and tid not in targets:
                continue
            part = table.filter(pc.equal(table.column("target_id"), tid))
            if tid not in acc:
                role = part.column("role")[0].as_py()
                acc[tid] = TargetAccumulator(tid, role, t_from_ns, t_to_ns, threshold_mm)
            cols = {c: part.column(c).to_numpy() for c in COLUMNS if c not in ("target_id", "role", "method")}
            acc[tid].add_window(w0, cols, resolution_hz)
    bar.close()
    if not acc:
        raise ReportError(
            f"no displacements of {bridge}/{camera} between the two times" + (f" for {targets}" if targets else "")
        )
    events = _alarm_events(root, fs, bridge, camera, t_from_ns, t_to_ns)
    out.mkdir(parents=True, exist_ok=True)
    reports = {}
    for tid, a in sorted(acc.items()):
        reports[tid] = _finish(a, chosen or "?", bridge, camera, n_modes, f_min_hz, f_max_hz, events.get(tid, []), out)
    _write_index(out, bridge, camera, t_from_ns, t_to_ns, reports)
    return reports


def _alarm_events(
    root: str, fs: pafs.FileSystem, bridge: str, camera: str, t0: int, t1: int
) -> dict[str, list[dict[str, Any]]]:
    try:
        ev = query_history(
            root, fs, "events", bridge, camera, None, t0, t1, columns=["t_ns", "kind", "severity", "subject", "message"]
        )
    except StoreQueryError:
        return {}
    if ev.num_rows:
        ev = ev.filter(pc.starts_with(ev.column("kind"), "alarm_"))
    out: dict[str, list[dict[str, Any]]] = {}
    for row in ev.to_pylist()[:10_000]:
        out.setdefault(row["subject"], []).append(row)
    return out


def _finish(
    a: TargetAccumulator,
    method: str,
    bridge: str,
    camera: str,
    n_modes: int,
    f_min_hz: float,
    f_max_hz: float | None,
    alarms: list[dict[str, Any]],
    out: Path,
) -> TargetReport:
    modes: list[float] = []
    tracking: list[dict[str, Any]] = []
    res = float("nan")
    psd = px = py = None
    if a.psds and a.f_hz is not None:
        w = np.array([n for _, n, _ in a.windows], dtype=float)
        psd = np.average(np.stack(a.psds), axis=0, weights=w)
        px = np.average(np.stack(a.psd_x), axis=0, weights=w)
        py = np.average(np.stack(a.psd_y), axis=0, weights=w)
        res = float(a.f_hz[1] - a.f_hz[0])
        modes = modal.pick_modes(a.f_hz, psd, n_modes, f_min_hz, f_max_hz)
        band = max(3 * res, 0.1 * min(modes)) if modes else 0.0
        for (t0, n, fs_hz), p in zip(a.windows, a.psds):
            tracking.append(
                {"t_start_ns": t0, "samples": n, "fs_hz": fs_hz, "modes_hz": modal.track_modes(a.f_hz, p, modes, band)}
            )
    stats = {
        s: {
            "n": st.n,
            "missing": st.n_nan,
            "min_mm": st.min,
            "max_mm": st.max,
            "peak_mm": st.peak,
            "t_peak_ns": st.t_max_ns if abs(st.max) >= abs(st.min) else st.t_min_ns,
            "mean_mm": st.mean,
            "rms_mm": st.rms,
            "std_mm": st.std,
            "exceedances": st.exceedances if st.threshold is not None else -1,
            "time_above_s": st.samples_above * (1.0 / a.windows[0][2] if a.windows else float("nan"))
            if st.threshold is not None
            else float("nan"),
        }
        for s, st in a.stats.items()
    }
    path = out / f"{bridge}_{camera}_{a.target}.html"
    rep = TargetReport(
        target=a.target,
        role=a.role,
        method=method,
        modes_hz=modes,
        resolution_hz=res,
        tracking=tracking,
        stats=stats,
        mean_sigma_mm={"dx": a.sigma_median_like("x"), "dy": a.sigma_median_like("y")},
        filled_fraction=float(np.mean(a.filled)) if a.filled else float("nan"),
        alarms=alarms,
        html_path=str(path),
    )
    path.write_text(_page(a, rep, bridge, camera, psd, px, py), encoding="utf-8")
    return rep


# -------------------------------------------------------------------------------------------------- output


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=96, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return '<img alt="plot" src="data:image/png;base64,' + base64.b64encode(buf.getvalue()).decode() + '">'


def _times(t_ns: np.ndarray) -> np.ndarray:
    return np.asarray(t_ns, dtype="int64").astype("datetime64[ns]").astype("datetime64[ms]")


def _plots(a: TargetAccumulator, rep: TargetReport, psd: Any, px: Any, py: Any) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    imgs = []
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    for ax, axis in zip(axes, ("x", "y")):
        t, lo, mean, hi = a.env[f"raw_d{axis}_mm"].curves()
        ax.fill_between(_times(t), lo, hi, color="0.55", alpha=0.5, lw=0.5, label="raw (Eq. 2, no compensation)")
        t, lo, mean, hi = a.env[f"d{axis}_mm"].curves()
        tb, _, band, _ = a.env[f"band_d{axis}"].curves()
        if tb.size == t.size:
            ax.fill_between(_times(t), lo - band, hi + band, color="tab:blue", alpha=0.2, lw=0, label="±2σ")
        ax.fill_between(_times(t), lo, hi, color="tab:blue", alpha=0.7, lw=0.5, label=f"corrected ({rep.method})")
        ax.plot(_times(t), mean, color="navy", lw=0.5)
        if a.threshold_mm is not None:
            for s in (-1, 1):
                ax.axhline(s * a.threshold_mm, color="tab:red", lw=0.8, ls="--")
        ax.set_ylabel(f"d{axis} (mm)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time (UTC)")
    fig.suptitle(
        f"{a.target}: displacement (min-max per {(a.t1_ns - a.t0_ns) / 1e9 / a.env['dy_mm'].n:.2g} s, mean line)"
    )
    imgs.append(_png(fig))
    if psd is not None and a.f_hz is not None:
        fig, ax = plt.subplots(figsize=(10, 3.5))
        ax.semilogy(a.f_hz[1:], px[1:], lw=0.8, label="dx")
        ax.semilogy(a.f_hz[1:], py[1:], lw=0.8, label="dy")
        for m in rep.modes_hz:
            ax.axvline(m, color="tab:red", lw=0.8, ls=":")
            ax.annotate(f"{m:.3f} Hz", (m, float(np.max(psd))), rotation=90, fontsize=8, va="top", ha="right")
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel("PSD (mm²/Hz)")
        ax.set_title(f"Welch spectrum, resolution {rep.resolution_hz:.3f} Hz")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3, which="both")
        imgs.append(_png(fig))
    if rep.tracking and rep.modes_hz:
        fig, ax = plt.subplots(figsize=(10, 3.0))
        t = _times(np.array([w["t_start_ns"] for w in rep.tracking]))
        f = np.array([w["modes_hz"] for w in rep.tracking], dtype=float)
        for k, m in enumerate(rep.modes_hz):
            ax.plot(t, f[:, k], "o-", ms=3, lw=0.8, label=f"mode {k + 1} ({m:.3f} Hz)")
        ax.set_ylabel("frequency (Hz)")
        ax.set_xlabel("window start (UTC)")
        ax.set_title("natural frequencies tracked per window")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        imgs.append(_png(fig))
    return imgs


def _iso(t_ns: int) -> str:
    return dt.datetime.fromtimestamp(t_ns / 1e9, tz=dt.UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + "Z"


def _f(v: float, fmt: str = ".3f") -> str:
    return "—" if v is None or not np.isfinite(v) else format(v, fmt)


_CSS = (
    "body{font-family:sans-serif;margin:2em;max-width:1100px}table{border-collapse:collapse;margin:1em 0}"
    "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#eee}img{max-width:100%}"
)


def _page(a: TargetAccumulator, rep: TargetReport, bridge: str, camera: str, psd: Any, px: Any, py: Any) -> str:
    e = html.escape
    rows = []
    for s, st in rep.stats.items():
        rows.append(
            f"<tr><th>{e(s)}</th><td>{st['n']}</td><td>{st['missing']}</td><td>{_f(st['min_mm'])}</td>"
            f"<td>{_f(st['max_mm'])}</td><td>{_f(st['peak_mm'])}</td><td>{_iso(int(st['t_peak_ns'])) if st['n'] else '—'}</td>"
            f"<td>{_f(st['mean_mm'])}</td><td>{_f(st['rms_mm'])}</td><td>{_f(st['std_mm'])}</td>"
            f"<td>{st['exceedances'] if st['exceedances'] >= 0 else '—'}</td><td>{_f(st['time_above_s'], '.2f')}</td></tr>"
        )
    modes = "".join(f"<tr><th>mode {k + 1}</th><td>{m:.3f} Hz</td></tr>" for k, m in enumerate(rep.modes_hz))
    track_head = "".join(f"<th>mode {k + 1} (Hz)</th>" for k in range(len(rep.modes_hz)))
    track = "".join(
        f"<tr><td>{_iso(w['t_start_ns'])}</td><td>{w['samples']}</td>"
        + "".join(f"<td>{_f(f)}</td>" for f in w["modes_hz"])
        + "</tr>"
        for w in rep.tracking
    )
    alarms = "".join(
        f"<tr><td>{_iso(r['t_ns'])}</td><td>{e(r['kind'])}</td><td>{e(r['severity'])}</td><td style='text-align:left'>{e(r['message'])}</td></tr>"
        for r in rep.alarms
    )
    thr = f"{a.threshold_mm:g} mm" if a.threshold_mm is not None else "none given (--threshold-mm)"
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{e(bridge)}/{e(camera)} {e(a.target)}</title><style>{_CSS}</style></head><body>
<h1>{e(bridge)} / {e(camera)} — target {e(a.target)} ({e(a.role)})</h1>
<p>{_iso(a.t0_ns)} to {_iso(a.t1_ns)}; compensation method <b>{e(rep.method)}</b>; exceedance threshold {e(thr)};
mean σ: dx {_f(rep.mean_sigma_mm["dx"], ".4f")} mm, dy {_f(rep.mean_sigma_mm["dy"], ".4f")} mm (band: ±2σ);
{_f(100 * rep.filled_fraction, ".1f")} % of the spectral samples interpolated over gaps.</p>
{"".join(_plots(a, rep, psd, px, py))}
<h2>Natural frequencies (Welch, dx + dy, resolution {_f(rep.resolution_hz)} Hz)</h2>
<table>{modes or "<tr><td>no clear peak</td></tr>"}</table>
<h2>Peaks, RMS and exceedances</h2>
<table><tr><th>series</th><th>samples</th><th>missing</th><th>min (mm)</th><th>max (mm)</th><th>peak |d| (mm)</th>
<th>peak at</th><th>mean (mm)</th><th>RMS (mm)</th><th>std (mm)</th><th>exceedances</th><th>time above (s)</th></tr>
{"".join(rows)}</table>
<h2>Frequencies per window</h2>
<table><tr><th>window start</th><th>samples</th>{track_head}</tr>{track}</table>
<h2>Alarm events</h2>
<table><tr><th>time</th><th>kind</th><th>severity</th><th>message</th></tr>{alarms or "<tr><td colspan=4>none</td></tr>"}</table>
<p><small>bridgecam report — RMS about the datum (zero); an exceedance is a run of samples with |d| above the threshold.</small></p>
</body></html>
"""


def _jsonable(v: Any) -> Any:
    if isinstance(v, float):
        return v if np.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return v


def _write_index(out: Path, bridge: str, camera: str, t0: int, t1: int, reports: dict[str, TargetReport]) -> None:
    e = html.escape
    rows = "".join(
        f"<tr><td style='text-align:left'><a href='{e(Path(r.html_path).name)}'>{e(t)}</a></td><td>{e(r.role)}</td>"
        f"<td>{', '.join(f'{m:.3f}' for m in r.modes_hz) or '—'}</td><td>{_f(r.stats['dy_mm']['peak_mm'])}</td>"
        f"<td>{_f(r.stats['dy_mm']['rms_mm'])}</td><td>{len(r.alarms)}</td></tr>"
        for t, r in reports.items()
    )
    (out / "index.html").write_text(
        f"""<!doctype html><html><head><meta charset="utf-8"><title>{e(bridge)} report</title><style>{_CSS}</style></head>
<body><h1>{e(bridge)} / {e(camera)}: {_iso(t0)} to {_iso(t1)}</h1>
<table><tr><th>target</th><th>role</th><th>natural frequencies (Hz)</th><th>peak |dy| (mm)</th><th>RMS dy (mm)</th>
<th>alarm events</th></tr>{rows}</table></body></html>
""",
        encoding="utf-8",
    )
    doc = {
        "bridge": bridge,
        "camera": camera,
        "t_from_ns": t0,
        "t_to_ns": t1,
        "targets": {t: _jsonable(vars(r)) for t, r in reports.items()},
    }
    (out / "report.json").write_text(json.dumps(doc, indent=1, sort_keys=True), encoding="utf-8")


# ----------------------------------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", required=True, help="store root (local path or s3://bucket/prefix)")
    p.add_argument("--bridge", required=True)
    p.add_argument("--camera", default=None, help="default: the bridge's first camera")
    p.add_argument("--from", dest="t_from", required=True, help="start, ISO 8601 (UTC unless an offset) or ns")
    p.add_argument("--to", dest="t_to", required=True, help="end (exclusive)")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--targets", nargs="*", default=None, help="default: every target with data")
    p.add_argument("--method", default=None, help="compensation method (default full_pose, else paper, else none)")
    p.add_argument("--threshold-mm", type=float, default=None, help="exceedance threshold of |dx|, |dy|")
    p.add_argument("--window-s", type=float, default=600.0, help="tracking window and read chunk (default 600 s)")
    p.add_argument("--resolution-hz", type=float, default=0.05, help="Welch resolution fs/nperseg (default 0.05)")
    p.add_argument("--modes", type=int, default=3, help="natural frequencies to pick (default 3)")
    p.add_argument("--f-min-hz", type=float, default=0.2)
    p.add_argument("--f-max-hz", type=float, default=None)
    p.add_argument("--s3-endpoint", default=None)


def run(args: argparse.Namespace) -> int:
    try:
        t0, t1 = parse_time(args.t_from), parse_time(args.t_to)
        fs, root = filesystem_for(args.root, s3_endpoint=args.s3_endpoint)
        reports = build_report(
            root,
            args.bridge,
            t0,
            t1,
            args.out,
            camera=args.camera,
            targets=args.targets,
            method=args.method,
            threshold_mm=args.threshold_mm,
            window_s=args.window_s,
            resolution_hz=args.resolution_hz,
            n_modes=args.modes,
            f_min_hz=args.f_min_hz,
            f_max_hz=args.f_max_hz,
            fs=fs,
        )
    except (ReportError, StoreQueryError) as exc:
        print(f"bridgecam report: {exc}", file=sys.stderr)
        return 2
    for t, r in reports.items():
        modes = ", ".join(f"{m:.3f}" for m in r.modes_hz) or "none"
        print(f"{t:8} {r.role:10} modes {modes} Hz; peak |dy| {_f(r.stats['dy_mm']['peak_mm'])} mm; {r.html_path}")
    print(f"index: {args.out / 'index.html'}")
    return 0
