"""The one-target lane (``batchik.solver.one_target``) is the pipeline, not a second solver: every call
it takes gets the result the pipeline's general path gives (every field but the timings, to the
bit, a target Pinocchio refuses included), and every call it must not take goes the general way."""

from __future__ import annotations

import time
from dataclasses import fields

import numpy as np
import pytest
import torch

import batchik
from batchik.solver import pipeline
from batchik.solver.config import SolveConfig
from batchik.solver.one_target import takes_one_target

from .conftest import robot


def _general(r, target, **settings):
    """The pipeline's general single-frame path for ``target`` (below the lane: the stages through
    the Problem, the engine's selection and ``make_seeds``)."""
    config = SolveConfig(**{k: v for k, v in settings.items() if k != "generator"})
    return pipeline._solve(r, target, config, time.perf_counter(), None, settings.get("generator"), False, None, None,
                           None, False, None, 0.0, None, False)


def _assert_same_result(a, b):
    for f in fields(a):
        if f.name == "timings":
            assert set(a.timings) == set(b.timings)
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)  # (deferred fields computed as they are read)
        if isinstance(x, torch.Tensor):
            assert isinstance(y, torch.Tensor) and x.dtype == y.dtype and torch.equal(x, y), f.name
        else:
            assert x == y, f.name


@pytest.fixture
def lane_calls(monkeypatch):
    """The targets of every call the lane answered."""
    calls = []
    run = pipeline.solve_one_target

    def spy(robot, targets, config, generator, t_start):
        calls.append(targets)
        return run(robot, targets, config, generator, t_start)

    monkeypatch.setattr(pipeline, "solve_one_target", spy)
    return calls


