"""batchik: batched, verified inverse kinematics on torch tensors.

>>> import batchik
>>> robot = batchik.load_robot("panda")
>>> q = robot.sample(1000, generator=0)
>>> res = batchik.solve(robot, robot.fk(q), seeds_per_target=8)
>>> res.success.float().mean()  # judged by Pinocchio in float64

``batchik.viz`` (3D viewer, extra ``viz``), ``batchik.plots`` and ``batchik.report`` (extra
``plots``) are imported on first use, so ``import batchik`` needs neither meshcat nor matplotlib.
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
from .solve import IKResult, SolveConfig, solve

__version__ = "0.1.0"

_LAZY_MODULES = ("viz", "plots", "report")  # need optional packages: imported on first attribute access


def __getattr__(name: str):
    if name in _LAZY_MODULES:
        import importlib

        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "BUNDLED_ROBOTS",
    "BatchikError",
    "FrameNotFoundError",
    "IKResult",
    "InputError",
    "InputTypeError",
    "Judgement",
    "Oracle",
    "Robot",
    "RobotError",
    "SolveConfig",
    "URDFError",
    "UnknownRobotError",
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
