"""Cartesian paths: K paths of W waypoints solved waypoint by waypoint, all K paths at once.

Waypoint ``w`` of every path is one batched :func:`batchik.solve` call (LM, Pinocchio float64
polish and judgement), warm-started from waypoint ``w - 1``'s solution with a single seed and no
random restarts, so that each path follows one branch of solutions and its joint path stays
continuous. The first waypoint starts from ``q_start`` or, without it, from a multi-start solve.

A waypoint whose warm-started solution fails the Pinocchio check, or moves some joint by more than
``jump_threshold`` from the previous waypoint, is solved again with ``retry_seeds`` seeds (the
previous solution among them); of the seeds that succeed, the one nearest the previous
configuration (smallest largest-joint change) is kept. A jump that remains is flagged, not hidden.
A path whose previous waypoint failed even so has most likely left the reachable set: its next
failures are not retried one by one; after the last waypoint, one batched multi-start solve takes
every waypoint still failed, of every path (those it solves were reachable off the path's branch).

Collisions: with ``self_collision`` or a ``world``, every solve above (the first waypoint's, the
warm starts, the retries, the final recovery) is :func:`batchik.solve` with the same collision
arguments, so a waypoint's ``success`` is Pinocchio's verdict including coal's on the URDF's real
collision geometry (``collision_free``); a warm-started answer that collides is a failure, retried
like any other (the nearest collision-free seed wins). The posture steps' start for a waypoint falls
back to the previous waypoint's (clear) solution where the steps put the spheres in contact. The
world is one for every waypoint of every path, or one per path (``K`` rows).

Continuous joints are unwrapped along each path (each waypoint's angle is the previous one plus
the short-way change), so the joint path is continuous for them too.

Redundancy: with a ``posture``, each waypoint is first approached by a few closed-loop steps of
:mod:`batchik.velocity` (Gauss-Newton on the pose error plus the posture task projected into the
Jacobian's null space), then solved as above; the LM and the polish take minimum-norm steps, so the
posture gained in the null space is kept while the end frame reaches the waypoint.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields, replace

import numpy as np
import torch

from .checks import check_int, check_number, check_poses
from .collision.world import World
from .diagnostics import near_singular
from .errors import InputError, InputTypeError
from .kinematics import check_q, segment_frames
from .lie import se3_interpolate
from .robots import Robot, joint_difference, make_generator, require_single_frame
from .solve import SolveConfig, solve
from .solve.finish import mesh_check, polish_and_judge
from .solve.lm import lm_solve
from .tasks import frame_task, tolerance_score
from .tasks.collision import CollisionTask, check_collision_arguments, collision_task
from .velocity import _control

__all__ = ["PathConfig", "PathResult", "solve_path", "interpolate_path"]


@dataclass(frozen=True)
class PathConfig:
    """Settings of :func:`solve_path`; its keyword arguments may name these fields or any
    :class:`SolveConfig` field (tolerances, weights, iterations of the per-waypoint solves)."""

    jump_threshold: float = 0.2
    """Largest change of any joint between neighbouring waypoints [rad or m] before the step
    counts as a jump: the waypoint is retried with more seeds, and flagged if the jump remains."""

    warm_iters: int = 20
    """LM iteration budget of a warm-started waypoint: from the previous waypoint's solution a few
    iterations suffice; a waypoint that is not reached within them is retried or recovered."""

    retry_seeds: int = 16
    """Seeds of a retried waypoint (the previous solution is the first of them)."""

    retry_iters: int = 20
    """LM iteration budget of a retry (every seed runs to its own convergence or stall)."""

    recovery_seeds: int = 6
    """Seeds of the final multi-start solve (with restarts) of every still-failed waypoint."""

    recovery_iters: int = 60
    """LM iteration budget of the final multi-start solve of every still-failed waypoint (an
    unreachable waypoint uses all of it; a reachable one is solved within ~20)."""

    retry_seeding: str = "uniform"
    """Seeding of retries (see :attr:`SolveConfig.seeding`); uniform draws skip the library's
    per-call FK, which costs more than it saves at these small batches."""

    posture_steps: int = 3
    """Closed-loop steps towards each waypoint with the null-space posture task (with ``posture``)."""

    posture_fraction: float = 0.5
    """Fraction of the posture error each of those steps removes in the null space (0 to 1,
    dimensionless: per step, not a rate like ``posture_gain`` [1/s] of :mod:`batchik.velocity`)."""

    solve: SolveConfig = field(default_factory=SolveConfig)
    """Settings of the per-waypoint solves; the first waypoint without ``q_start`` uses them as
    they are (multi-start), later ones with one warm-start seed and no restarts."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "jump_threshold", check_number("jump_threshold", self.jump_threshold, low=0, strict=True))
        counts = ("warm_iters", "retry_seeds", "retry_iters", "recovery_seeds", "recovery_iters")
        for name, least in [(c, 1) for c in counts] + [("posture_steps", 0)]:
            object.__setattr__(self, name, check_int(name, getattr(self, name), low=least))
        object.__setattr__(self, "posture_fraction", check_number("posture_fraction", self.posture_fraction, low=0, high=1))
        if not isinstance(self.solve, SolveConfig):
            raise InputTypeError(f"solve: expected a SolveConfig, got {type(self.solve).__name__}")


