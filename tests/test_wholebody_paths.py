"""Whole-body paths and velocity IK (issue 11): several frames along their own paths, a floating
base warm-started waypoint by waypoint, and the damped velocity step over stacked frames.

Every claim is checked against the independent Pinocchio model of ``wholebody_reference`` (no
batchik import) or against finite differences of it, never against batchik itself.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import batchik
from batchik import InputError, paths, velocity

from . import wholebody_reference as ref

POS_TOL, ROT_TOL = 1e-5, 1e-4


def _robot(name: str, dtype=torch.float32):
    return batchik.load_robot(name, dtype=dtype)


def _poses(robot, q, base_pose=None):
    """``(N, F, 4, 4)`` by the reference model."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, robot.dof)
    bp = None if base_pose is None else np.asarray(base_pose, dtype=np.float64).reshape(-1, 7)
    return ref.frame_poses(str(robot.urdf_path), robot.floating, robot.frames, robot.joint_names, q, bp)


def _errors(robot, q, base_pose, targets):
    """``pos_err, rot_err (N, F)`` by the reference model."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, robot.dof)
    bp = None if base_pose is None else np.asarray(base_pose, dtype=np.float64).reshape(-1, 7)
    T = np.asarray(targets, dtype=np.float64).reshape(len(q), robot.n_frames, 4, 4)
    return ref.reference_errors(str(robot.urdf_path), robot.floating, robot.frames, robot.joint_names, q, bp, T)


def _standing(robot, K, seed, spread=0.2):
    """``K`` configurations near the middle of the limits, the base upright 1 m above the origin."""
    g = torch.Generator().manual_seed(seed)
    q = (robot.neutral() + spread * torch.randn(K, robot.dof, generator=g, dtype=robot.dtype)).clamp(
        robot.lower, robot.upper)
    bp = torch.zeros(K, 7, dtype=torch.float64)
    bp[:, 2], bp[:, 6] = 1.0, 1.0
    return q, bp


def _hand_lines(robot, T0, length, seed, moving=(0, 1)):
    """End poses: the ``moving`` frames of ``T0 (K, F, 4, 4)`` moved ``length`` [m] in random
    directions (same orientation), the other frames where they are."""
    g = torch.Generator().manual_seed(seed)
    T1 = T0.clone()
    d = torch.randn(T0.shape[0], len(moving), 3, generator=g, dtype=torch.float64)
    T1[:, list(moving), :3, 3] += length * d / d.norm(dim=-1, keepdim=True)
    return T1


# ----- solve(): a warm start of the floating base -------------------------------------------------
def test_initial_base_pose_is_where_the_user_seed_starts():
    robot = _robot("talos", torch.float64)
    q, bp, T = ref.reachable_targets(str(robot.urdf_path), True, robot.frames, robot.joint_names, 5, seed=3)
    shifted = bp.copy()
    shifted[:, :3] += 0.05
    # no iteration, no polish: the answer is the seed itself, with the base given
    res = batchik.solve(robot, torch.as_tensor(T), initial_q=torch.as_tensor(q), initial_base_pose=shifted,
                        seeds_per_target=1, restarts=False, max_iters=0, refine=False, generator=0)
    np.testing.assert_allclose(res.base_pose.numpy(), shifted, atol=1e-12)
    pe, _ = _errors(robot, res.q.numpy(), shifted, T)
    np.testing.assert_allclose(pe, np.full((5, 4), 0.05 * np.sqrt(3)), atol=1e-9)
    np.testing.assert_allclose(res.pos_err.numpy(), pe, atol=1e-9)
    assert res.all_base_pose.shape == (5, 1, 7)
    # without it the base is placed on the targets: at the true joints, the true base (to rounding)
    aligned = batchik.solve(robot, torch.as_tensor(T), initial_q=torch.as_tensor(q), seeds_per_target=1,
                            restarts=False, max_iters=0, refine=False, generator=0)
    pe, _ = _errors(robot, aligned.q.numpy(), aligned.base_pose.numpy(), T)
    assert pe.max() < 1e-9


def test_one_base_per_seed_and_the_seed_that_fits_is_taken():
    robot = _robot("talos")
    q, bp, T = ref.reachable_targets(str(robot.urdf_path), True, robot.frames, robot.joint_names, 6, seed=4)
    far = bp.copy()
    far[:, :3] += 0.5
    seeds = torch.as_tensor(np.stack([q, q], axis=1), dtype=torch.float32)  # (B, 2, dof)
    bases = torch.as_tensor(np.stack([far, bp], axis=1))  # (B, 2, 7): the second seed is the solution
    res = batchik.solve(robot, torch.as_tensor(T), initial_q=seeds, initial_base_pose=bases, seeds_per_target=2,
                        restarts=False, max_iters=0, generator=0)
    assert bool(res.success.all()) and bool((res.seed_index == 1).all())
    pe, re = _errors(robot, res.q.double().numpy(), res.base_pose.numpy(), T)
    assert pe.max() <= POS_TOL and re.max() <= ROT_TOL
    # the quaternion is a unit one with qw >= 0, as every base_pose
    np.testing.assert_allclose(np.linalg.norm(res.base_pose[:, 3:].numpy(), axis=1), 1.0, atol=1e-12)


def test_bad_initial_base_pose_is_named():
    talos, baxter = _robot("talos"), _robot("baxter")
    q, bp, T = ref.reachable_targets(str(talos.urdf_path), True, talos.frames, talos.joint_names, 3, seed=1)
    T, q = torch.as_tensor(T), torch.as_tensor(q, dtype=torch.float32)
    with pytest.raises(InputError, match="initial_base_pose: goes with initial_q"):
        batchik.solve(talos, T, initial_base_pose=bp)
    with pytest.raises(InputError, match="initial_base_pose: expected shape \\(3, 7\\)"):
        batchik.solve(talos, T, initial_q=q, initial_base_pose=bp[:2])
    with pytest.raises(InputError, match="initial_base_pose: baxter has a fixed base"):
        batchik.solve(baxter, torch.eye(4, dtype=torch.float64).expand(1, 2, 4, 4), initial_base_pose=bp[:1])


# ----- solve_path: several frames, a floating base --------------------------------------------------
def test_talos_hands_move_on_straight_lines_while_the_feet_stay():
    robot = _robot("talos")
    K, W = 8, 12
    q0, bp0 = _standing(robot, K, seed=0)
    T0 = robot.fk(q0, bp0.float()).double()  # (K, F, 4, 4): hands 0, 1; soles 2, 3
    T1 = _hand_lines(robot, T0, 0.1, seed=1)
    wp = paths.interpolate_path(T0, T1, W, mode="straight")  # (K, W, F, 4, 4)
    assert wp.shape == (K, W, 4, 4, 4)
    torch.testing.assert_close(wp[:, :, 2:], T0[:, None, 2:].expand(K, W, 2, 4, 4))  # the feet hold still
    res = paths.solve_path(robot, wp, q_start=q0, base_start=bp0, generator=0)
    assert res.q.shape == (K, W, robot.dof) and res.base_pose.shape == (K, W, 7)
    assert res.base_pose.dtype == torch.float64 and res.frames == robot.frames
    assert res.pos_err.shape == res.rot_err.shape == (K, W, 4) and res.near_singular is None
    assert bool(res.success.all()), res.success.double().mean()

    # The independent model: every frame on its waypoint, the feet on their fixed poses.
    pe, re = _errors(robot, res.q.reshape(-1, robot.dof), res.base_pose.reshape(-1, 7), wp.reshape(-1, 4, 4, 4))
    assert pe.max() <= POS_TOL and re.max() <= ROT_TOL
    np.testing.assert_allclose(res.pos_err.reshape(-1, 4).numpy(), pe, atol=1e-9)
    np.testing.assert_allclose(res.rot_err.reshape(-1, 4).numpy(), re, atol=1e-7)
    F = _poses(robot, res.q.reshape(-1, robot.dof), res.base_pose.reshape(-1, 7)).reshape(K, W, 4, 4, 4)
    feet = np.linalg.norm(F[:, :, 2:, :3, 3] - T0[:, None, 2:, :3, 3].numpy(), axis=-1)
    assert feet.max() <= 1e-5
    t = np.linspace(0, 1, W)[None, :, None, None]
    p0, p1 = T0[:, None, :2, :3, 3].numpy(), T1[:, None, :2, :3, 3].numpy()
    assert np.linalg.norm(F[:, :, :2, :3, 3] - (p0 + t * (p1 - p0)), axis=-1).max() <= 1e-5

    # The base pose is continuous: small steps between waypoints, the 7-vectors too (sign-continuous
    # quaternions), and the base_step reported is the reference's own measure of it.
    bp = res.base_pose.numpy()
    step_p = np.linalg.norm(np.diff(bp[..., :3], axis=1), axis=-1)
    step_r = np.array([[np.linalg.norm(pin.log3(pin.Quaternion(*a[[6, 3, 4, 5]]).matrix().T
                                                 @ pin.Quaternion(*b[[6, 3, 4, 5]]).matrix()))
                        for a, b in zip(path[:-1], path[1:])] for path in bp])
    np.testing.assert_allclose(res.base_step[:, 1:].numpy(), np.maximum(step_p, step_r), atol=1e-9)
    assert np.maximum(step_p, step_r).max() < 0.03  # 0.1 m moves in 11 steps
    assert np.abs(np.diff(bp, axis=1)).max() < 0.03
    assert (np.sum(bp[:, 1:, 3:] * bp[:, :-1, 3:], axis=-1) > 0).all()
    np.testing.assert_allclose(np.linalg.norm(bp[..., 3:], axis=-1), 1.0, atol=1e-12)
    assert res.base_step[:, 0].max() < 1e-3  # the first waypoint is the start pose
    assert float(res.joint_step.max()) < 0.1 and not bool(res.jumps.any())


def test_talos_path_without_a_start_and_one_path_without_k():
    robot = _robot("talos")
    q0, bp0 = _standing(robot, 1, seed=5)
    T0 = robot.fk(q0, bp0.float()).double()
    wp = paths.interpolate_path(T0, _hand_lines(robot, T0, 0.05, seed=6), 5)[0]  # (W, F, 4, 4): K = 1
    res = paths.solve_path(robot, wp, generator=0)  # the first waypoint from a multi-start solve
    assert res.q.shape == (1, 5, robot.dof) and bool(res.success.all())
    assert float(res.base_step[0, 0]) == 0.0 and float(res.base_step[0, 1:].max()) < 0.05
    pe, re = _errors(robot, res.q[0], res.base_pose[0], wp)
    assert pe.max() <= POS_TOL and re.max() <= ROT_TOL


def test_a_talos_posture_is_pursued_in_the_null_space_of_every_frame():
    robot = _robot("talos")
    K, W = 4, 8
    q0, bp0 = _standing(robot, K, seed=0)
    T0 = robot.fk(q0, bp0.float()).double()
    wp = paths.interpolate_path(T0, _hand_lines(robot, T0, 0.1, seed=1), W)
    posture = robot.neutral()
    plain = paths.solve_path(robot, wp, q_start=q0, base_start=bp0, generator=0)
    held = paths.solve_path(robot, wp, q_start=q0, base_start=bp0, generator=0, posture=posture)
    assert bool(plain.success.all() & held.success.all())
    pe, re = _errors(robot, held.q.reshape(-1, robot.dof), held.base_pose.reshape(-1, 7), wp.reshape(-1, 4, 4, 4))
    assert pe.max() <= POS_TOL and re.max() <= ROT_TOL  # the frames, feet included, are not traded away
    far_plain = (plain.q[:, -1] - posture).norm(dim=-1)
    far_held = (held.q[:, -1] - posture).norm(dim=-1)
    assert bool((far_held < far_plain).all())
    thr = held.config.jump_threshold
    assert torch.equal(held.jumps, (held.joint_step > thr) | (held.base_step > thr)) and not bool(held.jumps.any())


def test_baxter_two_arm_paths():
    """Both grippers on straight lines (turning along the rotation geodesic) between two reachable
    poses each: every waypoint solved, by the reference model, and the joint paths continuous."""
    robot = _robot("baxter")
    K, W = 12, 10
    g = torch.Generator().manual_seed(2)
    q0 = (robot.neutral() + 0.3 * torch.randn(K, robot.dof, generator=g)).clamp(robot.lower, robot.upper)
    q1 = (q0 + 0.15 * torch.randn(K, robot.dof, generator=g)).clamp(robot.lower, robot.upper)
    T0, T1 = (torch.as_tensor(_poses(robot, q)) for q in (q0, q1))  # (K, 2, 4, 4)
    wp = paths.interpolate_path(T0, T1, W, mode="straight")
    res = paths.solve_path(robot, wp, q_start=q0, generator=0)
    assert res.base_pose is None and res.base_step is None and res.pos_err.shape == (K, W, 2)
    ok = res.success.numpy()
    assert ok.all(), ok.mean()
    q = res.q.reshape(-1, robot.dof).double().numpy()
    pe, re = _errors(robot, q, None, wp.reshape(-1, 2, 4, 4))
    assert pe.max() <= POS_TOL and re.max() <= ROT_TOL
    assert ref.within_limits(str(robot.urdf_path), False, robot.joint_names, q).all()
    np.testing.assert_allclose(res.pos_err.reshape(-1, 2).numpy(), pe, atol=1e-9)
    F = _poses(robot, q).reshape(K, W, 2, 4, 4)
    t = np.linspace(0, 1, W)[None, :, None, None]
    p0, p1 = T0[:, None, :, :3, 3].numpy(), T1[:, None, :, :3, 3].numpy()
    assert np.linalg.norm(F[..., :3, 3] - (p0 + t * (p1 - p0)), axis=-1).max() <= POS_TOL  # straight lines
    step = (res.q[:, 1:] - res.q[:, :-1]).abs().amax(-1)
    torch.testing.assert_close(res.joint_step[:, 1:], step)
    assert bool((res.jumps == (res.joint_step > 0.2)).all())
    assert float(res.joint_step[:, 1:].median()) < 0.05 and int(res.jumps.sum()) <= 1


def test_a_baxter_path_with_one_hand_position_only_and_the_other_still():
    robot = _robot("baxter")
    q0 = robot.neutral().expand(2, robot.dof).clone()
    T0 = robot.fk(q0).double()
    T1 = _hand_lines(robot, T0, 0.08, seed=9, moving=(0,))
    turn = batchik.lie.so3_exp(torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64))
    T1[:, 0, :3, :3] = T1[:, 0, :3, :3] @ turn  # turned too, but the left hand is position only
    wp = paths.interpolate_path(T0, T1, 6)
    res = paths.solve_path(robot, wp, q_start=q0, generator=0,
                           frame_options={"left_gripper": {"rot_weight": 0.0}})
    assert bool(res.success.all())
    pe, re = _errors(robot, res.q.reshape(-1, robot.dof), None, wp.reshape(-1, 2, 4, 4))
    assert pe.max() <= POS_TOL and re[:, 1].max() <= ROT_TOL and re[:, 0].max() > 0.1


def test_bad_whole_body_path_input_is_named():
    talos, baxter, panda = _robot("talos"), _robot("baxter"), _robot("panda")
    q0, bp0 = _standing(talos, 2, seed=0)
    wp = paths.interpolate_path(talos.fk(q0, bp0.float()).double(), talos.fk(q0, bp0.float()).double(), 3)
    with pytest.raises(InputError, match="waypoints: expected shape \\(K, W, F, 4, 4\\)"):
        paths.solve_path(talos, wp[0, 0])
    with pytest.raises(InputError, match="waypoints: expected 4 frames"):
        paths.solve_path(talos, wp[:, :, :3])
    with pytest.raises(InputError, match="base_start: goes with q_start"):
        paths.solve_path(talos, wp, base_start=bp0)
    with pytest.raises(InputError, match="base_start: batch shape \\(3,\\) does not broadcast to \\(2,\\)"):
        paths.solve_path(talos, wp, q_start=q0, base_start=torch.cat([bp0, bp0[:1]]))
    with pytest.raises(InputError, match="base_start: baxter has a fixed base"):
        paths.solve_path(baxter, baxter.fk(baxter.neutral())[None, None].double(), q_start=baxter.neutral()[None],
                         base_start=bp0[:1])
    with pytest.raises(InputError, match="frame_options: panda has one end frame"):
        paths.solve_path(panda, panda.fk(panda.neutral())[None, None], frame_options={})


# ----- velocity IK over stacked frames ---------------------------------------------------------------
def _reference_errors6(robot, q, base_pose, targets):
    """``(N, F, 6)`` ``log6(T_t^-1 T)`` by the reference model (Pinocchio)."""
    T = _poses(robot, q, base_pose)
    tg = np.asarray(targets, dtype=np.float64).reshape(T.shape)
    out = np.empty(T.shape[:2] + (6,))
    for i in range(T.shape[0]):
        for f in range(T.shape[1]):
            out[i, f] = pin.log6(pin.SE3(tg[i, f]).inverse() * pin.SE3(T[i, f])).vector
    return out


def _coords_to_pose(c):
    """Base coordinates ``(N, 6)`` [position, rotation vector] to ``(N, 7)``, by Pinocchio's exp3."""
    out = np.empty((len(c), 7))
    for i, ci in enumerate(c):
        quat = pin.Quaternion(pin.exp3(ci[3:]))
        out[i] = np.concatenate([ci[:3], [quat.x, quat.y, quat.z, quat.w]])
    return out


