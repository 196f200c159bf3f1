"""Batched SO(3) / SE(3) maths on torch tensors.

Conventions (see CONVENTIONS.md):

* rotations are ``(..., 3, 3)`` matrices, poses ``(..., 4, 4)`` homogeneous matrices;
* quaternions are ``(..., 4)`` ``[qx, qy, qz, qw]`` (scalar last, Pinocchio's XYZQUAT order);
* twists and SE(3) logs are ``(..., 6)`` ``[v; w]`` (linear first, as Pinocchio's ``log6``);
* ``so3_jlog`` / ``se3_jlog`` are the derivatives of the log under a *right* perturbation,
  ``log(X exp(d)) ~ log(X) + Jlog(X) d`` (Pinocchio's ``Jlog3`` / ``Jlog6``).

Every function takes any leading batch shape and follows the dtype and device of its input.
Functions of the rotation angle are evaluated by Taylor series below a dtype-dependent angle, so
values and autograd gradients stay finite at the identity.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

from .errors import InputError, InputTypeError

__all__ = [
    "skew",
    "quat_log_jit",
    "so3_exp",
    "so3_log",
    "so3_jlog",
    "so3_left_jacobian",
    "se3_exp",
    "se3_log",
    "se3_jlog",
    "se3_log_blocks",
    "se3_inverse",
    "quat_to_matrix",
    "matrix_to_quat",
    "pose7_to_matrix",
    "matrix_to_pose7",
    "rotation_angle",
    "as_poses",
    "se3_interpolate",
]


def _series_threshold(dtype: torch.dtype) -> float:
    # Below this angle the closed forms lose more to cancellation than the series lose to truncation.
    return 0.1 if dtype == torch.float64 else 1.0


def skew(v: torch.Tensor) -> torch.Tensor:
    """``(..., 3) -> (..., 3, 3)`` with ``skew(a) @ b == cross(a, b)``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def _angle(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """theta, theta^2 and a mask of the angles where series must be used; all ``(...)``."""
    theta2 = (w * w).sum(-1)
    small = theta2 < _series_threshold(w.dtype) ** 2
    # The norm's gradient is undefined at 0: take it only where the closed forms are used.
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    return theta, theta2, small


def _rodrigues_coeffs(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``sin t / t``, ``(1 - cos t) / t^2``, ``(t - sin t) / t^3`` for ``t = |w|``."""
    theta, t2, small = _angle(w)
    ts2 = theta * theta  # t2 where the closed forms are used, 1 elsewhere (no inf, no NaN gradient)
    s, c = torch.sin(theta), torch.cos(theta)
    a = torch.where(small, 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72))), s / theta)
    b = torch.where(small, 0.5 - t2 / 24 * (1 - t2 / 30 * (1 - t2 / 56 * (1 - t2 / 90))), (1 - c) / ts2)
    cc = torch.where(
        small, 1 / 6 - t2 / 120 * (1 - t2 / 42 * (1 - t2 / 72 * (1 - t2 / 110))), (theta - s) / (theta * ts2)
    )
    return a, b, cc


def jlog_coefficients(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``beta(t) = 1/t^2 - (1 + cos t) / (2 t sin t)`` and ``beta'(t) / t``, for ``t = |w|``."""
    theta, t2, small = _angle(w)
    ts2 = theta * theta
    s, c = torch.sin(theta), torch.cos(theta)
    beta_closed = 1 / ts2 - (1 + c) / (2 * theta * s)
    dbeta_closed = -2 / (ts2 * ts2) + 1 / (2 * ts2 * (1 - c)) + (1 + c) / (2 * ts2 * theta * s)
    beta = torch.where(
        small, 1 / 12 + t2 * (1 / 720 + t2 * (1 / 30240 + t2 * (1 / 1209600 + t2 / 47900160))), beta_closed
    )
    dbeta = torch.where(
        small,
        1 / 360 + t2 * (1 / 7560 + t2 * (1 / 201600 + t2 * (1 / 5987520 + t2 * 691 / 130767436800))),
        dbeta_closed,
    )
    return beta, dbeta


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation vector ``(..., 3)`` [rad] to rotation matrix ``(..., 3, 3)`` (Rodrigues)."""
    a, b, _ = _rodrigues_coeffs(w)
    K = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_left_jacobian(w: torch.Tensor) -> torch.Tensor:
    """Left Jacobian ``(..., 3, 3)`` of the exponential map at ``w (..., 3)`` [rad]: the angular
    velocity of ``R = exp(w)`` in the outer (world) axes is ``J_l(w) dw/dt``.

    ``J_l = I + (1 - cos t)/t^2 [w]x + (t - sin t)/t^3 [w]x^2``, ``t = |w|`` (invertible for
    ``t < 2 pi``)."""
    _, b, c = _rodrigues_coeffs(w)
    K = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + b[..., None, None] * K + c[..., None, None] * (K @ K)


def _quat_maps() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Constant linear maps of :func:`matrix_to_quat` and :func:`quat_to_matrix`.

    ``K = R.flat @ C + c`` is Shepperd's symmetric 4 x 4 matrix of a rotation (row ``k`` is ``2
    sqrt(t_k) q`` with ``t = diag K = [4x^2, 4y^2, 4z^2, 4w^2]``); ``R.flat = (q q^T).flat @ D + d``
    for a unit quaternion. Written as matrices so that either is a handful of batched operations
    whatever the batch size (one small pose costs microseconds, not a hundred)."""
    C, c = np.zeros((9, 16)), np.zeros(16)
    r = lambda i, j: 3 * i + j  # noqa: E731  (index of R[i, j] in R.flat)

    def put(k: int, l: int, terms: dict[tuple[int, int], float]) -> None:
        for (i, j), sign in terms.items():
            C[r(i, j), 4 * k + l] += sign
            if k != l:
                C[r(i, j), 4 * l + k] += sign

    for k, signs in enumerate([(1, -1, -1), (-1, 1, -1), (-1, -1, 1), (1, 1, 1)]):
        put(k, k, {(0, 0): signs[0], (1, 1): signs[1], (2, 2): signs[2]})
        c[5 * k] = 1.0
    put(0, 1, {(0, 1): 1, (1, 0): 1})
    put(0, 2, {(0, 2): 1, (2, 0): 1})
    put(0, 3, {(2, 1): 1, (1, 2): -1})
    put(1, 2, {(1, 2): 1, (2, 1): 1})
    put(1, 3, {(0, 2): 1, (2, 0): -1})
    put(2, 3, {(1, 0): 1, (0, 1): -1})
    # R = I + 2 [[-(yy + zz), xy - zw, xz + yw], [xy + zw, -(xx + zz), yz - xw], [xz - yw, yz + xw, -(xx + yy)]]
    D, d = np.zeros((16, 9)), np.eye(3).reshape(9)
    x, y, z, w = range(4)
    entries = {
        (0, 0): {(y, y): -2, (z, z): -2}, (0, 1): {(x, y): 2, (z, w): -2}, (0, 2): {(x, z): 2, (y, w): 2},
        (1, 0): {(x, y): 2, (z, w): 2}, (1, 1): {(x, x): -2, (z, z): -2}, (1, 2): {(y, z): 2, (x, w): -2},
        (2, 0): {(x, z): 2, (y, w): -2}, (2, 1): {(y, z): 2, (x, w): 2}, (2, 2): {(x, x): -2, (y, y): -2},
    }
    for (i, j), terms in entries.items():
        for (a, b), coef in terms.items():
            D[4 * a + b, r(i, j)] += coef
    return C, c, D, d


_M2Q_C, _M2Q_c, _Q2M_D, _Q2M_d = _quat_maps()


def _const(a: np.ndarray, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(a, dtype=like.dtype, device=like.device)


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``(..., 3, 3)`` to unit quaternion ``(..., 4)`` ``[x, y, z, w]`` with ``w >= 0``.

    Shepperd's method: of the four algebraically equal formulas (the rows of a symmetric 4 x 4
    matrix linear in ``R``, see :func:`_quat_maps`), the one with the largest diagonal entry is
    used, so the result is accurate at every angle, including pi.
    """
    K = (R.reshape(*R.shape[:-2], 9) @ _const(_M2Q_C, R) + _const(_M2Q_c, R)).reshape(*R.shape[:-2], 4, 4)
    k = K.diagonal(dim1=-2, dim2=-1).argmax(dim=-1)
    v = torch.gather(K, -2, k[..., None, None].expand(*k.shape, 1, 4))[..., 0, :]  # 2 sqrt(t_k) q
    q = v / v.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(R.dtype).tiny)
    return torch.where(q[..., 3:] < 0, -q, q)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternion ``(..., 4)`` ``[x, y, z, w]`` (any norm > 0) to rotation matrix ``(..., 3, 3)``."""
    q = q / q.norm(dim=-1, keepdim=True)
    outer = (q[..., :, None] * q[..., None, :]).reshape(*q.shape[:-1], 16)
    return (outer @ _const(_Q2M_D, q) + _const(_Q2M_d, q)).reshape(*q.shape[:-1], 3, 3)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``(..., 3, 3)`` to rotation vector ``(..., 3)``, angle in ``[0, pi]`` [rad].

    Goes through the quaternion, which keeps the axis well defined near pi and the angle accurate
    near 0 (``2 atan2(|v|, w)`` instead of ``acos`` of the trace).
    """
    q = matrix_to_quat(R)
    v, w = q[..., :3], q[..., 3]
    n2 = (v * v).sum(-1)
    small = n2 < 1e-6
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    # theta / n with theta = 2 atan2(n, w); for small n, 2/w * atan(x)/x with x = n / w.
    x2 = n2 / (w * w).clamp_min(1e-30)
    scale = torch.where(small, 2 / w.clamp_min(1e-30) * (1 - x2 / 3 + x2 * x2 / 5), 2 * torch.atan2(n, w) / n)
    return scale[..., None] * v


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Angle ``(...)`` [rad] of rotations ``(..., 3, 3)``: ``|so3_log(R)|``, accurate near 0 and pi."""
    q = matrix_to_quat(R)
    return 2 * torch.atan2(q[..., :3].norm(dim=-1), q[..., 3])


def so3_jlog(w: torch.Tensor) -> torch.Tensor:
    """Right Jacobian of the log ``(..., 3, 3)`` at the rotation ``exp(w)``, from ``w = so3_log(R)``.

    ``Jlog3 = I + 1/2 [w]x + beta(|w|) [w]x^2``, the inverse of the right Jacobian of ``exp``.
    """
    beta, _ = jlog_coefficients(w)
    K = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + 0.5 * K + beta[..., None, None] * (K @ K)


def se3_inverse(T: torch.Tensor) -> torch.Tensor:
    """Inverse ``(..., 4, 4)`` of homogeneous poses ``(..., 4, 4)``."""
    R, p = T[..., :3, :3], T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ p], dim=-1)
    return torch.cat([top, T[..., 3:, :]], dim=-2)


