"""Datasets in the field: a huge n, a driver killed and never reaped, stray files, read-only folders,
a malformed manifest, a Ray address where nothing listens, and columns read back as arrays."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import batchik
from batchik import cli
from batchik.datasets import column_numpy, read_manifest
from batchik.datasets.manifest import file_sha256
from batchik.errors import DatasetError, InputError, StorageError

SMALL = dict(shard_size=30, batch_size=30, seeds_per_target=2, seed=3, workers=1, progress="none")
CLI = [sys.executable, "-m", "batchik.cli"]
needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="needs Linux /proc")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A finished UR5 dataset of 60 targets in 2 shards (copy it before changing it)."""
    out = tmp_path_factory.mktemp("field") / "ur5"
    batchik.generate_dataset("ur5", 60, out, **SMALL)
    return out


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _group(pgid: int) -> list[int]:
    """The live processes of process group ``pgid`` (zombies excluded), from /proc."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[2]) == pgid:
            pids.append(int(stat.parent.name))
    return pids


def _rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmRSS for {pid}")


def _finished_shards(out: Path) -> int:
    try:
        return len(json.loads((out / "_manifest.json").read_text())["shards"])
    except (OSError, ValueError, KeyError):
        return 0  # not written yet


def _wait_for(condition, proc, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while not condition() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, proc.communicate()[1]
    assert condition(), f"not reached within {seconds} s"


# ----- 1. a huge n is planned lazily ------------------------------------------------------------


def test_pieces_are_computed_from_their_index():
    small = batchik.datasets.dataset_settings("ur5", 45, shard_size=20, batch_size=8)[0]
    huge = dataclasses.replace(small, n=10**12, shard_size=10**12, batch_size=1)
    pieces = huge.pieces(0)  # 10^12 pieces: a list of them would not fit in memory
    assert len(pieces) == 10**12
    assert pieces[0] == (0, 1) and pieces[-1] == (10**12 - 1, 10**12)
    assert pieces[123_456_789] == (123_456_789, 123_456_790)
    assert [list(small.pieces(s)) for s in range(small.n_shards)] == [
        [(0, 8), (8, 16), (16, 20)], [(20, 28), (28, 36), (36, 40)], [(40, 45)]]
    with pytest.raises(IndexError):
        small.pieces(2)[1]


def test_a_huge_n_starts_its_first_piece_at_once(tmp_path, monkeypatch):
    """n = 10^12 (10^7 shards of 20 pieces): the first task is handed out without planning the
    others (an eager plan took 11 GB and 25 s), and Ctrl-C there stops the run."""
    import tracemalloc

    from batchik.datasets import generate

    asked = []

    def ctrl_c(settings, shard, piece, targets=None):
        asked.append((shard, piece))
        raise KeyboardInterrupt

    monkeypatch.setattr(generate, "solve_piece", ctrl_c)
    batchik.datasets.dataset_settings("ur5", 1)  # the robot loaded once, outside the measure
    tracemalloc.start()
    try:
        t0 = time.perf_counter()
        with pytest.raises(KeyboardInterrupt):
            batchik.generate_dataset("ur5", 10**12, tmp_path / "huge", workers=1, progress="none")
        elapsed = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert asked == [(0, 0)]
    assert elapsed < 10 and peak < 256e6, (elapsed, peak)  # an eager plan of its 2e8 pieces takes GBs
    assert read_manifest(tmp_path / "huge").settings.n == 10**12 and not read_manifest(tmp_path / "huge").shards


@needs_proc
def test_ctrl_c_stops_a_huge_cli_run_promptly_with_the_resume_message(tmp_path):
    out = tmp_path / "huge"
    cmd = [*CLI, "dataset", "--robot", "ur5", "--n", str(10**12), "--batch-size", "100", "--seeds", "2",
           "--workers", "1", "--progress", "none", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        _wait_for(lambda: (out / "_manifest.json").is_file(), proc, 120)  # settings recorded: planning next
        rss0 = _rss_bytes(proc.pid)
        time.sleep(1.0)
        grown = _rss_bytes(proc.pid) - rss0
        t0 = time.monotonic()
        os.kill(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        stopped_in = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 130, err.decode()
    assert err.decode().strip().splitlines() == ["batchik: interrupted; run the same command again to resume"]
    assert stopped_in < 10, stopped_in
    assert grown < 200e6, f"the driver grew by {grown / 1e6:.0f} MB in 1 s after it started"


# ----- 2. pool workers watch their driver by a pipe ------------------------------------------------


@needs_proc
def test_pool_workers_end_when_their_driver_is_killed_and_never_reaped(tmp_path):
    """SIGKILL of the driver, which its parent (this test) does not reap: a zombie, which
    ``os.kill(pid, 0)`` still finds; its workers must end anyway, and with them every holder of
    its pipes, so that ``communicate()`` returns."""
    out = tmp_path / "zombie"
    cmd = [*CLI, "dataset", "--robot", "ur5", "--n", "100000", "--shard-size", "2", "--batch-size", "2",
           "--seeds", "2", "--workers", "2", "--progress", "none", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        _wait_for(lambda: _finished_shards(out) >= 1, proc, 120)  # the workers are at work
        helpers = [p for p in _group(proc.pid) if p != proc.pid]
        assert len(helpers) >= 3, helpers  # the fork server and 2 workers (and the resource tracker)
        os.kill(proc.pid, signal.SIGKILL)  # not waited for: it stays a zombie until communicate()
        deadline = time.monotonic() + 10
        while _group(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        left = _group(proc.pid)
        assert not left, f"processes {left} outlived their (unreaped) driver"
        proc.communicate(timeout=10)
    finally:
        for pid in _group(proc.pid):
            os.kill(pid, signal.SIGKILL)
        if proc.returncode is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL


# ----- 3. verify: stray files, schema differences ----------------------------------------------------


def test_verify_refuses_a_file_the_manifest_does_not_list(small, tmp_path):
    out = tmp_path / "stray"
    shutil.copytree(small, out)
    shutil.copy(out / "data" / "shard-00001.parquet", out / "data" / "shard-00001 (copy).parquet")
    assert pq.read_table(out / "data").num_rows == 90  # what a reader of the folder now gets
    report = batchik.verify_dataset(out)
    assert not report.ok
    assert report.stray_files == ["data/shard-00001 (copy).parquet"] and not report.bad_shards
    named = [line for line in report.lines() if "shard-00001 (copy).parquet" in line]
    assert len(named) == 1 and "STRAY" in named[0], report.lines()
    assert report.lines()[-1].startswith("  FAILED") and "1 stray file" in report.lines()[-1]
    # a killed run's hidden temporary is no stray file: readers skip it, a resume removes it
    (out / "data" / "shard-00001 (copy).parquet").unlink()
    (out / "data" / ".shard-00002.parquet.tmp").write_bytes(b"PAR1")
    assert batchik.verify_dataset(out).ok


def test_verify_names_the_column_whose_nullability_differs(small, tmp_path):
    out = tmp_path / "nullable"
    shutil.copytree(small, out)
    path = out / "data" / "shard-00000.parquet"
    t = pq.read_table(path)
    i = t.schema.get_field_index("q")
    t = t.cast(t.schema.set(i, t.schema.field("q").with_nullable(True)))
    pq.write_table(t, path, compression="zstd")
    m = json.loads((out / "_manifest.json").read_text())
    m["shards"][0]["sha256"] = file_sha256(path)
    (out / "_manifest.json").write_text(json.dumps(m))
    report = batchik.verify_dataset(out)
    why = report.bad_shards[0]
    assert "'q'" in why and "nullable" in why and "not null" in why, why
    assert why.count("[") <= 2, why  # not two identical lists of names


# ----- 4. a folder that cannot be written ----------------------------------------------------------


@pytest.fixture
def read_only(tmp_path, monkeypatch):
    """``tmp_path / "ro"``, an empty folder on which every create fails as on a read-only mount
    (root ignores permission bits, so the refusal is the file system's)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    real_open, real_mkdir = os.open, os.mkdir

    def refuse(path) -> None:
        if str(os.fspath(path)).startswith(str(ro)):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(path))

    def open_(path, flags, *args, **kwargs):
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            refuse(path)
        return real_open(path, flags, *args, **kwargs)

    def mkdir(path, *args, **kwargs):
        if not os.path.lexists(path):  # an existing one is EEXIST there too
            refuse(path)
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", open_)
    monkeypatch.setattr(os, "mkdir", mkdir)
    return ro


