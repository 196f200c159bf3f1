"""SE(3) / SO(3) maths against Pinocchio (float64) and finite differences."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from batchik import InputError, InputTypeError, lie

unit = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3)
# Angles near 0, mid-range and near pi, where log maps are delicate.
angle = st.one_of(st.floats(0, 1e-6), st.floats(1e-6, 0.2), st.floats(0.2, 3.0), st.floats(np.pi - 1e-4, np.pi))
trans = st.tuples(*[st.floats(-2, 2, allow_nan=False)] * 3)


def _se3(axis, theta, p) -> pin.SE3:
    a = np.asarray(axis) / np.linalg.norm(axis)
    return pin.SE3(pin.exp3(a * theta), np.asarray(p, dtype=float))


def _jlog6_central_differences(M: pin.SE3, h: float = 1e-6) -> np.ndarray:
    """``d log6(M exp6(d)) / dd`` at 0 by central differences of Pinocchio's log6 (error ~1e-10)."""
    def log6(d):
        return pin.log6(M * pin.exp6(pin.Motion(d))).vector

    return np.stack([(log6(h * e) - log6(-h * e)) / (2 * h) for e in np.eye(6)], axis=1)


@settings(max_examples=200, deadline=None)
@given(unit, angle, trans)
def test_log6_and_jlog6_match_pinocchio(axis, theta, p):
    M = _se3(axis, theta, p)
    T = torch.tensor(M.homogeneous)
    xi = lie.se3_log(T).numpy()
    ref = pin.log6(M).vector
    if theta > np.pi - 1e-6:  # at pi, w and -w are the same rotation
        assert np.allclose(lie.se3_exp(torch.tensor(xi)).numpy(), M.homogeneous, atol=1e-9)
    else:
        np.testing.assert_allclose(xi, ref, atol=1e-9)
        # Pinocchio 4.1's Jlog6 is off by up to ~2.3e-6 between 3e-4 and 2e-3 rad (its series is
        # shorter): there the reference is central differences of Pinocchio's log6 instead.
        ref_J = _jlog6_central_differences(M) if 1e-4 < theta < 3e-3 else pin.Jlog6(M)
        np.testing.assert_allclose(lie.se3_jlog(T).numpy(), ref_J, atol=1e-7)
        np.testing.assert_allclose(lie.so3_jlog(torch.tensor(ref[3:])).numpy(), pin.Jlog3(M.rotation), atol=1e-8)


