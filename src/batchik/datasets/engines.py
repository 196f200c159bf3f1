"""Engines that run a dataset's pieces: inline, a local process pool, or Ray tasks.

An engine takes ``(key, args)`` tasks and yields ``(key, fn(*args))`` as tasks finish, in any
order, with at most ``window`` tasks in flight (so results waiting to be written stay bounded).
Every engine runs the same pure task function, so the dataset does not depend on the engine.

Leaving an engine's ``with`` block on an exception (Ctrl-C, SIGTERM turned into one by the CLI, an
error) stops its workers at once instead of waiting for their tasks: the driver is stopping, and a
resume redoes the unfinished pieces. The local pool's workers also watch their driver: when it dies
by any signal, SIGKILL included, they exit within a fraction of a second (a worker is not told
otherwise: it would wait forever on its task queue, holding its memory and the caller's
stdout/stderr).

The local pool's workers are forked from a fork server (``multiprocessing``'s ``forkserver``, where
the platform has one; else ``spawn``) that has imported what they need once
(:mod:`batchik.datasets.worker_start`): a worker starts in milliseconds instead of ~2 s of imports.
As with ``spawn``, each worker runs the user's main script again (it must be guarded) and inherits no
torch state: the server never runs torch.
"""

from __future__ import annotations

import importlib.util
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from ..checks import check_choice, check_int
from ..errors import DatasetError, InputError, InputTypeError

__all__ = ["Engine", "InlineEngine", "LocalPoolEngine", "RayEngine", "check_engine", "make_engine", "ENGINES"]

ENGINES = ("local", "ray")
_NO_RAY = "engine: 'ray' needs the ray package: pip install 'batchik[ray]'"
_GUARD = (
    "workers: the local engine's worker processes died at start: a script that calls generate_dataset with "
    "workers > 1 must do it under `if __name__ == \"__main__\":` (each worker runs the script again as it starts, "
    "script again in each of them), or pass workers=1"
)


def _in_a_rerun_of_the_main_script() -> bool:
    """True in a pool worker that is running the user's main script again (multiprocessing runs
    it as ``__mp_main__`` while the worker starts): a pool started there can never work."""
    starting = getattr(multiprocessing.current_process(), "_inheriting", False)  # multiprocessing's own test
    return bool(starting) and "__mp_main__" in sys.modules  # runpy's module of the script, while it runs


def _main_lacks_the_guard() -> bool:
    """True when ``__main__`` is a script file (not a REPL, ``python -c``, or a module run with
    ``-m``) whose text has no ``__main__`` guard: pool workers running it again die at start."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if path is None or getattr(main, "__spec__", None) is not None:
        return False
    try:
        with open(path, encoding="utf-8") as f:
            return "__main__" not in f.read()
    except (OSError, UnicodeDecodeError):
        return False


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


PARENT_POLL_S = 0.2
"""How often a pool worker checks that its driver is alive [s]."""

_START_METHOD = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
_PRELOAD = ["batchik.datasets.worker_start"]  # what the fork server imports once for every worker


def _exit_with_parent(driver: int) -> None:
    """Pool worker initializer: exit as soon as the driver process ``driver`` is gone, whatever
    signal ended it (the worker's own parent, the driver or the fork server, which exits with the
    driver, is then gone too: the worker is re-parented and ``os.getppid()`` changes); and leave
    Ctrl-C to the driver, which stops the pool itself (no traceback from every worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def alive() -> bool:
        if os.getppid() != parent:
            return False
        try:
            os.kill(driver, 0)  # (signal 0: only whether it exists)
        except ProcessLookupError:
            return False
        except PermissionError:  # it exists, as someone else's: not ours to judge
            pass
        return True

    def watch() -> None:
        while alive():
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    if not alive():
        os._exit(1)
    threading.Thread(target=watch, name="batchik-parent-watch", daemon=True).start()


class LocalPoolEngine(Engine):
    """A pool of ``workers`` processes on this machine (forked from a fork server that imported
    batchik once, see the module's docstring; no torch state inherited), each ending itself when
    this process dies."""

    def __init__(self, workers: int):
        self.workers = workers
        context = multiprocessing.get_context(_START_METHOD)
        if _START_METHOD == "forkserver":
            context.set_forkserver_preload(_PRELOAD)  # (read when the server starts: the first pool)
        self._pool = ProcessPoolExecutor(workers, mp_context=context,
                                         initializer=_exit_with_parent, initargs=(os.getpid(),))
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
                    if not self._started and _main_lacks_the_guard():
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


class RayEngine(Engine):
    """Ray tasks of one CPU each, on the cluster at ``address`` or on a local Ray started here.

    A local Ray gets ``workers`` CPUs (default: this machine's CPU count). When Ray is already
    initialised in this process, that session is used and left running.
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
                ray.init(address=address)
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
    these arguments (without starting it: no processes, no Ray)."""
    check_choice("engine", engine, ENGINES)
    if engine == "local" and workers != 1 and _in_a_rerun_of_the_main_script():
        raise DatasetError(_GUARD)  # before anything is written: this worker would only race its parent
    if workers is not None:
        check_int("workers", workers, low=1)
    if address is not None and engine != "ray":
        raise InputError(f"address: only the ray engine connects to a cluster, got engine {engine!r}")
    if address is not None and not isinstance(address, str):
        raise InputTypeError(f"address: expected a Ray address string, got {type(address).__name__}")
    if engine == "ray" and importlib.util.find_spec("ray") is None:
        raise InputError(_NO_RAY)


def make_engine(engine: str, workers: int | None = None, address: str | None = None) -> Engine:
    """An engine by name: ``"local"`` (``workers`` processes; 1 runs inline; default: the CPU
    count) or ``"ray"`` (``address`` of a cluster, or a local Ray with ``workers`` CPUs)."""
    check_engine(engine, workers, address)
    if engine == "ray":
        return RayEngine(workers, address)
    workers = workers or os.cpu_count() or 1
    return InlineEngine() if workers == 1 else LocalPoolEngine(workers)