def test_a_read_only_folder_is_one_line_without_a_resume_hint(read_only, capsys):
    for out in (read_only, read_only / "new"):
        with pytest.raises(StorageError, match="cannot") as info:
            batchik.generate_dataset("ur5", 10, out, **SMALL)
        assert info.value.path == out and str(out) in str(info.value)
        status = cli.main(["dataset", "--robot", "ur5", "--n", "10", "--seeds", "2", "--workers", "1",
                           "--progress", "none", "--out", str(out)])
        line = _one_line(capsys)
        assert status == 1, line
        assert str(out) in line and "Read-only file system" in line, line
        assert "resume" not in line, line  # nothing was written: nothing to resume
    assert list(read_only.iterdir()) == []


# ----- 5. a manifest that is not a JSON object -----------------------------------------------------------


@pytest.mark.parametrize("text", ["[]", "[1, 2]", '"x"', '{"format": "batchik-dataset", "format_version": 1, '
                                  '"settings": [], "shards": []}'])
def test_a_manifest_that_is_no_object_is_a_dataset_error(tmp_path, capsys, text):
    (tmp_path / "_manifest.json").write_text(text)
    with pytest.raises(DatasetError, match="cannot read"):
        read_manifest(tmp_path)
    with pytest.raises(DatasetError):
        batchik.verify_dataset(tmp_path)
    with pytest.raises(DatasetError):
        batchik.read_dataset(tmp_path)
    assert cli.main(["verify", str(tmp_path)]) == 2
    assert "_manifest.json" in _one_line(capsys)


