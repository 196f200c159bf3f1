"""3D views of a robot and its targets in a web viewer (meshcat, through Pinocchio's MeshcatVisualizer).

Needs the ``viz`` extra (``pip install batchik[viz]``: meshcat); ``import batchik`` does not import
it, and the functions here import it on first use.

The scene is Pinocchio's world (the URDF's root link) with the robot's real meshes, resolved from
the URDF's ``package://`` paths under example-robot-data's share folder (and the URDF's own folder).
Targets are poses in the robot's base frame, as everywhere in batchik, and are drawn at
``oMbase @ target`` so that they sit where the end frame reaches them. Joints that are not on the
robot's chain (the other arm, a head, fingers) are drawn at Pinocchio's neutral configuration, as
its Pinocchio model (``robot.pinocchio``) holds them.

Several end frames and a floating base (``load_robot(ee=[...])``, ``robot.floating``): targets are
``(B, F, 4, 4)`` / ``(B, F, 7)``, one marker per frame and row. A floating robot is drawn on its
free flyer at ``base_pose (K, 7)`` ``[x, y, z, qx, qy, qz, qw]`` (or ``(K, 4, 4)``), the root
link's pose in the world (``IKResult.base_pose``), and its targets are world poses. ``show(q)``
of a floating robot needs ``base_pose``: a configuration without it is half an answer (pass
``[0, 0, 0, 0, 0, 0, 1]`` for the origin); ``view(robot)`` without ``q`` draws the middle of the
limits at the origin.

>>> viewer = batchik.viz.view(robot, res.q[:3], targets=T[:3], success=res.success[:3])
>>> viewer = batchik.viz.view(talos, res, targets=T)   # an IKResult: its q, base_pose and success
>>> viewer.show_world(world)                  # obstacles (batchik.World), semi-transparent
>>> viewer.save_html("scene.html")          # a standalone page, the scene embedded
>>> viewer.notebook()                        # the same page inline in a Jupyter cell
>>> viewer = batchik.viz.view_retarget("g1", out, clip_motion, offset=1.0)  # a RetargetResult, animated
...                                            # beside the human's keypoints (Viewer.show_keypoints)
"""

from __future__ import annotations

import html
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import torch

from .checks import check_base_pose, check_bool, check_int, check_number, check_poses
from .errors import InputError, InputTypeError
from .lie import matrix_to_pose7
from .robots import Robot

__all__ = ["Viewer", "view", "view_retarget", "visual_model", "screenshot", "find_browser", "SUCCESS_COLOR",
           "FAILURE_COLOR", "TARGET_COLOR", "OBSTACLE_COLOR", "KEYPOINT_COLOR"]

SUCCESS_COLOR = 0x2CA02C  # targets judged solved
FAILURE_COLOR = 0xD62728  # targets judged failed
TARGET_COLOR = 0x1F77B4  # targets without a verdict
OBSTACLE_COLOR = 0xFF7F0E  # world obstacles (drawn semi-transparent)
KEYPOINT_COLOR = 0x9467BD  # a human motion's keypoints and segments

_ROOT = "batchik"  # every node this module draws lives under this one


def _require_meshcat():
    try:
        import meshcat  # noqa: F401
        from pinocchio.visualize import MeshcatVisualizer  # noqa: F401
    except ImportError as exc:  # the optional extra is missing
        raise ImportError("batchik.viz needs meshcat: pip install 'batchik[viz]'") from exc


def visual_model(robot: Robot):
    """Pinocchio ``GeometryModel`` of the robot's visual meshes, for its Pinocchio model.

    Built with ``pinocchio.buildGeomFromUrdfString`` on ``robot.urdf_xml`` so that its frames are
    those of ``robot.pinocchio.model``; mesh paths are absolute files on this machine.
    """
    return robot.pinocchio.geometry_model("visual")


