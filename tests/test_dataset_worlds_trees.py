"""A per-row world through a dataset's task list (``Obstacles([w0, w1, ...])``: target ``i`` in row
``i``, as ``solve`` takes it), per-row worlds and ``solutions="all"`` in whole-body datasets (Baxter's
two grippers, Talos on a floating base). Every recorded success is checked clear in its own row's world
by the independent judge (tests/collision_reference.py, Pinocchio + coal built from the URDF), and
within its tolerance by tests/wholebody_reference.py; ``verify_dataset`` re-checks the rows too."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik import Obstacles, Pose, Position
from batchik.datasets import dataset_settings, read_manifest
from batchik.datasets.worlds import row_world

from . import wholebody_reference as wref
from .collision_reference import reference_model
from .conftest import robot

SPHERE = {"baxter": ([0.019, -0.624, 0.275], [-0.194, -0.309, 0.639]),
          "talos": ([-0.180, 0.049, 0.289], [0.060, -0.007, 0.449])}


def _worlds(name: str, n: int) -> list[dict]:
    """``n`` worlds of one 0.1 m sphere each, alternating two places in the way of some configurations."""
    return [{"spheres": [{"center": SPHERE[name][i % 2], "radius": 0.1}]} for i in range(n)]


def _x(rows: dict) -> np.ndarray:
    """The judge's variables of a dataset's rows: a floating base's position and rotation vector first."""
    if "base_pose" not in rows:
        return rows["q"]
    rot = np.array([pin.log3(pin.Quaternion(b[6], b[3], b[4], b[5]).normalized().toRotationMatrix())
                    for b in rows["base_pose"]])
    return np.concatenate([rows["base_pose"][:, :3], rot, rows["q"]], axis=1)


def _check_rows(r, rows: dict, worlds: list[dict], frames: list[str]) -> None:
    """Every success clear in its target's world, and on its targets (position: the tasks here)."""
    x = _x(rows)
    ok = rows["success"]
    for i in np.nonzero(ok)[0]:
        w = worlds[int(rows["target_index"][i])]
        assert not reference_model(r, None, w, self_collision=False).collides(x[i])[0], i
    T = batchik.lie.pose7_to_matrix(torch.as_tensor(rows["target"])).numpy().reshape(len(x), -1, 4, 4)
    pe, _ = wref.reference_errors(str(r.urdf_path), r.floating, frames, r.joint_names, rows["q"],
                                  rows.get("base_pose"), T)
    assert pe[ok].max() <= 1e-5


def test_a_task_lists_per_row_world_is_each_targets_own_recorded_and_verified(tmp_path):
    baxter = robot("baxter")
    worlds = _worlds("baxter", 3)
    out = tmp_path / "ds"
    tasks = [Pose("left_gripper"), Position("right_gripper"), Obstacles(worlds)]
    info = batchik.generate_dataset("baxter", 3, out, tasks=tasks, shard_size=3, batch_size=2, seeds_per_target=2,
                                    seed=1, workers=1, progress="none")
    st = read_manifest(out).settings
    assert st.collision["world"] is None and st.collision["worlds"]["count"] == 3
    assert [row_world(st, i).row_dict(0)["spheres"] for i in range(3)] == [w["spheres"] for w in worlds]
    rows = batchik.read_dataset(out, format="numpy")
    assert "world_index" not in rows and info.success_rate >= 2 / 3
    _check_rows(baxter, rows, worlds, ["left_gripper", "right_gripper"])
    report = batchik.verify_dataset(out)
    assert report.ok and report.collision["worlds"]["count"] == 3, report.lines()
    # the same dataset again: its recorded settings are the task list's (a resume keeps it)
    again = batchik.generate_dataset("baxter", 3, out, tasks=tasks, shard_size=3, batch_size=2, seeds_per_target=2,
                                     seed=1, workers=1, progress="none")
    assert again.shards_kept == 1 and again.rows_written == 0


def test_a_floating_base_takes_per_row_worlds_and_every_distinct_solution(tmp_path):
    talos = robot("talos")
    worlds = _worlds("talos", 2)
    out = tmp_path / "talos"
    info = batchik.generate_dataset("talos", 2, out, world=worlds, solutions="all", shard_size=2, batch_size=2,
                                    seeds_per_target=3, seed=0, workers=1, progress="none")
    rows = batchik.read_dataset(out, format="numpy")
    assert info.rows == len(rows["q"]) > 2 and "base_pose" in rows  # several solutions of a target
    assert set(rows["target_index"].tolist()) == {0, 1} and info.success_rate == 1.0
    _check_rows(talos, rows, worlds, list(talos.frames))
    for t in (0, 1):  # the rows of a target are distinct solutions
        x = _x(rows)[rows["target_index"] == t]
        if len(x) > 1:
            assert min(np.abs(a - b).max() for k, a in enumerate(x) for b in x[k + 1:]) > 1e-3
    report = batchik.verify_dataset(out)
    assert report.ok and report.colliding_rows == 0, report.lines()


@pytest.mark.parametrize("kwargs, argument, message", [
    (dict(world=_worlds("baxter", 3)), "world", "3 rows of obstacles for 4 targets"),
    (dict(world=_worlds("baxter", 4), worlds={"sampler": "spheres", "count": [1, 1], "radius": [0.1, 0.1],
                                               "box": [[0] * 3, [1] * 3]}), "world", "beside worlds="),
])
def test_a_per_row_world_of_another_size_or_beside_worlds_is_refused(kwargs, argument, message):
    with pytest.raises(batchik.InputError, match=message) as exc:
        dataset_settings("baxter", 4, **kwargs)
    assert exc.value.argument == argument


def test_the_dataset_command_takes_a_problem_files_per_row_world(tmp_path, capsys):
    import json

    from batchik import cli

    worlds = _worlds("baxter", 2)
    problem = {"tasks": [{"kind": "position", "frame": "left_gripper"}, {"kind": "position", "frame": "right_gripper"},
                         {"kind": "obstacles", "world": worlds}]}
    (tmp_path / "P.json").write_text(json.dumps(problem))
    out = tmp_path / "cli"
    args = ["dataset", "--robot", "baxter", "--problem", str(tmp_path / "P.json"), "--n", "2", "--seeds", "2",
            "--workers", "1", "--progress", "none", "--out", str(out)]
    assert cli.main(args) == 0
    assert "per-row worlds" in capsys.readouterr().out
    st = read_manifest(out).settings
    assert [w["spheres"] for w in st.collision["worlds"]["rows"]] == [w["spheres"] for w in worlds]
    _check_rows(robot("baxter"), batchik.read_dataset(out, format="numpy"), worlds, ["left_gripper", "right_gripper"])
    assert batchik.verify_dataset(out).ok
