"""Shared fixtures: robots are loaded once per test session (URDF parsing is the slow part)."""

from __future__ import annotations

import functools
import os
import tempfile
from pathlib import Path

import pytest
import torch

# Sphere fits (batchik.collision) are cached on disk: the tests keep theirs in a folder of their own
# (shared with the processes they start), not in the user's ~/.cache. Set BATCHIK_CACHE_DIR to reuse one.
os.environ.setdefault("BATCHIK_CACHE_DIR", tempfile.mkdtemp(prefix="batchik-test-cache-"))

import batchik  # noqa: E402

ALL_ROBOTS = list(batchik.BUNDLED_ROBOTS)
SINGLE_FRAME_ROBOTS = [n for n, spec in batchik.BUNDLED_ROBOTS.items() if isinstance(spec.ee, str)]
"""The bundled robots of one end frame (the whole-body ones, several frames, have their own tests)."""


@functools.lru_cache(maxsize=None)
def robot(name: str, dtype: torch.dtype = torch.float64) -> batchik.Robot:
    """A bundled robot, cached (Robot is immutable)."""
    return batchik.load_robot(name, dtype=dtype)


@functools.lru_cache(maxsize=None)
def oracle(name: str) -> batchik.Oracle:
    return batchik.Oracle(robot(name))


@pytest.fixture(params=SINGLE_FRAME_ROBOTS)
def robot_name(request) -> str:
    return request.param


@pytest.fixture(params=ALL_ROBOTS)
def any_robot_name(request) -> str:
    """Every bundled robot, whole-body ones included."""
    return request.param


_WARMUP: list = []  # the numba warm-up processes of this session
_WARMUP_DONE = "BATCHIK_TEST_NUMBA_WARMUP_DONE"  # (the files they write when they end, for the xdist workers)
_WARMUP_WAIT_S = 300.0  # the longest a worker waits for them (a quiet core compiles each group in ~90 s)


def pytest_sessionstart(session):
    """Compile batchik's numba kernels (``batchik.precompile``) in processes of their own: ``make
    test`` compiles them before the session (``batchik precompile``), and on that warm cache these
    processes only load them (a few seconds); after an edit of a kernel's module the cache is cold
    and the session would otherwise compile them itself, one after another. Under pytest-xdist
    (``make test``: two workers) the controller starts one process per group of stages, and the
    workers wait for them before their first test (:func:`pytest_runtestloop`; they collect
    meanwhile): a worker that reached a kernel a process was still compiling compiled it too, three
    compilers on two cores. A serial session starts one process with every stage and goes on beside
    it (a kernel it reaches first it compiles as usual; numba writes its cache atomically)."""
    import subprocess

    from batchik.precompile import GROUPS, group_command

    if os.environ.get("BATCHIK_TEST_NUMBA_WARMUP", "1") == "0":  # (to time the session without it)
        return
    if hasattr(session.config, "workerinput"):  # a pytest-xdist worker: its controller started the processes
        return
    if not getattr(session.config.option, "numprocesses", None):
        commands = [group_command(keep_going=True)]  # every stage, in one process
    else:
        marks = Path(tempfile.mkdtemp(prefix="batchik-numba-warmup-"))
        dones = [str(marks / f"group{g}") for g in range(len(GROUPS))]
        os.environ[_WARMUP_DONE] = os.pathsep.join(dones)  # (the workers inherit it)
        commands = [group_command(g, keep_going=True, done=d) for g, d in enumerate(dones)]
    for command in commands:
        _WARMUP.append(subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL))


_SLOW_FILES = ("test_readme.py", "test_composition.py", "test_dataset_kill.py", "test_dataset.py", "test_notebooks.py",
               "test_collision.py", "test_cli.py", "test_collision_cli.py", "test_viz.py", "test_field_inputs.py",
               "test_field_datasets.py", "test_dataset_wholebody.py", "test_dataset_ray.py", "test_report.py",
               "test_cli_inspect.py", "test_retarget_dataset.py", "test_autograd_solver.py", "test_collision_dataset.py",
               "test_retarget.py", "test_tasks.py")
"""The test files of the most seconds, slowest first (junit times per file, a fresh clone, 2 quiet cores):
``make test`` hands files to its two workers in this order (``--no-loadscope-reorder``), so that
the long ones start early and the short ones fill in, rather than one worker ending alone on a
long file (pytest-xdist's own order is by the number of tests)."""


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # (stable: each file keeps its order)


@pytest.hookimpl(tryfirst=True)
def pytest_runtestloop(session):
    """A pytest-xdist worker: wait (collected, before the first test) for the warm-up processes."""
    import time

    marks = os.environ.get(_WARMUP_DONE)
    if not marks or not hasattr(session.config, "workerinput"):
        return
    deadline = time.monotonic() + _WARMUP_WAIT_S
    while not all(Path(m).exists() for m in marks.split(os.pathsep)) and time.monotonic() < deadline:
        time.sleep(0.2)


def pytest_sessionfinish(session):
    for proc in _WARMUP:
        if proc.poll() is None:
            proc.kill()  # (numba writes a cache file under a temporary name, then renames it)
        proc.wait()


@pytest.fixture(autouse=True)
def _two_threads():
    torch.set_num_threads(2)
    yield


@pytest.fixture
def one_thread():
    """One torch thread for tests that iterate many small tensors (autograd solver, costs, implicit
    gradients): OpenMP's per-op overhead on a shared 2-core machine costs them up to 10x."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# Several ``batchik`` commands in one fresh interpreter, each with file descriptors 1 and 2 captured
# on their own and its own working directory: every case still sees a real process's stderr (what a
# C library or the logging module's last-resort handler prints, which pytest's capture would hide),
# while the ~1.5 s of imports (torch, pinocchio, ...) is paid once instead of once per command.
_CLI_CASES = r"""
import json, os, sys, tempfile, traceback
from batchik import cli
results = []
for cwd, argv in json.load(sys.stdin):
    os.chdir(cwd)
    with tempfile.TemporaryFile(mode="w+") as out, tempfile.TemporaryFile(mode="w+") as err:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = os.dup(1), os.dup(2)
        os.dup2(out.fileno(), 1)
        os.dup2(err.fileno(), 2)
        try:
            try:
                rc = cli.main(argv)
            except SystemExit as exc:  # argparse's errors and --help: the status the process would exit with
                if exc.code is None or isinstance(exc.code, int):
                    rc = exc.code or 0
                else:  # a message: printed, and status 1, as the interpreter does
                    print(exc.code, file=sys.stderr)
                    rc = 1
            except BaseException:
                traceback.print_exc()
                rc = None
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
        out.seek(0)
        err.seek(0)
        results.append([rc, out.read(), err.read()])
print(json.dumps(results))
"""


def run_cli_cases(cases) -> list:
    """``[(argv, cwd), ...]`` -> one ``subprocess.CompletedProcess`` per case (``returncode`` is the
    command's exit status, ``None`` where it raised), all run in one new ``python`` process."""
    import json
    import subprocess
    import sys

    cases = [(str(cwd), [str(a) for a in argv]) for argv, cwd in cases]
    out = subprocess.run([sys.executable, "-c", _CLI_CASES], input=json.dumps(cases), capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    results = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(results) == len(cases)
    return [subprocess.CompletedProcess(["batchik", *argv], rc, stdout, stderr)
            for (_, argv), (rc, stdout, stderr) in zip(cases, results)]
