"""MJCF files and pytorch-kinematics chains loaded as robots, through the URDF text they convert to
(batchik.loading.mjcf_to_urdf, chain_to_urdf). References: Pinocchio's own MJCF reader and MuJoCo's
kinematics (mj_kinematics) for MJCF files, pytorch-kinematics' forward_kinematics for chains."""

from __future__ import annotations

import math
import sys
import warnings
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch

import batchik
from batchik.errors import BatchikWarning, InputTypeError, UnsupportedJointError, URDFError
from batchik.loading import _rpy, _rpy_matrix, chain_to_urdf, is_mjcf, mjcf_to_urdf

pk = pytest.importorskip("pytorch_kinematics")

TOL = 1e-10

# Degrees (MJCF's default unit); defaults with a class; every orientation form (an axisangle's
# axis is given unit: Pinocchio, unlike MuJoCo, does not normalise it); hinge axes off the body
# origin (joint pos); a slide; a hinge without limits; two joints in one body; sites; a body
# without joints.
ARM = """<mujoco model="arm">
  <default>
    <joint axis="0 1 0" range="-90 90"/>
    <default class="wrist"><joint axis="1 0 0" range="-45 120"/></default>
  </default>
  <worldbody>
    <geom type="plane" size="1 1 0.1"/>
    <body name="base" pos="0 0 0.1" euler="0 0 30">
      <joint name="j1" type="hinge" axis="0 0 1" range="-170 170"/>
      <geom type="cylinder" size="0.05 0.05"/>
      <body name="upper" pos="0 0 0.2" quat="0.9 0.1 0.3 -0.2">
        <joint name="j2" pos="0 0 0.05"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.3" size="0.03"/>
        <body name="fore" pos="0.01 0 0.3" xyaxes="0 1 0 -1 0 0.2">
          <joint name="j3" class="wrist" pos="0.02 -0.01 0.03"/>
          <geom type="sphere" size="0.02"/>
          <body name="slider" pos="0 0 0.1" axisangle="0.7071067811865476 0.7071067811865476 0 40">
            <joint name="s1" type="slide" axis="0 0 1" range="0 0.2"/>
            <geom type="sphere" size="0.02"/>
            <body name="hand" pos="0 0.05 0" zaxis="0.2 0.3 1">
              <joint name="w1" axis="0 0 1" limited="false" pos="0.01 0.02 0"/>
              <joint name="w2" axis="1 0 0" pos="0 0.01 0.03" range="-30 30"/>
              <geom type="box" size="0.02 0.02 0.02"/>
              <site name="tool" pos="0 0 0.05" euler="10 20 30"/>
              <body name="tip" pos="0 0 0.1" euler="90 0 45"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""

# Radians, another Euler sequence, no geometry at all (kinematics only: MuJoCo's mass check is
# lifted), an unnamed body, a root with a free joint (dropped: the base is that body).
FLOATING = """<mujoco model="floating">
  <compiler angle="radian" eulerseq="zyx"/>
  <worldbody>
    <body name="trunk" pos="0.3 -0.2 1.0" euler="0.3 0.2 0.1">
      <freejoint name="root"/>
      <body name="leg" pos="0.1 0 -0.1" euler="1.5707963267948966 0.4 -0.2">
        <joint name="hip" axis="1 0 0" range="-1 1"/>
        <body pos="0 0 -0.3">
          <joint name="knee" axis="0 1 0" range="-2 0.5" pos="0 0 0.02"/>
          <body name="foot" pos="0 0 -0.3" quat="0 1 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _urdf_model(xml: str):
    model = pin.buildModelFromXML(xml)
    return model, model.createData()


def _mujoco(path: Path):
    """MuJoCo's model of the MJCF file ``path`` (bodies without mass allowed, as batchik does)."""
    mujoco = pytest.importorskip("mujoco")
    spec = mujoco.MjSpec.from_string(path.read_text())
    spec.compiler.boundmass, spec.compiler.boundinertia = 1e-9, 1e-12
    m = spec.compile()
    return mujoco, m, mujoco.MjData(m)


