"""Capture's on-disk spool: every message goes to disk first and is sent from there, so a cut pier–central
link loses nothing (issue 10 §5). Pure (no Zenoh).

Zenoh's in-memory caches hold a second or two of region-of-interest frames; a WAN link can be down for
minutes. So capture writes each message, exactly as it will be published (the encoded Arrow IPC payload and
its stamp attachment), to an append-only segment file, and a read cursor sends them in order:

- **Live**: the cursor follows the writer; each message is written, then sent at once.
- **Cut**: while the central consumers are unreachable nothing is sent; messages pile up behind the cursor.
  Zenoh notices a black-holed link only after its lease (10 s by default), so what was sent just before the
  cut was noticed may be lost on the way: :meth:`Spool.rewind` moves the cursor back over the messages sent
  in the last ``tail_s`` (at most ``tail_max`` of them), and they are sent again. The receivers drop the
  copies they already have by the stamp's sequence number (:class:`bridgecam.common.stamps.SeqTracker`
  counts them as duplicates), which is why ``tail_max`` stays below its ``reset_threshold`` (1000).
- **Replay**: once the consumers are back, the cursor runs through the backlog in order; messages captured
  meanwhile are appended behind it, so they queue behind the replay and order is kept.

Bounds and drop policy: the segment files together hold at most ``max_bytes`` (default 1 GiB). When an
append would go past it, the **oldest whole segment is deleted**: a monitoring record keeps its newest
data, and a hole is a contiguous run of frames, not a sieve. Its messages not yet sent are counted in
:attr:`SpoolCounters.dropped` (those of frame streams also in ``dropped_frames``); the service logs the
count and publishes it as an event. Sent segments older than the tail window are deleted as the cursor
leaves them.

Restarts: each record is flushed to the operating system as it is written (a crash of capture loses
nothing written; a power cut may lose the unsynced end of the open segment, whose segment is fsynced when it
is sealed). A new :class:`Spool` on the same directory reopens its segments and sends everything they still
hold again from the start (the receivers drop what they have). A record that does not read back whole (a
torn write, a flipped bit: length or CRC-32 wrong) ends its segment: the rest of that file is cut off and
counted in :attr:`SpoolCounters.rejected` / ``rejected_bytes``, never sent.

File format (little-endian): a segment ``<index:020d>.spool`` starts with ``BCSPOOL1``; each record is
``u32 body_len, u32 crc32(body), body``; body = ``u16 len(stream), u16 len(attachment), i64 frame_seq,
stream, attachment, payload``.
"""

from __future__ import annotations

import logging
import os
import struct
import time
import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_MAX_BYTES",
    "DEFAULT_SEGMENT_BYTES",
    "DEFAULT_TAIL_MAX",
    "DEFAULT_TAIL_S",
    "FRAME_STREAMS",
    "Spool",
    "SpoolCounters",
    "SpoolError",
    "SpoolRecord",
]

DEFAULT_MAX_BYTES = 1 << 30  # 1 GiB: ~35 min of the bridge model's ROI frames at 10/s (bench/faults.py link-cut)
DEFAULT_SEGMENT_BYTES = 8 << 20  # 8 MiB: the unit the drop policy deletes
DEFAULT_TAIL_S = 15.0  # longer than zenoh's default lease (10 s), the time to notice a black-holed link
DEFAULT_TAIL_MAX = 900  # below SeqTracker's reset_threshold (1000): a re-sent copy is a duplicate, not a restart
FRAME_STREAMS = frozenset({"frames", "rois"})

_MAGIC = b"BCSPOOL1"
_REC = struct.Struct("<II")  # body length, crc32 of the body
_BODY = struct.Struct("<HHq")  # len(stream), len(attachment), frame_seq
_SUFFIX = ".spool"


class SpoolError(ValueError):
    """A record the spool cannot take (larger than the whole spool, or fields too long)."""


