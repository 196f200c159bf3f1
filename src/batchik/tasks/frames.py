"""Several frames at once: one frame task per end frame of a tree, stacked.

A :class:`FramesTask` holds ``F`` frame tasks (``batchik.tasks.frame``, each of its own kind:
pose, position, free axis, bounds), all of ``N`` rows, an optional ``(N, F)`` mask of the frames
that have a target in each row, and per-frame tolerances. For the end-frame states ``R (N, F, 3,
3)``, ``p (N, F, 3)`` and Jacobians ``J (N, F, 6, n)`` of one pass over the tree
(``kinematics.frame_states``) it gives the frames' residuals stacked, ``e (N, sum m_f)`` with
``de/dx (N, sum m_f, n)`` (a masked frame's rows are zero), and errors the solvers compare against
the solve's tolerances: each frame's error scaled by ``pos_tol / pos_tol_f`` (and likewise for the
rotation), the worst frame's kept. So the batched solvers, which work on one ``pos_err`` and one
``rot_err`` per problem, treat a problem of several frames exactly as one of a single frame, and
``score <= 1`` means every frame is within its own tolerances.

:meth:`FramesTask.judge` gives the per-frame errors ``(N, F)`` in float64 from Pinocchio's
placements (each kind's own ``judge``), unscaled, as results report them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from .frame import Evaluation, FrameTask, tolerance_score

__all__ = ["FramesTask", "frames_task", "extra_tasks"]


@dataclass(frozen=True, eq=False)
class FramesTask:
    """The frame tasks of ``F`` end frames, ``N`` rows each.

    Attributes:
        tasks: ``F`` frame tasks (one per end frame, ``robot.frames`` order), ``N`` rows each.
        mask: ``(N, F)`` bool, False where a row has no target for that frame (its rows are zero,
            its errors 0); ``None``: every frame has a target.
        pos_scale, rot_scale: ``(F,)`` the solve's tolerance over each frame's own (1 where a frame
            keeps the solve's tolerances).
        extras: ``E`` tasks on several frames or on the whole robot, stacked after the frames' rows
            (``batchik.tasks.relative.RelativeTask``, ``batchik.tasks.com.CenterOfMassTask``, ``N``
            rows each, their own ``pos_scale``, ``rot_scale``); :meth:`judge` reports them as
            columns ``F .. F + E - 1``.
    """

    tasks: tuple[FrameTask, ...]
    mask: torch.Tensor | None = None
    pos_scale: tuple[float, ...] = ()
    rot_scale: tuple[float, ...] = ()
    extras: tuple = ()

    def __post_init__(self) -> None:
        F = len(self.tasks)
        if not self.pos_scale:
            object.__setattr__(self, "pos_scale", (1.0,) * F)
        if not self.rot_scale:
            object.__setattr__(self, "rot_scale", (1.0,) * F)

    # ----- what the solvers use --------------------------------------------------------------
    def evaluate(self, R: torch.Tensor, p: torch.Tensor, J: torch.Tensor | None = None, x: torch.Tensor | None = None,
                 robot=None) -> Evaluation:
        """Residual ``(N, sum m_f)``, its Jacobian ``(N, sum m_f, n)`` (if ``J``, ``(N, F, 6, n)`` or
        ``kinematics.FrameJacobians``, is given) and the worst frame's scaled errors ``(N,)`` at the
        states ``R (N, F, 3, 3)``, ``p (N, F, 3)``; the ``extras``' rows after them (a centre of mass
        needs the variables ``x (N, n)`` and the ``robot``)."""
        from ..kinematics import FrameJacobians

        compact = isinstance(J, FrameJacobians)
        es, Js, pes, res = [], [], [], []
        for f, task in enumerate(self.tasks):
            Jf = None if J is None else (J.blocks[f] if compact else J[:, f])
            ev = task.evaluate(R[:, f], p[:, f], Jf)
            e, Je, pe, re = ev.residual, ev.jacobian, ev.pos_err * self.pos_scale[f], ev.rot_err * self.rot_scale[f]
            if self.mask is not None:
                m = self.mask[:, f].to(e.dtype)
                e, pe, re = e * m[:, None], pe * m, re * m
                Je = None if Je is None else Je * m[:, None, None]
            if not task.judges_rotation:
                re = torch.zeros_like(re)
            es.append(e)
            Js.append(Je)
            pes.append(pe)
            res.append(re)
        extra = [t.evaluate(R, p, J, x, robot) for t in self.extras]
        e = torch.cat(es + [ev.residual for ev in extra], dim=1)
        if J is None:
            Jall = None
        elif compact:  # each frame's rows hold its own columns, the rest zero
            Jall = e.new_zeros(e.shape[0], e.shape[1], J.n)
            r0 = 0
            for f, Je in enumerate(Js):
                J.place(Jall, slice(r0, r0 + Je.shape[1]), Je, f)
                r0 += Je.shape[1]
            for ev in extra:  # (dense already: they span several frames' columns)
                Jall[:, r0 : r0 + ev.jacobian.shape[1]] = ev.jacobian
                r0 += ev.jacobian.shape[1]
        else:
            Jall = torch.cat(Js + [ev.jacobian for ev in extra], dim=1)
        for t, ev in zip(self.extras, extra):
            pes.append(ev.pos_err * t.pos_scale)
            res.append(ev.rot_err * t.rot_scale if t.judges_rotation else torch.zeros_like(ev.rot_err))
        return Evaluation(e, Jall, torch.stack(pes, -1).amax(-1), torch.stack(res, -1).amax(-1))

    def judge(self, R: np.ndarray, p: np.ndarray, q: np.ndarray | None = None, oracle=None
              ) -> tuple[np.ndarray, np.ndarray]:
        """``pos_err (N, F)`` [m], ``rot_err (N, F)`` [rad] in float64 numpy of the placements
        ``R (N, F, 3, 3)``, ``p (N, F, 3)`` (Pinocchio's): each frame's kind judges it; a masked
        frame's errors are 0, a position-only frame's ``rot_err`` is reported but not judged. With
        ``extras``, ``(N, F + E)``, their columns last (judged on the configurations ``q (N, n)`` by
        the ``oracle``'s Pinocchio model where they need it)."""
        pe = np.empty(p.shape[:2])
        re = np.empty(p.shape[:2])
        for f, task in enumerate(self.tasks):
            pe[:, f], re[:, f] = task.judge(R[:, f], p[:, f])
        if self.mask is not None:
            m = self.mask.cpu().numpy()
            pe, re = np.where(m, pe, 0.0), np.where(m, re, 0.0)
        if self.extras:
            judged = [t.judge(R, p, q, oracle) for t in self.extras]
            pe = np.concatenate([pe, np.stack([a for a, _ in judged], 1)], 1)
            re = np.concatenate([re, np.stack([b for _, b in judged], 1)], 1)
        return pe, re

    def residual64(self, R: np.ndarray, p: np.ndarray, J: np.ndarray | None = None, q: np.ndarray | None = None,
                   oracle=None):
        """The float64 mirror of :meth:`evaluate` for the Pinocchio polish: ``e (N, sum m_f)`` and,
        with ``J (N, F, 6, n)``, ``de/dx``, numpy (the ``extras`` on ``q (N, n)`` and the ``oracle``)."""
        es, Js = [], []
        m = None if self.mask is None else self.mask.cpu().numpy().astype(np.float64)
        for f, task in enumerate(self.tasks):
            e, Je = task.residual64(R[:, f], p[:, f], None if J is None else J[:, f])
            if m is not None:
                e = e * m[:, f, None]
                Je = None if Je is None else Je * m[:, f, None, None]
            es.append(e)
            Js.append(Je)
        for t in self.extras:
            e, Je = t.residual64(R, p, J, q, oracle)
            es.append(e)
            Js.append(Je)
        return np.concatenate(es, axis=1), (None if J is None else np.concatenate(Js, axis=1))

    @property
    def judges_rotation(self) -> bool:
        """Whether any frame's rotation is part of success."""
        return any(t.judges_rotation for t in self.tasks) or any(t.judges_rotation for t in self.extras)

    def rot_tol(self, rot_tol: float) -> float | None:
        """``rot_tol`` where some frame's rotation is judged, else None."""
        return rot_tol if self.judges_rotation else None

    def score(self, pos_err, rot_err, pos_tol: float, rot_tol: float):
        """How far from success, for the worst scaled errors of :meth:`evaluate` (any shape): ``max(
        pos_err / pos_tol, rot_err / rot_tol)`` (the rotation where some frame judges it); <= 1
        means every frame is within its own tolerances. Torch or numpy."""
        return tolerance_score(pos_err, rot_err, pos_tol, self.rot_tol(rot_tol))

    def frame_score(self, pos_err, rot_err, pos_tol: float, rot_tol: float):
        """:meth:`score` for per-frame errors ``(N, F)`` (:meth:`judge`'s): the worst frame's
        ``max(pos_err_f / pos_tol_f, rot_err_f / rot_tol_f)`` ``(N,)``, a frame's rotation counted
        where its kind judges it, masked frames not at all. Numpy."""
        judged = np.array([t.judges_rotation for t in (*self.tasks, *self.extras)])
        pos_scale = np.asarray((*self.pos_scale, *(t.pos_scale for t in self.extras)))
        rot_scale = np.asarray((*self.rot_scale, *(t.rot_scale for t in self.extras)))
        s = pos_err * pos_scale / pos_tol
        r = np.where(judged, rot_err * rot_scale / rot_tol, 0.0)
        out = np.maximum(s, r)
        if self.mask is not None:
            m = self.mask.cpu().numpy()
            if self.extras:
                m = np.concatenate([m, np.ones((len(m), len(self.extras)), dtype=bool)], 1)
            out = np.where(m, out, 0.0)
        return out.max(-1)

    # ----- rows, dtype, device ---------------------------------------------------------------
    @property
    def rows(self) -> int:
        """The number of rows ``N``."""
        return self.tasks[0].rows

    def take(self, index: torch.Tensor | slice) -> FramesTask:
        """The rows ``index`` (an index tensor, a mask or a slice) of every frame."""
        mask = None if self.mask is None else self.mask[index.to(self.mask.device) if isinstance(index, torch.Tensor)
                                                       else index]
        return replace(self, tasks=tuple(t.take(index) for t in self.tasks), mask=mask,
                       extras=tuple(t.take(index) for t in self.extras))

    def cat(self, other: FramesTask) -> FramesTask:
        """This task's rows followed by ``other``'s."""
        mask = None
        if self.mask is not None or other.mask is not None:
            mine = self.mask if self.mask is not None else torch.ones(self.rows, len(self.tasks), dtype=torch.bool)
            theirs = other.mask if other.mask is not None else torch.ones(other.rows, len(other.tasks), dtype=torch.bool)
            mask = torch.cat([mine, theirs.to(mine.device)])
        return replace(self, tasks=tuple(a.cat(b) for a, b in zip(self.tasks, other.tasks)), mask=mask,
                       extras=tuple(a.cat(b) for a, b in zip(self.extras, other.extras)))

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> FramesTask:
        """Every frame's task in ``dtype`` on ``device``."""
        mask = None if self.mask is None else self.mask.to(device=device)
        return replace(self, tasks=tuple(t.to(dtype, device) for t in self.tasks), mask=mask,
                       extras=tuple(t.to(dtype, device) for t in self.extras))

    def with_targets(self, R: torch.Tensor, p: torch.Tensor) -> FramesTask:
        """The same kinds, parameters, mask and tolerances for other targets ``R (N, F, 3, 3)``,
        ``p (N, F, 3)`` (differentiable in them: ``batchik.solver.implicit``)."""
        return replace(self, tasks=tuple(t.with_targets(R[:, f], p[:, f]) for f, t in enumerate(self.tasks)))

    def describe(self) -> dict:
        """Each frame's kind and parameters, and its tolerance scales, as plain JSON values."""
        return {
            "kind": "frames",
            "frames": [t.describe() for t in (*self.tasks, *self.extras)],
            "pos_scale": [*self.pos_scale, *(t.pos_scale for t in self.extras)],
            "rot_scale": [*self.rot_scale, *(t.rot_scale for t in self.extras)],
            "masked": self.mask is not None,
        }

    @property
    def targets(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``R (N, F, 3, 3)``, ``p (N, F, 3)``: every frame's target (for seeding a floating base)."""
        return torch.stack([t.R for t in self.tasks], dim=1), torch.stack([t.p for t in self.tasks], dim=1)


FRAME_NUMBERS = ("pos_weight", "rot_weight", "pos_tol", "rot_tol")
"""The ``frame_options`` that are numbers (and ``SolveConfig`` fields)."""
_FRAME_KEYS = ("free_axis", "pos_bounds", "rot_bounds", *FRAME_NUMBERS)


def frames_task(
    poses: torch.Tensor,
    frames: tuple[str, ...],
    *,
    mask: torch.Tensor | None = None,
    frame_options: dict | None = None,
    pos_tol: float,
    rot_tol: float,
    extras: tuple = (),
    **kind,
) -> FramesTask:
    """The :class:`FramesTask` of targets ``poses (B, F, 4, 4)`` for the end frames ``frames``.

    ``kind`` (``free_axis``, ``pos_bounds``, ``rot_bounds``, ``pos_weight``, ``rot_weight``, as
    :func:`batchik.tasks.frame_task` takes them) applies to every frame; ``frame_options`` maps a
    frame name to its own values of those keys and of ``pos_tol`` / ``rot_tol`` (that frame's
    tolerances, [m] / [rad]). ``mask (B, F)`` bool: False where a row has no target for a frame.
    ``extras``: the tasks on several frames or on the whole robot (:class:`FramesTask`), stacked
    after the frames (a row may then have no frame target).
    """
    from ..checks import check_number
    from ..errors import InputError, InputTypeError
    from .frame import frame_task

    options = {} if frame_options is None else frame_options
    if not isinstance(options, dict):
        raise InputTypeError(f"frame_options: expected a dict {{frame: {{setting: value}}}}, got "
                             f"{type(options).__name__}", argument="frame_options")
    unknown = sorted(set(options) - set(frames))
    if unknown:
        raise InputError(f"frame_options: {unknown} are not end frames of the robot (frames: {list(frames)})",
                         argument="frame_options")
    tasks, pos_scale, rot_scale = [], [], []
    for f, name in enumerate(frames):
        own = options.get(name, {})
        if not isinstance(own, dict) or set(own) - set(_FRAME_KEYS):
            raise InputError(f"frame_options: {name!r}: expected a dict with keys among {list(_FRAME_KEYS)}, got "
                             f"{own!r}", argument="frame_options")
        own = dict(own)
        for key in FRAME_NUMBERS:  # numbers: checked, the key named
            if key in own:
                positive = key.endswith("_tol")
                own[key] = check_number(f"frame_options[{name!r}][{key!r}]", own[key], low=0.0, strict=positive)
        settings = {**kind, **{k: v for k, v in own.items() if k not in ("pos_tol", "rot_tol")}}
        try:
            tasks.append(frame_task(poses[:, f], **settings))
        except (InputError, InputTypeError) as exc:
            if not set(own) - {"pos_tol", "rot_tol"}:  # the call's own free_axis / bounds: its own argument
                raise
            raise type(exc)(f"frame_options: {name!r}: {exc}", argument="frame_options") from None
        pos_scale.append(pos_tol / own.get("pos_tol", pos_tol))
        rot_scale.append(rot_tol / own.get("rot_tol", rot_tol))
    if mask is not None:
        if not isinstance(mask, torch.Tensor):
            try:
                mask = torch.as_tensor(np.asarray(mask))
            except (TypeError, ValueError, RuntimeError):
                raise InputTypeError(f"frame_mask: expected a bool array of shape {tuple(poses.shape[:2])} "
                                     f"(targets, frames), got {type(mask).__name__}", argument="frame_mask") from None
        if mask.dtype != torch.bool or tuple(mask.shape) != tuple(poses.shape[:2]):
            raise InputError(f"frame_mask: expected a bool array of shape {tuple(poses.shape[:2])} (targets, frames), "
                             f"got {mask.dtype} {tuple(mask.shape)}", argument="frame_mask")
        if not extras and not bool(mask.any(1).all()):
            row = int(torch.nonzero(~mask.any(1))[0])
            raise InputError(f"frame_mask: row {row} has no frame with a target", argument="frame_mask")
        mask = mask.to(poses.device)
    return FramesTask(tuple(tasks), mask, tuple(pos_scale), tuple(rot_scale), tuple(extras))


def extra_tasks(robot, specs, rows: int, *, pos_tol: float, rot_tol: float, pos_weight: float = 1.0,
                rot_weight: float = 1.0) -> tuple:
    """The float64 tasks (:class:`FramesTask`'s ``extras``) of ``specs``, ``batchik.problem``'s
    :class:`~batchik.problem.Relative` and :class:`~batchik.problem.CenterOfMass` tasks, for
    ``robot`` (the robot of several frames solved on), ``rows`` targets."""
    from ..errors import InputTypeError
    from .com import center_of_mass_task
    from .relative import relative_task

    out = []
    for k, spec in enumerate(specs):
        where = f"extra_tasks[{k}]"
        kind = type(spec).__name__
        if kind == "Relative":
            out.append(relative_task(robot, spec, rows, pos_tol=pos_tol, rot_tol=rot_tol, pos_weight=pos_weight,
                                     rot_weight=rot_weight, where=where))
        elif kind == "CenterOfMass":
            out.append(center_of_mass_task(robot, spec, rows, pos_tol=pos_tol, where=where))
        else:
            raise InputTypeError(f"{where}: expected a Relative or CenterOfMass task, got {kind}", argument=where)
    return tuple(out)
