"""The finish on worker processes (``SolveConfig.finish_workers``, ``batchik.solver.finish_pool``):
the same answer bit for bit as the one-process finish, workers that die, bad values.

Small batches with ``finish_workers=2`` set explicitly (the automatic choice keeps small finishes in
the caller); one pool per robot, shared by this module's tests (a worker's start is the slow part)."""

from __future__ import annotations

import multiprocessing
import os
import signal
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import batchik
from batchik.collision import World
from batchik.errors import BatchikWarning, InputError, InputTypeError
from batchik.solver.config import SolveConfig
from batchik.solver.finish import polish_and_judge
from batchik.solver.finish_pool import FINISH_MIN_ROWS, FinishWorkerError, finish_workers, slice_bounds

from .conftest import robot


def _same(a, b) -> None:
    """Two results equal bit for bit: q, success and the errors (and the collision verdict)."""
    assert torch.equal(a.q, b.q)
    for name in ("success", "pos_err", "rot_err", "within_limits", "collision_free", "min_distance", "seed_index"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert torch.equal(x, y), name


def _verdicts_same(a, b) -> None:
    for name in ("pos_err", "rot_err", "within_limits", "success", "collision_free", "min_distance", "jacobian"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), name


def _targets(r, n: int, seed: int):
    return r.fk(r.sample(n, generator=seed))


@pytest.fixture(scope="module")
def talos():
    r = batchik.load_robot("talos")
    yield r
    r.solver_robot.oracle.close_finish_pool()


@pytest.fixture(scope="module", autouse=True)
def _close_pools():
    yield
    for name in ("panda", "kinova"):
        robot(name, torch.float32).oracle.close_finish_pool()


@pytest.mark.parametrize("name", ["panda", "kinova"])
def test_solve_two_workers_same_answer(name):
    """Panda (the closed form's exact seeds) and Kinova (the compiled engine): finish_workers=2 gives
    the one-process answer bit for bit, the float64 judge's verdict included."""
    r = robot(name, torch.float32)
    T = _targets(r, 9, 3)
    one = batchik.solve(r, T, generator=0, finish_workers=1)
    runs = r.oracle.finish_pool().runs
    two = batchik.solve(r, T, generator=0, finish_workers=2)
    _same(one, two)
    assert r.oracle.finish_pool().size == 1 and r.oracle.finish_pool().runs > runs  # (a worker did finish)
    assert one.success.all()


def test_polish_slices_same_as_one_process():
    """The float64 polish itself (candidates a few mrad off, refined by Pinocchio LM), judged with its
    Jacobians: the same q and verdict from 2 processes as from 1 (rows split 4 + 3)."""
    r = robot("panda", torch.float32)
    q_true = r.sample(7, generator=11).double()
    T = r.fk(q_true).double()
    q0 = q_true + 3e-3 * torch.randn(q_true.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    q1, v1 = polish_and_judge(r, q0, T, SolveConfig(finish_workers=1), jacobian=True)
    runs = r.oracle.finish_pool().runs
    q2, v2 = polish_and_judge(r, q0, T, SolveConfig(finish_workers=2), jacobian=True)
    assert r.oracle.finish_pool().runs == runs + 1
    assert torch.equal(q1, q2) and q1.dtype == torch.float32
    _verdicts_same(v1, v2)
    assert v1.success.all()  # (the polish did reach them: a real refine, not a no-op)
    ref = r.oracle.judge(q0.numpy(), T.numpy(), 1e-5, 1e-4)
    assert not ref.success.any()


def test_floating_tree_two_workers_same_answer(talos):
    """Talos, floating base and four frames: the solver robot's finish (a FramesTask, (B, F) errors)
    on 2 processes as on 1."""
    r = talos
    q = r.sample(4, generator=5)
    base = torch.tensor([[0.1, -0.2, 0.9, 0.0, 0.0, 0.0, 1.0]]).repeat(4, 1).to(r.dtype)
    T = r.fk(q, base)
    one = batchik.solve(r, T, generator=0, finish_workers=1)
    two = batchik.solve(r, T, generator=0, finish_workers=2)
    _same(one, two)
    assert r.solver_robot.oracle.finish_pool().runs >= 1
    assert torch.equal(one.base_pose, two.base_pose)
    assert one.pos_err.shape == (4, 4)


def test_collision_world_per_row_same_answer():
    """Self-collision and a world of one sphere per row, with coal's distances: the collision verdict
    and distances from 2 processes as from 1, and the world sent to the worker once (the second
    solve reuses it)."""
    r = robot("panda", torch.float32)
    n = 8
    q_true = r.sample(n, generator=21)
    T = r.fk(q_true)
    gen = np.random.default_rng(0)
    centers = gen.uniform([-0.6, -0.6, 0.0], [0.6, 0.6, 0.9], size=(n, 1, 3))
    world = World(sphere_centers=centers, sphere_radii=np.full((n, 1), 0.12))
    kw = dict(self_collision=True, world=world, min_distance=True, generator=1, margin=0.01)
    one = batchik.solve(r, T, finish_workers=1, **kw)
    runs = r.oracle.finish_pool().runs
    two = batchik.solve(r, T, finish_workers=2, **kw)
    _same(one, two)
    assert r.oracle.finish_pool().runs > runs
    assert one.collision_free is not None and torch.isfinite(one.min_distance).all()
    pool = r.oracle.finish_pool()
    kept = dict(pool._kept)
    _same(one, batchik.solve(r, T, finish_workers=2, **kw))
    assert set(pool._kept) == set(kept)  # (the same model and world: nothing sent again)


def test_killed_worker_is_replaced():
    """A worker killed between solves (SIGKILL) is replaced at the next finish, which loses nothing."""
    r = robot("panda", torch.float32)
    T = _targets(r, 6, 8)
    one = batchik.solve(r, T, generator=0, finish_workers=1)
    pool = r.oracle.finish_pool()
    pool.ensure(1)
    pid = pool.pids()[0]
    os.kill(pid, signal.SIGKILL)
    with warnings.catch_warnings():  # (seen dead before its slice is sent, or while it is: either way replaced)
        warnings.simplefilter("ignore", BatchikWarning)
        _same(one, batchik.solve(r, T, generator=0, finish_workers=2))
    assert pool.pids()[0] != pid


def die_once(robot_, marker: str, value):
    """A job that kills its worker the first time (while ``marker`` exists), then answers (the
    caller's own job, the first, never dies)."""
    if multiprocessing.parent_process() is not None and Path(marker).exists():
        Path(marker).unlink()
        os._exit(7)
    return value * 2


def die_always(robot_, value):
    if multiprocessing.parent_process() is not None:
        os._exit(9)
    return value


def fail(robot_, value):
    if value:
        raise InputError(f"value: bad {value}", argument="value")
    return value


def test_worker_dying_mid_job_is_retried_then_refused(tmp_path):
    """A worker that dies on its slice: the slice goes to a fresh worker (a warning says so) and the
    answer is whole; one that dies again raises FinishWorkerError; an error in the job comes back."""
    r = robot("panda", torch.float32)
    pool = r.oracle.finish_pool()
    marker = tmp_path / "die"
    marker.write_text("")
    with pytest.warns(BatchikWarning, match="died"):
        assert pool.run(r, die_once, [(str(marker), 1), (str(marker), 2)]) == [2, 4]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BatchikWarning)
        with pytest.raises(FinishWorkerError, match="died twice"):
            pool.run(r, die_always, [(1,), (2,)])
    with pytest.raises(InputError, match="bad 2"):  # (the worker's)
        pool.run(r, fail, [(0,), (2,)])
    with pytest.raises(InputError, match="bad 1"):  # (the caller's: the worker's answer read all the same)
        pool.run(r, fail, [(1,), (0,)])
    assert pool.run(r, die_once, [(str(marker), 3), (str(marker), 5)]) == [6, 10]  # (the pool works on)


@pytest.mark.parametrize("bad, err", [(0, InputError), (-2, InputError), (1.5, InputTypeError),
                                      ("2", InputTypeError), (True, InputTypeError)])
def test_bad_finish_workers_refused(bad, err):
    with pytest.raises(err, match="finish_workers") as info:
        SolveConfig(finish_workers=bad)
    assert info.value.argument == "finish_workers"
    with pytest.raises(err, match="finish_workers"):
        batchik.solve(robot("panda", torch.float32), _targets(robot("panda"), 1, 0).float(), finish_workers=bad)


def test_finish_workers_choice():
    """Explicit values are taken (at most the rows; capped at the cores with a warning); the
    automatic choice finishes small batches in the caller."""
    assert finish_workers(2, 10) == 2 and finish_workers(3, 2) == 2 and finish_workers(1, 10**6) == 1
    assert finish_workers(None, FINISH_MIN_ROWS - 1) == 1
    cores = len(os.sched_getaffinity(0))
    with pytest.warns(BatchikWarning, match="finish_workers: 1000 asked for.*the finish uses"):
        assert finish_workers(1000, 10**6) == min(cores, 1000)
    assert slice_bounds(7, 3) == [(0, 3), (3, 5), (5, 7)]
    assert slice_bounds(2, 2) == [(0, 1), (1, 2)]


def test_automatic_small_finish_starts_no_worker():
    r = batchik.load_robot("ur5")
    batchik.solve(r, _targets(r, 3, 1), generator=0, finish_workers=None)
    assert "_finish_pool" not in r.oracle.__dict__


def test_automatic_choice_starts_workers_without_waiting(monkeypatch):
    """Above the threshold (lowered here) with free cores, the automatic choice finishes in the caller
    while its workers start in the background, and on them once they are up: the same answer."""
    import batchik.solver.finish as finish_module
    import batchik.solver.finish_pool as pool_module

    monkeypatch.setattr(finish_module, "FINISH_MIN_ROWS", 4)
    monkeypatch.setattr(pool_module, "FINISH_MIN_ROWS", 4)
    monkeypatch.setattr(pool_module, "free_cores", lambda: 2)
    r = batchik.load_robot("ur5", dtype=torch.float64)
    T = _targets(r, 6, 2)
    one = batchik.solve(r, T, generator=0, finish_workers=1)
    pool = r.oracle.finish_pool()
    assert pool.size == 0
    _same(one, batchik.solve(r, T, generator=0, finish_workers=None))  # (in the caller: the start is in the background)
    assert pool.runs == 0
    pool._starting.join(60)
    assert pool.size == 1
    _same(one, batchik.solve(r, T, generator=0, finish_workers=None))
    assert pool.runs >= 1  # (this time on the worker)
    r.oracle.close_finish_pool()
