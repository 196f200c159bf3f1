"""The compiled tree seeding (batchik.solver.compiled_seeding) against the torch rule it stands in for
on the CPU (seeding.tree_library_seeds, seeding.align_base) and against Pinocchio where it places a
floating base."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

from batchik.kinematics import frame_states
from batchik.lie import so3_exp
from batchik.solver import compiled_seeding, seeding
from batchik.tasks.frames import frames_task

from .conftest import robot


def _targets(solver, n: int, seed: int, frame_options=None, mask=None):
    """A frame task of ``n`` reachable targets of ``solver`` (a solver robot): its frames at random
    joints, a floating base anywhere in [-0.5, 0.5]^3 m turned any way."""
    g = torch.Generator().manual_seed(seed)
    x = seeding.random_seeds(solver, n, "uniform", g)
    if solver.base_coordinates:
        x[:, :3] = torch.rand(n, 3, generator=g, dtype=x.dtype) - 0.5
        x[:, 3:6] = (2 * torch.rand(n, 3, generator=g, dtype=x.dtype) - 1) * 2.5
    R, p, _ = frame_states(solver, x, jacobian=False)
    T = torch.zeros(n, R.shape[1], 4, 4, dtype=x.dtype)
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, p, 1.0
    return frames_task(T, solver.frames, mask=mask, frame_options=frame_options, pos_tol=1e-5, rot_tol=1e-4)


def _torch_rule(monkeypatch):
    """The torch rule on the CPU (as on a GPU): the compiled seeding off."""
    monkeypatch.setattr(seeding, "_host_targets", lambda robot, task: None)


def _count_compiled_passes(monkeypatch) -> list:
    """The kernels the seeding runs through ``in_slices`` (so that a test of the compiled rule
    against the torch one cannot compare the torch rule with itself)."""
    calls = []

    def counted(kernel, rows, *args):
        calls.append(kernel.__name__)
        compiled_seeding.in_slices(kernel, rows, *args)

    monkeypatch.setattr(seeding, "in_slices", counted)
    return calls


def _same_bases(a: torch.Tensor, b: torch.Tensor, tol: float) -> None:
    """Equal base coordinates ``(..., 6)``: positions, and rotations as matrices (a rotation vector
    of angle ~pi is defined up to its sign)."""
    assert (a[..., :3] - b[..., :3]).abs().max() <= tol
    assert (so3_exp(a[..., 3:6]) - so3_exp(b[..., 3:6])).abs().max() <= tol


# Talos and G1 float (Talos with two position-only frames and a mask), Allegro's fixed-base fingertips.
CASES = [
    ("talos", None, False),
    ("talos", {"left_sole_link": {"rot_weight": 0.0}, "gripper_right_base_link": {"rot_weight": 0.0}}, True),
    ("g1", None, False),
    ("allegro", "position", False),
]


@pytest.mark.parametrize("name,options,masked", CASES)
def test_compiled_tree_library_seeds_are_the_torch_rule(monkeypatch, name, options, masked):
    """On a float64 robot (no float32 near ties), the same library picks to the bit and the same
    bases to float64 rounding."""
    solver = robot(name).solver_robot
    n = 40
    mask = None
    if masked:
        mask = torch.rand(n, len(solver.frames), generator=torch.Generator().manual_seed(3)) > 0.3
        mask[:, 0] = True  # (a frame whose rotation is judged in every row: each fit unique)
        mask[0, 1:] = False
    kind = {}
    if options == "position":
        options, kind = None, {"rot_weight": 0.0}
    task = _targets(solver, n, 1, options, mask)
    if kind:
        task = frames_task(_poses(task), solver.frames, pos_tol=1e-5, rot_tol=1e-4, **kind)
    calls = _count_compiled_passes(monkeypatch)
    got = seeding.tree_library_seeds(solver, task, 3, 256, torch.Generator().manual_seed(5))
    assert calls == ["tree_library_kernel"]
    _torch_rule(monkeypatch)
    want = seeding.tree_library_seeds(solver, task, 3, 256, torch.Generator().manual_seed(5))
    nb = 6 if solver.base_coordinates else 0
    assert got.dtype == want.dtype and got.shape == want.shape == (n, 3, solver.dof)
    assert torch.equal(got[..., nb:], want[..., nb:])
    if nb:
        _same_bases(got, want, 1e-9)


def _poses(task) -> torch.Tensor:
    T = torch.zeros(task.rows, len(task.tasks), 4, 4, dtype=torch.float64)
    R, p = task.targets
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, p, 1.0
    return T


@pytest.mark.parametrize("name", ["talos", "g1"])
def test_compiled_align_base_is_the_torch_rule(name):
    """Random joints against random targets (not reachable together: the fit is a compromise), a
    position-only frame among them, rows with masked frames."""
    solver = robot(name).solver_robot
    n = 200
    mask = torch.rand(n, len(solver.frames), generator=torch.Generator().manual_seed(4)) > 0.25
    mask[:, 0] |= ~mask.any(1)
    task = _targets(solver, n, 2, {solver.frames[1]: {"rot_weight": 0.0}}, mask)
    x = seeding.random_seeds(solver, n, "uniform", torch.Generator().manual_seed(6))
    want = seeding.align_base(solver, x, task)
    got = x.clone()[:, None].contiguous()
    tree = compiled_seeding.host_tree(solver)
    compiled_seeding.place_bases_kernel(tree.arrays, tree.identity, *seeding._host_targets(solver, task),
                                        seeding.ALIGN_ROT_WEIGHT, got.numpy(), np.array([0]), 0, n)
    assert torch.equal(got[:, 0, 6:], x[:, 6:])
    some = mask.sum(1) > 1  # (one frame or none: the rotation is not determined, both answers are fits)
    _same_bases(got[some, 0], want[some], 1e-9)


def test_placed_bases_are_pinocchios_bases_of_reachable_targets():
    """At the joints that reach the targets, the fit is exact: the placed base is the base that made
    the targets (Pinocchio's FK of the frames, with the base at the origin, then moved)."""
    r = robot("talos")
    solver = r.solver_robot
    n = 50
    g = torch.Generator().manual_seed(7)
    q = r.sample(n, generator=g)
    R0, p0 = (np.asarray(a) for a in r.oracle.frames(q.numpy())[:2])  # (n, F, 3, 3), (n, F, 3), base at origin
    base = [pin.SE3(pin.exp3(np.random.default_rng(i).uniform(-3, 3, 3)), np.random.default_rng(i + 99).uniform(
        -0.5, 0.5, 3)) for i in range(n)]
    Rb = np.stack([b.rotation for b in base])
    pb = np.stack([b.translation for b in base])
    T = np.zeros((n, R0.shape[1], 4, 4))
    T[..., :3, :3] = np.einsum("nij,nfjk->nfik", Rb, R0)
    T[..., :3, 3] = np.einsum("nij,nfj->nfi", Rb, p0) + pb[:, None]
    T[..., 3, 3] = 1.0
    task = frames_task(torch.as_tensor(T), solver.frames, pos_tol=1e-5, rot_tol=1e-4)
    seeds = torch.cat([torch.zeros(n, 6, dtype=q.dtype), q], 1)[:, None].contiguous()
    tree = compiled_seeding.host_tree(solver)
    compiled_seeding.place_bases_kernel(tree.arrays, tree.identity, *seeding._host_targets(solver, task),
                                        seeding.ALIGN_ROT_WEIGHT, seeds.numpy(), np.array([0]), 0, n)
    x = seeds[:, 0].numpy()
    assert np.abs(x[:, :3] - pb).max() < 1e-9
    assert max(np.abs(pin.exp3(x[i, 3:6]) - Rb[i]).max() for i in range(n)) < 1e-9


def test_frames_at_the_origin_are_pinocchios():
    r = robot("g1")
    q = r.sample(30, generator=8)
    R, p = (np.asarray(a) for a in r.oracle.frames(q.numpy())[:2])
    tree = compiled_seeding.host_tree(r.solver_robot)
    x = np.concatenate([np.full((30, 6), 9.0), q.numpy()], 1)  # (a base's coordinates are not read)
    R_c, p_c = compiled_seeding.frames_kernel(tree.arrays, tree.identity, tree.nb, x)
    assert np.abs(R_c - R).max() < 1e-12 and np.abs(p_c - p).max() < 1e-12


def test_kabsch_is_the_svd_fit():
    """Horn's quaternion against the SVD's ``V diag(1, 1, det) U^T`` on random point sets, reflected
    ones among them (where the SVD's sign correction matters)."""
    rng = np.random.default_rng(0)
    H, N, V, qv, R, t = np.empty((3, 3)), np.empty((4, 4)), np.empty((4, 4)), np.empty(4), np.empty((3, 3)), np.empty(3)
    unique = 0
    for i in range(300):
        F = int(rng.integers(2, 6))
        FR = np.stack([pin.exp3(rng.uniform(-3, 3, 3)) for _ in range(F)])
        Rt = np.stack([pin.exp3(rng.uniform(-3, 3, 3)) for _ in range(F)])
        Fp, pt = rng.normal(size=(F, 3)), rng.normal(size=(F, 3))
        if i % 3 == 0:
            pt[:, 2] *= -1
        w = rng.uniform(0.2, 2.0, F)
        judge = rng.uniform(size=F) > 0.5
        w0 = compiled_seeding.kabsch_into(FR, Fp, Rt, pt, w, judge, 0.05, H, N, V, qv, R, t)
        cb, tb = (w[:, None] * Fp).sum(0) / w.sum(), (w[:, None] * pt).sum(0) / w.sum()
        Hs = np.einsum("f,fi,fj->ij", w, Fp - cb, pt - tb) + 0.05 * np.einsum("f,fik,fjk->ij", w * judge, FR, Rt)
        U, S, Vh = np.linalg.svd(Hs)
        d = np.sign(np.linalg.det(Vh.T @ U.T))
        want = Vh.T @ np.diag([1, 1, d]) @ U.T
        assert np.trace(R @ Hs) >= np.trace(want @ Hs) - 1e-12 * S[0]  # a maximiser, always
        assert np.abs(t - (tb - R @ cb)).max() < 1e-12
        assert np.abs(pin.exp3(np.array(w0)) - R).max() < 1e-12
        # The maximiser is unique (not so for two points and no rotation term: any turn about their line).
        if S[1] + d * S[2] > 1e-6 * S[0]:
            unique += 1
            assert np.abs(R - want).max() < 1e-9
    assert unique > 250


def test_make_seeds_of_a_floating_robot_are_the_torch_rule(monkeypatch):
    """The library's seeds and the placed uniform draws, through make_seeds, as the torch rule
    gives them; the slices on two threads give what one thread does."""
    solver = robot("talos").solver_robot
    monkeypatch.setattr(compiled_seeding, "SLICE_ROWS", 8)
    n = 70  # (slices of 8 rows or more on two threads)
    task = _targets(solver, n, 9)
    poses = _poses(task)[:, 0]

    def seeds():
        return seeding.make_seeds(solver, poses, 6, None, "library", torch.Generator().manual_seed(11),
                                  library_size=128, task=task)

    calls = _count_compiled_passes(monkeypatch)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        two = seeds()
        torch.set_num_threads(1)
        one = seeds()
    finally:
        torch.set_num_threads(before)
    assert torch.equal(one, two)
    assert calls == ["tree_library_kernel", "place_bases_kernel"] * 2
    _torch_rule(monkeypatch)
    want = seeds()
    assert torch.equal(one[..., 6:], want[..., 6:])
    _same_bases(one, want, 1e-9)
