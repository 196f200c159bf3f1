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
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .checks import check_number
from .kinematics import check_q, jacobian
from .robots import Robot, require_single_frame

__all__ = ["JacobianDiagnostics", "diagnose", "near_singular", "NEAR_SINGULAR_THRESHOLD"]

NEAR_SINGULAR_THRESHOLD = 1e-2
"""Default threshold on the smallest singular value of the geometric Jacobian below which a
configuration counts as near-singular (mixed unit: a metre per radian or a radian per radian).
The median over uniformly random configurations is ~0.09 for the Panda and ~0.07 for the UR5;
about 7% of the Panda's and 12% of the UR5's random configurations fall below 1e-2."""


@dataclass(frozen=True, eq=False)
class JacobianDiagnostics:
    """Measures of configurations ``q (..., dof)``, all float tensors of the robot's dtype and device.

    Attributes:
        singular_values: ``(..., r)`` of the geometric Jacobian ``(6, dof)``, descending,
            ``r = min(6, dof)``, mixed units (see the module docstring).
        linear_singular_values: ``(..., min(3, dof))`` of the linear block ``J[:3]`` [m/rad].
        angular_singular_values: ``(..., min(3, dof))`` of the angular block ``J[3:]`` [rad/rad].
        manipulability: ``(...)`` Yoshikawa's ``sqrt(det(J J^T))`` for ``dof >= 6`` (the product of
            the singular values; ``sqrt(det(J^T J))`` for an arm of fewer than 6 joints, whose
            ``J J^T`` is always singular).
        condition_number: ``(...)`` ``sigma_max / sigma_min`` (``inf`` at an exact singularity).
        limit_distance: ``(..., dof)`` distance of each joint to its nearer limit [rad or m],
            ``inf`` for continuous joints, negative outside the limits.
        min_limit_distance: ``(...)`` the smallest of ``limit_distance`` over the joints.
        nearest_limit_joint: ``(...)`` int64 index of that joint (in ``robot.joint_names``).
        near_singular: ``(...)`` bool, ``singular_values[..., -1] < threshold``.
        threshold: the threshold ``near_singular`` used.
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


def diagnose(robot: Robot, q: torch.Tensor, threshold: float = NEAR_SINGULAR_THRESHOLD) -> JacobianDiagnostics:
    """Singular values, manipulability, condition number and limit distances at ``q (..., dof)``.

    Computed from batchik's geometric Jacobian in the robot's dtype (checked against Pinocchio's in
    float64 by the tests); see :class:`JacobianDiagnostics` for shapes and units.
    """
    require_single_frame(robot, "diagnose")
    threshold = _check_threshold(threshold)
    q = check_q(robot, q)
    J = jacobian(robot, q)  # (..., 6, dof) LOCAL_WORLD_ALIGNED
    s = singular_values(J)
    manip = s.prod(-1)  # sqrt(det J J^T) for dof >= 6, sqrt(det J^T J) below (J J^T has rank dof)
    smin = s[..., -1]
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
    )


def near_singular(robot: Robot, q: torch.Tensor, threshold: float = NEAR_SINGULAR_THRESHOLD) -> torch.Tensor:
    """``(...)`` bool: the smallest singular value of the geometric Jacobian at ``q (..., dof)`` is
    below ``threshold`` (see :data:`NEAR_SINGULAR_THRESHOLD`)."""
    threshold = _check_threshold(threshold)
    return singular_values(jacobian(robot, check_q(robot, q)))[..., -1] < threshold
