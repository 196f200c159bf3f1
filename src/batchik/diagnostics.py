"""Singularity and joint-limit measures of configurations, batched: singular values of the Jacobian,
manipulability, condition number, distance to the joint limits.

Which Jacobian: the end frame's geometric Jacobian ``(..., 6, dof)``, rows ``[v; w]``. Its singular
values are the same in Pinocchio's ``LOCAL`` and ``LOCAL_WORLD_ALIGNED`` frames (the two differ by a
rotation of each 3-row block, an orthogonal map), so they describe the arm, not the axes it is
written in; they differ from the ``WORLD`` frame's (velocity of the point at the base origin).

Units: the linear rows are in m/rad (m/m for prismatic joints), the angular rows in rad/rad, so the
singular values of the whole Jacobian mix units: they change when lengths are rescaled. The
singular values of the linear block ``J[:3]`` [m/rad] and of the angular block ``J[3:]`` [rad/rad]
are reported apart as well; ``near_singular`` is a threshold on the smallest singular value of the
whole Jacobian (the direction of motion the arm can least produce), documented with its unit.

Several end frames (``load_robot(ee=[...])``, ``robot.frame_dim``): every measure of the Jacobian
gets a frame dimension ``F`` before its own, in ``robot.frames`` order: frame ``f``'s Jacobian
``(6, dof)`` (``robot.jacobian``'s ``[..., f, :, :]``) has non-zero columns only for the
``frame_dof[f]`` variables on its path from the base, so of its ``min(6, dof)`` singular values
those past ``min(6, frame_dof[f])`` are 0 by construction; its smallest singular value,
manipulability, condition number and ``near_singular`` are those of its own ``min(6,
frame_dof[f])`` (a gripper at the end of a 4-joint finger is not singular for lacking 6 joints).
The frames' Jacobians stacked ``(6F, dof)`` (every frame moved at once: a shared trunk couples
them) have their own singular values, ``stacked_singular_values``. A floating base is held: the
columns are the joints' (as ``robot.jacobian``), whose singular values do not depend on the
base's pose, so none is asked for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from numba import njit

from .checks import check_number
from .kinematics import check_q, jacobian
from .host import from_host
from .robots import Robot

__all__ = ["JacobianDiagnostics", "diagnose", "near_singular", "NEAR_SINGULAR_THRESHOLD"]

NEAR_SINGULAR_THRESHOLD = 1e-2
"""Default threshold on the smallest singular value of the geometric Jacobian below which a
configuration counts as near-singular (mixed unit: a metre per radian or a radian per radian).
The median over uniformly random configurations is ~0.09 for the Panda and ~0.07 for the UR5;
about 7% of the Panda's and 12% of the UR5's random configurations fall below 1e-2."""


@dataclass(frozen=True, eq=False)
class JacobianDiagnostics:
    """Measures of configurations ``q (..., dof)``, all float tensors of the robot's dtype and device.

    For a robot of several end frames the Jacobian's measures have a frame dimension ``F``
    (``robot.frames`` order) before their own, written ``[F]`` below (see the module docstring).

    Attributes:
        singular_values: ``(..., [F,] r)`` of the geometric Jacobian ``(6, dof)``, descending,
            ``r = min(6, dof)``, mixed units (see the module docstring); a frame's values past
            ``min(6, frame_dof[f])`` are 0 (its path has fewer joints).
        linear_singular_values: ``(..., [F,] min(3, dof))`` of the linear block ``J[:3]`` [m/rad].
        angular_singular_values: ``(..., [F,] min(3, dof))`` of the angular block ``J[3:]`` [rad/rad].
        manipulability: ``(..., [F])`` Yoshikawa's ``sqrt(det(J J^T))`` for ``dof >= 6`` (the
            product of the singular values; ``sqrt(det(J^T J))`` for an arm of fewer than 6 joints,
            whose ``J J^T`` is always singular); per frame, of its own ``min(6, frame_dof[f])``.
        condition_number: ``(..., [F])`` ``sigma_max / sigma_min`` (``inf`` at an exact
            singularity), ``sigma_min`` a frame's own smallest.
        limit_distance: ``(..., dof)`` distance of each joint to its nearer limit [rad or m],
            ``inf`` for continuous joints, negative outside the limits.
        min_limit_distance: ``(...)`` the smallest of ``limit_distance`` over the joints.
        nearest_limit_joint: ``(...)`` int64 index of that joint (in ``robot.joint_names``).
        near_singular: ``(..., [F])`` bool, ``sigma_min < threshold`` (per frame: its own).
        threshold: the threshold ``near_singular`` used.
        frames: ``(F,)`` the end frames of a robot of several, else ``()``.
        frame_dof: ``(F,)`` how many variables move each frame (those on its path from the base;
            a floating base's coordinates not counted), else ``()``.
        stacked_singular_values: ``(..., min(6F, dof))`` of the frames' Jacobians stacked
            ``(6F, dof)``, descending, for a robot of several frames; else ``None``.
    """

    singular_values: torch.Tensor
    linear_singular_values: torch.Tensor
    angular_singular_values: torch.Tensor
    manipulability: torch.Tensor
    condition_number: torch.Tensor
    limit_distance: torch.Tensor
    min_limit_distance: torch.Tensor
    nearest_limit_joint: torch.Tensor
    near_singular: torch.Tensor
    threshold: float
    frames: tuple[str, ...] = ()
    frame_dof: tuple[int, ...] = ()
    stacked_singular_values: torch.Tensor | None = None

    @property
    def sigma_min(self) -> torch.Tensor:
        """``(..., [F])`` the smallest singular value ``near_singular`` compares (per frame: of its own
        ``min(6, frame_dof[f])``)."""
        return _own_smallest(self.singular_values, self.frame_dof, 6)

    @property
    def linear_sigma_min(self) -> torch.Tensor:
        """``(..., [F])`` the smallest of ``linear_singular_values`` (a frame's own ``min(3, frame_dof[f])``)."""
        return _own_smallest(self.linear_singular_values, self.frame_dof, 3)

    @property
    def angular_sigma_min(self) -> torch.Tensor:
        """``(..., [F])`` the smallest of ``angular_singular_values`` (likewise)."""
        return _own_smallest(self.angular_singular_values, self.frame_dof, 3)


def _own_rank(s: torch.Tensor, frame_dof: tuple[int, ...], rows: int) -> torch.Tensor:
    """``(F,)`` long: how many of each frame's singular values ``s (..., F, r)`` are its own
    (``min(rows, frame_dof[f], r)``, at least 1)."""
    k = torch.tensor(frame_dof, device=s.device).clamp(max=min(rows, s.shape[-1]))
    return k.clamp_min(1)


def _own_smallest(s: torch.Tensor, frame_dof: tuple[int, ...], rows: int) -> torch.Tensor:
    if not frame_dof:
        return s[..., -1]
    k = _own_rank(s, frame_dof, rows)
    return s.gather(-1, (k - 1).expand(*s.shape[:-1])[..., None])[..., 0]


def _check_threshold(threshold: float) -> float:
    threshold = check_number("threshold", threshold, low=0, finite=False)
    return float(threshold)


def singular_values(J: torch.Tensor) -> torch.Tensor:
    """Singular values ``(..., min(m, n))``, descending, of matrices ``J (..., m, n)``."""
    return torch.linalg.svdvals(J)


def limit_distance(robot: Robot, q: torch.Tensor) -> torch.Tensor:
    """``(..., dof)`` distance of each joint of ``q (..., dof)`` to its nearer limit [rad or m];
    ``inf`` for continuous joints, negative outside the limits."""
    q = check_q(robot, q)
    return torch.minimum(q - robot.lower, robot.upper - q)


def _frame_dof(robot: Robot) -> tuple[int, ...]:
    """``(F,)`` the variables on each end frame's path (a floating base's coordinates not counted);
    ``()`` for a robot without a frame dimension."""
    if not robot.frame_dim:
        return ()
    nb = 6 if robot.base_coordinates else 0
    return tuple(len(variables) - nb for _, variables, _ in robot.frame_columns)


def diagnose(robot: Robot, q: torch.Tensor, threshold: float = NEAR_SINGULAR_THRESHOLD) -> JacobianDiagnostics:
    """Singular values, manipulability, condition number and limit distances at ``q (..., dof)``.

    Computed from batchik's geometric Jacobian in the robot's dtype (checked against Pinocchio's in
    float64 by the tests); see :class:`JacobianDiagnostics` for shapes and units. For a robot of
    several end frames the Jacobian's measures are per frame ``(..., F, ...)``, plus the stacked
    Jacobian's singular values; a floating base is held (the joints' columns).
    """
    threshold = _check_threshold(threshold)
    q = check_q(robot, q)
    J = jacobian(robot, q)  # (..., [F,] 6, dof) LOCAL_WORLD_ALIGNED, a floating base held
    frame_dof = _frame_dof(robot)
    s = singular_values(J)
    if frame_dof:  # each frame's own singular values: the first min(6, frame_dof[f])
        own = torch.arange(s.shape[-1], device=s.device) < _own_rank(s, frame_dof, 6)[:, None]  # (F, r)
        manip = torch.where(own, s, torch.ones_like(s)).prod(-1)
    else:
        manip = s.prod(-1)  # sqrt(det J J^T) for dof >= 6, sqrt(det J^T J) below (J J^T has rank dof)
    smin = _own_smallest(s, frame_dof, 6)
    cond = torch.where(smin > 0, s[..., 0] / smin.clamp_min(torch.finfo(s.dtype).tiny), torch.full_like(smin, torch.inf))
    dist = limit_distance(robot, q)
    min_dist, nearest = dist.min(-1)
    return JacobianDiagnostics(
        singular_values=s,
        linear_singular_values=singular_values(J[..., :3, :]),
        angular_singular_values=singular_values(J[..., 3:, :]),
        manipulability=manip,
        condition_number=cond,
        limit_distance=dist,
        min_limit_distance=min_dist,
        nearest_limit_joint=nearest,
        near_singular=smin < threshold,
        threshold=threshold,
        frames=robot.frames if frame_dof else (),
        frame_dof=frame_dof,
        stacked_singular_values=singular_values(J.flatten(-3, -2)) if frame_dof else None,
    )


@njit(cache=True, nogil=True)
def _singular_values64(J):
    """``(N, min(m, n))`` singular values, descending, of ``J (N, m, n)`` float64: the square roots
    of the eigenvalues of the smaller Gram matrix ``J J^T`` or ``J^T J`` (LAPACK's ``syevd``,
    compiled: a quarter of an SVD's cost for a 6 x n Jacobian, without numpy's per-call checks;
    accurate to ``~1e-8 s_max``, far below the thresholds they are compared with)."""
    m, n = J.shape[1], J.shape[2]
    out = np.empty((J.shape[0], min(m, n)))
    for b in range(J.shape[0]):
        G = J[b] @ J[b].T if m <= n else J[b].T @ J[b]
        w = np.linalg.eigvalsh(G)  # ascending
        for k in range(out.shape[1]):
            out[b, k] = math.sqrt(max(w[w.shape[0] - 1 - k], 0.0))
    return out


@njit(cache=True, nogil=True)
def _smallest_below(J, threshold):
    """``(N,)`` bool: the smallest singular value of each ``J (N, m, n)`` float64 is below
    ``threshold``: ``s_min^2``, the smallest eigenvalue of the smaller Gram matrix ``G``, is below
    ``threshold^2`` exactly when ``G - threshold^2 I`` has no Cholesky factor (a pivot turns
    negative). No eigenvalue is computed: the Gram matrix and its factor written out cost a 6 x 6
    Jacobian's flag a third of :func:`_singular_values64`'s LAPACK call (0.7 against 2.5 us)."""
    m, n = J.shape[1], J.shape[2]
    k = min(m, n)
    out = np.empty(J.shape[0], dtype=np.bool_)
    A = np.empty((k, k))
    t2 = threshold * threshold
    for b in range(J.shape[0]):
        for i in range(k):  # G - t^2 I, written out (BLAS's call costs more than a 6 x 6 product)
            for j in range(i + 1):
                v = 0.0
                if m <= n:
                    for c in range(n):
                        v += J[b, i, c] * J[b, j, c]
                else:
                    for c in range(m):
                        v += J[b, c, i] * J[b, c, j]
                A[i, j] = v - t2 if i == j else v
        below = False
        for j in range(k):  # in-place Cholesky, lower triangle
            pivot = A[j, j]
            for c in range(j):
                pivot -= A[j, c] * A[j, c]
            if pivot < 0.0:
                below = True
                break
            d = math.sqrt(pivot)
            for i in range(j + 1, k):
                v = A[i, j]
                for c in range(j):
                    v -= A[i, c] * A[j, c]
                A[i, j] = v / d
            A[j, j] = d
        out[b] = below
    return out


def near_singular(robot: Robot, q: torch.Tensor, threshold: float = NEAR_SINGULAR_THRESHOLD,
                  J: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
    """``(..., [F])`` bool: the smallest singular value of the geometric Jacobian at ``q (..., dof)`` is
    below ``threshold`` (see :data:`NEAR_SINGULAR_THRESHOLD`); per end frame for a robot of several
    (each frame's own, see :func:`diagnose`). ``J``: that Jacobian ``(..., [F,] 6, dof)`` where the
    caller has it (Pinocchio's, in any frame's axes: rotating them leaves the singular values; a
    numpy array or a CPU tensor: its singular values on the host, :func:`_singular_values64`);
    the result is on ``q``'s device."""
    if threshold is not NEAR_SINGULAR_THRESHOLD:  # (the default needs no check: a one-target solve asks it)
        threshold = _check_threshold(threshold)
    frame_dof = _frame_dof(robot)
    if isinstance(J, np.ndarray) or (J is not None and J.device.type == "cpu" and not J.requires_grad):
        J = np.asarray(J, dtype=np.float64)
        rows = np.ascontiguousarray(J.reshape(-1, *J.shape[-2:]))
        if not frame_dof:  # (one frame: its smallest, on the host)
            return from_host(_smallest_below(rows, float(threshold)).reshape(J.shape[:-2]), q.device)
        s = torch.from_numpy(_singular_values64(rows).reshape(*J.shape[:-2], min(J.shape[-2:])))
    else:
        s = singular_values(jacobian(robot, check_q(robot, q)) if J is None else J)
    return (_own_smallest(s, frame_dof, 6) < threshold).to(q.device)
