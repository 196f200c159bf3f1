"""One target per call: the pipeline's stages for a single pose on a serial chain, called directly.

A one-target solve spends most of its time around the work, not in it (Kinova: the compiled kernel
~11 us of a ~350 us call through the general path; roboticstoolbox's C++ ``ik_LM`` ~140 us). For the
common call -- one pose of a serial chain, the compiled engine, library seeds, no other task nor
keyword -- :func:`solve_one_target` runs the stages :func:`batchik.solve` runs without what the
general call needs around them: the :class:`~batchik.solver.problem.Problem`, the engine's
selection, ``make_seeds``' other cases, the threads' setting (one target runs on the calling thread).
The stages: the pose's check, its frame task, the solve's generator, then

- without a closed form, the library seeds and the compiled LM in one compiled call, and the finish;
- with one (the UR and Panda families), the closed form's branches as the seeds
  (:func:`~batchik.solver.seeding.closed_form_slots`' own two steps, the stand-ins of missing
  branches and an int seed's generator made only where something draws), the exact answer where
  the first valid branch is one (:func:`~batchik.solver.engines.exact_answers`, on the compiled
  engine's own test), else the compiled LM and the finish.

The result is the pipeline's, field for field (``tests/test_one_target.py`` holds it equal on many
targets of several robots, targets Pinocchio refuses and closed forms without a branch included).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..checks import check_poses
from ..robots import Robot
from ..tasks import frame_task
from .compiled import compiled_lm, first_seeds_stop, library_chain_lm
from .config import SolveConfig, warn_if_beyond_dtype
from .engines import exact_answers
from .finish import finish
from .result import IKResult, once
from .seeding import (CLOSED_FORM_SLOTS, closed_form_branches_inside, closed_form_fill, host_library_draws,
                      solver_generator, solver_generator_when_drawn)

__all__ = ["takes_one_target", "solve_one_target"]

_ONE_POSE = ((4, 4), (7,), (1, 4, 4), (1, 7))


def takes_one_target(robot: Robot, targets, config: SolveConfig) -> bool:
    """Whether :func:`solve_one_target` answers ``solve(robot, targets, config)`` as the pipeline
    would: one pose (``(4, 4)``, ``(7,)``, ``(1, 4, 4)``, ``(1, 7)``; a host array or a CPU tensor
    without a graph) of a serial chain on the CPU, the compiled engine's settings (``method="lm"``,
    engine ``"auto"`` or ``"compiled"``), library seeds (with a closed form, at most 8 a target: its
    branches), a full pose, no costs, no judging of every seed, the automatic threads. The keywords
    of :func:`batchik.solve` beyond ``config`` and ``generator`` are the caller's to check (their
    defaults only)."""
    if type(targets) is np.ndarray:
        if targets.shape not in _ONE_POSE:
            return False
    elif not (isinstance(targets, torch.Tensor) and targets.device.type == "cpu" and not targets.requires_grad
              and tuple(targets.shape) in _ONE_POSE):
        return False
    return (robot.serial and robot.device.type == "cpu" and config.method == "lm"
            and config.engine in ("auto", "compiled") and config.seeding == "library" and not config.costs
            and not config.judge_all_seeds and config.threads is None and config.rot_weight > 0
            and (robot.closed_form is None or config.seeds_per_target <= CLOSED_FORM_SLOTS))


def solve_one_target(robot: Robot, targets, config: SolveConfig, generator, t_start: float) -> IKResult:
    """:func:`batchik.solve`'s result for a call :func:`takes_one_target` takes (``t_start``: when the
    call began), by the pipeline's own stages."""
    warn_if_beyond_dtype(config, robot.dtype, stacklevel=4)  # (this function, solve, the user's frame)
    poses64 = check_poses("targets", targets, single=True, device=robot.device)
    if poses64.ndim == 2:
        poses64 = poses64[None]
    task64 = frame_task(poses64, pos_weight=config.pos_weight, rot_weight=config.rot_weight)
    closed_form, result = robot.closed_form, None
    if closed_form is None:
        gen = solver_generator(generator, robot.device)
        draws = host_library_draws(robot, poses64.numpy(), config.seeds_per_target, config.library_size, gen)
        lm = library_chain_lm(robot, task64, draws, config, gen)
    else:  # (the pipeline's ExactAnswers ahead of the compiled engine; one target is within EXACT_MAX_TARGETS)
        # make_seeds' for a host engine (closed_form_slots), its stand-ins drawn where they are needed,
        # the generator made then: nothing else draws from it, so they are the same draws then.
        gen_when_drawn = solver_generator_when_drawn(generator, robot.device)
        branches, valid = closed_form_branches_inside(robot, closed_form, poses64, torch.float64)
        seeds64 = once(lambda: closed_form_fill(robot, poses64, branches, valid, config.seeds_per_target,
                                                config.library_size, gen_when_drawn(), True)[0])
        if config.stop_when_solved:  # (the first slot: the first valid branch, known before any stand-in)
            j = int(valid[0].argmax())
            first = branches[:, j] if valid[0, j] else seeds64()[:, 0]
            result = exact_answers(robot, task64, seeds64, config, t_start, first_seeds_stop, first64=first)
        if result is None:
            lm = compiled_lm(robot, task64, seeds64(), config, gen_when_drawn())
    if result is None:
        result = finish(robot, task64, lm, config, t_start, time.perf_counter())
    result.timings["total"] = time.perf_counter() - t_start
    return result
