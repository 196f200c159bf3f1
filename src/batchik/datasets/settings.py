"""``DatasetSettings``: everything that decides a dataset's content, and how it is split into work.

A dataset of ``n`` targets is cut into shards of ``shard_size`` targets (one Parquet file each), and
each shard into pieces of ``batch_size`` targets (one task for an engine, one batched solve). The
randomness of a piece (its targets and its solver seeds) derives from ``(seed, shard, piece)`` only,
so pieces can run anywhere, in any order, and a resumed run repeats exactly what an uninterrupted
one would have done.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from ..solver.config import SolveConfig

__all__ = ["DatasetSettings", "Pieces", "SOLUTION_MODES", "BASE_ROTATIONS", "BASE_BOX", "piece_seeds", "sha256_text"]

SOLUTION_MODES = ("best", "all")

BASE_ROTATIONS = ("uniform", "yaw", "identity")
"""How a floating base's orientation is drawn: uniform on SO(3), uniform yaw about the world's z
axis (the base upright), or the identity."""

BASE_BOX = ((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
"""The default box ``(lo, hi)`` [m] a floating base's position is drawn uniformly in."""

_WHOLE_BODY_KEYS = ("frames", "floating_base", "base_sampling")
"""Settings recorded only in a whole-body dataset: a single-frame dataset's JSON stays as before."""


