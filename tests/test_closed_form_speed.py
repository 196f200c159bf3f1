"""The closed-form robots' (Panda, UR5) fast paths: the engine ``engine="auto"`` takes, the closed
form's seeding in slices on threads and its bookkeeping in one compiled pass, the Panda's finer tries
of joint 7. Each against the rule it replaces (written out here in numpy) or Pinocchio's float64 FK.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik.solver import analytic
from batchik.solver.config import SolveConfig
from batchik.solver.engines import COMPILED, ExactAnswers, select_engine
from batchik.solver.problem import Problem
from batchik.solver.seeding import _closed_form_fill, _stand_in_counts, make_seeds
from batchik.tasks import frame_task

from .conftest import robot

# Targets of robot.sample(10_000, generator=1234) (bench_ik.py's) whose Panda branches the 128 tries
# of joint 7 all missed: the per-target LM then spent up to 900 iterations on 5341 and the compiled
# engine left it unsolved.
_PANDA_MISSED = [3153, 3788, 4390, 5241, 5341, 5958]


def _numpy_rule(branches, valid, k, near, n_near, looked, uniform, drawn, fixed_library):
    """make_seeds' closed-form bookkeeping as it was written in numpy (the stand-ins given)."""
    B, _, dof = branches.shape
    order = np.argsort(~valid, axis=1, kind="stable")[:, :k]
    each = np.arange(B)[:, None]
    missing, branches = ~valid[each, order], branches[each, order]
    if near is None:
        near, n_near = np.empty((B, k, dof), dtype=branches.dtype), 0
        lookup = missing.all(1) if fixed_library else missing.any(1)
        rows = np.nonzero(lookup)[0]
        near[rows] = looked[: rows.size]
        rows = np.nonzero(missing.any(1) & ~lookup)[0]
        slots = np.zeros((rows.size, k, dof), dtype=branches.dtype)
        slots[missing[rows]] = uniform  # (a row per missing slot, target by target, slot by slot)
        near[rows] = slots
    else:
        near = near.copy()
    none = np.nonzero(missing.all(1))[0]
    n_lib = (k + 1) // 2
    if none.size and k > n_lib:
        near[none, n_near + n_lib:n_near + k] = drawn[: none.size]
    return np.where(missing[..., None], near[:, n_near:n_near + k], branches)


