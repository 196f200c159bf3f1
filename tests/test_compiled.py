"""The compiled LM engine (``batchik.solver.compiled``, ``engine="compiled"``): its kinematics against
Pinocchio, its step against the batched LM's, and its solves judged by Pinocchio."""

from __future__ import annotations

import importlib

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik.solver import compiled, step
from batchik.tasks import evaluate_frame_task, frame_task, held_step
from batchik.tasks.linalg import damped_step

from .conftest import robot


def _independent_frames(r: batchik.Robot, q: np.ndarray):
    """End-frame placements and LOCAL_WORLD_ALIGNED Jacobians from a Pinocchio model built here from
    the URDF (not the oracle's), the chain's joints filled from the variables by hand."""
    model = pin.buildModelFromXML(r.urdf_xml)
    data = model.createData()
    fid = model.getFrameId(r.ee)
    cmap, coff = r.chain_map.double().numpy(), r.chain_offset.double().numpy()
    R, p, J = [], [], []
    for qs in q:
        qc = cmap @ qs + coff
        x = pin.neutral(model)
        cols = np.zeros((model.nv, r.dof))
        for name, value, row in zip(r.chain_joint_names, qc, cmap):
            jm = model.joints[model.getJointId(name)]
            if jm.nq == 2:  # continuous: (cos, sin)
                x[jm.idx_q], x[jm.idx_q + 1] = np.cos(value), np.sin(value)
            else:
                x[jm.idx_q] = value
            cols[jm.idx_v] = row
        pin.framesForwardKinematics(model, data, x)
        oMb = data.oMf[model.getFrameId(r.base)]  # poses are in the robot's base link
        M = oMb.actInv(data.oMf[fid])
        Jf = pin.computeFrameJacobian(model, data, x, fid, pin.LOCAL_WORLD_ALIGNED)
        Rb = oMb.rotation
        R.append(M.rotation.copy())
        p.append(M.translation.copy())
        J.append(np.vstack([Rb.T @ Jf[:3], Rb.T @ Jf[3:]]) @ cols)
    return np.array(R), np.array(p), np.array(J)


@pytest.mark.parametrize("name", ["kinova", "tiago", "pr2_right_finger"])  # continuous, prismatic, mimic
def test_kernel_fk_and_jacobian_equal_pinocchios(name):
    r = robot(name)
    q = r.sample(16, generator=3).numpy()
    R, p, J = compiled.chain_states(r, q)
    R0, p0, J0 = _independent_frames(r, q)
    assert np.abs(R - R0).max() < 1e-10
    assert np.abs(p - p0).max() < 1e-10
    assert np.abs(J - J0).max() < 1e-10


@pytest.mark.parametrize("name", ["kinova", "xarm7", "so100"])  # 6, 7 and 5 joints: both normal forms
@pytest.mark.parametrize("rot_weight", [1.0, 0.0])
def test_one_step_equals_the_batched_lms_step(name, rot_weight):
    r = robot(name)
    N, max_step = 40, 0.3
    T = r.fk(r.sample(N, generator=1))
    q = r.sample(N, generator=2)
    j1, j2 = 1, 2
    q[::3, j1] = r.lower[j1]  # joints on a limit: the held rule
    q[1::3, j2] = r.upper[j2]
    task = frame_task(T, rot_weight=rot_weight, pos_weight=2.0 if rot_weight else 1.0)
    lam = torch.rand(N, dtype=torch.float64, generator=torch.Generator().manual_seed(4)) * 0.1
    e, J, _, _ = evaluate_frame_task(r, task, q)
    damping = lam * (e * e).sum(-1) + 1e-10  # the batched LM's damping in float64
    dq = held_step(J, e, damping, q, r.lower, r.upper)
    dq = dq * (max_step / dq.abs().amax(-1, keepdim=True).clamp_min(max_step))
    mine = compiled.lm_steps(r, task, q.numpy(), lam.numpy(), max_step)
    assert np.abs(mine - dq.numpy()).max() < 1e-9
    # the held rule did act: some rows differ from the plain damped step
    plain = damped_step(J, e, damping)
    plain = plain * (max_step / plain.abs().amax(-1, keepdim=True).clamp_min(max_step))
    assert np.abs(mine - plain.numpy()).max(-1).max() > 1e-6


