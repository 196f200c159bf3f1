"""One piece of a dataset: draw (or take) its targets, solve them, return its rows.

``solve_piece`` is the task every engine runs (inline, in a local process pool, or as a Ray task):
a pure function of its arguments, bit-identical wherever it runs on the same kind of device. Torch
runs it on one intra-op thread, because the thread count changes the order of float reductions
(and Ray workers run single-threaded anyway).
"""

from __future__ import annotations

import contextlib
import functools
import math
import warnings

import numpy as np
import pyarrow as pa
import torch

from ..errors import DatasetError, PrecisionWarning
from ..lie import matrix_to_pose7, pose7_to_matrix
from ..loading import load_robot
from ..robots import Robot, make_generator
from ..solver import solve
from ..solver.distinct import distinct_solutions
from ..tasks import kind_arguments
from .schema import rows_table
from .settings import DatasetSettings, piece_seeds, sha256_text
from .worlds import piece_worlds

__all__ = ["solve_piece", "task_arguments", "dataset_robot", "settings_robot", "draw_base_poses", "collision_arguments",
           "dataset_collision_task", "clear_configurations"]

_MAX_DRAW_ROUNDS = 50
"""Rounds of rejection sampling for collision-free configurations before giving up."""


@functools.lru_cache(maxsize=4)
def dataset_robot(
    robot: str, ee: str, base: str, dtype: str, device: str, urdf_sha256: str, locked: tuple = (),
    frames: tuple = (), floating: bool = False,
) -> Robot:
    """The robot of a dataset (cached per process), checked to be the URDF the dataset was made with;
    ``locked``: ``((name, value), ...)`` its locked joints; ``frames``: a whole-body dataset's end
    frames (loaded as a list: an ``F`` dimension), ``()`` for the single frame ``ee``; ``floating``:
    its base floats (a single-frame dataset's never does, whatever the bundled robot's default)."""
    r = load_robot(robot, ee=list(frames) if frames else ee, base=base, floating_base=bool(floating),
                   dtype=getattr(torch, dtype), device=device, locked=dict(locked) or None)
    if sha256_text(r.urdf_xml) != urdf_sha256:
        raise DatasetError(
            f"robot: the URDF of {robot!r} here (sha256 {sha256_text(r.urdf_xml)[:12]}...) is not the one "
            f"the dataset was made with (sha256 {urdf_sha256[:12]}...)"
        )
    return r


def task_arguments(task: dict) -> dict:
    """The ``solve`` (and ``frames_task``) keywords of a dataset's recorded ``task``: the kind of
    every frame (``kind_arguments``) and, in a whole-body dataset of a task list, each frame's own
    (``frame_options``)."""
    out = kind_arguments(task)
    if task.get("frame_options"):
        out["frame_options"] = {f: {k: tuple(v) if isinstance(v, list) else v for k, v in o.items()}
                                for f, o in task["frame_options"].items()}
    return out


def collision_arguments(collision: dict) -> dict:
    """``batchik.solve``'s collision keyword arguments from a dataset's recorded ``collision``
    settings (``{}``: none)."""
    if not collision:
        return {}
    return {"self_collision": bool(collision["self_collision"]), "world": collision["world"],
            "margin": float(collision["margin"]), "srdf": collision["srdf"]}


def check_srdf_hash(collision: dict) -> None:
    """Raise :class:`DatasetError` unless the recorded SRDF file is here with its recorded hash
    (workers and ``verify`` may run on another machine than the one that made the dataset)."""
    path = collision.get("srdf") if collision else None
    if path is None:
        return
    try:
        text = open(path, "rb").read()
    except OSError as exc:
        raise DatasetError(f"srdf: the dataset's SRDF {path!r} cannot be read here ({exc.strerror or exc})") from exc
    if sha256_text(text) != collision.get("srdf_sha256"):
        raise DatasetError(f"srdf: {path!r} here (sha256 {sha256_text(text)[:12]}...) is not the SRDF the dataset "
                           f"was made with (sha256 {str(collision.get('srdf_sha256'))[:12]}...)")


def dataset_collision_task(robot: Robot, rows: int, collision: dict, world=None):
    """The :class:`~batchik.tasks.collision.CollisionTask` of ``rows`` problems under a dataset's
    recorded ``collision`` settings (one world shared by every row, or ``world``: a
    :class:`~batchik.World` in its place, per-row of ``rows`` rows), or None when nothing is checked."""
    from ..collision import check_world
    from ..tasks.collision import collision_task

    args = collision_arguments(collision)
    if not args:
        return None
    shared = args.pop("world")
    return collision_task(robot, rows, world=world if world is not None else check_world("world", shared), **args)


