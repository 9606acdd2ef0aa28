"""The compiled full-pose path (``bridgecam.compensate.posekernel``) reproduces the numpy formulation it replaced.

``_reference_*`` below are the numpy implementations of ``estimate_pose`` and ``solve_target_displacement`` as they
were before the kernels (commit e77b025), kept here as the oracle: random poses and scenes, cameras with and
without the Scheimpflug tilt and lens distortion, held pose components, ``d_z`` solved, held at 0 or fixed. Every
output agrees to 1e-9 relative (the kernels only sum in another order), or to the rounding floor of an
ill-conditioned quantity where that is larger (the numpy formulation then moves by as much itself when the same
points come in another order); iteration counts and flags are equal but at the convergence test's rounding floor.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridgecam.compensate import fullpose, posekernel
from bridgecam.schemas.camera import CameraModel

_EPS = float(np.finfo(np.float64).eps)
_STEP_FLOOR = 64.0 * _EPS


# ---------------------------------------------------------------------------------------------------- the oracle
def _reference_pose_jacobian(camera, R, t, points_world_m):
    rx = points_world_m @ R.T
    proj, jp = camera.project_with_jacobian(rx + t)
    return proj, fullpose._pose_jacobian_from(jp, rx)


def _reference_hold(R, t, free):
    t = np.zeros(3) if t is None else np.array(t, dtype=np.float64)
    if free.all():
        return R, t
    w = fullpose.rotvec_from_rotation(R)
    w[~free[:3]] = 0.0
    R = fullpose.rotation_from_rotvec(w)
    if not free[3:].all():
        C = -R.T @ t
        C[~free[3:]] = 0.0
        t = -R @ C
    return R, t


def _reference_estimate_pose(
    camera, points_world_m, obs_xy_px, sigma_xy_px, R0=None, t0=None, prior_sigma_rad=0.1, prior_sigma_m=1.0,
    max_iter=20, tol=1e-6, held=(),
):  # fmt: skip
    pts = np.asarray(points_world_m, dtype=np.float64).reshape(-1, 3)
    obs = np.asarray(obs_xy_px, dtype=np.float64).reshape(-1, 2)
    wsq = 1.0 / np.asarray(sigma_xy_px, dtype=np.float64).reshape(-1, 2)
    free = np.array([k not in held for k in range(6)])
    R, t = _reference_hold(np.eye(3) if R0 is None else np.array(R0, dtype=np.float64), t0, free)
    prior_w2 = (np.array([1.0 / prior_sigma_rad] * 3 + [1.0 / prior_sigma_m] * 3) ** 2)[free]
    eye = np.eye(int(free.sum()))
    converged = False
    n_iter = 0
    proj, jac = _reference_pose_jacobian(camera, R, t, pts)
    for _ in range(max_iter):
        r = ((obs - proj) * wsq).reshape(-1)
        A = (jac * wsq[:, :, None]).reshape(-1, 6)[:, free]
        x_now = np.concatenate([fullpose.rotvec_from_rotation(R), t])[free]
        AtA = A.T @ A
        col = np.sqrt(np.diagonal(AtA) + prior_w2)
        N = (AtA + eye * prior_w2) / (col[:, None] * col[None, :])
        g = (A.T @ r - prior_w2 * x_now) / col
        step_w = np.linalg.solve(N, g)
        step = np.zeros(6)
        step[free] = step_w / col
        R = fullpose.rotation_from_rotvec(step[:3]) @ R
        t = t + step[3:]
        if not free.all():
            R, t = _reference_hold(R, t, free)
        n_iter += 1
        proj, jac = _reference_pose_jacobian(camera, R, t, pts)
        if np.max(np.abs(step_w)) < max(tol, _STEP_FLOOR * float(col.max())):
            converged = True
            break
    res = (obs - proj) * wsq
    A = (jac * wsq[:, :, None]).reshape(-1, 6)[:, free]
    AtA = A.T @ A
    info = AtA + np.diag(prior_w2)
    col = np.sqrt(np.diagonal(AtA)) + 1e-300
    sv = np.linalg.svd(A / col, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    cov = np.zeros((6, 6))
    cov[np.ix_(free, free)] = np.linalg.inv(info)
    return fullpose.PoseEstimate(
        R_cam_from_world=R, t_cam_m=t, cov=cov, rms_px=float(np.sqrt(np.mean((obs - proj) ** 2)) * np.sqrt(2.0)),
        chi2=float(np.sum(res**2)), dof=int(obs.size - int(free.sum())), condition=cond, converged=converged,
        n_iter=n_iter, held=tuple(held),
    )  # fmt: skip


def _reference_solve_target_displacement(
    camera, R, t, points_m, obs_xy_px, sigma_xy_px, pose_cov=None, out_of_plane=True, n_iter=6, dz_fixed_m=None,
    dz_var_m2=None,
):  # fmt: skip
    P = np.asarray(points_m, dtype=np.float64)
    n = P.shape[0]
    obs = np.asarray(obs_xy_px, dtype=np.float64).reshape(n, 4)
    w = 1.0 / np.asarray(sigma_xy_px, dtype=np.float64).reshape(n, 4)
    fixed = dz_fixed_m is not None
    k = 3 if (out_of_plane and not fixed) else 2
    d = np.zeros((n, 3))
    if fixed:
        d[:, 2] = np.asarray(dz_fixed_m, dtype=np.float64)
    Rt = R.T

    def linearise(d):
        rx = (P + d[:, None, :]).reshape(-1, 3) @ Rt
        proj, jp = camera.project_with_jacobian(rx + t)
        return proj.reshape(n, 4), jp, rx

    proj, jp, rx = linearise(d)
    for _ in range(n_iter):
        jd = (jp @ R).reshape(n, 4, 3)
        Aw = jd[:, :, :k] * w[:, :, None]
        AwT = Aw.transpose(0, 2, 1)
        rw = (obs - proj) * w
        step = np.linalg.solve(AwT @ Aw, AwT @ rw[:, :, None])[:, :, 0]
        d[:, :k] += step
        small = bool(np.max(np.abs(step)) < 1e-13)
        if small:
            break
        proj, jp, rx = linearise(d)
    else:
        small = False
    if not small:
        jd = (jp @ R).reshape(n, 4, 3)
    Aw = jd[:, :, :k] * w[:, :, None]
    AwT = Aw.transpose(0, 2, 1)
    Ninv = np.linalg.inv(AwT @ Aw)
    cov_k = Ninv.copy()
    if pose_cov is not None:
        jpose = fullpose._pose_jacobian_from(jp, rx).reshape(n, 4, 6)
        S = Ninv @ (AwT * w[:, None, :]) @ jpose
        cov_k = cov_k + S @ np.asarray(pose_cov, dtype=np.float64) @ S.transpose(0, 2, 1)
    cov = np.full((n, 3, 3), np.nan)
    cov[:, :k, :k] = cov_k
    if fixed:
        if dz_var_m2 is not None:
            jz = jd[:, :, 2] * w
            sens = -(Ninv @ (AwT @ jz[:, :, None]))[:, :, 0]
            cov[:, :2, :2] += (
                sens[:, :, None] * sens[:, None, :] * np.asarray(dz_var_m2, dtype=np.float64)[:, None, None]
            )
            cov[:, 2, 2] = dz_var_m2
        return d, cov
    if not out_of_plane:
        d[:, 2] = np.nan
    return d, cov


# ---------------------------------------------------------------------------------------------------- scenes
RTOL = 1e-9


def _camera(kind: str) -> CameraModel:
    if kind == "pinhole":
        return CameraModel.from_physical(135.0, 3.45, 4096, 2160, 0.0)
    if kind == "tilt":
        return CameraModel.from_physical(135.0, 3.45, 4096, 2160, 5.1, "right")
    cam = CameraModel.from_physical(50.0, 3.45, 4096, 2160, 3.0, "left")
    dist = cam.dist.copy()
    dist[:12] = [-0.12, 0.05, 4e-4, -3e-4, -0.01, 0.002, -0.001, 5e-4, 2e-4, -1e-4, 3e-4, 1e-4]
    dist[12] = np.deg2rad(0.7)  # tau_x as well
    return CameraModel(K=cam.K, dist=dist, width_px=cam.width_px, height_px=cam.height_px)


CAMERAS = ["pinhole", "tilt", "tilt+lens"]


def _rot(rng: np.random.Generator, max_rad: float) -> np.ndarray:
    return fullpose.rotation_from_rotvec(rng.uniform(-max_rad, max_rad, 3))


def _scene(rng: np.random.Generator, cam: CameraModel, n: int, far: bool, move_m: float = 0.01):
    """``n`` targets (two corners 100 mm apart), world points ``(n, 2, 3)``, a random pose, every target moved by
    up to ``move_m`` per axis, noisy corners."""
    z = rng.uniform(40.0, 80.0, n) if far else rng.uniform(5.0, 12.0, n)
    half_fov = 0.4 * cam.width_px / cam.fx
    x = rng.uniform(-half_fov, half_fov, n) * z
    y = rng.uniform(-0.4 * half_fov, 0.4 * half_fov, n) * z
    centres = np.stack([x, y, z], axis=1)
    P = np.stack([centres + [-0.05, 0.0, 0.0], centres + [0.05, 0.0, 0.0]], axis=1)
    R = _rot(rng, np.deg2rad(0.5))
    t = rng.uniform(-0.03, 0.03, 3)
    moves = rng.uniform(-move_m, move_m, (n, 1, 3))
    obs = cam.project_world((P + moves).reshape(-1, 3), R, t).reshape(n, 2, 2)
    sig = rng.uniform(0.005, 0.05, (n, 2, 2))
    obs = obs + rng.normal(0.0, 1.0, obs.shape) * sig
    return P, obs, sig


def _assert_rel(a: np.ndarray, b: np.ndarray, what: str, atol: float = 0.0, rtol: float = RTOL) -> None:
    """``|a - b| <= rtol * max|b| + atol`` (NaN where the reference is NaN)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    assert np.array_equal(np.isnan(a), np.isnan(b)), what
    ok = ~np.isnan(b)
    scale = float(np.max(np.abs(b[ok]))) if ok.any() else 0.0
    err = float(np.max(np.abs(a[ok] - b[ok]))) if ok.any() else 0.0
    assert err <= rtol * scale + atol, f"{what}: max error {err:.3g} of scale {scale:.3g}"


