"""Retargeting at dataset scale (``batchik.datasets.retarget``): the documented layout, shards equal to an
in-memory ``retarget`` of their clips, a run stopped mid-way and resumed (on a process pool) byte-identical
to one inline run, ``verify`` catching a corrupted file and a tampered row, bad input named in one line;
and the clip library (``batchik.motion.synthetic_library``) deterministic and standing on the floor."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from batchik import cli
from batchik.datasets.retarget import (read_retarget, retarget_dataset, retarget_shard, summary,
                                       verify_retarget)
from batchik.errors import DatasetError, InputError, InputTypeError
from batchik.io import file_sha256
from batchik.motion import library_clip, library_parameters, synthetic_library

pytest.importorskip("yaml")

SOURCE, N, T = "library:3x9", 3, 9  # three clips (walk, turn, squat) of 0.3 s


def files(out) -> dict:
    """Every file of a dataset but its lock, by relative path: its bytes."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()
            and p.name != ".batchik.lock"}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("rd") / "reference"
    run = retarget_dataset("g1", SOURCE, out, clips_per_shard=2, workers=1, progress="none")
    return out, run


def test_layout_columns_and_metadata(reference):
    out, run = reference
    assert (run.shards_written, run.shards_kept, run.clips_written, run.frames_written) == (2, 0, N, N * T)
    assert sorted(files(out)) == ["_manifest.json", "data/shard-00000.parquet", "data/shard-00001.parquet",
                                  "metrics/shard-00000.parquet", "metrics/shard-00001.parquet"]
    manifest = json.loads((out / "_manifest.json").read_text())
    assert manifest["format"] == "batchik-retarget" and manifest["complete"] and manifest["frames"] == N * T
    assert manifest["settings"]["clips"] == {"library": {"n": N, "frames": T, "seed": 0, "fps": 30.0}}
    assert manifest["settings"]["mapping"]["robot"] == "g1"
    for rec in manifest["shards"]:
        assert file_sha256(out / rec["file"]) == rec["sha256"]
        assert file_sha256(out / rec["metrics_file"]) == rec["metrics_sha256"]
    frames, metrics = read_retarget(out)
    assert frames.column_names == ["clip_index", "clip", "frame", "q", "base_pose", "contact", "success", "pos_err",
                                   "target_feet", "target_positions"]
    meta = {k.decode(): json.loads(v) for k, v in frames.schema.metadata.items()}  # every value JSON
    joints, contact, task_frames = meta["batchik.joint_names"], meta["batchik.contact_frames"], meta["batchik.frames"]
    assert contact == ["left_ankle_roll_link", "right_ankle_roll_link"] and task_frames[:2] == contact
    assert meta["batchik.fps"] == 30.0 and len(joints) == 29 and meta["batchik.format"] == "batchik-retarget"
    assert frames.column("clip_index").to_pylist() == [c for c in range(N) for _ in range(T)]
    assert frames.column("frame").to_pylist() == list(range(T)) * N
    assert frames.schema.field("q").type.list_size == len(joints)
    assert frames.schema.field("contact").type.list_size == 2
    assert frames.schema.field("pos_err").type.list_size == len(task_frames)
    base = np.asarray(frames.column("base_pose").to_pylist())
    assert np.allclose(np.linalg.norm(base[:, 3:], axis=1), 1.0)
    assert metrics.column("clip").to_pylist() == [library_clip(i, T).name for i in range(N)]
    for name in ("frames", "success_rate", "foot_sliding_max", "floor_penetration_max", "limit_violations",
                 "velocity_violations", "jitter", "tracking_error"):
        assert name in metrics.column_names
    assert metrics.schema.field("tracking_error").type.list_size == len(meta["batchik.keypoints"])
    s = summary(metrics)
    ok = np.asarray(frames.column("success").to_pylist())
    assert s["clips"] == N and s["frames"] == N * T and s["success_rate"] == pytest.approx(ok.mean())
    assert manifest["solved"] == ok.sum()
    assert np.allclose(metrics.column("success_rate").to_numpy(), ok.reshape(N, T).mean(1))


def test_a_shard_is_the_in_memory_retarget_of_its_clips(reference):
    """Shard 1 (the third clip) against ``batchik.retarget`` called here on the same clip and generator."""
    from batchik.datasets.settings import piece_seeds
    from batchik.retargeting import retarget

    out, run = reference
    frames, _ = read_retarget(out)
    mine = frames.filter(pc.equal(frames.column("clip_index"), 2))
    direct = retarget("g1", [library_clip(2, T)], generator=piece_seeds(0, 1, 0)[1] % 2**62)
    assert np.array_equal(np.asarray(mine.column("q").to_pylist()), direct.q[0])
    assert np.array_equal(np.asarray(mine.column("base_pose").to_pylist()), direct.base_pose[0])
    assert np.array_equal(np.asarray(mine.column("contact").to_pylist()), direct.contact[0])
    assert np.array_equal(np.asarray(mine.column("pos_err").to_pylist()), direct.pos_err[0])
    assert mine.column("success").to_pylist() == direct.success[0].tolist()


