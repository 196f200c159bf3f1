"""Motion retargeting: human keypoint clips -> humanoid joint trajectories, batched over clips.

>>> from batchik import retarget
>>> out = retarget("g1", ["walk", "turn"])          # shipped clips, the shipped G1 mapping
>>> out.q.shape, out.base_pose.shape                  # (C, T, dof), (C, T, 7)
>>> out.metrics[0]["foot_sliding_max"]                # [m per frame], judged in float64

How a clip becomes targets (a :class:`Mapping`, shipped as YAML for the bundled humanoids):

* **scale**: with ``"segment"`` (the default) each mapped keypoint keeps its direction from its
  nearest mapped ancestor in the human skeleton, at the robot's distance between the two frames (at
  the URDF's zero configuration), starting from the root keypoint, whose height is scaled by the legs'
  ratio and whose ground position by the same; ``"global"`` scales every keypoint about the floor by
  the robot's leg length over the human's; a number scales by it. The legs' ratio is the root's height
  over the ankles (``legs: height``, at the clip's first frame) or the mapped leg segments' lengths
  (``legs: segments``); the robot's root is ``root.point`` in its root frame (the frame's origin by
  default). A frame entry's ``shift`` (m, in the clip's heading frame: the feet's mean) moves its
  keypoint and those below it.
* **feet**: a foot stands while its source keypoint is within ``contact.height`` of the clip's floor
  (the lowest it gets) and slower than ``contact.speed``. Its target is then held: position and yaw
  fixed at their mean over the stance, level, on the floor (the frame at its sole height: the lowest
  point of the collision geometry the frame carries, so the sole touches ``z = 0``). A swinging foot
  follows the scaled source, level, its yaw the source foot's heading (ankle to toe), its height the
  scaled ankle's above where it stands, its ground position and yaw blended from the stance it left
  to the one it reaches (no jump at lift-off or touch-down).
* **frames**: the other keypoints are position targets of their frames, with the mapping's tolerance
  and weight (an entry without a tolerance is used for scaling only).
* **root** (with ``root.pos_tol`` and ``root.rot_tol``): a pose task of the root frame, level and
  facing the clip's heading, its point at the scaled root keypoint.
* **centre of mass** (``retarget(com=margin)``, an option): where every foot stands, the CoM's ground
  projection ``margin`` inside the convex hull of the soles (``batchik.problem.CenterOfMass``).

Frame ``t`` of every clip is one batched :func:`batchik.solve` (the task list above), seeded with the
clip's answer at ``t - 1`` (its base pose too; carried on by a fraction of its last step with
``smooth``; the refinement damped as mink's loop is, :data:`_DAMPED`), so the answers vary smoothly
along time; each joint
stays within ``q[t - 1] +- v_max / fps`` (the URDF's velocity limits: the box is each row's joint
bounds in the compiled tree kernel's refinement, :func:`_solve_in_box`, and is checked again in
float64 after it; a frame out of reach inside that box is reported unsolved, see
:func:`_boxed_steps`); frame 0 starts from the robot's zero
configuration standing under the source's pelvis. With ``check_collisions`` (the default) coal then
judges every answer on the meshes, and a clip whose answer touches itself is solved again from that
frame on (that frame with the self-collision task, each later answer judged as it comes); a frame
still touching is reported unsolved. ``success (C, T)`` is
Pinocchio's float64 verdict on every task at its tolerance (and coal's, with ``check_collisions``),
and the metrics are measured in float64 on the answers (one forward-kinematics pass over every
frame): foot sliding (how far a standing foot's frame moves between frames, m), floor penetration
(the lowest point of any collision geometry below ``z = 0``, m), joint-limit and velocity-limit
violations (URDF limits; velocities between frames), jitter (mean ``|q''|``,
rad/s^2) and per-keypoint tracking errors (m).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .checks import check_bool, check_int, check_number, is_integer, is_real
from .errors import InputError, InputTypeError
from .motion import Motion, load_motion

__all__ = ["Mapping", "FrameMap", "FootMap", "RetargetResult", "load_mapping", "retarget", "MAPPINGS"]

_DATA = Path(__file__).parent / "data" / "retarget"
MAPPINGS = ("g1", "talos")
"""Robots with a shipped mapping (``load_mapping(name)``)."""

_REFINE = {"seeds_per_target": 1, "restarts": False, "max_iters": 40, "max_step": 0.2, "engine": "compiled"}
"""A later frame's solve: the previous answer alone refined, no restart (a random seed could land on
another solution branch: a jump in time), on the compiled tree kernel where it applies (one call of
C targets is a few ms; the batched LM's ~150 small torch operations per iteration cost more at
retargeting's batch sizes). ``solve_settings`` override these."""

_DAMPED = {"init_damping": 100.0, "refine_iters": 1}
"""A later frame's refinement in the kernel (:func:`_solve_in_box`): damped as mink's loop is (its
tasks' ``lm_damping``), not as a one-target solve. The kernel damps its step by ``init_damping |e|^2``
(divided by 3 at each accepted step); at ``solve``'s 0.01 and the millimetre errors of a frame seeded
from the last, that is a bare Gauss-Newton step, which moves the joints the tasks leave free (wrist
pitch and yaw, shoulder and hip yaw) as far as it likes, and the answers jump about inside the
tolerances from frame to frame. The polish after the tolerances are met is one step (``solve``'s 16
polish a one-target answer towards its rounding, which the next frame's seed does not need; 4 were
no faster and jittered more). Measured side by side on 4 s variants of the shipped clips (64 of
G1, 16 of Talos), with the feet's 0.5 mm tolerance (the mappings' then; 1 mm now), against ``solve``'s 0.01 and 16
with the 2 mm of before: G1's jitter
12.5 -> 6.4 rad/s^2, mean sliding 0.17 -> 0.04 mm, lowest point 0.44 -> 0.05 mm under the floor, its
solving loop as long; Talos's jitter 14.9 -> 8.8, frames solved again by the boxed steps 30 -> 0
(unsolved 1 -> 0), its loop 2-3x faster. ``solve_settings`` override these."""

_BOX_MARGIN = 1e-6
"""The velocity box is ``v_max dt (1 - _BOX_MARGIN)``: a float32 robot's limits round up to 6e-8
relative, and the metrics measure the steps in float64 against the URDF's."""

_POOL_MIN = 64
"""From this many answers :func:`_colliding` checks them through a pool of broad-phase managers."""

_TRACK_STEPS = 5
"""Differential-IK steps of ``dt / 5`` (gain ``5 / dt``: a full damped Gauss-Newton step each) for a
frame whose refined answer is unsolved or leaves the velocity box; mink's GMR-style loop takes 5 too."""

_TRACK_DAMPING = 1e-4
"""Their damping (``velocity.track``'s default)."""

_BOX_ITERS = 20
"""Gauss-Newton steps of :func:`_boxed_steps`. The frames it gets are those the refinement left
behind (a joint on a limit, the LM stalled at the previous answer: G1's squat bends the waist to
its pitch limit and the wrists lag 33 mm, past their 30 mm): 8 steps leave such a frame unsolved,
20 catch up (a cost per fallback frame only)."""

_BOX_CHECK = 8
"""After this many of those steps the rows are judged, and the steps stop if all are solved."""

_BOX_DAMPING = 1e-4
"""Their damping (of the normal equations, as ``velocity``'s law)."""

COM_MARGIN = 0.02
"""``retarget(com=True)``'s margin [m]: the CoM's ground projection at least this far inside the
support polygon of both soles (the URDF's masses and their centres are a model of the robot's: the
margin is room for them to be off)."""

_COM_TOL = 1e-4
"""[m] how far past the margin a CoM may be and still count as met (the LM stops within a tolerance;
its hinge residual is zero inside)."""

_COM_WEIGHT = 10.0
"""The CoM residual's weight, as the feet's (``foot_weight``): a balance constraint, not a preference."""


# ----- the mapping ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameMap:
    """One keypoint -> one robot frame: a position task (``pos_tol`` [m], ``weight``), or with
    ``pos_tol=None`` a frame used for scaling only."""

    keypoint: str
    frame: str
    pos_tol: float | None = None
    weight: float = 1.0
    shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """[m] added to the scaled keypoint and to every keypoint below it, in the clip's heading frame
    (x the feet's mean heading, y to the left, z up): where the robot's body differs from a scaled
    human's in a way the segments' directions do not carry (Talos's hands kept off its wide thighs)."""


@dataclass(frozen=True)
class FootMap:
    """A foot: the source ``keypoint`` (its ankle) and ``toe`` (its heading), the robot's ``frame``."""

    keypoint: str
    toe: str
    frame: str


@dataclass(frozen=True)
class Mapping:
    """How a human clip drives a robot (see the module docstring); :func:`load_mapping` reads it.

    Attributes:
        robot: the robot's name (bundled) or URDF path the mapping is written for.
        scale: ``"segment"``, ``"global"`` or a positive number.
        root_keypoint, root_frame: the source keypoint the base follows and the robot's base frame.
        root_point: the robot's point [m] in ``root_frame``'s axes that stands for the root keypoint
            in the scaling (a human's pelvis keypoint sits ~7 cm above the hips; Talos's base frame
            27 cm), the frame's origin by default.
        legs: how the legs' ratio (the root's height and travel, ``scale: global``'s factor) is
            measured: ``"height"``, the root's height over the ankles at the clip's first frame over
            the robot's at the URDF's zero configuration; ``"segments"``, the mapped segments' lengths
            from the root to the feet (the same for every clip of one skeleton: a walk's first frame
            has a bent leg, which ``"height"`` compares with the robot's straight one).
        root_pos_tol, root_rot_tol, root_weight: with both tolerances, a pose task of the root frame:
            its point at the scaled root keypoint and its axes level, facing the clip's heading (the
            feet's mean), within them [m], [rad]; None (the default): the base is free.
        feet: the feet (held on the floor while they stand).
        frames: the other keypoints.
        contact_height, contact_speed: a source foot stands within this height of the clip's floor [m]
            and below this speed [m/s].
        foot_pos_tol, foot_rot_tol: the feet's pose tolerances [m], [rad] (2 mm by default; the
            shipped mappings' 1 mm, tighter than any other task's: a standing foot is held where it
            stands and may move by up to twice it between frames, the foot sliding).
        foot_weight: the feet's residual weight (position and rotation) against the position tasks'
            ``weight``: a foot is a contact, and at weight 1 the compromise with the other keypoints
            leaves a third of G1's walk frames a few tenths of a mm past the 2 mm tolerance.
    """

    robot: str
    feet: tuple[FootMap, ...]
    frames: tuple[FrameMap, ...]
    scale: str | float = "segment"
    root_keypoint: str = "pelvis"
    root_frame: str = "pelvis"
    root_point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    root_pos_tol: float | None = None
    root_rot_tol: float | None = None
    root_weight: float = 1.0
    legs: str = "height"
    contact_height: float = 0.03
    contact_speed: float = 0.25
    foot_pos_tol: float = 0.002
    foot_rot_tol: float = 0.02
    foot_weight: float = 10.0

    @property
    def tasks(self) -> tuple[FrameMap, ...]:
        """The frames with a task (a tolerance)."""
        return tuple(f for f in self.frames if f.pos_tol is not None)

    @property
    def root_task(self) -> bool:
        """Whether the root frame has a pose task (``root_pos_tol`` and ``root_rot_tol``)."""
        return self.root_pos_tol is not None and self.root_rot_tol is not None


def _get(d: dict, key: str, kind, where: str, default=None):
    if key not in d:
        if default is not None:
            return default
        raise InputError(f"mapping: {where} lacks {key!r}", argument="mapping")
    value = d[key]
    if not isinstance(value, kind):
        raise InputError(f"mapping: {where}.{key}: expected {getattr(kind, '__name__', kind)}, got {value!r}",
                         argument="mapping")
    return value


def _vector3(d: dict, key: str, where: str) -> tuple[float, float, float]:
    value = d.get(key, (0.0, 0.0, 0.0))
    if not (isinstance(value, (list, tuple)) and len(value) == 3
            and all(is_real(v) and math.isfinite(v) for v in value)):
        raise InputError(f"mapping: {where}.{key}: expected [x, y, z] (3 finite numbers, m), got {value!r}",
                         argument="mapping")
    return tuple(float(v) for v in value)


def load_mapping(source: str | Path | dict | Mapping) -> Mapping:
    """A :class:`Mapping` from a shipped robot's name (:data:`MAPPINGS`), a YAML file or its dict."""
    if isinstance(source, Mapping):
        return source
    if isinstance(source, str) and source in MAPPINGS:
        source = _DATA / f"{source}.yaml"
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise InputError(f"mapping: no file {str(path)!r}; shipped mappings: {', '.join(MAPPINGS)}",
                             argument="mapping")
        import yaml

        try:
            source = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise InputError(f"mapping: {path.name} is not valid YAML ({str(exc).splitlines()[0]})",
                             argument="mapping") from None
    if not isinstance(source, dict):
        raise InputTypeError(f"mapping: expected a robot name, a YAML path or a dict, got {type(source).__name__}",
                             argument="mapping")
    known = {"robot", "scale", "legs", "root", "feet", "contact", "foot_tol", "foot_weight", "frames"}
    unknown = sorted(set(source) - known)
    if unknown:
        raise InputError(f"mapping: unknown keys {unknown}; known: {sorted(known)}", argument="mapping")
    scale = source.get("scale", "segment")
    if not (scale in ("segment", "global") or (is_real(scale) and scale > 0)):
        raise InputError(f"mapping: scale: expected 'segment', 'global' or a number > 0, got {scale!r}",
                         argument="mapping")
    legs = source.get("legs", "height")
    if legs not in ("height", "segments"):
        raise InputError(f"mapping: legs: expected 'height' or 'segments', got {legs!r}", argument="mapping")
    root = _get(source, "root", dict, "mapping", {"keypoint": "pelvis", "frame": "pelvis"})
    feet = tuple(FootMap(_get(f, "keypoint", str, "feet[]"), _get(f, "toe", str, "feet[]"), _get(f, "frame", str, "feet[]"))
                 for f in _get(source, "feet", list, "mapping"))
    frames = []
    for k, f in enumerate(_get(source, "frames", list, "mapping")):
        where = f"frames[{k}]"
        if not isinstance(f, dict):
            raise InputError(f"mapping: {where}: expected a mapping of keypoint, frame, pos_tol, weight", argument="mapping")
        extra = sorted(set(f) - {"keypoint", "frame", "pos_tol", "weight", "shift"})
        if extra:
            raise InputError(f"mapping: {where}: unknown keys {extra}", argument="mapping")
        tol = f.get("pos_tol")
        tol = None if tol is None else check_number(f"mapping.{where}.pos_tol", tol, low=0.0, strict=True)
        frames.append(FrameMap(_get(f, "keypoint", str, where), _get(f, "frame", str, where), tol,
                               check_number(f"mapping.{where}.weight", f.get("weight", 1.0), low=0.0),
                               _vector3(f, "shift", where)))
    extra = sorted(set(root) - {"keypoint", "frame", "point", "pos_tol", "rot_tol", "weight"})
    if extra:
        raise InputError(f"mapping: root: unknown keys {extra}", argument="mapping")
    if ("pos_tol" in root) != ("rot_tol" in root):
        raise InputError(f"mapping: root: a root task takes pos_tol and rot_tol both, got "
                         f"{'pos_tol' if 'pos_tol' in root else 'rot_tol'} alone", argument="mapping")
    root_tol = {k: check_number(f"mapping.root.{k}", root[k], low=0.0, strict=True)
                for k in ("pos_tol", "rot_tol") if k in root}
    contact = _get(source, "contact", dict, "mapping", {})
    tol = _get(source, "foot_tol", dict, "mapping", {})
    return Mapping(
        robot=str(_get(source, "robot", str, "mapping")), feet=feet, frames=tuple(frames), scale=scale,
        root_keypoint=_get(root, "keypoint", str, "root"), root_frame=_get(root, "frame", str, "root"),
        root_point=_vector3(root, "point", "root"), root_pos_tol=root_tol.get("pos_tol"),
        root_rot_tol=root_tol.get("rot_tol"), legs=legs,
        root_weight=check_number("mapping.root.weight", root.get("weight", 1.0), low=0.0),
        contact_height=check_number("mapping.contact.height", contact.get("height", 0.03), low=0.0),
        contact_speed=check_number("mapping.contact.speed", contact.get("speed", 0.25), low=0.0),
        foot_pos_tol=check_number("mapping.foot_tol.pos", tol.get("pos", 0.002), low=0.0, strict=True),
        foot_rot_tol=check_number("mapping.foot_tol.rot", tol.get("rot", 0.02), low=0.0, strict=True),
        foot_weight=check_number("mapping.foot_weight", source.get("foot_weight", 10.0), low=0.0, strict=True),
    )


# ----- the robot's body in float64 (Pinocchio) -------------------------------------------------------------------


class _Body:
    """The robot's Pinocchio model with a free flyer, its collision geometry, and the placements of
    named frames: the retargeting's float64 reference for scaling, sole heights and metrics."""

    def __init__(self, robot):
        import pinocchio as pin

        self.pin = pin
        self.robot = robot
        # the model, its meshes and their hulls are read once per URDF; the data are this body's own
        self.model, self.geometry, self._vertices, self._spheres = _body_model(robot.urdf_xml, robot.urdf_path)
        self.data = self.model.createData()
        self.geometry_data = pin.GeometryData(self.geometry)
        self.iq = np.array([self.model.idx_qs[self.model.getJointId(n)] for n in robot.joint_names])

    def frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            from .errors import FrameNotFoundError, close_names

            raise FrameNotFoundError(f"mapping: frame {name!r} is not a frame of {self.robot.name}"
                                     f"{close_names(name, [f.name for f in self.model.frames])}", argument="mapping")
        return self.model.getFrameId(name)

    def configuration(self, q: np.ndarray, base_pose: np.ndarray) -> np.ndarray:
        x = self.pin.neutral(self.model)
        x[:7] = base_pose
        x[self.iq] = q
        return x

    def placements(self, x: np.ndarray, frames: list[int]) -> np.ndarray:
        """``(F, 4, 4)`` world placements of frame ids ``frames`` at Pinocchio configuration ``x``."""
        pin = self.pin
        pin.forwardKinematics(self.model, self.data, x)
        return np.stack([pin.updateFramePlacement(self.model, self.data, f).homogeneous for f in frames])

    def joint_placements(self, q: np.ndarray, base_pose: np.ndarray) -> np.ndarray:
        """``(T, J, 4, 4)`` every joint's world placement (``oMi``) at ``q (T, dof)``, ``base_pose (T, 7)``:
        Pinocchio's forward kinematics, all frames at once (each joint its parent's placement times
        the model's ``jointPlacements`` times its motion, numpy over the frames: Pinocchio's own FK is
        ~2 us a frame, but reading its ``oMi`` back ~30 us; tests/test_retarget_quality.py checks them
        equal), or Pinocchio's per-frame loop for a joint kind not written here."""
        pin, model, data = self.pin, self.model, self.data
        x = np.tile(pin.neutral(model), (len(q), 1))
        x[:, :7] = base_pose
        x[:, self.iq] = q
        out = np.empty((len(q), model.njoints, 4, 4))
        plan = self._fk_plan()
        if plan is None:
            for t in range(len(q)):
                pin.forwardKinematics(model, data, x[t])
                out[t] = [M.homogeneous for M in data.oMi]
            return out
        out[:, 0] = np.eye(4)
        for j, parent, kind, axis, iq, M in plan:
            motion = np.zeros((len(q), 4, 4))
            motion[:, 3, 3] = 1.0
            if kind == "free":
                from scipy.spatial.transform import Rotation

                motion[:, :3, :3] = Rotation.from_quat(x[:, iq + 3: iq + 7]).as_matrix()
                motion[:, :3, 3] = x[:, iq: iq + 3]
            elif kind == "R":
                c, s = np.cos(x[:, iq]), np.sin(x[:, iq])
                a, b = [(1, 2), (2, 0), (0, 1)][axis]  # the plane the rotation turns
                motion[:, axis, axis] = 1.0
                motion[:, a, a], motion[:, a, b], motion[:, b, a], motion[:, b, b] = c, -s, s, c
            else:  # "P"
                motion[:, :3, :3] = np.eye(3)
                motion[:, axis, 3] = x[:, iq]
            out[:, j] = out[:, parent] @ (M @ motion)
        return out

    def _fk_plan(self):
        """Each joint's ``(index, parent, kind, axis, q index, jointPlacement)`` for
        :meth:`joint_placements`, or None where a joint is of a kind it does not write out."""
        if not hasattr(self, "_plan"):
            kinds = {"JointModelFreeFlyer": ("free", 0), **{f"JointModelR{a}": ("R", k) for k, a in enumerate("XYZ")},
                     **{f"JointModelP{a}": ("P", k) for k, a in enumerate("XYZ")}}
            model, plan = self.model, []
            for j in range(1, model.njoints):
                kind = kinds.get(model.joints[j].shortname())
                if kind is None:
                    plan = None
                    break
                plan.append((j, model.parents[j], kind[0], kind[1], model.idx_qs[j],
                             model.jointPlacements[j].homogeneous))
            self._plan = plan
        return self._plan

    def frame_placements(self, oMi: np.ndarray, frames: list[int]) -> np.ndarray:
        """``(T, F, 4, 4)`` world placements of frame ids ``frames`` from :meth:`joint_placements`."""
        fs = [self.model.frames[f] for f in frames]
        return oMi[:, [f.parentJoint for f in fs]] @ np.stack([f.placement.homogeneous for f in fs])

    def lowest_points(self, oMi: np.ndarray) -> np.ndarray:
        """``(T,)`` the lowest z [m] of the collision geometry at each of :meth:`joint_placements`
        (exact for spheres, boxes, capsules, cylinders and meshes: a mesh's lowest point is one of
        its convex hull's vertices)."""
        low = np.full(len(oMi), np.inf)
        meshes = []
        for k, g in enumerate(self.geometry.geometryObjects):
            oMg = oMi[:, g.parentJoint] @ g.placement.homogeneous  # (T, 4, 4)
            if k in self._vertices:
                # a bound from below: the lowest point of the sphere about the vertices' centre
                centre, radius = self._spheres[k]
                meshes.append((oMg[:, 2, :3] @ centre + oMg[:, 2, 3] - radius, k, g, oMg))
            else:
                low = np.minimum(low, _lowest_z(g, oMg[:, :3, :3], oMg[:, :3, 3], self._vertices, k))
        # the meshes lowest first; a mesh's vertices tested only at the frames where its bound is
        # below the lowest point so far (the feet's: the arms and the torso are skipped)
        for bound, k, g, oMg in sorted(meshes, key=lambda m: float(m[0].min())):
            at = np.nonzero(bound < low)[0]
            if at.size:
                low[at] = np.minimum(low[at], _lowest_z(g, oMg[at, :3, :3], oMg[at, :3, 3], self._vertices, k))
        return low

    def sole_height(self, frame: str) -> float:
        """How far above the floor the frame's origin is when it is level and its lowest geometry (what
        the frame's joint carries) touches the floor."""
        pin = self.pin
        fid = self.frame_id(frame)
        joint = self.model.frames[fid].parentJoint
        x = pin.neutral(self.model)
        pin.forwardKinematics(self.model, self.data, x)
        oMf = pin.updateFramePlacement(self.model, self.data, fid)
        pin.updateGeometryPlacements(self.model, self.data, self.geometry, self.geometry_data, x)
        low = math.inf
        for k, g in enumerate(self.geometry.geometryObjects):
            if g.parentJoint == joint:  # the geometry in the frame's own axes: the frame level
                fMg = oMf.actInv(self.geometry_data.oMg[k])
                low = min(low, float(_lowest_z(g, fMg.rotation[None], fMg.translation[None], self._vertices, k)[0]))
        if not math.isfinite(low):
            raise InputError(f"mapping: foot frame {frame!r} carries no collision geometry to stand on",
                             argument="mapping")
        return -low


@functools.lru_cache(maxsize=4)
def _body_model(urdf_xml: str, urdf_path):
    """A URDF's Pinocchio model with a free flyer, its collision geometry, the vertices
    :func:`_lowest_z` tests (a mesh's convex hull's, a box's corners) by object index and a sphere
    ``(centre, radius)`` about each of those vertex sets: loading the
    meshes and their hulls costs ~0.4 s, once per URDF (read-only once built: each :class:`_Body`
    makes its own data)."""
    import pinocchio as pin

    from .pinocchio_model import mesh_package_dirs

    model = pin.buildModelFromXML(urdf_xml, pin.JointModelFreeFlyer())
    geometry = pin.buildGeomFromUrdfString(model, urdf_xml, pin.GeometryType.COLLISION,
                                           package_dirs=mesh_package_dirs(urdf_path))
    vertices: dict[int, np.ndarray] = {}
    for k, g in enumerate(geometry.geometryObjects):
        _lowest_z(g, np.eye(3)[None], np.zeros((1, 3)), vertices, k)
    spheres = {}  # a sphere about each vertex set (its centre, its radius): a cheap bound from below
    for k, v in vertices.items():
        centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
        spheres[k] = (centre, float(np.linalg.norm(v - centre, axis=1).max()) + 1e-9)
    return model, geometry, vertices, spheres


def _lowest_z(geom, R: np.ndarray, p: np.ndarray, vertices_cache: dict, index: int) -> np.ndarray:
    """``(T,)`` the lowest world z [m] of geometry object ``geom`` (number ``index`` of its model) at
    the placements ``R (T, 3, 3)``, ``p (T, 3)``."""
    import coal

    shape = geom.geometry
    up = np.ascontiguousarray(R[:, 2])  # (T, 3): the world z row, z = up . v + p_z for a point v of the shape
    # (contiguous: a strided row view takes numpy's slow matmul loop, not BLAS)
    if isinstance(shape, coal.Sphere):
        return p[:, 2] - shape.radius
    if isinstance(shape, coal.Capsule):
        return p[:, 2] - np.abs(up[:, 2]) * shape.halfLength - shape.radius
    if isinstance(shape, coal.Cylinder):
        a = up[:, 2]
        return p[:, 2] - np.abs(a) * shape.halfLength - shape.radius * np.sqrt(np.maximum(0.0, 1 - a**2))
    if index not in vertices_cache:
        if isinstance(shape, coal.Box):
            h = np.asarray(shape.halfSide)
            points = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
        else:
            from .collision.spheres import geometry_mesh

            points = geometry_mesh(geom)[0]
            from scipy.spatial import ConvexHull, QhullError

            try:  # a linear function's minimum over the points is at a hull vertex: fewer to test
                points = points[ConvexHull(points).vertices]
            except QhullError:  # (a flat or degenerate mesh: all its vertices)
                pass
        vertices_cache[index] = np.ascontiguousarray(points)
    return (up @ vertices_cache[index].T).min(axis=1) + p[:, 2]


# ----- the clip's targets --------------------------------------------------------------------------------------


def _yaw_rotation(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros(yaw.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def _contacts(motion: Motion, foot: FootMap, mapping: Mapping) -> np.ndarray:
    """``(T,)`` whether the source foot stands (see the module docstring)."""
    p = motion.positions[:, motion.index(foot.keypoint)]
    height = p[:, 2] - p[:, 2].min()
    speed = np.zeros(len(p))
    if len(p) > 1:
        v = np.linalg.norm(np.diff(p, axis=0), axis=-1) * motion.fps
        speed = np.maximum(np.concatenate([v[:1], v]), np.concatenate([v, v[-1:]]))  # both neighbours
    return (height <= mapping.contact_height) & (speed <= mapping.contact_speed)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]))


