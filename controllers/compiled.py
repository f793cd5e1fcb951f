"""Compiled SQP solves: a layer's ``sqpmethod`` + ``qrqp`` solver generated as C and built once.

CasADi generates C for the whole SQP solve of an NLP (its functions, derivatives, the QP solver and
the SQP loop): the same algorithm and the same iterates as the ``sqpmethod`` object to round-off
(tested), without its per-call and per-iteration bookkeeping.
The library is compiled with :func:`wmr_infra.native.compile_library` (cached on disk, keyed
by the source); problems with the same key (:func:`compile_sqp`) are generated and loaded once per
process, so the robots of a team share one library, each with its own buffers.

The generated SQP loop does not report why it stopped, so the compiled function also evaluates the
solver's own convergence test at the point it returns: primal infeasibility
``max(0, lbx − x, x − ubx, lbg − g, g − ubg) < tol_pr`` and dual infeasibility
``‖∇f + J_gᵀλ_g + λ_x‖∞ < tol_du``, and whether everything returned is finite. A solve counts
as converged only when all three hold; otherwise
:meth:`CompiledSQP.bind`'s ``evaluate`` raises ``RuntimeError`` with the two values, like a failed
``sqpmethod`` built with ``error_on_fail``.

The generated code keeps its SQP scratch structure in a static variable, so one thread at a time may
evaluate a library: it is loaded with ``ctypes.PyDLL``, whose calls keep the GIL, and controllers in
several Python threads then take turns instead of sharing that structure. Each bound robot has its
own work arrays.
"""

from __future__ import annotations

import ctypes
import logging
import math
from collections.abc import Callable, Hashable
from typing import Any

import casadi as ca
import numpy as np

from wmr_infra.casadi_lock import serialised
from wmr_infra.native import compile_library, load_c_function

from .solve import SUCCESS_STATUS, shared

__all__ = ["CompiledSQP", "compile_sqp", "compiled_function"]

logger = logging.getLogger(__name__)

_OUTPUTS = ("x", "g", "lam_x", "lam_g")
_NAME = "nmpc_sqp"


def _kkt_function(nlp: dict[str, Any]) -> ca.Function:
    """``(x, p, lam_x, lam_g, lbx, ubx, lbg, ubg) → [primal infeasibility, dual infeasibility, a sum
    that is finite only if f, the dual residual, x, g, λ_x and λ_g are]``."""
    sym = ca.MX if isinstance(nlp["x"], ca.MX) else ca.SX
    fg = ca.Function("fg", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
    nx, ng, npar = (int(nlp[k].numel()) for k in ("x", "g", "p"))
    x, p, lam_x, lam_g = sym.sym("x", nx), sym.sym("p", npar), sym.sym("lam_x", nx), sym.sym("lam_g", ng)
    lbx, ubx, lbg, ubg = sym.sym("lbx", nx), sym.sym("ubx", nx), sym.sym("lbg", ng), sym.sym("ubg", ng)
    f, g = fg(x, p)
    dual = ca.gradient(f, x) + ca.mtimes(ca.jacobian(g, x).T, lam_g) + lam_x
    primal = ca.fmax(0.0, ca.mmax(ca.vertcat(lbx - x, x - ubx, lbg - g, g - ubg)))
    # fmax and the max norm skip NaN: a sum of everything returned and of f and the dual residual
    # at the solution is finite only if all of it is
    finite = f + ca.sum1(dual) + ca.sum1(x) + ca.sum1(g) + ca.sum1(lam_x) + ca.sum1(lam_g)
    return ca.Function("kkt", [x, p, lam_x, lam_g, lbx, ubx, lbg, ubg],
                       [ca.vertcat(primal, ca.norm_inf(dual), finite)])


class _BoundCompiled:
    """A :class:`CompiledSQP` evaluated on caller-owned numpy buffers (the ``_BoundSolver`` interface)."""

    raises_on_fail = True

    def __init__(self, sqp: CompiledSQP, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray],
                 name: str) -> None:
        self.name = name
        self.sqp = sqp
        self._tol = (sqp.tol_pr, sqp.tol_du)
        # a converged solve is then finite and within 1e-6 of its bounds (what CheckedSolves checks)
        self.checked = sqp.tol_pr <= 1e-6
        self.kkt = np.zeros(3)
        self._keep = [inputs[n] for n in sqp.inputs] + [outputs[n] for n in _OUTPUTS] + [self.kkt]
        for a in self._keep:
            if a.dtype != np.float64 or not a.flags.c_contiguous:
                raise ValueError("compiled solver buffers must be contiguous float64 arrays")
        sz_arg, sz_res, sz_iw, sz_w = sqp.work
        arg = (ctypes.c_void_p * sz_arg)(*[inputs[n].ctypes.data for n in sqp.inputs])
        res = (ctypes.c_void_p * sz_res)(*[outputs[n].ctypes.data for n in _OUTPUTS], self.kkt.ctypes.data)
        self._iw = np.zeros(max(1, sz_iw), dtype=np.int64)
        self._w = np.zeros(max(1, sz_w))
        self._ptrs = (arg, res)
        self._call = (sqp.function, ctypes.cast(arg, ctypes.c_void_p), ctypes.cast(res, ctypes.c_void_p),
                      ctypes.c_void_p(self._iw.ctypes.data), ctypes.c_void_p(self._w.ctypes.data))
        self._status = SUCCESS_STATUS

    def evaluate(self) -> None:
        """Solve on the bound buffers; raises ``RuntimeError`` unless the SQP converged."""
        fn, arg, res, iw, w = self._call
        if fn(arg, res, iw, w, 0):
            self._status = "evaluation failed"
            raise RuntimeError(self._status)
        primal, dual, total = self.kkt.tolist()
        if primal < self._tol[0] and dual < self._tol[1] and math.isfinite(total):
            self._status = SUCCESS_STATUS
            return
        if not math.isfinite(total):
            self._status = "Non_Finite_Result"
        else:
            self._status = f"Not_Converged (primal infeasibility {primal:.2e}, dual infeasibility {dual:.2e})"
        raise RuntimeError(self._status)

    def stats(self) -> dict[str, Any]:
        """``{"return_status": ...}`` of the last evaluation."""
        return {"return_status": self._status}