def _pose_to_coords(bp):
    return np.stack([np.concatenate([b[:3], pin.log3(pin.Quaternion(b[6], *b[3:6]).matrix())]) for b in bp])


@settings(max_examples=4, deadline=None)
@given(name=st.sampled_from(["baxter", "talos"]), seed=st.integers(0, 10_000), gain=st.floats(0.5, 3.0))
def test_the_velocity_realises_the_commanded_error_rate_of_every_frame(name, seed, gain):
    """``d/dt e_f = -gain e_f`` for every frame, to first order: the reference model's errors along
    ``x + h v`` (joints, and the base's coordinates for Talos), by central differences."""
    robot = _robot(name, torch.float64)
    q, bp, _ = ref.reachable_targets(str(robot.urdf_path), robot.floating, robot.frames, robot.joint_names, 3,
                                     seed=seed)
    q_t, bp_t, T = ref.reachable_targets(str(robot.urdf_path), robot.floating, robot.frames, robot.joint_names, 3,
                                         seed=seed + 1)
    # targets near the start: the start's joints and base moved a little towards another sample
    lo, hi = robot.lower.numpy(), robot.upper.numpy()
    q_near = np.clip(q + 0.05 * (q_t - q), lo, hi)
    bp_near = None
    if robot.floating:
        c0, c1 = _pose_to_coords(bp), _pose_to_coords(bp_t)
        bp_near = _coords_to_pose(c0 + 0.05 * (c1 - c0))
    T = _poses(robot, q_near, bp_near)
    v, e = velocity.velocity(robot, torch.as_tensor(q), torch.as_tensor(T), gain=gain, damping=1e-12,
                             base_pose=None if bp is None else torch.as_tensor(bp))
    n = robot.dof + (6 if robot.floating else 0)
    assert v.shape == (3, n) and e.shape == (3, robot.n_frames, 6)
    e_ref = _reference_errors6(robot, q, bp, T)
    np.testing.assert_allclose(e.numpy(), e_ref, atol=1e-10)
    v = v.numpy()
    h = 1e-6

    def errors_at(s):
        qs = q + s * v[:, -robot.dof:]
        bs = None if bp is None else _coords_to_pose(_pose_to_coords(bp) + s * v[:, :6])
        return _reference_errors6(robot, qs, bs, T)

    rate = (errors_at(h) - errors_at(-h)) / (2 * h)  # (N, F, 6): the directional derivative, J_e v
    np.testing.assert_allclose(rate, -gain * e_ref, atol=1e-6 * max(1.0, np.abs(e_ref).max() * gain))


