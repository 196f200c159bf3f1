"""A problem as data: what each frame must do, what the robot must not touch, what to prefer.

``batchik.solve(robot, tasks, **settings)`` takes a list of these tasks in place of its keyword
arguments::

    solve(robot, [Pose("left_sole_link", T_l), Pose("right_sole_link", T_r),
                  Position("gripper_left_base_link", T_g), FreeAxis("gripper_right_base_link", T_h, axis="z")])

* frame tasks, one per frame: :class:`Pose`, :class:`Position`, :class:`FreeAxis`, :class:`Bounds`,
  each with its targets ``(B, 4, 4)`` / ``(B, 7)`` (tensors or arrays; a tensor's graph is kept for
  ``differentiable=True``), its own tolerances and weights (``None``: the solve's settings), and an
  optional ``mask (B,)`` (False: that row has no target for the frame);
* collision tasks, at most one of each: :class:`SelfCollision`, :class:`Obstacles`;
* costs, any number: :class:`Posture`, :class:`LimitMargin` (lowered among the solutions).

:func:`to_arguments` turns the list, once, into the keyword call it stands for: the robot of exactly
the frames the tasks name (its variables are the joints that move one of them; the robot itself when
it has those frames, else ``batchik.loading.sub_robot``, built once per frame set), the targets stacked in that
robot's frame order, ``frame_options`` / ``frame_mask`` or, for one frame on a fixed base, the
single-frame keywords and settings, and the collision and cost keywords. The result reports the frames
in the task order: ``res.frames`` the frame tasks' frames, ``res.pos_err``, ``res.rot_err`` ``(B, F)``
(also for one frame task), ``res.task["frames"][k]`` the kind of frame task ``k``; ``res.q`` holds the
variables ``res.joint_names`` of the robot solved on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from .checks import check_bool, check_choice, check_number, check_poses, is_real, show_value
from .errors import FrameNotFoundError, InputError, InputTypeError, close_names

__all__ = [
    "Task",
    "FrameTask",
    "Pose",
    "Position",
    "FreeAxis",
    "Bounds",
    "Relative",
    "CenterOfMass",
    "SelfCollision",
    "Obstacles",
    "Posture",
    "LimitMargin",
    "GoalSet",
    "Nearest",
    "Arguments",
    "is_task_list",
    "to_arguments",
    "load_problem",
    "tasks_from_json",
    "problem_json",
    "MAX_PROBLEM_FILE_BYTES",
]


class Task:
    """Base of the public task classes (what :func:`batchik.solve` recognises as a task list)."""

    __slots__ = ()


# ----- frame tasks --------------------------------------------------------------------------------------


def _check_numbers(task, cls: str, names) -> None:
    """``task``'s tolerances (``*_tol``: > 0) and weights (>= 0) among ``names`` checked, None left as
    None (the solve's settings), each error naming ``cls.name``."""
    for name in names:
        value = getattr(task, name)
        if value is not None:
            object.__setattr__(task, name, check_number(f"{cls}.{name}", value, low=0.0, strict=name.endswith("_tol")))



@dataclass(frozen=True, eq=False)
class FrameTask(Task):
    """What one end frame (a link of the URDF) must reach, for ``B`` targets.

    Attributes:
        frame: the link name.
        targets: ``(B, 4, 4)`` poses or ``(B, 7)`` ``[x, y, z, qx, qy, qz, qw]`` in the robot's base
            frame (the world frame for a floating base) [m]; a tensor (its graph kept) or an array;
            one pose ``(4, 4)`` / ``(7,)`` is ``B = 1``.
        mask: ``(B,)`` bool or None: False where a row has no target for this frame.
        pos_tol, rot_tol: this frame's tolerances [m], [rad] (None: the solve's).
        pos_weight, rot_weight: this frame's residual weights (None: the solve's).
    """

    frame: str
    targets: object = None
    mask: object = field(default=None, kw_only=True)

    _numbers = ()  # (not annotated: class constants, no fields) the numbers options() passes on

    def __post_init__(self) -> None:
        cls = type(self).__name__
        if not isinstance(self.frame, str) or not self.frame:
            raise InputTypeError(f"{cls}.frame: expected a link name (non-empty str), got {show_value(self.frame)}",
                                 argument=f"{cls}.frame")
        targets = self.targets
        if targets is None:  # drawn by the entry point (generate_dataset), not given
            self._check_numbers(cls)
            if self.mask is not None:
                raise InputError(f"{cls}.mask: a mask goes with targets (one per target), and none are given",
                                 argument=f"{cls}.mask")
            return
        if not isinstance(targets, (torch.Tensor, np.ndarray)):
            try:
                targets = np.asarray(targets, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputTypeError(f"{cls}.targets: expected a tensor or array of poses (B, 4, 4) or (B, 7), got "
                                     f"{show_value(self.targets)}", argument=f"{cls}.targets") from None
        shape = tuple(targets.shape)
        # (B, W, 4, 4) / (B, W, 7): B paths of W waypoints (solve_path)
        dims = ("B", "W") if len(shape) == (4 if shape[-2:] == (4, 4) else 3) else ("B",)
        try:
            check_poses(f"{cls}.targets", targets, dims=dims, single=True, dtype=None)  # values too: finite, rigid
        except (InputError, InputTypeError) as exc:
            exc.argument = f"{cls}.targets"  # (the value checks of lie.as_poses name no argument)
            raise
        if shape in ((4, 4), (7,)):
            targets = targets[None]
        object.__setattr__(self, "targets", targets)
        self._check_numbers(cls)
        if self.mask is not None:
            object.__setattr__(self, "mask", _check_mask(f"{cls}.mask", self.mask, self.rows))

    def _check_numbers(self, cls: str) -> None:
        _check_numbers(self, cls, self._numbers)

    @property
    def rows(self) -> int | None:
        """``B``, the number of targets (of paths for waypoints); None without targets."""
        return None if self.targets is None else int(self.targets.shape[0])

    @property
    def waypoints(self) -> int | None:
        """``W`` for targets ``(B, W, 4, 4)`` / ``(B, W, 7)`` (paths of waypoints), else None."""
        t = self.targets
        if t is None or t.ndim != (4 if tuple(t.shape[-2:]) == (4, 4) else 3):
            return None
        return int(t.shape[1])

    def options(self) -> dict:
        """This frame's ``frame_options`` (``batchik.solve``): its kind and the numbers given."""
        return {name: getattr(self, name) for name in self._numbers if getattr(self, name) is not None}

    def describe(self) -> str:
        return f"{type(self).__name__}({self.frame!r})"


@dataclass(frozen=True, eq=False)
class Pose(FrameTask):
    """The frame's full pose: ``pos_err <= pos_tol`` and ``rot_err <= rot_tol``."""

    pos_tol: float | None = None
    rot_tol: float | None = None
    pos_weight: float | None = None
    rot_weight: float | None = None

    _numbers = ("pos_tol", "rot_tol", "pos_weight", "rot_weight")


@dataclass(frozen=True, eq=False)
class Position(FrameTask):
    """The frame's position only (its rotation free): ``pos_err <= pos_tol``; ``rot_err`` is reported,
    not judged."""

    pos_tol: float | None = None
    pos_weight: float | None = None

    _numbers = ("pos_tol", "pos_weight")

    def options(self) -> dict:
        return {"rot_weight": 0.0, **super().options()}


@dataclass(frozen=True, eq=False)
class FreeAxis(FrameTask):
    """The frame's position and one axis (``"x"``, ``"y"`` or ``"z"`` of the target frame): its
    rotation about that axis is free (a symmetric gripper, a suction cup); ``rot_err`` is the angle
    between the frame's axis and the target's."""

    axis: str = "z"
    pos_tol: float | None = None
    rot_tol: float | None = None
    pos_weight: float | None = None
    rot_weight: float | None = None

    _numbers = Pose._numbers

    def __post_init__(self) -> None:
        check_choice("FreeAxis.axis", self.axis, ("x", "y", "z"))
        super().__post_init__()

    def options(self) -> dict:
        return {"free_axis": self.axis, **super().options()}


@dataclass(frozen=True, eq=False)
class Bounds(FrameTask):
    """The frame anywhere in a box of the target frame: ``dp = R_t^T (p - p_t)`` within ``pos_bounds``
    ``(lo, hi)`` [m] and ``log3(R_t^T R)`` within ``rot_bounds`` [rad] (each ``(3,)`` or ``(B, 3)``,
    component-wise, within the tolerances); one of the two boxes given, the other is zero-width."""

    pos_bounds: object = None
    rot_bounds: object = None
    pos_tol: float | None = None
    rot_tol: float | None = None
    pos_weight: float | None = None
    rot_weight: float | None = None

    _numbers = Pose._numbers

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.pos_bounds is None and self.rot_bounds is None:
            raise InputError("Bounds.pos_bounds: expected pos_bounds and/or rot_bounds ((lo x3), (hi x3)), got neither",
                             argument="Bounds.pos_bounds")
        for name in ("pos_bounds", "rot_bounds"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _check_box(f"Bounds.{name}", value, self.rows))

    def options(self) -> dict:
        box = {name: getattr(self, name) for name in ("pos_bounds", "rot_bounds") if getattr(self, name) is not None}
        return {**box, **super().options()}


# ----- tasks on several frames, or on the whole robot -----------------------------------------------------

_RELATIVE_KINDS = ("pose", "position", "free_axis")


@dataclass(frozen=True, eq=False)
class Relative(Task):
    """Frame ``frame``'s pose seen from frame ``relative_to`` (both links of the robot): the error of
    ``T_B^-1 T_A`` against ``targets`` ``(B, 4, 4)`` / ``(B, 7)`` (A in B's axes [m]), as the frame
    task of ``kind`` defines it (``"pose"``, ``"position"``, ``"free_axis"`` with ``axis``);
    ``pos_err`` / ``rot_err`` are those of the relative pose (``batchik.tasks.relative``). Its own
    tolerances and weights (None: the solve's). Reported in ``res.frames`` as ``"A@B"``."""

    frame: str
    relative_to: str
    targets: object = None
    kind: str = "pose"
    axis: str = "z"
    pos_tol: float | None = None
    rot_tol: float | None = None
    pos_weight: float | None = None
    rot_weight: float | None = None

    def __post_init__(self) -> None:
        for name in ("frame", "relative_to"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise InputTypeError(f"Relative.{name}: expected a link name (non-empty str), got {show_value(value)}",
                                     argument=f"Relative.{name}")
        if self.frame == self.relative_to:
            raise InputError(f"Relative.relative_to: {self.frame!r} seen from itself is always the identity; "
                             "expected another frame", argument="Relative.relative_to")
        check_choice("Relative.kind", self.kind, _RELATIVE_KINDS)
        check_choice("Relative.axis", self.axis, ("x", "y", "z"))
        targets = self.targets
        if targets is None:
            raise InputError("Relative.targets: expected poses (B, 4, 4) or (B, 7) of the frame in relative_to, "
                             "got None", argument="Relative.targets")
        if not isinstance(targets, (torch.Tensor, np.ndarray)):
            try:
                targets = np.asarray(targets, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputTypeError(f"Relative.targets: expected a tensor or array of poses (B, 4, 4) or (B, 7), "
                                     f"got {show_value(self.targets)}", argument="Relative.targets") from None
        if isinstance(targets, torch.Tensor):
            targets = targets.detach()  # (not differentiable: the implicit gradients take frame targets only)
        try:
            check_poses("Relative.targets", targets, dims=("B",), single=True, dtype=None)
        except (InputError, InputTypeError) as exc:
            exc.argument = "Relative.targets"
            raise
        if tuple(targets.shape) in ((4, 4), (7,)):
            targets = targets[None]
        object.__setattr__(self, "targets", targets)
        _check_numbers(self, "Relative", ("pos_tol", "rot_tol", "pos_weight", "rot_weight"))

    @property
    def rows(self) -> int:
        return int(self.targets.shape[0])

    @property
    def frames(self) -> tuple[str, ...]:
        return (self.frame, self.relative_to)

    @property
    def name(self) -> str:
        return f"{self.frame}@{self.relative_to}"

    def describe(self) -> str:
        return f"Relative({self.frame!r}, {self.relative_to!r})"


@dataclass(frozen=True, eq=False)
class CenterOfMass(Task):
    """A floating-base robot's centre of mass (``pinocchio.centerOfMass``'s, from the URDF's inertias):
    at ``targets`` ``(B, 3)`` (or ``(3,)`` for every row) [m, world frame], or, with ``support``
    (link names), its ground projection (world xy) at least ``margin`` [m] inside the convex hull of
    those frames' sole rectangles (a link's collision box, else ``batchik.tasks.com.DEFAULT_SOLE``,
    0.20 x 0.10 m, centred on the frame); one of the two. ``tol`` [m]: its ``pos_err`` tolerance
    (None: the solve's ``pos_tol``); ``weight``: its residual's (None: 1). Reported in
    ``res.frames`` as ``"com"`` (``rot_err`` 0). The joints that move no task's frame are no variables
    and stay at zero (Pinocchio's neutral) for the CoM too: a task on a hand makes its arm a variable.
    See ``batchik.tasks.com``."""

    targets: object = None
    support: object = None
    margin: float = 0.0
    tol: float | None = None
    weight: float | None = None

    def __post_init__(self) -> None:
        if (self.targets is None) == (self.support is None):
            raise InputError("CenterOfMass: expected targets (B, 3) [m] or support (frame names), exactly one of "
                             f"the two, got {'both' if self.targets is not None else 'neither'}",
                             argument="CenterOfMass.targets")
        if self.targets is not None:
            t = self.targets
            try:
                a = np.asarray(t.detach().cpu() if isinstance(t, torch.Tensor) else t, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputTypeError(f"CenterOfMass.targets: expected points (B, 3) [m], got {show_value(t)}",
                                     argument="CenterOfMass.targets") from None
            if a.ndim not in (1, 2) or a.shape[-1] != 3 or not a.size:
                raise InputError(f"CenterOfMass.targets: expected points (B, 3) [m], got shape {a.shape}",
                                 argument="CenterOfMass.targets")
            if not np.isfinite(a).all():
                raise InputError("CenterOfMass.targets: holds NaN or inf", argument="CenterOfMass.targets")
            object.__setattr__(self, "targets", a.reshape(-1, 3))
        if self.support is not None:
            s = self.support
            if isinstance(s, str) or not isinstance(s, (list, tuple)) or not s or not all(
                    isinstance(f, str) and f for f in s):
                raise InputTypeError(f"CenterOfMass.support: expected a list of contact frame names (links), got "
                                     f"{show_value(s)}", argument="CenterOfMass.support")
            if len(set(s)) != len(s):
                raise InputError(f"CenterOfMass.support: a frame twice in {list(s)}", argument="CenterOfMass.support")
            object.__setattr__(self, "support", tuple(s))
        object.__setattr__(self, "margin", check_number("CenterOfMass.margin", self.margin, low=0.0))
        if self.tol is not None:
            object.__setattr__(self, "tol", check_number("CenterOfMass.tol", self.tol, low=0.0, strict=True))
        if self.weight is not None:
            object.__setattr__(self, "weight", check_number("CenterOfMass.weight", self.weight, low=0.0))

    @property
    def rows(self) -> int | None:
        """``B`` of point targets (one point is every row's: None); None for a support polygon."""
        return None if self.targets is None or len(self.targets) == 1 else int(len(self.targets))

    @property
    def frames(self) -> tuple[str, ...]:
        return () if self.support is None else tuple(self.support)

    name = "com"

    def describe(self) -> str:
        return "CenterOfMass()"


# ----- collision tasks and costs ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SelfCollision(Task):
    """The robot's link pairs must not touch (``solve(self_collision=True)``); ``srdf``: the SRDF of
    the pairs to skip (default: a bundled robot's own)."""

    srdf: str | None = None

    def __post_init__(self) -> None:
        import os

        if self.srdf is not None and not isinstance(self.srdf, (str, os.PathLike)):
            raise InputTypeError(f"SelfCollision.srdf: expected an SRDF path or None, got {show_value(self.srdf)}",
                                 argument="SelfCollision.srdf")


@dataclass(frozen=True, eq=False)
class Obstacles(Task):
    """The robot must keep ``margin`` [m] from the obstacles of ``world`` (a :class:`batchik.World`,
    its dict or list of dicts, or a JSON path; one world for every row, or one per row). An obstacle's
    ``"allowed_links"`` may touch it (a floor under the soles: ``{"pose": ..., "size": ...,
    "allowed_links": ["left_sole_link", "right_sole_link"]}``); every other link must clear it. For a
    robot of several frames or a floating base too (obstacles in the world frame)."""

    world: object
    margin: float = 0.0

    def __post_init__(self) -> None:
        from .collision.world import check_world

        world = check_world("Obstacles.world", self.world)
        if world is None:
            raise InputTypeError("Obstacles.world: expected a World, a dict, a list of dicts or a JSON path, got None",
                                 argument="Obstacles.world")
        object.__setattr__(self, "world", world)
        object.__setattr__(self, "margin", check_number("Obstacles.margin", self.margin, low=0.0, high=1.0))


@dataclass(frozen=True, eq=False)
class Posture(Task):
    """Prefer solutions near the posture ``q`` (``PostureCost``): ``(dof,)`` in the joint order of
    the robot passed to ``solve`` (``robot.joint_names``), or ``{joint name: value}`` (joints not
    named: free) [rad or m]; ``weight >= 0``. A joint that moves no task's frame is no variable: its
    value is not used."""

    q: object
    weight: float = 1.0

    def __post_init__(self) -> None:
        q = self.q
        if isinstance(q, Mapping):
            bad = [k for k, v in q.items() if not isinstance(k, str) or not is_real(v) or not math.isfinite(float(v))]
            if bad or not q:
                raise InputTypeError(f"Posture.q: expected {{joint name: finite number}}, got "
                                     f"{show_value(bad[0]) if bad else 'an empty dict'}", argument="Posture.q")
            q = {k: float(v) for k, v in q.items()}
        else:
            try:
                a = np.asarray(q.detach().cpu() if isinstance(q, torch.Tensor) else q, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputTypeError(f"Posture.q: expected a (dof,) array or a dict of joint values, got "
                                     f"{show_value(q)}", argument="Posture.q") from None
            if a.ndim != 1 or not a.size or not np.isfinite(a).all():
                raise InputError(f"Posture.q: expected a (dof,) array of finite values, got shape {a.shape}",
                                 argument="Posture.q")
            q = a
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "weight", check_number("Posture.weight", self.weight, low=0.0))


@dataclass(frozen=True, eq=False)
class LimitMargin(Task):
    """Prefer solutions at least ``margin`` [rad or m] from every joint limit (``LimitMarginCost``)."""

    margin: float
    weight: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "margin", check_number("LimitMargin.margin", self.margin, low=0.0))
        object.__setattr__(self, "weight", check_number("LimitMargin.weight", self.weight, low=0.0))


# ----- choices among goals and among solutions (batchik.solver.goalset) ---------------------------------

_GOAL_KINDS = ("pose", "position", "free_axis")


@dataclass(frozen=True, eq=False)
class GoalSet(Task):
    """The frame must reach any one of ``K`` goals per row (a part grasped from any of several poses).

    Success when one goal of a row is reached; ``IKResult.goal_index (B,)`` says which (-1 where none;
    of several reached, the one of the least error over the tolerances). Solved by
    :func:`batchik.solver.goalset.solve_choosing`: the goals ranked, then the solve's seeds on each
    row's most promising goal, then the other goals of the rows left unsolved.

    Attributes:
        frame: the link name.
        targets: ``(B, K, 4, 4)`` / ``(B, K, 7)`` goals in the robot's base frame (world for a floating
            base) [m]; one row ``(K, 4, 4)`` / ``(K, 7)`` is ``B = 1``.
        kind: ``"pose"``, ``"position"`` or ``"free_axis"`` (with ``axis``): what reaching a goal means,
            as :class:`Pose`, :class:`Position`, :class:`FreeAxis`.
        axis: the free axis of ``kind="free_axis"``.
        pos_tol, rot_tol, pos_weight, rot_weight: as the frame task's (None: the solve's).
    """

    frame: str
    targets: object
    kind: str = "pose"
    axis: str = "z"
    pos_tol: float | None = None
    rot_tol: float | None = None
    pos_weight: float | None = None
    rot_weight: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.frame, str) or not self.frame:
            raise InputTypeError(f"GoalSet.frame: expected a link name (non-empty str), got {show_value(self.frame)}",
                                 argument="GoalSet.frame")
        check_choice("GoalSet.kind", self.kind, _GOAL_KINDS)
        check_choice("GoalSet.axis", self.axis, ("x", "y", "z"))
        targets = self.targets
        if not isinstance(targets, (torch.Tensor, np.ndarray)):
            try:
                targets = np.asarray(targets, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputTypeError(f"GoalSet.targets: expected a tensor or array of goals (B, K, 4, 4) or "
                                     f"(B, K, 7), got {show_value(self.targets)}", argument="GoalSet.targets") from None
        if isinstance(targets, torch.Tensor):
            targets = targets.detach()
        shape = tuple(targets.shape)
        if len(shape) == (3 if shape[-2:] == (4, 4) else 2):  # one row of K goals
            targets = targets[None]
        try:
            poses = check_poses("GoalSet.targets", targets, dims=("B", "K"))  # float64 matrices
        except (InputError, InputTypeError) as exc:
            exc.argument = "GoalSet.targets"
            raise
        object.__setattr__(self, "targets", poses.cpu())
        _check_numbers(self, "GoalSet", ("pos_tol", "rot_tol", "pos_weight", "rot_weight"))

    @property
    def rows(self) -> int:
        """``B``."""
        return int(self.targets.shape[0])

    @property
    def goals(self) -> int:
        """``K``, the goals of each row."""
        return int(self.targets.shape[1])

    def frame_task(self, rows, goals) -> FrameTask:
        """The frame task (:class:`Pose`, :class:`Position` or :class:`FreeAxis`) of goal ``goals[i]``
        of row ``rows[i]`` (two ``(n,)`` index arrays), with this task's tolerances and weights."""
        targets = self.targets[torch.as_tensor(rows), torch.as_tensor(goals)]
        numbers = {n: getattr(self, n) for n in ("pos_tol", "pos_weight")}
        if self.kind == "position":
            return Position(self.frame, targets, **numbers)
        numbers.update(rot_tol=self.rot_tol, rot_weight=self.rot_weight)
        if self.kind == "free_axis":
            return FreeAxis(self.frame, targets, axis=self.axis, **numbers)
        return Pose(self.frame, targets, **numbers)

    def describe(self) -> str:
        return f"GoalSet({self.frame!r})"


@dataclass(frozen=True, eq=False)
class Nearest(Task):
    """Of a row's solutions, the answer is the one nearest ``q``: every seed is judged (Pinocchio), and
    among the successful ones the least ``|robot.joint_difference(q_s, q)|`` (Euclidean norm over the
    joints, continuous joints' differences wrapped to ``(-pi, pi]``, a floating base's pose not
    counted) is returned.

    Attributes:
        q: ``(B, dof)`` per row, or ``(dof,)`` for every row, in the joint order of the robot passed
            to ``solve`` (``robot.joint_names``) [rad or m]; a joint that moves no frame task's frame
            is not compared.
        weight: ``>= 0``; above 0 the solve is also pulled toward ``q``: each row's ``q`` is its first
            seed (clipped into the limits; unless ``initial_q`` is given) and, when one ``q`` serves
            every row on a fixed base, a :class:`Posture` cost of this weight lowers the distance among
            the solutions (the costs take one reference, and none goes with a floating base yet).
    """

    q: object
    weight: float = 0.0

    def __post_init__(self) -> None:
        q = self.q
        try:
            a = np.asarray(q.detach().cpu() if isinstance(q, torch.Tensor) else q, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputTypeError(f"Nearest.q: expected a (B, dof) or (dof,) array of joint values, got "
                                 f"{show_value(q)}", argument="Nearest.q") from None
        if a.ndim not in (1, 2) or not a.size or not np.isfinite(a).all():
            raise InputError(f"Nearest.q: expected a (B, dof) or (dof,) array of finite values, got shape {a.shape}"
                             + ("" if np.isfinite(a).all() else " holding NaN or inf"), argument="Nearest.q")
        object.__setattr__(self, "q", a)
        object.__setattr__(self, "weight", check_number("Nearest.weight", self.weight, low=0.0))


# ----- the list turned into a keyword call --------------------------------------------------------------

_KEYWORD_TASK = {"free_axis": "FreeAxis", "pos_bounds": "Bounds", "rot_bounds": "Bounds",
                 "frame_options": "the frame tasks' own tolerances and weights", "frame_mask": "a frame task's mask",
                 "self_collision": "SelfCollision", "srdf": "SelfCollision(srdf=...)", "world": "Obstacles",
                 "margin": "Obstacles(margin=...)", "extra_tasks": "Relative / CenterOfMass"}
"""The keywords of ``solve`` that a task list states itself, and what states them."""

_LOCKED_VIEWS = 8
"""Locked copies of a robot :func:`to_arguments` keeps (each holds its sub-robots and their models)."""


@dataclass(frozen=True, eq=False)
class Arguments:
    """The keyword call a task list stands for (:func:`to_arguments`).

    Attributes:
        robot: the robot solved on: exactly the tasks' frames, its locked joints applied.
        targets: ``(B, F, 4, 4)`` / ``(B, F, 7)`` in ``robot.frames`` order, or the one frame task's
            own targets ``(B, 4, 4)`` / ``(B, 7)`` for a single-frame robot.
        keywords: ``free_axis``, ``pos_bounds``, ``rot_bounds``, ``frame_options``, ``frame_mask``,
            ``self_collision``, ``srdf``, ``world``, ``margin`` as ``solve`` takes them.
        settings: ``SolveConfig`` fields (the caller's, a single frame's tolerances and weights,
            ``costs`` with the cost tasks appended).
        frames: the frame tasks' frames, in the task order.
        order: ``(F,)`` the column of ``robot.frames`` of each frame task.
        axis: the frame axis of ``targets`` (and of the result's errors): 1, or 2 for waypoints.
        columns: with Relative / CenterOfMass tasks, the column of the solve's errors (``robot.frames``,
            then those tasks') of each task in ``frames``, which then lists them too (``"A@B"``,
            ``"com"``) in the task order; None without them.
    """

    robot: object
    targets: object
    keywords: dict
    settings: dict
    frames: tuple[str, ...]
    order: tuple[int, ...]
    axis: int = 1
    columns: tuple[int, ...] | None = None

    def result(self, res):
        """``res`` (the solve of these arguments: an ``IKResult``, or a ``PathResult`` of waypoints)
        reported per frame task, in the task order: ``pos_err``, ``rot_err`` ``(B, F)`` (``(K, W, F)``),
        ``frames``, and an ``IKResult``'s ``task`` as a frames description."""
        pos_err, rot_err = res.pos_err, res.rot_err
        task = getattr(res, "task", None)
        if self.columns is not None:  # with Relative / CenterOfMass: every task's column, in the task order
            cols = list(self.columns)
            if task is not None:
                task = {**task, **{key: [task[key][c] for c in cols] for key in ("frames", "pos_scale", "rot_scale")}}
            return replace(res, pos_err=pos_err[..., cols], rot_err=rot_err[..., cols], frames=self.frames,
                           **({"task": task} if task is not None else {}))
        if pos_err.ndim == self.axis:  # a single-frame solve (a floating one's task describes its frames already)
            pos_err, rot_err = pos_err[..., None], rot_err[..., None]
            if task is not None and task.get("kind") != "frames":
                task = {"kind": "frames", "frames": [task], "pos_scale": [1.0], "rot_scale": [1.0], "masked": False}
        elif self.order != tuple(range(len(self.order))):
            cols = list(self.order)
            pos_err, rot_err = pos_err[..., cols], rot_err[..., cols]
            if task is not None:
                task = {**task, **{key: [task[key][c] for c in cols] for key in ("frames", "pos_scale", "rot_scale")}}
        changes = {"task": task} if task is not None else {}
        return replace(res, pos_err=pos_err, rot_err=rot_err, frames=self.frames, **changes)

    def keyword_result(self, res):
        """The inverse of :meth:`result`: ``res`` (reported in the task order) as the keyword call
        returned it (for an entry point that reads a solve's result, ``distinct_solutions``)."""
        if self.columns is not None:
            raise InputError("result: a solve with Relative or CenterOfMass tasks is read by batchik.solve only",
                             argument="result")
        pos_err, rot_err = res.pos_err, res.rot_err
        if tuple(res.frames) != self.frames or pos_err.ndim != self.axis + 1 or pos_err.shape[-1] != len(self.order):
            raise InputError(f"result: not the solve of these tasks (frames {list(res.frames)}, errors "
                             f"{tuple(pos_err.shape)}; the tasks' frames {list(self.frames)})", argument="result")
        task = getattr(res, "task", None)
        if self.robot.serial or not self.robot.frame_dim:  # a single-frame solve
            pos_err, rot_err = pos_err[..., 0], rot_err[..., 0]
            if task is not None and self.robot.serial:
                task = task["frames"][0]
            frames = tuple(self.robot.frames) if not self.robot.serial else ()
        else:
            back = [self.order.index(c) for c in range(len(self.order))]
            pos_err, rot_err = pos_err[..., back], rot_err[..., back]
            if task is not None:
                task = {**task, **{key: [task[key][c] for c in back] for key in ("frames", "pos_scale", "rot_scale")}}
            frames = tuple(self.robot.frames)
        changes = {"task": task} if task is not None else {}
        return replace(res, pos_err=pos_err, rot_err=rot_err, frames=frames, **changes)


def is_task_list(value: object) -> bool:
    """Whether ``value`` (``solve``'s second argument) is a task list rather than targets."""
    return isinstance(value, (list, tuple)) and any(isinstance(t, Task) for t in value)


def to_arguments(robot, tasks, *, config=None, settings: Mapping | None = None,
                 locked: Mapping[str, float] | None = None, given: Mapping | None = None,
                 form: str = "targets", entry: str = "solve") -> Arguments:
    """The keyword call of ``batchik.solve`` that ``tasks`` stand for (see the module's docstring).

    Args:
        robot: the robot passed to ``solve``.
        tasks: the list of :class:`Task`.
        config, settings: the call's ``SolveConfig`` and setting overrides (for ``costs``).
        locked: the call's ``locked`` joints, applied before the frames are chosen.
        given: the call's other keywords that a task list states itself (refused unless at their
            defaults: ``free_axis=None``, ``self_collision=False``, ``margin=0``...).
        form: what the frame tasks' targets must be: ``"targets"`` ``(B, 4, 4)`` / ``(B, 7)``
            (``solve``, the velocity law), ``"waypoints"`` ``(K, W, 4, 4)`` / ``(K, W, 7)``
            (``solve_path``: the arguments' targets ``(K, W, [F,] ...)``, no masks), or
            ``"sampled"``: none (the entry point draws them; the arguments' targets are None).
        entry: the entry point's name, for the errors.

    Raises:
        InputTypeError: an entry that is no task.
        InputError: no frame task, two frame tasks on one frame, two collision tasks of a kind,
            frame tasks of different ``B``, a row no frame task has a target in, a keyword of
            ``given`` that the tasks state, a bad ``Posture.q``.
        FrameNotFoundError: a frame that is no link of the robot's URDF.
    """
    for name, value in (given or {}).items():
        default = value is None or value is False or (name == "margin" and is_real(value) and value == 0)
        if not default:
            raise InputError(f"{name}: given beside a task list; with tasks, say it with {_KEYWORD_TASK[name]}",
                             argument=name)
    frame_tasks: list[tuple[int, FrameTask]] = []
    extras: list[tuple[int, Task]] = []  # Relative, CenterOfMass: stacked after the frame tasks
    collision: dict = {}
    costs: list = []
    seen: dict[str, int] = {}
    for i, task in enumerate(tasks):
        if not isinstance(task, Task):
            raise InputTypeError(f"tasks[{i}]: expected a task (Pose, Position, FreeAxis, Bounds, SelfCollision, "
                                 f"Obstacles, Posture, LimitMargin), got {show_value(task)}", argument=f"tasks[{i}]")
        if isinstance(task, FrameTask):
            if task.frame in seen:
                raise InputError(f"tasks[{i}]: a second frame task on {task.frame!r} (tasks[{seen[task.frame]}] is "
                                 "one); give each frame one task", argument=f"tasks[{i}]")
            seen[task.frame] = i
            frame_tasks.append((i, task))
        elif isinstance(task, (SelfCollision, Obstacles)):
            kind = type(task).__name__
            if kind in collision:
                what = "one World holding every obstacle" if kind == "Obstacles" else "one SelfCollision"
                raise InputError(f"tasks[{i}]: a second {kind} task (tasks[{collision[kind][0]}] is one); give {what}",
                                 argument=f"tasks[{i}]")
            collision[kind] = (i, task)
        elif isinstance(task, (GoalSet, Nearest)):  # (batchik.solve resolves them before it comes here)
            raise InputError(f"tasks[{i}]: {entry} takes no {type(task).__name__} task (batchik.solve does)",
                             argument=f"tasks[{i}]")
        elif isinstance(task, (Relative, CenterOfMass)):
            extras.append((i, task))
        else:
            costs.append((i, task))
    if not frame_tasks and not any(isinstance(t, Relative) for _, t in extras):
        raise InputError("tasks: no frame task (Pose, Position, FreeAxis, Bounds, Relative): nothing to reach",
                         argument="tasks")
    check_choice("form", form, ("targets", "waypoints", "sampled"))
    for i, task in frame_tasks:
        _check_form(i, task, form, entry)
    if extras and (form != "targets" or entry != "solve"):
        i, task = extras[0]
        raise InputError(f"tasks[{i}]: {task.describe()}: {entry} does not take it (only batchik.solve does)",
                         argument=f"tasks[{i}]")
    first_i, first = frame_tasks[0] if frame_tasks else extras[0]
    for i, task in frame_tasks[1:]:
        if task.rows != first.rows:
            raise InputError(f"tasks[{i}]: {task.describe()} has {task.rows} targets, {first.describe()} (tasks[{first_i}]) "
                             f"{first.rows}; every frame task needs one target per row (a mask for rows without one)",
                             argument=f"tasks[{i}]")
        if task.waypoints != first.waypoints:
            raise InputError(f"tasks[{i}]: {task.describe()} has {task.waypoints} waypoints, {first.describe()} "
                             f"(tasks[{first_i}]) {first.waypoints}; every path needs one target per waypoint and frame",
                             argument=f"tasks[{i}]")
    B = first.rows

    base_robot = _locked_view(robot, locked)
    task_frames = tuple(t.frame for _, t in frame_tasks)
    all_frames = task_frames
    if extras:
        B = _check_extras(extras, B, first_i, first, base_robot)
        all_frames = tuple(dict.fromkeys((*task_frames, *(f for _, t in extras for f in t.frames))))
    solver = _frames_robot(base_robot, all_frames, frame_tasks + [
        (i, _Named(f)) for i, t in extras for f in t.frames])
    order = tuple(solver.frames.index(f) for f in task_frames)
    # (a frame that only a Relative or CenterOfMass names has no frame task: None, its column masked)
    by_column = [frame_tasks[order.index(c)][1] if c in order else None for c in range(len(solver.frames))]

    mask = None
    if any(t is None or t.mask is not None for t in by_column):
        mask = np.stack([np.zeros(B, dtype=bool) if t is None else np.ones(B, dtype=bool) if t.mask is None
                         else t.mask for t in by_column], axis=1)
        empty = np.nonzero(~mask.any(1))[0]
        if len(empty) and not extras:
            raise InputError(f"tasks: row {int(empty[0])} has no target in any frame task (every mask False there)",
                             argument="tasks")
        if mask.all():
            mask = None

    keywords: dict = {}
    own: dict = {}
    axis = 2 if form == "waypoints" else 1  # the frame axis of the stacked targets
    if solver.serial:
        task = by_column[0]
        targets = task.targets
        options = task.options()
        for key in ("free_axis", "pos_bounds", "rot_bounds"):
            if key in options:
                keywords[key] = options.pop(key)
        own = options  # numbers: the single frame's settings
    else:
        index = [frame_tasks[order.index(c)][0] if c in order else first_i for c in range(len(by_column))]
        # (a floating robot of one frame, loaded without a list, takes that frame's targets as they are)
        if form == "sampled":
            targets = None
        elif solver.frame_dim:
            unused = np.broadcast_to(np.eye(4), (B, 4, 4)).copy()  # (masked: any valid pose)
            targets = _stack([unused if t is None else t.targets for t in by_column], solver.device, index, axis)
        else:
            targets = first.targets
        frame_options = {t.frame: t.options() for t in by_column if t is not None and t.options()}
        keywords["frame_options"] = frame_options or None
        keywords["frame_mask"] = None if mask is None else torch.from_numpy(mask)
    if "SelfCollision" in collision:
        keywords["self_collision"] = True
        keywords["srdf"] = collision["SelfCollision"][1].srdf
    if "Obstacles" in collision:
        keywords["world"] = collision["Obstacles"][1].world
        keywords["margin"] = collision["Obstacles"][1].margin

    settings = dict(settings or {})
    if costs:
        before = settings.get("costs", () if config is None else config.costs)
        if not isinstance(before, (list, tuple)):
            raise InputTypeError(f"costs: expected a list or tuple of cost terms, got {type(before).__name__}",
                                 argument="costs")
        settings["costs"] = (*before, *(_cost(robot, solver, i, t) for i, t in costs))
    settings.update(own)
    if not extras:
        return Arguments(solver, targets, keywords, settings, task_frames, order, axis)
    keywords["extra_tasks"] = tuple(t for _, t in extras)
    F = len(solver.frames)
    reported = sorted([(i, t.frame, solver.frames.index(t.frame)) for i, t in frame_tasks]
                      + [(i, t.name, F + k) for k, (i, t) in enumerate(extras)])
    return Arguments(solver, targets, keywords, settings, tuple(name for _, name, _ in reported), order, axis,
                     columns=tuple(c for _, _, c in reported))


@dataclass(frozen=True)
class _Named:
    """A frame name where :func:`_frames_robot` reads a frame task's ``frame`` (the frames that a
    Relative or CenterOfMass task names, for its errors)."""

    frame: str


def _check_extras(extras, B, first_i: int, first, robot) -> int:
    """The rows ``B`` of the solve, checked against the Relative / CenterOfMass tasks ``extras``
    (``first``: the first frame task, or the first of ``extras``); a CenterOfMass on a fixed base
    refused."""
    for i, task in extras:
        if isinstance(task, CenterOfMass) and not robot.floating:
            raise InputError(f"tasks[{i}]: CenterOfMass: {robot.name} has a fixed base, which holds any centre of "
                             "mass; balance is a floating base's task (load the robot with floating_base=True)",
                             argument=f"tasks[{i}]")
        rows = task.rows
        if B is None:
            B = rows
        elif rows is not None and rows != B:
            raise InputError(f"tasks[{i}]: {task.describe()} has {rows} targets, {first.describe()} (tasks[{first_i}]) "
                             f"{B}; every task needs one target per row", argument=f"tasks[{i}]")
    return 1 if B is None else B


def _check_form(i: int, task: FrameTask, form: str, entry: str) -> None:
    """Refuse frame task ``i`` unless its targets are of ``form`` (see :func:`to_arguments`)."""
    shape = None if task.targets is None else tuple(task.targets.shape)
    where = f"tasks[{i}]"
    if form == "sampled":
        if shape is not None:
            raise InputError(f"{where}: {task.describe()} has targets {shape}; {entry} draws the targets (FK of random "
                             f"configurations): give {type(task).__name__}({task.frame!r}) without targets",
                             argument=where)
        return
    if shape is None:
        raise InputError(f"{where}: {task.describe()} has no targets; {entry} needs them (only a dataset, or the demo, "
                         "draws its targets)", argument=where)
    if form == "waypoints":
        if task.waypoints is None:
            raise InputError(f"{where}: {task.describe()}: expected waypoints (K, W, 4, 4) or (K, W, 7) for {entry}, "
                             f"got targets {shape}", argument=where)
        if task.mask is not None:
            raise InputError(f"{where}: {task.describe()}: {entry} takes no mask (every waypoint needs a target for "
                             "every frame)", argument=where)
    elif task.waypoints is not None:
        raise InputError(f"{where}: {task.describe()}: targets {shape} are waypoints (K, W, ...); {entry} takes "
                         "(B, 4, 4) or (B, 7) (paths: batchik.solve_path)", argument=where)


def _locked_view(robot, locked):
    """``robot.lock(locked)``, kept on ``robot`` for the next call with the same values (with the
    sub-robots built on it)."""
    if locked is None:
        return robot
    try:
        key = tuple(sorted((k, float(v)) for k, v in locked.items()))
    except (AttributeError, TypeError, ValueError):
        return robot.lock(locked)  # refused there, with the reason
    views = robot.__dict__.setdefault("_locked_views", {})
    if key not in views:
        if len(views) >= _LOCKED_VIEWS:
            views.pop(next(iter(views)))
        views[key] = robot.lock(locked)
    return views[key]


def _frames_robot(robot, frames: tuple[str, ...], frame_tasks):
    """The robot of exactly ``frames``: ``robot`` itself when it has them (in its own frame order,
    so that ``q`` keeps its columns), else ``batchik.loading.sub_robot`` (the frames it has first, in its
    order, then the others in the task order); one frame on a fixed base: the single-frame robot."""
    from .errors import RobotError
    from .loading import sub_robot

    mine = [f for f in robot.frames if f in frames]
    wanted = tuple(mine + [f for f in frames if f not in robot.frames])
    if wanted == tuple(robot.frames):
        return robot
    one = len(wanted) == 1 and not robot.floating
    try:
        return sub_robot(robot, wanted, frame_dim=not one)
    except FrameNotFoundError as exc:
        i = next((i for i, t in frame_tasks if t.frame == exc.name), None)
        if i is None:
            raise
        raise FrameNotFoundError(f"tasks[{i}].frame", exc.name, exc.available) from None
    except RobotError as exc:  # a frame that is no descendant of the base
        raise type(exc)(f"tasks: {exc}", argument="tasks") from None


def _stack(targets: list, device: torch.device, index: list[int], axis: int = 1):
    """The frame tasks' targets ``(B, 4, 4)`` / ``(B, 7)`` stacked into ``(B, F, ...)``: numpy arrays
    as numpy, else tensors (on the robot's device, a common dtype, their graphs kept); of mixed
    forms as ``4 x 4`` matrices."""
    tensors = any(isinstance(t, torch.Tensor) for t in targets)
    for i, t in zip(index, targets):
        if isinstance(t, torch.Tensor) and t.device != device:
            raise InputTypeError(f"tasks[{i}].targets: on device {t.device}, the robot on {device}; move one of them",
                                 argument=f"tasks[{i}].targets")
    same = len({tuple(t.shape[1:]) for t in targets}) == 1
    if not tensors:
        if same:
            return np.stack([np.asarray(t) for t in targets], axis=axis)
        return np.stack([check_poses("targets", t, dims=None).numpy() for t in targets], axis=axis)
    ts = [t if isinstance(t, torch.Tensor) else torch.from_numpy(np.asarray(t)).to(device) for t in targets]
    dtype = ts[0].dtype
    for t in ts[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    ts = [t.to(dtype) for t in ts]
    if not same:
        from .lie import as_poses

        ts = [as_poses(t, dtype=dtype) for t in ts]  # (differentiable in the tensors)
    return torch.stack(ts, dim=axis)


def _cost(robot, solver, i: int, task: Task):
    """The cost term of a :class:`Posture` / :class:`LimitMargin` task on ``solver``'s variables
    (a posture given in ``robot``'s joint order, or by name)."""
    from .tasks.joint import LimitMarginCost, PostureCost

    if isinstance(task, LimitMargin):
        return LimitMarginCost(margin=task.margin, weight=task.weight)
    if isinstance(task, Posture):
        if isinstance(task.q, dict):
            values = task.q
            unknown = [n for n in values if n not in solver.joint_names and n not in robot.chain_joint_names]
            if unknown:
                close = close_names(unknown[0], robot.joint_names)
                hint = f"; close names: {', '.join(close)}" if close else ""
                raise InputError(f"tasks[{i}]: Posture.q: {unknown[0]!r} is no joint of {robot.name}{hint}",
                                 argument=f"tasks[{i}].q")
        else:
            if task.q.shape != (robot.dof,):
                raise InputError(f"tasks[{i}]: Posture.q: expected ({robot.dof},) values for {robot.name}'s joints "
                                 f"{list(robot.joint_names)}, got shape {task.q.shape}", argument=f"tasks[{i}].q")
            values = dict(zip(robot.joint_names, task.q.tolist()))
        neutral = solver.neutral().tolist()
        ref = [values.get(n, neutral[k]) for k, n in enumerate(solver.joint_names)]
        named = [n in values for n in solver.joint_names]
        weights = None if all(named) else torch.tensor(named, dtype=solver.dtype, device=solver.device)
        return PostureCost(torch.tensor(ref, dtype=solver.dtype, device=solver.device), weight=task.weight,
                           joint_weights=weights)
    raise InputTypeError(f"tasks[{i}]: {show_value(task)} is no cost task", argument=f"tasks[{i}]")


def _check_mask(name: str, mask: object, rows: int) -> np.ndarray:
    """A frame task's ``mask`` as a ``(rows,)`` bool numpy array."""
    a = mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
    if a.dtype != np.bool_ or a.shape != (rows,):
        raise InputError(f"{name}: expected a bool array of shape ({rows},) (one per target), got "
                         f"{a.dtype} {a.shape}", argument=name)
    return a


def _check_box(name: str, value: object, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)``, each ``(3,)`` or ``(rows, 3)`` finite, ``lo <= hi``: as two float64 arrays."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise InputTypeError(f"{name}: expected a pair (lo, hi), each of 3 numbers or ({rows}, 3), got "
                             f"{show_value(value)}", argument=name)
    shapes = ((3,),) if rows is None else ((3,), (rows, 3))  # (no targets: one box for every drawn target)
    out = []
    for part, x in zip(("lo", "hi"), value):
        try:
            a = np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputTypeError(f"{name}: {part} is not an array of numbers", argument=name) from None
        if a.shape not in shapes:
            raise InputError(f"{name}: {part} has shape {a.shape}, expected {' or '.join(map(str, shapes))}",
                             argument=name)
        if not np.isfinite(a).all():
            raise InputError(f"{name}: {part} holds NaN or inf", argument=name)
        out.append(a)
    if (out[0] > out[1]).any():
        raise InputError(f"{name}: lo > hi in some component", argument=name)
    return out[0], out[1]


# ----- the problem file ---------------------------------------------------------------------------------

MAX_PROBLEM_FILE_BYTES = 16 << 20
"""Largest problem JSON file :func:`load_problem` reads (its targets are ``.npy`` files beside it)."""

_FRAME_KEYS = ("frame", "targets", "mask", "pos_tol", "rot_tol", "pos_weight", "rot_weight")
_FILE_KEYS = {
    "pose": _FRAME_KEYS,
    "position": ("frame", "targets", "mask", "pos_tol", "pos_weight"),
    "free_axis": (*_FRAME_KEYS, "axis"),
    "bounds": (*_FRAME_KEYS, "pos_bounds", "rot_bounds"),
    "relative": ("frame", "relative_to", "targets", "relative_kind", "axis", "pos_tol", "rot_tol", "pos_weight",
                 "rot_weight"),
    "com": ("targets", "support", "margin", "tol", "weight"),
    "self_collision": ("srdf",),
    "obstacles": ("world", "margin"),
    "posture": ("q", "weight"),
    "limit_margin": ("margin", "weight"),
    "goal_set": ("frame", "targets", "goal_kind", "axis", "pos_tol", "rot_tol", "pos_weight", "rot_weight"),
    "nearest": ("q", "weight"),
}
"""Per task kind of a problem file, its keys besides ``kind`` (the first ones required)."""
_REQUIRED = {"pose": 2, "position": 2, "free_axis": 2, "bounds": 2, "relative": 3, "com": 0, "self_collision": 0,
             "obstacles": 1, "posture": 1, "limit_margin": 1, "goal_set": 2, "nearest": 1}
_CLASSES = {"pose": Pose, "position": Position, "free_axis": FreeAxis, "bounds": Bounds, "relative": Relative,
            "com": CenterOfMass, "self_collision": SelfCollision, "obstacles": Obstacles, "posture": Posture,
            "limit_margin": LimitMargin, "goal_set": GoalSet, "nearest": Nearest}


def load_problem(path, *, name: str = "problem", sampled: bool = False) -> tuple[list[Task], dict]:
    """The tasks and settings of a problem JSON file ``path``::

        {"tasks": [{"kind": "pose", "frame": "left_sole_link", "targets": "T_left.npy", "pos_tol": 1e-4},
                   {"kind": "free_axis", "frame": "gripper_right_base_link", "targets": "T_grip.npy", "axis": "z"},
                   {"kind": "obstacles", "world": "world.json", "margin": 0.01},
                   {"kind": "posture", "q": [0.0, ...], "weight": 0.01}],
         "settings": {"seeds_per_target": 8}}

    Kinds: ``pose``, ``position``, ``free_axis`` (``axis``), ``bounds`` (``pos_bounds`` /
    ``rot_bounds`` as ``[[lo x3], [hi x3]]``), ``relative`` (``frame``, ``relative_to``, ``targets``:
    the frame's poses in ``relative_to``; ``relative_kind`` ``"pose"`` / ``"position"`` /
    ``"free_axis"``, ``axis``), ``com`` (``support``: a list of contact frames, or ``targets``: a
    ``.npy`` path or list of ``(B, 3)`` points; ``margin``, ``tol``, ``weight``),
    ``self_collision`` (``srdf``), ``obstacles``
    (``world``: a World JSON path or its dict; ``margin``), ``posture`` (``q``: a list, a ``.npy``
    path or ``{joint: value}``; ``weight``), ``limit_margin`` (``margin``, ``weight``), ``goal_set``
    (``frame``, ``targets``: a ``.npy`` path of ``(B, K, 4, 4)`` / ``(B, K, 7)`` goals; ``goal_kind``
    ``"pose"`` / ``"position"`` / ``"free_axis"``, ``axis``, the tolerances and weights), ``nearest``
    (``q``: a ``.npy`` path or list of ``(B, dof)`` / ``(dof,)``; ``weight``); a frame
    task's ``targets`` is a ``.npy`` path of ``(B, 4, 4)`` / ``(B, 7)`` poses (or the list itself),
    its ``mask`` a list of booleans. Relative paths are relative to the file's folder. ``settings``
    are :class:`batchik.SolveConfig` fields. Returns ``(tasks, settings)`` for
    ``batchik.solve(robot, tasks, **settings)``. ``sampled``: the file of a dataset or a demo, whose
    frame tasks carry no ``targets`` (they are drawn; one given is refused).

    Raises:
        InputError, InputTypeError: (``argument`` ``name``) the file is missing, no regular file,
            too large, not UTF-8 JSON; an unknown kind, key or setting (close names said), a missing
            key, a value its task refuses.
    """
    import json
    import os
    from pathlib import Path

    from .io import read_regular_file

    p = Path(os.fspath(path))
    shown = repr(str(p))
    data = read_regular_file(p, name, what="problem JSON file", limit=MAX_PROBLEM_FILE_BYTES, missing="no such file")

    def refuse(message: str, err: type = InputError):
        return err(f"{name}: {shown}: {message}", argument=name)

    try:
        spec = json.loads(data.decode("utf-8"), parse_int=lambda t: int(t) if len(t) <= 300 else float(t))
    except UnicodeDecodeError as exc:
        raise refuse(f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise refuse(f"not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    except RecursionError:
        raise refuse("nests lists or objects too deeply to be a problem") from None
    if not isinstance(spec, dict):
        raise refuse(f"expected an object {{\"tasks\": [...], \"settings\": {{...}}}}, got {type(spec).__name__}",
                     InputTypeError)
    for key in spec:
        if key not in ("tasks", "settings"):
            raise refuse(_unknown_key(key, ("tasks", "settings")))
    entries = spec.get("tasks")
    if not isinstance(entries, list) or not entries:
        raise refuse(f"\"tasks\": expected a non-empty list of task objects, got {_shown_json(entries)}",
                     InputTypeError if not isinstance(entries, list) else InputError)
    try:
        tasks = tasks_from_json(entries, p.parent, sampled=sampled)
    except (InputError, InputTypeError) as exc:
        raise refuse(str(exc), type(exc)) from None
    settings = spec.get("settings", {})
    if not isinstance(settings, dict):
        raise refuse(f"\"settings\": expected an object of SolveConfig fields, got {_shown_json(settings)}",
                     InputTypeError)
    from .solver.config import SolveConfig

    fields = SolveConfig.field_names()
    for key in settings:
        if key == "costs":
            raise refuse("settings: 'costs' are tasks in a problem file (kinds 'posture', 'limit_margin')")
        if key not in fields:
            raise refuse(f"settings: {_unknown_key(key, fields)}")
    try:
        SolveConfig(**settings)
    except (InputError, InputTypeError) as exc:
        raise refuse(f"settings: {exc}", type(exc)) from None
    return tasks, dict(settings)


def tasks_from_json(entries: list, folder=None, *, sampled: bool = False) -> list[Task]:
    """The tasks of a problem file's ``"tasks"`` list (see :func:`load_problem`; relative paths
    relative to ``folder``); ``sampled``: frame tasks without ``targets``. Errors start with
    ``tasks[i]: `` and name the key at fault."""
    from pathlib import Path

    folder = Path(".") if folder is None else folder
    tasks = []
    for i, entry in enumerate(entries):
        try:
            tasks.append(_task_from_json(entry, folder, sampled))
        except (InputError, InputTypeError) as exc:
            raise type(exc)(f"tasks[{i}]: {exc}", argument=f"tasks[{i}]") from None
    return tasks


def problem_json(tasks) -> list[dict]:
    """The ``"tasks"`` list of a problem file that ``tasks`` (frame tasks without targets: the
    tasks of a dataset) are: plain JSON values, the World as its dict, :func:`tasks_from_json`
    turns it back into the same tasks (recorded in a dataset's manifest)."""
    import os

    kinds = {cls: kind for kind, cls in _CLASSES.items()}
    out = []
    for i, task in enumerate(tasks):
        if not isinstance(task, Task):
            raise InputTypeError(f"tasks[{i}]: expected a task (Pose, Position, FreeAxis, Bounds, SelfCollision, "
                                 f"Obstacles, Posture, LimitMargin), got {show_value(task)}", argument=f"tasks[{i}]")
        kind = kinds[type(task)]
        entry: dict = {"kind": kind}
        for key in _FILE_KEYS[kind]:
            value = getattr(task, key)
            if key == "targets":
                if value is not None:
                    raise InputError(f"tasks[{i}]: {task.describe()} has targets; a recorded problem's targets are "
                                     "drawn (give the task without them)", argument=f"tasks[{i}]")
                continue
            if value is None:
                continue
            if key in ("pos_bounds", "rot_bounds"):
                value = [np.asarray(v, dtype=np.float64).tolist() for v in value]
            elif key == "world":
                value = value.to_dict()
            elif key == "srdf":
                value = str(os.path.abspath(os.fspath(value)))
            elif key == "q":
                value = dict(value) if isinstance(value, dict) else np.asarray(value, dtype=np.float64).tolist()
            entry[key] = value
        out.append(entry)
    return out


def _task_from_json(entry: object, folder, sampled: bool = False) -> Task:
    """One task of a problem file (see :func:`load_problem`); errors name the key at fault."""
    if not isinstance(entry, dict):
        raise InputTypeError(f"expected a task object {{\"kind\": ..., ...}}, got {_shown_json(entry)}")
    if "kind" not in entry:
        raise InputError(f"missing key 'kind' (one of {', '.join(repr(k) for k in _FILE_KEYS)})")
    kind = entry["kind"]
    if kind not in _FILE_KEYS:
        close = close_names(str(kind), _FILE_KEYS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise InputError(f"unknown kind {_shown_json(kind)}{hint}; kinds: {', '.join(repr(k) for k in _FILE_KEYS)}")
    keys = _FILE_KEYS[kind]
    for key in entry:
        if key != "kind" and key not in keys:
            raise InputError(f"{kind}: {_unknown_key(key, keys)}")
    required = keys[:_REQUIRED[kind]]
    if sampled and "targets" in required:
        if "targets" in entry:
            raise InputError(f"{kind}: 'targets' given, but this problem's targets are drawn (FK of random "
                             "configurations); drop the key")
        required = tuple(k for k in required if k != "targets")
    for key in required:
        if key not in entry:
            raise InputError(f"{kind}: missing key {key!r} (a {kind} task has {', '.join(repr(k) for k in keys)})")
    values = {k: v for k, v in entry.items() if k != "kind"}
    if "relative_kind" in values:  # (Relative.kind: "kind" names the task kind in a file)
        values["kind"] = values.pop("relative_kind")
    if "goal_kind" in values:  # (GoalSet.kind, likewise)
        values["kind"] = values.pop("goal_kind")
    if "targets" in values:
        values["targets"] = _array(values["targets"], folder, "targets")
    if "q" in values and not isinstance(values["q"], dict):
        values["q"] = _array(values["q"], folder, "q")
    if "mask" in values:
        m = values["mask"]
        if not isinstance(m, list):
            raise InputTypeError(f"{kind}: mask: expected a list of true / false (one per target), got {_shown_json(m)}")
        values["mask"] = np.array([check_bool(f"{kind}: mask[{i}]", b) for i, b in enumerate(m)], dtype=bool)
    for key in ("world", "srdf"):
        if isinstance(values.get(key), str):
            values[key] = str(_relative(values[key], folder))
    if kind == "self_collision" and values.get("srdf") is not None and not _is_file(values["srdf"]):
        raise InputError(f"self_collision: srdf: no such file {values['srdf']!r}")
    return _CLASSES[kind](**values)


def _array(value: object, folder, key: str):
    """A ``.npy`` path (relative to ``folder``) read as an array, or a JSON list as it is."""
    if isinstance(value, str):
        from .io import load_npy

        return load_npy(_relative(value, folder), key)
    return value


def _relative(value: str, folder):
    from pathlib import Path

    p = Path(value)
    return p if p.is_absolute() else folder / p


def _is_file(path: str) -> bool:
    from pathlib import Path

    return Path(path).is_file()


def _unknown_key(key: object, allowed) -> str:
    close = close_names(str(key), allowed, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"unknown key {_shown_json(key)}{hint}; expected {', '.join(repr(k) for k in allowed)}"


def _shown_json(value: object) -> str:
    if isinstance(value, (dict, list)):
        return f"a JSON {'object' if isinstance(value, dict) else 'array'} of {len(value)} items"
    return show_value(value)
