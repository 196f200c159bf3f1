"""The task layer: each frame task's residual, exact Jacobian, float64 mirror and judgement, the
shared linear algebra, and the free-axis / bounds acceptance runs (checked without batchik)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik.lie import se3_exp
from batchik.tasks import (
    BoundsTask,
    FreeAxisTask,
    PoseTask,
    PositionTask,
    damped_step,
    evaluate_frame_task,
    frame_task,
    held_joints,
    held_step,
    null_space_projector,
    pseudo_inverse,
)

from .conftest import robot, run_cli_cases


def _targets(r, n, seed):
    return r.fk(r.sample(n, generator=seed))


def _tasks(T):
    """One task of every kind for targets ``T (N, 4, 4)``; bounds wide enough that some components
    of a random configuration fall inside and some outside."""
    N = T.shape[0]
    g = torch.Generator().manual_seed(5)
    lo = -0.3 * torch.rand(N, 3, generator=g, dtype=T.dtype)
    hi = 0.3 * torch.rand(N, 3, generator=g, dtype=T.dtype)
    return {
        "pose": frame_task(T, pos_weight=1.0, rot_weight=0.5),
        "position": frame_task(T, rot_weight=0.0, pos_weight=2.0),
        "free_x": frame_task(T, free_axis="x"),
        "free_y": frame_task(T, free_axis="y", rot_weight=0.7),
        "free_z": frame_task(T, free_axis="z"),
        "bounds": frame_task(T, pos_bounds=(lo, hi), rot_bounds=(lo * 3, hi * 3)),
        "bounds_pos_only": frame_task(T, pos_bounds=(lo, hi), rot_weight=0.0),
    }


def _central_differences(fn, q, h=1e-6):
    eye = torch.eye(q.shape[-1], dtype=q.dtype)
    return torch.stack([(fn(q + h * d) - fn(q - h * d)) / (2 * h) for d in eye], dim=-1)


KINDS = ["pose", "position", "free_x", "free_y", "free_z", "bounds", "bounds_pos_only"]


@pytest.mark.parametrize("name", ["panda", "ur5", "so101"])
@pytest.mark.parametrize("kind", KINDS)
def test_jacobian_of_every_task_matches_finite_differences(name, kind):
    r = robot(name)
    q = r.sample(8, generator=1)
    task = _tasks(_targets(r, 8, 2))[kind]
    ev = evaluate_frame_task(r, task, q)
    fd = _central_differences(lambda x: evaluate_frame_task(r, task, x, jacobian=False).residual, q)
    torch.testing.assert_close(ev.jacobian, fd, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("kind", KINDS)
def test_the_float64_mirror_and_the_judge_agree_with_the_torch_task(kind):
    """residual64 (the polish's) equals evaluate; judge (numpy, Pinocchio's placements) gives the
    errors evaluate reports; both at random configurations and at small angles (series branches)."""
    r = robot("panda")
    q = r.sample(16, generator=3)
    T = _targets(r, 16, 4)
    T[8:] = r.fk(q[8:]) @ se3_exp(1e-4 * torch.randn(8, 6, generator=torch.Generator().manual_seed(0), dtype=T.dtype))
    task = _tasks(T)[kind]
    ev = evaluate_frame_task(r, task, q)
    R, p, J = r.oracle.frames(q.numpy(), jacobian=True)
    e64, J64 = task.residual64(R, p, J)
    np.testing.assert_allclose(e64, ev.residual.numpy(), atol=1e-10, rtol=1e-9)
    np.testing.assert_allclose(J64, ev.jacobian.numpy(), atol=1e-8, rtol=1e-8)  # both within 3e-9 of FD
    pe, re = task.judge(R, p)
    np.testing.assert_allclose(pe, ev.pos_err.numpy(), atol=1e-12, rtol=1e-9)
    np.testing.assert_allclose(re, ev.rot_err.numpy(), atol=1e-10, rtol=1e-8)


def test_judged_errors_follow_their_definitions():
    """pose: |p - p_t| and |log3(R_t^T R)|; free axis: the angle between the axes; bounds: the
    largest excess outside the box, with its rotation part from Pinocchio's log3."""
    r = robot("ur5")
    q = r.sample(20, generator=6)
    T = _targets(r, 20, 7)
    R, p, _ = r.oracle.frames(q.numpy())
    Tn = T.numpy()
    tasks = _tasks(T)
    pe, re = tasks["pose"].judge(R, p)
    np.testing.assert_allclose(pe, np.linalg.norm(p - Tn[:, :3, 3], axis=-1))
    np.testing.assert_allclose(re, [np.linalg.norm(pin.log3(a.T @ b)) for a, b in zip(Tn[:, :3, :3], R)], atol=1e-12)
    _, re = tasks["free_y"].judge(R, p)
    cos = np.clip((R[:, :, 1] * Tn[:, :3, 1]).sum(-1), -1, 1)
    np.testing.assert_allclose(re, np.arccos(cos), atol=1e-7)
    b = tasks["bounds"]
    pe, re = b.judge(R, p)
    dp = np.einsum("nji,nj->ni", Tn[:, :3, :3], p - Tn[:, :3, 3])
    w = np.stack([pin.log3(a.T @ c) for a, c in zip(Tn[:, :3, :3], R)])
    lo, hi, rlo, rhi = (x.numpy() for x in (b.pos_lo, b.pos_hi, b.rot_lo, b.rot_hi))
    want_p = np.array([max(0.0, *(lo[i] - dp[i]), *(dp[i] - hi[i])) for i in range(20)])
    want_r = np.array([max(0.0, *(rlo[i] - w[i]), *(w[i] - rhi[i])) for i in range(20)])
    np.testing.assert_allclose(pe, want_p, atol=1e-12)
    np.testing.assert_allclose(re, want_r, atol=1e-12)


