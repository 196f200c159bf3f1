"""``read_dataset``: a finished dataset's rows as one ``pyarrow.Table`` (or numpy arrays, or torch
tensors), in target order."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..checks import check_bool, check_choice
from ..errors import DatasetError
from .manifest import read_manifest
from .progress import plural
from .schema import column_numpy, dataset_columns, shard_schema

__all__ = ["read_dataset", "READ_FORMATS"]

READ_FORMATS = ("arrow", "numpy", "torch")


def read_dataset(directory: str | Path, columns: list[str] | None = None, *, partial: bool = False,
                 format: str = "arrow"):
    """The rows of a dataset, shards in index order (so rows in target order).

    Args:
        directory: the dataset directory.
        columns: the columns to read (default all, see :mod:`batchik.datasets.schema`).
        partial: read the finished shards of an unfinished dataset instead of refusing it.
        format: ``"arrow"`` (default): one ``pyarrow.Table``, with the first shard's schema
            metadata (``batchik.joint_names``...). ``"numpy"``: a dict ``{column: numpy array}``;
            ``"torch"``: the same as CPU tensors (``torch.from_numpy``, no copy).

    The arrays of ``R`` rows (``"numpy"``, ``"torch"``; :func:`batchik.datasets.column_numpy` gives
    one column of a Table the same way):

    ==================  =====================================  ======================================
    ``target_index``    ``(R,)`` int64                         global target index
    ``solution_index``  ``(R,)`` int32                         0, 1, ... within a target
    ``target``          ``(R, 7)`` float64; ``(R, F, 7)``      ``[x, y, z, qx, qy, qz, qw]`` [m]
    ``q``               ``(R, dof)`` float64                   ``joint_names`` order [rad, m]
    ``success``         ``(R,)`` bool
    ``pos_err``         ``(R,)`` float64; ``(R, F)``           [m]
    ``rot_err``         ``(R,)`` float64; ``(R, F)``           [rad]
    ``base_pose``       ``(R, 7)`` float64                     floating base only: the root link's
                                                               world pose ``[x, y, z, qx, qy, qz, qw]``
    ==================  =====================================  ======================================

    The second shape is a whole-body dataset's (``F`` frames, ``batchik.frames`` in the metadata).
    In the Table, ``target`` and ``q`` are fixed-size lists (``fixed_size_list<double>[7]``,
    ``[dof]``); ``table.to_pandas()`` makes them object columns holding one array per row (pandas
    has no 2-D column type): use ``format="numpy"`` for ``(R, dof)`` arrays.
    """
    directory = Path(directory)
    partial = check_bool("partial", partial)
    format = check_choice("format", format, READ_FORMATS)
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
        table = schema.empty_table() if columns is None else pa.schema([schema.field(c) for c in columns]).empty_table()
    else:
        table = pa.concat_tables(tables) if len(tables) > 1 else tables[0]
    if format == "arrow":
        return table
    arrays = {name: column_numpy(table, name) for name in table.column_names}
    if format == "numpy":
        return arrays
    import torch

    return {name: torch.from_numpy(np.ascontiguousarray(a)) for name, a in arrays.items()}
