"""Reachability maps: which poses of a voxel grid an arm reaches, and from where a task is reachable.

>>> import batchik
>>> m = batchik.reachability("panda", resolution=0.05, orientations=50, out="panda_reach")
>>> m.query(T)                      # (N, 4, 4) | (N, 7) base-frame poses -> nearest cell's verdict
>>> m.inverse(task_poses)           # base placements on the floor, best first
>>> batchik.reach.verify_reachability("panda_reach")   # shards intact, a sample re-solved

What is solved. The grid's voxel centres are the integer multiples of ``resolution`` (base frame);
the grid spans the reach sphere, and only the voxels whose centre lies inside it are solved (no
configuration reaches the others). The sphere's centre is a point of the first joint's axis (fixed
in the base) and its radius a sum over the chain of rigid distances, an upper bound of the end
frame's distance from that point for every configuration (:func:`reach_sphere`). Each solved voxel
gets ``orientations`` targets, its centre with each rotation of a fixed uniform set of SO(3) (a
super-Fibonacci spiral, :func:`orientation_set`: deterministic, the same for every voxel and every
map of that size), and every (voxel, orientation) cell is solved by :func:`batchik.solve` and
judged by Pinocchio in float64 at the recorded tolerances. Unreachable cells are the most, so the
default solve is cheap (:data:`DEFAULT_SOLVE`: 2 seeds, 20 iterations, no restarts, the compiled
per-target LM; the closed forms of UR and Panda seed it with their exact branches); ``verify``
measures what it misses against a stronger solve.

Per voxel: the reached fraction of its orientations, which orientations (``reached``), and the best
manipulability over its reached cells, Yoshikawa's ``w = sqrt(det(J J^T))`` of each cell's solution
with ``J (6, dof)`` the geometric Jacobian in ``LOCAL_WORLD_ALIGNED`` (CONVENTIONS.md; ``w`` does
not depend on the frame: moving the reference point or rotating the axes multiplies ``J`` by a
matrix of determinant 1; units mix m and rad), ``sqrt(det(J^T J))`` for an arm of fewer than 6
joints; the orientation and the ``q`` that gave it.

Storage is a dataset's (:mod:`batchik.datasets`: the same lock, atomic shards and manifest
writes, progress, engines and resume): ``DIR/_manifest.json`` (format ``batchik-reachmap``: the
settings and the finished shards) and ``DIR/data/shard-00000.parquet``, one row per solved voxel
in candidate order, columns (:func:`reach_schema`):

==================  =================================  =========================================
``target_index``    int64                              the voxel's index among the solved voxels
``voxel``           fixed_size_list<int32>[3]          grid index ``(i, j, k)``: centre = ``res * (i, j, k)``
``center``          fixed_size_list<float64>[3]        the voxel centre [m], base frame
``reached``         fixed_size_list<bool>[N]           each orientation of :func:`orientation_set`
``success``         bool                               any orientation reached
``fraction``        float64                            reached orientations / N
``manipulability``  float64                            best ``w`` over the reached cells (NaN: none)
``orientation``     int32                              the orientation of that cell (-1: none)
``q``               fixed_size_list<float64>[dof]      its solution (NaN: none), ``joint_names`` order
==================  =================================  =========================================

Every piece's solver seed derives from ``(seed, shard, piece)`` and runs on one torch thread, so a
killed run, run again, leaves byte-identical shards, whichever engine ran it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, fields, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from .checks import SEED_MAX, check_choice, check_int, check_number, check_poses
from .datasets.engines import check_engine, make_engine
from .datasets.generate import dataset_settings
from .datasets.manifest import JobManifest, manifest_format, open_job, shard_file, write_manifest, write_shard
from .datasets.piece import dataset_robot
from .datasets.progress import PROGRESS_MODES, Progress, plural
from .datasets.schema import column_numpy
from .datasets.settings import Pieces, canonical_json, piece_seeds
from .errors import DatasetError, InputError, InputTypeError
from .io import file_sha256
from .robots import Robot
from .solver.config import SolveConfig

__all__ = ["ReachMap", "ReachSettings", "ReachQuery", "Placements", "ReachVerifyReport", "RunInfo", "DEFAULT_SOLVE",
           "reachability", "reach_settings", "reach_piece", "reach_schema", "reach_sphere", "orientation_set",
           "candidate_voxels", "cell_targets", "manipulability", "settings_robot", "is_reach_map",
           "verify_reachability"]

FORMAT = "batchik-reachmap"
FORMAT_VERSION = 1

DEFAULT_SOLVE = {"seeds_per_target": 2, "max_iters": 20, "restarts": False, "engine": "compiled"}
"""The map's solve settings unless told otherwise: cheap, since most cells are out of reach (on
3,000 Panda cells inside its reach sphere, 42.5% reached, this misses 1 cell that 16 seeds with
restarts reach, at ~60x the speed)."""

MAX_GRID = 20_000_000
"""Largest grid (voxels of the box around the reach sphere) a map takes."""

MAX_ORIENTATIONS = 100_000

_PSI = 1.533751168755204288118041  # super-Fibonacci's second irrational (Alexa 2022)


# ----- geometry -------------------------------------------------------------------------------
def orientation_set(n: int) -> np.ndarray:
    """``(n, 4)`` float64 unit quaternions ``[qx, qy, qz, qw]`` (``qw >= 0``) spread uniformly
    over SO(3): the super-Fibonacci spiral of M. Alexa, "Super-Fibonacci Spirals: Fast,
    Low-Discrepancy Sampling of SO(3)" (CVPR 2022), point ``i`` with ``s = i + 1/2``:
    ``(sqrt(s/n) sin(2 pi s / sqrt 2), sqrt(s/n) cos(2 pi s / sqrt 2), sqrt(1 - s/n) sin(2 pi s / psi),
    sqrt(1 - s/n) cos(2 pi s / psi))``, ``psi = 1.5337...``. Deterministic: no seed."""
    n = check_int("orientations", n, low=1, high=MAX_ORIENTATIONS)
    s = np.arange(n, dtype=np.float64) + 0.5
    r, big_r = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    alpha, beta = 2 * np.pi * s / np.sqrt(2.0), 2 * np.pi * s / _PSI
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), big_r * np.sin(beta), big_r * np.cos(beta)], axis=1)
    return np.where(q[:, 3:] < 0, -q, q)


def _quat_matrices(q: np.ndarray) -> np.ndarray:
    """``(n, 3, 3)`` rotation matrices of unit quaternions ``(n, 4)`` ``[x, y, z, w]``."""
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def _matrix_quats(R: np.ndarray) -> np.ndarray:
    """``(n, 4)`` unit quaternions ``[x, y, z, w]`` of rotation matrices ``(n, 3, 3)``."""
    from .lie import matrix_to_quat

    return matrix_to_quat(torch.from_numpy(np.ascontiguousarray(R, dtype=np.float64))).numpy()


def reach_sphere(robot: Robot) -> tuple[np.ndarray, float]:
    """``(centre (3,), radius)`` [m] in the base frame: a sphere that holds the end frame's origin in
    every configuration (joint limits ignored, so a superset of the workspace).

    Each revolute joint turns about an axis, and any point ``p_k`` of joint ``k``'s axis is fixed
    both in the link before and in the link after it; so ``|p_{k+1} - p_k|`` is the same in every
    configuration, and ``|ee - p_1| <= sum_k |p_{k+1} - p_k| + |ee - p_n|`` with ``p_1`` (on the
    first axis) fixed in the base. The points along the axes are chosen to make the sum smallest
    (scipy), at Pinocchio's neutral configuration; a prismatic joint adds its largest travel."""
    import pinocchio as pin
    from scipy.optimize import minimize

    oracle = robot.oracle
    model = oracle.model
    data = model.createData()
    q0 = pin.neutral(model)
    pin.computeJointJacobians(model, data, q0)
    pin.updateFramePlacements(model, data)
    bMo = oracle.oMbase.inverse()
    origins, axes, travel = [], [], []
    for name in robot.chain_joint_names:
        jid = model.getJointId(name)
        J = pin.getJointJacobian(model, data, jid, pin.LOCAL_WORLD_ALIGNED).reshape(6, -1)[:, model.joints[jid].idx_v]
        M = bMo * data.oMi[jid]
        ang = bMo.rotation @ J[3:]  # (a prismatic joint's column is linear only: no angular part)
        origins.append(M.translation.copy())
        if np.linalg.norm(ang) > 1e-12:  # revolute (or continuous)
            axes.append(ang / np.linalg.norm(ang))
            travel.append(0.0)
        else:  # prismatic: its origin as the point, its whole travel added
            axes.append(np.zeros(3))
            iq = model.joints[jid].idx_q
            lo, hi = model.lowerPositionLimit[iq], model.upperPositionLimit[iq]
            travel.append(float(max(abs(lo - q0[iq]), abs(hi - q0[iq]))) if np.isfinite([lo, hi]).all() else math.inf)
    if not origins:
        raise InputError(f"robot: {robot.name} has no movable joint between {robot.base!r} and {robot.ee!r}",
                         argument="robot")
    ee = (bMo * data.oMf[oracle.ee_id]).translation.copy()
    O, A = np.array(origins), np.array(axes)
    if not np.isfinite(travel).all():
        raise InputError(f"robot: a prismatic joint of {robot.name} has no finite limits; its reach is unbounded",
                         argument="robot")

    def length(s: np.ndarray) -> float:
        P = np.vstack([O + s[:, None] * A, ee])
        return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())

    scale = float(np.linalg.norm(np.diff(np.vstack([O, ee]), axis=0), axis=1).sum()) + 1.0
    best = minimize(length, np.zeros(len(O)), method="Powell", bounds=[(-scale, scale)] * len(O),
                    options={"xtol": 1e-10, "ftol": 1e-12})
    s = best.x if best.fun <= length(np.zeros(len(O))) else np.zeros(len(O))
    centre = O[0] + s[0] * A[0]
    # Rounded up: Powell's end is a valid bound for its own points; 1e-9 m covers the rounding.
    return centre, length(s) + float(sum(travel)) + 1e-9


