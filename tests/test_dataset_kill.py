"""A real ``batchik dataset`` process killed by SIGKILL mid-run, resumed, equals an uninterrupted run.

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


def test_a_run_killed_mid_way_resumes_to_the_uninterrupted_dataset(tmp_path):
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

    ref = tmp_path / "reference"
    batchik.generate_dataset("ur5", N, ref, shard_size=SHARD, batch_size=BATCH, seeds_per_target=SEEDS,
                             seed=SEED, workers=1, progress="none")
    same_dataset(ref, out)
    assert batchik.verify_dataset(out).ok
