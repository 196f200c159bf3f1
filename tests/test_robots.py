"""Robot loading: bundled names, URDF chains, limits, sampling, clear errors."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

import batchik
from batchik import FrameNotFoundError, InputError, InputTypeError, UnknownRobotError, UnsupportedJointError, URDFError

from .conftest import robot

DATA = Path(__file__).parent / "data"

EXPECTED_DOF = {
    "panda": 7, "ur3": 6, "ur5": 6, "ur10": 6, "xarm7": 7, "kinova": 6, "z1": 6, "so100": 5, "so101": 5,
    "talos_left_arm": 7, "tiago_arm": 7, "tiago": 8, "baxter_left_arm": 7, "baxter_right_arm": 7,
    "pr2_right_finger": 8,
}
FINGER_ROBOTS = {"pr2_right_finger"}  # the point of these chains is the gripper


def test_every_bundled_robot_loads_with_its_arm_joints(robot_name):
    r = robot(robot_name)
    assert r.dof == EXPECTED_DOF[robot_name]
    assert len(r.joint_names) == len(set(r.joint_names)) == r.dof
    assert r.lower.shape == r.upper.shape == (r.dof,)
    assert bool((r.lower <= r.upper).all())
    # grippers, fingers, heads and the other arm are not variables
    words = ("head", "wheel") if robot_name in FINGER_ROBOTS else ("finger", "gripper", "jaw", "head", "hand_", "wheel")
    for word in words:
        assert not any(word in n for n in r.joint_names), r.joint_names


def test_requested_arms_are_bundled():
    names = set(batchik.bundled_names())
    for n in ["panda", "ur3", "ur5", "ur10", "xarm7", "kinova", "z1", "so100", "so101", "talos_left_arm",
              "tiago_arm", "baxter_left_arm", "baxter_right_arm"]:
        assert n in names


def test_continuous_joints_are_unbounded_one_angle_each():
    r = robot("kinova")
    cont = [t == "continuous" for t in r.joint_types]
    assert sum(cont) == 3
    assert all(math.isinf(lo) for lo, c in zip(r.lower.tolist(), cont) if c)
    q = r.sample(1000, generator=0)
    assert bool((q[:, r.continuous].abs() <= math.pi).all())


def test_trees_pick_the_right_chain():
    left, right = robot("baxter_left_arm"), robot("baxter_right_arm")
    assert all(n.startswith("left_") for n in left.joint_names)
    assert all(n.startswith("right_") for n in right.joint_names)
    talos = robot("talos_left_arm")
    assert talos.joint_names == tuple(f"arm_left_{i}_joint" for i in range(1, 8))
    tiago = robot("tiago")
    assert tiago.joint_types[0] == "prismatic" and tiago.joint_names[0] == "torso_lift_joint"


def test_ee_and_base_overrides():
    r = batchik.load_robot("panda", ee="panda_link7")
    assert r.ee == "panda_link7" and r.dof == 7
    r = batchik.load_robot("panda", ee="panda_link4", base="panda_link2")
    assert r.joint_names == ("panda_joint3", "panda_joint4")
    talos = batchik.load_robot("talos_left_arm", base="base_link")
    assert talos.joint_names[:2] == ("torso_1_joint", "torso_2_joint") and talos.dof == 9


def test_load_any_urdf_with_every_joint_type():
    r = batchik.load_robot(DATA / "mixed.urdf", ee="tool", dtype=torch.float64)
    assert r.joint_names == ("lift", "yaw", "pitch", "elbow", "wrist")
    assert r.joint_types == ("prismatic", "continuous", "revolute", "revolute", "revolute")
    assert r.name == "mixed" and r.base == "base"


def test_dtype_and_device_follow_the_arguments():
    r = batchik.load_robot("ur5", dtype=torch.float64, device="cpu")
    assert r.lower.dtype == torch.float64 and r.constants.frames.dtype == torch.float64
    r32 = r.to(dtype=torch.float32)
    assert r32.dtype == torch.float32 and r32.upper.dtype == torch.float32
    with pytest.raises(InputTypeError, match="dtype"):
        batchik.load_robot("ur5", dtype=torch.int32)


def test_sample_is_reproducible_and_inside_limits(robot_name):
    r = robot(robot_name)
    a, b = r.sample(500, generator=7), r.sample(500, generator=7)
    assert torch.equal(a, b)
    assert bool(r.within_limits(a).all())
    assert not torch.equal(a, r.sample(500, generator=8))
    assert bool(r.within_limits(r.neutral()).all())


def test_unknown_robot_lists_close_names():
    with pytest.raises(UnknownRobotError, match="pandaa.*did you mean panda") as info:
        batchik.load_robot("pandaa")
    assert isinstance(info.value, ValueError)


def test_unknown_frame_lists_close_names():
    with pytest.raises(FrameNotFoundError, match="ee: no link named 'panda_hnd'.*panda_hand") as info:
        batchik.load_robot("panda", ee="panda_hnd")
    assert "panda_hand" in info.value.available


def test_base_must_be_an_ancestor_of_ee():
    with pytest.raises(URDFError, match="not an ancestor"):
        batchik.load_robot("baxter_left_arm", base="right_arm_mount")


def test_missing_and_malformed_urdf_files():
    with pytest.raises(URDFError, match="does not exist"):
        batchik.load_robot(DATA / "nope.urdf")
    with pytest.raises(URDFError, match="cannot parse"):
        batchik.load_robot(DATA / "malformed.urdf")


def test_closed_loops_are_refused_and_mimic_joints_follow_their_leader():
    with pytest.raises(URDFError, match="closed kinematic loop"):
        batchik.load_robot(DATA / "loop.urdf", ee="c")
    r = batchik.load_robot(DATA / "mimic.urdf", ee="l2")  # j2 mimics j1: one variable
    assert r.joint_names == ("j1",) and r.chain_joint_names == ("j1", "j2")
    assert dict(r.mimic) == {"j2": ("j1", 1.0, 0.0)}
    # a mimic joint outside the chain is no concern (the Panda's second finger mimics the first)
    assert batchik.load_robot("panda").dof == 7


def test_planar_joints_are_refused(tmp_path):
    text = (DATA / "mimic.urdf").read_text().replace('type="revolute"', 'type="planar"', 1)
    (tmp_path / "planar.urdf").write_text(text)
    with pytest.raises(UnsupportedJointError, match="planar"):
        batchik.load_robot(tmp_path / "planar.urdf", ee="l2")


def test_sample_rejects_bad_arguments():
    r = robot("ur5")
    with pytest.raises(InputError, match="n:"):
        r.sample(-1)
    with pytest.raises(InputTypeError, match="generator"):
        r.sample(3, generator="seed")


def test_converting_a_float32_robot_loses_nothing():
    r32 = batchik.load_robot("ur5")
    r64 = r32.to(torch.float64)
    direct = robot("ur5")
    torch.testing.assert_close(r64.constants.frames, direct.constants.frames, atol=0, rtol=0)
    torch.testing.assert_close(r64.upper, direct.upper, atol=0, rtol=0)
    q = direct.sample(8, generator=0)
    torch.testing.assert_close(r64.chain.forward_kinematics(q).get_matrix(), direct.fk(q), atol=1e-15, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_robot_keeps_everything_on_the_device():
    r = batchik.load_robot("panda", device="cuda")
    q = r.sample(64, generator=0)
    assert q.device.type == "cuda" and r.fk(q).device.type == "cuda"
    res = batchik.solve(r, r.fk(q), generator=0)
    assert res.q.device.type == "cuda" and res.success.device.type == "cuda"
    assert res.success_rate >= 0.98
    with pytest.raises(InputTypeError, match="device"):
        r.fk(q.cpu())
    with pytest.raises(InputTypeError, match="generator"):
        r.sample(4, generator=torch.Generator())  # a CPU generator for a CUDA robot


def test_devices_are_canonical_and_checked():
    r = batchik.load_robot("ur5", device="cpu:0")
    assert r.fk(r.sample(2, generator=0)).shape == (2, 4, 4)  # 'cpu:0' and 'cpu' are one device
    with pytest.raises(InputTypeError, match="device"):
        batchik.load_robot("ur5", device="nonsense")
    if not torch.cuda.is_available():
        with pytest.raises(InputTypeError, match="device: 'cuda'"):
            batchik.load_robot("ur5", device="cuda")


def test_duplicate_names_and_bad_frame_arguments_are_refused(tmp_path):
    text = (DATA / "mimic.urdf").read_text().replace('name="l2"', 'name="l1"')
    (tmp_path / "dup.urdf").write_text(text)
    with pytest.raises(URDFError, match="duplicate link names"):
        batchik.load_robot(tmp_path / "dup.urdf")
    with pytest.raises(InputTypeError, match="base"):
        batchik.load_robot("panda", base=5)
    with pytest.raises(InputTypeError, match="ee"):
        batchik.load_robot("panda", ee="")


def test_a_urdf_with_several_driven_leaves_and_no_ee_warns_listing_them(tmp_path):
    import warnings

    with pytest.warns(batchik.EndFrameWarning, match=r"ee: not given; took 'tool', the deepest of the 2 leaf "
                      r"links that joints move \(side, tool\); pass ee="):
        r = batchik.load_robot(DATA / "mixed.urdf")
    assert r.ee == "tool"
    # one driven leaf and an undriven one (fixed to the base): nothing to choose
    xml = (DATA / "mixed.urdf").read_text().replace('<joint name="side_joint" type="revolute">',
                                                    '<joint name="side_joint" type="fixed">')
    xml = xml.replace('<parent link="l1"/><child link="side"/>', '<parent link="base"/><child link="side"/>')
    (tmp_path / "one_leaf.urdf").write_text(xml)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        batchik.load_robot(DATA / "mixed.urdf", ee="tool")  # chosen: no warning
        assert batchik.load_robot(tmp_path / "one_leaf.urdf").ee == "tool"


def test_loading_again_and_again_does_not_grow_memory():
    """pytorch-kinematics' lru_caches on Chain methods kept every loaded chain alive (~45 KB per
    load_robot, up to 128 of them)."""
    import gc
    import tracemalloc

    for _ in range(3):
        batchik.load_robot("ur5")
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(50):
            batchik.load_robot("ur5")
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert grown < 300_000, f"{grown / 50 / 1024:.1f} KB per load"