@dataclass(frozen=True, eq=False)
class PathResult:
    """The outcome of :func:`solve_path` for ``K`` paths of ``W`` waypoints.

    Attributes:
        q: ``(K, W, dof)`` joint path, robot dtype and device, inside the limits (continuous
            joints unwrapped along the path: not folded into ``(-pi, pi]``).
        success: ``(K, W)`` bool, Pinocchio float64 verdict for exactly that ``q`` (tolerances of
            ``config.solve``; within limits).
        pos_err: ``(K, W)`` float64 [m]; rot_err: ``(K, W)`` float64 [rad], from Pinocchio.
        joint_step: ``(K, W)`` largest joint change from the previous waypoint [rad or m]; at
            ``w = 0`` from ``q_start`` (0 without it).
        jumps: ``(K, W)`` bool, ``joint_step > jump_threshold`` (after retries).
        retried: ``(K, W)`` bool, waypoints solved again: with ``retry_seeds`` seeds at once, or
            in the final multi-start solve of the waypoints still failed.
        max_step: ``(K,)`` the largest ``joint_step`` of each path.
        near_singular: ``(K, W)`` bool, see :func:`batchik.diagnostics.near_singular`.
        config: the settings used.
        timings: seconds: ``"total"``, of which ``"retry"`` (retried waypoints) and
            ``"recovery"`` (the final multi-start solve of the waypoints still failed).
        collision_free: ``(K, W)`` bool, coal's verdict on the real collision geometry for exactly
            that ``q`` (``success`` requires it), when collisions were checked; else None.
        collision: what was checked (``CollisionTask.describe()``: ``self_collision``, ``world``,
            ``margin``, ``srdf``, ``spheres``), or None.
    """

    q: torch.Tensor
    success: torch.Tensor
    pos_err: torch.Tensor
    rot_err: torch.Tensor
    joint_step: torch.Tensor
    jumps: torch.Tensor
    retried: torch.Tensor
    max_step: torch.Tensor
    near_singular: torch.Tensor
    config: PathConfig
    timings: dict[str, float] = field(default_factory=dict)
    collision_free: torch.Tensor | None = None
    collision: dict | None = None

    @property
    def success_rate(self) -> float:
        """Fraction of all ``K x W`` waypoints solved."""
        return float(self.success.double().mean())

    @property
    def path_success(self) -> torch.Tensor:
        """``(K,)`` bool: every waypoint of the path solved and no jump flagged."""
        return self.success.all(-1) & ~self.jumps.any(-1)


def interpolate_path(start: object, end: object, n_waypoints: int, *, mode: str = "straight") -> torch.Tensor:
    """``(K, W, 4, 4)`` waypoints from ``start`` to ``end`` poses ``(K, 4, 4)`` or ``(K, 7)``
    (both included), evenly spaced in ``t``; ``mode`` as in :func:`batchik.lie.se3_interpolate`
    (``"straight"``: the origin on the straight segment; ``"geodesic"``: Pinocchio's
    ``SE3.Interpolate``). Dtype and device follow ``start``."""
    n_waypoints = check_int("n_waypoints", n_waypoints, low=2)
    T0 = check_poses("start", start, dims=("K",), dtype=None)
    T1 = check_poses("end", end, dims=("K",), dtype=T0.dtype, device=T0.device)
    if T1.shape != T0.shape:
        raise InputError(f"start, end: expected two batches of K poses of the same shape, got {tuple(T0.shape)} and {tuple(T1.shape)}")
    t = torch.linspace(0, 1, n_waypoints, dtype=T0.dtype, device=T0.device)
    return se3_interpolate(T0[:, None], T1[:, None], t, mode=mode)


