"""Velocity IK over the task list: every frame task kind, a kind per frame on a tree, a floating base
integrated on SE(3), joint velocity limits, and collision damping.

Every claim is checked against independent references: Pinocchio float64 models built from the
URDF (``wholebody_reference``) for the frames' errors, the limits and the base's motion, and
Pinocchio + coal on the URDF's collision geometry (``collision_reference``) for clearances; each
kind's errors are computed here from the placements, not by batchik.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik import Bounds, FreeAxis, InputError, Obstacles, Pose, Position, velocity

from . import collision_reference as cref
from . import wholebody_reference as ref
from .conftest import robot

POS_TOL, ROT_TOL = 1e-5, 1e-4
DT = 0.2

pytestmark = pytest.mark.usefixtures("one_thread")  # small tensors, many steps: OpenMP's overhead dominates


def _starts(r, B, seed, towards=0.3, floating=False):
    """``q_t (B, dof)``, ``base_t``, ``targets (B, F, 4, 4)`` (the reference FK of random in-limit
    configurations) and starts ``q0`` a fraction ``towards`` of the way to other random ones."""
    q_t, bp_t, T = ref.reachable_targets(str(r.urdf_path), floating, r.frames, r.joint_names, B, seed=seed)
    q_o, _, _ = ref.reachable_targets(str(r.urdf_path), floating, r.frames, r.joint_names, B, seed=seed + 100)
    lo, hi = r.lower.numpy(), r.upper.numpy()
    return q_t, bp_t, T, torch.as_tensor(np.clip(q_t + towards * (q_o - q_t), lo, hi))


def _placements(r, q, base_pose=None):
    """``R (N, F, 3, 3)``, ``p (N, F, 3)`` by the reference model (no batchik)."""
    bp = None if base_pose is None else np.asarray(base_pose, dtype=np.float64)
    M = ref.frame_poses(str(r.urdf_path), r.floating, r.frames, r.joint_names, np.asarray(q, dtype=np.float64), bp)
    return M[..., :3, :3], M[..., :3, 3]


def _kind_ok(kind: dict, R, p, T, pos_tol, rot_tol) -> np.ndarray:
    """``(N,)`` whether the placements ``R (N, 3, 3)``, ``p (N, 3)`` meet the frame task ``kind`` at the
    targets ``T (N, 4, 4)``, from the definitions (CONVENTIONS.md), in float64."""
    Rt, pt = T[:, :3, :3], T[:, :3, 3]
    name = kind["kind"]
    if name in ("pose", "position", "free_axis"):
        ok = np.linalg.norm(p - pt, axis=-1) <= pos_tol
        if name == "pose":
            ok &= np.array([np.linalg.norm(pin.log3(a.T @ b)) for a, b in zip(Rt, R)]) <= rot_tol
        if name == "free_axis":
            a, at = R[:, :, kind["axis"]], Rt[:, :, kind["axis"]]
            ok &= np.arctan2(np.linalg.norm(np.cross(at, a), axis=-1), (a * at).sum(-1)) <= rot_tol
        return ok
    dp = np.einsum("nji,nj->ni", Rt, p - pt)  # R_t^T (p - p_t)
    lo, hi = kind["pos"]
    ok = ((dp >= np.asarray(lo) - pos_tol) & (dp <= np.asarray(hi) + pos_tol)).all(-1)
    w = np.stack([pin.log3(a.T @ b) for a, b in zip(Rt, R)])
    rlo, rhi = kind.get("rot", ((0.0,) * 3, (0.0,) * 3))
    return ok & ((w >= np.asarray(rlo) - rot_tol) & (w <= np.asarray(rhi) + rot_tol)).all(-1)


def _velocity_limits(r) -> np.ndarray:
    """``(dof,)`` the URDF's ``<limit velocity>`` of ``r.joint_names``, as Pinocchio parses them."""
    model = ref.reference_model(str(r.urdf_path), r.floating)
    return np.array([model.velocityLimit[model.joints[model.getJointId(n)].idx_v] for n in r.joint_names])


