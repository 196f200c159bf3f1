"""The command line in the field: ``batchik targets``, where ``solve --out`` and ``report --out``
write (and refuse to), what ``batchik robots`` imports, the thread cap, and where the benchmarks
write by default."""

from __future__ import annotations

import ast
import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import batchik
from batchik import cli
from batchik.solver import threads as th

from .collision_reference import reference_model, srdf_path
from .conftest import robot

ROOT = Path(__file__).resolve().parents[1]


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("batchik: error: ") and "\n" not in err, err
    return err


def pinocchio_poses(urdf: Path, frame: str, names, q: np.ndarray) -> np.ndarray:
    """(N, 7) XYZQUAT of ``frame`` at ``q`` (columns named ``names``), by Pinocchio alone: the
    URDF's other joints at neutral."""
    import pinocchio as pin

    model = pin.buildModelFromUrdf(str(urdf))
    data = model.createData()
    fid = model.getFrameId(frame)
    out = []
    for row in q:
        qp = pin.neutral(model)
        for name, v in zip(names, row):
            qp[model.joints[model.getJointId(name)].idx_q] = v
        pin.framesForwardKinematics(model, data, qp)
        out.append(pin.SE3ToXYZQUAT(data.oMf[fid]))
    return np.array(out)


# ----- batchik targets ---------------------------------------------------------------------------
def test_targets_are_the_float64_fk_of_configurations_in_the_limits_and_solve_solves_them(tmp_path, capsys):
    T, Q = tmp_path / "T.npy", tmp_path / "Q.npy"
    assert cli.main(["targets", "--robot", "panda", "--n", "50", "--out", str(T), "--q-out", str(Q),
                     "--seed", "4"]) == 0
    out = capsys.readouterr().out.strip()
    assert "\n" not in out and out.startswith(f"wrote {T}: (50, 7) float64") and f"and {Q}: those (50, 7)" in out
    targets, q = np.load(T), np.load(Q)
    assert targets.shape == (50, 7) and targets.dtype == np.float64 and q.dtype == np.float64
    r = robot("panda")
    lo, hi = r.limits64
    assert ((q >= lo) & (q <= hi)).all()
    ref = pinocchio_poses(r.urdf_path, r.ee, r.joint_names, q)
    np.testing.assert_allclose(targets[:, :3], ref[:, :3], atol=1e-12)
    same_quat = np.minimum(np.abs(targets[:, 3:] - ref[:, 3:]).max(1), np.abs(targets[:, 3:] + ref[:, 3:]).max(1))
    assert same_quat.max() < 1e-12  # q and -q are one rotation
    # the same seed draws the same targets
    assert cli.main(["targets", "--robot", "panda", "--n", "50", "--out", str(tmp_path / "U"), "--seed", "4"]) == 0
    np.testing.assert_array_equal(np.load(tmp_path / "U.npy"), targets)
    capsys.readouterr()
    assert cli.main(["solve", "--robot", "panda", "--targets", str(T), "--out", str(tmp_path / "S.npz")]) == 0
    S = np.load(tmp_path / "S.npz")
    assert S["success"].shape == (50,) and S["success"].all()


def test_targets_of_a_robot_of_several_frames_are_what_solve_reads(tmp_path, capsys):
    T = tmp_path / "B.npy"
    assert cli.main(["targets", "--robot", "baxter", "--n", "4", "--out", str(T)]) == 0
    assert np.load(T).shape == (4, 2, 7)
    assert cli.main(["solve", "--robot", "baxter", "--targets", str(T), "--out", str(tmp_path / "S.npz")]) == 0
    assert np.load(tmp_path / "S.npz")["success"].all()
    capsys.readouterr()


def test_targets_in_a_world_come_from_configurations_clear_of_it_and_of_the_robot(tmp_path, capsys):
    world = {"spheres": [{"center": [0.45, 0.0, 0.45], "radius": 0.2}]}
    W = tmp_path / "W.json"
    W.write_text(json.dumps(world))
    T, Q = tmp_path / "T.npy", tmp_path / "Q.npy"
    assert cli.main(["targets", "--robot", "panda", "--n", "12", "--out", str(T), "--q-out", str(Q),
                     "--world", str(W)]) == 0
    assert "clear of itself and the world" in capsys.readouterr().out
    q = np.load(Q)
    r = robot("panda")
    judge = reference_model(r, srdf_path("panda"), world=world)
    assert not judge.collides(q).any()
    # the sphere is in the way of many random configurations: the filter did something
    assert judge.collides(r.sample(40, generator=1).numpy()).sum() >= 5
    np.testing.assert_allclose(np.load(T)[:, :3], pinocchio_poses(r.urdf_path, r.ee, r.joint_names, q)[:, :3],
                               atol=1e-12)


