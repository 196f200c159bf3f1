"""A robot's collision model for the batched solver: spheres covering every link's collision
geometry, each attached to a segment of the chain, and the link pairs that are checked.

>>> model = collision_model(robot)                      # the bundled robot's SRDF found by itself
>>> model = collision_model(robot, srdf="my_arm.srdf")  # or given

Spheres are fitted (:func:`batchik.collision.spheres.fit_spheres`) to every collision geometry
object of Pinocchio's ``GeometryModel`` of the URDF, so that their union contains the geometry: a
configuration whose spheres are clear is clear on the real meshes. They reach at most ``tolerance``
beyond it where 32 spheres per geometry allow, else as little as they can (``overshoot``, the
achieved bound: 2 cm for the Panda, 3 cm for the UR5 at ``tolerance=0.01``). The fits are cached on disk, keyed by a hash of the URDF text and its mesh files
(``$BATCHIK_CACHE_DIR``, default ``~/.cache/batchik``); the bundled robots' fits at the default
tolerance ship with the package (:data:`SHIPPED_FITS`, read where the cache has none: a bundled
robot's first collision model fits nothing; TIAGo's arm took 12 s).

Segments (see :class:`batchik.kinematics.SegmentFrames`): a link belongs to the segment of the last
chain joint above it (segment 0, the base, when none is); joints off the chain are held where the
oracle holds them, so the link is rigid in its segment. In a tree (several frames) the same holds
joint by joint, and "rigid" pairs are those with no variable on the tree path between them; with a
floating base the base's segment moves too, so every link is checked against the world. Links moved
by a variable that is not on the chain (an off-chain mimic leader) are left out of the sphere model;
the oracle still checks them.

Link pairs checked for self-collision are all pairs of links with geometry except (``excluded``,
with the reason): ``"srdf"`` (the SRDF's ``disable_collisions``), ``"adjacent"`` (joined by a
joint), ``"rigid"`` (no variable moves one relative to the other, so their contact never changes)
and, for a URDF without an SRDF, as MoveIt's setup assistant does, ``"neutral"`` (in contact on the
real meshes at the reference configuration) and ``"often"`` (in contact in most of 200 random
configurations). The oracle checks the same pairs on the real meshes. An SRDF naming links the
robot does not have gives an :class:`SRDFWarning` naming them (those pairs are ignored), or, where
every pair does, an ``InputError``.

Against the world, every geometry above a joint of the chain is checked, not the base's segment
(``geometry_world``); a link that a locked joint holds is checked although no variable moves it, and
a solve whose world it touches warns (:class:`batchik.errors.StaticCollisionWarning`, from
:meth:`batchik.Oracle.held_contacts`).
"""

from __future__ import annotations

import functools
import gzip
import hashlib
import json
import os
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import numpy as np
import pinocchio as pin
import torch

from ..checks import check_number
from ..errors import InputError, InputTypeError, SRDFWarning
from ..io import file_sha256
from ..registry import bundled_srdf
from .spheres import fit_spheres, geometry_mesh

__all__ = ["CollisionModel", "collision_model", "cache_dir", "DEFAULT_TOLERANCE", "SHIPPED_FITS", "write_shipped_fits"]

SHIPPED_FITS = Path(__file__).resolve().parent.parent / "data" / "spheres"
"""The bundled robots' sphere fits, gzipped, each named by its cache key (:func:`write_shipped_fits`
makes them): an edited URDF, another mesh or another tolerance has another key, finds none and fits."""

# Bump when the fit changes: cached fits of another version are ignored (2: a deterministic inside test).
_FIT_VERSION = 2
_AUTO_SAMPLES = 200  # random configurations for the auto-exclusion of a URDF without an SRDF
_AUTO_OFTEN = 0.5  # a pair in contact in more than this fraction of them is excluded


