"""DLPC's observation parsing and output step compiled: :meth:`DLPCController._parse` and the end of
:meth:`DLPCController.act` in the ideal world.

On a small team the numpy parse (some forty array operations of a few entries each) costs more than
the compiled sweep it feeds. Where no communication model and no moving obstacles take part, one C
loop over the robots reads the observation array and writes the sweep's inputs: the measured state
X [n,4], the leader estimate L [n,4] (measured by pinned robots, relayed from the in-neighbours'
previous estimates by the others), the leader's input UL [n,2], Δ_i − Δ_j per model slot d [n,K,2],
Δ_i [n,2], the obstacle and nearby-robot barrier slots [n,M+R,3] with their mask [n,M+R], and the
measured (v, ω); a second one clips the actor's (a, ω) and steps the kinematic speed state. The C
code follows the numpy code operation by operation (tests hold them equal: bit for bit where numpy's
sin, cos and atan2 are the C library's, to round-off where numpy has vectorised ones of its own); the
source is fixed (a team's column offsets and tables are passed in), so one library serves every team.
"""

from __future__ import annotations

import ctypes
import functools
from typing import Any

import numpy as np

from formation_env.layout import LEADER, NEARBY, OBS_NEARBY, OBS_OBSTACLE, OBSTACLE, OWN, ObsLayout
from wmr_infra.native import NUMPY_SUM_C, load_exact

__all__ = ["CompiledParse", "MAX_SLOTS"]


MAX_SLOTS = 8
"""Most model neighbour slots the C code takes (those of the compiled sweep)."""

_HEADER = ("n", "dim", "k_obs", "k_model", "m", "r", "kinematic", "have_prev", "have_speed",
           "own_x", "own_cos", "own_sin", "own_v", "own_om", "own_off",
           "lead_x", "lead_cos", "lead_sin", "lead_vx", "lead_vy", "lead_om",
           "ob", "ob_mask", "ob_x", "ob_safe", "nr", "nr_mask", "nr_x")
"""The integer header's fields, in order (the C enum below)."""

