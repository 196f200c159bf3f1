"""Pinocchio, in float64, as the ground truth: FK, Jacobians, final refinement and judging.

The oracle builds a Pinocchio model of the robot's whole URDF and holds every joint that is not
on the robot's base-to-end chain at its neutral value; the chain's joints are found by name and
read and written through index maps (``buildReducedModel`` is not used: it fails on URDFs where
a link and a joint share a name, as in the SO-ARM100). Continuous joints, which Pinocchio stores as ``(cos, sin)``
(``nq = 2``, ``nv = 1``), are converted here: callers only ever see one angle per joint.

Poses are expressed in the robot's base link: ``baseMf = oMbase^-1 oMf``, where ``oMbase`` is
constant because no joint above the base is a variable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .errors import InputError, RobotError
from .robots import Robot

__all__ = ["Oracle", "Judgement"]


@dataclass(frozen=True)
class Judgement:
    """Pinocchio float64 verdict on ``B`` configurations against ``B`` targets.

    Attributes:
        pos_err: ``(B,)`` ``|p - p_target|`` [m].
        rot_err: ``(B,)`` ``|log3(R_target^T R)|`` [rad].
        within_limits: ``(B,)`` every joint inside ``[lower, upper]``.
        success: ``(B,)`` ``pos_err <= pos_tol`` and ``rot_err <= rot_tol`` (ignored when
            ``rot_tol`` is ``None``: position-only) and within limits.
    """

    pos_err: np.ndarray
    rot_err: np.ndarray
    within_limits: np.ndarray
    success: np.ndarray


class Oracle:
    """Pinocchio float64 model of the robot's URDF, with the robot's chain as the only variables.

    Args:
        robot: the robot; its URDF text, base, end frame and joint names are used.
    """

    def __init__(self, robot: Robot):
        self.robot = robot
        # The full model with joints off the chain held at neutral: the same kinematics as a
        # reduced model, without buildReducedModel's trouble with links named like joints.
        self.model = pin.buildModelFromXML(robot.urdf_xml)
        self.data = self.model.createData()
        idx_q, idx_v, unbounded = [], [], []
        for name in robot.joint_names:
            if not self.model.existJointName(name):
                raise RobotError(f"robot: Pinocchio's model of {robot.name} lacks the joint {name!r}")
            joint = self.model.joints[self.model.getJointId(name)]
            if joint.nv != 1 or joint.nq not in (1, 2):
                raise RobotError(f"robot: joint {name!r} has nq={joint.nq}, nv={joint.nv} in Pinocchio")
            idx_q.append(joint.idx_q)
            idx_v.append(joint.idx_v)
            unbounded.append(joint.nq == 2)
        self._idx_q = np.array(idx_q)
        self._idx_v = np.array(idx_v)
        self._unbounded = np.array(unbounded, dtype=bool)
        self._plain = ~self._unbounded
        self._iq_plain = self._idx_q[self._plain]
        self._iq_cos = self._idx_q[self._unbounded]
        self._n_unbounded = int(self._unbounded.sum())
        for link in (robot.base, robot.ee):
            if not self.model.existFrame(link, pin.BODY):
                raise RobotError(f"robot: Pinocchio's model of {robot.name} has no link frame {link!r}")
        self.ee_id = self.model.getFrameId(robot.ee, pin.BODY)
        self.base_id = self.model.getFrameId(robot.base, pin.BODY)
        self._q_ref = pin.neutral(self.model)
        pin.forwardKinematics(self.model, self.data, self._q_ref)
        pin.updateFramePlacements(self.model, self.data)
        self.oMbase = self.data.oMf[self.base_id].copy()
        self.lower = np.array(robot.lower64)
        self.upper = np.array(robot.upper64)
        self._Rbase_t = self.oMbase.rotation.T.copy()

    # ----- configuration conversion -------------------------------------------------------
    def to_pinocchio(self, q: np.ndarray) -> np.ndarray:
        """``(dof,)`` one angle per joint -> Pinocchio's ``(nq,)`` (``cos, sin`` for continuous)."""
        out = self._q_ref.copy()
        out[self._iq_plain] = q[self._plain]
        if self._n_unbounded:
            qc = q[self._unbounded]
            out[self._iq_cos] = np.cos(qc)
            out[self._iq_cos + 1] = np.sin(qc)
        return out

    def from_pinocchio(self, qp: np.ndarray) -> np.ndarray:
        """Pinocchio's ``(nq,)`` -> ``(dof,)`` one angle per joint."""
        return np.array(
            [math.atan2(qp[iq + 1], qp[iq]) if unb else qp[iq] for iq, unb in zip(self._idx_q, self._unbounded)]
        )

    # ----- kinematics -----------------------------------------------------------------------
    def _placement(self, q: np.ndarray) -> pin.SE3:
        pin.forwardKinematics(self.model, self.data, self.to_pinocchio(q))
        return self.oMbase.actInv(pin.updateFramePlacement(self.model, self.data, self.ee_id))

    def fk(self, q: np.ndarray) -> np.ndarray:
        """End-frame poses ``(..., 4, 4)`` in the base frame for ``q (..., dof)``, float64."""
        q = np.asarray(q, dtype=np.float64)
        flat = q.reshape(-1, self.robot.dof)
        out = np.stack([self._placement(x).homogeneous for x in flat]) if len(flat) else np.zeros((0, 4, 4))
        return out.reshape(*q.shape[:-1], 4, 4)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Jacobians ``(..., 6, dof)`` in LOCAL_WORLD_ALIGNED with base-frame axes, float64."""
        q = np.asarray(q, dtype=np.float64)
        flat = q.reshape(-1, self.robot.dof)
        rows = []
        for x in flat:
            J = pin.computeFrameJacobian(
                self.model, self.data, self.to_pinocchio(x), self.ee_id, pin.LOCAL_WORLD_ALIGNED
            )
            J = J[:, self._idx_v]
            rows.append(np.vstack([self._Rbase_t @ J[:3], self._Rbase_t @ J[3:]]))
        out = np.stack(rows) if rows else np.zeros((0, 6, self.robot.dof))
        return out.reshape(*q.shape[:-1], 6, self.robot.dof)

    # ----- refinement and judging -------------------------------------------------------------
    def refine(
        self,
        q: np.ndarray,
        targets: np.ndarray,
        *,
        pos_weight: float = 1.0,
        rot_weight: float = 1.0,
        max_iters: int = 8,
        tol: float = 1e-10,
        damping: float = 1e-12,
    ) -> np.ndarray:
        """Polish ``q (B, dof)`` towards ``targets (B, 4, 4)`` with float64 damped Gauss-Newton.

        The residual is ``W log6(baseMdes^-1 baseMf)`` with Jacobian ``W Jlog6 . J_local``,
        ``W = diag(pos_weight I3, rot_weight I3)`` as in the batched solver (position only,
        ``rot_weight == 0``: the base-frame position error with the position rows of the Jacobian).
        Every iterate is clamped into the joint limits and a step is kept only if it lowers the
        error, so the result is never worse than ``q``. Returns the refined ``(B, dof)``.
        """
        q = np.array(q, dtype=np.float64, copy=True).reshape(-1, self.robot.dof)
        targets = np.asarray(targets, dtype=np.float64).reshape(-1, 4, 4)
        if len(q) != len(targets):
            raise InputError(f"q: {len(q)} configurations for {len(targets)} targets")
        w = np.array([pos_weight] * 3 + [rot_weight] * 3)  # the batched solver's weights
        des = [pin.SE3(t) for t in targets]
        n, dof = q.shape
        err = np.empty((n, 6))
        J = np.empty((n, 6, dof))
        # Pinocchio evaluates target by target; the linear algebra runs on all of them at once.
        active = np.arange(n)
        for b in active:
            err[b], J[b] = self._residual(q[b], des[b], w, jac=True)
        cost = (err * err).sum(-1)
        for _ in range(max_iters):
            active = active[cost[active] > tol * tol]
            if len(active) == 0:
                break
            dq = self._bounded_steps(q[active], J[active], err[active], damping)
            moved = np.zeros(len(active), dtype=bool)
            for _ in range(4):  # backtracking: Newton steps near a solution are accepted at once
                todo = np.nonzero(~moved)[0]
                if len(todo) == 0:
                    break
                for k in todo:
                    b = active[k]
                    q_new = np.clip(q[b] + dq[k], self.lower, self.upper)
                    e_new = self._residual(q_new, des[b], w, jac=False)
                    c_new = e_new @ e_new
                    if c_new < cost[b]:
                        q[b], err[b], cost[b], moved[k] = q_new, e_new, c_new, True
                dq[~moved] *= 0.5
            active = active[moved]  # a target no step improves is as good as it gets
            for b in active[cost[active] > tol * tol]:
                _, J[b] = self._residual(q[b], des[b], w, jac=True)
        return q

    def _bounded_steps(self, q: np.ndarray, J: np.ndarray, err: np.ndarray, damping: float) -> np.ndarray:
        """Gauss-Newton steps ``(n, dof)``, holding the joints that sit on a limit and would leave it."""
        dof = q.shape[-1]
        with np.errstate(over="ignore", invalid="ignore"):  # a target ~1e300 m away overflows J^T J
            return self._bounded_steps_of(q, J, err, damping, dof)

    def _bounded_steps_of(self, q, J, err, damping, dof):
        ok = np.isfinite(J).all(axis=(1, 2)) & np.isfinite(err).all(axis=1)  # overflowed rows: no step
        J, err = np.where(ok[:, None, None], J, 0.0), np.where(ok[:, None], err, 0.0)
        free = np.ones_like(q, dtype=bool)
        for _ in range(dof + 1):
            Jf = J * free[:, None, :]  # a held joint's column is zero, so its step is zero
            A = Jf.transpose(0, 2, 1) @ Jf
            # Damping relative to |J^T J| (a target 1e4 m away makes J^T J ~1e8: an absolute 1e-12
            # is lost in its rounding and the rank-deficient system is singular).
            scale = np.maximum(1.0, np.abs(A).max(axis=(1, 2)))
            A = A + (damping * scale)[:, None, None] * np.eye(dof)
            b = Jf.transpose(0, 2, 1) @ err[..., None]
            try:
                dq = -np.linalg.solve(A, b)[..., 0]
            except np.linalg.LinAlgError:  # exactly singular despite the damping: least squares
                dq = -(np.linalg.pinv(A) @ b)[..., 0]
            leaving = free & (((q <= self.lower) & (dq < 0)) | ((q >= self.upper) & (dq > 0)))
            if not leaving.any():
                break
            free &= ~leaving
        return dq

    def _residual(self, q: np.ndarray, des: pin.SE3, w: np.ndarray, jac: bool):
        qp = self.to_pinocchio(q)
        if jac:
            pin.computeJointJacobians(self.model, self.data, qp)
        else:
            pin.forwardKinematics(self.model, self.data, qp)
        f = self.oMbase.actInv(pin.updateFramePlacement(self.model, self.data, self.ee_id))
        if w[3] == 0.0:  # position only: base-frame position error
            err = np.concatenate([f.translation - des.translation, np.zeros(3)])
            if not jac:
                return err
            J = pin.getFrameJacobian(self.model, self.data, self.ee_id, pin.LOCAL_WORLD_ALIGNED)[:, self._idx_v]
            Jp = np.vstack([self._Rbase_t @ J[:3], np.zeros((3, J.shape[1]))])
            return err, Jp
        dMf = des.actInv(f)
        err = pin.log6(dMf).vector * w
        if not jac:
            return err
        J = pin.getFrameJacobian(self.model, self.data, self.ee_id, pin.LOCAL)[:, self._idx_v]
        return err, (pin.Jlog6(dMf) @ J) * w[:, None]

    def judge(
        self,
        q: np.ndarray,
        targets: np.ndarray,
        pos_tol: float,
        rot_tol: float | None,
    ) -> Judgement:
        """Pinocchio float64 errors and success of ``q (B, dof)`` against ``targets (B, 4, 4)``.

        ``rot_tol=None`` judges position only. Limits are checked exactly (no tolerance).
        """
        q = np.asarray(q, dtype=np.float64).reshape(-1, self.robot.dof)
        targets = np.asarray(targets, dtype=np.float64).reshape(-1, 4, 4)
        n = len(q)
        pos_err = np.empty(n)
        rot_err = np.empty(n)
        for b in range(n):
            f = self._placement(q[b])
            pos_err[b] = np.linalg.norm(f.translation - targets[b, :3, 3])
            rot_err[b] = np.linalg.norm(pin.log3(targets[b, :3, :3].T @ f.rotation))
        within = np.all((q >= self.lower) & (q <= self.upper), axis=-1)
        ok = (pos_err <= pos_tol) & within & np.isfinite(pos_err)
        if rot_tol is not None:
            ok &= rot_err <= rot_tol
        return Judgement(pos_err=pos_err, rot_err=rot_err, within_limits=within, success=ok)
