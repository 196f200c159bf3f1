"""Relative frame targets: frame A's pose in frame B (batchik.tasks.relative, problem.Relative)."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik import cli
from batchik.errors import FrameNotFoundError, InputError
from batchik.kinematics import frame_states
from batchik.problem import Pose, Relative, load_problem
from batchik.tasks import FramesTask, frame_task
from batchik.tasks.relative import RelativeTask

from . import wholebody_reference as ref
from .conftest import robot

FRAMES = ["left_gripper", "right_gripper"]


def _baxter_targets(n: int, seed: int):
    """``q (n, dof)`` in the limits and the relative poses ``T_right^-1 T_left (n, 4, 4)`` of their
    FK, from the independent Pinocchio reference."""
    b = robot("baxter")
    rng = np.random.default_rng(seed)
    q = rng.uniform(np.asarray(b.lower64), np.asarray(b.upper64), (n, b.dof))
    T = ref.frame_poses(b.urdf_path, False, FRAMES, b.joint_names, q, None)
    return q, np.linalg.inv(T[:, 1]) @ T[:, 0]


def _relative_errors(q: np.ndarray, rel: np.ndarray):
    """``pos_err``, ``rot_err`` of ``T_right^-1 T_left`` at ``q`` against ``rel`` (Pinocchio, from the URDF)."""
    b = robot("baxter")
    T = ref.frame_poses(b.urdf_path, False, FRAMES, b.joint_names, q, None)
    got = np.linalg.inv(T[:, 1]) @ T[:, 0]
    pe = np.linalg.norm(got[:, :3, 3] - rel[:, :3, 3], axis=-1)
    re = np.array([np.linalg.norm(pin.log3(a[:3, :3].T @ c[:3, :3])) for a, c in zip(rel, got)])
    return pe, re


@pytest.mark.parametrize("kind", ["pose", "position", "free_axis"])
def test_relative_jacobian_matches_finite_differences_and_its_float64_mirror(kind):
    b = robot("baxter")  # float64
    _, rel = _baxter_targets(5, 0)
    q = torch.as_tensor(_baxter_targets(5, 1)[0])  # other configurations: the error is not zero
    inner = frame_task(torch.as_tensor(rel), free_axis="y" if kind == "free_axis" else None,
                       rot_weight=0.0 if kind == "position" else 0.7, pos_weight=1.3)
    task = FramesTask(tuple(frame_task(torch.as_tensor(np.tile(np.eye(4), (5, 1, 1)))) for _ in FRAMES),
                      mask=torch.zeros(5, 2, dtype=torch.bool), extras=(RelativeTask(inner, 0, 1, "l@r"),))
    ev = task.evaluate(*frame_states(b, q, True, compact=True), x=q, robot=b)
    m = ev.residual.shape[1] - 12  # (after the two masked frames' zero rows)
    assert m == {"pose": 6, "position": 3, "free_axis": 5}[kind]
    assert not ev.residual[:, :12].any()
    assert ev.pos_err.min() > 1e-3  # away from the target
    eps = 1e-6
    fd = torch.zeros_like(ev.jacobian)
    for j in range(b.dof):
        d = torch.zeros_like(q)
        d[:, j] = eps
        hi = task.evaluate(*frame_states(b, q + d, False), x=q + d, robot=b).residual
        lo = task.evaluate(*frame_states(b, q - d, False), x=q - d, robot=b).residual
        fd[:, :, j] = (hi - lo) / (2 * eps)
    assert torch.allclose(ev.jacobian, fd, atol=1e-7), (ev.jacobian - fd).abs().max()
    assert ev.jacobian[:, 12:].abs().amax(-1).min() > 1e-3  # (every row depends on the joints)
    # The polish's float64 mirror on Pinocchio's placements and Jacobians is the same residual.
    R, p, J = b.oracle.frames(q.numpy(), jacobian=True)
    e64, J64 = task.residual64(R, p, J)
    np.testing.assert_allclose(e64, ev.residual.numpy(), atol=1e-12)
    np.testing.assert_allclose(J64, ev.jacobian.numpy(), atol=1e-12)
    # The judge's relative pose error is Pinocchio's (from the URDF, independently).
    pe, re = task.judge(R, p)
    want_pe, want_re = _relative_errors(q.numpy(), rel)
    np.testing.assert_allclose(pe[:, 2], want_pe, atol=1e-12)
    if kind == "pose":
        np.testing.assert_allclose(re[:, 2], want_re, atol=1e-12)


def test_relative_solve_reaches_targets_that_pinocchio_confirms():
    b = robot("baxter", torch.float32)
    _, rel = _baxter_targets(16, 2)
    res = batchik.solve(b, [Relative("left_gripper", "right_gripper", rel)], generator=0)
    assert res.frames == ("left_gripper@right_gripper",) and res.pos_err.shape == (16, 1)
    assert res.task["frames"][0]["kind"] == "relative_pose"
    assert bool(res.success.all())
    q = res.q.double().numpy()
    pe, re = _relative_errors(q, rel)
    assert (pe <= 1e-5).all() and (re <= 1e-4).all()
    assert ref.within_limits(b.urdf_path, False, b.joint_names, q).all()
    np.testing.assert_allclose(res.pos_err[:, 0].numpy(), pe, atol=1e-9)


def test_relative_beside_a_pose_task_reports_both_in_task_order():
    """A Pose on the right gripper and the left one's position relative to it: both frames land,
    and the errors come in the task order (the relative task's column after the frames')."""
    b = robot("baxter", torch.float32)
    q0, rel = _baxter_targets(8, 3)
    T = ref.frame_poses(b.urdf_path, False, FRAMES, b.joint_names, q0, None)
    tasks = [Relative("left_gripper", "right_gripper", rel, kind="position", pos_tol=1e-4),
             Pose("right_gripper", T[:, 1])]
    res = batchik.solve(b, tasks, generator=0)
    assert res.frames == ("left_gripper@right_gripper", "right_gripper")
    assert bool(res.success.all())
    q = res.q.double().numpy()
    pe, _ = _relative_errors(q, rel)
    Tq = ref.frame_poses(b.urdf_path, False, FRAMES, b.joint_names, q, None)
    np.testing.assert_allclose(res.pos_err[:, 0].numpy(), pe, atol=1e-9)
    np.testing.assert_allclose(res.pos_err[:, 1].numpy(), np.linalg.norm(Tq[:, 1, :3, 3] - T[:, 1, :3, 3], axis=-1),
                               atol=1e-9)
    assert (pe <= 1e-4).all()
    assert np.linalg.norm(Tq[:, 0, :3, 3] - T[:, 0, :3, 3], axis=-1).max() <= 2e-4  # left follows: same relative pose


def test_an_unreachable_relative_target_is_not_claimed():
    b = robot("baxter", torch.float32)
    _, rel = _baxter_targets(4, 4)
    rel[:2, :3, 3] += [5.0, 0.0, 0.0]  # 5 m apart: beyond the two arms' reach
    res = batchik.solve(b, [Relative("left_gripper", "right_gripper", rel)], generator=0, seeds_per_target=2,
                        max_iters=30)
    assert not bool(res.success[:2].any()) and bool(res.success[2:].all())
    pe, _ = _relative_errors(res.q.double().numpy(), rel)
    np.testing.assert_allclose(res.pos_err[:, 0].numpy(), pe, atol=1e-9)


def test_relative_bad_input_is_refused_clearly():
    _, rel = _baxter_targets(2, 5)
    b = robot("baxter", torch.float32)
    with pytest.raises(InputError, match="seen from itself"):
        Relative("left_gripper", "left_gripper", rel)
    with pytest.raises(InputError, match="Relative.kind"):
        Relative("left_gripper", "right_gripper", rel, kind="bounds")
    with pytest.raises(FrameNotFoundError) as exc:
        batchik.solve(b, [Relative("left_grippr", "right_gripper", rel)])
    assert exc.value.argument == "tasks[0].frame" and "left_gripper" in str(exc.value)
    with pytest.raises(InputError, match="has 2 targets"):
        batchik.solve(b, [Pose("right_gripper", np.tile(np.eye(4), (3, 1, 1))),
                          Relative("left_gripper", "right_gripper", rel)])


def test_problem_file_relative_kind_and_cli_refusal(tmp_path, capsys):
    _, rel = _baxter_targets(3, 6)
    np.save(tmp_path / "R.npy", rel)
    spec = {"tasks": [{"kind": "relative", "frame": "left_gripper", "relative_to": "right_gripper", "targets": "R.npy",
                       "relative_kind": "free_axis", "axis": "x", "rot_tol": 1e-3}]}
    (tmp_path / "P.json").write_text(json.dumps(spec))
    tasks, _ = load_problem(tmp_path / "P.json")
    (task,) = tasks
    assert isinstance(task, Relative) and task.kind == "free_axis" and task.axis == "x" and task.rot_tol == 1e-3
    np.testing.assert_array_equal(task.targets, rel)
    spec["tasks"][0]["relative_to"] = "left_gripper"
    (tmp_path / "P.json").write_text(json.dumps(spec))
    assert cli.main(["solve", "--robot", "baxter", "--problem", str(tmp_path / "P.json"),
                     "--out", str(tmp_path / "S.npz")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "tasks[0]: Relative.relative_to: 'left_gripper' seen from itself" in err, err
