"""The engines a solve iterates on, behind one protocol, and the one rule that picks among them.

An :class:`Engine` takes a checked :class:`~batchik.solver.problem.Problem`, seeds ``(B, S, dof)``,
the settings and a generator, and returns the :class:`~batchik.solver.lm.LMOutput` of the ``S``
seed slots (the one output type of every engine); ``finish`` then picks, polishes and judges.
The adapters call the engines' own modules, unchanged:

- :data:`BATCHED`: the torch LM over every target x seed at once (``batchik.solver.lm``), on the
  robot's device and dtype; the only one iterating on costs, and on collision tasks off the CPU.
- :data:`AUTOGRAD`: a torch optimiser (``batchik.solver.autograd``), ``method="autograd"``.
- :data:`PER_TARGET`: one target at a time on Pinocchio's float64 kinematics (``batchik.solver.pinocchio_lm``).
- :data:`COMPILED`: every target's LM in one numba function (``batchik.solver.compiled``), a serial
  chain's or a tree's (several frames, a floating base), with or without a collision task.
- :class:`ExactAnswers`: the closed form's exact branches (``batchik.solver.analytic`` gives them as
  the first seeds) answered without iterating, ahead of a per-target engine that runs when one of
  them is not exact.

``host`` engines iterate in float64 on the CPU on numpy seeds drawn as such (``make_seeds(...,
fixed_library=True, dtype=torch.float64)``); the others on torch seeds in the robot's dtype, in
chunks of ``SolveConfig.max_problems`` problems (``batchik.solver.pipeline``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Protocol, runtime_checkable

import numpy as np
import torch

from ..tasks.collision import CollisionTask
from ..tasks.frame import PoseTask
from .autograd import autograd_solve
from .compiled import (chain_collision_lm, compiled_lm, first_seeds_stop, supports as compiled_supports,
                       tree_collision_lm)
from .config import SolveConfig
from .finish import exact_result
from .lm import LMOutput, lm_solve
from .pinocchio_lm import PINOCCHIO_MAX_TARGETS, first_seeds_converged, pinocchio_lm
from .problem import Problem

if TYPE_CHECKING:
    from ..robots import Robot
    from ..tasks import FrameTask
    from .result import IKResult

__all__ = ["Engine", "LMOutput", "BATCHED", "AUTOGRAD", "PER_TARGET", "COMPILED", "ExactAnswers", "select_engine",
           "exact_answers", "EXACT_MAX_TARGETS", "FIRST_WAVE", "COMPILED_TREE_MIN_TARGETS"]

FIRST_WAVE = 2
"""Seeds per target the batched LM starts with (the rest join for the targets unsolved after a few
iterations: ``lm_solve(first_wave=)``): one of the first two (the nearest library poses) solves
most targets, and each problem less makes every iteration cheaper (a humanoid's problem-iteration
costs ~10x a single arm's; Panda 1,000 / 10,000 targets: 1.15x / 1.2-1.4x faster than all six at once)."""

COMPILED_TREE_MIN_TARGETS = 100
"""Targets from which ``engine="auto"`` takes the compiled engine for a tree (several frames, a
floating base) on the CPU: benchmarks/bench_compiled.py, 2 cores, Talos (floating, 4 frames) 5.5x /
2.7x / 1.9x the batched LM's targets/s at 100 / 1,000 / 10,000 targets, Baxter's two arms' positions
2.8x / 2.5x / 1.5x, at the same judged success (100%). Fewer targets were faster too (Talos 10, 30:
3.3x, 5.4x), but below this the batched LM stays the rule."""

EXACT_MAX_TARGETS = 8
"""Targets up to which a closed-form robot's solve first tries :func:`exact_answers` (the host
engines' few-target paths, the compiled kernel's and the per-target LM's ``pinocchio_lm._one_by_one``,
are what it stands in for)."""


@runtime_checkable
class Engine(Protocol):
    """One way to iterate a :class:`Problem`'s seeds towards its targets."""

    name: str
    """The ``SolveConfig.engine`` / ``method`` word that asks for it (``"exact"``: the shortcut)."""
    host: bool
    """Iterates in float64 on the CPU on numpy seeds (else torch seeds in the robot's dtype)."""

    def supports(self, problem: Problem, config: SolveConfig) -> bool:
        """Whether it can solve ``problem`` with ``config`` at all (the choice among those that can
        is :func:`select_engine`'s)."""
        ...

    def run(self, problem: Problem, seeds, config: SolveConfig, generator: torch.Generator | None,
            collision: CollisionTask | None = None, verify=None) -> LMOutput:
        """Iterate ``seeds (B, S, dof)`` on ``problem``'s targets; ``collision``: the collision task of
        this pass, stacked under the frame task (the batched engines only), ``verify``: its mesh
        check (:func:`batchik.solver.lm.lm_solve`)."""
        ...


class _Batched:
    name = "batched"
    host = False

    def supports(self, problem: Problem, config: SolveConfig) -> bool:
        return config.method == "lm"

    def run(self, problem, seeds, config, generator, collision=None, verify=None) -> LMOutput:
        robot = problem.robot
        # Every seed from the start where they all count: a cost picks among the converged ones, the
        # collision pass among the clear ones, and stop_when_solved=False asks for all of them.
        every = robot.serial and (problem.collision is not None or collision is not None or bool(config.costs)
                                  or not config.stop_when_solved)
        return lm_solve(robot, problem.task, seeds, config, generator, collision, verify,
                        first_wave=None if every else FIRST_WAVE)


class _Autograd:
    name = "autograd"
    host = False

    def supports(self, problem: Problem, config: SolveConfig) -> bool:
        return config.method == "autograd"

    def run(self, problem, seeds, config, generator, collision=None, verify=None) -> LMOutput:
        return autograd_solve(problem.robot, problem.task, seeds, config, generator, collision)


class _PerTarget:
    name = "pinocchio"
    host = True

    def supports(self, problem: Problem, config: SolveConfig) -> bool:
        return (config.method == "lm" and not config.costs and problem.collision is None
                and problem.robot.serial)

    def run(self, problem, seeds, config, generator, collision=None, verify=None) -> LMOutput:
        return pinocchio_lm(problem.robot, problem.host_task, seeds, config, generator)

    @staticmethod
    def stops_at_first_seeds(robot, task64, q: np.ndarray, cfg: SolveConfig) -> bool:
        """Whether :meth:`run` stops on every target's first seed ``q (B, dof)`` at its first
        evaluation (:class:`ExactAnswers`' test): the per-target LM's own, on Pinocchio's kinematics."""
        return first_seeds_converged(robot, task64, robot.wrap_host(q), cfg)


class _Compiled:
    name = "compiled"
    host = True

    def supports(self, problem: Problem, config: SolveConfig) -> bool:
        # Collisions: the answers judged on the meshes, the colliding ones solved again (a tree's first
        # from fresh seeds), then with the collision task stacked (``run``'s ``collision``).
        return (config.method == "lm" and not config.costs
                and problem.robot.device.type == "cpu" and compiled_supports(problem.robot, problem.task64))

    def run(self, problem, seeds, config, generator, collision=None, verify=None) -> LMOutput:
        if isinstance(seeds, torch.Tensor):  # a tree's seeds come in the robot's dtype (the torch engines' pass)
            seeds = seeds.detach().double().cpu().numpy()
        robot = problem.robot
        if collision is not None:  # the collision pass: every seed with the rows stacked (the meshes decide)
            if robot.serial:  # (the chain's pipeline has no rounds of fresh seeds of its own: the engine's)
                return chain_collision_lm(robot, problem.host_task, collision, seeds, config, generator, verify)
            return tree_collision_lm(robot, problem.host_task, collision, seeds, config)
        # (A chain's first pass with collisions stops at a target's first answer too: its colliding
        # ones cost less in the collision pass's rounds than every seed of every target iterated here.)
        return compiled_lm(robot, problem.host_task, seeds, config, generator)

    @staticmethod
    def stops_at_first_seeds(robot, task64, q: np.ndarray, cfg: SolveConfig) -> bool:
        """:meth:`_PerTarget.stops_at_first_seeds` for the kernel: its own test, on its float64 chain."""
        return first_seeds_stop(robot, task64, q, cfg)


BATCHED: Engine = _Batched()
AUTOGRAD: Engine = _Autograd()
PER_TARGET: Engine = _PerTarget()
COMPILED: Engine = _Compiled()


@dataclass(frozen=True)
class ExactAnswers:
    """A closed-form robot's few targets answered by their first seeds, the closed form's first
    branch inside the limits, when every one of them is exact and Pinocchio accepts it
    (:meth:`answers`); otherwise ``fallback``, the host engine, runs as usual (:meth:`run`).
    :meth:`supports` is the shortcut's own condition: :func:`select_engine` puts it only ahead of a
    fallback that supports the problem."""

    fallback: Engine
    name: str = "exact"
    host: bool = True

    def supports(self, problem: Problem, config: SolveConfig) -> bool:
        task = problem.task64
        return (problem.initial_q is None and problem.robot.closed_form is not None
                and problem.n_targets <= EXACT_MAX_TARGETS and config.stop_when_solved
                and not config.judge_all_seeds and isinstance(task, PoseTask) and task.rot_weight > 0)

    def answers(self, problem: Problem, seeds64: np.ndarray, config: SolveConfig, t_start: float) -> IKResult | None:
        """The finished result where every target's first seed is exact, else None."""
        return exact_answers(problem.robot, problem.task64, seeds64, config, t_start,
                             self.fallback.stops_at_first_seeds)

    def run(self, problem, seeds, config, generator, collision=None, verify=None) -> LMOutput:
        return self.fallback.run(problem, seeds, config, generator, collision, verify)


_EXACT = {PER_TARGET.name: ExactAnswers(PER_TARGET), COMPILED.name: ExactAnswers(COMPILED)}


def select_engine(problem: Problem, config: SolveConfig) -> Engine:
    """The engine of ``config.engine`` / ``config.method`` for ``problem`` (see ``SolveConfig.engine``).

    ``method="autograd"``: :data:`AUTOGRAD`. Costs: :data:`BATCHED`. A serial chain's collision
    tasks: :data:`COMPILED` for ``"auto"`` and ``"compiled"`` where it supports the problem (its
    collision pass in rounds of fresh seeds, ``batchik.solver.compiled.chain_collision_lm``; Panda in
    a cell, 10,000 targets, benchmarks/bench_collision.py: 100% success, none colliding, 3.6-6x the
    batched LM's targets/s in the same runs, under load), else :data:`BATCHED`. Several frames or a
    floating base: :data:`COMPILED` for ``"compiled"``, or ``"auto"`` from
    ``COMPILED_TREE_MIN_TARGETS`` targets, where it supports the problem (on the CPU, every frame a
    full pose or a position), else :data:`BATCHED`. With a collision task ``"auto"`` takes it at any
    number of targets: its first passes iterate the frame task alone (the pipeline
    judges the answers on the meshes and solves the colliding ones again from fresh seeds), its last
    the collision task stacked (``batchik.solver.compiled.tree_collision_lm``); Talos (floating, 4
    frames) with self-collision, a floor and a table, 100 targets: 0.6 s against the batched LM's
    7 s (benchmarks/bench_wholebody_collision.py, under load). A serial chain: ``"compiled"`` or
    ``"auto"``, at any number of targets: :data:`COMPILED` where it supports the problem (on the CPU,
    a full pose or a position: 1,000 targets of Kinova, TIAGo, xArm7, Z1 4-7x faster than the batched
    LM at the same judged success; 1 to 256 targets of Kinova and xArm7 1.7-8x faster than the
    per-target Pinocchio LM, benchmarks/bench_compiled.py; a closed form's exact seeds too, on which it
    stops at their first evaluation as the per-target LM does: Panda and UR5, 9 to 10,000 targets,
    1.2-1.5x the per-target LM's targets/s at the same judged success, under load), else the engine
    ``"auto"`` would take. ``"pinocchio"``, or ``"auto"`` up to ``PINOCCHIO_MAX_TARGETS`` targets the
    compiled engine does not take, or with a closed form's seeds (``seeding="library"``: its exact
    branches are the seeds, most targets need no iteration): :data:`PER_TARGET`. Else
    :data:`BATCHED`. A per-target engine on a closed-form robot's few full-pose targets comes as
    :class:`ExactAnswers` ahead of it."""
    if config.method != "lm":
        return AUTOGRAD
    if config.engine == "batched":
        return BATCHED
    if not problem.robot.serial:  # a tree: the compiled kernel where it is faster, else the batched LM
        many = config.engine == "auto" and (problem.n_targets >= COMPILED_TREE_MIN_TARGETS
                                            or problem.collision is not None)
        if (config.engine == "compiled" or many) and COMPILED.supports(problem, config):
            return COMPILED
        return BATCHED
    if problem.collision is not None:  # a chain's collisions: no per-target engine, no exact shortcut
        if config.engine in ("auto", "compiled") and COMPILED.supports(problem, config):
            return COMPILED
        return BATCHED
    if not PER_TARGET.supports(problem, config):
        return BATCHED
    closed = config.seeding == "library" and problem.robot.closed_form is not None
    n = problem.n_targets
    # (A rule of the call alone: which engine ran earlier in the process must not change an answer.)
    if config.engine in ("compiled", "auto") and COMPILED.supports(problem, config):
        engine = COMPILED
    elif config.engine == "pinocchio" or n <= PINOCCHIO_MAX_TARGETS or closed:
        engine = PER_TARGET
    else:
        return BATCHED
    exact = _EXACT[engine.name]
    return exact if exact.supports(problem, config) else engine


def exact_answers(robot: Robot, task64: FrameTask, seeds64: np.ndarray | Callable[[], np.ndarray], cfg: SolveConfig,
                  t_start: float, stops: Callable[..., bool] | None = None,
                  first64: np.ndarray | None = None) -> IKResult | None:
    """A host engine's result, without its machinery, where every target's first seed
    ``seeds64[:, 0]`` (the closed form's first branch inside the limits) is exact and Pinocchio
    accepts it; None otherwise (the engine then runs as usual). The same result: the engine would stop
    on those seeds at its first evaluation (``stops(robot, task64, seeds64[:, 0], cfg)``, the engine's
    own test, :meth:`_PerTarget.stops_at_first_seeds` by default), keep every other slot's seed, and
    ``finish`` would pick slot 0 and judge it as :func:`batchik.solver.finish.exact_result` does; a
    one-target solve costs a third of the engine's path (its bookkeeping is most of a call where
    nothing iterates). ``seeds64`` may be the function that gives them (``IKResult.all_q``'s, called
    where it is read: a closed form's stand-ins drawn only then), with ``first64`` their first slot."""
    first64 = seeds64[:, 0] if first64 is None else first64
    if not (stops or _PerTarget.stops_at_first_seeds)(robot, task64, first64, cfg):
        return None
    return exact_result(robot, task64, seeds64, robot.wrap_host(first64), cfg, t_start)
