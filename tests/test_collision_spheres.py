"""Spheres fitted to collision geometry: they contain it (every surface point, checked on fresh
samples the fit never saw) and reach no farther beyond it than the overshoot they report (checked
with trimesh's signed distance, or the primitive's exact distance)."""

from __future__ import annotations

import functools
import time

import coal
import numpy as np
import pinocchio as pin
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from batchik.collision.spheres import SphereFit, fit_geometry, fit_spheres, geometry_mesh
from batchik.errors import InputError, InputTypeError, RobotError

from .conftest import robot

EPS = 1e-9  # [m] float64 round-off allowed in containment


@functools.lru_cache(maxsize=None)
def collision_objects(name: str) -> dict[str, pin.GeometryObject]:
    r = robot(name)
    g = r.oracle.geometry_model("collision")
    return {go.name: go for go in g.geometryObjects}


@functools.lru_cache(maxsize=None)
def panda_mesh(link: str) -> trimesh.Trimesh:
    return trimesh.Trimesh(*geometry_mesh(collision_objects("panda")[f"panda_{link}_0"]))


@functools.lru_cache(maxsize=None)
def panda_fit(link: str, tolerance: float, max_spheres: int = 32) -> SphereFit:
    m = panda_mesh(link)
    return fit_spheres(m.vertices, m.faces, tolerance=tolerance, max_spheres=max_spheres)


def geometry_object(geom, mesh_path: str = "") -> pin.GeometryObject:
    return pin.GeometryObject("g", 0, pin.SE3.Identity(), geom, mesh_path)


def outside_by(fit: SphereFit, points: np.ndarray) -> np.ndarray:
    """(N,) how far each point lies outside the union of spheres (<= 0 inside)."""
    d = np.linalg.norm(points[:, None, :] - fit.centers[None], axis=-1) - fit.radii[None]
    return d.min(axis=1)


