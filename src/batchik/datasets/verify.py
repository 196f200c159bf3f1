"""``verify_dataset``: re-check every row of a dataset with Pinocchio in float64."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from ..kinematics import base_coordinates
from ..lie import pose7_to_matrix
from ..tasks import frame_task, frames_task, kind_arguments
from .generate import problem_differences
from .manifest import DATA, file_sha256, is_legacy, read_manifest, shard_file
from .piece import check_srdf_hash, dataset_collision_task, settings_robot, task_arguments
from .progress import plural
from .schema import BASE_POSE, WORLD_INDEX, column_numpy, dataset_columns, shard_schema
from .worlds import file_rows_world, piece_worlds

__all__ = ["verify_dataset", "VerifyReport", "RowFailure"]

_ERR_AGREE = 1e-9
"""Recorded and recomputed errors agree to this [m, rad] (both are Pinocchio float64 of the same q)."""
_UNIT_QUAT = 1e-9
"""A recorded base pose's quaternion has unit norm to this."""


@dataclass(frozen=True)
class RowFailure:
    """A row that fails its recorded tolerance or whose recorded values are not what Pinocchio finds
    (``pos_err``, ``rot_err``: Pinocchio's, the worst frame's in a whole-body dataset)."""

    shard: int
    target_index: int
    solution_index: int
    pos_err: float
    rot_err: float
    reason: str


