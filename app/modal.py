"""Natural frequencies and summary statistics of displacement series. Pure (numpy / scipy in, numbers out).

- :func:`uniform` puts an irregular, gappy series (lost frames, NaN) on a uniform time grid.
- :func:`spectrum` is Welch's averaged periodogram (``scipy.signal.welch``, Hann window, 50 % overlap, linear
  detrend per segment); its resolution is ``fs / nperseg``.
- :func:`pick_modes` picks the first natural frequencies: the local maxima of the PSD that stand highest above
  its running-median background (in decades, so a small high mode counts as much as a big low one) inside
  ``[f_min_hz, f_max_hz]``, refined by a parabola through the log-PSD of the three bins around each (a
  fraction of a bin), returned lowest first.
- :func:`track_modes` follows each picked mode through the windows of a period: the local PSD maximum within a
  search band around it.
- :func:`series_stats` peaks, RMS and exceedances of a threshold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.signal import find_peaks, medfilt, welch

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Uniform:
    """A series on a uniform grid: ``t0_ns + k * dt_s``; ``filled`` is the fraction of samples interpolated."""

    t0_ns: int
    dt_s: float
    values: F64
    filled: float

    @property
    def fs_hz(self) -> float:
        return 1.0 / self.dt_s


def uniform(t_ns: NDArray[np.int64], values: F64, dt_s: float | None = None, max_gap_s: float = 1.0) -> Uniform | None:
    """Resample ``values(t_ns)`` to a uniform grid (step ``dt_s``, default the median step) by linear interpolation.

    Non-finite values are dropped first. Gaps longer than ``max_gap_s`` are filled with the series' mean (not a
    ramp across the gap), so they add no spurious low-frequency energy beyond their own length. Returns None with
    fewer than 8 finite samples.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    v = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(v)
    t, v = t[ok], v[ok]
    if t.size < 8:
        return None
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, v = t[keep], v[keep]
    if t.size < 8:
        return None
    ts = (t - t[0]) * 1e-9
    if dt_s is None:
        # frame counts between samples (a lost frame is a double step), then the step by least squares over the
        # whole span: neither lost frames nor time-stamp jitter bias it the way a plain median would
        d = np.diff(ts)
        k = np.concatenate([[0.0], np.cumsum(np.maximum(np.round(d / np.median(d)), 1.0))])
        step = float(np.polyfit(k, ts, 1)[0])
    else:
        step = float(dt_s)
    n = int(np.floor(ts[-1] / step + 1e-9)) + 1
    grid = np.arange(n) * step
    out = np.interp(grid, ts, v)
    idx = np.searchsorted(ts, grid)
    lo = np.clip(idx - 1, 0, ts.size - 1)
    hi = np.clip(idx, 0, ts.size - 1)
    nearest = np.minimum(np.abs(ts[hi] - grid), np.abs(ts[lo] - grid))
    measured = nearest <= 0.5 * step  # a sample of its own; otherwise it stands for a lost frame
    out[(ts[hi] - ts[lo] > max_gap_s) & ~measured] = float(np.mean(v))
    filled = float(np.mean(~measured)) if n else 0.0
    return Uniform(int(t[0]), step, out, filled)


def nperseg_for(fs_hz: float, resolution_hz: float, n: int) -> int:
    """Segment length for a wanted resolution, at most the series length (then the resolution is coarser)."""
    return int(max(8, min(n, round(fs_hz / resolution_hz))))


