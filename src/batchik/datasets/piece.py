"""One piece of a dataset: draw (or take) its targets, solve them, return its rows.

``solve_piece`` is the task every engine runs (inline, in a local process pool, or as a Ray task):
a pure function of its arguments, bit-identical wherever it runs on the same kind of device. Torch
runs it on one intra-op thread, because the thread count changes the order of float reductions
(and Ray workers run single-threaded anyway).
"""

from __future__ import annotations

import contextlib
import functools
import warnings

import numpy as np
import pyarrow as pa
import torch

from ..errors import DatasetError, PrecisionWarning
from ..lie import matrix_to_pose7, pose7_to_matrix
from ..robots import Robot, load_robot
from ..solve import solve
from ..solve.distinct import distinct_solutions
from ..tasks import kind_arguments
from .schema import rows_table
from .settings import DatasetSettings, piece_seeds, sha256_text

__all__ = ["solve_piece", "dataset_robot"]


@functools.lru_cache(maxsize=4)
def dataset_robot(
    robot: str, ee: str, base: str, dtype: str, device: str, urdf_sha256: str, locked: tuple = ()
) -> Robot:
    """The robot of a dataset (cached per process), checked to be the URDF the dataset was made with;
    ``locked``: ``((name, value), ...)`` its locked joints."""
    r = load_robot(robot, ee=ee, base=base, dtype=getattr(torch, dtype), device=device, locked=dict(locked) or None)
    if sha256_text(r.urdf_xml) != urdf_sha256:
        raise DatasetError(
            f"robot: the URDF of {robot!r} here (sha256 {sha256_text(r.urdf_xml)[:12]}...) is not the one "
            f"the dataset was made with (sha256 {urdf_sha256[:12]}...)"
        )
    return r


@contextlib.contextmanager
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def solve_piece(settings: DatasetSettings, shard: int, piece: int, targets: np.ndarray | None = None) -> pa.Table:
    """Rows of piece ``piece`` of shard ``shard`` (see :meth:`DatasetSettings.pieces`).

    Args:
        settings: the dataset's settings.
        shard, piece: which piece; its randomness derives from ``(settings.seed, shard, piece)``.
        targets: ``(m, 7)`` float64 ``[x, y, z, qx, qy, qz, qw]`` poses of the piece's targets, or
            None to draw them: FK (float64) of configurations uniform in the joint limits.

    Returns:
        A ``pyarrow.Table`` in the shard schema, targets in order, best solution first.
    """
    start, stop = settings.pieces(shard)[piece]
    m = stop - start
    robot = dataset_robot(
        settings.robot, settings.ee, settings.base, settings.dtype, settings.device, settings.urdf_sha256,
        tuple(settings.locked.items()),
    )
    target_seed, solver_seed = piece_seeds(settings.seed, shard, piece)
    with _one_thread():
        if targets is None:
            robot64 = dataset_robot(
                settings.robot, settings.ee, settings.base, "float64", settings.device, settings.urdf_sha256,
                tuple(settings.locked.items()),
            )
            pose7 = matrix_to_pose7(robot64.fk(robot64.sample(m, generator=target_seed)))
        else:
            # a copy: the arrays Ray hands over are read-only
            pose7 = torch.tensor(np.asarray(targets, dtype=np.float64), device=robot.device)
        if pose7.shape != (m, 7):
            raise DatasetError(
                f"targets: piece {piece} of shard {shard} needs ({m}, 7) poses, got {tuple(pose7.shape)}"
            )
        poses = pose7_to_matrix(pose7)  # (m, 4, 4) float64, exactly the stored targets
        with warnings.catch_warnings():  # generate_dataset has warned once already
            warnings.simplefilter("ignore", PrecisionWarning)
            res = solve(robot, poses, settings.solve, generator=solver_seed, **kind_arguments(settings.task))
        pose7_np = pose7.cpu().numpy()
        if settings.solutions == "best":
            return rows_table(
                settings,
                target_index=np.arange(start, stop),
                solution_index=np.zeros(m, dtype=np.int32),
                target=pose7_np,
                q=res.q.double().cpu().numpy(),
                success=res.success.cpu().numpy(),
                pos_err=res.pos_err.cpu().numpy(),
                rot_err=res.rot_err.cpu().numpy(),
            )
        sols = distinct_solutions(robot, poses, res, tol=settings.distinct_tol)
        return rows_table(
            settings,
            target_index=start + sols.target_index,
            solution_index=sols.solution_index,
            target=pose7_np[sols.target_index],
            q=sols.q,
            success=sols.success,
            pos_err=sols.pos_err,
            rot_err=sols.rot_err,
        )
