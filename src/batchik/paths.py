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
world is one for every waypoint of every path, or one per path (``K`` rows). A robot of several frames
or a floating base is checked the same way, on the solver's variables (a floating base's spheres and
meshes move with its pose: the world is in the world frame).

Nearest (``nearest=``, or a :class:`batchik.Nearest` task in a task list): every waypoint is solved
with ``retry_seeds`` seeds (the previous waypoint's answer first, then the solve's own seeding, which
holds a closed form's every branch), every seed judged, and the answer is the success nearest the
previous waypoint's answer in ``Nearest``'s metric (Euclidean norm of the joint difference,
continuous joints the short way) rather than wherever the warm start converged: a path stays on its
branch of solutions. The first waypoint's answer is the success nearest ``q_start`` or the given
reference (``Nearest.q``); without either, the multi-start solve's.

Continuous joints are unwrapped along each path (each waypoint's angle is the previous one plus
the short-way change), so the joint path is continuous for them too.

Redundancy: with a ``posture``, each waypoint is first approached by a few closed-loop steps of
:mod:`batchik.velocity` (Gauss-Newton on the pose error plus the posture task projected into the
Jacobian's null space), then solved as above; the LM and the polish take minimum-norm steps, so the
posture gained in the null space is kept while the end frame reaches the waypoint.

Several end frames (``load_robot(ee=[...])``, a humanoid's hands and feet): a waypoint holds one
pose per frame, ``(F, 4, 4)``; each frame moves along its own path, and a frame whose pose is the
same at every waypoint holds still (the feet on the floor). A floating base is solved with the
joints: each waypoint is warm-started from the previous waypoint's joints *and* base pose
(``batchik.solve(..., initial_base_pose=)``), the base's motion between waypoints counts towards a
jump (``base_step``: its displacement [m] or rotation angle [rad], whichever is larger), and the
result carries the base pose of every waypoint.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields, replace
from typing import NamedTuple

import numpy as np
import torch

from .checks import check_base_pose, check_int, check_number, check_poses
from .collision.world import World
from .diagnostics import near_singular
from .errors import InputError, InputTypeError
from .kinematics import base_coordinates, base_pose7, check_q, segment_frames
from .lie import matrix_to_pose7, pose7_to_matrix, se3_interpolate, so3_log
from .problem import Nearest, is_task_list, to_arguments
from .robots import Robot, joint_difference
from .solver import SolveConfig, solve
from .solver.engines import BATCHED
from .solver.finish import mesh_check, polish_and_judge
from .solver.problem import Problem
from .solver.seeding import solver_generator
from .tasks import frame_task, frames_task, tolerance_score
from .tasks.collision import CollisionTask, check_collision_arguments, collision_task
from .velocity import task_velocity

__all__ = ["PathConfig", "PathResult", "solve_path", "interpolate_path"]

_RECOVERY_PER_TARGET_ROWS = 96
"""Recovery rows up to which the recovery keeps the solve's engine ("auto": the per-target LM) rather
than the batched LM. Measured on the Panda at the recovery's 6 seeds x 60 iterations, about half the
targets out of reach: 64 rows 0.14 s per-target vs 0.22 s batched, 128 rows 0.31 s vs 0.27 s."""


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
            ``config.solve``; within limits; every frame within its tolerances).
        pos_err: ``(K, W)`` float64 [m]; rot_err: ``(K, W)`` float64 [rad], from Pinocchio;
            ``(K, W, F)`` for a robot of several frames (``frames``).
        joint_step: ``(K, W)`` largest joint change from the previous waypoint [rad or m]; at
            ``w = 0`` from ``q_start`` (0 without it).
        jumps: ``(K, W)`` bool, ``joint_step > jump_threshold`` (or ``base_step`` over it) after
            retries.
        retried: ``(K, W)`` bool, waypoints solved again: with ``retry_seeds`` seeds at once, or
            in the final multi-start solve of the waypoints still failed.
        max_step: ``(K,)`` the largest ``joint_step`` of each path.
        near_singular: ``(K, W)`` bool, see :func:`batchik.diagnostics.near_singular`; None for a
            robot of several frames or a floating base (as ``IKResult.near_singular``).
        config: the settings used.
        timings: seconds: ``"total"``, of which ``"retry"`` (retried waypoints) and
            ``"recovery"`` (the final multi-start solve of the waypoints still failed).
        collision_free: ``(K, W)`` bool, coal's verdict on the real collision geometry for exactly
            that ``q`` (``success`` requires it), when collisions were checked; else None.
        collision: what was checked (``CollisionTask.describe()``: ``self_collision``, ``world``,
            ``margin``, ``srdf``, ``spheres``), or None.
        frames: ``(F,)`` the end frames of a robot loaded with a list of them, else ``()``.
        base_pose: ``(K, W, 7)`` float64 ``[x, y, z, qx, qy, qz, qw]``, a floating base's pose in
            the world at each waypoint (the pose Pinocchio judged with ``q``), or None for a fixed
            base. The quaternion's sign is kept continuous along each path (``q`` and ``-q`` are
            the same rotation; the first waypoint has ``qw >= 0``), so the 7-vectors themselves
            change little between neighbouring waypoints.
        base_step: ``(K, W)`` float64, the base's motion from the previous waypoint: the larger of
            its displacement [m] and its rotation angle [rad] (at ``w = 0`` from ``base_start``, 0
            without it); None for a fixed base.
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
    frames: tuple[str, ...] = ()
    base_pose: torch.Tensor | None = None
    base_step: torch.Tensor | None = None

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
    ``SE3.Interpolate``). Dtype and device follow ``start``.

    For several frames, ``(K, F, 4, 4)`` / ``(K, F, 7)`` poses give ``(K, W, F, 4, 4)``: each
    frame on its own segment (a frame whose start and end are equal stays there)."""
    n_waypoints = check_int("n_waypoints", n_waypoints, low=2)
    T0 = check_poses("start", start, dims=None, dtype=None)
    T1 = check_poses("end", end, dims=None, dtype=T0.dtype, device=T0.device)
    if T0.ndim not in (3, 4) or 0 in T0.shape:
        raise InputError(f"start: expected shape (K, 4, 4) or (K, 7), or (K, F, 4, 4) or (K, F, 7) for several "
                         f"frames, got poses of batch shape {tuple(T0.shape[:-2])}", argument="start")
    if T1.shape != T0.shape:
        raise InputError(f"start, end: expected two batches of K poses of the same shape, got {tuple(T0.shape)} and {tuple(T1.shape)}")
    t = torch.linspace(0, 1, n_waypoints, dtype=T0.dtype, device=T0.device)
    if T0.ndim == 4:
        t = t[:, None]  # (W, 1): broadcast over the frames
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
        # on the solver's variables, as solve() builds it: a floating base's spheres move with its coordinates
        self.task: CollisionTask = collision_task(robot.solver_robot, K, self_collision=self_collision, world=world,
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


def _check_waypoints(robot: Robot, waypoints: object) -> torch.Tensor:
    """``(K, W, 4, 4)`` (``(K, W, F, 4, 4)`` for several frames) float64 waypoints on the robot's
    device; for several frames one path ``(W, F, 4, 4)`` / ``(W, F, 7)`` is ``K = 1``."""
    if not robot.frame_dim:
        return check_poses("waypoints", waypoints, dims=("K", "W"), device=robot.device)
    F = robot.n_frames
    shape = tuple(waypoints.shape) if isinstance(waypoints, torch.Tensor) else tuple(np.shape(waypoints))
    one_path = (len(shape) == 4 and shape[-3:] == (F, 4, 4)) or (len(shape) == 3 and shape[-2:] == (F, 7))
    if one_path:
        waypoints = waypoints[None] if isinstance(waypoints, torch.Tensor) else np.asarray(waypoints)[None]
    poses = check_poses("waypoints", waypoints, dims=("K", "W", "F"), device=robot.device)
    if poses.shape[2] != F:
        raise InputError(f"waypoints: expected {F} frames {list(robot.frames)} in dimension 2 of (K, W, F, 4, 4), "
                         f"got shape {shape}", argument="waypoints")
    return poses


def _check_base_start(robot: Robot, base_start: object, K: int, q_start) -> torch.Tensor | None:
    """``(K, 7)`` float64 start poses of a floating base (``qw >= 0``), or None."""
    if base_start is None:
        return None
    if q_start is None and robot.floating:
        raise InputError("base_start: goes with q_start (the joints the base starts with)", argument="base_start")
    T = check_base_pose("base_start", base_start.detach() if isinstance(base_start, torch.Tensor) else base_start,
                        robot, (K,))
    return matrix_to_pose7(T)


class _Answers(NamedTuple):
    """Answers for ``n`` waypoints: ``q (n, dof)``, a floating base's ``base (n, 7)`` float64 (else
    None), ``ok (n,)`` bool, Pinocchio's ``pe``, ``re`` ``(n,)`` or ``(n, F)`` float64, ``fr (n,)``
    collision-free."""

    q: torch.Tensor
    base: torch.Tensor | None
    ok: torch.Tensor
    pe: torch.Tensor
    re: torch.Tensor
    fr: torch.Tensor

    @staticmethod
    def of(res) -> _Answers:
        """The answers of an :class:`IKResult`."""
        free = res.collision_free if res.collision_free is not None else torch.ones_like(res.success)
        return _Answers(res.q, res.base_pose, res.success, res.pos_err, res.rot_err, free.to(res.success.device))

    def take(self, rows) -> _Answers:
        return _Answers(*(None if x is None else x[rows] for x in self))

    def put(self, rows, other: _Answers) -> None:
        """Write ``other`` into the rows ``rows`` (in place)."""
        for mine, theirs in zip(self, other):
            if mine is not None:
                mine[rows] = theirs.to(mine.dtype)


def _base_step(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(...)`` float64: the larger of the displacement [m] and the rotation angle [rad] between
    base poses ``a``, ``b`` ``(..., 7)``."""
    Ra, Rb = pose7_to_matrix(a.double())[..., :3, :3], pose7_to_matrix(b.double())[..., :3, :3]
    angle = so3_log(Ra.transpose(-1, -2) @ Rb).norm(dim=-1)
    return torch.maximum((a[..., :3] - b[..., :3]).double().norm(dim=-1), angle)


