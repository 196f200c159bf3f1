"""Datasets: the Parquet contract, resume (nothing lost, nothing doubled), refusals, verification."""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import shutil
import subprocess
import sys

import numpy as np
import pyarrow as pa
from hypothesis import given
from hypothesis import strategies as st
import pyarrow.parquet as pq
import pytest
import torch

import batchik
from batchik.datasets import column_numpy, read_manifest
from batchik.datasets.manifest import file_sha256
from batchik.datasets.progress import Progress
from batchik.datasets.settings import piece_seeds

from .conftest import robot, run_cli_cases

# A small UR5 dataset: 3 shards of 40 targets, pieces of 20, 4 seeds per target.
SMALL = dict(shard_size=40, batch_size=20, seeds_per_target=4, seed=7, workers=1, progress="none")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "ur5"
    info = batchik.generate_dataset("ur5", 120, out, **SMALL)
    return out, info


def interrupted_copy(out, dest):
    """A copy of the dataset ``out`` at ``dest`` as a kill after its first shard leaves it: only
    shard 0 in the manifest, shard 1's file gone. Returns ``dest``."""
    shutil.copytree(out, dest)
    m = json.loads((dest / "_manifest.json").read_text())
    m["shards"] = [s for s in m["shards"] if s["index"] == 0]
    (dest / "_manifest.json").write_text(json.dumps(m))
    (dest / "data" / "shard-00001.parquet").unlink()
    return dest


def same_dataset(a, b) -> None:
    """Same rows, order and values, byte-identical shard files, identical manifests."""
    assert batchik.read_dataset(a).equals(batchik.read_dataset(b), check_metadata=True)
    ma, mb = read_manifest(a), read_manifest(b)
    assert ma == mb
    for rec in ma.shards.values():
        assert file_sha256(a / rec.file) == file_sha256(b / rec.file) == rec.sha256
    assert (a / "_manifest.json").read_text() == (b / "_manifest.json").read_text()


def test_shards_hold_the_documented_columns_and_metadata(small):
    out, info = small
    r = robot("ur5")
    assert sorted(p.name for p in out.iterdir()) == [".batchik.lock", "_manifest.json", "data"]
    assert sorted(p.name for p in (out / "data").iterdir()) == [f"shard-0000{i}.parquet" for i in range(3)]
    table = pq.read_table(out / "data" / "shard-00001.parquet")
    s = table.schema
    assert s.names == list(batchik.datasets.COLUMNS)
    assert s.field("target_index").type == pa.int64() and s.field("solution_index").type == pa.int32()
    assert s.field("target").type == pa.list_(pa.float64(), 7)
    assert s.field("q").type == pa.list_(pa.float64(), r.dof)
    assert s.field("success").type == pa.bool_()
    assert s.field("pos_err").type == s.field("rot_err").type == pa.float64()
    meta = s.metadata
    assert json.loads(meta[b"batchik.joint_names"]) == list(r.joint_names)
    assert meta[b"batchik.ee"] == b"tool0" and meta[b"batchik.base"] == r.base.encode()
    assert meta[b"batchik.urdf_sha256"].decode() == batchik.datasets.settings.sha256_text(r.urdf_xml)
    assert meta[b"batchik.shard"] == b"1" and float(meta[b"batchik.pos_tol"]) == 1e-5
    # best mode: one row per target, global indices in order
    assert column_numpy(table, "target_index").tolist() == list(range(40, 80))
    assert not column_numpy(table, "solution_index").any()
    assert info.targets == info.rows == 120 and info.shards_written == 3 and info.shards_kept == 0


def test_rows_are_what_pinocchio_says_of_reachable_targets(small):
    out, _ = small
    t = batchik.read_dataset(out)
    r = robot("ur5")
    q, target = column_numpy(t, "q"), column_numpy(t, "target")
    assert np.allclose(np.linalg.norm(target[:, 3:], axis=1), 1.0, atol=1e-12)  # unit xyzw quaternions
    v = r.oracle.judge(q, batchik.lie.pose7_to_matrix(torch.from_numpy(target)).numpy(), 1e-5, 1e-4)
    assert np.array_equal(v.success, column_numpy(t, "success"))
    assert np.array_equal(v.pos_err, column_numpy(t, "pos_err"))
    assert column_numpy(t, "success").mean() >= 0.97  # FK of random q: reachable
    assert bool(r.within_limits(torch.from_numpy(q)).all())


