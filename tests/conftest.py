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