def _distance(robot: Robot, q: torch.Tensor, base, q_ref: torch.Tensor, base_ref) -> torch.Tensor:
    """``(...)`` float64 how far ``(q, base)`` is from ``(q_ref, base_ref)``: the largest joint change
    [rad or m], or the base's motion (:func:`_base_step`) where that is larger."""
    d = joint_difference(robot, q, q_ref).abs().amax(-1).double()
    if base is None or base_ref is None:
        return d
    return torch.maximum(d, _base_step(base, base_ref))


def _continuous_quaternions(base: torch.Tensor) -> torch.Tensor:
    """Base poses ``(K, W, 7)`` with each quaternion's sign flipped where needed to lie next to the
    previous waypoint's (the first keeps ``qw >= 0``)."""
    base = base.clone()
    for w in range(1, base.shape[1]):
        flip = (base[:, w, 3:] * base[:, w - 1, 3:]).sum(-1) < 0
        base[flip, w, 3:] *= -1.0
    return base


def _nearest_task(tasks: list, nearest, q_start) -> tuple[list, tuple | None]:
    """A path's task list without its :class:`batchik.Nearest` task, and ``(that task, its index)``
    (None without one); a second one, a weight, ``nearest=`` or ``q_start`` beside it are refused."""
    at = [i for i, t in enumerate(tasks) if isinstance(t, Nearest)]
    if not at:
        return tasks, None
    i = at[0]
    if len(at) > 1:
        raise InputError(f"tasks[{at[1]}]: a second Nearest task (tasks[{i}] is one); give one", argument=f"tasks[{at[1]}]")
    nt = tasks[i]
    if nt.weight > 0:
        raise InputError(f"tasks[{i}]: Nearest.weight: solve_path takes weight 0 only, got {nt.weight:g} (no pull "
                         "toward one q: each waypoint's answer is the success nearest the previous one's)",
                         argument=f"tasks[{i}].weight")
    if nearest is not False:
        raise InputError(f"nearest: given beside a Nearest task (tasks[{i}]); say it once", argument="nearest")
    if q_start is not None:
        raise InputError(f"q_start: given beside a Nearest task (tasks[{i}]), whose q is where the first waypoint's "
                         "answer is chosen from; give one of them (q_start with nearest=True)", argument="q_start")
    return tasks[:i] + tasks[i + 1:], (nt, i)


