"""User cost terms: their Jacobians, and their effect in both solvers (posture, limit margin, user)."""

from __future__ import annotations

import pytest
import torch

import batchik
from batchik.tasks import CostTerm, stacked_residuals

from .conftest import robot


pytestmark = pytest.mark.usefixtures("one_thread")


def _fd_jacobian(term, r, q, h=1e-6):
    cols = []
    for j in range(q.shape[1]):
        d = torch.zeros_like(q)
        d[:, j] = h
        cols.append((term.residual(r, q + d) - term.residual(r, q - d)) / (2 * h))
    return torch.stack(cols, dim=-1)


@pytest.mark.parametrize(
    "make",
    [
        lambda r: batchik.PostureCost(r.neutral(), weight=0.3, joint_weights=torch.linspace(0.5, 2, r.dof, dtype=r.dtype)),
        lambda r: batchik.LimitMarginCost(margin=0.4, weight=2.0),
        lambda r: batchik.ResidualCost(lambda q: torch.stack([q[:, 0] * q[:, 1], torch.sin(q[:, 2])], -1), weight=0.5),
    ],
    ids=["posture", "limit_margin", "user_residual"],
)
def test_cost_jacobians_match_central_differences(make):
    r = robot("kinova")  # has continuous joints
    term = make(r)
    q = r.sample(64, generator=3)
    q = q + 0.01 * (q == 0)  # keep away from the margin cost's kinks (none at random points)
    res, J = term.residual_and_jacobian(r, q)
    torch.testing.assert_close(res, term.residual(r, q))
    torch.testing.assert_close(J, _fd_jacobian(term, r, q), atol=1e-6, rtol=1e-6)
    # the generic autograd Jacobian agrees with the analytic ones
    torch.testing.assert_close(CostTerm.residual_and_jacobian(term, r, q)[1], J, atol=1e-12, rtol=0)


def test_posture_cost_compares_continuous_joints_modulo_two_pi():
    r = robot("kinova")
    c = r.continuous
    ref = torch.zeros(r.dof, dtype=r.dtype)
    q = torch.where(c, torch.full((r.dof,), 2 * torch.pi - 0.1, dtype=r.dtype), torch.zeros(r.dof, dtype=r.dtype))
    res = batchik.PostureCost(ref).residual(r, q[None])
    torch.testing.assert_close(res[0][c], torch.full((int(c.sum()),), -0.1, dtype=r.dtype))


def test_limit_margin_cost_is_zero_inside_the_band_and_grows_towards_a_limit():
    r = robot("panda")
    term = batchik.LimitMarginCost(margin=0.2)
    mid = r.neutral()[None]
    assert float(term.value(r, mid).abs().max()) == 0.0
    near = mid.clone()
    near[0, 0] = r.upper[0] - 0.05
    nearer = mid.clone()
    nearer[0, 0] = r.upper[0] - 0.01
    torch.testing.assert_close(term.value(r, near), torch.tensor([0.15**2], dtype=r.dtype))
    assert float(term.value(r, nearer)) > float(term.value(r, near))


def _mean_distance(q, ref):
    return float((q - ref).norm(dim=-1).mean())


@pytest.mark.parametrize("method", ["lm", "autograd"])
def test_posture_cost_moves_redundant_solutions_toward_the_reference(method):
    """Acceptance: on the 7-DoF Panda, a posture cost lowers the mean joint distance to the
    reference versus no cost, without losing success."""
    r = robot("panda", torch.float32)
    q = r.sample(150, generator=11)
    T = r.fk(q)
    ref = r.neutral()
    kw = dict(generator=0, method=method, pos_tol=1e-4, rot_tol=1e-3)
    if method == "autograd":
        kw["seeds_per_target"] = 12
    plain = batchik.solve(r, T, **kw)
    weight = 1.0 if method == "lm" else 1e-3
    post = batchik.solve(r, T, costs=[batchik.PostureCost(ref, weight=weight)], **kw)
    before, after = _mean_distance(plain.q[plain.success], ref), _mean_distance(post.q[post.success], ref)
    assert after < 0.95 * before, (before, after)
    assert post.success_rate >= plain.success_rate - 0.01, (plain.success_rate, post.success_rate)
    assert bool(post.within_limits.all())