@dataclass(frozen=True, eq=False)
class CollisionModel:
    """Spheres on the chain's segments and the link pairs checked (float64 numpy, base frame units m).

    Attributes:
        links: ``(L,)`` links with collision geometry covered by spheres.
        link_moves: ``(L,)`` whether a variable moves each of ``links`` (see ``geometry_moves``).
        sphere_link: ``(K,)`` index into ``links`` of every sphere.
        sphere_segment: ``(K,)`` the chain segment (0 = base) every sphere is attached to.
        centers: ``(K, 3)`` sphere centres in their segment's frame [m].
        radii: ``(K,)`` [m].
        link_pairs: ``(link_a, link_b)`` pairs checked for self-collision (names).
        excluded: read-only ``{(link_a, link_b): reason}`` of the pairs not checked (see the module
            docstring), ``link_a < link_b``.
        skipped: links with geometry left out of the spheres (moved by an off-chain variable).
        geometry_links: ``(G,)`` the link of every geometry object of the oracle's collision model.
        geometry_moves: ``(G,)`` bool, a variable moves the geometry object.
        geometry_world: ``(G,)`` bool, the geometry object is checked against the world: every one
            above a joint of the chain (a variable or a locked joint); not those of the base's
            segment (the base, a mount, what is rigid with them, parts off the chain hanging from
            them), whose contact cannot change (a robot bolted to a table touches the table).
            Geometry that a locked joint holds is checked although no variable moves it: the user
            placed it, and where it touches an obstacle no answer is clear.
        welded: read-only ``{link: link}``, every link without collision geometry that fixed joints
            weld to one with geometry (a sole to its foot): what an obstacle's ``allowed_links``
            naming it stands for.
        tolerance: requested bound [m] on how far the spheres reach beyond the geometry.
        overshoot: achieved bound [m] (the largest over the geometry objects).
        srdf: the SRDF file used, or ``None``.
    """

    links: tuple[str, ...]
    link_moves: tuple[bool, ...]
    sphere_link: np.ndarray
    sphere_segment: np.ndarray
    centers: np.ndarray
    radii: np.ndarray
    link_pairs: tuple[tuple[str, str], ...]
    excluded: Mapping[tuple[str, str], str]
    skipped: tuple[str, ...]
    geometry_links: tuple[str, ...]
    geometry_moves: tuple[bool, ...]
    geometry_world: tuple[bool, ...]
    tolerance: float
    overshoot: float
    srdf: Path | None
    welded: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))

    def allowed_geometry_links(self, names) -> set[str]:
        """The links whose geometry the allowed links ``names`` of an obstacle stand for: each
        itself, or, without geometry of its own, the link it is welded to (``welded``)."""
        return {self.welded.get(n, n) for n in names}

    @property
    def n_spheres(self) -> int:
        return len(self.radii)

    @functools.cached_property
    def held_geometry(self) -> tuple[int, ...]:
        """Indices of the geometry objects checked against the world that no variable moves (held
        by a locked joint): their contact with an obstacle is the same at every configuration."""
        return tuple(i for i, (w, m) in enumerate(zip(self.geometry_world, self.geometry_moves)) if w and not m)

    def describe(self) -> dict:
        """JSON-able summary: spheres per link, pairs checked and excluded (with reasons)."""
        counts = np.bincount(self.sphere_link, minlength=len(self.links))
        return {
            "spheres": int(self.n_spheres),
            "spheres_per_link": {link: int(c) for link, c in zip(self.links, counts)},
            "tolerance": self.tolerance,
            "overshoot": self.overshoot,
            "pairs_checked": [list(p) for p in self.link_pairs],
            "pairs_excluded": {f"{a} {b}": why for (a, b), why in sorted(self.excluded.items())},
            "skipped_links": list(self.skipped),
            "srdf": None if self.srdf is None else str(self.srdf),
        }


