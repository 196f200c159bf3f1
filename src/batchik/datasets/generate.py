"""``generate_dataset``: solve ``n`` targets into a sharded Parquet dataset, resumable at any point."""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pyarrow as pa
import torch

from ..checks import SEED_MAX, check_choice, check_int, check_number, check_poses
from ..errors import InputError, InputTypeError
from ..io import load_npy
from ..lie import matrix_to_pose7
from ..loading import load_robot
from ..robots import Robot
from ..registry import BUNDLED_ROBOTS, example_robot_data_dir
from ..solver.config import SolveConfig, warn_if_beyond_dtype
from ..tasks import frame_task, kind_arguments
from .engines import check_engine, make_engine
from .lock import DatasetLock
from .manifest import (
    Manifest,
    ShardRecord,
    file_sha256,
    open_job,
    read_manifest,
    write_manifest,
    write_shard,
)
from .piece import solve_piece
from .progress import PROGRESS_MODES, Progress, plural
from .schema import shard_schema
from .settings import BASE_BOX, BASE_ROTATIONS, SOLUTION_MODES, DatasetSettings, sha256_text

__all__ = ["generate_dataset", "DatasetInfo", "DatasetPlan", "dataset_settings", "problem_differences"]

DEFAULT_SEEDS_ALL = 32
"""Seeds per target with ``solutions="all"`` (``"best"`` uses :class:`SolveConfig`'s default)."""


class DatasetPlan(NamedTuple):
    """What :func:`dataset_settings` returns and :func:`generate_dataset` makes: the recorded
    settings and the user's targets (a tuple, so ``settings, targets = dataset_settings(...)``).

    Attributes:
        settings: the :class:`DatasetSettings` (everything that decides the content).
        targets: ``(n, 7)`` float64 ``[x, y, z, qx, qy, qz, qw]`` user targets (``(n, F, 7)`` for a
            whole-body robot), or None when targets are drawn.
    """

    settings: DatasetSettings
    targets: np.ndarray | None


@dataclass(frozen=True)
class DatasetInfo:
    """What :func:`generate_dataset` left in the directory, and what this run did.

    Attributes:
        path: the dataset directory.
        settings: its recorded settings.
        targets, rows, solved: totals over the finished dataset (solved: targets with at least
            one successful row).
        shards_written, shards_kept: shards this run generated, and finished ones it resumed from.
        rows_written: rows this run generated.
        elapsed_s: wall time of this run [s]; ``rows_per_s`` = rows_written / elapsed_s.
    """

    path: Path
    settings: DatasetSettings
    targets: int
    rows: int
    solved: int
    shards_written: int
    shards_kept: int
    rows_written: int
    elapsed_s: float

    @property
    def rows_per_s(self) -> float:
        return self.rows_written / self.elapsed_s if self.elapsed_s > 0 else float("nan")

    @property
    def success_rate(self) -> float:
        return self.solved / self.targets if self.targets else float("nan")


def _robot_source(robot: Robot) -> str:
    """How workers load ``robot``: its bundled name when it is one, else its URDF path."""
    spec = BUNDLED_ROBOTS.get(robot.name)
    if spec is not None and robot.urdf_path == (example_robot_data_dir() / spec.urdf).resolve():
        return robot.name
    if robot.urdf_path is None:
        raise InputError("robot: a robot built from a URDF string cannot be reloaded by workers; pass a file")
    return str(robot.urdf_path)


def _check_int(name: str, v, least: int) -> int:
    return check_int(name, v, low=least)


def _targets7(targets, robot: Robot) -> np.ndarray:
    """User targets as ``(N, 7)`` float64 ``[x, y, z, qx, qy, qz, qw]`` (validated, unit
    quaternions); ``(N, F, 7)`` for a whole-body robot (``robot.frames`` order)."""
    if isinstance(targets, (str, Path)):
        targets = load_npy(targets, "targets")
    if robot.serial:
        poses = check_poses("targets", targets, dims=("N",), device=robot.device)
    else:
        poses = check_poses("targets", targets, dims=("N", "F"), device=robot.device)
        if poses.shape[1] != robot.n_frames:
            raise InputError(f"targets: expected {robot.n_frames} frames {list(robot.frames)} in dimension 1, got "
                             f"shape {tuple(np.shape(targets))}", argument="targets")
    return matrix_to_pose7(poses).cpu().numpy()


