"""Batched forward kinematics and geometric Jacobians of a :class:`~batchik.robots.Robot`.

Every function takes ``q (..., dof)`` with any leading batch shape (revolute and continuous joints
in radians, prismatic joints in metres) and returns poses of the end frame in the robot's base
frame. The one rule for ``q``, as for ``solve``'s inputs: a tensor or a numpy array of any
floating-point dtype, converted to the robot's dtype (float64 input to a float32 robot is computed
in float32); a tensor on another device than the robot's is refused, never moved.

Jacobian convention (Pinocchio's ``LOCAL_WORLD_ALIGNED``): rows 0-2 are the linear velocity of the
end-frame origin, rows 3-5 the angular velocity, both in base-frame axes; columns follow
``robot.joint_names``. ``frame="local"`` gives Pinocchio's ``LOCAL`` (both in end-frame axes).

The chain is evaluated with every joint axis turned onto its local z (see
``robots.ChainConstants``), so a joint costs a constant 3x3 product and a two-column rotation.
FK and Jacobian are plain differentiable torch code.

Locked and mimic joints: the chain is evaluated on ``robot.expand(q)`` (``n_chain`` joints) and
the Jacobian's columns are folded onto the variables, ``J = J_chain @ robot.chain_map``
(``(..., 6, dof)``), so callers only ever see the variables. Without locked or mimic joints both
steps are skipped.

Trees and floating bases. A robot loaded with a list of end frames (``robot.frames``) is evaluated
in one pass over its tree of joints (``robots.ChainConstants``): poses ``(..., F, 4, 4)`` and
Jacobians ``(..., F, 6, dof)``, a column zero where the joint does not move the frame. A floating
base's pose ``base_pose (..., 7)`` / ``(..., 4, 4)`` (the root link in the world, identity by
default) puts every pose in the world frame. The Jacobian of ``robot.solver_robot`` (which the
solvers use) has ``6 + dof`` columns, those of its variables: the base position ``p_b`` [m] (columns ``[I; 0]``) and
rotation vector ``w`` [rad] (``R_b = exp(w)``, columns ``[-[p - p_b]x J_l(w); J_l(w)]`` with
``J_l`` the left Jacobian of the exponential map), then the joints. The solvers work on those
coordinates directly (:func:`frame_states`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import torch

from . import checks
from .errors import InputError
from .lie import matrix_to_quat, pose7_to_matrix, so3_exp, so3_left_jacobian, so3_log

if TYPE_CHECKING:  # robots imports this module (Robot.fk, .jacobian, .expand): the arrow points here
    from .robots import Robot

__all__ = ["fk", "jacobian", "fk_and_jacobian", "frame_states", "FrameJacobians", "base_coordinates", "base_pose7", "wrap_base_rotation", "solver_variables",
           "SegmentFrames", "segment_frames", "segment_ancestors", "end_frame", "point_jacobians"]


def check_q(robot: Robot, q: object, name: str = "q") -> torch.Tensor:
    """``q (..., dof)`` as a tensor of the robot's dtype and device (see
    :func:`batchik.checks.check_q`: any float tensor or array, converted to the robot's dtype; a
    tensor on another device is refused)."""
    return checks.check_q(name, q, robot)


def chain_values(robot: Robot, q: torch.Tensor) -> torch.Tensor:
    """``q (..., dof)`` -> chain joints ``(..., n_chain)``, unchecked (see :meth:`Robot.expand`);
    no product at all when nothing is locked or mimicked; a floating base's coordinates are
    dropped. Public-internal."""
    if robot.base_coordinates:
        q = q[..., 6:]
        if not robot.locked and not robot.mimic:
            return q
    elif robot.chain_is_identity:
        return q
    return q @ robot.chain_map.T + robot.chain_offset


def _forward(robot: Robot, q: torch.Tensor, with_jacobian: bool, segments: list | None = None):
    """``R (N, 3, 3)``, ``p (N, 3)`` of the end frame and, if asked, the joint axes and origins,
    for the chain joints ``q (N, n_chain)``. A list ``segments`` receives the ``(R, p)`` of every
    segment frame (see :func:`segment_frames`)."""
    frames = robot.constants.frames  # (n_chain + 1, 4, 4)
    prismatic = robot.constants.prismatic_flags
    n = q.shape[0]
    R = frames[0, :3, :3].expand(n, 3, 3)
    p = frames[0, :3, 3].expand(n, 3)
    cos, sin = torch.cos(q), torch.sin(q)  # (N, dof), all joints at once
    axes, origins = [], []
    if segments is not None:
        segments.append((torch.eye(3, dtype=q.dtype, device=q.device).expand(n, 3, 3), torch.zeros_like(p)))
    for i in range(len(prismatic)):
        z = R[:, :, 2]
        if with_jacobian:
            axes.append(z)
            origins.append(p)
        if prismatic[i]:
            p = p + q[:, i : i + 1] * z
        else:
            c, s = cos[:, i : i + 1], sin[:, i : i + 1]
            x, y = R[:, :, 0], R[:, :, 1]
            R = torch.stack([c * x + s * y, c * y - s * x, z], dim=-1)
        if segments is not None:
            segments.append((R, p))
        F = frames[i + 1]
        p = p + R @ F[:3, 3]
        R = R @ F[:3, :3]
    return R, p, axes, origins


def _pose(R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    n = R.shape[0]
    bottom = torch.zeros(n, 1, 4, dtype=R.dtype, device=R.device)
    bottom[:, 0, 3] = 1
    return torch.cat([torch.cat([R, p[:, :, None]], dim=-1), bottom], dim=1)


def _lwa_jacobian(robot: Robot, p_ee, axes, origins) -> torch.Tensor:
    """``axes``, ``origins``: lists of ``(N, 3)`` per chain joint, or stacked ``(N, 3, n_chain)``."""
    z = axes if isinstance(axes, torch.Tensor) else torch.stack(axes, dim=-1)  # (N, 3, n_chain)
    o = origins if isinstance(origins, torch.Tensor) else torch.stack(origins, dim=-1)  # (N, 3, n_chain)
    lin = torch.cross(z, p_ee[:, :, None] - o, dim=1)
    ang = z
    if any(robot.constants.prismatic_flags):
        pris = robot.constants.prismatic  # (n_chain,)
        lin = torch.where(pris, z, lin)
        ang = torch.where(pris, torch.zeros_like(z), z)
    J = torch.cat([lin, ang], dim=1)  # (N, 6, n_chain)
    return J if robot.chain_is_identity else J @ robot.chain_map  # (N, 6, dof)


class FrameJacobians(NamedTuple):
    """The Jacobians of ``F`` end frames by their non-zero columns (a frame of a tree moves with a
    few of the variables): ``blocks[f] (N, 6, v_f)`` (LOCAL_WORLD_ALIGNED) are the columns
    ``columns[f] (v_f,)`` (long) of frame ``f``'s ``(N, 6, n)`` Jacobian, the others zero."""

    blocks: list
    columns: list
    n: int
    runs: tuple

    def dense(self) -> torch.Tensor:
        """``(N, F, 6, n)``, the zeros written out."""
        b0 = self.blocks[0]
        J = b0.new_zeros(b0.shape[0], len(self.blocks), 6, self.n)
        for f, b in enumerate(self.blocks):
            self.place(J[:, f], slice(None), b, f)
        return J

    def place(self, out: torch.Tensor, rows: slice, block: torch.Tensor, f: int) -> None:
        """``out[:, rows][..., columns[f]] = block``, as slice copies over frame ``f``'s runs of
        consecutive columns (``Robot.frame_column_runs``: base, trunk, limb), much cheaper than an
        indexed assignment."""
        for first, end, offset in self.runs[f]:
            out[:, rows, first:end] = block[..., offset : offset + end - first]


