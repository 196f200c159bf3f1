"""solve_path with collisions on a robot of several frames (Baxter's two grippers) and a floating base
(Talos: hands and soles): every waypoint's ``collision_free`` is coal's verdict on the real meshes, and
every claimed success is checked by the independent judges (tests/collision_reference.py for the
meshes, tests/wholebody_reference.py for the frames), built from the URDF without batchik.

The paths are short joint lines whose waypoints the reference finds clear (so each has a clear
answer); one waypoint of one path is walled in by a sphere around its target (no clear answer: it must
come back failed, and colliding by the reference too)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik import paths

from . import wholebody_reference as wref
from .collision_reference import reference_model
from .conftest import robot

POS_TOL, ROT_TOL = 1e-5, 1e-4
SRDF = {"baxter": "baxter_description/srdf/baxter_manipulation.srdf", "talos": "talos_data/srdf/talos.srdf"}
# one sphere per path, in the way of some random configurations (the world frame for Talos)
SPHERES = {"baxter": ([0.019, -0.624, 0.275], [-0.194, -0.309, 0.639]),
           "talos": ([-0.180, 0.049, 0.289], [0.060, -0.007, 0.449])}


def _solver_x(q: np.ndarray, base: np.ndarray | None) -> np.ndarray:
    """The reference's variables: a floating base's position and rotation vector, then the joints."""
    if base is None:
        return q
    rot = np.stack([pin.log3(pin.Quaternion(b[6], b[3], b[4], b[5]).normalized().toRotationMatrix()) for b in base])
    return np.concatenate([base[:, :3], rot, q], axis=1)


def _clear_paths(r, refs, K: int, W: int, seed: int):
    """``K`` joint lines of ``W`` waypoints (and a floating base's fixed pose near (0, 0, 1) m), every
    waypoint clear for path ``k``'s reference ``refs[k]``: ``q (K, W, dof)``, ``base (K, 7)`` or None."""
    rng = np.random.default_rng(seed)
    qs, bases = [], []
    while len(qs) < K:
        q0, q1 = (r.sample(1, generator=int(rng.integers(1 << 30)))[0].numpy() for _ in range(2))
        line = q0 + 0.08 * np.linspace(0, 1, W)[:, None] * (q1 - q0)
        base = None
        if r.floating:
            base = np.r_[np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.1, 0.1, 3),
                         pin.Quaternion(pin.exp3(rng.uniform(-0.12, 0.12, 3))).coeffs()]
        if not refs[len(qs)].collides(_solver_x(line, None if base is None else np.repeat(base[None], W, 0))).any():
            qs.append(line)
            bases.append(base)
    return np.stack(qs), None if not r.floating else np.stack(bases)


# (Talos's self-collision pairs cost its collision task most of its time: the world alone there; its
# posture steps start the warm waypoints, their contacts checked on the base's coordinates too)
@pytest.mark.parametrize("name, dtype, kind, self_collision, posture", [
    ("baxter", torch.float64, "pose", True, False), ("talos", torch.float32, "free_axis", False, True)])
def test_paths_of_trees_and_floating_bases_are_judged_by_coal_at_every_waypoint(name, dtype, kind, self_collision,
                                                                                posture):
    r = robot(name, dtype)
    K, W = 2, 3
    srdf = batchik.example_robot_data_dir() / SRDF[name]
    worlds = [{"spheres": [{"center": SPHERES[name][k % 2], "radius": 0.1}]} for k in range(K)]
    refs = [reference_model(r, srdf, w, self_collision=self_collision) for w in worlds]  # the path's sphere
    q, base = _clear_paths(r, refs, K, W, seed=1)
    flat_base = None if base is None else np.repeat(base, W, 0)
    T = wref.frame_poses(str(r.urdf_path), r.floating, r.frames, r.joint_names, q.reshape(K * W, -1),
                         flat_base).reshape(K, W, r.n_frames, 4, 4)
    if kind == "free_axis":  # each target turned about its z axis, which is free
        turn = np.random.default_rng(2).uniform(-np.pi, np.pi, (K, W, r.n_frames))
        T[..., :3, :3] = T[..., :3, :3] @ np.stack([pin.exp3(np.array([0, 0, a])) for a in turn.ravel()]).reshape(
            K, W, r.n_frames, 3, 3)
    # Path 0 walled in: a sphere around its first frame's targets (2 cm beyond the farthest).
    centre = T[0, W // 2, 0, :3, 3]
    radius = float(np.linalg.norm(T[0, :, 0, :3, 3] - centre, axis=-1).max()) + 0.02
    worlds[0]["spheres"].append({"center": centre.tolist(), "radius": radius})
    refs[0] = reference_model(r, srdf, worlds[0], self_collision=self_collision)
    kw = {"free_axis": "z"} if kind == "free_axis" else {}
    # From the lines' starts, with small budgets: path 0 has no answer to find, the others need few steps.
    start = {"q_start": torch.as_tensor(q[:, 0], dtype=dtype)}
    if base is not None:
        start["base_start"] = torch.as_tensor(base)
    if posture:
        start["posture"] = r.neutral()
    res = paths.solve_path(r, torch.as_tensor(T), generator=0, self_collision=self_collision, world=worlds,
                           seeds_per_target=2, max_iters=15, retry_seeds=2, recovery_seeds=2, **start, **kw)

    assert res.collision is not None and res.collision["self_collision"] == self_collision
    x = _solver_x(res.q.double().numpy().reshape(K * W, -1),
                  None if res.base_pose is None else res.base_pose.numpy().reshape(K * W, 7)).reshape(K, W, -1)
    collides = np.stack([refs[k].collides(x[k]) for k in range(K)])  # (K, W)
    assert np.array_equal(res.collision_free.numpy(), ~collides)  # the verdict is the meshes', per waypoint
    ok = res.success.numpy()
    assert not (ok & collides).any()
    assert collides[0].all() and not ok[0].any()  # walled in: no clear answer, none claimed
    assert ok[1:].all(), res.success  # the other paths' waypoints have one, and it is found

    # The frames by the reference: within tolerance wherever success is claimed.
    pe, re = wref.reference_errors(str(r.urdf_path), r.floating, r.frames, r.joint_names,
                                   res.q.double().numpy().reshape(K * W, -1),
                                   None if res.base_pose is None else res.base_pose.numpy().reshape(K * W, 7),
                                   T.reshape(K * W, r.n_frames, 4, 4))
    claimed = res.success.numpy().reshape(-1)
    assert pe[claimed].max() <= POS_TOL
    q_flat = res.q.double().numpy().reshape(K * W, -1)
    if kind == "pose":
        assert re[claimed].max() <= ROT_TOL
    else:  # the angle between each frame's z axis and its target's
        F = wref.frame_poses(str(r.urdf_path), r.floating, r.frames, r.joint_names, q_flat,
                             None if res.base_pose is None else res.base_pose.numpy().reshape(K * W, 7))
        cos = np.einsum("nfi,nfi->nf", F[..., :3, 2], T.reshape(K * W, r.n_frames, 4, 4)[..., :3, 2])
        assert np.arccos(np.clip(cos[claimed], -1, 1)).max() <= ROT_TOL
    assert wref.within_limits(str(r.urdf_path), r.floating, r.joint_names, q_flat).all()
