"""Frame tasks: what it means for an end frame to reach its target, each kind defined once.

A frame task holds ``N`` targets (``R (N, 3, 3)``, ``p (N, 3)``, in the robot's base frame [m]) and
the kind's own parameters, and gives, for end-frame states ``R_f (N, 3, 3)``, ``p_f (N, 3)`` with
their geometric Jacobians ``J (N, 6, dof)`` (LOCAL_WORLD_ALIGNED: rows 0-2 the linear velocity of
the frame origin, rows 3-5 the angular velocity, base-frame axes):

* :meth:`FrameTask.evaluate`: the weighted residual ``e (N, m)``, its exact Jacobian ``de/dq (N, m,
  dof)`` and the errors ``pos_err``, ``rot_err`` (N,) that ``success`` is judged on. Plain torch:
  the batched LM and the velocity step use the Jacobian, the autograd solver differentiates the
  residual, the implicit gradients differentiate it with respect to the targets, and the Pinocchio
  polish runs it in float64 on Pinocchio's kinematics (one definition for all of them).
* :meth:`FrameTask.judge`: the same errors in float64 numpy from Pinocchio's placements,
  written independently of the residual (the oracle's verdict must not share the solver's maths).

The kinds (the README's "Target kinds" and "Conventions" state them), with ``dp = R_t^T (p - p_t)`` and ``w = log3(R_t^T R)``:

========== ================================================= ==========================================
kind       residual ``e``                                    errors judged
========== ================================================= ==========================================
pose       ``W log6(T_t^-1 T)`` (6)                          ``|p - p_t|``, ``|w|``
position   ``w_p (p - p_t)`` (3, base axes)                  ``|p - p_t|`` (``rot_err`` reported only)
free axis  ``[w_p (p - p_t); w_r angle v / |v|]`` (5),        ``|p - p_t|``, angle between the frame's
           ``v`` the frame's axis off the target's           axis ``a`` and the target's
bounds     ``[w_p (dp - clamp(dp, lo, hi));                   largest excess of ``dp`` outside
           w_r (w - clamp(w, rlo, rhi))]`` (6, zero inside)   ``[lo, hi]``, of ``w`` outside ``[rlo, rhi]``
========== ================================================= ==========================================

The free-axis residual's rotation part has norm ``angle``: zero only when the axes agree, largest
when they are opposite (a residual like ``e_a x u``, of norm ``sin angle``, would also vanish there).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields, replace
from typing import ClassVar, NamedTuple

import numpy as np
import pinocchio as pin
import torch
from numba import njit

from ..checks import show_value
from ..errors import InputError, InputTypeError
from ..kinematics import fk, fk_and_jacobian, frame_states
from ..lie import rotation_angle, se3_log_blocks, skew, so3_jlog, so3_log
from ..host import host64

__all__ = [
    "Evaluation",
    "FrameTask",
    "PoseTask",
    "PositionTask",
    "FreeAxisTask",
    "BoundsTask",
    "frame_task",
    "evaluate_frame_task",
    "kind_arguments",
    "tolerance_score",
    "AXES",
]

AXES = {"x": 0, "y": 1, "z": 2}


class Evaluation(NamedTuple):
    """A frame task at ``N`` end-frame states: residual ``(N, m)``, its Jacobian ``(N, m, dof)`` (None
    when not asked), ``pos_err (N,)`` [m] and ``rot_err (N,)`` [rad] as the kind defines them."""

    residual: torch.Tensor
    jacobian: torch.Tensor | None
    pos_err: torch.Tensor
    rot_err: torch.Tensor


def tolerance_score(pos_err, rot_err, pos_tol: float, rot_tol: float | None):
    """How far errors are from success: ``max(pos_err / pos_tol, rot_err / rot_tol)`` (the position
    term alone when ``rot_tol`` is None); <= 1 means within tolerance. Torch tensors or numpy arrays."""
    s = pos_err / pos_tol
    if rot_tol is None:
        return s
    r = rot_err / rot_tol
    return torch.maximum(s, r) if isinstance(s, torch.Tensor) else np.maximum(s, r)


@dataclass(frozen=True, eq=False)
class FrameTask:
    """Base of the frame tasks: ``N`` targets of one end frame and the weights of the residual.

    Attributes:
        R: ``(N, 3, 3)`` target rotations in the base frame.
        p: ``(N, 3)`` target positions in the base frame [m].
        pos_weight: weight of the translational residual rows [1/m].
        rot_weight: weight of the rotational rows [1/rad]; 0 leaves orientation out of the task
            (and out of ``success``).
    """

    R: torch.Tensor
    p: torch.Tensor
    pos_weight: float = 1.0
    rot_weight: float = 1.0

    kind: ClassVar[str] = ""
    _row_fields: ClassVar[tuple[str, ...]] = ("R", "p")

    # ----- what the solvers use --------------------------------------------------------------
    def evaluate(self, R: torch.Tensor, p: torch.Tensor, J: torch.Tensor | None = None) -> Evaluation:
        """Residual, Jacobian (if ``J`` is given) and errors at the end-frame states ``R``, ``p``."""
        raise NotImplementedError

    def judge(self, R: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``pos_err (N,)``, ``rot_err (N,)`` in float64 numpy of the end-frame placements
        ``R (N, 3, 3)``, ``p (N, 3)`` (Pinocchio's), independent of :meth:`evaluate`."""
        raise NotImplementedError

    def residual64(self, R: np.ndarray, p: np.ndarray, J: np.ndarray | None = None):
        """The float64 mirror of :meth:`evaluate` for the Pinocchio polish: ``e (N, m)`` and, with
        ``J (N, 6, dof)``, ``de/dq (N, m, dof)`` in numpy, from Pinocchio's placements and Jacobians
        (its ``log6``/``Jlog6`` where the kind uses them: per-target C++ calls, cheap for the few
        targets a polish often holds). The tests hold it equal to :meth:`evaluate`."""
        raise NotImplementedError

    def residual_errors64(self, R: np.ndarray, p: np.ndarray, J: np.ndarray):
        """:meth:`residual64` with its Jacobian and :meth:`judge`'s errors together: ``e (N, m)``,
        ``de/dq (N, m, dof)``, ``pos_err``, ``rot_err`` ``(N,)`` (the per-target solver's one
        evaluation per iteration; kinds share what the two compute alike)."""
        e, Je = self.residual64(R, p, J)
        return (e, Je, *self.judge(R, p))

    def _numpy(self, name: str) -> np.ndarray:
        """The float64 numpy mirror of a tensor field, converted once per task (tasks are immutable,
        and the per-target solver and the polish read it every iteration)."""
        cache = self.__dict__.setdefault("_numpy_cache", {})  # not a field: replace() starts afresh
        if name not in cache:
            cache[name] = np.ascontiguousarray(host64(getattr(self, name)))
        return cache[name]

    numpy64 = _numpy  # (the same method, for the oracle's one-row verdict)

    def _weights64(self, m: int, n_pos: int = 3) -> np.ndarray:
        """``(m,)`` the residual's weights, ``[pos_weight] * n_pos + [rot_weight] * (m - n_pos)``
        (read-only, built once per weights and shape)."""
        return _weights(self.pos_weight, self.rot_weight, m, n_pos)

    @property
    def judges_rotation(self) -> bool:
        """Whether ``rot_err`` is part of success (False for position-only tasks)."""
        return self.rot_weight > 0

    def rot_tol(self, rot_tol: float) -> float | None:
        """``rot_tol`` where the rotation is judged, else None (as ``tolerance_score`` takes it)."""
        return rot_tol if self.judges_rotation else None

    def score(self, pos_err, rot_err, pos_tol: float, rot_tol: float):
        """:func:`tolerance_score` with this task's judged errors."""
        return tolerance_score(pos_err, rot_err, pos_tol, self.rot_tol(rot_tol))

    # ----- rows, dtype, device ---------------------------------------------------------------
    @property
    def rows(self) -> int:
        """The number of targets ``N``."""
        return self.p.shape[0]

    def take(self, index: torch.Tensor | slice) -> FrameTask:
        """The task restricted to the targets ``index`` (an index tensor, a mask or a slice)."""
        return replace(self, **{f: getattr(self, f)[index] for f in self._row_fields})

    def cat(self, other: FrameTask) -> FrameTask:
        """This task's targets followed by ``other``'s (same kind and parameters)."""
        return replace(self, **{f: torch.cat([getattr(self, f), getattr(other, f)]) for f in self._row_fields})

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> FrameTask:
        """The task with every tensor in ``dtype`` on ``device`` (this task itself when they are)."""
        asked = (dtype, device)
        as_is = self.__dict__.get("_as_is")  # not a field: replace() starts afresh
        if as_is is not None and asked in as_is:  # (a solve asks the same no-op two to four times)
            return self
        device = None if device is None else torch.device(device)
        out = {}
        for name in self._field_names():
            v = getattr(self, name)
            if isinstance(v, torch.Tensor):
                if (dtype is None or v.dtype == dtype or not v.is_floating_point()) and (
                        device is None or v.device == device):
                    continue  # (the check costs a tenth of a no-op .to())
                w = v.to(dtype=dtype if v.is_floating_point() else None, device=device)
                if w is not v:
                    out[name] = w
        if out:
            return replace(self, **out)
        self.__dict__.setdefault("_as_is", set()).add(asked)  # (a tensor's dtype and device never change)
        return self

    @classmethod
    def _field_names(cls) -> tuple[str, ...]:
        """The kind's dataclass field names (read once per kind: ``fields()`` builds them every call)."""
        if "_names" not in cls.__dict__:
            cls._names = tuple(f.name for f in fields(cls))
        return cls._names

    def with_targets(self, R: torch.Tensor, p: torch.Tensor) -> FrameTask:
        """The same kind and parameters for other targets ``R (N, 3, 3)``, ``p (N, 3)``."""
        return replace(self, R=R, p=p)

    def describe(self) -> dict:
        """The kind and its parameters as plain JSON values (targets excluded; per-target bounds
        are listed row by row)."""
        return {"kind": self.kind, "pos_weight": self.pos_weight, "rot_weight": self.rot_weight}

    # ----- pieces the kinds share ------------------------------------------------------------
    def _weigh(self, e: torch.Tensor, Je: torch.Tensor | None, n_pos: int):
        """Multiply the first ``n_pos`` rows by ``pos_weight`` and the rest by ``rot_weight``."""
        wp, wr = self.pos_weight, self.rot_weight
        if wp == wr == 1.0:
            return e, Je
        if n_pos == e.shape[-1] or wp == wr:
            w = wp
        else:
            w = torch.tensor([wp] * n_pos + [wr] * (e.shape[-1] - n_pos), dtype=e.dtype, device=e.device)
        if Je is None:
            return e * w, None
        return e * w, Je * (w[:, None] if isinstance(w, torch.Tensor) else w)


