"""Progress of a counted job with rate and ETA: a tqdm bar on a terminal, plain log lines otherwise.

    with Progress(total=1200, desc="process", unit="frame") as bar:
        for frame in frames:
            ...
            bar.update(1, rejected=n_bad)

When stderr is a terminal and ``tqdm`` is installed (the ``bridgecam`` distribution brings it) the bar is drawn
on stderr; otherwise (a log file, CI, a pipe, ``BRIDGECAM_PROGRESS=log``) one ``INFO`` line is logged every
``log_every_s`` seconds and at the end: ``process: 300/1200 frames (25%), 57.3 frames/s, ETA 0:00:15``.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from types import TracebackType
from typing import Any, Self, TextIO


def format_eta(seconds: float) -> str:
    """``H:MM:SS``; ``?`` when unknown."""
    if not (seconds >= 0) or seconds == float("inf"):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def progress_line(
    desc: str,
    done: int,
    total: int | None,
    elapsed_s: float,
    unit: str = "item",
    rate: float | None = None,
    **extra: Any,
) -> str:
    """One plain progress line: the rate (default: over the elapsed time) and, with a total, percent and ETA."""
    if rate is None:
        rate = done / elapsed_s if elapsed_s > 0 else 0.0
    units = unit if unit.endswith("s") else unit + "s"
    if total:
        eta = (total - done) / rate if rate > 0 else float("inf")
        text = (
            f"{desc}: {done}/{total} {units} ({100.0 * done / total:.0f}%), {rate:.1f} {units}/s, ETA {format_eta(eta)}"
        )
    else:
        text = f"{desc}: {done} {units}, {rate:.1f} {units}/s"
    if extra:
        text += ", " + ", ".join(f"{k} {v}" for k, v in extra.items())
    return text


def use_bar(stream: TextIO | None = None) -> bool:
    """Whether to draw a bar: ``stream`` (stderr) is a terminal, tqdm is importable, and not ``BRIDGECAM_PROGRESS=log``."""
    if os.environ.get("BRIDGECAM_PROGRESS", "").lower() == "log":
        return False
    s = stream or sys.stderr
    try:
        tty = s.isatty()
    except (AttributeError, ValueError):
        tty = False
    if not tty:
        return False
    try:
        import tqdm  # noqa: F401
    except ImportError:
        return False
    return True


class Progress:
    """Counts done items against an optional total (module docstring)."""

    def __init__(
        self,
        total: int | None,
        desc: str,
        unit: str = "item",
        *,
        log_every_s: float = 5.0,
        logger: logging.Logger | None = None,
        stream: TextIO | None = None,
        bar: bool | None = None,
    ) -> None:
        self.total = total
        self.desc = desc
        self.unit = unit
        self.done = 0
        self.log_every_s = log_every_s
        self.log = logger or logging.getLogger(f"bridgecam.progress.{desc}")
        self.t0 = time.monotonic()
        self._last_log = self.t0
        self._last_done = 0
        self._extra: dict[str, Any] = {}
        self._bar: Any = None
        if use_bar(stream) if bar is None else bar:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, file=stream or sys.stderr, dynamic_ncols=True)

    def update(self, n: int = 1, **extra: Any) -> None:
        """``n`` more items done; ``extra`` (e.g. ``rejected=3``) is shown beside the rate."""
        self.set(self.done + n, **extra)

    def set(self, done: int, **extra: Any) -> None:
        """Absolute count (for a job whose progress is observed, not driven)."""
        delta = done - self.done
        self.done = done
        self._extra.update(extra)
        if self._bar is not None:
            if self._bar.total != self.total:
                self._bar.total = self.total
            if self._extra:
                self._bar.set_postfix(self._extra, refresh=False)
            self._bar.update(delta)
            return
        now = time.monotonic()
        if now - self._last_log >= self.log_every_s:
            # the rate since the last line (start-up and slow phases do not linger in the ETA)
            rate = (self.done - self._last_done) / (now - self._last_log) if now > self._last_log else None
            self._last_log, self._last_done = now, self.done
            self.log.info("%s", self.line(rate))

    def line(self, rate: float | None = None) -> str:
        """The plain line; ``rate`` default: the average since the start."""
        elapsed = time.monotonic() - self.t0
        return progress_line(self.desc, self.done, self.total, elapsed, self.unit, rate, **self._extra)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        else:
            self.log.info("%s (done)", self.line())

    def __enter__(self) -> Self:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
