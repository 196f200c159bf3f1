"""``read_dataset``: a finished dataset's rows as one ``pyarrow.Table``, in target order."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ..checks import check_bool
from ..errors import DatasetError
from .manifest import read_manifest
from .progress import plural
from .schema import dataset_columns, shard_schema

__all__ = ["read_dataset"]


def read_dataset(directory: str | Path, columns: list[str] | None = None, *, partial: bool = False) -> pa.Table:
    """The rows of a dataset as one ``pyarrow.Table``, shards in index order (so rows in target
    order), with the first shard's schema metadata (``batchik.joint_names``...).

    Args:
        directory: the dataset directory.
        columns: the columns to read (default all, see :mod:`batchik.datasets.schema`).
        partial: read the finished shards of an unfinished dataset instead of refusing it.

    Use :func:`batchik.datasets.column_numpy` for numpy arrays: ``target (R, 7)``, ``q (R, dof)``,
    ``pos_err`` and ``rot_err (R,)``; in a whole-body dataset (``batchik.frames`` in the metadata)
    ``target (R, F, 7)``, ``pos_err`` and ``rot_err (R, F)`` per frame, and for a floating base
    ``base_pose (R, 7)`` ``[x, y, z, qx, qy, qz, qw]`` float64 (the root link's world pose).
    """
    directory = Path(directory)
    partial = check_bool("partial", partial)
    manifest = read_manifest(directory)
    if not manifest.complete and not partial:
        raise DatasetError(
            f"dataset: {str(directory)!r} is unfinished "
            f"({len(manifest.shards):,}/{plural(manifest.settings.n_shards, 'shard')}); "
            "finish it by running the same command again, or pass partial=True"
        )
    if columns is not None:
        names = dataset_columns(manifest.settings)
        unknown = sorted(set(columns) - set(names))
        if unknown:
            raise DatasetError(f"columns: no column(s) {unknown}; this dataset has {', '.join(names)}")
    tables = []
    for s in sorted(manifest.shards):
        path = directory / manifest.shards[s].file
        if not path.is_file():
            raise DatasetError(f"dataset: shard file {str(path)!r} is missing; run batchik verify")
        tables.append(pq.read_table(path, columns=columns))
    if not tables:
        schema = shard_schema(manifest.settings)
        return schema.empty_table() if columns is None else pa.schema([schema.field(c) for c in columns]).empty_table()
    return pa.concat_tables(tables) if len(tables) > 1 else tables[0]