def cache_dir() -> Path:
    """Where sphere fits are cached: ``$BATCHIK_CACHE_DIR``, else ``~/.cache/batchik``."""
    env = os.environ.get("BATCHIK_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "batchik"


DEFAULT_TOLERANCE = 0.01
"""[m] :func:`collision_model`'s default ``tolerance``, the one the shipped fits are made at."""


def collision_model(robot, srdf: str | Path | None | bool = None,
                    tolerance: float = DEFAULT_TOLERANCE) -> CollisionModel:
    """The collision model of ``robot`` (see the module docstring).

    Args:
        robot: a :class:`batchik.Robot`.
        srdf: an SRDF file whose ``disable_collisions`` pairs are not checked; ``None`` takes the
            SRDF example-robot-data ships for a bundled robot, or, where there is none, excludes
            pairs automatically (see the module docstring); ``False`` excludes them automatically
            even for a bundled robot.
        tolerance: how far [m] the spheres may reach beyond the collision geometry (smaller: more
            spheres).
    """
    tolerance = check_number("tolerance", tolerance, low=1e-4, high=0.1)
    if srdf is False:
        srdf_path = None
    elif srdf is None:
        srdf_path = bundled_srdf(robot.name, robot.urdf_path)
    else:
        if srdf is True or not isinstance(srdf, (str, os.PathLike)):
            raise InputTypeError(f"srdf: expected a path to an SRDF file, got {type(srdf).__name__}", argument="srdf")
        srdf_path = Path(srdf).expanduser()
        if not srdf_path.is_file():
            raise InputError(f"srdf: no file {str(srdf)!r}", argument="srdf")
    src = robot.source or robot
    return _build(src, None if srdf_path is None else srdf_path.resolve(), float(tolerance))


@functools.lru_cache(maxsize=32)
def _build(robot, srdf: Path | None, tolerance: float) -> CollisionModel:
    pm = robot.pinocchio
    gmodel = pm.geometry_model("collision")
    model = pm.model
    geometry_links = tuple(model.frames[g.parentFrame].name for g in gmodel.geometryObjects)
    if not geometry_links:
        raise InputError(f"robot: {robot.name}'s URDF has no collision geometry", argument="robot")

    # The segment of every geometry object: the last chain joint above it; None if a variable off
    # the chain moves it.
    chain_ids = {model.getJointId(n): k for k, n in enumerate(robot.chain_joint_names)}
    off_chain_vars = {model.getJointId(n) for n in robot.joint_names if n not in robot.chain_joint_names}
    segment_of_geom: list[int | None] = []
    for g in gmodel.geometryObjects:
        supports = list(model.supports[g.parentJoint])
        if off_chain_vars & set(supports):
            segment_of_geom.append(None)
            continue
        ks = [chain_ids[j] for j in supports if j in chain_ids]
        segment_of_geom.append(max(ks) + 1 if ks else 0)

    # Geometry placements in their segment frames, at the reference configuration.
    q_ref = robot.to(torch.float64).neutral()
    from ..kinematics import segment_ancestors, segment_frames

    seg = segment_frames(robot.to(torch.float64), q_ref[None])
    seg_R, seg_p = seg.R[0].numpy(), seg.p[0].numpy()
    gdata = gmodel.createData()
    pin.forwardKinematics(model, pm.data, pm.to_pinocchio(q_ref.numpy()))
    pin.updateGeometryPlacements(model, pm.data, gmodel, gdata)

    fits = _cached_fits(robot, gmodel, tolerance)
    links, sphere_link, sphere_segment, centers, radii = [], [], [], [], []
    skipped, overshoot = set(), 0.0
    link_segment: dict[str, int] = {}
    for gi, g in enumerate(gmodel.geometryObjects):
        link, k = geometry_links[gi], segment_of_geom[gi]
        if k is None:
            skipped.add(link)
            continue
        c_geom, r = fits[gi]
        base_M_g = pm.oMbase.actInv(gdata.oMg[gi])
        x_base = c_geom @ base_M_g.rotation.T + base_M_g.translation
        x_seg = (x_base - seg_p[k]) @ seg_R[k]  # S_k^-1 x
        if link not in link_segment:
            link_segment[link] = k
            links.append(link)
        li = links.index(link)
        sphere_link += [li] * len(r)
        sphere_segment += [k] * len(r)
        centers.append(x_seg)
        radii.append(r)
        overshoot = max(overshoot, fits["overshoot"][gi])
    sphere_link = np.array(sphere_link, dtype=np.int64)
    sphere_segment = np.array(sphere_segment, dtype=np.int64)
    centers = np.concatenate(centers) if centers else np.zeros((0, 3))
    radii = np.concatenate(radii) if radii else np.zeros(0)

    # Which link pairs are checked.
    all_links = sorted(set(geometry_links))
    excluded: dict[tuple[str, str], str] = {}
    adjacent = _adjacent_links(robot.urdf_xml)
    movable = np.abs(robot.chain_map.double().cpu().numpy()).sum(1) > 0  # (n_chain,) a variable drives it
    anc = segment_ancestors(robot).cpu().numpy()  # (n_chain + 1, n_chain): the joints above each segment
    srdf_pairs = _srdf_disabled(srdf, _urdf_links(robot.urdf_xml)) if srdf is not None else set()
    for ia, a in enumerate(all_links):
        for b in all_links[ia + 1 :]:
            pair = (a, b)
            if pair in srdf_pairs:
                excluded[pair] = "srdf"
            elif pair in adjacent:
                excluded[pair] = "adjacent"
            elif a in link_segment and b in link_segment and not _moves_between(
                movable, anc, link_segment[a], link_segment[b]
            ):
                excluded[pair] = "rigid"
    candidates = [(a, b) for ia, a in enumerate(all_links) for b in all_links[ia + 1 :] if (a, b) not in excluded]
    if srdf is None and candidates:
        excluded.update(_auto_excluded(robot, gmodel, geometry_links, candidates))
    link_pairs = tuple(p for p in candidates if p not in excluded)

    # A floating base moves every link in the world, its own segment too: all are checked against it.
    floating = robot.floating
    return CollisionModel(
        links=tuple(links),
        link_moves=tuple(floating or _moves_between(movable, anc, 0, link_segment[link]) for link in links),
        sphere_link=sphere_link,
        sphere_segment=sphere_segment,
        centers=centers,
        radii=radii,
        link_pairs=link_pairs,
        excluded=MappingProxyType(excluded),
        skipped=tuple(sorted(skipped)),
        geometry_links=geometry_links,
        geometry_moves=tuple(k is None or floating or _moves_between(movable, anc, 0, k) for k in segment_of_geom),
        geometry_world=tuple(k is None or floating or k > 0 for k in segment_of_geom),
        tolerance=tolerance,
        overshoot=overshoot,
        srdf=srdf,
        welded=MappingProxyType(_welded_links(robot.urdf_xml, set(geometry_links))),
    )


def _moves_between(movable: np.ndarray, anc: np.ndarray, ka: int, kb: int) -> bool:
    """Whether a variable drives a chain joint between segments ``ka`` and ``kb``: one above one of
    them and not the other (``anc``: :func:`batchik.kinematics.segment_ancestors`)."""
    return bool((movable & (anc[ka] ^ anc[kb])).any())


def _welded_links(urdf_xml: str, with_geometry: set[str]) -> dict[str, str]:
    """``{link: the link with collision geometry it is welded to}`` for every link without geometry
    of its own that fixed joints join to one (``left_sole_link`` -> ``leg_left_6_link``): the
    geometry an allowed contact of that link stands for."""
    root = ET.fromstring(urdf_xml)
    parent_of = {}
    for j in root.iter("joint"):
        parent, child = j.find("parent"), j.find("child")
        if j.get("type") == "fixed" and parent is not None and child is not None:
            parent_of[child.get("link")] = parent.get("link")
    out = {}
    for link in _urdf_links(urdf_xml) - with_geometry:
        seen, up = {link}, parent_of.get(link)
        while up is not None and up not in with_geometry and up not in seen:
            seen.add(up)
            up = parent_of.get(up)
        if up in with_geometry:
            out[link] = up
    return out


def _adjacent_links(urdf_xml: str) -> set[tuple[str, str]]:
    """Link pairs joined by a URDF joint (sorted names)."""
    root = ET.fromstring(urdf_xml)
    out = set()
    for j in root.iter("joint"):
        parent, child = j.find("parent"), j.find("child")
        if parent is not None and child is not None:
            a, b = parent.get("link"), child.get("link")
            out.add((min(a, b), max(a, b)))
    return out


def _urdf_links(urdf_xml: str) -> set[str]:
    """The names of a URDF's links."""
    return {link.get("name") for link in ET.fromstring(urdf_xml).iter("link")}


def _srdf_disabled(srdf: Path, links: set[str]) -> set[tuple[str, str]]:
    """The ``disable_collisions`` link pairs of an SRDF file (sorted names), for a robot of ``links``:
    pairs naming other links give an :class:`SRDFWarning` naming them, or, where every pair does,
    an ``InputError`` (the SRDF is not this robot's)."""
    try:
        root = ET.parse(srdf).getroot()
    except ET.ParseError as exc:
        raise InputError(f"srdf: {str(srdf)!r} is not valid XML: {exc}", argument="srdf") from None
    if root.tag != "robot":
        raise InputError(f"srdf: {str(srdf)!r} has root <{root.tag}>, expected <robot>", argument="srdf")
    out = set()
    for d in root.iter("disable_collisions"):
        a, b = d.get("link1"), d.get("link2")
        if a and b:
            out.add((min(a, b), max(a, b)))
    unknown = sorted({name for pair in out for name in pair} - links)
    if unknown:
        shown = ", ".join(unknown[:8]) + (f" and {len(unknown) - 8} more" if len(unknown) > 8 else "")
        known = {p for p in out if p[0] in links and p[1] in links}
        if not known:
            raise InputError(f"srdf: {str(srdf)!r} names links the robot does not have ({shown}) in every one of "
                             f"its {len(out)} disable_collisions pairs: is it another robot's SRDF?", argument="srdf")
        warnings.warn(f"srdf: {str(srdf)!r} names {len(unknown)} link(s) the robot does not have ({shown}); "
                      f"their {len(out) - len(known)} disable_collisions pair(s) are ignored", SRDFWarning,
                      stacklevel=4)
        out = known
    return out


def _fit_key(robot, gmodel, tolerance: float) -> str:
    """The fits' key: a hash of the fit's version, ``tolerance``, the URDF text and its meshes (names,
    scales, the files' contents), which the cache and :data:`SHIPPED_FITS` name their files by."""
    h = hashlib.sha256(f"{_FIT_VERSION} {tolerance!r}\n{robot.urdf_xml}".encode())
    for g in gmodel.geometryObjects:
        h.update(f"{g.name} {list(g.meshScale)} ".encode())
        if g.meshPath and os.path.isfile(g.meshPath):
            h.update(file_sha256(g.meshPath).encode())
    return h.hexdigest()[:32]


def _fit(gmodel, tolerance: float) -> dict:
    """Sphere fits of every geometry object of ``gmodel`` (see :func:`_cached_fits`)."""
    out: dict = {"overshoot": []}
    done: dict[str, object] = {}  # a humanoid's left and right parts share meshes: each shape fitted once
    for gi, g in enumerate(gmodel.geometryObjects):
        vertices, faces = geometry_mesh(g)
        shape = hashlib.sha256(np.ascontiguousarray(vertices, dtype=np.float64).tobytes()
                               + np.ascontiguousarray(faces, dtype=np.int64).tobytes()).hexdigest()
        if shape not in done:  # (the fit is seeded: the same shape gives the same spheres)
            done[shape] = fit_spheres(vertices, faces, tolerance=tolerance)
        fit = done[shape]
        out[gi] = (np.asarray(fit.centers, dtype=np.float64), np.asarray(fit.radii, dtype=np.float64))
        out["overshoot"].append(float(fit.overshoot))
    return out


def _cached_fits(robot, gmodel, tolerance: float) -> dict:
    """Sphere fits ``{geometry index: (centers (k, 3) in the geometry's frame, radii (k,))}`` and
    ``"overshoot": [per geometry]``, from the disk cache when the URDF and its meshes are unchanged."""
    key = _fit_key(robot, gmodel, tolerance)
    path = cache_dir() / "spheres" / f"{robot.name}-{key}.json"
    shipped = SHIPPED_FITS / f"{key}.json.gz"  # (by key alone: a robot's arm shares its whole URDF's)
    for source, read in ((path, Path.read_text), (shipped, lambda f: gzip.decompress(f.read_bytes()).decode())):
        if source.is_file():
            try:
                return _fits_from_json(json.loads(read(source)), len(gmodel.geometryObjects))
            except (ValueError, KeyError, TypeError, OSError):  # a damaged file is refitted
                pass
    out = _fit(gmodel, tolerance)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(_fits_to_json(out, len(gmodel.geometryObjects))))
        os.replace(tmp, path)  # atomic: a concurrent reader sees the old file or the whole new one
    except OSError:  # a read-only home: fit again next time
        pass
    return out