@dataclass(frozen=True)
class _ClipTargets:
    """One clip's targets: feet ``(T, K, 4, 4)``, positions ``(T, P, 3)``, contacts ``(T, K)``, the root
    ``(T, 3)`` and its yaw ``(T,)``, the root frame's pose ``(T, 4, 4)`` (with a root task)."""

    feet: np.ndarray
    positions: np.ndarray
    contact: np.ndarray
    root: np.ndarray
    root_yaw: np.ndarray
    root_pose: np.ndarray | None = None


def _targets(motion: Motion, mapping: Mapping, body: _Body, sole: dict[str, float], calib: dict) -> _ClipTargets:
    T = motion.frames
    src = motion.positions - np.array([0.0, 0.0, _floor(motion, mapping)])
    scaled = _scaled(src, motion, mapping, calib)
    feet, contact = [], []
    for foot in mapping.feet:
        ka, kt = motion.index(foot.keypoint), motion.index(foot.toe)
        heading = src[:, kt, :2] - src[:, ka, :2]
        yaw = np.unwrap(np.arctan2(heading[:, 1], heading[:, 0]))
        pos = scaled[:, ka].copy()
        stands = _contacts(motion, foot, mapping)
        # a swinging foot's height is the scaled ankle's above where the scaled ankle stands: the
        # scaled legs need not put a standing ankle at z = 0 (the root's height is scaled by the
        # legs' ratio, the legs segment by segment: 5-6 cm up on G1's and Talos's walks), and from
        # z = 0 a foot jumped by that at every lift-off (a step out of Talos's velocity box)
        rest = float(np.median(pos[stands, 2])) if stands.any() else float(pos[:, 2].min())
        pos[:, 2] = np.maximum(pos[:, 2] - rest, 0.0) + sole[foot.frame]
        free_xy, free_yaw = pos[:, :2].copy(), yaw.copy()
        runs = _runs(stands)
        for a, b in runs:  # a standing foot is held where it stands, on the floor
            pos[a:b, :2] = pos[a:b, :2].mean(axis=0)
            pos[a:b, 2] = sole[foot.frame]
            yaw[a:b] = yaw[a:b].mean()
        _blend_swings(pos, yaw, free_xy, free_yaw, runs)
        M = np.zeros((T, 4, 4))
        M[:, :3, :3] = _yaw_rotation(yaw) @ calib["foot_rest"][foot.frame]
        M[:, :3, 3] = pos
        M[:, 3, 3] = 1.0
        feet.append(M)
        contact.append(stands)
    positions = np.stack([scaled[:, motion.index(f.keypoint)] for f in mapping.tasks], axis=1) if mapping.tasks else \
        np.zeros((T, 0, 3))
    kr = motion.index(mapping.root_keypoint)
    fwd = src[:, motion.index(mapping.feet[0].toe)] - src[:, motion.index(mapping.feet[0].keypoint)] if mapping.feet \
        else np.tile([1.0, 0.0, 0.0], (T, 1))
    root_pose = None
    if mapping.root_task:  # level, facing the clip's heading, its point at the scaled root keypoint
        root_pose = np.tile(np.eye(4), (T, 1, 1))
        root_pose[:, :3, :3] = _yaw_rotation(_heading(src, motion, mapping)) @ calib["root_rest"]
        root_pose[:, :3, 3] = scaled[:, kr] - root_pose[:, :3, :3] @ np.asarray(mapping.root_point, dtype=float)
    return _ClipTargets(np.stack(feet, axis=1), positions, np.stack(contact, axis=1), scaled[:, kr],
                        np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0])), root_pose)