def _reference_columns(robot: Robot, solver: Robot, nt: Nearest, at: int) -> np.ndarray:
    """``Nearest.q`` (``robot.joint_names`` order) in the variables of ``solver`` (the robot of the
    task list's frames): ``(dof,)`` or ``(K, dof)`` float64."""
    if nt.q.shape[-1] != robot.dof:
        raise InputError(f"tasks[{at}]: Nearest.q: expected (K, {robot.dof}) or ({robot.dof},) values for "
                         f"{robot.name}'s joints {list(robot.joint_names)}, got shape {nt.q.shape}",
                         argument=f"tasks[{at}].q")
    cols = [robot.joint_names.index(n) for n in solver.joint_names]
    return np.ascontiguousarray(nt.q[..., cols])


def _check_nearest(robot: Robot, nearest, K: int, start, posture) -> tuple[bool, torch.Tensor | None]:
    """Whether ``nearest`` is on, and the first waypoint's reference ``(K, dof)`` (robot dtype, clipped
    into the limits: it is also that waypoint's first seed) or None."""
    if nearest is True or nearest is False or type(nearest) is np.bool_:  # a flag, not a reference q
        on, ref = bool(nearest), None
    else:
        q = check_q(robot, nearest, "nearest")
        if tuple(q.shape) not in ((robot.dof,), (K, robot.dof)):
            raise InputError(f"nearest: expected True, False or a reference of shape ({robot.dof},) or "
                             f"({K}, {robot.dof}), got shape {tuple(q.shape)}", argument="nearest")
        q64 = q.detach().double().cpu().numpy()
        if not np.isfinite(q64).all():
            raise InputError("nearest: the reference holds NaN or inf", argument="nearest")
        if start is not None:
            raise InputError("nearest: a reference beside q_start (the first waypoint's answer is the success "
                             "nearest q_start); give nearest=True", argument="nearest")
        lo, hi = robot.limits64
        q64 = np.clip(np.broadcast_to(q64, (K, robot.dof)), lo, hi)
        on, ref = True, robot.round_inside(q64).to(robot.device)
    if on and posture is not None:
        raise InputError("posture: not with nearest (the posture pulls each waypoint away from the previous "
                         "answer, which nearest keeps)", argument="posture")
    return on, ref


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
    base_start: torch.Tensor | np.ndarray | None = None,
    frame_options: dict | None = None,
    nearest: bool | torch.Tensor | np.ndarray = False,
    **settings,
) -> PathResult:
    """Solve ``K`` Cartesian paths of ``W`` waypoints each, all paths in parallel.

    Args:
        robot: from :func:`batchik.load_robot`.
        waypoints: ``(K, W, 4, 4)`` or ``(K, W, 7)`` end-frame poses in the base frame [m]
            (:func:`interpolate_path` makes straight-line or geodesic ones). For a robot of
            several frames ``(K, W, F, 4, 4)`` / ``(K, W, F, 7)`` in ``robot.frames`` order (one
            path ``(W, F, ...)`` is ``K = 1``): each frame's own path, a frame whose pose repeats
            holds still; in the world frame for a floating base.
        q_start: ``(K, dof)`` configuration each path starts from (inside the limits), or None
            for a multi-start solve of the first waypoint.
        config: :class:`PathConfig`; ``settings`` override its fields or those of its
            ``solve`` :class:`SolveConfig` by name (``jump_threshold=0.1, pos_tol=1e-4``).
        posture: ``(dof,)`` or ``(K, dof)`` preferred configuration of a redundant arm, on the
            robot's device, pursued in the null space of the end-frame task (``robot.neutral()``
            keeps away from the limits); the joints only for a floating base.
        generator: ``torch.Generator`` or int seed for the random seeds.
        free_axis, pos_bounds, rot_bounds: the target kind of every waypoint, as in
            :func:`batchik.solve` (bounds ``(3,)`` each: one box for all waypoints); ``pos_err``
            and ``rot_err`` are then that kind's errors.
        self_collision, world, margin, srdf: as in :func:`batchik.solve`: every waypoint must be
            collision-free (judged by Pinocchio + coal on the real collision geometry) to count as
            solved. ``world``: one for all paths, or a per-row world of ``K`` rows (one per path,
            shared by its waypoints). ``q_start`` itself is not checked. Any robot: several
            frames, a floating base (the world then in the world frame).
        base_start: ``(K, 7)`` / ``(K, 4, 4)`` a floating base's pose with ``q_start`` (the first
            waypoint is warm-started from both); without it the first waypoint's base is placed
            on its targets.
        frame_options: ``{frame: {setting: value}}`` for a robot of several frames, as in
            :func:`batchik.solve` (each frame's kind and tolerances, at every waypoint).
        nearest: True: each waypoint's answer is the judged success nearest the previous waypoint's
            (see the module's docstring; ``q_start``'s for the first waypoint, else the first is the
            multi-start solve's answer); or a reference ``(dof,)`` / ``(K, dof)`` [rad or m]: as True,
            and the first waypoint's answer is the success nearest it (without ``q_start``). Not
            with ``posture`` (which pulls away from the previous answer).

    Or a list of tasks in place of ``waypoints`` and of the keywords they state (as for
    :func:`batchik.solve`, :mod:`batchik.problem`): each frame task's targets are its waypoints
    ``(K, W, 4, 4)`` / ``(K, W, 7)``; the paths are solved on the robot of exactly those frames
    (``q_start``, ``posture`` and the result's ``q`` are its variables), and ``pos_err``,
    ``rot_err`` are ``(K, W, F)`` in the task order (``frames``). A :class:`batchik.Nearest` task
    there is ``nearest=Nearest.q`` (``q`` in ``robot.joint_names`` order, weight 0).

    Returns:
        :class:`PathResult`; unreachable waypoints (and those without a collision-free solution
        found) come back with ``success`` False.
    """
    t_start = time.perf_counter()
    if not isinstance(robot, Robot):
        raise InputTypeError(f"robot: expected a batchik Robot (from load_robot), got {type(robot).__name__}")
    if is_task_list(waypoints):  # turned once into the keyword call it stands for
        solve_cfg = config.solve if isinstance(config, PathConfig) else None
        waypoints, near_task = _nearest_task(list(waypoints), nearest, q_start)
        args = to_arguments(robot, waypoints, config=solve_cfg, settings=settings, form="waypoints",
                            entry="solve_path", given=dict(
                                free_axis=free_axis, pos_bounds=pos_bounds, rot_bounds=rot_bounds,
                                self_collision=self_collision, world=world, margin=margin, srdf=srdf,
                                frame_options=frame_options))
        keywords = {k: v for k, v in args.keywords.items() if k != "frame_mask"}  # (no masks: refused above)
        if near_task is not None:
            nearest = _reference_columns(robot, args.robot, *near_task)
        return args.result(solve_path(args.robot, args.targets, q_start, config, posture=posture, generator=generator,
                                      base_start=base_start, nearest=nearest, **keywords, **args.settings))
    cfg = _path_config(config, settings)
    if isinstance(waypoints, torch.Tensor):
        waypoints = waypoints.detach()
    poses64 = _check_waypoints(robot, waypoints)  # (K, W, [F,] 4, 4)
    K, W = poses64.shape[:2]
    start = None if q_start is None else _check_start(robot, q_start, K)
    base0 = _check_base_start(robot, base_start, K, start)
    coll = _check_collision(robot, K, self_collision, world, margin, srdf)
    tree, floating = not robot.serial, robot.floating
    if frame_options is not None and not tree:
        raise InputError(f"frame_options: {robot.name} has one end frame ({robot.ee!r}); load it with a list of frames",
                         argument="frame_options")
    P = None
    if posture is not None:
        posture = check_q(robot, posture, "posture")
        if tuple(posture.shape) not in ((robot.dof,), (K, robot.dof)):
            raise InputError(f"posture: expected shape ({robot.dof},) or ({K}, {robot.dof}), got {tuple(posture.shape)}")
        P = posture.to(dtype=robot.dtype).expand(K, robot.dof)
    near_on, ref0 = _check_nearest(robot, nearest, K, start, P)
    gen = solver_generator(generator, robot.device)  # (its retries draw from the solve's streams too)
    kind = {k: v for k, v in (("free_axis", free_axis), ("pos_bounds", pos_bounds), ("rot_bounds", rot_bounds))
            if v is not None}
    if tree:
        kind_frames = {**kind, "frame_options": frame_options}

        def make_task(targets):  # (n, [F,] 4, 4) -> FramesTask
            frames = targets if robot.frame_dim else targets[:, None]
            return frames_task(frames, robot.frames, pos_tol=cfg.solve.pos_tol, rot_tol=cfg.solve.rot_tol,
                               pos_weight=cfg.solve.pos_weight, rot_weight=cfg.solve.rot_weight, **kind_frames)
    else:
        kind_frames = kind

        def make_task(targets):  # (n, 4, 4) -> frame task
            return frame_task(targets, pos_weight=cfg.solve.pos_weight, rot_weight=cfg.solve.rot_weight, **kind)
    template = make_task(poses64[:1, 0])  # the kind checked now, and the score of every waypoint

    def score(pe, re):
        """How far from success (<= 1: solved) of Pinocchio's errors ``(n,)`` / ``(n, F)``."""
        if not tree:
            return tolerance_score(pe, re, cfg.solve.pos_tol, template.rot_tol(cfg.solve.rot_tol))
        if pe.ndim == 1:
            pe, re = pe[:, None], re[:, None]
        s = template.frame_score(pe.cpu().numpy(), re.cpu().numpy(), cfg.solve.pos_tol, cfg.solve.rot_tol)
        return torch.as_tensor(s, device=pe.device)

    # The batched LM by default: the per-target one (fewer than 256 paths) left more paths with a jump
    # between two solved waypoints (bench_paths: 9.0% vs 5.5% of 256 Panda paths), cause not found.
    engine = "batched" if cfg.solve.engine == "auto" else cfg.solve.engine
    warm_cfg = replace(cfg.solve, seeds_per_target=1, restarts=False, max_iters=min(cfg.solve.max_iters, cfg.warm_iters),
                       engine=engine)
    # Retries run every seed to its own end (to choose the nearest solution), without restarts and
    # with a short budget: seeds that converge do so within ~20 iterations, the rest is waste.
    retry_cfg = replace(
        cfg.solve, seeds_per_target=cfg.retry_seeds, restarts=False, stop_when_solved=False, judge_all_seeds=True,
        max_iters=min(cfg.solve.max_iters, cfg.retry_iters), seeding=cfg.retry_seeding,
    )
    deflect_cfg = replace(warm_cfg, max_iters=min(cfg.solve.max_iters, cfg.retry_iters))
    # Nearest: the solve's own seeding (a closed form's every branch where the robot has one).
    near_cfg = replace(retry_cfg, seeding=cfg.solve.seeding)
    first_cfg = replace(cfg.solve, stop_when_solved=False, judge_all_seeds=True)
    poses = poses64.to(robot.dtype)
    dev, n = robot.device, robot.dof
    every = torch.arange(K, device=dev)

    def solve_rows(paths: torch.Tensor | None, targets64, scfg, init=None, init_base=None) -> tuple:
        """One :func:`batchik.solve` of the targets of ``paths`` (None: all K), with the collision
        arguments of those paths, from ``init`` (and a floating base's ``init_base``); ``(res, answers)``."""
        extra = {} if coll is None else coll.solve_args(paths)
        if init_base is not None:
            extra["initial_base_pose"] = init_base
        res = solve(robot, targets64, scfg, initial_q=init, generator=gen, **kind_frames, **extra)
        return res, _Answers.of(res)

    q_out = torch.empty(K, W, n, dtype=robot.dtype, device=dev)
    err_shape = (K, W, robot.n_frames) if robot.frame_dim else (K, W)
    out = _Answers(
        q_out.view(K * W, n),
        torch.empty(K * W, 7, dtype=torch.float64, device=dev) if floating else None,
        torch.empty(K * W, dtype=torch.bool, device=dev),
        torch.empty(K * W, *err_shape[2:], dtype=torch.float64, device=dev),
        torch.empty(K * W, *err_shape[2:], dtype=torch.float64, device=dev),
        torch.ones(K * W, dtype=torch.bool, device=dev),
    )  # row k * W + w
    retried = torch.zeros(K, W, dtype=torch.bool, device=dev)
    t_retry = t_recover = 0.0
    lost = torch.zeros(K, dtype=torch.bool, device=dev)  # the previous waypoint failed, after its retry
    prev_q, prev_b = start, base0
    for w in range(W):
        if near_on and (prev_q is not None or ref0 is not None):
            # Every seed judged and the success nearest the previous answer kept: the warm start
            # alone may converge on another branch within the jump threshold, and keep it.
            ref, scfg = (prev_q, near_cfg) if prev_q is not None else (ref0, first_cfg)
            ans = _retry(robot, poses64[:, w], ref, prev_b, scfg, gen, kind_frames, make_task,
                         None if coll is None else (coll.solve_args(None), coll.task), metric="norm")
        elif prev_q is None:  # the first waypoint, from scratch
            _, ans = solve_rows(None, poses64[:, w], cfg.solve)
        else:
            init, init_b = prev_q, prev_b
            if P is not None and (prev_b is not None or not robot.floating):  # a base to step from
                init, init_b = _posture_steps(robot, prev_q, prev_b, make_task(poses[:, w]), P, cfg)
                if coll is not None:  # steps into contact: start from the previous (clear) solution
                    depth = _depth(robot, coll.task, init, init_b)
                    init = torch.where((depth > 0)[:, None], prev_q, init)
                    if init_b is not None:
                        init_b = torch.where((depth > 0)[:, None], prev_b, init_b)
            res, ans = solve_rows(None, poses64[:, w], warm_cfg, init, init_b)
            ans = ans._replace(q=_unwrap(robot, ans.q, prev_q))
            if coll is not None and not bool((ans.fr | lost).all()):
                # A warm answer in contact: the LM again from the previous (clear) solution with the
                # collision task stacked, which slides the arm off the obstacle along the path
                # (the solve's own collision pass starts from random seeds, off the path's branch).
                # A path whose previous waypoint failed has no clear solution to slide from: it is
                # left to the final recovery pass, as its other failures are.
                t0 = time.perf_counter()
                rows = torch.nonzero(~ans.fr & ~lost)[:, 0]
                cand = _deflect(robot, poses64[rows, w], prev_q[rows], None if prev_b is None else prev_b[rows],
                                deflect_cfg, gen, make_task, coll.take(rows))
                ans = _take_nearer(robot, ans, cand, rows, prev_q, prev_b, score)
                t_retry += time.perf_counter() - t0
            d = _distance(robot, ans.q, ans.base, prev_q, ans.base if prev_b is None else prev_b)
            # A path that left the reachable set fails waypoint after waypoint: its failures are
            # retried once, and left to the final recovery pass after that.
            bad = (~ans.ok & ~lost) | (ans.ok & (d > cfg.jump_threshold))
            if bool(bad.any()):
                t0 = time.perf_counter()
                rows = torch.nonzero(bad)[:, 0]
                cand = _retry(robot, poses64[rows, w], prev_q[rows], None if prev_b is None else prev_b[rows],
                              retry_cfg, gen, kind_frames, make_task,
                              None if coll is None else (coll.solve_args(rows), coll.take(rows)))
                ans = _take_nearer(robot, ans, cand, rows, prev_q, prev_b, score)
                retried[rows, w] = True
                t_retry += time.perf_counter() - t0
        out.put(every * W + w, ans)
        lost = ~ans.ok
        prev_q, prev_b = ans.q, ans.base
    failed = torch.nonzero(~out.ok.view(K, W))
    if len(failed):
        # One multi-start solve (the previous waypoint's solution among its seeds) for every
        # waypoint still failed, of every path: those it solves were reachable, off the branch.
        t0 = time.perf_counter()
        k, w = failed[:, 0], failed[:, 1]
        here, before = k * W + w, k * W + (w - 1).clamp_min(0)
        first = (w == 0)[:, None]
        near = torch.where(first, out.q[here], out.q[before])
        near_b = None if out.base is None else torch.where(first, out.base[here], out.base[before])
        if start is not None:
            near = torch.where(first, start[k], near)
        if base0 is not None:
            near_b = torch.where(first, base0[k], near_b)
        # Many rows on the batched LM: these waypoints are mostly out of reach, and an unreachable
        # target's whole multi-start budget costs the per-target LM more than the batched one's from
        # ~100 rows on; a few stay with the solve's engine (see _RECOVERY_PER_TARGET_ROWS).
        recover_cfg = replace(
            cfg.solve, seeds_per_target=cfg.recovery_seeds, max_iters=min(cfg.solve.max_iters, cfg.recovery_iters),
            engine=engine if len(k) > _RECOVERY_PER_TARGET_ROWS else cfg.solve.engine,
        )
        if near_on:  # of its judged successes, the one nearest the previous answer (or the reference)
            if ref0 is not None and start is None:
                near = torch.where(first, ref0[k].to(near.dtype), near)
            cand = _retry(robot, poses64[k, w], near, near_b,
                          replace(recover_cfg, stop_when_solved=False, judge_all_seeds=True), gen, kind_frames,
                          make_task, None if coll is None else (coll.solve_args(k), coll.take(k)), metric="norm")
        else:
            res, cand = solve_rows(k, poses64[k, w], recover_cfg, near, near_b)
            cand = cand._replace(q=_unwrap(robot, cand.q, near))
        chosen = _take_nearer(robot, out.take(here), cand, torch.arange(len(k), device=dev), near, near_b, score)
        out.put(here, chosen)
        retried[k, w] = True
        t_recover = time.perf_counter() - t0
    if bool(robot.continuous.any()):
        # Unwrapped angles round differently from the ones judged: judge exactly what is returned.
        task = make_task(poses64.reshape(K * W, *poses64.shape[2:]).cpu())
        x_flat = out.q.double()
        if floating:
            x_flat = torch.cat([base_coordinates(out.base), x_flat], dim=-1)
        x_flat = x_flat.cpu().numpy()
        v = robot.solver_robot.oracle.judge(x_flat, task, cfg.solve.pos_tol, task.rot_tol(cfg.solve.rot_tol))
        ok_flat = v.success
        if coll is not None:
            fr_flat, _ = robot.solver_robot.oracle.collisions(x_flat, coll.take(every.repeat_interleave(W)))
            out.fr[:] = torch.as_tensor(fr_flat, device=dev)
            ok_flat = ok_flat & fr_flat
        pe, re = v.pos_err, v.rot_err
        if tree and not robot.frame_dim:
            pe, re = pe[:, 0], re[:, 0]
        out.ok[:] = torch.as_tensor(ok_flat, device=dev)
        out.pe[:] = torch.as_tensor(pe, device=dev)
        out.re[:] = torch.as_tensor(re, device=dev)
    step = torch.zeros(K, W, dtype=robot.dtype, device=dev)
    step[:, 1:] = joint_difference(robot, q_out[:, 1:], q_out[:, :-1]).abs().amax(-1)
    if start is not None:
        step[:, 0] = joint_difference(robot, q_out[:, 0], start).abs().amax(-1)
    jumps = step > cfg.jump_threshold
    base_out = base_step = None
    if floating:
        base_out = _continuous_quaternions(out.base.view(K, W, 7))
        base_step = torch.zeros(K, W, dtype=torch.float64, device=dev)
        base_step[:, 1:] = _base_step(base_out[:, 1:], base_out[:, :-1])
        if base0 is not None:
            base_step[:, 0] = _base_step(base_out[:, 0], base0)
        jumps = jumps | (base_step > cfg.jump_threshold)
    return PathResult(
        q=q_out,
        success=out.ok.view(K, W),
        pos_err=out.pe.view(err_shape),
        rot_err=out.re.view(err_shape),
        joint_step=step,
        jumps=jumps,
        retried=retried,
        max_step=step.amax(-1),
        near_singular=near_singular(robot, q_out) if robot.serial else None,
        config=cfg,
        timings={"total": time.perf_counter() - t_start, "retry": t_retry, "recovery": t_recover},
        collision_free=None if coll is None else out.fr.view(K, W),
        collision=None if coll is None else coll.task.describe(),
        frames=robot.frames if robot.frame_dim else (),
        base_pose=base_out,
        base_step=base_step,
    )