# ----- settings -------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReachSettings:
    """Everything that decides a map's content (the manifest's ``"settings"``; a resume must match).

    Attributes:
        robot, urdf_sha256, ee, base, joint_names, locked: the chain, as a dataset records it
            (:class:`batchik.datasets.DatasetSettings`).
        resolution: voxel edge [m]; voxel ``(i, j, k)`` is centred at ``resolution * (i, j, k)``.
        orientations: ``N``, the size of :func:`orientation_set`.
        grid_lo, grid_shape: the grid's first voxel index and its size along x, y, z.
        centre, radius: the reach sphere [m] (:func:`reach_sphere`); only voxels whose centre lies
            inside it are solved.
        voxels: how many (the rows of the map).
        shard_size, batch_size: voxels per Parquet shard, per task (one solve of
            ``batch_size * N`` targets).
        seed: the root of the solver's random draws.
        solve: the :class:`SolveConfig` of every cell.
        batchik_version: the version that wrote the map.
    """

    robot: str
    urdf_sha256: str
    ee: str
    base: str
    joint_names: tuple[str, ...]
    resolution: float
    orientations: int
    grid_lo: tuple[int, int, int]
    grid_shape: tuple[int, int, int]
    centre: tuple[float, float, float]
    radius: float
    voxels: int
    shard_size: int
    batch_size: int
    seed: int
    solve: SolveConfig
    batchik_version: str
    locked: dict[str, float] = field(default_factory=dict)

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def n_shards(self) -> int:
        return math.ceil(self.voxels / self.shard_size)

    def shard_range(self, shard: int) -> tuple[int, int]:
        start = shard * self.shard_size
        return start, min(self.voxels, start + self.shard_size)

    def pieces(self, shard: int) -> Pieces:
        return Pieces(*self.shard_range(shard), self.batch_size)

    def to_json(self) -> dict:
        d = asdict(self)
        for k in ("joint_names", "grid_lo", "grid_shape", "centre"):
            d[k] = list(d[k])
        return d

    @classmethod
    def from_json(cls, d: dict) -> ReachSettings:
        names = {f.name for f in fields(cls)}
        d = {k: v for k, v in d.items() if k in names}
        for k in ("joint_names", "grid_lo", "grid_shape", "centre"):
            d[k] = tuple(d[k])
        d["solve"] = SolveConfig(**d["solve"])
        return cls(**d)

    def differences(self, other: ReachSettings) -> list[str]:
        a, b = _flat(self.to_json()), _flat(other.to_json())
        return [f"{k}: {a.get(k)!r} != {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def settings_robot(settings: ReachSettings) -> Robot:
    """The map's robot in float64 on the CPU (cached per process, checked to be the recorded URDF)."""
    return dataset_robot(settings.robot, settings.ee, settings.base, "float64", "cpu", settings.urdf_sha256,
                         tuple(settings.locked.items()))


@lru_cache(maxsize=4)
def _candidates(resolution: float, grid_lo: tuple, grid_shape: tuple, centre: tuple, radius: float) -> np.ndarray:
    """``(V, 3)`` int64 grid indices of the voxels whose centre lies in the sphere, in C order."""
    axes = [np.arange(lo, lo + n, dtype=np.int64) for lo, n in zip(grid_lo, grid_shape)]
    idx = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = np.linalg.norm(idx * resolution - np.asarray(centre), axis=1) <= radius
    out = idx[inside]
    out.setflags(write=False)
    return out


def candidate_voxels(settings: ReachSettings) -> np.ndarray:
    """``(V, 3)`` int64 grid indices of the map's solved voxels, in row order (read-only)."""
    return _candidates(settings.resolution, tuple(settings.grid_lo), tuple(settings.grid_shape),
                       tuple(settings.centre), settings.radius)


def reach_settings(robot: str | Path | Robot, resolution: float = 0.05, orientations: int = 50, seed: int = 0, *,
                   ee: str | None = None, base: str | None = None, locked: dict[str, float] | None = None,
                   shard_size: int = 2000, batch_size: int = 200, config: SolveConfig | None = None,
                   **solve_settings) -> ReachSettings:
    """The :class:`ReachSettings` of a run (see :func:`reachability`), every argument checked."""
    resolution = check_number("resolution", resolution, low=0, strict=True)
    orientations = check_int("orientations", orientations, low=1, high=MAX_ORIENTATIONS)
    seed = check_int("seed", seed, low=0, high=SEED_MAX)
    shard_size = check_int("shard_size", shard_size, low=1)
    batch_size = min(check_int("batch_size", batch_size, low=1), shard_size)
    if config is not None and not isinstance(config, SolveConfig):
        raise InputTypeError(f"config: expected a SolveConfig, got {type(config).__name__}", argument="config")
    unknown = sorted(set(solve_settings) - set(SolveConfig.field_names()))
    if unknown:  # (a map solves full poses of one frame in free space: no target kinds, no collision)
        raise InputTypeError(f"reachability: unknown setting(s) {unknown}; SolveConfig has "
                             f"{', '.join(SolveConfig.field_names())}", argument=unknown[0])
    cfg = replace(config if config is not None else SolveConfig(), **({} if config is not None else DEFAULT_SOLVE))
    ds, _ = dataset_settings(robot, 1, ee=ee, base=base, locked=locked, dtype=torch.float64, device="cpu",
                             config=cfg, **solve_settings)
    if ds.whole_body or ds.task or ds.collision:
        raise InputError(f"robot: a reachability map takes an arm of one end frame on a fixed base, not "
                         f"{ds.robot} ({'frames ' + str(list(ds.frames)) if ds.frames else 'a floating base'})",
                         argument="robot")
    r = dataset_robot(ds.robot, ds.ee, ds.base, "float64", "cpu", ds.urdf_sha256, tuple(ds.locked.items()))
    centre, radius = reach_sphere(r)
    lo = np.floor((centre - radius) / resolution).astype(np.int64)
    hi = np.ceil((centre + radius) / resolution).astype(np.int64)
    shape = hi - lo + 1
    if int(np.prod(shape)) > MAX_GRID:
        raise InputError(f"resolution: {resolution:g} m makes a grid of {int(np.prod(shape)):,} voxels around the "
                         f"reach sphere of radius {radius:.3f} m, over the {MAX_GRID:,} a map takes; use a coarser "
                         "resolution", argument="resolution")
    voxels = len(_candidates(resolution, tuple(int(v) for v in lo), tuple(int(v) for v in shape),
                             tuple(float(v) for v in centre), float(radius)))
    from . import __version__

    return ReachSettings(
        robot=ds.robot, urdf_sha256=ds.urdf_sha256, ee=ds.ee, base=ds.base, joint_names=ds.joint_names,
        resolution=resolution, orientations=orientations, grid_lo=tuple(int(v) for v in lo),
        grid_shape=tuple(int(v) for v in shape), centre=tuple(float(v) for v in centre), radius=float(radius),
        voxels=voxels, shard_size=shard_size, batch_size=batch_size, seed=seed, solve=ds.solve,
        batchik_version=__version__, locked=dict(ds.locked),
    )


# ----- the shards -----------------------------------------------------------------------------
def reach_schema(settings: ReachSettings, shard: int | None = None) -> pa.Schema:
    """The schema of a map's shard, with its metadata (``batchik.reach.settings``, the JSON)."""
    meta = {"batchik.format": FORMAT, "batchik.joint_names": json.dumps(list(settings.joint_names)),
            "batchik.reach.settings": canonical_json(settings.to_json())}
    if shard is not None:
        meta["batchik.shard"] = str(shard)
    return pa.schema([
        pa.field("target_index", pa.int64(), nullable=False),
        pa.field("voxel", pa.list_(pa.int32(), 3), nullable=False),
        pa.field("center", pa.list_(pa.float64(), 3), nullable=False),
        pa.field("reached", pa.list_(pa.bool_(), settings.orientations), nullable=False),
        pa.field("success", pa.bool_(), nullable=False),
        pa.field("fraction", pa.float64(), nullable=False),
        pa.field("manipulability", pa.float64(), nullable=False),
        pa.field("orientation", pa.int32(), nullable=False),
        pa.field("q", pa.list_(pa.float64(), settings.dof), nullable=False),
    ], metadata=meta)


def _fixed(values: np.ndarray, width: int, kind) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(values).reshape(-1), type=kind), width)


