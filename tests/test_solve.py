"""batchik.solve end to end: success judged by Pinocchio, limits, determinism, warm starts, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import batchik
from batchik import InputError, InputTypeError, lie

from .conftest import oracle, robot

N_PER_ROBOT = 400


def _reachable(r, n, seed):
    q = r.sample(n, generator=seed)
    return q, r.fk(q)


@pytest.mark.parametrize("dtype", [torch.float32])
def test_every_bundled_robot_solves_reachable_targets(robot_name, dtype):
    """Acceptance: >= 99.5% at 1e-5 m / 1e-4 rad with default settings, every q within limits."""
    r = robot(robot_name, dtype)
    _, T = _reachable(r, N_PER_ROBOT, seed=100)
    res = batchik.solve(r, T, generator=0)
    assert res.q.shape == (N_PER_ROBOT, r.dof) and res.q.dtype == dtype
    assert res.pos_tol == 1e-5 and res.rot_tol == 1e-4
    assert res.success_rate >= 0.995, res.summary()
    assert bool(res.within_limits.all()) and bool(r.within_limits(res.q).all())
    # the verdict is Pinocchio's, for exactly the q returned
    j = oracle(robot_name).judge(res.q.double().numpy(), T.double().numpy(), 1e-5, 1e-4)
    np.testing.assert_array_equal(j.success, res.success.numpy())
    np.testing.assert_allclose(j.pos_err, res.pos_err.numpy(), rtol=0, atol=0)


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_panda_and_ur5_reach_999_per_mille(name):
    r = robot(name, torch.float32)
    _, T = _reachable(r, 2000, seed=200)
    res = batchik.solve(r, T, generator=1)
    assert res.success_rate >= 0.999, res.summary()


def test_float64_end_to_end_reaches_machine_precision():
    r = robot("panda")
    _, T = _reachable(r, 200, seed=3)
    res = batchik.solve(r, T, generator=0, pos_tol=1e-10, rot_tol=1e-10)
    assert res.q.dtype == torch.float64
    assert res.success_rate >= 0.995
    assert float(res.pos_err.median()) < 1e-12  # the polish goes far below the tolerance


@pytest.mark.parametrize("engine", ["auto", "batched"])  # (auto: these arms' closed forms go per target)
def test_same_generator_same_result_and_pose7_equals_matrix(engine):
    r = robot("ur5", torch.float32)
    _, T = _reachable(r, 100, seed=4)
    a = batchik.solve(r, T, generator=5, engine=engine)
    b = batchik.solve(r, T, generator=5, engine=engine)
    assert torch.equal(a.q, b.q) and torch.equal(a.success, b.success)
    c = batchik.solve(r, lie.matrix_to_pose7(T.double()), generator=5, engine=engine)
    assert torch.equal(a.success, c.success)
    torch.testing.assert_close(a.q, c.q, atol=1e-4, rtol=0)
    g = torch.Generator().manual_seed(5)
    d = batchik.solve(r, T.numpy(), generator=g, engine=engine)  # numpy input, explicit generator
    assert torch.equal(a.q, d.q)


def test_result_shapes_and_all_seeds():
    r = robot("panda", torch.float32)
    _, T = _reachable(r, 30, seed=6)
    # (the batched engine: its float32 convergence is what is compared with the verdict below)
    res = batchik.solve(r, T, seeds_per_target=5, stop_when_solved=False, judge_all_seeds=True, generator=0,
                        engine="batched")
    B, S, dof = 30, 5, 7
    assert res.all_q.shape == (B, S, dof) and res.all_converged.shape == (B, S)
    assert res.all_success.shape == (B, S)
    assert res.success.shape == res.pos_err.shape == res.rot_err.shape == res.iterations.shape == (B,)
    assert res.pos_err.dtype == torch.float64
    # without early exit most seeds converge, and the verified mask agrees with the solver's
    assert res.all_success.float().mean() > 0.3
    # converged in float32 at half the tolerances implies verified in float64 (bar float32 rounding)
    assert int((res.all_converged & ~res.all_success).sum()) <= 2
    assert bool(r.within_limits(res.all_q).all())
    s = res.stats()
    assert s["targets"] == B and 0 <= s["success_rate"] <= 1 and s["total_s"] > 0


def test_summary_is_a_readable_multi_line_text_and_stats_the_numbers():
    r = robot("ur5", torch.float32)
    _, T = _reachable(r, 20, seed=3)
    res = batchik.solve(r, T, generator=0, seeds_per_target=2)
    text = res.summary()
    assert isinstance(text, str)
    lines = text.splitlines()
    assert lines[0] == "IKResult: 20 targets, 2 seeds each, torch.float32, cpu"
    assert [ln.split()[0] for ln in lines[1:]] == ["success", "pos_err", "rot_err", "limits", "time"]
    assert f"{100 * res.success_rate:.2f}%" in lines[1] and "pos_tol 1e-05 m" in lines[1]
    assert f"{res.stats()['pos_err_median']:.2e}" in lines[2]
    assert "position only" in batchik.solve(r, T, generator=0, rot_weight=0.0).summary()


def test_float32_with_tolerances_it_cannot_meet_warns_to_use_float64():
    import warnings

    r = robot("ur5", torch.float32)
    _, T = _reachable(r, 4, seed=5)
    with pytest.warns(batchik.PrecisionWarning, match=r"pos_tol 1e-09 m below what a float32 q can meet.*float64"):
        batchik.solve(r, T, pos_tol=1e-9, max_iters=3)
    with pytest.warns(batchik.PrecisionWarning, match=r"^rot_tol 1e-08 rad below"):
        batchik.solve(r, T, rot_tol=1e-8, max_iters=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        batchik.solve(r, T, max_iters=3)  # the defaults are fine
        batchik.solve(r, T, rot_weight=0.0, rot_tol=1e-9, max_iters=3)  # position only: rot_tol unused
        batchik.solve(robot("ur5"), T.double(), pos_tol=1e-9, max_iters=3)  # float64 can


@pytest.mark.parametrize("engine", ["auto", "batched"])  # (auto: these arms' closed forms go per target)
def test_early_exit_costs_fewer_iterations(engine):
    r = robot("panda", torch.float32)
    _, T = _reachable(r, 200, seed=7)
    fast = batchik.solve(r, T, generator=0, engine=engine)
    full = batchik.solve(r, T, generator=0, stop_when_solved=False, engine=engine)
    assert fast.iterations.float().mean() < full.iterations.float().mean()
    assert fast.success_rate >= 0.99 and full.success_rate >= 0.99


@pytest.mark.parametrize("engine", ["auto", "batched"])  # (auto: these arms' closed forms go per target)
def test_warm_start_converges_at_once(engine):
    r = robot("panda", torch.float32)
    q, T = _reachable(r, 50, seed=8)
    near = torch.minimum(torch.maximum(q + 1e-3, r.lower), r.upper)
    res = batchik.solve(r, T, initial_q=near, seeds_per_target=1, generator=0, engine=engine)
    assert res.success.all() and int(res.iterations.max()) <= 5
    assert (res.seed_index == 0).all()
    res_k = batchik.solve(r, T, initial_q=torch.stack([near, near], 1), seeds_per_target=1, engine=engine)
    assert res_k.all_q.shape[1] == 2


@pytest.mark.parametrize("engine", ["auto", "batched"])  # (auto: these arms' closed forms go per target)
def test_unreachable_targets_come_back_unsolved_with_the_closest_solution(engine):
    r = robot("ur5", torch.float32)
    T = torch.eye(4).repeat(3, 1, 1)
    T[:, 0, 3] = torch.tensor([3.0, 5.0, 0.5])  # beyond the UR5's ~0.9 m reach for the first two
    res = batchik.solve(r, T, generator=0, max_iters=40, engine=engine)
    assert res.success.tolist()[:2] == [False, False]
    assert bool(res.within_limits.all())
    reach = r.fk(res.q)[:2, :3, 3].norm(dim=-1)
    assert (reach > 0.8).all()  # stretched towards the target
    assert torch.allclose(res.pos_err[:2], (r.fk(res.q)[:2, :3, 3].double() - T[:2, :3, 3].double()).norm(dim=-1), atol=1e-6)


@pytest.mark.parametrize("engine", ["auto", "batched"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_far_targets_come_back_unsolved_and_the_rest_of_the_batch_solved(dtype, engine):
    """A target 1e4 m or 1e30 m away made the float64 polish's normal equations singular
    (numpy LinAlgError) and aborted the whole batch."""
    r = robot("panda", dtype)
    T = r.fk(r.sample(4, generator=0))
    T[1, 0, 3] += 1e4
    T[2, 0, 3] += 1e30
    res = batchik.solve(r, T, generator=0, engine=engine)
    assert res.success.tolist() == [True, False, False, True]
    assert torch.isfinite(res.q).all() and torch.isfinite(res.all_q).all()
    assert bool(res.within_limits.all())
    assert res.pos_err[1] == pytest.approx(1e4, rel=1e-3) and res.pos_err[2] == pytest.approx(1e30, rel=1e-6)
    one = r.fk(r.sample(1, generator=0))
    one[:, 0, 3] += 1e4
    assert batchik.solve(r, one, generator=0, engine=engine).success.tolist() == [False]


def test_far_target_through_the_command_line_is_a_failed_row(tmp_path, capsys):
    from batchik import cli

    r = robot("panda", torch.float32)
    T = r.fk(r.sample(3, generator=2)).double().numpy()
    T[1, 0, 3] += 1e4
    np.save(tmp_path / "T.npy", T)
    assert cli.main(["solve", "--robot", "panda", "--targets", str(tmp_path / "T.npy"),
                     "--out", str(tmp_path / "S.npz"), "--seeds", "2"]) == 0, capsys.readouterr().err
    assert np.load(tmp_path / "S.npz")["success"].tolist() == [True, False, True]


def test_far_target_in_a_dataset_is_a_failed_row(tmp_path):
    r = robot("panda", torch.float32)
    T = r.fk(r.sample(6, generator=1)).double().numpy()
    T[2, 0, 3] += 1e4
    batchik.generate_dataset("panda", None, tmp_path / "d", targets=T, shard_size=6, seeds_per_target=2,
                             workers=1, progress="none")
    from batchik.datasets import column_numpy

    ok = column_numpy(batchik.read_dataset(tmp_path / "d"), "success")
    assert not ok[2] and ok.sum() == 5


def test_position_only_solves_with_any_orientation():
    r = robot("panda", torch.float32)
    q, T = _reachable(r, 100, seed=9)
    T = T.clone()
    T[:, :3, :3] = torch.eye(3)
    res = batchik.solve(r, T, rot_weight=0.0, generator=0)
    assert res.success_rate >= 0.99 and res.rot_tol is None
    j = oracle("panda").judge(res.q.double().numpy(), T.double().numpy(), 1e-5, None)
    np.testing.assert_array_equal(j.success, res.success.numpy())
    # The Panda's closed form seeds with exact branches of the whole pose given (so answers often
    # keep its orientation); from uniform seeds nothing pulls towards it: orientation is not asked for.
    free = batchik.solve(r, T, rot_weight=0.0, generator=0, seeding="uniform")
    assert free.success_rate >= 0.99 and float(free.rot_err.median()) > 1e-2


def test_five_dof_arm_reaches_full_poses_exactly():
    r = robot("so100", torch.float32)
    _, T = _reachable(r, 200, seed=10)
    res = batchik.solve(r, T, generator=0)
    assert res.success_rate >= 0.995
    assert float(res.rot_err.median()) <= 1e-6  # full 6-D poses reached exactly by 5 joints


def test_chunking_gives_the_same_answers():
    # The batched LM's chunks (the UR5's closed form would take it to the per-target engine)
    r = robot("ur5", torch.float32)
    _, T = _reachable(r, 40, seed=11)
    q0 = r.sample(40, generator=3)
    kw = dict(generator=0, engine="batched")
    a = batchik.solve(r, T, initial_q=q0, seeds_per_target=1, restarts=False, **kw)
    b = batchik.solve(r, T, initial_q=q0, seeds_per_target=1, restarts=False, max_problems=7, **kw)
    # with only user seeds and no random draws, chunking must not change a single answer
    assert torch.equal(a.q, b.q) and torch.equal(a.success, b.success)
    assert torch.equal(a.iterations, b.iterations)
    c = batchik.solve(r, T, max_problems=16, **kw)  # 2 targets x 6 seeds per chunk
    assert c.success_rate >= 0.975
    assert torch.equal(c.q, batchik.solve(r, T, max_problems=16, **kw).q)


def test_single_pose_is_a_batch_of_one():
    r = robot("ur5", torch.float32)
    q, T = _reachable(r, 1, seed=12)
    res = batchik.solve(r, T[0], generator=0)
    assert res.q.shape == (1, 6) and bool(res.success[0])


@pytest.mark.parametrize(
    "targets, message",
    [
        (torch.full((2, 7), float("nan")), "non-finite"),
        (torch.zeros(2, 5), "expected shape"),
        (torch.diag(torch.tensor([2.0, 1, 1, 1]))[None], "not a rigid transform"),
        (torch.zeros(1, 7), "quaternion"),
    ],
)
def test_bad_targets_are_refused_naming_the_argument(targets, message):
    with pytest.raises(InputError, match=f"targets: .*{message}"):
        batchik.solve(robot("ur5", torch.float32), targets)


def test_bad_seeds_settings_and_types_are_refused():
    r = robot("ur5", torch.float32)
    _, T = _reachable(r, 2, seed=13)
    bad_q = r.sample(2, generator=0)
    bad_q[1, 2] = 4.0  # elbow limit is pi
    with pytest.raises(InputError, match=r"initial_q: seed \[1, 0\] has elbow_joint = 4 outside its limits"):
        batchik.solve(r, T, initial_q=bad_q)
    with pytest.raises(InputError, match="initial_q: expected shape"):
        batchik.solve(r, T, initial_q=torch.zeros(3, 6))
    with pytest.raises(InputTypeError, match="unknown setting.*seeds"):
        batchik.solve(r, T, seeds=4)
    with pytest.raises(InputError, match="seeds_per_target"):
        batchik.solve(r, T, seeds_per_target=0)
    with pytest.raises(InputError, match="pos_tol"):
        batchik.solve(r, T, pos_tol=-1.0)
    with pytest.raises(InputTypeError, match="robot"):
        batchik.solve("ur5", T)
    with pytest.raises(InputTypeError, match="config"):
        batchik.solve(r, T, config={"seeds_per_target": 2})


def test_continuous_joints_come_back_wrapped():
    r = robot("kinova", torch.float32)
    _, T = _reachable(r, 100, seed=14)
    res = batchik.solve(r, T, generator=0)
    assert res.success_rate >= 0.99
    cont = r.continuous
    assert bool((res.q[:, cont].abs() <= np.pi).all()) and bool((res.all_q[..., cont].abs() <= np.pi).all())


def test_targets_that_require_grad_and_empty_batches():
    r = robot("ur5", torch.float32)
    _, T = _reachable(r, 5, seed=15)
    res = batchik.solve(r, T.clone().requires_grad_(True), generator=0)
    assert res.success.all()
    with pytest.raises(InputError, match="empty batch"):
        batchik.solve(r, torch.zeros(0, 4, 4))
    with pytest.raises(InputError, match=r"expected shape \(B, 4, 4\) or \(B, 7\).*got \(2, 2, 7\)"):
        batchik.solve(r, torch.zeros(2, 2, 7))


@settings(max_examples=15, deadline=None)
@given(st.sampled_from(["panda", "ur5", "kinova", "so101", "tiago"]), st.integers(0, 2**31 - 1))
def test_any_reachable_pose_is_solved_and_verified(name, seed):
    """Property: FK of a random q is solved, and the verdict is Pinocchio's for the returned q."""
    r = robot(name, torch.float32)
    _, T = _reachable(r, 8, seed=seed)
    res = batchik.solve(r, T, generator=seed)
    assert res.success_rate >= 7 / 8
    j = oracle(name).judge(res.q.double().numpy(), T.double().numpy(), 1e-5, 1e-4)
    np.testing.assert_array_equal(j.success, res.success.numpy())
    assert bool(r.within_limits(res.q).all())


