"""DLPC's per-robot maths, written once for the torch learner and for the compiled sweep.

Every function takes its operations (:data:`~baselines.dlpc.terms.TORCH` or
:data:`~baselines.dlpc.terms.CASADI`) where it needs more than arithmetic, and works on components:
a vector is a sequence of its entries, a block a sequence of rows. An entry is a CasADi SX scalar in
the compiled sweep (:mod:`~baselines.dlpc.kernel`, one robot) and a torch tensor in the learner
(:mod:`~baselines.dlpc.learner`: shape [n], one value per robot, or any shapes that broadcast, such
as [n,K] over the neighbour slots); a plain 0 stands for an entry that is zero for every robot. Sums
over the K neighbour slots and the M obstacle slots are the callers' (a batched reduction in torch,
an unrolled loop in SX).

Notation of :mod:`~baselines.dlpc.learner`: state x = (p_x, p_y, θ, v) of point C, input u = (a, ω),
error e (4, body frame), g_i = Σ_j a_ij + b_i, w_i the heading/speed weight, and
R(θ) = [[cos θ, sin θ], [−sin θ, cos θ]] the rotation from the world frame into the body frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from . import terms
from .terms import Ops

__all__ = ["OBSTACLE_PARAMS", "TWO_PI", "body_frame", "wrap_angle", "world_frame", "model_step", "local_error",
           "einv_top",
           "error_space_blocks", "t2v", "top_tv", "tail_rows_tv", "norm_bound", "obstacle_slot", "input_barrier"]

Vec = Sequence[Any]
Rows = Sequence[Sequence[Any]]

TWO_PI = 2.0 * math.pi

OBSTACLE_PARAMS = ("force_radius", "force_margin", "barrier_mu", "barrier_margin", "barrier_range",
                   "barrier_quad_margin")
"""The hyperparameters (:class:`~baselines.dlpc.config.DLPCConfig` fields) that :func:`obstacle_slot` reads."""


def body_frame(c: Any, s: Any, v: Vec) -> list:
    """R(θ)v: a world-frame 2-vector ``v`` in the body frame, from c = cos θ, s = sin θ."""
    return [c * v[0] + s * v[1], -s * v[0] + c * v[1]]


def world_frame(c: Any, s: Any, v: Vec) -> list:
    """R(θ)ᵀv: a body-frame 2-vector ``v`` in the world frame, from c = cos θ, s = sin θ."""
    return [c * v[0] - s * v[1], s * v[0] + c * v[1]]


def model_step(x: Vec, u: Vec, dt: Any, lookahead: Any, ops: Ops) -> list:
    """x⁺ (4) after one Euler step of ``dt`` [s] from x (4) with input u (2), point C ``lookahead`` [m]
    ahead of the axle: v⁺ = v + dt·a, p⁺ = p + dt·(v⁺cosθ − Dω sinθ, v⁺sinθ + Dω cosθ), θ⁺ = θ + dt·ω."""
    v1 = x[3] + dt * u[0]
    c, s = ops.cos(x[2]), ops.sin(x[2])
    return [x[0] + dt * (v1 * c - lookahead * u[1] * s), x[1] + dt * (v1 * s + lookahead * u[1] * c),
            x[2] + dt * u[1], v1]


def local_error(x: Vec, consensus: Vec, leader: Vec, b: Any, w: Any, delta: Vec, ops: Ops) -> list:
    """e_i (4) from the own state x (4), the neighbour sum Σ_j a_ij (p_j − p_i + d_ij) (2, the caller's),
    the leader estimate (4), the leader gain b_i, the weight w_i and the offset Δ_i (2) [m]:
    e_i = [R(θ_i)(Σ_j … + b_i (p_r + Δ_i − p_i)); w_i wrap(θ_r − θ_i); w_i (v_r − v_i)]."""
    pos = [consensus[k] + b * (leader[k] + delta[k] - x[k]) for k in range(2)]
    dth = leader[2] - x[2]
    return body_frame(ops.cos(x[2]), ops.sin(x[2]), pos) + [w * wrap_angle(dth, ops), w * (leader[3] - x[3])]


def wrap_angle(angle: Any, ops: Ops) -> Any:
    """``angle`` [rad] wrapped into [−π, π): angle − 2π·⌊angle/2π + 1/2⌋ (exactly ``angle`` inside)."""
    return angle - TWO_PI * ops.round_down(angle / TWO_PI + 0.5)


def einv_top(th: Any, e: Vec, g: Any, w: Any, ops: Ops) -> list[list]:
    """Rows 0–1 of (∂e_i/∂x_i)⁻¹ (2×4) at heading ``th`` [rad] and error ``e`` (4), in closed form:
    with ∂e/∂x = [[−gR(θ), h, 0], [0, −w, 0], [0, 0, −w]], h = (e_y, −e_x), they are
    [−R(θ)ᵀ/g, −R(θ)ᵀh/(gw), 0]."""
    c, s = ops.cos(th), ops.sin(th)
    gw = g * w
    return [[-c / g, s / g, -(c * e[1] + s * e[0]) / gw, 0],
            [-s / g, -c / g, (c * e[0] - s * e[1]) / gw, 0]]


def error_space_blocks(x: Vec, u: Vec, e: Vec, en: Vec, thn: Any, g: Any, w: Any, dt: Any, lookahead: Any,
                       ops: Ops) -> tuple[list[list], list[list], list[list]]:
    """Rows 0–1 of A_i (2×4), of B_i (2×2) and of J_i = ∂x_i⁺/∂x_i·(∂e_i/∂x_i)⁻¹ (2×4), in closed form.

    ``x`` (4), ``u`` (2) and ``e`` (4) at the current point, ``en`` (4) and ``thn`` (θ⁺) at the next;
    ``dt`` [s], ``lookahead`` [m]. The heading and speed rows of A are (0, 0, 1, 0), (0, 0, 0, 1), those
    of B (0, −w·dt), (−w·dt, 0) (see :func:`top_tv`, :func:`tail_rows_tv`).
    """
    c, s = ops.cos(x[2]), ops.sin(x[2])
    cn, sn = ops.cos(thn), ops.sin(thn)
    v1 = x[3] + dt * u[0]
    om = u[1]
    J = [list(r) for r in einv_top(x[2], e, g, w, ops)]
    # ∂x⁺/∂x = I + terms in the θ and v columns of the position rows
    a0 = dt * (-v1 * s - lookahead * om * c)
    a1 = dt * (v1 * c - lookahead * om * s)
    J[0][2] = J[0][2] - a0 / w
    J[1][2] = J[1][2] - a1 / w
    J[0][3] = -dt * c / w
    J[1][3] = -dt * s / w
    # rows 0–1 of ∂e⁺/∂x⁺: −g R(θ⁺) on the position, h⁺ = (e_y⁺, −e_x⁺) on θ
    p00, p01, p10, p11 = -g * cn, -g * sn, g * sn, -g * cn
    h0, h1 = en[1], -en[0]
    A = [[p00 * J[0][k] + p01 * J[1][k] for k in range(4)], [p10 * J[0][k] + p11 * J[1][k] for k in range(4)]]
    A[0][2] = A[0][2] - h0 / w
    A[1][2] = A[1][2] - h1 / w
    t2 = dt * dt
    B = [[t2 * (p00 * c + p01 * s), dt * lookahead * (-p00 * s + p01 * c) + dt * h0],
         [t2 * (p10 * c + p11 * s), dt * lookahead * (-p10 * s + p11 * c) + dt * h1]]
    return A, B, J


def t2v(top: Rows, v: Vec) -> list:
    """Mᵀv for a block M of two rows ``top`` and a 2-vector ``v``."""
    return [top[0][k] * v[0] + top[1][k] * v[1] for k in range(len(top[0]))]


def top_tv(top: Rows, lam: Vec, identity_tail: bool) -> list:
    """Mᵀλ (4) for M with position rows ``top`` (2×4) and heading/speed rows (0, 0, 1, 0), (0, 0, 0, 1)
    (``identity_tail``, the A blocks) or zero (the J and coupling blocks); λ (4)."""
    out = t2v(top, lam)
    if identity_tail:
        out[2] = out[2] + lam[2]
        out[3] = out[3] + lam[3]
    return out


def tail_rows_tv(b_top: Rows, lam: Vec, w: Any, dt: Any) -> list:
    """Bᵀλ (2) for B with position rows ``b_top`` (2×2) and heading/speed rows (0, −w·dt), (−w·dt, 0); λ (4)."""
    k = -dt * w
    return [x + y for x, y in zip(t2v(b_top, lam), (k * lam[3], k * lam[2]))]


def norm_bound(top: Rows, identity_tail: bool, ops: Ops) -> Any:
    """√(‖M‖₁‖M‖∞) ≥ ‖M‖₂ (a cheap spectral-norm bound) for M as in :func:`top_tv`."""
    a = [[ops.abs(v) for v in r] for r in top]
    col = [a[0][k] + a[1][k] for k in range(4)]
    rows = [r[0] + r[1] + r[2] + r[3] for r in a]
    row = ops.maximum(rows[0], rows[1])
    c01 = ops.maximum(col[0], col[1])
    c23 = ops.maximum(col[2], col[3])
    if identity_tail:
        c23 = c23 + 1.0
        row = ops.floor(row, 1.0)
    return ops.sqrt(ops.maximum(c01, c23) * row)


def obstacle_slot(dx: Any, dy: Any, radius: Any, mask: Any, p: Mapping[str, Any],
                  ops: Ops) -> tuple[list, Any, list]:
    """One obstacle slot seen from offset (dx, dy) = p_i − c_k [m] to its centre, of safe radius
    ``radius`` [m], ``mask`` 1 on a real slot; ``p`` holds :data:`OBSTACLE_PARAMS`.

    Returns g(d)·(dx, dy) (2; summed over the slots and negated, the force field's world-frame
    ∇B_x), the stage barrier's value and its position gradient (2), all zero beyond
    ``barrier_range`` (see :func:`~baselines.dlpc.terms.force_gain`, :func:`~baselines.dlpc.terms.stage_barrier`).
    """
    d = ops.floor(ops.sqrt(dx * dx + dy * dy), 1e-9)
    g = terms.force_gain(d, p["force_radius"], p["force_margin"], ops)
    active = mask * (d < p["barrier_range"])
    val, der = terms.stage_barrier(d, radius + p["barrier_margin"], p["barrier_quad_margin"], p["barrier_mu"],
                                   p["barrier_range"], ops)
    ga, gr = g * active, der * active / d
    return [dx * ga, dy * ga], val * active, [gr * dx, gr * dy]


def input_barrier(u: Vec, umax: Vec, mu: Any, relax: Any, ops: Ops) -> tuple[Any, list]:
    """Input barrier μ Σ_k b(u_k/umax_k) (:func:`~baselines.dlpc.terms.input_barrier`, quadratic beyond
    the fraction ``relax`` of the bound) and its u-gradient (2); u, umax (2): (a [m/s²], ω [rad/s])."""
    val_sum, grads = 0, []
    for uk, mk in zip(u, umax):
        val, der = terms.input_barrier(uk / mk, relax, ops)
        val_sum = val_sum + val
        grads.append(mu * der / mk)
    return mu * val_sum, grads
