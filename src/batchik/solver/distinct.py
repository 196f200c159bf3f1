"""Every distinct solution a multi-start solve found, each polished and judged by Pinocchio in float64.

A solve with ``S`` seeds per target ends with ``S`` candidate configurations per target
(``IKResult.all_q``). For multi-modal datasets each seed's candidate is polished by the oracle in
float64, judged on the problem the solve had (its tolerances, its target kind and, where it checked
collisions, its collision task on the real meshes), and the successful ones are deduplicated by
joint-space distance (continuous joints compared modulo 2 pi; bounded joints are not wrapped, so
``q`` and ``q + 2 pi`` of a joint whose limits span more than 2 pi are two solutions, as
CONVENTIONS.md says).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..checks import check_number, check_poses
from ..collision.world import check_world
from ..errors import InputError, InputTypeError
from ..problem import is_task_list, to_arguments
from ..robots import Robot, require_single_frame, wrap_angles
from ..tasks import frame_task, kind_arguments
from ..tasks.collision import CollisionTask, collision_task
from .finish import polish_and_judge
from .result import IKResult

__all__ = ["DistinctSolutions", "distinct_solutions", "joint_distance"]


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
        pos_err: ``(R,)`` float64 [m].
        rot_err: ``(R,)`` float64 [rad].
        collision_free: ``(R,)`` bool, coal's verdict on exactly ``q`` for the solve's collision
            task (self-collision, world, margin, SRDF: ``IKResult.collision``), or ``None`` when the
            solve checked no collisions.
    """

    target_index: np.ndarray
    solution_index: np.ndarray
    q: np.ndarray
    success: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    collision_free: np.ndarray | None = None

    def counts(self, n_targets: int) -> np.ndarray:
        """``(n_targets,)`` number of successful distinct solutions per target."""
        return np.bincount(self.target_index[self.success], minlength=n_targets)


def joint_distance(a: np.ndarray, b: np.ndarray, continuous: np.ndarray) -> np.ndarray:
    """Largest per-joint difference ``max_j |a_j - b_j|`` of ``a, b (..., dof)`` (broadcast), with
    the ``continuous (dof,)`` joints' differences taken modulo 2 pi (in ``[0, pi]``) [rad or m]."""
    d = wrap_angles(torch.as_tensor(np.asarray(a) - np.asarray(b)), torch.as_tensor(continuous))
    return d.abs().amax(-1).numpy()


