"""Collisions for trees and floating bases: Talos (floating, both soles and both grippers) with self
collision, a floor its soles may touch and a table; Baxter's two arms with self collision and spheres.
Every claimed success is checked on the real meshes by an independent judge
(tests/collision_reference.py, its floating base and allowed contacts built here from the URDF), and
the collision task's Jacobian on a floating base's coordinates against finite differences.

The sphere fits of Talos and Baxter (~8 s and ~7 s the first time, then read from the session's
cache; Baxter's is shared with tests/test_velocity_tasks.py) are made once: every test of a robot
shares its model (``collision_model``'s cache and the robot fixtures)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import batchik
from batchik import InputError, World
from batchik.kinematics import base_coordinates, end_frame, frame_states, segment_frames
from batchik.tasks.collision import collision_task

from .collision_reference import reference_model
from .conftest import robot

SOLES = ["left_sole_link", "right_sole_link"]
TABLE = {"pose": [0.75, 0.0, 0.6, 0.0, 0.0, 0.0, 1.0], "size": [0.5, 1.2, 0.05]}


def _floor(allowed=SOLES) -> dict:
    out = {"pose": [0.0, 0.0, -0.05, 0.0, 0.0, 0.0, 1.0], "size": [4.0, 4.0, 0.1]}
    if allowed:
        out["allowed_links"] = list(allowed)
    return out


def _srdf(path: str):
    return batchik.example_robot_data_dir() / path


@pytest.fixture(scope="module")
def talos():
    return robot("talos")


@pytest.fixture(scope="module")
def talos_ref(talos):
    return reference_model(talos, _srdf("talos_data/srdf/talos.srdf"), {"boxes": [_floor(), TABLE]})


def _stance(talos, n: int, seed: int) -> tuple[torch.Tensor, float]:
    """``n`` joint configurations standing with both soles flat at one height (feet apart: the
    URDF's neutral stance has the feet touching), torso and arms random; and the soles' height."""
    q = talos.sample(n, seed)
    idx = {name: i for i, name in enumerate(talos.joint_names)}
    q[:, [i for name, i in idx.items() if name.startswith("leg")]] = 0.0
    for side, sign in (("left", 1.0), ("right", -1.0)):  # hip and ankle roll, hip, knee and ankle pitch
        q[:, idx[f"leg_{side}_2_joint"]], q[:, idx[f"leg_{side}_6_joint"]] = sign * 0.12, -sign * 0.12
        q[:, idx[f"leg_{side}_3_joint"]], q[:, idx[f"leg_{side}_4_joint"]] = -0.3, 0.6
        q[:, idx[f"leg_{side}_5_joint"]] = -0.3
    return q, float(talos.fk(q[:1])[0, 2, 2, 3])


def _talos_targets(talos, n: int, seed: int) -> torch.Tensor:
    """Both soles on the floor (z = 0), the grippers where random arms put them."""
    q, sole_z = _stance(talos, n, seed)
    T = talos.fk(q)
    T[..., 2, 3] -= sole_z
    return T


def _solver_x(talos, q, base_z: float) -> torch.Tensor:
    """The solver robot's variables: the base at height ``base_z``, unrotated, then ``q``."""
    base = torch.zeros(q.shape[0], 6, dtype=q.dtype)
    base[:, 2] = base_z
    return torch.cat([base, q], dim=-1)


def _answers(res) -> np.ndarray:
    """The solver's variables of a floating result: base coordinates, then the joints."""
    return torch.cat([base_coordinates(res.base_pose.double()), res.q.double()], dim=-1).numpy()


def test_talos_floor_table_and_self_collision_successes_are_clear_on_the_meshes(talos, talos_ref):
    T = _talos_targets(talos, 8, seed=3)
    options = {f: {"rot_weight": 0.0} for f in talos.frames[:2]}  # grippers: position only
    res = batchik.solve(talos, T, generator=0, seeds_per_target=4, self_collision=True,
                        world={"boxes": [_floor(), TABLE]}, frame_options=options)
    assert res.collision_free is not None
    collides = talos_ref.collides(_answers(res))
    ok = res.success.numpy()
    assert ok.sum() >= 6, (ok, res.pos_err)
    assert not (ok & collides).any()  # no false claim
    assert np.array_equal(res.collision_free.numpy(), ~collides)  # the verdict is the meshes'
    assert res.collision["world"]["boxes"][0]["allowed_links"] == SOLES


def test_talos_answer_that_collides_is_never_success(talos, talos_ref):
    # The first pass's answers to these targets: the right gripper inside the table's slab.
    q, sole_z = _stance(talos, 2, seed=5)
    T = talos.fk(q)
    T[..., 2, 3] -= sole_z
    slab = {"pose": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], "size": [0.2, 0.2, 0.2]}
    slab["pose"][:3] = T[0, 1, :3, 3].tolist()  # around row 0's right gripper target: no clear answer
    world = {"boxes": [_floor(), slab]}
    res = batchik.solve(talos, T, generator=1, seeds_per_target=2, self_collision=True, world=world,
                        frame_options={f: {"rot_weight": 0.0} for f in talos.frames[:2]}, max_iters=30,
                        restarts=False)
    ref = reference_model(talos, _srdf("talos_data/srdf/talos.srdf"), world)
    collides = ref.collides(_answers(res))
    assert collides[0] and not res.success[0]
    assert not (res.success.numpy() & collides).any()


