"""Per-row worlds of a dataset: each target its own obstacles, from a file of worlds or a sampler.

A learning pipeline that randomises scenes gives ``generate_dataset(..., worlds=...)`` one of:

- a **file of worlds**: a JSON file holding a list of world dicts (``World.to_dict()`` of a
  per-row world), or a directory of world JSON files (one world each, ``*.json``, taken in name
  order). Each target gets the world ``world_index`` drawn uniformly among the ``K`` worlds, from
  ``(seed, shard, piece)``; the index is the ``world_index`` column. The manifest records the
  resolved path, its SHA-256 (a directory's: of its ``[name, file SHA-256]`` list) and ``K``;
  workers and ``verify`` refuse a file that is no longer the one recorded.
- a **sampler spec** (a dict, or a JSON file holding one)::

      {"sampler": "spheres", "count": [lo, hi], "radius": [lo, hi], "box": [[x, y, z], [x, y, z]],
       "seed": k}

  Each target's spheres are drawn from ``(seed, shard, piece)`` and the spec's ``seed`` (default
  0), as :func:`sampled_world` says: their count uniform in ``[lo, hi]``, centres uniform in the
  box (base frame) [m], radii uniform in ``[lo, hi]`` [m]. The spec itself is recorded, so a row's
  obstacles are re-drawn exactly (:func:`row_world`).
- a **per-row world of ``n`` rows** given as the shared ``world`` (through a task list,
  ``Obstacles([w0, w1, ...])``, as ``batchik.solve`` takes one world per target): target ``i``'s
  world is row ``i``, as in a solve; the rows themselves are recorded (``{"rows": [world dicts],
  "count": n}``, :func:`rows_record`), so a dataset of per-row worlds needs no file beside it.

A shared ``world`` given beside ``worlds`` is in every row too (a table under random clutter).
The drawn targets are FK of configurations clear in their own row's world; a row whose world
leaves no clear draw within the rounds of rejection sampling keeps its last draw as its target
(and then most likely fails: a row is a success only collision-free).
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np

from ..checks import SEED_MAX, check_int, check_number, show_value
from ..collision.world import MAX_WORLD_EXTENT, MAX_WORLD_OBSTACLES, World
from ..errors import DatasetError, InputError, InputTypeError
from .schema import WORLD_INDEX
from .settings import sha256_text

__all__ = ["SAMPLERS", "WORLD_INDEX", "worlds_record", "rows_record", "piece_worlds", "sampled_world", "row_world",
           "file_rows_world", "load_worlds"]

SAMPLERS = ("spheres",)
"""The world samplers a dataset knows."""

_TAG = 0x776F726C64  # "world": the per-target world draws are a stream of their own
_SPEC_KEYS = ("sampler", "count", "radius", "box", "seed")


def worlds_record(worlds: object) -> dict:
    """The recorded ``collision["worlds"]`` of a dataset's ``worlds`` argument, checked (every
    world of a file read and validated once, here)."""
    name = "worlds"
    if isinstance(worlds, dict):
        return _sampler_spec(worlds)
    if isinstance(worlds, World) or isinstance(worlds, (list, tuple)):
        raise InputTypeError(
            f"worlds: got {'a World' if isinstance(worlds, World) else 'a list'} in memory; give a file of worlds "
            "(World.to_json of a per-row world, or a directory of world JSON files) or a sampler spec dict, "
            "whose hash or spec the manifest records", argument=name)
    if not isinstance(worlds, (str, os.PathLike)):
        raise InputTypeError(f"worlds: expected a JSON file or directory of worlds, or a sampler spec dict, got "
                             f"{show_value(worlds)}", argument=name)
    path = Path(os.fspath(worlds)).expanduser().resolve()
    if path.is_file():
        spec = _json_dict_or_none(path)
        if spec is not None and "sampler" in spec:
            return _sampler_spec(spec)
    if not path.exists():
        raise InputError(f"worlds: {str(path)!r}: no such file or directory", argument=name)
    world, digest = _read_worlds(path)
    return {"file": str(path), "sha256": digest, "count": world.rows}


def rows_record(world: World, n: int) -> dict:
    """The recorded ``collision["worlds"]`` of a per-row ``world`` given for ``n`` targets (target
    ``i`` in row ``i``): its rows' dicts (every attribute an obstacle has) and their count."""
    if world.rows != n:
        raise InputError(f"world: {world.rows} rows of obstacles for {n} targets; a per-row world has one row per "
                         "target (worlds= takes a file of worlds to draw each target's from)", argument="world")
    return {"rows": [world.row_dict(r) for r in range(world.rows)], "count": int(world.rows)}


def _json_dict_or_none(path: Path):
    try:
        text = path.read_text()
        spec = json.loads(text)
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None  # World.from_json says what is wrong with it
    return spec if isinstance(spec, dict) else None


