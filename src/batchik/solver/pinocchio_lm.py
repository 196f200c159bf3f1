"""Levenberg-Marquardt on Pinocchio's C++ kinematics in float64: the per-target path of ``solve()``.

The batched torch LM (``batchik.solver.lm``) costs its ~250 small torch operations per iteration
whatever the batch: ~2.5 ms an iteration, ~12 ms for one target. Pinocchio evaluates one
configuration's end frame and Jacobian in a few microseconds, so a loop over the problems in numpy
(one Pinocchio call per problem, one vectorised numpy step for all of them) solves one target in
~1-2 ms all told and a few hundred at ~15 us per problem-iteration.

The iteration is the batched LM's: the same residuals (the frame task's float64 mirror,
``FrameTask.residual64``), the same step (:func:`batchik.tasks.held_step` on numpy arrays), the same
damping ``lambda |e|^2 + d_min`` (/3 on an accepted trial, x4 on a rejected one), step cap and stall
rules (``batchik.solver.step``'s numpy and scalar twins of the batched LM's). A target starts with
one problem, on its first seed (a closed form's branch, or the nearest library pose); a seed that
stalls, or spends ``attempt_iters`` (``restarts``) or ``max_iters``, gives way to the target's next
seed, then to random draws (``restarts``), until the target converges or has
spent ``S x max_iters`` problem-iterations (what the batched LM may give it: ``S`` problems of
``max_iters``). Without ``stop_when_solved`` every one of its ``S`` seeds runs. Most targets converge
on their first seed, so a target costs one seed's iterations, not ``S``; the last unsolved ones run
several seeds at once. A converged problem goes on with the polish's iterations (to ``|e| <= 1e-13``).

Success is still Pinocchio's float64 verdict on the returned (rounded) ``q``: the output is an
:class:`~batchik.solver.lm.LMOutput` in float64 (``polished``) that ``solve()`` finishes as it
finishes the batched LM's, without a second polish.
"""

from __future__ import annotations

import numpy as np
import torch

from ..robots import Robot
from ..tasks import FrameTask
from ..tasks.frame import PoseTask
from .config import SolveConfig
from .lm import LMOutput, restart_seeds
from .step import (MIN_ITERS_FOR_RESTART, converge_tolerances, lm_trial64, polish_done, stalled64, stalled_scalar,
                   trial_verdict64, trial_verdict_scalar, within)

__all__ = ["pinocchio_lm", "first_seeds_converged", "PINOCCHIO_MAX_TARGETS"]

PINOCCHIO_MAX_TARGETS = 256
"""``SolveConfig(engine="auto")`` solves up to this many targets on the Pinocchio LM (measured: see
``benchmarks/bench_latency.py``)."""

_ONE_BY_ONE_MAX = 8  # full-pose targets up to which a plain loop over targets beats arrays of problems
_TAIL_START = 6  # from this iteration on, the last unsolved targets get more problems at once
_TAIL_PROBLEMS = 64  # ... while fewer problems than this are running (an iteration is then mostly overhead)
_TAIL_EXTRA = 4  # ... up to this many per target


