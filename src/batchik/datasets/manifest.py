"""The dataset directory: ``_manifest.json`` and the shard files, written so that nothing is lost or doubled.

Layout::

    DIR/_manifest.json               settings + finished shards (file, rows, targets, solved, sha256)
    DIR/data/shard-00000.parquet     one file per shard, rows in target order
    ...
    DIR/.batchik.lock                held by the run writing the directory (see ``lock.py``)

``DIR/data`` holds nothing but the shards, so every Parquet reader that takes a folder reads it
directly (pyarrow, pandas, polars, Hugging Face ``datasets``); pyarrow and pandas also read ``DIR``
itself, since they skip names that start with ``_`` or ``.``. Datasets written before this layout
(``DIR/manifest.json`` and ``DIR/shard-00000.parquet``) are read, verified and resumed in their
own layout.

Every file is written to a temporary name beside it (``.NAME.tmp``), flushed to disk and renamed
over its final name (``os.replace`` is atomic), so a kill at any moment leaves complete files or
none; the manifest is rewritten after each finished shard, and a shard counts as finished only when
the manifest lists it with the hash of its file. A write that fails (a full disk, a read-only
folder) raises :class:`~batchik.errors.StorageError` naming the file, and leaves no temporary.
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..errors import DatasetError, StorageError
from ..io import file_sha256
from .lock import LOCK, DatasetLock, lock_dataset
from .settings import DatasetSettings, canonical_json

__all__ = ["Manifest", "ShardRecord", "MANIFEST", "DATA", "OLD_MANIFEST", "is_legacy", "manifest_path", "shard_file",
           "read_manifest", "write_manifest", "write_shard", "manifest_format", "read_job_manifest", "JobManifest", "open_job", "atomic_write"]

MANIFEST = "_manifest.json"
DATA = "data"
"""The folder of the shards (and of nothing else)."""
OLD_MANIFEST = "manifest.json"
"""The manifest of the layout before ``data/``, whose shards sit beside it (still read and resumed)."""
FORMAT = "batchik-dataset"
FORMAT_VERSION = 1
_TMP = ".tmp"

_STARTING = (LOCK, "." + MANIFEST + _TMP)
"""What a job's directory holds before its manifest is there: the lock, then the manifest's temporary
(:func:`atomic_write`'s name). A second run that comes in between is refused by the lock, naming the
first, not as a directory of something else."""


@dataclass(frozen=True)
class ShardRecord:
    """A finished shard: its file (relative to the directory), counts and the SHA-256 of the file."""

    index: int
    file: str
    targets: int
    rows: int
    solved: int
    sha256: str


@dataclass(frozen=True)
class Manifest:
    """``_manifest.json``: the settings and the finished shards, keyed by shard index."""

    settings: DatasetSettings
    shards: dict[int, ShardRecord] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return len(self.shards) == self.settings.n_shards

    @property
    def rows(self) -> int:
        return sum(s.rows for s in self.shards.values())

    @property
    def targets(self) -> int:
        return sum(s.targets for s in self.shards.values())

    @property
    def solved(self) -> int:
        return sum(s.solved for s in self.shards.values())

    def with_shard(self, record: ShardRecord) -> Manifest:
        return replace(self, shards={**self.shards, record.index: record})

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "settings": self.settings.to_json(),
            "n_shards": self.settings.n_shards,
            "complete": self.complete,
            "rows": self.rows,
            "targets": self.targets,
            "solved": self.solved,
            "shards": [vars(self.shards[i]) for i in sorted(self.shards)],
        }


def shard_file(index: int, legacy: bool = False) -> str:
    """The file of shard ``index``, relative to the dataset directory (``legacy``: the layout
    before ``data/``)."""
    name = f"shard-{index:05d}.parquet"
    return name if legacy else f"{DATA}/{name}"


def is_legacy(directory: str | Path) -> bool:
    """Whether ``directory`` holds a dataset of the layout before ``data/`` (``manifest.json``)."""
    return (Path(directory) / OLD_MANIFEST).is_file() and not (Path(directory) / MANIFEST).is_file()


def manifest_path(directory: str | Path) -> Path | None:
    """The manifest file of ``directory`` (``_manifest.json``, else an older layout's
    ``manifest.json``), or None when it has neither."""
    for name in (MANIFEST, OLD_MANIFEST):
        path = Path(directory) / name
        if path.is_file():
            return path
    return None


def read_manifest(directory: str | Path) -> Manifest:
    """The manifest of a dataset directory; :class:`DatasetError` when it is missing or unreadable."""
    path = manifest_path(directory)
    if path is None:
        raise DatasetError(f"dataset: {str(directory)!r} has no {MANIFEST}; not a batchik dataset (or not started)")
    try:
        d = json.loads(path.read_text())
        if not isinstance(d, dict):
            raise ValueError(f"expected a JSON object, got a JSON {_json_kind(d)}")
        if d.get("format") != FORMAT:
            raise ValueError(f"format {d.get('format')!r}, expected {FORMAT!r}")
        if d.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"format_version {d.get('format_version')!r}, expected {FORMAT_VERSION}")
        settings = DatasetSettings.from_json(d["settings"])
        shards = {int(s["index"]): ShardRecord(**s) for s in d["shards"]}
    except (ValueError, KeyError, TypeError, AttributeError) as exc:  # (AttributeError: a list for a dict inside)
        why = f"missing key {exc}" if isinstance(exc, KeyError) else " ".join(str(exc).split())
        raise DatasetError(f"dataset: cannot read {str(path)!r}: {why}") from exc
    except OSError as exc:
        raise DatasetError(f"dataset: cannot read {str(path)!r}: {exc.strerror or exc}") from exc
    return Manifest(settings, shards)


def manifest_format(directory: str | Path) -> str | None:
    """The ``format`` that ``directory``'s ``_manifest.json`` names (``"batchik-dataset"``,
    ``"batchik-reachmap"``, ...), or None where there is no readable manifest."""
    try:
        d = json.loads((Path(directory) / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return d.get("format") if isinstance(d, dict) else None


def read_job_manifest(directory: str | Path, fmt: str, version: int, parse, *, prefix: str, noun: str):
    """``parse(d)`` of the JSON object in ``directory``'s ``_manifest.json`` of format ``fmt``, version
    ``version`` (the other jobs written in this layout: reachability maps, retargeting datasets).
    :class:`DatasetError` ``"{prefix}: ..."`` when there is none (``noun``: what a directory with one
    would be), or when it is of another format or version, or ``parse`` finds it malformed
    (``ValueError``, ``KeyError``, ``TypeError``, ``AttributeError``)."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{prefix}: {str(directory)!r} has no {MANIFEST}; not {noun} (or not started)")
    try:
        d = json.loads(path.read_text())
        if not isinstance(d, dict) or d.get("format") != fmt:
            raise ValueError(f"format {d.get('format') if isinstance(d, dict) else None!r}, expected {fmt!r}")
        if d.get("format_version") != version:
            raise ValueError(f"format_version {d.get('format_version')!r}, expected {version}")
        return parse(d)
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        why = f"missing key {exc}" if isinstance(exc, KeyError) else " ".join(str(exc).split())
        raise DatasetError(f"{prefix}: cannot read {str(path)!r}: {why}") from exc