def manipulability(robot: Robot, q: torch.Tensor) -> np.ndarray:
    """Yoshikawa's ``sqrt(det(J J^T))`` of ``q (n, dof)`` (``sqrt(det(J^T J))`` below 6 joints),
    ``J`` the robot's geometric Jacobian (float64), ``(n,)``."""
    if len(q) == 0:
        return np.zeros(0)
    J = robot.jacobian(q.double())  # (n, 6, dof)
    G = J @ J.transpose(1, 2) if J.shape[-1] >= 6 else J.transpose(1, 2) @ J
    return torch.linalg.det(G).clamp_min(0).sqrt().cpu().numpy()


def cell_targets(settings: ReachSettings, voxels: np.ndarray) -> torch.Tensor:
    """``(m * N, 4, 4)`` float64 targets of ``voxels (m, 3)``: each centre with each orientation,
    voxel-major."""
    R = _quat_matrices(orientation_set(settings.orientations))  # (N, 3, 3)
    m, n = len(voxels), len(R)
    T = np.zeros((m, n, 4, 4))
    T[:, :, :3, :3] = R
    T[:, :, :3, 3] = (voxels * settings.resolution)[:, None, :]
    T[:, :, 3, 3] = 1.0
    return torch.from_numpy(T.reshape(m * n, 4, 4))


