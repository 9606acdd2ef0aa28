"""Compiled kernels of the full-pose path (METHOD.md §4): the Gauss-Newton pose and the per-target solves.

:func:`bridgecam.compensate.fullpose.estimate_pose` and :func:`~bridgecam.compensate.fullpose.solve_target_displacement`
are 8-point problems: numpy's per-call overhead, not arithmetic, cost about 1 ms per pose. These numba kernels run
the same algorithm in scalar loops: the same projection and analytic Jacobian as
:meth:`bridgecam.schemas.camera.CameraModel.project_with_jacobian` (normalisation, lens distortion, the tilt
``h = T (x_d, y_d, 1)``, ``u = f_x h_0 / h_2 + c_x``), the same column-scaled normal equations with the zero-motion
prior, the same update, hold, convergence test and output statistics. Only the rounding differs (sums in loops,
small LU solves, one-sided Jacobi for the condition number), so the results agree with the numpy formulation to
1e-9 relative, typically 1e-12, or to the rounding floor of an ill-conditioned quantity (``eps * condition^2``
for covariances at far range, where the numpy formulation moves as much when its points are reordered); the
iteration count may differ by one where the update sits at the convergence test's floor
(``tests/test_compensate_fast.py``). Failures are numpy's: an exactly singular normal matrix, or a NaN/inf in the
final pose Jacobian, return a status that the callers raise as ``numpy.linalg.LinAlgError``.

The kernels are compiled into numba's on-disk cache by :func:`warm_up` (``deploy/precompile.py`` runs it after
install; the compensate service calls it before it declares itself ready), so no frame waits on the compiler.

Camera constants are one float64 vector (:func:`camera_constants`): ``fx, fy, cx, cy, lens, k1, k2, p1, p2, k3, k4,
k5, k6, s1, s2, s3, s4, T00 .. T22`` (``lens`` = 1.0 when any of the 12 lens coefficients is non-zero).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numba as nb
import numpy as np
from numpy.typing import NDArray

from bridgecam.schemas.camera import CameraModel, tilt_matrix

F64 = NDArray[np.float64]

STEP_FLOOR = 64.0 * float(np.finfo(np.float64).eps)
"""Floating-point floor of a whitened Gauss-Newton update (the same as ``fullpose._STEP_FLOOR``)."""
SINGULAR = 1
"""Kernel status: a normal matrix had an exactly zero pivot (numpy raises ``LinAlgError`` there)."""
NOT_FINITE = 2
"""Kernel status: the final pose Jacobian holds NaN or inf (numpy's SVD raises ``LinAlgError`` there)."""

_JIT = {"cache": True, "fastmath": False, "error_model": "numpy", "nogil": True}


def as_arg(x: object, shape: tuple[int, ...]) -> F64:
    """``x`` as a C-contiguous, writeable float64 array of ``shape`` (a view when it is one already).

    The kernels are compiled for exactly that array type: a read-only or strided argument (an Arrow column's
    buffer, a transposed matrix) would make numba compile another specialisation on the first such call.
    """
    a = np.ascontiguousarray(x, dtype=np.float64).reshape(shape)
    return a if a.flags.writeable else a.copy()


@lru_cache(maxsize=64)
def pose_model(
    held: tuple[int, ...], prior_sigma_rad: float, prior_sigma_m: float
) -> tuple[NDArray[np.bool_], F64, int]:
    """The free-component mask ``(6,)``, the prior weights ``(6,)`` and the number of free components of a pose
    model (cached: the arrays are not to be changed)."""
    free = np.array([k not in held for k in range(6)])
    return free, np.array([1.0 / prior_sigma_rad] * 3 + [1.0 / prior_sigma_m] * 3) ** 2, int(free.sum())


def camera_constants(camera: CameraModel) -> F64:
    """The kernels' constant vector ``(26,)`` of a camera (cached on its ``K`` and ``dist``)."""
    return _constants(camera.K.tobytes(), camera.dist.tobytes())


@lru_cache(maxsize=64)
def _constants(k_bytes: bytes, dist_bytes: bytes) -> F64:
    K = np.frombuffer(k_bytes, dtype=np.float64).reshape(3, 3)
    dist = np.frombuffer(dist_bytes, dtype=np.float64)
    lens = 1.0 if bool(np.any(dist[:12] != 0.0)) else 0.0
    tilt = tilt_matrix(dist[12], dist[13])
    out = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2], lens], dist[:12], tilt.ravel()])
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------------------------------------------- projection
@nb.njit(inline="always", **_JIT)
def _project_point(cst: F64, X: float, Y: float, Z: float, jac: F64) -> tuple[float, float]:
    """Pixel of one camera-frame point and ``d(u, v)/d(X, Y, Z)`` into ``jac`` (2, 3) (``project_with_jacobian``)."""
    fx, fy, cx, cy = cst[0], cst[1], cst[2], cst[3]
    xn = X / Z
    yn = Y / Z
    x = xn
    y = yn
    d00 = 1.0
    d01 = 0.0
    d10 = 0.0
    d11 = 1.0
    lens = cst[4] != 0.0
    if lens:
        k1, k2, p1, p2, k3, k4, k5, k6 = cst[5], cst[6], cst[7], cst[8], cst[9], cst[10], cst[11], cst[12]
        s1, s2, s3, s4 = cst[13], cst[14], cst[15], cst[16]
        r2 = xn * xn + yn * yn
        r4 = r2 * r2
        num = 1 + k1 * r2 + k2 * r4 + k3 * r4 * r2
        den = 1 + k4 * r2 + k5 * r4 + k6 * r4 * r2
        radial = num / den
        d_radial = ((k1 + 2 * k2 * r2 + 3 * k3 * r4) - radial * (k4 + 2 * k5 * r2 + 3 * k6 * r4)) / den
        x = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn) + s1 * r2 + s2 * r4
        y = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn + s3 * r2 + s4 * r4
        jx = s1 + 2 * s2 * r2
        jy = s3 + 2 * s4 * r2
        cross = 2 * xn * yn * d_radial + 2 * p1 * xn + 2 * p2 * yn
        d00 = radial + 2 * xn * xn * d_radial + 2 * p1 * yn + 6 * p2 * xn + 2 * xn * jx
        d01 = cross + 2 * yn * jx
        d10 = cross + 2 * xn * jy
        d11 = radial + 2 * yn * yn * d_radial + 6 * p1 * yn + 2 * p2 * xn + 2 * yn * jy
    T = cst[17:26]
    h0 = x * T[0] + y * T[1] + T[2]
    h1 = x * T[3] + y * T[4] + T[5]
    h2 = x * T[6] + y * T[7] + T[8]
    inv = 1.0 / h2
    xt = h0 * inv
    yt = h1 * inv
    fi = fx * inv
    gi = fy * inv
    a00 = (T[0] - xt * T[6]) * fi
    a01 = (T[1] - xt * T[7]) * fi
    a10 = (T[3] - yt * T[6]) * gi
    a11 = (T[4] - yt * T[7]) * gi
    if lens:
        b00 = a00 * d00 + a01 * d10
        b01 = a00 * d01 + a01 * d11
        b10 = a10 * d00 + a11 * d10
        b11 = a10 * d01 + a11 * d11
        a00, a01, a10, a11 = b00, b01, b10, b11
    jac[0, 0] = a00 / Z
    jac[0, 1] = a01 / Z
    jac[0, 2] = -(a00 * xn + a01 * yn) / Z
    jac[1, 0] = a10 / Z
    jac[1, 1] = a11 / Z
    jac[1, 2] = -(a10 * xn + a11 * yn) / Z
    return xt * fx + cx, yt * fy + cy


