"""The problem stage of :func:`batchik.solve`: the targets, the user's seeds, the costs and the
collision arguments checked once, and the float64 frame task built from them. ``frame_problem`` for
one end frame on a fixed base, ``frames_problem`` for several frames or a floating base; both give a
:class:`Problem`, which the engines (:mod:`batchik.solver.engines`) iterate on and ``finish`` judges.

Not :mod:`batchik.problem`: that is a problem written as a list of tasks, which ``solve`` first turns
into the keyword call it stands for, and which then comes through here like any other.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from ..checks import check_bool, check_poses, check_q
from ..errors import InputError, InputTypeError, StaticCollisionWarning
from ..robots import Robot
from ..tasks import FrameTask, check_costs, frame_task, frames_task
from ..tasks.frames import extra_tasks as extra_task_terms
from ..tasks.collision import CollisionTask, check_collision_arguments, collision_task
from .config import SolveConfig, warn_if_beyond_dtype

__all__ = ["Problem", "frame_problem", "frames_problem"]


@dataclass(eq=False)
class Problem:
    """A solve's checked problem, on the variables the engines iterate on.

    Attributes:
        robot: the robot the engines iterate on (``Robot.solver_robot`` for a floating base: the
            base's six coordinates come first).
        task64: the float64 frame task of the ``B`` targets (``batchik.tasks``), on the robot's device.
        poses64: ``(B, 4, 4)`` (one frame) or ``(B, F, 4, 4)`` float64 target poses; None for a
            problem built from a task alone (``solve_path``'s).
        single: the targets were one pose (one per frame), ``B = 1``.
        graph_targets: the user's target tensor with its graph, for ``differentiable``; else None.
        initial_q: the user's joint seeds ``(B, dof)`` / ``(B, K, dof)``, detached, or None.
        graph_q0: those seeds with their graph, for ``differentiable``, or None.
        collision: the collision task of the ``B`` targets (``batchik.tasks.collision``), or None.
        blocked: ``(B,)`` bool on the robot's device, targets whose world touches a link that no
            variable moves (they can have no clear answer), or None.
    """

    robot: Robot
    task64: FrameTask
    poses64: torch.Tensor | None = None
    single: bool = False
    graph_targets: torch.Tensor | None = None
    initial_q: torch.Tensor | np.ndarray | None = None
    graph_q0: torch.Tensor | None = None
    collision: CollisionTask | None = None
    blocked: torch.Tensor | None = None
    working: FrameTask | None = field(default=None, repr=False)
    """``task64`` in the robot's dtype once built (see :attr:`task`)."""

    @property
    def n_targets(self) -> int:
        return self.task64.rows

    @property
    def task(self) -> FrameTask:
        """``task64`` in the robot's dtype, the torch engines' task: built on first use only, as the
        float64 engines never need it."""
        if self.working is None:
            self.working = self.task64.to(self.robot.dtype)
        return self.working

    @property
    def host_task(self) -> FrameTask:
        """``task64`` on the CPU: the float64 engines' task."""
        return self.task64.to(torch.float64, "cpu")

    def take(self, rows: torch.Tensor | slice) -> Problem:
        """The problem of the targets ``rows`` (an index tensor on the robot's device, or a slice) as an
        engine needs it: the tasks and the collision task of those rows."""
        return Problem(self.robot, self.task64.take(rows), working=self.task.take(rows),
                       collision=None if self.collision is None else self.collision.take(rows))


def frame_problem(robot: Robot, targets, config: SolveConfig, initial_q, differentiable, free_axis, pos_bounds,
                  rot_bounds, self_collision, world, margin, srdf, min_distance, stacklevel: int) -> Problem:
    """The :class:`Problem` of a single-frame fixed-base solve (``robot.serial``): ``targets`` ``(B, 4,
    4)`` / ``(B, 7)`` or one pose, the frame task of the keywords, the collision task of the
    collision arguments (a :class:`~batchik.errors.StaticCollisionWarning` where a world touches a
    link no variable moves). ``stacklevel``: the user's frame, counted from this function (for the warnings)."""
    warn_if_beyond_dtype(config, robot.dtype, stacklevel=stacklevel + 1)
    targets, graph_targets = _targets(robot, targets, differentiable)
    poses64 = check_poses("targets", targets, single=True, device=robot.device)
    single = poses64.ndim == 2
    if single:
        poses64 = poses64[None]
    B = poses64.shape[0]
    initial_q = _batch_of_one(initial_q, single)
    graph_q0 = initial_q if isinstance(initial_q, torch.Tensor) else None  # only a tensor carries a graph
    if isinstance(initial_q, torch.Tensor):
        initial_q = initial_q.detach()  # (checked with the seeds: batchik.solver.seeding.make_seeds)
    check_costs(config.costs, robot, config.method)
    collision, blocked = _collision(robot, B, self_collision, world, margin, srdf, min_distance, stacklevel + 1)
    task64 = frame_task(
        poses64, free_axis=free_axis, pos_bounds=pos_bounds, rot_bounds=rot_bounds,
        pos_weight=config.pos_weight, rot_weight=config.rot_weight,
    )
    return Problem(robot, task64, poses64, single, graph_targets, initial_q, graph_q0, collision, blocked)


def frames_problem(robot: Robot, targets, config: SolveConfig, initial_q, differentiable, free_axis, pos_bounds,
                   rot_bounds, frame_mask, frame_options, self_collision, world, margin, srdf, min_distance,
                   stacklevel: int, extra_tasks=None) -> Problem:
    """The :class:`Problem` of a solve on a robot of several frames or a floating base: ``targets``
    ``(B, F, 4, 4)`` / ``(B, F, 7)`` in ``robot.frames`` order (``(B, 4, 4)`` with one frame), the
    frame tasks of every frame stacked (``batchik.tasks.FramesTask``, ``poses64 (B, F, 4, 4)``), on
    the solver's variables (``robot.solver_robot``: a floating base's spheres move with its
    coordinates, the collision task is on them too); ``initial_q`` holds the joints only."""
    warn_if_beyond_dtype(config, robot.dtype, stacklevel=stacklevel + 1)
    targets, graph_targets = _targets(robot, targets, differentiable)
    F = robot.n_frames
    dims = ("B", "F") if robot.frame_dim else ("B",)
    shape = tuple(np.shape(targets))
    single = shape in (((F, 4, 4), (F, 7)) if robot.frame_dim else ((4, 4), (7,)))
    poses64 = check_poses("targets", targets[None] if single else targets, dims=dims, device=robot.device)
    if robot.frame_dim and poses64.shape[1] != F:
        raise InputError(f"targets: expected {F} frames {list(robot.frames)} in dimension 1, got shape {shape}",
                         argument="targets")
    if not robot.frame_dim:
        poses64 = poses64[:, None]
    collision, blocked = _collision(robot.solver_robot, poses64.shape[0], self_collision, world, margin, srdf,
                                    min_distance, stacklevel + 1)
    if frame_mask is not None and isinstance(frame_mask, torch.Tensor):
        frame_mask = frame_mask.detach().cpu()
    extras = () if not extra_tasks else extra_task_terms(  # Relative / CenterOfMass, after the frames
        robot, extra_tasks, poses64.shape[0], pos_tol=config.pos_tol, rot_tol=config.rot_tol,
        pos_weight=config.pos_weight, rot_weight=config.rot_weight)
    task64 = frames_task(
        poses64, robot.frames, mask=frame_mask,
        frame_options=frame_options, pos_tol=config.pos_tol, rot_tol=config.rot_tol, free_axis=free_axis,
        pos_bounds=pos_bounds, rot_bounds=rot_bounds, pos_weight=config.pos_weight, rot_weight=config.rot_weight,
        extras=extras,
    )
    solver = robot.solver_robot
    check_costs(config.costs, solver, config.method)
    q_user = None  # the user's joint seeds (B, dof) or (B, K, dof), with their graph
    if initial_q is not None:
        q_user = check_q("initial_q", _batch_of_one(initial_q, single), robot)
        B = poses64.shape[0]
        if q_user.ndim not in (2, 3) or q_user.shape[0] != B:
            raise InputError(f"initial_q: expected shape ({B}, {robot.dof}) or ({B}, K, {robot.dof}), got "
                             f"{tuple(q_user.shape)}", argument="initial_q")
    return Problem(solver, task64, poses64, single, graph_targets, None if q_user is None else q_user.detach(), q_user,
                   collision, blocked)


def _collision(robot: Robot, B: int, self_collision, world, margin, srdf, min_distance,
               stacklevel: int) -> tuple[CollisionTask | None, torch.Tensor | None]:
    """The collision task of the collision arguments for ``B`` targets on ``robot`` (None without
    them), and ``(B,)`` the targets whose world touches a link that a locked joint holds (never clear;
    None where there is none, after a :class:`~batchik.errors.StaticCollisionWarning` whose
    ``stacklevel`` counts from this function)."""
    checked = check_collision_arguments(self_collision, world, margin, srdf, min_distance, rows=B)
    if checked is None:
        return None, None
    collision = collision_task(robot, B, **checked.solve_kwargs())
    blocked, held = robot.oracle.held_contacts(collision)
    if not held:
        return collision, None
    warnings.warn(
        f"world: link(s) {', '.join(held)}, which no variable moves (locked: {', '.join(robot.locked)}), "
        f"touch an obstacle in the world of {int(blocked.sum())} of {B} targets: those can have no "
        f"collision-free answer", StaticCollisionWarning, stacklevel=stacklevel)
    return collision, torch.from_numpy(blocked).to(robot.device)


def _targets(robot: Robot, targets, differentiable) -> tuple[object, torch.Tensor | None]:
    """``targets`` detached (the solve itself is not differentiated, see ``differentiable``) and the
    user's tensor with its graph (None for an array), after the checks of ``differentiable``."""
    if check_bool("differentiable", differentiable) and not isinstance(targets, torch.Tensor):
        raise InputTypeError(f"targets: differentiable=True needs a torch.Tensor, got {type(targets).__name__}",
                             argument="targets")
    if not isinstance(targets, torch.Tensor):
        return targets, None
    return targets.detach(), targets  # (its device: check_poses's)


def _batch_of_one(initial_q, single: bool):
    """``initial_q`` of a single target given as one configuration ``(dof,)``, as a batch of one."""
    if initial_q is not None and single and np.ndim(initial_q) == 1:
        return initial_q[None] if isinstance(initial_q, torch.Tensor) else np.asarray(initial_q)[None]
    return initial_q