@dataclass(frozen=True)
class VerifyReport:
    """The outcome of :func:`verify_dataset`.

    Attributes:
        path: the dataset directory.
        n_shards: shards the dataset has (finished or not).
        shards_checked: shards read and re-judged.
        bad_shards: ``{shard: reason}`` missing, altered (hash), unreadable or malformed shards,
            and the shards not finished yet.
        rows, targets: rows and distinct targets re-judged.
        solved_targets: targets with at least one row that succeeds on re-judging.
        recorded_failures: rows recorded with ``success`` False (failed targets keep a row).
        failures: rows recorded as successes that fail the recorded tolerances now, and rows
            whose recorded ``success``/``pos_err``/``rot_err`` disagree with Pinocchio's
            (first 100 listed; ``n_failures`` counts all).
        pos_err, rot_err: percentiles ``{"p50", "p90", "p99", "max"}`` of the recomputed errors
            of all rows [m], [rad] (of every frame of every row in a whole-body dataset).
        pos_tol, rot_tol: the recorded tolerances.
        collision: the recorded collision settings (``{}``: none checked).
        colliding_rows: rows whose ``q`` collides on the real meshes (Pinocchio + coal, the
            recorded pairs, world and margin), recorded failures included; a recorded success
            among them is a failure.
        problem: in a dataset made from a task list, how its recorded settings differ from the
            list's translation (``generate.problem_differences``); ``[]`` when they agree.
        stray_files: files (and folders) in the shards' folder that the manifest does not list,
            relative to the directory (``data/shard-00001 (copy).parquet``): a Parquet reader of
            the folder would read their rows too. Hidden names (``.NAME``: a killed run's
            temporaries) are not counted: readers skip them.
    """

    path: Path
    n_shards: int
    shards_checked: int
    bad_shards: dict[int, str]
    rows: int
    targets: int
    solved_targets: int
    recorded_failures: int
    n_failures: int
    failures: list[RowFailure] = field(default_factory=list)
    pos_err: dict[str, float] = field(default_factory=dict)
    rot_err: dict[str, float] = field(default_factory=dict)
    pos_tol: float = float("nan")
    rot_tol: float | None = None
    collision: dict = field(default_factory=dict)
    colliding_rows: int = 0
    stray_files: list[str] = field(default_factory=list)
    problem: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when every shard is there and intact, every row is what it says, the shards'
        folder holds nothing else, and a recorded task list translates to the recorded settings."""
        return not self.bad_shards and self.n_failures == 0 and not self.stray_files and not self.problem

    def lines(self) -> list[str]:
        """A human-readable report."""
        rot = "position only" if self.rot_tol is None else f"rot_tol {self.rot_tol:g} rad"
        out = [
            f"dataset {self.path}: {self.shards_checked:,}/{plural(self.n_shards, 'shard')} checked, "
            f"{plural(self.rows, 'row')}, {plural(self.targets, 'target')} (pos_tol {self.pos_tol:g} m, {rot}; "
            "re-judged by Pinocchio in float64)",
            f"  solved     {plural(self.solved_targets, 'target')}"
            + (f" ({100 * self.solved_targets / self.targets:.2f}%)" if self.targets else "")
            + f"; {plural(self.recorded_failures, 'row')} recorded as failed",
        ]
        if self.collision:
            c = self.collision
            what = " and ".join(x for x in ("self" if c.get("self_collision") else "",
                                            "world" if c.get("world") is not None else "",
                                            "per-row worlds" if c.get("worlds") else "") if x)
            out.append(f"  collision  {what} (margin {c.get('margin', 0.0):g} m), re-checked by Pinocchio + coal: "
                       f"{plural(self.colliding_rows, 'row')} collide")
        for name, unit, p in (("pos_err", "m", self.pos_err), ("rot_err", "rad", self.rot_err)):
            if p:
                out.append(f"  {name:10} p50 {p['p50']:.2e} {unit}  p90 {p['p90']:.2e}  p99 {p['p99']:.2e}  "
                           f"max {p['max']:.2e}")
        for line in self.problem:
            out.append(f"  BAD TASKS  {line}")
        for s, why in sorted(self.bad_shards.items()):
            out.append(f"  BAD SHARD  {s}: {why}")
        for name in self.stray_files:
            out.append(f"  STRAY FILE {name}: not a shard of the manifest (a Parquet reader of the folder would "
                       "read it too); move it out of the dataset")
        for f in self.failures:
            out.append(f"  BAD ROW    shard {f.shard}, target {f.target_index}, solution {f.solution_index}: "
                       f"{f.reason} (pos_err {f.pos_err:.3e} m, rot_err {f.rot_err:.3e} rad)")
        if self.n_failures > len(self.failures):
            out.append(f"  ... {plural(self.n_failures - len(self.failures), 'more bad row')}")
        stray = f", {plural(len(self.stray_files), 'stray file')}" if self.stray_files else ""
        stray += ", the task list differs from the settings" if self.problem else ""
        out.append("  OK" if self.ok else f"  FAILED: {plural(len(self.bad_shards), 'bad shard')}, "
                   f"{plural(self.n_failures, 'bad row')}{stray}")
        return out


def _describe_field(f: pa.Field) -> str:
    return f"{f.type}{'' if f.nullable else ' not null'}"


def _schema_difference(actual: pa.Schema, expected: pa.Schema, settings) -> str:
    """How a shard's schema differs from the dataset's, in one line: the columns when they differ,
    else the first column whose type or nullability does (the names alone would read the same)."""
    if actual.names != expected.names:
        return f"schema {actual.names} is not the dataset's {list(dataset_columns(settings))}"
    for a, e in zip(actual, expected):
        if a.equals(e):
            continue
        if a.type.equals(e.type):
            null = {True: "nullable", False: "not null"}
            return (f"column {a.name!r} is {null[a.nullable]} (nullable={a.nullable}), "
                    f"the dataset's is {null[e.nullable]}")
        return f"column {a.name!r} is {_describe_field(a)}, the dataset's is {_describe_field(e)}"
    return f"schema {actual} is not the dataset's {expected}"  # (not reached: equal fields make equal schemas)


def _stray_files(directory: Path, manifest) -> list[str]:
    """The entries of the shards' folder that the manifest does not list (hidden names aside)."""
    listed = {rec.file for rec in manifest.shards.values()}
    if is_legacy(directory):  # shards beside the manifest: the folder holds other files too
        found = [p.name for p in directory.glob("*.parquet")]
    else:
        folder = directory / DATA
        found = [f"{DATA}/{p.name}" for p in folder.iterdir()] if folder.is_dir() else []
    return sorted(f for f in found if f not in listed and not Path(f).name.startswith("."))


def _check_structure(table: pa.Table, settings, shard: int) -> str | None:
    """Why a shard's table is not the shard it should be, or None."""
    expected = shard_schema(settings, shard)
    if not table.schema.equals(expected, check_metadata=False):
        return _schema_difference(table.schema, expected, settings)
    meta = table.schema.metadata or {}
    for key in (b"batchik.joint_names", b"batchik.frames", b"batchik.floating_base"):
        if meta.get(key) != expected.metadata.get(key):
            return f"its {key.decode()} metadata is not the manifest's"
    start, stop = settings.shard_range(shard)
    ti = column_numpy(table, "target_index")
    si = column_numpy(table, "solution_index")
    targets = np.unique(ti)
    if len(ti) and (np.any(np.diff(ti) < 0) or targets[0] != start or targets[-1] != stop - 1
                    or len(targets) != stop - start):
        return f"target_index does not run through {start}..{stop - 1} in order"
    first = np.r_[True, ti[1:] != ti[:-1]] if len(ti) else np.zeros(0, bool)
    run_start = np.maximum.accumulate(np.where(first, np.arange(len(ti)), 0)) if len(ti) else first
    if np.any(si != np.arange(len(ti)) - run_start):
        return "solution_index is not 0, 1, ... within each target (rows doubled or lost)"
    return None


