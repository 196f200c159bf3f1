"""The small-batch path's shortcuts give the general path's answers and errors, to the bit: the
compiled pose projection and pose7 conversion of ``as_poses`` against torch's formulas, Pinocchio's
configuration rows against the per-row conversion (and Pinocchio's FK against batchik's), a frame
task's repeated no-op conversion, and one target against the same target inside a batch."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

import batchik
from batchik import InputError, lie
from batchik.tasks.frame import frame_task

from .conftest import robot


def _float32_inside(q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """float32 rounding with each value rounded past ``lo``/``hi`` moved back one ulp, in numpy
    (``round_inside``'s definition; ``test_solve`` checks the same rule on limits' end cases)."""
    out = np.asarray(q, dtype=np.float64).astype(np.float32)
    back = out.astype(np.float64)
    above, below = back > hi, back < lo
    out[above] = np.nextafter(out[above], np.float32(-np.inf))
    out[below] = np.nextafter(out[below], np.float32(np.inf))
    return out


def _rotations(n: int, seed: int) -> torch.Tensor:
    """``(n, 4, 4)`` float64 poses whose rotation blocks are not orthonormal to float64 rounding (so
    ``as_poses`` projects them): float32-rounded, noisy, near pi and near the identity."""
    g = torch.Generator().manual_seed(seed)
    R = lie.quat_to_matrix(torch.randn(n, 4, generator=g, dtype=torch.float64))
    k = n // 4
    R[:k] = R[:k].float().double()
    R[k:2 * k] += 1e-7 * torch.randn(k, 3, 3, generator=g, dtype=torch.float64)
    axis = torch.nn.functional.normalize(torch.randn(k, 3, generator=g, dtype=torch.float64), dim=-1)
    angle = math.pi - 1e-6 * torch.rand(k, 1, generator=g, dtype=torch.float64)
    R[2 * k:3 * k] = lie.so3_exp(axis * angle).float().double()
    R[3 * k:] = lie.so3_exp(1e-4 * torch.randn(n - 3 * k, 3, generator=g, dtype=torch.float64)).float().double()
    T = torch.zeros(n, 4, 4, dtype=torch.float64)
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, torch.randn(n, 3, generator=g, dtype=torch.float64), 1.0
    return T


def test_the_projection_of_poses_is_torch_s_formula_to_the_bit():
    """A CPU float64 batch is projected by the compiled twin; a tensor carrying gradients by torch's
    ``quat_to_matrix(matrix_to_quat(R))``: the same values, at every angle (pi and 0 included), for
    numpy and torch inputs, float32 ones converted first."""
    T = _rotations(4000, seed=0)
    want = torch.zeros_like(T)
    want[:, :3, :3] = lie.quat_to_matrix(lie.matrix_to_quat(T[:, :3, :3]))
    want[:, :3, 3], want[:, 3, 3] = T[:, :3, 3], 1.0
    got = lie.as_poses(T)
    assert got.dtype == torch.float64 and torch.equal(got, want)
    assert torch.equal(lie.as_poses(T.numpy()), want)
    assert torch.equal(lie.as_poses(T.reshape(2, 2000, 4, 4)), want.reshape(2, 2000, 4, 4))
    graph = lie.as_poses(T.clone().requires_grad_())  # torch's own path
    assert graph.requires_grad and torch.equal(graph.detach(), want)
    T32 = T[:8].float()
    assert torch.equal(lie.as_poses(T32, dtype=torch.float64), lie.as_poses(T32.double().requires_grad_()).detach())
    assert lie.as_poses(T).data_ptr() != T.data_ptr()  # never the caller's memory


def test_pose7_targets_become_torch_s_matrices_to_the_bit_and_refusals_say_the_same():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(500, 7, generator=g, dtype=torch.float64)
    x[:, 3:] *= torch.rand(500, 1, generator=g, dtype=torch.float64) + 0.01  # any norm
    want = lie.pose7_to_matrix(x)
    assert torch.equal(lie.as_poses(x), want)
    assert torch.equal(lie.as_poses(x.numpy()), want)
    assert torch.equal(lie.as_poses(x[0]), want[0])
    bad_rows = ((np.r_[0.1, 0.2, 0.3, 0, 0, 0, 1e-9], "quaternion"), (np.r_[np.nan, 0, 0, 0, 0, 0, 1], "non-finite"))
    for bad, why in bad_rows:
        rows = np.stack([np.r_[0, 0, 0, 0, 0, 0, 1.0], bad])
        with pytest.raises(InputError, match=why) as fast:
            lie.as_poses(rows)
        with pytest.raises(InputError) as general:
            lie.as_poses(torch.from_numpy(rows).requires_grad_())
        assert str(fast.value) == str(general.value) and "[1]" in str(fast.value)


@pytest.mark.parametrize("name", ["kinova", "tiago", "panda"])
def test_pinocchio_configuration_rows_are_the_per_row_conversion_and_give_batchik_s_fk(name):
    """The gathered rows (continuous joints as cos, sin; off-chain joints neutral) equal
    ``to_pinocchio`` row by row, and Pinocchio's FK there is batchik's float64 FK, for the robot and
    for it with a joint locked (the chain map then goes row by row)."""
    r = robot(name, torch.float64)
    mid = float((r.lower64[1] + r.upper64[1]) / 2)
    for rr in (r, r.lock({r.joint_names[1]: mid})):
        pm = rr.oracle.pinocchio
        q = rr.sample(200, generator=2).numpy()  # (many angles: the compiled and numpy trig alike)
        rows = pm.to_pinocchio_rows(q)
        assert np.array_equal(rows, np.stack([pm.to_pinocchio(x) for x in q]))
        np.testing.assert_allclose(pm.fk(q), rr.fk(torch.from_numpy(q)).numpy(), rtol=0, atol=1e-12)


def test_a_frame_task_s_no_op_conversion_is_itself_and_a_real_one_still_converts():
    task = frame_task(lie.as_poses(_rotations(3, seed=2)))
    assert task.to(torch.float64, "cpu") is task and task.to(torch.float64, "cpu") is task
    t32 = task.to(torch.float32)
    assert t32 is not task and t32.R.dtype == torch.float32 and t32.p.dtype == torch.float32
    assert t32.to(torch.float32) is t32 and task.to(torch.float32).R.dtype == torch.float32
    other = replace(task, R=task.R.float())  # a new task: converted again, nothing carried over
    assert other.to(torch.float64, "cpu").R.dtype == torch.float64


@pytest.mark.parametrize("name,engine", [("kinova", "auto"), ("kinova", "compiled"), ("xarm7", "auto"),
                                         ("panda", "auto"), ("ur5", "auto")])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_one_target_is_answered_as_the_same_target_in_a_batch(name, engine, dtype):
    """One pose, in each form it may come in, gets the q, verdict and errors that the same pose gets
    as row 0 of a batch (8 targets: the per-target engine's one-by-one loop; 16 on the compiled
    engine, whose serial and parallel kernels agree) with the same generator."""
    r = robot(name, dtype)
    B = 16 if engine == "compiled" else 8
    T = robot(name, torch.float64).fk(r.sample(B, generator=3).double())
    T[B // 2:, :3, 3] += 0.05  # some need iterating, some may be out of reach
    T32 = T.float()
    many = batchik.solve(r, T, generator=11, engine=engine)
    many32 = batchik.solve(r, T32, generator=11, engine=engine)
    for target, ref, pose in ((T[0], many, T[:1]), (T[:1], many, T[:1]), (T[0].numpy(), many, T[:1]),
                              (T[:1].numpy(), many, T[:1]), (T32[0], many32, T32[:1]),
                              (T32[:1].numpy(), many32, T32[:1])):
        one = batchik.solve(r, target, generator=11, engine=engine)
        assert one.q.shape == (1, r.dof) and one.q.dtype == dtype
        assert torch.equal(one.q[0], ref.q[0]) and torch.equal(one.all_q[0], ref.all_q[0])
        assert bool(one.success[0]) == bool(ref.success[0])
        assert torch.equal(one.pos_err[0], ref.pos_err[0]) and torch.equal(one.rot_err[0], ref.rot_err[0])
        # the verdict is Pinocchio's on exactly the returned q, against the pose as checked (projected)
        j = r.oracle.judge(one.q.double().numpy(), lie.as_poses(pose, dtype=torch.float64).numpy(), 1e-5, 1e-4)
        assert bool(j.success[0]) == bool(one.success[0]) and j.pos_err[0] == float(one.pos_err[0])
        assert j.rot_err[0] == float(one.rot_err[0])


@pytest.mark.parametrize("bad", ["shape", "rigid", "nan", "quaternion"])
def test_one_bad_target_is_refused_as_in_a_batch(bad):
    """The same refusal for one pose in every form (a matrix or a 7-vector as an array, a float64 or a
    float32 tensor) as for a batch of it, which also names the row; a single pose's message names
    no index (it said "at index []")."""
    r = robot("kinova", torch.float32)
    T = robot("kinova", torch.float64).fk(r.sample(1, generator=3).double())[0].numpy()
    if bad == "shape":
        T = T[:3]
    elif bad == "rigid":
        T[:3, :3] *= 1.01
    elif bad == "nan":
        T[0, 3] = np.nan
    else:
        T = np.r_[0.1, 0.2, 0.3, 0, 0, 0, 1e-9]
    single, batch = [], []
    for target in (T, torch.from_numpy(T), torch.from_numpy(T).float()):
        for out, x in ((single, target), (batch, target[None])):
            with pytest.raises(InputError) as info:
                batchik.solve(r, x, generator=0)
            assert info.value.argument == "targets"
            out.append(str(info.value))
    assert len(set(single)) == 1 and len(set(batch)) == 1, (single, batch)
    if bad != "shape":
        assert "index" not in single[0] and single[0] == batch[0].replace(" at index [0]", "")


def test_the_compiled_held_joints_rule_is_numpy_s():
    """The Pinocchio LM's held-joint test (compiled for numpy arrays) holds the joints numpy's rule
    holds: on a limit or past it and pushed outwards, never an unbounded one."""
    from batchik.tasks.linalg import _held_joints64, held_joints

    g = np.random.default_rng(0)
    lo, hi = np.array([-1.0, -2.0, -np.inf, 0.0, -0.5]), np.array([1.0, 2.0, np.inf, 0.0, 0.5])
    q = g.uniform(-2.5, 2.5, (400, 5))
    q[::3] = np.clip(q[::3], lo, hi)  # many exactly on a limit
    dq = g.standard_normal((400, 5))
    dq[::7, 1] = 0.0
    dq[::11, 0] = np.nan
    assert np.array_equal(_held_joints64(q, lo, hi, dq, 0.0), held_joints(q, lo, hi, dq))
    assert held_joints(q, lo, hi, dq)[::3].any()


def _angles(dtype: torch.dtype, seed: int) -> torch.Tensor:
    """``(600, 7)`` angles [rad] of every kind a wrap meets: uniform over several turns, the ends
    (+-pi and their neighbours in ``dtype``, odd multiples of pi), zeros of both signs, inf and NaN."""
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(600, 7, generator=g, dtype=torch.float64) * 40 - 20).to(dtype)
    pi = torch.tensor(math.pi, dtype=dtype)
    ends = [pi, -pi, 3 * pi, -3 * pi, 0.0 * pi, -0.0 * pi, float("inf"), float("-inf"), float("nan")]
    for k in range(1, 5):
        ends += [torch.nextafter(pi, pi.new_tensor(0.0)) * (-1) ** k, torch.nextafter(pi, pi.new_tensor(9.0)) * (-1) ** k]
    ends_t = torch.stack([torch.as_tensor(e, dtype=dtype) for e in ends])
    q.view(-1)[: ends_t.numel() * 7 : 7] = ends_t  # in every column, at every offset of torch's vector loop
    for c in range(1, 7):
        q[c * 20 : c * 20 + len(ends_t), c] = ends_t
    return q


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_host_wrap_is_torch_s_to_the_bit(dtype):
    """``wrap_angles`` on a host tensor without a graph (numpy finishes torch's atan2) gives the
    values of torch's own path (a tensor that carries gradients) bit for bit, for one row, one
    target's seed slots and a batch, contiguous or not, every end case included."""
    from batchik.robots import wrap_angles

    q_all = _angles(dtype, seed=5)
    mask = torch.tensor([True, False, True, True, False, False, True])
    for q in (q_all, q_all[:1], q_all[:6].reshape(1, 6, 7), q_all[:, ::2], q_all.T.contiguous().T):
        m = mask[: q.shape[-1]]
        got = wrap_angles(q, m)
        want = wrap_angles(q.detach().requires_grad_(), m).detach()
        assert got.dtype == dtype and got.shape == q.shape
        bits = [np.ascontiguousarray(t.numpy()).view(np.uint8) for t in (got, want)]
        assert np.array_equal(*bits)
        assert not np.shares_memory(got.numpy(), q.numpy())
    assert wrap_angles(q_all, torch.zeros(7, dtype=torch.bool)) is q_all
    r = robot("kinova", dtype)  # a robot's own wrap (its host mask) is the same function
    q = q_all[:12, :r.dof].reshape(2, 6, r.dof)
    want = wrap_angles(q.detach().requires_grad_(), r.continuous).detach()
    assert np.array_equal(r.wrap_continuous(q).numpy().view(np.uint8), want.numpy().view(np.uint8))
    # inside torch.func's transforms (tensors without storage, or carrying gradients) torch's own path
    rows = q.reshape(-1, r.dof)
    mapped = torch.func.vmap(r.wrap_continuous)(rows)
    assert np.array_equal(mapped.numpy().view(np.uint8), r.wrap_continuous(rows).numpy().view(np.uint8))
    grad = torch.func.grad(lambda x: r.wrap_continuous(x).sum())(rows[0].clone())
    assert torch.allclose(grad, torch.ones_like(grad), rtol=0, atol=1e-6)  # (d wrap / dq = 1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_finish_wraps_each_candidate_once_after_its_clip(dtype):
    """``finish_rows`` clips a candidate and wraps it once (``clipped_inside``): a continuous joint has
    infinite limits (the loader's rule), so that is the wrap before the clip, bit for bit, and the
    answer lies inside the limits with its continuous joints in ``(-pi, pi]``."""
    from batchik.solver.config import SolveConfig
    from batchik.solver.finish import finish_rows

    r = robot("kinova", dtype)
    lo, hi = r.limits64
    cont = r._continuous64
    assert np.isinf(lo[cont]).all() and np.isinf(hi[cont]).all()
    q = _angles(torch.float64, seed=7)[:, : r.dof].numpy() * 3.0  # continuous joints well past pi
    q = np.where(np.isfinite(q), q, 0.5)
    T = r.fk(torch.as_tensor(np.clip(q, np.where(np.isinf(lo), -9, lo), np.where(np.isinf(hi), 9, hi))).to(dtype))
    got, _, _, _ = finish_rows(r, q, T.double().numpy(), SolveConfig(), None, None, False, True, False)
    want = np.minimum(np.maximum(r.wrap_host(q), lo), hi)  # wrapped, then clipped, then rounded alone
    if dtype == torch.float32:
        want = _float32_inside(want, *r._rounding_limits64)
    assert got.numpy().dtype == want.dtype and np.array_equal(got.numpy().view(np.uint8), want.view(np.uint8))
    out = got.double().numpy()
    assert (out[:, cont] > -math.pi).all() and (out[:, cont] <= math.pi).all()
    assert ((out >= lo) & (out <= hi)).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rounding_inside_the_limits_wraps_as_numpy_did_to_the_bit(dtype):
    """``round_inside``'s wrap (numpy's trig on every joint, one compiled pass for the ends) gives
    what numpy's operations on the continuous joints alone gave, bit for bit, then the same rounding
    into the limits, for one row and a batch, every end case included."""
    r = robot("kinova", dtype)
    lo, hi = r.limits64
    q = _angles(torch.float64, seed=6)[:, : r.dof].numpy()
    q = np.where(np.isinf(q), 0.5, q)
    q = np.where(np.isfinite(lo), np.clip(q, lo, hi), q)  # inside the limits
    wrap = r._continuous64
    for rows in (q[:1], q[0], q[:6].reshape(1, 6, r.dof), q, np.asfortranarray(q)):
        want = np.array(rows, dtype=np.float64)  # numpy's wrap of the continuous joints alone
        w = np.arctan2(np.sin(want[..., wrap]), np.cos(want[..., wrap]))
        want[..., wrap] = np.where(w <= -math.pi, w + 2 * math.pi, w)
        got = r.round_inside(rows, torch.float64).numpy()
        assert got.shape == want.shape and np.array_equal(np.ascontiguousarray(got).view(np.uint8),
                                                          np.ascontiguousarray(want).view(np.uint8))
        assert not np.shares_memory(got, rows)
        out = r.round_inside(rows).numpy()
        if dtype == torch.float32:
            lo32, hi32 = r._rounding_limits64
            ref = _float32_inside(np.ascontiguousarray(want).reshape(-1, r.dof), lo32, hi32).reshape(want.shape)
            assert out.dtype == np.float32 and np.array_equal(out.view(np.uint8), ref.view(np.uint8))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_host_seeds_are_torch_s_to_the_bit(dtype):
    """The per-target engines' seeds put together in numpy (uniform draws scaled in numpy, library
    picks gathered there) are the torch path's values bit for bit, and the generator ends in the
    same state."""
    from batchik.solver.seeding import fixed_library_seeds, make_seeds, random_seeds

    r = robot("kinova", dtype)
    for n in (1, 3, 500):
        g1, g2 = torch.Generator().manual_seed(n), torch.Generator().manual_seed(n)
        a, b = random_seeds(r, n, "uniform", g1), random_seeds(r, n, "uniform", g2, host=True)
        assert isinstance(b, np.ndarray) and b.dtype == a.numpy().dtype and np.array_equal(a.numpy(), b)
        assert torch.equal(g1.get_state(), g2.get_state())
    T = robot("kinova", torch.float64).fk(r.sample(40, generator=8).double())
    T[20:, :3, 3] += 0.3  # (some far from every library pose)
    want = fixed_library_seeds(r, T.to(dtype), 3, 1024)
    got = fixed_library_seeds(r, T, 3, 1024, host=True)
    assert want.dtype == dtype and np.array_equal(want.numpy(), got) and got.dtype == want.numpy().dtype
    user = r.sample(40, generator=9)
    # The host assembly (one compiled pass without the user's seeds) against the general one (a torch
    # engine's parts, cast), for several numbers of seeds; the generator left in the same state.
    for q0, S in ((None, 6), (None, 1), (None, 2), (None, 11), (user, 6), (user, 1)):
        g_host, g_ref = torch.Generator().manual_seed(S), torch.Generator().manual_seed(S)
        host = make_seeds(r, T, S, q0, "library", g_host, fixed_library=True, dtype=torch.float64)
        k = 0 if q0 is None else 1
        n_near = (S - k + 1) // 2
        parts = [] if q0 is None else [q0[:, None]]
        if S > k:
            parts += [fixed_library_seeds(r, T, n_near, 1024)]
        if S - k - n_near > 0:
            parts += [random_seeds(r, 40 * (S - k - n_near), "uniform", g_ref).reshape(40, -1, r.dof)]
        want = torch.cat([p.double() for p in parts], dim=1)
        assert host.dtype == torch.float64 and host.shape == (40, S, r.dof) and torch.equal(host, want), (q0, S)
        assert torch.equal(g_host.get_state(), g_ref.get_state())


@pytest.mark.parametrize("name", ["kinova", "tiago", "panda", "ur5"])
def test_the_one_row_judge_is_the_batch_judge_to_the_bit(name):
    """One configuration of a single end frame is judged on its placement alone (``Oracle.placement``);
    the errors, the limits and the verdict are the batch judge's (``Oracle.frames``) to the bit, row by
    row, near the tolerances and past the limits, on the robot and on it with a joint locked."""
    r = robot(name, torch.float64)
    mid = float((r.lower64[1] + r.upper64[1]) / 2)
    for rr in (r, r.lock({r.joint_names[1]: mid})):
        o = rr.oracle
        q = rr.sample(60, generator=5).numpy()
        T = o.fk(q)
        g = np.random.default_rng(0)
        q = q + g.normal(scale=1e-5, size=q.shape) * g.random((len(q), 1))  # either side of the tolerances
        j = int(np.nonzero(np.isfinite(rr.upper64))[0][0])
        q[:10, j] = rr.upper64[j] + 1e-9  # past a limit
        task = o.task(T)
        for rot_tol in (1e-4, None):
            batch = o.judge(q, task, 1e-5, rot_tol)
            assert 0 < batch.success.sum() < len(q)
            for b in range(len(q)):
                row = task.take(torch.tensor([b]))
                for one in (o.judge(q[b:b + 1], row, 1e-5, rot_tol), o.judge(q[b], T[b:b + 1], 1e-5, rot_tol)):
                    assert one.jacobian is None
                    for f in ("pos_err", "rot_err", "within_limits", "success"):
                        assert np.array_equal(getattr(one, f), getattr(batch, f)[b:b + 1]), (f, b)
                with_J = o.judge(q[b:b + 1], row, 1e-5, rot_tol, jacobian=True)  # (the batch's path)
                assert np.array_equal(with_J.pos_err, batch.pos_err[b:b + 1])
                assert np.array_equal(with_J.jacobian, o.jacobian(q[b:b + 1]))


@pytest.mark.parametrize("name", ["kinova", "panda"])
def test_the_deferred_result_fields_are_the_eager_values(name):
    """``all_q`` (rounded to the robot's dtype from the host engine's float64) and ``near_singular``
    are computed where read: until then the result holds the function; read, replaced, copied or
    pickled, they are what the eager computation gives (``near_singular`` from the judge's Jacobians at
    exactly the returned ``q``, even once the caller has changed ``q``)."""
    import copy
    import pickle
    from dataclasses import FrozenInstanceError

    from batchik.diagnostics import near_singular
    from batchik.solver.result import Later

    r = robot(name, torch.float32)
    T = robot(name, torch.float64).fk(r.sample(3, generator=4).double())
    for k in range(3):
        res = batchik.solve(r, T[k], generator=k)
        assert type(res.__dict__["all_q"]) is Later and type(res.__dict__["near_singular"]) is Later
        J = r.oracle.jacobian(res.q.double().numpy())
        want_singular = near_singular(r, res.q, J=J)
        res.q[:] = 0.0  # the caller's own tensor: the deferred values are the returned q's
        for got in (res, copy.copy(res), pickle.loads(pickle.dumps(res)), replace(res, pos_tol=1.0)):
            assert torch.equal(got.near_singular, want_singular)
            assert got.all_q.dtype == torch.float32 and got.all_q.shape == (1, res.config.seeds_per_target, r.dof)
        assert type(res.__dict__["all_q"]) is torch.Tensor and res.all_q is res.all_q  # computed once
        with pytest.raises(FrozenInstanceError):
            res.all_q = res.all_q


def test_a_cpu_tensor_target_is_checked_as_its_array():
    """A float32 or float64 CPU tensor of matrices takes the host arrays' check: the same poses (exact
    ones as they are, others projected) and the same refusals as its array, in either dtype asked."""
    T = _rotations(40, seed=3)
    for t in (T, T.float(), T[:1].float(), T.float().double()):
        for dtype in (None, torch.float32, torch.float64):
            got = lie.as_poses(t, dtype=dtype)
            assert torch.equal(got, lie.as_poses(t.numpy(), dtype=dtype)) and got.data_ptr() != t.data_ptr()
            want = lie.as_poses(t.clone().requires_grad_(), dtype=dtype).detach()  # torch's own path
            assert got.dtype == want.dtype and torch.allclose(got, want, rtol=0, atol=1e-6)
    bad = T.clone()
    bad[3, :3, :3] *= 1.01
    with pytest.raises(InputError) as tensor_refusal:
        lie.as_poses(bad)
    with pytest.raises(InputError) as array_refusal:
        lie.as_poses(bad.numpy())
    assert str(tensor_refusal.value) == str(array_refusal.value) and "[3]" in str(tensor_refusal.value)


def test_the_compiled_ranking_of_seeds_is_numpy_s_rule():
    """``finish``'s seed ranking of float64 errors (one compiled pass) is ``tolerance_score`` and the
    stable argsort of the scores with those within tolerance as 0: the same scores and orders to the
    bit, with ties, exact tolerances, infinities and NaN, position only too."""
    from batchik.solver.finish import ranked_seeds
    from batchik.tasks import tolerance_score

    g = np.random.default_rng(7)
    B, S = 400, 7
    pe = g.choice([0.0, 5e-6, 1e-5, 2e-5, 1.0, np.inf, np.nan], size=(B, S)) * g.choice([1.0, 0.5, 3.0], size=(B, S))
    re = g.choice([0.0, 1e-4, 3e-4, np.inf, np.nan], size=(B, S)) * g.random((B, S))
    pe[:50], re[:50] = 1e-5 * g.random((50, S)) * 2, 1e-4 * g.random((50, S)) * 2  # around the tolerances
    for rot_tol in (1e-4, None):
        want = tolerance_score(pe, re, 1e-5, rot_tol)
        score, order = ranked_seeds(pe, re, 1e-5, rot_tol)
        assert np.array_equal(score, want, equal_nan=True)
        assert order.dtype == np.int64
        assert np.array_equal(order, np.argsort(np.where(want <= 1, 0.0, want), axis=1, kind="stable"))
