"""Resume after a restart: a restarted compensate goes on from the frame its predecessor last handled, even
when the producer's cache no longer holds what came after it (issue 10, DESIGN.md rule 16).

A restarted compensate's advanced subscriber asks detect's cache for what it still holds (1,024 messages). Its
predecessor may have been further behind than that when it was killed — its inbox, Zenoh's queues and the
sockets' buffers together hold about 900 corner messages of a burst — or down for longer than the cache lasts.
The frames in between are not lost: the store keeps every corners message. So:

- While it runs, compensate writes the last frame it handled to ``<state-dir>/progress-<bridge>-<camera>.json``
  (:class:`ProgressFile`): every half second, atomically, and the value of the tick before (what was handled
  in the last half second may not have left the process when it is killed; it is handled again and the store
  drops the copies, whose identity is logical). A first run writes the frame before its first one at once, so
  that a crash before the first tick resumes from there.
- At start, the first frame after that one decides (:class:`Resume`): when it is later than the next frame,
  the frames in between are read from the store's corners (:func:`recover` through :func:`store_fetch`, a history query; the store
  commits its journal's tail before answering) and handled in order before it. Frames the cache replays that
  were handled already are handled again (the store drops the copies).
- What the store cannot give (no store answers, or it has not reached the frame within ``wait_s``) is
  reported as a ``resume_gap`` warning with the frames' range and counted, never silently dropped.

The pure parts (the state file, the decision, grouping a store answer into frames) are tested without Zenoh;
``tests/test_exactly_once.py`` runs the whole of it with real processes.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from bridgecam.common.atomic import write_text_atomic

log = logging.getLogger("bridgecam.compensate")


@dataclass(frozen=True)
class Progress:
    """The last frame handled: its sequence number and capture time."""

    seq: int
    t_ns: int


def progress_path(state_dir: str | Path, bridge: str, camera: str) -> Path:
    """``<state_dir>/progress-<bridge>-<camera>.json``, beside the datum's state file."""
    return Path(state_dir) / f"progress-{bridge}-{camera}.json"


