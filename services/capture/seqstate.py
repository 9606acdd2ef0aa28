"""Frame sequence numbers that keep rising across restarts of capture (a live camera's).

A frame's ``seq`` is part of every record's logical identity (bridge, camera, stream, seq, target, unit,
method): detect and the store keep one record per identity and drop later copies as duplicates. A live camera
counts its frames from 0 in each process, so a restarted capture would send seq 0, 1, … again, and every new
measurement would be dropped as a copy of an old one until the count passed where the last process stopped.

:class:`SeqReserve` hands out a block of numbers at a time and writes the block's end to a state file before
the first number of the block is used (write, fsync, rename). A restart starts at the last written end, so it
never reuses a number; a crash skips at most one block, which is a gap in numbering, not in data (the frames
between never existed). File, folder and synthetic sources replay the same frames with the same numbers, which
is what makes their restart idempotent, so they do not use it.
"""

from __future__ import annotations

import json
from pathlib import Path

from bridgecam.common.atomic import write_text_atomic

__all__ = ["DEFAULT_BLOCK", "SeqReserve", "SeqStateError", "seq_state_path"]

DEFAULT_BLOCK = 1024  # numbers reserved per write: one fsync every ~11 s at 90 fps


class SeqStateError(RuntimeError):
    """The state file exists but cannot be read as one: starting anyway could reuse numbers."""


def seq_state_path(state_dir: str | Path, bridge: str, camera: str) -> Path:
    return Path(state_dir) / f"seq-{bridge}-{camera}.json"


class SeqReserve:
    """Rising frame numbers for one camera, persisted by blocks in ``path`` (see the module docstring).

    ``next_seq()`` returns the next number. A missing file starts at 0; an unreadable one raises
    :class:`SeqStateError` (a clear error at start-up, never a silent restart from 0).
    """

    def __init__(self, path: str | Path, block: int = DEFAULT_BLOCK) -> None:
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        self.path = Path(path)
        self.block = int(block)
        self.start = self._load()
        self._next = self.start
        self._limit = self.start  # numbers below this are reserved on disk
        self.writes = 0

    def _load(self) -> int:
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return 0
        except OSError as exc:
            raise SeqStateError(f"cannot read {self.path}: {exc}") from None
        try:
            value = json.loads(text)["next_seq"]
        except (ValueError, KeyError, TypeError):
            raise SeqStateError(
                f"{self.path} is not a sequence state file (corrupt?); move it away only if no record of this "
                'camera is stored, or write {"next_seq": N} with N above the highest stored seq'
            ) from None
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise SeqStateError(f"{self.path}: next_seq must be a non-negative integer, got {value!r}")
        return value

    def _reserve(self, limit: int) -> None:
        write_text_atomic(self.path, json.dumps({"next_seq": limit}))
        self._limit = limit
        self.writes += 1

    def next_seq(self) -> int:
        if self._next >= self._limit:
            self._reserve(self._next + self.block)
        seq = self._next
        self._next += 1
        return seq
