"""Collision avoidance: sphere models fitted to a robot's collision geometry, the pairs that may
collide, obstacles (:class:`World`) and batched signed distances with exact gradients.

* :mod:`~batchik.collision.spheres` -- conservative sphere covers of meshes and primitives.
* :mod:`~batchik.collision.model` -- a robot's :class:`CollisionModel`: spheres on the chain's
  segments, the link pairs checked (SRDF, adjacency, automatic exclusion), cached fits.
* :mod:`~batchik.collision.world` -- :class:`World`: spheres, boxes and capsules in the base
  frame, shared by a batch or one row per target, from Python or JSON.
* :mod:`~batchik.collision.distance` -- batched signed distances sphere-vs-obstacle (torch).

The solver's collision task is :mod:`batchik.tasks.collision`; the judge on the real meshes is
:meth:`batchik.Oracle.collisions` (Pinocchio + coal).
"""

from .distance import (
    sphere_box_distance,
    sphere_capsule_distance,
    sphere_sphere_distance,
    world_distances,
)
from .model import CollisionModel, cache_dir, collision_model
from .spheres import SphereFit, fit_geometry, fit_spheres, geometry_mesh
from .world import World, WorldTensors, check_world

__all__ = [
    "World",
    "WorldTensors",
    "check_world",
    "CollisionModel",
    "collision_model",
    "cache_dir",
    "SphereFit",
    "fit_spheres",
    "fit_geometry",
    "geometry_mesh",
    "sphere_sphere_distance",
    "sphere_box_distance",
    "sphere_capsule_distance",
    "world_distances",
]
