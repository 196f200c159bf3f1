"""solve(..., differentiable=True): implicit gradients of solutions w.r.t. targets and seeds."""

from __future__ import annotations

import pytest
import torch

import batchik
from batchik import lie
from batchik.solver.config import SolveConfig
from batchik.solver.implicit import solution_sensitivity
from batchik.solver.lm import lm_solve
from batchik.tasks import frame_task

from .conftest import robot

TIGHT = dict(pos_tol=1e-10, rot_tol=1e-10)  # the float64 polish then converges to machine precision


pytestmark = pytest.mark.usefixtures("one_thread")


def _solved(name: str, n: int, seed: int, min_sigma: float = 0.05):
    """``n`` reachable float64 targets of ``name`` away from singularities and their solutions, off
    the joint limits (on a limit the solution map is not smooth: its active set changes; a target
    solved onto one is solved again from other seeds)."""
    r = robot(name)
    q = r.sample(4 * n, generator=seed)
    keep = torch.linalg.svdvals(r.jacobian(q))[:, -1] > min_sigma
    T = r.fk(q[keep][:n])
    q_star = torch.empty(n, r.dof, dtype=r.dtype)
    for i in range(n):
        for attempt in range(8):
            # (uniform draws: the library and closed-form seeds do not depend on the generator)
            res = batchik.solve(r, T[i], generator=attempt, seeding="uniform", **TIGHT)
            if bool(res.success) and float(torch.minimum(res.q - r.lower, r.upper - res.q).min()) > 1e-3:
                break
        assert bool(res.success)
        q_star[i] = res.q
    return r, T, q_star


def _as_form(T: torch.Tensor, form: str) -> torch.Tensor:
    return (T.clone() if form == "matrix" else lie.matrix_to_pose7(T)).requires_grad_(True)


@pytest.mark.parametrize("name", ["ur5", "panda"])
@pytest.mark.parametrize("form", ["matrix", "pose7"])
def test_gradcheck_in_float64(name, form):
    """Acceptance: torch.autograd.gradcheck of targets -> q, re-solving warm-started from q*."""
    r, T, q_star = _solved(name, 2, seed=31)
    X = _as_form(T, form)

    def solution(X):
        return batchik.solve(r, X, initial_q=q_star, seeds_per_target=1, differentiable=True, **TIGHT).q

    assert torch.autograd.gradcheck(solution, (X,), eps=1e-6, atol=1e-6, rtol=1e-4)


def _jacobian_of_solution(r, X, **kw) -> torch.Tensor:
    """``(B, dof, P)`` d q_b / d X_b of a batch, by autograd."""
    q = batchik.solve(r, X, differentiable=True, **kw, **TIGHT).q
    B, dof = q.shape
    rows = [torch.autograd.grad(q[:, j].sum(), X, retain_graph=True)[0].reshape(B, -1) for j in range(dof)]
    return torch.stack(rows, dim=1)


@pytest.mark.parametrize("name,warm", [("ur5", False), ("panda", True)])
def test_implicit_gradient_matches_central_differences_of_the_solution_map(name, warm):
    """Acceptance: relative error < 1e-4 against central differences of re-solves from the same
    seeds (the redundant Panda re-solved warm-started from q*, the null-space choice assumed)."""
    r, T, q_star = _solved(name, 3, seed=41)
    X = lie.matrix_to_pose7(T).requires_grad_(True)
    kw = dict(initial_q=q_star, seeds_per_target=1) if warm else dict(generator=7)
    G = _jacobian_of_solution(r, X, **kw)  # (B, dof, 7)
    h = 1e-6
    fd = torch.zeros_like(G)
    with torch.no_grad():
        for k in range(7):
            d = torch.zeros_like(X)
            d[:, k] = h
            qp = batchik.solve(r, X + d, **kw, **TIGHT).q
            qm = batchik.solve(r, X - d, **kw, **TIGHT).q
            fd[:, :, k] = (qp - qm) / (2 * h)
    rel = (G - fd).flatten(1).norm(dim=1) / fd.flatten(1).norm(dim=1)
    assert float(rel.max()) < 1e-4, rel


