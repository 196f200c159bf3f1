"""The batchik command line, run as a real process."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest
import torch

import batchik

from .conftest import robot, run_cli_cases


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


@pytest.fixture(scope="module")
def solved_forms(tmp_path_factory) -> dict:
    """``{form: (folder, CompletedProcess)}``: ``batchik solve`` of 20 UR5 targets given as (4, 4)
    matrices and as pose7 rows, both in one real process."""
    import pinocchio as pin

    r = robot("ur5", torch.float32)
    T = r.fk(r.sample(20, generator=0)).double().numpy()
    cases = {}
    for form, targets in (("matrix", T), ("pose7", np.stack([pin.SE3ToXYZQUAT(pin.SE3(t)) for t in T]))):
        d = tmp_path_factory.mktemp(form)
        np.save(d / "T.npy", targets)
        cases[form] = (["solve", "--robot", "ur5", "--targets", d / "T.npy", "--out", d / "S.npz",
                        "--seeds", "4", "--pos-tol", "1e-4", "--rot-tol", "1e-3"], d)
    return {form: (d, out) for (form, (_, d)), out in zip(cases.items(), run_cli_cases(cases.values()))}


@pytest.mark.parametrize("form", ["matrix", "pose7"])
def test_solve_writes_the_public_npz_contract(solved_forms, form):
    r = robot("ur5", torch.float32)
    tmp_path, out = solved_forms[form]
    assert out.returncode == 0, out.stderr
    assert "success" in out.stdout
    S = np.load(tmp_path / "S.npz")
    assert S["q"].shape == (20, 6) and S["success"].shape == S["pos_err"].shape == S["rot_err"].shape == (20,)
    assert list(S["joint_names"]) == list(r.joint_names)
    assert S["success"].mean() >= 0.95 and float(S["pos_tol"]) == 1e-4


_BAD_ARGS = [
    (["solve", "--robot", "nope", "--targets", "T.npy", "--out", "S.npz"], "--targets: no file"),
    (["solve", "--robot", "pandaa", "--targets", "T.npy", "--out", "S.npz"], "did you mean panda"),
    (["solve", "--robot", "panda", "--ee", "panda_hnd", "--targets", "T.npy", "--out", "S.npz"], "close names"),
    (["solve", "--robot", "panda", "--targets", "bad.npy", "--out", "S.npz"], "targets: expected shape"),
    (["solve", "--robot", "panda", "--targets", "nan.npy", "--out", "S.npz"], "non-finite"),
    (["demo", "--robot", "panda", "--n", "0"], "--n"),
    (["demo", "--robot", "panda", "--n", "5", "--device", "cuda:7"], "device"),
]


@pytest.fixture(scope="module")
def bad_input_runs(tmp_path_factory) -> dict:
    """Every case of the test below, each in a folder of its own, run in one real process."""
    cases = []
    for args, message in _BAD_ARGS:
        cwd = tmp_path_factory.mktemp("bad_input")
        np.save(cwd / "T.npy", np.tile(np.eye(4), (2, 1, 1)))
        np.save(cwd / "bad.npy", np.zeros((2, 5)))
        np.save(cwd / "nan.npy", np.full((2, 7), np.nan))
        if "pandaa" in args or "panda_hnd" in args:
            pass
        elif args[2] == "nope":
            args = [a if a != "T.npy" else "missing.npy" for a in args]
        cases.append((args, cwd))
    return {message: out for (_, message), out in zip(_BAD_ARGS, run_cli_cases(cases))}


@pytest.mark.parametrize("args, message", _BAD_ARGS)
def test_bad_input_is_one_line_and_a_nonzero_exit(bad_input_runs, args, message):
    out = bad_input_runs[message]
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("batchik: error:"), out.stderr
    assert message in lines[0]
    assert "Traceback" not in out.stderr


def test_demo_prints_a_summary():
    out = run("demo", "--robot", "ur5", "--n", "200", "--seeds", "4")
    assert out.returncode == 0, out.stderr
    assert "success" in out.stdout and "targets/s" in out.stdout


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize(
    "error, status, message",
    [
        (ImportError("No module named 'meshcat'"), 1, "batchik: error: No module named 'meshcat'"),
        (ModuleNotFoundError("No module named 'ray'"), 1, "pip install"),
        (RuntimeError("CUDA error: out of memory\nCUDA kernel errors might be..."), 1,
         "batchik: error: RuntimeError: CUDA error: out of memory CUDA kernel"),
        (None, 1, "batchik: error: BrokenProcessPool: "),
        (KeyboardInterrupt(), 130, "batchik: interrupted; run the same command again to resume"),
    ],
)
def test_a_failing_run_is_one_line_and_its_own_exit_status(monkeypatch, capsys, tmp_path, error, status, message):
    from concurrent.futures.process import BrokenProcessPool

    from batchik import cli

    error = BrokenProcessPool("A process in the process pool was terminated abruptly") if error is None else error

    def boom(args):
        raise error

    monkeypatch.setattr(cli, "_cmd_dataset", boom)
    assert cli.main(["dataset", "--robot", "ur5", "--n", "10", "--out", str(tmp_path / "d")]) == status
    line = _one_line_error(capsys)
    assert line.startswith("batchik: ") and message in line, line


@pytest.mark.parametrize("terminated", [False, True])
def test_an_interrupt_that_a_kernel_wrapped_is_still_an_interrupt(monkeypatch, capsys, tmp_path, terminated):
    """Ctrl-C or SIGTERM landing while a numba kernel calls back into Python (its ``_numba_unpickle``)
    comes out of the kernel as a ``SystemError`` whose cause is the ``KeyboardInterrupt`` (seen in a
    fresh-clone CI, ``test_ctrl_c_stops_a_huge_cli_run_promptly_with_the_resume_message``): still the
    interruption's one line and status; any other ``SystemError`` is not turned into one."""
    from batchik import cli

    def wrapped(args):
        try:
            raise cli._Terminated if terminated else KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("<function _numba_unpickle at 0x0> returned a result with an exception set") from exc

    monkeypatch.setattr(cli, "_cmd_dataset", wrapped)
    args = ["dataset", "--robot", "ur5", "--n", "10", "--out", str(tmp_path / "d")]
    assert cli.main(args) == (143 if terminated else 130)
    what = "terminated" if terminated else "interrupted"
    assert _one_line_error(capsys) == f"batchik: {what}; run the same command again to resume"

    def other(args):
        raise SystemError("a bug")

    monkeypatch.setattr(cli, "_cmd_dataset", other)
    with pytest.raises(SystemError, match="a bug"):
        cli.main(args)


