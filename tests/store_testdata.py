"""Record batches for the store tests, built from the message schemas (bridgecam.schemas.messages.SCHEMAS).

Columns the store relies on (bridge, camera, seq, time, target/unit/method) get the given values; every
other column gets a value derived from the row, so a lost or duplicated row is visible in any column.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa

from bridgecam.schemas.messages import SCHEMAS

# 2026-12-14T23:59:50Z: ten seconds before midnight UTC, so a run of 1 Hz rows crosses a date boundary
T_MIDNIGHT_NS = int(dt.datetime(2026, 12, 15, tzinfo=dt.UTC).timestamp()) * 1_000_000_000
T0_NS = T_MIDNIGHT_NS - 10 * 1_000_000_000
S_NS = 1_000_000_000


def _fill(schema: pa.Schema, n: int, given: dict[str, Sequence[object]], salt: np.ndarray) -> pa.RecordBatch:
    cols = []
    for k, f in enumerate(schema):
        if f.name in given:
            cols.append(pa.array(list(given[f.name]), f.type))
        elif pa.types.is_floating(f.type):
            cols.append(pa.array(salt + 0.001 * k, f.type))
        elif pa.types.is_integer(f.type):
            cols.append(pa.array(np.full(n, k), f.type))
        elif pa.types.is_string(f.type):
            cols.append(pa.array([f"{f.name}-{int(s)}" for s in salt], f.type))
        else:
            raise AssertionError(f"no filler for {f}")
    return pa.RecordBatch.from_arrays(cols, schema=schema)


def displacement_batch(
    seq: int,
    targets: Sequence[str] = ("R1", "R2", "M1"),
    *,
    bridge: str = "b01",
    camera: str = "cam0",
    t_ns: int | None = None,
    method: str = "paper",
    unit: str = "U1",
) -> pa.RecordBatch:
    """One frame's displacements (one row per target), t = T0 + seq seconds unless given."""
    n = len(targets)
    t = T0_NS + seq * S_NS if t_ns is None else t_ns
    given: dict[str, Sequence[object]] = {
        "bridge": [bridge] * n,
        "camera": [camera] * n,
        "seq": [seq] * n,
        "t_capture_ns": [t] * n,
        "target_id": list(targets),
        "unit_id": [unit] * n,
        "role": ["reference" if x.startswith("R") else "measuring" for x in targets],
        "method": [method] * n,
        "flags": [0] * n,
    }
    return _fill(SCHEMAS["displacements"], n, given, seq + np.arange(n) / 10.0)


def corners_batch(seq: int, targets: Sequence[str] = ("R1", "R2", "M1"), **kw: object) -> pa.RecordBatch:
    """One frame's corners (one row per target)."""
    n = len(targets)
    t = T0_NS + seq * S_NS
    given: dict[str, Sequence[object]] = {
        "bridge": [kw.get("bridge", "b01")] * n,
        "camera": [kw.get("camera", "cam0")] * n,
        "seq": [seq] * n,
        "t_capture_ns": [t] * n,
        "target_id": list(targets),
        "status": [0] * n,
        "status_name": ["OK"] * n,
    }
    return _fill(SCHEMAS["corners"], n, given, seq + np.arange(n) / 10.0)


def motion_batch(seq: int, units: Sequence[str] = ("U1",), method: str = "paper") -> pa.RecordBatch:
    """One frame's camera motion (one row per unit)."""
    n = len(units)
    given: dict[str, Sequence[object]] = {
        "bridge": ["b01"] * n,
        "camera": ["cam0"] * n,
        "seq": [seq] * n,
        "t_capture_ns": [T0_NS + seq * S_NS] * n,
        "unit_id": list(units),
        "method": [method] * n,
    }
    return _fill(SCHEMAS["motion"], n, given, seq + np.arange(n) / 10.0)


def events_batch(t_ns: Sequence[int], kinds: Sequence[str], *, seq: int = -1) -> pa.RecordBatch:
    """Events at the given times (``seq`` -1: not tied to a frame)."""
    n = len(t_ns)
    given: dict[str, Sequence[object]] = {
        "bridge": ["b01"] * n,
        "camera": ["cam0"] * n,
        "t_ns": list(t_ns),
        "seq": [seq] * n,
        "kind": list(kinds),
        "severity": ["warning"] * n,
        "subject": ["M1"] * n,
        "message": [f"event {k}" for k in kinds],
        "service": ["compensate"] * n,
    }
    return _fill(SCHEMAS["events"], n, given, np.arange(n, dtype=np.float64))


def health_batch(t_ns: int, instance: str = "i0") -> pa.RecordBatch:
    """One health row (no seq column)."""
    given: dict[str, Sequence[object]] = {
        "bridge": ["b01"],
        "camera": ["cam0"],
        "service": ["detect"],
        "instance": [instance],
        "t_ns": [t_ns],
        "extra": ["{}"],
    }
    return _fill(SCHEMAS["health"], 1, given, np.array([1.5]))


def keys_of(table: pa.Table, cols: Sequence[str] = ("seq", "target_id")) -> list[tuple[object, ...]]:
    """Row identities of a table, sorted (to compare what was written with what was read)."""
    data = [table.column(c).to_pylist() for c in cols]
    return sorted(zip(*data, strict=True))


DOCS = __import__("pathlib").Path(__file__).resolve().parents[1] / "docs" / "storage.md"
DOC_ROOT = "/data/bridgecam/store"
DOC_COPY = "/data/bridgecam/copy"
DOC_ENDPOINT = "127.0.0.1:9000"


def doc_example(name: str) -> str:
    """The source of the ``# example: <name>`` python block of docs/storage.md."""
    text = DOCS.read_text()
    marker = f"```python\n# example: {name}\n"
    start = text.index(marker) + len("```python\n")
    return text[start : text.index("```", start)]


def run_doc_example(name: str, replacements: dict[str, str]) -> object:
    """Execute a docs example with its placeholders replaced; returns its ``result`` variable."""
    code = doc_example(name)
    for old, new in replacements.items():
        code = code.replace(old, new)
    scope: dict[str, object] = {}
    exec(compile(code, f"docs/storage.md:{name}", "exec"), scope)
    return scope["result"]


def doc_schema_lines() -> dict[str, list[tuple[str, str]]]:
    """The per-stream column lists of docs/storage.md ("stream: name type, ...")."""
    text = DOCS.read_text()
    block = text.split("## Columns", 1)[1].split("```text\n", 1)[1].split("```", 1)[0]
    out = {}
    for line in block.strip().splitlines():
        stream, cols = line.split(": ", 1)
        out[stream] = [tuple(c.split(" ", 1)) for c in cols.split(", ")]  # type: ignore[misc]
    return out


def lake_rows(root: Path, stream: str, cols: str) -> list[tuple]:
    """``cols`` of every row of ``stream`` in the Parquet lake at ``root``, read by DuckDB (none before a commit)."""
    try:
        return duckdb.sql(
            f"select {cols} from read_parquet('{root}/stream={stream}/**/*.parquet', hive_partitioning=true)"
        ).fetchall()
    except duckdb.Error:
        return []
