"""Retargeting at dataset scale: many clips retargeted into resumable, verified Parquet shards.

>>> from batchik.datasets.retarget import retarget_dataset, verify_retarget, read_retarget
>>> run = retarget_dataset("g1", "library:1000x300", "g1_motions", workers=2)   # run again to resume
>>> verify_retarget("g1_motions").ok                  # hashes, rows, limits, a sample re-judged
>>> frames, metrics = read_retarget("g1_motions")     # pyarrow tables: a row per frame, per clip

The clips (:func:`clip_source`): shipped names (``walk``...), ``.npz`` / ``.bvh`` files, a folder of
them (its ``*.npz`` and ``*.bvh``, by name), in-memory :class:`~batchik.motion.Motion` objects, or
the generated library ``"library:N"``, ``"library:NxT"`` or ``"library:NxT:SEED"`` (N clips of T
frames, default 300, library seed default 0: :func:`batchik.motion.synthetic_library`). Clip ``i``
goes to shard ``i // clips_per_shard``; a shard is one task (one :func:`batchik.retarget` call over
its clips, on one torch thread, its solves' generator drawn from ``(seed, shard)``), so a killed run
run again, on any engine, leaves byte-identical files.

Layout (the datasets', :mod:`batchik.datasets`: lock, atomic writes, progress, engines, resume):

* ``DIR/_manifest.json``: format ``batchik-retarget``, the settings (robot and its URDF's SHA-256,
  the mapping's content, the clip list or library spec, every retarget setting) and the finished
  shards with the SHA-256 of both their files. A resume with other settings is refused.
* ``DIR/data/shard-NNNNN.parquet``: one row per frame, clip by clip, columns ``clip_index`` (int64,
  the clip's place in the source), ``clip`` (its name), ``frame`` (int32), ``q`` ``[dof]``
  (``batchik.joint_names`` order), ``base_pose`` ``[x, y, z, qx, qy, qz, qw]``, ``contact``
  ``[K]`` (a foot held on the floor, ``batchik.contact_frames`` order), ``success`` (Pinocchio's
  float64 verdict on every task), ``pos_err`` ``[F]`` [m] (``batchik.frames`` order: the feet, then
  the position tasks), ``target_feet`` ``[K][7]`` and ``target_positions`` ``[P][3]`` (what was
  asked: what ``verify`` re-judges). Metadata also ``batchik.fps``, ``batchik.keypoints``.
* ``DIR/metrics/shard-NNNNN.parquet``: one row per clip, ``clip_index``, ``clip`` and every metric of
  :func:`batchik.retarget` as a column (``frames``, ``success_rate``, ``foot_sliding_max`` /
  ``_mean`` [m per frame], ``floor_penetration_max`` [m], ``limit_violations``,
  ``velocity_violations``, ``jitter`` [rad/s^2]; ``tracking_error`` ``[P]`` [m], one per keypoint in
  ``batchik.keypoints`` order).
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import json
import math
import numbers
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from ..checks import SEED_MAX, check_choice, check_int
from ..errors import DatasetError, InputError, InputTypeError, StorageError
from ..io import file_sha256
from .engines import check_engine, make_engine
from .manifest import JobManifest, atomic_write, manifest_format, open_job, shard_file, write_manifest
from .progress import PROGRESS_MODES, Progress, plural
from .schema import column_numpy
from .settings import canonical_json, piece_seeds, sha256_text

__all__ = ["RetargetSettings", "RetargetRun", "RetargetVerifyReport", "retarget_dataset", "retarget_settings",
           "retarget_shard", "clip_source", "parse_library", "verify_retarget", "read_retarget", "is_retarget_dataset",
           "summary", "FORMAT", "METRICS"]

FORMAT = "batchik-retarget"
FORMAT_VERSION = 1
METRICS = "metrics"
"""The folder of the per-clip metrics shards."""
LIBRARY = "library:"


# ----- the clips ------------------------------------------------------------------------------------------------
def parse_library(spec: str) -> dict | None:
    """``{"n", "frames", "seed", "fps"}`` of ``"library:N[xT][:SEED]"``; None when ``spec`` is not a
    library spec."""
    if not isinstance(spec, str) or not spec.startswith(LIBRARY):
        return None
    body = spec[len(LIBRARY):]
    size, _, seed = body.partition(":")
    n, _, frames = size.partition("x")
    try:
        out = {"n": int(n), "frames": int(frames) if frames else 300, "seed": int(seed) if seed else 0, "fps": 30.0}
    except ValueError:
        raise InputError(f"clips: {spec!r} is not a library spec; expected library:N, library:NxT or "
                         "library:NxT:SEED (N clips of T frames)", argument="clips") from None
    if out["n"] < 1 or out["frames"] < 2 or not 0 <= out["seed"] <= 2**63 - 1:
        raise InputError(f"clips: {spec!r}: expected N >= 1 clips of T >= 2 frames and a seed >= 0",
                         argument="clips")
    return out


def _motion_sha(m) -> str:
    parts = [m.positions.tobytes(), json.dumps([m.joint_names, m.fps, m.parents]).encode()]
    if m.orientations is not None:
        parts.append(m.orientations.tobytes())
    return sha256_text(b"".join(parts))


def clip_source(clips) -> tuple[dict, list]:
    """The recorded form of a clip source and the in-memory clips it names (see the module docstring):
    ``({"library": spec} | {"list": [entry, ...]}, motions)``; an entry is ``{"name"}`` (shipped),
    ``{"file", "sha256"}`` or ``{"motion", "sha256"}`` (in memory, ``motions[k]`` in entry order)."""
    from ..motion import CLIPS, Motion

    if isinstance(clips, str) and clips.startswith(LIBRARY):
        return {"library": parse_library(clips)}, []
    items = list(clips) if isinstance(clips, (list, tuple)) else [clips]
    if not items:
        raise InputError("clips: expected at least one clip", argument="clips")
    entries, motions = [], []
    for item in items:
        if isinstance(item, Motion):
            entries.append({"motion": item.name, "sha256": _motion_sha(item)})
            motions.append(item)
            continue
        if not isinstance(item, (str, os.PathLike)):
            raise InputTypeError(f"clips: expected clip names, files, a folder, a library spec or Motion objects, "
                                 f"got {type(item).__name__}", argument="clips")
        if isinstance(item, str) and item.startswith(LIBRARY):
            if len(items) > 1:
                raise InputError(f"clips: a library spec ({item!r}) is the whole source; give it alone",
                                 argument="clips")
            return {"library": parse_library(item)}, []
        if isinstance(item, str) and item in CLIPS:
            entries.append({"name": item})
            continue
        path = Path(item)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in (".npz", ".bvh"))
            if not files:
                raise InputError(f"clips: the folder {str(path)!r} holds no .npz or .bvh file", argument="clips")
        elif path.is_file():
            files = [path]
        else:
            raise InputError(f"clips: {str(item)!r} is no shipped clip ({', '.join(CLIPS)}), file, folder or "
                             "library spec (library:NxT)", argument="clips")
        for f in files:
            if f.suffix.lower() not in (".npz", ".bvh"):
                raise InputError(f"clips: expected .npz or .bvh files, got {f.name!r}", argument="clips")
            entries.append({"file": str(f.resolve()), "sha256": file_sha256(f)})
    return {"list": entries}, motions


def _n_clips(source: dict) -> int:
    return source["library"]["n"] if "library" in source else len(source["list"])


def _load_clip(source: dict, index: int, motions: dict):
    """Clip ``index`` of a recorded source (``motions``: the in-memory clips by index)."""
    from ..motion import library_clip, load_motion

    if "library" in source:
        lib = source["library"]
        return library_clip(index, lib["frames"], lib["seed"], lib["fps"])
    entry = source["list"][index]
    if "name" in entry:
        return load_motion(entry["name"])
    if "file" in entry:
        path = Path(entry["file"])
        if not path.is_file() or file_sha256(path) != entry["sha256"]:
            raise DatasetError(f"clips: {str(path)!r} is missing or not the file this dataset was started with "
                               "(its SHA-256 differs)")
        return load_motion(path)
    m = motions.get(index)
    if m is None or _motion_sha(m) != entry["sha256"]:
        raise DatasetError(f"clips: in-memory clip {index} ({entry['motion']!r}) is not given again as it was "
                           "(pass the same Motion objects to resume)")
    return m


# ----- settings -------------------------------------------------------------------------------------------------
def _mapping_json(mapping) -> dict:
    d = asdict(mapping)
    d["feet"], d["frames"] = list(d["feet"]), list(d["frames"])
    return d


def _mapping_from_json(d: dict):
    from ..retargeting import FootMap, FrameMap, Mapping

    return Mapping(**{**d, "feet": tuple(FootMap(**f) for f in d["feet"]),
                      "frames": tuple(FrameMap(**f) for f in d["frames"])})


@dataclass(frozen=True)
class RetargetSettings:
    """Everything that decides a retargeting dataset's content (the manifest's ``"settings"``).

    Attributes:
        robot, urdf_sha256: the bundled name or URDF path workers load, and its text's SHA-256.
        dtype: the solver's, ``"float64"`` or ``"float32"``.
        mapping: the :class:`~batchik.retargeting.Mapping`'s content (its fields, as JSON).
        clips: the source, ``{"library": {"n", "frames", "seed", "fps"}}`` or ``{"list": [...]}``
            (:func:`clip_source`); n_clips: how many.
        clips_per_shard: clips per shard (one task, one batched retarget).
        seed: the root of the solves' generators (shard ``s``'s from ``(seed, s)``).
        retarget: the keyword settings passed on to :func:`batchik.retarget` (solve settings).
        joint_names, frames, contact_frames, keypoints: the columns' names (``q``, ``pos_err``,
            ``contact``, ``target_positions``).
        batchik_version: the version that wrote it.
    """

    robot: str
    urdf_sha256: str
    dtype: str
    mapping: dict
    clips: dict
    n_clips: int
    clips_per_shard: int
    seed: int
    retarget: dict
    joint_names: tuple[str, ...]
    frames: tuple[str, ...]
    contact_frames: tuple[str, ...]
    keypoints: tuple[str, ...]
    batchik_version: str

    @property
    def n_shards(self) -> int:
        return math.ceil(self.n_clips / self.clips_per_shard)

    def shard_range(self, shard: int) -> tuple[int, int]:
        a = shard * self.clips_per_shard
        return a, min(self.n_clips, a + self.clips_per_shard)

    def to_json(self) -> dict:
        d = asdict(self)
        for k in ("joint_names", "frames", "contact_frames", "keypoints"):
            d[k] = list(d[k])
        return json.loads(json.dumps(d))  # (tuples inside the clip list and mapping as lists)

    @classmethod
    def from_json(cls, d: dict) -> RetargetSettings:
        names = {f.name for f in fields(cls)}
        d = {k: v for k, v in d.items() if k in names}
        for k in ("joint_names", "frames", "contact_frames", "keypoints"):
            d[k] = tuple(d[k])
        return cls(**d)

    def differences(self, other: RetargetSettings) -> list[str]:
        a, b = _flat(self.to_json()), _flat(other.to_json())
        return [f"{k}: {_short(a.get(k))} != {_short(b.get(k))}" for k in sorted(set(a) | set(b))
                if a.get(k) != b.get(k)]


def _short(v) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def _retarget_keywords() -> set[str]:
    """What :func:`batchik.retarget` takes beyond its own arguments: solve settings and its options."""
    from ..retargeting import retarget
    from ..solver.config import SolveConfig

    own = {n for n, p in inspect.signature(retarget).parameters.items() if p.kind is p.KEYWORD_ONLY}
    return (own - {"dtype", "device", "generator"}) | set(SolveConfig.field_names())


def _robot_source(robot) -> str:
    from ..robots import Robot

    if isinstance(robot, Robot):
        if robot.urdf_path is None:
            raise InputError(f"robot: {robot.name} was built from a string; a dataset's workers load it by name or "
                             "file: pass a bundled name or a URDF path", argument="robot")
        from ..registry import bundled_names

        return robot.name if robot.name in bundled_names() else str(Path(robot.urdf_path).resolve())
    if isinstance(robot, os.PathLike) or (isinstance(robot, str) and Path(robot).suffix and Path(robot).is_file()):
        return str(Path(robot).resolve())
    if not isinstance(robot, str):
        raise InputTypeError(f"robot: expected a bundled robot name, a URDF path or a Robot, got "
                             f"{type(robot).__name__}", argument="robot")
    return robot


@functools.lru_cache(maxsize=4)
def _load_job_robot(robot: str, frames: tuple[str, ...], dtype: str):
    from ..loading import load_robot

    return load_robot(robot, list(frames), floating_base=True, dtype=getattr(torch, dtype))


def _job_robot(robot: str, frames: tuple[str, ...], dtype: str, urdf_sha256: str | None = None):
    """The floating-base robot of a job (one per process and job), checked to be the recorded URDF."""
    r = _load_job_robot(robot, frames, dtype)
    if urdf_sha256 is not None and sha256_text(r.urdf_xml) != urdf_sha256:
        raise DatasetError(f"robot: the URDF of {robot!r} here (sha256 {sha256_text(r.urdf_xml)[:12]}...) is not "
                           f"the one the dataset was made with (sha256 {urdf_sha256[:12]}...)")
    return r


def retarget_settings(robot, clips, *, mapping=None, clips_per_shard: int = 10, seed: int = 0,
                      dtype: torch.dtype | str = torch.float64, **options) -> tuple[RetargetSettings, list]:
    """The :class:`RetargetSettings` of a job, checked, and the in-memory clips of its source."""
    from .. import __version__
    from ..retargeting import MAPPINGS, load_mapping

    clips_per_shard = check_int("clips_per_shard", clips_per_shard, low=1)
    seed = check_int("seed", seed, low=0, high=SEED_MAX)
    dtype_name = dtype if isinstance(dtype, str) else str(dtype).removeprefix("torch.")
    check_choice("dtype", dtype_name, ("float64", "float32"))
    known = _retarget_keywords()
    unknown = sorted(set(options) - known)
    if unknown:
        raise InputTypeError(f"{unknown[0]}: not a setting of batchik.retarget (unknown: {unknown}); it takes "
                             f"{', '.join(sorted(known))}", argument=unknown[0])
    for k, v in options.items():
        try:
            json.dumps(v, allow_nan=False)
        except (TypeError, ValueError):
            raise InputTypeError(f"{k}: a dataset records its settings as JSON; expected a number, string, bool or "
                                 f"a list of them, got {type(v).__name__}", argument=k) from None
    source_robot = _robot_source(robot)
    if mapping is None:
        name = source_robot if source_robot in MAPPINGS else getattr(robot, "name", None)
        if name not in MAPPINGS:
            raise InputError(f"mapping: {source_robot} has no shipped mapping ({', '.join(MAPPINGS)}); give one",
                             argument="mapping")
        mapping = name
    mapping = load_mapping(mapping)
    source, motions = clip_source(clips)
    frames = tuple(f.frame for f in mapping.feet) + tuple(f.frame for f in mapping.tasks)
    r = _job_robot(source_robot, frames, dtype_name)
    return RetargetSettings(
        robot=source_robot, urdf_sha256=sha256_text(r.urdf_xml), dtype=dtype_name, mapping=_mapping_json(mapping),
        clips=source, n_clips=_n_clips(source), clips_per_shard=clips_per_shard, seed=seed,
        retarget=dict(sorted(options.items())), joint_names=tuple(r.joint_names), frames=frames,
        contact_frames=tuple(f.frame for f in mapping.feet), keypoints=tuple(f.keypoint for f in mapping.tasks),
        batchik_version=__version__,
    ), motions


# ----- one shard ------------------------------------------------------------------------------------------------
def _fixed(values: np.ndarray, width: int, kind) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(values).reshape(-1), type=kind), width)


def _metadata(settings: RetargetSettings, shard: int, fps: float) -> dict:
    # every value JSON (as RetargetResult.save writes them): a reader decodes them all alike
    return {"batchik.format": json.dumps(FORMAT), "batchik.joint_names": json.dumps(list(settings.joint_names)),
            "batchik.contact_frames": json.dumps(list(settings.contact_frames)),
            "batchik.frames": json.dumps(list(settings.frames)),
            "batchik.keypoints": json.dumps(list(settings.keypoints)),
            "batchik.fps": json.dumps(fps), "batchik.shard": str(shard),
            "batchik.retarget.settings": canonical_json(settings.to_json())}


def frame_schema(settings: RetargetSettings) -> pa.Schema:
    """The columns of a frames shard (without its metadata)."""
    f64 = pa.float64()
    K, F, P = len(settings.contact_frames), len(settings.frames), len(settings.keypoints)
    return pa.schema([
        pa.field("clip_index", pa.int64(), nullable=False), pa.field("clip", pa.string(), nullable=False),
        pa.field("frame", pa.int32(), nullable=False),
        pa.field("q", pa.list_(f64, len(settings.joint_names)), nullable=False),
        pa.field("base_pose", pa.list_(f64, 7), nullable=False),
        pa.field("contact", pa.list_(pa.bool_(), K), nullable=False),
        pa.field("success", pa.bool_(), nullable=False),
        pa.field("pos_err", pa.list_(f64, F), nullable=False),
        pa.field("target_feet", pa.list_(pa.list_(f64, 7), K), nullable=False),
        pa.field("target_positions", pa.list_(pa.list_(f64, 3), P), nullable=False),
    ])


def _nested(values: np.ndarray, inner: int, outer: int) -> pa.FixedSizeListArray:
    flat = _fixed(values, inner, pa.float64())
    return pa.FixedSizeListArray.from_arrays(flat, outer)


def _metrics_table(metrics: list[dict], clip_index: np.ndarray, settings: RetargetSettings) -> pa.Table:
    """One row per clip: every metric of :func:`batchik.retarget` as a column (a dict of per-keypoint
    values as a list column in ``settings.keypoints`` order)."""
    cols = {"clip_index": pa.array(clip_index, pa.int64()), "clip": pa.array([m["clip"] for m in metrics])}
    for key, first in metrics[0].items():
        if key == "clip":
            continue
        values = [m[key] for m in metrics]
        if isinstance(first, dict):
            names = list(first)
            cols[key] = _fixed(np.array([[v[n] for n in names] for v in values], dtype=np.float64), len(names),
                               pa.float64())
        elif isinstance(first, (numbers.Number, np.bool_)):  # the column's type: numpy's of every clip's value
            kind = np.asarray(values).dtype.kind
            cols[key] = pa.array(values, {"b": pa.bool_(), "i": pa.int64(), "u": pa.int64()}.get(kind, pa.float64()))
        else:
            cols[key] = pa.array([json.dumps(v) for v in values])
    return pa.table(cols)


def _pose7(M: np.ndarray) -> np.ndarray:
    """``(..., 7)`` of ``(..., 4, 4)`` homogeneous matrices (NaN kept)."""
    from scipy.spatial.transform import Rotation

    flat = M.reshape(-1, 4, 4)
    out = np.full((len(flat), 7), np.nan)
    ok = np.isfinite(flat).all(axis=(1, 2))
    out[ok, :3] = flat[ok, :3, 3]
    if ok.any():
        out[ok, 3:] = Rotation.from_matrix(flat[ok, :3, :3]).as_quat()
    return out.reshape(M.shape[:-2] + (7,))


def _launch_numba_threads() -> None:
    """Start numba's thread pool now, if numba is here. Its OpenMP layer, started by the first parallel
    kernel, sets OpenMP's thread count to numba's, which is torch's: a task that set torch to one thread
    before that would run the rest of its first call on all of them, and differ in the last bits from
    the same task run again (numba starts its pool in ``get_num_threads``)."""
    with contextlib.suppress(ImportError):
        import numba

        numba.get_num_threads()


def retarget_shard(settings: RetargetSettings, shard: int, motions: dict | None = None) -> tuple[pa.Table, pa.Table]:
    """Shard ``shard``'s frames and metrics tables: its clips retargeted by one :func:`batchik.retarget`
    call (the task every engine runs; a pure function of its arguments, on one torch thread).
    ``motions``: the source's in-memory clips of this shard, by clip index."""
    from ..retargeting import retarget

    a, b = settings.shard_range(shard)
    clips = [_load_clip(settings.clips, i, motions or {}) for i in range(a, b)]
    robot = _job_robot(settings.robot, settings.frames, settings.dtype, settings.urdf_sha256)
    _, solver_seed = piece_seeds(settings.seed, shard, 0)
    _launch_numba_threads()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the thread count changes float reductions: one, for identical shards
    try:
        # (the generator is offset by the frame inside retarget: kept well below the seed range's end)
        out = retarget(robot, clips, _mapping_from_json(settings.mapping), dtype=robot.dtype,
                       generator=solver_seed % 2**62, **settings.retarget)
    finally:
        torch.set_num_threads(threads)
    c, t = np.nonzero(out.valid)  # clip by clip, frame by frame
    n = len(c)
    frames = pa.Table.from_arrays([
        pa.array(a + c, pa.int64()), pa.array([out.clips[i] for i in c], pa.string()),
        pa.array(t.astype(np.int32)),
        _fixed(out.q[c, t].astype(np.float64), len(settings.joint_names), pa.float64()),
        _fixed(out.base_pose[c, t].astype(np.float64), 7, pa.float64()),
        _fixed(out.contact[c, t], len(settings.contact_frames), pa.bool_()),
        pa.array(out.success[c, t]),
        _fixed(out.pos_err[c, t].astype(np.float64), len(settings.frames), pa.float64()),
        _nested(_pose7(out.target_feet[c, t]).reshape(n, -1), 7, len(settings.contact_frames)),
        _nested(out.target_positions[c, t].reshape(n, -1), 3, len(settings.keypoints)),
    ], schema=frame_schema(settings))
    meta = _metadata(settings, shard, float(out.fps))
    metrics = _metrics_table(out.metrics, np.arange(a, b), settings)
    return frames.replace_schema_metadata(meta), metrics.replace_schema_metadata(meta)