def _pair(spec: dict, key: str, *, integer: bool, low: float, high: float) -> list:
    v = spec.get(key)
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise InputError(f"worlds: {key!r} expected [lo, hi], got {show_value(v)}", argument="worlds")
    if integer:
        lo, hi = (check_int(f"worlds: {key}", x, low=int(low), high=int(high)) for x in v)
    else:
        lo, hi = (check_number(f"worlds: {key}", x, low=low, high=high, strict=True) for x in v)
    if lo > hi:
        raise InputError(f"worlds: {key!r} expected lo <= hi, got {list(v)}", argument="worlds")
    return [lo, hi] if integer else [float(lo), float(hi)]


def _sampler_spec(spec: dict) -> dict:
    """A sampler spec checked, in its recorded form (every key present, floats)."""
    unknown = sorted(set(spec) - set(_SPEC_KEYS))
    if unknown:
        raise InputError(f"worlds: unknown sampler key(s) {unknown}; a sampler spec has {', '.join(_SPEC_KEYS)}",
                         argument="worlds")
    kind = spec.get("sampler")
    if kind not in SAMPLERS:
        raise InputError(f"worlds: sampler expected one of {', '.join(map(repr, SAMPLERS))}, got {show_value(kind)}",
                         argument="worlds")
    count = _pair(spec, "count", integer=True, low=0, high=MAX_WORLD_OBSTACLES)
    if count[1] < 1:
        raise InputError("worlds: 'count' draws no sphere at all ([0, 0]); give hi >= 1", argument="worlds")
    radius = _pair(spec, "radius", integer=False, low=0, high=MAX_WORLD_EXTENT)
    box = spec.get("box")
    try:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in box)
    except (TypeError, ValueError):
        lo = hi = None
    if lo is None or lo.shape != (3,) or hi.shape != (3,):
        raise InputError(f"worlds: 'box' expected [[x, y, z], [x, y, z]] (lo, hi) [m], got {show_value(box)}",
                         argument="worlds")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (lo > hi).any() or (
            np.abs(np.r_[lo, hi]) > MAX_WORLD_EXTENT).any():
        raise InputError(f"worlds: 'box' expected finite lo <= hi within {MAX_WORLD_EXTENT:g} m, got lo "
                         f"{lo.tolist()}, hi {hi.tolist()}", argument="worlds")
    seed = check_int("worlds: seed", spec.get("seed", 0), low=0, high=SEED_MAX)
    return {"sampler": kind, "count": count, "radius": radius, "box": [lo.tolist(), hi.tolist()], "seed": seed}


def _read_worlds(path: Path) -> tuple[World, str]:
    """The per-row world of a file (a list of world dicts) or a directory (one world per
    ``*.json``, name order), and its SHA-256."""
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix == ".json" and not p.name.startswith("."))
        if not files:
            raise InputError(f"worlds: the directory {str(path)!r} holds no world JSON file (*.json)",
                             argument="worlds")
        rows = []
        for p in files:
            w = World.from_json(p, name=f"worlds: {p.name}")
            if w.per_row:
                raise InputError(f"worlds: {p.name} holds {w.rows} worlds; a directory holds one world per file",
                                 argument="worlds")
            rows.append(w)
        listing = [[p.name, sha256_text(p.read_bytes())] for p in files]
        return World.stack(rows), sha256_text(json.dumps(listing))
    world = World.from_json(path, name="worlds")
    if not world.per_row:
        world = World.stack([world])
    return world, sha256_text(path.read_bytes())


def _digest(path: Path) -> str:
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix == ".json" and not p.name.startswith("."))
        return sha256_text(json.dumps([[p.name, sha256_text(p.read_bytes())] for p in files]))
    return sha256_text(path.read_bytes())


def load_worlds(record: dict) -> World:
    """The per-row world (``K`` rows) of a recorded file of worlds, checked to be the one the
    dataset was made with (raises :class:`DatasetError` otherwise), or of recorded rows."""
    if "rows" in record:
        return _recorded_rows(record)
    path = Path(record["file"])
    try:
        stamp = tuple((p.name, p.stat().st_mtime_ns, p.stat().st_size)
                      for p in ([path] + (sorted(path.iterdir()) if path.is_dir() else [])))
    except OSError as exc:
        raise DatasetError(f"worlds: the dataset's worlds {str(path)!r} cannot be read here "
                           f"({exc.strerror or exc})") from exc
    return _load_checked(str(path), record["sha256"], int(record["count"]), stamp)


@functools.lru_cache(maxsize=4)
def _load_checked(path: str, sha256: str, count: int, stamp: tuple) -> World:
    p = Path(path)
    digest = _digest(p)
    if digest != sha256:
        raise DatasetError(f"worlds: {path!r} here (sha256 {digest[:12]}...) is not the file of worlds the dataset "
                           f"was made with (sha256 {sha256[:12]}...)")
    try:
        world, _ = _read_worlds(p)
    except (InputError, InputTypeError) as exc:
        raise DatasetError(f"worlds: {path!r}: {exc}") from exc
    if world.rows != count:
        raise DatasetError(f"worlds: {path!r} holds {world.rows} worlds, the dataset recorded {count}")
    return world