def test_polish_and_judge_clips_polishes_only_when_asked_and_judges_what_it_returns(monkeypatch):
    from batchik.solver.finish import polish_and_judge

    r = robot("kinova", torch.float32)  # continuous joints: wrapped on the way out
    q_true = r.sample(6, generator=3)
    T64 = r.fk(q_true).double().numpy()
    start = q_true.double() + 0.01  # near the solutions, not on them
    start[0, ~r.continuous] = torch.tensor(r.upper64, dtype=torch.float64)[~r.continuous] + 0.5  # outside the limits: clipped
    start[1, r.continuous] += 2 * np.pi  # a whole turn off: wrapped
    cfg = batchik.SolveConfig()
    spent = {}
    q_out, v = polish_and_judge(r, start, T64, cfg, timings=spent)
    assert q_out.dtype == torch.float32 and q_out.shape == (6, r.dof) and set(spent) == {"refine", "judge"}
    assert bool(r.within_limits(q_out).all()) and bool((q_out[:, r.continuous].abs() <= np.pi).all())
    again = r.oracle.judge(q_out.double().numpy(), T64, cfg.pos_tol, cfg.rot_tol)
    np.testing.assert_array_equal(again.pos_err, v.pos_err)
    assert v.success[1:].all()  # polished onto the targets
    q64, v64 = polish_and_judge(r, start, T64, cfg, dtype=torch.float64)
    assert q64.dtype == torch.float64 and np.array_equal(v64.success, v.success)

    def no_polish(*args, **kwargs):
        raise AssertionError("refine=False must not polish")

    monkeypatch.setattr(r.oracle, "refine", no_polish)
    q_raw, v_raw = polish_and_judge(r, start, T64, batchik.SolveConfig(refine=False))
    lo, hi = np.array(r.lower64), np.array(r.upper64)
    expect = batchik.robots.wrap_continuous(r, torch.as_tensor(np.clip(start.numpy(), lo, hi))).float()
    torch.testing.assert_close(q_raw, expect, atol=1e-6, rtol=0)
    assert not v_raw.success[1:].any()  # 0.01 rad off: not within 1e-5 m


