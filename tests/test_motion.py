"""Human motion sources (``batchik.motion``): the generated clips are what they claim (feet that stand do
not slide and touch the floor, segment lengths kept), the BVH reader follows the BVH conventions (a
hand-written file whose keypoints are worked out by hand) and gives back a clip written as BVH, and
the keypoint format round-trips; bad files get one clear line."""

from __future__ import annotations

import math

import numpy as np
import pytest

from batchik.errors import InputError, InputTypeError
from batchik.motion import CLIPS, SKELETON, Motion, load_motion, save_motion, synthetic_clip, write_bvh

pytest.importorskip("bvhio")


def _segment_lengths(m: Motion) -> np.ndarray:
    parents = np.array(m.parents)
    child = np.nonzero(parents >= 0)[0]
    return np.linalg.norm(m.positions[:, child] - m.positions[:, parents[child]], axis=-1)  # (T, J - 1)


@pytest.mark.parametrize("name", CLIPS)
def test_generated_clips_stand_on_the_floor_without_sliding(name):
    m, stance = synthetic_clip(name)
    assert m.positions.shape == (m.frames, len(SKELETON), 3) and stance.shape == (m.frames, 2)
    assert stance.any(axis=1).all()  # some foot always stands
    ankles = [m.index("left_ankle"), m.index("right_ankle")]
    sole = m.positions[:, ankles, 2] - 0.07
    assert sole.min() > -1e-9  # nothing below the floor
    assert np.abs(sole[stance]).max() < 1e-9  # a standing sole is on it
    for f, a in enumerate(ankles):
        both = stance[1:, f] & stance[:-1, f]
        slide = np.linalg.norm(m.positions[1:, a] - m.positions[:-1, a], axis=-1)[both]
        assert slide.size and slide.max() < 1e-9, (name, f)
    lengths = _segment_lengths(m)
    np.testing.assert_allclose(lengths, lengths[:1].repeat(m.frames, 0), atol=1e-12)  # rigid segments
    R = m.orientations
    np.testing.assert_allclose(np.linalg.norm(R, axis=-1), 1.0, atol=1e-12)


def test_the_walk_advances_and_the_turn_turns_a_quarter():
    walk, _ = synthetic_clip("walk")
    turn, _ = synthetic_clip("turn")
    assert walk.positions[-1, 0, 0] - walk.positions[0, 0, 0] > 2.0  # metres forward in 4 s
    assert abs(walk.positions[-1, 0, 1]) < 1e-9
    from scipy.spatial.transform import Rotation

    yaw = Rotation.from_quat(turn.orientations[[0, -1], 0]).as_euler("zyx")[:, 0]
    assert math.isclose(yaw[1] - yaw[0], math.pi / 2, abs_tol=1e-9)


_HAND_BVH = """HIERARCHY
ROOT hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT chest
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.04
0 100 0 0 0 0 0 0 0
0 100 0 90 0 0 0 0 0
0 100 0 90 90 0 0 0 0
"""


def test_the_bvh_reader_follows_the_bvh_conventions(tmp_path):
    """Channels in their order, intrinsic (R = Rz Rx Ry for ``Zrotation Xrotation Yrotation``), offsets in
    the parent's frame, y up -> z up by (x, y, z) -> (z, x, y), centimetres -> metres."""
    path = tmp_path / "hand.bvh"
    path.write_text(_HAND_BVH)
    m = load_motion(path, unit="cm")
    assert m.joint_names == ("hips", "chest") and m.parents == (-1, 0) and math.isclose(m.fps, 25.0)
    # frame 0: the chest 10 cm above the hips (file y) -> world z
    np.testing.assert_allclose(m.positions[0], [[0, 0, 1.0], [0, 0, 1.1]], atol=1e-12)
    # frame 1: Rz(90) turns the file's (0, 10, 0) into (-10, 0, 0): world (0, -0.1, 0) from the hips
    np.testing.assert_allclose(m.positions[1, 1] - m.positions[1, 0], [0, -0.1, 0], atol=1e-12)
    # frame 2: Rz(90) Rx(90) (intrinsic) turns it into (0, 0, 10) -> world (0.1, 0, 0); the extrinsic
    # reading (Rx Rz) would give (-10, 0, 0) -> (0, -0.1, 0)
    np.testing.assert_allclose(m.positions[2, 1] - m.positions[2, 0], [0.1, 0, 0], atol=1e-12)
    assert load_motion(path).positions[0, 1, 2] == pytest.approx(1.1)  # "auto": 110 units tall -> cm