# ----- 6. a Ray address where nothing listens -------------------------------------------------------------


def test_a_ray_address_where_nothing_listens_is_one_line_at_once(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    cmd = [*CLI, "dataset", "--robot", "ur5", "--n", "10", "--seeds", "2", "--engine", "ray",
           "--address", "127.0.0.1:1", "--out", str(out)]
    t0 = time.monotonic()
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"still trying after 60 s: {exc.stderr!r}")
    assert time.monotonic() - t0 < 30
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 1 and len(lines) == 1, done.stderr
    assert "127.0.0.1:1" in lines[0] and "Ray" in lines[0], lines[0]
    assert not out.exists()  # refused before anything was written


# ----- 7. columns as arrays ----------------------------------------------------------------------


def test_read_dataset_returns_numpy_arrays_and_tensors(small):
    table = batchik.read_dataset(small)
    dof = len(read_manifest(small).settings.joint_names)
    assert table.schema.field("q").type == pa.list_(pa.float64(), dof)  # fixed-size lists on disk
    arrays = batchik.read_dataset(small, format="numpy")
    assert list(arrays) == table.column_names
    shapes = {k: (v.shape, v.dtype) for k, v in arrays.items()}
    assert shapes == {
        "target_index": ((60,), np.int64), "solution_index": ((60,), np.int32), "target": ((60, 7), np.float64),
        "q": ((60, dof), np.float64), "success": ((60,), np.bool_), "pos_err": ((60,), np.float64),
        "rot_err": ((60,), np.float64),
    }
    q_rows = np.array([row.as_py() for row in table.column("q")])  # row by row, independently of column_numpy
    np.testing.assert_array_equal(arrays["q"], q_rows)
    np.testing.assert_array_equal(arrays["target"], np.array(table.column("target").to_pylist()))
    np.testing.assert_array_equal(arrays["target_index"], np.arange(60))
    # the stored q reaches the stored target (Pinocchio float64)
    fk = batchik.load_robot("ur5", dtype=torch.float64).oracle.fk(arrays["q"][arrays["success"]])
    np.testing.assert_allclose(fk[:, :3, 3], arrays["target"][arrays["success"], :3], atol=1e-4)

    tensors = batchik.read_dataset(small, ["q", "success"], format="torch")
    assert list(tensors) == ["q", "success"]
    assert tensors["q"].dtype == torch.float64 and tensors["q"].shape == (60, dof)
    assert tensors["success"].dtype == torch.bool
    assert torch.equal(tensors["q"], torch.from_numpy(arrays["q"]))
    with pytest.raises(InputError, match="format"):
        batchik.read_dataset(small, format="pandas")


def test_read_dataset_arrays_of_an_unfinished_dataset_keep_their_widths(small, tmp_path):
    out = tmp_path / "part"
    shutil.copytree(small, out)
    m = json.loads((out / "_manifest.json").read_text())
    m["shards"] = []
    (out / "_manifest.json").write_text(json.dumps(m))
    arrays = batchik.read_dataset(out, partial=True, format="numpy")
    assert arrays["q"].shape == (0, 6) and arrays["target"].shape == (0, 7)
    assert column_numpy(batchik.read_dataset(out, partial=True), "q").shape == (0, 6)