def test_free_axis_residual_is_the_axis_angle_and_vanishes_only_when_aligned():
    r = robot("panda")
    q = r.sample(4, generator=8)
    T = r.fk(q)
    for angle in (0.3, 1.5, 3.0):  # rotate the target about its x: the z axes are `angle` apart
        turn = torch.zeros(4, 6, dtype=T.dtype)
        turn[:, 3] = angle
        task = frame_task(T @ se3_exp(turn), free_axis="z")
        ev = evaluate_frame_task(r, task, q)
        torch.testing.assert_close(ev.residual[:, 3:].norm(dim=-1), torch.full((4,), angle, dtype=T.dtype))
        torch.testing.assert_close(ev.rot_err, torch.full((4,), angle, dtype=T.dtype))
    spin = torch.zeros(4, 6, dtype=T.dtype)
    spin[:, 5] = 2.0  # about z itself: free
    ev = evaluate_frame_task(r, frame_task(T @ se3_exp(spin), free_axis="z"), q)
    assert float(ev.residual.abs().max()) < 1e-12


def test_bounds_residual_is_zero_inside_the_box_and_the_excess_outside():
    r = robot("ur5")
    q = r.sample(3, generator=9)
    T = r.fk(q)
    shift = torch.zeros(3, 6, dtype=T.dtype)
    shift[:, 2] = -0.05  # the frame sits 5 cm along the target's +z
    Tt = T @ se3_exp(shift)
    inside = frame_task(Tt, pos_bounds=((0, 0, 0), (0, 0, 0.08)))
    ev = evaluate_frame_task(r, inside, q)
    assert float(ev.residual.abs().max()) < 1e-12 and float(ev.pos_err.max()) < 1e-12
    assert float(ev.jacobian[:, 2].abs().max()) == 0.0  # z is strictly inside its interval: no pull
    outside = frame_task(Tt, pos_bounds=((0, 0, 0), (0, 0, 0.03)))
    ev = evaluate_frame_task(r, outside, q)
    torch.testing.assert_close(ev.pos_err, torch.full((3,), 0.02, dtype=T.dtype))
    torch.testing.assert_close(ev.residual[:, 2], torch.full((3,), 0.02, dtype=T.dtype))