def _take_nearer(robot: Robot, current: _Answers, candidate: _Answers, rows: torch.Tensor, prev: torch.Tensor,
                 prev_base: torch.Tensor | None, score) -> _Answers:
    """``current`` (answers for ``N`` waypoints), with its ``rows`` replaced by the ``candidate``
    (answers for ``len(rows)``) where the candidate succeeds and ``current`` does not, where both
    succeed and it is nearer ``prev (N, dof)`` (and a floating base's ``prev_base (N, 7)``; see
    :func:`_distance`), or where both fail and it scores better (``score(pe, re)``: how far from the
    tolerances; a colliding answer ranks after a clear one)."""
    out = _Answers(*(None if x is None else x.clone() for x in current))
    now = current.take(rows)
    pb = None if prev_base is None else prev_base[rows]
    d_now = _distance(robot, now.q, now.base, prev[rows], now.base if pb is None else pb)
    d_c = _distance(robot, candidate.q, candidate.base, prev[rows], candidate.base if pb is None else pb)
    s_c, s_now = score(candidate.pe, candidate.re), score(now.pe, now.re)
    fr_c, fr_now = candidate.fr, now.fr
    better_fail = (fr_c & ~fr_now) | ((fr_c == fr_now) & (s_c < s_now))
    take = (candidate.ok & (~now.ok | (d_c < d_now))) | (~candidate.ok & ~now.ok & better_fail)
    out.put(rows[take], candidate.take(take))
    return out