@pytest.mark.parametrize("name", ["kinova", "xarm7", "z1", "tiago_arm", "ur5", "panda"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_lane_gives_the_pipelines_result_field_for_field(name, dtype, lane_calls):
    """Reachable targets, targets moved out of reach (Pinocchio refuses the best seed: the finish's
    fallback seeds run; a closed form finds no branch, its stand-ins are iterated), each pose as a
    matrix, a 7-vector, a batch of one and a tensor."""
    r = robot(name, dtype)
    T = robot(name, torch.float64).fk(r.sample(12, generator=5).double())
    T[8:, :3, 3] += 10.0  # out of reach
    failed = 0
    for i in range(len(T)):
        forms = (T[i].numpy(), T[i:i + 1], batchik.lie.matrix_to_pose7(T[i]).numpy(), T[i:i + 1].float())
        target = forms[i % len(forms)]
        one = batchik.solve(r, target, generator=i)
        _assert_same_result(one, _general(r, target, generator=i))
        failed += not bool(one.success[0])
    assert len(lane_calls) == len(T)
    assert failed == 4  # (the fallback seeds judged too)


def test_settings_and_locked_joints_go_through_the_lane(lane_calls):
    r = robot("kinova", torch.float32)
    T = robot("kinova").fk(r.sample(4, generator=8).double())
    for i, settings in enumerate(({"seeds_per_target": 1}, {"seeds_per_target": 9, "max_iters": 20},
                                  {"pos_tol": 1e-4, "rot_weight": 0.5, "engine": "compiled"},
                                  {"refine": False, "fallback_seeds": 0})):
        _assert_same_result(batchik.solve(r, T[i], generator=i, **settings), _general(r, T[i], generator=i, **settings))
    locked = batchik.solve(r, T[0], generator=0, locked={r.joint_names[0]: 0.3})
    assert r.joint_names[0] not in locked.joint_names and locked.locked[r.joint_names[0]] == pytest.approx(0.3)
    assert len(lane_calls) == 5


@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_a_closed_forms_exact_branch_is_the_answer_without_an_iteration(name, lane_calls, monkeypatch):
    """A reachable target's first valid branch (often not the first of the eight: Panda) is taken as
    it is, without the LM; the result is still the pipeline's."""
    from batchik.solver import one_target

    iterated = []
    run = one_target.compiled_lm
    monkeypatch.setattr(one_target, "compiled_lm", lambda *args: iterated.append(1) or run(*args))
    r = robot(name, torch.float32)
    T = robot(name).fk(r.sample(8, generator=5).double())
    for i in range(len(T)):
        one = batchik.solve(r, T[i], generator=i)
        assert bool(one.success[0]) and int(one.iterations[0]) == 0
        _assert_same_result(one, _general(r, T[i], generator=i))
    assert len(lane_calls) == len(T) and iterated == []


@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_a_closed_forms_settings_go_through_the_lane(name, lane_calls):
    """Its branches iterated rather than taken as they are (``stop_when_solved=False``), fewer seeds
    than branches, as many as 8; more than 8 take library lookups too: the general path."""
    r = robot(name, torch.float32)
    T = robot(name).fk(r.sample(5, generator=11).double())
    for i, settings in enumerate(({"stop_when_solved": False}, {"seeds_per_target": 1}, {"seeds_per_target": 8},
                                  {"stop_when_solved": False, "max_iters": 3, "refine": False})):
        one = batchik.solve(r, T[i], generator=i, **settings)
        assert bool(one.success[0])
        _assert_same_result(one, _general(r, T[i], generator=i, **settings))
    assert len(lane_calls) == 4
    _assert_same_result(batchik.solve(r, T[4], generator=4, seeds_per_target=9),
                        _general(r, T[4], generator=4, seeds_per_target=9))
    assert len(lane_calls) == 4


@pytest.mark.parametrize("name", ["kinova", "panda"])
def test_a_generator_or_none_is_drawn_from_as_the_pipeline_draws(name, lane_calls):
    """The solve's generator derived from a ``torch.Generator`` (advanced by one draw) or from torch's
    global one (``None``): the same result, and the caller's generator left in the same state; a
    closed form's generator of an int seed is made only where something draws (an unreachable
    target's stand-ins), the same draws."""
    r = robot(name, torch.float32)
    T = robot(name).fk(r.sample(2, generator=12).double())
    T[1, :3, 3] += 10.0  # out of reach: its seeds are drawn, and iterated
    for i in range(len(T)):
        lane_gen, general_gen = torch.Generator().manual_seed(i), torch.Generator().manual_seed(i)
        _assert_same_result(batchik.solve(r, T[i], generator=lane_gen), _general(r, T[i], generator=general_gen))
        assert torch.equal(lane_gen.get_state(), general_gen.get_state())
        torch.manual_seed(40 + i)
        lane = batchik.solve(r, T[i])
        torch.manual_seed(40 + i)
        _assert_same_result(lane, _general(r, T[i]))
        _assert_same_result(batchik.solve(r, T[i], generator=7), _general(r, T[i], generator=7))
    assert len(lane_calls) == 3 * len(T)
    with pytest.raises((batchik.InputError, batchik.InputTypeError)) as lane:
        batchik.solve(r, T[0], generator="seven")
    with pytest.raises((batchik.InputError, batchik.InputTypeError)) as general:
        _general(r, T[0], generator="seven")
    assert str(lane.value) == str(general.value)


def test_calls_the_lane_does_not_take_go_the_general_way(lane_calls):
    r = robot("kinova", torch.float32)
    T = robot("kinova").fk(r.sample(2, generator=9).double())
    batchik.solve(r, T, generator=0)  # two targets
    batchik.solve(robot("panda", torch.float32), T[0], generator=0, seeds_per_target=12)  # branches and lookups
    for keywords in ({"initial_q": r.sample(1, generator=1)}, {"free_axis": "z"}, {"self_collision": True},
                     {"engine": "batched"}, {"seeding": "uniform"}, {"threads": 1}, {"judge_all_seeds": True},
                     {"rot_weight": 0.0}, {"min_distance": False, "margin": 0}):
        batchik.solve(r, T[:1], generator=0, **keywords)
    grad = T[:1].clone().requires_grad_(True)
    batchik.solve(r, grad, generator=0, differentiable=True)
    assert lane_calls == []
    assert not takes_one_target(r, T[:1].requires_grad_(True), SolveConfig())
    assert not takes_one_target(r, np.zeros((2, 7)), SolveConfig())
    assert takes_one_target(r, T[0].numpy(), SolveConfig()) and takes_one_target(r, T[:1], SolveConfig())


def test_its_refusals_and_warnings_are_the_pipelines(lane_calls):
    """A bad pose is refused with the pipeline's message."""
    r = robot("kinova", torch.float32)
    T = robot("kinova").fk(r.sample(1, generator=3).double())[0].numpy()
    bad = T.copy()
    bad[0, 3] = np.nan
    with pytest.raises(batchik.InputError) as lane:
        batchik.solve(r, bad, generator=0)
    with pytest.raises(batchik.InputError) as general:
        _general(r, bad, generator=0)
    assert str(lane.value) == str(general.value) and lane.value.argument == "targets"
    assert len(lane_calls) == 1


def test_its_precision_warning_points_at_the_caller():
    r = robot("kinova", torch.float32)
    T = robot("kinova").fk(r.sample(1, generator=3).double())[0].numpy()
    assert takes_one_target(r, T, SolveConfig(pos_tol=1e-9, max_iters=3))
    with pytest.warns(batchik.PrecisionWarning) as caught:
        batchik.solve(r, T, pos_tol=1e-9, max_iters=3)
    assert caught[0].filename == __file__
