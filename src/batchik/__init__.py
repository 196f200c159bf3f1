"""batchik: batched, verified inverse kinematics on torch tensors.

>>> import batchik
>>> robot = batchik.load_robot("panda")
>>> q = robot.sample(1000, generator=0)
>>> res = batchik.solve(robot, robot.fk(q), seeds_per_target=8)
>>> res.success.float().mean()  # judged by Pinocchio in float64
"""

from . import lie
from .errors import (
    BatchikError,
    FrameNotFoundError,
    InputError,
    InputTypeError,
    RobotError,
    UnknownRobotError,
    UnsupportedJointError,
    URDFError,
)
from .kinematics import fk, fk_and_jacobian, jacobian
from .oracle import Judgement, Oracle
from .registry import BUNDLED_ROBOTS, bundled_names, example_robot_data_dir
from .robots import Robot, load_robot
from .solve import (
    IKResult,
    LimitMarginCost,
    PostureCost,
    ResidualCost,
    ScalarCost,
    SolveConfig,
    UnsolvedTargetWarning,
    solve,
)

__version__ = "0.1.0"

__all__ = [
    "BUNDLED_ROBOTS",
    "BatchikError",
    "FrameNotFoundError",
    "IKResult",
    "InputError",
    "InputTypeError",
    "Judgement",
    "LimitMarginCost",
    "Oracle",
    "PostureCost",
    "ResidualCost",
    "Robot",
    "RobotError",
    "ScalarCost",
    "SolveConfig",
    "URDFError",
    "UnknownRobotError",
    "UnsolvedTargetWarning",
    "UnsupportedJointError",
    "bundled_names",
    "example_robot_data_dir",
    "fk",
    "fk_and_jacobian",
    "jacobian",
    "lie",
    "load_robot",
    "solve",
]