def test_task_arguments_are_checked():
    T = _targets(robot("panda"), 2, 1)
    with pytest.raises(batchik.InputError, match="free_axis"):
        frame_task(T, free_axis="w")
    with pytest.raises(batchik.InputError, match="pos_bounds"):
        frame_task(T, pos_bounds=((0, 0, 1), (0, 0, 0)))
    with pytest.raises(batchik.InputError, match=r"pos_bounds: lo has shape \(2,\)"):
        frame_task(T, pos_bounds=((0, 0), (0, 0, 0)))
    with pytest.raises(batchik.InputTypeError, match="rot_bounds"):
        frame_task(T, rot_bounds=0.1)
    with pytest.raises(batchik.InputError, match="free_axis"):
        frame_task(T, free_axis="z", pos_bounds=((0, 0, 0), (0, 0, 0)))
    with pytest.raises(batchik.InputError, match="rot_weight"):
        frame_task(T, free_axis="z", rot_weight=0.0)
    err = pytest.raises(batchik.InputError, frame_task, T, pos_bounds=((0, 0, np.nan), (0, 0, 1)))
    assert err.value.argument == "pos_bounds"
    assert isinstance(frame_task(T), PoseTask) and isinstance(frame_task(T, rot_weight=0), PositionTask)
    assert isinstance(frame_task(T, free_axis="y"), FreeAxisTask)
    assert isinstance(frame_task(T, rot_bounds=((0, 0, -1), (0, 0, 1))), BoundsTask)


def test_task_rows_take_and_cat():
    T = _targets(robot("panda"), 5, 2)
    task = _tasks(T)["bounds"]
    part = task.take(torch.tensor([4, 0]))
    assert part.rows == 2 and torch.equal(part.pos_lo[0], task.pos_lo[4])
    both = part.cat(task.take(slice(1, 3)))
    assert both.rows == 4 and torch.equal(both.R[2], task.R[1])
    assert task.to(torch.float32).pos_hi.dtype == torch.float32


# ----- the shared linear algebra -----------------------------------------------------------------
@pytest.mark.parametrize("m, n", [(6, 7), (6, 6), (5, 7), (6, 5)])
def test_pseudo_inverse_matches_the_svd_definition(m, n):
    g = torch.Generator().manual_seed(m * 10 + n)
    J = torch.randn(12, m, n, generator=g, dtype=torch.float64)
    d = 1e-3
    U, s, Vh = torch.linalg.svd(J, full_matrices=False)
    ref = Vh.transpose(1, 2) @ ((s / (s * s + d))[..., None] * U.transpose(1, 2))
    torch.testing.assert_close(pseudo_inverse(J, d), ref, atol=1e-10, rtol=1e-9)
    torch.testing.assert_close(pseudo_inverse(J, d, cholesky=True), ref, atol=1e-9, rtol=1e-8)
    torch.testing.assert_close(pseudo_inverse(J, 0.0), torch.linalg.pinv(J), atol=1e-10, rtol=1e-9)
    e = torch.randn(12, m, generator=g, dtype=torch.float64)
    torch.testing.assert_close(damped_step(J, e, torch.full((12,), d, dtype=torch.float64)), -(ref @ e[..., None])[..., 0])


