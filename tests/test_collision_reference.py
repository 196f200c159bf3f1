"""The independent coal judge of tests/collision_reference.py (used by the collision acceptance
tests and benchmarks/bench_collision.py) on configurations whose verdict is known by construction."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from .collision_reference import reference_model, srdf_path
from .conftest import robot

SCENES = Path(__file__).resolve().parent.parent / "benchmarks" / "scenes"


def _link_origin(ref, link: str, q) -> np.ndarray:
    data = ref.model.createData()
    pin.framesForwardKinematics(ref.model, data, ref.robot.oracle.to_pinocchio(np.asarray(q, float)))
    return data.oMf[ref.model.getFrameId(link)].translation.copy()


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_neutral_is_free_under_the_srdf(name):
    r = robot(name)
    ref = reference_model(r, srdf_path(name))
    q0 = np.zeros(r.dof)
    assert not ref.collides(q0)[0]
    assert ref.min_distance(q0)[0] > 0
    # without the SRDF, adjacent links touch: the SRDF is what makes neutral free
    assert reference_model(r, None).collides(q0)[0]


def test_folded_panda_collides():
    ref = reference_model(robot("panda"), srdf_path("panda"))
    q = np.array([[0, 0, 0, -3.0, 0, 0, 0], [0, 1.5, 0, -3.0, 0, 0, 0], [0, 0, 0, -3.0, 0, 3.7, 0]], float)
    assert ref.collides(q).tolist() == [True, True, False]
    assert ("panda_link1_0", "panda_hand_0") in ref.colliding_pairs(q[0])
    assert ref.self_collides(q).tolist() == [True, True, False]


def test_world_sphere_on_link4():
    r = robot("panda")
    q0 = np.zeros(r.dof)
    ref0 = reference_model(r, srdf_path("panda"))
    c = _link_origin(ref0, "panda_link4", q0)  # the base frame is Pinocchio's world for the Panda
    on = reference_model(r, srdf_path("panda"), {"spheres": [{"center": c.tolist(), "radius": 0.05}]})
    assert on.collides(q0)[0] and on.world_collides(q0)[0] and not on.self_collides(q0)[0]
    assert on.min_distance(q0)[0] <= 0
    far = {"spheres": [{"center": (c + np.array([0.0, 1.0, 0.0])).tolist(), "radius": 0.05}]}
    off = reference_model(r, srdf_path("panda"), far)
    assert not off.collides(q0)[0]
    assert off.min_distance(q0)[0] == pytest.approx(ref0.min_distance(q0)[0])  # a self pair is nearest
    d = reference_model(r, srdf_path("panda"), far, self_collision=False).min_distance(q0)[0]
    assert 0.8 < d < 0.95  # 1 m - 0.05 m radius - the arm's half width
    # the margin makes a pair closer than it collide (coal's security_margin)
    assert reference_model(r, srdf_path("panda"), far, margin=d + 0.01, self_collision=False).collides(q0)[0]
    assert not reference_model(r, srdf_path("panda"), far, margin=d - 0.01, self_collision=False).collides(q0)[0]


def test_meshes_are_surfaces():
    """coal's BVH meshes are triangle surfaces: an obstacle wholly inside a link's mesh, touching no
    triangle, is not a collision to this judge (a known limit; the benchmark obstacles are far larger
    than a link's interior)."""
    r = robot("panda")
    q0 = np.zeros(r.dof)
    c = _link_origin(reference_model(r, srdf_path("panda")), "panda_link4", q0)
    tiny = reference_model(r, None, {"spheres": [{"center": c.tolist(), "radius": 0.001}]}, self_collision=False)
    assert not tiny.collides(q0)[0]


def test_box_and_capsule_conventions():
    """A box's size is full edge lengths, a capsule's length is between its hemisphere centres."""
    r = robot("panda")
    q0 = np.zeros(r.dof)
    ref0 = reference_model(r, srdf_path("panda"))
    c = _link_origin(ref0, "panda_link4", q0)
    free = ref0.min_distance(q0)[0]
    for world in (
        {"boxes": [{"pose": [*c, 0, 0, 0, 1], "size": [0.06, 0.06, 0.06]}]},
        # a thin capsule along y, 1 m long, centred 0.45 m beside link 4: reaches it only through its length
        {"capsules": [{"pose": [c[0], c[1] + 0.45, c[2], 0.7071067811865476, 0, 0, 0.7071067811865476],
                       "radius": 0.01, "length": 1.0}]},
    ):
        ref = reference_model(r, srdf_path("panda"), world)
        assert ref.collides(q0)[0], world
    short = {"capsules": [{"pose": [c[0], c[1] + 0.45, c[2], 0.7071067811865476, 0, 0, 0.7071067811865476],
                           "radius": 0.01, "length": 0.2}]}
    assert not reference_model(r, srdf_path("panda"), short).collides(q0)[0]
    assert free > 0


@pytest.mark.parametrize("scene", ["panda_self", "panda_cell", "ur5_cell"])
def test_benchmark_scenes_parse_and_leave_neutral_base_clear(scene):
    world = json.loads((SCENES / f"{scene}.json").read_text())
    assert set(world) <= {"spheres", "boxes", "capsules"}
    name = scene.split("_")[0]
    ref = reference_model(robot(name), srdf_path(name), world)
    # every moving geometry against every obstacle; the fixed base link against none
    base = [k for k, g in enumerate(ref.geom_model.geometryObjects) if g.parentJoint == 0 and not g.name.startswith("world")]
    n_moving = ref.n_robot_geoms - len(base)
    assert len(ref.geom_model.collisionPairs) == ref.n_self_pairs + n_moving * sum(map(len, world.values()))
    for k in range(ref.n_self_pairs, len(ref.geom_model.collisionPairs)):
        assert ref.geom_model.collisionPairs[k].first not in base
