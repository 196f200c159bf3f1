"""Retargeting's quality at the defaults (issue 28), each claim recomputed here in float64 on an
independent Pinocchio model of the URDF and coal on its meshes (tests/collision_reference.py):

* an answer that touches itself is solved again with the self-collision task, and a frame that still
  touches is reported unsolved: no frame claimed solved collides;
* a standing foot stays put to a fraction of a millimetre, and the damped refinement keeps the joints
  the tasks leave free from jumping about (jitter);
* the metrics' one forward-kinematics pass over every frame is Pinocchio's placements.
"""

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


def _reference_x(robot, out, c: int) -> np.ndarray:
    """``(T, 6 + dof)`` clip ``c``'s answers as the collision reference takes them (base position and
    rotation vector, then the joints in ``robot.joint_names`` order)."""
    T = int(out.valid[c].sum())
    order = [list(out.joint_names).index(n) for n in robot.joint_names]
    rotvec = [pin.log3(pin.Quaternion(*b[[6, 3, 4, 5]]).matrix()) for b in out.base_pose[c, :T]]
    return np.concatenate([out.base_pose[c, :T, :3], np.array(rotvec), out.q[c, :T][:, order]], axis=1)


def test_a_frame_touching_itself_is_solved_again_and_none_claimed_solved_touches(tmp_path):
    import batchik

    # G1's mapping without the elbows' outward shift: the swinging hands pass through the hip motors
    # (how the shipped mapping came to have it); the walk's frames 60-81 swing them
    mapping = load_mapping("g1")
    mapping = replace(mapping, frames=tuple(replace(f, shift=(0.0, 0.0, 0.0)) for f in mapping.frames))
    clip, _ = synthetic_clip("walk")
    clip = replace(clip, positions=clip.positions[50:64], orientations=clip.orientations[50:64])
    robot = batchik.load_robot("g1", floating_base=True)
    srdf = tmp_path / "g1.srdf"
    unchecked_pairs_srdf(robot.urdf_xml, srdf)
    ref = reference_model(robot, srdf)
    # the loop without coal's check (as it ran before): answers claimed solved that touch themselves
    blind = retarget("g1", clip, mapping, check_collisions=False)
    touching = ref.self_collides(_reference_x(robot, blind, 0))
    assert (touching & blind.success[0, : len(touching)]).sum() >= 3
    out = retarget("g1", clip, mapping)
    m = out.metrics[0]
    assert m["collision_retries"] >= 1
    touching = ref.self_collides(_reference_x(robot, out, 0))
    assert not (touching & out.success[0, : len(touching)]).any()  # never a frame claimed solved that collides
    assert m["self_collisions"] == int(touching.sum())  # the metric is coal's verdict on the answers
    assert out.success[out.valid].mean() > 0.9  # (and the re-solves do clear most of them)
    assert m["velocity_violations"] == 0


@pytest.fixture(scope="module")
def walks():
    clip, _ = synthetic_clip("walk", seconds=2.0)
    damped = retarget("g1", clip, check_collisions=False)
    # the refinement damped as a one-target solve is (solve's defaults)
    bare = retarget("g1", clip, check_collisions=False, init_damping=0.01, refine_iters=16)
    return damped, bare


def _feet_and_placements(out):
    import batchik

    robot = batchik.load_robot("g1", floating_base=True)
    model = pinocchio_reference(robot.urdf_path, True)
    data = model.createData()
    T = int(out.valid[0].sum())
    ids = [model.getFrameId(f) for f in out.frames]
    M = np.empty((T, len(ids), 4, 4))
    for t in range(T):
        x = to_pinocchio_q(model, out.joint_names, out.q[0, t], out.base_pose[0, t])
        pin.framesForwardKinematics(model, data, x)
        M[t] = [data.oMf[i].homogeneous for i in ids]
    return M


def test_standing_feet_stay_put_to_a_fraction_of_a_millimetre(walks):
    out, _ = walks
    mapping = load_mapping("g1")
    assert out.success[out.valid].all()
    # the feet's tolerance is tighter than every other task's
    assert all(mapping.foot_pos_tol < f.pos_tol for f in mapping.tasks) and mapping.foot_pos_tol <= 1e-3
    M = _feet_and_placements(out)
    K = len(mapping.feet)
    slide = []
    for k in range(K):
        both = out.contact[0, 1:, k] & out.contact[0, :-1, k]
        assert both.sum() > 10
        slide.append(np.linalg.norm(np.diff(M[:, k, :3, 3], axis=0), axis=-1)[both])
        err = np.linalg.norm(M[:, k, :3, 3] - out.target_feet[0, :, k, :3, 3], axis=-1)
        assert err.max() <= mapping.foot_pos_tol
    slide = np.concatenate(slide)
    assert slide.max() < 1e-3  # (2 mm feet: up to 1.1 mm a frame on the walks of the benchmark)
    assert slide.max() == pytest.approx(out.metrics[0]["foot_sliding_max"], abs=1e-12)


def test_the_damped_refinement_keeps_the_free_joints_from_jumping(walks):
    damped, bare = walks
    for out in (damped, bare):
        assert out.success[out.valid].all() and out.metrics[0]["velocity_violations"] == 0
    # (jitter measured here from the joint angles: mean |q''|)
    jitter = [np.abs(np.diff(out.q[0], n=2, axis=0)).mean() * out.fps**2 for out in (damped, bare)]
    assert jitter[0] < 0.75 * jitter[1]
    assert jitter[0] == pytest.approx(damped.metrics[0]["jitter"])


def test_the_metrics_forward_kinematics_is_pinocchios():
    import torch

    import batchik
    from batchik.retargeting import _Body

    for name in ("g1", "talos"):
        robot = batchik.load_robot(name, floating_base=True, dtype=torch.float64)
        body = _Body(robot)
        model = pinocchio_reference(robot.urdf_path, True)
        data = model.createData()
        g = torch.Generator().manual_seed(1)
        q = robot.sample(20, generator=g).double().numpy()
        rng = np.random.default_rng(2)
        quat = rng.normal(size=(20, 4))
        base = np.concatenate([rng.normal(size=(20, 3)), quat / np.linalg.norm(quat, axis=1, keepdims=True)], axis=1)
        oMi = body.joint_placements(q, base)
        for t in range(len(q)):
            pin.forwardKinematics(model, data, to_pinocchio_q(model, robot.joint_names, q[t], base[t]))
            for j in range(1, model.njoints):  # (the same joint names, maybe not the same order)
                mine = oMi[t, body.model.getJointId(model.names[j])]
                np.testing.assert_allclose(mine, data.oMi[j].homogeneous, atol=1e-12)
