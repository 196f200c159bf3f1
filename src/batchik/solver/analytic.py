"""Closed-form inverse kinematics, batched, every branch as seeds: the Universal Robots geometry
(6 joints, 8 branches) and the Franka Panda geometry (7 joints: 8 branches per angle of joint 7).

**UR.** The geometry is Hawkins' ("Analytic inverse kinematics for the Universal Robots UR-5/UR-10 arms",
2013) standard DH chain: ``alpha = (pi/2, 0, 0, pi/2, -pi/2, 0)``, ``a = (0, a2, a3, 0, 0, 0)``,
``d = (d1, 0, 0, d4, d5, d6)``, joint ``i``'s transform ``Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.
A robot has it when axes 2, 3, 4 are parallel, axis 1 meets axis 2 at a right angle, axis 4 meets
axis 5 and axis 5 meets axis 6 at right angles; its URDF then differs from the DH chain by
constant transforms at both ends and by per-joint zero offsets (and axis directions):
``T_robot(q) = base @ T_dh(sign * q + offset) @ tool``.

:func:`ur_geometry` reads these from the robot's own kinematics (Pinocchio's Jacobian at ``q = 0``:
the joint axes and points on them), not from its name, and keeps them only when the closed-form FK
matches Pinocchio on random configurations. :func:`ur_ik` solves ``(B, 4, 4)`` poses for all 8
branches, target by target in compiled code (numba); :func:`ur_seeds` turns them into solver seeds
inside the joint limits.

**Panda.** Craig's modified DH chain ``alpha = (0, -pi/2, pi/2, pi/2, -pi/2, pi/2, pi/2)``, ``a =
(0, 0, 0, a4, a5, 0, a7)``, ``d = (0, 0, d3, 0, d5, 0, 0)``, joint ``i``'s transform ``Rx(alpha_i)
Tx(a_i) Tz(d_i) Rz(theta_i)``, read and verified the same way by :func:`panda_geometry`. With
``theta7`` given the other six follow in closed form (:func:`panda_ik`; the Panda's joint 7 as the
free parameter, as in He and Liu's geometric solver, 2021, derived here anew);
:func:`panda_seeds` tries angles of joint 7 in turn until a branch lies inside the limits. :func:`closed_form_geometry` and :func:`closed_form_seeds` dispatch to
whichever family a robot belongs to.

Units: metres, radians; poses ``(..., 4, 4)`` in the robot's base frame; float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from numba import njit

from ..errors import InputError
from ..host import host64, kernel_input
from .compiled_seeding import in_slices

if TYPE_CHECKING:  # Robot.closed_form finds the geometry here: Robot for annotations only
    from ..robots import Robot

__all__ = ["URGeometry", "ur_geometry", "ur_fk", "ur_ik", "ur_seeds", "BRANCHES", "PandaGeometry",
           "panda_geometry", "panda_fk", "panda_ik", "panda_seeds", "closed_form_geometry", "closed_form_seeds",
           "closed_form_branches"]

BRANCHES = tuple((s1, s5, s3) for s1 in (1, -1) for s5 in (1, -1) for s3 in (1, -1))
"""The 8 branches in :func:`ur_ik`'s order, ``(shoulder, wrist, elbow)`` signs: branch ``k`` is
``4 * i1 + 2 * i5 + i3`` with ``i = 0`` for ``+`` and 1 for ``-``, where theta1 = atan2(p05y, p05x)
+ s1 acos(d4 / r) + pi/2, theta5 = s5 acos(cos theta5), theta3 = s3 acos(.) (DH angles). The order of
``tests/ur5_analytic.py``'s loops."""

_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
_VERIFY_TOL = 1e-9  # [m, and rotation-matrix entries]: the closed form must be Pinocchio's FK
_VERIFY_SAMPLES = 32
_DEGENERATE = 1e-9  # lines closer to parallel than this (1 - cos^2), links shorter [m]: not a UR
_WRIST_SINGULAR = 1e-9  # |sin theta5| below this: axes 4 and 6 line up, theta6 is free


@dataclass(frozen=True, eq=False)  # eq=False: compared and hashed by identity (arrays inside), as Robot
class URGeometry:
    """A robot of the UR geometry: ``T_robot(q) = base @ T_dh(sign * q + offset) @ tool``.

    Attributes:
        d1, a2, a3, d4, d5, d6: the standard DH parameters [m] of Hawkins' chain (see the module
            docstring); ``a2, a3`` are negative for the URs (the arm points along ``-x`` at 0).
            ``d1`` is measured from the point of axis 1 nearest the robot's base origin, ``d6`` to
            the point of axis 6 nearest the end frame's origin (both choices are free in DH).
        base: ``(4, 4)`` the DH base frame 0 in the robot's base frame.
        tool: ``(4, 4)`` the end frame in the DH frame 6.
        offset: ``(6,)`` [rad] the DH angles at the robot's ``q = 0``.
        sign: ``(6,)`` ``+1`` or ``-1``: ``-1`` where the robot's joint turns the other way round
            the DH axis. ``q_dh = sign * q + offset``, ``q = sign * (q_dh - offset)``. The DH
            frames are built on the robot's own axis directions, so only joints 3 and 4 can have
            ``-1`` (Hawkins' chain needs axes 2, 3, 4 pointing the same way).

    All float64 numpy arrays (read-only).
    """

    d1: float
    a2: float
    a3: float
    d4: float
    d5: float
    d6: float
    base: np.ndarray
    tool: np.ndarray
    offset: np.ndarray
    sign: np.ndarray

    def __post_init__(self) -> None:
        _freeze(self, ("base", "tool", "offset", "sign"))

    @property
    def a(self) -> tuple[float, ...]:
        """``(6,)`` the DH ``a`` [m]."""
        return (0.0, self.a2, self.a3, 0.0, 0.0, 0.0)

    @property
    def d(self) -> tuple[float, ...]:
        """``(6,)`` the DH ``d`` [m]."""
        return (self.d1, 0.0, 0.0, self.d4, self.d5, self.d6)


def _freeze(geometry: URGeometry | PandaGeometry, names: tuple[str, ...]) -> None:
    """A geometry's array fields ``names`` as read-only float64 arrays (frozen means the arrays too),
    and the inverses of its ``base`` and ``tool``, which every solve maps its targets by
    (:func:`_chain_poses`), kept beside them."""
    for name in names:
        value = np.array(getattr(geometry, name), dtype=np.float64)
        value.flags.writeable = False
        object.__setattr__(geometry, name, value)
    object.__setattr__(geometry, "_base_inv", np.ascontiguousarray(np.linalg.inv(geometry.base)))
    object.__setattr__(geometry, "_tool_inv", np.ascontiguousarray(np.linalg.inv(geometry.tool)))


