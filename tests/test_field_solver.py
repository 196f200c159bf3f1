"""Defects found by a field test of the solver: its random stream, many seeds, angle wrapping, links
held by a locked joint inside an obstacle, a 1-DoF robot, an SRDF of other links, tool frames that
are not leaves. Numbers are checked against Pinocchio (and coal) built here from the URDF text."""

from __future__ import annotations

import math
import warnings

import coal
import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik import InputError
from batchik.collision import collision_model
from batchik import SRDFWarning, StaticCollisionWarning
from batchik.robots import round_inside, wrap_angles
from batchik.solver.seeding import make_seeds, solver_generator

from .conftest import robot


def _pin_fk(r, q: torch.Tensor) -> np.ndarray:
    """``(n, 4, 4)`` end-frame poses in the base frame of ``q (n, dof)`` by Pinocchio on the URDF
    text, joints set by name (continuous ones as cos, sin): not through batchik's oracle."""
    model = pin.buildModelFromXML(r.urdf_xml)
    data = model.createData()
    ee, base = model.getFrameId(r.ee, pin.BODY), model.getFrameId(r.base, pin.BODY)
    out = []
    for row in q.detach().double().cpu().numpy():
        qp = pin.neutral(model)
        for name, v in zip(r.joint_names, row):
            joint = model.joints[model.getJointId(name)]
            if joint.nq == 2:
                qp[joint.idx_q : joint.idx_q + 2] = math.cos(v), math.sin(v)
            else:
                qp[joint.idx_q] = v
        for name, v in r.locked.items():
            qp[model.joints[model.getJointId(name)].idx_q] = v
        pin.framesForwardKinematics(model, data, qp)
        out.append((data.oMf[base].actInv(data.oMf[ee])).homogeneous)
    return np.array(out)


