"""Extra cost terms on ``q`` that both solvers accept, besides reaching the target pose.

A term is either a *residual* ``r(q): (N, dof) -> (N, k)`` (its cost is ``|r|^2``; the Gauss-Newton
path needs this form and its Jacobian ``(N, k, dof)``) or a *scalar* ``c(q): (N, dof) -> (N,)``
(the autograd solver only). Rows are independent problems: row ``n`` of the output may depend on
row ``n`` of ``q`` only, which is what lets one backward pass per residual component give the whole
batched Jacobian.

* :class:`PostureCost` -- ``sqrt(weight) (q - reference)``: stay near a posture (continuous joints
  compared modulo 2 pi).
* :class:`LimitMarginCost` -- ``sqrt(weight) max(0, margin - distance to the nearer limit)`` per
  bounded joint: keep away from the joint limits.
* :class:`ResidualCost` -- any differentiable user residual; Jacobian by torch autograd.
* :class:`ScalarCost` -- any differentiable user cost (``method="autograd"`` only).

How they enter the solvers (see ``solve(..., costs=...)``): the Gauss-Newton path first solves the
pose, then lowers the costs in the null space of the pose task (``batchik.solver.secondary``), so the
pose stays within tolerance and the costs choose among the solutions (for a 6-DoF arm, among the
seeds' solution branches only). The autograd path adds ``sum(cost)`` to its pose loss.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from ..checks import check_number
from ..errors import InputError, InputTypeError

if TYPE_CHECKING:  # the oracle imports the tasks and Robot.oracle the oracle: Robot for annotations only
    from ..robots import Robot

__all__ = ["CostTerm", "PostureCost", "LimitMarginCost", "ResidualCost", "ScalarCost", "check_costs", "total_cost"]


class CostTerm:
    """Base of the cost terms. Subclasses implement ``residual`` (and optionally an analytic
    ``residual_and_jacobian``) or, for a scalar-only term, ``value``."""

    has_residual: bool = True

    def residual(self, robot: Robot, q: torch.Tensor) -> torch.Tensor:
        """``(N, k)`` residual at ``q (N, dof)``."""
        raise NotImplementedError

    def residual_and_jacobian(self, robot: Robot, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``r (N, k)`` and ``dr/dq (N, k, dof)``, by autograd: one backward pass per component."""
        with torch.enable_grad():
            qg = q.detach().requires_grad_(True)
            r = self.residual(robot, qg)
            _check_output(r, q, 2, self)
            rows = []
            for i in range(r.shape[1]):
                (g,) = torch.autograd.grad(r[:, i].sum(), qg, retain_graph=i + 1 < r.shape[1], allow_unused=True)
                rows.append(torch.zeros_like(q) if g is None else g)
        J = torch.stack(rows, dim=1) if rows else q.new_zeros(q.shape[0], 0, q.shape[1])
        return r.detach(), J

    def value(self, robot: Robot, q: torch.Tensor) -> torch.Tensor:
        """``(N,)`` cost at ``q (N, dof)``, differentiable: ``|residual|^2`` by default."""
        r = self.residual(robot, q)
        _check_output(r, q, 2, self)
        return (r * r).sum(-1)

    def check(self, robot: Robot) -> None:
        """Raise if the term does not fit ``robot`` (wrong reference length, ...)."""


def _check_output(out: object, q: torch.Tensor, ndim: int, term: CostTerm) -> None:
    want = f"(N={q.shape[0]}, k)" if ndim == 2 else f"(N={q.shape[0]},)"
    if not isinstance(out, torch.Tensor) or out.ndim != ndim or out.shape[0] != q.shape[0]:
        got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise InputError(f"costs: {type(term).__name__} returned {got}, expected a tensor of shape {want}")


def _check_weight(name: str, weight: float) -> float:
    return check_number(name, weight, low=0)


@dataclass(frozen=True, eq=False)
class PostureCost(CostTerm):
    """``weight * sum_j w_j (q_j - reference_j)^2``: stay near a reference posture.

    Attributes:
        reference: ``(dof,)`` the posture [rad or m]; continuous joints are compared modulo 2 pi.
        weight: overall weight (the residual is ``sqrt(weight) * sqrt(joint_weights) * (q - ref)``).
        joint_weights: ``(dof,)`` per-joint weights >= 0, or None for all ones.

    Example: ``solve(robot, T, costs=[PostureCost(robot.neutral(), weight=1e-2)])``.
    """

    reference: torch.Tensor
    weight: float = 1.0
    joint_weights: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.reference, torch.Tensor) or self.reference.ndim != 1:
            raise InputTypeError(f"reference: expected a (dof,) tensor, got {_describe(self.reference)}")
        if not bool(torch.isfinite(self.reference).all()):
            raise InputError("reference: holds NaN or inf")
        _check_weight("weight", self.weight)
        jw = self.joint_weights
        if jw is not None and (not isinstance(jw, torch.Tensor) or jw.shape != self.reference.shape or bool((jw < 0).any())):
            raise InputError(f"joint_weights: expected a {tuple(self.reference.shape)} tensor >= 0, got {_describe(jw)}")

    def check(self, robot: Robot) -> None:
        if self.reference.shape != (robot.dof,):
            raise InputError(
                f"reference: expected shape ({robot.dof},) for {robot.name}'s joints, got {tuple(self.reference.shape)}"
            )

    def _scale(self, q: torch.Tensor) -> torch.Tensor:
        s = torch.full((q.shape[-1],), math.sqrt(self.weight), dtype=q.dtype, device=q.device)
        return s if self.joint_weights is None else s * self.joint_weights.to(q).sqrt()

    def residual(self, robot: Robot, q: torch.Tensor) -> torch.Tensor:
        return robot.joint_difference(q, self.reference.to(q)) * self._scale(q)

    def residual_and_jacobian(self, robot, q):
        s = self._scale(q)
        return self.residual(robot, q), torch.diag_embed(s.expand_as(q))


