"""Reading description files: xacro expanded (includes, macros, packages), xacro in a plain URDF refused."""

from __future__ import annotations

import pytest
import torch

import batchik
from batchik.errors import InputError, URDFError
from batchik.loading import read_description

from .conftest import run_cli_cases

pytest.importorskip("xacro")

XACRO_NS = 'xmlns:xacro="http://www.ros.org/wiki/xacro"'

# A 3-joint arm, written out by hand: what the xacro files below must expand to.
PLAIN = """<?xml version="1.0"?>
<robot name="arm">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="tool"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0 0 0.3" rpy="0 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j3" type="revolute"><parent link="l2"/><child link="l3"/><origin xyz="0 0 0.25" rpy="0 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="tool_joint" type="fixed"><parent link="l3"/><child link="tool"/>
    <origin xyz="0.05 0 0" rpy="0 0 0"/></joint>
</robot>
"""

MACROS = f"""<?xml version="1.0"?>
<robot {XACRO_NS}>
  <xacro:property name="limit" value="2"/>
  <xacro:macro name="segment" params="n parent axis length">
    <link name="l${{n}}"/>
    <joint name="j${{n}}" type="revolute"><parent link="${{parent}}"/><child link="l${{n}}"/>
      <origin xyz="0 0 ${{length}}" rpy="0 0 0"/><axis xyz="${{axis}}"/>
      <limit lower="${{-limit}}" upper="${{limit}}" effort="1" velocity="1"/></joint>
  </xacro:macro>
</robot>
"""

TOOL = """<?xml version="1.0"?>
<robot xmlns:xacro="http://www.ros.org/wiki/xacro">
  <link name="tool"/>
  <joint name="tool_joint" type="fixed"><parent link="l3"/><child link="tool"/>
    <origin xyz="0.05 0 0" rpy="0 0 0"/></joint>
</robot>
"""

MAIN = f"""<?xml version="1.0"?>
<robot name="arm" {XACRO_NS}>
  <xacro:include filename="$(find arm_description)/urdf/macros.xacro"/>
  <link name="base"/>
  <xacro:segment n="1" parent="base" axis="0 0 1" length="0.1"/>
  <xacro:segment n="2" parent="l1" axis="0 1 0" length="${{0.1 + 0.2}}"/>
  <xacro:segment n="3" parent="l2" axis="0 1 0" length="0.25"/>
  <xacro:include filename="package://arm_description/urdf/tool.xacro"/>
</robot>
"""


@pytest.fixture
def workspace(tmp_path):
    """``ws/arm_description/urdf/{macros,tool}.xacro``, and ``arm.urdf.xacro`` outside the package."""
    pkg = tmp_path / "ws" / "arm_description" / "urdf"
    pkg.mkdir(parents=True)
    (pkg / "macros.xacro").write_text(MACROS)
    (pkg / "tool.xacro").write_text(TOOL)
    (tmp_path / "arm.urdf.xacro").write_text(MAIN)
    (tmp_path / "arm.urdf").write_text(PLAIN)
    return tmp_path


def test_a_xacro_with_includes_and_macros_loads_every_part(workspace):
    r = batchik.load_robot(workspace / "arm.urdf.xacro", package_dirs=[workspace / "ws"], dtype=torch.float64)
    plain = batchik.load_robot(workspace / "arm.urdf", dtype=torch.float64)
    assert r.joint_names == plain.joint_names == ("j1", "j2", "j3") and (r.base, r.ee) == ("base", "tool")
    assert torch.equal(r.lower, plain.lower) and torch.equal(r.upper, plain.upper)
    q = plain.sample(16, generator=0)
    assert torch.allclose(r.fk(q), plain.fk(q), atol=1e-12)
    top = r.fk(torch.zeros(1, 3, dtype=torch.float64))[0, :3, 3]
    assert torch.allclose(top, torch.tensor([0.05, 0.0, 0.65], dtype=torch.float64), atol=1e-12)
    assert "xacro:" not in r.urdf_xml
    # The package folder itself can be given too.
    again = batchik.load_robot(workspace / "arm.urdf.xacro", package_dirs=workspace / "ws" / "arm_description")
    assert again.joint_names == r.joint_names


def test_a_package_not_found_is_named(workspace, tmp_path):
    with pytest.raises(URDFError, match="package 'arm_description' not found in the package directories"):
        batchik.load_robot(workspace / "arm.urdf.xacro")
    (tmp_path / "empty").mkdir()
    with pytest.raises(URDFError, match="arm_description.*empty"):
        batchik.load_robot(workspace / "arm.urdf.xacro", package_dirs=[tmp_path / "empty"])
    with pytest.raises(InputError, match="package_dirs: .* is not a directory") as exc:
        batchik.load_robot(workspace / "arm.urdf.xacro", package_dirs=[tmp_path / "missing"])
    assert exc.value.argument == "package_dirs"


def test_a_broken_xacro_is_a_urdf_error(tmp_path):
    (tmp_path / "bad.xacro").write_text(f'<robot {XACRO_NS}><xacro:nope/></robot>')
    with pytest.raises(URDFError, match="cannot expand xacro file"):
        batchik.load_robot(tmp_path / "bad.xacro")


@pytest.mark.parametrize(
    "body, first",
    [
        # declared namespace: URDF parsers skip the element (and what it would have made)
        (f'<robot name="a" {XACRO_NS}><link name="base"/>\n<xacro:include filename="more.xacro"/>\n'
         '<xacro:segment n="1"/></robot>', r"<xacro:include> on line 2"),
        # no declaration: not even well-formed XML
        ('<robot name="a"><link name="base"/>\n<!-- <xacro:comment/> -->\n<xacro:arm_macro prefix="a"/></robot>',
         r"<xacro:arm_macro> on line 3"),
        ('<robot name="a"><link name="base"/><link name="l1"/>\n<joint name="j" type="revolute"><parent link="base"/>'
         '<child link="l1"/><origin xyz="0 0 ${length}"/><axis xyz="0 0 1"/>'
         '<limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>', r"xacro expression: <origin xyz="),
    ],
)
def test_xacro_left_in_a_plain_urdf_is_refused_naming_the_first_element(tmp_path, body, first):
    (tmp_path / "arm.urdf").write_text(body)
    with pytest.raises(URDFError, match=first):
        batchik.load_robot(tmp_path / "arm.urdf")


def test_a_plain_urdf_reads_as_it_is_and_bundled_robots_are_plain(workspace):
    assert read_description(workspace / "arm.urdf") == PLAIN
    for name in batchik.BUNDLED_ROBOTS:  # none of them trips the xacro refusal
        assert batchik.load_robot(name).dof >= 5


def test_the_command_takes_package_dirs(workspace):
    def inspect(*args):
        return ["inspect", "--robot", str(workspace / "arm.urdf.xacro"), "--q", "0", "0", "0", *args]

    (workspace / "nowhere_else").mkdir()
    # the three commands in one real process (the imports are paid once)
    bad, ok, missing = run_cli_cases([
        (inspect("--package-dir", str(workspace / "nowhere"), "--package-dir", str(workspace / "ws")), workspace),
        (inspect("--package-dir", str(workspace / "nowhere_else"), "--package-dir", str(workspace / "ws")), workspace),
        (inspect(), workspace),
    ])
    assert bad.returncode == 2 and "--package-dir: " in bad.stderr and "is not a directory" in bad.stderr
    assert ok.returncode == 0, ok.stderr
    assert "arm.urdf" in ok.stdout and "3 dof" in ok.stdout and "base -> tool" in ok.stdout
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1
    assert "package 'arm_description' not found" in missing.stderr
