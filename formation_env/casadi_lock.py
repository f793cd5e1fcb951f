"""Former name of :mod:`wmr_infra.casadi_lock` (the process-wide lock around CasADi's symbolic layer).

Importing this module warns (:class:`DeprecationWarning`); its names are the same objects as there
(one lock for the process).
"""

from __future__ import annotations

from wmr_infra.casadi_lock import CASADI_LOCK, serialised

from ._deprecation import warn_renamed

__all__ = ["CASADI_LOCK", "serialised"]

warn_renamed("formation_env.casadi_lock", "wmr_infra.casadi_lock")
