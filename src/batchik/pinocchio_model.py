"""The Pinocchio float64 model of a :class:`~batchik.robots.Robot`: placements and Jacobians of its
end frames, configuration conversions, geometry models and the seed library.

The model is of the robot's whole URDF, every joint that is not on the robot's base-to-end chain
held at its neutral value; the chain's joints are found by name and read and written through index
maps (``buildReducedModel`` is not used: it fails on URDFs where a link and a joint share a name,
as in the SO-ARM100). Continuous joints, which Pinocchio stores as ``(cos, sin)`` (``nq = 2``,
``nv = 1``), are converted here: callers only ever see one angle per joint.

Locked and mimic joints: the model is built as Pinocchio's plain URDF parser does by default
(``mimic=False``), a mimic follower being an independent joint. ``to_pinocchio`` writes every
chain joint from ``robot.expand(q)`` in float64 (locked values and followers included) and the
off-chain leaders from ``q``; Jacobians are folded onto the variables with
:meth:`PinocchioModel.fold`.

Poses are expressed in the robot's base link: ``baseMf = oMbase^-1 oMf``, where ``oMbase`` is
constant because no joint above the base is a variable.

Several frames and a floating base: with ``robot.frame_dim`` the placements and Jacobians of every
end frame come from one Pinocchio pass (``R (n, F, 3, 3)``, ``J (n, F, 6, dof)``). A floating
robot's model has Pinocchio's free-flyer root joint; for its ``solver_robot`` the variables start
with the base's position and rotation vector ``w``, written as the free flyer's ``[x, y, z, qx,
qy, qz, qw]``, and the free flyer's columns (its velocity is in the root's local axes) are turned
into those coordinates' columns: ``J_v R^T`` for the position, ``J_w Jexp3(w)`` for ``w``
(Pinocchio's right Jacobian of ``exp3``). The user's floating robot has its base at the origin.

The verdict on top of this model (the polish, the judge, collisions) is :mod:`batchik.oracle`'s.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
import torch
from numba import njit

from .errors import InputError, RobotError
from .registry import example_robot_data_dir

if TYPE_CHECKING:  # Robot.pinocchio builds the model: Robot for annotations only
    from .robots import Robot

__all__ = ["PinocchioModel", "mesh_package_dirs", "free_flyer_quaternions"]


def mesh_package_dirs(urdf_path: Path | None) -> list[str]:
    """Folders ``package://`` mesh paths are resolved against (Pinocchio's ``package_dirs``):
    example-robot-data's ``share`` folder (its URDFs say ``package://example-robot-data/robots/...``)
    and, for a URDF file, the folders above it (``package://my_robot/meshes/...`` beside
    ``my_robot/urdf/x.urdf``)."""
    dirs = [str(example_robot_data_dir().parent.parent)]
    if urdf_path is not None:
        p = Path(urdf_path).resolve().parent
        dirs += [str(p), str(p.parent), str(p.parent.parent)]
    return dirs


@njit(cache=True, nogil=True)
def free_flyer_quaternions(w: np.ndarray) -> np.ndarray:
    """Pinocchio's free-flyer quaternions ``[qx, qy, qz, qw] (n, 4)`` of rotation vectors ``w (n, 3)``
    [rad] (C-contiguous): ``(sin(t/2) w / t, cos(t/2))``, ``t = |w|`` (``sin(t/2) / t``'s series below
    0.01 rad, where the quotient loses digits); ``qw >= 0`` for ``t <= pi``, as
    ``kinematics.base_pose7``'s. Compiled: one row in ~1 us (numpy's dozen operations took 20)."""
    out = np.empty((w.shape[0], 4))
    for i in range(w.shape[0]):
        w0, w1, w2 = w[i, 0], w[i, 1], w[i, 2]
        t2 = w0 * w0 + w1 * w1 + w2 * w2
        t = math.sqrt(t2)
        half = 0.5 - t2 / 48 + t2 * t2 / 3840 if t2 < 1e-4 else math.sin(t / 2) / t
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = w0 * half, w1 * half, w2 * half, math.cos(t / 2)
    return out


class PinocchioModel:
    """Pinocchio float64 model of the robot's URDF, with the robot's chain as the only variables.

    Args:
        robot: the robot; its URDF text, base, end frames and joint names are used.

    Attributes:
        robot: that robot.
        model, data: Pinocchio's ``Model`` of the whole URDF (a free flyer at the root for a
            floating base) and its one ``Data`` (every method here computes into it).
        oMbase: the base link's placement in the model's world at the reference configuration
            (constant: no variable is above the base).
        frame_ids: the model's frame ids of ``robot.frames``; ``ee_id`` the first, ``base_id``
            the base link's.
    """

    def __init__(self, robot: Robot):
        self.robot = robot
        # The full model with joints off the chain held at neutral: the same kinematics as a
        # reduced model, without buildReducedModel's trouble with links named like joints.
        self.model = (pin.buildModelFromXML(robot.urdf_xml, pin.JointModelFreeFlyer()) if robot.floating
                      else pin.buildModelFromXML(robot.urdf_xml))
        self.data = self.model.createData()
        self._nb = 6 if robot.base_coordinates else 0  # the floating base's coordinates, in front
        self._frame_dim = robot.frame_dim
        joint_names = robot.joint_names[self._nb:]
        src = robot.source or robot
        self._map = src.chain_map.double().cpu().numpy()  # (n_chain, dof), float64 exactly
        self._offset = src.chain_offset.double().cpu().numpy()
        # (A floating base's solver robot without a lock or a mimic: its joints are the chain's as they are.)
        self._plain_map = robot.chain_is_identity or (
            self._map.shape[0] == self._map.shape[1] and np.array_equal(self._map, np.eye(len(self._map)))
            and not self._offset.any())
        # Written joints: the chain's, then the variables off the chain (leaders of chain followers).
        self._off_chain = np.array([i for i, n in enumerate(joint_names) if n not in robot.chain_joint_names],
                                   dtype=int)
        written = [*robot.chain_joint_names, *(joint_names[i] for i in self._off_chain)]
        idx_q, idx_v, unbounded = [], [], []
        for name in written:
            if not self.model.existJointName(name):
                raise RobotError(f"robot: Pinocchio's model of {robot.name} lacks the joint {name!r}")
            joint = self.model.joints[self.model.getJointId(name)]
            if joint.nv != 1 or joint.nq not in (1, 2):
                raise RobotError(f"robot: joint {name!r} has nq={joint.nq}, nv={joint.nv} in Pinocchio")
            idx_q.append(joint.idx_q)
            idx_v.append(joint.idx_v)
            unbounded.append(joint.nq == 2)
        n_chain = len(robot.chain_joint_names)
        pos = {n: k for k, n in enumerate(written)}
        self._var_at = np.array([pos[n] for n in joint_names], dtype=int)  # variable -> written joint
        self._idx_q = np.array(idx_q)
        self._idx_v = np.array(idx_v)[:n_chain]  # the chain's velocity columns
        self._unbounded = np.array(unbounded, dtype=bool)
        self._plain = ~self._unbounded
        self._iq_plain = self._idx_q[self._plain]
        self._iq_cos = self._idx_q[self._unbounded]
        self._n_unbounded = int(self._unbounded.sum())
        # (Integer positions: numpy's boolean-mask indexing is dearer.) Rows of Pinocchio's q are
        # gathered from [written values, cos, sin of the continuous ones, neutral q] (:meth:`_written`):
        # one take, not numpy's fancy assignments (a one-target judge's conversion 8 -> 3 us).
        n_w, nu = len(written), self._n_unbounded
        self._at_plain, self._at_unbounded = np.flatnonzero(self._plain), np.flatnonzero(self._unbounded)
        self._iq_sin = self._iq_cos + 1
        self._gather = n_w + 2 * nu + np.arange(self.model.nq)
        self._gather[self._iq_plain] = self._at_plain
        self._gather[self._iq_cos] = n_w + np.arange(nu)
        self._gather[self._iq_sin] = n_w + nu + np.arange(nu)
        # The variables are Pinocchio's first q and v coordinates (a plain arm, perhaps with fingers
        # after it: most robots): slices instead of index arrays; no mapping at all when they are all.
        plain_arm = not self._nb and self._plain_map and not self._n_unbounded and len(self._off_chain) == 0
        self._q_slice = (slice(0, robot.dof) if plain_arm and np.array_equal(self._iq_plain, np.arange(robot.dof))
                         else None)
        self._q_is_pinocchio = self._q_slice is not None and self.model.nq == robot.dof
        self._v_slice = (slice(0, n_chain) if not self._nb and np.array_equal(self._idx_v, np.arange(n_chain))
                         else self._idx_v)
        self._v_is_pinocchio = not self._nb and self._plain_map and self.model.nv == n_chain and isinstance(
            self._v_slice, slice)
        for link in (robot.base, *robot.frames):
            if not self.model.existFrame(link, pin.BODY):
                raise RobotError(f"robot: Pinocchio's model of {robot.name} has no link frame {link!r}")
        self.frame_ids = [self.model.getFrameId(f, pin.BODY) for f in robot.frames]
        self.ee_id = self.frame_ids[0]
        self.base_id = self.model.getFrameId(robot.base, pin.BODY)
        self._q_ref = pin.neutral(self.model)
        pin.forwardKinematics(self.model, self.data, self._q_ref)
        pin.updateFramePlacements(self.model, self.data)
        self.oMbase = self.data.oMf[self.base_id].copy()
        above_base = set(self.model.supports[self.model.frames[self.base_id].parentJoint])
        for i in self._off_chain:  # writing it would move the base, which is held constant
            if self.model.getJointId(joint_names[i]) in above_base:
                raise RobotError(f"robot: the mimic leader {joint_names[i]!r} is above the base {robot.base!r}")
        self._Rbase_t = self.oMbase.rotation.T.copy()
        self._base_is_world = bool(np.array_equal(self._Rbase_t, np.eye(3)))
        self._base_at_origin = self.oMbase.isIdentity()  # placements need no change of frame
        self._libraries: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        self._geometry_models: dict[str, pin.GeometryModel] = {}

    def geometry_model(self, kind: str = "collision") -> pin.GeometryModel:
        """Pinocchio's ``GeometryModel`` of the URDF's ``"collision"`` or ``"visual"`` geometry on
        this model (its frames and joints), mesh paths resolved to files on this machine
        (:func:`mesh_package_dirs`); built once per kind."""
        cache = self._geometry_models
        if kind not in cache:
            gtype = {"collision": pin.GeometryType.COLLISION, "visual": pin.GeometryType.VISUAL}[kind]
            try:
                cache[kind] = pin.buildGeomFromUrdfString(
                    self.model, self.robot.urdf_xml, gtype, package_dirs=mesh_package_dirs(self.robot.urdf_path)
                )
            except (RuntimeError, ValueError) as exc:  # a mesh that cannot be found or read
                raise InputError(
                    f"robot: cannot build the {kind} model of {self.robot.name}: {exc}".replace("\n", " "),
                    argument="robot",
                ) from exc
        return cache[kind]

    # ----- configuration conversion -------------------------------------------------------
    def to_pinocchio(self, q: np.ndarray) -> np.ndarray:
        """``(dof,)`` one angle per variable -> Pinocchio's ``(nq,)`` (``cos, sin`` for continuous):
        every chain joint from ``expand(q)`` (float64), the off-chain leaders from ``q``; a floating
        base's coordinates as the free flyer's ``[x, y, z, qx, qy, qz, qw]``."""
        q = np.asarray(q, dtype=np.float64)
        if self._q_is_pinocchio:
            return np.ascontiguousarray(q)
        if not self._nb and self._plain_map and self._q_slice is None:
            # (one compiled call: numpy's copy, takes, fancy writes and trig cost a one-target judge
            # of an arm with continuous joints ~15 us; the C library's cos and sin, as numpy's)
            return _to_pinocchio_kernel(q, self._q_ref, self._iq_plain, self._at_plain, self._iq_cos, self._iq_sin,
                                        self._at_unbounded)
        out = self._q_ref.copy()
        if self._q_slice is not None:
            out[self._q_slice] = q
            return out
        if self._nb:
            out[:3] = q[:3]
            out[3:7] = free_flyer_quaternions(np.ascontiguousarray(q[None, 3:6]))[0]
            q = q[6:]
        if not self._plain_map:
            q = np.concatenate([self._map @ q + self._offset, q[self._off_chain]])
        out[self._iq_plain] = q.take(self._at_plain)
        if self._n_unbounded:
            qc = q.take(self._at_unbounded)
            out[self._iq_cos] = np.cos(qc)
            out[self._iq_sin] = np.sin(qc)
        return out

    def to_pinocchio_rows(self, q: np.ndarray) -> np.ndarray:
        """:meth:`to_pinocchio` of every row of ``q (n, dof)`` at once, ``(n, nq)``: the same values
        (element by element), in a few array operations (a Python call per row was half of the judge
        of 10,000 Talos answers)."""
        q = np.asarray(q, dtype=np.float64)
        if self._q_is_pinocchio:
            return np.ascontiguousarray(q)
        if self._q_slice is None:
            joints = q[:, self._nb:] if self._nb else q
            if not self._plain_map:  # (a mimic map has one leader a row: the product's sums are exact in any order)
                joints = np.concatenate([joints @ self._map.T + self._offset, joints[:, self._off_chain]], axis=1)
            out = self._written(joints)
            if self._nb:
                out[:, :3] = q[:, :3]
                out[:, 3:7] = free_flyer_quaternions(np.ascontiguousarray(q[:, 3:6]))
            return out
        out = np.repeat(self._q_ref[None], len(q), axis=0)
        out[:, self._q_slice] = q
        return out

    def _written(self, q: np.ndarray) -> np.ndarray:
        """Pinocchio's ``(n, nq)`` from the written joints' values ``q (n, n_written)`` (float64):
        a plain joint's value, a continuous joint's ``cos, sin``, the neutral value elsewhere."""
        n, n_w = q.shape
        nu = self._n_unbounded
        ext = np.empty((n, n_w + 2 * nu + len(self._q_ref)))
        ext[:, :n_w] = q
        if nu:
            qc = q.take(self._at_unbounded, axis=1)
            np.cos(qc, out=ext[:, n_w:n_w + nu])
            np.sin(qc, out=ext[:, n_w + nu:n_w + 2 * nu])
        ext[:, n_w + 2 * nu:] = self._q_ref
        return ext.take(self._gather, axis=1)

    def from_pinocchio(self, qp: np.ndarray) -> np.ndarray:
        """Pinocchio's ``(nq,)`` -> ``(dof,)`` one angle per variable (read from its own joint)."""
        joints = np.array(
            [math.atan2(qp[iq + 1], qp[iq]) if unb else qp[iq]
             for iq, unb in zip(self._idx_q[self._var_at], self._unbounded[self._var_at])]
        )
        if not self._nb:
            return joints
        R = pin.Quaternion(np.asarray(qp[3:7], dtype=np.float64)).normalized().matrix()
        return np.concatenate([qp[:3], pin.log3(R), joints])

    def fold(self, J: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        """A model Jacobian ``(..., 6, nv)`` -> the variables' ``(..., 6, dof)``: ``J[:, chain] @ chain_map``
        in float64 (the chain's columns, when nothing is locked or mimicked); a floating base's
        columns in front, turned into its coordinates' at ``q`` (see the module docstring)."""
        if self._v_is_pinocchio:
            return J  # (the caller's array: Pinocchio's own is copied before it is folded)
        Jc = J[..., self._v_slice]
        Jc = Jc if self._plain_map else Jc @ self._map
        if not self._nb:
            return Jc
        w = np.asarray(q[3:6], dtype=np.float64)
        return np.concatenate([J[..., :3] @ pin.exp3(w).T, J[..., 3:6] @ pin.Jexp3(w), Jc], axis=-1)

    # ----- kinematics -----------------------------------------------------------------------
    def placement(self, q: np.ndarray, jacobian: bool = False) -> tuple[pin.SE3, np.ndarray | None]:
        """The end frame of one configuration ``q (dof,)`` of a single-frame, fixed-base robot: its
        placement in the base frame (a ``pin.SE3``) and, if asked, its Jacobian ``(6, dof)`` in the
        LOCAL frame (end-frame axes, ``[v; w]``). The per-target solver's one call per iteration."""
        qp = self.to_pinocchio(q)
        if jacobian:
            pin.computeJointJacobians(self.model, self.data, qp)
        else:
            pin.forwardKinematics(self.model, self.data, qp)
        M = pin.updateFramePlacement(self.model, self.data, self.ee_id)
        if not self._base_at_origin:
            M = self.oMbase.actInv(M)
        if not jacobian:
            return M, None
        # (Pinocchio returns a model of one velocity's Jacobian as a (6,) vector: reshaped to (6, 1).)
        return M, self.fold(pin.getFrameJacobian(self.model, self.data, self.ee_id, pin.LOCAL).reshape(6, -1), q)

    def frames(self, q: np.ndarray, jacobian: bool = False):
        """End-frame rotations ``R (n, 3, 3)``, positions ``p (n, 3)`` [m] in the base frame and, if
        asked, Jacobians ``J (n, 6, dof)`` (LOCAL_WORLD_ALIGNED, base-frame axes) of ``q (n, dof)``,
        float64 numpy: one Pinocchio pass per configuration. With ``robot.frame_dim``: every end
        frame, ``R (n, F, 3, 3)``, ``p (n, F, 3)``, ``J (n, F, 6, dof)``."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, self.robot.dof)
        # Computed as (n, F, ...); F squeezed without frame_dim, except for a floating base's solver
        # robot, whose solves always carry it.
        n, F = len(q), len(self.frame_ids)
        H = np.empty((n, F, 4, 4))
        J = np.empty((n, F, 6, self.robot.dof)) if jacobian else None
        Jf = np.empty((F, 6, self.model.nv))
        qps = self.to_pinocchio_rows(q)  # (a row at a time, the conversion was up to 2/3 of the judge)
        fk, place, model, data = pin.forwardKinematics, pin.updateFramePlacement, self.model, self.data  # (bound once)
        at_origin = self._base_at_origin
        if not jacobian and at_origin and F == 1:  # the judge's pass of one frame: no frame loop, no checks
            fid, H1 = self.frame_ids[0], H[:, 0]  # (10,000 Panda rows: 14 ms, against 17 ms in the loop below)
            for b, qp in enumerate(qps):
                fk(model, data, qp)
                H1[b] = place(model, data, fid).homogeneous
        else:
            for b, qp in enumerate(qps):
                if jacobian:
                    pin.computeJointJacobians(model, data, qp)
                else:
                    fk(model, data, qp)
                Hb = H[b]
                for f, fid in enumerate(self.frame_ids):
                    m = place(model, data, fid)
                    if not at_origin:
                        m = self.oMbase.actInv(m)
                    Hb[f] = m.homogeneous  # (one conversion: .rotation and .translation were 2/3 of the loop)
                    if jacobian:
                        Jf[f] = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED).reshape(6, -1)
                if jacobian:  # every frame's columns folded at once
                    J[b] = self.fold(Jf, q[b])
        R, p = np.ascontiguousarray(H[:, :, :3, :3]), np.ascontiguousarray(H[:, :, :3, 3])
        if jacobian and not self._base_is_world:
            J = np.concatenate([self._Rbase_t @ J[:, :, :3], self._Rbase_t @ J[:, :, 3:]], axis=2)
        if not self._frame_dim and not self._nb:  # the user's view of one frame; the solver's keeps F
            return R[:, 0], p[:, 0], None if J is None else J[:, 0]
        return R, p, J

    def fk(self, q: np.ndarray) -> np.ndarray:
        """End-frame poses ``(..., 4, 4)`` (``(..., F, 4, 4)`` for several frames) in the base frame
        for ``q (..., dof)``, float64."""
        q = np.asarray(q, dtype=np.float64)
        R, p, _ = self.frames(q)
        out = np.zeros((*p.shape[:-1], 4, 4))
        out[..., :3, :3], out[..., :3, 3], out[..., 3, 3] = R, p, 1.0
        return out.reshape(*q.shape[:-1], *out.shape[1:])

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Jacobians ``(..., 6, dof)`` (``(..., F, 6, dof)``) in LOCAL_WORLD_ALIGNED with base-frame
        axes, float64."""
        q = np.asarray(q, dtype=np.float64)
        _, _, J = self.frames(q, jacobian=True)
        return J.reshape(*q.shape[:-1], *J.shape[1:])

    def seed_library(self, size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``size`` configurations drawn uniformly in the robot's sampling bounds (once per model,
        from a fixed seed) and their end frames: ``q (size, dof)``, positions ``(size, 3)`` [m] and
        rotations flattened ``(size, 9)`` (row-major) in the base frame, float64 CPU tensors. The
        per-target solver looks its first seeds up here instead of drawing and evaluating a library
        every call."""
        if size not in self._libraries:
            lo, hi = (np.asarray(b.double().cpu()) for b in self.robot.sampling_bounds())
            q = np.random.default_rng(0).uniform(lo, hi, size=(size, self.robot.dof))
            T = torch.from_numpy(self.fk(q))
            self._libraries[size] = (torch.from_numpy(q), T[:, :3, 3].contiguous(), T[:, :3, :3].reshape(size, 9))
        return self._libraries[size]


@njit(cache=True, nogil=True)
def _to_pinocchio_kernel(q, q_ref, iq_plain, at_plain, iq_cos, iq_sin, at_unbounded):
    """:meth:`PinocchioModel.to_pinocchio` of one configuration ``q (dof,)`` of a fixed-base robot whose
    variables are its written joints (no mimic map): the neutral ``q_ref (nq,)`` with each plain
    joint's value at ``iq_plain`` and each continuous joint's ``cos, sin`` at ``iq_cos``, ``iq_sin``."""
    out = q_ref.copy()
    for k in range(iq_plain.shape[0]):
        out[iq_plain[k]] = q[at_plain[k]]
    for k in range(at_unbounded.shape[0]):
        x = q[at_unbounded[k]]
        out[iq_cos[k]] = math.cos(x)
        out[iq_sin[k]] = math.sin(x)
    return out
