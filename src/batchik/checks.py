"""Argument checks, written once: numbers, counts, flags, choices, devices.

Each check returns the value in its canonical form or raises an :class:`~batchik.errors.InputError`
/ :class:`~batchik.errors.InputTypeError` whose ``argument`` attribute names the argument at fault
(the message starts with it too: ``"pos_tol: expected a finite number > 0, got -1"``).
A bool is never taken for a number, and a string never for a bool.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable

from .errors import InputError, InputTypeError

__all__ = ["check_number", "check_int", "check_bool", "check_choice"]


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
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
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
        err = InputTypeError if not isinstance(value, numbers.Real) or isinstance(value, bool) else InputError
        raise err(f"{name}: expected {want}, got {_show(value)}", argument=name)
    return v


def check_int(name: str, value: object, *, low: int | None = None, high: int | None = None) -> int:
    """``value`` as an int (Python or numpy integer, not a bool) within ``[low, high]``."""
    if not isinstance(value, numbers.Integral) or isinstance(value, bool):
        raise InputTypeError(f"{name}: expected an int, got {_show(value)}", argument=name)
    v = int(value)
    if (low is not None and v < low) or (high is not None and v > high):
        rng = f">= {low}" if high is None else f"<= {high}" if low is None else f"in [{low}, {high}]"
        raise InputError(f"{name}: expected an int {rng}, got {v}", argument=name)
    return v


def check_bool(name: str, value: object) -> bool:
    """``value`` if it is a bool (or numpy bool); strings and numbers are refused."""
    if isinstance(value, bool) or type(value).__name__ == "bool_":
        return bool(value)
    raise InputTypeError(f"{name}: expected True or False, got {_show(value)}", argument=name)


def check_choice(name: str, value: object, choices: Iterable[str]) -> str:
    """``value`` if it is one of ``choices`` (strings)."""
    choices = tuple(choices)
    if not isinstance(value, str) or value not in choices:
        listed = ", ".join(repr(c) for c in choices)
        raise InputError(f"{name}: expected one of {listed}, got {_show(value)}", argument=name)
    return value


def _show(value: object) -> str:
    """A short description of ``value`` for messages (long strings are cut, never echoed whole)."""
    if isinstance(value, (str, bytes)):
        text = repr(value)
        return text if len(text) <= 80 else f"{text[:60]}... ({len(value)} characters)"
    if isinstance(value, (bool, numbers.Number)) or value is None:
        return repr(value)
    return type(value).__name__