def _clear_per_row(robot: Robot, collision: dict, world, m: int, gen) -> torch.Tensor:
    """:func:`clear_configurations` of a per-row ``world`` of ``m`` rows: row ``i``'s configuration
    clear in row ``i``'s world. All ``m`` drawn at once, then, round by round, the rows that collide
    drawn again (in row order); a row still colliding after the rounds keeps its last draw."""
    task = dataset_collision_task(robot, m, collision, world)
    q = robot.sample(m, generator=gen)
    pending = np.arange(m)
    for _ in range(_MAX_DRAW_ROUNDS):
        free, _ = robot.oracle.collisions(q[pending].double().cpu().numpy(), task.take(torch.as_tensor(pending)))
        pending = pending[~free]
        if not len(pending):
            break
        q[torch.as_tensor(pending, device=q.device)] = robot.sample(len(pending), generator=gen)
    return q


def clear_configurations(robot: Robot, collision: dict, m: int, generator, world=None) -> torch.Tensor:
    """``(m, dof)`` configurations uniform in the joint limits that are collision-free on the real
    meshes (Pinocchio + coal) under ``collision`` (a dataset's recorded settings, or
    ``batchik.solve``'s keyword arguments ``self_collision``/``world``/``margin``/``srdf``):
    rejection sampling, the same ``generator`` giving the same draws. Raises
    :class:`DatasetError` when too few draws are clear (a scene that fills the workspace).
    ``world``: a per-row :class:`~batchik.World` of ``m`` rows in place of the recorded world, each
    configuration clear in its own row (see :func:`_clear_per_row`: no error, a row that stays
    blocked keeps a colliding draw)."""
    gen = make_generator(generator, robot.device)
    if world is not None and world.per_row:
        return _clear_per_row(robot, collision, world, m, gen)
    one = dataset_collision_task(robot, 1, collision, world)
    if one is None:
        return robot.sample(m, generator=gen)
    kept: list[torch.Tensor] = []
    have = drawn = 0
    for _ in range(_MAX_DRAW_ROUNDS):
        if have >= m:
            break
        k = max(16, 2 * (m - have))
        q = robot.sample(k, generator=gen)
        free, _ = robot.oracle.collisions(q.double().cpu().numpy(), one.take(torch.zeros(k, dtype=torch.long)))
        kept.append(q[torch.as_tensor(free, device=q.device)])
        have += int(free.sum())
        drawn += k
    if have < m:
        _too_few(collision, m, have, drawn)
    return torch.cat(kept)[:m]


def _too_few(collision: dict, m: int, have: int, drawn: int):
    margin = float(collision.get("margin", 0.0))
    raise DatasetError(
        f"cannot draw {m:,} targets from collision-free configurations: only {have:,} of {drawn:,} random "
        f"ones are clear (margin {margin:g} m); a link that never moves, such as the base, within the margin "
        "of an obstacle or of another link makes every configuration collide"
    )


