"""Input files and argument errors found in the field: world JSON files, .npy files, URDF and xacro
files, free axes. Each bad input is one InputError / URDFError naming the argument, and one line
on the command line."""

from __future__ import annotations

import json
import os
import threading

import numpy as np
import pytest
import torch

import batchik
from batchik.checks import check_poses
from batchik.collision import world as world_module
from batchik.collision.world import MAX_WORLD_EXTENT, MAX_WORLD_OBSTACLES, World, check_world
from batchik.errors import InputError, InputTypeError, URDFError
from batchik.io import load_npy

from .conftest import run_cli_cases

ARM = """<?xml version="1.0"?>
<robot name="arm">
  <link name="base"/><link name="l1"/><link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="{origin}"/><axis xyz="{axis}"/><limit {limit}/></joint>
  <joint name="j2" type="fixed"><parent link="l1"/><child link="tip"/><origin xyz="0 0 0.2"/></joint>
</robot>
"""
LIMIT = 'lower="-1" upper="1" effort="1" velocity="1"'


def arm(origin="0 0 0.1", axis="0 1 0", limit=LIMIT) -> str:
    return ARM.format(origin=origin, axis=axis, limit=limit)


def in_thread(fn, timeout=20.0):
    """``fn()``'s exception (or None) from a daemon thread, failing the test if it blocks (a FIFO
    opened for reading waits for a writer forever)."""
    out = {}

    def run():
        try:
            fn()
            out["exc"] = None
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            out["exc"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    assert "exc" in out, f"blocked for over {timeout} s"
    return out["exc"]


# --- worlds -------------------------------------------------------------------------------------


def test_world_numbers_beyond_float64_are_one_input_error(tmp_path):
    f = tmp_path / "w.json"
    f.write_text('{"spheres": [{"center": [1' + "0" * 400 + ', 0, 0], "radius": 0.1}]}')
    with pytest.raises(InputError, match=r"^world: spheres\[0\]\.center: expected finite numbers .*reads as inf"):
        check_world("world", f)
    f.write_text('{"spheres": [{"center": [0, 0, 0], "radius": 1' + "0" * 5000 + "}]}")  # past int()'s digit limit
    with pytest.raises(InputError, match=r"^world: spheres\[0\]\.radius: expected a finite number"):
        check_world("world", f)
    with pytest.raises(InputError, match=r"spheres\[0\]\.center: expected finite numbers"):
        World.from_dict({"spheres": [{"center": [10**400, 0, 0], "radius": 0.1}]})
    with pytest.raises(InputError, match=r"capsules\[0\]\.length: expected a finite number"):
        World.from_dict({"capsules": [{"pose": [0, 0, 0, 0, 0, 0, 1], "radius": 0.1, "length": -(10**400)}]})


def test_a_deeply_nested_world_is_one_input_error(tmp_path):
    f = tmp_path / "deep.json"
    f.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(InputError, match="^world: .*deep.json' nests lists or objects too deeply"):
        check_world("world", f)
    deep: list = []
    for _ in range(5000):
        deep = [deep]
    with pytest.raises(InputTypeError, match=r"spheres\[0\]\.center: expected a list of 3 numbers .*nested list"):
        World.from_dict({"spheres": [{"center": deep, "radius": 0.1}]})


def test_a_world_path_must_be_a_small_regular_file(tmp_path, monkeypatch):
    fifo = tmp_path / "w.fifo"
    os.mkfifo(fifo)
    exc = in_thread(lambda: check_world("world", fifo))
    assert isinstance(exc, InputError) and str(exc).startswith("world: ")
    assert "is a FIFO (named pipe), not a regular file" in str(exc)
    if os.path.exists("/dev/zero"):
        exc = in_thread(lambda: check_world("world", "/dev/zero"))
        assert isinstance(exc, InputError) and "'/dev/zero' is a character device" in str(exc)
    with pytest.raises(InputError, match="^world: no file .*: it is a directory"):
        check_world("world", tmp_path)
    f = tmp_path / "w.json"
    f.write_text(json.dumps({"spheres": [{"center": [1, 0, 0], "radius": 0.1}] * 20}))
    assert check_world("world", f).n_spheres == 20
    assert world_module.MAX_WORLD_FILE_BYTES == 64 << 20
    monkeypatch.setattr(world_module, "MAX_WORLD_FILE_BYTES", 100)
    with pytest.raises(InputError, match=r"^world: .*w.json' holds \d+ bytes, over the 100 bytes a world JSON file"):
        check_world("world", f)


def test_absurd_world_sizes_are_refused_before_coal_sees_them():
    assert MAX_WORLD_EXTENT == 1e4
    at_bound = World.from_dict({"spheres": [{"center": [1e4, -1e4, 0], "radius": 1e4}],
                                "boxes": [{"pose": [0, 0, -1e4, 0, 0, 0, 1], "size": [1e4, 1e4, 0.1]}]})
    assert at_bound.n_spheres == 1 and at_bound.n_boxes == 1
    cases = [
        ({"spheres": [{"center": [2, 0, 0], "radius": 1e308}]}, r"spheres\[0\]\.radius: expected a number <= 10000"),
        ({"spheres": [{"center": [0, 0, 2e4], "radius": 1}]}, r"spheres\[0\]\.center: expected coordinates within"),
        ({"boxes": [{"pose": [0, 0, 0, 0, 0, 0, 1], "size": [1, 1e5, 1]}]}, r"boxes\[0\]\.size: expected edge lengths"),
        ({"capsules": [{"pose": [-1e6, 0, 0, 0, 0, 0, 1], "radius": 0.1, "length": 1}]},
         r"capsules\[0\]\.pose: expected coordinates within \+-10000 m"),
        ({"capsules": [{"pose": [0, 0, 0, 0, 0, 0, 1], "radius": 0.1, "length": 1e5}]},
         r"capsules\[0\]\.length: expected a number <= 10000"),
    ]
    for spec, pattern in cases:
        with pytest.raises(InputError, match="^world: " + pattern):
            World.from_dict(spec)
    with pytest.raises(InputError, match=r"^sphere_radii: sizes within \+-10000 m are wanted .*1e\+308"):
        World(sphere_centers=[[2, 0, 0]], sphere_radii=[1e308])
    with pytest.raises(InputError, match=r"^box_poses: coordinates within \+-10000 m"):
        World(box_poses=[[0, 3e4, 0, 0, 0, 0, 1]], box_sizes=[[1, 1, 1]])
    with pytest.raises(InputError, match=r"^capsule_lengths: sizes within"):
        World(capsule_poses=[[0, 0, 0, 0, 0, 0, 1]], capsule_radii=[0.1], capsule_lengths=[2e4])


def test_world_messages_name_a_box_a_box():
    with pytest.raises(InputError, match=r"boxes\[0\]: missing key 'size' \(a box has 'pose', 'size'\)"):
        World.from_dict({"boxes": [{"pose": [0, 0, 0, 0, 0, 0, 1]}]})
    with pytest.raises(InputError, match=r"capsules\[0\]: missing key 'length' \(a capsule has"):
        World.from_dict({"capsules": [{"pose": [0, 0, 0, 0, 0, 0, 1], "radius": 0.1}]})
    with pytest.raises(InputError, match="^box_sizes: missing; boxes need box_poses, box_sizes"):
        World(box_poses=[[0, 0, 0, 0, 0, 0, 1]])


def test_a_world_row_holds_at_most_max_world_obstacles(monkeypatch):
    assert MAX_WORLD_OBSTACLES == 1000
    n = MAX_WORLD_OBSTACLES
    centers = np.stack([np.linspace(2, 3, n + 1), np.zeros(n + 1), np.zeros(n + 1)], axis=1)
    assert World(sphere_centers=centers[:n], sphere_radii=np.full(n, 0.01)).n_spheres == n
    with pytest.raises(InputError, match=r"^world: holds 1001 obstacles, over the 1000 a row may hold"):
        World(sphere_centers=centers, sphere_radii=np.full(n + 1, 0.01))
    with pytest.raises(InputError, match=r"^world: holds 1001 obstacles"):  # the kinds together
        World(sphere_centers=centers[:n], sphere_radii=np.full(n, 0.01),
              box_poses=[[2, 0, 0, 0, 0, 0, 1]], box_sizes=[[0.1, 0.1, 0.1]])
    many = {"spheres": [{"center": [2, 0, 0], "radius": 0.1}] * 200_000}  # refused before it is parsed
    with pytest.raises(InputError, match=r"^world: spheres: 200000 spheres, over the 1000 obstacles a row may hold"):
        World.from_dict(many)
    rows = [{"spheres": [{"center": [2, 0, 0], "radius": 0.1}]}, many]
    with pytest.raises(InputError, match=r"^world: \[1\]: spheres: 200000 spheres"):
        World.from_dict(rows)
    per_row = np.zeros((3, n + 1), dtype=bool)
    per_row[1] = True
    with pytest.raises(InputError, match=r"^world: row 1 holds 1001 obstacles"):
        World(sphere_centers=np.broadcast_to(centers, (3, n + 1, 3)), sphere_radii=np.full((3, n + 1), 0.01),
              sphere_present=per_row)
    monkeypatch.setattr(world_module, "MAX_WORLD_SLOTS", 10)
    one = World.from_dict({"spheres": [{"center": [2, 0, 0], "radius": 0.1}] * 4})
    with pytest.raises(InputError, match=r"^world: 3 rows of 4 obstacle columns \(12 slots"):
        World.stack([one, one, one])


def test_world_file_errors_are_one_line_on_the_command_line(tmp_path):
    np.save(tmp_path / "t.npy", np.array([[0.3, 0.1, 0.4, 0, 0, 0, 1.0]]))
    os.mkfifo(tmp_path / "w.fifo")
    (tmp_path / "huge.json").write_text(json.dumps({"spheres": [{"center": [2, 0, 0], "radius": 1e308}]}))
    (tmp_path / "big.json").write_text('{"spheres": [{"center": [1' + "0" * 400 + ', 0, 0], "radius": 0.1}]}')
    (tmp_path / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    solve = ["solve", "--robot", "ur5", "--targets", "t.npy", "--out", "o.npz", "--world"]
    cases = [
        ("w.fifo", "--world: 'w.fifo' is a FIFO (named pipe), not a regular file"),
        ("/dev/zero", "--world: '/dev/zero' is a character device, not a regular file"),
        ("huge.json", r"--world: spheres[0].radius: expected a number <= 10000 [m] (MAX_WORLD_EXTENT), got 1e+308"),
        ("big.json", "--world: spheres[0].center: expected finite numbers [x, y, z], got [inf, 0.0, 0.0]"),
        ("deep.json", "--world: 'deep.json' nests lists or objects too deeply"),
    ]
    runs = run_cli_cases([(solve + [w], tmp_path) for w, _ in cases])
    for (w, message), run in zip(cases, runs):
        assert run.returncode == 2, (w, run.stderr)
        lines = run.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"batchik: error: {message}"), (w, run.stderr)
    assert not (tmp_path / "o.npz").exists()


# --- .npy files -----------------------------------------------------------------------------------


def test_an_npy_header_is_read_before_its_data(tmp_path, monkeypatch):
    from numpy.lib import format as npy_format

    f = tmp_path / "claims.npy"
    with open(f, "wb") as fh:  # a header that claims 14 TiB, and 16 bytes of data
        npy_format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (2**38, 7)})
        fh.write(b"\0" * 16)
    with pytest.raises(InputError, match=r"^targets: the header of .*claims.npy' claims a float64 array of shape "
                                         r"\(274877906944, 7\) \(15393162788864 bytes\), but the file holds 16 bytes"):
        load_npy(f, "targets")
    a = np.arange(14.0).reshape(2, 7)
    np.save(tmp_path / "a.npy", a)
    monkeypatch.setattr("batchik.io.MAX_NPY_BYTES", 64)
    with pytest.raises(InputError, match=r"^targets: .*a.npy' holds a float64 array of shape \(2, 7\) \(112 bytes\), "
                                         r"over the 64 bytes batchik reads"):
        load_npy(tmp_path / "a.npy", "targets")
    fifo = tmp_path / "q.fifo"
    os.mkfifo(fifo)
    exc = in_thread(lambda: load_npy(fifo, "--q-file"))
    assert isinstance(exc, InputError) and str(exc).startswith("--q-file: ") and "FIFO" in str(exc)


