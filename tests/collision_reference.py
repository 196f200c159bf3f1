"""An independent collision judge for the tests and benchmarks: Pinocchio + coal on the URDF's real
collision geometry, built here from the URDF text, an SRDF and a world dict, without
``batchik.collision`` (so it can judge it).

    ref = reference_model(robot, srdf_path, world_dict)   # world_dict may be None (self only)
    ref.collides(q)        # (B,) bool: any robot-robot pair left by the SRDF, or any robot-world pair
    ref.min_distance(q)    # (B,) float64 [m]: the smallest coal distance over the same pairs

Model: ``pin.buildModelFromXML(robot.urdf_xml)`` (every joint; joints off the robot's chain held at
Pinocchio's neutral, as ``robot.oracle.to_pinocchio`` does), ``pin.buildGeomFromUrdfString(...,
COLLISION)`` with ``package://`` resolved against example-robot-data (as ``batchik.viz``),
``addAllCollisionPairs`` then ``removeCollisionPairs(srdf)``; world obstacles (given in the robot's
base frame, placed at ``oMbase * pose``) are GeometryObjects on the universe joint, paired with
every robot geometry that a joint of the chain carries, a locked one included (a base bolted to a table is not). World format (as issue 12):
``{"spheres": [{"center": [x, y, z], "radius": r}], "boxes": [{"pose": [x, y, z, qx, qy, qz, qw],
"size": [sx, sy, sz]}], "capsules": [{"pose": [...], "radius": r, "length": l}]}``; box size = full
edge lengths, capsule axis = local z, length = distance between the hemisphere centres
(coal's ``Capsule(radius, length)``).

``min_distance`` is coal's distance: exact and positive when apart; for penetrating mesh pairs coal
reports a non-positive value that is not a true penetration depth, so use ``collides`` for the
verdict and ``min_distance`` only as clearance.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["CollisionReference", "load_world", "reference_model", "srdf_path"]

SRDF = {"panda": "panda_description/srdf/panda.srdf", "ur5": "ur_description/srdf/ur5.srdf"}


def srdf_path(name: str) -> Path:
    """example-robot-data's SRDF of a bundled robot name (``panda``, ``ur5``)."""
    import batchik

    return batchik.example_robot_data_dir() / SRDF[name]


def load_world(world) -> dict:
    """A world dict from a dict, a JSON file path or None (-> no obstacles)."""
    if world is None:
        return {}
    if isinstance(world, (str, Path)):
        return json.loads(Path(world).read_text())
    if not isinstance(world, dict):
        raise TypeError(f"world: expected a dict, a JSON path or None, got {type(world).__name__}")
    return world


def _world_objects(world: dict):
    """[(name, coal geometry, pose in the base frame (7,))] of a world dict."""
    import coal

    out = []
    for i, s in enumerate(world.get("spheres", [])):
        out.append((f"world_sphere_{i}", coal.Sphere(float(s["radius"])), [*map(float, s["center"]), 0, 0, 0, 1]))
    for i, b in enumerate(world.get("boxes", [])):
        out.append((f"world_box_{i}", coal.Box(*map(float, b["size"])), list(map(float, b["pose"]))))
    for i, c in enumerate(world.get("capsules", [])):
        out.append((f"world_capsule_{i}", coal.Capsule(float(c["radius"]), float(c["length"])),
                    list(map(float, c["pose"]))))
    return out


