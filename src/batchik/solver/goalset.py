"""Choices a solve makes beyond reaching its targets: one goal of several (:class:`~batchik.problem.GoalSet`),
the solution nearest a reference (:class:`~batchik.problem.Nearest`).

Both are solves of plain task lists (:func:`batchik.solve`), then a choice per row:

* A goal set of ``K`` goals per row is ranked first, cheaply: on a fixed base by each goal's distance
  to the nearest of a few hundred poses of the solver's seed library (the one the seeding looks in: a
  goal far from every pose the robot reaches is unlikely), on a floating base by a short round (one seed, a few
  iterations, no restarts) over every goal. Then the solve's seeds all go to each row's most
  promising goal, and only the rows left unsolved are solved again on their other goals. A short
  round over every goal before the full solve costs far more than the whole solve on a fixed base:
  1,000 Panda rows of 8 goals, 7 of them out of reach, 1.2 s for the short round (the closed form
  and the LM give up slowly on a target out of reach) against 0.03 s for the 1,000 reachable ones
  alone (benchmarks/bench_goalset.py measures the scheme).
* A nearest task judges every seed (``judge_all_seeds``, ``stop_when_solved`` off for the solve),
  picks among a row's successes the one nearest the reference by the Euclidean norm of
  ``Robot.joint_difference`` (continuous joints wrapped), and polishes and judges it by a solve of
  one seed started there (no restarts, no costs: it stays on its branch).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import torch

from ..errors import InputError, InputTypeError
from ..problem import Bounds, FrameTask, GoalSet, LimitMargin, Nearest, Obstacles, Posture, Task, to_arguments
from .result import IKResult

__all__ = ["chooses", "solve_choosing", "goal_ranking"]

_SHORT_ROUND = {"seeds_per_target": 1, "restarts": False, "max_iters": 10, "fallback_seeds": 0}
"""The settings of the floating base's ranking round over every goal."""

_SCREEN_POSES = 256
"""Library poses the fixed-base ranking of goals compares each goal with."""

_ROW_FIELDS = ("q", "success", "pos_err", "rot_err", "within_limits", "seed_index", "all_q", "all_converged",
               "all_success", "near_singular", "collision_free", "min_distance", "base_pose", "all_base_pose")
"""The per-row fields of an ``IKResult`` (first dimension ``B``)."""


def chooses(tasks) -> bool:
    """Whether the task list holds a :class:`GoalSet` or a :class:`Nearest` (solved here)."""
    return any(isinstance(t, (GoalSet, Nearest)) for t in tasks)


def solve_choosing(robot, tasks, config=None, *, initial_q=None, generator=None, differentiable: bool = False,
                   locked=None, min_distance: bool = False, initial_base_pose=None, given=None, solve=None,
                   **settings) -> IKResult:
    """:func:`batchik.solve` of a task list with a :class:`GoalSet` or a :class:`Nearest` (see the
    module's docstring); the arguments are ``solve``'s. The result is reported as the task list's
    (frames in the task order, the goal set's frame where the goal set stands); with a goal set,
    ``IKResult.goal_index``. ``solve`` is :func:`batchik.solve` (passed in by it: the pipeline
    imports this module, not the other way round)."""
    tasks = list(tasks)
    sets = [i for i, t in enumerate(tasks) if isinstance(t, GoalSet)]
    near = [i for i, t in enumerate(tasks) if isinstance(t, Nearest)]
    for kind, found in (("GoalSet", sets), ("Nearest", near)):
        if len(found) > 1:
            raise InputError(f"tasks[{found[1]}]: a second {kind} task (tasks[{found[0]}] is one); give one",
                             argument=f"tasks[{found[1]}]")
    if sets and near:
        raise InputError(f"tasks[{near[0]}]: a Nearest task beside a GoalSet (tasks[{sets[0]}]) is not supported: "
                         "the nearest solution is chosen among one target's", argument=f"tasks[{near[0]}]")
    if differentiable:
        what = "GoalSet" if sets else "Nearest"
        raise InputError(f"differentiable: not supported with a {what} task (the answer is a choice, not a "
                         "smooth function of the targets)", argument="differentiable")
    for i, t in enumerate(tasks):
        if not isinstance(t, Task):
            raise InputTypeError(f"tasks[{i}]: expected a task (Pose, Position, FreeAxis, Bounds, GoalSet, Nearest, "
                                 f"SelfCollision, Obstacles, Posture, LimitMargin), got {type(t).__name__}",
                                 argument=f"tasks[{i}]")
    common = dict(generator=generator, locked=locked, min_distance=min_distance, **(given or {}))

    def run(task_list, q0=None, base0=None, **extra):
        return solve(robot, task_list, config, initial_q=q0, initial_base_pose=base0, **common,
                     **{**settings, **extra})

    t0 = time.perf_counter()
    if sets:
        res = _goal_set(robot, tasks, sets[0], run, config, settings, locked, initial_q, initial_base_pose)
    else:
        res = _nearest(robot, tasks, near[0], run, locked, initial_q, initial_base_pose)
    return replace(res, timings={**res.timings, "total": time.perf_counter() - t0})


