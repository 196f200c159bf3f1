"""Velocity-level (closed-loop) IK for B robots at once: the damped pseudo-inverse control step,
with a null-space posture task for redundant arms, and a tracking loop.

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

Limits (:func:`step`, :func:`track`): a joint on a position limit that ``v`` would push outwards
is held and ``v`` solved again without it (the other joints take over); a joint velocity over
``robot.velocity_limits`` scales the WHOLE ``v`` down (the direction of motion, and so the
end-frame path, is kept); then ``q + v dt`` is clamped into the position limits joint by joint (a
joint that reaches its limit stops there, and is held from the next step on). The limits are the
URDF's exact (float64) ones as the robot's dtype holds them from the inside: in float32 a limit
whose rounding falls outside the URDF's is moved one ulp in, so that every returned ``q`` lies
within the limits Pinocchio judges.

Several end frames (``load_robot(ee=[...])``): the frames' pose errors are stacked, ``e (F, 6)``
(each frame's ``log6(oMdes_f^-1 oMf_f)``), over the stacked Jacobian ``Je (6 F, n)`` of one pass
over the tree (``kinematics.frame_states``): a frame whose target is its current pose holds still
to first order (the feet), the others move towards theirs; with more task rows than variables the
damped step is the least-squares compromise. A floating base (``robot.floating``) moves too: its
six coordinates (``robot.solver_robot``: position [m] and rotation vector [rad] of the base in the
world, see ``kinematics.base_coordinates``) are variables in front of the joints, never held nor
limited, integrated with them (``coords + v_base dt``) into the new ``base_pose``; the posture task
pulls the joints only.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from .checks import check_bool, check_int, check_number, check_poses
from .errors import InputError
from .kinematics import base_pose7, check_q, solver_variables, wrap_base_rotation
from .problem import FrameTask, Pose, Task, is_task_list, to_arguments
from .robots import Robot, joint_difference
from .tasks import PoseTask, evaluate_frame_task, frames_task, held_joints, null_space_projector, pseudo_inverse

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


def _task(robot: Robot, T: torch.Tensor):
    """The full-pose task of every end frame at the targets ``T (N, 4, 4)`` / ``(N, F, 4, 4)``."""
    if robot.frame_dim:  # the tolerances only scale the reported errors: 1 keeps them as they are
        return frames_task(T, robot.frames, pos_tol=1.0, rot_tol=1.0)
    return PoseTask(T[:, :3, :3], T[:, :3, 3])


def _variables(robot: Robot, q: torch.Tensor, base_pose: object, batch: torch.Size) -> torch.Tensor:
    """The solver's variables ``x (N, n)`` for ``q (..., dof)`` of the flattened ``batch``: ``q`` itself,
    or for a floating base its coordinates at ``base_pose`` (default: the identity) in front."""
    if isinstance(base_pose, torch.Tensor):
        base_pose = base_pose.detach()
    solver, x = solver_variables(robot, q.reshape(*batch, robot.dof).detach(), base_pose)
    return x.reshape(-1, solver.dof)


def _task64(robot: Robot, T64: torch.Tensor):
    """The float64 task Pinocchio judges ``track``'s answers on, of the targets as given (not rounded
    to the robot's dtype) ``T64 (N, 4, 4)`` / ``(N, F, 4, 4)``: the oracle of a robot that is not
    serial (several frames, or a floating base) judges a stack of frames, as ``solve`` does."""
    if robot.serial:
        return _task(robot, T64)
    return frames_task(T64 if robot.frame_dim else T64[:, None], robot.frames, pos_tol=1.0, rot_tol=1.0)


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


def _from_tasks(robot: Robot, tasks, entry: str):
    """The robot of a task list's frames, its targets (``robot.frames`` order) and the columns of
    ``robot.joint_names`` its variables are (None: ``robot`` itself), through the one translation
    of :func:`batchik.problem.to_arguments`. The control law drives full poses: only :class:`Pose`
    tasks, without tolerances, weights or masks of their own, are taken."""
    for i, task in enumerate(tasks):
        if not isinstance(task, FrameTask):
            continue  # a task that is no frame task is refused below, or by to_arguments
        if type(task) is not Pose:
            raise InputError(f"tasks[{i}]: {task.describe()}: {entry} drives full poses only (the velocity law has no "
                             f"{type(task).__name__} task); give Pose tasks, or batchik.solve for this kind",
                             argument=f"tasks[{i}]")
        own = task.options() or (task.mask is not None and {"mask": 1})
        if own:
            raise InputError(f"tasks[{i}]: {task.describe()}: {entry} takes no per-frame {', '.join(own)} (the law "
                             "weighs every frame alike; track's pos_tol and rot_tol judge them)", argument=f"tasks[{i}]")
    for i, task in enumerate(tasks):
        if isinstance(task, Task) and not isinstance(task, FrameTask):
            raise InputError(f"tasks[{i}]: {type(task).__name__}: {entry} takes frame tasks only (no collision or "
                             "cost terms in the velocity law)", argument=f"tasks[{i}]")
    args = to_arguments(robot, tasks, entry=entry)
    sub = args.robot
    if sub is robot:
        return robot, args.targets, None
    missing = [n for n in sub.joint_names if n not in robot.joint_names]
    if missing:
        raise InputError(f"tasks: {', '.join(args.frames)} move {missing[0]!r}, no joint of {robot.name}'s q "
                         f"{list(robot.joint_names)}; load the robot with those frames", argument="tasks")
    cols = torch.tensor([robot.joint_names.index(n) for n in sub.joint_names], device=robot.device)
    return sub, args.targets, cols


def _scatter(q: torch.Tensor, cols: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
    """``q (..., dof)`` with its columns ``cols`` replaced by ``part (..., len(cols))`` (the joints
    that move none of the tasks' frames stay where they are)."""
    out = q.detach().to(part.dtype).expand(*part.shape[:-1], q.shape[-1]).clone()
    out[..., cols] = part
    return out


def _error_shape(robot: Robot) -> tuple[int, ...]:
    return (robot.n_frames, 6) if robot.frame_dim else (6,)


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

    The module docstring gives the maths. No limits are applied here (see :func:`step`).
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
    gain = _positive("gain", gain, allow_zero=True)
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
                v[rows] = _damped_velocity(Je[rows] * free[:, None, :], e[rows], z_r, gain, damping, rcond) * free
    return v, e, pe, re


def _damped_velocity(Je, e, z, gain: float, damping: float, rcond: float | None) -> torch.Tensor:
    """``-gain Je^+_damping e + (I - Je^+ Je) z`` ``(N, dof)`` for ``Je (N, 6, dof)``: the damped
    pseudo-inverse for the task, the undamped (rank-cut at ``rcond``) one for the projector."""
    if z is None:
        return -gain * (pseudo_inverse(Je, damping, rcond) @ e[..., None])[..., 0]
    P, P0 = pseudo_inverse(Je, damping, rcond, with_undamped=True)  # one SVD for both
    return -gain * (P @ e[..., None])[..., 0] + (null_space_projector(Je, P0) @ z[..., None])[..., 0]


def limit_velocity(robot: Robot, v: torch.Tensor) -> torch.Tensor:
    """``v (..., dof)`` scaled down as a whole, per robot, so that ``|v_i| <= robot.velocity_limits[i]``
    (for a floating base ``v`` may also be ``(..., 6 + dof)``, the base's rates first: unlimited)."""
    if robot.floating and v.shape[-1] == robot.dof + 6:
        robot = robot.solver_robot
    ratio = (v.abs() / robot.velocity_limits).amax(-1, keepdim=True)  # inf limits give 0
    return v / ratio.clamp_min(1.0)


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
    base_pose: torch.Tensor | None = None,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """One closed-loop IK control step: ``q_next (..., dof)`` from ``q (..., dof)``.

    ``v`` as in :func:`velocity` (same ``target``, ``gain``, ``damping``, ``posture``,
    ``base_pose`` arguments), with the joints on a limit that it would push outwards held, scaled
    as a whole to the robot's joint velocity limits (``velocity_limits=False`` skips this),
    integrated over ``dt`` [s] and clamped into the joint position limits.

    ``q_next`` lies inside the URDF's exact (float64) limits, also in float32 (see the module
    docstring).

    For a floating base it returns ``(q_next, base_pose_next)``: the base's coordinates
    integrated as well, ``base_pose_next (..., 7)`` ``[x, y, z, qx, qy, qz, qw]`` (``qw >= 0``) in
    the robot's dtype.

    ``target`` may be a list of :class:`batchik.Pose` tasks (targets ``(B, 4, 4)`` / ``(B, 7)``,
    :mod:`batchik.problem`; the law takes no other kind): the step of the robot of exactly those
    frames, ``q`` and ``posture`` still in ``robot.joint_names`` order (the joints that move none
    of the frames are held).
    """
    if is_task_list(target):  # turned once into the keyword call it stands for
        sub, T, cols = _from_tasks(robot, target, "velocity.step")
        if cols is None:
            return step(sub, q, T, dt, gain, damping, posture=posture, posture_gain=posture_gain,
                        velocity_limits=velocity_limits, base_pose=base_pose)
        q = check_q(robot, q)
        P = None if posture is None else check_q(robot, posture, "posture")[..., cols]
        out = step(sub, q[..., cols], T, dt, gain, damping, posture=P, posture_gain=posture_gain,
                   velocity_limits=velocity_limits, base_pose=base_pose)
        if isinstance(out, tuple):
            return _scatter(q, cols, out[0]), out[1]
        return _scatter(q, cols, out)
    dt = _positive("dt", dt)
    velocity_limits = check_bool("velocity_limits", velocity_limits)
    q = _finite_q(robot, check_q(robot, q), "q")
    batch = q.shape[:-1]
    T = _targets(robot, target, batch)
    P = None if posture is None else _posture(robot, posture, batch)
    x = _variables(robot, q, base_pose, batch)
    solver = robot.solver_robot
    limits = _inside_limits(solver)
    v, _, _, _ = task_velocity(solver, x, _task(robot, T), gain, damping, _posture_variables(robot, x, P), posture_gain,
                               hold_limits=True, limits=limits)
    x_next = _integrate(solver, x, v, dt, velocity_limits, limits)
    q_next = x_next[:, -robot.dof:].reshape(*batch, robot.dof)
    if not robot.floating:
        return q_next
    return q_next, base_pose7(x_next[:, :6]).reshape(*batch, 7)


def _integrate(solver: Robot, x: torch.Tensor, v: torch.Tensor, dt: float, velocity_limits: bool,
               limits: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``x + v dt`` for the variables ``x (N, n)`` of ``solver`` (``v`` scaled to the velocity limits
    first when asked), clamped into the position limits ``limits`` (:func:`_inside_limits`; a
    floating base's coordinates have none)."""
    if velocity_limits:
        v = limit_velocity(solver, v)
    x = torch.minimum(torch.maximum(x + v * dt, limits[0]), limits[1])
    return wrap_base_rotation(x) if solver.base_coordinates else x


@dataclass(frozen=True, eq=False)
class TrackResult:
    """The run of :func:`track` for ``B`` robots over at most ``T`` steps.

    Attributes:
        q: ``(B, dof)`` final configurations, inside the URDF's exact (float64) limits.
        pos_err: ``(B, T + 1)`` ``|p - p_target|`` [m] before each step and after the last.
        rot_err: ``(B, T + 1)`` rotation angle to the target [rad], likewise.
        error: ``(B, T + 1)`` ``|log6(oMdes^-1 oMf)|``, the norm the control law makes decay.
        converged: ``(B,)`` bool, Pinocchio's float64 verdict on exactly ``q`` (and the base's
            coordinates) against the targets as given: every frame within ``pos_tol`` [m] and
            ``rot_tol`` [rad], and ``q`` inside the exact limits. (Not the robot's-dtype errors
            above: in float32 those can sit a hair under a tolerance that the float64 error is
            just over.)
        steps: ``(B,)`` int64 steps taken (a converged robot stops moving; its later entries repeat).
        q_history: ``(B, T + 1, dof)`` configurations, when ``keep_history`` was asked, else None.
        base_pose: ``(B, 7)`` the floating base's final pose ``[x, y, z, qx, qy, qz, qw]`` (robot
            dtype), or None for a fixed base.
        base_history: ``(B, T + 1, 7)`` the base's poses, for a floating base with
            ``keep_history``, else None.

    ``T`` is the number of steps run: ``max_steps``, or fewer when every robot converged; batch
    first, then time (``error[b, k]`` is robot ``b`` before step ``k``). The error histories are in
    the robot's dtype (``converged`` is Pinocchio's check, as :func:`batchik.solve`'s ``success``);
    for several frames the worst frame's (``error`` the norm of every frame's stacked).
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
    keep_history: bool = False,
    base_pose: torch.Tensor | None = None,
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

    ``target`` may be a list of :class:`batchik.Pose` tasks, as for :func:`step` (``q``,
    ``q_history`` in ``robot.joint_names`` order; the errors of the frames in ``robot.frames`` order
    of the robot of those frames).
    """
    if is_task_list(target):  # turned once into the keyword call it stands for
        sub, T, cols = _from_tasks(robot, target, "velocity.track")
        kw = dict(max_steps=max_steps, pos_tol=pos_tol, rot_tol=rot_tol, posture_gain=posture_gain,
                  velocity_limits=velocity_limits, keep_history=keep_history, base_pose=base_pose)
        if cols is None:
            return track(sub, q0, T, dt, gain, damping, posture=posture, **kw)
        q0 = check_q(robot, q0, "q0")
        P = None if posture is None else check_q(robot, posture, "posture")[..., cols]
        res = track(sub, q0[..., cols], T, dt, gain, damping, posture=P, **kw)
        hist = None if res.q_history is None else _scatter(q0[:, None], cols, res.q_history)
        return replace(res, q=_scatter(q0, cols, res.q), q_history=hist)
    q = _finite_q(robot, check_q(robot, q0, "q0"), "q0").detach()
    if q.ndim != 2:
        raise InputError(f"q0: expected shape (B, {robot.dof}), got {tuple(q.shape)}")
    max_steps = check_int("max_steps", max_steps, low=0)
    velocity_limits, keep_history = check_bool("velocity_limits", velocity_limits), check_bool("keep_history", keep_history)
    dt = _positive("dt", dt)
    pos_tol, rot_tol = _positive("pos_tol", pos_tol), _positive("rot_tol", rot_tol)
    B = q.shape[0]
    T = _targets(robot, target, q.shape[:-1])
    P = None if posture is None else _posture(robot, posture, q.shape[:-1])
    solver = robot.solver_robot
    limits = _inside_limits(solver)
    x = _variables(robot, q, base_pose, q.shape[:-1])
    task = _task(robot, T)
    task64 = _task64(robot, _targets(robot, target, q.shape[:-1], torch.float64).cpu())
    Px = _posture_variables(robot, x, P)
    steps = torch.zeros(B, dtype=torch.long, device=robot.device)
    pe_h, re_h, e_h, x_h = [], [], [], []
    moving = torch.ones(B, dtype=torch.bool, device=robot.device)
    converged = np.zeros(B, dtype=bool)  # Pinocchio's verdict; a robot stops only on it
    for k in range(max_steps + 1):
        if Px is not None and robot.floating:
            Px = _posture_variables(robot, x, P)  # the base follows x: no pull on it
        v, e, pe, re = task_velocity(solver, x, task, gain, damping, Px, posture_gain, hold_limits=True, limits=limits)
        pe_h.append(pe)
        re_h.append(re)
        e_h.append(e.norm(dim=-1))
        if keep_history:
            x_h.append(x)
        if P is None:
            nominees = torch.nonzero(moving & (pe <= pos_tol) & (re <= rot_tol))[:, 0].cpu().numpy()
            if len(nominees):
                converged[nominees] = _judge64(solver, x, task64, nominees, pos_tol, rot_tol)
                moving = torch.from_numpy(~converged).to(robot.device)
        if k == max_steps or not bool(moving.any()):
            break
        x = torch.where(moving[:, None], _integrate(solver, x, v, dt, velocity_limits, limits), x)
        steps += moving.long()
    rest = np.nonzero(~converged)[0]  # still moving at the end (every robot with a posture)
    if len(rest):
        converged[rest] = _judge64(solver, x, task64, rest, pos_tol, rot_tol)
    hist = torch.stack(x_h, dim=1) if keep_history else None  # (B, T + 1, n)
    floating = robot.floating
    return TrackResult(
        q=x[:, -robot.dof:],
        pos_err=torch.stack(pe_h, dim=1),  # (B, T + 1)
        rot_err=torch.stack(re_h, dim=1),
        error=torch.stack(e_h, dim=1),
        converged=torch.from_numpy(converged).to(robot.device),
        steps=steps,
        q_history=None if hist is None else hist[..., -robot.dof:],  # (B, T + 1, dof)
        base_pose=base_pose7(x[:, :6]) if floating else None,
        base_history=base_pose7(hist[..., :6]) if floating and hist is not None else None,
    )


def _judge64(solver: Robot, x: torch.Tensor, task64, rows: np.ndarray, pos_tol: float, rot_tol: float) -> np.ndarray:
    """``(n,)`` bool: Pinocchio's float64 verdict (:meth:`batchik.Oracle.judge`) on exactly the
    variables ``x[rows]`` against the float64 frame task ``task64``'s rows: every frame within the
    tolerances, and inside the exact limits."""
    q64 = x.detach()[torch.as_tensor(rows, device=x.device)].double().cpu().numpy()
    part = task64.take(torch.as_tensor(rows))
    return solver.oracle.judge(q64, part, pos_tol, part.rot_tol(rot_tol)).success
