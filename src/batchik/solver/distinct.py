"""Every distinct solution a multi-start solve found, each polished and judged by Pinocchio in float64.

A solve with ``S`` seeds per target ends with ``S`` candidate configurations per target
(``IKResult.all_q``). For multi-modal datasets each seed's candidate is polished by the oracle in
float64, judged on the problem the solve had (its tolerances, its target kind and, where it checked
collisions, its collision task on the real meshes), and the successful ones are deduplicated by
joint-space distance (continuous joints compared modulo 2 pi; bounded joints are not wrapped, so
``q`` and ``q + 2 pi`` of a joint whose limits span more than 2 pi are two solutions, as
CONVENTIONS.md says).

A robot of several frames or a floating base has its candidates polished by a solve started at each
(one seed, no restarts, at most ``refine_iters`` iterations, the problem's tasks: frame kinds,
tolerances, mask, collisions) and judged by its finish; a floating base's pose counts in the
distances as its 6 coordinates (``batchik.kinematics.base_coordinates``: position [m], rotation
vector [rad]) before the joints.

``k``: at most ``k`` solutions per target, spread over the target's distinct solutions: greedy
farthest-point sampling from the best one, each next pick the solution farthest from those picked so
far by its summed distance to them (Euclidean norm of the wrapped joint difference,
:func:`spread_distance`), so that the set's mean pairwise distance grows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..checks import check_int, check_number, check_poses
from ..kinematics import base_coordinates
from ..collision.world import check_world
from ..errors import InputError, InputTypeError
from ..problem import is_task_list, to_arguments
from ..robots import Robot, wrap_angles
from ..tasks import frame_task, kind_arguments
from ..tasks.collision import CollisionTask, collision_task
from .finish import polish_and_judge
from .result import IKResult

__all__ = ["DistinctSolutions", "distinct_solutions", "joint_distance", "spread_distance"]


@dataclass(frozen=True, eq=False)
class DistinctSolutions:
    """``R`` rows: the distinct successful solutions of ``B`` targets, best first within a target.

    A target with no successful candidate has exactly one row, its best candidate, with
    ``success`` False; so every target has at least one row and ``R >= B``.

    Attributes:
        target_index: ``(R,)`` int64, which target (0..B-1) a row solves; non-decreasing.
        solution_index: ``(R,)`` int32, 0, 1, ... within a target, in order of score (best first).
        q: ``(R, dof)`` float64 configurations [rad, m], inside the joint limits (continuous
            joints wrapped to ``(-pi, pi]``).
        success: ``(R,)`` bool, Pinocchio's float64 verdict on exactly ``q`` for the solve's problem:
            within the tolerances of its target kind, inside the limits and, where the solve
            checked collisions, ``collision_free``.
        pos_err: ``(R,)`` float64 [m]; ``(R, F)`` for a robot of several frames (``robot.frames``
            order, as the solve's ``IKResult.pos_err``).
        rot_err: ``(R,)`` float64 [rad]; ``(R, F)`` likewise.
        collision_free: ``(R,)`` bool, coal's verdict on exactly ``q`` for the solve's collision
            task (self-collision, world, margin, SRDF: ``IKResult.collision``), or ``None`` when the
            solve checked no collisions.
        base_pose: ``(R, 7)`` float64 ``[x, y, z, qx, qy, qz, qw]`` the floating base's pose that goes
            with ``q``, or ``None`` for a fixed base.
    """

    target_index: np.ndarray
    solution_index: np.ndarray
    q: np.ndarray
    success: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    collision_free: np.ndarray | None = None
    base_pose: np.ndarray | None = None

    def counts(self, n_targets: int) -> np.ndarray:
        """``(n_targets,)`` number of successful distinct solutions per target."""
        return np.bincount(self.target_index[self.success], minlength=n_targets)


_PAIR_VALUES = 1 << 22
"""Values of the candidates' pairwise differences held at once (a block of targets' ``(b, K, K, n)``)."""


def joint_distance(a: np.ndarray, b: np.ndarray, continuous: np.ndarray) -> np.ndarray:
    """Largest per-joint difference ``max_j |a_j - b_j|`` of ``a, b (..., dof)`` (broadcast), with
    the ``continuous (dof,)`` joints' differences taken modulo 2 pi (in ``[0, pi]``) [rad or m]."""
    d = wrap_angles(torch.as_tensor(np.asarray(a) - np.asarray(b)), torch.as_tensor(continuous))
    return d.abs().amax(-1).numpy()