# ----- goal sets ------------------------------------------------------------------------------------------


def _goal_set(robot, tasks, at: int, run, config, settings, locked, initial_q, initial_base_pose) -> IKResult:
    gs: GoalSet = tasks[at]
    B, K = gs.rows, gs.goals
    everything = np.arange(B)
    rank = goal_ranking(robot, tasks, at, config, settings, locked, run)  # (B, K) best first
    first = rank[:, 0]
    res = run(_with_goals(tasks, at, everything, first), _take(initial_q, everything),
              _take(initial_base_pose, everything))
    goal = np.where(res.success.cpu().numpy(), first, -1)
    unsolved = np.nonzero(goal < 0)[0]
    if len(unsolved) and K > 1:
        # The rows left: every other goal of theirs, the solve's seeds each (as a solve of those
        # targets would); of the goals reached, the one of least error over the tolerances.
        rows = np.repeat(unsolved, K - 1)
        goals = rank[unsolved, 1:].reshape(-1)
        more = run(_with_goals(tasks, at, rows, goals), _take(initial_q, rows), _take(initial_base_pose, rows))
        ok = more.success.cpu().numpy().reshape(len(unsolved), K - 1)
        score = np.where(ok, _score(more).reshape(len(unsolved), K - 1), np.inf)
        pick = score.argmin(1)
        won = ok.any(1)
        src = np.arange(len(unsolved)) * (K - 1) + pick
        res = _merge(res, unsolved[won], more, src[won])
        goal[unsolved[won]] = goals[src[won]]
    return replace(res, goal_index=torch.as_tensor(goal, dtype=torch.int64, device=res.q.device))


def goal_ranking(robot, tasks, at: int, config=None, settings=None, locked=None, run=None) -> np.ndarray:
    """``(B, K)`` the goals of the goal set ``tasks[at]`` of each row, most promising first: on a fixed
    base by the distance of each goal to the nearest of the first ``_SCREEN_POSES`` end-frame poses
    of the solver's seed library (``|dp|^2 + (0.3 m/rad)^2 (3 - tr(R_g^T R_l))``, the position's alone
    for a position or free-axis goal), on a floating base by the errors of a short round over every goal
    (``run``: the solve of a task list, given by :func:`solve_choosing`)."""
    from .config import SolveConfig
    from .seeding import ROT_SCALE

    gs: GoalSet = tasks[at]
    B, K = gs.rows, gs.goals
    if K == 1:
        return np.zeros((B, 1), dtype=np.int64)
    single = to_arguments(robot, [gs.frame_task([0], [0])], locked=locked).robot  # the goal frame's robot
    if not single.floating:
        size = (settings or {}).get("library_size", (config or SolveConfig()).library_size)
        _, p_l, r_l = single.oracle.seed_library(size)
        # |dp|^2 + s^2 (3 - tr(R_g^T R_l)) is the squared Euclidean distance of [p, s r / sqrt 2]
        # (r: the rotation flattened, |R_g - R_l|_F^2 = 6 - 2 tr): a k-d tree's nearest neighbour,
        # with no thread pool to wake between solves (a BLAS product of the same size costs 3x
        # right after one); a few hundred library poses (random configurations, any of them a fair
        # draw) tell a goal in reach from one out of it.
        from scipy.spatial import cKDTree

        T = gs.targets.numpy()
        x, x_l = T[..., :3, 3].reshape(B * K, 3), p_l[:_SCREEN_POSES].numpy()
        if gs.kind == "pose":
            c = ROT_SCALE / math.sqrt(2)
            x = np.concatenate([x, c * T[..., :3, :3].reshape(B * K, 9)], 1)
            x_l = np.concatenate([x_l, c * r_l[:_SCREEN_POSES].numpy()], 1)
        d, _ = cKDTree(x_l).query(x, k=1)
        return np.argsort(d.reshape(B, K), axis=1, kind="stable")
    every = np.repeat(np.arange(B), K)
    short = run(_with_goals(tasks, at, every, np.tile(np.arange(K), B)), **_SHORT_ROUND)
    score = np.where(short.success.cpu().numpy(), -1.0, _score(short)).reshape(B, K)
    return np.argsort(score, axis=1, kind="stable")


