"""Checked solves shared by the formation and tracking layers: a solve never raises.

A layer holds ``solver`` (its nlpsol, built once), an optional ``rescue_solver`` (IPOPT, built
once, tried when the first fails), the constraint function ``_g_fun(x, p)`` and its bounds
``_lbg``/``_ubg``. A solve counts as successful only when the solver reports success, the result is
finite and the constraints hold at it (tolerance 1e-6).
"""

from __future__ import annotations

import logging
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["CheckedSolves"]

logger = logging.getLogger(__name__)


class CheckedSolves:
    """Mixin: ``_solve_checked(kwargs, p) -> (ok, status, x, result, rescued)`` with a flat ``x``."""

    solver: ca.Function
    rescue_solver: ca.Function | None
    _g_fun: ca.Function
    _lbg: np.ndarray
    _ubg: np.ndarray

    def _feasible(self, x: np.ndarray, p: np.ndarray, tol: float = 1e-6) -> bool:
        """Whether the constraints hold at the decision vector ``x`` (any shape) for parameters ``p``."""
        gval = np.asarray(self._g_fun(np.ravel(x), p), dtype=float).ravel()
        return bool(np.all(gval >= self._lbg - tol) and np.all(gval <= self._ubg + tol))

    def _attempt(self, solver: ca.Function, kwargs: dict[str, Any], p: np.ndarray) -> tuple[bool, str, Any, Any]:
        """One solve: ``(ok, status, x, result)``."""
        try:
            res = solver(**kwargs)
            stats = solver.stats()
            status = str(stats.get("return_status", "unknown"))
            x = np.asarray(res["x"], dtype=float).ravel()
            ok = bool(stats.get("success", False)) and bool(np.isfinite(x).all())
            if ok and not self._feasible(x, p):
                ok, status = False, status + " (constraint violation)"
            return ok, status, x, res
        except Exception as exc:  # noqa: BLE001 - a solver must never end an episode
            logger.debug("%s solve raised: %s", type(self).__name__, exc)
            return False, f"exception: {exc}", None, None

    def _solve_checked(self, kwargs: dict[str, Any], p: np.ndarray) -> tuple[bool, str, Any, Any, bool]:
        """The solver, then the rescue solver if it failed: ``(ok, status, x, result, rescued)``."""
        ok, status, x, res = self._attempt(self.solver, kwargs, p)
        rescued = False
        if not ok and self.rescue_solver is not None:
            ok, status2, x, res = self._attempt(self.rescue_solver, kwargs, p)
            status = f"rescued by ipopt after {status}" if ok else f"{status}; rescue: {status2}"
            rescued = ok
        return ok, status, x, res, rescued
