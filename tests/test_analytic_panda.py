"""The batched closed-form IK of the Panda geometry (``batchik.solver.analytic``, joint 7's angle as
the free parameter) against Pinocchio.

Ground truth: the targets are Pinocchio's float64 FK of random configurations; every branch
``panda_ik`` calls valid must reproduce its target under Pinocchio's FK, and at the sampled
configuration's own ``q7`` one branch must be that configuration.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import batchik
from batchik.solver.analytic import (
    PandaGeometry,
    URGeometry,
    closed_form_geometry,
    panda_fk,
    panda_geometry,
    panda_ik,
    panda_seeds,
)

from .conftest import robot

TOL = 1e-9  # [m, rotation entries]: a valid branch is an exact solution


def _geometry(r: batchik.Robot | None = None) -> PandaGeometry:
    g = panda_geometry(r or robot("panda"))
    assert g is not None
    return g


def _fk_errors(r: batchik.Robot, q: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``(B, ...)`` the largest entry of ``|FK(q) - T|`` (Pinocchio) per configuration of ``q (B, ..., 7)``."""
    Tq = r.oracle.fk(q.reshape(-1, 7)).reshape(*q.shape[:-1], 4, 4)
    return np.abs(Tq - T.reshape(len(T), *([1] * (q.ndim - 2)), 4, 4)).max(axis=(-1, -2))


def _angle_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.mod(a - b + math.pi, 2 * math.pi) - math.pi
    return np.abs(d).max(-1)


def _aligned_as_sum(q: np.ndarray) -> np.ndarray:
    """``q (..., 7)`` with ``(q1, q3)`` as ``(0, q1 + q3)`` where ``|q2| < 1e-6``: there axes 1 and 3
    nearly line up, only the sum is well defined (the closed form answers ``q1 = 0`` at ``q2 = 0``)."""
    q = q.copy()
    aligned = np.abs(q[..., 1]) < 1e-6
    q[..., 2] = np.where(aligned, q[..., 0] + q[..., 2], q[..., 2])
    q[..., 0] = np.where(aligned, 0.0, q[..., 0])
    return q


def _check_round_trip(r: batchik.Robot, g: PandaGeometry, q: np.ndarray) -> None:
    """At each configuration's own q7 one valid branch is that configuration; every valid branch, at
    that q7 and at 4 others, reaches the target (Pinocchio's FK)."""
    T = r.oracle.fk(q)
    Q, valid = panda_ik(g, T, q[:, 6:7])
    assert (_fk_errors(r, Q[:, 0], T)[valid[:, 0]] <= TOL).all()
    own = (_angle_distance(_aligned_as_sum(Q[:, 0]), _aligned_as_sum(q)[:, None]) <= 1e-7) & valid[:, 0]
    assert own.any(1).all()
    q7 = np.broadcast_to(np.linspace(-2.5, 2.5, 4), (len(q), 4))
    Q, valid = panda_ik(g, T, q7)
    assert Q.shape == (len(q), 4, 8, 7)  # other q7 may leave the wrist out of reach: no branch
    assert (_fk_errors(r, Q, T)[valid] <= TOL).all()
    np.testing.assert_array_equal(Q[..., 6], np.broadcast_to(q7[..., None], Q.shape[:-1]))


def test_geometry_detected():
    g = _geometry()
    assert (g.d3, g.a4, g.a5, g.d5, g.a7) == pytest.approx((0.316, 0.0825, -0.0825, 0.384, 0.088), abs=1e-12)
    assert g.sign.tolist() == [1.0] * 7
    assert g.tool[2, 3] == pytest.approx(0.2104)  # flange 0.107 + hand TCP 0.1034
    q = robot("panda").sample(64, generator=21).numpy()
    assert np.abs(panda_fk(g, q) - robot("panda").oracle.fk(q)).max() <= 1e-12
    assert isinstance(robot("panda").closed_form, PandaGeometry)
    assert isinstance(closed_form_geometry(robot("ur5")), URGeometry)