def _assert_cov(a: np.ndarray, b: np.ndarray, what: str, rtol: float = RTOL) -> None:
    """Covariances ``(..., k, k)`` agree per entry to ``rtol`` of ``sqrt(C_ii C_jj)``."""
    assert np.array_equal(np.isnan(a), np.isnan(b)), what
    dg = np.nan_to_num(np.abs(np.diagonal(b, axis1=-2, axis2=-1)))
    scale = np.sqrt(dg[..., :, None] * dg[..., None, :])
    err = np.nan_to_num(np.abs(a - b))
    assert np.all(err <= rtol * scale + 1e-300), f"{what}: worst ratio {float(np.max(err / (scale + 1e-300))):.3g}"


def _assert_same_pose(new: fullpose.PoseEstimate, ref: fullpose.PoseEstimate, what: str, max_iter: int = 20) -> None:
    """Equal flags and step counts; for a converged pose equal numbers (an unconverged one is discarded: its
    iterate wanders, and rounding moves it anywhere).

    The convergence test compares the update with its floating-point floor, so where an iterate sits at that
    floor rounding decides the step it stops at: one step more or less (over 14,400 random poses of 40 other
    seeds, 5 did; their numbers still agreed to 1e-11), which may turn "converged" at ``max_iter``.

    The pose covariance is ``inv(J^T W J + P)``, whose condition number is the square of the returned
    ``condition``: inverting it is exact to about ``eps * condition^2`` relative (up to 5e-7 for far references
    through a distorting lens), and the numpy formulation itself moves by as much when the same points are given
    in another order; that is its tolerance when larger than RTOL.
    """
    assert (new.dof, new.held) == (ref.dof, ref.held), what
    assert abs(new.n_iter - ref.n_iter) <= 1, f"{what}: {new.n_iter} steps, {ref.n_iter} before"
    assert new.converged == ref.converged or max_iter in (new.n_iter, ref.n_iter), what
    if not (ref.converged and new.converged):
        return
    _assert_rel(new.R_cam_from_world, ref.R_cam_from_world, f"{what} R")
    _assert_rel(new.camera_centre_m, ref.camera_centre_m, f"{what} centre")
    _assert_rel(new.t_cam_m, ref.t_cam_m, f"{what} t")
    _assert_cov(new.cov, ref.cov, f"{what} cov", max(RTOL, 4.0 * _EPS * ref.condition**2))
    for name in ("rms_px", "chi2", "condition"):
        assert math.isclose(getattr(new, name), getattr(ref, name), rel_tol=RTOL), f"{what} {name}"


