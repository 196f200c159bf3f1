"""Collision-aware IK: the sphere model against the real meshes, the collision task against a dense
reference and finite differences, the oracle against an independent Pinocchio + coal judge, and the
acceptance of issue 12 (every claimed success collision-free on the real meshes)."""

from __future__ import annotations

import json
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik import InputError, World
from batchik.collision import collision_model, world_distances
from batchik.collision.spheres import geometry_mesh
from batchik.kinematics import segment_frames
from batchik.tasks.collision import collision_task, sphere_centers

from .collision_reference import reference_model, srdf_path
from .conftest import robot

SCENES = Path(__file__).parent.parent / "benchmarks" / "scenes"


def scene(name: str) -> dict:
    return json.loads((SCENES / f"{name}.json").read_text())


@lru_cache(maxsize=None)
def reference(name: str, scene_name: str | None, margin: float = 0.0):
    return reference_model(robot(name), srdf_path(name), world=None if scene_name is None else scene(scene_name),
                           margin=margin)


def free_targets(name: str, scene_name: str | None, n: int, seed: int = 7):
    """``n`` targets: FK of random configurations that the independent judge finds collision-free."""
    r = robot(name)
    q = r.sample(8 * n, generator=seed)
    ok = ~reference(name, scene_name).collides(q.numpy())
    q = q[torch.as_tensor(ok)][:n]
    assert len(q) == n
    return q, r.fk(q)


# ----- the sphere model ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_spheres_cover_the_real_collision_meshes_in_every_configuration(name):
    r = robot(name)
    model = collision_model(r)
    task = collision_task(r, 1, self_collision=True)
    o = r.oracle
    gm = o.geometry_model("collision")
    gd = gm.createData()
    rng = np.random.default_rng(0)
    q = r.sample(5, generator=11)
    g = task.geometry
    for b in range(len(q)):
        pin.forwardKinematics(o.model, o.data, o.to_pinocchio(q[b].numpy()))
        pin.updateGeometryPlacements(o.model, o.data, gm, gd)
        x = sphere_centers(segment_frames(r, q[b : b + 1]), g.segment, g.centers)[0].numpy()  # (K, 3)
        for gi, link in enumerate(model.geometry_links):
            if link in model.skipped:
                continue
            v, f = geometry_mesh(gm.geometryObjects[gi])
            w = rng.dirichlet(np.ones(3), size=300)
            pts = (w[:, :, None] * v[f[rng.integers(0, len(f), 300)]]).sum(1)  # points on the surface
            M = o.oMbase.actInv(gd.oMg[gi])
            pts = pts @ M.rotation.T + M.translation
            inside = (np.linalg.norm(pts[:, None] - x[None], axis=-1) <= g.radii.numpy()[None] + 1e-9).any(1)
            assert inside.all(), f"{link}: {np.sum(~inside)} surface points outside every sphere"


def test_pairs_excluded_with_their_reasons():
    model = collision_model(robot("panda"))
    assert model.srdf is not None and model.srdf.name == "panda.srdf"
    assert model.excluded[("panda_link0", "panda_link1")] == "srdf"
    assert ("panda_hand", "panda_link0") in model.link_pairs
    assert not set(model.link_pairs) & set(model.excluded)
    ur5 = collision_model(robot("ur5"))
    assert ur5.excluded[("ee_link", "wrist_3_link")] == "adjacent"  # joined by a joint, not in the SRDF


def test_a_urdf_without_srdf_gets_pairs_excluded_as_moveit_does():
    r = robot("ur5")
    auto = collision_model(r, srdf=False)
    reasons = set(auto.excluded.values())
    assert auto.srdf is None and "neutral" in reasons or "adjacent" in reasons
    # Every pair in contact at the reference configuration is excluded, and every checked pair is
    # clear there on the meshes (so a robot at rest is never judged colliding with itself).
    task = collision_task(r, 1, self_collision=True, srdf=False)
    free, _ = r.oracle.collisions(r.neutral()[None].numpy(), task)
    assert free.all()
    assert ("shoulder_link", "upper_arm_link") in auto.excluded  # adjacent: touching by design


