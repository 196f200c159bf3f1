"""World obstacles and batched signed distances: every distance against coal (float64, random
shapes and poses, penetration included), gradients against finite differences, the JSON / dict
form, per-row worlds, and every validation error."""

from __future__ import annotations

import json

import coal
import numpy as np
import pinocchio as pin
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from batchik.collision.distance import (
    sphere_box_distance,
    sphere_capsule_distance,
    sphere_sphere_distance,
    world_distances,
)
from batchik.collision.world import World, WorldTensors, check_world
from batchik.errors import InputError, InputTypeError
from batchik.lie import quat_to_matrix

F64 = torch.float64
SETTINGS = settings(max_examples=60, deadline=None, derandomize=True)


def coal_distance(g1, M1: pin.SE3, g2, M2: pin.SE3) -> float:
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    return coal.distance(g1, coal.Transform3s(M1.rotation, M1.translation), g2,
                         coal.Transform3s(M2.rotation, M2.translation), req, res)


def at(c) -> pin.SE3:
    return pin.SE3(np.eye(3), np.asarray(c, dtype=float))


def unit_quat(rng) -> list[float]:
    q = rng.normal(size=4)
    return list(q / np.linalg.norm(q))


def random_world(rng, ns=2, nb=2, nc=2, spread=0.5) -> dict:
    return {
        "spheres": [{"center": list(rng.normal(size=3) * spread), "radius": float(rng.uniform(0.05, 0.3))}
                    for _ in range(ns)],
        "boxes": [{"pose": list(rng.normal(size=3) * spread) + unit_quat(rng), "size": list(rng.uniform(0.1, 0.8, 3))}
                  for _ in range(nb)],
        "capsules": [{"pose": list(rng.normal(size=3) * spread) + unit_quat(rng),
                      "radius": float(rng.uniform(0.05, 0.2)), "length": float(rng.uniform(0.0, 0.8))}
                     for _ in range(nc)],
    }