def pinocchio_lm(robot: Robot, task64: FrameTask, seeds: np.ndarray, cfg: SolveConfig,
                 generator: torch.Generator | None) -> LMOutput:
    """Solve ``task64``'s ``B`` targets from ``seeds (B, S, dof)`` (float64, inside the limits) on
    Pinocchio's float64 kinematics (see the module's docstring).

    ``task64``: a float64 CPU frame task of ``B`` rows (up to 8 full-pose targets run one after the
    other on Pinocchio's objects, :func:`_one_by_one`). Once fewer than 64 problems are running, each
    unsolved target runs up to 4 seeds at once (with ``restarts`` and ``stop_when_solved``). Returns
    the :class:`LMOutput` of the ``S`` seed slots, float64 on the robot's device: a slot's ``q`` is the
    best its seeds reached (a slot no problem ran keeps its seed, ``converged`` False); random draws
    after the ``S`` seeds take the slots in turn (``from_seed`` False there). ``iterations (B,)``:
    the iterations during which the target had a problem running.
    """
    oracle = robot.oracle
    B, S, n = seeds.shape
    if isinstance(task64, PoseTask) and task64.rot_weight > 0 and B <= _ONE_BY_ONE_MAX:
        return _one_by_one(robot, task64, seeds, cfg, generator)
    lo, hi = robot.limits64
    ptol, rtol = converge_tolerances(cfg)
    judge_rot = task64.judges_rotation
    polish_iters = cfg.refine_iters if cfg.refine else 0
    budget = S * cfg.max_iters

    slots = _Slots(seeds)
    iterations = np.zeros(B, dtype=np.int64)  # iterations during which the target had a problem running
    work = np.zeros(B, dtype=np.int64)  # its problem-iterations, against the budget
    solved = np.zeros(B, dtype=bool)
    next_draw = np.ones(B, dtype=np.int64)  # a target's next seed (>= S: a random draw); a problem's slot is draw % S

    def evaluate(rows_task: FrameTask, qx: np.ndarray, jacobian: bool = True):
        R, p, J = oracle.frames(qx, jacobian=jacobian)
        e, Je, pe, re = rows_task.residual_errors64(R, p, J)
        cost = (e * e).sum(-1)
        return e, Je, np.where(np.isfinite(cost), cost, np.inf), pe, re

    def draw_seeds(targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next seed of each of ``targets`` (a target may appear more than once) and its draw."""
        order = np.argsort(targets, kind="stable")
        rank = np.empty(len(targets), dtype=np.int64)
        t_sorted = targets[order]
        starts = np.r_[0, np.nonzero(np.diff(t_sorted))[0] + 1]
        rank[order] = np.arange(len(targets)) - np.repeat(starts, np.diff(np.r_[starts, len(targets)]))
        draw = next_draw[targets] + rank
        np.add.at(next_draw, targets, 1)
        q_new = seeds[targets, np.minimum(draw, S - 1)].copy()
        drawn = draw >= S
        if drawn.any():
            q_new[drawn] = restart_seeds(robot, int(drawn.sum()), cfg, generator).double().cpu().numpy()
        return q_new, draw

    def record(s: np.ndarray, conv_s: np.ndarray) -> None:
        """Keep problems ``s``'s state as their slots' best where it beats it."""
        slots.keep(tgt[s], pdraw[s], q[s], pe[s], re[s], rows.score(pe[s], re[s], cfg.pos_tol, cfg.rot_tol), conv_s)

    # The active problems: their targets, draws, task rows and LM state. Each target starts with
    # one; the last unsolved ones get more (the hard tail, when an iteration costs mostly overhead).
    tgt = np.arange(B)
    pdraw = np.zeros(B, dtype=np.int64)
    rows = task64
    q = seeds[:, 0].copy()
    if cfg.stop_when_solved and robot.closed_form is not None:  # exact first seeds (its branches) need no Jacobian
        _, _, cost, pe, re = evaluate(rows, q, jacobian=False)
        ready = within(pe, re, ptol, rtol, judge_rot) & polish_done(cost, 0, True, polish_iters)
        if ready.any():
            record(np.nonzero(ready)[0], np.ones(int(ready.sum()), dtype=bool))
            solved[ready] = True
            keep = ~ready
            tgt, pdraw, q, rows = tgt[keep], pdraw[keep], q[keep], rows.take(torch.as_tensor(keep))
    m = len(tgt)
    e, J, cost, pe, re = evaluate(rows, q) if m else (None,) * 5
    lam = np.full(m, cfg.init_damping)
    patience = np.zeros(m, dtype=np.int64)
    age = np.zeros(m, dtype=np.int64)
    polished = np.full(m, -1, dtype=np.int64)  # iterations since the problem met the tolerances (-1: not yet)
    accept = np.ones(m, dtype=bool)
    it = 0
    widen = cfg.restarts and cfg.stop_when_solved  # (as the batched LM's spare problems: random draws)

    while len(tgt):
        conv = within(pe, re, ptol, rtol, judge_rot)
        polished = np.where(conv, polished + 1, -1)
        done = conv & polish_done(cost, polished, accept, polish_iters)
        stalled = ~conv & stalled64(patience, lam, cost, cfg.max_damping)
        if cfg.restarts:
            stalled |= ~conv & (age >= cfg.attempt_iters)
        stalled |= ~conv & (age >= cfg.max_iters)  # a seed's own budget, as a batched problem's
        solved[tgt[done]] = True
        left = budget - work[tgt]
        stop = done | stalled | (left <= 0)
        if cfg.stop_when_solved:
            stop |= solved[tgt]
        add = None
        if widen and it >= _TAIL_START and len(tgt) < _TAIL_PROBLEMS:  # a wider search for the last targets
            unsolved = np.unique(tgt[~stop & ~solved[tgt] & (left >= MIN_ITERS_FOR_RESTART)])
            if len(unsolved):
                running = np.bincount(tgt[~stop], minlength=B)[unsolved]
                add = np.repeat(unsolved, np.maximum(_TAIL_EXTRA - running, 0))
        if stop.any() or (add is not None and len(add)):
            s = np.nonzero(stop)[0]
            record(s, conv[s])
            # A problem with budget left goes on to its target's next seed when it stalled (or,
            # without stop_when_solved, converged), and to random draws while the target is unsolved.
            unsolved = ~solved[tgt[s]]
            next_seed = (next_draw[tgt[s]] < S) & (unsolved | (not cfg.stop_when_solved))
            more = (stalled[s] | (done[s] & (not cfg.stop_when_solved))) & (left[s] >= MIN_ITERS_FOR_RESTART)
            more &= next_seed | (stalled[s] & unsolved & cfg.restarts)
            go = s[more]
            if len(go):
                q_new, d_new = draw_seeds(tgt[go])
                e[go], J[go], cost[go], pe[go], re[go] = evaluate(rows.take(torch.as_tensor(go)), q_new)
                q[go], pdraw[go] = q_new, d_new
                lam[go], patience[go], age[go], polished[go], accept[go] = cfg.init_damping, 0, 0, -1, True
                stop[go] = False
            keep = ~stop
            tgt, pdraw, q, e, J, cost, pe, re = (tgt[keep], pdraw[keep], q[keep], e[keep], J[keep], cost[keep],
                                                  pe[keep], re[keep])
            lam, patience, age, polished, accept = lam[keep], patience[keep], age[keep], polished[keep], accept[keep]
            rows = rows.take(torch.as_tensor(keep))
            if add is not None and len(add):
                q_new, d_new = draw_seeds(add)
                rows_new = task64.take(torch.as_tensor(add))
                e_n, J_n, cost_n, pe_n, re_n = evaluate(rows_new, q_new)
                k = len(add)
                tgt, pdraw, q = np.r_[tgt, add], np.r_[pdraw, d_new], np.concatenate([q, q_new])
                e, J, cost = np.concatenate([e, e_n]), np.concatenate([J, J_n]), np.r_[cost, cost_n]
                pe, re = np.r_[pe, pe_n], np.r_[re, re_n]
                lam, patience = np.r_[lam, np.full(k, cfg.init_damping)], np.r_[patience, np.zeros(k, np.int64)]
                age, polished = np.r_[age, np.zeros(k, np.int64)], np.r_[polished, np.full(k, -1, np.int64)]
                accept = np.r_[accept, np.ones(k, dtype=bool)]
                rows = rows.cat(rows_new)
            if not len(tgt):
                break
        it += 1
        running = np.zeros(B, dtype=bool)
        running[tgt] = True
        iterations += running
        np.add.at(work, tgt, 1)
        age += 1
        q_t = lm_trial64(J, e, lam, cost, q, lo, hi, cfg.max_step)
        e_t, J_t, cost_t, pe_t, re_t = evaluate(rows, q_t)
        accept, lam, patience = trial_verdict64(cost, cost_t, lam, patience)
        a = np.nonzero(accept)[0]
        q[a], e[a], J[a], cost[a], pe[a], re[a] = q_t[a], e_t[a], J_t[a], cost_t[a], pe_t[a], re_t[a]

    return slots.output(robot, iterations)


class _Slots:
    """Each target's ``S`` seed slots: the best configuration a slot's problems reached, its errors,
    score, whether it converged and whether it came from the slot's own seed (float64 arrays, ``(B,
    S, ...)``); a slot no problem ran keeps its seed."""

    def __init__(self, seeds: np.ndarray):
        B, S, _ = seeds.shape
        self.q = seeds.copy()
        self.pos_err, self.rot_err, self.score = (np.full((B, S), np.inf) for _ in range(3))
        self.converged = np.zeros((B, S), dtype=bool)
        self.from_seed = np.ones((B, S), dtype=bool)

    def keep(self, b, draw, q, pos_err, rot_err, score, conv) -> None:
        """Problems of targets ``b`` and draws ``draw`` (slot ``draw % S``; >= S: a random draw) with
        these states: each is kept where it beats its slot's best (of several for one slot, the best)."""
        S = self.q.shape[1]
        if np.ndim(b) == 0:  # one problem (the one-by-one loop): no arrays to sort
            slot = draw % S
            if score < self.score[b, slot]:
                self.q[b, slot], self.score[b, slot] = q, score
                self.pos_err[b, slot], self.rot_err[b, slot] = pos_err, rot_err
                self.converged[b, slot], self.from_seed[b, slot] = conv, draw < S
            return
        rows = (b, draw, q, pos_err, rot_err, score, conv)
        b, draw, q, pos_err, rot_err, score, conv = (np.atleast_1d(x) for x in rows)
        q = q.reshape(len(b), self.q.shape[-1])
        order = np.argsort(score)[::-1]  # written worst first, so that the best stays
        b, draw, q, pos_err, rot_err, score, conv = (x[order] for x in (b, draw, q, pos_err, rot_err, score, conv))
        slot = draw % S
        better = score < self.score[b, slot]
        b, slot = b[better], slot[better]
        self.q[b, slot], self.score[b, slot] = q[better], score[better]
        self.pos_err[b, slot], self.rot_err[b, slot] = pos_err[better], rot_err[better]
        self.converged[b, slot], self.from_seed[b, slot] = conv[better], draw[better] < S

    def output(self, robot: Robot, iterations: np.ndarray) -> LMOutput:
        return LMOutput.from_host(robot.device, q=self.q, pos_err=self.pos_err, rot_err=self.rot_err,
                                  converged=self.converged, iterations=np.asarray(iterations), from_seed=self.from_seed)