def _blend_swings(pos: np.ndarray, yaw: np.ndarray, free_xy: np.ndarray, free_yaw: np.ndarray,
                  runs: list[tuple[int, int]]) -> None:
    """A swinging foot's ground position and yaw (``pos (T, 3)``, ``yaw (T,)``, in place) go from where
    it stood to where it will stand: the scaled source's (``free_xy``, ``free_yaw``) plus the held
    stances' offsets from it at both ends, blended linearly over the swing. The scaled legs do not
    keep a standing ankle still (the root's travel is scaled by the legs' ratio, the legs segment by
    segment), so a held stance differs from the scaled path at its ends: 2.4 cm on Talos's walk, a
    jump at lift-off and touch-down that its joints cannot make inside the velocity box."""
    T = len(pos)
    for k in range(len(runs) + 1):
        lo = runs[k - 1][1] if k > 0 else 0  # the swing's first frame
        hi = runs[k][0] if k < len(runs) else T  # the next stance's first frame
        if hi <= lo:
            continue
        o0 = (pos[lo - 1, :2] - free_xy[lo - 1], yaw[lo - 1] - free_yaw[lo - 1]) if k > 0 else None
        o1 = (pos[hi, :2] - free_xy[hi], yaw[hi] - free_yaw[hi]) if k < len(runs) else None
        o0, o1 = o0 or o1, o1 or o0
        if o0 is None:
            continue  # (no stance in the clip)
        w = ((np.arange(lo, hi) - (lo - 1)) / (hi - (lo - 1)))[:, None]
        pos[lo:hi, :2] = free_xy[lo:hi] + (1 - w) * o0[0] + w * o1[0]
        yaw[lo:hi] = free_yaw[lo:hi] + (1 - w[:, 0]) * o0[1] + w[:, 0] * o1[1]


