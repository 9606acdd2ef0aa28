"""The store's core, pure of Zenoh: journal what arrives, commit it to Parquet, ride out storage outages.

Two local resources can fail while records stream (issue 10, fault matrix): the object store (an S3 endpoint
down) and the local disk (full). Neither may lose or duplicate a record, and neither may stop the other
streams:

- **Commit off the journaling path.** Records are appended to the journal on the service's worker under a
  lock held only for the append; commits (Parquet on local disk or S3) run on a thread of their own. An S3
  stall therefore never stops journaling: the journal grows on local disk while the commits fail.
- **Commit retried with back-off.** A failed commit keeps its segments in the journal (the sink deletes a
  segment only after every file of it is written, see :mod:`bridgecam.store.parquet_sink`); the next
  attempt comes after 1, 2, 4, … s, at most ``retry_max_s``. While sealed segments are waiting, the open
  segments are not sealed, so an outage grows one segment per stream and source (up to the journal's
  ``roll_bytes``) instead of a heap of small ones; memory stays bounded by one segment at a time. Replaying
  a segment is idempotent, so an upload that succeeded without its answer duplicates nothing.
- **Disk full.** An append the journal cannot write (``ENOSPC``) leaves no torn bytes (the journal cuts
  them off) and is kept in a bounded in-memory backlog, in arrival order, retried with back-off; while the
  backlog is not empty, new batches queue behind it so each source's order is kept. The journal never takes
  the last ``reserve_bytes`` of its filesystem: a commit needs room for a Parquet file before it can delete
  the segment it came from, so a journal that filled the disk would block every commit for good (measured:
  a 60 s backlog drained into a 16 MiB disk did exactly that). When the backlog
  reaches ``backlog_max_bytes`` :meth:`Store.append` blocks (back-pressure on the inbox and, through
  BLOCK congestion control, on the publishers) until the disk takes writes again. Rows still in the backlog
  when the store stops with the disk still full are logged and counted as ``rows_lost``.
- **Visible.** Failures are counted (:class:`StoreCounters`, reported in the store's health record under
  ``extra.store``), logged, and announced once per outage as events (``store_commit_failed`` /
  ``store_commit_recovered``, ``store_journal_failed`` / ``store_journal_recovered``) with the outage's
  length and number of failed attempts.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from bridgecam.store.compaction import compact, compact_crowded
from bridgecam.store.journal import Journal, JournalError, parse_segment_name
from bridgecam.store.parquet_sink import ParquetSink

log = logging.getLogger("bridgecam.store")

MiB = 1024 * 1024

EventFn = Callable[[str, str, str, str], None]  # (kind, subject, message, severity)


@dataclass
class StoreCounters:
    """What the store reports about its storage (health ``extra.store``)."""

    rows_journaled: int = 0
    commits_ok: int = 0
    commit_failures: int = 0  # failed commit attempts (each retry counts)
    commit_outages: int = 0  # runs of consecutive failed attempts
    commit_failing_since_ns: int = 0  # wall clock of the first failure of the current outage; 0: none
    last_commit_outage_s: float = 0.0  # length of the last outage, first failure to the commit that ended it
    last_commit_recovered_ns: int = 0
    journal_failures: int = 0  # appends the journal could not write (disk full, I/O error)
    journal_outages: int = 0
    journal_failing_since_ns: int = 0
    last_journal_outage_s: float = 0.0
    last_journal_recovered_ns: int = 0
    backlog_rows: int = 0  # rows waiting in memory for the journal
    backlog_bytes: int = 0
    backlog_peak_bytes: int = 0
    backpressure_waits: int = 0  # appends that blocked because the backlog was full
    rows_lost: int = 0  # rows still in the backlog when the store stopped with the journal failing
    pending_segments: int = 0  # sealed segments waiting for a commit (at the last attempt)


def _backoff(attempt: int, cap_s: float) -> float:
    """1, 2, 4, … s after the ``attempt``-th consecutive failure (1-based), at most ``cap_s``."""
    return float(min(cap_s, 2.0 ** max(0, attempt - 1)))


class Store:
    """Journals per (stream, source) + one Parquet sink, with retries for both (see the module docstring).

    Parameters
    ----------
    sink : ParquetSink
        Where sealed segments are committed.
    journal_dir : Path
        Local journal directory.
    fsync : str
        Journal fsync policy (``always`` or ``interval``).
    retry_max_s : float
        Longest wait between two commit attempts while commits fail.
    backlog_max_bytes : int
        Bound of the in-memory backlog of batches the journal could not write; beyond it, appends block.
    reserve_bytes : int
        Free space of the journal's filesystem that appends leave to commits and compaction (if the Parquet
        root is on the same disk); an append that would go below it is kept in the backlog instead.
    on_event : callable, optional
        ``(kind, subject, message, severity)``: how outages are announced (the service publishes events).
    """

    def __init__(
        self,
        sink: ParquetSink,
        journal_dir: Path,
        fsync: str,
        *,
        retry_max_s: float = 5.0,
        backlog_max_bytes: int = 64 * MiB,
        reserve_bytes: int = 256 * MiB,
        on_event: EventFn | None = None,
    ) -> None:
        self.sink = sink
        self.dir = journal_dir
        self.fsync = fsync
        self.retry_max_s = float(retry_max_s)
        self.backlog_max_bytes = int(backlog_max_bytes)
        self.reserve_bytes = int(reserve_bytes)
        self.on_event = on_event
        # the service is shutting down: an append held by back-pressure gives up waiting (its batch stays in
        # the backlog for close()), so the worker reaches the stop hooks
        self.is_stopping: Callable[[], bool] = lambda: False
        self.journals: dict[tuple[str, str], Journal] = {}
        self.counters = StoreCounters()
        self.lock = threading.Lock()  # the journals and the backlog: held briefly
        self.commit_lock = threading.Lock()  # one committer at a time (the commit thread, a history query)
        self._backlog: deque[tuple[str, str, pa.RecordBatch]] = deque()
        self._journal_attempts = 0  # consecutive failed journal writes
        self._journal_retry_at = 0.0  # monotonic time of the next journal retry
        self._commit_attempts = 0  # consecutive failed commits
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def rows(self) -> int:
        return self.counters.rows_journaled

    # ------------------------------------------------------------------ journaling

    def recover(self) -> None:
        """Seal segments a crashed run left open, then commit every sealed segment (nothing accepted is lost).

        A commit that fails here (S3 down at start-up, disk full) does not stop the store: the segments stay
        in the journal and the commit thread retries them.
        """
        self.dir.mkdir(parents=True, exist_ok=True)
        for p in sorted(self.dir.iterdir()):
            parsed = parse_segment_name(p.name)
            if parsed is None:
                continue
            stream, source, _segno, sealed = parsed
            if not sealed and (stream, source) not in self.journals:
                j = Journal(self.dir, stream, source)
                if j.recovery.torn_bytes:
                    log.warning("journal %s/%s: recovered with a torn tail: %s", stream, source, j.recovery)
                j.seal()
                j.close()
        if self.commit():
            log.info("startup: committed pending journal segments: %s", self.sink.stats)

    def append(self, stream: str, source: str, batch: pa.RecordBatch) -> None:
        """Journal one batch; keep it in the backlog if the journal cannot take it; block while that is full."""
        with self.lock:
            if self._backlog:
                self._drain_locked(force=False)
            if not self._backlog:
                try:
                    self._journal_locked(stream, source, batch)
                    self._journal_ok_locked()
                    return
                except (JournalError, OSError, pa.ArrowException) as exc:
                    self._journal_failed_locked(exc)
            self._backlog.append((stream, source, batch))
            c = self.counters
            c.backlog_rows += batch.num_rows
            c.backlog_bytes += batch.nbytes
            c.backlog_peak_bytes = max(c.backlog_peak_bytes, c.backlog_bytes)
            full = c.backlog_bytes >= self.backlog_max_bytes
            if full:
                c.backpressure_waits += 1
        while full and not self._stop.is_set() and not self.is_stopping():
            # back-pressure: the worker waits, its inbox fills, and BLOCK congestion holds the publishers
            self._stop.wait(max(0.05, self._journal_retry_at - time.monotonic()))
            with self.lock:
                self._drain_locked(force=False)
                full = self.counters.backlog_bytes >= self.backlog_max_bytes

    def _journal_locked(self, stream: str, source: str, batch: pa.RecordBatch) -> None:
        if self.reserve_bytes > 0:
            st = os.statvfs(self.dir)
            free = st.f_bavail * st.f_frsize
            if free - batch.nbytes < self.reserve_bytes:
                raise JournalError(
                    f"{self.dir}: {free} bytes free, below the {self.reserve_bytes} bytes kept for commits "
                    f"(No space left for the journal)"
                )
        key = (stream, source)
        j = self.journals.get(key)
        if j is None:
            j = Journal(self.dir, stream, source, fsync=self.fsync, roll_seconds=3600)
            self.journals[key] = j
        j.append(batch)
        self.counters.rows_journaled += batch.num_rows

    def _drain_locked(self, force: bool, budget_s: float = 0.05) -> None:
        """Journal the backlog in order, if a retry is due (or ``force``); stop at the first failure.

        At most ``budget_s`` per call (unless ``force``): a long backlog drains a slice at each append rather
        than holding the worker (and behind it the inbox, the router and the publishers) for seconds.
        """
        if not self._backlog or (not force and time.monotonic() < self._journal_retry_at):
            return
        c = self.counters
        until = time.monotonic() + budget_s
        while self._backlog:
            if not force and time.monotonic() > until:
                return  # the rest at the next append or commit round
            stream, source, batch = self._backlog[0]
            try:
                self._journal_locked(stream, source, batch)
            except (JournalError, OSError, pa.ArrowException) as exc:
                self._journal_failed_locked(exc)
                return
            self._backlog.popleft()
            c.backlog_rows -= batch.num_rows
            c.backlog_bytes -= batch.nbytes
        self._journal_ok_locked()

    def _journal_failed_locked(self, exc: BaseException) -> None:
        c = self.counters
        c.journal_failures += 1
        self._journal_attempts += 1
        self._journal_retry_at = time.monotonic() + _backoff(self._journal_attempts, min(5.0, self.retry_max_s))
        if not c.journal_failing_since_ns:
            c.journal_failing_since_ns = time.time_ns()
            c.journal_outages += 1
            msg = f"journal write failed, records kept in memory (at most {self.backlog_max_bytes} bytes): {exc}"
            log.error("store: %s", msg)
            self._event("store_journal_failed", str(self.dir), msg, "error")

    def _journal_ok_locked(self) -> None:
        c = self.counters
        if not c.journal_failing_since_ns:
            return
        now = time.time_ns()
        c.last_journal_outage_s = (now - c.journal_failing_since_ns) / 1e9
        c.last_journal_recovered_ns = now
        msg = (
            f"journal writes again after {c.last_journal_outage_s:.1f} s and {self._journal_attempts} failed "
            f"attempt(s); backlog journaled"
        )
        c.journal_failing_since_ns = 0
        self._journal_attempts = 0
        log.warning("store: %s", msg)
        self._event("store_journal_recovered", str(self.dir), msg, "info")

    # ------------------------------------------------------------------ committing

    def commit(self) -> bool:
        """Commit what is sealed, then seal the open segments and commit them; True if everything committed.

        The journal lock is held only to list and seal segments, never during a Parquet or S3 write, so a slow
        or failing store never stops journaling (issue 10). When the sealed segments cannot be committed, the
        open ones stay open (see the module docstring). A partition that a commit leaves with more than 64
        files is compacted at once. Failures are counted, logged and retried by the caller, never raised.
        """
        with self.commit_lock:
            paths: list[str] = []
            try:
                with self.lock:
                    self._drain_locked(force=False)
                    for j in self.journals.values():
                        j.sync_if_due()
                paths += self._commit_sealed()
                with self.lock:
                    for j in self.journals.values():
                        if j.open_segment is not None:
                            j.seal()
                paths += self._commit_sealed()
                compact_crowded(self.sink, paths)
            except Exception as exc:
                self._commit_failed(exc)
                return False
            self._commit_ok()
            return True

    def _sealed(self) -> list[Path]:
        """Every sealed segment in the journal directory (any stream and source; also those a failed commit
        at start-up left), oldest first per (stream, source)."""
        return sorted(p for p in self.dir.iterdir() if (n := parse_segment_name(p.name)) and n[3])

    def _commit_sealed(self) -> list[str]:
        paths: list[str] = []
        segments = self._sealed()
        self.counters.pending_segments = len(segments)
        for seg in segments:
            if seg.exists():
                paths += self.sink.commit_segment(seg).paths
                self.counters.pending_segments -= 1
        return paths

    def _commit_failed(self, exc: BaseException) -> None:
        c = self.counters
        c.commit_failures += 1
        self._commit_attempts += 1
        if not c.commit_failing_since_ns:
            c.commit_failing_since_ns = time.time_ns()
            c.commit_outages += 1
            msg = f"commit failed, segments kept in the journal and retried: {type(exc).__name__}: {exc}"
            log.error("store: %s", msg)
            self._event("store_commit_failed", self.sink.root, msg[:1000], "error")
        else:
            log.warning("store: commit attempt %d failed: %s", self._commit_attempts, exc)

    def _commit_ok(self) -> None:
        c = self.counters
        c.commits_ok += 1
        c.pending_segments = 0
        if not c.commit_failing_since_ns:
            return
        now = time.time_ns()
        c.last_commit_outage_s = (now - c.commit_failing_since_ns) / 1e9
        c.last_commit_recovered_ns = now
        msg = f"commits again after {c.last_commit_outage_s:.1f} s and {self._commit_attempts} failed attempt(s)"
        c.commit_failing_since_ns = 0
        self._commit_attempts = 0
        log.warning("store: %s", msg)
        self._event("store_commit_recovered", self.sink.root, msg, "info")

    def next_commit_in(self, period_s: float) -> float:
        """Seconds to the next commit attempt: the period, or while commits fail the back-off (1, 2, 4, … s up
        to ``retry_max_s``, whatever the period: a first retry comes soon, a long outage is not hammered)."""
        if self._commit_attempts:
            return _backoff(self._commit_attempts, self.retry_max_s)
        return period_s

    def compact(self) -> None:
        """Merge each partition's small files (one file per stream, camera and hour), off the journaling lock."""
        with self.commit_lock:
            compact(self.sink)

    def start_committing(self, period_s: float, compact_period_s: float) -> None:
        """Commit every ``period_s`` (sooner, with back-off, while commits fail) and compact every
        ``compact_period_s``, on a thread of its own (off the service's worker, which journals)."""

        def loop() -> None:
            next_compact = time.monotonic() + compact_period_s
            while not self._stop.wait(self.next_commit_in(period_s)):
                if self.commit() and time.monotonic() >= next_compact:
                    next_compact = time.monotonic() + compact_period_s
                    try:
                        self.compact()
                    except Exception:
                        log.exception("store: compaction failed; retried at the next period")

        self._thread = threading.Thread(target=loop, name="commit", daemon=True)
        self._thread.start()

    def health(self) -> dict[str, Any]:
        """The counters, for the health record's ``extra.store``."""
        with self.lock:
            return asdict(self.counters)

    def close(self) -> None:
        """Stop committing, journal the backlog if the disk takes it, commit everything, close the journals.

        What cannot be committed now (S3 still down) stays in the journal for the next start; rows the
        journal still cannot take are counted as lost and logged.
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with self.lock:
            self._drain_locked(force=True)
            if self._backlog:
                lost = self.counters.backlog_rows
                self.counters.rows_lost += lost
                log.error("store: %d row(s) could not be journaled before shutdown (disk full) and are lost", lost)
                self._event("store_rows_lost", str(self.dir), f"{lost} row(s) not journaled at shutdown", "error")
        ok = self.commit()
        with self.commit_lock, self.lock:
            for j in self.journals.values():
                j.close()
        if not ok:
            log.error(
                "store: stopping with %d segment(s) not committed; committed at the next start", len(self._sealed())
            )
            return
        try:
            compact(self.sink)  # a clean shutdown leaves one file per stream, camera and hour
        except Exception:  # the data is committed already; compaction is retried at the next start
            log.exception("store: compaction at shutdown failed")

    def _event(self, kind: str, subject: str, message: str, severity: str) -> None:
        if self.on_event is not None:
            try:
                self.on_event(kind, subject, message, severity)
            except Exception:
                log.exception("store: cannot announce %s", kind)