# ----- files and the manifest -----------------------------------------------------------------------------------
def metrics_file(index: int) -> str:
    """The metrics file of shard ``index``, relative to the directory."""
    return f"{METRICS}/shard-{index:05d}.parquet"


def _atomic_parquet(path: Path, table: pa.Table) -> str:
    """Write ``table`` atomically (the datasets' temporaries, removed on resume); its SHA-256."""
    try:
        path.parent.mkdir(exist_ok=True)
    except OSError as exc:
        raise StorageError(f"cannot write {str(path)!r}: {exc.strerror or exc}", path=path) from exc
    atomic_write(path, lambda f: pq.write_table(table, f, compression="zstd"))
    return file_sha256(path)


@dataclass(frozen=True)
class _Manifest(JobManifest):
    """``_manifest.json`` of a retargeting dataset: its settings and finished shards (a record each:
    its two files and their hashes, ``rows`` frames, ``clips``, ``solved`` frames, ``clips_solved``)."""

    FORMAT, FORMAT_VERSION, SETTINGS = FORMAT, FORMAT_VERSION, RetargetSettings
    TOTALS = (("clips", "clips"), ("frames", "rows"), ("solved", "solved"))
    PREFIX, NOUN = "dataset", "a batchik retargeting dataset"


def is_retarget_dataset(directory: str | Path) -> bool:
    """Whether ``directory`` holds a retargeting dataset (its manifest says so)."""
    return manifest_format(directory) == FORMAT


