"""Torch intra-op threads of a solve: the ``threads`` setting, its automatic choice, and the context
that applies it for the duration of a solve and restores the process's setting after.

The automatic choice (``threads=None``):

* one thread below :data:`SMALL_PROBLEMS` problems (targets x seeds): each LM iteration is a few
  hundred small torch operations, and there a second core gives back no more than OpenMP's
  fork/join per operation costs;
* above it, the cores that are free: the usable cores (``os.sched_getaffinity`` and a cgroup CPU
  quota) minus the other load (:func:`other_load`), rounded, at least 1, and never more than the
  process's own torch setting (``torch.get_num_threads()``: ``torch.set_num_threads(1)`` is
  respected).

Threads waiting on a core held by another process make every parallel operation wait for the
slowest of them: beside two CPU-bound processes on two cores, two threads ran 1,000 and 10,000
Panda and UR5 targets 1.4-6x slower than one thread, varying from run to run
(benchmarks/bench_busy.py). Fewer threads
than free cores costs at most the parallel speedup (1.3-1.4x at 10,000 targets on 2 cores).

The load average lags: a load that ended within the last minute or two still counts, and the
choice stays at fewer threads until it has decayed.
A load that began seconds ago, not yet in the average, is seen in the run queue: read at most once
a second (the reading stands for the solves of the next second, so no solve waits on a sample), the
smallest of the last two seconds' readings counting (a passing blip does not).

A ``threads`` asked for is capped at the usable cores, with a warning (a thread per core is the
most that helps, and a huge number crashed the process in OpenMP).

``torch.set_num_threads`` is process-wide: solves running at the same time in several Python
threads of one process share (and overwrite) it.
"""

from __future__ import annotations

import math
import os
import time
import warnings

import torch

from ..errors import BatchikWarning

__all__ = ["SMALL_PROBLEMS", "usable_cores", "other_load", "free_cores", "capped_at_cores", "auto_threads",
           "solve_threads", "torch_threads"]

SMALL_PROBLEMS = 6000
"""Problems (targets x seeds) below which the automatic choice is one thread. Measured on a quiet
2-core CPU (benchmarks/bench_busy.py, default settings, 6 seeds, fastest of 3, 1 vs 2 threads):
at 600-3,000 problems (100-500 targets) 2 threads gave 0.99-1.09x, no gain beyond the noise; at
6,000 (1,000 targets) 1.16x on the Panda and 1.09x on the UR5, at 12,000 1.16x and 1.10x, at 60,000
1.4x and 1.3x. Below it a second thread is not worth the risk: beside any other CPU-bound work two
threads run many times slower than one."""

_LOAD_TAU = 60.0
"""[s] Time constant of the kernel's 1-minute load average (and of this process's share of it)."""

_RUN_QUEUE_TTL = 1.0
"""[s] How long a reading of the run queue stands for the next solves: reading it (a /proc file per
thread of this process) costs a solve ~0.1-1 ms on a busy host, and a load that began within the
last second changes the choice one second later at most."""

_RUN_QUEUE_WINDOW = 2.0
"""[s] The readings of the run queue kept: their smallest is the load, so that a passing blip (a
process runnable for a few ms) is not taken for load for longer than one reading's TTL."""


def usable_cores() -> int:
    """Cores this process may run on: its CPU affinity, capped by a cgroup v2 CPU quota if any."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cores = os.cpu_count() or 1
    try:
        quota, period = open("/sys/fs/cgroup/cpu.max").read().split()[:2]
        if quota != "max":
            cores = min(cores, max(1, math.ceil(int(quota) / int(period))))
    except (OSError, ValueError):
        pass
    return max(1, cores)


class _OwnShare:
    """This process's share of the 1-minute load average [cores]: an exponential average, with the
    kernel's time constant, of its CPU time per wall second (all threads), sampled at each call."""

    def __init__(self) -> None:
        self.wall, self.cpu, self.average = _process_start(), 0.0, 0.0

    def update(self) -> float:
        now, cpu = time.time(), time.process_time()
        dt = now - self.wall
        if dt > 0:
            rate = max(0.0, cpu - self.cpu) / dt
            keep = math.exp(-dt / _LOAD_TAU)
            self.average = keep * self.average + (1 - keep) * rate
            self.wall, self.cpu = now, cpu
        return self.average


def _process_start() -> float:
    """Wall time [s since the epoch] this process started (Linux: /proc), else now."""
    try:
        ticks = int(open("/proc/self/stat").read().rsplit(")", 1)[1].split()[19])  # field 22: starttime
        uptime = float(open("/proc/uptime").read().split()[0])
        return time.time() - uptime + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return time.time()


_OWN = _OwnShare()


