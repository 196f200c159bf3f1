"""The Pinocchio model of a robot (``robot.pinocchio``) against a Pinocchio model the test builds
itself from the URDF text (``buildModelFromXML``; joints written by name, mimic followers and locked
joints from the URDF and the lock, not from batchik): FK and ``computeFrameJacobian`` columns for the
Panda, a floating Talos (its base coordinates' columns by finite differences), a PR2 finger (mimic
joints, continuous joints, a base above the world) and a TIAGo with its torso locked; and the
oracle's use of the model."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik import InputError

from .conftest import robot
from .test_layers import SRC, _imports


class Reference:
    """Pinocchio's own model of ``robot.urdf_xml`` (a free flyer at the root when it floats); the
    joint values a batchik ``q`` stands for derived from the URDF's ``<mimic>`` tags and the lock."""

    def __init__(self, r: batchik.Robot):
        self.robot = r
        self.model = (pin.buildModelFromXML(r.urdf_xml, pin.JointModelFreeFlyer()) if r.floating
                      else pin.buildModelFromXML(r.urdf_xml))
        self.data = self.model.createData()
        self.base = self.model.getFrameId(r.base, pin.BODY)
        self.frames = [self.model.getFrameId(f, pin.BODY) for f in r.frames]
        self.mimic = {}  # follower -> (leader, multiplier, offset), as written in the URDF
        for j in ET.fromstring(r.urdf_xml).iter("joint"):
            m = j.find("mimic")
            if m is not None:
                self.mimic[j.get("name")] = (m.get("joint"), float(m.get("multiplier", 1)), float(m.get("offset", 0)))
        # the joints that move an end frame and not the base: the only ones batchik writes
        below_base = set(self.model.supports[self.model.frames[self.base].parentJoint])
        supports = [self.model.supports[self.model.frames[f].parentJoint] for f in self.frames]
        self.path = {self.model.names[j] for s in supports for j in s if j not in below_base and j > 0}

    def value(self, name: str, variables: dict[str, float]) -> float:
        if name in variables:
            return variables[name]
        if name in self.robot.locked:
            return self.robot.locked[name]
        leader, mult, off = self.mimic[name]
        return mult * self.value(leader, variables) + off

    def q(self, x: np.ndarray, base: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Pinocchio's q of the joint variables ``x``; ``base``: the free flyer's position and
        rotation vector (default the identity)."""
        variables = dict(zip(self.robot.joint_names, x.tolist()))
        q = pin.neutral(self.model)
        if base is not None:
            q[:3] = base[0]
            q[3:7] = pin.Quaternion(pin.exp3(base[1])).coeffs()  # [qx, qy, qz, qw]
        for name in self.path | set(variables):
            j = self.model.joints[self.model.getJointId(name)]
            v = self.value(name, variables)
            if j.nq == 2:  # continuous: (cos, sin)
                q[j.idx_q : j.idx_q + 2] = math.cos(v), math.sin(v)
            else:
                q[j.idx_q] = v
        return q

    def poses(self, q: np.ndarray, world: bool = False) -> np.ndarray:
        """``(F, 4, 4)`` end frames in the base frame (``world``: in the world, for a base that moves)."""
        pin.framesForwardKinematics(self.model, self.data, q)
        bMo = pin.SE3.Identity() if world else self.data.oMf[self.base].inverse()
        return np.stack([(bMo * self.data.oMf[f]).homogeneous for f in self.frames])

    def jacobians(self, q: np.ndarray, variables: tuple[str, ...], world: bool = False) -> np.ndarray:
        """``(F, 6, len(variables))`` LOCAL_WORLD_ALIGNED in base axes (``world``: world axes), by the
        chain rule of the mimic relation: a leader's column is its own plus ``multiplier`` times each
        follower's."""
        pin.framesForwardKinematics(self.model, self.data, q)
        Rt = np.eye(3) if world else self.data.oMf[self.base].rotation.T
        out = []
        for f in self.frames:
            J = pin.computeFrameJacobian(self.model, self.data, q, f, pin.LOCAL_WORLD_ALIGNED)
            J = np.vstack([Rt @ J[:3], Rt @ J[3:]])
            cols = []
            for v in variables:
                col = J[:, self.model.joints[self.model.getJointId(v)].idx_v].copy()
                for follower in self.path & set(self.mimic):
                    leader, mult = follower, 1.0
                    while leader in self.mimic:  # a chain of mimics, to its root
                        leader, m, _ = self.mimic[leader]
                        mult *= m
                    if leader == v:
                        col += mult * J[:, self.model.joints[self.model.getJointId(follower)].idx_v]
                cols.append(col)
            out.append(np.stack(cols, axis=1))
        return np.stack(out)


def _tiago_locked() -> batchik.Robot:
    return batchik.load_robot("tiago", locked={"torso_lift_joint": 0.15}, dtype=torch.float64)


@pytest.mark.parametrize("make", [lambda: robot("panda"), lambda: robot("pr2_right_finger"), _tiago_locked,
                                  lambda: robot("talos")], ids=["panda", "pr2_finger_mimic", "tiago_locked", "talos"])
def test_fk_and_jacobian_match_pinocchio_built_from_the_urdf_text(make):
    r = make()
    ref, m = Reference(r), r.pinocchio
    q = r.sample(4, generator=5).numpy()
    T, J = m.fk(q), m.jacobian(q)
    F = r.n_frames
    T, J = T.reshape(len(q), F, 4, 4), J.reshape(len(q), F, 6, r.dof)  # one frame: no F dimension
    for k, x in enumerate(q):
        qp = ref.q(x)
        np.testing.assert_allclose(T[k], ref.poses(qp), atol=1e-12, rtol=0)
        np.testing.assert_allclose(J[k], ref.jacobians(qp, r.joint_names), atol=1e-12, rtol=0)
        np.testing.assert_allclose(m.to_pinocchio(x), qp, atol=1e-15, rtol=0)
        np.testing.assert_allclose(m.from_pinocchio(qp), x, atol=1e-12, rtol=0)
    assert np.abs(J).max() > 0.1  # (not a model of zeros)
    if r.locked:
        assert "torso_lift_joint" not in r.joint_names and "torso_lift_joint" in ref.path
    if r.mimic:  # the leader's column carries its followers'
        assert any(f in ref.path for f in r.mimic)


def test_placement_is_the_local_jacobian_of_one_frame():
    r = robot("pr2_right_finger")
    ref, m = Reference(r), r.pinocchio
    x = r.sample(1, generator=6).numpy()[0]
    M, J = m.placement(x, jacobian=True)
    qp = ref.q(x)
    np.testing.assert_allclose(M.homogeneous, ref.poses(qp)[0], atol=1e-12, rtol=0)
    # LOCAL (end-frame axes) from the base-axes LOCAL_WORLD_ALIGNED one: both rows rotated by R^T
    Jw = ref.jacobians(qp, r.joint_names)[0]
    R = M.rotation
    np.testing.assert_allclose(J, np.vstack([R.T @ Jw[:3], R.T @ Jw[3:]]), atol=1e-12, rtol=0)


def test_floating_base_coordinates_columns_by_finite_differences():
    """The solver view of Talos: variables ``[x, w, joints]``, poses in the world; the base's six
    columns against central differences of the reference model's FK (world axes)."""
    r = robot("talos")
    sr = r.solver_robot
    ref, m = Reference(r), sr.pinocchio
    rng = np.random.default_rng(7)
    x = np.concatenate([rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3), r.sample(1, generator=8).numpy()[0]])
    T, J = m.fk(x), m.jacobian(x)
    assert T.shape == (r.n_frames, 4, 4) and J.shape == (r.n_frames, 6, sr.dof)
    qp = ref.q(x[6:], (x[:3], x[3:6]))
    np.testing.assert_allclose(m.to_pinocchio(x), qp, atol=1e-15, rtol=0)
    np.testing.assert_allclose(T, ref.poses(qp, world=True), atol=1e-12, rtol=0)
    np.testing.assert_allclose(J[:, :, 6:], ref.jacobians(qp, r.joint_names, world=True), atol=1e-12, rtol=0)
    h = 1e-6
    for i in range(6):
        dx = np.zeros(6)
        dx[i] = h
        plus = ref.poses(ref.q(x[6:], (x[:3] + dx[:3], x[3:6] + dx[3:])), world=True)
        minus = ref.poses(ref.q(x[6:], (x[:3] - dx[:3], x[3:6] - dx[3:])), world=True)
        for f in range(r.n_frames):
            v = (plus[f, :3, 3] - minus[f, :3, 3]) / (2 * h)
            w = pin.log3(plus[f, :3, :3] @ minus[f, :3, :3].T) / (2 * h)  # world-axes angular rate
            np.testing.assert_allclose(J[f, :, i], np.concatenate([v, w]), atol=1e-7, rtol=0)


