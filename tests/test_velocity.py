"""Velocity-level IK: exponential convergence at the gain's rate, bounded damped steps at a
singularity (where the undamped pseudo-inverse blows up), limits, and the null-space posture task."""

from __future__ import annotations

import pytest
import torch

from batchik import InputError, InputTypeError, velocity

from .conftest import robot


def _interior(r, n, seed, margin=0.2):
    g = torch.Generator().manual_seed(seed)
    u = margin + (1 - 2 * margin) * torch.rand(n, r.dof, generator=g, dtype=r.dtype)
    return r.lower + u * (r.upper - r.lower)


def _near_targets(r, q, scale, seed):
    g = torch.Generator().manual_seed(seed)
    q_t = (q + scale * torch.randn(q.shape, generator=g, dtype=r.dtype)).clamp(r.lower, r.upper)
    return r.fk(q_t)


@pytest.mark.parametrize("gain", [1.0, 2.0, 4.0])
def test_error_decays_per_step_by_one_minus_gain_dt(gain):
    r = robot("panda")
    q = _interior(r, 32, seed=0)
    T = _near_targets(r, q, 0.05, seed=1)
    dt = 0.1
    res = velocity.track(r, q, T, dt=dt, gain=gain, damping=1e-10, max_steps=12, velocity_limits=False)
    assert res.error.shape == (32, 13)  # (B, T + 1): batch first
    ratio = res.error[:, 4:12] / res.error[:, 3:11]  # past the first steps, where |dq|^2 terms matter
    assert float((ratio - (1 - gain * dt)).abs().max()) < 0.02, ratio
    assert bool((res.error[:, 1:] < res.error[:, :-1]).all())


def test_track_converges_for_a_batch_and_stops_each_robot_when_done():
    r = robot("ur5")
    q = _interior(r, 16, seed=2)
    T = _near_targets(r, q, 0.1, seed=3)
    res = velocity.track(r, q, T, dt=0.2, gain=4.0, max_steps=100)
    assert bool(res.converged.all())
    assert res.error.shape[0] == 16 and res.pos_err.shape == res.rot_err.shape == res.error.shape
    assert int(res.steps.max()) == res.error.shape[1] - 1 < 100
    assert bool((res.pos_err[:, -1] <= 1e-5).all() & (res.rot_err[:, -1] <= 1e-4).all())
    torch.testing.assert_close(r.fk(res.q)[:, :3, 3], T[:, :3, 3], atol=1e-5, rtol=0)


def test_a_reached_target_gives_a_zero_step():
    r = robot("panda")
    q = _interior(r, 8, seed=4)
    q_next = velocity.step(r, q, r.fk(q), dt=0.1, gain=1.0)
    torch.testing.assert_close(q_next, q, atol=1e-12, rtol=0)


def test_damped_step_stays_bounded_at_a_singularity_where_the_pseudo_inverse_blows_up():
    r = robot("ur5")
    q = torch.zeros(1, 6, dtype=torch.float64)
    q[0, 2] = 1e-4  # elbow almost straight: the arm stretched out, sigma_min ~ 1e-5
    q[0, 4] = 0.5
    T = r.fk(q).clone()
    T[:, 0, 3] += 0.02  # a little further out along the arm than it reaches (near singular direction)
    T[:, 2, 3] += 0.01
    v_pinv, e = velocity.velocity(r, q, T, gain=1.0, damping=0.0)
    lam = 1e-3
    v_damped, _ = velocity.velocity(r, q, T, gain=1.0, damping=lam)
    bound = e.norm() / (2 * lam**0.5)  # |J^T (J J^T + lam I)^-1 e| <= |e| / (2 sqrt(lam))
    assert float(v_damped.norm()) <= float(bound) * (1 + 1e-9)
    assert float(v_pinv.norm()) > 100 * float(v_damped.norm())
    # over a whole run, the damped loop's joint speed stays bounded too
    res = velocity.track(r, q, T, dt=0.05, gain=2.0, damping=lam, max_steps=40, keep_history=True, velocity_limits=False)
    assert res.q_history.shape == (1, res.error.shape[1], 6)  # (B, T + 1, dof)
    speeds = (res.q_history[:, 1:] - res.q_history[:, :-1]).norm(dim=-1) / 0.05
    assert float(speeds.max()) <= 2.0 * float(res.error.max()) / (2 * lam**0.5) + 1e-9
    assert float(res.error[0, -1]) < float(res.error[0, 0])  # and it still closes the error it can


def test_velocity_and_position_limits_are_respected():
    r = robot("panda")
    q = _interior(r, 32, seed=5)
    T = r.fk(r.sample(32, generator=6))  # far targets: large commanded velocities
    dt = 0.1
    v, _ = velocity.velocity(r, q, T, gain=20.0)
    q_next = velocity.step(r, q, T, dt=dt, gain=20.0)
    assert bool(r.within_limits(q_next).all())
    moved = (q_next - q) / dt
    assert bool((moved.abs() <= r.velocity_limits * (1 + 1e-9)).all())
    # scaled as a whole: where no position limit was hit, the direction is the commanded one
    free = ((q_next > r.lower) & (q_next < r.upper)).all(-1)
    cos = torch.nn.functional.cosine_similarity(moved[free], v[free], dim=-1)
    assert bool((cos > 1 - 1e-9).all())