def _as_q(robot: Robot, q, name: str = "q") -> np.ndarray:
    """``q`` as float64 ``(K, dof)`` (a single ``(dof,)`` is ``K = 1``), checked."""
    if isinstance(q, torch.Tensor):
        q = q.detach().double().cpu().numpy()
    try:
        arr = np.asarray(q, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(f"{name}: expected a (dof,) or (K, dof) array of numbers, got {type(q).__name__}") from exc
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != robot.dof:
        raise InputError(f"{name}: expected shape ({robot.dof},) or (K, {robot.dof}) for {robot.name}, got {np.shape(q)}")
    if not np.isfinite(arr).all():
        raise InputError(f"{name}: has non-finite values")
    return arr


def _as_success(success, n: int, frames: int | None = None) -> np.ndarray | None:
    """``success`` as a bool ``(n,)``; with ``frames``, ``(n,)`` (one verdict per row) or
    ``(n, frames)`` (one per frame), returned as ``(n, frames)``."""
    if success is None:
        return None
    if isinstance(success, torch.Tensor):
        success = success.detach().cpu().numpy()
    arr = np.asarray(success)
    if frames is None:
        if arr.shape != (n,) or arr.dtype != np.bool_:
            raise InputError(f"success: expected a ({n},) bool array (one verdict per target), "
                             f"got {arr.dtype} {arr.shape}")
        return arr
    if arr.shape not in ((n,), (n, frames)) or arr.dtype != np.bool_:
        raise InputError(f"success: expected a ({n},) bool array (one verdict per row of targets) or ({n}, {frames}) "
                         f"(one per frame), got {arr.dtype} {arr.shape}")
    return np.broadcast_to(arr[:, None], (n, frames)) if arr.ndim == 1 else arr


def _as_base(robot: Robot, base_pose, k: int, name: str = "base_pose", q_name: str = "q") -> np.ndarray | None:
    """``base_pose`` of a floating robot as float64 ``(k, 7)`` ``[x, y, z, qx, qy, qz, qw]`` (the
    quaternion normalised, as Pinocchio's free flyer takes it, ``qw >= 0``); one pose is used for every row.
    ``None`` for a fixed base (which refuses a ``base_pose``)."""
    if not robot.floating and base_pose is None:
        return None
    if base_pose is None:
        raise InputError(
            f"{name}: {robot.name} has a floating base: pass its pose with {q_name}, (K, 7) [x, y, z, qx, qy, qz, qw] "
            f"or (K, 4, 4) in the world (IKResult.base_pose), or [0, 0, 0, 0, 0, 0, 1] for the origin", argument=name,
        )
    if isinstance(base_pose, torch.Tensor):
        base_pose = base_pose.detach().cpu()
    return matrix_to_pose7(check_base_pose(name, base_pose, robot, (k,)).cpu()).numpy()  # qw >= 0, as IKResult's


def _as_keypoints(positions, name: str, *, frames: bool) -> np.ndarray:
    """``positions`` as finite float64 ``(T, J, 3)`` (``frames``) or ``(J, 3)``, checked."""
    if isinstance(positions, torch.Tensor):
        positions = positions.detach().double().cpu().numpy()
    try:
        arr = np.asarray(positions, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputTypeError(f"{name}: expected an array of numbers, got {type(positions).__name__}",
                             argument=name) from None
    want = "(T, J, 3)" if frames else "(J, 3)"
    if arr.ndim != (3 if frames else 2) or arr.shape[-1] != 3 or 0 in arr.shape:
        raise InputError(f"{name}: expected shape {want} with J >= 1, got {arr.shape}", argument=name)
    if not np.isfinite(arr).all():
        raise InputError(f"{name}: has non-finite values", argument=name)
    return arr


def _as_parents(parents, n: int) -> tuple[int, ...] | None:
    """``parents`` as ``n`` indices in ``[-1, n)`` (-1: a root), or None."""
    if parents is None:
        return None
    try:
        out = tuple(int(i) for i in parents)
    except (TypeError, ValueError):
        raise InputTypeError(f"parents: expected {n} integers (-1 for a root), got {type(parents).__name__}",
                             argument="parents") from None
    if len(out) != n or any(not -1 <= i < n for i in out) or any(i == j for j, i in enumerate(out)):
        raise InputError(f"parents: expected {n} indices in [-1, {n - 1}], none its own, got {out}", argument="parents")
    return out


def _keypoint_transforms(p: np.ndarray, parents: tuple[int, ...] | None) -> dict[str, tuple[np.ndarray, float]]:
    """``{node: ((4, 4) placement, length)}`` of keypoints ``p (J, 3)``: ``points/<j>`` at each
    keypoint (length 1), ``segments/<j>`` at the middle of keypoint ``j`` and its parent, its y axis
    (meshcat's cylinder's) along the segment, the segment's length [m] (the y scale of a unit cylinder)."""
    out = {}
    for j, pj in enumerate(p):
        T = np.eye(4)
        T[:3, 3] = pj
        out[f"points/{j}"] = (T, 1.0)
    for j, a in enumerate(parents or ()):
        if a < 0:
            continue
        d = p[a] - p[j]
        length = float(np.linalg.norm(d))
        y = d / length if length > 1e-12 else np.array([0.0, 1.0, 0.0])
        helper = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
        x = np.cross(y, helper)
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, np.cross(x, y)], axis=1)
        T[:3, 3] = (p[j] + p[a]) / 2
        out[f"segments/{j}"] = (T, max(length, 1e-6))
    return out