def test_the_same_seed_gives_the_same_dataset_and_another_seed_another(small, tmp_path):
    out, _ = small
    batchik.generate_dataset("ur5", 120, tmp_path / "again", **SMALL)
    same_dataset(out, tmp_path / "again")
    batchik.generate_dataset("ur5", 40, tmp_path / "other", **{**SMALL, "seed": 8})
    a = column_numpy(batchik.read_dataset(out), "target")[:40]
    assert not np.allclose(a, column_numpy(batchik.read_dataset(tmp_path / "other"), "target"))


def test_resume_makes_only_the_missing_shards_and_ends_identical(small, tmp_path):
    out, _ = small
    # As a kill leaves it: shard 1 not in the manifest, shard 2 renamed but unrecorded, a temp file.
    part = interrupted_copy(out, tmp_path / "part")
    (part / "data" / ".shard-00003.parquet.tmp").write_bytes(b"half a file")
    info = batchik.generate_dataset("ur5", 120, part, **SMALL)
    assert (info.shards_kept, info.shards_written, info.rows_written) == (1, 2, 80)
    assert not list(part.rglob("*.tmp"))
    same_dataset(out, part)
    # A finished shard whose file was altered is made again, not trusted.
    with open(part / "data" / "shard-00000.parquet", "r+b") as f:
        f.seek(100)
        f.write(b"\0\0\0\0")
    info = batchik.generate_dataset("ur5", 120, part, **SMALL)
    assert (info.shards_kept, info.shards_written) == (2, 1)
    same_dataset(out, part)
    # Finished: running it again does nothing.
    assert batchik.generate_dataset("ur5", 120, part, **SMALL).shards_written == 0


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(robot="ur10"), "robot: 'ur5' != 'ur10'"),
        (dict(seed=8), "seed: 7 != 8"),
        (dict(seeds_per_target=5), "solve.seeds_per_target: 4 != 5"),
        (dict(n=121), "n: 120 != 121"),
        (dict(solutions="all"), "solutions: 'best' != 'all'"),
        (dict(pos_tol=1e-4), "solve.pos_tol"),
    ],
)
def test_a_resume_with_other_settings_is_refused(small, change, message):
    out, _ = small
    args = {"robot": "ur5", "n": 120, **SMALL, **change}
    before = (out / "_manifest.json").read_text()
    with pytest.raises(batchik.DatasetError, match="other settings") as exc:
        batchik.generate_dataset(args.pop("robot"), args.pop("n"), out, **args)
    assert message in str(exc.value)
    assert (out / "_manifest.json").read_text() == before


def test_a_directory_that_is_not_a_dataset_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(batchik.DatasetError, match="not a batchik dataset"):
        batchik.generate_dataset("ur5", 10, tmp_path, progress="none")
    with pytest.raises(batchik.DatasetError, match="no _manifest.json"):
        batchik.verify_dataset(tmp_path)
    with pytest.raises(batchik.DatasetError, match="no _manifest.json"):
        batchik.read_dataset(tmp_path)


@pytest.mark.parametrize(
    "kwargs, exc, message",
    [
        (dict(n=0), batchik.InputError, "n: expected an int >= 1"),
        (dict(n=None), batchik.InputError, "n: the number of targets"),
        (dict(shard_size=0), batchik.InputError, "shard_size"),
        (dict(solutions="some"), batchik.InputError, "solutions: expected one of 'best', 'all'"),
        (dict(seed=-1), batchik.InputError, "seed"),
        (dict(engine="spark"), batchik.InputError, "engine: expected one of 'local', 'ray'"),
        (dict(workers=0), batchik.InputError, "workers"),
        (dict(address="ray://x:1"), batchik.InputError, "address: only the ray engine"),
        (dict(distinct_tol=-1.0), batchik.InputError, "distinct_tol"),
        (dict(max_iter=3), batchik.InputTypeError, "unknown setting"),
        (dict(targets=np.zeros((3, 5))), batchik.InputError, "targets: expected shape"),
        (dict(n=5, targets=np.tile([0.3, 0, 0.3, 0, 0, 0, 1.0], (4, 1))), batchik.InputError, "n: 5 targets"),
        (dict(targets="missing.npy"), batchik.InputError, "targets: no file"),
        (dict(costs=[batchik.PostureCost(torch.zeros(6))]), batchik.InputError, "costs: datasets do not take cost"),
        (dict(config=batchik.SolveConfig(costs=[batchik.LimitMarginCost(margin=0.2)])), batchik.InputError, "config.costs"),
        (dict(engine="ray", workers=0), batchik.InputError, "workers"),
        (dict(progress="loud"), batchik.InputError, "progress"),
        (dict(engine="ray", address=6379), batchik.InputTypeError, "address: expected a Ray address string"),
    ],
)
def test_bad_arguments_raise_errors_that_name_them(tmp_path, kwargs, exc, message):
    """...before anything is written: the output directory is not even created."""
    args = {"n": 10, "progress": "none", **kwargs}
    n = args.pop("n")
    with pytest.raises(exc, match=message):
        batchik.generate_dataset("ur5", n, tmp_path / "d", **args)
    assert not (tmp_path / "d").exists()
    (tmp_path / "e").mkdir()
    with pytest.raises(exc, match=message):  # an existing empty directory stays empty
        batchik.generate_dataset("ur5", n, tmp_path / "e", **args)
    assert list((tmp_path / "e").iterdir()) == []