def _path_config(config: PathConfig | None, settings: dict) -> PathConfig:
    if config is None:
        config = PathConfig()
    elif not isinstance(config, PathConfig):
        raise InputTypeError(f"config: expected a PathConfig, got {type(config).__name__}")
    own = {f.name for f in fields(PathConfig)} - {"solve"}
    path_settings = {k: v for k, v in settings.items() if k in own}
    solve_settings = {k: v for k, v in settings.items() if k not in own}
    unknown = sorted(set(solve_settings) - set(SolveConfig.field_names()))
    if unknown:
        raise InputTypeError(
            f"solve_path: unknown setting(s) {unknown}; PathConfig has {', '.join(sorted(own))} "
            f"and SolveConfig has {', '.join(SolveConfig.field_names())}"
        )
    if solve_settings:
        path_settings["solve"] = replace(config.solve, **solve_settings)
    return replace(config, **path_settings) if path_settings else config


def _check_start(robot: Robot, q_start: object, K: int) -> torch.Tensor:
    q = check_q(robot, q_start, "q_start")
    if tuple(q.shape) != (K, robot.dof):
        raise InputError(f"q_start: expected shape ({K}, {robot.dof}) (one configuration per path), got {tuple(q.shape)}")
    if not bool(torch.isfinite(q).all()):
        raise InputError("q_start: holds NaN or inf")
    inside = robot.within_limits(q)
    if not bool(inside.all()):
        k = int(torch.nonzero(~inside)[0])
        raise InputError(f"q_start: path {k}'s configuration {q[k].tolist()} is outside the joint limits")
    return q.detach()


class _PathCollision:
    """The collision arguments of a path solve, for any subset of its ``K`` paths: the
    :func:`batchik.solve` keyword arguments and the :class:`CollisionTask` of those paths."""

    def __init__(self, robot: Robot, K: int, self_collision: bool, world: World | None, margin: float, srdf):
        self.self_collision, self.world, self.margin, self.srdf = self_collision, world, margin, srdf
        self.task: CollisionTask = collision_task(robot, K, self_collision=self_collision, world=world,
                                                  margin=margin, srdf=srdf)

    def solve_args(self, paths: torch.Tensor | None = None) -> dict:
        """Keyword arguments of :func:`batchik.solve` for the targets of ``paths (n,)`` (all K: None)."""
        world = self.world
        if world is not None and world.per_row and paths is not None:
            world = world.take(paths.cpu().numpy())
        return {"self_collision": self.self_collision, "world": world, "margin": self.margin, "srdf": self.srdf}

    def take(self, paths: torch.Tensor) -> CollisionTask:
        return self.task.take(paths)


def _check_collision(robot: Robot, K: int, self_collision, world, margin, srdf) -> _PathCollision | None:
    checked = check_collision_arguments(self_collision, world, margin, srdf, rows=K, rows_are="paths")
    return None if checked is None else _PathCollision(robot, K, **checked.solve_kwargs())