def test_the_oracle_judges_on_the_robots_model():
    r = robot("panda")
    assert r.oracle.pinocchio is r.pinocchio and r.oracle.model is r.pinocchio.model
    own = batchik.Oracle(r)  # a private model: its Data is its own
    assert own.pinocchio is not r.pinocchio and own.data is not r.pinocchio.data
    q = r.sample(3, generator=9).numpy()
    np.testing.assert_array_equal(own.fk(q), r.pinocchio.fk(q))
    np.testing.assert_array_equal(r.oracle.jacobian(q), r.pinocchio.jacobian(q))
    with pytest.raises(InputError, match="model") as err:
        batchik.Oracle(r, robot("ur5").pinocchio)
    assert err.value.argument == "model"


def test_the_model_and_the_robot_import_no_layer_above_them():
    """``batchik.pinocchio_model`` is below ``Robot`` (Robot.pinocchio builds it) and the oracle above
    it; ``batchik.robots`` is below ``batchik.loading``, which builds robots (module-level and
    function-level imports, as tests/test_layers.py reads them)."""
    graph, _ = _imports(SRC)
    assert not graph["batchik.pinocchio_model"] & {"batchik.robots", "batchik.loading", "batchik.oracle"}
    assert {"batchik.pinocchio_model", "batchik.oracle"} <= graph["batchik.robots"]
    assert "batchik.loading" not in graph["batchik.robots"] and "batchik.robots" in graph["batchik.loading"]
    assert "batchik.pinocchio_model" in graph["batchik.oracle"] and "batchik.loading" not in graph["batchik.oracle"]
