"""Diagnostics against Pinocchio's float64 Jacobian and numpy's SVD; the near-singular flag of solve()."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import batchik
from batchik import InputError, diagnostics

from .conftest import oracle, robot


@pytest.mark.parametrize("name", ["panda", "ur5", "so101", "kinova"])
def test_measures_match_pinocchio_jacobian_svd(name):
    r = robot(name)
    q = r.sample(64, generator=3)
    d = diagnostics.diagnose(r, q)
    J = oracle(name).jacobian(q.numpy())  # (64, 6, dof) float64, LOCAL_WORLD_ALIGNED
    s = np.linalg.svd(J, compute_uv=False)
    np.testing.assert_allclose(d.singular_values.numpy(), s, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(d.linear_singular_values.numpy(), np.linalg.svd(J[:, :3], compute_uv=False), atol=1e-12)
    np.testing.assert_allclose(d.angular_singular_values.numpy(), np.linalg.svd(J[:, 3:], compute_uv=False), atol=1e-12)
    gram = J @ J.transpose(0, 2, 1) if r.dof >= 6 else J.transpose(0, 2, 1) @ J
    np.testing.assert_allclose(d.manipulability.numpy(), np.sqrt(np.linalg.det(gram).clip(0)), rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(d.condition_number.numpy(), s[:, 0] / s[:, -1], rtol=1e-7)
    lo, hi = np.array(r.lower64), np.array(r.upper64)
    dist = np.minimum(q.numpy() - lo, hi - q.numpy())
    np.testing.assert_allclose(d.limit_distance.numpy(), dist)
    np.testing.assert_allclose(d.min_limit_distance.numpy(), dist.min(-1))
    assert d.near_singular.dtype == torch.bool and d.near_singular.shape == (64,)
    if name == "kinova":  # continuous joints: no limit to be near
        assert bool(torch.isinf(d.limit_distance[:, r.continuous]).all())


def test_singular_values_do_not_depend_on_the_frame_the_jacobian_is_written_in():
    r = robot("panda")
    q = r.sample(16, generator=4)
    s_lwa = torch.linalg.svdvals(batchik.jacobian(r, q))
    s_local = torch.linalg.svdvals(batchik.jacobian(r, q, frame="local"))
    torch.testing.assert_close(s_lwa, s_local)


def test_stretched_ur5_is_near_singular_and_a_bent_one_is_not():
    r = robot("ur5")
    stretched = torch.zeros(6, dtype=torch.float64)  # elbow straight, wrist axes aligned
    bent = torch.tensor([0.0, -1.2, 1.5, -1.0, 1.2, 0.3], dtype=torch.float64)
    d = diagnostics.diagnose(r, torch.stack([stretched, bent]))
    assert d.near_singular.tolist() == [True, False]
    assert float(d.singular_values[0, -1]) < 1e-8 and float(d.manipulability[0]) < 1e-8
    assert bool(torch.isinf(d.condition_number[0])) or float(d.condition_number[0]) > 1e8
    assert diagnostics.near_singular(r, stretched).item() is True


def test_batch_shapes_are_kept():
    r = robot("panda", torch.float32)
    q = r.sample(6, generator=0).reshape(3, 1, 2, 7)
    d = diagnostics.diagnose(r, q)
    assert d.singular_values.shape == (3, 1, 2, 6) and d.manipulability.shape == (3, 1, 2)
    assert d.limit_distance.shape == (3, 1, 2, 7) and d.singular_values.dtype == torch.float32


def test_solve_flags_near_singular_solutions():
    r = robot("ur5")
    q = torch.stack([torch.zeros(6, dtype=torch.float64), torch.tensor([0.0, -1.2, 1.5, -1.0, 1.2, 0.3], dtype=torch.float64)])
    res = batchik.solve(r, r.fk(q), generator=0)
    assert res.near_singular.shape == (2,) and res.near_singular.dtype == torch.bool
    expected = diagnostics.near_singular(r, res.q)
    assert res.near_singular.tolist() == expected.tolist()
    assert bool(res.near_singular[1]) is False


def test_bad_input_is_named():
    r = robot("panda")
    with pytest.raises(InputError, match="q: expected shape"):
        diagnostics.diagnose(r, torch.zeros(3, dtype=torch.float64))
    with pytest.raises(InputError, match="threshold"):
        diagnostics.diagnose(r, torch.zeros(7, dtype=torch.float64), threshold=-1)


# ----- several end frames, a floating base (issue 11) ----------------------------------------
@pytest.mark.parametrize("name", ["talos", "baxter", "allegro"])
def test_per_frame_and_stacked_measures_match_pinocchio(name):
    """Per frame ``(N, F, ...)``: the singular values of that frame's Jacobian (the joints' columns,
    a floating base held, at a random base pose: they do not depend on it), the measures of its own
    min(6, frame_dof) values; the stacked Jacobian's singular values; limits as for one frame."""
    from . import wholebody_reference as ref

    r = robot(name)
    q, base_pose, _ = ref.reachable_targets(str(r.urdf_path), r.floating, r.frames, r.joint_names, 8, seed=3)
    d = diagnostics.diagnose(r, torch.as_tensor(q))
    J = ref.frame_jacobians(str(r.urdf_path), r.floating, r.frames, r.joint_names, q, base_pose)  # (8, F, 6, dof)
    F, dof = r.n_frames, r.dof
    assert d.frames == r.frames and len(d.frame_dof) == F
    # a frame's path: the columns its Jacobian has (some configuration moves them)
    assert d.frame_dof == tuple(int(n) for n in (np.abs(J).max((0, 2)) > 0).sum(-1))
    s = np.linalg.svd(J, compute_uv=False)  # (8, F, 6)
    np.testing.assert_allclose(d.singular_values.numpy(), s, rtol=1e-9, atol=1e-12)
    for got, block in ((d.linear_singular_values, J[:, :, :3]), (d.angular_singular_values, J[:, :, 3:])):
        np.testing.assert_allclose(got.numpy(), np.linalg.svd(block, compute_uv=False), atol=1e-12)
    for f, v in enumerate(d.frame_dof):
        own = np.linalg.svd(J[:, f][..., np.abs(J[:, f]).max((0, 1)) > 0], compute_uv=False)  # its own columns
        np.testing.assert_allclose(d.sigma_min[:, f].numpy(), own[:, -1], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(d.manipulability[:, f].numpy(), own.prod(-1), rtol=1e-7, atol=1e-14)
        np.testing.assert_allclose(d.condition_number[:, f].numpy(), own[:, 0] / own[:, -1], rtol=1e-7)
        assert d.near_singular[:, f].tolist() == (own[:, -1] < d.threshold).tolist()
    np.testing.assert_allclose(d.stacked_singular_values.numpy(),
                               np.linalg.svd(J.reshape(8, 6 * F, dof), compute_uv=False), rtol=1e-9, atol=1e-12)
    assert d.near_singular.shape == (8, F) and d.limit_distance.shape == (8, dof)
    assert diagnostics.near_singular(r, torch.as_tensor(q)).tolist() == d.near_singular.tolist()
    if name == "allegro":  # 4 joints per finger: 2 zero singular values, yet not singular for it
        assert d.frame_dof == (4, 4, 4, 4) and float(d.singular_values[..., 4:].abs().max()) < 1e-12
        assert float(d.sigma_min.min()) > 0


def test_a_stretched_leg_is_near_singular_for_its_foot_only():
    r = robot("talos")
    q = torch.zeros(1, r.dof, dtype=torch.float64)
    bent = {"leg_left_4_joint": 0.8, "leg_left_3_joint": -0.4, "leg_left_5_joint": -0.4}  # left knee bent
    for joint, value in bent.items():
        q[0, r.joint_names.index(joint)] = value
    for j, joint in enumerate(r.joint_names):  # the arms' elbows bent too
        if joint.startswith("arm_") and joint.endswith("_4_joint"):
            q[0, j] = -1.0
    d = diagnostics.diagnose(r, q)
    flags = dict(zip(d.frames, d.near_singular[0].tolist()))
    assert flags == {"gripper_left_base_link": False, "gripper_right_base_link": False,
                     "left_sole_link": False, "right_sole_link": True}, flags
    assert float(d.sigma_min[0, 3]) < 1e-8 and float(d.stacked_singular_values[0, -1]) < 1e-8


@pytest.mark.parametrize("shape", [(6, 7), (6, 6), (6, 5), (3, 7)])
def test_host_singular_values_are_numpys_svd(shape):
    """near_singular's singular values of Pinocchio's Jacobians (square roots of the Gram matrix's
    eigenvalues) equal numpy's SVD, on random and on rank-deficient matrices."""
    from batchik.diagnostics import _singular_values64

    rng = np.random.default_rng(3)
    J = rng.normal(size=(40, *shape))
    J[:10, :, -1] = J[:10, :, 0]  # two equal columns: rank one less
    J[10:20, :, -1] = J[10:20, :, 0] + 1e-4 * J[10:20, :, 1]  # nearly so
    np.testing.assert_allclose(_singular_values64(J), np.linalg.svd(J, compute_uv=False), rtol=0, atol=1e-7)


@pytest.mark.parametrize("shape", [(6, 7), (6, 6), (6, 5), (3, 7)])
def test_host_near_singular_flag_is_numpys_smallest_singular_value_below(shape):
    """The one-frame flag without eigenvalues (a Cholesky factor of ``G - t^2 I`` exists exactly when
    ``s_min > t``) agrees with numpy's SVD on random, rank-deficient and scaled matrices, at several
    thresholds, except within 1e-9 of the threshold itself."""
    from batchik.diagnostics import _smallest_below

    rng = np.random.default_rng(4)
    J = rng.normal(size=(600, *shape)) * rng.uniform(1e-3, 1.0, size=(600, 1, 1))
    J[:100, :, -1] = J[:100, :, 0]  # rank one less
    J[100:200, :, -1] = J[100:200, :, 0] + 1e-3 * J[100:200, :, 1]  # nearly so
    s_min = np.linalg.svd(J, compute_uv=False)[:, -1]
    flagged = 0
    for threshold in (1e-3, 1e-2, 0.1, 0.5):
        clear = np.abs(s_min - threshold) > 1e-9
        got = _smallest_below(J, threshold)
        assert got.dtype == np.bool_ and got.shape == (600,)
        assert np.array_equal(got[clear], (s_min < threshold)[clear])
        flagged += int(got.sum())
    assert 0 < flagged < 4 * 600  # both verdicts occur
