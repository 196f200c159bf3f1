"""The centre of mass as a task (batchik.tasks.com, problem.CenterOfMass), judged by pinocchio.centerOfMass."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pinocchio as pin
import pytest
import torch
from scipy.spatial import ConvexHull

import batchik
from batchik import cli
from batchik.errors import FrameNotFoundError, InputError
from batchik.kinematics import frame_states
from batchik.problem import CenterOfMass, Pose, Position, load_problem
from batchik.tasks import FramesTask, frame_task
from batchik.tasks.com import CenterOfMassTask, com_and_jacobian, mass_model, sole_corners

from . import wholebody_reference as ref
from .conftest import robot

SOLES = ["left_sole_link", "right_sole_link"]
FOOT = np.array([[0.1, 0.05, 0], [-0.1, 0.05, 0], [-0.1, -0.05, 0], [0.1, -0.05, 0]])  # the default sole, 0.2 x 0.1 m


def _states(n: int, seed: int):
    """``x (n, 6 + dof)`` of Talos' solver robot: random joints in the limits, a random base."""
    r = robot("talos")
    g = torch.Generator().manual_seed(seed)
    q = r.sample(n, generator=g)
    base = torch.cat([0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64),
                      torch.randn(n, 3, generator=g, dtype=torch.float64)], 1)
    return torch.cat([base, q], 1)


def _reference_com(q: np.ndarray, base: np.ndarray, names=None) -> np.ndarray:
    """``(n, 3)`` pinocchio.centerOfMass of a model built from the URDF (tests/wholebody_reference.py),
    the joints ``names`` (default all of Talos') at ``q``, the others at Pinocchio's neutral."""
    r = robot("talos")
    model = ref.reference_model(r.urdf_path, True)
    data = model.createData()
    return np.stack([pin.centerOfMass(model, data, ref.to_pinocchio_q(model, names or r.joint_names, qk, bk))
                     for qk, bk in zip(q, base)])


def _support_distance(q: np.ndarray, base: np.ndarray, names=None) -> np.ndarray:
    """Signed distance [m] of the CoM's ground projection to the hull of both soles (scipy's hull;
    negative inside)."""
    r = robot("talos")
    c = _reference_com(q, base, names)[:, :2]
    T = ref.frame_poses(r.urdf_path, True, SOLES, names or r.joint_names, q, base)
    out = np.empty(len(q))
    for k in range(len(q)):
        pts = np.concatenate([T[k, f, :3, 3] + FOOT @ T[k, f, :3, :3].T for f in range(2)])[:, :2]
        h = ConvexHull(pts)
        m = (h.equations[:, :2] @ c[k] + h.equations[:, 2]).max()
        if m <= 0:
            out[k] = m
            continue
        v = pts[h.vertices]
        out[k] = min(np.linalg.norm(c[k] - v[i] - np.clip((c[k] - v[i]) @ e / (e @ e), 0, 1) * e)
                     for i in range(len(v)) for e in [v[(i + 1) % len(v)] - v[i]])
    return out


def test_com_and_its_jacobian_are_pinocchios_and_match_finite_differences():
    solver = robot("talos").solver_robot
    x = _states(4, 0)
    mass = mass_model(solver)
    assert math.isclose(mass.total_mass, pin.computeTotalMass(solver.oracle.model), rel_tol=1e-12)
    c, J = com_and_jacobian(solver, mass, x)
    o = solver.oracle
    data = o.model.createData()
    for k in range(len(x)):
        xk = x[k].numpy()
        Jm = pin.jacobianCenterOfMass(o.model, data, o.to_pinocchio(xk))  # (3, nv), the free flyer's columns
        np.testing.assert_allclose(c[k].numpy(), data.com[0], atol=1e-12)
        J6 = np.zeros((6, Jm.shape[1]))
        J6[:3] = Jm
        np.testing.assert_allclose(J[k].numpy(), o.fold(J6, xk)[:3], atol=1e-12)  # onto the base coordinates
    eps = 1e-6
    g = torch.Generator().manual_seed(5)
    for _ in range(4):  # directional derivatives along random directions: every column at once
        v = torch.randn(x.shape, generator=g, dtype=torch.float64)
        fd = (com_and_jacobian(solver, mass, x + eps * v, False)[0]
              - com_and_jacobian(solver, mass, x - eps * v, False)[0]) / (2 * eps)
        assert torch.allclose((J @ v[..., None])[..., 0], fd, atol=1e-8)


