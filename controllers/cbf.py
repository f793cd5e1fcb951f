"""Discrete-time control barrier functions (Eq. 47–48, the tracking layer's DTCBF) and the pieces of
the safety constraints of the ``corrected`` profile.

Every function builds CasADi expressions (SX or MX) from its arguments.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from formation_env._deprecation import renamed_keywords
from formation_env.layout import NEARBY

__all__ = ["barrier", "dtcbf_chain", "dtcbf_path", "arc_positions", "pair_condition", "pair_slots",
           "slot_condition", "set_nearby", "sinc", "PAIR_SLOT", "EMPTY_SLOT", "BRAKING_DECELERATION"]

def barrier(p: Any, obstacles: Any, j: int, t: Any = 0.0) -> Any:
    """h(p) = ‖p − c_j(t)‖ − d_safe,j for obstacle column j of ``obstacles``: 3 × m rows ``x, y, d_safe``
    (static, c_j(t) = c_j), or 5 × m rows ``x, y, d_safe, ẋ, ẏ`` (moving at constant velocity over the
    prediction, c_j(t) = c_j + t·ċ_j, ``t`` [s] after the parameters were measured)."""
    centre = obstacles[:2, j]
    if obstacles.shape[0] == 5 and not (isinstance(t, (int, float)) and t == 0):
        centre = centre + t * obstacles[3:5, j]
    return ca.norm_2(p - centre) - obstacles[2, j]


def dtcbf_path(points: list[Any], obstacles: Any, m: int, gamma: Any, times: list[Any] | None = None) -> list[Any]:
    """DTCBF conditions ``h(P_s) − (1 − γ) h(P_{s−1})`` (required ≥ 0) along the points P_0 … P_S,
    for s = 1 … S and each of the m obstacles, ordered by point, then obstacle; ``times`` [s] of the
    points place moving obstacles (5-row ``obstacles``, :func:`barrier`), default all 0."""
    times = [0.0] * len(points) if times is None else times
    prev = [barrier(points[0], obstacles, j, times[0]) for j in range(m)]
    out = []
    for p_s, t_s in zip(points[1:], times[1:]):
        for j in range(m):
            h_s = barrier(p_s, obstacles, j, t_s)
            out.append(h_s - (1.0 - gamma) * prev[j])
            prev[j] = h_s
    return out


def dtcbf_chain(start: Any, end: Any, obstacles: Any, m: int, substeps: int, gamma: Any, t0: float = 0.0,
                duration: float = 0.0) -> list[Any]:
    """DTCBF conditions along the straight segment start → end in ``substeps`` equal sub-steps
    (:func:`dtcbf_path` of P_s = start + (s / substeps)(end − start), at times t0 + (s / substeps)·duration
    [s] for moving obstacles)."""
    points = [start] + [start + (s / substeps) * (end - start) for s in range(1, substeps + 1)]
    return dtcbf_path(points, obstacles, m, gamma, [t0 + (s / substeps) * duration for s in range(substeps + 1)])


def sinc(x: Any) -> Any:
    """sin(x)/x, smooth through 0 (its Taylor series near 0)."""
    return ca.if_else(x * x < 1e-6, 1.0 - x * x / 6.0 + x ** 4 / 120.0, ca.sin(x) / x)


@renamed_keywords(offset="lookahead")
def arc_positions(position: Any, theta: Any, velocity: Any, lookahead: float, dt: float, substeps: int) -> list[Any]:
    """Exact positions of point C of an offset-point unicycle (Eq. 28) at s·dt/substeps, s = 1 … substeps,
    when it is driven over dt with the commands that give point C the world velocity ``velocity`` at
    heading ``theta``: ``v = cos θ ẋ + sin θ ẏ``, ``ω = (−sin θ ẋ + cos θ ẏ)/lookahead``, held.

    The axle centre moves on a circular arc; point C is ``lookahead`` ahead of it.
    """
    c, s = ca.cos(theta), ca.sin(theta)
    v = c * velocity[0] + s * velocity[1]
    w = (-s * velocity[0] + c * velocity[1]) / lookahead
    axle = position - lookahead * ca.vertcat(c, s)
    out = []
    for k in range(1, substeps + 1):
        t = k * dt / substeps
        half = 0.5 * w * t
        chord = v * t * sinc(half)  # ∫ v (cos, sin)(θ + ω τ) dτ over [0, t], as a chord
        out.append(axle + chord * ca.vertcat(ca.cos(theta + half), ca.sin(theta + half))
                   + lookahead * ca.vertcat(ca.cos(theta + 2.0 * half), ca.sin(theta + 2.0 * half)))
    return out


def pair_condition(position: Any, end: Any, other: Any, distance: float, gamma: Any, reference: Any = 0.0) -> Any:
    """Robot i's half of the discrete-time barrier between two robots (required ≥ 0):
    ``[2 (p_i − p_j)·(p_i⁺ − p_i − c) + (γ/2)(‖p_i − p_j‖² − d²)] / (2‖p_i − p_j‖)`` (the division, by a
    constant of the step, only scales the condition to metres).

    With h = ‖p_i − p_j‖² − d², the identity ``h⁺ = h + 2Δ·(δ_i − δ_j) + ‖δ_i − δ_j‖²`` (Δ = p_i − p_j,
    δ the displacements over the step, along any paths) shows that when both robots keep their halves
    with the same reference displacement c (it cancels in the sum), ``h⁺ ≥ (1 − γ) h``: the pair never
    comes closer than d at a step, whatever the other robot does within its half. Both robots compute
    c from what they both sense, their two velocities (:func:`pair_slots`), so that two robots moving
    together are not slowed. A robot that moves by c always keeps its half while h ≥ 0.
    """
    delta = position - other
    norm2 = ca.sumsqr(delta)
    return ((2.0 * ca.dot(delta, end - position - reference) + 0.5 * gamma * (norm2 - distance ** 2))
            / (2.0 * ca.sqrt(norm2 + 1e-12)))


PAIR_SLOT = 7
"""Parameters of one nearby-robot slot: ``[mask, p_j − p_i (2), c (2), c_stop (2)]`` (:func:`pair_slots`)."""
EMPTY_SLOT = (0.0, 1e2, 0.0, 0.0, 0.0, 0.0, 0.0)
"""The parameters of an empty nearby-robot slot: masked, and placed far away so that nothing it
enters is near a singularity."""
_SLACK = 1e2
"""What a masked slot adds to its barrier condition [m]: far more than any displacement in a step, so
the condition is inactive, but its gradient is not zero (a zero row would make the QP degenerate)."""
BRAKING_DECELERATION = 2.0
"""Deceleration [m/s²] of the common stopping reference of two robots (any value both use is exact)."""


def _stop(v: np.ndarray) -> np.ndarray:
    return v * np.linalg.norm(v, axis=-1, keepdims=True) / (2.0 * BRAKING_DECELERATION)


def _common(a: np.ndarray, b: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The motion (R, 2) two robots share, from theirs ``a``, ``b`` (R, 2) and the unit line ``n`` (R, 2)
    between them: across the line their mean; along it the smaller of the two when both go the same
    way (a convoy), else none (neither may push the other). Symmetric in the two robots."""
    pa, pb = (a * n).sum(axis=1), (b * n).sum(axis=1)
    along = np.where(pa * pb > 0, np.sign(pa) * np.minimum(np.abs(pa), np.abs(pb)), 0.0)
    mean = 0.5 * (a + b)
    return along[:, None] * n + mean - (mean * n).sum(axis=1)[:, None] * n