def fd_grad(f, c: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Central differences of ``f(c) (...)`` with respect to ``c (..., 3)``."""
    cols = []
    for i in range(3):
        dc = torch.zeros_like(c)
        dc[..., i] = eps
        cols.append((f(c + dc) - f(c - dc)) / (2 * eps))
    return torch.stack(cols, dim=-1)


vec3 = st.lists(st.floats(-1, 1), min_size=3, max_size=3)
quat = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)
radius = st.floats(0.01, 0.5)
size = st.lists(st.floats(0.05, 1.0), min_size=3, max_size=3)


def _rot(q) -> torch.Tensor:
    return quat_to_matrix(torch.tensor(q, dtype=F64))


# -- pairwise distances against coal --------------------------------------------------------------


@SETTINGS
@given(c1=vec3, r1=radius, c2=vec3, r2=radius)
def test_sphere_sphere_matches_coal(c1, r1, c2, r2):
    d, g = sphere_sphere_distance(torch.tensor(c1, dtype=F64), r1, torch.tensor(c2, dtype=F64), r2)
    assert d.item() == pytest.approx(coal_distance(coal.Sphere(r1), at(c1), coal.Sphere(r2), at(c2)), abs=1e-12)
    assert g.norm().item() == pytest.approx(1.0, abs=1e-12)


@SETTINGS
@given(c=vec3, r=radius, pos=vec3, q=quat, s=size)
def test_sphere_box_matches_coal(c, r, pos, q, s):
    """The exact signed distance, inside the box too (coal's sphere-box is exact: minus the depth)."""
    R = _rot(q)
    d, g = sphere_box_distance(torch.tensor(c, dtype=F64), r, R, torch.tensor(pos, dtype=F64),
                               torch.tensor(s, dtype=F64) / 2)
    ref = coal_distance(coal.Sphere(r), at(c), coal.Box(*s), pin.SE3(R.numpy(), np.array(pos)))
    assert d.item() == pytest.approx(ref, abs=1e-9)
    assert g.norm().item() == pytest.approx(1.0, abs=1e-12)


@SETTINGS
@given(c=vec3, r=radius, pos=vec3, q=quat, rc=radius, length=st.floats(0.0, 1.5))
def test_sphere_capsule_matches_coal(c, r, pos, q, rc, length):
    R = _rot(q)
    d, g = sphere_capsule_distance(torch.tensor(c, dtype=F64), r, R, torch.tensor(pos, dtype=F64), rc, length / 2)
    ref = coal_distance(coal.Sphere(r), at(c), coal.Capsule(rc, length), pin.SE3(R.numpy(), np.array(pos)))
    assert d.item() == pytest.approx(ref, abs=1e-9)
    assert g.norm().item() == pytest.approx(1.0, abs=1e-12)


def test_coal_conventions_measured():
    """What the world's coal objects mean: Box takes full edges, Capsule(radius, length) has
    length = distance between the hemisphere centres, penetration is a negative distance."""
    assert np.allclose(coal.Box(1.0, 2.0, 3.0).halfSide, [0.5, 1.0, 1.5])
    assert coal.Capsule(0.1, 1.0).halfLength == pytest.approx(0.5)
    cap, box, s = coal.Capsule(0.1, 1.0), coal.Box(1.0, 2.0, 3.0), coal.Sphere(0.05)
    assert coal_distance(s, at([0, 0, 1.0]), cap, pin.SE3.Identity()) == pytest.approx(0.35)  # tip at z = 0.6
    assert coal_distance(s, at([0, 0, 0.0]), box, pin.SE3.Identity()) == pytest.approx(-0.55)  # depth 0.5 + r
    assert coal_distance(s, at([0.3, 0, 0]), box, pin.SE3.Identity()) == pytest.approx(-0.25)


def test_inside_cases_exact():
    """Deep inside a box: minus the distance to the nearest face minus r; the gradient is that
    face's outward normal. On a capsule's axis and at a sphere's centre: unit subgradients."""
    R, pos, half = torch.eye(3, dtype=F64), torch.zeros(3, dtype=F64), torch.tensor([0.5, 1.0, 1.5], dtype=F64)
    d, g = sphere_box_distance(torch.tensor([0.05, -0.6, 0.2], dtype=F64), 0.05, R, pos, half)
    assert d.item() == pytest.approx(-(0.4 + 0.05)) and torch.equal(g, torch.tensor([0.0, -1.0, 0.0], dtype=F64))
    d, g = sphere_box_distance(torch.zeros(3, dtype=F64), 0.05, R, pos, torch.full((3,), 0.5, dtype=F64))
    assert d.item() == pytest.approx(-0.55) and torch.equal(g, torch.tensor([1.0, 0.0, 0.0], dtype=F64))
    Rc = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=F64)  # axis = base x
    c = torch.tensor([0.2, 0.0, 0.0], dtype=F64)
    d, g = sphere_capsule_distance(c, 0.05, Rc, torch.zeros(3, dtype=F64), 0.1, 0.5)
    assert d.item() == pytest.approx(-0.15) and torch.equal(g, Rc[:, 0])  # the capsule's local x
    d, g = sphere_sphere_distance(torch.ones(3, dtype=F64), 0.1, torch.ones(3, dtype=F64), 0.2)
    assert d.item() == pytest.approx(-0.3) and torch.equal(g, torch.tensor([1.0, 0.0, 0.0], dtype=F64))


def test_pairwise_broadcast_and_finite_differences():
    """Leading dims broadcast; gradients equal central differences (float64) at random points."""
    gen = torch.Generator().manual_seed(0)
    c = torch.randn(4, 1, 5, 3, generator=gen, dtype=F64)
    q = torch.randn(3, 1, 4, generator=gen, dtype=F64)
    R, pos = quat_to_matrix(q), torch.randn(3, 1, 3, generator=gen, dtype=F64) * 0.3
    half, r = torch.rand(3, 1, 3, generator=gen, dtype=F64) * 0.5 + 0.1, torch.rand(5, generator=gen, dtype=F64) * 0.1
    cases = {
        "sphere": lambda x: sphere_sphere_distance(x, r, pos, 0.2),
        "box": lambda x: sphere_box_distance(x, r, R, pos, half),
        "capsule": lambda x: sphere_capsule_distance(x, r, R, pos, 0.15, half[..., 0]),
    }
    for name, f in cases.items():
        d, g = f(c)
        assert d.shape == (4, 3, 5) and g.shape == (4, 3, 5, 3), name
        assert torch.allclose(g, fd_grad(lambda x: f(x)[0], c), atol=1e-7), name
    d32, g32 = sphere_box_distance(c.float(), r.float(), R.float(), pos.float(), half.float())
    assert d32.dtype == g32.dtype == torch.float32
    assert torch.allclose(d32.double(), cases["box"](c)[0], atol=1e-5)


def test_gradcheck_box_and_capsule():
    """Closed-form gradients agree with autograd's numerical check (float64)."""
    gen = torch.Generator().manual_seed(3)
    R = quat_to_matrix(torch.randn(6, 4, generator=gen, dtype=F64))
    pos, half = torch.randn(6, 3, generator=gen, dtype=F64) * 0.2, torch.rand(6, 3, generator=gen, dtype=F64) + 0.1
    c = torch.randn(6, 3, generator=gen, dtype=F64)
    for f in (lambda x: sphere_box_distance(x, 0.1, R, pos, half),
              lambda x: sphere_capsule_distance(x, 0.1, R, pos, 0.2, 0.3)):
        d, g = f(c)
        assert torch.allclose(g, fd_grad(lambda x: f(x)[0], c), atol=1e-7)


# -- world_distances ------------------------------------------------------------------------------


def coal_world(world: World, row: int, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(K, M_present) coal distances of spheres to the row's obstacles, in column order."""
    objs = world.coal_objects(row)
    return np.array([[coal_distance(coal.Sphere(float(r)), at(c), g, M) for _, g, M in objs]
                     for c, r in zip(centers, radii)])


@pytest.mark.parametrize("seed", [0, 1])
def test_world_distances_match_coal_and_finite_differences(seed):
    rng = np.random.default_rng(seed)
    w = World.from_dict(random_world(rng, 2, 3, 2))
    N, K = 6, 9
    c = torch.tensor(rng.normal(size=(N, K, 3)) * 0.6)
    r = torch.tensor(rng.uniform(0.01, 0.15, K))
    d, g = world_distances(c, r, w.tensors(F64, c.device))
    assert d.shape == (N, K, 7) and g.shape == (N, K, 7, 3)
    assert (d < 0).any() and (d > 0).any()  # penetration and clearance both covered
    for n in range(N):
        assert np.allclose(d[n].numpy(), coal_world(w, 0, c[n].numpy(), r.numpy()), atol=1e-9)
    assert torch.allclose(g, fd_grad(lambda x: world_distances(x, r, w.tensors())[0], c), atol=1e-6)
    assert torch.allclose(g.norm(dim=-1), torch.ones(()).double())


def test_world_distances_deep_inside_every_kind():
    """Centres inside an inner box (a box's interior, a capsule's axis, a sphere's centre) take
    the rare path: still coal's distance and a unit gradient."""
    w = World.from_dict({
        "spheres": [{"center": [0.0, 0.0, 0.0], "radius": 0.3}],
        "boxes": [{"pose": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], "size": [1.0, 0.6, 2.0]}],
        "capsules": [{"pose": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], "radius": 0.2, "length": 1.0}],
    })
    c = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.3], [0.1, 0.05, -0.2]]], dtype=F64)
    r = torch.tensor([0.05, 0.02, 0.1], dtype=F64)
    d, g = world_distances(c, r, w.tensors())
    assert np.allclose(d[0].numpy(), coal_world(w, 0, c[0].numpy(), r.numpy()), atol=1e-12)
    assert torch.allclose(g.norm(dim=-1), torch.ones((), dtype=F64))
    assert torch.equal(g[0, 0, 0], torch.tensor([1.0, 0.0, 0.0], dtype=F64))  # at a sphere's centre: +x
    assert torch.equal(g[0, 2, 1], torch.tensor([0.0, 1.0, 0.0], dtype=F64))  # nearest face of the box: +y
    assert d[0, 2, 1].item() == pytest.approx(-(0.25 + 0.1))


