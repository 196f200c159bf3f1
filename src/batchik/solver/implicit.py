"""Gradients through IK solutions, by the implicit function theorem (``solve(..., differentiable=True)``).

At a returned solution ``q*`` of target ``T`` the residual of the solve's frame task vanishes
(``batchik.tasks``; for a full pose ``r(q*, T) = W log6(T^-1 f(q*)) = 0``). Differentiating, ``dr/dq dq* + dr/dT dT = 0``, so

    dq*/dT = -P dr/dT,   P = (dr/dq)^+   (minimum-norm pseudo-inverse, lightly damped)

which ``solve`` attaches to its answer as ``q = q* + (c - c.detach())`` with ``c = -P r(q*, T)``:
the value is exactly ``q*``, the gradient with respect to ``T`` is exactly ``-P dr/dT``.

* Redundancy (7-DoF arms): ``dr/dq`` (6 x 7) has a one-dimensional null space, and ``P`` picks the
  least joint change -- the first-order result of Gauss-Newton warm-started at ``q*`` (which is what
  the float64 polish does), not of a solve from fresh random seeds, which may land anywhere on the
  self-motion manifold. With ``costs`` the gradient is still this minimum-norm one; the sensitivity
  of the costs' optimum along the null space is not included.
* Fewer joints than task rows (a 5-DoF arm): ``P`` is the weighted least-squares inverse, the
  derivative of the least-squares solution while the residual stays small.
* Joints held on a limit (active set, as in the solver) have zero sensitivity: their columns are
  dropped from ``dr/dq`` before the inversion.
* Free axes and boxes: the residual does not change with a rotation of the target about its free
  axis, nor with a target motion that keeps the frame inside its box, so neither moves ``q``.
* Targets not solved (``success`` False) get zero gradient and a :class:`UnsolvedTargetWarning`;
  ``result.success`` is the per-target flag.
* Near singular configurations ``P`` is damped (``_DAMPING``): gradients stay finite but large.
* ``(B, 7)`` targets: the gradient flows through the quaternion normalisation; ``(B, 4, 4)``
  targets: through the projection of the rotation block onto SO(3) (``lie.as_poses``), which is
  exact for perturbations along SO(3); the bottom row gets zero gradient.
* User seeds (``initial_q``): a solution warm-started from a user seed moves with it along the
  null space, ``dq*/dq0 = I - P dr/dq`` (zero for a 6-DoF arm at a regular pose), for the targets
  whose returned ``q`` descends from that seed. The solver records this per seed slot
  (``LMOutput.from_seed``): a slot whose seed stalled and was re-seeded at random (``restarts``),
  or that a spare problem's result replaced, holds a ``q`` that does not depend on the user's
  seed, and its target's seeds get zero gradient, as do the targets whose best slot is a drawn seed.

Several frames and a floating base (``load_robot(ee=[...])``, ``robot.floating``): the same
theorem on the solver's variables ``x = [base coordinates (6), q]`` (``robot.solver_robot``; a fixed
base has only ``q``) and the stacked residual of every frame (``batchik.tasks.FramesTask``), so
``dx*/dT = -P dr/dT`` with ``P`` the minimum-norm inverse of ``dr/dx (B, sum m_f, n)``:

* Targets ``(B, F, 4, 4)`` / ``(B, F, 7)``: each frame's target moves the whole solution (the
  shared trunk, the base), not only that frame's own joints. A masked frame (``frame_mask``
  False) has no residual rows: its target gets exactly zero gradient.
* ``result.base_pose (B, 7)`` carries the gradients of the base's coordinates through
  ``kinematics.base_pose7`` (position, rotation vector -> quaternion, ``qw >= 0``); its value is
  unchanged. Minimum norm is measured in ``x``: metres and radians of the base's coordinates and
  the joints' radians (metres) alike.
* User seeds with a floating base: without ``initial_base_pose`` the base's part of a seed is
  the pose that lays the seed's frames onto the targets (``seeding.align_base``), a function of
  the targets and of the seed's joints. For a target whose ``q`` descends from a user seed the
  gradient includes that dependence through the null space, ``N d x_seed`` (``N = I - P dr/dx``):
  exactly the first-order change of a re-solve warm-started from the same joints. With
  ``initial_base_pose`` the seed's base is the user's and does not follow the targets; the
  gradient with respect to ``initial_base_pose`` (through ``kinematics.base_coordinates``) is that
  null-space part, as for ``initial_q``. Drawn seeds' bases
  also follow the targets, but a solution far from its seed does not follow its seed to first
  order; those targets get the minimum-norm gradient alone, as for a fixed base.

The residual and ``P`` are evaluated in float64 whatever the robot's dtype; the gradient reaches
the targets in their own dtype and device.
"""