def _heading(src: np.ndarray, motion: Motion, mapping: Mapping) -> np.ndarray:
    """``(T,)`` the clip's heading [rad]: the mean of the feet's ankle-to-toe directions (a foot turned
    out is offset by the other), 0 without feet."""
    fwd = np.zeros((len(src), 2))
    for f in mapping.feet:
        d = src[:, motion.index(f.toe), :2] - src[:, motion.index(f.keypoint), :2]
        fwd += d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    return np.arctan2(fwd[:, 1], fwd[:, 0]) if mapping.feet else np.zeros(len(src))


def _floor(motion: Motion, mapping: Mapping) -> float:
    """The clip's floor: the lowest its feet get, less their rest height above the sole (the human's
    ankle-over-floor height is not known; the lowest ankle stands for the floor plus that height,
    which the robot's sole height replaces)."""
    return float(min(motion.positions[:, motion.index(f.keypoint), 2].min() for f in mapping.feet))


def _calibrate(motion: Motion, mapping: Mapping, body: _Body) -> dict:
    """The robot's distances between mapped frames at its zero configuration, the human's at the
    clip's first frame, and the feet's rest orientation (level, heading +x)."""
    pin = body.pin
    names = [mapping.root_frame] + [f.frame for f in mapping.frames] + [f.frame for f in mapping.feet]
    ids = [body.frame_id(n) for n in names]
    M = body.placements(pin.neutral(body.model), ids)
    robot_at = {n: M[k, :3, 3] for k, n in enumerate(names)}
    robot_at[mapping.root_frame] = M[0, :3, :3] @ np.asarray(mapping.root_point, dtype=float) + M[0, :3, 3]
    R0 = M[0, :3, :3]
    root_rest = _yaw_rotation(np.array(-math.atan2(R0[1, 0], R0[0, 0]))) @ R0
    foot_rest = {}
    for f in mapping.feet:
        R = M[names.index(f.frame), :3, :3]
        yaw = math.atan2(R[1, 0], R[0, 0])
        foot_rest[f.frame] = _yaw_rotation(np.array(-yaw)) @ R  # its tilt at rest kept, its yaw removed
    kp = {f.keypoint: f.frame for f in mapping.frames}
    kp.update({f.keypoint: f.frame for f in mapping.feet})
    kp[mapping.root_keypoint] = mapping.root_frame
    # the legs' ratio: root-to-ankle heights of the robot over the human's
    first = motion.positions[0]
    robot_leg = np.mean([robot_at[mapping.root_frame][2] - robot_at[f.frame][2] for f in mapping.feet])
    human_leg = np.mean([first[motion.index(mapping.root_keypoint), 2] - first[motion.index(f.keypoint), 2]
                         for f in mapping.feet])
    if not human_leg > 0:
        raise InputError(f"motion: {motion.name}'s root keypoint {mapping.root_keypoint!r} is not above its feet at "
                         "frame 0", argument="motion")
    chain = _leg_chain_ratio(motion, mapping, kp, robot_at) if mapping.legs == "segments" else None
    leg_ratio = float(robot_leg / human_leg) if chain is None else chain
    return {"robot_at": robot_at, "keypoint_frames": kp, "leg_ratio": leg_ratio, "foot_rest": foot_rest,
            "root_rest": root_rest}


def _leg_chain_ratio(motion: Motion, mapping: Mapping, kp: dict, robot_at: dict) -> float | None:
    """``legs: segments``: the robot's legs over the human's as the lengths of their mapped segments
    from the root to the feet (the robot's at the URDF's zero configuration, the human's at frame 0:
    a skeleton's segments keep their lengths), or None without a skeleton (then the heights). The
    heights at a walk's first frame compare a bent human leg with the robot's straight one: Talos's
    scaled pelvis then stood as high as its straight legs reach, a swinging foot in front of it out
    of reach inside the velocity box."""
    if motion.parents is None:
        return None
    first = motion.positions[0]
    root = motion.index(mapping.root_keypoint)
    robot_leg, human_leg = [], []
    for f in mapping.feet:
        r = h = 0.0
        j = motion.index(f.keypoint)
        while j != root:
            a = motion.parents[j]
            while a >= 0 and motion.joint_names[a] not in kp:
                a = motion.parents[a]
            if a < 0:
                return None
            r += float(np.linalg.norm(robot_at[kp[motion.joint_names[j]]] - robot_at[kp[motion.joint_names[a]]]))
            h += float(np.linalg.norm(first[j] - first[a]))
            j = a
        robot_leg.append(r)
        human_leg.append(h)
    return float(np.mean(robot_leg) / np.mean(human_leg)) if np.mean(human_leg) > 0 else None


def _scaled(src: np.ndarray, motion: Motion, mapping: Mapping, calib: dict) -> np.ndarray:
    """The source keypoints ``(T, J, 3)`` (floor at z = 0) scaled to the robot (see the module docstring)."""
    if mapping.scale != "segment":
        s = calib["leg_ratio"] if mapping.scale == "global" else float(mapping.scale)
        return _shifted(src * s, src, motion, mapping)
    if motion.parents is None:
        raise InputError(f"mapping: scale 'segment' needs the clip's skeleton (parents); {motion.name} has none: "
                         "use scale 'global'", argument="mapping")
    kp, robot_at = calib["keypoint_frames"], calib["robot_at"]
    out = src * calib["leg_ratio"]  # unmapped keypoints: the global scale
    root = motion.index(mapping.root_keypoint)
    order = _topological(motion.parents)
    for j in order:
        name = motion.joint_names[j]
        if j == root or name not in kp:
            continue
        a = motion.parents[j]
        while a >= 0 and motion.joint_names[a] not in kp:
            a = motion.parents[a]
        if a < 0:
            continue
        d = src[:, j] - src[:, a]
        human = np.linalg.norm(d, axis=-1, keepdims=True)
        robot = np.linalg.norm(robot_at[kp[name]] - robot_at[kp[motion.joint_names[a]]])
        out[:, j] = out[:, a] + d * (robot / np.maximum(human, 1e-9))
    return _shifted(out, src, motion, mapping)


def _shifted(out: np.ndarray, src: np.ndarray, motion: Motion, mapping: Mapping) -> np.ndarray:
    """The scaled keypoints ``out (T, J, 3)`` with the mapping's shifts: each keypoint moved by its
    own and its ancestors' (``FrameMap.shift``), turned by the clip's heading at each frame
    (:func:`_heading`)."""
    own = {motion.index(f.keypoint): np.asarray(f.shift, dtype=float) for f in mapping.frames if any(f.shift)}
    if not own:
        return out
    J = out.shape[1]
    total = np.zeros((J, 3))
    for j in range(J):
        a = j
        while a >= 0:
            total[j] += own.get(a, 0.0)
            a = motion.parents[a] if motion.parents is not None else -1
    return out + np.einsum("tab,jb->tja", _yaw_rotation(_heading(src, motion, mapping)), total)


def _topological(parents: tuple[int, ...]) -> list[int]:
    depth = []
    for j in range(len(parents)):
        d, a = 0, parents[j]
        while a >= 0:
            d, a = d + 1, parents[a]
        depth.append(d)
    return sorted(range(len(parents)), key=lambda j: depth[j])


# ----- the result --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RetargetResult:
    """Joint trajectories of ``C`` clips of up to ``T`` frames (shorter clips: rows past their end
    are NaN and ``valid`` False).

    Attributes:
        q: ``(C, T, dof)`` float64 joints in ``joint_names`` order [rad].
        base_pose: ``(C, T, 7)`` the floating base ``[x, y, z, qx, qy, qz, qw]`` in the world.
        success: ``(C, T)`` bool, Pinocchio's float64 verdict on every task at its tolerance (and, with
            ``check_collisions``, coal's that the answer does not touch itself).
        contact: ``(C, T, K)`` bool, the feet held on the floor (``contact_frames`` order).
        valid: ``(C, T)`` bool, frames that exist in the clip.
        pos_err: ``(C, T, F)`` float64 every task frame's position error [m] (``frames`` order: the
            feet first, then the mapping's position tasks).
        target_feet: ``(C, T, K, 4, 4)`` the feet's targets (held while they stand).
        target_positions: ``(C, T, P, 3)`` the position tasks' targets (the scaled keypoints).
        metrics: one dict per clip (see :func:`retarget`).
        clips, frames, joint_names, contact_frames: names; fps: the clips' frame rate.
        timings: ``{"solve": s, "metrics": s, "self_collisions": s (of the metrics'), "total": s}``
            (``solve``: the solves, their Pinocchio verdicts, fallbacks and re-solves; ``self_collisions``:
            coal's verdicts, those of re-solved frames included).
    """

    q: np.ndarray
    base_pose: np.ndarray
    success: np.ndarray
    contact: np.ndarray
    valid: np.ndarray
    pos_err: np.ndarray
    target_feet: np.ndarray
    target_positions: np.ndarray
    metrics: list[dict]
    clips: tuple[str, ...]
    frames: tuple[str, ...]
    joint_names: tuple[str, ...]
    contact_frames: tuple[str, ...]
    fps: float
    timings: dict = field(default_factory=dict)

    def clip_index(self, clip: int | str) -> int:
        """The index in ``clips`` of ``clip``: an index, or the name of exactly one of the clips."""
        if isinstance(clip, str):
            if self.clips.count(clip) != 1:
                raise InputError(f"clip: {clip!r} names {self.clips.count(clip)} of the result's clips "
                                 f"{list(self.clips)}; expected exactly one (pass its index)", argument="clip")
            return self.clips.index(clip)
        if not is_integer(clip):
            raise InputTypeError(f"clip: expected an index or a clip name, got {type(clip).__name__}",
                                 argument="clip")
        return check_int("clip", clip, low=0, high=len(self.clips) - 1)

    @property
    def frames_per_s(self) -> float:
        """Frames retargeted per second of the whole call."""
        return float(self.valid.sum() / max(self.timings.get("total", 0.0), 1e-12))

    def save(self, out: str | Path) -> Path:
        """Write ``out/retarget.parquet`` (one row per frame: ``clip``, ``frame``, ``q``, ``base_pose``
        ``[x, y, z, qx, qy, qz, qw]``, ``contact`` (one flag per ``contact_frames``), ``success``,
        ``pos_err`` (one per ``frames``); metadata ``batchik.joint_names``, ``batchik.contact_frames``,
        ``batchik.frames``, ``batchik.fps``) and ``out/metrics.json`` (one dict per clip). ``out`` is
        created; an existing file of those names is replaced (written whole, then renamed)."""
        import json

        import pyarrow as pa
        import pyarrow.parquet as pq

        out = Path(out)
        if out.exists() and not out.is_dir():
            raise InputError(f"out: {out} is a file; expected a folder", argument="out")
        if not out.parent.is_dir():
            raise InputError(f"out: the parent folder of {out} does not exist", argument="out")
        out.mkdir(exist_ok=True)
        c, t = np.nonzero(self.valid)

        def rows(a):  # (C, T, n) -> a list column of the valid rows
            flat = a[c, t].reshape(len(c), -1)
            return pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), flat.shape[1])

        table = pa.table({
            "clip": pa.array([self.clips[i] for i in c]), "frame": pa.array(t.astype(np.int32)),
            "q": rows(self.q), "base_pose": rows(self.base_pose), "contact": rows(self.contact),
            "success": pa.array(self.success[c, t]), "pos_err": rows(self.pos_err),
        })
        meta = {"batchik.joint_names": self.joint_names, "batchik.contact_frames": self.contact_frames,
                "batchik.frames": self.frames, "batchik.fps": self.fps}
        table = table.replace_schema_metadata({k: json.dumps(v) for k, v in meta.items()})
        for name, write in (("retarget.parquet", lambda p: pq.write_table(table, p)),
                            ("metrics.json", lambda p: p.write_text(json.dumps(self.metrics, indent=1) + "\n"))):
            tmp = out / f".{name}.tmp"
            write(tmp)
            tmp.replace(out / name)
        return out