def _pose_errors(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    pe = np.linalg.norm(T[:, :3, 3] - T_ref[:, :3, 3], axis=1).max()
    re = max(np.linalg.norm(pin.log3(a[:3, :3].T @ b[:3, :3])) for a, b in zip(T, T_ref))
    return float(pe), float(re)


# ----- the solver's random stream -----------------------------------------------------------------


def test_the_solve_does_not_start_from_the_draws_that_made_its_targets():
    """``robot.sample(B, generator=s)`` then ``solve(..., generator=s)``: the seeds were the sampled q
    themselves (Kinova, no closed form: 0 iterations). The same int must cost the same iterations as
    another one, and no answer (unpolished, float64) may be a sampled q bitwise."""
    r = robot("kinova")
    assert r.closed_form is None
    q = r.sample(200, generator=0)
    T = r.fk(q)
    settings = {"engine": "batched", "refine": False}
    same = batchik.solve(r, T, generator=0, **settings)
    other = batchik.solve(r, T, generator=987654321, **settings)
    assert same.success_rate >= 0.99 and other.success_rate >= 0.99
    it_same, it_other = same.iterations.double().mean().item(), other.iterations.double().mean().item()
    assert it_other > 3 and abs(it_same - it_other) < 1.5, (it_same, it_other)
    assert not bool((same.q == q).all(1).any())
    # Two generators seeded alike, one for the targets and one for the solve, likewise.
    qg = r.sample(200, generator=torch.Generator().manual_seed(5))
    alike = batchik.solve(r, r.fk(qg), generator=torch.Generator().manual_seed(5), **settings)
    assert abs(alike.iterations.double().mean().item() - it_other) < 1.5
    assert not bool((alike.q == qg).all(1).any())


def test_the_solver_generator_is_reproducible_and_leaves_sample_alone():
    dev = torch.device("cpu")
    a = torch.rand(4, generator=solver_generator(3, dev))
    assert torch.equal(a, torch.rand(4, generator=solver_generator(3, dev)))
    assert not torch.equal(a, torch.rand(4, generator=torch.Generator().manual_seed(3)))  # not sample's stream
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    b = torch.rand(4, generator=solver_generator(g1, dev))
    assert torch.equal(b, torch.rand(4, generator=solver_generator(g2, dev)))
    assert not torch.equal(b, a) and not torch.equal(b, torch.rand(4, generator=torch.Generator().manual_seed(3)))
    assert not torch.equal(g1.get_state(), torch.Generator().manual_seed(3).get_state())  # one draw taken
    assert torch.equal(solver_generator(np.int64(3), dev).get_state(), solver_generator(3, dev).get_state())
    # the int range of torch's seeds: both ends accepted, mixed apart
    lo, hi = solver_generator(-(2**63), dev).get_state(), solver_generator(2**64 - 1, dev).get_state()
    assert not torch.equal(lo, hi)
    with pytest.raises(batchik.InputError, match="generator"):
        solver_generator(2**64, dev)
    # Robot.sample keeps its own stream
    r = robot("kinova")
    expect = r.sampling_bounds()[0] + torch.rand(3, r.dof, generator=torch.Generator().manual_seed(9),
                                                 dtype=r.dtype) * (r.sampling_bounds()[1] - r.sampling_bounds()[0])
    torch.testing.assert_close(r.sample(3, generator=9), expect, rtol=0, atol=1e-15)


def test_the_same_generator_gives_the_same_solve():
    r = robot("kinova", torch.float32)
    T = r.fk(r.sample(40, generator=1))
    a = batchik.solve(r, T, generator=4, engine="batched")
    b = batchik.solve(r, T, generator=4, engine="batched")
    assert torch.equal(a.q, b.q) and torch.equal(a.iterations, b.iterations)
    c = batchik.solve(r, T, generator=torch.Generator().manual_seed(4), engine="batched")
    d = batchik.solve(r, T, generator=torch.Generator().manual_seed(4), engine="batched")
    assert torch.equal(c.q, d.q) and torch.equal(c.all_q, d.all_q)


# ----- many seeds ---------------------------------------------------------------------------------


def test_more_seeds_than_the_library_holds_on_a_closed_form_robot():
    """Panda (closed form): 3,000 seeds asked more library poses (1,024 + 8 branches) than the
    library has, and the seeding broadcast an empty slice."""
    r = robot("panda", torch.float32)
    T = r.fk(r.sample(3, generator=5))
    res = batchik.solve(r, T, seeds_per_target=3000, generator=1)
    assert res.all_q.shape == (3, 3000, 7) and bool(res.success.all())
    pe, re = _pose_errors(_pin_fk(r, res.q), T.double().numpy())
    assert pe <= 1e-5 and re <= 1e-4
    # A library smaller than the branches: the missing ones filled, every seed inside the limits.
    for fixed in (False, True):
        seeds = make_seeds(r, T.double() if fixed else T, 9, None, "library", torch.Generator().manual_seed(0), 3,
                           fixed_library=fixed, dtype=torch.float64 if fixed else None)
        assert seeds.shape == (3, 9, 7) and bool(r.within_limits(seeds.to(r.dtype)).all())


# ----- continuous joints in (-pi, pi] -------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_continuous_joints_come_back_in_the_half_open_interval(dtype):
    """Kinova's three continuous joints at exactly -pi and pi: the answers must lie in (-pi, pi] as
    float64 reads them (float32's nearest value to pi is above it)."""
    r = robot("kinova", dtype)
    cont = torch.nonzero(r.continuous)[:, 0]
    q = r.sample(8, generator=3).double()
    q[:4, cont], q[4:, cont] = -math.pi, math.pi
    T = torch.from_numpy(_pin_fk(r, q)).to(dtype)
    res = batchik.solve(r, T, initial_q=q.to(dtype), generator=1)
    assert bool(res.success.all())
    for v in (res.q[:, cont].double(), res.all_q[..., cont].double()):
        assert bool(((v > -math.pi) & (v <= math.pi)).all()), v
    pe, re = _pose_errors(_pin_fk(r, res.q), T.double().numpy())
    assert pe <= 1e-5 and re <= 1e-4
    # the wrapping itself, at the ends and beyond
    ends = np.array([-math.pi, math.pi, 3 * math.pi, -3 * math.pi, np.nextafter(-math.pi, 0), -math.pi - 1e-9])
    qq = np.zeros((len(ends), r.dof))
    qq[:, cont[0]] = ends
    out = round_inside(r, qq, dtype).double().numpy()[:, cont[0]]
    assert bool(((out > -math.pi) & (out <= math.pi)).all()), out
    np.testing.assert_allclose(np.cos(out), np.cos(ends), atol=1e-6)
    w = wrap_angles(torch.tensor(ends, dtype=dtype), torch.ones(len(ends), dtype=torch.bool)).double()
    assert bool(((w > -math.pi) & (w <= math.pi)).all()), w


# ----- a link held by a locked joint inside an obstacle ---------------------------------------------

_LIFT_URDF = """<?xml version="1.0"?>
<robot name="lifter">
  <link name="base_link"><collision><origin xyz="0 0 0.1"/>
    <geometry><box size="0.4 0.4 0.2"/></geometry></collision></link>
  <link name="torso"><collision><origin xyz="0 0 0.2"/>
    <geometry><box size="0.2 0.2 0.4"/></geometry></collision></link>
  <link name="l1"><collision><origin xyz="0.15 0 0" rpy="0 1.5708 0"/>
    <geometry><cylinder radius="0.03" length="0.3"/></geometry></collision></link>
  <link name="l2"><collision><origin xyz="0.125 0 0"/>
    <geometry><box size="0.25 0.04 0.04"/></geometry></collision></link>
  <link name="tool"/>
  <joint name="lift" type="prismatic"><parent link="base_link"/><child link="torso"/><origin xyz="0 0 0.2"/>
    <axis xyz="0 0 1"/><limit lower="0" upper="0.5" effort="1" velocity="1"/></joint>
  <joint name="j1" type="revolute"><parent link="torso"/><child link="l1"/><origin xyz="0 0 0.45"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.3 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="tool_joint" type="fixed"><parent link="l2"/><child link="tool"/><origin xyz="0.25 0 0"/></joint>
</robot>
"""


@pytest.fixture(scope="module")
def lifter(tmp_path_factory):
    path = tmp_path_factory.mktemp("lifter") / "lifter.urdf"
    path.write_text(_LIFT_URDF)
    return batchik.load_robot(path, ee="tool", locked={"lift": 0.2}, dtype=torch.float64)


def _coal_torso_hits(center, radius: float) -> bool:
    """coal on the torso's box (lift at 0.2: the box centre at z = 0.2 + 0.2 + 0.2) against a sphere."""
    req, res = coal.CollisionRequest(), coal.CollisionResult()
    box_tf = coal.Transform3s(np.eye(3), np.array([0.0, 0.0, 0.6]))
    ball_tf = coal.Transform3s(np.eye(3), np.asarray(center, dtype=np.float64))
    return coal.collide(coal.Box(0.2, 0.2, 0.4), box_tf, coal.Sphere(radius), ball_tf, req, res) > 0


def test_a_link_a_locked_joint_holds_inside_an_obstacle_is_never_clear(lifter):
    """The torso, held by the locked lift, sits in a sphere: no answer is collision-free, and the
    solve warns once, naming the link, before it starts."""
    center = [0.0, 0.0, 0.6]
    assert _coal_torso_hits(center, 0.05)
    T = lifter.fk(lifter.sample(4, generator=2))
    world = {"spheres": [{"center": center, "radius": 0.05}]}
    with pytest.warns(StaticCollisionWarning, match="torso") as caught:
        res = batchik.solve(lifter, T, world=world, generator=0)
    assert len([w for w in caught if issubclass(w.category, StaticCollisionWarning)]) == 1
    assert not bool(res.collision_free.any()) and not bool(res.success.any())
    assert float(res.pos_err.max()) <= 1e-5  # the poses are reached: only the torso's contact fails
    # An obstacle away from every link: clear, and no warning.
    far = [1.5, 1.5, 1.5]
    assert not _coal_torso_hits(far, 0.05)
    with warnings.catch_warnings():
        warnings.simplefilter("error", StaticCollisionWarning)
        ok = batchik.solve(lifter, T, world={"spheres": [{"center": far, "radius": 0.05}]}, generator=0)
    assert bool(ok.collision_free.all()) and bool(ok.success.all())


# ----- a robot of one variable ----------------------------------------------------------------------

_ONE_DOF_URDF = """<?xml version="1.0"?>
<robot name="one">
  <link name="base"/><link name="arm"/><link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="arm"/><origin xyz="0 0 0.1" rpy="0.2 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="arm"/><child link="tip"/><origin xyz="0.3 0.05 0"/></joint>
</robot>
"""


@pytest.mark.parametrize("rot_weight", [1.0, 0.0])
def test_a_one_dof_robot_solves_and_its_jacobian_is_pinocchios(tmp_path, rot_weight):
    path = tmp_path / "one.urdf"
    path.write_text(_ONE_DOF_URDF)
    r = batchik.load_robot(path, ee="tip", dtype=torch.float64)
    assert r.dof == 1
    q = torch.tensor([[0.7], [-1.2], [1.9]], dtype=torch.float64)
    T = torch.from_numpy(_pin_fk(r, q))
    for engine in ("auto", "batched"):
        res = batchik.solve(r, T, generator=0, engine=engine, rot_weight=rot_weight)
        assert bool(res.success.all())
        pe, re = _pose_errors(_pin_fk(r, res.q), T.numpy())
        assert pe <= 1e-9 and (re <= 1e-9 or rot_weight == 0)
    # the oracle's Jacobian (LOCAL_WORLD_ALIGNED, base axes = world here) against Pinocchio's own
    model = pin.buildModelFromXML(r.urdf_xml)
    data = model.createData()
    fid = model.getFrameId("tip", pin.BODY)
    for row in q.numpy():
        J = np.reshape(pin.computeFrameJacobian(model, data, row, fid, pin.LOCAL_WORLD_ALIGNED), (6, 1))
        np.testing.assert_allclose(r.oracle.jacobian(row[None])[0], J, atol=1e-12)
        np.testing.assert_allclose(r.jacobian(torch.from_numpy(row[None]))[0].numpy(), J, atol=1e-12)


# ----- an SRDF of other links -------------------------------------------------------------------------


def _srdf(pairs) -> str:
    body = "".join(f'<disable_collisions link1="{a}" link2="{b}" reason="Never"/>' for a, b in pairs)
    return f'<?xml version="1.0"?><robot name="lifter">{body}</robot>'


def test_an_srdf_naming_links_the_robot_lacks_is_warned_or_refused(lifter, tmp_path):
    part = tmp_path / "part.srdf"
    part.write_text(_srdf([("base_link", "l2"), ("panda_link3", "panda_link5")]))
    with pytest.warns(SRDFWarning, match=r"panda_link3, panda_link5"):
        m = collision_model(lifter, srdf=part)
    assert m.excluded.get(("base_link", "l2")) == "srdf"
    other = tmp_path / "other.srdf"
    other.write_text(_srdf([("panda_link0", "panda_link1"), ("panda_link3", "l2")]))
    with pytest.raises(InputError, match=r"panda_link0, panda_link1, panda_link3.*another robot") as e:
        collision_model(lifter, srdf=other)
    assert e.value.argument == "srdf"
    good = tmp_path / "good.srdf"
    good.write_text(_srdf([("base_link", "l2")]))
    with warnings.catch_warnings():
        warnings.simplefilter("error", SRDFWarning)
        collision_model(lifter, srdf=good)


# ----- tool frames that are not leaves ----------------------------------------------------------------

_TOOL_URDF = """<?xml version="1.0"?>
<robot name="toolarm">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="arm_tool_link"/><link name="finger"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.3 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="tool_joint" type="fixed"><parent link="l2"/><child link="arm_tool_link"/><origin xyz="0.2 0 0"/></joint>
  <joint name="finger_joint" type="prismatic"><parent link="arm_tool_link"/><child link="finger"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="1" velocity="1"/></joint>
</robot>
"""


def test_a_tool_frame_that_is_not_a_leaf_is_suggested(tmp_path):
    """One driven leaf (the finger) and a tool frame above it: the finger was taken silently."""
    path = tmp_path / "toolarm.urdf"
    path.write_text(_TOOL_URDF)
    with pytest.warns(batchik.EndFrameWarning, match=r"took 'finger'.*tool frames: arm_tool_link; pass ee="):
        r = batchik.load_robot(path)
    assert r.ee == "finger"
    plain = tmp_path / "plain.urdf"
    plain.write_text(_TOOL_URDF.replace("arm_tool_link", "l3"))  # no name says tool: nothing to choose
    with warnings.catch_warnings():
        warnings.simplefilter("error", batchik.EndFrameWarning)
        assert batchik.load_robot(plain).ee == "finger"