def test_an_interrupted_command_other_than_dataset_says_so_in_one_line(monkeypatch, capsys):
    from batchik import cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_cmd_demo", interrupted)
    assert cli.main(["demo", "--robot", "ur5", "--n", "5"]) == 130
    assert _one_line_error(capsys) == "batchik: interrupted"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--out", "d"], "--n: the number of targets is needed"),
        (["--n", "0", "--out", "d"], "--n: expected an int >= 1, got 0"),
        (["--targets", "missing.npy", "--out", "d"], "--targets: no file 'missing.npy'"),
        (["--targets", "words.npy", "--out", "d"], "--targets: 'words.npy' holds <U3 values, expected numbers"),
        (["--n", "10", "--shard-size", "0", "--out", "d"], "--shard-size: expected an int >= 1"),
        (["--n", "10", "--seeds", "0", "--out", "d"], "--seeds: expected an int >= 1"),
        (["--n", "10", "--workers", "0", "--out", "d"], "--workers: expected an int >= 1"),
        (["--n", "10", "--solutions", "some", "--out", "d"], "argument --solutions: invalid choice"),
    ],
)
def test_dataset_bad_input_gets_the_librarys_message_naming_the_flag(monkeypatch, capsys, tmp_path, args, message):
    from batchik import cli

    monkeypatch.chdir(tmp_path)
    np.save(tmp_path / "words.npy", np.array(["abc", "def"]))
    assert cli.main(["dataset", "--robot", "ur5", "--progress", "none", *args]) == 2
    line = _one_line_error(capsys)
    assert line.startswith("batchik: error: ") and message in line, line
    assert not (tmp_path / "d").exists()