def _base_sampling(robot: Robot, drawn: bool, base_box, base_rotation) -> dict:
    """A floating base's recorded ``base_sampling`` (``{}`` for a fixed base or user targets, where
    ``base_box`` and ``base_rotation`` are refused), checked."""
    given = [name for name, v in (("base_box", base_box), ("base_rotation", base_rotation)) if v is not None]
    if given and not robot.floating:
        raise InputError(f"{given[0]}: {robot.name} has a fixed base; a base pose is drawn only for a floating base",
                         argument=given[0])
    if given and not drawn:
        raise InputError(f"{given[0]}: the targets are given; a base pose is drawn only for drawn targets",
                         argument=given[0])
    if not robot.floating or not drawn:
        return {}
    rotation = "uniform" if base_rotation is None else check_choice("base_rotation", base_rotation, BASE_ROTATIONS)
    box = BASE_BOX if base_box is None else base_box
    try:
        lo, hi = (np.asarray(v, dtype=np.float64) for v in box)
    except (TypeError, ValueError):
        lo = hi = None
    if lo is None or lo.shape != (3,) or hi.shape != (3,):
        raise InputError(f"base_box: expected (lo, hi), each 3 numbers [m], got {box!r}", argument="base_box")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (lo > hi).any():
        raise InputError(f"base_box: expected finite lo <= hi component-wise, got lo {lo.tolist()}, hi {hi.tolist()}",
                         argument="base_box")
    return {"box": [lo.tolist(), hi.tolist()], "rotation": rotation}


def _describe(costs) -> str:
    if isinstance(costs, (tuple, list)):
        return f"{len(costs)} term(s): {', '.join(type(c).__name__ for c in costs)}"
    return type(costs).__name__


_TASK_KEYWORDS = ("ee", "free_axis", "pos_bounds", "rot_bounds", "self_collision", "world", "margin", "srdf",
                  "targets", "frame_options")
"""The keywords of a dataset that its task list states (refused beside one)."""


def dataset_settings(robot: str | Path | Robot, n: int | None, *, tasks: list | None = None, **kwargs,
                     ) -> DatasetPlan:
    """The settings of a dataset, checked, to pass to :func:`generate_dataset`: a
    :class:`DatasetPlan` of the :class:`DatasetSettings` and the user's targets as ``(n, 7)``
    float64 (None when targets are drawn). ``kwargs``: every keyword of :func:`generate_dataset`
    that decides the content (``targets``, ``shard_size``, ``batch_size``, ``solutions``, ``seed``,
    ``worlds``, the solve settings...), not the engine's (``engine``, ``workers``, ``address``,
    ``progress``)::

        plan = dataset_settings("ur5", 10_000, shard_size=1_000, worlds={"sampler": "spheres", ...})
        generate_dataset("ur5", plan, "ur5_ds", workers=8)

    ``tasks``: a task list whose frame tasks carry no targets (``[Pose("left_sole_link"),
    Position("gripper_left_base_link")]``: drawn targets for those frames), turned once
    (:func:`batchik.problem.to_arguments`) into the keyword call it stands for: ``ee`` the robot of
    exactly those frames (in its frame order), the kinds as ``free_axis`` / ``frame_options`` /
    settings, the collision tasks as ``self_collision``, ``world``, ``margin``, ``srdf``; the list
    is recorded (``DatasetSettings.problem``). What that keyword call refuses stays refused.

    Cost terms (``costs``, in ``config`` or as a setting; ``Posture`` and ``LimitMargin`` tasks)
    are refused: they hold tensors and callables that the recorded settings cannot store nor a
    resume compare.
    """
    if tasks is None:
        return DatasetPlan(*_keyword_settings(robot, n, **kwargs))
    from ..problem import is_task_list, problem_json, to_arguments

    if not is_task_list(tasks):
        raise InputTypeError(f"tasks: expected a list of tasks (Pose(frame), Position(frame), ..., SelfCollision()), "
                             f"got {type(tasks).__name__}", argument="tasks")
    for name in _TASK_KEYWORDS:
        value = kwargs.get(name)
        if value is not None and value is not False and not (name == "margin" and value == 0):
            what = "the frame tasks name the frames" if name == "ee" else (
                "the targets are drawn for the frame tasks" if name == "targets" else "the tasks state it")
            raise InputError(f"{name}: given beside a task list; {what}", argument=name)
    keys = ("base", "floating_base", "dtype", "device", "locked")
    r, _, _ = _settings_robot(robot, None, **{k: kwargs.get(k) for k in keys})
    config, settings = kwargs.pop("config", None), {k: v for k, v in kwargs.items() if k in SolveConfig.field_names()}
    args = to_arguments(r, tasks, config=config, settings=settings, form="sampled", entry="generate_dataset")
    record = problem_json(tasks)
    rest = {k: v for k, v in kwargs.items() if k not in settings and k not in _TASK_KEYWORDS}
    ee = list(args.robot.frames) if args.robot.frame_dim else args.robot.ee
    keywords = {k: v for k, v in args.keywords.items() if k != "frame_mask"}  # (no targets: no mask)
    return DatasetPlan(*_keyword_settings(robot, n, ee=ee, config=config, problem=record, **keywords, **rest,
                                          **args.settings))


