"""Retargeting's centre-of-mass option (``retarget(com=margin)``): where both source feet stand, the
CoM's ground projection at least ``margin`` inside the support polygon of the two soles, solved as part
of each frame's problem and judged in float64. Checked here on short slices of the shipped clips
against an independent reference: ``pinocchio.centerOfMass`` on a model built from the URDF file
(tests/wholebody_reference.py), the soles from the URDF's text (G1: the bottom points of its four
foot contact spheres; Talos: 0.20 x 0.10 m centred on its sole frames, batchik's default), their
convex hull by scipy. No frame claimed ``success`` may have its CoM elsewhere."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial import ConvexHull

from batchik.errors import InputError, InputTypeError
from batchik.motion import synthetic_clip
from batchik.retargeting import retarget

from . import wholebody_reference as ref

pytest.importorskip("yaml")

TOL = 1e-4  # [m] the option's tolerance past the margin (retargeting._COM_TOL)


def _piece(name: str, start: int, stop: int):
    clip, _ = synthetic_clip(name)
    return replace(clip, name=f"{name}_{start}", positions=clip.positions[start:stop],
                   orientations=clip.orientations[start:stop])


def _sole_points(urdf_xml: str, link: str) -> np.ndarray:
    """``(K, 3)`` the sole's points in ``link``'s axes: the bottoms of its collision spheres where it
    has only spheres (G1), else a 0.20 x 0.10 m rectangle centred on the frame (Talos's sole links
    carry no collision geometry)."""
    for node in ET.fromstring(urdf_xml).iter("link"):
        if node.get("name") != link:
            continue
        cols = node.findall("collision")
        if cols and all(c.find("geometry/sphere") is not None for c in cols):
            pts = []
            for c in cols:
                xyz = [float(v) for v in c.find("origin").get("xyz").split()]
                pts.append([xyz[0], xyz[1], xyz[2] - float(c.find("geometry/sphere").get("radius"))])
            return np.array(pts)
    return np.array([[0.1, 0.05, 0.0], [-0.1, 0.05, 0.0], [-0.1, -0.05, 0.0], [0.1, -0.05, 0.0]])


def _com_distance(urdf_path, urdf_xml, feet, joint_names, q, base) -> np.ndarray:
    """``(T,)`` signed distance [m] of the CoM's ground projection to the hull of the soles (negative
    inside), the CoM by ``pinocchio.centerOfMass`` on the reference model."""
    model = ref.reference_model(urdf_path, True)
    data = model.createData()
    M = ref.frame_poses(urdf_path, True, feet, joint_names, q, base)  # (T, 2, 4, 4)
    soles = [_sole_points(urdf_xml, f) for f in feet]
    out = np.empty(len(q))
    for t in range(len(q)):
        c = pin.centerOfMass(model, data, ref.to_pinocchio_q(model, joint_names, q[t], base[t]))
        pts = np.concatenate([M[t, k, :3, 3] + soles[k] @ M[t, k, :3, :3].T for k in range(len(feet))])[:, :2]
        hull = ConvexHull(pts)
        inside = hull.equations[:, :2] @ c[:2] + hull.equations[:, 2]  # (E,) outward line distances
        if inside.max() <= 0:
            out[t] = inside.max()
        else:  # outside: the distance to the nearest edge
            v = pts[hull.vertices]
            a, b = v, np.roll(v, -1, axis=0)
            s = np.clip(((c[:2] - a) * (b - a)).sum(1) / ((b - a) ** 2).sum(1), 0, 1)
            out[t] = np.linalg.norm(a + s[:, None] * (b - a) - c[:2], axis=1).min()
    return out


def _check(robot_name: str, piece, margin: float):
    """The slice ``piece`` retargeted with ``com=margin`` (deep enough to bind: without the option the
    slice has standing frames outside it), every claim checked against the reference."""
    import batchik

    out = retarget(robot_name, [piece], com=margin, check_collisions=False)
    robot = batchik.load_robot(robot_name, floating_base=True)
    q, base, ok = out.q[0], out.base_pose[0], out.success[0]
    both = out.contact[0].all(-1)
    d = _com_distance(robot.urdf_path, robot.urdf_xml, out.contact_frames, out.joint_names, q, base)
    met = both & (d <= -margin + TOL + 1e-9)
    assert both.sum() >= 4
    false = np.nonzero(ok & both & ~met)[0]
    assert not false.size, f"success claimed with the CoM outside at frames {false}"
    m = out.metrics[0]
    assert m["com_frames"] == both.sum() and m["com_met"] == met.sum()
    outside = np.maximum(0.0, d[both] + margin)
    np.testing.assert_allclose(m["com_outside_max"], outside.max(), atol=1e-9)
    assert ok.all() and met[both].all()  # (these slices are all solvable: the option reaches every frame)
    # the option did the work: the same slice without it has standing frames outside the margin
    free = retarget(robot_name, [piece], check_collisions=False)
    d_free = _com_distance(robot.urdf_path, robot.urdf_xml, free.contact_frames, free.joint_names, free.q[0],
                           free.base_pose[0])
    assert (free.contact[0].all(-1) & (d_free > -margin + TOL)).any()
    return out


def test_retarget_com_g1_walk_double_support_no_false_claims():
    # the walk's first 8 frames: both feet down at 0-3, the CoM 5.4 cm inside the soles' hull at frame 0
    # without the option
    out = _check("g1", _piece("walk", 0, 8), 0.06)
    assert out.metrics[0]["foot_sliding_max"] <= 1.5e-3 and out.metrics[0]["velocity_violations"] == 0


def test_retarget_com_talos_squat_no_false_claims():
    # the squat's first 6 frames: both feet down throughout, the CoM 8.2-8.8 cm inside without the option
    # (the refinement inside the velocity box)
    out = _check("talos", _piece("squat", 0, 6), 0.09)
    assert out.metrics[0]["velocity_violations"] == 0


def test_retarget_com_bad_input_is_refused_clearly():
    clip = _piece("squat", 0, 2)
    with pytest.raises(InputError, match="com") as e:
        retarget("g1", clip, com=-0.01)
    assert e.value.argument == "com"
    with pytest.raises(InputTypeError) as e:
        retarget("g1", clip, com="deep")
    assert e.value.argument == "com"
    with pytest.raises(InputError, match="self_collision") as e:
        retarget("g1", clip, com=True, self_collision=True)
    assert e.value.argument == "com"


def test_a_sole_of_contact_spheres_is_their_bottom_points():
    # G1's feet carry four 5 mm spheres, 12 cm ahead of the ankle and 5 cm behind it: the default
    # rectangle centred on the frame (+-10 cm) put its support polygon's front 2 cm short
    from types import SimpleNamespace

    from batchik.tasks.com import sole_corners

    urdf = """<robot name="r"><link name="foot">
      <collision><origin xyz="-0.05 0.025 -0.03"/><geometry><sphere radius="0.005"/></geometry></collision>
      <collision><origin xyz="-0.05 -0.025 -0.03"/><geometry><sphere radius="0.005"/></geometry></collision>
      <collision><origin xyz="0.12 0.03 -0.03"/><geometry><sphere radius="0.005"/></geometry></collision>
      <collision><origin xyz="0.12 -0.03 -0.03"/><geometry><sphere radius="0.005"/></geometry></collision>
      <collision><origin xyz="0.0 0.0 0.05"/><geometry><sphere radius="0.02"/></geometry></collision>
      </link></robot>"""
    np.testing.assert_allclose(sole_corners(SimpleNamespace(urdf_xml=urdf), "foot"),
                               [[-0.05, 0.025, -0.035], [-0.05, -0.025, -0.035], [0.12, 0.03, -0.035],
                                [0.12, -0.03, -0.035]])


def test_the_cli_passes_the_com_on_and_refuses_a_bad_margin_in_one_line(tmp_path, capsys, monkeypatch):
    from batchik import cli
    from batchik.datasets import retarget as datasets

    asked = []

    def record(*args, **kwargs):  # (the dataset's run itself is tests/test_retarget_dataset.py's)
        asked.append(kwargs.get("com", "absent"))
        raise InputError("out: stopped here", argument="out")

    monkeypatch.setattr(datasets, "retarget_dataset", record)
    argv = ["retarget", "--robot", "g1", "--motion", "walk", "--out", str(tmp_path / "d"), "--progress", "none"]
    for extra in ([], ["--com"], ["--com", "0.03"]):
        assert cli.main(argv + extra) == 2
    assert asked == ["absent", True, 0.03]
    capsys.readouterr()
    assert cli.main(argv + ["--com", "-0.01"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--com" in err and "expected a margin" in err, err
    assert len(asked) == 3
