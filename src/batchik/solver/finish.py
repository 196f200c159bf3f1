"""Polish and judge: the last stage of every solve, shared by ``solve()``, ``solve_path``'s retries
and ``distinct_solutions``.

Candidates are clipped into the joint limits, polished by the Pinocchio float64 refine (when
``cfg.refine``), rounded to the output dtype so that they stay inside the exact limits (continuous
joints wrapped to ``(-pi, pi]``), and judged by Pinocchio in float64 on exactly the returned values.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..robots import Robot, round_inside
from ..tasks import FrameTask
from ..tasks.collision import CollisionTask
from .config import SolveConfig

if TYPE_CHECKING:
    from ..oracle import Judgement

__all__ = ["polish_and_judge", "mesh_check"]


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
    oracle = robot.oracle
    task = oracle.task(targets64, rot_weight=cfg.rot_weight, pos_weight=cfg.pos_weight)
    lo, hi = robot.limits64
    q64 = np.minimum(np.maximum(np.asarray(q, dtype=np.float64), lo), hi)  # (np.clip's wrapper costs more)
    if cfg.refine and not polished:
        q64 = oracle.refine(q64, task, max_iters=cfg.refine_iters)
    q_out = round_inside(robot, q64, dtype)
    t1 = time.perf_counter()
    q_judged = np.asarray(q_out.numpy(), dtype=np.float64)  # (numpy's cast: a third of torch's for a few)
    verdict = oracle.judge(q_judged, task, cfg.pos_tol, task.rot_tol(cfg.rot_tol), jacobian=jacobian)
    if collision is not None:
        free, dist = oracle.collisions(q_judged, collision, distances=distances)
        verdict = replace(verdict, success=verdict.success & free, collision_free=free, min_distance=dist)
    if timings is not None:
        timings["refine"] = timings.get("refine", 0.0) + (t1 - t0)
        timings["judge"] = timings.get("judge", 0.0) + (time.perf_counter() - t1)
    return q_out, verdict


def mesh_check(robot: Robot, collision: CollisionTask):
    """The ``verify`` callback of :func:`batchik.solver.lm.lm_solve` for the problems of
    ``collision``: ``(rows (n,), q (n, dof)) -> (n,)`` bool, clear on the real meshes (the oracle's
    :meth:`~batchik.Oracle.collisions`, Pinocchio + coal)."""

    def check(rows: torch.Tensor, q: torch.Tensor) -> np.ndarray:
        return robot.oracle.collisions(q.double().cpu().numpy(), collision.take(rows))[0]

    return check