@functools.lru_cache(maxsize=64)
def _weights(pos_weight: float, rot_weight: float, m: int, n_pos: int) -> np.ndarray:
    """:meth:`FrameTask._weights64`, built once per weights and shape (a pure function of them:
    every solve's task is new, and a one-target solve reads them twice)."""
    w = np.array([pos_weight] * n_pos + [rot_weight] * (m - n_pos), dtype=np.float64)
    w.flags.writeable = False
    return w


def _side_by_side(J: torch.Tensor) -> torch.Tensor:
    """``(N, 3, 2 dof)``: the linear rows ``Jv`` and the angular rows ``Jw`` of ``J (N, 6, dof)`` side
    by side, so that one batched 3 x 3 product rotates both."""
    n = J.shape[-1]
    return J.reshape(-1, 2, 3, n).transpose(1, 2).reshape(-1, 3, 2 * n)


def _angle64(R: np.ndarray) -> np.ndarray:
    """Rotation angles ``(N,)`` [rad] of ``R (N, 3, 3)``: ``atan2(sin, cos)`` from the skew part and
    the trace, accurate near 0 and near pi (float64, the judge's own formula, :func:`_angle_of`)."""
    return _angles_kernel(np.ascontiguousarray(R, dtype=np.float64))


@njit(cache=True, nogil=True)
def _angle_of(M):
    """The rotation angle [rad] of one rotation matrix ``M (3, 3)`` (see :func:`_angle64`)."""
    s0, s1, s2 = M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]  # the axis times 2 sin
    return math.atan2(0.5 * math.sqrt(s0 * s0 + s1 * s1 + s2 * s2), 0.5 * (M[0, 0] + M[1, 1] + M[2, 2] - 1.0))


