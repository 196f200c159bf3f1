"""The small-batch path's shortcuts give the general path's answers and errors, to the bit: the
compiled pose projection and pose7 conversion of ``as_poses`` against torch's formulas, Pinocchio's
configuration rows against the per-row conversion (and Pinocchio's FK against batchik's), a frame
task's repeated no-op conversion, and one target against the same target inside a batch."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

import batchik
from batchik import InputError, lie
from batchik.tasks.frame import frame_task

from .conftest import robot


def _rotations(n: int, seed: int) -> torch.Tensor:
    """``(n, 4, 4)`` float64 poses whose rotation blocks are not orthonormal to float64 rounding (so
    ``as_poses`` projects them): float32-rounded, noisy, near pi and near the identity."""
    g = torch.Generator().manual_seed(seed)
    R = lie.quat_to_matrix(torch.randn(n, 4, generator=g, dtype=torch.float64))
    k = n // 4
    R[:k] = R[:k].float().double()
    R[k:2 * k] += 1e-7 * torch.randn(k, 3, 3, generator=g, dtype=torch.float64)
    axis = torch.nn.functional.normalize(torch.randn(k, 3, generator=g, dtype=torch.float64), dim=-1)
    angle = math.pi - 1e-6 * torch.rand(k, 1, generator=g, dtype=torch.float64)
    R[2 * k:3 * k] = lie.so3_exp(axis * angle).float().double()
    R[3 * k:] = lie.so3_exp(1e-4 * torch.randn(n - 3 * k, 3, generator=g, dtype=torch.float64)).float().double()
    T = torch.zeros(n, 4, 4, dtype=torch.float64)
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, torch.randn(n, 3, generator=g, dtype=torch.float64), 1.0
    return T


def test_the_projection_of_poses_is_torch_s_formula_to_the_bit():
    """A CPU float64 batch is projected by the compiled twin; a tensor carrying gradients by torch's
    ``quat_to_matrix(matrix_to_quat(R))``: the same values, at every angle (pi and 0 included), for
    numpy and torch inputs, float32 ones converted first."""
    T = _rotations(4000, seed=0)
    want = torch.zeros_like(T)
    want[:, :3, :3] = lie.quat_to_matrix(lie.matrix_to_quat(T[:, :3, :3]))
    want[:, :3, 3], want[:, 3, 3] = T[:, :3, 3], 1.0
    got = lie.as_poses(T)
    assert got.dtype == torch.float64 and torch.equal(got, want)
    assert torch.equal(lie.as_poses(T.numpy()), want)
    assert torch.equal(lie.as_poses(T.reshape(2, 2000, 4, 4)), want.reshape(2, 2000, 4, 4))
    graph = lie.as_poses(T.clone().requires_grad_())  # torch's own path
    assert graph.requires_grad and torch.equal(graph.detach(), want)
    T32 = T[:8].float()
    assert torch.equal(lie.as_poses(T32, dtype=torch.float64), lie.as_poses(T32.double().requires_grad_()).detach())
    assert lie.as_poses(T).data_ptr() != T.data_ptr()  # never the caller's memory


def test_pose7_targets_become_torch_s_matrices_to_the_bit_and_refusals_say_the_same():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(500, 7, generator=g, dtype=torch.float64)
    x[:, 3:] *= torch.rand(500, 1, generator=g, dtype=torch.float64) + 0.01  # any norm
    want = lie.pose7_to_matrix(x)
    assert torch.equal(lie.as_poses(x), want)
    assert torch.equal(lie.as_poses(x.numpy()), want)
    assert torch.equal(lie.as_poses(x[0]), want[0])
    bad_rows = ((np.r_[0.1, 0.2, 0.3, 0, 0, 0, 1e-9], "quaternion"), (np.r_[np.nan, 0, 0, 0, 0, 0, 1], "non-finite"))
    for bad, why in bad_rows:
        rows = np.stack([np.r_[0, 0, 0, 0, 0, 0, 1.0], bad])
        with pytest.raises(InputError, match=why) as fast:
            lie.as_poses(rows)
        with pytest.raises(InputError) as general:
            lie.as_poses(torch.from_numpy(rows).requires_grad_())
        assert str(fast.value) == str(general.value) and "[1]" in str(fast.value)


@pytest.mark.parametrize("name", ["kinova", "tiago", "panda"])
def test_pinocchio_configuration_rows_are_the_per_row_conversion_and_give_batchik_s_fk(name):
    """The gathered rows (continuous joints as cos, sin; off-chain joints neutral) equal
    ``to_pinocchio`` row by row, and Pinocchio's FK there is batchik's float64 FK, for the robot and
    for it with a joint locked (the chain map then goes row by row)."""
    r = robot(name, torch.float64)
    mid = float((r.lower64[1] + r.upper64[1]) / 2)
    for rr in (r, r.lock({r.joint_names[1]: mid})):
        pm = rr.oracle.pinocchio
        q = rr.sample(5, generator=2).numpy()
        rows = pm.to_pinocchio_rows(q)
        assert np.array_equal(rows, np.stack([pm.to_pinocchio(x) for x in q]))
        np.testing.assert_allclose(pm.fk(q), rr.fk(torch.from_numpy(q)).numpy(), rtol=0, atol=1e-12)


def test_a_frame_task_s_no_op_conversion_is_itself_and_a_real_one_still_converts():
    task = frame_task(lie.as_poses(_rotations(3, seed=2)))
    assert task.to(torch.float64, "cpu") is task and task.to(torch.float64, "cpu") is task
    t32 = task.to(torch.float32)
    assert t32 is not task and t32.R.dtype == torch.float32 and t32.p.dtype == torch.float32
    assert t32.to(torch.float32) is t32 and task.to(torch.float32).R.dtype == torch.float32
    other = replace(task, R=task.R.float())  # a new task: converted again, nothing carried over
    assert other.to(torch.float64, "cpu").R.dtype == torch.float64


@pytest.mark.parametrize("name,engine", [("kinova", "auto"), ("kinova", "compiled"), ("xarm7", "auto"),
                                         ("panda", "auto"), ("ur5", "auto")])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_one_target_is_answered_as_the_same_target_in_a_batch(name, engine, dtype):
    """One pose, in each form it may come in, gets the q, verdict and errors that the same pose gets
    as row 0 of a batch (8 targets: the per-target engine's one-by-one loop; 16 on the compiled
    engine, whose serial and parallel kernels agree) with the same generator."""
    r = robot(name, dtype)
    B = 16 if engine == "compiled" else 8
    T = robot(name, torch.float64).fk(r.sample(B, generator=3).double())
    T[B // 2:, :3, 3] += 0.05  # some need iterating, some may be out of reach
    T32 = T.float()
    many = batchik.solve(r, T, generator=11, engine=engine)
    many32 = batchik.solve(r, T32, generator=11, engine=engine)
    for target, ref, pose in ((T[0], many, T[:1]), (T[:1], many, T[:1]), (T[0].numpy(), many, T[:1]),
                              (T[:1].numpy(), many, T[:1]), (T32[0], many32, T32[:1]),
                              (T32[:1].numpy(), many32, T32[:1])):
        one = batchik.solve(r, target, generator=11, engine=engine)
        assert one.q.shape == (1, r.dof) and one.q.dtype == dtype
        assert torch.equal(one.q[0], ref.q[0]) and torch.equal(one.all_q[0], ref.all_q[0])
        assert bool(one.success[0]) == bool(ref.success[0])
        assert torch.equal(one.pos_err[0], ref.pos_err[0]) and torch.equal(one.rot_err[0], ref.rot_err[0])
        # the verdict is Pinocchio's on exactly the returned q, against the pose as checked (projected)
        j = r.oracle.judge(one.q.double().numpy(), lie.as_poses(pose, dtype=torch.float64).numpy(), 1e-5, 1e-4)
        assert bool(j.success[0]) == bool(one.success[0]) and j.pos_err[0] == float(one.pos_err[0])
        assert j.rot_err[0] == float(one.rot_err[0])


@pytest.mark.parametrize("bad", ["shape", "rigid", "nan", "quaternion"])
def test_one_bad_target_is_refused_as_in_a_batch(bad):
    """The same refusal for one pose in every form (a matrix or a 7-vector as an array, a float64 or a
    float32 tensor) as for a batch of it, which also names the row; a single pose's message names
    no index (it said "at index []")."""
    r = robot("kinova", torch.float32)
    T = robot("kinova", torch.float64).fk(r.sample(1, generator=3).double())[0].numpy()
    if bad == "shape":
        T = T[:3]
    elif bad == "rigid":
        T[:3, :3] *= 1.01
    elif bad == "nan":
        T[0, 3] = np.nan
    else:
        T = np.r_[0.1, 0.2, 0.3, 0, 0, 0, 1e-9]
    single, batch = [], []
    for target in (T, torch.from_numpy(T), torch.from_numpy(T).float()):
        for out, x in ((single, target), (batch, target[None])):
            with pytest.raises(InputError) as info:
                batchik.solve(r, x, generator=0)
            assert info.value.argument == "targets"
            out.append(str(info.value))
    assert len(set(single)) == 1 and len(set(batch)) == 1, (single, batch)
    if bad != "shape":
        assert "index" not in single[0] and single[0] == batch[0].replace(" at index [0]", "")


def test_the_compiled_held_joints_rule_is_numpy_s():
    """The Pinocchio LM's held-joint test (compiled for numpy arrays) holds the joints numpy's rule
    holds: on a limit or past it and pushed outwards, never an unbounded one."""
    from batchik.tasks.linalg import _held_joints64, held_joints

    g = np.random.default_rng(0)
    lo, hi = np.array([-1.0, -2.0, -np.inf, 0.0, -0.5]), np.array([1.0, 2.0, np.inf, 0.0, 0.5])
    q = g.uniform(-2.5, 2.5, (400, 5))
    q[::3] = np.clip(q[::3], lo, hi)  # many exactly on a limit
    dq = g.standard_normal((400, 5))
    dq[::7, 1] = 0.0
    dq[::11, 0] = np.nan
    assert np.array_equal(_held_joints64(q, lo, hi, dq, 0.0), held_joints(q, lo, hi, dq))
    assert held_joints(q, lo, hi, dq)[::3].any()
