"""The autograd solver: all B x S problems optimised at once by a torch optimiser.

Each problem's loss is the squared residual of its frame task (the one the Gauss-Newton path
uses: ``batchik.tasks``) plus the user costs,

    loss(q) = |e(q)|^2 + sum_terms cost(q),      e.g. e = W log6(oMdes^-1 oMf(q)) for a full pose,

differentiated by torch autograd through the batched FK. Joint limits are kept by the
reparameterisation ``q = mid + half sin(u)`` of every bounded joint (continuous joints are ``q = u``,
unbounded), so any optimiser step stays inside the limits. The optimiser minimises the sum of the
losses: Adam (``optimizer="adam"``) adapts its step per coordinate, so the problems do not interact;
L-BFGS (``optimizer="lbfgs"``, strong-Wolfe line search) treats the sum as one problem, its curvature
pairs and step length shared by all problems.

Adam's rate decays from ``learning_rate`` to 1% over cycles of ``_CYCLE`` steps; between cycles
(``restarts``) the problems still far from their targets are re-seeded at random (drawn as
``seeding`` asks, as the LM's restarts: :func:`~batchik.solver.lm.restart_seeds`). Every
``_CHECK_EVERY`` steps the errors are measured and each problem's best configuration is kept.
Without costs a problem stops once it is within ``handoff_tol`` (3 mm, 0.03 rad: the float64
Pinocchio polish that ``solve`` runs next finishes it in a few Gauss-Newton steps) unless a joint
is pressed on a limit (a local minimum there is not a solution), and with ``stop_when_solved``
once any seed of its target has. With costs every problem runs the whole budget, since a pose
hand-off would cut the descent of the cost short.
The result is the same :class:`~batchik.solver.lm.LMOutput` as the LM's, so ``solve`` picks, polishes
and judges it exactly as it does the LM's.
"""

from __future__ import annotations

import math

import torch

from ..robots import Robot
from ..kinematics import segment_frames
from ..tasks import FrameTask, evaluate_frame_task, total_cost
from ..tasks.collision import CollisionTask, collision_score
from .config import SolveConfig
from .lm import LMOutput, restart_seeds
from .step import converge_tolerances, within

__all__ = ["autograd_solve", "task_loss"]

_CHECK_EVERY = 10  # optimiser steps between error checks (and active-set compaction)
_CYCLE = 100  # steps of one attempt: Adam's rate decays over it, then restarts from the top
_KEEP_SCALE = 10  # at a cycle's end a problem within this x the hand-off goes on, others are re-seeded
_ADAM_BETAS = (0.5, 0.9)  # short memories: the loss is deterministic, its curvature changes fast
_EDGE = 1 - 1e-6  # seeds on a limit start just inside it (sin' vanishes on the limit itself)
_PRESSED = 1 - 1e-3  # a joint this close to a limit (fraction of its half range) is pressed on it


