"""The DLPC sweep compiled to native code: the same maths as :class:`~baselines.dlpc.learner.TeamLearner`.

The torch learner spends its time in per-operation overhead (small teams) and in passes over
memory between its many small batched operations (large teams). Here each robot's share of a
predicted step is written once as CasADi SX expressions, in phases separated by the neighbour
exchange, compiled by :mod:`wmr_infra.lanes` to C that evaluates :data:`LANES` robots per call
in SIMD lanes; a small C driver runs the phases over the team, does the exchanges along the graph
and the weight products and updates in vector loops. One control step of the whole team is one
native call. The per-robot pieces (model step, error, error-space blocks, norm bounds, obstacle and
input terms) are those of :mod:`~baselines.dlpc.maths`, which the torch learner calls as well.

Per predicted step (robot i; the torch code's ``_predict_step``), three stages:

- gather x_j⁺ of the in-neighbours; the obstacle slots in range at x_i⁺ (the driver);
  ``B1``: e_i⁺, the position rows of A_i, B_i, J_i, their norm bounds, the safe terms at x_i⁺,
  the failure test;
- gather (e_j⁺, A_j, J_j, their bounds, σ(e_j⁺)) of the in-neighbours; ``B2``: z_i⁺, σ(z_i⁺) and the
  terminal costate; the critic's product Wc σ(z_i⁺) (the driver); ``B3``: the costate Λ(t+1);
- pull: the costates of e_i held by the robots that read i; ``C``: the critic target, Γ monitors
  and rate shrink, the steps of the actor and critic updates and the small weights' updates, cost;
  the rank-one updates of Wa and Wc, the biases and the shift to the next point (the driver); then
  the actor's product Wa σ (the driver) and ``A`` of the next step: actor u_i, input barrier, model
  step x_i⁺ and the leader estimate's step (after the last step, ``F``: the actor's output u0).

The stages run as a wavefront over the robots in reverse Cuthill–McKee order (the C driver's
``run``), so each robot's rows pass through the cache about once per sweep; with threads, as a
pipeline along the sweep (each thread a share of the stages, one behind the other). Every thread
count gives the numbers of a stage-by-stage run, bit for bit.

Memory layout: one row per robot of the state (:attr:`SweepKernel.state_fields`), of the packed
weights (Wa, ba, Wc, bc, Wx, Wcx, row-major) and of the constants; all float64, C order.
Supported: ``jacobians="exact"`` in closed form (``autodiff=False``), every other option; the
torch learner is the reference and the tests hold the two equal to round-off.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import math

import casadi as ca
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from formation_env._deprecation import renamed_keywords
from wmr_infra.casadi_lock import serialised
from wmr_infra.lanes import LANE_FLAGS, LANE_HEADER, row_lane_function
from wmr_infra.native import NUMPY_SUM_C, compile_library, load_c_function

from . import maths
from .config import DLPCConfig
from .terms import CASADI, Ops

__all__ = ["SweepKernel", "BoundSweep", "sweep_kernel", "MAX_COMPILED_SLOTS", "PARAM_NAMES"]

logger = logging.getLogger(__name__)

LANES = 2
"""Robots per call of a phase (their values side by side in SIMD registers)."""

_FLAGS = tuple(tuple("-O3" if f == "-O2" else f for f in flags) for flags in LANE_FLAGS)
""":data:`~wmr_infra.lanes.LANE_FLAGS` at -O3: the generated phases are long straight-line code, which
-O3 schedules better. (No fused multiply-adds, so the skip test of an obstacle slot also computes its
distance as the SX code does.)"""

MAX_COMPILED_SLOTS = 32
"""Largest neighbour-slot count K compiled (the generated phases grow with K, the critic's (4K+4)²
weights are the driver's loops; beyond this the torch learner runs)."""

PARAM_NAMES = ("dt", "lookahead", "leader_lookahead", "gamma", "q", "r", "alpha_a", "alpha_c", "alpha_x", "alpha_cx",
               "error_bound", "monitor_cap", "force_radius", "force_margin", "barrier_mu", "barrier_margin",
               "barrier_range", "barrier_quad_margin", "input_mu", "input_relax", "umax_a", "umax_w", "feedforward")


class _Layout:
    """Named slices of a per-robot row."""

    def __init__(self, fields: list[tuple[str, int]]) -> None:
        self.offset: dict[str, int] = {}
        self.size: dict[str, int] = {}
        pos = 0
        for name, size in fields:
            self.offset[name], self.size[name] = pos, size
            pos += size
        self.total = max(pos, 1)

    def get(self, row: list, name: str) -> list:
        o = self.offset[name]
        return row[o:o + self.size[name]]

    def set(self, row: list, name: str, values: list) -> None:
        o = self.offset[name]
        if len(values) != self.size[name]:
            raise ValueError(f"field {name} has {self.size[name]} entries, got {len(values)}")
        row[o:o + self.size[name]] = list(values)

    def view(self, array: np.ndarray, name: str) -> np.ndarray:
        o = self.offset[name]
        return array[:, o:o + self.size[name]]


# ------------------------------------------------------------------------------- per-robot helpers (SX)
def _mat(v: list, rows: int, cols: int) -> list[list]:
    return [v[r * cols:(r + 1) * cols] for r in range(rows)]


def _matvec(m, v):
    out = []
    for r in m:
        acc = 0
        for x, y in zip(r, v):
            acc = acc + x * y
        out.append(acc)
    return out


def _dot(u, v):
    acc = 0
    for x, y in zip(u, v):
        acc = acc + x * y
    return acc


def _trig(known: dict) -> Ops:
    """CasADi's operations, except that cos and sin of the angles in ``known`` ({angle symbol: (cos, sin)},
    the row's stored values) are those values: each angle's pair is computed once per predicted step."""
    def lookup(k: int, fallback):
        def f(v):
            for angle, pair in known.items():
                if ca.is_equal(v, angle):
                    return pair[k]
            return fallback(v)
        return f
    return CASADI._replace(cos=lookup(0, ca.cos), sin=lookup(1, ca.sin))


def _error(xi, xn, li, a, b, w, d, delta):
    """e_i (:func:`~baselines.dlpc.maths.local_error`) from the own state, the K neighbour states
    (lists of 4) and the leader estimate: the neighbour sum unrolled over the slots."""
    consensus = []
    for k in range(2):
        acc = 0
        for s in range(len(xn)):
            acc = acc + a[s] * (xn[s][k] - xi[k] + d[s][k])
        consensus.append(acc)
    return maths.local_error(xi, consensus, li, b, w, delta, CASADI)


def _obstacle_terms(x, ob, safe):
    """Force field (body frame) [2], stage barrier value and its position gradient [2] at x from the
    obstacle slots' sums ``ob`` (5: Σ g(d)·(dx, dy), Σ value, Σ gradient), which the C driver adds up
    over the slots of :func:`_obstacle_slot` that are in range."""
    if not safe:
        return [0, 0], 0, [0, 0]
    return maths.body_frame(ca.cos(x[2]), ca.sin(x[2]), [-ob[0], -ob[1]]), ob[2], [ob[3], ob[4]]


def _obstacle_slot() -> ca.Function:
    """``dlpc_O``: one obstacle slot's terms (5) from (dx, dy, radius, mask) and the parameters
    (:func:`~baselines.dlpc.maths.obstacle_slot`)."""
    v, p_s = ca.SX.sym("slot", 4), ca.SX.sym("prm", len(PARAM_NAMES))
    p = dict(zip(PARAM_NAMES, ca.vertsplit(p_s)))
    f, val, grad = maths.obstacle_slot(v[0], v[1], v[2], v[3], p, CASADI)
    return ca.Function("dlpc_O", [v, p_s], [ca.cse(ca.vertcat(f[0], f[1], val, grad[0], grad[1]))])


# ------------------------------------------------------------------------------- the C driver
_DRIVER = r"""#include <limits.h>
#include <sched.h>
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif
#define S_ {S}
#define WN_ {WN}
#define C_ {C}
#define G_ {G}
#define K_ {K}
#define M_ {M}
#define NZ_ {NZ}
#define SAFE_ {SAFE}
#define LANES_ {LANES}
typedef void (*phase_t)(const double* const*, double* const*);
typedef struct {{ double step[LANES_][2 * NZ_ + 2]; double g[LANES_][G_]; }} scratch_t;
/* One team's buffers: rows of the state, weights and constants; the graph (the in-neighbours nbr [n,K];
   the robots in schedule order; the reverse links as CSR: for robot i, the codes j*K + s of the slots s
   of robots j that read i, ascending) and the schedule's lag L in groups of LANES_ robots. */
typedef struct {{
  long long n, N, L;
  double *st, *W;
  const double *cst, *prm;
  const long long *nbr, *order, *rptr, *ridx;
  double (*tp)[3];
}} team_t;

/* A group of up to LANES_ robots that run each phase together: their indices (unused lanes repeat the
   first robot and write nothing) and how many there are. */
typedef struct {{ long long i[LANES_]; int m; }} group_t;

/* The products with the weights on sigma, in pairs of columns (nz = 4(K+1)): y = W sigma (the critic's
   Wc, nz x nz, and the actor's Wa, 2 x nz, row-major) and the rank-one updates W -= step sigma^T. */
typedef double v2d __attribute__((vector_size(16)));
static inline v2d load2(const double* p) {{ v2d v; memcpy(&v, p, sizeof v); return v; }}
static __attribute__((noinline)) void product(const double* w, int rows, const double* sig, double* y) {{
  for (int r = 0; r < rows; ++r) {{
    v2d acc = load2(w + r * NZ_) * load2(sig);
    for (int c = 2; c < NZ_; c += 2) acc += load2(w + r * NZ_ + c) * load2(sig + c);
    y[r] = acc[0] + acc[1];
  }}
}}
static __attribute__((noinline)) void rank_one(double* w, int rows, const double* step, const double* sig) {{
  v2d s[NZ_ / 2];
  for (int c = 0; c < NZ_; c += 2) s[c / 2] = load2(sig + c);
  for (int r = 0; r < rows; ++r) {{
    const v2d k = {{step[r], step[r]}};
    for (int c = 0; c < NZ_; c += 2) {{
      const v2d v = load2(w + r * NZ_ + c) - k * s[c / 2];
      memcpy(w + r * NZ_ + c, &v, sizeof v);
    }}
  }}
}}

/* A phase on the group's rows: it writes its outputs straight into the state (and weight) rows once it
   has read its inputs (an unused lane writes its robot's values again). update (C): then, from what it
   leaves in the scratch (step_c [nz], step_a [2], sigma [nz]), Wc -= step_c sigma^T, Wa -= step_a sigma^T,
   bc -= step_c, ba -= step_a, and the shift of the next point's fields into the current ones. */
static inline void phase(phase_t f, int update, const team_t* T, const group_t* G, const double* tp,
                         scratch_t* sc) {{
  const double* arg[6 * LANES_]; double* res[3 * LANES_];
  for (int l = 0; l < LANES_; ++l) {{
    const long long i = G->i[l];
    arg[l] = res[l] = T->st + i * S_;
    arg[LANES_ + l] = res[LANES_ + l] = T->W + i * WN_;
    arg[2 * LANES_ + l] = T->cst + i * C_;
    arg[3 * LANES_ + l] = sc->g[l]; arg[4 * LANES_ + l] = T->prm; arg[5 * LANES_ + l] = tp;
    res[2 * LANES_ + l] = sc->step[l];
  }}
  f(arg, res);
  if (update)
    for (int l = 0; l < G->m; ++l) {{
      double* w = T->W + G->i[l] * WN_;
      const double* step = sc->step[l];
      rank_one(w + {OFF_WC}, NZ_, step, step + NZ_ + 2);
      rank_one(w + {OFF_WA}, 2, step + NZ_, step + NZ_ + 2);
      for (int k = 0; k < NZ_; ++k) w[{OFF_BC} + k] -= step[k];
      for (int k = 0; k < 2; ++k) w[{OFF_BA} + k] -= step[NZ_ + k];
      double* row = T->st + G->i[l] * S_;
{SHIFT}    }}
}}

/* The in-neighbours' fields [off, off + len) of their state rows, slot after slot, into the scratch of
   every lane. */
static inline void gather(const team_t* T, const group_t* G, int off, int len, scratch_t* sc) {{
  for (int l = 0; l < LANES_; ++l)
    for (int s = 0; s < K_; ++s)
      memcpy(sc->g[l] + s * len, T->st + T->nbr[G->i[l] * K_ + s] * S_ + off, sizeof(double) * len);
}}

/* The obstacle slots' sums at the point x (offset in the state row) of the group's robots into their
   field ob (5: force sum (2, world frame), barrier value, its gradient (2)); a masked slot, or one beyond
   the barrier's range, contributes exactly zero and is skipped (a masked slot's values are not read). */
static inline void obstacles(const team_t* T, const group_t* G, int x_off) {{
  for (int l = 0; l < G->m; ++l) {{
    double* row = T->st + G->i[l] * S_;
    double* ob = row + {OFF_OB};
    const double* x = row + x_off;
    for (int q = 0; q < 5; ++q) ob[q] = 0.0;
#if SAFE_
    const double* c = T->cst + G->i[l] * C_;
    for (int k = 0; k < M_; ++k) {{
      const double* o = c + {OFF_OBS} + 3 * k;
      const double m = c[{OFF_OMASK} + k];
      const double dx = x[0] - o[0], dy = x[1] - o[1];
      const double d = fmax(sqrt(dx * dx + dy * dy), 1e-9);
      if (!(m != 0.0 && d < T->prm[{P_RANGE}])) continue;
      const double in[4] = {{dx, dy, o[2], m}};
      double out[5];
      const double* arg[2] = {{in, T->prm}};
      double* res[1] = {{out}};
      dlpc_O(arg, res);
      for (int q = 0; q < 5; ++q) ob[q] += out[q];
    }}
#endif
  }}
}}

/* The costates of e_i held by the robots that read i, summed into robot i's lam_e (the order of a scatter
   over the robots and their slots). */
static inline void pull(const team_t* T, const group_t* G) {{
  for (int l = 0; l < G->m; ++l) {{
    const long long i = G->i[l];
    double* dst = T->st + i * S_ + {OFF_LAME};
    const double* own = T->st + i * S_ + {OFF_LAM};
    for (int c = 0; c < 4; ++c) dst[c] = own[c];
#if K_ > 0
    for (long long q = T->rptr[i]; q < T->rptr[i + 1]; ++q) {{
      const long long j = T->ridx[q] / K_, s = T->ridx[q] % K_;
      const double m = T->cst[j * C_ + {OFF_MASK} + s];
      const double* src = T->st + j * S_ + {OFF_LAM} + 4 * (s + 1);
      for (int c = 0; c < 4; ++c) dst[c] += m * src[c];
    }}
#endif
  }}
}}

/* The critic's product Wc sigma of the group's robots, at the features at offset sig (sigma at the
   start, sigma(z+) in a predicted step), into their field wcs (zero after the last predicted step, where
   the terminal costate takes its place). */
static inline void products(const team_t* T, const group_t* G, int sig, int last) {{
  for (int l = 0; l < G->m; ++l) {{
    double* row = T->st + G->i[l] * S_;
    if (last) memset(row + {OFF_WCS}, 0, sizeof(double) * NZ_);
    else product(T->W + G->i[l] * WN_ + {OFF_WC}, NZ_, row + sig, row + {OFF_WCS});
  }}
}}

/* The actor's product Wa sigma at the features at offset sig (sigma, or sigma0 for the output) of the
   group's robots into their field was. */
static inline void actor_products(const team_t* T, const group_t* G, int sig) {{
  for (int l = 0; l < G->m; ++l) {{
    double* row = T->st + G->i[l] * S_;
    product(T->W + G->i[l] * WN_ + {OFF_WA}, 2, row + sig, row + {OFF_WAS});
  }}
}}

/* Stage s of group u (schedule positions u*LANES_ ...). Stages 0-1 start from the measured state (error
   and safe terms; features, critic and the first actor step, or, without learning, the actor's output);
   then three per predicted step t: the next error and blocks (reads the in-neighbours' next states), the
   next features and costate (reads their exported blocks), the targets and updates followed by the next
   actor step or, after the last predicted step, the actor's output (reads the costates that the robots
   reading i hold). A stage reads other robots' fields that the previous stages wrote and that no stage
   before the next one overwrites. */
static void stage(const team_t* T, long long s, long long u, int learn, scratch_t* sc) {{
  group_t G;
  G.m = 0;
  for (int l = 0; l < LANES_; ++l) if (u * LANES_ + l < T->n) G.i[G.m++] = T->order[u * LANES_ + l];
  for (int l = G.m; l < LANES_; ++l) G.i[l] = G.i[0];
  if (s == 0) {{
    gather(T, &G, {OFF_X}, 4, sc);
    obstacles(T, &G, {OFF_X});
    phase(dlpc_I1, 0, T, &G, T->tp[0], sc);
  }} else if (s == 1) {{
    gather(T, &G, {OFF_E}, 8, sc);
    phase(dlpc_I2, 0, T, &G, T->tp[0], sc);
    products(T, &G, {OFF_SIG}, 0);
    phase(dlpc_I3, 0, T, &G, T->tp[0], sc);
    actor_products(T, &G, learn ? {OFF_SIG} : {OFF_SIG0});
    if (learn) phase(dlpc_A, 0, T, &G, T->tp[0], sc);
    else phase(dlpc_F, 0, T, &G, T->tp[0], sc);
  }} else {{
    const long long t = (s - 2) / 3;
    switch ((s - 2) % 3) {{
      case 0:
        gather(T, &G, {OFF_XN}, 4, sc);
        obstacles(T, &G, {OFF_XN});
        phase(dlpc_B1, 0, T, &G, T->tp[t], sc);
        break;
      case 1:
        gather(T, &G, {OFF_EXPORT}, {LEN_EXPORT}, sc);
        phase(dlpc_B2, 0, T, &G, T->tp[t], sc);
        products(T, &G, {OFF_SIGN}, t + 1 == T->N);
        phase(dlpc_B3, 0, T, &G, T->tp[t], sc);
        break;
      default:
        pull(T, &G);
        gather(T, &G, {OFF_EXPORT}, {LEN_EXPORT}, sc);
        phase(dlpc_C, 1, T, &G, T->tp[t], sc);
        actor_products(T, &G, t + 1 < T->N ? {OFF_SIG} : {OFF_SIG0});
        if (t + 1 < T->N) phase(dlpc_A, 0, T, &G, T->tp[t + 1], sc);
        else phase(dlpc_F, 0, T, &G, T->tp[t], sc);
    }}
  }}
}}

/* Stages [s0, s1) of the wavefront at iteration k: stage s of group k - s*L, in increasing s. */
static inline void wavefront_step(team_t* T, long long k, long long s0, long long s1, long long groups, int learn,
                                  scratch_t* sc) {{
  const long long L = T->L;
  long long s = k < groups ? 0 : (k - groups) / L + 1;
  if (s < s0) s = s0;
  for (; s < s1 && k - s * L >= 0; ++s) stage(T, s, k - s * L, learn, sc);
}}

/* All stages on all groups, as a wavefront: stage s of group u runs at iteration u + s*L, where L bounds
   the distance in groups between linked robots, so every robot's data passes through the cache about
   once per sweep instead of once per stage; each robot sees the values of a stage-by-stage run. With
   threads, a pipeline along the sweep: thread p runs the stages [p*S/P, (p+1)*S/P) and does iteration k
   once thread p - 1 has done it (every stage a stage reads from is lower, and done by then); it keeps
   within LEAD_ iterations of thread p + 1 so that what it leaves behind is still in the cache. */
#define LEAD_ 64
static int run(team_t* T, long long stages, int learn, int threads) {{
  const long long groups = (T->n + LANES_ - 1) / LANES_, L = T->L, end = groups + (stages - 1) * L;
  const int P = threads < 1 ? 1 : (threads < stages ? threads : (int)stages);
  scratch_t* scr = (scratch_t*)malloc(sizeof(scratch_t) * P);
  if (!scr) return 1;
#ifdef _OPENMP
  if (P > 1) {{
    /* iterations done: thread p has done all < done[8 * p] (a cache line each) */
    long long* done = (long long*)malloc(sizeof(long long) * 8 * P);
    if (!done) {{ free(scr); return 1; }}
    #pragma omp parallel num_threads(P)
    {{
      const int Q = omp_get_num_threads(), p = omp_get_thread_num();  /* (the runtime may give fewer) */
      #pragma omp single
      for (int q = 0; q < Q; ++q) done[8 * q] = (stages * q / Q) * L;  /* (nothing to do before its first stage) */
      const long long s0 = stages * p / Q, s1 = stages * (p + 1) / Q;
      const long long last = groups - 1 + (s1 - 1) * L;
      for (long long k = s0 * L; k <= last && k < end; ++k) {{
        for (int spins = 0; p > 0 && __atomic_load_n(&done[8 * (p - 1)], __ATOMIC_ACQUIRE) <= k; ++spins)
          if (spins > 4096) sched_yield();
        for (int spins = 0; p + 1 < Q && k - __atomic_load_n(&done[8 * (p + 1)], __ATOMIC_ACQUIRE) > LEAD_; ++spins)
          if (spins > 4096) sched_yield();
        wavefront_step(T, k, s0, s1, groups, learn, scr + p);
        __atomic_store_n(&done[8 * p], k + 1, __ATOMIC_RELEASE);
      }}
      __atomic_store_n(&done[8 * p], LLONG_MAX, __ATOMIC_RELEASE);
    }}
    free((void*)done);
    free(scr);
    return 0;
  }}
#endif
  for (long long k = 0; k < end; ++k) wavefront_step(T, k, 0, stages, groups, learn, scr);
  free(scr);
  return 0;
}}

static team_t team(long long n, long long N, double* st, double* W, const double* cst, const long long* graph,
                   const double* prm, double (*tp)[3]) {{
  team_t T;
  T.n = n; T.N = N; T.L = graph[0] > 0 ? graph[0] : 1;
  T.st = st; T.W = W; T.cst = cst; T.prm = prm; T.tp = tp;
  T.nbr = graph + 1; T.order = T.nbr + n * K_; T.rptr = T.order + n; T.ridx = T.rptr + n + 1;
  return T;
}}

{NP_SUM}
/* The team's figures of a sweep, for Python to read in one go: out[0..3] the column maxima of the
   monitors (NaN if any is), out[4] their clamped count, out[5] the summed cost, out[6] the robots that
   failed, out[7] the robots with a non-finite weight row sum (a diverged learner), out[8] the
   non-finite entries of the actor's output u0. */
static void summarise(long long n, const double* st, const double* W, double* out) {{
  for (int c = 0; c < 4; ++c) {{
    double m = st[{MON} + c];
    for (long long i = 1; i < n && m == m; ++i) {{
      const double x = st[i * S_ + {MON} + c];
      if (!(x <= m)) m = x;
    }}
    out[c] = m;
  }}
  out[4] = np_sum(st + {MON} + 4, n, S_);
  out[5] = np_sum(st + {COST}, n, S_);
  double failed = 0.0, broken = 0.0, wild = 0.0;
  for (long long i = 0; i < n; ++i) {{
    failed += st[i * S_ + {FAILED}] > 0.5;
    const double w = np_sum(W + i * WN_, WN_, 1);
    broken += !(w - w == 0.0);
    for (int c = 0; c < 2; ++c) wild += !(st[i * S_ + {U0} + c] - st[i * S_ + {U0} + c] == 0.0);
  }}
  out[6] = failed; out[7] = broken; out[8] = wild;
}}

/* One learning sweep of N predicted steps (weights W updated in place), then the actor at the
   measured state with the updated weights (u0). disc: gamma^t, t = 0..N. */
int dlpc_sweep(long long n, long long N, double* st, double* W, const double* cst, const long long* graph,
               const double* prm, const double* disc, double* summary, int threads) {{
  double (*tp)[3] = (double (*)[3])malloc(sizeof(double[3]) * (size_t)(N > 0 ? N : 1));
  if (!tp) return 1;
  for (long long t = 0; t < N; ++t) {{ tp[t][0] = disc[t]; tp[t][1] = t == N - 1; tp[t][2] = disc[N]; }}
  if (N <= 0) {{ tp[0][0] = tp[0][1] = tp[0][2] = 0.0; }}
  team_t T = team(n, N, st, W, cst, graph, prm, tp);
  const int status = N > 0 ? run(&T, 2 + 3 * N, 1, threads) : run(&T, 2, 0, threads);
  free(tp);
  if (status) return status;
  summarise(n, st, W, summary);
  return 0;
}}

/* The actor at the measured state (no learning): u0 in the state row. */
int dlpc_policy(long long n, double* st, double* W, const double* cst, const long long* graph, const double* prm,
                int threads) {{
  double tp[1][3] = {{{{0.0, 0.0, 0.0}}}};
  team_t T = team(n, 0, st, W, cst, graph, prm, tp);
  return run(&T, 2, 0, threads);
}}
"""


class SweepKernel:
    """Compiled DLPC sweep for K neighbour slots, M obstacle slots and the config's switches.

    Build with :func:`sweep_kernel` (memoised). Raises ``RuntimeError`` if the C code cannot be
    compiled (no compiler).
    """

    def __init__(self, K: int, M: int, safe: bool, coupling: bool, enforce_monitors: bool) -> None:
        self.K, self.M, self.lanes = K, M, LANES
        self.safe, self.coupling, self.enforce = safe, coupling, enforce_monitors
        nz = self.nz = DLPCConfig.feature_size(K)
        self.state_fields = _Layout([
            ("X", 4), ("L", 4), ("e", 4), ("se", 4), ("z", nz), ("sig", nz), ("ff", 2), ("bval", 1), ("bgrad", 2),
            ("lam_hat", nz), ("cost", 1), ("failed", 1), ("mon", 5), ("sig0", nz), ("ff0", 2), ("ob", 5),
            ("u", 2), ("ubv", 1), ("ubg", 2), ("Xn", 4), ("Ln", 4),
            # exported to the neighbours after B1 (contiguous)
            ("en", 4), ("Atop", 8), ("J", 8), ("normA", 1), ("normJ", 1), ("sen", 4),
            ("Btop", 4), ("Etop", 8), ("ffn", 2), ("bvaln", 1), ("bgradn", 2),
            ("zn", nz), ("sign", nz), ("lam", nz), ("lam_e", 4), ("u0", 2), ("lam_T", 4), ("wcs", nz),
            ("cs", 2), ("csn", 2), ("was", 2)])
        self.weight_fields = self.weight_layout(K)
        self.const_fields = _Layout([("a", K), ("mask", K), ("b", 1), ("w", 1), ("g", 1), ("d", 2 * K), ("delta", 2),
                                     ("UL", 2), ("P", 16), ("obs", 3 * M), ("omask", M)])
        # the block each robot sends after B1: en … sen, contiguous in the row
        export = ("en", "Atop", "J", "normA", "normJ", "sen")
        SL = self.state_fields
        self.export = {k: SL.offset[k] - SL.offset["en"] for k in export}
        self.export_len = SL.offset["sen"] + SL.size["sen"] - SL.offset["en"]
        if self.export_len != sum(SL.size[k] for k in export):
            raise AssertionError("the exported fields must be contiguous")
        self.gather_len = max(1, K * self.export_len, K * 8)
        self._placement: dict[str, list] = {}
        phases = self._phases()
        self._build(phases)

    @staticmethod
    def weight_layout(K: int) -> _Layout:
        """Packed weights of one robot: those of :meth:`~baselines.dlpc.config.DLPCConfig.weight_shapes`, in its
        order, each row-major."""
        return _Layout([(name, math.prod(shape)) for name, shape in DLPCConfig.weight_shapes(K).items()])

    # ---- SX phases
    def _phases(self) -> dict[str, ca.Function]:
        SL, WL, CL = self.state_fields, self.weight_fields, self.const_fields
        K, nz = self.K, self.nz
        st_s, w_s = ca.SX.sym("st", SL.total), ca.SX.sym("W", WL.total)
        c_s, g_s = ca.SX.sym("cst", CL.total), ca.SX.sym("gat", self.gather_len)
        p_s, t_s = ca.SX.sym("prm", len(PARAM_NAMES)), ca.SX.sym("tp", 3)
        st0, w0, cs, gt = ca.vertsplit(st_s), ca.vertsplit(w_s), ca.vertsplit(c_s), ca.vertsplit(g_s)
        p = dict(zip(PARAM_NAMES, ca.vertsplit(p_s)))
        tp = ca.vertsplit(t_s)
        S = SL.get
        Wf = {name: WL.get(w0, name) for name in WL.offset}

        def cget(name: str) -> list:
            return CL.get(cs, name)

        a, mask, (b,), (w,), (g,) = cget("a"), cget("mask"), cget("b"), cget("w"), cget("g")
        d = _mat(cget("d"), K, 2)
        delta, UL, Pm = cget("delta"), cget("UL"), _mat(cget("P"), 4, 4)
        Wx, Wcx = _mat(Wf["Wx"], 2, 2), _mat(Wf["Wcx"], 2, 2)
        dt, off = p["dt"], p["lookahead"]

        def neighbours(length):
            return [gt[s * length:(s + 1) * length] for s in range(K)]

        def features(e, e_nbr, sig_own, sig_nbr):
            """z and σ(z) = tanh(z/2) from the own and the neighbours' errors and their σ (each robot
            takes tanh of its own error once and sends it; tanh(m·x) = m·tanh(x) for a 0/1 mask m)."""
            z, sig = list(e), list(sig_own)
            for s in range(K):
                z += [v * mask[s] for v in e_nbr[s]]
                sig += [v * mask[s] for v in sig_nbr[s]]
            return z, sig

        def critic(ff, product):
            """λ̂ = Wc σ + bc + [Wcx ff; 0]; ``product``: Wc σ, computed by the driver (the row's "wcs")."""
            lam = [x + y for x, y in zip(product, Wf["bc"])]
            lam[0] = lam[0] + Wcx[0][0] * ff[0] + Wcx[0][1] * ff[1]
            lam[1] = lam[1] + Wcx[1][0] * ff[0] + Wcx[1][1] * ff[1]
            return lam

        def actor(ff, product):
            """u_a = Wa σ + ba + Wx ff; ``product``: Wa σ, computed by the driver (the row's "was")."""
            return [product[r] + Wf["ba"][r] + Wx[r][0] * ff[0] + Wx[r][1] * ff[1] for r in range(2)]

        def with_feedforward(ua):  # the input u = u_a + u_L (DLPCConfig.feedforward)
            return [v + p["feedforward"] * ul for v, ul in zip(ua, UL)]

        def fn(name, row, weights=None, step=None):
            # only the entries a phase writes are output, each to its place in the row (and in the
            # weights); ``step``: C's scratch output (step_c, step_a, σ: the driver's weight updates)
            changed = [k for k in range(SL.total) if row[k] is not st0[k]]
            outs, where = [ca.vertcat(*[row[k] for k in changed])], [changed, None, None]
            if weights is not None:
                where[1] = [k for k in range(WL.total) if weights[k] is not w0[k]]
                outs.append(ca.vertcat(*[weights[k] for k in where[1]]))
            else:
                outs.append(ca.SX(0, 1))
            outs.append(ca.vertcat(*step) if step is not None else ca.SX(0, 1))
            self._placement[name] = where
            return ca.Function(f"dlpc_{name}", [st_s, w_s, c_s, g_s, p_s, t_s], [ca.cse(o) for o in outs])

        out = {}
        # I1: error and safe terms at the measured state
        row = list(st0)
        X, L = S(row, "X"), S(row, "L")
        xn = neighbours(4)
        e = _error(X, xn, L, a, b, w, d, delta)
        SL.set(row, "cs", [ca.cos(X[2]), ca.sin(X[2])])
        SL.set(row, "e", e)
        SL.set(row, "se", [ca.tanh(v / 2) for v in e])
        ff, bval, bgrad = _obstacle_terms(X, S(row, "ob"), self.safe)
        SL.set(row, "ff", ff)
        SL.set(row, "bval", [bval])
        SL.set(row, "bgrad", bgrad)
        SL.set(row, "cost", [0])
        SL.set(row, "failed", [0])
        SL.set(row, "mon", [0] * 5)
        out["I1"] = fn("I1", row)
        # I2: features at the measured state; I3: the critic there (after the driver's Wc σ)
        row = list(st0)
        exp = neighbours(8)  # the start's gather: (e_j, σ(e_j)), contiguous fields e, se
        z, sig = features(S(row, "e"), [x[0:4] for x in exp], S(row, "se"), [x[4:8] for x in exp])
        SL.set(row, "z", z)
        SL.set(row, "sig", sig)
        SL.set(row, "sig0", sig)
        SL.set(row, "ff0", S(row, "ff"))
        out["I2"] = fn("I2", row)
        row = list(st0)
        SL.set(row, "lam_hat", critic(S(row, "ff"), S(row, "wcs")))
        out["I3"] = fn("I3", row)
        # F: the actor at the measured state
        row = list(st0)
        SL.set(row, "u0", with_feedforward(actor(S(row, "ff0"), S(row, "was"))))  # (was = Wa σ0)
        out["F"] = fn("F", row)
        # A: actor, input barrier, model steps
        row = list(st0)
        u = with_feedforward(actor(S(row, "ff"), S(row, "was")))  # the input: the row's "u" (was = Wa σ)
        ubv, ubg = maths.input_barrier(u, (p["umax_a"], p["umax_w"]), p["input_mu"], p["input_relax"], CASADI)
        SL.set(row, "u", u)
        SL.set(row, "ubv", [ubv])
        SL.set(row, "ubg", ubg)
        X = S(row, "X")
        SL.set(row, "Xn", maths.model_step(X, u, dt, off, _trig({X[2]: S(row, "cs")})))
        SL.set(row, "Ln", maths.model_step(S(row, "L"), UL, dt, p["leader_lookahead"], CASADI))
        out["A"] = fn("A", row)
        # B1: next error, blocks, safe terms at the next point, failure test
        row = list(st0)
        X, Xn, e, u = S(row, "X"), S(row, "Xn"), S(row, "e"), S(row, "u")
        en = _error(Xn, neighbours(4), S(row, "Ln"), a, b, w, d, delta)
        SL.set(row, "csn", [ca.cos(Xn[2]), ca.sin(Xn[2])])
        trig = _trig({X[2]: S(row, "cs")})
        A, B, J = maths.error_space_blocks(X, u, e, en, Xn[2], g, w, dt, off, trig)
        SL.set(row, "en", en)
        SL.set(row, "sen", [ca.tanh(v / 2) for v in en])
        SL.set(row, "Atop", A[0] + A[1])
        SL.set(row, "Btop", B[0] + B[1])
        SL.set(row, "J", J[0] + J[1])
        SL.set(row, "normA", [maths.norm_bound(A, True, CASADI)])
        SL.set(row, "normJ", [maths.norm_bound(J, False, CASADI)])
        Et = maths.einv_top(X[2], e, g, w, trig)
        SL.set(row, "Etop", Et[0] + Et[1])
        ffn, bvaln, bgradn = _obstacle_terms(Xn, S(row, "ob"), self.safe)
        SL.set(row, "ffn", ffn)
        SL.set(row, "bvaln", [bvaln])
        SL.set(row, "bgradn", bgradn)
        failed = S(row, "failed")[0]
        for v in en:
            failed = ca.fmax(failed, ca.fabs(v) > p["error_bound"])
        SL.set(row, "failed", [failed])
        out["B1"] = fn("B1", row)
        # B2: next features, the costate Λ(t+1) (critic) or the terminal costate
        row = list(st0)
        exp = neighbours(self.export_len)
        en, Xn = S(row, "en"), S(row, "Xn")
        xo = self.export

        def sent(x, name, size):  # a field of a neighbour's exported block
            return x[xo[name]:xo[name] + size]

        zn, sign = features(en, [sent(x, "en", 4) for x in exp], S(row, "sen"), [sent(x, "sen", 4) for x in exp])
        SL.set(row, "zn", zn)
        SL.set(row, "sign", sign)
        own = [2 * v for v in _matvec(Pm, en)]
        if self.safe:
            Et = maths.einv_top(Xn[2], en, g, w, _trig({Xn[2]: S(row, "csn")}))
            own = [x + y for x, y in zip(own, maths.t2v(Et, S(row, "bgradn")))]
        SL.set(row, "lam_T", own)
        out["B2"] = fn("B2", row)
        # B3: the costate Λ(t+1): the critic at σ(z_i⁺) (the driver computes Wc σ into "wcs") or, after
        # the last predicted step, the terminal costate
        row = list(st0)
        lam_c = critic(S(row, "ffn"), S(row, "wcs"))
        term = S(row, "lam_T") + [0] * (nz - 4)
        SL.set(row, "lam", [ca.if_else(tp[1], x, y) for x, y in zip(term, lam_c)])
        out["B3"] = fn("B3", row)
        # C: target, monitors, updates, cost, shift
        row = list(st0)
        gam, q, r = p["gamma"], p["q"], p["r"]
        u, lam, lam_e = S(row, "u"), S(row, "lam"), S(row, "lam_e")
        A, Bt = _mat(S(row, "Atop"), 2, 4), _mat(S(row, "Btop"), 2, 2)
        z, sig, sign, ff, ffn = S(row, "z"), S(row, "sig"), S(row, "sign"), S(row, "ff"), S(row, "ffn")
        Xn = S(row, "Xn")
        btl = maths.tail_rows_tv(Bt, lam_e, w, dt)
        ubg = S(row, "ubg")
        ua = [u[k] - p["feedforward"] * UL[k] for k in range(2)]  # the actor's output, weighed by R
        delta_a = [2 * r * ua[k] + ubg[k] + gam * btl[k] for k in range(2)]
        ft = maths.top_tv(A, lam[0:4], True)
        cn, sn = S(row, "csn")
        m0c, m1c = maths.world_frame(cn, sn, lam)
        nbound = []
        for s in range(K):
            ex = exp[s]
            An = _mat([v * mask[s] for v in sent(ex, "Atop", 8)], 2, 4)
            fk = maths.top_tv(An, lam[4 * (s + 1):4 * (s + 2)], True)
            if self.coupling:
                Jn = _mat(sent(ex, "J", 8), 2, 4)
                m0, m1 = a[s] * m0c, a[s] * m1c
                fk = [x + y for x, y in zip(fk, maths.t2v(Jn, (m0, m1)))]
            ft += fk
            nbound.append(ca.fmax(a[s] * sent(ex, "normJ", 1)[0], sent(ex, "normA", 1)[0] * mask[s]))
        target = [2 * q * zz + gam * f for zz, f in zip(z, ft)]
        if self.safe:
            corr = maths.t2v(_mat(S(row, "Etop"), 2, 4), S(row, "bgrad"))
            target[:4] = [x + y for x, y in zip(target[:4], corr)]
        eps = [x - y for x, y in zip(S(row, "lam_hat"), target)]
        s2, sn2, cross = _dot(sig, sig), _dot(sign, sign), _dot(sig, sign)
        Fn = S(row, "normA")[0]
        for v in nbound:
            Fn = ca.fmax(Fn, v)
        Fn = Fn * math.sqrt(K + 1)
        gamma_c = p["alpha_c"] * (s2 - 2 * ca.fabs(cross) * Fn + sn2 + Fn * Fn)
        gamma_a = r * p["alpha_a"] * s2
        mon = S(row, "mon")
        raw_a, raw_c = gamma_a, gamma_c
        if self.enforce:
            cap = p["monitor_cap"]
            sa = ca.fmin(cap / ca.fmax(gamma_a, 1e-300), 1.0)
            sc = ca.fmin(cap / ca.fmax(gamma_c, 1e-300), 1.0)
            clamped = (sa < 1) + (sc < 1)
            gamma_a, gamma_c = gamma_a * sa, gamma_c * sc
            la, lc = p["alpha_a"] * sa, p["alpha_c"] * sc
        else:
            clamped, la, lc = 0, p["alpha_a"], p["alpha_c"]
        SL.set(row, "mon", [ca.fmax(mon[0], raw_a), ca.fmax(mon[1], raw_c), ca.fmax(mon[2], gamma_a),
                            ca.fmax(mon[3], gamma_c), mon[4] + clamped])
        wrow = list(w0)
        step_a = [la * v for v in delta_a]
        step_c = [lc * v for v in eps]
        # the driver's loops: Wa -= step_a σᵀ, ba -= step_a, Wc -= step_c σᵀ, bc -= step_c
        lam_next = [lam[k] - step_c[k] * (1.0 + cross) for k in range(nz)]
        if self.safe:
            WL.set(wrow, "Wx", [Wx[rr][cc] - p["alpha_x"] * delta_a[rr] * ff[cc] for rr in range(2) for cc in range(2)])
            WL.set(wrow, "Wcx", [Wcx[rr][cc] - p["alpha_cx"] * eps[rr] * ff[cc] for rr in range(2) for cc in range(2)])
            fdot = ff[0] * ffn[0] + ff[1] * ffn[1]
            lam_next[0] = lam_next[0] - p["alpha_cx"] * eps[0] * fdot
            lam_next[1] = lam_next[1] - p["alpha_cx"] * eps[1] * fdot
        en = S(row, "en")
        stage = q * _dot(z, z) + r * _dot(ua, ua) + S(row, "ubv")[0] + S(row, "bval")[0]
        cost = S(row, "cost")[0] + tp[0] * stage
        cost = cost + ca.if_else(tp[1], tp[2] * _dot(en, _matvec(Pm, en)), 0)
        SL.set(row, "cost", [cost])
        SL.set(row, "lam_hat", lam_next)
        out["C"] = fn("C", row, wrow, step_c + step_a + S(row, "sig"))
        return out

    SHIFT = (("X", "Xn"), ("cs", "csn"), ("L", "Ln"), ("e", "en"), ("se", "sen"), ("z", "zn"), ("sig", "sign"),
             ("ff", "ffn"), ("bval", "bvaln"), ("bgrad", "bgradn"))
    """The fields of the next point that become the current one after each predicted step (the driver's
    copies after C)."""

    # ---- code generation
    def _build(self, phases: dict[str, ca.Function]) -> None:
        SL, CL, WL = self.state_fields, self.const_fields, self.weight_fields
        code = [LANE_HEADER, row_lane_function(_obstacle_slot(), "dlpc_O", 1)]
        code += [row_lane_function(f, f"dlpc_{name}", self.lanes, self._placement[name]) for name, f in phases.items()]
        source = "".join(code) + _DRIVER.format(
            S=SL.total, WN=WL.total, C=CL.total, G=self.gather_len, K=max(self.K, 0), M=self.M, NZ=self.nz,
            SAFE=int(self.safe), LANES=self.lanes,
            OFF_LAME=SL.offset["lam_e"], OFF_LAM=SL.offset["lam"], OFF_MASK=CL.offset["mask"], OFF_X=SL.offset["X"],
            OFF_E=SL.offset["e"], OFF_XN=SL.offset["Xn"], OFF_EXPORT=SL.offset["en"], LEN_EXPORT=self.export_len,
            OFF_OB=SL.offset["ob"], OFF_SIGN=SL.offset["sign"], OFF_WCS=SL.offset["wcs"],
            OFF_WC=WL.offset["Wc"], OFF_WA=WL.offset["Wa"], OFF_BC=WL.offset["bc"], OFF_BA=WL.offset["ba"],
            OFF_SIG=SL.offset["sig"], OFF_SIG0=SL.offset["sig0"], OFF_WAS=SL.offset["was"],
            SHIFT="".join(f"      memcpy(row + {SL.offset[a]}, row + {SL.offset[b]}, sizeof(double) * {SL.size[a]});\n"
                          for a, b in self.SHIFT), OFF_OBS=CL.offset["obs"], OFF_OMASK=CL.offset["omask"],
            P_RANGE=PARAM_NAMES.index("barrier_range"),
            MON=SL.offset["mon"], COST=SL.offset["cost"], FAILED=SL.offset["failed"], U0=SL.offset["u0"],
            NP_SUM=NUMPY_SUM_C)
        lib, p = compile_library(source, "dlpc_sweep", _FLAGS), ctypes.c_void_p
        self._sweep = load_c_function(lib, "dlpc_sweep", ctypes.c_int,
                                      [ctypes.c_longlong, ctypes.c_longlong, p, p, p, p, p, p, p, ctypes.c_int])
        self._policy = load_c_function(lib, "dlpc_policy", ctypes.c_int,
                                       [ctypes.c_longlong, p, p, p, p, p, ctypes.c_int])

    # ---- calls
    @staticmethod
    @renamed_keywords(tau="dt", offset="lookahead", leader_offset="leader_lookahead")
    def parameters(cfg: DLPCConfig, dt: float, lookahead: float, leader_lookahead: float, umax) -> np.ndarray:
        """The parameter vector (:data:`PARAM_NAMES`): model step ``dt`` [s], look-ahead of point C of the
        robots and of the leader [m] (former keywords ``tau``, ``offset``, ``leader_offset``:
        ``DeprecationWarning``), input bounds ``umax`` and the config's values."""
        values = {"dt": dt, "lookahead": lookahead, "leader_lookahead": leader_lookahead, "umax_a": float(umax[0]),
                  "umax_w": float(umax[1])}
        return np.array([values[k] if k in values else float(getattr(cfg, k)) for k in PARAM_NAMES])

    def bind(self, W: np.ndarray, nbr: np.ndarray, statics: dict[str, np.ndarray], prm: np.ndarray,
             discounts: np.ndarray) -> "BoundSweep":
        """This kernel on one team's buffers; see :class:`BoundSweep`."""
        return BoundSweep(self, W, nbr, statics, prm, discounts)


def _graph(nbr: np.ndarray, lanes: int) -> np.ndarray:
    """The C driver's graph buffer (int64) for in-neighbours ``nbr`` [n,K]: the lag L, ``nbr``, the robots
    in schedule order (reverse Cuthill–McKee of the links, so that linked robots sit close together),
    then the reverse links as CSR (row pointers [n+1]; codes j·K + s of the slots s of robots j that
    read i, ascending, so a pull adds them in the order a scatter over j and s would). L is the largest
    distance between two linked robots in groups of ``lanes`` consecutive robots of the schedule (≥ 1)."""
    n, K = nbr.shape
    flat = nbr.reshape(-1)
    if flat.size and (flat.min() < 0 or flat.max() >= n):
        raise ValueError(f"neighbour indices must lie in [0, {n}), got {int(flat.min())}..{int(flat.max())}")
    rows = np.repeat(np.arange(n), K)
    links = scipy.sparse.coo_matrix((np.ones(flat.size), (rows, flat)), shape=(n, n)).tocsr()
    order = scipy.sparse.csgraph.reverse_cuthill_mckee(links + links.T, symmetric_mode=True).astype(np.int64)
    position = np.empty(n, dtype=np.int64)
    position[order] = np.arange(n)
    group = position // lanes  # the robots that run their phases together
    lag = max(1, int(np.abs(group[rows] - group[flat]).max())) if flat.size else 1
    codes = np.argsort(flat, kind="stable").astype(np.int64)  # slot codes j·K + s, grouped by the robot read
    rptr = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=n))]).astype(np.int64)
    return np.concatenate([[lag], flat, order, rptr, codes]).astype(np.int64)


