"""``solve()``: validate -> seed -> batched LM (or autograd) -> pick the best seed -> Pinocchio refine and judge."""

from __future__ import annotations

import time
import warnings
from dataclasses import fields, replace

import numpy as np
import torch

from ..checks import check_base_pose, check_on_device, check_poses, check_q
from ..collision.world import World
from ..diagnostics import near_singular
from ..errors import InputError, InputTypeError, StaticCollisionWarning
from ..kinematics import base_coordinates, base_pose7, segment_frames
from ..host import from_host, host64
from ..robots import Robot, wrap_continuous
from ..tasks import (
    CostTerm,
    FrameTask,
    LimitMarginCost,
    PostureCost,
    ResidualCost,
    ScalarCost,
    check_costs,
    frame_task,
    frames_task,
    total_cost,
)
from .autograd import autograd_solve
from .config import SolveConfig, warn_if_beyond_dtype
from .finish import mesh_check, polish_and_judge
from .implicit import UnsolvedTargetWarning, attach_gradients
from ..tasks.collision import check_collision_arguments, collision_score, collision_task
from ..tasks.frame import PoseTask
from ..tasks.frames import FRAME_NUMBERS
from .lm import LMOutput, lm_solve, prefer_clear
from .pinocchio_lm import PINOCCHIO_MAX_TARGETS, first_seeds_converged, pinocchio_lm
from .compiled import compiled_lm, supports as compiled_supports
from .result import IKResult
from .secondary import lower_costs_in_null_space
from .seeding import make_seeds, random_seeds, solver_generator
from .threads import solve_threads, torch_threads
from ..problem import is_task_list, to_arguments

__all__ = [
    "solve",
    "SolveConfig",
    "IKResult",
    "CostTerm",
    "PostureCost",
    "LimitMarginCost",
    "ResidualCost",
    "ScalarCost",
    "UnsolvedTargetWarning",
]

_SECOND_PASS_ITERS = 60
"""Iteration budget of the collision-aware second pass: its targets that are solved at all are
almost all solved within 30 iterations (UR5 in a cell, 531 of 10,000 targets), and the last few
would otherwise keep the hard-tail machinery running at the collision task's cost."""


