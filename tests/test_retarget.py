"""Motion retargeting (``batchik.retargeting``): every frame's answer checked by an independent Pinocchio
model built here from the URDF text (a free flyer, the frames' placements), against the targets the
mapping states, and the clip's quality (standing feet still, nothing under the floor, limits kept)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from batchik.errors import InputError
from batchik.motion import synthetic_clip
from batchik.retargeting import load_mapping, retarget

pytest.importorskip("yaml")


def _independent(robot_name: str):
    import batchik

    robot = batchik.load_robot(robot_name)
    model = pin.buildModelFromXML(robot.urdf_xml, pin.JointModelFreeFlyer())
    return robot, model, model.createData()


def _placements(model, data, joint_names, q, base, frames):
    x = pin.neutral(model)
    x[:7] = base
    for name, v in zip(joint_names, q):
        x[model.idx_qs[model.getJointId(name)]] = v
    pin.forwardKinematics(model, data, x)
    return [pin.updateFramePlacement(model, data, model.getFrameId(f)) for f in frames]


@pytest.fixture(scope="module")
def g1_walk():
    clip, stance = synthetic_clip("walk", seconds=1.5)
    return clip, stance, retarget("g1", [clip, synthetic_clip("turn", seconds=2.0)[0]])


def test_every_frame_meets_the_mappings_tolerances_checked_independently(g1_walk):
    clip, _, out = g1_walk
    mapping = load_mapping("g1")
    robot, model, data = _independent("g1")
    assert out.success[out.valid].all()
    assert set(out.joint_names) == set(robot.joint_names)
    lo, hi = (dict(zip(robot.joint_names, x)) for x in robot.limits64)
    lo, hi = (np.array([d[n] for n in out.joint_names]) for d in (lo, hi))
    checked = 0
    for c in range(out.q.shape[0]):
        for t in np.nonzero(out.valid[c])[0]:
            q, base = out.q[c, t], out.base_pose[c, t]
            assert np.all(q >= lo) and np.all(q <= hi)
            M = _placements(model, data, out.joint_names, q, base, out.frames)
            K = len(mapping.feet)
            # every task's error, measured here, within its tolerance and equal to the one reported
            for k, f in enumerate(mapping.feet):
                err = np.linalg.norm(M[k].translation - out.target_feet[c, t, k, :3, 3])
                assert err <= mapping.foot_pos_tol and abs(err - out.pos_err[c, t, k]) < 1e-9
                R_err = pin.log3(out.target_feet[c, t, k, :3, :3].T @ M[k].rotation)
                assert np.linalg.norm(R_err) <= mapping.foot_rot_tol
            for k, f in enumerate(mapping.tasks):
                err = np.linalg.norm(M[K + k].translation - out.target_positions[c, t, k])
                assert err <= f.pos_tol and abs(err - out.pos_err[c, t, K + k]) < 1e-9
            checked += 1
    assert checked == out.valid.sum()


def test_standing_feet_do_not_slide_and_nothing_crosses_the_floor(g1_walk):
    clip, stance, out = g1_walk
    robot, model, data = _independent("g1")
    feet = [f.frame for f in load_mapping("g1").feet]
    for c, metrics in enumerate(out.metrics):
        T = int(out.valid[c].sum())
        assert metrics["foot_sliding_max"] < 5e-3, metrics
        assert metrics["floor_penetration_max"] < 2e-3, metrics
        assert metrics["velocity_violations"] == 0 and metrics["limit_violations"] == 0
        # the independent model: a foot held in contact moves less than 5 mm between frames
        pos = np.array([[m.translation for m in _placements(model, data, out.joint_names, out.q[c, t],
                                                            out.base_pose[c, t], feet)] for t in range(T)])
        for k in range(len(feet)):
            both = out.contact[c, 1:T, k] & out.contact[c, : T - 1, k]
            assert both.any()
            assert np.linalg.norm(np.diff(pos[:, k], axis=0), axis=-1)[both].max() < 5e-3
    # the walk's detected contacts follow the clip's own stance (every frame where one foot stands alone)
    alone = stance.sum(axis=1) == 1
    assert (out.contact[0, : len(stance)][alone] == stance[alone]).mean() > 0.9


def test_bad_mappings_are_one_clear_line(tmp_path):
    cases = [({"robot": "g1", "feet": [], "frames": [], "oops": 1}, "unknown keys"),
             ({"robot": "g1", "feet": [], "frames": [{"keypoint": "a"}]}, r"frames\[0\] lacks 'frame'"),
             ({"robot": "g1", "feet": [], "frames": [], "scale": -1}, "scale"),
             ({"robot": "g1", "frames": []}, "lacks 'feet'")]
    for mapping, message in cases:
        with pytest.raises(InputError, match=message):
            load_mapping(mapping)
    (tmp_path / "m.yaml").write_text("robot: [g1\n")
    with pytest.raises(InputError, match="not valid YAML"):
        load_mapping(tmp_path / "m.yaml")
    with pytest.raises(InputError, match="no file"):
        load_mapping("nao")
    with pytest.raises(InputError, match="no shipped mapping"):
        retarget("panda", "walk")
    assert math.isfinite(load_mapping("talos").foot_pos_tol)


def test_the_cli_writes_one_row_per_frame_with_the_names_in_the_metadata(tmp_path, capsys):
    import json

    import pyarrow.parquet as pq

    from batchik import cli

    clip = tmp_path / "squat.npz"
    from batchik.motion import save_motion

    save_motion(synthetic_clip("squat", seconds=0.5)[0], clip)
    assert cli.main(["retarget", "--robot", "g1", "--motion", str(clip), "--out", str(tmp_path / "out")]) == 0
    assert "100.00% of frames within the mapping's tolerances" in capsys.readouterr().out
    table = pq.read_table(tmp_path / "out" / "data" / "shard-00000.parquet")  # the dataset layout
    meta = {k.decode(): json.loads(v) for k, v in table.schema.metadata.items()}
    assert table.num_rows == 15 and table.column("frame").to_pylist() == list(range(15))
    assert len(table.column("q")[0]) == len(meta["batchik.joint_names"]) == 29
    assert len(table.column("contact")[0]) == len(meta["batchik.contact_frames"]) == 2
    assert all(table.column("success").to_pylist())
    metrics = pq.read_table(tmp_path / "out" / "metrics" / "shard-00000.parquet").to_pylist()
    assert metrics[0]["clip"] == "squat" and metrics[0]["frames"] == 15
    assert cli.main(["retarget", "--robot", "g1", "--motion", "jog", "--out", str(tmp_path / "o2")]) == 2
    assert "'jog' is no shipped clip" in capsys.readouterr().err


def test_the_smoothing_seed_lowers_jitter_at_equal_success():
    # the squat, retarget from the previous answer (smooth=0) and from the motion carried on: the
    # LM stops near its seed, so the seed decides how the answers wander inside the tolerances
    clip, _ = synthetic_clip("squat", seconds=3.0)
    plain = retarget("g1", clip, check_collisions=False, smooth=0.0)
    smooth = retarget("g1", clip, check_collisions=False, smooth=0.7)
    for out in (plain, smooth):
        assert out.success[out.valid].all()
        assert out.metrics[0]["velocity_violations"] == 0
    # (jitter measured here from the joint angles: mean |q''|)
    jitter = [np.abs(np.diff(out.q[0], n=2, axis=0)).mean() * out.fps**2 for out in (plain, smooth)]
    assert jitter[1] < 0.5 * jitter[0]
    assert jitter[1] == pytest.approx(smooth.metrics[0]["jitter"])


def test_the_metrics_collision_pool_gives_the_oracles_verdict():
    """``self_collisions`` counts answers through Pinocchio's pool of broad-phase managers: on G1
    configurations of which about half touch themselves, the verdicts are the oracle's, one by one."""
    import torch

    from batchik.retargeting import _POOL_MIN, _colliding, _loaded_robot, _self_collision_task, _solver_variables64

    mapping = load_mapping("g1")
    robot = _loaded_robot("g1", tuple(f.frame for f in (*mapping.feet, *mapping.tasks)), torch.float64, None, None)
    g = torch.Generator().manual_seed(3)
    n = max(_POOL_MIN, 160)
    q = (0.5 * robot.sample(n, generator=g)).double().numpy()
    base = np.tile([0.1, -0.2, 0.8, 0.0, 0.0, math.sin(0.3), math.cos(0.3)], (n, 1))
    free, _ = robot.solver_robot.oracle.collisions(_solver_variables64(q, base), _self_collision_task(robot, n))
    got = _colliding(robot, q, base)
    assert 0.2 < got.mean() < 0.8
    np.testing.assert_array_equal(got, ~free)