from __future__ import annotations

import warnings
from dataclasses import replace

import torch

from ..errors import BatchikWarning
from ..lie import as_poses
from ..robots import Robot
from ..tasks import FrameTask, evaluate_frame_task, held_joints, null_space_projector, pseudo_inverse
from ..tasks.frames import FramesTask
from .result import IKResult

__all__ = ["UnsolvedTargetWarning", "attach_gradients", "solution_sensitivity"]

_DAMPING = 1e-12  # lambda of P = J^T (J J^T + lambda I)^-1, relative to J's unit scale (1/m, 1/rad)


class UnsolvedTargetWarning(BatchikWarning):
    """Some targets of a ``differentiable=True`` solve were not solved: their ``q`` has zero gradient."""


def solution_sensitivity(
    robot: Robot, q: torch.Tensor, task: FrameTask | FramesTask
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The implicit-function pieces at solutions ``q (B, n)`` of ``task`` (B targets), float64.

    ``robot`` is the robot the solver worked on: for several frames or a floating base its
    ``solver_robot``, ``q`` its variables (the base's coordinates first) and ``task`` a
    :class:`batchik.tasks.FramesTask`. Returns ``P (B, n, m)`` the damped minimum-norm inverse of
    the task's residual Jacobian ``J (B, m, n)`` with the columns of joints on a limit dropped
    (their rows of ``P`` are 0), ``J`` itself, and ``free (B, n)`` (False for those held joints;
    the base's coordinates, unbounded, are always free).
    """
    r64 = _in_float64(robot)
    q64 = q.detach().to(torch.float64)
    _, J, _, _ = evaluate_frame_task(r64, task.to(torch.float64), q64)
    # On a limit: within a few ulps of the robot's dtype (solve rounds q inside the limits).
    ulp = 4 * torch.finfo(robot.dtype).eps
    lo, hi = r64.lower, r64.upper
    scale = torch.maximum(lo.abs(), hi.abs())
    scale = torch.where(torch.isfinite(scale), scale, torch.zeros_like(scale)).clamp_min(1)
    free = ~held_joints(q64, lo, hi, tol=ulp * scale)
    P = pseudo_inverse(J * free[:, None, :].to(J.dtype), _DAMPING)
    P = P * free[:, :, None].to(P.dtype)  # exactly zero, not round-off over a small singular value
    return P, J, free


def _in_float64(robot: Robot) -> Robot:
    return robot if robot.dtype == torch.float64 else robot.to(dtype=torch.float64)


def _graph_task(task: FrameTask | FramesTask, poses: torch.Tensor) -> FrameTask | FramesTask:
    """``task`` (float64) for the targets ``poses`` ``(B, 4, 4)`` (a frame task) or ``(B, F, 4, 4)``
    (a :class:`FramesTask`) with their graph; a masked frame's targets are cut from the graph (zero
    gradient, whatever its unused pose)."""
    task = task.to(torch.float64)
    if isinstance(task, FramesTask):
        if task.mask is not None:
            m = task.mask.to(poses.device)[:, :, None, None]
            poses = torch.where(m, poses, poses.detach())
        return task.with_targets(poses[..., :3, :3], poses[..., :3, 3])
    return task.with_targets(poses[:, :3, :3], poses[:, :3, 3])


def _residual_wrt_targets(robot: Robot, q: torch.Tensor, task: FrameTask | FramesTask) -> torch.Tensor:
    """``(B, m)`` the residual of ``task`` (a :func:`_graph_task`) at fixed ``q (B, n)``, float64."""
    return evaluate_frame_task(_in_float64(robot), task, q.detach().to(torch.float64), jacobian=False).residual


def attach_gradients(
    robot: Robot,
    result: IKResult,
    targets: torch.Tensor,
    task: FrameTask | FramesTask,
    initial_q: torch.Tensor | None = None,
    from_seed: torch.Tensor | None = None,
    initial_base: torch.Tensor | None = None,
) -> IKResult:
    """``result`` with ``q`` carrying the implicit gradients (see the module docstring).

    ``robot`` is the robot solved on (a ``solver_robot`` for several frames or a floating base,
    ``result.q (B, n)`` then its variables, the base's coordinates first); ``targets`` the user's
    target tensor (``(B, 4, 4)``, ``(B, 7)`` or a single pose; ``(B, F, 4, 4)``, ``(B, F, 7)`` or
    ``(F, ...)`` for a :class:`FramesTask`) with its autograd graph, ``task`` the solve's frame task
    (its kind and parameters); ``initial_q`` the user's seeds ``(B, dof)`` / ``(B, K, dof)`` (the
    joints only) with their graph, or None; ``from_seed (B, S)`` bool, which seed slots' solutions
    descend from their own seed (``LMOutput.from_seed``; None: none is known to, so ``initial_q``
    gets zero gradient); ``initial_base`` the base coordinates ``(B, 6)`` / ``(B, K, 6)`` of the
    user's seeds (``solve(initial_base_pose=)``, with its graph) for a floating base, or None: the
    seeds' bases were laid onto the targets (``seeding.align_base``).
    """
    poses = as_poses(targets, dtype=torch.float64, device=robot.device)  # differentiable in targets
    if isinstance(task, FramesTask):
        poses = poses.reshape(task.rows, len(task.tasks), 4, 4)
    elif poses.ndim == 2:
        poses = poses[None]
    graph_task = _graph_task(task, poses)
    q_star = result.q
    P, J, free = solution_sensitivity(robot, q_star, task)
    solved = result.success.to(P.device)
    P = P * solved[:, None, None].to(P.dtype)
    r = _residual_wrt_targets(robot, q_star, graph_task)
    c = -(P @ r[..., None])[..., 0]  # (B, n); the value is ~0, the gradient -P dr/dT
    q = q_star + (c - c.detach()).to(q_star.dtype)
    # A floating base's seed is placed on the targets: it depends on them even for a plain initial_q.
    seeded = initial_q is not None and (initial_q.requires_grad or robot.base_coordinates)
    if seeded:
        seeds = initial_q if initial_q.ndim == 3 else initial_q[:, None] if initial_q.ndim == 2 else initial_q[None, None]
        B, K, dof = seeds.shape
        k = result.seed_index.to(seeds.device)
        from_user = solved & (k < K)  # slots k < K started from the user's seeds...
        if from_seed is None:
            from_user = torch.zeros_like(from_user)
        else:  # ...and still hold what descends from them (no restart, no spare result)
            from_user &= from_seed.to(seeds.device).gather(1, k[:, None])[:, 0]
        rows, slot = torch.arange(B, device=seeds.device), k.clamp_max(K - 1)
        seed = seeds[rows, slot].to(torch.float64)  # (B, dof)
        if robot.base_coordinates and initial_base is not None:  # the user's own base
            base = initial_base if initial_base.ndim == 3 else initial_base[:, None].expand(B, K, 6)
            seed = torch.cat([base[rows, slot].to(torch.float64), seed], dim=1)
        elif robot.base_coordinates:  # the base placed as the solve placed it, now with the graph
            from .seeding import align_base

            seed = align_base(_in_float64(robot), torch.cat([seed.new_zeros(B, 6), seed], dim=1), graph_task)
        fm = free.to(torch.float64)
        N = fm[:, :, None] * null_space_projector(J * fm[:, None, :], P) * fm[:, None, :]
        N = N * from_user[:, None, None].to(N.dtype)
        d = seed - seed.detach()
        q = q + (N @ d[..., None])[..., 0].to(q_star.dtype)
    unsolved = int((~solved).sum())
    if unsolved:
        warnings.warn(
            f"solve(differentiable=True): {unsolved} of {len(solved)} targets were not solved; their q "
            "carries zero gradient (see result.success)",
            UnsolvedTargetWarning,
            stacklevel=4,  # the user's solve() call
        )
    return replace(result, q=q)