def test_a_talos_step_moves_the_hands_and_holds_the_feet_to_first_order():
    robot = _robot("talos", torch.float64)
    q0, bp0 = _standing(robot, 4, seed=7)
    T0 = robot.fk(q0, bp0)
    T1 = _hand_lines(robot, T0, 0.05, seed=8)
    dt, gain = 1e-3, 1.0
    q1, bp1 = velocity.step(robot, q0, T1, dt=dt, gain=gain, damping=1e-12, base_pose=bp0, velocity_limits=False)
    assert q1.shape == (4, robot.dof) and bp1.shape == (4, 7)
    e0 = _reference_errors6(robot, q0, bp0, T1)
    e1 = _reference_errors6(robot, q1, bp1, T1)
    # e(x + v dt) = (1 - gain dt) e(x) + O(dt^2): the hands close 0.1% of their 5 cm, the feet stay
    np.testing.assert_allclose(e1, (1 - gain * dt) * e0, atol=1e-6)
    F0, F1 = _poses(robot, q0, bp0), _poses(robot, q1, bp1)
    assert np.abs(F1[:, 2:] - F0[:, 2:]).max() < 1e-6  # feet: second order only
    moved = np.linalg.norm(F1[:, :2, :3, 3] - F0[:, :2, :3, 3], axis=-1)
    np.testing.assert_allclose(moved, gain * dt * 0.05, rtol=1e-2)
    assert float((bp1[:, :3] - bp0[:, :3]).norm(dim=-1).max()) > 0  # the base moves too