def retarget(robot, motions, mapping=None, *, dtype: torch.dtype = torch.float64,
             device=None, generator: int = 0, velocity_limits: bool = True, self_collision: bool = False,
             check_collisions: bool = True, smooth: float = 0.5, com: float | bool | None = None,
             **solve_settings) -> RetargetResult:
    """Retarget clips of human keypoints to a floating-base humanoid (see the module docstring).

    Args:
        robot: a bundled robot name (``"g1"``, ``"talos"``) or a loaded floating-base :class:`Robot`.
        motions: a :class:`Motion`, a clip name or file (:func:`batchik.motion.load_motion`), or a list of
            them (one frame rate).
        mapping: a :class:`Mapping`, a YAML path, a dict, or None: the robot's shipped mapping.
        dtype, device: the solver's.
        generator: the solves' random stream (an int).
        velocity_limits: keep every frame after the first within ``q_prev +- v_max / fps`` of the
            clip's previous one (``robot.velocity_limits``, the URDF's); a frame that cannot be
            reached inside that box is reported unsolved, never solved by breaking it. False: no box.
        self_collision: add :class:`batchik.SelfCollision` to every frame's tasks (its answers then
            kept clear of the robot's own links; the batched LM, several times slower).
        check_collisions: judge every answer on the URDF's meshes (coal's broad phase, one pass over
            every clip's frames: ~0.1-0.2 ms a frame, and ~1 s to load the meshes on a robot's first
            call), solve a clip again from its first answer that touches itself (that frame with the
            self-collision task; a frame still touching is not ``success``) and count
            ``self_collisions``; False: none of it (``self_collisions`` None).
        com: on frames where every source foot stands, the centre of mass's ground projection at least
            this margin [m] inside the convex hull of the feet's soles (``True``: :data:`COM_MARGIN`;
            None or False: not asked), solved as part of the frame's problem and judged by Pinocchio
            (``success`` needs it there); see docs/DESIGN.md, "Retargeting: the centre of mass". Not
            with ``self_collision``.
        smooth: in ``[0, 1]``: a later frame's refinement starts from the previous answer moved on by
            this fraction of its last step (inside the velocity box), not from the previous answer:
            the LM stops at the first answer within the tolerances near its seed, and a seed that
            keeps the motion's velocity lands where the motion goes, not where it was. With the
            refinement inside the velocity box, on 4 s variants of the shipped clips, 0.5 (the
            default) against 0 (the previous answer): Talos's (16 clips) frames left unsolved 15 ->
            1 of 1,920, 4x faster (112 -> 30 frames solved again), sliding 2.0 -> 1.0 mm; G1's (64
            clips) jitter 29.6 -> 12.5 rad/s^2, sliding 1.45 -> 1.14 mm, but its lowest point 0.44
            mm under the floor (0.10) and 3-10 self-collision frames of 7,680 (0; now solved again,
            ``check_collisions``). At 0.7 G1's arms swing through its torso more often (33
            self-collision frames of 1,920). (Measured before the refinement was damped,
            :data:`_DAMPED`.)
        solve_settings: passed on to every frame's :func:`batchik.solve` (by default frame 0 gets 8
            seeds and restarts, the others the previous answer alone, 40 iterations, no restarts, on
            the compiled tree kernel where it applies, damped by :data:`_DAMPED`).

    Returns:
        A :class:`RetargetResult`; ``metrics[c]`` holds ``frames``, ``success_rate``,
        ``foot_sliding_max`` / ``foot_sliding_mean`` [m per frame, standing feet],
        ``floor_penetration_max`` [m], ``limit_violations`` (joint values outside the URDF limits),
        ``velocity_violations`` (joint steps faster than the URDF velocity limits), ``jitter``
        [rad/s^2], ``tracking_error`` ``{keypoint: mean m}``, ``self_collisions`` (frames whose
        answer touches itself on the URDF's collision meshes, SRDF pairs excepted; Pinocchio + coal),
        ``fallback_frames`` (frames whose refined answer was unsolved or outside the velocity box,
        solved again by velocity-capped differential IK), ``collision_retries`` (frames whose answer
        touched itself, solved again with the self-collision task); with ``com``, ``com_frames`` (frames where
        it is asked), ``com_met`` and ``com_outside_max`` [m] (the CoM's ground projection's worst
        distance past the margin). ``timings``: ``solve``, ``metrics`` (``self_collisions`` of it),
        ``total`` [s].
    """
    from . import problem, velocity
    from .solver import solve
    from .solver.threads import solve_threads, torch_threads

    velocity_limits = check_bool("velocity_limits", velocity_limits)
    self_collision = check_bool("self_collision", self_collision)
    check_collisions = check_bool("check_collisions", check_collisions)
    smooth = check_number("smooth", smooth, low=0.0, high=1.0)
    com_margin = _com_margin(com)
    if com_margin is not None and self_collision:
        raise InputError("com: not supported with self_collision yet (the solver takes no centre-of-mass task "
                         "beside a collision task); drop one of the two", argument="com")

    started = time.perf_counter()
    if not isinstance(motions, (list, tuple)):
        motions = [motions]
    if not motions:
        raise InputError("motions: expected at least one clip", argument="motions")
    motions = [load_motion(m) for m in motions]
    fps = motions[0].fps
    if any(abs(m.fps - fps) > 1e-9 for m in motions):
        raise InputError(f"motions: clips of one call share a frame rate, got {sorted({m.fps for m in motions})}",
                         argument="motions")
    if mapping is None:
        name = robot if isinstance(robot, str) else robot.name
        if name not in MAPPINGS:
            raise InputError(f"mapping: {name} has no shipped mapping ({', '.join(MAPPINGS)}); give one",
                             argument="mapping")
        mapping = name
    mapping = load_mapping(mapping)
    if com_margin is not None and len(mapping.feet) < 2:
        raise InputError(f"com: the support polygon is the feet's soles; the mapping has {len(mapping.feet)} "
                         "foot (expected 2 or more)", argument="com")
    com_spec = None if com_margin is None else _com_spec(mapping, com_margin)
    task_frames = [f.frame for f in mapping.feet] + [f.frame for f in mapping.tasks]
    # (a root task's frame is solved for last; the result's frames and errors are the others')
    solve_frames = task_frames + [mapping.root_frame] * mapping.root_task
    if isinstance(robot, str):
        robot = _loaded_robot(robot, tuple(solve_frames), dtype, device, _file_stamp(robot))
    if not robot.floating:
        raise InputError(f"robot: retargeting moves a floating base; {robot.name} is loaded with a fixed one",
                         argument="robot")
    body = _Body(robot)
    sole = {f.frame: body.sole_height(f.frame) for f in mapping.feet}
    clips = []
    for m in motions:
        calib = _calibrate(m, mapping, body)
        clips.append((_targets(m, mapping, body, sole, calib), calib))
    C, T = len(motions), max(m.frames for m in motions)
    dof = robot.dof
    q = np.full((C, T, dof), np.nan)
    base = np.full((C, T, 7), np.nan)
    success = np.zeros((C, T), dtype=bool)
    valid = np.array([[t < m.frames for t in range(T)] for m in motions])
    F = len(task_frames)
    pos_err = np.full((C, T, F), np.nan)
    # frame 0: the zero configuration standing under the source's pelvis, facing its heading
    q_prev = torch.zeros(C, dof, dtype=robot.dtype, device=robot.device)
    lo, hi = (torch.tensor(x, dtype=robot.dtype, device=robot.device) for x in robot.limits64)
    q_prev = torch.clamp(q_prev, lo, hi)
    base_prev = np.zeros((C, 7))
    standing = body.placements(body.pin.neutral(body.model), [body.frame_id(mapping.root_frame)])[0]
    for c, (tg, _) in enumerate(clips):
        base_prev[c, :2] = tg.root[0, :2]
        base_prev[c, 2] = standing[2, 3] + np.mean([sole[f.frame] for f in mapping.feet]) - \
            np.mean([body.placements(body.pin.neutral(body.model), [body.frame_id(f.frame)])[0][2, 3]
                     for f in mapping.feet])
        half = 0.5 * tg.root_yaw[0]
        base_prev[c, 3:] = [0.0, 0.0, math.sin(half), math.cos(half)]
    base_prev = torch.as_tensor(base_prev, dtype=robot.dtype, device=robot.device)
    t_solve = 0.0
    # the velocity box of a frame: each joint within q_prev +- v_max dt (a hair inside, so that the
    # float64 steps the metrics measure stay under the limit after rounding)
    step_max = (robot.velocity_limits.double() / fps * (1.0 - _BOX_MARGIN)).to(robot.device)
    if not velocity_limits:
        step_max = torch.full_like(step_max, math.inf)
    fell_back = np.zeros((C, T), dtype=bool)  # (a frame solved again for its CoM counted once)
    resolved = np.zeros((C, T), dtype=bool)  # frames solved again with the self-collision task
    collided = np.zeros((C, T), dtype=bool) if check_collisions else None  # coal's verdicts on the answers
    t_collisions = 0.0
    # the solves' own rule for the loop's torch threads, its fallbacks' included (one below
    # SMALL_PROBLEMS rows): beside other load two threads made a batched Cholesky of 6 rows 13 ms
    # against 0.03 ms on one, and the fallbacks' Gauss-Newton steps ran at that pace
    loop_threads = torch_threads(solve_threads(solve_settings.get("threads"), C, robot.device))
    q_start, base_start = q_prev, base_prev

    def prev_answers(t: int, back: int):  # every clip's answers at frame t - back (the standing start before 0)
        if t - back < 0:
            return q_start, base_start
        return (torch.as_tensor(q[:, t - back], dtype=robot.dtype, device=robot.device),
                torch.as_tensor(base[:, t - back], dtype=robot.dtype, device=robot.device))

    def frames_from(start: np.ndarray, check: bool) -> None:
        # every clip's frames from its ``start`` on, in time (each from the clip's answer at t - 1);
        # ``check``: coal's verdict on each answer as it comes, one touching itself solved again
        nonlocal t_solve, t_collisions
        for t in range(int(start.min()), T):
            rows = np.nonzero(valid[:, t] & (start <= t))[0]
            if not rows.size:
                continue
            (q_prev, base_prev), (q_prev2, base_prev2) = prev_answers(t, 1), prev_answers(t, 2)
            fell_back[rows, t] = resolved[rows, t] = False
            feet_t = np.stack([clips[c][0].feet[t] for c in rows])  # (n, K, 4, 4)
            pos_t = np.stack([clips[c][0].positions[t] for c in rows])  # (n, P, 3)
            root_t = np.stack([clips[c][0].root_pose[t] for c in rows]) if mapping.root_task else None
            # the rows whose feet all stand: where the CoM is asked
            stands = np.zeros(len(rows), dtype=bool) if com_spec is None else \
                np.array([bool(clips[c][0].contact[t].all()) for c in rows])

            def frame_tasks(index, with_com=False, with_collision=False):  # the tasks of rows ``index`` (of ``rows``)
                tasks = [problem.Pose(f.frame, feet_t[index, k], pos_tol=mapping.foot_pos_tol,
                                      rot_tol=mapping.foot_rot_tol, pos_weight=mapping.foot_weight,
                                      rot_weight=mapping.foot_weight) for k, f in enumerate(mapping.feet)]
                for k, f in enumerate(mapping.tasks):
                    M = np.tile(np.eye(4), (len(index), 1, 1))
                    M[:, :3, 3] = pos_t[index, k]
                    tasks.append(problem.Position(f.frame, M, pos_tol=f.pos_tol, pos_weight=f.weight))
                if mapping.root_task:
                    tasks.append(problem.Pose(mapping.root_frame, root_t[index], pos_tol=mapping.root_pos_tol,
                                              rot_tol=mapping.root_rot_tol, pos_weight=mapping.root_weight,
                                              rot_weight=mapping.root_weight))
                if self_collision or with_collision:
                    tasks.append(problem.SelfCollision())
                if with_com:
                    tasks.append(com_spec)
                return tasks

            def solve_rows(every, with_com=False, with_collision=False):  # this frame's answers of rows ``every``
                # (of ``rows``): q, base, ok; ``with_collision``: the self-collision task stacked, seeded with the
                # previous answer itself (clear of itself: the carried-on seed is what led the arms into the body)
                sel = torch.as_tensor(rows[every], device=robot.device)
                collision = self_collision or with_collision
                if t == 0:
                    # no previous frame, no velocity box: the standing start refined first (a random seed can
                    # land on a twisted branch: the waist yawed by 100 degrees, unwound over the next frames),
                    # a search (seeds, restarts) only for the rows it leaves unsolved
                    res = solve(robot, frame_tasks(every, with_com, with_collision), initial_q=q_prev[sel],
                                initial_base_pose=base_prev[sel], generator=generator,
                                **{**_REFINE, "max_iters": 150, **solve_settings})
                    q_t, base_t, ok = res.q.detach().clone(), res.base_pose.detach().clone(), res.success.cpu().numpy()
                    redo = np.nonzero(~ok)[0]
                    if redo.size:
                        at = sel[torch.as_tensor(redo, device=robot.device)]
                        res = solve(robot, frame_tasks(every[redo], with_com, with_collision), initial_q=q_prev[at],
                                    initial_base_pose=base_prev[at], generator=generator,
                                    **{"seeds_per_target": 8, "engine": _REFINE["engine"], **solve_settings})
                        back = torch.as_tensor(redo, device=robot.device)
                        q_t[back] = res.q.detach().to(q_t.dtype)
                        base_t[back] = res.base_pose.detach().to(base_t.dtype)
                        ok[redo] = res.success.cpu().numpy()
                else:
                    # the previous answer refined (the nearest solution: no jump to another branch), kept where
                    # it is solved inside the velocity box
                    seed_q, seed_base = q_prev[sel], base_prev[sel]
                    if smooth and t >= 2 and not with_collision:
                        seed_q, seed_base = _predicted(q_prev[sel], q_prev2[sel], base_prev[sel], base_prev2[sel],
                                                       step_max, lo, hi, smooth)
                    boxed = _solve_in_box(
                        robot, frame_tasks(every, with_com, with_collision), seed_q, seed_base, q_prev[sel], step_max,
                        generator + t, solve_settings)
                    if boxed is not None:
                        q_t, base_t, ok = (boxed[0].to(robot.device), boxed[1].to(robot.device), boxed[2])
                    else:
                        res = solve(robot, frame_tasks(every, with_com, with_collision), initial_q=seed_q,
                                    initial_base_pose=seed_base, generator=generator + t,
                                    **{**_REFINE, **solve_settings})
                        q_t, base_t = res.q.detach().clone(), res.base_pose.detach().clone()
                        ok = res.success.cpu().numpy()
                    step = (q_t.to(torch.float64) - q_prev[sel].to(torch.float64)).abs()
                    inside = (step <= step_max).all(-1).cpu().numpy()
                    redo = np.nonzero(~(ok & inside))[0]
                    if redo.size:
                        fell_back[rows[every[redo]], t] = True
                        at = sel[torch.as_tensor(redo, device=robot.device)]
                        back = torch.as_tensor(redo, device=robot.device)
                        tasks = frame_tasks(every[redo], with_com, with_collision)
                        boxed = None if collision else _boxed_steps(robot, q_prev[at], base_prev[at], tasks, step_max)
                        if boxed is not None:
                            q_t[back], base_t[back], ok[redo] = boxed
                        else:
                            # (collision tasks, or a robot of other frames than the mapping's: the velocity law,
                            # v scaled down as a whole to v_max over K steps of dt / K, inside the box too)
                            # (without the CoM, which it does not take: the CoM's verdict after the loop judges it)
                            tasks = [k for k in tasks if k is not com_spec]
                            tr = velocity.track(robot, q_prev[at], tasks, dt=1.0 / (fps * _TRACK_STEPS),
                                                gain=_TRACK_STEPS * fps, damping=_TRACK_DAMPING, max_steps=_TRACK_STEPS,
                                                base_pose=base_prev[at], velocity_limits=velocity_limits,
                                                **({"max_velocity": step_max.to(robot.dtype) * fps}
                                                   if velocity_limits else {}))
                            q_t[back] = tr.q.detach().to(q_t.dtype)
                            base_t[back] = tr.base_pose.detach().to(base_t.dtype)
                            ok[redo] = tr.converged.cpu().numpy()
                            if tr.collision_free is not None:
                                ok[redo] &= tr.collision_free.cpu().numpy()
                return q_t, base_t, ok

            s0 = time.perf_counter()
            with loop_threads:
                q_t, base_t, ok = solve_rows(np.arange(len(rows)))
            if stands.any():
                # an answer of the frame tasks alone whose CoM is where it is asked solves the frame's whole
                # problem; the others are solved again with the CoM task stacked (the batched LM: the
                # compiled kernel takes no such task, and most standing frames need none)
                part = np.nonzero(stands)[0]
                out = _com_outside(robot, com_spec, q_t[part].double().cpu().numpy(),
                                   base_t[part].double().cpu().numpy())
                part = part[out > com_spec.tol]
                if part.size:
                    back = torch.as_tensor(part, device=robot.device)
                    with loop_threads:
                        q_p, base_p, ok[part] = solve_rows(part, with_com=True)
                    q_t[back], base_t[back] = q_p.to(q_t.dtype), base_p.to(base_t.dtype)
            t_solve += time.perf_counter() - s0
            q[rows, t] = q_t.to(torch.float64).cpu().numpy()
            base[rows, t] = base_t.to(torch.float64).cpu().numpy()
            if check:
                # the next frame starts from this one: an answer touching itself is solved again now, with
                # the self-collision task, and one still touching is reported unsolved
                s0 = time.perf_counter()
                hit = _colliding(robot, q[rows, t], base[rows, t])
                t_collisions += time.perf_counter() - s0
                part = np.nonzero(hit)[0]
                if part.size:
                    s0 = time.perf_counter()
                    back = torch.as_tensor(part, device=robot.device)
                    with loop_threads:
                        q_p, base_p, ok_p = solve_rows(part, with_collision=True)
                    q_t[back], base_t[back] = q_p.to(q_t.dtype), base_p.to(base_t.dtype)
                    q[rows[part], t] = q_p.to(torch.float64).cpu().numpy()
                    base[rows[part], t] = base_p.to(torch.float64).cpu().numpy()
                    resolved[rows[part], t] = True
                    t_solve += time.perf_counter() - s0
                    s0 = time.perf_counter()
                    hit[part] = _colliding(robot, q[rows[part], t], base[rows[part], t])
                    t_collisions += time.perf_counter() - s0
                    ok[part] = ok_p & ~hit[part]
                collided[rows, t] = hit
            success[rows, t] = ok

    frames_from(np.zeros(C, dtype=np.int64), False)
    if check_collisions:
        # coal's verdict on the meshes, one broad-phase pass over every clip's frames. Nothing in the loop
        # looks at collisions (the mapping keeps the arms clear by where it puts the keypoints, and the
        # carried-on seed of ``smooth`` can still swing a forearm into the hips): a clip with an answer
        # touching itself is solved again from that frame on, that frame with the self-collision task, each
        # answer checked as it comes (a few clips: a pass per frame costs more than one over every frame)
        s0 = time.perf_counter()
        at = np.nonzero(valid)
        collided[at] = _colliding(robot, q[at], base[at])
        t_collisions += time.perf_counter() - s0
        touched = collided.any(axis=1)
        if touched.any():
            frames_from(np.where(touched, collided.argmax(axis=1), T), True)
    contact = np.zeros((C, T, len(mapping.feet)), dtype=bool)
    for c, (tg, _) in enumerate(clips):
        contact[c, : motions[c].frames] = tg.contact
    s0 = time.perf_counter()
    com_asked = valid & contact.all(-1) if com_spec is not None else None
    if com_asked is not None:  # Pinocchio's verdict on every frame where it is asked, whatever solved it
        com_out = np.zeros((C, T))
        at = np.nonzero(com_asked)
        com_out[at] = _com_outside(robot, com_spec, q[at], base[at])
        success &= ~com_asked | (com_out <= com_spec.tol)
    metrics = []
    at = np.nonzero(valid)  # (clip by clip, each clip's frames in order)
    M_all, low_all = _placed(body, mapping, q[at], base[at])
    ends = np.cumsum([0] + [m.frames for m in motions])
    for c in range(C):
        n = motions[c].frames
        m, pos_err[c, :n] = _measure(body, robot, mapping, motions[c], clips[c][0], q[c, :n], base[c, :n],
                                     success[c, :n], collided=None if collided is None else collided[c, :n],
                                     placed=(M_all[ends[c]:ends[c + 1]], low_all[ends[c]:ends[c + 1]]))
        m["fallback_frames"] = int(fell_back[c].sum())
        m["collision_retries"] = int(resolved[c].sum())
        if com_asked is not None:
            asked = com_asked[c, :n]
            m.update(com_frames=int(asked.sum()), com_met=int((asked & (com_out[c, :n] <= com_spec.tol)).sum()),
                     com_outside_max=float(com_out[c, :n][asked].max()) if asked.any() else 0.0)
        metrics.append(m)
    t_metrics = time.perf_counter() - s0 + t_collisions  # (coal's verdicts, taken in the loop, are metrics)
    target_feet = np.full((C, T, len(mapping.feet), 4, 4), np.nan)
    target_positions = np.full((C, T, len(mapping.tasks), 3), np.nan)
    for c, (tg, _) in enumerate(clips):
        target_feet[c, : motions[c].frames], target_positions[c, : motions[c].frames] = tg.feet, tg.positions
    return RetargetResult(q, base, success, contact, valid, pos_err, target_feet, target_positions, metrics,
                          tuple(m.name for m in motions),
                          tuple(task_frames), tuple(robot.joint_names), tuple(f.frame for f in mapping.feet), fps,
                          {"solve": t_solve, "metrics": t_metrics, "self_collisions": t_collisions,
                           "total": time.perf_counter() - started})


