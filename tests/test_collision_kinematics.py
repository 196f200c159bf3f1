"""Segment frames and point Jacobians (the collision spheres' kinematics) against Pinocchio float64
and finite differences."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

from batchik.kinematics import end_frame, fk_and_jacobian, point_jacobians, segment_frames

from .conftest import robot


@pytest.mark.parametrize("name", ["panda", "ur5", "tiago", "pr2_right_finger"])
def test_segment_frames_are_pinocchios_joint_placements(name):
    r = robot(name)
    o = r.oracle
    q = r.sample(8, generator=1)
    f = segment_frames(r, q)
    for b in range(len(q)):
        pin.forwardKinematics(o.model, o.data, o.to_pinocchio(q[b].numpy()))
        for k, joint in enumerate(r.chain_joint_names):
            j = o.model.getJointId(joint)
            M = o.oMbase.actInv(o.data.oMi[j])
            S = np.asarray(o.data.joints[j].S).reshape(6)  # motion subspace in the joint frame
            axis = M.rotation @ (S[:3] if r.chain_joint_types[k] == "prismatic" else S[3:])
            # Segment k + 1 is joint k's frame after its motion, turned so that its axis is local z.
            np.testing.assert_allclose(f.p[b, k + 1].numpy(), M.translation, atol=1e-12)
            np.testing.assert_allclose(f.R[b, k + 1, :, 2].numpy(), axis, atol=1e-12)


@pytest.mark.parametrize("name", ["panda", "tiago", "pr2_right_finger"])
def test_end_frame_from_segments_is_fk_and_jacobian(name):
    r = robot(name)
    q = r.sample(16, generator=2)
    R, p, J = end_frame(r, segment_frames(r, q))
    T, J2 = fk_and_jacobian(r, q)
    torch.testing.assert_close(R, T[:, :3, :3], atol=1e-12, rtol=0)
    torch.testing.assert_close(p, T[:, :3, 3], atol=1e-12, rtol=0)
    torch.testing.assert_close(J, J2, atol=1e-12, rtol=0)


@pytest.mark.parametrize("name", ["panda", "tiago", "pr2_right_finger"])
def test_point_jacobians_are_the_derivative_of_the_points(name):
    r = robot(name)
    n_seg = len(r.chain_joint_names) + 1
    gen = torch.Generator().manual_seed(0)
    local = torch.randn(n_seg, 3, generator=gen, dtype=torch.float64) * 0.1
    seg = torch.arange(n_seg)

    def points(q):
        f = segment_frames(r, q)
        return f.p[:, seg] + (f.R[:, seg] @ local[..., None])[..., 0]

    q = r.sample(4, generator=3)
    f = segment_frames(r, q)
    J = point_jacobians(r, f, points(q), seg.expand(len(q), n_seg))
    h = 1e-6
    eye = torch.eye(r.dof, dtype=torch.float64)
    fd = torch.stack([(points(q + h * eye[j]) - points(q - h * eye[j])) / (2 * h) for j in range(r.dof)], dim=-1)
    torch.testing.assert_close(J, fd, atol=1e-8, rtol=0)


def test_point_jacobian_of_a_link_origin_is_pinocchios_frame_jacobian():
    r = robot("panda")
    o = r.oracle
    q = r.sample(4, generator=4)
    k = 4  # the child link of the 4th chain joint: panda_link4, its frame at joint 4's origin
    link = o.model.frames[o.model.getFrameId("panda_link4")]
    for b in range(len(q)):
        pin.computeJointJacobians(o.model, o.data, o.to_pinocchio(q[b].numpy()))
        pin.updateFramePlacements(o.model, o.data)
        fid = o.model.getFrameId("panda_link4")
        J_pin = o.fold(pin.getFrameJacobian(o.model, o.data, fid, pin.LOCAL_WORLD_ALIGNED))[:3]
        x = torch.as_tensor(o.data.oMf[fid].translation)[None, None]
        J = point_jacobians(r, segment_frames(r, q[b : b + 1]), x, torch.tensor([[k]]))[0, 0]
        np.testing.assert_allclose(J.numpy(), J_pin, atol=1e-12)
    assert link.parentJoint == o.model.getJointId(r.chain_joint_names[k - 1])