@pytest.mark.parametrize("name", CLIPS)
def test_a_clip_written_as_bvh_reads_back(tmp_path, name):
    m, _ = synthetic_clip(name, seconds=1.0)
    path = write_bvh(name, tmp_path / f"{name}.bvh", seconds=1.0)
    back = load_motion(path)
    assert back.joint_names == m.joint_names and back.parents == m.parents and back.fps == pytest.approx(30.0)
    np.testing.assert_allclose(back.positions, m.positions, atol=1e-6)
    dots = np.abs(np.sum(back.orientations * m.orientations, axis=-1))  # q and -q are one rotation
    assert dots.min() > 1 - 1e-9


def test_the_keypoint_format_round_trips(tmp_path):
    m = load_motion("squat")
    back = load_motion(save_motion(m, tmp_path / "squat.npz"))
    np.testing.assert_array_equal(back.positions, m.positions)
    np.testing.assert_array_equal(back.orientations, m.orientations)
    assert back.joint_names == m.joint_names and back.parents == m.parents and back.fps == m.fps
    np.savez(tmp_path / "bare.npz", positions=m.positions, joint_names=np.asarray(m.joint_names), fps=30)
    bare = load_motion(tmp_path / "bare.npz")
    assert bare.orientations is None and bare.parents is None


def test_bad_motion_input_is_one_clear_line(tmp_path):
    m = load_motion("walk")
    cases = [
        (lambda: load_motion("jog"), "no file 'jog'; shipped clips: walk, turn, squat"),
        (lambda: load_motion(tmp_path / "x.txt"), "no file"),
        (lambda: Motion("x", np.zeros((4, 3)), ("a",), 30), r"positions: expected shape \(T, J, 3\)"),
        (lambda: Motion("x", np.zeros((4, 2, 3)), ("a",), 30), "joint_names: expected 2 names"),
        (lambda: Motion("x", np.zeros((4, 2, 3)), ("a", "a"), 30), "must be unique"),
        (lambda: Motion("x", np.zeros((4, 1, 3)), ("a",), 0), "fps: expected a frame rate > 0"),
        (lambda: Motion("x", np.full((4, 1, 3), np.nan), ("a",), 30), "positions: non-finite"),
        (lambda: Motion("x", np.zeros((4, 1, 3)), ("a",), 30, np.zeros((4, 1, 4))), "unit quaternions"),
        (lambda: m.index("left_hand"), "close names|not in"),
    ]
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    cases.append((lambda: load_motion(tmp_path / "bad.npz"), "not a readable .npz"))
    np.savez(tmp_path / "nokeys.npz", positions=m.positions)
    cases.append((lambda: load_motion(tmp_path / "nokeys.npz"), r"lacks \['joint_names', 'fps'\]"))
    (tmp_path / "bad.bvh").write_text("HIERARCHY\nROOT a\n{\n OFFSET 0 0\n")
    cases.append((lambda: load_motion(tmp_path / "bad.bvh"), "not a readable BVH"))
    (tmp_path / "x.csv").write_text("1,2")
    cases.append((lambda: load_motion(tmp_path / "x.csv"), "expected a .npz or .bvh"))
    for call, message in cases:
        with pytest.raises(InputError, match=message):
            call()
    with pytest.raises(InputTypeError, match="motion: expected a clip name"):
        load_motion(3)
