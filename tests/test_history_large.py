"""History is complete (DESIGN.md rule 13, issue 10): ``bridgecam query`` gets an answer of 200,000 rows whole
over Zenoh — the store streams it in many batches on one key and the getter asks for ConsolidationMode.NONE —
and the journal's uncommitted tail is part of the answer."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pytest
from zenoh_fixtures import RouterProcess, client_config, subprocess_env, wait_until

from bridgecam.app.supervisor import spawn, terminate
from bridgecam.common.runtime import Service
from bridgecam.schemas import messages as m
from bridgecam.schemas.keys import Keys
from bridgecam.store.parquet_sink import ParquetSink

pytest_plugins = ["zenoh_fixtures"]
pytestmark = pytest.mark.timeout(600)

N_ROWS = 200_000
KEYS = Keys("b01", "cam0")
SITE = """
bridge = "b01"
[camera]
focal_length_mm = 135.0
pixel_pitch_um = 3.45
width_px = 4096
height_px = 2160
tilt_deg = 5.1
tilt_direction = "right"
[[targets]]
id = "A"
role = "reference"
[[targets]]
id = "B"
role = "reference"
[[targets]]
id = "P"
role = "measuring"
[[units]]
id = "u1"
references = ["A", "B"]
measuring = ["P"]
"""


def displacements(seq0: int, n: int) -> pa.Table:
    schema = m.SCHEMAS["displacements"]
    seq = np.arange(seq0, seq0 + n, dtype=np.int64)
    t0 = time.time_ns() - 10**12
    cols = {
        "bridge": pa.array(["b01"] * n),
        "camera": pa.array(["cam0"] * n),
        "seq": seq,
        "t_capture_ns": t0 + seq * 10_000_000,
        "target_id": pa.array(["P"] * n),
        "unit_id": pa.array(["u1"] * n),
        "role": pa.array(["measuring"] * n),
        "method": pa.array(["paper"] * n),
        "flags": np.zeros(n, np.int32),
        "t_compute_ns": t0 + seq * 10_000_000 + 1,
    }
    for f in schema:
        if f.name not in cols:
            cols[f.name] = np.sin(seq / 100.0)
    return pa.table({f.name: cols[f.name] for f in schema}, schema=schema)


def test_a_query_of_200000_rows_arrives_whole_with_the_uncommitted_tail(router: RouterProcess, tmp_path: Path) -> None:
    root = tmp_path / "store"
    sink = ParquetSink(str(root), None)
    for k in range(0, N_ROWS, 25_000):  # eight committed files, like eight journal segments
        sink.commit_table(displacements(k, 25_000), "displacements", "b01/cam0/compensate")
    site = tmp_path / "site.toml"
    site.write_text(SITE)
    logs = tmp_path / "store.log"
    with open(logs, "wb") as f:
        store = spawn(
            [sys.executable, "-m", "bridgecam.common.cli", "store", str(site), "--connect", router.endpoint,
             "--root", str(root), "--commit-s", "3600", "--streams", "displacements"],
            stdout=f, stderr=subprocess.STDOUT, env=subprocess_env(),
        )  # fmt: skip
    try:
        with Service("compensate", KEYS, client_config(router.endpoint), instance="t") as svc:
            assert svc.wait_for_service("store")
            pub = svc.publisher("displacements")
            tail = displacements(N_ROWS, 10).to_batches()[0]
            assert pub.put(tail)  # journaled by the store, not committed (commit every hour)
            out = tmp_path / "h.csv"

            def query_all() -> int:
                p = subprocess.run(
                    [sys.executable, "-m", "bridgecam.common.cli", "query", "--bridge", "b01", "--format", "csv",
                     "--output", str(out), "--connect", router.endpoint],
                    capture_output=True, text=True, env=subprocess_env(),
                )  # fmt: skip
                assert p.returncode == 0, p.stderr
                return pacsv.read_csv(out).num_rows

            assert wait_until(lambda: query_all() == N_ROWS + 10, 300.0, 1.0)
        table = pacsv.read_csv(out)
        assert sorted(table.column("seq").to_pylist()) == list(range(N_ROWS + 10))
    finally:
        assert terminate(store, 60.0, "store") == 0, logs.read_text()[-3000:]