def test_round_inside_keeps_float32_values_inside_the_exact_limits():
    from batchik.robots import round_inside

    r = robot("panda", torch.float32)
    hi, lo = np.array(r.upper64), np.array(r.lower64)
    q = round_inside(r, np.stack([hi, lo]))
    assert q.dtype == torch.float32
    back = q.double().numpy()
    assert np.all(back[0] <= hi) and np.all(back[1] >= lo)
    assert np.all(np.abs(back - np.stack([hi, lo])) < 1e-6)


_RESULT_TENSORS = ("q", "success", "pos_err", "rot_err", "within_limits", "iterations", "seed_index", "all_q",
                   "all_converged", "near_singular")
_RESULT_VALUES = ("all_success", "pos_tol", "rot_tol", "task", "locked", "joint_names", "collision_free",
                  "min_distance", "collision")


@pytest.mark.parametrize("name, dtype", [("ur5", torch.float32), ("panda", torch.float32), ("ur10", torch.float64)])
def test_exact_answers_are_the_per_target_engines_result(name, dtype, monkeypatch):
    """A few targets whose first closed-form branch is exact skip the per-target LM's machinery
    (``batchik.solver.engines.exact_answers``): the result is the engine's, field by field and bit
    for bit, its gradients too; a batch it cannot answer (an unreachable target) goes to the engine
    as before."""
    import importlib

    # (Both callers of the shortcut: the pipeline's engine and the one-target lane.)
    callers = [importlib.import_module(f"batchik.solver.{m}") for m in ("engines", "one_target")]
    engines = callers[0]
    r = robot(name, dtype)
    T = robot(name).fk(robot(name).sample(40, generator=31)).numpy()
    T[34, :3, 3] += 5.0  # out of reach: that batch is the engine's
    batches = [T[k] for k in range(30)] + [T[30:33], T[33:40]]  # one target at a time, 3, 7
    exact = engines.exact_answers
    answered = []

    def recording(*args, **kwargs):
        result = exact(*args, **kwargs)
        answered.append(result is not None)
        return result

    def use(path):
        for module in callers:
            monkeypatch.setattr(module, "exact_answers", path)

    use(recording)
    fast = [batchik.solve(r, t, generator=0) for t in batches]
    use(lambda *args, **kwargs: None)
    engine = [batchik.solve(r, t, generator=0) for t in batches]
    assert len(answered) == len(batches) and sum(answered) >= 0.9 * len(batches) and not answered[-1]
    for a, b in zip(fast, engine):
        for f in _RESULT_TENSORS:
            x, y = getattr(a, f), getattr(b, f)
            assert x.dtype == y.dtype and x.device == y.device and torch.equal(x, y), f
        for f in _RESULT_VALUES:
            assert getattr(a, f) == getattr(b, f), f
        assert a.timings.keys() == b.timings.keys()
    # differentiable: the same gradients through either path
    grads = []
    for path in (recording, lambda *args, **kwargs: None):
        use(path)
        target = torch.as_tensor(T[0], dtype=dtype).requires_grad_(True)
        batchik.solve(r, target, generator=0, differentiable=True).q.sum().backward()
        grads.append(target.grad)
    assert answered[-1] and torch.equal(grads[0], grads[1])