def sphere_points(fit: SphereFit, n: int = 400, seed: int = 0) -> np.ndarray:
    """Points on every sphere's surface and inside every ball, (k * 2n, 3)."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(len(fit), n, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    shell = fit.centers[:, None] + fit.radii[:, None, None] * u
    inner = fit.centers[:, None] + fit.radii[:, None, None] * rng.uniform(size=(len(fit), n, 1)) ** (1 / 3) * u
    return np.concatenate([shell, inner], axis=1).reshape(-1, 3)


def reach_beyond_mesh(fit: SphereFit, mesh: trimesh.Trimesh) -> float:
    """Largest distance from the solid of any sampled point of the spheres (trimesh: > 0 inside)."""
    p = sphere_points(fit)
    p = p[~mesh.contains(p)]  # outside points only
    if len(p) == 0:
        return 0.0
    return float(-trimesh.proximity.signed_distance(mesh, p).min())


def fresh_surface(mesh: trimesh.Trimesh, n: int = 20000, seed: int = 12345) -> np.ndarray:
    samples, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.concatenate([samples, mesh.vertices])


# ---- Panda meshes -------------------------------------------------------------------------------


@pytest.mark.parametrize("link", ["link1", "link5", "hand"])
def test_spheres_contain_every_fresh_surface_sample_of_panda_links(link):
    mesh = panda_mesh(link)
    fit = panda_fit(link, 0.01)
    assert 1 <= len(fit) <= 32
    assert outside_by(fit, fresh_surface(mesh)).max() <= EPS


@pytest.mark.parametrize("link", ["link1", "link5", "hand"])
def test_spheres_contain_random_points_inside_panda_links(link):
    mesh = panda_mesh(link)
    fit = panda_fit(link, 0.01)
    rng = np.random.default_rng(7)
    p = rng.uniform(*mesh.bounds, size=(20000, 3))
    p = p[mesh.contains(p)]
    assert outside_by(fit, p).max() <= EPS


@pytest.mark.parametrize("link", ["link1", "link5", "hand"])
def test_no_point_of_the_spheres_lies_farther_than_the_overshoot_from_panda_links(link):
    mesh = panda_mesh(link)
    fit = panda_fit(link, 0.01)
    reach = reach_beyond_mesh(fit, mesh)
    assert reach <= fit.overshoot + 1e-7
    assert reach >= 0.5 * fit.overshoot  # the bound is tight, not merely true


def test_a_generous_sphere_budget_reaches_the_tolerance_on_a_panda_link():
    fit = panda_fit("link7", 0.01, max_spheres=200)
    assert fit.overshoot <= 0.01
    assert reach_beyond_mesh(fit, panda_mesh("link7")) <= fit.overshoot + 1e-7


def test_too_few_spheres_grow_the_reach_and_say_so():
    mesh = panda_mesh("link1")
    fit = panda_fit("link1", 0.01, max_spheres=3)
    assert len(fit) <= 3
    assert fit.overshoot > 0.01  # link1 needs ~45 spheres for 1 cm
    assert outside_by(fit, fresh_surface(mesh)).max() <= EPS
    assert reach_beyond_mesh(fit, mesh) <= fit.overshoot + 1e-7


def test_a_tighter_tolerance_takes_more_spheres_and_overshoots_less():
    loose = panda_fit("link7", 0.02, max_spheres=500)
    tight = panda_fit("link7", 0.01, max_spheres=500)
    assert len(tight) > len(loose)
    assert tight.overshoot < loose.overshoot
    assert loose.overshoot <= 0.02 and tight.overshoot <= 0.01


def test_a_panda_link_is_fitted_in_well_under_a_second():
    m = panda_mesh("link7")
    start = time.perf_counter()
    fit_spheres(m.vertices, m.faces, tolerance=0.01)
    assert time.perf_counter() - start < 2.0  # ~0.15 s alone; a shared 2-core host can be 5x slower


def test_the_same_seed_gives_the_same_spheres_and_another_seed_another_valid_cover():
    m = panda_mesh("link6")
    a = fit_spheres(m.vertices, m.faces, tolerance=0.02, seed=3)
    b = fit_spheres(m.vertices, m.faces, tolerance=0.02, seed=3)
    np.testing.assert_array_equal(a.centers, b.centers)
    np.testing.assert_array_equal(a.radii, b.radii)
    assert a.overshoot == b.overshoot
    c = fit_spheres(m.vertices, m.faces, tolerance=0.02, seed=4)
    assert outside_by(c, fresh_surface(m)).max() <= EPS
    assert c.overshoot <= 0.02


def test_sphere_fit_is_frozen_with_read_only_arrays():
    fit = panda_fit("link7", 0.01)
    assert fit.centers.dtype == np.float64 and fit.centers.shape == (len(fit), 3)
    assert fit.radii.shape == (len(fit),) and (fit.radii > 0).all()
    with pytest.raises(AttributeError):
        fit.overshoot = 0.0
    with pytest.raises(ValueError):
        fit.radii[0] = 1.0


# ---- primitives ---------------------------------------------------------------------------------


def box_distance(p: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Exact distance from points outside an axis-aligned box centred at 0 (0 inside)."""
    return np.linalg.norm(np.maximum(np.abs(p) - half, 0.0), axis=-1)


def cylinder_distance(p: np.ndarray, r: float, h: float) -> np.ndarray:
    radial = np.maximum(np.linalg.norm(p[:, :2], axis=1) - r, 0.0)
    axial = np.maximum(np.abs(p[:, 2]) - h, 0.0)
    return np.hypot(radial, axial)


def capsule_distance(p: np.ndarray, r: float, h: float) -> np.ndarray:
    q = p.copy()
    q[:, 2] = np.sign(p[:, 2]) * np.maximum(np.abs(p[:, 2]) - h, 0.0)
    return np.maximum(np.linalg.norm(q, axis=1) - r, 0.0)


def cylinder_surface(r: float, h: float, n: int, rng) -> np.ndarray:
    a = rng.uniform(0, 2 * np.pi, n)
    side = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-h, h, n)], 1)
    rho = r * np.sqrt(rng.uniform(size=n))
    b = rng.uniform(0, 2 * np.pi, n)
    caps = np.stack([rho * np.cos(b), rho * np.sin(b), np.where(rng.uniform(size=n) < 0.5, -h, h)], 1)
    rim = np.stack([r * np.cos(a), r * np.sin(a), np.where(rng.uniform(size=n) < 0.5, -h, h)], 1)
    return np.concatenate([side, caps, rim])