def _check_speeds(r, history: torch.Tensor, dt: float, limits: np.ndarray | None = None) -> float:
    """Every step's ``|dq| / dt`` within the joint velocity limits (+1e-9); returns the largest
    ``speed / limit`` (1 where a limit bound the step)."""
    limits = _velocity_limits(r) if limits is None else limits
    speeds = np.abs(np.diff(history.numpy(), axis=1)) / dt  # (B, T, dof)
    assert (speeds <= limits + 1e-9).all(), float((speeds - limits).max())
    return float((speeds / limits).max())


def _check_run(r, res, T, kinds, base=False):
    """Every robot converged, and each one's answer meets every frame's kind and tolerances and the
    exact URDF limits, by the reference model."""
    q = res.q.numpy()
    assert bool(res.converged.all()), res.converged
    assert ref.within_limits(str(r.urdf_path), r.floating, r.joint_names, q).all()
    R, p = _placements(r, q, res.base_pose.numpy() if base else None)
    for f, kind in enumerate(kinds):
        ok = _kind_ok(kind, R[:, f], p[:, f], T[:, f], kind.get("pos_tol", POS_TOL), kind.get("rot_tol", ROT_TOL))
        assert ok.all(), (r.frames[f], kind["kind"], ok)


# ----- each kind, one frame ------------------------------------------------------------------------------

BOX = ((-0.02, -0.01, -0.03), (0.02, 0.03, 0.01))
ROT_BOX = ((-0.1, -0.2, -0.05), (0.1, 0.05, 0.2))


@pytest.mark.parametrize("kind", ["position", "free_axis", "bounds"])
def test_track_reaches_each_kind_within_its_tolerance_and_the_velocity_limits(kind):
    r = robot("panda")
    _, _, T, q0 = _starts(r, 4, seed=0)
    T1 = torch.as_tensor(T[:, 0])
    task, check = {
        "position": (Position("panda_hand_tcp", T1), {"kind": "position"}),
        "free_axis": (FreeAxis("panda_hand_tcp", T1, axis="z"), {"kind": "free_axis", "axis": 2}),
        "bounds": (Bounds("panda_hand_tcp", T1, pos_bounds=BOX, rot_bounds=ROT_BOX),
                   {"kind": "bounds", "pos": BOX, "rot": ROT_BOX}),
    }[kind]
    res = velocity.track(r, q0, [task], dt=DT, gain=3.0, max_steps=150, keep_history=True)
    _check_run(r, res, T, [check])
    assert int(res.steps.max()) < 150
    _check_speeds(r, res.q_history, DT)
    if kind != "position":  # the free rotation is used: the answer is not the target's orientation
        R, _ = _placements(r, res.q.numpy())
        angle = np.array([np.linalg.norm(pin.log3(a.T @ b)) for a, b in zip(T[:, 0, :3, :3], R[:, 0])])
        assert angle.min() > 10 * ROT_TOL


def test_a_bounds_task_stops_on_the_box_not_at_its_centre():
    r = robot("panda")
    _, _, T, q0 = _starts(r, 3, seed=5, towards=0.2)
    box = ((-0.05,) * 3, (0.05,) * 3)
    res = velocity.track(r, q0, [Bounds("panda_hand_tcp", torch.as_tensor(T[:, 0]), pos_bounds=box)], dt=DT, gain=3.0,
                         max_steps=150)
    _check_run(r, res, T, [{"kind": "bounds", "pos": box}])
    _, p = _placements(r, res.q.numpy())
    dp = np.einsum("nji,nj->ni", T[:, 0, :3, :3], p[:, 0] - T[:, 0, :3, 3])
    # started outside the box, each answer is on its surface: some component at a face
    assert (np.abs(np.abs(dp) - 0.05).min(-1) < 1e-4).all(), dp


# ----- a kind per frame ----------------------------------------------------------------------------------


def test_baxter_both_grippers_a_kind_and_tolerances_each():
    r = robot("baxter")
    _, _, T, q0 = _starts(r, 4, seed=1)
    Tt = torch.as_tensor(T)
    tasks = [FreeAxis("right_gripper", Tt[:, 1], axis="z", rot_tol=1e-3),
             Position("left_gripper", Tt[:, 0], pos_tol=2e-6)]  # tighter than track's pos_tol
    res = velocity.track(r, q0, tasks, dt=DT, gain=3.0, max_steps=150, keep_history=True)
    _check_run(r, res, T, [{"kind": "position", "pos_tol": 2e-6},
                           {"kind": "free_axis", "axis": 2, "rot_tol": 1e-3}])
    _check_speeds(r, res.q_history, DT)