@nb.njit(**_JIT)
def project_with_jacobian(cst: F64, points_cam_m: F64) -> tuple[F64, F64]:
    """Pixels ``(N, 2)`` and ``d(pixel)/d(point)`` ``(N, 2, 3)`` of camera-frame points ``(N, 3)`` (compiled)."""
    n = points_cam_m.shape[0]
    px = np.empty((n, 2))
    jac = np.empty((n, 2, 3))
    for i in range(n):
        u, v = _project_point(cst, points_cam_m[i, 0], points_cam_m[i, 1], points_cam_m[i, 2], jac[i])
        px[i, 0] = u
        px[i, 1] = v
    return px, jac


# ---------------------------------------------------------------------------------------------------- rotations
@nb.njit(inline="always", **_JIT)
def _rotation_from_rotvec(wx: float, wy: float, wz: float, out: F64) -> None:
    """``fullpose.rotation_from_rotvec`` into ``out`` (3, 3)."""
    th2 = wx * wx + wy * wy + wz * wz
    if th2 < 1e-8:
        a = 1.0 - th2 / 6.0 * (1.0 - th2 / 20.0)
        b = 0.5 - th2 / 24.0 * (1.0 - th2 / 30.0)
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    out[0, 0] = 1.0 - b * (wy * wy + wz * wz)
    out[0, 1] = b * wx * wy - a * wz
    out[0, 2] = b * wx * wz + a * wy
    out[1, 0] = b * wx * wy + a * wz
    out[1, 1] = 1.0 - b * (wx * wx + wz * wz)
    out[1, 2] = b * wy * wz - a * wx
    out[2, 0] = b * wx * wz - a * wy
    out[2, 1] = b * wy * wz + a * wx
    out[2, 2] = 1.0 - b * (wx * wx + wy * wy)


