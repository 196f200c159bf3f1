"""Batched Levenberg-Marquardt on the SE(3) log error, for B targets x S seeds at once.

For one problem (a target ``oMdes`` and a configuration ``q``) the residual is

    e(q) = W log6(oMdes^-1 oMf(q))          (6,)  [v; w], W = diag(pos_weight I3, rot_weight I3)
    J(q) = W Jlog6(oMdes^-1 oMf) J_local(q) (6, dof)

which is the exact derivative of ``e`` (``log6(dMf exp(J_local dq)) ~ e + Jlog6 J_local dq``);
with ``rot_weight == 0`` it is the base-frame position error ``p - p_des`` with the linear rows of
the LOCAL_WORLD_ALIGNED Jacobian. A step solves ``min |e + J dq|^2 + d |dq|^2`` with the damping
``d = lambda |e|^2 + d_min`` (it vanishes with the error, so the last steps are Gauss-Newton's),
through the smaller of the two equal forms ``-J^T (J J^T + d I)^-1 e`` / ``-(J^T J + d I)^-1 J^T e``.
Joints on a limit that the step would push outwards are held (their columns dropped), the step is
capped at ``max_step`` per joint and projected into the limits. A trial is accepted only if it
lowers ``|e|^2``: accepted, lambda shrinks (/3); rejected, it grows (x4), per problem.

A problem stops when it meets the tolerances, when it stalls (no 0.1% progress for several
iterations, lambda past ``max_damping``, or ``attempt_iters`` spent), or when the budget ends. A
stalled problem of an unsolved target is re-seeded (``restarts``): each target keeps S problems
going, drawing as many seeds as it needs. With ``stop_when_solved`` a target's problems all stop
once one has converged, so solved targets cost nothing more; active problems are compacted every
iteration. Once few problems are left (the hard tail), an iteration costs mostly its fixed
overhead, so each unsolved target gets extra problems in spare slots; at the end a spare result
that beats one of its target's S slots takes that slot's place. Each slot records whether its best
configuration descends from its own seed or from a random draw (``LMOutput.from_seed``: the seed
gradients of ``solve(..., differentiable=True)`` need it).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..kinematics import fk_and_jacobian
from ..lie import rotation_angle, se3_log_blocks
from ..robots import Robot
from .config import SolveConfig
from .seeding import random_seeds

__all__ = ["LMOutput", "lm_solve", "pose_residual", "damped_step", "spd_solve", "restart_seeds"]

_STALL_PATIENCE = 5  # iterations without 0.1% progress before a problem counts as stalled
_MIN_ITERS_FOR_RESTART = 10  # a restart needs this many iterations left to be worth it
_CONVERGE_MARGIN = 0.5  # the solver stops at this fraction of the tolerances, leaving room to rounding
_TAIL_WIDTH = 1024  # spare problems for the last unsolved targets (added when fewer than half are active)
_TAIL_EXTRA = 8  # extra problems per unsolved target at a time
_TAIL_START = 10  # not before this iteration: most targets are solved by then


@dataclass(frozen=True, eq=False)
class LMOutput:
    """Per-seed outcome of :func:`lm_solve`.

    Attributes:
        q: ``(B, S, dof)`` best configuration each seed reached (over its restarts).
        pos_err: ``(B, S)`` [m] and ``rot_err``: ``(B, S)`` [rad] at ``q``, in the working dtype.
        converged: ``(B, S)`` bool, tolerances met in the working dtype.
        iterations: ``(B,)`` int64, iterations during which the target had an active seed.
        from_seed: ``(B, S)`` bool, True where ``q`` descends from the slot's own seed ``q0[b, s]``
            (False where a restart or a spare problem's random draw gave it).
    """

    q: torch.Tensor
    pos_err: torch.Tensor
    rot_err: torch.Tensor
    converged: torch.Tensor
    iterations: torch.Tensor
    from_seed: torch.Tensor

    @classmethod
    def from_best(cls, q, pos_err, rot_err, iterations, config: SolveConfig, S: int, from_seed) -> LMOutput:
        """From the flat ``(B S, dof)``, ``(B S,)`` best records; converged = half the tolerances met."""
        conv = pos_err <= config.pos_tol * _CONVERGE_MARGIN
        if not config.position_only:
            conv &= rot_err <= config.rot_tol * _CONVERGE_MARGIN
        B = q.shape[0] // S
        return cls(
            q.reshape(B, S, -1), pos_err.reshape(B, S), rot_err.reshape(B, S), conv.reshape(B, S), iterations,
            from_seed.reshape(B, S),
        )


def restart_seeds(robot: Robot, n: int, config: SolveConfig, generator: torch.Generator | None) -> torch.Tensor:
    """``(n, dof)`` fresh seeds for restarts, drawn as ``config.seeding`` asks: scrambled Sobol
    points with ``"sobol"``, else uniform in the limits (``"library"`` seeds are only drawn at the
    start: a restart replaces a seed that failed, and wants one unlike the library's nearest)."""
    return random_seeds(robot, n, "sobol" if config.seeding == "sobol" else "uniform", generator)


def spd_solve(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Solve ``A x = b`` for symmetric positive definite ``A (N, n, n)``, ``b (N, n)`` -> ``(N, n)``.

    Cholesky, unrolled over the small ``n`` with every entry a batch vector ``(N,)``: for many
    tiny systems this is several times faster on the CPU than batched LAPACK calls, and it runs
    unchanged on CUDA.
    """
    n = A.shape[-1]
    tiny = torch.finfo(A.dtype).tiny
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
    return torch.stack(x, dim=-1)


def damped_step(J: torch.Tensor, e: torch.Tensor, damping: torch.Tensor) -> torch.Tensor:
    """Levenberg step ``(N, dof)`` minimising ``|e + J dq|^2 + damping |dq|^2``.

    ``J (N, m, dof)``, ``e (N, m)``, ``damping (N,)``; solves an ``min(m, dof)``-sized system.
    """
    m, n = J.shape[-2:]
    if n >= m:
        A = J @ J.transpose(1, 2)
        A.diagonal(dim1=1, dim2=2).add_(damping[:, None])
        return -(J.transpose(1, 2) @ spd_solve(A, e)[..., None])[..., 0]
    A = J.transpose(1, 2) @ J
    A.diagonal(dim1=1, dim2=2).add_(damping[:, None])
    return -spd_solve(A, (J.transpose(1, 2) @ e[..., None])[..., 0])


def pose_residual(
    robot: Robot,
    q: torch.Tensor,
    R_des: torch.Tensor,
    p_des: torch.Tensor,
    weights: torch.Tensor,
    position_only: bool,
):
    """Weighted residual, its Jacobian, and the pose errors of ``q (N, dof)``.

    ``R_des (N, 3, 3)``, ``p_des (N, 3)`` are the targets in the base frame, ``weights (m,)``.
    Returns ``e (N, m)``, ``J (N, m, dof)``, ``pos_err (N,)`` [m], ``rot_err (N,)`` [rad], with
    ``m = 3`` for position only and 6 otherwise.
    """
    if position_only:
        T, J = fk_and_jacobian(robot, q, frame="local_world_aligned")
        R, p = T[:, :3, :3], T[:, :3, 3]
        e = p - p_des
        rot_err = rotation_angle(R_des.transpose(1, 2) @ R)
        return e * weights, J[:, :3] * weights[:, None], e.norm(dim=-1), rot_err
    T, J = fk_and_jacobian(robot, q, frame="local_world_aligned")
    R, p = T[:, :3, :3], T[:, :3, 3]
    Rdt = R_des.transpose(1, 2)
    dp = (Rdt @ (p - p_des)[..., None])[..., 0]
    e, A, D = se3_log_blocks(Rdt @ R, dp)  # log6(oMdes^-1 oMf) and the blocks of its Jlog6
    # Jlog6 J_local with J_local = diag(R^T, R^T) J is [[A R^T Jv + D A R^T Jw], [A R^T Jw]],
    # grouped so that every batched product stays 3 x 3 on the left.
    U = (A @ R.transpose(1, 2)) @ J.reshape(-1, 2, 3, J.shape[-1]).transpose(1, 2).reshape(-1, 3, 2 * J.shape[-1])
    n = J.shape[-1]
    Uv, Uw = U[..., :n], U[..., n:]
    Je = torch.cat([Uv + D @ Uw, Uw], dim=1)
    return e * weights, Je * weights[:, None], (p - p_des).norm(dim=-1), e[:, 3:].norm(dim=-1)


def lm_solve(
    robot: Robot,
    poses: torch.Tensor,
    q0: torch.Tensor,
    config: SolveConfig,
    generator: torch.Generator | None = None,
) -> LMOutput:
    """Run the batched LM from seeds ``q0 (B, S, dof)`` towards ``poses (B, 4, 4)`` (base frame)."""
    with torch.no_grad():
        return _lm_solve(robot, poses, q0, config, generator)


def _lm_solve(robot, poses, q0, cfg: SolveConfig, generator) -> LMOutput:
    B, S, n = q0.shape
    N = B * S
    dtype, device = robot.dtype, robot.device
    pos_only = cfg.position_only
    weights = cfg.residual_weights(dtype, device)
    lo, hi = robot.lower, robot.upper
    ptol = cfg.pos_tol * _CONVERGE_MARGIN
    rtol = cfg.rot_tol * _CONVERGE_MARGIN
    min_damping = 1e-6 if dtype == torch.float32 else 1e-10

    # Per-problem records, written when a problem stops or restarts. Slots past N are spare: once
    # few problems are left, each costs almost nothing more than the iteration's fixed overhead, so
    # unsolved targets get extra problems there (a wider search for the hard tail).
    spare = _TAIL_WIDTH if cfg.restarts and cfg.stop_when_solved else 0
    best_q = torch.cat([q0.reshape(N, n), q0.new_zeros(spare, n)])
    best_pe = torch.full((N + spare,), float("inf"), dtype=dtype, device=device)
    best_re = torch.full((N + spare,), float("inf"), dtype=dtype, device=device)
    best_score = torch.full((N + spare,), float("inf"), dtype=dtype, device=device)
    slot_target = torch.cat([torch.arange(N, device=device) // S, torch.full((spare,), -1, device=device)])
    best_orig = torch.arange(N + spare, device=device) < N  # the best record descends from the slot's seed
    next_spare = N
    solved = torch.zeros(B, dtype=torch.bool, device=device)
    iterations = torch.zeros(B, dtype=torch.long, device=device)

    # Active set, compacted as problems stop.
    idx = torch.arange(N, device=device)
    tgt = idx // S
    q = best_q[:N].clone()
    R_des, p_des = poses[tgt, :3, :3], poses[tgt, :3, 3]
    lam = torch.full((N,), cfg.init_damping, dtype=dtype, device=device)
    patience = torch.zeros(N, dtype=torch.long, device=device)
    age = torch.zeros(N, dtype=torch.long, device=device)  # iterations since the seed was drawn
    orig = torch.ones(N, dtype=torch.bool, device=device)  # still the slot's own seed, not a restart
    e, J, pe, re = pose_residual(robot, q, R_des, p_des, weights, pos_only)
    cost = (e * e).sum(-1)

    def fresh(R, p):
        """New random seeds for targets ``(R, p)`` and their residuals: q, e, J, pos_err, rot_err, cost."""
        q_new = restart_seeds(robot, len(R), cfg, generator)
        e_n, J_n, pe_n, re_n = pose_residual(robot, q_new, R, p, weights, pos_only)
        return q_new, e_n, J_n, pe_n, re_n, (e_n * e_n).sum(-1)

    def record(mask):
        """Keep the stopping problems' state as their best if it beats what they had."""
        ids = idx[mask]
        sc = cfg.score(pe[mask], re[mask])
        better = sc < best_score[ids]
        ids, sel = ids[better], torch.nonzero(mask)[:, 0][better]
        best_q[ids], best_pe[ids], best_re[ids], best_score[ids] = q[sel], pe[sel], re[sel], sc[better]
        best_orig[ids] = orig[sel]

    for it in range(cfg.max_iters + 1):
        conv = pe <= ptol
        if not pos_only:
            conv &= re <= rtol
        solved[tgt[conv]] = True
        stalled = ~conv & ((patience >= _STALL_PATIENCE) | (lam > cfg.max_damping) | ~torch.isfinite(cost))
        if cfg.restarts:
            stalled |= ~conv & (age >= cfg.attempt_iters)
        last = it == cfg.max_iters
        stop = conv | stalled | last
        if cfg.stop_when_solved:
            stop |= solved[tgt]
        restart = stalled & ~solved[tgt] if cfg.restarts and cfg.max_iters - it >= _MIN_ITERS_FOR_RESTART else None
        if bool(stop.any()):
            record(stop)
        if restart is not None and bool(restart.any()):
            r = torch.nonzero(restart)[:, 0]
            q[r], e[r], J[r], pe[r], re[r], cost[r] = fresh(R_des[r], p_des[r])
            lam[r], patience[r], age[r], orig[r] = cfg.init_damping, 0, 0, False
            stop &= ~restart
        if last:
            break
        keep = ~stop
        if not bool(keep.all()):
            idx, tgt, q, R_des, p_des = idx[keep], tgt[keep], q[keep], R_des[keep], p_des[keep]
            lam, patience, age, orig, e, J, pe, re, cost = (
                lam[keep], patience[keep], age[keep], orig[keep], e[keep], J[keep], pe[keep], re[keep], cost[keep]
            )
        if idx.numel() == 0:
            break
        tail = idx.numel() < _TAIL_WIDTH // 2 and _TAIL_START <= it <= cfg.max_iters - _MIN_ITERS_FOR_RESTART
        if tail and next_spare < N + spare:
            new_tgt = torch.unique(tgt).repeat_interleave(_TAIL_EXTRA)[: N + spare - next_spare]
            k = len(new_tgt)
            new_idx = torch.arange(next_spare, next_spare + k, device=device)
            next_spare += k
            slot_target[new_idx] = new_tgt
            R_new, p_new = poses[new_tgt, :3, :3], poses[new_tgt, :3, 3]
            q_new, e_n, J_n, pe_n, re_n, cost_n = fresh(R_new, p_new)
            idx, tgt, q = torch.cat([idx, new_idx]), torch.cat([tgt, new_tgt]), torch.cat([q, q_new])
            R_des, p_des = torch.cat([R_des, R_new]), torch.cat([p_des, p_new])
            lam = torch.cat([lam, torch.full((k,), cfg.init_damping, dtype=dtype, device=device)])
            patience, age = torch.cat([patience, patience.new_zeros(k)]), torch.cat([age, age.new_zeros(k)])
            orig = torch.cat([orig, orig.new_zeros(k)])
            e, J, pe, re = torch.cat([e, e_n]), torch.cat([J, J_n]), torch.cat([pe, pe_n]), torch.cat([re, re_n])
            cost = torch.cat([cost, cost_n])
        iterations[tgt] = it + 1
        age += 1

        damping = lam * cost + min_damping  # vanishes with the error: Gauss-Newton near a solution
        dq = damped_step(J, e, damping)
        # Joints on a limit that the step would push out are held (their columns dropped), so the
        # others still move instead of the projected step stalling.
        blocked = ((q <= lo) & (dq < 0)) | ((q >= hi) & (dq > 0))
        rows = torch.nonzero(blocked.any(-1))[:, 0]
        if rows.numel():
            free = (~blocked[rows]).to(dtype)[:, None, :]
            dq[rows] = damped_step(J[rows] * free, e[rows], damping[rows])
        big = dq.abs().amax(-1, keepdim=True)
        dq = dq * (cfg.max_step / big.clamp_min(cfg.max_step))
        q_t = torch.minimum(torch.maximum(q + dq, lo), hi)
        e_t, J_t, pe_t, re_t = pose_residual(robot, q_t, R_des, p_des, weights, pos_only)
        cost_t = (e_t * e_t).sum(-1)

        accept = cost_t < cost
        progress = accept & (cost - cost_t > 1e-3 * cost)
        patience = torch.where(progress, torch.zeros_like(patience), patience + 1)
        lam = torch.where(accept, (lam / 3).clamp_min(min_damping), lam * 4)
        a1 = accept[:, None]
        q = torch.where(a1, q_t, q)
        e = torch.where(a1, e_t, e)
        J = torch.where(accept[:, None, None], J_t, J)
        pe = torch.where(accept, pe_t, pe)
        re = torch.where(accept, re_t, re)
        cost = torch.where(accept, cost_t, cost)

    if next_spare > N:  # a spare slot that beats its target's worst slot takes that slot's place
        sc, tg = best_score.cpu(), slot_target.cpu()  # a short host loop over at most _TAIL_WIDTH slots
        moves: dict[int, int] = {}  # slot -> the spare slot it takes; a later, better one wins
        for j in range(N, next_spare):
            t = int(tg[j])
            worst = t * S + int(torch.argmax(sc[t * S : (t + 1) * S]))
            if sc[j] < sc[worst]:
                sc[worst] = sc[j]
                moves[worst] = j
        if moves:
            dst, src = (torch.tensor(list(m), device=device) for m in (moves.keys(), moves.values()))
            best_q[dst], best_pe[dst], best_re[dst] = best_q[src], best_pe[src], best_re[src]
            best_orig[dst] = False  # a spare problem's random draw
    return LMOutput.from_best(best_q[:N], best_pe[:N], best_re[:N], iterations, cfg, S, best_orig[:N])
