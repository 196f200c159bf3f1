"""Every entry point takes the task list of ``batchik.solve`` (``batchik.problem``): each call equals
the keyword call it stands for (one translation, ``problem.to_arguments``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import batchik
from batchik import FreeAxis, Pose, Position, SelfCollision, paths, velocity
from batchik.errors import InputError
from batchik.loading import sub_robot

from .conftest import robot


def _waypoints(r, K: int, W: int, seed: int = 0) -> torch.Tensor:
    """``(K, W, [F,] 4, 4)``: the float64 FK along straight joint-space lines between random
    configurations (every waypoint reachable on a continuous branch)."""
    q0, q1 = r.sample(K, generator=seed), r.sample(K, generator=seed + 1)
    t = torch.linspace(0, 1, W, dtype=torch.float64)[None, :, None]
    q = q0[:, None] + 0.15 * t * (q1 - q0)[:, None]
    return r.fk(q.reshape(K * W, -1)).reshape(K, W, *r.fk(q0[:1]).shape[1:])


@pytest.mark.parametrize("case", ["panda_pose", "ur5_position", "baxter_free_axis"])
def test_solve_path_task_list_equals_the_keyword_call(case):
    if case == "panda_pose":
        r = robot("panda")
        wp = _waypoints(r, 3, 4)
        tasks, kw = [Pose("panda_hand_tcp", wp, pos_tol=1e-4)], {"pos_tol": 1e-4}
    elif case == "ur5_position":
        r = robot("ur5")
        wp = _waypoints(r, 3, 4)
        tasks, kw = [Position("tool0", wp)], {"rot_weight": 0.0}
    else:
        r = robot("baxter")
        wp = _waypoints(r, 2, 3)  # (K, W, 2, 4, 4): left_gripper, right_gripper
        tasks = [FreeAxis("right_gripper", wp[:, :, 1], axis="x"), Pose("left_gripper", wp[:, :, 0])]
        kw = {"frame_options": {"right_gripper": {"free_axis": "x"}}}
    res = paths.solve_path(r, tasks, generator=2)
    ref = paths.solve_path(r, wp, generator=2, **kw)
    assert torch.equal(res.q, ref.q) and torch.equal(res.success, ref.success) and bool(res.success.all())
    if case == "baxter_free_axis":
        assert res.frames == ("right_gripper", "left_gripper")
        assert torch.equal(res.pos_err, ref.pos_err[..., [1, 0]])
    else:
        assert res.frames == (tasks[0].frame,) and torch.equal(res.pos_err, ref.pos_err[..., None])


def test_solve_path_task_list_on_talos_solves_the_robot_of_its_frames():
    r = robot("talos")
    base = torch.tensor([0.1, 0.2, 1.0, 0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    q = r.sample(2, generator=0)
    T = r.fk(q, base_pose=base.expand(2, 7))  # (2, F, 4, 4), robot.frames order
    col = {f: k for k, f in enumerate(r.frames)}
    wp = T[:, None].expand(2, 3, *T.shape[1:])  # both feet still over 3 waypoints
    legs = ("left_sole_link", "right_sole_link")
    tasks = [Pose(f, wp[:, :, col[f]]) for f in legs]
    res = paths.solve_path(r, tasks, generator=0)
    sub = sub_robot(r, legs, frame_dim=True)
    ref = paths.solve_path(sub, wp[:, :, [col[f] for f in legs]], generator=0)
    assert torch.equal(res.q, ref.q) and torch.equal(res.base_pose, ref.base_pose)
    assert res.q.shape == (2, 3, 12) and res.frames == legs and bool(res.success.all())


def test_solve_path_refuses_what_paths_do_not_take():
    r = robot("panda")
    wp = _waypoints(r, 2, 3)
    cases = [
        ([Pose("panda_hand_tcp", wp[:, 0])], "expected waypoints (K, W, 4, 4)"),
        ([Pose("panda_hand_tcp", wp, mask=np.ones(2, bool))], "solve_path takes no mask"),
        ([Pose("panda_hand_tcp")], "has no targets; solve_path needs them"),
    ]
    for tasks, text in cases:
        with pytest.raises(InputError) as info:
            paths.solve_path(r, tasks)
        assert text in str(info.value) and info.value.argument == "tasks[0]", str(info.value)
    with pytest.raises(InputError, match="free_axis: given beside a task list"):
        paths.solve_path(r, [Pose("panda_hand_tcp", wp)], free_axis="z")
    with pytest.raises(InputError, match="takes .B, 4, 4. or .B, 7.") as info:
        batchik.solve(r, [Pose("panda_hand_tcp", wp)])


@pytest.mark.parametrize("name", ["panda", "baxter"])
def test_velocity_step_and_track_task_list_equal_the_keyword_call(name):
    r = robot(name)
    q0 = r.sample(4, generator=1)
    T = r.fk(r.sample(4, generator=2))
    if name == "panda":
        tasks = [Pose("panda_hand_tcp", T)]
        ref_step = velocity.step(r, q0, T, dt=0.1)
        ref = velocity.track(r, q0, T, max_steps=5, keep_history=True)
        got_step = velocity.step(r, q0, tasks, dt=0.1)
        got = velocity.track(r, q0, tasks, max_steps=5, keep_history=True)
        assert torch.equal(got_step, ref_step) and torch.equal(got.q, ref.q) and torch.equal(got.error, ref.error)
        return
    # Baxter's left arm alone: its 7 joints move, the right arm's stay where they are
    left = sub_robot(r, ("left_gripper",), frame_dim=False)
    cols = [r.joint_names.index(n) for n in left.joint_names]
    tasks = [Pose("left_gripper", T[:, 0])]
    ref_step = velocity.step(left, q0[:, cols], T[:, 0], dt=0.1)
    got_step = velocity.step(r, q0, tasks, dt=0.1)
    assert got_step.shape == q0.shape and torch.equal(got_step[:, cols], ref_step)
    rest = [k for k in range(r.dof) if k not in cols]
    assert torch.equal(got_step[:, rest], q0[:, rest])
    ref = velocity.track(left, q0[:, cols], T[:, 0], max_steps=5, keep_history=True)
    got = velocity.track(r, q0, tasks, max_steps=5, keep_history=True)
    assert torch.equal(got.q[:, cols], ref.q) and torch.equal(got.q_history[..., cols], ref.q_history)
    assert torch.equal(got.q_history[..., rest], q0[:, None, rest].expand(4, 6, len(rest)))
    # both arms, in the order the tasks give: the robot itself, the targets in its frame order
    both = velocity.step(r, q0, [Pose("right_gripper", T[:, 1]), Pose("left_gripper", T[:, 0])], dt=0.1)
    assert torch.equal(both, velocity.step(r, q0, T, dt=0.1))


def test_velocity_refuses_the_tasks_its_law_has_not():
    r = robot("panda")
    q0 = r.sample(2, generator=1)
    T = r.fk(r.sample(2, generator=2))
    cases = [
        ([Pose("panda_hand_tcp", T), batchik.Posture(r.neutral())], "velocity.step takes frame tasks (Pose, Position, "
         "FreeAxis, Bounds) and collision tasks (SelfCollision, Obstacles) only: a cost ranks the solutions"),
        ([Position("panda_hand_tcp", T), batchik.LimitMargin(0.1)], "LimitMargin: velocity.step takes frame tasks"),
    ]
    for tasks, text in cases:
        with pytest.raises(InputError) as info:
            velocity.step(r, q0, tasks)
        assert text in str(info.value) and "\n" not in str(info.value), str(info.value)
    b = robot("baxter")  # one arm's frame: the other arm's joints are no variables, its links not placed
    with pytest.raises(InputError, match="leave 'right_s0' and 6 other joint.s. of q still"):
        velocity.track(b, b.sample(2, generator=1), [FreeAxis("left_gripper", b.fk(b.sample(2, generator=2))[:, 0]),
                                                     SelfCollision()])


def test_distinct_solutions_of_a_task_list_equal_the_keyword_call():
    from batchik.solver.distinct import distinct_solutions

    r = robot("ur5")
    T = r.fk(r.sample(3, generator=4))
    tasks = [Pose("tool0", T)]
    res = batchik.solve(r, tasks, generator=1, seeds_per_target=8, stop_when_solved=False)
    kw = batchik.solve(r, T, generator=1, seeds_per_target=8, stop_when_solved=False)
    got, ref = distinct_solutions(r, tasks, res), distinct_solutions(r, T, kw)
    assert np.array_equal(got.q, ref.q) and np.array_equal(got.target_index, ref.target_index)
    assert got.counts(3).min() >= 2  # the UR5's several branches
    with pytest.raises(InputError, match="result: not the solve of these tasks"):
        distinct_solutions(r, tasks, kw)


def _rows(path) -> dict:
    return batchik.read_dataset(path, format="numpy")


def test_dataset_of_a_task_list_equals_the_keyword_call_verifies_and_resumes(tmp_path):
    from batchik.datasets import read_manifest

    kw = dict(seed=3, shard_size=4, batch_size=4, seeds_per_target=2, workers=1, progress="none")
    tasks = [Pose("left_gripper"), FreeAxis("right_gripper", axis="x", rot_tol=1e-3)]
    a = batchik.generate_dataset("baxter", 6, tmp_path / "a", tasks=tasks, **kw)
    batchik.generate_dataset("baxter", 6, tmp_path / "b", frame_options={"right_gripper": {"free_axis": "x",
                             "rot_tol": 1e-3}}, **kw)
    ra, rb = _rows(tmp_path / "a"), _rows(tmp_path / "b")
    assert all(np.array_equal(ra[k], rb[k]) for k in rb) and a.solved == 6
    problem = read_manifest(tmp_path / "a").settings.problem
    assert problem == [{"kind": "pose", "frame": "left_gripper"},
                       {"kind": "free_axis", "frame": "right_gripper", "rot_tol": 1e-3, "axis": "x"}]
    report = batchik.verify_dataset(tmp_path / "a")
    assert report.ok and not report.problem, report.lines()

    # resumed: the same rows; other tasks are other settings
    sorted((tmp_path / "a" / "data").glob("*.parquet"))[-1].unlink()
    again = batchik.generate_dataset("baxter", 6, tmp_path / "a", tasks=tasks, **kw)
    assert again.shards_written == 1 and all(np.array_equal(_rows(tmp_path / "a")[k], ra[k]) for k in ra)
    with pytest.raises(batchik.errors.DatasetError, match="problem"):
        batchik.generate_dataset("baxter", 6, tmp_path / "a", tasks=[Pose("left_gripper"), Pose("right_gripper")], **kw)

    # a manifest whose settings are not its task list's translation: verify says so
    m = tmp_path / "a" / "_manifest.json"
    spec = json.loads(m.read_text())
    spec["settings"]["problem"][1]["axis"] = "y"
    m.write_text(json.dumps(spec))
    report = batchik.verify_dataset(tmp_path / "a")
    assert not report.ok and report.problem and report.problem[0].startswith("task: recorded"), report.problem


@pytest.mark.parametrize("case", ["panda_pose", "ur5_position", "talos_legs"])
def test_dataset_task_list_equals_the_keyword_call(case, tmp_path):
    kw = dict(seed=1, shard_size=3, batch_size=3, seeds_per_target=2, workers=1, progress="none")
    if case == "panda_pose":
        name, tasks, keywords = "panda", [Pose("panda_hand_tcp", pos_tol=1e-4)], {"pos_tol": 1e-4}
    elif case == "ur5_position":
        name, tasks, keywords = "ur5", [Position("tool0")], {"rot_weight": 0.0}
    else:
        name, tasks, keywords = "talos", [Pose("right_sole_link"), Pose("left_sole_link")], {
            "ee": ["left_sole_link", "right_sole_link"]}
    a = batchik.generate_dataset(name, 3, tmp_path / "a", tasks=tasks, **kw)
    b = batchik.generate_dataset(name, 3, tmp_path / "b", **keywords, **kw)
    assert a.settings.to_json() == {**b.settings.to_json(), "problem": a.settings.problem}
    ra, rb = _rows(tmp_path / "a"), _rows(tmp_path / "b")
    assert all(np.array_equal(ra[k], rb[k]) for k in rb) and a.solved >= 2


def test_dataset_task_lists_refuse_what_the_keyword_call_refuses(tmp_path):
    from batchik import Posture

    T = np.eye(4)[None]
    cases = [
        ([Pose("panda_hand_tcp", T)], InputError, "generate_dataset draws the targets"),
        ([Pose("panda_hand_tcp"), Posture([0.0] * 7)], InputError, "costs: datasets do not take cost terms"),
    ]
    for tasks, err, text in cases:
        with pytest.raises(err) as info:
            batchik.generate_dataset("panda", 3, tmp_path / "x", tasks=tasks, progress="none")
        assert text in str(info.value), str(info.value)
    with pytest.raises(InputError, match="ee: given beside a task list"):
        batchik.generate_dataset("panda", 3, tmp_path / "x", tasks=[Pose("panda_hand_tcp")], ee="panda_hand_tcp")
    assert not (tmp_path / "x").exists()


def test_cli_dataset_and_demo_take_a_problem_file(tmp_path, capsys):
    from batchik import cli

    P = tmp_path / "P.json"
    P.write_text(json.dumps({"tasks": [{"kind": "pose", "frame": "left_gripper"},
                                       {"kind": "free_axis", "frame": "right_gripper", "axis": "x"}],
                             "settings": {"seeds_per_target": 2}}))
    out = tmp_path / "ds"
    assert cli.main(["dataset", "--robot", "baxter", "--problem", str(P), "--n", "4", "--out", str(out),
                     "--workers", "1", "--progress", "none", "--shard-size", "4", "--batch-size", "4"]) == 0, \
        capsys.readouterr().err
    ref = batchik.generate_dataset("baxter", 4, tmp_path / "ref", tasks=[Pose("left_gripper"), FreeAxis(
        "right_gripper", axis="x")], seeds_per_target=2, shard_size=4, batch_size=4, workers=1, progress="none")
    assert all(np.array_equal(_rows(out)[k], v) for k, v in _rows(tmp_path / "ref").items()) and ref.solved == 4
    assert cli.main(["verify", str(out)]) == 0
    capsys.readouterr()
    assert cli.main(["demo", "--robot", "baxter", "--problem", str(P), "--n", "6"]) == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "-> [left_gripper, right_gripper]), 6 targets, 2 seeds each" in text and "success    100.00%" in text, text


@pytest.mark.parametrize("command", ["dataset", "demo"])
def test_cli_bad_problem_files_for_drawn_targets_are_one_line_and_exit_2(command, tmp_path, capsys):
    from batchik import cli

    cases = {
        "targets given": ({"tasks": [{"kind": "pose", "frame": "panda_hand_tcp", "targets": "T.npy"}]},
                          "tasks[0]: pose: 'targets' given, but this problem's targets are drawn"),
        "unknown frame": ({"tasks": [{"kind": "pose", "frame": "panda_hnd_tcp"}]},
                          "tasks[0].frame: no link named 'panda_hnd_tcp' in the URDF; close names: panda_hand_tcp"),
        "flag it states": ({"tasks": [{"kind": "pose", "frame": "panda_hand_tcp"}]}, "--free-axis: with --problem"),
    }
    for case, (spec, message) in cases.items():
        P = tmp_path / f"{case}.json"
        P.write_text(json.dumps(spec))
        extra = ["--free-axis", "z"] if case == "flag it states" else []
        where = ["--out", str(tmp_path / case)] if command == "dataset" else []
        assert cli.main([command, "--robot", "panda", "--problem", str(P), "--n", "3", *where, *extra]) == 2, case
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, (case, err)
        assert not (tmp_path / case).exists()