def test_world_distances_per_row_worlds_differ():
    """Every row its own obstacles (different counts): each problem sees only its row's, padding
    columns are +inf with zero gradient, and each row equals that world alone."""
    rng = np.random.default_rng(5)
    dicts = [random_world(rng, ns, nb, nc) for ns, nb, nc in [(1, 0, 2), (3, 1, 0), (0, 2, 1), (0, 0, 0)]]
    wp = World.from_dict(dicts)
    assert wp.per_row and wp.rows == 4 and (wp.n_spheres, wp.n_boxes, wp.n_capsules) == (3, 2, 2)
    assert wp.counts().tolist() == [3, 4, 3, 0]
    N, K = 10, 5
    row = torch.tensor([0, 1, 2, 3, 3, 2, 1, 0, 1, 2])
    c, r = torch.tensor(rng.normal(size=(N, K, 3)) * 0.6), torch.tensor(rng.uniform(0.02, 0.1, K))
    d, g = world_distances(c, r, wp.tensors(), row)
    for n in range(N):
        i = int(row[n])
        present = np.concatenate([wp.sphere_present[i], wp.box_present[i], wp.capsule_present[i]])
        assert np.allclose(d[n][:, present].numpy(), coal_world(wp, i, c[n].numpy(), r.numpy()), atol=1e-9)
        assert torch.isinf(d[n][:, ~present]).all() and (d[n][:, ~present] > 0).all()
        assert (g[n][:, ~present] == 0).all()
        alone = World.from_dict(dicts[i])
        if not alone.empty:
            da, ga = world_distances(c[n:n + 1], r, alone.tensors())
            assert torch.allclose(d[n][:, present], da[0], atol=1e-12) and torch.allclose(g[n][:, present], ga[0])
    assert torch.allclose(g, fd_grad(lambda x: world_distances(x, r, wp.tensors(), row)[0].nan_to_num(posinf=0), c),
                          atol=1e-6)