def test_every_valid_branch_solves():
    r = robot("panda")
    _check_round_trip(r, _geometry(), r.sample(400, generator=22).numpy())


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7))
def test_round_trip_property(u):
    r = robot("panda")
    lo, hi = np.array(r.lower64), np.array(r.upper64)
    q = (lo + (np.array(u) + 1) / 2 * (hi - lo))[None]
    _check_round_trip(r, _geometry(), q)


@pytest.mark.parametrize("joint, value", [(1, 0.0), (4, 0.0), (5, math.pi / 2), (3, -math.pi / 2)],
                         ids=["shoulder_q2_0", "wrist_q5_0", "q6_half_pi", "elbow_q4_minus_half_pi"])
def test_special_configurations(joint, value):
    """At q2 = 0 axes 1 and 3 line up (only q1 + q3 is fixed: q1 = 0 and q3 takes the rest); the
    branches stay exact at and around these angles."""
    r = robot("panda")
    q = r.sample(60, generator=23).numpy()
    q[:, joint] = value
    q[30:, joint] += np.linspace(-1e-7, 1e-7, 30)
    T = r.oracle.fk(q)
    Q, valid = panda_ik(_geometry(), T, q[:, 6:7])
    assert valid[:, 0].any(1).all()
    assert (_fk_errors(r, Q[:, 0], T)[valid[:, 0]] <= TOL).all()


def test_unreachable_targets_are_invalid_and_finite():
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, 3] = [[2.0, 0.0, 0.5], [0.0, 3.0, 0.0], [0.0, 0.0, 2.0], [-1.5, -1.5, 0.0], [1.2, 0.0, 1.2]]
    Q, valid = panda_ik(_geometry(), T, np.zeros((5, 3)))
    assert not valid.any()
    assert np.isfinite(Q).all()


@pytest.mark.parametrize("name", ["ur5", "kinova", "z1", "so100", "xarm7"])
def test_other_robots_have_no_panda_geometry(name):
    assert panda_geometry(robot(name)) is None


def test_locked_or_multi_frame_panda_has_none():
    r = robot("panda")
    assert panda_geometry(r.lock({"panda_joint7": 0.3})) is None
    assert panda_geometry(batchik.load_robot("panda", ee=["panda_link8", "panda_hand"], dtype=torch.float64)) is None


def _modified_panda(tmp_path, joint: str, old: str, new: str) -> batchik.Robot:
    xml = robot("panda").urdf_xml
    block = re.search(rf'<joint name="{joint}".*?</joint>', xml, re.S).group(0)
    assert old in block
    path = tmp_path / "arm.urdf"
    path.write_text(xml.replace(block, block.replace(old, new)))
    return batchik.load_robot(path, ee="panda_hand_tcp", dtype=torch.float64)


@pytest.mark.parametrize(
    "joint, old, new, check",
    [
        # a longer forearm: d5 follows the geometry, not the name
        ("panda_joint5", 'xyz="-0.0825 0.384 0"', 'xyz="-0.0825 0.45 0"', lambda g: abs(g.d5 - 0.45) < 1e-12),
        # the elbow turning about -z: sign -1
        ("panda_joint4", '<axis xyz="0 0 1"/>', '<axis xyz="0 0 -1"/>',
         lambda g: g.sign.tolist() == [1, 1, 1, -1, 1, 1, 1]),
    ],
    ids=["d5", "flipped_axis"],
)
def test_modified_urdf_detected_from_geometry(tmp_path, joint, old, new, check):
    r = _modified_panda(tmp_path, joint, old, new)
    g = panda_geometry(r)
    assert g is not None and check(g)
    _check_round_trip(r, g, r.sample(100, generator=24).numpy())