def solve(
    robot: Robot,
    targets: torch.Tensor | np.ndarray,
    config: SolveConfig | None = None,
    *,
    initial_q: torch.Tensor | None = None,
    generator: torch.Generator | int | None = None,
    differentiable: bool = False,
    free_axis: str | None = None,
    pos_bounds: tuple | None = None,
    rot_bounds: tuple | None = None,
    locked: dict[str, float] | None = None,
    self_collision: bool = False,
    world: World | dict | str | None = None,
    margin: float = 0.0,
    srdf: str | None = None,
    min_distance: bool = False,
    frame_mask: torch.Tensor | np.ndarray | None = None,
    frame_options: dict | None = None,
    initial_base_pose: torch.Tensor | np.ndarray | None = None,
    **settings,
) -> IKResult:
    """Solve inverse kinematics for ``B`` targets at once, ``S`` seeds each, judged by Pinocchio.

    Args:
        robot: from :func:`batchik.load_robot`; its dtype and device are the solver's.
        targets: ``(B, 4, 4)`` homogeneous poses or ``(B, 7)`` ``[x, y, z, qx, qy, qz, qw]`` of the
            end frame in the robot's base frame [m]; a single pose ``(4, 4)`` / ``(7,)`` is ``B = 1``.
            Tensors must be on the robot's device; any float dtype is accepted. Or a list of tasks
            (``[Pose(frame, T), FreeAxis(...), SelfCollision(), Posture(q, w)]``, :mod:`batchik.problem`)
            in place of ``targets`` and of the keywords they state; the result then reports the
            frame tasks in their order (``frames``, ``pos_err (B, F)``).
        config: a :class:`SolveConfig`; ``settings`` override its fields by name
            (``solve(robot, T, seeds_per_target=16, pos_tol=1e-4)``).
        initial_q: ``(B, dof)`` or ``(B, K, dof)`` user seeds (a warm start), inside the limits;
            they are the first of each target's seeds.
        generator: ``torch.Generator`` or int seed for the random seeds; the same generator
            gives the same result. The solve draws from its own generator derived from it
            (:func:`batchik.solver.seeding.solver_generator`), so ``robot.sample(B, generator=s)`` and
            ``solve(..., generator=s)`` never share draws.
        differentiable: return ``q`` carrying gradients with respect to ``targets`` (and to
            ``initial_q``) by the implicit function theorem at the solution: ``dq/dT = -P dr/dT``
            with ``P`` the minimum-norm inverse of the task residual's Jacobian (the least joint
            change for a redundant arm); unsolved targets get zero gradient and an
            :class:`UnsolvedTargetWarning`. See ``batchik.solver.implicit``.
        free_axis: ``"x"``, ``"y"`` or ``"z"``: the rotation about that axis of each target frame
            is free (a symmetric gripper, a suction cup). Success: ``pos_err <= pos_tol`` and the
            angle between the end frame's axis and the target's ``<= rot_tol``; ``rot_err`` is
            that angle.
        pos_bounds: ``(lo, hi)``, each ``(3,)`` or ``(B, 3)`` [m]: the position error in the target
            frame, ``R_t^T (p - p_t)``, may lie anywhere in ``[lo, hi]`` (component-wise, within
            ``pos_tol``); ``pos_err`` is then the largest excess outside the box.
        rot_bounds: ``(lo, hi)`` [rad] for ``log3(R_t^T R)``, likewise (``rot_err`` the largest
            excess). Given one of the two boxes, the other is zero-width (that part must match).
        locked: ``{joint name: value [rad or m]}``: solve on ``robot.lock(locked)`` (those joints
            held fixed; ``q``, ``initial_q`` and the result's ``joint_names`` are the remaining
            variables); ``IKResult.locked`` records every locked value.

        self_collision: keep the robot clear of itself: the link pairs of its collision model
            (``batchik.collision.collision_model``: the SRDF's ``disable_collisions``, adjacent
            and rigidly joined links excluded) must not touch.
        world: obstacles in the base frame (:class:`batchik.World`, its dict or JSON file; one
            world for the batch, or one row per target) the robot must not touch. The base and what
            is rigid with it (bolted to a table) are not checked against it; a link that a locked
            joint holds is, and where it touches an obstacle no answer is clear (a
            :class:`batchik.StaticCollisionWarning` names it before the solve).
        margin: clearance [m] required from the world's obstacles: the solver keeps its spheres
            this far from them, and the oracle judges the real meshes with it (coal's security
            margin). The robot's own links only must not touch (they sit millimetres apart by design).
        srdf: the SRDF file of the robot's self-collision pairs (default: the one
            example-robot-data ships for a bundled robot; else pairs are excluded automatically).
        min_distance: also return ``IKResult.min_distance`` (coal's distances, slower).
        frame_mask: ``(B, F)`` bool, for a robot of several frames: False where a row has no target
            for that frame (its entry of ``targets`` is ignored, its errors are 0).
        frame_options: ``{frame: {setting: value}}``, for a robot of several frames: that frame's own
            kind and tolerances (keys ``free_axis``, ``pos_bounds``, ``rot_bounds``, ``pos_weight``,
            ``rot_weight``, ``pos_tol``, ``rot_tol``), over the solve's.
        initial_base_pose: for a floating base, with ``initial_q``: the base pose of each user seed
            in the world, ``(B, 7)`` ``[x, y, z, qx, qy, qz, qw]`` / ``(B, 4, 4)`` (one for all of a
            target's seeds) or ``(B, K, 7)`` / ``(B, K, 4, 4)`` (one per seed of ``initial_q (B, K,
            dof)``). Those seeds start from it (a warm start: the previous waypoint's base); without
            it, and for every drawn seed, the base is placed on the targets
            (``batchik.solver.seeding.align_base``).

    Several frames (``load_robot(ee=[...])``): ``targets`` are ``(B, F, 4, 4)`` / ``(B, F, 7)`` in
    ``robot.frames`` order (a single ``(F, 4, 4)`` is ``B = 1``); ``success`` needs every frame
    within its tolerances, and ``pos_err``, ``rot_err`` are ``(B, F)``. A floating base: targets in
    the world frame; the base's pose is solved too (``IKResult.base_pose (B, 7)``), seeded from the
    targets or from ``initial_base_pose``; ``initial_q`` holds the joints only. ``differentiable``:
    ``q`` and ``base_pose`` carry the gradients (the theorem on the base's coordinates and the joints
    together; ``initial_base_pose`` gets the null-space part, as ``initial_q``; see
    ``batchik.solver.implicit``).

    With ``self_collision`` or a ``world``, the batched solver stacks the collision task (a hinge on
    the spheres' signed distances, ``batchik.tasks.collision``) under the frame task, prefers
    collision-free seeds, and ``success`` also requires ``collision_free``: no contact on the URDF's
    real collision geometry, checked by Pinocchio + coal.

    ``method="autograd"`` (a setting) optimises with Adam or L-BFGS instead of the LM;
    ``costs=[PostureCost(ref, 1e-2), ...]`` adds cost terms on q (see ``batchik.tasks.joint``).
    ``threads=N`` runs the solve on N torch threads (default: chosen from the batch size and the
    free cores, see :attr:`SolveConfig.threads`), the process's setting restored after.

    Returns:
        :class:`IKResult` with ``q (B, dof)``, ``success (B,)``, ``pos_err``, ``rot_err`` and the
        per-seed solutions; unreachable targets come back with ``success`` False.
    """
    t_start = time.perf_counter()
    if not isinstance(robot, Robot):
        raise InputTypeError(f"robot: expected a batchik Robot (from load_robot), got {type(robot).__name__}")
    if is_task_list(targets):  # a problem as data: turned once into the keyword call it stands for
        args = to_arguments(robot, targets, config=config, settings=settings, locked=locked, given=dict(
            free_axis=free_axis, pos_bounds=pos_bounds, rot_bounds=rot_bounds, self_collision=self_collision,
            world=world, margin=margin, srdf=srdf, frame_mask=frame_mask, frame_options=frame_options))
        return args.result(solve(args.robot, args.targets, config, initial_q=initial_q, generator=generator,
                                 differentiable=differentiable, min_distance=min_distance,
                                 initial_base_pose=initial_base_pose, **args.keywords, **args.settings))
    if locked is not None:
        robot = robot.lock(locked)
    config = _config(config, settings)
    n_threads = solve_threads(config.threads, _target_count(targets) * config.seeds_per_target, robot.device)
    with torch_threads(n_threads):
        if initial_base_pose is not None and not robot.floating:
            check_base_pose("initial_base_pose", initial_base_pose, robot, ())  # refused: says why
        if not robot.serial:
            return _solve_tree(robot, targets, config, t_start, initial_q, generator, differentiable, free_axis,
                               pos_bounds, rot_bounds, self_collision, world, frame_mask, frame_options,
                               initial_base_pose)
        if frame_mask is not None or frame_options is not None:
            name = "frame_mask" if frame_mask is not None else "frame_options"
            raise InputError(f"{name}: {robot.name} has one end frame ({robot.ee!r}); load it with a list of frames",
                             argument=name)
        return _solve(robot, targets, config, t_start, initial_q, generator, differentiable, free_axis, pos_bounds,
                      rot_bounds, self_collision, world, margin, srdf, min_distance)