def test_world_distances_shapes_dtypes_blocks(monkeypatch):
    """Leading dims, float32, blocks of problems (N beyond one CPU block), no-gradient mode, an
    empty world, radii per problem."""
    import batchik.collision.distance as D

    rng = np.random.default_rng(2)
    w = World.from_dict(random_world(rng, 1, 1, 1))
    c = torch.tensor(rng.normal(size=(2, 3, 4, 3)))
    r = torch.tensor(rng.uniform(0.01, 0.1, 4))
    d, g = world_distances(c, r, w.tensors())
    d2, g2 = world_distances(c.reshape(6, 4, 3), r, w.tensors())
    assert d.shape == (2, 3, 4, 3) and g.shape == (2, 3, 4, 3, 3)
    assert torch.equal(d.reshape(6, 4, 3), d2) and torch.equal(g.reshape(6, 4, 3, 3), g2)
    d32, g32 = world_distances(c.float(), r.float(), w.tensors(torch.float32))
    assert d32.dtype == g32.dtype == torch.float32
    assert torch.allclose(d32.double(), d, atol=1e-5) and torch.allclose(g32.double(), g, atol=1e-4)
    dn, gn = world_distances(c, r, w.tensors(), with_grad=False)
    assert gn is None and torch.equal(dn, d)
    rows = torch.tensor(rng.uniform(0.01, 0.1, (2, 3, 4)))
    dr, _ = world_distances(c, rows, w.tensors())
    assert torch.allclose(dr, d + r[:, None] - rows[..., None])
    monkeypatch.setattr(D, "_CPU_BLOCK", 4 * 9 * 100)  # blocks of 100 problems
    big = torch.tensor(rng.normal(size=(257, 4, 3)))
    db, gb = world_distances(big, r, w.tensors())
    ref = [world_distances(big[i:i + 1], r, w.tensors()) for i in (0, 100, 256)]
    for (dd, gg), i in zip(ref, (0, 100, 256)):
        assert torch.equal(db[i:i + 1], dd) and torch.equal(gb[i:i + 1], gg)
    wm = World.from_dict(random_world(rng, 4, 4, 3))  # M = 11: the O(M) multiply-add path
    cm = torch.tensor(rng.normal(size=(3, 4, 3)))
    dm, gm = world_distances(cm, r, wm.tensors())
    assert torch.allclose(gm, fd_grad(lambda x: world_distances(x, r, wm.tensors())[0], cm), atol=1e-6)
    de, ge = world_distances(c, r, World().tensors())
    assert de.shape == (2, 3, 4, 0) and ge.shape == (2, 3, 4, 0, 3)


def test_world_distances_errors():
    w = World.from_dict({"spheres": [{"center": [0, 0, 0], "radius": 0.1}]})
    wp = World.stack([w, w])
    c = torch.zeros(2, 3, 3, dtype=F64)
    with pytest.raises(InputTypeError, match=r"^world: expected World.tensors\(dtype, device\), got World"):
        world_distances(c, torch.ones(3, dtype=F64), w)
    with pytest.raises(InputTypeError, match=r"^world: tensors of torch.float64 on cpu, centers of torch.float32"):
        world_distances(c.float(), torch.ones(3), w.tensors())
    with pytest.raises(InputError, match=r"^centers: expected shape \(N, K, 3\), got \(2, 3, 4\)"):
        world_distances(torch.zeros(2, 3, 4, dtype=F64), torch.ones(3, dtype=F64), w.tensors())
    with pytest.raises(InputError, match=r"^row: needed for a per-row world of 2 rows, got None"):
        world_distances(c, torch.ones(3, dtype=F64), wp.tensors())
    with pytest.raises(InputError, match=r"^row: expected shape \(2,\), got \(3,\)"):
        world_distances(c, torch.ones(3, dtype=F64), wp.tensors(), torch.zeros(3, dtype=torch.long))