def test_a_box_is_covered_exactly_and_the_overshoot_is_its_true_reach():
    half = np.array([0.05, 0.02, 0.08])
    fit = fit_geometry(geometry_object(coal.Box(*(2 * half))), tolerance=0.01, max_spheres=128)  # ~70 needed
    corners = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T * half
    m = trimesh.creation.box(extents=2 * half)
    assert outside_by(fit, np.concatenate([fresh_surface(m), corners])).max() <= EPS
    reach = box_distance(sphere_points(fit), half).max()
    assert reach <= fit.overshoot + 1e-12
    assert fit.overshoot <= 0.01


def test_the_true_cylinder_not_only_its_polygon_is_covered():
    r, h = 0.04, 0.1
    fit = fit_geometry(geometry_object(coal.Cylinder(r, 2 * h)), tolerance=0.01, max_spheres=64)
    pts = cylinder_surface(r, h, 5000, np.random.default_rng(1))
    assert outside_by(fit, pts).max() <= EPS
    # the circumscribed polygon adds r (1 / cos(pi / 64) - 1) = 0.05 mm to the reach beyond the cylinder
    assert cylinder_distance(sphere_points(fit), r, h).max() <= fit.overshoot + 1.3e-3 * r


def test_the_true_capsule_is_covered():
    r, h = 0.03, 0.07
    fit = fit_geometry(geometry_object(coal.Capsule(r, 2 * h)), tolerance=0.005, max_spheres=64)
    rng = np.random.default_rng(2)
    u = rng.normal(size=(6000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    ends = r * u + np.where(u[:, 2:] > 0, h, -h) * np.array([0, 0, 1.0])
    a = rng.uniform(0, 2 * np.pi, 3000)
    side = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-h, h, 3000)], 1)
    assert outside_by(fit, np.concatenate([ends, side])).max() <= EPS
    assert capsule_distance(sphere_points(fit), r, h).max() <= fit.overshoot + 1e-3 * r


def test_a_sphere_primitive_gives_one_exact_sphere():
    fit = fit_geometry(geometry_object(coal.Sphere(0.07)))
    assert len(fit) == 1 and fit.radii[0] == 0.07 and fit.overshoot == 0.0
    np.testing.assert_array_equal(fit.centers, np.zeros((1, 3)))


def test_a_sphere_as_a_mesh_gives_one_sphere_of_about_its_radius():
    fit = fit_spheres(*geometry_mesh(geometry_object(coal.Sphere(0.07))), tolerance=0.01)
    assert len(fit) == 1
    assert np.linalg.norm(fit.centers[0]) < 1e-3
    assert 0.07 <= fit.radii[0] <= 0.0715
    assert fit.overshoot <= 0.01


@settings(max_examples=12, deadline=None)
@given(st.tuples(*[st.floats(0.005, 0.25)] * 3), st.integers(0, 2**32))
def test_random_boxes_are_covered_within_the_reported_overshoot(size, seed):
    half = np.asarray(size) / 2
    m = trimesh.creation.box(extents=2 * half)
    fit = fit_spheres(m.vertices, m.faces, tolerance=0.01, max_spheres=32, seed=seed)
    assert 1 <= len(fit) <= 32
    assert outside_by(fit, fresh_surface(m, 4000, seed=seed % 1000)).max() <= EPS
    assert box_distance(sphere_points(fit, 100), half).max() <= fit.overshoot + 1e-12


def test_an_open_mesh_is_covered_and_measured_against_its_hull():
    m = trimesh.creation.box(extents=[0.1, 0.06, 0.04])
    open_faces = m.faces[:-2]  # one face of the box missing
    fit = fit_spheres(m.vertices, open_faces, tolerance=0.01)
    assert outside_by(fit, fresh_surface(trimesh.Trimesh(m.vertices, open_faces))).max() <= EPS
    assert box_distance(sphere_points(fit), np.array([0.05, 0.03, 0.02])).max() <= fit.overshoot + 1e-12