def _settings_robot(robot, ee, *, base=None, floating_base=None, dtype=None, device=None, locked=None):
    """The robot a dataset is made on, its dtype and device (the robot's when it is a Robot, else
    float32 on the CPU)."""
    if isinstance(robot, Robot):
        if robot.base_coordinates:
            raise InputError("robot: pass the robot you loaded, not its solver view (robot.solver_robot)",
                             argument="robot")
        dtype, device = dtype or robot.dtype, device or robot.device
        own_ee = list(robot.frames) if robot.frame_dim else robot.ee
        r = load_robot(_robot_source(robot), ee=ee or own_ee, base=base or robot.base, dtype=dtype, device=device,
                       floating_base=robot.floating if floating_base is None else floating_base,
                       locked=dict(robot.locked) or None)  # the robot's own locks are kept
        r = r if locked is None else r.lock(locked)
    elif isinstance(robot, (str, Path)):
        dtype, device = dtype or torch.float32, device or "cpu"
        r = load_robot(robot, ee=ee, base=base, floating_base=floating_base, dtype=dtype, device=device,
                       locked=locked)
    else:
        raise InputTypeError(f"robot: expected a Robot, a bundled name or a URDF path, got {type(robot).__name__}")
    return r, dtype, device


def _keyword_settings(
    robot: str | Path | Robot,
    n: int | None,
    *,
    targets: np.ndarray | str | Path | None = None,
    shard_size: int = 100_000,
    batch_size: int = 5_000,
    solutions: str = "best",
    seeds_per_target: int | None = None,
    seed: int = 0,
    ee: str | list[str] | None = None,
    base: str | None = None,
    floating_base: bool | None = None,
    base_box: tuple | None = None,
    base_rotation: str | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    distinct_tol: float = 1e-3,
    max_solutions: int | None = None,
    config: SolveConfig | None = None,
    locked: dict[str, float] | None = None,
    free_axis: str | None = None,
    pos_bounds: tuple | None = None,
    rot_bounds: tuple | None = None,
    self_collision: bool = False,
    world=None,
    margin: float = 0.0,
    srdf: str | Path | None = None,
    frame_options: dict | None = None,
    problem: list | None = None,
    worlds=None,
    **solve_settings,
) -> tuple[DatasetSettings, np.ndarray | None]:
    """:func:`dataset_settings` of the keyword call (``frame_options``, ``problem``: from a task list)."""
    if config is not None and not isinstance(config, SolveConfig):
        raise InputTypeError(f"config: expected a SolveConfig, got {type(config).__name__}")
    for where, costs in (("costs", solve_settings.get("costs")), ("config.costs", getattr(config, "costs", None))):
        if costs is None or (isinstance(costs, (tuple, list)) and len(costs) == 0):
            continue  # none asked for
        raise InputError(
            f"{where}: datasets do not take cost terms (got {_describe(costs)}): the recorded settings "
            "cannot store tensors or callables; solve with batchik.solve(..., costs=...) instead"
        )
    r, dtype, device = _settings_robot(robot, ee, base=base, floating_base=floating_base, dtype=dtype, device=device,
                                       locked=locked)
    device = r.device
    check_choice("solutions", solutions, SOLUTION_MODES)
    seed = check_int("seed", seed, low=0, high=SEED_MAX)
    target7 = None
    if targets is not None:
        target7 = _targets7(targets, r)
        if n is None:
            n = len(target7)
        if _check_int("n", n, 1) > len(target7):
            raise InputError(f"n: {plural(n, 'target')} asked for, the targets hold {len(target7):,}")
        target7 = target7[:n]
    elif n is None:
        raise InputError("n: the number of targets is needed when no targets are given")
    n = _check_int("n", n, 1)
    base_sampling = _base_sampling(r, target7 is None, base_box, base_rotation)
    shard_size = _check_int("shard_size", shard_size, 1)
    batch_size = min(_check_int("batch_size", batch_size, 1), shard_size)
    distinct_tol = check_number("distinct_tol", distinct_tol, low=0, strict=True)
    if max_solutions is not None:
        if solutions != "all":
            raise InputError(f"max_solutions: caps the rows per target of solutions='all'; solutions={solutions!r} "
                             "gives one row per target", argument="max_solutions")
        max_solutions = _check_int("max_solutions", max_solutions, 1)
    cfg = config if config is not None else SolveConfig()
    if solutions == "all":
        # Every seed runs to its own convergence: the point is to find the other branches too.
        cfg = replace(cfg, stop_when_solved=False)
        if config is None:
            cfg = replace(cfg, seeds_per_target=DEFAULT_SEEDS_ALL)
    if seeds_per_target is not None:
        solve_settings["seeds_per_target"] = seeds_per_target
    unknown = sorted(set(solve_settings) - set(SolveConfig.field_names()))
    if unknown:
        raise InputTypeError(f"generate_dataset: unknown setting(s) {unknown}; SolveConfig has "
                             f"{', '.join(SolveConfig.field_names())}")
    cfg = replace(cfg, **solve_settings)
    if cfg.threads not in (None, 1):
        raise InputError(f"threads: a dataset runs each task on one torch thread (bit-identical rows across engines "
                         f"and resumes), got {cfg.threads}; set the parallelism with workers", argument="threads")
    cfg = replace(cfg, threads=None)  # recorded as such: 1 and None are the same dataset
    task = _task_kind(cfg, free_axis, pos_bounds, rot_bounds)
    if frame_options:
        task["frame_options"] = _frame_options(r, cfg, frame_options, task)
    collision = _collision_settings(r, self_collision, world, margin, srdf, worlds, n)
    warn_if_beyond_dtype(cfg, r.dtype, stacklevel=4)  # here, once: the workers' solves stay quiet
    from .. import __version__

    settings = DatasetSettings(
        robot=_robot_source(r),
        urdf_sha256=sha256_text(r.urdf_xml),
        ee=r.ee,
        base=r.base,
        joint_names=tuple(r.joint_names),
        dtype=str(dtype).removeprefix("torch."),
        device=str(device),
        n=n,
        shard_size=shard_size,
        batch_size=batch_size,
        solutions=solutions,
        seed=seed,
        targets_sha256=None if target7 is None else sha256_text(np.ascontiguousarray(target7).tobytes()),
        distinct_tol=float(distinct_tol),
        solve=cfg,
        batchik_version=__version__,
        locked=dict(r.locked),
        task=task,
        collision=collision,
        frames=() if r.serial else tuple(r.frames),
        floating_base=r.floating,
        base_sampling=base_sampling,
        problem=problem,
        max_solutions=max_solutions,
    )
    return settings, target7