@nb.njit(**_JIT)
def rotvec_from_rotation(R: F64) -> F64:
    """``fullpose.rotvec_from_rotation`` (compiled); near ``pi`` from the symmetric part ``k k^T`` of ``R``."""
    vx = 0.5 * (R[2, 1] - R[1, 2])
    vy = 0.5 * (R[0, 2] - R[2, 0])
    vz = 0.5 * (R[1, 0] - R[0, 1])
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    s = math.sqrt(vx * vx + vy * vy + vz * vz)
    out = np.empty(3)
    th = math.atan2(s, c)
    if c < -0.9:
        # R + R^T = 2 cos(th) I + 2 (1 - cos(th)) k k^T: the largest diagonal gives the best-conditioned column
        one_c = 1.0 - c
        j = 0
        for i in range(1, 3):
            if R[i, i] > R[j, j]:
                j = i
        kk = np.empty(3)
        for i in range(3):
            kk[i] = 0.5 * (R[i, j] + R[j, i]) / one_c
        kk[j] = (R[j, j] - c) / one_c
        norm = math.sqrt(kk[0] * kk[0] + kk[1] * kk[1] + kk[2] * kk[2])
        sign = 1.0 if kk[0] * vx + kk[1] * vy + kk[2] * vz >= 0.0 else -1.0
        for i in range(3):
            out[i] = sign * th * kk[i] / norm
        return out
    k = 1.0 + th * th / 6.0 * (1.0 + 7.0 * th * th / 60.0) if th < 1e-4 else th / s
    out[0] = k * vx
    out[1] = k * vy
    out[2] = k * vz
    return out


@nb.njit(**_JIT)
def _hold(R: F64, t: F64, free: NDArray[np.bool_]) -> None:
    """``fullpose._hold`` in place: held components of ``rotvec(R)`` and of the centre ``-R^T t`` set to 0."""
    all_free = True
    for k in range(6):
        if not free[k]:
            all_free = False
    if all_free:
        return
    w = rotvec_from_rotation(R)
    for k in range(3):
        if not free[k]:
            w[k] = 0.0
    _rotation_from_rotvec(w[0], w[1], w[2], R)
    if not (free[3] and free[4] and free[5]):
        C = np.empty(3)
        for i in range(3):
            C[i] = -(R[0, i] * t[0] + R[1, i] * t[1] + R[2, i] * t[2])
        for i in range(3):
            if not free[3 + i]:
                C[i] = 0.0
        for i in range(3):
            t[i] = -(R[i, 0] * C[0] + R[i, 1] * C[1] + R[i, 2] * C[2])