def _one_by_one(robot: Robot, task64: PoseTask, seeds: np.ndarray, cfg: SolveConfig,
                generator: torch.Generator | None) -> LMOutput:
    """:func:`pinocchio_lm` for a few full-pose targets, one target and one seed at a time on
    Pinocchio's objects (:class:`~batchik.tasks.frame.PoseRow64`): no arrays of problems to keep,
    which for one target costs more than its iterations. Same iteration, stopping and records."""
    oracle = robot.oracle
    B, S, n = seeds.shape
    lo, hi = robot.limits64
    budget = S * cfg.max_iters
    slots = _Slots(seeds)
    iterations = np.zeros(B, dtype=np.int64)
    for b in range(B):
        row = task64.row64(b)
        draw, solved = 0, False
        while True:
            q0 = seeds[b, draw] if draw < S else restart_seeds(robot, 1, cfg, generator)[0].double().cpu().numpy()
            left = min(cfg.max_iters, budget - int(iterations[b]))  # a seed's own budget, as a batched problem's
            q, pe, re, conv, used = _run_seed(oracle, row, q0, cfg, lo, hi, left, draw == 0)
            iterations[b] += used
            slots.keep(b, draw, q, pe, re, task64.score(pe, re, cfg.pos_tol, cfg.rot_tol), conv)
            solved = solved or conv
            if budget - iterations[b] < MIN_ITERS_FOR_RESTART:
                break
            next_seed = draw + 1 < S and (not solved or not cfg.stop_when_solved)
            if not (next_seed or (not solved and cfg.restarts)):
                break
            draw += 1
    return slots.output(robot, iterations)