def test_fits_are_cached_on_disk(tmp_path, monkeypatch):
    from batchik.collision import model as model_module

    monkeypatch.setenv("BATCHIK_CACHE_DIR", str(tmp_path))
    r = batchik.load_robot("panda")
    model_module._build.cache_clear()
    first = collision_model(r, tolerance=0.05)
    files = list((tmp_path / "spheres").glob("panda-*.json"))
    assert len(files) == 1
    model_module._build.cache_clear()

    def refuse(*args, **kwargs):
        raise AssertionError("fitted again despite the cache")

    monkeypatch.setattr(model_module, "fit_spheres", refuse)
    second = collision_model(r, tolerance=0.05)
    np.testing.assert_array_equal(first.radii, second.radii)
    model_module._build.cache_clear()


# ----- the collision task ----------------------------------------------------------------------------
def _dense_rows(task, r, q):
    """Every row's hinge by brute force: all sphere pairs of a link pair, all spheres of a link."""
    g = task.geometry
    x = sphere_centers(segment_frames(r, q), g.segment, g.centers)
    d = torch.cdist(x, x) - g.radii[None, :, None] - g.radii[None, None, :]
    rows = []
    for la, lb in zip(g.pair_a.tolist(), g.pair_b.tolist()):
        va, vb = g.link_spheres[la][g.link_valid[la]], g.link_spheres[lb][g.link_valid[lb]]
        rows.append((-d[:, va][:, :, vb]).clamp_min(0).flatten(1).amax(-1))
    dw, _ = world_distances(x, g.radii, task.obstacles, task.world_row)
    for li in range(len(g.link_segment)):
        v = g.link_spheres[li][g.link_valid[li]]
        for m in range(dw.shape[-1]):
            h = (task.margin - dw[:, v, m]).clamp_min(0).amax(-1)
            rows.append(h if bool(g.link_moves[li]) else torch.zeros_like(h))
    return torch.stack(rows, 1)


def test_collision_task_cost_is_the_dense_reference_and_its_jacobian_the_derivative():
    r = robot("panda")
    q = r.sample(300, generator=5)
    task = collision_task(r, 300, self_collision=True, world=World.from_dict(scene("panda_cell")), margin=0.01)
    ev = task.evaluate(r, segment_frames(r, q))
    ref = _dense_rows(task, r, q)
    torch.testing.assert_close(ev.cost, (ref**2).sum(-1), atol=1e-12, rtol=0)
    torch.testing.assert_close(ev.depth, ref.amax(-1), atol=1e-12, rtol=0)
    assert 0.1 < float((ev.depth > 0).double().mean()) < 0.9
    colliding = torch.nonzero(ev.depth > 0)[:10, 0]
    h = 1e-7
    for i in colliding.tolist():
        one = task.take([i])
        e0 = one.evaluate(r, segment_frames(r, q[i : i + 1]))
        fd = []
        for j in range(r.dof):
            dq = torch.zeros(1, r.dof, dtype=torch.float64)
            dq[0, j] = h
            ep = one.evaluate(r, segment_frames(r, q[i : i + 1] + dq)).residual
            em = one.evaluate(r, segment_frames(r, q[i : i + 1] - dq)).residual
            fd.append((ep - em) / (2 * h))
        torch.testing.assert_close(e0.jacobian, torch.stack(fd, -1), atol=1e-6, rtol=0)
        assert e0.jacobian.abs().max() > 0


@pytest.mark.parametrize("name,scene_name", [("panda", "panda_cell"), ("ur5", "ur5_cell")])
def test_clear_spheres_mean_clear_meshes(name, scene_name):
    """The spheres cover the geometry: a configuration the solver finds clear is clear on the meshes."""
    r = robot(name)
    q = r.sample(400, generator=9)
    task = collision_task(r, 400, self_collision=True, world=World.from_dict(scene(scene_name)))
    clear = (task.evaluate(r, segment_frames(r, q), jacobian=False).depth <= 0).numpy()
    collides = reference(name, scene_name).collides(q.numpy())
    assert clear.sum() > 50
    assert not (clear & collides).any()