@pytest.mark.parametrize("argv, message", [
    (["--n", "0", "--out", "T.npy"], "--n: expected an int >= 1"),
    (["--n", "3", "--out", "missing/T.npy"], "--out: the folder 'missing' of 'missing/T.npy' does not exist"),
    (["--n", "3", "--out", "T.npy", "--q-out", "T"], "--q-out: the same file as --out"),
    (["--n", "3", "--out", "T.npy", "--margin", "0.1"], "--margin: 0.1 m given without a world"),
])
def test_targets_bad_input_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["targets", "--robot", "panda", *argv]) == 2
    assert message in one_error_line(capsys)
    assert not list(tmp_path.iterdir())


# ----- solve --out ---------------------------------------------------------------------------------
@pytest.fixture
def panda_targets(tmp_path) -> Path:
    r = robot("panda")
    np.save(tmp_path / "T.npy", r.fk(r.sample(3, generator=0)).numpy())
    return tmp_path / "T.npy"


def test_solve_refuses_an_out_in_a_missing_folder_and_creates_none(tmp_path, capsys, panda_targets):
    out = tmp_path / "nope" / "deeper" / "S.npz"
    assert cli.main(["solve", "--robot", "panda", "--targets", str(panda_targets), "--out", str(out)]) == 2
    assert f"--out: the folder {str(out.parent)!r}" in one_error_line(capsys)
    assert not (tmp_path / "nope").exists()