def first_seeds_converged(robot: Robot, task64: PoseTask, q: np.ndarray, cfg: SolveConfig) -> bool:
    """Whether the per-target LM stops on every target's first seed ``q (B, dof)`` (float64) at its
    first evaluation, converged and polished (an exact answer, a closed form's branch): its output
    is then the seeds themselves, slot 0 converged, no iteration (as :func:`_one_by_one` returns)."""
    placement = robot.oracle.placement
    for b in range(len(q)):
        row = task64.row64(b)
        M, _ = placement(q[b])
        e, _ = row.residual(M)
        if not _stops(cfg, *row.errors(M, e), float(e @ e), 0, True):
            return False
    return True


def _stops(cfg: SolveConfig, pos_err: float, rot_err: float, cost: float, polished: int, accepted: bool) -> bool:
    """Whether one converged seed of a full-pose target stops (:func:`~batchik.solver.step.polish_done`);
    False for a seed not converged."""
    if not within(pos_err, rot_err, *converge_tolerances(cfg), True):
        return False
    return bool(polish_done(cost, polished, accepted, cfg.refine_iters if cfg.refine else 0))


def _run_seed(oracle, row, q: np.ndarray, cfg: SolveConfig, lo: np.ndarray, hi: np.ndarray, budget: int,
              first: bool):
    """One seed's LM on one target (the iteration of :func:`pinocchio_lm`): returns its last
    ``q (dof,)``, ``pos_err``, ``rot_err``, whether it converged, and the iterations it ran. The
    target's ``first`` seed may stall before its first step; a later one steps once first."""
    ptol, rtol = converge_tolerances(cfg)
    q = np.array(q, dtype=np.float64)
    M, _ = oracle.placement(q)  # the Jacobian only once a step is taken: an exact seed needs none
    e, Je = row.residual(M)
    cost = float(e @ e)
    lam, patience, polished, accepted, it = cfg.init_damping, 0, -1, True, 0
    while True:
        pe, re = row.errors(M, e)
        conv = within(pe, re, ptol, rtol, True)  # (a full pose: its rotation judged)
        if conv:
            polished += 1
            if _stops(cfg, pe, re, cost, polished, accepted):
                break
        elif (it or first) and (stalled_scalar(patience, lam, cost, cfg.max_damping)
                                or (cfg.restarts and it >= cfg.attempt_iters)):
            break  # (a later seed takes a step first, as the batched LM's restarts do: the budget shrinks)
        if it >= budget:
            break
        it += 1
        if Je is None:
            M, J = oracle.placement(q, jacobian=True)
            e, Je = row.residual(M, J)
        q_t = lm_trial64(Je, e, lam, cost, q, lo, hi, cfg.max_step)
        M_t, J_t = oracle.placement(q_t, jacobian=True)
        e_t, Je_t = row.residual(M_t, J_t)
        cost_t = float(e_t @ e_t)
        accepted, lam, patience = trial_verdict_scalar(cost, cost_t, lam, patience)
        if accepted:
            q, M, e, Je, cost = q_t, M_t, e_t, Je_t, cost_t
    return q, pe, re, conv, it