def _shard_intact(directory: Path, rec: dict) -> bool:
    return all((directory / rec[f]).is_file() and file_sha256(directory / rec[f]) == rec[h]
               for f, h in (("file", "sha256"), ("metrics_file", "metrics_sha256")))


def _open(directory: Path, settings: RetargetSettings):
    """The manifest to continue from and the directory's lock (None: finished, left as it is)."""
    return open_job(directory, _Manifest(settings), _Manifest.read, _shard_intact,
                    noun=_Manifest.NOUN, folders=(METRICS,))


# ----- the run --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RetargetRun:
    """What one :func:`retarget_dataset` call did.

    Attributes:
        path, settings: the directory and its :class:`RetargetSettings`.
        shards_written, shards_kept: this run's shards and those kept from before.
        clips_written, frames_written: this run's work; elapsed_s: its wall time [s].
    """

    path: Path
    settings: RetargetSettings
    shards_written: int
    shards_kept: int
    clips_written: int
    frames_written: int
    elapsed_s: float

    @property
    def frames_per_s(self) -> float:
        return self.frames_written / self.elapsed_s if self.elapsed_s > 0 else float("nan")


def retarget_dataset(robot, clips, out, *, mapping=None, clips_per_shard: int = 10, workers: int | None = None,
                     engine: str = "local", address: str | None = None, progress: str = "auto", seed: int = 0,
                     dtype: torch.dtype | str = torch.float64, on_shard: Callable[[int], None] | None = None,
                     **options) -> RetargetRun:
    """Retarget every clip of ``clips`` to ``robot`` into the dataset directory ``out`` (or resume it).

    Args:
        robot: a bundled robot name (``"g1"``, ``"talos"``), a URDF path, or a Robot loaded from one.
        clips: a clip source (:func:`clip_source`: names, files, a folder, Motion objects, or
            ``"library:NxT[:SEED]"``).
        out: the directory (new, empty, or this dataset's: run again to resume).
        mapping: a :class:`~batchik.retargeting.Mapping`, its YAML path or dict; None: the robot's.
        clips_per_shard: clips per shard (one task: one batched :func:`batchik.retarget`).
        workers, engine, address: as :func:`batchik.generate_dataset` (``"local"``: a pool of
            ``workers`` processes, default the CPU count, 1 in this process; ``"ray"``).
        progress: ``"auto"``, ``"bar"``, ``"log"`` or ``"none"`` (counts clips; rows are frames).
        seed: the root of the solves' generators. dtype: the solver's.
        on_shard: called with each shard's index once it is recorded (a hook: report, or stop).
        options: passed on to every :func:`batchik.retarget` call (solve settings).

    Bad input raises :class:`~batchik.errors.InputError` / ``InputTypeError`` before anything is
    written; a directory of other settings, or one being written by another run,
    :class:`~batchik.errors.DatasetError`.
    """
    t0 = time.perf_counter()
    check_choice("progress", progress, PROGRESS_MODES)
    check_engine(engine, workers, address)
    if out is None or not isinstance(out, (str, os.PathLike)):
        raise InputTypeError(f"out: expected a directory path, got {type(out).__name__}", argument="out")
    if on_shard is not None and not callable(on_shard):
        raise InputTypeError(f"on_shard: expected a function of the shard index, got {type(on_shard).__name__}",
                             argument="on_shard")
    settings, motions = retarget_settings(robot, clips, mapping=mapping, clips_per_shard=clips_per_shard, seed=seed,
                                          dtype=dtype, **options)
    in_memory = {}
    if "list" in settings.clips:
        k = 0
        for i, entry in enumerate(settings.clips["list"]):
            if "motion" in entry:
                in_memory[i], k = motions[k], k + 1
    directory = Path(out)
    manifest, lock = _open(directory, settings)
    kept = len(manifest.shards)
    written = clips_done = frames_done = 0
    with lock or contextlib.nullcontext():
        if lock is not None:
            write_manifest(directory, manifest)  # a run killed before its first shard still records its settings
        todo = [s for s in range(settings.n_shards) if s not in manifest.shards]
        tasks = ((s, (settings, s, {i: m for i, m in in_memory.items() if settings.shard_range(s)[0] <= i
                                    < settings.shard_range(s)[1]})) for s in todo)
        bar = Progress(settings.n_clips, manifest.total("clips"), manifest.total("rows"),
                       manifest.total("clips_solved"), mode=progress, unit="clip", name="batchik retarget")
        finished = False
        try:
            if todo:
                with make_engine(engine, workers, address) as eng:
                    for s, (frames, metrics) in eng.run(retarget_shard, tasks):
                        rec = {"index": s, "file": shard_file(s), "metrics_file": metrics_file(s),
                               "clips": metrics.num_rows, "rows": frames.num_rows,
                               "solved": int(np.count_nonzero(column_numpy(frames, "success"))),
                               "clips_solved": int(np.count_nonzero(column_numpy(metrics, "success_rate") == 1.0))}
                        rec["metrics_sha256"] = _atomic_parquet(directory / rec["metrics_file"], metrics)
                        rec["sha256"] = _atomic_parquet(directory / rec["file"], frames)
                        manifest = manifest.with_shard(rec)
                        write_manifest(directory, manifest)
                        written += 1
                        clips_done += rec["clips"]
                        frames_done += rec["rows"]
                        bar.update(rec["clips"], rec["rows"], rec["clips_solved"])
                        if on_shard is not None:
                            on_shard(s)
            finished = True
        finally:
            bar.close(summary=finished)
    return RetargetRun(directory, settings, written, kept, clips_done, frames_done, time.perf_counter() - t0)