def test_a_big_endian_npy_is_taken_in_native_order(tmp_path):
    poses = np.array([[0.3, 0.1, 0.4, 0.0, 0.0, 0.0, 1.0], [0.2, -0.1, 0.5, 0.0, 0.6, 0.0, 0.8]])
    np.save(tmp_path / "be.npy", poses.astype(">f8"))
    a = load_npy(tmp_path / "be.npy", "targets")
    assert a.dtype == np.float64 and a.dtype.isnative
    np.testing.assert_array_equal(a, poses)
    T = check_poses("targets", poses.astype(">f8"))  # an array built in memory likewise
    np.testing.assert_array_equal(T.numpy(), check_poses("targets", poses).numpy())


def test_an_empty_batch_is_reported_in_the_shape_given(tmp_path):
    with pytest.raises(InputError, match=r"^targets: empty batch, shape \(0, 7\); pass at least one pose"):
        check_poses("targets", np.zeros((0, 7)), dims=None)
    with pytest.raises(InputError, match=r"^targets: empty batch, shape \(3, 0, 4, 4\)"):
        check_poses("targets", torch.zeros(3, 0, 4, 4), dims=None)
    assert check_poses("targets", np.array([0, 0, 0, 0, 0, 0, 1.0]), dims=None).shape == (4, 4)  # one pose


