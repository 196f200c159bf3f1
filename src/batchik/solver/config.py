"""``SolveConfig``: every setting of a batched IK solve, with its default and unit."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, fields, replace

import torch

from ..checks import check_bool, check_choice, check_int, check_number
from ..errors import InputTypeError, PrecisionWarning
from ..tasks import tolerance_score

__all__ = ["SolveConfig", "CONVERGE_MARGIN", "warn_if_beyond_dtype", "updated"]

CONVERGE_MARGIN = 0.5
"""The solvers stop at this fraction of the tolerances, leaving room to rounding and the polish."""

# Tightest tolerances a float32 q meets reliably: q rounds to ~1e-7 rad, the end frame moves ~1e-7 m
# (300 Panda and 300 UR5 targets: 98-100% at pos_tol 1e-7 m / rot_tol 3e-7 rad, 100% at 3e-7 / 9e-7,
# 65-86% at 3e-8 / 9e-8, 10-24% at 1e-8 / 3e-8).
FLOAT32_POS_TOL = 3e-7
FLOAT32_ROT_TOL = 1e-6


@dataclass(frozen=True)
class SolveConfig:
    """Settings of :func:`batchik.solve`. Every field can also be passed to ``solve`` by keyword
    (``solve(robot, T, seeds_per_target=16)``), and datasets store them by name.

    The fields come in the order of the solve's stages:

    - seeds: ``seeds_per_target``, ``seeding``, ``library_size``;
    - engine: ``method``, ``engine``, ``threads``, ``max_problems``;
    - iteration (LM): ``max_iters``, ``restarts``, ``attempt_iters``, ``stop_when_solved``,
      ``init_damping``, ``max_damping``, ``max_step``;
    - iteration (autograd): ``optimizer``, ``learning_rate``, ``autograd_steps``, ``handoff_tol``;
    - tolerances and weights: ``pos_tol``, ``rot_tol``, ``pos_weight``, ``rot_weight``;
    - finish: ``refine``, ``refine_iters``, ``fallback_seeds``, ``judge_all_seeds``, ``finish_workers``;
    - costs: ``costs``, ``cost_iters``.
    """

    # ----- Seeds: the starts of each target's problems (``batchik.solver.seeding``).

    seeds_per_target: int = 6
    """Problems started per target ``S``: user seeds first, then random draws within the limits."""

    seeding: str = "library"
    """Drawn seeds: ``"library"`` (half of them the configurations of a random library whose poses
    lie nearest each target, the rest uniform), ``"uniform"`` (i.i.d. in the limits) or ``"sobol"``
    (scrambled Sobol points). Restarts draw uniformly (Sobol with ``"sobol"``)."""

    library_size: int = 1024
    """Configurations in the ``"library"`` seeding's lookup table (drawn per solve)."""

    # ----- Engine: what iterates, where, how much at once (``batchik.solver.engines``).

    method: str = "lm"
    """``"lm"``: the batched Levenberg-Marquardt (Gauss-Newton) solver; ``"autograd"``: a torch
    optimiser on a differentiable pose loss (``batchik.solver.autograd``). Both end in the same
    Pinocchio polish and judge."""

    engine: str = "auto"
    """Where ``method="lm"`` iterates on a single-frame robot: ``"batched"``, the torch LM over every
    target x seed at once (``batchik.solver.lm``, on the robot's device); ``"pinocchio"``, one problem
    per target at a time on Pinocchio's float64 C++ kinematics (``batchik.solver.pinocchio_lm``, on the
    CPU: far less overhead per iteration); ``"auto"``: ``"compiled"`` on the CPU for a full pose or a
    position (a robot with a closed form too: ``Robot.closed_form``, with ``seeding="library"``, gives
    its exact branches as the first seeds, and most targets need no iteration), else ``"pinocchio"``
    (a closed form's other target kinds) or ``"pinocchio"`` up to ``batchik.solver.pinocchio_lm.PINOCCHIO_MAX_TARGETS`` targets and
    ``"batched"`` past them; ``"compiled"``: every target's whole LM in one compiled function
    (faster from one target on, but its first call without numba's cache compiles it),
    the targets in parallel on the solve's threads (``batchik.solver.compiled``, float64) for full-pose
    and position-only targets of a single-frame chain on the CPU (other target kinds, or a robot on a
    GPU, take the engine ``"auto"`` would). Several frames or a floating base: ``"compiled"``, and
    ``"auto"`` from ``batchik.solver.engines.COMPILED_TREE_MIN_TARGETS`` targets, run the compiled
    tree kernel on the CPU where every frame is a full pose or a position, else the batched LM
    (``"pinocchio"`` too). Costs always take the batched LM; collision tasks take the compiled
    kernel on the CPU where it supports the frame task (``"auto"`` and ``"compiled"``; a chain's or a
    tree's), else the batched LM."""

    threads: int | None = None
    """Torch intra-op threads of the solve, set for its duration and restored after (the CPU's
    operations; on a GPU only its CPU-side bookkeeping). None: automatic, one thread below
    ``batchik.solver.threads.SMALL_PROBLEMS`` problems (targets x seeds), else the cores that are
    free (usable cores less the other processes' load), at least 1 and at most
    ``torch.get_num_threads()``. See ``batchik.solver.threads``."""

    max_problems: int = 262144
    """Largest number of problems (targets x seeds) iterated at once; larger batches are chunked."""

    # ----- Iteration of the LM engines (``batchik.solver.step``: one step and converged test for all).

    max_iters: int = 150
    """Iteration budget of the batched Levenberg-Marquardt loop (each iteration: one FK + Jacobian)."""

    restarts: bool = True
    """Re-seed a problem at random when it stalls in a local minimum, or has not converged within
    ``attempt_iters``, while its target is unsolved: S problems per target, any number of seeds."""

    attempt_iters: int = 20
    """Iterations one seed gets before it is replaced (with ``restarts``): seeds that converge
    almost all do so within ~15 iterations."""

    stop_when_solved: bool = True
    """Stop all of a target's seeds as soon as one reaches the tolerances (per-target early exit);
    False lets every seed run to its own convergence (for multi-solution use)."""

    init_damping: float = 1e-2
    """Initial ``lambda`` of the Levenberg damping ``lambda |e|^2`` (per problem, adapted)."""

    max_damping: float = 1e4
    """A problem whose ``lambda`` grows past this has stalled (no step lowers its error)."""

    max_step: float = 1.0
    """Largest change of any joint in one iteration [rad or m]."""

    # ----- Iteration of ``method="autograd"`` (``batchik.solver.autograd``).

    optimizer: str = "adam"
    """Optimiser of ``method="autograd"``: ``"adam"`` or ``"lbfgs"`` (strong-Wolfe line search)."""

    learning_rate: float = 0.1
    """Adam's initial step [rad in the reparameterised joints]; it decays to 1% over each cycle of 100
    steps, after which the problems still far from their targets are re-seeded (``restarts``)."""

    autograd_steps: int = 300
    """Optimiser steps of ``method="autograd"`` (L-BFGS: iterations, each one or more evaluations)."""

    handoff_tol: float = 3e-3
    """[m] ``method="autograd"`` hands a problem to the Pinocchio polish once ``pos_err <=
    handoff_tol`` and ``rot_err <= 10 handoff_tol`` [rad] (or half the tolerances, if looser;
    only those when ``refine`` is off). Looser hand-offs let local minima on a joint limit, whose
    residual the polish cannot remove, pass for solutions."""

    # ----- Tolerances and weights: what success is (judged by Pinocchio) and how the residual weighs it.

    pos_tol: float = 1e-5
    """Success tolerance on ``|p - p_target|`` [m], judged by Pinocchio in float64."""

    rot_tol: float = 1e-4
    """Success tolerance on the rotation angle of ``R_target^T R`` [rad] (a free axis: on the angle
    between the axes; a box: on the excess outside its rotation interval), judged by Pinocchio."""

    pos_weight: float = 1.0
    """Weight of the translational rows of the residual [1/m]."""

    rot_weight: float = 1.0
    """Weight of the rotational rows [1/rad]; 0 solves for position only (``rot_err`` is reported
    but not part of ``success``)."""

    # ----- Finish: the float64 polish and the verdict (``batchik.solver.finish``).

    refine: bool = True
    """Polish each target's best solution with Pinocchio in float64 before judging it."""

    refine_iters: int = 16
    """Iterations of the float64 polish (at most: a configuration stops once converged, so only
    the ones still short of their target use many; 16 lets the polish finish the autograd
    solver's seeds left a few cm away)."""

    fallback_seeds: int = 5
    """For a target whose best seed fails the float64 check, how many next-best seeds to polish
    (each costs only for those failed targets; 5 with ``refine_iters=16`` brings the autograd
    solver's default settings from ~97.5% to >= 99% on 1,000 Panda targets)."""

    judge_all_seeds: bool = False
    """Also judge every seed's solution with Pinocchio (fills ``IKResult.all_success``; costs B x S
    float64 checks)."""

    finish_workers: int | None = 1
    """Processes the finish (the float64 polish, Pinocchio's judge, coal's collision verdict) runs on,
    the calling process counted: its rows split into contiguous slices, one per process, the answer
    the same bit for bit (``batchik.solver.finish_pool``; the workers, each holding the robot's
    Pinocchio model, stay alive for later solves). None: automatic, 1 below
    ``batchik.solver.finish_pool.FINISH_MIN_ROWS`` rows, else the free cores (as ``threads``), never
    waiting for workers to start (the first large finish starts them in the background). An int is
    taken, capped at the usable cores with a warning; 1 (the default: no process is started unless
    asked for) finishes in the calling process."""

    # ----- Costs on q, lowered among the pose solutions (``batchik.tasks.joint``, ``batchik.solver.secondary``).

    costs: tuple = ()
    """Extra cost terms on q (``batchik.PostureCost``, ``LimitMarginCost``, ``ResidualCost``,
    ``ScalarCost`` for the autograd method only); see ``batchik.tasks.joint``."""

    cost_iters: int = 30
    """Null-space iterations that lower ``costs`` at the LM's pose solutions (``method="lm"``)."""

    def __post_init__(self) -> None:
        # A value of the exact type and in range is what its check would return: only the others are
        # checked (and converted): a config costs 6 us to build, not 34 (under load).
        for name, least in _INTS:
            v = getattr(self, name)
            if type(v) is not int or v < least:
                object.__setattr__(self, name, check_int(name, v, low=least))
        for name in _POSITIVE:
            v = getattr(self, name)
            if type(v) is not float or not 0.0 < v < math.inf:
                object.__setattr__(self, name, check_number(name, v, low=0, strict=True))
        if self.threads is not None and (type(self.threads) is not int or self.threads < 1):
            object.__setattr__(self, "threads", check_int("threads", self.threads, low=1))
        if self.finish_workers is not None and (type(self.finish_workers) is not int or self.finish_workers < 1):
            object.__setattr__(self, "finish_workers", check_int("finish_workers", self.finish_workers, low=1))
        if type(self.rot_weight) is not float or not 0.0 <= self.rot_weight < math.inf:
            object.__setattr__(self, "rot_weight", check_number("rot_weight", self.rot_weight, low=0))
        for name in ("restarts", "stop_when_solved", "refine", "judge_all_seeds"):
            if type(getattr(self, name)) is not bool:
                object.__setattr__(self, name, check_bool(name, getattr(self, name)))
        check_choice("seeding", self.seeding, ("library", "uniform", "sobol"))
        check_choice("method", self.method, ("lm", "autograd"))
        check_choice("engine", self.engine, ("auto", "batched", "pinocchio", "compiled"))
        check_choice("optimizer", self.optimizer, ("adam", "lbfgs"))
        if not isinstance(self.costs, (tuple, list)):
            raise InputTypeError(f"costs: expected a list or tuple of cost terms, got {type(self.costs).__name__}")
        object.__setattr__(self, "costs", tuple(self.costs))

    def score(self, pos_err, rot_err):
        """How far errors are from success for a full pose (position only when ``rot_weight == 0``):
        :func:`batchik.tasks.tolerance_score` with these tolerances; <= 1 is within tolerance.
        Other target kinds score through their task (``FrameTask.score``)."""
        return tolerance_score(pos_err, rot_err, self.pos_tol, None if self.position_only else self.rot_tol)

    @property
    def position_only(self) -> bool:
        """True when orientation is not part of the problem (``rot_weight == 0``)."""
        return self.rot_weight == 0

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        if cls is SolveConfig and _FIELD_NAMES:  # (asked by every solve with settings)
            return _FIELD_NAMES
        return tuple(f.name for f in fields(cls))