def _per_row_collisions(st, shard: int, table: pa.Table, x: np.ndarray, robot) -> tuple[np.ndarray, np.ndarray]:
    """``free (R,)``: each row's ``x`` clear in its own world (re-drawn from the sampler spec, or
    the file's world at the row's ``world_index``), and ``wrong (R,)``: a ``world_index`` that is
    not the one drawn for its target. Piece by piece: the judge's collision models of one piece's
    worlds at a time."""
    ti = column_numpy(table, "target_index")
    wi = column_numpy(table, WORLD_INDEX) if WORLD_INDEX in table.column_names else None
    count = int(st.collision["worlds"]["count"]) if wi is not None else 0  # (a sampler's count is [lo, hi])
    free, wrong = np.ones(len(ti), dtype=bool), np.zeros(len(ti), dtype=bool)
    for p, (a, b) in enumerate(st.pieces(shard)):
        rows = np.nonzero((ti >= a) & (ti < b))[0]
        if not len(rows):
            continue
        drawn, expect = piece_worlds(st.collision, st.seed, shard, p, b - a, a)
        if expect is None:
            worlds = drawn.take(ti[rows] - a)
        else:
            wrong[rows] = (wi[rows] != expect[ti[rows] - a]) | (wi[rows] < 0) | (wi[rows] >= count)
            worlds = file_rows_world(st.collision, np.clip(wi[rows], 0, count - 1))
        free[rows], _ = robot.oracle.collisions(x[rows], dataset_collision_task(robot, len(rows), st.collision, worlds))
    return free, wrong


