"""The consensus NMPC's formation and virtual layers for a whole team in one compiled call.

On the kinematic plant a robot's control step is: its consensus terms from the in-neighbours'
messages and the leader block of its observation (:func:`controllers.formation.consensus_terms`,
:func:`controllers.formation.mixed_drift`), the formation NLP's parameters, the compiled SQP solve,
the warm start shifted, the velocity reference, and the virtual unicycle's step. In Python that glue
costs more than the solve itself on a small team. :class:`TeamStep` does all of it, for every robot,
in one C call, with the same operations in the same order (built without fused multiply-adds), so
the actions, warm starts and statistics are the very numbers of the robot-by-robot path (tested
bit for bit). It calls the robots' own compiled SQP (:mod:`controllers.compiled`,
:mod:`controllers.dense_sqp`) and the simulator's compiled kinematic step
(:class:`formation_env.dynamics.BatchIntegrator`) through their C entry points.

What it does not do, it leaves to the robot's own :meth:`~controllers.nmpc.RobotController.act`,
from the same inputs: a robot that has heard nothing yet, a solve that failed (the IPOPT rescue
and the fallbacks), or one whose solver could not be evaluated. It applies where the robot-by-robot
path has nothing more to do: the kinematic plant, no communication model, no own-state filter,
static obstacles, the ``corrected`` profile, compiled solvers and no per-step records
(:meth:`TeamStep.build` says why not otherwise).

While it is used, the team's messages, broadcasts and leader-relay estimates live in its buffers
(:attr:`TeamStep.previous`, :attr:`TeamStep.estimates`): the controller's
:class:`~controllers.channel.MessageChannel` is not posted to, and a robot's ``leader_estimate``
attribute is brought up to date only when the robot acts on its own.
"""

from __future__ import annotations

import ctypes
import logging
from typing import TYPE_CHECKING

import numpy as np

from formation_env.layout import OWN, ObsLayout
from wmr_infra.native import EXACT_FLAGS, compile_library, function_address, load_c_function

from .cbf import _EMPTY_ROW, PAIR_SLOT
from .compiled import _BoundCompiled
from .formation import _P_E, _P_G, _P_H, _P_POS, _P_ZPREV

if TYPE_CHECKING:
    from .nmpc import ConsensusNMPC

__all__ = ["TeamStep", "SOLVED", "HANDED_BACK", "VIRTUAL_FAILED"]

logger = logging.getLogger(__name__)

SOLVED, HANDED_BACK, VIRTUAL_FAILED = 0, 1, 2
"""A robot's outcome of the team step: done; left to its own ``act`` (nothing of it changed but the
virtual follower's start); solved, but the virtual unicycle's step failed (the reference and the
action are then 0, as in ``act``)."""

_POINTERS = ("p", "x0", "lam_x0", "lam_g0", "x", "g", "lam_x", "lam_g", "kkt", "arg", "res", "iw", "w", "plan",
             "plan_state", "virtual_x", "virtual_u", "broadcast")
_SCALARS = ("leader_gain", "relay_gain", "bound_v", "bound_w")