def _frame_options(robot: Robot, cfg: SolveConfig, frame_options: dict, task: dict) -> dict:
    """A whole-body dataset's ``frame_options`` (each frame's own kind and numbers) as plain JSON
    values, checked by building the frames' task on a probe."""
    from ..tasks import frames_task

    if robot.serial:
        raise InputError(f"frame_options: {robot.name} has one end frame ({robot.ee!r})", argument="frame_options")
    probe = torch.eye(4, dtype=torch.float64).expand(1, robot.n_frames, 4, 4)
    frames_task(probe, robot.frames, pos_tol=cfg.pos_tol, rot_tol=cfg.rot_tol, pos_weight=cfg.pos_weight,
                rot_weight=cfg.rot_weight, frame_options=frame_options, **kind_arguments(task))
    out = {}
    for frame, options in frame_options.items():
        out[frame] = {k: [np.asarray(v, dtype=np.float64).tolist() for v in value] if k.endswith("_bounds")
                      else value for k, value in options.items()}
    return out


def problem_differences(settings: DatasetSettings) -> list[str]:
    """How a dataset's recorded settings differ from the translation of its recorded task list
    (``settings.problem``): ``"key: recorded != translated"`` lines, ``[]`` when they agree or no
    task list is recorded (``verify`` reports them)."""
    if settings.problem is None:
        return []
    from ..problem import tasks_from_json

    from .piece import settings_robot

    try:
        tasks = tasks_from_json(settings.problem, sampled=True)
        robot = settings_robot(settings, "float64", "cpu")
        worlds = settings.collision.get("worlds")  # not a task: given beside the list
        worlds = None if not worlds or "rows" in worlds else worlds.get("file", worlds)  # (rows: the list's own)
        fresh, _ = dataset_settings(robot, settings.n, tasks=tasks, worlds=worlds, shard_size=settings.shard_size,
                                    batch_size=settings.batch_size, solutions=settings.solutions, seed=settings.seed,
                                    distinct_tol=settings.distinct_tol, config=replace(settings.solve, costs=()),
                                    base_box=settings.base_sampling.get("box"),
                                    base_rotation=settings.base_sampling.get("rotation"), dtype=torch.float64)
    except (InputError, InputTypeError) as exc:
        return [f"problem: the recorded task list is refused ({exc})"]
    keys = ("ee", "frames", "joint_names", "task", "collision", "solve")
    a = {k: v for k, v in settings.to_json().items() if k in keys}
    b = {k: v for k, v in fresh.to_json().items() if k in keys}
    return [f"{k}: recorded {json_short(a.get(k))} != the task list's {json_short(b.get(k))}"
            for k in keys if a.get(k) != b.get(k)]


def json_short(value) -> str:
    import json

    text = json.dumps(value, sort_keys=True, default=str)
    return text if len(text) <= 120 else text[:117] + "..."


def _task_kind(cfg: SolveConfig, free_axis, pos_bounds, rot_bounds) -> dict:
    """The target kind as plain JSON values, checked by building it (one box for every target:
    per-target bounds are for ``batchik.solve``)."""
    probe = torch.eye(4, dtype=torch.float64)[None]
    kind = frame_task(
        probe, free_axis=free_axis, pos_bounds=pos_bounds, rot_bounds=rot_bounds,
        pos_weight=cfg.pos_weight, rot_weight=cfg.rot_weight,
    ).describe()
    args = kind_arguments(kind)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in args.items()}  # as the manifest reads it back