def _solve_tree(robot, targets, config: SolveConfig, t_start: float, initial_q, generator, differentiable, free_axis,
                pos_bounds, rot_bounds, self_collision, world, frame_mask, frame_options,
                initial_base_pose=None) -> IKResult:
    """:func:`solve` for a robot of several frames or a floating base: the frame tasks of every frame
    stacked (``batchik.tasks.FramesTask``) on the solver's variables (``robot.solver_robot``)."""
    warn_if_beyond_dtype(config, robot.dtype, stacklevel=4)
    if self_collision:
        raise InputError(f"self_collision: not supported yet for a robot of several frames or a floating base "
                         f"({robot.name})", argument="self_collision")
    if not isinstance(differentiable, bool):
        raise InputTypeError(f"differentiable: expected a bool, got {type(differentiable).__name__}",
                             argument="differentiable")
    if differentiable and not isinstance(targets, torch.Tensor):
        raise InputTypeError(f"targets: differentiable=True needs a torch.Tensor, got {type(targets).__name__}",
                             argument="targets")
    if world is not None:
        raise InputError(f"world: not supported yet for a robot of several frames or a floating base ({robot.name})",
                         argument="world")
    if config.costs and robot.floating:
        raise InputError("costs: not supported yet with a floating base", argument="costs")
    graph_targets = None
    if isinstance(targets, torch.Tensor):
        check_on_device("targets", targets, robot.device)
        graph_targets = targets
        targets = targets.detach()  # the solve itself is not differentiated (see differentiable)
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
    gen = solver_generator(generator, robot.device)
    if frame_mask is not None and isinstance(frame_mask, torch.Tensor):
        frame_mask = frame_mask.detach().cpu()
    task64 = frames_task(
        poses64, robot.frames, mask=frame_mask,
        frame_options=frame_options, pos_tol=config.pos_tol, rot_tol=config.rot_tol, free_axis=free_axis,
        pos_bounds=pos_bounds, rot_bounds=rot_bounds, pos_weight=config.pos_weight, rot_weight=config.rot_weight,
    )
    solver = robot.solver_robot
    task = task64.to(robot.dtype)
    check_costs(config.costs, solver, config.method)
    q_user = None  # the user's joint seeds (B, dof) or (B, K, dof), with their graph
    if initial_q is not None:
        if single and np.ndim(initial_q) == 1:
            initial_q = initial_q[None] if isinstance(initial_q, torch.Tensor) else np.asarray(initial_q)[None]
        q_user = check_q("initial_q", initial_q, robot)
        B = poses64.shape[0]
        if q_user.ndim not in (2, 3) or q_user.shape[0] != B:
            raise InputError(f"initial_q: expected shape ({B}, {robot.dof}) or ({B}, K, {robot.dof}), got "
                             f"{tuple(q_user.shape)}", argument="initial_q")
    # Groups of frames that share no variable are solved apart when some frame's rotation is judged: a
    # seed rarely fits two arms' poses at once (Baxter 1,000: 2.3x faster apart), while position-only
    # fingertips converge together in a few iterations (Allegro 10,000: 1.9x slower apart).
    if (len(robot.frame_groups) > 1 and task64.judges_rotation and not differentiable and not config.costs
            and not config.judge_all_seeds):
        return _solve_groups(robot, poses64, task64, config, t_start, None if q_user is None else q_user.detach(),
                             gen, frame_mask, frame_options, free_axis, pos_bounds, rot_bounds)
    if initial_base_pose is not None and initial_q is None:
        raise InputError("initial_base_pose: goes with initial_q (the joints of the seeds it places)",
                         argument="initial_base_pose")
    graph_q0 = graph_base = None  # the user's seeds (joints, base coordinates) with their graph, for differentiable
    if q_user is not None:
        graph_q0, q_user = q_user, q_user.detach()
        if solver is not robot:
            coords = q_user.new_zeros(*q_user.shape[:-1], 6)
            if initial_base_pose is not None:
                graph_base = _user_base(initial_base_pose, q_user.shape[:-1], single, robot)
                coords = graph_base.detach()
            q_user = torch.cat([coords, q_user], dim=-1)
        initial_q = q_user
    seeds = make_seeds(solver, poses64[:, 0].to(robot.dtype), config.seeds_per_target, initial_q, config.seeding, gen,
                       config.library_size, task=task, user_base=initial_base_pose is not None)
    lm, seed_cost = _iterate(solver, task, seeds, config, gen, None)
    result = _finish(solver, task64, lm, config, t_start, time.perf_counter(), seed_cost)
    if differentiable:  # on the solver's variables: the base's coordinates carry gradients too
        result = attach_gradients(solver, result, graph_targets, task64, graph_q0, lm.from_seed, graph_base)
    base_pose = all_base_pose = None
    q, all_q = result.q, result.all_q
    if solver is not robot:
        base_pose = base_pose7(q[:, :6].double())  # float64: the pose judged, not rounded again (and its gradient)
        all_base_pose = base_pose7(all_q[..., :6].double())
        q, all_q = q[:, 6:], all_q[..., 6:]
    if not robot.frame_dim:
        result = replace(result, pos_err=result.pos_err[:, 0], rot_err=result.rot_err[:, 0])
    return replace(
        result, q=q, all_q=all_q, base_pose=base_pose, all_base_pose=all_base_pose, frames=robot.frames,
        joint_names=robot.joint_names,
        timings={**result.timings, "total": time.perf_counter() - t_start},
    )