def test_a_run_stopped_mid_way_resumes_on_a_pool_to_the_same_bytes(reference, tmp_path):
    out = tmp_path / "stopped"

    def stop(shard):
        raise KeyboardInterrupt  # as Ctrl-C right after the first shard is recorded

    with pytest.raises(KeyboardInterrupt):
        retarget_dataset("g1", SOURCE, out, clips_per_shard=2, workers=1, progress="none", on_shard=stop)
    assert len(json.loads((out / "_manifest.json").read_text())["shards"]) == 1
    (out / "data" / ".shard-00001.parquet.tmp").write_bytes(b"half a shard")  # a killed writer's leftover
    run = retarget_dataset("g1", SOURCE, out, clips_per_shard=2, workers=2, progress="none")
    assert (run.shards_written, run.shards_kept) == (1, 1)
    assert files(out) == files(reference[0])
    again = retarget_dataset("g1", SOURCE, out, clips_per_shard=2, workers=2, progress="none")
    assert (again.shards_written, again.shards_kept) == (0, 2) and files(out) == files(reference[0])


def test_a_resume_with_other_settings_is_refused(reference):
    with pytest.raises(DatasetError, match="clips_per_shard: 2 != 3"):
        retarget_dataset("g1", SOURCE, reference[0], clips_per_shard=3, workers=1, progress="none")
    with pytest.raises(DatasetError, match=r"retarget.max_iters: None != 5"):
        retarget_dataset("g1", SOURCE, reference[0], clips_per_shard=2, workers=1, progress="none", max_iters=5)