def _collision_settings(robot: Robot, self_collision, world, margin, srdf, worlds=None, n: int = 1) -> dict:
    """The collision settings as plain JSON values (``{}``: nothing checked), checked here: one
    shared world, per-row ``worlds`` (a file of worlds or a sampler spec, :mod:`.worlds`), or a
    per-row ``world`` of ``n`` rows (a task list's ``Obstacles([w0, w1, ...])``: target ``i`` in row
    ``i``, the rows recorded), an SRDF only with self-collision, a margin in [0, 1] m only with
    something to keep it from. The collision model is built once (its sphere fit cached on disk for
    the workers)."""
    from ..tasks.collision import check_collision_arguments, collision_task
    from .worlds import rows_record, worlds_record

    record = None if worlds is None else worlds_record(worlds)
    if record is not None:  # obstacles in every row: a margin needs no shared world
        margin = check_number("margin", margin, low=0.0, high=1.0)
        checked = check_collision_arguments(self_collision, world, 0.0, srdf)
        self_collision = False if checked is None else checked.self_collision
        w = None if checked is None else checked.world
    else:
        checked = check_collision_arguments(self_collision, world, margin, srdf)
        if checked is None:
            return {}
        self_collision, w, margin = checked.self_collision, checked.world, checked.margin
    if w is not None and w.per_row:  # one world per target, as solve() takes it
        if record is not None:
            raise InputError(f"world: a per-row world ({w.rows} rows) beside worlds=; give each target's world one "
                             "way", argument="world")
        record, rows, w = rows_record(w, n), w, None
    else:
        rows = None
    srdf_path = None
    if srdf is not None:
        if not isinstance(srdf, (str, os.PathLike)):
            raise InputTypeError(f"srdf: expected a path to an SRDF file, got {type(srdf).__name__}", argument="srdf")
        srdf_path = Path(srdf).expanduser().resolve()
    collision_task(robot.solver_robot, 1 if rows is None else rows.rows, self_collision=self_collision,
                   world=w if rows is None else rows, margin=margin, srdf=srdf_path)  # checks srdf, allowed links
    return {
        "self_collision": self_collision,
        "world": None if w is None else w.to_dict(),
        "margin": float(margin),
        "srdf": None if srdf_path is None else str(srdf_path),
        "srdf_sha256": None if srdf_path is None else sha256_text(srdf_path.read_bytes()),
        **({} if record is None else {"worlds": record}),
    }


def _intact(directory: Path, rec: ShardRecord) -> bool:
    """Whether a shard's file is there with its recorded hash (else it is made again)."""
    path = directory / rec.file
    return path.is_file() and file_sha256(path) == rec.sha256


def _open(directory: Path, settings: DatasetSettings) -> tuple[Manifest, int, DatasetLock | None]:
    """The manifest to continue from (a new one for a new dataset), how many finished shards it
    keeps, and the directory's lock, held from here on (:func:`open_job`: refused for a directory of
    something else, of other settings, or that another run is writing; a complete dataset whose
    shards are intact is left as it is, no lock taken, so that a finished dataset in a read-only
    folder "resumes" to nothing to do)."""
    manifest, lock = open_job(directory, Manifest(settings), read_manifest, _intact, noun="a batchik dataset")
    return manifest, len(manifest.shards), lock


