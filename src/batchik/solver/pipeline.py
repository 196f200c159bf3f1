"""``solve()``: the solver's stages in order, each in its own module.

1. problem (``problem.py``): the targets, the user's seeds, the costs and the collision arguments
   checked once, and the float64 frame task built from them (:class:`~batchik.solver.problem.Problem`);
2. engine (``engines.py``): :func:`~batchik.solver.engines.select_engine` picks the engine for the
   problem and the settings (``SolveConfig.engine``, ``method``);
3. seeds (``seeding.py``): the user's seeds first, then the closed form's branches, the library's
   nearest poses, uniform draws; float64 for the per-target engines;
4. the engine's pass (:meth:`Engine.run <batchik.solver.engines.Engine.run>`, the torch engines in
   chunks here, then the costs' null-space pass), and with a collision task a second pass with it
   stacked for the targets without a clear answer;
5. finish (``finish.py``): the seeds ranked, the best polished and judged by Pinocchio in float64,
   the result built; ``implicit.py`` attaches the gradients of ``differentiable``.

A robot of several frames or a floating base takes the same stages on ``robot.solver_robot``; frame
groups that share no variable are solved apart (re-entering :func:`solve`), then judged together.
"""

from __future__ import annotations

import time
from dataclasses import fields, replace

import numpy as np
import torch

from ..checks import check_base_pose, check_poses
from ..collision.world import World
from ..errors import InputError, InputTypeError
from ..kinematics import base_coordinates, segment_frames
from ..host import host64
from ..loading import sub_robot
from ..robots import Robot
from ..tasks import (
    CostTerm,
    LimitMarginCost,
    PostureCost,
    ResidualCost,
    ScalarCost,
    total_cost,
)
from .config import SolveConfig, updated
from .engines import Engine, ExactAnswers, select_engine
from .finish import finish, make_result, merge_rows, mesh_check, on_robot, polish_and_judge
from .implicit import UnsolvedTargetWarning, attach_gradients
from ..tasks.frames import FRAME_NUMBERS
from .lm import LMOutput, prefer_clear
from .one_target import solve_one_target, takes_one_target
from .problem import Problem, frame_problem, frames_problem
from .result import IKResult
from .secondary import lower_costs_in_null_space
from .seeding import align_base, make_seeds, random_seeds, solver_generator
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

_RESOLVE_ROUNDS = 5
"""Rounds of fresh seeds a tree's colliding targets get on the compiled kernel before the collision
task's pass (:func:`_resolve_tree`)."""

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
    extra_tasks: tuple | None = None,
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
        extra_tasks: ``batchik.problem.Relative`` / ``CenterOfMass`` tasks for a robot of several frames
            (the frames they name among ``robot.frames``; a task list states them itself): stacked after
            the frame tasks, their errors ``pos_err[:, F + k]``, ``rot_err[:, F + k]`` (``batchik.tasks.relative``,
            ``batchik.tasks.com``).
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
        from .goalset import chooses, solve_choosing

        if chooses(targets):  # a GoalSet or a Nearest: solves of the plain tasks, then a choice
            return solve_choosing(robot, targets, config, initial_q=initial_q, generator=generator,
                                  differentiable=differentiable, locked=locked, min_distance=min_distance,
                                  initial_base_pose=initial_base_pose, given=dict(
                free_axis=free_axis, pos_bounds=pos_bounds, rot_bounds=rot_bounds, self_collision=self_collision,
                world=world, margin=margin, srdf=srdf, frame_mask=frame_mask, frame_options=frame_options),
                                  solve=solve, **settings)
        args = to_arguments(robot, targets, config=config, settings=settings, locked=locked, given=dict(
            free_axis=free_axis, pos_bounds=pos_bounds, rot_bounds=rot_bounds, self_collision=self_collision,
            world=world, margin=margin, srdf=srdf, frame_mask=frame_mask, frame_options=frame_options,
            extra_tasks=extra_tasks))
        return args.result(solve(args.robot, args.targets, config, initial_q=initial_q, generator=generator,
                                 differentiable=differentiable, min_distance=min_distance,
                                 initial_base_pose=initial_base_pose, **args.keywords, **args.settings))
    if locked is not None:
        robot = robot.lock(locked)
    config = _config(config, settings)
    if (initial_q is None and differentiable is False and free_axis is None and pos_bounds is None
            and rot_bounds is None and self_collision is False and world is None and type(margin) is float
            and margin == 0.0 and srdf is None and min_distance is False and frame_mask is None
            and frame_options is None and initial_base_pose is None and extra_tasks is None
            and takes_one_target(robot, targets, config)):  # the common one-target call, by its stages directly
        return solve_one_target(robot, targets, config, generator, t_start)
    n_threads = solve_threads(config.threads, _target_count(targets) * config.seeds_per_target, robot.device)
    with torch_threads(n_threads):
        if initial_base_pose is not None and not robot.floating:
            check_base_pose("initial_base_pose", initial_base_pose, robot, ())  # refused: says why
        if not robot.serial:
            return _solve_tree(robot, targets, config, t_start, initial_q, generator, differentiable, free_axis,
                               pos_bounds, rot_bounds, self_collision, world, frame_mask, frame_options,
                               initial_base_pose, margin=margin, srdf=srdf, min_distance=min_distance,
                               extra_tasks=extra_tasks)
        if extra_tasks:
            raise InputError(f"extra_tasks: {robot.name} has one end frame on a fixed base; a Relative or "
                             "CenterOfMass task needs the frames it names (a task list loads them)",
                             argument="extra_tasks")
        if frame_mask is not None or frame_options is not None:
            name = "frame_mask" if frame_mask is not None else "frame_options"
            raise InputError(f"{name}: {robot.name} has one end frame ({robot.ee!r}); load it with a list of frames",
                             argument=name)
        return _solve(robot, targets, config, t_start, initial_q, generator, differentiable, free_axis, pos_bounds,
                      rot_bounds, self_collision, world, margin, srdf, min_distance)