@dataclass(frozen=True)
class JobManifest:
    """``_manifest.json`` of a job written in this layout other than a dataset (a reachability map,
    a retargeting dataset): its settings and finished shards ``{index: record}``, each record the
    JSON object of a shard (``index``, ``file``, ``sha256``, ``rows`` and the job's own counts).

    A job's subclass names its ``FORMAT`` and ``FORMAT_VERSION``, its ``SETTINGS`` class (with
    ``from_json`` / ``to_json``), the ``TOTALS`` its JSON carries (the JSON's key, the records' key
    summed) and, for its errors, the ``PREFIX`` and the ``NOUN`` of such a directory."""

    settings: object
    shards: dict = field(default_factory=dict)

    FORMAT: ClassVar[str] = ""
    FORMAT_VERSION: ClassVar[int] = 1
    SETTINGS: ClassVar[type] = object
    TOTALS: ClassVar[tuple[tuple[str, str], ...]] = ()
    PREFIX: ClassVar[str] = "dataset"
    NOUN: ClassVar[str] = "a batchik job"

    @property
    def complete(self) -> bool:
        return len(self.shards) == self.settings.n_shards

    def total(self, key: str) -> int:
        """The records' ``key`` summed over the finished shards."""
        return sum(s[key] for s in self.shards.values())

    def with_shard(self, record: dict) -> JobManifest:
        return replace(self, shards={**self.shards, record["index"]: record})

    def to_json(self) -> dict:
        return {"format": self.FORMAT, "format_version": self.FORMAT_VERSION, "settings": self.settings.to_json(),
                "n_shards": self.settings.n_shards, "complete": self.complete,
                **{name: self.total(key) for name, key in self.TOTALS},
                "shards": [self.shards[i] for i in sorted(self.shards)]}

    @classmethod
    def read(cls, directory: str | Path) -> JobManifest:
        """The manifest recorded in ``directory`` (:func:`read_job_manifest`'s errors)."""
        return read_job_manifest(
            directory, cls.FORMAT, cls.FORMAT_VERSION, prefix=cls.PREFIX, noun=cls.NOUN,
            parse=lambda d: cls(cls.SETTINGS.from_json(d["settings"]), {int(s["index"]): dict(s) for s in d["shards"]}))