def _solve_groups(robot, poses64, task64, config: SolveConfig, t_start: float, user: torch.Tensor | None, gen,
                  frame_mask, frame_options, free_axis, pos_bounds, rot_bounds) -> IKResult:
    """:func:`solve` for a robot whose frames fall into groups that share no variable
    (``robot.frame_groups``: Baxter's two arms, a hand's fingers): each group is solved on its own
    (``robot.sub_robot``; one frame takes the single-frame path), every row where one of its frames
    has a target, so that no seed must fit every arm at once; Pinocchio then judges the assembled
    answers on the whole robot. ``seed_index`` and the per-seed records are each group's slot
    ``s``, side by side. ``user``: the checked joint seeds ``(B, dof)`` / ``(B, K, dof)`` or None."""
    B, F = poses64.shape[:2]
    dof = robot.dof
    mask = None if frame_mask is None else task64.mask.cpu()
    options = frame_options or {}
    S = max(config.seeds_per_target, 1 if user is None or user.ndim == 2 else int(user.shape[1]))
    q = robot.neutral().expand(B, dof).clone()
    all_q = q[:, None].expand(B, S, dof).clone()
    all_converged = torch.ones(B, S, dtype=torch.bool, device=robot.device)
    iterations = torch.zeros(B, dtype=torch.long, device=robot.device)
    seed_index = torch.zeros(B, dtype=torch.long, device=robot.device)
    spent = {"iterate": 0.0, "refine": 0.0, "judge": 0.0}
    for k, group in enumerate(robot.frame_groups):
        frames = tuple(robot.frames[f] for f in group)
        one = len(group) == 1
        part = robot.sub_robot(frames, frame_dim=not one)
        rows = torch.arange(B) if mask is None else torch.nonzero(mask[:, list(group)].any(1))[:, 0]
        if rows.numel() == 0:
            continue
        cols = torch.tensor([robot.joint_names.index(n) for n in part.joint_names], device=robot.device)
        targets = poses64[rows.to(poses64.device)][:, list(group)]
        kwargs: dict = {}
        cfg = config
        if one:  # one frame: its options are the solve's own settings
            own = dict(options.get(frames[0], {}))
            cfg = replace(config, **{key: own.pop(key) for key in FRAME_NUMBERS if key in own})
            kwargs = {"free_axis": free_axis, "pos_bounds": pos_bounds, "rot_bounds": rot_bounds, **own}
            targets = targets[:, 0]
        else:
            kwargs = {"free_axis": free_axis, "pos_bounds": pos_bounds, "rot_bounds": rot_bounds,
                      "frame_options": {f: v for f, v in options.items() if f in frames} or None,
                      "frame_mask": None if mask is None else mask[rows][:, list(group)]}
        seeds = None if user is None else user[rows.to(user.device)][..., cols]
        res = solve(part, targets, cfg, initial_q=seeds, generator=gen, **kwargs)
        r = rows.to(robot.device)
        q[r[:, None], cols] = res.q.to(q.dtype)
        all_q[r[:, None, None], torch.arange(S, device=robot.device)[None, :, None], cols] = res.all_q.to(q.dtype)
        all_converged[r] &= res.all_converged.to(robot.device)
        iterations[r] = torch.maximum(iterations[r], res.iterations.to(robot.device))
        if k == 0:
            seed_index[r] = res.seed_index.to(robot.device)
        for key in spent:
            spent[key] += res.timings.get(key, 0.0)
    t_judge = time.perf_counter()  # the assembled answers, judged on the whole robot
    q_out, v = polish_and_judge(robot, q, task64, replace(config, refine=False))
    spent["judge"] += time.perf_counter() - t_judge
    dev = robot.device
    pos_err, rot_err = torch.as_tensor(v.pos_err, device=dev), torch.as_tensor(v.rot_err, device=dev)
    if not robot.frame_dim:
        pos_err, rot_err = pos_err[:, 0], rot_err[:, 0]
    return IKResult(
        q=q_out.to(dev), success=torch.as_tensor(v.success, device=dev), pos_err=pos_err, rot_err=rot_err,
        within_limits=torch.as_tensor(v.within_limits, device=dev), iterations=iterations, seed_index=seed_index,
        all_q=all_q, all_converged=all_converged, all_success=None, pos_tol=config.pos_tol,
        rot_tol=task64.rot_tol(config.rot_tol), config=config,
        timings={**spent, "total": time.perf_counter() - t_start}, near_singular=None, task=task64.describe(),
        locked=dict(robot.locked), joint_names=robot.joint_names, frames=robot.frames,
    )