@settings(max_examples=200, deadline=None)
@given(unit, angle, trans)
def test_exp_log_round_trip(axis, theta, p):
    M = _se3(axis, theta, p)
    T = torch.tensor(M.homogeneous)
    np.testing.assert_allclose(lie.se3_exp(lie.se3_log(T)).numpy(), M.homogeneous, atol=1e-9)
    w = torch.tensor(np.asarray(axis) / np.linalg.norm(axis) * theta)
    np.testing.assert_allclose(lie.so3_exp(w).numpy(), pin.exp3(w.numpy()), atol=1e-12)
    np.testing.assert_allclose(lie.rotation_angle(T[:3, :3]).item(), theta, atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(unit, angle, trans)
def test_quaternion_matches_pinocchio_xyzquat(axis, theta, p):
    M = _se3(axis, theta, p)
    x = torch.tensor(pin.SE3ToXYZQUAT(M))
    ours = lie.matrix_to_pose7(torch.tensor(M.homogeneous))
    same = torch.allclose(ours, x, atol=1e-10)
    flipped = torch.allclose(ours[3:], -x[3:], atol=1e-10) and torch.allclose(ours[:3], x[:3], atol=1e-12)
    assert same or flipped
    np.testing.assert_allclose(lie.pose7_to_matrix(x).numpy(), M.homogeneous, atol=1e-12)
    # q and -q are the same rotation
    neg = x.clone()
    neg[3:] *= -1
    np.testing.assert_allclose(lie.pose7_to_matrix(neg).numpy(), M.homogeneous, atol=1e-12)


@pytest.mark.parametrize("scale", [1e-7, 1.07e-3, 0.05, 0.3, 1.5, 3.0])
def test_jlog6_is_the_derivative_of_log6_under_right_perturbation(scale):
    gen = torch.Generator().manual_seed(int(scale * 1e7) % 1000)
    xi0 = torch.randn(6, generator=gen, dtype=torch.float64)
    xi0[3:] *= scale / xi0[3:].norm()
    T = lie.se3_exp(xi0)
    J = lie.se3_jlog(T)
    h = 1e-6
    fd = torch.stack(
        [
            (lie.se3_log(T @ lie.se3_exp(h * d)) - lie.se3_log(T @ lie.se3_exp(-h * d))) / (2 * h)
            for d in torch.eye(6, dtype=torch.float64)
        ],
        dim=-1,
    )
    torch.testing.assert_close(J, fd, atol=1e-7, rtol=1e-6)


def test_log_gradients_finite_at_identity_float32_and_float64():
    for dtype in (torch.float32, torch.float64):
        w = torch.zeros(4, 3, dtype=dtype, requires_grad=True)
        lie.se3_log(lie.se3_exp(torch.cat([torch.ones(4, 3, dtype=dtype), w], -1))).sum().backward()
        assert torch.isfinite(w.grad).all()
        v = torch.zeros(3, dtype=dtype, requires_grad=True)
        lie.so3_exp(v).sum().backward()
        assert torch.isfinite(v.grad).all()


def test_gradcheck_log6_float64():
    xi = torch.tensor([0.3, -0.2, 0.5, 0.4, -0.7, 0.2], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: lie.se3_log(lie.se3_exp(x)), (xi,))


@pytest.mark.parametrize("shape", [(), (1,), (3, 1, 2)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batch_shapes_and_dtypes(shape, dtype):
    xi = torch.randn(*shape, 6, dtype=dtype)
    T = lie.se3_exp(xi)
    assert T.shape == (*shape, 4, 4) and T.dtype == dtype
    assert lie.se3_log(T).shape == (*shape, 6)
    assert lie.se3_jlog(T).shape == (*shape, 6, 6)
    assert lie.matrix_to_pose7(T).shape == (*shape, 7)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(lie.se3_inverse(T) @ T, torch.eye(4, dtype=dtype).expand_as(T), atol=tol, rtol=0)


def test_as_poses_accepts_matrices_and_pose7():
    M = pin.SE3.Random()
    T = lie.as_poses(np.stack([M.homogeneous] * 2))
    assert T.shape == (2, 4, 4) and T.dtype == torch.float64
    x = pin.SE3ToXYZQUAT(M)
    torch.testing.assert_close(lie.as_poses(x[None]), torch.tensor(M.homogeneous)[None], atol=1e-12, rtol=0)


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros((3, 5)), "expected shape"),
        (np.full((2, 7), np.nan), "non-finite"),
        (np.array([[0, 0, 0, 0, 0, 0, 0.0]]), "quaternion"),
        (np.array([np.diag([1.0, 1.0, 2.0, 1.0])]), "not a rigid transform"),
        (np.array([np.diag([1.0, 1.0, -1.0, 1.0])]), "not a rigid transform"),
    ],
)
def test_as_poses_rejects_bad_input_naming_the_argument(bad, message):
    with pytest.raises(InputError, match=message) as info:
        lie.as_poses(bad)
    assert "targets" in str(info.value)


def test_as_poses_rejects_wrong_type():
    with pytest.raises(InputTypeError, match="targets"):
        lie.as_poses("not a pose")
    with pytest.raises(InputTypeError, match="targets"):
        lie.as_poses(torch.zeros(2, 7, dtype=torch.complex64))


@pytest.mark.parametrize("dtype", [None, torch.float32, torch.float64])
@pytest.mark.parametrize("array_dtype", [np.float32, np.float64])
def test_as_poses_of_an_array_is_as_poses_of_its_tensor(dtype, array_dtype):
    """The host path for arrays (verdict in place, one copy) returns what the tensor path returns: the
    same values and dtype, a copy (never the caller's memory), exact poses as they are and rounded
    ones projected; a refused array is refused alike."""
    rng = np.random.default_rng(7)
    exact = np.stack([pin.SE3.Random().homogeneous for _ in range(5)])
    rounded = exact.copy()
    rounded[:, :3, :3] += 1e-9 * rng.normal(size=(5, 3, 3))  # within the tolerance, not orthonormal
    for batch in (exact, rounded, exact[0]):
        a = batch.astype(array_dtype)
        got, want = lie.as_poses(a, dtype=dtype), lie.as_poses(torch.from_numpy(a.copy()), dtype=dtype)
        assert got.dtype == want.dtype and got.shape == want.shape
        torch.testing.assert_close(got, want, atol=0, rtol=0)
        got[..., 0, 3] += 1.0
        assert np.array_equal(a, batch.astype(array_dtype))  # the caller's array untouched
    bad = exact.copy()
    bad[2, :3, :3] *= 1.01
    with pytest.raises(InputError, match=r"index \[2\]"):
        lie.as_poses(bad)