def spread_distance(a: np.ndarray, b: np.ndarray, continuous: np.ndarray) -> np.ndarray:
    """Euclidean norm ``|a - b|`` over the joints of ``a, b (..., dof)`` (broadcast), the
    ``continuous (dof,)`` joints' differences wrapped to ``(-pi, pi]`` (as ``Robot.joint_difference``)
    [rad or m]: the distance the spread of ``distinct_solutions(k=)`` maximises."""
    d = wrap_angles(torch.as_tensor(np.asarray(a) - np.asarray(b)), torch.as_tensor(continuous))
    return d.norm(dim=-1).numpy()


def distinct_solutions(
    robot: Robot, targets: torch.Tensor | np.ndarray, result: IKResult, *, tol: float = 1e-3, k: int | None = None
) -> DistinctSolutions:
    """Polish every seed's solution of ``result`` in float64, judge it, keep the distinct successes.

    Args:
        robot: the robot ``result`` was solved for (one end frame, several, or a floating base).
        targets: the ``B`` targets that were solved: ``(B, 4, 4)`` or ``(B, 7)`` ``[x, y, z, qx, qy,
            qz, qw]`` (end frame in the base frame [m]), ``(B, F, 4, 4)`` / ``(B, F, 7)`` for several
            frames (world frame for a floating base), tensor or array; or the task list solved
            (``solve(robot, tasks)``: the robot of its frames, the result as the task list reports it,
            its masks and per-frame tolerances judged).
        result: from :func:`batchik.solve` on those targets; its ``all_q (B, S, dof)`` (and
            ``all_base_pose``) are the candidates, with the best ``q`` (already polished and judged)
            among them. The problem each candidate is judged on is the one the solve recorded: its
            settings (``result.config``), target kind (``result.task``: every frame's kind and
            tolerance) and collision task (``result.collision``: the world, self-collision, margin
            and SRDF are rebuilt from it, so a candidate that collides is not a success). A keyword
            solve with a ``frame_mask`` is judged only from its task list (the mask is not recorded).
        tol: two successful solutions of a target closer than this in :func:`joint_distance`
            (a floating base's 6 coordinates first) are the same solution [rad or m]; the
            better-scored one is kept.
        k: at most ``k`` solutions per target, spread over its distinct solutions (greedy
            farthest-point in :func:`spread_distance` from the best, by the summed distance to those
            picked; ``solution_index`` in the order picked); None: every distinct solution, best first.

    Returns:
        :class:`DistinctSolutions`, every target's rows together, targets in order.
    """
    if not isinstance(robot, Robot):
        raise InputTypeError(f"robot: expected a batchik Robot (from load_robot), got {type(robot).__name__}",
                             argument="robot")
    if not isinstance(result, IKResult):
        raise InputTypeError(f"result: expected the IKResult of batchik.solve on these targets, got "
                             f"{type(result).__name__}", argument="result")
    if k is not None:
        k = check_int("k", k, low=1)
    if is_task_list(targets):  # the task list solved: turned once into the keyword call it stands for
        extra = {n: v for n, v in result.locked.items() if n not in robot.locked}
        args = to_arguments(robot, targets, locked=extra or None, entry="distinct_solutions")
        return _distinct(args.robot, args.targets, args.keyword_result(result), tol, k, args.keywords)
    return _distinct(robot, targets, result, tol, k, None)


