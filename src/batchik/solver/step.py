"""One Levenberg-Marquardt step and one convergence test, written once for every engine.

The engines iterate differently (the batched torch LM over every problem at once, ``solve.lm``; the
per-target Pinocchio LM in numpy, ``solve.pinocchio_lm``; the compiled kernel, ``solve.compiled``;
the null-space cost steps, ``solve.secondary``; the autograd solver's hand-off, ``solve.autograd``),
but their rules are these:

- converged: ``pos_err <= pos_tol x CONVERGE_MARGIN`` and, where the task judges the rotation,
  ``rot_err <= rot_tol x CONVERGE_MARGIN`` (:func:`converge_tolerances`, :func:`within`). The errors
  are the task's own (a full pose, a position, a free axis, a box, the worst of several frames), so
  the one test serves every target kind, as ``FrameTask.score(...) <= 1`` does (the same verdict:
  IEEE division is correctly rounded and monotone, so ``x / t <= 1`` exactly when ``x <= t``).
- the trial: the damped step with the joints on a limit that it pushes outwards held
  (:func:`batchik.tasks.held_step`), damping ``lambda |e|^2 + floor``, the step scaled so that no
  joint moves more than ``max_step``, then clipped into the limits (:func:`capped_trial`).
- the verdict: a trial is accepted only if it lowers ``|e|^2``; accepted, ``lambda`` shrinks /3
  (not below ``floor``), rejected it grows x4 (:func:`damping_update`); an accepted trial that lowers
  ``|e|^2`` by more than ``PROGRESS`` of it resets the stall count, anything else adds one
  (:func:`trial_verdict`).
- stalled: ``STALL_PATIENCE`` iterations without progress, ``lambda > max_damping`` or a non-finite
  ``|e|^2`` (:func:`stalled`); and a converged float64 problem's polish is over at ``|e|^2 <=
  POLISHED_COST``, its iterations spent or a step rejected (:func:`polish_done`).

Each rule comes as a torch function (batched tensors), its numpy twin (suffix ``64``: float64 arrays
of problems) and, where an engine iterates one problem on scalars, a scalar twin (suffix
``_scalar``, plain Python floats) whose numba-compiled form (suffix ``_jit``, inlined) the compiled
kernel calls: the same definition for the Python per-seed loop and the kernel. tests/test_step.py holds
the twins equal.

The kernels of ``solve.compiled`` inline the compiled twins when they are compiled, and numba's cache
checks the caller's file only: after changing a rule here, touch ``solver/compiled.py`` (or clear its
cache) so that the kernels take the change.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

from ..tasks import held_step
from ..tasks.linalg import held_joints
from .config import CONVERGE_MARGIN

__all__ = [
    "STALL_PATIENCE", "MIN_ITERS_FOR_RESTART", "PROGRESS", "MIN_DAMPING", "MIN_DAMPING32", "POLISHED_COST",
    "damping_floor", "converge_tolerances", "within", "within_jit", "converged",
    "capped_trial", "capped_trial64", "lm_trial", "lm_trial64", "cap_step_jit", "clip_trial_jit", "held_joint_jit",
    "hold_pushed_joints_jit",
    "damping_update", "damping_update64", "trial_verdict", "trial_verdict64", "trial_verdict_scalar",
    "next_damping_scalar", "next_patience_scalar", "next_damping_jit", "next_patience_jit",
    "stalled", "stalled64", "stalled_scalar", "stalled_jit", "polish_done", "polish_done_jit",
    "cholesky_solve_jit", "damped_solve_jit",
]

STALL_PATIENCE = 5
"""Iterations without ``PROGRESS`` before a problem counts as stalled (and may restart)."""
MIN_ITERS_FOR_RESTART = 10
"""Iterations a restart needs left to be worth it: with fewer, a stalled problem stops instead."""
PROGRESS = 1e-3
"""Relative fall of ``|e|^2`` that an accepted trial must make to count as progress."""
MIN_DAMPING = 1e-10
"""Float64's floor of the LM damping: the ``d_min`` of ``lambda |e|^2 + d_min`` and the least
``lambda`` (the float64 engines all use it)."""
MIN_DAMPING32 = 1e-6
"""Float32's floor: ``1e-10`` rounds away against ``|J|^2 ~ 1`` there."""
POLISHED_COST = 1e-26
"""``|e|^2`` at which a float64 polish stops: ``|e| <= 1e-13``, near float64's floor (gradcheck
differences it)."""


def damping_floor(dtype: torch.dtype) -> float:
    """The damping floor of a torch LM in ``dtype``: ``MIN_DAMPING32`` in float32, else ``MIN_DAMPING``."""
    return MIN_DAMPING32 if dtype == torch.float32 else MIN_DAMPING


