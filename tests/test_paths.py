"""Cartesian paths: SE(3) interpolation against Pinocchio, and solve_path's acceptance (the Panda's
straight 0.3 m moves, 256 paths x 50 waypoints in one call), continuity, posture, bad input."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import batchik
from batchik import InputError, InputTypeError, lie, paths

from .conftest import oracle, robot

PANDA_READY = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]


def _random_poses(n, seed):
    g = torch.Generator().manual_seed(seed)
    xi = torch.randn(n, 6, generator=g, dtype=torch.float64) * torch.tensor([0.5] * 3 + [1.0] * 3, dtype=torch.float64)
    return lie.se3_exp(xi)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), t=st.floats(0.0, 1.0))
def test_geodesic_interpolation_is_pinocchios_se3_interpolate(seed, t):
    T0, T1 = _random_poses(2, seed)
    ours = lie.se3_interpolate(T0, T1, t).numpy()
    theirs = pin.SE3.Interpolate(pin.SE3(T0.numpy()), pin.SE3(T1.numpy()), t).homogeneous
    np.testing.assert_allclose(ours, theirs, atol=1e-12)


def test_interpolation_broadcasts_k_paths_by_w_waypoints_and_hits_both_ends():
    T0, T1 = _random_poses(5, 1), _random_poses(5, 2)
    for mode in ("geodesic", "straight"):
        wp = paths.interpolate_path(T0, T1, 11, mode=mode)
        assert wp.shape == (5, 11, 4, 4)
        torch.testing.assert_close(wp[:, 0], T0)
        torch.testing.assert_close(wp[:, -1], T1)
        one = lie.se3_interpolate(T0[3], T1[3], torch.tensor(0.3, dtype=torch.float64), mode=mode)
        torch.testing.assert_close(wp[3, 3], one)
    straight = paths.interpolate_path(T0, T1, 11, mode="straight")
    p0, p1 = T0[:, None, :3, 3], T1[:, None, :3, 3]
    t = torch.linspace(0, 1, 11, dtype=torch.float64)[None, :, None]
    torch.testing.assert_close(straight[..., :3, 3], p0 + t * (p1 - p0))
    # the rotation part moves along the same geodesic in both modes
    torch.testing.assert_close(straight[..., :3, :3], paths.interpolate_path(T0, T1, 11)[..., :3, :3])


def _panda_moves(r, K, seed, length=0.3):
    g = torch.Generator().manual_seed(seed)
    ready = torch.tensor(PANDA_READY, dtype=r.dtype)
    q0 = (ready + 0.25 * torch.randn(K, 7, generator=g, dtype=r.dtype)).clamp(r.lower, r.upper)
    T0 = r.fk(q0)
    d = torch.randn(K, 3, generator=g, dtype=r.dtype)
    T1 = T0.clone()
    T1[:, :3, 3] += length * d / d.norm(dim=-1, keepdim=True)
    return q0, T0, T1


def test_acceptance_panda_straight_moves_256_paths_by_50_waypoints_in_one_call():
    r = robot("panda", torch.float32)
    K, W = 256, 50
    q0, T0, T1 = _panda_moves(r, K, seed=0)
    wp = paths.interpolate_path(T0, T1, W, mode="straight")
    res = paths.solve_path(r, wp, q_start=q0, generator=0)
    assert res.q.shape == (K, W, 7) and res.success.shape == res.pos_err.shape == res.rot_err.shape == (K, W)
    assert res.q.dtype == torch.float32 and bool(r.within_limits(res.q).all())

    # The verdict is Pinocchio's, for exactly the q returned; the geometry is checked again here.
    o = oracle("panda")
    F = o.fk(res.q.double().numpy())  # (K, W, 4, 4)
    p0, p1 = T0[:, None, :3, 3].double().numpy(), T1[:, None, :3, 3].double().numpy()
    t = np.linspace(0, 1, W)[None, :, None]
    on_line = np.linalg.norm(F[..., :3, 3] - (p0 + t * (p1 - p0)), axis=-1)  # (K, W) [m]
    R0 = T0[:, None, :3, :3].double().numpy()
    angle = np.linalg.norm(
        np.stack([pin.log3(a.T @ b) for a, b in zip(np.broadcast_to(R0, F[..., :3, :3].shape).reshape(-1, 3, 3), F[..., :3, :3].reshape(-1, 3, 3))]),
        axis=-1,
    ).reshape(K, W)
    ok = res.success.numpy()
    np.testing.assert_allclose(on_line, res.pos_err.numpy(), atol=1e-6)
    assert on_line[ok].max() <= 1e-5 and angle[ok].max() <= 1e-4
    assert ok.mean() >= 0.9, ok.mean()

    # Waypoints that fail are unreachable: an independent multi-start solve (16 seeds with
    # restarts) of every one of them reaches almost none (measured: 2 of 371 before the task
    # layer, 5 of 374 after; a sample of 48 was too small a measure).
    failed = np.argwhere(~ok)
    if len(failed):
        check = batchik.solve(r, wp[failed[:, 0], failed[:, 1]], seeds_per_target=16, generator=1)
        assert int(check.success.sum()) <= max(1, len(failed) // 50), (int(check.success.sum()), len(failed))

    # Continuity: every step over 0.2 rad is flagged, and jumps are rare among solved neighbours.
    step = (res.q[:, 1:] - res.q[:, :-1]).abs().amax(-1)
    torch.testing.assert_close(res.joint_step[:, 1:], step)
    torch.testing.assert_close(res.max_step, res.joint_step.amax(-1))
    assert bool((res.jumps == (res.joint_step > 0.2)).all())
    both_ok = res.success[:, 1:] & res.success[:, :-1]
    assert float(res.jumps[:, 1:][both_ok].double().mean()) < 0.01
    assert float(res.joint_step[:, 1:][both_ok].median()) < 0.05


def test_without_q_start_the_first_waypoint_is_a_multi_start_solve():
    r = robot("ur5", torch.float32)
    q_goal = r.sample(8, generator=2)
    T_end = r.fk(q_goal)
    T_begin = T_end.clone()
    T_begin[:, 2, 3] -= 0.05
    res = paths.solve_path(r, paths.interpolate_path(T_begin, T_end, 6), generator=0)
    assert res.success[:, 0].double().mean() >= 0.8
    assert bool((res.joint_step[:, 0] == 0).all())


def test_continuous_joints_are_unwrapped_along_the_path():
    r = robot("kinova")  # continuous joints
    g = torch.Generator().manual_seed(3)
    K, W = 4, 40
    q0 = r.sample(K, generator=4)
    q0[:, r.continuous] = 3.0  # near pi: the path crosses the wrap-around
    T0 = r.fk(q0)
    # turn the end frame about its own z (the last joint's axis) by 0.6 rad: the angle passes pi
    Rz = lie.so3_exp(torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64)).expand(K, 3, 3)
    T1 = T0.clone()
    T1[:, :3, :3] = T0[:, :3, :3] @ Rz
    res = paths.solve_path(r, paths.interpolate_path(T0, T1, W), q_start=q0, generator=g)
    done = res.path_success
    assert int(done.sum()) >= 3  # (one of these starts runs into a joint limit on the way)
    assert float(res.max_step[done].max()) < 0.2
    crossed = (res.q[done][:, :, r.continuous] > np.pi).any(-1).any(-1)
    assert bool(crossed.any())  # unwrapped past pi, not folded back to -pi
    # and it is the same pose as the folded angle: Pinocchio agrees
    assert float(res.pos_err[done].max()) <= 1e-5


def test_null_space_posture_keeps_the_end_frame_and_lowers_the_posture_error():
    r = robot("panda")
    K, W = 16, 20
    q0, T0, T1 = _panda_moves(r, K, seed=5, length=0.1)
    wp = paths.interpolate_path(T0, T1, W)
    plain = paths.solve_path(r, wp, q_start=q0, generator=0)
    posture = q0.clone()  # the start turned about the shoulder-wrist line (elbow swivel): mostly a self-motion
    posture[:, 0] += 0.5
    posture[:, 2] -= 0.5
    held = paths.solve_path(r, wp, q_start=q0, posture=posture, generator=0)
    both = plain.success & held.success
    assert float(both.double().mean()) >= 0.95
    # end-frame error unchanged, to 1e-6 (both are at the polish's precision)
    assert float((held.pos_err - plain.pos_err)[both].abs().max()) < 1e-6
    assert float((held.rot_err - plain.rot_err)[both].abs().max()) < 1e-6
    err_plain = (plain.q - posture[:, None]).norm(dim=-1)  # (K, W)
    err_held = (held.q - posture[:, None]).norm(dim=-1)
    assert float(err_held[:, -1].mean()) < 0.85 * float(err_plain[:, -1].mean())
    assert float((err_held[:, -1] < err_plain[:, -1]).double().mean()) >= 0.9
    assert float(err_held[:, 5].mean()) < float(err_held[:, 0].mean())  # it falls from the start
    assert not bool(held.jumps.any())  # the posture is approached without jumps


def test_bad_input_is_named():
    r = robot("panda", torch.float32)
    T = r.fk(r.sample(2, generator=0))
    wp = paths.interpolate_path(T, T, 3)
    with pytest.raises(InputError, match="waypoints: expected shape"):
        paths.solve_path(r, wp[0])
    with pytest.raises(InputError, match="q_start: expected shape"):
        paths.solve_path(r, wp, q_start=torch.zeros(3, 7))
    with pytest.raises(InputError, match="q_start: path 0"):
        paths.solve_path(r, wp, q_start=torch.full((2, 7), 10.0))
    with pytest.raises(InputError, match="jump_threshold"):
        paths.solve_path(r, wp, jump_threshold=-1.0)
    with pytest.raises(InputTypeError, match="unknown setting"):
        paths.solve_path(r, wp, jump_treshold=0.1)
    with pytest.raises(InputError, match="posture_fraction"):
        paths.solve_path(r, wp, posture=r.neutral(), posture_fraction=1.5)
    with pytest.raises(InputTypeError, match="unknown setting"):  # the old name of posture_fraction
        paths.solve_path(r, wp, posture=r.neutral(), posture_gain=0.5)
    with pytest.raises(InputTypeError, match="posture: on device meta"):  # never moved silently
        paths.solve_path(r, wp, posture=torch.zeros(7, device="meta"))
    with pytest.raises(InputError, match="n_waypoints"):
        paths.interpolate_path(T, T, 1)
    with pytest.raises(InputError, match="mode"):
        lie.se3_interpolate(T, T, 0.5, mode="linear")


def test_posture_fraction_sets_the_share_of_the_posture_error_each_step_removes():
    assert paths.PathConfig().posture_fraction == 0.5
    r = robot("panda")
    K, W = 4, 6
    q0, T0, T1 = _panda_moves(r, K, seed=7, length=0.05)
    wp = paths.interpolate_path(T0, T1, W)
    posture = q0.clone()
    posture[:, 0] += 0.5
    posture[:, 2] -= 0.5
    none = paths.solve_path(r, wp, q_start=q0, posture=posture, posture_fraction=0.0, generator=0)
    pulled = paths.solve_path(r, wp, q_start=q0, posture=posture, posture_fraction=1.0, generator=0)
    assert bool(none.success.all() & pulled.success.all())

    def posture_error(res):
        return (res.q[:, -1] - posture).norm(dim=-1)  # (K,)

    assert float(posture_error(pulled).mean()) < 0.9 * float(posture_error(none).mean())


def test_retries_honour_refine_false(monkeypatch):
    """A retried waypoint's chosen seed is polished only when ``refine`` is on, like every solve."""
    r = robot("panda", torch.float32)
    K, W = 8, 4
    wp = r.fk(r.sample(K * W, generator=11)).reshape(K, W, 4, 4)  # unrelated poses: every step is far
    q0 = r.sample(K, generator=12)
    calls = []
    refine = r.oracle.refine
    monkeypatch.setattr(r.oracle, "refine", lambda *a, **k: calls.append(1) or refine(*a, **k))
    res = paths.solve_path(r, wp, q_start=q0, generator=0, refine=False, recovery_seeds=2)
    assert bool(res.retried[:, 1:].any())
    assert calls == []
    paths.solve_path(r, wp, q_start=q0, generator=0, recovery_seeds=2)
    assert calls  # and with refine on (the default), the oracle polishes