# ---------------------------------------------------------------------------------------------------- tests
@pytest.mark.parametrize("kind", CAMERAS)
def test_compiled_projection_and_jacobian_equal_the_camera_model(kind) -> None:
    cam = _camera(kind)
    rng = np.random.default_rng(1)
    p = np.column_stack([rng.uniform(-3, 3, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(5, 80, 50)])
    px, jac = posekernel.project_with_jacobian(posekernel.camera_constants(cam), p)
    ref_px, ref_jac = cam.project_with_jacobian(p)
    np.testing.assert_allclose(px, ref_px, rtol=0, atol=1e-9)
    _assert_rel(jac, ref_jac, "jacobian")


@pytest.mark.parametrize("angle_rad", [0.0, 1e-12, 3e-5, 2e-3, 0.4, 2.0, 2.6, 2.8, 3.1, math.pi - 1e-9])
def test_compiled_rotation_vector_equals_the_python_helper(angle_rad) -> None:
    rng = np.random.default_rng(int(angle_rad * 1e6) + 3)
    for _ in range(5):
        axis = rng.normal(size=3)
        w = angle_rad * axis / np.linalg.norm(axis)
        R = fullpose.rotation_from_rotvec(w)
        got = posekernel.rotvec_from_rotation(R)
        want = fullpose.rotvec_from_rotation(R)
        if angle_rad > math.pi - 1e-6:  # at pi, w and -w are one rotation
            got = got if np.dot(got, want) >= 0 else -got
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, angle_rad))


