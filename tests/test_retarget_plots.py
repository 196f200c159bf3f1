"""Retargeting plots and the viewer's animation of a retargeted clip beside its human keypoints: each
figure shows the numbers of its data (read back from the drawn artists, against Pinocchio and the
URDF read here), and the animation's frames put the robot's meshes where an independent Pinocchio
model puts its links and the keypoints where the motion has them.

The results are built here (a few frames of chosen joints, base poses and contacts), not solved: what
is checked is the drawing, and a real retarget takes seconds."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

pytest.importorskip("matplotlib")

import batchik
from batchik import plots
from batchik.errors import InputError, InputTypeError
from batchik.motion import synthetic_clip
from batchik.retargeting import RetargetResult

from . import wholebody_reference as ref
from .conftest import robot

FEET = ("left_ankle_roll_link", "right_ankle_roll_link")
HANDS = ("left_rubber_hand", "right_rubber_hand")
STAND = (0.05, 0.06)  # [m] each foot's held target height


def _result(r: batchik.Robot, T: int = 6, short: int = 4) -> RetargetResult:
    """Two clips, ``walk`` (T frames) and ``squat`` (``short`` of them), on the floating G1; the joint
    columns in reverse order of the robot's (a plot must read them by name)."""
    gen = np.random.default_rng(3)
    C = 2
    names = tuple(reversed(r.joint_names))
    lo, hi = (np.array(x)[::-1] for x in r.limits64)
    q = lo + (hi - lo) * gen.uniform(0.2, 0.8, (C, T, len(names)))
    base = np.zeros((C, T, 7))
    base[..., :3] = gen.normal(0, 0.2, (C, T, 3)) + [0, 0, 0.7]
    quat = gen.normal(0, 1, (C, T, 4))
    base[..., 3:] = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    valid = np.ones((C, T), bool)
    valid[1, short:] = False
    contact = np.zeros((C, T, 2), bool)
    contact[:, :3, 0] = True  # the left foot stands first, the right one from frame 2
    contact[:, 2:, 1] = True
    contact[~valid] = False
    feet = np.tile(np.eye(4), (C, T, 2, 1, 1))
    feet[..., 0, 2, 3], feet[..., 1, 2, 3] = STAND
    pos_err = gen.uniform(1e-5, 1e-2, (C, T, 4))
    for a in (q, base, pos_err, feet):
        a[~valid] = np.nan
    metrics = [{"clip": name, "frames": int(valid[c].sum()), "success_rate": 1.0 - 0.25 * c,
                "foot_sliding_max": 0.001 * (c + 1), "foot_sliding_mean": 0.0005, "floor_penetration_max": 0.002 * c,
                "limit_violations": 0, "velocity_violations": c, "jitter": 10.0 + c,
                "tracking_error": {"left_wrist": 0.01, "right_wrist": 0.02}}
               for c, name in enumerate(("walk", "squat"))]
    return RetargetResult(q, base, valid.copy(), contact, valid, pos_err, feet, np.zeros((C, T, 2, 3)), metrics,
                          ("walk", "squat"), FEET + HANDS, names, FEET, 30.0)


@pytest.fixture(scope="module")
def g1():
    return robot("g1")


@pytest.fixture(scope="module")
def result(g1):
    return _result(g1)


def _urdf_limits(r: batchik.Robot) -> dict[str, tuple[float, float, float]]:
    """``{joint: (lower, upper, velocity)}`` read from the URDF text here."""
    out = {}
    for j in ET.fromstring(r.urdf_xml).iter("joint"):
        limit = j.find("limit")
        if limit is not None:
            out[j.get("name")] = tuple(float(limit.get(k)) for k in ("lower", "upper", "velocity"))
    return out


def _world_positions(r, result, c, frames):
    T = int(result.valid[c].sum())
    return ref.frame_poses(str(r.urdf_path), True, frames, result.joint_names, result.q[c, :T],
                           result.base_pose[c, :T])[..., :3, 3]  # (T, K, 3)


def _line(ax, label):
    lines = [ln for ln in ax.get_lines() if ln.get_label() == label]
    assert len(lines) == 1, [ln.get_label() for ln in ax.get_lines()]
    return lines[0]


