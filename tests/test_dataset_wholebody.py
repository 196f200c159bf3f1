"""Whole-body datasets (issue 11): several end frames, a floating base.

Rows are re-judged by the independent Pinocchio model of ``wholebody_reference`` (it does not
import batchik), targets are checked to be the FK of every frame at a drawn configuration and base
pose, and a run killed mid-way resumes to the uninterrupted dataset.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import batchik
from batchik import cli
from batchik.datasets import COLUMNS, column_numpy, read_manifest
from batchik.datasets.manifest import file_sha256
from batchik.datasets.piece import draw_base_poses
from batchik.datasets.settings import BASE_BOX, piece_seeds
from batchik.lie import pose7_to_matrix
from batchik.robots import make_generator

from . import wholebody_reference as ref
from .test_dataset import interrupted_copy, same_dataset

POS_TOL, ROT_TOL = 1e-5, 1e-4
TALOS = dict(shard_size=12, batch_size=6, seeds_per_target=4, seed=3, workers=1, progress="none")
N = 24


@pytest.fixture(scope="module")
def talos(tmp_path_factory):
    out = tmp_path_factory.mktemp("wb") / "talos"
    info = batchik.generate_dataset("talos", N, out, **TALOS)
    return out, info


def _reference(robot, table, position_only=False):
    """Pinocchio's verdict by the independent model: per-frame errors (R, F) and success (R,)."""
    q = column_numpy(table, "q")
    base = column_numpy(table, "base_pose") if robot.floating else None
    T = pose7_to_matrix(torch.from_numpy(column_numpy(table, "target"))).numpy()
    ok, pe, re = ref.reference_success(str(robot.urdf_path), robot.floating, robot.frames, robot.joint_names, q, base,
                                       T, POS_TOL, None if position_only else ROT_TOL)
    return pe, re, ok


def _rewrite_column(out, shard: int, name: str, values: np.ndarray) -> None:
    """Replace a column of a shard (nested fixed-size lists as the schema says) and record the new hash."""
    path = out / "data" / f"shard-{shard:05d}.parquet"
    t = pq.read_table(path)
    field = t.schema.field(name)
    arr = pa.array(np.ascontiguousarray(values, dtype=np.float64).reshape(-1))
    widths, typ = [], field.type
    while pa.types.is_fixed_size_list(typ):
        widths.append(typ.list_size)
        typ = typ.value_type
    for w in reversed(widths):
        arr = pa.FixedSizeListArray.from_arrays(arr, w)
    pq.write_table(t.set_column(t.schema.get_field_index(name), field, arr), path, compression="zstd")
    m = json.loads((out / "_manifest.json").read_text())
    m["shards"][shard]["sha256"] = file_sha256(path)
    (out / "_manifest.json").write_text(json.dumps(m))


# ----- the schema --------------------------------------------------------------------------------
def test_a_floating_tree_dataset_has_per_frame_columns_a_base_pose_and_its_frames_in_the_metadata(talos):
    out, info = talos
    r = batchik.load_robot("talos")
    F = r.n_frames
    assert info.targets == info.rows == N and info.shards_written == 2
    table = pq.read_table(out / "data" / "shard-00001.parquet")
    s = table.schema
    assert s.names == [*COLUMNS, "base_pose"] == list(batchik.datasets.dataset_columns(info.settings))
    assert s.field("target").type == pa.list_(pa.list_(pa.float64(), 7), F)
    assert s.field("q").type == pa.list_(pa.float64(), r.dof)
    assert s.field("pos_err").type == s.field("rot_err").type == pa.list_(pa.float64(), F)
    assert s.field("base_pose").type == pa.list_(pa.float64(), 7)
    meta = s.metadata
    assert json.loads(meta[b"batchik.frames"]) == list(r.frames)
    assert json.loads(meta[b"batchik.floating_base"]) is True
    assert json.loads(meta[b"batchik.joint_names"]) == list(r.joint_names)
    assert meta[b"batchik.ee"] == r.frames[0].encode() and meta[b"batchik.shard"] == b"1"
    st = read_manifest(out).settings
    assert st.frames == r.frames and st.floating_base and st.whole_body
    assert st.base_sampling == {"box": [list(BASE_BOX[0]), list(BASE_BOX[1])], "rotation": "uniform"}
    # read_dataset's columns, with the documented shapes
    t = batchik.read_dataset(out)
    assert column_numpy(t, "target").shape == (N, F, 7)
    assert column_numpy(t, "pos_err").shape == column_numpy(t, "rot_err").shape == (N, F)
    assert column_numpy(t, "q").shape == (N, r.dof)
    base = column_numpy(t, "base_pose")
    assert base.shape == (N, 7) and base.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(base[:, 3:], axis=1), 1.0, atol=1e-12)
    assert (base[:, 6] >= 0).all()
    assert batchik.read_dataset(out, ["target_index", "base_pose"]).column_names == ["target_index", "base_pose"]