def _homogeneous(R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    bottom = torch.zeros(*R.shape[:-2], 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1
    return torch.cat([torch.cat([R, p[..., None]], dim=-1), bottom], dim=-2)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Twist ``(..., 6)`` ``[v; w]`` to pose ``(..., 4, 4)``: ``R = exp3(w)``, ``p = Jl3(w) v``."""
    v, w = xi[..., :3], xi[..., 3:]
    a, b, c = _rodrigues_coeffs(w)
    K = skew(w)
    K2 = K @ K
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    R = eye + a[..., None, None] * K + b[..., None, None] * K2
    V = eye + b[..., None, None] * K + c[..., None, None] * K2
    return _homogeneous(R, (V @ v[..., None])[..., 0])


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """Pose ``(..., 4, 4)`` to twist ``(..., 6)`` ``[v; w]`` with ``se3_exp(se3_log(T)) == T``.

    ``w = log3(R)``, ``v = Jl3(w)^-1 p = p - 1/2 w x p + beta(|w|) w x (w x p)``.
    """
    R, p = T[..., :3, :3], T[..., :3, 3]
    w = so3_log(R)
    beta, _ = jlog_coefficients(w)
    wxp = torch.cross(w, p, dim=-1)
    v = p - 0.5 * wxp + beta[..., None] * torch.cross(w, wxp, dim=-1)
    return torch.cat([v, w], dim=-1)


def se3_log_blocks(R: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The SE(3) log of ``(R, p)`` and the two blocks of its Jacobian, for any batch shape.

    Returns ``xi (..., 6)`` (as ``se3_log``), ``A (..., 3, 3)`` and ``D (..., 3, 3)`` with
    ``Jlog6 = [[A, D A], [0, A]]``: ``A = Jlog3(w)`` and ``D = d(Jl3(w)^-1 p)/dw``, i.e.
    ``D = 1/2 [p]x + beta (w p^T + (w.p) I - 2 p w^T) + beta'/t (w (w.p) - t^2 p) w^T``.
    """
    w = so3_log(R)
    beta, dbeta = jlog_coefficients(w)
    K = skew(w)
    wxp = torch.cross(w, p, dim=-1)
    v = p - 0.5 * wxp + beta[..., None] * torch.cross(w, wxp, dim=-1)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    A = eye + 0.5 * K + beta[..., None, None] * (K @ K)
    wp = (w * p).sum(-1)
    t2 = (w * w).sum(-1)
    u = dbeta[..., None] * (wp[..., None] * w - t2[..., None] * p) - 2 * beta[..., None] * p
    D = (
        0.5 * skew(p)
        + u[..., :, None] * w[..., None, :]
        + beta[..., None, None] * (w[..., :, None] * p[..., None, :])
        + (beta * wp)[..., None, None] * eye
    )
    return torch.cat([v, w], dim=-1), A, D


def se3_jlog(T: torch.Tensor) -> torch.Tensor:
    """Right Jacobian of the SE(3) log ``(..., 6, 6)`` at poses ``T (..., 4, 4)`` (Pinocchio's Jlog6).

    ``log6(T exp(d)) ~ log6(T) + Jlog6(T) d`` for a twist ``d = [dv; dw]`` in T's local frame;
    ``Jlog6 = [[A, D A], [0, A]]`` with the blocks of :func:`se3_log_blocks`.
    """
    _, A, D = se3_log_blocks(T[..., :3, :3], T[..., :3, 3])
    top = torch.cat([A, D @ A], dim=-1)
    bottom = torch.cat([torch.zeros_like(A), A], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def pose7_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """``(..., 7)`` ``[x, y, z, qx, qy, qz, qw]`` to ``(..., 4, 4)``; the quaternion is normalised."""
    return _homogeneous(quat_to_matrix(x[..., 3:]), x[..., :3])


def matrix_to_pose7(T: torch.Tensor) -> torch.Tensor:
    """``(..., 4, 4)`` to ``(..., 7)`` ``[x, y, z, qx, qy, qz, qw]`` with ``qw >= 0``."""
    return torch.cat([T[..., :3, 3], matrix_to_quat(T[..., :3, :3])], dim=-1)


def as_poses(
    targets: object,
    *,
    name: str = "targets",
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    rot_tol: float | None = None,
) -> torch.Tensor:
    """Validate target poses and return them as ``(..., 4, 4)`` homogeneous matrices.

    Accepts ``(..., 4, 4)`` matrices or ``(..., 7)`` ``[x, y, z, qx, qy, qz, qw]`` as a tensor or an
    array. A quaternion of any non-zero norm is normalised (q and -q are the same rotation). Rejects non-finite values, quaternions of norm ~0, matrices whose rotation block is not
    a rotation (``|R^T R - I| > rot_tol`` or ``det R < 0``) or whose last row is not ``[0, 0, 0, 1]``.
    ``rot_tol`` defaults to 1e-5 (float32 rounding of a chain of transforms stays well below it, a
    scaled or sheared matrix does not). Accepted rotations are projected onto SO(3) (a batch whose
    blocks are orthonormal to 1e-14, with an exact last row, is returned as it is, unless it carries
    gradients). The result has ``dtype`` and ``device`` when given, else those of the
    input (the default dtype for integer arrays).
    """
    tol = 1e-5 if rot_tol is None else rot_tol
    if (isinstance(targets, torch.Tensor) and targets.device.type == "cpu" and not targets.requires_grad
            and targets.dtype in (torch.float32, torch.float64)):
        try:  # (its values as they are: the host path below, ~2 us less than torch's .to())
            targets = targets.numpy()
        except RuntimeError:  # (a tensor without storage, inside torch.func: torch's path)
            pass
    host = isinstance(targets, np.ndarray) and targets.dtype in (np.float32, np.float64)
    if host and targets.shape[-2:] == (4, 4) and (device is None or torch.device(device).type == "cpu") and (
            dtype in (None, torch.float32, torch.float64)):
        # A host array of matrices, the common input: converted in numpy (one copy, its own) and
        # judged there (the tensor path's conversions cost a one-target solve 3 us).
        # (C order whatever the input's strides: a kernel compiles once per array layout)
        out = np.array(targets, dtype=targets.dtype if dtype is None else _NUMPY_FLOATS[dtype], order="C")
        if out.dtype == np.float64:  # (the check and the projection in one compiled call)
            bad, _, checked = _checked_projected_kernel(out.reshape(-1, 4, 4), tol, _ORTHONORMAL, _M2Q_C, _M2Q_c,
                                                        _Q2M_D, _Q2M_d)
            if bad:
                _refuse_poses(name, torch.from_numpy(out), tol)
            return torch.from_numpy(checked.reshape(out.shape))
        verdict = _rigid_verdict_kernel(out.reshape(-1, 4, 4), tol, _ORTHONORMAL)
        return _checked_matrices(name, torch.from_numpy(out), tol, *verdict, own=True)
    if isinstance(targets, torch.Tensor):
        t = targets
    else:
        try:
            t = torch.as_tensor(targets)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise InputTypeError(
                f"{name}: expected a tensor or array of poses, got {type(targets).__name__}"
            ) from exc
    if not (t.is_floating_point() or t.dtype in (torch.int32, torch.int64)):
        raise InputTypeError(f"{name}: expected a real floating-point tensor, got dtype {t.dtype}")
    if dtype is None:
        dtype = t.dtype if t.is_floating_point() else torch.get_default_dtype()
    t = t.to(dtype=dtype, device=device)
    shape = tuple(t.shape)
    if len(shape) >= 2 and shape[-2:] == (4, 4):
        kind = "matrix"
    elif len(shape) >= 1 and shape[-1] == 7:
        kind = "pose7"
    else:
        raise InputError(
            f"{name}: expected shape (..., 4, 4) or (..., 7) [x, y, z, qx, qy, qz, qw], got {shape}"
        )
    if kind == "pose7":
        if t.dtype == torch.float64 and t.device.type == "cpu" and not t.requires_grad and t.numel():
            x = np.ascontiguousarray(t.numpy().reshape(-1, 7))
            T, ok = _pose7_kernel(x, _Q2M_D, _Q2M_d)  # (torch's operations: ~40 us for one pose)
            if ok:
                return torch.from_numpy(T.reshape(*shape[:-1], 4, 4))
        finite = torch.isfinite(t).all(-1)
        if not bool(finite.all()):
            where = _at(torch.nonzero(~finite)[0].tolist())
            raise InputError(f"{name}: non-finite value (NaN or inf) in the pose{where}")
        qn = t[..., 3:].norm(dim=-1)
        bad_q = qn < 1e-6
        if bool(bad_q.any()):
            idx = torch.nonzero(bad_q)[0].tolist()
            raise InputError(
                f"{name}: quaternion [qx, qy, qz, qw] of norm {qn[tuple(idx)].item():.3g}{_at(idx)}; "
                "a unit quaternion is wanted"
            )
        return pose7_to_matrix(t)
    return _checked_matrices(name, t, tol, *_rigid_verdict(t, tol), own=False)


def _checked_matrices(name: str, t: torch.Tensor, tol: float, bad: bool, exact: bool, own: bool) -> torch.Tensor:
    """:func:`as_poses`' end for matrices ``t (..., 4, 4)`` (its dtype and device) and their verdict
    (:func:`_rigid_verdict`): refused, returned as they are, or projected. ``own``: ``t`` is a copy
    made for this call, returned as it is (else an exact ``t`` is cloned)."""
    if bad:
        _refuse_poses(name, t, tol)
    # Project onto SO(3), so that rounding in the input does not become part of every error; a
    # block orthonormal to float64 rounding already (FK's output) would only change by rounding.
    # (Not for a tensor that carries gradients: they go through the projection.)
    if not t.requires_grad and t.numel() and exact:
        return t if own else t.clone()  # (never the caller's own memory)
    if t.dtype == torch.float64 and t.device.type == "cpu" and not t.requires_grad and t.numel():
        # (A float32 FK's pose, the common input, is projected: torch's dozen small operations cost
        # a one-target solve ~80 us, the compiled twin of the same arithmetic ~1 us.)
        a = np.ascontiguousarray(t.numpy().reshape(-1, 4, 4))
        return torch.from_numpy(_projected_kernel(a, _M2Q_C, _M2Q_c, _Q2M_D, _Q2M_d).reshape(t.shape))
    R = t[..., :3, :3]
    return _homogeneous(quat_to_matrix(matrix_to_quat(R)), t[..., :3, 3])


@njit(cache=True, nogil=True)
def quat_log_jit(x, y, z, w):
    """The rotation vector of the unit quaternion ``(x, y, z, w)``, ``w >= 0`` (:func:`so3_log`'s
    rule, for compiled callers): ``2 atan2(|v|, w) v / |v|``, its series below ``|v|^2 = 1e-6``."""
    n2 = x * x + y * y + z * z
    if n2 < 1e-6:
        x2 = n2 / max(w * w, 1e-30)
        scale = 2.0 / max(w, 1e-30) * (1.0 - x2 / 3.0 + x2 * x2 / 5.0)
    else:
        n = math.sqrt(n2)
        scale = 2.0 * math.atan2(n, w) / n
    return scale * x, scale * y, scale * z


@njit(cache=True, nogil=True, error_model="numpy")
def _projected_kernel(a, C, c, D, d):
    """:func:`_checked_matrices`' projection of float64 poses ``a (N, 4, 4)``, ``quat_to_matrix(
    matrix_to_quat(R))`` with the position kept and the last row ``[0, 0, 0, 1]``: the torch
    functions' operations in their order (the maps ``C, c, D, d`` of :func:`_quat_maps`, sums and
    norms accumulated first to last), so the same values to the bit (the tests hold them equal)."""
    tiny = np.finfo(np.float64).tiny
    out = np.empty_like(a)
    K, v, o = np.empty(16), np.empty(4), np.empty(16)
    for b in range(a.shape[0]):
        for j in range(16):  # Shepperd's matrix, R.flat @ C + c
            s = 0.0
            for k in range(9):
                s += a[b, k // 3, k % 3] * C[k, j]
            K[j] = s + c[j]
        best = 0  # its largest diagonal entry's row (the first of equal ones, as argmax)
        for i in range(1, 4):
            if K[5 * i] > K[5 * best]:
                best = i
        n = 0.0
        for i in range(4):
            v[i] = K[4 * best + i]
            n += v[i] * v[i]
        n = max(math.sqrt(n), tiny)
        for i in range(4):
            v[i] /= n
        if v[3] < 0:
            for i in range(4):
                v[i] = -v[i]
        _quat_pose_jit(v, a[b, :3, 3], D, d, o, out[b])
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _checked_projected_kernel(a, tol, exact_tol, C, c, D, d):
    """:func:`as_poses` of float64 matrices ``a (N, 4, 4)`` in one call: :func:`_rigid_verdict_kernel`'s
    ``bad`` and ``exact``, and the poses to return: ``a`` itself where one is refused or all are exact,
    else :func:`_projected_kernel`'s (what :func:`_checked_matrices` returns, the same functions)."""
    bad, exact = _rigid_verdict_kernel(a, tol, exact_tol)
    if bad or exact:
        return bad, exact, a
    return bad, exact, _projected_kernel(a, C, c, D, d)


@njit(cache=True, nogil=True, error_model="numpy")
def _pose7_kernel(x, D, d):
    """:func:`pose7_to_matrix` of float64 ``x (N, 7)`` (the same values to the bit, as
    :func:`_projected_kernel`), and whether every row is finite with a quaternion of norm >= 1e-6
    (:func:`as_poses`' test; where one is not, its torch path says which)."""
    out = np.empty((x.shape[0], 4, 4))
    v, o = np.empty(4), np.empty(16)
    ok = True
    for b in range(x.shape[0]):
        n = 0.0
        for i in range(4):
            v[i] = x[b, 3 + i]
            n += v[i] * v[i]
        for i in range(7):
            ok = ok and math.isfinite(x[b, i])
        ok = ok and math.sqrt(n) >= 1e-6
        if not ok:  # (the torch path says which and why)
            break
        _quat_pose_jit(v, x[b, :3], D, d, o, out[b])
    return out, ok


@njit(nogil=True, inline="always", error_model="numpy")
def _quat_pose_jit(v, p, D, d, o, T):
    """``T (4, 4)`` = ``[quat_to_matrix(v), p; 0, 0, 0, 1]`` for the quaternion ``v (4,)`` (of any
    norm, normalised in place; ``o (16,)`` scratch), :func:`quat_to_matrix`'s operations in order."""
    n = 0.0
    for i in range(4):
        n += v[i] * v[i]
    n = math.sqrt(n)
    for i in range(4):
        v[i] /= n
    for i in range(4):
        for j in range(4):
            o[4 * i + j] = v[i] * v[j]
    for j in range(9):  # (q q^T).flat @ D + d
        s = 0.0
        for k in range(16):
            s += o[k] * D[k, j]
        T[j // 3, j % 3] = s + d[j]
    for i in range(3):
        T[i, 3] = p[i]
        T[3, i] = 0.0
    T[3, 3] = 1.0


def _refuse_poses(name: str, t: torch.Tensor, tol: float) -> None:
    """Raise the :class:`InputError` saying which pose of ``t (..., 4, 4)`` is refused and why
    (:func:`_rigid_verdict` found one)."""
    finite, ortho, det, bottom_err = _rigid_errors(t)
    if not bool(finite.all()):
        raise InputError(f"{name}: non-finite value (NaN or inf) in the pose{_at(_first(~finite))}")
    idx = tuple(_first(_not_rigid(ortho, det, bottom_err, tol)))
    raise InputError(
        f"{name}: the pose{_at(list(idx))} is not a rigid transform "
        f"(|R^T R - I| = {float(ortho[idx]):.3g}, det R = {float(det[idx]):.4g}, "
        f"last row error {float(bottom_err[idx]):.3g}; wanted a rotation within {tol:g} and "
        "last row [0, 0, 0, 1])"
    )


_ORTHONORMAL = 1e-14  # |R^T R - I| below which as_poses keeps a rotation block as it is
_NUMPY_FLOATS = {torch.float32: np.float32, torch.float64: np.float64}


def _at(index: list[int]) -> str:
    """`` at index [i, ...]`` of a refused pose in a batch; nothing for a single pose (its index is
    ``[]``, which says nothing)."""
    return f" at index {index}" if index else ""


def _first(mask) -> list[int]:
    """The index of the first True entry of a numpy or torch boolean ``mask``."""
    return (torch.nonzero(mask)[0] if isinstance(mask, torch.Tensor) else np.argwhere(mask)[0]).tolist()


def _not_rigid(ortho, det, bottom_err, tol: float):
    """Where a finite pose's errors (:func:`_rigid_errors`) refuse it: not a rotation within ``tol``,
    a reflection, or a last row off ``[0, 0, 0, 1]`` (numpy or torch; the kernel's own copy is
    :func:`_rigid_verdict_kernel`'s test)."""
    return (ortho > tol) | (det < 0) | (bottom_err > tol)


def _rigid_verdict(t: torch.Tensor, tol: float) -> tuple[bool, bool]:
    """Whether some pose of ``t (..., 4, 4)`` is refused (not finite, ``|R^T R - I| > tol``,
    ``det R < 0`` or a last row off ``[0, 0, 0, 1]`` by more than ``tol``), and whether all are
    exact (orthonormal to :data:`_ORTHONORMAL`, last row exactly ``[0, 0, 0, 1]``): one compiled
    pass for a CPU tensor (:func:`_rigid_verdict_kernel`), :func:`_rigid_errors` otherwise."""
    if t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64):
        a = t.detach().numpy()
        return _rigid_verdict_kernel(np.ascontiguousarray(a.reshape(-1, 4, 4)), tol, _ORTHONORMAL)
    finite, ortho, det, bottom_err = _rigid_errors(t)
    bad = (~finite) | _not_rigid(ortho, det, bottom_err, tol)
    exact = bool(t.numel() == 0) or (float(ortho.max()) <= _ORTHONORMAL and float(bottom_err.max()) == 0.0)
    return bool(bad.any()), exact


def load_pose_check() -> None:
    """Load the compiled pose check (:func:`as_poses`'s, which every solve runs) from numba's cache,
    compiling it where there is none, and start numba with it (its typing registries: ~0.3 s). For a
    process that forks workers (the dataset pool's fork server), so that no worker pays it again:
    numpy only, no torch, no thread."""
    _checked_projected_kernel(np.eye(4)[None].copy(), 1e-5, _ORTHONORMAL, _M2Q_C, _M2Q_c, _Q2M_D, _Q2M_d)


@njit(cache=True, nogil=True)
def _rigid_verdict_kernel(a, tol, exact_tol):
    """:func:`_rigid_verdict` of ``a (N, 4, 4)``."""
    finite, ortho, det, bottom_err = _rigid_errors_kernel(a)
    bad, exact = False, True
    for n in range(a.shape[0]):
        if not finite[n] or ortho[n] > tol or det[n] < 0 or bottom_err[n] > tol:
            bad = True
        exact = exact and ortho[n] <= exact_tol and bottom_err[n] == 0.0
    return bad, exact


def _rigid_errors(t: torch.Tensor):
    """For ``t (..., 4, 4)``: where every entry is finite, ``|R^T R - I|`` (max entry), ``det R`` and
    the last row's largest deviation from ``[0, 0, 0, 1]``, each ``(...)``: numpy arrays for a CPU
    tensor (compiled, :func:`_rigid_errors_kernel`: a few targets' checks then cost a microsecond,
    not torch's or numpy's per-operation overhead), else tensors on its device."""
    if t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64):
        a = t.detach().numpy()
        out = _rigid_errors_kernel(np.ascontiguousarray(a.reshape(-1, 4, 4)))
        return tuple(x.reshape(a.shape[:-2]) for x in out)
    finite = torch.isfinite(t).flatten(-2).all(-1)
    R = t[..., :3, :3]
    eye = torch.eye(3, dtype=t.dtype, device=t.device)
    ortho = (R.transpose(-1, -2) @ R - eye).abs().amax(dim=(-1, -2)).detach()
    det = torch.linalg.det(R).detach() if R.numel() else torch.ones(t.shape[:-2], dtype=t.dtype, device=t.device)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=t.dtype, device=t.device)
    bottom_err = (t[..., 3, :] - bottom).abs().amax(dim=-1).detach()
    return finite, ortho, det, bottom_err


@njit(cache=True, nogil=True)
def _rigid_errors_kernel(a):
    """:func:`_rigid_errors` of ``a (N, 4, 4)`` (float32 or float64), in float64: ``finite``,
    ``ortho``, ``det``, ``bottom_err`` ``(N,)`` (the last three meaningless where not finite)."""
    n_poses = a.shape[0]
    finite = np.empty(n_poses, dtype=np.bool_)
    ortho, det, bottom_err = np.empty(n_poses), np.empty(n_poses), np.empty(n_poses)
    for n in range(n_poses):
        ok = True
        for i in range(4):
            for j in range(4):
                ok = ok and math.isfinite(a[n, i, j])
        finite[n] = ok
        R = a[n].astype(np.float64)
        worst = 0.0
        for i in range(3):
            for j in range(3):
                dot = R[0, i] * R[0, j] + R[1, i] * R[1, j] + R[2, i] * R[2, j]
                worst = max(worst, abs(dot - (1.0 if i == j else 0.0)))
        ortho[n] = worst
        det[n] = (R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1])
                  - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
                  + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))
        bottom_err[n] = max(abs(R[3, 0]), abs(R[3, 1]), abs(R[3, 2]), abs(R[3, 3] - 1.0))
    return finite, ortho, det, bottom_err