# ----- reading --------------------------------------------------------------------------------------------------
def read_retarget(directory: str | Path, *, partial: bool = False) -> tuple[pa.Table, pa.Table]:
    """``(frames, metrics)`` tables of the dataset in ``directory``, every shard checked against its
    recorded hashes; ``partial``: the finished shards of an unfinished dataset."""
    if not isinstance(directory, (str, os.PathLike)):
        raise InputTypeError(f"directory: expected a directory path, got {type(directory).__name__}",
                             argument="directory")
    directory = Path(directory)
    manifest = _Manifest.read(directory)
    if not manifest.complete and not partial:
        raise DatasetError(f"dataset: {str(directory)!r} is unfinished ({len(manifest.shards):,}/"
                           f"{plural(manifest.settings.n_shards, 'shard')}); run the same command again to finish it, "
                           "or pass partial=True")
    frames, metrics = [], []
    for s in sorted(manifest.shards):
        rec = manifest.shards[s]
        if not _shard_intact(directory, rec):
            raise DatasetError(f"dataset: shard {s} of {str(directory)!r} is missing or altered; run batchik verify "
                               f"{str(directory)!r}, then the same retarget command again")
        frames.append(pq.read_table(directory / rec["file"]))
        metrics.append(pq.read_table(directory / rec["metrics_file"]))
    if not frames:
        return frame_schema(manifest.settings).empty_table(), pa.table({})
    return pa.concat_tables(frames), pa.concat_tables(metrics)


