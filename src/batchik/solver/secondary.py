"""Secondary task: lower the user costs at pose solutions without leaving them (Gauss-Newton path).

At a configuration that meets the pose tolerances, each iteration takes the prioritised
Gauss-Newton step

    dq = -P e + N z,   P = J^T (J J^T + d I)^-1,   N = I - P J,
    z  = argmin |r + C (-P e + N z)|^2 + mu |z|^2

with ``e, J`` the frame task's residual and Jacobian (``batchik.tasks``, as the LM uses them) and ``r, C``
the stacked cost residuals and their Jacobian: the first part keeps the pose exact, the second
moves in the pose task's null space (the self-motion of a redundant arm) to lower the costs. A
step is kept only if the cost fell and the pose stayed within a band (1 mm, 0.01 rad: a null-space
step of 0.05 rad leaves second-order pose errors of that size, the tolerances would let it move
by ~1e-3 rad only); kept, ``mu`` shrinks /3, else it grows x4. A few minimum-norm Gauss-Newton
steps then bring the pose back within the tolerances (a problem that does not make it keeps its
LM solution), and the float64 polish finishes it. A 6-DoF arm has no null space at a regular
pose, so there the costs only choose among the seeds' solutions (``solve`` ranks solved seeds by
cost).
"""

from __future__ import annotations

import torch

from ..robots import Robot
from ..tasks import FrameTask, damped_step, evaluate_frame_task, null_space_projector, pseudo_inverse, stacked_residuals
from .config import SolveConfig
from .step import capped_trial, converge_tolerances, damping_floor, damping_update, within

__all__ = ["lower_costs_in_null_space"]

_INIT_MU = 1e-3
_MAX_MU = 1e6
_BAND_POS = 1e-3  # [m] the pose may drift this far during the cost steps (each step's -P e pulls it
_BAND_ROT = 1e-2  # [rad] back; the restoring steps at the end and the float64 polish remove it)
_RESTORE_ITERS = 5


def lower_costs_in_null_space(
    robot: Robot, task: FrameTask, q: torch.Tensor, config: SolveConfig, iters: int
) -> torch.Tensor:
    """``(B, S, dof)`` the seeds' solutions ``q`` moved to lower ``config.costs``, the frame task kept.

    ``task`` holds the B targets; only problems that meet half the tolerances (the solver's
    convergence test) are moved, the others are returned as they are.
    """
    B, S, n = q.shape
    with torch.no_grad():
        out = _descend(robot, task, q.reshape(B * S, n), config, iters, S)
    return out.reshape(B, S, n)


def _descend(robot, task: FrameTask, q, cfg: SolveConfig, iters: int, S: int) -> torch.Tensor:
    dtype, device = robot.dtype, robot.device
    judge_rot = task.judges_rotation
    ptol, rtol = converge_tolerances(cfg)
    band_p, band_r = max(_BAND_POS, ptol), max(_BAND_ROT, rtol)
    lo, hi = robot.lower, robot.upper
    tgt = torch.arange(q.shape[0], device=device) // S
    min_damping = damping_floor(dtype)

    def evaluate(qx, rows):
        e, J, pe, re = evaluate_frame_task(robot, rows, qx)
        r, C = stacked_residuals(cfg.costs, robot, qx)
        return e, J, pe, re, r, C, (r * r).sum(-1)

    _, _, pe, re, _, _, _ = evaluate(q, task.take(tgt))
    idx = torch.nonzero(within(pe, re, ptol, rtol, judge_rot))[:, 0]  # the problems worked on: solved ones
    qa = q[idx]
    rows = task.take(tgt[idx])
    e, J, pe, re, r, C, cost = evaluate(qa, rows)
    mu = torch.full((len(idx),), _INIT_MU, dtype=dtype, device=device)
    d = torch.full((len(idx),), min_damping, dtype=dtype, device=device)
    for _ in range(iters if len(idx) else 0):
        P = pseudo_inverse(J, d, cholesky=True)  # many problems, damping definite in the dtype
        dq_pose = -(P @ e[..., None])[..., 0]
        N = null_space_projector(J, P)  # (M, n, n) the frame task's null space
        z = damped_step(C @ N, r + (C @ dq_pose[..., None])[..., 0], mu)
        dq = dq_pose + (N @ z[..., None])[..., 0]
        q_t, accept, e, J, pe, re, r, C, cost = _trial(
            qa, dq, cfg, lo, hi, evaluate, rows, (e, J, pe, re, r, C, cost),
            lambda t: within(t[2], t[3], band_p, band_r, judge_rot) & (t[6] < cost))
        mu = damping_update(mu, accept, cap=_MAX_MU)  # (no floor: mu damps the cost step, not the pose's)
        qa = q_t
    # Back onto the pose exactly (Gauss-Newton, minimum-norm steps that barely move the costs).
    for _ in range(_RESTORE_ITERS if len(idx) else 0):
        ee = (e * e).sum(-1)
        qa, _, e, J, pe, re, r, C, cost = _trial(qa, damped_step(J, e, d), cfg, lo, hi, evaluate, rows,
                                                (e, J, pe, re, r, C, cost), lambda t: (t[0] * t[0]).sum(-1) < ee)
    q_out = q.clone()
    done = within(pe, re, ptol, rtol, judge_rot)  # a problem that did not get back keeps its LM solution
    q_out[idx[done]] = qa[done]
    return q_out


def _trial(q, dq, cfg, lo, hi, evaluate, rows, current, accept_fn):
    """Try ``q + dq`` (capped at ``max_step``, clamped into the limits: the LM's trial,
    :func:`~batchik.solver.step.capped_trial`); keep it where ``accept_fn`` of the new evaluation is
    True. Returns the kept ``q``, the mask, and the kept evaluation."""
    q_t = capped_trial(q, dq, cfg.max_step, lo, hi)
    trial = evaluate(q_t, rows)
    accept = accept_fn(trial)
    out = [torch.where(accept.reshape(-1, *[1] * (t.ndim - 1)), t, c) for t, c in zip(trial, current)]
    return (torch.where(accept[:, None], q_t, q), accept, *out)
