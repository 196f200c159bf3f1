"""Velocity-level (closed-loop) IK for B robots at once: the damped pseudo-inverse control step,
with a null-space posture task for redundant arms, velocity damping near obstacles, and a tracking
loop.

For one robot at ``q`` and a target ``oMdes`` (Pinocchio's classic closed-loop IK example):

    e  = log6(oMdes^-1 oMf(q))           (6,)  [v; w] in the end frame (LOCAL), [m, rad]
    Je = Jlog6(oMdes^-1 oMf) J_local(q)  (6, dof), the exact derivative de/dq
    v  = -gain Je^T (Je Je^T + damping I)^-1 e  +  (I - Je^+ Je) z      [rad/s or m/s]
    q_next = clamp(q + v dt, lower, upper)

With ``Je = U diag(s) V^T`` the damped pseudo-inverse is ``V diag(s / (s^2 + damping)) U^T``, the
undamped one (``damping = 0``) ``1 / s`` with singular values below ``rcond * s_max`` dropped, and
the null-space projector ``I - Je^+ Je = I - V_r V_r^T`` over the rank-``r`` row space (all from
``batchik.tasks.linalg``; the pose residual is ``batchik.tasks.PoseTask``). The secondary task ``z = -posture_gain (q - posture)`` pulls towards a preferred posture
(``robot.neutral()``, the middle of the limits, keeps a redundant arm away from them); projected,
it cannot move the end frame to first order. The damping bounds the step near a singularity:
``|v| <= gain |e| / (2 sqrt(damping))``, where the undamped step grows as ``1 / s_min``.

Task kinds (a task list, :mod:`batchik.problem`): ``e`` and ``Je`` are the frame task's own residual
and exact Jacobian (``batchik.tasks.frame_task`` / ``frames_task``, the ones ``solve`` uses), so the
same law drives a :class:`~batchik.Position` (3 rows, the rotation free), a :class:`~batchik.FreeAxis`
(5 rows), a :class:`~batchik.Bounds` box (the excess outside it: zero inside, so the frame stops at
the box's surface) or a :class:`~batchik.Pose`, with the task's weights; each frame of a tree its
own kind, tolerances and mask (a masked frame's rows are zero: it moves freely in that row).

Limits (:func:`step`, :func:`track`): a joint on a position limit that ``v`` would push outwards
is held and ``v`` solved again without it (the other joints take over); a joint velocity over its
limit (``max_velocity``, default ``robot.velocity_limits``, the URDF's ``<limit velocity=...>``,
unlimited where it gives none) scales the WHOLE ``v`` down (the direction of motion, and so the
end-frame path, is kept: ``v / max(1, max_i |v_i| / vmax_i)``); then ``q + v dt`` is clamped into
the position limits joint by joint (a joint that reaches its limit stops there, and is held from
the next step on). The limits are the URDF's exact (float64) ones as the robot's dtype holds them
from the inside: in float32 a limit whose rounding falls outside the URDF's is moved one ulp in, so
that every returned ``q`` lies within the limits Pinocchio judges.

Collisions (:class:`~batchik.Obstacles`, :class:`~batchik.SelfCollision` in the task list): velocity
damping, as pink's and mink's collision barriers do. For every sphere pair of the collision model
(``batchik.tasks.CollisionTask``: its robot-world pairs, and with self-collision its link pairs)
closer than ``d_safe + collision_distance`` (``d_safe``: the ``Obstacles`` margin for the world, 0
for the robot's own links), the rate of approach is limited:

    d_dot = J_d v >= -collision_gain (d - d_safe) / dt

so that to first order ``d_next - d_safe >= (1 - collision_gain) (d - d_safe)``: a pair approaches
the safety distance geometrically and never crosses it (a pair already inside is pushed out). The
constraints, the closest pairs of each collision task (the robot's own and the world's apart) plus
the position limits ``lower <= q + v dt <= upper``, are solved with the damped least squares as one
small QP per robot: ``v`` is the law's ``v0`` (task, posture, held joints) projected onto the
constraints in the metric of the damped least squares,
``min (v - v0)^T (Je^T Je + damping I) (v - v0)`` s.t. ``G v <= h``, which without a posture is
exactly ``min |Je v + gain e|^2 + damping |v|^2`` under the constraints (the motion the task does not
need, the null space, is the cheapest to give up). It is solved by the primal active-set method
(:func:`_project`; few rows are ever active), batched in torch over the robots whose ``v0`` breaks a
constraint, from ``v = 0``, which keeps every constraint while the pairs are clear: every iterate is
feasible, so even a robot whose working set has not settled within the rounds gets a safe ``v`` (a
pair already inside its safety distance may not approach further). A QP rather than clamping the
constrained directions: the pairs' directions are not orthogonal, and clamping one can push another
in. The velocity limits then scale ``v`` down as a whole, which keeps every constraint (each
bound is >= 0). The pairs are found from the spheres at the start of the step: keep the distance a
step moves any sphere (``max_velocity`` times ``dt``, roughly) below ``collision_distance``, or a pair
further away can close the whole gap in one step unseen. In :func:`track`, a robot whose links are
clear on the meshes at the start (coal) while its spheres overlap (a loose sphere model: Tiago's,
Talos's; Baxter's forearm near an obstacle) lets that task's pairs (its own, the world's) overlap up
to twice its deepest overlap there (``_Damping.at_start``), rather than hold each overlapping pair
where it is, which stalled robots short of clear targets.
Trees and floating bases too (the collision
task of ``robot.solver_robot``, as ``solve`` builds it), when the tasks' frames are the robot's own
(a task list of some of a tree's frames holds its other joints, whose links the model cannot place).

Several end frames (``load_robot(ee=[...])``): the frames' errors are stacked (each frame's
residual) over the stacked Jacobian of one pass over the tree (``kinematics.frame_states``): a
frame whose target is its current pose holds still to first order (the feet), the others move
towards theirs; with more task rows than variables the damped step is the least-squares compromise.
A floating base (``robot.floating``) moves too: its six coordinates (``robot.solver_robot``:
position [m] and rotation vector [rad] of the base in the world, see
``kinematics.base_coordinates``) are variables in front of the joints, never held nor limited; the
step integrates the base's twist on SE(3): with ``v_b = (p_dot, w_dot)`` the coordinates' rates
(what :func:`velocity` returns), ``omega = J_l(w) w_dot`` is the base's angular velocity in the world,
and the new pose ``(p + p_dot dt, exp(omega dt) R_b)`` (its rotation vector back in ``[-pi, pi]``); the
posture task pulls the joints only.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from .checks import check_bool, check_int, check_number, check_poses, is_real
from .errors import InputError, InputTypeError
from .kinematics import base_pose7, check_q, segment_frames, solver_variables
from .lie import so3_exp, so3_left_jacobian, so3_log
from .problem import FrameTask, Obstacles, SelfCollision, Task, is_task_list, to_arguments
from .robots import Robot, joint_difference
from .tasks import (PoseTask, evaluate_frame_task, frame_task, frames_task, held_joints, null_space_projector,
                    pseudo_inverse)

__all__ = ["velocity", "step", "track", "TrackResult", "limit_velocity", "joint_difference"]


def _positive(name: str, v: float, allow_zero: bool = False) -> float:
    return check_number(name, v, low=0, strict=not allow_zero)


def _finite_q(robot: Robot, q: torch.Tensor, name: str) -> torch.Tensor:
    """``q`` if every entry is finite; else :class:`InputError` naming ``name``, the first bad entry
    and its joint (a NaN would otherwise reach the SVD as a torch LinAlgError)."""
    bad = ~torch.isfinite(q.detach())
    if bool(bad.any()):
        where = tuple(int(i) for i in torch.nonzero(bad)[0])
        raise InputError(f"{name}: expected finite joint values [rad, m], got {float(q.detach()[where])} at index "
                         f"{list(where)} ({robot.joint_names[where[-1]]})", argument=name)
    return q


def _inside_limits(robot: Robot) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lower, upper)`` ``(n,)`` in the robot's dtype and on its device: the exact (float64) URDF
    limits, each rounded towards the inside of its interval (``robot.lower`` / ``upper`` are
    rounded to nearest, possibly one ulp outside). Clamping into these keeps ``q`` inside the
    limits Pinocchio judges, as :func:`batchik.robots.round_inside` does for ``solve``."""
    if robot.dtype == torch.float64:
        return robot.lower, robot.upper
    lo64, hi64 = (torch.from_numpy(np.array(a)) for a in robot.limits64)
    lo, hi = lo64.to(robot.dtype), hi64.to(robot.dtype)
    lo = torch.where(lo.double() < lo64, torch.nextafter(lo, torch.full_like(lo, torch.inf)), lo)
    hi = torch.where(hi.double() > hi64, torch.nextafter(hi, torch.full_like(hi, -torch.inf)), hi)
    return lo.to(robot.device), hi.to(robot.device)


