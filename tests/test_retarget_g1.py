"""Retargeting on G1 (the shipped mapping, src/batchik/data/retarget/g1.yaml) on two pieces of the
shipped clips where its swinging hands used to pass through its hip motors (the walk's frames 60-81,
the turn's 86-93): every frame within the mapping's tolerances, checked on an independent Pinocchio
model of the URDF; clear of itself by coal on the meshes (tests/collision_reference.py; G1 ships no
SRDF, so the pairs left out are those a URDF joint joins or no joint moves apart, derived here from
the URDF's text); every step inside the URDF's velocity limits."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from batchik.motion import synthetic_clip
from batchik.retargeting import load_mapping, retarget

from .collision_reference import reference_model, unchecked_pairs_srdf
from .wholebody_reference import reference_model as pinocchio_reference
from .wholebody_reference import to_pinocchio_q

pytest.importorskip("yaml")

PIECES = (("walk", 60, 82), ("turn", 86, 94))


def _piece(name: str, start: int, stop: int):
    clip, _ = synthetic_clip(name)
    return replace(clip, name=f"{name}_{start}", positions=clip.positions[start:stop],
                   orientations=clip.orientations[start:stop])


@pytest.fixture(scope="module")
def g1_pieces():
    return retarget("g1", [_piece(*p) for p in PIECES])


def _model():
    """The robot (floating) and the independent reference's Pinocchio model of its URDF, with its data."""
    import batchik

    robot = batchik.load_robot("g1", floating_base=True)
    model = pinocchio_reference(robot.urdf_path, True)
    return robot, model, model.createData()


def test_g1_answers_are_clear_of_themselves_by_coal(g1_pieces, tmp_path):
    out = g1_pieces
    robot, _, _ = _model()
    srdf = tmp_path / "g1.srdf"
    unchecked_pairs_srdf(robot.urdf_xml, srdf)
    ref = reference_model(robot, srdf)
    order = [list(out.joint_names).index(n) for n in robot.joint_names]
    for c in range(len(PIECES)):
        T = int(out.valid[c].sum())
        x = np.concatenate([out.base_pose[c, :T, :3],
                            np.array([pin.log3(pin.Quaternion(*b[[6, 3, 4, 5]]).matrix()) for b in out.base_pose[c, :T]]),
                            out.q[c, :T][:, order]], axis=1)
        hit = ref.self_collides(x)
        assert not hit.any(), (PIECES[c], [(t, ref.colliding_pairs(x[t])) for t in np.nonzero(hit)[0]])
        assert out.metrics[c]["self_collisions"] == 0
    # the judge does see a hand in a hip motor: the left arm hung straight, rolled inwards
    q = np.zeros(robot.dof)
    names = list(robot.joint_names)
    q[names.index("left_shoulder_roll_joint")], q[names.index("left_elbow_joint")] = -0.15, 1.5
    assert ("left_hip" in str(ref.colliding_pairs(np.r_[0.0, 0.0, 0.8, 0.0, 0.0, 0.0, q])))


def test_g1_frames_meet_the_mappings_tolerances_checked_independently(g1_pieces):
    out = g1_pieces
    mapping = load_mapping("g1")
    _, model, data = _model()
    assert out.success[out.valid].all(), out.success
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    vmax = model.velocityLimit[[model.idx_vs[model.getJointId(n)] for n in out.joint_names]]
    K = len(mapping.feet)
    for c in range(len(PIECES)):
        T = int(out.valid[c].sum())
        assert np.all(np.abs(np.diff(out.q[c, :T], axis=0)) <= vmax / out.fps)
        for t in range(T):
            x = to_pinocchio_q(model, out.joint_names, out.q[c, t], out.base_pose[c, t])
            assert np.all(x[7:] >= lo[7:]) and np.all(x[7:] <= hi[7:])
            pin.framesForwardKinematics(model, data, x)
            M = [data.oMf[model.getFrameId(f)] for f in out.frames]
            for k in range(K):
                target = out.target_feet[c, t, k]
                assert np.linalg.norm(M[k].translation - target[:3, 3]) <= mapping.foot_pos_tol
                assert np.linalg.norm(pin.log3(target[:3, :3].T @ M[k].rotation)) <= mapping.foot_rot_tol
            for k, f in enumerate(mapping.tasks):
                assert np.linalg.norm(M[K + k].translation - out.target_positions[c, t, k]) <= f.pos_tol
        m = out.metrics[c]
        assert m["velocity_violations"] == 0 and m["limit_violations"] == 0
        assert m["floor_penetration_max"] < 2e-3 and m["foot_sliding_max"] < 5e-3