# ---------------------------------------------------------------------------------------------------- small LU
@nb.njit(**_JIT)
def _lu_solve(A: F64, b: F64, n: int) -> bool:
    """Solve ``A x = b`` (leading ``n x n``) in place by LU with partial pivoting (``A`` destroyed, ``b`` <- x).

    False on an exactly zero pivot (LAPACK's ``gesv`` reports singular there too).
    """
    for c in range(n):
        p = c
        big = abs(A[c, c])
        for r in range(c + 1, n):
            if abs(A[r, c]) > big:
                big = abs(A[r, c])
                p = r
        if big == 0.0:
            return False
        if p != c:
            for j in range(n):
                A[c, j], A[p, j] = A[p, j], A[c, j]
            b[c], b[p] = b[p], b[c]
        for r in range(c + 1, n):
            f = A[r, c] / A[c, c]
            A[r, c] = f
            for j in range(c + 1, n):
                A[r, j] -= f * A[c, j]
            b[r] -= f * b[c]
    for c in range(n - 1, -1, -1):
        acc = b[c]
        for j in range(c + 1, n):
            acc -= A[c, j] * b[j]
        b[c] = acc / A[c, c]
    return True


@nb.njit(**_JIT)
def _lu_inverse(A: F64, n: int, out: F64) -> bool:
    """Inverse of the leading ``n x n`` of ``A`` into ``out`` (column by column; ``A`` kept)."""
    work = np.empty((n, n))
    col = np.empty(n)
    for j in range(n):
        for r in range(n):
            for c in range(n):
                work[r, c] = A[r, c]
            col[r] = 1.0 if r == j else 0.0
        if not _lu_solve(work, col, n):
            return False
        for r in range(n):
            out[r, j] = col[r]
    return True


@nb.njit(**_JIT)
def _singular_value_range(U: F64) -> tuple[float, float]:
    """Largest and smallest singular value of ``U`` (m, n), m >= n, by one-sided Jacobi rotations (``U`` destroyed).

    Hestenes' method: rotate column pairs until all are orthogonal (each pair to ``eps`` of its norms); the
    singular values are then the column norms, to high relative accuracy (LAPACK's SVD is accurate to
    ``eps * sigma_max``, so the two agree to ``eps * condition`` relative).
    """
    m, n = U.shape
    eps = 2.220446049250313e-16
    for _ in range(60):
        rotated = False
        for p in range(n - 1):
            for q in range(p + 1, n):
                alpha = 0.0
                beta = 0.0
                gamma = 0.0
                for i in range(m):
                    alpha += U[i, p] * U[i, p]
                    beta += U[i, q] * U[i, q]
                    gamma += U[i, p] * U[i, q]
                if gamma == 0.0 or abs(gamma) <= eps * math.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                tt = (1.0 if zeta >= 0.0 else -1.0) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                c = 1.0 / math.sqrt(1.0 + tt * tt)
                sn = c * tt
                for i in range(m):
                    up = U[i, p]
                    uq = U[i, q]
                    U[i, p] = c * up - sn * uq
                    U[i, q] = sn * up + c * uq
        if not rotated:
            break
    smax = 0.0
    smin = np.inf
    for j in range(n):
        acc = 0.0
        for i in range(m):
            acc += U[i, j] * U[i, j]
        sv = math.sqrt(acc)
        smax = max(smax, sv)
        smin = min(smin, sv)
    return smax, smin