class ProgressFile:
    """The progress state file. :meth:`tick` (every half second) writes the frame handled at the tick before."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.current: Progress | None = None
        self._previous: Progress | None = None
        self._written: Progress | None = None

    def load(self) -> tuple[Progress | None, str | None]:
        """The predecessor's progress, or None; and a warning text when the file exists but cannot be read (a
        corrupt file means no resume, reported, never a crash)."""
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None, None
        except OSError as exc:
            return None, f"progress file {self.path} unreadable ({exc}): no resume from it"
        try:
            d = json.loads(text)
            p = Progress(int(d["seq"]), int(d["t_ns"]))
        except (ValueError, KeyError, TypeError) as exc:
            return None, f"progress file {self.path} is not valid ({type(exc).__name__}: {exc}): no resume from it"
        self._written = p
        return p, None

    def handled(self, seq: int, t_ns: int) -> None:
        if self._written is None:
            # the first frame of a first run: from here on (a crash before the first tick resumes here)
            self._write(Progress(seq - 1, t_ns - 1))
        if self.current is None or seq > self.current.seq:
            self.current = Progress(seq, t_ns)

    def tick(self) -> None:
        """Write the value of the previous tick (at least one period old), when it is new."""
        p, self._previous = self._previous, self.current
        self._write(p)

    def close(self) -> None:
        """At a clean stop everything handled has been published: the current value."""
        self._write(self.current)

    def _write(self, p: Progress | None) -> None:
        if p is None or p == self._written:
            return
        write_text_atomic(self.path, json.dumps({"seq": p.seq, "t_ns": p.t_ns}) + "\n")
        self._written = p


@dataclass(frozen=True)
class Gap:
    """Frames ``seq_from..seq_to`` (inclusive), captured after ``t_from_ns`` and before ``t_to_ns``."""

    seq_from: int
    seq_to: int
    t_from_ns: int
    t_to_ns: int


class Resume:
    """Decides, on the first frame after a restart, whether frames are missing between the predecessor's last one
    and it. A frame with an earlier capture time than the predecessor's last (a cache replay) does not decide;
    one with a lower sequence number but a later time is a new sequence (capture's state was reset): no gap."""

    def __init__(self, last: Progress | None) -> None:
        self.last = last
        self.pending = last is not None

    def first(self, seq: int, t_ns: int) -> Gap | None:
        if not self.pending or self.last is None:
            return None
        if t_ns <= self.last.t_ns or seq <= self.last.seq:
            if t_ns > self.last.t_ns:
                self.pending = False  # later, with a lower number: a new sequence
            return None
        self.pending = False
        if seq == self.last.seq + 1:
            return None
        return Gap(self.last.seq + 1, seq - 1, self.last.t_ns + 1, t_ns)


def frames_in(table: pa.Table, gap: Gap) -> list[pa.RecordBatch]:
    """The corners rows of the gap's frames, one batch per frame in sequence order (duplicates dropped)."""
    if table.num_rows == 0:
        return []
    seq = table.column("seq")
    table = table.filter(pc.and_(pc.greater_equal(seq, gap.seq_from), pc.less_equal(seq, gap.seq_to)))
    if table.num_rows == 0:
        return []
    table = table.sort_by("seq").combine_chunks()  # one pass, not a filter per frame (a gap can be long); stable
    seqs = table.column("seq").to_numpy()
    starts = np.flatnonzero(np.r_[True, seqs[1:] != seqs[:-1]])
    out: list[pa.RecordBatch] = []
    for a, b in zip(starts, [*starts[1:], len(seqs)], strict=True):
        rows = table.slice(int(a), int(b - a))
        tid = rows.column("target_id").to_pylist()
        keep = [i for i, t in enumerate(tid) if t not in tid[:i]]  # the same row stored twice
        out.append(rows.take(keep).combine_chunks().to_batches()[0])
    return out


Fetch = Callable[[Gap], pa.Table | None]
"""Ask the store for the corners captured in a gap's time window: a table (maybe empty), or None when no store
answered."""


def recover(
    gap: Gap, fetch: Fetch, wait_s: float, *, clock: Callable[[], float] = time.monotonic, pause_s: float = 0.5
) -> tuple[list[pa.RecordBatch], str | None]:
    """The gap's frames from the store, and a warning text when not all of it could be had.

    The store is complete up to the frame after the gap once it has that frame (``t_to_ns``; it journals
    corners in order): until then, or while no store answers, ask again every ``pause_s`` for ``wait_s``.
    """
    deadline = clock() + wait_s
    wide = Gap(gap.seq_from, gap.seq_to + 1, gap.t_from_ns, gap.t_to_ns + 1)
    while True:
        table = fetch(wide)
        reached = table is not None and table.num_rows > 0 and gap.seq_to + 1 in set(table.column("seq").to_pylist())
        if reached or clock() >= deadline:
            break
        time.sleep(pause_s)
    if table is None:
        return [], f"no store answered within {wait_s:g} s: frames {gap.seq_from}..{gap.seq_to} not recovered"
    frames = frames_in(table, gap)
    if not reached:
        last = frames[-1].column("seq")[0].as_py() if frames else None
        got = f"it gave frames up to {last}" if last is not None else "it gave none of them"
        return frames, (
            f"the store had not reached frame {gap.seq_to + 1} within {wait_s:g} s ({got}): "
            f"frames of {gap.seq_from}..{gap.seq_to} after those may be missing"
        )
    return frames, None


def store_fetch(session: Any, query_key: str, timeout_s: float = 30.0) -> Fetch:
    """A :data:`Fetch` over the store's history queryable (``bridgecam/<bridge>/<camera>/history``).

    ``session`` must not be the one the corners arrive on: while the worker waits for the answer, the corners
    fill that session's inbox and then its link, and the store's replies would queue behind them (a deadlock,
    seen). The service opens a session of its own for the catch-up."""
    from bridgecam.common.history_client import HistoryError, history_replies

    def fetch(gap: Gap) -> pa.Table | None:
        params = {"stream": "corners", "from": gap.t_from_ns, "to": gap.t_to_ns}
        try:
            batches = list(history_replies(session, query_key, params, "corners", timeout_s))
        except HistoryError as exc:
            log.warning("resume: %s", exc)
            return None
        if not batches:
            return None
        return pa.Table.from_batches(batches)

    return fetch