def summary(metrics: pa.Table) -> dict:
    """Totals and worst values over a metrics table's clips: ``clips``, ``frames``, ``success_rate``
    (of the frames), and ``worst``: ``{metric: {"value", "clip"}}``, the largest of every numeric
    metric (``tracking_error``: its largest keypoint's; ``success_rate``: the smallest), with ``sum``
    of the violation counts."""
    if metrics.num_rows == 0:
        return {"clips": 0, "frames": 0, "success_rate": float("nan"), "worst": {}, "sum": {}}
    frames = column_numpy(metrics, "frames").astype(np.int64)
    rate = column_numpy(metrics, "success_rate")
    worst, sums = {}, {}
    for name in metrics.column_names:
        if name in ("clip_index", "clip", "frames"):
            continue
        kind = metrics.schema.field(name).type
        if not (pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_fixed_size_list(kind)):
            continue
        v = column_numpy(metrics, name).astype(np.float64).reshape(metrics.num_rows, -1)
        if name == "success_rate":  # (the one metric where more is better)
            v = -v
        k = int(np.argmax(v.max(axis=1)))
        value = float(v[k].max())
        worst[name] = {"value": -value if name == "success_rate" else value, "clip": metrics.column("clip")[k].as_py()}
        if pa.types.is_integer(kind):
            sums[name] = int(v.sum())
    return {"clips": metrics.num_rows, "frames": int(frames.sum()),
            "success_rate": float((rate * frames).sum() / frames.sum()), "worst": worst, "sum": sums}


