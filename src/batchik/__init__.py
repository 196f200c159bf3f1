"""batchik: batched, verified inverse kinematics on torch tensors.

>>> import batchik
>>> robot = batchik.load_robot("panda")
>>> q = robot.sample(1000, generator=0)
>>> res = batchik.solve(robot, robot.fk(q), seeds_per_target=8)
>>> res.success.float().mean()  # judged by Pinocchio in float64

``batchik.viz`` (3D viewer, extra ``viz``), ``batchik.plots`` and ``batchik.report`` (extra
``plots``) are imported on first use, so ``import batchik`` needs neither meshcat nor matplotlib.
"""

from . import collision, datasets, diagnostics, lie, paths, velocity
from .collision import CollisionModel, World, collision_model
from .datasets import DatasetInfo, VerifyReport, generate_dataset, read_dataset, verify_dataset
from .diagnostics import JacobianDiagnostics, diagnose
from .errors import (
    BatchikError,
    BatchikWarning,
    DatasetError,
    EndFrameWarning,
    FrameNotFoundError,
    InputError,
    InputTypeError,
    PrecisionWarning,
    RobotError,
    StorageError,
    UnknownRobotError,
    UnsupportedJointError,
    URDFError,
)
from .kinematics import fk, fk_and_jacobian, jacobian
from .oracle import Judgement, Oracle
from .paths import PathConfig, PathResult, interpolate_path, solve_path
from .registry import BUNDLED_ROBOTS, bundled_names, example_robot_data_dir
from .robots import Robot, load_robot
from .solve import (
    CostTerm,
    IKResult,
    LimitMarginCost,
    PostureCost,
    ResidualCost,
    ScalarCost,
    SolveConfig,
    UnsolvedTargetWarning,
    solve,
)
from .solve.distinct import DistinctSolutions, distinct_solutions
from .velocity import TrackResult, track

__version__ = "0.1.0"

_LAZY_MODULES = ("viz", "plots", "report")  # need optional packages: imported on first attribute access


def __getattr__(name: str):
    if name in _LAZY_MODULES:
        import importlib

        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY_MODULES))


__all__ = [
    "BUNDLED_ROBOTS",
    "BatchikError",
    "BatchikWarning",
    "CollisionModel",
    "CostTerm",
    "DatasetError",
    "DatasetInfo",
    "DistinctSolutions",
    "EndFrameWarning",
    "FrameNotFoundError",
    "IKResult",
    "InputError",
    "InputTypeError",
    "JacobianDiagnostics",
    "Judgement",
    "LimitMarginCost",
    "Oracle",
    "PathConfig",
    "PathResult",
    "PostureCost",
    "PrecisionWarning",
    "ResidualCost",
    "Robot",
    "RobotError",
    "ScalarCost",
    "SolveConfig",
    "StorageError",
    "TrackResult",
    "URDFError",
    "UnknownRobotError",
    "UnsolvedTargetWarning",
    "UnsupportedJointError",
    "VerifyReport",
    "World",
    "bundled_names",
    "collision",
    "collision_model",
    "datasets",
    "diagnose",
    "diagnostics",
    "distinct_solutions",
    "example_robot_data_dir",
    "fk",
    "fk_and_jacobian",
    "generate_dataset",
    "interpolate_path",
    "jacobian",
    "lie",
    "load_robot",
    "paths",
    "read_dataset",
    "solve",
    "solve_path",
    "track",
    "velocity",
    "verify_dataset",
]
