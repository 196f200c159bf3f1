"""Datasets of per-row worlds (a file of worlds, a sampler spec): every row clear in its own world
(judged by the independent coal reference of tests/collision_reference.py), the world of each row
recoverable (the ``world_index`` column; the sampler re-drawn here from its documented recipe), a
resume equal to an uninterrupted run, ``verify`` catching a row given another world; and the
settings-object call equal to the keyword call."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import batchik
from batchik.datasets import column_numpy, dataset_settings, read_manifest
from batchik.datasets.manifest import file_sha256

from .collision_reference import reference_model
from .conftest import robot
from .test_dataset import interrupted_copy, same_dataset

# 24 UR5 targets: 2 shards of 12, 2 pieces each, 4 seeds per target.
SMALL = dict(shard_size=12, batch_size=6, seeds_per_target=4, seed=5, workers=1, progress="none")
N = 24
SPEC = {"sampler": "spheres", "count": [1, 3], "radius": [0.08, 0.2], "box": [[0.2, -0.4, 0.0], [0.6, 0.4, 0.6]],
        "seed": 3}
WORLDS = [  # each collides with some 15-30 % of random UR5 configurations
    {"spheres": [{"center": [0.4, 0.0, 0.3], "radius": 0.25}]},
    {"boxes": [{"pose": [0.0, 0.5, 0.3, 0, 0, 0, 1], "size": [0.8, 0.3, 0.8]}]},
    {"boxes": [{"pose": [0.0, 0.0, 0.55, 0, 0, 0, 1], "size": [1.4, 1.4, 0.05]}],
     "capsules": [{"pose": [-0.4, -0.3, 0.3, 0, 0, 0, 1], "radius": 0.05, "length": 0.3}]},
]


def documented_spheres(spec: dict, seed: int, shard: int, piece: int, m: int) -> list[dict]:
    """The sampler's worlds of a piece, drawn as batchik.datasets.worlds documents it (numpy only)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, shard, piece, 0x776F726C64, spec["seed"]]))
    (c_lo, c_hi), (r_lo, r_hi) = spec["count"], spec["radius"]
    lo, hi = (np.asarray(b) for b in spec["box"])
    counts = rng.integers(c_lo, c_hi + 1, size=m)
    centers = lo + rng.random((m, c_hi, 3)) * (hi - lo)
    radii = r_lo + rng.random((m, c_hi)) * (r_hi - r_lo)
    return [{"spheres": [{"center": centers[i, j].tolist(), "radius": float(radii[i, j])} for j in range(counts[i])]}
            for i in range(m)]


def sampled_row_worlds(st) -> list[dict]:
    """Every target's world of a sampler dataset, re-drawn here (target order)."""
    out = []
    for s in range(st.n_shards):
        for p, (a, b) in enumerate(st.pieces(s)):
            out += documented_spheres(st.collision["worlds"], st.seed, s, p, b - a)
    return out


def row_collides(world_dicts: list[dict], q: np.ndarray) -> np.ndarray:
    """(R,) each row's q judged by the reference in its own world (world pairs only)."""
    r = robot("ur5")
    return np.array([reference_model(r, None, w, self_collision=False).collides(qi)[0]
                     for w, qi in zip(world_dicts, q)])


@pytest.fixture(scope="module")
def sampled(tmp_path_factory):
    out = tmp_path_factory.mktemp("worlds") / "sampled"
    info = batchik.generate_dataset("ur5", N, out, worlds=SPEC, **SMALL)
    return out, info


@pytest.fixture(scope="module")
def filed(tmp_path_factory):
    base = tmp_path_factory.mktemp("worlds")
    path = base / "worlds.json"
    path.write_text(json.dumps(WORLDS))
    out = base / "filed"
    info = batchik.generate_dataset("ur5", N, out, worlds=str(path), **SMALL)
    return out, info, path


