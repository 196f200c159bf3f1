"""One writer per dataset directory: an exclusive ``flock`` on ``DIR/.batchik.lock``, held for the run.

The lock belongs to the open file, so it ends with the process that holds it, however that
process ends (a kill, a crash, a power cut of the machine holding a local disk): a lock file left
behind by a dead run does not block the next one. The holder writes who it is into the file (pid,
host, start time, command line) so that a second writer is refused with a message naming it. The
file is never removed (removing it would let two writers lock two different files of the same
name); its name starts with ``.`` so that Parquet readers of the directory skip it.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import json
import os
import socket
import sys
from pathlib import Path

from ..errors import DatasetError, StorageError

__all__ = ["LOCK", "DatasetLock", "lock_dataset"]

LOCK = ".batchik.lock"

try:
    import fcntl
except ImportError:  # not POSIX: no lock (documented)
    fcntl = None


class DatasetLock:
    """The held lock of a dataset directory; :meth:`release` (or leaving the ``with``) lets it go."""

    def __init__(self, path: Path, fd: int | None):
        self.path = path
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)  # nobody holds it now; the file stays (see the module docstring)
        os.close(fd)  # closing the file releases the flock

    def __enter__(self) -> DatasetLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _holder(fd: int) -> str:
    """Who holds the lock, from what the holder wrote into the file."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        info = json.loads(os.read(fd, 1 << 16).decode())
        return f"pid {info['pid']} on {info['host']}, started {info['started']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that has not written its name yet"


def lock_dataset(directory: Path) -> DatasetLock:
    """Take the exclusive lock of ``directory`` (which must exist) at once, or raise.

    Raises:
        DatasetError: another process holds it (the message names its pid, host and start time).
        StorageError: the lock file cannot be created (a read-only folder, a full disk).
    """
    path = Path(directory) / LOCK
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise StorageError(f"cannot write {str(path)!r}: {exc.strerror or exc}", path=path) from exc
    if fcntl is None:
        return DatasetLock(path, fd)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        holder = _holder(fd)
        os.close(fd)
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise DatasetError(
                f"out: {str(directory)!r} is being written by another batchik dataset run ({holder}); "
                "wait for it to finish or stop it, or use another --out directory"
            ) from exc
        raise StorageError(f"cannot lock {str(path)!r}: {exc.strerror or exc}", path=path) from exc
    info = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": sys.argv,
    }
    try:
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(info) + "\n").encode())
    except OSError as exc:
        os.close(fd)
        raise StorageError(f"cannot write {str(path)!r}: {exc.strerror or exc}", path=path) from exc
    return DatasetLock(path, fd)
