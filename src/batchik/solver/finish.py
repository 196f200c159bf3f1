"""Polish and judge: the last stage of every solve, shared by ``solve()``, ``solve_path``'s retries
and ``distinct_solutions``; and the one place where Pinocchio's verdict becomes an :class:`IKResult`.

Candidates are clipped into the joint limits, polished by the Pinocchio float64 refine (when
``cfg.refine``), rounded to the output dtype so that they stay inside the exact limits (continuous
joints wrapped to ``(-pi, pi]``), and judged by Pinocchio in float64 on exactly the returned values
(:func:`polish_and_judge`). :func:`finish` ranks an engine's seeds, judges the best (and the next
ones where it fails) and builds the result (:func:`make_result`); :func:`exact_result` does it for
the closed form's exact answers, :func:`merge_rows` takes a second pass's rows into a result, and
:func:`on_robot` turns a result on a floating base's solver variables into the robot's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import fields, replace
from typing import TYPE_CHECKING

import numpy as np
import torch
from numba import njit

from ..diagnostics import near_singular
from ..host import NUMPY_DTYPES, from_host, host
from ..kinematics import base_pose7, jacobian
from ..robots import Robot, wrap_continuous
from ..tasks import FrameTask
from ..tasks.collision import CollisionTask, collision_score
from .config import SolveConfig
from .finish_pool import FINISH_MIN_ROWS, finish_workers, slice_bounds
from .pinocchio_lm import PINOCCHIO_MAX_TARGETS
from .result import IKResult, Later, once

if TYPE_CHECKING:
    from ..oracle import Judgement
    from .lm import LMOutput

__all__ = ["polish_and_judge", "finish_rows", "mesh_check", "finish", "make_result", "exact_result", "merge_rows",
           "on_robot", "ranked_seeds"]


def polish_and_judge(
    robot: Robot,
    q: torch.Tensor | np.ndarray,
    targets64: torch.Tensor | np.ndarray | FrameTask,
    cfg: SolveConfig,
    *,
    dtype: torch.dtype | None = None,
    timings: dict[str, float] | None = None,
    collision: CollisionTask | None = None,
    distances: bool = False,
    polished: bool = False,
    jacobian: bool = False,
) -> tuple[torch.Tensor, Judgement]:
    """Clip, polish (if ``cfg.refine``), round inside the limits and judge ``n`` candidates.

    Args:
        robot: the robot the candidates belong to.
        q: ``(n, dof)`` candidate configurations [rad, m], any float dtype and device.
        targets64: the frame task of the ``n`` targets (``batchik.tasks``), or ``(n, 4, 4)`` target
            poses of the end frame in the base frame [m] for a full pose (position only when
            ``cfg.rot_weight == 0``).
        cfg: the solve's settings: ``refine``, ``refine_iters``, ``pos_weight``, ``rot_weight``
            for the polish; ``pos_tol``, ``rot_tol`` for the verdict.
        dtype: of the returned ``q`` (default the robot's dtype); ``torch.float64`` keeps the
            polish's full precision.
        timings: if given, its ``"refine"`` and ``"judge"`` entries [s] are increased by the time
            spent clipping, polishing and rounding, and judging.
        collision: the collision task of the ``n`` problems (``batchik.tasks.collision``): the
            verdict then also judges collisions on the real meshes (:meth:`batchik.Oracle.collisions`)
            and ``success`` requires them clear; ``distances`` adds ``min_distance``.
        polished: the candidates were polished in float64 already (the per-target Pinocchio LM
            runs the polish's iterations itself): no refine.
        jacobian: the verdict also carries the Jacobians at ``q_out`` (``Judgement.jacobian``).

    Returns:
        ``q_out (n, dof)`` on the CPU in ``dtype``, inside ``robot.lower64``/``robot.upper64``,
        continuous joints wrapped; and Pinocchio's :class:`batchik.Judgement` of exactly ``q_out``.
    """
    t0 = time.perf_counter()
    if isinstance(q, torch.Tensor):
        q = q.detach().double().cpu().numpy()
    if isinstance(targets64, torch.Tensor):
        targets64 = targets64.detach().double().cpu().numpy()
    n = len(q)
    workers = 1 if n < 2 or (cfg.finish_workers is None and n < FINISH_MIN_ROWS) else finish_workers(
        cfg.finish_workers, n)
    if workers > 1:
        pool = robot.oracle.finish_pool()
        if cfg.finish_workers is None and not pool.ready(workers - 1):
            workers = 1  # (the automatic choice never waits for workers to start: this finish is the caller's)
    if workers == 1:
        q_out, verdict, t_refine, t_judge = finish_rows(robot, q, targets64, cfg, dtype, collision, distances,
                                                        polished, jacobian)
    else:
        task = robot.oracle.task(targets64, rot_weight=cfg.rot_weight, pos_weight=cfg.pos_weight)
        jobs = []
        for a, b in slice_bounds(n, workers):
            rows = torch.arange(a, b)
            part = None if collision is None else collision.take(rows.to(collision.world_row.device))
            jobs.append((q[a:b], task.take(rows), cfg, dtype or robot.dtype, part, distances, polished, jacobian))
        keep = () if collision is None else tuple(x for x in (collision.model, collision.world) if x is not None)
        parts = pool.run(robot, finish_rows, jobs, keep)
        q_out = torch.cat([p[0] for p in parts])
        first = parts[0][1]  # (a Judgement: its class read from it, Pinocchio's import left to the oracle)
        verdict = type(first)(*(None if getattr(first, f.name) is None else
                                np.concatenate([getattr(p[1], f.name) for p in parts]) for f in fields(first)))
        # The wall time, split as the slices spent it (the workers' own clocks).
        spent_refine, spent_judge = sum(p[2] for p in parts), sum(p[3] for p in parts)
        wall = time.perf_counter() - t0
        t_refine = wall * spent_refine / max(spent_refine + spent_judge, 1e-12)
        t_judge = wall - t_refine
    if timings is not None:
        timings["refine"] = timings.get("refine", 0.0) + t_refine
        timings["judge"] = timings.get("judge", 0.0) + t_judge
    return q_out, verdict


def finish_rows(
    robot: Robot, q: np.ndarray, targets64: np.ndarray | FrameTask, cfg: SolveConfig, dtype: torch.dtype | None,
    collision: CollisionTask | None, distances: bool, polished: bool, jacobian: bool,
) -> tuple[torch.Tensor, Judgement, float, float]:
    """:func:`polish_and_judge`'s work on rows ``q (n, dof)`` (float64 numpy) in this process, the
    same for every row wherever it runs (a finish worker runs it on its slice of the rows): ``q_out``,
    the verdict and the seconds spent clipping, polishing and rounding, and judging."""
    t0 = time.perf_counter()
    oracle = robot.oracle
    task = oracle.task(targets64, rot_weight=cfg.rot_weight, pos_weight=cfg.pos_weight)
    # Clipped into the limits and wrapped once, by clipped_inside (a continuous joint, any angle as the
    # engine left it, has infinite limits: the clip leaves it to the wrap); a polish starts from the
    # clipped, wrapped angles (np.clip's wrapper costs more).
    if cfg.refine and not polished:
        lo, hi = robot.limits64
        q = oracle.refine(robot.wrap_host(np.minimum(np.maximum(q, lo), hi)), task, max_iters=cfg.refine_iters)
    q_out, q_judged = robot.clipped_inside_judged(q, dtype)  # (and its float64 values, from the same pass)
    t1 = time.perf_counter()
    verdict = oracle.judge(q_judged, task, cfg.pos_tol, task.rot_tol(cfg.rot_tol), jacobian=jacobian)
    if collision is not None:
        free, dist = oracle.collisions(q_judged, collision, distances=distances)
        verdict = replace(verdict, success=verdict.success & free, collision_free=free, min_distance=dist)
    return q_out, verdict, t1 - t0, time.perf_counter() - t1


def mesh_check(robot: Robot, collision: CollisionTask):
    """The ``verify`` callback of :func:`batchik.solver.lm.lm_solve` for the problems of
    ``collision``: ``(rows (n,), q (n, dof)) -> (n,)`` bool, clear on the real meshes (the oracle's
    :meth:`~batchik.Oracle.collisions`, Pinocchio + coal)."""

    def check(rows: torch.Tensor, q: torch.Tensor) -> np.ndarray:
        return robot.oracle.collisions(q.double().cpu().numpy(), collision.take(rows))[0]

    return check


def finish(
    robot, task64: FrameTask, lm: LMOutput, cfg: SolveConfig, t_start: float, t_iter: float, seed_cost=None,
    collision=None, distances: bool = False,
) -> IKResult:
    """The :class:`IKResult` of an engine's output ``lm`` (``(B, S)`` seed slots): each target's seeds
    ranked, the best polished and judged by Pinocchio in float64, the next ones where it fails
    (``cfg.fallback_seeds``; every seed with a collision task, whose clear one may be any); every
    seed judged too with ``cfg.judge_all_seeds``. ``seed_cost (B, S)``: the costs, which pick among
    the converged seeds; ``collision``: the collision task of the ``B`` targets, judged on the meshes
    (``distances``: with coal's distances). ``t_start``, ``t_iter``: when the solve and its iterating ended."""
    all_q64 = lm.on_host("q")  # (a host engine's own arrays: finish makes no tensor of them)
    B, S, dof = all_q64.shape
    task64 = task64.to(torch.float64, "cpu")

    def score(pe, re):
        return task64.score(pe, re, cfg.pos_tol, cfg.rot_tol)

    def verdict_score(pe, re, rows):  # Pinocchio's errors of task64's rows: (n,), or (n, F) for several frames
        if pe.ndim == 2:  # (the frame mask's rows too)
            return task64.take(torch.as_tensor(rows)).frame_score(pe, re, cfg.pos_tol, cfg.rot_tol)
        return score(pe, re)

    # The seeds' ranking (B, S), best first, on the host (a few targets' in microseconds): the seeds
    # within tolerance first, in slot order (the user's seeds, then the closed form's branches, as the
    # per-target engine stops at its first converged seed: among exact answers the working dtype's
    # errors are rounding noise, and ranking by them would jump between branches as a target moves);
    # with costs, the cheapest of those first. Then the others by score.
    pe, re = lm.on_host("pos_err"), lm.on_host("rot_err")
    if collision is None and pe.dtype == re.dtype == np.float64 and type(task64).score is FrameTask.score:
        # (the host engines' float64 errors: the score and the order in one compiled pass)
        score_all, order = ranked_seeds(pe, re, cfg.pos_tol, task64.rot_tol(cfg.rot_tol))
        pose_all = score_all
    else:
        score_all = pose_all = score(pe, re)
        if collision is not None:
            score_all = collision_score(torch.from_numpy(score_all), lm.depth.detach().cpu().double()).numpy()
        order = np.argsort(np.where(score_all <= 1, 0.0, score_all), axis=1, kind="stable")
    if seed_cost is not None:
        key = np.where(score_all <= 1, seed_cost.detach().cpu().double().numpy(), np.inf)
        order = np.take_along_axis(order, np.argsort(np.take_along_axis(key, order, 1), axis=1, kind="stable"), 1)
    # Each seed's q as the engine left it: the polish wraps the candidates it takes; the result's
    # all_q, wrapped, is computed where it is read (a one-target solve's three torch operations).
    if all_q64.dtype != np.float64:  # (the torch engines' working dtype)
        all_q64 = all_q64.astype(np.float64)
    all_q = Later(lambda: _seeds_q(robot, lm.q))

    spent = {"refine": 0.0, "judge": 0.0}
    # A few targets' near_singular from the Jacobians of the judge's own Pinocchio pass (cheaper than
    # batchik's batched Jacobian there; rotating the axes leaves the singular values), at the answers
    # chosen, when it is read.
    judge_jacobian = robot.serial and B <= PINOCCHIO_MAX_TARGETS

    def polish(rows: np.ndarray, rank: int):
        seed = order[rows, rank]
        q_out, verdict = polish_and_judge(
            robot, all_q64[rows, seed], task64 if len(rows) == B else task64.take(torch.as_tensor(rows)), cfg,
            timings=spent,
            collision=None if collision is None else collision.take(torch.as_tensor(rows, device=robot.device)),
            distances=distances, polished=lm.polished,
        )
        return seed, q_out, verdict

    if B == 1 and collision is None:  # (one row: polish_and_judge's own work, without its slices' bookkeeping)
        seed = order[:, 0]
        s = int(seed[0])
        q_out, v, spent["refine"], spent["judge"] = finish_rows(robot, all_q64[0, s:s + 1], task64, cfg, None, None,
                                                                distances, lm.polished, False)
    else:
        seed, q_out, v = polish(np.arange(B), 0)
    # (The first verdict's arrays and q_out are this call's own, updated in place below: no copies.)
    seed_index, q_best = seed, q_out
    pos_err, rot_err, within, success = v.pos_err, v.rot_err, v.within_limits, v.success
    free, dist = v.collision_free, v.min_distance
    # A best seed that fails in float64 (rare) gives way to the next-best ones.
    # With collisions judged, every seed is a candidate: another solution may be the clear one.
    for rank in range(1, S if collision is not None else min(S, 1 + cfg.fallback_seeds)):
        if np.count_nonzero(success) == B:  # (every target's first candidate, as most calls: no index
            # arrays; ndarray.all()'s wrapper costs a one-target solve ~1.5 us)
            break
        failed = np.nonzero(~success)[0]
        if collision is not None and lm.polished:
            # Where the answer so far is within the tolerances and only collides, a candidate is
            # another solution: a polished float64 slot outside the tolerances cannot be one.
            within_tol = verdict_score(pos_err[failed], rot_err[failed], failed) <= 1
            failed = failed[~within_tol | (pose_all[failed, order[failed, rank]] <= 1)]
            if len(failed) == 0:
                continue
        s2, q2, v2 = polish(failed, rank)
        before = verdict_score(pos_err[failed], rot_err[failed], failed)
        better = v2.success | (verdict_score(v2.pos_err, v2.rot_err, failed) < before)
        take = failed[better]
        seed_index[take] = s2[better]
        q_best[torch.as_tensor(take)] = q2[torch.as_tensor(np.nonzero(better)[0])]
        pos_err[take], rot_err[take] = v2.pos_err[better], v2.rot_err[better]
        within[take], success[take] = v2.within_limits[better], v2.success[better]
        if free is not None:
            free[take] = v2.collision_free[better]
        if dist is not None:
            dist[take] = v2.min_distance[better]

    all_success = None
    if cfg.judge_all_seeds:
        t_all = time.perf_counter()  # every seed as it is (no polish), all of it judging time
        every = task64.take(torch.arange(B).repeat_interleave(S))
        # all_q becomes the judged copy (clipped into the exact limits, rounded inside them): the
        # verdict is on exactly the returned values, not on a neighbour a float32 ulp away.
        all_q, vj = polish_and_judge(
            robot, all_q64.reshape(-1, dof), every, replace(cfg, refine=False),
            collision=None if collision is None else collision.take(
                torch.arange(B, device=robot.device).repeat_interleave(S)),
        )
        all_q = all_q.reshape(B, S, dof)
        all_success = torch.as_tensor(vj.success.reshape(B, S), device=robot.device)
        spent["judge"] += time.perf_counter() - t_all
    timings = {"iterate": t_iter - t_start, "refine": spent["refine"], "judge": spent["judge"]}
    # (The engine's iterations and converged flags as tensors where the result's fields are read.)
    return make_result(robot, task64, cfg, q_best, success, pos_err, rot_err, within, Later(lambda: lm.iterations),
                   seed_index, all_q, Later(lambda: lm.converged), all_success, timings, t_start,
                   judged_jacobian(robot, q_best) if judge_jacobian else None, free, dist, collision)


def ranked_seeds(pos_err: np.ndarray, rot_err: np.ndarray, pos_tol: float, rot_tol: float | None):
    """:func:`finish`'s ranking of the seeds of float64 errors ``(B, S)``: ``tolerance_score`` ``(B, S)``
    and ``np.argsort(np.where(score <= 1, 0, score), axis=1, kind="stable")`` (NaN last), in one
    compiled pass (numpy's four operations cost a one-target solve ~3 us); the tests hold it equal to
    that rule."""
    return _ranked_kernel(np.ascontiguousarray(pos_err, dtype=np.float64),
                          np.ascontiguousarray(rot_err, dtype=np.float64), float(pos_tol),
                          -1.0 if rot_tol is None else float(rot_tol))


@njit(cache=True, nogil=True)
def _ranked_kernel(pos_err, rot_err, pos_tol, rot_tol):
    """:func:`ranked_seeds`: ``max(pos_err / pos_tol, rot_err / rot_tol)`` (the position term alone
    where ``rot_tol < 0``; NaN where either is, as ``np.maximum``), and each row's stable insertion
    sort of the keys (the score, 0 where it is <= 1; NaN after every number)."""
    B, S = pos_err.shape
    score = np.empty((B, S))
    order = np.empty((B, S), dtype=np.int64)
    key = np.empty(S)
    for b in range(B):
        for s in range(S):
            v = pos_err[b, s] / pos_tol
            if rot_tol >= 0:
                r = rot_err[b, s] / rot_tol
                if v != v or r != r:
                    v = np.nan
                elif r > v:
                    v = r
            score[b, s] = v
            key[s] = 0.0 if v <= 1 else v
            k = s
            while k > 0:
                prev = key[order[b, k - 1]]
                if not (key[s] < prev or (prev != prev and key[s] == key[s])):
                    break
                order[b, k] = order[b, k - 1]
                k -= 1
            order[b, k] = s
    return score, order


def make_result(robot, task64: FrameTask, cfg: SolveConfig, q: torch.Tensor, success: np.ndarray, pos_err: np.ndarray,
            rot_err: np.ndarray, within: np.ndarray, iterations: torch.Tensor | Later, seed_index: np.ndarray,
            all_q: torch.Tensor, all_converged: torch.Tensor, all_success: torch.Tensor | None, timings: dict,
            t_start: float, J: np.ndarray | None = None, free: np.ndarray | None = None, dist: np.ndarray | None = None,
            collision=None, frames: tuple[str, ...] = ()) -> IKResult:
    """The :class:`IKResult` of a solve's chosen answers (Pinocchio's verdict on them: ``success``,
    ``pos_err``, ``rot_err``, ``within``, ``free``, ``dist`` numpy ``(B,)``; ``J`` their Jacobians, or a
    function giving them (:func:`judged_jacobian`), for ``near_singular``), on the robot's device;
    ``timings`` gets its ``"total"``. ``frames``: the end frames of a whole-body robot (``IKResult.frames``)."""
    dev = robot.device
    timings["total"] = time.perf_counter() - t_start
    q = q if q.device == dev else q.to(dev)  # (a no-op .to() costs a one-target solve 0.7 us, twice)
    if J is None and robot.serial and q.device.type == "cpu":
        # The host's Cholesky test of J J^T (near_singular given J) flags as svdvals does at a
        # seventh of its cost (10,000 Kinova targets: 10 against 70 ms, the Jacobians included); the
        # Jacobians where it is read, at a copy of q as it is now (a caller may change q in place).
        # (A numpy copy: a third of torch's detach, cast and clone.)
        J = lambda q_now=q.detach().numpy().copy(): jacobian(robot, torch.from_numpy(q_now).to(robot.dtype))  # noqa: E731
    singular = None
    if robot.serial:  # (computed where read, from what it reads now: the Jacobians are q's own)
        singular = Later(lambda: near_singular(robot, q, J=J() if callable(J) else J))
    if type(all_q) is Later:  # (computed where read, in the robot's dtype on its device)
        pass
    elif all_q.dtype != robot.dtype:  # (the per-target LM's are float64; the exact answers' on the host)
        all_q = Later(lambda given=all_q: _in_robot_dtype(robot, given))
    elif all_q.device != dev:
        all_q = all_q.to(dev)
    if dev.type == "cpu":  # (the host arrays as they are: IKResult makes a deferred field's tensor, their memory, where read)
        tensor = torch.from_numpy
    else:
        tensor = (lambda a: from_host(a, dev))
        pos_err, rot_err, within, seed_index = (tensor(a) for a in (pos_err, rot_err, within, seed_index))
    return IKResult._of(
        q=q,
        success=tensor(success),
        pos_err=pos_err,
        rot_err=rot_err,
        within_limits=within,
        iterations=iterations,
        seed_index=seed_index,
        all_q=all_q,
        all_converged=all_converged,
        all_success=all_success,
        pos_tol=cfg.pos_tol,
        rot_tol=task64.rot_tol(cfg.rot_tol),
        config=cfg,
        timings=timings,
        near_singular=singular,
        task=task64.describe(),
        locked=dict(robot.locked),
        joint_names=robot.joint_names,
        collision_free=None if free is None else tensor(free),
        min_distance=None if dist is None else tensor(dist),
        collision=None if collision is None else collision.describe(),
        frames=frames,
    )


def _seeds_q(robot: Robot, q: torch.Tensor) -> torch.Tensor:
    """``IKResult.all_q`` of an engine's seed slots ``q (B, S, dof)``: continuous joints wrapped, in the
    robot's dtype on its device."""
    q = wrap_continuous(robot, q)
    if q.dtype != robot.dtype:
        return _in_robot_dtype(robot, q)
    return q if q.device == robot.device else q.to(robot.device)


def _in_robot_dtype(robot: Robot, all_q: torch.Tensor) -> torch.Tensor:
    """``all_q (B, S, dof)`` (float64: the per-target LM's, the exact answers') in the robot's dtype on its
    device, wrapped again once rounded: a float64 angle just above -pi becomes float32's -pi, below it."""
    dev = robot.device
    if dev.type == "cpu" and all_q.device.type == "cpu" and not all_q.requires_grad:
        # (numpy's cast rounds as torch's; torch's .to() costs a one-target solve ~3 us)
        all_q = torch.from_numpy(all_q.numpy().astype(NUMPY_DTYPES[robot.dtype]))
    else:
        all_q = all_q.to(dev, robot.dtype)
    return wrap_continuous(robot, all_q)


def judged_jacobian(robot: Robot, q: torch.Tensor):
    """A function giving the Jacobians ``(n, 6, dof)`` of the judge's Pinocchio pass at ``q (n, dof)``
    (a polish's ``q_out``, as :func:`finish_rows` judges it: its float64 values), the same values as the
    judge's ``jacobian=True``: ``make_result``'s ``J``, computed only where ``near_singular`` is read."""
    q64 = host(q).astype(np.float64)  # (a copy: the caller's q may change)
    return lambda: robot.oracle.frames(q64, jacobian=True)[2]


def exact_result(robot: Robot, task64: FrameTask, seeds64: np.ndarray | Callable[[], np.ndarray], q0: np.ndarray,
                 cfg: SolveConfig, t_start: float) -> IKResult | None:
    """The result of exact first seeds (``seeds64 (B, S, dof)`` float64, or the function that gives
    them, called once where a field needs them; ``q0`` their first slot with the continuous joints
    wrapped; ``batchik.solver.engines.exact_answers`` has found them converged): slot 0 judged as
    :func:`finish` would judge the per-target engine's output on them (polished, every other slot's
    seed kept, no iteration); None where Pinocchio rejects one of them."""
    t_iter = time.perf_counter()
    spent = {"refine": 0.0, "judge": 0.0}
    q, v = polish_and_judge(robot, q0, task64, cfg, timings=spent, polished=True)
    if np.count_nonzero(v.success) < len(v.success):
        return None
    B, dev = len(q0), robot.device
    seeds = once(seeds64) if callable(seeds64) else (lambda: seeds64)
    all_q = Later(lambda: _seeds_q(robot, torch.from_numpy(seeds())))
    # (No iteration, slot 0 converged: tensors made where read, as a one-target call's fields mostly are not.)
    iterations = Later(lambda: torch.zeros(B, dtype=torch.long, device=dev))
    converged = Later(lambda: torch.arange(seeds().shape[1], device=dev).expand(B, -1) == 0)
    timings = {"iterate": t_iter - t_start, **spent}
    return make_result(robot, task64, cfg, q, v.success, v.pos_err, v.rot_err, v.within_limits, iterations,
                       np.zeros(B, dtype=np.int64), all_q, converged, None, timings, t_start, judged_jacobian(robot, q))


def on_robot(robot: Robot, result: IKResult, t_start: float) -> IKResult:
    """``result``, a solve's on ``robot.solver_robot`` (for a floating base, the base's six coordinates
    ahead of the joints), as ``robot``'s: ``base_pose`` / ``all_base_pose`` split from ``q`` /
    ``all_q`` (float64: the pose judged, not rounded again, with its gradient), the errors ``(B,)``
    of a single frame, the robot's frames and joint names, the total time."""
    base_pose = all_base_pose = None
    q, all_q = result.q, result.all_q
    if robot.solver_robot is not robot:
        base_pose = base_pose7(q[:, :6].double())
        all_base_pose = base_pose7(all_q[..., :6].double())
        q, all_q = q[:, 6:], all_q[..., 6:]
    errors = {} if robot.frame_dim else {"pos_err": result.pos_err[:, 0], "rot_err": result.rot_err[:, 0]}
    return replace(
        result, q=q, all_q=all_q, base_pose=base_pose, all_base_pose=all_base_pose, frames=robot.frames,
        joint_names=robot.joint_names, **errors,
        timings={**result.timings, "total": time.perf_counter() - t_start},
    )


def merge_rows(result: IKResult, rows: torch.Tensor, sub: IKResult, extra_iterate: float) -> IKResult:
    """``result`` with the targets ``rows`` taken from ``sub`` (a solve of just those) where ``sub``
    succeeded; the iterations add up, and so do the timings."""
    take = sub.success.to(rows.device)
    dst, src = rows[take], torch.nonzero(take)[:, 0]
    out = {}
    for f in ("q", "success", "pos_err", "rot_err", "within_limits", "seed_index", "all_q", "all_converged",
              "all_success", "near_singular", "collision_free", "min_distance"):
        mine, theirs = getattr(result, f), getattr(sub, f)
        if mine is None or theirs is None:
            continue
        mine = mine.clone()
        mine[dst.to(mine.device)] = theirs[src.to(theirs.device)].to(mine.dtype)
        out[f] = mine
    iterations = result.iterations.clone()
    iterations[rows.to(iterations.device)] += sub.iterations.to(iterations.device)
    t, ts = result.timings, sub.timings
    timings = {**t, "iterate": t["iterate"] + extra_iterate, "refine": t["refine"] + ts["refine"],
               "judge": t["judge"] + ts["judge"]}
    return replace(result, **out, iterations=iterations, timings=timings)