def generate_dataset(
    robot: str | Path | Robot,
    n: int | DatasetPlan | DatasetSettings | None,
    out: str | Path,
    *,
    targets: np.ndarray | str | Path | None = None,
    shard_size: int = 100_000,
    batch_size: int = 5_000,
    solutions: str = "best",
    seeds_per_target: int | None = None,
    seed: int = 0,
    ee: str | list[str] | None = None,
    base: str | None = None,
    floating_base: bool | None = None,
    base_box: tuple | None = None,
    base_rotation: str | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    engine: str = "local",
    workers: int | None = None,
    address: str | None = None,
    distinct_tol: float = 1e-3,
    max_solutions: int | None = None,
    config: SolveConfig | None = None,
    progress: str = "auto",
    locked: dict[str, float] | None = None,
    free_axis: str | None = None,
    pos_bounds: tuple | None = None,
    rot_bounds: tuple | None = None,
    self_collision: bool = False,
    world=None,
    margin: float = 0.0,
    srdf: str | Path | None = None,
    frame_options: dict | None = None,
    tasks: list | None = None,
    worlds=None,
    **solve_settings,
) -> DatasetInfo:
    """Solve IK for ``n`` targets and write them as a sharded Parquet dataset in ``out``.

    The documented call takes the dataset's settings as one object, built and checked by
    :func:`dataset_settings`, and only the engine's choices (``engine``, ``workers``, ``address``,
    ``progress``) as keywords::

        generate_dataset(robot, dataset_settings(robot, n, tasks=[...], shard_size=...), out, workers=8)

    ``generate_dataset(robot, n, out, **keywords)`` builds the same object from the keywords below
    (the same manifest, the same rows). A :class:`DatasetSettings` alone (``read_manifest(out)
    .settings``: resume a dataset) is accepted too, with ``targets`` again when it was made of
    given targets.

    Running it again with the same arguments on the same ``out`` resumes where a killed run
    stopped and leaves exactly the dataset an uninterrupted run would have (same rows, order and
    values); a directory made with other settings, or that another run is writing (see
    :mod:`batchik.datasets.lock`), is refused with :class:`DatasetError`. A finished dataset is
    left untouched (nothing is written: a read-only folder is fine).

    Args:
        robot: a bundled name, a URDF path or a :class:`Robot` (workers reload it by name or path).
        n: number of targets; with ``targets``, the first ``n`` of them (None: all); or the
            :class:`DatasetPlan` of :func:`dataset_settings` (then no content keyword beside it).
        out: the dataset directory (created; must be new, empty, or this dataset's); the shards go
            to ``out/data`` (see :mod:`batchik.datasets.manifest`).
        targets: ``(N, 4, 4)`` / ``(N, 7)`` ``[x, y, z, qx, qy, qz, qw]`` poses [m] of the end frame
            in the base frame (a whole-body robot: ``(N, F, 4, 4)`` / ``(N, F, 7)``, every frame's,
            world frame for a floating base), or a ``.npy`` file of them; None draws reachable
            targets, the FK (float64) of configurations uniform in the joint limits (for a floating
            base, placed by a base pose drawn as ``base_box`` and ``base_rotation`` say).
        shard_size: targets per Parquet shard.
        batch_size: targets per task (one batched solve); part of the settings, since each
            task's random draws are its own.
        solutions: ``"best"``: one row per target (its best solution; failed targets keep their
            row with ``success`` False). ``"all"``: every distinct successful solution among the
            seeds (each seed polished and judged by Pinocchio in float64, deduplicated within
            ``distinct_tol``, continuous joints modulo 2 pi), each a row with its
            ``solution_index``; a target with none keeps one failed row. Any robot, a whole-body one
            too (as ``distinct_solutions``: a floating base's pose counts in the distances).
        seeds_per_target: seeds per target (default: ``config``'s, else 6 for ``"best"`` and 32
            for ``"all"``).
        seed: root of all randomness (targets and solver seeds of piece ``p`` of shard ``s``
            derive from ``(seed, s, p)``).
        ee, base, dtype, device: the chain, the solver's dtype and its torch device (default: the
            robot's when ``robot`` is a Robot, else float32 on the CPU). A list of frames for
            ``ee`` (or a bundled whole-body robot's default, ``talos``...) makes a whole-body
            dataset: see :mod:`batchik.datasets.schema` for its columns.
        floating_base: the root link floats in the world, as in :func:`batchik.load_robot`
            (default: a Robot's own, else the bundled robot's setting); a floating base makes a
            whole-body dataset (also for one frame) with a ``base_pose`` column.
        base_box: ``(lo, hi)``, each 3 numbers [m]: drawn targets place a floating base's position
            uniformly in this box of the world (default ``((-0.5,) * 3, (0.5,) * 3)``; ``lo == hi``
            pins a coordinate).
        base_rotation: how drawn targets orient a floating base: ``"uniform"`` on SO(3) (default),
            ``"yaw"`` (upright, the yaw about the world's z axis uniform in [-pi, pi)) or
            ``"identity"``. ``base_box`` and ``base_rotation`` are recorded in the settings
            (``base_sampling``); both are refused for a fixed base or given targets.
        engine: ``"local"`` (a process pool of ``workers``, default the CPU count; 1 runs in this
            process) or ``"ray"`` (``address`` of a cluster, else a local Ray of ``workers`` CPUs;
            an address where nothing answers within 5 s raises
            :class:`~batchik.datasets.engines.ClusterError` before anything is written).
        distinct_tol: [rad or m], see ``solutions``.
        max_solutions: with ``solutions="all"``, at most this many rows per target, spread over its
            distinct solutions (``distinct_solutions(k=)``: the best, then greedy farthest-point),
            not the lowest-error ones; recorded in the settings (None: every distinct solution).
        config, solve_settings: the :class:`SolveConfig` of the solves, and fields overriding it
            (not ``costs``: cost terms are refused, see :func:`dataset_settings`).
        progress: ``"auto"`` (a bar on a terminal, log lines otherwise), ``"bar"``, ``"log"``, ``"none"``.
        locked: ``{joint name: value [rad or m]}`` joints held fixed (added to a Robot's own locks);
            every locked value (zero-range joints too) is recorded in the settings, and a resume
            with other locks is refused.
        free_axis, pos_bounds, rot_bounds: the target kind, as in :func:`batchik.solve` (bounds
            ``(3,)`` each, one box for every target); recorded in the settings, re-judged by verify.
        self_collision, world, margin, srdf: collision checking, as in :func:`batchik.solve` (one
            world for every target: a :class:`~batchik.World`, its dict or a JSON path; or, as
            ``solve`` takes it, a per-row world of ``n`` rows, target ``i`` in row ``i``: a task
            list's ``Obstacles([w0, w1, ...])``, its rows recorded in ``collision["worlds"]``; worlds
            to draw from are ``worlds``). A row then succeeds only when collision-free on the real meshes
            (Pinocchio + coal), drawn targets are FK of collision-free configurations, and with
            ``solutions="all"`` colliding solutions are dropped. The world (``World.to_dict()``),
            the margin and the SRDF path (with its hash) are recorded in the settings: a resume
            with other collision settings is refused, and ``verify`` re-checks every row with coal.
        worlds: per-row worlds, each target its own obstacles (beside the shared ``world``): a
            JSON file of a list of world dicts or a directory of world JSON files (a ``world_index``
            column), or a sampler spec ``{"sampler": "spheres", "count": [lo, hi], "radius": [lo,
            hi], "box": [lo3, hi3], "seed": k}`` (or a JSON file of one); recorded in
            ``collision["worlds"]`` (the file's SHA-256, or the spec), see :mod:`.worlds`. Any robot
            (a floating base's obstacles in the world frame).
        frame_options: ``{frame: {setting: value}}`` of a whole-body dataset, as in
            :func:`batchik.solve` (each frame's kind and tolerances); recorded in ``task``.
        tasks: a task list (:mod:`batchik.problem`) in place of ``ee`` and of the kind and
            collision keywords: frame tasks WITHOUT targets (drawn for those frames), e.g.
            ``[Pose("left_sole_link"), Position("gripper_left_base_link")]``, and ``SelfCollision``,
            ``Obstacles``; see :func:`dataset_settings`. Recorded in the manifest as a problem
            file's ``"tasks"`` (``settings.problem``), which ``verify`` translates again.

    Returns:
        :class:`DatasetInfo` with the totals and this run's rate.

    Every argument is checked before anything is written: bad input raises
    :class:`~batchik.errors.InputError` / :class:`~batchik.errors.InputTypeError` and leaves
    ``out`` untouched. A file that cannot be written (a full disk) raises
    :class:`~batchik.errors.StorageError` naming it; the run can be resumed once there is room. A
    folder that cannot be written at all (read-only) raises it naming the folder, nothing written.

    Each task runs torch on one thread, so results are bit-identical across engines and resumes
    on the CPU (CUDA kernels are not guaranteed to be deterministic).
    """
    t0 = time.perf_counter()
    check_choice("progress", progress, PROGRESS_MODES)
    check_engine(engine, workers, address)
    if not isinstance(out, (str, os.PathLike)):
        raise InputTypeError(f"out: expected a directory path, got {type(out).__name__}")
    content = dict(
        shard_size=shard_size, batch_size=batch_size, solutions=solutions, seeds_per_target=seeds_per_target,
        seed=seed, ee=ee, base=base, floating_base=floating_base, base_box=base_box, base_rotation=base_rotation,
        dtype=dtype, device=device, distinct_tol=distinct_tol, max_solutions=max_solutions, config=config,
        locked=locked, free_axis=free_axis,
        pos_bounds=pos_bounds, rot_bounds=rot_bounds, self_collision=self_collision, world=world, margin=margin,
        srdf=srdf, tasks=tasks, worlds=worlds, **({} if frame_options is None else {"frame_options": frame_options}),
        **solve_settings,
    )
    if isinstance(n, (DatasetPlan, DatasetSettings)):
        given = [k for k, v in content.items() if not _is_default(v, _CONTENT_DEFAULTS.get(k))]
        if given:
            raise InputError(f"{given[0]}: given beside the dataset's settings, which state it; build them with "
                             f"dataset_settings(robot, n, {given[0]}=...)", argument=given[0])
        settings, target7 = _planned(robot, n, targets)
    else:
        settings, target7 = dataset_settings(robot, n, targets=targets, **content)
    # Every argument is valid from here on: only now is the disk touched.
    directory = Path(out)
    manifest, kept, lock = _open(directory, settings)
    with lock or contextlib.nullcontext():
        if lock is not None:
            write_manifest(directory, manifest)  # a run killed before its first shard still records its settings
        manifest, written, rows_written = _run(directory, settings, manifest, target7, engine, workers, address,
                                               progress)
    return DatasetInfo(
        path=directory,
        settings=settings,
        targets=manifest.targets,
        rows=manifest.rows,
        solved=manifest.solved,
        shards_written=written,
        shards_kept=kept,
        rows_written=rows_written,
        elapsed_s=time.perf_counter() - t0,
    )