def task_loss(robot: Robot, task: FrameTask, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Differentiable loss ``(N,)`` and errors ``pos_err (N,)`` [m], ``rot_err (N,)`` [rad] of ``q (N, dof)``.

    The loss is ``|e|^2`` of the frame task's residual (``task`` with N rows), differentiable in
    ``q`` through the batched FK (and in the task's targets).
    """
    e, _, pos_err, rot_err = evaluate_frame_task(robot, task, q, jacobian=False)
    return (e * e).sum(-1), pos_err, rot_err


def autograd_solve(
    robot: Robot,
    task: FrameTask,
    q0: torch.Tensor,
    config: SolveConfig,
    generator: torch.Generator | None = None,
    collision: CollisionTask | None = None,
) -> LMOutput:
    """Optimise from seeds ``q0 (B, S, dof)`` on ``task`` (B targets; see the module docstring);
    a collision task of the B targets adds its hinge cost ``weight^2 sum h^2`` to the loss, and a
    problem counts as done only with its spheres clear."""
    B, S, n = q0.shape
    N = B * S
    cfg = config
    dtype, device = robot.dtype, robot.device
    judge_rot = task.judges_rotation
    bounded = torch.isfinite(robot.lower) & torch.isfinite(robot.upper)
    mid = torch.where(bounded, (robot.lower + robot.upper) / 2, torch.zeros_like(robot.lower))
    half = torch.where(bounded, (robot.upper - robot.lower) / 2, torch.ones_like(robot.lower))

    def to_q(u):  # clamped: float rounding of mid + half sin(u) may step 1 ulp outside
        return torch.minimum(torch.maximum(torch.where(bounded, mid + half * torch.sin(u), u), robot.lower), robot.upper)

    def to_u(q):
        return torch.where(bounded, torch.asin(((q - mid) / half).clamp(-_EDGE, _EDGE)), q)

    # Hand-off errors [m], [rad]: never tighter than half the tolerances (the LM's convergence test).
    conv_p, conv_r = converge_tolerances(cfg)
    hand_p = max(cfg.handoff_tol, conv_p) if cfg.refine else conv_p
    hand_r = max(10 * cfg.handoff_tol, conv_r) if cfg.refine else conv_r
    early_exit = not cfg.costs

    tgt = torch.arange(N, device=device) // S
    idx = torch.arange(N, device=device)
    rows_all = task.take(tgt)
    coll_all = None if collision is None else collision.take(tgt)
    u = to_u(q0.reshape(N, n))
    best_q = q0.reshape(N, n).clone()
    best_pe = torch.full((N,), math.inf, dtype=dtype, device=device)
    best_re = torch.full((N,), math.inf, dtype=dtype, device=device)
    best_score = torch.full((N,), math.inf, dtype=dtype, device=device)
    best_depth = torch.zeros(N, dtype=dtype, device=device)
    best_orig = torch.ones(N, dtype=torch.bool, device=device)  # the best descends from the slot's seed
    orig = torch.ones(N, dtype=torch.bool, device=device)  # active problems: still their slot's seed
    iterations = torch.zeros(B, dtype=torch.long, device=device)
    solved = torch.zeros(B, dtype=torch.bool, device=device)

    def losses(u_act, act):
        """Loss, errors, configurations and collision depth of the problems ``act`` at ``u_act``."""
        q = to_q(u_act)
        loss, pe, re = task_loss(robot, rows_all.take(act), q)
        if cfg.costs:
            loss = loss + total_cost(cfg.costs, robot, q)
        depth = torch.zeros_like(pe)
        if coll_all is not None:
            c = coll_all.take(act).evaluate(robot, segment_frames(robot, q), jacobian=False)
            loss, depth = loss + c.cost, c.depth
        return loss, pe, re, q, depth

    state: dict = {}
    step = 0
    while True:
        # Measure, keep the best, drop the problems that are done, re-seed the failed attempts.
        with torch.no_grad():
            _, pe, re, q, depth = losses(u, idx)
        sc = collision_score(task.score(pe, re, cfg.pos_tol, cfg.rot_tol), depth)
        better = sc < best_score[idx]
        ids = idx[better]
        best_q[ids], best_pe[ids], best_re[ids], best_score[ids] = q[better], pe[better], re[better], sc[better]
        best_depth[ids] = depth[better]
        best_orig[ids] = orig[better]
        if step >= cfg.autograd_steps:
            break
        keep = torch.isfinite(sc)
        if early_exit:
            near = within(pe, re, hand_p, hand_r, judge_rot) & (depth <= 0)
            # A joint pressed on a limit short of the target is a local minimum the polish cannot leave.
            pressed = (bounded & ((q - mid).abs() >= half * _PRESSED)).any(-1)
            near &= ~pressed | (sc <= 1)
            solved[tgt[idx[near]]] = True
            keep &= ~near
            if cfg.stop_when_solved:
                keep &= ~solved[tgt[idx]]
        if cfg.restarts and step % _CYCLE == 0 and 0 < step <= cfg.autograd_steps - _CYCLE:
            # This attempt failed: a fresh seed, with Adam's moments cleared.
            far = keep & ((pe > _KEEP_SCALE * hand_p) | ((re > _KEEP_SCALE * hand_r) & judge_rot))
            if bool(far.any()):
                r = torch.nonzero(far)[:, 0]
                u[r] = to_u(restart_seeds(robot, len(r), cfg, generator, None if coll_all is None else coll_all.take(idx[r]),
                                           rows_all.take(idx[r])))
                orig[r] = False
                for k in ("exp_avg", "exp_avg_sq"):
                    if k in state:
                        state[k][r] = 0
        if not bool(keep.all()):
            idx, u, orig = idx[keep], u[keep], orig[keep]
            state = {k: v if k == "step" else v[keep] for k, v in state.items()}
        if idx.numel() == 0:
            break
        rounds = min(_CHECK_EVERY, cfg.autograd_steps - step)
        iterations[torch.unique(tgt[idx])] += rounds
        u, state = _optimise(losses, u, idx, cfg, state, step, rounds)
        step += rounds

    return LMOutput.from_best(best_q, best_pe, best_re, iterations, cfg, task, S, best_orig, best_depth)


def _optimise(losses, u, rows: torch.Tensor, cfg: SolveConfig, state: dict, step: int, rounds: int):
    """``rounds`` optimiser steps on the active problems from ``u``; returns ``u`` and Adam's moments."""
    param = u.detach().clone().requires_grad_(True)

    def closure():
        opt.zero_grad(set_to_none=True)
        loss = losses(param, rows)[0].sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        if cfg.optimizer == "lbfgs":
            opt = torch.optim.LBFGS(
                [param], lr=1.0, max_iter=rounds, history_size=10, line_search_fn="strong_wolfe",
                tolerance_grad=0.0, tolerance_change=0.0,
            )
            opt.step(closure)
            return param.detach(), {}
        opt = torch.optim.Adam([param], lr=cfg.learning_rate, betas=_ADAM_BETAS)
        if state:
            opt.state[param] = dict(state)  # the moments of the problems still active
        for k in range(rounds):
            # Exponential decay to 1% of the rate over a cycle: large early steps, fine late ones.
            frac = ((step + k) % _CYCLE) / _CYCLE
            opt.param_groups[0]["lr"] = cfg.learning_rate * 0.01**frac
            opt.step(closure)
        st = opt.state[param]
        return param.detach(), {"step": st["step"], "exp_avg": st["exp_avg"], "exp_avg_sq": st["exp_avg_sq"]}
