"""``distinct_solutions``: ``k`` solutions spread over a target's solution set, and robots of several
frames or a floating base; every returned success checked against the independent Pinocchio model of
``wholebody_reference``."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

import batchik
from batchik.errors import InputError
from batchik.solver.distinct import joint_distance, spread_distance

from . import wholebody_reference as ref


def _mean_pairwise(x: np.ndarray, cont: np.ndarray) -> float:
    return float(np.mean([spread_distance(a, b, cont) for a, b in itertools.combinations(x, 2)]))


def _check_reference(robot, sols, T, base_pose=None):
    ok = sols.success
    targets = np.asarray(T)[sols.target_index[ok]]
    if targets.ndim == 3:
        targets = targets[:, None]
    frames = robot.frames if robot.frames else (robot.ee,)
    good, _, _ = ref.reference_success(str(robot.urdf_path), robot.floating, frames, robot.joint_names,
                                       sols.q[ok], None if base_pose is None else base_pose[ok], targets)
    assert good.all()


def _distinct_within_targets(sols, cont, tol, base=None):
    x = sols.q if base is None else np.concatenate(
        [batchik.kinematics.base_coordinates(torch.from_numpy(base)).numpy(), sols.q], 1)
    wrap = cont if base is None else np.concatenate([np.zeros(6, dtype=bool), cont])
    for t in np.unique(sols.target_index):
        rows = x[(sols.target_index == t) & sols.success]
        for a, b in itertools.combinations(rows, 2):
            assert joint_distance(a, b, wrap) > tol


def test_k_solutions_are_spread_wider_than_random_ones():
    panda = batchik.load_robot("panda")
    T = panda.fk(panda.sample(20, generator=7))
    res = batchik.solve(panda, T, generator=0, seeds_per_target=400, stop_when_solved=False, max_iters=20,
                        engine="batched", refine=False)  # (every seed iterated; judged as it is: fast)
    every = batchik.distinct_solutions(panda, T, res)
    spread = batchik.distinct_solutions(panda, T, res, k=10)
    cont = panda.continuous.numpy()
    rng = np.random.default_rng(0)
    for t in range(20):
        pool = every.q[(every.target_index == t) & every.success]
        mine = spread.q[(spread.target_index == t) & spread.success]
        assert len(pool) >= 10 and len(mine) == 10
        assert spread.solution_index[spread.target_index == t].tolist() == list(range(10))
        # the first pick is the best (the unspread list's first); every pick is one of the distinct successes
        assert np.allclose(mine[0], pool[0])
        assert all(np.abs(pool - m).max(1).min() == 0 for m in mine)
        drawn = pool[rng.choice(len(pool), 10, replace=False)]
        assert _mean_pairwise(mine, cont) >= _mean_pairwise(drawn, cont)
    _check_reference(panda, spread, T.double().numpy())


def test_distinct_solutions_of_both_baxter_grippers():
    arms = batchik.load_robot("baxter", ee=["left_gripper", "right_gripper"])
    q, _, T = ref.reachable_targets(str(arms.urdf_path), False, arms.frames, arms.joint_names, 3, seed=4)
    res = batchik.solve(arms, torch.as_tensor(T), generator=0, seeds_per_target=8, stop_when_solved=False)
    sols = batchik.distinct_solutions(arms, torch.as_tensor(T), res)
    assert sols.pos_err.shape == (len(sols.q), 2) and sols.base_pose is None
    assert sols.counts(3).min() >= 1 and sols.counts(3).sum() > 3  # redundant arms: several solutions
    _check_reference(arms, sols, T)
    _distinct_within_targets(sols, arms.continuous.numpy(), 1e-3)
    two = batchik.distinct_solutions(arms, torch.as_tensor(T), res, k=2)
    assert two.counts(3).max() <= 2
    _check_reference(arms, two, T)


def test_distinct_solutions_of_talos_floating_four_frames():
    talos = batchik.load_robot("talos")
    q, base, T = ref.reachable_targets(str(talos.urdf_path), True, talos.frames, talos.joint_names, 2, seed=1)
    res = batchik.solve(talos, torch.as_tensor(T), generator=0, seeds_per_target=4, stop_when_solved=False)
    sols = batchik.distinct_solutions(talos, torch.as_tensor(T), res)
    assert sols.base_pose is not None and sols.base_pose.shape == (len(sols.q), 7)
    assert sols.pos_err.shape == (len(sols.q), 4) and sols.success.any()
    _check_reference(talos, sols, T, sols.base_pose)
    _distinct_within_targets(sols, talos.continuous.numpy(), 1e-3, sols.base_pose)
    # The task list judges the same problem (its frames in the task order, the rows alike).
    tasks = [batchik.Pose(f, torch.as_tensor(T[:, i])) for i, f in enumerate(talos.frames)]
    res_t = batchik.solve(talos, tasks, generator=0, seeds_per_target=4, stop_when_solved=False)
    sols_t = batchik.distinct_solutions(talos, tasks, res_t)
    _check_reference(talos, sols_t, T, sols_t.base_pose)


def test_distinct_solutions_refuses_a_keyword_solve_with_a_frame_mask():
    arms = batchik.load_robot("baxter", ee=["left_gripper", "right_gripper"])
    T = arms.fk(arms.sample(2, generator=0))
    mask = torch.tensor([[True, False], [True, True]])
    res = batchik.solve(arms, T, frame_mask=mask, generator=0, seeds_per_target=2)
    with pytest.raises(InputError, match="frame_mask"):
        batchik.distinct_solutions(arms, T, res)
    with pytest.raises(InputError) as e:
        batchik.distinct_solutions(arms, T, res, k=0)
    assert e.value.argument == "k"