def _user_base(base_pose, batch: torch.Size, single: bool, robot: Robot) -> torch.Tensor:
    """The base coordinates ``(*batch, 6)`` (``batch`` = ``initial_q``'s ``(B,)`` or ``(B, K)``) of the
    user's ``initial_base_pose`` ``(B, 7)`` / ``(B, 4, 4)`` (every seed of a target) or ``(B, K, ...)``,
    with the tensor's graph (for ``differentiable``)."""
    shape = tuple(np.shape(base_pose))
    if single and shape in ((7,), (4, 4)):
        base_pose = base_pose[None] if isinstance(base_pose, torch.Tensor) else np.asarray(base_pose)[None]
    T = check_poses("initial_base_pose", base_pose, dims=None, device=robot.device)
    lead = tuple(T.shape[:-2])
    if lead != tuple(batch) and not (len(batch) == 2 and lead == tuple(batch[:1])):
        want = f"({batch[0]}, 7)" + (f" or ({batch[0]}, {batch[1]}, 7)" if len(batch) == 2 else "")
        raise InputError(f"initial_base_pose: expected shape {want} (or 4 x 4 poses) for initial_q of shape "
                         f"{tuple(batch) + (robot.dof,)}, got {shape}", argument="initial_base_pose")
    coords = base_coordinates(T)  # float64, then the solver's dtype
    if len(batch) == 2 and coords.ndim == 2:
        coords = coords[:, None].expand(*batch, 6)
    return coords.to(robot.dtype)


def _target_count(targets) -> int:
    """``B`` of ``targets`` as :func:`solve` reads them (1 for a single pose or an odd shape, which
    the checks refuse later), without converting them."""
    shape = tuple(getattr(targets, "shape", None) or np.shape(targets))
    if len(shape) == 3 or (len(shape) == 2 and shape != (4, 4)):
        return max(1, int(shape[0]))
    return 1


