"""Checked solves shared by the formation and tracking layers: a solve never raises.

A layer holds ``solver`` (its nlpsol, built once), an optional ``rescue_solver`` (IPOPT, built
once, tried when the first fails), the constraint function ``_g_fun(x, p)`` and its bounds
``_lbg``/``_ubg``. A solve counts as successful only when the solver reports success, the result is
finite and the constraints hold at it (tolerance 1e-6), checked on the constraint values the solver
returns with its solution (the same g(x, p), not evaluated again).

Per-call overhead matters at these sizes (one SQP solve is 40–300 µs): converting numpy arguments
to CasADi ``DM`` costs ≈ 10–20 µs per argument. Each solver is therefore evaluated through a
``casadi.FunctionBuffer`` bound once to numpy arrays (:meth:`CheckedSolves._bind_solvers`): the
constant bounds are written once, a solve copies x0, p and the multipliers into the bound input
arrays (nothing, when a layer keeps its warm start in those arrays, as both layers do), and the
results appear in the bound output arrays, without any conversion. Same numbers as
a plain call; the solver's statistics come from the buffer's own memory object. Reading them
costs ≈ 10 µs (a dict of ≈ 30 entries), so the SQP solvers are built with ``error_on_fail``: a
failed solve raises (caught here; its status is then read from the statistics) and a solve that
returns has succeeded.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Hashable
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

__all__ = ["Attempt", "CheckedSolves", "clear_shared", "dm_vector", "shared"]

logger = logging.getLogger(__name__)

SUCCESS_STATUS = "Solve_Succeeded"
"""``sqpmethod``'s return status of a successful solve (the only one it reports as a success)."""


class _Keyed:
    """A build, equal to another when their keys are (what the memo compares)."""

    def __init__(self, key: Hashable, build: Callable[[], Any]) -> None:
        self.key, self.build = key, build

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Keyed) and other.key == self.key


@functools.lru_cache(maxsize=128)
def _memo(keyed: _Keyed) -> Any:
    return keyed.build()


def shared(key: Hashable | None, build: Callable[[], Any]) -> Any:
    """``build()``, once per process for each ``key`` (everything the result depends on, hashable).

    The layers build their CasADi functions and solvers through this, so the robots of a team (and
    later teams) with the same problem share them; each robot binds its own buffers and warm
    starts. An unhashable or None key builds every time. Call it under
    :func:`wmr_infra.casadi_lock.serialised` (CasADi's graph building is not thread-safe).
    """
    try:
        hash(key)
    except TypeError:
        key = None
    return build() if key is None else _memo(_Keyed(key, build))


def clear_shared() -> None:
    """Forget every memoised build of :func:`shared` (their memory is freed once no robot holds them)."""
    _memo.cache_clear()


def dm_vector(value: Any) -> np.ndarray:
    """A CasADi DM (or array-like) as a flat float64 numpy array, column-major."""
    if isinstance(value, ca.DM):
        if value.is_dense():
            return np.array(value.nonzeros(), dtype=float)
        return np.asarray(value.full(), dtype=float).ravel(order="F")
    return np.asarray(value, dtype=float).ravel()


class Attempt(NamedTuple):
    """Outcome of a checked solve (arrays are copies, safe to keep).

    Attributes
    ----------
    ok : solver success, finite result and constraints within 1e-6 of their bounds
    status : the solver's return status (with the rescue's, when there was one)
    x : flat decision vector returned (None when the solver raised)
    g : constraint values at ``x`` returned by the solver (None when it raised)
    lam_x, lam_g : multipliers returned (None when it raised)
    rescued : the first solver failed and the IPOPT rescue succeeded
    """

    ok: bool
    status: str
    x: np.ndarray | None
    g: np.ndarray | None
    lam_x: np.ndarray | None
    lam_g: np.ndarray | None
    rescued: bool = False


class _BoundSolver:
    """An nlpsol evaluated on caller-owned numpy buffers (``Function.buffer``).

    ``raises_on_fail``: the solver was built with ``error_on_fail`` (a failed solve raises), so a
    solve that returns succeeded without asking for its statistics.
    """

    checked = False
    """Whether a solve that returns is known to be finite and within 1e-6 of its bounds (never here)."""

    def __init__(self, solver: ca.Function, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray],
                 raises_on_fail: bool = False) -> None:
        self.name = solver.name()
        self.raises_on_fail = bool(raises_on_fail)
        self.buffer, self.evaluate = solver.buffer()
        for i, n in enumerate(solver.name_in()):
            self.buffer.set_arg(i, memoryview(inputs[n]))
        for i, n in enumerate(solver.name_out()):
            self.buffer.set_res(i, memoryview(outputs[n]))

    def stats(self) -> dict[str, Any]:
        """Statistics of the last evaluation."""
        return self.buffer.stats()