def _counting(monkeypatch):
    """The seeds' shapes of every compiled chain solve (the engine's, and the one-target lane's, whose
    kernel makes its library seeds: ``batchik.solver.one_target``)."""
    calls = []

    def counted(run, shape):
        def wrapped(*args, **kwargs):
            calls.append(shape(args[2]))
            return run(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(importlib.import_module("batchik.solver.engines"), "compiled_lm",
                        counted(compiled.compiled_lm, lambda seeds: seeds.shape))
    monkeypatch.setattr(importlib.import_module("batchik.solver.one_target"), "library_chain_lm",
                        counted(compiled.library_chain_lm, lambda d: (d[0].shape[0], d[4] + d[7], d[3].shape[1])))
    return calls


@pytest.mark.parametrize("name", ["kinova", "tiago"])
def test_engine_solves_200_targets_judged_by_pinocchio(name, monkeypatch):
    r = robot(name)
    calls = _counting(monkeypatch)
    T = r.fk(r.sample(200, generator=1234))
    res = batchik.solve(r, T, generator=5, engine="compiled")
    assert calls  # the compiled engine ran
    assert res.success.double().mean() >= 0.995
    # success is Pinocchio's verdict on the returned q
    v = r.oracle.judge(res.q.numpy(), r.oracle.task(T.numpy()), 1e-5, 1e-4)
    assert np.array_equal(v.success, res.success.numpy())


def test_position_only_and_float32_robot():
    r = robot("xarm7", torch.float32)
    T = r.fk(r.sample(30, generator=8))
    res = batchik.solve(r, T, generator=1, engine="compiled", rot_weight=0.0)
    assert res.q.dtype == torch.float32
    assert bool(res.success.all())
    assert res.rot_err.max() > 1e-3  # the rotation was free (7 joints, position only)


def test_the_same_generator_gives_the_same_answer_whatever_the_threads():
    r = robot("kinova")
    T = r.fk(r.sample(64, generator=77))
    a = batchik.solve(r, T, generator=9, engine="compiled", threads=1)
    b = batchik.solve(r, T, generator=9, engine="compiled", threads=2)
    c = batchik.solve(r, T, generator=10, engine="compiled", threads=1)
    assert torch.equal(a.q, b.q) and torch.equal(a.all_q, b.all_q)
    assert torch.equal(a.iterations, b.iterations)
    assert not torch.equal(a.all_q, c.all_q)


@pytest.mark.parametrize("name, j", [("xarm7", 1), ("kinova", 1)])
def test_a_target_beyond_a_limit_keeps_the_joint_on_it(name, j):
    r = robot(name)
    q = torch.where(torch.isfinite(r.neutral()), r.neutral(), torch.zeros(r.dof, dtype=torch.float64)) + 0.1
    q[j] = r.upper[j]
    beyond = q.clone()
    beyond[j] = r.upper[j] + 0.2
    T = r.fk(beyond[None])
    kw = dict(initial_q=q[None], seeds_per_target=1, restarts=False, generator=0)
    mine = batchik.solve(r, T, engine="compiled", **kw)
    ref = batchik.solve(r, T, engine="pinocchio", **kw)  # the same iteration on Pinocchio's kinematics
    assert not bool(mine.success[0])
    assert float(mine.q[0, j]) == float(r.upper[j])
    assert torch.allclose(mine.q, ref.q, atol=1e-8)
    assert abs(float(mine.pos_err[0] - ref.pos_err[0])) < 1e-9


def test_other_target_kinds_take_the_engine_they_took_before(monkeypatch):
    r = robot("kinova")
    calls = _counting(monkeypatch)
    T = r.fk(r.sample(5, generator=2))
    res = batchik.solve(r, T, generator=1, engine="compiled", free_axis="z")
    assert not calls
    assert bool(res.success.all())


def test_differentiable_solve_on_the_compiled_engine(one_thread):
    r = robot("kinova")
    T = r.fk(r.sample(3, generator=21)).requires_grad_(True)
    res = batchik.solve(r, T, generator=2, engine="compiled", differentiable=True)
    assert bool(res.success.all())
    res.q.sum().backward()
    assert torch.isfinite(T.grad).all() and T.grad.abs().sum() > 0


def test_auto_takes_the_compiled_engine_at_any_size(monkeypatch):
    calls = _counting(monkeypatch)
    r = robot("kinova")
    T = r.fk(r.sample(300, generator=1))
    assert bool(batchik.solve(r, T[:1], generator=0).success.all()) and len(calls) == 1  # one target
    assert bool(batchik.solve(r, T[:100], generator=0).success.all()) and len(calls) == 2  # a few
    assert batchik.solve(r, T, generator=0).success.double().mean() >= 0.995 and len(calls) == 3
    batchik.solve(r, T[:10], generator=0, free_axis="z")  # a kind it does not take: the per-target LM
    assert len(calls) == 3
    p = robot("panda")  # a closed form: its branches, on the compiled engine too
    batchik.solve(p, p.fk(p.sample(300, generator=1)), generator=0)
    assert len(calls) == 4


# ----- trees: several frames, a floating base ------------------------------------------------------

from batchik.kinematics import base_pose7, frame_states  # noqa: E402
from batchik.solver.seeding import align_base  # noqa: E402
from batchik.tasks import frames_task  # noqa: E402

from . import wholebody_reference as ref  # noqa: E402


def _locked_baxter() -> batchik.Robot:
    """Baxter with two joints of each arm locked: 10 variables for 12 rows (the normal system's column
    form) and the chain's joints folded through ``chain_map``."""
    r = robot("baxter")
    names = [n for n in r.joint_names if n.endswith(("_s0", "_w2"))]
    return r.lock({n: 0.0 for n in names})  # (0: where the reference holds a joint it is not given)


def _tree_point(name: str, N: int, seed: int):
    """The solver robot of ``name`` (float64) and variables ``x (N, n)`` there: joints inside the
    limits, a floating base's coordinates up to ~2.5 rad."""
    r = _locked_baxter() if name == "baxter-locked" else robot(name).solver_robot
    gen = torch.Generator().manual_seed(seed)
    x = r.sample(N, generator=gen)
    if r.base_coordinates:
        x[:, :6] = torch.randn(N, 6, generator=gen, dtype=torch.float64)
    return r, x


def _reference(r, x: torch.Tensor, what):
    """``ref.frame_poses`` / ``ref.frame_jacobians`` (Pinocchio from the URDF text) at the variables ``x``."""
    nb = 6 if r.base_coordinates else 0
    base = base_pose7(x[:, :6]).numpy() if nb else None
    return what(str(r.urdf_path), r.floating, r.frames, r.joint_names[nb:], x[:, nb:].numpy(), base)


@pytest.mark.parametrize("name", ["talos", "baxter", "baxter-locked"])
def test_tree_kernel_fk_and_jacobians_equal_pinocchios_and_finite_differences(name):
    r, x = _tree_point(name, 6, seed=3)
    R, p, J = compiled.tree_states(r, x.numpy())
    T0 = _reference(r, x, ref.frame_poses)
    assert np.abs(R - T0[..., :3, :3]).max() < 1e-12 and np.abs(p - T0[..., :3, 3]).max() < 1e-12
    nb = 6 if r.base_coordinates else 0
    assert np.abs(J[..., nb:] - _reference(r, x, ref.frame_jacobians)).max() < 1e-12  # the joints' columns
    _, _, Jt = frame_states(r, x)  # the torch path the batched LM iterates on: every column
    assert np.abs(J - Jt.numpy()).max() < 1e-12
    if nb:  # the base's columns against central differences of the reference's placements
        eps = 1e-6
        for k in range(6):
            dx = torch.zeros_like(x)
            dx[:, k] = eps
            T1, T2 = _reference(r, x + dx, ref.frame_poses), _reference(r, x - dx, ref.frame_poses)
            v = (T1[..., :3, 3] - T2[..., :3, 3]) / (2 * eps)
            W = (T1[..., :3, :3] - T2[..., :3, :3]) / (2 * eps) @ np.swapaxes(T0[..., :3, :3], -1, -2)
            omega = np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], axis=-1)
            assert np.abs(J[..., :3, k] - v).max() < 1e-7
            assert np.abs(J[..., 3:, k] - omega).max() < 1e-7


