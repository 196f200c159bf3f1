"""Goal sets (``batchik.GoalSet``): success when any goal of a row is reached, ``goal_index`` naming it;
every verdict checked against the independent Pinocchio model of ``wholebody_reference``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import batchik
from batchik import GoalSet, Pose
from batchik.errors import InputError, InputTypeError
from batchik.solver import goalset

from . import wholebody_reference as ref


@pytest.fixture(scope="module")
def panda():
    return batchik.load_robot("panda")


def _goals(robot, B, K, seed=0):
    """``(goals (B, K, 4, 4), where (B,))``: goal ``where[b]`` reachable, the others moved 2-5 m away."""
    g = torch.Generator().manual_seed(seed)
    T = robot.fk(robot.sample(B, generator=seed + 1)).double()
    goals = T[:, None].repeat(1, K, 1, 1)
    d = torch.randn(B, K, 3, generator=g, dtype=torch.float64)
    goals[..., :3, 3] += d / d.norm(dim=-1, keepdim=True) * (2 + 3 * torch.rand(B, K, 1, generator=g, dtype=torch.float64))
    where = torch.randint(0, K, (B,), generator=g)
    goals[torch.arange(B), where] = T
    return goals, where


def _reference(robot, res, goals, rot_tol=1e-4):
    """Pinocchio's verdict on ``res.q`` against each row's goal ``res.goal_index``."""
    chosen = goals[torch.arange(len(goals)), res.goal_index.clamp(min=0)].numpy()[:, None]
    ok, pe, re = ref.reference_success(str(robot.urdf_path), False, (robot.ee,), robot.joint_names,
                                       res.q.double().numpy(), None, chosen, rot_tol=rot_tol)
    return ok, pe[:, 0], re[:, 0]


def test_goal_set_reaches_the_reachable_goal(panda):
    goals, where = _goals(panda, 10, 5)
    res = batchik.solve(panda, [GoalSet(panda.ee, goals)], generator=0)
    assert res.goal_index.dtype == torch.int64 and res.goal_index.shape == (10,)
    assert torch.equal(res.goal_index, where)
    assert bool(res.success.all())
    ok, pe, re = _reference(panda, res, goals)
    assert ok.all()
    np.testing.assert_allclose(res.pos_err[:, 0].numpy(), pe, atol=1e-9)  # the errors are the chosen goal's


def test_goal_set_tries_the_other_goals_of_unsolved_rows(panda, monkeypatch):
    # The ranking put the reachable goal last: the rows unsolved on their first goal must still find it.
    goals, where = _goals(panda, 4, 3, seed=5)

    def worst_first(robot, tasks, at, *args, **kwargs):
        rank = np.tile(np.arange(3), (4, 1))
        for b, w in enumerate(where.tolist()):
            rank[b] = [k for k in range(3) if k != w] + [w]
        return rank

    monkeypatch.setattr(goalset, "goal_ranking", worst_first)
    res = batchik.solve(panda, [GoalSet(panda.ee, goals)], generator=0, seeds_per_target=2)
    assert torch.equal(res.goal_index, where)
    assert _reference(panda, res, goals)[0].all()


def test_goal_set_row_without_reachable_goal(panda):
    goals, where = _goals(panda, 3, 3, seed=2)
    goals[1, where[1], :3, 3] += 4.0  # row 1: nothing in reach
    res = batchik.solve(panda, [GoalSet(panda.ee, goals)], generator=0, seeds_per_target=2, max_iters=30)
    assert res.goal_index.tolist()[1] == -1 and not bool(res.success[1])
    keep = [0, 2]
    assert torch.equal(res.goal_index[keep], where[keep]) and bool(res.success[keep].all())


def test_goal_set_position_kind_beside_another_frame():
    arms = batchik.load_robot("baxter", ee=["left_gripper", "right_gripper"])
    q = arms.sample(4, generator=3)
    T = arms.fk(q).double()  # (4, 2, 4, 4)
    goals = T[:, 0:1].repeat(1, 3, 1, 1)
    goals[:, [0, 2], :3, 3] += torch.tensor([3.0, 0.0, 0.0], dtype=torch.float64)
    res = batchik.solve(arms, [Pose("right_gripper", T[:, 1]), GoalSet("left_gripper", goals, kind="position")],
                        generator=0)
    assert res.frames == ("right_gripper", "left_gripper")
    assert res.goal_index.tolist() == [1, 1, 1, 1] and bool(res.success.all())
    targets = torch.stack([T[:, 1], goals[:, 1]], 1).numpy()
    ok, pe, _ = ref.reference_success(str(arms.urdf_path), False, ("right_gripper", "left_gripper"), arms.joint_names,
                                      res.q.double().numpy(), None, targets, rot_tol=None)
    assert ok.all()
    _, _, re = ref.reference_success(str(arms.urdf_path), False, ("right_gripper",), arms.joint_names,
                                     res.q.double().numpy(), None, targets[:, :1])
    assert (re <= 1e-4).all()  # the pose frame's rotation is judged, the goal set's is free


def test_goal_set_refused_inputs(panda):
    with pytest.raises(InputError) as e:
        GoalSet(panda.ee, np.zeros((2, 3, 5)))
    assert e.value.argument == "GoalSet.targets"
    with pytest.raises(InputError, match="kind"):
        GoalSet(panda.ee, torch.eye(4).expand(1, 2, 4, 4), kind="bounds")
    with pytest.raises(InputTypeError):
        GoalSet("", torch.eye(4).expand(1, 2, 4, 4))
    gs = GoalSet(panda.ee, torch.eye(4, dtype=torch.float64).expand(2, 2, 4, 4))
    assert (gs.rows, gs.goals) == (2, 2)
    with pytest.raises(InputError, match="second GoalSet"):
        batchik.solve(panda, [gs, GoalSet(panda.ee, gs.targets)])
    with pytest.raises(InputError, match="differentiable"):
        batchik.solve(panda, [gs], differentiable=True)
    res = batchik.solve(panda, [Pose(panda.ee, panda.fk(panda.sample(2, generator=0)))], generator=0)
    with pytest.raises(InputError, match="distinct_solutions takes no GoalSet"):
        batchik.distinct_solutions(panda, [gs], res)


def test_goal_set_and_nearest_in_a_problem_file_and_the_cli(panda, tmp_path, capsys):
    import json

    from batchik import cli
    from batchik.problem import load_problem

    goals, where = _goals(panda, 5, 3, seed=9)
    np.save(tmp_path / "G.npy", goals.numpy())
    np.save(tmp_path / "Q.npy", np.zeros((5, panda.dof)))
    (tmp_path / "P.json").write_text(json.dumps({"tasks": [
        {"kind": "goal_set", "frame": panda.ee, "targets": "G.npy", "goal_kind": "pose", "rot_tol": 1e-3}],
        "settings": {"seeds_per_target": 4}}))
    tasks, settings = load_problem(tmp_path / "P.json")
    assert isinstance(tasks[0], GoalSet) and tasks[0].rot_tol == 1e-3 and tasks[0].goals == 3
    assert cli.main(["solve", "--robot", "panda", "--problem", str(tmp_path / "P.json"),
                     "--out", str(tmp_path / "S.npz")]) == 0
    S = np.load(tmp_path / "S.npz")
    np.testing.assert_array_equal(S["goal_index"], where.numpy())
    chosen = goals.numpy()[np.arange(5), S["goal_index"]][:, None]
    ok, _, _ = ref.reference_success(str(panda.urdf_path), False, (panda.ee,), panda.joint_names, S["q"], None,
                                     chosen, rot_tol=1e-3)
    assert ok.all()
    capsys.readouterr()

    np.save(tmp_path / "T.npy", goals.numpy()[:, 0])
    (tmp_path / "N.json").write_text(json.dumps({"tasks": [
        {"kind": "pose", "frame": panda.ee, "targets": "T.npy"}, {"kind": "nearest", "q": "Q.npy", "weight": 0.5}]}))
    tasks, _ = load_problem(tmp_path / "N.json")
    assert tasks[1].q.shape == (5, panda.dof) and tasks[1].weight == 0.5
    (tmp_path / "B.json").write_text(json.dumps({"tasks": [
        {"kind": "goal_set", "frame": panda.ee, "targets": "G.npy", "kind_of": "pose"}]}))
    with pytest.raises(InputError, match="goal_kind"):
        load_problem(tmp_path / "B.json")


def test_goal_set_on_a_floating_base_ranks_by_a_short_round():
    talos = batchik.load_robot("talos")
    q, base, T = ref.reachable_targets(str(talos.urdf_path), True, talos.frames, talos.joint_names, 2, seed=3)
    T = torch.as_tensor(T)  # (2, 4, 4, 4): grippers, then soles
    goals = T[:, 0:1].repeat(1, 3, 1, 1)
    goals[:, [0, 1], :3, 3] += torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64)  # out of reach of the soles' base
    tasks = [GoalSet(talos.frames[0], goals), *(Pose(f, T[:, i]) for i, f in enumerate(talos.frames) if i)]
    res = batchik.solve(talos, tasks, generator=0, seeds_per_target=4)
    assert res.goal_index.tolist() == [2, 2] and bool(res.success.all())
    targets = torch.cat([goals[:, 2:3], T[:, 1:]], 1).numpy()
    ok, _, _ = ref.reference_success(str(talos.urdf_path), True, talos.frames, talos.joint_names,
                                     res.q.double().numpy(), res.base_pose.numpy(), targets)
    assert ok.all()
