"""The bundled robots: where example-robot-data's files live and which chain each name means.

example-robot-data 6 on PyPI ships data only (no Python loader); its URDFs and meshes are installed
under ``<site-packages>/cmeel.prefix/share/example-robot-data/robots``. Each bundled name below
points at one of those URDFs with a base link and an end frame chosen so that the chain between
them is the arm (grippers, the other arm, a head or wheels are not variables).
"""

from __future__ import annotations

import importlib.util
import os
import site
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from .errors import RobotError, UnknownRobotError

__all__ = ["RobotSpec", "BUNDLED_ROBOTS", "example_robot_data_dir", "robot_spec", "bundled_names", "bundled_srdf"]

_ERD_RELATIVE = Path("cmeel.prefix") / "share" / "example-robot-data" / "robots"


@dataclass(frozen=True)
class RobotSpec:
    """A bundled robot: a URDF inside example-robot-data and the chain to solve on it.

    Attributes:
        name: the name ``load_robot`` takes.
        urdf: path of the URDF relative to example-robot-data's ``robots/`` folder.
        ee: default end frame (a link name), or a tuple of them for a whole-body robot (targets
            then have an ``F`` dimension).
        base: root link of the chain; ``None`` means the URDF's root link.
        floating: the root link floats in the world by default (``load_robot(floating_base=)``).
        description: one line for ``batchik robots``.
        srdf: the robot's SRDF relative to ``robots/`` (its ``disable_collisions`` pairs are not
            checked for self-collision), ``None`` where example-robot-data ships none for it.
    """

    name: str
    urdf: str
    ee: str | tuple[str, ...]
    base: str | None = None
    description: str = ""
    srdf: str | None = None
    floating: bool = False


BUNDLED_ROBOTS: dict[str, RobotSpec] = {
    s.name: s
    for s in [
        RobotSpec("panda", "panda_description/urdf/panda.urdf", "panda_hand_tcp",
                  srdf="panda_description/srdf/panda.srdf",
                  description="Franka Emika Panda, 7-DoF, fingers excluded"),
        RobotSpec("ur3", "ur_description/urdf/ur3_robot.urdf", "tool0", description="Universal Robots UR3"),
        RobotSpec("ur5", "ur_description/urdf/ur5_robot.urdf", "tool0", srdf="ur_description/srdf/ur5.srdf",
                  description="Universal Robots UR5"),
        RobotSpec("ur10", "ur_description/urdf/ur10_robot.urdf", "tool0", description="Universal Robots UR10"),
        RobotSpec("xarm7", "xarm_description/urdf/xarm7.urdf", "link_eef", srdf="xarm_description/srdf/xarm7.srdf",
                  description="UFactory xArm7"),
        RobotSpec("kinova", "kinova_description/robots/kinova.urdf", "j2s6s200_end_effector",
                  srdf="kinova_description/srdf/kinova.srdf",
                  description="Kinova Jaco2 j2s6s200, 6-DoF, three continuous joints"),
        RobotSpec("z1", "z1_description/urdf/z1.urdf", "gripperStator",
                  srdf="z1_description/srdf/z1.srdf",
                  description="Unitree Z1, 6-DoF, gripper excluded"),
        RobotSpec("so100", "so_arm_description/urdf/so100.urdf", "gripper",
                  description="SO-ARM100, 5-DoF, jaw excluded"),
        RobotSpec("so101", "so_arm_description/urdf/so101.urdf", "gripper_frame_link",
                  description="SO-ARM101, 5-DoF, jaw excluded"),
        RobotSpec("talos_left_arm", "talos_data/robots/talos_reduced.urdf", "gripper_left_base_link",
                  base="torso_2_link", srdf="talos_data/srdf/talos.srdf",
                  description="PAL Talos humanoid, left arm (7-DoF) of the full tree"),
        RobotSpec("tiago_arm", "tiago_description/robots/tiago.urdf", "arm_tool_link", base="torso_lift_link",
                  description="PAL TIAGo arm, 7-DoF, from the torso"),
        RobotSpec("tiago", "tiago_description/robots/tiago.urdf", "arm_tool_link",
                  description="PAL TIAGo torso lift (prismatic) + arm, 8-DoF, from the mobile base"),
        RobotSpec("baxter_left_arm", "baxter_description/urdf/baxter.urdf", "left_gripper",
                  srdf="baxter_description/srdf/baxter_manipulation.srdf",
                  description="Rethink Baxter, left arm (7-DoF)"),
        RobotSpec("baxter_right_arm", "baxter_description/urdf/baxter.urdf", "right_gripper",
                  srdf="baxter_description/srdf/baxter_manipulation.srdf",
                  description="Rethink Baxter, right arm (7-DoF)"),
        RobotSpec("pr2_right_finger", "pr2_description/urdf/pr2.urdf", "r_gripper_r_finger_tip_link",
                  base="torso_lift_link",
                  srdf="pr2_description/srdf/pr2.srdf",
                  description="PR2 right arm to the right finger tip, 8-DoF: 7 arm joints + the gripper "
                              "r_gripper_l_finger_joint (off the chain), which the two finger joints mimic"),
        # Whole-body robots: several end frames of the tree (targets (B, F, ...)).
        RobotSpec("talos", "talos_data/robots/talos_reduced.urdf",
                  ("gripper_left_base_link", "gripper_right_base_link", "left_sole_link", "right_sole_link"),
                  srdf="talos_data/srdf/talos.srdf", floating=True,
                  description="PAL Talos humanoid, floating base, both grippers and both soles (28 joints)"),
        RobotSpec("g1", "g1_description/urdf/g1_29dof_rev_1_0.urdf",
                  ("left_rubber_hand", "right_rubber_hand", "left_ankle_roll_link", "right_ankle_roll_link"),
                  floating=True,
                  description="Unitree G1 humanoid, floating base, both hands and both ankles (29 joints)"),
        RobotSpec("baxter", "baxter_description/urdf/baxter.urdf", ("left_gripper", "right_gripper"),
                  srdf="baxter_description/srdf/baxter_manipulation.srdf",
                  description="Rethink Baxter, both arms (14 joints)"),
        RobotSpec("allegro", "allegro_hand_description/urdf/allegro_right_hand.urdf",
                  ("link_3.0_tip", "link_7.0_tip", "link_11.0_tip", "link_15.0_tip"),
                  description="Wonik Allegro right hand, four fingertips (16 joints; solve position only)"),
    ]
}


