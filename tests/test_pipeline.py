"""The solver's stages (``batchik.solver.pipeline``): the engines behind one protocol
(``batchik.solver.engines``), the one rule that picks among them, and the adapters' outputs equal to
direct calls of the engines' functions bit for bit; finish the only place that builds an IKResult."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import numpy as np
import pytest
import torch

import batchik
from batchik.checks import check_poses
from batchik.solver import SolveConfig, engines
from batchik.solver.autograd import autograd_solve
from batchik.solver.compiled import compiled_lm
from batchik.solver.compiled import supports as compiled_supports
from batchik.solver.engines import AUTOGRAD, BATCHED, COMPILED, PER_TARGET, Engine, ExactAnswers, select_engine
from batchik.solver.finish import finish
from batchik.solver.lm import LMOutput, lm_solve
from batchik.solver.pinocchio_lm import PINOCCHIO_MAX_TARGETS, pinocchio_lm
from batchik.solver.problem import Problem, frame_problem, frames_problem
from batchik.solver.seeding import make_seeds, solver_generator
from batchik.tasks import frame_task

from .conftest import robot

ADAPTERS = [BATCHED, AUTOGRAD, PER_TARGET, COMPILED, ExactAnswers(PER_TARGET), ExactAnswers(COMPILED)]


@pytest.mark.parametrize("engine", ADAPTERS, ids=lambda e: e.name + ("" if not isinstance(e, ExactAnswers)
                                                                       else "-" + e.fallback.name))
def test_each_adapter_satisfies_the_protocol(engine):
    assert isinstance(engine, Engine)
    assert isinstance(engine.name, str) and isinstance(engine.host, bool)
    for method in ("supports", "run"):
        want = list(inspect.signature(getattr(Engine, method)).parameters)[1:]  # (less self)
        assert list(inspect.signature(getattr(engine, method)).parameters) == want, method


def _problem(r, n: int, collision=None, **kind) -> Problem:
    """A problem of ``n`` targets (the rule looks at their number and kind, not their poses)."""
    return Problem(r, frame_task(torch.eye(4, dtype=torch.float64).expand(n, 4, 4), **kind), collision=collision)


def _rule_before(r, cfg: SolveConfig, task64, n: int, collision, user_seeds: bool) -> str:
    """``engine="auto"``'s choice written out again here, as ``solve`` made it before the engines had
    a module of their own (its ``_compiled_engine``, ``_per_target_engine``, ``_iterate`` and
    ``_EXACT_MAX_TARGETS`` test), but for three changes since: a chain without closed-form seeds takes
    the compiled engine at any number of targets (it took the per-target LM up to
    ``PINOCCHIO_MAX_TARGETS``), a chain's collisions take it where it supports the frame task (they
    took the batched LM), and so does a closed form's (it took the per-target LM). The name of the engine, ``exact-`` ahead of it for the exact answers."""
    if not r.serial:
        return "batched" if cfg.method == "lm" else "autograd"
    if collision is not None:
        takes = (cfg.method == "lm" and not cfg.costs and r.device.type == "cpu" and cfg.engine in ("compiled", "auto")
                 and compiled_supports(r, task64))
        return "compiled" if takes else "batched" if cfg.method == "lm" else "autograd"
    closed = cfg.seeding == "library" and r.closed_form is not None
    compiled = (cfg.method == "lm" and not cfg.costs and collision is None and r.device.type == "cpu"
                and cfg.engine in ("compiled", "auto") and compiled_supports(r, task64))
    per_target = compiled or (cfg.method == "lm" and not cfg.costs and collision is None and cfg.engine != "batched"
                              and (cfg.engine == "pinocchio" or n <= PINOCCHIO_MAX_TARGETS or closed))
    if not per_target:
        return "batched" if cfg.method == "lm" else "autograd"
    name = "compiled" if compiled else "pinocchio"
    exact = (not user_seeds and r.closed_form is not None and n <= 8 and cfg.stop_when_solved
             and not cfg.judge_all_seeds and type(task64).__name__ == "PoseTask" and task64.rot_weight > 0)
    return "exact-" + name if exact else name


def _chosen(engine) -> str:
    return "exact-" + engine.fallback.name if isinstance(engine, ExactAnswers) else engine.name


CONFIGS = [SolveConfig(), SolveConfig(engine="batched"), SolveConfig(engine="pinocchio"), SolveConfig(engine="compiled"),
           SolveConfig(seeding="uniform"), SolveConfig(method="autograd"), SolveConfig(stop_when_solved=False),
           SolveConfig(judge_all_seeds=True), SolveConfig(costs=(batchik.LimitMarginCost(1e-2),))]