@pytest.mark.parametrize("name", ["talos", "baxter"])
def test_tree_residuals_equal_the_frames_tasks(name):
    r, xt = _tree_point(name, 12, seed=4)
    Rt, pt, _ = frame_states(r, xt, jacobian=False)
    T = torch.zeros(12, r.n_frames, 4, 4, dtype=torch.float64)
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = Rt, pt, 1.0
    x = xt + 0.3 * torch.randn(xt.shape, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    mask = torch.rand(12, r.n_frames, generator=torch.Generator().manual_seed(6)) > 0.3
    mask[:, 0] = True
    options = {r.frames[1]: {"rot_weight": 0.0, "pos_weight": 2.0}, r.frames[0]: {"pos_tol": 1e-4, "rot_weight": 0.5}}
    task = frames_task(T, r.frames, mask=mask, frame_options=options, pos_tol=1e-5, rot_tol=1e-4)
    e, Je, pe, re = compiled.tree_residuals(r, task, x.numpy())
    ev = task.evaluate(*frame_states(r, x))
    assert np.abs(e - ev.residual.numpy()).max() < 1e-12
    assert np.abs(Je - ev.jacobian.numpy()).max() < 1e-12
    assert np.abs(pe - ev.pos_err.numpy()).max() < 1e-14 and np.abs(re - ev.rot_err.numpy()).max() < 1e-14


def test_the_kernels_restart_placement_is_align_base():
    r, x = _tree_point("talos", 6, seed=8)
    _, xt = _tree_point("talos", 6, seed=9)
    Rt, pt, _ = frame_states(r, xt, jacobian=False)
    T = torch.zeros(6, r.n_frames, 4, 4, dtype=torch.float64)
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = Rt, pt, 1.0
    mask = torch.ones(6, r.n_frames, dtype=torch.bool)
    mask[::2, 3] = False
    task = frames_task(T, r.frames, mask=mask, frame_options={r.frames[2]: {"rot_weight": 0.0}}, pos_tol=1e-5,
                       rot_tol=1e-4)
    want = align_base(r, x, task).numpy()
    tree = compiled._tree(r)
    kinds, Rt64, pt64, mask64 = compiled._frames_arrays(task)
    got = x.numpy().copy()
    for b in range(6):
        compiled._align_base(tree.arrays, tree.identity, kinds, Rt64[b], pt64[b], mask64[b], got[b],
                             compiled._tree_state(tree.arrays, 24))
    assert np.abs(got - want).max() < 1e-9


def _tree_solve_checked(name, monkeypatch, dtype=torch.float32, **kw):
    r = robot(name, dtype)
    calls = _counting(monkeypatch)
    q, base, T = ref.reachable_targets(str(r.urdf_path), r.floating, r.frames, r.joint_names, 32, seed=21)
    res = batchik.solve(r, torch.as_tensor(T), generator=3, engine="compiled", **kw)
    assert calls and calls[0][-1] == r.solver_robot.dof  # the tree kernel ran, on the solver's variables
    assert bool(res.success.all())
    ok, _, _ = ref.reference_success(str(r.urdf_path), r.floating, r.frames, r.joint_names, res.q.double().numpy(),
                                     res.base_pose.double().numpy() if r.floating else None, T, 1e-5,
                                     None if kw.get("rot_weight") == 0.0 else 1e-4)
    assert ok.all()  # every answer within 1e-5 m / 1e-4 rad and the limits by the independent model
    return res


def test_tree_kernel_solves_talos_floating_four_frames(monkeypatch):
    _tree_solve_checked("talos", monkeypatch)


def test_tree_kernel_solves_baxters_two_arms_in_one_problem(monkeypatch):
    _tree_solve_checked("baxter", monkeypatch, rot_weight=0.0)  # position only: one tree problem
    # full pose, not split by arm (judge_all_seeds keeps them together): a seed must fit both arms at once
    _tree_solve_checked("baxter", monkeypatch, torch.float64, judge_all_seeds=True)


def test_tree_kernel_gives_the_same_answer_whatever_the_threads():
    r = robot("talos", torch.float32)
    _, _, T = ref.reachable_targets(str(r.urdf_path), r.floating, r.frames, r.joint_names, 16, seed=5)
    a = batchik.solve(r, torch.as_tensor(T), generator=9, engine="compiled", threads=1)
    b = batchik.solve(r, torch.as_tensor(T), generator=9, engine="compiled", threads=2)
    assert torch.equal(a.all_q, b.all_q) and torch.equal(a.iterations, b.iterations)


def test_a_tree_with_an_unsupported_kind_takes_the_batched_engine(monkeypatch):
    r = robot("talos", torch.float32)
    calls = _counting(monkeypatch)
    _, _, T = ref.reachable_targets(str(r.urdf_path), r.floating, r.frames, r.joint_names, 4, seed=6)
    res = batchik.solve(r, torch.as_tensor(T), generator=1, engine="compiled", free_axis="z")
    assert not calls
    assert bool(res.success.all())


def test_auto_takes_the_tree_kernel_past_its_size(monkeypatch):
    from batchik.solver.engines import COMPILED_TREE_MIN_TARGETS

    r = robot("talos", torch.float32)
    calls = _counting(monkeypatch)
    _, _, T = ref.reachable_targets(str(r.urdf_path), r.floating, r.frames, r.joint_names,
                                    COMPILED_TREE_MIN_TARGETS, seed=7)
    T = torch.as_tensor(T)
    batchik.solve(r, T[:-1], generator=0)
    assert not calls  # up to the size: the batched LM
    assert batchik.solve(r, T, generator=0).success.double().mean() >= 0.99 and len(calls) == 1


@pytest.mark.parametrize("name, rot_weight", [("talos", 1.0), ("baxter", 1.0), ("baxter", 0.0),
                                              ("baxter-locked", 1.0)])
def test_tree_kernels_step_equals_the_batched_lms_step(name, rot_weight):
    r, xt = _tree_point(name, 24, seed=10)
    Rt, pt, _ = frame_states(r, xt, jacobian=False)
    T = torch.zeros(24, r.n_frames, 4, 4, dtype=torch.float64)
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = Rt, pt, 1.0
    _, x = _tree_point(name, 24, seed=11)
    nb = 6 if r.base_coordinates else 0
    j1, j2 = nb + 1, nb + 3
    x[::3, j1] = r.lower[j1]  # joints on a limit: the held rule
    x[1::3, j2] = r.upper[j2]
    mask = torch.ones(24, r.n_frames, dtype=torch.bool)
    mask[2::4, -1] = False
    task = frames_task(T, r.frames, mask=mask, pos_tol=1e-5, rot_tol=1e-4, rot_weight=rot_weight,
                       pos_weight=2.0 if rot_weight else 1.0)
    lam = torch.rand(24, dtype=torch.float64, generator=torch.Generator().manual_seed(4)) * 0.1
    ev = task.evaluate(*frame_states(r, x))
    e, J = ev.residual, ev.jacobian
    damping = lam * (e * e).sum(-1) + 1e-10
    dq = held_step(J, e, damping, x, r.lower, r.upper)
    dq = dq * (0.3 / dq.abs().amax(-1, keepdim=True).clamp_min(0.3))
    mine = compiled.tree_steps(r, task, x.numpy(), lam.numpy(), 0.3)
    assert np.abs(mine - dq.numpy()).max() < 1e-9
    plain = damped_step(J, e, damping)
    plain = plain * (0.3 / plain.abs().amax(-1, keepdim=True).clamp_min(0.3))
    assert np.abs(mine - plain.numpy()).max(-1).max() > 1e-6  # the held rule did act


@pytest.mark.parametrize("n", [6, 7, 8])
def test_the_pose_solve_equals_numpys_on_random_damped_systems(n):
    # The 6-row damped solve of the serial kernel against numpy.linalg.solve of the same normal
    # system (held joints' columns zeroed): well and badly conditioned, light and heavy damping.
    rng = np.random.default_rng(n)
    for trial in range(40):
        Je = rng.standard_normal((6, n))
        if trial % 4 == 1:  # nearly rank-deficient: two rows almost alike
            Je[5] = Je[4] + 1e-7 * rng.standard_normal(n)
        e = rng.standard_normal(6)
        d = [1e-10, 1e-4, 1.0][trial % 3]
        free = rng.random(n) > (0.0 if trial % 2 else 0.3)
        Jf = Je * free
        M = Jf @ Jf.T + d * np.eye(6)
        want = -Jf.T @ np.linalg.solve(M, e)
        dq, A, x, W = np.empty(n), np.empty((n, n)), np.empty(n), np.empty((6, n))
        compiled._pose_solve(Je, e, d, free, dq, A, x, W)
        # (forward error of a backward-stable solve: the conditioning times the rounding)
        assert np.abs(dq - want).max() <= 1e-14 * np.linalg.cond(M) * max(1.0, np.abs(want).max())
        assert np.all(dq[~free] == 0.0)
        # the same sums in the same order as the general row form
        dq0 = np.empty(n)
        step.damped_solve_jit(Je, e, 6, d, free, dq0, np.empty((n, n)), np.empty(n))
        assert np.array_equal(dq, dq0)


def test_the_compiled_answers_are_judged_not_polished(monkeypatch):
    # The kernel's answers are float64 and polished already: finish judges them (Pinocchio's verdict
    # on exactly the returned q) without the oracle's polish.
    r = robot("kinova")

    def no_polish(*args, **kwargs):
        raise AssertionError("the compiled engine's answers were polished again")

    monkeypatch.setattr(type(r.oracle), "refine", no_polish)
    T = r.fk(r.sample(32, generator=21))
    res = batchik.solve(r, T, generator=3, engine="compiled")
    v = r.oracle.judge(res.q.double().numpy(), r.oracle.task(T.double().numpy()), 1e-5, 1e-4)
    assert np.array_equal(v.success, res.success.numpy()) and v.success.mean() >= 0.99


@pytest.mark.parametrize("name", ["kinova", "tiago", "xarm7", "pr2_right_finger"])  # continuous, prismatic, mimic
def test_the_judges_conversion_of_all_rows_equals_one_row_at_a_time(name):
    # The judge converts every answer to Pinocchio's configuration at once: the same values as the
    # per-row conversion, so its verdict is Pinocchio's on exactly the returned q.
    r = robot(name)
    pm = r.oracle.pinocchio
    q = r.sample(50, generator=6).numpy()
    assert np.array_equal(pm.to_pinocchio_rows(q), np.stack([pm.to_pinocchio(x) for x in q]))


def _kernel_output(r, T, generator):
    from batchik.solver.config import SolveConfig
    from batchik.solver.problem import frame_problem
    from batchik.solver.seeding import make_seeds, solver_generator

    cfg = SolveConfig()
    problem = frame_problem(r, T, cfg, None, False, None, None, None, False, None, 0.0, None, False, stacklevel=2)
    gen = solver_generator(generator, r.device)
    seeds = make_seeds(r, problem.poses64, cfg.seeds_per_target, None, cfg.seeding, gen, cfg.library_size,
                       fixed_library=True, dtype=torch.float64).numpy()
    return problem, cfg, compiled.compiled_lm(r, problem.host_task, seeds, cfg, gen)


def _as_tensors(lm):
    """``lm`` with every field a tensor (as a torch engine gives it), read through its own attributes."""
    from dataclasses import fields, replace

    return replace(lm, **{f.name: getattr(lm, f.name).clone() for f in fields(lm)
                          if isinstance(getattr(lm, f.name), torch.Tensor)}, device=None)


@pytest.mark.parametrize("name,dtype", [("kinova", torch.float32), ("xarm7", torch.float64)])
def test_finish_on_the_kernels_host_arrays_is_finish_on_its_tensors(name, dtype):
    """The compiled kernel's output keeps its numpy arrays (``LMOutput.from_host``): ``finish`` reads
    them without making tensors, and gives what it gives on the same values as tensors."""
    from batchik.solver.finish import finish

    r = batchik.load_robot(name, dtype=dtype)
    T = robot(name).fk(robot(name).sample(5, generator=11))
    problem, cfg, lm = _kernel_output(r, T, 3)
    assert all(type(lm.__dict__[k]) is np.ndarray for k in ("q", "pos_err", "rot_err", "converged"))
    on_host = finish(r, problem.task64, lm, cfg, 0.0, 0.0)
    assert type(lm.__dict__["q"]) is np.ndarray  # (finish made no tensor of the seeds' q)
    full = finish(r, problem.task64, _as_tensors(lm), cfg, 0.0, 0.0)
    assert bool(on_host.success.all())
    for field in ("q", "success", "pos_err", "rot_err", "within_limits", "seed_index", "iterations", "all_q",
                  "all_converged", "near_singular"):
        assert torch.equal(getattr(on_host, field), getattr(full, field)), field
    assert on_host.q.dtype == dtype
    # and it is Pinocchio's verdict on the q returned
    v = r.oracle.judge(on_host.q.double().numpy(), problem.task64, cfg.pos_tol, cfg.rot_tol)
    assert np.array_equal(v.success, on_host.success.numpy()) and np.array_equal(v.pos_err, on_host.pos_err.numpy())


def test_a_host_output_field_is_its_array_as_a_tensor_on_the_device_once_read():
    from batchik.solver.lm import LMOutput

    q, e = np.arange(12.0).reshape(1, 2, 6), np.array([[1e-3, 2e-3]])
    lm = LMOutput.from_host(torch.device("cpu"), q=q, pos_err=e, rot_err=e, converged=np.array([[False, True]]),
                            iterations=np.array([3]))
    assert lm.on_host("q") is q and type(lm.__dict__["q"]) is np.ndarray
    t = lm.q
    assert isinstance(t, torch.Tensor) and lm.q is t and np.shares_memory(t.numpy(), q)
    assert lm.on_host("q") is not q and np.array_equal(lm.on_host("q"), q)  # (the tensor's own values now)
    assert lm.from_seed.tolist() == [[True, True]] and lm.depth.tolist() == [[0.0, 0.0]] and lm.polished


@pytest.mark.parametrize("seeding", ["uniform", "sobol"])
def test_restarts_are_drawn_as_the_seeding_asks(monkeypatch, seeding):
    """An unreachable target restarts until its budget is spent: with uniform seeding from its own
    stream in the kernel (no draw through the solver's helper; the same generator, the same draws),
    with Sobol seeding from the helper's Sobol points, ``S`` a target up front; inside the limits."""
    from batchik.solver import lm as lm_module
    from batchik.solver.config import SolveConfig

    calls = []
    draw = lm_module.random_seeds

    def spy(robot_, n, how="uniform", generator=None, host=False):
        calls.append((n, how))
        return draw(robot_, n, how, generator, host=host)

    monkeypatch.setattr(lm_module, "random_seeds", spy)
    r = robot("kinova")
    T = r.fk(r.sample(3, generator=2))
    T[:, :3, 3] += 5.0  # 5 m out of reach
    cfg = SolveConfig(seeds_per_target=2, seeding=seeding)
    task = frame_task(T.double())
    seeds = r.sample(6, generator=3).reshape(3, 2, r.dof).numpy()

    def run(generator):
        return compiled.compiled_lm(r, task, seeds, cfg, torch.Generator().manual_seed(generator))

    out = run(4)
    assert calls == ([] if seeding == "uniform" else [(3 * 2, "sobol")])
    assert not bool(out.from_seed.all())  # restart draws won slots
    assert int(out.iterations.min()) >= cfg.max_iters  # the budget spent in restarts
    lo, hi = r.limits64
    q = out.on_host("q")
    assert ((q >= lo) & (q <= hi)).all()
    again, other = run(4), run(5)
    assert np.array_equal(again.on_host("q"), q) and not np.array_equal(other.on_host("q"), q)


def test_a_target_whose_best_seed_fails_gets_its_next_seeds():
    r = robot("kinova")
    T = r.fk(r.sample(2, generator=12))
    T[1, 0, 3] += 5.0  # out of reach: its best seed fails in float64
    res = batchik.solve(r, T, generator=4)  # finish judges every target, the next seeds of the failing one too
    assert res.success.tolist() == [True, False]
