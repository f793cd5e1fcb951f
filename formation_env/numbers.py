"""Real-number input checks shared by the env's actions and the scenario's fields.

Accepted: floating-point and integer values (numpy arrays of those dtypes, lists, tuples, scalars,
tensors that convert to them). Rejected with a ``ValueError`` that names the input: bool, complex,
strings and bytes (also numeric ones), datetimes, other objects, and integers beyond float range.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["REAL_KINDS", "real_array", "is_real_scalar"]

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
