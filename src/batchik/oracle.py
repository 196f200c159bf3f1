"""Pinocchio, in float64, as the ground truth: the final refinement, the judge and collisions.

The verdict is computed on the robot's Pinocchio model (:class:`batchik.pinocchio_model.
PinocchioModel`: placements and Jacobians of the end frames in the base frame, the conversions of
``q``, geometry models); :class:`Oracle` keeps that model's methods and attributes as its own
(delegating), so that ``robot.oracle.fk(q)`` is ``robot.pinocchio.fk(q)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
import torch
from numba import njit

from .errors import InputError
from .pinocchio_model import PinocchioModel
from .tasks import FramesTask, FrameTask, frame_task, held_step
from .tasks.frame import PoseTask, PositionTask, pose_errors_jit

if TYPE_CHECKING:  # Robot.oracle builds the oracle: Robot for annotations only
    from .robots import Robot

__all__ = ["Oracle", "Judgement"]

_BROAD_PHASE_MIN = 2
"""Configurations of one world row from which :meth:`Oracle.collisions` judges through the broad
phase (its manager built once per row; a per-row world's one target a row keeps the pair loop)."""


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
    """The Pinocchio float64 verdict on the robot's chain: refinement, judging and collisions, on
    its Pinocchio model (:class:`batchik.pinocchio_model.PinocchioModel`), whose methods and
    attributes (``fk``, ``jacobian``, ``frames``, ``placement``, ``to_pinocchio``, ``model``,
    ``data``, ``oMbase``...) are the oracle's too.

    Args:
        robot: the robot; its URDF text, base, end frame and joint names are used.
        model: the robot's Pinocchio model to judge on (``robot.oracle`` shares ``robot.pinocchio``);
            default a model of its own (a private copy: its ``data`` is not shared).
    """

    def __init__(self, robot: Robot, model: PinocchioModel | None = None):
        if model is not None and model.robot is not robot:
            raise InputError(f"model: a Pinocchio model of {model.robot!r}, not of {robot!r}", argument="model")
        self.robot = robot
        self.pinocchio = PinocchioModel(robot) if model is None else model
        self.lower, self.upper = robot.limits64  # (the robot's read-only host copies)

    # The model's attributes, read through: one model, one Pinocchio Data, whoever computes into it.
    @property
    def model(self) -> pin.Model:
        """Pinocchio's ``Model`` of the whole URDF (:attr:`PinocchioModel.model`)."""
        return self.pinocchio.model

    @property
    def data(self) -> pin.Data:
        """The model's one ``Data`` (:attr:`PinocchioModel.data`)."""
        return self.pinocchio.data

    @property
    def oMbase(self) -> pin.SE3:
        """The base link's placement in the model's world (:attr:`PinocchioModel.oMbase`)."""
        return self.pinocchio.oMbase

    @property
    def frame_ids(self) -> list[int]:
        """The model's frame ids of ``robot.frames``."""
        return self.pinocchio.frame_ids

    @property
    def ee_id(self) -> int:
        """The model's frame id of the (first) end frame."""
        return self.pinocchio.ee_id

    @property
    def base_id(self) -> int:
        """The model's frame id of the base link."""
        return self.pinocchio.base_id

    def geometry_model(self, kind: str = "collision") -> pin.GeometryModel:
        """:meth:`PinocchioModel.geometry_model`: the URDF's collision or visual geometry on the model."""
        return self.pinocchio.geometry_model(kind)

    def _collision_geometry(self, task, row: int | None) -> tuple[pin.GeometryModel, pin.GeometryData]:
        """The collision model with the task's pairs: the checked link pairs' geometry pairs (with
        self-collision) and every robot geometry checked against the world (``geometry_world``: above
        a chain joint, a locked one too; every one for a floating base) against every obstacle of
        world row ``row``, except the links an obstacle allows (``World`` ``allowed_links``), coal's
        security margin set to the task's margin. Built once per model, world and row."""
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
            allowed = task.world.allowed_links(row)
            for name, shape, pose in task.world.coal_objects(row):
                gid = gm.addGeometryObject(pin.GeometryObject(f"world/{name}", 0, 0, self.oMbase * pose, shape))
                free_to_touch = task.model.allowed_geometry_links(allowed.get(name, ()))  # a floor under the soles
                for gi in range(n_robot):
                    # a static base's contact cannot change; an allowed one is no collision
                    if task.model.geometry_world[gi] and task.model.geometry_links[gi] not in free_to_touch:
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
            row_key = int(row) if task.world is not None else None
            gm, gd = self._collision_geometry(task, row_key)
            if gm.collisionPairs.__len__() == 0:
                continue
            at = np.nonzero(rows == row)[0]
            if not distances and len(at) >= _BROAD_PHASE_MIN:
                free[at] = ~self._collide_many(task, row_key, gm, gd, q[at])
                continue
            for b in at:
                qp = self.to_pinocchio(q[b])
                free[b] = not pin.computeCollisions(self.model, self.data, gm, gd, qp, True)
                if distances:
                    pin.computeDistances(self.model, self.data, gm, gd, qp)
                    dist[b] = min(r.min_distance for r in gd.distanceResults)
        return free, dist

    def _collide_many(self, task, row, gm: pin.GeometryModel, gd: pin.GeometryData, q: np.ndarray) -> np.ndarray:
        """``(n,)`` whether each of ``q (n, dof)`` collides on the pairs of ``gm`` (world row ``row``),
        :meth:`collisions`' verdict through Pinocchio's broad phase: coal's dynamic AABB tree over
        the geometries (each box inflated by its pairs' security margin) hands only the pairs whose
        boxes overlap to coal's exact test, the same test on the same requests (``gd``'s). Talos with
        self-collision, a floor and a table (985 pairs): ~0.3 ms a configuration against ~0.5-1 ms for
        every pair's own test, the verdict the same (tests/test_collision_speed.py). One manager per
        row, built in ~0.1 ms (a pool of them per thread copies every mesh: ~0.2 s)."""
        managers = self.__dict__.setdefault("_collision_cache", {})[
            (id(task.model), id(task.world), task.self_collision, task.margin)].setdefault("managers", {})
        manager = managers.get(row)
        if manager is None:
            manager = managers[row] = pin.BroadPhaseManager_DynamicAABBTreeCollisionManager(self.model, gm, gd)
        out = np.empty(len(q), dtype=bool)
        for b in range(len(q)):
            out[b] = pin.computeCollisions(self.model, self.data, manager, self.to_pinocchio(q[b]), True)
        return out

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

    # ----- the finish's worker processes -------------------------------------------------------
    def finish_pool(self):
        """The worker processes that share this robot's finish (:class:`batchik.solver.finish_pool.
        FinishPool`, each holding a copy of the robot and its own Pinocchio model): made on first
        use, its workers started as runs ask for them and kept for the next solves, closed by
        :meth:`close_finish_pool`, when this oracle is collected, or at exit."""
        pool = self.__dict__.get("_finish_pool")
        if pool is None or pool.closed:
            import weakref

            from .solver.finish_pool import FinishPool  # (on first use: most processes never start one)

            pool = self._finish_pool = FinishPool(self.robot)
            weakref.finalize(self, pool.close)
        return pool

    def close_finish_pool(self) -> None:
        """Stop the finish's worker processes, if any (a later parallel finish starts new ones)."""
        pool = self.__dict__.pop("_finish_pool", None)
        if pool is not None:
            pool.close()

    # ----- the model's conversions and kinematics (PinocchioModel's, delegated) -------------
    def to_pinocchio(self, q: np.ndarray) -> np.ndarray:
        """:meth:`PinocchioModel.to_pinocchio`: ``(dof,)`` one angle per variable -> Pinocchio's ``(nq,)``."""
        return self.pinocchio.to_pinocchio(q)

    def from_pinocchio(self, qp: np.ndarray) -> np.ndarray:
        """:meth:`PinocchioModel.from_pinocchio`: Pinocchio's ``(nq,)`` -> ``(dof,)``."""
        return self.pinocchio.from_pinocchio(qp)

    def fold(self, J: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        """:meth:`PinocchioModel.fold`: a model Jacobian ``(..., 6, nv)`` -> the variables' ``(..., 6, dof)``."""
        return self.pinocchio.fold(J, q)

    def placement(self, q: np.ndarray, jacobian: bool = False) -> tuple[pin.SE3, np.ndarray | None]:
        """:meth:`PinocchioModel.placement`: the end frame of one ``q (dof,)`` in the base frame and
        its LOCAL Jacobian ``(6, dof)`` if asked."""
        return self.pinocchio.placement(q, jacobian)

    def frames(self, q: np.ndarray, jacobian: bool = False):
        """:meth:`PinocchioModel.frames`: end-frame ``R``, ``p`` [m] and, if asked, ``J``
        (LOCAL_WORLD_ALIGNED, base-frame axes) of ``q (n, dof)``."""
        return self.pinocchio.frames(q, jacobian)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """:meth:`PinocchioModel.fk`: end-frame poses ``(..., 4, 4)`` (``(..., F, 4, 4)``) in the base frame."""
        return self.pinocchio.fk(q)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """:meth:`PinocchioModel.jacobian`: ``(..., 6, dof)`` (``(..., F, 6, dof)``), LOCAL_WORLD_ALIGNED."""
        return self.pinocchio.jacobian(q)

    def seed_library(self, size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`PinocchioModel.seed_library`: ``size`` configurations and their end frames."""
        return self.pinocchio.seed_library(size)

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
            rows_task = task.take(torch.as_tensor(rows))
            if getattr(rows_task, "extras", ()):  # (tasks on the whole robot: its configurations too)
                e, Je = rows_task.residual64(R, p, J, qx, self)
            else:
                e, Je = rows_task.residual64(R, p, J)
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
        if len(q) == 1 and not jacobian and self.robot.serial:
            # One configuration of one end frame: its placement alone, the same Pinocchio calls as
            # frames' on the same values, without the batch's arrays (a one-target solve's ~4 us).
            M, _ = self.placement(q[0])
            if type(task).judge in _POSE_JUDGES:  # the errors and the verdict in one compiled call
                pos_err, rot_err, within, ok = _pose_verdict_kernel(
                    task.numpy64("R"), task.numpy64("p"), M.homogeneous[None], np.ascontiguousarray(q),
                    self.lower, self.upper, float(pos_tol), -1.0 if rot_tol is None else float(rot_tol))
                return Judgement(pos_err=pos_err, rot_err=rot_err, within_limits=within, success=ok)
            R, p, J = np.ascontiguousarray(M.rotation[None]), M.translation[None], None
        else:
            R, p, J = self.frames(q, jacobian=jacobian)
        pos_err, rot_err = task.judge(R, p, q, self) if getattr(task, "extras", ()) else task.judge(R, p)
        if pos_err.ndim == 2:  # several frames: each within its own tolerances
            within = ((q >= self.lower) & (q <= self.upper)).all(-1)
            finite = np.isfinite(pos_err).all(-1) & np.isfinite(rot_err).all(-1)
            ok = (task.frame_score(pos_err, rot_err, pos_tol, rot_tol if rot_tol is not None else 1.0) <= 1) & within & finite
            return Judgement(pos_err=pos_err, rot_err=rot_err, within_limits=within, success=ok, jacobian=J)
        within, ok = _verdict_kernel(np.ascontiguousarray(q), self.lower, self.upper, pos_err, rot_err, float(pos_tol),
                                     -1.0 if rot_tol is None else float(rot_tol))
        return Judgement(pos_err=pos_err, rot_err=rot_err, within_limits=within, success=ok, jacobian=J)


_POSE_JUDGES = (PoseTask.judge, PositionTask.judge)
"""The judges whose errors are ``pose_errors_jit``'s (the one-row verdict's compiled call)."""


@njit(cache=True, nogil=True)
def _pose_verdict_kernel(R_t, p_t, H, q, lower, upper, pos_tol, rot_tol):
    """:meth:`Oracle.judge` of a pose or position task at placements ``H (N, 4, 4)`` (Pinocchio's
    homogeneous matrices, one conversion each): ``pos_err``, ``rot_err`` (``pose_errors_jit``, as the
    task's judge) and ``within``, ``success`` (:func:`_verdict_kernel`), the same functions in one call."""
    pos_err, rot_err = pose_errors_jit(R_t, p_t, H[:, :3, :3], H[:, :3, 3])
    within, ok = _verdict_kernel(q, lower, upper, pos_err, rot_err, pos_tol, rot_tol)
    return pos_err, rot_err, within, ok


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
