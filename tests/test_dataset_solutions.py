"""Distinct solutions: deduplication rules, and the UR5's analytic branches found by ``solutions="all"``.

How branches are counted: the closed form (``ur5_analytic.ik``) gives each target's real branches
(up to 8) with angles in ``(-pi, pi]``. The UR5's limits are +-2 pi (the elbow +-pi), so every
branch lies within them, and also appears as ``q +- 2 pi`` variants on the joints whose limits
allow it; those variants are distinct rows of the dataset (bounded joints are not wrapped) but the
same branch. A branch counts as found when some successful row equals it modulo 2 pi on every
joint (to 1e-4 rad).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import batchik
from batchik.datasets import column_numpy, dataset_settings, read_manifest
from batchik.solver.distinct import joint_distance

from . import ur5_analytic
from .conftest import robot


def angle_diff(a, b):
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))


def test_the_closed_form_matches_pinocchio():
    r = robot("ur5")
    rng = np.random.default_rng(0)
    for q in rng.uniform(-np.pi, np.pi, (20, 6)):
        T = r.oracle.fk(q)
        assert np.abs(ur5_analytic.fk(q) - T).max() < 1e-9
        branches = ur5_analytic.ik(T)
        assert 2 <= len(branches) <= 8
        for b in branches:
            assert np.abs(r.oracle.fk(b) - T).max() < 1e-9  # each branch reaches the pose
        assert min(angle_diff(b, q).max() for b in branches) < 1e-6  # the generating q is one of them
        # the branches are distinct configurations
        assert all(angle_diff(a, b).max() > 1e-3 for i, a in enumerate(branches) for b in branches[i + 1 :])


def test_joint_distance_compares_continuous_joints_modulo_two_pi():
    r = robot("kinova")
    cont = r.continuous.numpy()
    assert cont.sum() == 3
    q = r.sample(1, generator=0).numpy()[0]
    shifted = q + 2 * np.pi * cont
    assert joint_distance(q, shifted, cont) < 1e-12
    bounded = q.copy()
    bounded[np.nonzero(~cont)[0][0]] += 0.5
    assert joint_distance(q, bounded, cont) == pytest.approx(0.5)
    # on the UR5 (no continuous joint) q and q + 2 pi are two solutions
    u = np.zeros(6)
    assert joint_distance(u, u + 2 * np.pi, robot("ur5").continuous.numpy()) == pytest.approx(2 * np.pi)


def test_distinct_solutions_keeps_successes_apart_and_one_row_for_a_failed_target():
    r = robot("kinova", torch.float32)
    T = r.fk(r.sample(6, generator=1)).double()
    T[5, :3, 3] = torch.tensor([5.0, 0.0, 0.0])  # out of reach
    res = batchik.solve(r, T.float(), seeds_per_target=12, stop_when_solved=False, generator=0)
    sols = batchik.distinct_solutions(r, T, res, tol=1e-3)
    cont = r.continuous.numpy()
    assert np.all(np.diff(sols.target_index) >= 0)
    counts = np.bincount(sols.target_index, minlength=6)
    assert counts[5] == 1 and not sols.success[sols.target_index == 5].any()
    assert np.all(sols.counts(6)[:5] >= 1)
    for b in range(5):
        rows = np.nonzero(sols.target_index == b)[0]
        assert sols.solution_index[rows].tolist() == list(range(len(rows)))
        assert sols.success[rows].all()
        q = sols.q[rows]
        d = joint_distance(q[:, None], q[None], cont)
        assert np.all(d[~np.eye(len(rows), dtype=bool)] > 1e-3)
        v = r.oracle.judge(q, np.repeat(T[b : b + 1].numpy(), len(rows), 0), 1e-5, 1e-4)
        assert v.success.all() and np.array_equal(v.pos_err, sols.pos_err[rows])
        assert np.all(np.abs(q[:, cont]) <= np.pi)  # continuous joints wrapped
    score = res.config.score(sols.pos_err, sols.rot_err)
    first = np.r_[True, sols.target_index[1:] != sols.target_index[:-1]]
    assert np.all(score[first][:5] <= 1)  # best first
    with pytest.raises(batchik.InputError, match="tol"):
        batchik.distinct_solutions(r, T, res, tol=0.0)
    with pytest.raises(batchik.InputError, match="targets"):
        batchik.distinct_solutions(r, T[:3], res)


def test_all_mode_finds_the_ur5_analytic_branches(tmp_path):
    info = batchik.generate_dataset("ur5", 25, tmp_path / "all", solutions="all", seeds_per_target=64, seed=3,
                                    shard_size=25, batch_size=25, workers=1, progress="none")
    t = batchik.read_dataset(tmp_path / "all")
    ti, ok, Q = column_numpy(t, "target_index"), column_numpy(t, "success"), column_numpy(t, "q")
    targets = batchik.lie.pose7_to_matrix(torch.from_numpy(column_numpy(t, "target"))).numpy()
    assert info.settings.solve.stop_when_solved is False and info.solved == 25
    fractions = []
    for b in range(25):
        rows = np.nonzero(ti == b)[0]
        branches = ur5_analytic.ik(targets[rows[0]])
        assert len(branches) >= 2
        found = sum(bool((angle_diff(Q[rows][ok[rows]], br).max(-1) < 1e-4).any()) for br in branches)
        fractions.append(found / len(branches))
    print(f"UR5 branches found: mean {np.mean(fractions):.3f}, min {np.min(fractions):.3f}, "
          f"rows per target {len(t) / 25:.1f}")
    assert np.mean(fractions) >= 0.95
    assert batchik.verify_dataset(tmp_path / "all").ok


def test_distinct_solutions_takes_pose7_targets_and_compares_by_identity():
    r = robot("ur5", torch.float32)
    T = r.fk(r.sample(4, generator=5)).double()
    res = batchik.solve(r, T.float(), seeds_per_target=8, stop_when_solved=False, generator=0)
    from_matrix = batchik.distinct_solutions(r, T, res)
    from_pose7 = batchik.distinct_solutions(r, batchik.lie.matrix_to_pose7(T), res)  # (B, 7)
    from_array = batchik.distinct_solutions(r, batchik.lie.matrix_to_pose7(T).numpy(), res)
    for other in (from_pose7, from_array):
        np.testing.assert_array_equal(other.target_index, from_matrix.target_index)
        np.testing.assert_array_equal(other.success, from_matrix.success)
        np.testing.assert_allclose(other.q, from_matrix.q, atol=1e-9, rtol=0)
        np.testing.assert_allclose(other.pos_err, from_matrix.pos_err, atol=1e-9, rtol=0)
    # eq=False like every result: == is identity, never an elementwise comparison of arrays
    assert from_matrix == from_matrix and from_matrix != from_pose7
    with pytest.raises(batchik.InputError, match=r"targets: expected the solved poses, shape \(4, 4, 4\) or \(4, 7\)"):
        batchik.distinct_solutions(r, batchik.lie.matrix_to_pose7(T)[:3], res)


def _summed_spread_pick(x: np.ndarray, k: int) -> list[int]:
    """The greedy spread of ``x (n, dof)`` (rows best first), re-derived: the first row, then each time
    the row of the largest summed Euclidean distance to those picked (no continuous joint here)."""
    picked, total = [0], np.linalg.norm(x - x[0], axis=1)
    while len(picked) < min(k, len(x)):
        free = np.where(np.isin(np.arange(len(x)), picked), -np.inf, total)
        j = int(np.argmax(free))
        picked.append(j)
        total = total + np.linalg.norm(x - x[j], axis=1)
    return picked


def test_all_mode_with_a_cap_keeps_the_spread_pick(tmp_path):
    common = dict(solutions="all", seeds_per_target=32, seed=3, shard_size=6, batch_size=6, workers=1,
                  progress="none")
    batchik.generate_dataset("ur5", 6, tmp_path / "every", **common)
    K = 3
    info = batchik.generate_dataset("ur5", 6, tmp_path / "capped", max_solutions=K, **common)
    assert info.settings.max_solutions == K
    assert read_manifest(tmp_path / "capped").settings.max_solutions == K
    every, capped = batchik.read_dataset(tmp_path / "every"), batchik.read_dataset(tmp_path / "capped")
    ti_e, q_e, ok_e, si_e = (column_numpy(every, c) for c in ("target_index", "q", "success", "solution_index"))
    ti_c, q_c, ok_c, si_c = (column_numpy(capped, c) for c in ("target_index", "q", "success", "solution_index"))
    targets = batchik.lie.pose7_to_matrix(torch.from_numpy(column_numpy(capped, "target"))).numpy()
    spread_sum = lowest_sum = 0.0
    for b in range(6):
        rows = np.nonzero((ti_e == b) & ok_e)[0]
        pool = q_e[rows[np.argsort(si_e[rows])]]  # every distinct success, best first
        mine = q_c[ti_c == b][np.argsort(si_c[ti_c == b])]
        assert ok_c[ti_c == b].all() and len(pool) > K and len(mine) == K
        assert np.allclose(mine, pool[_summed_spread_pick(pool, K)], atol=1e-12)  # not the K lowest-error rows
        spread_sum += np.mean([np.linalg.norm(a - c) for i, a in enumerate(mine) for c in mine[i + 1:]])
        lowest_sum += np.mean([np.linalg.norm(a - c) for i, a in enumerate(pool[:K]) for c in pool[i + 1:K]])
        # every capped row is one of the closed form's branches (modulo 2 pi)
        for q, T in zip(mine, targets[ti_c == b]):
            assert min(angle_diff(q, br).max() for br in ur5_analytic.ik(T)) < 1e-4
    assert spread_sum > lowest_sum
    assert batchik.verify_dataset(tmp_path / "capped").ok
    with pytest.raises(batchik.InputError) as e:
        dataset_settings("ur5", 6, max_solutions=K)  # solutions="best": one row per target already
    assert e.value.argument == "max_solutions"
    with pytest.raises(batchik.InputError) as e:
        dataset_settings("ur5", 6, solutions="all", max_solutions=0)
    assert e.value.argument == "max_solutions"