def test_gradient_is_minus_pinv_times_residual_derivative_and_value_is_unchanged():
    """For a 7-DoF arm the gradient lies in the row space of the pose Jacobian (minimum norm),
    J dq/dp = the target's motion, and q's value is exactly the non-differentiable answer."""
    r, T, q_star = _solved("panda", 3, seed=51)
    X = T.clone().requires_grad_(True)
    res = batchik.solve(r, X, generator=3, differentiable=True)
    plain = batchik.solve(r, T, generator=3)
    assert torch.equal(res.q.detach(), plain.q)
    assert res.q.requires_grad and not plain.q.requires_grad
    # Moving the target's position by dp: the solution moves by dq with J_v dq = dp, dq minimal.
    J = r.jacobian(res.q.detach())  # (B, 6, 7) local-world-aligned: rows [v; w]
    for axis in range(3):
        dq = torch.stack(
            [torch.autograd.grad(res.q[:, j].sum(), X, retain_graph=True)[0][:, axis, 3] for j in range(r.dof)], -1
        )  # (B, dof) d q / d p_axis
        v = (J @ dq[..., None])[..., 0]
        want = torch.zeros_like(v)
        want[:, axis] = 1.0
        torch.testing.assert_close(v, want, atol=1e-8, rtol=0)
        # minimum norm: no component along the null space of J
        null = torch.linalg.svd(J).Vh[:, -1]  # (B, 7)
        assert float((null * dq).sum(-1).abs().max()) < 1e-8


def test_float32_targets_and_robot_give_finite_gradients_in_their_dtype():
    r = robot("ur5", torch.float32)
    q = r.sample(16, generator=61)
    X = lie.matrix_to_pose7(r.fk(q)).requires_grad_(True)
    res = batchik.solve(r, X, generator=0, differentiable=True)
    loss = (res.q**2).sum()
    loss.backward()
    assert X.grad.dtype == torch.float32 and bool(torch.isfinite(X.grad).all())
    assert float(X.grad[res.success].abs().sum()) > 0
    # float64 targets into a float32 robot: the gradient comes back in float64
    X64 = X.detach().double().requires_grad_(True)
    batchik.solve(r, X64, generator=0, differentiable=True).q.sum().backward()
    assert X64.grad.dtype == torch.float64
    X.grad = None
    batchik.solve(r, X, generator=0, differentiable=True).q.sum().backward()
    torch.testing.assert_close(X64.grad.float(), X.grad, atol=1e-4, rtol=1e-3)


def test_unsolved_targets_get_zero_gradient_and_a_warning():
    r = robot("ur5")
    q = r.sample(3, generator=71)
    T = r.fk(q)
    T[1, :3, 3] += 10.0  # 10 m away: out of reach
    X = T.clone().requires_grad_(True)
    with pytest.warns(batchik.UnsolvedTargetWarning, match="1 of 3"):
        res = batchik.solve(r, X, generator=0, max_iters=20, differentiable=True)
    assert res.success.tolist() == [True, False, True]
    res.q.sum().backward()
    assert float(X.grad[1].abs().max()) == 0.0
    assert float(X.grad[0].abs().max()) > 0.0


def test_joints_held_on_a_limit_have_zero_sensitivity():
    r = robot("panda")
    q = r.sample(2, generator=81)
    q[:, 0] = r.upper[0]  # panda_joint1 on its upper limit
    T = r.fk(q)
    X = T.clone().requires_grad_(True)
    res = batchik.solve(r, X, initial_q=q, seeds_per_target=1, differentiable=True)
    assert bool(res.success.all()) and torch.equal(res.q[:, 0].detach(), q[:, 0])
    (g,) = torch.autograd.grad(res.q[:, 0].sum(), X, retain_graph=True)
    assert float(g.abs().max()) == 0.0
    (g_other,) = torch.autograd.grad(res.q[:, 1].sum(), X)
    assert float(g_other.abs().max()) > 0.0
    P, _, free = solution_sensitivity(r, res.q, frame_task(T))
    assert not bool(free[:, 0].any()) and bool(free[:, 1:].all()) and float(P[:, 0].abs().max()) == 0.0


