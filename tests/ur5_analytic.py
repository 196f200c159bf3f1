"""Closed-form inverse kinematics of the UR5 (Hawkins, "Analytic inverse kinematics for the Universal
Robots UR-5/UR-10 arms", 2013), for example-robot-data's ``ur5_robot.urdf`` between its root link and
``tool0``: the reference that counts a target's real IK branches in the dataset tests.

The URDF and the standard DH model differ by a constant rotation of pi about z at the base
(``base_link -> base`` in the URDF) and by nothing at the tool: ``T_urdf(q) = Rz(pi) T_dh(q)``
(checked against Pinocchio in ``test_dataset_solutions.py``).
"""

from __future__ import annotations

import math

import numpy as np

D1, A2, A3, D4, D5, D6 = 0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823
_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
_A = (0.0, A2, A3, 0.0, 0.0, 0.0)
_D = (D1, 0.0, 0.0, D4, D5, D6)
_BASE = np.diag([-1.0, -1.0, 1.0, 1.0])  # Rz(pi): URDF root -> DH base


def _dh(i: int, theta: float) -> np.ndarray:
    """Standard DH transform of joint ``i`` (0-based) at angle ``theta``."""
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(_ALPHA[i]), math.sin(_ALPHA[i])
    return np.array(
        [
            [ct, -st * ca, st * sa, _A[i] * ct],
            [st, ct * ca, -ct * sa, _A[i] * st],
            [0.0, sa, ca, _D[i]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def fk(q: np.ndarray) -> np.ndarray:
    """``(4, 4)`` pose of ``tool0`` in the URDF's root frame for ``q (6,)`` [rad]."""
    T = _BASE.copy()
    for i, theta in enumerate(q):
        T = T @ _dh(i, float(theta))
    return T


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def ik(T_urdf: np.ndarray) -> list[np.ndarray]:
    """Every real IK branch (up to 8) of a ``(4, 4)`` tool0 pose, angles in ``(-pi, pi]``.

    Branches: shoulder left/right (theta1), wrist up/down (theta5), elbow up/down (theta3).
    A branch whose ``acos`` argument leaves ``[-1, 1]`` does not exist; near ``sin(theta5) = 0``
    (wrist singularity) theta6 is arbitrary and the caller should not use the target.
    """
    T = np.linalg.inv(_BASE) @ T_urdf  # DH base -> tool
    p06 = T[:3, 3]
    p05 = (T @ np.array([0.0, 0.0, -D6, 1.0]))[:3]
    r = math.hypot(p05[0], p05[1])
    if r < abs(D4):
        return []
    out = []
    for s1 in (1.0, -1.0):
        t1 = math.atan2(p05[1], p05[0]) + s1 * math.acos(D4 / r) + math.pi / 2
        c1, sn1 = math.cos(t1), math.sin(t1)
        arg5 = (p06[0] * sn1 - p06[1] * c1 - D4) / D6
        if abs(arg5) > 1:
            continue
        for s5 in (1.0, -1.0):
            t5 = s5 * math.acos(arg5)
            sn5 = math.sin(t5)
            if abs(sn5) < 1e-9:
                continue
            T60 = np.linalg.inv(T)
            t6 = math.atan2((-T60[1, 0] * sn1 + T60[1, 1] * c1) / sn5, (T60[0, 0] * sn1 - T60[0, 1] * c1) / sn5)
            T14 = np.linalg.inv(_dh(0, t1)) @ T @ np.linalg.inv(_dh(5, t6)) @ np.linalg.inv(_dh(4, t5))
            p14 = T14[:3, 3]
            r14 = math.hypot(p14[0], p14[1])  # joints 2-4 are parallel: a planar 2-link arm in x1-y1
            arg3 = (r14 * r14 - A2 * A2 - A3 * A3) / (2 * A2 * A3)
            if abs(arg3) > 1:
                continue
            for s3 in (1.0, -1.0):
                t3 = s3 * math.acos(arg3)
                t2 = math.atan2(p14[1], p14[0]) - math.atan2(A3 * math.sin(t3), A2 + A3 * math.cos(t3))
                T34 = np.linalg.inv(_dh(1, t2) @ _dh(2, t3)) @ T14
                t4 = math.atan2(T34[1, 0], T34[0, 0])
                out.append(np.array([_wrap(t) for t in (t1, t2, t3, t4, t5, t6)]))
    return out