# -- World: forms, rows, coal objects ---------------------------------------------------------------


def test_json_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    spec = random_world(rng, 2, 2, 1)
    w = World.from_dict(spec)
    assert not w.per_row and w.rows == 1 and w.n_obstacles == 5 and not w.empty
    path = w.to_json(tmp_path / "w.json")
    back = World.from_json(path)
    assert back == w and json.loads(path.read_text()) == w.to_dict() == w.describe()
    assert np.array_equal(back.box_poses, w.box_poses) and np.array_equal(back.capsule_lengths, w.capsule_lengths)
    # per row: a JSON list of dicts
    rows = [random_world(rng, 1, 0, 0), {}, random_world(rng, 0, 2, 1)]
    json.dump(rows, open(tmp_path / "rows.json", "w"))
    wp = check_world("world", tmp_path / "rows.json")
    assert wp.per_row and wp.rows == 3 and wp.counts().tolist() == [1, 0, 3]
    assert wp.to_dict()[1] == {"spheres": [], "boxes": [], "capsules": []}
    assert World.from_json(wp.to_json(tmp_path / "again.json")) == wp
    assert check_world("world", str(tmp_path / "w.json")) == w
    assert check_world("world", spec) == w and check_world("world", None) is None and check_world("world", w) is w


def test_constructor_arrays_and_masks():
    w = World(sphere_centers=[[0.0, 0.0, 1.0]], sphere_radii=[0.2], box_poses=[[0, 0, 0, 0, 0, 0, 1]],
              box_sizes=[[1, 2, 3]])
    assert w.sphere_centers.shape == (1, 1, 3) and w.capsule_poses.shape == (1, 0, 7) and not w.per_row
    assert not w.sphere_centers.flags.writeable
    wp = World(sphere_centers=np.zeros((3, 2, 3)), sphere_radii=np.full((3, 2), 0.1),
               sphere_present=np.array([[True, True], [True, False], [False, False]]))
    assert wp.per_row and wp.counts().tolist() == [2, 1, 0]
    # a row given without its row axis broadcasts over the others' rows
    wb = World(sphere_centers=np.zeros((3, 1, 3)), sphere_radii=np.full((3, 1), 0.1), box_poses=[[0, 0, 0, 0, 0, 0, 1]],
               box_sizes=[[1, 1, 1]])
    assert wb.box_poses.shape == (3, 1, 7)
    # quaternions within 1e-6 of unit norm are normalised
    q = np.array([0.0, 0.0, 0.0, 1.0 + 5e-7])
    wq = World(box_poses=[np.r_[0, 0, 0, q]], box_sizes=[[1, 1, 1]])
    assert np.linalg.norm(wq.box_poses[0, 0, 3:]) == pytest.approx(1.0, abs=1e-15)
    # padding is canonical and ignored (NaN in an absent slot is fine)
    wn = World(sphere_centers=[[np.nan, 0, 0]], sphere_radii=[np.nan], sphere_present=np.array([False]))
    assert wn.empty and np.array_equal(wn.sphere_centers, np.zeros((1, 1, 3)))
    assert World().empty and World().rows == 1 and World().n_obstacles == 0


def test_stack_and_take():
    rng = np.random.default_rng(3)
    a, b, c = (World.from_dict(random_world(rng, *n)) for n in [(1, 2, 0), (3, 0, 1), (0, 1, 1)])
    s = World.stack([a, b, c])
    assert s.per_row and s.rows == 3 and (s.n_spheres, s.n_boxes, s.n_capsules) == (3, 2, 1)
    assert s.take(1) == b and not s.take(1).per_row and s.take(-1) == c
    t = s.take([2, 0, 2])
    assert t.per_row and t.rows == 3 and t.to_dict() == [c.to_dict(), a.to_dict(), c.to_dict()]
    assert (t.n_spheres, t.n_boxes, t.n_capsules) == (1, 2, 1)  # columns absent in every taken row dropped
    assert s.take(np.array([False, True, False])).to_dict() == [b.to_dict()]
    assert s.take(slice(0, 2)).to_dict() == [a.to_dict(), b.to_dict()]
    assert s.take(torch.tensor([1])).rows == 1
    assert a.take([0, 5]) is a  # a shared world is every batch element's
    assert World.stack([s, a]).rows == 4
    assert s.take(0).coal_objects(0)[0][0] == "world_sphere_0"