# ----- verify ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RetargetVerifyReport:
    """The outcome of :func:`verify_retarget`.

    Attributes:
        path: the directory; n_shards, shards_checked: shards it has, and those read and checked.
        bad_shards: ``{shard: reason}``: unfinished, missing, altered (hash), unreadable, malformed.
        clips, frames: checked.
        sample_rows: rows re-judged by Pinocchio in float64 (their errors recomputed from ``q``,
            ``base_pose`` and the recorded targets; a ``success`` row within every tolerance).
        n_bad: findings in all (``bad``: the first 100): a row's errors or verdict not what Pinocchio
            says, a joint outside the URDF's limits in a ``success`` row, a clip's
            ``limit_violations`` / ``velocity_violations`` / ``frames`` not what its rows give.
    """

    path: Path
    n_shards: int
    shards_checked: int
    bad_shards: dict
    clips: int
    frames: int
    sample_rows: int
    n_bad: int
    bad: list

    @property
    def ok(self) -> bool:
        return not self.bad_shards and self.n_bad == 0

    def lines(self) -> list[str]:
        out = [f"retargeting dataset {self.path}: {self.shards_checked:,}/{plural(self.n_shards, 'shard')} checked, "
               f"{plural(self.clips, 'clip')}, {plural(self.frames, 'frame')}; limits and velocity limits of every "
               f"frame recounted, {plural(self.sample_rows, 'row')} re-judged by Pinocchio in float64"]
        out += [f"  BAD SHARD  {s}: {why}" for s, why in sorted(self.bad_shards.items())]
        out += [f"  BAD        {why}" for why in self.bad]
        if self.n_bad > len(self.bad):
            out.append(f"  ... {plural(self.n_bad - len(self.bad), 'more finding')}")
        out.append("  OK" if self.ok else f"  FAILED: {plural(len(self.bad_shards), 'bad shard')}, "
                   f"{plural(self.n_bad, 'bad row or clip')}")
        return out


