"""The exception hierarchy of batchik.

Every error raised for bad input is a ``BatchikError`` and also a ``ValueError`` or ``TypeError``,
so callers can catch either. Each carries, in its message, the argument at fault, what it got and
what was wanted.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = [
    "BatchikError",
    "InputError",
    "InputTypeError",
    "RobotError",
    "UnknownRobotError",
    "FrameNotFoundError",
    "URDFError",
    "UnsupportedJointError",
    "DatasetError",
    "StorageError",
    "BatchikWarning",
    "PrecisionWarning",
    "EndFrameWarning",
    "SRDFWarning",
    "StaticCollisionWarning",
]


class BatchikError(Exception):
    """Base class of every error batchik raises on purpose.

    Attributes:
        argument: the name of the argument at fault (``"targets"``, ``"pos_tol"``...), or None when
            the error is not about one argument. The CLI maps it to its flag; no message parsing.
    """

    def __init__(self, message: str = "", *, argument: str | None = None):
        super().__init__(message)
        if argument is None and isinstance(message, str):
            head = message.split(":", 1)[0]
            argument = head if head.isidentifier() else None
        self.argument = argument


class InputError(BatchikError, ValueError):
    """An argument has the right type but a wrong shape or value."""


class InputTypeError(BatchikError, TypeError):
    """An argument has the wrong type, dtype or device."""


class RobotError(BatchikError, ValueError):
    """A robot cannot be built as asked."""


class URDFError(RobotError):
    """A URDF file is missing, malformed or inconsistent."""


class UnsupportedJointError(RobotError):
    """The base-to-end chain holds a joint batchik cannot treat as variables (floating, planar...)."""


def close_names(name: str, candidates: Iterable[str], n: int = 5) -> list[str]:
    """The candidates that look most like ``name`` (for 'did you mean' messages)."""
    candidates = list(candidates)
    close = difflib.get_close_matches(name, candidates, n=n, cutoff=0.4)
    if not close:
        close = [c for c in candidates if name.lower() in c.lower() or c.lower() in name.lower()][:n]
    return close


class UnknownRobotError(RobotError):
    """Neither a bundled robot name nor an existing URDF path."""

    def __init__(self, name: str, known: Iterable[str]):
        self.name = name
        self.known = sorted(known)
        close = close_names(name, self.known)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        super().__init__(
            f"robot: {name!r} is neither a bundled robot nor an existing .urdf file{hint} "
            f"(bundled: {', '.join(self.known)})"
        )


class FrameNotFoundError(RobotError):
    """A frame (link) name asked for as ``ee`` or ``base`` is not in the URDF."""

    def __init__(self, argument: str, name: str, available: Iterable[str]):
        self.argument = argument
        self.name = name
        self.available = sorted(available)
        close = close_names(name, self.available)
        hint = f"close names: {', '.join(close)}" if close else f"links: {', '.join(self.available[:20])}"
        super().__init__(f"{argument}: no link named {name!r} in the URDF; {hint}", argument=argument)


class DatasetError(BatchikError, ValueError):
    """A dataset directory cannot be used as asked: not a dataset, a resume with other settings,
    a missing or corrupt shard."""


class StorageError(BatchikError, OSError):
    """Writing a file failed (a full disk, a read-only folder, an I/O error): the run failed, not
    its input (the CLI exits with status 1). ``path`` is the file that could not be written."""

    def __init__(self, message: str = "", *, path=None, argument: str | None = None):
        super().__init__(message, argument=argument)
        self.path = path


class BatchikWarning(UserWarning):
    """Base class of batchik's warnings: a call that runs, but probably not as its caller meant.
    The CLI prints each as one line (``batchik: warning: ...``)."""


class PrecisionWarning(BatchikWarning):
    """Tolerances tighter than the solver's dtype can meet: a float32 ``q`` is rounded to ~1e-7
    rad, which moves the end frame by ~1e-7 m; use ``dtype=torch.float64`` (``--dtype float64``)."""


class EndFrameWarning(BatchikWarning):
    """No end frame was given for a URDF with several leaf links that movable joints drive: one
    was chosen (the deepest); the warning lists the candidates (those leaves, and the driven links
    whose names say tool, tcp, ee, eef, end, effector or flange, leaves or not), pass ``ee=``
    (``--ee``) to choose."""


class StaticCollisionWarning(BatchikWarning):
    """Links that no variable moves but a locked joint holds (TIAGo's torso with the torso lift
    locked) touch the world's obstacles: those targets cannot have a collision-free answer
    (``collision_free`` and ``success`` are False); move the obstacle or lock the joint elsewhere."""


class SRDFWarning(BatchikWarning):
    """The SRDF names links the robot does not have: their ``disable_collisions`` pairs are ignored
    (an SRDF of another robot, or of another version of its URDF). One where every pair names an
    unknown link is refused."""