# ---------------------------------------------------------------------------------------------------- pose
@nb.njit(**_JIT)
def _linearise_pose(
    cst: F64, R: F64, t: F64, pts: F64, wsq: F64, obs: F64, fi: NDArray[np.int64], A: F64, r: F64, e: F64
) -> None:
    """Residuals ``e`` (2m,) px, whitened ``r`` and the whitened pose Jacobian ``A`` (2m, nf) of the free columns
    ``fi`` at the pose ``R, t`` (``fullpose.pose_jacobian``: the rotation columns of a pixel row are ``(R X) x j``)."""
    m = pts.shape[0]
    jp = np.empty((2, 3))
    full = np.empty(6)
    nf = fi.shape[0]
    for i in range(m):
        a0 = R[0, 0] * pts[i, 0] + R[0, 1] * pts[i, 1] + R[0, 2] * pts[i, 2]
        a1 = R[1, 0] * pts[i, 0] + R[1, 1] * pts[i, 1] + R[1, 2] * pts[i, 2]
        a2 = R[2, 0] * pts[i, 0] + R[2, 1] * pts[i, 1] + R[2, 2] * pts[i, 2]
        u, v = _project_point(cst, a0 + t[0], a1 + t[1], a2 + t[2], jp)
        e[2 * i] = obs[i, 0] - u
        e[2 * i + 1] = obs[i, 1] - v
        r[2 * i] = e[2 * i] * wsq[i, 0]
        r[2 * i + 1] = e[2 * i + 1] * wsq[i, 1]
        for q in range(2):
            j0, j1, j2 = jp[q, 0], jp[q, 1], jp[q, 2]
            full[0] = a1 * j2 - a2 * j1
            full[1] = a2 * j0 - a0 * j2
            full[2] = a0 * j1 - a1 * j0
            full[3] = j0
            full[4] = j1
            full[5] = j2
            w = wsq[i, q]
            for c in range(nf):
                A[2 * i + q, c] = full[fi[c]] * w