def test_talos_tracking_converges_with_the_feet_held():
    robot = _robot("talos", torch.float64)
    q0, bp0 = _standing(robot, 6, seed=11)
    T0 = robot.fk(q0, bp0)
    T1 = _hand_lines(robot, T0, 0.05, seed=12)
    run = velocity.track(robot, q0, T1, dt=0.2, gain=4.0, max_steps=40, base_pose=bp0, keep_history=True)
    assert bool(run.converged.all()) and run.base_pose.shape == (6, 7)
    assert run.base_history.shape == (6, run.error.shape[1], 7) and run.q_history.shape[-1] == robot.dof
    pe, re = _errors(robot, run.q, run.base_pose, T1)
    assert pe.max() <= POS_TOL and re.max() <= ROT_TOL
    assert bool(robot.within_limits(run.q).all())
    # the feet never leave their poses by more than the first-order residue of a step
    feet = [np.linalg.norm(_poses(robot, run.q_history[:, k], run.base_history[:, k])[:, 2:, :3, 3]
                           - T0[:, 2:, :3, 3].numpy(), axis=-1).max() for k in range(run.error.shape[1])]
    assert max(feet) < 2e-3


def test_baxter_step_limits_and_bad_input():
    robot = _robot("baxter", torch.float64)
    g = torch.Generator().manual_seed(4)
    q = robot.sample(16, generator=g)
    T = robot.fk(robot.sample(16, generator=g))  # far: large commanded velocities
    dt = 0.1
    q1 = velocity.step(robot, q, T, dt=dt, gain=20.0)
    assert isinstance(q1, torch.Tensor) and bool(robot.within_limits(q1).all())
    assert bool((((q1 - q) / dt).abs() <= robot.velocity_limits * (1 + 1e-9)).all())
    talos = _robot("talos", torch.float64)
    qt = talos.neutral()[None]
    with pytest.raises(InputError, match="base_pose: baxter has a fixed base"):
        velocity.step(robot, q, T, base_pose=torch.zeros(7, dtype=torch.float64))
    with pytest.raises(InputError, match="target: expected poses \\(\\.\\.\\., 2, 4, 4\\)"):
        velocity.step(robot, q, T[:, 0])
    with pytest.raises(InputError, match="target: expected poses \\(\\.\\.\\., 4, 4, 4\\)"):
        velocity.velocity(talos, qt, talos.fk(qt)[:, :3])
    q2, b2 = velocity.step(talos, qt, talos.fk(qt))  # the identity base by default; a reached target stays
    torch.testing.assert_close(q2, qt, atol=1e-12, rtol=0)
    torch.testing.assert_close(b2, torch.tensor([[0.0, 0, 0, 0, 0, 0, 1]], dtype=torch.float64), atol=1e-12, rtol=0)