def spectrum(x: F64, fs_hz: float, nperseg: int) -> tuple[F64, F64]:
    """One-sided PSD ``(f_hz, psd_mm2_per_hz)`` of ``x`` (mm) by Welch's method (module docstring)."""
    x = np.asarray(x, dtype=np.float64)
    nper = min(nperseg, x.size)
    f, p = welch(x, fs=fs_hz, window="hann", nperseg=nper, noverlap=nper // 2, detrend="linear", scaling="density")
    return np.asarray(f, dtype=np.float64), np.asarray(p, dtype=np.float64)


def _refine(f: F64, logp: F64, k: int) -> float:
    if 0 < k < f.size - 1:
        a, b, c = logp[k - 1], logp[k], logp[k + 1]
        den = a - 2 * b + c
        if den < 0:
            return float(f[k] + 0.5 * (a - c) / den * (f[1] - f[0]))
    return float(f[k])


def background(logp: F64, df_hz: float, width_hz: float = 1.0) -> F64:
    """The PSD's smooth background (log10): a running median over ``width_hz``, so a narrow peak stands out of
    it by its own height whatever the slope of the spectrum."""
    k = int(round(width_hz / df_hz)) | 1
    return np.asarray(medfilt(logp, kernel_size=max(k, 5)), dtype=np.float64)


def pick_modes(
    f_hz: F64,
    psd: F64,
    n_modes: int = 3,
    f_min_hz: float = 0.2,
    f_max_hz: float | None = None,
    min_excess_dec: float = 0.5,
) -> list[float]:
    """The first natural frequencies (Hz, ascending): the ``n_modes`` highest PSD peaks above the background.

    A peak counts when it stands ``min_excess_dec`` decades above :func:`background` (0.5: 3.2x); of those the
    ``n_modes`` highest are kept. Fewer (or none) are returned when the spectrum has fewer such peaks; noise
    averaged over many Welch segments has none.
    """
    f = np.asarray(f_hz, dtype=np.float64)
    p = np.asarray(psd, dtype=np.float64)
    if f.size < 8 or not np.any(p > 0):
        return []
    logp = np.log10(np.where(p > 0, p, np.min(p[p > 0])))
    excess = logp - background(logp, float(f[1] - f[0]))
    band = (f >= f_min_hz) & (f <= (f_max_hz if f_max_hz is not None else f[-1]))
    peaks, props = find_peaks(np.where(band, excess, -np.inf), height=min_excess_dec)
    if peaks.size == 0:
        return []
    best = peaks[np.argsort(props["peak_heights"])[::-1][:n_modes]]
    return sorted(_refine(f, logp, int(k)) for k in best)


def track_modes(f_hz: F64, psd: F64, modes_hz: list[float], band_hz: float) -> list[float]:
    """For each mode, the refined PSD maximum within ``± band_hz`` (NaN when the band holds no local maximum)."""
    f = np.asarray(f_hz, dtype=np.float64)
    p = np.asarray(psd, dtype=np.float64)
    logp = np.log10(np.where(p > 0, p, np.min(p[p > 0]) if np.any(p > 0) else 1.0))
    out = []
    for m in modes_hz:
        sel = np.flatnonzero(np.abs(f - m) <= band_hz)
        if sel.size < 3:
            out.append(float("nan"))
            continue
        k = int(sel[np.argmax(logp[sel])])
        out.append(_refine(f, logp, k) if k not in (sel[0], sel[-1]) else float("nan"))
    return out


@dataclass
class RunningStats:
    """Peaks, RMS and exceedances of one series, accumulated chunk by chunk (bounded memory).

    An *exceedance* is a run of consecutive samples with ``|x| > threshold`` (a new one starts after a sample at
    or below it); ``time_above_s`` sums their samples times ``dt_s``.
    """

    threshold: float | None = None
    n: int = 0
    n_nan: int = 0
    sum: float = 0.0
    sumsq: float = 0.0
    min: float = float("inf")
    max: float = float("-inf")
    t_min_ns: int = 0
    t_max_ns: int = 0
    exceedances: int = 0
    samples_above: int = 0
    _above: bool = False

    def add(self, t_ns: NDArray[np.int64], x: F64) -> None:
        x = np.asarray(x, dtype=np.float64)
        ok = np.isfinite(x)
        self.n_nan += int((~ok).sum())
        if not ok.any():
            return
        t, v = np.asarray(t_ns)[ok], x[ok]
        self.n += v.size
        self.sum += float(v.sum())
        self.sumsq += float((v * v).sum())
        k = int(np.argmin(v))
        if v[k] < self.min:
            self.min, self.t_min_ns = float(v[k]), int(t[k])
        k = int(np.argmax(v))
        if v[k] > self.max:
            self.max, self.t_max_ns = float(v[k]), int(t[k])
        if self.threshold is not None:
            above = np.abs(v) > self.threshold
            self.samples_above += int(above.sum())
            starts = above & ~np.concatenate([[self._above], above[:-1]])
            self.exceedances += int(starts.sum())
            self._above = bool(above[-1])

    @property
    def mean(self) -> float:
        return self.sum / self.n if self.n else float("nan")

    @property
    def rms(self) -> float:
        """Root mean square about zero (the datum), mm."""
        return float(np.sqrt(self.sumsq / self.n)) if self.n else float("nan")

    @property
    def std(self) -> float:
        return float(np.sqrt(max(self.sumsq / self.n - self.mean**2, 0.0))) if self.n else float("nan")

    @property
    def peak(self) -> float:
        """Largest |x|."""
        return max(abs(self.min), abs(self.max)) if self.n else float("nan")


def series_stats(t_ns: NDArray[np.int64], x: F64, threshold: float | None = None) -> RunningStats:
    """:class:`RunningStats` of one whole series."""
    s = RunningStats(threshold)
    s.add(t_ns, x)
    return s