HELD = [(), (fullpose.ROLL,), (fullpose.TZ,), fullpose.HELD_COMPONENTS, (1,)]


@pytest.mark.parametrize("kind", CAMERAS)
@pytest.mark.parametrize("far", [False, True], ids=["near", "far"])
def test_pose_equals_the_numpy_formulation_for_random_scenes(kind, far) -> None:
    cam = _camera(kind)
    rng = np.random.default_rng(11 + 2 * CAMERAS.index(kind) + int(far))
    for trial in range(12):
        n = 2 + trial % 3
        P, obs, sig = _scene(rng, cam, n, far)
        warm = trial % 2 == 1
        R0 = _rot(rng, 1e-3) if warm else None
        t0 = rng.uniform(-1e-3, 1e-3, 3) if warm else None
        for held in HELD:
            args = (cam, P.reshape(-1, 3), obs.reshape(-1, 2), sig.reshape(-1, 2), R0, t0)
            new = fullpose.estimate_pose(*args, held=held)
            ref = _reference_estimate_pose(*args, held=held)
            _assert_same_pose(new, ref, f"{kind} trial {trial} held {held}")


@pytest.mark.parametrize("kind", CAMERAS)
def test_pose_options_and_an_unconverged_pose_equal_the_numpy_formulation(kind) -> None:
    cam = _camera(kind)
    rng = np.random.default_rng(5)
    P, obs, sig = _scene(rng, cam, 3, False)
    args = (cam, P.reshape(-1, 3), obs.reshape(-1, 2), sig.reshape(-1, 2))
    for kw in ({"max_iter": 1}, {"tol": 1e-12}, {"prior_sigma_rad": 1e-4, "prior_sigma_m": 1e-3}, {"max_iter": 0}):
        new, ref = fullpose.estimate_pose(*args, **kw), _reference_estimate_pose(*args, **kw)
        assert (new.converged, new.n_iter) == (ref.converged, ref.n_iter), kw
        _assert_same_pose(new, ref, str(kw), kw.get("max_iter", 20))
    assert not fullpose.estimate_pose(*args, max_iter=1).converged