def _recorded_rows(record: dict, start: int = 0, stop: int | None = None) -> World:
    """The per-row world of the recorded rows (:func:`rows_record`) ``start .. stop - 1`` (only
    those read: a piece's), checked against the recorded count."""
    rows = record["rows"]
    if len(rows) != int(record["count"]):
        raise DatasetError(f"worlds: {len(rows)} recorded rows, the dataset recorded {record['count']}")
    try:
        world = World.from_dict(list(rows[start:stop]), name="worlds")
    except (InputError, InputTypeError) as exc:
        raise DatasetError(f"worlds: the recorded rows are not a world: {exc}") from exc
    return world if world.per_row else World.stack([world])


def _rng(seed: int, shard: int, piece: int, extra: int = 0) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, shard, piece, _TAG, extra]))


def sampled_world(spec: dict, seed: int, shard: int, piece: int, m: int) -> World:
    """The ``m`` targets' worlds of piece ``piece`` of shard ``shard`` under a sampler ``spec``
    (recorded form), a per-row world of ``m`` rows. From one numpy generator seeded by
    ``SeedSequence([seed, shard, piece, 0x776f726c64, spec["seed"]])``, in this order: the counts
    ``(m,)`` (``integers(lo, hi + 1)``), the centres ``(m, hi, 3)`` (``lo + uniform * (hi - lo)``
    of the box), the radii ``(m, hi)`` (likewise in ``radius``); target ``i`` keeps its first
    ``count[i]`` spheres."""
    rng = _rng(seed, shard, piece, spec["seed"])
    (c_lo, c_hi), (r_lo, r_hi) = spec["count"], spec["radius"]
    lo, hi = (np.asarray(b, dtype=np.float64) for b in spec["box"])
    counts = rng.integers(c_lo, c_hi + 1, size=m)
    centers = lo + rng.random((m, c_hi, 3)) * (hi - lo)
    radii = r_lo + rng.random((m, c_hi)) * (r_hi - r_lo)
    present = np.arange(c_hi)[None, :] < counts[:, None]
    return World(sphere_centers=centers, sphere_radii=radii, sphere_present=present, per_row=True)


def _with_shared(world: World, shared: World | None) -> World:
    """``world``'s rows, each with the obstacles of the shared world ``shared`` first (through the
    dict form, which carries every attribute an obstacle has)."""
    if shared is None:
        return world
    common = shared.row_dict(0)
    rows = []
    for r in range(world.rows):
        own = world.row_dict(r)
        rows.append({k: common.get(k, []) + own.get(k, []) for k in dict.fromkeys([*common, *own])})
    return World.from_dict(rows)


def piece_worlds(collision: dict, seed: int, shard: int, piece: int, m: int,
                 start: int) -> tuple[World, np.ndarray | None]:
    """A piece's per-row world (``m`` rows, the shared world's obstacles included) under a
    dataset's recorded ``collision`` settings (with ``"worlds"``), and its ``world_index (m,)``
    int64 for a file of worlds (None for a sampler, or recorded rows: the piece's targets
    ``start .. start + m - 1`` in those rows)."""
    record = collision["worlds"]
    shared = None if collision.get("world") is None else World.from_dict(collision["world"])
    if "sampler" in record:
        return _with_shared(sampled_world(record, seed, shard, piece, m), shared), None
    if "rows" in record:
        return _with_shared(_recorded_rows(record, start, start + m), shared), None
    index = _rng(seed, shard, piece).integers(0, int(record["count"]), size=m).astype(np.int64)
    return _with_shared(load_worlds(record).take(index), shared), index


def file_rows_world(collision: dict, world_index: np.ndarray) -> World:
    """The per-row world of rows whose worlds in the recorded file are ``world_index (R,)`` (the
    shared world's obstacles included)."""
    shared = None if collision.get("world") is None else World.from_dict(collision["world"])
    return _with_shared(load_worlds(collision["worlds"]).take(np.asarray(world_index, dtype=np.int64)), shared)


def row_world(settings, target_index: int, world_index: int | None = None) -> World:
    """The world (shared, one row) of the target ``target_index`` of a dataset of per-row worlds
    (its :class:`DatasetSettings`): re-drawn from the recorded sampler spec, the recorded row of that
    target, or for a file of worlds the row's ``world_index`` (default: the one drawn for that
    target, as the column holds)."""
    collision = settings.collision
    if not collision.get("worlds"):
        raise InputError("settings: the dataset has no per-row worlds", argument="settings")
    t = check_int("target_index", target_index, low=0, high=settings.n - 1)
    shard = t // settings.shard_size
    pieces = settings.pieces(shard)
    p = (t - pieces[0][0]) // settings.batch_size
    a, b = pieces[p]
    world, index = piece_worlds(collision, settings.seed, shard, p, b - a, a)
    if world_index is not None and index is not None:
        k = check_int("world_index", world_index, low=0, high=int(collision["worlds"]["count"]) - 1)
        return file_rows_world(collision, np.array([k])).take(0)
    return world.take(t - a)