@njit(cache=True, nogil=True)
def _angles_kernel(R):
    out = np.empty(R.shape[0])
    for n in range(R.shape[0]):
        out[n] = _angle_of(R[n])
    return out


@njit(cache=True, nogil=True)
def _pose_errors_kernel(R_t, p_t, R, p):
    """``|p - p_t|`` [m] and the rotation angle of ``R_t^T R`` [rad] (:func:`_angle_of`) of
    ``R_t, R (N, 3, 3)``, ``p_t, p (N, 3)``, float64: one compiled pass (a few targets' judge costs
    a microsecond, not numpy's ~10 operations)."""
    n_rows = R.shape[0]
    pos_err, rot_err = np.empty(n_rows), np.empty(n_rows)
    M = np.empty((3, 3))
    for n in range(n_rows):
        d0, d1, d2 = p[n, 0] - p_t[n, 0], p[n, 1] - p_t[n, 1], p[n, 2] - p_t[n, 2]
        pos_err[n] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        for i in range(3):
            for j in range(3):
                M[i, j] = R_t[n, 0, i] * R[n, 0, j] + R_t[n, 1, i] * R[n, 1, j] + R_t[n, 2, i] * R[n, 2, j]
        rot_err[n] = _angle_of(M)
    return pos_err, rot_err


pose_errors_jit = _pose_errors_kernel
"""The pose errors' kernel, for other kernels (``batchik.oracle``'s one-row verdict): one rule."""