def verify_dataset(directory: str | Path) -> VerifyReport:
    """Re-check every row of the dataset in ``directory`` with Pinocchio in float64.

    Each finished shard's file must exist, match the SHA-256 in the manifest, read as Parquet in
    the dataset's schema and hold the shard's targets in order; each row's ``q`` is re-judged
    against its ``target`` at the recorded tolerances, and, in a dataset made with collision
    checking, on the real collision meshes (Pinocchio + coal, the recorded self-collision pairs,
    world and margin): a recorded success that collides is a failure. Raises :class:`DatasetError` only when
    ``directory`` is not a dataset; everything else is reported.

    A whole-body dataset's rows are judged frame by frame (every frame within its tolerances, the
    joints within their limits) and, for a floating base, with the recorded ``base_pose`` as
    Pinocchio's free flyer (``robot.solver_robot``'s oracle); a ``base_pose`` that is not finite
    with a unit quaternion is a failure.
    """
    directory = Path(directory)
    manifest = read_manifest(directory)
    st = manifest.settings
    cfg = st.solve
    rot_tol = None if cfg.position_only else cfg.rot_tol
    robot64 = settings_robot(st, "float64", "cpu")
    oracle = robot64.solver_robot.oracle  # robot64's own for a fixed base
    check_srdf_hash(st.collision)
    collides_rows = 0
    bad: dict[int, str] = {}
    failures: list[RowFailure] = []
    n_failures = rows = n_targets = solved = recorded_failed = checked = 0
    pos_all, rot_all = [], []
    for s in range(st.n_shards):
        rec = manifest.shards.get(s)
        if rec is None:
            bad[s] = "not finished (missing from the manifest)"
            continue
        path = directory / rec.file
        if rec.file not in (shard_file(s), shard_file(s, legacy=True)) or not path.is_file():
            bad[s] = f"file {rec.file} is missing"
            continue
        if file_sha256(path) != rec.sha256:
            bad[s] = f"file {rec.file} was altered (SHA-256 differs from the manifest's)"
            continue
        try:
            table = pq.read_table(path)
        except (pa.ArrowException, OSError) as exc:
            bad[s] = f"file {rec.file} is not readable Parquet: {exc}"
            continue
        why = _check_structure(table, st, s)
        if why is None and table.num_rows != rec.rows:
            why = f"{plural(table.num_rows, 'row')}, the manifest says {rec.rows:,}"
        if why is not None:
            bad[s] = why
            continue
        checked += 1
        q = column_numpy(table, "q")
        T = pose7_to_matrix(torch.from_numpy(column_numpy(table, "target")))  # (R, 4, 4) or (R, F, 4, 4)
        bad_base = np.zeros(len(q), dtype=bool)
        if st.whole_body:
            task = frames_task(T, st.frames, pos_tol=cfg.pos_tol, rot_tol=cfg.rot_tol, pos_weight=cfg.pos_weight,
                               rot_weight=cfg.rot_weight, **task_arguments(st.task))
            x = q
            if st.floating_base:
                base = column_numpy(table, BASE_POSE)
                bad_base = ~np.isfinite(base).all(1) | (np.abs(np.linalg.norm(base[:, 3:], axis=1) - 1) > _UNIT_QUAT)
                base[bad_base] = [0, 0, 0, 0, 0, 0, 1]  # judged anyway, and failed below
                x = np.concatenate([base_coordinates(torch.from_numpy(base)).numpy(), q], axis=1)
            v = oracle.judge(x, task, cfg.pos_tol, task.rot_tol(cfg.rot_tol))
            v = replace(v, success=v.success & ~bad_base)
        else:
            task = frame_task(T, pos_weight=cfg.pos_weight, rot_weight=cfg.rot_weight, **kind_arguments(st.task))
            v = oracle.judge(q, task, cfg.pos_tol, task.rot_tol(cfg.rot_tol))
        collides = np.zeros(len(q), dtype=bool)
        ti = column_numpy(table, "target_index")
        wrong_world = np.zeros(len(q), dtype=bool)
        if st.collision:  # every row's q on the real meshes (coal); a success must be clear
            # on the solver robot (a floating base's coordinates in front of the joints), as solve judges
            xq = x if st.whole_body else q
            if st.collision.get("worlds"):
                free, wrong_world = _per_row_collisions(st, s, table, xq, robot64.solver_robot)
            else:
                free, _ = oracle.collisions(xq, dataset_collision_task(robot64.solver_robot, len(q), st.collision))
            collides = ~free
            v = replace(v, success=v.success & free)
        ok_rec = column_numpy(table, "success")
        pe_rec, re_rec = column_numpy(table, "pos_err"), column_numpy(table, "rot_err")
        differ = ~np.isclose(pe_rec, v.pos_err, rtol=1e-6, atol=_ERR_AGREE) | ~np.isclose(
            re_rec, v.rot_err, rtol=1e-6, atol=_ERR_AGREE
        )
        lies = (ok_rec != v.success) | bad_base | wrong_world | (differ.any(-1) if differ.ndim == 2 else differ)
        pe_row = v.pos_err.max(-1) if v.pos_err.ndim == 2 else v.pos_err  # the worst frame's
        re_row = v.rot_err.max(-1) if v.rot_err.ndim == 2 else v.rot_err
        si = column_numpy(table, "solution_index")
        for r in np.nonzero(lies)[0]:
            n_failures += 1
            if len(failures) < 100:
                if bad_base[r]:
                    reason = "base_pose is not a finite pose with a unit quaternion"
                elif wrong_world[r]:
                    reason = "world_index is not the world drawn for this target"
                elif ok_rec[r] and collides[r]:
                    reason = "recorded as a success, collides (Pinocchio + coal on the collision meshes)"
                elif ok_rec[r] and not v.success[r]:
                    reason = "recorded as a success, fails its tolerance"
                else:
                    reason = "recorded values differ from Pinocchio's"
                failures.append(RowFailure(s, int(ti[r]), int(si[r]), float(pe_row[r]), float(re_row[r]), reason))
        rows += len(q)
        n_targets += len(np.unique(ti))
        solved += len(np.unique(ti[v.success]))
        recorded_failed += int((~ok_rec).sum())
        collides_rows += int(collides.sum())
        pos_all.append(v.pos_err.ravel())
        rot_all.append(v.rot_err.ravel())

    def pct(chunks) -> dict[str, float]:
        if not chunks or not sum(len(c) for c in chunks):
            return {}
        x = np.concatenate(chunks)
        return {"p50": float(np.quantile(x, 0.5)), "p90": float(np.quantile(x, 0.9)),
                "p99": float(np.quantile(x, 0.99)), "max": float(x.max())}

    return VerifyReport(
        path=directory, n_shards=st.n_shards, shards_checked=checked, bad_shards=bad, rows=rows,
        targets=n_targets, solved_targets=solved, recorded_failures=recorded_failed, n_failures=n_failures,
        failures=failures, pos_err=pct(pos_all), rot_err=pct(rot_all), pos_tol=cfg.pos_tol, rot_tol=rot_tol,
        collision=dict(st.collision), colliding_rows=collides_rows, stray_files=_stray_files(directory, manifest),
        problem=problem_differences(st),
    )