class _Judge:
    """Pinocchio in float64, built here from the URDF text with a free flyer: the verifier's own model."""

    def __init__(self, settings: RetargetSettings):
        import pinocchio as pin

        robot = _job_robot(settings.robot, settings.frames, settings.dtype, settings.urdf_sha256)
        self.pin = pin
        self.model = pin.buildModelFromXML(robot.urdf_xml, pin.JointModelFreeFlyer())
        self.data = self.model.createData()
        joints = [self.model.joints[self.model.getJointId(n)] for n in settings.joint_names]
        self.iq = np.array([j.idx_q for j in joints])
        self.cont = np.array([j.nq == 2 for j in joints])  # continuous: (cos, sin), no limits
        lo, hi = self.model.lowerPositionLimit[self.iq], self.model.upperPositionLimit[self.iq]
        self.lo, self.hi = np.where(self.cont, -np.inf, lo), np.where(self.cont, np.inf, hi)
        self.vmax = self.model.velocityLimit[np.array([j.idx_v for j in joints])]
        self.fids = [self.model.getFrameId(f) for f in settings.frames]

    def placements(self, q: np.ndarray, base: np.ndarray) -> list:
        pin = self.pin
        x = pin.neutral(self.model)
        x[:7] = base / np.r_[1, 1, 1, [np.linalg.norm(base[3:])] * 4]
        for k, i in enumerate(self.iq):
            if self.cont[k]:
                x[i], x[i + 1] = math.cos(q[k]), math.sin(q[k])
            else:
                x[i] = q[k]
        pin.forwardKinematics(self.model, self.data, x)
        return [pin.updateFramePlacement(self.model, self.data, f) for f in self.fids]