def test_round_inside_is_float32_rounding_with_each_value_past_a_limit_moved_back_one_ulp():
    """round_inside's compiled rounding (robots._inside_kernel) against its definition in numpy:
    values on, just inside and just outside the limits, random ones, NaN, any batch shape."""
    from batchik.robots import round_inside

    r = robot("ur5", torch.float32)
    lo, hi = np.array(r.lower64), np.array(r.upper64)
    rng = np.random.default_rng(5)
    q = rng.uniform(lo, hi, size=(40, 6))
    q[:5], q[5:10] = hi, lo
    q[10:15] = hi - 1e-9
    q[15:20] = lo + 1e-9
    q[20, 3] = np.nan
    want = q.astype(np.float32)
    back = want.astype(np.float64)
    above, below = back > hi, back < lo
    want[above] = np.nextafter(want[above], np.float32(-np.inf))
    want[below] = np.nextafter(want[below], np.float32(np.inf))
    assert above.any() or below.any()  # some values do round past a limit
    got = round_inside(r, q)
    assert got.dtype == torch.float32 and np.array_equal(got.numpy(), want, equal_nan=True)
    assert np.array_equal(round_inside(r, q.reshape(4, 10, 6)).numpy(), want.reshape(4, 10, 6), equal_nan=True)
    assert np.array_equal(round_inside(r, q[0]).numpy(), want[0])