def _targets(robot: Robot, target: object, batch: torch.Size, dtype: torch.dtype | None = None) -> torch.Tensor:
    """Targets ``(N, 4, 4)`` (``(N, F, 4, 4)`` for a robot of several frames) in ``dtype`` (default
    the robot's) for the flattened batch ``batch`` of ``q``."""
    T = check_poses("target", target, dims=None, device=robot.device, dtype=dtype or robot.dtype)
    frames = (robot.n_frames,) if robot.frame_dim else ()
    if frames and (T.ndim < 3 or T.shape[-3] != robot.n_frames):
        raise InputError(
            f"target: expected poses (..., {robot.n_frames}, 4, 4) or (..., {robot.n_frames}, 7) of the frames "
            f"{list(robot.frames)}, got batch shape {tuple(T.shape[:-2])}", argument="target"
        )
    try:
        T = T.expand(*batch, *frames, 4, 4)
    except RuntimeError as exc:
        raise InputError(
            f"target: poses of batch shape {tuple(T.shape[:-2 - len(frames)])} do not broadcast to q's batch shape "
            f"{tuple(batch)}", argument="target"
        ) from exc
    return T.reshape(-1, *frames, 4, 4)


@dataclass(frozen=True, eq=False)
class _Spec:
    """What a task list states beside its targets (:func:`_from_tasks`).

    Attributes:
        kind: for one frame on a fixed base, :func:`batchik.tasks.frame_task`'s keywords
            (``free_axis``, ``pos_bounds``, ``rot_bounds``, ``pos_weight``, ``rot_weight``); for a
            tree, ``frame_options`` and ``mask`` (:func:`batchik.tasks.frames_task`'s). Empty: full
            poses.
        tolerances: the one frame's own ``pos_tol`` / ``rot_tol`` (they replace track's).
        collision: :func:`batchik.tasks.collision.collision_task`'s keywords, or None.
    """

    kind: dict = field(default_factory=dict)
    tolerances: dict = field(default_factory=dict)
    collision: dict | None = None


_POSES = _Spec()


def _task(robot: Robot, T: torch.Tensor, kind: dict | None = None, pos_tol: float = 1.0, rot_tol: float = 1.0):
    """The frame task of every end frame at the targets ``T (N, 4, 4)`` / ``(N, F, 4, 4)``: full poses,
    or the kinds of ``kind`` (:class:`_Spec`); ``pos_tol``, ``rot_tol``: the tolerances that a tree's
    per-frame ones are scaled to (they only scale the reported errors: 1 keeps them as they are)."""
    if not kind:
        if robot.frame_dim:
            return frames_task(T, robot.frames, pos_tol=pos_tol, rot_tol=rot_tol)
        return PoseTask(T[:, :3, :3], T[:, :3, 3])
    if robot.serial:
        return frame_task(T, **kind)
    kind = dict(kind)
    mask = kind.pop("mask", None)
    if mask is not None:
        mask = _rows_of(mask, T.shape[0])
    return frames_task(T if robot.frame_dim else T[:, None], robot.frames, mask=mask, pos_tol=pos_tol,
                       rot_tol=rot_tol, **kind)


def _rows_of(mask: torch.Tensor, N: int) -> torch.Tensor:
    """The tasks' ``mask (B, F)`` for the ``N`` rows of ``q`` (one row given: the same for all)."""
    if mask.shape[0] == N:
        return mask
    if mask.shape[0] == 1:
        return mask.expand(N, -1)
    raise InputError(f"tasks: masks of {mask.shape[0]} rows for q's {N} rows (give q one row per target)",
                     argument="tasks")


def _variables(robot: Robot, q: torch.Tensor, base_pose: object, batch: torch.Size) -> torch.Tensor:
    """The solver's variables ``x (N, n)`` for ``q (..., dof)`` of the flattened ``batch``: ``q`` itself,
    or for a floating base its coordinates at ``base_pose`` (default: the identity) in front."""
    if isinstance(base_pose, torch.Tensor):
        base_pose = base_pose.detach()
    solver, x = solver_variables(robot, q.reshape(*batch, robot.dof).detach(), base_pose)
    return x.reshape(-1, solver.dof)


def _task64(robot: Robot, T64: torch.Tensor, kind: dict | None = None, pos_tol: float = 1.0, rot_tol: float = 1.0):
    """The float64 task Pinocchio judges ``track``'s answers on, of the targets as given (not rounded
    to the robot's dtype) ``T64 (N, 4, 4)`` / ``(N, F, 4, 4)``: the oracle of a robot that is not
    serial (several frames, or a floating base) judges a stack of frames, as ``solve`` does."""
    if robot.serial or kind:
        return _task(robot, T64, kind, pos_tol, rot_tol)
    return frames_task(T64 if robot.frame_dim else T64[:, None], robot.frames, pos_tol=pos_tol, rot_tol=rot_tol)


def _posture_variables(robot: Robot, x: torch.Tensor, posture: torch.Tensor | None) -> torch.Tensor | None:
    """The posture ``(N, dof)`` as the solver's variables ``(N, n)``: a floating base's coordinates
    are ``x``'s own (no pull on the base)."""
    if posture is None or not robot.floating:
        return posture
    return torch.cat([x[:, :6], posture], dim=-1)


def _posture(robot: Robot, posture: object, batch: torch.Size) -> torch.Tensor:
    posture = _finite_q(robot, check_q(robot, posture, "posture"), "posture")
    try:
        return posture.expand(*batch, robot.dof).reshape(-1, robot.dof)
    except RuntimeError as exc:
        raise InputError(f"posture: shape {tuple(posture.shape)} does not broadcast to q's {tuple(batch)} + ({robot.dof},)") from exc


_NOT_IN_THE_LAW = {
    "Posture": "a cost ranks the solutions of a solve, and a control step has one answer (give posture= for the "
               "null-space posture task)",
    "LimitMargin": "a cost ranks the solutions of a solve, and a control step has one answer (the step holds the "
                   "joints on a limit and clamps into the limits)",
    "GoalSet": "a choice among goals ranks them by solving towards each, and a control step follows one target "
               "(choose the goal, then give its frame task)",
    "Nearest": "a choice among the solutions of a solve, and a control step has one answer (it starts from q)",
}
"""Why the velocity law takes no task of these kinds (any other it has not: not part of it yet)."""