def solve_path(
    robot: Robot,
    waypoints: torch.Tensor | np.ndarray,
    q_start: torch.Tensor | None = None,
    config: PathConfig | None = None,
    *,
    posture: torch.Tensor | None = None,
    generator: torch.Generator | int | None = None,
    free_axis: str | None = None,
    pos_bounds: tuple | None = None,
    rot_bounds: tuple | None = None,
    self_collision: bool = False,
    world: World | dict | str | None = None,
    margin: float = 0.0,
    srdf: str | None = None,
    **settings,
) -> PathResult:
    """Solve ``K`` Cartesian paths of ``W`` waypoints each, all paths in parallel.

    Args:
        robot: from :func:`batchik.load_robot`.
        waypoints: ``(K, W, 4, 4)`` or ``(K, W, 7)`` end-frame poses in the base frame [m]
            (:func:`interpolate_path` makes straight-line or geodesic ones).
        q_start: ``(K, dof)`` configuration each path starts from (inside the limits), or None
            for a multi-start solve of the first waypoint.
        config: :class:`PathConfig`; ``settings`` override its fields or those of its
            ``solve`` :class:`SolveConfig` by name (``jump_threshold=0.1, pos_tol=1e-4``).
        posture: ``(dof,)`` or ``(K, dof)`` preferred configuration of a redundant arm, on the
            robot's device, pursued in the null space of the end-frame task (``robot.neutral()``
            keeps away from the limits).
        generator: ``torch.Generator`` or int seed for the random seeds.
        free_axis, pos_bounds, rot_bounds: the target kind of every waypoint, as in
            :func:`batchik.solve` (bounds ``(3,)`` each: one box for all waypoints); ``pos_err``
            and ``rot_err`` are then that kind's errors.
        self_collision, world, margin, srdf: as in :func:`batchik.solve`: every waypoint must be
            collision-free (judged by Pinocchio + coal on the real collision geometry) to count as
            solved. ``world``: one for all paths, or a per-row world of ``K`` rows (one per path,
            shared by its waypoints). ``q_start`` itself is not checked.

    Returns:
        :class:`PathResult`; unreachable waypoints (and those without a collision-free solution
        found) come back with ``success`` False.
    """
    require_single_frame(robot, "solve_path")
    t_start = time.perf_counter()
    if not isinstance(robot, Robot):
        raise InputTypeError(f"robot: expected a batchik Robot (from load_robot), got {type(robot).__name__}")
    cfg = _path_config(config, settings)
    if isinstance(waypoints, torch.Tensor):
        waypoints = waypoints.detach()
    poses64 = check_poses("waypoints", waypoints, dims=("K", "W"), device=robot.device)
    K, W = poses64.shape[:2]
    start = None if q_start is None else _check_start(robot, q_start, K)
    coll = _check_collision(robot, K, self_collision, world, margin, srdf)
    prev = start
    P = None
    if posture is not None:
        posture = check_q(robot, posture, "posture")
        if tuple(posture.shape) not in ((robot.dof,), (K, robot.dof)):
            raise InputError(f"posture: expected shape ({robot.dof},) or ({K}, {robot.dof}), got {tuple(posture.shape)}")
        P = posture.to(dtype=robot.dtype).expand(K, robot.dof)
    gen = make_generator(generator, robot.device)
    kind = {k: v for k, v in (("free_axis", free_axis), ("pos_bounds", pos_bounds), ("rot_bounds", rot_bounds))
            if v is not None}
    frame_task(poses64[:1, 0], pos_weight=cfg.solve.pos_weight, rot_weight=cfg.solve.rot_weight, **kind)  # checked now
    warm_cfg = replace(cfg.solve, seeds_per_target=1, restarts=False, max_iters=min(cfg.solve.max_iters, cfg.warm_iters))
    # Retries run every seed to its own end (to choose the nearest solution), without restarts and
    # with a short budget: seeds that converge do so within ~20 iterations, the rest is waste.
    retry_cfg = replace(
        cfg.solve, seeds_per_target=cfg.retry_seeds, restarts=False, stop_when_solved=False, judge_all_seeds=True,
        max_iters=min(cfg.solve.max_iters, cfg.retry_iters), seeding=cfg.retry_seeding,
    )
    deflect_cfg = replace(warm_cfg, max_iters=min(cfg.solve.max_iters, cfg.retry_iters))
    poses = poses64.to(robot.dtype)
    dev, n = robot.device, robot.dof
    every = torch.arange(K, device=dev)

    def solve_rows(paths: torch.Tensor | None, targets64, scfg, init=None) -> tuple:
        """One :func:`batchik.solve` of the targets of ``paths`` (None: all K), with the collision
        arguments of those paths; ``(res, (q, success, pos_err, rot_err, collision_free))``."""
        extra = {} if coll is None else coll.solve_args(paths)
        res = solve(robot, targets64, scfg, initial_q=init, generator=gen, **kind, **extra)
        free = res.collision_free if res.collision_free is not None else torch.ones_like(res.success)
        return res, (res.q, res.success, res.pos_err, res.rot_err, free.to(res.success.device))

    q_out = torch.empty(K, W, n, dtype=robot.dtype, device=dev)
    success = torch.empty(K, W, dtype=torch.bool, device=dev)
    pos_err = torch.empty(K, W, dtype=torch.float64, device=dev)
    rot_err = torch.empty(K, W, dtype=torch.float64, device=dev)
    free_out = torch.ones(K, W, dtype=torch.bool, device=dev)
    retried = torch.zeros(K, W, dtype=torch.bool, device=dev)
    t_retry = t_recover = 0.0
    lost = torch.zeros(K, dtype=torch.bool, device=dev)  # the previous waypoint failed, after its retry
    for w in range(W):
        if prev is None:  # the first waypoint, from scratch
            _, (q_w, ok, pe, re, fr) = solve_rows(None, poses64[:, w], cfg.solve)
        else:
            init = prev
            if P is not None:
                init = _posture_steps(robot, prev, poses[:, w], P, cfg, kind)
                if coll is not None:  # steps into contact: start from the previous (clear) solution
                    with torch.no_grad():
                        depth = coll.task.evaluate(robot, segment_frames(robot, init), jacobian=False).depth
                    init = torch.where((depth > 0)[:, None], prev, init)
            res, (q_w, ok, pe, re, fr) = solve_rows(None, poses64[:, w], warm_cfg, init)
            q_w = _unwrap(robot, q_w, prev)
            if coll is not None and not bool(fr.all()):
                # A warm answer in contact: the LM again from the previous (clear) solution with the
                # collision task stacked, which slides the arm off the obstacle along the path
                # (the solve's own collision pass starts from random seeds, off the path's branch).
                t0 = time.perf_counter()
                rows = torch.nonzero(~fr)[:, 0]
                cand = _deflect(robot, poses64[rows, w], prev[rows], deflect_cfg, gen, kind, coll.take(rows))
                q_w, ok, pe, re, fr = _take_nearer(robot, (q_w, ok, pe, re, fr), cand, rows, prev, cfg, res.task)
                t_retry += time.perf_counter() - t0
            d = joint_difference(robot, q_w, prev).abs().amax(-1)
            # A path that left the reachable set fails waypoint after waypoint: its failures are
            # retried once, and left to the final recovery pass after that.
            bad = (~ok & ~lost) | (ok & (d > cfg.jump_threshold))
            if bool(bad.any()):
                t0 = time.perf_counter()
                rows = torch.nonzero(bad)[:, 0]
                cand = _retry(robot, poses64[rows, w], prev[rows], retry_cfg, gen, kind,
                              None if coll is None else (coll.solve_args(rows), coll.take(rows)))
                q_w, ok, pe, re, fr = _take_nearer(robot, (q_w, ok, pe, re, fr), cand, rows, prev, cfg, res.task)
                retried[rows, w] = True
                t_retry += time.perf_counter() - t0
        q_out[:, w], success[:, w], pos_err[:, w], rot_err[:, w], free_out[:, w] = q_w, ok, pe, re, fr
        lost = ~ok
        prev = q_w
    failed = torch.nonzero(~success)
    if len(failed):
        # One multi-start solve (the previous waypoint's solution among its seeds) for every
        # waypoint still failed, of every path: those it solves were reachable, off the branch.
        t0 = time.perf_counter()
        k, w = failed[:, 0], failed[:, 1]
        near = torch.where((w > 0)[:, None], q_out[k, (w - 1).clamp_min(0)], q_out[k, w])
        if start is not None:
            near = torch.where((w == 0)[:, None], start[k], near)
        recover_cfg = replace(
            cfg.solve, seeds_per_target=cfg.recovery_seeds, max_iters=min(cfg.solve.max_iters, cfg.recovery_iters)
        )
        res, (q_r, ok_r, pe_r, re_r, fr_r) = solve_rows(k, poses64[k, w], recover_cfg, near)
        cand = (_unwrap(robot, q_r, near), ok_r, pe_r, re_r, fr_r)
        current = (q_out[k, w], success[k, w], pos_err[k, w], rot_err[k, w], free_out[k, w])
        chosen = _take_nearer(robot, current, cand, torch.arange(len(k), device=dev), near, cfg, res.task)
        q_out[k, w], success[k, w], pos_err[k, w], rot_err[k, w], free_out[k, w] = chosen
        retried[k, w] = True
        t_recover = time.perf_counter() - t0
    if bool(robot.continuous.any()):
        # Unwrapped angles round differently from the ones judged: judge exactly what is returned.
        task = frame_task(
            poses64.reshape(-1, 4, 4).cpu(), pos_weight=cfg.solve.pos_weight, rot_weight=cfg.solve.rot_weight, **kind
        )
        q_flat = q_out.reshape(-1, n).double().cpu().numpy()
        v = robot.oracle.judge(q_flat, task, cfg.solve.pos_tol, task.rot_tol(cfg.solve.rot_tol))
        ok_flat = v.success
        if coll is not None:
            fr_flat, _ = robot.oracle.collisions(q_flat, coll.take(every.repeat_interleave(W)))
            free_out = torch.as_tensor(fr_flat.reshape(K, W), device=dev)
            ok_flat = ok_flat & fr_flat
        success = torch.as_tensor(ok_flat.reshape(K, W), device=dev)
        pos_err = torch.as_tensor(v.pos_err.reshape(K, W), device=dev)
        rot_err = torch.as_tensor(v.rot_err.reshape(K, W), device=dev)
    step = torch.zeros(K, W, dtype=robot.dtype, device=dev)
    step[:, 1:] = joint_difference(robot, q_out[:, 1:], q_out[:, :-1]).abs().amax(-1)
    if start is not None:
        step[:, 0] = joint_difference(robot, q_out[:, 0], start).abs().amax(-1)
    jumps = step > cfg.jump_threshold
    return PathResult(
        q=q_out,
        success=success,
        pos_err=pos_err,
        rot_err=rot_err,
        joint_step=step,
        jumps=jumps,
        retried=retried,
        max_step=step.amax(-1),
        near_singular=near_singular(robot, q_out),
        config=cfg,
        timings={"total": time.perf_counter() - t_start, "retry": t_retry, "recovery": t_recover},
        collision_free=None if coll is None else free_out,
        collision=None if coll is None else coll.task.describe(),
    )


