"""FK and Jacobians against Pinocchio (float64), pytorch-kinematics and finite differences."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import batchik
from batchik import InputError, InputTypeError, fk_and_jacobian, lie

from .conftest import oracle, robot

DATA = Path(__file__).parent / "data"


def test_fk_and_jacobian_match_pinocchio_float64(any_robot_name):
    r, o = robot(any_robot_name), oracle(any_robot_name)
    q = r.sample(64, generator=3)
    np.testing.assert_allclose(r.fk(q).numpy(), o.fk(q.numpy()), atol=1e-10, rtol=0)
    np.testing.assert_allclose(r.jacobian(q).numpy(), o.jacobian(q.numpy()), atol=1e-10, rtol=0)


def test_mixed_joint_types_match_pinocchio():
    r = batchik.load_robot(DATA / "mixed.urdf", ee="tool", dtype=torch.float64)
    o = batchik.Oracle(r)
    q = r.sample(64, generator=0)
    q[:, 1] *= 3  # continuous joint beyond [-pi, pi]
    np.testing.assert_allclose(r.fk(q).numpy(), o.fk(q.numpy()), atol=1e-12, rtol=0)
    np.testing.assert_allclose(r.jacobian(q).numpy(), o.jacobian(q.numpy()), atol=1e-12, rtol=0)


def test_matches_the_pytorch_kinematics_chain(any_robot_name):
    r = robot(any_robot_name)
    q = r.sample(16, generator=4)
    qc = r.expand(q)  # the pk chain holds the chain joints (mimic followers included)
    if r.frame_dim:  # a tree: pk's Chain gives every frame by name (a floating base at the origin)
        poses = r.chain.forward_kinematics(dict(zip(r.chain_joint_names, qc.T)))
        expected = torch.stack([poses[f].get_matrix() for f in r.frames], dim=1)
        torch.testing.assert_close(r.fk(q), expected, atol=1e-12, rtol=0)
        return
    torch.testing.assert_close(r.fk(q), r.chain.forward_kinematics(qc).get_matrix(), atol=1e-12, rtol=0)
    torch.testing.assert_close(r.jacobian(q), r.chain.jacobian(qc) @ r.chain_map, atol=1e-12, rtol=0)


def _fd_jacobian(r, q, h=1e-6):
    """Central differences of FK as twists in LOCAL_WORLD_ALIGNED: [dp; log3(dR R^T)]."""
    cols = []
    for i in range(r.dof):
        dq = torch.zeros_like(q)
        dq[..., i] = h
        Tp, Tm = r.fk(q + dq), r.fk(q - dq)
        lin = (Tp[..., :3, 3] - Tm[..., :3, 3]) / (2 * h)
        ang = lie.so3_log(Tp[..., :3, :3] @ Tm[..., :3, :3].transpose(-1, -2)) / (2 * h)
        cols.append(torch.cat([lin, ang], -1))
    return torch.stack(cols, -1)


def test_jacobian_is_the_derivative_of_fk(robot_name):
    r = robot(robot_name)
    q = r.sample(8, generator=5)
    torch.testing.assert_close(r.jacobian(q), _fd_jacobian(r, q), atol=1e-7, rtol=1e-6)


def test_local_jacobian_is_the_rotated_world_aligned_one():
    r = robot("panda")
    q = r.sample(8, generator=6)
    T, J_local = fk_and_jacobian(r, q, frame="local")
    Rt = T[:, :3, :3].transpose(1, 2)
    J = r.jacobian(q)
    torch.testing.assert_close(J_local, torch.cat([Rt @ J[:, :3], Rt @ J[:, 3:]], 1), atol=1e-12, rtol=0)
    ours = batchik.jacobian(r, q, frame="local")
    torch.testing.assert_close(ours, J_local)


def test_autograd_through_fk_matches_the_jacobian():
    r = robot("ur5")
    q = r.sample(1, generator=1)[0].requires_grad_(True)
    p = r.fk(q)[:3, 3]
    rows = [torch.autograd.grad(p[k], q, retain_graph=True)[0] for k in range(3)]
    torch.testing.assert_close(torch.stack(rows), r.jacobian(q.detach())[:3], atol=1e-12, rtol=0)


@pytest.mark.parametrize("shape", [(), (1,), (3, 1, 2)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_any_batch_shape_and_dtype(shape, dtype):
    r = robot("panda", dtype)
    q = r.sample(int(np.prod(shape)) if shape else 1, generator=0).reshape(*shape, r.dof)
    T, J = r.fk(q), r.jacobian(q)
    assert T.shape == (*shape, 4, 4) and J.shape == (*shape, 6, r.dof)
    assert T.dtype == J.dtype == dtype
    ref = robot("panda").fk(q.double())
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(T.double(), ref, atol=tol, rtol=0)
    flat = r.fk(q.reshape(-1, r.dof))
    torch.testing.assert_close(T.reshape(-1, 4, 4), flat)  # batched equals flat


def test_bad_q_is_refused_with_the_shape_wanted():
    r = robot("panda")
    with pytest.raises(InputError, match=r"q: expected shape \(\.\.\., 7\).*got \(2, 6\)"):
        r.fk(torch.zeros(2, 6, dtype=torch.float64))
    with pytest.raises(InputTypeError, match="floating-point"):
        r.fk(np.zeros((2, 7), dtype=np.int64))
    with pytest.raises(InputTypeError, match="q: on device meta, the robot on cpu"):
        r.fk(torch.zeros(2, 7, device="meta"))


def test_q_of_any_float_dtype_tensor_or_array_is_converted_to_the_robots_dtype():
    """One rule for q, as for solve's targets: any float tensor or array, in the robot's dtype."""
    r32, r64 = robot("panda", torch.float32), robot("panda")
    q64 = r64.sample(5, generator=0)
    for r in (r32, r64):
        want_T, want_J = r.fk(q64.to(r.dtype)), r.jacobian(q64.to(r.dtype))
        for q in (q64, q64.float(), q64.numpy(), q64.float().numpy()):
            T, J = r.fk(q), r.jacobian(q)
            assert T.dtype == J.dtype == r.dtype
            torch.testing.assert_close(T, want_T)
            torch.testing.assert_close(J, want_J)
    q = q64.clone().requires_grad_(True)
    r32.fk(q).sum().backward()  # the conversion keeps the graph
    assert q.grad is not None and q.grad.dtype == torch.float64
