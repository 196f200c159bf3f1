"""Spheres fitted to a link's collision geometry: a conservative cover, tight to a stated tolerance.

The solver checks collisions between spheres (cheap, batched, exact gradients); the oracle checks
them on the real meshes with coal. For a solution that the spheres call collision-free to be
collision-free on the meshes too, the spheres must *contain* the geometry; for the solver not to
refuse configurations that are in fact free, they must not reach far beyond it.

:func:`fit_spheres` gives both, with bounds that hold for the continuous geometry, not only for
samples of it:

* **Cover.** The mesh is refined into triangles no longer than about ``tolerance / 2``; every
  refined triangle is assigned to one sphere whose radius reaches its three corners, so the sphere
  holds the whole triangle (a ball is convex). The union therefore contains every point of the
  surface. For a closed mesh, points of a grid inside the solid are covered too (the solid itself
  is covered at that grid's spacing; a void in the union smaller than the grid is not excluded).
* **Tightness.** Each centre ``c`` lies in the solid, at exact distance ``d`` from its surface (a
  point-to-triangle distance), so the ball ``B(c, d)`` lies in the solid and any point of
  ``B(c, r)`` is within ``r - d`` of it. ``overshoot = max(r - d)`` over the spheres is therefore a
  bound on how far the union reaches beyond the geometry, for every point of every sphere.

An open (non-watertight) mesh is treated as its convex hull for "inside" and for the overshoot (the
spheres still cover the mesh's own surface); a flat one (no volume) is covered by spheres centred
on it.

The algorithm: candidate centres (midpoints of inward chords from surface points, that is points
near the medial axis, and a grid inside the solid), each with radius ``d + t``; a greedy set cover
of surface and interior samples with those balls, the samples a cover misses added until none is
missed; each refined triangle then goes to the chosen ball it pushes out the least, and radii
shrink to what they hold. When ``max_spheres`` balls cannot reach ``tolerance``, ``t`` grows
(bisection) to the smallest value that fits, and ``overshoot`` says what was reached.

:func:`geometry_mesh` turns a Pinocchio ``GeometryObject`` (a mesh file, a coal primitive, a coal
convex or BVH) into a triangle mesh that contains it, in the object's own frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..checks import check_int, check_number, check_seed
from ..errors import InputError, InputTypeError, RobotError

__all__ = ["SphereFit", "fit_spheres", "fit_geometry", "geometry_mesh"]

# Refined triangles have edges at most this times the tolerance (a ball holds whole refined triangles).
_EDGE = 1.0
# Interior grid: spacing at least twice the tolerance and at most this many cells along the longest side.
_GRID_CELLS = 24
# Candidate centres at most; inward chords cast (twice from each face drawn); refined triangles in
# the greedy's first working set.
_MAX_CANDIDATES = 1500
_MAX_RAYS = 600
_MAX_WORKING = 2000
# Relative precision of the reach found when max_spheres are too few for the tolerance.
_REACH_STEP = 0.04
# Rounds of "add the items a cover missed and cover again" before missed items grow radii.
_ROUNDS = 6
# Regular polygons and icospheres standing for round primitives are circumscribed (they contain the
# primitive): faceting adds at most 0.12 % of the radius for 64-gons (cylinders, cones) and 0.45 %
# for a subdivision-3 icosphere (spheres, capsules, ellipsoids).
_SECTIONS = 64
_ICO_SUBDIVISIONS = 3


@dataclass(frozen=True)
class SphereFit:
    """Spheres whose union contains a geometry.

    Attributes:
        centers: ``(k, 3)`` float64 [m], in the frame of the vertices given to :func:`fit_spheres`.
        radii: ``(k,)`` float64 [m], > 0.
        overshoot: [m] bound on how far any point of the union lies from the geometry (outside it);
            ``<= tolerance`` when ``max_spheres`` allowed it, larger (honestly) otherwise. For an open
            mesh it is measured from the mesh's convex hull.
    """

    centers: np.ndarray
    radii: np.ndarray
    overshoot: float

    def __post_init__(self):
        c = np.asarray(self.centers, dtype=np.float64)
        r = np.asarray(self.radii, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 3 or r.shape != (c.shape[0],):
            raise InputError(f"centers, radii: expected shapes (k, 3) and (k,), got {c.shape} and {r.shape}",
                             argument="centers")
        c.setflags(write=False)
        r.setflags(write=False)
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "radii", r)
        object.__setattr__(self, "overshoot", float(self.overshoot))

    def __len__(self) -> int:
        return int(self.radii.shape[0])


# ----------------------------------------------------------------------------------------------
# geometry -> mesh


def _check_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    try:
        v = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(f"vertices: expected a (V, 3) array of numbers, got {type(vertices).__name__}") from exc
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise InputError(f"vertices: expected shape (V, 3) with V >= 3, got {v.shape}")
    if not np.isfinite(v).all():
        raise InputError("vertices: has non-finite values")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1 or not np.issubdtype(f.dtype, np.integer):
        raise InputError(f"faces: expected a (F, 3) integer array with F >= 1, got shape {f.shape} dtype {f.dtype}")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise InputError(f"faces: indices must lie in [0, {v.shape[0] - 1}], got [{f.min()}, {f.max()}]")
    return v, f.astype(np.int64)


def _circumscribed_ball(radius: float) -> np.ndarray:
    """Vertices of an icosphere whose faces lie outside the ball of ``radius`` (it contains it)."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=_ICO_SUBDIVISIONS, radius=1.0)
    tri = ico.vertices[ico.faces]  # (F, 3, 3)
    inradius = np.abs(np.einsum("ij,ij->i", ico.face_normals, tri[:, 0])).min()
    return ico.vertices * (radius / inradius)