def test_a_joint_on_its_limit_is_held_and_the_others_take_over():
    r = robot("panda")
    q = _interior(r, 16, seed=9, margin=0.3)
    j = 2  # panda_joint3 on its upper limit: the six other joints can still do the 6-D task
    q[:, j] = r.upper[j]
    q_pushed = q.clone()
    q_pushed[:, j] += 0.05  # the targets ask for more than the limit allows
    T = r.fk(q_pushed.clamp(max=r.upper + 0.05))
    v, _ = velocity.velocity(r, q, T, damping=1e-10)  # unconstrained: pushes joint 4 out
    assert bool((v[:, j] > 0).all())
    dt = 0.05
    q_next = velocity.step(r, q, T, dt=dt, gain=1.0, damping=1e-4, velocity_limits=False)
    assert bool((q_next[:, j] == r.upper[j]).all()) and bool(r.within_limits(q_next).all())
    naive = torch.minimum(torch.maximum(q + v * dt, r.lower), r.upper)  # clamping alone

    def err(qq):
        F = r.fk(qq)
        return (F[:, :3, 3] - T[:, :3, 3]).norm(dim=-1)

    assert bool((err(q_next) < err(q)).all())
    assert float(err(q_next).mean()) < float(err(naive).mean())


def test_posture_task_moves_only_in_the_null_space():
    r = robot("panda")  # 7 dof: one-dimensional null space
    q = _interior(r, 32, seed=7, margin=0.3)
    T = r.fk(q)
    posture = r.neutral()
    v_task, _ = velocity.velocity(r, q, _near_targets(r, q, 0.05, seed=8), damping=1e-10)
    v_both, _ = velocity.velocity(r, q, _near_targets(r, q, 0.05, seed=8), damping=1e-10, posture=posture, posture_gain=1.0)
    J = r.jacobian(q)
    torch.testing.assert_close(J @ v_both[..., None], J @ v_task[..., None], atol=1e-10, rtol=0)
    assert float((v_both - v_task).norm(dim=-1).min()) > 1e-6  # the posture term does act
    # integrated: the end frame stays put (to 1e-6) while the posture error falls
    res = velocity.track(
        r, q, T, dt=1e-3, gain=1000.0, damping=1e-12, max_steps=200, posture=posture, posture_gain=2.0,
        velocity_limits=False, keep_history=True,
    )
    assert float(res.pos_err.max()) < 1e-6 and float(res.rot_err.max()) < 1e-6
    post = (res.q_history - posture).norm(dim=-1)  # (B, T + 1)
    assert bool((post[:, -1] < post[:, 0]).all())
    assert float((post[:, -1] / post[:, 0]).median()) < 0.99


def test_batch_shapes_dtype_and_broadcast_target():
    r = robot("panda", torch.float32)
    q = r.sample(6, generator=0).reshape(2, 3, 7)
    T = r.fk(r.sample(1, generator=1))[0]  # one pose for every robot
    v, e = velocity.velocity(r, q, T)
    assert v.shape == (2, 3, 7) and e.shape == (2, 3, 6) and v.dtype == torch.float32
    assert velocity.step(r, q, T).shape == (2, 3, 7)


def test_bad_input_is_named():
    r = robot("panda")
    q = torch.zeros(2, 7, dtype=torch.float64)
    T = r.fk(q)
    with pytest.raises(InputError, match="dt"):
        velocity.step(r, q, T, dt=0.0)
    with pytest.raises(InputError, match="gain"):
        velocity.step(r, q, T, gain=-1.0)
    with pytest.raises(InputError, match="target"):
        velocity.step(r, q, torch.zeros(3, 4, 4, dtype=torch.float64))
    with pytest.raises(InputError, match="posture"):
        velocity.velocity(r, q, T, posture=torch.zeros(3, dtype=torch.float64))
    with pytest.raises(InputError, match="q0"):
        velocity.track(r, q[0], T)


def test_tensors_on_another_device_raise_and_are_never_moved():
    r = robot("panda")
    q = torch.zeros(2, 7, dtype=torch.float64)
    T = r.fk(q)
    elsewhere = torch.zeros(7, dtype=torch.float64, device="meta")  # any device but the robot's
    for fn in (velocity.velocity, velocity.step):
        with pytest.raises(InputTypeError, match="posture: on device meta"):
            fn(r, q, T, posture=elsewhere)
        with pytest.raises(InputTypeError, match="target: on device meta"):
            fn(r, q, T.to("meta"))
    with pytest.raises(InputTypeError, match="posture: on device meta"):
        velocity.track(r, q, T, posture=elsewhere)


def test_joint_difference_is_the_one_in_robots_and_wraps_continuous_joints_only():
    from batchik import robots

    assert velocity.joint_difference is robots.joint_difference  # re-exported, not a twin
    r = robot("kinova")  # three continuous joints
    a = r.sample(5, generator=0)
    b = a + 2 * torch.pi * r.continuous.to(a.dtype)
    torch.testing.assert_close(velocity.joint_difference(r, b, a), torch.zeros_like(a), atol=1e-12, rtol=0)
    bounded = ~r.continuous
    c = a + 0.1 * bounded
    torch.testing.assert_close(velocity.joint_difference(r, c, a), 0.1 * bounded.to(a.dtype).expand_as(a))
