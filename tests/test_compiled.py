"""The compiled LM engine (``batchik.solver.compiled``, ``engine="compiled"``): its kinematics against
Pinocchio, its step against the batched LM's, and its solves judged by Pinocchio."""

from __future__ import annotations

import importlib

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik.solver import compiled
from batchik.tasks import evaluate_frame_task, frame_task, held_step
from batchik.tasks.linalg import damped_step

from .conftest import robot


def _independent_frames(r: batchik.Robot, q: np.ndarray):
    """End-frame placements and LOCAL_WORLD_ALIGNED Jacobians from a Pinocchio model built here from
    the URDF (not the oracle's), the chain's joints filled from the variables by hand."""
    model = pin.buildModelFromXML(r.urdf_xml)
    data = model.createData()
    fid = model.getFrameId(r.ee)
    cmap, coff = r.chain_map.double().numpy(), r.chain_offset.double().numpy()
    R, p, J = [], [], []
    for qs in q:
        qc = cmap @ qs + coff
        x = pin.neutral(model)
        cols = np.zeros((model.nv, r.dof))
        for name, value, row in zip(r.chain_joint_names, qc, cmap):
            jm = model.joints[model.getJointId(name)]
            if jm.nq == 2:  # continuous: (cos, sin)
                x[jm.idx_q], x[jm.idx_q + 1] = np.cos(value), np.sin(value)
            else:
                x[jm.idx_q] = value
            cols[jm.idx_v] = row
        pin.framesForwardKinematics(model, data, x)
        oMb = data.oMf[model.getFrameId(r.base)]  # poses are in the robot's base link
        M = oMb.actInv(data.oMf[fid])
        Jf = pin.computeFrameJacobian(model, data, x, fid, pin.LOCAL_WORLD_ALIGNED)
        Rb = oMb.rotation
        R.append(M.rotation.copy())
        p.append(M.translation.copy())
        J.append(np.vstack([Rb.T @ Jf[:3], Rb.T @ Jf[3:]]) @ cols)
    return np.array(R), np.array(p), np.array(J)


@pytest.mark.parametrize("name", ["kinova", "tiago", "pr2_right_finger"])  # continuous, prismatic, mimic
def test_kernel_fk_and_jacobian_equal_pinocchios(name):
    r = robot(name)
    q = r.sample(16, generator=3).numpy()
    R, p, J = compiled.chain_states(r, q)
    R0, p0, J0 = _independent_frames(r, q)
    assert np.abs(R - R0).max() < 1e-10
    assert np.abs(p - p0).max() < 1e-10
    assert np.abs(J - J0).max() < 1e-10


@pytest.mark.parametrize("name", ["kinova", "xarm7", "so100"])  # 6, 7 and 5 joints: both normal forms
@pytest.mark.parametrize("rot_weight", [1.0, 0.0])
def test_one_step_equals_the_batched_lms_step(name, rot_weight):
    r = robot(name)
    N, max_step = 40, 0.3
    T = r.fk(r.sample(N, generator=1))
    q = r.sample(N, generator=2)
    j1, j2 = 1, 2
    q[::3, j1] = r.lower[j1]  # joints on a limit: the held rule
    q[1::3, j2] = r.upper[j2]
    task = frame_task(T, rot_weight=rot_weight, pos_weight=2.0 if rot_weight else 1.0)
    lam = torch.rand(N, dtype=torch.float64, generator=torch.Generator().manual_seed(4)) * 0.1
    e, J, _, _ = evaluate_frame_task(r, task, q)
    damping = lam * (e * e).sum(-1) + 1e-10  # the batched LM's damping in float64
    dq = held_step(J, e, damping, q, r.lower, r.upper)
    dq = dq * (max_step / dq.abs().amax(-1, keepdim=True).clamp_min(max_step))
    mine = compiled.lm_steps(r, task, q.numpy(), lam.numpy(), max_step)
    assert np.abs(mine - dq.numpy()).max() < 1e-9
    # the held rule did act: some rows differ from the plain damped step
    plain = damped_step(J, e, damping)
    plain = plain * (max_step / plain.abs().amax(-1, keepdim=True).clamp_min(max_step))
    assert np.abs(mine - plain.numpy()).max(-1).max() > 1e-6


