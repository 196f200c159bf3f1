"""One frame's pose seen from another: frame ``A`` expressed in frame ``B``, both end frames of a tree.

The relative placement is ``T = T_B^-1 T_A``: ``R = R_B^T R_A``, ``p = R_B^T (p_A - p_B)``. Its
velocity in ``B``'s axes follows from both frames' LOCAL_WORLD_ALIGNED Jacobians (``d = p_A - p_B``)::

    dR = [w]x R,  w  = R_B^T (J_A,w - J_B,w) dq
    dp = v,       v  = R_B^T (J_A,v - J_B,v + [d]x J_B,w) dq

(``d/dt R_B^T d = R_B^T (d' - w_B x d)``). That is a geometric Jacobian of the relative placement in
``B``'s axes, the convention every frame task's residual takes, so :class:`RelativeTask` hands the
relative state to an ordinary frame task (pose, position, free axis: ``batchik.tasks.frame``), whose
residual, exact Jacobian and errors are then those of the relative pose. The judge takes Pinocchio's
placements of both frames and composes them with ``pinocchio.SE3`` (not the residual's formula).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin
import torch

from ..lie import skew
from .frame import Evaluation, FrameTask

__all__ = ["RelativeTask", "relative_state", "dense_jacobian"]


def dense_jacobian(J, f: int) -> torch.Tensor:
    """Frame ``f``'s Jacobian ``(N, 6, n)`` from ``J`` (``(N, F, 6, n)`` or ``kinematics.FrameJacobians``)."""
    from ..kinematics import FrameJacobians

    if not isinstance(J, FrameJacobians):
        return J[:, f]
    block = J.blocks[f]
    out = block.new_zeros(block.shape[0], 6, J.n)
    J.place(out, slice(None), block, f)
    return out


def relative_state(R_a, p_a, R_b, p_b, J_a=None, J_b=None):
    """``R (N, 3, 3)``, ``p (N, 3)`` of frame A in frame B and, given both Jacobians ``(N, 6, n)``,
    the relative placement's geometric Jacobian ``(N, 6, n)`` in B's axes (see the module
    docstring). Torch or numpy (float64)."""
    if isinstance(R_a, torch.Tensor):
        Rbt = R_b.transpose(-1, -2)
        d = p_a - p_b
        R = Rbt @ R_a
        p = (Rbt @ d[..., None])[..., 0]
        if J_a is None:
            return R, p, None
        Jv = Rbt @ (J_a[:, :3] - J_b[:, :3] + skew(d) @ J_b[:, 3:])
        Jw = Rbt @ (J_a[:, 3:] - J_b[:, 3:])
        return R, p, torch.cat([Jv, Jw], dim=1)
    Rbt = np.swapaxes(R_b, -1, -2)
    d = p_a - p_b
    R = Rbt @ R_a
    p = (Rbt @ d[..., None])[..., 0]
    if J_a is None:
        return R, p, None
    dx = np.zeros((len(d), 3, 3))
    dx[:, 0, 1], dx[:, 0, 2], dx[:, 1, 2] = -d[:, 2], d[:, 1], -d[:, 0]
    dx = dx - np.swapaxes(dx, -1, -2)
    Jv = Rbt @ (J_a[:, :3] - J_b[:, :3] + dx @ J_b[:, 3:])
    Jw = Rbt @ (J_a[:, 3:] - J_b[:, 3:])
    return R, p, np.concatenate([Jv, Jw], axis=1)