def test_npy_errors_on_the_command_line(tmp_path):
    poses = np.array([[0.3, 0.1, 0.4, 0.0, 0.0, 0.0, 1.0]])
    np.save(tmp_path / "be.npy", poses.astype(">f8"))
    np.save(tmp_path / "empty.npy", np.zeros((0, 7)))
    solve = ["solve", "--robot", "ur5", "--seeds", "2", "--targets"]
    big, empty = run_cli_cases([(solve + ["be.npy", "--out", "be.npz"], tmp_path),
                                (solve + ["empty.npy", "--out", "e.npz"], tmp_path)])
    assert big.returncode == 0, big.stderr
    assert np.load(tmp_path / "be.npz")["q"].shape == (1, 6)
    assert empty.returncode == 2
    assert empty.stderr.strip() == "batchik: error: --targets: empty batch, shape (0, 7); pass at least one pose"


# --- URDF and xacro files -------------------------------------------------------------------------


def test_a_urdf_path_that_is_no_regular_file_says_what_it_is(tmp_path):
    (tmp_path / "empty.urdf").write_text("")
    with pytest.raises(URDFError, match=r"^robot: .*empty.urdf' is empty \(0 bytes"):
        batchik.load_robot(tmp_path / "empty.urdf")
    (tmp_path / "blank.urdf").write_text("  \n\n")
    with pytest.raises(URDFError, match=r"^robot: .*blank.urdf' holds only white space, not a URDF"):
        batchik.load_robot(tmp_path / "blank.urdf")
    (tmp_path / "dir.urdf").mkdir()
    with pytest.raises(URDFError, match=r"^robot: no file .*dir.urdf': it is a directory"):
        batchik.load_robot(tmp_path / "dir.urdf")
    os.mkfifo(tmp_path / "pipe.urdf")
    exc = in_thread(lambda: batchik.load_robot(tmp_path / "pipe.urdf"))
    assert isinstance(exc, URDFError) and "pipe.urdf' is a FIFO (named pipe), not a regular file" in str(exc)
    with pytest.raises(URDFError, match=r"^robot: URDF file .*missing.urdf' does not exist"):
        batchik.load_robot(tmp_path / "missing.urdf")


