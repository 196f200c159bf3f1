"""Checks of the whole-body reference (tests/wholebody_reference.py) itself, against yourdfpy's
FK composed from the URDF text (meshes not loaded) and against SE(3) identities. batchik is not
used here."""

from __future__ import annotations

import math
import os
import site
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import wholebody_reference as wb  # noqa: E402

yourdfpy = pytest.importorskip("yourdfpy")


@lru_cache(maxsize=1)
def robots_dir() -> Path:
    rel = Path("cmeel.prefix") / "share" / "example-robot-data" / "robots"
    env = os.environ.get("EXAMPLE_ROBOT_DATA_DIR")
    for c in ([Path(env)] if env else []) + [Path(r) / rel for r in [*site.getsitepackages(), *sys.path] if r]:
        if (c / "panda_description").is_dir():
            return c
    pytest.skip("example-robot-data is not installed")


def urdf(rel: str) -> Path:
    return robots_dir() / rel


TALOS = "talos_data/robots/talos_reduced.urdf"
TALOS_FRAMES = ["gripper_left_base_link", "gripper_right_base_link", "left_sole_link", "right_sole_link"]
TALOS_JOINTS = (
    ["torso_1_joint", "torso_2_joint"]
    + [f"arm_left_{i}_joint" for i in range(1, 8)]
    + [f"arm_right_{i}_joint" for i in range(1, 8)]
    + [f"leg_left_{i}_joint" for i in range(1, 7)]
    + [f"leg_right_{i}_joint" for i in range(1, 7)]
)
PANDA = "panda_description/urdf/panda.urdf"
PANDA_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
KINOVA = "kinova_description/robots/kinova.urdf"  # joints 1, 4, 6 are continuous
KINOVA_JOINTS = [f"j2s6s200_joint_{i}" for i in range(1, 7)]
BAXTER = "baxter_description/urdf/baxter.urdf"  # l_gripper_r_finger_joint mimics l_gripper_l_finger_joint (x -1)
BAXTER_JOINTS = [f"{s}_{j}" for s in ("left", "right") for j in ("s0", "s1", "e0", "e1", "w0", "w1", "w2")]
ALLEGRO = "allegro_hand_description/urdf/allegro_right_hand.urdf"
ALLEGRO_FRAMES = ["link_3.0_tip", "link_7.0_tip", "link_11.0_tip", "link_15.0_tip"]
ALLEGRO_JOINTS = [f"joint_{i}.0" for i in range(16)]

FIXED_CASES = {
    "panda": (PANDA, ["panda_hand_tcp", "panda_link4"], PANDA_JOINTS),
    "kinova": (KINOVA, ["j2s6s200_end_effector"], KINOVA_JOINTS),
    "baxter": (BAXTER, ["left_gripper", "right_gripper", "l_gripper_r_finger"],
               BAXTER_JOINTS + ["l_gripper_l_finger_joint"]),
    "allegro": (ALLEGRO, ALLEGRO_FRAMES, ALLEGRO_JOINTS),
}


@lru_cache(maxsize=None)
def ydf(rel: str):
    return yourdfpy.URDF.load(str(urdf(rel)), load_meshes=False, build_scene_graph=True)


def ydf_poses(rel, frames, joint_names, q):
    """(N, F, 4, 4) poses in the URDF's root link frame from yourdfpy (its own mimic handling)."""
    u = ydf(rel)
    out = np.empty((len(q), len(frames), 4, 4))
    for i, qi in enumerate(q):
        cfg = {name: 0.0 for name in u.actuated_joint_names}
        cfg.update({name: float(v) for name, v in zip(joint_names, qi)})
        u.update_cfg(cfg)
        for k, f in enumerate(frames):
            out[i, k] = u.get_transform(f, u.base_link)
    return out


def xyzquat_to_h(b):
    return pin.XYZQUATToSE3(np.asarray(b, dtype=np.float64)).homogeneous


@pytest.mark.parametrize("name", list(FIXED_CASES))
def test_fixed_base_matches_yourdfpy(name):
    rel, frames, joints = FIXED_CASES[name]
    q, base, targets = wb.reachable_targets(urdf(rel), False, frames, joints, 12, seed=3)
    assert base is None and targets.shape == (12, len(frames), 4, 4)
    if name == "kinova":  # continuous joints outside [-pi, pi] too
        q[:, [0, 3, 5]] += np.array([2 * math.pi, -4 * math.pi, 5.0])
        targets = wb.frame_poses(urdf(rel), False, frames, joints, q, None)
    np.testing.assert_allclose(targets, ydf_poses(rel, frames, joints, q), rtol=0, atol=1e-12)


def test_fixed_base_root_link_is_identity():
    T = wb.frame_poses(urdf(PANDA), False, ["panda_link0"], PANDA_JOINTS, np.full((2, 7), 0.3), None)
    assert np.array_equal(T, np.broadcast_to(np.eye(4), T.shape))
    assert ydf(PANDA).base_link == "panda_link0"


