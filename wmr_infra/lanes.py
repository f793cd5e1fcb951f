"""Lane-parallel C of CasADi SX functions: one call evaluates the same function at L points.

CasADi generates scalar C for an SX function: one statement per operation. The functions here write
the function's algorithm (its SX instructions) with GCC/Clang vector types (``vector_size``) instead:
every work variable holds L values, arithmetic (``+ − × ÷``, negation, squares, constants) is one
vector operation, and every other operation (a libm call such as ``sin``, a comparison, a
conditional, ``fmax``) runs once per lane as the scalar expression CasADi's code has. Each lane
therefore does the same IEEE operations in the same order as the scalar code, and gives the same
bits (built without fused multiply-adds, :data:`LANE_FLAGS`; ``fmax``/``fmin`` as the C library's
on x86-64). Outputs are stored after the last input is read, so an output may go straight into the
buffer an input came from.

Two layouts: :func:`lane_function` takes vectors (``arg[i][k]``: input i's entry k at all lanes) —
the compiled simulator steps robots several at a time this way; :func:`row_lane_function` takes one
pointer per lane (``arg[i * L + l]``: input i of lane l, e.g. a robot's row) and can scatter outputs
to chosen offsets — DLPC's compiled sweep runs two robots per call this way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import casadi as ca

__all__ = ["LANE_CLONES", "LANE_FLAGS", "LANE_HEADER", "lane_type", "lane_function", "row_lane_function"]

LANE_FLAGS: tuple[tuple[str, ...], ...] = (("-O2", "-fopenmp", "-ffp-contract=off"),
                                           ("-O2", "-Wno-unknown-pragmas", "-ffp-contract=off"))
"""Flags of libraries with lane code: no fused multiply-adds (lanes and scalar code give the same
bits), with OpenMP where the compiler has it."""

LANE_CLONES = ('#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)\n'
               '__attribute__((target_clones("avx2", "default")))\n'
               '#endif')
"""C to put before a function that runs lane code: GCC builds it twice, for AVX2 (four doubles to a
register) and for the baseline (two), and the loader picks the one the CPU runs."""

LANE_HEADER = "#include <math.h>\n"
"""What lane code needs included."""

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


def lane_type(lanes: int) -> str:
    """Name of the C vector type of ``lanes`` doubles (declared by the lane functions' code)."""
    return f"wmr_lanes{int(lanes)}"


def _literal(value: float) -> str:
    if math.isnan(value):
        return "NAN"
    if math.isinf(value):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    return f"({float(value).hex()})"


def _emit(f: ca.Function, name: str, lanes: int, rows: bool, placement: Sequence[Sequence[int] | None] | None,
          head: str, arg_type: str, res_type: str) -> str:
    """The C function ``name`` (see the module doc; ``rows``: one pointer per lane)."""
    if not isinstance(f, ca.Function) or not f.is_a("SXFunction"):
        raise ValueError(f"{name} is not an SX function")
    if lanes not in ((1, 2, 4, 8) if rows else (2, 4, 8)):
        raise ValueError(f"lanes must be {'1, ' if rows else ''}2, 4 or 8, got {lanes}")
    placement = list(placement or [])
    placement += [None] * (f.n_out() - len(placement))
    for j, where in enumerate(placement):
        if where is not None and len(where) != f.nnz_out(j):
            raise ValueError(f"{name}: output {j} has {f.nnz_out(j)} entries, placement {len(where)}")
    vec = lanes > 1
    vtype = lane_type(lanes) if vec else "double"

    def lanewise(template: str, *ops: str) -> str:
        if not vec:
            return template.format(**dict(zip("ab", ops)))
        parts = [template.format(**{k: f"{v}[{lane}]" for k, v in zip("ab", ops)}) for lane in range(lanes)]
        return f"(({vtype}){{{', '.join(parts)}}})"

    lines, stores = [], []
    for k in range(f.n_instructions()):
        op, inp, out = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_OUTPUT:  # kept in its own variable, stored at the end
            j, nz = out
            o = f"o{len(stores)}"
            lines.append(f"  const {vtype} {o} = w{inp[0]};")
            at = nz if placement[j] is None else placement[j][nz]
            if not rows:
                stores.append(f"  res[{j}][{at}] = {o};")
            elif vec:
                stores += [f"  res[{j * lanes + lane}][{at}] = {o}[{lane}];" for lane in range(lanes)]
            else:
                stores.append(f"  res[{j}][{at}] = {o};")
            continue
        if op == ca.OP_INPUT:
            i, nz = inp
            if rows and vec:
                rhs = f"(({vtype}){{{', '.join(f'arg[{i * lanes + lane}][{nz}]' for lane in range(lanes))}}})"
            else:
                rhs = f"arg[{i}][{nz}]"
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
    typedef = (f"#ifndef WMR_LANES{lanes}\n#define WMR_LANES{lanes}\n"
               f"typedef double {vtype} __attribute__((vector_size({8 * lanes})));\n#endif\n") if vec else ""
    return (f"{typedef}{head}void {name}(const {arg_type}* const* arg, {res_type}* const* res) {{\n"
            f"  {vtype} {declare};\n" + "\n".join(lines + stores) + "\n}\n")


def lane_function(fn: ca.Function, lanes: int = 4) -> str:
    """C of ``static inline void {name}_lanes(const V* const* arg, V* const* res)``: the SX function
    ``fn`` (named ``name``) at ``lanes`` (2, 4 or 8) points at once, ``V`` = :func:`lane_type` (its
    typedef is part of the code). ``arg[i][k]`` / ``res[i][k]``: nonzero k of input / output i, one
    lane per point. Raises ``ValueError`` for a function that is not an SX function or has an
    operation without a lane form (the caller then keeps the scalar code)."""
    vec = lane_type(lanes)
    head = ("#if defined(__GNUC__)\n__attribute__((always_inline))\n#endif\n"  # compiled for the caller's target
            "static inline ")
    return _emit(fn, f"{fn.name()}_lanes", lanes, False, None, head, vec, vec)


def row_lane_function(fn: ca.Function, name: str, lanes: int,
                      placement: Sequence[Sequence[int] | None] | None = None) -> str:
    """C of ``static void name(const double* const* arg, double* const* res)``: the SX function ``fn``
    (dense inputs and outputs) at ``lanes`` (1, 2, 4 or 8) points at once, ``arg[i * lanes + l]``
    input i of lane l, ``res[j * lanes + l]`` output j of lane l (every pointer valid);
    ``placement[j][k]``: the offset in ``res[j]`` of output j's entry k (default k). Raises
    ``ValueError`` as :func:`lane_function`."""
    return _emit(fn, name, lanes, True, placement, "static ", "double", "double")