def _solve(robot, targets, config: SolveConfig, t_start: float, initial_q, generator, differentiable, free_axis,
           pos_bounds, rot_bounds, self_collision, world, margin, srdf, min_distance) -> IKResult:
    """:func:`solve` after the robot, the locked joints and the settings are resolved."""
    warn_if_beyond_dtype(config, robot.dtype, stacklevel=4)
    if not isinstance(differentiable, bool):
        raise InputTypeError(f"differentiable: expected a bool, got {type(differentiable).__name__}")
    if differentiable and not isinstance(targets, torch.Tensor):
        raise InputTypeError(f"targets: differentiable=True needs a torch.Tensor, got {type(targets).__name__}")
    graph_targets = None
    if isinstance(targets, torch.Tensor):
        if targets.device != robot.device:
            raise InputTypeError(f"targets: on device {targets.device}, the robot on {robot.device}; move one of them")
        graph_targets = targets
        targets = targets.detach()  # the solve itself is not differentiated (see differentiable)
    poses64 = check_poses("targets", targets, single=True, device=robot.device)
    single = poses64.ndim == 2
    if single:
        poses64 = poses64[None]
    B = poses64.shape[0]
    gen = solver_generator(generator, robot.device)
    if initial_q is not None and single and np.ndim(initial_q) == 1:
        initial_q = initial_q[None] if isinstance(initial_q, torch.Tensor) else np.asarray(initial_q)[None]
    graph_q0 = initial_q if isinstance(initial_q, torch.Tensor) else None  # only a tensor carries a graph
    if isinstance(initial_q, torch.Tensor):
        initial_q = initial_q.detach()
    check_costs(config.costs, robot, config.method)
    checked = check_collision_arguments(self_collision, world, margin, srdf, min_distance, rows=B)
    collision = None if checked is None else collision_task(robot, B, **checked.solve_kwargs())
    blocked = None  # (B,) targets whose world touches a link that a locked joint holds: never clear
    if collision is not None:
        blocked, held = robot.oracle.held_contacts(collision)
        if held:
            warnings.warn(
                f"world: link(s) {', '.join(held)}, which no variable moves (locked: {', '.join(robot.locked)}), "
                f"touch an obstacle in the world of {int(blocked.sum())} of {B} targets: those can have no "
                f"collision-free answer", StaticCollisionWarning, stacklevel=3)
        blocked = torch.from_numpy(blocked).to(robot.device) if held else None
    task64 = frame_task(
        poses64, free_axis=free_axis, pos_bounds=pos_bounds, rot_bounds=rot_bounds,
        pos_weight=config.pos_weight, rot_weight=config.rot_weight,
    )
    compiled = _compiled_engine(robot, config, task64, B, collision)
    per_target = compiled or _per_target_engine(robot, config, B, collision)
    poses = poses64 if per_target else poses64.to(robot.dtype)  # the per-target LM works in float64
    task = task64 if per_target else task64.to(robot.dtype)
    seeds = make_seeds(robot, poses, config.seeds_per_target, initial_q, config.seeding, gen, config.library_size,
                       fixed_library=per_target, dtype=torch.float64 if per_target else None)

    # First pass: the frame task alone (most answers are clear); coal judges each target's candidates
    # best first until one is clear.
    result = None
    if per_target:
        seeds64 = host64(seeds)
        if (initial_q is None and robot.closed_form is not None and B <= _EXACT_MAX_TARGETS and config.stop_when_solved
                and not config.judge_all_seeds and isinstance(task64, PoseTask) and task64.rot_weight > 0):
            result = _exact_answers(robot, task64, seeds64, config, t_start)
        if result is None:
            engine = compiled_lm if compiled else pinocchio_lm
            lm, seed_cost = engine(robot, task64.to(torch.float64, "cpu"), seeds64, config, gen), None
    else:
        lm, seed_cost = _iterate(robot, task, seeds, config, gen, None, all_seeds=collision is not None)
    if result is None:
        from_seed = lm.from_seed
        t_iter = time.perf_counter()
        result = _finish(robot, task64, lm, config, t_start, t_iter, seed_cost, collision, min_distance)
    elif differentiable:
        from_seed = torch.ones(seeds.shape[:2], dtype=torch.bool, device=robot.device)  # every slot its seed

    unsolved = None if collision is None else ~result.success
    if blocked is not None:  # no seed can clear them: not worth a second pass
        unsolved = unsolved & ~blocked
    if unsolved is not None and bool(unsolved.any()):
        # Second pass for the targets without a collision-free answer: the collision task stacked
        # under the frame task, from the user's seeds and fresh ones whose spheres are clear.
        t2 = time.perf_counter()
        failed = torch.nonzero(unsolved)[:, 0]
        S = seeds.shape[1]
        rows2 = collision.take(failed.repeat_interleave(S))
        q2 = prefer_clear(robot, rows2, random_seeds(robot, len(failed) * S, "uniform", gen),
                          lambda k: random_seeds(robot, k, "uniform", gen)).reshape(len(failed), S, -1)
        if initial_q is not None:  # the user's seeds first again (a warm start stays on its branch)
            n_user = min(S, 1 if initial_q.ndim == 2 else int(initial_q.shape[1]))
            q2[:, :n_user] = seeds[failed, :n_user]
        coll2 = collision.take(failed)
        config2 = replace(config, max_iters=min(config.max_iters, _SECOND_PASS_ITERS))
        lm2, cost2 = _iterate(robot, task.take(failed), q2, config2, gen, coll2,
                              mesh_check(robot, coll2))
        t2_iter = time.perf_counter()
        sub = _finish(robot, task64.take(failed.cpu()), lm2, config, t2, t2_iter, cost2, collision.take(failed),
                      min_distance)
        result = _merge_rows(result, failed, sub, t2_iter - t2)
        from_seed = from_seed.clone()
        from_seed[failed[sub.success.to(failed.device)]] = False  # random draws, not the user's seeds
    result.timings["total"] = time.perf_counter() - t_start  # (the result's own dict, built by _finish)
    if differentiable:
        result = attach_gradients(robot, result, graph_targets, task64, graph_q0, from_seed)
    return result


_EXACT_MAX_TARGETS = 8
"""Targets up to which a closed-form robot's solve first tries :func:`_exact_answers` (the per-target
LM's loop over a few targets, ``pinocchio_lm._one_by_one``, is what it stands in for)."""


def _exact_answers(robot, task64: PoseTask, seeds64: np.ndarray, cfg: SolveConfig, t_start: float) -> IKResult | None:
    """The per-target engine's result, without its machinery, where every target's first seed
    ``seeds64[:, 0]`` (the closed form's first branch inside the limits) is exact and Pinocchio
    accepts it; None otherwise (the engine then runs as usual). The same result: the LM would stop
    on those seeds at its first evaluation (:func:`first_seeds_converged`), keep every other slot's
    seed, and :func:`_finish` would pick slot 0 and judge it as here; a one-target solve costs a
    third of the engine's path (its bookkeeping is most of a call where nothing iterates)."""
    all_q = wrap_continuous(robot, torch.from_numpy(seeds64))
    q0 = all_q.numpy()[:, 0]
    if not first_seeds_converged(robot, task64, q0, cfg):
        return None
    t_iter = time.perf_counter()
    spent = {"refine": 0.0, "judge": 0.0}
    q, v = polish_and_judge(robot, q0, task64, cfg, timings=spent, polished=True, jacobian=True)
    if not v.success.all():
        return None
    B, S = seeds64.shape[:2]
    converged = np.zeros((B, S), dtype=bool)
    converged[:, 0] = True
    timings = {"iterate": t_iter - t_start, **spent}
    return _result(robot, task64, cfg, q, v.success, v.pos_err, v.rot_err, v.within_limits,
                   from_host(np.zeros(B, dtype=np.int64), robot.device), np.zeros(B, dtype=np.int64), all_q,
                   from_host(converged, robot.device), None, timings, t_start, v.jacobian)