def test_clipped_inside_clips_a_value_past_a_limit_onto_it_then_rounds_as_round_inside():
    """clipped_inside (the finish's rounding of an engine's raw candidates) clips into the exact limits
    first: a value past a limit comes back as the limit (float64) or the float32 value inside it
    nearest to it, a value inside is round_inside's, NaN stays NaN."""
    from batchik.robots import round_inside

    for dtype in (torch.float64, torch.float32):
        r = robot("ur5", dtype)
        lo, hi = np.array(r.lower64), np.array(r.upper64)
        q = np.stack([hi + 0.25, lo - 0.25, (lo + hi) / 2, np.full(6, np.nan)])
        got = r.clipped_inside(q).numpy()
        assert np.array_equal(got, round_inside(r, np.clip(q, lo, hi)).numpy(), equal_nan=True)
        assert np.array_equal(got[2], round_inside(r, q[2]).numpy())
        back = got.astype(np.float64)
        assert (back[0] <= hi).all() and (back[1] >= lo).all() and np.isnan(back[3]).all()
        if dtype == torch.float64:
            assert np.array_equal(got[:2], np.stack([hi, lo]))
    assert not np.array_equal(round_inside(r, q[:1]).numpy(), r.clipped_inside(q[:1]).numpy())  # no clip there