def test_verify_passes_then_catches_a_corrupted_shard_and_a_tampered_q(reference, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(reference[0], out)
    report = verify_retarget(out, sample=1000)
    assert report.ok and report.sample_rows == N * T and report.frames == N * T, report.lines()

    data = bytearray((out / "data" / "shard-00001.parquet").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (out / "data" / "shard-00001.parquet").write_bytes(bytes(data))
    report = verify_retarget(out)
    assert not report.ok and "altered" in report.bad_shards[1] and set(report.bad_shards) == {1}

    # a q moved by 0.05 rad at one frame, the file rewritten and its hash recorded: only the rows tell
    shutil.rmtree(out)
    shutil.copytree(reference[0], out)
    path = out / "data" / "shard-00000.parquet"
    table = pq.read_table(path)
    q = np.asarray(table.column("q").to_pylist())
    q[4, 3] += 0.05  # clip 0, frame 4, the left knee
    col = pa.FixedSizeListArray.from_arrays(pa.array(q.ravel()), q.shape[1])
    pq.write_table(table.set_column(table.column_names.index("q"), table.schema.field("q"), col), path)
    manifest = json.loads((out / "_manifest.json").read_text())
    manifest["shards"][0]["sha256"] = file_sha256(path)
    (out / "_manifest.json").write_text(json.dumps(manifest))
    report = verify_retarget(out, sample=1000)
    assert not report.ok and not report.bad_shards
    assert any("clip 0, frame 4" in b and "pos_err" in b for b in report.bad), report.lines()


def test_verify_recounts_the_velocity_limit_violations(reference, tmp_path):
    out = tmp_path / "metrics"
    shutil.copytree(reference[0], out)
    path = out / "metrics" / "shard-00000.parquet"
    table = pq.read_table(path)
    v = table.column("velocity_violations").to_pylist()
    v[1] += 3
    field = table.schema.field("velocity_violations")
    pq.write_table(table.set_column(table.column_names.index(field.name), field, pa.array(v, pa.int64())), path)
    manifest = json.loads((out / "_manifest.json").read_text())
    manifest["shards"][0]["metrics_sha256"] = file_sha256(path)
    (out / "_manifest.json").write_text(json.dumps(manifest))
    report = verify_retarget(out, sample=0)
    assert not report.ok and any("clip 1: velocity_violations" in b for b in report.bad), report.lines()


@pytest.mark.parametrize("kwargs, kind, argument", [
    ({"clips_per_shard": 0}, InputError, "clips_per_shard"),
    ({"clips": 42}, InputTypeError, "clips"),
    ({"clips": "library:0x9"}, InputError, "clips"),
    ({"clips": "no_such_clip"}, InputError, "clips"),
    ({"seed": -1}, InputError, "seed"),
    ({"engine": "spark"}, InputError, "engine"),
    ({"progress": "loud"}, InputError, "progress"),
    ({"no_such_setting": 1}, InputTypeError, "no_such_setting"),
    ({"mapping": "/no/such.yaml"}, InputError, "mapping"),
])
def test_bad_input_names_its_argument_before_anything_is_written(tmp_path, kwargs, kind, argument):
    args = {"clips": SOURCE, "workers": 1, "progress": "none", **kwargs}
    out = tmp_path / "never"
    with pytest.raises(kind) as info:
        retarget_dataset("g1", args.pop("clips"), out, **args)
    assert info.value.argument == argument and str(info.value).startswith(argument)
    assert not out.exists()


def test_the_cli_writes_resumes_verifies_and_refuses_in_one_line(reference, tmp_path, capsys):
    out = tmp_path / "cli"
    shutil.copytree(reference[0], out)  # a finished dataset: the same command again leaves it as it is
    argv = ["retarget", "--robot", "g1", "--motion", SOURCE, "--out", str(out), "--clips-per-shard", "2",
            "--workers", "1", "--progress", "none"]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "3 clips, 27 frames" in text and "0 shards written, 2 kept" in text and "% of frames within" in text
    assert files(out) == files(reference[0])
    assert cli.main(["verify", str(out)]) == 0 and "OK" in capsys.readouterr().out
    other = argv[:8] + ["3"] + argv[9:]  # --clips-per-shard 3: not this dataset's settings
    bad_motion = argv[:4] + ["library:x"] + argv[5:]
    for command, flag in ((other, "--out"), (bad_motion, "--motion")):
        assert cli.main(command) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"batchik: error: {flag}:"), err


def test_shard_tasks_are_pure(reference):
    """The task run twice in this process gives equal tables (what the engines rely on)."""
    from batchik.datasets.retarget import RetargetSettings

    st = RetargetSettings.from_json(json.loads((reference[0] / "_manifest.json").read_text())["settings"])
    a, b = retarget_shard(st, 1), retarget_shard(st, 1)
    assert a[0].equals(b[0], check_metadata=True) and a[1].equals(b[1])


# ----- the clip library -----------------------------------------------------------------------------------------
def test_the_library_is_deterministic_and_prefix_stable():
    lib = synthetic_library(4, frames=20)
    again = synthetic_library(6, frames=20)
    for a, b in zip(lib, again):
        assert a.name == b.name and np.array_equal(a.positions, b.positions)
    other = synthetic_library(4, frames=20, seed=1)
    assert not any(np.allclose(a.positions, b.positions) for a, b in zip(lib, other))
    assert [m.name for m in lib] == ["library-00000-walk", "library-00001-turn", "library-00002-squat",
                                     "library-00003-walk"]
    assert library_parameters(5, 3) == library_parameters(5, 3) != library_parameters(5, 4)


@pytest.mark.parametrize("index", range(6))
def test_library_clips_stand_on_the_floor_without_sliding(index):
    """The lower sole on z = 0 at every frame, a foot resting on the floor still, and the body's
    segment lengths fixed: what the generator claims for every variant."""
    m = library_clip(index, frames=90)
    p = library_parameters(index)
    ankles = [m.index("left_ankle"), m.index("right_ankle")]
    sole = m.positions[:, ankles, 2] - 0.07 * p["size"]
    assert np.allclose(sole.min(axis=1), 0.0, atol=1e-9)
    still = np.nonzero(np.abs(sole[1:]) + np.abs(sole[:-1]) < 1e-9)  # (frame, foot) on the floor at both frames
    steps = np.linalg.norm(np.diff(m.positions[:, ankles], axis=0), axis=-1)[still]
    assert steps.size and steps.max() < 1e-9  # a standing foot does not slide
    parents = np.array(m.parents)
    child = np.nonzero(parents >= 0)[0]
    lengths = np.linalg.norm(m.positions[:, child] - m.positions[:, parents[child]], axis=-1)
    assert np.allclose(lengths, lengths[0], atol=1e-9)


def test_library_bad_input_names_its_argument():
    with pytest.raises(InputError) as info:
        synthetic_library(0)
    assert info.value.argument == "n"
    with pytest.raises(InputError) as info:
        library_clip(0, frames=1)
    assert info.value.argument == "frames"



def test_progress_counts_clips(tmp_path, capsys):
    retarget_dataset("g1", "library:1x3", tmp_path / "d", workers=1, progress="log")
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("batchik retarget: 1/1 clip (100.0%), rows 3,"), last