def _urdf_q(model, m, qpos: np.ndarray) -> np.ndarray:
    """The URDF model's q for MuJoCo's ``qpos``: joints matched by name (continuous: cos, sin)."""
    q = pin.neutral(model)
    for j in range(m.njnt):
        name = m.joint(j).name
        if not model.existJointName(name):
            continue  # the dropped free joint
        jm = model.joints[model.getJointId(name)]
        v = qpos[m.jnt_qposadr[j]]
        q[jm.idx_q:jm.idx_q + jm.nq] = (math.cos(v), math.sin(v)) if jm.nq == 2 else v
    return q


def _random_qpos(m, rng) -> np.ndarray:
    qpos = m.qpos0.copy()
    for j in range(m.njnt):
        a = m.jnt_qposadr[j]
        if m.jnt_type[j] == 0:  # free: any pose
            qpos[a:a + 3] = rng.uniform(-1, 1, 3)
            quat = rng.normal(size=4)
            qpos[a + 3:a + 7] = quat / np.linalg.norm(quat)
        elif m.jnt_limited[j]:
            qpos[a] = rng.uniform(*m.jnt_range[j])
        else:
            qpos[a] = rng.uniform(-math.pi, math.pi)
    return qpos


def _mujoco_frames(mujoco, m, d, qpos) -> dict[str, np.ndarray]:
    """MuJoCo's world pose ``(4, 4)`` of every body (an unnamed one as ``body<i>``, as batchik
    names it) and named site at ``qpos``."""
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    out = {}
    for kind, n, pos, mat in ((mujoco.mjtObj.mjOBJ_BODY, m.nbody, d.xpos, d.xmat),
                              (mujoco.mjtObj.mjOBJ_SITE, m.nsite, d.site_xpos, d.site_xmat)):
        for i in range(n):
            name = mujoco.mj_id2name(m, kind, i) or (f"body{i}" if kind == mujoco.mjtObj.mjOBJ_BODY else None)
            if name:
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = mat[i].reshape(3, 3), pos[i]
                out.setdefault(name, T)  # a site named like a body is NAME_site in the URDF: skipped here
    return out


def test_arm_matches_pinocchio_and_mujoco(tmp_path):
    path = _write(tmp_path, "arm.xml", ARM)
    xml = mjcf_to_urdf(path)
    model, data = _urdf_model(xml)
    ref = pin.buildModelFromMJCF(str(path))  # Pinocchio's MJCF reader: q = MuJoCo's qpos here
    ref_data = ref.createData()
    mujoco, m, d = _mujoco(path)
    assert ref.nq == m.nq
    rng = np.random.default_rng(0)
    names = ["world", "base", "upper", "fore", "slider", "hand", "tip", "tool"]
    for _ in range(20):
        qpos = _random_qpos(m, rng)
        pin.framesForwardKinematics(model, data, _urdf_q(model, m, qpos))
        pin.framesForwardKinematics(ref, ref_data, qpos)
        mj = _mujoco_frames(mujoco, m, d, qpos)
        for name in names:
            mine = data.oMf[model.getFrameId(name, pin.BODY)].homogeneous
            assert np.abs(mine - mj[name]).max() < TOL, name
            if name != "world":
                theirs = ref_data.oMf[ref.getFrameId(name)].homogeneous
                assert np.abs(mine - theirs).max() < TOL, name


def test_arm_joints_and_limits(tmp_path):
    mujoco, m, _ = _mujoco(_write(tmp_path, "arm.xml", ARM))
    robot = batchik.load_robot(tmp_path / "arm.xml", ee="tool", dtype=torch.float64)
    assert robot.name == "arm" and robot.urdf_path == (tmp_path / "arm.xml").resolve()
    assert robot.base == "world"
    assert robot.joint_names == ("j1", "j2", "j3", "s1", "w1", "w2")
    assert robot.joint_types == ("revolute", "revolute", "revolute", "prismatic", "continuous", "revolute")
    deg = math.pi / 180
    expected = [(-170 * deg, 170 * deg), (-90 * deg, 90 * deg), (-45 * deg, 120 * deg), (0, 0.2),
                (-math.inf, math.inf), (-30 * deg, 30 * deg)]
    for (lo, hi), a, b in zip(expected, robot.lower64, robot.upper64):
        assert a == pytest.approx(lo, abs=1e-12) and b == pytest.approx(hi, abs=1e-12)
    for name, (lo, hi) in zip(robot.joint_names, expected):  # MuJoCo's own reading agrees
        j = m.joint(name).id
        if m.jnt_limited[j]:
            assert tuple(m.jnt_range[j]) == pytest.approx((lo, hi), abs=1e-12)


