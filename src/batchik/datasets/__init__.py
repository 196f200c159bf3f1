"""IK datasets at scale: sharded Parquet files with a manifest, resumable, verified, on local or Ray workers.

>>> import batchik
>>> info = batchik.generate_dataset("panda", 200_000, "panda_ds")    # Parquet shards + _manifest.json
>>> report = batchik.verify_dataset("panda_ds")                      # every row re-judged in float64
>>> table = batchik.read_dataset("panda_ds")                         # pyarrow.Table, target order
>>> arrays = batchik.read_dataset("panda_ds", format="numpy")        # {"q": (N, dof), "target": (N, 7), ...}

Modules: ``settings`` (what decides the content, how it is cut into shards and pieces), ``schema``
(columns and metadata), ``piece`` (the task: draw, solve, rows), ``manifest`` (atomic files, the
record of finished shards), ``engines`` (inline, process pool, Ray), ``progress``, ``generate``
(the driver and resume), ``worlds`` (per-row worlds: a file of worlds, a sampler), ``verify``, ``read``.

The settings are one object: ``generate_dataset("panda", dataset_settings("panda", 10_000,
shard_size=1_000), "panda_ds", workers=8)``; the keyword call builds the same one.

Whole-body robots (several end frames, a floating base: ``"talos"``, ``"baxter"``) make datasets
whose ``target`` is ``(F, 7)`` per row, with per-frame errors and, for a floating base, a
``base_pose`` column (see :mod:`batchik.datasets.schema`).
"""

from .engines import ENGINES, ClusterError, make_engine
from .generate import DatasetInfo, DatasetPlan, dataset_settings, generate_dataset
from .manifest import Manifest, ShardRecord, read_manifest
from .read import read_dataset
from .schema import COLUMNS, column_numpy, dataset_columns, shard_schema
from .settings import DatasetSettings
from .verify import RowFailure, VerifyReport, verify_dataset

__all__ = [
    "COLUMNS",
    "ENGINES",
    "ClusterError",
    "DatasetInfo",
    "DatasetPlan",
    "DatasetSettings",
    "Manifest",
    "RowFailure",
    "ShardRecord",
    "VerifyReport",
    "column_numpy",
    "dataset_columns",
    "dataset_settings",
    "generate_dataset",
    "make_engine",
    "read_dataset",
    "read_manifest",
    "shard_schema",
    "verify_dataset",
]
