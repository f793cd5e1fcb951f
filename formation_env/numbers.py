"""Input checks shared by the project's packages: real arrays, and one-value checks of config fields.

:func:`real_array` accepts floating-point and integer values (numpy arrays of those dtypes, lists,
tuples, scalars, tensors that convert to them) and rejects with a ``ValueError`` that names the input:
bool, complex, strings and bytes (also numeric ones), datetimes, other objects, and integers beyond
float range.

The ``check_*`` functions validate one value of a named field and return it converted; they raise
``ValueError`` worded ``"{owner}.{name} must be {requirement}, got {value!r}"`` (``owner`` optional,
the value cut to 200 characters). bool is never a number.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Collection
from typing import Any

import numpy as np

__all__ = ["REAL_KINDS", "real_array", "is_real_scalar", "check_real", "check_range", "check_int",
           "check_choice", "check_array"]

REAL_KINDS = "fiu"
"""numpy dtype kinds of real numbers: floating, signed and unsigned integers."""


def is_real_scalar(value: Any) -> bool:
    """Whether ``value`` is one real number (int or float, numpy's included; not bool)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _short(value: Any, limit: int = 200) -> str:
    """``repr(value)``, cut to ``limit`` characters (a rejected matrix may be large)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + f"… ({len(text)} characters)"


def _has_bool(items: list | tuple) -> bool:
    """Whether a (nested) list holds a bool, or a boolean array, that numpy would silently make a number."""
    for v in items:
        if isinstance(v, (bool, np.bool_)) or (isinstance(v, np.ndarray) and v.dtype.kind == "b") \
                or (isinstance(v, (list, tuple)) and _has_bool(v)):
            return True
    return False


def real_array(value: Any, name: str, allow_bool: bool = False) -> np.ndarray:
    """``value`` as a float64 array, or ``ValueError`` naming ``name`` and what is wrong (see the module);
    ``allow_bool``: accept an all-boolean array or list too (an adjacency matrix), as 0 and 1."""
    if isinstance(value, (str, bytes)):
        raise ValueError(f"{name} must be real numbers, got the string {_short(value)}")
    if isinstance(value, (list, tuple)) and _has_bool(value) \
            and not (allow_bool and np.asarray(value).dtype.kind == "b"):  # numpy would make True 1.0
        raise ValueError(f"{name} must be real numbers, got a bool in {_short(value)}")
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"{name} must be real numbers, got {_short(value)} ({exc})") from None
    if arr.dtype.kind == "O":  # ragged, mixed, or Python integers beyond int64
        items = arr.ravel().tolist()
        if not all(is_real_scalar(v) for v in items):
            raise ValueError(f"{name} must be real numbers of one shape, got {_short(value)}")
        try:
            return np.array(arr.tolist(), dtype=np.float64)
        except OverflowError:
            digits = max(len(str(abs(v))) for v in items if isinstance(v, int))
            raise ValueError(f"{name} has a value beyond float range (an integer of {digits} digits)") from None
    if arr.dtype.kind not in REAL_KINDS and not (allow_bool and arr.dtype.kind == "b"):
        raise ValueError(f"{name} must be real numbers (float or integer), got dtype {arr.dtype}: {_short(value)}")
    return arr.astype(np.float64)


def _label(owner: str | None, name: str) -> str:
    return f"{owner}.{name}" if owner else name


def _reject(owner: str | None, name: str, requirement: str, value: Any, detail: str = "") -> ValueError:
    """The one wording of a rejected field value."""
    return ValueError(f"{_label(owner, name)} must be {requirement}, got {_short(value)}{detail}")


def _number(value: Any) -> float | None:
    """``value`` as a float if it is one real number within float range (not bool), else None."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        return None
    try:
        return float(value)
    except (OverflowError, TypeError, ValueError):
        return None


def check_real(owner: str | None, name: str, value: Any, *, positive: bool = False,
               non_negative: bool = False, finite: bool = True) -> float:
    """``value`` as a float: a real number (finite unless ``finite=False``), > 0 if ``positive``,
    >= 0 if ``non_negative``."""
    words = ["positive" if positive else "non-negative" if non_negative else "", "finite" if finite else ""]
    requirement = " ".join(["a", *filter(None, words), "number"])
    number = _number(value)
    if number is None or math.isnan(number) or (finite and math.isinf(number)) \
            or (positive and number <= 0) or (non_negative and number < 0):
        raise _reject(owner, name, requirement, value)
    return number


def check_range(owner: str | None, name: str, value: Any, low: float, high: float, *,
                low_open: bool = False, high_open: bool = False) -> float:
    """``value`` as a float: a finite real number from ``low`` to ``high`` (each end closed unless
    marked open)."""
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    number = _number(value)
    if number is None or math.isnan(number) or not (number > low if low_open else number >= low) \
            or not (number < high if high_open else number <= high) or math.isinf(number):
        raise _reject(owner, name, f"a finite number in {interval}", value)
    return number


def check_int(owner: str | None, name: str, value: Any, minimum: int) -> int:
    """``value`` as an int: an integer (numpy's included, not bool) >= ``minimum``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or value < minimum:
        raise _reject(owner, name, f"an integer >= {minimum}", value)
    return int(value)


def check_choice(owner: str | None, name: str, value: Any, allowed: Collection[str]) -> str:
    """``value``, which must be one of the strings ``allowed``."""
    if not isinstance(value, str) or value not in allowed:
        raise _reject(owner, name, f"one of {', '.join(map(repr, allowed))}", value)
    return value


def check_array(owner: str | None, name: str, value: Any, shape: tuple[int | None, ...], *,
                finite: bool = True, hint: str = "") -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (None: any length), finite unless ``finite=False``;
    ``hint`` is added to the shape requirement (e.g. what the rows are)."""
    want = "×".join("n" if s is None else str(s) for s in shape)
    requirement = f"a {'finite ' if finite else ''}real array of shape {want}{hint}"
    arr = real_array(value, _label(owner, name))
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        raise _reject(owner, name, requirement, value, f" (shape {arr.shape})")
    if finite and not np.all(np.isfinite(arr)):
        raise _reject(owner, name, requirement, value, " (NaN or inf)")
    return arr