class CheckedSolves:
    """Mixin: :meth:`_solve_checked` runs the solver (then the rescue) and checks the result."""

    solver: ca.Function
    rescue_solver: ca.Function | None
    _g_fun: ca.Function
    _lbg: np.ndarray
    _ubg: np.ndarray

    def _bind_solvers(self, raises_on_fail: bool = False, compiled: Any = None, name: str | None = None,
                      **bounds: np.ndarray) -> None:
        """Bind ``solver`` (and, at its first use, ``rescue_solver``) to this layer's numpy buffers; write
        the constant bounds (``lbg=…``, ``lbx=…``; unset ``lbx``/``ubx`` are ∓inf). ``raises_on_fail``:
        ``solver`` was built with ``error_on_fail`` (the rescue, IPOPT, never is). ``compiled``: a
        :class:`controllers.compiled.CompiledSQP` of the same solve, evaluated instead of ``solver``.
        ``name``: this layer's name in logs (default the solver's; solvers are shared by robots)."""
        s = self.solver
        self._in = {n: np.zeros(s.nnz_in(n)) for n in s.name_in()}
        self._out = {n: np.zeros(s.nnz_out(n)) for n in s.name_out()}
        self._in["lbx"][:], self._in["ubx"][:] = -np.inf, np.inf
        for k, v in bounds.items():
            self._in[k][:] = np.asarray(v, dtype=float).ravel()
        self._g_window = (self._lbg - 1e-6, self._ubg + 1e-6)
        self._bound = compiled.bind(self._in, self._out, name or s.name()) if compiled is not None else \
            _BoundSolver(s, self._in, self._out, raises_on_fail)
        self._bound_rescue: _BoundSolver | None = None  # bound on first use (its memory is IPOPT's)

    def _within_bounds(self, gval: np.ndarray, tol: float = 1e-6) -> bool:
        if tol == 1e-6:  # the usual check, bounds widened once
            lo, hi = self._g_window
        else:
            lo, hi = self._lbg - tol, self._ubg + tol
        return bool(((gval >= lo) & (gval <= hi)).all())

    def _feasible(self, x: np.ndarray, p: np.ndarray, tol: float = 1e-6) -> bool:
        """Whether the constraints hold at the decision vector ``x`` (any shape) for parameters ``p``."""
        return self._within_bounds(dm_vector(self._g_fun(np.ravel(x), p)), tol)

    def _attempt(self, solver: _BoundSolver) -> Attempt:
        """One solve on the current input buffers."""
        try:
            try:
                solver.evaluate()
            except RuntimeError as exc:
                if not solver.raises_on_fail:
                    raise
                # error_on_fail: the solve failed (its status is in the statistics) or raised inside
                status = str(solver.stats().get("return_status", "")) or f"exception: {exc}"
                return Attempt(False, status, None, None, None, None)
            out = self._out
            x, g = out["x"].copy(), out["g"].copy()
            if solver.checked:  # the evaluation itself verified convergence, finiteness and bounds
                return Attempt(True, SUCCESS_STATUS, x, g, out["lam_x"].copy(), out["lam_g"].copy())
            if solver.raises_on_fail:
                ok, status = True, SUCCESS_STATUS
            else:
                stats = solver.stats()
                ok, status = bool(stats.get("success", False)), str(stats.get("return_status", "unknown"))
            ok = ok and bool(np.isfinite(x).all()) and bool(np.isfinite(g).all())
            if ok and not self._within_bounds(g):
                ok, status = False, status + " (constraint violation)"
            return Attempt(ok, status, x, g, out["lam_x"].copy(), out["lam_g"].copy())
        except Exception as exc:  # noqa: BLE001 - a solver must never end an episode
            logger.debug("%s solve raised: %s", type(self).__name__, exc)
            return Attempt(False, f"exception: {exc}", None, None, None, None)

    def _solve_checked(self, x0: np.ndarray, p: np.ndarray, lam_x0: np.ndarray | None = None,
                       lam_g0: np.ndarray | None = None) -> Attempt:
        """The solver from ``x0`` with parameters ``p`` (and the multipliers, zero when None), then the
        rescue solver from the same point if it failed. An argument that is the bound input array
        itself (``self._in[name]``) is not copied."""
        inp = self._in
        for name, value in (("x0", x0), ("p", p), ("lam_x0", lam_x0), ("lam_g0", lam_g0)):
            buf = inp[name]
            if value is None:
                buf.fill(0.0)
            elif value is not buf:
                buf[:] = value
        first = self._attempt(self._bound)
        if first.ok or self.rescue_solver is None:
            return first
        if self._bound_rescue is None:
            self._bound_rescue = _BoundSolver(self.rescue_solver, self._in, self._out)
        second = self._attempt(self._bound_rescue)
        if second.ok:
            return second._replace(status=f"rescued by ipopt after {first.status}", rescued=True)
        return second._replace(status=f"{first.status}; rescue: {second.status}")
