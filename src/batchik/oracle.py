"""Pinocchio, in float64, as the ground truth: FK, Jacobians, final refinement and judging.

The oracle builds a Pinocchio model of the robot's whole URDF and holds every joint that is not
on the robot's base-to-end chain at its neutral value; the chain's joints are found by name and
read and written through index maps (``buildReducedModel`` is not used: it fails on URDFs where
a link and a joint share a name, as in the SO-ARM100). Continuous joints, which Pinocchio stores as ``(cos, sin)``
(``nq = 2``, ``nv = 1``), are converted here: callers only ever see one angle per joint.

Locked and mimic joints: the model is built as Pinocchio's plain URDF parser does by default
(``mimic=False``), a mimic follower being an independent joint. ``to_pinocchio`` writes every
chain joint from ``robot.expand(q)`` in float64 (locked values and followers included) and the
off-chain leaders from ``q``; Jacobians are folded onto the variables with :meth:`Oracle.fold`.

Poses are expressed in the robot's base link: ``baseMf = oMbase^-1 oMf``, where ``oMbase`` is
constant because no joint above the base is a variable.

Several frames and a floating base: with ``robot.frame_dim`` the placements and Jacobians of every
end frame come from one Pinocchio pass (``R (n, F, 3, 3)``, ``J (n, F, 6, dof)``). A floating
robot's model has Pinocchio's free-flyer root joint; for its ``solver_robot`` the variables start
with the base's position and rotation vector ``w``, written as the free flyer's ``[x, y, z, qx,
qy, qz, qw]``, and the free flyer's columns (its velocity is in the root's local axes) are turned
into those coordinates' columns: ``J_v R^T`` for the position, ``J_w Jexp3(w)`` for ``w``
(Pinocchio's right Jacobian of ``exp3``). The user's floating robot has its base at the origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
import torch
from numba import njit

from .errors import InputError, RobotError
from .loading import mesh_package_dirs
from .tasks import FramesTask, FrameTask, frame_task, held_step

if TYPE_CHECKING:  # Robot.oracle builds the oracle: Robot for annotations only
    from .robots import Robot

__all__ = ["Oracle", "Judgement"]


@dataclass(frozen=True)
class Judgement:
    """Pinocchio float64 verdict on ``B`` configurations against ``B`` targets.

    Attributes:
        pos_err: ``(B,)`` ``|p - p_target|`` [m] (for a box: the largest excess of the position
            outside it, see ``batchik.tasks.BoundsTask``).
        rot_err: ``(B,)`` ``|log3(R_target^T R)|`` [rad] (for other target kinds, the kind's rotation
            error: the axis angle of a free axis, the excess outside a box).
        within_limits: ``(B,)`` every joint inside ``[lower, upper]``.
        success: ``(B,)`` ``pos_err <= pos_tol`` and ``rot_err <= rot_tol`` (ignored when
            ``rot_tol`` is ``None``: position-only) and within limits (and collision-free, where
            collisions are judged).
        collision_free: ``(B,)`` no checked pair of the real collision geometry closer than the
            margin (coal), or ``None`` when collisions were not judged.
        min_distance: ``(B,)`` [m] the smallest distance over the checked pairs (negative or 0 when
            in contact), or ``None`` when not asked.
        jacobian: ``(B, 6, dof)`` (``(B, F, 6, dof)``) the end frames' Jacobians at the judged
            configurations (:meth:`Oracle.jacobian`'s), or ``None`` when not asked.
    """

    pos_err: np.ndarray
    rot_err: np.ndarray
    within_limits: np.ndarray
    success: np.ndarray
    collision_free: np.ndarray | None = None
    min_distance: np.ndarray | None = None
    jacobian: np.ndarray | None = None


class Oracle:
    """Pinocchio float64 model of the robot's URDF, with the robot's chain as the only variables.

    Args:
        robot: the robot; its URDF text, base, end frame and joint names are used.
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
        self._plain_map = robot.chain_is_identity
        self._map = src.chain_map.double().cpu().numpy()  # (n_chain, dof), float64 exactly
        self._offset = src.chain_offset.double().cpu().numpy()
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
        self.lower, self.upper = robot.limits64  # (the robot's read-only host copies)
        self._Rbase_t = self.oMbase.rotation.T.copy()
        self._base_is_world = bool(np.array_equal(self._Rbase_t, np.eye(3)))
        self._base_at_origin = self.oMbase.isIdentity()  # placements need no change of frame
        self._libraries: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def geometry_model(self, kind: str = "collision") -> pin.GeometryModel:
        """Pinocchio's ``GeometryModel`` of the URDF's ``"collision"`` or ``"visual"`` geometry on
        this oracle's model (its frames and joints), mesh paths resolved to files on this machine
        (:func:`batchik.loading.mesh_package_dirs`); built once per kind."""
        cache = self.__dict__.setdefault("_geometry_models", {})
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

    def _collision_geometry(self, task, row: int | None) -> tuple[pin.GeometryModel, pin.GeometryData]:
        """The collision model with the task's pairs: the checked link pairs' geometry pairs (with
        self-collision) and every robot geometry checked against the world (``geometry_world``: above
        a chain joint, a locked one too) against every obstacle of world row ``row``,
        coal's security margin set to the task's margin. Built once per model, world and row."""
        cache = self.__dict__.setdefault("_collision_cache", {})
        key = (id(task.model), id(task.world), task.self_collision, task.margin)
        if key not in cache:
            if len(cache) >= 4:  # a few tasks at a time: the oldest goes
                cache.pop(next(iter(cache)))
            cache[key] = {"kept": (task.model, task.world), "rows": {}}  # kept: their ids stay unique
        rows = cache[key]["rows"]
        if row in rows:
            return rows[row]
        gm = self.geometry_model("collision").copy()
        n_robot = gm.ngeoms
        if task.self_collision:
            by_link: dict[str, list[int]] = {}
            for gi, link in enumerate(task.model.geometry_links):
                by_link.setdefault(link, []).append(gi)
            for a, b in task.model.link_pairs:
                for ga in by_link.get(a, ()):
                    for gb in by_link.get(b, ()):
                        gm.addCollisionPair(pin.CollisionPair(ga, gb))
        n_self = len(gm.collisionPairs)
        if task.world is not None and row is not None:
            for name, shape, pose in task.world.coal_objects(row):
                gid = gm.addGeometryObject(pin.GeometryObject(f"world/{name}", 0, 0, self.oMbase * pose, shape))
                for gi in range(n_robot):
                    if task.model.geometry_world[gi]:  # a static base's contact cannot change
                        gm.addCollisionPair(pin.CollisionPair(gi, gid))
        gd = gm.createData()
        for k, req in enumerate(gd.collisionRequests):  # the margin is a clearance from obstacles
            req.security_margin = task.margin if k >= n_self else 0.0
        rows[row] = (gm, gd)  # one per world row (the robot's meshes are shared, not copied)
        return gm, gd

    def collisions(self, q: np.ndarray, task, distances: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """Whether each of ``q (n, dof)`` is collision-free on the URDF's real collision geometry
        (Pinocchio + coal), for the ``n`` problems of a :class:`batchik.tasks.CollisionTask`: its
        model's link pairs (with self-collision: in contact counts), its world row's obstacles (closer
        than the task's margin counts: coal's ``security_margin``). With ``distances``, also the smallest
        distance [m] over the checked pairs (coal's; a penetration gives 0 or less).

        Returns ``collision_free (n,)`` bool and ``min_distance (n,)`` or ``None``.
        """
        q = np.asarray(q, dtype=np.float64).reshape(-1, self.robot.dof)
        if len(q) != task.rows:
            raise InputError(f"q: {len(q)} configurations for {task.rows} problems", argument="q")
        rows = task.world_rows64() if task.world is not None else np.zeros(len(q), dtype=int)
        free = np.ones(len(q), dtype=bool)
        dist = np.full(len(q), np.inf) if distances else None
        for row in np.unique(rows):
            gm, gd = self._collision_geometry(task, int(row) if task.world is not None else None)
            if gm.collisionPairs.__len__() == 0:
                continue
            for b in np.nonzero(rows == row)[0]:
                qp = self.to_pinocchio(q[b])
                free[b] = not pin.computeCollisions(self.model, self.data, gm, gd, qp, True)
                if distances:
                    pin.computeDistances(self.model, self.data, gm, gd, qp)
                    dist[b] = min(r.min_distance for r in gd.distanceResults)
        return free, dist

    def held_contacts(self, task) -> tuple[np.ndarray, tuple[str, ...]]:
        """The problems of a :class:`batchik.tasks.CollisionTask` that no configuration makes clear: a
        link that no variable moves but a locked joint holds (``CollisionModel.held_geometry``)
        touches an obstacle of their world row (closer than the margin, as :meth:`collisions` judges).

        Returns ``blocked (N,)`` bool and the names of those links (sorted); nothing blocked without
        a world or such links (then without a coal call)."""
        blocked = np.zeros(task.rows, dtype=bool)
        held = set(task.model.held_geometry)
        if task.world is None or not held:
            return blocked, ()
        rows = task.world_rows64()
        n_robot = self.geometry_model("collision").ngeoms
        qp = self.to_pinocchio(self.robot.neutral().detach().double().cpu().numpy())  # any q: those links are static
        links = set()
        for row in np.unique(rows):
            gm, gd = self._collision_geometry(task, int(row))
            pin.updateGeometryPlacements(self.model, self.data, gm, gd, qp)
            for k, pair in enumerate(gm.collisionPairs):
                if pair.first in held and pair.second >= n_robot and pin.computeCollision(gm, gd, k):
                    links.add(task.model.geometry_links[pair.first])
                    blocked[rows == row] = True
        return blocked, tuple(sorted(links))

    # ----- configuration conversion -------------------------------------------------------
    def to_pinocchio(self, q: np.ndarray) -> np.ndarray:
        """``(dof,)`` one angle per variable -> Pinocchio's ``(nq,)`` (``cos, sin`` for continuous):
        every chain joint from ``expand(q)`` (float64), the off-chain leaders from ``q``; a floating
        base's coordinates as the free flyer's ``[x, y, z, qx, qy, qz, qw]``."""
        q = np.asarray(q, dtype=np.float64)
        if self._q_is_pinocchio:
            return np.ascontiguousarray(q)
        out = self._q_ref.copy()
        if self._q_slice is not None:
            out[self._q_slice] = q
            return out
        if self._nb:
            out[:3] = q[:3]
            out[3:7] = pin.Quaternion(pin.exp3(q[3:6])).coeffs()
            q = q[6:]
        if not self._plain_map:
            q = np.concatenate([self._map @ q + self._offset, q[self._off_chain]])
        out[self._iq_plain] = q[self._plain]
        if self._n_unbounded:
            qc = q[self._unbounded]
            out[self._iq_cos] = np.cos(qc)
            out[self._iq_cos + 1] = np.sin(qc)
        return out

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
        R, p = np.empty((n, F, 3, 3)), np.empty((n, F, 3))
        J = np.empty((n, F, 6, self.robot.dof)) if jacobian else None
        Jf = np.empty((F, 6, self.model.nv))
        for b in range(n):
            qp = self.to_pinocchio(q[b])
            if jacobian:
                pin.computeJointJacobians(self.model, self.data, qp)
            else:
                pin.forwardKinematics(self.model, self.data, qp)
            for f, fid in enumerate(self.frame_ids):
                m = pin.updateFramePlacement(self.model, self.data, fid)
                if not self._base_at_origin:
                    m = self.oMbase.actInv(m)
                R[b, f], p[b, f] = m.rotation, m.translation
                if jacobian:
                    Jf[f] = pin.getFrameJacobian(self.model, self.data, fid, pin.LOCAL_WORLD_ALIGNED).reshape(6, -1)
            if jacobian:  # every frame's columns folded at once
                J[b] = self.fold(Jf, q[b])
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
        """``size`` configurations drawn uniformly in the robot's sampling bounds (once per oracle,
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

    # ----- refinement and judging -------------------------------------------------------------
    def task(self, targets: np.ndarray | FrameTask, rot_weight: float = 1.0, pos_weight: float = 1.0) -> FrameTask:
        """``targets`` as a float64 CPU frame task: a task is converted, ``(B, 4, 4)`` poses become a
        full-pose task (position only when ``rot_weight == 0``)."""
        if isinstance(targets, (FrameTask, FramesTask)):
            return targets.to(torch.float64, "cpu")
        T = torch.as_tensor(np.asarray(targets, dtype=np.float64).reshape(-1, 4, 4))
        return frame_task(T, pos_weight=pos_weight, rot_weight=rot_weight)

    def refine(
        self,
        q: np.ndarray,
        targets: np.ndarray | FrameTask,
        *,
        pos_weight: float = 1.0,
        rot_weight: float = 1.0,
        max_iters: int = 8,
        tol: float = 1e-10,
        damping: float = 1e-12,
    ) -> np.ndarray:
        """Polish ``q (B, dof)`` on ``targets`` with float64 damped Gauss-Newton on Pinocchio's kinematics.

        ``targets`` is a frame task (``batchik.tasks``, B targets: its float64 mirror
        ``FrameTask.residual64`` of the batched solver's residual and Jacobian, on Pinocchio's
        placements and Jacobians) or
        ``(B, 4, 4)`` poses for a full-pose task weighted by ``pos_weight``, ``rot_weight``. Joints on
        a limit that a step would push out are held (exact active set), every iterate is clamped
        into the limits and a step is kept only if it lowers the error (halved up to 4 times), so the
        result is never worse than ``q``. Returns the refined ``(B, dof)``.
        """
        q = np.array(q, dtype=np.float64, copy=True).reshape(-1, self.robot.dof)
        task = self.task(targets, rot_weight=rot_weight, pos_weight=pos_weight)
        if len(q) != task.rows:
            raise InputError(f"q: {len(q)} configurations for {task.rows} targets", argument="q")
        lo, hi = torch.tensor(self.lower), torch.tensor(self.upper)  # (copies: the limits are read-only)
        n, dof = q.shape

        def evaluate(rows: np.ndarray, qx: np.ndarray, jac: bool):
            R, p, J = self.frames(qx, jacobian=jac)
            e, Je = task.take(torch.as_tensor(rows)).residual64(R, p, J)
            cost = (e * e).sum(-1)
            return e, Je, np.where(np.isfinite(cost), cost, np.inf)

        active = np.arange(n)
        err, Jac, cost = evaluate(active, q, True)
        for _ in range(max_iters):
            keep = cost[active] > tol * tol
            active = active[keep]
            if len(active) == 0:
                break
            err_a, J_a = err[active], Jac[active]
            dq = held_step(
                torch.as_tensor(J_a), torch.as_tensor(err_a), torch.full((len(active),), damping, dtype=torch.float64),
                torch.as_tensor(q[active]), lo, hi, rounds=dof,
            ).numpy()
            dq = np.where(np.isfinite(dq), dq, 0.0)
            moved = np.zeros(len(active), dtype=bool)
            for _ in range(4):  # backtracking: Newton steps near a solution are accepted at once
                todo = np.nonzero(~moved)[0]
                if len(todo) == 0:
                    break
                rows = active[todo]
                q_new = np.clip(q[rows] + dq[todo], self.lower, self.upper)
                e_new, _, c_new = evaluate(rows, q_new, False)
                better = c_new < cost[rows]
                b = rows[better]
                q[b], err[b], cost[b] = q_new[better], e_new[better], c_new[better]
                moved[todo[better]] = True
                dq[~moved] *= 0.5
            active = active[moved]  # a target no step improves is as good as it gets
            again = active[cost[active] > tol * tol]
            if len(again):
                _, Jac[again], _ = evaluate(again, q[again], True)
        return q

    def judge(
        self,
        q: np.ndarray,
        targets: np.ndarray | FrameTask,
        pos_tol: float,
        rot_tol: float | None,
        jacobian: bool = False,
    ) -> Judgement:
        """Pinocchio float64 errors and success of ``q (B, dof)`` against ``targets``.

        ``targets``: a frame task (its kind's errors, ``FrameTask.judge``, computed from Pinocchio's
        placements) or ``(B, 4, 4)`` poses (full pose). ``rot_tol=None`` judges position only.
        Limits are checked exactly (no tolerance). ``jacobian``: also return the Jacobians at ``q``
        (from the same Pinocchio pass).
        """
        q = np.asarray(q, dtype=np.float64).reshape(-1, self.robot.dof)
        task = self.task(targets)
        if len(q) != task.rows:
            raise InputError(f"q: {len(q)} configurations for {task.rows} targets", argument="q")
        R, p, J = self.frames(q, jacobian=jacobian)
        pos_err, rot_err = task.judge(R, p)
        if pos_err.ndim == 2:  # several frames: each within its own tolerances
            within = ((q >= self.lower) & (q <= self.upper)).all(-1)
            finite = np.isfinite(pos_err).all(-1) & np.isfinite(rot_err).all(-1)
            ok = (task.frame_score(pos_err, rot_err, pos_tol, rot_tol if rot_tol is not None else 1.0) <= 1) & within & finite
            return Judgement(pos_err=pos_err, rot_err=rot_err, within_limits=within, success=ok, jacobian=J)
        within, ok = _verdict_kernel(np.ascontiguousarray(q), self.lower, self.upper, pos_err, rot_err, float(pos_tol),
                                     -1.0 if rot_tol is None else float(rot_tol))
        return Judgement(pos_err=pos_err, rot_err=rot_err, within_limits=within, success=ok, jacobian=J)


@njit(cache=True, nogil=True)
def _verdict_kernel(q, lower, upper, pos_err, rot_err, pos_tol, rot_tol):
    """One end frame's verdict (:meth:`Oracle.judge`): ``within (B,)``, every joint of ``q (B, dof)``
    inside ``[lower, upper]`` exactly, and ``success (B,)``, within and ``pos_err <= pos_tol`` and
    (where ``rot_tol >= 0``; negative: position only) ``rot_err <= rot_tol``; a NaN error fails (its
    comparisons are False). Compiled: a few targets' verdict costs a microsecond, not numpy's ~6
    operations."""
    n_rows = q.shape[0]
    within, ok = np.empty(n_rows, dtype=np.bool_), np.empty(n_rows, dtype=np.bool_)
    for b in range(n_rows):
        inside = True
        for j in range(q.shape[1]):
            inside = inside and lower[j] <= q[b, j] <= upper[j]
        within[b] = inside
        ok[b] = inside and pos_err[b] <= pos_tol and (rot_tol < 0 or rot_err[b] <= rot_tol)
    return within, ok