def _from_tasks(robot: Robot, tasks, entry: str):
    """The robot of a task list's frames, its targets (``robot.frames`` order), the columns of
    ``robot.joint_names`` its variables are (None: ``robot`` itself) and the :class:`_Spec` of the
    list, through the one translation of :func:`batchik.problem.to_arguments`: every frame task
    kind with its own tolerances, weights and mask, and the collision tasks; no cost task."""
    for i, task in enumerate(tasks):
        if isinstance(task, (FrameTask, SelfCollision, Obstacles)) or not isinstance(task, Task):
            continue  # (what is no task at all: refused by to_arguments)
        name = type(task).__name__
        why = _NOT_IN_THE_LAW.get(name, "it is not part of the velocity law yet (batchik.solve takes it)")
        raise InputError(f"tasks[{i}]: {name}: {entry} takes frame tasks (Pose, Position, FreeAxis, Bounds) and "
                         f"collision tasks (SelfCollision, Obstacles) only: {why}", argument=f"tasks[{i}]")
    args = to_arguments(robot, tasks, entry=entry)
    sub, kw = args.robot, args.keywords
    collision = None
    if kw.get("self_collision") or kw.get("world") is not None:
        collision = {"self_collision": bool(kw.get("self_collision")), "world": kw.get("world"),
                     "margin": float(kw.get("margin") or 0.0), "srdf": kw.get("srdf")}
        which = next(i for i, t in enumerate(tasks) if isinstance(t, (SelfCollision, Obstacles)))
    if sub.serial:
        kind = {k: kw[k] for k in ("free_axis", "pos_bounds", "rot_bounds") if kw.get(k) is not None}
        kind.update({k: args.settings[k] for k in ("pos_weight", "rot_weight") if k in args.settings})
        tolerances = {k: args.settings[k] for k in ("pos_tol", "rot_tol") if k in args.settings}
    else:
        kind = {k: v for k in ("frame_options",) if (v := kw.get(k))}
        if kw.get("frame_mask") is not None:
            kind["mask"] = kw["frame_mask"].to(sub.device)
        tolerances = {}
    spec = _Spec(kind, tolerances, collision)
    if sub is robot:
        return robot, args.targets, None, spec
    missing = [n for n in sub.joint_names if n not in robot.joint_names]
    if missing:
        raise InputError(f"tasks: {', '.join(args.frames)} move {missing[0]!r}, no joint of {robot.name}'s q "
                         f"{list(robot.joint_names)}; load the robot with those frames", argument="tasks")
    if collision is not None:
        held = [n for n in robot.joint_names if n not in sub.joint_names]
        raise InputError(f"tasks[{which}]: {type(tasks[which]).__name__}: the frames {list(args.frames)} leave "
                         f"{held[0]!r} and {len(held) - 1} other joint(s) of q still, where the collision model of "
                         f"their robot cannot place its links; load the robot with exactly those frames",
                         argument=f"tasks[{which}]")
    cols = torch.tensor([robot.joint_names.index(n) for n in sub.joint_names], device=robot.device)
    return sub, args.targets, cols, spec