def distinct_solutions(
    robot: Robot, targets: torch.Tensor | np.ndarray, result: IKResult, *, tol: float = 1e-3
) -> DistinctSolutions:
    """Polish every seed's solution of ``result`` in float64, judge it, keep the distinct successes.

    Args:
        robot: the robot ``result`` was solved for.
        targets: the ``B`` poses that were solved, ``(B, 4, 4)`` or ``(B, 7)``
            ``[x, y, z, qx, qy, qz, qw]`` (end frame in the base frame [m]), tensor or array; or
            the task list solved (``solve(robot, tasks)``, one frame task on a fixed base: the
            robot of that frame, the result as the task list reports it).
        result: from :func:`batchik.solve` on those targets; its ``all_q (B, S, dof)`` are the
            candidates, with the best ``q`` (already polished and judged) among them. The problem
            each candidate is judged on is the one the solve recorded: its settings
            (``result.config``), target kind (``result.task``) and collision task
            (``result.collision``: the world, self-collision, margin and SRDF are rebuilt from it,
            so a candidate that collides is not a success).
        tol: two successful solutions of a target closer than this in :func:`joint_distance`
            are the same solution [rad or m]; the better-scored one is kept.

    Returns:
        :class:`DistinctSolutions`, every target's rows together, targets in order.
    """
    if not isinstance(robot, Robot):
        raise InputTypeError(f"robot: expected a batchik Robot (from load_robot), got {type(robot).__name__}",
                             argument="robot")
    if not isinstance(result, IKResult):
        raise InputTypeError(f"result: expected the IKResult of batchik.solve on these targets, got "
                             f"{type(result).__name__}", argument="result")
    if is_task_list(targets):  # the task list solved: turned once into the keyword call it stands for
        extra = {k: v for k, v in result.locked.items() if k not in robot.locked}
        args = to_arguments(robot, targets, locked=extra or None, entry="distinct_solutions")
        return distinct_solutions(args.robot, args.targets, args.keyword_result(result), tol=tol)
    require_single_frame(robot, "distinct_solutions")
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
    shape = tuple(np.shape(targets))
    targets = check_poses("targets", targets, dims=("B",)).cpu().numpy()
    if targets.shape != (B, 4, 4):
        raise InputError(f"targets: expected the solved poses, shape ({B}, 4, 4) or ({B}, 7), got {shape}",
                         argument="targets")
    cfg = result.config
    cont = robot.continuous.cpu().numpy()
    task = frame_task(  # the kind the result was solved for
        torch.as_tensor(targets), pos_weight=cfg.pos_weight, rot_weight=cfg.rot_weight, **kind_arguments(result.task)
    )

    collision = _solved_collision(robot, result, B)

    # Every seed's candidate polished (when cfg.refine) in float64 and judged on exactly that q,
    # collisions included where the solve judged them (a colliding candidate is no success, and
    # so cannot hide a clear one near it from the deduplication below).
    every = torch.arange(B).repeat_interleave(S)
    seeds, verdict = polish_and_judge(
        robot, result.all_q.reshape(B * S, dof), task.take(every), cfg, dtype=torch.float64,
        collision=None if collision is None else collision.take(every),
    )
    seeds = seeds.numpy()

    # Candidate 0 of every target is the solve's best answer; then the S polished seeds.
    def with_best(best: torch.Tensor, per_seed: np.ndarray) -> np.ndarray:
        best = best.cpu().numpy()
        return np.concatenate([best[:, None], per_seed.reshape(B, S, *per_seed.shape[1:])], axis=1)

    q = with_best(result.q, seeds)  # (B, K, dof), K = S + 1
    success = with_best(result.success, verdict.success)  # (B, K)
    pos_err = with_best(result.pos_err, verdict.pos_err)
    rot_err = with_best(result.rot_err, verdict.rot_err)
    free = None if collision is None else with_best(result.collision_free, verdict.collision_free)
    score = task.score(pos_err, rot_err, cfg.pos_tol, cfg.rot_tol)
    order = np.argsort(np.where(success, score, np.inf), axis=1, kind="stable")  # successes best first
    take = np.take_along_axis
    q = take(q, order[..., None], axis=1)
    success, pos_err, rot_err = (take(a, order, axis=1) for a in (success, pos_err, rot_err))
    if free is not None:
        free = take(free, order, axis=1)

    # Greedy over candidates (vectorised over targets): keep a success unless a kept one is near.
    K = S + 1
    keep = np.zeros((B, K), dtype=bool)
    for k in range(K):
        near = joint_distance(q[:, k : k + 1], q[:, :k], cont) <= tol if k else np.zeros((B, 0), dtype=bool)
        keep[:, k] = success[:, k] & ~(near & keep[:, :k]).any(axis=1)
    # A target without success keeps one row: candidate 0, the solve's own answer (the stable
    # sort leaves an all-failed target's candidates in their order).
    keep[:, 0] |= ~success.any(axis=1)

    target_index, slot = np.nonzero(keep)  # row-major: targets in order, best first
    solution_index = (np.cumsum(keep, axis=1) - 1)[target_index, slot].astype(np.int32)
    return DistinctSolutions(
        target_index=target_index.astype(np.int64),
        solution_index=solution_index,
        q=q[target_index, slot],
        success=success[target_index, slot],
        pos_err=pos_err[target_index, slot],
        rot_err=rot_err[target_index, slot],
        collision_free=None if free is None else free[target_index, slot],
    )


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
    srdf = c["srdf"] if c["srdf"] is not None else False
    return collision_task(robot, B, self_collision=bool(c["self_collision"]), world=world, margin=float(c["margin"]),
                          srdf=srdf)