def _chain_poses(geometry: URGeometry | PandaGeometry, T: np.ndarray) -> np.ndarray:
    """``(B, 4, 4)`` the chain's last DH frame in its first, ``base^-1 T tool^-1``, for end-frame
    poses ``T (B, 4, 4)`` in the robot's base frame (C-contiguous, as the kernels take it)."""
    return _chain_poses_kernel(geometry._base_inv, np.ascontiguousarray(T, dtype=np.float64), geometry._tool_inv)


@njit(cache=True, nogil=True)
def _chain_poses_kernel(base_inv, T, tool_inv):
    """``base_inv @ T[b] @ tool_inv`` for each ``T[b] (4, 4)``: ``(B, 4, 4)``."""
    M = np.empty_like(T)
    left = np.empty((4, 4))
    for b in range(T.shape[0]):
        _chain_pose_into(base_inv, T[b], tool_inv, left, M[b])
    return M


@njit(cache=True, nogil=True)
def _chain_pose_into(base_inv, T, tool_inv, left, M):
    """``M = base_inv @ T @ tool_inv`` of one pose ``T (4, 4)`` (``left (4, 4)``: work): the closed
    forms' kernels take the targets' poses and map each row themselves (a one-target solve's separate
    call and its array less)."""
    for i in range(4):
        for j in range(4):
            left[i, j] = (base_inv[i, 0] * T[0, j] + base_inv[i, 1] * T[1, j]
                          + base_inv[i, 2] * T[2, j] + base_inv[i, 3] * T[3, j])
    for i in range(4):
        for j in range(4):
            M[i, j] = (left[i, 0] * tool_inv[0, j] + left[i, 1] * tool_inv[1, j]
                       + left[i, 2] * tool_inv[2, j] + left[i, 3] * tool_inv[3, j])


# ----- geometry of lines and frames (float64, small) ------------------------------------------------


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return None if n < _DEGENERATE else v / n