def test_foot_contacts_draws_each_feet_height_above_its_standing_height_and_the_sliding(g1, result):
    fig = plots.foot_contacts(result, g1, clip="walk")
    ax_h, ax_s = fig.axes
    p = _world_positions(g1, result, 0, FEET)
    for k, name in enumerate(FEET):
        np.testing.assert_allclose(_line(ax_h, name).get_ydata(), p[:, k, 2] - STAND[k], atol=1e-9)
        both = result.contact[0, 1:, k] & result.contact[0, :-1, k]
        slide = np.linalg.norm(np.diff(p[:, k], axis=0), axis=-1)[both]
        np.testing.assert_allclose(_line(ax_s, name).get_ydata(), 1000 * slide, rtol=1e-9)
        np.testing.assert_allclose(_line(ax_s, name).get_xdata(), np.arange(1, 6)[both] / 30.0)
        spans = [a for a in ax_h.patches if a.get_gid() == f"contact:{name}"]
        assert len(spans) == 1  # one stance each: frames 0-2 and 2-5
        x0, x1 = spans[0].get_x(), spans[0].get_x() + spans[0].get_width()
        stance = np.nonzero(result.contact[0, :, k])[0] / 30.0
        assert x0 < stance.min() < stance.max() < x1 and x1 - x0 == pytest.approx(len(stance) / 30.0)
    floor = [ln for ln in ax_h.get_lines() if ln.get_gid() == "floor"]
    assert len(floor) == 1 and np.all(np.asarray(floor[0].get_ydata()) == 0)
    # the short clip: its own frames only
    short = plots.foot_contacts(result, "g1", clip=1)
    assert len(_line(short.axes[0], FEET[0]).get_ydata()) == 4


def test_joint_trajectories_draw_the_joints_their_urdf_limits_and_velocity_usage(g1, result):
    joints = ["left_knee_joint", "waist_yaw_joint", "right_elbow_joint"]
    fig = plots.joint_trajectories(result, g1, joints, clip=1)
    ax_q, ax_v = fig.axes
    urdf = _urdf_limits(g1)
    drawn = [ln for ln in ax_q.get_lines() if (ln.get_gid() or "").startswith("joint:")]
    assert [ln.get_label() for ln in drawn] == joints
    for name in joints:
        q = result.q[1, :4, result.joint_names.index(name)]
        np.testing.assert_array_equal(_line(ax_q, name).get_ydata(), q)
        lower, upper, velocity = urdf[name]
        limits = {ln.get_gid(): ln.get_ydata()[0] for ln in ax_q.get_lines()
                  if ln.get_gid().startswith(f"limit:{name}:")}
        assert limits == pytest.approx({f"limit:{name}:lower": lower, f"limit:{name}:upper": upper}, abs=1e-12)
        usage = [ln for ln in ax_v.get_lines() if ln.get_gid() == f"usage:{name}"][0]
        np.testing.assert_allclose(usage.get_ydata(), np.abs(np.diff(q)) * 30.0 / velocity, rtol=1e-12)
    assert [ln.get_ydata()[0] for ln in ax_v.get_lines() if ln.get_gid() == "velocity limit"] == [1.0]
    assert len(ax_q.get_lines()) == 3 * len(joints)  # each joint and its two limits, nothing else


def test_tracking_errors_box_per_task_frame_and_lines_over_time(result):
    fig = plots.tracking_errors(result)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_xticklabels()]
    assert labels == list(FEET) + [f"left_wrist ({HANDS[0]})", f"right_wrist ({HANDS[1]})"]
    medians = [ln.get_ydata()[0] for ln in ax.get_lines() if ln.get_color() == "C1"]  # boxplot's median lines
    expected = [np.median(result.pos_err[..., f][result.valid]) for f in range(4)]
    np.testing.assert_allclose(medians, expected, rtol=1e-12)
    one = plots.tracking_errors(result, clip="squat").axes[0]
    medians = [ln.get_ydata()[0] for ln in one.get_lines() if ln.get_color() == "C1"]
    np.testing.assert_allclose(medians, np.median(result.pos_err[1, :4], axis=0), rtol=1e-12)
    lines = plots.tracking_errors(result, clip=0, kind="lines").axes[0].get_lines()
    assert len(lines) == 4
    np.testing.assert_array_equal(lines[2].get_ydata(), result.pos_err[0, :, 2])


def test_retarget_summary_histograms_every_clips_metrics_from_results_dicts_and_the_saved_folder(result, tmp_path):
    pytest.importorskip("pyarrow")
    metrics = [dict(result.metrics[k % 2], jitter=float(k)) for k in range(7)]
    fig = plots.retarget_summary(metrics, bins=5)
    assert len(fig.axes) == 4
    for ax, (key, scale) in zip(fig.axes, (("foot_sliding_max", 1000), ("floor_penetration_max", 1000),
                                           ("jitter", 1), ("success_rate", 100))):
        heights = [p.get_height() for p in ax.patches]
        assert len(heights) == 5 and sum(heights) == 7
        values = np.array([m[key] for m in metrics]) * scale
        lo, hi = ax.patches[0].get_x(), ax.patches[-1].get_x() + ax.patches[-1].get_width()
        assert lo == pytest.approx(values.min()) and hi == pytest.approx(values.max())
    # frames-weighted: 6 frames at 100 % and 4 at 75 %
    assert "90.0% of frames" in plots.retarget_summary(result)._suptitle.get_text()
    folder = result.save(tmp_path / "out")
    saved = plots.retarget_summary(folder, bins=3)
    direct = plots.retarget_summary([result], bins=3)
    assert [p.get_height() for p in saved.axes[2].patches] == [p.get_height() for p in direct.axes[2].patches]
    assert json.loads((folder / "metrics.json").read_text())[1]["clip"] == "squat"
    # a table of one row per clip (a retargeting dataset's metrics), pyarrow or a dict of columns
    import pyarrow as pa

    table = pa.table({k: [m[k] for m in metrics] for k in metrics[0] if k != "tracking_error"})
    for data in (table, {k: table.column(k).to_numpy() for k in table.column_names}):
        drawn = plots.retarget_summary(data, bins=5)
        for ax, ref_ax in zip(drawn.axes, fig.axes):
            assert [p.get_height() for p in ax.patches] == [p.get_height() for p in ref_ax.patches]