def _unwrap(robot: Robot, q: torch.Tensor, prev: torch.Tensor) -> torch.Tensor:
    """``q (N, dof)`` with continuous joints moved by whole turns to lie within pi of ``prev``."""
    if not bool(robot.continuous.any()):
        return q
    return torch.where(robot.continuous, prev + joint_difference(robot, q, prev), q)


def _posture_steps(robot: Robot, q: torch.Tensor, base: torch.Tensor | None, task, posture: torch.Tensor,
                   cfg: PathConfig) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Closed-loop steps (``gain dt = 1``: Gauss-Newton) from ``q (K, dof)`` (and a floating base at
    ``base (K, 7)``) towards the frame task ``task`` of the next waypoint (its kind: free axis,
    bounds, several frames, whose null space the posture uses) with the posture task in the null
    space, clamped into the limits; returns the new ``q`` and base pose (float64, or None). The
    posture pull (on the joints only) is capped so that all steps together move no joint by more
    than half ``jump_threshold``: the posture is approached along the path, without jumps."""
    solver = robot.solver_robot
    x = q if base is None else torch.cat([base_coordinates(base).to(q.dtype), q], dim=-1)
    cap = 0.5 * cfg.jump_threshold / max(1, cfg.posture_steps)
    for _ in range(cfg.posture_steps):
        pull = cfg.posture_fraction * joint_difference(robot, posture, x[:, -robot.dof:])  # z, before projection
        pull = pull * (cap / pull.abs().amax(-1, keepdim=True).clamp_min(cap))
        if base is not None:
            pull = torch.cat([torch.zeros_like(x[:, :6]), pull], dim=-1)  # no pull on the base
        v, _, _, _ = task_velocity(solver, x, task, 1.0, 1e-8, x + pull, 1.0, hold_limits=True)
        x = torch.minimum(torch.maximum(x + v, solver.lower), solver.upper)
    if base is None:
        return x, None
    return x[:, 6:], base_pose7(x[:, :6].double())


def _depth(robot: Robot, ctask: CollisionTask, q: torch.Tensor, base: torch.Tensor | None) -> torch.Tensor:
    """``(n,)`` the collision depth of the spheres at ``q (n, dof)`` (and a floating base at ``base (n,
    7)``), on the solver's variables as ``ctask`` is (0: clear)."""
    solver = robot.solver_robot
    x = q if base is None else torch.cat([base_coordinates(base).to(q.dtype), q], dim=-1)
    with torch.no_grad():
        return ctask.evaluate(solver, segment_frames(solver, x), jacobian=False).depth