def test_solve_on_a_read_only_file_system_fails_as_a_run_naming_the_file_asked_for(tmp_path, capsys,
                                                                                  panda_targets, monkeypatch):
    """As a read-only mount answers (checked on a real one): the write fails with EROFS, and so does
    unlinking the temporary file that was never made."""
    out = tmp_path / "S.npz"

    def read_only(path, *args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    monkeypatch.setattr(cli.np, "savez", read_only)
    monkeypatch.setattr(Path, "unlink", read_only)
    assert cli.main(["solve", "--robot", "panda", "--targets", str(panda_targets), "--out", str(out)]) == 1
    err = one_error_line(capsys)
    assert f"cannot write {str(out)!r}" in err and ".part" not in err, err


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into a read-only folder")
def test_solve_and_report_into_a_read_only_folder_fail_before_the_work(tmp_path, capsys, panda_targets):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        assert cli.main(["solve", "--robot", "panda", "--targets", str(panda_targets),
                         "--out", str(folder / "S.npz")]) == 1
        assert "not writable" in one_error_line(capsys)
        assert cli.main(["report", "--robot", "ur5", "--n", "4", "--seeds", "1", "--out", str(folder / "r")]) == 1
        assert "not writable" in one_error_line(capsys)
    finally:
        folder.chmod(0o755)


# ----- report --out ------------------------------------------------------------------------------
def test_report_refuses_a_folder_holding_other_files_before_any_work(tmp_path, capsys):
    dataset = tmp_path / "ds"
    dataset.mkdir()
    (dataset / "manifest.json").write_text("{}")
    (dataset / "shard-00000.parquet").write_bytes(b"")
    assert cli.main(["report", "--robot", "ur5", "--n", "4", "--seeds", "1", "--out", str(dataset)]) == 2
    err = one_error_line(capsys)
    assert err.startswith("batchik: error: --out: ") and "already holds other files (manifest.json" in err, err
    assert sorted(p.name for p in dataset.iterdir()) == ["manifest.json", "shard-00000.parquet"]


def test_a_report_folder_is_created_empty_or_a_previous_reports(tmp_path):
    from batchik.report import check_report_dir

    assert check_report_dir(tmp_path / "new") == tmp_path / "new"
    assert check_report_dir(tmp_path) == tmp_path  # empty
    for name in ("index.html", "report.json", "success_vs_seeds.png", "failures_ur5.png"):
        (tmp_path / name).write_text("")
    assert check_report_dir(tmp_path) == tmp_path  # a previous report: written over
    (tmp_path / "notes.txt").write_text("")
    with pytest.raises(batchik.InputError, match="already holds other files") as info:
        check_report_dir(tmp_path)
    assert info.value.argument == "out_dir"
    with pytest.raises(batchik.InputError, match="does not exist"):
        check_report_dir(tmp_path / "missing" / "r")
    with pytest.raises(batchik.InputError, match="is a file"):
        check_report_dir(tmp_path / "notes.txt")


def test_report_that_cannot_be_written_is_a_failed_run_exit_1(tmp_path, capsys, monkeypatch):
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    def read_only(self, path, *args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    monkeypatch.setattr(Figure, "savefig", read_only)
    assert cli.main(["report", "--robot", "ur5", "--n", "4", "--seeds", "1", "--out", str(tmp_path / "r")]) == 1
    assert "cannot write the report into" in one_error_line(capsys)


# ----- batchik robots ----------------------------------------------------------------------------
def test_robots_imports_neither_torch_nor_pinocchio():
    code = ("import sys, io, contextlib\n"
            "from batchik.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
            "    rc = main(['robots'])\n"
            "heavy = sorted(m for m in ('torch', 'pinocchio', 'numba', 'yourdfpy', 'pytorch_kinematics') "
            "if m in sys.modules)\n"
            "print(rc, heavy, 'panda_hand_tcp' in out.getvalue())\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split("\n")[0] == "0 [] True", run.stdout


def test_import_batchik_is_light():
    code = "import sys, batchik; print(sorted(m for m in ('torch', 'pinocchio', 'numba') if m in sys.modules))"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "[]", (run.stdout, run.stderr)


def test_batchik_solve_is_only_the_function():
    """The solver's subpackage is ``batchik.solver``: importing any of its modules leaves the public
    ``batchik.solve`` the function, and no module ``batchik.solve`` exists."""
    import importlib
    import importlib.util

    import batchik.solver.lm  # noqa: F401

    assert callable(batchik.solve) and batchik.solve is importlib.import_module("batchik.solver").solve
    assert importlib.util.find_spec("batchik.solve") is None
    from batchik import Robot, SolveConfig, World, load_robot  # noqa: F401  (lazy names, ``from`` form)

    for name in batchik.__all__:
        assert getattr(batchik, name) is not None


def test_the_robots_table_matches_the_loaded_robots(capsys):
    for spec in batchik.BUNDLED_ROBOTS.values():
        r = robot(spec.name)
        note = cli._joints_note(r)
        expected = (spec.name, str(r.dof), r.base + (" (floating)" if r.floating else ""),
                    ", ".join(r.frames) if r.frame_dim else r.ee, spec.description + (f" [{note}]" if note else ""))
        assert cli._bundled_row(spec) == expected


def test_the_robots_table_reads_locked_and_mimic_joints(tmp_path, monkeypatch):
    """A zero-range joint is locked (not a variable), a mimic follower is driven by its root leader,
    also when the leader is off the chain, as load_robot makes them."""
    urdf = """<robot name="r">
      <link name="a"/><link name="b"/><link name="c"/><link name="d"/><link name="e"/><link name="f"/>
      <joint name="j1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
      <joint name="j2" type="prismatic"><parent link="b"/><child link="c"/><axis xyz="1 0 0"/>
        <limit lower="0.2" upper="0.2" effort="1" velocity="1"/></joint>
      <joint name="j3" type="revolute"><parent link="c"/><child link="d"/><axis xyz="0 1 0"/>
        <mimic joint="off" multiplier="2" offset="0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
      <joint name="j4" type="continuous"><parent link="d"/><child link="e"/><axis xyz="0 0 1"/></joint>
      <joint name="off" type="revolute"><parent link="a"/><child link="f"/><axis xyz="0 0 1"/>
        <limit lower="-0.4" upper="0.4" effort="1" velocity="1"/></joint>
    </robot>"""
    (tmp_path / "r.urdf").write_text(urdf)
    spec = batchik.registry.RobotSpec("r", "r.urdf", "e", description="test")
    r = batchik.load_robot(tmp_path / "r.urdf", ee="e")
    assert r.dof == 3 and dict(r.locked) == {"j2": 0.2} and set(r.mimic) == {"j3"}  # the reference
    monkeypatch.setattr(batchik.registry, "example_robot_data_dir", lambda: tmp_path)
    note = cli._joints_note(r)
    assert cli._bundled_row(spec) == ("r", "3", "a", "e", f"test [{note}]")
    assert note == "locked: j2=0.2; mimic: j3 follow off"


# ----- threads -----------------------------------------------------------------------------------
def test_threads_beyond_the_cores_are_capped_with_a_warning(monkeypatch):
    monkeypatch.setattr(th, "usable_cores", lambda: 2)
    with pytest.warns(batchik.BatchikWarning, match=r"^threads: 100000 asked for, .* 2 cores; .* 2 threads$"):
        assert th.solve_threads(100000, 10, torch.device("cpu")) == 2
    with pytest.warns(batchik.BatchikWarning):
        assert th.solve_threads(5, 10, torch.device("cuda")) == 2  # the CPU threads of a GPU solve too
    assert th.solve_threads(2, 10, torch.device("cpu")) == 2  # not capped: no warning (pytest errors on none)


def test_a_solve_asking_more_threads_than_cores_runs_on_the_cores(monkeypatch):
    monkeypatch.setattr(th, "usable_cores", lambda: 1)
    seen = []
    real = torch.set_num_threads
    monkeypatch.setattr(th.torch, "set_num_threads", lambda n: (seen.append(n), real(n)))
    r = robot("ur5", torch.float32)
    with pytest.warns(batchik.BatchikWarning, match="threads: 3 asked for"):
        res = batchik.solve(r, r.fk(r.sample(4, generator=3)), generator=0, threads=3, seeds_per_target=2)
    assert seen[0] == 1 and 3 not in seen and bool(res.success.all())


def test_the_cli_caps_threads_with_one_warning_line(monkeypatch, capsys):
    monkeypatch.setattr(th, "usable_cores", lambda: 1)  # (100000 threads was a segmentation fault in OpenMP)
    assert cli.main(["demo", "--robot", "ur5", "--n", "4", "--seeds", "2", "--threads", "3"]) == 0
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == ["batchik: warning: threads: 3 asked for, but this process may run on 1 core; the solve runs "
                     "on 1 thread"], lines


# ----- benchmarks --------------------------------------------------------------------------------
def _out_defaults(path: Path) -> list[str]:
    """The source text of the default of every ``add_argument("--out", default=...)`` in ``path``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if (isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "add_argument" and node.args
                and isinstance(node.args[0], ast.Constant) and node.args[0].value == "--out"):
            found += [ast.unparse(k.value) for k in node.keywords if k.arg == "default"]
    return found


def test_every_benchmark_writes_to_an_untracked_folder_unless_told():
    """Running a benchmark wrote over the recorded results under benchmarks/results (tracked)."""
    bench = ROOT / "benchmarks"
    scripts = sorted(bench.glob("bench_*.py"))
    assert len(scripts) >= 10
    for script in scripts:
        source = script.read_text()
        defaults = _out_defaults(script)
        assert len(defaults) == 1 and defaults[0] in ("OUT", "str(OUT)", "str(bench_ik.OUT)"), (script.name, defaults)
        assert "RESULTS" not in source and '"results"' not in source.replace('"results": ', ""), script.name
    for script in ("bench_ik.py", "bench_tasks.py"):  # where OUT is defined
        assert 'OUT = HERE / "out"' in (bench / script).read_text()
    ignored = [line.strip() for line in (ROOT / ".gitignore").read_text().splitlines()]
    assert "benchmarks/out/" in ignored
    tracked = subprocess.run(["git", "-C", str(ROOT), "ls-files", "benchmarks/out", "benchmarks/results"],
                             capture_output=True, text=True)
    if tracked.returncode == 0 and tracked.stdout:  # a git checkout: the recorded results are tracked, out/ not
        names = tracked.stdout.split()
        assert not any(n.startswith("benchmarks/out/") for n in names)
        assert any(n.startswith("benchmarks/results/") for n in names)


def test_a_reader_that_leaves_early_ends_the_command_quietly():
    """``batchik robots | head -1``: the pipe's reader is gone before the table is written; the
    command stops as a Unix filter does (status 141, 128 + SIGPIPE), without an error line."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # every write to the pipe now fails with EPIPE
    try:
        proc = subprocess.run([sys.executable, "-m", "batchik.cli", "robots"], stdout=write_end,
                              stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        os.close(write_end)
    assert proc.returncode == 141, proc.stderr
    assert proc.stderr == ""
