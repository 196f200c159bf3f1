"""Secondary task: lower the user costs at pose solutions without leaving them (Gauss-Newton path).

At a configuration that meets the pose tolerances, each iteration takes the prioritised
Gauss-Newton step

    dq = -P e + N z,   P = J^T (J J^T + d I)^-1,   N = I - P J,
    z  = argmin |r + C (-P e + N z)|^2 + mu |z|^2

with ``e, J`` the weighted pose residual and its Jacobian (as in ``lm.pose_residual``) and ``r, C``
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
from .config import SolveConfig
from .costs import stacked_residuals
from .lm import _CONVERGE_MARGIN, damped_step, pose_residual, spd_solve

__all__ = ["lower_costs_in_null_space"]

_INIT_MU = 1e-3
_MAX_MU = 1e6
_BAND_POS = 1e-3  # [m] the pose may drift this far during the cost steps (each step's -P e pulls it
_BAND_ROT = 1e-2  # [rad] back; the restoring steps at the end and the float64 polish remove it)
_RESTORE_ITERS = 5


def lower_costs_in_null_space(
    robot: Robot, poses: torch.Tensor, q: torch.Tensor, config: SolveConfig, iters: int
) -> torch.Tensor:
    """``(B, S, dof)`` the seeds' solutions ``q`` moved to lower ``config.costs``, poses kept.

    ``poses (B, 4, 4)`` in the base frame; only problems that meet half the pose tolerances (the
    solver's convergence test) are moved, the others are returned as they are.
    """
    B, S, n = q.shape
    with torch.no_grad():
        out = _descend(robot, poses, q.reshape(B * S, n), config, iters, S)
    return out.reshape(B, S, n)


def _descend(robot, poses, q, cfg: SolveConfig, iters: int, S: int) -> torch.Tensor:
    dtype, device = robot.dtype, robot.device
    n = q.shape[1]
    pos_only = cfg.position_only
    weights = cfg.residual_weights(dtype, device)
    ptol, rtol = cfg.pos_tol * _CONVERGE_MARGIN, cfg.rot_tol * _CONVERGE_MARGIN
    band_p, band_r = max(_BAND_POS, ptol), max(_BAND_ROT, rtol)
    lo, hi = robot.lower, robot.upper
    tgt = torch.arange(q.shape[0], device=device) // S
    min_damping = 1e-6 if dtype == torch.float32 else 1e-10

    def within(pe, re, tp, tr):
        return pe <= tp if pos_only else (pe <= tp) & (re <= tr)

    def evaluate(qx, R, p):
        e, J, pe, re = pose_residual(robot, qx, R, p, weights, pos_only)
        r, C = stacked_residuals(cfg.costs, robot, qx)
        return e, J, pe, re, r, C, (r * r).sum(-1)

    _, _, pe, re, _, _, _ = evaluate(q, poses[tgt, :3, :3], poses[tgt, :3, 3])
    idx = torch.nonzero(within(pe, re, ptol, rtol))[:, 0]  # the problems worked on: solved ones
    qa = q[idx]
    R, p = poses[tgt[idx], :3, :3], poses[tgt[idx], :3, 3]
    e, J, pe, re, r, C, cost = evaluate(qa, R, p)
    mu = torch.full((len(idx),), _INIT_MU, dtype=dtype, device=device)
    d = torch.full((len(idx),), min_damping, dtype=dtype, device=device)
    eye = torch.eye(n, dtype=dtype, device=device)
    for _ in range(iters if len(idx) else 0):
        dq_pose = damped_step(J, e, d)  # -P e
        A = J @ J.transpose(1, 2)
        A.diagonal(dim1=1, dim2=2).add_(d[:, None])
        # P J = J^T (J J^T + d)^-1 J, column by column through the same small SPD solves.
        PJ = J.transpose(1, 2) @ torch.stack([spd_solve(A, J[:, :, j]) for j in range(n)], dim=-1)
        N = eye - PJ  # (M, n, n) projector onto the pose task's null space
        z = damped_step(C @ N, r + (C @ dq_pose[..., None])[..., 0], mu)
        dq = dq_pose + (N @ z[..., None])[..., 0]
        q_t, accept, e, J, pe, re, r, C, cost = _trial(qa, dq, cfg, lo, hi, evaluate, R, p, (e, J, pe, re, r, C, cost),
                                                      lambda t: within(t[2], t[3], band_p, band_r) & (t[6] < cost))
        mu = torch.where(accept, mu / 3, (mu * 4).clamp_max(_MAX_MU))
        qa = q_t
    # Back onto the pose exactly (Gauss-Newton, minimum-norm steps that barely move the costs).
    for _ in range(_RESTORE_ITERS if len(idx) else 0):
        ee = (e * e).sum(-1)
        qa, _, e, J, pe, re, r, C, cost = _trial(qa, damped_step(J, e, d), cfg, lo, hi, evaluate, R, p,
                                                (e, J, pe, re, r, C, cost), lambda t: (t[0] * t[0]).sum(-1) < ee)
    q_out = q.clone()
    done = within(pe, re, ptol, rtol)  # a problem that did not get back keeps its LM solution
    q_out[idx[done]] = qa[done]
    return q_out


def _trial(q, dq, cfg, lo, hi, evaluate, R, p, current, accept_fn):
    """Try ``q + dq`` (capped at ``max_step``, clamped into the limits); keep it where ``accept_fn``
    of the new evaluation is True. Returns the kept ``q``, the mask, and the kept evaluation."""
    big = dq.abs().amax(-1, keepdim=True)
    dq = dq * (cfg.max_step / big.clamp_min(cfg.max_step))
    q_t = torch.minimum(torch.maximum(q + dq, lo), hi)
    trial = evaluate(q_t, R, p)
    accept = accept_fn(trial)
    out = [torch.where(accept.reshape(-1, *[1] * (t.ndim - 1)), t, c) for t, c in zip(trial, current)]
    return (torch.where(accept[:, None], q_t, q), accept, *out)