class Viewer:
    """A meshcat scene of one robot: configurations, target markers and animations.

    A viewer owns a meshcat server process when it started one (``close()`` or leaving a ``with``
    block ends it; it also ends with the Python process). Drawing methods return the viewer, so
    calls chain: ``Viewer(robot).show(q).show_targets(T).save_html("scene.html")``.

    Args:
        robot: the robot to draw (its URDF, chain and Pinocchio model).
        zmq_url: a running ``meshcat-server``'s address; ``None`` starts a local server
            (127.0.0.1, free ports) as a subprocess.
    """

    def __init__(self, robot: Robot, *, zmq_url: str | None = None):
        if not isinstance(robot, Robot):
            raise InputTypeError(f"robot: expected a batchik Robot (from load_robot), got {type(robot).__name__}")
        _require_meshcat()
        import meshcat

        self.robot = robot
        self._visual_model = visual_model(robot)
        self._copies: list = []  # one Pinocchio MeshcatVisualizer per robot drawn
        self._q = np.zeros((0, robot.dof))
        self._qp = np.zeros((0, robot.pinocchio.model.nq))  # the drawn configurations, Pinocchio's (K, nq)
        self._target_points = np.zeros((0, 3))
        self._keypoints = np.zeros((0, 3))  # the keypoints drawn (J, 3), world [m]
        self._parents: tuple[int, ...] | None = None
        self._extra_points = np.zeros((0, 3))  # the camera keeps these in view too: an animation's path
        self._obstacles: dict[str, np.ndarray] = {}
        self.visualizer = meshcat.Visualizer(zmq_url=zmq_url)  # prints the URL, as meshcat does
        self._owns_server = zmq_url is None
        self.visualizer[_ROOT].delete()

    # ----- drawing ------------------------------------------------------------------------
    def _pinocchio_q(self, qs: np.ndarray, base: np.ndarray | None) -> np.ndarray:
        """Pinocchio's ``(K, nq)`` of ``qs (K, dof)``, a floating base's free flyer set to ``base (K, 7)``."""
        qp = np.stack([self.robot.pinocchio.to_pinocchio(qk) for qk in qs])
        if base is not None:
            qp[:, :7] = base  # the user's robot holds its free flyer at the origin: write the pose drawn
        return qp

    def show(self, q, *, base_pose=None, max_robots: int = 16) -> Viewer:
        """Draw the robot at ``q (dof,)``, or one copy per row of ``q (K, dof)`` [rad, m].

        A floating robot also needs ``base_pose (K, 7)`` ``[x, y, z, qx, qy, qz, qw]`` or
        ``(K, 4, 4)`` (one ``(7,)`` / ``(4, 4)`` for every row): the root link's pose in the
        world, as ``IKResult.base_pose``; a fixed-base robot refuses one.
        Replaces the configurations drawn before. Each copy carries every visual mesh, so ``K``
        is capped at ``max_robots`` (the page grows by the meshes' size per copy).
        """
        from pinocchio.visualize import MeshcatVisualizer

        qs = _as_q(self.robot, q)
        if not 1 <= len(qs) <= max_robots:
            raise InputError(f"q: expected 1 to max_robots={max_robots} configurations, got {len(qs)}")
        qp = self._pinocchio_q(qs, _as_base(self.robot, base_pose, len(qs)))
        pm = self.robot.pinocchio
        while len(self._copies) < len(qs):
            copy = MeshcatVisualizer(pm.model, None, self._visual_model)
            copy.initViewer(viewer=self.visualizer)
            copy.loadViewerModel(rootNodeName=f"{_ROOT}/robots/{len(self._copies)}")
            self._copies.append(copy)
        while len(self._copies) > len(qs):
            self._copies.pop()
            self.visualizer[f"{_ROOT}/robots/{len(self._copies)}"].delete()
        for copy, qpk in zip(self._copies, qp):
            copy.display(qpk)
        self._q, self._qp = qs, qp
        self._frame_camera()
        return self

    def show_targets(
        self,
        targets,
        success=None,
        *,
        max_axes: int = 32,
        axis_length: float = 0.05,
        point_size: float = 0.02,
    ) -> Viewer:
        """Draw target poses ``(B, 4, 4)`` or ``(B, 7)`` (base frame) as markers.

        Every target is a point, green where ``success (B,)`` is True, red where False, blue
        without a verdict; the first ``max_axes`` targets also get a triad of their axes (x red,
        y green, z blue) of ``axis_length`` [m]. Replaces the targets drawn before.

        A robot of several frames takes ``(B, F, 4, 4)`` / ``(B, F, 7)`` (one ``(F, 4, 4)`` is
        ``B = 1``), frames in ``robot.frames`` order (world poses for a floating base): a point
        per frame and row, coloured by ``success (B,)`` (the row's verdict) or ``(B, F)`` (each
        frame's), and the first ``max_axes`` rows' frames get triads (``axes/<row>/<frame index>``).
        """
        import meshcat.geometry as mg

        if isinstance(targets, torch.Tensor):
            targets = targets.detach().cpu()
        F = self.robot.n_frames if self.robot.frame_dim else None
        if F is None:
            poses = check_poses("targets", targets, dims=("B",), single=True).cpu().numpy()
            if poses.ndim == 2:
                poses = poses[None]
        else:
            shape = tuple(np.shape(targets))
            one = shape in ((F, 4, 4), (F, 7))  # one row of F poses
            poses = check_poses("targets", targets, dims=("F",) if one else ("B", "F")).cpu().numpy()
            if one:
                poses = poses[None]
            if poses.shape[1] != F:
                raise InputError(f"targets: expected {F} frames {list(self.robot.frames)} in dimension 1, got shape "
                                 f"{shape}", argument="targets")
        ok = _as_success(success, len(poses), F)
        world = self._target_world() @ poses  # (B, 4, 4) or (B, F, 4, 4) in Pinocchio's world
        node = self.visualizer[f"{_ROOT}/targets"]
        node.delete()
        colors = np.empty((*poses.shape[:-2], 3))
        if ok is None:
            colors[:] = _rgb(TARGET_COLOR)
        else:
            colors[ok], colors[~ok] = _rgb(SUCCESS_COLOR), _rgb(FAILURE_COLOR)
        points = world[..., :3, 3].reshape(-1, 3)
        if len(points):
            node["points"].set_object(
                mg.PointCloud(points.T.astype(np.float32), colors.reshape(-1, 3).T.astype(np.float32), size=point_size)
            )
        for i, T in enumerate(world[:max_axes]):
            for f, Tf in ((None, T),) if F is None else enumerate(T):
                axes = node["axes"][str(i)] if f is None else node["axes"][str(i)][str(f)]
                axes.set_object(mg.triad(axis_length))
                axes.set_transform(Tf)
        self._target_points = world[..., :3, 3]
        self._frame_camera()
        return self

    def _target_world(self) -> np.ndarray:
        """``(4, 4)`` the placement in Pinocchio's world of the frame targets are given in: the base
        link (``oMbase``) for a fixed base, the world itself for a floating one."""
        return np.eye(4) if self.robot.floating else self.robot.pinocchio.oMbase.homogeneous

    def show_world(self, world, *, row: int | None = None, color: int = OBSTACLE_COLOR,
                   opacity: float = 0.35) -> Viewer:
        """Draw the obstacles of a world (:class:`batchik.World`, its dict or JSON file) as meshcat
        spheres, boxes and capsules (a cylinder between two spheres, along the local z), placed at
        ``oMbase @ pose`` like the targets, under ``batchik/world/<name>`` with the names of
        :meth:`batchik.World.coal_objects` (``world_box_0``, ...). ``row``: which row of a per-row
        world (one per target) to draw; a shared world has one. ``opacity`` in ``(0, 1]``: below 1
        the robot stays visible through them. Replaces the obstacles drawn before.
        """
        import meshcat.geometry as mg

        from .collision.world import check_world

        world = check_world("world", world)
        if world is None:
            raise InputTypeError("world: expected a World, a dict, a list of dicts or a JSON path, got None",
                                 argument="world")
        if row is None:
            if world.per_row:
                raise InputError(f"row: the world has one row per target ({world.rows}); pass row= to say which to draw",
                                 argument="row")
            row = 0
        row = check_int("row", row, low=0)
        if row >= world.rows:
            raise InputError(f"row: {row} out of range for a world of {world.rows} rows", argument="row")
        opacity = check_number("opacity", opacity, low=0, high=1, strict=True)
        color = check_int("color", color, low=0)
        material = mg.MeshLambertMaterial(color=color, opacity=float(opacity), transparent=bool(opacity < 1))
        node = self.visualizer[f"{_ROOT}/world"]
        node.delete()
        oMbase = self.robot.pinocchio.oMbase.homogeneous
        drawn = {}
        for name, geom, placement in world.coal_objects(row):
            T = oMbase @ placement.homogeneous
            kind, j = name.split("_")[1], int(name.split("_")[2])
            if kind == "sphere":
                node[name].set_object(mg.Sphere(float(world.sphere_radii[row, j])), material)
            elif kind == "box":
                node[name].set_object(mg.Box([float(x) for x in world.box_sizes[row, j]]), material)
            else:
                radius, length = float(world.capsule_radii[row, j]), float(world.capsule_lengths[row, j])
                # meshcat's cylinder stands along its local y: turn it onto the capsule's z
                to_z = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
                node[name]["cylinder"].set_object(mg.Cylinder(length, radius), material)
                node[name]["cylinder"].set_transform(to_z)
                for end, z in (("end_a", -length / 2), ("end_b", length / 2)):
                    node[name][end].set_object(mg.Sphere(radius), material)
                    shift = np.eye(4)
                    shift[2, 3] = z
                    node[name][end].set_transform(shift)
            node[name].set_transform(T)
            drawn[name] = T
        self._obstacles = drawn
        return self

    @property
    def obstacles(self) -> dict[str, np.ndarray]:
        """``{name: (4, 4) placement in Pinocchio's world frame}`` of the obstacles drawn by
        :meth:`show_world` (``oMbase @ pose`` of each; a capsule's is its centre)."""
        return {k: v.copy() for k, v in self._obstacles.items()}

    def show_keypoints(self, positions, parents=None, *, radius: float = 0.025,
                       color: int = KEYPOINT_COLOR) -> Viewer:
        """Draw keypoints ``(J, 3)`` (Pinocchio's world frame, [m]) as spheres of ``radius`` [m] and,
        with ``parents (J,)`` (each keypoint's parent index, -1 for a root: ``Motion.parents``), a
        segment from each keypoint to its parent; under ``batchik/keypoints/points/<j>`` and
        ``batchik/keypoints/segments/<j>``. Replaces the keypoints drawn before."""
        import meshcat.geometry as mg

        p = _as_keypoints(positions, "positions", frames=False)
        parents = _as_parents(parents, len(p))
        radius = check_number("radius", radius, low=0, strict=True)
        color = check_int("color", color, low=0)
        material = mg.MeshLambertMaterial(color=color)
        node = self.visualizer[f"{_ROOT}/keypoints"]
        node.delete()
        for j in range(len(p)):
            node["points"][str(j)].set_object(mg.Sphere(float(radius)), material)
            if parents is not None and parents[j] >= 0:  # a unit cylinder, stretched to the segment
                node["segments"][str(j)].set_object(mg.Cylinder(1.0, 0.4 * float(radius)), material)
        for name, (T, scale) in _keypoint_transforms(p, parents).items():
            node[name].set_transform(T @ np.diag([1.0, scale, 1.0, 1.0]))
        self._keypoints, self._parents = p, parents
        self._frame_camera()
        return self

    @property
    def keypoint_positions(self) -> np.ndarray:
        """``(J, 3)`` where the keypoint spheres are (Pinocchio's world frame, [m])."""
        return self._keypoints.copy()

    def animate(self, q_path, *, base_path=None, fps: float = 10.0, repetitions: int = 1,
                play: bool = True, keypoints=None, parents=None) -> Viewer:
        """Animate the first robot copy along ``q_path (T, dof)``, one configuration per frame; a
        floating robot's base along ``base_path (T, 7)`` / ``(T, 4, 4)`` (one pose: held).

        ``keypoints (T, J, 3)`` (world, [m]; a human motion's, say) move along with it, drawn as in
        :meth:`show_keypoints` (with their segments from ``parents (J,)``; ``None``: the parents of
        the keypoints drawn before, when there are as many). The animation is part of the scene (and
        of ``static_html()``): meshcat's controls replay it; the camera frames the whole path.
        """
        import meshcat.animation as ma
        import pinocchio as pin
        from pinocchio.visualize.meshcat_visualizer import applyScalingOnHomegeneousTransform

        qs = _as_q(self.robot, q_path, "q_path")
        qps = self._pinocchio_q(qs, _as_base(self.robot, base_path, len(qs), "base_path", "q_path"))
        fps = check_number("fps", fps, low=0, strict=True)
        repetitions, play = check_int("repetitions", repetitions, low=1), check_bool("play", play)
        if keypoints is not None:
            kp = _as_keypoints(keypoints, "keypoints", frames=True)
            if len(kp) != len(qs):
                raise InputError(f"keypoints: expected {len(qs)} frames (one per row of q_path), got {len(kp)}",
                                 argument="keypoints")
            if parents is None and self._parents is not None and len(self._parents) == kp.shape[1]:
                parents = self._parents
            parents = _as_parents(parents, kp.shape[1])
        if not self._copies:
            self.show(qs[0], base_pose=qps[0, :7] if self.robot.floating else None)
        if keypoints is not None:
            self.show_keypoints(kp[0], parents)
        copy = self._copies[0]
        anim = ma.Animation(default_framerate=fps)
        for k, qpk in enumerate(qps):
            pin.forwardKinematics(copy.model, copy.data, qpk)
            pin.updateGeometryPlacements(copy.model, copy.data, copy.visual_model, copy.visual_data)
            with anim.at_frame(self.visualizer, k) as frame:
                for gid, geom in enumerate(copy.visual_model.geometryObjects):
                    name = copy.getViewerNodeName(geom, pin.GeometryType.VISUAL)
                    T = copy.visual_data.oMg[gid].homogeneous  # meshcat takes the mesh scale in the transform:
                    frame[name].set_transform(applyScalingOnHomegeneousTransform(T, geom.meshScale))
                if keypoints is not None:
                    # meshcat's tracks carry position and rotation: a segment's length is its own track
                    for name, (T, scale) in _keypoint_transforms(kp[k], parents).items():
                        frame[f"{_ROOT}/keypoints/{name}"].set_transform(T)
                        if name.startswith("segments/"):
                            frame[f"{_ROOT}/keypoints/{name}"].set_property("scale", "vector3", [1.0, scale, 1.0])
        self.visualizer.set_animation(anim, play=play, repetitions=repetitions)
        path = [kp.reshape(-1, 3)] if keypoints is not None else []
        if self.robot.floating:
            path.append(qps[:, :3])
        self._extra_points = np.concatenate(path) if path else np.zeros((0, 3))
        self._frame_camera()
        return self

    def _frame_camera(self) -> None:
        """Centre the scene on the robot and the targets, and put the camera where it sees both."""
        import pinocchio as pin

        pm = self.robot.pinocchio
        model, data = pm.model, pm.model.createData()
        if self.robot.serial:  # the chain's joints: an arm on a larger robot is framed alone
            joint_ids = [model.getJointId(n) for n in self.robot.joint_names]
        else:  # a tree (a humanoid, two arms): every joint of the whole robot, the free flyer included
            joint_ids = list(range(1, model.njoints))
        pts = [self._target_points.reshape(-1, 3), pm.oMbase.translation[None], self._keypoints, self._extra_points]
        for qpk in self._qp:
            pin.forwardKinematics(model, data, qpk)
            pts.append(np.array([data.oMi[j].translation for j in joint_ids]))
            pts.append(np.array([pin.updateFramePlacement(model, data, f).translation for f in pm.frame_ids]))
        pts = np.concatenate([p for p in pts if len(p)])
        lo, hi = pts.min(0), pts.max(0)
        if not self.robot.serial:  # meshes reach past the outer joints (a head, hands, feet)
            lo, hi = lo - 0.1, hi + 0.1
        centre = (lo + hi) / 2
        radius = max(float(np.linalg.norm(hi - lo)) / 2, 0.25)
        shift = np.eye(4)
        shift[:3, 3] = -centre
        for node in (_ROOT, "/Axes"):  # the world axes stay at the world's origin
            self.visualizer[node].set_transform(shift)
        self.visualizer["/Grid"].set_property("visible", False)  # meshcat's grid, at the origin, would cut the robot
        # meshcat's camera sits in three.js axes (y up): [x, z, -y] of the scene's [x, y, z].
        eye = radius * 1.7 * np.array([0.75, 0.45, 0.5]) / np.linalg.norm([0.75, 0.45, 0.5])
        self.visualizer["/Cameras/default/rotated/<object>"].set_property("position", [eye[0], eye[2], -eye[1]])

    @property
    def n_robots(self) -> int:
        """How many copies of the robot the scene holds (the rows of the last ``show``)."""
        return len(self._copies)

    @property
    def base_poses(self) -> np.ndarray | None:
        """``(K, 7)`` ``[x, y, z, qx, qy, qz, qw]`` (``qw >= 0``) the floating base of each drawn copy
        (Pinocchio's free flyer), or ``None`` for a fixed base."""
        return self._qp[:, :7].copy() if self.robot.floating else None

    @property
    def target_positions(self) -> np.ndarray:
        """``(B, 3)`` where the target markers are, in Pinocchio's world frame [m] (``oMbase @ target``);
        ``(B, F, 3)`` for a robot of several frames (a floating robot's targets are world poses)."""
        return self._target_points.copy()

    # ----- output ---------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """The live viewer's page (the scene streams to it over a websocket)."""
        return self.visualizer.url()

    def static_html(self) -> str:
        """The scene as one standalone HTML page (three.js and every mesh embedded; no server needed)."""
        return self.visualizer.static_html()

    def save_html(self, path: str | os.PathLike) -> Path:
        """Write :meth:`static_html` to ``path``; returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(self.static_html(), encoding="utf-8")
        return path

    def notebook(self, height: int = 420):
        """The scene inline in a Jupyter cell (an ``IPython.display.HTML`` iframe of the static
        page): it needs no connection to the kernel's server, so it works in saved notebooks."""
        from IPython.display import HTML

        srcdoc = html.escape(self.static_html(), quote=True)
        return HTML(
            f'<div style="width: 100%; height: {int(height)}px"><iframe srcdoc="{srcdoc}" '
            'style="width: 100%; height: 100%; border: none"></iframe></div>'
        )

    def screenshot(self, path: str | os.PathLike, *, width: int = 640, height: int = 480, **kwargs) -> Path:
        """A PNG of the scene as a headless browser draws it (see :func:`screenshot`)."""
        with tempfile.TemporaryDirectory(prefix="batchik-viz-") as tmp:
            page = self.save_html(Path(tmp) / "scene.html")
            return screenshot(page, path, width=width, height=height, **kwargs)

    def close(self) -> None:
        """End the meshcat server this viewer started (a server given by ``zmq_url`` is left alone)."""
        proc = getattr(self.visualizer.window, "server_proc", None)
        if self._owns_server and proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Viewer({self.robot.name!r}, robots={self.n_robots}, targets={len(self._target_points)}, url={self.url!r})"


