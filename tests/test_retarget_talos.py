"""Retargeting on Talos (the shipped mapping, src/batchik/data/retarget/talos.yaml) on a piece of the
shipped walk: every frame within the mapping's tolerances, its root task included, checked on an
independent Pinocchio model of the URDF; clear of itself by coal on the meshes with the SRDF that
example-robot-data ships (tests/collision_reference.py); every step inside the URDF's velocity
limits; the standing feet still and above the floor. And the mapping keys Talos needs (``root.point``,
a root task, ``shift``) and the swinging foot's height, on the targets."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from batchik.errors import InputError
from batchik.motion import synthetic_clip
from batchik.retargeting import load_mapping, retarget

from .collision_reference import reference_model
from .wholebody_reference import reference_model as pinocchio_reference
from .wholebody_reference import to_pinocchio_q

pytest.importorskip("yaml")


def _model():
    """The robot (floating) and the independent reference's Pinocchio model of its URDF, with its data."""
    import batchik

    robot = batchik.load_robot("talos", floating_base=True)
    model = pinocchio_reference(robot.urdf_path, True)
    return robot, model, model.createData()


def _heading(clip, mapping) -> np.ndarray:
    """``(T,)`` the mean of the feet's ankle-to-toe directions, from the clip's keypoints."""
    fwd = np.zeros((clip.frames, 2))
    for f in mapping.feet:
        d = clip.positions[:, clip.index(f.toe), :2] - clip.positions[:, clip.index(f.keypoint), :2]
        fwd += d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.arctan2(fwd[:, 1], fwd[:, 0])


@pytest.fixture(scope="module")
def talos_walk():
    # the walk's first 0.2 s: the right foot lifts off at frame 4 with the arms in mid-swing, where
    # the mapping of Talos's thighs-high base, offset shoulders and wide thighs used to fail
    clip, _ = synthetic_clip("walk", seconds=0.2)
    return clip, retarget("talos", clip)


def test_talos_frames_meet_the_mappings_tolerances_checked_independently(talos_walk):
    clip, out = talos_walk
    mapping = load_mapping("talos")
    robot, model, data = _model()
    assert mapping.root_task and out.success[out.valid].all(), out.success
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    K = len(mapping.feet)
    # the root's target as the mapping states it, derived here: the clip's pelvis over its floor
    # (its lowest ankle) scaled by the legs' ratio (the root point's height over the soles at the
    # URDF's zero configuration, over the pelvis's above the ankles at frame 0), level, facing the
    # clip's heading
    x0 = pin.neutral(model)
    pin.framesForwardKinematics(model, data, x0)
    root0 = data.oMf[model.getFrameId(mapping.root_frame)]
    point0 = root0.act(np.asarray(mapping.root_point))
    soles = [data.oMf[model.getFrameId(f.frame)].translation[2] for f in mapping.feet]
    pelvis = clip.positions[:, clip.index(mapping.root_keypoint)]
    ankles = [clip.positions[:, clip.index(f.keypoint)] for f in mapping.feet]
    ratio = np.mean([point0[2] - z for z in soles]) / np.mean([pelvis[0, 2] - a[0, 2] for a in ankles])
    floor = min(a[:, 2].min() for a in ankles)
    yaw = _heading(clip, mapping)
    for t in range(clip.frames):
        x = to_pinocchio_q(model, out.joint_names, out.q[0, t], out.base_pose[0, t])
        assert np.all(x[7:] >= lo[7:]) and np.all(x[7:] <= hi[7:])
        pin.framesForwardKinematics(model, data, x)
        M = [data.oMf[model.getFrameId(f)] for f in out.frames]
        for k in range(K):
            assert np.linalg.norm(M[k].translation - out.target_feet[0, t, k, :3, 3]) <= mapping.foot_pos_tol
            assert np.linalg.norm(pin.log3(out.target_feet[0, t, k, :3, :3].T @ M[k].rotation)) <= mapping.foot_rot_tol
        for k, f in enumerate(mapping.tasks):
            err = np.linalg.norm(M[K + k].translation - out.target_positions[0, t, k])
            assert err <= f.pos_tol and abs(err - out.pos_err[0, t, K + k]) < 1e-9
        root = data.oMf[model.getFrameId(mapping.root_frame)]
        R = pin.utils.rpyToMatrix(0.0, 0.0, yaw[t])
        assert np.linalg.norm(pin.log3(R.T @ root.rotation)) <= mapping.root_rot_tol
        target = (pelvis[t] - [0.0, 0.0, floor]) * ratio - R @ np.asarray(mapping.root_point)  # the frame's origin
        assert np.linalg.norm(root.translation - target) <= mapping.root_pos_tol


def test_talos_answers_are_clear_of_themselves_by_coal(talos_walk):
    import batchik

    _, out = talos_walk
    robot, _, _ = _model()
    ref = reference_model(robot, batchik.example_robot_data_dir() / "talos_data/srdf/talos.srdf")
    order = [list(out.joint_names).index(n) for n in robot.joint_names]
    T = int(out.valid[0].sum())
    x = np.concatenate([out.base_pose[0, :T, :3],
                        np.array([pin.log3(pin.Quaternion(*b[[6, 3, 4, 5]]).matrix()) for b in out.base_pose[0, :T]]),
                        out.q[0, :T][:, order]], axis=1)
    assert not ref.self_collides(x).any(), [ref.colliding_pairs(x[t]) for t in range(T)]
    assert out.metrics[0]["self_collisions"] == 0
    # the URDF's zero configuration does touch (the grippers on the thighs): what the hands' shift avoids
    assert ref.self_collides(np.r_[0.0, 0.0, 1.1, np.zeros(3 + robot.dof)])[0]


