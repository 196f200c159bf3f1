"""The solution nearest a reference (``batchik.Nearest``): among a row's successful seeds, the least
wrapped joint distance; checked against the UR5's closed form (``ur5_analytic``: every branch) and
Pinocchio's verdict (``wholebody_reference``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import batchik
from batchik import Nearest, Pose
from batchik.errors import InputError, InputTypeError

from . import ur5_analytic
from . import wholebody_reference as ref


@pytest.fixture(scope="module")
def ur5():
    return batchik.load_robot("ur5")


def _branch_problem(robot, B, seed=3):
    """Targets of configurations in ``(-pi, pi]`` (where the closed form's branches are every
    solution) and references 0.05 rad from them on every joint."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-math.pi, math.pi, (B, robot.dof))
    T = robot.fk(torch.as_tensor(q, dtype=robot.dtype)).double()
    return T, q + rng.choice([-0.05, 0.05], q.shape)


def _nearest_branch(robot, T, q_ref):
    lo, hi = robot.limits64
    out = []
    for b in range(len(T)):
        branches = [x for x in ur5_analytic.ik(T[b].numpy()) if np.all(x >= lo) and np.all(x <= hi)]
        d = [np.linalg.norm(np.arctan2(np.sin(x - q_ref[b]), np.cos(x - q_ref[b]))) for x in branches]
        out.append(branches[int(np.argmin(d))])
    return np.array(out)


def test_nearest_returns_the_branch_nearest_the_reference(ur5):
    B = 60
    T, q_ref = _branch_problem(ur5, B)
    res = batchik.solve(ur5, [Pose(ur5.ee, T), Nearest(q_ref)], generator=0, seeds_per_target=8)
    want = _nearest_branch(ur5, T, q_ref)
    hit = np.abs(res.q.double().numpy() - want).max(1) < 1e-3
    assert hit.mean() >= 0.99
    ok, _, _ = ref.reference_success(str(ur5.urdf_path), False, (ur5.ee,), ur5.joint_names, res.q.double().numpy(),
                                     None, T.numpy()[:, None])
    assert ok.all() and bool(res.success.all())
    assert res.all_success is not None and res.all_success.shape == (B, 8)  # every seed was judged
    # Without the task the solve answers with its first branch: the nearest in only some of the rows.
    plain = batchik.solve(ur5, T, generator=0, seeds_per_target=8)
    assert (np.abs(plain.q.double().numpy() - want).max(1) < 1e-3).mean() < 0.5


def test_nearest_with_weight_pulls_toward_one_posture():
    panda = batchik.load_robot("panda")
    T = panda.fk(panda.sample(6, generator=4)).double()
    posture = panda.neutral().double().numpy()
    res = batchik.solve(panda, [Pose(panda.ee, T), Nearest(posture, weight=1e-2)], generator=0)
    assert bool(res.success.all())
    ok, _, _ = ref.reference_success(str(panda.urdf_path), False, (panda.ee,), panda.joint_names,
                                     res.q.double().numpy(), None, T.numpy()[:, None])
    assert ok.all()
    # No judged success of a row is nearer the posture than the answer.
    d_ans = panda.joint_difference(res.q.double(), torch.as_tensor(posture)).norm(dim=-1)
    d_all = panda.joint_difference(res.all_q.double(), torch.as_tensor(posture)).norm(dim=-1)
    d_all = torch.where(res.all_success, d_all, torch.inf)
    assert bool((d_ans <= d_all.amin(1) + 1e-6).all())


def test_nearest_refused_inputs(ur5):
    T = ur5.fk(ur5.sample(2, generator=0))
    with pytest.raises(InputError) as e:
        Nearest(np.full((2, 6), np.nan))
    assert e.value.argument == "Nearest.q"
    with pytest.raises(InputTypeError):
        Nearest("home")
    with pytest.raises(InputError, match="weight"):
        Nearest(np.zeros(6), weight=-1.0)
    with pytest.raises(InputError, match=r"Nearest.q: expected \(2, 6\)"):
        batchik.solve(ur5, [Pose(ur5.ee, T), Nearest(np.zeros((3, 6)))])
    with pytest.raises(InputError, match="second Nearest"):
        batchik.solve(ur5, [Pose(ur5.ee, T), Nearest(np.zeros(6)), Nearest(np.zeros(6))])


def test_nearest_on_a_floating_base():
    talos = batchik.load_robot("talos")
    q, base, T = ref.reachable_targets(str(talos.urdf_path), True, talos.frames, talos.joint_names, 2, seed=2)
    tasks = [Pose(f, torch.as_tensor(T[:, i])) for i, f in enumerate(talos.frames)]
    res = batchik.solve(talos, [*tasks, Nearest(q)], generator=0, seeds_per_target=4)
    ok, _, _ = ref.reference_success(str(talos.urdf_path), True, talos.frames, talos.joint_names,
                                     res.q.double().numpy(), res.base_pose.numpy(), T)
    assert ok[res.success.numpy()].all() and bool(res.success.all())
    d_ans = talos.joint_difference(res.q.double(), torch.as_tensor(q)).norm(dim=-1)
    d_all = torch.where(res.all_success, talos.joint_difference(res.all_q.double(), torch.as_tensor(q)[:, None])
                        .norm(dim=-1), torch.inf)
    assert bool((d_ans <= d_all.amin(1) + 1e-6).all())