def tree_segments(robot: Robot, x: torch.Tensor):
    """The one pass over ``robot``'s tree at its variables ``x (N, n)`` (a floating base's solver robot:
    the base's coordinates first, else the base at the origin): per chain joint ``i`` the pose of its
    segment after the joint, ``seg_R[i] (N, 3, 3)``, ``seg_p[i] (N, 3)``, and the joint's axis
    ``axes[i]`` and origin ``origins[i]`` ``(N, 3)`` (lists, in chain order); the base's ``Rb (N, 3, 3)``,
    ``pb (N, 3)``; the chain joints' values ``q (N, n_chain)``. Plain differentiable torch code, shared by
    the frames' FK and Jacobians, the collision spheres' frames and the centre of mass."""
    c = robot.constants
    n = x.shape[0]
    q = chain_values(robot, x)
    if robot.base_coordinates:
        Rb, pb = so3_exp(x[:, 3:6]), x[:, :3]
    else:
        Rb, pb = torch.eye(3, dtype=x.dtype, device=x.device).expand(n, 3, 3), x.new_zeros(n, 3)
    cos, sin = torch.cos(q), torch.sin(q)
    seg_R, seg_p, axes, origins = [], [], [], []
    for i, parent in enumerate(c.parents):
        Rp, pp = (Rb, pb) if parent < 0 else (seg_R[parent], seg_p[parent])
        F = c.frames[i]
        R, p = Rp @ F[:3, :3], pp + Rp @ F[:3, 3]
        z = R[:, :, 2]
        axes.append(z)
        origins.append(p)
        if c.prismatic_flags[i]:
            p = p + q[:, i : i + 1] * z
        else:
            co, si = cos[:, i : i + 1], sin[:, i : i + 1]
            xa, ya = R[:, :, 0], R[:, :, 1]
            R = torch.stack([co * xa + si * ya, co * ya - si * xa, z], dim=-1)
        seg_R.append(R)
        seg_p.append(p)
    return seg_R, seg_p, axes, origins, Rb, pb, q


