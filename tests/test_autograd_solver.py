"""solve(..., method="autograd"): torch optimisers on a differentiable pose loss, judged like the LM."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import batchik
from batchik.solver.autograd import task_loss
from batchik.tasks import PoseTask, evaluate_frame_task

from .conftest import oracle, robot

LOOSE = dict(pos_tol=1e-4, rot_tol=1e-3)


pytestmark = pytest.mark.usefixtures("one_thread")


def test_pose_loss_gradient_is_twice_the_gauss_newton_gradient():
    """d|e|^2/dq = 2 J^T e with the LM's residual and Jacobian: the two solvers share one error."""
    r = robot("panda")
    q = r.sample(32, generator=1).requires_grad_(True)
    T = r.fk(r.sample(32, generator=2))
    task = PoseTask(T[:, :3, :3], T[:, :3, 3], pos_weight=1.0, rot_weight=0.5)
    loss, pe, re = task_loss(r, task, q)
    (g,) = torch.autograd.grad(loss.sum(), q)
    e, J, pe2, re2 = evaluate_frame_task(r, task, q.detach())
    torch.testing.assert_close(g, 2 * (J.transpose(1, 2) @ e[..., None])[..., 0], atol=1e-10, rtol=1e-8)
    torch.testing.assert_close(loss.detach(), (e * e).sum(-1))
    torch.testing.assert_close(pe, pe2)
    torch.testing.assert_close(re, re2)


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_autograd_reaches_99_percent_on_1000_panda_targets(optimizer):
    """Acceptance: >= 99% at 1e-4 m / 1e-3 rad after the Pinocchio polish, with the default
    settings (6 seeds per target, stop when solved, 5 fallback seeds, 16 polish iterations),
    pooled over three seedings: a single float32 run varies by about +-0.3% with the rounding of
    its trajectory, so one run is too noisy a measure of the rate."""
    r = robot("panda", torch.float32)
    T = r.fk(r.sample(1000, generator=1))
    rates = []
    for g in range(3):
        res = batchik.solve(r, T, generator=g, method="autograd", optimizer=optimizer, **LOOSE)
        assert bool(res.within_limits.all())
        rates.append(res.success_rate)
    assert sum(rates) / 3 >= 0.99, rates


@pytest.mark.parametrize("name", ["panda", "kinova"])
def test_adam_solves_and_its_answers_are_pinocchios_verdict(name):
    """Adam on the Panda and on the Kinova (continuous joints, unbounded in the parameterisation):
    the result type, limits and Pinocchio's verdict for exactly the q returned, as for the LM."""
    r = robot(name, torch.float32)
    T = r.fk(r.sample(200, generator=3))
    res = batchik.solve(r, T, generator=0, method="autograd", **LOOSE)
    assert res.success_rate >= 0.95, res.summary()
    assert res.q.shape == (200, r.dof) and res.all_q.shape == (200, 6, r.dof) and res.q.dtype == torch.float32
    assert bool(r.within_limits(res.q).all()) and bool(r.within_limits(res.all_q).all())
    j = oracle(name).judge(res.q.double().numpy(), T.double().numpy(), 1e-4, 1e-3)
    np.testing.assert_array_equal(j.success, res.success.numpy())
    assert res.config.method == "autograd"


def test_autograd_position_only_and_float64_and_determinism():
    r = robot("ur5")
    T = r.fk(r.sample(50, generator=4))
    T_far = T.clone()
    T_far[:, :3, :3] = torch.eye(3, dtype=r.dtype)  # any orientation: position only
    a = batchik.solve(r, T_far, generator=1, method="autograd", rot_weight=0.0, **LOOSE)
    assert a.success_rate >= 0.95 and a.rot_tol is None
    b = batchik.solve(r, T, generator=1, method="autograd", optimizer="lbfgs", **LOOSE)
    c = batchik.solve(r, T, generator=1, method="autograd", optimizer="lbfgs", **LOOSE)
    assert b.success_rate >= 0.95 and b.q.dtype == torch.float64
    assert torch.equal(b.q, c.q)


def test_autograd_settings_are_validated():
    r = robot("ur5")
    T = r.fk(r.sample(2, generator=0))
    with pytest.raises(batchik.InputError, match="method"):
        batchik.solve(r, T, method="newton")
    with pytest.raises(batchik.InputError, match="optimizer"):
        batchik.solve(r, T, method="autograd", optimizer="sgd")
    with pytest.raises(batchik.InputError, match="learning_rate"):
        batchik.solve(r, T, method="autograd", learning_rate=0.0)


@pytest.mark.parametrize("method,engine", [("autograd", "auto"), ("lm", "auto"), ("lm", "batched")])
@pytest.mark.parametrize("seeding,drawn", [("sobol", "sobol"), ("uniform", "uniform"), ("library", "uniform")])
def test_restarts_draw_as_the_seeding_asks_in_both_solvers(monkeypatch, method, engine, seeding, drawn):
    """Restarts (an unreachable target: every attempt fails) draw through the one helper the LM
    and the autograd solver share: Sobol points with seeding="sobol", else uniform (the compiled
    kernel's uniform restarts are its own streams')."""
    from batchik.solver import lm

    calls = []
    draw = lm.random_seeds

    def spy(robot, n, how="uniform", generator=None, host=False):
        calls.append(how)
        return draw(robot, n, how, generator, host=host)

    monkeypatch.setattr(lm, "random_seeds", spy)
    r = robot("ur5")
    T = r.fk(r.sample(2, generator=0))
    T[:, :3, 3] += 5.0  # 5 m beyond the reach
    res = batchik.solve(r, T, generator=0, method=method, seeding=seeding, seeds_per_target=2, autograd_steps=210,
                        engine=engine)
    assert not bool(res.success.any())
    if (method, engine, drawn) == ("lm", "auto", "uniform"):  # UR5's engine, the compiled kernel:
        assert calls == []  # its uniform restarts come from each target's own stream (tests/test_compiled.py)
        return
    assert calls and set(calls) == {drawn}
