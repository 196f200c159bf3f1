"""``IKResult``: everything a batched solve found, judged by Pinocchio in float64."""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field
from typing import Callable

import numpy as np
import torch

from .config import SolveConfig

__all__ = ["IKResult", "Later"]


class Later:
    """A field value of an :class:`IKResult` given as the function that computes it: read, it is
    computed once and kept (a one-target solve whose caller reads ``q`` and ``success`` skips the
    work of the fields it never reads: the Jacobians for ``near_singular``, ``all_q``'s rounding, the
    tensors of the other arrays). The value is the one the eager computation gives."""

    __slots__ = ("compute",)

    def __init__(self, compute: Callable[[], object]):
        self.compute = compute


def once(compute: Callable[[], object]) -> Callable[[], object]:
    """``compute`` as a function that calls it on its first call only and gives that value ever after
    (what :class:`Later` fields sharing one computation read; ``functools.cache``'s wrapper costs a
    one-target solve ~5 us to make)."""
    kept: list = []

    def value():
        if not kept:
            kept.append(compute())
        return kept[0]

    return value


class _Deferrable:
    """A dataclass field that may be given as :class:`Later`, or as a host array (its tensor, sharing
    its memory, made where read: a CPU result's); reading it gives the value either way (a data
    descriptor: the frozen class's own ``__init__`` sets it, nothing else can)."""

    def __init__(self, default=MISSING):
        self.default = default

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            if self.default is MISSING:
                raise AttributeError(self.name)  # (dataclasses: a field without a default)
            return self.default
        v = obj.__dict__[self.name]
        if type(v) is Later:
            v = obj.__dict__[self.name] = v.compute()
        elif type(v) is np.ndarray:
            v = obj.__dict__[self.name] = torch.from_numpy(v)
        return v

    def __set__(self, obj, value) -> None:
        obj.__dict__[self.name] = value