class BoundSweep:
    """A :class:`SweepKernel` bound to one team: the packed weights ``W`` [n,WN] (updated in place),
    the neighbour indices [n,K], the static constants (``a``, ``mask``, ``b``, ``w``, ``g``, ``P``),
    the parameter vector and the discounts γ^t, t = 0..N; the state and constant buffers and the graph
    (:func:`_graph`) are allocated once and their addresses computed once (small teams are
    call-overhead bound)."""

    def __init__(self, kernel: SweepKernel, W: np.ndarray, nbr: np.ndarray, statics: dict[str, np.ndarray],
                 prm: np.ndarray, discounts: np.ndarray) -> None:
        n = W.shape[0]
        if W.dtype != np.float64 or not W.flags.c_contiguous or W.shape[1] != kernel.weight_fields.total:
            raise ValueError(f"W must be C-contiguous float64 [n, {kernel.weight_fields.total}]")
        self.kernel, self.n, self.horizon = kernel, n, len(discounts) - 1
        SL, CL = kernel.state_fields, kernel.const_fields
        self.W = W
        self.st = np.empty((n, SL.total))  # every field is written by the kernel before it is read
        self.cst = np.zeros((n, CL.total))
        for name, value in statics.items():
            CL.view(self.cst, name)[:] = np.asarray(value, dtype=np.float64).reshape(n, -1)
        self.nbr = np.ascontiguousarray(nbr, dtype=np.int64).reshape(n, kernel.K)
        self.graph = _graph(self.nbr, kernel.lanes)
        self.prm = np.ascontiguousarray(prm, dtype=np.float64)
        self.disc = np.ascontiguousarray(discounts, dtype=np.float64)
        if self.prm.shape != (len(PARAM_NAMES),):
            raise ValueError(f"prm must hold the {len(PARAM_NAMES)} values of PARAM_NAMES, got shape {self.prm.shape}")
        if self.disc.ndim != 1 or self.disc.size < 1:
            raise ValueError(f"discounts must be γ^t for t = 0..N, got shape {self.disc.shape}")
        self.summary = np.zeros(9)  # the sweep's team figures (see the C driver's summarise)
        self._ptr = [x.ctypes.data for x in (self.st, self.W, self.cst, self.graph, self.prm, self.disc,
                                             self.summary)]
        self.inputs = {name: SL.view(self.st, name) for name in ("X", "L")}
        self.inputs.update({name: CL.view(self.cst, name) for name in ("d", "delta", "UL", "obs", "omask")})
        self.mon, self.failed = SL.view(self.st, "mon"), SL.view(self.st, "failed")[:, 0]
        self.cost, self.u0 = SL.view(self.st, "cost")[:, 0], SL.view(self.st, "u0")

    def set_statics(self, **values: np.ndarray) -> None:
        """Replace constants of the team (``a``, ``mask``, ``b``, ``g``: this step's links)."""
        n, CL = self.n, self.kernel.const_fields
        for name, value in values.items():
            CL.view(self.cst, name)[:] = np.asarray(value, dtype=np.float64).reshape(n, -1)

    def load(self, X, L, UL, d, delta, obstacles, omask) -> None:
        """The measured state X [n,4], leader estimate L [n,4] and this step's inputs (UL [n,2], or
        None to keep the last; d [n,K,2]; delta [n,2]; obstacles [n,M,3]; omask [n,M])."""
        n, inp = self.n, self.inputs
        inp["X"][:] = X
        inp["L"][:] = L
        inp["d"][:] = np.asarray(d).reshape(n, -1)
        inp["delta"][:] = delta
        if UL is not None:
            inp["UL"][:] = UL
        inp["obs"][:] = np.asarray(obstacles).reshape(n, -1)
        inp["omask"][:] = omask

    def sweep(self, threads: int = 1) -> None:
        """One learning sweep from the loaded state: W updated, monitors, cost, failures and u0 set."""
        st, W, cst, graph, prm, disc, summary = self._ptr
        if self.kernel._sweep(self.n, self.horizon, st, W, cst, graph, prm, disc, summary, threads):
            raise MemoryError("the compiled DLPC sweep could not allocate its scratch memory")

    def policy(self, threads: int = 1) -> None:
        """The actor at the loaded state into :attr:`u0` (no learning)."""
        st, W, cst, graph, prm, *_ = self._ptr
        if self.kernel._policy(self.n, st, W, cst, graph, prm, threads):
            raise MemoryError("the compiled DLPC policy could not allocate its scratch memory")


@functools.lru_cache(maxsize=32)
@serialised
def sweep_kernel(K: int, M: int, safe: bool, coupling: bool, enforce_monitors: bool) -> SweepKernel | None:
    """Memoised :class:`SweepKernel`, or None (logged) if it cannot be compiled or K is too large."""
    if K > MAX_COMPILED_SLOTS:
        logger.info("DLPC: %d neighbour slots > %d, using the torch learner", K, MAX_COMPILED_SLOTS)
        return None
    try:
        return SweepKernel(K, M, safe, coupling, enforce_monitors)
    except (RuntimeError, OSError) as exc:
        logger.warning("could not compile the DLPC sweep (%s); using the torch learner", exc)
        return None