def _pose_errors64(task: FrameTask, R: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``|p - p_t|`` [m] and the rotation angle of ``R_t^T R`` [rad], float64 numpy."""
    return _pose_errors_kernel(task._numpy("R"), task._numpy("p"), np.ascontiguousarray(R, dtype=np.float64),
                               np.ascontiguousarray(p, dtype=np.float64))


@dataclass(frozen=True, eq=False)
class PoseTask(FrameTask):
    """The full pose: ``e = W log6(T_target^-1 T)`` ``[v; w]``, ``J = W Jlog6 J_local``."""

    kind: ClassVar[str] = "pose"

    def evaluate(self, R, p, J=None):
        Rdt = self.R.transpose(1, 2)
        dp = p - self.p
        xi, A, D = se3_log_blocks(Rdt @ R, (Rdt @ dp[..., None])[..., 0])  # log6(oMdes^-1 oMf)
        Je = None
        if J is not None:
            # Jlog6 J_local with J_local = diag(R^T, R^T) J is [[A R^T Jv + D A R^T Jw], [A R^T Jw]],
            # grouped so that every batched product stays 3 x 3 on the left.
            n = J.shape[-1]
            U = (A @ R.transpose(1, 2)) @ _side_by_side(J)
            Uv, Uw = U[..., :n], U[..., n:]
            Je = torch.cat([Uv + D @ Uw, Uw], dim=1)
        e, Je = self._weigh(xi, Je, 3)
        return Evaluation(e, Je, dp.detach().norm(dim=-1), xi[:, 3:].detach().norm(dim=-1))

    def judge(self, R, p):
        return _pose_errors64(self, R, p)

    def row64(self, b: int) -> PoseRow64:
        """Target ``b`` alone, for the per-target solver (:class:`PoseRow64`)."""
        R, p = self._numpy("R")[b], self._numpy("p")[b]
        return PoseRow64(pin.SE3(R, p).inverse(), p.copy(), self._weights64(6), self.rot_weight)

    def residual_errors64(self, R, p, J):
        e, Je, dp = self._residual64(R, p, J)
        if self.rot_weight <= 0:
            return (e, Je, *self.judge(R, p))
        # |log3(R_t^T R)| is the judge's angle of R_t^T R; |p - p_t| its position error
        w = e[:, 3:] / self.rot_weight
        return e, Je, np.sqrt((dp * dp).sum(-1)), np.sqrt((w * w).sum(-1))

    def residual64(self, R, p, J=None):
        e, Je, _ = self._residual64(R, p, J)
        return e, Je

    def _residual64(self, R, p, J):
        dp = p - self._numpy("p")
        Rdt = self._numpy("R").transpose(0, 2, 1)
        R_rel, p_rel = Rdt @ R, (Rdt @ dp[..., None])[..., 0]  # oMdes^-1 oMf
        n = len(p)
        e = np.empty((n, 6))
        Jlog = None if J is None else np.empty((n, 6, 6))
        for b in range(n):  # Pinocchio's log6 and Jlog6, one C++ call each
            dMf = pin.SE3(R_rel[b], p_rel[b])
            e[b] = pin.log6(dMf).vector
            if J is not None:
                Jlog[b] = pin.Jlog6(dMf)
        w = self._weights64(6)
        if J is None:
            return e * w, None, dp
        n_q = J.shape[-1]  # J_local = diag(R^T, R^T) J, as one product over both halves
        J_local = (R.transpose(0, 2, 1)[:, None] @ J.reshape(n, 2, 3, n_q)).reshape(n, 6, n_q)
        return e * w, (Jlog @ J_local) * w[:, None], dp


class PoseRow64(NamedTuple):
    """One target of a :class:`PoseTask` on Pinocchio's objects, for a loop over one configuration
    at a time (``batchik.solver.pinocchio_lm``): :meth:`PoseTask.residual64` for one row, without the
    arrays around it. The tests hold the two equal. (A named tuple: a one-target solve builds one,
    and a frozen dataclass's construction costs three times as much.)

    Attributes:
        target_inv: ``oMdes^-1``, the inverse of the target pose in the base frame.
        p: ``(3,)`` the target position [m].
        w: ``(6,)`` the residual's weights ``[w_p] * 3 + [w_r] * 3``.
        rot_weight: ``w_r`` (> 0: the rotation is judged).
    """

    target_inv: pin.SE3
    p: np.ndarray
    w: np.ndarray
    rot_weight: float

    def residual(self, M: pin.SE3, J_local: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """``e = W log6(oMdes^-1 M)`` ``(6,)`` and ``W Jlog6 J_local`` ``(6, dof)`` for the end
        frame's placement ``M`` and LOCAL Jacobian ``J_local (6, dof)`` (None: no Jacobian)."""
        dMf = self.target_inv * M
        e = pin.log6(dMf).vector * self.w
        return e, None if J_local is None else (pin.Jlog6(dMf) @ J_local) * self.w[:, None]

    def errors(self, M: pin.SE3, e: np.ndarray) -> tuple[float, float]:
        """``pos_err = |p - p_t|`` [m] and ``rot_err`` the angle of ``R_t^T R`` [rad] (``|log3|``,
        from the residual ``e`` of ``M``), as :meth:`PoseTask.judge` measures them."""
        return _row_errors(M.translation, self.p, e, self.rot_weight)


@njit(cache=True, nogil=True)
def _row_errors(t, p, e, rot_weight):
    """:meth:`PoseRow64.errors` from the placement's translation ``t (3,)``, compiled (the per-target
    LM asks it at every evaluation; numpy's five operations cost four times as much)."""
    d0, d1, d2 = t[0] - p[0], t[1] - p[1], t[2] - p[2]
    w0, w1, w2 = e[3] / rot_weight, e[4] / rot_weight, e[5] / rot_weight
    return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2), math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)


