"""Compile the numba kernels of whatever bridgecam distributions are installed, into numba's on-disk cache.

Run once after installing (the Makefile's install step does): the first fit or render of a process then loads
the compiled kernels in a second or two instead of compiling them for a minute or more. Distributions that are
not installed are skipped (a capture-only host has neither kernel).
"""

from __future__ import annotations

import importlib
import time

KERNELS = ("bridgecam.detect.xcorner", "bridgecam.compensate.posekernel", "bridgecam.sim.render")


def main() -> int:
    for name in KERNELS:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError:
            print(f"precompile: {name} not installed, skipped")
            continue
        t0 = time.monotonic()
        mod.warm_up()
        print(f"precompile: {name} ready in {time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