def test_a_sole_on_the_floor_is_clear_a_leg_or_a_hand_in_it_is_not(talos):
    q, sole_z = _stance(talos, 1, seed=0)
    solver = talos.solver_robot
    srdf = _srdf("talos_data/srdf/talos.srdf")

    def verdicts(x, world):
        # (the solver's spheres against the world only: they overshoot the meshes by centimetres, and
        # Talos's thighs' spheres overlap at any stance)
        task = collision_task(solver, 1, world=World.from_dict(world))
        depth = task.evaluate(solver, segment_frames(solver, x)).depth
        task = collision_task(solver, 1, self_collision=True, world=World.from_dict(world), srdf=srdf)
        free = solver.oracle.collisions(x.numpy(), task)[0]  # batchik's judge
        ref = reference_model(talos, srdf, world).collides(x.numpy())  # the independent one
        return float(depth[0]), bool(free[0]), bool(ref[0])

    standing = _solver_x(talos, q, -sole_z - 1e-3)  # the soles 1 mm into the floor
    depth, free, ref_collides = verdicts(standing, {"boxes": [_floor()]})
    assert depth == 0.0 and free and not ref_collides
    depth, free, ref_collides = verdicts(standing, {"boxes": [_floor(allowed=())]})  # the floor allowing none
    assert depth > 0 and not free and ref_collides
    sunk = _solver_x(talos, q, -sole_z + 0.15 - 0.3)  # shins through the floor: only the soles may touch it
    depth, free, ref_collides = verdicts(sunk, {"boxes": [_floor()]})
    assert depth > 0 and not free and ref_collides
    # The same obstacle, its soles still allowed, around the left gripper.
    hand = frame_states(solver, standing, jacobian=False)[1][0, 0]
    block = {"pose": [*hand.tolist(), 0.0, 0.0, 0.0, 1.0], "size": [0.1, 0.1, 0.1], "allowed_links": SOLES}
    depth, free, ref_collides = verdicts(standing, {"boxes": [_floor(), block]})
    assert depth > 0 and not free and ref_collides


def test_collision_jacobian_on_a_floating_base_matches_finite_differences(talos):
    solver = talos.solver_robot
    q, sole_z = _stance(talos, 6, seed=2)
    x = _solver_x(talos, q, -sole_z - 0.04)  # the feet a little into a floor that allows nothing
    g = torch.Generator().manual_seed(0)
    x[:, 3:6] = 0.2 * (torch.rand(6, 3, generator=g, dtype=x.dtype) - 0.5)  # a tilted base
    world = World.from_dict({"boxes": [_floor(allowed=()), TABLE]})
    task = collision_task(solver, 6, self_collision=True, world=world)
    ev = task.evaluate(solver, segment_frames(solver, x))
    active = (ev.residual > 0).sum(1)
    keep = (active > 0) & (active < task.residual_rows)  # every contact of the cost in the residual's rows
    assert keep.sum() >= 3
    grad = 2 * (ev.residual[..., None] * ev.jacobian).sum(1)  # d cost / dx, (N, 6 + dof)
    eps = 1e-6
    fd = torch.zeros_like(grad)
    columns = [*range(6), *range(6, x.shape[1], 5)]  # the base's six, and every fifth joint
    for j in columns:
        dx = torch.zeros_like(x)
        dx[:, j] = eps
        up = task.evaluate(solver, segment_frames(solver, x + dx), jacobian=False).cost
        down = task.evaluate(solver, segment_frames(solver, x - dx), jacobian=False).cost
        fd[:, j] = (up - down) / (2 * eps)
    grad, fd = grad[keep][:, columns], fd[keep][:, columns]
    assert torch.allclose(grad, fd, atol=1e-6, rtol=1e-4), (grad - fd).abs().max()
    assert grad[:, :6].abs().amax() > 1e-3  # the base's columns take part
    # The frame task of the same pass equals the tree's own kinematics.
    R, p, J = end_frame(solver, segment_frames(solver, x))
    R2, p2, J2 = frame_states(solver, x)
    assert torch.allclose(R, R2) and torch.allclose(p, p2) and torch.allclose(J.dense(), J2)