def test_talos_steps_keep_the_urdf_velocity_limits_and_the_feet_stay_put(talos_walk):
    _, out = talos_walk
    mapping = load_mapping("talos")
    _, model, data = _model()
    vmax = model.velocityLimit[[model.idx_vs[model.getJointId(n)] for n in out.joint_names]]
    T = int(out.valid[0].sum())
    assert np.all(np.abs(np.diff(out.q[0, :T], axis=0)) <= vmax / out.fps)
    m = out.metrics[0]
    assert m["velocity_violations"] == 0 and m["limit_violations"] == 0
    assert m["floor_penetration_max"] < 2e-3
    feet = np.array([[data.oMf[model.getFrameId(f.frame)].translation.copy() for f in mapping.feet]
                     for t in range(T)
                     if pin.framesForwardKinematics(model, data, to_pinocchio_q(model, out.joint_names, out.q[0, t],
                                                                               out.base_pose[0, t])) is None])
    for k in range(len(mapping.feet)):
        both = out.contact[0, 1:T, k] & out.contact[0, : T - 1, k]
        assert both.any()
        assert np.linalg.norm(np.diff(feet[:, k], axis=0), axis=-1)[both].max() < 5e-3


def test_a_swinging_foot_rises_from_where_it_stood(talos_walk):
    # the scaled legs put a standing ankle 5 cm above the floor on Talos's walk (6 cm on G1's):
    # measured from z = 0, a swinging foot's target jumped by that at lift-off
    _, out = talos_walk
    k = out.contact_frames.index("right_sole_link")
    lift = int(np.nonzero(out.contact[0, :-1, k] & ~out.contact[0, 1:, k])[0][0])
    z = out.target_feet[0, :, k, 2, 3]
    assert abs(z[lift + 1] - z[lift]) < 0.01, z
    assert np.all(np.abs(np.diff(z)) < 0.02)


def test_a_shift_moves_a_keypoint_and_those_below_it_in_the_clips_heading():
    import torch

    import batchik
    from batchik.retargeting import _Body, _calibrate, _targets

    clip, _ = synthetic_clip("turn", seconds=1.0)
    mapping = load_mapping("talos")
    names = [f.keypoint for f in mapping.tasks]
    plain = replace(mapping, frames=tuple(replace(f, shift=(0.0, 0.0, 0.0)) for f in mapping.frames))
    robot = batchik.load_robot("talos", [f.frame for f in mapping.feet] + [f.frame for f in mapping.tasks],
                               floating_base=True, dtype=torch.float64)
    body = _Body(robot)
    sole = {f.frame: body.sole_height(f.frame) for f in mapping.feet}
    shifted, unshifted = (_targets(clip, m, body, sole, _calibrate(clip, m, body)).positions for m in (mapping, plain))
    yaw = _heading(clip, mapping)
    assert np.ptp(yaw) > 0.3  # (the turn: the shift turns with the clip)
    shifts = {f.keypoint: np.asarray(f.shift) for f in mapping.frames}
    for k, name in enumerate(names):
        own = shifts[name] + (shifts["left_elbow"] if name == "left_wrist" else 0.0) + \
            (shifts["right_elbow"] if name == "right_wrist" else 0.0)
        expected = np.stack([pin.utils.rpyToMatrix(0.0, 0.0, a) @ own for a in yaw])
        np.testing.assert_allclose(shifted[:, k] - unshifted[:, k], expected, atol=1e-12)
    assert np.linalg.norm(shifts["left_wrist"] + shifts["left_elbow"]) > 0.05


def test_bad_root_and_shift_entries_are_one_clear_line():
    base = {"robot": "talos", "feet": [], "frames": []}
    cases = [({**base, "frames": [{"keypoint": "a", "frame": "b", "shift": [0, 1]}]}, r"frames\[0\]\.shift"),
             ({**base, "frames": [{"keypoint": "a", "frame": "b", "shift": [0, math.nan, 0]}]}, "shift"),
             ({**base, "root": {"keypoint": "pelvis", "frame": "base_link", "point": "up"}}, r"root\.point"),
             ({**base, "root": {"keypoint": "pelvis", "frame": "base_link", "pos_tol": 0.1}}, "rot_tol both"),
             ({**base, "root": {"keypoint": "pelvis", "frame": "base_link", "pos_tol": 0.1, "rot_tol": -1}},
              "rot_tol"),
             ({**base, "root": {"keypoint": "pelvis", "frame": "base_link", "tol": 1}}, "unknown keys")]
    for mapping, message in cases:
        with pytest.raises(InputError, match=message) as info:
            load_mapping(mapping)
        assert info.value.argument == "mapping" or "mapping" in str(info.value.argument)
