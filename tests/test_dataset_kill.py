"""A real ``batchik dataset`` process killed mid-run (SIGKILL of its group, SIGTERM or SIGKILL of the
driver alone), resumed, equals an uninterrupted run; and no worker outlives its driver.

The killed run uses a local pool of 2 worker processes, the reference runs inline in this process:
so this also checks that shards are bit-identical across processes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from pathlib import Path

import pytest

import batchik
from batchik.datasets import read_manifest

from .test_dataset import same_dataset

N, SHARD, BATCH, SEEDS, SEED = 1000, 100, 50, 4, 5
ARGS = ["dataset", "--robot", "ur5", "--n", str(N), "--shard-size", str(SHARD), "--batch-size", str(BATCH),
        "--seeds", str(SEEDS), "--seed", str(SEED), "--workers", "2", "--progress", "log"]


def finished_shards(out) -> int:
    try:
        return len(json.loads((out / "_manifest.json").read_text())["shards"])
    except (OSError, ValueError, KeyError):
        return 0  # not written yet (or being replaced)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    ref = tmp_path_factory.mktemp("kill") / "reference"
    batchik.generate_dataset("ur5", N, ref, shard_size=SHARD, batch_size=BATCH, seeds_per_target=SEEDS,
                             seed=SEED, workers=1, progress="none")
    return ref


def group(pgid: int) -> list[int]:
    """The live processes of process group ``pgid`` (zombies excluded), from /proc."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile
        if fields[0] != "Z" and int(fields[2]) == pgid:
            pids.append(int(stat.parent.name))
    return pids


def gone_within(pgid: int, seconds: float) -> list[int]:
    """The processes of ``pgid`` still alive after waiting up to ``seconds`` for them to end."""
    deadline = time.monotonic() + seconds
    while group(pgid) and time.monotonic() < deadline:
        time.sleep(0.1)
    return group(pgid)


needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="needs Linux /proc")


def start(out, progress: str = "log") -> subprocess.Popen:
    """The command in its own process group (so that its workers can be found, and killed after the test)."""
    cmd = [sys.executable, "-m", "batchik.cli", *ARGS[:-1], progress, "--out", str(out)]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)


@needs_proc
def test_workers_end_within_seconds_when_their_driver_is_killed(tmp_path):
    """SIGKILL of the driver alone (the OOM killer, a kill -9): no handler runs in it, yet its two
    pool workers and the resource tracker end by themselves."""
    out = tmp_path / "orphans"
    proc = start(out)
    try:
        deadline = time.monotonic() + 240
        while finished_shards(out) < 1 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert proc.poll() is None, proc.stderr.read().decode()
        assert len(group(proc.pid)) >= 3  # the driver, 2 workers (and the resource tracker)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        left = gone_within(proc.pid, 10)
        assert not left, f"processes {left} outlived their driver"
    finally:
        for pid in group(proc.pid):
            os.kill(pid, signal.SIGKILL)
        proc.stderr.close()


@needs_proc
def test_sigterm_stops_the_run_cleanly_and_it_resumes_to_the_uninterrupted_dataset(tmp_path, reference):
    out = tmp_path / "terminated"
    proc = start(out, progress="none")
    try:
        deadline = time.monotonic() + 240
        while finished_shards(out) < 1 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
        err = proc.stderr.read().decode()
        assert proc.returncode == 143, err
        assert err.strip().splitlines() == ["batchik: terminated; run the same command again to resume"], err
        assert not gone_within(proc.pid, 10)  # its workers were stopped with it
    finally:
        for pid in group(proc.pid):
            os.kill(pid, signal.SIGKILL)
        proc.stderr.close()
    done = finished_shards(out)
    assert 1 <= done < N // SHARD, f"SIGTERM came too late to be mid-run ({done} shards finished)"
    resumed = subprocess.run([sys.executable, "-m", "batchik.cli", *ARGS, "--out", str(out)], capture_output=True,
                             text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{done} kept from before" in resumed.stdout
    same_dataset(reference, out)


def test_a_run_killed_mid_way_resumes_to_the_uninterrupted_dataset(tmp_path, reference):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "batchik.cli", *ARGS, "--out", str(out)]
    # Its own process group, so that the kill takes the pool's workers too, as a pre-emption would.
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 240
    while finished_shards(out) < 1 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    done = finished_shards(out)
    assert 1 <= done < N // SHARD, f"kill came too late to be mid-run ({done} shards finished)"

    resumed = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{done} kept from before" in resumed.stdout
    assert read_manifest(out).complete

    same_dataset(reference, out)
    assert batchik.verify_dataset(out).ok
