"""The LM step and the convergence test of ``batchik.solver.step``: its torch, numpy, scalar and
numba twins give the same answers, the test agrees with ``FrameTask.score`` for every target kind,
and every engine's ``converged`` is that test on its own errors (Pinocchio confirming the
configurations)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

from batchik.solver import SolveConfig, step
from batchik.solver.autograd import autograd_solve
from batchik.solver.compiled import compiled_lm
from batchik.solver.config import CONVERGE_MARGIN
from batchik.solver.lm import lm_solve
from batchik.solver.pinocchio_lm import pinocchio_lm
from batchik.tasks import frame_task, held_joints, held_step
from batchik.tasks.frames import FramesTask

from .conftest import robot

_CFG = SolveConfig(pos_tol=1e-5, rot_tol=1e-4)


def _around(t: float, n: int, rng) -> np.ndarray:
    """Errors at, one ulp either side of, and a little either side of the tolerance ``t``, and random."""
    edge = [t, np.nextafter(t, 0), np.nextafter(t, 1), t * (1 - 1e-9), t * (1 + 1e-9), 0.0, np.inf, np.nan]
    return np.r_[edge, rng.uniform(0, 2 * t, n - len(edge))]


# ----- converged ----------------------------------------------------------------------------------


def test_the_margin_is_applied_once_and_within_is_the_same_in_every_twin():
    rng = np.random.default_rng(0)
    ptol, rtol = step.converge_tolerances(_CFG)
    assert (ptol, rtol) == (_CFG.pos_tol * CONVERGE_MARGIN, _CFG.rot_tol * CONVERGE_MARGIN)
    pe, re = _around(ptol, 64, rng), rng.permutation(_around(rtol, 64, rng))
    for judge in (True, False):
        want = (pe <= ptol) & ((re <= rtol) | (not judge))
        assert want.any() and not want.all()
        np.testing.assert_array_equal(step.within(pe, re, ptol, rtol, judge), want)
        in_torch = step.within(torch.from_numpy(pe), torch.from_numpy(re), ptol, rtol, judge)
        np.testing.assert_array_equal(in_torch.numpy(), want)
        for i in range(len(pe)):
            assert step.within(float(pe[i]), float(re[i]), ptol, rtol, judge) == want[i]
            assert step.within_jit(float(pe[i]), float(re[i]), ptol, rtol, judge) == want[i]
    assert step.within(ptol, 0.0, ptol, rtol, True) and not step.within(np.nextafter(ptol, 1), 0.0, ptol, rtol, True)


@pytest.mark.parametrize("kind", ["pose", "position", "free_axis", "bounds", "frames"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_converged_is_the_task_score_at_the_margin_for_every_target_kind(kind, dtype):
    """``converged`` (comparisons) gives ``task.score(errors, tolerances x margin) <= 1`` (the form
    some engines used) for every kind, at and one ulp around the margin, in torch and numpy."""
    rng = np.random.default_rng(1)
    T = torch.eye(4, dtype=torch.float64).expand(4, 4, 4).clone()
    opts = {"pose": {}, "position": {"rot_weight": 0.0}, "free_axis": {"free_axis": "z"},
            "bounds": {"pos_bounds": ([-0.01] * 3, [0.01] * 3), "rot_bounds": ([-0.1] * 3, [0.1] * 3)}, "frames": {}}
    task = frame_task(T, **opts[kind]) if kind != "frames" else FramesTask(
        (frame_task(T, rot_weight=0.0), frame_task(T)))
    assert task.judges_rotation == (kind != "position")
    ptol, rtol = step.converge_tolerances(_CFG)
    pe = _around(ptol, 256, rng)
    re = rng.permutation(_around(rtol, 256, rng))
    for x, y in ((pe, re), (torch.from_numpy(pe).to(dtype), torch.from_numpy(re).to(dtype))):
        got = step.converged(task, x, y, _CFG)
        want = task.score(x, y, ptol, rtol) <= 1
        if isinstance(got, torch.Tensor):
            got, want = got.numpy(), want.numpy()
        np.testing.assert_array_equal(got, want)
        assert got.any() and not got.all()


# ----- the trial ----------------------------------------------------------------------------------


def _problems(n_prob: int, n: int, m: int, rng):
    """Random problems: J (N, m, n), e (N, m), q inside limits with about a third of the joints on one."""
    lo, hi = -rng.uniform(0.5, 3, n), rng.uniform(0.5, 3, n)
    q = rng.uniform(lo, hi, (n_prob, n))
    on = rng.random((n_prob, n))
    q = np.where(on < 0.17, lo, np.where(on < 0.34, hi, q))
    J = rng.normal(size=(n_prob, m, n))
    e = rng.normal(size=(n_prob, m)) * rng.choice([1e-4, 0.1, 3.0], (n_prob, 1))
    return J, e, q, lo, hi


def test_the_capped_trial_is_the_same_in_torch_numpy_one_problem_and_numba():
    rng = np.random.default_rng(2)
    n, max_step = 7, 0.4
    _, _, q, lo, hi = _problems(200, n, 6, rng)
    dq = rng.normal(size=(200, n)) * rng.choice([1e-3, 0.1, 0.4, 2.0], (200, 1))
    dq[:4] = max_step * np.sign(dq[:4])  # exactly at the cap
    want = step.capped_trial64(q, dq, max_step, lo, hi)
    in_torch = step.capped_trial(torch.from_numpy(q), torch.from_numpy(dq), max_step, torch.from_numpy(lo),
                                 torch.from_numpy(hi)).numpy()
    capped = np.abs(dq).max(-1) > max_step
    assert 20 < capped.sum() < 180  # both sides of the cap
    # torch's ``number / tensor`` is ``number * (1 / tensor)``: one more rounding where the cap bites.
    np.testing.assert_array_equal(in_torch[~capped], want[~capped])
    np.testing.assert_allclose(in_torch, want, rtol=0, atol=4e-16 * 3)
    assert ((want == lo) | (want == hi)).any()  # and the clip
    for i in range(len(q)):
        np.testing.assert_array_equal(step.capped_trial64(q[i], dq[i], max_step, lo, hi), want[i])
        d = dq[i].copy()
        big = step.cap_step_jit(d, max_step)
        assert big == np.abs(dq[i]).max()
        out = np.empty(n)
        step.clip_trial_jit(q[i], d, lo, hi, out)
        np.testing.assert_array_equal(out, want[i])
        assert bool((want[i] >= lo).all() and (want[i] <= hi).all())
    assert np.abs(want - q).max() <= max_step * (1 + 1e-15)


def test_a_non_finite_step_gives_a_non_finite_trial_in_every_twin():
    q, lo, hi = np.zeros((1, 3)), -np.ones(3), np.ones(3)
    dq = np.array([[0.1, np.nan, 0.2]])
    t = torch.from_numpy
    assert torch.isnan(step.capped_trial(t(q), t(dq), 0.5, t(lo), t(hi))).all()
    assert np.isnan(step.capped_trial64(q, dq, 0.5, lo, hi)).all()
    assert np.isnan(step.capped_trial64(q[0], dq[0], 0.5, lo, hi)).any()
    assert np.isnan(step.cap_step_jit(dq[0].copy(), 0.5))  # the kernel rejects it without evaluating


@pytest.mark.parametrize("m", [3, 6, 9])  # the row form, the column form of the damped system
def test_the_lm_trial_holds_the_joints_the_step_pushes_out_in_torch_and_numpy(m):
    rng = np.random.default_rng(3 + m)
    n, floor, max_step = 7, 1e-10, 0.3
    J, e, q, lo, hi = _problems(24, n, m, rng)
    lam = rng.uniform(1e-4, 1e2, 24)
    cost = (e * e).sum(-1)
    t = torch.from_numpy
    q_torch = step.lm_trial(t(J), t(e), t(lam), t(cost), t(q), t(lo), t(hi), max_step, floor).numpy()
    q_np = step.lm_trial64(J, e, lam, cost, q, lo, hi, max_step, floor)
    np.testing.assert_allclose(q_np, q_torch, rtol=0, atol=1e-12)
    for i in range(len(q)):  # one problem's path: the same numbers as the batch's
        np.testing.assert_array_equal(step.lm_trial64(J[i], e[i], lam[i], cost[i], q[i], lo, hi, max_step, floor),
                                      q_np[i])
    # The step is held_step's (its rule for the joints on a limit), then capped and clipped.
    dq = held_step(J, e, lam * cost + floor, q, lo, hi)
    np.testing.assert_array_equal(q_np, step.capped_trial64(q, dq, max_step, lo, hi))
    free = held_step(J, e, lam * cost + floor, q, np.full(n, -np.inf), np.full(n, np.inf))
    held = held_joints(q, lo, hi, free)
    assert held.any()
    np.testing.assert_array_equal(q_np[held], q[held])  # a held joint does not move
    for i, j in zip(*np.nonzero(held)):
        assert step.held_joint_jit(q[i, j], lo[j], hi[j], free[i, j])
    for x in (-1.0, 0.0, 1.0):  # the compiled rule is held_joints' on scalars, limits included
        for motion in (-0.5, 0.0, 0.5):
            for at in (-1.0, 0.0, 1.0):
                assert step.held_joint_jit(at, -1.0, 1.0, motion * x) == bool(held_joints(
                    np.array(at), np.array(-1.0), np.array(1.0), np.array(motion * x)))


# ----- the verdict --------------------------------------------------------------------------------


def _costs(rng, n: int):
    cost = rng.uniform(1e-8, 1.0, n)
    cost_t = cost * rng.choice([0.5, 1 - 1e-3, 1 - 2e-3, 1 - 5e-4, 1.0, 1.5], n)
    cost_t[:3] = np.nan, np.inf, 0.0
    cost[3] = np.inf
    lam = rng.choice([1e-10, 2e-10, 1e-2, 5e3], n)
    patience = rng.integers(0, 7, n)
    return cost, cost_t, lam, patience


def test_the_verdict_is_the_same_in_torch_numpy_scalars_and_numba():
    rng = np.random.default_rng(4)
    cost, cost_t, lam, patience = _costs(rng, 300)
    t = torch.from_numpy
    a_t, l_t, p_t = step.trial_verdict(t(cost), t(cost_t), t(lam), t(patience), step.MIN_DAMPING)
    a_n, l_n, p_n = step.trial_verdict64(cost, cost_t, lam, patience)
    np.testing.assert_array_equal(a_n, a_t.numpy())
    np.testing.assert_array_equal(l_n, l_t.numpy())
    np.testing.assert_array_equal(p_n, p_t.numpy())
    assert a_n.any() and not a_n.all() and (p_n == 0).any() and (p_n > patience).any()
    np.testing.assert_array_equal(l_n, np.where(cost_t < cost, np.maximum(lam / 3, 1e-10), lam * 4))
    for i in range(len(cost)):
        args = (float(cost[i]), float(cost_t[i]), float(lam[i]), int(patience[i]))
        assert step.trial_verdict_scalar(*args) == (a_n[i], l_n[i], p_n[i])
        assert step.next_damping_jit(args[2], a_n[i], step.MIN_DAMPING) == l_n[i]
        assert step.next_patience_jit(*args[:2], args[3]) == p_n[i]
    # The float32 floor, and secondary's cap instead of a floor.
    lam32 = torch.tensor([1e-6, 3e-6, 1.0, 4e5])
    accept = torch.tensor([True, True, False, False])
    assert step.damping_update(lam32, accept, floor=step.damping_floor(torch.float32)).tolist() == pytest.approx(
        [1e-6, 1e-6, 4.0, 1.6e6])
    assert step.damping_update(lam32, accept, cap=1e6).tolist() == pytest.approx([1e-6 / 3, 1e-6, 4.0, 1e6])
    assert step.damping_floor(torch.float64) == step.MIN_DAMPING


def test_stall_and_polish_rules_are_the_same_in_every_twin():
    rng = np.random.default_rng(5)
    patience = rng.integers(0, 8, 200)
    lam = rng.choice([1.0, 1e4, np.nextafter(1e4, np.inf), 1e5], 200)
    cost = rng.choice([0.0, 1e-27, 1e-26, 2e-26, 1.0, np.inf, np.nan], 200)
    s_t = step.stalled(torch.from_numpy(patience), torch.from_numpy(lam), torch.from_numpy(cost), 1e4).numpy()
    s_n = step.stalled64(patience, lam, cost, 1e4)
    np.testing.assert_array_equal(s_n, s_t)
    assert s_n.any() and not s_n.all()
    polished = rng.integers(-1, 18, 200)
    accepted = rng.random(200) < 0.5
    d = step.polish_done(cost, polished, accepted, 16)
    assert d.any() and not d.all()
    for i in range(200):
        assert step.stalled_scalar(int(patience[i]), float(lam[i]), float(cost[i]), 1e4) == s_n[i]
        assert step.stalled_jit(int(patience[i]), float(lam[i]), float(cost[i]), 1e4) == s_n[i]
        args = (float(cost[i]), int(polished[i]), bool(accepted[i]), 16)
        assert bool(step.polish_done(*args)) == d[i] == step.polish_done_jit(*args)


# ----- every engine ------------------------------------------------------------------------------


def _judged(r, T: np.ndarray, q: np.ndarray):
    """Pinocchio's float64 ``pos_err``, ``rot_err`` of ``q (B, S, dof)`` against ``T (B, 4, 4)``."""
    B, S, n = q.shape
    F = r.oracle.fk(q.reshape(B * S, n).astype(np.float64)).reshape(B, S, 4, 4)
    pe = np.linalg.norm(F[..., :3, 3] - T[:, None, :3, 3], axis=-1)
    re = np.array([[np.linalg.norm(pin.log3(T[b, :3, :3].T @ F[b, s, :3, :3])) for s in range(S)] for b in range(B)])
    return pe, re