def write_shipped_fits(names=None, folder: str | Path | None = None) -> list[Path]:
    """Fit the spheres of the bundled robots ``names`` (default: every one, ``batchik.BUNDLED_ROBOTS``)
    at the default tolerance where ``folder`` (default :data:`SHIPPED_FITS`) has no file of their key,
    and write them there gzipped: a maintainer's step after a change of the fit (``_FIT_VERSION``) or
    of example-robot-data, whose old files no key names any more, ``python -c "from
    batchik.collision.model import write_shipped_fits; write_shipped_fits()"``. A file that is found is
    kept: its key is the same URDF, meshes and tolerance, the same fit. Returns the files written."""
    from ..loading import load_robot
    from ..registry import BUNDLED_ROBOTS

    folder = Path(SHIPPED_FITS if folder is None else folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name in names or BUNDLED_ROBOTS:
        robot = load_robot(name)
        src = robot.source or robot  # (what collision_model builds on)
        gmodel = src.pinocchio.geometry_model("collision")
        target = folder / f"{_fit_key(src, gmodel, DEFAULT_TOLERANCE)}.json.gz"
        if target.is_file():  # (a robot's arm and the whole robot: one URDF, one file)
            continue
        fits = _fits_to_json(_fit(gmodel, DEFAULT_TOLERANCE), len(gmodel.geometryObjects))
        target.write_bytes(gzip.compress(json.dumps(fits).encode(), compresslevel=9, mtime=0))
        written.append(target)
    return written


def _fits_to_json(fits: dict, n: int) -> dict:
    return {
        "version": _FIT_VERSION,
        "geometries": [
            {"centers": fits[i][0].tolist(), "radii": fits[i][1].tolist(), "overshoot": fits["overshoot"][i]}
            for i in range(n)
        ],
    }


def _fits_from_json(data: dict, n: int) -> dict:
    if data["version"] != _FIT_VERSION or len(data["geometries"]) != n:
        raise ValueError("stale cache")
    out: dict = {"overshoot": []}
    for i, g in enumerate(data["geometries"]):
        out[i] = (np.asarray(g["centers"], dtype=np.float64).reshape(-1, 3), np.asarray(g["radii"], dtype=np.float64))
        out["overshoot"].append(float(g["overshoot"]))
    return out


def _auto_excluded(robot, gmodel, geometry_links, candidates) -> dict[tuple[str, str], str]:
    """MoveIt-style exclusion for a URDF without an SRDF: pairs in contact on the real meshes at the
    reference configuration, or in most of ``_AUTO_SAMPLES`` random ones."""
    pm = robot.pinocchio
    gm = gmodel.copy()  # built without collision pairs: only the candidates are added
    pair_links = []
    by_link: dict[str, list[int]] = {}
    for gi, link in enumerate(geometry_links):
        by_link.setdefault(link, []).append(gi)
    for a, b in candidates:
        for ga in by_link[a]:
            for gb in by_link[b]:
                gm.addCollisionPair(pin.CollisionPair(ga, gb))
                pair_links.append((a, b))
    gd = gm.createData()
    q_ref = robot.to(torch.float64).neutral().numpy()
    qs = np.concatenate([q_ref[None], robot.to(torch.float64).sample(_AUTO_SAMPLES, 0).numpy()])
    hits = np.zeros((len(qs), len(candidates)), dtype=bool)
    col = {p: i for i, p in enumerate(candidates)}
    for s, q in enumerate(qs):
        pin.computeCollisions(pm.model, pm.data, gm, gd, pm.to_pinocchio(q), False)
        for k, res in enumerate(gd.collisionResults):
            if res.isCollision():
                hits[s, col[pair_links[k]]] = True
    out = {}
    for p, i in col.items():
        if hits[0, i]:
            out[p] = "neutral"
        elif hits[1:, i].mean() > _AUTO_OFTEN:
            out[p] = "often"
    return out
