"""The 3D viewer: real meshes, markers where the end frame reaches them, and a headless-browser
screenshot that shows the robot drawn."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("meshcat")

import pinocchio as pin

import batchik
from batchik import viz

from .conftest import robot


def test_importing_batchik_imports_no_viewer_or_plotting_package():
    code = ("import sys, batchik; bad = [m for m in ('meshcat', 'matplotlib', 'IPython', 'batchik.viz', "
            "'batchik.plots') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.parametrize("name", ["panda", "talos_left_arm", "so100"])
def test_visual_model_resolves_every_mesh_to_a_file(name):
    gm = viz.visual_model(robot(name))
    meshes = [g.meshPath for g in gm.geometryObjects if Path(g.meshPath).suffix]  # primitives: "CYLINDER"
    assert gm.ngeoms > 0 and meshes
    assert all(Path(p).is_file() for p in meshes)


@pytest.fixture(scope="module")
def talos_viewer():
    """A viewer of the Talos left arm (its base is not Pinocchio's world: the markers must be moved)."""
    r = robot("talos_left_arm")
    with viz.Viewer(r) as v:
        yield v


def test_markers_sit_where_the_solved_end_frame_is_in_the_world(talos_viewer):
    r = talos_viewer.robot
    q = r.sample(3, generator=5)
    targets = r.fk(q)
    talos_viewer.show(q[:1]).show_targets(targets, success=torch.tensor([True, False, True]))
    oracle = r.oracle
    model, data = oracle.model, oracle.model.createData()
    for k in range(3):  # Pinocchio's world placement of the end frame at q
        pin.framesForwardKinematics(model, data, oracle.to_pinocchio(q[k].numpy()))
        np.testing.assert_allclose(talos_viewer.target_positions[k], data.oMf[oracle.ee_id].translation, atol=1e-9)
    # base frame != world here, so the test catches a marker drawn at the base-frame pose
    assert np.abs(talos_viewer.target_positions - targets[:, :3, 3].numpy()).max() > 0.05


def test_show_draws_one_copy_per_configuration_and_replaces_them(talos_viewer):
    r = talos_viewer.robot
    talos_viewer.show(r.sample(3, generator=1))
    assert talos_viewer.n_robots == 3
    three = talos_viewer.static_html()
    talos_viewer.show(r.neutral())
    assert talos_viewer.n_robots == 1
    one = talos_viewer.static_html()
    assert len(one) < len(three)  # the extra copies' meshes left the scene


def test_animation_is_part_of_the_scene(talos_viewer):
    r = talos_viewer.robot
    before = talos_viewer.show(r.neutral()).static_html()
    after = talos_viewer.animate(r.sample(4, generator=2), fps=5).static_html()
    assert len(after) > len(before)


def test_bad_input_raises_errors_naming_the_argument(talos_viewer):
    r = talos_viewer.robot
    with pytest.raises(batchik.InputError, match=r"q: expected shape \(7,\)"):
        talos_viewer.show(torch.zeros(2, 3))
    with pytest.raises(batchik.InputError, match="max_robots"):
        talos_viewer.show(r.sample(3, generator=0), max_robots=2)
    with pytest.raises(batchik.InputError, match="non-finite"):
        talos_viewer.show(torch.full((7,), float("nan")))
    with pytest.raises(batchik.InputError, match="success"):
        talos_viewer.show_targets(r.fk(r.sample(2, generator=0)), success=torch.ones(3, dtype=torch.bool))
    with pytest.raises(batchik.InputError, match="targets"):
        talos_viewer.show_targets(torch.zeros(2, 5))
    with pytest.raises(batchik.InputError, match="fps"):
        talos_viewer.animate(r.sample(2, generator=0), fps=0)
    with pytest.raises(batchik.InputTypeError, match="robot"):
        viz.Viewer("panda")


def test_notebook_output_embeds_the_static_scene(talos_viewer):
    out = talos_viewer.notebook(height=300)
    assert "<iframe srcdoc=" in out.data and "MeshCat.Viewer" in out.data and "300px" in out.data


def test_close_ends_the_server_it_started():
    with viz.Viewer(robot("ur5")) as v:
        proc = v.visualizer.window.server_proc
        assert proc.poll() is None
    assert proc.poll() is not None


# ----- the screenshot -------------------------------------------------------------------------
def _browser_or_skip() -> str:
    browser = viz.find_browser()
    if browser is None:
        if os.environ.get("CI"):
            pytest.fail("no chromium under CI: `make install-test` installs it as root with apt-get")
        pytest.skip("no chromium on PATH (apt-get install chromium)")
    return browser


def _png(path: Path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB")).astype(np.int16)


def test_headless_browser_screenshot_shows_the_solved_panda(tmp_path):
    """The acceptance test: a real headless Chromium draws the viewer's page (WebGL on SwiftShader);
    the solved robot changes the canvas against the same scene without the robot."""
    browser = _browser_or_skip()
    r = robot("panda", torch.float32)
    targets = r.fk(r.sample(24, generator=11))
    res = batchik.solve(r, targets, generator=0)
    assert bool(res.success.all())
    with viz.view(r, res.q[:1], targets=targets, success=res.success) as v:
        shot = v.screenshot(tmp_path / "robot.png", width=480, height=360, browser=browser)
        v.visualizer["batchik/robots"].delete()  # the same scene and camera, without the robot
        empty = v.screenshot(tmp_path / "empty.png", width=480, height=360, browser=browser)
    a, b = _png(shot), _png(empty)
    assert a.shape == b.shape == (360, 480, 3)
    canvas = np.s_[40:, :]  # below meshcat's "Open Controls" bar
    assert b[canvas].std() > 5  # WebGL drew the background and grid: the empty scene is not blank
    changed = np.abs(a[canvas] - b[canvas]).max(-1) > 40
    assert changed.mean() > 0.01, f"only {changed.mean():.4f} of the canvas changed: the robot was not drawn"
    cols = np.nonzero(changed)[1]
    assert 0.2 * a.shape[1] < cols.mean() < 0.8 * a.shape[1]  # the robot is in the middle of the view


# ----- world obstacles ------------------------------------------------------------------------
CELL = Path(__file__).parent.parent / "benchmarks" / "scenes" / "panda_cell.json"


def _scene_commands(page: str) -> dict[str, list[dict]]:
    """The meshcat commands embedded in a static page (base64 msgpack blobs), by node path."""
    import base64
    import re

    import umsgpack

    out: dict[str, list[dict]] = {}
    for blob in re.findall(r'base64,([A-Za-z0-9+/=]+)"', page):
        cmd = umsgpack.unpackb(base64.b64decode(blob))
        if "path" in cmd:
            out.setdefault(cmd["path"].removeprefix("/meshcat/"), []).append(cmd)
    return out


def _geometry(cmds: list[dict]) -> dict:
    obj = [c for c in cmds if c["type"] == "set_object"][-1]["object"]
    return {**obj["geometries"][0], "material": obj["materials"][0]}


def _matrix(cmds: list[dict]) -> np.ndarray:
    return np.array([c for c in cmds if c["type"] == "set_transform"][-1]["matrix"]).reshape(4, 4).T


def test_show_world_draws_every_obstacle_semi_transparent_where_coal_places_it(talos_viewer):
    """The saved page's scene holds each obstacle of a world with spheres, boxes and a capsule, of
    its size, at ``oMbase @ pose`` (Talos' arm base is not Pinocchio's world)."""
    r = talos_viewer.robot
    world = batchik.World.from_json(CELL)
    talos_viewer.show(r.neutral()).show_world(world, opacity=0.4)
    scene = _scene_commands(talos_viewer.static_html())
    names = [n for n, _, _ in world.coal_objects()]
    assert sorted(talos_viewer.obstacles) == sorted(names) and len(names) == 9
    oMbase = r.oracle.oMbase.homogeneous
    assert np.abs(oMbase[:3, 3]).max() > 0.05  # a drawing in the base frame would be caught
    for name, geom, placement in world.coal_objects():
        node = f"batchik/world/{name}"
        expected = oMbase @ placement.homogeneous
        np.testing.assert_allclose(_matrix(scene[node]), expected, atol=1e-6)
        np.testing.assert_allclose(talos_viewer.obstacles[name], expected, atol=1e-12)
        if name.startswith("world_sphere"):
            g = _geometry(scene[node])
            assert g["type"] == "SphereGeometry" and g["radius"] == pytest.approx(geom.radius)
        elif name.startswith("world_box"):
            g = _geometry(scene[node])
            assert g["type"] == "BoxGeometry"
            np.testing.assert_allclose([g["width"], g["height"], g["depth"]], 2 * geom.halfSide)
        else:  # a capsule: a cylinder turned onto the local z, a sphere at each hemisphere centre
            cyl = _geometry(scene[f"{node}/cylinder"])
            assert cyl["type"] == "CylinderGeometry"
            assert cyl["height"] == pytest.approx(2 * geom.halfLength) and cyl["radiusTop"] == pytest.approx(geom.radius)
            axis = _matrix(scene[f"{node}/cylinder"])[:3, :3] @ np.array([0.0, 1.0, 0.0])  # three.js: along y
            np.testing.assert_allclose(axis, [0, 0, 1], atol=1e-12)
            for end, sign in (("end_a", -1), ("end_b", 1)):
                centre = (expected @ _matrix(scene[f"{node}/{end}"]))[:3, 3]
                np.testing.assert_allclose(centre, (expected @ [0, 0, sign * geom.halfLength, 1])[:3], atol=1e-6)
                assert _geometry(scene[f"{node}/{end}"])["radius"] == pytest.approx(geom.radius)
            g = cyl
        assert g["material"]["transparent"] and g["material"]["opacity"] == pytest.approx(0.4)


def test_show_world_replaces_the_obstacles_and_picks_a_per_row_worlds_row(talos_viewer):
    two = batchik.World.from_dict([{"spheres": [{"center": [0.1, 0.2, 0.3], "radius": 0.05}]},
                                   {"boxes": [{"pose": [0.3, 0, 0, 0, 0, 0, 1], "size": [0.1, 0.2, 0.3]}]}])
    before = talos_viewer.show_world(CELL).static_html()
    talos_viewer.show_world(two, row=1)
    scene = _scene_commands(talos_viewer.static_html())
    assert list(talos_viewer.obstacles) == ["world_box_0"]
    drawn = sorted(n.split("/")[2] for n in scene if n.startswith("batchik/world/"))
    assert set(drawn) == {"world_box_0"}  # the cell's obstacles left the scene
    assert "BoxGeometry" == _geometry(scene["batchik/world/world_box_0"])["type"]
    assert len(talos_viewer.static_html()) < len(before)
    with pytest.raises(batchik.InputError, match="row"):
        talos_viewer.show_world(two)
    with pytest.raises(batchik.InputError, match="row"):
        talos_viewer.show_world(two, row=2)
    with pytest.raises(batchik.InputError, match="opacity"):
        talos_viewer.show_world(CELL, opacity=0)
    with pytest.raises(batchik.InputTypeError, match="world"):
        talos_viewer.show_world(None)


def test_view_with_a_world_draws_robot_targets_and_obstacles():
    r = robot("panda")
    q = r.sample(2, generator=3)
    with viz.view(r, q, targets=r.fk(q), world={"spheres": [{"center": [0.4, 0, 0.4], "radius": 0.1}]}) as v:
        scene = _scene_commands(v.static_html())
    assert v.n_robots == 2 and list(v.obstacles) == ["world_sphere_0"]
    assert "batchik/world/world_sphere_0" in scene and "batchik/targets/points" in scene


# ----- whole body: several frames, a floating base --------------------------------------------
from . import wholebody_reference as ref  # noqa: E402


def _point_cloud(cmds: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """``(n, 3)`` positions and ``(n, 3)`` colours of a meshcat point cloud's set_object."""
    attrs = [c for c in cmds if c["type"] == "set_object"][-1]["object"]["geometries"][0]["data"]["attributes"]
    pos, col = (np.frombuffer(attrs[k]["array"].data, dtype=np.float32).reshape(-1, 3) for k in ("position", "color"))
    return pos, col


@pytest.fixture(scope="module")
def humanoid_viewer():
    """A viewer of the floating Talos (four frames: both grippers, both soles)."""
    with viz.Viewer(robot("talos")) as v:
        yield v


def test_floating_robot_drawn_whole_on_its_base_pose_with_every_frames_target(humanoid_viewer):
    """Each copy's every visual mesh sits where an independent Pinocchio model (free flyer at
    ``base_pose``) puts its link, and each row gets F markers at the world targets (no ``oMbase``)."""
    v = humanoid_viewer
    r = v.robot
    q, base_pose, targets = ref.reachable_targets(str(r.urdf_path), True, r.frames, r.joint_names, 2, seed=4)
    ok = np.array([True, False])
    v.show(q, base_pose=base_pose).show_targets(targets, success=ok)
    assert v.n_robots == 2
    np.testing.assert_allclose(v.base_poses, base_pose, atol=1e-12)
    np.testing.assert_allclose(v.target_positions, targets[..., :3, 3], atol=1e-12)  # (B, F, 3), world frame
    scene = _scene_commands(v.static_html())

    pos, col = _point_cloud(scene["batchik/targets/points"])  # B * F points, row by row
    np.testing.assert_allclose(pos, targets[..., :3, 3].reshape(-1, 3), atol=1e-6)
    np.testing.assert_allclose(col[:4], np.tile(viz._rgb(viz.SUCCESS_COLOR), (4, 1)), atol=1e-6)
    np.testing.assert_allclose(col[4:], np.tile(viz._rgb(viz.FAILURE_COLOR), (4, 1)), atol=1e-6)
    for b in range(2):
        for f in range(len(r.frames)):
            np.testing.assert_allclose(_matrix(scene[f"batchik/targets/axes/{b}/{f}"]), targets[b, f], atol=1e-6)

    gm = viz.visual_model(r)
    model = r.oracle.model
    links = sorted({model.frames[g.parentFrame].name for g in gm.geometryObjects})
    assert {"base_link", "leg_left_6_link", "leg_right_6_link", "head_2_link"} <= set(links)  # the whole robot
    link_poses = ref.frame_poses(str(r.urdf_path), True, links, r.joint_names, q, base_pose)  # (B, L, 4, 4)
    checked = 0
    for k in range(2):
        drawn = {n.split("/")[-1] for n in scene if n.startswith(f"batchik/robots/{k}/visuals/")}
        assert len(drawn) == gm.ngeoms
        for g in gm.geometryObjects:
            if not np.allclose(g.meshScale, 1.0):  # meshcat takes a mirrored mesh's scale in its transform
                continue
            fMg = model.frames[g.parentFrame].placement.inverse() * g.placement  # the mesh on its link
            expected = link_poses[k, links.index(model.frames[g.parentFrame].name)] @ fMg.homogeneous
            np.testing.assert_allclose(_matrix(scene[f"batchik/robots/{k}/visuals/{g.name}"]), expected, atol=1e-6)
            checked += 1
    assert checked > gm.ngeoms  # most meshes of both copies


def test_view_of_a_whole_body_result_takes_its_q_base_pose_and_success():
    r = robot("talos", torch.float32)
    _, _, targets = ref.reachable_targets(str(r.urdf_path), True, r.frames, r.joint_names, 2, seed=6)
    res = batchik.solve(r, targets, generator=0)
    with viz.view(r, res, targets=targets) as v:
        scene = _scene_commands(v.static_html())
    assert v.n_robots == 2
    np.testing.assert_allclose(v.base_poses, res.base_pose.numpy(), atol=1e-12)
    _, col = _point_cloud(scene["batchik/targets/points"])
    expected = np.where(res.success.numpy()[:, None, None], viz._rgb(viz.SUCCESS_COLOR), viz._rgb(viz.FAILURE_COLOR))
    np.testing.assert_allclose(col, np.broadcast_to(expected, (2, 4, 3)).reshape(-1, 3), atol=1e-6)


def test_whole_body_bad_input_names_base_pose_targets_and_success(humanoid_viewer, talos_viewer):
    v = humanoid_viewer
    r = v.robot
    q = r.sample(2, generator=0)
    with pytest.raises(batchik.InputError, match="base_pose: talos has a floating base"):
        v.show(q)
    with pytest.raises(batchik.InputError, match="base_pose: talos has a floating base"):
        viz.view(r, q)
    with pytest.raises(batchik.InputError, match="base_path"):
        v.animate(q)
    with pytest.raises(batchik.InputError, match="base_pose: batch shape \\(3,\\) does not broadcast to \\(2,\\)"):
        v.show(q, base_pose=torch.tensor([[0.0, 0, 1, 0, 0, 0, 1]]).repeat(3, 1))
    with pytest.raises(batchik.InputError, match="base_pose: .* fixed base"):
        talos_viewer.show(talos_viewer.robot.neutral(), base_pose=[0, 0, 0, 0, 0, 0, 1])
    T = r.fk(q)
    with pytest.raises(batchik.InputError, match="targets: expected 4 frames"):
        v.show_targets(T[:, :3])
    with pytest.raises(batchik.InputError, match="targets"):
        v.show_targets(T[:, 0])  # one pose per row: the frame dimension is missing
    with pytest.raises(batchik.InputError, match="success"):
        v.show_targets(T, success=torch.ones(2, 3, dtype=torch.bool))
    # one base pose for every row; per-frame verdicts; one row of F targets
    v.show(q, base_pose=[0.0, 0, 1, 0, 0, 0, 1]).show_targets(T[0], success=torch.tensor([[True, False, True, True]]))
    np.testing.assert_allclose(v.base_poses, [[0, 0, 1, 0, 0, 0, 1]] * 2)
    assert v.target_positions.shape == (1, 4, 3)
    before = v.static_html()
    assert len(v.animate(q, base_path=[0.0, 0, 1, 0, 0, 0, 1]).static_html()) > len(before)


def test_view_of_a_floating_robot_without_q_draws_it_at_the_origin():
    r = robot("talos")
    with viz.view(r) as v:
        np.testing.assert_allclose(v.base_poses, [[0, 0, 0, 0, 0, 0, 1]])


def test_fixed_base_tree_targets_sit_where_each_end_frame_is_in_the_world():
    """Two arms on a fixed base that is not Pinocchio's world: each frame's marker at ``oMbase @ target``."""
    r = batchik.load_robot("talos", ee=["gripper_left_base_link", "gripper_right_base_link"], base="torso_2_link",
                           floating_base=False, dtype=torch.float64)
    q = r.sample(2, generator=7)
    targets = r.fk(q)  # (2, 2, 4, 4) in the base frame
    with viz.view(r, q, targets=targets, success=torch.tensor([True, False])) as v:
        assert v.target_positions.shape == (2, 2, 3) and v.base_poses is None
        oracle = r.oracle
        model, data = oracle.model, oracle.model.createData()
        for k in range(2):
            pin.framesForwardKinematics(model, data, oracle.to_pinocchio(q[k].numpy()))
            for f, fid in enumerate(oracle.frame_ids):
                np.testing.assert_allclose(v.target_positions[k, f], data.oMf[fid].translation, atol=1e-9)
    assert np.abs(v.target_positions - targets[..., :3, 3].numpy()).max() > 0.05  # base frame != world