class CompiledSQP:
    """An NLP's ``sqpmethod`` solve (with ``opts``) as compiled C plus the convergence test.

    Parameters
    ----------
    nlp : ``{"x", "p", "f", "g"}`` expressions (SX or MX without calls that cannot be generated)
    opts : the ``sqpmethod`` options (any function in them, e.g. ``hess_lag``, must not name the robot
        if robots are to share the library)
    """

    def __init__(self, nlp: dict[str, Any], opts: dict[str, Any]) -> None:
        self.tol_pr = float(opts.get("tol_pr", 1e-6))
        self.tol_du = float(opts.get("tol_du", 1e-6))
        solver = ca.nlpsol("sqp", "sqpmethod", nlp, opts)
        self.inputs: tuple[str, ...] = tuple(solver.name_in())
        args = {n: ca.MX.sym(n, solver.sparsity_in(n)) for n in self.inputs}
        sol = solver.call(args)
        kkt = _kkt_function(nlp)(sol["x"], args["p"], sol["lam_x"], sol["lam_g"], args["lbx"], args["ubx"],
                                 args["lbg"], args["ubg"])
        wrapper = ca.Function(_NAME, list(args.values()), [sol[n] for n in _OUTPUTS] + [kkt],
                              list(self.inputs), [*_OUTPUTS, "kkt"])
        gen = ca.CodeGenerator(f"{_NAME}.c", {"with_header": False, "casadi_real": "double",
                                              "casadi_int": "long long int"})
        gen.add(wrapper)
        self.path = compile_library(gen.dump(), _NAME, (("-O2",),))
        # calls hold the GIL while solving: see the module doc
        self.function = load_c_function(self.path, _NAME, ctypes.c_int, [ctypes.c_void_p] * 4 + [ctypes.c_int],
                                        hold_gil=True)
        self.work = (wrapper.sz_arg(), wrapper.sz_res(), wrapper.sz_iw(), wrapper.sz_w())

    def bind(self, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray],
             name: str = _NAME) -> _BoundCompiled:
        """An evaluator on the solver-shaped buffers ``inputs`` (x0, p, lbx, …) and ``outputs`` (x, g, …);
        ``name`` is used in logs."""
        return _BoundCompiled(self, inputs, outputs, name)


def _build(build: Callable[[], tuple[dict[str, Any], dict[str, Any]]], dense: bool) -> Any:
    try:
        if dense:
            from .dense_sqp import DenseSQP

            return DenseSQP(*build())
        return CompiledSQP(*build())
    except (RuntimeError, OSError) as exc:
        logger.warning("could not compile the SQP solver (%s); using CasADi's sqpmethod", exc)
        return None


@serialised
def compile_sqp(build: Callable[[], tuple[dict[str, Any], dict[str, Any]]], key: Hashable | None = None,
                dense: bool = False) -> Any:
    """The :class:`CompiledSQP` of the ``(nlp, opts)`` that ``build()`` returns (``dense``: the
    :class:`controllers.dense_sqp.DenseSQP`), or None (logged) when it cannot be generated or built.
    ``key``: everything the problem depends on, hashable; problems with equal keys are generated and
    loaded once per process (an unhashable or None key: every call generates its code again, and the
    disk cache still avoids the compile)."""
    return shared(None if key is None else ("compiled-sqp", dense, key), lambda: _build(build, dense))


@serialised
def compiled_function(fn: ca.Function) -> ca.Function:
    """``fn`` as generated C, compiled once (disk cache) and loaded as a CasADi ``external`` with the same
    inputs and outputs; ``fn`` itself (logged) when no C compiler works. Memoise it with
    :func:`controllers.solve.shared` where the same function is built often."""
    name = fn.name()
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False, "casadi_real": "double",
                                         "casadi_int": "long long int"})
    gen.add(fn)
    try:
        path = compile_library(gen.dump(), name, (("-O2",),))
        return ca.external(name, str(path))
    except (RuntimeError, OSError) as exc:
        logger.warning("could not compile %s (%s); evaluating it in CasADi's virtual machine", name, exc)
        return fn