_SOURCE = r"""
#include <math.h>
#include <string.h>
#include <time.h>

typedef int (*solve_fn)(const double**, double**, long long*, double*, int);
typedef int (*step_fn)(long long, const double*, const double*, double*, double, int);

#define M %(M)d
#define NX (2 * M)
#define NG %(ng)d
#define R %(R)d
#define SLOTS %(slots)d
#define PS %(ps)d
#define P_THETA %(p_theta)d
#define P_NEAR %(p_near)d
#define BLOCK_SIZE %(block_size)d
#define BLOCK_NODES %(block_nodes)d
#define SIZE %(size)d
#define C_X %(x)d
#define C_Y %(y)d
#define C_COS %(cos)d
#define C_SIN %(sin)d
#define C_OFF %(off)d
#define C_LMASK %(lmask)d
#define C_LREL %(lrel)d
#define C_LVEL %(lvel)d
#define RESYNC %(resync)d
#define RELAY %(relay)d
#define NPTR %(nptr)d
#define NSCAL %(nscal)d
enum { %(pointers)s };
enum { %(scalars)s };
static const double TOL_PR = %(tol_pr)r, TOL_DU = %(tol_du)r, MIXING = %(mixing)r, DT = %(dt)r, LOOK = %(look)r;
static const double EMPTY[PS] = { %(empty)s };

static double now(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

/* out[:-k] = a[k:], out[-k:] = a[-k:] over n entries */
static void shifted(const double* a, int n, int k, double* out) {
  memcpy(out, a + k, (size_t)(n - k) * sizeof(double));
  memcpy(out + n - k, a + n - k, (size_t)k * sizeof(double));
}

int nmpc_team_step(long long n, const double* obs, const long long* indptr, const long long* indices,
                   const double* weights, void* const* ptrs, const double* scal, const double* nearby,
                   void* solve, void* step, double* prev, double* est, double* prev_est, signed char* started,
                   double* u, long long* flags, double* times) {
  solve_fn sqp = (solve_fn)solve;
  step_fn integrate = (step_fn)step;
  for (long long i = 0; i < n; ++i) {  /* the messages: last step's broadcasts; the followers' start */
    void* const* P = ptrs + i * NPTR;
    const double* o = obs + i * SIZE;
    memcpy(prev + 2 * i, P[Q_BROADCAST], 2 * sizeof(double));
    if (RELAY) memcpy(prev_est + 5 * i, est + 5 * i, 5 * sizeof(double));
    if (!started[i] || RESYNC) {
      double* vx = (double*)P[Q_VIRTUAL_X];
      vx[0] = o[C_X]; vx[1] = o[C_Y]; vx[2] = atan2(o[C_SIN], o[C_COS]);
      started[i] = 1;
    }
  }
  for (long long i = 0; i < n; ++i) {
    double t0 = now();
    void* const* P = ptrs + i * NPTR;
    const double* S = scal + i * NSCAL;
    const double* o = obs + i * SIZE;
    double px = o[C_X], py = o[C_Y], dx = o[C_OFF], dy = o[C_OFF + 1];
    double ex = 0.0, ey = 0.0, hx = 0.0, hy = 0.0, g = 0.0;
    for (long long k = indptr[i]; k < indptr[i + 1]; ++k) {
      long long j = indices[k];
      double a = weights[k];
      const double* oj = obs + j * SIZE;
      ex += a * ((px - oj[C_X]) - (dx - oj[C_OFF]));
      ey += a * ((py - oj[C_Y]) - (dy - oj[C_OFF + 1]));
      hx -= a * prev[2 * j];
      hy -= a * prev[2 * j + 1];
      g += a;
    }
    double lg = 0.0, lx = 0.0, ly = 0.0, lu = 0.0, lv = 0.0, known[5];
    int seen = S[S_LEADER_GAIN] > 0 && o[C_LMASK] > 0;
    if (seen) {
      lg = S[S_LEADER_GAIN];
      lx = px + o[C_LREL]; ly = py + o[C_LREL + 1]; lu = o[C_LVEL]; lv = o[C_LVEL + 1];
    }
    if (RELAY) {  /* controllers.leader.relay_estimate */
      if (seen) {
        known[0] = 0.0; known[1] = lx; known[2] = ly; known[3] = lu; known[4] = lv;
      } else {
        double best = -1.0, sx = 0.0, sy = 0.0, su = 0.0, sv = 0.0;
        long long count = 0;
        for (long long k = indptr[i]; k <= indptr[i + 1]; ++k) {  /* the in-neighbours', then its own */
          const double* c = k < indptr[i + 1] ? prev_est + 5 * indices[k] : prev_est + 5 * i;
          if (c[0] < 0) continue;
          if (best < 0 || c[0] < best) { best = c[0]; count = 0; sx = sy = su = sv = 0.0; }
          if (c[0] == best) { sx += c[1] + DT * c[3]; sy += c[2] + DT * c[4]; su += c[3]; sv += c[4]; ++count; }
        }
        known[0] = -1.0;
        if (count) {
          known[0] = best + 1; known[1] = sx / count; known[2] = sy / count; known[3] = su / count;
          known[4] = sv / count;
          lg = S[S_RELAY_GAIN]; lx = known[1]; ly = known[2]; lu = known[3]; lv = known[4];
        }
      }
    }
    if (lg > 0) {
      ex += lg * ((px - lx) - dx);
      ey += lg * ((py - ly) - dy);
      hx -= lg * lu;
      hy -= lg * lv;
      g += lg;
    }
    flags[i] = 1;
    if (!(g > 0)) continue;  /* nothing heard: the robot's own act holds it still */
    if (MIXING < 1.0) {
      double keep = (1.0 - MIXING) * g;
      hx = MIXING * hx - keep * prev[2 * i];
      hy = MIXING * hy - keep * prev[2 * i + 1];
    }
    double* p = (double*)P[Q_P];
    double* vx = (double*)P[Q_VIRTUAL_X];
    p[%(pe)d] = ex; p[%(pe)d + 1] = ey; p[%(ph)d] = hx; p[%(ph)d + 1] = hy; p[%(pg)d] = g;
    p[%(ppos)d] = px; p[%(ppos)d + 1] = py; p[P_THETA] = vx[2];
    for (int r = 0; r < R; ++r) {
      const double* row = nearby + (i * SLOTS + r) * PS;
      memcpy(p + P_NEAR + r * PS, row[0] > 0 ? row : EMPTY, PS * sizeof(double));
    }
    if (sqp((const double**)P[Q_ARG], (double**)P[Q_RES], (long long*)P[Q_IW], (double*)P[Q_W], 0)) continue;
    const double* kkt = (const double*)P[Q_KKT];
    if (!(kkt[0] < TOL_PR && kkt[1] < TOL_DU && isfinite(kkt[2]))) continue;
    /* accept: z_prev, the plan, the warm start shifted by one node */
    const double* z = (const double*)P[Q_X];
    const double* lam_x = (const double*)P[Q_LAM_X];
    const double* lam_g = (const double*)P[Q_LAM_G];
    p[%(pz)d] = z[0]; p[%(pz)d + 1] = z[1];
    memcpy(P[Q_PLAN], z, NX * sizeof(double));
    ((long long*)P[Q_PLAN_STATE])[0] = 1;
    ((long long*)P[Q_PLAN_STATE])[1] = 0;
    shifted(z, NX, 2, (double*)P[Q_X0]);
    shifted(lam_x, NX, 2, (double*)P[Q_LAM_X0]);
    double* lam_g0 = (double*)P[Q_LAM_G0];
    if (BLOCK_NODES == 0) {
      memcpy(lam_g0, lam_g, NG * sizeof(double));
    } else {
      shifted(lam_g, BLOCK_NODES, BLOCK_SIZE, lam_g0);
      memcpy(lam_g0 + BLOCK_NODES, lam_g + BLOCK_NODES, (NG - BLOCK_NODES) * sizeof(double));
    }
    double vel0 = (-hx + z[0]) / g, vel1 = (-hy + z[1]) / g;
    /* the virtual unicycle (controllers.virtual.VirtualUnicycle.step) */
    double c = cos(vx[2]), s = sin(vx[2]);
    double v = c * vel0 + s * vel1, w = (-s * vel0 + c * vel1) / LOOK;
    double bv = S[S_BOUND_V], bw = S[S_BOUND_W];
    v = -bv > v ? -bv : v; v = bv < v ? bv : v;
    w = -bw > w ? -bw : w; w = bw < w ? bw : w;
    double* vu = (double*)P[Q_VIRTUAL_U];
    vu[0] = v; vu[1] = w;
    double* b = (double*)P[Q_BROADCAST];
    if (integrate(1, vx, vu, vx, DT, 1)) {
      flags[i] = 2;
      u[2 * i] = u[2 * i + 1] = 0.0;
      b[0] = b[1] = 0.0;
    } else {
      flags[i] = 0;
      u[2 * i] = v; u[2 * i + 1] = w;
      b[0] = vel0; b[1] = vel1;
    }
    if (RELAY) memcpy(est + 5 * i, known, sizeof known);
    times[i] = now() - t0;
  }
  return 0;
}
"""