def _wrapped(a):
    return np.arctan2(np.sin(a), np.cos(a))


def _branch_label(T, q):
    """The closed-form branch ``(shoulder, wrist, elbow)`` signs of ``q`` at pose ``T``: ``q`` must be
    one of ``ur5_analytic.ik(T)``'s branches (modulo 2 pi: the UR5's limits span 4 pi), whose signs are
    those of Hawkins' choices (theta1's offset from the wrist centre's azimuth, sin theta5, sin theta3)."""
    branches = ur5_analytic.ik(T)
    d = [np.abs(_wrapped(q - x)).max() for x in branches]
    assert branches and min(d) < 1e-3
    x = branches[int(np.argmin(d))]
    p05 = (np.linalg.inv(ur5_analytic._BASE) @ T @ np.array([0.0, 0.0, -ur5_analytic.D6, 1.0]))[:3]
    shoulder = _wrapped(x[0] - math.atan2(p05[1], p05[0]) - math.pi / 2)
    return int(np.sign(shoulder)), int(np.sign(math.sin(x[4]))), int(np.sign(math.sin(x[2])))


def _branch_paths(robot, K, W, amp, seed):
    """``K`` joint paths of ``W`` configurations on one closed-form branch each (elbow and wrist
    kept off their singularities), and the waypoints ``(K, W, 4, 4)`` they reach."""
    rng = np.random.default_rng(seed)
    paths = []
    while len(paths) < K:
        q0 = rng.uniform(-math.pi, math.pi, 6)
        qp = q0 + np.linspace(0, 1, W)[:, None] * rng.uniform(-amp, amp, 6)
        if (np.abs(np.sin(qp[:, [2, 4]])) > 0.3).all() and (np.abs(qp[:, 2]) < math.pi).all() and \
                len({_branch_label(ur5_analytic.fk(x), x) for x in qp}) == 1:
            paths.append(qp)
    q = np.array(paths)
    return q, robot.fk(torch.as_tensor(q, dtype=robot.dtype)).double()


def test_nearest_path_stays_on_its_branch(ur5):
    K, W = 4, 30
    q_true, wp = _branch_paths(ur5, K, W, 1.5, seed=5)
    res = batchik.solve_path(ur5, [Pose(ur5.ee, wp), Nearest(q_true[:, 0])], generator=0)
    assert bool(res.success.all())
    q = res.q.double().numpy()
    ok, _, _ = ref.reference_success(str(ur5.urdf_path), False, (ur5.ee,), ur5.joint_names, q.reshape(K * W, 6),
                                     None, wp.numpy().reshape(K * W, 1, 4, 4))
    assert ok.all()
    for k in range(K):
        want = _branch_label(wp[k, 0].numpy(), q_true[k, 0])
        assert all(_branch_label(wp[k, w].numpy(), q[k, w]) == want for w in range(W))
    assert not bool(res.jumps.any())
    # The keyword form from q_start: the same branch at every waypoint.
    start = torch.as_tensor(q_true[:, 0], dtype=ur5.dtype)
    res_kw = batchik.solve_path(ur5, wp, start, generator=0, nearest=True, retry_seeds=8)
    assert bool(res_kw.success.all())
    for k in range(K):
        want = _branch_label(wp[k, 0].numpy(), q_true[k, 0])
        assert all(_branch_label(wp[k, w].numpy(), res_kw.q[k, w].double().numpy()) == want for w in range(W))


def test_nearest_path_refusals(ur5):
    q_true, wp = _branch_paths(ur5, 2, 3, 0.5, seed=1)
    q0 = q_true[:, 0]
    pose = Pose(ur5.ee, wp)
    cases = [
        (lambda: batchik.solve_path(ur5, [pose, Nearest(q0, weight=1.0)]), "tasks[1].weight"),
        (lambda: batchik.solve_path(ur5, [pose, Nearest(q0)], torch.as_tensor(q0, dtype=ur5.dtype)), "q_start"),
        (lambda: batchik.solve_path(ur5, [pose, Nearest(q0), Nearest(q0)]), "tasks[2]"),
        (lambda: batchik.solve_path(ur5, [pose, Nearest(np.zeros(5))]), "tasks[1].q"),
        (lambda: batchik.solve_path(ur5, wp, nearest=np.zeros((3, 6))), "nearest"),
        (lambda: batchik.solve_path(ur5, wp, posture=ur5.neutral(), nearest=True), "posture"),
    ]
    for call, argument in cases:
        with pytest.raises(InputError) as e:
            call()
        assert e.value.argument == argument


def test_velocity_refuses_nearest(ur5):
    q = ur5.sample(2, generator=0)
    T = ur5.fk(q)
    for call in (lambda: batchik.velocity.step(ur5, q, [Pose(ur5.ee, T), Nearest(q)]),
                 lambda: batchik.velocity.track(ur5, q, [Pose(ur5.ee, T), Nearest(q)])):
        with pytest.raises(InputError, match="Nearest") as e:
            call()
        assert e.value.argument == "tasks[1]"