_INTS = (("seeds_per_target", 1), ("library_size", 1), ("attempt_iters", 1), ("max_iters", 0), ("refine_iters", 0),
         ("fallback_seeds", 0), ("max_problems", 1), ("autograd_steps", 0), ("cost_iters", 0))
_POSITIVE = ("pos_tol", "rot_tol", "init_damping", "max_damping", "max_step", "pos_weight", "learning_rate",
             "handoff_tol")
_FIELD_NAMES = tuple(f.name for f in fields(SolveConfig))
_PLAIN = (int, float, str, bool, type(None))
_UPDATED: dict = {}
_UPDATED_MAX = 256


def updated(config: SolveConfig, settings: dict) -> SolveConfig:
    """``dataclasses.replace(config, **settings)``, checked, and kept for the next call with the same
    ``config`` (the same object) and settings of plain values (int, float, str, bool, None, of the
    same types): a solve's keyword settings cost a one-target call ~50 us of ``replace`` and
    checks. Other values (a tuple of costs, a numpy number) are checked anew each call."""
    if not all(type(v) in _PLAIN for v in settings.values()):
        return replace(config, **settings)
    key = (id(config), *((k, type(v), v) for k, v in settings.items()))
    hit = _UPDATED.get(key)
    if hit is not None and hit[0] is config:  # (the same object: an id is reused once one is freed)
        return hit[1]
    out = replace(config, **settings)
    if len(_UPDATED) >= _UPDATED_MAX:
        _UPDATED.clear()
    _UPDATED[key] = (config, out)
    return out


def warn_if_beyond_dtype(config: SolveConfig, dtype: torch.dtype, stacklevel: int = 3) -> None:
    """Warn (:class:`~batchik.errors.PrecisionWarning`) when ``config``'s tolerances are tighter
    than a ``dtype`` (float32) ``q`` can meet: such a solve fails most targets with no other hint."""
    if dtype != torch.float32:
        return
    tight = []
    if config.pos_tol < FLOAT32_POS_TOL:
        tight.append(f"pos_tol {config.pos_tol:g} m")
    if not config.position_only and config.rot_tol < FLOAT32_ROT_TOL:
        tight.append(f"rot_tol {config.rot_tol:g} rad")
    if tight:
        warnings.warn(
            f"{' and '.join(tight)} below what a float32 q can meet (~{FLOAT32_POS_TOL:g} m, {FLOAT32_ROT_TOL:g} rad): "
            "most targets will fail; load the robot with dtype=torch.float64 (--dtype float64)",
            PrecisionWarning,
            stacklevel=stacklevel,
        )