def test_load_robot_mjcf_fk_and_solve(tmp_path):
    path = _write(tmp_path, "arm.mjcf", ARM)
    assert is_mjcf(path)
    robot = batchik.load_robot(path, ee="tool", dtype=torch.float64)
    mujoco, m, d = _mujoco(path)
    q = robot.sample(16, generator=0)
    T = robot.fk(q)
    for b in range(q.shape[0]):
        qpos = m.qpos0.copy()
        for k, name in enumerate(robot.joint_names):
            qpos[m.jnt_qposadr[m.joint(name).id]] = float(q[b, k])
        assert np.abs(T[b].numpy() - _mujoco_frames(mujoco, m, d, qpos)["tool"]).max() < TOL
    res = batchik.solve(robot, T[:4], generator=0)
    assert bool(res.success.all())


def test_floating_root_is_the_base(tmp_path):
    path = _write(tmp_path, "floating.xml", FLOATING)
    xml = mjcf_to_urdf(path)
    assert "root" not in xml and "world" not in xml  # the free joint and the world are dropped
    model, data = _urdf_model(xml)
    ref = pin.buildModelFromMJCF(str(path))
    ref_data = ref.createData()
    mujoco, m, d = _mujoco(path)
    robot = batchik.load_robot(path, dtype=torch.float64)
    assert robot.base == "trunk" and robot.ee == "foot" and robot.joint_names == ("hip", "knee")
    rng = np.random.default_rng(1)
    for _ in range(10):
        qpos = _random_qpos(m, rng)
        pin.framesForwardKinematics(model, data, _urdf_q(model, m, qpos))
        q_ref = qpos.copy()  # Pinocchio's free flyer: [xyz, qx qy qz qw], MuJoCo's [xyz, qw qx qy qz]
        q_ref[3:7] = qpos[[4, 5, 6, 3]]
        pin.framesForwardKinematics(ref, ref_data, q_ref)
        mj = _mujoco_frames(mujoco, m, d, qpos)
        oMtrunk = ref_data.oMf[ref.getFrameId("trunk")]
        assert np.abs(data.oMf[model.getFrameId("trunk", pin.BODY)].homogeneous - np.eye(4)).max() < TOL
        for name in ("leg", "foot"):
            mine = data.oMf[model.getFrameId(name, pin.BODY)].homogeneous  # in the trunk's frame
            theirs = (oMtrunk.inverse() * ref_data.oMf[ref.getFrameId(name)]).homogeneous
            assert np.abs(mine - theirs).max() < TOL, name
            assert np.abs(mine - np.linalg.inv(mj["trunk"]) @ mj[name]).max() < TOL, name
        q = torch.tensor([[qpos[m.jnt_qposadr[m.joint(n).id]] for n in robot.joint_names]])
        assert np.abs(robot.fk(q)[0].numpy() - data.oMf[model.getFrameId("foot", pin.BODY)].homogeneous).max() < TOL


