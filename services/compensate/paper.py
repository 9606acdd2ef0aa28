"""The paper's two-reference camera-motion compensation (METHOD.md §3, Eqs. 3-22 of Xing, Dai & Zhang 2022).

Per axis every target's uncorrected displacement (Eq. 2) is modelled as ``M_T = m_T + Delta + s_T g_T K``
with the Scheimpflug gain ``g_T = 1 / cos(phi_T + sigma_T alpha)``. From the two references A and B
(``m = 0``), per frame and axis::

    K     = (M_B - M_A) / (s_B g_B - s_A g_A)
    Delta = M_A - s_A g_A K
    m_P   = M_P - Delta - s_P g_P K

Tilt-direction convention (measured, important)
-----------------------------------------------
The paper's sign rule (``sigma_T = +1`` when tilt *right* and ``x_T > W/2`` or tilt *left* and
``x_T <= W/2``) makes the gain grow towards the right of the image for a "right" tilt. In OUR
:class:`~bridgecam.schemas.camera.CameraModel` (OpenCV model, ``tilt_direction="right"`` means ``tau_y = +alpha``)
the horizontal magnification ``du/dpsi`` is proportional to ``1 / cos^2(psi - tau_y)``, i.e. it grows
towards the LEFT for ``tau_y > 0``. So **the paper's "right" corresponds to our negative tau_y** (our
"left"). Measured with exact projected corners (camera 4096x2160, 3.45 um, 135 mm, alpha = 5.1 deg, a 0.3 deg
camera rotation about y, measuring target off the reference line): maximal x residual 0.34 mm with the sign
rule applied in our convention versus 1.21 mm with the paper's rule applied literally (0.79 mm with alpha = 0);
on the slide-table line geometry 0.086 vs 0.18 mm; the same ordering holds for both tilt directions and for
rotation about x. :func:`paper_sigma` therefore takes OUR signed ``tau_y`` and applies the paper's rule with the
direction flipped (``tau_y > 0`` -> the paper's "left"). Pass ``literal=True`` to get the paper's rule read
literally against our direction names (kept for comparison benchmarks only).

Note the paper's gain has the form ``1/cos`` where the exact local gain is ``1/cos^2``; on the paper's
geometry (targets on one line) the difference is absorbed by ``Delta`` and ``K`` to first order, which is why
the method reaches about 0.05 % of the apparent error there, but it leaves visible residuals for targets off
the reference line, under roll, z-translation and out-of-plane motion (use full pose, METHOD.md §4).

Image centre: ``W/2``, ``H/2`` exactly as METHOD.md §3 (the principal point of the ideal camera is
``(W-1)/2``; the 0.5 px difference changes phi by 1.3e-5 rad, negligible).

More than two references: ``K`` and ``Delta`` are the least-squares line through all usable references'
``(s g, M)`` pairs, which is exactly the two-reference formula when there are two.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


class DegenerateUnitError(ValueError):
    """The unit's references are at nearly the same distance: ``|s_B g_B - s_A g_A|`` is tiny relative to their
    mean, so camera translation and rotation cannot be separated (METHOD.md §3). A configuration error."""


def paper_sigma(x_ref_px: F64, width_px: int, tau_y_rad: float, literal: bool = False) -> F64:
    """The paper's side sign ``sigma_T`` (METHOD.md §3), used for both axes.

    Parameters
    ----------
    x_ref_px : (n,) float
        Target centre x in the reference image, px.
    width_px : int
        Image width W.
    tau_y_rad : float
        OUR signed sensor tilt (``CameraModel.tau_y_rad``; ``> 0`` = our "right").
    literal : bool
        False (default): our ``tau_y > 0`` is the paper's tilt *left* (see module docstring; this is the
        convention that makes the compensation correct). True: the paper's rule read literally, our "right"
        = the paper's "right" (wrong for our camera model; for comparison only).

    Returns
    -------
    (n,) float, +1 or -1.
    """
    x = np.asarray(x_ref_px, dtype=np.float64)
    our_right = tau_y_rad >= 0.0
    paper_right = our_right if literal else not our_right
    right_side = x > width_px / 2.0
    plus = right_side if paper_right else ~right_side
    return np.where(plus, 1.0, -1.0)


def scheimpflug_gain(
    centre_ref_xy_px: F64,
    width_px: int,
    height_px: int,
    focal_length_mm: float,
    pixel_pitch_um: float,
    tau_y_rad: float,
    literal: bool = False,
) -> F64:
    """Eqs. 6-15 restated: ``g_T = 1 / cos(phi_T + sigma_T alpha)`` per axis.

    ``phi_T = arctan(|x_T - W/2| p / f)`` for x and ``arctan(|y_T - H/2| p / f)`` for y; ``sigma_T`` from
    :func:`paper_sigma` (x side test for both axes); ``alpha = |tau_y|``.

    Parameters
    ----------
    centre_ref_xy_px : (n, 2) float
        Target centres in the reference image, px.
    width_px, height_px : int
    focal_length_mm, pixel_pitch_um : float
    tau_y_rad : float
        OUR signed tilt (``CameraModel.tau_y_rad``).
    literal : bool
        See :func:`paper_sigma`.

    Returns
    -------
    (n, 2) float, dimensionless gains (g_x, g_y).
    """
    c = np.asarray(centre_ref_xy_px, dtype=np.float64).reshape(-1, 2)
    p_over_f = pixel_pitch_um * 1e-3 / focal_length_mm
    alpha = abs(tau_y_rad)
    sigma = paper_sigma(c[:, 0], width_px, tau_y_rad, literal)
    phi_x = np.arctan(np.abs(c[:, 0] - width_px / 2.0) * p_over_f)
    phi_y = np.arctan(np.abs(c[:, 1] - height_px / 2.0) * p_over_f)
    return np.column_stack([1.0 / np.cos(phi_x + sigma * alpha), 1.0 / np.cos(phi_y + sigma * alpha)])


def degenerate_ratio(sg_refs: F64) -> F64:
    """Per axis ``(max - min) / mean`` of the references' ``s g`` products; ``(n_ref, 2) -> (2,)``.

    For two references this is ``|s_B g_B - s_A g_A| / mean``.
    """
    q = np.asarray(sg_refs, dtype=np.float64)
    return np.asarray(np.abs(q.max(axis=0) - q.min(axis=0)) / np.abs(q.mean(axis=0)), dtype=np.float64)


def check_unit(sg_refs: F64, ratio: float, unit_id: str = "?") -> None:
    """Raise :class:`DegenerateUnitError` when the references cannot separate translation from rotation."""
    q = np.asarray(sg_refs, dtype=np.float64)
    if q.shape[0] < 2:
        raise DegenerateUnitError(f"unit {unit_id}: needs at least two references, got {q.shape[0]}")
    r = degenerate_ratio(q)
    if not np.all(np.isfinite(r)) or np.any(r < ratio):
        raise DegenerateUnitError(
            f"unit {unit_id}: degenerate, references' s*g spread {np.array2string(r, precision=4)} (x, y) is below "
            f"degenerate_ratio {ratio}: the references are at nearly the same distance"
        )


@dataclass(frozen=True)
class PaperSolution:
    """Result of :func:`paper_compensate` for F frames, n targets."""

    m_mm: F64  # (F, n, 2) corrected displacement (references: their residual)
    k_px: F64  # (F, 2) rotation term K per axis
    delta_mm: F64  # (F, 2) translation term Delta per axis
    weights: F64  # (n, n_ref, 2): m_T = M_T - sum_r weights[T, r] M_r (for uncertainty propagation)


@dataclass(frozen=True)
class PaperOperator:
    """The frame-independent part of :func:`paper_compensate` for one unit and one set of usable references.

    Built once (it depends only on the reference image and on which references are usable) and applied to
    every frame by :func:`apply_paper`; ``sigma_coef2`` holds the squared coefficients of
    :func:`paper_sigma_mm`.
    """

    refs: NDArray[np.int_]  # (n_ref,) indices of the references among the n targets
    q: F64  # (n, 2) s_T g_T
    pinv: F64  # (2, 2, n_ref) per axis the pseudo-inverse of [1, q_r] (used with > 2 references)
    weights: F64  # (n, n_ref, 2) m_T = M_T - sum_r weights[T, r] M_r
    sigma_coef2: F64  # (n, n, 2) squared coefficients of m_T in the M_j (independent M)


def paper_operator(
    scale_mm_per_px: F64,
    gain: F64,
    ref_index: list[int] | NDArray[np.int_],
    degenerate_ratio_min: float = 0.02,
    unit_id: str = "?",
) -> PaperOperator:
    """The linear operator of METHOD.md §3 for one unit (see :func:`paper_compensate` for the parameters).

    Raises
    ------
    DegenerateUnitError
        Fewer than two references, or references at nearly the same distance.
    """
    s = np.asarray(scale_mm_per_px, dtype=np.float64)
    q = s[:, None] * np.asarray(gain, dtype=np.float64)  # (n, 2)  s_T g_T
    refs = np.asarray(ref_index, dtype=int)
    check_unit(q[refs], degenerate_ratio_min, unit_id)
    n = q.shape[0]
    weights = np.empty((n, len(refs), 2))
    pinv = np.full((2, 2, len(refs)), np.nan)
    for ax in range(2):
        qr = q[refs, ax]
        if len(refs) == 2:
            a, b = 0, 1
            dq = qr[b] - qr[a]
            lam = (q[:, ax] - qr[a]) / dq
            weights[:, a, ax] = 1.0 - lam
            weights[:, b, ax] = lam
        else:
            X = np.column_stack([np.ones(len(refs)), qr])  # M_r = Delta + q_r K
            pinv[ax] = np.linalg.pinv(X)  # (2, n_ref)
            weights[:, :, ax] = np.column_stack([np.ones(n), q[:, ax]]) @ pinv[ax]
    coef = np.zeros((n, n, 2))
    coef[np.arange(n), np.arange(n), :] = 1.0
    coef[:, refs, :] -= weights
    return PaperOperator(refs=refs, q=q, pinv=pinv, weights=weights, sigma_coef2=coef**2)


def apply_paper(op: PaperOperator, M_mm: F64) -> tuple[F64, F64, F64]:
    """Apply a :class:`PaperOperator` to uncorrected displacements ``(F, n, 2)`` (or ``(n, 2)``).

    Returns ``(m_mm (F, n, 2), k_px (F, 2), delta_mm (F, 2))`` as in :class:`PaperSolution`.
    """
    M = np.asarray(M_mm, dtype=np.float64)
    if M.ndim == 2:
        M = M[None]
    q, refs = op.q, op.refs
    n_frames = M.shape[0]
    if len(refs) == 2:  # both axes at once: the line through the two references (the same operations per axis)
        ra, rb = refs[0], refs[1]
        k = (M[:, rb, :] - M[:, ra, :]) / (q[rb] - q[ra])
        delta = M[:, ra, :] - q[ra] * k
    else:
        k = np.empty((n_frames, 2))
        delta = np.empty((n_frames, 2))
        for ax in range(2):
            coef = M[:, refs, ax] @ op.pinv[ax].T  # (F, 2)
            delta[:, ax], k[:, ax] = coef[:, 0], coef[:, 1]
    m = M - delta[:, None, :] - q[None, :, :] * k[:, None, :]
    return m, k, delta


def paper_compensate(
    M_mm: F64,
    scale_mm_per_px: F64,
    gain: F64,
    ref_index: list[int] | NDArray[np.int_],
    degenerate_ratio_min: float = 0.02,
    unit_id: str = "?",
) -> PaperSolution:
    """Compensate camera motion with the references of one unit (METHOD.md §3), vectorised over frames.

    Parameters
    ----------
    M_mm : (F, n, 2) float
        Uncorrected displacements (Eq. 2) of all n targets of the unit, mm.
    scale_mm_per_px : (n,) float
        ``s_T`` (Eq. 1).
    gain : (n, 2) float
        ``g_T`` per axis (:func:`scheimpflug_gain`).
    ref_index : sequence of int
        Indices of the (usable) reference targets among the n, at least two.
    degenerate_ratio_min : float
        ``CompensationConfig.degenerate_ratio``.
    unit_id : str
        For error messages.

    Returns
    -------
    PaperSolution

    Raises
    ------
    DegenerateUnitError
        Fewer than two references, or references at nearly the same distance.
    """
    op = paper_operator(scale_mm_per_px, gain, ref_index, degenerate_ratio_min, unit_id)
    m, k, delta = apply_paper(op, M_mm)
    return PaperSolution(m_mm=m, k_px=k, delta_mm=delta, weights=op.weights)


def paper_sigma_from_operator(op: PaperOperator, sigma_M_mm: F64) -> F64:
    """:func:`paper_sigma_mm` with the operator's cached coefficients: ``(n, 2)`` mm."""
    sm = np.asarray(sigma_M_mm, dtype=np.float64)
    return np.asarray(np.sqrt(np.einsum("tjk,jk->tk", op.sigma_coef2, sm**2)), dtype=np.float64)


def paper_sigma_mm(sigma_M_mm: F64, weights: F64, ref_index: list[int] | NDArray[np.int_]) -> F64:
    """Standard uncertainty of ``m_T = M_T - sum_r w_Tr M_r`` for independent ``M`` (linear propagation).

    Parameters
    ----------
    sigma_M_mm : (n, 2) float
        Standard uncertainty of each target's uncorrected displacement.
    weights : (n, n_ref, 2) float
        From :class:`PaperSolution`.
    ref_index : sequence of int

    Returns
    -------
    (n, 2) float, mm. A reference's own residual uses the same formula (it is 0 with two references).
    """
    sm = np.asarray(sigma_M_mm, dtype=np.float64)
    refs = np.asarray(ref_index, dtype=int)
    n = sm.shape[0]
    coef = np.zeros((n, n, 2))
    coef[np.arange(n), np.arange(n), :] = 1.0
    coef[:, refs, :] -= weights
    return np.asarray(np.sqrt(np.einsum("tjk,jk->tk", coef**2, sm**2)), dtype=np.float64)