@pytest.mark.parametrize("fixed_library", [True, False])
@pytest.mark.parametrize("with_near", [False, True])
@pytest.mark.parametrize("k", [1, 2, 5, 6, 8])
def test_the_compiled_bookkeeping_is_the_numpy_rule(fixed_library, with_near, k):
    rng = np.random.default_rng(k + 10 * fixed_library + 100 * with_near)
    B, dof, n_near = 200, 7, 3
    for dtype in (np.float64, np.float32):
        branches = rng.standard_normal((B, 8, dof)).astype(dtype)
        valid = rng.random((B, 8)) < rng.choice([0.0, 0.1, 0.5, 0.95, 1.0], size=(B, 1))
        near = rng.standard_normal((B, n_near + k, dof)).astype(dtype) if with_near else None
        n_look, n_uniform, n_none, rows = _stand_in_counts(valid, k, with_near, fixed_library)
        n_valid = valid.sum(1)
        assert n_none == int((n_valid == 0).sum())
        lookup = n_valid == 0 if fixed_library else n_valid < k
        assert np.array_equal(rows, lookup & (not with_near))
        assert n_look == (0 if with_near else int(lookup.sum()))
        assert n_uniform == (0 if with_near else int(np.where((n_valid < k) & ~lookup, k - n_valid, 0).sum()))
        looked = rng.standard_normal((n_look, k, dof)).astype(dtype)
        uniform = rng.standard_normal((n_uniform, dof)).astype(dtype)
        drawn = rng.standard_normal((n_none, max(k - (k + 1) // 2, 0), dof)).astype(dtype)
        empty = np.empty((0, k, dof), dtype=dtype)
        out = np.empty((B, k, dof), dtype=dtype)
        _closed_form_fill(branches, valid, empty if near is None else near, n_near if with_near else 0, looked,
                          uniform, drawn, fixed_library, (k + 1) // 2, out)
        want = _numpy_rule(branches, valid, k, near, n_near, looked, uniform, drawn, fixed_library)
        assert out.dtype == want.dtype and np.array_equal(out, want)


def test_the_panda_finds_branches_where_the_coarse_tries_miss():
    r = robot("panda", torch.float32)
    q = r.sample(10_000, generator=1234)[_PANDA_MISSED].double()  # (the float32 robot's draw, as bench_ik's)
    T = robot("panda").fk(q).numpy()
    coarse, _ = analytic._panda_grid(r)
    g = r.closed_form
    lo, hi, mid = analytic._limits(r, 7)
    qc, vc = np.empty((len(T), 8, 7)), np.empty((len(T), 8), dtype=bool)
    analytic._panda_first_found(g._lengths, g.sign, np.ascontiguousarray(T), g._base_inv, g._tool_inv,
                                np.empty((len(T), 0)), coarse, coarse[:0], lo, hi, mid, qc, vc, 0, len(T))
    assert not vc.any()  # the 128 tries alone: none of them (why these targets)
    branches, valid = analytic.closed_form_branches(r, r.closed_form, T)
    assert valid.any(1).all()
    oracle = batchik.Oracle(robot("panda"))
    for b in range(len(T)):
        for k in np.nonzero(valid[b])[0]:
            x = branches[b, k]
            assert ((x >= lo) & (x <= hi)).all()
            assert np.abs(oracle.fk(x[None])[0] - T[b]).max() < 1e-9  # Pinocchio's float64 FK: exact


def test_the_closed_forms_in_slices_are_the_one_thread_answer():
    for name in ("panda", "ur5"):
        r = robot(name, torch.float32)
        T = robot(name).fk(robot(name).sample(1100, generator=3))  # > 2 slices of 512 rows
        n = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            q1, v1 = analytic.closed_form_branches(r, r.closed_form, T)
            torch.set_num_threads(2)
            q2, v2 = analytic.closed_form_branches(r, r.closed_form, T)
        finally:
            torch.set_num_threads(n)
        assert np.array_equal(q1, q2) and np.array_equal(v1, v2)


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_auto_takes_the_compiled_engine_for_the_closed_forms(name):
    r = robot(name, torch.float32)
    for n in (1, 8, 9, 300, 10_000):
        problem = Problem(r, frame_task(torch.eye(4, dtype=torch.float64).expand(n, 4, 4)))
        engine = select_engine(problem, SolveConfig())
        if n <= 8:
            assert isinstance(engine, ExactAnswers) and engine.fallback is COMPILED
        else:
            assert engine is COMPILED
    # the per-target LM stays where it is asked for
    problem = Problem(r, frame_task(torch.eye(4, dtype=torch.float64).expand(300, 4, 4)))
    assert select_engine(problem, SolveConfig(engine="pinocchio")).name == "pinocchio"


def test_the_hard_panda_targets_are_solved_from_exact_seeds():
    """The targets the coarse tries missed, among easy ones, by ``engine="auto"``: every one within
    the tolerances by Pinocchio's float64 FK of the returned q, from its exact seed (no iteration)."""
    r = robot("panda", torch.float32)
    q = r.sample(10_000, generator=1234).double()
    rows = _PANDA_MISSED + list(range(20))
    T = robot("panda").fk(q[rows])
    res = batchik.solve(r, T, generator=0)
    oracle = batchik.Oracle(robot("panda"))
    got = oracle.fk(res.q.double().numpy())
    Tn = T.numpy()
    pos = np.linalg.norm(got[:, :3, 3] - Tn[:, :3, 3], axis=1)
    rot = np.array([np.linalg.norm(pin.log3(Tn[b, :3, :3].T @ got[b, :3, :3])) for b in range(len(rows))])
    assert (pos <= 1e-5).all() and (rot <= 1e-4).all()
    assert bool(res.success.all()) and int(res.iterations.max()) == 0


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_the_closed_form_seeds_are_kept_by_the_rule(name):
    """make_seeds on unreachable targets too (no branch at all: library and uniform stand-ins) and with
    the fixed library or not: the seeds' first slots are the valid branches, in their order."""
    r = robot(name, torch.float32)
    T = robot(name).fk(robot(name).sample(40, generator=5))
    T[::4, :3, 3] *= 3.0  # out of reach
    branches, valid = analytic.closed_form_branches(r, r.closed_form, T)
    for fixed in (True, False):
        seeds = make_seeds(r, T, 6, None, "library", torch.Generator().manual_seed(1), 256, fixed_library=fixed,
                           dtype=torch.float64).numpy()
        for b in range(len(T)):
            idx = np.nonzero(valid[b])[0][:6]
            want = r.round_inside(branches[b, idx], torch.float64).numpy()
            assert np.array_equal(seeds[b, : len(idx)], want)
        lo, hi = r.limits64
        assert ((seeds >= lo) & (seeds <= hi)).all()


def test_the_panda_reach_check_holds_for_reachable_targets_and_skips_far_ones():
    """The finer tries run only where the elbow can reach the wrist (a necessary condition): true of
    every reachable target, false of targets moved out of reach, whose seeding then costs what it cost."""
    r = robot("panda", torch.float32)
    g = r.closed_form
    T = robot("panda").fk(r.sample(2000, generator=9).double()).numpy()
    M = analytic._chain_poses(g, T)
    assert all(analytic._panda_elbow_reaches(g._lengths, M[b]) for b in range(len(M)))
    far = T.copy()
    p = far[:, :3, 3]
    far[:, :3, 3] = 2.5 * p / np.linalg.norm(p, axis=1, keepdims=True)  # 2.5 m away: the Panda reaches ~1.2 m
    Mf = analytic._chain_poses(g, far)
    assert not any(analytic._panda_elbow_reaches(g._lengths, Mf[b]) for b in range(len(Mf)))
    q, valid = analytic.closed_form_branches(r, g, far[:50])
    assert not valid.any()


@pytest.mark.parametrize("name", ["panda", "ur5"])
@pytest.mark.parametrize("engine", ["pinocchio", "compiled"])
def test_the_first_seed_test_is_the_engines_own_stop(name, engine):
    """Exact branches, branches a little off (converged, maybe not polished) and far off: the exact
    shortcut's test (``Engine.stops_at_first_seeds``: the per-target LM's on Pinocchio, the kernel's
    on its float64 chain) says True exactly where that engine stops at its first evaluation on slot 0
    (no iteration, slot 0 converged), target by target and for the batch."""
    from batchik.solver.compiled import compiled_lm
    from batchik.solver.engines import PER_TARGET
    from batchik.solver.pinocchio_lm import pinocchio_lm

    stops_at, run = (PER_TARGET, pinocchio_lm) if engine == "pinocchio" else (COMPILED, compiled_lm)
    r = robot(name, torch.float32)
    T = robot(name).fk(r.sample(12, generator=4).double())
    seeds = make_seeds(r, T, 2, None, "library", torch.Generator().manual_seed(0), 256, fixed_library=True,
                       dtype=torch.float64).numpy()
    task64 = frame_task(T)
    lo, hi = r.limits64
    cfg = SolveConfig()
    seen = set()
    for shift in (0.0, 3e-14, 1e-13, 1e-9, 1e-5, 1e-2):  # (near 1e-13: polished or not, target by target)
        s = seeds.copy()
        s[:, 0] = np.clip(s[:, 0] + shift * np.cos(np.arange(r.dof) + 1.0), lo, hi)
        lm = run(r, task64, s, cfg, torch.Generator().manual_seed(0))
        stops = (lm.on_host("iterations") == 0) & lm.on_host("converged")[:, 0]
        for b in range(len(T)):
            one = task64.take(torch.tensor([b]))
            assert stops_at.stops_at_first_seeds(r, one, s[b:b + 1, 0], cfg) == stops[b], (shift, b)
        assert stops_at.stops_at_first_seeds(r, task64, s[:, 0], cfg) == bool(stops.all())
        seen.update(stops.tolist())
    assert seen == {True, False}


@pytest.mark.parametrize("name", ["panda", "ur5"])
@pytest.mark.parametrize("kind", ["pose", "position"])
def test_the_kernels_first_pass_leaves_the_records_the_kernel_leaves(name, kind, monkeypatch):
    """From ``compiled.FIRST_PASS_MIN_TARGETS`` targets a closed-form robot's chain kernel runs only on
    the targets whose first seed it would not stop on at once; the others get their records from
    the lean first pass. Every record (q, errors, flags and iterations of every slot) is the
    kernel's own, bit for bit, on a batch that mixes exact first seeds, seeds a little off (converged,
    polished or not), seeds far off (iterated, restarted) and unreachable targets, with and without
    restarts."""
    from batchik.solver import compiled

    r = robot(name, torch.float32)
    B = 2 * compiled.FIRST_PASS_MIN_TARGETS
    T = robot(name).fk(r.sample(B, generator=5).double())
    T[::7, :3, 3] *= 3.0  # (out of reach: the kernel iterates and restarts, and fails)
    seeds = make_seeds(r, T, 3, None, "library", torch.Generator().manual_seed(0), 256, fixed_library=True,
                       dtype=torch.float64).numpy()
    lo, hi = r.limits64
    shifts = np.array([0.0, 0.0, 0.0, 3e-14, 1e-13, 1e-9, 1e-5, 1e-2])[np.arange(B) % 8]
    seeds[:, 0] = np.clip(seeds[:, 0] + shifts[:, None] * np.cos(np.arange(r.dof) + 1.0), lo, hi)
    task64 = frame_task(T, rot_weight=1.0 if kind == "pose" else 0.0)  # (0: a position task)
    for cfg in (SolveConfig(), SolveConfig(restarts=False)):
        fields = ("q", "pos_err", "rot_err", "converged", "iterations", "from_seed")
        with_pass = compiled.compiled_lm(r, task64, seeds, cfg, torch.Generator().manual_seed(1))
        monkeypatch.setattr(compiled, "FIRST_PASS_MIN_TARGETS", 10 ** 9)
        kernel = compiled.compiled_lm(r, task64, seeds, cfg, torch.Generator().manual_seed(1))
        monkeypatch.undo()
        for f in fields:
            assert np.array_equal(with_pass.on_host(f), kernel.on_host(f), equal_nan=True), (cfg.restarts, f)
        stopped = kernel.on_host("iterations") == 0
        assert 0 < stopped.sum() < B  # (both kinds of target in the batch)