@nb.njit(**_JIT)
def estimate_pose(
    cst: F64,
    pts: F64,
    obs: F64,
    wsq: F64,
    R0: F64,
    t0: F64,
    free: NDArray[np.bool_],
    prior_w2_all: F64,
    max_iter: int,
    tol: float,
):
    """Weighted Gauss-Newton pose (``fullpose.estimate_pose``; its docstring has the algorithm).

    Returns ``(R, t, cov (6, 6), rms_px, chi2, condition, converged, n_iter, status)``.
    """
    m = pts.shape[0]
    nf = 0
    for k in range(6):
        if free[k]:
            nf += 1
    fi = np.empty(nf, dtype=np.int64)
    q = 0
    for k in range(6):
        if free[k]:
            fi[q] = k
            q += 1
    pw2 = np.empty(nf)
    for c in range(nf):
        pw2[c] = prior_w2_all[fi[c]]
    R = R0.copy()
    t = t0.copy()
    _hold(R, t, free)
    A = np.empty((2 * m, nf))
    r = np.empty(2 * m)
    e = np.empty(2 * m)
    N = np.empty((nf, nf))
    g = np.empty(nf)
    colv = np.empty(nf)
    dR = np.empty((3, 3))
    Rn = np.empty((3, 3))
    step = np.zeros(6)
    converged = False
    n_iter = 0
    status = 0
    _linearise_pose(cst, R, t, pts, wsq, obs, fi, A, r, e)
    for _ in range(max_iter):
        w = rotvec_from_rotation(R)
        x_all = np.array([w[0], w[1], w[2], t[0], t[1], t[2]])
        for a in range(nf):
            for b in range(a, nf):
                acc = 0.0
                for i in range(2 * m):
                    acc += A[i, a] * A[i, b]
                N[a, b] = acc
                N[b, a] = acc
        cmax = 0.0
        for a in range(nf):
            colv[a] = math.sqrt(N[a, a] + pw2[a])
            cmax = max(cmax, colv[a])
        for a in range(nf):
            acc = 0.0
            for i in range(2 * m):
                acc += A[i, a] * r[i]
            g[a] = (acc - pw2[a] * x_all[fi[a]]) / colv[a]
            N[a, a] += pw2[a]
        for a in range(nf):
            for b in range(nf):
                N[a, b] = N[a, b] / (colv[a] * colv[b])
        if not _lu_solve(N, g, nf):
            status = SINGULAR
            break
        smax = 0.0
        for k in range(6):
            step[k] = 0.0
        for a in range(nf):
            step[fi[a]] = g[a] / colv[a]
            v = abs(g[a])
            if not v <= smax:  # NaN propagates (np.max): a NaN update never passes the convergence test
                smax = v
        _rotation_from_rotvec(step[0], step[1], step[2], dR)
        for i in range(3):
            for j in range(3):
                Rn[i, j] = dR[i, 0] * R[0, j] + dR[i, 1] * R[1, j] + dR[i, 2] * R[2, j]
        R[:, :] = Rn
        for i in range(3):
            t[i] = t[i] + step[3 + i]
        if nf < 6:
            _hold(R, t, free)
        n_iter += 1
        _linearise_pose(cst, R, t, pts, wsq, obs, fi, A, r, e)
        if smax < max(tol, STEP_FLOOR * cmax):
            converged = True
            break
    # statistics at the final pose
    info = np.empty((nf, nf))
    for a in range(nf):
        for b in range(a, nf):
            acc = 0.0
            for i in range(2 * m):
                acc += A[i, a] * A[i, b]
            info[a, b] = acc
            info[b, a] = acc
    chi2 = 0.0
    ss = 0.0
    for i in range(2 * m):
        chi2 += r[i] * r[i]
        ss += e[i] * e[i]
    As = np.empty((2 * m, nf))
    for a in range(nf):
        cs = math.sqrt(info[a, a]) + 1e-300
        for i in range(2 * m):
            As[i, a] = A[i, a] / cs
    for i in range(2 * m):
        for a in range(nf):
            if not As[i, a] - As[i, a] == 0.0:
                status = NOT_FINITE
    cond = np.nan
    if status != NOT_FINITE:
        smax, smin = _singular_value_range(As)
        cond = smax / smin if smin > 0 else np.inf
    for a in range(nf):
        info[a, a] += pw2[a]
    inv = np.empty((nf, nf))
    cov = np.zeros((6, 6))
    if not _lu_inverse(info, nf, inv) and status == 0:
        status = SINGULAR
    for a in range(nf):
        for b in range(nf):
            cov[fi[a], fi[b]] = inv[a, b]
    rms = math.sqrt(ss / (2 * m)) * math.sqrt(2.0)
    return R, t, cov, rms, chi2, cond, converged, n_iter, status


# ---------------------------------------------------------------------------------------------------- targets
@nb.njit(**_JIT)
def _linearise_targets(cst: F64, R: F64, t: F64, P: F64, d: F64, proj: F64, jp: F64, rx: F64) -> None:
    """Pixels ``proj`` (n, 4), projection Jacobians ``jp`` (n, 2, 2, 3) and ``R (P + d)`` ``rx`` (n, 2, 3)."""
    n = P.shape[0]
    for i in range(n):
        for c in range(2):
            X = P[i, c, 0] + d[i, 0]
            Y = P[i, c, 1] + d[i, 1]
            Z = P[i, c, 2] + d[i, 2]
            a0 = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * Z
            a1 = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * Z
            a2 = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * Z
            rx[i, c, 0] = a0
            rx[i, c, 1] = a1
            rx[i, c, 2] = a2
            u, v = _project_point(cst, a0 + t[0], a1 + t[1], a2 + t[2], jp[i, c])
            proj[i, 2 * c] = u
            proj[i, 2 * c + 1] = v


