"""Worker processes for the float64 finish: the Pinocchio polish, judge and collision verdict of a
large batch split into contiguous slices of rows, one per process, the caller doing the first.

Pinocchio's Python bindings hold the GIL, so threads would not run its per-target loops side by
side; processes do. A :class:`FinishPool` belongs to one robot's oracle (``Oracle.finish_pool``):
its workers hold a copy of the robot (sent once, pickled as plain data: the worker builds its own
Pinocchio model from the URDF text) and stay alive between solves; the pool is closed when the
oracle is collected or the interpreter exits. Objects a slice refers to that stay the same from
call to call (a collision task's model and world) are sent to each worker once, by key, so that the
worker's oracle keeps its per-world caches (geometry models, broad-phase managers) as the caller's
does.

The workers are forked from ``multiprocessing``'s fork server (``forkserver``; ``spawn`` where the
platform lacks it), which preloads :mod:`batchik.datasets.worker_start` as the dataset pool's does
(one server per process, whichever pool starts it): the server never runs torch or a thread, so the
forks are safe, and a worker starts in milliseconds once the server runs. As with ``spawn``, each
worker imports the caller's main script again (as ``__mp_main__``): an unguarded script (no ``if
__name__ == "__main__":``) cannot start one; the automatic choice then finishes in the caller.

The work per row does not depend on which process does it, so the answer is the same bit for bit
as the one-process finish. A worker that dies is started again and its slice sent again, once; a
second death raises :class:`FinishWorkerError`. Workers exit when the caller's end of their pipe
closes (the caller exited or died, whatever the signal).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import traceback
import types
import warnings
import weakref
from collections.abc import Callable, Sequence

import torch

from ..errors import BatchikError, BatchikWarning
from .threads import capped_at_cores, free_cores, torch_threads

__all__ = ["FINISH_MIN_ROWS", "FinishPool", "FinishWorkerError", "finish_workers", "slice_bounds",
           "in_a_rerun_of_the_main_script", "main_lacks_the_guard", "worker_context"]

FINISH_MIN_ROWS = 10000
"""Rows below which the automatic ``finish_workers`` finishes in the calling process. Measured on a
shared 2-core host: a slice's round trip to a worker costs ~1.5 ms plus ~0.15 us a row (pickling,
the pipe), against ~2-5 us a row for a single frame's judge alone (xArm7, Panda), ~15-30 us for
Talos' four frames and ~25-60 us for the polish; below 10,000 rows a second process saves a few
milliseconds at most, and loses more beside other work on the cores."""

_START_METHOD = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
_PRELOAD = ["batchik.datasets.worker_start"]  # what the fork server imports once for every worker


def worker_context():
    """The ``multiprocessing`` context of batchik's worker processes, the finish's and a dataset's
    local pool (one fork server serves both): ``forkserver`` (``spawn`` where the platform lacks it),
    its server preloading :mod:`batchik.datasets.worker_start` (read when the server starts: the
    first pool's workers)."""
    context = multiprocessing.get_context(_START_METHOD)
    if _START_METHOD == "forkserver":
        context.set_forkserver_preload(_PRELOAD)
    return context


class FinishWorkerError(BatchikError, RuntimeError):
    """A finish worker process died twice on the same slice (or could not start): the finish cannot
    complete there (``finish_workers=1`` finishes in the calling process)."""


def _workers_unwelcome() -> bool:
    """True where the automatic choice starts no worker: in a child process of ``multiprocessing``
    (a dataset's pool worker, already one of several), or where ``__main__`` is a script file
    without a ``__main__`` guard (each worker runs it again as it starts, and would solve and start
    workers of its own)."""
    return multiprocessing.parent_process() is not None or main_lacks_the_guard()


def main_lacks_the_guard() -> bool:
    """True when ``__main__`` is a script file (not a REPL, ``python -c``, or a module run with
    ``-m``) whose text has no ``__main__`` guard: worker processes (this pool's, a dataset pool's)
    import it again as they start, and would run it. The one test of it."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if path is None or getattr(main, "__spec__", None) is not None:
        return False
    try:
        with open(path, encoding="utf-8") as f:
            return "__main__" not in f.read()
    except (OSError, UnicodeDecodeError):
        return False


def in_a_rerun_of_the_main_script() -> bool:
    """True in a worker process (this pool's, a dataset pool's) that is running the user's main
    script again (multiprocessing runs it as ``__mp_main__`` while the worker starts): a pool
    started there can never work."""
    starting = getattr(multiprocessing.current_process(), "_inheriting", False)  # multiprocessing's own test
    return bool(starting) and "__mp_main__" in sys.modules  # runpy's module of the script, while it runs


def finish_workers(requested: int | None, rows: int) -> int:
    """The processes a finish of ``rows`` rows runs on (the caller counts as one): ``requested``
    when given (at most the usable cores, with a :class:`~batchik.errors.BatchikWarning`; at most
    ``rows``; 1 in a worker importing the main script as it starts); None: 1 below
    :data:`FINISH_MIN_ROWS` rows, else the free cores
    (:func:`batchik.solver.threads.free_cores`), 1 in a child process or where workers cannot start
    (see the module)."""
    if requested is None:
        if rows < FINISH_MIN_ROWS:
            return 1
        n = free_cores()
        return 1 if n <= 1 or _workers_unwelcome() else min(n, rows)
    if in_a_rerun_of_the_main_script():
        return 1  # (a worker importing an unguarded main script again as it starts: it can start none)
    return max(1, capped_at_cores("finish_workers", min(requested, rows), stacklevel=4,
                                  what="the finish uses {n} process(es)"))


def slice_bounds(rows: int, parts: int) -> list[tuple[int, int]]:
    """``parts`` contiguous ``(start, stop)`` slices of ``rows`` rows, sizes differing by 1 at most."""
    step, extra = divmod(rows, parts)
    out, start = [], 0
    for k in range(parts):
        stop = start + step + (k < extra)
        out.append((start, stop))
        start = stop
    return out


# ----- pickling: plain data, on the host ----------------------------------------------------------
def _robot_from_fields(cls, values: dict):
    return cls(**values)


def _mapping_proxy(d: dict) -> types.MappingProxyType:
    return types.MappingProxyType(d)


class _HostPickler(pickle.Pickler):
    """A pickler for what a worker is sent: a robot as its dataclass fields only (its cached Pinocchio
    model, oracle and closed form stay behind: the worker builds its own), read-only mappings as dicts,
    tensors and devices moved to the CPU; the objects in ``known`` (``{id: key}``) by key.
    ``robot_type``: the robots' class (``batchik.Robot``, the pool's robot's: not imported here, whose
    module builds the oracle that owns the pool)."""

    def __init__(self, file, known: dict[int, str], robot_type: type):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.known, self.robot_type = known, robot_type

    def persistent_id(self, obj):
        return self.known.get(id(obj))

    def reducer_override(self, obj):
        if type(obj) is self.robot_type:
            values = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
            values["device"] = torch.device("cpu")
            return _robot_from_fields, (self.robot_type, values)
        if type(obj) is types.MappingProxyType:
            return _mapping_proxy, (dict(obj),)
        if isinstance(obj, torch.Tensor) and (obj.device.type != "cpu" or obj.requires_grad):
            return torch.Tensor.detach, (obj.detach().cpu(),)  # (the finish never differentiates)
        if isinstance(obj, torch.device) and obj.type != "cpu":
            return torch.device, ("cpu",)
        return NotImplemented


def _dumps(obj, known: dict[int, str], robot_type: type) -> bytes:
    buf = io.BytesIO()
    _HostPickler(buf, known, robot_type).dump(obj)
    return buf.getvalue()


class _StoreUnpickler(pickle.Unpickler):
    def __init__(self, data: bytes, store: dict):
        super().__init__(io.BytesIO(data))
        self.store = store

    def persistent_load(self, key):
        return self.store[key]


# ----- the worker's side ---------------------------------------------------------------------------
def _serve(conn) -> None:
    """A worker's loop: ``("keep", key, bytes)`` stores an object (the robot under ``"robot"``),
    ``("drop", keys)`` forgets some, ``("run", fn)`` followed by the pickled ``args`` answers ``("ok",
    result)`` of ``fn(robot, *args)`` or ``("error", exception or None, traceback text)``; end-of-file exits."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle: it closes the pool
    torch.set_num_threads(1)  # one core a worker: the pool is the parallelism
    store: dict = {}
    while True:
        try:
            op, *body = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            os._exit(0)
        if op == "keep":
            key, data = body
            store[key] = _StoreUnpickler(data, store).load()
            continue
        if op == "drop":
            for key in body[0]:
                store.pop(key, None)
            continue
        fn = body[0]
        try:
            data = conn.recv_bytes()
        except (EOFError, OSError):
            os._exit(0)
        try:
            reply = ("ok", fn(store["robot"], *_StoreUnpickler(data, store).load()))
        except BaseException as exc:  # noqa: BLE001  (every failure goes back to the caller)
            text = traceback.format_exc()
            try:
                pickle.loads(pickle.dumps(exc))
            except Exception:  # noqa: BLE001  (an exception that does not survive pickling)
                exc = None
            reply = ("error", exc, text)
        try:
            conn.send_bytes(pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL))
        except OSError:  # the caller is gone, or closed the pool meanwhile
            os._exit(0)