def _support_task(n: int, margin: float) -> FramesTask:
    r = robot("talos")
    solver = r.solver_robot
    eye = torch.as_tensor(np.tile(np.eye(4), (n, 1, 1)))
    corners = torch.as_tensor(np.stack([sole_corners(r, f) for f in SOLES]))
    com = CenterOfMassTask(mass_model(solver), None, tuple(r.frames.index(f) for f in SOLES), corners, margin, 2.0, n)
    return FramesTask(tuple(frame_task(eye) for _ in r.frames), mask=torch.zeros(n, len(r.frames), dtype=torch.bool),
                      extras=(com,))


@pytest.mark.parametrize("margin", [0.0, 0.5])  # outside (random states), and inside but within the margin
def test_support_polygon_residual_jacobian_matches_finite_differences(margin):
    solver = robot("talos").solver_robot
    x = _states(6, 1)
    task = _support_task(len(x), margin)
    ev = task.evaluate(*frame_states(solver, x, True, compact=True), x=x, robot=solver)
    e, Je = ev.residual[:, -1], ev.jacobian[:, -1]
    assert (e > 0).all()  # every row active: its Jacobian is checked
    eps = 1e-7
    g = torch.Generator().manual_seed(6)
    for _ in range(4):  # directional derivatives along random directions: every column at once
        v = torch.randn(x.shape, generator=g, dtype=torch.float64)
        hi = task.evaluate(*frame_states(solver, x + eps * v, False), x=x + eps * v, robot=solver).residual[:, -1]
        lo = task.evaluate(*frame_states(solver, x - eps * v, False), x=x - eps * v, robot=solver).residual[:, -1]
        assert torch.allclose((Je * v).sum(-1), (hi - lo) / (2 * eps), atol=1e-6)
    # The float64 mirror (Pinocchio's CoM, placements, Jacobians) and the judge (scipy's hull here).
    R, p, J = solver.oracle.frames(x.numpy(), jacobian=True)
    e64, J64 = task.residual64(R, p, J, x.numpy(), solver.oracle)
    np.testing.assert_allclose(e64[:, -1], e.numpy(), atol=1e-12)
    np.testing.assert_allclose(J64[:, -1], Je.numpy(), atol=1e-10)
    pe, re = task.judge(R, p, x.numpy(), solver.oracle)
    base = batchik.kinematics.base_pose7(x[:, :6]).numpy()
    want = np.maximum(_support_distance(x[:, 6:].numpy(), base) + margin, 0)
    np.testing.assert_allclose(pe[:, -1], want, atol=1e-12)
    np.testing.assert_allclose(ev.pos_err, want, atol=1e-9)  # (the frames are masked: the CoM's is the worst)
    assert (re[:, -1] == 0).all()


def _floor_soles(n: int, seed: int):
    rng = np.random.default_rng(seed)
    Tl, Tr = np.tile(np.eye(4), (n, 1, 1)), np.tile(np.eye(4), (n, 1, 1))
    for b in range(n):
        a = rng.uniform(-math.pi, math.pi)
        c, s = math.cos(a), math.sin(a)
        Tl[b, :2, :2] = Tr[b, :2, :2] = [[c, -s], [s, c]]
        side = np.array([-s, c])
        Tl[b, :2, 3] = rng.uniform(-0.3, 0.3, 2) + 0.1 * side
        Tr[b, :2, 3] = Tl[b, :2, 3] - rng.uniform(0.18, 0.26) * side
    return Tl, Tr


def test_stance_with_a_margin_is_confirmed_by_pinocchio():
    r = robot("talos", torch.float32)
    Tl, Tr = _floor_soles(8, 2)
    res = batchik.solve(r, [Pose(SOLES[0], Tl), Pose(SOLES[1], Tr), CenterOfMass(support=SOLES, margin=0.03)],
                        generator=0)
    assert res.frames == (*SOLES, "com") and res.task["frames"][2]["kind"] == "com"
    assert bool(res.success.all())
    # The variables are the legs' joints (what moves a sole); the others stay at Pinocchio's neutral.
    q, base, names = res.q.double().numpy(), res.base_pose.double().numpy(), res.joint_names
    d = _support_distance(q, base, names)
    assert (d <= -0.03 + 1e-5).all(), d
    np.testing.assert_allclose(res.pos_err[:, 2].numpy(), np.maximum(d + 0.03, 0), atol=1e-9)
    T = ref.frame_poses(r.urdf_path, True, SOLES, names, q, base)
    assert np.abs(T[:, 0, :3, 3] - Tl[:, :3, 3]).max() <= 1e-5 and np.abs(T[:, 1, :3, 3] - Tr[:, :3, 3]).max() <= 1e-5