def test_coal_objects():
    w = World.from_dict({
        "spheres": [{"center": [0.1, 0.2, 0.3], "radius": 0.25}],
        "boxes": [{"pose": [1.0, 0.0, 0.0, 0.0, 0.0, 0.7071067811865476, 0.7071067811865476], "size": [0.2, 0.4, 0.6]}],
        "capsules": [{"pose": [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0], "radius": 0.05, "length": 0.3}],
    })
    (n1, g1, M1), (n2, g2, M2), (n3, g3, M3) = w.coal_objects()
    assert (n1, n2, n3) == ("world_sphere_0", "world_box_0", "world_capsule_0")
    assert isinstance(g1, coal.Sphere) and g1.radius == 0.25 and np.allclose(M1.translation, [0.1, 0.2, 0.3])
    assert isinstance(g2, coal.Box) and np.allclose(g2.halfSide, [0.1, 0.2, 0.3])
    assert np.allclose(M2.rotation, [[0, -1, 0], [1, 0, 0], [0, 0, 1]]) and np.allclose(M2.translation, [1, 0, 0])
    assert isinstance(g3, coal.Capsule) and g3.radius == 0.05 and g3.halfLength == pytest.approx(0.15)
    assert w.coal_objects(7)[0][0] == "world_sphere_0"  # a shared world: every row is row 0
    with pytest.raises(InputError, match=r"^row: 2 out of range for a world of 2 rows"):
        World.stack([w, w]).coal_objects(2)
    with pytest.raises(InputTypeError, match=r"^row: expected an int, got 'a'"):
        w.coal_objects("a")


def test_tensors_form():
    rng = np.random.default_rng(4)
    w = World.from_dict(random_world(rng, 1, 1, 1))
    t = w.tensors(torch.float32)
    assert isinstance(t, WorldTensors) and t is w.tensors(torch.float32) and t.dtype == torch.float32
    assert t.rotations.shape == (1, 3, 3, 3) and t.n_obstacles == 3 and not t.per_row
    R = t.rotations.double()
    assert torch.allclose(R[0, 1], quat_to_matrix(torch.tensor(w.box_poses[0, 0, 3:])), atol=1e-7)
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3, dtype=F64).expand(1, 3, 3, 3), atol=1e-6)
    assert torch.allclose(t.half_sizes[0, 2].double(), torch.tensor([0, 0, w.capsule_lengths[0, 0] / 2]))
    with pytest.raises(InputTypeError, match=r"^dtype: expected a floating-point torch dtype, got"):
        w.tensors(torch.int64)


# -- validation messages ----------------------------------------------------------------------------

S = {"center": [0, 0, 0], "radius": 0.1}
B = {"pose": [0, 0, 0, 0, 0, 0, 1], "size": [1, 1, 1]}
C = {"pose": [0, 0, 0, 0, 0, 0, 1], "radius": 0.1, "length": 0.5}


