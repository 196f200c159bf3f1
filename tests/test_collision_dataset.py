"""Datasets with collision checking (issue 12): recorded settings, only collision-free successes,
resume refusals, workers, and ``verify`` re-checking every row with coal (judged here by the
independent reference of tests/collision_reference.py)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import batchik
from batchik.datasets import column_numpy, read_manifest
from batchik.datasets.manifest import file_sha256

from .collision_reference import reference_model, srdf_path
from .conftest import robot, run_cli_cases

SCENE = Path(__file__).resolve().parents[1] / "benchmarks" / "scenes" / "panda_cell.json"
# 40 Panda targets in the cell: 2 shards of 20, one piece each, 4 seeds per target.
SMALL = dict(shard_size=20, batch_size=20, seeds_per_target=4, seed=5, workers=1, progress="none",
             self_collision=True, world=str(SCENE))


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    out = tmp_path_factory.mktemp("coll") / "panda"
    info = batchik.generate_dataset("panda", 40, out, **SMALL)
    return out, info


def reference():
    # srdf=None in the dataset: the solver takes the SRDF example-robot-data ships, as the reference here
    return reference_model(robot("panda"), srdf_path("panda"), world=SCENE)


def test_the_settings_record_the_world_and_only_clear_rows_succeed(cell):
    out, info = cell
    st = read_manifest(out).settings
    assert st.collision == {"self_collision": True, "world": batchik.World.from_json(SCENE).to_dict(), "margin": 0.0,
                            "srdf": None, "srdf_sha256": None}
    meta = pq.read_table(out / "data" / "shard-00000.parquet").schema.metadata
    assert json.loads(meta[b"batchik.settings"])["collision"] == st.collision
    t = batchik.read_dataset(out)
    q, ok = column_numpy(t, "q"), column_numpy(t, "success")
    assert not (ok & reference().collides(q)).any()  # no success that collides on the real meshes
    assert info.success_rate >= 0.9  # targets are FK of collision-free configurations: reachable clear
    report = batchik.verify_dataset(out)
    assert report.ok, report.lines()
    assert report.collision == st.collision and report.colliding_rows == int((~ok & reference().collides(q)).sum())
    assert any(line.startswith("  collision  self and world (margin 0 m)") for line in report.lines())


def test_drawn_targets_come_from_collision_free_configurations(cell):
    out, _ = cell
    t = batchik.read_dataset(out)
    ok = column_numpy(t, "success")
    # every target is reached by a clear q: the solved ones by their row
    assert ok.mean() >= 0.9
    # and the drawing itself only keeps clear configurations (the same draws as a piece makes)
    from batchik.datasets.piece import clear_configurations

    q = clear_configurations(robot("panda"), read_manifest(out).settings.collision, 50, 17)
    assert q.shape == (50, 7) and not reference().collides(q.numpy()).any()
    assert torch.equal(q, clear_configurations(robot("panda"), read_manifest(out).settings.collision, 50, 17))


def colliding_q(r, ref) -> np.ndarray:
    q = r.sample(200, generator=99).numpy()
    return q[ref.collides(q)][0]


def test_verify_flags_a_row_rewritten_into_a_colliding_configuration(cell, tmp_path, capsys):
    out, _ = cell
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    r = robot("panda")
    path = bad / "data" / "shard-00001.parquet"
    t = pq.read_table(path)
    q, target = column_numpy(t, "q"), column_numpy(t, "target")
    ok = column_numpy(t, "success")
    row = int(np.nonzero(ok)[0][2])
    # A colliding q whose row is otherwise consistent: the target is its own FK, the errors
    # Pinocchio's; only the collision check can catch it.
    qc = colliding_q(r, reference())
    Tc = r.fk(torch.from_numpy(qc[None]))
    q[row] = qc
    target[row] = batchik.lie.matrix_to_pose7(Tc).numpy()[0]
    v = r.oracle.judge(qc[None], batchik.lie.pose7_to_matrix(torch.from_numpy(target[row : row + 1])).numpy(),
                       1e-5, 1e-4)
    assert v.success[0]
    pe, re = column_numpy(t, "pos_err"), column_numpy(t, "rot_err")
    pe[row], re[row] = v.pos_err[0], v.rot_err[0]

    def fixed(name, a):
        return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])

    for name, col in (("q", fixed("q", q)), ("target", fixed("target", target)), ("pos_err", pa.array(pe)),
                      ("rot_err", pa.array(re))):
        i = t.schema.get_field_index(name)
        t = t.set_column(i, t.schema.field(name), col)
    pq.write_table(t.replace_schema_metadata(t.schema.metadata), path, compression="zstd")
    m = json.loads((bad / "_manifest.json").read_text())
    m["shards"][1]["sha256"] = file_sha256(path)
    (bad / "_manifest.json").write_text(json.dumps(m))

    report = batchik.verify_dataset(bad)
    assert not report.ok and report.n_failures == 1 and not report.bad_shards
    f = report.failures[0]
    assert (f.shard, f.target_index, f.solution_index) == (1, 20 + row, 0)
    assert "collides" in f.reason and f.pos_err <= 1e-5
    from batchik import cli

    # in this process (tests/test_dataset.py runs `batchik verify` as a real process)
    capsys.readouterr()
    status = cli.main(["verify", str(bad)])
    stdout = capsys.readouterr().out
    assert status == 1 and "collides" in stdout and "BAD ROW" in stdout


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(margin=0.01), "collision.margin: 0.0 != 0.01"),
        (dict(self_collision=False), "collision.self_collision: True != False"),
        (dict(world={"spheres": [{"center": [0.5, 0.0, 0.5], "radius": 0.1}]}), "collision.world"),
        (dict(srdf=str(srdf_path("panda"))), "collision.srdf: None != "),
        (dict(self_collision=False, world=None), "collision.margin"),
    ],
)
def test_a_resume_with_other_collision_settings_is_refused(cell, change, message):
    out, _ = cell
    before = (out / "_manifest.json").read_text()
    with pytest.raises(batchik.DatasetError, match="other settings") as exc:
        batchik.generate_dataset("panda", 40, out, **{**SMALL, **change})
    assert message in str(exc.value)
    assert (out / "_manifest.json").read_text() == before


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(world=[{"spheres": []}, {"spheres": []}]), "per-row world"),
        (dict(srdf=str(srdf_path("panda"))), "srdf: given without self_collision"),
        (dict(margin=0.02), "margin: 0.02 m given without"),
        (dict(self_collision=True, margin=-0.1), "margin"),
        (dict(self_collision=True, srdf="nope.srdf"), "srdf: no file"),
        (dict(world="missing.json"), "world: no such file"),
    ],
)
def test_bad_collision_arguments_are_refused_before_anything_is_written(tmp_path, kwargs, message):
    with pytest.raises(batchik.errors.InputError, match=message):
        batchik.generate_dataset("panda", 10, tmp_path / "x", workers=1, progress="none", **kwargs)
    assert not (tmp_path / "x").exists()


def test_all_solutions_keep_only_clear_ones_and_pool_workers_agree(tmp_path):
    """``solutions="all"`` judges every kept solution with coal; a pool of 2 spawned workers (which
    reload the robot by name and get the collision settings with the piece) writes the same dataset."""
    args = dict(SMALL, shard_size=10, batch_size=5, seeds_per_target=6, solutions="all")
    batchik.generate_dataset("panda", 10, tmp_path / "one", **args)
    t = batchik.read_dataset(tmp_path / "one")
    q, ok = column_numpy(t, "q"), column_numpy(t, "success")
    assert not (ok & reference().collides(q)).any() and ok.sum() >= 10
    ti, si = column_numpy(t, "target_index"), column_numpy(t, "solution_index")
    assert sorted(set(ti)) == list(range(10))
    assert all(list(si[ti == k]) == list(range((ti == k).sum())) for k in range(10))
    assert batchik.verify_dataset(tmp_path / "one").ok
    batchik.generate_dataset("panda", 10, tmp_path / "two", **{**args, "workers": 2})
    assert batchik.read_dataset(tmp_path / "one").equals(batchik.read_dataset(tmp_path / "two"))


def test_the_dataset_command_takes_the_collision_flags(tmp_path):
    dataset = ["dataset", "--robot", "panda", "--n", "10", "--out", tmp_path / "d", "--seeds", "4", "--workers", "1",
               "--progress", "none", "--self-collision", "--world", SCENE]
    # the two commands one after the other in one process (the imports are paid once)
    out, bad = run_cli_cases([([*dataset, "--margin", "0.002"], tmp_path), (dataset, tmp_path)])
    assert out.returncode == 0, out.stderr
    assert "collision  self and world (margin 0.002 m)" in out.stdout
    st = read_manifest(tmp_path / "d").settings
    assert st.collision["margin"] == 0.002 and st.collision["world"] == batchik.World.from_json(SCENE).to_dict()
    assert bad.returncode == 2 and bad.stderr.startswith("batchik: error: --out:")
    assert "collision.margin: 0.002 != 0.0" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_a_scene_where_nothing_is_clear_is_an_error_naming_the_margin(tmp_path):
    # A sphere around the Panda's first moving link: with a 1 cm margin every configuration collides.
    walled = {"spheres": [{"center": [0.0, 0.0, 0.333], "radius": 0.12}]}
    with pytest.raises(batchik.DatasetError, match="margin 0.01 m"):
        batchik.generate_dataset("panda", 5, tmp_path / "x", **{**SMALL, "world": walled, "margin": 0.01})


# Ray workers with the collision settings: tests/test_dataset_ray.py (it shares that module's Ray session).


def test_colliding_solutions_are_dropped_and_a_target_left_without_keeps_one_failed_row():
    from batchik.datasets.piece import _drop_colliding
    from batchik.solver.distinct import DistinctSolutions

    r, ref = robot("panda"), reference()
    q = r.sample(200, generator=98).numpy()
    hit = ref.collides(q)
    clear, bad = q[~hit][:2], q[hit][:2]
    sols = DistinctSolutions(
        target_index=np.array([0, 0, 0, 1], dtype=np.int64), solution_index=np.array([0, 1, 2, 0], dtype=np.int32),
        q=np.stack([clear[0], bad[0], clear[1], bad[1]]), success=np.ones(4, dtype=bool),
        pos_err=np.arange(4.0), rot_err=np.arange(4.0),
    )
    out = _drop_colliding(r, {"self_collision": True, "world": str(SCENE), "margin": 0.0, "srdf": None}, sols)
    assert out.target_index.tolist() == [0, 0, 1] and out.solution_index.tolist() == [0, 1, 0]
    assert out.success.tolist() == [True, True, False] and out.pos_err.tolist() == [0.0, 2.0, 3.0]
    np.testing.assert_array_equal(out.q, np.stack([clear[0], clear[1], bad[1]]))