@pytest.mark.parametrize("engine", ["batched32", "batched64", "pinocchio", "pinocchio_position", "compiled",
                                    "compiled_position", "autograd"])
def test_every_engine_reports_converged_exactly_where_its_errors_are_within_the_margin(engine, one_thread):
    name = "panda" if engine.startswith("batched") or engine == "autograd" else "kinova"
    dtype = torch.float32 if engine in ("batched32", "autograd") else torch.float64
    r = robot(name, dtype)
    r64 = robot(name)
    B, S = 4, 2
    T = r64.fk(r64.sample(B, generator=31)).numpy()
    position = engine.endswith("position")
    cfg = SolveConfig(seeds_per_target=S, stop_when_solved=False, rot_weight=0.0 if position else 1.0,
                      max_iters=40, autograd_steps=40)
    task = frame_task(torch.as_tensor(T, dtype=dtype), rot_weight=cfg.rot_weight)
    seeds = r64.sample(B * S, generator=32).reshape(B, S, -1)
    gen = torch.Generator().manual_seed(33)
    if engine.startswith("batched"):
        out = lm_solve(r, task, seeds.to(dtype), cfg, gen)
    elif engine == "autograd":
        out = autograd_solve(r, task, seeds.to(dtype), cfg, gen)
    else:
        solver = pinocchio_lm if engine.startswith("pinocchio") else compiled_lm
        out = solver(r, frame_task(torch.as_tensor(T), rot_weight=cfg.rot_weight), seeds.numpy(), cfg, gen)
    conv = out.converged.numpy()
    np.testing.assert_array_equal(conv, step.converged(task, out.pos_err, out.rot_err, cfg).numpy())
    if engine != "autograd":  # (its hand-off is looser than the margin: it often reports none)
        assert conv.sum() >= B * S // 2
    pe, re = _judged(r64, T, out.q.double().numpy())
    tol = 1e-6 if dtype == torch.float32 else 1e-9  # the engine's own FK against Pinocchio's
    assert (pe[conv] <= cfg.pos_tol * CONVERGE_MARGIN + tol).all()
    if not position:
        assert (re[conv] <= cfg.rot_tol * CONVERGE_MARGIN + 10 * tol).all()