def _take_nearer(robot: Robot, current, candidate, rows: torch.Tensor, prev: torch.Tensor, cfg: PathConfig,
                 task: dict):
    """``current`` = ``(q (N, dof), success, pos_err, rot_err, collision_free)``, with its ``rows``
    replaced by the ``candidate`` (the same five for ``len(rows)``) where the candidate succeeds and
    ``current`` does not, where both succeed and it is nearer ``prev (N, dof)`` (largest joint
    change), or where both fail and it scores better (``task``: the solves' ``IKResult.task``, whose
    kind decides whether the rotation error counts; a colliding answer ranks after a clear one)."""
    q, ok, pe, re, fr = (x.clone() for x in current)
    q_c, ok_c, pe_c, re_c, fr_c = candidate
    d_now = joint_difference(robot, q[rows], prev[rows]).abs().amax(-1)
    d_c = joint_difference(robot, q_c, prev[rows]).abs().amax(-1)
    ok_now = ok[rows]
    rot_tol = None if task["rot_weight"] == 0 else cfg.solve.rot_tol
    s_c = tolerance_score(pe_c, re_c, cfg.solve.pos_tol, rot_tol)
    s_now = tolerance_score(pe[rows], re[rows], cfg.solve.pos_tol, rot_tol)
    better_fail = (fr_c & ~fr[rows]) | ((fr_c == fr[rows]) & (s_c < s_now))
    take = (ok_c & (~ok_now | (d_c < d_now))) | (~ok_c & ~ok_now & better_fail)
    r = rows[take]
    q[r], ok[r], pe[r], re[r], fr[r] = q_c[take], ok_c[take], pe_c[take], re_c[take], fr_c[take]
    return q, ok, pe, re, fr


