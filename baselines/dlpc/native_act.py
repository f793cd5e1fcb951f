"""DLPC's control step on the compiled path in one C call: parse, load, sweep, output step.

On a small team the compiled sweep (:mod:`baselines.dlpc.kernel`) is a fraction of
:meth:`~baselines.dlpc.controller.DLPCController.act`: the rest was the Python between the compiled
parse (:mod:`baselines.dlpc.native_parse`), the sweep and the output step (copying the parse's
arrays into the sweep's packed rows, reading its summary, tensors and arrays handed back and forth).
:class:`CompiledAct` calls the three compiled functions through their C entry points from one small
driver, which also copies the parse's outputs into the sweep's rows, so a step that learns without
incident costs one call. A sweep that fails, a weight that turns non-finite or a non-finite actor
output returns to Python after the sweep, which goes on from the sweep's results exactly as
:meth:`~baselines.dlpc.learner.TeamLearner.control_step` does (retries, re-initialisations); the
numbers are the same as calling the pieces one by one (tested bit for bit).
"""

from __future__ import annotations

import ctypes
import logging
from typing import TYPE_CHECKING

import numpy as np

from wmr_infra.native import compile_library, function_address, load_c_function

if TYPE_CHECKING:
    from .kernel import BoundSweep
    from .native_parse import CompiledParse

__all__ = ["CompiledAct", "DONE", "GO_ON"]

logger = logging.getLogger(__name__)

DONE, GO_ON = 0, 1
"""Outcomes of a call: the actions are written; the sweep needs the learner's handling (its
results are in the bound sweep)."""

# the parse's outputs, in its order, and the sweep's input fields they fill ("st": state row, "cst": constants)
_FIELDS = (("X", "st"), ("L", "st"), ("UL", "cst"), ("d", "cst"), ("delta", "cst"), ("obs", "cst"), ("omask", "cst"))

_SOURCE = r"""
#include <string.h>

typedef void (*parse_fn)(const long long*, void* const*, const double*);
typedef int (*sweep_fn)(long long, long long, double*, double*, const double*, const long long*, const double*,
                        const double*, double*, int);
typedef int (*policy_fn)(long long, double*, double*, const double*, const long long*, const double*, int);

enum { C_N, C_HORIZON, C_LEARN, C_THREADS, C_S, C_C, C_U0, C_COPIES };
enum { F_PARSE, F_SWEEP, F_POLICY, F_FINISH };
enum { P_PH, P_PA, P_PC, P_ST, P_W, P_CST, P_GRAPH, P_PRM, P_DISC, P_SUMMARY, P_FH, P_FA, P_FC, P_U, P_SRC };

/* cfg: n, horizon, learn, threads, state and constant row lengths, u0's offset in the state row, then
   (row kind 0 state / 1 constants, offset, width) of each of the 7 copies; fn: the parse, sweep,
   policy and finish functions; ptr: their arguments, the finish's input buffer and the 7 sources.
   Returns 0 (actions written by the finish), 1 (a failed sweep, a non-finite weight or actor
   output: nothing after the sweep was done) or -1 (no scratch memory). */
int dlpc_act(const long long* cfg, void* const* fn, void* const* ptr) {
  const long long n = cfg[C_N];
  ((parse_fn)fn[F_PARSE])((const long long*)ptr[P_PH], (void* const*)ptr[P_PA], (const double*)ptr[P_PC]);
  double* st = (double*)ptr[P_ST];
  double* cst = (double*)ptr[P_CST];
  for (int k = 0; k < 7; ++k) {
    const long long* c = cfg + C_COPIES + 3 * k;
    double* base = c[0] ? cst : st;
    const long long row = c[0] ? cfg[C_C] : cfg[C_S];
    const double* src = (const double*)ptr[P_SRC + k];
    for (long long i = 0; i < n; ++i) memcpy(base + i * row + c[1], src + i * c[2], (size_t)c[2] * sizeof(double));
  }
  if (cfg[C_LEARN]) {
    if (((sweep_fn)fn[F_SWEEP])(n, cfg[C_HORIZON], st, (double*)ptr[P_W], cst, (const long long*)ptr[P_GRAPH],
                                (const double*)ptr[P_PRM], (const double*)ptr[P_DISC], (double*)ptr[P_SUMMARY],
                                (int)cfg[C_THREADS])) return -1;
    const double* s = (const double*)ptr[P_SUMMARY];
    if (s[6] != 0.0 || s[7] != 0.0 || s[8] != 0.0) return 1;  /* failed, broken, non-finite u0 */
  } else if (((policy_fn)fn[F_POLICY])(n, st, (double*)ptr[P_W], cst, (const long long*)ptr[P_GRAPH],
                                       (const double*)ptr[P_PRM], (int)cfg[C_THREADS])) {
    return -1;
  }
  double* u = (double*)ptr[P_U];
  for (long long i = 0; i < n; ++i) memcpy(u + 2 * i, st + i * cfg[C_S] + cfg[C_U0], 2 * sizeof(double));
  ((parse_fn)fn[F_FINISH])((const long long*)ptr[P_FH], (void* const*)ptr[P_FA], (const double*)ptr[P_FC]);
  return 0;
}
"""