def _com_margin(com) -> float | None:
    """``retarget``'s ``com``: None / False (not asked), True (:data:`COM_MARGIN`) or a margin [m]."""
    if com is None or com is False:
        return None
    if com is True:
        return COM_MARGIN
    return check_number("com", com, low=0.0)


def _com_spec(mapping: Mapping, margin: float):
    """The CoM task of a frame whose feet all stand: its ground projection ``margin`` [m] inside the
    convex hull of the feet's soles (:func:`batchik.tasks.com.sole_corners`)."""
    from .problem import CenterOfMass

    return CenterOfMass(support=[f.frame for f in mapping.feet], margin=margin, tol=_COM_TOL, weight=_COM_WEIGHT)


def _com_outside(robot, spec, q: np.ndarray, base: np.ndarray) -> np.ndarray:
    """``(n,)`` how far [m] the CoM's ground projection of each answer ``q (n, dof)``, ``base (n, 7)``
    lies outside the feet's support polygon shrunk by the margin (0 inside): the task's own judge,
    ``pinocchio.centerOfMass`` and Pinocchio's placements of the soles, float64."""
    from dataclasses import replace

    from .tasks.frames import extra_tasks

    if not len(q):
        return np.zeros(0)
    oracle = robot.solver_robot.oracle
    cache = robot.__dict__.setdefault("_retarget_com", {})  # (the soles are read from the URDF's text)
    if spec not in cache:
        cache.clear()
        cache[spec] = extra_tasks(robot, [spec], 1, pos_tol=1.0, rot_tol=1.0)[0].to(torch.float64, "cpu")
    task = replace(cache[spec], n_rows=len(q))  # (a polygon's task has no per-row data)
    x = _solver_variables64(q, base)
    R, p, _ = oracle.frames(x)
    return task.judge(R, p, x, oracle)[0]