def test_floating_talos_matches_yourdfpy():
    q, base, targets = wb.reachable_targets(urdf(TALOS), True, TALOS_FRAMES, TALOS_JOINTS, 8, seed=1)
    local = ydf_poses(TALOS, TALOS_FRAMES, TALOS_JOINTS, q)  # in base_link
    oMb = np.stack([xyzquat_to_h(b) for b in base])
    np.testing.assert_allclose(targets, oMb[:, None] @ local, rtol=0, atol=1e-12)
    root = wb.frame_poses(urdf(TALOS), True, ["base_link"], TALOS_JOINTS, q, base)[:, 0]
    np.testing.assert_allclose(root, oMb, rtol=0, atol=1e-14)


def test_floating_base_motion_left_multiplies():
    q, base, targets = wb.reachable_targets(urdf(TALOS), True, TALOS_FRAMES, TALOS_JOINTS, 6, seed=2)
    rng = np.random.default_rng(7)
    M = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))
    moved = np.stack([pin.SE3ToXYZQUAT(M * pin.XYZQUATToSE3(b)) for b in base])
    T = wb.frame_poses(urdf(TALOS), True, TALOS_FRAMES, TALOS_JOINTS, q, moved)
    np.testing.assert_allclose(T, M.homogeneous @ targets, rtol=0, atol=1e-12)


def test_base_pose_none_is_identity():
    q, _, _ = wb.reachable_targets(urdf(TALOS), True, TALOS_FRAMES, TALOS_JOINTS, 3, seed=4)
    ident = np.tile([0, 0, 0, 0, 0, 0, 1.0], (3, 1))
    np.testing.assert_array_equal(wb.frame_poses(urdf(TALOS), True, TALOS_FRAMES, TALOS_JOINTS, q, None),
                                  wb.frame_poses(urdf(TALOS), True, TALOS_FRAMES, TALOS_JOINTS, q, ident))


