"""Shared fixtures: robots are loaded once per test session (URDF parsing is the slow part)."""

from __future__ import annotations

import functools
import os
import tempfile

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


_WARMUP: list = []  # the numba warm-up process of this session


def pytest_sessionstart(session):
    """Compile batchik's slowest numba kernels (tests/numba_warmup.py) in a process of their own on
    the second core while the session runs: on a fresh checkout numba's on-disk cache is empty and
    the session would otherwise compile them itself, one after another, on its own core. A kernel
    the session reaches first it compiles as usual (numba writes its cache atomically); on a warm
    cache the script only loads what is there."""
    import subprocess
    import sys
    from pathlib import Path

    if os.environ.get("BATCHIK_TEST_NUMBA_WARMUP", "1") == "0":  # (to time the session without it)
        return
    if hasattr(session.config, "workerinput"):  # a pytest-xdist worker: its controller started the one process
        return
    _WARMUP.append(subprocess.Popen([sys.executable, str(Path(__file__).with_name("numba_warmup.py"))],
                                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))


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
