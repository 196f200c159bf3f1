"""Engines that run a dataset's pieces: inline, a local process pool, or Ray tasks.

An engine takes ``(key, args)`` tasks and yields ``(key, fn(*args))`` as tasks finish, in any
order, with at most ``window`` tasks in flight (so results waiting to be written stay bounded).
Every engine runs the same pure task function, so the dataset does not depend on the engine.

Leaving an engine's ``with`` block on an exception (Ctrl-C, SIGTERM turned into one by the CLI, an
error) stops its workers at once instead of waiting for their tasks: the driver is stopping, and a
resume redoes the unfinished pieces. The local pool's workers also watch their driver: when it dies
by any signal, SIGKILL included, they exit within a fraction of a second (a worker is not told
otherwise: it would wait forever on its task queue, holding its memory and the caller's
stdout/stderr). Each holds the read end of a pipe whose write end only the driver has: end-of-file
when the driver is gone, even while it is an unreaped zombie.

The local pool's workers are forked from a fork server (``multiprocessing``'s ``forkserver``, where
the platform has one; else ``spawn``) that has imported what they need once
(:mod:`batchik.datasets.worker_start`): a worker starts in milliseconds instead of ~2 s of imports.
As with ``spawn``, each worker runs the user's main script again (it must be guarded) and inherits no
torch state: the server never runs torch.
"""

from __future__ import annotations

import contextlib
import importlib.util
import multiprocessing
import os
import signal
import socket
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing.connection import Connection

from ..checks import check_choice, check_int
from ..errors import DatasetError, InputError, InputTypeError
from ..solver.finish_pool import in_a_rerun_of_the_main_script, main_lacks_the_guard, worker_context

__all__ = ["ClusterError", "Engine", "InlineEngine", "LocalPoolEngine", "RayEngine", "check_engine", "make_engine",
           "ENGINES"]

ENGINES = ("local", "ray")
_NO_RAY = "engine: 'ray' needs the ray package: pip install 'batchik[ray]'"
_GUARD = (
    "workers: the local engine's worker processes died at start: a script that calls generate_dataset with "
    "workers > 1 must do it under `if __name__ == \"__main__\":` (each worker runs the script again as it starts), "
    "or pass workers=1"
)


class Engine:
    """Base class: ``run`` yields ``(key, result)`` pairs; ``close`` releases workers."""

    workers: int = 1

    def run(self, fn: Callable, tasks: Iterable[tuple[object, tuple]]) -> Iterator[tuple[object, object]]:
        raise NotImplementedError

    def close(self, abort: bool = False) -> None:
        """Release the workers; ``abort``: stop them now, dropping the tasks in flight."""

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(abort=exc_type is not None)

    @property
    def window(self) -> int:
        """Tasks kept in flight: two per worker, so no worker waits for the driver."""
        return 2 * self.workers


class InlineEngine(Engine):
    """Runs the tasks one after the other in this process (``--workers 1``)."""

    def run(self, fn, tasks):
        for key, args in tasks:
            yield key, fn(*args)


def _exit_with_driver(alive: Connection) -> None:
    """Pool worker initializer: exit as soon as the driver is gone, whatever signal ended it; and
    leave Ctrl-C to the driver, which stops the pool itself (no traceback from every worker).

    ``alive`` is the read end of a pipe whose write end only the driver holds: the kernel closes
    it when the driver dies, reaped or not, so the read sees end-of-file. (The driver's pid tells
    less: a killed driver its parent has not reaped is a zombie that ``os.kill(pid, 0)`` still
    finds, and the fork server, the worker's parent, lives on as long as any worker holds its
    own "alive" pipe.)"""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        with contextlib.suppress(OSError):
            alive.poll(None)  # returns at end-of-file: the driver never writes
        os._exit(1)

    if alive.poll(0):
        os._exit(1)  # the driver died before this worker started
    threading.Thread(target=watch, name="batchik-driver-watch", daemon=True).start()


class LocalPoolEngine(Engine):
    """A pool of ``workers`` processes on this machine (forked from a fork server that imported
    batchik once, see the module's docstring; no torch state inherited), each ending itself when
    this process dies."""

    def __init__(self, workers: int):
        self.workers = workers
        context = worker_context()
        # The write end stays in this process alone (never sent to a worker, not inheritable):
        # each worker gets the read end and exits when it sees end-of-file.
        self._alive_r, self._alive_w = multiprocessing.Pipe(duplex=False)
        self._pool = ProcessPoolExecutor(workers, mp_context=context,
                                         initializer=_exit_with_driver, initargs=(self._alive_r,))
        self._started = False

    def run(self, fn, tasks):
        tasks = iter(tasks)
        pending: dict = {}
        while True:
            for key, args in tasks:
                pending[self._pool.submit(fn, *args)] = key
                if len(pending) >= self.window:
                    break
            if not pending:
                return
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                try:
                    result = fut.result()
                except BrokenProcessPool as exc:  # the workers died before any result came back
                    if not self._started and main_lacks_the_guard():
                        raise DatasetError(_GUARD) from exc
                    raise
                self._started = True
                yield pending.pop(fut), result

    def close(self, abort: bool = False) -> None:
        if abort and hasattr(self._pool, "terminate_workers"):  # Python >= 3.14
            self._pool.terminate_workers()
        elif abort:
            # Before Python 3.14 the pool has no public way to stop running tasks; its process
            # table is the one handle on them.
            procs = getattr(self._pool, "_processes", None) or {}
            for p in list(procs.values()):
                if p.is_alive():
                    p.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)
        # After the shutdown, not before: a worker seeing end-of-file mid-task would exit with it.
        self._alive_w.close()
        self._alive_r.close()