@dataclass(frozen=True, eq=False)
class PositionTask(FrameTask):
    """Position only: ``e = w_p (p - p_target)`` in base axes, ``J = w_p Jv``; ``rot_err`` is reported
    but not judged."""

    rot_weight: float = 0.0
    kind: ClassVar[str] = "position"

    def __post_init__(self) -> None:
        object.__setattr__(self, "rot_weight", 0.0)

    def evaluate(self, R, p, J=None):
        dp = p - self.p
        e, Je = self._weigh(dp, None if J is None else J[:, :3], 3)
        rot_err = rotation_angle(self.R.transpose(1, 2) @ R)
        return Evaluation(e, Je, dp.detach().norm(dim=-1), rot_err.detach())

    def judge(self, R, p):
        return _pose_errors64(self, R, p)

    def residual64(self, R, p, J=None):
        w = self.pos_weight
        return (p - self._numpy("p")) * w, None if J is None else J[:, :3] * w


@dataclass(frozen=True, eq=False)
class FreeAxisTask(FrameTask):
    """Position and one axis: rotation about the target frame's ``axis`` is free.

    With ``u = R_t^T R e_a`` the end frame's axis in target axes, ``v = (u_i, u_j)`` its two other
    components (``|v| = sin angle``, ``u_a = cos angle``), the residual is

        e = [w_p (p - p_t); w_r (angle / sin angle) v]          (5,)

    whose rotation part has norm ``angle`` (the swing angle between the two axes): zero only where
    the axes agree, and no spurious zero where they are opposite. Its Jacobian follows from
    ``du = -[u]x R_t^T dw`` and ``d(f v) = (f I + g v v^T) dv - v du_a`` with ``f = angle / sin``,
    ``g = (cos sin - angle) / sin^3`` (series near 0). ``rot_err`` is the angle.

    Attributes:
        axis: 0, 1 or 2 (x, y, z of the frames).
    """

    axis: int = 2
    kind: ClassVar[str] = "free_axis"

    def evaluate(self, R, p, J=None):
        k = self.axis
        i, j = (k + 1) % 3, (k + 2) % 3
        dp = p - self.p
        Rdt = self.R.transpose(1, 2)
        u = (Rdt @ R[:, :, k : k + 1])[..., 0]  # (N, 3) the frame's axis in target axes
        v = u[:, (i, j)]  # (N, 2)
        s2 = (v * v).sum(-1)
        s, c = torch.sqrt(s2.clamp_min(torch.finfo(u.dtype).tiny)), u[:, k]  # finite gradient when aligned
        angle = torch.atan2(s, c)
        small = angle < _series_threshold(u.dtype)
        s_safe = torch.where(small, torch.ones_like(s), s)
        a2 = angle * angle
        f = torch.where(small, 1 + a2 / 6 + 7 * a2 * a2 / 360, angle / s_safe)
        rot = f[:, None] * v
        Je = None
        if J is not None:
            g = torch.where(small, -2 / 3 - a2 / 5, (c * s - angle) / (s_safe * s_safe * s_safe))
            M = torch.zeros(u.shape[0], 2, 3, dtype=u.dtype, device=u.device)  # d(f v)/du
            M[:, :, (i, j)] = f[:, None, None] * torch.eye(2, dtype=u.dtype, device=u.device) + g[:, None, None] * (
                v[:, :, None] * v[:, None, :]
            )
            M[:, :, k] = -v
            Je = torch.cat([J[:, :3], -(M @ skew(u) @ Rdt) @ J[:, 3:]], dim=1)
        e, Je = self._weigh(torch.cat([dp, rot], dim=-1), Je, 3)
        return Evaluation(e, Je, dp.detach().norm(dim=-1), angle.detach())

    def judge(self, R, p):
        a = R[:, :, self.axis]
        at = self.R.detach().cpu().numpy()[:, :, self.axis]
        angle = np.arctan2(np.linalg.norm(np.cross(at, a), axis=-1), (a * at).sum(-1))
        return np.linalg.norm(p - self.p.detach().cpu().numpy(), axis=-1), angle

    def residual64(self, R, p, J=None):
        k = self.axis
        i, j = (k + 1) % 3, (k + 2) % 3
        Rd = self._numpy("R")
        u = (Rd.transpose(0, 2, 1) @ R[:, :, k, None])[..., 0]
        v = u[:, (i, j)]
        s, c = np.linalg.norm(v, axis=-1), u[:, k]
        angle = np.arctan2(s, c)
        small = angle < 1e-2
        s_safe = np.where(small, 1.0, s)
        a2 = angle * angle
        f = np.where(small, 1 + a2 / 6 + 7 * a2 * a2 / 360, angle / s_safe)
        e = np.concatenate([p - self._numpy("p"), f[:, None] * v], axis=-1)
        w = self._weights64(5)
        if J is None:
            return e * w, None
        g = np.where(small, -2 / 3 - a2 / 5, (c * s - angle) / s_safe**3)
        M = np.zeros((len(u), 2, 3))
        M[:, :, (i, j)] = f[:, None, None] * np.eye(2) + g[:, None, None] * v[:, :, None] * v[:, None, :]
        M[:, :, k] = -v
        ux = np.zeros((len(u), 3, 3))  # [u]x
        ux[:, 0, 1], ux[:, 0, 2], ux[:, 1, 2] = -u[:, 2], u[:, 1], -u[:, 0]
        ux = ux - ux.transpose(0, 2, 1)
        Je = np.concatenate([J[:, :3], -(M @ ux @ Rd.transpose(0, 2, 1)) @ J[:, 3:]], axis=1)
        return e * w, Je * w[:, None]

    def describe(self) -> dict:
        return {**super().describe(), "free_axis": "xyz"[self.axis]}