def _deflect(robot: Robot, targets64: torch.Tensor, prev: torch.Tensor, prev_base: torch.Tensor | None,
             cfg: SolveConfig, gen, make_task, ctask: CollisionTask) -> _Answers:
    """The solver's batched engine (:data:`batchik.solver.engines.BATCHED`) from ``prev (n, dof)`` (and a
    floating base's ``prev_base (n, 7)``) towards ``targets64 (n, [F,] 4, 4)`` with the collision task
    ``ctask`` (``n`` rows) stacked under the frame task ``make_task(targets64)``, on the solver's
    variables (a floating base's coordinates first), then polished and judged by Pinocchio with coal
    (:func:`batchik.solver.finish.polish_and_judge`)."""
    solver = robot.solver_robot
    task64 = make_task(targets64)
    x0 = prev if prev_base is None else torch.cat([base_coordinates(prev_base).to(prev.dtype), prev], dim=-1)
    problem = Problem(solver, task64, collision=ctask)
    lm = BATCHED.run(problem, x0[:, None, :], cfg, gen, ctask, mesh_check(solver, ctask))
    x_new, v = polish_and_judge(solver, lm.q[:, 0], task64, cfg, collision=ctask)
    dev = prev.device
    x_new = x_new.to(dev)
    pe, re = torch.as_tensor(v.pos_err, device=dev), torch.as_tensor(v.rot_err, device=dev)
    if not robot.frame_dim and pe.ndim == 2:  # a floating base with one end frame
        pe, re = pe[:, 0], re[:, 0]
    base = None if prev_base is None else base_pose7(x_new[:, :6].double())
    return _Answers(_unwrap(robot, x_new[:, -robot.dof:], prev), base, torch.as_tensor(v.success, device=dev),
                    pe, re, torch.as_tensor(v.collision_free, device=dev))


