"""solve(..., differentiable=True) for robots of several frames and a floating base (issue 11).

The implicit gradients of q and base_pose with respect to targets (B, F, 7) / (B, F, 4, 4),
against central differences of re-solves (float64), and the first-order meaning of the minimum-norm
gradient of a solve from drawn seeds. Targets come from the independent reference model.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import batchik
from batchik import lie
from batchik.kinematics import base_coordinates, frame_states

from . import wholebody_reference as ref
from .conftest import robot

TIGHT = dict(pos_tol=1e-12, rot_tol=1e-12)  # the float64 polish then converges to machine precision

pytestmark = pytest.mark.usefixtures("one_thread")


def _reachable(r, n: int, seed: int):
    """``q (n, dof)``, ``base_pose (n, 7) | None`` and the targets ``(n, F, 4, 4)`` they reach."""
    q, base_pose, T = ref.reachable_targets(str(r.urdf_path), r.floating, r.frames, r.joint_names, n, seed=seed)
    return torch.as_tensor(q), None if base_pose is None else torch.as_tensor(base_pose), torch.as_tensor(T)


def _outputs(res) -> torch.Tensor:
    """``(B, dof [+ 7])``: the joints, and the base's pose for a floating base."""
    return res.q if res.base_pose is None else torch.cat([res.q, res.base_pose], dim=-1)


