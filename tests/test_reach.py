"""Reachability maps: the cells agree with an independent solve judged by a Pinocchio model of our
own, the query returns what the shards hold, an interrupted run resumes to identical files, the
inverse map's best base placement reaches the task, and bad input is one clear line."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pinocchio as pin
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import batchik
import batchik.reach as reach
from batchik.cli import main
from batchik.errors import DatasetError, InputError, UnknownRobotError

RES, N, SHARD, BATCH, SEED = 0.25, 8, 50, 25, 3
KW = dict(shard_size=SHARD, batch_size=BATCH, workers=1, progress="none")


@pytest.fixture(scope="module")
def ur5_map(tmp_path_factory):
    out = tmp_path_factory.mktemp("reach") / "ur5"
    return batchik.reachability("ur5", RES, N, out, SEED, **KW)


@pytest.fixture(scope="module")
def ur5():
    return batchik.load_robot("ur5", dtype=torch.float64)


def own_model(robot):
    """A Pinocchio model of the robot built here from its URDF, with the base and end frame ids."""
    model = pin.buildModelFromXML(robot.urdf_xml)
    return model, model.createData(), model.getFrameId(robot.base), model.getFrameId(robot.ee)


def own_fk_and_manipulability(robot, q):
    """End-frame poses ``(n, 4, 4)`` in the base frame and ``sqrt(det(J J^T))`` of ``q (n, dof)``
    from our own Pinocchio model (the UR5's joints are its first coordinates)."""
    model, data, base, ee = own_model(robot)
    T, w = [], []
    for qi in q:
        pin.computeJointJacobians(model, data, qi)
        pin.updateFramePlacements(model, data)
        T.append((data.oMf[base].inverse() * data.oMf[ee]).homogeneous)
        J = pin.getFrameJacobian(model, data, ee, pin.LOCAL)  # any frame: w does not depend on it
        w.append(np.sqrt(np.linalg.det(J @ J.T)))
    return np.array(T), np.array(w)


def pose_errors(T, target):
    pos = np.linalg.norm(T[:, :3, 3] - target[:, :3, 3], axis=1)
    R = np.einsum("nji,njk->nik", target[:, :3, :3], T[:, :3, :3])
    rot = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    return pos, rot


def rotations(quat):
    return np.array([pin.Quaternion(q[3], q[0], q[1], q[2]).toRotationMatrix() for q in quat])


def test_cells_agree_with_an_independent_solve(ur5_map, ur5):
    m = ur5_map
    rng = np.random.default_rng(0)
    cells = rng.choice(len(m.voxels) * N, size=50, replace=False)
    row, o = np.divmod(cells, N)
    T = np.zeros((50, 4, 4))
    T[:, :3, :3] = rotations(reach.orientation_set(N)[o])
    T[:, :3, 3] = RES * m.voxels[row]  # the voxel centres, from their grid index
    T[:, 3, 3] = 1
    res = batchik.solve(ur5, torch.from_numpy(T), seeds_per_target=16, generator=123)
    fk, _ = own_fk_and_manipulability(ur5, res.q.numpy())
    pos, rot = pose_errors(fk, T)
    ours = res.success.numpy()
    assert np.array_equal(ours, (pos <= 1e-5) & (rot <= 1e-4))  # our own model's verdict
    agree = (ours == m.reached[row, o]).sum()
    assert 8 < ours.sum() < 50  # (both kinds of cell are in the sample)
    assert agree >= 48, f"{50 - agree} of 50 cells disagree"


def test_each_voxels_best_solution_reaches_its_cell_with_its_manipulability(ur5_map, ur5):
    m = ur5_map
    rows = np.nonzero(m.orientation >= 0)[0][:40]
    T = np.zeros((len(rows), 4, 4))
    T[:, :3, :3] = rotations(m.orientations[m.orientation[rows]])
    T[:, :3, 3], T[:, 3, 3] = m.centers[rows], 1
    fk, w = own_fk_and_manipulability(ur5, m.q[rows])
    pos, rot = pose_errors(fk, T)
    assert (pos <= 1e-5).all() and (rot <= 1e-4).all()
    assert m.reached[rows, m.orientation[rows]].all()
    np.testing.assert_allclose(m.manipulability[rows], w, rtol=1e-9)
    # a voxel with no reached cell has no best solution; the fraction is what the cells say
    assert np.isnan(m.manipulability[m.orientation < 0]).all()
    assert np.array_equal(m.fraction, m.reached.mean(1))


def test_the_reach_sphere_holds_every_configuration(ur5):
    centre, radius = reach.reach_sphere(ur5)
    p = ur5.fk(ur5.sample(4000, generator=1))[:, :3, 3].numpy()
    far = np.linalg.norm(p - centre, axis=1).max()
    assert far <= radius
    assert far >= 0.9 * radius  # and it is not far from the tightest


def test_the_query_returns_the_stored_cells(ur5_map):
    m = ur5_map
    table = pq.read_table(m.path / "data" / "shard-00001.parquet")  # the shard itself, not ReachMap
    vox = np.array(table.column("voxel").to_pylist())
    reached = np.array(table.column("reached").to_pylist())
    frac = table.column("fraction").to_numpy()
    rng = np.random.default_rng(1)
    k = len(vox)
    o = rng.integers(0, N, size=k)
    T = np.zeros((k, 4, 4))
    # a little off the cell (a few cm, a few degrees): still its nearest voxel and orientation
    tilt = np.array([pin.exp3(rng.normal(size=3) * 0.02) for _ in range(k)])
    T[:, :3, :3] = rotations(reach.orientation_set(N)[o]) @ tilt
    T[:, :3, 3] = RES * vox + rng.uniform(-0.1, 0.1, size=(k, 3))
    T[:, 3, 3] = 1
    q = m.query(T)
    assert q.mapped.all()
    assert np.array_equal(q.voxel, vox) and np.array_equal(q.orientation, o)
    assert np.array_equal(q.fraction, frac)
    assert np.array_equal(q.reached, reached[np.arange(k), o])
    seven = m.query(batchik.lie.matrix_to_pose7(torch.from_numpy(T)).numpy())  # (P, 7) the same
    assert np.array_equal(seven.reached, q.reached)
    far = m.query(np.array([[5.0, 0, 0, 0, 0, 0, 1]]))  # outside the grid
    assert not far.mapped[0] and far.fraction[0] == 0 and not far.reached[0]


def test_an_interrupted_run_resumes_to_identical_files(ur5_map, tmp_path, monkeypatch):
    out = tmp_path / "killed"
    calls = {"n": 0}
    real = reach.write_manifest

    def stop_after_two_shards(directory, manifest):
        calls["n"] += 1
        if calls["n"] == 4:  # the settings, shard 0, shard 1: then Ctrl-C
            raise KeyboardInterrupt
        return real(directory, manifest)

    monkeypatch.setattr(reach, "write_manifest", stop_after_two_shards)
    with pytest.raises(KeyboardInterrupt):
        batchik.reachability("ur5", RES, N, out, SEED, **KW)
    monkeypatch.undo()
    assert len(json.loads((out / "_manifest.json").read_text())["shards"]) == 2
    with pytest.raises(DatasetError, match="unfinished"):
        batchik.ReachMap.load(out)
    part = batchik.ReachMap.load(out, partial=True)  # the finished shards: the first 2 * SHARD voxels
    assert np.array_equal(part.reached, ur5_map.reached[:2 * SHARD])
    (out / "data" / ".shard-00003.parquet.tmp").write_bytes(b"half a shard")  # what a kill leaves
    (out / "data" / "shard-00001.parquet").write_bytes(b"altered")  # made again
    again = batchik.reachability("ur5", RES, N, out, SEED, **KW)
    assert again.run.shards_kept == 1 and again.run.shards_written == 4
    ref = ur5_map.path
    names = sorted(p.relative_to(ref).as_posix() for p in ref.rglob("*") if p.is_file())
    assert names == sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    for name in names:
        if name != ".batchik.lock":
            assert (ref / name).read_bytes() == (out / name).read_bytes(), name
    with pytest.raises(DatasetError, match="other settings"):
        batchik.reachability("ur5", RES, N, out, SEED + 1, **KW)


def test_the_inverse_map_places_the_base_where_the_task_is_reached(ur5_map, ur5):
    rng = np.random.default_rng(2)
    q = ur5.sample(600, generator=4)
    local = ur5.fk(q).numpy()
    d = np.linalg.norm(local[:, :3, 3] - np.asarray(ur5_map.settings.centre), axis=1)
    local = local[(d > 0.3) & (d < 0.6)][:20]  # a task in the arm's comfortable shell
    yaw = 0.8
    wMb = np.eye(4)
    wMb[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    wMb[:3, 3] = [1.5, -0.7, 0.0]
    task = wMb @ local  # (P, 4, 4) in the world; the base placement that made it is not told
    task[:, :3, 3] += rng.normal(scale=0.01, size=(len(task), 3))
    placements = ur5_map.inverse(task, yaws=16)
    assert placements.fraction[0] == placements.fraction.max()
    assert placements.fraction[0] >= 0.95
    best = placements.best
    in_base = np.linalg.inv(best) @ task
    res = batchik.solve(ur5, torch.from_numpy(in_base), seeds_per_target=8, generator=5)
    assert res.success.double().mean() >= 0.95
    # and the ranking means something: a placement the map rates poorly does reach less
    poor = np.nonzero((placements.fraction > 0.2) & (placements.fraction < 0.5))[0][0]
    res = batchik.solve(ur5, torch.from_numpy(np.linalg.inv(placements.base_poses[poor]) @ task), seeds_per_target=8,
                        generator=5)
    assert res.success.double().mean() < 0.7
    assert placements.fraction[-1] == 0
    given = ur5_map.inverse(task, candidates=np.stack([np.eye(4), wMb]))  # explicit candidates: the true one wins
    assert np.array_equal(given.best, wMb) and given.fraction[0] > given.fraction[1]


def test_verify_re_solves_a_sample_and_finds_a_bad_row(ur5_map, tmp_path, capsys):
    assert main(["verify", str(ur5_map.path)]) == 0
    assert "OK" in capsys.readouterr().out
    bad = tmp_path / "bad"
    shutil.copytree(ur5_map.path, bad)
    shard = bad / "data" / "shard-00000.parquet"
    table = pq.read_table(shard)
    frac = table.column("fraction").to_numpy().copy()
    frac[3] = 1.0 - frac[3] if frac[3] != 0.5 else 0.25  # a fraction the cells do not give
    table = table.set_column(table.schema.get_field_index("fraction"), table.schema.field("fraction"), pa.array(frac))
    pq.write_table(table, shard)
    manifest = json.loads((bad / "_manifest.json").read_text())
    manifest["shards"][0]["sha256"] = batchik.io.file_sha256(shard)
    (bad / "_manifest.json").write_text(json.dumps(manifest))
    report = reach.verify_reachability(bad, sample=10)
    assert not report.ok and report.n_bad_rows == 1 and "voxel 3 " in report.bad_rows[0]
    shard.write_bytes(b"not parquet")
    report = reach.verify_reachability(bad, sample=0)
    assert not report.ok and "altered" in report.bad_shards[0]


@pytest.mark.parametrize("kwargs, argument", [
    ({"resolution": 0}, "resolution"), ({"resolution": -0.1}, "resolution"), ({"orientations": 0}, "orientations"),
])
def test_bad_input_is_refused_before_anything_is_written(tmp_path, kwargs, argument):
    out = tmp_path / "m"
    with pytest.raises(InputError) as info:
        batchik.reachability("ur5", out=out, **{**dict(resolution=RES, orientations=N), **kwargs}, **KW)
    assert info.value.argument == argument and str(info.value).startswith(f"{argument}: ")
    assert not out.exists()
    with pytest.raises(UnknownRobotError, match="ur55"):
        batchik.reachability("ur55", RES, N, out, **KW)
    assert not out.exists()


@pytest.mark.parametrize("flags, words", [
    (["--resolution", "0"], "--resolution: expected a finite number > 0"),
    (["--orientations", "0"], "--orientations: expected an int in [1"),
    (["--robot", "ur55"], "'ur55' is neither a bundled robot"),
])
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys, flags, words):
    args = ["reach", "--robot", "ur5", "--out", str(tmp_path / "m"), "--progress", "none", *flags]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("batchik: error: ") and words in err
    assert not (tmp_path / "m").exists()


def test_cli_reach_resumes_a_finished_map_to_nothing(ur5_map, tmp_path, capsys):
    out = tmp_path / "m"
    shutil.copytree(ur5_map.path, out)
    args = ["reach", "--robot", "ur5", "--resolution", str(RES), "--orientations", str(N), "--out", str(out),
            "--seed", str(SEED), "--shard-size", str(SHARD), "--batch-size", str(BATCH), "--workers", "1"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "224 inside the reach sphere" in text and "nothing left to do" in text


def test_the_orientation_set_covers_so3_better_than_random_draws():
    q = reach.orientation_set(50)
    assert np.allclose(np.linalg.norm(q, axis=1), 1) and (q[:, 3] >= 0).all()
    assert np.array_equal(q, reach.orientation_set(50))
    probe = np.random.default_rng(0).normal(size=(4000, 4))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)

    def covering(s):  # the largest angle from a probe rotation to its nearest of the set [rad]
        return (2 * np.arccos(np.clip(np.abs(probe @ s.T).max(1), 0, 1))).max()

    drawn = np.random.default_rng(1).normal(size=(50, 4))
    assert covering(q) < 0.85 * covering(drawn / np.linalg.norm(drawn, axis=1, keepdims=True))


def test_the_plots_draw_a_slice_and_a_cloud(ur5_map):
    pytest.importorskip("matplotlib")
    from batchik.plots import reach_scatter, reach_slice

    fig = reach_slice(ur5_map, "z", 0.0)
    image = fig.axes[0].images[0].get_array()
    frac, _, _, at = ur5_map.slice("z", 0.0)
    assert at == 0.0 and np.ma.allequal(image, frac.T)
    fig = reach_scatter(ur5_map, min_fraction=0.5)
    assert len(fig.axes[0].collections[0].get_offsets()) == int((ur5_map.fraction > 0.5).sum())
    with pytest.raises(batchik.InputTypeError, match="reach_map"):
        reach_slice("not a map")