def se3_interpolate(T0: torch.Tensor, T1: torch.Tensor, t: torch.Tensor | float, *, mode: str = "geodesic") -> torch.Tensor:
    """Poses ``(..., 4, 4)`` a fraction ``t`` of the way from ``T0`` to ``T1``.

    ``mode="geodesic"`` (Pinocchio's ``SE3.Interpolate``): ``T0 exp6(t log6(T0^-1 T1))``, the
    constant-twist (screw) motion; its origin moves on a straight line only when the rotation is
    constant. ``mode="straight"``: the origin moves on the straight line ``p0 + t (p1 - p0)`` and
    the rotation along its own geodesic ``R0 exp3(t log3(R0^T R1))`` (the two are equal when
    ``R0 == R1``).

    ``T0``, ``T1`` are ``(..., 4, 4)``; ``t`` a float or a tensor; all three broadcast against each
    other (``t`` over the batch dims ``...``). For K paths of W waypoints pass ``T0[:, None]``,
    ``T1[:, None]`` (``(K, 1, 4, 4)``) and ``t = torch.linspace(0, 1, W)``: the result is
    ``(K, W, 4, 4)``. ``t`` outside ``[0, 1]`` extrapolates along the same motion.
    """
    if mode not in ("geodesic", "straight"):
        raise InputError(f"mode: expected 'geodesic' or 'straight', got {mode!r}")
    t = torch.as_tensor(t, dtype=T0.dtype, device=T0.device)
    batch = torch.broadcast_shapes(T0.shape[:-2], T1.shape[:-2], t.shape)
    T0, T1, t = T0.expand(*batch, 4, 4), T1.expand(*batch, 4, 4), t.expand(batch)
    if mode == "geodesic":
        return T0 @ se3_exp(t[..., None] * se3_log(se3_inverse(T0) @ T1))
    R0 = T0[..., :3, :3]
    w = so3_log(R0.transpose(-1, -2) @ T1[..., :3, :3])
    p = T0[..., :3, 3] + t[..., None] * (T1[..., :3, 3] - T0[..., :3, 3])
    return _homogeneous(R0 @ so3_exp(t[..., None] * w), p)
