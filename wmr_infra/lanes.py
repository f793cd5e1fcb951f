"""Lane-parallel C of CasADi SX functions: one call evaluates the same function at L points.

CasADi generates scalar C for an SX function: one local ``casadi_real`` per work variable, one
statement per operation. :func:`lane_function` rewrites that generated body with GCC/Clang vector
types (``vector_size``): every work variable holds L values, arithmetic statements (``+ − × ÷``,
negation, squares, constants) become one vector operation, and every other statement (a call such as
``sin``, a comparison, a conditional) runs once per lane as the very expression CasADi printed. Each
lane therefore does the same IEEE operations in the same order as the scalar code, and gives the same
bits (built without fused multiply-adds, :data:`LANE_FLAGS`).

The compiled simulator steps robots several at a time this way (the robots' RK4 sub-steps are pure
arithmetic; each lane has its own sub-step length and count).
"""

from __future__ import annotations

import re

import casadi as ca

__all__ = ["LANE_CLONES", "LANE_FLAGS", "lane_type", "lane_function"]

LANE_FLAGS: tuple[tuple[str, ...], ...] = (("-O2", "-fopenmp", "-ffp-contract=off"),
                                           ("-O2", "-Wno-unknown-pragmas", "-ffp-contract=off"))
"""Flags of libraries with lane code: no fused multiply-adds (lanes and scalar code give the same
bits), with OpenMP where the compiler has it."""

LANE_CLONES = ('#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)\n'
               '__attribute__((target_clones("avx2", "default")))\n'
               '#endif')
"""C to put before a function that runs lane code: GCC builds it twice, for AVX2 (four doubles to a
register) and for the baseline (two), and the loader picks the one the CPU runs."""

_NUM = r"-?(?:\d+\.?\d*|\.\d+)(?:e[-+]?\d+)?"
_VAR = r"a\d+"
_OPERAND = rf"(?:{_VAR}|{_NUM})"
_DECLARATION = re.compile(r"^casadi_real ((?:a\d+, )*a\d+);$")
_INPUT = re.compile(rf"^({_VAR})=arg\[(\d+)\]\? arg\[\2\]\[(\d+)\] : 0;$")
_OUTPUT = re.compile(rf"^if \(res\[(\d+)\]!=0\) res\[\1\]\[(\d+)\]=({_VAR});$")
_ASSIGN = re.compile(rf"^({_VAR})=(.+);$")
_CONSTANT = re.compile(rf"^{_NUM}$")
_ARITHMETIC = re.compile(rf"^\((?:-{_VAR}|{_OPERAND}[-+*/]{_OPERAND})\)$")
_SQUARE = re.compile(rf"^casadi_sq\(({_VAR})\)$")
_VARIABLE = re.compile(rf"\b({_VAR})\b")


def lane_type(lanes: int) -> str:
    """Name of the C vector type of ``lanes`` doubles (declared by :func:`lane_function`'s code)."""
    return f"wmr_lanes{int(lanes)}"


def _body(source: str, name: str) -> list[str]:
    """The statements of the generated C function of CasADi function ``name`` in ``source``."""
    head = re.search(rf"^/\* {re.escape(name)}:\(.*\*/\n(?:static )?int (casadi_f\d+)\(", source, re.MULTILINE)
    if head is None:
        raise ValueError(f"no generated function {name!r} in the source")
    start = source.index("{", head.end()) + 1
    end = source.index("\n}\n", start)
    return [line.strip() for line in source[start:end].splitlines() if line.strip()]


def lane_function(fn: ca.Function, source: str, lanes: int = 4) -> str:
    """C of ``static inline void {name}_lanes(const V* const* arg, V* const* res)``: the SX function
    ``fn`` (named ``name``) at ``lanes`` points at once, ``V`` = :func:`lane_type` (its typedef is
    part of the code). ``arg[i][k]`` / ``res[i][k]``: nonzero k of input / output i, one lane per
    point. ``source``: a CasADi ``CodeGenerator`` dump that contains ``fn`` (its helper functions
    are used; the code must follow it in the same file).

    Raises ``ValueError`` for a function that is not an SX function or whose generated code has a
    statement of another form (the caller then keeps the scalar code).
    """
    if not fn.is_a("SXFunction"):
        raise ValueError(f"{fn.name()} is not an SX function")
    if lanes < 2:
        raise ValueError(f"lanes must be at least 2, got {lanes}")
    vec = lane_type(lanes)
    out = [f"#ifndef WMR_LANES{lanes}",
           f"#define WMR_LANES{lanes}",
           f"typedef double {vec} __attribute__((vector_size({8 * lanes})));",
           "#endif",
           "#if defined(__GNUC__)",  # inlined into its caller, compiled for the caller's target
           "__attribute__((always_inline))",
           "#endif",
           f"static inline void {fn.name()}_lanes(const {vec}* const* arg, {vec}* const* res) {{"]
    for line in _body(source, fn.name()):
        if line == "return 0;":
            continue
        if m := _DECLARATION.match(line):
            out.append(f"  {vec} {m[1]};")
        elif m := _INPUT.match(line):
            out.append(f"  {m[1]}=arg[{m[2]}][{m[3]}];")
        elif m := _OUTPUT.match(line):
            out.append(f"  res[{m[1]}][{m[2]}]={m[3]};")
        elif m := _ASSIGN.match(line):
            target, expr = m[1], m[2]
            if _CONSTANT.match(expr):
                out.append(f"  {target}=({vec}){{{', '.join([expr] * lanes)}}};")
            elif _ARITHMETIC.match(expr):
                out.append(f"  {target}={expr};")
            elif sq := _SQUARE.match(expr):
                out.append(f"  {target}=({sq[1]}*{sq[1]});")
            else:
                lane = _VARIABLE.sub(r"\1[l]", expr)
                out.append(f"  for (int l = 0; l < {lanes}; ++l) {target}[l]={lane};")
        else:
            raise ValueError(f"{fn.name()}: generated statement of an unsupported form: {line!r}")
    out.append("}")
    return "\n".join(out) + "\n"
