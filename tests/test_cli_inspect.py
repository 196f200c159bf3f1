"""`batchik inspect`: the table's values are Pinocchio's (float64 Jacobian, numpy SVD); bad input is one line."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from .conftest import oracle, robot, run_cli_cases
from .test_cli import run


_PANDA_Q = [0.0, -0.8, 0.0, -2.4, 0.0, 1.6, 0.8]
_UR5_Q = np.array([[0.0] * 6, [0.0, -1.2, 1.5, -1.0, 1.2, 0.3]])
_BAXTER_Q = [0.0, -0.5, 0.0, 1.0, 0.0, 0.5, 0.0] * 2


@functools.lru_cache(maxsize=1)
def _talos_q() -> tuple[np.ndarray, np.ndarray]:
    """``(q (2, 28), base_pose (2, 7))``: two reachable Talos configurations."""
    from . import wholebody_reference as ref

    r = robot("talos")
    q, base_pose, _ = ref.reachable_targets(str(r.urdf_path), True, r.frames, r.joint_names, 2, seed=4)
    return q, base_pose


@pytest.fixture(scope="module")
def inspected(tmp_path_factory) -> dict:
    """The commands of the tests below (all but the first), one after the other in one real
    process: the ~3 s of imports and robot loading are paid once, not once per command."""
    d = tmp_path_factory.mktemp("inspect")
    np.save(d / "ur5_q.npy", _UR5_Q)
    np.save(d / "bad.npy", np.zeros((3, 4)))
    np.save(d / "nan.npy", np.full((2, 7), np.nan))
    (d / "junk.npy").write_bytes(b"not an array")
    np.save(d / "talos_q.npy", _talos_q()[0])
    panda = ["inspect", "--robot", "panda"]
    commands = {
        "ur5 file": ["inspect", "--robot", "ur5", "--q-file", d / "ur5_q.npy"],
        "q of 2": [*panda, "--q", "0", "1"],
        "bad file": [*panda, "--q-file", d / "bad.npy"],
        "missing file": [*panda, "--q-file", d / "missing.npy"],
        "nan file": [*panda, "--q-file", d / "nan.npy"],
        "nan q": [*panda, "--q", "0", "0", "0", "nan", "0", "0", "0"],
        "junk file": [*panda, "--q-file", d / "junk.npy"],
        "talos": ["inspect", "--robot", "talos", "--dtype", "float64", "--q-file", d / "talos_q.npy"],
        "baxter": ["inspect", "--robot", "baxter", "--q", *map(str, _BAXTER_Q)],
        "baxter q of 2": ["inspect", "--robot", "baxter", "--q", "0", "1"],
    }
    return dict(zip(commands, run_cli_cases([(argv, d) for argv in commands.values()])))


def _rows(stdout: str) -> list[list[str]]:
    lines = stdout.splitlines()
    start = next(i for i, line in enumerate(lines) if line.lstrip().startswith("#")) + 1
    return [line.split() for line in lines[start:] if line[:5].strip().isdigit()]


def test_inspect_prints_pinocchios_singular_values_for_q_on_the_command_line():
    q = _PANDA_Q
    out = run("inspect", "--robot", "panda", "--dtype", "float64", "--q", *map(str, q))  # `python -m batchik.cli`
    assert out.returncode == 0, out.stderr
    (row,) = _rows(out.stdout)
    J = oracle("panda").jacobian(np.array(q))
    s = np.linalg.svd(J, compute_uv=False)
    assert np.isclose(float(row[1]), s[0], rtol=1e-3) and np.isclose(float(row[2]), s[-1], rtol=1e-3)
    assert np.isclose(float(row[5]), np.prod(s), rtol=1e-3)
    assert np.isclose(float(row[6]), s[0] / s[-1], rtol=1e-3)
    assert row[-1] == "no"


def test_inspect_reads_a_file_and_flags_the_stretched_arm(inspected):
    q = _UR5_Q
    out = inspected["ur5 file"]
    assert out.returncode == 0, out.stderr
    rows = _rows(out.stdout)
    assert [r[-1] for r in rows] == ["YES", "no"]
    s = np.linalg.svd(oracle("ur5").jacobian(q[1]), compute_uv=False)
    assert np.isclose(float(rows[1][2]), s[-1], rtol=1e-3)


def test_inspect_bad_input_is_one_line_and_exit_2(inspected):
    q, bad, missing = inspected["q of 2"], inspected["bad file"], inspected["missing file"]
    assert q.returncode == 2 and q.stderr.strip().startswith("batchik: error: --q: expected 7 values")
    assert len(q.stderr.strip().splitlines()) == 1
    assert bad.returncode == 2 and "--q-file: expected an (N, 7) array" in bad.stderr
    assert missing.returncode == 2 and "--q-file: no file" in missing.stderr


def test_inspect_names_the_flag_that_held_nan_and_reads_files_with_the_shared_loader(inspected):
    nan_file, nan_q, out = inspected["nan file"], inspected["nan q"], inspected["junk file"]
    assert nan_file.returncode == 2 and nan_file.stderr.strip() == "batchik: error: --q-file: holds NaN or inf"
    assert nan_q.returncode == 2 and nan_q.stderr.strip() == "batchik: error: --q: holds NaN or inf"
    assert out.returncode == 2 and "is not a .npy array file" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_inspect_a_whole_body_robot_lists_its_frames_and_each_frames_singular_values(inspected):
    """Talos (floating, 4 frames): a row per frame (its own singular values, Pinocchio's, the base
    held) and one for the stacked Jacobian per configuration, then the limits' table."""
    from . import wholebody_reference as ref

    r = robot("talos")
    q, base_pose = _talos_q()
    out = inspected["talos"]
    assert out.returncode == 0, out.stderr
    assert "4 frames" in out.stdout and "floating" in out.stdout
    for name, n in zip(r.frames, (9, 9, 6, 6)):
        assert f"{name}: {n} joints on its path" in out.stdout
    rows = _rows(out.stdout)
    jac, limits = rows[: 2 * 5], rows[2 * 5 :]
    assert [row[1] for row in jac[:5]] == [*r.frames, "stacked"]
    J = ref.frame_jacobians(str(r.urdf_path), True, r.frames, r.joint_names, q, base_pose)  # (2, 4, 6, 28)
    for k in range(2):
        for f in range(4):
            row = jac[5 * k + f]
            own = np.linalg.svd(J[k, f][:, np.abs(J[k, f]).max(0) > 0], compute_uv=False)
            assert int(row[0]) == k
            assert np.isclose(float(row[2]), own[0], rtol=1e-3) and np.isclose(float(row[3]), own[-1], rtol=1e-3)
            assert np.isclose(float(row[6]), np.prod(own), rtol=1e-3)
            assert row[-1] == ("YES" if own[-1] < 1e-2 else "no")
        stacked = jac[5 * k + 4]
        s = np.linalg.svd(J[k].reshape(24, 28), compute_uv=False)
        assert stacked[2:5] == ["(24", "x", "28)"] and np.isclose(float(stacked[6]), s[-1], rtol=1e-3)
    lo, hi = np.array(r.lower64), np.array(r.upper64)
    dist = np.minimum(q - lo, hi - q)
    assert len(limits) == 2
    np.testing.assert_allclose([float(row[1]) for row in limits], dist.min(1), atol=1e-4)
    assert [row[2] for row in limits] == [r.joint_names[int(i)] for i in dist.argmin(1)]


def test_inspect_a_fixed_base_tree_takes_q_on_the_command_line(inspected):
    out, short = inspected["baxter"], inspected["baxter q of 2"]
    assert out.returncode == 0, out.stderr
    assert "left_gripper: 7 joints on its path" in out.stdout and "floating" not in out.stdout
    rows = _rows(out.stdout)
    assert [row[1] for row in rows[:3]] == ["left_gripper", "right_gripper", "stacked"] and len(rows) == 4
    assert short.returncode == 2 and "--q: expected 14 values" in short.stderr