def test_dataset_settings_refuse_costs_and_no_costs_is_fine():
    with pytest.raises(batchik.InputError, match="costs: datasets do not take cost terms"):
        batchik.datasets.dataset_settings("ur5", 10, costs=[batchik.PostureCost(torch.zeros(6))])
    settings, _ = batchik.datasets.dataset_settings("ur5", 10, costs=())
    assert settings.solve.costs == () and json.dumps(settings.to_json())


def test_user_targets_are_stored_as_given_and_recorded_by_hash(tmp_path):
    r = robot("ur5")
    T = r.fk(r.sample(30, generator=3)).numpy()
    T[17, :3, 3] = [3.0, 0.0, 0.0]  # out of reach: its row stays, with success False
    np.save(tmp_path / "T.npy", T)
    info = batchik.generate_dataset("ur5", None, tmp_path / "d", targets=tmp_path / "T.npy", shard_size=16,
                                    workers=1, progress="none")
    t = batchik.read_dataset(tmp_path / "d")
    back = batchik.lie.pose7_to_matrix(torch.from_numpy(column_numpy(t, "target"))).numpy()
    assert np.allclose(back, T, atol=1e-12)
    assert column_numpy(t, "target_index").tolist() == list(range(30))
    ok = column_numpy(t, "success")
    assert not ok[17] and column_numpy(t, "pos_err")[17] > 1.0 and ok.sum() >= 28
    assert info.targets == 30 and info.solved == ok.sum() and info.settings.targets_sha256 is not None
    T2 = T.copy()
    T2[0, 0, 3] += 0.01  # other targets, same everything else
    with pytest.raises(batchik.DatasetError, match="targets_sha256"):
        batchik.generate_dataset("ur5", None, tmp_path / "d", targets=T2, shard_size=16, workers=1, progress="none")


def _rewrite(path, table):
    pq.write_table(table, path, compression="zstd")