def bundled_names() -> list[str]:
    """Names accepted by ``load_robot`` besides URDF paths."""
    return list(BUNDLED_ROBOTS)


@lru_cache(maxsize=1)
def example_robot_data_dir() -> Path:
    """The ``robots/`` folder of the installed example-robot-data package.

    Looks in ``$EXAMPLE_ROBOT_DATA_DIR`` first, then under every site-packages folder on the path
    (the cmeel wheel puts its data in ``site-packages/cmeel.prefix``).
    """
    env = os.environ.get("EXAMPLE_ROBOT_DATA_DIR")
    candidates: list[Path] = [Path(env)] if env else []
    roots = [*site.getsitepackages(), site.getusersitepackages(), *sys.path]
    spec = importlib.util.find_spec("cmeel")
    if spec is not None and spec.origin is not None:
        roots.insert(0, str(Path(spec.origin).parent.parent))
    candidates += [Path(r) / _ERD_RELATIVE for r in roots if r]
    for c in candidates:
        if (c / "panda_description").is_dir():
            return c
    raise RobotError(
        "example-robot-data is not installed (looked for cmeel.prefix/share/example-robot-data/robots "
        "in site-packages); install it with `pip install example-robot-data` or set EXAMPLE_ROBOT_DATA_DIR"
    )


def robot_spec(name: str) -> RobotSpec:
    """The bundled robot called ``name``; ``UnknownRobotError`` lists the names there are."""
    try:
        return BUNDLED_ROBOTS[name]
    except KeyError:
        raise UnknownRobotError(name, BUNDLED_ROBOTS) from None


def bundled_srdf(name: str, urdf_path: Path | None) -> Path | None:
    """The SRDF example-robot-data ships for the bundled robot ``name``, if ``urdf_path`` is that
    robot's URDF (a user file that happens to share a bundled name gets none)."""
    spec = BUNDLED_ROBOTS.get(name)
    if spec is None or spec.srdf is None or urdf_path is None:
        return None
    root = example_robot_data_dir()
    if Path(urdf_path).resolve() != (root / spec.urdf).resolve():
        return None
    return root / spec.srdf
