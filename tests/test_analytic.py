"""The batched closed-form IK of the UR geometry (``batchik.solver.analytic``) against Pinocchio.

Ground truth: the targets are Pinocchio's float64 FK of random configurations, and every branch
``ur_ik`` calls valid must reproduce its target under Pinocchio's FK; the branch counts are those of
the scalar reference ``tests/ur5_analytic.py``.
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
from batchik.solver.analytic import BRANCHES, URGeometry, ur_fk, ur_geometry, ur_ik, ur_seeds

from . import ur5_analytic
from .conftest import robot

UR = ["ur3", "ur5", "ur10"]
TOL = 1e-9  # [m, rotation entries]: a valid branch is an exact solution
N = 500

# Hawkins' parameters of each URDF (ur_description's values, d4 = shoulder + elbow + wrist offsets).
EXPECTED = {
    "ur3": (0.1519, -0.24365, -0.21325, 0.11235, 0.08535, 0.0819),
    "ur5": (ur5_analytic.D1, ur5_analytic.A2, ur5_analytic.A3, ur5_analytic.D4, ur5_analytic.D5, ur5_analytic.D6),
    "ur10": (0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922),
}


def _geometry(name: str) -> URGeometry:
    g = ur_geometry(robot(name))
    assert g is not None, name
    return g


def _params(g: URGeometry) -> tuple[float, ...]:
    return (g.d1, g.a2, g.a3, g.d4, g.d5, g.d6)


def _fk_errors(r: batchik.Robot, q: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``(B, 8)`` the largest entry of ``|FK(q_branch) - T|`` (Pinocchio), metres and rotation entries."""
    B = len(T)
    Tq = r.oracle.fk(q.reshape(-1, 6)).reshape(B, 8, 4, 4)
    return np.abs(Tq - T[:, None]).max(axis=(2, 3))