@pytest.mark.parametrize("name", ["panda", "ur5", "kinova", "xarm7"])
def test_select_engine_is_the_rule_auto_followed(name):
    r = robot(name, torch.float32)
    for n in (1, 8, 9, PINOCCHIO_MAX_TARGETS, PINOCCHIO_MAX_TARGETS + 1, 1000):
        for kind in ({}, {"free_axis": "z"}, {"rot_weight": 0.0}):
            for collision in (None, object()):  # (the rule only asks whether there is one)
                problem = _problem(r, n, collision, **kind)
                for cfg in CONFIGS:
                    got = _chosen(select_engine(problem, cfg))
                    assert got == _rule_before(r, cfg, problem.task64, n, collision, False), (n, kind, cfg)
    # the user's seeds: no exact answers (the seeds are theirs), the engine behind them as before
    with_seeds = Problem(r, _problem(r, 1).task64, initial_q=r.neutral()[None])
    assert _chosen(select_engine(with_seeds, SolveConfig())) == _rule_before(r, SolveConfig(), with_seeds.task64, 1,
                                                                              None, True)


def test_select_engine_for_the_usual_robots_and_sizes():
    auto = SolveConfig()
    one = select_engine(_problem(robot("panda", torch.float32), 1), auto)
    assert isinstance(one, ExactAnswers) and one.fallback is COMPILED  # the closed form first
    assert select_engine(_problem(robot("ur5", torch.float32), 3), auto).name == "exact"
    # 1,000 UR5 targets: the compiled kernel from the closed form's branches (exact answers are for <= 8)
    assert select_engine(_problem(robot("ur5", torch.float32), 1000), auto) is COMPILED
    assert select_engine(_problem(robot("kinova", torch.float32), 1000), auto) is COMPILED  # on the CPU
    assert select_engine(_problem(robot("kinova", torch.float32), 10), auto) is COMPILED  # few targets too
    # a kind the compiled engine does not take: the per-target LM for few targets, the batched one past them
    assert select_engine(_problem(robot("kinova", torch.float32), 10, free_axis="z"), auto) is PER_TARGET
    assert select_engine(_problem(robot("kinova", torch.float32), 1000, free_axis="z"), auto) is BATCHED
    talos = robot("talos", torch.float32)
    T = talos.fk(talos.sample(2, generator=0))
    problem = frames_problem(talos, T, auto, None, False, None, None, None, None, None, False, None, 0.0, None, False,
                             stacklevel=2)
    assert problem.robot is talos.solver_robot and select_engine(problem, auto) is BATCHED
    assert select_engine(problem, SolveConfig(method="autograd")) is AUTOGRAD


def _assert_same(a: LMOutput, b: LMOutput):
    for f in ("q", "pos_err", "rot_err", "converged", "iterations", "from_seed", "depth"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y), f
    assert a.polished == b.polished


def _seeded(name, n, host, dtype=torch.float32, **kind):
    r = robot(name, dtype)
    T = robot(name).fk(robot(name).sample(n, generator=7))
    problem = frame_problem(r, T, SolveConfig(), None, False, kind.get("free_axis"), None, None, False, None, 0.0,
                            None, False, stacklevel=2)
    gen = solver_generator(3, r.device)
    poses = problem.poses64 if host else problem.poses64.to(r.dtype)
    seeds = make_seeds(r, poses, 4, None, "library", gen, 256, fixed_library=host,
                       dtype=torch.float64 if host else None)
    return r, problem, seeds


@pytest.mark.parametrize("engine, direct, name", [
    (BATCHED, lambda r, p, s, c, g: lm_solve(r, p.task, s, c, g, None, None, first_wave=2), "panda"),
    (AUTOGRAD, lambda r, p, s, c, g: autograd_solve(r, p.task, s, c, g), "panda"),
    (PER_TARGET, lambda r, p, s, c, g: pinocchio_lm(r, p.task64.to(torch.float64, "cpu"), s, c, g), "kinova"),
    (COMPILED, lambda r, p, s, c, g: compiled_lm(r, p.task64.to(torch.float64, "cpu"), s, c, g), "kinova"),
], ids=["batched", "autograd", "pinocchio", "compiled"])
def test_adapters_give_the_engines_own_outputs_bit_for_bit(engine, direct, name):
    r, problem, seeds = _seeded(name, 12, engine.host, free_axis="z" if engine is PER_TARGET else None)
    cfg = SolveConfig(method="autograd", autograd_steps=40) if engine is AUTOGRAD else SolveConfig()
    if engine.host:
        seeds = seeds.double().cpu().numpy()
    assert engine.supports(problem, cfg)
    mine = engine.run(problem, seeds, cfg, torch.Generator().manual_seed(11))
    theirs = direct(r, problem, seeds, cfg, torch.Generator().manual_seed(11))
    _assert_same(mine, theirs)