def _unwrap(robot: Robot, q: torch.Tensor, prev: torch.Tensor) -> torch.Tensor:
    """``q (N, dof)`` with continuous joints moved by whole turns to lie within pi of ``prev``."""
    if not bool(robot.continuous.any()):
        return q
    return torch.where(robot.continuous, prev + joint_difference(robot, q, prev), q)


def _posture_steps(
    robot: Robot, q: torch.Tensor, T: torch.Tensor, posture: torch.Tensor, cfg: PathConfig, kind: dict
) -> torch.Tensor:
    """Closed-loop steps (``gain dt = 1``: Gauss-Newton) from ``q (K, dof)`` towards ``T (K, 4, 4)``
    with the posture task in the null space, clamped into the limits. The posture pull is capped
    so that all steps together move no joint by more than half ``jump_threshold``: the posture is
    approached along the path, without jumps. ``kind``: the target kind (free axis, bounds), whose
    task the steps drive and whose null space (larger than a full pose's) the posture uses."""
    task = frame_task(T, pos_weight=cfg.solve.pos_weight, rot_weight=cfg.solve.rot_weight, **kind)
    cap = 0.5 * cfg.jump_threshold / max(1, cfg.posture_steps)
    for _ in range(cfg.posture_steps):
        pull = cfg.posture_fraction * joint_difference(robot, posture, q)  # the secondary step z, before projection
        pull = pull * (cap / pull.abs().amax(-1, keepdim=True).clamp_min(cap))
        v, _, _, _ = _control(robot, q, T, 1.0, 1e-8, q + pull, 1.0, hold_limits=True, task=task)
        q = torch.minimum(torch.maximum(q + v, robot.lower), robot.upper)
    return q


