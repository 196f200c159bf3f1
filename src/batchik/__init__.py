"""batchik: batched, verified inverse kinematics on torch tensors.

>>> import batchik
>>> robot = batchik.load_robot("panda")
>>> q = robot.sample(1000, generator=0)
>>> res = batchik.solve(robot, robot.fk(q), seeds_per_target=8)
>>> res.success.float().mean()  # judged by Pinocchio in float64

Every name is imported on first use (``import batchik`` itself loads neither torch nor Pinocchio),
so ``batchik.viz`` (3D viewer, extra ``viz``), ``batchik.plots`` and ``batchik.report`` (extra
``plots``) need meshcat or matplotlib only when used.
"""

import importlib.util as _util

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
    SRDFWarning,
    StaticCollisionWarning,
    StorageError,
    UnknownRobotError,
    UnsupportedJointError,
    URDFError,
)
from .registry import BUNDLED_ROBOTS, bundled_names, example_robot_data_dir

__version__ = "0.1.0"

# The rest of the public API is imported on first use: torch, Pinocchio and numba take seconds to
# import, and ``batchik robots`` (the registry alone) or ``batchik --help`` need none of them.
_LAZY_NAMES = {
    "collision": ("CollisionModel", "World", "collision_model"),
    "datasets": ("DatasetInfo", "VerifyReport", "generate_dataset", "read_dataset", "verify_dataset"),
    "reach": ("ReachMap", "reachability"),
    "motion": ("Motion", "load_motion"),
    "retargeting": ("RetargetResult", "load_mapping", "retarget"),
    "datasets.retarget": ("read_retarget", "retarget_dataset", "verify_retarget"),
    "diagnostics": ("JacobianDiagnostics", "diagnose"),
    "kinematics": ("fk", "fk_and_jacobian", "jacobian"),
    "oracle": ("Judgement", "Oracle"),
    "paths": ("PathConfig", "PathResult", "interpolate_path", "solve_path"),
    "problem": ("Bounds", "CenterOfMass", "FreeAxis", "GoalSet", "LimitMargin", "Nearest", "Obstacles", "Pose",
                "Position", "Posture", "Relative", "SelfCollision"),
    "loading": ("load_robot",),
    "robots": ("Robot",),
    "solver": ("CostTerm", "IKResult", "LimitMarginCost", "PostureCost", "ResidualCost", "ScalarCost",
              "SolveConfig", "UnsolvedTargetWarning", "solve"),
    "solver.distinct": ("DistinctSolutions", "distinct_solutions"),
    "velocity": ("TrackResult", "track"),
}
_HOME = {name: module for module, names in _LAZY_NAMES.items() for name in names}
_LAZY_MODULES = ("collision", "datasets", "diagnostics", "lie", "motion", "paths", "problem", "reach", "retargeting",
                 "velocity", "viz", "plots", "report")
"""Submodules that are public names (``viz``, ``plots`` and ``report`` need optional packages)."""


def __getattr__(name: str):
    import importlib

    if name in _HOME:
        value = getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
        globals()[name] = value  # once: the next access does not come here
        return value
    if name.isidentifier() and not name.startswith("__") and _util.find_spec(f"{__name__}.{name}") is not None:
        return importlib.import_module(f"{__name__}.{name}")  # any submodule, as when all were imported
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME) | set(_LAZY_MODULES))



__all__ = [
    "BUNDLED_ROBOTS",
    "BatchikError",
    "BatchikWarning",
    "Bounds",
    "CenterOfMass",
    "CollisionModel",
    "CostTerm",
    "DatasetError",
    "DatasetInfo",
    "DistinctSolutions",
    "EndFrameWarning",
    "FrameNotFoundError",
    "FreeAxis",
    "GoalSet",
    "IKResult",
    "InputError",
    "InputTypeError",
    "JacobianDiagnostics",
    "Judgement",
    "LimitMargin",
    "LimitMarginCost",
    "Motion",
    "Nearest",
    "Obstacles",
    "Oracle",
    "PathConfig",
    "PathResult",
    "Pose",
    "Position",
    "Posture",
    "PostureCost",
    "PrecisionWarning",
    "ReachMap",
    "Relative",
    "ResidualCost",
    "RetargetResult",
    "Robot",
    "RobotError",
    "SRDFWarning",
    "ScalarCost",
    "SelfCollision",
    "SolveConfig",
    "StaticCollisionWarning",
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
    "load_mapping",
    "load_motion",
    "load_robot",
    "motion",
    "paths",
    "problem",
    "reach",
    "reachability",
    "read_dataset",
    "read_retarget",
    "retarget",
    "retarget_dataset",
    "retargeting",
    "solve",
    "solve_path",
    "track",
    "velocity",
    "verify_dataset",
    "verify_retarget",
]
