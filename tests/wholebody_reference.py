"""An independent float64 judge and target generator for multi-frame (whole-body) IK.

Built on Pinocchio and numpy only, from the URDF file, without importing ``batchik`` (so it can
judge it). A robot is a kinematic tree with ``F`` end frames and, optionally, a floating base.

    model = reference_model(urdf, floating)                    # cached by (path, floating)
    x = to_pinocchio_q(model, joint_names, q, base_pose)       # (nq,) Pinocchio configuration
    T = frame_poses(urdf, floating, frames, joint_names, q, base_pose)          # (N, F, 4, 4)
    J = frame_jacobians(urdf, floating, frames, joint_names, q, base_pose)      # (N, F, 6, dof)
    pos_err, rot_err = reference_errors(urdf, floating, frames, joint_names, q, base_pose, targets)
    ok = within_limits(urdf, floating, joint_names, q)                          # (N,) bool
    q, base_pose, targets = reachable_targets(urdf, floating, frames, joint_names, n, seed)

Conventions:

* ``joint_names`` (the caller's variables, e.g. ``robot.joint_names``) are mapped by name with
  ``model.getJointId`` / ``model.joints[id].idx_q``; a name the model lacks is refused
  (``ValueError`` naming it). Revolute and prismatic joints take one value; continuous joints
  (Pinocchio ``nq = 2``) take one angle, written as ``(cos, sin)``.
* Every joint not named stays at ``pin.neutral`` (0 for revolute/prismatic, angle 0 for
  continuous), except a URDF mimic follower (``<mimic>`` on a movable joint) whose leader is named
  and which is not named itself: it is written ``multiplier * leader + offset`` (URDF semantics;
  the model is built with Pinocchio's default ``mimic=False``, where a follower is an ordinary
  joint). This applies to models built by :func:`reference_model` only.
* Floating base: the model's root joint is ``pin.JointModelFreeFlyer()`` (``root_joint``) and
  ``base_pose = [x, y, z, qx, qy, qz, qw]`` is the world pose of the URDF's root link, written to
  ``q[:7]`` (the quaternion is normalised; one off unit norm by more than 1e-6 is refused).
  ``base_pose=None`` on a floating model means the identity. Frame poses are in the world frame.
* Fixed base: poses are in the URDF root link's frame. For a fixed-base URDF model that is
  Pinocchio's world: the root link is a BODY frame on the universe joint with identity placement
  (checked when the model is built; a ``RuntimeError`` otherwise). With a free flyer the root link
  is a BODY frame on ``root_joint`` with identity placement (also checked), so ``base_pose`` is the
  root link's pose.
* A frame name is looked up as a BODY frame (a URDF link) first, then as any frame.
* Errors: ``pos_err = |p - p_t|`` [m], ``rot_err = |log3(R_t^T R)|`` [rad] (``pinocchio.log3``).
* Limits: ``model.lowerPositionLimit`` / ``upperPositionLimit`` at each named joint's ``idx_q``,
  compared exactly (``lo <= q <= hi``); continuous joints are always inside.
* Sampling (:func:`reachable_targets`): ``rng = numpy.random.default_rng(seed)``; first
  ``q = rng.uniform(lo, hi, (n, dof))`` (continuous joints in ``[-pi, pi]``), then, when floating,
  the base position ``rng.uniform(-base_box, base_box, (n, 3)) + BASE_OFFSET`` (``BASE_OFFSET`` is
  zero) and the orientation ``rng.standard_normal((n, 4))`` normalised (uniform on the unit
  quaternions, i.e. uniform on SO(3)) with its sign chosen so that ``qw >= 0``.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

__all__ = [
    "BASE_OFFSET",
    "reference_model",
    "to_pinocchio_q",
    "frame_poses",
    "frame_jacobians",
    "reference_errors",
    "within_limits",
    "reference_success",
    "reachable_targets",
]

BASE_OFFSET = np.zeros(3)
"""Added to the sampled base positions of :func:`reachable_targets` (zero: the box is centred on
the world origin)."""


@dataclass(frozen=True)
class _Info:
    root_link: str
    mimic: dict[str, tuple[str, float, float]]  # follower -> (leader, multiplier, offset)


_MODELS: dict[tuple[str, bool], pin.Model] = {}
_INFO: dict[int, tuple[pin.Model, _Info]] = {}  # id(model) -> (model kept alive, info)


def _key(urdf_path: str | Path, floating: bool) -> tuple[str, bool]:
    return str(Path(urdf_path).resolve()), bool(floating)


def _parse_urdf(path: str) -> _Info:
    root = ET.parse(path).getroot()
    links = [link.get("name") for link in root.findall("link")]
    children = set()
    mimic = {}
    for j in root.findall("joint"):
        children.add(j.find("child").get("link"))
        m = j.find("mimic")
        if m is not None and j.get("type") != "fixed":
            mimic[j.get("name")] = (m.get("joint"), float(m.get("multiplier", 1.0)), float(m.get("offset", 0.0)))
    roots = [name for name in links if name not in children]
    if len(roots) != 1:
        raise ValueError(f"{path}: expected one root link, found {roots}")
    return _Info(roots[0], mimic)


def reference_model(urdf_path: str | Path, floating: bool) -> pin.Model:
    """Pinocchio model of the whole URDF (every joint), with a free-flyer root when ``floating``.

    Cached by (resolved path, floating): do not modify the returned model."""
    key = _key(urdf_path, floating)
    model = _MODELS.get(key)
    if model is not None:
        return model
    path = key[0]
    info = _parse_urdf(path)
    model = pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer()) if floating else pin.buildModelFromUrdf(path)
    if not model.existFrame(info.root_link, pin.BODY):
        raise RuntimeError(f"{path}: Pinocchio has no BODY frame for the root link {info.root_link!r}")
    fr = model.frames[model.getFrameId(info.root_link, pin.BODY)]
    expected_joint = 1 if floating else 0
    if fr.parentJoint != expected_joint or not np.array_equal(fr.placement.homogeneous, np.eye(4)):
        raise RuntimeError(
            f"{path}: root link {info.root_link!r} is not at identity on joint {expected_joint} "
            f"(joint {fr.parentJoint}, placement\n{fr.placement})"
        )
    if floating and model.joints[1].shortname() != "JointModelFreeFlyer":
        raise RuntimeError(f"{path}: joint 1 is {model.joints[1].shortname()}, not a free flyer")
    _MODELS[key] = model
    _INFO[id(model)] = (model, info)
    return model


def _is_floating(model: pin.Model) -> bool:
    return model.njoints > 1 and model.joints[1].shortname() == "JointModelFreeFlyer"


def _joint(model: pin.Model, name: str):
    if name in ("universe",) or not model.existJointName(name):
        raise ValueError(f"joint {name!r} is not in the model")
    jm = model.joints[model.getJointId(name)]
    if jm.nq not in (1, 2) or jm.nv != 1:
        raise ValueError(f"joint {name!r} ({jm.shortname()}, nq={jm.nq}) is not a one-variable joint")
    return jm


def _set_joint(x: np.ndarray, jm, value: float) -> None:
    if jm.nq == 1:
        x[jm.idx_q] = value
    else:  # continuous: (cos, sin)
        x[jm.idx_q] = math.cos(value)
        x[jm.idx_q + 1] = math.sin(value)


def to_pinocchio_q(model: pin.Model, joint_names: Sequence[str], q: np.ndarray,
                   base_pose: np.ndarray | None) -> np.ndarray:
    """The ``(nq,)`` Pinocchio configuration for the ``(dof,)`` values ``q`` of ``joint_names``
    (see the module's conventions for unnamed joints, mimic followers and the base)."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (len(joint_names),):
        raise ValueError(f"q has shape {q.shape}, expected ({len(joint_names)},)")
    x = pin.neutral(model).copy()
    floating = _is_floating(model)
    if base_pose is not None:
        if not floating:
            raise ValueError("base_pose given for a fixed-base model")
        b = np.asarray(base_pose, dtype=np.float64)
        if b.shape != (7,):
            raise ValueError(f"base_pose has shape {b.shape}, expected (7,)")
        norm = np.linalg.norm(b[3:])
        if abs(norm - 1.0) > 1e-6:
            raise ValueError(f"base_pose quaternion has norm {norm}, not 1")
        x[:3] = b[:3]
        x[3:7] = b[3:] / norm
    named = {}
    for name, value in zip(joint_names, q):
        if name in named:
            raise ValueError(f"joint {name!r} is named twice")
        named[name] = float(value)
        _set_joint(x, _joint(model, name), float(value))
    entry = _INFO.get(id(model))
    if entry is not None and entry[0] is model:
        for follower, (leader, mult, off) in entry[1].mimic.items():
            if follower not in named and leader in named and model.existJointName(follower):
                _set_joint(x, _joint(model, follower), mult * named[leader] + off)
    return x


def _frame_ids(model: pin.Model, frames: Sequence[str]) -> list[int]:
    ids = []
    for f in frames:
        if model.existFrame(f, pin.BODY):
            ids.append(model.getFrameId(f, pin.BODY))
        elif model.existFrame(f):
            ids.append(model.getFrameId(f))
        else:
            raise ValueError(f"frame {f!r} is not in the model")
    return ids


def _batch(q, base_pose, dof: int, floating: bool):
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != dof:
        raise ValueError(f"q has shape {q.shape}, expected (N, {dof})")
    if base_pose is not None:
        if not floating:
            raise ValueError("base_pose given for a fixed-base robot")
        base_pose = np.asarray(base_pose, dtype=np.float64)
        if base_pose.shape != (q.shape[0], 7):
            raise ValueError(f"base_pose has shape {base_pose.shape}, expected ({q.shape[0]}, 7)")
    return q, base_pose


def frame_poses(urdf_path, floating: bool, frames: Sequence[str], joint_names: Sequence[str],
                q: np.ndarray, base_pose: np.ndarray | None) -> np.ndarray:
    """``(N, F, 4, 4)`` homogeneous poses of ``frames`` (world frame when floating, root link frame
    for a fixed base) for ``q`` ``(N, dof)`` and ``base_pose`` ``(N, 7)`` or ``None``."""
    model = reference_model(urdf_path, floating)
    q, base_pose = _batch(q, base_pose, len(joint_names), floating)
    ids = _frame_ids(model, frames)
    data = model.createData()
    out = np.empty((q.shape[0], len(ids), 4, 4))
    for i in range(q.shape[0]):
        x = to_pinocchio_q(model, joint_names, q[i], None if base_pose is None else base_pose[i])
        pin.forwardKinematics(model, data, x)
        for k, fid in enumerate(ids):
            out[i, k] = pin.updateFramePlacement(model, data, fid).homogeneous
    return out


def frame_jacobians(urdf_path, floating: bool, frames: Sequence[str], joint_names: Sequence[str],
                    q: np.ndarray, base_pose: np.ndarray | None) -> np.ndarray:
    """``(N, F, 6, dof)`` Pinocchio's ``LOCAL_WORLD_ALIGNED`` Jacobians of ``frames`` (rows ``[v; w]``)
    with respect to ``joint_names`` (columns by ``idx_v``; the base held; a mimic follower's column,
    times its multiplier, added to its named leader's)."""
    model = reference_model(urdf_path, floating)
    q, base_pose = _batch(q, base_pose, len(joint_names), floating)
    ids = _frame_ids(model, frames)
    cols = [_joint(model, name).idx_v for name in joint_names]
    entry = _INFO.get(id(model))
    folded = []  # (follower's idx_v, leader's column, multiplier)
    if entry is not None and entry[0] is model:
        for follower, (leader, mult, _) in entry[1].mimic.items():
            if follower not in joint_names and leader in joint_names and model.existJointName(follower):
                folded.append((_joint(model, follower).idx_v, list(joint_names).index(leader), mult))
    data = model.createData()
    out = np.empty((q.shape[0], len(ids), 6, len(joint_names)))
    for i in range(q.shape[0]):
        x = to_pinocchio_q(model, joint_names, q[i], None if base_pose is None else base_pose[i])
        pin.computeJointJacobians(model, data, x)
        pin.updateFramePlacements(model, data)
        for k, fid in enumerate(ids):
            J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
            out[i, k] = J[:, cols]
            for v, j, mult in folded:
                out[i, k, :, j] += mult * J[:, v]
    return out


def reference_errors(urdf_path, floating: bool, frames: Sequence[str], joint_names: Sequence[str],
                     q: np.ndarray, base_pose: np.ndarray | None, targets: np.ndarray):
    """``(pos_err, rot_err)``, each ``(N, F)``: ``|p - p_t|`` [m] and ``|log3(R_t^T R)|`` [rad]."""
    poses = frame_poses(urdf_path, floating, frames, joint_names, q, base_pose)
    targets = np.asarray(targets, dtype=np.float64)
    if targets.shape != poses.shape:
        raise ValueError(f"targets have shape {targets.shape}, expected {poses.shape}")
    pos_err = np.linalg.norm(poses[..., :3, 3] - targets[..., :3, 3], axis=-1)
    rot_err = np.empty(pos_err.shape)
    for i in range(poses.shape[0]):
        for k in range(poses.shape[1]):
            R_err = targets[i, k, :3, :3].T @ poses[i, k, :3, :3]
            rot_err[i, k] = np.linalg.norm(pin.log3(R_err))
    return pos_err, rot_err


def _limits(model: pin.Model, joint_names: Sequence[str]):
    lo, hi, cont = [], [], []
    for name in joint_names:
        jm = _joint(model, name)
        c = jm.nq == 2
        cont.append(c)
        lo.append(-math.pi if c else float(model.lowerPositionLimit[jm.idx_q]))
        hi.append(math.pi if c else float(model.upperPositionLimit[jm.idx_q]))
    return np.array(lo), np.array(hi), np.array(cont, dtype=bool)


def within_limits(urdf_path, floating: bool, joint_names: Sequence[str], q: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: every named joint within Pinocchio's position limits (exact comparison;
    continuous joints always inside)."""
    model = reference_model(urdf_path, floating)
    q, _ = _batch(q, None, len(joint_names), floating)
    lo, hi, cont = _limits(model, joint_names)
    inside = ((q >= lo) & (q <= hi)) | cont
    return inside.all(axis=1)


def reference_success(urdf_path, floating: bool, frames: Sequence[str], joint_names: Sequence[str],
                      q: np.ndarray, base_pose: np.ndarray | None, targets: np.ndarray, pos_tol: float = 1e-5,
                      rot_tol: float | None = 1e-4):
    """``(ok (N,), pos_err (N, F), rot_err (N, F))``: every frame within ``pos_tol`` [m] and
    ``rot_tol`` [rad] (``None``: position only) and every named joint inside its limits."""
    pe, re = reference_errors(urdf_path, floating, frames, joint_names, q, base_pose, targets)
    ok = (pe <= pos_tol).all(1) & within_limits(urdf_path, floating, joint_names, q)
    if rot_tol is not None:
        ok &= (re <= rot_tol).all(1)
    return ok, pe, re


def reachable_targets(urdf_path, floating: bool, frames: Sequence[str], joint_names: Sequence[str],
                      n: int, seed: int = 0, base_box: float = 0.5):
    """``(q (n, dof), base_pose (n, 7) or None, targets (n, F, 4, 4))``: random configurations
    inside the limits and the frame poses they reach (sampling order in the module docstring)."""
    model = reference_model(urdf_path, floating)
    lo, hi, _ = _limits(model, joint_names)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        bad = [j for j, a, b in zip(joint_names, lo, hi) if not (np.isfinite(a) and np.isfinite(b))]
        raise ValueError(f"joints without finite limits: {bad}")
    rng = np.random.default_rng(seed)
    q = rng.uniform(lo, hi, (n, len(joint_names)))
    base_pose = None
    if floating:
        pos = rng.uniform(-base_box, base_box, (n, 3)) + BASE_OFFSET
        quat = rng.standard_normal((n, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        quat[quat[:, 3] < 0] *= -1.0
        base_pose = np.concatenate([pos, quat], axis=1)
    targets = frame_poses(urdf_path, floating, frames, joint_names, q, base_pose)
    return q, base_pose, targets
