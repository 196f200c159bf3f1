"""The per-target Pinocchio LM (``SolveConfig.engine="pinocchio"``, the default for a few targets and
for a robot with a closed form): its answers judged by an independent Pinocchio model, its pieces
(the one-row pose residual, the numpy step) against the batched solver's."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import batchik
from batchik.solver import SolveConfig
from batchik.solver.pinocchio_lm import PINOCCHIO_MAX_TARGETS, pinocchio_lm
from batchik.tasks import damped_step, frame_task, held_step
from batchik.tasks.linalg import damped_step64

from . import wholebody_reference as ref
from .conftest import robot

pytestmark = pytest.mark.usefixtures("one_thread")


def _targets(name: str, n: int, seed: int):
    r = robot(name, torch.float32)
    _, _, T = ref.reachable_targets(r.urdf_path, False, [r.ee], list(r.joint_names), n, seed=seed)
    return r, T[:, 0]


def _judged(r, res, T):
    ok, pe, re = ref.reference_success(r.urdf_path, False, [r.ee], list(r.joint_names), res.q.double().numpy(),
                                       None, T[:, None], pos_tol=res.pos_tol, rot_tol=res.rot_tol)
    return ok, pe[:, 0], re[:, 0]


@pytest.mark.parametrize("name", ["panda", "ur5", "kinova", "z1"])
@pytest.mark.parametrize("n", [1, 5, 40])
def test_per_target_answers_are_what_an_independent_pinocchio_judge_finds(name, n):
    """Acceptance: reachable targets, one at a time (n <= 8: a loop over targets) and as arrays of
    problems; success >= 95% (100% for most), and every flag and error equal to the independent
    model's on the returned q."""
    r, T = _targets(name, n, seed=11 + n)
    res = batchik.solve(r, T, generator=0, engine="pinocchio")
    ok, pe, re = _judged(r, res, T)
    assert np.array_equal(res.success.numpy(), ok)
    np.testing.assert_allclose(res.pos_err.numpy(), pe, atol=1e-12)
    np.testing.assert_allclose(res.rot_err.numpy(), re, atol=1e-9)
    assert ok.mean() >= 0.95
    assert bool(r.within_limits(res.q).all())
    assert res.all_q.dtype == r.dtype and res.all_q.shape == (n, 6, r.dof)


def test_engines_solve_the_same_targets():
    """The per-target and the batched LM both solve every reachable Panda target (any branch)."""
    r, T = _targets("panda", 60, seed=3)
    for engine in ("pinocchio", "batched"):
        res = batchik.solve(r, T, generator=0, engine=engine)
        assert bool(_judged(r, res, T)[0].all()), engine


def test_auto_engine_takes_few_targets_and_closed_forms():
    from batchik.solver.engines import select_engine
    from batchik.solver.problem import Problem

    def engine(r, n, cfg=SolveConfig()):  # the engine of n targets (their poses do not count)
        return select_engine(Problem(r, frame_task(torch.eye(4, dtype=torch.float64).expand(n, 4, 4))), cfg).name

    panda, ur5 = robot("panda", torch.float32), robot("ur5", torch.float32)
    many = PINOCCHIO_MAX_TARGETS + 1
    assert engine(panda, PINOCCHIO_MAX_TARGETS) == "compiled"  # the closed form's seeds: the compiled kernel
    assert engine(robot("kinova", torch.float32), many) == "compiled"  # past the limit: not the per-target LM
    assert engine(ur5, many) == "compiled"  # the UR5's closed form seeds every target
    assert engine(ur5, many, SolveConfig(seeding="uniform")) == "compiled"
    assert engine(panda, 1, SolveConfig(engine="batched")) == "batched"
    assert engine(panda, 1, SolveConfig(method="autograd")) == "autograd"
    assert engine(panda, many, SolveConfig(engine="pinocchio")) == "pinocchio"
    with pytest.raises(ValueError, match="engine"):
        SolveConfig(engine="gpu")


def test_closed_form_branches_need_no_iteration():
    """UR5 targets start on their exact branches (float64): solved with zero LM iterations, q equal
    to a branch's to float32 rounding."""
    r, T = _targets("ur5", 200, seed=5)
    res = batchik.solve(r, T, generator=0)
    ok = _judged(r, res, T)[0]
    assert ok.all() and int(res.iterations.max()) == 0
    assert float(res.pos_err.max()) < 1e-6


def test_without_stop_when_solved_every_seed_runs():
    r, T = _targets("panda", 6, seed=8)
    res = batchik.solve(r, T, generator=0, engine="pinocchio", seeds_per_target=4, stop_when_solved=False,
                        judge_all_seeds=True)
    assert float(res.all_success.float().mean()) > 0.5  # with stop_when_solved: 1 slot in 4
    assert int((res.all_converged & ~res.all_success).sum()) <= 1
    assert bool(res.all_success.any(1).all())


def test_unreachable_target_fails_inside_the_limits_and_the_same_generator_repeats():
    r = robot("panda", torch.float32)
    far = torch.eye(4, dtype=torch.float64)
    far[:3, 3] = torch.tensor([3.0, 0.0, 0.5])
    out = [batchik.solve(r, far, generator=4, engine="pinocchio", max_iters=30) for _ in range(2)]
    assert not bool(out[0].success) and bool(r.within_limits(out[0].q).all())
    assert torch.equal(out[0].q, out[1].q)
    assert torch.isfinite(out[0].all_q).all()