def _per_target_engine(robot, config: SolveConfig, n_targets: int, collision) -> bool:
    """Whether a single-frame solve iterates on the per-target Pinocchio LM (``SolveConfig.engine``):
    a few targets, or a robot whose closed form seeds every target with exact branches."""
    if config.method != "lm" or config.costs or collision is not None or config.engine == "batched":
        return False
    return (config.engine == "pinocchio" or n_targets <= PINOCCHIO_MAX_TARGETS
            or (config.seeding == "library" and robot.closed_form is not None))


def _compiled_engine(robot, config: SolveConfig, task64: FrameTask, n_targets: int, collision) -> bool:
    """Whether a single-frame solve iterates in the compiled kernel (``batchik.solver.compiled``), on the
    CPU, for a task it knows: asked for (``engine="compiled"``), or with ``"auto"`` past
    ``PINOCCHIO_MAX_TARGETS`` targets on a robot without a closed form (where ``auto`` took the batched
    LM: 1,000 targets of Kinova, TIAGo, xArm7, Z1 4-7x faster at the same judged success,
    benchmarks/bench_compiled.py). Otherwise the engine ``auto`` would take."""
    if (config.method != "lm" or config.costs or collision is not None or robot.device.type != "cpu"
            or config.engine not in ("compiled", "auto") or not compiled_supports(robot, task64)):
        return False
    return config.engine == "compiled" or (
        n_targets > PINOCCHIO_MAX_TARGETS and not (config.seeding == "library" and robot.closed_form is not None))


_DEFAULTS = SolveConfig()  # immutable: built once, as its validation costs a one-target solve ~50 us


def _config(config: SolveConfig | None, settings: dict) -> SolveConfig:
    if config is None:
        config = _DEFAULTS
    elif not isinstance(config, SolveConfig):
        raise InputTypeError(f"config: expected a SolveConfig, got {type(config).__name__}")
    unknown = sorted(set(settings) - set(SolveConfig.field_names())) if settings else None
    if unknown:
        raise InputTypeError(
            f"solve: unknown setting(s) {unknown}; SolveConfig has {', '.join(SolveConfig.field_names())}"
        )
    return replace(config, **settings) if settings else config


_FIRST_WAVE = 2
"""Seeds per target the batched LM starts with (the rest join for the targets unsolved after a few
iterations: ``lm_solve(first_wave=)``): one of the first two (the nearest library poses) solves
most targets, and each problem less makes every iteration cheaper (a humanoid's problem-iteration
costs ~10x a single arm's; Panda 1,000 / 10,000 targets: 1.15x / 1.2-1.4x faster than all six at once)."""