def _solver_variables64(q: np.ndarray, base: np.ndarray) -> np.ndarray:
    """``(n, 6 + dof)`` the solver robot's variables of answers ``q (n, dof)``, ``base (n, 7)``: the
    base's position and rotation vector (``kinematics.base_coordinates``'s, in numpy: torch's
    small-op overhead cost more than the checks), then the joints."""
    from scipy.spatial.transform import Rotation

    return np.concatenate([base[:, :3], Rotation.from_quat(base[:, 3:]).as_rotvec(), q], axis=1)


def _predicted(q1, q2, b1, b2, step_max, lo, hi, gain: float):
    """The seed of a frame: the previous answer ``q1`` moved on by ``gain`` times its last step
    ``q1 - q2`` (inside the velocity box and the limits), the base's position likewise and its
    rotation the previous one's."""
    step = (gain * (q1 - q2).to(torch.float64)).clamp(-step_max, step_max).to(q1.dtype)
    q = torch.minimum(torch.maximum(q1 + step, lo), hi)
    b = b1.clone()
    b[:, :3] = b1[:, :3] + gain * (b1[:, :3] - b2[:, :3])
    return q, b


_BOX_SETTINGS = frozenset({"max_iters", "max_step", "init_damping", "max_damping", "refine", "refine_iters",
                           "pos_tol", "rot_tol", "engine", "seeds_per_target", "restarts", "threads"})
"""The solve settings :func:`_solve_in_box` takes (the compiled kernel's); others go to ``batchik.solve``."""


def _solve_in_box(robot, tasks: list, seed_q: torch.Tensor, seed_base: torch.Tensor, q_prev: torch.Tensor,
                  step_max: torch.Tensor, generator: int, settings: dict):
    """A later frame's refinement: the compiled tree kernel from the seed ``seed_q (n, dof)``,
    ``seed_base (n, 7)`` with each joint's bounds its velocity box ``[max(lower, q_prev - step_max),
    min(upper, q_prev + step_max)]`` (the LM's held-joint rule at those sides, as at the limits: its
    answers never leave the box, and a joint on a side lets the others take over), judged by
    Pinocchio in float64 as ``batchik.solve`` judges (its finish, without the per-call checks,
    seeding and result building that cost more than the kernel at retargeting's batch sizes).

    Returns ``(q (n, dof), base_pose (n, 7), success (n,))`` (float64), or None where the kernel
    does not take the tasks or the settings (then ``batchik.solve``, boxed after)."""
    from .kinematics import base_pose7
    from .problem import CenterOfMass, to_arguments
    from .solver.compiled import compiled_lm, supports
    from .solver.config import SolveConfig, updated
    from .solver.problem import frames_problem
    from .solver.seeding import solver_generator

    settings = {**_REFINE, **_DAMPED, **settings}
    if any(isinstance(t, CenterOfMass) for t in tasks):  # (the kernel takes no such task)
        return None
    if set(settings) - _BOX_SETTINGS or settings["engine"] != "compiled" or settings["seeds_per_target"] != 1 \
            or settings["restarts"]:
        return None
    args = to_arguments(robot, tasks, entry="retarget")
    if args.robot is not robot or set(args.keywords) - {"frame_options", "frame_mask"}:
        return None
    cfg = updated(SolveConfig(), settings)
    problem = frames_problem(robot, args.targets, cfg, initial_q=None, differentiable=False, free_axis=None,
                             pos_bounds=None, rot_bounds=None, frame_mask=args.keywords.get("frame_mask"),
                             frame_options=args.keywords.get("frame_options"), self_collision=False, world=None,
                             margin=0.0, srdf=None, min_distance=False, stacklevel=2)
    solver, task64 = problem.robot, problem.task64.to(torch.float64, "cpu")
    if not supports(solver, task64):
        return None
    x = _solver_variables64(seed_q.detach().double().cpu().numpy(), seed_base.detach().double().cpu().numpy())
    lower, upper = (np.asarray(v, dtype=np.float64) for v in robot.limits64)
    prev = q_prev.detach().double().cpu().numpy()
    box = step_max.double().cpu().numpy()
    free = np.full((len(x), x.shape[1] - prev.shape[1]), np.inf)
    lo, hi = np.maximum(lower, prev - box), np.minimum(upper, prev + box)
    # (each side rounded inwards where it rounded out: an answer on a side must pass the float64
    # check |q - q_prev| <= step_max after the solve, or it is solved again by the fallback)
    lo = np.where(prev - lo > box, np.nextafter(lo, np.inf), lo)
    hi = np.where(hi - prev > box, np.nextafter(hi, -np.inf), hi)
    lo, hi = np.concatenate([-free, lo], axis=1), np.concatenate([free, hi], axis=1)
    x = np.minimum(np.maximum(x, lo), hi)  # (the kernel's seeds inside their box)
    gen = solver_generator(generator, robot.device)
    oracle = solver.oracle
    task = oracle.task(task64, rot_weight=cfg.rot_weight, pos_weight=cfg.pos_weight)
    lm = compiled_lm(solver, task64, x[:, None], cfg, gen, bounds=(lo, hi))
    x = np.minimum(np.maximum(lm.q[:, 0].double().cpu().numpy(), lo), hi)
    ok = np.asarray(oracle.judge(x, task, cfg.pos_tol, task.rot_tol(cfg.rot_tol)).success, dtype=bool)
    x = torch.from_numpy(x)
    return x[:, 6:], base_pose7(x[:, :6]), ok  # (the base pose as batchik.solve reports it)


