"""Secondary task: lower the user costs at pose solutions without leaving them (Gauss-Newton path).

At a configuration that meets the pose tolerances, each iteration takes the prioritised
Gauss-Newton step

    dq = -P e + N z,   P = J^T (J J^T + d I)^-1,   N = I - P J,
    z  = argmin |r + C (-P e + N z)|^2 + mu |z|^2

with ``e, J`` the weighted pose residual and its Jacobian (as in ``lm.pose_residual``) and ``r, C``
the stacked cost residuals and their Jacobian: the first part keeps the pose exact, the second
moves in the pose task's null space (the self-motion of a redundant arm) to lower the costs. A
step is kept only if the pose still meets the tolerances and the cost fell (``mu`` shrinks /3),
otherwise ``mu`` grows x4 and the step is retried the next iteration: the pose never degrades,
the cost never rises. A 6-DoF arm has no null space at a regular pose, so there the costs only
choose among the seeds' solutions (``solve`` ranks solved seeds by cost).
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
    w = [cfg.pos_weight] * 3 + ([] if pos_only else [cfg.rot_weight] * 3)
    weights = torch.tensor(w, dtype=dtype, device=device)
    ptol, rtol = cfg.pos_tol * _CONVERGE_MARGIN, cfg.rot_tol * _CONVERGE_MARGIN
    lo, hi = robot.lower, robot.upper
    tgt = torch.arange(q.shape[0], device=device) // S
    R_des, p_des = poses[tgt, :3, :3], poses[tgt, :3, 3]
    min_damping = 1e-6 if dtype == torch.float32 else 1e-10

    def evaluate(qx, R, p):
        e, J, pe, re = pose_residual(robot, qx, R, p, weights, pos_only)
        ok = pe <= ptol
        if not pos_only:
            ok &= re <= rtol
        r, C = stacked_residuals(cfg.costs, robot, qx)
        return e, J, ok, r, C, (r * r).sum(-1)

    e, J, ok, r, C, cost = evaluate(q, R_des, p_des)
    idx = torch.nonzero(ok)[:, 0]  # the problems worked on: solved ones
    q_out = q.clone()
    qa, R, p = q[idx], R_des[idx], p_des[idx]
    e, J, r, C, cost = e[idx], J[idx], r[idx], C[idx], cost[idx]
    mu = torch.full((len(idx),), _INIT_MU, dtype=dtype, device=device)
    eye = torch.eye(n, dtype=dtype, device=device)
    for _ in range(iters):
        if idx.numel() == 0:
            break
        d = torch.full((len(idx),), min_damping, dtype=dtype, device=device)
        dq_pose = damped_step(J, e, d)  # -P e
        A = J @ J.transpose(1, 2)
        A.diagonal(dim1=1, dim2=2).add_(d[:, None])
        # P J = J^T (J J^T + d)^-1 J, column by column through the same small SPD solves.
        PJ = J.transpose(1, 2) @ torch.stack([spd_solve(A, J[:, :, j]) for j in range(n)], dim=-1)
        N = eye - PJ  # (M, n, n) projector onto the pose task's null space
        CN = C @ N
        z = damped_step(CN, r + (C @ dq_pose[..., None])[..., 0], mu)
        dq = dq_pose + (N @ z[..., None])[..., 0]
        big = dq.abs().amax(-1, keepdim=True)
        dq = dq * (cfg.max_step / big.clamp_min(cfg.max_step))
        q_t = torch.minimum(torch.maximum(qa + dq, lo), hi)
        e_t, J_t, ok_t, r_t, C_t, cost_t = evaluate(q_t, R, p)
        accept = ok_t & (cost_t < cost)
        mu = torch.where(accept, mu / 3, mu * 4)
        a1 = accept[:, None]
        qa = torch.where(a1, q_t, qa)
        e = torch.where(a1, e_t, e)
        J = torch.where(accept[:, None, None], J_t, J)
        r = torch.where(a1, r_t, r)
        C = torch.where(accept[:, None, None], C_t, C)
        cost = torch.where(accept, cost_t, cost)
        keep = mu <= _MAX_MU  # a problem no step improves is done
        if not bool(keep.all()):
            q_out[idx[~keep]] = qa[~keep]
            idx, qa, R, p, e, J, r, C, cost, mu = (
                idx[keep], qa[keep], R[keep], p[keep], e[keep], J[keep], r[keep], C[keep], cost[keep], mu[keep]
            )
    q_out[idx] = qa
    return q_out
