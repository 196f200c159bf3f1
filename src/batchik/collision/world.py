"""Obstacles around the robot: spheres, boxes and capsules in the robot's base frame, one set shared
by the whole batch or one set per batch element (a *per-row* world).

A :class:`World` holds float64 numpy arrays with a leading row dimension ``R`` (1 for a shared
world). Rows with fewer obstacles of a kind than others are padded with *absent* obstacles, marked
``False`` in the ``*_present`` masks (padding values are canonical: zeros and the identity
quaternion). JSON / dict format, one row::

    {"spheres":  [{"center": [x, y, z], "radius": r}],
     "boxes":    [{"pose": [x, y, z, qx, qy, qz, qw], "size": [sx, sy, sz]}],
     "capsules": [{"pose": [x, y, z, qx, qy, qz, qw], "radius": r, "length": l}]}

(box ``size`` = full edge lengths; a capsule's axis is its local z and ``length`` the distance
between its two hemisphere centres, as coal's ``Capsule(radius, length)``). A list of such dicts
is a per-row world, one dict per batch element. Every key of a row is optional; unknown keys are
refused. Any obstacle may also name ``"allowed_links": ["leg_left_6_link", ...]``: links allowed to
touch it (a floor under a humanoid's soles): neither the solver nor the judge counts their contact
with that obstacle, while every other link must clear it. A link without collision geometry of its
own stands for the link it is welded to by fixed joints (``left_sole_link`` for ``leg_left_6_link``).

Bounds, checked before any obstacle reaches coal or the solver:

- :data:`MAX_WORLD_EXTENT` (1e4 m): every coordinate and size (radius, edge, length). Beyond it a
  world is no robot's workspace, float32 distances lose millimetres (float32's spacing at 1e4 is
  ~1e-3), and at ~1e150 m coal's bounding volumes overflow (hundreds of lines of ``eigen: too
  many iterations`` on stderr).
- :data:`MAX_WORLD_OBSTACLES` (1000) present obstacles in one row. The Pinocchio judge builds a
  collision model per row whose cost grows about cubically with its geometries
  (``GeometryModel.addGeometryObject``, measured on 2 cores: 0.04 s for 500 obstacles, 0.6 s for
  1000, 4 s for 1500, 13 s for 2000, 82 s for 4000); a 10,000-sphere row did not finish within
  600 s for 4 UR5 targets, and a long C++ call lets no signal (SIGTERM, Ctrl-C) through.
- :data:`MAX_WORLD_SLOTS` (10**6) obstacle slots ``R * M`` (padding included): the torch form
  holds ~40 numbers per slot (~0.3 GB in float64 at the bound).
- :data:`MAX_WORLD_FILE_BYTES` (64 MiB) for a JSON file, which must be a regular file (a FIFO or
  ``/dev/zero`` is refused unread); JSON nested deeper than Python's recursion limit, or
  integers beyond float64's range, are refused in one line.

:meth:`World.tensors` gives the torch form the solver evaluates every iteration
(:class:`WorldTensors`, rotations precomputed); :func:`batchik.collision.distance.world_distances`
takes it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..checks import show_value, check_bool, check_int, is_integer, is_real
from ..errors import InputError, InputTypeError, StorageError, close_names
from ..io import read_regular_file

__all__ = ["World", "WorldTensors", "check_world", "QUAT_TOL", "MAX_WORLD_EXTENT", "MAX_WORLD_OBSTACLES",
           "MAX_WORLD_SLOTS", "MAX_WORLD_FILE_BYTES"]

# A quaternion whose norm is within QUAT_TOL of 1 is normalised; any other is refused.
QUAT_TOL = 1e-6

MAX_WORLD_EXTENT = 1e4
"""Largest coordinate magnitude and size (radius, box edge, capsule length) of an obstacle [m]."""

MAX_WORLD_OBSTACLES = 1000
"""Most present obstacles one row of a world may hold (see the module docstring for the cost)."""

MAX_WORLD_SLOTS = 1_000_000
"""Most obstacle slots ``R * M`` (rows times columns, padding included) a world may hold."""

MAX_WORLD_FILE_BYTES = 64 << 20
"""Largest world JSON file read (64 MiB: over a million spheres)."""

_IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
_KINDS = ("spheres", "boxes", "capsules")
_KEYS = {
    "spheres": ("center", "radius"),
    "boxes": ("pose", "size"),
    "capsules": ("pose", "radius", "length"),
}
_ONE = {"spheres": "sphere", "boxes": "box", "capsules": "capsule"}
_MANY = {one: many for many, one in _ONE.items()}


@dataclass(frozen=True)
class WorldTensors:
    """A :class:`World` as torch tensors for :func:`~batchik.collision.distance.world_distances`.

    Obstacles are the ``M = Ns + Nb + Nc`` columns of the world, spheres first, then boxes, then
    capsules (the order of the last axis of ``world_distances``' output). Each one is stored as a
    *rounded box*: the set of points within ``rounding`` of a box of half edges ``half_sizes``
    (a sphere: half sizes 0, rounding = radius; a box: rounding 0; a capsule: half sizes
    ``(0, 0, length / 2)``, rounding = radius), which gives one exact signed distance for all three.

    Attributes:
        rows: R, 1 for a shared world.
        per_row: whether row ``b`` is batch element ``b``'s world (else row 0 is everyone's).
        n_spheres, n_boxes, n_capsules: the column counts Ns, Nb, Nc.
        rotations: ``(R, M, 3, 3)`` obstacle-to-base rotations (identity for spheres and absent ones).
        positions: ``(R, M, 3)`` [m] obstacle centres in the base frame.
        half_sizes: ``(R, M, 3)`` [m] half edges of the inner box.
        roundings: ``(R, M)`` [m] rounding radius (``-inf`` for absent obstacles, so that their
            distance is ``+inf``).
        present: ``(R, M)`` bool.
        local_map: ``(R, 4, 3 * M)``: ``[c, 1] @ local_map`` is every obstacle's local coordinates of
            a point ``c`` (base frame), laid out ``(3, M)`` (constant 1 for absent obstacles).
        half_flat: ``(R, 3 * M)`` the half sizes laid out ``(3, M)`` as ``local_map``'s columns.
        back_map: ``(R, 3, 3, M)``: ``back_map[r, i, :, m]`` is column i of obstacle m's rotation
            (zero for absent obstacles): rotates local gradients back to the base frame.
    """

    rows: int
    per_row: bool
    n_spheres: int
    n_boxes: int
    n_capsules: int
    rotations: torch.Tensor
    positions: torch.Tensor
    half_sizes: torch.Tensor
    roundings: torch.Tensor
    present: torch.Tensor
    local_map: torch.Tensor
    half_flat: torch.Tensor
    back_map: torch.Tensor

    @property
    def n_obstacles(self) -> int:
        """M, the number of obstacle columns (absent ones included)."""
        return self.n_spheres + self.n_boxes + self.n_capsules

    @property
    def dtype(self) -> torch.dtype:
        return self.positions.dtype

    @property
    def device(self) -> torch.device:
        return self.positions.device


@dataclass(frozen=True, eq=False)
class World:
    """Spheres, boxes and capsules in the robot's base frame; float64 numpy, read-only.

    Arrays may be given with their row axis, ``(R, N, ...)``, or without it for one row
    (``(N, ...)``); omitted kinds are empty, omitted masks all True. ``per_row`` defaults to
    ``R > 1``; a per-row world of one row is a batch of one. Values are checked (finite, radii and
    sizes > 0, lengths >= 0, quaternions of norm 1 within :data:`QUAT_TOL`, normalised; coordinates
    and sizes within :data:`MAX_WORLD_EXTENT`), and so are the counts (:data:`MAX_WORLD_OBSTACLES`
    present obstacles a row, :data:`MAX_WORLD_SLOTS` slots in all; see the module docstring).

    Attributes:
        sphere_centers: ``(R, Ns, 3)`` [m].
        sphere_radii: ``(R, Ns)`` [m].
        box_poses: ``(R, Nb, 7)`` ``[x, y, z, qx, qy, qz, qw]`` of the box centre.
        box_sizes: ``(R, Nb, 3)`` [m] full edge lengths.
        capsule_poses: ``(R, Nc, 7)`` centre pose; the axis is the local z.
        capsule_radii: ``(R, Nc)`` [m].
        capsule_lengths: ``(R, Nc)`` [m] distance between the hemisphere centres (coal's Capsule).
        sphere_present, box_present, capsule_present: ``(R, N*)`` bool; False = padding.
        per_row: row ``b`` belongs to batch element ``b`` (else the one row is shared).
        sphere_allowed, box_allowed, capsule_allowed: ``(R, N*)`` object arrays of sorted tuples of
            link names allowed to touch each obstacle (default all empty; see the module docstring).
    """

    sphere_centers: np.ndarray | None = None
    sphere_radii: np.ndarray | None = None
    box_poses: np.ndarray | None = None
    box_sizes: np.ndarray | None = None
    capsule_poses: np.ndarray | None = None
    capsule_radii: np.ndarray | None = None
    capsule_lengths: np.ndarray | None = None
    sphere_present: np.ndarray | None = None
    box_present: np.ndarray | None = None
    capsule_present: np.ndarray | None = None
    per_row: bool | None = None
    sphere_allowed: np.ndarray | None = None
    box_allowed: np.ndarray | None = None
    capsule_allowed: np.ndarray | None = None
    _tensor_cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        specs = {
            "sphere_centers": (3,), "sphere_radii": (), "box_poses": (7,), "box_sizes": (3,),
            "capsule_poses": (7,), "capsule_radii": (), "capsule_lengths": (),
        }
        arrays = {name: _as_array(name, getattr(self, name), tail) for name, tail in specs.items()}
        with_rows = {n: v[0].shape for n, v in arrays.items() if v is not None and v[1]}
        rows = {s[0] for s in with_rows.values()}
        if len(rows) > 1:
            raise InputError(f"world: the arrays disagree on the number of rows R: {with_rows}", argument="world")
        R = rows.pop() if rows else 1
        if R == 0:
            raise InputError("world: expected at least one row, got R = 0", argument="world")
        per_row = R > 1 if self.per_row is None else self.per_row
        per_row = check_bool("per_row", per_row)
        if not per_row and R != 1:
            raise InputError(f"per_row: a shared world has one row, got R = {R}; pass per_row=True", argument="per_row")
        arrays = {n: None if v is None else np.broadcast_to(v[0], (R,) + v[0].shape[1:]) for n, v in arrays.items()}
        columns = sum(max((arrays[n].shape[1] for n in names if arrays[n] is not None), default=0)
                      for names in _FIELDS.values())
        _check_slots(R, columns)
        out = {}
        for kind, names, tails in (
            ("sphere", ("sphere_centers", "sphere_radii"), ((3,), ())),
            ("box", ("box_poses", "box_sizes"), ((7,), (3,))),
            ("capsule", ("capsule_poses", "capsule_radii", "capsule_lengths"), ((7,), (), ())),
        ):
            arrs = [arrays[n] for n in names]
            if all(a is None for a in arrs):
                arrs = [np.zeros((R, 0) + t) for t in tails]
            elif any(a is None for a in arrs):
                missing = [n for n, a in zip(names, arrs) if a is None]
                raise InputError(f"{missing[0]}: missing; {_MANY[kind]} need {', '.join(names)}", argument=missing[0])
            counts = {a.shape[1] for a in arrs}
            if len(counts) > 1:
                got = ", ".join(f"{n} {a.shape}" for n, a in zip(names, arrs))
                raise InputError(f"{names[0]}: the {kind} arrays disagree on the count: {got}", argument=names[0])
            n = counts.pop()
            mask_name = f"{kind}_present"
            mask = getattr(self, mask_name)
            if mask is None:
                mask = np.ones((R, n), dtype=bool)
            else:
                mask = np.asarray(mask)
                if mask.dtype != np.bool_:
                    raise InputTypeError(
                        f"{mask_name}: expected a bool array, got dtype {mask.dtype}", argument=mask_name
                    )
                if mask.shape == (n,):
                    mask = np.broadcast_to(mask, (R, n))
                if mask.shape != (R, n):
                    raise InputError(f"{mask_name}: expected shape ({R}, {n}), got {mask.shape}", argument=mask_name)
            mask = mask.copy()
            arrs = [a.copy() for a in arrs]
            _check_values(kind, names, arrs, mask)
            allowed = _allowed_array(f"{kind}_allowed", getattr(self, f"{kind}_allowed"), R, n, mask)
            for a in arrs + [mask, allowed]:
                a.flags.writeable = False
            for nm, a in zip(names, arrs):
                out[nm] = a
            out[mask_name] = mask
            out[f"{kind}_allowed"] = allowed
        present = sum(out[f"{kind}_present"].sum(1) for kind in _FIELDS)  # (R,)
        if present.size and present.max() > MAX_WORLD_OBSTACLES:
            r = int(np.argmax(present))
            where = f"row {r} holds" if R > 1 else "holds"
            raise InputError(
                f"world: {where} {int(present[r])} obstacles, over the {MAX_WORLD_OBSTACLES} a row may hold "
                "(MAX_WORLD_OBSTACLES: the collision judge's model costs ~1 s at that count, and grows about "
                "cubically); merge small obstacles into boxes or capsules, or keep those near the robot",
                argument="world",
            )
        for nm, a in out.items():
            object.__setattr__(self, nm, a)
        object.__setattr__(self, "per_row", bool(per_row))

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, spec: object, *, name: str = "world") -> World:
        """A world from its dict form (one row, shared) or a list of dicts (per row)."""
        if isinstance(spec, dict):
            return _row_from_dict(spec, name)
        if isinstance(spec, (list, tuple)):
            if not spec:
                raise InputError(f"{name}: expected at least one row (a list of world dicts), got []", argument=name)
            _check_slots(len(spec), 0)
            rows = []
            for i, s in enumerate(spec):
                if not isinstance(s, dict):
                    raise InputTypeError(
                        f"{name}: [{i}]: expected a dict with keys 'spheres', 'boxes', 'capsules', got {show_value(s)}",
                        argument=name,
                    )
                rows.append(_row_from_dict(s, f"{name}: [{i}]", argument=name))
            return cls.stack(rows)
        raise InputTypeError(
            f"{name}: expected a dict with keys 'spheres', 'boxes', 'capsules' or a list of them, got {show_value(spec)}",
            argument=name,
        )

    @classmethod
    def from_json(cls, path: str | os.PathLike, *, name: str = "world") -> World:
        """A world from a JSON file holding its dict form (or a list of them: per row)."""
        p = Path(os.fspath(path))
        data = read_regular_file(p, name, what="world JSON file", limit=MAX_WORLD_FILE_BYTES, empty_ok=True,
                                 missing="no such file")
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InputError(f"{name}: cannot read {str(p)!r}: not UTF-8 text ({exc.reason} at byte {exc.start})",
                             argument=name) from None
        try:
            # Integers too long for int() (Python's 4300-digit limit) or for a float read as
            # +-inf, which the value checks refuse with the key that holds them.
            spec = json.loads(text, parse_int=_json_int)
        except json.JSONDecodeError as exc:
            raise InputError(
                f"{name}: {str(p)!r} is not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})",
                argument=name,
            ) from None
        except RecursionError:
            raise InputError(f"{name}: {str(p)!r} nests lists or objects too deeply to be a world (a world is a "
                             "dict of lists of obstacle dicts)", argument=name) from None
        return cls.from_dict(spec, name=name)

    @classmethod
    def stack(cls, worlds: list[World]) -> World:
        """A per-row world whose rows are those of ``worlds`` in order (a shared world gives one
        row, a per-row world all of its rows); counts are padded with absent obstacles."""
        worlds = list(worlds) if isinstance(worlds, (list, tuple)) else worlds
        if not isinstance(worlds, list) or not all(isinstance(w, World) for w in worlds):
            bad = worlds if not isinstance(worlds, list) else next(w for w in worlds if not isinstance(w, World))
            raise InputTypeError(f"worlds: expected a list of World, got {show_value(bad)}", argument="worlds")
        if not worlds:
            raise InputError("worlds: expected at least one World, got []", argument="worlds")
        _check_slots(sum(w.rows for w in worlds),
                     sum(max(getattr(w, f"{kind}_present").shape[1] for w in worlds) for kind in _FIELDS))
        fields = {}
        for kind, names in _FIELDS.items():
            n = max(getattr(w, f"{kind}_present").shape[1] for w in worlds)
            for nm in names + (f"{kind}_present", f"{kind}_allowed"):
                parts = []
                for w in worlds:
                    a = getattr(w, nm)
                    pad = n - a.shape[1]
                    if pad:
                        fill = _padding(nm, a.shape[0], pad)
                        a = np.concatenate([a, fill], axis=1)
                    parts.append(a)
                fields[nm] = np.concatenate(parts, axis=0)
        return cls(**fields, per_row=True)._compact()

    # -- queries ------------------------------------------------------------------------------

    @property
    def rows(self) -> int:
        """R: 1 for a shared world, the batch size for a per-row one."""
        return self.sphere_present.shape[0]

    @property
    def n_spheres(self) -> int:
        return self.sphere_present.shape[1]

    @property
    def n_boxes(self) -> int:
        return self.box_present.shape[1]

    @property
    def n_capsules(self) -> int:
        return self.capsule_present.shape[1]

    @property
    def n_obstacles(self) -> int:
        """M = Ns + Nb + Nc, the obstacle columns (padding included): the last axis of
        ``world_distances``. Present counts per row: :meth:`counts`."""
        return self.n_spheres + self.n_boxes + self.n_capsules

    def counts(self) -> np.ndarray:
        """``(R,)`` int: the number of present obstacles of each row."""
        return self.sphere_present.sum(1) + self.box_present.sum(1) + self.capsule_present.sum(1)

    @property
    def empty(self) -> bool:
        """True when no row has any obstacle."""
        return not (self.sphere_present.any() or self.box_present.any() or self.capsule_present.any())

    def take(self, index) -> World:
        """The rows ``index`` of a per-row world (an int gives that row as a shared world; a slice,
        a sequence of ints or a bool mask of length R give a per-row world). A shared world is
        every batch element's, so it returns itself."""
        if not self.per_row:
            return self
        R = self.rows
        if isinstance(index, torch.Tensor):
            index = index.detach().cpu().numpy()
        if is_integer(index):
            i = int(index)
            if not -R <= i < R:
                raise InputError(f"index: row {i} out of range for a world of {R} rows", argument="index")
            w = self._select(np.array([i % R]))
            return World(**w._arrays(), per_row=False)._compact()
        if isinstance(index, slice):
            idx = np.arange(R)[index]
        else:
            try:
                idx = np.asarray(index)
            except (TypeError, ValueError) as exc:
                raise InputTypeError(f"index: expected an int, a slice, ints or a bool mask, got {show_value(index)}",
                                     argument="index") from exc
            if idx.dtype == np.bool_:
                if idx.shape != (R,):
                    raise InputError(f"index: a bool mask of shape ({R},) is wanted, got {idx.shape}", argument="index")
                idx = np.nonzero(idx)[0]
            elif idx.ndim != 1 or not (np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
                raise InputTypeError(f"index: expected an int, a slice, ints or a bool mask, got {show_value(index)}",
                                     argument="index")
            idx = idx.astype(np.int64)
            if idx.size and (idx.min() < -R or idx.max() >= R):
                bad = idx[(idx < -R) | (idx >= R)][0]
                raise InputError(f"index: row {bad} out of range for a world of {R} rows", argument="index")
            idx = idx % R
        if idx.size == 0:
            raise InputError("index: selects no row; a world has at least one", argument="index")
        return self._select(idx)._compact()

    def row_dict(self, row: int = 0) -> dict:
        """Row ``row``'s obstacles in the JSON dict form (present ones, in column order)."""
        r = self._row_index(row)
        out = {}
        sp = self.sphere_present[r]
        out["spheres"] = [
            {"center": _floats(c), "radius": float(rad)}
            for c, rad in zip(self.sphere_centers[r][sp], self.sphere_radii[r][sp])
        ]
        bp = self.box_present[r]
        out["boxes"] = [
            {"pose": _floats(p), "size": _floats(s)} for p, s in zip(self.box_poses[r][bp], self.box_sizes[r][bp])
        ]
        cp = self.capsule_present[r]
        out["capsules"] = [
            {"pose": _floats(p), "radius": float(rad), "length": float(ln)}
            for p, rad, ln in zip(self.capsule_poses[r][cp], self.capsule_radii[r][cp], self.capsule_lengths[r][cp])
        ]
        for kind, many, present in (("sphere", "spheres", sp), ("box", "boxes", bp), ("capsule", "capsules", cp)):
            for item, links in zip(out[many], getattr(self, f"{kind}_allowed")[r][present]):
                if links:  # (written only where given: a world without any reads as before)
                    item["allowed_links"] = list(links)
        return out

    def allowed_links(self, row: int = 0) -> dict[str, tuple[str, ...]]:
        """``{coal object name: links allowed to touch it}`` of row ``row`` (the names of
        :meth:`coal_objects`; obstacles that allow none are left out)."""
        r = self._row_index(row)
        out = {}
        for kind in _FIELDS:
            present, allowed = getattr(self, f"{kind}_present")[r], getattr(self, f"{kind}_allowed")[r]
            for j in np.nonzero(present)[0]:
                if allowed[j]:
                    out[f"world_{kind}_{j}"] = allowed[j]
        return out

    def allowed_columns(self) -> np.ndarray:
        """``(R, M)`` object array: the links allowed to touch every obstacle column, in the column
        order of :class:`WorldTensors` (spheres, boxes, capsules)."""
        return np.concatenate([getattr(self, f"{kind}_allowed") for kind in _FIELDS], axis=1)

    def to_dict(self) -> dict | list[dict]:
        """The JSON form: a dict for a shared world, a list of dicts (one per row) for a per-row one.
        ``World.from_dict(w.to_dict()) == w``."""
        if not self.per_row:
            return self.row_dict(0)
        return [self.row_dict(r) for r in range(self.rows)]

    def describe(self) -> dict | list[dict]:
        """JSON-able description (the same as :meth:`to_dict`), for manifests and reports."""
        return self.to_dict()

    def to_json(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_dict` to ``path`` as JSON (floats written exactly); returns the path."""
        p = Path(os.fspath(path))
        try:
            p.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        except OSError as exc:
            raise StorageError(f"cannot write the world to {str(p)!r}: {exc}", path=p) from exc
        return p

    def coal_objects(self, row: int = 0) -> list[tuple]:
        """Row ``row``'s obstacles for coal: ``[(name, geometry, pinocchio.SE3 placement in the base
        frame)]``, present ones in column order, named ``world_sphere_{j}``, ``world_box_{j}``,
        ``world_capsule_{j}`` (j = column). ``coal.Sphere(r)``, ``coal.Box(sx, sy, sz)`` (full
        edges), ``coal.Capsule(r, length)``. Any ``row >= 0`` of a shared world gives its one row."""
        import coal
        import pinocchio as pin

        r = self._row_index(row)
        out = []
        for j in np.nonzero(self.sphere_present[r])[0]:
            M = pin.SE3(np.eye(3), self.sphere_centers[r, j].copy())
            out.append((f"world_sphere_{j}", coal.Sphere(float(self.sphere_radii[r, j])), M))
        for j in np.nonzero(self.box_present[r])[0]:
            out.append((f"world_box_{j}", coal.Box(*map(float, self.box_sizes[r, j])), _se3(self.box_poses[r, j])))
        for j in np.nonzero(self.capsule_present[r])[0]:
            geom = coal.Capsule(float(self.capsule_radii[r, j]), float(self.capsule_lengths[r, j]))
            out.append((f"world_capsule_{j}", geom, _se3(self.capsule_poses[r, j])))
        return out

    def tensors(self, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu") -> WorldTensors:
        """The torch form for :func:`~batchik.collision.distance.world_distances` (cached per
        dtype and device: the world is immutable)."""
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise InputTypeError(f"dtype: expected a floating-point torch dtype, got {show_value(dtype)}", argument="dtype")
        dev = torch.empty(0, device=device).device
        key = (dtype, str(dev))
        if key not in self._tensor_cache:
            self._tensor_cache[key] = self._build_tensors(dtype, dev)
        return self._tensor_cache[key]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, World):
            return NotImplemented
        return self.per_row == other.per_row and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash((self.per_row, json.dumps(self.to_dict())))

    def __repr__(self) -> str:
        kinds = f"{int(self.sphere_present.sum())} spheres, {int(self.box_present.sum())} boxes, " \
                f"{int(self.capsule_present.sum())} capsules"
        where = f"{self.rows} rows" if self.per_row else "shared"
        return f"World({where}; {kinds})"

    # -- internals ----------------------------------------------------------------------------

    def _arrays(self) -> dict:
        return {nm: getattr(self, nm) for names in _FIELDS.values() for nm in names} | {
            f"{k}_{what}": getattr(self, f"{k}_{what}") for k in _FIELDS for what in ("present", "allowed")
        }

    def _select(self, idx: np.ndarray) -> World:
        return World(**{nm: a[idx] for nm, a in self._arrays().items()}, per_row=True)

    def _compact(self) -> World:
        """The same world without columns that are absent in every row."""
        arrays = self._arrays()
        changed = False
        for kind, names in _FIELDS.items():
            keep = arrays[f"{kind}_present"].any(0)
            if not keep.all():
                changed = True
                for nm in names + (f"{kind}_present", f"{kind}_allowed"):
                    arrays[nm] = arrays[nm][:, keep]
        return World(**arrays, per_row=self.per_row) if changed else self

    def _row_index(self, row: object) -> int:
        row = check_int("row", row)
        if row < 0 or (self.per_row and row >= self.rows):
            raise InputError(f"row: {row} out of range for a world of {self.rows} rows", argument="row")
        return row if self.per_row else 0

    def _build_tensors(self, dtype: torch.dtype, device: torch.device) -> WorldTensors:
        R = self.rows
        rots, poss, halves, rounds, pres = [], [], [], [], []
        Ns = self.n_spheres
        rots.append(np.broadcast_to(np.eye(3), (R, Ns, 3, 3)))
        poss.append(self.sphere_centers)
        halves.append(np.zeros((R, Ns, 3)))
        rounds.append(self.sphere_radii)
        pres.append(self.sphere_present)
        rots.append(_quat_to_matrix(self.box_poses[..., 3:]))
        poss.append(self.box_poses[..., :3])
        halves.append(self.box_sizes / 2)
        rounds.append(np.zeros(self.box_present.shape))
        pres.append(self.box_present)
        rots.append(_quat_to_matrix(self.capsule_poses[..., 3:]))
        poss.append(self.capsule_poses[..., :3])
        h = np.zeros(self.capsule_present.shape + (3,))
        h[..., 2] = self.capsule_lengths / 2
        halves.append(h)
        rounds.append(self.capsule_radii)
        pres.append(self.capsule_present)
        rot = np.concatenate(rots, axis=1)  # (R, M, 3, 3)
        pos = np.concatenate(poss, axis=1)  # (R, M, 3)
        half = np.concatenate(halves, axis=1)  # (R, M, 3)
        rnd = np.concatenate(rounds, axis=1)  # (R, M)
        present = np.concatenate(pres, axis=1)  # (R, M)
        M = present.shape[1]
        on = present[..., None, None]
        rot_p = np.where(on, rot, 0.0)
        # local coordinates p_i = sum_j (c_j - pos_j) rot[j, i]: [c, 1] @ local_map, laid out (i, m).
        local_map = np.zeros((R, 4, 3, M))
        local_map[:, :3] = rot_p.transpose(0, 2, 3, 1)  # [r, j, i, m] = rot[r, m, j, i]
        local_map[:, 3] = -np.einsum("rmj,rmji->rim", np.where(present[..., None], pos, 0.0), rot_p)
        # Absent obstacles sit at local (1, 1, 1) from a point box: never "inside", distance +inf.
        local_map[:, 3] = np.where(present[:, None, :], local_map[:, 3], 1.0)
        back_map = rot_p.transpose(0, 3, 2, 1)  # [r, i, j, m] = rot[r, m, j, i]
        rnd = np.where(present, rnd, -np.inf)
        half = np.where(present[..., None], half, 0.0)

        def t(a, dt=dtype):
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)

        return WorldTensors(
            rows=R, per_row=self.per_row, n_spheres=Ns, n_boxes=self.n_boxes, n_capsules=self.n_capsules,
            rotations=t(rot), positions=t(pos), half_sizes=t(half), roundings=t(rnd),
            present=t(present, torch.bool), local_map=t(local_map.reshape(R, 4, 3 * M)),
            half_flat=t(half.transpose(0, 2, 1).reshape(R, 3 * M)), back_map=t(back_map),
        )


_FIELDS = {
    "sphere": ("sphere_centers", "sphere_radii"),
    "box": ("box_poses", "box_sizes"),
    "capsule": ("capsule_poses", "capsule_radii", "capsule_lengths"),
}


def check_world(name: str, world: object) -> World | None:
    """``world`` as a :class:`World`, or None: a World (returned as it is), a dict (one shared
    row), a list of dicts (one per batch element), the path of a JSON file holding either (str or
    ``os.PathLike``), or None (no world)."""
    if world is None or isinstance(world, World):
        return world
    if isinstance(world, (str, os.PathLike)):
        return World.from_json(world, name=name)
    if isinstance(world, (dict, list, tuple)):
        return World.from_dict(world, name=name)
    raise InputTypeError(
        f"{name}: expected a World, a dict, a list of dicts, a JSON path or None, got {show_value(world)}", argument=name
    )


# -- helpers ------------------------------------------------------------------------------------


def _as_array(name: str, value: object, tail: tuple[int, ...]) -> tuple[np.ndarray, bool] | None:
    """``value`` as a float64 array ``(R, N, *tail)`` and whether its row axis was given (an
    array ``(N, *tail)`` is one row, ``(1, N, *tail)``, broadcast to the others' R)."""
    if value is None:
        return None
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        a = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(f"{name}: expected an array, got {show_value(value)}", argument=name) from exc
    if a.dtype == np.bool_ or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise InputTypeError(f"{name}: expected a real array, got dtype {a.dtype}", argument=name)
    a = a.astype(np.float64)
    k = len(tail)
    if a.ndim == k + 1 and a.shape[1:] == tail:
        return a[None], False
    if a.ndim == k + 2 and a.shape[2:] == tail:
        return a, True
    want = ", ".join(["R", "N"] + [str(t) for t in tail])
    want1 = ", ".join(["N"] + [str(t) for t in tail])
    raise InputError(f"{name}: expected shape ({want}) or ({want1}), got {a.shape}", argument=name)


def _padding(name: str, rows: int, n: int) -> np.ndarray:
    if name.endswith("_allowed"):
        return _empty_allowed(rows, n)
    if name.endswith("_present"):
        return np.zeros((rows, n), dtype=bool)
    if name.endswith("_poses"):
        return np.broadcast_to(_IDENTITY_POSE, (rows, n, 7)).copy()
    if name in ("sphere_centers", "box_sizes"):
        return np.zeros((rows, n, 3))
    return np.zeros((rows, n))


def _check_values(kind: str, names: tuple[str, ...], arrs: list[np.ndarray], mask: np.ndarray) -> None:
    """Check the present obstacles' values, normalise their quaternions and write canonical
    padding into the absent ones (in place)."""
    for nm, a in zip(names, arrs):
        a[~mask] = _padding(nm, 1, 1)[0, 0]
        bad = ~np.isfinite(a.reshape(mask.shape + (int(np.prod(a.shape[2:])),))).all(-1) & mask
        if bad.any():
            r, i = np.argwhere(bad)[0]
            raise InputError(f"{nm}: non-finite value (NaN or inf) at row {r}, index {i}: {_floats(a[r, i])}",
                             argument=nm)
        if nm.endswith("_poses"):
            qn = np.linalg.norm(a[..., 3:], axis=-1)
            bad = (np.abs(qn - 1) > QUAT_TOL) & mask
            if bad.any():
                r, i = np.argwhere(bad)[0]
                raise InputError(
                    f"{nm}: quaternion [qx, qy, qz, qw] of norm {qn[r, i]:.9g} at row {r}, index {i}; a unit "
                    f"quaternion (norm 1 within {QUAT_TOL:g}) is wanted: write more digits",
                    argument=nm,
                )
            a[..., 3:] /= qn[..., None]
            _check_extent(nm, a[..., :3], mask, "coordinates")
        elif nm == "sphere_centers":
            _check_extent(nm, a, mask, "coordinates")
        elif nm.endswith("_lengths"):
            _check_positive(nm, a, mask, strict=False)
            _check_extent(nm, a, mask, "sizes")
        else:
            _check_positive(nm, a, mask, strict=True)
            _check_extent(nm, a, mask, "sizes")


def nonempty(allowed: np.ndarray) -> np.ndarray:
    """Where an object array of allowed-link tuples (``World.*_allowed``) names any link, as a bool
    array of its shape (element by element in C, not a Python loop over a large per-row world)."""
    if allowed.size == 0:
        return np.zeros(allowed.shape, dtype=bool)
    return np.frompyfunc(bool, 1, 1)(allowed).astype(bool)


def _empty_allowed(rows: int, n: int) -> np.ndarray:
    out = np.empty((rows, n), dtype=object)
    out.fill(())
    return out


def _link_names(name: str, value: object) -> tuple[str, ...]:
    """One obstacle's allowed links as a sorted tuple of names (a list or tuple of strings)."""
    if isinstance(value, str) or not isinstance(value, (list, tuple)) or not all(isinstance(v, str) and v
                                                                                 for v in value):
        raise InputTypeError(f"{name}: expected a list of link names, got {show_value(value)}", argument=name)
    return tuple(sorted(set(value)))


def _allowed_array(name: str, value: object, R: int, n: int, present: np.ndarray) -> np.ndarray:
    """``(R, n)`` object array of sorted name tuples from ``value``: None (none allowed), one list of
    names per obstacle ``(n,)`` (every row alike) or ``(R, n)`` (an object array, or nested lists);
    absent obstacles allow none."""
    out = _empty_allowed(R, n)
    if value is None:
        return out
    if isinstance(value, np.ndarray) and value.dtype == object and value.shape == (R, n):
        # (another world's own array, rows taken or stacked: only its non-empty entries are read)
        for r, j in zip(*np.nonzero(nonempty(value) & present)):
            out[r, j] = _link_names(f"{name}[{r}, {j}]", value[r, j])
        return out

    def links_item(x) -> bool:
        return isinstance(x, (list, tuple)) and all(isinstance(v, str) for v in x)

    if isinstance(value, np.ndarray) and value.ndim == 2:  # (R, n): another world's own array
        grid = [list(row) for row in value]
    elif isinstance(value, (list, tuple, np.ndarray)):
        items = list(value)
        if all(links_item(x) for x in items):  # one list per obstacle, every row alike
            grid = [items] * R
        else:
            grid = [list(x) if isinstance(x, (list, tuple, np.ndarray)) else [x] for x in items]
    else:
        raise InputTypeError(f"{name}: expected one list of link names per obstacle, got {show_value(value)}",
                             argument=name)
    if len(grid) != R or any(len(g) != n for g in grid):
        raise InputError(f"{name}: expected shape ({R}, {n}) or ({n},), one list of link names per obstacle",
                         argument=name)
    for r in range(R):
        for j in range(n):
            if present[r, j]:
                out[r, j] = _link_names(f"{name}[{r}, {j}]", grid[r][j])
    return out


def _check_positive(nm: str, a: np.ndarray, mask: np.ndarray, strict: bool) -> None:
    flat = a.reshape(mask.shape + (int(np.prod(a.shape[2:])),))
    bad = ((flat <= 0) if strict else (flat < 0)).any(-1) & mask
    if bad.any():
        r, i = np.argwhere(bad)[0]
        v = a[r, i]
        v = float(v) if v.ndim == 0 else _floats(v)
        raise InputError(f"{nm}: expected {'> 0' if strict else '>= 0'} [m], got {v} at row {r}, index {i}",
                         argument=nm)


def _check_extent(nm: str, a: np.ndarray, mask: np.ndarray, what: str) -> None:
    flat = np.abs(a.reshape(mask.shape + (int(np.prod(a.shape[2:])),)))
    bad = (flat > MAX_WORLD_EXTENT).any(-1) & mask
    if bad.any():
        r, i = np.argwhere(bad)[0]
        v = a[r, i]
        v = float(v) if v.ndim == 0 else _floats(v)
        raise InputError(f"{nm}: {what} within +-{MAX_WORLD_EXTENT:g} m are wanted (MAX_WORLD_EXTENT), got {v} at "
                         f"row {r}, index {i}", argument=nm)


def _check_slots(rows: int, columns: int) -> None:
    if rows * columns > MAX_WORLD_SLOTS or rows > MAX_WORLD_SLOTS:
        raise InputError(
            f"world: {rows} rows of {columns} obstacle columns ({rows * columns} slots, padding included), over the "
            f"{MAX_WORLD_SLOTS} a world may hold (MAX_WORLD_SLOTS)", argument="world",
        )


def _json_int(text: str) -> int | float:
    return int(text) if len(text) <= 300 else float(text)  # (float of 309+ digits is inf)


def _to_float(x) -> float:
    """``float(x)`` of a real number, +-inf for an int beyond float64's range (never OverflowError)."""
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf


def _floats(a) -> list[float]:
    return [float(x) for x in np.asarray(a).reshape(-1)]


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` unit ``[qx, qy, qz, qw]`` to ``(..., 3, 3)`` (float64 numpy; the formula of
    :func:`batchik.lie.quat_to_matrix`)."""
    from ..lie import quat_to_matrix

    if not q.size:
        return np.zeros(q.shape[:-1] + (3, 3))
    return quat_to_matrix(torch.tensor(np.array(q), dtype=torch.float64)).numpy()


def _se3(pose: np.ndarray):
    import pinocchio as pin

    return pin.XYZQUATToSE3(np.asarray(pose, dtype=np.float64).copy())


# -- the dict / JSON form -------------------------------------------------------------------------


def _row_from_dict(spec: dict, where: str, argument: str | None = None) -> World:
    argument = argument or where
    unknown = [k for k in spec if k not in _KINDS]
    if unknown:
        raise InputError(_unknown(where, unknown[0], _KINDS), argument=argument)
    out = {}
    for kind in _KINDS:
        items = spec.get(kind, [])
        if not isinstance(items, (list, tuple)):
            raise InputTypeError(f"{where}: {kind}: expected a list of dicts, got {show_value(items)}", argument=argument)
        if len(items) > MAX_WORLD_OBSTACLES:
            raise InputError(f"{where}: {kind}: {len(items)} {kind}, over the {MAX_WORLD_OBSTACLES} obstacles a row "
                             "may hold (MAX_WORLD_OBSTACLES: the collision judge's model costs ~1 s at that count, and "
                             "grows about cubically); merge small obstacles into boxes or capsules, or keep those near "
                             "the robot", argument=argument)
        parsed = []
        for i, item in enumerate(items):
            at = f"{where}: {kind}[{i}]"
            if not isinstance(item, dict):
                keys = ", ".join(repr(k) for k in _KEYS[kind])
                raise InputTypeError(f"{at}: expected a dict with keys {keys}, got {show_value(item)}", argument=argument)
            for k in item:
                if k not in _KEYS[kind] and k != "allowed_links":
                    raise InputError(_unknown(at, k, _KEYS[kind] + ("allowed_links",)), argument=argument)
            for k in _KEYS[kind]:
                if k not in item:
                    keys = ", ".join(repr(k) for k in _KEYS[kind])
                    raise InputError(f"{at}: missing key {k!r} (a {_ONE[kind]} has {keys})", argument=argument)
            parsed.append({k: _value(f"{at}.{k}", item[k], k, argument) for k in _KEYS[kind]})
            if "allowed_links" in item:
                try:
                    parsed[-1]["allowed_links"] = _link_names(f"{at}.allowed_links", item["allowed_links"])
                except InputTypeError as exc:
                    raise InputTypeError(str(exc), argument=argument) from None
        out[kind] = parsed
    sp, bx, cp = out["spheres"], out["boxes"], out["capsules"]
    return World(
        sphere_centers=np.array([s["center"] for s in sp]).reshape(len(sp), 3),
        sphere_radii=np.array([s["radius"] for s in sp], dtype=float),
        box_poses=np.array([b["pose"] for b in bx]).reshape(len(bx), 7),
        box_sizes=np.array([b["size"] for b in bx]).reshape(len(bx), 3),
        capsule_poses=np.array([c["pose"] for c in cp]).reshape(len(cp), 7),
        capsule_radii=np.array([c["radius"] for c in cp], dtype=float),
        capsule_lengths=np.array([c["length"] for c in cp], dtype=float),
        per_row=False,
        **{f"{_ONE[kind]}_allowed": [o.get("allowed_links", ()) for o in out[kind]] for kind in _KINDS},
    )


def _unknown(at: str, key: object, allowed: tuple[str, ...]) -> str:
    close = close_names(str(key), allowed, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"{at}: unknown key {key!r}{hint}; expected {', '.join(repr(k) for k in allowed)}"


def _value(at: str, v: object, key: str, argument: str):
    """One field of an obstacle: its numbers checked (count, finite, sign, unit quaternion)."""
    n = {"center": 3, "pose": 7, "size": 3}.get(key)
    if n is None:  # radius, length: one number
        if not is_real(v):
            raise InputTypeError(f"{at}: expected a number [m], got {show_value(v)}", argument=argument)
        x = _to_float(v)
        if not math.isfinite(x):
            raise InputError(f"{at}: expected a finite number [m], got {x}{_INF_HINT if math.isinf(x) else ''}",
                             argument=argument)
        if (key == "radius" and x <= 0) or (key == "length" and x < 0):
            raise InputError(f"{at}: expected a number {'> 0' if key == 'radius' else '>= 0'} [m], got {x:g}",
                             argument=argument)
        if x > MAX_WORLD_EXTENT:
            raise InputError(f"{at}: expected a number <= {MAX_WORLD_EXTENT:g} [m] (MAX_WORLD_EXTENT), got {x:g}",
                             argument=argument)
        return x
    what = {"center": "[x, y, z]", "pose": "[x, y, z, qx, qy, qz, qw]", "size": "[sx, sy, sz] (full edges)"}[key]
    if not isinstance(v, (list, tuple)) or not all(is_real(x) for x in v):
        raise InputTypeError(f"{at}: expected a list of {n} numbers {what}, got {_show_list(v)}", argument=argument)
    if len(v) != n:
        raise InputError(f"{at}: expected {n} numbers {what}, got {len(v)}: {_show_list(v)}", argument=argument)
    x = [_to_float(e) for e in v]
    if not all(math.isfinite(e) for e in x):
        hint = _INF_HINT if any(math.isinf(e) for e in x) else ""
        raise InputError(f"{at}: expected finite numbers {what}, got {x}{hint}", argument=argument)
    if key == "size" and min(x) <= 0:
        raise InputError(f"{at}: expected edge lengths > 0 [m], got {x}", argument=argument)
    if max(abs(e) for e in x[:3]) > MAX_WORLD_EXTENT:
        raise InputError(f"{at}: expected {'edge lengths' if key == 'size' else 'coordinates'} within "
                         f"+-{MAX_WORLD_EXTENT:g} m (MAX_WORLD_EXTENT), got {x}", argument=argument)
    if key == "pose":
        qn = math.sqrt(sum(e * e for e in x[3:]))
        if abs(qn - 1) > QUAT_TOL:
            raise InputError(
                f"{at}: quaternion [qx, qy, qz, qw] = {x[3:]} has norm {qn:.9g}; a unit quaternion (norm 1 within "
                f"{QUAT_TOL:g}) is wanted: write more digits",
                argument=argument,
            )
    return x




_INF_HINT = " (a number beyond float64's +-1.8e308 reads as inf)"


def _show_list(v: object) -> str:
    if isinstance(v, (list, tuple)):
        try:
            text = json.dumps(v, default=lambda o: show_value(o))
        except (RecursionError, ValueError, OverflowError):  # deeply nested (or circular) lists
            return f"a nested list of {len(v)} items"
        return text if len(text) <= 80 else text[:60] + f"... ({len(v)} items)"
    return show_value(v)
