"""Whole-body collisions at speed: the compiled collision rows of a tree (against the torch task and
finite differences), the oracle's broad-phase verdict (against every pair's own coal test and an
independent judge), and Talos solves with self-collision, a floor its soles stand on and a table
through the compiled engine, every claimed success clear on the meshes (tests/collision_reference.py).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik.collision import World
from batchik.kinematics import base_coordinates, segment_frames
from batchik.solver.compiled import tree_collision_rows
from batchik.tasks.collision import collision_task

from .collision_reference import reference_model
from .conftest import robot

SOLES = ["left_sole_link", "right_sole_link"]
FLOOR = {"pose": [0.0, 0.0, -0.05, 0.0, 0.0, 0.0, 1.0], "size": [4.0, 4.0, 0.1], "allowed_links": SOLES}
TABLE = {"pose": [0.55, 0.0, 0.72, 0.0, 0.0, 0.0, 1.0], "size": [0.5, 1.2, 0.05]}
SCENE = {"boxes": [FLOOR, TABLE]}


@pytest.fixture(scope="module")
def talos():
    return robot("talos")


@pytest.fixture(scope="module")
def srdf():
    return batchik.example_robot_data_dir() / "talos_data/srdf/talos.srdf"


def _stances(talos, n: int, seed: int) -> np.ndarray:
    """``(n, 6 + dof)`` solver variables: both soles flat on z = 0 at a random squat depth, torso and
    arms uniform in their limits (benchmarks/bench_wholebody_collision.py's targets)."""
    g = np.random.default_rng([seed, 7])
    q = talos.sample(n, generator=seed).double().numpy()
    idx = {name: i for i, name in enumerate(talos.joint_names)}
    q[:, [i for name, i in idx.items() if name.startswith("leg")]] = 0.0
    a = g.uniform(0.1, 0.6, n)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        q[:, idx[f"leg_{side}_2_joint"]], q[:, idx[f"leg_{side}_6_joint"]] = sign * 0.12, -sign * 0.12
        q[:, idx[f"leg_{side}_3_joint"]], q[:, idx[f"leg_{side}_4_joint"]] = -a, 2 * a
        q[:, idx[f"leg_{side}_5_joint"]] = -a
    T = talos.fk(torch.as_tensor(q)).numpy()
    x = np.zeros((n, 6 + talos.dof))
    x[:, 2] = -T[:, 2:, 2, 3].mean(1)
    x[:, 6:] = q
    return x


def _near_contact(talos, n: int, seed: int) -> np.ndarray:
    """Stances moved around so that many touch the floor, the table or themselves, and many do not."""
    x = _stances(talos, n, seed)
    g = np.random.default_rng(seed)
    x[:, 2] += g.uniform(-0.15, 0.05, n)
    x[:, 3:6] += g.uniform(-0.15, 0.15, (n, 3))
    x[:, 0] += g.uniform(-0.1, 0.25, n)
    return x


def _world_fk(talos, x: np.ndarray) -> torch.Tensor:
    from batchik.kinematics import frame_states

    R, p = frame_states(talos.solver_robot, torch.as_tensor(x), jacobian=False)[:2]
    T = torch.zeros(len(x), R.shape[1], 4, 4, dtype=torch.float64)
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, p, 1.0
    return T


def _answers(res) -> np.ndarray:
    return torch.cat([base_coordinates(res.base_pose.double()), res.q.double()], dim=-1).numpy()


def _rows_by_value(e: np.ndarray, J: np.ndarray):
    order = np.argsort(-e, axis=1, kind="stable")
    return np.take_along_axis(e, order, 1), np.take_along_axis(J, order[..., None], 1)


@pytest.mark.parametrize("name, world, margin", [
    ("talos", SCENE, 0.02),
    ("talos_locked", SCENE, 0.0),  # (locked joints: the variables through the chain map)
    ("baxter", {"spheres": [{"center": [0.7, 0.3, 0.3], "radius": 0.2}], "boxes": [
        {"pose": [0.8, 0.0, -0.1, 0.0, 0.0, 0.0, 1.0], "size": [0.6, 1.6, 0.1]}]}, 0.0),
])
def test_compiled_collision_rows_equal_the_torch_task_and_finite_differences(name, world, margin):
    r = robot(name.split("_")[0])
    if name.startswith("talos"):
        x = _near_contact(r, 12, seed=3)
        if name == "talos_locked":
            r = r.lock({"torso_1_joint": 0.1, "arm_left_4_joint": -0.5})
            kept = [6 + i for i, n in enumerate(robot("talos").joint_names) if n in r.joint_names]
            x = x[:, list(range(6)) + kept]
    else:  # a fixed base: the arms through the obstacles
        x = r.sample(12, generator=5).double().numpy()
    solver = r.solver_robot
    task = collision_task(solver, len(x), self_collision=True, world=World.from_dict(world), margin=margin)
    e, J, cost, depth = tree_collision_rows(solver, task, x)
    ev = task.evaluate(solver, segment_frames(solver, torch.as_tensor(x)))
    assert np.allclose(depth, ev.depth.numpy(), atol=1e-12) and np.allclose(cost, ev.cost.numpy(), atol=1e-12)
    es, Js = _rows_by_value(e, J)  # (the torch rows come largest first)
    assert np.allclose(es, ev.residual.numpy(), atol=1e-12)
    active = (es > 0).sum(1)
    assert (active > 0).sum() >= 6
    assert np.allclose(Js, ev.jacobian.numpy(), atol=1e-10)
    # d cost / dx = 2 sum e J where every contact is among the rows kept, against central differences
    keep = (active > 0) & (active < e.shape[1])
    assert keep.sum() >= 3
    grad = 2 * np.einsum("nm,nmj->nj", e, J)
    eps, fd = 1e-6, np.zeros_like(grad)
    for j in range(x.shape[1]):
        dx = np.zeros_like(x)
        dx[:, j] = eps
        fd[:, j] = (tree_collision_rows(solver, task, x + dx)[2] - tree_collision_rows(solver, task, x - dx)[2]) / (2 * eps)
    assert np.abs(grad - fd)[keep].max() < 1e-6 * max(1.0, np.abs(fd).max())
    if solver.base_coordinates:
        assert np.abs(grad[keep, :6]).max() > 1e-3  # the base's columns take part


@pytest.mark.parametrize("margin", [0.0, 0.03])
def test_broad_phase_verdict_equals_every_pair_test_on_talos(talos, srdf, margin):
    solver = talos.solver_robot
    x = _near_contact(talos, 240, seed=11)
    task = collision_task(solver, len(x), self_collision=True, world=World.from_dict(SCENE), margin=margin, srdf=srdf)
    free, _ = solver.oracle.collisions(x, task)  # the broad phase (many configurations of one row)
    orc = solver.oracle
    gm, gd = orc._collision_geometry(task, 0)
    every_pair = np.array([not pin.computeCollisions(orc.model, orc.data, gm, gd, orc.to_pinocchio(xb), True)
                           for xb in x])
    assert 0.1 < free.mean() < 0.9, free.mean()  # both verdicts well represented
    assert np.array_equal(free, every_pair)
    ref = reference_model(talos, srdf, SCENE, margin=margin)  # the independent judge
    assert np.array_equal(free, ~ref.collides(x))
    one_by_one = np.array([solver.oracle.collisions(xb[None], task.take(torch.tensor([0])))[0][0] for xb in x[:40]])
    assert np.array_equal(one_by_one, free[:40])  # (one configuration: every pair's own test)


def test_talos_with_a_floor_and_a_table_on_the_compiled_engine_claims_only_clear_answers(talos, srdf):
    from batchik.solver.config import SolveConfig
    from batchik.solver.engines import COMPILED, select_engine
    from batchik.solver.problem import frames_problem

    ref = reference_model(talos, srdf, SCENE)
    x = _stances(talos, 40, seed=21)
    x = x[~ref.collides(x)][:12]  # every target has a clear answer
    T = _world_fk(talos, x)
    problem = frames_problem(talos, T, SolveConfig(), None, False, None, None, None, None, None, True,
                             World.from_dict(SCENE), 0.0, None, False, stacklevel=2)
    assert select_engine(problem, SolveConfig()) is COMPILED  # a tree with collisions: any number of targets
    res = batchik.solve(talos, T, generator=0, self_collision=True, world=SCENE)
    collides = ref.collides(_answers(res))
    ok = res.success.numpy()
    assert ok.sum() >= 11, (ok, res.pos_err)
    assert not (ok & collides).any()
    assert np.array_equal(res.collision_free.numpy(), ~collides)


def test_the_compiled_collision_pass_clears_answers_the_frame_task_alone_does_not(talos, srdf, monkeypatch):
    from batchik.solver import pipeline

    ref = reference_model(talos, srdf, SCENE)
    x = _stances(talos, 60, seed=8)
    x = x[~ref.collides(x)][:16]
    T = _world_fk(talos, x)
    first = batchik.solve(talos, T, generator=0, engine="compiled")  # the frame task alone: some collide
    collided = ref.collides(_answers(first))
    assert collided.sum() >= 2
    monkeypatch.setattr(pipeline, "_RESOLVE_ROUNDS", 0)  # every colliding answer to the collision pass
    res = batchik.solve(talos, T, generator=0, self_collision=True, world=SCENE)
    collides = ref.collides(_answers(res))
    ok = res.success.numpy()
    assert not (ok & collides).any()
    assert np.array_equal(res.collision_free.numpy(), ~collides)
    assert ok.sum() >= 14, ok  # the first answers' clear ones, and most of the others through the pass
