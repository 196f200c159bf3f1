"""Locked and mimic joints: the variables vs the chain joints, against independent Pinocchio float64
models (the test writes the mimic relation and the locked values into q itself) and finite
differences; the acceptance numbers of issues 10 and 14; errors; the CLI and datasets."""

from __future__ import annotations

import functools
import math
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik import InputError, InputTypeError, URDFError
from batchik.cli import main

from .conftest import robot
from .test_kinematics import _fd_jacobian

ERD = batchik.example_robot_data_dir()
PR2 = ERD / "pr2_description/urdf/pr2.urdf"
TIAGO = ERD / "tiago_description/robots/tiago.urdf"
PENDULUM = ERD / "double_pendulum_description/urdf/double_pendulum.urdf"
ARM = [f"r_{n}_joint" for n in ("shoulder_pan", "shoulder_lift", "upper_arm_roll", "elbow_flex", "forearm_roll",
                                 "wrist_flex", "wrist_roll")]
LEADER = "r_gripper_l_finger_joint"
FOLLOWERS = ("r_gripper_r_finger_joint", "r_gripper_r_finger_tip_joint")


# ----- an independent float64 reference: Pinocchio's own model, q written by the test ----------
class Reference:
    """Pinocchio model of a URDF file; ``pose(values)`` is the ``ee`` pose in ``base`` with the
    joints named in ``values`` set (one angle each; every other joint at neutral)."""

    def __init__(self, path: Path, base: str, ee: str):
        self.model = pin.buildModelFromUrdf(str(path))
        self.data = self.model.createData()
        self.base = self.model.getFrameId(base, pin.BODY)
        self.ee = self.model.getFrameId(ee, pin.BODY)

    def q(self, values: dict[str, float]) -> np.ndarray:
        q = pin.neutral(self.model)
        for name, v in values.items():
            j = self.model.joints[self.model.getJointId(name)]
            if j.nq == 2:
                q[j.idx_q : j.idx_q + 2] = math.cos(v), math.sin(v)
            else:
                q[j.idx_q] = v
        return q

    def pose(self, values: dict[str, float]) -> np.ndarray:
        pin.framesForwardKinematics(self.model, self.data, self.q(values))
        return (self.data.oMf[self.base].inverse() * self.data.oMf[self.ee]).homogeneous

    def jacobian(self, values: dict[str, float]) -> np.ndarray:
        """``(6, nv)`` LOCAL_WORLD_ALIGNED, rotated into base axes (the base does not move)."""
        J = pin.computeFrameJacobian(self.model, self.data, self.q(values), self.ee, pin.LOCAL_WORLD_ALIGNED)
        R = self.data.oMf[self.base].rotation.T
        return np.vstack([R @ J[:3], R @ J[3:]])

    def column(self, name: str) -> int:
        return self.model.joints[self.model.getJointId(name)].idx_v