def _solve_tree(robot, targets, config: SolveConfig, t_start: float, initial_q, generator, differentiable, free_axis,
                pos_bounds, rot_bounds, self_collision, world, frame_mask, frame_options,
                initial_base_pose=None, *, margin=0.0, srdf=None, min_distance=False, extra_tasks=None) -> IKResult:
    """:func:`solve` for a robot of several frames or a floating base: the frame tasks of every frame
    stacked (``batchik.tasks.FramesTask``) on the solver's variables (``robot.solver_robot``). With
    collisions, as :func:`_solve`: the frame tasks alone first, coal judging every seed, then the
    collision task stacked under them for the targets without a clear answer (a floating base's
    spheres move with its coordinates: the same task on ``solver_robot``)."""
    if config.costs and robot.floating:
        raise InputError("costs: not supported yet with a floating base", argument="costs")
    if extra_tasks and (differentiable or self_collision or world is not None or config.method != "lm"):
        what = "differentiable=True" if differentiable else "method=" + repr(config.method) if config.method != "lm" \
            else "collisions"
        raise InputError(f"extra_tasks: Relative / CenterOfMass tasks are not supported yet with {what}",
                         argument="extra_tasks")
    problem = frames_problem(robot, targets, config, initial_q, differentiable, free_axis, pos_bounds, rot_bounds,
                             frame_mask, frame_options, self_collision, world, margin, srdf, min_distance, stacklevel=4,
                             extra_tasks=extra_tasks)
    gen = solver_generator(generator, robot.device)
    solver, task64, poses64, collision = problem.robot, problem.task64, problem.poses64, problem.collision
    # Groups of frames that share no variable are solved apart when some frame's rotation is judged: a
    # seed rarely fits two arms' poses at once (Baxter 1,000: 2.3x faster apart), while position-only
    # fingertips converge together in a few iterations (Allegro 10,000: 1.9x slower apart).
    if (len(robot.frame_groups) > 1 and task64.judges_rotation and not differentiable and not config.costs
            and not config.judge_all_seeds and collision is None  # (apart, one arm would not see the other)
            and not task64.extras):  # (nor a relative target the other frame)
        return _solve_groups(robot, poses64, task64, config, t_start, problem.initial_q, gen, frame_mask,
                             frame_options, free_axis, pos_bounds, rot_bounds)
    if initial_base_pose is not None and problem.initial_q is None:
        raise InputError("initial_base_pose: goes with initial_q (the joints of the seeds it places)",
                         argument="initial_base_pose")
    graph_base = None  # the user's seeds' base coordinates with their graph, for differentiable
    q_user = problem.initial_q
    if q_user is not None and solver is not robot:
        coords = q_user.new_zeros(*q_user.shape[:-1], 6)
        if initial_base_pose is not None:
            graph_base = _user_base(initial_base_pose, q_user.shape[:-1], problem.single, robot)
            coords = graph_base.detach()
        q_user = torch.cat([coords, q_user], dim=-1)
    engine = select_engine(problem, config)
    seeds = make_seeds(solver, poses64[:, 0].to(robot.dtype), config.seeds_per_target, q_user, config.seeding, gen,
                       config.library_size, task=problem.task, user_base=initial_base_pose is not None)
    lm, seed_cost = _iterate(problem, engine, seeds, config, gen, None)
    result = finish(solver, task64, lm, config, t_start, time.perf_counter(), seed_cost, collision, min_distance)
    from_seed = lm.from_seed
    unsolved = None if collision is None else ~result.success
    if problem.blocked is not None:  # no seed can clear them: not worth a second pass
        unsolved = unsolved & ~problem.blocked
    if unsolved is not None and bool(unsolved.any()):
        result, from_seed = _second_pass_tree(problem, engine, seeds, q_user, unsolved, config, gen, result,
                                              from_seed, min_distance)
        result.timings["total"] = time.perf_counter() - t_start
    if differentiable:  # on the solver's variables: the base's coordinates carry gradients too
        result = attach_gradients(solver, result, problem.graph_targets, task64, problem.graph_q0, from_seed,
                                  graph_base)
    return on_robot(robot, result, t_start)


