"""The batched Levenberg-Marquardt pieces: linear algebra, residual derivatives, iteration behaviour."""

from __future__ import annotations

import pytest
import torch

from batchik import lie
from batchik.solver.config import SolveConfig
from batchik.solver.lm import lm_solve
from batchik.tasks import PoseTask, PositionTask, damped_step, evaluate_frame_task, frame_task, spd_solve

from .conftest import robot


def test_spd_solve_matches_torch():
    gen = torch.Generator().manual_seed(0)
    for n in (1, 3, 5, 6, 7):
        M = torch.randn(50, n, n, generator=gen, dtype=torch.float64)
        A = M @ M.transpose(1, 2) + 0.1 * torch.eye(n, dtype=torch.float64)
        b = torch.randn(50, n, generator=gen, dtype=torch.float64)
        torch.testing.assert_close(spd_solve(A, b), torch.linalg.solve(A, b), atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("dof", [5, 6, 7])
def test_damped_step_is_the_levenberg_minimiser(dof):
    gen = torch.Generator().manual_seed(dof)
    J = torch.randn(20, 6, dof, generator=gen, dtype=torch.float64)
    e = torch.randn(20, 6, generator=gen, dtype=torch.float64)
    lam = torch.rand(20, generator=gen, dtype=torch.float64) + 1e-3
    H = J.transpose(1, 2) @ J + lam[:, None, None] * torch.eye(dof, dtype=torch.float64)
    ref = -torch.linalg.solve(H, (J.transpose(1, 2) @ e[..., None])[..., 0])
    torch.testing.assert_close(damped_step(J, e, lam), ref, atol=1e-10, rtol=1e-10)


def pose_residual(r, q, R_des, p_des, w, position_only):
    """The frame task's evaluation (residual, Jacobian, errors) for poses or positions."""
    task = PositionTask(R_des, p_des, pos_weight=float(w[0])) if position_only else PoseTask(
        R_des, p_des, pos_weight=float(w[0]), rot_weight=float(w[3])
    )
    return evaluate_frame_task(r, task, q)


def test_spd_solve_takes_several_right_hand_sides():
    gen = torch.Generator().manual_seed(1)
    M = torch.randn(30, 6, 6, generator=gen, dtype=torch.float64)
    A = M @ M.transpose(1, 2) + 0.1 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(30, 6, 4, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(spd_solve(A, b), torch.linalg.solve(A, b), atol=1e-9, rtol=1e-9)


def _targets(r, n, seed):
    T = r.fk(r.sample(n, generator=seed))
    return T[:, :3, :3], T[:, :3, 3]


def _central_differences(residual, q, h=1e-6):
    """``(N, m, dof)`` derivative of ``residual(q) (N, m)`` by central differences."""
    eye = torch.eye(q.shape[-1], dtype=q.dtype)
    return torch.stack([(residual(q + h * d) - residual(q - h * d)) / (2 * h) for d in eye], dim=-1)


@pytest.mark.parametrize(
    "name, position_only",
    [("panda", False), ("ur5", False), ("kinova", False), ("so100", False), ("tiago", False), ("panda", True)],
)
def test_residual_jacobian_matches_finite_differences(name, position_only):
    r = robot(name)
    q = r.sample(6, generator=11)
    R_des, p_des = _targets(r, 6, 12)
    w = torch.tensor([1.0, 1.0, 1.0] + ([] if position_only else [0.5] * 3), dtype=torch.float64)
    _, J, _, _ = pose_residual(r, q, R_des, p_des, w, position_only)
    fd = _central_differences(lambda x: pose_residual(r, x, R_des, p_des, w, position_only)[0], q)
    torch.testing.assert_close(J, fd, atol=1e-6, rtol=1e-6)


def test_the_published_world_aligned_gradient_is_wrong():
    """J_world_aligned^T e_local is not the gradient of |log6|^2 / 2: the test above would catch it."""
    r = robot("panda")
    q = r.sample(6, generator=13)
    R_des, p_des = _targets(r, 6, 14)
    w = torch.ones(6, dtype=torch.float64)
    e, J, _, _ = pose_residual(r, q, R_des, p_des, w, False)
    true_grad = (J.transpose(1, 2) @ e[..., None])[..., 0]
    wrong_grad = (r.jacobian(q).transpose(1, 2) @ e[..., None])[..., 0]
    assert (true_grad - wrong_grad).norm(dim=-1).min() > 1e-3 * true_grad.norm(dim=-1).max()
    # and the true one agrees with autograd on the cost
    qg = q.clone().requires_grad_(True)
    T = r.fk(qg)
    dMf = lie.se3_inverse(torch.cat([torch.cat([R_des, p_des[..., None]], -1), T[:, 3:]], 1)) @ T
    (0.5 * (lie.se3_log(dMf) ** 2).sum()).backward()
    torch.testing.assert_close(qg.grad, true_grad, atol=1e-9, rtol=1e-7)


def test_a_reached_target_gives_a_zero_step():
    r = robot("panda")
    q = r.sample(5, generator=17)
    T = r.fk(q)
    e, J, pe, re = pose_residual(r, q, T[:, :3, :3], T[:, :3, 3], torch.ones(6, dtype=torch.float64), False)
    assert pe.max() < 1e-12 and re.max() < 1e-12
    assert damped_step(J, e, torch.full((5,), 1e-6, dtype=torch.float64)).abs().max() < 1e-10


def test_error_falls_and_converges_within_budget():
    r = robot("ur5")
    q = r.sample(64, generator=18)
    T = r.fk(q)
    q0 = (q + 0.05 * torch.randn(q.shape, generator=torch.Generator().manual_seed(0), dtype=q.dtype))
    q0 = torch.minimum(torch.maximum(q0, r.lower), r.upper)[:, None, :]
    errs = []
    for iters in (0, 1, 2, 4, 8):
        out = lm_solve(r, frame_task(T), q0, SolveConfig(max_iters=iters, restarts=False, seeds_per_target=1))
        errs.append(out.pos_err.max().item())
    assert errs[-1] < 1e-5 < errs[0]
    assert all(b <= a * 1.0001 for a, b in zip(errs, errs[1:]))
    out = lm_solve(r, frame_task(T), q0, SolveConfig(seeds_per_target=1, restarts=False))
    assert out.converged.all()
    assert out.iterations.max() <= 10  # quadratic convergence from nearby


def test_solutions_stay_inside_the_limits_at_every_budget():
    r = robot("panda")
    T = r.fk(r.sample(64, generator=19))
    q0 = r.sample(64 * 4, generator=20).reshape(64, 4, r.dof)
    for iters in (1, 3, 10, 50):
        out = lm_solve(r, frame_task(T), q0, SolveConfig(max_iters=iters, stop_when_solved=False))
        assert bool(r.within_limits(out.q).all())


def test_the_hard_tail_gets_a_wider_search():
    """With one seed per target, restarts plus spare problems for the last targets still solve nearly all."""
    r = robot("panda", torch.float32)
    T = r.fk(r.sample(200, generator=21))
    q0 = r.sample(200, generator=22)[:, None, :]
    out = lm_solve(r, frame_task(T), q0, SolveConfig(seeds_per_target=1), torch.Generator().manual_seed(0))
    assert out.q.shape == (200, 1, r.dof)
    assert out.converged.float().mean() >= 0.99
    assert bool(r.within_limits(out.q).all())
    no_restarts = lm_solve(r, frame_task(T), q0, SolveConfig(seeds_per_target=1, restarts=False))
    assert no_restarts.converged.float().mean() < 0.8  # a single seed alone fails often
