"""Former name of :mod:`wmr_infra.native` (C build cache, ctypes loading, thread defaults).

Importing this module warns (:class:`DeprecationWarning`); every name it had is still here.
"""

from __future__ import annotations

from wmr_infra.native import (
    COMPILE_FLAGS,
    available_cores,
    compile_library,
    default_threads,
    load_c_function,
    passive_openmp_waits,
    resolve_threads,
)

from ._deprecation import warn_renamed

__all__ = ["COMPILE_FLAGS", "compile_library", "load_c_function", "available_cores", "default_threads",
           "resolve_threads", "passive_openmp_waits"]

warn_renamed("formation_env.native", "wmr_infra.native")