@dataclass(frozen=True)
class SpoolRecord:
    """One message as it is published: its stream, the stamp attachment, the encoded payload, and the frame's
    sequence number (for counting and logs; -1 when the message is not a frame)."""

    stream: str
    attachment: bytes
    payload: bytes
    frame_seq: int = -1

    def encode(self) -> bytes:
        s = self.stream.encode()
        if len(s) > 0xFFFF or len(self.attachment) > 0xFFFF:
            raise SpoolError("stream name or attachment longer than 65535 bytes")
        body = _BODY.pack(len(s), len(self.attachment), self.frame_seq) + s + self.attachment + self.payload
        return _REC.pack(len(body), zlib.crc32(body)) + body

    @staticmethod
    def decode_body(body: bytes) -> SpoolRecord:
        ns, na, seq = _BODY.unpack_from(body)
        o = _BODY.size
        if o + ns + na > len(body):
            raise SpoolError("record fields longer than the record")
        return SpoolRecord(body[o : o + ns].decode(), body[o + ns : o + ns + na], body[o + ns + na :], seq)


@dataclass
class SpoolCounters:
    """What the spool did since it was opened (capture's health record carries them)."""

    appended: int = 0  # records written
    sent: int = 0  # records handed to the sender (live and replayed)
    replayed: int = 0  # of those, sent after a cut or again after a rewind (not at once)
    rewound: int = 0  # records put back for sending again by rewind()
    dropped: int = 0  # records deleted unsent by the drop policy
    dropped_frames: int = 0  # of those, frames (streams in FRAME_STREAMS)
    dropped_segments: int = 0
    rejected: int = 0  # unreadable records found on reopen (the rest of their segment is cut off)
    rejected_bytes: int = 0
    reopened: int = 0  # records found on disk when the spool was opened


@dataclass
class _Segment:
    index: int
    path: Path
    offsets: list[int] = field(default_factory=list)  # start of each record
    sizes: list[int] = field(default_factory=list)
    frames: list[bool] = field(default_factory=list)  # whether each record is a frame
    nbytes: int = len(_MAGIC)
    sealed: bool = False