@pytest.mark.parametrize(
    "spec, err, pattern",
    [
        ({"spheres": [S], "cylinders": []}, InputError,
         r"^obstacles: unknown key 'cylinders'; expected 'spheres', 'boxes', 'capsules'$"),
        ({"sphere": [S]}, InputError, r"^obstacles: unknown key 'sphere' \(did you mean 'spheres'\?\)"),
        ({"spheres": S}, InputTypeError, r"^obstacles: spheres: expected a list of dicts, got dict"),
        ({"spheres": [[0, 0, 0]]}, InputTypeError,
         r"^obstacles: spheres\[0\]: expected a dict with keys 'center', 'radius', got list"),
        ({"spheres": [S, {"center": [0, 0, 0], "radius": -0.1}]}, InputError,
         r"^obstacles: spheres\[1\].radius: expected a number > 0 \[m\], got -0.1$"),
        ({"spheres": [{"center": [0, 0, 0], "radius": float("nan")}]}, InputError,
         r"^obstacles: spheres\[0\].radius: expected a finite number \[m\], got nan"),
        ({"spheres": [{"center": [0, 0], "radius": 0.1}]}, InputError,
         r"^obstacles: spheres\[0\].center: expected 3 numbers \[x, y, z\], got 2: \[0, 0\]"),
        ({"spheres": [{"center": [0, 0, float("nan")], "radius": 0.1}]}, InputError,
         r"^obstacles: spheres\[0\].center: expected finite numbers \[x, y, z\], got \[0.0, 0.0, nan\]"),
        ({"spheres": [{"center": [0, "a", 0], "radius": 0.1}]}, InputTypeError,
         r"^obstacles: spheres\[0\].center: expected a list of 3 numbers \[x, y, z\], got \[0, \"a\", 0\]"),
        ({"spheres": [{"center": [0, 0, 0], "radius": True}]}, InputTypeError,
         r"^obstacles: spheres\[0\].radius: expected a number \[m\], got True"),
        ({"spheres": [{"center": [0, 0, 0]}]}, InputError,
         r"^obstacles: spheres\[0\]: missing key 'radius' \(a sphere has 'center', 'radius'\)"),
        ({"spheres": [{"center": [0, 0, 0], "radius": 0.1, "colour": "red"}]}, InputError,
         r"^obstacles: spheres\[0\]: unknown key 'colour'; expected 'center', 'radius'"),
        ({"boxes": [{"pose": [0, 0, 0, 0, 0, 0, 1], "sizes": [1, 1, 1]}]}, InputError,
         r"^obstacles: boxes\[0\]: unknown key 'sizes' \(did you mean 'size'\?\); expected 'pose', 'size'"),
        ({"boxes": [{"pose": [0, 0, 0, 0, 0, 0, 1], "size": [1, 0, 1]}]}, InputError,
         r"^obstacles: boxes\[0\].size: expected edge lengths > 0 \[m\], got \[1.0, 0.0, 1.0\]"),
        ({"boxes": [{"pose": [0, 0, 0, 1, 0, 0], "size": [1, 1, 1]}]}, InputError,
         r"^obstacles: boxes\[0\].pose: expected 7 numbers \[x, y, z, qx, qy, qz, qw\], got 6"),
        ({"boxes": [{"pose": [0, 0, 0, 0, 0, 0.7071, 0.7071], "size": [1, 1, 1]}]}, InputError,
         r"^obstacles: boxes\[0\].pose: quaternion \[qx, qy, qz, qw\] = \[0.0, 0.0, 0.7071, 0.7071\] has norm "
         r"0.99999\d*; a unit quaternion \(norm 1 within 1e-06\) is wanted: write more digits"),
        ({"boxes": [{"pose": [0, 0, 0, 0, 0, 0, 0], "size": [1, 1, 1]}]}, InputError,
         r"^obstacles: boxes\[0\].pose: quaternion .* has norm 0;"),
        ({"capsules": [{"pose": C["pose"], "radius": 0.1, "length": -1}]}, InputError,
         r"^obstacles: capsules\[0\].length: expected a number >= 0 \[m\], got -1"),
        ({"capsules": [{"pose": C["pose"], "radius": 0.1}]}, InputError,
         r"^obstacles: capsules\[0\]: missing key 'length' \(a capsule has 'pose', 'radius', 'length'\)"),
        ([{"spheres": [S]}, {"boxes": [{"pose": B["pose"], "size": [1, 1, -1]}]}], InputError,
         r"^obstacles: \[1\]: boxes\[0\].size: expected edge lengths > 0 \[m\], got \[1.0, 1.0, -1.0\]"),
        ([{"spheres": [S]}, 3], InputTypeError,
         r"^obstacles: \[1\]: expected a dict with keys 'spheres', 'boxes', 'capsules', got 3"),
        ([], InputError, r"^obstacles: expected at least one row \(a list of world dicts\), got \[\]"),
        (3.5, InputTypeError, r"^obstacles: expected a World, a dict, a list of dicts, a JSON path or None, got 3.5"),
    ],
)
def test_check_world_messages(spec, err, pattern):
    with pytest.raises(err, match=pattern) as info:
        check_world("obstacles", spec)
    assert info.value.argument == "obstacles"