def test_verify_reports_tampered_missing_and_unfinished_shards(small, tmp_path):
    out, _ = small
    report = batchik.verify_dataset(out)
    assert report.ok and report.rows == report.targets == 120 and report.shards_checked == 3
    assert report.pos_err["max"] <= 1e-5 and set(report.pos_err) == {"p50", "p90", "p99", "max"}

    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    # 1. A row's q moved by 1e-3 rad, file hash updated in the manifest: only re-judging catches it.
    path = bad / "data" / "shard-00001.parquet"
    t = pq.read_table(path)
    q = column_numpy(t, "q")
    q[5, 0] += 1e-3
    qcol = pa.FixedSizeListArray.from_arrays(pa.array(q.reshape(-1)), q.shape[1])
    _rewrite(path, t.set_column(t.schema.get_field_index("q"), t.schema.field("q"), qcol))
    m = json.loads((bad / "_manifest.json").read_text())
    m["shards"][1]["sha256"] = file_sha256(path)
    (bad / "_manifest.json").write_text(json.dumps(m))
    report = batchik.verify_dataset(bad)
    assert not report.ok and report.n_failures == 1 and not report.bad_shards
    f = report.failures[0]
    assert (f.shard, f.target_index, f.solution_index) == (1, 45, 0) and "fails its tolerance" in f.reason
    # 2. Bytes changed behind the manifest's back; 3. a shard gone; 4. a row doubled.
    with open(bad / "data" / "shard-00000.parquet", "r+b") as fh:
        fh.seek(200)
        fh.write(b"\xff\xff")
    (bad / "data" / "shard-00002.parquet").unlink()
    report = batchik.verify_dataset(bad)
    assert set(report.bad_shards) == {0, 2}
    assert "altered" in report.bad_shards[0] and "missing" in report.bad_shards[2]
    assert "BAD SHARD" in "\n".join(report.lines()) and "FAILED" in report.lines()[-1]

    dup = tmp_path / "dup"
    shutil.copytree(out, dup)
    t = pq.read_table(dup / "data" / "shard-00000.parquet")
    _rewrite(dup / "data" / "shard-00000.parquet", pa.concat_tables([t, t.slice(3, 1)]))
    m = json.loads((dup / "_manifest.json").read_text())
    m["shards"][0]["sha256"] = file_sha256(dup / "data" / "shard-00000.parquet")
    (dup / "_manifest.json").write_text(json.dumps(m))
    report = batchik.verify_dataset(dup)
    assert "target_index does not run through" in report.bad_shards[0]

    # The command exits non-zero and names the bad rows and shards.
    no = subprocess.run([sys.executable, "-m", "batchik.cli", "verify", str(bad)], capture_output=True, text=True)
    assert no.returncode == 1 and "BAD ROW" in no.stdout and "BAD SHARD" in no.stdout


def test_an_unfinished_dataset_is_reported_and_read_only_on_request(small, tmp_path):
    out, _ = small
    part = tmp_path / "part"
    shutil.copytree(out, part)
    m = json.loads((part / "_manifest.json").read_text())
    m["shards"] = m["shards"][:2]
    (part / "_manifest.json").write_text(json.dumps(m))
    report = batchik.verify_dataset(part)
    assert not report.ok and "not finished" in report.bad_shards[2]
    with pytest.raises(batchik.DatasetError, match="unfinished"):
        batchik.read_dataset(part)
    t = batchik.read_dataset(part, ["target_index", "q"], partial=True)
    assert t.column_names == ["target_index", "q"] and t.num_rows == 80


def test_progress_shows_rate_success_and_eta():
    log = io.StringIO()
    p = Progress(1000, done=200, rows=200, solved=190, mode="log", stream=log, interval=0.0)
    p.update(100, 100, 99)
    p.close()
    lines = log.getvalue().splitlines()
    assert len(lines) == 2
    assert "300/1,000 targets (30.0%)" in lines[-1] and "rows/s" in lines[-1] and "ETA" in lines[-1]
    assert "success 96.33%" in lines[-1]

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    term = Terminal()
    p = Progress(1000, mode="auto", stream=term)
    p.update(500, 700, 500)
    p.close()
    assert p.mode == "bar" and "target" in term.getvalue() and "rows/s" in term.getvalue()


def test_the_commands_refuse_bad_input_in_one_line(small, tmp_path):
    out, _ = small
    # both commands in one real process (the imports are paid once)
    other, missing = run_cli_cases([
        (["dataset", "--robot", "ur5", "--n", "120", "--out", out, "--seeds", "5", "--progress", "none"], tmp_path),
        (["verify", tmp_path], tmp_path),
    ])
    assert other.returncode == 2 and other.stderr.startswith("batchik: error: --out:")
    assert "other settings" in other.stderr and len(other.stderr.strip().splitlines()) == 1
    assert missing.returncode == 2 and "no _manifest.json" in missing.stderr


@given(n=st.integers(1, 500), shard=st.integers(1, 120), batch=st.integers(1, 150))
def test_shards_and_pieces_cover_every_target_once_in_order(n, shard, batch):
    settings, _ = ur5_settings()
    s = dataclasses.replace(settings, n=n, shard_size=shard, batch_size=min(batch, shard))
    ranges = [r for k in range(s.n_shards) for r in s.pieces(k)]
    assert ranges[0][0] == 0 and ranges[-1][1] == n
    assert all(a < b for a, b in ranges) and all(b == c for (_, b), (c, _) in zip(ranges, ranges[1:]))
    assert all(b - a <= s.batch_size for a, b in ranges)
    seeds = {piece_seeds(1, k, p) for k in range(s.n_shards) for p in range(len(s.pieces(k)))}
    assert len(seeds) == len(ranges)  # every piece draws its own randomness