def test_allowed_links_must_name_links_with_geometry(talos):
    world = {"boxes": [_floor(allowed=["left_sole_lnk"])]}
    with pytest.raises(InputError, match="allowed_links names 'left_sole_lnk' .*did you mean 'left_sole_link'"):
        batchik.solve(talos, _talos_targets(talos, 1, seed=0), world=world, max_iters=1)


def test_baxter_both_arms_self_collision_and_spheres_successes_are_clear():
    baxter = robot("baxter")
    q = baxter.sample(8, 4)
    T = baxter.fk(q)
    world = {"spheres": [{"center": [0.7, 0.3, 0.3], "radius": 0.12}, {"center": [0.7, -0.3, 0.0], "radius": 0.1}]}
    res = batchik.solve(baxter, T, generator=0, seeds_per_target=4, self_collision=True, world=world)
    ref = reference_model(baxter, _srdf("baxter_description/srdf/baxter_manipulation.srdf"), world)
    collides = ref.collides(res.q.double().numpy())
    ok = res.success.numpy()
    assert ok.sum() >= 4, (ok, res.pos_err, res.collision_free)
    assert not (ok & collides).any()
    assert np.array_equal(res.collision_free.numpy(), ~collides)


def test_allowed_links_survive_the_world_forms_and_the_task_list(talos, tmp_path):
    w = World.from_dict({"boxes": [_floor(), TABLE], "spheres": [{"center": [1, 0, 1], "radius": 0.1}]})
    assert w.allowed_links() == {"world_box_0": tuple(SOLES)}
    assert World.from_json(w.to_json(tmp_path / "w.json")) == w
    stacked = World.stack([w, World.from_dict({"boxes": [TABLE]})])
    assert stacked.take(0).allowed_links() == {"world_box_0": tuple(SOLES)} and not stacked.take(1).allowed_links()
    assert World.from_dict({"boxes": [TABLE]}) != World.from_dict({"boxes": [{**TABLE, "allowed_links": SOLES}]})
    with pytest.raises(batchik.InputTypeError, match=r"boxes\[0\]\.allowed_links: expected a list of link names"):
        World.from_dict({"boxes": [{**TABLE, "allowed_links": "left_sole_link"}]})
    from batchik.problem import Obstacles, Pose, SelfCollision, to_arguments

    T = _talos_targets(talos, 1, seed=0)
    tasks = [*(Pose(f, T[:, i]) for i, f in enumerate(talos.frames)), SelfCollision(),
             Obstacles({"boxes": [_floor(), TABLE]})]
    args = to_arguments(talos, tasks)
    assert args.keywords["self_collision"] and args.keywords["world"].allowed_links() == {"world_box_0": tuple(SOLES)}


def test_spheres_ride_on_their_links_as_pinocchio_places_them_with_a_floating_base(talos, talos_ref):
    import pinocchio as pin

    from batchik.collision import collision_model
    from batchik.tasks.collision import sphere_centers

    solver, model = talos.solver_robot, collision_model(talos)
    g = torch.Generator().manual_seed(1)
    x = torch.cat([torch.rand(3, 3, generator=g, dtype=torch.float64) - 0.5,
                   torch.rand(3, 3, generator=g, dtype=torch.float64) * 2 - 1, talos.sample(3, 2)], dim=-1)
    seg = torch.as_tensor(model.sphere_segment)
    order = torch.argsort(seg, stable=True)
    world = sphere_centers(segment_frames(solver, x), seg[order], torch.as_tensor(model.centers)[order])
    world = world[:, torch.argsort(order)].numpy()  # (3, K, 3) back in the model's order
    pm, pd = talos_ref.model, talos_ref.model.createData()  # the reference's own free-flyer model
    local = []
    for b in range(3):
        pin.forwardKinematics(pm, pd, talos_ref.to_pinocchio(x[b].numpy()))
        pin.updateFramePlacements(pm, pd)
        link_M = [pd.oMf[pm.getFrameId(name, pin.BODY)] for name in model.links]
        local.append(np.stack([link_M[li].actInv(c) for li, c in zip(model.sphere_link, world[b])]))
    assert np.abs(local[1] - local[0]).max() < 1e-9 and np.abs(local[2] - local[0]).max() < 1e-9
