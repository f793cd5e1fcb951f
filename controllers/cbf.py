"""Discrete-time control barrier functions (Eq. 47–48, the tracking layer's DTCBF) and the pieces of
the safety constraints of the ``corrected`` profile.

Every function builds CasADi expressions (SX or MX) from its arguments.
"""

from __future__ import annotations

import ctypes
import functools
from typing import Any

import casadi as ca
import numpy as np

from formation_env._deprecation import renamed_keywords
from formation_env.layout import NEARBY

__all__ = ["barrier", "dtcbf_chain", "dtcbf_path", "arc_positions", "pair_condition", "pair_slots",
           "slot_condition", "set_nearby", "sinc", "TeamPairSlots", "PAIR_SLOT", "EMPTY_SLOT",
           "BRAKING_DECELERATION"]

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
_EMPTY_ROW = np.array(EMPTY_SLOT)
_SLACK = 1e2
"""What a masked slot adds to its barrier condition [m]: far more than any displacement in a step, so
the condition is inactive, but its gradient is not zero (a zero row would make the QP degenerate)."""
BRAKING_DECELERATION = 2.0
"""Deceleration [m/s²] of the common stopping reference of two robots (any value both use is exact)."""


def _stop(vx: np.ndarray, vy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stopping displacement ṗ‖ṗ‖/(2a) of velocities (vx, vy) (R,) each."""
    speed = np.sqrt(vx * vx + vy * vy)
    return vx * speed / (2.0 * BRAKING_DECELERATION), vy * speed / (2.0 * BRAKING_DECELERATION)


def _common(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, nx: np.ndarray,
            ny: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The motion (x, y components, (R,) each) two robots share, from theirs ``a``, ``b`` and the unit
    line ``n`` between them: across the line their mean; along it the smaller of the two when both go
    the same way (a convoy), else none (neither may push the other). Symmetric in the two robots.
    (Per component: on small teams a numpy call costs more than its arithmetic.)"""
    pa, pb = ax * nx + ay * ny, bx * nx + by * ny
    along = np.where(pa * pb > 0, np.sign(pa) * np.minimum(np.abs(pa), np.abs(pb)), 0.0)
    mx, my = 0.5 * (ax + bx), 0.5 * (ay + by)
    across = mx * nx + my * ny
    return along * nx + mx - across * nx, along * ny + my - across * ny


_MASK, _REL, _REL_V = NEARBY.index("mask"), NEARBY["relative_position"].start, NEARBY["relative_velocity"].start


_PAIR_SOURCE = r"""
#include <math.h>

/* _common: the motion two robots share (a, b their motions, n the unit line between them) */
static void common(double ax, double ay, double bx, double by, double nx, double ny, double* cx, double* cy) {
  const double pa = ax * nx + ay * ny, pb = bx * nx + by * ny;
  double along = 0.0;
  if (pa * pb > 0) {
    const double lo = fabs(pa) < fabs(pb) ? fabs(pa) : fabs(pb);
    along = (pa > 0 ? 1.0 : -1.0) * lo;
  }
  const double mx = 0.5 * (ax + bx), my = 0.5 * (ay + by);
  const double across = mx * nx + my * ny;
  *cx = along * nx + mx - across * nx;
  *cy = along * ny + my - across * ny;
}

/* one slot s (mask, p_j - p_i, relative velocity at the given columns) of a robot with velocity (ox, oy)
   into out[7]; brake = 2 a */
static void pair_row(const double* s, double ox, double oy, double dt, double brake, long long mask, long long rel,
                     long long rel_v, double* o) {
  const double vx = ox + s[rel_v], vy = oy + s[rel_v + 1];
  const double rx = s[rel], ry = s[rel + 1];
  double dist = sqrt(rx * rx + ry * ry);
  if (dist < 1e-9) dist = 1e-9;
  const double nx = -rx / dist, ny = -ry / dist;
  o[0] = s[mask]; o[1] = rx; o[2] = ry;
  double cx, cy;
  common(ox, oy, vx, vy, nx, ny, &cx, &cy);
  o[3] = dt * cx; o[4] = dt * cy;
  const double so = sqrt(ox * ox + oy * oy), sv = sqrt(vx * vx + vy * vy);
  common(ox * so / brake, oy * so / brake, vx * sv / brake, vy * sv / brake, nx, ny, &o[5], &o[6]);
}

/* pair_slots over r rows: slots [r, 5], velocity [r, 2] (stride 0: one velocity for every row), out [r, 7] */
void pair_slots(long long r, const double* slots, const double* velocity, long long stride, double dt,
                double brake, long long mask, long long rel, long long rel_v, double* out) {
  for (long long i = 0; i < r; ++i) {
    const double* v = velocity + stride * i;
    pair_row(slots + 5 * i, v[0], v[1], dt, brake, mask, rel, rel_v, out + 7 * i);
  }
}

/* The nearby_barriers of k robots from their observations obs [k, size]: each robot's point-C velocity
   from its heading (cos, sin), (v, w) and look-ahead D [k], then pair_slots of its R slots (5 columns each
   from column first) into out [k, R, 7]. col = (cos, sin, v, w, first). */
void team_pair_slots(long long k, long long R, const double* obs, long long size, const long long* col,
                     const double* lookahead, double dt, double brake, long long mask, long long rel,
                     long long rel_v, double* out) {
  for (long long i = 0; i < k; ++i) {
    const double* o = obs + size * i;
    const double c = o[col[0]], s = o[col[1]], v = o[col[2]], w = o[col[3]], d = lookahead[i];
    const double ox = v * c - d * w * s, oy = v * s + d * w * c;
    for (long long j = 0; j < R; ++j)
      pair_row(o + col[4] + 5 * j, ox, oy, dt, brake, mask, rel, rel_v, out + 7 * (i * R + j));
  }
}
"""


@functools.lru_cache(maxsize=1)
def _compiled_pair_slots() -> tuple[Any, Any] | None:
    """The C ``pair_slots`` and ``team_pair_slots`` (once per process), or None when no C compiler
    works (numpy then)."""
    from wmr_infra.native import load_exact

    p, i64, dbl = ctypes.c_void_p, ctypes.c_longlong, ctypes.c_double
    return load_exact(_PAIR_SOURCE, "pair_slots",
                      [("pair_slots", None, [i64, p, p, i64, dbl, dbl, i64, i64, i64, p]),
                       ("team_pair_slots", None, [i64, i64, p, i64, p, p, dbl, dbl, i64, i64, i64, p])],
                      "the nearby-robot slots")


def pair_slots(slots: np.ndarray, velocity: np.ndarray, dt: float, native: bool = True) -> np.ndarray:
    """Nearby-robot parameters (R, :data:`PAIR_SLOT`) from the observation's slots (R, 5: mask,
    p_j − p_i, ṗ_j − ṗ_i) and the robot's own velocity ṗ_i (2,) or each slot's (R, 2) [m/s]: the
    reference displacements both robots of a pair compute alike (:func:`_common` of their velocities
    over dt for the step, of their stopping displacements ``ṗ‖ṗ‖/(2a)`` for where braking stops them).

    ``native``: by one compiled loop where a C compiler works (the numpy operations' numbers, bit for
    bit: tested), else with numpy."""
    slots = np.ascontiguousarray(slots, dtype=float)
    vel = np.asarray(velocity, dtype=float)
    compiled = _compiled_pair_slots() if native and slots.ndim == 2 and slots.shape[1] == 5 else None
    fn = None if compiled is None else compiled[0]
    if fn is not None and vel.shape in ((2,), (len(slots), 2)):
        vel = np.ascontiguousarray(vel)
        out = np.empty((len(slots), PAIR_SLOT))
        fn(len(slots), slots.ctypes.data, vel.ctypes.data, 0 if vel.ndim == 1 else 2, float(dt),
           2.0 * BRAKING_DECELERATION, _MASK, _REL, _REL_V, out.ctypes.data)
        return out
    own = np.broadcast_to(vel, (len(slots), 2))
    ox, oy = own[:, 0], own[:, 1]
    vx, vy = ox + slots[:, _REL_V], oy + slots[:, _REL_V + 1]  # the other robot's velocity
    rx, ry = slots[:, _REL], slots[:, _REL + 1]
    dist = np.maximum(np.sqrt(rx * rx + ry * ry), 1e-9)
    nx, ny = -rx / dist, -ry / dist
    out = np.empty((len(slots), PAIR_SLOT))
    out[:, 0] = slots[:, _MASK]
    out[:, 1], out[:, 2] = rx, ry
    cx, cy = _common(ox, oy, vx, vy, nx, ny)
    out[:, 3], out[:, 4] = dt * cx, dt * cy
    out[:, 5], out[:, 6] = _common(*_stop(ox, oy), *_stop(vx, vy), nx, ny)
    return out


class TeamPairSlots:
    """:func:`pair_slots` of a whole team from its observations, on buffers bound once: each robot's
    point-C velocity from its observed heading, (v, ω) and look-ahead, then its slots (one compiled call
    per step; the numbers of the per-robot numpy velocities and :func:`pair_slots`, bit for bit).

    Parameters
    ----------
    lookahead : (k,) look-ahead D of each robot [m]
    size : observation length
    columns : column of cos θ, sin θ, v, ω and of the first nearby slot (slots of 5 columns follow)
    slots : nearby slots R per observation
    dt : control step [s]

    ``available``: False where no C compiler works (the caller then keeps its numpy path).
    """

    def __init__(self, lookahead: np.ndarray, size: int, columns: tuple[int, int, int, int, int], slots: int,
                 dt: float) -> None:
        compiled = _compiled_pair_slots()
        self.available = compiled is not None
        k = len(lookahead)
        self.obs = np.zeros((k, size))
        self.out = np.empty((k, slots, PAIR_SLOT))
        self._keep = (np.ascontiguousarray(lookahead, dtype=float), np.array(columns, dtype=np.int64))
        if self.available:
            c = ctypes
            self._call = (compiled[1], c.c_longlong(k), c.c_longlong(slots), c.c_void_p(self.obs.ctypes.data),
                          c.c_longlong(size), c.c_void_p(self._keep[1].ctypes.data),
                          c.c_void_p(self._keep[0].ctypes.data), c.c_double(dt),
                          c.c_double(2.0 * BRAKING_DECELERATION), c.c_longlong(_MASK), c.c_longlong(_REL),
                          c.c_longlong(_REL_V), c.c_void_p(self.out.ctypes.data))

    def __call__(self, observations: Any) -> np.ndarray:
        """The team's slot parameters (k, R, :data:`PAIR_SLOT`) from its observations (k, size): a new array."""
        self.obs[...] = observations
        self.compute()
        return self.out.copy()

    def compute(self) -> None:
        """The slot parameters of the observations in :attr:`obs` (k, size), into :attr:`out`."""
        fn, *args = self._call
        fn(*args)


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
        out[:] = _EMPTY_ROW
        return
    out[:] = rows
    for j, mask in enumerate(out[:, 0].tolist()):  # (a few slots: cheaper than a boolean index)
        if mask <= 0:
            out[j] = _EMPTY_ROW