def _score(res: IKResult) -> np.ndarray:
    """``(B,)`` the largest error over its tolerance of each row's answer, over its frames."""
    pe = res.pos_err.double().cpu().numpy() / res.pos_tol
    s = pe if res.rot_tol is None else np.maximum(pe, res.rot_err.double().cpu().numpy() / res.rot_tol)
    return s.reshape(len(s), -1).max(1)


def _with_goals(tasks, at: int, rows: np.ndarray, goals: np.ndarray) -> list:
    """The task list of rows ``rows`` (the other tasks' rows taken), the goal set replaced by the frame
    task of goals ``goals``."""
    out = []
    for i, t in enumerate(tasks):
        out.append(t.frame_task(rows, goals) if i == at else _rows_of(i, t, rows, tasks[at].rows))
    return out


def _rows_of(i: int, task: Task, rows: np.ndarray, B: int | None = None) -> Task:
    """``task`` for the rows ``rows`` of the problem (a frame task's targets, mask, per-row boxes; the
    per-row targets ``(B, ...)`` of a task on several frames or the whole robot)."""
    if not isinstance(task, FrameTask) and getattr(task, "targets", None) is not None and B is not None:
        t = task.targets
        if np.ndim(t) >= 2 and np.shape(t)[0] == B:
            return replace(task, targets=_take(t, rows))
        return task
    if isinstance(task, FrameTask):
        changes = {"targets": _take(task.targets, rows)}
        if task.mask is not None:
            changes["mask"] = task.mask[rows]
        if isinstance(task, Bounds):
            for name in ("pos_bounds", "rot_bounds"):
                box = getattr(task, name)
                if box is not None and box[0].ndim == 2:
                    changes[name] = tuple(b[rows] for b in box)
        return replace(task, **changes)
    if isinstance(task, Obstacles) and task.world.rows > 1:
        raise InputError(f"tasks[{i}]: a world per row beside a GoalSet is not supported; give one world for "
                         "every row", argument=f"tasks[{i}]")
    return task


def _take(value, rows: np.ndarray):
    """Rows ``rows`` of a tensor or array (None stays None)."""
    if value is None:
        return None
    if isinstance(value, torch.Tensor):
        return value[torch.as_tensor(rows, device=value.device)]
    return np.asarray(value)[rows]


def _merge(res: IKResult, dst: np.ndarray, other: IKResult, src: np.ndarray) -> IKResult:
    """``res`` with its rows ``dst`` taken from ``other``'s rows ``src`` (iterations and timings added)."""
    out = {}
    for name in _ROW_FIELDS:
        mine, theirs = getattr(res, name), getattr(other, name)
        if mine is None or theirs is None:
            continue
        mine = mine.clone()
        mine[torch.as_tensor(dst, device=mine.device)] = theirs[torch.as_tensor(src, device=theirs.device)].to(mine.dtype)
        out[name] = mine
    iterations = res.iterations.clone()
    iterations[torch.as_tensor(dst, device=iterations.device)] += other.iterations[
        torch.as_tensor(src, device=other.iterations.device)].to(iterations.device)
    timings = {k: v + other.timings.get(k, 0.0) for k, v in res.timings.items()}
    return replace(res, **out, iterations=iterations, timings=timings)


# ----- the nearest solution -------------------------------------------------------------------------------