@dataclass(frozen=True, eq=False)
class RelativeTask:
    """Frame ``a``'s placement in frame ``b`` (indices into the robot's end frames) against the
    targets of ``inner`` (a pose, position or free-axis frame task whose ``R``, ``p`` are the
    targets of A in B's axes).

    Attributes:
        inner: the frame task judging the relative placement.
        a, b: the frame indices of A and B.
        name: ``"A@B"``, how results list this task.
        pos_scale, rot_scale: the solve's tolerance over this task's own (1: the solve's).
    """

    inner: FrameTask
    a: int
    b: int
    name: str = ""
    pos_scale: float = 1.0
    rot_scale: float = 1.0

    def evaluate(self, R, p, J=None, x=None, robot=None) -> Evaluation:
        """Residual ``(N, m)``, Jacobian ``(N, m, n)`` (with ``J``: ``(N, F, 6, n)`` or compact) and
        errors of the relative placement at the frame states ``R (N, F, 3, 3)``, ``p (N, F, 3)``."""
        Ja = Jb = None
        if J is not None:
            Ja, Jb = dense_jacobian(J, self.a), dense_jacobian(J, self.b)
        Rr, pr, Jr = relative_state(R[:, self.a], p[:, self.a], R[:, self.b], p[:, self.b], Ja, Jb)
        return self.inner.evaluate(Rr, pr, Jr)

    def residual64(self, R, p, J=None, q=None, oracle=None):
        """The float64 mirror of :meth:`evaluate` on Pinocchio's placements and Jacobians."""
        Rr, pr, Jr = relative_state(R[:, self.a], p[:, self.a], R[:, self.b], p[:, self.b],
                                    None if J is None else J[:, self.a], None if J is None else J[:, self.b])
        return self.inner.residual64(Rr, pr, Jr)

    def judge(self, R, p, q=None, oracle=None) -> tuple[np.ndarray, np.ndarray]:
        """``pos_err``, ``rot_err`` ``(N,)`` of the relative placement from Pinocchio's placements
        ``R (N, F, 3, 3)``, ``p (N, F, 3)`` of both frames (composed by ``pinocchio.SE3``)."""
        n = len(p)
        Rr, pr = np.empty((n, 3, 3)), np.empty((n, 3))
        for k in range(n):
            M = pin.SE3(R[k, self.b], p[k, self.b]).actInv(pin.SE3(R[k, self.a], p[k, self.a]))
            Rr[k], pr[k] = M.rotation, M.translation
        return self.inner.judge(Rr, pr)

    @property
    def judges_rotation(self) -> bool:
        return self.inner.judges_rotation

    @property
    def rows(self) -> int:
        return self.inner.rows

    def take(self, index) -> RelativeTask:
        return replace(self, inner=self.inner.take(index))

    def cat(self, other: RelativeTask) -> RelativeTask:
        return replace(self, inner=self.inner.cat(other.inner))

    def to(self, dtype=None, device=None) -> RelativeTask:
        return replace(self, inner=self.inner.to(dtype, device))

    def describe(self) -> dict:
        return {**self.inner.describe(), "kind": f"relative_{self.inner.kind}", "frame": self.name.split("@")[0],
                "relative_to": self.name.split("@")[1]}


def relative_task(robot, spec, rows: int, *, pos_tol: float, rot_tol: float, pos_weight: float = 1.0,
                  rot_weight: float = 1.0, where: str = "extra_tasks") -> RelativeTask:
    """The :class:`RelativeTask` (float64, on the robot's device) of a ``batchik.problem.Relative``
    ``spec`` for ``robot`` (whose end frames hold both of its frames), ``rows`` targets; the
    tolerances and weights are the solve's where ``spec`` gives none."""
    from ..checks import check_poses
    from ..errors import InputError
    from .frame import frame_task

    for name in (spec.frame, spec.relative_to):
        if name not in robot.frames:
            raise InputError(f"{where}: Relative: {name!r} is no end frame of this robot (frames: "
                             f"{list(robot.frames)}); give the task in a task list", argument=where)
    poses = check_poses(f"{where}.targets", spec.targets, dims=("B",), device=robot.device)
    if poses.shape[0] != rows:
        raise InputError(f"{where}: Relative({spec.frame!r}, {spec.relative_to!r}) has {poses.shape[0]} targets, "
                         f"the solve {rows}", argument=where)
    pw = pos_weight if spec.pos_weight is None else spec.pos_weight
    rw = rot_weight if spec.rot_weight is None else spec.rot_weight
    if spec.kind == "position":
        rw = 0.0
    inner = frame_task(poses, free_axis=spec.axis if spec.kind == "free_axis" else None, pos_weight=pw, rot_weight=rw)
    return RelativeTask(inner, robot.frames.index(spec.frame), robot.frames.index(spec.relative_to),
                        f"{spec.frame}@{spec.relative_to}",
                        pos_tol / (spec.pos_tol or pos_tol), rot_tol / (spec.rot_tol or rot_tol))