def _series_threshold(dtype: torch.dtype) -> float:
    # Below this angle the series of f and g are more accurate than their closed forms.
    return 1e-2 if dtype == torch.float64 else 0.1


@dataclass(frozen=True, eq=False)
class BoundsTask(FrameTask):
    """A box in the target frame: ``dp = R_t^T (p - p_t)`` within ``[pos_lo, pos_hi]`` and
    ``w = log3(R_t^T R)`` within ``[rot_lo, rot_hi]``, component-wise.

    The residual is each component's excess outside its interval (zero inside, so the solver stops
    at the box, not at its centre); its Jacobian is ``R_t^T Jv`` and ``Jlog3(w) R^T Jw`` on the rows
    outside, zero inside. ``pos_err`` / ``rot_err`` are the largest excess (0 inside the box):
    success ``pos_err <= pos_tol`` is the issue's ``lo - tol <= dp <= hi + tol``.

    Attributes:
        pos_lo, pos_hi: ``(N, 3)`` [m].
        rot_lo, rot_hi: ``(N, 3)`` [rad] (unused when ``rot_weight == 0``).
    """

    pos_lo: torch.Tensor | None = None
    pos_hi: torch.Tensor | None = None
    rot_lo: torch.Tensor | None = None
    rot_hi: torch.Tensor | None = None
    kind: ClassVar[str] = "bounds"
    _row_fields: ClassVar[tuple[str, ...]] = ("R", "p", "pos_lo", "pos_hi", "rot_lo", "rot_hi")

    def evaluate(self, R, p, J=None):
        Rdt = self.R.transpose(1, 2)
        dp = (Rdt @ (p - self.p)[..., None])[..., 0]
        over_p = dp - torch.minimum(torch.maximum(dp, self.pos_lo), self.pos_hi)
        pos_err = over_p.detach().abs().amax(-1)
        if not self.judges_rotation:
            Je = None if J is None else (Rdt @ J[:, :3]) * (over_p != 0)[..., None].to(J.dtype)
            e, Je = self._weigh(over_p, Je, 3)
            return Evaluation(e, Je, pos_err, rotation_angle(Rdt @ R).detach())
        w = so3_log(Rdt @ R)
        A = so3_jlog(w)
        over_w = w - torch.minimum(torch.maximum(w, self.rot_lo), self.rot_hi)
        Je = None
        if J is not None:
            outside = torch.cat([over_p, over_w], dim=-1) != 0
            Je = torch.cat([Rdt @ J[:, :3], (A @ R.transpose(1, 2)) @ J[:, 3:]], dim=1)
            Je = Je * outside[..., None].to(J.dtype)
        e, Je = self._weigh(torch.cat([over_p, over_w], dim=-1), Je, 3)
        return Evaluation(e, Je, pos_err, over_w.detach().abs().amax(-1))

    def judge(self, R, p):
        Rt = self.R.detach().cpu().numpy()
        dp = (Rt.transpose(0, 2, 1) @ (p - self.p.detach().cpu().numpy())[..., None])[..., 0]
        lo, hi = self.pos_lo.detach().cpu().numpy(), self.pos_hi.detach().cpu().numpy()
        pos_err = np.maximum(np.maximum(lo - dp, dp - hi), 0).max(-1)
        rel = Rt.transpose(0, 2, 1) @ R
        if not self.judges_rotation:
            return pos_err, _angle64(rel)
        w = np.stack([pin.log3(x) for x in rel]) if len(rel) else np.zeros((0, 3))
        rlo, rhi = self.rot_lo.detach().cpu().numpy(), self.rot_hi.detach().cpu().numpy()
        return pos_err, np.maximum(np.maximum(rlo - w, w - rhi), 0).max(-1)

    def residual64(self, R, p, J=None):
        Rdt = self._numpy("R").transpose(0, 2, 1)
        dp = (Rdt @ (p - self._numpy("p"))[..., None])[..., 0]
        over_p = dp - np.clip(dp, self._numpy("pos_lo"), self._numpy("pos_hi"))
        rel = Rdt @ R
        if self.judges_rotation:
            w = np.stack([pin.log3(x) for x in rel]) if len(rel) else np.zeros((0, 3))
            over = np.concatenate([over_p, w - np.clip(w, self._numpy("rot_lo"), self._numpy("rot_hi"))], axis=-1)
        else:
            over = over_p
        weights = self._weights64(over.shape[-1])
        if J is None:
            return over * weights, None
        rows = [Rdt @ J[:, :3]]
        if self.judges_rotation:
            Jlog = np.stack([pin.Jlog3(x) for x in rel]) if len(rel) else np.zeros((0, 3, 3))
            rows.append(Jlog @ R.transpose(0, 2, 1) @ J[:, 3:])
        Je = np.concatenate(rows, axis=1) * (over != 0)[..., None]
        return over * weights, Je * weights[:, None]

    def describe(self) -> dict:
        def rows(x):
            if x is None:
                return None
            x = x.detach().cpu().double()
            return x[0].tolist() if bool((x == x[:1]).all()) else x.tolist()

        out = {**super().describe(), "pos_bounds": [rows(self.pos_lo), rows(self.pos_hi)]}
        if self.judges_rotation:
            out["rot_bounds"] = [rows(self.rot_lo), rows(self.rot_hi)]
        return out