def view(robot: Robot, q=None, targets=None, success=None, *, base_pose=None, world=None,
         world_row: int | None = None, zmq_url: str | None = None, **show) -> Viewer:
    """A :class:`Viewer` of ``robot`` at ``q (dof,)`` or ``(K, dof)`` (default: the middle of the
    limits) with ``targets (B, 4, 4) | (B, 7)`` (``(B, F, 4, 4) | (B, F, 7)`` for several frames)
    as markers coloured by ``success (B,)`` and the obstacles of ``world``
    (:meth:`Viewer.show_world`; ``world_row`` picks a per-row world's row).

    A floating robot's ``q`` goes with ``base_pose (K, 7)`` (see :meth:`Viewer.show`); without
    ``q`` it is drawn at the middle of the limits with its base at the origin. ``q`` may be an
    :class:`batchik.IKResult`: its ``q``, ``base_pose`` and (unless given) ``success`` are drawn.

    ``show`` passes ``max_robots`` to :meth:`Viewer.show`.
    """
    from .solver.result import IKResult

    if isinstance(q, IKResult):
        if base_pose is not None:
            raise InputError("base_pose: q is an IKResult, which carries its own base_pose", argument="base_pose")
        q, base_pose, success = q.q, q.base_pose, q.success if success is None else success
    elif q is None and base_pose is None and isinstance(robot, Robot) and robot.floating:
        base_pose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # the neutral drawing: the base at the origin
    viewer = Viewer(robot, zmq_url=zmq_url)
    try:
        viewer.show(robot.neutral() if q is None else q, base_pose=base_pose, **show)
        if targets is not None:
            viewer.show_targets(targets, success)
        if world is not None:
            viewer.show_world(world, row=world_row)
    except BaseException:
        viewer.close()
        raise
    return viewer