def _nearest(robot, tasks, at: int, run, locked, initial_q, initial_base_pose) -> IKResult:
    nt: Nearest = tasks[at]
    plain = [t for i, t in enumerate(tasks) if i != at]
    args = to_arguments(robot, plain, locked=locked)  # the robot solved on: its variables are q's columns
    solver, B = args.robot, _rows(plain)
    ref = _reference(robot, solver, nt, B, at)  # (B, d) in the solver's variables, float64
    extra: list = []
    shared = nt.q.ndim == 1 or bool((nt.q == nt.q[:1]).all())
    if nt.weight > 0 and shared and not solver.floating:  # (costs take one reference; none with a floating base)
        full = nt.q if nt.q.ndim == 1 else nt.q[0]
        extra = [Posture(full, weight=nt.weight)]
    q0 = initial_q
    if nt.weight > 0 and q0 is None:  # each row's reference is its first seed
        lo, hi = solver.limits64
        q0 = torch.as_tensor(np.clip(ref, lo, hi), dtype=solver.dtype, device=solver.device)
    res = run(plain + extra, q0, initial_base_pose, judge_all_seeds=True, stop_when_solved=False)
    dev = res.q.device
    all_q = res.all_q.double().cpu()  # (B, S, d)
    ref_t = torch.from_numpy(ref)
    cand = torch.cat([res.q.double().cpu()[:, None], all_q], 1)  # candidate 0: the solve's own answer
    ok = torch.cat([res.success.cpu()[:, None], res.all_success.cpu()], 1)
    dist = solver.joint_difference(cand, ref_t[:, None]).norm(dim=-1)
    pick = torch.where(ok, dist, torch.inf).argmin(1)
    moved = np.nonzero(((pick > 0) & ok.any(1)).numpy())[0]  # rows whose nearest success is another seed
    if not len(moved):
        return res
    slot = (pick[moved] - 1).numpy()
    # Polished and judged by a solve that starts there: the LM stops on the converged seed at once
    # (or takes a few steps on its branch); no restarts and no costs, which could leave the branch.
    bare = [_rows_of(i, t, moved, B) for i, t in enumerate(plain) if not isinstance(t, (Posture, LimitMargin))]
    base0 = None if res.all_base_pose is None else res.all_base_pose[torch.as_tensor(moved), torch.as_tensor(slot)]
    again = run(bare, all_q[moved, slot].to(solver.dtype).to(dev), base0, seeds_per_target=1, restarts=False,
                judge_all_seeds=False, stop_when_solved=True)
    good = again.success.cpu().numpy()
    out = _merge(res, moved[good], again, np.nonzero(good)[0])
    seed_index = out.seed_index.clone()
    seed_index[torch.as_tensor(moved[good], device=seed_index.device)] = torch.as_tensor(
        slot[good], device=seed_index.device, dtype=seed_index.dtype)
    # (all_q, all_success stay the main solve's: the seeds the choice was made among)
    keep = {n: getattr(res, n) for n in ("all_q", "all_success", "all_converged", "all_base_pose")}
    iterations = res.iterations  # the polish's steps are not the solve's iterations
    return replace(out, seed_index=seed_index, iterations=iterations, **keep)


def _rows(tasks) -> int:
    """``B`` of a task list: its frame tasks' (``to_arguments`` has checked that they agree)."""
    B = next((t.rows for t in tasks if isinstance(t, FrameTask)), None)
    if B is None:
        raise InputError("tasks: a Nearest task needs a frame task (Pose, Position, FreeAxis, Bounds) beside it",
                         argument="tasks")
    return B


def _reference(robot, solver, nt: Nearest, B: int, at: int) -> np.ndarray:
    """``(B, d)`` float64: ``nt.q`` (in ``robot.joint_names`` order) in ``solver``'s variables."""
    q = nt.q
    if q.shape[-1] != robot.dof or (q.ndim == 2 and q.shape[0] != B):
        want = f"({B}, {robot.dof}) or ({robot.dof},)"
        raise InputError(f"tasks[{at}]: Nearest.q: expected {want} values for {robot.name}'s joints "
                         f"{list(robot.joint_names)}, got shape {q.shape}", argument=f"tasks[{at}].q")
    q = np.broadcast_to(q, (B, robot.dof))
    cols = [robot.joint_names.index(n) for n in solver.joint_names]
    return np.ascontiguousarray(q[:, cols], dtype=np.float64)