def _bounds(name: str, value: object, B: int, dtype: torch.dtype, device: torch.device):
    """``(lo, hi)`` each ``(3,)`` or ``(B, 3)`` -> two ``(B, 3)`` tensors, or a clear error."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise InputTypeError(
            f"{name}: expected a pair (lo, hi), each of shape (3,) or ({B}, 3), got {type(value).__name__}",
            argument=name,
        )
    out = []
    for part, x in zip(("lo", "hi"), value):
        try:
            t = torch.as_tensor(x.detach() if isinstance(x, torch.Tensor) else x, dtype=dtype).to(device)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise InputTypeError(f"{name}: {part} is not an array of numbers ({exc})", argument=name) from exc
        if tuple(t.shape) not in ((3,), (B, 3)):
            raise InputError(f"{name}: {part} has shape {tuple(t.shape)}, expected (3,) or ({B}, 3)", argument=name)
        if not bool(torch.isfinite(t).all()):
            raise InputError(f"{name}: {part} holds NaN or inf", argument=name)
        out.append(t.expand(B, 3).contiguous())
    lo, hi = out
    if bool((lo > hi).any()):
        raise InputError(f"{name}: lo > hi in some component (lo {lo[0].tolist()}, hi {hi[0].tolist()})", argument=name)
    return lo, hi


def frame_task(
    poses: torch.Tensor,
    *,
    free_axis: str | None = None,
    pos_bounds: object = None,
    rot_bounds: object = None,
    pos_weight: float = 1.0,
    rot_weight: float = 1.0,
) -> FrameTask:
    """The frame task for target ``poses (B, 4, 4)`` (base frame) and the target kind asked for.

    Args:
        poses: the targets; the task's tensors take their dtype and device.
        free_axis: ``"x"``, ``"y"`` or ``"z"``: rotation about that axis of the target frame is free
            (:class:`FreeAxisTask`).
        pos_bounds: ``(lo, hi)``, each ``(3,)`` or ``(B, 3)`` [m]: the end frame's position in the
            target frame may lie anywhere in that box (:class:`BoundsTask`).
        rot_bounds: ``(lo, hi)`` [rad] for ``log3(R_t^T R)``, likewise; a box without one of the
            two has a zero-width interval there (that part must match).
        pos_weight, rot_weight: residual weights; ``rot_weight == 0`` leaves the orientation out
            (position only; a free axis or rotation bounds then make no sense and are refused).
    """
    B = poses.shape[0]
    R, p, mirrors = _rotations_positions(poses)
    weights = {"pos_weight": float(pos_weight), "rot_weight": float(rot_weight)}
    if free_axis is not None:
        if not isinstance(free_axis, str) or free_axis not in AXES:
            err = InputError if isinstance(free_axis, str) else InputTypeError
            raise err(f"free_axis: expected 'x', 'y' or 'z' (an axis of the target frame), got "
                      f"{show_value(free_axis) if isinstance(free_axis, str) else type(free_axis).__name__}",
                      argument="free_axis")
        if pos_bounds is not None or rot_bounds is not None:
            raise InputError("free_axis: cannot be combined with pos_bounds / rot_bounds", argument="free_axis")
        if rot_weight == 0:
            raise InputError("free_axis: needs rot_weight > 0 (rot_weight 0 is position only)", argument="free_axis")
        return FreeAxisTask(R, p, axis=AXES[free_axis], **weights)
    if pos_bounds is not None or rot_bounds is not None:
        if rot_weight == 0 and rot_bounds is not None:
            raise InputError("rot_bounds: needs rot_weight > 0 (rot_weight 0 is position only)", argument="rot_bounds")
        zero = (torch.zeros(3, dtype=poses.dtype), torch.zeros(3, dtype=poses.dtype))
        plo, phi = _bounds("pos_bounds", zero if pos_bounds is None else pos_bounds, B, poses.dtype, poses.device)
        rlo, rhi = _bounds("rot_bounds", zero if rot_bounds is None else rot_bounds, B, poses.dtype, poses.device)
        if bool((rlo < -math.pi).any()) or bool((rhi > math.pi).any()):
            raise InputError("rot_bounds: components of log3 lie in [-pi, pi]; got bounds outside", argument="rot_bounds")
        return BoundsTask(R, p, pos_lo=plo, pos_hi=phi, rot_lo=rlo, rot_hi=rhi, **weights)
    task = PositionTask(R, p, pos_weight=float(pos_weight)) if rot_weight == 0 else PoseTask(R, p, **weights)
    if mirrors is not None:  # (the compiled engine and the judge read them: a one-target solve's conversions less)
        task.__dict__["_numpy_cache"] = mirrors
        if type(task) in (PoseTask, PositionTask):  # (its tensors are float64 on the CPU: the finish's to() a no-op)
            task.__dict__["_as_is"] = {(torch.float64, "cpu")}
    return task


def _rotations_positions(poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict | None]:
    """``R (B, 3, 3)`` and ``p (B, 3)`` of ``poses (B, 4, 4)``: views, carrying their graph; for a
    CPU tensor without one, contiguous copies made in numpy (a fifth of torch's two slicings for a
    few targets), and for a float64 one those arrays as the task's float64 mirrors
    (:meth:`FrameTask._numpy`'s cache, ``{"R": ..., "p": ...}``; None otherwise)."""
    if poses.device.type != "cpu" or poses.requires_grad:
        return poses[:, :3, :3], poses[:, :3, 3], None
    a = poses.numpy()
    R, p = np.ascontiguousarray(a[:, :3, :3]), np.ascontiguousarray(a[:, :3, 3])
    return torch.from_numpy(R), torch.from_numpy(p), {"R": R, "p": p} if a.dtype == np.float64 else None



def evaluate_frame_task(robot, task: FrameTask, q: torch.Tensor, jacobian: bool = True) -> Evaluation:
    """``task`` at configurations ``q (N, dof)`` of ``robot`` (its batched torch kinematics), row by
    row: residual, Jacobian with respect to ``q`` (when ``jacobian``), errors. A robot of several
    frames or a floating base (its ``solver_robot``, ``q`` its variables) is evaluated in one pass
    over its tree, and ``task`` is then a :class:`batchik.tasks.FramesTask` (or a frame task, for
    its one frame)."""
    if not robot.serial:
        if isinstance(task, FrameTask):
            R, p, J = frame_states(robot, q, jacobian)
            return task.evaluate(R[:, 0], p[:, 0], None if J is None else J[:, 0])
        if getattr(task, "extras", ()):  # (a centre of mass needs the variables, not only the frames)
            return task.evaluate(*frame_states(robot, q, jacobian, compact=True), x=q, robot=robot)
        return task.evaluate(*frame_states(robot, q, jacobian, compact=True))
    if jacobian:
        T, J = fk_and_jacobian(robot, q)
        return task.evaluate(T[:, :3, :3], T[:, :3, 3], J)
    T = fk(robot, q)
    return task.evaluate(T[:, :3, :3], T[:, :3, 3])


def kind_arguments(description: dict) -> dict:
    """The :func:`frame_task` (and ``solve``) keyword arguments that rebuild the kind of a task from
    its :meth:`FrameTask.describe` (or from an ``IKResult.task``): ``free_axis``, ``pos_bounds``,
    ``rot_bounds``; the weights come from the solve's settings."""
    out: dict = {}
    if description.get("free_axis") is not None:
        out["free_axis"] = description["free_axis"]
    for key in ("pos_bounds", "rot_bounds"):
        if description.get(key) is not None:
            out[key] = tuple(description[key])
    return out
