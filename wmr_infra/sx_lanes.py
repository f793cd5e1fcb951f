"""C code of a CasADi SX function that evaluates it on several inputs at once, in lockstep.

CasADi's own code generator writes one evaluation per call, one scalar operation per line. Where the
same small function runs once per robot of a large team, :func:`lane_function` writes it for
``lanes`` robots per call instead: every value of the algorithm is a vector of ``lanes`` doubles
(GCC/Clang vector extensions), so arithmetic runs in SIMD registers, and the operations without a
vector form (libm functions, comparisons, ``if_else``) run lane by lane. Each lane performs exactly
the scalar operations of CasADi's generated C, so its results are bit for bit those of that code
(compiled without fused multiply-adds: ``-ffp-contract=off`` where the target has them).

The generated function has the signature ``void name(const double* const* arg, double* const* res)``:
``arg[i * lanes + l]`` is input i of lane l and ``res[j * lanes + l]`` output j of lane l (every
pointer valid). Every output is stored after the last input is read, so an output may be written
straight into the buffer an input came from; ``placement`` scatters output j's entries to chosen
offsets of ``res[j]`` (for instance the fields of a row that a function updates).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import casadi as ca

__all__ = ["lane_function", "LANE_HEADER"]

LANE_HEADER = "#include <math.h>\n"
"""What the generated code needs included."""

_VECTOR_BINARY = {ca.OP_ADD: "({a}+{b})", ca.OP_SUB: "({a}-{b})", ca.OP_MUL: "({a}*{b})", ca.OP_DIV: "({a}/{b})"}
_VECTOR_UNARY = {ca.OP_NEG: "(-{a})", ca.OP_SQ: "({a}*{a})", ca.OP_TWICE: "(2.*{a})", ca.OP_INV: "(1./{a})",
                 ca.OP_ASSIGN: "{a}"}
_LANE_UNARY = {ca.OP_SIN: "sin({a})", ca.OP_COS: "cos({a})", ca.OP_TAN: "tan({a})", ca.OP_TANH: "tanh({a})",
               ca.OP_SINH: "sinh({a})", ca.OP_COSH: "cosh({a})", ca.OP_ASIN: "asin({a})", ca.OP_ACOS: "acos({a})",
               ca.OP_ATAN: "atan({a})", ca.OP_EXP: "exp({a})", ca.OP_EXPM1: "expm1({a})", ca.OP_LOG: "log({a})",
               ca.OP_LOG1P: "log1p({a})", ca.OP_SQRT: "sqrt({a})", ca.OP_FABS: "fabs({a})", ca.OP_FLOOR: "floor({a})",
               ca.OP_CEIL: "ceil({a})", ca.OP_ERF: "erf({a})", ca.OP_NOT: "(double)(!{a})",
               ca.OP_SIGN: "({a}<0 ? -1. : {a}>0 ? 1. : {a})"}
# fmax/fmin inline, as the C library's on x86-64 (maxsd/minsd after the NaN tests: of two zeros, the second)
_LANE_BINARY = {ca.OP_ATAN2: "atan2({a},{b})", ca.OP_FMAX: "(({a}>{b} || {b}!={b}) ? {a} : {b})",
                ca.OP_FMIN: "(({a}<{b} || {b}!={b}) ? {a} : {b})",
                ca.OP_POW: "pow({a},{b})", ca.OP_FMOD: "fmod({a},{b})", ca.OP_COPYSIGN: "copysign({a},{b})",
                ca.OP_HYPOT: "hypot({a},{b})", ca.OP_LT: "(double)({a}<{b})", ca.OP_LE: "(double)({a}<={b})",
                ca.OP_EQ: "(double)({a}=={b})", ca.OP_NE: "(double)({a}!={b})", ca.OP_AND: "(double)({a}&&{b})",
                ca.OP_OR: "(double)({a}||{b})", ca.OP_IF_ELSE_ZERO: "({a}?{b}:0.)"}


def _literal(value: float) -> str:
    if math.isnan(value):
        return "NAN"
    if math.isinf(value):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    return f"({float(value).hex()})"


def lane_function(f: ca.Function, name: str, lanes: int,
                  placement: Sequence[Sequence[int] | None] | None = None) -> str:
    """C source of ``static void name(...)`` evaluating the SX function ``f`` (dense inputs and outputs)
    on ``lanes`` (1, 2, 4 or 8) inputs at once (module doc); ``placement[j][k]``: the offset in
    ``res[j]`` of output j's entry k (default k). Raises ``ValueError`` for an operation it does not
    know."""
    if not isinstance(f, ca.Function) or not f.is_a("SXFunction"):
        raise ValueError(f"{name}: an SX function is needed")
    if lanes not in (1, 2, 4, 8):
        raise ValueError(f"lanes must be 1, 2, 4 or 8, got {lanes}")
    placement = list(placement or [])
    placement += [None] * (f.n_out() - len(placement))
    for j, where in enumerate(placement):
        if where is not None and len(where) != f.nnz_out(j):
            raise ValueError(f"{name}: output {j} has {f.nnz_out(j)} entries, placement {len(where)}")
    vec = lanes > 1
    vtype = f"v{lanes}d_{name}"

    def lanewise(template: str, *ops: str) -> str:
        if not vec:
            return template.format(**dict(zip("ab", ops)))
        parts = [template.format(**{k: f"{v}[{lane}]" for k, v in zip("ab", ops)}) for lane in range(lanes)]
        return f"(({vtype}){{{', '.join(parts)}}})"

    lines, stores = [], []
    ctype = vtype if vec else "double"
    for k in range(f.n_instructions()):
        op, inp, out = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_OUTPUT:  # kept in its own variable, stored at the end
            j, nz = out
            o = f"o{len(stores)}"
            lines.append(f"  const {ctype} {o} = w{inp[0]};")
            at = nz if placement[j] is None else placement[j][nz]
            if vec:
                stores += [f"  res[{j * lanes + lane}][{at}] = {o}[{lane}];" for lane in range(lanes)]
            else:
                stores.append(f"  res[{j}][{at}] = {o};")
            continue
        if op == ca.OP_INPUT:
            i, nz = inp
            rhs = (f"(({vtype}){{{', '.join(f'arg[{i * lanes + lane}][{nz}]' for lane in range(lanes))}}})" if vec
                   else f"arg[{i}][{nz}]")
        elif op == ca.OP_CONST:
            c = _literal(f.instruction_constant(k))
            rhs = f"(({vtype}){{{', '.join([c] * lanes)}}})" if vec else c
        elif op in _VECTOR_BINARY:
            rhs = _VECTOR_BINARY[op].format(a=f"w{inp[0]}", b=f"w{inp[1]}")
        elif op in _VECTOR_UNARY:
            rhs = _VECTOR_UNARY[op].format(a=f"w{inp[0]}")
        elif op in _LANE_UNARY:
            rhs = lanewise(_LANE_UNARY[op], f"w{inp[0]}")
        elif op in _LANE_BINARY:
            rhs = lanewise(_LANE_BINARY[op], f"w{inp[0]}", f"w{inp[1]}")
        else:
            raise ValueError(f"{name}: operation {op} has no lane form")
        lines.append(f"  w{out[0]} = {rhs};")
    declare = ", ".join(f"w{k}" for k in range(max(1, f.sz_w())))
    head = f"typedef double {vtype} __attribute__((vector_size({8 * lanes})));\n" if vec else ""
    return (f"{head}static void {name}(const double* const* arg, double* const* res) {{\n"
            f"  {ctype} {declare};\n" + "\n".join(lines + stores) + "\n}\n")