def _boxed_steps(robot, q_prev: torch.Tensor, base_prev: torch.Tensor, tasks: list, step_max: torch.Tensor):
    """The frame's answer for rows whose refined one is unsolved or outside the velocity box: damped
    Gauss-Newton steps from the previous answer ``q_prev (n, dof)``, ``base_prev (n, 7)`` on the
    frame tasks ``tasks``, each joint inside its box ``[max(lower, q_prev - step_max), min(upper,
    q_prev + step_max)]`` (a joint on a side of its box that the step pushes outwards is held and the
    step solved again without it: the other joints take over, as the LM does at the limits; then the
    step is clipped into the box; a trial that raises the cost is retried at a quarter of the step).
    A box per joint, not ``v`` scaled down as a whole: a joint at its limit does not slow the others
    down (measured on Talos's clips with the mapping of that time: 72% of the frames solved, against
    36% by ``velocity.track``'s ``v`` scaled as a whole).

    Returns ``(q (n, dof), base_pose (n, 7), success (n,))`` (Pinocchio's float64 verdict on every
    task at its tolerance), or None where the tasks' robot is not ``robot`` itself."""
    from .kinematics import base_pose7, solver_variables, wrap_base_rotation
    from .problem import CenterOfMass, to_arguments
    from .tasks import frames_task
    from .tasks.frames import extra_tasks
    from .velocity import task_velocity

    # (the CoM stacked after the frames, as the solve does; to_arguments takes it for batchik.solve only)
    specs = [t for t in tasks if isinstance(t, CenterOfMass)]
    args = to_arguments(robot, [t for t in tasks if not isinstance(t, CenterOfMass)], entry="retarget")
    if args.robot is not robot:
        return None
    solver, x = solver_variables(robot, q_prev, base_prev)
    x = x.detach().clone()
    lower, upper = (torch.tensor(np.array(v), dtype=torch.float64) for v in robot.limits64)
    q64 = q_prev.detach().to(torch.float64).cpu()
    free = torch.full((len(x), 6), math.inf, dtype=torch.float64)
    lo = torch.cat([-free, torch.maximum(lower, q64 - step_max.cpu())], dim=1)
    hi = torch.cat([free, torch.minimum(upper, q64 + step_max.cpu())], dim=1)
    lo_t, hi_t = lo.to(x.dtype).to(x.device), hi.to(x.dtype).to(x.device)
    # (float32: each side rounded inwards, so that the float64 step stays inside the float64 box)
    if x.dtype != torch.float64:
        lo_t = torch.where(lo_t.double().cpu().to(x.device) < lo.to(x.device), torch.nextafter(lo_t, hi_t), lo_t)
        hi_t = torch.where(hi_t.double().cpu().to(x.device) > hi.to(x.device), torch.nextafter(hi_t, lo_t), hi_t)
    opts = {k: v for k, v in args.keywords.items() if k == "frame_options" and v}
    extras = extra_tasks(robot, specs, len(x), pos_tol=1.0, rot_tol=1.0) if specs else ()
    targets = torch.as_tensor(args.targets)
    if targets.shape[-1] == 7:
        from .lie import pose7_to_matrix

        targets = pose7_to_matrix(targets)
    task = frames_task(targets.to(x.dtype).to(x.device), robot.frames, pos_tol=1.0, rot_tol=1.0,
                       extras=tuple(e.to(x.dtype, x.device) for e in extras), **opts)
    def step(x):  # the damped Gauss-Newton step at x and the cost |e|^2 there
        v, e, _, _ = task_velocity(solver, x, task, 1.0, _BOX_DAMPING, None, 0.0, hold_limits=True,
                                   limits=(lo_t, hi_t))
        return v, e.reshape(len(x), -1).square().sum(-1)

    v, cost = step(x)
    scale = torch.ones(len(x), 1, dtype=x.dtype, device=x.device)
    task64 = frames_task(targets.to(torch.float64).cpu(), robot.frames, pos_tol=1.0, rot_tol=1.0,
                         extras=tuple(e.to(torch.float64, "cpu") for e in extras), **opts)
    for i in range(_BOX_ITERS):
        if i == _BOX_CHECK and solver.oracle.judge(x.detach().double().cpu().numpy(), task64, 1.0,
                                                   task64.rot_tol(1.0)).success.all():
            break  # (a step costs ~0.1 s on a loaded machine: most frames are caught up by then)
        # a row keeps a trial that lowers its cost (and lengthens its next step), else it tries a
        # quarter of the step again from where it was: the cost never rises, the base cannot run off
        trial = wrap_base_rotation(torch.minimum(torch.maximum(x + scale * v, lo_t), hi_t))
        v_trial, cost_trial = step(trial)
        better = (cost_trial < cost)[:, None]
        x = torch.where(better, trial, x)
        v = torch.where(better, v_trial, v)
        cost = torch.where(better[:, 0], cost_trial, cost)
        scale = torch.where(better, (2 * scale).clamp_max(1.0), scale / 4)
    verdict = solver.oracle.judge(x.detach().double().cpu().numpy(), task64, 1.0, task64.rot_tol(1.0))
    return x[:, 6:], base_pose7(x[:, :6]), verdict.success


@functools.lru_cache(maxsize=4)
def _loaded_robot(name: str, frames: tuple[str, ...], dtype: torch.dtype, device, stamp):
    """``load_robot(name, frames)`` with a floating base, kept for the next call: the robot carries
    its Pinocchio model, collision model and coal's broad-phase managers, which cost seconds to
    build (``stamp``: a URDF file's modification time, so that an edited file is read again)."""
    from . import loading

    return loading.load_robot(name, list(frames), floating_base=True, dtype=dtype,
                              **({} if device is None else {"device": device}))


def _file_stamp(name: str):
    try:
        return Path(name).stat().st_mtime_ns
    except (OSError, ValueError):
        return None  # a bundled name


def _colliding(robot, q: np.ndarray, base: np.ndarray) -> np.ndarray:
    """``(n,)`` whether each answer ``q (n, dof)``, ``base (n, 7)`` touches itself on the URDF's
    meshes: :meth:`batchik.Oracle.collisions`' verdict with :func:`_self_collision_task` (a few
    answers: that call), from :data:`_POOL_MIN` answers the same pairs through Pinocchio's pool of
    broad-phase managers, every configuration in one call on torch's thread count (the same coal
    tests on the same pairs, without a Python call per configuration; tests/test_retarget.py checks
    the verdicts are the oracle's)."""
    import pinocchio as pin

    if not len(q):
        return np.zeros(0, dtype=bool)
    x = _solver_variables64(q, base)
    oracle = robot.solver_robot.oracle
    if len(q) < _POOL_MIN:
        free, _ = oracle.collisions(x, _self_collision_task(robot, len(q)))
        return ~free
    threads = max(1, torch.get_num_threads())  # (Pinocchio sets OpenMP's count to it: torch's own)
    pool = _collision_pool(robot, threads)
    # (every row at once: a Python call per row was 0.4 s of G1's 7,680 frames, the same values)
    configurations = np.asfortranarray(oracle.pinocchio.to_pinocchio_rows(x).T)
    return np.asarray(pin.computeCollisionsInParallel(threads, pool, configurations, True, False), dtype=bool)


def _collision_pool(robot, threads: int):
    """A pool of ``threads`` broad-phase managers over ``robot``'s solver robot's collision geometry
    with :func:`_self_collision_task`'s geometry pairs (as :meth:`batchik.Oracle.collisions` builds
    them: coal's default requests, no security margin between the robot's own links), kept on the
    robot: a pool copies the meshes (~0.1 s)."""
    import pinocchio as pin

    cache = robot.__dict__.setdefault("_retarget_collision_pool", {})
    if threads not in cache:
        oracle = robot.solver_robot.oracle
        model = _self_collision_task(robot, 1).model
        geometry = oracle.geometry_model("collision").copy()
        by_link: dict[str, list[int]] = {}
        for gi, link in enumerate(model.geometry_links):
            by_link.setdefault(link, []).append(gi)
        for a, b in model.link_pairs:
            for ga in by_link.get(a, ()):
                for gb in by_link.get(b, ()):
                    geometry.addCollisionPair(pin.CollisionPair(ga, gb))
        cache.clear()
        cache[threads] = pin.BroadPhaseManagerPool_DynamicAABBTreeCollisionManager(oracle.model, geometry, threads)
    return cache[threads]


def _self_collision_task(robot, rows: int):
    """The self-collision task of ``rows`` configurations of ``robot``'s solver robot: the link pairs
    its collision model checks (SRDF-disabled, adjacent and rigidly joined ones excepted), what
    :meth:`batchik.Oracle.collisions` judges on the URDF's meshes."""
    from .tasks.collision import collision_task

    return collision_task(robot.solver_robot, rows, self_collision=True)


def _placed(body: _Body, mapping: Mapping, q: np.ndarray, base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The task frames' world placements ``(T, F, 4, 4)`` (feet first) and the collision geometry's
    lowest points ``(T,)`` [m] at ``q (T, dof)``, ``base (T, 7)``: one forward-kinematics pass that
    feeds every metric."""
    oMi = body.joint_placements(q, base)  # (T, J, 4, 4)
    ids = [body.frame_id(f.frame) for f in (*mapping.feet, *mapping.tasks)]
    return body.frame_placements(oMi, ids), body.lowest_points(oMi)


def _metrics(body: _Body, robot, mapping: Mapping, motion: Motion, tg: _ClipTargets, q: np.ndarray,
             base: np.ndarray, success: np.ndarray, collide=None) -> dict:
    """One clip's quality, measured in float64 on the answers (see :func:`retarget`); ``collide``: a
    :func:`_self_collision_task` (or anything but None) to count ``self_collisions`` (by
    :func:`_colliding`, which makes its own of ``len(q)`` rows), or None."""
    return _measure(body, robot, mapping, motion, tg, q, base, success, collide)[0]


def _measure(body: _Body, robot, mapping: Mapping, motion: Motion, tg: _ClipTargets, q: np.ndarray,
             base: np.ndarray, success: np.ndarray, collide=None, collided=None,
             placed=None) -> tuple[dict, np.ndarray]:
    """:func:`_metrics` and the task frames' position errors ``(T, F)`` [m] (feet first), from one
    forward-kinematics pass over the clip's frames; ``collided (T,)``: :func:`_colliding`'s verdicts, measured
    already (then no ``collide``); ``placed``: the task frames' placements ``(T, F, 4, 4)`` and the
    lowest points ``(T,)`` of :func:`_placed`, measured already (every clip's frames in one pass)."""
    T = len(q)
    M, lowest = _placed(body, mapping, q, base) if placed is None else placed
    K = len(mapping.feet)
    feet, tracked = M[:, :K, :3, 3], M[:, K:, :3, 3]
    pos_err = np.concatenate([np.linalg.norm(feet - tg.feet[:, :, :3, 3], axis=-1),
                              np.linalg.norm(tracked - tg.positions, axis=-1)], axis=1)
    slide = []
    for k in range(K):
        both = tg.contact[1:, k] & tg.contact[:-1, k]
        slide.append(np.linalg.norm(np.diff(feet[:, k], axis=0), axis=-1)[both])
    slide = np.concatenate(slide) if slide else np.zeros(0)
    lo, hi = robot.limits64
    dt = 1.0 / motion.fps
    vel = np.abs(np.diff(q, axis=0)) / dt
    vmax = robot.velocity_limits.double().cpu().numpy()  # the URDF's, a mimic leader's the least of its followers'
    acc = np.abs(np.diff(q, n=2, axis=0)) / dt**2 if T > 2 else np.zeros((0, q.shape[1]))
    collisions = None
    if collided is not None:
        collisions = int(np.sum(collided))
    elif collide is not None:
        collisions = int(_colliding(robot, q, base).sum())
    return {
        "clip": motion.name,
        "frames": T,
        "success_rate": float(success.mean()),
        "foot_sliding_max": float(slide.max()) if slide.size else 0.0,
        "foot_sliding_mean": float(slide.mean()) if slide.size else 0.0,
        "floor_penetration_max": float(max(0.0, -lowest.min())),
        "limit_violations": int(((q < lo) | (q > hi)).sum()),
        "velocity_violations": int((vel > vmax).sum()),
        "jitter": float(acc.mean()) if acc.size else 0.0,
        "tracking_error": {f.keypoint: float(np.linalg.norm(tracked[:, k] - tg.positions[:, k], axis=-1).mean())
                           for k, f in enumerate(mapping.tasks)},
        "self_collisions": collisions,
    }, pos_err
