"""Retargeting keeps the URDF's joint velocity limits between frames (checked here on an independent
Pinocchio model of the URDF: its ``velocityLimit``, its position limits, its frame placements), reports
a frame it cannot reach inside them as unsolved, and counts self-collisions on the meshes."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from batchik.motion import Motion, synthetic_clip
from batchik.retargeting import load_mapping, retarget

pytest.importorskip("yaml")


def _model(robot_name: str):
    import batchik

    robot = batchik.load_robot(robot_name)
    model = pin.buildModelFromXML(robot.urdf_xml, pin.JointModelFreeFlyer())
    return model, model.createData()


def _limits(model, joint_names):
    """``(v_max, lower, upper)`` per joint of ``joint_names``, read from the Pinocchio model."""
    iv = [model.idx_vs[model.getJointId(n)] for n in joint_names]
    iq = [model.idx_qs[model.getJointId(n)] for n in joint_names]
    return model.velocityLimit[iv], model.lowerPositionLimit[iq], model.upperPositionLimit[iq]


def _verdict(model, data, out, c, t, mapping) -> bool:
    """Pinocchio's own verdict on frame ``t`` of clip ``c``: every task within its tolerance, the
    joints within their limits."""
    x = pin.neutral(model)
    x[:7] = out.base_pose[c, t]
    for name, v in zip(out.joint_names, out.q[c, t]):
        x[model.idx_qs[model.getJointId(name)]] = v
    pin.forwardKinematics(model, data, x)
    M = [pin.updateFramePlacement(model, data, model.getFrameId(f)) for f in out.frames]
    K = len(mapping.feet)
    ok = all(np.linalg.norm(M[k].translation - out.target_feet[c, t, k, :3, 3]) <= mapping.foot_pos_tol
             and np.linalg.norm(pin.log3(out.target_feet[c, t, k, :3, :3].T @ M[k].rotation)) <= mapping.foot_rot_tol
             for k in range(K))
    ok &= all(np.linalg.norm(M[K + k].translation - out.target_positions[c, t, k]) <= f.pos_tol
              for k, f in enumerate(mapping.tasks))
    _, lo, hi = _limits(model, out.joint_names)
    return bool(ok and np.all(out.q[c, t] >= lo) and np.all(out.q[c, t] <= hi))


@pytest.fixture(scope="module")
def g1_clips():
    clips = [synthetic_clip(name, seconds=0.5)[0] for name in ("walk", "turn", "squat")]
    return retarget("g1", clips)


def test_every_step_between_frames_keeps_the_urdf_velocity_limits(g1_clips):
    out = g1_clips
    model, data = _model("g1")
    vmax, lo, hi = _limits(model, out.joint_names)
    assert np.all(np.isfinite(vmax)) and np.all(vmax > 0)
    mapping = load_mapping("g1")
    for c in range(out.q.shape[0]):
        T = int(out.valid[c].sum())
        q = out.q[c, :T]
        assert np.all(np.abs(np.diff(q, axis=0)) <= vmax / out.fps)
        assert np.all(q >= lo) and np.all(q <= hi)
        assert out.metrics[c]["velocity_violations"] == 0
        # the success flags are Pinocchio's verdict, re-checked here frame by frame
        assert [_verdict(model, data, out, c, t, mapping) for t in range(T)] == out.success[c, :T].tolist()
    assert out.success[out.valid].all()


def test_a_jump_in_the_clip_is_followed_within_the_limits_and_reported_unsolved():
    # a clip that teleports from standing to the bottom of a squat: no joint may follow at once
    walk, _ = synthetic_clip("squat", seconds=3.0)
    T = 12
    positions = np.concatenate([walk.positions[:6], walk.positions[45:45 + T - 6]])
    orientations = np.concatenate([walk.orientations[:6], walk.orientations[45:45 + T - 6]])
    clip = Motion("jump", positions, walk.joint_names, walk.fps, orientations, walk.parents)
    out = retarget("g1", clip, check_collisions=False)
    model, data = _model("g1")
    vmax, _, _ = _limits(model, out.joint_names)
    assert np.all(np.abs(np.diff(out.q[0], axis=0)) <= vmax / out.fps)
    assert out.metrics[0]["velocity_violations"] == 0
    mapping = load_mapping("g1")
    assert not out.success[0, 6], "the frame after the jump is out of reach inside the velocity box"
    assert out.success[0, :6].all()
    assert [_verdict(model, data, out, 0, t, mapping) for t in range(T)] == out.success[0].tolist()
    assert out.metrics[0]["fallback_frames"] >= 1
    # without the box the same clip jumps faster than the URDF allows
    free = retarget("g1", clip, velocity_limits=False, check_collisions=False)
    assert free.metrics[0]["velocity_violations"] > 0


def test_the_self_collision_metric_counts_a_frame_whose_arm_is_in_the_torso():
    import torch

    import batchik
    from batchik.retargeting import _Body, _ClipTargets, _metrics, _self_collision_task

    mapping = load_mapping("g1")
    robot = batchik.load_robot("g1", [f.frame for f in mapping.feet] + [f.frame for f in mapping.tasks],
                               floating_base=True, dtype=torch.float64)
    names = list(robot.joint_names)
    lo, hi = robot.limits64
    q = np.clip(np.zeros((3, robot.dof)), lo, hi)
    for joint, value in (("left_shoulder_roll_joint", -0.6), ("left_elbow_joint", 1.2)):
        q[1, names.index(joint)] = value  # frame 1: the left arm swung into the torso
    base = np.tile([0.0, 0.0, 0.8, 0.0, 0.0, 0.0, 1.0], (3, 1))
    # coal on that one pair of meshes, directly: frame 1 touches, frame 0 does not
    model = pin.buildModelFromXML(robot.urdf_xml, pin.JointModelFreeFlyer())
    from batchik.pinocchio_model import mesh_package_dirs

    geometry = pin.buildGeomFromUrdfString(model, robot.urdf_xml, pin.GeometryType.COLLISION,
                                           package_dirs=mesh_package_dirs(robot.urdf_path))
    geometry.addCollisionPair(pin.CollisionPair(geometry.getGeometryId("left_elbow_link_0"),
                                                geometry.getGeometryId("torso_link_0")))
    touching = []
    for t in range(2):
        x = pin.neutral(model)
        x[:7] = base[t]
        for n, v in zip(names, q[t]):
            x[model.idx_qs[model.getJointId(n)]] = v
        touching.append(pin.computeCollisions(model, model.createData(), geometry, geometry.createData(), x, True))
    assert touching == [False, True]
    body = _Body(robot)
    motion = Motion("hand-made", np.zeros((3, 1, 3)), ("pelvis",), 30.0)

    def count(rows):
        n = len(rows)
        tg = _ClipTargets(np.tile(np.eye(4), (n, len(mapping.feet), 1, 1)), np.zeros((n, len(mapping.tasks), 3)),
                          np.zeros((n, len(mapping.feet)), dtype=bool), None, None)
        return _metrics(body, robot, mapping, motion, tg, q[rows], base[rows], np.ones(n, dtype=bool),
                        _self_collision_task(robot, n))["self_collisions"]

    assert count([0, 1, 2]) == 1
    assert count([0, 2]) == 0


def test_the_lowest_point_of_the_geometry_is_its_lowest_vertex_or_surface_point():
    import coal
    import torch

    import batchik
    from batchik.collision.spheres import geometry_mesh
    from batchik.retargeting import _Body

    robot = batchik.load_robot("g1", ["left_ankle_roll_link", "right_rubber_hand"], floating_base=True,
                               dtype=torch.float64)
    body = _Body(robot)
    rng = np.random.default_rng(0)
    lo, hi = robot.limits64
    q = rng.uniform(lo, hi, size=(4, robot.dof))
    base = np.array([[0.1, -0.2, 0.7, *pin.Quaternion(pin.exp3(rng.normal(size=3))).coeffs()] for _ in range(4)])
    low = body.lowest_points(body.joint_placements(q, base))
    for t in range(4):
        x = body.configuration(q[t], base[t])
        pin.updateGeometryPlacements(body.model, body.data, body.geometry, body.geometry_data, x)
        meshes, primitives = np.inf, np.inf
        for k, g in enumerate(body.geometry.geometryObjects):
            M = body.geometry_data.oMg[k]
            z = (geometry_mesh(g)[0] @ M.rotation.T + M.translation)[:, 2].min()
            shape = g.geometry
            if isinstance(shape, coal.Sphere):  # the exact lowest point, and the covering mesh's a hair below
                exact = M.translation[2] - shape.radius
                assert z <= exact + 1e-12 and z > exact - 1e-3
                primitives = min(primitives, exact)
            elif isinstance(shape, coal.Cylinder):
                primitives = min(primitives, z)  # (the covering mesh's: at most a mm below the surface)
            else:  # a mesh: every vertex
                meshes = min(meshes, z)
        if meshes < primitives - 1e-3:
            assert abs(low[t] - meshes) < 1e-12
        assert low[t] <= meshes + 1e-12 and low[t] >= min(meshes, primitives) - 1e-12


def test_a_frame_the_refinement_leaves_behind_is_caught_up_inside_the_velocity_box():
    # G1's squat bends the waist to its pitch limit: the refinement stalls at the previous answer
    # while the wrists fall behind (33 mm past their 30 mm at frame 28 once), and the boxed
    # Gauss-Newton steps must catch up inside the box (smooth=0: the previous answer as the seed,
    # the case that stalls). The shipped mapping's arms (shoulders at the roll joints, elbows shifted
    # out) no longer stall there: the arms as they were mapped before, from the pitch joints
    from dataclasses import replace

    shipped = load_mapping("g1")
    mapping = replace(shipped, frames=tuple(
        replace(f, frame=f.frame.replace("shoulder_roll", "shoulder_pitch"), shift=(0.0, 0.0, 0.0))
        for f in shipped.frames))
    clip, _ = synthetic_clip("squat", seconds=2.0)
    # (and the refinement damped as a one-target solve is: the retargeting's own damping no longer stalls)
    out = retarget("g1", clip, mapping, check_collisions=False, smooth=0.0, init_damping=0.01, refine_iters=16)
    assert out.metrics[0]["fallback_frames"] >= 1, "the boxed steps were not exercised"
    model, data = _model("g1")
    vmax, _, _ = _limits(model, out.joint_names)
    T = int(out.valid[0].sum())
    assert np.all(np.abs(np.diff(out.q[0, :T], axis=0)) <= vmax / out.fps)
    assert [_verdict(model, data, out, 0, t, mapping) for t in range(T)] == [True] * T