class Spool:
    """Append-only, bounded, ordered store of outgoing messages with a send cursor (see the module docstring).

    Parameters
    ----------
    directory : where the segment files live (created); a directory holds one spool.
    max_bytes : bound of all segment files together, bytes (default 1 GiB).
    segment_bytes : a segment is sealed once it holds this many bytes (the drop policy's unit).
    tail_s, tail_max : how far :meth:`rewind` goes back: the messages sent in the last ``tail_s`` seconds,
        at most ``tail_max`` of them.
    clock : monotonic seconds (a test passes its own).
    """

    def __init__(
        self,
        directory: str | Path,
        max_bytes: int = DEFAULT_MAX_BYTES,
        segment_bytes: int = DEFAULT_SEGMENT_BYTES,
        tail_s: float = DEFAULT_TAIL_S,
        tail_max: int = DEFAULT_TAIL_MAX,
        clock: Callable[[], float] | None = None,
    ) -> None:
        if segment_bytes < 1024 or max_bytes < 2 * segment_bytes:
            raise ValueError(
                f"need segment_bytes >= 1024 and max_bytes >= 2 * segment_bytes, got {segment_bytes}, {max_bytes}"
            )
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.max_bytes = int(max_bytes)
        self.segment_bytes = int(segment_bytes)
        self.tail_s = float(tail_s)
        self.tail_max = int(tail_max)
        self._clock = clock or time.monotonic
        self.counters = SpoolCounters()
        self._segs: deque[_Segment] = deque()
        self._cur = (0, 0)  # (position in _segs, record index): the next record to send
        # (t_sent, segment index, record index, frame seq): the tail window, for rewind() and rewind_after()
        self._sent: deque[tuple[float, int, int, int]] = deque()
        self._fw: BinaryIO | None = None  # open file of the last segment
        self._fw_index = -1  # its segment index
        self._reopen()

    # ------------------------------------------------------------------------------------------- state

    @property
    def nbytes(self) -> int:
        """Bytes on disk."""
        return sum(s.nbytes for s in self._segs)

    @property
    def pending(self) -> int:
        """Records not sent yet (behind the cursor's writer side)."""
        pos, rec = self._cur
        return sum(len(s.offsets) for s in list(self._segs)[pos:]) - rec

    def __len__(self) -> int:
        return sum(len(s.offsets) for s in self._segs)

    # ----------------------------------------------------------------------------------------- writing

    def append(self, record: SpoolRecord) -> None:
        """Write ``record`` behind everything already spooled; deletes the oldest segments first if the bound
        would be passed (counted). Raises SpoolError for a record larger than half the bound."""
        raw = record.encode()
        if len(raw) > self.max_bytes // 2:
            raise SpoolError(f"a {len(raw)}-byte record does not fit a {self.max_bytes}-byte spool")
        seg = self._segs[-1] if self._segs and not self._segs[-1].sealed else None
        if seg is not None and seg.nbytes + len(raw) > self.segment_bytes and seg.offsets:
            self._seal(seg)
            seg = None
        while self.nbytes + len(raw) + (0 if seg else len(_MAGIC)) > self.max_bytes:
            if self._segs[0] is seg:  # the open segment is the only one: seal it, then it can go
                self._seal(seg)
                seg = None
                continue
            self._drop_oldest()
        if seg is None:
            seg = self._new_segment()
        f = self._writer(seg)
        seg.offsets.append(seg.nbytes)
        seg.sizes.append(len(raw))
        seg.frames.append(record.stream in FRAME_STREAMS)
        f.write(raw)
        f.flush()
        seg.nbytes += len(raw)
        self.counters.appended += 1

    # ----------------------------------------------------------------------------------------- reading

    def peek(self) -> SpoolRecord | None:
        """The next record to send (None when everything is sent)."""
        loc = self._locate()
        if loc is None:
            return None
        seg, i = loc
        with open(seg.path, "rb") as f:
            f.seek(seg.offsets[i])
            raw = f.read(seg.sizes[i])
        return SpoolRecord.decode_body(raw[_REC.size :])

    def commit(self, replayed: bool = False, frame_seq: int = -1) -> None:
        """The record :meth:`peek` returned (of frame ``frame_seq``) was sent: move the cursor past it (kept
        for the tail window)."""
        loc = self._locate()
        if loc is None:
            raise RuntimeError("commit with nothing to send")
        seg, i = loc
        self._sent.append((self._clock(), seg.index, i, int(frame_seq)))
        while len(self._sent) > self.tail_max:
            self._sent.popleft()
        self._cur = (self._cur[0], self._cur[1] + 1)
        self.counters.sent += 1
        if replayed:
            self.counters.replayed += 1
        self._trim()

    def rewind(self) -> int:
        """Put the messages sent in the last ``tail_s`` (at most ``tail_max``) back in front of the cursor, to
        be sent again (the link was found cut: they may be lost on the way). Returns how many."""
        self._expire_tail()
        if not self._sent:
            return 0
        return self._rewind_to(0)

    def rewind_after(self, frame_seq: int) -> int:
        """Put the messages of frames after ``frame_seq`` sent within the tail window (:meth:`rewind`'s bounds)
        back in front of the cursor: the consumer reported ``frame_seq`` as the last it processed and nothing
        since, so what went after it may have gone where no consumer heard it. Returns how many."""
        self._expire_tail()
        k = next((k for k, e in enumerate(self._sent) if e[3] > frame_seq), None)
        return 0 if k is None else self._rewind_to(k)

    def _expire_tail(self) -> None:
        """Forget the sent records older than the tail window."""
        now = self._clock()
        while self._sent and now - self._sent[0][0] > self.tail_s:
            self._sent.popleft()

    def _rewind_to(self, k: int) -> int:
        """Move the cursor back to the ``k``-th record of the tail window; the ones from it on leave the window
        (they are sent, and enter it, again)."""
        _, seg_index, rec, _ = self._sent[k]
        pos = next((p for p, s in enumerate(self._segs) if s.index == seg_index), None)
        n = len(self._sent) - k
        for _ in range(n):
            self._sent.pop()
        if pos is None:  # deleted by the drop policy meanwhile
            return 0
        self._cur = (pos, rec)
        self.counters.rewound += n
        return n

    def close(self) -> None:
        if self._fw is not None:
            self._fw.close()
            self._fw = None
            self._fw_index = -1

    # -------------------------------------------------------------------------------------------- inner

    def _locate(self) -> tuple[_Segment, int] | None:
        pos, i = self._cur
        while pos < len(self._segs) and i >= len(self._segs[pos].offsets):
            if pos == len(self._segs) - 1:
                return None
            pos, i = pos + 1, 0
        self._cur = (pos, i)
        return (self._segs[pos], i) if pos < len(self._segs) else None

    def _trim(self) -> None:
        """Delete sealed segments wholly sent and out of the tail window."""
        self._expire_tail()
        keep_from = self._sent[0][1] if self._sent else None
        while self._cur[0] > 0:
            seg = self._segs[0]
            if keep_from is not None and seg.index >= keep_from:
                break
            self._segs.popleft()
            self._cur = (self._cur[0] - 1, self._cur[1])
            seg.path.unlink(missing_ok=True)

    def _drop_oldest(self) -> None:
        seg = self._segs.popleft()
        pos, i = self._cur
        unsent = range(i, len(seg.offsets)) if pos == 0 else range(0)  # pos > 0: the cursor is past it
        n = len(unsent)
        nf = sum(1 for k in unsent if seg.frames[k])
        self._cur = (pos - 1, i) if pos > 0 else (0, 0)
        self._sent = deque(e for e in self._sent if e[1] != seg.index)
        seg.path.unlink(missing_ok=True)
        c = self.counters
        c.dropped += n
        c.dropped_frames += nf
        c.dropped_segments += 1
        log.warning(
            "spool full (%d bytes): deleted segment %d, %d unsent messages (%d frames) dropped",
            self.max_bytes,
            seg.index,
            n,
            nf,
        )

    def _new_segment(self) -> _Segment:
        index = self._segs[-1].index + 1 if self._segs else 0
        seg = _Segment(index, self.dir / f"{index:020d}{_SUFFIX}")
        with open(seg.path, "wb") as f:
            f.write(_MAGIC)
        self._segs.append(seg)
        return seg

    def _writer(self, seg: _Segment) -> BinaryIO:
        if self._fw is None or self._fw_index != seg.index:
            self.close()
            self._fw = open(seg.path, "ab")  # kept open across appends
            self._fw_index = seg.index
        return self._fw

    def _seal(self, seg: _Segment) -> None:
        if self._fw is not None and self._fw_index == seg.index:
            self._fw.flush()
            os.fsync(self._fw.fileno())
            self.close()
        seg.sealed = True

    def _reopen(self) -> None:
        for path in sorted(self.dir.glob(f"*{_SUFFIX}")):
            try:
                index = int(path.name[: -len(_SUFFIX)])
            except ValueError:
                continue
            seg = _Segment(index, path, sealed=True)
            data = path.read_bytes()
            if data[: len(_MAGIC)] != _MAGIC:
                self._reject(path, 0, len(data), "not a spool segment")
                path.unlink()
                continue
            o = len(_MAGIC)
            while o < len(data):
                ok = o + _REC.size <= len(data)
                if ok:
                    n, crc = _REC.unpack_from(data, o)
                    body = data[o + _REC.size : o + _REC.size + n]
                    ok = len(body) == n and zlib.crc32(body) == crc and n >= _BODY.size
                    if ok:
                        try:
                            rec = SpoolRecord.decode_body(body)
                        except (SpoolError, UnicodeDecodeError, struct.error):
                            ok = False
                if not ok:
                    self._reject(path, o, len(data) - o, "torn or corrupt record")
                    with open(path, "r+b") as f:
                        f.truncate(o)
                    break
                seg.offsets.append(o)
                seg.sizes.append(_REC.size + n)
                seg.frames.append(rec.stream in FRAME_STREAMS)
                o += _REC.size + n
            seg.nbytes = o if o <= len(data) else len(data)
            self._segs.append(seg)
        self.counters.reopened = len(self)
        if self._segs:
            log.info(
                "spool %s reopened: %d messages in %d segments to send again", self.dir, len(self), len(self._segs)
            )

    def _reject(self, path: Path, offset: int, nbytes: int, why: str) -> None:
        self.counters.rejected += 1
        self.counters.rejected_bytes += nbytes
        log.warning("spool %s: %s at byte %d: %d bytes cut off, not sent", path, why, offset, nbytes)
