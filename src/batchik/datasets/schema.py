"""The Parquet schema of a dataset shard, and conversions between its columns and numpy arrays.

Columns (one row per solution; every target has at least one row):

=================  ===============================  ==============================================
``target_index``   int64                            global index of the target (0..n-1)
``solution_index`` int32                            0, 1, ... within a target, best first
``target``         fixed_size_list<float64>[7]      ``[x, y, z, qx, qy, qz, qw]`` [m], base frame
``q``              fixed_size_list<float64>[dof]    one value per joint [rad, m], ``joint_names`` order
``success``        bool                             Pinocchio float64 verdict at the recorded tolerances
``pos_err``        float64                          ``|p - p_target|`` [m]
``rot_err``        float64                          rotation angle of ``R_target^T R`` [rad]
=================  ===============================  ==============================================

Schema metadata: ``batchik.joint_names`` (JSON list), ``batchik.ee``, ``batchik.base``,
``batchik.robot``, ``batchik.urdf_sha256``, ``batchik.pos_tol`` [m], ``batchik.rot_tol`` [rad]
(JSON ``null`` for position only), ``batchik.shard``, ``batchik.settings`` (the whole JSON).
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa

from .settings import DatasetSettings, canonical_json

__all__ = ["COLUMNS", "shard_schema", "rows_table", "column_numpy"]

COLUMNS = ("target_index", "solution_index", "target", "q", "success", "pos_err", "rot_err")


def shard_schema(settings: DatasetSettings, shard: int | None = None) -> pa.Schema:
    """The schema of a shard's table, with its metadata (``shard`` None: no shard index)."""
    cfg = settings.solve
    meta = {
        "batchik.joint_names": json.dumps(list(settings.joint_names)),
        "batchik.ee": settings.ee,
        "batchik.base": settings.base,
        "batchik.robot": settings.robot,
        "batchik.urdf_sha256": settings.urdf_sha256,
        "batchik.pos_tol": json.dumps(cfg.pos_tol),
        "batchik.rot_tol": json.dumps(None if cfg.position_only else cfg.rot_tol),
        "batchik.settings": canonical_json(settings.to_json()),
    }
    if shard is not None:
        meta["batchik.shard"] = str(shard)
    return pa.schema(
        [
            pa.field("target_index", pa.int64(), nullable=False),
            pa.field("solution_index", pa.int32(), nullable=False),
            pa.field("target", pa.list_(pa.float64(), 7), nullable=False),
            pa.field("q", pa.list_(pa.float64(), settings.dof), nullable=False),
            pa.field("success", pa.bool_(), nullable=False),
            pa.field("pos_err", pa.float64(), nullable=False),
            pa.field("rot_err", pa.float64(), nullable=False),
        ],
        metadata=meta,
    )


def _fixed_list(values: np.ndarray, width: int) -> pa.FixedSizeListArray:
    flat = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=pa.float64()), width)


def rows_table(
    settings: DatasetSettings,
    target_index: np.ndarray,
    solution_index: np.ndarray,
    target: np.ndarray,
    q: np.ndarray,
    success: np.ndarray,
    pos_err: np.ndarray,
    rot_err: np.ndarray,
) -> pa.Table:
    """A table of ``R`` rows in the shard schema (without the shard index) from ``(R,)`` /
    ``(R, 7)`` / ``(R, dof)`` arrays."""
    return pa.Table.from_arrays(
        [
            pa.array(np.asarray(target_index, dtype=np.int64)),
            pa.array(np.asarray(solution_index, dtype=np.int32)),
            _fixed_list(target, 7),
            _fixed_list(q, settings.dof),
            pa.array(np.asarray(success, dtype=bool)),
            pa.array(np.asarray(pos_err, dtype=np.float64)),
            pa.array(np.asarray(rot_err, dtype=np.float64)),
        ],
        schema=shard_schema(settings),
    )


def column_numpy(table: pa.Table, name: str) -> np.ndarray:
    """A column as a (writable) numpy array: ``(R,)`` for scalars, ``(R, width)`` float64 for
    ``target`` and ``q``."""
    col = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        width = col.type.list_size
        return np.array(col.flatten().to_numpy(zero_copy_only=False)).reshape(-1, width)
    return np.array(col.to_numpy(zero_copy_only=False))