def test_seeds_help_gives_each_commands_true_default(capsys):
    from batchik import cli
    from batchik.datasets.generate import DEFAULT_SEEDS_ALL

    default = batchik.SolveConfig().seeds_per_target

    def help_of(command: str) -> str:
        with pytest.raises(SystemExit):
            cli.main([command, "--help"])
        return " ".join(capsys.readouterr().out.split())

    for command in ("solve", "demo"):
        assert f"seeds per target (default {default})" in help_of(command)
    text = help_of("dataset")
    assert f"default {default} with --solutions best, {DEFAULT_SEEDS_ALL} with --solutions all" in text
    cfg = batchik.SolveConfig()
    for flag, want in (("--pos-tol", cfg.pos_tol), ("--rot-tol", cfg.rot_tol), ("--max-iters", cfg.max_iters)):
        (shown,) = re.findall(rf"{flag} \S+ [^(]*\(default ([^)]+)\)", text)
        assert float(shown) == want, (flag, shown)


def test_report_format_choices_are_the_report_formats():
    from batchik import cli, report

    (fmt,) = [a for a in cli._parser()._subparsers._group_actions[0].choices["report"]._actions if a.dest == "format"]
    assert tuple(fmt.choices) == report.REPORT_FORMATS


def test_version_is_the_package_metadata():
    from importlib.metadata import version

    out = run("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"batchik {version('batchik')}"


@pytest.mark.parametrize("name", ["S.npz", "results"])
def test_solve_refuses_a_directory_as_out_before_solving(monkeypatch, capsys, tmp_path, name):
    from batchik import cli

    np.save(tmp_path / "T.npy", np.tile(np.eye(4), (2, 1, 1)))
    (tmp_path / name).mkdir()

    def no_solve(*args, **kwargs):
        raise AssertionError("solved before refusing --out")

    monkeypatch.setattr(batchik, "solve", no_solve)
    status = cli.main(["solve", "--robot", "ur5", "--targets", str(tmp_path / "T.npy"), "--out", str(tmp_path / name)])
    line = _one_line_error(capsys)
    assert status == 2 and line.startswith("batchik: error: --out: ") and "is a directory" in line, line
    assert not list(tmp_path.rglob("*.part.npz"))


def test_solve_on_a_full_disk_is_a_run_failure_and_leaves_no_part_file(monkeypatch, capsys, tmp_path):
    import errno

    from batchik import cli

    np.save(tmp_path / "T.npy", np.tile(np.eye(4), (2, 1, 1)))

    def full(path, **arrays):
        with open(path, "wb") as f:
            f.write(b"PK")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", full)
    status = cli.main(["solve", "--robot", "ur5", "--targets", str(tmp_path / "T.npy"),
                       "--out", str(tmp_path / "S.npz"), "--seeds", "1", "--max-iters", "2"])
    line = _one_line_error(capsys)
    assert status == 1 and "S.npz" in line and "No space left on device" in line, line
    assert not list(tmp_path.glob("*.npz"))


def test_dataset_text_counts_one_shard_one_target_in_the_singular(tmp_path, capsys):
    from batchik import cli

    out = tmp_path / "one"
    assert cli.main(["dataset", "--robot", "ur5", "--n", "1", "--seeds", "2", "--workers", "1", "--progress", "log",
                     "--out", str(out)]) == 0
    text = capsys.readouterr()
    assert "1/1 target (100.0%)" in text.err
    assert "1 in 1 shard, 1 row," in text.out and "1 shard written" in text.out and "2 seeds per target" in text.out
    assert cli.main(["verify", str(out)]) == 0
    report = capsys.readouterr().out
    assert "1/1 shard checked, 1 row, 1 target " in report
    # (A rate is a unit, "rows/s", at any value: "1 rows/s" on a slow host is not a count.)
    assert not re.search(r"\b1 (shards|targets|rows|seeds)\b(?!/s)", text.out + text.err + report)


def test_ctrl_c_once_the_dataset_is_complete_is_not_an_interruption(monkeypatch, capsys, tmp_path):
    """A Ctrl-C while the workers are being stopped after the last shard: the dataset is done, so
    the command says so (exit 0, the summary), not 'interrupted' (130)."""
    from batchik import cli
    from batchik.datasets import engines

    def interrupted_while_closing(self, abort=False):
        raise KeyboardInterrupt

    monkeypatch.setattr(engines.InlineEngine, "close", interrupted_while_closing)
    status = cli.main(["dataset", "--robot", "ur5", "--n", "4", "--shard-size", "2", "--seeds", "2", "--workers", "1",
                       "--progress", "none", "--out", str(tmp_path / "d")])
    text = capsys.readouterr()
    assert status == 0 and "interrupted" not in text.err, text.err
    assert "2 shards written" in text.out
    assert batchik.datasets.read_manifest(tmp_path / "d").complete


def test_the_license_file_is_the_declared_bsd_3_clause():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    from pathlib import Path

    root = Path(__file__).parent.parent
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    text = (root / "LICENSE").read_text()
    assert project["license"] == "BSD-3-Clause" and project["license-files"] == ["LICENSE"]
    assert text.startswith("BSD 3-Clause License") and "the batchik developers" in text.splitlines()[2]
    assert "Neither the name of the copyright holder" in text


# Every command, fed bad input, answers with exactly one short line on stderr and a non-zero exit:
# no traceback, no library chatter (yourdfpy/lxml logging, torch's dispatcher dumps, numpy advice).
# The cases run in one fresh process (conftest.run_cli_cases: file descriptor 2 captured per case),
# so that what a C library or the logging module's last-resort handler prints is caught too.
_S = ["--targets", "T.npy", "--out", "S.npz"]
_BAD_INPUT = {
    "no command": [],
    "robots: unknown flag": ["robots", "--bogus"],
    "solve: no targets file": ["solve", "--robot", "panda", "--targets", "missing.npy", "--out", "S.npz"],
    "solve: a text file named .npy": ["solve", "--robot", "panda", "--targets", "text.npy", "--out", "S.npz"],
    "solve: targets of a wrong shape": ["solve", "--robot", "panda", "--targets", "bad.npy", "--out", "S.npz"],
    "solve: NaN targets": ["solve", "--robot", "panda", "--targets", "nan.npy", "--out", "S.npz"],
    "solve: truncated URDF": ["solve", "--robot", "trunc.urdf", *_S],
    "solve: empty URDF": ["solve", "--robot", "empty.urdf", *_S],
    "solve: a 100 kB robot name": ["solve", "--robot", "x" * 100_000, *_S],
    "solve: unknown robot": ["solve", "--robot", "pandaa", *_S],
    "solve: unknown end frame": ["solve", "--robot", "panda", "--ee", "panda_hnd", *_S],
    "solve: mps": ["solve", "--robot", "panda", "--device", "mps", *_S],
    "solve: meta": ["solve", "--robot", "panda", "--device", "meta", *_S],
    "solve: seed of 70 bits": ["solve", "--robot", "panda", "--seed", str(2**70), *_S],
    "solve: negative tolerance": ["solve", "--robot", "panda", "--pos-tol", "-1", *_S],
    "solve: no seeds": ["solve", "--robot", "panda", "--seeds", "0", *_S],
    "demo: no targets": ["demo", "--robot", "ur5", "--n", "0"],
    "demo: missing GPU": ["demo", "--robot", "ur5", "--n", "5", "--device", "cuda:7"],
    "demo: NaN rot weight": ["demo", "--robot", "ur5", "--n", "5", "--rot-weight", "nan"],
    "demo: seed too large": ["demo", "--robot", "ur5", "--n", "5", "--seed", str(2**64)],
    "dataset: no targets": ["dataset", "--robot", "ur5", "--n", "0", "--out", "d", "--progress", "none"],
    "dataset: text targets": ["dataset", "--robot", "ur5", "--targets", "text.npy", "--out", "d"],
    "dataset: no workers": ["dataset", "--robot", "ur5", "--n", "5", "--workers", "0", "--out", "d"],
    "dataset: truncated URDF": ["dataset", "--robot", "trunc.urdf", "--n", "5", "--out", "d"],
    "dataset: seed of 70 bits": ["dataset", "--robot", "ur5", "--n", "5", "--seed", str(2**70), "--out", "d"],
    "verify: no directory": ["verify", "missing-dir"],
    "verify: not a dataset": ["verify", "."],
    "report: no targets": ["report", "--robot", "ur5", "--n", "0", "--out", "r"],
    "report: unknown robot": ["report", "--robot", "nope", "--out", "r"],
    "report: meta": ["report", "--robot", "ur5", "--device", "meta", "--out", "r"],
    "inspect: wrong number of joints": ["inspect", "--robot", "panda", "--q", "0", "0"],
    "inspect: a text file named .npy": ["inspect", "--robot", "panda", "--q-file", "text.npy"],
    "inspect: NaN": ["inspect", "--robot", "ur5", "--q", "0", "0", "0", "nan", "0", "0"],
    "inspect: mps": ["inspect", "--robot", "ur5", "--device", "mps", "--q", "0", "0", "0", "0", "0", "0"],
}


def test_every_command_answers_bad_input_with_exactly_one_short_line(tmp_path):
    urdf = (batchik.registry.example_robot_data_dir() / batchik.BUNDLED_ROBOTS["ur5"].urdf).read_text()
    (tmp_path / "trunc.urdf").write_text(urdf[: len(urdf) // 3])
    (tmp_path / "empty.urdf").write_text("")
    (tmp_path / "text.npy").write_text("0 0 0 0 0 0 1\n")
    np.save(tmp_path / "T.npy", np.tile(np.eye(4), (2, 1, 1)))
    np.save(tmp_path / "bad.npy", np.zeros((2, 5)))
    np.save(tmp_path / "nan.npy", np.full((2, 7), np.nan))
    results = run_cli_cases([(argv, tmp_path) for argv in _BAD_INPUT.values()])
    bad = {}
    for case, out in zip(_BAD_INPUT, results):
        rc, err = out.returncode, out.stderr
        lines = err.strip().splitlines()
        if not (rc not in (0, None) and len(lines) == 1 and lines[0].startswith("batchik: error: ")
                and len(lines[0]) <= 300 and "Traceback" not in err):
            bad[case] = (rc, err[:600])
    assert bad == {}
    assert not (tmp_path / "S.npz").exists() and not (tmp_path / "d").exists()


def test_a_warning_is_one_line_and_the_command_still_runs(capsys):
    from batchik import cli

    assert cli.main(["demo", "--robot", "ur5", "--n", "3", "--pos-tol", "1e-9", "--max-iters", "2"]) == 0
    captured = capsys.readouterr()
    assert captured.err.splitlines() == [
        "batchik: warning: pos_tol 1e-09 m below what a float32 q can meet (~3e-07 m, 1e-06 rad): most targets "
        "will fail; load the robot with dtype=torch.float64 (--dtype float64)"
    ]
    assert "success    0.00%" in captured.out


def test_the_flag_comes_from_the_errors_argument_not_its_wording():
    import argparse

    from batchik import cli
    from batchik.errors import InputError

    args = argparse.Namespace(command="solve", pos_tol=1.0, seeds=None, robot="panda")
    assert cli._as_flag(InputError("a tolerance of -1 m", argument="pos_tol"), args) == "--pos-tol: a tolerance of -1 m"
    assert cli._as_flag(InputError("seeds_per_target: expected an int >= 1, got 0"), args) == (
        "--seeds: expected an int >= 1, got 0")
    assert cli._as_flag(InputError("urdf: cannot parse x.urdf"), args) == "--robot: cannot parse x.urdf"
    # an argument the command has no flag for keeps its own name
    assert cli._as_flag(InputError("initial_q: holds NaN", argument="initial_q"), args) == "initial_q: holds NaN"
    assert cli._as_flag(InputError("targets: bad", argument=None), args) == "targets: bad"