@functools.lru_cache(maxsize=1)
def ur5_settings():
    return batchik.datasets.dataset_settings("ur5", 10)


def test_a_free_axis_dataset_records_its_kind_and_verify_rejudges_it(tmp_path):
    out = tmp_path / "free"
    info = batchik.generate_dataset("ur5", 30, out, free_axis="z", **{**SMALL, "shard_size": 15, "batch_size": 15})
    assert info.success_rate >= 0.95
    assert read_manifest(out).settings.task == {"free_axis": "z"}
    report = batchik.verify_dataset(out)
    assert report.ok, report.lines()
    table = batchik.read_dataset(out)
    q = column_numpy(table, "q")
    T = batchik.lie.pose7_to_matrix(torch.from_numpy(column_numpy(table, "target"))).numpy()
    F = robot("ur5").oracle.fk(q)
    angle = np.arccos(np.clip((F[:, :3, 2] * T[:, :3, 2]).sum(-1), -1, 1))
    np.testing.assert_allclose(column_numpy(table, "rot_err"), angle, atol=2e-7)  # the axis angle, not the pose's
    with pytest.raises(batchik.DatasetError, match="task"):
        batchik.generate_dataset("ur5", 30, out, free_axis="x", **{**SMALL, "shard_size": 15, "batch_size": 15})


# --- the folder as other tools see it, old layouts, read-only folders, full disks, one writer ---


def test_parquet_readers_read_the_folder_directly(small, tmp_path, monkeypatch):
    """pandas, pyarrow, polars and Hugging Face datasets read DIR/data (pandas and pyarrow DIR too):
    the same rows as read_dataset, in target order."""
    import pandas as pd
    import pyarrow.dataset as pads

    polars = pytest.importorskip("polars")
    hf = pytest.importorskip("datasets")
    out, _ = small
    want = batchik.read_dataset(out)
    ti = column_numpy(want, "target_index")
    for folder in (out, out / "data"):
        df = pd.read_parquet(folder)
        assert df["target_index"].tolist() == ti.tolist() and list(df.columns) == list(batchik.datasets.COLUMNS)
        assert pads.dataset(folder).to_table().equals(want)
    pl_df = polars.read_parquet(out / "data")
    assert pl_df["target_index"].to_list() == ti.tolist()
    assert np.array_equal(np.stack(pl_df["q"].to_list()), column_numpy(want, "q"))
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")  # no network: the parquet builder is packaged
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    train = hf.load_dataset("parquet", data_dir=str(out / "data"), cache_dir=str(tmp_path / "hf"))["train"]
    assert train["target_index"] == ti.tolist() and train.column_names == list(batchik.datasets.COLUMNS)


def _as_old_layout(src, dst):
    """A copy of a dataset as batchik wrote it before DIR/data: DIR/manifest.json, shards beside it."""
    shutil.copytree(src, dst)
    m = json.loads((dst / "_manifest.json").read_text())
    for rec in m["shards"]:
        (dst / rec["file"]).rename(dst / rec["file"].removeprefix("data/"))
        rec["file"] = rec["file"].removeprefix("data/")
    (dst / "manifest.json").write_text(json.dumps(m, sort_keys=True, indent=1) + "\n")
    (dst / "_manifest.json").unlink()
    (dst / ".batchik.lock").unlink()
    (dst / "data").rmdir()
    return m


def test_old_layout_datasets_still_verify_read_and_resume(small, tmp_path):
    out, _ = small
    old = tmp_path / "old"
    m = _as_old_layout(out, old)
    assert batchik.verify_dataset(old).ok
    assert batchik.read_dataset(old).equals(batchik.read_dataset(out))
    assert batchik.generate_dataset("ur5", 120, old, **SMALL).shards_written == 0  # finished: nothing to do
    # Unfinished (shard 2 not recorded): the resume makes it in the old layout, as the rest.
    m["shards"] = m["shards"][:2]
    (old / "manifest.json").write_text(json.dumps(m))
    (old / "shard-00002.parquet").unlink()
    info = batchik.generate_dataset("ur5", 120, old, **SMALL)
    assert (info.shards_kept, info.shards_written) == (2, 1)
    assert (old / "shard-00002.parquet").is_file() and not (old / "_manifest.json").exists()
    assert not (old / "data").exists()
    assert batchik.verify_dataset(old).ok
    assert batchik.read_dataset(old).equals(batchik.read_dataset(out), check_metadata=True)