@dataclass(frozen=True, eq=False)
class IKResult:
    """The outcome of :func:`batchik.solve` for ``B`` targets and ``S`` seeds per target.

    ``q`` is in the robot's dtype and on its device; errors are float64 values computed by
    Pinocchio for exactly that ``q``. Failing to reach a target is a result (``success`` False,
    ``q`` the closest solution found), not an exception. ``all_q`` and ``near_singular`` may be
    computed where first read (:class:`Later`): the same values, from the returned ``q``'s own; so
    may the tensors of the verdict's and the engine's arrays (``pos_err``, ``rot_err``,
    ``within_limits``, ``iterations``, ``seed_index``, ``all_converged``), made where read.

    Attributes:
        q: ``(B, dof)`` best solution per target, inside the joint limits.
        success: ``(B,)`` bool, ``pos_err <= pos_tol`` and ``rot_err <= rot_tol`` (position only
            when ``rot_weight == 0``) and within limits, from the float64 check (and
            ``collision_free`` where collisions were checked).
        pos_err: ``(B,)`` float64 ``|p - p_target|`` [m] (``(B, F)`` for several frames, see ``frames``).
        rot_err: ``(B,)`` float64 rotation angle of ``R_target^T R`` [rad] (``(B, F)`` likewise).
        within_limits: ``(B,)`` bool.
        iterations: ``(B,)`` int64, LM iterations the target was worked on.
        seed_index: ``(B,)`` int64, which seed gave ``q``.
        all_q: ``(B, S, dof)`` per seed slot, the best configuration any problem run in that slot
            reached (its seed, its restarts, and spare problems the solver gave a hard target),
            unpolished, inside the robot's (dtype-rounded) limits, continuous joints wrapped; with
            ``judge_all_seeds``, inside the exact (float64) limits: the values ``all_success`` judged.
        all_converged: ``(B, S)`` bool, slots whose ``all_q`` met half the tolerances in the
            solver's own dtype (not verified; ``all_success`` is).
        all_success: ``(B, S)`` bool from Pinocchio when ``judge_all_seeds`` was set (for exactly
            ``all_q``, which is then clipped and rounded into the exact limits), else None.
        pos_tol, rot_tol: the tolerances ``success`` means [m], [rad]; ``rot_tol`` is None for a
            position-only solve.
        config: the settings used.
        timings: seconds: ``"iterate"`` (validation, seeding, batched LM), ``"refine"`` (the
            Pinocchio polish), ``"judge"`` (the Pinocchio check) and ``"total"``.
        near_singular: ``(B,)`` bool, ``q`` is near a singularity: the smallest singular value of
            the geometric Jacobian there is below ``batchik.diagnostics.NEAR_SINGULAR_THRESHOLD``
            (see :func:`batchik.diagnostics.diagnose` for the measures).
        task: the target kind that ``success``, ``pos_err`` and ``rot_err`` refer to, as plain
            values (``FrameTask.describe()``: ``{"kind": "pose" | "position" | "free_axis" |
            "bounds", ...}``); for a free axis ``rot_err`` is the angle between the axes, for
            bounds both errors are the largest excess outside the box.
        locked: ``{joint name: value [rad or m]}`` the locked joints of the robot solved on (those
            asked for and those of zero range); ``q``'s columns are ``robot.joint_names``, the
            variables, which exclude them and every mimic follower.
        joint_names: ``(dof,)`` the columns of ``q`` (the variables of the robot solved on).
        collision_free: ``(B,)`` bool, ``q`` clear of the checked collisions (self and world, by
            the margin) on the real collision geometry, judged by Pinocchio + coal; ``success``
            requires it. ``None`` when the solve checked no collisions. Geometry that no variable
            moves (the base, a mount) is not checked against the world: its contact cannot change.
        min_distance: ``(B,)`` float64 [m], the smallest distance over the checked pairs at ``q``
            (coal's; 0 or less in contact), when asked (``solve(..., min_distance=True)``), else None.
        collision: what was checked, as plain values (``CollisionTask.describe()``: self-collision,
            world, margin, SRDF, spheres), or ``None``.
        frames: ``(F,)`` the end frames (``robot.frames``) of a solve on a whole-body robot (several
            frames, or a floating base); with a list of frames (``robot.frame_dim``) ``pos_err`` and
            ``rot_err`` are ``(B, F)``, each frame's own kind's errors, and ``success`` needs every
            frame within its tolerances; ``()`` for one end frame on a fixed base.
        base_pose: ``(B, 7)`` ``[x, y, z, qx, qy, qz, qw]`` the floating base's pose in the world
            (Pinocchio's free-flyer ``q[:7]``, ``qw >= 0``) that goes with ``q``, float64 (the pose
            Pinocchio judged, not rounded to the robot's dtype), or ``None`` for a fixed base.
            ``all_q`` then holds the joints only. With ``differentiable=True`` it carries the
            base's implicit gradients, as ``q`` does (``batchik.solver.implicit``).
        all_base_pose: ``(B, S, 7)`` float64, the floating base's pose that goes with each of
            ``all_q``'s slots (unpolished, like them), or ``None`` for a fixed base.
        goal_index: ``(B,)`` int64, for a solve with a ``GoalSet`` task: which of a row's ``K`` goals
            ``q`` reaches (of several reached, the one of the least error over the tolerances), -1
            where none is reached (``q`` then the best try at the most promising goal); ``pos_err``,
            ``rot_err``, ``all_q`` are those of that goal's solve. ``None`` without a goal set.
    """

    q: torch.Tensor
    success: torch.Tensor
    pos_err: torch.Tensor = _Deferrable()
    rot_err: torch.Tensor = _Deferrable()
    within_limits: torch.Tensor = _Deferrable()
    iterations: torch.Tensor = _Deferrable()
    seed_index: torch.Tensor = _Deferrable()
    all_q: torch.Tensor = _Deferrable()
    all_converged: torch.Tensor = _Deferrable()
    all_success: torch.Tensor | None
    pos_tol: float
    rot_tol: float | None
    config: SolveConfig
    timings: dict[str, float] = field(default_factory=dict)
    near_singular: torch.Tensor | None = _Deferrable(None)
    task: dict = field(default_factory=lambda: {"kind": "pose"})
    locked: dict[str, float] = field(default_factory=dict)
    joint_names: tuple[str, ...] = ()
    collision_free: torch.Tensor | None = None
    min_distance: torch.Tensor | None = None
    collision: dict | None = None
    frames: tuple[str, ...] = ()
    base_pose: torch.Tensor | None = None
    all_base_pose: torch.Tensor | None = None
    goal_index: torch.Tensor | None = None

    def __getstate__(self) -> dict:
        return {f: getattr(self, f) for f in self.__dict__}  # (deferred values computed: no closures pickled)

    @classmethod
    def _of(cls, **values) -> IKResult:
        """The result of ``values`` (field names; every field without a default given, the others
        defaulting as the dataclass's), its fields' storage filled at once: what ``__init__`` does
        through each frozen field (26 calls, ~6 us of a one-target solve). The finish's constructor."""
        if not _REQUIRED.issubset(values):  # (a membership test of each: no set made, as a difference makes)
            raise TypeError(f"IKResult: missing field(s) {sorted(_REQUIRED - values.keys())}")
        out = object.__new__(cls)
        storage = out.__dict__
        storage.update(_CONSTANT_DEFAULTS)  # (immutable defaults: shared, as the dataclass shares them)
        for name, make in _FACTORIES:  # (a fresh dict for each mutable default the caller left out)
            if name not in values:
                storage[name] = make()
        storage.update(values)
        return out

    @property
    def success_rate(self) -> float:
        """Fraction of targets solved."""
        return float(self.success.double().mean()) if self.success.numel() else float("nan")

    def summary(self, header: bool = True) -> str:
        """A readable multi-line summary, as ``batchik solve`` prints it: success rate and
        tolerances, error percentiles [m, rad], limits, iterations and time (``header``: a first
        line with the batch size, seeds, dtype and device). The numbers: :meth:`stats`."""
        s = self.stats()
        n = int(s["targets"])
        lines = [f"IKResult: {n} targets, {self.all_q.shape[1]} seeds each, {self.q.dtype}, {self.q.device}"] if header else []
        kind = self.task.get("kind", "pose")
        if kind == "free_axis":
            lines.append(f"  target     position, free rotation about {self.task['free_axis']} "
                         "(rot_err: the angle between the axes)")
        elif kind == "bounds":
            box = f"position {self.task['pos_bounds']} m"
            if "rot_bounds" in self.task:
                box += f", rotation {self.task['rot_bounds']} rad"
            lines.append(f"  target     box in the target frame: {box} (errors: the largest excess outside it)")
        if self.collision is not None:
            c = self.collision
            what = " and ".join(x for x in ("self" if c["self_collision"] else "",
                                            "world" if c["world"] is not None else "") if x)
            free = self.collision_free.double().mean().item() * 100 if self.collision_free.numel() else float("nan")
            lines.append(f"  collision  {what} (margin {c['margin']:g} m, {c['spheres']} spheres): "
                         f"{free:.2f}% of answers collision-free on the meshes (coal)")
        if self.frames:
            kinds = [t.get("kind", "pose") for t in self.task.get("frames", [])] or ["pose"] * len(self.frames)
            lines.append("  frames     " + ", ".join(f"{f} ({k})" for f, k in zip(self.frames, kinds))
                         + (" from a floating base" if self.base_pose is not None else "")
                         + "; errors over every frame")
        if self.locked:
            lines.append("  locked     " + ", ".join(f"{n}={v:g}" for n, v in self.locked.items()))
        rot = "position only" if self.rot_tol is None else f"rot_tol {self.rot_tol:g} rad"
        lines.append(f"  success    {100 * s['success_rate']:.2f}%  (pos_tol {self.pos_tol:g} m, {rot}, "
                     "judged by Pinocchio in float64)")
        if n:
            lines.append(f"  pos_err    median {s['pos_err_median']:.2e} m   p99 {s['pos_err_p99']:.2e}   "
                         f"max {s['pos_err_max']:.2e}")
            lines.append(f"  rot_err    median {s['rot_err_median']:.2e} rad p99 {s['rot_err_p99']:.2e}   "
                         f"max {s['rot_err_max']:.2e}")
            lines.append(f"  limits     {'all respected' if bool(self.within_limits.all()) else 'VIOLATED'}; "
                         f"mean LM iterations {s['iterations_mean']:.1f}")
        t = self.timings
        if t:
            total = t.get("total", 0.0)
            rate = f"{n / total:.0f}" if total > 0 else "inf"
            lines.append(f"  time       {total:.3f} s ({rate} targets/s): iterate {t.get('iterate', 0.0):.3f} s, "
                         f"refine {t.get('refine', 0.0):.3f} s, judge {t.get('judge', 0.0):.3f} s")
        return "\n".join(lines)

    def stats(self) -> dict[str, float]:
        """Success rate, error percentiles [m, rad], iterations and timings, as plain numbers
        (``targets``, ``success_rate``, ``pos_err_median``/``_p99``/``_max``, the same for
        ``rot_err``, ``iterations_mean``, ``<timing>_s``)."""
        pe, re = self.pos_err.double().cpu(), self.rot_err.double().cpu()
        out: dict[str, float] = {"targets": float(len(pe)), "success_rate": self.success_rate}
        if self.collision_free is not None and len(pe):
            out["collision_free_rate"] = float(self.collision_free.double().mean())
        if len(pe):
            for name, v in (("pos_err", pe), ("rot_err", re)):
                out[f"{name}_median"] = float(v.median())
                out[f"{name}_p99"] = float(torch.quantile(v, 0.99))
                out[f"{name}_max"] = float(v.max())
            out["iterations_mean"] = float(self.iterations.double().mean())
        out.update({f"{k}_s": v for k, v in self.timings.items()})
        return out


def _field_defaults() -> tuple[frozenset, dict, tuple]:
    """:meth:`IKResult._of`'s tables: the fields without a default, ``{name: value}`` of the fields whose
    default is a value (immutable: None, ``()``), and ``(name, make)`` of those whose default a
    factory makes (``make()`` a fresh one, as the dataclass's factory makes it)."""
    from dataclasses import fields

    required, constant, factories = [], {}, []
    for f in fields(IKResult):
        if f.default_factory is not MISSING:
            factories.append((f.name, f.default_factory))
        elif f.default is not MISSING:  # (a _Deferrable field's is its descriptor's own default)
            constant[f.name] = f.default
        else:
            required.append(f.name)
    return frozenset(required), constant, tuple(factories)


_REQUIRED, _CONSTANT_DEFAULTS, _FACTORIES = _field_defaults()
