"""Whole-body IK: several frames of a tree, a floating base (issue 11).

Every claim is checked against the independent Pinocchio model of ``wholebody_reference`` (it does
not import batchik) or against finite differences.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import batchik
from batchik import cli
from batchik.errors import InputError
from batchik.kinematics import base_coordinates, base_pose7, frame_states

from . import wholebody_reference as ref

POS_TOL, ROT_TOL = 1e-5, 1e-4


def _robot(name: str, dtype=torch.float32):
    return batchik.load_robot(name, dtype=dtype)


def _targets(robot, n: int, seed: int):
    return ref.reachable_targets(str(robot.urdf_path), robot.floating, robot.frames, robot.joint_names, n, seed=seed)


def _reference_success(robot, q, base_pose, targets, position_only=False):
    """Success by the independent model: every frame within tolerance, inside the limits."""
    return ref.reference_success(str(robot.urdf_path), robot.floating, robot.frames, robot.joint_names, q, base_pose,
                                 targets, POS_TOL, None if position_only else ROT_TOL)


# ----- robots over trees ----------------------------------------------------------------------
def test_a_tree_robot_has_the_union_of_its_paths_as_variables():
    talos = _robot("talos")
    assert talos.frames == ("gripper_left_base_link", "gripper_right_base_link", "left_sole_link", "right_sole_link")
    assert talos.floating and talos.frame_dim and talos.dof == 28
    assert talos.joint_names[:2] == ("torso_1_joint", "torso_2_joint")  # the shared trunk once, first
    assert len(set(talos.joint_names)) == 28
    # which joints move which frame: torso + arm for a hand, the leg for a foot
    moves = talos.constants.ancestors.sum(1).tolist()
    assert moves == [9, 9, 6, 6]
    assert talos.solver_robot.joint_names[:6] == batchik.robots.BASE_COORDINATES


@pytest.mark.parametrize("name", ["talos", "g1", "baxter", "allegro"])
def test_fk_of_every_frame_equals_the_reference_model(name):
    robot = _robot(name, torch.float64)
    q, base_pose, T = _targets(robot, 5, seed=11)
    got = robot.fk(torch.as_tensor(q), None if base_pose is None else torch.as_tensor(base_pose))
    assert got.shape == (5, robot.n_frames, 4, 4)
    np.testing.assert_allclose(got.numpy(), T, atol=1e-12)


def test_one_frame_in_a_list_is_the_single_frame_robot_with_an_f_dimension():
    single = _robot("panda", torch.float64)
    listed = batchik.load_robot("panda", ee=["panda_hand_tcp"], dtype=torch.float64)
    assert single.serial and not listed.serial and listed.n_frames == 1
    q = single.sample(7, generator=0)
    np.testing.assert_allclose(listed.fk(q)[:, 0].numpy(), single.fk(q).numpy(), atol=1e-13)
    np.testing.assert_allclose(listed.jacobian(q)[:, 0].numpy(), single.jacobian(q).numpy(), atol=1e-13)


@pytest.mark.parametrize("name", ["talos", "baxter"])
def test_tree_jacobians_equal_finite_differences_including_the_base_coordinates(name):
    robot = _robot(name, torch.float64).solver_robot
    gen = torch.Generator().manual_seed(3)
    x = robot.sample(4, generator=gen)
    if robot.base_coordinates:
        x[:, :6] = torch.randn(4, 6, generator=gen, dtype=torch.float64)  # |w| up to ~2.5 rad
    R, p, J = frame_states(robot, x)
    _, _, Jc = frame_states(robot, x, compact=True)
    np.testing.assert_array_equal(Jc.dense().numpy(), J.numpy())
    eps = 1e-6
    for k in range(x.shape[1]):
        dx = torch.zeros_like(x)
        dx[:, k] = eps
        R1, p1, _ = frame_states(robot, x + dx, jacobian=False)
        R0, p0, _ = frame_states(robot, x - dx, jacobian=False)
        v = (p1 - p0) / (2 * eps)
        W = (R1 - R0) / (2 * eps) @ R.transpose(-1, -2)  # [omega]x in world axes
        omega = torch.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], dim=-1)
        np.testing.assert_allclose(J[..., :3, k].numpy(), v.numpy(), atol=2e-8)
        np.testing.assert_allclose(J[..., 3:, k].numpy(), omega.numpy(), atol=2e-8)


def test_base_coordinates_round_trip_and_the_base_pose_moves_every_frame():
    robot = _robot("talos", torch.float64)
    q, base_pose, _ = _targets(robot, 6, seed=5)
    bp = torch.as_tensor(base_pose)
    back = base_pose7(base_coordinates(bp))
    same = torch.minimum((back - bp).abs().amax(-1), (back[:, 3:] + bp[:, 3:]).abs().amax(-1))  # q ~ -q
    assert float(same.max()) < 1e-12
    at_origin = robot.fk(torch.as_tensor(q))
    placed = robot.fk(torch.as_tensor(q), bp)
    M = batchik.lie.pose7_to_matrix(bp)
    np.testing.assert_allclose(placed.numpy(), (M[:, None] @ at_origin).numpy(), atol=1e-12)


# ----- acceptance: batchik solve, judged by the independent model -------------------------------
@pytest.mark.parametrize(
    "name, extra",
    [("talos", []), ("g1", []), ("baxter", []), ("allegro", ["--rot-weight", "0"])],
)
def test_batchik_solve_reaches_300_reachable_targets_per_robot(tmp_path, name, extra):
    robot = _robot(name)
    q, base_pose, T = _targets(robot, 300, seed=2026)
    np.save(tmp_path / "T.npy", T)
    out = tmp_path / "S.npz"
    assert cli.main(["solve", "--robot", name, "--targets", str(tmp_path / "T.npy"), "--out", str(out), *extra]) == 0
    d = np.load(out)
    assert d["q"].shape == (300, robot.dof) and list(d["joint_names"]) == list(robot.joint_names)
    assert list(d["frames"]) == list(robot.frames)
    assert d["pos_err"].shape == d["rot_err"].shape == (300, robot.n_frames)
    assert ("base_pose" in d.files) == robot.floating
    bp = d["base_pose"] if robot.floating else None
    if robot.floating:
        np.testing.assert_allclose(np.linalg.norm(bp[:, 3:], axis=1), 1.0, atol=1e-6)
    ok, pe, re = _reference_success(robot, d["q"], bp, T, position_only=bool(extra))
    assert ok.mean() >= 0.995, f"{name}: {ok.mean():.4f} by the reference"
    assert not (d["success"] & ~ok).any(), "a claimed success the reference model refuses"
    np.testing.assert_allclose(d["pos_err"], pe, atol=1e-9)  # the oracle's errors are the reference's
    if not extra:
        np.testing.assert_allclose(d["rot_err"], re, atol=1e-7)


# ----- per-frame tasks, masks, seeds -------------------------------------------------------------
def test_a_frame_mask_leaves_a_frame_out_of_the_task_and_of_success():
    robot = _robot("baxter")
    q, _, T = _targets(robot, 40, seed=8)
    T = T.copy()
    mask = np.ones((40, 2), dtype=bool)
    mask[::2, 1] = False
    T[::2, 1, :3, 3] += 10.0  # unreachable, but masked
    res = batchik.solve(robot, torch.as_tensor(T), generator=0, frame_mask=mask)
    assert bool(res.success.all())
    assert float(res.pos_err[::2, 1].abs().max()) == 0.0
    pe, _ = ref.reference_errors(str(robot.urdf_path), False, robot.frames, robot.joint_names,
                                 res.q.double().numpy(), None, T)
    assert (pe[:, 0] <= POS_TOL).all() and (pe[1::2, 1] <= POS_TOL).all()


def test_frame_options_give_each_frame_its_own_kind_and_tolerance():
    robot = _robot("talos")
    q, base_pose, T = _targets(robot, 30, seed=9)
    T = T.copy()
    # the hands: position only, and their targets turned (that must not matter); the feet: full pose
    turn = batchik.lie.so3_exp(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).numpy()
    T[:, :2, :3, :3] = T[:, :2, :3, :3] @ turn
    options = {f: {"rot_weight": 0.0, "pos_tol": 1e-4} for f in robot.frames[:2]}
    res = batchik.solve(robot, torch.as_tensor(T), generator=0, frame_options=options)
    assert bool(res.success.all())
    kinds = [t["kind"] for t in res.task["frames"]]
    assert kinds == ["position", "position", "pose", "pose"]
    u = str(robot.urdf_path)
    pe, re = ref.reference_errors(u, True, robot.frames, robot.joint_names, res.q.double().numpy(),
                                  res.base_pose.double().numpy(), T)
    assert (pe[:, :2] <= 1e-4).all() and (pe[:, 2:] <= POS_TOL).all() and (re[:, 2:] <= ROT_TOL).all()


def test_a_floating_robot_takes_joint_seeds_and_returns_the_base_pose():
    robot = _robot("talos")
    q, base_pose, T = _targets(robot, 8, seed=12)
    res = batchik.solve(robot, torch.as_tensor(T), generator=0, initial_q=torch.as_tensor(q), seeds_per_target=1,
                        restarts=False)
    assert res.base_pose.shape == (8, 7) and res.q.shape == (8, robot.dof)
    assert bool(res.success.all())
    ok, _, _ = _reference_success(robot, res.q.double().numpy(), res.base_pose.double().numpy(), T)
    assert ok.all()


def test_results_and_solves_follow_the_generator():
    robot = _robot("allegro")
    _, _, T = _targets(robot, 10, seed=4)
    a = batchik.solve(robot, torch.as_tensor(T), generator=7, rot_weight=0.0)
    b = batchik.solve(robot, torch.as_tensor(T), generator=7, rot_weight=0.0)
    assert torch.equal(a.q, b.q)


# ----- errors: one line, naming the argument --------------------------------------------------
def test_bad_whole_body_input_names_the_argument():
    talos = _robot("talos")
    _, _, T = _targets(talos, 3, seed=1)
    with pytest.raises(InputError, match="targets: expected 4 frames"):
        batchik.solve(talos, torch.as_tensor(T[:, :3]))
    with pytest.raises(InputError, match="frame_mask"):
        batchik.solve(talos, torch.as_tensor(T), frame_mask=np.ones((3, 2), dtype=bool))
    with pytest.raises(InputError, match="frame_mask: row 0 has no frame"):
        batchik.solve(talos, torch.as_tensor(T), frame_mask=np.zeros((3, 4), dtype=bool))
    with pytest.raises(InputError, match="frame_options: \\['hand'\\] are not end frames"):
        batchik.solve(talos, torch.as_tensor(T), frame_options={"hand": {}})
    with pytest.raises(InputError, match="base: a floating base is the URDF's root link"):
        batchik.load_robot("talos", base="torso_2_link", floating_base=True)
    with pytest.raises(InputError, match="ee: frames listed twice"):
        batchik.load_robot("baxter", ee=["left_gripper", "left_gripper"])
    with pytest.raises(InputError, match="frame_mask: panda has one end frame"):
        batchik.solve(_robot("panda"), torch.eye(4), frame_mask=np.ones((1, 1), dtype=bool))


def test_cli_whole_body_errors_are_one_line(tmp_path, capsys):
    np.save(tmp_path / "T.npy", np.tile(np.eye(4), (3, 2, 1, 1)))
    code = cli.main(["solve", "--robot", "talos", "--targets", str(tmp_path / "T.npy"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "targets: expected 4 frames" in err[0]


def test_one_frame_on_a_floating_base_keeps_the_single_frame_shapes():
    robot = batchik.load_robot("talos", ee="gripper_left_base_link", floating_base=True)
    assert not robot.frame_dim and robot.dof == 9
    gen = torch.Generator().manual_seed(0)
    base = torch.tensor([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0]).expand(6, 7)
    T = robot.fk(robot.sample(6, generator=gen), base)
    assert T.shape == (6, 4, 4)
    res = batchik.solve(robot, T, generator=0)
    assert res.pos_err.shape == (6,) and res.base_pose.shape == (6, 7) and bool(res.success.all())
    q_ref = res.q.double().numpy()
    pe, re = ref.reference_errors(str(robot.urdf_path), True, robot.frames, robot.joint_names, q_ref,
                                  res.base_pose.double().numpy(), T.double().numpy()[:, None])
    assert (pe <= POS_TOL).all() and (re <= ROT_TOL).all()


def test_a_long_rotation_vector_is_wrapped_to_the_same_rotation():
    from batchik.kinematics import wrap_base_rotation

    gen = torch.Generator().manual_seed(1)
    x = torch.zeros(200, 7, dtype=torch.float64)
    x[:, 3:6] = torch.randn(200, 3, generator=gen, dtype=torch.float64) * 2.5
    y = wrap_base_rotation(x)
    assert float(y[:, 3:6].norm(dim=-1).max()) <= np.pi + 1e-12
    R0, R1 = batchik.lie.so3_exp(x[:, 3:6]), batchik.lie.so3_exp(y[:, 3:6])
    np.testing.assert_allclose(R1.numpy(), R0.numpy(), atol=1e-12)
    short = x[:, 3:6].norm(dim=-1) <= np.pi
    assert torch.equal(y[short], x[short])


def test_frame_options_and_masks_of_the_wrong_kind_are_named():
    robot = _robot("baxter")
    _, _, T = _targets(robot, 3, seed=1)
    T = torch.as_tensor(T)
    for options, match in (({"left_gripper": {"rot_weight": -1.0}}, r"frame_options\['left_gripper'\]\['rot_weight'\]"),
                           ({"left_gripper": {"pos_tol": 0.0}}, r"frame_options\['left_gripper'\]\['pos_tol'\]"),
                           ({"left_gripper": {"pos_weight": "x"}}, r"frame_options\['left_gripper'\]\['pos_weight'\]")):
        with pytest.raises((InputError, batchik.errors.InputTypeError), match=match):
            batchik.solve(robot, T, frame_options=options)
    with pytest.raises(batchik.errors.InputTypeError, match="frame_mask: expected a bool array"):
        batchik.solve(robot, T, frame_mask=[[True], [True, False], []])
    with pytest.raises(InputError, match=r"initial_q: expected shape \(3, 14\)"):
        batchik.solve(robot, T, initial_q=torch.zeros(2, 14))
    talos = _robot("talos")
    _, _, Tt = _targets(talos, 1, seed=2)
    res = batchik.solve(talos, torch.as_tensor(Tt[0]), initial_q=list(talos.neutral().tolist()), generator=0)
    assert res.q.shape == (1, talos.dof)  # one target (F, 4, 4) with a list as its seed


def test_independent_groups_of_frames_are_solved_apart_and_judged_together():
    # A fixed-base Talos: the hands share the torso (one group), each foot is a group of its own.
    robot = batchik.load_robot("talos", floating_base=False)
    assert robot.frame_groups == ((0, 1), (2,), (3,))
    assert batchik.load_robot("talos").frame_groups == ((0, 1, 2, 3),)  # the floating base joins them
    assert _robot("baxter").frame_groups == ((0,), (1,))
    q, _, T = _targets(robot, 40, seed=21)
    mask = np.ones((40, 4), dtype=bool)
    mask[:10, 2:] = False  # rows without feet targets: the legs' groups skip them
    mask[10:20, 0] = False
    options = {"right_sole_link": {"rot_weight": 0.0}, "gripper_right_base_link": {"pos_tol": 1e-4}}
    res = batchik.solve(robot, torch.as_tensor(T), generator=0, frame_mask=mask, frame_options=options,
                        initial_q=torch.as_tensor(q, dtype=torch.float32) * 0.5)
    assert bool(res.success.all()) and res.pos_err.shape == (40, 4)
    assert float(res.pos_err[:10, 2:].abs().max()) == 0.0  # masked: no error
    pe, re = ref.reference_errors(str(robot.urdf_path), False, robot.frames, robot.joint_names,
                                  res.q.double().numpy(), None, T)
    np.testing.assert_allclose(res.pos_err.numpy()[mask], pe[mask], atol=1e-12)
    assert (pe[mask[:, 0], 0] <= POS_TOL).all() and (re[mask[:, 0], 0] <= ROT_TOL).all()
    assert (pe[:, 1] <= 1e-4).all() and (pe[10:, 3] <= POS_TOL).all()
    assert ref.within_limits(str(robot.urdf_path), False, robot.joint_names, res.q.double().numpy()).all()
