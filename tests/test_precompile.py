"""``batchik precompile``: numba's kernels compiled ahead, by stages in groups of processes.

The stages themselves run in every test session (``conftest.py`` starts their processes); these
tests pin down the machinery around them: a failing stage is reported (or skipped over, for the
session), the done-file the session's workers wait for is written however the group ends, and bad
input is one line with exit status 2.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from batchik import cli, precompile


def test_every_stage_is_in_exactly_one_group():
    stages = [st for group in precompile.GROUPS for st in group]
    assert len(stages) == len(set(stages)) >= 6
    assert all(callable(st) for st in stages)


def test_a_failing_stage_raises_unless_told_to_keep_going(capsys):
    ran = []

    def _good():
        ran.append("good")

    def _bad():
        raise RuntimeError("an API that changed")

    with pytest.raises(RuntimeError, match="an API that changed"):
        precompile.run_group((_bad, _good))
    assert ran == []
    assert precompile.run_group((_bad, _good), keep_going=True, timed=True) == ["bad"]
    assert ran == ["good"]
    printed = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in printed] == ["bad", "good"] and all(line.endswith(" s") for line in printed)


def test_the_done_file_is_written_however_the_group_ends(tmp_path, monkeypatch):
    def _bad():
        raise RuntimeError("stage failed")

    monkeypatch.setattr(precompile, "GROUPS", ((lambda: None,), (_bad,)))
    done = tmp_path / "group0"
    precompile.main(["0", "--done", str(done)])
    assert done.read_text() == "done\n"
    done = tmp_path / "group1"
    with pytest.raises(RuntimeError, match="stage failed"):
        precompile.main(["1", "--done", str(done)])
    assert done.read_text() == "done\n"
    precompile.main(["1", "--keep-going", "--done", str(done)])  # the test session's way: no raise


def test_group_command_runs_this_interpreter_on_the_module():
    command = precompile.group_command(1, timed=True, keep_going=True, done="/x/d")
    assert command == [sys.executable, "-m", "batchik.precompile", "1", "--time", "--keep-going", "--done", "/x/d"]
    assert precompile.group_command() == [sys.executable, "-m", "batchik.precompile"]


def test_a_failing_group_process_is_named(monkeypatch):
    def fake_command(group=None, **_):
        return [sys.executable, "-c", f"import sys; sys.exit({1 if group == 1 else 0})"]

    monkeypatch.setattr(precompile, "group_command", fake_command)
    with pytest.raises(RuntimeError, match=r"group\(s\) \[1\] failed"):
        precompile.precompile(jobs=2)
    precompile.precompile(jobs=1)  # one process, every stage: the fake one exits 0


@pytest.mark.parametrize("jobs", ["0", "-3"])
def test_bad_jobs_is_one_line_and_exit_2(jobs, capsys):
    assert cli.main(["precompile", "--jobs", jobs]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("batchik: error: --jobs: ") and jobs in err[0]


def test_the_command_is_listed_in_the_help():
    out = subprocess.run([sys.executable, "-m", "batchik.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert "precompile" in out.stdout


def test_a_kernel_input_is_a_read_only_c_contiguous_view_and_the_callers_array_keeps_its_flags():
    import numpy as np

    from batchik.host import kernel_input

    mine = np.arange(12.0).reshape(3, 4)[:, ::2]  # (strided, writable)
    out = kernel_input(mine)
    assert out.flags.c_contiguous and not out.flags.writeable and out.dtype == np.float64
    np.testing.assert_array_equal(out, mine)
    assert mine.flags.writeable
    contiguous = np.ones((2, 3))
    view = kernel_input(contiguous)
    assert np.shares_memory(view, contiguous) and contiguous.flags.writeable and not view.flags.writeable
    assert kernel_input(np.broadcast_to(np.zeros(3), (2, 3))).flags.c_contiguous


def test_one_target_and_a_batch_run_one_signature_of_the_tree_and_closed_form_kernels():
    # an array's numba type includes whether it is writable: a one-target tree solve passed the limits
    # as a read-only broadcast, a batch as a fresh copy, and the tree LM compiled twice (~45 s)
    import numpy as np

    import batchik
    from batchik.kinematics import base_pose7
    from batchik.solver import analytic, compiled

    talos = batchik.load_robot("talos")
    x = talos.solver_robot.sample(3, generator=0)
    T = talos.fk(x[:, 6:], base_pose7(x[:, :6]))
    batchik.solve(talos, T[:1], engine="compiled")
    batchik.solve(talos, T, engine="compiled")
    assert len(compiled._tree_solve_kernel.signatures) == 1
    panda = batchik.load_robot("panda")
    T = panda.fk(panda.sample(2, generator=0)).double().numpy()
    geometry = analytic.panda_geometry(panda)
    frozen = np.zeros((2, 1))
    frozen.flags.writeable = False
    analytic.panda_ik(geometry, T, np.zeros((2, 1)))
    analytic.panda_ik(geometry, T, frozen)
    assert len(analytic._panda_rows.signatures) == 1