def open_job(directory: str | Path, fresh, read, intact, *, noun: str, folders: tuple[str, ...] = ()):
    """Where a job in this layout (a reachability map, a retargeting dataset) goes on from:
    ``(manifest, lock)``.

    ``fresh`` is the job's manifest with no shard (its ``settings`` the ones asked), ``read(directory)``
    the recorded one (``.settings`` with ``differences(other)``, ``.shards`` ``{index: record}``,
    ``.complete``; ``type(fresh)(settings, shards)`` builds one), ``intact(directory, record)`` whether a
    shard's files are whole. A finished job with every shard intact: the recorded manifest and no lock
    (left as it is). Else the directory's lock and the manifest of the intact shards (``fresh`` for a
    new or empty directory), the temporaries of a killed run removed (``folders``: the job's other
    folders than ``data/``). :class:`DatasetError` for a directory of something else (``noun``: what
    it would be) or of other settings; :class:`StorageError` when it cannot be created."""
    directory, settings = Path(directory), fresh.settings

    def recorded():
        manifest = read(directory)
        diff = manifest.settings.differences(settings)
        if diff:
            raise DatasetError(f"out: {str(directory)!r} holds {noun} made with other settings; refusing to resume "
                               f"it (recorded != asked: {'; '.join(diff)}). Use another --out directory, or the "
                               "same settings.")
        return manifest

    if manifest_path(directory) is not None:
        manifest = recorded()
        if manifest.complete and all(intact(directory, r) for r in manifest.shards.values()):
            return manifest, None
    elif directory.exists() and (not directory.is_dir() or any(p.name not in _STARTING for p in directory.iterdir())):
        raise DatasetError(f"out: {str(directory)!r} exists and is not {noun} (no {MANIFEST}); give a new or empty "
                           "directory")
    else:
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"out: cannot create the folder {str(directory)!r} ({exc.strerror or exc}); "
                               "nothing was written", path=directory) from exc
    try:
        lock: DatasetLock = lock_dataset(directory)
    except StorageError as exc:  # its first file: the folder itself cannot be written (read-only, full)
        cause = exc.__cause__
        why = getattr(cause, "strerror", None) or str(cause or exc)
        raise StorageError(f"out: the folder {str(directory)!r} cannot be written ({why}); nothing was written",
                           path=directory) from exc
    try:
        # Under the lock, from the start: another run may have written the directory meanwhile.
        if manifest_path(directory) is None:
            return fresh, lock
        manifest = recorded()
        remove_temporaries(directory, folders)
        return type(fresh)(settings, {i: r for i, r in manifest.shards.items() if intact(directory, r)}), lock
    except BaseException:
        lock.release()
        raise


def _json_kind(value) -> str:
    return {list: "list", str: "string", bool: "boolean", type(None): "null"}.get(type(value), "number")


def atomic_write(path: Path, write) -> None:
    """``write(f)`` into a temporary file beside ``path``, flushed to disk and renamed to ``path``;
    :class:`StorageError` naming ``path`` when the disk refuses (full, read-only, I/O error)."""
    tmp = path.with_name("." + path.name + _TMP)  # a hidden name: readers of the directory skip it
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        why = exc.strerror or str(exc) or type(exc).__name__
        raise StorageError(f"cannot write {str(path)!r}: {why}", path=path) from exc


def write_manifest(directory: Path, manifest: Manifest) -> bool:
    """Write the manifest atomically (``_manifest.json``; an older layout's ``manifest.json`` in
    such a dataset), unless it already holds exactly this manifest. Returns whether it wrote."""
    directory = Path(directory)
    text = canonical_json(manifest.to_json()) + "\n"
    path = directory / (OLD_MANIFEST if is_legacy(directory) else MANIFEST)
    with contextlib.suppress(OSError):
        if path.read_text() == text:
            return False
    atomic_write(path, lambda f: f.write(text.encode()))
    return True


def write_shard(directory: Path, index: int, table: pa.Table) -> ShardRecord:
    """Write a shard's table atomically to its Parquet file; returns its record for the manifest."""
    directory = Path(directory)
    file = shard_file(index, legacy=is_legacy(directory))
    path = directory / file
    try:
        path.parent.mkdir(exist_ok=True)
    except OSError as exc:
        raise StorageError(f"cannot create {str(path.parent)!r}: {exc.strerror or exc}", path=path.parent) from exc
    atomic_write(path, lambda f: pq.write_table(table, f, compression="zstd"))
    solved = int(pc.count_distinct(table.filter(table.column("success")).column("target_index")).as_py())
    n_targets = int(pc.count_distinct(table.column("target_index")).as_py())
    return ShardRecord(index, file, n_targets, table.num_rows, solved, file_sha256(path))


def remove_temporaries(directory: Path, folders: tuple[str, ...] = ()) -> None:
    """Delete the half-written files a killed run left behind (``.NAME.tmp``; ``NAME.tmp`` in the
    older layout), in ``directory``, ``data/`` and ``folders``."""
    for folder in (Path(directory), Path(directory) / DATA, *(Path(directory) / f for f in folders)):
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            if p.name.endswith(_TMP) and p.is_file():
                try:
                    p.unlink()
                except OSError as exc:
                    raise StorageError(f"cannot remove {str(p)!r}: {exc.strerror or exc}", path=p) from exc