def _snapshot(folder):
    return {p: (p.stat().st_ino, p.stat().st_mtime_ns, p.stat().st_size) for p in sorted(folder.rglob("*"))}


def test_a_finished_dataset_in_a_read_only_folder_verifies_and_resumes_to_nothing(small, tmp_path):
    """Nothing is written, created or replaced (checked by inode and mtime: the permission bits
    alone do not stop root)."""
    import stat

    out, _ = small
    ro = tmp_path / "ro"
    shutil.copytree(out, ro)
    (ro / ".batchik.lock").unlink()
    before = _snapshot(ro)
    folders = [ro, ro / "data"]
    for p in before:
        p.chmod(0o444) if p.is_file() else None
    for f in folders:
        f.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        info = batchik.generate_dataset("ur5", 120, ro, **SMALL)
        assert (info.shards_written, info.shards_kept, info.rows) == (0, 3, 120)
        assert batchik.verify_dataset(ro).ok
        assert _snapshot(ro) == before
    finally:
        for f in folders:
            f.chmod(0o755)


def test_a_full_disk_is_a_run_failure_naming_the_file(tmp_path, monkeypatch, capsys):
    import errno

    from batchik import cli
    from batchik.datasets import manifest as manifest_module
    from batchik.datasets.manifest import StorageError

    def full(table, where, **kwargs):
        where.write(b"PAR1")  # part of a file, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(manifest_module.pq, "write_table", full)
    with pytest.raises(StorageError, match=r"cannot write '.*shard-00000\.parquet': No space left on device"):
        batchik.generate_dataset("ur5", 20, tmp_path / "lib", shard_size=10, seeds_per_target=2, workers=1,
                                 progress="none")
    assert not list((tmp_path / "lib").rglob("*.tmp"))  # no half-written file stays
    status = cli.main(["dataset", "--robot", "ur5", "--n", "20", "--shard-size", "10", "--seeds", "2",
                       "--workers", "1", "--progress", "none", "--out", str(tmp_path / "cli")])
    line = _one_line(capsys)
    assert status == 1, line  # the run failed; its input was fine (2)
    assert "shard-00000.parquet" in line and "No space left on device" in line and "resume" in line


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_a_second_writer_is_refused_at_once_naming_the_first(tmp_path, capsys):
    """Two processes: a `batchik dataset` run holds the folder; a second run (here, in this
    process) is refused with its pid and host; once the first is killed, its stale lock file
    blocks nobody."""
    import os
    import signal
    import socket
    import time

    from batchik import cli
    from batchik.datasets.lock import LOCK, lock_dataset

    out = tmp_path / "d"
    args = ["dataset", "--robot", "ur5", "--n", "100000", "--shard-size", "1000", "--batch-size", "100",
            "--seeds", "2", "--workers", "1", "--progress", "none", "--out", str(out)]
    first = subprocess.Popen([sys.executable, "-m", "batchik.cli", *args], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while first.poll() is None and time.monotonic() < deadline:
            try:
                if json.loads((out / LOCK).read_text())["pid"] == first.pid:
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.05)
        assert first.poll() is None, first.stderr.read().decode()
        t0 = time.monotonic()
        with pytest.raises(batchik.DatasetError, match=f"being written by another batchik dataset run "
                                                       f"\\(pid {first.pid} on {socket.gethostname()}, started "):
            batchik.generate_dataset("ur5", 100000, out, shard_size=1000, batch_size=100, seeds_per_target=2,
                                     workers=1, progress="none")
        assert time.monotonic() - t0 < 30  # refused at once, not after waiting for the lock
        assert cli.main(args) == 2
        line = _one_line(capsys)
        assert line.startswith("batchik: error: --out: ") and f"pid {first.pid}" in line
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait(timeout=60)
    assert (out / LOCK).is_file()  # left behind by the killed run...
    lock_dataset(out).release()  # ...and it blocks nobody: the flock died with its process


