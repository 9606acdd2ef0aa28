"""Stamps (source, epoch, sequence, publication time) on every message, and per-source sequence tracking that
counts gaps and skips duplicates (DESIGN.md rule 3)."""

from __future__ import annotations

import logging
import struct
import threading
from dataclasses import dataclass, field
from enum import Enum

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------- stamps

_STAMP = struct.Struct("<4sQQQ")
_STAMP_MAGIC = b"BCS1"


@dataclass(frozen=True)
class Stamp:
    """Attachment of every message: who published it (``source``, ``epoch`` = its start time, ns), its
    per-publisher sequence number and the publication time (ns since the epoch)."""

    source: str
    epoch: int
    seq: int
    t_pub_ns: int

    def to_bytes(self) -> bytes:
        return _STAMP.pack(_STAMP_MAGIC, self.seq, self.t_pub_ns, self.epoch) + self.source.encode()

    @classmethod
    def from_bytes(cls, raw: bytes | None) -> Stamp | None:
        """Parse an attachment; None for a missing or foreign one."""
        if raw is None or len(raw) < _STAMP.size or raw[:4] != _STAMP_MAGIC:
            return None
        _, seq, t_pub_ns, epoch = _STAMP.unpack_from(raw)
        try:
            source = raw[_STAMP.size :].decode("utf-8")
        except UnicodeDecodeError:
            return None
        return cls(source=source, epoch=epoch, seq=seq, t_pub_ns=t_pub_ns)


# --------------------------------------------------------------------------------------------- SeqTracker


class SeqResult(Enum):
    FIRST = "first"  # first message of this source and stream
    OK = "ok"  # seq == last + 1
    GAP = "gap"  # seq > last + 1: ``missing`` messages lost
    LATE = "late"  # a seq reported missing earlier arrived after all (recovery); processed
    DUPLICATE = "duplicate"  # already seen: skip
    RESET = "reset"  # the publisher restarted (new epoch) or went back far: tracking restarts


@dataclass(frozen=True)
class SeqObservation:
    result: SeqResult
    missing: int = 0

    @property
    def process(self) -> bool:
        """Whether the message should be handled (everything but duplicates)."""
        return self.result is not SeqResult.DUPLICATE


@dataclass
class _SeqState:
    epoch: int
    last: int
    missing: set[int] = field(default_factory=set)


class SeqTracker:
    """Gap and duplicate detection per (source, stream) from per-publisher sequence numbers (DESIGN.md rule 3).

    Parameters
    ----------
    reset_threshold : int
        A sequence number this far *below* the last one is taken as a publisher restart, not a duplicate.
    missing_window : int
        How many recent missing numbers are remembered so that a late (recovered) one is recognised.
    """

    def __init__(self, reset_threshold: int = 1000, missing_window: int = 4096) -> None:
        self._state: dict[tuple[str, str], _SeqState] = {}
        self._lock = threading.Lock()
        self.reset_threshold = reset_threshold
        self.missing_window = missing_window

    def observe(self, source: str, stream: str, seq: int, epoch: int = 0) -> SeqObservation:
        key = (source, stream)
        with self._lock:
            st = self._state.get(key)
            if st is None:
                self._state[key] = _SeqState(epoch, seq)
                return SeqObservation(SeqResult.FIRST)
            if epoch != st.epoch or st.last - seq > self.reset_threshold:
                self._state[key] = _SeqState(epoch, seq)
                return SeqObservation(SeqResult.RESET)
            if seq == st.last + 1:
                st.last = seq
                return SeqObservation(SeqResult.OK)
            if seq > st.last + 1:
                missing = seq - st.last - 1
                st.missing.update(range(max(st.last + 1, seq - self.missing_window), seq))
                st.last = seq
                if len(st.missing) > self.missing_window:
                    floor = seq - self.missing_window
                    st.missing = {s for s in st.missing if s >= floor}
                return SeqObservation(SeqResult.GAP, missing)
            if seq in st.missing:
                st.missing.discard(seq)
                return SeqObservation(SeqResult.LATE)
            return SeqObservation(SeqResult.DUPLICATE)

    def forget(self, source: str | None = None) -> None:
        """Drop the state of ``source`` (all when None)."""
        with self._lock:
            for k in [k for k in self._state if source is None or k[0] == source]:
                del self._state[k]
