"""The dataset directory: ``manifest.json`` and the shard files, written so that nothing is lost or doubled.

Layout::

    DIR/manifest.json           settings + finished shards (file, rows, targets, solved, sha256)
    DIR/shard-00000.parquet     one file per shard, rows in target order
    ...

Every file is written to a temporary name in ``DIR``, flushed to disk and renamed over its final
name (``os.replace`` is atomic), so a kill at any moment leaves complete files or none; the
manifest is rewritten after each finished shard, and a shard counts as finished only when the
manifest lists it with the hash of its file.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..errors import DatasetError
from .settings import DatasetSettings, canonical_json

__all__ = ["Manifest", "ShardRecord", "MANIFEST", "shard_file", "read_manifest", "write_manifest", "write_shard"]

MANIFEST = "manifest.json"
FORMAT = "batchik-dataset"
FORMAT_VERSION = 1
_TMP = ".tmp"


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
    """``manifest.json``: the settings and the finished shards, keyed by shard index."""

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


def shard_file(index: int) -> str:
    return f"shard-{index:05d}.parquet"


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_manifest(directory: str | Path) -> Manifest:
    """The manifest of a dataset directory; :class:`DatasetError` when it is missing or unreadable."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"dataset: {str(directory)!r} has no {MANIFEST}; not a batchik dataset (or not started)")
    try:
        d = json.loads(path.read_text())
        if d.get("format") != FORMAT:
            raise ValueError(f"format {d.get('format')!r}, expected {FORMAT!r}")
        if d.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"format_version {d.get('format_version')!r}, expected {FORMAT_VERSION}")
        settings = DatasetSettings.from_json(d["settings"])
        shards = {int(s["index"]): ShardRecord(**s) for s in d["shards"]}
    except (ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"dataset: cannot read {str(path)!r}: {exc}") from exc
    return Manifest(settings, shards)


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(path.name + _TMP)
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_manifest(directory: Path, manifest: Manifest) -> None:
    """Write ``manifest.json`` atomically."""
    text = canonical_json(manifest.to_json()) + "\n"
    _atomic_write(Path(directory) / MANIFEST, lambda f: f.write(text.encode()))


def write_shard(directory: Path, index: int, table: pa.Table) -> ShardRecord:
    """Write a shard's table atomically to its Parquet file; returns its record for the manifest."""
    path = Path(directory) / shard_file(index)
    _atomic_write(path, lambda f: pq.write_table(table, f, compression="zstd"))
    solved = int(pc.count_distinct(table.filter(table.column("success")).column("target_index")).as_py())
    n_targets = int(pc.count_distinct(table.column("target_index")).as_py())
    return ShardRecord(index, path.name, n_targets, table.num_rows, solved, file_sha256(path))


def remove_temporaries(directory: Path) -> None:
    """Delete the half-written files a killed run left behind."""
    for p in Path(directory).glob(f"*{_TMP}"):
        p.unlink()
