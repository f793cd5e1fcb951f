"""The elementwise safe terms of DLPC, written once for torch tensors and for CasADi SX.

Both the torch learner and the compiled sweep call these with their own operations (:data:`TORCH`
or :data:`CASADI`), so the barrier shapes are defined in one place; :mod:`~baselines.dlpc.maths`
writes the rest of the per-robot maths over the same operations.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import casadi as ca
import torch

__all__ = ["Ops", "TORCH", "CASADI", "force_gain", "stage_barrier", "input_barrier"]


class Ops(NamedTuple):
    """The few elementwise operations that DLPC's maths needs (here and in :mod:`~baselines.dlpc.maths`)."""

    where: Callable[[Any, Any, Any], Any]
    sign: Callable[[Any], Any]
    abs: Callable[[Any], Any]
    log: Callable[[Any], Any]
    log1p: Callable[[Any], Any]
    floor: Callable[[Any, float], Any]  # max(x, lower bound)
    cos: Callable[[Any], Any]
    sin: Callable[[Any], Any]
    round_down: Callable[[Any], Any]  # the largest integer ≤ x
    sqrt: Callable[[Any], Any]
    maximum: Callable[[Any, Any], Any]  # elementwise max of two values of the same kind


TORCH = Ops(where=torch.where, sign=torch.sign, abs=torch.abs, log=torch.log, log1p=torch.log1p,
            floor=torch.clamp_min, cos=torch.cos, sin=torch.sin, round_down=torch.floor, sqrt=torch.sqrt,
            maximum=torch.maximum)
CASADI = Ops(where=ca.if_else, sign=ca.sign, abs=ca.fabs, log=ca.log, log1p=ca.log1p, floor=ca.fmax, cos=ca.cos,
             sin=ca.sin, round_down=ca.floor, sqrt=ca.sqrt, maximum=ca.fmax)


def force_gain(d, rs, margin, ops: Ops):
    """g(d) = 1/(d(d − r_s)) for d ≥ r_s + margin, its tangent line below (the force field's gain)."""
    d0 = rs + margin
    g0 = 1.0 / (d0 * (d0 - rs))
    g0p = -(2 * d0 - rs) / (d0 * (d0 - rs)) ** 2
    far = d >= d0
    return ops.where(far, 1.0 / (d * (ops.where(far, d, d0 + 1.0) - rs)), g0 + g0p * (d - d0))


def stage_barrier(d, o, quad_margin, mu, rng, ops: Ops):
    """Value and d-derivative of μ(−log(d − o) + log rng), extended quadratically below o + quad_margin."""
    q0 = o + quad_margin
    inner = d < q0
    dd = ops.where(inner, q0, d)
    log_rng = math.log(rng) if isinstance(rng, (int, float)) else ops.log(rng)  # (math.log of an SX is nan)
    val = mu * (-ops.log(ops.floor(dd - o, 1e-12)) + log_rng)
    der = -mu / (dd - o)
    der2 = mu / (q0 - o) ** 2
    h = d - q0
    return ops.where(inner, val + der * h + 0.5 * der2 * h * h, val), ops.where(inner, der + der2 * h, der)


def input_barrier(s, s0, ops: Ops):
    """Value and s-derivative of the recentred −log(1 − s²) (s = u/u_max), quadratic beyond |s| = s0."""
    sc = ops.where(ops.abs(s) <= s0, s, ops.sign(s) * s0)
    val = -ops.log1p(-sc * sc)
    der = 2 * sc / (1 - sc * sc)
    der2 = (2 + 2 * s0 * s0) / (1 - s0 * s0) ** 2
    h = s - sc
    return val + der * h + 0.5 * der2 * h * h, der + der2 * h