@pytest.mark.parametrize("kind", CAMERAS)
@pytest.mark.parametrize("far", [False, True], ids=["near", "far"])
def test_target_solve_equals_the_numpy_formulation_for_random_scenes(kind, far) -> None:
    cam = _camera(kind)
    rng = np.random.default_rng(31 + 2 * CAMERAS.index(kind) + int(far))
    for trial in range(8):
        n = 2 + trial
        P, obs, sig = _scene(rng, cam, n, far)
        floor = 8.0 * _EPS * float(np.max(P[..., 2]))  # a position at distance z is known to ~eps z at best
        est = _reference_estimate_pose(cam, P[:2].reshape(-1, 3), obs[:2].reshape(-1, 2), sig[:2].reshape(-1, 2))
        if not est.converged:  # (two moved references, rarely) a wandering pose: the service discards it
            continue
        R, t = est.R_cam_from_world, est.t_cam_m
        dz = rng.uniform(-0.01, 0.01, n)
        dz_var = rng.uniform(1e-8, 1e-6, n)
        cases = [
            {"pose_cov": None, "out_of_plane": True},
            {"pose_cov": est.cov, "out_of_plane": True},
            {"pose_cov": est.cov, "out_of_plane": False},
            {"pose_cov": None, "out_of_plane": False},
            {"pose_cov": est.cov, "out_of_plane": True, "dz_fixed_m": dz, "dz_var_m2": dz_var},
            {"pose_cov": est.cov, "out_of_plane": True, "dz_fixed_m": dz},
            {"pose_cov": None, "out_of_plane": False, "dz_fixed_m": dz, "dz_var_m2": dz_var},
            {"pose_cov": est.cov, "out_of_plane": True, "n_iter": 1},
            {"pose_cov": est.cov, "out_of_plane": True, "n_iter": 0},
        ]
        for kw in cases:
            what = f"{kind} trial {trial} {sorted(k for k in kw if kw[k] is not None)} {kw.get('out_of_plane')}"
            d, cov = fullpose.solve_target_displacement(cam, R, t, P, obs, sig, **kw)
            d_ref, cov_ref = _reference_solve_target_displacement(cam, R, t, P, obs, sig, **kw)
            # one unconverged step carries the rounding of its solve, eps * cond(N) (d_z is seen ~1e3 times more
            # weakly than d_x at 80 m); the converged solution is a fixed point of the residuals and agrees to RTOL
            rtol = 1e-8 if kw.get("n_iter") == 1 else RTOL
            _assert_rel(d[:, :2], d_ref[:, :2], f"{what} d_xy", floor, rtol)
            _assert_rel(d[:, 2], d_ref[:, 2], f"{what} d_z", floor, rtol)
            # S Cov(pose) S^T: Cov(pose) has the condition number condition^2 and the target's sensitivity to its
            # weak direction largely cancels, so rounding is amplified up to eps * condition^2 (the numpy
            # formulation moves by as much when a target's two corners are given in the other order)
            ctol = RTOL if kw["pose_cov"] is None else max(RTOL, _EPS * est.condition**2)
            _assert_cov(cov, cov_ref, f"{what} cov", ctol)