def _deflect(robot: Robot, targets64: torch.Tensor, prev: torch.Tensor, cfg: SolveConfig, gen, kind: dict,
             ctask: CollisionTask):
    """The batched LM from ``prev (n, dof)`` towards ``targets64 (n, 4, 4)`` with the collision task
    ``ctask`` (``n`` rows) stacked under the frame task, then polished and judged by Pinocchio with
    coal (:func:`batchik.solve.finish.polish_and_judge`). Returns ``q``, ``success``, ``pos_err``,
    ``rot_err``, ``collision_free`` as :func:`_retry` does."""
    task64 = frame_task(targets64, pos_weight=cfg.pos_weight, rot_weight=cfg.rot_weight, **kind)
    lm = lm_solve(robot, task64.to(robot.dtype), prev[:, None, :], cfg, gen, ctask, mesh_check(robot, ctask))
    q_new, v = polish_and_judge(robot, lm.q[:, 0], task64, cfg, collision=ctask)
    dev = prev.device
    return (_unwrap(robot, q_new.to(dev), prev), torch.as_tensor(v.success, device=dev),
            torch.as_tensor(v.pos_err, device=dev), torch.as_tensor(v.rot_err, device=dev),
            torch.as_tensor(v.collision_free, device=dev))


def _retry(robot: Robot, targets64: torch.Tensor, prev: torch.Tensor, cfg: SolveConfig, gen, kind: dict,
           coll: tuple[dict, CollisionTask] | None = None):
    """Multi-start solves of ``targets64 (n, 4, 4)`` seeded with ``prev (n, dof)``; per row, the
    successful seed nearest ``prev`` (else the best one), polished and judged by Pinocchio.
    ``coll``: the collision arguments of :func:`batchik.solve` for these ``n`` targets and their
    collision task: every seed's success then includes coal's verdict, and so does the polished one's.

    Returns ``q (n, dof)`` (continuous joints unwrapped next to ``prev``), ``success``, ``pos_err``,
    ``rot_err``, ``collision_free`` ``(n,)``."""
    args, ctask = ({}, None) if coll is None else coll
    res = solve(robot, targets64, cfg, initial_q=prev, generator=gen, **kind, **args)
    cand = _unwrap(robot, res.all_q, prev[:, None, :])  # (n, S, dof)
    dist = joint_difference(robot, cand, prev[:, None, :]).abs().amax(-1)  # (n, S)
    dist = torch.where(res.all_success, dist, torch.full_like(dist, math.inf))
    nearest = dist.argmin(-1)
    any_ok = res.all_success.any(-1)
    chosen = cand[torch.arange(len(cand), device=cand.device), nearest]
    # The solve's own answer is its best seed, polished; use it where it is also the nearest.
    keep_best = ~any_ok | (nearest == res.seed_index)
    rows = torch.nonzero(~keep_best)[:, 0]
    q = _unwrap(robot, res.q, prev)
    ok, pe, re = res.success.clone(), res.pos_err.clone(), res.rot_err.clone()
    fr = torch.ones_like(ok) if res.collision_free is None else res.collision_free.clone().to(ok.device)
    if len(rows):
        task = frame_task(targets64[rows], pos_weight=cfg.pos_weight, rot_weight=cfg.rot_weight, **kind)
        q_new, v = polish_and_judge(robot, chosen[rows], task, cfg,
                                    collision=None if ctask is None else ctask.take(rows))
        # The polish may move a clear seed into contact: keep it only where it stays solved.
        better = torch.as_tensor(v.success, device=q.device)
        r = rows[better]
        q[r] = _unwrap(robot, q_new.to(q.device)[better], prev[r])
        ok[r] = True
        pe[r] = torch.as_tensor(v.pos_err, device=q.device)[better]
        re[r] = torch.as_tensor(v.rot_err, device=q.device)[better]
        fr[r] = True
    return q, ok, pe, re, fr
