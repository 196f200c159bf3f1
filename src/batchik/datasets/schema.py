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

A whole-body dataset (a robot of several end frames, or a floating base; ``settings.frames``) has
``F`` frames per row, in ``batchik.frames`` order, and for a floating base one more column:

=================  ===============================================  ================================
``target``         fixed_size_list<fixed_size_list<float64>[7]>[F]  ``(F, 7)`` every frame's pose,
                                                                    world frame when floating
``pos_err``        fixed_size_list<float64>[F]                      per frame [m]
``rot_err``        fixed_size_list<float64>[F]                      per frame [rad]
``base_pose``      fixed_size_list<float64>[7]                      floating base only: the root
                                                                    link's world pose ``[x, y, z,
                                                                    qx, qy, qz, qw]`` (``qw >= 0``)
=================  ===============================================  ================================

A dataset of per-row worlds from a file of worlds (``settings.collision["worlds"]["file"]``) has
one more column, last: ``world_index`` int64, the row's world in the file (see
:mod:`batchik.datasets.worlds`).

``success`` then means every frame within its tolerances (and the joints within their limits).
Its metadata adds ``batchik.frames`` (JSON list) and ``batchik.floating_base`` (JSON bool);
``batchik.ee`` is the first frame. A single-frame dataset's schema and metadata are unchanged.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa

from .settings import DatasetSettings, canonical_json

__all__ = ["COLUMNS", "BASE_POSE", "WORLD_INDEX", "dataset_columns", "has_world_index", "shard_schema", "rows_table",
           "column_numpy"]

COLUMNS = ("target_index", "solution_index", "target", "q", "success", "pos_err", "rot_err")
"""The columns of every dataset (a floating base adds :data:`BASE_POSE` after them)."""
BASE_POSE = "base_pose"
WORLD_INDEX = "world_index"


def has_world_index(settings: DatasetSettings) -> bool:
    """Whether the rows of ``settings`` name their world in a file of worlds (a ``world_index``)."""
    return "file" in (settings.collision.get("worlds") or {})


def dataset_columns(settings: DatasetSettings) -> tuple[str, ...]:
    """The columns of a dataset of ``settings``, in order."""
    return COLUMNS + ((BASE_POSE,) if settings.floating_base else ()) + (
        (WORLD_INDEX,) if has_world_index(settings) else ())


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
    if settings.whole_body:
        meta["batchik.frames"] = json.dumps(list(settings.frames))
        meta["batchik.floating_base"] = json.dumps(bool(settings.floating_base))
    if shard is not None:
        meta["batchik.shard"] = str(shard)
    F = settings.n_frames
    pose = pa.list_(pa.float64(), 7)
    fields = [
        pa.field("target_index", pa.int64(), nullable=False),
        pa.field("solution_index", pa.int32(), nullable=False),
        pa.field("target", pa.list_(pose, F) if settings.whole_body else pose, nullable=False),
        pa.field("q", pa.list_(pa.float64(), settings.dof), nullable=False),
        pa.field("success", pa.bool_(), nullable=False),
    ]
    for name in ("pos_err", "rot_err"):
        fields.append(pa.field(name, pa.list_(pa.float64(), F) if settings.whole_body else pa.float64(),
                               nullable=False))
    if settings.floating_base:
        fields.append(pa.field(BASE_POSE, pose, nullable=False))
    if has_world_index(settings):
        fields.append(pa.field(WORLD_INDEX, pa.int64(), nullable=False))
    return pa.schema(fields, metadata=meta)


def _fixed_list(values: np.ndarray, *widths: int) -> pa.FixedSizeListArray:
    """``values (R, *widths)`` as nested fixed-size lists of float64 (the last width innermost)."""
    arr = pa.array(np.ascontiguousarray(values, dtype=np.float64).reshape(-1), type=pa.float64())
    for w in reversed(widths):
        arr = pa.FixedSizeListArray.from_arrays(arr, w)
    return arr


def _per_row(settings: DatasetSettings, values: np.ndarray, *widths: int):
    """A per-row column: nested lists (``(R, F, *widths)``) in a whole-body dataset, else as it is."""
    if settings.whole_body:
        return _fixed_list(values, settings.n_frames, *widths)
    return _fixed_list(values, *widths) if widths else pa.array(np.asarray(values, dtype=np.float64))


def rows_table(
    settings: DatasetSettings,
    target_index: np.ndarray,
    solution_index: np.ndarray,
    target: np.ndarray,
    q: np.ndarray,
    success: np.ndarray,
    pos_err: np.ndarray,
    rot_err: np.ndarray,
    base_pose: np.ndarray | None = None,
    world_index: np.ndarray | None = None,
) -> pa.Table:
    """A table of ``R`` rows in the shard schema (without the shard index) from ``(R,)`` /
    ``(R, 7)`` / ``(R, dof)`` arrays; in a whole-body dataset ``target (R, F, 7)``, ``pos_err``
    and ``rot_err (R, F)``, and for a floating base ``base_pose (R, 7)``."""
    if settings.floating_base != (base_pose is not None):
        raise ValueError("rows_table: base_pose is given exactly for a floating base")
    if has_world_index(settings) != (world_index is not None):
        raise ValueError("rows_table: world_index is given exactly for a file of worlds")
    columns = [
        pa.array(np.asarray(target_index, dtype=np.int64)),
        pa.array(np.asarray(solution_index, dtype=np.int32)),
        _per_row(settings, target, 7),
        _fixed_list(q, settings.dof),
        pa.array(np.asarray(success, dtype=bool)),
        _per_row(settings, pos_err),
        _per_row(settings, rot_err),
    ]
    if base_pose is not None:
        columns.append(_fixed_list(base_pose, 7))
    if world_index is not None:
        columns.append(pa.array(np.asarray(world_index, dtype=np.int64)))
    return pa.Table.from_arrays(columns, schema=shard_schema(settings))


def column_numpy(table: pa.Table, name: str) -> np.ndarray:
    """A column as a (writable) numpy array: ``(R,)`` for scalars, ``(R, width)`` float64 for
    ``target``, ``q`` and ``base_pose``; nested lists keep every dimension (a whole-body
    dataset's ``target (R, F, 7)``, ``pos_err`` and ``rot_err (R, F)``)."""
    col = table.column(name).combine_chunks()
    widths = []
    while pa.types.is_fixed_size_list(col.type):
        widths.append(col.type.list_size)
        col = col.flatten()
    values = np.array(col.to_numpy(zero_copy_only=False))
    return values.reshape(-1, *widths) if widths else values
