"""velocity.track on the composition matrix's combinations that used to stop short (benchmarks/
composition.py's problems: targets of clear configurations, starts 0.03 rad away), each answer judged
by the matrix's independent Pinocchio float64 + coal judge (tests/wholebody_reference.py,
tests/collision_reference.py), and the collision QP at the small velocities of the final steps."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import nnls

import batchik
from batchik.velocity import _project

from .conftest import robot

ROOT = Path(__file__).resolve().parent.parent
_NAME = "batchik_composition"
if _NAME in sys.modules:  # tests/test_composition.py's, with the session's robots
    C = sys.modules[_NAME]
else:
    _spec = importlib.util.spec_from_file_location(_NAME, ROOT / "benchmarks" / "composition.py")
    C = importlib.util.module_from_spec(_spec)
    sys.modules[_NAME] = C
    _spec.loader.exec_module(C)


def _robot(robot_kind: str, dtype: str):
    name, locked = C.ROBOTS[robot_kind]
    return C.load(robot_kind, dtype) if locked else robot(name, getattr(torch, dtype))


def _track(robot_kind: str, kind: str, collision: str, dtype: str, rows: list[int]):
    """track on ``rows`` of the matrix's 8-target problem, as run_track starts them; returns
    (claimed, verified by the judge) per row."""
    r = _robot(robot_kind, dtype)
    J = C.Judge(_robot(robot_kind, "float64")) if robot_kind not in C._JUDGES else C._JUDGES[robot_kind]
    C._JUDGES[robot_kind] = J
    p = C.make_problem(robot_kind, kind, collision, 8)
    g = np.random.default_rng(7)  # run_track's starts, of all 8 rows
    lo, hi = np.array(r.lower64), np.array(r.upper64)
    q0 = np.clip(p.q + g.uniform(-0.03, 0.03, p.q.shape), lo, hi)[rows]
    kw = {}
    if p.base_pose is not None:
        b0 = p.base_pose.copy()
        b0[:, :3] += g.uniform(-0.01, 0.01, (len(b0), 3))
        kw["base_pose"] = torch.as_tensor(b0[rows], dtype=r.dtype)
    p.q, p.targets = p.q[rows], p.targets[rows]
    p.base_pose = None if p.base_pose is None else p.base_pose[rows]
    p.worlds = None if p.worlds is None else [p.worlds[i] for i in rows]
    targets = torch.as_tensor(p.targets, dtype=r.dtype)
    res = batchik.velocity.track(r, torch.as_tensor(q0, dtype=r.dtype), C.tasks_of(p, targets, r), max_steps=100,
                                 **kw)
    ok = res.converged.numpy().astype(bool)
    if res.collision_free is not None:
        ok &= res.collision_free.numpy().astype(bool)
    base = None if res.base_pose is None else res.base_pose.double().numpy()
    verified = [J.ok(p.kinds, r.joint_names, res.q.double().numpy()[i], None if base is None else base[i],
                     targets.double().numpy()[i], None if p.worlds is None else p.worlds[i], p.self_collision)
                for i in range(len(rows))]
    return ok, np.array(verified)


def test_qp_projects_small_velocities_in_float32():
    # a robot 1e-5 from its target asks for ~1e-6 rad/s: the projection must scale with it, not
    # round it to v = 0 (which stalled Talos's float32 runs just above the tolerances)
    g = torch.Generator().manual_seed(1)
    N, m, n = 16, 8, 7
    J = torch.randn(N, 6, n, generator=g, dtype=torch.float64)
    H = J.transpose(1, 2) @ J + 0.1 * torch.eye(n, dtype=torch.float64)  # (well conditioned for float32)
    G = torch.randn(N, m, n, generator=g, dtype=torch.float64)
    h = 1e-6 * torch.rand(N, m, generator=g, dtype=torch.float64)
    v0 = 3e-6 * torch.randn(N, n, generator=g, dtype=torch.float64)
    v = _project(v0.float(), H.float(), G.float(), h.float(), torch.full((N, m), 1e-5)).double()
    slack = h - (G @ v[..., None])[..., 0]
    assert float(slack.min()) > -1e-2 * 1e-6  # float32 round-off, relative to h's and v0's scale
    moved = 0
    for b in range(N):
        active = (slack[b].abs() < 1e-2 * 1e-6).numpy()
        grad = (H[b] @ (v[b] - v0[b])).numpy()  # KKT: grad + G_A^T mu = 0, mu >= 0
        _, residual = nnls(G[b].numpy()[active].T, -grad) if active.any() else (None, np.linalg.norm(grad))
        assert residual < 1e-2 * np.linalg.norm(H[b].numpy() @ v0[b].numpy()), (b, residual)
        moved += float(v[b].norm()) > 0.1 * float(v0[b].norm())
    assert moved >= N // 2


def test_talos_self_collision_float32_reaches_the_tolerances():
    ok, verified = _track("talos", "pose", "self", "float32", [0, 1])
    assert ok.all() and verified.all()


def test_tiago_overlapping_spheres_do_not_stall_the_run():
    # Tiago's spheres overlap at clear configurations: holding each overlapping pair where it starts
    # stopped these robots 5 mm to 1 cm short
    ok, verified = _track("tiago_locked", "pose", "self", "float64", [0, 1, 4])
    assert ok.all() and verified.all()


def test_tiago_near_singular_target_converges():
    # the wrist's smallest singular value ~2e-3: a fixed damping of 1e-4 left 1.6e-5 m after 100 steps
    ok, verified = _track("tiago_locked", "pose", "none", "float64", [6])
    assert ok.all() and verified.all()


def test_baxter_world_spheres_deeper_than_the_start_do_not_stall_the_run():
    # the forearm's spheres reach 6.4 mm into the obstacle at this clear start and 8.4 mm at its
    # clear target: holding the world's pairs at their start depth stopped it 1.9 mm short
    ok, verified = _track("baxter", "pose", "world", "float64", [4])
    assert ok.all() and verified.all()
