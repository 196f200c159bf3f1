"""The linear algebra every solver step shares, written once: damped least squares, the damped
pseudo-inverse, the null-space projector and the mask of joints held on a limit.

Batched over the leading dimension ``N``; ``J (N, m, n)`` is a task Jacobian (m task rows, n
joints), ``e (N, m)`` its residual. Every function runs unchanged on CPU and CUDA, in float32 and
float64, and is plain torch (differentiable where that means anything); :func:`held_step` also takes
float64 numpy arrays (:func:`damped_step64`).
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit
from scipy.linalg.lapack import dposv as _dposv

__all__ = ["spd_solve", "damped_step", "pseudo_inverse", "null_space_projector", "held_joints", "held_step", "damped_step64"]


_UNROLLED_MAX = 16  # up to this size the unrolled Cholesky is faster (several frames stack 12-24 rows)


def spd_solve(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Solve ``A x = b`` for symmetric positive definite ``A (N, n, n)``; ``b (N, n)`` -> ``(N, n)``
    or ``b (N, n, k)`` -> ``(N, n, k)``.

    Cholesky, unrolled over the small ``n`` with every entry a batch vector: for many tiny systems
    this is several times faster on the CPU than batched LAPACK calls, and it runs unchanged on
    CUDA. A pivot that is not positive (a singular ``A``) is clamped to the dtype's smallest normal
    number instead of failing: the caller's damping keeps ``A`` definite. Above ``n = 16`` (the
    stacked rows of several frames) LAPACK's batched Cholesky is used; a matrix it finds not definite
    gives a non-finite result, which the solvers reject as a trial.
    """
    n = A.shape[-1]
    if n > _UNROLLED_MAX:  # the unrolled form's n^3 / 6 vector operations lose to LAPACK's batched calls
        L, info = torch.linalg.cholesky_ex(A)
        x = torch.cholesky_solve(b[..., None] if b.ndim == 2 else b, L)
        x = x[..., 0] if b.ndim == 2 else x
        bad = info > 0  # not definite: LAPACK leaves a partial factor, whose solution is finite garbage
        if bool(bad.any()):
            x = torch.where(bad.reshape(-1, *([1] * (x.ndim - 1))), torch.full_like(x, float("nan")), x)
        return x
    tiny = torch.finfo(A.dtype).tiny
    if b.ndim == 3:  # several right-hand sides: every entry of L a column (N, 1) against (N, k)
        A = A[..., None]
    L: list[list[torch.Tensor]] = [[] for _ in range(n)]  # L[i][j], j <= i
    inv_diag = []
    for j in range(n):
        s = A[:, j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        inv = torch.rsqrt(s.clamp_min(tiny))
        inv_diag.append(inv)
        L[j].append(s * inv)  # sqrt(s)
        for i in range(j + 1, n):
            s = A[:, i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i].append(s * inv)
    y = []
    for i in range(n):  # L y = b
        s = b[:, i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y.append(s * inv_diag[i])
    x: list[torch.Tensor] = [torch.empty(0)] * n
    for i in reversed(range(n)):  # L^T x = y
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s * inv_diag[i]
    return torch.stack(x, dim=1)


def _damped_normal(J: torch.Tensor, damping: torch.Tensor) -> tuple[torch.Tensor, bool]:
    """The smaller damped normal matrix of ``J (N, m, n)``: ``J J^T + d I`` (m x m, returns True)
    when ``n >= m``, else ``J^T J + d I`` (n x n, False); both give the same damped inverse."""
    m, n = J.shape[-2:]
    A = J @ J.transpose(1, 2) if n >= m else J.transpose(1, 2) @ J
    A.diagonal(dim1=1, dim2=2).add_(damping[:, None])
    return A, n >= m


def damped_step(J: torch.Tensor, e: torch.Tensor, damping: torch.Tensor) -> torch.Tensor:
    """The Levenberg step ``dq (N, n)`` minimising ``|e + J dq|^2 + damping |dq|^2``.

    ``J (N, m, n)``, ``e (N, m)``, ``damping (N,)`` [units of ``J^2``]. Equal to
    ``-pseudo_inverse(J, damping) @ e``, without forming the inverse; solves an ``min(m, n)``-sized
    system. A residual too large for the dtype gives a non-finite step: callers reject a trial
    whose error is not lower, which a NaN never is.
    """
    A, row_form = _damped_normal(J, damping)
    Jt = J.transpose(1, 2)
    if row_form:
        return -(Jt @ spd_solve(A, e)[..., None])[..., 0]
    return -spd_solve(A, (Jt @ e[..., None])[..., 0])


def pseudo_inverse(
    J: torch.Tensor,
    damping: float | torch.Tensor,
    rcond: float | None = None,
    *,
    cholesky: bool = False,
    with_undamped: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """The damped pseudo-inverse ``P (N, n, m)`` of ``J (N, m, n)``: ``J^T (J J^T + damping I)^-1``.

    From an SVD ``J = U diag(s) V^T``: ``P = V diag(s / (s^2 + damping)) U^T``, robust at singular
    configurations whatever the dtype; with ``damping == 0`` it is the Moore-Penrose inverse,
    singular values below ``rcond * s_max`` counted as zero (default ``rcond``: 1e-10 in float64,
    1e-5 in float32). ``damping`` is a number (0 for that inverse) or an ``(N,)`` tensor of values
    > 0, applied as given. ``with_undamped`` also returns the undamped (rank-cut) inverse from the
    same SVD, as ``(P, P0)``: what a null-space projector of the same ``J`` needs.

    ``cholesky=True`` solves the smaller damped normal equations instead (as :func:`damped_step`):
    several times faster for large batches on the CPU, for callers whose ``damping`` keeps them
    definite in their dtype (not ~1e-8 in float32, which rounds away against ``|J|^2 ~ 1``).
    """
    N, m, n = J.shape
    d = damping if isinstance(damping, torch.Tensor) else torch.full((N,), float(damping), dtype=J.dtype, device=J.device)
    if cholesky:
        A, row_form = _damped_normal(J, d)
        Jt = J.transpose(1, 2)
        if row_form:
            return Jt @ spd_solve(A, torch.eye(m, dtype=J.dtype, device=J.device).expand(N, m, m))
        return spd_solve(A, Jt)
    U, s, Vh = torch.linalg.svd(J, full_matrices=False)  # (N, m, r), (N, r), (N, r, n)

    def inverse(coeff: torch.Tensor) -> torch.Tensor:
        return Vh.transpose(1, 2) @ (coeff[..., None] * U.transpose(1, 2))

    if rcond is None:
        rcond = 1e-10 if J.dtype == torch.float64 else 1e-5
    kept = s > rcond * s[:, :1]
    rank_cut = torch.where(kept, 1 / torch.where(kept, s, torch.ones_like(s)), torch.zeros_like(s))
    damped = isinstance(damping, torch.Tensor) or damping > 0
    P = inverse(s / (s * s + d[:, None]) if damped else rank_cut)
    return (P, inverse(rank_cut)) if with_undamped else P


def null_space_projector(J: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """``N = I - P J`` ``(N, n, n)``: joint motions ``N z`` that leave the task ``J (N, m, n)`` still to
    first order, for ``P (N, n, m)`` a pseudo-inverse of ``J`` (:func:`pseudo_inverse`; undamped it
    is the orthogonal projector onto the null space of ``J``)."""
    n = J.shape[-1]
    return torch.eye(n, dtype=J.dtype, device=J.device) - P @ J


def held_joints(
    q: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    motion: torch.Tensor | None = None,
    tol: torch.Tensor | float = 0.0,
) -> torch.Tensor:
    """``(..., n)`` bool: the joints of ``q (..., n)`` on a limit (within ``tol``) that are held.

    With ``motion (..., n)`` (a step or a velocity), only those it would push outwards are held (the
    solvers' active set); without it, every joint on a limit (zero sensitivity at a solution).
    Unbounded joints (``inf`` limits) are never held.
    """
    at_lo = q <= lower + tol
    at_hi = q >= upper - tol
    if motion is None:
        return at_lo | at_hi
    return (at_lo & (motion < 0)) | (at_hi & (motion > 0))


def held_step(
    J: torch.Tensor | np.ndarray,
    e: torch.Tensor | np.ndarray,
    damping: torch.Tensor | np.ndarray,
    q: torch.Tensor | np.ndarray,
    lower: torch.Tensor | np.ndarray,
    upper: torch.Tensor | np.ndarray,
    rounds: int = 1,
) -> torch.Tensor | np.ndarray:
    """:func:`damped_step` with the joints on a limit that it would push outwards held.

    A held joint's column of ``J`` is dropped and the step solved again, so the other joints take
    over its share instead of the clamped step stalling; ``rounds`` re-solves (each may hold more
    joints; the polish uses ``n`` of them for the exact active set, the batched LM one). Held joints
    get a zero step. Shapes as in :func:`damped_step`, ``q (N, n)``, limits ``(n,)``. Torch tensors,
    or float64 numpy arrays (the Pinocchio LM's few problems, where a torch call's overhead would
    cost more than the arithmetic).
    """
    host = isinstance(J, np.ndarray)
    step = damped_step64 if host else damped_step
    dq = step(J, e, damping)
    if host and isinstance(q, np.ndarray) and isinstance(lower, np.ndarray) and isinstance(upper, np.ndarray):
        # (the Pinocchio LM's every iteration: numpy's seven operations on a few joints cost ~5 us)
        held = _held_joints64(q, lower, upper, dq, 0.0)
        if not held.any():
            return dq
    else:
        held = held_joints(q, lower, upper, dq)
    for r in range(rounds):
        rows = held.any(-1)
        if not bool(rows.any()):
            break
        free = ~held[rows]
        dq[rows] = step(J[rows] * free[:, None, :], e[rows], damping[rows])
        if r + 1 == rounds:
            break
        more = held_joints(q[rows], lower, upper, dq[rows]) & free
        if not bool(more.any()):
            break
        held[rows] |= more
    return dq


_held_joints64 = njit(cache=True, nogil=True)(held_joints)
""":func:`held_joints` compiled for float64 numpy arrays (the same rule, the same booleans)."""


def damped_step64(J: np.ndarray, e: np.ndarray, damping: np.ndarray) -> np.ndarray:
    """:func:`damped_step` in float64 numpy: the same smaller normal system, by LAPACK's Cholesky
    (``dposv``) one problem at a time for a few problems (a batched numpy solve costs ~8 us of
    overhead even for one), by a batched solve for many. A matrix that is not definite gives NaN."""
    N, m, n = J.shape
    Jt = J.transpose(0, 2, 1)
    row_form = n >= m
    A = J @ Jt if row_form else Jt @ J
    k = A.shape[-1]
    A.reshape(N, k * k)[:, :: k + 1] += damping[:, None]
    b = e if row_form else (Jt @ e[..., None])[..., 0]
    if N <= _POSV_LOOP_MAX:
        x = np.empty((N, k))
        for i in range(N):
            _, x[i], info = _dposv(A[i], b[i])
            if info:
                x[i] = np.nan
    else:
        x = np.linalg.solve(A, b[..., None])[..., 0]
    return -(Jt @ x[..., None])[..., 0] if row_form else -x


_POSV_LOOP_MAX = 32
