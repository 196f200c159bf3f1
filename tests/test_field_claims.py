"""The flags of the side channels are the float64 verdict on exactly the arrays returned: every row
of ``distinct_solutions`` after a collision-checked solve, ``velocity.track``'s ``converged`` and
``velocity.step``'s ``q`` on a float32 robot, and the per-seed ``all_success``. Each is checked
here independently: Pinocchio built from the URDF text (joints matched by name, limits read by
Pinocchio) and coal through tests/collision_reference.py."""

from __future__ import annotations

import functools
import math

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik import InputError, InputTypeError, World

from .collision_reference import reference_model, srdf_path
from .conftest import robot

POS_TOL, ROT_TOL = 1e-5, 1e-4


class Kinematics:
    """Pinocchio's model of a robot's URDF: the end frame in the base frame and the URDF limits of
    the robot's variables, looked up by joint name (every other joint at Pinocchio's neutral)."""

    def __init__(self, r: batchik.Robot):
        self.model = pin.buildModelFromXML(r.urdf_xml)
        self.data = self.model.createData()
        self.joints = [self.model.joints[self.model.getJointId(n)] for n in r.joint_names]
        self.ee = self.model.getFrameId(r.ee, pin.BODY)
        self.base = self.model.getFrameId(r.base, pin.BODY)
        lo, hi = self.model.lowerPositionLimit, self.model.upperPositionLimit
        self.lower = np.array([lo[j.idx_q] if j.nq == 1 else -np.inf for j in self.joints])
        self.upper = np.array([hi[j.idx_q] if j.nq == 1 else np.inf for j in self.joints])

    def _pin_q(self, qb: np.ndarray) -> np.ndarray:
        qp = pin.neutral(self.model)
        for j, v in zip(self.joints, qb):
            if j.nq == 1:
                qp[j.idx_q] = v
            else:  # continuous: (cos, sin)
                qp[j.idx_q], qp[j.idx_q + 1] = math.cos(v), math.sin(v)
        return qp

    def errors(self, q: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``pos_err``, ``rot_err`` ``(n,)`` of ``q (n, dof)`` against poses ``T (n, 4, 4)``."""
        pe, re = np.empty(len(q)), np.empty(len(q))
        for b, (qb, Tb) in enumerate(zip(np.asarray(q, dtype=np.float64), np.asarray(T, dtype=np.float64))):
            pin.framesForwardKinematics(self.model, self.data, self._pin_q(qb))
            M = self.data.oMf[self.base].actInv(self.data.oMf[self.ee])
            pe[b] = np.linalg.norm(M.translation - Tb[:3, 3])
            re[b] = np.linalg.norm(pin.log3(Tb[:3, :3].T @ M.rotation))
        return pe, re

    def inside(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        return ((q >= self.lower) & (q <= self.upper)).all(-1)

    def verdict(self, q: np.ndarray, T: np.ndarray, pos_tol: float = POS_TOL, rot_tol: float = ROT_TOL) -> np.ndarray:
        pe, re = self.errors(q, T)
        return (pe <= pos_tol) & (re <= rot_tol) & self.inside(q)


# ----- distinct_solutions: the solve's collision task ---------------------------------------------
UR5_WORLD = {"spheres": [{"center": [0.25, 0.15, 0.25], "radius": 0.15}]}
WORLDS = {"ur5_sphere": UR5_WORLD}


@functools.lru_cache(maxsize=None)
def _reference(name: str, world: str | None):
    """The independent judge of the solves below: ``world`` None checks the SRDF's self pairs, else
    the named world only (as the solve checked)."""
    if world is None:
        return reference_model(robot(name, torch.float32), srdf_path(name))
    return reference_model(robot(name, torch.float32), srdf_path(name), world=WORLDS[world], self_collision=False)


def _clear_targets(r, ref, n: int, seed: int, near: float | None = None):
    """FK (float64) of ``n`` random configurations the independent judge finds clear; with ``near``
    [rad], only those a random move of that size makes collide (targets close to a contact, where
    another branch of a seed is likely to touch)."""
    rng = np.random.default_rng(seed)
    q = r.sample(40 * n, generator=seed).double().numpy()
    keep = ~ref.collides(q)
    if near is not None:
        keep &= ref.collides(q + rng.uniform(-near, near, q.shape))
    q = q[keep][:n]
    assert len(q) == n
    return robot(r.name).fk(torch.from_numpy(q))


def _check_rows(r, sols, T: np.ndarray, ref) -> None:
    """Every row's flags against Pinocchio and coal on exactly its ``q``."""
    kin = Kinematics(r)
    poses = T[sols.target_index]
    pe, re = kin.errors(sols.q, poses)
    clear = ~ref.collides(sols.q)
    np.testing.assert_array_equal(sols.success, (pe <= POS_TOL) & (re <= ROT_TOL) & kin.inside(sols.q) & clear)
    np.testing.assert_allclose(sols.pos_err, pe, rtol=0, atol=1e-9)
    assert sols.collision_free.shape == sols.success.shape == (len(sols.q),)
    np.testing.assert_array_equal(sols.collision_free, clear)


def test_distinct_solutions_of_a_world_solve_are_judged_with_its_world():
    r = robot("ur5", torch.float32)
    ref = _reference("ur5", "ur5_sphere")
    T = _clear_targets(r, ref, 12, seed=3)
    res = batchik.solve(r, T, world=World.from_dict(UR5_WORLD), seeds_per_target=8, stop_when_solved=False,
                        generator=0)
    sols = batchik.distinct_solutions(r, T, res)
    assert sols.success.sum() >= 24  # several clear branches per target (the UR5 has up to 8)
    _check_rows(r, sols, T.numpy(), ref)


def test_distinct_solutions_of_a_self_collision_solve_are_judged_with_its_pairs():
    r = robot("panda", torch.float32)
    ref = _reference("panda", None)
    T = _clear_targets(r, ref, 16, seed=3, near=0.3)
    res = batchik.solve(r, T, self_collision=True, seeds_per_target=8, stop_when_solved=False, generator=0)
    sols = batchik.distinct_solutions(r, T, res)
    assert sols.success.sum() >= 16
    _check_rows(r, sols, T.numpy(), ref)


def test_distinct_solutions_keep_the_solves_target_kind_with_its_world():
    r = robot("ur5", torch.float32)
    ref = _reference("ur5", "ur5_sphere")
    T = _clear_targets(r, ref, 6, seed=8).numpy()
    res = batchik.solve(r, T, world=UR5_WORLD, free_axis="z", seeds_per_target=6,
                        stop_when_solved=False, generator=0)
    sols = batchik.distinct_solutions(r, T, res)
    kin = Kinematics(r)
    ok = sols.success
    assert ok.sum() >= 6 and not ref.collides(sols.q[ok]).any()
    for q, Tb, rot_err in zip(sols.q[ok], T[sols.target_index[ok]], sols.rot_err[ok]):
        pin.framesForwardKinematics(kin.model, kin.data, kin._pin_q(q))
        M = kin.data.oMf[kin.base].actInv(kin.data.oMf[kin.ee])
        angle = math.acos(min(1.0, float(M.rotation[:, 2] @ Tb[:3, 2])))  # the free axis: only z must match
        assert np.linalg.norm(M.translation - Tb[:3, 3]) <= POS_TOL and angle <= ROT_TOL
        assert rot_err == pytest.approx(angle, abs=1e-7)


def test_distinct_solutions_without_collisions_has_no_collision_field_and_refuses_a_non_result():
    r = robot("ur5", torch.float32)
    T = r.fk(r.sample(3, generator=5)).double()
    res = batchik.solve(r, T.float(), seeds_per_target=4, stop_when_solved=False, generator=0)
    with pytest.raises(InputTypeError, match="result: expected the IKResult of batchik.solve.*got NoneType") as exc:
        batchik.distinct_solutions(r, T, None)
    assert exc.value.argument == "result"
    with pytest.raises(InputTypeError, match="robot: expected a batchik Robot") as exc:
        batchik.distinct_solutions(None, T, res)
    assert exc.value.argument == "robot"
    assert batchik.distinct_solutions(r, T, res).collision_free is None


# ----- velocity IK in float32 ---------------------------------------------------------------------
def _limit_targets(name: str, B: int):
    """``B`` targets (float64 poses) of configurations with one joint 0.02 past a URDF limit (so the
    tracking arm ends on that limit, its other joints making up), and starts ``q0 (B, dof)`` nearby."""
    r64 = robot(name)
    lo, hi = (torch.from_numpy(np.array(a)) for a in r64.limits64)
    g = torch.Generator().manual_seed(0)
    q_true = r64.sample(B, generator=1)
    joint = torch.randint(0, r64.dof, (B,), generator=g)
    upper = torch.rand(B, generator=g) < 0.5
    for b in range(B):
        j = int(joint[b])
        q_true[b, j] = hi[j] + 0.02 if upper[b] else lo[j] - 0.02
    q0 = 0.7 * q_true.clamp(lo, hi) + 0.3 * r64.sample(B, generator=2)
    return r64.fk(q_true), q0


@pytest.mark.parametrize("name", ["tiago", "panda"])
def test_track_in_float32_flags_converged_exactly_where_float64_agrees_inside_the_urdf_limits(name):
    r = robot(name, torch.float32)
    T, q0 = _limit_targets(name, 32)
    max_steps = 60
    res = batchik.velocity.track(r, q0.float(), T, dt=0.4, max_steps=max_steps, pos_tol=POS_TOL, rot_tol=ROT_TOL)
    kin = Kinematics(r)
    q = res.q.double().numpy()
    assert kin.inside(q).all()  # the exact limits, not the float32-rounded ones
    np.testing.assert_array_equal(res.converged.numpy(), kin.verdict(q, T.numpy()))
    stopped = res.steps.numpy() < max_steps
    assert res.converged.numpy()[stopped].all()  # a robot stops only on the float64 verdict
    assert res.converged.sum() >= 16  # (targets at the limits: the flags above hold for those that stop short too)


def test_track_of_a_floating_base_in_float32_is_judged_on_its_frame():
    r = batchik.load_robot("panda", floating_base=True, dtype=torch.float32)
    r64 = batchik.load_robot("panda", floating_base=True)
    q0 = r.sample(4, generator=0)
    base = torch.tensor([[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]).expand(4, 7)
    T = r64.fk((0.2 * r.sample(4, generator=1) + 0.8 * q0).double(), base.double())
    res = batchik.velocity.track(r, q0, T, base_pose=base, max_steps=100, dt=0.3)
    assert res.converged.all() and (res.steps < 100).all()
    M = r64.fk(res.q.double(), res.base_pose.double()).numpy()
    # (the base pose is returned in float64: the quaternion of the coordinates Pinocchio judged)
    assert np.linalg.norm(M[:, :3, 3] - T[:, :3, 3].numpy(), axis=1).max() <= POS_TOL * (1 + 1e-3)


def test_step_in_float32_stays_inside_the_exact_urdf_limits():
    r = robot("panda", torch.float32)
    kin = Kinematics(r)
    lo, hi = (torch.from_numpy(a) for a in (kin.lower, kin.upper))
    # Each robot a little inside one side of its limits, its target past them: one long step
    # clamps every joint onto a limit.
    q = torch.stack([lo + 0.01, hi - 0.01]).float()
    T = robot("panda").fk(torch.stack([hi - 0.01, lo + 0.01]))
    q_next = batchik.velocity.step(r, q, T, dt=50.0, velocity_limits=False).double().numpy()
    assert kin.inside(q_next).all()
    on_limit = (np.abs(q_next - kin.lower) < 1e-6) | (np.abs(q_next - kin.upper) < 1e-6)
    assert on_limit.sum(1).min() >= 3  # the clamp is what put them there


def test_a_nan_in_q_is_an_input_error_naming_q():
    r = robot("panda", torch.float32)
    q = r.neutral().expand(2, r.dof).clone()
    q[1, 3] = float("nan")
    T = r.fk(r.neutral())
    for call, name in ((lambda: batchik.velocity.step(r, q, T), "q"), (lambda: batchik.velocity.velocity(r, q, T), "q"),
                       (lambda: batchik.velocity.track(r, q, T), "q0")):
        with pytest.raises(InputError, match=rf"{name}: expected finite joint values .* got nan at index \[1, 3\] "
                                             r"\(panda_joint4\)") as exc:
            call()
        assert exc.value.argument == name


# ----- per-seed all_success -------------------------------------------------------------------------
@pytest.mark.parametrize("engine", ["pinocchio", "batched"])
def test_all_success_is_the_verdict_on_the_returned_all_q(engine):
    r = robot("panda", torch.float32)
    kin = Kinematics(r)
    rounded_out = (r.lower.double().numpy() < kin.lower, r.upper.double().numpy() > kin.upper)
    assert rounded_out[0].any() and rounded_out[1].any()
    # Seeds on the float32-rounded limits (1 ulp outside the URDF's where they round outward), at
    # their own FK: converged from the start, so all_q holds them as given unless judged and returned.
    q0 = r.sample(6, generator=4)
    for b in range(6):
        side, lim = (0, r.lower) if b % 2 == 0 else (1, r.upper)
        q0[b, rounded_out[side]] = lim[rounded_out[side]]
    T = robot("panda").fk(q0.double())
    res = batchik.solve(r, T, initial_q=q0, seeds_per_target=3, judge_all_seeds=True, engine=engine,
                        stop_when_solved=False, generator=0)
    all_q = res.all_q.double().reshape(-1, r.dof).numpy()
    ok = kin.verdict(all_q, np.repeat(T.numpy(), 3, axis=0))
    np.testing.assert_array_equal(res.all_success.reshape(-1).numpy(), ok)
    assert kin.inside(all_q).all() and res.all_success[:, 0].all()