def test_a_masked_frame_moves_freely_in_its_rows():
    r = robot("baxter")
    _, _, T, q0 = _starts(r, 2, seed=6)
    Tt = torch.as_tensor(T)
    mask = np.array([True, False])  # row 1 has no target for the left gripper
    res = velocity.track(r, q0, [Pose("left_gripper", Tt[:, 0], mask=mask), Pose("right_gripper", Tt[:, 1])], dt=DT,
                         gain=3.0, max_steps=150)
    assert bool(res.converged.all())
    pe, re = ref.reference_errors(str(r.urdf_path), False, r.frames, r.joint_names, res.q.numpy(), None, T)
    assert (pe[:, 1] <= POS_TOL).all() and (re[:, 1] <= ROT_TOL).all()
    assert pe[0, 0] <= POS_TOL and re[0, 0] <= ROT_TOL
    assert pe[1, 0] > 100 * POS_TOL  # no target: its arm is not driven there


def test_talos_floating_four_frames_of_four_kinds():
    r = robot("talos")
    q_t, bp_t, T, q0 = _starts(r, 3, seed=2, towards=0.1, floating=True)
    bp0 = bp_t.copy()
    bp0[:, :3] += 0.03  # the base starts off its target's
    Tt = torch.as_tensor(T)
    box = ((-0.01,) * 3, (0.01,) * 3)
    tasks = [Position("gripper_left_base_link", Tt[:, 0]), FreeAxis("gripper_right_base_link", Tt[:, 1], axis="x"),
             Pose("left_sole_link", Tt[:, 2]), Bounds("right_sole_link", Tt[:, 3], pos_bounds=box)]
    res = velocity.track(r, q0, tasks, dt=DT, gain=3.0, max_steps=100, keep_history=True,
                         base_pose=torch.as_tensor(bp0))
    assert res.base_pose.shape == (3, 7) and res.base_history.shape == (3, res.error.shape[1], 7)
    _check_run(r, res, T, [{"kind": "position"}, {"kind": "free_axis", "axis": 0}, {"kind": "pose"},
                           {"kind": "bounds", "pos": box}], base=True)
    _check_speeds(r, res.q_history, DT)


# ----- joint velocity limits -----------------------------------------------------------------------------


def test_max_velocity_bounds_every_step_and_scales_the_whole_velocity():
    r = robot("panda")
    _, _, T, q0 = _starts(r, 4, seed=3, towards=0.5)
    tasks = [Pose("panda_hand_tcp", torch.as_tensor(T[:, 0]))]
    limits = np.full(r.dof, 0.4)
    limits[3] = 0.1  # the elbow slowest
    res = velocity.track(r, q0, tasks, dt=DT, gain=3.0, max_steps=8, keep_history=True,
                         max_velocity=torch.as_tensor(limits))
    assert _check_speeds(r, res.q_history, DT, limits) == pytest.approx(1.0, abs=1e-9)  # it binds
    one = velocity.track(r, q0, tasks, dt=DT, gain=3.0, max_steps=8, keep_history=True, max_velocity=0.3)
    assert _check_speeds(r, one.q_history, DT, np.full(r.dof, 0.3)) == pytest.approx(1.0, abs=1e-9)
    # scaled as a whole: the first step's direction is the unlimited one's
    free = velocity.step(r, q0, tasks, dt=DT, gain=3.0, velocity_limits=False) - q0
    slow = velocity.step(r, q0, tasks, dt=DT, gain=3.0, max_velocity=0.3) - q0
    inside = ((q0 + free > r.lower) & (q0 + free < r.upper)).all(-1)
    cos = torch.nn.functional.cosine_similarity(free[inside], slow[inside], dim=-1)
    assert inside.any() and bool((cos > 1 - 1e-12).all())