def frame_states(robot: Robot, x: torch.Tensor, jacobian: bool = True, compact: bool = False):
    """Every end frame of ``robot`` at ``x (N, n)``, ``robot``'s variables unchecked (for a floating
    base, ``robot`` is the ``solver_robot`` and ``x`` starts with the base's coordinates): rotations
    ``R (N, F, 3, 3)``, positions ``p (N, F, 3)`` [m] and, when asked, Jacobians ``J (N, F, 6, n)``
    (LOCAL_WORLD_ALIGNED), from one pass over the tree; with ``compact`` the Jacobians as
    :class:`FrameJacobians` (their non-zero columns only: what the solvers use). Plain
    differentiable torch code."""
    c = robot.constants
    seg_R, seg_p, axes, origins, Rb, pb, q = tree_segments(robot, x)
    n_chain = len(c.parents)
    Rf, pf = [], []
    for f, parent in enumerate(c.frame_parents):
        Rp, pp = (Rb, pb) if parent < 0 else (seg_R[parent], seg_p[parent])
        F = c.frames[n_chain + f]
        Rf.append(Rp @ F[:3, :3])
        pf.append(pp + Rp @ F[:3, 3])
    R, p = torch.stack(Rf, dim=1), torch.stack(pf, dim=1)
    if not jacobian:
        return R, p, None
    J = _compact_jacobians(robot, x, p, torch.stack(axes, dim=-1), torch.stack(origins, dim=-1), pb,
                           x[:, 3:6] if robot.base_coordinates else None)
    return R, p, (J if compact else J.dense())


def _compact_jacobians(robot: Robot, x, p, z, o, pb, w) -> FrameJacobians:
    """:class:`FrameJacobians` of the frames at ``p (N, F, 3)`` from the chain's axes and origins
    ``(N, 3, n_chain)`` (and a floating base at ``pb``, ``w``)."""
    c = robot.constants
    blocks, columns = [], []
    Jl = None if w is None else so3_left_jacobian(w)  # (N, 3, 3)
    for f, (chain, variables, fold) in enumerate(robot.frame_columns):
        zf, of = z[:, :, chain], o[:, :, chain]
        lin = torch.cross(zf, p[:, f, :, None] - of, dim=1)
        ang = zf
        if any(c.prismatic_flags):
            pris = c.prismatic[chain]
            lin = torch.where(pris, zf, lin)
            ang = torch.where(pris, torch.zeros_like(zf), zf)
        J = torch.cat([lin, ang], dim=1)  # (N, 6, k)
        if fold is not None:
            J = J @ fold
        if Jl is not None:  # the base: [I; 0] for its position, [-[p - p_b]x J_l; J_l] for w
            d = (p[:, f] - pb)[:, :, None].expand_as(Jl)
            eye = torch.eye(3, dtype=x.dtype, device=x.device).expand_as(Jl)
            J_base = torch.cat([torch.cat([eye, torch.cross(Jl, d, dim=1)], dim=-1),
                                torch.cat([torch.zeros_like(eye), Jl], dim=-1)], dim=1)
            J = torch.cat([J_base, J], dim=-1)
        blocks.append(J)
        columns.append(variables)
    return FrameJacobians(blocks, columns, x.shape[-1], robot.frame_column_runs)