def test_a_model_mujoco_ships(tmp_path):
    """MuJoCo's own test model (mujoco/testdata/model.xml): six free bodies and a ball joint, so
    refused as it is; its first body, with the ball joint made a hinge, converts."""
    mujoco = pytest.importorskip("mujoco")
    shipped = Path(mujoco.__file__).parent / "testdata" / "model.xml"
    if not shipped.is_file():
        pytest.skip(f"this mujoco ({mujoco.__version__}) ships no testdata/model.xml")
    with pytest.raises(UnsupportedJointError, match=r"body 'head' .* is a free joint.*there are 6"):
        mjcf_to_urdf(shipped)
    spec = mujoco.MjSpec.from_file(str(shipped))
    for group in (spec.equalities, spec.tendons, spec.actuators, spec.sensors, spec.keys, spec.tuples):
        for el in list(group):
            spec.delete(el)
    for b in list(spec.worldbody.bodies):
        if b.name != "head":
            spec.delete(b)
    with pytest.raises(UnsupportedJointError, match=r"joint 'wheel_0' of body 'body4' .* is a ball joint"):
        mjcf_to_urdf(_write(tmp_path, "head_ball.xml", spec.to_xml()))
    spec.joint("wheel_0").type = mujoco.mjtJoint.mjJNT_HINGE
    spec.joint("wheel_0").axis = [0, 1, 0]
    path = _write(tmp_path, "head.xml", spec.to_xml())
    model, data = _urdf_model(mjcf_to_urdf(path))
    _, m, d = _mujoco(path)
    assert model.nv == m.nv - 6  # the free joint is dropped
    names = {f.name for f in model.frames if f.type == pin.BODY}
    rng = np.random.default_rng(2)
    for _ in range(10):
        qpos = _random_qpos(m, rng)
        pin.framesForwardKinematics(model, data, _urdf_q(model, m, qpos))
        mj = _mujoco_frames(mujoco, m, d, qpos)
        head = np.linalg.inv(mj["head"])
        assert set(mj) - names == {"world", "sidesite"}  # the world and its site are dropped
        for name in set(mj) & names:  # bodies and sites (the site 'head' is the link 'head_site': skipped)
            mine = data.oMf[model.getFrameId(name, pin.BODY)].homogeneous
            assert np.abs(mine - head @ mj[name]).max() < TOL, name
    assert {"body2", "body2_hipz_0", "head_site"} <= names  # unnamed body, link of a joint, renamed site


@pytest.mark.parametrize("text, error, match", [
    ("""<mujoco><worldbody><body name="a"><joint name="h"/><geom size="0.1"/>
        <body name="b"><joint name="ball" type="ball"/><geom size="0.1"/></body></body></worldbody></mujoco>""",
     UnsupportedJointError, r"joint 'ball' of body 'b' .* is a ball joint"),
    ("""<mujoco><worldbody><body name="table"><geom size="0.1"/></body>
        <body name="robot"><freejoint name="fly"/><geom size="0.1"/></body></worldbody></mujoco>""",
     UnsupportedJointError, r"joint 'fly' of body 'robot' .* free joint.*the one body in <worldbody>"),
    ("""<mujoco><worldbody><body name="a"><joint name="h"/><geom size="0.1"/>
        <body name="b"><freejoint/><geom size="0.1"/></body></body></worldbody></mujoco>""",
     URDFError, r"MuJoCo cannot read .*free joint can only be used on top level.*'b'"),
    ("""<mujoco><worldbody><body name="a"><joint name="s" type="slide"/><geom size="0.1"/></body>
        </worldbody></mujoco>""",
     URDFError, r"joint 's' of body 'a' .* slide joint without a range"),
    ("""<mujoco><worldbody><body name="a"><joint name="h" ref="10"/><geom size="0.1"/></body>
        </worldbody></mujoco>""",
     UnsupportedJointError, r"joint 'h' of body 'a' .* has ref=0.17"),
    ("""<mujoco><worldbody><body name="a"><joint name="h"/></body><nonsense/></worldbody></mujoco>""",
     URDFError, r"MuJoCo cannot read"),
])
def test_refused(tmp_path, text, error, match):
    pytest.importorskip("mujoco")
    path = _write(tmp_path, "bad.xml", text)
    with pytest.raises(error, match=match):
        mjcf_to_urdf(path)
    with pytest.raises(error, match=match):
        batchik.load_robot(path)


def test_without_mujoco(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)  # import mujoco raises ImportError
    with pytest.raises(ImportError, match=r"needs the mujoco package: pip install 'batchik\[mjcf\]'"):
        mjcf_to_urdf(_write(tmp_path, "arm.xml", ARM))


def test_xml_urdf_still_a_urdf(tmp_path):
    """A ``.xml`` file whose root is ``<robot>`` is read as the URDF it is."""
    robot = batchik.load_robot("ur5")
    path = _write(tmp_path, "ur5.xml", robot.urdf_xml)
    assert not is_mjcf(path)
    again = batchik.load_robot(path, ee=robot.ee, base=robot.base)
    assert again.joint_names == robot.joint_names


# --- pytorch-kinematics chains --------------------------------------------------------------------