def test_reference_covariance_and_robust_pose_equal_the_numpy_formulation() -> None:
    cam = _camera("tilt")
    rng = np.random.default_rng(9)
    P, obs, sig = _scene(rng, cam, 6, False, move_m=0.0)
    obs[2] += 3.0  # one disagreeing reference of four: the robust pose rejects it
    est = fullpose.estimate_pose_robust(cam, P[:4], obs[:4], sig[:4])
    assert est.rejected == [2]
    idx = [0, 1, 3]
    ref = _reference_estimate_pose(cam, P[idx].reshape(-1, 3), obs[idx].reshape(-1, 2), sig[idx].reshape(-1, 2))
    _assert_same_pose(est, ref, "robust")
    for held in ((), fullpose.HELD_COMPONENTS):
        for oop in (True, False):
            cov = fullpose.reference_covariance(cam, P, sig, [0, 1, 3], oop, held=held)
            obs0 = cam.project(P.reshape(-1, 3)).reshape(P.shape[0], 2, 2)
            pose = _reference_estimate_pose(
                cam, P[idx].reshape(-1, 3), obs0[idx].reshape(-1, 2), sig[idx].reshape(-1, 2), held=held
            )
            _, want = _reference_solve_target_displacement(cam, np.eye(3), np.zeros(3), P, obs0, sig, pose.cov, oop)
            _assert_cov(cov, want, f"reference covariance held {held} dz {oop}")


def test_a_singular_target_solve_raises_like_numpy() -> None:
    cam = _camera("tilt")
    rng = np.random.default_rng(2)
    P, obs, sig = _scene(rng, cam, 2, False)
    sig[1] = np.inf  # no information on target 1
    with pytest.raises(np.linalg.LinAlgError):
        _reference_solve_target_displacement(cam, np.eye(3), np.zeros(3), P, obs, sig)
    with pytest.raises(np.linalg.LinAlgError):
        fullpose.solve_target_displacement(cam, np.eye(3), np.zeros(3), P, obs, sig)