@pytest.mark.parametrize("fields, pattern", [
    (dict(origin="nan 0 0.1"), r"^urdf: joint 'j1' of .*arm.urdf: <origin xyz='nan 0 0.1'> \(line 5\): 'nan' is not "
                               r"a finite number; wanted three finite numbers"),
    (dict(origin="0 0 1e400"), r"joint 'j1' .*<origin xyz='0 0 1e400'> .*'1e400' is not a finite number"),
    (dict(origin="0 0"), r"joint 'j1' .*<origin xyz='0 0'> .*2 numbers; wanted three finite numbers"),
    (dict(axis="0 1"), r"^urdf: joint 'j1' of .*: <axis xyz='0 1'> \(line 5\): 2 numbers; wanted three numbers "
                       r"'x y z', not all zero \(e.g. '0 0 1'\)"),
    (dict(axis="0 0 0"), r"<axis xyz='0 0 0'> .*the zero vector; an axis wants three numbers 'x y z'"),
    (dict(axis="x"), r"<axis xyz='x'> .*'x' is not a number; wanted three numbers 'x y z'"),
    (dict(limit='lower="-1" upper="inf" effort="1" velocity="1"'), r"<limit upper='inf'> .*not a finite number"),
])
def test_bad_numbers_in_a_urdf_name_the_joint_and_print_nothing(tmp_path, capfd, fields, pattern):
    (tmp_path / "arm.urdf").write_text(arm(**fields))
    capfd.readouterr()
    with pytest.raises(URDFError, match=pattern):
        batchik.load_robot(tmp_path / "arm.urdf")
    assert capfd.readouterr().err == ""  # urdfdom says nothing: it never saw the file