def test_a_solve_is_its_stages_called_by_hand():
    """``solve(engine="batched")`` equals the problem, the seeds, ``lm_solve`` (with its first wave) and
    ``finish`` called one after the other with the same generator, every field of the result."""
    r = robot("panda", torch.float32)
    T = r.fk(r.sample(16, generator=2))
    cfg = SolveConfig(engine="batched")
    res = batchik.solve(r, T, cfg, generator=5)
    gen = solver_generator(5, r.device)
    poses64 = check_poses("targets", T)
    task64 = frame_task(poses64)
    seeds = make_seeds(r, poses64.to(r.dtype), cfg.seeds_per_target, None, cfg.seeding, gen, cfg.library_size)
    lm = lm_solve(r, task64.to(r.dtype), seeds, cfg, gen, first_wave=engines.FIRST_WAVE)
    ref = finish(r, task64, lm, cfg, 0.0, 0.0)
    for f in ("q", "success", "pos_err", "rot_err", "within_limits", "iterations", "seed_index", "all_q",
              "all_converged", "near_singular"):
        assert torch.equal(getattr(res, f), getattr(ref, f)), f
    assert res.task == ref.task and res.rot_tol == ref.rot_tol


def test_exact_answers_adapter_runs_its_fallback():
    r, problem, seeds = _seeded("ur5", 3, True)
    seeds = seeds.double().cpu().numpy()
    exact = select_engine(problem, SolveConfig())
    assert isinstance(exact, ExactAnswers)
    res = exact.answers(problem, seeds, SolveConfig(), 0.0)
    assert res is not None and bool(res.success.all()) and int(res.iterations.sum()) == 0
    _assert_same(exact.run(problem, seeds, SolveConfig(), torch.Generator().manual_seed(1)),
                 compiled_lm(r, problem.host_task, seeds, SolveConfig(), torch.Generator().manual_seed(1)))


def test_only_finish_builds_an_ikresult():
    src = Path(batchik.__file__).parent
    found = []
    for p in sorted(src.rglob("*.py")):
        text = p.read_text()
        if "IKResult(" not in text and "IKResult._of(" not in text:  # (parsing every module costs seconds)
            continue
        for node in ast.walk(ast.parse(text)):
            func = node.func if isinstance(node, ast.Call) else None
            if getattr(func, "id", None) == "IKResult" or (
                    isinstance(func, ast.Attribute) and getattr(func.value, "id", None) == "IKResult"):
                found.append(str(p.relative_to(src)))
    assert found and set(found) == {"solver/finish.py"}, found


def test_the_finishs_constructor_is_the_dataclasss():
    """``IKResult._of`` (the finish's constructor) gives what ``IKResult(...)`` gives, field by field, its
    defaults fresh per result (a mutable default is never shared), a deferred field computed where
    read; a required field missing is refused."""
    from dataclasses import fields

    from batchik.solver.result import IKResult, Later

    t = torch.arange(3.0)
    given = dict(q=t, success=t > 0, pos_err=t, rot_err=t, within_limits=t > -1, iterations=t.long(),
                 seed_index=t.long(), all_converged=t > 0, all_success=None, pos_tol=1e-5, rot_tol=1e-4,
                 config=SolveConfig(), frames=("a",))
    a = IKResult._of(all_q=Later(lambda: t[:, None]), **given)
    b = IKResult(all_q=t[:, None], **given)
    for f in fields(IKResult):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert type(x) is type(y) and (torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y), f.name
    a.timings["total"] = 1.0
    assert IKResult._of(all_q=t, **given).timings == {} and a.task is not IKResult._of(all_q=t, **given).task
    with pytest.raises(TypeError, match="all_q"):
        IKResult._of(**given)


def test_the_float64_engines_get_float64_seeds_on_the_host():
    r, problem, seeds = _seeded("kinova", 4, True)
    assert seeds.dtype == torch.float64 and PER_TARGET.host and COMPILED.host and not BATCHED.host
    out = PER_TARGET.run(problem, seeds.numpy(), SolveConfig(), torch.Generator().manual_seed(0))
    assert out.q.dtype == torch.float64 and out.polished
    np.testing.assert_array_equal(out.q.shape, (4, 4, r.dof))


@pytest.mark.parametrize("name", ["panda", "baxter"])
def test_the_problem_stage_checks_differentiable_once_for_both_paths(name):
    """One check for the single-frame and the tree path, ``batchik.checks.check_bool``'s (each path had
    a hand-written ``isinstance`` of its own), the same words as every other flag's."""
    r = robot(name)
    T = r.fk(r.sample(1, generator=0))
    with pytest.raises(batchik.InputTypeError, match="^differentiable: expected True or False, got 1") as info:
        batchik.solve(r, T, differentiable=1)
    assert info.value.argument == "differentiable"
    with pytest.raises(batchik.InputTypeError, match="^targets: differentiable=True needs a torch.Tensor") as info:
        batchik.solve(r, T.numpy(), differentiable=True)
    assert info.value.argument == "targets"