def _tf(R: np.ndarray, p) -> pk.Transform3d:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return pk.Transform3d(matrix=torch.tensor(T), dtype=torch.float64)


def _random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return _quat(q / np.linalg.norm(q))


def _quat(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _gimbal(pitch: float, yaw: float, roll: float) -> np.ndarray:
    return _rpy_matrix(np.array([roll, pitch, yaw]))


def _tree_chain() -> pk.Chain:
    """A float64 tree: link and joint offsets both set (pytorch-kinematics composes them), a root
    off the origin, rotations at gimbal lock, a prismatic joint, revolute joints with and without
    limits, two branches, unnamed fixed joints."""
    rng = np.random.default_rng(3)
    f64 = dict(dtype=torch.float64)

    def frame(name, joint, link_offset=None):
        return pk.Frame(name, link=pk.Link(name, offset=link_offset), joint=joint)

    root = frame("root", pk.Joint(offset=_tf(_random_rotation(rng), [0.1, 0.2, 0.3]), **f64))
    a = frame("a", pk.Joint("ja", offset=_tf(_gimbal(math.pi / 2, 0.3, -0.4), [0, 0, 0.2]), joint_type="revolute",
                            axis=(0.0, 0.0, 1.0), limits=(-2.0, 2.5), **f64),
              link_offset=_tf(_random_rotation(rng), [0.05, 0, 0]))
    b = frame("b", pk.Joint("jb", offset=_tf(_gimbal(-math.pi / 2 + 1e-9, 1.0, 2.0), [0.1, 0, 0.1]),
                            joint_type="prismatic", axis=(1.0, 2.0, 0.5), limits=(-0.1, 0.3), **f64))
    c = frame("c", pk.Joint("jc", offset=_tf(_random_rotation(rng), [0, 0.2, 0]), joint_type="revolute",
                            axis=(0.3, -1.0, 0.2), limits=None, **f64),
              link_offset=_tf(_random_rotation(rng), [0, 0, 0.07]))
    tip = frame("tip", pk.Joint(offset=_tf(_random_rotation(rng), [0, 0, 0.1]), **f64))
    side = frame("side", pk.Joint("js", offset=_tf(np.eye(3), [0, -0.1, 0]), joint_type="revolute",
                                  axis=(0.0, 1.0, 0.0), limits=(-1.0, 1.0), **f64))
    side_tip = frame("side_tip", pk.Joint(**f64), link_offset=_tf(_random_rotation(rng), [0.02, 0, 0]))
    root.children, a.children, b.children, c.children, side.children = [a, side], [b], [c], [tip], [side_tip]
    return pk.Chain(root, dtype=torch.float64)


def _pin_q(model, names: list[str], th: np.ndarray) -> np.ndarray:
    q = pin.neutral(model)
    for n, v in zip(names, th):
        jm = model.joints[model.getJointId(n)]
        q[jm.idx_q:jm.idx_q + jm.nq] = (math.cos(v), math.sin(v)) if jm.nq == 2 else v
    return q


def _compare_chain(chain, xml: str, tol: float, n: int = 10) -> None:
    model, data = _urdf_model(xml)
    names = chain.get_joint_parameter_names()
    th = torch.rand(n, len(names), generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 2 - 1
    poses = chain.forward_kinematics(th.to(chain.dtype)) if not isinstance(chain, pk.SerialChain) else \
        chain.forward_kinematics(th.to(chain.dtype), end_only=False)
    for b in range(n):
        pin.framesForwardKinematics(model, data, _pin_q(model, names, th[b].numpy()))
        for name, T in poses.items():
            mine = data.oMf[model.getFrameId(name, pin.BODY)].homogeneous
            assert np.abs(mine - T.get_matrix()[b].double().numpy()).max() < tol, name


def test_chain_tree_matches_its_forward_kinematics():
    chain = _tree_chain()
    xml = chain_to_urdf(chain, "tree")
    assert '<robot name="tree">' in xml
    assert 'name="world"' in xml  # the root is off the origin: hung below an added world link
    assert '<joint name="jc" type="continuous">' in xml
    assert 'name="tip_fixed" type="fixed"' in xml
    _compare_chain(chain, xml, TOL)


def test_chain_float32_panda_solves():
    """A chain as pytorch-kinematics' users have it: from a URDF, in float32."""
    urdf_path = batchik.load_robot("panda").urdf_path
    chain = pk.build_chain_from_urdf(urdf_path.read_text())
    _compare_chain(chain, chain_to_urdf(chain), 1e-5)
    robot = batchik.load_robot(chain, ee="panda_hand_tcp", dtype=torch.float64)
    assert robot.name == "chain" and robot.urdf_path is None and robot.base == "panda_link0"
    assert robot.dof == 7
    panda = batchik.load_robot("panda", ee="panda_hand_tcp", dtype=torch.float64)
    q = panda.sample(8, generator=0)
    assert (robot.fk(q) - panda.fk(q)).abs().max() < 1e-6  # the chain's offsets are float32
    serial = pk.SerialChain(chain, "panda_hand_tcp")
    assert batchik.load_robot(serial, dtype=torch.float64).joint_names == robot.joint_names
    targets = robot.fk(robot.sample(4, generator=1))
    res = batchik.solve(robot, targets, generator=0)
    assert bool(res.success.all())


def test_robot_chain_round_trip():
    """batchik's own ``robot.chain`` (a float64 SerialChain) loads back as the same robot."""
    robot = batchik.load_robot("ur5", dtype=torch.float64)
    again = batchik.load_robot(robot.chain, dtype=torch.float64)
    assert again.joint_names == robot.chain_joint_names and again.ee == robot.ee
    q = robot.sample(16, generator=0)
    assert (again.fk(q) - robot.fk(q)).abs().max() < 1e-12
    assert again.lower64 == robot.lower64 and again.upper64 == robot.upper64


def test_chain_not_mutated():
    chain = pk.build_chain_from_urdf(batchik.load_robot("ur5").urdf_path.read_bytes())
    before = chain.dtype
    chain_to_urdf(chain)
    assert chain.dtype == before and chain._static_offsets.dtype == before


def test_rpy_near_and_at_gimbal_lock():
    rng = np.random.default_rng(4)
    for pitch in (math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-7, -math.pi / 2 + 1e-12, 0.0, 3.0):
        for _ in range(20):
            R = _gimbal(pitch, rng.uniform(-math.pi, math.pi), rng.uniform(-math.pi, math.pi))
            assert np.abs(_rpy_matrix(_rpy(R)) - R).max() < 1e-14
    for _ in range(200):
        R = _random_rotation(rng)
        assert np.abs(_rpy_matrix(_rpy(R)) - R).max() < 1e-14


def _one_joint_chain(**joint) -> pk.Chain:
    f64 = dict(dtype=torch.float64)
    root = pk.Frame("root", link=pk.Link("root"), joint=pk.Joint(**f64))
    child = pk.Frame("child", link=pk.Link("child"), joint=pk.Joint("j", **joint, **f64))
    root.children = [child]
    return pk.Chain(root, dtype=torch.float64)


def test_chain_refused():
    with pytest.raises(InputTypeError, match="expected a pytorch_kinematics Chain"):
        chain_to_urdf("panda")
    with pytest.raises(URDFError, match=r"joint 'j' \(prismatic\) has limits \(None, None\).*prismatic joint"):
        chain_to_urdf(_one_joint_chain(joint_type="prismatic", axis=(0.0, 0.0, 1.0)))
    with pytest.raises(URDFError, match=r"limits \(1.0, -1.0\)"):
        chain_to_urdf(_one_joint_chain(joint_type="revolute", limits=(1.0, -1.0)))
    sheared = np.eye(4)
    sheared[0, 1] = 0.1
    with pytest.raises(URDFError, match="not rigid"):
        chain_to_urdf(_one_joint_chain(joint_type="revolute", limits=(-1.0, 1.0),
                                       offset=pk.Transform3d(matrix=torch.tensor(sheared), dtype=torch.float64)))
    with pytest.warns(BatchikWarning, match=r"joint 'j' has limits \(0, 0\)"):
        chain_to_urdf(_one_joint_chain(joint_type="revolute", limits=(0.0, 0.0)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        chain_to_urdf(_one_joint_chain(joint_type="revolute", limits=(-1.0, 1.0)))