def errors(T: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    return (float(np.linalg.norm(T[:3, 3] - target[:3, 3])),
            float(np.linalg.norm(pin.log3(target[:3, :3].T @ T[:3, :3]))))


@functools.lru_cache(maxsize=None)
def _urdf_joints(path: Path) -> dict[str, ET.Element]:
    return {j.get("name"): j for j in ET.parse(path).getroot().findall("joint")}


def urdf_joint(path: Path, name: str) -> ET.Element:
    return _urdf_joints(path)[name]


def pr2_values(q: np.ndarray) -> dict[str, float]:
    """The PR2 finger chain's joints for variables ``q`` (7 arm joints + the leader), the mimic
    relation written here from the URDF's own ``<mimic>`` (multiplier 1, offset 0)."""
    values = dict(zip(ARM, q[:7]))
    values[LEADER] = q[7]
    for f in FOLLOWERS:
        m = urdf_joint(PR2, f).find("mimic")
        assert m.get("joint") == LEADER
        values[f] = float(m.get("multiplier", 1)) * q[7] + float(m.get("offset", 0))
    return values


# ----- mimic chains -------------------------------------------------------------------------------
def test_pr2_finger_tip_chain_has_an_off_chain_leader():
    r = robot("pr2_right_finger")
    assert r.chain_joint_names == (*ARM, *FOLLOWERS)
    assert r.joint_names == (*ARM, LEADER)  # the leader sits where its first follower is
    assert {f: m[0] for f, m in r.mimic.items()} == {f: LEADER for f in FOLLOWERS}
    assert not r.chain_is_identity and not r.locked
    # the leader's limits hold both its own and the followers' (all [0, 0.548] in the URDF), exactly
    assert (r.lower64[7], r.upper64[7]) == (0.0, 0.548)
    assert float(r.velocity_limits[7]) == 0.5
    assert "mimic=" in repr(r)


def test_pr2_finger_fk_and_jacobian_match_an_independent_pinocchio_model():
    r = robot("pr2_right_finger")
    ref = Reference(PR2, "torso_lift_link", "r_gripper_r_finger_tip_link")
    q = r.sample(32, generator=11)
    T, J = r.fk(q).numpy(), r.jacobian(q).numpy()
    for k, x in enumerate(q.numpy()):
        values = pr2_values(x)
        np.testing.assert_allclose(T[k], ref.pose(values), atol=1e-12, rtol=0)
        Jr = ref.jacobian(values)
        # chain rule of the mimic relation: the leader's column is the sum of its followers'
        J_expected = np.column_stack([Jr[:, ref.column(n)] for n in ARM]
                                     + [sum(Jr[:, ref.column(f)] for f in FOLLOWERS)])
        np.testing.assert_allclose(J[k], J_expected, atol=1e-12, rtol=0)
    assert np.abs(J[:, :, 7]).max() > 1e-3  # the gripper moves the finger tip
    # and the batchik Jacobian is the derivative of the batchik FK
    torch.testing.assert_close(r.jacobian(q[:8]), _fd_jacobian(r, q[:8]), atol=1e-7, rtol=1e-6)
    # the oracle writes the same relation into its model and reads the leader back
    o = r.oracle
    for x in q[:4].numpy():
        np.testing.assert_allclose(o.to_pinocchio(x), ref.q(pr2_values(x)), atol=1e-15, rtol=0)
        np.testing.assert_allclose(o.from_pinocchio(o.to_pinocchio(x)), x, atol=1e-12)
    np.testing.assert_allclose(o.jacobian(q.numpy()), J, atol=1e-12, rtol=0)


MIMIC3 = """<?xml version="1.0"?>
<robot name="mimic3">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="l4"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.3"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="2"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.4 0 0"/>
    <axis xyz="0 1 0"/><limit lower="{lo2}" upper="0.5" effort="1" velocity="3"/>
    <mimic joint="j1" multiplier="-2" offset="0.1"/></joint>
  <joint name="j3" type="prismatic"><parent link="l2"/><child link="l3"/><origin xyz="0.2 0 0" rpy="0.3 0 0"/>
    <axis xyz="1 0 0"/><limit lower="-0.2" upper="0.3" effort="1" velocity="1"/></joint>
  <joint name="j4" type="revolute"><parent link="l3"/><child link="l4"/><origin xyz="0.1 0.05 0"/>
    <axis xyz="1 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
    <mimic joint="j2" multiplier="0.5" offset="-0.2"/></joint>
</robot>
"""


def test_negative_multipliers_offsets_and_chains_of_mimics(tmp_path):
    (tmp_path / "m.urdf").write_text(MIMIC3.format(lo2="-1"))
    r = batchik.load_robot(tmp_path / "m.urdf", ee="l4", dtype=torch.float64)
    assert r.joint_names == ("j1", "j3") and r.chain_joint_names == ("j1", "j2", "j3", "j4")
    # j4 = 0.5 j2 - 0.2 = 0.5 (-2 j1 + 0.1) - 0.2 = -j1 - 0.15: resolved to the root leader
    assert r.mimic["j2"] == ("j1", -2.0, 0.1)
    assert r.mimic["j4"][:2] == ("j1", -1.0) and math.isclose(r.mimic["j4"][2], -0.15, abs_tol=1e-15)
    # j2 in [-1, 0.5] means j1 in [(0.5 - 0.1) / -2, (-1 - 0.1) / -2] = [-0.2, 0.55]; j4 in [-3, 3]
    # gives j1 in [-2.85, 3.15]; with j1's own [-1, 1]: [-0.2, 0.55]
    assert r.lower64[0] == (0.5 - 0.1) / -2 and r.upper64[0] == (-1 - 0.1) / -2
    assert float(r.velocity_limits[0]) == 1.0  # min(2, 3 / 2, 1 / 1)
    ref = Reference(tmp_path / "m.urdf", "base", "l4")
    q = r.sample(16, generator=0)
    for T, J, (a, b) in zip(r.fk(q).numpy(), r.jacobian(q).numpy(), q.numpy()):
        values = {"j1": a, "j2": -2 * a + 0.1, "j3": b, "j4": 0.5 * (-2 * a + 0.1) - 0.2}
        np.testing.assert_allclose(T, ref.pose(values), atol=1e-12, rtol=0)
        Jr = ref.jacobian(values)
        c = ref.column
        lead = Jr[:, c("j1")] - 2 * Jr[:, c("j2")] - Jr[:, c("j4")]
        np.testing.assert_allclose(J, np.column_stack([lead, Jr[:, c("j3")]]), atol=1e-12, rtol=0)
    torch.testing.assert_close(r.jacobian(q), _fd_jacobian(r, q), atol=1e-7, rtol=1e-6)
    # within the intersected limits, every follower is within its own
    qc = r.expand(r.sample(2000, generator=1))
    assert bool(((qc[:, 1] >= -1 - 1e-15) & (qc[:, 1] <= 0.5 + 1e-15)).all())
    # limits with no value in common are a URDF error
    (tmp_path / "bad.urdf").write_text(MIMIC3.format(lo2="0.45"))  # j2 >= 0.45: j1 <= -0.175, but ...
    text = (tmp_path / "bad.urdf").read_text().replace('lower="-1" upper="1" effort="1" velocity="2"',
                                                       'lower="0" upper="1" effort="1" velocity="2"')
    (tmp_path / "bad.urdf").write_text(text)  # ... j1 >= 0
    with pytest.raises(URDFError, match="j1.*j2"):
        batchik.load_robot(tmp_path / "bad.urdf", ee="l4")
    cyc = MIMIC3.format(lo2="-1").replace('<axis xyz="0 0 1"/>', '<axis xyz="0 0 1"/><mimic joint="j4"/>', 1)
    (tmp_path / "cycle.urdf").write_text(cyc)
    with pytest.raises(URDFError, match="cycle"):
        batchik.load_robot(tmp_path / "cycle.urdf", ee="l4")


# ----- locked joints ------------------------------------------------------------------------------
def test_locked_tiago_equals_the_unlocked_robot_with_the_torso_there():
    full = robot("tiago")
    r = batchik.load_robot("tiago", locked={"torso_lift_joint": 0.15}, dtype=torch.float64)
    assert r.dof == full.dof - 1 == 7 and r.joint_names == full.joint_names[1:]
    assert dict(r.locked) == {"torso_lift_joint": 0.15} and "locked={'torso_lift_joint': 0.15}" in repr(r)
    with pytest.raises(TypeError):
        r.locked["arm_1_joint"] = 0.0  # read-only
    q = r.sample(32, generator=2)
    q_full = torch.cat([torch.full((32, 1), 0.15, dtype=torch.float64), q], 1)
    torch.testing.assert_close(r.fk(q), full.fk(q_full), atol=0, rtol=0)
    torch.testing.assert_close(r.jacobian(q), full.jacobian(q_full)[:, :, 1:], atol=1e-15, rtol=0)
    # locking more adds to the set; the same lock again is no change
    r2 = r.lock({"arm_1_joint": 0.3})
    assert dict(r2.locked) == {"torso_lift_joint": 0.15, "arm_1_joint": 0.3} and r2.dof == 6
    assert r.lock({"torso_lift_joint": 0.15}) is r and r.lock({}) is r
    torch.testing.assert_close(r2.fk(q[:, 1:]), full.fk(torch.cat([q_full[:, :1], torch.full((32, 1), 0.3,
                               dtype=torch.float64), q_full[:, 2:]], 1)), atol=0, rtol=0)
    # dtype and device conversions keep the locks (float32 from the float64 originals)
    r32 = r.to(torch.float32)
    assert r32.dof == 7 and dict(r32.locked) == dict(r.locked) and r32.chain_map.dtype == torch.float32
    assert r32.to(torch.float64).chain_offset[0].item() == 0.15
    # the oracle writes the exact float64 value
    o = r.oracle
    j = o.model.joints[o.model.getJointId("torso_lift_joint")]
    assert o.to_pinocchio(q[0].numpy())[j.idx_q] == 0.15


def test_nothing_locked_or_mimicked_keeps_the_fast_path():
    r = robot("panda")
    assert r.chain_is_identity and r.chain_joint_names == r.joint_names
    q = r.sample(4, generator=0)
    assert r.expand(q) is q
    torch.testing.assert_close(r.chain_map, torch.eye(7, dtype=torch.float64), atol=0, rtol=0)
    res = batchik.solve(r, r.fk(q), generator=0)
    assert res.locked == {} and res.joint_names == r.joint_names and "locked" not in repr(r)


@pytest.mark.parametrize(
    "locked, exc, message",
    [
        ({"torso_lift_jiont": 0.1}, InputError, r"locked: 'torso_lift_jiont' is not a joint variable.*close names: "
                                                r"torso_lift_joint.*variables: torso_lift_joint, arm_1_joint"),
        ({"torso_lift_joint": 0.9}, InputError, r"locked: 'torso_lift_joint' = 0.9 is outside its limits \[0.0, 0.35\]"),
        ({"torso_lift_joint": float("nan")}, InputError, r"locked: 'torso_lift_joint': expected a finite number"),
        ({"torso_lift_joint": math.inf}, InputError, r"locked: 'torso_lift_joint': expected a finite number"),
        ({"torso_lift_joint": "0.1"}, InputTypeError, r"locked: 'torso_lift_joint': expected a finite number"),
        ({"torso_lift_joint": True}, InputTypeError, r"locked: 'torso_lift_joint'"),
        ({3: 0.1}, InputTypeError, r"locked: joint names must be str, got 3"),
        ([("torso_lift_joint", 0.1)], InputTypeError, r"locked: expected a mapping"),
        ({n: 0.0 for n in ["torso_lift_joint"] + [f"arm_{i}_joint" for i in range(1, 8)]}, InputError,
         r"locked: locks every variable"),
    ],
)
def test_bad_locks_are_refused_naming_locked(locked, exc, message):
    with pytest.raises(exc, match=message) as info:
        robot("tiago").lock(locked)
    assert info.value.argument == "locked"


def test_a_follower_cannot_be_locked_and_a_lock_cannot_move():
    with pytest.raises(InputError, match=r"locked: 'r_gripper_r_finger_tip_joint' is a mimic joint following "
                                         r"'r_gripper_l_finger_joint'; lock the leader: lock "
                                         r"'r_gripper_l_finger_joint' instead") as info:
        robot("pr2_right_finger").lock({"r_gripper_r_finger_tip_joint": 0.1})
    assert info.value.argument == "locked"
    r = robot("tiago").lock({"torso_lift_joint": 0.15})
    with pytest.raises(InputError, match="already locked at 0.15"):
        r.lock({"torso_lift_joint": 0.2})
    # locking the leader turns its followers into constants
    p = robot("pr2_right_finger").lock({LEADER: 0.2})
    assert p.dof == 7 and p.joint_names == tuple(ARM)
    ref = Reference(PR2, "torso_lift_link", "r_gripper_r_finger_tip_link")
    x = p.sample(1, generator=0)[0].numpy()
    np.testing.assert_allclose(p.fk(torch.as_tensor(x)).numpy(), ref.pose(pr2_values(np.r_[x, 0.2])), atol=1e-12)


def test_zero_range_joints_are_locked_and_float32_targets_succeed(tmp_path):
    # example-robot-data's double pendulum: both joints have lower == upper == 0, nothing is left to solve
    with pytest.raises(URDFError, match="every movable joint.*zero range.*joint1 = 0.0, joint2 = 0.0"):
        batchik.load_robot(PENDULUM)
    # one zero-range joint at a value float32 cannot hold (float32(0.3) is outside [0.3, 0.3])
    text = PENDULUM.read_text().replace('lower="0"\n      upper="0"', 'lower="0.3"\n      upper="0.3"', 1)
    text = text.replace('lower="0"\n      upper="0"', 'lower="-3"\n      upper="3"', 1)
    (tmp_path / "pendulum.urdf").write_text(text)
    r = batchik.load_robot(tmp_path / "pendulum.urdf")
    assert r.dof == 1 and r.joint_names == ("joint2",) and dict(r.locked) == {"joint1": 0.3}
    assert "locked={'joint1': 0.3}" in repr(r)
    ref = Reference(tmp_path / "pendulum.urdf", "base_link", "link2")
    q2 = np.random.default_rng(0).uniform(-3, 3, 64)
    T = np.stack([ref.pose({"joint1": 0.3, "joint2": a}) for a in q2])
    res = batchik.solve(r, torch.as_tensor(T), generator=0)
    assert res.locked == {"joint1": 0.3} and res.joint_names == ("joint2",)
    assert res.success_rate == 1.0, res.summary()
    for Tk, qk in zip(T, res.q.double().numpy()):
        pe, re = errors(ref.pose({"joint1": 0.3, "joint2": qk[0]}), Tk)
        assert pe <= 1e-5 and re <= 1e-4


# ----- acceptance (issue 10 items 4-5, issue 14 item 5) ---------------------------------------------
N_ACCEPT = 400


def test_acceptance_tiago_with_the_torso_locked():
    """400 targets reachable with the torso at 0.15, float32, default settings: >= 99.5% at
    1e-5 m / 1e-4 rad, judged by the test's own Pinocchio model; no false success; the torso never moves."""
    full = robot("tiago", torch.float32)
    q = full.sample(N_ACCEPT, generator=123)
    q[:, 0] = 0.15
    ref = Reference(TIAGO, "base_footprint", "arm_tool_link")
    names = full.joint_names
    T = np.stack([ref.pose({**dict(zip(names, x)), "torso_lift_joint": 0.15}) for x in q.double().numpy()])
    t0 = time.perf_counter()
    res = batchik.solve(full, torch.as_tensor(T), generator=0, locked={"torso_lift_joint": 0.15})
    wall = time.perf_counter() - t0
    assert res.q.shape == (N_ACCEPT, 7) and res.q.dtype == torch.float32
    assert res.locked == {"torso_lift_joint": 0.15} and res.joint_names == names[1:]
    lo, hi = np.array(full.lower64[1:]), np.array(full.upper64[1:])
    ok = np.empty(N_ACCEPT, dtype=bool)
    for k, x in enumerate(res.q.double().numpy()):
        pe, re = errors(ref.pose({**dict(zip(names[1:], x)), "torso_lift_joint": 0.15}), T[k])
        ok[k] = pe <= 1e-5 and re <= 1e-4 and bool(np.all((x >= lo) & (x <= hi)))
    assert not (res.success.numpy() & ~ok).any(), "a success claim the independent check refutes"
    assert ok.mean() >= 0.995, (ok.mean(), res.summary())
    print(f"tiago torso locked: {100 * ok.mean():.2f}% of {N_ACCEPT} in {wall:.2f} s")


def test_acceptance_pr2_right_finger_tip():
    """400 reachable targets of the finger-tip chain (two mimic joints following an off-chain
    leader), float32, default settings: >= 99.5%, judged with the mimic relation written by the
    test; the leader's and the followers' own URDF limits hold."""
    r = robot("pr2_right_finger", torch.float32)
    ref = Reference(PR2, "torso_lift_link", "r_gripper_r_finger_tip_link")
    q = r.sample(N_ACCEPT, generator=321).double().numpy()
    T = np.stack([ref.pose(pr2_values(x)) for x in q])
    t0 = time.perf_counter()
    res = batchik.solve(r, torch.as_tensor(T), generator=0)
    wall = time.perf_counter() - t0
    limits = {}
    for name in (*ARM, LEADER, *FOLLOWERS):
        lim = urdf_joint(PR2, name).find("limit")
        cont = urdf_joint(PR2, name).get("type") == "continuous"
        limits[name] = (-math.inf, math.inf) if cont else (float(lim.get("lower")), float(lim.get("upper")))
    ok = np.empty(N_ACCEPT, dtype=bool)
    for k, x in enumerate(res.q.double().numpy()):
        values = pr2_values(x)
        pe, re = errors(ref.pose(values), T[k])
        inside = all(limits[n][0] <= v <= limits[n][1] for n, v in values.items())
        ok[k] = pe <= 1e-5 and re <= 1e-4 and inside
    assert not (res.success.numpy() & ~ok).any(), "a success claim the independent check refutes"
    assert ok.mean() >= 0.995, (ok.mean(), res.summary())
    print(f"pr2 right finger tip: {100 * ok.mean():.2f}% of {N_ACCEPT} in {wall:.2f} s")


# ----- the command line and datasets -----------------------------------------------------------------
def test_cli_lock_round_trip(tmp_path, capsys):
    full = robot("tiago", torch.float32)
    q = full.sample(20, generator=5)
    q[:, 0] = 0.15
    np.save(tmp_path / "T.npy", full.fk(q).double().numpy())
    args = ["solve", "--robot", "tiago", "--targets", str(tmp_path / "T.npy"), "--out", str(tmp_path / "S.npz"),
            "--lock", "torso_lift_joint=0.15", "--lock", "arm_1_joint=" + repr(float(q[0, 1]))]
    # arm_1 locked at the first target's value: only that target stays reachable for sure
    assert main(args[:-2]) == 0
    S = np.load(tmp_path / "S.npz")
    assert list(S["locked_names"]) == ["torso_lift_joint"] and list(S["locked_values"]) == [0.15]
    assert list(S["joint_names"]) == list(full.joint_names[1:]) and S["q"].shape == (20, 7)
    assert S["success"].mean() >= 0.95
    assert main(args) == 0
    S = np.load(tmp_path / "S.npz")
    assert list(S["locked_names"]) == ["torso_lift_joint", "arm_1_joint"] and S["q"].shape == (20, 6)
    assert bool(S["success"][0])
    capsys.readouterr()
    for bad, message in [("torso_lift_joint", "--lock: expected NAME=VALUE"), ("=0.1", "--lock: expected NAME=VALUE"),
                         ("torso_lift_joint=abc", "--lock: expected NAME=VALUE"),
                         ("torso=0.1", "--lock: 'torso' is not a joint variable"),
                         ("torso_lift_joint=2", "--lock: 'torso_lift_joint' = 2.0 is outside its limits")]:
        assert main(["demo", "--robot", "tiago", "--n", "4", "--lock", bad]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("batchik: error: ") and message in err and "\n" not in err, err


def test_cli_robots_shows_the_mimic_joints(capsys):
    assert main(["robots"]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("pr2_right_finger"))
    assert "mimic: r_gripper_r_finger_joint, r_gripper_r_finger_tip_joint follow r_gripper_l_finger_joint" in line


def test_datasets_record_the_locks_and_refuse_a_resume_with_others(tmp_path):
    kw = dict(shard_size=12, batch_size=12, seeds_per_target=4, seed=3, workers=1, progress="none")
    info = batchik.generate_dataset("tiago", 12, tmp_path / "ds", locked={"torso_lift_joint": 0.15}, **kw)
    assert info.settings.locked == {"torso_lift_joint": 0.15} and len(info.settings.joint_names) == 7
    m = batchik.datasets.read_manifest(tmp_path / "ds")
    assert m.settings.locked == {"torso_lift_joint": 0.15}
    assert info.success_rate >= 11 / 12
    assert batchik.verify_dataset(tmp_path / "ds").ok
    again = batchik.generate_dataset(robot("tiago", torch.float32).lock({"torso_lift_joint": 0.15}), 12,
                                     tmp_path / "ds", **kw)  # the robot carries the lock: same dataset
    assert again.shards_kept == 1 and again.shards_written == 0
    with pytest.raises(batchik.DatasetError, match="locked.torso_lift_joint: 0.15 != 0.2"):
        batchik.generate_dataset("tiago", 12, tmp_path / "ds", locked={"torso_lift_joint": 0.2}, **kw)


def test_cli_dataset_lock_is_recorded(tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["dataset", "--robot", "tiago", "--n", "6", "--out", str(out), "--shard-size", "6", "--batch-size", "6",
            "--seeds", "2", "--workers", "1", "--progress", "none", "--lock", "torso_lift_joint=0.15"]
    assert main(args) == 0
    assert "locked     torso_lift_joint=0.15" in capsys.readouterr().out
    st = batchik.datasets.read_manifest(out).settings
    assert st.locked == {"torso_lift_joint": 0.15} and "torso_lift_joint" not in st.joint_names
    assert main(args[:-2]) == 2  # the same directory without the lock: refused
    assert "locked.torso_lift_joint: 0.15 != None" in capsys.readouterr().err
