"""The solver behind :func:`batchik.solve`, as its stages (see ``pipeline.py`` for their order).

``pipeline`` runs them: the problem checked once, ``seeding``, an engine (``lm`` batched torch,
``pinocchio_lm`` per target, ``compiled`` numba, ``autograd``, ``analytic`` closed forms), ``finish``
(Pinocchio float64 polish and judge: the verdict), ``implicit`` (gradients). ``step`` is the one LM
step and converged test the iterating engines share; ``config`` and ``result`` the types in and out.
"""

from .config import SolveConfig
from .implicit import UnsolvedTargetWarning
from .pipeline import solve
from .result import IKResult
from ..tasks import CostTerm, LimitMarginCost, PostureCost, ResidualCost, ScalarCost

__all__ = [
    "solve",
    "SolveConfig",
    "IKResult",
    "CostTerm",
    "PostureCost",
    "LimitMarginCost",
    "ResidualCost",
    "ScalarCost",
    "UnsolvedTargetWarning",
]