# ----- converged ----------------------------------------------------------------------------------


def converge_tolerances(cfg) -> tuple[float, float]:
    """``(pos_tol, rot_tol)`` [m], [rad] at which a solver stops: the config's tolerances times
    ``CONVERGE_MARGIN`` (room for rounding and the polish; the one place the margin is applied)."""
    return cfg.pos_tol * CONVERGE_MARGIN, cfg.rot_tol * CONVERGE_MARGIN


def within(pos_err, rot_err, pos_tol: float, rot_tol: float, judges_rotation: bool):
    """``pos_err <= pos_tol`` and, if ``judges_rotation``, ``rot_err <= rot_tol``: torch tensors, numpy
    arrays or floats alike (``&``, not ``and``), and compiled as :data:`within_jit` for the kernel."""
    ok = pos_err <= pos_tol
    if judges_rotation:
        ok = ok & (rot_err <= rot_tol)
    return ok


def converged(task, pos_err, rot_err, cfg):
    """Whether a problem of ``task`` (a ``FrameTask`` or ``FramesTask``: its ``judges_rotation``) with
    these errors has converged under ``cfg`` (:func:`converge_tolerances`, :func:`within`)."""
    return within(pos_err, rot_err, *converge_tolerances(cfg), task.judges_rotation)


# ----- the trial ----------------------------------------------------------------------------------


def capped_trial(q: torch.Tensor, dq: torch.Tensor, max_step: float, lower: torch.Tensor,
                 upper: torch.Tensor) -> torch.Tensor:
    """``(N, n)`` the trial ``q + dq`` with ``dq (N, n)`` scaled so that no joint moves more than
    ``max_step`` [rad or m] (its direction kept), clipped into ``[lower, upper]``. (torch computes
    ``max_step / big`` as ``max_step * (1 / big)``: where the cap bites, the numpy twin's scale can be
    an ulp away.)"""
    big = dq.abs().amax(-1, keepdim=True)
    dq = dq * (max_step / big.clamp_min(max_step))
    return torch.minimum(torch.maximum(q + dq, lower), upper)


def capped_trial64(q: np.ndarray, dq: np.ndarray, max_step: float, lower: np.ndarray,
                   upper: np.ndarray) -> np.ndarray:
    """:func:`capped_trial` in float64 numpy: ``q``, ``dq`` ``(N, n)``, or ``(n,)`` for one problem
    (scalar arithmetic for its cap: the per-seed loop's iterations cost microseconds). A non-finite
    step gives a non-finite trial either way (all of it batched, its non-finite joints alone for
    one problem), which the trial's verdict rejects."""
    if dq.ndim == 1:
        big = np.abs(dq).max()
        if big > max_step:
            dq = dq * (max_step / big)
    else:
        big = np.abs(dq).max(-1, keepdims=True)
        dq = dq * (max_step / np.maximum(big, max_step))
    return np.clip(q + dq, lower, upper)


def lm_trial(J: torch.Tensor, e: torch.Tensor, lam: torch.Tensor, cost: torch.Tensor, q: torch.Tensor,
             lower: torch.Tensor, upper: torch.Tensor, max_step: float, floor: float) -> torch.Tensor:
    """``(N, n)`` one LM iteration's trial configuration: the held damped step of ``J (N, m, n)``,
    ``e (N, m)`` with damping ``lam |e|^2 + floor`` (``lam``, ``cost = |e|^2`` ``(N,)``; it vanishes
    with the error, so the last steps are Gauss-Newton's), capped and clipped (:func:`capped_trial`)."""
    # Joints on a limit that the step would push out are held (their columns dropped), so the
    # others still move instead of the projected step stalling.
    dq = held_step(J, e, lam * cost + floor, q, lower, upper)
    return capped_trial(q, dq, max_step, lower, upper)


def lm_trial64(J: np.ndarray, e: np.ndarray, lam, cost, q: np.ndarray, lower: np.ndarray, upper: np.ndarray,
               max_step: float, floor: float = MIN_DAMPING) -> np.ndarray:
    """:func:`lm_trial` in float64 numpy: arrays of ``N`` problems, or one problem's ``J (m, n)``,
    ``e (m,)``, ``q (n,)`` with ``lam`` and ``cost`` floats."""
    if q.ndim == 1:
        dq = held_step(J[None], e[None], np.array([lam * cost + floor]), q[None], lower, upper)[0]
    else:
        dq = held_step(J, e, lam * cost + floor, q, lower, upper)
    return capped_trial64(q, dq, max_step, lower, upper)


held_joint_jit = njit(cache=True, inline="always")(held_joints)
""":func:`batchik.tasks.linalg.held_joints` compiled, for one joint's scalars ``(q, lower, upper,
motion)``: the held-joint rule of :func:`batchik.tasks.held_step`, which the kernel's step uses."""


