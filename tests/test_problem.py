"""A problem as data (``batchik.problem``): task lists, their keyword equivalents, the problem file."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik import Bounds, FreeAxis, LimitMargin, Obstacles, Pose, Position, Posture, SelfCollision
from batchik.errors import FrameNotFoundError, InputError, InputTypeError
from batchik.loading import sub_robot

from .conftest import robot

TALOS_BASE = [0.1, 0.2, 1.0, 0.0, 0.0, 0.3826834323650898, 0.9238795325112867]  # 45 deg about z


@pytest.fixture(scope="module")
def talos_problem(tmp_path_factory):
    """Talos (floating base): 30 targets from the float64 FK of random configurations and a base pose,
    both soles as full poses, the left gripper's position, the right gripper's z axis; the task
    list, its problem file, and the targets ``(30, 4, 4, 4)`` in ``robot.frames`` order."""
    r = robot("talos", torch.float32)
    r64 = robot("talos")
    q = r64.sample(30, generator=0)
    T = r64.fk(q, base_pose=torch.tensor(TALOS_BASE, dtype=torch.float64).expand(30, 7)).numpy()
    col = {f: k for k, f in enumerate(r.frames)}
    spec = [("pose", "left_sole_link", {}), ("pose", "right_sole_link", {}), ("position", "gripper_left_base_link", {}),
            ("free_axis", "gripper_right_base_link", {"axis": "z"})]
    d = tmp_path_factory.mktemp("talos")
    kinds = {"pose": Pose, "position": Position, "free_axis": FreeAxis}
    tasks, entries = [], []
    for kind, frame, extra in spec:
        np.save(d / f"{frame}.npy", T[:, col[frame]])
        tasks.append(kinds[kind](frame, T[:, col[frame]], **extra))
        entries.append({"kind": kind, "frame": frame, "targets": f"{frame}.npy", **extra})
    (d / "P.json").write_text(json.dumps({"tasks": entries, "settings": {"seeds_per_target": 4}}))
    return r, tasks, d, T


def _pinocchio_errors(r, q: np.ndarray, base_pose: np.ndarray, T: np.ndarray):
    """Independent check on the URDF (Pinocchio's own free-flyer model, joints matched by name):
    per frame of ``r.frames`` the position error [m], the rotation angle [rad] and the angle between
    the z axes [rad] at the joints ``q`` and base pose ``base_pose (7,)``."""
    model = pin.buildModelFromUrdf(str(r.urdf_path), pin.JointModelFreeFlyer())
    data = model.createData()
    x = pin.neutral(model)
    x[:7] = base_pose
    values = dict(zip(r.joint_names, q)) | dict(r.locked)
    for j in range(2, model.njoints):  # (0: universe, 1: the free flyer)
        name, i = model.names[j], model.joints[j].idx_q
        if name in values:
            x[i] = values[name]
    pin.framesForwardKinematics(model, data, x)
    out = []
    for f, frame in enumerate(r.frames):
        M = data.oMf[model.getFrameId(frame)]
        Rt, pt = T[f, :3, :3], T[f, :3, 3]
        out.append((np.linalg.norm(M.translation - pt), np.linalg.norm(pin.log3(Rt.T @ M.rotation)),
                    np.arccos(np.clip(M.rotation[:, 2] @ Rt[:, 2], -1, 1))))
    return np.array(out)


def test_talos_task_list_and_problem_file_agree_and_pinocchio_confirms(talos_problem, tmp_path, capsys):
    from batchik import cli

    r, tasks, d, T = talos_problem
    res = batchik.solve(r, tasks, generator=0, seeds_per_target=4)
    assert res.frames == ("left_sole_link", "right_sole_link", "gripper_left_base_link", "gripper_right_base_link")
    assert res.pos_err.shape == res.rot_err.shape == (30, 4) and res.q.shape == (30, r.dof)
    assert [t["kind"] for t in res.task["frames"]] == ["pose", "pose", "position", "free_axis"]
    assert bool(res.success.all())

    assert cli.main(["solve", "--robot", "talos", "--problem", str(d / "P.json"), "--out", str(tmp_path / "S.npz")]) == 0
    assert "success    100.00%" in capsys.readouterr().out
    S = np.load(tmp_path / "S.npz")
    np.testing.assert_array_equal(S["q"], res.q.double().numpy())
    np.testing.assert_array_equal(S["base_pose"], res.base_pose.numpy())
    np.testing.assert_array_equal(S["pos_err"], res.pos_err.numpy())
    assert list(S["frames"]) == list(res.frames) and list(S["joint_names"]) == list(res.joint_names)

    # Pinocchio on the URDF, for a few rows: the errors the result reports, within the tolerances
    col = {f: k for k, f in enumerate(r.frames)}
    for b in (0, 13, 29):
        e = _pinocchio_errors(r, res.q[b].double().numpy(), res.base_pose[b].numpy(), T[b])
        for k, frame in enumerate(res.frames):
            pe, re, axis = e[col[frame]]
            assert pe <= 1e-5 and abs(pe - float(res.pos_err[b, k])) < 1e-9
            if k < 2:
                assert re <= 1e-4 and abs(re - float(res.rot_err[b, k])) < 1e-9
            elif k == 3:
                assert axis <= 1e-4 and abs(axis - float(res.rot_err[b, k])) < 1e-7


def test_talos_task_list_equals_its_keyword_call_and_a_subset_solves_the_legs(talos_problem):
    r, tasks, _, T = talos_problem
    res = batchik.solve(r, tasks, generator=3, seeds_per_target=4)
    kw = batchik.solve(r, T, generator=3, seeds_per_target=4, frame_options={
        "gripper_left_base_link": {"rot_weight": 0.0}, "gripper_right_base_link": {"free_axis": "z"}})
    assert torch.equal(res.q, kw.q) and torch.equal(res.base_pose, kw.base_pose)
    assert torch.equal(res.pos_err, kw.pos_err[:, [2, 3, 0, 1]])  # the task order, not the robot's

    legs = batchik.solve(r, tasks[:2], generator=0, seeds_per_target=4)  # a floating robot of the two soles
    assert legs.frames == ("left_sole_link", "right_sole_link") and legs.q.shape == (30, 12)
    assert all(n.startswith("leg_") for n in legs.joint_names) and bool(legs.success.all())
    one = sub_robot(r, ("left_sole_link",), frame_dim=False)  # floating, one frame, no frame dimension
    sole = batchik.solve(one, tasks[:1], generator=0, seeds_per_target=2)
    assert sole.pos_err.shape == (30, 1) and sole.task["frames"][0]["kind"] == "pose" and bool(sole.success.all())


def _targets(name: str, n: int, seed: int = 0) -> torch.Tensor:
    r = robot(name)
    return r.fk(r.sample(n, generator=seed))


@pytest.mark.parametrize("case", ["panda_pose", "ur5_position", "baxter_free_axis", "baxter_reordered", "tiago_locked"])
def test_task_list_equals_the_keyword_call(case):
    if case == "tiago_locked":
        r, q = robot("tiago"), robot("tiago").sample(6, generator=0)
        q[:, 0] = 0.15
        T = r.fk(q)
        tasks, kwargs = [Pose(r.ee, T)], {"locked": {"torso_lift_joint": 0.15}}
        res = batchik.solve(r, tasks, generator=5, seeds_per_target=4, **kwargs)
        again = batchik.solve(r, tasks, generator=5, seeds_per_target=4, **kwargs)  # the locked robot kept
        assert torch.equal(again.q, res.q) and res.locked == {"torso_lift_joint": 0.15}
    elif case == "panda_pose":
        r, T = robot("panda"), _targets("panda", 6)
        tasks, kwargs = [Pose("panda_hand_tcp", T, pos_tol=1e-4)], {"pos_tol": 1e-4}
    elif case == "ur5_position":
        r, T = robot("ur5"), _targets("ur5", 6)
        tasks, kwargs = [Position("tool0", T)], {"rot_weight": 0.0}
    else:
        r, T = robot("baxter"), _targets("baxter", 6)
        pair = [Pose("left_gripper", T[:, 0]), FreeAxis("right_gripper", T[:, 1], axis="x", rot_tol=1e-3)]
        tasks = pair if case == "baxter_free_axis" else pair[::-1]
        kwargs = {"frame_options": {"right_gripper": {"free_axis": "x", "rot_tol": 1e-3}}}
    res = batchik.solve(r, tasks, generator=5, seeds_per_target=4, **{k: v for k, v in kwargs.items() if k == "locked"})
    kw = batchik.solve(r, T, generator=5, seeds_per_target=4, **kwargs)
    assert torch.equal(res.q, kw.q) and torch.equal(res.success, kw.success) and bool(res.success.all())
    cols = [1, 0] if case == "baxter_reordered" else slice(None)
    want = kw.pos_err[:, None] if kw.pos_err.ndim == 1 else kw.pos_err[:, cols]
    assert torch.equal(res.pos_err, want) and res.frames == tuple(t.frame for t in tasks)


def test_collision_and_cost_tasks_equal_the_keyword_call():
    r = robot("panda")
    T = _targets("panda", 4, seed=1)
    world = {"spheres": [{"center": [0.45, 0.0, 0.35], "radius": 0.08}]}
    ref = r.neutral()
    res = batchik.solve(r, [Pose("panda_hand_tcp", T), SelfCollision(), Obstacles(world, margin=0.01),
                            Posture(ref.numpy(), 1e-2), LimitMargin(0.1, 1e-3)], generator=2, seeds_per_target=4)
    kw = batchik.solve(r, T, generator=2, seeds_per_target=4, self_collision=True, world=world, margin=0.01,
                       costs=[batchik.PostureCost(ref, 1e-2), batchik.LimitMarginCost(0.1, 1e-3)])
    assert torch.equal(res.q, kw.q) and torch.equal(res.collision_free, kw.collision_free)
    assert res.collision == kw.collision and res.collision["margin"] == 0.01


def test_mask_and_posture_by_name_map_onto_the_solved_robot():
    r = robot("baxter")
    T = _targets("baxter", 5, seed=2)
    mask = np.array([True, False, True, False, True])
    res = batchik.solve(r, [Pose("left_gripper", T[:, 0]), Pose("right_gripper", T[:, 1], mask=mask)],
                        generator=0, seeds_per_target=4)
    kw = batchik.solve(r, T, generator=0, seeds_per_target=4, frame_mask=np.stack([np.ones(5, bool), mask], 1))
    assert torch.equal(res.q, kw.q) and bool((res.pos_err[~torch.from_numpy(mask), 1] == 0).all())

    # One arm of Baxter: the robot of that frame (its 7 joints); a posture named by joint reaches it
    left = [n for n in r.joint_names if n.startswith("left_")]
    res = batchik.solve(r, [Pose("left_gripper", T[:, 0]), Posture({left[0]: 0.3}, 1e-2)], generator=0)
    assert res.joint_names == tuple(left) and res.q.shape == (5, 7) and res.pos_err.shape == (5, 1)
    cost = batchik.problem.to_arguments(r, [Pose("left_gripper", T[:, 0]), Posture({left[0]: 0.3})]).settings["costs"][0]
    assert cost.reference[0] == 0.3 and cost.joint_weights.tolist() == [1.0] + [0.0] * 6


@pytest.mark.parametrize("name", ["panda", "baxter"])
def test_differentiable_gradients_equal_the_keyword_call(name, one_thread):
    r = robot(name)
    T = _targets(name, 3, seed=4)
    T1 = T.clone().requires_grad_(True)
    kw = batchik.solve(r, T1, generator=0, seeds_per_target=2, differentiable=True)
    (g_kw,) = torch.autograd.grad((kw.q * torch.arange(1.0, r.dof + 1, dtype=kw.q.dtype)).sum(), T1)
    if name == "panda":
        T2 = T.clone().requires_grad_(True)
        res = batchik.solve(r, [Pose("panda_hand_tcp", T2)], generator=0, seeds_per_target=2, differentiable=True)
        (g,) = torch.autograd.grad((res.q * torch.arange(1.0, r.dof + 1, dtype=res.q.dtype)).sum(), T2)
    else:
        a, b = T[:, 0].clone().requires_grad_(True), T[:, 1].clone().requires_grad_(True)
        res = batchik.solve(r, [Pose("left_gripper", a), Pose("right_gripper", b)], generator=0, seeds_per_target=2,
                            differentiable=True)
        g = torch.stack(torch.autograd.grad((res.q * torch.arange(1.0, r.dof + 1, dtype=res.q.dtype)).sum(), [a, b]), 1)
    assert torch.equal(res.q.detach(), kw.q.detach()) and bool(res.success.all())
    assert float(g_kw.abs().max()) > 0
    torch.testing.assert_close(g, g_kw, rtol=1e-10, atol=1e-12)


def test_tasks_are_checked_when_made():
    T = np.tile(np.eye(4), (3, 1, 1))
    cases = [
        (lambda: Pose("", T), InputTypeError, "Pose.frame"),
        (lambda: Pose("a", np.zeros((3, 5))), InputError, "Pose.targets"),
        (lambda: Pose("a", T * 2), InputError, "Pose.targets"),
        (lambda: Pose("a", T, pos_tol=0), InputError, "Pose.pos_tol"),
        (lambda: Pose("a", T, mask=[True, False]), InputError, "Pose.mask"),
        (lambda: FreeAxis("a", T, axis="w"), InputError, "FreeAxis.axis"),
        (lambda: Bounds("a", T), InputError, "Bounds.pos_bounds"),
        (lambda: Bounds("a", T, pos_bounds=((0, 0, 1), (0, 0, 0))), InputError, "Bounds.pos_bounds"),
        (lambda: Obstacles({"spheres": [{"center": [0, 0], "radius": 1}]}), InputError, "Obstacles.world"),
        (lambda: Posture([0.0, np.nan]), InputError, "Posture.q"),
        (lambda: LimitMargin(-1), InputError, "LimitMargin.margin"),
    ]
    for make, err, argument in cases:
        with pytest.raises(err) as info:
            make()
        assert info.value.argument == argument and str(info.value).startswith(argument)
    assert Pose("a", np.eye(4)).rows == 1  # one pose: B = 1


def test_meaningless_task_lists_are_refused():
    r = robot("baxter")
    T = _targets("baxter", 3)
    left, right = T[:, 0], T[:, 1]
    cases = [
        ([Pose("left_gripper", left), Position("left_gripper", left)], InputError, "a second frame task on 'left_gripper'"),
        ([Pose("left_gripper", left), Pose("right_gripper", right[:2])], InputError, "has 2 targets"),
        ([Pose("left_grippr", left)], FrameNotFoundError, "close names: left_gripper"),
        ([SelfCollision()], InputError, "no frame task"),
        ([Pose("left_gripper", left), Obstacles({}), Obstacles({})], InputError, "a second Obstacles"),
        ([Pose("left_gripper", left), 3], InputTypeError, "tasks[1]: expected a task"),
        ([Pose("left_gripper", left, mask=np.zeros(3, bool))], InputError, "row 0 has no target"),
        ([Pose("left_gripper", left), Posture(np.zeros(3))], InputError, "expected (14,) values"),
    ]
    for tasks, err, text in cases:
        with pytest.raises(err, match=None) as info:
            batchik.solve(r, tasks)
        assert text in str(info.value), str(info.value)
    with pytest.raises(InputError, match="free_axis: given beside a task list; with tasks, say it with FreeAxis"):
        batchik.solve(r, [Pose("left_gripper", left)], free_axis="z")


_BAD_FILES = {
    "unknown kind": ({"tasks": [{"kind": "psoe", "frame": "panda_hand_tcp", "targets": "T.npy"}]},
                     "--problem: 'P.json': tasks[0]: unknown kind 'psoe' (did you mean 'pose'?)"),
    "unknown frame": ({"tasks": [{"kind": "pose", "frame": "panda_hnd_tcp", "targets": "T.npy"}]},
                      "--problem: 'P.json': tasks[0].frame: no link named 'panda_hnd_tcp' in the URDF; close names: "
                      "panda_hand_tcp"),
    "unknown key": ({"tasks": [{"kind": "pose", "frame": "panda_hand_tcp", "targets": "T.npy", "rot_tol2": 1}]},
                    "--problem: 'P.json': tasks[0]: pose: unknown key 'rot_tol2' (did you mean 'rot_tol'?)"),
    "unknown setting": ({"tasks": [{"kind": "pose", "frame": "panda_hand_tcp", "targets": "T.npy"}],
                         "settings": {"seeds": 4}}, "--problem: 'P.json': settings: unknown key 'seeds'"),
    "frame twice": ({"tasks": [{"kind": "pose", "frame": "panda_hand_tcp", "targets": "T.npy"},
                               {"kind": "position", "frame": "panda_hand_tcp", "targets": "T.npy"}]},
                    "--problem: 'P.json': tasks[1]: a second frame task on 'panda_hand_tcp' (tasks[0] is one)"),
    "B mismatch": ({"tasks": [{"kind": "pose", "frame": "panda_hand_tcp", "targets": "T.npy"},
                              {"kind": "position", "frame": "panda_link4", "targets": "T2.npy"}]},
                   "--problem: 'P.json': tasks[1]: Position('panda_link4') has 2 targets, Pose('panda_hand_tcp') "
                   "(tasks[0]) 3"),
    "missing targets file": ({"tasks": [{"kind": "pose", "frame": "panda_hand_tcp", "targets": "nope.npy"}]},
                             "--problem: 'P.json': tasks[0]: targets: no file"),
}


@pytest.mark.parametrize("case", list(_BAD_FILES))
def test_bad_problem_files_are_one_line_and_exit_2(case, tmp_path, monkeypatch, capsys):
    from batchik import cli

    spec, message = _BAD_FILES[case]
    monkeypatch.chdir(tmp_path)
    T = _targets("panda", 3).numpy()
    np.save("T.npy", T)
    np.save("T2.npy", T[:2])
    (tmp_path / "P.json").write_text(json.dumps(spec))
    assert cli.main(["solve", "--robot", "panda", "--problem", "P.json", "--out", "S.npz"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"batchik: error: {message}"), err
    assert not (tmp_path / "S.npz").exists()


def test_problem_file_paths_are_relative_to_it_and_flags_that_it_states_are_refused(tmp_path, capsys):
    from batchik import cli

    d = tmp_path / "p"
    d.mkdir()
    T = _targets("ur5", 4, seed=3).numpy()
    np.save(d / "T.npy", T)
    (d / "W.json").write_text(json.dumps({"spheres": [{"center": [0.0, 0.0, 1.5], "radius": 0.05}]}))
    (d / "P.json").write_text(json.dumps({"tasks": [
        {"kind": "bounds", "frame": "tool0", "targets": "T.npy", "pos_bounds": [[0, 0, -0.01], [0, 0, 0.01]]},
        {"kind": "obstacles", "world": "W.json"}, {"kind": "posture", "q": [0.0] * 6, "weight": 0.01}],
        "settings": {"seeds_per_target": 3}}))
    out = tmp_path / "S.npz"
    assert cli.main(["solve", "--robot", "ur5", "--problem", str(d / "P.json"), "--out", str(out)]) == 0, \
        capsys.readouterr().err
    S = np.load(out)
    assert S["pos_err"].shape == (4, 1) and S["collision_free"].all() and json.loads(str(S["task"]))["frames"][0][
        "kind"] == "bounds"
    capsys.readouterr()
    assert cli.main(["solve", "--robot", "ur5", "--problem", str(d / "P.json"), "--out", str(out),
                     "--free-axis", "z"]) == 2
    assert capsys.readouterr().err.startswith("batchik: error: --free-axis: with --problem, the problem file states it")
    assert cli.main(["solve", "--robot", "ur5", "--problem", str(d / "P.json"), "--targets", str(d / "T.npy"),
                     "--out", str(out)]) == 2
    assert "not allowed with argument" in capsys.readouterr().err