_CONTENT_DEFAULTS = {"shard_size": 100_000, "batch_size": 5_000, "solutions": "best", "seed": 0, "distinct_tol": 1e-3,
                     "self_collision": False, "margin": 0.0}
"""The defaults of :func:`generate_dataset`'s content keywords that are not None."""


def _is_default(value, default) -> bool:
    return value is default or (default is not None and type(value) is type(default) and value == default)


def _planned(robot, plan: DatasetPlan | DatasetSettings, targets) -> tuple[DatasetSettings, np.ndarray | None]:
    """The settings and targets of ``generate_dataset(robot, plan, out)``, checked: made for this
    robot, and a bare :class:`DatasetSettings` of user targets given them (``targets``) again."""
    settings, target7 = (plan.settings, plan.targets) if isinstance(plan, DatasetPlan) else (plan, None)
    if not isinstance(settings, DatasetSettings):
        raise InputTypeError(f"n: expected a DatasetPlan of a DatasetSettings, got {type(settings).__name__}",
                             argument="n")
    if isinstance(robot, Robot):
        same = _robot_source(robot) == settings.robot and sha256_text(robot.urdf_xml) == settings.urdf_sha256
    elif isinstance(robot, (str, os.PathLike)):
        same = str(robot) == settings.robot or (Path(robot).is_file() and str(Path(robot).resolve()) == settings.robot)
    else:
        raise InputTypeError(f"robot: expected a Robot, a bundled name or a URDF path, got {type(robot).__name__}",
                             argument="robot")
    if not same:
        raise InputError(f"robot: {getattr(robot, 'name', str(robot))!r} is not the robot of the settings "
                         f"({settings.robot!r})", argument="robot")
    if isinstance(plan, DatasetPlan) and targets is not None:
        raise InputError("targets: given beside a DatasetPlan, which holds its targets", argument="targets")
    if target7 is None and targets is not None:
        if settings.targets_sha256 is None:
            raise InputError("targets: given for settings of drawn targets", argument="targets")
        from .piece import settings_robot

        target7 = _targets7(targets, settings_robot(settings))[: settings.n]
    want = settings.targets_sha256
    got = None if target7 is None else sha256_text(np.ascontiguousarray(target7).tobytes())
    if want != got:
        if got is None:
            raise InputError("targets: the settings were made for given targets; pass them again as targets=",
                             argument="targets")
        raise InputError(f"targets: not the targets the settings were made for (sha256 {got[:12]}... != "
                         f"{str(want)[:12]}...)", argument="targets")
    return settings, target7