class TeamStep:
    """The compiled team step of a :class:`~controllers.nmpc.ConsensusNMPC` (module doc); build it with
    :meth:`build`.

    Write the team's observations into :attr:`observations` (n, size), then call it: it steps every
    robot it can into :attr:`actions` (n, 2), :attr:`outcomes` (n,) (:data:`SOLVED`,
    :data:`HANDED_BACK` or :data:`VIRTUAL_FAILED`) and :attr:`times` (n,) [s] (each robot's step);
    :attr:`previous` (n, 2) then holds the broadcasts the robots heard this step, and
    :attr:`previous_estimates` (n, 5) the leader relay's estimates (:meth:`estimate`).
    """

    def __init__(self, nmpc: ConsensusNMPC, function: ctypes._CFuncPtr, solve: int, step: int) -> None:
        sc = nmpc.scenario
        ctl = nmpc.controllers
        n = sc.n
        a = sc.A_sparse
        self._indptr = np.ascontiguousarray(a.indptr, dtype=np.int64)
        self._indices = np.ascontiguousarray(a.indices, dtype=np.int64)
        self._weights = np.ascontiguousarray(a.data, dtype=float)
        self.previous = np.zeros((n, 2))
        # the leader relay's estimates [hops (-1: none), x, y, ẋ, ẏ] (controllers.leader), this step's and
        # the last (what the messages carried)
        self.estimates = np.full((n, 5), -1.0)
        self.previous_estimates = np.full((n, 5), -1.0)
        self.started = np.zeros(n, dtype=np.int8)
        self.actions = np.zeros((n, 2))
        self.outcomes = np.zeros(n, dtype=np.int64)
        self.times = np.zeros(n)
        self._ptrs = np.zeros((n, len(_POINTERS)), dtype=np.uintp)
        self._scal = np.zeros((n, len(_SCALARS)))
        for i, c in enumerate(ctl):
            f = c.formation
            bound: _BoundCompiled = f._bound  # type: ignore[assignment]
            _, arg, res, _, _ = bound._call
            arrays = {"p": f._in["p"], "x0": f._in["x0"], "lam_x0": f._in["lam_x0"], "lam_g0": f._in["lam_g0"],
                      "x": f._out["x"], "g": f._out["g"], "lam_x": f._out["lam_x"], "lam_g": f._out["lam_g"],
                      "kkt": bound.kkt, "iw": bound._iw, "w": bound._w, "plan": f._plan, "plan_state": f._plan_state,
                      "virtual_x": c.virtual._x, "virtual_u": c.virtual._u, "broadcast": c.broadcast}
            address = {name: a.ctypes.data for name, a in arrays.items()} | {"arg": arg.value, "res": res.value}
            self._ptrs[i] = [address[name] for name in _POINTERS]
            self._scal[i] = (c.leader_gain, c._relay_gain, *c._virtual_bound)
        self._controllers = ctl  # keeps every pointed-to buffer alive
        # the nearby-robot slots are computed on the pair-slot function's own buffers, from the same
        # observations
        self._pairs = nmpc._pair_slots if ctl[0].formation.R else None
        self.observations = self._pairs.obs if self._pairs is not None else np.zeros((n, nmpc.layout.size))
        self.nearby = self._pairs.out if self._pairs is not None else None
        """The nearby-robot slot parameters (n, slots, PAIR_SLOT) of the last step; None without slots."""
        no_slots = np.zeros((n, 1, PAIR_SLOT))  # (what the C code reads when the formation NLP has none)
        ptr = ctypes.c_void_p
        buffers = (self.observations, self._indptr, self._indices, self._weights, self._ptrs, self._scal,
                   self.nearby if self.nearby is not None else no_slots)
        self._no_slots = no_slots
        state = (self.previous, self.estimates, self.previous_estimates, self.started, self.actions, self.outcomes,
                 self.times)
        self._call = (function, ctypes.c_longlong(n), *(ptr(b.ctypes.data) for b in buffers), ptr(solve), ptr(step),
                      *(ptr(b.ctypes.data) for b in state))

    @classmethod
    def build(cls, nmpc: ConsensusNMPC) -> tuple[TeamStep | None, str]:
        """``(TeamStep, "")`` for the controller ``nmpc``, or ``(None, why not)``."""
        ctl = nmpc.controllers
        cfg = nmpc.config
        why = []
        if nmpc.plant != "kinematic":
            why.append("the dynamic plant (the tracking layer runs in Python)")
        if nmpc.scenario.comms is not None:
            why.append("a communication model")
        if nmpc._ekf is not None:
            why.append("the own-state filter")
        if cfg.profile != "corrected":
            why.append(f"profile {cfg.profile!r}")
        if nmpc.scenario.moving_obstacles:
            why.append("moving obstacles")
        if not ctl:
            why.append("no robots")
        if why:
            return None, ", ".join(why)
        first = ctl[0].formation
        if any(c.record for c in ctl):
            return None, "per-step records"
        if any(not isinstance(c.formation._bound, _BoundCompiled) or c.formation._bound.sqp is not first._bound.sqp
               or not c.formation._bound.checked for c in ctl):
            return None, "no compiled solver shared by the team"
        if any(c.virtual._integrator._f is None for c in ctl) or \
                len({c.virtual._integrator._f for c in ctl}) != 1:
            return None, "no compiled virtual unicycle step"
        if first.R and nmpc._pair_slots is None:
            return None, "no compiled nearby-robot slots"
        layout = nmpc.layout
        block = first._block or (0, 0)
        pos, off = OWN["position"], OWN["offset"]
        lmask = ObsLayout(0).field("leader", "mask").start
        lrel = ObsLayout(0).field("leader", "relative_position").start
        lvel = ObsLayout(0).field("leader", "velocity").start
        sqp = first._bound.sqp
        slots = nmpc._pair_slots.out.shape[1] if first.R else 1
        source = _SOURCE % {
            "M": first.M, "ng": first.n_g, "R": first.R, "slots": slots, "ps": PAIR_SLOT,
            "p_theta": first._p_theta, "p_near": first._p_near.start, "block_size": block[0],
            "block_nodes": block[1], "size": layout.size, "x": pos.start, "y": pos.start + 1,
            "cos": OWN["heading"].start, "sin": OWN["heading"].start + 1, "off": off.start, "lmask": lmask,
            "lrel": lrel, "lvel": lvel, "resync": int(bool(ctl[0]._resync)), "relay": int(bool(cfg.leader_relay)),
            "nptr": len(_POINTERS), "nscal": len(_SCALARS), "pointers": ", ".join(f"Q_{n.upper()}" for n in _POINTERS),
            "scalars": ", ".join(f"S_{n.upper()}" for n in _SCALARS), "tol_pr": sqp.tol_pr, "tol_du": sqp.tol_du,
            "mixing": float(cfg.velocity_mixing), "dt": float(nmpc.scenario.dt), "look": ctl[0].virtual.lookahead,
            "empty": ", ".join(repr(float(v)) for v in _EMPTY_ROW),
            "pe": _P_E.start, "ph": _P_H.start, "pg": _P_G, "ppos": _P_POS.start, "pz": _P_ZPREV}
        try:
            lib = compile_library(source, "nmpc_team", EXACT_FLAGS)
            fn = load_c_function(lib, "nmpc_team_step", ctypes.c_int, [ctypes.c_longlong] + [ctypes.c_void_p] * 16,
                                 hold_gil=True)
        except (RuntimeError, OSError) as exc:
            return None, f"could not compile the team step ({exc})"
        step = function_address(ctl[0].virtual._integrator._f._fn)
        return cls(nmpc, fn, function_address(sqp.function), step), ""

    @staticmethod
    def estimate(row: np.ndarray) -> tuple[int, tuple[float, float, float, float]] | None:
        """A relay estimate ``(hops, (x, y, ẋ, ẏ))`` (:mod:`controllers.leader`) from its row, or None."""
        hops, x, y, u, v = row.tolist()
        return None if hops < 0 else (int(hops), (x, y, u, v))

    def set_estimate(self, i: int, value: tuple[int, tuple[float, float, float, float]] | None) -> None:
        """Robot i's relay estimate, as its own ``act`` left it."""
        self.estimates[i] = (-1.0, 0.0, 0.0, 0.0, 0.0) if value is None else (value[0], *value[1])

    def reset(self) -> None:
        """A new episode: the virtual followers start again at the observed poses; no leader estimates."""
        self.started.fill(0)
        self.estimates.fill(-1.0)

    def __call__(self) -> None:
        """Step the team from :attr:`observations` (written by the caller) into :attr:`actions`,
        :attr:`outcomes`, :attr:`times`, :attr:`previous` and :attr:`nearby` (the slot parameters
        (n, slots, :data:`~controllers.cbf.PAIR_SLOT`) it used)."""
        if self._pairs is not None:
            self._pairs.compute()
        fn, *args = self._call
        fn(*args)