@njit(cache=True, inline="always")
def hold_pushed_joints_jit(q, lo, hi, dq, free):
    """The held-joint round's test on one problem's step ``dq (n,)`` from ``q (n,)``: every joint that
    :data:`held_joint_jit` holds (on a limit, the step pushing outwards) marked not ``free``; True
    when one was (the step is then solved again without them). The compiled steps' one copy of it."""
    held = False
    for j in range(q.shape[0]):
        if held_joint_jit(q[j], lo[j], hi[j], dq[j]):
            free[j] = False
            held = True
    return held


@njit(cache=True, inline="always")
def cap_step_jit(dq, max_step):
    """The cap of :func:`capped_trial` on one problem's ``dq (n,)``, in place: returns ``max |dq|``
    before the cap, NaN for a step that is not finite (left as it is: the kernel rejects it unseen)."""
    big = 0.0
    for j in range(dq.shape[0]):
        a = abs(dq[j])
        if a > big or a != a:
            big = a
    if big > max_step:
        f = max_step / big
        for j in range(dq.shape[0]):
            dq[j] *= f
    return big


@njit(cache=True, inline="always")
def clip_trial_jit(q, dq, lower, upper, out):
    """``out = clip(q + dq, lower, upper)`` for one problem's ``(n,)`` arrays (a finite ``dq``)."""
    for j in range(q.shape[0]):
        out[j] = min(max(q[j] + dq[j], lower[j]), upper[j])


# ----- the verdict --------------------------------------------------------------------------------


def damping_update(lam: torch.Tensor, accept: torch.Tensor, floor: float | None = None,
                   cap: float | None = None) -> torch.Tensor:
    """``(N,)`` the next damping factor: ``lam / 3`` where ``accept`` (not below ``floor``), ``lam x 4``
    elsewhere (not above ``cap``; the LMs stop a problem past ``max_damping`` instead)."""
    shrunk = lam / 3
    if floor is not None:
        shrunk = shrunk.clamp_min(floor)
    grown = lam * 4
    if cap is not None:
        grown = grown.clamp_max(cap)
    return torch.where(accept, shrunk, grown)


def damping_update64(lam: np.ndarray, accept: np.ndarray, floor: float = MIN_DAMPING) -> np.ndarray:
    """:func:`damping_update` in numpy (with a floor, no cap: the float64 LMs')."""
    return np.where(accept, np.maximum(lam / 3, floor), lam * 4)


def trial_verdict(cost: torch.Tensor, cost_t: torch.Tensor, lam: torch.Tensor, patience: torch.Tensor,
                  floor: float):
    """``(accept, lam, patience)`` ``(N,)`` after trials of ``|e|^2 = cost_t`` from ``cost``: accepted
    where it is lower (NaN never is), the damping updated (:func:`damping_update`), the stall count
    reset where the trial made ``PROGRESS``, else one more."""
    accept = cost_t < cost
    progress = accept & (cost - cost_t > PROGRESS * cost)
    patience = torch.where(progress, torch.zeros_like(patience), patience + 1)
    return accept, damping_update(lam, accept, floor), patience


def trial_verdict64(cost: np.ndarray, cost_t: np.ndarray, lam: np.ndarray, patience: np.ndarray,
                    floor: float = MIN_DAMPING):
    """:func:`trial_verdict` in numpy."""
    accept = cost_t < cost
    patience = np.where(accept & (cost - cost_t > PROGRESS * cost), 0, patience + 1)
    return accept, damping_update64(lam, accept, floor), patience


def trial_verdict_scalar(cost: float, cost_t: float, lam: float, patience: int, floor: float = MIN_DAMPING):
    """:func:`trial_verdict` of one problem's floats (the per-seed loop), from
    :func:`next_damping_scalar` and :func:`next_patience_scalar`."""
    accepted = cost_t < cost
    return accepted, next_damping_scalar(lam, accepted, floor), next_patience_scalar(cost, cost_t, patience)


def next_damping_scalar(lam: float, accepted: bool, floor: float = MIN_DAMPING) -> float:
    """:func:`damping_update` of one problem's float (:data:`next_damping_jit` for the kernel)."""
    return max(lam / 3, floor) if accepted else lam * 4


def next_patience_scalar(cost: float, cost_t: float, patience: int) -> int:
    """The stall count after one problem's trial: 0 if it was accepted with ``PROGRESS``, else one
    more (:data:`next_patience_jit` for the kernel)."""
    return 0 if cost_t < cost and cost - cost_t > PROGRESS * cost else patience + 1


