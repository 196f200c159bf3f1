"""Talos floating, 4 frames at speed: the judge's configuration map of every row at once, and the
tree kernel's blocked normal system, held to Pinocchio and to the batched LM's step."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

from batchik.kinematics import frame_states
from batchik.pinocchio_model import PinocchioModel, free_flyer_quaternions
from batchik.solver import compiled
from batchik.tasks import held_step
from batchik.tasks.frames import frames_task

from .conftest import robot

# Rotation angles across free_flyer_quaternions' branches: 0, the series (< 0.01 rad), the quotient,
# past 2 pi / 3 (where Pinocchio's quaternion of a matrix may take the other sign) and up to pi.
ANGLES = np.array([0.0, 1e-9, 3e-4, 0.0099, 0.0101, 0.7, 2.0, 2.5, 3.0, np.pi])


def _rotation_vectors(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    axes = rng.standard_normal((len(ANGLES), 3))
    return axes / np.linalg.norm(axes, axis=1, keepdims=True) * ANGLES[:, None]


def _talos_rows(seed: int, locked: dict | None = None) -> tuple[PinocchioModel, np.ndarray]:
    """Talos' solver robot's Pinocchio model (``locked`` joints held) and variables ``x (10, n)``: a
    base at every angle of ``ANGLES``, joints inside the limits."""
    r = robot("talos", torch.float64)
    sr = (r.lock(locked) if locked else r).solver_robot
    x = sr.sample(len(ANGLES), generator=seed).numpy()
    x[:, :3] = np.random.default_rng(seed).uniform(-1, 1, (len(ANGLES), 3))
    x[:, 3:6] = _rotation_vectors(seed)
    return sr.pinocchio, x


def test_free_flyer_quaternions_are_pinocchios_rotation_of_the_vector():
    w = _rotation_vectors(0)
    q = free_flyer_quaternions(w)
    ref = np.stack([pin.Quaternion(pin.exp3(v)).coeffs() for v in w])  # [qx, qy, qz, qw]
    sign = np.where((q * ref).sum(1) < 0, -1.0, 1.0)  # (q and -q: the same rotation)
    np.testing.assert_allclose(q, sign[:, None] * ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=0, atol=1e-15)
    assert (q[:, 3] >= 0).all()


@pytest.mark.parametrize("name", ["talos", "talos_locked", "pr2_right_finger"])  # a floating base (and a lock); a mimic
def test_the_judges_map_of_all_rows_is_one_array_pass_equal_to_row_by_row(name, monkeypatch):
    if name.startswith("talos"):
        pm, x = _talos_rows(1, {"torso_2_joint": 0.1, "arm_left_4_joint": -0.5} if name == "talos_locked" else None)
        assert x.shape[1] == (34 if name == "talos" else 32)  # (locked: the variables map onto the chain's joints)
    else:
        r = robot(name, torch.float64)
        pm, x = r.oracle.pinocchio, r.sample(10, generator=1).numpy()
    each = np.stack([pm.to_pinocchio(v) for v in x])

    def no_row_calls(self, q):
        raise AssertionError("to_pinocchio_rows called to_pinocchio row by row")

    monkeypatch.setattr(PinocchioModel, "to_pinocchio", no_row_calls)
    rows = pm.to_pinocchio_rows(x)
    assert np.array_equal(rows, each)


def test_the_judges_placements_of_a_floating_base_are_pinocchios_at_its_own_configuration():
    # The reference configuration built with Pinocchio's own exp3 and quaternion, row by row.
    pm, x = _talos_rows(2)
    R, p, _ = pm.frames(x)
    model, data = pm.model, pm.model.createData()
    for b, v in enumerate(x):
        qp = pm.to_pinocchio(v)
        qp[3:7] = pin.Quaternion(pin.exp3(v[3:6])).coeffs()
        pin.framesForwardKinematics(model, data, qp)
        for f, fid in enumerate(pm.frame_ids):
            np.testing.assert_allclose(R[b, f], data.oMf[fid].rotation, rtol=0, atol=1e-14)
            np.testing.assert_allclose(p[b, f], data.oMf[fid].translation, rtol=0, atol=1e-14)
    assert R.flags.c_contiguous and p.flags.c_contiguous


def test_tree_kernels_step_with_pose_and_position_frames_equals_the_batched_lms():
    # The normal system is built three rows at a time: frames of 6 and 3 rows mixed, a masked frame,
    # joints on their limits (held).
    r = robot("talos", torch.float64)
    sr = r.solver_robot
    N = 12
    gen = torch.Generator().manual_seed(5)
    xt = sr.sample(N, generator=gen)
    xt[:, :6] = torch.randn(N, 6, generator=gen, dtype=torch.float64)
    Rt, pt, _ = frame_states(sr, xt, jacobian=False)
    T = torch.zeros(N, sr.n_frames, 4, 4, dtype=torch.float64)
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = Rt, pt, 1.0
    x = sr.sample(N, generator=gen)
    x[:, :6] = torch.randn(N, 6, generator=gen, dtype=torch.float64)
    x[::3, 7] = sr.lower[7]
    x[1::3, 20] = sr.upper[20]
    mask = torch.ones(N, sr.n_frames, dtype=torch.bool)
    mask[2::4, 1] = False
    options = {sr.frames[0]: {"rot_weight": 0.0}, sr.frames[2]: {"rot_weight": 0.0}}
    task = frames_task(T, sr.frames, mask=mask, frame_options=options, pos_tol=1e-5, rot_tol=1e-4, rot_weight=0.5)
    assert [t.judges_rotation for t in task.tasks] == [False, True, False, True]
    lam = torch.rand(N, dtype=torch.float64, generator=gen) * 0.1
    ev = task.evaluate(*frame_states(sr, x))
    e, J = ev.residual, ev.jacobian
    dq = held_step(J, e, lam * (e * e).sum(-1) + 1e-10, x, sr.lower, sr.upper)
    dq = dq * (0.3 / dq.abs().amax(-1, keepdim=True).clamp_min(0.3))
    mine = compiled.tree_steps(sr, task, x.numpy(), lam.numpy(), 0.3)
    assert np.abs(mine - dq.numpy()).max() < 1e-9