def _iterate(robot, task, seeds: torch.Tensor, config: SolveConfig, gen, collision, verify=None,
             all_seeds: bool = False):
    """The batched LM (or autograd) on ``seeds (B, S, dof)``, in chunks that bound the memory of
    B x S problems, then the costs' null-space pass; returns the :class:`LMOutput` and the costs of
    every seed ``(B, S)`` (``None`` without costs). ``verify``: see :func:`batchik.solver.lm.lm_solve`
    (``targets`` index ``task``'s rows). ``all_seeds``: every seed runs from the first iteration
    (collisions judged later pick among them), not :data:`_FIRST_WAVE` first."""
    B, S = seeds.shape[:2]
    per_chunk = max(1, config.max_problems // S)
    # Every seed from the start where they all count: a cost picks among the converged ones, the
    # collision pass among the clear ones, and stop_when_solved=False asks for all of them.
    every = robot.serial and (all_seeds or collision is not None or bool(config.costs) or not config.stop_when_solved)
    first_wave = None if every else _FIRST_WAVE
    outs = []
    for i in range(0, B, per_chunk):
        chunk = slice(i, i + per_chunk)
        ctask = None if collision is None else collision.take(chunk)
        if config.method == "lm":
            check = None if verify is None else (lambda t, q, i=i: verify(t + i, q))
            outs.append(lm_solve(robot, task.take(chunk), seeds[chunk], config, gen, ctask, check,
                                 first_wave=first_wave))
        else:
            outs.append(autograd_solve(robot, task.take(chunk), seeds[chunk], config, gen, ctask))
    lm = outs[0] if len(outs) == 1 else replace(outs[0], **{  # the chunks' tensors end to end (``polished`` alike)
        f.name: torch.cat([getattr(o, f.name) for o in outs]) for f in fields(LMOutput)
        if isinstance(getattr(outs[0], f.name), torch.Tensor)})
    seed_cost = None
    if config.costs:
        if config.method == "lm" and config.cost_iters:
            lm = replace(lm, q=lower_costs_in_null_space(robot, task, lm.q, config, config.cost_iters))
            if collision is not None:  # the null-space moves may have changed the contacts
                lm = replace(lm, depth=_depth(robot, collision, lm.q))
        with torch.no_grad():
            seed_cost = total_cost(config.costs, robot, lm.q)  # (B, S)
    return lm, seed_cost


def _depth(robot, collision, q: torch.Tensor) -> torch.Tensor:
    """``(B, S)`` the collision depth of the spheres at ``q (B, S, dof)`` (0: clear)."""
    B, S, dof = q.shape
    every = collision.take(torch.arange(B, device=q.device).repeat_interleave(S))
    with torch.no_grad():
        return every.evaluate(robot, segment_frames(robot, q.reshape(B * S, dof)), jacobian=False).depth.reshape(B, S)


def _merge_rows(result: IKResult, rows: torch.Tensor, sub: IKResult, extra_iterate: float) -> IKResult:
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


def _finish(
    robot, task64: FrameTask, lm: LMOutput, cfg: SolveConfig, t_start: float, t_iter: float, seed_cost=None,
    collision=None, distances: bool = False,
) -> IKResult:
    B, S, dof = lm.q.shape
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
    score_all = score(lm.pos_err.detach().cpu().numpy(), lm.rot_err.detach().cpu().numpy())
    if collision is not None:
        score_all = collision_score(torch.from_numpy(score_all), lm.depth.detach().cpu().double()).numpy()
    order = np.argsort(np.where(score_all <= 1, 0.0, score_all), axis=1, kind="stable")
    if seed_cost is not None:
        key = np.where(score_all <= 1, seed_cost.detach().cpu().double().numpy(), np.inf)
        order = np.take_along_axis(order, np.argsort(np.take_along_axis(key, order, 1), axis=1, kind="stable"), 1)
    all_q = wrap_continuous(robot, lm.q)
    all_q64 = all_q.double().cpu().numpy()

    spent = {"refine": 0.0, "judge": 0.0}
    # A few targets' near_singular from the Jacobians of the judge's own Pinocchio pass (cheaper than
    # batchik's batched Jacobian there; rotating the axes leaves the singular values).
    judge_jacobian = robot.serial and B <= PINOCCHIO_MAX_TARGETS

    def polish(rows: np.ndarray, rank: int):
        seed = order[rows, rank]
        q_out, verdict = polish_and_judge(
            robot, all_q64[rows, seed], task64 if len(rows) == B else task64.take(torch.as_tensor(rows)), cfg,
            timings=spent,
            collision=None if collision is None else collision.take(torch.as_tensor(rows, device=robot.device)),
            distances=distances, polished=lm.polished, jacobian=judge_jacobian,
        )
        return seed, q_out, verdict

    rows = np.arange(B)
    seed, q_out, v = polish(rows, 0)
    seed_index = seed.copy()
    q_best = q_out.clone()
    pos_err, rot_err, within, success = v.pos_err.copy(), v.rot_err.copy(), v.within_limits.copy(), v.success.copy()
    free = None if v.collision_free is None else v.collision_free.copy()
    dist = None if v.min_distance is None else v.min_distance.copy()
    J_best = None if v.jacobian is None else v.jacobian.copy()
    # A best seed that fails in float64 (rare) gives way to the next-best ones.
    # With collisions judged, every seed is a candidate: another solution may be the clear one.
    for rank in range(1, S if collision is not None else min(S, 1 + cfg.fallback_seeds)):
        failed = np.nonzero(~success)[0]
        if len(failed) == 0:
            break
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
        if J_best is not None:
            J_best[take] = v2.jacobian[better]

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
    return _result(robot, task64, cfg, q_best, success, pos_err, rot_err, within, lm.iterations, seed_index, all_q,
                   lm.converged, all_success, timings, t_start, J_best, free, dist, collision)


def _result(robot, task64: FrameTask, cfg: SolveConfig, q: torch.Tensor, success: np.ndarray, pos_err: np.ndarray,
            rot_err: np.ndarray, within: np.ndarray, iterations: torch.Tensor, seed_index: np.ndarray,
            all_q: torch.Tensor, all_converged: torch.Tensor, all_success: torch.Tensor | None, timings: dict,
            t_start: float, J: np.ndarray | None = None, free: np.ndarray | None = None, dist: np.ndarray | None = None,
            collision=None) -> IKResult:
    """The :class:`IKResult` of a solve's chosen answers (Pinocchio's verdict on them: ``success``,
    ``pos_err``, ``rot_err``, ``within``, ``free``, ``dist`` numpy ``(B,)``; ``J`` their Jacobians, for
    ``near_singular``), on the robot's device; ``timings`` gets its ``"total"``."""
    dev = robot.device
    timings["total"] = time.perf_counter() - t_start
    q = q if q.device == dev else q.to(dev)  # (a no-op .to() costs a one-target solve 0.7 us, twice)
    if all_q.dtype != robot.dtype:  # (the per-target LM's are float64; the exact answers' on the host)
        # wrapped again once rounded: a float64 angle just above -pi becomes float32's -pi, below it
        all_q = wrap_continuous(robot, all_q.to(dev, robot.dtype))
    return IKResult(
        q=q,
        success=from_host(success, dev),
        pos_err=from_host(pos_err, dev),
        rot_err=from_host(rot_err, dev),
        within_limits=from_host(within, dev),
        iterations=iterations,
        seed_index=from_host(seed_index, dev),
        all_q=all_q.to(dev),
        all_converged=all_converged,
        all_success=all_success,
        pos_tol=cfg.pos_tol,
        rot_tol=task64.rot_tol(cfg.rot_tol),
        config=cfg,
        timings=timings,
        near_singular=None if not robot.serial else near_singular(robot, q, J=J),
        task=task64.describe(),
        locked=dict(robot.locked),
        joint_names=robot.joint_names,
        collision_free=None if free is None else from_host(free, dev),
        min_distance=None if dist is None else from_host(dist, dev),
        collision=None if collision is None else collision.describe(),
    )
