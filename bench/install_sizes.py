"""Installed size and import time of each service's own install (issue 6: installs sized to the host).

For every install in ``INSTALLS`` it makes a fresh virtual environment, installs that service with the repository
distributions it needs (``deploy/install.py``, the same command a host runs), and measures:

- the size of the environment's ``site-packages`` (MB) and the largest third-party packages in it;
- the import time of the service's module (``python -X importtime``, the cold total of the top-level import,
  median of 3 runs in a fresh interpreter each);
- which of the central host's heavy packages (numba, llvmlite, scipy, rerun, polars) it holds.

Prints a table and writes ``bench/results/install_sizes.json``. Run: ``.venv/bin/python bench/install_sizes.py``
(about a minute per install when pip's cache holds the wheels).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("numba", "llvmlite", "scipy", "rerun", "polars")
# (install request, module whose import is timed)
INSTALLS = [
    ("capture", "bridgecam.capture.service"),
    ("capture[synthetic]", "bridgecam.capture.service"),
    ("detect", "bridgecam.detect.service"),
    ("compensate", "bridgecam.compensate.service"),
    ("store", "bridgecam.store.service"),
    ("view", "bridgecam.view.service"),
    ("bridgecam", "bridgecam.app.demo"),
]


def _du_mb(path: Path) -> float:
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            fp = Path(root) / f
            if not fp.is_symlink():
                total += fp.stat().st_size
    return total / 1e6


def _clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}


def _import_ms(py: Path, module: str, cwd: Path) -> float:
    """Cold import of ``module`` in a fresh interpreter, from ``-X importtime`` (cumulative µs of the module)."""
    p = subprocess.run(
        [str(py), "-X", "importtime", "-c", f"import {module}"],
        capture_output=True,
        text=True,
        env=_clean_env(),
        cwd=cwd,
        check=True,
    )
    for line in reversed(p.stderr.splitlines()):
        parts = line.split("|")
        if len(parts) == 3 and parts[2].strip() == module:
            return int(parts[1]) / 1000.0
    raise RuntimeError(f"no importtime line for {module}")


def measure(request: str, module: str, work: Path) -> dict[str, object]:
    venv = work / request.replace("[", "_").replace("]", "")
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    subprocess.run(
        [sys.executable, str(REPO / "deploy" / "install.py"), request, "--python", str(py), "--quiet"],
        check=True,
        env=_clean_env(),
    )
    site = next((venv / "lib").glob("python*/site-packages"))
    packages = sorted(
        ((d.name, _du_mb(d)) for d in site.iterdir() if d.is_dir() and not d.name.endswith(".dist-info")),
        key=lambda kv: -kv[1],
    )
    probe = "import importlib.util as u, sys; print(' '.join(m for m in sys.argv[1:] if u.find_spec(m)))"
    held = subprocess.run(
        [str(py), "-c", probe, *HEAVY], capture_output=True, text=True, env=_clean_env(), cwd=work, check=True
    ).stdout.split()
    times = [_import_ms(py, module, work) for _ in range(3)]
    return {
        "install": request,
        "module": module,
        "site_packages_mb": round(_du_mb(site), 1),
        "largest": [(n, round(mb, 1)) for n, mb in packages[:5]],
        "heavy_packages": held,
        "import_ms_median": round(statistics.median(times), 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="install requests to measure (default: all)")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "install_sizes.json"))
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bridgecam-sizes-") as tmp:
        for request, module in INSTALLS:
            if args.only and request not in args.only:
                continue
            rows.append(measure(request, module, Path(tmp)))
            r = rows[-1]
            print(f"measured {request}: {r['site_packages_mb']} MB", file=sys.stderr, flush=True)
    print(f"\n{'install':<20} {'site-packages MB':>17} {'import ms':>10}  heavy packages held   largest packages (MB)")
    for r in rows:
        heavy = ",".join(r["heavy_packages"]) or "none"  # type: ignore[arg-type]
        largest = ", ".join(f"{n} {mb}" for n, mb in r["largest"][:4])  # type: ignore[union-attr]
        print(f"{r['install']:<20} {r['site_packages_mb']:>17} {r['import_ms_median']:>10}  {heavy:<21} {largest}")
    Path(args.out).write_text(json.dumps({"python": sys.version.split()[0], "installs": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