def test_a_second_writer_while_the_first_writes_its_manifest_is_refused_by_the_lock(tmp_path):
    """The window between a run's lock and its manifest (``atomic_write``'s temporary beside the lock,
    the only other file then): a second run there is refused as a second writer, naming the first, not
    as a directory of something else; and once the first is gone the directory is a new one."""
    from batchik.datasets.lock import lock_dataset
    from batchik.datasets.manifest import MANIFEST

    out = tmp_path / "d"
    out.mkdir()
    first = lock_dataset(out)
    (out / f".{MANIFEST}.tmp").write_text("{")  # (half written)
    try:
        with pytest.raises(batchik.DatasetError, match="being written by another batchik dataset run"):
            batchik.generate_dataset("ur5", 20, out, shard_size=10, seeds_per_target=2, progress="none")
    finally:
        first.release()  # (as if that run had been killed before its manifest was renamed into place)
    info = batchik.generate_dataset("ur5", 20, out, shard_size=10, seeds_per_target=2, progress="none")
    assert info.rows == 20 and read_manifest(out).complete
    (out / "other.txt").write_text("x")  # (a directory that holds anything else is still refused)
    shutil.rmtree(out / "data")
    (out / MANIFEST).unlink()
    with pytest.raises(batchik.DatasetError, match="exists and is not a batchik dataset"):
        batchik.generate_dataset("ur5", 20, out, shard_size=10, seeds_per_target=2, progress="none")


def test_progress_shows_no_success_rate_before_the_first_target():
    log = io.StringIO()
    p = Progress(1, mode="log", stream=log, interval=0.0)
    assert "success -" in p._line() and "0/1 target (0.0%)" in p._line() and "nan" not in p._line()
    p.update(1, 1, 1)
    p.close()
    assert "1/1 target (100.0%)" in log.getvalue() and "success 100.00%" in log.getvalue()


def test_leaving_a_pool_on_an_exception_stops_its_running_task_at_once():
    """Ctrl-C or SIGTERM in the driver: its workers are stopped, not waited for."""
    import time

    from batchik.datasets.engines import LocalPoolEngine

    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        with LocalPoolEngine(1) as eng:
            running = eng._pool.submit(time.sleep, 300)  # a task that would hold the pool for 5 minutes
            time.sleep(0.5)
            raise KeyboardInterrupt
    assert time.monotonic() - t0 < 120 and running.done()


def test_a_really_full_disk_exits_1_naming_the_shard_and_resumes_once_there_is_room(tmp_path, capsys):
    """The same on a real 12 KiB tmpfs (root only; skipped where mounting is not allowed): room for
    the lock and the manifest, not for the first shard; grown, the same command finishes."""
    import os

    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=12k", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        cmd = [sys.executable, "-m", "batchik.cli", "dataset", "--robot", "ur5", "--n", "20", "--seeds", "2",
               "--workers", "1", "--progress", "none", "--out", str(disk / "d")]
        full = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert full.returncode == 1, full.stderr
        assert full.stderr.strip().splitlines() == [
            f"batchik: error: cannot write '{disk / 'd' / 'data' / 'shard-00000.parquet'}': No space left on device; "
            "run the same command again to resume"]
        assert not list((disk / "d").rglob("*.tmp"))
        subprocess.run(["mount", "-o", "remount,size=1m", str(disk)], check=True)
        from batchik import cli

        # the resume in this process: the real process's exit status and stderr were checked above
        assert cli.main(cmd[3:]) == 0, capsys.readouterr().err
        assert batchik.verify_dataset(disk / "d").ok
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_a_script_without_the_main_guard_gets_an_error_naming_the_guard(tmp_path):
    """Spawned workers run the script again; without ``if __name__ == "__main__":`` they died in
    multiprocessing's bootstrapping RuntimeError and the caller only saw BrokenProcessPool."""
    import subprocess
    import sys

    script = tmp_path / "make_data.py"
    script.write_text('import batchik\nbatchik.generate_dataset("ur5", 4, "d", shard_size=2, batch_size=2, '
                      'seeds_per_target=1, workers=2, progress="none")\n')
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert out.returncode != 0
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("batchik.errors.DatasetError: workers: ") and 'if __name__ == "__main__":' in last, last
    assert "BrokenProcessPool" not in last


def test_a_dataset_with_tolerances_float32_cannot_meet_warns_once(tmp_path):
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        batchik.generate_dataset("ur5", 4, tmp_path / "d", shard_size=2, batch_size=1, seeds_per_target=1,
                                 max_iters=2, pos_tol=1e-9, workers=1, progress="none")
    precision = [w for w in caught if issubclass(w.category, batchik.PrecisionWarning)]
    assert len(precision) == 1 and "pos_tol 1e-09 m" in str(precision[0].message)
