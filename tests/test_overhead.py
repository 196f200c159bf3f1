"""The fixed costs around a solve's iterations: the library seeds' nearest-pose search, the
``near_singular`` flags of the finish, the engine of a few targets, the settings' checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from batchik.solver import seeding

from .conftest import robot


@pytest.mark.parametrize("name", ["kinova", "ur5"])
@pytest.mark.parametrize("k", [1, 3, 8])
def test_the_nearest_library_poses_are_those_of_the_distance_matrix(name, k):
    """The compiled search (position term first, rotation term on the short list) picks the same
    library entries, in the same order, as the augmented matrix product and ``topk``."""
    r = robot(name, torch.float32)
    lib_q, p_l, r_l = r.oracle.seed_library(1024)
    q = r.sample(300, generator=5)
    T = r.fk(q).double()
    T[150:, :3, 3] += 0.05 * torch.randn(150, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    want = seeding._nearest(T, p_l, r_l, k)
    got = seeding._nearest64(np.ascontiguousarray(T[:, :3, 3].numpy()),
                             np.ascontiguousarray(T[:, :3, :3].reshape(-1, 9).numpy()),
                             p_l.numpy(), r_l.numpy(), k, seeding.ROT_SCALE**2)
    assert np.array_equal(got, want.numpy())
    seeds = seeding.fixed_library_seeds(r, T, k, 1024)
    assert torch.equal(seeds, lib_q[want].to(r.dtype))


def test_the_nearest_search_keeps_the_first_of_equal_distances_and_takes_at_most_the_library():
    p_l = np.array([[0.0, 0, 0], [1, 0, 0], [0, 0, 0], [0.5, 0, 0]])
    r_l = np.tile(np.eye(3).reshape(1, 9), (4, 1))
    got = seeding._nearest64(np.zeros((1, 3)), np.eye(3).reshape(1, 9), p_l, r_l, 3, 0.09)
    assert got.tolist() == [[0, 2, 3]]
    assert seeding._nearest64(np.zeros((1, 3)), np.eye(3).reshape(1, 9), p_l, r_l, 0, 0.09).shape == (1, 0)


def test_the_near_singular_flags_of_many_targets_are_those_of_svdvals():
    """Past the per-target engine's batch size the finish flags near-singular answers from the
    batched Jacobian by the host's Cholesky test: the same flags as its singular values."""
    from batchik import jacobian, solve
    from batchik.diagnostics import NEAR_SINGULAR_THRESHOLD
    from batchik.solver.pinocchio_lm import PINOCCHIO_MAX_TARGETS

    r = robot("kinova", torch.float32)
    B = PINOCCHIO_MAX_TARGETS + 44
    q = r.sample(B, generator=3)
    q[: B // 2, 1::2] = 0.01 * torch.randn(B // 2, 3, generator=torch.Generator().manual_seed(0))  # the arm stretched
    res = solve(r, r.fk(q), generator=0, engine="compiled")
    want = torch.linalg.svdvals(jacobian(r, res.q).double())[:, -1] < NEAR_SINGULAR_THRESHOLD
    assert torch.equal(res.near_singular, want)
    assert 0 < int(want.sum()) < B


def test_a_solve_s_settings_are_checked_once_and_their_config_kept():
    import batchik
    from batchik import SolveConfig
    from batchik.solver.config import updated

    base = SolveConfig()
    one = updated(base, {"engine": "compiled", "pos_tol": 1e-6})
    assert one is updated(base, {"engine": "compiled", "pos_tol": 1e-6})  # kept
    assert one.engine == "compiled" and one.pos_tol == 1e-6 and base.engine == "auto"
    other = SolveConfig(seeds_per_target=3)
    assert updated(other, {"engine": "compiled"}).seeds_per_target == 3  # the config it was asked on
    assert updated(base, {"refine": True}).refine is True
    with pytest.raises(batchik.InputTypeError, match="^refine: "):  # 1 == True, but not a bool
        updated(base, {"refine": 1})
    with pytest.raises(batchik.InputTypeError, match="^max_iters: "):
        updated(base, {"max_iters": True})
    with pytest.raises(batchik.InputError, match="^pos_tol: "):
        updated(base, {"pos_tol": float("nan")})
    assert type(updated(base, {"pos_tol": 1}).pos_tol) is float  # converted as before
    assert updated(base, {"max_iters": np.int64(7)}).max_iters == 7
    assert type(SolveConfig(max_iters=np.int64(7)).max_iters) is int