def _jacobian(y: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """``(B, k, X[0].numel())`` d y_b / d X_b by autograd."""
    B = y.shape[0]
    return torch.stack([torch.autograd.grad(y[:, j].sum(), X, retain_graph=True)[0].reshape(B, -1)
                        for j in range(y.shape[1])], dim=1)


@pytest.mark.parametrize("name,own_base", [("baxter", False), ("talos", False), ("talos", True)],
                         ids=["baxter", "talos", "talos-initial_base_pose"])
def test_implicit_gradient_matches_central_differences_of_re_solves(name, own_base):
    """Acceptance: relative error < 1e-4 against central differences of re-solves warm-started from
    the same joints (the redundant trees' null-space choice assumed, as for the Panda), the base's
    pose included for Talos: its gradient holds the warm start's base, which the solve lays onto
    the targets (seeding.align_base), through the null space; or, with initial_base_pose, the
    user's base, which does not move with the targets."""
    r = robot(name)
    q_ref, base_ref, T = _reachable(r, 2, seed=5)
    X = lie.matrix_to_pose7(T).requires_grad_(True)  # (B, F, 7)
    kw = dict(initial_q=q_ref, seeds_per_target=1, **TIGHT)
    if own_base:
        kw["initial_base_pose"] = base_ref
    res = batchik.solve(r, X, differentiable=True, **kw)
    assert bool(res.success.all())
    assert res.q.requires_grad
    if r.floating:
        assert res.base_pose.requires_grad and res.base_pose.dtype == torch.float64
        torch.testing.assert_close(res.base_pose.detach(), base_ref, atol=1e-12, rtol=0)
    G = _jacobian(_outputs(res), X)  # (B, dof [+ 7], F * 7)
    h = 1e-6
    fd = torch.zeros_like(G)
    with torch.no_grad():
        for k in range(G.shape[-1]):
            d = torch.zeros(X.shape[0], G.shape[-1], dtype=X.dtype)
            d[:, k] = h
            d = d.reshape(X.shape)
            fd[:, :, k] = (_outputs(batchik.solve(r, X + d, **kw)) - _outputs(batchik.solve(r, X - d, **kw))) / (2 * h)
    rel = (G - fd).flatten(1).norm(dim=1) / fd.flatten(1).norm(dim=1)
    assert float(rel.max()) < 1e-4, rel
    # every frame's target moves the solution (a frame's own joints at least)
    per_frame = G.reshape(*G.shape[:2], r.n_frames, 7).abs().amax((1, 3))  # (B, F)
    assert bool((per_frame > 1e-3).all()), per_frame


def test_floating_gradient_is_minimum_norm_and_moves_every_frame_with_its_target():
    """From drawn seeds: the values are the plain solve's; moving one frame's target position by dp
    moves that frame by dp and the other frames not at all, to first order (FK at q + dq, base_pose
    + d base_pose); the motion of the solver's variables [base coordinates, q] is the least one."""
    r = robot("talos")
    _, _, T = _reachable(r, 2, seed=7)
    X = T.clone().requires_grad_(True)
    res = batchik.solve(r, X, generator=0, differentiable=True, **TIGHT)
    plain = batchik.solve(r, T, generator=0, **TIGHT)
    assert bool(res.success.all())
    assert torch.equal(res.q.detach(), plain.q) and torch.equal(res.base_pose.detach(), plain.base_pose)
    q, bp = res.q.detach(), res.base_pose.detach()
    coords = base_coordinates(res.base_pose)  # (B, 6), differentiable: the solver's base variables
    x = torch.cat([coords, res.q], dim=-1)
    _, _, J = frame_states(r.solver_robot, x.detach())  # (B, F, 6, 6 + dof)
    held = (q <= r.lower + 1e-9) | (q >= r.upper - 1e-9)  # joints on a limit do not move
    free = torch.cat([torch.ones(len(q), 6, dtype=torch.bool), ~held], dim=1)
    J = J.flatten(1, 2) * free[:, None]  # (B, 6F, n)
    null = torch.linalg.svd(J).Vh[:, J.shape[1]:]  # (B, n - 6F, n): the self-motions (and held joints)
    h = 1e-5
    for f, axis in ((0, 0), (2, 2), (3, 1)):
        dx = torch.stack([torch.autograd.grad(x[:, j].sum(), X, retain_graph=True)[0][:, f, axis, 3]
                          for j in range(x.shape[1])], dim=-1)  # (B, n) d x / d p_{f, axis}
        dbp = torch.stack([torch.autograd.grad(res.base_pose[:, j].sum(), X, retain_graph=True)[0][:, f, axis, 3]
                           for j in range(7)], dim=-1)
        assert float((null @ dx[..., None]).abs().max()) < 1e-8  # no self-motion in it
        assert not bool(dx[:, 6:][held].any())
        moved = r.fk(q + h * dx[:, 6:], bp + h * dbp)  # (B, F, 4, 4)
        want = T.clone()
        want[:, f, axis, 3] += h
        torch.testing.assert_close(moved[..., :3, 3], want[..., :3, 3], atol=1e-8, rtol=0)
        torch.testing.assert_close(moved[..., :3, :3], want[..., :3, :3], atol=1e-8, rtol=0)


def test_a_masked_frame_and_an_unsolved_target_get_zero_gradient():
    r = robot("talos")
    _, _, T = _reachable(r, 3, seed=9)
    T[1, 0, :3, 3] += 10.0  # row 1's left gripper 10 m away: out of reach
    mask = torch.ones(3, r.n_frames, dtype=torch.bool)
    mask[2, 1] = False  # row 2 has no target for the right gripper
    T[2, 1] = torch.eye(4, dtype=T.dtype)  # its unused pose
    X = T.clone().requires_grad_(True)
    with pytest.warns(batchik.UnsolvedTargetWarning, match="1 of 3"):
        res = batchik.solve(r, X, generator=0, max_iters=30, frame_mask=mask, differentiable=True)
    assert res.success.tolist() == [True, False, True]
    (g,) = torch.autograd.grad(res.q.sum() + res.base_pose.sum(), X)
    assert bool(torch.isfinite(g).all())
    assert float(g[1].abs().max()) == 0.0  # unsolved
    assert float(g[2, 1].abs().max()) == 0.0  # masked
    assert float(g[2, 0].abs().max()) > 0.0 and float(g[0].abs().amax((1, 2)).min()) > 0.0


def test_float32_whole_body_robot_gives_finite_gradients_in_the_targets_dtype():
    r = robot("talos", torch.float32)
    _, _, T = _reachable(r, 4, seed=11)
    X = lie.matrix_to_pose7(T).float().requires_grad_(True)
    res = batchik.solve(r, X, generator=0, differentiable=True)
    assert bool(res.success.any())
    ((res.q**2).sum() + (res.base_pose**2).sum()).backward()
    assert X.grad.dtype == torch.float32 and bool(torch.isfinite(X.grad).all())
    assert float(X.grad[res.success].abs().sum()) > 0


def test_fixed_base_tree_seed_gradient_and_input_checks():
    """Baxter (two 7-DoF arms): warm-started from q0 on the solution, d q*/d q0 is the null-space
    projector of the stacked task (one self-motion per arm); numpy targets are refused."""
    r = robot("baxter")
    q_ref, _, T = _reachable(r, 2, seed=13)
    q0 = q_ref.clone().requires_grad_(True)
    res = batchik.solve(r, T, initial_q=q0, seeds_per_target=1, differentiable=True, **TIGHT)
    v = torch.randn(q_ref.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    (g,) = torch.autograd.grad(res.q, q0, grad_outputs=v)
    _, _, J = frame_states(r.solver_robot, q_ref)
    N = torch.eye(r.dof, dtype=torch.float64) - torch.linalg.pinv(J.flatten(1, 2)) @ J.flatten(1, 2)
    torch.testing.assert_close(g, (N.transpose(1, 2) @ v[..., None])[..., 0], atol=1e-6, rtol=0)
    with pytest.raises(batchik.InputTypeError, match="differentiable"):
        batchik.solve(r, T.numpy(), differentiable=True)
    with pytest.raises(batchik.InputTypeError, match="differentiable"):
        batchik.solve(r, T, differentiable="yes")
    assert np.isfinite(g.numpy()).all()


def test_initial_base_pose_gradient_is_the_null_space_motion_of_the_base_seed():
    """Warm-started from (q0, base0) on the solution, d (q*, base*) / d base0 matches central
    differences of re-solves: the seed's base motion projected on the self-motions of the frames."""
    r = robot("talos")
    q_ref, base_ref, T = _reachable(r, 2, seed=15)
    B0 = base_ref.clone().requires_grad_(True)
    kw = dict(initial_q=q_ref, seeds_per_target=1, **TIGHT)
    res = batchik.solve(r, T, initial_base_pose=B0, differentiable=True, **kw)
    assert bool(res.success.all())
    G = _jacobian(_outputs(res), B0)  # (2, dof + 7, 7)
    h = 1e-6
    fd = torch.zeros_like(G)
    with torch.no_grad():
        for k in range(7):  # position, then the quaternion (normalised by the solve)
            d = torch.zeros_like(base_ref)
            d[:, k] = h
            plus = batchik.solve(r, T, initial_base_pose=base_ref + d, **kw)
            minus = batchik.solve(r, T, initial_base_pose=base_ref - d, **kw)
            fd[:, :, k] = (_outputs(plus) - _outputs(minus)) / (2 * h)
    rel = (G - fd).flatten(1).norm(dim=1) / fd.flatten(1).norm(dim=1)
    assert float(rel.max()) < 1e-4, rel
    assert float(G.abs().max()) > 1e-2  # a real null-space motion of the base