def _angle_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The largest per-joint distance modulo 2 pi, over the last axis."""
    d = np.mod(a - b + math.pi, 2 * math.pi) - math.pi
    return np.abs(d).max(-1)


def _check_round_trip(r: batchik.Robot, g: URGeometry, q: np.ndarray) -> None:
    T = r.oracle.fk(q)
    Q, valid = ur_ik(g, T)
    assert Q.shape == (len(q), 8, 6) and valid.shape == (len(q), 8) and valid.dtype == bool
    assert np.isfinite(Q).all()
    assert (Q > -math.pi).all() and (Q <= math.pi).all()
    err = _fk_errors(r, Q, T)
    assert err[valid].max(initial=0.0) <= TOL
    regular = (np.abs(np.sin(q[:, 4])) >= 1e-3) & (np.abs(np.sin(q[:, 2])) >= 1e-3)
    dist = np.where(valid, _angle_distance(Q, q[:, None]), np.inf).min(1)
    assert (dist[regular] <= 1e-7).all(), dist[regular].max()


@pytest.mark.parametrize("name", UR)
def test_geometry_detected(name):
    g = _geometry(name)
    np.testing.assert_allclose(_params(g), EXPECTED[name], atol=1e-9)
    # The URDFs differ from DH by Rz(pi) at the base (base_link -> base) and by nothing at tool0.
    np.testing.assert_allclose(g.base, np.diag([-1.0, -1.0, 1.0, 1.0]), atol=1e-9)
    np.testing.assert_allclose(g.tool, np.eye(4), atol=1e-10)
    np.testing.assert_allclose(g.offset, 0.0, atol=1e-10)
    np.testing.assert_array_equal(g.sign, 1.0)
    with pytest.raises(ValueError):
        g.offset[0] = 1.0  # frozen, arrays included


@pytest.mark.parametrize("name", UR)
def test_every_valid_branch_solves(name):
    r = robot(name)
    g = _geometry(name)
    q = r.sample(N, generator=11).numpy()
    _check_round_trip(r, g, q)
    np.testing.assert_allclose(ur_fk(g, q), r.oracle.fk(q), atol=1e-12)


def test_branch_counts_match_reference():
    r = robot("ur5")
    T = r.oracle.fk(r.sample(N, generator=12).numpy())
    Q, valid = ur_ik(_geometry("ur5"), T)
    counts = np.array([len(ur5_analytic.ik(t)) for t in T])
    np.testing.assert_array_equal(valid.sum(1), counts)
    # Same branches in the same order (BRANCHES), where all 8 exist.
    full = np.nonzero(counts == 8)[0][:20]
    for b in full:
        ref = np.array(ur5_analytic.ik(T[b]))
        assert _angle_distance(Q[b], ref).max() <= 1e-9
    assert BRANCHES[0] == (1, 1, 1) and BRANCHES[7] == (-1, -1, -1)


@settings(max_examples=200, deadline=None)
@given(
    name=st.sampled_from(UR),
    q=st.lists(st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False), min_size=6, max_size=6),
)
def test_round_trip_property(name, q):
    r = robot(name)
    q = np.array([q])
    q[:, 2] = np.clip(q[:, 2], -math.pi, math.pi)
    _check_round_trip(r, _geometry(name), q)


@settings(max_examples=100, deadline=None)
@given(
    q=st.lists(st.floats(-math.pi, math.pi, allow_nan=False), min_size=6, max_size=6),
    q5=st.sampled_from([0.0, math.pi, -math.pi, 1e-12, 1e-9, 1e-7, 1e-4]),
    q3=st.sampled_from([None, 0.0, 1e-9, math.pi]),
)
def test_singular_configurations(q, q5, q3):
    """At and near the wrist (q5 = 0, pi) and elbow (q3 = 0, pi) singularities every output stays
    finite and every branch called valid is still exact; a singular wrist is never called valid."""
    r = robot("ur5")
    g = _geometry("ur5")
    q = np.array([q])
    q[0, 4] = q5
    if q3 is not None:
        q[0, 2] = q3
    T = r.oracle.fk(q)
    Q, valid = ur_ik(g, T)
    assert np.isfinite(Q).all()
    assert _fk_errors(r, Q, T)[valid].max(initial=0.0) <= TOL
    theta5 = Q[..., 4] * g.sign[4] + g.offset[4]
    assert not (valid & (np.abs(np.sin(theta5)) < 1e-9)).any()


def test_unreachable_targets_are_invalid_and_finite():
    g = _geometry("ur5")
    T = np.tile(np.eye(4), (3, 1, 1))
    T[0, :3, 3] = [5.0, 0.0, 0.0]  # beyond reach
    T[1, :3, 3] = [0.0, 0.0, 0.0]  # wrist centre on axis 1 (r < d4)
    T[2, :3, 3] = [1e-3, 0.0, 0.5]
    Q, valid = ur_ik(g, T)
    assert not valid.any()
    assert np.isfinite(Q).all()


@pytest.mark.parametrize("name", ["panda", "kinova", "z1", "so100", "xarm7"])
def test_other_robots_have_no_ur_geometry(name):
    assert ur_geometry(robot(name)) is None


def test_locked_or_multi_frame_robot_has_none():
    r = robot("ur5")
    assert ur_geometry(r.lock({"wrist_3_joint": 0.3})) is None
    assert ur_geometry(batchik.load_robot("ur5", ee=["tool0"], dtype=torch.float64)) is None


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_seeds_inside_limits(dtype):
    r = robot("ur5", dtype)
    g = _geometry("ur5")
    q = robot("ur5").sample(200, generator=13).numpy()
    T = robot("ur5").oracle.fk(q)
    seeds, valid = ur_seeds(r, g, torch.as_tensor(T))
    assert seeds.shape == (200, 8, 6) and seeds.dtype == dtype and seeds.device == r.device
    assert valid.shape == (200, 8) and valid.dtype == torch.bool
    _, ik_valid = ur_ik(g, T)
    assert (valid.numpy() <= ik_valid).all() and valid.any()
    s = seeds.double().numpy()
    lo, hi = np.array(r.lower64), np.array(r.upper64)
    assert ((s >= lo) & (s <= hi)).all(-1)[valid.numpy()].all()
    if dtype == torch.float64:  # the seeds are the branches, moved by whole turns
        Q, _ = ur_ik(g, T)
        assert _angle_distance(s, Q).max() <= 1e-12
        assert _fk_errors(robot("ur5"), s, T)[valid.numpy()].max() <= TOL


def test_seeds_outside_narrow_limits_are_invalid(tmp_path):
    """A joint limited to [0, 1] rad: branches whose angle has no representative there are invalid;
    those that have one are moved inside."""
    xml = robot("ur5").urdf_xml
    block = re.search(r'<joint name="wrist_3_joint".*?</joint>', xml, re.S).group(0)
    narrow = re.sub(r'lower="[^"]*" upper="[^"]*"', 'lower="0.0" upper="1.0"', block)
    path = tmp_path / "ur5_narrow.urdf"
    path.write_text(xml.replace(block, narrow))
    r = batchik.load_robot(path, ee="tool0", dtype=torch.float64)
    g = ur_geometry(r)
    assert g is not None
    T = r.oracle.fk(r.sample(300, generator=14).numpy())
    seeds, valid = ur_seeds(r, g, T)
    _, ik_valid = ur_ik(g, T)
    s6 = seeds[..., 5].numpy()
    inside = (s6 >= 0.0) & (s6 <= 1.0)
    np.testing.assert_array_equal(valid.numpy(), ik_valid & inside)
    assert valid.any(1).all()  # the branch of the sampled q is in every row
    assert not valid.all()


def _modified_ur5(tmp_path, joint: str, old: str, new: str, name: str) -> batchik.Robot:
    xml = robot("ur5").urdf_xml
    block = re.search(rf'<joint name="{joint}".*?</joint>', xml, re.S).group(0)
    assert old in block
    path = tmp_path / f"{name}.urdf"
    path.write_text(xml.replace(block, block.replace(old, new)))
    return batchik.load_robot(path, ee="tool0", dtype=torch.float64)


@pytest.mark.parametrize(
    "joint, old, new, check",
    [
        # a longer upper arm: a2 follows the geometry, not the name
        ("elbow_joint", 'xyz="0.0 -0.1197 0.425"', 'xyz="0.0 -0.1197 0.5"', lambda g: abs(g.a2 + 0.5) < 1e-9),
        # the elbow turning the other way: sign -1
        ("elbow_joint", '<axis xyz="0 1 0"/>', '<axis xyz="0 -1 0"/>', 
         lambda g: g.sign.tolist() == [1, 1, -1, 1, 1, 1]),
        # the forearm's zero turned by 0.3 rad: a zero offset
        ("elbow_joint", 'rpy="0.0 0.0 0.0"', 'rpy="0.0 0.3 0.0"', lambda g: abs(g.offset[2] - 0.3) < 1e-9),
        # a longer wrist 1 offset: d4
        ("wrist_2_joint", 'xyz="0.0 0.093 0.0"', 'xyz="0.0 0.15 0.0"',
         lambda g: abs(g.d4 - (0.10915 - 0.093 + 0.15)) < 1e-9),
    ],
    ids=["a2", "flipped_axis", "zero_offset", "d4"],
)
def test_modified_urdf_detected_from_geometry(tmp_path, joint, old, new, check):
    r = _modified_ur5(tmp_path, joint, old, new, "arm")
    assert r.name == "arm"
    g = ur_geometry(r)
    assert g is not None and check(g)
    _check_round_trip(r, g, r.sample(100, generator=15).numpy())


def test_broken_ur_geometry_is_rejected(tmp_path):
    """Axis 5 tilted by 0.01 rad: no longer at right angles to axis 4, so no closed form."""
    r = _modified_ur5(tmp_path, "wrist_2_joint", 'rpy="0.0 0.0 0.0"', 'rpy="0.01 0.0 0.0"', "tilted")
    assert ur_geometry(r) is None


def test_batch_shapes():
    r = robot("ur5")
    g = _geometry("ur5")
    for B in (0, 1):
        T = r.oracle.fk(r.sample(B, generator=16).numpy()).reshape(B, 4, 4)
        Q, valid = ur_ik(g, T)
        assert Q.shape == (B, 8, 6) and valid.shape == (B, 8)
        seeds, sv = ur_seeds(r, g, torch.as_tensor(T))
        assert seeds.shape == (B, 8, 6) and sv.shape == (B, 8)
    with pytest.raises(ValueError):
        ur_ik(g, np.eye(4))


def _into_limits(r: batchik.Robot, q: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference of a seed inside the limits: each angle a multiple of 2 pi away from ``q``,
    nearest the middle of the joint's limits, and valid where that lies inside them."""
    lo, hi = np.array(r.lower64), np.array(r.upper64)
    mid = 0.5 * (lo + hi)
    q = q - 2 * math.pi * np.round((q - mid) / (2 * math.pi))
    return q, valid & ((q >= lo) & (q <= hi)).all(-1)


def test_seeds_are_the_branches_moved_into_the_limits():
    """ur_seeds = ur_ik's branches, each angle turned by whole turns towards the middle of its limits
    (the elbow's are +-pi, the others +-2 pi), valid only there; every target the same alone as in a
    batch (the compiled loop carries nothing from one target to the next)."""
    r = robot("ur5")
    g = _geometry("ur5")
    T = r.oracle.fk(r.sample(200, generator=17).numpy())
    Q, valid = ur_ik(g, T)
    seeds, sv = ur_seeds(r, g, T, dtype=torch.float64)
    ref_q, ref_valid = _into_limits(r, Q, valid)
    np.testing.assert_allclose(seeds.numpy(), ref_q, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(sv.numpy(), ref_valid)
    for b in (0, 57, 199):
        Qb, vb = ur_ik(g, T[b : b + 1])
        np.testing.assert_array_equal(Qb[0], Q[b])
        np.testing.assert_array_equal(vb[0], valid[b])
