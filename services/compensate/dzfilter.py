"""Kalman filter of one target's motion along the bridge (``d_z``), fed every frame (METHOD.md §4, out-of-plane).

The per-frame ``d_z`` of a target comes from its own corner separation only, so it is noisy (millimetres at tens
of metres), and it is a difference ``sep(t) - sep(datum)``: the datum frame's own separation noise puts one
constant offset ``b`` into every frame's value. :class:`DzFilter` models both:

* state ``(z, v, a, b)``: the true ``d_z`` and its rate and acceleration (a constant-acceleration model driven by
  white jerk of spectral density :data:`JERK_PSD_M2_S5`), and the datum offset ``b`` (constant);
* measurement ``y = z + b + noise`` with the frame's propagated variance ``R`` times a noise scale measured from
  the data (below);
* prior at the datum epoch: ``z = 0`` exactly (the datum defines the zero), ``v``, ``a`` diffuse, ``b`` with the
  datum's own ``d_z`` variance. The dynamics separate ``b`` from ``z`` (``z`` starts at 0 and moves smoothly), so
  the filter learns part of the datum's offset instead of passing it on to every later record.

Bandwidth. ``q`` = :data:`JERK_PSD_M2_S5` is a stated motion class: a plate moving +-60 mm at 0.3 Hz has an RMS
jerk of about 0.3 m/s^3, and ``q`` = 0.01 m^2/s^5 lets the filter follow it (it was the best of 1e-4..1e-1 on the
rendered out-of-plane scenes, bench/accuracy.py). The steady-state bandwidth is then
``omega_c ~ (q / (R dt))^(1/6)``: about 1.2 Hz with 0.004 px corners on a plate 30 m away at 90 fps, far higher
with exact corners (the lag falls with the noise).

Noise scale. The frame's variance ``R`` comes from the corners' reported uncertainties; the filter also measures
the actual scatter from the second divided differences of ``y`` (which cancel the constant offset and any linear
motion): ``s^2 = (1 + sum u) / (1 + m)`` over the last :data:`NOISE_WINDOW` frames, ``u`` the squared second
difference over its predicted variance, with one prior frame at ``s^2 = 1`` (the reported noise). Exact corners
(reported 1e-3 px, scatter ~0) thus get a high bandwidth and no lag; corners noisier than reported, more smoothing.
At a low frame rate the motion's own curvature counts as noise: the filter smooths more, which is the honest answer
when the frames are too far apart to follow the motion.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

JERK_PSD_M2_S5 = 0.01
"""Spectral density ``q`` (m^2/s^5) of the white jerk that drives the model (the stated bandwidth, module docstring)."""

NOISE_WINDOW = 300
"""Frames over which the noise scale ``s^2`` is measured."""

PRIOR_RATE_M_S = 0.1
"""Prior standard deviation of the rate at the datum epoch (diffuse for a bridge: m/s)."""

PRIOR_ACCEL_M_S2 = 1.0
"""Prior standard deviation of the acceleration at the datum epoch (diffuse)."""

LR_WINDOW = 300
"""Frames of memory of the moving-versus-still log likelihood ratio (exponential forgetting)."""

LR_ON = math.log(1000.0)
"""Log likelihood ratio (moving over still) above which the target is taken as moving: d_z estimated."""

LR_OFF = 0.0
"""... and below which it is taken as still again (hysteresis)."""

_H = np.array([1.0, 0.0, 0.0, 1.0])


def transition(dt: float, q: float) -> tuple[F64, F64]:
    """State transition ``F`` and process noise ``Q`` of the constant-acceleration model over ``dt`` s (4x4, with
    the constant offset ``b`` last)."""
    F = np.eye(4)
    F[0, 1] = F[1, 2] = dt
    F[0, 2] = 0.5 * dt * dt
    d2, d3 = dt * dt, dt * dt * dt
    Q = np.zeros((4, 4))
    Q[:3, :3] = q * np.array(
        [
            [d2 * d3 / 20.0, d2 * d2 / 8.0, d3 / 6.0],
            [d2 * d2 / 8.0, d3 / 3.0, d2 / 2.0],
            [d3 / 6.0, d2 / 2.0, dt],
        ]
    )
    return F, Q


class DzFilter:
    """One target's ``d_z`` filter from its datum epoch on (module docstring).

    Parameters
    ----------
    t0_s : float
        Time of the datum epoch (``d_z = 0`` there).
    var_datum_m2 : float
        Variance of the datum's own ``d_z`` (the offset ``b``'s prior).
    q : float
        White-jerk spectral density, m^2/s^5.
    """

    def __init__(self, t0_s: float, var_datum_m2: float, q: float = JERK_PSD_M2_S5) -> None:
        self.q = float(q)
        self.t0 = self.t = float(t0_s)
        self.x = np.zeros(4)
        vd = var_datum_m2 if math.isfinite(var_datum_m2) and var_datum_m2 > 0 else 0.0
        self.P = np.diag([0.0, PRIOR_RATE_M_S**2, PRIOR_ACCEL_M_S2**2, vd])
        self._hist: list[tuple[float, float, float]] = []  # last three (t, y, R)
        self._u = np.zeros(NOISE_WINDOW)
        self._n_u = 0
        self._next_u = 0
        self.n_updates = 0
        # the still model (z = 0: y = b + noise) beside the moving one, and their log likelihood ratio
        self.b_still = 0.0
        self.var_still = vd
        self.log_lr = 0.0
        self.moving = False

    @property
    def noise_scale(self) -> float:
        """Measured scatter over reported variance, ``s^2`` (1 before any second difference)."""
        m = min(self._n_u, NOISE_WINDOW)
        return float((1.0 + self._u[:m].sum()) / (1.0 + m))

    @property
    def dz(self) -> tuple[float, float]:
        """The current estimate of ``d_z`` (m) and its variance (m^2)."""
        return float(self.x[0]), float(self.P[0, 0])

    def shift(self, dz_m: float, var_m2: float = 0.0) -> None:
        """Move the estimate by ``dz_m`` of variance ``var_m2`` (the series changed its zero, e.g. another pose
        model); the noise measurement restarts its second differences."""
        self.x[0] += dz_m
        if math.isfinite(var_m2) and var_m2 > 0:
            self.P[0, 0] += var_m2
        self._hist.clear()

    def predict(self, t_s: float) -> None:
        """Move the state to ``t_s`` (no measurement: the target was not usable)."""
        dt = float(t_s) - self.t
        if dt > 0:
            F, Q = transition(dt, self.q)
            self.x = F @ self.x
            self.P = F @ self.P @ F.T + Q
            self.t = float(t_s)

    def _measure_noise(self, t_s: float, y: float, r: float) -> None:
        h = self._hist
        h.append((t_s, y, r))
        if len(h) > 3:
            del h[0]
        if len(h) < 3:
            return
        (t0, y0, r0), (t1, y1, r1), (t2, y2, r2) = h
        h1, h2 = t1 - t0, t2 - t1
        if h1 <= 0 or h2 <= 0:
            return
        c0, c1, c2 = 1.0 / (h1 * (h1 + h2)), -1.0 / (h1 * h2), 1.0 / (h2 * (h1 + h2))
        var = c0 * c0 * r0 + c1 * c1 * r1 + c2 * c2 * r2
        d2 = c0 * y0 + c1 * y1 + c2 * y2
        self._u[self._next_u] = d2 * d2 / var
        self._next_u = (self._next_u + 1) % NOISE_WINDOW
        self._n_u += 1

    def update(self, t_s: float, y_m: float, var_m2: float) -> tuple[float, float]:
        """Add one frame's per-frame ``d_z`` (m) and its reported variance; return the filtered ``(d_z, var)``.

        A non-finite value or variance only predicts; the datum epoch's own frame (``t_s <= t0_s``: its value is 0
        by construction, not a measurement) is ignored.
        """
        if t_s <= self.t0:
            return self.dz
        self.predict(t_s)
        if not (math.isfinite(y_m) and math.isfinite(var_m2) and var_m2 > 0):
            return self.dz
        self._measure_noise(float(t_s), float(y_m), float(var_m2))
        r = var_m2 * self.noise_scale
        P, x = self.P, self.x
        Ph = P @ _H
        s = float(_H @ Ph) + r
        nu = y_m - float(_H @ x)
        k = Ph / s
        self.x = x + k * nu
        P = P - np.outer(k, Ph)
        self.P = 0.5 * (P + P.T)
        # the still model's predictive likelihood of the same value, then its update (a weighted mean)
        s_still = self.var_still + r
        nu_still = y_m - self.b_still
        k_still = self.var_still / s_still
        self.b_still += k_still * nu_still
        self.var_still -= k_still * self.var_still
        ll = -0.5 * (math.log(s) + nu * nu / s) + 0.5 * (math.log(s_still) + nu_still * nu_still / s_still)
        self.log_lr = (1.0 - 1.0 / LR_WINDOW) * self.log_lr + ll
        if self.log_lr > LR_ON:
            self.moving = True
        elif self.log_lr < LR_OFF:
            self.moving = False
        self.n_updates += 1
        return self.dz
