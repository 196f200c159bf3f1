"""Reading user files: one ``.npy`` loader for the library and the command line, the one way a user's
file is opened (a regular file, of a bounded size: never a FIFO or a device, which would block or
never end), and the file digest that caches and manifests key on."""

from __future__ import annotations

import hashlib
import math
import os
import stat
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["load_npy", "file_sha256", "open_regular_file", "read_regular_file", "MAX_NPY_BYTES"]

MAX_NPY_BYTES = 8 << 30
"""Largest array :func:`load_npy` reads, 8 GiB of data (a hundred million poses as ``(B, 4, 4)``
float32); its header is read first, so a file whose header claims more is refused unread."""


def _kind(mode: int) -> str | None:
    """What a ``stat`` mode that is not a regular file is, in words (None for a regular file)."""
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def open_regular_file(path: str | os.PathLike, name: str, *, what: str = "file", limit: int | None = None,
                      error: type[Exception] = InputError, empty_ok: bool = False, missing: str = "no file"):
    """``path`` opened for reading in binary, if it is a regular file of at most ``limit`` bytes.

    The file is opened without blocking and judged by ``fstat`` on the open descriptor, so a FIFO
    or a device (``/dev/zero``) is refused before anything is read from it. Refusals are ``error``
    (an :class:`~batchik.errors.InputError` unless told otherwise) starting ``"{name}: "``: no such
    file (``"{name}: {missing} 'PATH'"``), a directory, a FIFO or device, empty (unless
    ``empty_ok``), over ``limit`` bytes.
    Returns ``(file, size)``; the caller closes the file.
    """
    p = os.fspath(path)
    shown = repr(str(p))

    def refuse_other(mode: int) -> None:
        kind = _kind(mode)
        if kind == "a directory":
            raise error(f"{name}: no file {shown}: it is a directory (expected a {what})", argument=name)
        if kind is not None:
            raise error(f"{name}: {shown} is {kind}, not a regular file (expected a {what})", argument=name)

    try:
        refuse_other(os.stat(p).st_mode)  # before opening: opening a device can do things (rewind a tape)
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))  # (and should it change meanwhile)
    except FileNotFoundError:
        raise error(f"{name}: {missing} {shown} (expected a {what})", argument=name) from None
    except OSError as exc:
        raise error(f"{name}: cannot open {shown}: {exc.strerror or exc}", argument=name) from None
    try:
        st = os.fstat(fd)
        refuse_other(st.st_mode)
        if st.st_size == 0 and not empty_ok:
            raise error(f"{name}: {shown} is empty (0 bytes; expected a {what})", argument=name)
        if limit is not None and st.st_size > limit:
            raise error(f"{name}: {shown} holds {st.st_size} bytes, over the {_bytes(limit)} a {what} may hold",
                        argument=name)
        os.set_blocking(fd, True)
        f = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    return f, st.st_size


def read_regular_file(path: str | os.PathLike, name: str, *, what: str = "file", limit: int,
                      error: type[Exception] = InputError, empty_ok: bool = False, missing: str = "no file") -> bytes:
    """The bytes of the regular file ``path`` (see :func:`open_regular_file`), at most ``limit``
    of them: a file that grows past ``limit`` while it is read is refused too."""
    f, _ = open_regular_file(path, name, what=what, limit=limit, error=error, empty_ok=empty_ok, missing=missing)
    with f:
        try:
            data = f.read(limit + 1)
        except OSError as exc:
            raise error(f"{name}: cannot read {str(os.fspath(path))!r}: {exc.strerror or exc}", argument=name) from None
    if len(data) > limit:
        raise error(f"{name}: {str(os.fspath(path))!r} holds over the {_bytes(limit)} a {what} may hold",
                    argument=name)
    return data


def _bytes(n: int) -> str:
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= size and n % size == 0:
            return f"{n // size} {unit}"
    return f"{n} bytes"


def load_npy(path: str | os.PathLike, name: str) -> np.ndarray:
    """The numeric array stored in the ``.npy`` file ``path`` (no pickles), in native byte order.

    ``name`` is the argument or flag that gave the path (``"targets"``, ``"--q-file"``); every
    error is an :class:`~batchik.errors.InputError` starting with it: the file is missing or not a
    regular file, it cannot be read as ``.npy``, it holds no numbers (strings, objects, booleans),
    or its header claims more data than the file holds or than :data:`MAX_NPY_BYTES`. The header is
    read first: nothing is allocated for an array the file cannot hold. A big-endian array (saved
    on another machine) is converted to this machine's byte order.
    """
    from numpy.lib import format as npy_format

    p = Path(path)
    shown = repr(str(p))
    f, size = open_regular_file(p, name, what=".npy array file", empty_ok=True)
    with f:
        magic = f.read(6)
        if magic.startswith(b"PK"):  # a zip: numpy.savez
            raise InputError(f"{name}: {shown} is an .npz archive, expected a single .npy array", argument=name)
        if magic != b"\x93NUMPY":
            raise InputError(f"{name}: {shown} is not a .npy array file (save one with numpy.save)", argument=name)
        f.seek(0)
        try:
            version = npy_format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = npy_format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, dtype = npy_format.read_array_header_2_0(f)
            else:  # 3.0 exists for structured dtypes' unicode field names: no numbers
                raise ValueError(f"format version {version[0]}.{version[1]} (structured values), expected numbers")
        except (ValueError, OSError, EOFError) as exc:
            why = str(exc).split("\n")[0]
            raise InputError(f"{name}: cannot read {shown} as a .npy array: {why}", argument=name) from None
        if dtype.hasobject:
            raise InputError(f"{name}: cannot read {shown} as a .npy array: it holds Python objects (pickles), "
                             "not numbers", argument=name)
        if not np.issubdtype(dtype, np.number):
            raise InputError(f"{name}: {shown} holds {dtype} values, expected numbers", argument=name)
        need = math.prod(shape) * dtype.itemsize
        held = size - f.tell()
        if need > held:
            raise InputError(f"{name}: the header of {shown} claims a {dtype} array of shape {tuple(shape)} "
                             f"({need} bytes), but the file holds {max(held, 0)} bytes after it: a truncated "
                             "or corrupt .npy file", argument=name)
        if need > MAX_NPY_BYTES:
            raise InputError(f"{name}: {shown} holds a {dtype} array of shape {tuple(shape)} ({need} bytes), over "
                             f"the {_bytes(MAX_NPY_BYTES)} batchik reads (MAX_NPY_BYTES); split it", argument=name)
        f.seek(0)
        try:
            a = npy_format.read_array(f, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            why = str(exc).split("\n")[0]
            raise InputError(f"{name}: cannot read {shown} as a .npy array: {why}", argument=name) from None
    if not a.dtype.isnative:  # torch takes native byte order only
        a = a.astype(a.dtype.newbyteorder("="))
    return a


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 hex digest of the file ``path``'s bytes, read in blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