def test_inputs_are_not_changed_in_place() -> None:
    cam = _camera("tilt+lens")
    rng = np.random.default_rng(4)
    P, obs, sig = _scene(rng, cam, 3, False)
    R0, t0 = _rot(rng, 1e-3), rng.uniform(-1e-3, 1e-3, 3)
    before = [a.copy() for a in (P, obs, sig, R0, t0)]
    est = fullpose.estimate_pose(cam, P.reshape(-1, 3), obs.reshape(-1, 2), sig.reshape(-1, 2), R0, t0, held=(2, 5))
    fullpose.solve_target_displacement(cam, est.R_cam_from_world, est.t_cam_m, P, obs, sig, est.cov)
    for a, b in zip((P, obs, sig, R0, t0), before, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("out_of_plane", [True, False, "auto"])
def test_a_compensator_after_warm_up_needs_no_new_compilation(out_of_plane) -> None:
    """``warm_up`` (run by the service before it is ready, and by deploy/precompile.py) compiles every argument
    type the compensator passes: no later frame waits on numba's compiler, read-only corner arrays included."""
    from compensate_scene import observe, pose, site, world_corners

    from bridgecam.compensate.compensator import Compensator

    posekernel.warm_up()
    kernels = (posekernel.estimate_pose, posekernel.solve_targets)
    before = [len(k.signatures) for k in kernels]
    cw = world_corners({"A": (-0.4, 0.02, 6.1), "P": (0.0, 0.0, 7.0), "B": (0.5, -0.02, 7.9), "Q": (0.2, 0.1, 7.4)})
    comp = Compensator(site(["A", "B"], ["P", "Q"], also=["paper"], out_of_plane=out_of_plane))
    rng = np.random.default_rng(6)
    records = 0
    for i in range(8):
        R, t = pose((0.002 * i, -0.003 * i, 0.001 * i), (0.0005 * i, 0.0, -0.001 * i))
        obs = observe(cw, R, t, i, sigma_px=0.01, noise_px=0.01, rng=rng)
        for tgt in obs.targets.values():
            tgt.corners_xy_px.setflags(write=False)
        res = comp.process(obs)
        records += sum(d.method == "full_pose" and np.isfinite(d.dx_mm) for d in res.displacements)
    c = np.stack([comp.camera.project(cw[k]) for k in ("A", "B")])
    P = fullpose.reconstruct_targets(comp.camera, c)
    for a in (P, c):
        a.setflags(write=False)
    est = fullpose.estimate_pose_robust(comp.camera, P, c, np.full((2, 2, 2), 0.02))
    R_f = np.asfortranarray(est.R_cam_from_world)  # another layout
    fullpose.solve_target_displacement(comp.camera, R_f, est.t_cam_m, P, c, np.full((2, 2, 2), 0.02))
    assert records >= 4 * 7
    assert [len(k.signatures) for k in kernels] == before


def test_paper_two_reference_path_equals_the_per_axis_line_exactly() -> None:
    """``apply_paper`` with two references solves both axes in one array operation: bit for bit the per-axis
    line through the two references that it replaced."""
    from bridgecam.compensate import paper

    rng = np.random.default_rng(8)
    for trial in range(50):
        n = 3 + trial % 4
        op = paper.paper_operator(rng.uniform(0.5, 2.0, n), rng.uniform(0.9, 1.1, (n, 2)), [0, n - 1], 0.0)
        M = rng.normal(0.0, 3.0, (1 + trial % 3, n, 2))
        m, k, delta = paper.apply_paper(op, M)
        for ax in range(2):
            qa, qb = op.q[0, ax], op.q[n - 1, ax]
            k_ax = (M[:, n - 1, ax] - M[:, 0, ax]) / (qb - qa)
            d_ax = M[:, 0, ax] - qa * k_ax
            np.testing.assert_array_equal(k[:, ax], k_ax)
            np.testing.assert_array_equal(delta[:, ax], d_ax)
            np.testing.assert_array_equal(m[..., ax], M[..., ax] - d_ax[:, None] - op.q[None, :, ax] * k_ax[:, None])


def test_a_nan_corner_fails_like_numpy() -> None:
    """A NaN corner: the pose raises ``LinAlgError`` as numpy's SVD did (never "converged" on NaN); in the target
    solve only that target comes out NaN, the others as before."""
    cam = _camera("tilt")
    rng = np.random.default_rng(12)
    P, obs, sig = _scene(rng, cam, 4, False)
    bad = obs.copy()
    bad[1, 0, 1] = np.nan
    args = (cam, P[:2].reshape(-1, 3), bad[:2].reshape(-1, 2), sig[:2].reshape(-1, 2))
    with pytest.raises(np.linalg.LinAlgError):
        _reference_estimate_pose(*args)
    with pytest.raises(np.linalg.LinAlgError):
        fullpose.estimate_pose(*args)
    est = _reference_estimate_pose(cam, P[:2].reshape(-1, 3), obs[:2].reshape(-1, 2), sig[:2].reshape(-1, 2))
    R, t = est.R_cam_from_world, est.t_cam_m
    d, cov = fullpose.solve_target_displacement(cam, R, t, P, bad, sig, est.cov)
    d_ref, cov_ref = _reference_solve_target_displacement(cam, R, t, P, bad, sig, est.cov)
    assert np.isnan(d[1]).all() and np.isnan(d_ref[1]).all()
    keep = [0, 2, 3]
    _assert_rel(d[keep], d_ref[keep], "d", 8.0 * _EPS * float(np.max(P[..., 2])))
    _assert_cov(cov[keep], cov_ref[keep], "cov", max(RTOL, _EPS * est.condition**2))