# ----- the caller's side ---------------------------------------------------------------------------
class _Worker:
    """One worker process and the caller's end of its pipe; ``keys``: the objects it holds."""

    def __init__(self, context, robot_bytes: bytes):
        here, there = context.Pipe(duplex=True)
        self.process = context.Process(target=_serve, args=(there,), daemon=True, name="batchik-finish")
        self.process.start()
        there.close()  # only the worker's copy stays open: its end-of-file is our exit
        self.conn = here
        self.keys: set[str] = set()
        self.drop: list[str] = []  # keys the pool no longer holds, to tell the worker at its next run
        self.busy = False  # a job sent whose answer is not read yet (a run left early: it is replaced)
        self.conn.send_bytes(pickle.dumps(("keep", "robot", robot_bytes)))

    def alive(self) -> bool:
        return self.process.is_alive()

    def close(self, wait: float = 1.0) -> None:
        with contextlib.suppress(OSError):
            self.conn.close()
        self.process.join(wait)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(wait)


class FinishPool:
    """Worker processes holding a copy of ``robot`` (see the module), started on demand and kept.

    Args:
        robot: the robot the finish works on (a floating base's solver robot); any device: its
            workers' copy lives on the CPU. Held weakly (its oracle owns the pool).
    """

    _KEEP_MAX = 8
    """Kept objects (collision models, worlds) held per worker; the oldest are dropped."""

    def __init__(self, robot):
        self._robot = weakref.ref(robot)
        self._robot_type = type(robot)
        self._context = worker_context()
        self._workers: list[_Worker] = []
        self._lock = threading.Lock()  # one run, start or close at a time
        self._robot_bytes: bytes | None = None
        self._kept: dict[str, object] = {}  # key -> object (held: its id stays unique), oldest first
        self._key_of: dict[int, str] = {}
        self._starting: threading.Thread | None = None
        self.failed: FinishWorkerError | None = None  # why workers cannot start here (then none is tried again)
        self.runs = 0  # runs done on workers (a count for tests and diagnostics)
        self.closed = False

    @property
    def size(self) -> int:
        """Worker processes started (the caller not counted)."""
        return len(self._workers)

    def pids(self) -> list[int]:
        """The workers' process ids."""
        return [w.process.pid for w in self._workers]

    def _start(self, n: int) -> None:
        if self.closed:
            raise FinishWorkerError("finish_workers: the finish pool is closed", argument="finish_workers")
        if self.failed is not None:
            raise self.failed
        if self._robot_bytes is None:
            robot = self._robot()
            if robot is None:
                raise FinishWorkerError("finish_workers: the pool's robot is gone", argument="finish_workers")
            try:
                self._robot_bytes = _dumps(robot, {}, self._robot_type)
            except Exception as exc:  # noqa: BLE001  (a robot holding what cannot be pickled)
                self.failed = FinishWorkerError(f"finish_workers: {robot.name} cannot be sent to a worker process: "
                                                f"{exc}", argument="finish_workers")
                raise self.failed from exc
        while len(self._workers) < n:
            try:
                self._workers.append(_Worker(self._context, self._robot_bytes))
            except (OSError, RuntimeError) as exc:  # no process could start here
                self.failed = FinishWorkerError(f"finish_workers: cannot start a finish worker process: {exc}",
                                                argument="finish_workers")
                raise self.failed from exc

    def ensure(self, n: int) -> None:
        """At least ``n`` worker processes (waits for them to start)."""
        with self._lock:
            self._start(n)

    def ready(self, n: int) -> bool:
        """Whether ``n`` workers are started; if not, start them in a background thread (a run that
        does not wait for them finishes in the caller meanwhile)."""
        if len(self._workers) >= n:
            return True
        if self.failed is None and (self._starting is None or not self._starting.is_alive()):
            def start() -> None:
                with contextlib.suppress(Exception), self._lock:  # (a later explicit start reports a failure)
                    self._start(n)

            self._starting = threading.Thread(target=start, name="batchik-finish-start", daemon=True)
            self._starting.start()
        return False

    def _key(self, obj) -> str:
        key = self._key_of.get(id(obj))
        if key is None:
            key = f"k{len(self._key_of)}-{id(obj)}-{os.urandom(4).hex()}"
            self._kept[key], self._key_of[id(obj)] = obj, key
            while len(self._kept) > self._KEEP_MAX:
                old = next(iter(self._kept))
                del self._key_of[id(self._kept.pop(old))]
                for w in self._workers:
                    if old in w.keys:
                        w.keys.discard(old)
                        w.drop.append(old)
        return key

    def _send(self, worker: _Worker, fn: Callable, args: tuple, keep: Sequence[object]) -> None:
        robot = self._robot()
        keys = {id(o): self._key(o) for o in keep}
        known = {**keys, id(robot): "robot"}
        if worker.drop:
            worker.conn.send_bytes(pickle.dumps(("drop", worker.drop)))
            worker.drop = []
        for key in keys.values():
            if key not in worker.keys:
                data = _dumps(self._kept[key], {id(robot): "robot"}, self._robot_type)
                worker.conn.send_bytes(pickle.dumps(("keep", key, data)))
                worker.keys.add(key)
        worker.busy = True
        data = _dumps(args, known, self._robot_type)
        worker.conn.send_bytes(pickle.dumps(("run", fn)))
        worker.conn.send_bytes(data)  # (a message of its own: not copied into another pickle)

    def _receive(self, worker: _Worker):
        op, *body = pickle.loads(worker.conn.recv_bytes())
        worker.busy = False
        if op == "ok":
            return body[0]
        exc, text = body
        if exc is not None:
            raise exc
        raise FinishWorkerError(f"finish_workers: a finish worker failed:\n{text}", argument="finish_workers")

    def _replace(self, k: int) -> _Worker:
        self._workers[k].close(wait=0.1)
        self._workers[k] = _Worker(self._context, self._robot_bytes)
        return self._workers[k]

    def _try_send(self, k: int, fn: Callable, job: tuple, keep: Sequence[object]) -> bool:
        try:
            self._send(self._workers[k], fn, job, keep)
            return True
        except OSError:  # its pipe broke: it died
            return False

    def run(self, robot, fn: Callable, jobs: Sequence[tuple], keep: Sequence[object] = ()) -> list:
        """``[fn(robot, *jobs[0]), fn(robot, *jobs[1]), ...]`` (``robot``: the pool's): ``jobs[0]`` in
        this process (on one torch thread), each other on a worker (started as needed; there ``robot``
        is the worker's copy); ``fn`` is a module-level
        function (the workers import it by name). ``keep``: objects the jobs refer to that later
        runs will send again (sent once to each worker). A worker that dies is started again and
        its job sent again, once; a second death raises :class:`FinishWorkerError`."""
        if robot is not self._robot():
            raise FinishWorkerError("finish_workers: a run on another robot than the pool's", argument="robot")
        with self._lock:
            self._start(len(jobs) - 1)
            for k in range(len(jobs) - 1):
                w = self._workers[k]
                if w.busy or not w.alive():  # died between runs (killed, out of memory), or left busy
                    self._replace(k)
            sent = [self._try_send(k, fn, job, keep) for k, job in enumerate(jobs[1:])]
            results, errors = [], []
            try:
                with torch_threads(1):  # (beside the workers: one core each, the caller's too)
                    results.append(fn(robot, *jobs[0]))
            except Exception as exc:  # noqa: BLE001  (raised once every worker has answered)
                errors.append(exc)
                results.append(None)
            for k, job in enumerate(jobs[1:]):  # every answer read: none is left for the next run
                try:
                    results.append(self._collect(k, fn, job, keep, sent[k]))
                except Exception as exc:  # noqa: BLE001
                    errors.append(exc)
                    results.append(None)
            if errors:
                raise errors[0]
            self.runs += 1
            return results

    def _collect(self, k: int, fn: Callable, job: tuple, keep: Sequence[object], sent: bool):
        for attempt in range(2):
            if sent:
                try:
                    return self._receive(self._workers[k])
                except (EOFError, OSError):
                    pass
            self._workers[k].process.join(0.5)
            code = self._workers[k].process.exitcode
            if attempt:
                hint = (" (each worker imports the main script again as it starts: a script that starts them "
                        "must solve under `if __name__ == \"__main__\":`)" if main_lacks_the_guard() else "")
                raise FinishWorkerError(
                    f"finish_workers: a finish worker process died twice on the same slice of rows "
                    f"(exit code {code}){hint}; finish_workers=1 finishes in the calling process",
                    argument="finish_workers")
            warnings.warn(f"finish_workers: a finish worker process died (exit code {code}); its rows are "
                          "sent to a fresh one", BatchikWarning, stacklevel=5)
            self._replace(k)
            sent = self._try_send(k, fn, job, keep)
        raise AssertionError("unreachable")  # pragma: no cover

    def close(self) -> None:
        """Stop the workers (idempotent); a later run starts none."""
        with self._lock:
            self.closed = True
            for w in self._workers:
                w.close()
            self._workers = []
            self._kept.clear()
            self._key_of.clear()
