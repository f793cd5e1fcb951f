"""One process-wide lock around CasADi's symbolic layer.

CasADi evaluates functions thread-safely (each call has its own memory), but its symbolic
expressions are reference-counted without atomics and its Python bindings release the GIL, so two
threads that build expressions or functions at the same time can corrupt them (a segmentation fault
in ``mtimes``, reproduced with two teams built in two threads). Everything in the project's packages
that builds CasADi graphs, solvers or generated code does so under :data:`CASADI_LOCK` (re-entrant),
so controllers and environments may be constructed and run in several threads; evaluation is not
serialised. The lock is module-level on purpose: CasADi's state is process-wide.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = ["CASADI_LOCK", "serialised"]

CASADI_LOCK = threading.RLock()
"""Held while CasADi expressions, functions or solvers are built (the library's global state)."""

_F = TypeVar("_F", bound=Callable[..., Any])


def serialised(fn: _F) -> _F:
    """``fn`` run under :data:`CASADI_LOCK`."""
    @functools.wraps(fn)
    def locked(*args: Any, **kwargs: Any) -> Any:
        with CASADI_LOCK:
            return fn(*args, **kwargs)
    return locked  # type: ignore[return-value]