def _distinct(robot: Robot, targets, result: IKResult, tol: float, k: int | None, keywords: dict | None):
    tol = check_number("tol", tol, low=0, strict=True)
    if result.locked and dict(robot.locked) != result.locked:
        robot = robot.lock(result.locked)  # the robot the result was solved on (solve(..., locked=))
    if tuple(robot.joint_names) != tuple(result.joint_names):
        raise InputError(
            f"robot: its variables {list(robot.joint_names)} are not the result's {list(result.joint_names)}",
            argument="robot",
        )
    B, S, dof = result.all_q.shape
    if isinstance(targets, torch.Tensor):
        targets = targets.detach()
    cont = robot.continuous.cpu().numpy()
    take = np.take_along_axis

    # Candidate 0 of every target is the solve's best answer; then the S polished seeds.
    def with_best(best, per_seed: np.ndarray) -> np.ndarray:
        best = best.cpu().numpy() if isinstance(best, torch.Tensor) else np.asarray(best)
        return np.concatenate([best[:, None], per_seed.reshape(B, S, *per_seed.shape[1:])], axis=1)

    base = None
    if robot.serial:
        seeds, verdict, score_of = _serial_candidates(robot, targets, result, B, S, dof)
        pe_seed, re_seed, free_seed = verdict.pos_err, verdict.rot_err, verdict.collision_free
        success_seed = verdict.success
    else:
        seeds, again = _tree_candidates(robot, targets, result, B, S, dof, keywords)
        pe_seed, re_seed = again.pos_err.double().cpu().numpy(), again.rot_err.double().cpu().numpy()
        success_seed = again.success.cpu().numpy()
        free_seed = None if again.collision_free is None else again.collision_free.cpu().numpy()
        score_of = _frames_score(result)
        if robot.floating:
            base = with_best(result.base_pose.double(), again.base_pose.double().cpu().numpy())  # (B, K, 7)
    q = with_best(result.q.double(), seeds)  # (B, K, dof), K = S + 1
    success = with_best(result.success, success_seed)  # (B, K)
    pos_err = with_best(result.pos_err.double(), pe_seed)
    rot_err = with_best(result.rot_err.double(), re_seed)
    free = None
    if result.collision_free is not None and free_seed is not None:
        free = with_best(result.collision_free, free_seed)
    score = score_of(pos_err, rot_err)
    order = np.argsort(np.where(success, score, np.inf), axis=1, kind="stable")  # successes best first
    q = take(q, order[..., None], axis=1)
    success, pos_err, rot_err = (take(a, order, axis=1) if a.ndim == 2 else take(a, order[..., None], axis=1)
                                 for a in (success, pos_err, rot_err))
    if free is not None:
        free = take(free, order, axis=1)
    x, wrap = q, cont  # what the distances compare: a floating base's coordinates, then the joints
    if base is not None:
        base = take(base, order[..., None], axis=1)
        x = np.concatenate([base_coordinates(torch.from_numpy(base)).numpy(), q], axis=-1)
        wrap = np.concatenate([np.zeros(6, dtype=bool), cont])

    # Greedy over candidates, best first: keep a success unless a kept one is near (the pairwise
    # distances of a block of targets at once, vectorised over its targets).
    K = S + 1
    keep = np.zeros((B, K), dtype=bool)
    rank = np.full((B, K), -1)
    block = max(1, _PAIR_VALUES // (K * K * x.shape[-1]))
    for i in range(0, B, block):
        rows = slice(i, i + block)
        d = _pair_differences(x[rows], wrap)  # (b, K, K, n)
        near = np.abs(d).max(-1) <= tol  # joint_distance
        kept = keep[rows]
        for j in range(K):
            kept[:, j] = success[rows, j] & ~(near[:, j, :j] & kept[:, :j]).any(axis=1)
        rank[rows] = np.where(kept, np.cumsum(kept, axis=1) - 1, -1)  # best first
        if k is not None:
            rank[rows] = _spread(np.sqrt(np.einsum("...i,...i->...", d, d)), kept, k)  # spread_distance
    # A target without success keeps one row: candidate 0, the solve's own answer (the stable
    # sort leaves an all-failed target's candidates in their order).
    rank[:, 0] = np.where(~success.any(axis=1), 0, rank[:, 0])

    target_index, slot = np.nonzero(rank >= 0)  # row-major: targets in order
    by = np.lexsort((rank[target_index, slot], target_index))  # within a target, in rank order
    target_index, slot = target_index[by], slot[by]
    return DistinctSolutions(
        target_index=target_index.astype(np.int64),
        solution_index=rank[target_index, slot].astype(np.int32),
        q=q[target_index, slot],
        success=success[target_index, slot],
        pos_err=pos_err[target_index, slot],
        rot_err=rot_err[target_index, slot],
        collision_free=None if free is None else free[target_index, slot],
        base_pose=None if base is None else base[target_index, slot],
    )


def _pair_differences(x: np.ndarray, wrap: np.ndarray) -> np.ndarray:
    """``(b, K, K, n)`` every pair's difference of ``x (b, K, n)``, the ``wrap`` columns taken the
    short way round (``[-pi, pi)``: the same magnitudes as :func:`joint_distance`'s)."""
    d = x[:, :, None, :] - x[:, None, :, :]
    if wrap.any():
        d[..., wrap] = np.mod(d[..., wrap] + np.pi, 2 * np.pi) - np.pi
    return d


def _spread(dist: np.ndarray, keep: np.ndarray, k: int) -> np.ndarray:
    """``(b, K)`` the pick order (-1: not picked) of at most ``k`` of each target's kept candidates
    (sorted best first; ``dist (b, K, K)`` their :func:`spread_distance`): the best, then each time
    the one of the largest summed distance to those picked, which grows the set's mean pairwise
    distance (the rule of the largest least distance, farthest-point proper, lost to a random draw
    of the same successes in some Panda targets of the tests)."""
    b, K = keep.shape
    rank = np.full((b, K), -1)
    rows = np.arange(b)
    first = np.argmax(keep, axis=1)  # the best kept one
    has = keep[rows, first]
    rank[rows[has], first[has]] = 0
    total = np.where(has[:, None], dist[rows, first], 0.0)  # (b, K) summed distance to the picks
    for j in range(1, k):
        free = keep & (rank < 0)
        pick = np.argmax(np.where(free, total, -np.inf), axis=1)
        ok = free[rows, pick]
        if not ok.any():
            break
        rank[rows[ok], pick[ok]] = j
        total = total + dist[rows, pick]
    return rank


def _serial_candidates(robot: Robot, targets, result: IKResult, B: int, S: int, dof: int):
    """One end frame on a fixed base: every seed polished and judged by the finish's
    :func:`polish_and_judge` on the solve's target kind and collision task; returns the polished
    seeds ``(B * S, dof)``, the verdict and the score of errors."""
    cfg = result.config
    shape = tuple(np.shape(targets))
    targets = check_poses("targets", targets, dims=("B",)).cpu().numpy()
    if targets.shape != (B, 4, 4):
        raise InputError(f"targets: expected the solved poses, shape ({B}, 4, 4) or ({B}, 7), got {shape}",
                         argument="targets")
    task = frame_task(  # the kind the result was solved for
        torch.as_tensor(targets), pos_weight=cfg.pos_weight, rot_weight=cfg.rot_weight, **kind_arguments(result.task)
    )
    collision = _solved_collision(robot, result, B)
    # Every seed's candidate polished (when cfg.refine) in float64 and judged on exactly that q,
    # collisions included where the solve judged them (a colliding candidate is no success, and
    # so cannot hide a clear one near it from the deduplication).
    every = torch.arange(B).repeat_interleave(S)
    seeds, verdict = polish_and_judge(
        robot, result.all_q.reshape(B * S, dof), task.take(every), cfg, dtype=torch.float64,
        collision=None if collision is None else collision.take(every),
    )
    return seeds.numpy(), verdict, lambda pe, re: task.score(pe, re, cfg.pos_tol, cfg.rot_tol)


def _tree_candidates(robot: Robot, targets, result: IKResult, B: int, S: int, dof: int, keywords: dict | None):
    """Several frames or a floating base: every seed (with its base pose) polished by a solve started
    there (one seed, no restarts, at most ``refine_iters`` iterations, no costs) on the problem the
    result records, judged by that solve's finish; returns the seeds ``(B * S, dof)`` float64 and
    that solve's :class:`IKResult` of ``B * S`` rows."""
    from .pipeline import solve

    cfg = result.config
    F = robot.n_frames
    shape = tuple(np.shape(targets))
    want = ((B, F, 4, 4), (B, F, 7)) if robot.frame_dim else ((B, 4, 4), (B, 7))
    if shape not in want:
        raise InputError(f"targets: expected the solved targets, shape {want[0]} or {want[1]}, got {shape}",
                         argument="targets")
    dims = ("B", "F") if robot.frame_dim else ("B",)
    poses = check_poses("targets", targets, dims=dims).cpu()
    every = torch.arange(B).repeat_interleave(S)
    kw = dict(keywords or {})
    if keywords is None:  # the keyword call: each frame's kind and tolerance from the result's record
        task = result.task
        if task.get("masked"):
            raise InputError("result: solved with a frame_mask, which it does not record; pass the task list "
                             "solved (distinct_solutions(robot, tasks, result)) to judge with its masks",
                             argument="result")
        frames = task.get("frames", [])
        options = {}
        for f, name in enumerate(robot.frames[:len(frames)]):
            own = kind_arguments(frames[f])
            ps, rs = task["pos_scale"][f], task["rot_scale"][f]
            if ps != 1.0:
                own["pos_tol"] = cfg.pos_tol / ps
            if rs != 1.0:
                own["rot_tol"] = cfg.rot_tol / rs
            if own:
                options[name] = own
        kw["frame_options"] = options or None
    elif kw.get("frame_mask") is not None:
        kw["frame_mask"] = torch.as_tensor(np.asarray(kw["frame_mask"]))[every]
    c = result.collision
    if c is not None:
        kw.update(self_collision=bool(c["self_collision"]), world=check_world("result.collision['world']", c["world"]),
                  margin=float(c["margin"]), srdf=_recorded_srdf(c))
        if kw["world"] is not None and kw["world"].rows > 1:
            kw["world"] = kw["world"].take(every) if hasattr(kw["world"], "take") else kw["world"]
    kw = {n: v for n, v in kw.items() if v is not None}
    seeds = result.all_q.reshape(B * S, dof)
    base = None if result.all_base_pose is None else result.all_base_pose.reshape(B * S, 7).to(robot.dtype)
    again = solve(robot, poses[every].to(robot.device), cfg, initial_q=seeds.to(robot.dtype),
                  initial_base_pose=base, seeds_per_target=1, restarts=False, stop_when_solved=True,
                  judge_all_seeds=False, max_iters=max(1, cfg.refine_iters), costs=(), fallback_seeds=0, **kw)
    return again.q.double().cpu().numpy(), again


def _frames_score(result: IKResult):
    """The score of a robot of several frames' errors ``(B, K, F)``: the largest over the frames of
    each error over its tolerance (the frame's own, from the result's record)."""
    task = result.task
    ps = np.asarray(task.get("pos_scale", [1.0]), dtype=np.float64)
    rs = np.asarray(task.get("rot_scale", [1.0]), dtype=np.float64)
    rot_tol = result.rot_tol

    def score(pe: np.ndarray, re: np.ndarray) -> np.ndarray:
        s = pe * ps[: pe.shape[-1]] / result.pos_tol if pe.ndim == 3 else pe / result.pos_tol
        if rot_tol is not None:
            s = np.maximum(s, (re * rs[: re.shape[-1]] if re.ndim == 3 else re) / rot_tol)
        return s.reshape(*s.shape[:2], -1).max(-1)

    return score


def _solved_collision(robot: Robot, result: IKResult, B: int) -> CollisionTask | None:
    """The collision task of ``result``'s ``B`` targets as the solve built it, from its record
    (``IKResult.collision``; the world round-trips exactly through ``World.to_dict``), or None when
    the solve checked none. A recorded SRDF of None means pairs excluded automatically (the solve
    found none to take), which ``srdf=False`` asks for even of a bundled robot."""
    c = result.collision
    if c is None:
        if result.collision_free is not None:
            raise InputError("result: it has collision_free but no record of the collision task it was judged on "
                             "(IKResult.collision)", argument="result")
        return None
    if result.collision_free is None:
        raise InputError("result: it records a collision task (IKResult.collision) but no collision_free verdict",
                         argument="result")
    world = check_world("result.collision['world']", c["world"])
    return collision_task(robot, B, self_collision=bool(c["self_collision"]), world=world, margin=float(c["margin"]),
                          srdf=_recorded_srdf(c))


def _recorded_srdf(c: dict):
    """The ``srdf=`` that rebuilds a recorded collision task: None without self-collision (an SRDF names
    only self-collision pairs, and one given beside a world alone is refused), else the recorded file,
    or False for pairs the solve excluded automatically."""
    if not c["self_collision"]:
        return None
    return c["srdf"] if c["srdf"] is not None else False