def test_limit_margin_and_user_residual_costs_are_lowered_by_gauss_newton():
    r = robot("panda", torch.float32)
    q = r.sample(100, generator=12)
    T = r.fk(q)
    plain = batchik.solve(r, T, generator=0)
    margin = batchik.LimitMarginCost(margin=0.3, weight=1.0)
    far = batchik.solve(r, T, generator=0, costs=[margin])
    assert far.success_rate >= plain.success_rate - 0.01
    assert float(margin.value(r, far.q).mean()) < 0.7 * float(margin.value(r, plain.q).mean())
    wrist = batchik.ResidualCost(lambda q: q[:, 6:7] - 0.5)
    w = batchik.solve(r, T, generator=0, costs=[wrist])
    assert w.success_rate >= plain.success_rate - 0.01
    assert float((w.q[:, 6] - 0.5).abs().mean()) < 0.85 * float((plain.q[:, 6] - 0.5).abs().mean())


def test_six_dof_posture_cost_picks_the_solution_branch_nearest_the_reference():
    """No null space on a 6-DoF arm: the cost ranks the seeds' solutions (let every seed run)."""
    r = robot("ur5", torch.float32)
    q = r.sample(100, generator=13)
    T = r.fk(q)
    kw = dict(generator=0, seeds_per_target=12, stop_when_solved=False)
    plain = batchik.solve(r, T, **kw)
    post = batchik.solve(r, T, costs=[batchik.PostureCost(q[0] * 0)], **kw)
    assert bool(post.success.all())
    assert _mean_distance(post.q, 0 * q[0]) < 0.9 * _mean_distance(plain.q, 0 * q[0])


def test_scalar_cost_drives_the_autograd_solver():
    r = robot("panda", torch.float32)
    q = r.sample(60, generator=14)
    T = r.fk(q)
    kw = dict(generator=0, method="autograd", pos_tol=1e-4, rot_tol=1e-3, seeds_per_target=8)
    plain = batchik.solve(r, T, **kw)
    cubic = batchik.ScalarCost(lambda q: (q[:, 0] - 1.0).abs() ** 3, weight=1e-3)
    res = batchik.solve(r, T, costs=[cubic], **kw)
    assert res.success_rate >= plain.success_rate - 0.05
    assert float((res.q[:, 0] - 1).abs().mean()) < float((plain.q[:, 0] - 1).abs().mean())


def test_stacked_residuals_and_bad_costs_are_refused():
    r = robot("panda")
    q = r.sample(5, generator=0)
    res, J = stacked_residuals((batchik.PostureCost(r.neutral()), batchik.LimitMarginCost(0.1)), r, q)
    assert res.shape == (5, 14) and J.shape == (5, 14, 7)
    T = r.fk(q)
    with pytest.raises(batchik.InputError, match="autograd"):
        batchik.solve(r, T, costs=[batchik.ScalarCost(lambda q: q.sum(-1))])
    with pytest.raises(batchik.InputTypeError, match=r"costs\[0\]"):
        batchik.solve(r, T, costs=[lambda q: q])
    with pytest.raises(batchik.InputError, match=r"reference: expected shape \(7,\)"):
        batchik.solve(r, T, costs=[batchik.PostureCost(torch.zeros(6, dtype=r.dtype))])
    with pytest.raises(batchik.InputError, match="returned"):
        batchik.solve(r, T, costs=[batchik.ResidualCost(lambda q: q.sum(-1))])
    with pytest.raises(batchik.InputError, match="weight"):
        batchik.PostureCost(r.neutral(), weight=-1.0)
    with pytest.raises(batchik.InputTypeError, match="costs"):
        batchik.SolveConfig(costs=batchik.PostureCost(r.neutral()))
