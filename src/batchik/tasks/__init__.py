"""The task layer: every objective of a solve defined once, as an error and its exact Jacobian.

* :mod:`~batchik.tasks.frame` -- what an end frame must reach: :class:`PoseTask`,
  :class:`PositionTask`, :class:`FreeAxisTask`, :class:`BoundsTask` (residual, Jacobian, errors,
  and the oracle's float64 judgement), built by :func:`frame_task`.
* :mod:`~batchik.tasks.frames` -- several end frames of a tree at once: :class:`FramesTask`, one
  frame task per frame, stacked, with a mask and per-frame tolerances.
* :mod:`~batchik.tasks.relative` -- one end frame's pose in another's: :class:`RelativeTask`;
  :mod:`~batchik.tasks.com` -- the centre of mass at a point or over a support polygon:
  :class:`CenterOfMassTask`; both stacked after a :class:`FramesTask`'s frames.
* :mod:`~batchik.tasks.joint` -- terms on the configuration itself: :class:`PostureCost`,
  :class:`LimitMarginCost`, :class:`ResidualCost` (user residual), :class:`ScalarCost`.
* :mod:`~batchik.tasks.linalg` -- the damped least-squares step, the pseudo-inverse, the null-space
  projector and the held-joint mask that every solver step shares.

The batched LM, the autograd solver, the null-space secondary objective, the implicit gradients,
the velocity step and the Pinocchio polish all consume these; none writes its own.
"""

from .frame import (
    AXES,
    BoundsTask,
    Evaluation,
    FrameTask,
    FreeAxisTask,
    PoseTask,
    PositionTask,
    evaluate_frame_task,
    frame_task,
    kind_arguments,
    tolerance_score,
)
from .com import CenterOfMassTask, mass_model
from .frames import FramesTask, extra_tasks, frames_task
from .relative import RelativeTask
from .joint import CostTerm, LimitMarginCost, PostureCost, ResidualCost, ScalarCost, check_costs, stacked_residuals, total_cost
from .linalg import damped_step, held_joints, held_step, null_space_projector, pseudo_inverse, spd_solve

__all__ = [
    "AXES",
    "Evaluation",
    "FrameTask",
    "FramesTask",
    "frames_task",
    "extra_tasks",
    "RelativeTask",
    "CenterOfMassTask",
    "mass_model",
    "PoseTask",
    "PositionTask",
    "FreeAxisTask",
    "BoundsTask",
    "frame_task",
    "evaluate_frame_task",
    "kind_arguments",
    "tolerance_score",
    "CostTerm",
    "PostureCost",
    "LimitMarginCost",
    "ResidualCost",
    "ScalarCost",
    "check_costs",
    "total_cost",
    "stacked_residuals",
    "spd_solve",
    "damped_step",
    "pseudo_inverse",
    "null_space_projector",
    "held_joints",
    "held_step",
]