def _read_run_queue() -> float | None:
    """Runnable threads of other processes right now: the run queue (``/proc/loadavg``'s 4th field)
    less this process's running threads; None where /proc is missing."""
    try:
        running = int(open("/proc/loadavg").read().split()[3].split("/")[0])
        mine = 0
        for tid in os.listdir("/proc/self/task"):
            try:
                mine += open(f"/proc/self/task/{tid}/stat").read().rsplit(")", 1)[1].split()[0] == "R"
            except OSError:  # the thread ended meanwhile
                pass
    except (OSError, ValueError, IndexError):
        return None
    return float(max(0, running - max(mine, 1)))  # this thread runs while it reads


_READINGS: list[tuple[float, float]] = []  # (time.monotonic(), reading), oldest first


def _others_running_now() -> float:
    """Runnable threads of other processes (:func:`_read_run_queue`): the smallest of the readings
    of the last :data:`_RUN_QUEUE_WINDOW` seconds, read again only once the latest is older than
    :data:`_RUN_QUEUE_TTL` (a solve never waits for a sample: the readings spread over the solves,
    where a few samples a sleep apart used to cost every solve ~1.5-5 ms on a busy host). 0 where
    /proc is missing."""
    now = time.monotonic()
    if not _READINGS or now - _READINGS[-1][0] >= _RUN_QUEUE_TTL:
        reading = _read_run_queue()
        if reading is None:
            return 0.0
        _READINGS.append((now, reading))
        while now - _READINGS[0][0] > _RUN_QUEUE_WINDOW:
            del _READINGS[0]
    return min(r for _, r in _READINGS)


def other_load() -> float:
    """CPU-bound work of other processes [cores]: the larger of the 1-minute load average less this
    process's own share of it, and the other processes' threads in the run queue now (a load that
    began seconds ago is not yet in the average)."""
    own = _OWN.update()
    try:
        averaged = os.getloadavg()[0] - own
    except (AttributeError, OSError):  # not available on this platform
        averaged = 0.0
    return max(0.0, averaged, _others_running_now())


def free_cores() -> int:
    """The cores free for this process's work: :func:`usable_cores` less :func:`other_load`,
    rounded, at least 1 (the automatic choice of torch threads and of finish workers)."""
    return max(1, int(usable_cores() - other_load() + 0.5))


def capped_at_cores(name: str, n: int, stacklevel: int = 3, what: str = "the solve runs on {n} thread{s}") -> int:
    """``n`` asked for as setting ``name``, at most :func:`usable_cores` (a
    :class:`~batchik.errors.BatchikWarning` says so when it caps, ``what`` formatted with the cores)."""
    cores = usable_cores()
    if n > cores:  # OpenMP crashed the process at threads=100000; beyond the cores none helps
        s = "s" if cores != 1 else ""
        warnings.warn(f"{name}: {n} asked for, but this process may run on {cores} core{s}; "
                      + what.format(n=cores, s=s), BatchikWarning, stacklevel=stacklevel + 1)
        return cores
    return n


def auto_threads(problems: int) -> int:
    """The automatic ``threads``: 1 below :data:`SMALL_PROBLEMS` problems (targets x seeds), else
    the free cores (:func:`free_cores`), at most ``torch.get_num_threads()``."""
    cap = torch.get_num_threads()
    if problems < SMALL_PROBLEMS or cap <= 1:
        return 1
    return min(cap, free_cores())


def solve_threads(threads: int | None, problems: int, device: torch.device) -> int | None:
    """The torch threads a solve of ``problems`` problems runs on: ``threads`` when given, at most
    :func:`usable_cores` (a :class:`~batchik.errors.BatchikWarning` says so when it caps); else the
    automatic choice on the CPU, and None (leave torch's setting alone) on another device, where
    the threads run only the CPU-side bookkeeping."""
    if threads is not None:
        return capped_at_cores("threads", threads, stacklevel=3)
    if torch.device(device).type != "cpu":
        return None
    return auto_threads(problems)


class torch_threads:  # noqa: N801  (a context manager, named as the function it replaced)
    """``torch.set_num_threads(n)`` inside the ``with`` block, the previous setting restored after
    (also when the block raises); None leaves the setting alone. (A class, not a
    ``contextlib.contextmanager``: its generator costs a one-target solve ~1.5 us.)"""

    __slots__ = ("n", "before")

    def __init__(self, n: int | None) -> None:
        self.n, self.before = n, None

    def __enter__(self) -> None:
        before = torch.get_num_threads()
        if self.n is not None and self.n != before:
            self.before = before
            torch.set_num_threads(self.n)

    def __exit__(self, *exc) -> None:
        if self.before is not None:
            torch.set_num_threads(self.before)
