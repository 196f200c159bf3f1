"""The Pinocchio oracle: configuration conversion, refinement and judging."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

import batchik

from .conftest import oracle, robot


def test_continuous_joints_convert_to_cos_sin_and_back():
    r, o = robot("kinova"), oracle("kinova")
    assert o.model.nq == r.dof + 3 and o.model.nv == r.dof
    q = r.sample(20, generator=0).numpy()
    for x in q:
        qp = o.to_pinocchio(x)
        assert qp.shape == (o.model.nq,)
        np.testing.assert_allclose(o.from_pinocchio(qp), x, atol=1e-12)
    # 2 pi apart is the same configuration for a continuous joint
    x = q[0].copy()
    x[0] += 2 * math.pi
    np.testing.assert_allclose(o.fk(x), o.fk(q[0]), atol=1e-12)


@pytest.mark.parametrize("name", ["baxter_left_arm", "talos_left_arm"])
def test_joints_off_the_chain_do_not_move_the_end_frame(name):
    """Also those above the base (Talos' torso): poses are expressed in the base link."""
    o = batchik.Oracle(robot(name))  # a private copy: the test moves its reference configuration
    assert o.model.nq > robot(name).dof  # the whole robot is modelled
    q = robot(name).sample(3, generator=0).numpy()
    T = o.fk(q)
    m = o.pinocchio  # (the model the oracle computes on)
    m._q_ref = pin.randomConfiguration(m.model)  # move every other joint, the base link too
    pin.forwardKinematics(m.model, m.data, m._q_ref)
    pin.updateFramePlacements(m.model, m.data)
    m.oMbase = m.data.oMf[m.base_id].copy()
    np.testing.assert_allclose(o.fk(q), T, atol=1e-12)


def test_refine_reaches_machine_precision_inside_limits(robot_name):
    r, o = robot(robot_name), oracle(robot_name)
    q = r.sample(20, generator=1).numpy()
    targets = o.fk(q)
    rng = np.random.default_rng(0)
    q0 = np.clip(q + 1e-3 * rng.standard_normal(q.shape), o.lower, o.upper)
    before = o.judge(q0, targets, 1e-10, 1e-10)
    assert not before.success.any()
    after = o.judge(o.refine(q0, targets), targets, 1e-10, 1e-10)
    assert after.success.all() and after.within_limits.all()


def test_refine_never_makes_its_cost_worse_and_keeps_limits():
    r, o = robot("panda"), oracle("panda")
    q0 = r.sample(20, generator=2).numpy()
    far = o.fk(r.sample(20, generator=3).numpy())  # targets far from q0
    q1 = o.refine(q0, far, max_iters=2)
    assert o.judge(q1, far, 1, 1).within_limits.all()

    def log6_cost(q):
        return np.array([np.sum(pin.log6(pin.SE3(t).actInv(pin.SE3(f))).vector ** 2) for t, f in zip(far, o.fk(q))])

    assert (log6_cost(q1) <= log6_cost(q0) + 1e-12).all()
    assert (log6_cost(q1) < log6_cost(q0)).mean() > 0.5


def test_judge_reports_exact_errors_and_limits():
    r, o = robot("ur5"), oracle("ur5")
    q = r.sample(3, generator=4).numpy()
    T = o.fk(q)
    shifted = T.copy()
    shifted[:, 0, 3] += 2e-5
    j = o.judge(q, shifted, 1e-5, 1e-4)
    np.testing.assert_allclose(j.pos_err, 2e-5, rtol=1e-9)
    assert not j.success.any()
    rot = T.copy()
    rot[:, :3, :3] = rot[:, :3, :3] @ pin.exp3(np.array([0, 0, 3e-4]))
    j = o.judge(q, rot, 1e-5, 1e-4)
    np.testing.assert_allclose(j.rot_err, 3e-4, rtol=1e-9)
    assert not j.success.any()
    assert o.judge(q, rot, 1e-5, None).success.all()  # position only
    q_out = q.copy()
    q_out[0, 1] = r.upper64[1] + 1e-9
    j = o.judge(q_out, o.fk(q_out), 1e-5, 1e-4)
    assert j.success.tolist() == [False, True, True] and j.within_limits.tolist() == [False, True, True]


def test_refine_position_only_reaches_the_position_whatever_the_orientation():
    r, o = robot("panda"), oracle("panda")
    q = r.sample(5, generator=5).numpy()
    T = o.fk(q)
    T[:, :3, :3] = np.eye(3)  # orientation not reachable together with the position, in general
    q0 = np.clip(q + 1e-2, o.lower, o.upper)
    assert o.judge(o.refine(q0, T, rot_weight=0.0), T, 1e-9, None).success.all()
    assert not o.judge(o.refine(q0, T, rot_weight=1.0), T, 1e-9, None).success.all()


def test_judge_fails_non_finite_configurations_and_errors():
    """A NaN joint is outside the limits and fails; a target that leaves NaN errors fails; position
    only ignores the rotation error."""
    r, o = robot("ur5"), oracle("ur5")
    q = r.sample(3, generator=6).numpy()
    T = o.fk(q)
    bad_q = q.copy()
    bad_q[1, 2] = np.nan
    j = o.judge(bad_q, T, 1e-5, 1e-4)
    assert j.within_limits.tolist() == [True, False, True] and j.success.tolist() == [True, False, True]
    far = T.copy()
    far[2, :3, 3] = np.nan
    j = o.judge(q, far, 1e-5, None)
    assert j.success.tolist() == [True, True, False] and j.within_limits.all()
    rot = T.copy()
    rot[0, :3, :3] = rot[0, :3, :3] @ pin.exp3(np.array([0.5, 0, 0]))
    assert o.judge(q, rot, 1e-5, None).success.all() and not o.judge(q, rot, 1e-5, 1e-4).success[0]