def reach_piece(settings: ReachSettings, shard: int, piece: int) -> pa.Table:
    """The rows of piece ``piece`` of shard ``shard``: its voxels' cells solved and summarised (the
    task every engine runs; a pure function of its arguments, on one torch thread)."""
    from .solver import solve

    start, stop = settings.pieces(shard)[piece]
    vox = candidate_voxels(settings)[start:stop]
    m, n = len(vox), settings.orientations
    robot = settings_robot(settings)
    _, solver_seed = piece_seeds(settings.seed, shard, piece)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the thread count changes float reductions: one, for identical shards
    try:
        res = solve(robot, cell_targets(settings, vox), settings.solve, threads=1, generator=solver_seed)
        reached = res.success.cpu().numpy().reshape(m, n)
        q = res.q.double().reshape(m, n, -1)
        w = np.full((m, n), np.nan)
        w[reached] = manipulability(robot, q[torch.from_numpy(reached)])
    finally:
        torch.set_num_threads(threads)
    any_ = reached.any(1)
    best = np.where(any_, np.argmax(np.where(reached, w, -np.inf), axis=1), -1).astype(np.int32)
    rows = np.arange(m)
    q_best = np.where(any_[:, None], q.numpy()[rows, np.maximum(best, 0)], np.nan)
    return pa.Table.from_arrays([
        pa.array(np.arange(start, stop, dtype=np.int64)),
        _fixed(vox.astype(np.int32), 3, pa.int32()),
        _fixed(vox * settings.resolution, 3, pa.float64()),
        _fixed(reached, n, pa.bool_()),
        pa.array(any_),
        pa.array(reached.mean(1)),
        pa.array(np.where(any_, w[rows, np.maximum(best, 0)], np.nan)),
        pa.array(best),
        _fixed(q_best, settings.dof, pa.float64()),
    ], schema=reach_schema(settings))


# ----- the manifest ---------------------------------------------------------------------------
@dataclass(frozen=True)
class _Manifest(JobManifest):
    """``_manifest.json`` of a map: its settings and finished shards (each a dataset's
    :class:`~batchik.datasets.ShardRecord` plus ``reached``, the cells reached)."""

    FORMAT, FORMAT_VERSION, SETTINGS = FORMAT, FORMAT_VERSION, ReachSettings
    TOTALS = (("voxels", "rows"), ("reached_cells", "reached"))
    PREFIX, NOUN = "map", "a batchik reachability map"

    @property
    def voxels(self) -> int:
        return self.total("rows")

    @property
    def reached(self) -> int:
        return self.total("reached")


def is_reach_map(directory: str | Path) -> bool:
    """Whether ``directory`` holds a reachability map (its manifest says so)."""
    return manifest_format(directory) == FORMAT


def _intact(directory: Path, record: dict) -> bool:
    return (directory / record["file"]).is_file() and file_sha256(directory / record["file"]) == record["sha256"]


def _open(directory: Path, settings: ReachSettings):
    """The manifest to continue from and the directory's lock (None: a finished map, left as it is)."""
    return open_job(directory, _Manifest(settings), _Manifest.read, _intact, noun=_Manifest.NOUN)


# ----- the run --------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunInfo:
    """What one :func:`reachability` call did: shards written and kept, cells solved, wall time [s]."""

    shards_written: int
    shards_kept: int
    cells_written: int
    elapsed_s: float

    @property
    def cells_per_s(self) -> float:
        return self.cells_written / self.elapsed_s if self.elapsed_s > 0 else float("nan")