def _counting(monkeypatch):
    calls = []

    def wrapped(*args, **kwargs):
        calls.append(args[2].shape)
        return compiled.compiled_lm(*args, **kwargs)

    monkeypatch.setattr(importlib.import_module("batchik.solver.pipeline"), "compiled_lm", wrapped)
    return calls


@pytest.mark.parametrize("name", ["kinova", "tiago"])
def test_engine_solves_200_targets_judged_by_pinocchio(name, monkeypatch):
    r = robot(name)
    calls = _counting(monkeypatch)
    T = r.fk(r.sample(200, generator=1234))
    res = batchik.solve(r, T, generator=5, engine="compiled")
    assert calls  # the compiled engine ran
    assert res.success.double().mean() >= 0.995
    # success is Pinocchio's verdict on the returned q
    v = r.oracle.judge(res.q.numpy(), r.oracle.task(T.numpy()), 1e-5, 1e-4)
    assert np.array_equal(v.success, res.success.numpy())


def test_position_only_and_float32_robot():
    r = robot("xarm7", torch.float32)
    T = r.fk(r.sample(30, generator=8))
    res = batchik.solve(r, T, generator=1, engine="compiled", rot_weight=0.0)
    assert res.q.dtype == torch.float32
    assert bool(res.success.all())
    assert res.rot_err.max() > 1e-3  # the rotation was free (7 joints, position only)


def test_the_same_generator_gives_the_same_answer_whatever_the_threads():
    r = robot("kinova")
    T = r.fk(r.sample(64, generator=77))
    a = batchik.solve(r, T, generator=9, engine="compiled", threads=1)
    b = batchik.solve(r, T, generator=9, engine="compiled", threads=2)
    c = batchik.solve(r, T, generator=10, engine="compiled", threads=1)
    assert torch.equal(a.q, b.q) and torch.equal(a.all_q, b.all_q)
    assert torch.equal(a.iterations, b.iterations)
    assert not torch.equal(a.all_q, c.all_q)


@pytest.mark.parametrize("name, j", [("xarm7", 1), ("kinova", 1)])
def test_a_target_beyond_a_limit_keeps_the_joint_on_it(name, j):
    r = robot(name)
    q = torch.where(torch.isfinite(r.neutral()), r.neutral(), torch.zeros(r.dof, dtype=torch.float64)) + 0.1
    q[j] = r.upper[j]
    beyond = q.clone()
    beyond[j] = r.upper[j] + 0.2
    T = r.fk(beyond[None])
    kw = dict(initial_q=q[None], seeds_per_target=1, restarts=False, generator=0)
    mine = batchik.solve(r, T, engine="compiled", **kw)
    ref = batchik.solve(r, T, engine="pinocchio", **kw)  # the same iteration on Pinocchio's kinematics
    assert not bool(mine.success[0])
    assert float(mine.q[0, j]) == float(r.upper[j])
    assert torch.allclose(mine.q, ref.q, atol=1e-8)
    assert abs(float(mine.pos_err[0] - ref.pos_err[0])) < 1e-9


def test_other_target_kinds_take_the_engine_they_took_before(monkeypatch):
    r = robot("kinova")
    calls = _counting(monkeypatch)
    T = r.fk(r.sample(5, generator=2))
    res = batchik.solve(r, T, generator=1, engine="compiled", free_axis="z")
    assert not calls
    assert bool(res.success.all())


def test_differentiable_solve_on_the_compiled_engine(one_thread):
    r = robot("kinova")
    T = r.fk(r.sample(3, generator=21)).requires_grad_(True)
    res = batchik.solve(r, T, generator=2, engine="compiled", differentiable=True)
    assert bool(res.success.all())
    res.q.sum().backward()
    assert torch.isfinite(T.grad).all() and T.grad.abs().sum() > 0


def test_auto_takes_the_compiled_engine_past_the_per_target_range_without_a_closed_form(monkeypatch):
    calls = _counting(monkeypatch)
    r = robot("kinova")
    T = r.fk(r.sample(300, generator=1))
    assert bool(batchik.solve(r, T[:100], generator=0).success.all()) and not calls  # few: the Pinocchio LM
    assert batchik.solve(r, T, generator=0).success.double().mean() >= 0.995 and len(calls) == 1
    p = robot("panda")  # a closed form: its branches, on the per-target engine
    batchik.solve(p, p.fk(p.sample(300, generator=1)), generator=0)
    assert len(calls) == 1