def test_paths_with_a_free_axis_reach_every_waypoint_up_to_the_axis():
    """UR5 lines whose waypoints keep the start's position track but spin about the tool's z: with
    free_axis="z" the spin costs nothing; errors are the free-axis ones (checked here)."""
    r = robot("ur5", torch.float32)
    q0 = r.sample(8, generator=3)
    T0 = r.fk(q0).double()
    T1 = T0.clone()
    T1[:, :3, 3] += torch.tensor([0.02, -0.02, 0.03], dtype=torch.float64)
    wp = paths.interpolate_path(T0, T1, 10, mode="straight")
    spin = torch.zeros(8, 10, 6, dtype=torch.float64)
    spin[..., 5] = torch.linspace(0, 2.5, 10, dtype=torch.float64)
    wp = wp @ batchik.lie.se3_exp(spin)
    res = paths.solve_path(r, wp, q_start=q0, generator=0, free_axis="z")
    assert res.success.float().mean() >= 0.95
    F = oracle("ur5").fk(res.q.double().numpy())
    angle = np.arccos(np.clip((F[..., :3, 2] * wp[..., :3, 2].numpy()).sum(-1), -1, 1))
    np.testing.assert_allclose(res.rot_err.numpy(), angle, atol=2e-7)
    # spinning about the free axis needs no joint motion: the paths are smooth (one of 8 starts
    # next to a singularity jumps; jumps are flagged, not hidden)
    assert int((res.max_step < 0.2).sum()) >= 7
    assert torch.equal(res.jumps.any(-1), res.max_step > 0.2)