def test_a_single_frame_dataset_records_nothing_of_whole_bodies():
    st, _ = batchik.datasets.dataset_settings("ur5", 10)
    assert not st.whole_body and st.n_frames == 1
    assert not {"frames", "floating_base", "base_sampling"} & set(st.to_json())
    schema = batchik.datasets.shard_schema(st)
    assert schema.names == list(COLUMNS) and b"batchik.frames" not in schema.metadata
    # A bundled floating robot with one ee and floating_base=False is the single-frame layout.
    st, _ = batchik.datasets.dataset_settings("talos", 10, ee="left_sole_link", floating_base=False)
    assert not st.whole_body and st.ee == "left_sole_link"


# ----- the rows ----------------------------------------------------------------------------------
def test_rows_are_what_the_independent_model_says_of_q_and_base_pose(talos):
    out, _ = talos
    r = batchik.load_robot("talos")
    t = batchik.read_dataset(out)
    pe, re, ok = _reference(r, t)
    np.testing.assert_allclose(column_numpy(t, "pos_err"), pe, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(column_numpy(t, "rot_err"), re, rtol=1e-6, atol=1e-10)
    assert np.array_equal(column_numpy(t, "success"), ok)
    assert ok.mean() >= 0.9  # FK of random q and base poses: reachable


def test_drawn_targets_are_the_fk_of_every_frame_at_a_drawn_configuration_and_base_pose(talos):
    """Piece 0 of shard 1 again, by hand: its generator's configurations and base poses, FK by the
    independent model, are the stored targets."""
    out, _ = talos
    st = read_manifest(out).settings
    r64 = batchik.load_robot("talos", dtype=torch.float64)
    target_seed, _ = piece_seeds(st.seed, 1, 0)
    gen = make_generator(target_seed, torch.device("cpu"))
    m = st.batch_size
    q = r64.sample(m, generator=gen)
    base = draw_base_poses(st.base_sampling, m, gen, torch.device("cpu")).numpy()
    T = ref.frame_poses(str(r64.urdf_path), True, r64.frames, r64.joint_names, q.numpy(), base)
    stored = pose7_to_matrix(torch.from_numpy(column_numpy(batchik.read_dataset(out), "target")[12:12 + m])).numpy()
    np.testing.assert_allclose(stored, T, atol=1e-12)


@pytest.mark.parametrize("rotation", ["uniform", "yaw", "identity"])
def test_base_poses_are_drawn_in_the_box_with_the_documented_orientations(rotation):
    box = {"box": [[-1.0, 0.0, 0.8], [1.0, 0.5, 0.8]], "rotation": rotation}
    b = draw_base_poses(box, 4000, torch.Generator().manual_seed(0), torch.device("cpu")).numpy()
    lo, hi = np.array(box["box"][0]), np.array(box["box"][1])
    assert ((b[:, :3] >= lo) & (b[:, :3] <= hi)).all() and np.all(b[:, 2] == 0.8)
    assert abs(b[:, 0].mean()) < 0.05 and abs(b[:, 1].mean() - 0.25) < 0.02  # uniform in the box
    np.testing.assert_allclose(np.linalg.norm(b[:, 3:], axis=1), 1.0, atol=1e-12)
    assert (b[:, 6] >= 0).all()
    if rotation == "uniform":  # uniform on SO(3): E[R] = 0, every element of the rotation averages 0
        R = pose7_to_matrix(torch.from_numpy(b)).numpy()[:, :3, :3]
        assert np.abs(R.mean(0)).max() < 0.05
    elif rotation == "yaw":  # upright: z axis kept; the yaw uniform in [-pi, pi)
        assert not b[:, 3:5].any()
        yaw = 2 * np.arctan2(b[:, 5], b[:, 6])
        assert abs(yaw.mean()) < 0.1 and abs(np.var(yaw) - np.pi ** 2 / 3) < 0.2
    else:
        assert np.array_equal(b[:, 3:], np.tile([0.0, 0.0, 0.0, 1.0], (len(b), 1)))


def test_verify_passes_and_judges_with_the_recorded_base_pose(talos, tmp_path):
    out, _ = talos
    report = batchik.verify_dataset(out)
    assert report.ok, "\n".join(report.lines())
    assert report.rows == report.targets == N and report.shards_checked == 2
    assert report.pos_err["max"] <= POS_TOL
    # A base moved 1 cm (its shard's hash updated): every frame moves, the row fails its tolerance.
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    t = pq.read_table(bad / "data" / "shard-00001.parquet")
    base = column_numpy(t, "base_pose")
    base[3, 0] += 1e-2
    _rewrite_column(bad, 1, "base_pose", base)
    report = batchik.verify_dataset(bad)
    assert not report.ok and report.n_failures == 1 and not report.bad_shards
    f = report.failures[0]
    assert (f.shard, f.target_index) == (1, 15) and "fails its tolerance" in f.reason
    assert f.pos_err == pytest.approx(1e-2, rel=1e-3)  # the worst frame's error
    # A base quaternion that is not unit is a failure of its own.
    base[3, 0] -= 1e-2
    base[4, 3:] *= 1.01
    _rewrite_column(bad, 1, "base_pose", base)
    report = batchik.verify_dataset(bad)
    assert report.n_failures == 1 and "unit quaternion" in report.failures[0].reason
    assert report.failures[0].target_index == 16


# ----- resume ----------------------------------------------------------------------------------
def test_resume_makes_only_the_missing_shard_and_ends_identical(talos, tmp_path):
    out, _ = talos
    part = interrupted_copy(out, tmp_path / "part")
    info = batchik.generate_dataset("talos", N, part, **TALOS)
    assert (info.shards_kept, info.shards_written, info.rows_written) == (1, 1, 12)
    same_dataset(out, part)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(floating_base=False), "floating_base: True != False"),
        (dict(ee=["left_sole_link", "right_sole_link"]), "frames: "),
        (dict(ee="left_sole_link", floating_base=False), "frames: "),  # the single-frame layout
        (dict(base_rotation="yaw"), "base_sampling.rotation: 'uniform' != 'yaw'"),
        (dict(base_box=((-1, -1, 0), (1, 1, 1))), "base_sampling.box"),
    ],
)
def test_a_resume_with_other_frames_or_base_is_refused(talos, change, message):
    out, _ = talos
    before = (out / "_manifest.json").read_text()
    with pytest.raises(batchik.DatasetError, match="other settings") as exc:
        batchik.generate_dataset("talos", N, out, **{**TALOS, **change})
    assert message in str(exc.value)
    assert (out / "_manifest.json").read_text() == before