def _second_pass_tree(problem: Problem, engine, seeds, initial_q, unsolved, config: SolveConfig, gen, result,
                      from_seed, min_distance):
    """:func:`_solve`'s second pass for a tree (``problem.robot``: the solver robot): the targets
    ``unsolved (B,)`` again with the collision task stacked, from the user's seeds and fresh ones
    whose spheres are clear (a floating base placed on the targets); on the compiled engine first
    fresh seeds on the frame task alone (:func:`_resolve_tree`), then the collision task stacked for
    those still colliding. Returns the merged result and ``from_seed``."""
    solver, task, collision = problem.robot, problem.task, problem.collision
    S = seeds.shape[1]
    if engine.host:  # the compiled kernel: colliding answers solved again, the collision task's pass after
        result, from_seed, unsolved = _resolve_tree(problem, engine, S, unsolved, config, gen, result, from_seed,
                                                    min_distance)
        if not bool(unsolved.any()):
            return result, from_seed
    t2 = time.perf_counter()
    failed = torch.nonzero(unsolved)[:, 0]
    every = failed.repeat_interleave(S)
    rows2, targets2 = collision.take(every), task.take(every)
    q2 = random_seeds(solver, len(every), "uniform", gen)
    if solver.base_coordinates:
        q2 = align_base(solver, q2, targets2)
    if not engine.host:  # (the compiled pass's stacked rows push its draws clear: no torch evaluations)
        q2 = prefer_clear(solver, rows2, q2, lambda k: random_seeds(solver, k, "uniform", gen), targets2)
    q2 = q2.reshape(len(failed), S, -1)
    if initial_q is not None:  # the user's seeds first again (a warm start stays on its branch)
        n_user = min(S, 1 if initial_q.ndim == 2 else int(initial_q.shape[1]))
        q2[:, :n_user] = seeds[failed, :n_user]
    part = problem.take(failed)
    coll2 = part.collision
    config2 = replace(config, max_iters=min(config.max_iters, _SECOND_PASS_ITERS))
    lm2, cost2 = _iterate(part, engine, q2, config2, gen, coll2, mesh_check(solver, coll2))
    t2_iter = time.perf_counter()
    sub = finish(solver, problem.task64.take(failed.cpu()), lm2, config, t2, t2_iter, cost2, coll2, min_distance)
    result = merge_rows(result, failed, sub, t2_iter - t2)
    from_seed = from_seed.clone()
    from_seed[failed[sub.success.to(failed.device)]] = False  # random draws, not the user's seeds
    return result, from_seed