def test_a_urdf_the_pinocchio_parser_refuses_is_one_error_with_its_reason(tmp_path, capfd):
    (tmp_path / "arm.urdf").write_text(arm(limit='lower="-1" upper="1"'))  # no effort: urdfdom's own refusal
    capfd.readouterr()
    with pytest.raises(URDFError, match=r"Pinocchio cannot build a model of .*arm.urdf: .*"
                                        r"\(urdfdom: joint \[j1\]: limit has no effort\)"):
        batchik.load_robot(tmp_path / "arm.urdf")
    assert capfd.readouterr().err == ""
    (tmp_path / "ok.urdf").write_text(arm())
    assert batchik.load_robot(tmp_path / "ok.urdf").dof == 1


def test_urdf_errors_are_one_line_on_the_command_line(tmp_path):
    (tmp_path / "nan.urdf").write_text(arm(origin="nan 0 0.1"))
    (tmp_path / "axis.urdf").write_text(arm(axis="0 1"))
    (tmp_path / "effort.urdf").write_text(arm(limit='lower="-1" upper="1"'))
    (tmp_path / "empty.urdf").write_text("")
    (tmp_path / "junk.urdf").write_text("not xml at all")
    cases = [
        ("nan.urdf", "--robot: joint 'j1' of "),
        ("axis.urdf", "--robot: joint 'j1' of "),
        ("effort.urdf", "--robot: Pinocchio cannot build a model of "),
        ("empty.urdf", "--robot: 'empty.urdf' is empty"),
        ("junk.urdf", "--robot: cannot parse "),
    ]
    runs = run_cli_cases([(["inspect", "--robot", name, "--q", "0"], tmp_path) for name, _ in cases])
    for (name, message), run in zip(cases, runs):
        assert run.returncode == 2, (name, run.stderr)
        lines = run.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"batchik: error: {message}"), (name, run.stderr)
    assert "three numbers 'x y z'" in runs[1].stderr and "limit has no effort" in runs[2].stderr


XACRO = """<robot name="arm" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <link name="base"/><link name="l1"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 1 0"/><limit {limit}/></joint>
  {body}
</robot>
"""
PART = """<robot xmlns:xacro="http://www.ros.org/wiki/xacro"><link name="tip"/>
  <joint name="j2" type="fixed"><parent link="l1"/><child link="tip"/><origin xyz="0 0 0.2"/></joint></robot>
"""


@pytest.fixture
def xacro_tree(tmp_path):
    """``robot/arm.xacro`` beside ``robot/sub/part.xacro`` (inside its folder), ``outside/part.xacro``
    and ``outside/secret.yaml`` (outside it)."""
    pytest.importorskip("xacro")
    (tmp_path / "robot" / "sub").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    (tmp_path / "robot" / "sub" / "part.xacro").write_text(PART)
    (tmp_path / "outside" / "part.xacro").write_text(PART)
    (tmp_path / "outside" / "secret.yaml").write_text("name: secret_link\n")
    (tmp_path / "robot" / "sub" / "limits.yaml").write_text("effort: 1\n")
    return tmp_path


def write_xacro(tree, body, limit=LIMIT):
    f = tree / "robot" / "arm.xacro"
    f.write_text(XACRO.format(body=body, limit=limit))
    return f