def _foot(x: np.ndarray, c: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The point of the line ``c + t u`` (``|u| = 1``) nearest ``x``."""
    return c + u * float(u @ (x - c))


def _meet(c_a: np.ndarray, u_a: np.ndarray, c_b: np.ndarray, u_b: np.ndarray) -> np.ndarray | None:
    """The midpoint of the closest points of two lines (their intersection when they meet), or
    ``None`` when they are parallel. Whether they really meet is left to the FK check."""
    w, b = c_a - c_b, float(u_a @ u_b)
    den = 1.0 - b * b
    if den < _DEGENERATE:
        return None
    d, e = float(u_a @ w), float(u_b @ w)
    s, t = (b * e - d) / den, (e - b * d) / den
    return 0.5 * (c_a + s * u_a + c_b + t * u_b)


def _angle(x_from: np.ndarray, x_to: np.ndarray, z: np.ndarray) -> float:
    """Signed angle [rad] turning ``x_from`` onto ``x_to`` about ``z`` (both ``x`` orthogonal to it)."""
    return math.atan2(float(np.cross(x_from, x_to) @ z), float(x_from @ x_to))


def _frame(x: np.ndarray, z: np.ndarray, origin: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, origin
    return T


def _normal_step(o_prev: np.ndarray, x_prev: np.ndarray, z: np.ndarray, o_next: np.ndarray):
    """DH step between parallel axes: ``x`` along the common normal ``o_next - o_prev``, pointed
    the way that makes the zero offset smallest (so that the URs come out as in Hawkins, arm along
    ``-x``, ``a < 0``, offsets 0). Returns ``(x, a, offset)`` or ``None`` for a zero-length link."""
    u = _unit(o_next - o_prev)
    if u is None:
        return None
    x = min((u, -u), key=lambda c: abs(_angle(x_prev, c, z)))
    return x, float((o_next - o_prev) @ x), _angle(x_prev, x, z)


def _axes_at_zero(robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint axes ``(6, 3)`` (unit, the positive rotation's direction), a point on each ``(6, 3)``
    and the end-frame pose ``(4, 4)``, in the base frame at ``q = 0``, from Pinocchio: a revolute
    column of the LOCAL_WORLD_ALIGNED Jacobian is ``[w x (p - c); w]``, so ``c = p + w x v``."""
    q0 = np.zeros((1, 6))
    T0 = robot.pinocchio.fk(q0)[0]
    J = robot.pinocchio.jacobian(q0)[0]  # (6, 6)
    w = J[3:].T
    w = w / np.linalg.norm(w, axis=1, keepdims=True)
    c = T0[:3, 3] + np.cross(w, J[:3].T)
    return w, c, T0


def _fit(robot: Robot) -> URGeometry | None:
    """The DH frames built on the robot's axes at ``q = 0`` (unchecked: :func:`ur_geometry` checks)."""
    w, c, T0 = _axes_at_zero(robot)
    if np.any(~np.isfinite(w)) or np.any(~np.isfinite(c)):
        return None
    sign = np.ones(6)
    # Axes 3 and 4 must point as axis 2 does (alpha2 = alpha3 = 0, not pi): flip the joint otherwise.
    sign[2], sign[3] = (1.0 if w[2] @ w[1] >= 0 else -1.0), (1.0 if w[3] @ w[1] >= 0 else -1.0)
    z = w * sign[:, None]  # z[i] is DH frame i's z, joint i+1's axis
    o1 = _meet(c[0], z[0], c[1], z[1])
    o4 = _meet(c[3], z[3], c[4], z[4])
    o5 = _meet(c[4], z[4], c[5], z[5])
    if o1 is None or o4 is None or o5 is None:
        return None
    x1 = _unit(np.cross(z[0], z[1]))  # alpha1 = +pi/2: x1 = z0 x z1
    x4 = _unit(np.cross(z[3], z[4]))  # alpha4 = +pi/2
    x5 = _unit(np.cross(z[5], z[4]))  # alpha5 = -pi/2: z5 = z4 x x5
    if x1 is None or x4 is None or x5 is None:
        return None
    o0 = _foot(np.zeros(3), c[0], z[0])  # frame 0 under the robot's base origin, x0 = x1: offset1 = 0
    o2 = _foot(o1, c[2], z[2])  # d2 = 0: the normal from axis 2 to axis 3 through o1
    o3 = _foot(o2, c[3], z[3])  # d3 = 0
    step2 = _normal_step(o1, x1, z[1], o2)
    step3 = None if step2 is None else _normal_step(o2, step2[0], z[2], o3)
    if step3 is None:
        return None
    (_, a2, off2), (x3, a3, off3) = step2, step3
    o6 = _foot(T0[:3, 3], o5, z[5])  # the flange under the end frame's origin, x6 = x5: offset6 = 0
    offset = np.array([0.0, off2, off3, _angle(x3, x4, z[3]), _angle(x4, x5, z[4]), 0.0])
    base = _frame(x1, z[0], o0)
    tool = np.linalg.inv(_frame(x5, z[5], o6)) @ T0
    return URGeometry(
        d1=float((o1 - o0) @ z[0]), a2=a2, a3=a3, d4=float((o4 - o3) @ z[3]),
        d5=float((o5 - o4) @ z[4]), d6=float((o6 - o5) @ z[5]),
        base=base, tool=tool, offset=offset, sign=sign,
    )


def ur_geometry(robot: Robot) -> URGeometry | None:
    """The UR geometry of ``robot`` (:class:`URGeometry`), or ``None`` when it has none.

    Detected from the kinematics, not the name: the robot must be a serial single-frame chain on a
    fixed base with 6 revolute (or continuous) variables and nothing locked or mimicked; the DH
    frames are built on its joint axes at ``q = 0`` (Pinocchio); then the closed-form FK ``base @
    T_dh(sign * q + offset) @ tool`` must equal Pinocchio's FK within 1e-9 (m and rotation entries)
    on 32 random configurations (``robot.sample(32, generator=0)``), else ``None``. Never raises
    for a robot of another geometry. Nothing is cached: the caller may cache per robot.
    """
    if (not robot.serial or robot.floating or robot.base_coordinates or not robot.chain_is_identity
            or robot.dof != 6 or any(t not in ("revolute", "continuous") for t in robot.joint_types)):
        return None
    geometry = _fit(robot)
    if geometry is None or abs(geometry.a2) < _DEGENERATE or abs(geometry.a3) < _DEGENERATE:
        return None  # the elbow's law of cosines divides by a2 a3
    return _verified(robot, geometry, ur_fk)


def _verified(robot: Robot, geometry, fk):
    """``geometry`` if its closed-form FK ``fk(geometry, q)`` equals Pinocchio's on random
    configurations of ``robot`` (to :data:`_VERIFY_TOL`), else None."""
    q = robot.sample(_VERIFY_SAMPLES, generator=0).detach().cpu().double().numpy()
    err = np.abs(fk(geometry, q) - robot.pinocchio.fk(q)).max()
    return geometry if err <= _VERIFY_TOL else None


# ----- batched closed forms ---------------------------------------------------------------------------


def _dh(theta: np.ndarray, d: float, a: float, alpha: float) -> np.ndarray:
    """``(..., 4, 4)`` standard DH transforms ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    out = np.zeros((*np.shape(theta), 4, 4))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2], out[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2], out[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    out[..., 2, 1], out[..., 2, 2], out[..., 2, 3] = sa, ca, d
    out[..., 3, 3] = 1.0
    return out


def ur_fk(geometry: URGeometry, q: np.ndarray) -> np.ndarray:
    """Closed-form FK: ``(..., 4, 4)`` end-frame poses in the robot's base frame for ``q (..., 6)``
    [rad] in the robot's convention, float64 (``base @ T_dh(sign * q + offset) @ tool``)."""
    q = np.asarray(q, dtype=np.float64)
    theta = q * geometry.sign + geometry.offset
    T = np.broadcast_to(geometry.base, (*q.shape[:-1], 4, 4))
    for i, (d, a, alpha) in enumerate(zip(geometry.d, geometry.a, _ALPHA)):
        T = T @ _dh(theta[..., i], d, a, alpha)
    return T @ geometry.tool


# ----- compiled kernels: the closed forms target by target (numba, float64) --------------------------
# One target's branches are ~100 scalar operations: as numpy arrays of a few elements each such
# operation costs ~1 us of dispatch (a one-target solve spent 60 us in the UR closed form, 120 us in
# the Panda's first tries); compiled, a target costs ~1 us and a large batch half numpy's time.
# cache=True keeps the machine code beside the module (compiled once, ~0.5 s for the UR form and
# ~4 s for the Panda's, then loaded in ~0.2 s); nogil: other threads run meanwhile.

_TWO_PI = 2 * math.pi


@njit(cache=True, nogil=True)
def _turned_towards(x, centre):
    """Each angle of ``x`` moved by a multiple of 2 pi to the representative nearest ``centre``
    (within pi of it; scalars or arrays)."""
    return x - _TWO_PI * np.rint((x - centre) * (1.0 / _TWO_PI))


@njit(cache=True, nogil=True)
def _acos_clamped(x):
    """``acos`` of ``x`` clamped to ``[-1, 1]`` (finite for any input) and whether ``x`` was inside."""
    return math.acos(min(1.0, max(-1.0, x))), abs(x) <= 1.0


@njit(cache=True, nogil=True)
def _joint_angle(theta, sign, mid, lo, hi, limits):
    """A DH angle as the joint's angle (``sign * theta``) nearest ``mid``, and whether it lies in
    ``[lo, hi]`` (always True without ``limits``)."""
    x = _turned_towards(theta * sign, mid)
    return x, (not limits) or (lo <= x <= hi)


@njit(cache=True, nogil=True)
def _ur_kernel(T, base_inv, tool_inv, d1, a2, a3, d4, d5, d6, offset, sign, lo, hi, mid, limits, q, valid, b0, b1):
    """:func:`ur_ik` on the rows ``[b0, b1)`` of ``T (B, 4, 4)`` (each mapped to DH frame 6 in DH
    frame 0 as :func:`_chain_poses` maps it), into ``q (B, 8, 6)`` and ``valid (B, 8)``; with ``limits``
    each angle is centred on ``mid`` where the limits are finite and ``valid`` asks it inside ``[lo,
    hi]`` (:func:`ur_seeds`), else it is wrapped to ``(-pi, pi]``."""
    M, left = np.empty((4, 4)), np.empty((4, 4))
    for b in range(b0, b1):
        _chain_pose_into(base_inv, T[b], tool_inv, left, M)
        nx, ny, nz_ = M[0, 0], M[1, 0], M[2, 0]
        ox, oy, oz_ = M[0, 1], M[1, 1], M[2, 1]
        ax, ay, az_ = M[0, 2], M[1, 2], M[2, 2]
        # theta1: the wrist centre p05 lies in the plane at distance d4 from axis 1.
        px05, py05, pz05 = M[0, 3] - d6 * ax, M[1, 3] - d6 * ay, M[2, 3] - d6 * az_
        r = math.hypot(px05, py05)
        ok1 = r >= abs(d4) and r > 0.0  # r = 0 = d4: the wrist centre on axis 1, theta1 free
        phi = _acos_clamped(d4 / max(r, _DEGENERATE))[0]
        t1_base = math.atan2(py05, px05) + math.pi / 2
        for i1 in range(2):
            t1 = t1_base + (1.0 - 2.0 * i1) * phi
            c1, s1 = math.cos(t1), math.sin(t1)
            # theta5: z1 = (s1, -c1, 0) seen from frame 6 is (s5 c6, -s5 s6, c5) (Hawkins), so cos
            # theta5 = z6 . z1 and |sin theta5| = |(x6 . z1, y6 . z1)|: atan2 keeps theta5 exact near
            # the wrist singularity, where acos(cos theta5) loses half the digits.
            nz = nx * s1 - ny * c1
            oz = ox * s1 - oy * c1
            az = ax * s1 - ay * c1
            t5_abs = math.atan2(math.hypot(nz, oz), az)
            for i5 in range(2):
                s5 = 1.0 - 2.0 * i5
                t5 = s5 * t5_abs
                sn5, cs5 = math.sin(t5), math.cos(t5)
                regular = abs(sn5) >= _WRIST_SINGULAR
                # theta6 = atan2(-oz / s5, nz / s5): the sign of s5 carried instead of dividing by it.
                t6 = math.atan2(-oz * s5, nz * s5) if regular else 0.0
                cs6, sn6 = math.cos(t6), math.sin(t6)
                # Frame 4 from frame 6: x4 = R06 (c5 c6, -c5 s6, -s5), z4 = R06 (-s6, -c6, 0).
                x4x = cs5 * cs6 * nx - cs5 * sn6 * ox - sn5 * ax
                x4y = cs5 * cs6 * ny - cs5 * sn6 * oy - sn5 * ay
                x4z = cs5 * cs6 * nz_ - cs5 * sn6 * oz_ - sn5 * az_
                o4x = px05 + d5 * (sn6 * nx + cs6 * ox)
                o4y = py05 + d5 * (sn6 * ny + cs6 * oy)
                o4z = pz05 + d5 * (sn6 * nz_ + cs6 * oz_)
                # The planar arm in frame 1 (x1 = (c1, s1, 0), y1 = (0, 0, 1)): joints 2-4 are parallel.
                px, py = o4x * c1 + o4y * s1, o4z - d1
                t234 = math.atan2(x4z, x4x * c1 + x4y * s1)
                t3_abs, ok3 = _acos_clamped((px * px + py * py - a2 * a2 - a3 * a3) / (2.0 * a2 * a3))
                t2_base = math.atan2(py, px)
                for i3 in range(2):
                    t3 = (1.0 - 2.0 * i3) * t3_abs
                    t2 = t2_base - math.atan2(a3 * math.sin(t3), a2 + a3 * math.cos(t3))
                    k = 4 * i1 + 2 * i5 + i3  # BRANCHES order
                    inside = ok1 and regular and ok3
                    for j, theta in enumerate((t1, t2, t3, t234 - t2 - t3, t5, t6)):
                        x = _turned_towards((theta - offset[j]) * sign[j], 0.0)  # [-pi, pi]
                        x = x + _TWO_PI if x <= -math.pi else x
                        if limits:
                            if math.isfinite(lo[j]) and math.isfinite(hi[j]):
                                x = _turned_towards(x, mid[j])
                            inside = inside and lo[j] <= x <= hi[j]
                        q[b, k, j] = x
                    valid[b, k] = inside


def _limit_middles(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The middle of each joint's limits, 0 where a limit is not finite."""
    finite = np.isfinite(lo) & np.isfinite(hi)
    mid = np.zeros(np.shape(lo))
    mid[finite] = 0.5 * (lo[finite] + hi[finite])
    return mid


def _limits(robot: Robot | None, dof: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``robot``'s exact limits and their middles (:func:`_limit_middles`), each ``(dof,)``
    float64, as the kernels take them (built once per robot); infinite ones without a robot."""
    if robot is not None and "_closed_form_limits" in robot.__dict__:
        return robot.__dict__["_closed_form_limits"]
    lo, hi = (np.full(dof, -np.inf), np.full(dof, np.inf)) if robot is None else robot.limits64
    out = lo, hi, _limit_middles(lo, hi)
    for a in out:  # (read-only, as the robot's: one compiled signature)
        a.flags.writeable = False
    if robot is not None:
        robot.__dict__["_closed_form_limits"] = out  # (as a cached_property keeps its value)
    return out


def _ur_branches(geometry: URGeometry, T: np.ndarray, robot: Robot | None) -> tuple[np.ndarray, np.ndarray]:
    """``(B, 8, 6)`` branches and ``(B, 8)`` valid of ``T (B, 4, 4)``: :func:`ur_ik`'s without
    ``robot``, :func:`ur_seeds`' (centred in and checked against ``robot``'s limits) with it."""
    T = np.ascontiguousarray(T, dtype=np.float64)
    q, valid = np.empty((T.shape[0], 8, 6)), np.empty((T.shape[0], 8), dtype=bool)
    g = geometry
    in_slices(_ur_kernel, T.shape[0], T, g._base_inv, g._tool_inv, g.d1, g.a2, g.a3, g.d4, g.d5, g.d6, g.offset,
              g.sign, *_limits(robot, 6), robot is not None, q, valid)
    return q, valid


def ur_ik(geometry: URGeometry, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every IK branch of ``T (B, 4, 4)`` end-frame poses (robot's base frame, float64), target by
    target in compiled code.

    Returns:
        q: ``(B, 8, 6)`` [rad] in the robot's variable convention (``sign``, ``offset`` undone),
            wrapped to ``(-pi, pi]``, branches in :data:`BRANCHES` order (shoulder, wrist, elbow
            ``+`` before ``-``). Always finite: an ``acos`` argument outside ``[-1, 1]`` is clamped
            (an unreachable elbow is stretched straight, ``r < |d4|`` gives ``acos(1)``), so
            invalid branches can still seed a solver.
        valid: ``(B, 8)`` bool, False where the branch does not exist (the wrist centre within
            ``|d4|`` of axis 1: no theta1; the elbow's cosine outside ``[-1, 1]``: out of reach)
            or sits at the wrist singularity ``|sin theta5| < 1e-9``. There theta6 is free: it is
            set to 0 and theta4 takes the rest, which is still a solution, but one of a continuum,
            marked invalid (as ``tests/ur5_analytic.py`` drops it).

    Hawkins' closed form, with theta5 from the rotation (``atan2(|sin|, cos)`` of ``z1`` in frame
    6, exact near ``sin theta5 = 0`` and with no division by d6; Hawkins' position formula gives the
    same cosine) and theta4 from ``theta2 + theta3 + theta4`` (the direction of x4 in frame 1).
    """
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"T: expected (B, 4, 4) poses, got shape {T.shape}", argument="T")
    return _ur_branches(geometry, T, None)


def ur_seeds(robot: Robot, geometry: URGeometry, T: torch.Tensor | np.ndarray,
             dtype: torch.dtype | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The 8 branches of :func:`ur_ik` as seeds for ``T (B, 4, 4)`` (robot's base frame).

    Each joint's angle is moved by a multiple of 2 pi to the representative nearest the middle of
    its limits (that one is inside whenever any is; joints without finite limits keep their value).

    Returns:
        seeds: ``(B, 8, dof)`` in ``dtype`` (default the robot's) on the robot's device (rounded
            so as to stay inside the exact limits), branches in :data:`BRANCHES` order.
        valid: ``(B, 8)`` bool on the robot's device: the branch exists (``ur_ik``'s ``valid``)
            and lies inside the limits.
    """
    return _as_seeds(robot, *_ur_branches(geometry, _poses64(T), robot), dtype)


def _poses64(T: torch.Tensor | np.ndarray) -> np.ndarray:
    return host64(T) if isinstance(T, torch.Tensor) else np.asarray(T, dtype=np.float64)


def _as_seeds(robot: Robot, q: np.ndarray, valid: np.ndarray, dtype: torch.dtype | None):
    seeds = robot.round_inside(q, dtype)  # float32: a value rounded past a limit goes back inside
    return seeds.to(robot.device), torch.from_numpy(valid).to(robot.device)


# ----- the Panda geometry: 7 joints, the last one's angle as the free parameter ----------------------

_PANDA_ALPHA = (0.0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2)
# Which modified-DH lengths the closed form needs free; the others must be 0 (axes 1, 2, 3 meet at
# the shoulder, axes 5, 6 at the wrist, and the links 3-4 and 6-7 have no length along the axes).
_PANDA_FREE_A = (False, False, False, True, True, False, True)
_PANDA_FREE_D = (False, False, True, False, True, False, False)
# Where in joint 7's limits the Panda closed form tries q7: 128 values in van der Corput order (the
# middle first, then halving the gaps). On 20,000 random Panda targets 99.7% / 99.94% / 99.98% have
# exact seeds after 32 / 64 / 128 tries (~3 on average: one finds ~37%).
_PANDA_Q7_FRACTIONS = np.array([(int(f"{k:07b}"[::-1], 2) / 128 + 0.5) % 1.0 + 1 / 256 for k in range(128)])
# The few targets none of those gives a branch (a window of q7 narrower than the grid's step, near the
# limits: 6 of 10,000 random reachable targets, which then start from library poses and cost the LM
# hundreds of iterations, one of them left unsolved) try 1,024 values between them, in the same order.
_PANDA_Q7_FINE_FRACTIONS = np.array([(int(f"{k:010b}"[::-1], 2) / 1024 + 0.5) % 1.0 + 1 / 2048 for k in range(1024)])


@dataclass(frozen=True, eq=False)
class PandaGeometry:
    """A robot of the Franka Panda geometry: modified (Craig) DH joints
    ``A_i Rz(theta_i)``, ``A_i = Rx(alpha_i) Tx(a_i) Tz(d_i)``, with ``alpha = (0, -pi/2, pi/2,
    pi/2, -pi/2, pi/2, pi/2)``, ``a = (0, 0, 0, a4, a5, 0, a7)``, ``d = (0, 0, d3, 0, d5, 0, 0)``:
    ``T_robot(q) = base @ A_1 Rz(theta_1) ... A_7 Rz(theta_7) @ tool``, ``theta = sign * q``.

    The DH frames are the robot's own joint frames (as in Franka's URDFs), so there are no zero
    offsets; ``d1`` is inside ``base``.

    Attributes:
        d3, a4, a5, d5, a7: the DH lengths [m] (Panda: 0.316, 0.0825, -0.0825, 0.384, 0.088).
        base: ``(4, 4)`` joint 1's frame at ``q = 0`` in the robot's base frame.
        tool: ``(4, 4)`` the end frame in joint 7's frame (after its rotation).
        sign: ``(7,)`` ``+1``, or ``-1`` where the joint turns about ``-z`` of its frame.

    All float64 numpy arrays (read-only).
    """

    d3: float
    a4: float
    a5: float
    d5: float
    a7: float
    base: np.ndarray
    tool: np.ndarray
    sign: np.ndarray

    def __post_init__(self) -> None:
        _freeze(self, ("base", "tool", "sign"))
        object.__setattr__(self, "_lengths", np.array([self.d3, self.a4, self.a5, self.d5, self.a7]))  # the kernels'

    @property
    def a(self) -> tuple[float, ...]:
        """``(7,)`` the DH ``a`` [m]."""
        return (0.0, 0.0, 0.0, self.a4, self.a5, 0.0, self.a7)

    @property
    def d(self) -> tuple[float, ...]:
        """``(7,)`` the DH ``d`` [m]."""
        return (0.0, 0.0, self.d3, 0.0, self.d5, 0.0, 0.0)


def _joint_frames_at_zero(robot: Robot) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray] | None:
    """Each variable's joint frame at ``q = 0`` ``(4, 4)`` in the robot's base frame, its axis in that
    frame ``(3,)`` (Pinocchio's LOCAL motion subspace) and the end frame in the base frame; None
    unless every variable is a one-column Pinocchio joint on the path to the end frame."""
    import pinocchio as pin

    pm = robot.pinocchio
    model, data = pm.model, pm.data
    ids = [model.getJointId(name) for name in robot.joint_names]
    if any(j >= model.njoints or model.nvs[j] != 1 for j in ids):
        return None
    pin.computeJointJacobians(model, data, pm.to_pinocchio(np.zeros(robot.dof)))
    base_inv = pm.oMbase.inverse()
    frames = [(base_inv * data.oMi[j]).homogeneous for j in ids]
    axes = [pin.getJointJacobian(model, data, j, pin.LOCAL)[3:, model.idx_vs[j]] for j in ids]
    end = (base_inv * pin.updateFramePlacement(model, data, pm.ee_id)).homogeneous
    return frames, axes, end


def _panda_fit(robot: Robot) -> PandaGeometry | None:
    """The Panda's DH lengths read from the robot's joint frames (unchecked: :func:`panda_geometry`
    checks the FK)."""
    read = _joint_frames_at_zero(robot)
    if read is None:
        return None
    frames, axes, end = read
    sign = np.empty(7)
    for i, w in enumerate(axes):
        if abs(abs(w[2]) - 1.0) > _VERIFY_TOL:  # the frames must turn about their own z
            return None
        sign[i] = math.copysign(1.0, w[2])
    a, d = np.zeros(7), np.zeros(7)
    for i in range(1, 7):
        A = np.linalg.inv(frames[i - 1]) @ frames[i]
        ca, sa = math.cos(_PANDA_ALPHA[i]), math.sin(_PANDA_ALPHA[i])
        Rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
        if np.abs(A[:3, :3] - Rx).max() > _VERIFY_TOL:
            return None
        local = Rx.T @ A[:3, 3]  # Tx(a) Tz(d) after Rx(alpha): (a, 0, d)
        if abs(local[1]) > _VERIFY_TOL:
            return None
        a[i], d[i] = local[0], local[2]
    for values, free in ((a, _PANDA_FREE_A), (d, _PANDA_FREE_D)):
        for value, is_free in zip(values, free):
            if is_free != (abs(value) > _DEGENERATE):
                return None
    return PandaGeometry(d3=d[2], a4=a[3], a5=a[4], d5=d[4], a7=a[6], base=frames[0],
                         tool=np.linalg.inv(frames[6]) @ end, sign=sign)


def panda_geometry(robot: Robot) -> PandaGeometry | None:
    """The Panda geometry of ``robot`` (:class:`PandaGeometry`), or ``None`` when it has none.

    Detected from the kinematics, not the name: a serial single-frame chain on a fixed base with 7
    revolute variables, nothing locked or mimicked, whose joint frames at ``q = 0`` (Pinocchio) are
    the modified DH frames of the Panda's pattern; then the closed-form FK must equal Pinocchio's
    within 1e-9 on 32 random configurations, as for :func:`ur_geometry`. Never raises.
    """
    if (not robot.serial or robot.floating or robot.base_coordinates or not robot.chain_is_identity
            or robot.dof != 7 or any(t != "revolute" for t in robot.joint_types)):
        return None
    geometry = _panda_fit(robot)
    return None if geometry is None else _verified(robot, geometry, panda_fk)


def _mdh(theta: np.ndarray, d: float, a: float, alpha: float) -> np.ndarray:
    """``(..., 4, 4)`` modified DH transforms ``Rx(alpha) Tx(a) Rz(theta) Tz(d)``."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    out = np.zeros((*np.shape(theta), 4, 4))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 3] = ct, -st, a
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2], out[..., 1, 3] = st * ca, ct * ca, -sa, -sa * d
    out[..., 2, 0], out[..., 2, 1], out[..., 2, 2], out[..., 2, 3] = st * sa, ct * sa, ca, ca * d
    out[..., 3, 3] = 1.0
    return out


def panda_fk(geometry: PandaGeometry, q: np.ndarray) -> np.ndarray:
    """Closed-form FK: ``(..., 4, 4)`` end-frame poses in the robot's base frame for ``q (..., 7)``
    [rad], float64 (``base @ prod_i A_i Rz(sign_i q_i) @ tool``)."""
    q = np.asarray(q, dtype=np.float64)
    theta = q * geometry.sign
    T = np.broadcast_to(geometry.base, (*q.shape[:-1], 4, 4))
    for i, (d, a, alpha) in enumerate(zip(geometry.d, geometry.a, _PANDA_ALPHA)):
        T = T @ _mdh(theta[..., i], d, a, alpha)
    return T @ geometry.tool


def panda_ik(geometry: PandaGeometry, T: np.ndarray, q7: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every IK branch of ``T (B, 4, 4)`` end-frame poses (robot's base frame, float64) for each
    given angle of joint 7, ``q7 (B, K)`` [rad], target by target in compiled code.

    Returns:
        q: ``(B, K, 8, 7)`` [rad] in the robot's convention, wrapped to ``(-pi, pi]`` (``q7`` itself
            as given), branches ordered (elbow ``theta4``, wrist ``theta5``, shoulder ``theta2``)
            ``+`` before ``-``. Always finite: invalid branches still seed a solver.
        valid: ``(B, K, 8)`` bool, False where the branch does not exist for this ``q7`` (the
            wrist point out of the elbow's reach, or no ``theta5`` for the elbow's angle).

    With ``theta7`` fixed, frame 6 is known: its origin ``P6`` sits ``a7`` back along frame 6's
    ``x`` from frame 7's. The shoulder ``S`` (where axes 1, 2, 3 meet, joint 1's origin) is at a
    distance from ``P6`` that depends on ``theta4`` alone, ``A cos4 + B sin4 = c``: two elbows.
    Seen from frame 6, ``S`` is ``Rz(-theta6) (w cos5, Y, w sin5)`` with ``w, Y`` known from
    ``theta4``: two wrists, ``w cos5 = +-sqrt(|S_xy|^2 - Y^2)``. Then ``R_03 = Rz(theta1)
    Ry(theta2) Rz(theta3)``, ZYZ Euler angles: two shoulders (at ``theta2 = 0`` only ``theta1 +
    theta3`` is fixed: ``theta1 = 0``). The second of each pair is the first turned by ``pi``, so
    each ``atan2`` is taken once; cosines and sines come from the same ratios, not from angles.
    """
    T = np.asarray(T, dtype=np.float64)
    q7 = np.asarray(q7, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"T: expected (B, 4, 4) poses, got shape {T.shape}", argument="T")
    if q7.ndim != 2 or q7.shape[0] != T.shape[0]:
        raise InputError(f"q7: expected ({T.shape[0]}, K) angles, got shape {q7.shape}", argument="q7")
    B, K = q7.shape
    M = np.repeat(_chain_poses(geometry, T), K, axis=0)
    q, valid = np.empty((B * K, 8, 7)), np.empty((B * K, 8), dtype=bool)
    _panda_rows(geometry._lengths, geometry.sign, M, kernel_input(q7.reshape(-1)), *_limits(None, 7),
                False, q, valid)
    q[..., :6] = np.where(q[..., :6] <= -math.pi, q[..., :6] + 2 * math.pi, q[..., :6])  # (-pi, pi]
    return q.reshape(B, K, 8, 7), valid.reshape(B, K, 8)


@njit(cache=True, nogil=True)
def _panda_row(lengths, sign, M, q7, lo, hi, mid, limits, q, valid):
    """One target's 8 branches at one angle ``q7`` of joint 7, into ``q (8, 7)`` and ``valid (8,)``;
    returns whether any is valid. ``M (4, 4)``: :func:`_chain_poses` (frame 7 in joint 1's frame at
    theta1 = 0); ``lengths``: ``(d3, a4, a5, d5, a7)``. Each angle is centred on ``mid`` (a multiple
    of 2 pi away: the representative inside whenever one is) and, with ``limits``, ``valid`` also asks
    it inside ``[lo, hi]``. A branch whose elbow or wrist does not exist (or lies outside the limits)
    keeps joints 1-3 at 0."""
    d3, a4, a5, d5, a7 = lengths[0], lengths[1], lengths[2], lengths[3], lengths[4]
    x7 = _joint_angle(q7 * sign[6], sign[6], mid[6], lo[6], hi[6], limits)[0]
    t7 = q7 * sign[6]
    c7, s7 = math.cos(t7), math.sin(t7)
    # Frame 6's axes (R6 = Rm Rz(-theta7) Rx(-pi/2)) and origin, and the shoulder seen from frame 6
    # (scalars: three small arrays a try were a fifth of a large batch's time).
    x60, x61, x62 = c7 * M[0, 0] - s7 * M[0, 1], c7 * M[1, 0] - s7 * M[1, 1], c7 * M[2, 0] - s7 * M[2, 1]
    y60, y61, y62 = -M[0, 2], -M[1, 2], -M[2, 2]
    z60, z61, z62 = s7 * M[0, 0] + c7 * M[0, 1], s7 * M[1, 0] + c7 * M[1, 1], s7 * M[2, 0] + c7 * M[2, 1]
    p6x, p6y, p6z = M[0, 3] - a7 * x60, M[1, 3] - a7 * x61, M[2, 3] - a7 * x62
    sx = -(x60 * p6x + x61 * p6y + x62 * p6z)
    sy = -(y60 * p6x + y61 * p6y + y62 * p6z)
    sz = -(z60 * p6x + z61 * p6y + z62 * p6z)
    # Elbow: |P6|^2 = a4^2 + a5^2 + d3^2 + d5^2 + A cos4 + Bs sin4.
    A = 2.0 * (a4 * a5 + d3 * d5)
    Bs = 2.0 * (d3 * a5 - a4 * d5)
    rhs = p6x * p6x + p6y * p6y + p6z * p6z - (a4 * a4 + a5 * a5 + d3 * d3 + d5 * d5)
    half, ok4 = _acos_clamped(rhs / math.hypot(A, Bs))
    t4_base = math.atan2(Bs, A)
    h2 = sx * sx + sy * sy
    s_angle = math.atan2(sy, sx)
    found = False
    for e in range(2):
        t4 = t4_base + (1.0 - 2.0 * e) * half
        c4, s4 = math.cos(t4), math.sin(t4)
        w = -a4 * c4 - d3 * s4 - a5
        Y = a4 * s4 - d3 * c4 - d5
        # Wrist: X = w cos5 = +-sqrt(sx^2 + sy^2 - Y^2), sz = w sin5, and Rz(-theta6) turns (X, Y)
        # onto (sx, sy).
        X2 = h2 - Y * Y
        ok = ok4 and X2 >= -1e-12 and abs(w) > _DEGENERATE and h2 > _DEGENERATE * _DEGENERATE
        X = math.sqrt(max(X2, 0.0))
        w_safe = w if ok else 1.0
        h_safe = h2 if ok else 1.0
        t5_plus = math.atan2(sz / w_safe, X / w_safe)  # theta5 for +X; -X gives pi - theta5
        a6 = math.atan2(Y, X)
        t6_plus = a6 - s_angle  # -X: pi - atan2(Y, X) - atan2(sy, sx)
        q4, in4 = _joint_angle(t4, sign[3], mid[3], lo[3], hi[3], limits)
        for wi in range(2):
            Xs = X * (1.0 - 2.0 * wi)
            q5, in5 = _joint_angle(t5_plus * (1.0 - 2.0 * wi) + math.pi * wi, sign[4], mid[4], lo[4], hi[4], limits)
            q6, in6 = _joint_angle(t6_plus + (math.pi - 2 * a6) * wi, sign[5], mid[5], lo[5], hi[5], limits)
            k = 4 * e + 2 * wi
            for s in range(2):
                q[k + s, 0] = q[k + s, 1] = q[k + s, 2] = 0.0
                q[k + s, 3], q[k + s, 4], q[k + s, 5], q[k + s, 6] = q4, q5, q6, x7
                valid[k + s] = False
            if not (ok and in4 and in5 and in6):
                continue  # the shoulder only where the elbow and wrist exist (and are inside the limits)
            c5, s5 = Xs / w_safe, sz / w_safe
            c6 = (Xs * sx + Y * sy) / h_safe
            s6 = (Y * sx - Xs * sy) / h_safe
            # R_03 = R6 C^T, C = Rx(pi/2) Rz4 Rx(-pi/2) Rz5 Rx(pi/2) Rz6 multiplied out by hand; only
            # R_03's third column and its upper-left 2x2 block are needed.
            c5c6, c5s6 = c5 * c6, c5 * s6
            C00, C01, C02 = c4 * c5c6 - s4 * s6, -c4 * c5s6 - s4 * c6, c4 * s5
            C10, C11, C12 = s5 * c6, -s5 * s6, -c5
            C20, C21, C22 = s4 * c5c6 + c4 * s6, c4 * c6 - s4 * c5s6, s4 * s5
            r00 = x60 * C00 + y60 * C01 + z60 * C02
            r01 = x60 * C10 + y60 * C11 + z60 * C12
            r10 = x61 * C00 + y61 * C01 + z61 * C02
            r11 = x61 * C10 + y61 * C11 + z61 * C12
            r02 = x60 * C20 + y60 * C21 + z60 * C22
            r12 = x61 * C20 + y61 * C21 + z61 * C22
            r22 = x62 * C20 + y62 * C21 + z62 * C22
            # ZYZ: theta1 from the third column; theta3 from theta1 +- theta3, which the 2x2 block
            # gives well conditioned ((1 + cos2) cos(theta1 + theta3) = r00 + r11, ...), so that
            # near theta2 = 0 (axes 1 and 3 nearly in line) the pair stays exact although each
            # angle alone is not.
            sb = math.hypot(r02, r12)
            t2 = math.atan2(sb, r22)
            t1 = 0.0 if sb <= _WRIST_SINGULAR else math.atan2(r12, r02)  # singular: only the sum is fixed
            if r22 >= 0.0:
                t3 = math.atan2(r10 - r01, r00 + r11) - t1
            else:
                t3 = t1 - math.atan2(-(r10 + r01), r11 - r00)
            for s in range(2):
                q1, in1 = _joint_angle(t1 + math.pi * s, sign[0], mid[0], lo[0], hi[0], limits)
                q2, in2 = _joint_angle(t2 * (1.0 - 2.0 * s), sign[1], mid[1], lo[1], hi[1], limits)
                q3, in3 = _joint_angle(t3 + math.pi * s, sign[2], mid[2], lo[2], hi[2], limits)
                q[k + s, 0], q[k + s, 1], q[k + s, 2] = q1, q2, q3
                valid[k + s] = in1 and in2 and in3
                found = found or valid[k + s]
    return found


@njit(cache=True, nogil=True)
def _panda_rows(lengths, sign, M, q7, lo, hi, mid, limits, q, valid):
    """:func:`_panda_row` for each row of ``M (N, 4, 4)``, ``q7 (N,)``, into ``q (N, 8, 7)``, ``valid (N, 8)``."""
    for n in range(M.shape[0]):
        _panda_row(lengths, sign, M[n], q7[n], lo, hi, mid, limits, q[n], valid[n])


@njit(cache=True, nogil=True)
def _panda_elbow_reaches(lengths, M):
    """Whether the elbow can reach the wrist of target ``M (4, 4)`` at some angle of joint 7 (limits
    aside): :func:`_panda_row`'s elbow needs ``|rhs| <= hypot(A, Bs)``, and as theta7 turns, the
    wrist ``p - a7 x6`` runs round a circle of radius ``|a7|`` on which ``|p6|^2`` spans ``|p|^2 +
    a7^2 -+ 2 |a7| |(p . M_x, p . M_y)|``. A necessary condition (with a margin), not a sufficient one."""
    d3, a4, a5, d5, a7 = lengths[0], lengths[1], lengths[2], lengths[3], lengths[4]
    px, py, pz = M[0, 3], M[1, 3], M[2, 3]
    dx = px * M[0, 0] + py * M[1, 0] + pz * M[2, 0]
    dy = px * M[0, 1] + py * M[1, 1] + pz * M[2, 1]
    mid = px * px + py * py + pz * pz + a7 * a7 - (a4 * a4 + a5 * a5 + d3 * d3 + d5 * d5)
    amp = 2.0 * abs(a7) * math.hypot(dx, dy)
    bound = math.hypot(2.0 * (a4 * a5 + d3 * d5), 2.0 * (d3 * a5 - a4 * d5)) + 1e-9
    return mid - amp <= bound and mid + amp >= -bound


@njit(cache=True, nogil=True)
def _panda_first_found(lengths, sign, T, base_inv, tool_inv, hint, grid, fine, lo, hi, mid, q, valid, b0, b1):
    """For each target ``T[b]`` of the rows ``[b0, b1)`` (mapped as :func:`_chain_poses` maps it, ``M``
    below) the branches (inside the limits) at the first
    angle of joint 7 that gives one, trying its ``hint[b] (k,)`` angles, then ``grid (K,)``'s, then
    ``fine (L,)``'s (where the elbow can reach the wrist at some angle of joint 7,
    :func:`_panda_elbow_reaches`: a target out of reach would try them all in vain), into ``q (B, 8,
    7)``, ``valid (B, 8)``; a target no try finds keeps its first try's branches, all invalid."""
    q_try, valid_try = np.empty((8, 7)), np.empty(8, dtype=np.bool_)
    M, left = np.empty((4, 4)), np.empty((4, 4))
    n_hint, n_grid = hint.shape[1], grid.shape[0]
    for b in range(b0, b1):
        _chain_pose_into(base_inv, T[b], tool_inv, left, M)
        for t in range(n_hint + n_grid + fine.shape[0]):
            if t == n_hint + n_grid and not _panda_elbow_reaches(lengths, M):
                break
            q7 = hint[b, t] if t < n_hint else grid[t - n_hint] if t < n_hint + n_grid else fine[t - n_hint - n_grid]
            found = _panda_row(lengths, sign, M, q7, lo, hi, mid, True, q_try, valid_try)
            if t == 0 or found:
                q[b], valid[b] = q_try, valid_try
            if found:
                break


def panda_seeds(robot: Robot, geometry: PandaGeometry, T: torch.Tensor | np.ndarray,
                dtype: torch.dtype | None = None, hint: torch.Tensor | np.ndarray | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact seeds for ``T (B, 4, 4)`` (robot's base frame): the 8 branches of :func:`panda_ik` at
    the first angle of joint 7 that gives one inside the limits.

    The angles of joint 7 tried, in turn, target by target (compiled): ``hint``'s, if given
    (``(B, k, 7)`` configurations near each target), then 128 values spread over joint 7's limits
    (van der Corput order: the middle first, then halving the gaps), then, where none of those gives
    one, 1,024 values between them in the same order. On 20,000 random reachable Panda targets 99.98%
    get exact seeds from the 128, after ~3 tries on average (one try finds ~37%); with the 1,024 every
    one of 50,000 (three draws) does (~0.5 ms more for a target that has none; none for one whose
    wrist the elbow cannot reach at any angle of joint 7). A large batch runs in slices on the
    solve's threads (``compiled_seeding.in_slices``).

    Returns:
        seeds: ``(B, 8, 7)`` in ``dtype`` (default the robot's) on the robot's device, angles moved
            into the limits as in :func:`ur_seeds`.
        valid: ``(B, 8)`` bool on the robot's device: the branch exists and lies inside the limits
            (all False for a target where no try found one; its seeds are still finite).
    """
    return _as_seeds(robot, *_panda_first_branches(robot, geometry, _poses64(T), hint), dtype)


def _panda_first_branches(robot: Robot, geometry: PandaGeometry, T: np.ndarray,
                          hint: torch.Tensor | np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`panda_seeds` as float64 host arrays: ``q (B, 8, 7)``, ``valid (B, 8)``."""
    T = np.ascontiguousarray(T, dtype=np.float64)
    B = T.shape[0]
    lo, hi, mid = _limits(robot, 7)
    if hint is None:
        hint7 = np.empty((B, 0))
    else:
        hint64 = hint.detach().cpu().double().numpy() if isinstance(hint, torch.Tensor) else np.asarray(hint)
        hint7 = np.ascontiguousarray(hint64[..., 6].reshape(B, -1), dtype=np.float64)
    q, valid = np.empty((B, 8, 7)), np.empty((B, 8), dtype=bool)
    grid, fine = _panda_grid(robot)
    in_slices(_panda_first_found, B, geometry._lengths, geometry.sign, T, geometry._base_inv, geometry._tool_inv, hint7,
              grid, fine, lo, hi, mid, q, valid)
    return q, valid


def _panda_grid(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """``(128,)`` the angles of joint 7 the Panda closed form tries, and ``(1024,)`` those it tries
    next where none of them gives a branch (built once per robot)."""
    if "_panda_grids" not in robot.__dict__:
        lo, hi, _ = _limits(robot, 7)
        grids = tuple(lo[6] + f * (hi[6] - lo[6]) if np.isfinite(hi[6] - lo[6]) else f * (2 * math.pi) - math.pi
                      for f in (_PANDA_Q7_FRACTIONS, _PANDA_Q7_FINE_FRACTIONS))
        for grid in grids:
            grid.flags.writeable = False
        robot.__dict__["_panda_grids"] = grids
    return robot.__dict__["_panda_grids"]


def closed_form_geometry(robot: Robot) -> URGeometry | PandaGeometry | None:
    """The closed form ``robot`` has (:func:`ur_geometry`, then :func:`panda_geometry`), or None."""
    return ur_geometry(robot) or panda_geometry(robot)


def closed_form_seeds(robot: Robot, geometry: URGeometry | PandaGeometry, T: torch.Tensor | np.ndarray,
                      dtype: torch.dtype | None = None, hint: torch.Tensor | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, 8, dof)`` exact seeds and ``(B, 8)`` where they are valid (inside the limits), from the
    closed form of ``geometry`` (:func:`ur_seeds` or :func:`panda_seeds`; ``hint``: configurations
    near each target ``(B, k, dof)``, which the Panda's free joint 7 starts from)."""
    return _as_seeds(robot, *closed_form_branches(robot, geometry, T, hint), dtype)


def closed_form_branches(robot: Robot, geometry: URGeometry | PandaGeometry, T: torch.Tensor | np.ndarray,
                         hint: torch.Tensor | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`closed_form_seeds` before rounding, as host arrays: ``q (B, 8, dof)`` float64 (centred in
    the limits) and ``valid (B, 8)`` bool (the seeding's bookkeeping works on these)."""
    if isinstance(geometry, URGeometry):
        return _ur_branches(geometry, _poses64(T), robot)
    return _panda_first_branches(robot, geometry, _poses64(T), hint)