_SOURCE = r"""
#include <math.h>

typedef long long i64;
enum { %(enum)s, H_COUNT };
#define OB_W %(ob_w)d
#define NR_W %(nr_w)d

%(np_sum)s
/* h: header; a: the arrays' addresses, in this order: obs [n, dim]; slot_cols (i64), slot_sign
   [n, 2 k_obs]; pinned [n]; relay_nbr (i64), relay_mask [n, k_model]; prev [n, 3] (the last estimates,
   read when have_prev); speed [n] (in/out: the kinematic speed state, set to v when not have_speed);
   out: est [n, 3], X, L [n, 4], UL [n, 2], d [n, k_model, 2], delta [n, 2], obstacles [n, m + r, 3],
   omask [n, m + r], v, om [n]. dist: the robot barrier's radius and range. */
void dlpc_parse(const i64* h, void* const* a, const double* dist) {
  const double* obs = a[0]; const i64* slot_cols = a[1]; const double* slot_sign = a[2];
  const double* pinned = a[3]; const i64* relay_nbr = a[4]; const double* relay_mask = a[5];
  const double* prev = a[6]; double* speed = a[7]; double* est = a[8]; double* X = a[9]; double* L = a[10];
  double* UL = a[11]; double* d = a[12]; double* delta = a[13]; double* obstacles = a[14]; double* omask = a[15];
  double* v = a[16]; double* om = a[17];
  const double robot_distance = dist[0], robot_range = dist[1];
  const i64 n = h[H_n], dim = h[H_dim], ko = h[H_k_obs], km = h[H_k_model], m = h[H_m], r = h[H_r];
  const i64 slots = m + r;
  const double reach = robot_distance + robot_range;
  double s_buf[8], c_buf[8], a_buf[8], b_buf[8], w_buf[8];
  for (i64 i = 0; i < n; ++i) {
    const double* o = obs + i * dim;
    const double px = o[h[H_own_x]], py = o[h[H_own_x] + 1];
    const double th = atan2(o[h[H_own_sin]], o[h[H_own_cos]]);
    const double vi = o[h[H_own_v]];
    v[i] = vi; om[i] = o[h[H_own_om]];
    double* di = d + i * km * 2;
    for (i64 j = 0; j < 2 * km; ++j) di[j] = 0.0;
    for (i64 j = 0; j < 2 * ko; ++j) di[j] = o[slot_cols[i * 2 * ko + j]] * slot_sign[i * 2 * ko + j];
    double* ob = obstacles + i * slots * 3;
    double* mk = omask + i * slots;
    for (i64 j = 0; j < m; ++j) {
      const double* q = o + h[H_ob] + j * OB_W;
      ob[3 * j] = px + q[h[H_ob_x]]; ob[3 * j + 1] = py + q[h[H_ob_x] + 1];
      ob[3 * j + 2] = q[h[H_ob_safe]];
      mk[j] = q[h[H_ob_mask]];
    }
    for (i64 j = 0; j < r; ++j) {
      const double* q = o + h[H_nr] + j * NR_W;
      const double rx = q[h[H_nr_x]], ry = q[h[H_nr_x] + 1];
      ob[3 * (m + j)] = px + rx; ob[3 * (m + j) + 1] = py + ry;
      ob[3 * (m + j) + 2] = robot_distance;
      mk[m + j] = q[h[H_nr_mask]] * (double)(hypot(rx, ry) < reach);
    }
    double* e = est + 3 * i;
    if (pinned[i] != 0.0) {
      const double tl = atan2(o[h[H_lead_sin]], o[h[H_lead_cos]]);
      e[0] = tl;
      e[1] = o[h[H_lead_vx]] * cos(tl) + o[h[H_lead_vy]] * sin(tl);
      e[2] = o[h[H_lead_om]];
    } else if (!h[H_have_prev]) {
      e[0] = th; e[1] = vi; e[2] = 0.0;
    } else {
      const i64* nb = relay_nbr + i * km;
      const double* w = relay_mask + i * km;
      for (i64 s = 0; s < km; ++s) {
        const double* p = prev + 3 * nb[s];
        s_buf[s] = sin(p[0]) * w[s]; c_buf[s] = cos(p[0]) * w[s];
        a_buf[s] = p[1] * w[s]; b_buf[s] = p[2] * w[s]; w_buf[s] = w[s];
      }
      const double count = np_sum(w_buf, km, 1);
      if (count == 0.0) {
        e[0] = prev[3 * i]; e[1] = prev[3 * i + 1]; e[2] = prev[3 * i + 2];
      } else {
        const double cnt = count > 1.0 ? count : 1.0;
        e[0] = atan2(np_sum(s_buf, km, 1), np_sum(c_buf, km, 1));
        e[1] = np_sum(a_buf, km, 1) / cnt;
        e[2] = np_sum(b_buf, km, 1) / cnt;
      }
    }
    double* Li = L + 4 * i;
    if (pinned[i] != 0.0) { Li[0] = px + o[h[H_lead_x]]; Li[1] = py + o[h[H_lead_x] + 1]; }
    else { Li[0] = px; Li[1] = py; }
    Li[2] = e[0]; Li[3] = e[1];
    UL[2 * i] = 0.0; UL[2 * i + 1] = e[2];
    if (h[H_kinematic] && !h[H_have_speed]) speed[i] = vi;
    double* Xi = X + 4 * i;
    Xi[0] = px; Xi[1] = py; Xi[2] = th; Xi[3] = h[H_kinematic] ? speed[i] : vi;
    delta[2 * i] = o[h[H_own_off]]; delta[2 * i + 1] = o[h[H_own_off] + 1];
  }
}

/* The controller's output from the actor's (a, omega) u [n, 2]: clipped to [low, high]; with the
   kinematic plant the speed state [n] moves by dt a and is clipped to +-vmax, and out = (speed, omega),
   else out = the clipped (a, omega). a: u, low, high, speed, out; c: dt, vmax. */
void dlpc_finish(const i64* h, void* const* a, const double* c) {
  const double* u = a[0]; const double* low = a[1]; const double* high = a[2];
  double* speed = a[3]; double* out = a[4];
  for (i64 i = 0; i < h[H_n]; ++i) {
    for (int k = 0; k < 2; ++k) {
      double x = u[2 * i + k];
      x = x < low[k] ? low[k] : x;
      out[2 * i + k] = x > high[k] ? high[k] : x;
    }
    if (h[H_kinematic]) {
      double s = speed[i] + c[0] * out[2 * i];
      s = s < -c[1] ? -c[1] : s;
      speed[i] = s > c[1] ? c[1] : s;
      out[2 * i] = speed[i];
    }
  }
}
"""


@functools.lru_cache(maxsize=1)
def _function() -> tuple[Any, Any] | None:
    """The compiled ``dlpc_parse`` and ``dlpc_finish`` (once per process), or None when there is no compiler."""
    source = _SOURCE % {"enum": ", ".join(f"H_{name}" for name in _HEADER), "ob_w": OBS_OBSTACLE,
                        "nr_w": OBS_NEARBY, "np_sum": NUMPY_SUM_C}
    p = ctypes.c_void_p
    return load_exact(source, "dlpc_parse", [("dlpc_parse", None, [p, p, p]), ("dlpc_finish", None, [p, p, p])],
                      "DLPC's observation parsing")