@dataclass
class CollisionReference:
    """Pinocchio + coal model of a robot (SRDF pairs removed) and a world. ``q`` is ``(B, dof)`` or
    ``(dof,)`` in ``robot.joint_names`` order (radians / metres)."""

    robot: object
    model: object
    data: object
    geom_model: object
    geom_data: object
    n_robot_geoms: int
    n_self_pairs: int   # the first n_self_pairs collision pairs are robot-robot, the rest robot-world
    margin: float = 0.0
    world: dict = field(default_factory=dict)
    floating: bool = False  # q is then (B, 6 + dof): base position, rotation vector, joints

    def _rows(self, q) -> np.ndarray:
        try:
            import torch

            if isinstance(q, torch.Tensor):
                q = q.detach().double().cpu().numpy()
        except ImportError:  # pragma: no cover
            pass
        q = np.asarray(q, dtype=np.float64)
        return q[None] if q.ndim == 1 else q

    def to_pinocchio(self, qb: np.ndarray) -> np.ndarray:
        """One configuration as this model's ``(nq,)``: for a floating base, the free flyer from the
        base's position and rotation vector (Pinocchio's exp3) and the joints by name
        (tests/wholebody_reference.py), not through the oracle."""
        if not self.floating:
            return self.robot.oracle.to_pinocchio(qb)
        import pinocchio as pin

        from .wholebody_reference import to_pinocchio_q

        base = np.concatenate([qb[:3], pin.Quaternion(pin.exp3(np.asarray(qb[3:6]))).coeffs()])
        return to_pinocchio_q(self.model, self.robot.joint_names, qb[6:], base)

    def _update(self, qb: np.ndarray) -> None:
        import pinocchio as pin

        pin.updateGeometryPlacements(self.model, self.data, self.geom_model, self.geom_data, self.to_pinocchio(qb))

    def _collide_pairs(self, qb: np.ndarray, pairs: range) -> bool:
        import pinocchio as pin

        self._update(qb)
        return any(pin.computeCollision(self.geom_model, self.geom_data, k) for k in pairs)

    def collides(self, q) -> np.ndarray:
        """(B,) bool: coal finds a colliding pair (robot-robot under the SRDF, or robot-world)."""
        import pinocchio as pin

        rows = self._rows(q)
        out = np.zeros(len(rows), dtype=bool)
        for b, qb in enumerate(rows):
            out[b] = pin.computeCollisions(self.model, self.data, self.geom_model, self.geom_data,
                                           self.to_pinocchio(qb), True)
        return out

    def self_collides(self, q) -> np.ndarray:
        """(B,) bool: only the robot-robot pairs."""
        rows = self._rows(q)
        return np.array([self._collide_pairs(qb, range(self.n_self_pairs)) for qb in rows], dtype=bool)

    def world_collides(self, q) -> np.ndarray:
        """(B,) bool: only the robot-world pairs."""
        rows = self._rows(q)
        n = len(self.geom_model.collisionPairs)
        return np.array([self._collide_pairs(qb, range(self.n_self_pairs, n)) for qb in rows], dtype=bool)

    def colliding_pairs(self, qb) -> list[tuple[str, str]]:
        """The names of the colliding pairs of one configuration (dof,)."""
        import pinocchio as pin

        self._update(self._rows(qb)[0])
        names = []
        for k, cp in enumerate(self.geom_model.collisionPairs):
            if pin.computeCollision(self.geom_model, self.geom_data, k):
                names.append((self.geom_model.geometryObjects[cp.first].name,
                              self.geom_model.geometryObjects[cp.second].name))
        return names

    def min_distance(self, q) -> np.ndarray:
        """(B,) float64 [m]: the smallest coal distance over every pair (``inf`` without pairs)."""
        import pinocchio as pin

        rows = self._rows(q)
        out = np.full(len(rows), np.inf)
        if not len(self.geom_model.collisionPairs):
            return out
        for b, qb in enumerate(rows):
            pin.computeDistances(self.model, self.data, self.geom_model, self.geom_data, self.to_pinocchio(qb))
            out[b] = min(r.min_distance for r in self.geom_data.distanceResults)
        return out