def test_bad_input_names_the_argument(g1, result):
    def raises(kind, argument, call):
        with pytest.raises(kind) as info:
            call()
        assert info.value.argument == argument, str(info.value)

    raises(InputTypeError, "result", lambda: plots.foot_contacts(result.metrics, g1))
    raises(InputError, "clip", lambda: plots.foot_contacts(result, g1, clip=2))
    raises(InputError, "clip", lambda: plots.foot_contacts(result, g1, clip="turn"))
    raises(InputTypeError, "clip", lambda: plots.foot_contacts(result, g1, clip=1.0))
    raises(InputError, "robot", lambda: plots.foot_contacts(result, robot("talos"), clip=0))
    raises(InputError, "robot", lambda: plots.foot_contacts(result, batchik.load_robot("g1", floating_base=False)))
    raises(InputTypeError, "robot", lambda: plots.joint_trajectories(result, None, "waist_yaw_joint"))
    raises(InputError, "joints", lambda: plots.joint_trajectories(result, g1, ["left_knee"]))
    raises(InputTypeError, "joints", lambda: plots.joint_trajectories(result, g1, []))
    raises(InputError, "kind", lambda: plots.tracking_errors(result, kind="violin"))
    raises(InputError, "clip", lambda: plots.tracking_errors(result, kind="lines"))
    raises(InputTypeError, "data", lambda: plots.retarget_summary([]))
    raises(InputError, "data", lambda: plots.retarget_summary([{"clip": "x", "jitter": 1.0}]))
    raises(InputError, "data", lambda: plots.retarget_summary("/nonexistent/folder"))
    raises(InputError, "data", lambda: plots.retarget_summary({"jitter": np.zeros(0)}))
    raises(InputError, "bins", lambda: plots.retarget_summary(result, bins=0))


# ----- the viewer -----------------------------------------------------------------------------
def _animation(page: str) -> dict[str, dict[str, list]]:
    """``{node path: {track: [value per frame]}}`` of the meshcat animation embedded in a static page."""
    import base64
    import re

    import umsgpack

    for blob in re.findall(r'base64,([A-Za-z0-9+/=]+)"', page):
        cmd = umsgpack.unpackb(base64.b64decode(blob))
        if cmd.get("type") == "set_animation":
            out = {}
            for a in cmd["animations"]:
                tracks = {t["name"]: [k["value"] for k in sorted(t["keys"], key=lambda k: k["time"])]
                          for t in a["clip"]["tracks"]}
                out[a["path"].removeprefix("/meshcat/")] = tracks
            return out
    raise AssertionError("no animation in the page")


def _last_transforms(page: str) -> dict[str, np.ndarray]:
    """``{node path: (4, 4)}`` the last ``set_transform`` of each node in a static page."""
    import base64
    import re

    import umsgpack

    out = {}
    for blob in re.findall(r'base64,([A-Za-z0-9+/=]+)"', page):
        cmd = umsgpack.unpackb(base64.b64decode(blob))
        if cmd.get("type") == "set_transform":
            out[cmd["path"].removeprefix("/meshcat/")] = np.array(cmd["matrix"]).reshape(4, 4).T
    return out


def _matrix(position, quaternion) -> np.ndarray:
    import pinocchio as pin

    T = np.eye(4)
    T[:3, :3] = pin.Quaternion(quaternion[3], *quaternion[:3]).matrix()  # three.js: [x, y, z, w]
    T[:3, 3] = position
    return T


@pytest.fixture(scope="module")
def animated(g1, result):
    pytest.importorskip("meshcat")
    from batchik import viz

    motion = synthetic_clip("walk", seconds=0.2)[0]  # 6 frames at 30 fps: the result's clip "walk"
    assert motion.frames == 6
    with viz.view_retarget(g1, result, motion, offset=0.9, fps=10) as v:
        yield v, motion, v.static_html()