def test_a_flat_mesh_is_covered_by_spheres_centred_on_it():
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.05, 0]], dtype=float)
    fit = fit_spheres(v, np.array([[0, 1, 2]]), tolerance=0.01)
    tri = trimesh.Trimesh(v, [[0, 1, 2]], process=False)
    assert outside_by(fit, fresh_surface(tri, 3000)).max() <= EPS
    assert fit.overshoot <= 0.01 and (fit.radii <= 0.01 + 1e-12).all()


# ---- geometry_mesh ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_geometry_mesh_gives_the_vertices_coal_collides_with(name):
    for go in collision_objects(name).values():
        v, f = geometry_mesh(go)
        assert v.dtype == np.float64 and v.shape[1] == 3 and f.shape[1] == 3 and f.max() < len(v)
        if isinstance(go.geometry, coal.BVHModelBase):
            bvh = np.asarray(go.geometry.vertices())
            assert cKDTree(bvh).query(v)[0].max() < 1e-9 and cKDTree(v).query(bvh)[0].max() < 1e-9
        elif isinstance(go.geometry, coal.Box):
            np.testing.assert_allclose(np.ptp(v, axis=0), 2 * go.geometry.halfSide, atol=1e-12)


def test_geometry_mesh_applies_mesh_scale():
    go = collision_objects("panda")["panda_link7_0"]
    scaled = pin.GeometryObject(go)
    scaled.meshScale = np.array([2.0, 1.0, 0.5])
    np.testing.assert_allclose(geometry_mesh(scaled)[0], geometry_mesh(go)[0] * [2.0, 1.0, 0.5])


@pytest.mark.parametrize(
    "geom, surface_distance, slack",
    [
        (coal.Cylinder(0.05, 0.2), lambda p: cylinder_distance(p, 0.05, 0.1), 1.3e-3 * 0.05),
        (coal.Capsule(0.05, 0.2), lambda p: capsule_distance(p, 0.05, 0.1), 5e-3 * 0.05),
        (coal.Sphere(0.05), lambda p: capsule_distance(p, 0.05, 0.0), 5e-3 * 0.05),
    ],
)
def test_primitive_meshes_contain_the_primitive(geom, surface_distance, slack):
    v, f = geometry_mesh(geometry_object(geom))
    mesh = trimesh.Trimesh(v, f)
    rng = np.random.default_rng(3)
    inside = rng.uniform(-0.15, 0.15, size=(20000, 3))
    inside = inside[surface_distance(inside) == 0.0]  # points of the true primitive
    assert (trimesh.proximity.signed_distance(mesh, inside) >= -1e-12).all()  # circumscribed, not inscribed
    assert surface_distance(v).max() <= slack  # and close: faceting adds < 0.5 % of the radius


def test_an_unreadable_mesh_is_a_robot_error(tmp_path):
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid nothing\nthis is not an stl\n")
    with pytest.raises(RobotError, match="broken.stl") as info:
        geometry_mesh(geometry_object(coal.BVHModelOBBRSS(), str(bad)))
    assert info.value.argument == "geometry_object"


def test_an_unknown_geometry_type_is_an_input_error():
    with pytest.raises(InputError, match="Halfspace") as info:
        geometry_mesh(geometry_object(coal.Halfspace(np.array([0, 0, 1.0]), 0.0)))
    assert info.value.argument == "geometry_object"
    with pytest.raises(InputTypeError):
        geometry_mesh("link1.stl")


@pytest.mark.parametrize(
    "kwargs, argument",
    [
        (dict(vertices=np.zeros((2, 3)), faces=np.array([[0, 1, 1]])), "vertices"),
        (dict(faces=np.array([[0, 1, 9]])), "faces"),
        (dict(faces=np.array([[0.0, 1.0, 2.0]])), "faces"),
        (dict(tolerance=0.0), "tolerance"),
        (dict(max_spheres=0), "max_spheres"),
        (dict(seed=1.5), "seed"),
    ],
)
def test_malformed_arguments_are_refused_by_name(kwargs, argument):
    args = dict(vertices=np.eye(3), faces=np.array([[0, 1, 2]])) | kwargs
    with pytest.raises((InputError, InputTypeError)) as info:
        fit_spheres(**args)
    assert info.value.argument == argument