def verify_retarget(directory: str | Path, *, sample: int = 200, seed: int = 0) -> RetargetVerifyReport:
    """Check a retargeting dataset: every shard finished and intact (both files' SHA-256, schema, its
    clips' rows in order), every frame's joints within the URDF's limits where ``success`` and every
    clip's ``limit_violations``, ``velocity_violations`` and ``frames`` recounted from its rows
    (limits and velocity limits read by Pinocchio from the URDF), and ``sample`` random rows
    re-judged by Pinocchio in float64 (see :class:`RetargetVerifyReport`). Raises
    :class:`~batchik.errors.DatasetError` only when ``directory`` is not such a dataset."""
    from scipy.spatial.transform import Rotation

    sample = check_int("sample", sample, low=0)
    seed = check_int("seed", seed, low=0, high=SEED_MAX)
    directory = Path(directory)
    manifest = _Manifest.read(directory)
    st = manifest.settings
    mapping = _mapping_from_json(st.mapping)
    judge = _Judge(st)
    expected = frame_schema(st)
    bad_shards: dict[int, str] = {}
    bad: list[str] = []
    n_bad = 0

    def finding(text: str) -> None:
        nonlocal n_bad
        n_bad += 1
        if len(bad) < 100:
            bad.append(text)

    checked = clips = frames = 0
    tables = []
    for s in range(st.n_shards):
        rec = manifest.shards.get(s)
        if rec is None:
            bad_shards[s] = "not finished (missing from the manifest)"
            continue
        why = None
        for f, h in (("file", "sha256"), ("metrics_file", "metrics_sha256")):
            path = directory / rec[f]
            if not path.is_file():
                why = f"file {rec[f]} is missing"
            elif file_sha256(path) != rec[h]:
                why = f"file {rec[f]} was altered (SHA-256 differs from the manifest's)"
            if why:
                break
        if why is None:
            try:
                table, metrics = pq.read_table(directory / rec["file"]), pq.read_table(directory / rec["metrics_file"])
            except (pa.ArrowException, OSError) as exc:
                why = f"not readable Parquet: {exc}"
        if why is None and not table.schema.equals(expected, check_metadata=False):
            why = f"schema {table.schema.names} is not a retargeting shard's {expected.names}"
        a, b = st.shard_range(s)
        if why is None:
            ci, fr = column_numpy(table, "clip_index"), column_numpy(table, "frame")
            mi = column_numpy(metrics, "clip_index")
            starts = np.r_[True, ci[1:] != ci[:-1]]
            run_start = np.maximum.accumulate(np.where(starts, np.arange(len(ci)), 0))
            if not np.array_equal(mi, np.arange(a, b)) or not np.array_equal(np.unique(ci), mi) or \
                    np.any(np.diff(ci) < 0) or not np.array_equal(fr, np.arange(len(ci)) - run_start):
                why = f"rows are not the frames of clips {a}..{b - 1} in order"
        if why is not None:
            bad_shards[s] = why
            continue
        checked += 1
        clips += metrics.num_rows
        frames += table.num_rows
        tables.append(table)
        q = column_numpy(table, "q").reshape(table.num_rows, -1)
        ok = column_numpy(table, "success").astype(bool)
        outside = (q < judge.lo) | (q > judge.hi)
        for r in np.nonzero(ok & outside.any(1))[0]:
            finding(f"shard {s}, clip {ci[r]}, frame {fr[r]}: success but a joint is outside the URDF's limits")
        fps = json.loads(table.schema.metadata[b"batchik.fps"])
        for k, c in enumerate(mi):
            rows = np.nonzero(ci == c)[0]
            qc = q[rows]
            vel = np.abs(np.diff(qc, axis=0)) * fps
            counts = {"frames": len(rows), "limit_violations": int(outside[rows].sum()),
                      "velocity_violations": int((vel > judge.vmax).sum())}
            for key, value in counts.items():
                if key in metrics.column_names and int(metrics.column(key)[k].as_py()) != value:
                    finding(f"shard {s}, clip {c}: {key} is {metrics.column(key)[k].as_py()}, its rows give {value}")
    n_sample = 0
    if tables and sample:
        table = pa.concat_tables(tables)
        rng = np.random.default_rng(seed)
        rows = np.sort(rng.choice(table.num_rows, size=min(sample, table.num_rows), replace=False))
        part = table.take(pa.array(rows))
        q, base = column_numpy(part, "q").reshape(len(rows), -1), column_numpy(part, "base_pose").reshape(-1, 7)
        ok, err_rec = column_numpy(part, "success").astype(bool), column_numpy(part, "pos_err").reshape(len(rows), -1)
        feet = column_numpy(part, "target_feet").reshape(len(rows), -1, 7)
        pos = column_numpy(part, "target_positions").reshape(len(rows), -1, 3)
        ci, fr = column_numpy(part, "clip_index"), column_numpy(part, "frame")
        K = len(st.contact_frames)
        tol = np.array([mapping.foot_pos_tol] * K + [f.pos_tol for f in mapping.tasks])
        slack = 1e-9  # the same float64 arithmetic in another order
        for r in range(len(rows)):
            M = judge.placements(q[r], base[r])
            targets = [feet[r, k, :3] for k in range(K)] + [pos[r, k] for k in range(len(mapping.tasks))]
            err = np.array([np.linalg.norm(m.translation - p) for m, p in zip(M, targets)])
            R_t = Rotation.from_quat(feet[r, :, 3:]).as_matrix() if K else np.zeros((0, 3, 3))
            rot = np.array([np.linalg.norm(judge.pin.log3(R_t[k].T @ M[k].rotation)) for k in range(K)])
            within = (err <= tol + slack).all() and (rot <= mapping.foot_rot_tol + slack).all() and \
                not ((q[r] < judge.lo) | (q[r] > judge.hi)).any()
            where = f"clip {ci[r]}, frame {fr[r]}"
            if not np.allclose(err, err_rec[r], rtol=0, atol=1e-9):
                finding(f"{where}: recorded pos_err {np.round(err_rec[r], 6).tolist()} but Pinocchio gives "
                        f"{np.round(err, 6).tolist()}")
            elif ok[r] and not within:
                finding(f"{where}: success but Pinocchio finds a task beyond its tolerance (pos_err "
                        f"{np.round(err, 6).tolist()} m, feet rot_err {np.round(rot, 6).tolist()} rad)")
        n_sample = len(rows)
    return RetargetVerifyReport(directory, st.n_shards, checked, bad_shards, clips, frames, n_sample, n_bad, bad)