def test_sampled_rows_are_clear_in_their_own_re_drawn_world(sampled):
    out, info = sampled
    st = read_manifest(out).settings
    assert st.collision["worlds"] == SPEC  # the spec itself is the record
    t = batchik.read_dataset(out)
    assert "world_index" not in t.column_names
    q, ok = column_numpy(t, "q"), column_numpy(t, "success")
    worlds = sampled_row_worlds(st)
    assert info.success_rate >= 0.9  # targets are FK of configurations clear in their row's world
    assert not row_collides([worlds[i] for i in np.nonzero(ok)[0]], q[ok]).any()
    # The worlds matter: those configurations are not all clear in the other rows' worlds.
    shifted = worlds[1:9]
    assert row_collides(shifted, q[:8]).any()
    # batchik's own recovery of a row's world is the documented draw
    from batchik.datasets.worlds import row_world

    assert row_world(st, 17).row_dict(0)["spheres"] == worlds[17]["spheres"]
    assert batchik.verify_dataset(out).ok


def test_file_rows_are_clear_in_the_world_their_world_index_names(filed):
    out, info, path = filed
    st = read_manifest(out).settings
    assert st.collision["worlds"] == {"file": str(path.resolve()), "sha256": file_sha256(path), "count": 3}
    t = batchik.read_dataset(out)
    wi, q, ok = column_numpy(t, "world_index"), column_numpy(t, "q"), column_numpy(t, "success")
    assert wi.dtype == np.int64 and set(wi) == {0, 1, 2}  # each target's world drawn among the file's
    assert info.success_rate >= 0.9
    assert not row_collides([WORLDS[k] for k in wi[ok]], q[ok]).any()
    report = batchik.verify_dataset(out)
    assert report.ok, report.lines()


def test_verify_catches_a_row_given_another_world(filed, tmp_path):
    out, _, path = filed
    bad = tmp_path / "bad"
    import shutil

    shutil.copytree(out, bad)
    file = bad / "data" / "shard-00000.parquet"
    table = pq.read_table(file)
    wi, q = column_numpy(table, "world_index"), column_numpy(table, "q")
    # a row whose q collides in another world of the file: its index rewritten to that one
    row, other = next((r, k) for r in range(len(q)) for k in range(3)
                      if k != wi[r] and row_collides([WORLDS[k]], q[r:r + 1])[0])
    wi[row] = other
    cols = {n: table.column(n) for n in table.column_names}
    cols["world_index"] = pa.array(wi, type=pa.int64())
    pq.write_table(pa.Table.from_arrays(list(cols.values()), schema=table.schema), file)
    m = json.loads((bad / "_manifest.json").read_text())
    for s in m["shards"]:
        if s["index"] == 0:
            s["sha256"] = file_sha256(file)  # the file is consistent: only the row's world changed
    (bad / "_manifest.json").write_text(json.dumps(m))
    report = batchik.verify_dataset(bad)
    assert not report.ok and report.n_failures == 1
    assert report.failures[0].target_index == row and "world_index" in report.failures[0].reason
    assert report.colliding_rows >= 1
    # another file of worlds in place of the recorded one is refused, not trusted
    moved = json.loads((bad / "_manifest.json").read_text())
    path2 = tmp_path / "worlds.json"
    path2.write_text(json.dumps(WORLDS[::-1]))
    moved["settings"]["collision"]["worlds"]["file"] = str(path2)
    (bad / "_manifest.json").write_text(json.dumps(moved))
    with pytest.raises(batchik.DatasetError, match="not the file of worlds the dataset was made with"):
        batchik.verify_dataset(bad)


def test_a_resumed_run_of_sampled_worlds_is_the_uninterrupted_dataset(sampled, tmp_path):
    out, _ = sampled
    part = interrupted_copy(out, tmp_path / "part")
    info = batchik.generate_dataset("ur5", N, part, worlds=SPEC, **SMALL)
    assert (info.shards_kept, info.shards_written) == (1, 1)
    same_dataset(out, part)
    with pytest.raises(batchik.DatasetError, match="worlds.seed"):  # other worlds: another dataset
        batchik.generate_dataset("ur5", N, part, worlds={**SPEC, "seed": 4}, **SMALL)