def reference_model(robot, srdf, world=None, margin: float = 0.0, self_collision: bool = True) -> CollisionReference:
    """Build the judge. ``srdf``: a path (its disabled pairs are removed) or None (no pair removed);
    ``world``: dict / JSON path / None; ``margin`` [m]: coal's ``security_margin`` of every robot-world
    collision request (a pair closer than it counts as colliding; robot-robot pairs collide on contact,
    as batchik's margin is a clearance from obstacles); ``self_collision=False``: world pairs only.

    A floating robot (``robot.floating``): the model has Pinocchio's free flyer, every geometry is
    paired with the world (the base moves too), and ``q`` holds the base's coordinates in front. An
    obstacle's ``"allowed_links"`` are not paired with it: each named link's geometry, or, for a link
    without any, the geometry of the body its Pinocchio frame hangs from (a sole: its foot)."""
    import pinocchio as pin

    from batchik.pinocchio_model import mesh_package_dirs

    world = load_world(world)
    floating = bool(robot.floating)
    model = (pin.buildModelFromXML(robot.urdf_xml, pin.JointModelFreeFlyer()) if floating
             else pin.buildModelFromXML(robot.urdf_xml))
    geom = pin.buildGeomFromUrdfString(model, robot.urdf_xml, pin.GeometryType.COLLISION,
                                       package_dirs=mesh_package_dirs(robot.urdf_path))
    n_robot = len(geom.geometryObjects)
    if self_collision:
        geom.addAllCollisionPairs()
        if srdf is not None:
            pin.removeCollisionPairs(model, geom, str(srdf))
    n_self = len(geom.collisionPairs)
    oMbase = robot.oracle.oMbase
    # A geometry that no joint of the chain carries (the base on its table) is not paired with the
    # world: its contact cannot change. One that a locked joint holds is: the user placed it there, and
    # where it touches an obstacle no answer is clear. Chain joints looked up by name in this model.
    chain = {model.getJointId(n) for n in robot.chain_joint_names}
    moves = [floating or bool(chain & set(model.supports[g.parentJoint])) for g in geom.geometryObjects]
    geom_frames = [g.parentFrame for g in geom.geometryObjects]
    oMbase = pin.SE3.Identity() if floating else oMbase
    for (name, shape, pose), allowed in zip(_world_objects(world), _allowed(world)):
        placement = oMbase * pin.XYZQUATToSE3(np.asarray(pose, dtype=np.float64))
        wid = geom.addGeometryObject(pin.GeometryObject(name, 0, 0, placement, shape))
        free = set()
        for link in allowed:
            fid = model.getFrameId(link)
            while fid not in geom_frames and model.frames[fid].parentFrame != fid and fid != 0:
                fid = model.frames[fid].parentFrame
            free.add(fid)
        for k in range(n_robot):
            if moves[k] and geom_frames[k] not in free:
                geom.addCollisionPair(pin.CollisionPair(k, wid))
    data = model.createData()
    gdata = geom.createData()
    for k, req in enumerate(gdata.collisionRequests):
        req.security_margin = float(margin) if k >= n_self else 0.0
    return CollisionReference(robot=robot, model=model, data=data, geom_model=geom, geom_data=gdata,
                              n_robot_geoms=n_robot, n_self_pairs=n_self, margin=float(margin), world=world,
                              floating=floating)


def _allowed(world: dict) -> list[list[str]]:
    """Every obstacle's ``allowed_links`` in the order of :func:`_world_objects`."""
    return [list(o.get("allowed_links", ())) for kind in ("spheres", "boxes", "capsules") for o in world.get(kind, [])]


def unchecked_pairs_srdf(urdf_xml: str, path) -> None:
    """An SRDF disabling the link pairs that a URDF joint joins and those no joint moves apart (links
    welded by fixed joints), as a robot without its own SRDF is judged."""
    root = ET.fromstring(urdf_xml)
    links = [link.get("name") for link in root.iter("link")]
    group = {name: name for name in links}

    def find(a):
        while group[a] != a:
            a = group[a]
        return a

    pairs = set()
    for j in root.iter("joint"):
        a, b = j.find("parent").get("link"), j.find("child").get("link")
        pairs.add(tuple(sorted((a, b))))
        if j.get("type") == "fixed":
            group[find(a)] = find(b)
    pairs |= {(a, b) for a in links for b in links if a < b and find(a) == find(b)}
    lines = [f'  <disable_collisions link1="{a}" link2="{b}" reason="Adjacent"/>' for a, b in sorted(pairs)]
    path.write_text('<?xml version="1.0"?>\n<robot name="g1">\n' + "\n".join(lines) + "\n</robot>\n")