# ----- the oracle ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("margin", [0.0, 0.02])
def test_oracle_collisions_agree_with_an_independent_judge(margin):
    r = robot("panda")
    q = r.sample(300, generator=13).numpy()
    task = collision_task(r, 300, self_collision=True, world=World.from_dict(scene("panda_cell")), margin=margin)
    free, dist = r.oracle.collisions(q, task, distances=True)
    ref = reference_model(r, srdf_path("panda"), world=scene("panda_cell"), margin=margin)
    np.testing.assert_array_equal(free, ~ref.collides(q))
    np.testing.assert_allclose(dist, ref.min_distance(q), atol=1e-9)
    assert 0.1 < free.mean() < 0.95


# ----- acceptance ----------------------------------------------------------------------------------------
def _check_acceptance(name, scene_name, q, success, collision_free, pos_err, rot_err):
    r = robot(name)
    collides = reference(name, scene_name).collides(q)
    assert not (success & collides).any(), "a claimed success collides on the real meshes"
    np.testing.assert_array_equal(collision_free, ~collides)
    assert success.mean() >= 0.99, f"{100 * success.mean():.1f}% solved"
    assert bool(r.within_limits(torch.as_tensor(q)[torch.as_tensor(success)]).all())
    assert (pos_err[success] <= 1e-5).all() and (rot_err[success] <= 1e-4).all()


def test_acceptance_panda_self_collision_from_the_command_line(tmp_path):
    """``batchik solve --self-collision --srdf ...`` on 300 Panda targets from collision-free configurations."""
    _, T = free_targets("panda", None, 300)
    np.save(tmp_path / "T.npy", T.numpy())
    out = subprocess.run(
        [sys.executable, "-m", "batchik.cli", "solve", "--robot", "panda", "--targets", str(tmp_path / "T.npy"),
         "--out", str(tmp_path / "S.npz"), "--self-collision", "--srdf", str(srdf_path("panda"))],
        capture_output=True, text=True, timeout=600,
    )
    assert out.returncode == 0, out.stderr
    S = np.load(tmp_path / "S.npz")
    _check_acceptance("panda", None, S["q"].astype(np.float64), S["success"], S["collision_free"], S["pos_err"],
                      S["rot_err"])


@pytest.mark.parametrize("name,scene_name", [("panda", "panda_cell"), ("ur5", "ur5_cell")], ids=["panda-cell", "ur5-cell"])
def test_acceptance_collision_free_targets_are_solved_without_a_false_claim(name, scene_name):
    """300 targets each: the Panda among boxes, spheres and a capsule; the UR5 with a floor, a wall and a sphere."""
    _, T = free_targets(name, scene_name, 300)
    res = batchik.solve(batchik.load_robot(name), T.float(), self_collision=True,
                        world=World.from_json(SCENES / f"{scene_name}.json"), srdf=srdf_path(name), generator=1)
    _check_acceptance(name, scene_name, res.q.double().numpy(), res.success.numpy(), res.collision_free.numpy(),
                      res.pos_err.numpy(), res.rot_err.numpy())


def test_without_collision_checking_answers_collide_and_with_it_none_does():
    _, T = free_targets("panda", "panda_cell", 200, seed=21)
    r32 = batchik.load_robot("panda")
    ref = reference("panda", "panda_cell")
    plain = batchik.solve(r32, T.float(), generator=2)
    assert plain.collision_free is None and plain.collision is None
    assert ref.collides(plain.q.double().numpy()).mean() > 0.01  # the 6.3%: found here too
    checked = batchik.solve(r32, T.float(), self_collision=True, world=SCENES / "panda_cell.json", generator=2)
    assert not ref.collides(checked.q.double().numpy())[checked.success.numpy()].any()
    assert checked.collision["self_collision"] and checked.collision["world"] is not None