def _run(directory: Path, settings: DatasetSettings, manifest: Manifest, target7: np.ndarray | None,
         engine: str, workers: int | None, address: str | None, progress: str) -> tuple[Manifest, int, int]:
    """Make the shards ``manifest`` lacks (the directory's lock held); returns the manifest as
    written, the shards and the rows this run wrote.

    Ctrl-C (or SIGTERM, which the CLI turns into one) once every shard is written, while the
    workers are being stopped, does not interrupt anything: the dataset is done."""
    # Planned lazily: the shards to do, and each shard's pieces, are computed as the engine asks
    # for tasks (it keeps a bounded window in flight), so a run of 10^12 targets starts at once.
    done_before = set(manifest.shards)
    todo = (s for s in range(settings.n_shards) if s not in done_before)
    tasks = (
        ((s, p), (settings, s, p, None if target7 is None else target7[a:b]))
        for s in todo
        for p, (a, b) in enumerate(settings.pieces(s))
    )
    bar = Progress(settings.n, manifest.targets, manifest.rows, manifest.solved, mode=progress)
    waiting: dict[int, dict[int, pa.Table]] = {}  # the shards in flight only
    written = rows_written = 0
    finished = False
    try:
        if not manifest.complete:  # a finished dataset starts no workers (nor a Ray cluster)
            with make_engine(engine, workers, address) as eng:
                for (s, p), table in eng.run(solve_piece, tasks):
                    waiting.setdefault(s, {})[p] = table
                    ok = table.column("success").to_numpy()
                    solved = len(np.unique(table.column("target_index").to_numpy()[ok]))
                    pieces = settings.pieces(s)
                    bar.update(pieces[p][1] - pieces[p][0], table.num_rows, solved)
                    if len(waiting[s]) == len(pieces):
                        parts = waiting.pop(s)
                        shard = pa.concat_tables([parts[i] for i in range(len(parts))])
                        shard = shard.replace_schema_metadata(shard_schema(settings, s).metadata)
                        record = write_shard(directory, s, shard)
                        write_manifest(directory, manifest.with_shard(record))
                        manifest = manifest.with_shard(record)  # only once it is on disk
                        written += 1
                        rows_written += shard.num_rows
        finished = True
    except KeyboardInterrupt:
        if not manifest.complete:
            raise
        finished = True
    finally:
        bar.close(summary=finished)
    return manifest, written, rows_written