def reachability(robot: str | Path | Robot, resolution: float = 0.05, orientations: int = 50,
                 out: str | Path | None = None, seed: int = 0, *, ee: str | None = None, base: str | None = None,
                 locked: dict[str, float] | None = None, shard_size: int = 2000, batch_size: int = 200,
                 engine: str = "local", workers: int | None = None, address: str | None = None,
                 progress: str = "auto", config: SolveConfig | None = None, **solve_settings) -> ReachMap:
    """Build (or resume) the reachability map of ``robot`` in ``out`` and return it loaded.

    Args:
        robot: a bundled name, a URDF path or a :class:`Robot` of one end frame on a fixed base.
        resolution: voxel edge [m] (> 0).
        orientations: orientations per voxel ``N`` (>= 1), :func:`orientation_set`.
        out: the map's directory (new, empty, or this map's: run again to resume).
        seed: root of the solver's random draws.
        ee, base, locked: the chain, as in :func:`batchik.load_robot`.
        shard_size, batch_size: voxels per shard and per task.
        engine, workers, address: as :func:`batchik.generate_dataset` (``"local"``: a pool of
            ``workers`` processes, default the CPU count, 1 in this process; ``"ray"``).
        progress: ``"auto"``, ``"bar"``, ``"log"`` or ``"none"`` (counts cells).
        config, solve_settings: the cells' :class:`SolveConfig` (default :data:`DEFAULT_SOLVE` on
            SolveConfig's defaults) and fields overriding it.

    Bad input raises :class:`~batchik.errors.InputError` before anything is written; a directory of
    other settings, or being written by another run, :class:`~batchik.errors.DatasetError`.
    """
    t0 = time.perf_counter()
    check_choice("progress", progress, PROGRESS_MODES)
    check_engine(engine, workers, address)
    if out is None:
        raise InputError("out: the map's directory is needed (out=DIR)", argument="out")
    if not isinstance(out, (str, os.PathLike)):
        raise InputTypeError(f"out: expected a directory path, got {type(out).__name__}", argument="out")
    settings = reach_settings(robot, resolution, orientations, seed, ee=ee, base=base, locked=locked,
                              shard_size=shard_size, batch_size=batch_size, config=config, **solve_settings)
    directory = Path(out)
    manifest, lock = _open(directory, settings)
    kept = len(manifest.shards)
    with lock or contextlib.nullcontext():
        if lock is not None:
            write_manifest(directory, manifest)  # a run killed before its first shard still records its settings
        manifest, written, cells = _run(directory, settings, manifest, engine, workers, address, progress)
    result = ReachMap.load(directory)
    result.run = RunInfo(written, kept, cells, time.perf_counter() - t0)
    return result


def _run(directory: Path, settings: ReachSettings, manifest: _Manifest, engine, workers, address, progress):
    n = settings.orientations
    todo = [s for s in range(settings.n_shards) if s not in manifest.shards]
    tasks = (((s, p), (settings, s, p)) for s in todo for p in range(len(settings.pieces(s))))
    bar = Progress(settings.voxels * n, manifest.voxels * n, manifest.voxels, manifest.reached, mode=progress)
    waiting: dict[int, dict[int, pa.Table]] = {}
    written = cells = 0
    finished = False
    try:
        if not manifest.complete:
            with make_engine(engine, workers, address) as eng:
                for (s, p), table in eng.run(reach_piece, tasks):
                    waiting.setdefault(s, {})[p] = table
                    reached = int(np.count_nonzero(column_numpy(table, "reached")))
                    bar.update(table.num_rows * n, table.num_rows, reached)
                    if len(waiting[s]) == len(settings.pieces(s)):
                        parts = waiting.pop(s)
                        shard = pa.concat_tables([parts[i] for i in range(len(parts))])
                        shard = shard.replace_schema_metadata(reach_schema(settings, s).metadata)
                        record = write_shard(directory, s, shard)
                        entry = {**vars(record), "reached": int(np.count_nonzero(column_numpy(shard, "reached")))}
                        write_manifest(directory, manifest.with_shard(entry))
                        manifest = manifest.with_shard(entry)
                        written += 1
                        cells += shard.num_rows * n
        finished = True
    except KeyboardInterrupt:
        if not manifest.complete:
            raise
        finished = True
    finally:
        bar.close(summary=finished)
    return manifest, written, cells


# ----- reading and asking ---------------------------------------------------------------------
@dataclass(frozen=True)
class ReachQuery:
    """The map's answer for ``P`` poses (numpy arrays).

    Attributes:
        fraction: ``(P,)`` reached fraction of the nearest voxel (0 outside the solved voxels).
        reached: ``(P,)`` bool: the nearest voxel's nearest orientation was reached.
        manipulability: ``(P,)`` that voxel's best manipulability (NaN: none reached).
        voxel: ``(P, 3)`` int64 the nearest voxel's grid index.
        orientation: ``(P,)`` int64 the nearest orientation of :func:`orientation_set` (largest
            ``|<q, q_i>|``).
        mapped: ``(P,)`` bool: the nearest voxel is one the map solved (inside the reach sphere).
    """

    fraction: np.ndarray
    reached: np.ndarray
    manipulability: np.ndarray
    voxel: np.ndarray
    orientation: np.ndarray
    mapped: np.ndarray


@dataclass(frozen=True)
class Placements:
    """Base placements for a task, best first (:meth:`ReachMap.inverse`).

    Attributes:
        base_poses: ``(K, 4, 4)`` float64 the base frame in the world (the task poses' frame).
        fraction: ``(K,)`` the fraction of task poses whose nearest cell is reached from there.
        density: ``(K,)`` the mean reached fraction of the poses' voxels (the tie-break: poses deep
            inside the reached region rather than on its rim).
        reached: ``(K, P)`` bool, per task pose.
    """

    base_poses: np.ndarray
    fraction: np.ndarray
    density: np.ndarray
    reached: np.ndarray

    @property
    def best(self) -> np.ndarray:
        """``(4, 4)`` the best placement."""
        return self.base_poses[0]