def _driver() -> ctypes._CFuncPtr | None:
    try:
        lib = compile_library(_SOURCE, "dlpc_act", (("-O2",),))
    except RuntimeError as exc:
        logger.debug("no compiled DLPC act (%s)", exc)
        return None
    return load_c_function(lib, "dlpc_act", ctypes.c_int, [ctypes.c_void_p] * 3)


def _unbuilt() -> None:
    """What a pickled :class:`CompiledAct` loads as: none yet (its controller builds it at its next step)."""
    return None


def _offset(view: np.ndarray, base: np.ndarray) -> int | None:
    """The column of ``base``'s rows (n, columns) where the columns of ``view`` (n, width) start, or
    None unless ``view`` is such a block of ``base``."""
    if view.ndim != 2 or base.ndim != 2 or view.shape[0] != base.shape[0] or not np.shares_memory(view, base):
        return None
    if view.strides != (base.strides[0], 8) or base.strides[1] != 8:
        return None
    offset, rest = divmod(view.ctypes.data - base.ctypes.data, 8)
    if rest or offset < 0 or offset + view.shape[1] > base.shape[1]:
        return None
    return offset


class CompiledAct:
    """The parse, sweep (or, without learning, the policy) and output step of one controller in one
    call (module doc); :meth:`build` gives None where the buffers do not line up or nothing compiles.

    ``__call__(parity)`` runs it with the parse's buffers of that parity (the parse's alternating
    leader estimates: :meth:`~baselines.dlpc.native_parse.CompiledParse.prepare`) and returns
    :data:`DONE` or :data:`GO_ON`; it raises ``MemoryError`` when the sweep has no scratch memory.
    """

    def __init__(self, function: ctypes._CFuncPtr, cfg: np.ndarray, fns: np.ndarray, ptrs: tuple[np.ndarray, ...],
                 keep: tuple, learn: bool) -> None:
        self._fn, self._cfg, self._fns, self._ptrs, self._keep = function, cfg, fns, ptrs, keep
        self.learn = learn
        """Whether it runs the learning sweep (else the policy alone)."""
        self._args = [(cfg.ctypes.data, fns.ctypes.data, p.ctypes.data) for p in ptrs]

    @classmethod
    def build(cls, parse: CompiledParse, bound: BoundSweep, learn: bool, threads: int) -> CompiledAct | None:
        """The call for the compiled ``parse`` and the bound sweep ``bound`` of one controller."""
        fn = _driver()
        if fn is None:
            return None
        n = bound.n
        outputs = parse.outputs[:7]
        copies = []
        for (name, kind), out in zip(_FIELDS, outputs):
            base = bound.st if kind == "st" else bound.cst
            view = bound.inputs[name]
            offset = _offset(view, base)
            width = int(np.prod(out.shape[1:]))
            if offset is None or view.shape[1] != width or out.shape[0] != n or not out.flags.c_contiguous:
                logger.debug("DLPC act: %s does not line up with the sweep's rows; acting step by step", name)
                return None
            copies += [int(kind == "cst"), offset, width]
        u0 = _offset(bound.u0, bound.st)
        if u0 is None:
            return None
        kernel = bound.kernel
        cfg = np.array([n, bound.horizon, int(bool(learn)), int(threads), bound.st.shape[1], bound.cst.shape[1], u0,
                        *copies], dtype=np.int64)
        fns = np.array([function_address(f) for f in (parse._fn, kernel._sweep, kernel._policy, parse._finish)],
                       dtype=np.uint64)
        st, W, cst, graph, prm, disc, summary = bound._ptr
        fh, fa, fc = parse._finish_args
        ptrs = tuple(np.array([*parse._args[parity], st, W, cst, graph, prm, disc, summary, fh, fa, fc,
                               parse.finish_input.ctypes.data, *(o.ctypes.data for o in outputs)], dtype=np.uint64)
                     for parity in (0, 1))
        return cls(fn, cfg, fns, ptrs, (parse, bound), bool(learn))

    def __reduce__(self) -> tuple:  # (ctypes pointers do not pickle: the controller builds it again)
        return _unbuilt, ()

    @property
    def bound(self) -> BoundSweep:
        """The bound sweep this call steps."""
        return self._keep[1]

    def __call__(self, parity: int) -> int:
        status = self._fn(*self._args[parity])
        if status < 0:
            raise MemoryError("the compiled DLPC sweep could not allocate its scratch memory")
        return status