def test_xacro_reads_only_its_folder_and_the_package_folders(xacro_tree):
    from batchik.loading import read_description

    inside = write_xacro(xacro_tree, '<xacro:include filename="sub/part.xacro"/>')
    assert batchik.load_robot(inside).ee == "tip"
    y = write_xacro(xacro_tree, '<xacro:include filename="sub/part.xacro"/>',
                    limit="lower=\"-1\" upper=\"1\" effort=\"${xacro.load_yaml('sub/limits.yaml')['effort']}\" "
                          "velocity=\"1\"")
    assert batchik.load_robot(y).dof == 1
    outside = str(xacro_tree / "outside" / "part.xacro")
    for body, refused in [
        ('<xacro:include filename="../outside/part.xacro"/>', outside),
        (f'<xacro:include filename="{outside}"/>', outside),
        ('<xacro:include filename="../outside/*.xacro"/>', outside),
        ('<xacro:include filename="/etc/passwd"/>', "/etc/passwd"),
        ("<xacro:property name=\"s\" value=\"${xacro.load_yaml('../outside/secret.yaml')}\"/>"
         "<link name=\"${s.name}\"/>",
         str(xacro_tree / "outside" / "secret.yaml")),
    ]:
        f = write_xacro(xacro_tree, body)
        with pytest.raises(URDFError) as info:
            batchik.load_robot(f)
        text = str(info.value)
        assert text.startswith(f"robot: xacro file {str(f)!r} reads {refused!r}, outside its folder and the "
                               "package folders; to allow it"), text
        assert "package_dirs=[...] (batchik --package-dir DIR)" in text and "\n" not in text
    f = write_xacro(xacro_tree, '<xacro:include filename="../outside/part.xacro"/>')
    assert batchik.load_robot(f, package_dirs=[xacro_tree / "outside"]).ee == "tip"  # a folder given is allowed
    assert "tip" in read_description(f, allow_paths=[xacro_tree / "outside"])
    with pytest.raises(InputError, match="^allow_paths: .* is not a directory"):
        read_description(f, allow_paths=[xacro_tree / "nowhere"])


def test_a_refused_xacro_include_is_one_line_on_the_command_line(xacro_tree):
    f = write_xacro(xacro_tree, '<xacro:include filename="../outside/part.xacro"/>')
    refused, allowed = run_cli_cases([
        (["inspect", "--robot", f, "--q", "0"], xacro_tree),
        (["inspect", "--robot", f, "--q", "0", "--package-dir", xacro_tree / "outside"], xacro_tree),
    ])
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines() == [
        f"batchik: error: --robot: xacro file {str(f)!r} reads {str(xacro_tree / 'outside' / 'part.xacro')!r}, "
        "outside its folder and the package folders; to allow it, pass its folder with package_dirs=[...] "
        "(batchik --package-dir DIR)"]
    assert allowed.returncode == 0, allowed.stderr


# --- free axes --------------------------------------------------------------------------------------


def test_a_free_axis_that_is_no_axis_name_says_what_an_axis_is():
    from batchik.tasks.frame import frame_task

    poses = torch.eye(4, dtype=torch.float64)[None]
    with pytest.raises(InputError, match=r"^free_axis: expected 'x', 'y' or 'z' \(an axis of the target frame\), "
                                         r"got '0 1'$"):
        frame_task(poses, free_axis="0 1")
    with pytest.raises(InputTypeError, match=r"^free_axis: expected 'x', 'y' or 'z' .*got list$") as info:
        frame_task(poses, free_axis=[0, 1])
    assert info.value.argument == "free_axis"
    assert frame_task(poses, free_axis="z").describe()["free_axis"] == "z"


def test_a_bad_free_axis_for_every_frame_names_free_axis_not_frame_options():
    from batchik.tasks.frames import frames_task

    poses = torch.eye(4, dtype=torch.float64).expand(1, 2, 4, 4)
    with pytest.raises(InputError, match=r"^free_axis: expected 'x', 'y' or 'z'") as info:
        frames_task(poses, ("a", "b"), pos_tol=1e-5, rot_tol=1e-4, free_axis="0 1")
    assert info.value.argument == "free_axis"
    with pytest.raises(InputError, match=r"^frame_options: 'b': free_axis: expected 'x', 'y' or 'z'") as info:
        frames_task(poses, ("a", "b"), frame_options={"b": {"free_axis": "0 1"}}, pos_tol=1e-5, rot_tol=1e-4)
    assert info.value.argument == "frame_options"


def test_xml_that_is_no_urdf_says_so(tmp_path):
    (tmp_path / "foo.urdf").write_text("<foo/>")
    with pytest.raises(URDFError, match=r"^urdf: .*foo.urdf: the root element is <foo>, not <robot>: not a URDF$"):
        batchik.load_robot(tmp_path / "foo.urdf")
