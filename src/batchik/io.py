"""Reading user files: one ``.npy`` loader for the library and the command line, and the file digest
that caches and manifests key on."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["load_npy", "file_sha256"]


def load_npy(path: str | os.PathLike, name: str) -> np.ndarray:
    """The numeric array stored in the ``.npy`` file ``path`` (no pickles).

    ``name`` is the argument or flag that gave the path (``"targets"``, ``"--q-file"``); every
    error is an :class:`~batchik.errors.InputError` starting with it: the file is missing, it
    cannot be read as ``.npy``, or it holds no numbers (strings, objects, booleans).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{name}: no file {str(p)!r}")
    with open(p, "rb") as f:
        magic = f.read(6)
    if magic != b"\x93NUMPY" and not magic.startswith(b"PK"):  # neither .npy nor .npz (a zip)
        raise InputError(f"{name}: {str(p)!r} is not a .npy array file (save one with numpy.save)")
    try:
        a = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        why = "it holds Python objects (pickles), not numbers" if "pickle" in str(exc) else str(exc).split("\n")[0]
        raise InputError(f"{name}: cannot read {str(p)!r} as a .npy array: {why}") from exc
    if not isinstance(a, np.ndarray):  # an .npz archive
        a.close()
        raise InputError(f"{name}: {str(p)!r} is an .npz archive, expected a single .npy array")
    if not np.issubdtype(a.dtype, np.number):
        raise InputError(f"{name}: {str(p)!r} holds {a.dtype} values, expected numbers")
    return a


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 hex digest of the file ``path``'s bytes, read in blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