def _retry(robot: Robot, targets64: torch.Tensor, prev: torch.Tensor, prev_base: torch.Tensor | None,
           cfg: SolveConfig, gen, kind: dict, make_task, coll: tuple[dict, CollisionTask] | None = None,
           metric: str = "max") -> _Answers:
    """Multi-start solves of ``targets64 (n, [F,] 4, 4)`` seeded with ``prev (n, dof)`` (and a
    floating base's ``prev_base (n, 7)``); per row, the successful seed nearest the previous
    waypoint's answer (else the best one), polished and judged by Pinocchio. ``make_task``: the
    frame task of targets; ``coll``: the collision arguments of :func:`batchik.solve` for these
    ``n`` targets and their collision task: every seed's success then includes coal's verdict, and
    so does the polished one's. Continuous joints come back unwrapped next to ``prev``. ``metric``:
    ``"max"`` the :func:`_distance` (largest joint change, or the base's motion), ``"norm"``
    :class:`batchik.Nearest`'s (Euclidean norm of the joint difference; the base not counted)."""
    args, ctask = ({}, None) if coll is None else coll
    if prev_base is not None:
        args = {**args, "initial_base_pose": prev_base}
    res = solve(robot, targets64, cfg, initial_q=prev, generator=gen, **kind, **args)
    cand = _unwrap(robot, res.all_q, prev[:, None, :])  # (n, S, dof)
    cand_b = res.all_base_pose  # (n, S, 7) float64 or None
    if metric == "norm":
        dist = joint_difference(robot, cand, prev[:, None, :]).double().norm(dim=-1)
    else:
        dist = _distance(robot, cand, cand_b, prev[:, None, :], None if prev_base is None else prev_base[:, None, :])
    dist = torch.where(res.all_success, dist, torch.full_like(dist, math.inf))
    nearest = dist.argmin(-1)
    any_ok = res.all_success.any(-1)
    pick = torch.arange(len(cand), device=cand.device), nearest
    # The solve's own answer is its best seed, polished; use it where it is also the nearest.
    keep_best = ~any_ok | (nearest == res.seed_index)
    rows = torch.nonzero(~keep_best)[:, 0]
    ans = _Answers.of(res)
    ans = _Answers(*(None if x is None else x.clone() for x in ans._replace(q=_unwrap(robot, res.q, prev))))
    if len(rows):
        chosen = cand[pick][rows]
        if cand_b is not None:  # the solver's variables: the base's coordinates first
            chosen = torch.cat([base_coordinates(cand_b[pick][rows]).to(chosen.dtype), chosen], dim=-1)
        solver = robot.solver_robot
        x_new, v = polish_and_judge(solver, chosen, make_task(targets64[rows]), cfg,
                                    collision=None if ctask is None else ctask.take(rows))
        # The polish may move a clear seed into contact: keep it only where it stays solved.
        dev = ans.q.device
        better = torch.as_tensor(v.success, device=dev)
        r = rows[better]
        x_new = x_new.to(dev)[better]
        pe, re = torch.as_tensor(v.pos_err, device=dev)[better], torch.as_tensor(v.rot_err, device=dev)[better]
        if not robot.frame_dim and pe.ndim == 2:  # a floating base with one end frame
            pe, re = pe[:, 0], re[:, 0]
        base = None if cand_b is None else base_pose7(x_new[:, :6].double())
        ans.put(r, _Answers(_unwrap(robot, x_new[:, -robot.dof:], prev[r]), base, torch.ones_like(r, dtype=torch.bool),
                            pe, re, torch.ones_like(r, dtype=torch.bool)))
    return ans
