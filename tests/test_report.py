"""Evaluation reports: the solves behind them are Pinocchio-verified, the files are all there, and
``batchik report`` writes them (or fails with one line)."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("matplotlib")

import batchik
from batchik import report

from .conftest import robot

PLOT_KINDS = ("success_vs_seeds.png", "success_vs_tolerance.png", "error_histograms.png", "time_vs_batch.png")


@pytest.fixture(scope="module")
def evaluation():
    return report.evaluate_robot(robot("ur5", torch.float32), 24, seeds=(2, 1), batch_sizes=(8, 24), generator=3)


def test_evaluation_solves_the_same_reachable_targets_per_seed_count(evaluation):
    e = evaluation
    assert e.targets.shape == (24, 4, 4) and e.targets.dtype == torch.float64
    assert [r.all_q.shape[1] for r in e.by_seeds] == [1, 2]  # sorted
    assert all(not r.config.restarts and r.config.seeding == "uniform" for r in e.by_seeds)
    assert [len(r.q) for r in e.by_batch] == [8, 24] and e.main is e.by_batch[-1]
    assert e.main.config.seeds_per_target == batchik.SolveConfig().seeds_per_target


def test_evaluation_verdicts_are_pinocchios(evaluation):
    e = evaluation
    oracle = e.robot.oracle
    for res in (*e.by_seeds, e.main):
        j = oracle.judge(res.q.double().numpy(), e.targets.numpy(), res.pos_tol, res.rot_tol)
        np.testing.assert_array_equal(j.success, res.success.numpy())
    assert e.main.success_rate == 1.0  # reachable targets, default settings


def test_summary_holds_the_numbers(evaluation):
    s = evaluation.summary()
    assert s["robot"] == "ur5" and s["targets"] == 24 and s["dof"] == 6
    assert s["success_by_seeds"] == {"1": evaluation.by_seeds[0].success_rate, "2": evaluation.by_seeds[1].success_rate}
    assert set(s["seconds_by_batch"]) == {"8", "24"}


@pytest.mark.parametrize("fmt, name", [("html", "index.html"), ("md", "report.md")])
def test_report_has_the_table_and_every_plot_kind(tmp_path, evaluation, fmt, name):
    path = report.write_report([evaluation], tmp_path, fmt=fmt, dpi=40)
    assert path == tmp_path / name
    text = path.read_text()
    images = re.findall(r'src="([^"]+\.png)"', text) if fmt == "html" else re.findall(r"\]\(([^)]+\.png)\)", text)
    assert set(PLOT_KINDS) | {"failures_ur5.png"} == set(images)
    for image in images:
        assert (tmp_path / image).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "ur5" in text and "100.00" in text
    numbers = json.loads((tmp_path / "report.json").read_text())
    assert numbers["robots"][0]["success_rate"] == evaluation.main.success_rate


def test_bad_arguments_raise_errors_naming_them(evaluation, tmp_path):
    r = evaluation.robot
    with pytest.raises(batchik.InputError, match="n: expected an int >= 1, got 0"):
        report.evaluate_robot(r, 0)
    with pytest.raises(batchik.InputError, match="seeds"):
        report.evaluate_robot(r, 5, seeds=(0, 2))
    with pytest.raises(batchik.InputError, match="batch_sizes"):
        report.evaluate_robot(r, 5, batch_sizes=(10,))
    with pytest.raises(batchik.InputError, match="seeds_per_target"):
        report.evaluate_robot(r, 5, seeds_per_target=3)
    with pytest.raises(batchik.InputError, match="fmt"):
        report.write_report([evaluation], tmp_path, fmt="pdf")
    with pytest.raises(batchik.InputTypeError, match="evaluations"):
        report.write_report(["ur5"], tmp_path)


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "batchik.cli", *args], capture_output=True, text=True, timeout=600)


def test_cli_report_for_two_robots(tmp_path):
    out = cli("report", "--robot", "panda", "ur5", "--n", "16", "--seeds", "1", "2", "--out", str(tmp_path / "r"))
    assert out.returncode == 0, out.stderr
    assert "panda:" in out.stdout and "ur5:" in out.stdout and "wrote" in out.stdout
    page = (tmp_path / "r" / "index.html").read_text()
    for image in (*PLOT_KINDS, "failures_panda.png", "failures_ur5.png"):
        assert f'src="{image}"' in page and (tmp_path / "r" / image).is_file()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--robot", "pandaa", "--n", "4"], "did you mean panda"),
        (["--robot", "panda", "--n", "4", "--format", "pdf"], "--format"),
        (["--robot", "panda", "--n", "0"], "--n"),
        (["--robot", "panda", "--n", "4", "--seeds", "0"], "--seeds"),
        (["--robot", "panda", "--n", "4", "--device", "cuda:7"], "device"),
    ],
)
def test_cli_report_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, message):
    from batchik.cli import main

    assert main(["report", *args, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("batchik: error:") and message in lines[0], err
    assert not (tmp_path / "r").exists()


def test_report_of_a_whole_body_robot(tmp_path):
    """Baxter (2 frames): (n, F, 4, 4) targets, worst-frame errors in the table and the summary,
    every plot kind (per-frame series), the verdicts by the independent reference model."""
    from . import wholebody_reference as ref

    e = report.evaluate_robot(robot("baxter", torch.float32), 8, seeds=(1, 2), batch_sizes=(4, 8), generator=1)
    assert e.targets.shape == (8, 2, 4, 4) and e.main.pos_err.shape == (8, 2)
    r = e.robot
    pe, re = ref.reference_errors(str(r.urdf_path), False, r.frames, r.joint_names, e.main.q.double().numpy(), None,
                                  e.targets.numpy())
    ok = (pe <= e.main.pos_tol).all(1) & (re <= e.main.rot_tol).all(1)
    np.testing.assert_array_equal(ok, e.main.success.numpy())
    s = e.summary()
    assert s["frames"] == ["left_gripper", "right_gripper"] and s["floating"] is False and s["dof"] == 14
    assert s["pos_err_median"] == float(np.median(e.main.pos_err.numpy().max(1)))
    assert s["rot_err_p99"] == float(np.quantile(e.main.rot_err.numpy().max(1), 0.99))
    path = report.write_report([e], tmp_path, fmt="md", dpi=40)
    text = path.read_text()
    assert set(re_images(text)) == set(PLOT_KINDS) | {"failures_baxter.png"}
    assert "| baxter (2 frames) | 14 | 8 |" in text and "worst frame" in text
    numbers = json.loads((tmp_path / "report.json").read_text())
    assert numbers["robots"][0]["frames"] == ["left_gripper", "right_gripper"]


def re_images(markdown: str) -> list[str]:
    return re.findall(r"\]\(([^)]+\.png)\)", markdown)