@nb.njit(**_JIT)
def _target_jd(R: F64, jp: F64, w: F64, i: int, Aw: F64) -> None:
    """Whitened ``d(pixels)/d(d)`` of target ``i``: ``Aw`` (4, 3) = ``(jp @ R) * w`` (all 3 columns)."""
    for c in range(2):
        for q in range(2):
            row = 2 * c + q
            for j in range(3):
                Aw[row, j] = (jp[i, c, q, 0] * R[0, j] + jp[i, c, q, 1] * R[1, j] + jp[i, c, q, 2] * R[2, j]) * w[
                    i, row
                ]


@nb.njit(**_JIT)
def solve_targets(
    cst: F64,
    R: F64,
    t: F64,
    P: F64,
    obs: F64,
    w: F64,
    pose_cov: F64,
    has_pose_cov: bool,
    k: int,
    n_iter: int,
    fixed: bool,
    dz_fixed: F64,
    has_dz_var: bool,
    dz_var: F64,
):
    """Each target's translation ``d`` and its covariance (``fullpose.solve_target_displacement``).

    ``P`` (n, 2, 3); ``obs``, ``w`` (n, 4) corners and inverse sigmas; ``k`` solved components (2 or 3).
    Returns ``(d (n, 3), cov (n, 3, 3), status)``; the caller sets ``d_z`` NaN when it is held at 0.
    """
    n = P.shape[0]
    d = np.zeros((n, 3))
    if fixed:
        for i in range(n):
            d[i, 2] = dz_fixed[i]
    proj = np.empty((n, 4))
    jp = np.empty((n, 2, 2, 3))
    rx = np.empty((n, 2, 3))
    Aw = np.empty((4, 3))
    N = np.empty((3, 3))
    b = np.empty(3)
    steps = np.empty((n, 3))
    status = 0
    _linearise_targets(cst, R, t, P, d, proj, jp, rx)
    for _ in range(n_iter):
        smax = 0.0
        for i in range(n):
            _target_jd(R, jp, w, i, Aw)
            for a in range(k):
                acc = 0.0
                for row in range(4):
                    acc += Aw[row, a] * ((obs[i, row] - proj[i, row]) * w[i, row])
                b[a] = acc
                for c in range(k):
                    acc = 0.0
                    for row in range(4):
                        acc += Aw[row, a] * Aw[row, c]
                    N[a, c] = acc
            if not _lu_solve(N, b, k):
                status = SINGULAR
                b[:k] = np.nan
            for a in range(k):
                steps[i, a] = b[a]
                v = abs(b[a])
                if not v <= smax:  # NaN propagates, as np.max's
                    smax = v
        for i in range(n):
            for a in range(k):
                d[i, a] += steps[i, a]
        if smax < 1e-13:
            break  # the Jacobian moves by ~1e-13 m / depth: keep the one at the previous iterate
        _linearise_targets(cst, R, t, P, d, proj, jp, rx)
    cov = np.full((n, 3, 3), np.nan)
    Ninv = np.empty((3, 3))
    S = np.empty((3, 6))
    M = np.empty((3, 4))
    jpose = np.empty((4, 6))
    SC = np.empty((3, 6))
    for i in range(n):
        _target_jd(R, jp, w, i, Aw)
        for a in range(k):
            for c in range(k):
                acc = 0.0
                for row in range(4):
                    acc += Aw[row, a] * Aw[row, c]
                N[a, c] = acc
        if not _lu_inverse(N, k, Ninv):
            status = SINGULAR
            Ninv[:, :] = np.nan
        for a in range(k):
            for c in range(k):
                cov[i, a, c] = Ninv[a, c]
        if has_pose_cov:
            # S = Ninv @ (Aw^T * w) @ J_pose: sensitivity of d to the pose (with the opposite sign)
            for a in range(k):
                for row in range(4):
                    acc = 0.0
                    for c in range(k):
                        acc += Ninv[a, c] * Aw[row, c]
                    M[a, row] = acc * w[i, row]
            for cc in range(2):
                a0, a1, a2 = rx[i, cc, 0], rx[i, cc, 1], rx[i, cc, 2]
                for q in range(2):
                    j0, j1, j2 = jp[i, cc, q, 0], jp[i, cc, q, 1], jp[i, cc, q, 2]
                    row = 2 * cc + q
                    jpose[row, 0] = a1 * j2 - a2 * j1
                    jpose[row, 1] = a2 * j0 - a0 * j2
                    jpose[row, 2] = a0 * j1 - a1 * j0
                    jpose[row, 3] = j0
                    jpose[row, 4] = j1
                    jpose[row, 5] = j2
            for a in range(k):
                for p in range(6):
                    acc = 0.0
                    for row in range(4):
                        acc += M[a, row] * jpose[row, p]
                    S[a, p] = acc
            for a in range(k):
                for p in range(6):
                    acc = 0.0
                    for q in range(6):
                        acc += S[a, q] * pose_cov[q, p]
                    SC[a, p] = acc
            for a in range(k):
                for c in range(k):
                    acc = 0.0
                    for p in range(6):
                        acc += SC[a, p] * S[c, p]
                    cov[i, a, c] += acc
        if fixed and has_dz_var:
            # d(d_xy)/d(d_z) = -Ninv Aw^T (whitened d_z column)
            sens = np.empty(2)
            for a in range(2):
                acc = 0.0
                for c in range(2):
                    inner = 0.0
                    for row in range(4):
                        inner += Aw[row, c] * Aw[row, 2]
                    acc += Ninv[a, c] * inner
                sens[a] = -acc
            for a in range(2):
                for c in range(2):
                    cov[i, a, c] += sens[a] * sens[c] * dz_var[i]
            cov[i, 2, 2] = dz_var[i]
    return d, cov, status