def test_the_settings_object_call_is_the_keyword_call(filed, tmp_path):
    out, _, path = filed
    plan = dataset_settings("ur5", N, worlds=str(path), **{k: v for k, v in SMALL.items()
                                                             if k not in ("workers", "progress")})
    settings, targets = plan  # a tuple too
    assert targets is None and settings == read_manifest(out).settings
    batchik.generate_dataset("ur5", plan, tmp_path / "object", workers=1, progress="none")
    same_dataset(out, tmp_path / "object")
    # the recorded settings alone resume (here: find it finished)
    assert batchik.generate_dataset("ur5", settings, tmp_path / "object", workers=1).shards_written == 0
    with pytest.raises(batchik.InputError, match="shard_size: given beside the dataset's settings"):
        batchik.generate_dataset("ur5", plan, tmp_path / "x", shard_size=5)
    with pytest.raises(batchik.InputError, match="not the robot of the settings"):
        batchik.generate_dataset("panda", plan, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_user_targets_through_the_settings_object(tmp_path):
    targets = batchik.load_robot("ur5", dtype=__import__("torch").float64).fk(
        batchik.load_robot("ur5").sample(6, generator=1).double())
    kw = dict(shard_size=6, batch_size=6, seeds_per_target=2, seed=1)
    settings, t7 = dataset_settings("ur5", None, targets=targets, **kw)
    with pytest.raises(batchik.InputError, match="pass them again as targets="):
        batchik.generate_dataset("ur5", settings, tmp_path / "a", workers=1)
    a = batchik.generate_dataset("ur5", settings, tmp_path / "a", targets=targets, workers=1, progress="none")
    b = batchik.generate_dataset("ur5", None, tmp_path / "b", targets=targets, workers=1, progress="none", **kw)
    assert a.settings == b.settings
    same_dataset(tmp_path / "a", tmp_path / "b")
    with pytest.raises(batchik.InputError, match="not the targets the settings were made for"):
        batchik.generate_dataset("ur5", settings, tmp_path / "c", targets=targets.flip(0), workers=1)


@pytest.mark.parametrize("worlds, match", [
    ({"sampler": "cubes", "count": [1, 2], "radius": [0.1, 0.2], "box": [[0] * 3, [1] * 3]}, "sampler expected"),
    ({"sampler": "spheres", "count": [3, 1], "radius": [0.1, 0.2], "box": [[0] * 3, [1] * 3]}, "lo <= hi"),
    ({"sampler": "spheres", "count": [1, 2], "radius": [0.1, 0.2], "box": [[0] * 3, [1] * 3], "size": 1},
     "unknown sampler key"),
    ({"sampler": "spheres", "count": [1, 2], "radius": [0, 0.2], "box": [[0] * 3, [1] * 3]}, "radius"),
    ({"sampler": "spheres", "count": [1, 2], "radius": [0.1, 0.2], "box": [[0] * 2, [1] * 3]}, "'box'"),
    ([{"spheres": []}], "give a file of worlds"),
    ("/nonexistent/worlds.json", "no such file"),
])
def test_bad_worlds_are_refused_before_anything_is_written(worlds, match, tmp_path):
    with pytest.raises((batchik.InputError, batchik.InputTypeError), match=match) as exc:
        batchik.generate_dataset("ur5", 4, tmp_path / "ds", worlds=worlds, workers=1)
    assert exc.value.argument.startswith("worlds")
    assert not (tmp_path / "ds").exists()


def test_the_command_line_takes_a_sampler_inline_and_a_file(sampled, filed, tmp_path, capsys):
    from batchik import cli

    out, _ = sampled
    common = ["--robot", "ur5", "--n", str(N), "--shard-size", "12", "--batch-size", "6", "--seeds", "4", "--seed",
              "5", "--workers", "1", "--progress", "none"]
    assert cli.main(["dataset", *common, "--worlds", json.dumps(SPEC), "--out", str(tmp_path / "cli")]) == 0
    assert "per-row worlds" in capsys.readouterr().out
    same_dataset(out, tmp_path / "cli")  # the command is the call
    _, _, path = filed
    assert cli.main(["dataset", *common, "--worlds", str(path), "--out", str(tmp_path / "file")]) == 0
    same_dataset(filed[0], tmp_path / "file")
    assert cli.main(["dataset", *common, "--worlds", '{"sampler": ', "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--worlds" in err[0] and "not valid JSON" in err[0], err
    assert not (tmp_path / "bad").exists()


def test_a_humanoid_problem_file_of_three_kinds_works_from_the_command_line(tmp_path, capsys):
    """Soles Pose, one hand Position, the other FreeAxis: recorded as such and each frame judged by
    its own kind (checked here on Pinocchio's FK of the stored q and base pose)."""
    from batchik import cli
    from batchik.lie import pose7_to_matrix

    from .wholebody_reference import frame_poses

    spec = {"tasks": [{"kind": "pose", "frame": "left_sole_link"}, {"kind": "pose", "frame": "right_sole_link"},
                      {"kind": "position", "frame": "gripper_left_base_link"},
                      {"kind": "free_axis", "frame": "gripper_right_base_link", "axis": "z"}],
            "settings": {"seeds_per_target": 2}}
    P = tmp_path / "P.json"
    P.write_text(json.dumps(spec))
    out = tmp_path / "ds"
    assert cli.main(["dataset", "--robot", "talos", "--problem", str(P), "--n", "3", "--out", str(out), "--workers",
                     "1", "--progress", "none", "--shard-size", "3", "--batch-size", "3"]) == 0, capsys.readouterr().err
    st = read_manifest(out).settings
    assert st.problem == [{k: v for k, v in t.items()} for t in spec["tasks"]]
    assert st.task["frame_options"] == {"gripper_left_base_link": {"rot_weight": 0.0},
                                        "gripper_right_base_link": {"free_axis": "z"}}
    r = batchik.load_robot("talos")
    d = batchik.read_dataset(out, format="numpy")
    assert d["success"].all()
    got = frame_poses(str(r.urdf_path), True, st.frames, st.joint_names, d["q"], d["base_pose"])  # (N, F, 4, 4)
    want = pose7_to_matrix(__import__("torch").from_numpy(d["target"])).numpy()
    f = {name: i for i, name in enumerate(st.frames)}
    assert (np.linalg.norm(got[..., :3, 3] - want[..., :3, 3], axis=-1) <= 1e-5).all()

    def angle(a, b):
        return np.arccos(np.clip(np.einsum("...i,...i", a, b), -1, 1))

    for sole in ("left_sole_link", "right_sole_link"):
        R = np.einsum("nji,njk->nik", want[:, f[sole], :3, :3], got[:, f[sole], :3, :3])
        assert (np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)) <= 1e-4).all()
    hand = f["gripper_right_base_link"]
    assert (angle(got[:, hand, :3, 2], want[:, hand, :3, 2]) <= 1e-4).all()  # its z axis only
    assert (angle(got[:, hand, :3, 0], want[:, hand, :3, 0]) > 1e-2).any()  # the rest free
    left = f["gripper_left_base_link"]
    assert (angle(got[:, left, :3, 0], want[:, left, :3, 0]) > 1e-2).any()  # position only
    assert batchik.verify_dataset(out).ok


def test_a_shared_world_is_in_every_row_beside_its_own_obstacles():
    from batchik.datasets.worlds import row_world

    table = {"boxes": [{"pose": [0.0, 0.0, -0.05, 0, 0, 0, 1], "size": [2.0, 2.0, 0.1]}]}
    st, _ = dataset_settings("ur5", N, world=table, worlds=SPEC, shard_size=12, batch_size=6, seed=5)
    assert st.collision["world"] == batchik.World.from_dict(table).to_dict() and st.collision["worlds"] == SPEC
    drawn = sampled_row_worlds(st)
    for t in (0, 7, 23):
        w = row_world(st, t).row_dict(0)
        assert w["boxes"] == table["boxes"] and w["spheres"] == drawn[t]["spheres"]


def test_a_floating_humanoid_dataset_checks_self_collision(tmp_path):
    """Whole-body collisions (a tree on a floating base): every success clear on the real meshes by the
    independent reference, the free flyer built from the stored base pose."""
    import pinocchio as pin

    out = tmp_path / "talos"
    info = batchik.generate_dataset("talos", 4, out, shard_size=4, batch_size=4, seeds_per_target=2, seed=2,
                                    workers=1, progress="none", self_collision=True)
    st = read_manifest(out).settings
    assert st.floating_base and st.collision["self_collision"] and info.success_rate >= 0.75
    d = batchik.read_dataset(out, format="numpy")
    r = batchik.load_robot("talos")
    ref = reference_model(r, batchik.example_robot_data_dir() / "talos_data/srdf/talos.srdf")
    rotvec = np.array([pin.log3(pin.Quaternion(*np.roll(b[3:], 1)).matrix()) for b in d["base_pose"]])
    x = np.concatenate([d["base_pose"][:, :3], rotvec, d["q"]], axis=1)
    assert not ref.collides(x[d["success"]]).any()
    report = batchik.verify_dataset(out)
    assert report.ok and report.collision["self_collision"], report.lines()