@pytest.mark.parametrize("case", ["talos", "allegro"])
def test_errors_zero_on_own_targets_and_grow_as_perturbed(case):
    if case == "talos":
        rel, floating, frames, joints = TALOS, True, TALOS_FRAMES, TALOS_JOINTS
    else:
        rel, floating, frames, joints = ALLEGRO, False, ALLEGRO_FRAMES, ALLEGRO_JOINTS
    n, F = 5, len(frames)
    q, base, targets = wb.reachable_targets(urdf(rel), floating, frames, joints, n, seed=5)
    pos, rot = wb.reference_errors(urdf(rel), floating, frames, joints, q, base, targets)
    assert pos.shape == rot.shape == (n, F)
    assert pos.max() < 1e-12 and rot.max() < 1e-7  # log3 of I: sqrt of rounding
    rng = np.random.default_rng(11)
    # +1 cm along a random direction on every frame's target
    d = rng.normal(size=(n, F, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    moved = targets.copy()
    moved[..., :3, 3] += 0.01 * d
    pos, rot = wb.reference_errors(urdf(rel), floating, frames, joints, q, base, moved)
    np.testing.assert_allclose(pos, 0.01, rtol=0, atol=1e-12)
    assert rot.max() < 1e-7
    # rotation by 0.1 rad about a random axis, on the right for even frames, on the left for odd ones
    a = rng.normal(size=(n, F, 3))
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    turned = targets.copy()
    for i in range(n):
        for k in range(F):
            Rd = pin.exp3(0.1 * a[i, k])
            R = targets[i, k, :3, :3]
            turned[i, k, :3, :3] = R @ Rd if k % 2 == 0 else Rd @ R
    pos, rot = wb.reference_errors(urdf(rel), floating, frames, joints, q, base, turned)
    assert pos.max() < 1e-15
    np.testing.assert_allclose(rot, 0.1, rtol=0, atol=1e-12)
    # only one frame perturbed: the others stay at zero
    one = targets.copy()
    one[:, 1, 2, 3] -= 0.03
    pos, _ = wb.reference_errors(urdf(rel), floating, frames, joints, q, base, one)
    np.testing.assert_allclose(pos[:, 1], 0.03, rtol=0, atol=1e-12)
    assert np.delete(pos, 1, axis=1).max() < 1e-12


def test_within_limits_exact_bounds_and_continuous():
    model = wb.reference_model(urdf(PANDA), False)
    lo = np.array([model.lowerPositionLimit[model.joints[model.getJointId(j)].idx_q] for j in PANDA_JOINTS])
    hi = np.array([model.upperPositionLimit[model.joints[model.getJointId(j)].idx_q] for j in PANDA_JOINTS])
    q = np.stack([lo, hi, (lo + hi) / 2, lo, hi])
    q[3, 2] = np.nextafter(lo[2], -np.inf)
    q[4, 6] = np.nextafter(hi[6], np.inf)
    assert wb.within_limits(urdf(PANDA), False, PANDA_JOINTS, q).tolist() == [True, True, True, False, False]
    q, _, _ = wb.reachable_targets(urdf(TALOS), True, TALOS_FRAMES, TALOS_JOINTS, 50, seed=6)
    assert wb.within_limits(urdf(TALOS), True, TALOS_JOINTS, q).all()
    qk = np.full((2, 6), 3.0)  # inside the revolute joints 2, 3, 5 ([0.82, 5.46], [0.33, 5.95], [0.52, 5.76])
    qk[0, [0, 3, 5]] = [10.0, -20.0, 100.0]  # continuous: always inside
    qk[1, 1] = 10.0  # joint 2 is revolute and limited
    assert wb.within_limits(urdf(KINOVA), False, KINOVA_JOINTS, qk).tolist() == [True, False]


def test_reachable_targets_sampling():
    q, base, T = wb.reachable_targets(urdf(TALOS), True, TALOS_FRAMES, TALOS_JOINTS, 200, seed=9, base_box=0.3)
    q2, base2, T2 = wb.reachable_targets(urdf(TALOS), True, TALOS_FRAMES, TALOS_JOINTS, 200, seed=9, base_box=0.3)
    assert np.array_equal(q, q2) and np.array_equal(base, base2) and np.array_equal(T, T2)
    assert q.shape == (200, 28) and base.shape == (200, 7) and T.shape == (200, 4, 4, 4)
    assert np.abs(base[:, :3]).max() <= 0.3
    np.testing.assert_allclose(np.linalg.norm(base[:, 3:], axis=1), 1.0, atol=1e-15)
    assert (base[:, 6] >= 0).all()
    other = wb.reachable_targets(urdf(TALOS), True, TALOS_FRAMES, TALOS_JOINTS, 200, seed=10)[0]
    assert not np.array_equal(q, other)
    qk = wb.reachable_targets(urdf(KINOVA), False, ["j2s6s200_end_effector"], KINOVA_JOINTS, 200)[0]
    assert np.abs(qk[:, [0, 3, 5]]).max() <= math.pi and np.abs(qk[:, [0, 3, 5]]).max() > 2.5


def test_to_pinocchio_q_layout():
    model = wb.reference_model(urdf(KINOVA), False)
    x = wb.to_pinocchio_q(model, ["j2s6s200_joint_1", "j2s6s200_joint_2"], np.array([0.5, 0.7]), None)
    j1 = model.joints[model.getJointId("j2s6s200_joint_1")]
    j2 = model.joints[model.getJointId("j2s6s200_joint_2")]
    assert j1.nq == 2 and j2.nq == 1
    assert x[j1.idx_q] == math.cos(0.5) and x[j1.idx_q + 1] == math.sin(0.5) and x[j2.idx_q] == 0.7
    rest = np.ones(model.nq, dtype=bool)
    rest[[j1.idx_q, j1.idx_q + 1, j2.idx_q]] = False
    np.testing.assert_array_equal(x[rest], pin.neutral(model)[rest])
    # mimic follower written from its leader (baxter: multiplier -1)
    model = wb.reference_model(urdf(BAXTER), False)
    x = wb.to_pinocchio_q(model, ["l_gripper_l_finger_joint"], np.array([0.015]), None)
    assert x[model.joints[model.getJointId("l_gripper_r_finger_joint")].idx_q] == -0.015
    # floating: base pose in q[:7]
    model = wb.reference_model(urdf(TALOS), True)
    b = np.array([0.1, -0.2, 0.3, 0.0, 0.0, math.sin(0.2), math.cos(0.2)])
    x = wb.to_pinocchio_q(model, ["torso_1_joint"], np.array([0.25]), b)
    np.testing.assert_array_equal(x[:7], b)
    assert x[model.joints[model.getJointId("torso_1_joint")].idx_q] == 0.25


def test_refusals():
    with pytest.raises(ValueError, match="no_such_joint"):
        wb.frame_poses(urdf(PANDA), False, ["panda_hand_tcp"], PANDA_JOINTS[:6] + ["no_such_joint"],
                       np.zeros((1, 7)), None)
    with pytest.raises(ValueError, match="no_such_joint"):
        wb.within_limits(urdf(PANDA), False, ["no_such_joint"], np.zeros((1, 1)))
    with pytest.raises(ValueError, match="no_such_frame"):
        wb.frame_poses(urdf(PANDA), False, ["no_such_frame"], PANDA_JOINTS, np.zeros((1, 7)), None)
    with pytest.raises(ValueError, match="fixed-base"):
        wb.frame_poses(urdf(PANDA), False, ["panda_hand_tcp"], PANDA_JOINTS, np.zeros((1, 7)),
                       np.array([[0, 0, 0, 0, 0, 0, 1.0]]))
    with pytest.raises(ValueError, match="norm"):
        wb.frame_poses(urdf(TALOS), True, TALOS_FRAMES, TALOS_JOINTS, np.zeros((1, 28)),
                       np.array([[0, 0, 0, 0, 0, 0, 2.0]]))


def test_model_cache():
    assert wb.reference_model(urdf(TALOS), True) is wb.reference_model(str(urdf(TALOS)), True)
    assert wb.reference_model(urdf(TALOS), True) is not wb.reference_model(urdf(TALOS), False)
    assert wb.reference_model(urdf(TALOS), True).nq == 39 and wb.reference_model(urdf(TALOS), False).nq == 32