def test_broken_panda_geometry_is_rejected(tmp_path):
    """The wrist offset moved off the joint-5 axis plane (y != 0 in the DH frame): no closed form."""
    r = _modified_panda(tmp_path, "panda_joint6", 'xyz="0 0 0"', 'xyz="0 0.01 0"')
    assert panda_geometry(r) is None


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_seeds_are_exact_inside_the_limits_for_nearly_every_target(dtype):
    r = robot("panda", dtype)
    q = robot("panda").sample(1000, generator=25).numpy()
    T = robot("panda").oracle.fk(q)
    seeds, valid = panda_seeds(r, _geometry(), torch.as_tensor(T))
    assert seeds.shape == (1000, 8, 7) and seeds.dtype == dtype and seeds.device == r.device
    assert valid.shape == (1000, 8) and valid.dtype == torch.bool
    assert valid.any(1).float().mean() >= 0.995
    s, v = seeds.double().numpy(), valid.numpy()
    lo, hi = np.array(r.lower64), np.array(r.upper64)
    assert ((s >= lo) & (s <= hi)).all(-1)[v].all()
    assert np.isfinite(s).all()
    tol = TOL if dtype == torch.float64 else 1e-5  # float32 rounding of the angles
    assert _fk_errors(robot("panda"), s, T)[v].max() <= tol
    # A hint's q7 is tried first: the true q7 finds the true configuration among the branches.
    seeds_h, valid_h = panda_seeds(robot("panda"), _geometry(), T, hint=torch.as_tensor(q[:, None]))
    own = (_angle_distance(seeds_h.numpy(), q[:, None]) <= 1e-7) & valid_h.numpy()
    assert own.any(1).all()


def test_seeds_take_the_first_angle_of_joint_7_that_has_a_branch_inside_the_limits():
    """panda_seeds against its definition, built here from panda_ik: the 128 angles of joint 7 in
    van der Corput order over its limits, each branch's angles moved by whole turns towards the
    middle of the limits; a target's seeds are the branches of the first angle with one inside."""
    r = robot("panda")
    g = _geometry()
    T = r.oracle.fk(r.sample(300, generator=26).numpy())
    seeds, valid = panda_seeds(r, g, T, dtype=torch.float64)
    lo, hi = np.array(r.lower64), np.array(r.upper64)
    fractions = (np.array([int(f"{k:07b}"[::-1], 2) for k in range(128)]) / 128 + 0.5) % 1.0 + 1 / 256
    grid = lo[6] + fractions * (hi[6] - lo[6])  # the middle first, then halving the gaps
    Q, V = panda_ik(g, T, np.broadcast_to(grid, (300, 128)))  # (300, 128, 8, 7)
    mid = 0.5 * (lo + hi)
    Q = Q - 2 * math.pi * np.round((Q - mid) / (2 * math.pi))
    V = V & ((Q >= lo) & (Q <= hi)).all(-1)
    hit = V.any(2)
    first = hit.argmax(1)
    found = hit.any(1)
    rows = np.arange(300)
    assert found.mean() >= 0.99
    np.testing.assert_array_equal(valid.numpy()[found], V[rows, first][found])
    np.testing.assert_allclose(seeds.numpy()[found][V[rows, first][found]], Q[rows, first][found][V[rows, first][found]],
                               rtol=0, atol=1e-12)
    assert not valid.numpy()[~found].any()



def test_panda_targets_start_exact():
    """Panda targets start on their exact branches: the per-target engine solves nearly all with no
    iteration, Pinocchio judging every answer."""
    r = robot("panda", torch.float32)
    T = robot("panda").oracle.fk(robot("panda").sample(300, generator=27).numpy())
    res = batchik.solve(r, torch.as_tensor(T), generator=0)
    assert bool(res.success.all())
    assert float((res.iterations == 0).float().mean()) >= 0.98


def test_batch_shapes():
    r = robot("panda")
    g = _geometry()
    for B in (0, 1):
        T = r.oracle.fk(r.sample(B, generator=28).numpy()).reshape(B, 4, 4)
        Q, valid = panda_ik(g, T, np.zeros((B, 2)))
        assert Q.shape == (B, 2, 8, 7) and valid.shape == (B, 2, 8)
        seeds, sv = panda_seeds(r, g, torch.as_tensor(T))
        assert seeds.shape == (B, 8, 7) and sv.shape == (B, 8)
    with pytest.raises(ValueError, match="T"):
        panda_ik(g, np.eye(4), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="q7"):
        panda_ik(g, np.eye(4)[None], np.zeros(3))