def test_check_world_files(tmp_path):
    with pytest.raises(InputError, match=r"^world: no such file '.*missing.json' \(expected a world JSON file\)"):
        check_world("world", tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text('{"spheres": [}')
    with pytest.raises(InputError,
                       match=r"^world: '.*bad.json' is not valid JSON \(Expecting value at line 1, column 14\)"):
        check_world("world", str(tmp_path / "bad.json"))
    (tmp_path / "bad2.json").write_text('{"boxes": [{"pose": [0, 0, 0, 0, 0, 0, 1], "size": [1, 1]}]}')
    with pytest.raises(InputError, match=r"^world: boxes\[0\].size: expected 3 numbers"):
        check_world("world", tmp_path / "bad2.json")


@pytest.mark.parametrize(
    "kwargs, err, pattern",
    [
        (dict(sphere_centers=[[0, 0, 0]], sphere_radii=[-0.1]), InputError,
         r"^sphere_radii: expected > 0 \[m\], got -0.1 at row 0, index 0"),
        (dict(sphere_centers=[[0, 0]], sphere_radii=[0.1]), InputError,
         r"^sphere_centers: expected shape \(R, N, 3\) or \(N, 3\), got \(1, 2\)"),
        (dict(sphere_centers=[[0, 0, 0]]), InputError,
         r"^sphere_radii: missing; spheres need sphere_centers, sphere_radii"),
        (dict(sphere_centers=[[0, 0, 0], [1, 1, 1]], sphere_radii=[0.1]), InputError,
         r"^sphere_centers: the sphere arrays disagree on the count: "
         r"sphere_centers \(1, 2, 3\), sphere_radii \(1, 1\)"),
        (dict(sphere_centers=[[np.inf, 0, 0]], sphere_radii=[0.1]), InputError,
         r"^sphere_centers: non-finite value \(NaN or inf\) at row 0, index 0: \[inf, 0.0, 0.0\]"),
        (dict(box_poses=[[0, 0, 0, 0, 0, 0, 2]], box_sizes=[[1, 1, 1]]), InputError,
         r"^box_poses: quaternion \[qx, qy, qz, qw\] of norm 2 at row 0, index 0; a unit quaternion"),
        (dict(box_poses=[[0, 0, 0, 0, 0, 0, 1]], box_sizes=[[1, -1, 1]]), InputError,
         r"^box_sizes: expected > 0 \[m\], got \[1.0, -1.0, 1.0\] at row 0, index 0"),
        (dict(capsule_poses=[[0, 0, 0, 0, 0, 0, 1]], capsule_radii=[0.1], capsule_lengths=[-0.2]), InputError,
         r"^capsule_lengths: expected >= 0 \[m\], got -0.2 at row 0, index 0"),
        (dict(sphere_centers=np.zeros((2, 1, 3)), sphere_radii=np.ones((3, 1))), InputError,
         r"^world: the arrays disagree on the number of rows R"),
        (dict(sphere_centers=np.zeros((2, 1, 3)), sphere_radii=np.ones((2, 1)), per_row=False), InputError,
         r"^per_row: a shared world has one row, got R = 2; pass per_row=True"),
        (dict(sphere_centers=[[0, 0, 0]], sphere_radii=[0.1], sphere_present=[1]), InputTypeError,
         r"^sphere_present: expected a bool array, got dtype int64"),
        (dict(sphere_centers=[["a", 0, 0]], sphere_radii=[0.1]), InputTypeError,
         r"^sphere_centers: expected a real array, got dtype <U"),
    ],
)
def test_constructor_messages(kwargs, err, pattern):
    with pytest.raises(err, match=pattern):
        World(**kwargs)


def test_take_and_stack_messages():
    w = World.stack([World(), World()])
    with pytest.raises(InputError, match=r"^index: row 2 out of range for a world of 2 rows"):
        w.take(2)
    with pytest.raises(InputError, match=r"^index: row -3 out of range for a world of 2 rows"):
        w.take([0, -3])
    with pytest.raises(InputError, match=r"^index: a bool mask of shape \(2,\) is wanted, got \(3,\)"):
        w.take(np.array([True, False, True]))
    with pytest.raises(InputError, match=r"^index: selects no row"):
        w.take([])
    with pytest.raises(InputTypeError, match=r"^index: expected an int, a slice, ints or a bool mask, got list"):
        w.take([0.5])
    with pytest.raises(InputTypeError, match=r"^worlds: expected a list of World, got dict"):
        World.stack([World(), {}])
    with pytest.raises(InputError, match=r"^worlds: expected at least one World, got \[\]"):
        World.stack([])