def test_com_at_a_target_point_beside_the_grippers():
    """Targets from the FK and CoM of random configurations (reachable): soles' poses, one gripper's
    position, the CoM's point; the answers' CoM, by Pinocchio from the URDF, is at its target."""
    r = robot("talos", torch.float32)
    rng = np.random.default_rng(3)
    lo, hi = np.asarray(r.lower64), np.asarray(r.upper64)
    q = np.clip(rng.uniform(-0.4, 0.4, (6, r.dof)), lo, hi)  # about a standing pose
    base = np.tile([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], (6, 1))
    T = ref.frame_poses(r.urdf_path, True, [*SOLES, "gripper_left_base_link"], r.joint_names, q, base)
    c = _reference_com(q, base)
    res = batchik.solve(r, [Pose(SOLES[0], T[:, 0]), CenterOfMass(targets=c, tol=1e-4), Pose(SOLES[1], T[:, 1]),
                            Position("gripper_left_base_link", T[:, 2])], generator=0)
    assert res.frames == (SOLES[0], "com", SOLES[1], "gripper_left_base_link")
    err = np.linalg.norm(_reference_com(res.q.double().numpy(), res.base_pose.double().numpy(), res.joint_names) - c,
                         axis=-1)
    np.testing.assert_allclose(res.pos_err[:, 1].numpy(), err, atol=1e-9)
    ok = res.success.numpy()
    assert ok.sum() >= 4 and (err[ok] <= 1e-4).all()  # (a random whole-body pose: some may stay unsolved)


def test_sole_rectangle_is_the_collision_box_when_there_is_one():
    urdf = """<robot name="r"><link name="foot"><collision><origin xyz="0.02 0 -0.01" rpy="0 0 0"/>
              <geometry><box size="0.3 0.12 0.02"/></geometry></collision></link><link name="other"/></robot>"""
    fake = SimpleNamespace(urdf_xml=urdf)
    box = sole_corners(fake, "foot")
    np.testing.assert_allclose(np.sort(box[:, 0]), [-0.13, -0.13, 0.17, 0.17])
    np.testing.assert_allclose(np.sort(box[:, 1]), [-0.06, -0.06, 0.06, 0.06])
    np.testing.assert_allclose(box[:, 2], -0.02)
    np.testing.assert_allclose(sole_corners(fake, "other"), [[0.1, 0.05, 0], [-0.1, 0.05, 0], [-0.1, -0.05, 0],
                                                             [0.1, -0.05, 0]])


def test_center_of_mass_bad_input_is_refused_clearly(tmp_path, capsys):
    r = robot("talos", torch.float32)
    Tl, Tr = _floor_soles(2, 4)
    with pytest.raises(InputError, match="exactly one of the two, got neither"):
        CenterOfMass()
    with pytest.raises(InputError, match="got both"):
        CenterOfMass(targets=[0, 0, 1], support=SOLES)
    with pytest.raises(InputError, match=r"points \(B, 3\)"):
        CenterOfMass(targets=np.zeros((2, 2)))
    with pytest.raises(FrameNotFoundError):
        batchik.solve(r, [Pose(SOLES[0], Tl), CenterOfMass(support=["left_sole_lnk"])])
    with pytest.raises(InputError, match="no frame task"):
        batchik.solve(r, [CenterOfMass(support=SOLES)])
    fixed = batchik.load_robot("talos", floating_base=False)
    with pytest.raises(InputError, match="fixed base, which holds any centre of mass") as exc:
        batchik.solve(fixed, [Pose(SOLES[0], Tl), CenterOfMass(targets=[0.0, 0.0, 0.9])])
    assert exc.value.argument == "tasks[1]"
    # A problem file: the kind "com"; and the fixed base's refusal as one line, exit status 2.
    np.save(tmp_path / "L.npy", Tl)
    spec = {"tasks": [{"kind": "pose", "frame": SOLES[0], "targets": "L.npy"},
                      {"kind": "com", "support": SOLES, "margin": 0.01}]}
    (tmp_path / "P.json").write_text(json.dumps(spec))
    tasks, _ = load_problem(tmp_path / "P.json")
    assert isinstance(tasks[1], CenterOfMass) and tasks[1].support == tuple(SOLES) and tasks[1].margin == 0.01
    assert cli.main(["solve", "--robot", "talos", "--no-floating-base", "--problem", str(tmp_path / "P.json"),
                     "--out", str(tmp_path / "S.npz")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "fixed base, which holds any centre of mass" in err, err