def _scatter(q: torch.Tensor, cols: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
    """``q (..., dof)`` with its columns ``cols`` replaced by ``part (..., len(cols))`` (the joints
    that move none of the tasks' frames stay where they are)."""
    out = q.detach().to(part.dtype).expand(*part.shape[:-1], q.shape[-1]).clone()
    out[..., cols] = part
    return out


def _error_shape(robot: Robot) -> tuple[int, ...]:
    return (robot.n_frames, 6) if robot.frame_dim else (6,)


def _entry(robot: Robot, target, entry: str, max_velocity, velocity_limits, collision_gain, collision_distance):
    """What :func:`step` and :func:`track` check and build alike: the collision gains, the robot the
    law runs on with its targets, the columns of its joints in ``robot``'s (None without a task list),
    the tasks' kinds and the velocity limits."""
    gains = _check_collision_numbers(collision_gain, collision_distance)
    cols, spec = None, _POSES
    if is_task_list(target):  # turned once into the call of the tasks' robot
        sub, target, cols, spec = _from_tasks(robot, target, entry)
    else:
        sub = robot
    return gains, sub, target, cols, spec, _max_velocity(robot, max_velocity, velocity_limits, cols)


def _max_velocity(robot: Robot, max_velocity: object, velocity_limits: bool, cols: torch.Tensor | None = None):
    """The joint velocity limits ``(dof,)`` of the robot of the step (``cols`` of ``robot``'s, for a
    task list's robot) in its dtype, or None (``velocity_limits=False``): ``max_velocity`` (a number
    for every joint, or ``(dof,)`` in ``robot.joint_names`` order, [rad/s or m/s], ``inf``: no limit)
    or, by default, the URDF's."""
    velocity_limits = check_bool("velocity_limits", velocity_limits)
    if max_velocity is None:
        if not velocity_limits:
            return None
        vmax = robot.velocity_limits
    else:
        if not velocity_limits:
            raise InputError("max_velocity: given with velocity_limits=False, which applies no velocity limit; give "
                             "one of the two", argument="max_velocity")
        if is_real(max_velocity):
            v = check_number("max_velocity", max_velocity, low=0.0, strict=True, finite=False)
            vmax = torch.full((robot.dof,), v, dtype=robot.dtype, device=robot.device)
        else:
            try:
                a = np.asarray(max_velocity.detach().cpu() if isinstance(max_velocity, torch.Tensor) else max_velocity,
                               dtype=np.float64)
            except (TypeError, ValueError):
                raise InputTypeError(f"max_velocity: expected a number or ({robot.dof},) joint velocity limits "
                                     f"[rad/s, m/s], got {type(max_velocity).__name__}",
                                     argument="max_velocity") from None
            if a.shape != (robot.dof,):
                raise InputError(f"max_velocity: expected a number or ({robot.dof},) limits, one per joint of "
                                 f"{list(robot.joint_names)}, got shape {a.shape}", argument="max_velocity")
            bad = np.nonzero(~(a > 0))[0]  # (NaN too)
            if len(bad):
                k = int(bad[0])
                raise InputError(f"max_velocity: expected limits > 0 [rad/s, m/s] (inf: none), got {a[k]} for "
                                 f"{robot.joint_names[k]} (a joint that must not move: lock it, robot.lock)",
                                 argument="max_velocity")
            vmax = torch.from_numpy(a).to(dtype=robot.dtype, device=robot.device)
    return vmax if cols is None else vmax[cols]


def _solver_limits(robot: Robot, vmax: torch.Tensor | None) -> torch.Tensor | None:
    """``vmax (dof,)`` as the solver's variables' ``(n,)``: a floating base's coordinates unlimited."""
    if vmax is None or not robot.floating:
        return vmax
    return torch.cat([torch.full((6,), torch.inf, dtype=vmax.dtype, device=vmax.device), vmax])


def _check_collision_numbers(collision_gain: float, collision_distance: float) -> tuple[float, float]:
    gain = check_number("collision_gain", collision_gain, low=0.0, strict=True)
    if gain > 1:
        raise InputError(f"collision_gain: expected a value in (0, 1], got {gain:g}: above 1 the allowed approach "
                         "(collision_gain times the clearance left) is more than the clearance itself, and a pair "
                         "crosses the safety distance within a step", argument="collision_gain")
    distance = check_number("collision_distance", collision_distance, low=0.0, strict=True, high=1.0)
    return gain, distance


def velocity(
    robot: Robot,
    q: torch.Tensor,
    target: torch.Tensor,
    *,
    gain: float = 1.0,
    damping: float = 1e-4,
    posture: torch.Tensor | None = None,
    posture_gain: float = 1.0,
    rcond: float | None = None,
    base_pose: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Joint velocities ``v (..., dof)`` that drive ``q (..., dof)`` towards ``target`` and the
    pose errors ``e (..., 6)`` (``log6(oMdes^-1 oMf)``, LOCAL frame, ``[v; w]`` [m, rad]) at ``q``.

    For a robot of several frames ``e`` is ``(..., F, 6)``, one row per frame; for a floating base
    ``v`` is ``(..., 6 + dof)``: the rates of the base's coordinates first (position [m/s], rotation
    vector [rad/s], ``robot.solver_robot.joint_names`` order), then the joints'.

    Args:
        target: ``(..., 4, 4)`` or ``(..., 7)`` poses of the end frame in the base frame (the world
            for a floating base), ``(..., F, 4, 4)`` / ``(..., F, 7)`` for several frames in
            ``robot.frames`` order, broadcastable to ``q``'s batch shape (one pose for every robot
            is fine).
        gain: convergence rate [1/s]: ``e`` decays as ``exp(-gain t)`` (per step ``1 - gain dt``).
        damping: ``lambda`` of ``Je^T (Je Je^T + lambda I)^-1`` (unit of ``Je^2``); 0 is the
            undamped pseudo-inverse.
        posture: ``(..., dof)`` preferred configuration for the null-space task (on the robot's
            device, like ``q`` and ``target``), or None.
        posture_gain: rate [1/s] of the secondary task ``z = -posture_gain (q - posture)``.
        rcond: singular values below ``rcond * s_max`` count as zero (rank cut of the projector
            and of the undamped inverse); default ``1e-10`` in float64, ``1e-5`` in float32.
        base_pose: for a floating base, ``(..., 7)`` / ``(..., 4, 4)`` the base's pose in the
            world, broadcastable to ``q``'s batch shape (default: the identity).

    The module docstring gives the maths. No limits are applied here (see :func:`step`); full poses
    only (the other kinds and collisions: a task list to :func:`step` / :func:`track`).
    """
    q = _finite_q(robot, check_q(robot, q), "q")
    batch = q.shape[:-1]
    T = _targets(robot, target, batch)
    P = None if posture is None else _posture(robot, posture, batch)
    x = _variables(robot, q, base_pose, batch)
    solver = robot.solver_robot
    v, e, _, _ = task_velocity(solver, x, _task(robot, T), gain, damping, _posture_variables(robot, x, P), posture_gain,
                               rcond)
    return v.reshape(*batch, solver.dof), e.reshape(*batch, *_error_shape(robot))


def task_velocity(robot, q, task, gain, damping, posture, posture_gain, rcond=None, hold_limits=False, limits=None):
    """``v (N, n)``, ``e (N, m)``, ``pos_err (N,)``, ``rot_err (N,)`` for the flat variables
    ``q (N, n)`` of ``robot`` (a ``solver_robot``: a floating base's coordinates first), the frame
    task ``task`` of ``N`` rows (``batchik.tasks``: a frame task, or a ``FramesTask`` for several
    frames, ``e`` its stacked residual), ``posture (N, n)`` or None (the maths of the module
    docstring; ``pos_err``, ``rot_err``: the worst frame's).

    ``hold_limits``: a joint on a limit (``limits``, default :func:`_inside_limits`) that ``v`` would
    push outwards is held (its column of ``Je`` and its posture pull dropped) and ``v`` solved again,
    so the other joints take over its share of the motion (as the batched LM does).

    The one control step of :func:`velocity`, :func:`step`, :func:`track` and the paths' posture
    steps (``batchik.paths``). Public-internal (not in ``__all__``)."""
    v, e, pe, re, _ = _task_step(robot, q, task, gain, damping, posture, posture_gain, rcond, hold_limits, limits)
    return v, e, pe, re


def _task_step(robot, q, task, gain, damping, posture, posture_gain, rcond=None, hold_limits=False, limits=None):
    """:func:`task_velocity` and the task's Jacobian ``Je (N, m, n)`` (for the collision QP's metric)."""
    gain = _positive("gain", gain, allow_zero=True)
    if not isinstance(damping, torch.Tensor):  # (N,): track's own schedule, > 0
        damping = _positive("damping", damping, allow_zero=True)
    posture_gain = _positive("posture_gain", posture_gain, allow_zero=True)
    with torch.no_grad():
        e, Je, pe, re = evaluate_frame_task(robot, task, q.detach())
        z = None
        if posture is not None and posture_gain > 0:
            z = -posture_gain * joint_difference(robot, q, posture)
        v = _damped_velocity(Je, e, z, gain, damping, rcond)
        if hold_limits:
            lower, upper = _inside_limits(robot) if limits is None else limits
            blocked = held_joints(q, lower, upper, v)
            rows = torch.nonzero(blocked.any(-1))[:, 0]
            if rows.numel():
                free = (~blocked[rows]).to(Je.dtype)
                z_r = None if z is None else z[rows] * free
                d_r = damping[rows] if isinstance(damping, torch.Tensor) else damping
                v[rows] = _damped_velocity(Je[rows] * free[:, None, :], e[rows], z_r, gain, d_r, rcond) * free
    return v, e, pe, re, Je


_CHOLESKY_MIN_DAMPING = 1e-7
"""The least damping (float64; x1,000 in float32) at which the task's damped inverse is solved by
Cholesky rather than by an SVD."""


def _damped_velocity(Je, e, z, gain: float, damping: float, rcond: float | None) -> torch.Tensor:
    """``-gain Je^+_damping e + (I - Je^+ Je) z`` ``(N, dof)`` for ``Je (N, 6, dof)``: the damped
    pseudo-inverse for the task, the undamped (rank-cut at ``rcond``) one for the projector."""
    if z is None:
        # Without a projector the damped inverse alone is needed: the normal equations (Cholesky) give
        # it ~10x faster than the SVD for large batches, wherever the damping keeps them definite in the
        # dtype (1e-8 in float32 would round away against |J|^2 ~ 1); below that, the SVD.
        definite = not isinstance(damping, torch.Tensor) and damping >= (
            _CHOLESKY_MIN_DAMPING if Je.dtype == torch.float64 else 1e3 * _CHOLESKY_MIN_DAMPING)
        return -gain * (pseudo_inverse(Je, damping, rcond, cholesky=definite) @ e[..., None])[..., 0]
    P, P0 = pseudo_inverse(Je, damping, rcond, with_undamped=True)  # one SVD for both
    return -gain * (P @ e[..., None])[..., 0] + (null_space_projector(Je, P0) @ z[..., None])[..., 0]


def limit_velocity(robot: Robot, v: torch.Tensor, max_velocity: torch.Tensor | None = None) -> torch.Tensor:
    """``v (..., dof)`` scaled down as a whole, per robot, so that ``|v_i| <= max_velocity[i]``
    (``(dof,)``, default ``robot.velocity_limits``; for a floating base ``v`` may also be
    ``(..., 6 + dof)``, the base's rates first: unlimited)."""
    if robot.floating and v.shape[-1] == robot.dof + 6:
        vmax = _solver_limits(robot, robot.velocity_limits if max_velocity is None else max_velocity)
    else:
        vmax = robot.velocity_limits if max_velocity is None else max_velocity
    ratio = (v.abs() / vmax).amax(-1, keepdim=True)  # inf limits give 0
    return v / ratio.clamp_min(1.0)


# ----- collisions: velocity damping --------------------------------------------------------------------


_ALLOWANCE = 2.0
"""How deep, in units of its deepest sphere overlap at a clear start, a collision task's sphere pairs
may go in :func:`track` (:meth:`_Damping.at_start`): 1 would hold the deepest pair where it starts,
which stalls the robots whose motion needs it to close a little (Tiago's own pairs: 2 of 8 targets;
Baxter's forearm in a world: 1 of 8, its target 8.4 mm deep in the spheres from 6.4 mm)."""


@dataclass(frozen=True, eq=False)
class _Damping:
    """The collision tasks of a step as velocity-damping constraints ``G v <= h`` (module docstring).

    Attributes:
        wide: the collision tasks (the robot's own links, the world: one task each, so that each
            keeps its own closest pairs) with every pair's safety distance widened by ``distance``
            (the spheres grown by ``distance / 2``, the world's margin raised by as much): the hinge
            ``h_w = d_safe + distance - d`` is positive exactly for the pairs within ``distance`` of
            their safety distance, its Jacobian ``-dd/dx`` (its residual and Jacobian rows: the
            closest pairs).
        judge: the task as given, for the oracle's verdict on the answers.
        gain: ``collision_gain`` (0, 1].
        distance: ``collision_distance`` [m].
        given: the tasks of ``wide`` as given (unwidened), for :meth:`at_start`.
        allowance: one ``(N,)`` [m] or None per task of ``wide``: how far its sphere pairs may
            overlap (:meth:`at_start`), None: not at all.
    """

    wide: tuple
    judge: object
    gain: float
    distance: float
    given: tuple = ()
    allowance: tuple = ()

    @classmethod
    def of(cls, solver: Robot, rows: int, collision: dict, gain: float, distance: float) -> _Damping:
        from .tasks.collision import collision_task

        judge = collision_task(solver, rows, **collision)
        own = collision_task(solver, rows, **{**collision, "world": None}) if collision["self_collision"] else None
        parts = [] if own is None else [own]
        if collision["world"] is not None:
            parts.append(collision_task(solver, rows, **{**collision, "self_collision": False}))
        parts = tuple(parts)
        return cls(tuple(cls._widen(t, distance) for t in parts), judge, gain, distance, parts, (None,) * len(parts))

    @staticmethod
    def _widen(task, distance: float):
        # Every sphere grown by distance / 2 (and the bounding spheres with them): a pair of the robot's
        # own spheres is then distance closer, a sphere and an obstacle distance / 2, which the margin
        # raised by distance / 2 makes distance too.
        g, grow = task.geometry, distance / 2
        geometry = replace(g, radii=g.radii + grow, link_radius=g.link_radius + grow, link_radii=g.link_radii + grow,
                           pair_radii=g.pair_radii + distance)
        return replace(task, margin=task.margin + grow, geometry=geometry)

    def at_start(self, solver: Robot, x: torch.Tensor) -> _Damping:
        """The damping of a run from ``x (N, n)``: a robot whose real geometry is clear at the start
        (coal: of itself for the self task, of the world for the world's) while its spheres overlap
        there (the sphere model covers the meshes loosely: Talos's and Tiago's own spheres overlap at
        clear configurations, Baxter's forearm reaches into an obstacle the meshes clear) may let
        that task's pairs overlap up to ``_ALLOWANCE`` times its deepest overlap at the start,
        rather than hold every overlapping pair where it is (which stalls the robots whose motion
        needs such a pair to close a little). A robot whose start is in contact on the meshes keeps
        the strict rule. The answers are still judged on the meshes (``collision_free``)."""
        allowance = []
        frames, x64 = segment_frames(solver, x), None  # (the start's frames, for every task)
        for task in self.given:
            depth = task.evaluate(solver, frames, jacobian=False).depth  # (N,) sphere overlap
            if not bool((depth > 0).any()):
                allowance.append(None)
                continue
            x64 = x.detach().double().cpu().numpy() if x64 is None else x64
            clear = torch.from_numpy(solver.oracle.collisions(x64, task)[0])
            allowance.append(torch.where(clear.to(x.device) & (depth > 0), depth * _ALLOWANCE, torch.zeros_like(depth)))
        return replace(self, allowance=tuple(allowance))

    def constraints(self, solver: Robot, x: torch.Tensor, dt: float, rows=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``G (N, m, n)``, ``h (N, m)`` at the variables ``x (N, n)`` (of the task's ``rows``):
        ``G v <= h`` is ``d_dot >= -gain (d - d_safe) / dt`` for the closest pairs, with
        ``d - d_safe = distance - h_w`` (rows of clear pairs: ``0 <= gain distance / dt``); the
        robot's own pairs with ``d_safe`` lowered by the allowance."""
        frames = segment_frames(solver, x)
        G, h = [], []
        for k, wide in enumerate(self.wide):
            task = wide if rows is None else wide.take(rows)
            ev = task.evaluate(solver, frames, jacobian=True)
            room = self.distance - ev.residual
            allowance = self.allowance[k] if self.allowance else None
            if allowance is not None:
                room = room + (allowance if rows is None else allowance[rows])[:, None]
            G.append(ev.jacobian)
            h.append(self.gain * room / dt)
        return torch.cat(G, dim=1), torch.cat(h, dim=1)


def _avoid(solver: Robot, x: torch.Tensor, v: torch.Tensor, Je: torch.Tensor, damping: float, dt: float,
           limits: tuple[torch.Tensor, torch.Tensor], damper: _Damping, rows=None) -> torch.Tensor:
    """``v (N, n)`` projected onto the collision constraints and the position limits of the step
    (``lower <= x + v dt <= upper``) in the damped least squares' metric (module docstring); the
    robots whose ``v`` keeps every constraint are left as they are."""
    Gc, hc = damper.constraints(solver, x, dt, rows)
    N, n = x.shape
    eye = torch.eye(n, dtype=x.dtype, device=x.device).expand(N, n, n)
    big = torch.finfo(x.dtype).max / 1e8  # an unbounded joint's limit row: never binding, still finite
    lo, hi = limits
    G = torch.cat([Gc, eye, -eye], dim=1)
    h = torch.cat([hc, ((hi - x) / dt).clamp(max=big), ((x - lo) / dt).clamp(max=big)], dim=1)
    tol = _tolerance(x.dtype) * (1 + h.abs().clamp(max=1e6))
    bad = ((G @ v[..., None])[..., 0] - h > tol).any(-1)
    idx = torch.nonzero(bad)[:, 0]
    if not idx.numel():
        return v
    floor = 1e-8 if x.dtype == torch.float64 else 1e-4  # a definite metric in the joints no task row moves
    Jb = Je[idx]
    H = Jb.transpose(1, 2) @ Jb
    H.diagonal(dim1=1, dim2=2).add_(max(float(damping), floor))
    v = v.clone()
    v[idx] = _project(v[idx], H, G[idx], h[idx], tol[idx])
    return v


def _tolerance(dtype: torch.dtype) -> float:
    return 1e-10 if dtype == torch.float64 else 1e-5


def _project(v0: torch.Tensor, H: torch.Tensor, G: torch.Tensor, h: torch.Tensor, tol: torch.Tensor) -> torch.Tensor:
    """``argmin (v - v0)^T H (v - v0)`` s.t. ``G v <= max(h, 0)`` for ``v0 (N, n)``, ``H (N, n, n)``
    definite, ``G (N, m, n)``, ``h (N, m)``: the primal active-set method (Nocedal & Wright, Algorithm
    16.3), batched, from the feasible ``v = 0``. Each round a robot either steps towards the optimum
    of its working set ``W`` (``p = v0 - v - H^-1 G_W^T mu``, ``(G_W H^-1 G_W^T) mu = G_W (v0 - v)``, so
    that ``G_W p = 0``) as far as the first constraint it meets, which joins ``W``, or, at that optimum, drops its most
    negative multiplier, or stops (every multiplier >= 0: the optimum). Every iterate is feasible, so
    a robot still moving after ``3 m`` rounds keeps its last one. A bound below 0 (a pair already
    inside its safety distance) counts as 0: the pair may not approach further."""
    N, m, _ = G.shape
    # The problem is positively homogeneous in (v0, h): solved for v0 / s, h / s and scaled back by
    # s, so that the tolerances below are relative to v0. Absolute, they took a small v0 (a robot
    # close to its target, ~1e-6 in float32) for v = 0 at the start and stalled it short of the
    # tolerances.
    s = v0.abs().amax(-1, keepdim=True).clamp(min=torch.finfo(v0.dtype).tiny, max=1.0)  # (N, 1)
    v0 = v0 / s
    h = (h.clamp_min(0.0) / s).clamp(max=torch.finfo(v0.dtype).max / 1e8)
    return s * _project_scaled(v0, H, G, h)


def _project_scaled(v0: torch.Tensor, H: torch.Tensor, G: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """:func:`_project` for ``h >= 0`` and ``v0`` of size ~1 or more (its tolerances' scale)."""
    N, m, _ = G.shape
    L = torch.linalg.cholesky(H)
    M = torch.cholesky_solve(G.transpose(1, 2), L)  # (N, n, m) H^-1 G^T
    S = G @ M  # (N, m, m)
    eps = _tolerance(v0.dtype)
    reg = eps * eps * S.diagonal(dim1=1, dim2=2).abs().amax(-1).clamp_min(1.0)  # (nearly dependent rows)
    scale = 1 + v0.abs().amax(-1)  # (N,)
    W = torch.zeros(N, m, dtype=torch.bool, device=v0.device)
    done = torch.zeros(N, dtype=torch.bool, device=v0.device)
    v = torch.zeros_like(v0)
    rows = torch.arange(N, device=v0.device)
    inf = torch.full_like(h, torch.inf)
    # A full step reaches the working set's optimum: the next p is 0 but for round-off, which with a
    # few active rows in float32 can stay just above eps (the robot then ran out every round)
    arrived = torch.zeros(N, dtype=torch.bool, device=v0.device)
    for _ in range(3 * m):
        A = W.to(v0.dtype)
        S_W = S * A[:, :, None] * A[:, None, :] + torch.diag_embed(1 - A + reg[:, None] * A)
        # the step to the working set's optimum, along G_W p = 0 (W's constraints stay exactly active)
        mu = torch.linalg.solve(S_W, (G @ (v0 - v)[..., None])[..., 0] * A) * A
        p = v0 - v - (M @ mu[..., None])[..., 0]  # (N, n)
        at = arrived | (p.abs().amax(-1) <= eps * scale)
        negative = W & (mu < -eps * (1 + mu.abs().amax(-1, keepdim=True)))
        drop = ~done & at & negative.any(-1)
        done |= at & ~negative.any(-1)
        move = ~done & ~at
        if not bool((move | drop).any()):
            break
        Gp = (G @ p[..., None])[..., 0]
        blocking = ~W & (Gp > eps * scale[:, None])
        slack = (h - (G @ v[..., None])[..., 0]).clamp_min(0.0)
        alpha, j = torch.where(blocking, slack / torch.where(blocking, Gp, torch.ones_like(Gp)), inf).min(-1)
        alpha = alpha.clamp(max=1.0)
        v = torch.where(move[:, None], v + alpha[:, None] * p, v)
        add = move & (alpha < 1)
        arrived = move & ~add
        W[rows[add], j[add]] = True
        out = torch.where(negative, mu, inf).argmin(-1)
        W[rows[drop], out[drop]] = False
    return v


# ----- the step and the loop ---------------------------------------------------------------------------


def step(
    robot: Robot,
    q: torch.Tensor,
    target: torch.Tensor,
    dt: float = 0.1,
    gain: float = 1.0,
    damping: float = 1e-4,
    *,
    posture: torch.Tensor | None = None,
    posture_gain: float = 1.0,
    velocity_limits: bool = True,
    max_velocity: object = None,
    base_pose: torch.Tensor | None = None,
    collision_gain: float = 0.5,
    collision_distance: float = 0.1,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """One closed-loop IK control step: ``q_next (..., dof)`` from ``q (..., dof)``.

    ``v`` as in :func:`velocity` (same ``target``, ``gain``, ``damping``, ``posture``,
    ``base_pose`` arguments), with the joints on a limit that it would push outwards held, scaled
    as a whole to the joint velocity limits, integrated over ``dt`` [s] and clamped into the joint
    position limits.

    Args:
        velocity_limits: False applies no joint velocity limit.
        max_velocity: the joint velocity limits [rad/s, m/s]: one number for every joint, or
            ``(dof,)`` in ``robot.joint_names`` order (``inf``: none); default the URDF's
            ``robot.velocity_limits``. ``v`` is scaled down as a whole so that none is exceeded.
        collision_gain: ``(0, 1]``, the fraction of the clearance left that a pair within
            ``collision_distance`` may close in one step (collision tasks; module docstring).
        collision_distance: [m] how far beyond its safety distance a pair is constrained.

    ``q_next`` lies inside the URDF's exact (float64) limits, also in float32 (see the module
    docstring).

    For a floating base it returns ``(q_next, base_pose_next)``: the base's twist integrated on
    SE(3) as well, ``base_pose_next (..., 7)`` ``[x, y, z, qx, qy, qz, qw]`` (``qw >= 0``) in the
    robot's dtype.

    ``target`` may be a task list (:mod:`batchik.problem`): frame tasks of any kind
    (:class:`batchik.Pose`, ``Position``, ``FreeAxis``, ``Bounds``, targets ``(B, 4, 4)`` /
    ``(B, 7)``, with their own weights and masks) and the collision tasks ``SelfCollision``,
    ``Obstacles`` (damped, module docstring): the step of the robot of exactly those frames, ``q``,
    ``posture`` and ``max_velocity`` still in ``robot.joint_names`` order (the joints that move
    none of the frames are held). Cost tasks are refused (give ``posture``).
    """
    gains, sub, target, cols, spec, vmax = _entry(robot, target, "velocity.step", max_velocity, velocity_limits,
                                                  collision_gain, collision_distance)
    if cols is None:
        return _step(sub, q, target, dt, gain, damping, posture, posture_gain, vmax, base_pose, spec, gains)
    q = check_q(robot, q)
    P = None if posture is None else check_q(robot, posture, "posture")[..., cols]
    out = _step(sub, q[..., cols], target, dt, gain, damping, P, posture_gain, vmax, base_pose, spec, gains)
    if isinstance(out, tuple):
        return _scatter(q, cols, out[0]), out[1]
    return _scatter(q, cols, out)


def _step(robot: Robot, q, target, dt, gain, damping, posture, posture_gain, vmax, base_pose, spec: _Spec, gains):
    """:func:`step` on the robot of the tasks' frames, ``vmax`` its velocity limits or None."""
    dt = _positive("dt", dt)
    q = _finite_q(robot, check_q(robot, q), "q")
    batch = q.shape[:-1]
    T = _targets(robot, target, batch)
    P = None if posture is None else _posture(robot, posture, batch)
    x = _variables(robot, q, base_pose, batch)
    solver = robot.solver_robot
    limits = _inside_limits(solver)
    task = _task(robot, T, spec.kind)
    v, _, _, _, Je = _task_step(solver, x, task, gain, damping, _posture_variables(robot, x, P), posture_gain,
                                hold_limits=True, limits=limits)
    if spec.collision is not None:
        damper = _Damping.of(solver, x.shape[0], spec.collision, *gains)
        v = _avoid(solver, x, v, Je, damping, dt, limits, damper)
    x_next = _integrate(solver, x, v, dt, _solver_limits(robot, vmax), limits)
    q_next = x_next[:, -robot.dof:].reshape(*batch, robot.dof)
    if not robot.floating:
        return q_next
    return q_next, base_pose7(x_next[:, :6]).reshape(*batch, 7)


def _integrate(solver: Robot, x: torch.Tensor, v: torch.Tensor, dt: float, vmax: torch.Tensor | None,
               limits: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``x + v dt`` for the variables ``x (N, n)`` of ``solver`` (``v`` scaled as a whole to the
    velocity limits ``vmax (n,)`` first, unless None), clamped into the position limits ``limits``
    (:func:`_inside_limits`); a floating base's twist integrated on SE(3) (module docstring)."""
    if vmax is not None:
        ratio = (v.abs() / vmax).amax(-1, keepdim=True)  # inf limits give 0
        v = v / ratio.clamp_min(1.0)
    x_next = torch.minimum(torch.maximum(x + v * dt, limits[0]), limits[1])
    if not solver.base_coordinates:
        return x_next
    w = x[:, 3:6]
    omega = (so3_left_jacobian(w) @ v[:, 3:6, None])[..., 0]  # the base's angular velocity, world axes
    R = so3_exp(omega * dt) @ so3_exp(w)
    return torch.cat([x[:, :3] + v[:, :3] * dt, so3_log(R), x_next[:, 6:]], dim=-1)


@dataclass(frozen=True, eq=False)
class TrackResult:
    """The run of :func:`track` for ``B`` robots over at most ``T`` steps.

    Attributes:
        q: ``(B, dof)`` final configurations, inside the URDF's exact (float64) limits.
        pos_err: ``(B, T + 1)`` the task's position error [m] before each step and after the last
            (full pose, position, free axis: ``|p - p_target|``; bounds: the largest excess outside
            the box).
        rot_err: ``(B, T + 1)`` its rotation error [rad], likewise (full pose, bounds: the angle to
            the target, the excess; free axis: the angle between the axes; position: the angle,
            reported, not judged).
        error: ``(B, T + 1)`` ``|e|``, the norm of the residual the control law makes decay
            (``|log6(oMdes^-1 oMf)|`` for a full pose).
        converged: ``(B,)`` bool, Pinocchio's float64 verdict on exactly ``q`` (and the base's
            coordinates) against the targets as given: every frame within ``pos_tol`` [m] and
            ``rot_tol`` [rad] (its own, where its task gives them), and ``q`` inside the exact
            limits. (Not the robot's-dtype errors above: in float32 those can sit a hair under a
            tolerance that the float64 error is just over.)
        steps: ``(B,)`` int64 steps taken (a converged robot stops moving; its later entries repeat).
        q_history: ``(B, T + 1, dof)`` configurations, when ``keep_history`` was asked, else None.
        base_pose: ``(B, 7)`` float64, the floating base's final pose ``[x, y, z, qx, qy, qz, qw]``
            (the quaternion of the base coordinates ``converged`` judged: rounded to float32 it would
            move a frame a metre away by ~1e-8 m, enough to break a verdict at its tolerance, as
            :func:`batchik.solve`'s ``base_pose``), or None for a fixed base.
        base_history: ``(B, T + 1, 7)`` float64, the base's poses, for a floating base with
            ``keep_history``, else None.
        collision_free: ``(B,)`` bool with collision tasks: Pinocchio + coal's verdict on ``q`` (the
            URDF's collision geometry clear of the obstacles by the margin, and of itself with
            ``SelfCollision``), else None. Not part of ``converged``.

    ``T`` is the number of steps run: ``max_steps``, or fewer when every robot converged; batch
    first, then time (``error[b, k]`` is robot ``b`` before step ``k``). The error histories are in
    the robot's dtype (``converged`` is Pinocchio's check, as :func:`batchik.solve`'s ``success``);
    for several frames the worst frame's, each frame's scaled by ``pos_tol`` / ``rot_tol`` over its
    own tolerances (``error`` the norm of every frame's stacked).
    """

    q: torch.Tensor
    pos_err: torch.Tensor
    rot_err: torch.Tensor
    error: torch.Tensor
    converged: torch.Tensor
    steps: torch.Tensor
    q_history: torch.Tensor | None = None
    base_pose: torch.Tensor | None = None
    base_history: torch.Tensor | None = None
    collision_free: torch.Tensor | None = None


def track(
    robot: Robot,
    q0: torch.Tensor,
    target: torch.Tensor,
    dt: float = 0.1,
    gain: float = 1.0,
    damping: float = 1e-4,
    *,
    max_steps: int = 200,
    pos_tol: float = 1e-5,
    rot_tol: float = 1e-4,
    posture: torch.Tensor | None = None,
    posture_gain: float = 1.0,
    velocity_limits: bool = True,
    max_velocity: object = None,
    keep_history: bool = False,
    base_pose: torch.Tensor | None = None,
    collision_gain: float = 0.5,
    collision_distance: float = 0.1,
) -> TrackResult:
    """Run :func:`step` for ``B`` robots ``q0 (B, dof)`` towards ``target`` ``(B, 4, 4)``/``(B, 7)``
    (or one pose for all; ``(B, F, 4, 4)`` for several frames) until each meets ``pos_tol`` [m]
    and ``rot_tol`` [rad] (every frame), or ``max_steps``.

    A robot that has converged stops moving. With a ``posture`` every robot runs the whole
    ``max_steps`` (the secondary task has no end point); ``converged`` then tells whether the pose
    tolerances hold at the end. Arguments as in :func:`step` (``base_pose (B, 7)``: a floating
    base's start, default the identity); see :class:`TrackResult`.

    ``converged`` is Pinocchio's float64 verdict on the returned ``q``, and a robot stops only on
    that verdict, so a robot that stopped is one reported converged: each step the robot's-dtype
    errors (which the control law computes anyway) nominate the moving robots within the
    tolerances, and Pinocchio judges those few rows; a nominee it rejects (a float32 error a hair
    under a tolerance) keeps moving and is nominated again. The robots still moving after the last
    step (every robot, with a ``posture``) are judged once at the end. So Pinocchio sees each robot
    about once per run, never every row at every step.

    A robot whose error ``|e|`` is below ``sqrt(damping)`` is stepped with the damping ``|e|^2``
    (``_final_damping``): near a singularity a fixed damping all but stops the last ~1e-5 of the
    error, and ``|e|^2`` still bounds ``|v|`` by ``gain / 2``.

    ``target`` may be a task list, as for :func:`step` (``q``, ``q_history`` in
    ``robot.joint_names`` order; the errors of the frames in ``robot.frames`` order of the robot of
    those frames): each frame judged by its kind, within its own tolerances where its task gives
    them (one frame's replace ``pos_tol`` / ``rot_tol``).
    """
    gains, sub, target, cols, spec, vmax = _entry(robot, target, "velocity.track", max_velocity, velocity_limits,
                                                  collision_gain, collision_distance)
    keep_history = check_bool("keep_history", keep_history)
    if cols is None:
        return _track(sub, q0, target, dt, gain, damping, max_steps, pos_tol, rot_tol, posture, posture_gain, vmax,
                      keep_history, base_pose, spec, gains)
    q0 = check_q(robot, q0, "q0")
    P = None if posture is None else check_q(robot, posture, "posture")[..., cols]
    res = _track(sub, q0[..., cols], target, dt, gain, damping, max_steps, pos_tol, rot_tol, P, posture_gain, vmax,
                 keep_history, base_pose, spec, gains)
    hist = None if res.q_history is None else _scatter(q0[:, None], cols, res.q_history)
    return replace(res, q=_scatter(q0, cols, res.q), q_history=hist)


def _track(robot: Robot, q0, target, dt, gain, damping, max_steps, pos_tol, rot_tol, posture, posture_gain, vmax,
           keep_history: bool, base_pose, spec: _Spec, gains) -> TrackResult:
    """:func:`track` on the robot of the tasks' frames, ``vmax`` its velocity limits or None."""
    q = _finite_q(robot, check_q(robot, q0, "q0"), "q0").detach()
    if q.ndim != 2:
        raise InputError(f"q0: expected shape (B, {robot.dof}), got {tuple(q.shape)}")
    max_steps = check_int("max_steps", max_steps, low=0)
    dt = _positive("dt", dt)
    pos_tol = _positive("pos_tol", spec.tolerances.get("pos_tol", pos_tol))
    rot_tol = _positive("rot_tol", spec.tolerances.get("rot_tol", rot_tol))
    B = q.shape[0]
    T = _targets(robot, target, q.shape[:-1])
    P = None if posture is None else _posture(robot, posture, q.shape[:-1])
    solver = robot.solver_robot
    limits = _inside_limits(solver)
    x = _variables(robot, q, base_pose, q.shape[:-1])
    task = _task(robot, T, spec.kind, pos_tol, rot_tol)
    task64 = _task64(robot, _targets(robot, target, q.shape[:-1], torch.float64).cpu(), _cpu(spec.kind), pos_tol,
                     rot_tol)
    judges_rotation = task.judges_rotation
    damper = None if spec.collision is None else _Damping.of(solver, B, spec.collision, *gains).at_start(solver, x)
    vmax = _solver_limits(robot, vmax)
    Px = _posture_variables(robot, x, P)
    steps = torch.zeros(B, dtype=torch.long, device=robot.device)
    pe_h, re_h, e_h, x_h = [], [], [], []
    moving = torch.ones(B, dtype=torch.bool, device=robot.device)
    converged = np.zeros(B, dtype=bool)  # Pinocchio's verdict; a robot stops only on it
    for k in range(max_steps + 1):
        if Px is not None and robot.floating:
            Px = _posture_variables(robot, x, P)  # the base follows x: no pull on it
        v, e, pe, re, Je = _task_step(solver, x, task, gain, _final_damping(damping, e_h), Px, posture_gain,
                                      hold_limits=True, limits=limits)
        pe_h.append(pe)
        re_h.append(re)
        e_h.append(e.norm(dim=-1))
        if keep_history:
            x_h.append(x)
        if P is None:
            within = moving & (pe <= pos_tol)
            if judges_rotation:
                within &= re <= rot_tol
            nominees = torch.nonzero(within)[:, 0].cpu().numpy()
            if len(nominees):
                converged[nominees] = _judge64(solver, x, task64, nominees, pos_tol, rot_tol)
                moving = torch.from_numpy(~converged).to(robot.device)
        if k == max_steps or not bool(moving.any()):
            break
        rows = torch.nonzero(moving)[:, 0]
        xm, vm = x[rows], v[rows]
        if damper is not None:
            vm = _avoid(solver, xm, vm, Je[rows], damping, dt, limits, damper, rows)
        x = x.clone()
        x[rows] = _integrate(solver, xm, vm, dt, vmax, limits)
        steps += moving.long()
    rest = np.nonzero(~converged)[0]  # still moving at the end (every robot with a posture)
    if len(rest):
        converged[rest] = _judge64(solver, x, task64, rest, pos_tol, rot_tol)
    hist = torch.stack(x_h, dim=1) if keep_history else None  # (B, T + 1, n)
    floating = robot.floating
    free = None
    if damper is not None:
        free = torch.from_numpy(solver.oracle.collisions(x.detach().double().cpu().numpy(), damper.judge)[0])
    return TrackResult(
        q=x[:, -robot.dof:],
        pos_err=torch.stack(pe_h, dim=1),  # (B, T + 1)
        rot_err=torch.stack(re_h, dim=1),
        error=torch.stack(e_h, dim=1),
        converged=torch.from_numpy(converged).to(robot.device),
        steps=steps,
        q_history=None if hist is None else hist[..., -robot.dof:],  # (B, T + 1, dof)
        base_pose=base_pose7(x[:, :6].double()) if floating else None,
        base_history=base_pose7(hist[..., :6].double()) if floating and hist is not None else None,
        collision_free=None if free is None else free.to(robot.device),
    )


def _final_damping(damping: float, errors: list) -> float | torch.Tensor:
    """The damping of a step of :func:`track`: ``damping``, or per robot ``|e|^2`` (the error before
    the last step) where that is smaller, as Levenberg-Marquardt's schedules do. Near a singularity
    a fixed damping all but stops the weak directions (the error along a singular value ``s`` decays
    by ``gain dt s^2 / (s^2 + damping)`` a step: Tiago's wrist, ``s ~ 2e-3``, 3 % of the rate), and
    the last ~1e-5 of the error there takes thousands of steps; ``|e|^2`` keeps ``|v|`` within
    ``gain / 2`` [rad/s] all the same (``gain |e| / (2 sqrt(|e|^2))``)."""
    if not errors or damping <= 0:
        return damping
    e2 = errors[-1].detach().square()
    if not bool((e2 < damping).any()):
        return damping
    return e2.clamp(min=1e-20, max=damping)


def _cpu(kind: dict) -> dict:
    """``kind`` (:class:`_Spec`) with its mask on the CPU, for the float64 task the oracle judges."""
    if isinstance(kind.get("mask"), torch.Tensor):
        return {**kind, "mask": kind["mask"].cpu()}
    return kind


def _judge64(solver: Robot, x: torch.Tensor, task64, rows: np.ndarray, pos_tol: float, rot_tol: float) -> np.ndarray:
    """``(n,)`` bool: Pinocchio's float64 verdict (:meth:`batchik.Oracle.judge`) on exactly the
    variables ``x[rows]`` against the float64 frame task ``task64``'s rows: every frame within the
    tolerances, and inside the exact limits."""
    q64 = x.detach()[torch.as_tensor(rows, device=x.device)].double().cpu().numpy()
    part = task64.take(torch.as_tensor(rows))
    return solver.oracle.judge(q64, part, pos_tol, part.rot_tol(rot_tol)).success