def test_the_animation_moves_the_robot_to_each_q_and_the_keypoints_to_the_motions_positions(g1, result, animated):
    from batchik import viz

    v, motion, page = animated
    tracks = _animation(page)
    gm = viz.visual_model(g1)  # the meshes' names name the nodes
    model = g1.oracle.model
    links = sorted({model.frames[g.parentFrame].name for g in gm.geometryObjects})
    poses = ref.frame_poses(str(g1.urdf_path), True, links, result.joint_names, result.q[0], result.base_pose[0])
    checked = 0
    for g in gm.geometryObjects:
        if not np.allclose(g.meshScale, 1.0):  # a mirrored mesh's scale rides in meshcat's transform
            continue
        track = tracks[f"batchik/robots/0/visuals/{g.name}"]
        fMg = model.frames[g.parentFrame].placement.inverse() * g.placement
        link = links.index(model.frames[g.parentFrame].name)
        assert len(track[".position"]) == 6
        for k in (0, 3, 5):
            expected = poses[k, link] @ fMg.homogeneous
            np.testing.assert_allclose(_matrix(track[".position"][k], track[".quaternion"][k]), expected, atol=1e-6)
        checked += 1
    assert checked > 20
    offset = np.array([0.0, 0.9, 0.0])
    for j in range(len(motion.joint_names)):
        np.testing.assert_allclose(tracks[f"batchik/keypoints/points/{j}"][".position"],
                                   motion.positions[:, j] + offset, atol=1e-9)
    j = motion.index("left_knee")  # a segment: between the knee and its parent, the hip, as long as they are apart
    a = motion.parents[j]
    seg = tracks[f"batchik/keypoints/segments/{j}"]
    for k in range(6):
        pj, pa = motion.positions[k, j] + offset, motion.positions[k, a] + offset
        M = _matrix(seg[".position"][k], seg[".quaternion"][k])
        np.testing.assert_allclose(M[:3, 3], (pj + pa) / 2, atol=1e-9)
        np.testing.assert_allclose(M[:3, 1] * seg[".scale"][k][1], pa - pj, atol=1e-9)  # the cylinder's y axis
    static = _last_transforms(page)[f"batchik/keypoints/segments/{j}"]  # the scene before it plays: frame 0
    pj, pa = motion.positions[0, j] + offset, motion.positions[0, a] + offset
    np.testing.assert_allclose(static[:3, 3], (pj + pa) / 2, atol=1e-9)
    np.testing.assert_allclose(static[:3, 1], pa - pj, atol=1e-9)
    roots = [j for j, p in enumerate(motion.parents) if p < 0]
    assert not any(f"batchik/keypoints/segments/{j}" in tracks for j in roots)
    np.testing.assert_allclose(v.keypoint_positions, motion.positions[0] + offset)
    np.testing.assert_allclose(v.base_poses[0, :3], result.base_pose[0, 0, :3])
    assert math.isclose(len(tracks["batchik/keypoints/points/0"][".position"]), 6)


def test_viewer_animation_bad_input_names_the_argument(g1, result, animated):
    from batchik import viz

    v, motion, _ = animated
    q = result.q[0][:, [result.joint_names.index(n) for n in g1.joint_names]]

    def raises(kind, argument, call):
        with pytest.raises(kind) as info:
            call()
        assert info.value.argument == argument, str(info.value)

    raises(InputError, "keypoints", lambda: v.animate(q, base_path=result.base_pose[0], keypoints=motion.positions[:5]))
    raises(InputError, "keypoints", lambda: v.animate(q, base_path=result.base_pose[0], keypoints=motion.positions[0]))
    raises(InputError, "parents", lambda: v.show_keypoints(motion.positions[0], parents=[0] * 19))
    raises(InputError, "positions", lambda: v.show_keypoints(np.full((3, 3), np.nan)))
    raises(InputError, "motion", lambda: viz.view_retarget(g1, result, synthetic_clip("walk", seconds=0.5)[0]))
    raises(InputError, "clip", lambda: viz.view_retarget(g1, result, synthetic_clip("turn", seconds=0.2)[0]))
    raises(InputTypeError, "result", lambda: viz.view_retarget(g1, result.metrics, motion))
    raises(InputError, "offset", lambda: viz.view_retarget(g1, result, motion, offset=(1.0, 2.0)))
    raises(InputError, "robot", lambda: viz.view_retarget(robot("talos"), result, motion))
    # the keypoints alone, then animated with the parents drawn before
    v.show_keypoints(torch.tensor(motion.positions[0]), motion.parents)
    v.animate(q, base_path=result.base_pose[0], keypoints=motion.positions)
    assert "batchik/keypoints/segments/1" in _animation(v.static_html())