def pair_slots(slots: np.ndarray, velocity: np.ndarray, dt: float) -> np.ndarray:
    """Nearby-robot parameters (R, :data:`PAIR_SLOT`) from the observation's slots (R, 5: mask,
    p_j − p_i, ṗ_j − ṗ_i) and the robot's own velocity ṗ_i (2,) [m/s]: the reference displacements both
    robots of a pair compute alike (:func:`_common` of their velocities over dt for the step, of their
    stopping displacements ``ṗ‖ṗ‖/(2a)`` for where braking stops them)."""
    slots = np.asarray(slots, dtype=float)
    own = np.broadcast_to(np.asarray(velocity, dtype=float), (len(slots), 2))
    other = own + slots[:, NEARBY["relative_velocity"]]
    rel = slots[:, NEARBY["relative_position"]]
    n = -rel / np.maximum(np.linalg.norm(rel, axis=1, keepdims=True), 1e-9)
    out = np.empty((len(slots), PAIR_SLOT))
    out[:, 0] = slots[:, NEARBY.index("mask")]
    out[:, 1:3] = rel
    out[:, 3:5] = dt * _common(own, other, n)
    out[:, 5:7] = _common(_stop(own), _stop(other), n)
    return out


def slot_condition(position: Any, end: Any, slot: Any, distance: float, gamma: Any, stop: bool = False) -> Any:
    """:func:`pair_condition` for a nearby-robot slot (:data:`PAIR_SLOT` parameters): with the step's
    reference c, or with ``stop`` the stopping reference; made inactive (``+`` a large constant) when
    the slot's mask is 0."""
    reference = slot[5:7] if stop else slot[3:5]
    return (pair_condition(position, end, position + slot[1:3], distance, gamma, reference)
            + (1.0 - slot[0]) * _SLACK)


def set_nearby(out: np.ndarray, rows: np.ndarray | None) -> None:
    """Write nearby-robot rows (R, :data:`PAIR_SLOT`) into the parameter view ``out``; rows with mask
    ≤ 0, and every row when ``rows`` is None, become :data:`EMPTY_SLOT`."""
    if rows is None:
        out[:] = EMPTY_SLOT
        return
    out[:] = rows
    empty = out[:, 0] <= 0
    if empty.any():
        out[empty] = EMPTY_SLOT