RAY_CONNECT_TIMEOUT_S = 5.0
"""How long the Ray engine waits for a cluster's address to accept a connection [s] (Ray itself
retries a dead address for minutes, printing a warning every few seconds)."""


class ClusterError(RuntimeError):
    """The Ray cluster at the given address cannot be reached (nothing answers, or Ray refuses
    to connect): the run failed, not its input (the CLI exits with status 1)."""


def _ray_endpoint(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of a concrete Ray address (``"host:port"``, ``"ray://host:port"``,
    ``"[::1]:port"``); None for ``"auto"``, ``"local"`` or a form left to Ray to judge."""
    rest = address.strip().removeprefix("ray://")
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def _check_answers(address: str) -> None:
    """Raise :class:`ClusterError` unless something accepts a TCP connection at ``address``
    within :data:`RAY_CONNECT_TIMEOUT_S`."""
    endpoint = _ray_endpoint(address)
    if endpoint is None:
        return
    try:
        socket.create_connection(endpoint, timeout=RAY_CONNECT_TIMEOUT_S).close()
    except TimeoutError as exc:
        raise ClusterError(f"address: no Ray cluster answers at {address!r} (no reply within "
                           f"{RAY_CONNECT_TIMEOUT_S:g} s)") from exc
    except OSError as exc:  # refused, unknown host, unreachable network
        raise ClusterError(f"address: no Ray cluster answers at {address!r} ({exc.strerror or exc})") from exc


class RayEngine(Engine):
    """Ray tasks of one CPU each, on the cluster at ``address`` or on a local Ray started here.

    A local Ray gets ``workers`` CPUs (default: this machine's CPU count). When Ray is already
    initialised in this process, that session is used and left running. An ``address`` where
    nothing answers within :data:`RAY_CONNECT_TIMEOUT_S` raises :class:`ClusterError` at once,
    as does a failed connection (its error in one line).
    """

    def __init__(self, workers: int | None, address: str | None):
        try:
            import ray
        except ImportError as exc:
            raise InputError(_NO_RAY) from exc
        self._ray = ray
        self._owns_session = not ray.is_initialized()
        if self._owns_session:
            if address is None:
                ray.init(num_cpus=workers or os.cpu_count() or 1, include_dashboard=False)
            else:
                _check_answers(address)
                try:
                    ray.init(address=address)
                except Exception as exc:  # noqa: BLE001  (Ray's ConnectionError, RuntimeError, TimeoutError...)
                    with contextlib.suppress(Exception):
                        ray.shutdown()
                    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                    raise ClusterError(f"address: cannot connect to the Ray cluster at {address!r}: {first}") from exc
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._remote: dict = {}

    def run(self, fn, tasks):
        ray = self._ray
        remote = self._remote.setdefault(fn, ray.remote(num_cpus=1)(fn))
        tasks = iter(tasks)
        pending: dict = {}
        while True:
            for key, args in tasks:
                pending[remote.remote(*args)] = key
                if len(pending) >= self.window:
                    break
            if not pending:
                return
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                yield pending.pop(ref), ray.get(ref)

    def close(self, abort: bool = False) -> None:
        if self._owns_session:
            self._ray.shutdown()


def check_engine(engine: str, workers: int | None = None, address: str | None = None) -> None:
    """Raise :class:`~batchik.errors.InputError` (or ``InputTypeError``) unless :func:`make_engine` can start an engine of
    these arguments (without starting it: no processes, no Ray); :class:`ClusterError` when nothing
    answers at a Ray ``address``."""
    check_choice("engine", engine, ENGINES)
    if engine == "local" and workers != 1 and in_a_rerun_of_the_main_script():
        raise DatasetError(_GUARD)  # before anything is written: this worker would only race its parent
    if workers is not None:
        check_int("workers", workers, low=1)
    if address is not None and engine != "ray":
        raise InputError(f"address: only the ray engine connects to a cluster, got engine {engine!r}")
    if address is not None and not isinstance(address, str):
        raise InputTypeError(f"address: expected a Ray address string, got {type(address).__name__}")
    if engine == "ray" and importlib.util.find_spec("ray") is None:
        raise InputError(_NO_RAY)
    if engine == "ray" and address is not None:
        _check_answers(address)  # a TCP connect, before anything is loaded or written


def make_engine(engine: str, workers: int | None = None, address: str | None = None) -> Engine:
    """An engine by name: ``"local"`` (``workers`` processes; 1 runs inline; default: the CPU
    count) or ``"ray"`` (``address`` of a cluster, or a local Ray with ``workers`` CPUs)."""
    check_engine(engine, workers, address)
    if engine == "ray":
        return RayEngine(workers, address)
    workers = workers or os.cpu_count() or 1
    return InlineEngine() if workers == 1 else LocalPoolEngine(workers)