def test_seed_gradient_is_the_null_space_motion_of_a_redundant_arm():
    """Warm-started from q0 near the self-motion manifold, q* = q0 projected onto it: d q*/d q0
    matches central differences, and vanishes for a 6-DoF arm."""
    r, T, q_star = _solved("panda", 2, seed=91)
    v = torch.randn(q_star.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    q0 = q_star.clone().requires_grad_(True)
    res = batchik.solve(r, T, initial_q=q0, seeds_per_target=1, differentiable=True, **TIGHT)
    (g,) = torch.autograd.grad(res.q, q0, grad_outputs=v)  # v^T dq*/dq0
    h = 1e-6

    def q_of(seed):
        return batchik.solve(r, T, initial_q=seed, seeds_per_target=1, **TIGHT).q

    jac_fd = torch.stack(
        [(q_of(q_star + h * e) - q_of(q_star - h * e)) / (2 * h) for e in torch.eye(r.dof, dtype=torch.float64)], -1
    )  # (B, dof_out, dof_in)
    want = (v[:, :, None] * jac_fd).sum(1)
    torch.testing.assert_close(g, want, atol=1e-5, rtol=1e-4)
    assert float(g.norm()) > 0.1  # a real null-space motion

    r6, T6, q6 = _solved("ur5", 2, seed=92)
    s6 = q6.clone().requires_grad_(True)
    res6 = batchik.solve(r6, T6, initial_q=s6, seeds_per_target=1, differentiable=True, **TIGHT)
    (g6,) = torch.autograd.grad(res6.q.sum(), s6)
    assert float(g6.abs().max()) < 1e-8


@pytest.mark.parametrize("engine", ["auto", "batched"])
def test_seed_gradient_is_zero_when_the_returned_q_came_from_a_restart(engine):
    """With restarts (the default) a user seed that stalls is replaced by a random draw, and the q
    returned then does not depend on the user's seed: its gradient is zero (the solver records
    each slot's origin, LMOutput.from_seed). Here every attempt stalls at once (the damping starts
    above max_damping), so the user's seed is replaced before its first step and the solutions
    come from restarts; seeds solved from where they are (no restarts) carry the null-space gradient."""
    r, T, q_star = _solved("panda", 6, seed=93)
    seeds = q_star.roll(1, 0)  # another target's solution: far from this target
    stall = dict(init_damping=1.0, max_damping=0.5, refine_iters=30)
    q0 = seeds.clone().requires_grad_(True)
    res = batchik.solve(r, T, initial_q=q0, seeds_per_target=1, generator=0, differentiable=True, engine=engine,
                        **stall)
    assert bool(res.success.sum() >= 3), res.success
    (g,) = torch.autograd.grad(res.q.sum(), q0)
    assert float(g.abs().max()) == 0.0

    out = lm_solve(r, frame_task(T), seeds[:, None], SolveConfig(seeds_per_target=1, **stall), torch.Generator().manual_seed(0))
    assert not bool(out.from_seed.any())  # every slot's best is a restart's
    out = lm_solve(r, frame_task(T), seeds[:, None], SolveConfig(seeds_per_target=1, restarts=False))
    assert bool(out.from_seed.all())

    # Control: seeds near the targets' solutions, solved from there, move with their seeds.
    step = 0.05 * torch.randn(q_star.shape, generator=torch.Generator().manual_seed(1), dtype=q_star.dtype)
    near = torch.minimum(torch.maximum(q_star + step, r.lower), r.upper)
    q0 = near.clone().requires_grad_(True)
    res = batchik.solve(r, T, initial_q=q0, seeds_per_target=1, restarts=False, differentiable=True, engine=engine)
    assert bool(res.success.all())
    (g,) = torch.autograd.grad(res.q.sum(), q0)
    assert float(g.abs().amax(-1).min()) > 1e-3


def test_differentiable_input_checks():
    r = robot("ur5")
    T = r.fk(r.sample(2, generator=0))
    with pytest.raises(batchik.InputTypeError, match="differentiable"):
        batchik.solve(r, T.numpy(), differentiable=True)
    with pytest.raises(batchik.InputTypeError, match="differentiable"):
        batchik.solve(r, T, differentiable="yes")


@pytest.mark.parametrize(
    "kind", [dict(free_axis="z"), dict(pos_bounds=((-0.02, -0.02, -0.02), (0.02, 0.02, 0.02)))], ids=["free_axis", "bounds"]
)
def test_gradcheck_for_free_axis_and_bounds(kind):
    """The implicit gradient of other target kinds against central differences of re-solves
    warm-started from q* (gradcheck, float64): a free axis leaves the UR5 one redundant joint, a
    box (the frame at its centre) leaves the position free and the rotation bound."""
    r, T, q_star = _solved("ur5", 2, seed=61)
    X = _as_form(T, "pose7")

    def solution(X):
        return batchik.solve(r, X, initial_q=q_star, seeds_per_target=1, differentiable=True, **kind, **TIGHT).q

    assert torch.autograd.gradcheck(solution, (X,), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_turning_a_target_about_its_free_axis_does_not_move_the_solution():
    r, T, _ = _solved("panda", 3, seed=71)
    X = T.clone().requires_grad_(True)
    res = batchik.solve(r, X, generator=0, differentiable=True, free_axis="z")
    hat_z = torch.zeros(4, 4, dtype=T.dtype)
    hat_z[0, 1], hat_z[1, 0] = -1.0, 1.0  # d/dt T exp(t [z]) at t = 0 is T [z]^
    spin = T @ hat_z
    for j in range(r.dof):
        (g,) = torch.autograd.grad(res.q[:, j].sum(), X, retain_graph=True)
        assert float((g * spin).sum((-1, -2)).abs().max()) < 1e-8
    (g,) = torch.autograd.grad(res.q.sum(), X)
    assert float(g[:, :3, 3].abs().max()) > 1e-3  # the position still moves it
