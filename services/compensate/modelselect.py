"""Which weakly observed quantities a unit estimates, chosen from the data (METHOD.md §4, "Model selection").

With two references the full pose fixes roll only through the references' short corner segments and the
translation along the optical axis (``t_z``) only through their separations; a target's own motion along the
bridge (``d_z``) is seen only through its own corner separation. Each of these is a single quantity ``theta``
whose noise, propagated to every target, can cost more than ignoring it does (the paper ignores all three).

For one such quantity, in nested linear least squares the estimate with ``theta`` free differs from the one
with ``theta`` held at 0 by ``a_T theta_hat`` for every target T (``a_T`` its sensitivity), and that difference is
uncorrelated with the held estimate. So the mean square errors are

    held:      var_held + a_T^2 theta^2
    estimated: var_held + a_T^2 var(theta_hat)

and holding is better, for every target at once, exactly when ``theta^2 < var(theta_hat)``, i.e. when
``E[z^2] < 2`` with ``z = theta_hat / sigma(theta_hat)`` (``E[z^2] = theta^2 / var + 1``).

The datum's own noise puts one constant offset ``delta`` (variance ``var_datum``) into every frame's
``theta_hat``. That offset is noise of the *estimated* model only (holding ``theta`` at the datum's value does not
see it), so it must not count as signal. :class:`WeakTest` therefore estimates ``theta`` in a frame when

* its variation over the last ``m`` of ``window_frames`` frames exceeds the break-even, tested as a chi-square
  at tail probability :data:`VARIATION_P` so that it is valid from :data:`MIN_FRAMES` = 3 frames on:
  ``sum_w (theta_hat - mean_w)^2 / (2 var_frame + var_datum) > chi2_isf(VARIATION_P, m - 1)`` (a real, changing
  motion; ``2 var_frame + var_datum`` is the window variance at break-even, where the motion's own variance equals
  the error variance of estimating it, frame noise plus the datum's). A strong real motion (a plate moving tens of
  mm along the bridge) is so detected within a few frames, which is what "without lag" needs; pure noise passes
  with probability :data:`VARIATION_P` per frame; or
* its mean over the window is beyond what the datum's noise explains: ``mean_w^2 > burst_z^2 (var_datum +
  var_frame / m)`` (a real, lasting offset, e.g. a knocked tripod); or
* this frame departs from the window mean by more than ``burst_z`` frame sigmas (a sudden real motion); or
* the last :data:`PERSIST_FRAMES` frames all lie beyond :data:`PERSIST_Z` sigmas of the held value 0 on the same
  side, the sigma counting the frame's and the datum's noise (a motion growing out of the noise: estimated at
  ~3 sigma instead of ``burst_z``, which halves what holding it can cost while it grows; it then stays estimated
  while beyond 1 sigma, the break-even).

Otherwise ``theta`` is held at 0, the paper's assumption.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2 as _chi2

F64 = NDArray[np.float64]

BREAK_EVEN_Z2 = 2.0
"""Mean ``z^2`` above which estimating a quantity beats holding it at 0 (module docstring)."""


MIN_FRAMES = 3
"""Frames before the variation test can decide (until then only an offset or a sudden frame beyond ``burst_z``)."""

PERSIST_FRAMES = 1
"""Consecutive frames beyond :data:`PERSIST_Z` sigmas (same side) that make a quantity estimated. One: with two,
a roll growing out of exact corners' noise (reported 1e-3 px) was held until the third spread frame of the roll
scene, 0.031 mm (bench/accuracy.py, part 2); with one it is estimated at ~3 sigma (0.0015 mm), at the price of
estimating pure noise in ~0.8 % of the frames instead of ~0.04 % (each such frame costs the estimated model's
noise, the break-even at most: the clear-site checks of part 3 are unchanged)."""

PERSIST_Z = 3.0
"""Sigmas (frame and datum noise) of the persistence test."""

VARIATION_P = 1e-3
"""Tail probability of the chi-square variation test (false estimation rate per frame on pure noise)."""


@lru_cache(maxsize=4096)
def _chi2_isf(p: float, dof: int) -> float:
    return float(_chi2.isf(p, dof))


class WeakTest:
    """Running decision for one weakly observed quantity: estimate it (True) or hold it at 0 (False).

    Parameters
    ----------
    window_frames : int
        Frames in the window of the tests (module docstring).
    burst_z : float
        Sigmas beyond which an offset or a single frame is estimated at once.
    """

    def __init__(self, window_frames: int = 300, burst_z: float = 4.0) -> None:
        n = max(int(window_frames), 2)
        self.values = np.zeros(n)
        self.var_frame = np.zeros(n)
        self.count = 0
        self.next = 0
        self.burst_z2 = float(burst_z) ** 2
        self.last = False
        self.run = 0  # consecutive frames beyond PERSIST_Z sigmas, signed by their side
        # running sums over the window (sum v, sum v^2, sum var_frame), recomputed exactly at every wrap of the
        # ring so rounding cannot accumulate: three numpy reductions per call were a sixth of compensate's time
        self._s = self._s2 = self._sf = 0.0

    def update(self, value: float, var_frame: float, var_datum: float = 0.0) -> bool:
        """Add one frame's estimate and its variances; return whether the quantity is estimated in this frame.

        A non-finite input keeps the previous decision.
        """
        if not (math.isfinite(value) and math.isfinite(var_frame) and var_frame > 0):
            return self.last
        n = len(self.values)
        i = self.next
        if self.count == n:  # the oldest leaves the window
            old, old_f = float(self.values[i]), float(self.var_frame[i])
            self._s -= old
            self._s2 -= old * old
            self._sf -= old_f
        self.values[i] = value
        self.var_frame[i] = var_frame
        self._s += value
        self._s2 += value * value
        self._sf += var_frame
        self.next = (i + 1) % n
        self.count = min(self.count + 1, n)
        m = self.count
        if self.next == 0:
            self._s = float(self.values.sum())
            self._s2 = float(np.dot(self.values, self.values))
            self._sf = float(self.var_frame.sum())
        vf = self._sf / m
        mean = self._s / m
        var = max(self._s2 / m - mean * mean, 0.0)
        varying = m >= MIN_FRAMES and var * m > (2.0 * vf + max(var_datum, 0.0)) * _chi2_isf(VARIATION_P, m - 1)
        offset = mean * mean > self.burst_z2 * (max(var_datum, 0.0) + vf / self.count)
        sudden = (value - mean) ** 2 > self.burst_z2 * var_frame
        var_total = var_frame + max(var_datum, 0.0)
        side = 1 if value > 0 else -1
        if value * value > PERSIST_Z**2 * var_total:
            self.run = self.run + side if self.run * side > 0 else side
        elif not (abs(self.run) >= PERSIST_FRAMES and self.run * side > 0 and value * value > var_total):
            self.run = 0  # (hysteresis: a persistent motion stays estimated while beyond 1 sigma, the break-even)
        persistent = abs(self.run) >= PERSIST_FRAMES
        self.last = bool(varying or offset or sudden or persistent)
        return self.last

    @property
    def variation_z2(self) -> float:
        """Variance of the estimates over the window in units of the mean frame variance (0 before 3 frames)."""
        if self.count < 3:
            return 0.0
        return float(self.values[: self.count].var() / self.var_frame[: self.count].mean())


def z2(value: F64 | float, variance: F64 | float) -> F64:
    """``value^2 / variance`` elementwise; NaN where the variance is not positive or not finite."""
    v = np.asarray(value, dtype=np.float64)
    var = np.asarray(variance, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(np.isfinite(var) & (var > 0), v * v / var, np.nan)
    return np.asarray(out, dtype=np.float64)