def _circumscribed_circle(radius: float, z: float) -> np.ndarray:
    """Vertices of a regular polygon at height ``z`` whose edges lie outside the circle of ``radius``."""
    a = 2 * np.pi * np.arange(_SECTIONS) / _SECTIONS
    rr = radius / np.cos(np.pi / _SECTIONS)
    return np.stack([rr * np.cos(a), rr * np.sin(a), np.full_like(a, z)], axis=1)


def _hull(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    h = trimesh.convex.convex_hull(points)
    return np.asarray(h.vertices, dtype=np.float64), np.asarray(h.faces, dtype=np.int64)


def _primitive_mesh(geom) -> tuple[np.ndarray, np.ndarray] | None:
    """A mesh containing a coal primitive (exact for boxes and convex polytopes), or None if ``geom``
    is not one of the primitives handled here."""
    import coal
    import trimesh

    if isinstance(geom, coal.Box):
        m = trimesh.creation.box(extents=2 * np.asarray(geom.halfSide, dtype=np.float64))
        return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
    if isinstance(geom, coal.Sphere):
        return _hull(_circumscribed_ball(float(geom.radius)))
    if isinstance(geom, coal.Ellipsoid):
        return _hull(_circumscribed_ball(1.0) * np.asarray(geom.radii, dtype=np.float64))
    if isinstance(geom, coal.Capsule):  # the hull of two balls at +-halfLength on z
        ball, h = _circumscribed_ball(float(geom.radius)), float(geom.halfLength)
        return _hull(np.concatenate([ball + [0.0, 0.0, h], ball - [0.0, 0.0, h]]))
    if isinstance(geom, coal.Cylinder):  # axis z, from -halfLength to +halfLength
        r, h = float(geom.radius), float(geom.halfLength)
        return _hull(np.concatenate([_circumscribed_circle(r, -h), _circumscribed_circle(r, h)]))
    if isinstance(geom, coal.Cone):  # axis z, base disc at -halfLength, apex at +halfLength
        r, h = float(geom.radius), float(geom.halfLength)
        return _hull(np.concatenate([_circumscribed_circle(r, -h), [[0.0, 0.0, h]]]))
    if isinstance(geom, coal.ConvexBase):
        return _hull(np.asarray(geom.points(), dtype=np.float64))
    return None


def _bvh_mesh(geom) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and triangles of a coal BVH model (already scaled by Pinocchio's loader), or None."""
    import coal

    if not isinstance(geom, coal.BVHModelBase) or geom.num_vertices == 0 or geom.num_tris == 0:
        return None
    v = np.asarray(geom.vertices(), dtype=np.float64)
    f = np.array([[t[0], t[1], t[2]] for t in (geom.tri_indices(i) for i in range(geom.num_tris))], dtype=np.int64)
    return v, f


def _load_mesh_file(path: str, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        m = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many kinds (ValueError, KeyError, its own, a codec's)
        raise RobotError(f"geometry_object: cannot read the mesh {path!r}: {exc}".replace("\n", " "),
                         argument="geometry_object") from exc
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise RobotError(f"geometry_object: the mesh file {path!r} holds no triangles", argument="geometry_object")
    return np.asarray(m.vertices, dtype=np.float64) * scale, np.asarray(m.faces, dtype=np.int64)


def geometry_mesh(geometry_object) -> tuple[np.ndarray, np.ndarray]:
    """A triangle mesh of a Pinocchio ``GeometryObject``'s geometry, in the object's own frame.

    Returns ``(vertices (V, 3) float64 [m], faces (F, 3) int64)``.

    * A mesh (``meshPath`` an existing file: STL, OBJ, DAE through pycollada, ...) is read with
      trimesh, a scene concatenated, and scaled by ``meshScale``. A BVH model without a readable
      file gives coal's own vertices and triangles.
    * coal ``Box`` and ``Convex`` give their exact polytope; ``Sphere``, ``Ellipsoid``, ``Capsule``,
      ``Cylinder`` and ``Cone`` a polytope *circumscribed* about them (it contains the primitive,
      reaching at most 0.12 % (cylinders, cones) or 0.45 % (balls) of the radius beyond it), so a
      cover of the mesh covers the primitive; the overshoot is then measured from that polytope.

    coal's swept-sphere radius (``getSweptSphereRadius``) is not applied.

    Raises:
        InputTypeError: not a ``pinocchio.GeometryObject``.
        RobotError: a mesh file that cannot be read or holds no triangles.
        InputError: a geometry type that is not handled (half-spaces, planes, octrees, height fields).
    """
    import pinocchio as pin

    if not isinstance(geometry_object, pin.GeometryObject):
        raise InputTypeError(f"geometry_object: expected a pinocchio.GeometryObject, got "
                             f"{type(geometry_object).__name__}")
    geom = geometry_object.geometry
    import coal

    if isinstance(geom, coal.BVHModelBase) or (isinstance(geom, coal.ConvexBase) and geometry_object.meshPath):
        path = geometry_object.meshPath
        if path and Path(path).is_file() and not isinstance(geom, coal.ConvexBase):
            return _load_mesh_file(path, np.asarray(geometry_object.meshScale, dtype=np.float64))
        mesh = _bvh_mesh(geom) if isinstance(geom, coal.BVHModelBase) else _primitive_mesh(geom)
        if mesh is None:
            raise RobotError(f"geometry_object: {geometry_object.name!r} has no readable mesh file "
                             f"({path!r}) and no triangles in its coal model", argument="geometry_object")
        return mesh
    mesh = _primitive_mesh(geom)
    if mesh is None:
        raise InputError(f"geometry_object: {geometry_object.name!r} has a geometry of type "
                         f"{type(geom).__name__}, which cannot be fitted with spheres (handled: meshes, "
                         f"Box, Sphere, Ellipsoid, Capsule, Cylinder, Cone, Convex, BVH models)",
                         argument="geometry_object")
    return mesh


def fit_geometry(geometry_object, tolerance: float = 0.01, max_spheres: int = 32, seed: int = 0) -> SphereFit:
    """:func:`fit_spheres` on :func:`geometry_mesh` of a ``GeometryObject``, in its own frame; a coal
    ``Sphere`` gives itself (one sphere at the origin, overshoot 0)."""
    import coal
    import pinocchio as pin

    if isinstance(geometry_object, pin.GeometryObject) and isinstance(geometry_object.geometry, coal.Sphere):
        check_number("tolerance", tolerance, low=0.0, strict=True)
        check_int("max_spheres", max_spheres, low=1)
        return SphereFit(np.zeros((1, 3)), np.array([float(geometry_object.geometry.radius)]), 0.0)
    return fit_spheres(*geometry_mesh(geometry_object), tolerance=tolerance, max_spheres=max_spheres, seed=seed)


# fitting


@dataclass(frozen=True)
class _Problem:
    """What is covered, and by which candidate balls (float64 numpy). Items are the refined
    triangles (``cells``), then the interior points."""

    surface: np.ndarray  # (P, 3) refined surface vertices [m]
    cells: np.ndarray  # (M, 3) refined triangles, indices into surface
    interior: np.ndarray  # (I, 3) points of a grid inside the solid [m] (none for open or flat meshes)
    candidates: np.ndarray  # (C, 3) candidate centres, inside the reference solid [m]
    depth: np.ndarray  # (C,) exact distance of each candidate to the reference surface [m]

    @property
    def n_items(self) -> int:
        return len(self.cells) + len(self.interior)


def _reference(mesh):
    """The solid that "inside" and the overshoot refer to: the mesh if watertight, else its convex
    hull; None when even the hull has no volume (a flat mesh)."""
    import trimesh

    if mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0:
        return mesh
    try:
        hull = mesh.convex_hull
    except Exception:  # qhull refuses flat point sets (its own error type)
        return None
    if not isinstance(hull, trimesh.Trimesh) or not hull.is_watertight or hull.volume <= 1e-9 * mesh.scale**3:
        return None
    return hull


# Rays of the "inside" test: trimesh's own fixed direction, then a fixed second one for the points
# whose two rays disagree (trimesh draws that one from the OS, so a fit differed from process to process).
_INSIDE_DIRECTIONS = (np.array([0.4395064455, 0.617598629942, 0.652231566745]),
                      np.array([-0.5773502691896258, 0.3015113445777636, 0.7592566023652966]))


def _contains(mesh, points: np.ndarray) -> np.ndarray:
    """``(n,)`` whether ``mesh`` (watertight) contains each of ``points (n, 3)``: trimesh's parity test
    (``Trimesh.contains``: a ray each way, an odd number of hits inside where both agree; one ray
    hitting nothing: outside), its retry along :data:`_INSIDE_DIRECTIONS`' second direction, and a
    point still undecided outside, as trimesh leaves it: the same answer in every process."""
    import trimesh

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    inside = np.zeros(len(points), dtype=bool)
    todo = np.nonzero(trimesh.bounds.contains(mesh.bounds, points))[0]
    for direction in _INSIDE_DIRECTIONS:
        if len(todo) == 0:
            break
        p = points[todo]
        d = np.tile(direction, (len(p), 1))
        _, ray, _ = mesh.ray.intersects_location(np.vstack((p, p)), np.vstack((d, -d)), multiple_hits=True)
        hits = np.bincount(ray, minlength=2 * len(p)).reshape(2, -1)
        odd = hits % 2 == 1
        agree = odd[0] == odd[1]
        inside[todo[agree]] = odd[0][agree]
        todo = todo[~agree & ~(hits == 0).any(axis=0)]
    return inside


def _problem(vertices: np.ndarray, faces: np.ndarray, tolerance: float, rng: np.random.Generator) -> _Problem:
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise InputError("faces: every triangle is degenerate (zero area)")
    surface, cells = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=_EDGE * tolerance,
                                                      max_iter=30)
    reference = _reference(mesh)
    if reference is None:  # flat: centres on the surface itself, depth 0
        sel = np.sort(rng.permutation(len(surface))[:_MAX_CANDIDATES])
        return _Problem(surface, cells, np.zeros((0, 3)), surface[sel], np.zeros(len(sel)))

    # a grid inside the solid: covered (so the union holds the solid at its spacing), and centres
    lo, hi = reference.bounds
    step = max(2 * tolerance, float((hi - lo).max()) / _GRID_CELLS)
    axes = [np.arange(a + step / 2, b, step) if b - a > step else np.array([(a + b) / 2]) for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    grid = grid[_contains(reference, grid)]

    # near-medial centres: midpoints of chords cast inward from random surface points
    fidx = np.sort(rng.permutation(len(reference.faces))[:_MAX_RAYS])
    fidx = np.concatenate([fidx, fidx])
    bary = rng.dirichlet(np.ones(3), size=len(fidx))
    origins = np.einsum("ij,ijk->ik", bary, reference.vertices[reference.faces[fidx]])
    inward = -reference.face_normals[fidx]
    nudge = 1e-7 * reference.scale
    loc, ray, _ = reference.ray.intersects_location(origins + nudge * inward, inward, multiple_hits=False)
    mids = (loc + origins[ray]) / 2 if len(ray) else np.zeros((0, 3))
    # centres for edges and corners: below the reference's vertices along their normals
    offsets = np.concatenate([reference.vertices - k * tolerance * reference.vertex_normals for k in (1.0, 2.0, 4.0)])

    cand = np.concatenate([mids, offsets, grid])
    cand = cand[_contains(reference, cand)]
    if len(cand) > _MAX_CANDIDATES:
        cand = cand[np.sort(rng.permutation(len(cand))[:_MAX_CANDIDATES])]
    _, depth, _ = trimesh.proximity.closest_point(reference, cand) if len(cand) else (None, np.zeros(0), None)
    depth = np.asarray(depth, dtype=np.float64)
    keep = depth > 0
    interior = grid if reference is mesh else np.zeros((0, 3))
    return _Problem(surface, cells, interior, cand[keep], depth[keep])


def _distances(a: np.ndarray, b: np.ndarray, exact: bool = False) -> np.ndarray:
    """(len(a), len(b)) Euclidean distances: float32 through the Gram matrix for the greedy's
    decisions (~1e-6 m), or float64 from exact differences for radii and the overshoot."""
    if exact:
        out = np.empty((len(a), len(b)))
        step = max(1, 2_000_000 // max(1, 3 * len(b)))
        for s in range(0, len(a), step):
            out[s : s + step] = np.linalg.norm(a[s : s + step, None, :] - b[None, :, :], axis=-1)
        return out
    a, b = a.astype(np.float32), b.astype(np.float32)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.maximum(d2, 0.0))


def _far(problem: _Problem, items: np.ndarray, centres: np.ndarray, exact: bool = False) -> np.ndarray:
    """(len(items), K) radius a ball at each centre needs to hold each item: the farthest corner of a
    refined triangle (a ball holds a triangle iff it holds its corners), or an interior point's distance."""
    m = len(problem.cells)
    out = np.empty((len(items), len(centres)), dtype=np.float64 if exact else np.float32)
    is_cell = items < m
    if is_cell.any():
        corners = problem.cells[items[is_cell]]  # (n, 3)
        if 3 * len(corners) > len(problem.surface):  # most points: no need to find the ones used
            used, inverse = None, corners
        else:
            used, inverse = np.unique(corners, return_inverse=True)
            inverse = inverse.reshape(corners.shape)
        d = _distances(problem.surface if used is None else problem.surface[used], centres, exact)  # (U, K)
        out[is_cell] = np.maximum(np.maximum(d[inverse[:, 0]], d[inverse[:, 1]]), d[inverse[:, 2]])
    if (~is_cell).any():
        out[~is_cell] = _distances(problem.interior[items[~is_cell] - m], centres, exact)
    return out


class _Cover:
    """The greedy's working set: items and centres, both only growing, and the radius each centre
    needs for each item (``far``, (items, centres) float32). Private and short-lived: one per
    fit_spheres call."""

    def __init__(self, problem: _Problem, rng: np.random.Generator):
        self.problem = problem
        m = len(problem.cells)
        cells = np.sort(rng.permutation(m)[:_MAX_WORKING])
        self.items = np.concatenate([cells, m + np.arange(len(problem.interior))])
        self.centres, self.depth = problem.candidates, problem.depth
        self.far = self._far(self.items, self.centres)

    def _far(self, items: np.ndarray, centres: np.ndarray) -> np.ndarray:
        step = max(1, 4_000_000 // max(1, len(centres)))
        parts = [_far(self.problem, items[s : s + step], centres) for s in range(0, len(items), step)]
        return np.concatenate(parts) if parts else np.zeros((0, len(centres)), np.float32)

    def add_items(self, items: np.ndarray) -> None:
        items = np.setdiff1d(items, self.items)
        if len(items):
            self.far = np.concatenate([self.far, self._far(items, self.centres)], axis=0)
            self.items = np.concatenate([self.items, items])

    def add_fallback_centres(self, t: float) -> None:
        """Working triangles no candidate ball reaches at ``t`` get a centre at their centroid (on the
        surface, depth 0): a refined triangle's corners are within 2/3 of its longest edge of it."""
        reached = (self.far <= (self.depth + t).astype(np.float32)[None, :]).any(axis=1)
        lonely = self.items[(self.items < len(self.problem.cells)) & ~reached]
        if len(lonely):
            centroids = self.problem.surface[self.problem.cells[lonely]].mean(axis=1)
            self.far = np.concatenate([self.far, self._far(self.items, centroids)], axis=1)
            self.centres = np.concatenate([self.centres, centroids])
            self.depth = np.concatenate([self.depth, np.zeros(len(lonely))])

    def greedy(self, t: float, limit: int) -> np.ndarray | None:
        """Centres whose balls (radius depth + t) hold every working item some ball can hold, the
        biggest gain first (ties to the deeper centre), redundant ones dropped; None when more than
        ``limit`` are needed."""
        cover = self.far <= (self.depth + t).astype(np.float32)[None, :]  # (W, R)
        gains = cover.sum(axis=0, dtype=np.int64).astype(np.float64)
        tie = self.depth / (2.0 * (self.depth.max() + 1.0))  # < 0.5: breaks ties only
        uncovered = cover.any(axis=1)
        chosen: list[int] = []
        while uncovered.any():
            if len(chosen) == limit:
                return None
            j = int(np.argmax(gains + tie))
            new = uncovered & cover[:, j]
            gains -= cover[new].sum(axis=0, dtype=np.int64)
            uncovered &= ~cover[:, j]
            chosen.append(j)
        mine = cover[:, chosen]  # (W, k)
        held = mine.sum(axis=1)  # how many chosen balls hold each item
        for pos in range(len(chosen) - 1, -1, -1):  # the last picked are the likeliest redundant
            col = mine[:, pos]
            if (held[col] >= 2).all():
                held[col] -= 1
                chosen.pop(pos)
        return np.asarray(chosen, dtype=np.int64)


def _attempt(cover: _Cover, t: float, limit: int) -> SphereFit | None:
    """At most ``limit`` balls of reach ``t`` holding every item, or None. Items a pick misses join
    the working set and the greedy runs again; what is still missed after ``_ROUNDS`` grows radii."""
    problem = cover.problem
    every = np.arange(problem.n_items)
    for _ in range(_ROUNDS):
        cover.add_fallback_centres(t)
        rows = cover.greedy(t, limit)
        if rows is None:
            return None
        centres, depth = cover.centres[rows], cover.depth[rows]
        missed = every[(_far(problem, every, centres) > (depth + t)[None, :]).all(axis=1)]
        if len(missed) == 0:
            break
        cover.add_items(missed)
    return _assign(problem, centres, depth)


def _assign(problem: _Problem, centres: np.ndarray, depth: np.ndarray) -> SphereFit:
    """Each item goes to the ball it pushes out the least beyond that ball's inscribed ball; radii are
    what the balls then hold (exact distances); balls holding nothing are dropped."""
    far = _far(problem, np.arange(problem.n_items), centres, exact=True)  # (items, K)
    owner = np.argmin(far - depth[None, :], axis=1)
    radii = np.full(len(centres), -np.inf)
    np.maximum.at(radii, owner, far[np.arange(len(far)), owner])
    keep = np.isfinite(radii)
    centres, depth, radii = centres[keep], depth[keep], radii[keep]
    return SphereFit(centres, radii, max(float((radii - depth).max()), 0.0))


def fit_spheres(vertices: np.ndarray, faces: np.ndarray, tolerance: float = 0.01, max_spheres: int = 32,
                seed: int = 0) -> SphereFit:
    """Spheres whose union contains a triangle mesh and reaches at most ``tolerance`` beyond it.

    Args:
        vertices: ``(V, 3)`` [m].
        faces: ``(F, 3)`` integer indices into ``vertices``. A closed (watertight) mesh is a solid;
            an open one stands for its convex hull; a flat one for itself.
        tolerance: [m] > 0, how far the spheres may reach beyond the geometry.
        max_spheres: >= 1, the most spheres returned. When that many cannot reach ``tolerance``, the
            reach grows (to within ~2 %) until they can, and ``overshoot`` says how far it got.
        seed: the surface points and candidate centres drawn; the same seed gives the same spheres.

    Returns:
        :class:`SphereFit` in the vertices' frame. Every point of the mesh's surface lies in a sphere
        (every point, not only samples), and for a closed mesh every point of an interior grid of
        spacing ``max(2 tolerance, extent / 24)``. No point of any sphere is farther than
        ``overshoot`` from the solid (from the convex hull for an open mesh).

    Raises:
        InputError / InputTypeError: malformed vertices or faces, tolerance <= 0, max_spheres < 1.
    """
    v, f = _check_mesh(vertices, faces)
    tolerance = check_number("tolerance", tolerance, low=0.0, strict=True)
    max_spheres = check_int("max_spheres", max_spheres, low=1)
    seed = check_seed("seed", seed) % 2**64  # numpy's generators take non-negative seeds
    rng = np.random.default_rng(seed)
    cover = _Cover(_problem(v, f, tolerance, rng), rng)

    fit = _attempt(cover, tolerance, max_spheres)
    if fit is not None and fit.overshoot > tolerance:  # items still missed after the rounds grew radii
        tighter = _attempt(cover, tolerance - (fit.overshoot - tolerance), max_spheres)
        if tighter is not None and tighter.overshoot < fit.overshoot:
            fit = tighter
    if fit is not None:
        return fit

    # max_spheres too few for the tolerance: the smallest reach (to ~4 %) at which the working set
    # fits, found with the greedy alone; then the rounds at that reach, which may add items that need
    # a little more.
    t = tolerance
    while True:
        t = _smallest_reach(cover, t, max_spheres)
        fit = _attempt(cover, t, max_spheres)
        if fit is not None:
            return fit
        t *= 1.0 + _REACH_STEP


def _fits(cover: _Cover, t: float, limit: int) -> bool:
    cover.add_fallback_centres(t)
    return cover.greedy(t, limit) is not None


def _smallest_reach(cover: _Cover, t: float, limit: int) -> float:
    """The smallest reach >= ``t`` (to within ``_REACH_STEP``) at which ``limit`` balls hold the
    working set (the greedy's count is not monotone in the reach, nearly so)."""
    if _fits(cover, t, limit):
        return t
    extent = float(np.ptp(cover.problem.surface, axis=0).max()) * np.sqrt(3.0)
    lo, hi = t, 2.0 * t
    while not _fits(cover, hi, limit):
        if hi > 2.0 * extent:  # any one centre reaches everything: cannot happen
            raise RuntimeError("fit_spheres: no cover found at the mesh's diameter")
        lo, hi = hi, 2.0 * hi
    while hi - lo > _REACH_STEP * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if _fits(cover, mid, limit) else (mid, hi)
    return hi