@dataclass(frozen=True)
class DatasetSettings:
    """The recorded settings of a dataset (the manifest's ``"settings"``); a resume must match them.

    Attributes:
        robot: a bundled robot name or the URDF path the workers load.
        urdf_sha256: SHA-256 of the URDF text (workers check it: same robot everywhere).
        ee, base: end frame and base link of the chain; targets are ``ee`` poses in ``base``
            (a whole-body dataset: ``ee`` is the first of ``frames``).
        joint_names: ``(dof,)`` the order of the ``q`` column.
        dtype: the solver's dtype, ``"float32"`` or ``"float64"``.
        device: the solver's torch device (``"cpu"``, ``"cuda:0"``...).
        n: number of targets (rows with ``solutions="best"``; at least as many with ``"all"``).
        shard_size: targets per shard (per Parquet file).
        batch_size: targets per piece (one engine task, one batched solve).
        solutions: ``"best"`` (one row per target) or ``"all"`` (every distinct solution found).
        seed: the root of every random draw.
        targets_sha256: SHA-256 of the user's ``(n, 7)`` float64 targets; ``None`` when targets
            are drawn (FK of configurations uniform in the limits).
        distinct_tol: with ``solutions="all"``, two solutions closer than this (largest joint
            difference, continuous joints modulo 2 pi) are one [rad or m].
        solve: the :class:`SolveConfig` of every piece's solve.
        batchik_version: the version that wrote the dataset.
        task: the target kind, as ``batchik.solve``'s keyword arguments in JSON values:
            ``{}`` (full pose), ``{"free_axis": "z"}``, ``{"pos_bounds": [lo, hi], "rot_bounds":
            [lo, hi]}`` (each a 3-list); every piece solves, and ``verify`` re-judges, this kind.
        locked: ``{joint name: value [rad or m]}`` the robot's locked joints (asked for and
            zero-range); ``joint_names`` excludes them. Empty in datasets from before locking.
        collision: what every row must be clear of, ``{}`` when nothing is checked (and in
            datasets from before collision checking), else ``{"self_collision": bool, "world":
            World.to_dict() or None, "margin": [m], "srdf": the SRDF path given or None,
            "srdf_sha256": its SHA-256 or None}``, and with per-row worlds ``"worlds"``: ``{"file":
            path, "sha256", "count": K}``, a sampler spec, or ``{"rows": [world dicts], "count": n}``
            (target ``i`` in row ``i``, :mod:`batchik.datasets.worlds`); every
            piece solves with it (a row succeeds only collision-free, judged by Pinocchio + coal),
            drawn targets are FK of collision-free configurations (each in its row's world), and
            ``verify`` re-checks every row with coal.
        frames: ``(F,)`` the end frames of a whole-body dataset (a robot loaded with a list of
            frames, or with a floating base), in ``robot.frames`` order: targets are ``(F, 7)``
            per row and errors ``(F,)``; ``()`` for the single-frame layout (one ``ee``).
        floating_base: the robot's root link floats in the world (targets in the world frame, a
            ``base_pose`` column); only True in a whole-body dataset.
        base_sampling: how drawn targets place a floating base, ``{"box": [lo, hi]`` (each a
            3-list [m]: the position uniform in that box), ``"rotation": "uniform" | "yaw" |
            "identity"}`` (see :data:`BASE_ROTATIONS`); ``{}`` for a fixed base or user targets.
        problem: the task list the dataset was made from (``generate_dataset(tasks=...)``), in a
            problem file's JSON form (``batchik.problem.problem_json``); None (not recorded) when
            made from keywords. The other settings are its translation, which ``verify`` re-checks.
        max_solutions: with ``solutions="all"``, at most this many rows per target: the spread pick
            of ``distinct_solutions(k=max_solutions)`` (the best, then greedy farthest-point by the
            summed joint distance), not the lowest-error ones; None (not recorded): every distinct
            solution.

    ``frames``, ``floating_base`` and ``base_sampling`` are recorded (in the manifest and the
    schema metadata's ``batchik.settings``) only in a whole-body dataset, so a single-frame
    dataset's files are byte-for-byte those of before them.
    """

    robot: str
    urdf_sha256: str
    ee: str
    base: str
    joint_names: tuple[str, ...]
    dtype: str
    device: str
    n: int
    shard_size: int
    batch_size: int
    solutions: str
    seed: int
    targets_sha256: str | None
    distinct_tol: float
    solve: SolveConfig
    batchik_version: str
    locked: dict[str, float] = field(default_factory=dict)
    task: dict = field(default_factory=dict)
    collision: dict = field(default_factory=dict)
    frames: tuple[str, ...] = ()
    floating_base: bool = False
    base_sampling: dict = field(default_factory=dict)
    problem: list | None = None
    max_solutions: int | None = None

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def whole_body(self) -> bool:
        """Targets ``(F, 7)`` and errors ``(F,)`` per row (several frames or a floating base)."""
        return bool(self.frames)

    @property
    def n_frames(self) -> int:
        """``F`` (1 in the single-frame layout)."""
        return len(self.frames) or 1

    @property
    def n_shards(self) -> int:
        return math.ceil(self.n / self.shard_size)

    def shard_range(self, shard: int) -> tuple[int, int]:
        """Global target indices ``[start, stop)`` of a shard."""
        start = shard * self.shard_size
        return start, min(self.n, start + self.shard_size)

    def pieces(self, shard: int) -> Pieces:
        """Global target ranges ``[start, stop)`` of a shard's pieces, in order: a sequence that
        computes each from its index (a shard of 10^12 targets in pieces of one costs nothing)."""
        start, stop = self.shard_range(shard)
        return Pieces(start, stop, self.batch_size)

    def to_json(self) -> dict:
        """A JSON-ready dict (the solve config as a dict of its fields)."""
        d = asdict(self)
        d["joint_names"] = list(self.joint_names)
        if self.whole_body:
            d["frames"] = list(self.frames)
        else:
            for k in _WHOLE_BODY_KEYS:
                del d[k]
        if self.problem is None:  # a dataset of keywords: its JSON as before task lists
            del d["problem"]
        if self.max_solutions is None:  # uncapped: the JSON of before the cap
            del d["max_solutions"]
        return d

    @classmethod
    def from_json(cls, d: dict) -> DatasetSettings:
        names = {f.name for f in fields(cls)}
        d = {k: v for k, v in d.items() if k in names}
        d["joint_names"] = tuple(d["joint_names"])
        d["frames"] = tuple(d.get("frames", ()))
        d["solve"] = SolveConfig(**d["solve"])
        return cls(**d)

    def differences(self, other: DatasetSettings) -> list[str]:
        """``"key: this != other"`` for every setting that differs (solve fields as ``solve.x``)."""
        a, b = _flat(self.to_json()), _flat(other.to_json())
        keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        return [f"{k}: {_short(a.get(k))} != {_short(b.get(k))}" for k in keys]


class Pieces(Sequence):
    """The pieces ``[start, stop)`` of one shard, ``size`` targets each (the last one shorter),
    computed from their index as :class:`range` does."""

    def __init__(self, start: int, stop: int, size: int):
        self._starts = range(start, stop, size)
        self._stop, self._size = stop, size

    def __len__(self) -> int:
        return len(self._starts)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        a = self._starts[i]  # IndexError past the end, negative indices as a list's
        return a, min(self._stop, a + self._size)

    def __eq__(self, other) -> bool:
        return list(self) == list(other) if isinstance(other, (Pieces, list, tuple)) else NotImplemented

    def __repr__(self) -> str:
        return f"Pieces({self._starts.start}, {self._stop}, {self._size})"


def _short(v) -> str:
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def piece_seeds(seed: int, shard: int, piece: int) -> tuple[int, int]:
    """Two independent 63-bit seeds (targets, solver) of a piece, from ``(seed, shard, piece)`` only."""
    a, b = np.random.SeedSequence([seed, shard, piece]).generate_state(2, dtype=np.uint64)
    return int(a >> np.uint64(1)), int(b >> np.uint64(1))


def sha256_text(text: str | bytes) -> str:
    return hashlib.sha256(text.encode() if isinstance(text, str) else text).hexdigest()


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, indent=1)