def stalled(patience: torch.Tensor, lam: torch.Tensor, cost: torch.Tensor, max_damping: float) -> torch.Tensor:
    """``(N,)`` bool: ``STALL_PATIENCE`` iterations without progress, ``lam > max_damping`` or a
    non-finite ``|e|^2 = cost`` (the engines add their attempt and budget limits)."""
    return (patience >= STALL_PATIENCE) | (lam > max_damping) | ~torch.isfinite(cost)


def stalled64(patience: np.ndarray, lam: np.ndarray, cost: np.ndarray, max_damping: float) -> np.ndarray:
    """:func:`stalled` in numpy."""
    return (patience >= STALL_PATIENCE) | (lam > max_damping) | ~np.isfinite(cost)


def stalled_scalar(patience: int, lam: float, cost: float, max_damping: float) -> bool:
    """:func:`stalled` of one problem's floats (:data:`stalled_jit` compiled for the kernel)."""
    return patience >= STALL_PATIENCE or lam > max_damping or not math.isfinite(cost)


def polish_done(cost, polished, accepted, polish_iters: int):
    """Whether a converged float64 problem's polish is over at its ``polished``-th evaluation since it
    converged: ``|e|^2 = cost <= POLISHED_COST``, its ``polish_iters`` spent, or its last step
    rejected (floats or numpy arrays alike; :data:`polish_done_jit` for the kernel)."""
    rejected = accepted == False  # noqa: E712  (elementwise for arrays; np.logical_not costs a one-target solve 1 us)
    return (cost <= POLISHED_COST) | (polished >= polish_iters) | ((polished > 0) & rejected)


within_jit = njit(cache=True, inline="always")(within)
# (Two one-value functions, not trial_verdict_scalar: a call returning a tuple costs the kernel's
# iteration ~20%, inlined or not, where these cost nothing measurable.)
next_damping_jit = njit(cache=True, inline="always")(next_damping_scalar)
next_patience_jit = njit(cache=True, inline="always")(next_patience_scalar)
stalled_jit = njit(cache=True, inline="always")(stalled_scalar)
polish_done_jit = njit(cache=True, inline="always")(polish_done)


# ----- the damped solve of the compiled kernels (the serial chain's, the tree's, the collision pass') -----
@njit(cache=True, nogil=True)
def cholesky_solve_jit(A, x, k):
    """``x <- A^-1 x`` for the symmetric positive definite ``A[:k, :k]`` (its lower triangle read),
    in place: ``A`` becomes its Cholesky factor ``L`` (``L[j, j]`` kept as its inverse)."""
    for j in range(k):  # A = L L^T in place (lower triangle)
        s = A[j, j]
        for c in range(j):
            s -= A[j, c] * A[j, c]
        inv = 1.0 / math.sqrt(max(s, 2.2250738585072014e-308))
        A[j, j] = inv
        for i in range(j + 1, k):
            s = A[i, j]
            for c in range(j):
                s -= A[i, c] * A[j, c]
            A[i, j] = s * inv
    for i in range(k):  # L y = b
        s = x[i]
        for c in range(i):
            s -= A[i, c] * x[c]
        x[i] = s * A[i, i]
    for i in range(k - 1, -1, -1):  # L^T x = y
        s = x[i]
        for c in range(i + 1, k):
            s -= A[c, i] * x[c]
        x[i] = s * A[i, i]


@njit(cache=True, nogil=True)
def damped_solve_jit(Je, e, m, d, free, dq, A, x):
    """``dq (n,)`` minimising ``|e + Je dq|^2 + d |dq|^2`` over the joints ``free`` (the others 0):
    the smaller normal system, ``Je Je^T + d I`` (m x m) when ``n >= m`` else ``Je^T Je + d I``,
    by Cholesky (a pivot that is not positive clamped to the smallest normal number, as
    :func:`batchik.tasks.linalg.spd_solve`)."""
    n = Je.shape[1]
    row_form = n >= m
    k = m if row_form else n
    if row_form:
        for i in range(m):
            for c in range(i + 1):
                s = 0.0
                for j in range(n):
                    if free[j]:
                        s += Je[i, j] * Je[c, j]
                A[i, c] = s
            A[i, i] += d
            x[i] = e[i]
    else:
        for i in range(n):
            for c in range(i + 1):
                s = 0.0
                if free[i] and free[c]:
                    for r in range(m):
                        s += Je[r, i] * Je[r, c]
                A[i, c] = s
            A[i, i] += d
            s = 0.0
            if free[i]:
                for r in range(m):
                    s += Je[r, i] * e[r]
            x[i] = s
    cholesky_solve_jit(A, x, k)
    if row_form:
        for j in range(n):
            s = 0.0
            if free[j]:
                for i in range(m):
                    s += Je[i, j] * x[i]
            dq[j] = -s
    else:
        for j in range(n):
            dq[j] = -x[j]