def test_null_space_projector_annihilates_the_task():
    J = torch.randn(10, 6, 7, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    N = null_space_projector(J, pseudo_inverse(J, 0.0))
    assert float((J @ N).abs().max()) < 1e-12
    torch.testing.assert_close(N @ N, N)


def test_held_joints_and_the_held_step():
    lo, hi = torch.tensor([-1.0, -1.0, -math.inf]), torch.tensor([1.0, 1.0, math.inf])
    q = torch.tensor([[-1.0, 1.0, 5.0], [0.0, 1.0, -1e9]])
    step = torch.tensor([[-0.1, -0.1, 1.0], [0.3, 0.2, -1.0]])
    assert held_joints(q, lo, hi, step).tolist() == [[True, False, False], [False, True, False]]
    assert held_joints(q, lo, hi).tolist() == [[True, True, False], [False, True, False]]
    J = torch.randn(2, 2, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    e = torch.randn(2, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    q64 = torch.tensor([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    dq = held_step(J, e, torch.full((2,), 1e-9, dtype=torch.float64), q64, lo.double(), hi.double(), rounds=3)
    assert not bool(held_joints(q64, lo.double(), hi.double(), dq).any())  # nothing pushed outwards


# ----- acceptance: free axis and bounds through the CLI, checked independently --------------------
def _independent_model(name):
    r = robot(name)
    model = pin.buildModelFromXML(r.urdf_xml)
    return r, model, model.createData()


def _independent_frames(name, q):
    """Base-frame placements of the end frame, from a Pinocchio model built here (not the oracle)."""
    r, model, data = _independent_model(name)
    ids = [model.joints[model.getJointId(j)] for j in r.joint_names]
    base, ee = model.getFrameId(r.base, pin.BODY), model.getFrameId(r.ee, pin.BODY)
    out = []
    for x in q:
        qp = pin.neutral(model)
        for jm, v in zip(ids, x):
            if jm.nq == 2:
                qp[jm.idx_q], qp[jm.idx_q + 1] = math.cos(v), math.sin(v)
            else:
                qp[jm.idx_q] = v
        pin.framesForwardKinematics(model, data, qp)
        out.append((data.oMf[base].actInv(data.oMf[ee])).homogeneous)
    return np.stack(out)


def _free_axis_targets(name):
    r = robot(name)
    T = r.fk(r.sample(400, generator=21))
    spin = torch.zeros(400, 6, dtype=T.dtype)
    spin[:, 5] = torch.rand(400, generator=torch.Generator().manual_seed(22), dtype=T.dtype) * 2 * math.pi - math.pi
    return T @ se3_exp(spin)


def _bounds_targets():
    r = robot("ur5")
    T = r.fk(r.sample(400, generator=31))
    back = torch.zeros(400, 6, dtype=T.dtype)
    back[:, 2] = -0.08 * torch.rand(400, generator=torch.Generator().manual_seed(32), dtype=T.dtype)
    return T @ se3_exp(back)  # the reached frame lies 0-8 cm along the target's +z


@pytest.fixture(scope="module")
def cli_solved(tmp_path_factory) -> dict:
    """``{case: (targets, the npz's arrays)}`` of the ``batchik solve`` commands of the tests
    below, run one after the other in one real process (the imports are paid once)."""
    cases = {("free z", name): (name, _free_axis_targets(name), ["--free-axis", "z"]) for name in ("panda", "so101")}
    cases["bounds"] = ("ur5", _bounds_targets(), ["--pos-bounds", "0", "0", "0", "0", "0", "0.08"])
    commands = []
    for robot_name, targets, flags in cases.values():
        d = tmp_path_factory.mktemp("solve")
        np.save(d / "T.npy", targets.numpy())
        commands.append((["solve", "--robot", robot_name, "--targets", d / "T.npy", "--out", d / "S.npz", *flags], d))
    solved = {}
    for case, (argv, d), proc in zip(cases, commands, run_cli_cases(commands)):
        assert proc.returncode == 0, proc.stderr
        solved[case] = (cases[case][1], dict(np.load(d / "S.npz", allow_pickle=False)))
    return solved


def _within_limits(name, q):
    r = robot(name)
    return np.all((q >= np.array(r.lower64)) & (q <= np.array(r.upper64)), axis=-1)


@pytest.mark.parametrize("name", ["panda", "so101"])
def test_cli_free_axis_z_solves_995_percent_checked_independently(cli_solved, name):
    """400 reachable poses turned by random angles about their own z; >= 99.5% at 1e-5 m /
    1e-4 rad (position and the angle between the z axes), inside the limits, no false claim."""
    T, out = cli_solved[("free z", name)]
    F = _independent_frames(name, out["q"].astype(np.float64))
    Tn = T.numpy()
    pos = np.linalg.norm(F[:, :3, 3] - Tn[:, :3, 3], axis=-1)
    angle = np.arccos(np.clip((F[:, :3, 2] * Tn[:, :3, 2]).sum(-1), -1, 1))
    ok = (pos <= 1e-5) & (angle <= 1e-4) & _within_limits(name, out["q"].astype(np.float64))
    assert ok.mean() >= 0.995, ok.mean()
    assert not np.any(out["success"] & ~ok)  # no false claims
    np.testing.assert_allclose(out["rot_err"], angle, atol=2e-7)


def test_cli_position_bounds_solve_995_percent_inside_the_box(cli_solved):
    """UR5: 400 targets that a configuration reaches 0-8 cm short along the target's z; the box
    [0, 0, 0] - [0, 0, 0.08] in the target frame; every answer inside it (within the tolerances)."""
    T, out = cli_solved["bounds"]
    F = _independent_frames("ur5", out["q"].astype(np.float64))
    Tn = T.numpy()
    dp = np.einsum("nji,nj->ni", Tn[:, :3, :3], F[:, :3, 3] - Tn[:, :3, 3])
    w = np.stack([pin.log3(a.T @ b) for a, b in zip(Tn[:, :3, :3], F[:, :3, :3])])
    lo, hi = np.array([0, 0, 0.0]), np.array([0, 0, 0.08])
    inside = np.all((dp >= lo - 1e-5) & (dp <= hi + 1e-5), axis=-1) & np.all(np.abs(w) <= 1e-4, axis=-1)
    ok = inside & _within_limits("ur5", out["q"].astype(np.float64))
    assert ok.mean() >= 0.995, ok.mean()
    assert not np.any(out["success"] & ~ok)
    # the solver stops at the box, not at its centre: many answers sit well off the middle
    assert np.mean(np.abs(dp[ok, 2] - 0.04) > 0.02) > 0.3


# ----- review follow-ups ------------------------------------------------------------------------
def test_cli_dataset_records_the_free_axis(tmp_path):
    from batchik import cli
    from batchik.datasets import read_manifest

    out = tmp_path / "d"
    assert cli.main(["dataset", "--robot", "ur5", "--n", "6", "--seeds", "2", "--workers", "1", "--progress", "none",
                     "--free-axis", "z", "--out", str(out)]) == 0
    assert read_manifest(out).settings.task == {"free_axis": "z"}


def test_numpy_seeds_work_with_differentiable_and_a_single_target():
    r = robot("ur5")
    q = r.sample(1, generator=4)
    X = r.fk(q)[0].clone().requires_grad_(True)
    res = batchik.solve(r, X, initial_q=q[0].numpy(), seeds_per_target=1, differentiable=True)
    assert bool(res.success.all())
    (g,) = torch.autograd.grad(res.q.sum(), X)
    assert bool(torch.isfinite(g).all())


def test_distinct_solutions_of_a_locked_solve_take_the_unlocked_robot():
    from batchik.solver.distinct import distinct_solutions

    tiago = batchik.load_robot("tiago")
    q = tiago.sample(4, generator=2)
    q[:, 0] = 0.15
    T = tiago.fk(q)
    res = batchik.solve(tiago, T, locked={"torso_lift_joint": 0.15}, generator=0, stop_when_solved=False)
    sols = distinct_solutions(tiago, T, res)
    assert sols.q.shape[1] == tiago.dof - 1 and bool(sols.success.any())


def test_the_free_axis_gradient_is_finite_when_the_axes_agree():
    r = robot("panda")
    q = r.sample(3, generator=5).requires_grad_(True)
    T = r.fk(q.detach())
    e = evaluate_frame_task(r, frame_task(T, free_axis="z"), q, jacobian=False).residual
    (g,) = torch.autograd.grad((e * e).sum() + e.sum(), q)
    assert bool(torch.isfinite(g).all())


def test_posture_paths_with_a_free_axis_drive_the_free_axis_task():
    from batchik import paths

    r = robot("panda", torch.float32)
    q0 = r.sample(4, generator=6)
    T0 = r.fk(q0).double()
    T1 = T0.clone()
    T1[:, :3, 3] += 0.02
    wp = paths.interpolate_path(T0, T1, 5, mode="straight")
    spin = torch.zeros(4, 5, 6, dtype=torch.float64)
    spin[..., 5] = torch.linspace(0, 1.0, 5, dtype=torch.float64)
    res = paths.solve_path(r, wp @ se3_exp(spin), q_start=q0, posture=r.neutral(), free_axis="z", generator=0)
    assert res.success.float().mean() >= 0.9
