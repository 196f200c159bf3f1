"""A serial chain's collisions on the compiled engine (Panda in benchmarks/scenes/panda_cell.json: a
table, a shelf, two spheres, a capsule): the engine the rule picks, the tree collision kernel on a
chain against the torch task, the rounds of the collision pass, and the solve's claims against the
independent judges (Pinocchio's FK in float64, tests/collision_reference.py's coal model)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik.collision import World
from batchik.kinematics import segment_frames
from batchik.solver import compiled
from batchik.solver.config import SolveConfig
from batchik.solver.engines import BATCHED, COMPILED, select_engine
from batchik.solver.finish import mesh_check
from batchik.solver.problem import frame_problem

from .collision_reference import reference_model, srdf_path
from .conftest import robot

SCENE = json.loads((Path(__file__).resolve().parents[1] / "benchmarks/scenes/panda_cell.json").read_text())


@pytest.fixture(scope="module")
def panda():
    return robot("panda", torch.float32)


@pytest.fixture(scope="module")
def ref(panda):
    return reference_model(panda, srdf_path("panda"), SCENE)


def _targets(panda, ref, n: int, seed: int):
    """``(q (n, dof), T (n, 4, 4))``: clear configurations on the meshes (every target has a clear
    answer) and their float64 FK."""
    q = panda.sample(4 * n, generator=seed).double().numpy()
    q = q[~ref.collides(q)][:n]
    return q, robot("panda").fk(torch.as_tensor(q)).numpy()


def _problem(panda, T):
    return frame_problem(panda, torch.as_tensor(T), SolveConfig(), None, False, None, None, None, True,
                         World.from_dict(SCENE), 0.0, str(srdf_path("panda")), False, stacklevel=2)


def _pin_errors(panda, q: np.ndarray, T: np.ndarray):
    """Pinocchio's own float64 FK of the end frame: ``pos_err``, ``rot_err`` of each answer."""
    model = pin.buildModelFromXML(panda.urdf_xml)
    data = model.createData()
    fid = model.getFrameId(panda.ee)
    oMbase = panda.oracle.oMbase
    idx = [model.joints[model.getJointId(n)].idx_q for n in panda.joint_names]
    pe, re = np.empty(len(q)), np.empty(len(q))
    for k in range(len(q)):
        x = pin.neutral(model)
        x[idx] = q[k]
        pin.framesForwardKinematics(model, data, x)
        M = oMbase.inverse() * data.oMf[fid]
        pe[k] = np.linalg.norm(M.translation - T[k, :3, 3])
        re[k] = np.linalg.norm(pin.log3(T[k, :3, :3].T @ M.rotation))
    return pe, re


def test_a_chains_collisions_take_the_compiled_engine(panda):
    T = np.tile(np.eye(4), (3, 1, 1))
    problem = _problem(panda, T)
    assert select_engine(problem, SolveConfig()) is COMPILED  # (the batched LM before: eager torch)
    assert select_engine(problem, SolveConfig(engine="compiled")) is COMPILED
    assert select_engine(problem, SolveConfig(engine="batched")) is BATCHED
    assert select_engine(problem, SolveConfig(engine="pinocchio")) is BATCHED  # (no per-target collision engine)
    assert select_engine(problem, SolveConfig(costs=(batchik.LimitMarginCost(1e-2),))) is BATCHED


def test_the_tree_collision_rows_on_a_chain_are_the_torch_tasks(panda, ref):
    q, T = _targets(panda, ref, 8, seed=3)
    x = np.concatenate([q, panda.sample(72, generator=4).double().numpy()])  # clear and colliding ones
    r64 = robot("panda")
    task = _problem(r64, np.tile(T[:1], (len(x), 1, 1))).collision
    e, J, cost, depth = compiled.tree_collision_rows(r64, task, x)
    ev = task.evaluate(r64, segment_frames(r64, torch.as_tensor(x)))
    assert 0.1 < (depth > 0).mean() < 0.95
    np.testing.assert_allclose(depth, ev.depth.numpy(), atol=1e-12)
    np.testing.assert_allclose(cost, ev.cost.numpy(), atol=1e-12)
    # the same rows (the kernel keeps them in no order): compare each problem's sorted hinges
    np.testing.assert_allclose(np.sort(e, 1), np.sort(ev.residual.numpy(), 1), atol=1e-12)


def test_a_chains_collision_pass_solves_again_until_the_meshes_clear_an_answer(panda, ref):
    q, T = _targets(panda, ref, 400, seed=9)
    first = batchik.solve(panda, T, generator=0, engine="compiled")  # the frame task alone
    hit = np.nonzero(ref.collides(first.q.double().numpy()))[0][:10]
    assert len(hit) >= 5
    problem = _problem(panda, T[hit])
    cfg = SolveConfig(max_iters=60)
    seeds = panda.sample(len(hit) * cfg.seeds_per_target, generator=11).double().numpy()
    seeds = seeds.reshape(len(hit), cfg.seeds_per_target, -1)
    verify = mesh_check(panda, problem.collision)
    lm = compiled.chain_collision_lm(panda, problem.host_task, problem.collision, seeds, cfg,
                                     torch.Generator().manual_seed(2), verify)
    assert lm.q.shape == seeds.shape and lm.polished
    for k in range(len(hit)):  # a converged slot with depth 0 that coal finds clear, for every target
        slots = torch.nonzero(lm.converged[k] & (lm.depth[k] == 0))[:, 0].numpy()
        assert len(slots), k
        assert not ref.collides(lm.q[k, slots].double().numpy()).all(), k
    one = compiled.chain_collision_lm(panda, problem.host_task, problem.collision, seeds, cfg,
                                      torch.Generator().manual_seed(2))  # no verify: the stacked rows alone
    assert one.q.shape == seeds.shape


def test_panda_in_a_cell_on_the_compiled_engine_claims_only_clear_answers(panda, ref):
    q, T = _targets(panda, ref, 60, seed=13)
    res = batchik.solve(panda, T, generator=0, self_collision=True, world=SCENE, srdf=str(srdf_path("panda")))
    ok = res.success.numpy()
    assert ok.all(), np.nonzero(~ok)[0]
    answers = res.q.double().numpy()
    collides = ref.collides(answers)
    assert not (ok & collides).any()
    assert np.array_equal(res.collision_free.numpy(), ~collides)
    pe, re = _pin_errors(panda, answers, T)
    assert (pe[ok] <= 1e-5).all() and (re[ok] <= 1e-4).all()
    assert res.within_limits.all()


def test_targets_out_of_reach_take_no_stacked_round(panda, monkeypatch):
    T = np.tile(np.eye(4), (4, 1, 1))
    T[:, 0, 3] = 3.0  # 3 m in front of a 0.85 m arm
    calls = []
    stacked = compiled.tree_collision_lm
    monkeypatch.setattr(compiled, "tree_collision_lm", lambda *a, **k: calls.append(len(a[2].rows)) or stacked(*a, **k))
    res = batchik.solve(panda, T, generator=0, self_collision=True, world=SCENE, srdf=str(srdf_path("panda")))
    assert not res.success.any()
    assert calls == []  # (the pass's later rounds, ~100x a frame round's cost a seed, are for answers that collide)