# ---------------------------------------------------------------------------------------------------- warm-up
def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel by one pose and one target solve, with and without lens
    distortion, held components, a pose covariance and a fixed ``d_z``: the first frame of a service then waits
    on no compiler (several seconds on a loaded core otherwise)."""
    from bridgecam.compensate import fullpose

    for lens in (False, True):
        dist = np.zeros(14)
        dist[13] = np.deg2rad(5.0)
        if lens:
            dist[0] = -0.05
        cam = CameraModel(np.array([[39130.0, 0, 2047.5], [0, 39130.0, 1079.5], [0, 0, 1.0]]), dist, 4096, 2160)
        P = np.array([[[-0.27, 0.01, 6.1], [-0.17, 0.01, 6.1]], [[0.2, -0.01, 7.9], [0.3, -0.01, 7.9]]])
        obs = cam.project(P.reshape(-1, 3)).reshape(2, 2, 2) + 0.01
        sig = np.full((2, 2, 2), 0.02)
        est = fullpose.estimate_pose_robust(cam, P, obs, sig)
        held = fullpose.estimate_pose(cam, P.reshape(-1, 3), obs.reshape(-1, 2), sig.reshape(-1, 2), held=(2, 5))
        for R, t, cov in ((est.R_cam_from_world, est.t_cam_m, est.cov), (held.R_cam_from_world, held.t_cam_m, None)):
            for oop in (True, False):
                fullpose.solve_target_displacement(cam, R, t, P, obs, sig, cov, oop)
        fullpose.solve_target_displacement(cam, est.R_cam_from_world, est.t_cam_m, P, obs, sig, est.cov, True,
                                           dz_fixed_m=np.zeros(2), dz_var_m2=np.full(2, 1e-6))  # fmt: skip
        fullpose.solve_target_displacement(cam, est.R_cam_from_world, est.t_cam_m, P, obs, sig, est.cov, True,
                                           dz_fixed_m=np.zeros(2))  # fmt: skip