def _resolve_tree(problem: Problem, engine, S: int, unsolved, config: SolveConfig, gen, result, from_seed,
                  min_distance):
    """:func:`_second_pass_tree`'s first stage on a host engine (the compiled kernel, which iterates the
    frame task alone): the targets ``unsolved (B,)`` solved again from ``S`` fresh seeds each, every
    seed iterated (``stop_when_solved=False``: each converged one is a candidate), the candidates
    judged on the meshes best first, up to ``_RESOLVE_ROUNDS`` rounds while some stay without a clear
    answer; as a per-target loop re-solves a colliding answer from another start, for all of them at
    once. Talos with self-collision, a floor and a table (benchmarks/bench_wholebody_collision.py,
    1,000 targets): 24% of the first answers collide, 0.7% after five rounds (every seed of a round
    iterated left 7 targets, the first converged seed only in eight rounds 17: the few that collide
    again and again are the collision pass's, ~0.1 s a target). Returns the merged result,
    ``from_seed`` and the targets still unsolved."""
    solver, task = problem.robot, problem.task
    every_seed = replace(config, stop_when_solved=False)
    for _ in range(_RESOLVE_ROUNDS):
        failed = torch.nonzero(unsolved)[:, 0]
        if failed.numel() == 0:
            break
        t2 = time.perf_counter()
        every = failed.repeat_interleave(S)
        q2 = random_seeds(solver, len(every), "uniform", gen)
        if solver.base_coordinates:
            q2 = align_base(solver, q2, task.take(every))
        part = problem.take(failed)
        lm2 = engine.run(part, q2.reshape(len(failed), S, -1), every_seed, gen)
        t2_iter = time.perf_counter()
        sub = finish(solver, problem.task64.take(failed.cpu()), lm2, config, t2, t2_iter, None, part.collision,
                     min_distance)
        result = merge_rows(result, failed, sub, t2_iter - t2)
        solved = failed[sub.success.to(failed.device)]
        from_seed = from_seed.clone()
        from_seed[solved] = False  # random draws, not the user's seeds
        unsolved = unsolved.clone()
        unsolved[solved] = False
    return result, from_seed, unsolved