@dataclass(frozen=True, eq=False)
class LimitMarginCost(CostTerm):
    """``weight * sum_j max(0, margin - min(q_j - lower_j, upper_j - q_j))^2`` over bounded joints:
    a quadratic penalty that is zero while every joint is at least ``margin`` from its limits.

    Attributes:
        margin: [rad or m] the clearance wanted (a joint range narrower than ``2 margin`` is
            penalised towards its middle).
        weight: overall weight.

    Example: ``solve(robot, T, costs=[LimitMarginCost(margin=0.2, weight=1.0)])``.
    """

    margin: float
    weight: float = 1.0

    def __post_init__(self) -> None:
        _check_weight("margin", self.margin)
        _check_weight("weight", self.weight)

    def residual_and_jacobian(self, robot, q):
        bounded = torch.isfinite(robot.lower) & torch.isfinite(robot.upper)
        lo = torch.where(bounded, robot.lower, torch.zeros_like(robot.lower)).to(q)
        hi = torch.where(bounded, robot.upper, torch.zeros_like(robot.upper)).to(q)
        s = math.sqrt(self.weight)
        below = (self.margin - (q - lo)).clamp_min(0)  # penetration of the lower margin band
        above = (self.margin - (hi - q)).clamp_min(0)
        # The nearer limit counts: max(0, margin - min(dist)) = max(below, above).
        r = torch.where(bounded, torch.maximum(below, above), torch.zeros_like(q)) * s
        sign = torch.where(above > below, 1.0, -1.0).to(q)
        dr = torch.where(bounded & (r > 0), sign * s, torch.zeros_like(q))
        return r, torch.diag_embed(dr)

    def residual(self, robot, q):
        return self.residual_and_jacobian(robot, q)[0]


@dataclass(frozen=True, eq=False)
class ResidualCost(CostTerm):
    """A user residual ``fn(q (N, dof)) -> (N, k)``, cost ``weight * |fn(q)|^2``; its Jacobian is
    computed by torch autograd (``fn`` must be differentiable torch code, row n depending on q[n]).

    Example (keep the wrist joint near 0 and the elbow near 1 rad on a Panda)::

        ResidualCost(lambda q: torch.stack([q[:, 6], q[:, 3] + 1.0], dim=-1), weight=0.1)
    """

    fn: Callable[[torch.Tensor], torch.Tensor]
    weight: float = 1.0

    def __post_init__(self) -> None:
        _check_callable(self.fn, "(N, dof) -> (N, k)")
        _check_weight("weight", self.weight)

    def residual(self, robot, q):
        r = self.fn(q)
        _check_output(r, q, 2, self)
        return r * math.sqrt(self.weight)


@dataclass(frozen=True, eq=False)
class ScalarCost(CostTerm):
    """A user cost ``fn(q (N, dof)) -> (N,)``, any differentiable torch function (a learned
    critic, a smooth barrier); only ``method="autograd"`` accepts it (Gauss-Newton needs a
    residual: use :class:`ResidualCost`).

    Example: ``ScalarCost(lambda q: (q[:, 0] - 0.5).abs().pow(3), weight=0.1)``.
    """

    fn: Callable[[torch.Tensor], torch.Tensor]
    weight: float = 1.0
    has_residual = False

    def __post_init__(self) -> None:
        _check_callable(self.fn, "(N, dof) -> (N,)")
        _check_weight("weight", self.weight)

    def value(self, robot, q):
        c = self.fn(q)
        _check_output(c, q, 1, self)
        return c * self.weight


def _check_callable(fn: object, signature: str) -> None:
    if not callable(fn):
        raise InputTypeError(f"fn: expected a callable {signature}, got {type(fn).__name__}")


def _describe(x: object) -> str:
    return f"shape {tuple(x.shape)}" if isinstance(x, torch.Tensor) else type(x).__name__


def check_costs(costs: tuple, robot: Robot, method: str) -> None:
    """Raise a clear error for a cost that is not a :class:`CostTerm`, does not fit ``robot``, or
    (a scalar cost) cannot be used by ``method``."""
    for i, c in enumerate(costs):
        if not isinstance(c, CostTerm):
            raise InputTypeError(
                f"costs[{i}]: expected a PostureCost, LimitMarginCost, ResidualCost or ScalarCost, got "
                f"{type(c).__name__} (wrap a callable in ResidualCost or ScalarCost)"
            )
        c.check(robot)
        if method == "lm" and not c.has_residual:
            raise InputError(
                f"costs[{i}]: a ScalarCost needs method='autograd'; the Gauss-Newton method takes residual "
                "costs (PostureCost, LimitMarginCost, ResidualCost)"
            )


def total_cost(costs: tuple, robot: Robot, q: torch.Tensor) -> torch.Tensor:
    """``(...)`` sum of the terms' values at ``q (..., dof)`` (0 without terms)."""
    flat = q.reshape(-1, q.shape[-1])
    out = torch.zeros(flat.shape[0], dtype=q.dtype, device=q.device)
    for c in costs:
        out = out + c.value(robot, flat)
    return out.reshape(q.shape[:-1])


def stacked_residuals(costs: tuple, robot: Robot, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """All residual terms at ``q (N, dof)`` stacked: ``r (N, K)`` and ``dr/dq (N, K, dof)``."""
    rs, Js = [], []
    for c in costs:
        r, J = c.residual_and_jacobian(robot, q)
        rs.append(r)
        Js.append(J)
    return torch.cat(rs, dim=1), torch.cat(Js, dim=1)
