"""Boundary validation shared by the public API.

Every public function checks its arguments here so that a bad input raises a ``ValueError`` or
``TypeError`` naming the argument, what was expected and what was received, instead of failing
deep inside a numerical kernel or silently producing NaN.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from numbers import Integral, Real

import numpy as np

__all__ = [
    "as_array",
    "check_choice",
    "check_int",
    "check_real",
    "describe",
    "keyed_message",
]


def describe(value: object) -> str:
    """Short description of a value for error messages."""
    if isinstance(value, np.ndarray):
        return f"array of shape {value.shape} and dtype {value.dtype}"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def check_real(
    name: str,
    value: object,
    *,
    low: float | None = None,
    high: float | None = None,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
    allow_inf: bool = False,
) -> float:
    """Return ``value`` as a float after checking type, finiteness and bounds."""
    if isinstance(value, bool) or not isinstance(value, Real | np.floating | np.integer):
        raise TypeError(f"{name} must be a real number, got {describe(value)}")
    x = float(value)
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise ValueError(f"{name} must be finite, got {x}")
    if low is not None and (x < low or (x == low and not low_inclusive)):
        op = ">=" if low_inclusive else ">"
        raise ValueError(f"{name} must be {op} {low}, got {x}")
    if high is not None and (x > high or (x == high and not high_inclusive)):
        op = "<=" if high_inclusive else "<"
        raise ValueError(f"{name} must be {op} {high}, got {x}")
    return x


def check_int(name: str, value: object, *, low: int | None = None) -> int:
    """Return ``value`` as an int after checking type and lower bound."""
    if isinstance(value, bool) or not isinstance(value, Integral | np.integer):
        raise TypeError(f"{name} must be an integer, got {describe(value)}")
    n = int(value)
    if low is not None and n < low:
        raise ValueError(f"{name} must be >= {low}, got {n}")
    return n


def check_choice(name: str, value: object, choices: Sequence[str]) -> str:
    """Check that ``value`` is one of the strings in ``choices``."""
    if not isinstance(value, str) or value not in choices:
        allowed = ", ".join(repr(c) for c in choices)
        raise ValueError(f"{name} must be one of {allowed}, got {describe(value)}")
    return value


def as_array(
    name: str,
    value: object,
    *,
    shape: tuple[int | None, ...] | None = None,
    ndim: int | Sequence[int] | None = None,
    allow_nonfinite: bool = False,
) -> np.ndarray:
    """Convert ``value`` to a float64 array and check its shape and finiteness.

    ``shape`` may contain ``None`` for a free dimension; ``ndim`` may be an int or a set of
    allowed numbers of dimensions.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        msg = f"{name} must be array-like of real numbers, got {describe(value)}"
        raise TypeError(msg) from None
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if arr.ndim not in allowed:
            raise ValueError(
                f"{name} must have {' or '.join(map(str, allowed))} dimension(s), "
                f"got shape {arr.shape}"
            )
    if shape is not None:
        ok = arr.ndim == len(shape) and all(
            s is None or s == a for s, a in zip(shape, arr.shape)
        )
        if not ok:
            want = str(tuple("n" if s is None else s for s in shape)).replace("'", "")
            raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not allow_nonfinite and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must contain only finite values (found NaN or inf)")
    return arr


def keyed_message(message: str, names: Mapping[str, str], prefix: str = "") -> str:
    """Rewrite a constructor's message in the user's terms.

    The argument name the message starts with (``"k1 must be > 0.0, got -30.0"``) is replaced by
    how the user wrote it (``names["k1"]``, e.g. ``"k1"`` after a ``prefix`` of ``"[controller] "``
    or ``"--noise-q"``); a message that starts with no known name just gets the prefix.
    """
    for arg in sorted(names, key=len, reverse=True):
        if re.match(rf"{re.escape(arg)}(?!\w)", message):
            return f"{prefix}{names[arg]}{message[len(arg):]}"
    return f"{prefix}{message}"