def _solve_groups(robot, poses64, task64, config: SolveConfig, t_start: float, user: torch.Tensor | None, gen,
                  frame_mask, frame_options, free_axis, pos_bounds, rot_bounds) -> IKResult:
    """:func:`solve` for a robot whose frames fall into groups that share no variable
    (``robot.frame_groups``: Baxter's two arms, a hand's fingers): each group is solved on its own
    (``batchik.loading.sub_robot``; one frame takes the single-frame path), every row where one of its frames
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
        part = sub_robot(robot, frames, frame_dim=not one)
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
    pos_err, rot_err = (v.pos_err, v.rot_err) if robot.frame_dim else (v.pos_err[:, 0], v.rot_err[:, 0])
    return make_result(robot, task64, config, q_out, v.success, pos_err, rot_err, v.within_limits, iterations,
                       seed_index.cpu().numpy(), all_q, all_converged, None, spent, t_start, frames=robot.frames)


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
    """:func:`solve` after the robot, the locked joints and the settings are resolved, on a single-frame
    fixed-base robot: the problem, its engine, the seeds, the engine's pass, the finish; with a
    collision task, a second pass for the targets without a collision-free answer."""
    problem = frame_problem(robot, targets, config, initial_q, differentiable, free_axis, pos_bounds, rot_bounds,
                            self_collision, world, margin, srdf, min_distance, stacklevel=4)
    gen = solver_generator(generator, robot.device)
    engine = select_engine(problem, config)
    host = engine.host  # the per-target engines work in float64
    seeds = make_seeds(robot, problem.poses64 if host else problem.poses64.to(robot.dtype), config.seeds_per_target,
                       problem.initial_q, config.seeding, gen, config.library_size, fixed_library=host,
                       dtype=torch.float64 if host else None)

    # First pass: the frame task alone (most answers are clear); coal judges each target's candidates
    # best first until one is clear.
    result = None
    if host:
        seeds64 = host64(seeds)
        if isinstance(engine, ExactAnswers):
            result = engine.answers(problem, seeds64, config, t_start)
        if result is None:
            lm, seed_cost = engine.run(problem, seeds64, config, gen), None
    else:
        lm, seed_cost = _iterate(problem, engine, seeds, config, gen, None)
    collision = problem.collision
    if result is None:
        from_seed = None  # (lm.from_seed, read where a gradient or a second pass needs it: a tensor made)
        t_iter = time.perf_counter()
        result = finish(robot, problem.task64, lm, config, t_start, t_iter, seed_cost, collision, min_distance)
    elif differentiable:
        from_seed = torch.ones(seeds.shape[:2], dtype=torch.bool, device=robot.device)  # every slot its seed

    unsolved = None if collision is None else ~result.success
    if problem.blocked is not None:  # no seed can clear them: not worth a second pass
        unsolved = unsolved & ~problem.blocked
    if unsolved is not None and bool(unsolved.any()):
        # Second pass for the targets without a collision-free answer: the collision task stacked
        # under the frame task, from the user's seeds and fresh ones whose spheres are clear.
        t2 = time.perf_counter()
        failed = torch.nonzero(unsolved)[:, 0]
        S = seeds.shape[1]
        rows2 = collision.take(failed.repeat_interleave(S))
        q2 = prefer_clear(robot, rows2, random_seeds(robot, len(failed) * S, "uniform", gen),
                          lambda k: random_seeds(robot, k, "uniform", gen)).reshape(len(failed), S, -1)
        user = problem.initial_q
        if user is not None:  # the user's seeds first again (a warm start stays on its branch)
            n_user = min(S, 1 if user.ndim == 2 else int(user.shape[1]))
            q2[:, :n_user] = seeds[failed, :n_user]
        part = problem.take(failed)
        config2 = replace(config, max_iters=min(config.max_iters, _SECOND_PASS_ITERS))
        lm2, cost2 = _iterate(part, engine, q2, config2, gen, part.collision, mesh_check(robot, part.collision))
        t2_iter = time.perf_counter()
        sub = finish(robot, problem.task64.take(failed.cpu()), lm2, config, t2, t2_iter, cost2, part.collision,
                     min_distance)
        result = merge_rows(result, failed, sub, t2_iter - t2)
        from_seed = (lm.from_seed if from_seed is None else from_seed).clone()
        from_seed[failed[sub.success.to(failed.device)]] = False  # random draws, not the user's seeds
    result.timings["total"] = time.perf_counter() - t_start  # (the result's own dict, built by finish)
    if differentiable:
        result = attach_gradients(robot, result, problem.graph_targets, problem.task64, problem.graph_q0,
                                  lm.from_seed if from_seed is None else from_seed)
    return result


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
    return updated(config, settings) if settings else config  # (a repeated call's checked config kept)


def _iterate(problem: Problem, engine: Engine, seeds: torch.Tensor, config: SolveConfig, gen, collision,
             verify=None):
    """A torch engine (:data:`~batchik.solver.engines.BATCHED`, ``AUTOGRAD``) on ``seeds (B, S, dof)``,
    in chunks that bound the memory of B x S problems, then the costs' null-space pass; returns the
    :class:`LMOutput` and the costs of every seed ``(B, S)`` (``None`` without costs). ``collision``:
    the collision task of this pass (None: the frame task alone); ``verify``: see
    :func:`batchik.solver.lm.lm_solve` (``targets`` index ``problem``'s rows)."""
    B, S = seeds.shape[:2]
    per_chunk = max(1, config.max_problems // S)
    outs = []
    for i in range(0, B, per_chunk):
        chunk = slice(i, i + per_chunk)
        ctask = None if collision is None else collision.take(chunk)
        check = None if verify is None else (lambda t, q, i=i: verify(t + i, q))
        outs.append(engine.run(problem.take(chunk), seeds[chunk], config, gen, ctask, check))
    lm = outs[0] if len(outs) == 1 else replace(outs[0], **{  # the chunks' tensors end to end (``polished`` alike)
        f.name: torch.cat([getattr(o, f.name) for o in outs]) for f in fields(LMOutput)
        if isinstance(getattr(outs[0], f.name), torch.Tensor)})
    seed_cost = None
    if config.costs:
        robot = problem.robot
        if config.method == "lm" and config.cost_iters:
            lm = replace(lm, q=lower_costs_in_null_space(robot, problem.task, lm.q, config, config.cost_iters))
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