def test_a_run_killed_mid_way_resumes_to_the_uninterrupted_dataset(talos, tmp_path):
    """``batchik dataset`` of a whole-body robot, SIGKILLed after its first shard, run again."""
    n, shard = 48, 12
    args = ["dataset", "--robot", "talos", "--n", str(n), "--shard-size", str(shard), "--batch-size", "6",
            "--seeds", "4", "--seed", "3", "--workers", "1", "--progress", "none", "--out", str(tmp_path / "killed")]
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "batchik.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)

    def finished() -> int:
        try:
            return len(json.loads((out / "_manifest.json").read_text())["shards"])
        except (OSError, ValueError, KeyError):
            return 0

    deadline = time.monotonic() + 240
    while finished() < 1 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    done = finished()
    assert 1 <= done < n // shard, f"kill came too late to be mid-run ({done} shards finished)"
    resumed = subprocess.run([sys.executable, "-m", "batchik.cli", *args], capture_output=True, text=True,
                             timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{done} kept from before" in resumed.stdout
    assert "base_link (floating) -> [gripper_left_base_link" in resumed.stdout
    # The uninterrupted dataset, inline in this process: its first 24 targets are the fixture's.
    full = tmp_path / "full"
    batchik.generate_dataset("talos", n, full, **TALOS)
    same_dataset(full, out)
    assert batchik.verify_dataset(out).ok
    # its first shards are the fixture's (pieces depend on (seed, shard, piece) alone, not on n)
    assert batchik.read_dataset(full).slice(0, N).equals(batchik.read_dataset(talos[0]))


# ----- other whole-body robots -------------------------------------------------------------------
def test_a_fixed_tree_dataset_has_no_base_pose_and_is_judged_per_frame(tmp_path):
    out = tmp_path / "baxter"
    info = batchik.generate_dataset("baxter", 8, out, **{**TALOS, "shard_size": 8})
    r = batchik.load_robot("baxter")
    t = batchik.read_dataset(out)
    assert t.column_names == list(COLUMNS) and not info.settings.floating_base and info.settings.base_sampling == {}
    assert json.loads(t.schema.metadata[b"batchik.floating_base"]) is False
    assert column_numpy(t, "target").shape == (8, 2, 7)
    pe, re, ok = _reference(r, t)
    np.testing.assert_allclose(column_numpy(t, "pos_err"), pe, rtol=1e-6, atol=1e-10)
    assert np.array_equal(column_numpy(t, "success"), ok)
    assert batchik.verify_dataset(out).ok
    with pytest.raises(batchik.DatasetError, match="no column"):
        batchik.read_dataset(out, ["base_pose"])


def test_a_position_only_tree_dataset_judges_positions(tmp_path):
    out = tmp_path / "allegro"
    batchik.generate_dataset("allegro", 8, out, rot_weight=0.0, **{**TALOS, "shard_size": 8})
    r = batchik.load_robot("allegro")
    t = batchik.read_dataset(out)
    assert t.schema.metadata[b"batchik.rot_tol"] == b"null"
    pe, _, ok = _reference(r, t, position_only=True)
    np.testing.assert_allclose(column_numpy(t, "pos_err"), pe, rtol=1e-6, atol=1e-10)
    assert np.array_equal(column_numpy(t, "success"), ok) and ok.mean() >= 0.75
    assert batchik.verify_dataset(out).ok


def test_given_whole_body_targets_are_stored_as_given(tmp_path):
    r = batchik.load_robot("talos")
    _, _, T = ref.reachable_targets(str(r.urdf_path), True, r.frames, r.joint_names, 6, seed=4)
    out = tmp_path / "given"
    info = batchik.generate_dataset("talos", None, out, targets=T, **{**TALOS, "shard_size": 6})
    assert info.settings.base_sampling == {} and info.settings.targets_sha256 is not None
    t = batchik.read_dataset(out)
    stored = pose7_to_matrix(torch.from_numpy(column_numpy(t, "target"))).numpy()
    np.testing.assert_allclose(stored, T, atol=1e-12)
    _, _, ok = _reference(r, t)
    assert np.array_equal(column_numpy(t, "success"), ok)
    assert batchik.verify_dataset(out).ok


def test_the_cli_records_the_base_box_and_rotation(tmp_path, capsys):
    out = tmp_path / "cli"
    args = ["dataset", "--robot", "talos", "--n", "3", "--seeds", "2", "--workers", "1", "--progress", "none",
            "--base-box", "-1", "1", "-2", "2", "0.9", "0.9", "--base-rotation", "yaw", "--out", str(out)]
    assert cli.main(args) == 0
    text = capsys.readouterr().out
    assert "base       drawn in [-1, -2, 0.9] .. [1, 2, 0.9] m, rotation yaw" in text
    assert read_manifest(out).settings.base_sampling == {"box": [[-1.0, -2.0, 0.9], [1.0, 2.0, 0.9]],
                                                         "rotation": "yaw"}
    assert batchik.verify_dataset(out).ok


# ----- refusals ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "robot, kwargs, argument, message",
    [
        ("baxter", dict(base_box=((0, 0, 0), (1, 1, 1))), "base_box", "fixed base"),
        ("baxter", dict(base_rotation="yaw"), "base_rotation", "fixed base"),
        ("talos", dict(base_rotation="tilted"), "base_rotation", "expected one of"),
        ("talos", dict(base_box=(0, 1)), "base_box", "each 3 numbers"),
        ("talos", dict(base_box=((1, 0, 0), (0, 1, 1))), "base_box", "lo <= hi"),
        ("talos", dict(targets=np.tile(np.r_[0, 0, 0, 0, 0, 0, 1.0], (5, 2, 1))), "targets", "expected 4 frames"),
        ("talos", dict(targets=np.tile(np.r_[0, 0, 0, 0, 0, 0, 1.0], (5, 4, 1)), base_rotation="yaw"),
         "base_rotation", "targets are given"),
    ],
)
def test_what_a_whole_body_dataset_does_not_take_is_refused_before_anything_is_written(
        tmp_path, robot, kwargs, argument, message):
    out = tmp_path / "never"
    n = None if "targets" in kwargs else 10
    with pytest.raises(batchik.InputError, match=message) as exc:
        batchik.generate_dataset(robot, n, out, progress="none", workers=1, **kwargs)
    assert exc.value.argument == argument
    assert not out.exists()