class ReachMap:
    """A reachability map read from its directory (:meth:`load`); arrays over its ``V`` solved voxels.

    Attributes:
        path, settings: the directory and its :class:`ReachSettings`.
        voxels: ``(V, 3)`` int64 grid indices; ``centers`` ``(V, 3)`` [m] in the base frame.
        reached: ``(V, N)`` bool; ``fraction``, ``manipulability``: ``(V,)``; ``orientation``
            ``(V,)`` int (the best cell's, -1: none); ``q`` ``(V, dof)`` its solution.
        orientations: ``(N, 4)`` :func:`orientation_set`.
        run: what the :func:`reachability` call that returned it did (None when loaded).
    """

    def __init__(self, path: Path, settings: ReachSettings, arrays: dict[str, np.ndarray]):
        self.path, self.settings = path, settings
        self.voxels = arrays["voxel"].astype(np.int64)
        self.centers = arrays["center"]
        self.reached = arrays["reached"].astype(bool)
        self.fraction = arrays["fraction"]
        self.manipulability = arrays["manipulability"]
        self.orientation = arrays["orientation"]
        self.q = arrays["q"]
        self.orientations = orientation_set(settings.orientations)
        self.run: RunInfo | None = None
        self._index = np.full(settings.grid_shape, -1, dtype=np.int64)  # grid -> row
        if len(self.voxels):
            self._index[tuple((self.voxels - np.asarray(settings.grid_lo)).T)] = np.arange(len(self.voxels))

    def __repr__(self) -> str:
        s = self.settings
        reached = 100 * self.reached.mean() if self.reached.size else 0.0
        return (f"ReachMap({s.robot!r}, {len(self.voxels):,} voxels of {s.resolution:g} m, "
                f"{s.orientations} orientations, {reached:.1f}% of the cells reached)")

    @classmethod
    def load(cls, directory: str | Path, *, partial: bool = False) -> ReachMap:
        """Read the map in ``directory`` (every shard checked against its recorded hash);
        ``partial``: the finished shards of an unfinished map (its other voxels read as unreached)."""
        if not isinstance(directory, (str, os.PathLike)):
            raise InputTypeError(f"directory: expected a directory path, got {type(directory).__name__}",
                                 argument="directory")
        directory = Path(directory)
        manifest = _Manifest.read(directory)
        st = manifest.settings
        if not manifest.complete and not partial:
            raise DatasetError(f"map: {str(directory)!r} is unfinished ({len(manifest.shards):,}/"
                               f"{plural(st.n_shards, 'shard')}); finish it by running the same command again, "
                               "or pass partial=True")
        tables = []
        for s in sorted(manifest.shards):
            rec = manifest.shards[s]
            path = directory / rec["file"]
            if not path.is_file() or file_sha256(path) != rec["sha256"]:
                raise DatasetError(f"map: shard file {str(path)!r} is missing or altered; run batchik verify "
                                   f"{str(directory)!r}, then the same reach command again")
            tables.append(pq.read_table(path))
        table = pa.concat_tables(tables) if tables else reach_schema(st).empty_table()
        arrays = {name: column_numpy(table, name) for name in table.column_names}
        if tables:
            arrays["reached"] = np.asarray(arrays["reached"], dtype=bool).reshape(-1, st.orientations)
        else:
            arrays["reached"] = np.zeros((0, st.orientations), dtype=bool)
            arrays["voxel"], arrays["center"] = np.zeros((0, 3), np.int64), np.zeros((0, 3))
            arrays["q"] = np.zeros((0, st.dof))
        return cls(directory, st, arrays)

    def _rows(self, voxel: np.ndarray) -> np.ndarray:
        """Row of each grid index ``(P, 3)`` (-1 outside the grid or the solved voxels)."""
        rel = voxel - np.asarray(self.settings.grid_lo)
        inside = ((rel >= 0) & (rel < np.asarray(self.settings.grid_shape))).all(1)
        rows = np.full(len(voxel), -1, dtype=np.int64)
        rows[inside] = self._index[tuple(rel[inside].T)]
        return rows

    def _query(self, T: np.ndarray) -> ReachQuery:
        """:meth:`query` of checked ``(P, 4, 4)`` float64 poses."""
        voxel = np.rint(T[:, :3, 3] / self.settings.resolution).astype(np.int64)
        quat = _matrix_quats(T[:, :3, :3])
        orientation = np.argmax(np.abs(quat @ self.orientations.T), axis=1)
        rows = self._rows(voxel)
        mapped = rows >= 0
        safe = np.where(mapped, rows, 0)
        if len(self.voxels) == 0:
            zeros = np.zeros(len(T))
            return ReachQuery(zeros, zeros.astype(bool), zeros + np.nan, voxel, orientation, mapped)
        return ReachQuery(
            fraction=np.where(mapped, self.fraction[safe], 0.0),
            reached=mapped & self.reached[safe, orientation],
            manipulability=np.where(mapped, self.manipulability[safe], np.nan),
            voxel=voxel, orientation=orientation, mapped=mapped,
        )

    def query(self, poses) -> ReachQuery:
        """The map at ``poses`` ``(P, 4, 4)`` | ``(P, 7)`` ``[x, y, z, qx, qy, qz, qw]`` (base frame,
        [m]): the nearest voxel (its centre's grid index, by rounding) and the nearest orientation."""
        T = check_poses("poses", poses, dims=("P",)).cpu().numpy()
        return self._query(T)

    def floor_candidates(self, poses, *, step: float | None = None, yaws: int = 16, height: float = 0.0
                         ) -> np.ndarray:
        """``(K, 4, 4)`` base placements on the floor plane ``z = height`` of the poses' frame: a grid
        of step ``step`` [m] (default the map's resolution, made coarser to keep at most 2,500
        positions) over the poses' xy box grown by the reach radius, each with ``yaws`` angles
        ``2 pi k / yaws`` about z."""
        T = check_poses("poses", poses, dims=("P",)).cpu().numpy()
        yaws = check_int("yaws", yaws, low=1, high=3600)
        height = check_number("height", height)
        reach = self.settings.radius + float(np.linalg.norm(self.settings.centre[:2]))
        lo, hi = T[:, :2, 3].min(0) - reach, T[:, :2, 3].max(0) + reach
        step = self.settings.resolution if step is None else check_number("step", step, low=0, strict=True)
        step = max(step, float(np.sqrt(np.prod(hi - lo) / 2500)))
        xs, ys = (np.arange(a, b + step / 2, step) for a, b in zip(lo, hi))
        yaw = 2 * np.pi * np.arange(yaws) / yaws
        X, Y, A = (g.reshape(-1) for g in np.meshgrid(xs, ys, yaw, indexing="ij"))
        B = np.zeros((len(X), 4, 4))
        c, s = np.cos(A), np.sin(A)
        B[:, 0, 0], B[:, 0, 1], B[:, 1, 0], B[:, 1, 1] = c, -s, s, c
        B[:, 2, 2] = B[:, 3, 3] = 1.0
        B[:, 0, 3], B[:, 1, 3], B[:, 2, 3] = X, Y, height
        return B

    def inverse(self, poses, candidates=None, *, step: float | None = None, yaws: int = 16, height: float = 0.0,
                top: int | None = None) -> Placements:
        """Where to put the base so that the task ``poses`` ``(P, 4, 4)`` | ``(P, 7)`` (world frame)
        are reachable: each candidate placement ``wMb`` (``candidates`` ``(K, 4, 4)`` | ``(K, 7)``,
        default :meth:`floor_candidates` of ``step``, ``yaws``, ``height``) maps the poses into the
        base frame, ``wMb^-1 wMt``, and :meth:`query` judges them. Ranked by the fraction of poses
        reached, then by :attr:`Placements.density`; ``top`` keeps the best ``top``."""
        T = check_poses("poses", poses, dims=("P",)).cpu().numpy()
        if candidates is None:
            B = self.floor_candidates(T, step=step, yaws=yaws, height=height)
        else:
            B = check_poses("candidates", candidates, dims=("K",)).cpu().numpy()
        Binv = np.zeros_like(B)
        Binv[:, :3, :3] = B[:, :3, :3].transpose(0, 2, 1)
        Binv[:, :3, 3] = -np.einsum("kji,kj->ki", B[:, :3, :3], B[:, :3, 3])
        Binv[:, 3, 3] = 1.0
        P = len(T)
        reached = np.zeros((len(B), P), dtype=bool)
        density = np.zeros(len(B))
        chunk = max(1, 200_000 // P)
        for a in range(0, len(B), chunk):
            local = np.einsum("kij,pjl->kpil", Binv[a:a + chunk], T).reshape(-1, 4, 4)
            q = self._query(local)
            reached[a:a + chunk] = q.reached.reshape(-1, P)
            density[a:a + chunk] = q.fraction.reshape(-1, P).mean(1)
        fraction = reached.mean(1)
        order = np.lexsort((-density, -fraction))
        if top is not None:
            order = order[:check_int("top", top, low=1)]
        return Placements(B[order], fraction[order], density[order], reached[order])

    def slice(self, axis: str = "z", value: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The plane of voxels nearest ``axis = value`` [m] (default: the reach sphere's centre):
        ``(fraction (n_u, n_v), u (n_u,), v (n_v,), value)``, the other two axes in xyz order, NaN
        where no voxel was solved."""
        k = "xyz".index(check_choice("axis", axis, ("x", "y", "z")))
        st = self.settings
        value = st.centre[k] if value is None else check_number("value", value)
        i = int(np.clip(np.rint(value / st.resolution) - st.grid_lo[k], 0, st.grid_shape[k] - 1))
        plane = np.take(self._index, i, axis=k)
        out = np.where(plane >= 0, self.fraction[np.maximum(plane, 0)] if len(self.fraction) else 0.0, np.nan)
        others = [a for a in range(3) if a != k]
        u, v = ((st.grid_lo[a] + np.arange(st.grid_shape[a])) * st.resolution for a in others)
        return out, u, v, (st.grid_lo[k] + i) * st.resolution


# ----- verify ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReachVerifyReport:
    """The outcome of :func:`verify_reachability`.

    Attributes:
        path: the map's directory.
        n_shards, shards_checked: shards the map has, and those read and checked.
        bad_shards: ``{shard: reason}``: missing, altered (hash), unreadable, malformed, unfinished.
        voxels: rows checked.
        bad_rows: rows whose recorded summary is wrong: ``fraction``/``success`` not what
            ``reached`` says, or the best cell's ``q`` not a solution (re-judged by Pinocchio in
            float64) or its manipulability not what Pinocchio's Jacobian gives (first 100 listed;
            ``n_bad_rows`` counts all).
        sample_cells: cells re-solved independently (``seeds_per_target`` seeds, restarts, the
            default iteration budget, another generator); ``missed``: those the map says are out of
            reach that the re-solve reaches; ``unconfirmed``: reached in the map, not by the re-solve.
        max_missed: the largest ``missed / sample_cells`` accepted.
    """

    path: Path
    n_shards: int
    shards_checked: int
    bad_shards: dict[int, str]
    voxels: int
    n_bad_rows: int
    bad_rows: list[str]
    sample_cells: int
    missed: int
    unconfirmed: int
    max_missed: float

    @property
    def missed_rate(self) -> float:
        return self.missed / self.sample_cells if self.sample_cells else 0.0

    @property
    def ok(self) -> bool:
        return not self.bad_shards and self.n_bad_rows == 0 and self.missed_rate <= self.max_missed

    def lines(self) -> list[str]:
        out = [f"reachability map {self.path}: {self.shards_checked:,}/{plural(self.n_shards, 'shard')} checked, "
               f"{plural(self.voxels, 'voxel')} (best solutions re-judged by Pinocchio in float64)",
               f"  re-solved  {plural(self.sample_cells, 'cell')} independently: {self.missed:,} missed by the map "
               f"({100 * self.missed_rate:.2f}%, at most {100 * self.max_missed:g}% accepted), "
               f"{self.unconfirmed:,} reached by the map only"]
        out += [f"  BAD SHARD  {s}: {why}" for s, why in sorted(self.bad_shards.items())]
        out += [f"  BAD ROW    {why}" for why in self.bad_rows]
        if self.n_bad_rows > len(self.bad_rows):
            out.append(f"  ... {plural(self.n_bad_rows - len(self.bad_rows), 'more bad row')}")
        out.append("  OK" if self.ok else f"  FAILED: {plural(len(self.bad_shards), 'bad shard')}, "
                   f"{plural(self.n_bad_rows, 'bad row')}, {self.missed:,} missed")
        return out


def verify_reachability(directory: str | Path, *, sample: int = 200, seed: int = 0, seeds_per_target: int = 8,
                        max_missed: float = 0.02) -> ReachVerifyReport:
    """Check a map: every shard intact (hash, schema, rows in order), every row's summary consistent
    and its best solution a solution (Pinocchio float64, at the recorded tolerances); then
    ``sample`` random cells of the finished shards re-solved by an independent, stronger solve (see
    :class:`ReachVerifyReport`). Raises :class:`~batchik.errors.DatasetError` only when
    ``directory`` is not a map."""
    from .solver import solve
    from .tasks import frame_task

    sample = check_int("sample", sample, low=0)
    seed = check_int("seed", seed, low=0, high=SEED_MAX)
    seeds_per_target = check_int("seeds_per_target", seeds_per_target, low=1)
    max_missed = check_number("max_missed", max_missed, low=0, high=1)
    directory = Path(directory)
    manifest = _Manifest.read(directory)
    st = manifest.settings
    cfg = st.solve
    robot = settings_robot(st)
    oracle = robot.oracle
    bad: dict[int, str] = {}
    bad_rows: list[str] = []
    n_bad = checked = voxels = 0
    tables = []
    expected = reach_schema(st)
    cand = candidate_voxels(st)
    for s in range(st.n_shards):
        rec = manifest.shards.get(s)
        if rec is None:
            bad[s] = "not finished (missing from the manifest)"
            continue
        path = directory / rec["file"]
        if rec["file"] != shard_file(s) or not path.is_file():
            bad[s] = f"file {rec['file']} is missing"
            continue
        if file_sha256(path) != rec["sha256"]:
            bad[s] = f"file {rec['file']} was altered (SHA-256 differs from the manifest's)"
            continue
        try:
            table = pq.read_table(path)
        except (pa.ArrowException, OSError) as exc:
            bad[s] = f"file {rec['file']} is not readable Parquet: {exc}"
            continue
        a, b = st.shard_range(s)
        if not table.schema.equals(expected, check_metadata=False):
            bad[s] = f"schema {table.schema.names} is not a map's {expected.names}"
            continue
        ti = column_numpy(table, "target_index")
        if not np.array_equal(ti, np.arange(a, b)) or not np.array_equal(column_numpy(table, "voxel"), cand[a:b]):
            bad[s] = f"rows are not the voxels {a}..{b - 1} in order"
            continue
        checked += 1
        voxels += table.num_rows
        tables.append(table)
        reached = column_numpy(table, "reached").astype(bool).reshape(-1, st.orientations)
        frac, ok = column_numpy(table, "fraction"), column_numpy(table, "success")
        best, q = column_numpy(table, "orientation"), column_numpy(table, "q")
        w_rec = column_numpy(table, "manipulability")
        wrong = (frac != reached.mean(1)) | (ok != reached.any(1)) | ((best >= 0) != ok)
        has = np.nonzero(ok & (best >= 0) & (best < st.orientations))[0]
        best_reached = reached[has, best[has]]
        wrong[has[~best_reached]] = True  # the best cell must be one of the reached
        has = has[best_reached]
        if len(has):
            T = cell_targets(st, cand[a:b][has])  # (h * N, 4, 4)
            T = T.reshape(len(has), st.orientations, 4, 4)[np.arange(len(has)), best[has]]
            task = frame_task(T, pos_weight=cfg.pos_weight, rot_weight=cfg.rot_weight)
            v = oracle.judge(q[has], task, cfg.pos_tol, task.rot_tol(cfg.rot_tol), jacobian=True)
            J = v.jacobian
            G = J @ J.transpose(0, 2, 1) if J.shape[-1] >= 6 else J.transpose(0, 2, 1) @ J
            w = np.sqrt(np.maximum(np.linalg.det(G), 0))
            wrong[has] |= ~v.success | ~np.isclose(w, w_rec[has], rtol=1e-6, atol=1e-9)
        for r in np.nonzero(wrong)[0]:
            n_bad += 1
            if len(bad_rows) < 100:
                bad_rows.append(f"shard {s}, voxel {a + r} {cand[a + r].tolist()}: its fraction, success or best "
                                "solution is not what the cells and Pinocchio say")
    missed = unconfirmed = n_sample = 0
    if tables and sample:
        table = pa.concat_tables(tables)
        ti = column_numpy(table, "target_index")
        reached = column_numpy(table, "reached").astype(bool).reshape(-1, st.orientations)
        rng = np.random.default_rng(seed)
        cells = rng.choice(len(ti) * st.orientations, size=min(sample, len(ti) * st.orientations), replace=False)
        row, o = np.divmod(cells, st.orientations)
        T = cell_targets(st, cand[ti[row]]).reshape(len(row), st.orientations, 4, 4)[np.arange(len(row)), o]
        res = solve(robot, T, replace(cfg, seeds_per_target=seeds_per_target, restarts=True,
                                      max_iters=SolveConfig().max_iters, engine="auto"),
                    generator=seed + 1)
        again = res.success.cpu().numpy()
        mine = reached[row, o]
        n_sample = len(row)
        missed, unconfirmed = int((again & ~mine).sum()), int((mine & ~again).sum())
    return ReachVerifyReport(directory, st.n_shards, checked, bad, voxels, n_bad, bad_rows, n_sample, missed,
                             unconfirmed, float(max_missed))