def test_the_inside_test_is_trimeshs_where_it_decides_and_the_same_in_every_call():
    """The fit's "inside" test (``spheres._contains``) answers as ``Trimesh.contains`` on points its rays
    decide, and its retry for the others is a fixed ray, not trimesh's draw from the OS: a UR5 link,
    whose fit differed from process to process before, fits to the same spheres twice."""
    from batchik.collision.spheres import _contains

    box = trimesh.creation.box(extents=(0.3, 0.2, 0.1))
    pts = np.random.default_rng(0).uniform(-0.2, 0.2, size=(2000, 3))
    want = (np.abs(pts) < np.array([0.15, 0.1, 0.05])).all(axis=1)
    assert np.array_equal(_contains(box, pts), want) and np.array_equal(box.contains(pts), want)
    geoms = collision_objects("ur5")
    g = geoms[sorted(geoms)[2]]
    a, b = fit_geometry(g), fit_geometry(g)
    assert np.array_equal(a.centers, b.centers) and np.array_equal(a.radii, b.radii)


# ----- the bundled robots' fits, shipped with the package -----------------------------------------


def _fresh_model(r):
    """``collision_model(r)`` built anew (not the process's cached model), as the cache directory and
    the shipped files now give it."""
    from batchik.collision import model
    from batchik.registry import bundled_srdf

    srdf = bundled_srdf(r.name, r.urdf_path)
    return model._build.__wrapped__(r.source or r, None if srdf is None else srdf.resolve(), 0.01)


def test_the_shipped_fit_is_the_fit(monkeypatch, tmp_path):
    """A bundled robot's shipped sphere fit (``collision.model.SHIPPED_FITS``) is what fitting its
    meshes afresh gives, sphere for sphere."""
    from batchik.collision import model

    r = robot("ur5")
    monkeypatch.setenv("BATCHIK_CACHE_DIR", str(tmp_path))
    shipped = _fresh_model(r)
    assert not list(tmp_path.rglob("*.json")), "ur5's fit is not shipped (collision.model.write_shipped_fits)"
    monkeypatch.setattr(model, "SHIPPED_FITS", tmp_path / "none")
    fitted = _fresh_model(r)
    assert list(tmp_path.rglob("*.json"))  # fitted this time, and cached
    for name in ("centers", "radii", "sphere_link", "sphere_segment"):
        a, b = np.asarray(getattr(shipped, name)), np.asarray(getattr(fitted, name))
        assert a.shape == b.shape and np.allclose(a, b, rtol=0, atol=1e-12), name
    assert shipped.overshoot == pytest.approx(fitted.overshoot, abs=1e-12)


@pytest.mark.parametrize("name", ["tiago_arm", "talos", "g1", "baxter_left_arm"])
def test_a_bundled_robot_finds_its_fit_shipped(monkeypatch, tmp_path, name):
    """No bundled robot fits spheres for its default collision model (a fit is seconds: TIAGo's arm
    12 s): its fit ships with the package, by the key of its URDF and meshes, whatever part of the
    robot is loaded (an arm, a floating base)."""
    import batchik
    from batchik.collision import model

    monkeypatch.setenv("BATCHIK_CACHE_DIR", str(tmp_path))

    def no_fit(*args, **kwargs):
        raise AssertionError(f"{name}: a fit ran; its shipped file is missing (collision.model.write_shipped_fits)")

    monkeypatch.setattr(model, "fit_spheres", no_fit)
    r = batchik.load_robot(name, floating_base=True) if name in ("talos", "g1") else robot(name)
    m = _fresh_model(r.solver_robot if r.floating else r)
    assert len(m.radii) > 0 and not list(tmp_path.rglob("*.json"))
