"""The batchik command line, run as a real process."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from .conftest import robot


def run(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "batchik.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


def test_robots_lists_every_bundled_robot():
    out = run("robots")
    assert out.returncode == 0, out.stderr
    for name in ("panda", "ur5", "kinova", "so100", "talos_left_arm", "baxter_right_arm"):
        assert name in out.stdout
    assert "panda_hand_tcp" in out.stdout


@pytest.mark.parametrize("form", ["matrix", "pose7"])
def test_solve_writes_the_public_npz_contract(tmp_path, form):
    r = robot("ur5", torch.float32)
    T = r.fk(r.sample(20, generator=0)).double().numpy()
    if form == "pose7":
        import pinocchio as pin

        T = np.stack([pin.SE3ToXYZQUAT(pin.SE3(t)) for t in T])
    np.save(tmp_path / "T.npy", T)
    out = run("solve", "--robot", "ur5", "--targets", str(tmp_path / "T.npy"), "--out", str(tmp_path / "S.npz"),
              "--seeds", "4", "--pos-tol", "1e-4", "--rot-tol", "1e-3")
    assert out.returncode == 0, out.stderr
    assert "success" in out.stdout
    S = np.load(tmp_path / "S.npz")
    assert S["q"].shape == (20, 6) and S["success"].shape == S["pos_err"].shape == S["rot_err"].shape == (20,)
    assert list(S["joint_names"]) == list(r.joint_names)
    assert S["success"].mean() >= 0.95 and float(S["pos_tol"]) == 1e-4


@pytest.mark.parametrize(
    "args, message",
    [
        (["solve", "--robot", "nope", "--targets", "T.npy", "--out", "S.npz"], "--targets: no file"),
        (["solve", "--robot", "pandaa", "--targets", "T.npy", "--out", "S.npz"], "did you mean panda"),
        (["solve", "--robot", "panda", "--ee", "panda_hnd", "--targets", "T.npy", "--out", "S.npz"], "close names"),
        (["solve", "--robot", "panda", "--targets", "bad.npy", "--out", "S.npz"], "targets: expected shape"),
        (["solve", "--robot", "panda", "--targets", "nan.npy", "--out", "S.npz"], "non-finite"),
        (["demo", "--robot", "panda", "--n", "0"], "--n"),
        (["demo", "--robot", "panda", "--n", "5", "--device", "cuda:7"], "device"),
    ],
)
def test_bad_input_is_one_line_and_a_nonzero_exit(tmp_path, args, message):
    np.save(tmp_path / "T.npy", np.tile(np.eye(4), (2, 1, 1)))
    np.save(tmp_path / "bad.npy", np.zeros((2, 5)))
    np.save(tmp_path / "nan.npy", np.full((2, 7), np.nan))
    if "pandaa" in args or "panda_hnd" in args:
        pass
    elif args[2] == "nope":
        args = [a if a != "T.npy" else "missing.npy" for a in args]
    out = run(*args, cwd=tmp_path)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("batchik: error:"), out.stderr
    assert message in lines[0]
    assert "Traceback" not in out.stderr


def test_demo_prints_a_summary():
    out = run("demo", "--robot", "ur5", "--n", "200", "--seeds", "4")
    assert out.returncode == 0, out.stderr
    assert "success" in out.stdout and "targets/s" in out.stdout