class CompiledParse:
    """The compiled parse of one controller's team and its output step (:meth:`build` gives None where
    it does not apply).

    Its arrays are fixed buffers with their addresses bound once (taking the addresses of fresh arrays
    costs more than the C code): what a call returns holds until the next call, except the leader
    estimates, whose two buffers alternate (a call reads the previous call's while it writes its own),
    and :meth:`finish`'s actions, which are fresh.
    """

    def __init__(self, functions: tuple[Any, Any], header: np.ndarray, tables: tuple[np.ndarray, ...],
                 robot_distance: float, robot_range: float,
                 limits: tuple[np.ndarray, np.ndarray, float, float]) -> None:
        self._fn, self._finish = functions
        self._header = header
        # what pickling keeps; it also holds the tables the addresses below point into
        self._spec = (header.copy(), tables, float(robot_distance), float(robot_range), limits)
        n = int(header[_HEADER.index("n")])
        k_model, dim = int(header[_HEADER.index("k_model")]), int(header[_HEADER.index("dim")])
        slots = int(header[_HEADER.index("m")]) + int(header[_HEADER.index("r")])
        self._have = (_HEADER.index("have_prev"), _HEADER.index("have_speed"))
        self._obs, self._speed = np.zeros((n, dim)), np.zeros(n)
        self._est = (np.zeros((n, 3)), np.zeros((n, 3)))  # (views kept: a call tells them apart by identity)
        self._out = (np.zeros((n, 4)), np.zeros((n, 4)), np.zeros((n, 2)), np.zeros((n, k_model, 2)),
                     np.zeros((n, 2)), np.zeros((n, slots, 3)), np.zeros((n, slots)), np.zeros(n), np.zeros(n))
        self._dist = np.array([robot_distance, robot_range], dtype=np.float64)
        # the output step's input (a, ω), bounds, speed state (the parse's) and actions
        low, high, dt, vmax = limits
        self._u, self._actions = np.zeros((n, 2)), np.zeros((n, 2))
        self._bounds = (np.array(low, dtype=np.float64).reshape(2), np.array(high, dtype=np.float64).reshape(2))
        self._step = np.array([dt, vmax], dtype=np.float64)
        # the address lists of the two parities: parity k reads est[1 - k] and writes est[k]
        self._addresses = [np.array([a.ctypes.data for a in (self._obs, *tables, self._est[1 - k], self._speed,
                                                               self._est[k], *self._out)], dtype=np.uint64)
                           for k in (0, 1)]
        self._finish_addresses = np.array([a.ctypes.data for a in (self._u, *self._bounds, self._speed, self._actions)],
                                          dtype=np.uint64)
        self._args = [(header.ctypes.data, addresses.ctypes.data, self._dist.ctypes.data)
                      for addresses in self._addresses]
        self._finish_args = (header.ctypes.data, self._finish_addresses.ctypes.data, self._step.ctypes.data)

    @classmethod
    def build(cls, layout: ObsLayout, kinematic: bool, robot_barrier: bool, slot_cols: np.ndarray,
              slot_sign: np.ndarray, pinned: np.ndarray, relay_nbr: np.ndarray, relay_mask: np.ndarray,
              robot_distance: float, robot_range: float,
              limits: tuple[np.ndarray, np.ndarray, float, float]) -> CompiledParse | None:
        """The compiled parse for a controller's layout and tables, or None with a communication model
        (message ages), moving obstacles, more than :data:`MAX_SLOTS` model slots, or no C compiler.
        ``limits``: the bounds (2,) of (a, ω) [m/s², rad/s], the step dt [s] and the speed bound [m/s]."""
        if layout.ages or layout.obstacle_velocities or relay_nbr.shape[1] > MAX_SLOTS:
            return None
        fn = _function()
        if fn is None:
            return None
        n, k_model = relay_nbr.shape
        k_obs = slot_cols.shape[1] // 2
        own, lead = layout.own.start, layout.leader.start
        values = {
            "n": n, "dim": layout.size, "k_obs": k_obs, "k_model": k_model, "m": layout.obstacles,
            "r": layout.nearby if robot_barrier else 0, "kinematic": int(kinematic), "have_prev": 0,
            "have_speed": 0,
            "own_x": own + OWN["position"].start, "own_cos": own + OWN["heading"].start,
            "own_sin": own + OWN["heading"].start + 1, "own_v": own + OWN["velocity"].start,
            "own_om": own + OWN["velocity"].start + 1, "own_off": own + OWN["offset"].start,
            "lead_x": lead + LEADER["relative_position"].start, "lead_cos": lead + LEADER["heading"].start,
            "lead_sin": lead + LEADER["heading"].start + 1, "lead_vx": lead + LEADER["velocity"].start,
            "lead_vy": lead + LEADER["velocity"].start + 1, "lead_om": lead + LEADER["velocity"].start + 2,
            "ob": layout.obstacle_block.start, "ob_mask": OBSTACLE.index("mask"),
            "ob_x": OBSTACLE["relative_position"].start, "ob_safe": OBSTACLE["safe_radius"].start,
            "nr": layout.nearby_block.start, "nr_mask": NEARBY.index("mask"),
            "nr_x": NEARBY["relative_position"].start,
        }
        header = np.array([values[name] for name in _HEADER], dtype=np.int64)
        tables = (np.ascontiguousarray(slot_cols, dtype=np.int64).reshape(n, 2 * k_obs),
                  np.ascontiguousarray(slot_sign, dtype=np.float64).reshape(n, 2 * k_obs),
                  np.ascontiguousarray(pinned, dtype=np.float64),
                  np.ascontiguousarray(relay_nbr, dtype=np.int64),
                  np.ascontiguousarray(relay_mask, dtype=np.float64))
        return cls(fn, header, tables, robot_distance, robot_range, limits)

    def __reduce__(self) -> tuple:  # (ctypes pointers do not pickle: rebuilt from the tables)
        return _restore, self._spec

    def __call__(self, obs: np.ndarray, prev: np.ndarray | None, speed: np.ndarray | None) -> tuple:
        """The parse of the validated observations ``obs`` [n, D] from the last leader estimates ``prev``
        [n,3] (None at the first step) and the kinematic speed state ``speed`` [n] (None at the first
        step: set to the measured v); returns (est, speed, X, L, UL, d, Δ, obstacles, omask, v, ω)."""
        parity = self.prepare(obs, prev, speed)
        self._fn(*self._args[parity])
        return (self._est[parity], self._speed, *self._out)

    @property
    def outputs(self) -> tuple[np.ndarray, ...]:
        """The parse's output buffers (X, L, UL, d, Δ, obstacles, omask, v, ω), written by every call."""
        return self._out

    @property
    def finish_input(self) -> np.ndarray:
        """The buffer (n, 2) :meth:`finish` reads the actor's (a, ω) from."""
        return self._u

    def estimates(self, parity: int) -> np.ndarray:
        """The leader estimates (n, 3) a call of that parity wrote."""
        return self._est[parity]

    @property
    def speed(self) -> np.ndarray:
        """The kinematic speed state (n,) of the last call (updated in place by :meth:`finish`)."""
        return self._speed

    @property
    def actions(self) -> np.ndarray:
        """The buffer (n, 2) of :meth:`finish`'s actions (its return value is a copy)."""
        return self._actions

    def prepare(self, obs: np.ndarray, prev: np.ndarray | None, speed: np.ndarray | None) -> int:
        """Everything of :meth:`__call__` but the C call: the inputs copied in; returns the parity of
        the buffers the call then uses (the compiled act, :mod:`baselines.dlpc.native_act`, makes it)."""
        header, est = self._header, self._est
        np.copyto(self._obs, obs)
        if prev is None:
            parity = 0
        elif prev is est[0]:
            parity = 1
        elif prev is est[1]:
            parity = 0
        else:
            np.copyto(est[1], prev)  # (someone else's estimates: read from the buffer parity 0 reads)
            parity = 0
        header[self._have[0]] = prev is not None
        header[self._have[1]] = speed is not None
        if speed is not None and speed is not self._speed:
            np.copyto(self._speed, speed)
        return parity

    def finish(self, u: np.ndarray) -> np.ndarray:
        """The controller's actions (n, 2) (fresh) from the actor's (a, ω) ``u`` (n, 2): clipped to their
        bounds; with the kinematic plant the speed state of the last parse (:meth:`__call__`'s
        ``speed``, updated in place) moves by dt·a within ±v_max and the actions are (v, ω), else they
        are the clipped (a, ω)."""
        np.copyto(self._u, u)
        self._finish(*self._finish_args)
        return self._actions.copy()


def _restore(header: np.ndarray, tables: tuple[np.ndarray, ...], robot_distance: float, robot_range: float,
             limits: tuple) -> CompiledParse | None:
    """A pickled :class:`CompiledParse` rebuilt (None where no C compiler works: the numpy parse)."""
    fn = _function()
    return None if fn is None else CompiledParse(fn, header.copy(), tables, robot_distance, robot_range, limits)