def test_every_row_its_own_obstacles():
    """A per-row world: each target's obstacle sits somewhere else, near its own true configuration."""
    r = robot("panda")
    q_true, T = free_targets("panda", None, 60, seed=31)
    gen = np.random.default_rng(3)
    rows = []
    for b in range(60):
        # a sphere 8-12 cm from the true elbow (link 4's origin), so it is in the way of other solutions
        elbow = segment_frames(r, q_true[b : b + 1]).p[0, 4].numpy()
        d = gen.normal(size=3)
        d /= np.linalg.norm(d)
        rows.append({"spheres": [{"center": (elbow + d * 0.2).tolist(), "radius": 0.08}]})
    ok = np.array([not reference_model(r, srdf_path("panda"), world=w).collides(q_true[b : b + 1].numpy())[0]
                   for b, w in enumerate(rows)])
    keep = np.nonzero(ok)[0]
    world = World.from_dict([rows[b] for b in keep])
    assert world.per_row and world.rows == len(keep)
    res = batchik.solve(batchik.load_robot("panda"), T[keep].float(), self_collision=True, world=world, generator=4)
    for i, b in enumerate(keep):
        hit = reference_model(r, srdf_path("panda"), world=rows[b]).collides(res.q[i : i + 1].double().numpy())[0]
        assert not (hit and bool(res.success[i]))
        assert bool(res.collision_free[i]) == (not hit)
    assert res.success.double().mean() >= 0.95


def test_min_distance_when_asked():
    _, T = free_targets("panda", "panda_cell", 20, seed=41)
    res = batchik.solve(batchik.load_robot("panda"), T.float(), world=scene("panda_cell"), margin=0.01,
                        min_distance=True, generator=5)
    ref = reference_model(robot("panda"), None, world=scene("panda_cell"), self_collision=False)
    np.testing.assert_allclose(res.min_distance.numpy(), ref.min_distance(res.q.double().numpy()), atol=1e-9)
    assert (res.min_distance[res.success] >= 0.01).all()  # the margin is judged on the meshes


def test_the_autograd_solver_takes_the_collision_cost():
    _, T = free_targets("panda", "panda_cell", 40, seed=51)
    T = torch.cat([T, T[:1]])
    T[-1, :3, 3] = torch.tensor([3.0, 0.0, 0.5], dtype=T.dtype)  # out of reach: it goes to the second pass
    res = batchik.solve(batchik.load_robot("panda"), T.float(), method="autograd", self_collision=True,
                        world=scene("panda_cell"), generator=6)
    collides = reference("panda", "panda_cell").collides(res.q.double().numpy())
    assert not (collides & res.success.numpy()).any()
    assert not bool(res.success[-1]) and res.success[:-1].double().mean() >= 0.9


def test_the_collision_loss_gradient_is_the_derivative_of_the_cost():
    r = robot("panda")
    task = collision_task(r, 64, self_collision=True, world=World.from_dict(scene("panda_cell")))
    q = r.sample(64, generator=17)
    depth = task.evaluate(r, segment_frames(r, q), jacobian=False).depth
    q, task = q[depth > 0][:8], task.take(torch.nonzero(depth > 0)[:8, 0])
    assert len(q) == 8
    q = q.requires_grad_(True)
    task.loss(r, segment_frames(r, q)).sum().backward()
    h = 1e-7
    eye = torch.eye(r.dof, dtype=torch.float64)
    fd = torch.stack([
        (task.loss(r, segment_frames(r, q.detach() + h * eye[j])) - task.loss(r, segment_frames(r, q.detach() - h * eye[j])))
        / (2 * h) for j in range(r.dof)], dim=-1)
    torch.testing.assert_close(q.grad, fd, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize(
    "kwargs,argument",
    [
        ({"srdf": "x.srdf"}, "srdf"),
        ({"self_collision": True, "srdf": "/no/such.srdf"}, "srdf"),
        ({"self_collision": True, "margin": -0.1}, "margin"),
        ({"self_collision": "yes"}, "self_collision"),
        ({"world": {"spheres": [{"center": [0, 0, 1], "radius": -1}]}}, "world"),
        ({"world": [{"spheres": []}, {"spheres": []}, {"spheres": []}]}, "world"),  # 3 rows for 2 targets
        ({"self_collision": True, "margin": 0.01}, "margin"),  # a clearance from obstacles: needs a world
        ({"min_distance": True}, "min_distance"),  # nothing to measure
    ],
)
def test_bad_collision_arguments_name_themselves(kwargs, argument):
    r = batchik.load_robot("panda")
    T = r.fk(r.sample(2, generator=0))
    with pytest.raises((InputError, batchik.InputTypeError)) as err:
        batchik.solve(r, T, **kwargs)
    assert err.value.argument == argument