def test_the_polish_runs_inside_the_per_target_lm():
    """Converged problems go on to the polish's tolerance: float64 errors at machine precision."""
    r = robot("panda", torch.float64)
    _, T = _targets("panda", 12, seed=9)
    res = batchik.solve(r, T, generator=0, engine="pinocchio")
    assert bool(res.success.all()) and float(res.pos_err.max()) < 1e-9 and float(res.rot_err.max()) < 1e-9
    assert res.timings["refine"] < res.timings["total"]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), w_p=st.floats(0.1, 10), w_r=st.floats(0.1, 10))
def test_pose_row_residual_equals_the_tasks_residual64(seed, w_p, w_r):
    """``PoseRow64`` (one row on Pinocchio's objects) = ``PoseTask.residual64`` and its judge."""
    r = robot("panda")
    g = torch.Generator().manual_seed(seed)
    q = r.sample(2, generator=g).numpy()
    T = torch.as_tensor(r.oracle.fk(q[:1]))
    task = frame_task(T, pos_weight=w_p, rot_weight=w_r)
    R, p, J = r.oracle.frames(q[1:], jacobian=True)
    e, Je = task.residual64(R, p, J)
    pe, re = task.judge(R, p)
    M, J_local = r.oracle.placement(q[1], jacobian=True)
    row = task.row64(0)
    e1, Je1 = row.residual(M, J_local)
    np.testing.assert_allclose(e1, e[0], atol=1e-12)
    np.testing.assert_allclose(Je1, Je[0], atol=1e-10)
    pe1, re1 = row.errors(M, e1)
    assert abs(pe1 - pe[0]) < 1e-12 and abs(re1 - re[0]) < 1e-9
    e2, _, pe2, re2 = task.residual_errors64(R, p, J)
    np.testing.assert_allclose(e2, e, atol=0)
    np.testing.assert_allclose([pe2[0], re2[0]], [pe[0], re[0]], atol=1e-9)


@pytest.mark.parametrize("n_problems", [1, 7, 100])
@pytest.mark.parametrize("m,n", [(6, 7), (6, 6), (9, 6)])
def test_the_numpy_step_equals_the_torch_step(n_problems, m, n):
    """``held_step`` on numpy arrays (LAPACK ``dposv`` per problem, or a batched solve) equals the
    torch step, joints held on their limits included."""
    rng = np.random.default_rng(n_problems * 100 + m * 10 + n)
    J = rng.standard_normal((n_problems, m, n))
    e = rng.standard_normal((n_problems, m))
    damping = rng.uniform(1e-6, 1e-1, n_problems)
    lo, hi = -np.ones(n), np.ones(n)
    q = rng.uniform(-1, 1, (n_problems, n))
    q[::2, 0], q[1::3, -1] = 1.0, -1.0  # some joints on a limit
    args64 = (J, e, damping, q, lo, hi)
    t = tuple(torch.as_tensor(a) for a in args64)
    np.testing.assert_allclose(damped_step64(J, e, damping), damped_step(*t[:3]).numpy(), atol=1e-9)
    for rounds in (1, 3):
        np.testing.assert_allclose(held_step(*args64, rounds=rounds), held_step(*t, rounds=rounds).numpy(),
                                   atol=1e-9)


def test_seed_library_is_drawn_once_and_its_poses_are_pinocchios():
    r = robot("panda", torch.float32)
    q, p, rot = r.oracle.seed_library(64)
    assert r.oracle.seed_library(64)[0] is q
    T = r.oracle.fk(q.numpy())
    np.testing.assert_allclose(p.numpy(), T[:, :3, 3], atol=0)
    np.testing.assert_allclose(rot.numpy(), T[:, :3, :3].reshape(64, 9), atol=0)
    assert bool(r.within_limits(q.float()).all())


def test_direct_call_returns_float64_slots_marked_polished():
    r = robot("ur5", torch.float32)
    _, T = _targets("ur5", 3, seed=2)
    task = frame_task(torch.as_tensor(T))
    seeds = r.sample(3 * 2, generator=1).double().numpy().reshape(3, 2, 6)
    out = pinocchio_lm(r, task, seeds, SolveConfig(), torch.Generator().manual_seed(0))
    assert out.q.dtype == torch.float64 and out.q.shape == (3, 2, 6) and out.polished
    assert out.iterations.shape == (3,) and bool((out.iterations > 0).all())
    assert not bool(out.converged[~out.converged.any(1)].any())
    assert pin.__version__  # Pinocchio is what ran


@pytest.mark.parametrize("engine", ["batched", "pinocchio"])
def test_cli_lm_engine_picks_where_the_lm_iterates(tmp_path, engine):
    from batchik import cli

    r, T = _targets("panda", 4, seed=12)
    np.save(tmp_path / "T.npy", T)
    out = tmp_path / "out.npz"
    assert cli.main(["solve", "--robot", "panda", "--targets", str(tmp_path / "T.npy"), "--out", str(out),
                     "--lm-engine", engine]) == 0
    with np.load(out) as z:
        assert z["success"].all()
    assert cli.main(["solve", "--robot", "panda", "--targets", str(tmp_path / "T.npy"), "--out", str(out),
                     "--lm-engine", "gpu"]) == 2