def _clear_floating(robot: Robot, collision: dict, base_sampling: dict, m: int, gen,
                    world=None) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`clear_configurations` of a floating base: ``(m, dof)`` configurations and ``(m, 7)``
    base poses (:func:`draw_base_poses`), each round's drawn one after the other from ``gen``, that
    are clear together (the world's obstacles are in the world frame), judged on the solver robot
    (the base's coordinates in front of the joints) as ``solve`` judges. ``world``: a per-row world
    of ``m`` rows, each pair clear in its own row (as :func:`_clear_per_row`)."""
    from ..kinematics import base_coordinates

    solver = robot.solver_robot
    if world is not None and world.per_row:
        task = dataset_collision_task(solver, m, collision, world)
        q = robot.sample(m, generator=gen)
        base = draw_base_poses(base_sampling, m, gen, robot.device)
        pending = np.arange(m)
        for _ in range(_MAX_DRAW_ROUNDS):
            x = torch.cat([base_coordinates(base[pending]).to(q.dtype), q[pending]], dim=1)
            free, _ = solver.oracle.collisions(x.double().cpu().numpy(), task.take(torch.as_tensor(pending)))
            pending = pending[~free]
            if not len(pending):
                break
            rows = torch.as_tensor(pending, device=q.device)
            q[rows] = robot.sample(len(pending), generator=gen)
            base[rows] = draw_base_poses(base_sampling, len(pending), gen, robot.device)
        return q, base
    one = dataset_collision_task(solver, 1, collision)
    kept_q, kept_b = [], []
    have = drawn = 0
    for _ in range(_MAX_DRAW_ROUNDS):
        if have >= m:
            break
        k = max(16, 2 * (m - have))
        q = robot.sample(k, generator=gen)
        base = draw_base_poses(base_sampling, k, gen, robot.device)
        x = torch.cat([base_coordinates(base).to(q.dtype), q], dim=1)
        free, _ = solver.oracle.collisions(x.double().cpu().numpy(), one.take(torch.zeros(k, dtype=torch.long)))
        free = torch.as_tensor(free, device=q.device)
        kept_q.append(q[free])
        kept_b.append(base[free])
        have += int(free.sum())
        drawn += k
    if have < m:
        _too_few(collision, m, have, drawn)
    return torch.cat(kept_q)[:m], torch.cat(kept_b)[:m]


def _drop_colliding(robot: Robot, collision: dict, sols, world=None):
    """``sols`` (:class:`DistinctSolutions`) without the successful rows that collide (coal), where
    ``distinct_solutions`` judged poses only (``sols.collision_free`` None; ``world``: the piece's
    per-row world, one row per target). A target left with no row keeps its first one, marked failed;
    solution indices are renumbered 0, 1, ... within each target."""
    if not sols.success.any() or sols.collision_free is not None:
        return sols  # (distinct_solutions judged the solve's collision task on the meshes already)
    if world is not None and world.per_row:
        world = world.take(sols.target_index[sols.success])
    task = dataset_collision_task(robot, int(sols.success.sum()), collision, world)
    if task is None:
        return sols
    ok = sols.success.copy()
    free, _ = robot.oracle.collisions(sols.q[ok], task)
    ok[np.nonzero(ok)[0][~free]] = False
    keep = ok.copy()
    ti = sols.target_index
    first = np.r_[True, ti[1:] != ti[:-1]]
    has = np.zeros(ti.max() + 1 if len(ti) else 0, dtype=bool)
    has[ti[keep]] = True
    keep |= first & ~has[ti]  # a target without a clear success keeps one (failed) row
    ti = ti[keep]
    start = np.r_[True, ti[1:] != ti[:-1]]
    run_start = np.maximum.accumulate(np.where(start, np.arange(len(ti)), 0))
    return type(sols)(
        target_index=ti, solution_index=(np.arange(len(ti)) - run_start).astype(np.int32), q=sols.q[keep],
        success=ok[keep], pos_err=sols.pos_err[keep], rot_err=sols.rot_err[keep],
    )


@contextlib.contextmanager
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def settings_robot(settings: DatasetSettings, dtype: str | None = None, device: str | None = None) -> Robot:
    """:func:`dataset_robot` of a dataset's ``settings`` (in ``dtype`` on ``device``, default the
    recorded ones)."""
    return dataset_robot(
        settings.robot, settings.ee, settings.base, dtype or settings.dtype, device or settings.device,
        settings.urdf_sha256, tuple(settings.locked.items()), tuple(settings.frames), settings.floating_base,
    )


def draw_base_poses(base_sampling: dict, m: int, generator: torch.Generator, device) -> torch.Tensor:
    """``(m, 7)`` float64 ``[x, y, z, qx, qy, qz, qw]`` floating-base poses drawn as a dataset's
    ``base_sampling`` says, from ``generator`` (after the configurations): the position uniform in
    the box ``[lo, hi]`` (``lo + u * (hi - lo)``, ``u`` uniform in [0, 1)^3), then the orientation:
    ``"uniform"`` on SO(3) (a standard normal 4-vector normalised, sign flipped so that ``qw >= 0``),
    ``"yaw"`` about the world's z axis (the angle uniform in [-pi, pi)), ``"identity"`` (nothing drawn)."""
    lo, hi = (torch.tensor(v, dtype=torch.float64, device=device) for v in base_sampling["box"])
    pos = lo + torch.rand(m, 3, generator=generator, dtype=torch.float64, device=device) * (hi - lo)
    kind = base_sampling["rotation"]
    if kind == "uniform":
        quat = torch.randn(m, 4, generator=generator, dtype=torch.float64, device=device)
        quat = quat / quat.norm(dim=1, keepdim=True)
        quat = torch.where(quat[:, 3:] < 0, -quat, quat)
    elif kind == "yaw":
        yaw = math.pi * (2 * torch.rand(m, generator=generator, dtype=torch.float64, device=device) - 1)
        zero = torch.zeros_like(yaw)
        quat = torch.stack([zero, zero, torch.sin(yaw / 2), torch.cos(yaw / 2)], dim=1)
    elif kind == "identity":
        quat = torch.zeros(m, 4, dtype=torch.float64, device=device)
        quat[:, 3] = 1.0
    else:
        raise DatasetError(f"base_sampling: unknown rotation {kind!r}")
    return torch.cat([pos, quat], dim=1)


def _drawn_targets(settings: DatasetSettings, m: int, target_seed: int, world=None) -> torch.Tensor:
    """The float64 FK of ``m`` configurations uniform in the joint limits (collision-free under the
    dataset's collision settings), ``(m, 7)``; in a whole-body dataset every frame's ``(m, F, 7)``,
    with a floating base placed by :func:`draw_base_poses` (from the same generator, after the
    configurations); ``world``: the piece's per-row world (each configuration clear in its row's)."""
    robot64 = settings_robot(settings, "float64")
    if settings.collision and settings.floating_base:  # clear configurations at clear base poses
        q, base = _clear_floating(robot64, settings.collision, settings.base_sampling, m,
                                  make_generator(target_seed, robot64.device), world)
        return matrix_to_pose7(robot64.fk(q, base))
    if settings.collision:  # FK of collision-free configurations: targets a clear answer reaches
        return matrix_to_pose7(robot64.fk(clear_configurations(robot64, settings.collision, m, target_seed, world)))
    if not settings.floating_base:
        return matrix_to_pose7(robot64.fk(robot64.sample(m, generator=target_seed)))
    gen = make_generator(target_seed, robot64.device)
    q_true = robot64.sample(m, generator=gen)
    return matrix_to_pose7(robot64.fk(q_true, draw_base_poses(settings.base_sampling, m, gen, robot64.device)))


def solve_piece(settings: DatasetSettings, shard: int, piece: int, targets: np.ndarray | None = None) -> pa.Table:
    """Rows of piece ``piece`` of shard ``shard`` (see :meth:`DatasetSettings.pieces`).

    Args:
        settings: the dataset's settings.
        shard, piece: which piece; its randomness derives from ``(settings.seed, shard, piece)``.
        targets: ``(m, 7)`` float64 ``[x, y, z, qx, qy, qz, qw]`` poses of the piece's targets
            (``(m, F, 7)`` in a whole-body dataset), or None to draw them: FK (float64) of
            configurations uniform in the joint limits (a floating base's pose drawn too, see
            :func:`draw_base_poses`).

    Returns:
        A ``pyarrow.Table`` in the shard schema, targets in order, best solution first.
    """
    start, stop = settings.pieces(shard)[piece]
    m = stop - start
    check_srdf_hash(settings.collision)
    robot = settings_robot(settings)
    target_seed, solver_seed = piece_seeds(settings.seed, shard, piece)
    collision = collision_arguments(settings.collision)
    world = world_index = None
    if settings.collision.get("worlds"):  # each target its own obstacles
        world, world_index = piece_worlds(settings.collision, settings.seed, shard, piece, m, start)
        collision["world"] = world
    with _one_thread():
        if targets is None:
            pose7 = _drawn_targets(settings, m, target_seed, world)
        else:
            # a copy: the arrays Ray hands over are read-only
            pose7 = torch.tensor(np.asarray(targets, dtype=np.float64), device=robot.device)
        shape = (m, settings.n_frames, 7) if settings.whole_body else (m, 7)
        if pose7.shape != shape:
            raise DatasetError(
                f"targets: piece {piece} of shard {shard} needs {shape} poses, got {tuple(pose7.shape)}"
            )
        poses = pose7_to_matrix(pose7)  # (m, 4, 4) or (m, F, 4, 4) float64, exactly the stored targets
        with warnings.catch_warnings():  # generate_dataset has warned once already
            warnings.simplefilter("ignore", PrecisionWarning)
            res = solve(robot, poses, settings.solve, threads=1, generator=solver_seed, **task_arguments(settings.task),
                        **collision)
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
                base_pose=None if res.base_pose is None else res.base_pose.double().cpu().numpy(),
                world_index=world_index,
            )
        sols = _drop_colliding(robot, settings.collision,
                               distinct_solutions(robot, poses, res, tol=settings.distinct_tol,
                                                  k=settings.max_solutions), world)
        return rows_table(
            settings,
            target_index=start + sols.target_index,
            solution_index=sols.solution_index,
            target=pose7_np[sols.target_index],
            q=sols.q,
            success=sols.success,
            pos_err=sols.pos_err,
            rot_err=sols.rot_err,
            base_pose=sols.base_pose,
            world_index=None if world_index is None else world_index[sols.target_index],
        )
