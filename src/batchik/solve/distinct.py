"""Every distinct solution a multi-start solve found, each polished and judged by Pinocchio in float64.

A solve with ``S`` seeds per target ends with ``S`` candidate configurations per target
(``IKResult.all_q``). For multi-modal datasets each seed's candidate is polished by the oracle in
float64, judged at the solve's tolerances, and the successful ones are deduplicated by joint-space
distance (continuous joints compared modulo 2 pi; bounded joints are not wrapped, so ``q`` and
``q + 2 pi`` of a joint whose limits span more than 2 pi are two solutions, as CONVENTIONS.md says).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..checks import check_number, check_poses
from ..errors import InputError
from ..robots import Robot, require_single_frame, wrap_angles
from ..tasks import frame_task, kind_arguments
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
        success: ``(R,)`` bool, Pinocchio's float64 verdict on exactly ``q``.
        pos_err: ``(R,)`` float64 [m].
        rot_err: ``(R,)`` float64 [rad].
    """

    target_index: np.ndarray
    solution_index: np.ndarray
    q: np.ndarray
    success: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray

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
            ``[x, y, z, qx, qy, qz, qw]`` (end frame in the base frame [m]), tensor or array.
        result: from :func:`batchik.solve` on those targets; its ``all_q (B, S, dof)`` are the
            candidates, with the best ``q`` (already polished and judged) among them.
        tol: two successful solutions of a target closer than this in :func:`joint_distance`
            are the same solution [rad or m]; the better-scored one is kept.

    Returns:
        :class:`DistinctSolutions`, every target's rows together, targets in order.
    """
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
        raise InputError(f"targets: expected the solved poses, shape ({B}, 4, 4) or ({B}, 7), got {shape}")
    cfg = result.config
    cont = robot.continuous.cpu().numpy()
    task = frame_task(  # the kind the result was solved for
        torch.as_tensor(targets), pos_weight=cfg.pos_weight, rot_weight=cfg.rot_weight, **kind_arguments(result.task)
    )

    # Every seed's candidate polished (when cfg.refine) in float64 and judged on exactly that q.
    seeds, verdict = polish_and_judge(
        robot, result.all_q.reshape(B * S, dof), task.take(torch.arange(B).repeat_interleave(S)), cfg,
        dtype=torch.float64,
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
    score = task.score(pos_err, rot_err, cfg.pos_tol, cfg.rot_tol)
    order = np.argsort(np.where(success, score, np.inf), axis=1, kind="stable")  # successes best first
    take = np.take_along_axis
    q = take(q, order[..., None], axis=1)
    success, pos_err, rot_err = (take(a, order, axis=1) for a in (success, pos_err, rot_err))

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
    )