def base_coordinates(base_pose: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` ``[x, y, z, wx, wy, wz]`` (position [m], rotation vector [rad], ``|w| <= pi``)
    of base poses ``(..., 7)`` ``[x, y, z, qx, qy, qz, qw]`` or ``(..., 4, 4)``: the coordinates
    of ``Robot.solver_robot``'s floating base."""
    T = base_pose if base_pose.shape[-2:] == (4, 4) else pose7_to_matrix(base_pose)
    return torch.cat([T[..., :3, 3], so3_log(T[..., :3, :3])], dim=-1)


def wrap_base_rotation(x: torch.Tensor) -> torch.Tensor:
    """``x (N, 6 + dof)`` of a floating base's solver robot with every rotation vector longer than
    pi replaced by the same rotation's one of angle in ``[-pi, pi]`` along the same axis (whole turns
    taken off): the chart's Jacobian ``J_l(w)`` is singular at ``|w| = 2 pi``, which steps would
    otherwise creep towards."""
    w = x[:, 3:6]
    angle = w.norm(dim=-1, keepdim=True)
    long = angle > math.pi
    if not bool(long.any()):
        return x
    x = x.clone()
    turned = torch.remainder(angle + math.pi, 2 * math.pi) - math.pi
    x[:, 3:6] = torch.where(long, w * (turned / angle.clamp_min(1e-12)), w)
    return x


def base_pose7(coords: torch.Tensor) -> torch.Tensor:
    """``(..., 7)`` ``[x, y, z, qx, qy, qz, qw]`` (``qw >= 0``) of base coordinates ``(..., 6)``
    (the inverse of :func:`base_coordinates`)."""
    return torch.cat([coords[..., :3], matrix_to_quat(so3_exp(coords[..., 3:6]))], dim=-1)


def solver_variables(robot: Robot, q: object, base_pose: object = None) -> tuple[Robot, torch.Tensor]:
    """The solver robot (``robot.solver_robot``) and its variables ``x (..., n)`` for the user's
    ``q (..., dof)`` and, for a floating base, its pose ``base_pose`` (``(..., 7)`` / ``(..., 4, 4)``,
    default the identity; checked by :func:`batchik.checks.check_base_pose`), the base's
    coordinates in front. Differentiable in both."""
    q = check_q(robot, q)
    batch = q.shape[:-1]
    if base_pose is not None:
        coords = base_coordinates(checks.check_base_pose("base_pose", base_pose, robot, batch)).to(q.dtype)
    elif robot.base_coordinates or not robot.floating:
        return robot, q
    else:
        coords = q.new_zeros(*batch, 6)
    return robot.solver_robot, torch.cat([coords, q], dim=-1)


def _frames_shape(robot: Robot) -> tuple[int, ...]:
    return (robot.n_frames,) if robot.frame_dim else ()


def fk(robot: Robot, q: torch.Tensor, base_pose: torch.Tensor | None = None) -> torch.Tensor:
    """End-frame poses ``(..., 4, 4)`` in the base frame for ``q (..., dof)``; ``(..., F, 4, 4)``
    for a robot of several frames; in the world frame at ``base_pose`` for a floating base."""
    if robot.serial and base_pose is None:
        q = check_q(robot, q)
        batch = q.shape[:-1]
        R, p, _, _ = _forward(robot, chain_values(robot, q.reshape(-1, robot.dof)), with_jacobian=False)
        return _pose(R, p).reshape(*batch, 4, 4)
    solver, x = solver_variables(robot, q, base_pose)
    batch = x.shape[:-1]
    R, p, _ = frame_states(solver, x.reshape(-1, solver.dof), jacobian=False)
    return _pose(R.reshape(-1, 3, 3), p.reshape(-1, 3)).reshape(*batch, *_frames_shape(robot), 4, 4)


def fk_and_jacobian(robot: Robot, q: torch.Tensor, frame: str = "local_world_aligned",
                    base_pose: torch.Tensor | None = None):
    """Poses ``(..., 4, 4)`` and Jacobians ``(..., 6, dof)`` from one pass over the chain; for
    several frames ``(..., F, 4, 4)`` and ``(..., F, 6, dof)``. For a floating base the columns are
    the joints' (the base held); ``robot.solver_robot`` also has the base coordinates' (see the
    module docstring).

    ``frame``: ``"local_world_aligned"`` (base axes, default) or ``"local"`` (end-frame axes).
    """
    if frame not in ("local_world_aligned", "local"):
        raise InputError(f"frame: expected 'local_world_aligned' or 'local', got {frame!r}")
    if robot.serial and base_pose is None:
        q = check_q(robot, q)
        batch = q.shape[:-1]
        R, p, axes, origins = _forward(robot, chain_values(robot, q.reshape(-1, robot.dof)), with_jacobian=True)
        J = _lwa_jacobian(robot, p, axes, origins)
        if frame == "local":
            Rt = R.transpose(1, 2)
            J = torch.cat([Rt @ J[:, :3], Rt @ J[:, 3:]], dim=1)
        return _pose(R, p).reshape(*batch, 4, 4), J.reshape(*batch, 6, robot.dof)
    solver, x = solver_variables(robot, q, base_pose)
    batch = x.shape[:-1]
    R, p, J = frame_states(solver, x.reshape(-1, solver.dof))
    if frame == "local":
        Rt = R.transpose(-1, -2)
        J = torch.cat([Rt @ J[:, :, :3], Rt @ J[:, :, 3:]], dim=2)
    if solver is not robot:  # the user's floating robot: the joints' columns, the base held
        J = J[..., 6:]
    fs = _frames_shape(robot)
    T = _pose(R.reshape(-1, 3, 3), p.reshape(-1, 3)).reshape(*batch, *fs, 4, 4)
    return T, J.reshape(*batch, *fs, 6, robot.dof)


def jacobian(robot: Robot, q: torch.Tensor, frame: str = "local_world_aligned",
             base_pose: torch.Tensor | None = None) -> torch.Tensor:
    """Geometric Jacobians ``(..., 6, dof)`` of the end frame (``(..., F, 6, dof)`` for several
    frames; see :func:`fk_and_jacobian` for a floating base)."""
    return fk_and_jacobian(robot, q, frame, base_pose)[1]


class SegmentFrames(NamedTuple):
    """The chain's rigid segments at ``N`` configurations, for points attached to them (collision
    spheres), in the base frame.

    Segment 0 is the base link (identity); segment ``k >= 1`` is the body that chain joint ``k - 1``
    moves last (its child link and everything rigidly attached, joints off the chain held), with its
    frame the joint's frame after the joint's motion (the joint axis on its local z). For a tree the
    same holds joint by joint (``robot.constants.parents``); for a floating base's solver robot,
    segment 0 is the root link at the base's pose and every frame is in the world.

    Attributes:
        R: ``(N, n_chain + 1, 3, 3)`` segment rotations.
        p: ``(N, n_chain + 1, 3)`` segment origins [m].
        axes: ``(N, n_chain, 3)`` unit axis of every chain joint.
        origins: ``(N, n_chain, 3)`` a point on every chain joint's axis [m].
        q: ``(N, dof)`` the variables these were computed for.
    """

    R: torch.Tensor
    p: torch.Tensor
    axes: torch.Tensor
    origins: torch.Tensor
    q: torch.Tensor


def segment_frames(robot: Robot, q: torch.Tensor) -> SegmentFrames:
    """Every segment frame of the chain (see :class:`SegmentFrames`) for ``q (N, dof)``, one pass
    over the chain (plain differentiable torch code)."""
    q = check_q(robot, q)
    if q.ndim != 2:
        raise InputError(f"q: expected (N, {robot.dof}), got {tuple(q.shape)}", argument="q")
    if not robot.serial:
        return _tree_segments(robot, q)
    segs: list = []
    _, _, axes, origins = _forward(robot, chain_values(robot, q), with_jacobian=True, segments=segs)
    n = q.shape[0]
    empty = q.new_zeros(n, 0, 3)
    return SegmentFrames(
        R=torch.stack([r for r, _ in segs], dim=1),
        p=torch.stack([t for _, t in segs], dim=1),
        axes=torch.stack(axes, dim=1) if axes else empty,
        origins=torch.stack(origins, dim=1) if origins else empty,
        q=q,
    )


def _tree_segments(robot: Robot, x: torch.Tensor) -> SegmentFrames:
    """:func:`segment_frames` of a tree (a floating base's solver robot: ``x`` starts with the base's
    coordinates, segment 0 at the base's pose; the user's floating robot: the base at the origin),
    the pass of :func:`frame_states`."""
    seg_R, seg_p, axes, origins, Rb, pb, _ = tree_segments(robot, x)
    seg_R, seg_p, n = [Rb, *seg_R], [pb, *seg_p], x.shape[0]  # segment 0 the base
    empty = x.new_zeros(n, 0, 3)
    return SegmentFrames(
        R=torch.stack(seg_R, dim=1), p=torch.stack(seg_p, dim=1),
        axes=torch.stack(axes, dim=1) if axes else empty, origins=torch.stack(origins, dim=1) if origins else empty,
        q=x,
    )


def segment_ancestors(robot: Robot) -> torch.Tensor:
    """``(n_chain + 1, n_chain)`` bool: the chain joints that move segment ``k`` (its own joint
    ``k - 1`` and those above it in the tree; none for the base's segment 0). Built once per robot."""
    cache = robot.__dict__.setdefault("_segment_ancestors", {})
    if robot.device not in cache:
        parents = robot.constants.parents
        anc = torch.zeros(len(parents) + 1, len(parents), dtype=torch.bool)
        for k in range(1, len(parents) + 1):
            j = k - 1
            while j >= 0:
                anc[k, j] = True
                j = parents[j]
        cache[robot.device] = anc.to(robot.device)
    return cache[robot.device]


def end_frame(robot: Robot, frames: SegmentFrames):
    """The end frame's ``R (N, 3, 3)``, ``p (N, 3)`` and Jacobian ``(N, 6, dof)``
    (LOCAL_WORLD_ALIGNED, as :func:`fk_and_jacobian`) from the segment frames: the same pass serves
    the frame task and the collision spheres. A tree's (not ``robot.serial``): every end frame,
    ``R (N, F, 3, 3)``, ``p (N, F, 3)`` and its Jacobians as :class:`FrameJacobians` (as
    :func:`frame_states` with ``compact``)."""
    if not robot.serial:
        c = robot.constants
        n_chain = len(c.parents)
        Rf, pf = [], []
        for f, parent in enumerate(c.frame_parents):
            Rp, pp = frames.R[:, parent + 1], frames.p[:, parent + 1]
            F = c.frames[n_chain + f]
            Rf.append(Rp @ F[:3, :3])
            pf.append(pp + Rp @ F[:3, 3])
        R, p = torch.stack(Rf, dim=1), torch.stack(pf, dim=1)
        x = frames.q
        J = _compact_jacobians(robot, x, p, frames.axes.transpose(1, 2), frames.origins.transpose(1, 2),
                               frames.p[:, 0], x[:, 3:6] if robot.base_coordinates else None)
        return R, p, J
    F = robot.constants.frames[-1]
    R_last, p_last = frames.R[:, -1], frames.p[:, -1]
    p = p_last + R_last @ F[:3, 3]
    R = R_last @ F[:3, :3]
    J = _lwa_jacobian(robot, p, frames.axes.transpose(1, 2), frames.origins.transpose(1, 2))
    return R, p, J


def point_jacobians(robot: Robot, frames: SegmentFrames, points: torch.Tensor, segment: torch.Tensor) -> torch.Tensor:
    """Jacobians ``(N, m, 3, dof)`` of the base-frame velocity of points ``points (N, m, 3)`` [m]
    rigidly attached to segments ``segment (N, m)`` (long), with respect to the variables:
    column ``j`` is ``axis_j x (x - origin_j)`` (revolute) or ``axis_j`` (prismatic) for the chain
    joints before the point's segment (``j < segment``; in a tree, those above it), zero after it,
    folded through ``robot.chain_map``; a floating base's solver robot has its six columns in front
    (see the module docstring)."""
    n_chain = frames.axes.shape[1]
    z = frames.axes[:, None]  # (N, 1, n_chain, 3)
    lever = points[:, :, None, :] - frames.origins[:, None]  # (N, m, n_chain, 3)
    cols = torch.cross(z.expand_as(lever), lever, dim=-1)
    if any(robot.constants.prismatic_flags):
        cols = torch.where(robot.constants.prismatic[:, None], z, cols)
    if robot.serial:
        moves = torch.arange(n_chain, device=points.device) < segment[..., None]  # (N, m, n_chain)
    else:  # a tree: the joints above the point's segment
        moves = segment_ancestors(robot)[segment]
    J = (cols * moves[..., None]).transpose(-1, -2)  # (N, m, 3, n_chain)
    if not robot.base_coordinates:
        return J if robot.chain_is_identity else J @ robot.chain_map
    if robot.locked or robot.mimic:
        J = J @ robot.chain_map
    # The floating base: [I, -[x - p_b]x J_l(w)] for its position and rotation vector.
    x = frames.q
    Jl = so3_left_jacobian(x[:, 3:6])[:, None].expand(*points.shape[:2], 3, 3)  # (N, m, 3, 3)
    d = (points - x[:, None, :3])[..., None].expand_as(Jl)
    eye = torch.eye(3, dtype=points.dtype, device=points.device).expand_as(Jl)
    return torch.cat([eye, -torch.cross(d, Jl, dim=-2), J], dim=-1)