# ----- a floating base's twist integrated on SE(3) -------------------------------------------------------


def test_a_floating_base_step_integrates_its_twist_on_se3():
    r = batchik.load_robot("panda", floating_base=True, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    q = r.sample(3, generator=1)
    bp = torch.cat([torch.randn(3, 3, generator=g, dtype=torch.float64) * 0.2,
                    torch.nn.functional.normalize(torch.randn(3, 4, generator=g, dtype=torch.float64), dim=-1)], -1)
    T = r.fk(r.sample(3, generator=2), bp)  # far: a large base rotation in one step
    dt = 0.5
    v, _ = velocity.velocity(r, q, T, base_pose=bp)
    _, bp1 = velocity.step(r, q, T, dt=dt, base_pose=bp, velocity_limits=False)
    for b in range(3):
        Rb = pin.Quaternion(bp[b, 3:].numpy()).normalized().matrix()
        w, w_dot = pin.log3(Rb), v[b, 3:6].numpy()
        h = 1e-7  # the base's world angular velocity of the coordinates' rates, by finite differences
        omega = (pin.log3(pin.exp3(w + h * w_dot) @ Rb.T) - pin.log3(pin.exp3(w - h * w_dot) @ Rb.T)) / (2 * h)
        R_expected = pin.exp3(omega * dt) @ Rb
        R_got = pin.Quaternion(bp1[b, 3:].numpy()).normalized().matrix()
        assert np.linalg.norm(pin.log3(R_expected.T @ R_got)) < 1e-6
        np.testing.assert_allclose(bp1[b, :3].numpy(), bp[b, :3].numpy() + dt * v[b, :3].numpy(), atol=1e-12)
        chart = pin.exp3(w + dt * w_dot)  # the coordinates' straight line: another, wrong, rotation
        assert np.linalg.norm(pin.log3(chart.T @ R_got)) > 1e-3


# ----- collision damping ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["panda", "baxter"])
def test_an_obstacle_between_start_and_goal_is_kept_at_the_safety_distance(name):
    r = robot(name)
    margin, dt = 0.02, 0.1
    _, _, T, _ = _starts(r, 2, seed=3 if name == "panda" else 0)
    q0 = torch.as_tensor(ref.reachable_targets(str(r.urdf_path), False, r.frames, r.joint_names, 2,
                                               seed=4 if name == "panda" else 1)[0])
    Tt = torch.as_tensor(T)
    tasks = [Position(f, Tt[:, k]) for k, f in enumerate(r.frames)]  # (Baxter: both grippers, a tree)
    free = velocity.track(r, q0, tasks, dt=dt, gain=2.0, max_steps=40, keep_history=True)
    # a sphere on each free path of the first frame, halfway: that run passes through it
    hand = r.fk(free.q_history.reshape(-1, r.dof)).reshape(2, free.q_history.shape[1], -1, 4, 4)[:, :, 0, :3, 3]
    worlds = [{"spheres": [{"center": hand[b, int(free.steps[b]) // 2].tolist(), "radius": 0.05}]} for b in range(2)]
    judges = [cref.reference_model(r, None, w, self_collision=False) for w in worlds]
    for b in range(2):
        assert judges[b].collides(free.q_history[b].numpy()).any()
    damped = velocity.track(r, q0, tasks + [Obstacles(worlds, margin=margin)], dt=dt, gain=2.0, max_steps=40,
                            keep_history=True)
    for b in range(2):
        d = judges[b].min_distance(damped.q_history[b].numpy())  # every step's coal clearance
        assert d.min() >= margin, d.min()
    assert bool(damped.collision_free.all())
    assert float(damped.pos_err[:, -1].max()) < float(damped.pos_err[:, 0].min())  # it still heads for the goal
    _check_speeds(r, damped.q_history, dt)
    assert ref.within_limits(str(r.urdf_path), False, r.joint_names, damped.q_history.reshape(-1, r.dof).numpy()).all()


def test_the_constrained_step_is_the_qp_optimum_by_its_kkt_conditions():
    """The collision step's QP, ``min (v - v0)^T H (v - v0)`` s.t. ``G v <= h``, on random problems: its
    answer is feasible and stationary with non-negative multipliers on the active rows (found here by
    scipy's NNLS), the optimality conditions of a convex QP."""
    from scipy.optimize import nnls

    from batchik.velocity import _project

    g = torch.Generator().manual_seed(0)
    N, m, n = 24, 10, 7
    J = torch.randn(N, 6, n, generator=g, dtype=torch.float64)
    H = J.transpose(1, 2) @ J + 1e-3 * torch.eye(n, dtype=torch.float64)
    G = torch.randn(N, m, n, generator=g, dtype=torch.float64)
    h = torch.rand(N, m, generator=g, dtype=torch.float64)  # v = 0 is feasible
    v0 = 3 * torch.randn(N, n, generator=g, dtype=torch.float64)
    v = _project(v0, H, G, h, torch.full_like(h, 1e-10))
    slack = h - (G @ v[..., None])[..., 0]
    assert float(slack.min()) > -1e-9
    active_rows = 0
    for b in range(N):
        active = (slack[b].abs() < 1e-8).numpy()
        active_rows += int(active.sum())
        grad = (H[b] @ (v[b] - v0[b])).numpy()  # + G_A^T mu = 0, mu >= 0
        mu, residual = nnls(G[b].numpy()[active].T, -grad) if active.any() else (None, np.linalg.norm(grad))
        assert residual < 1e-7 * (1 + np.linalg.norm(grad)), (b, residual)
    assert active_rows >= N  # the constraints bind (v0 alone would break them)


def test_self_collision_damping_keeps_the_hand_off_the_arm():
    r = robot("panda")
    r32 = robot("panda", torch.float32)
    q0 = r32.sample(3, generator=4)[:1].double()  # a start whose hand sweeps past links 1 and 2
    T = r.fk(r32.sample(3, generator=3)[:1].double())
    judge = cref.reference_model(r, cref.srdf_path("panda"), None, self_collision=True)
    kw = dict(dt=0.1, gain=2.0, max_steps=40, keep_history=True)
    free = velocity.track(r, q0, [FreeAxis("panda_hand_tcp", T)], **kw)
    assert judge.self_collides(free.q_history[0].numpy()).any()
    damped = velocity.track(r, q0, [FreeAxis("panda_hand_tcp", T), batchik.SelfCollision()], **kw)
    assert not judge.self_collides(damped.q_history[0].numpy()).any()
    assert judge.min_distance(damped.q_history[0].numpy()).min() > 0
    assert bool(damped.collision_free.all())


# ----- refusals ------------------------------------------------------------------------------------------


def test_meaningless_combinations_are_refused_with_the_reason():
    r = robot("panda")
    q = r.sample(2, generator=0)
    T = r.fk(r.sample(2, generator=1))
    world = {"spheres": [{"center": [0.5, 0.0, 0.5], "radius": 0.1}]}
    cases = [
        (lambda: velocity.step(r, q, T, max_velocity=1.0, velocity_limits=False), "max_velocity",
         "given with velocity_limits=False"),
        (lambda: velocity.step(r, q, T, max_velocity=[1.0] * 6 + [0.0]), "max_velocity", "panda_joint7"),
        (lambda: velocity.step(r, q, T, max_velocity=[1.0] * 6), "max_velocity", "got shape (6,)"),
        (lambda: velocity.track(r, q, [Pose("panda_hand_tcp", T), Obstacles(world)], collision_gain=1.5),
         "collision_gain", "crosses the safety distance"),
        (lambda: velocity.step(r, q, [Pose("panda_hand_tcp", T), batchik.Posture(r.neutral())]), "tasks[1]",
         "give posture="),
    ]
    b = robot("baxter")
    qb, Tb = b.sample(2, generator=0), b.fk(b.sample(2, generator=1))
    cases.append((lambda: velocity.step(b, qb, [Pose("left_gripper", Tb[:, 0]), Obstacles(world)]), "tasks[1]",
                  "leave 'right_s0' and 6 other joint(s) of q still"))
    for call, argument, text in cases:
        with pytest.raises(InputError) as info:
            call()
        message = str(info.value)
        assert text in message and "\n" not in message and info.value.argument == argument, message