def view_retarget(robot, result, motion, clip=None, *, offset=1.0, fps: float | None = None, repetitions: int = 1,
                  play: bool = True, zmq_url: str | None = None) -> Viewer:
    """A :class:`Viewer` of a retargeted clip: the robot animated along its ``q`` and ``base_pose``
    (:class:`batchik.RetargetResult`) beside the human's keypoints (spheres, and segments from
    ``motion.parents``) moving with it, at the clip's frame rate; the scene shows its first frame.

    Args:
        robot: the robot the clip was retargeted to: a floating-base :class:`batchik.Robot` or a
            bundled name (``"g1"``), its joints the result's.
        result: a :class:`batchik.RetargetResult`.
        motion: the clip's source: a :class:`batchik.motion.Motion`, a clip name or file
            (:func:`batchik.motion.load_motion`); its frames are the clip's.
        clip: which clip of ``result`` (an index or a name); ``None``: the one named ``motion.name``.
        offset: where the keypoints are drawn relative to their own positions [m]: a number (along
            the world's y, sideways to the shipped clips' walk; ``0``: overlaid on the robot) or an
            ``(x, y, z)``.
        fps: the playback's frame rate; ``None``: the clip's (real time).
    """
    from .motion import load_motion
    from .retargeting import RetargetResult

    if not isinstance(result, RetargetResult):
        raise InputTypeError(f"result: expected a batchik.RetargetResult (from batchik.retarget), got "
                             f"{type(result).__name__}", argument="result")
    motion = load_motion(motion)
    c = result.clip_index(motion.name if clip is None else clip)
    T = int(result.valid[c].sum())
    if motion.frames != T:
        raise InputError(f"motion: {motion.name} has {motion.frames} frames, the result's clip {result.clips[c]!r} {T}: "
                         "expected the clip's own source", argument="motion")
    if abs(motion.fps - result.fps) > 1e-9:
        raise InputError(f"motion: {motion.name} runs at {motion.fps} fps, the result at {result.fps}",
                         argument="motion")
    if isinstance(offset, torch.Tensor):
        offset = offset.detach().cpu().numpy()
    try:
        shift = np.asarray(offset, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputTypeError(f"offset: expected a number or (x, y, z) [m], got {type(offset).__name__}",
                             argument="offset") from None
    if shift.ndim == 0:
        shift = np.array([0.0, float(shift), 0.0])
    if shift.shape != (3,) or not np.isfinite(shift).all():
        raise InputError(f"offset: expected a finite number or (x, y, z) [m], got {offset!r}", argument="offset")
    fps = result.fps if fps is None else fps
    if isinstance(robot, str):
        from .loading import load_robot

        robot = load_robot(robot, list(result.frames), floating_base=True, dtype=torch.float64)
    if not isinstance(robot, Robot):
        raise InputTypeError(f"robot: expected a batchik Robot or a bundled robot's name, got {type(robot).__name__}",
                             argument="robot")
    if not robot.floating or sorted(robot.joint_names) != sorted(result.joint_names):
        raise InputError(f"robot: expected the floating-base robot the result was retargeted to (its joints "
                         f"{len(result.joint_names)}, {result.joint_names[0]!r}...), got {robot!r}", argument="robot")
    q = result.q[c, :T][:, [result.joint_names.index(n) for n in robot.joint_names]]
    base = result.base_pose[c, :T]
    keypoints = motion.positions + shift
    viewer = Viewer(robot, zmq_url=zmq_url)
    try:
        viewer.show(q[0], base_pose=base[0]).show_keypoints(keypoints[0], motion.parents)
        viewer.animate(q, base_path=base, fps=fps, repetitions=repetitions, play=play, keypoints=keypoints,
                       parents=motion.parents)
    except BaseException:
        viewer.close()
        raise
    return viewer


_BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_browser() -> str | None:
    """Path of a Chromium-family browser on ``PATH`` (Debian's ``chromium`` first), or None."""
    for name in _BROWSERS:
        found = shutil.which(name)
        if found:
            return found
    return None


def screenshot(
    page: str | os.PathLike,
    path: str | os.PathLike,
    *,
    width: int = 640,
    height: int = 480,
    wait_ms: int = 10000,
    browser: str | None = None,
    timeout: float = 120.0,
) -> Path:
    """Render the HTML file ``page`` in headless Chromium and write a ``width x height`` PNG to ``path``.

    WebGL runs on SwiftShader (software GL), so no GPU or display is needed. ``wait_ms`` is the
    page's virtual-time budget: scripts and animations run that long (in virtual time) first.
    Raises ``FileNotFoundError`` when no browser is found (``apt-get install chromium``) and
    ``RuntimeError`` when it writes no image.
    """
    browser = browser or find_browser()
    if browser is None:
        raise FileNotFoundError("screenshot: no Chromium browser on PATH (Debian: apt-get install chromium)")
    page, path = Path(page).resolve(), Path(path).resolve()
    if not page.is_file():
        raise InputError(f"page: no file {str(page)!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    with tempfile.TemporaryDirectory(prefix="batchik-chromium-") as profile:  # no clash with other browsers
        cmd = [
            browser, "--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--no-first-run",
            "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
            f"--user-data-dir={profile}", f"--window-size={int(width)},{int(height)}", "--hide-scrollbars",
            f"--virtual-time-budget={int(wait_ms)}", f"--screenshot={path}", page.as_uri(),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    if not path.is_file():
        raise RuntimeError(f"screenshot: {Path(browser).name} wrote no image (exit {proc.returncode}): "
                           f"{proc.stderr.strip()[-500:]}")
    return path


def _rgb(color: int) -> np.ndarray:
    return np.array([(color >> 16) & 255, (color >> 8) & 255, color & 255]) / 255.0
