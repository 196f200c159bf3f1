"""solve_path with collisions: every waypoint judged by coal, checked here by the independent
Pinocchio + coal judge (tests/collision_reference.py), in the Panda's cluttered cell and with a
per-path world."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import batchik
from batchik import InputError

from .collision_reference import reference_model, srdf_path
from .conftest import robot

CELL = Path(__file__).parent.parent / "benchmarks" / "scenes" / "panda_cell.json"
READY = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]


@pytest.fixture(scope="module")
def cell_paths():
    """24 paths of 20 waypoints through the cell: FK of joint-space segments whose every
    configuration the reference judge finds collision-free (so each waypoint has a clear answer),
    drawn with a generator of their own."""
    r = robot("panda")
    ref = reference_model(r, srdf_path("panda"), CELL)
    K, W = 24, 20
    g = torch.Generator().manual_seed(1)
    qa = r.sample(6 * K, generator=g)
    qb = (qa + 0.5 * (2 * torch.rand(6 * K, 7, generator=g, dtype=torch.float64) - 1)).clamp(r.lower, r.upper)
    s = torch.linspace(0, 1, W, dtype=torch.float64)[None, :, None]
    q = qa[:, None] + s * (qb - qa)[:, None]
    clear = torch.as_tensor(~ref.collides(q.reshape(-1, 7)).reshape(-1, W).any(-1))
    assert int(clear.sum()) >= K
    return r, ref, r.fk(q[clear][:K])


def test_every_waypoint_is_collision_free_in_the_cell(cell_paths):
    """Cold first waypoints pick any branch: without collision checking some paths run through the
    shelf, the table or the arm itself; with it every waypoint is solved and clear on the real
    meshes, and no success collides."""
    r, ref, wp = cell_paths
    K, W = wp.shape[:2]
    plain = batchik.solve_path(r, wp, generator=0)
    plain_hits = ref.collides(plain.q.reshape(-1, 7)).reshape(K, W)
    assert plain.collision_free is None and plain.collision is None
    assert (plain.success.numpy() & plain_hits).any()  # the test can fail: collisions are there to avoid
    res = batchik.solve_path(r, wp, generator=0, self_collision=True, world=CELL)
    hits = ref.collides(res.q.reshape(-1, 7)).reshape(K, W)
    assert not (res.success.numpy() & hits).any()
    np.testing.assert_array_equal(res.collision_free.numpy(), ~hits)  # coal's verdict, reproduced
    assert res.success_rate >= 0.99
    assert int(res.path_success.sum()) >= int(plain.path_success.sum()) - 1
    assert res.collision["self_collision"] and len(res.collision["world"]["boxes"]) == 6
    p = r.oracle.fk(res.q.reshape(-1, 7).numpy())[:, :3, 3].reshape(K, W, 3)
    err = np.linalg.norm(p - wp[..., :3, 3].numpy(), axis=-1)
    assert err[res.success.numpy()].max() <= res.config.solve.pos_tol


def test_a_per_path_world_is_each_paths_own():
    """Two copies of one line, each with its own obstacle: path 0's far away, path 1's on the
    elbow of the unobstructed solution. Path 0 keeps that solution; path 1 goes around its sphere."""
    r = robot("panda")
    W = 15
    ready = torch.tensor(READY, dtype=torch.float64)[None]
    T0 = r.fk(ready)
    T1 = T0.clone()
    T1[:, 1, 3] += 0.3
    wp = batchik.interpolate_path(T0, T1, W).expand(2, W, 4, 4)
    free = batchik.solve_path(r, wp[:1], q_start=ready, generator=0)
    import pinocchio as pin

    o = r.oracle
    data = o.model.createData()
    pin.framesForwardKinematics(o.model, data, o.to_pinocchio(free.q[0, W // 2].numpy()))
    elbow = (o.oMbase.inverse() * data.oMf[o.model.getFrameId("panda_link4")]).translation
    far = {"spheres": [{"center": [0.0, 0.0, 2.0], "radius": 0.05}]}
    near = {"spheres": [{"center": [float(x) for x in elbow + [0, 0, 0.07]], "radius": 0.06}]}
    refs = [reference_model(r, None, w, self_collision=False) for w in (far, near)]
    assert refs[1].collides(free.q[0]).all()
    res = batchik.solve_path(r, wp, q_start=ready.expand(2, 7), world=[far, near], generator=0)
    assert bool(res.success.all()) and bool(res.collision_free.all())
    assert not refs[0].collides(res.q[0]).any() and not refs[1].collides(res.q[1]).any()
    assert refs[1].collides(res.q[0]).all()  # path 0 was not pushed off path 1's obstacle
    torch.testing.assert_close(res.q[0], free.q[0])
    assert res.collision["world"][1] == batchik.World.from_dict(near).to_dict()
    # with the null-space posture steps too (their start falls back to the clear previous waypoint)
    pos = batchik.solve_path(r, wp[1:], q_start=ready, world=near, posture=r.neutral(), generator=0)
    assert not (pos.success.numpy() & refs[1].collides(pos.q[0])).any() and pos.success_rate >= 0.9


def test_collision_arguments_are_checked():
    r = robot("panda")
    wp = r.fk(r.sample(4, generator=0)).reshape(2, 2, 4, 4)
    with pytest.raises(InputError, match="3 rows of obstacles for 2 paths"):
        batchik.solve_path(r, wp, world=[{}, {}, {}])
    with pytest.raises(InputError, match="srdf"):
        batchik.solve_path(r, wp, srdf=str(srdf_path("panda")))
    with pytest.raises(InputError, match="margin"):
        batchik.solve_path(r, wp, self_collision=True, margin=-0.1)
    with pytest.raises(batchik.InputTypeError, match="self_collision"):
        batchik.solve_path(r, wp, self_collision="yes")
