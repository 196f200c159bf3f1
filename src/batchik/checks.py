"""Argument checks, written once: numbers, counts, flags, choices, devices, seeds, robot names,
target poses and joint configurations.

Each check returns the value in its canonical form or raises an :class:`~batchik.errors.InputError`
/ :class:`~batchik.errors.InputTypeError` whose ``argument`` attribute names the argument at fault
(the message starts with it too: ``"pos_tol: expected a finite number > 0, got -1"``).
A bool is never taken for a number, and a string never for a bool.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable

import numpy as np
import torch

from .errors import InputError, InputTypeError
from .lie import as_poses

__all__ = [
    "check_number",
    "show_value",
    "is_real",
    "is_integer",
    "check_int",
    "check_bool",
    "check_choice",
    "check_device",
    "check_on_device",
    "check_seed",
    "check_generator",
    "check_robot_name",
    "check_poses",
    "check_q",
    "check_base_pose",
]

# The range torch.Generator.manual_seed accepts (a 64-bit seed, signed or unsigned).
SEED_MIN, SEED_MAX = -(2**63), 2**64 - 1
# Longest robot name or URDF path taken (Linux's PATH_MAX); longer strings are refused unread.
MAX_ROBOT_NAME = 4096
# Device types batchik's tensors can live on ("meta" tensors hold no data: nothing can be solved).
_DEVICE_TYPES = ("cpu", "cuda", "mps", "xpu")


def check_number(
    name: str,
    value: object,
    *,
    low: float | None = None,
    strict: bool = False,
    high: float | None = None,
    finite: bool = True,
) -> float:
    """``value`` as a float: a real number (not a bool), finite unless ``finite=False``, with
    ``value >= low`` (``> low`` when ``strict``) and ``value <= high`` where those are given."""
    ok = is_real(value)
    if ok:
        v = float(value)
        ok = not math.isnan(v) and (math.isfinite(v) or not finite)
        if ok and low is not None:
            ok = v > low if strict else v >= low
        if ok and high is not None:
            ok = v <= high
    if not ok:
        want = "a finite number" if finite else "a number"
        if low is not None:
            want += f" {'>' if strict else '>='} {low:g}"
        if high is not None:
            want += f"{' and' if low is not None else ''} <= {high:g}"
        err = InputTypeError if not is_real(value) else InputError
        raise err(f"{name}: expected {want}, got {show_value(value)}", argument=name)
    return v


def is_real(value: object) -> bool:
    """A real number that is not a bool (Python's ``True`` is an int): the one test of it."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def is_integer(value: object) -> bool:
    """An integer (Python or numpy) that is not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_int(name: str, value: object, *, low: int | None = None, high: int | None = None) -> int:
    """``value`` as an int (Python or numpy integer, not a bool) within ``[low, high]``."""
    if not is_integer(value):
        raise InputTypeError(f"{name}: expected an int, got {show_value(value)}", argument=name)
    v = int(value)
    if (low is not None and v < low) or (high is not None and v > high):
        rng = f">= {low}" if high is None else f"<= {high}" if low is None else f"in [{low}, {high}]"
        raise InputError(f"{name}: expected an int {rng}, got {v}", argument=name)
    return v


def check_bool(name: str, value: object) -> bool:
    """``value`` if it is a bool (or numpy bool); strings and numbers are refused."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise InputTypeError(f"{name}: expected True or False, got {show_value(value)}", argument=name)


def check_choice(name: str, value: object, choices: Iterable[str]) -> str:
    """``value`` if it is one of ``choices`` (strings)."""
    choices = tuple(choices)
    if not isinstance(value, str) or value not in choices:
        listed = ", ".join(repr(c) for c in choices)
        raise InputError(f"{name}: expected one of {listed}, got {show_value(value)}", argument=name)
    return value


def check_device(name: str, device: object) -> torch.device:
    """``device`` (a ``torch.device`` or a string such as ``"cpu"``, ``"cuda:1"``) as a usable
    ``torch.device`` with its index filled in (``"cuda"`` -> ``cuda:0``). The one device check:
    ``"device: 'mps' is not a usable torch device here (...)"``, one short line."""
    if not isinstance(device, (str, torch.device)):
        raise InputTypeError(f"{name}: expected a torch device or its name (str), got {show_value(device)}", argument=name)
    try:
        dev = torch.device(device)
        if dev.type not in _DEVICE_TYPES:
            raise ValueError(f"batchik runs on {', '.join(_DEVICE_TYPES)}")
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("CUDA is not available")
        if dev.type == "mps" and not torch.backends.mps.is_available():
            raise RuntimeError("MPS is not available")
        return torch.empty(0, device=dev).device
    except (RuntimeError, AssertionError, TypeError, ValueError, NotImplementedError) as exc:
        raise InputTypeError(
            f"{name}: {show_value(device)} is not a usable torch device here ({_short(exc)})", argument=name
        ) from exc


def check_on_device(name: str, x: torch.Tensor, device: torch.device) -> torch.Tensor:
    """``x`` if the tensor is on ``device`` (the robot's): inputs are never moved silently."""
    if x.device != device:
        raise InputTypeError(f"{name}: on device {x.device}, the robot on {device}; move one of them", argument=name)
    return x


def check_seed(name: str, value: object) -> int:
    """``value`` as an int seed a ``torch.Generator`` takes: an int (not a bool) of 64 bits,
    ``-2**63 <= seed < 2**64``."""
    if not isinstance(value, numbers.Integral) or isinstance(value, bool):
        raise InputTypeError(f"{name}: expected an int seed, got {show_value(value)}", argument=name)
    v = int(value)
    if not SEED_MIN <= v <= SEED_MAX:
        raise InputError(f"{name}: expected a 64-bit seed, -2**63 <= seed < 2**64, got {show_value(v)}", argument=name)
    return v


def check_generator(name: str, generator: object, device: torch.device) -> torch.Generator | None:
    """A ``torch.Generator`` on ``device`` from a generator (on a device of that type), an int seed
    (:func:`check_seed`) or ``None`` (torch's global generator)."""
    if generator is None:
        return None
    if type(generator) is int and SEED_MIN <= generator <= SEED_MAX:  # (the common case, without the ABC checks)
        return torch.Generator(device=device).manual_seed(generator)
    if isinstance(generator, torch.Generator):
        if generator.device.type != device.type:
            raise InputTypeError(
                f"{name}: on {generator.device}, the robot on {device}; "
                "pass torch.Generator(device=robot.device) or an int seed",
                argument=name,
            )
        return generator
    if not isinstance(generator, numbers.Integral) or isinstance(generator, bool):
        raise InputTypeError(
            f"{name}: expected a torch.Generator, an int seed or None, got {show_value(generator)}", argument=name
        )
    g = torch.Generator(device=device)
    g.manual_seed(check_seed(name, generator))
    return g


def check_robot_name(name: str, value: object) -> str:
    """``value`` (a ``str`` or ``os.PathLike``) as a robot name or a description's path: non-empty,
    at most :data:`MAX_ROBOT_NAME` characters, no NUL (a longer string is refused, and shown cut)."""
    import os

    if isinstance(value, os.PathLike):
        value = os.fspath(value)
    if not isinstance(value, str):
        raise InputTypeError(f"{name}: expected a robot name or a URDF path, got {show_value(value)}", argument=name)
    if not value or len(value) > MAX_ROBOT_NAME or "\0" in value:
        why = "empty" if not value else "a NUL character" if "\0" in value else f"over {MAX_ROBOT_NAME} characters"
        raise InputError(f"{name}: expected a robot name or a URDF path, got {show_value(value)} ({why})", argument=name)
    return value


def check_poses(
    name: str,
    targets: object,
    *,
    dims: tuple[str, ...] | None = ("B",),
    single: bool = False,
    device: torch.device | None = None,
    dtype: torch.dtype | None = torch.float64,
    rot_tol: float | None = None,
) -> torch.Tensor:
    """The one validation of target poses: ``targets`` as ``(*dims, 4, 4)`` homogeneous matrices.

    Accepts ``(*dims, 4, 4)`` matrices or ``(*dims, 7)`` ``[x, y, z, qx, qy, qz, qw]``, a tensor or
    an array of any real dtype; ``dims`` names the batch dimensions (``("B",)``, ``("K", "W")``;
    ``None``: any batch shape, broadcasting is the caller's) and none may be empty (an empty batch is
    reported in the shape given, ``(0, 7)`` as ``(0, 7)``); an array in the other byte order (a
    big-endian file's) is converted. ``single``
    also accepts one pose ``(4, 4)`` / ``(7,)``, returned as it is. A tensor must be on ``device``
    (when given). Values are checked by :func:`batchik.lie.as_poses`: finite, a quaternion of
    non-zero norm, a rotation block that is a rotation to ``rot_tol`` (1e-5), last row
    ``[0, 0, 0, 1]``. Returns ``dtype`` poses (default float64; None: the input's) on ``device``
    (else the input's).
    """
    if device is not None and isinstance(targets, torch.Tensor):
        check_on_device(name, targets, device)
    targets = _native(targets)
    shape = tuple(targets.shape) if isinstance(targets, torch.Tensor) else _shape_of(name, targets)
    if dims is None:
        # An empty batch is refused here, in the shape given: (0, 7) must not be reported later as
        # the (0, 4, 4) it converts to.
        batch = shape[:-2] if shape[-2:] == (4, 4) else shape[:-1] if shape[-1:] == (7,) else ()
        if 0 in batch:
            raise InputError(f"{name}: empty batch, shape {shape}; pass at least one pose", argument=name)
    else:
        n = len(dims)
        ok = (len(shape) == n + 2 and shape[-2:] == (4, 4)) or (len(shape) == n + 1 and shape[-1] == 7)
        if single and shape in ((4, 4), (7,)):
            ok, n = True, 0
        if not ok:
            b = ", ".join(dims)
            raise InputError(
                f"{name}: expected shape ({b}, 4, 4) or ({b}, 7) [x, y, z, qx, qy, qz, qw], got {shape}", argument=name
            )
        if 0 in shape[:n]:
            raise InputError(f"{name}: empty batch, shape {shape}; pass at least one pose", argument=name)
    return as_poses(targets, name=name, dtype=dtype, device=device, rot_tol=rot_tol)


def check_base_pose(name: str, value: object, robot, batch: tuple[int, ...]) -> torch.Tensor:
    """A floating base's pose ``value`` (``(..., 7)`` ``[x, y, z, qx, qy, qz, qw]`` or ``(..., 4, 4)``,
    in the world; see :func:`check_poses`) as float64 ``(*batch, 4, 4)`` on the robot's device, a
    single pose or any shape that broadcasts to ``batch`` accepted (a tensor keeps its graph).
    Refused for a robot of fixed base, and for a solver robot (``robot.solver_robot``), whose
    variables hold the base already."""
    if robot.base_coordinates:
        raise InputError(f"{name}: {robot.name}'s solver robot carries its base in its variables (its first six); "
                         "pass the robot you loaded", argument=name)
    if not robot.floating:
        raise InputError(f"{name}: {robot.name} has a fixed base (load it with floating_base=True)", argument=name)
    T = check_poses(name, value, dims=None, device=robot.device)
    try:
        return T.expand(*batch, 4, 4)
    except RuntimeError:
        raise InputError(f"{name}: batch shape {tuple(T.shape[:-2])} does not broadcast to {tuple(batch)}",
                         argument=name) from None


def check_q(name: str, q: object, robot) -> torch.Tensor:
    """Joint configurations ``q (..., dof)`` for ``robot``: a tensor or an array of any real
    floating-point dtype, converted to the robot's dtype (a tensor keeps its autograd graph); a
    tensor must be on the robot's device (never moved silently). NaN/inf are not checked here."""
    if isinstance(q, torch.Tensor):
        check_on_device(name, q, robot.device)
        t = q
    else:
        try:
            t = torch.as_tensor(_native(q))
        except (TypeError, ValueError, RuntimeError) as exc:
            raise InputTypeError(
                f"{name}: expected a tensor or array of shape (..., {robot.dof}), got {show_value(q)}", argument=name
            ) from exc
    if not t.is_floating_point():
        raise InputTypeError(f"{name}: expected a floating-point tensor or array, got dtype {t.dtype}", argument=name)
    if t.ndim == 0 or t.shape[-1] != robot.dof:
        raise InputError(
            f"{name}: expected shape (..., {robot.dof}) for {robot.name}'s joints {list(robot.joint_names)}, "
            f"got {tuple(t.shape)}",
            argument=name,
        )
    return t.to(dtype=robot.dtype, device=robot.device)


def _native(value: object) -> object:
    """A numpy array in this machine's byte order (a big-endian file's array converted: torch takes
    native byte order only); anything else as it is."""
    if isinstance(value, np.ndarray) and not value.dtype.isnative:
        return value.astype(value.dtype.newbyteorder("="))
    return value


def _shape_of(name: str, value: object) -> tuple[int, ...]:
    if type(value) is np.ndarray:
        return value.shape
    try:
        return tuple(np.shape(value))
    except (TypeError, ValueError) as exc:  # ragged lists
        raise InputTypeError(f"{name}: expected a tensor or array of poses, got {show_value(value)}", argument=name) from exc


def _short(exc: BaseException, limit: int = 120) -> str:
    """The first line of ``exc``'s message, cut to ``limit`` characters (torch's dispatcher errors
    run to kilobytes)."""
    text = (str(exc).strip().splitlines() or [type(exc).__name__])[0].strip()
    return text if len(text) <= limit else text[: limit - 3] + "..."


def show_value(value: object) -> str:
    """A short description of ``value`` for messages (long strings are cut, never echoed whole)."""
    if isinstance(value, (str, bytes)):
        text = repr(value)
        return text if len(text) <= 80 else f"{text[:60]}... ({len(value)} characters)"
    if isinstance(value, (bool, numbers.Number)) or value is None:
        text = repr(value)
        return text if len(text) <= 80 else f"{text[:60]}... ({len(text)} digits)"
    if isinstance(value, torch.device):
        return repr(str(value))
    return type(value).__name__
