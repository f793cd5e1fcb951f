"""The DLPC sweep compiled to native code: the same maths as :class:`~baselines.dlpc.learner.TeamLearner`.

The torch learner spends its time in per-operation overhead (small teams) and in passes over
memory between its many small batched operations (large teams). Here each robot's share of a
predicted step is written once as CasADi SX expressions, in phases separated by the neighbour
exchange, and CasADi's generated C of those phases runs inside a small C driver that loops over
the robots (OpenMP threads for large teams) and does the gathers and scatters along the graph. One
control step of the whole team is one native call. The per-robot pieces (model step, error,
error-space blocks, norm bounds, obstacle and input terms) are those of :mod:`~baselines.dlpc.maths`,
which the torch learner calls as well.

Per predicted step (robot i; the torch code's ``_predict_step``):

- ``A``: actor u_i, input barrier, model step x_i⁺ and the leader estimate's step;
- gather x_j⁺ of the in-neighbours;
- ``B1``: e_i⁺, the position rows of A_i, B_i, J_i, their norm bounds, the safe terms at x_i⁺,
  the failure test;
- gather (e_j⁺, A_j, J_j, their bounds, σ(e_j⁺)) of the in-neighbours;
- ``B2``: z_i⁺, σ(z_i⁺), the critic's costate Λ(t+1) (or the terminal costate at t = N − 1);
- scatter: the costates of e_i held by i's out-neighbours flow back to i;
- ``C``: the critic target, Γ monitors and rate shrink, one actor and one critic update, cost.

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

from formation_env._deprecation import renamed_keywords
from wmr_infra.casadi_lock import serialised
from wmr_infra.native import NUMPY_SUM_C, compile_library, load_c_function

from . import maths
from .config import DLPCConfig
from .terms import CASADI

__all__ = ["SweepKernel", "BoundSweep", "sweep_kernel", "MAX_COMPILED_SLOTS", "PARAM_NAMES"]

logger = logging.getLogger(__name__)

MAX_COMPILED_SLOTS = 8
"""Largest neighbour-slot count K compiled (the critic's (4K+4)² weights are unrolled; beyond
this the torch learner runs)."""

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


def _obstacles(p, x, obs, omask, safe):
    """Force field (body frame) [2], stage barrier value and its position gradient [2]: the M slots of
    :func:`~baselines.dlpc.maths.obstacle_slot`, unrolled."""
    if not safe:
        return [0, 0], 0, [0, 0]
    gw, value, grad = [0, 0], 0, [0, 0]
    for k, (cx, cy, rad) in enumerate(obs):
        f, val, gr = maths.obstacle_slot(x[0] - cx, x[1] - cy, rad, omask[k], p, CASADI)
        gw = [gw[0] + f[0], gw[1] + f[1]]
        value = value + val
        grad = [grad[0] + gr[0], grad[1] + gr[1]]
    return maths.body_frame(ca.cos(x[2]), ca.sin(x[2]), [-gw[0], -gw[1]]), value, grad


# ------------------------------------------------------------------------------- the C driver
_DRIVER = r"""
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
#define NIW_ {NIW}
#define NW_ {NW}
#define NARG_ {NARG}
#define NRES_ {NRES}
typedef int (*phase_t)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);

typedef void (*put_t)(double*, const double*);
typedef struct {{ double so[S_]; double wo[WN_]; casadi_int iw[NIW_]; double w[NW_]; }} scratch_t;
{PUTS}
/* A parallel region costs about a microsecond even with one thread (OpenMP's if clause still enters
   the runtime), and a sweep has some 70 of them: one thread runs the plain loops. */
static inline void phase_row(phase_t f, put_t put, long long i, double* st, double* W, const double* cst,
                             const double* gat, const double* prm, const double* tp, int write_w, scratch_t* sc) {{
  const casadi_real* arg[NARG_]; casadi_real* res[NRES_];
  arg[0] = st + i * S_; arg[1] = W + i * WN_; arg[2] = cst + i * C_; arg[3] = gat + i * G_;
  arg[4] = prm; arg[5] = tp;
  res[0] = sc->so; res[1] = write_w ? sc->wo : 0;
  f(arg, res, sc->iw, sc->w, 0);
  put(st + i * S_, sc->so);
  if (write_w) memcpy(W + i * WN_, sc->wo, sizeof(double) * WN_);
}}

static int run_phase(phase_t f, put_t put, long long n, double* st, double* W, const double* cst,
                     const double* gat, const double* prm, const double* tp, int write_w, scratch_t* scr,
                     int threads) {{
#ifdef _OPENMP
  if (threads > 1) {{
    #pragma omp parallel for num_threads(threads)
    for (long long i = 0; i < n; ++i)
      phase_row(f, put, i, st, W, cst, gat, prm, tp, write_w, scr + omp_get_thread_num());
    return 0;
  }}
#endif
  for (long long i = 0; i < n; ++i) phase_row(f, put, i, st, W, cst, gat, prm, tp, write_w, scr);
  return 0;
}}

static inline void gather_row(long long i, const double* st, double* gat, const long long* nbr, int off, int len) {{
  for (int s = 0; s < K_; ++s)
    memcpy(gat + i * G_ + s * len, st + nbr[i * K_ + s] * S_ + off, sizeof(double) * len);
}}

static void gather(long long n, const double* st, double* gat, const long long* nbr, int off, int len,
                   int threads) {{
#ifdef _OPENMP
  if (threads > 1) {{
    #pragma omp parallel for num_threads(threads)
    for (long long i = 0; i < n; ++i) gather_row(i, st, gat, nbr, off, len);
    return;
  }}
#endif
  for (long long i = 0; i < n; ++i) gather_row(i, st, gat, nbr, off, len);
}}

static void scatter(long long n, double* st, const double* cst, const long long* nbr) {{
  for (long long i = 0; i < n; ++i)
    for (int c = 0; c < 4; ++c) st[i * S_ + {LAME} + c] = st[i * S_ + {LAM} + c];
  for (long long i = 0; i < n; ++i)
    for (int s = 0; s < K_; ++s) {{
      const double m = cst[i * C_ + {MASK} + s];
      double* dst = st + nbr[i * K_ + s] * S_ + {LAME};
      const double* src = st + i * S_ + {LAM} + 4 * (s + 1);
      for (int c = 0; c < 4; ++c) dst[c] += m * src[c];
    }}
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

static scratch_t* scratch(int threads) {{ return (scratch_t*)malloc(sizeof(scratch_t) * (threads > 0 ? threads : 1)); }}

/* The init phases at the measured state: e, the safe terms, z, sigma, the critic's costate. */
static void init_phases(long long n, double* st, double* W, const double* cst, double* gat,
                        const long long* nbr, const double* prm, const double* tp, scratch_t* scr, int threads) {{
  gather(n, st, gat, nbr, {OFF_X}, 4, threads);
  run_phase(dlpc_I1, put_I1, n, st, W, cst, gat, prm, tp, 0, scr, threads);
  gather(n, st, gat, nbr, {OFF_E}, 8, threads);
  run_phase(dlpc_I2, put_I2, n, st, W, cst, gat, prm, tp, 0, scr, threads);
}}

/* One learning sweep of N predicted steps (weights W updated in place), then the actor at the
   measured state with the updated weights (u0). disc: gamma^t, t = 0..N. */
int dlpc_sweep(long long n, long long N, double* st, double* W, const double* cst, double* gat,
               const long long* nbr, const double* prm, const double* disc, double* summary, int threads) {{
  scratch_t* scr = scratch(threads);
  if (!scr) return 1;
  double tp[3] = {{0.0, 0.0, disc[N]}};
  init_phases(n, st, W, cst, gat, nbr, prm, tp, scr, threads);
  for (long long t = 0; t < N; ++t) {{
    tp[0] = disc[t]; tp[1] = (t == N - 1) ? 1.0 : 0.0;
    run_phase(dlpc_A, put_A, n, st, W, cst, gat, prm, tp, 0, scr, threads);
    gather(n, st, gat, nbr, {OFF_XN}, 4, threads);
    run_phase(dlpc_B1, put_B1, n, st, W, cst, gat, prm, tp, 0, scr, threads);
    gather(n, st, gat, nbr, {OFF_EXPORT}, {LEN_EXPORT}, threads);
    run_phase(dlpc_B2, put_B2, n, st, W, cst, gat, prm, tp, 0, scr, threads);
    scatter(n, st, cst, nbr);
    run_phase(dlpc_C, put_C, n, st, W, cst, gat, prm, tp, 1, scr, threads);
  }}
  run_phase(dlpc_F, put_F, n, st, W, cst, gat, prm, tp, 0, scr, threads);
  free(scr);
  summarise(n, st, W, summary);
  return 0;
}}

/* The actor at the measured state (no learning): u0 in the state row. */
int dlpc_policy(long long n, double* st, double* W, const double* cst, double* gat, const long long* nbr,
                const double* prm, int threads) {{
  scratch_t* scr = scratch(threads);
  if (!scr) return 1;
  double tp[3] = {{0.0, 0.0, 0.0}};
  init_phases(n, st, W, cst, gat, nbr, prm, tp, scr, threads);
  run_phase(dlpc_F, put_F, n, st, W, cst, gat, prm, tp, 0, scr, threads);
  free(scr);
  return 0;
}}
"""


class SweepKernel:
    """Compiled DLPC sweep for K neighbour slots, M obstacle slots and the config's switches.

    Build with :func:`sweep_kernel` (memoised). Raises ``RuntimeError`` if the C code cannot be
    compiled (no compiler).
    """

    def __init__(self, K: int, M: int, safe: bool, coupling: bool, enforce_monitors: bool) -> None:
        self.K, self.M = K, M
        self.safe, self.coupling, self.enforce = safe, coupling, enforce_monitors
        nz = self.nz = DLPCConfig.feature_size(K)
        self.state_fields = _Layout([
            ("X", 4), ("L", 4), ("e", 4), ("se", 4), ("z", nz), ("sig", nz), ("ff", 2), ("bval", 1), ("bgrad", 2),
            ("lam_hat", nz), ("cost", 1), ("failed", 1), ("mon", 5), ("sig0", nz), ("ff0", 2),
            ("u", 2), ("ubv", 1), ("ubg", 2), ("Xn", 4), ("Ln", 4),
            # exported to the neighbours after B1 (contiguous)
            ("en", 4), ("Atop", 8), ("J", 8), ("normA", 1), ("normJ", 1), ("sen", 4),
            ("Btop", 4), ("Etop", 8), ("ffn", 2), ("bvaln", 1), ("bgradn", 2),
            ("zn", nz), ("sign", nz), ("lam", nz), ("lam_e", 4), ("u0", 2)])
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
        self.gather_len = max(1, K * self.export_len)
        self._segments: dict[str, list[tuple[int, int, int]]] = {}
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
        K, M, nz = self.K, self.M, self.nz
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
        obs = _mat(cget("obs"), M, 3)
        omask = cget("omask")
        Wa, Wc = _mat(Wf["Wa"], 2, nz), _mat(Wf["Wc"], nz, nz)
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

        def critic(sig, ff):
            lam = [x + y for x, y in zip(_matvec(Wc, sig), Wf["bc"])]
            lam[0] = lam[0] + Wcx[0][0] * ff[0] + Wcx[0][1] * ff[1]
            lam[1] = lam[1] + Wcx[1][0] * ff[0] + Wcx[1][1] * ff[1]
            return lam

        def actor(sig, ff):
            return [_dot(Wa[r], sig) + Wf["ba"][r] + Wx[r][0] * ff[0] + Wx[r][1] * ff[1] for r in range(2)]

        def with_feedforward(ua):  # the input u = u_a + u_L (DLPCConfig.feedforward)
            return [v + p["feedforward"] * ul for v, ul in zip(ua, UL)]

        def fn(name, row, weights=None):
            # only the entries a phase writes are output; the driver puts them back in the row
            changed = [k for k in range(SL.total) if row[k] is not st0[k]]
            segments, start = [], None
            for j, k in enumerate(changed):
                if start is None:
                    start = (k, j)
                if j + 1 == len(changed) or changed[j + 1] != k + 1:
                    segments.append((start[0], start[1], k + 1 - start[0]))
                    start = None
            self._segments[name] = segments
            outs = [ca.vertcat(*[row[k] for k in changed])]
            outs.append(ca.vertcat(*weights) if weights is not None else ca.SX(1, 1))
            outs = [ca.cse(o) for o in outs]
            return ca.Function(f"dlpc_{name}", [st_s, w_s, c_s, g_s, p_s, t_s], outs)

        out = {}
        # I1: error and safe terms at the measured state
        row = list(st0)
        X, L = S(row, "X"), S(row, "L")
        xn = neighbours(4)
        e = _error(X, xn, L, a, b, w, d, delta)
        SL.set(row, "e", e)
        SL.set(row, "se", [ca.tanh(v / 2) for v in e])
        ff, bval, bgrad = _obstacles(p, X, obs, omask, self.safe)
        SL.set(row, "ff", ff)
        SL.set(row, "bval", [bval])
        SL.set(row, "bgrad", bgrad)
        SL.set(row, "cost", [0])
        SL.set(row, "failed", [0])
        SL.set(row, "mon", [0] * 5)
        out["I1"] = fn("I1", row)
        # I2: features and the critic at the measured state
        row = list(st0)
        exp = neighbours(8)  # the start's gather: (e_j, σ(e_j)), contiguous fields e, se
        z, sig = features(S(row, "e"), [x[0:4] for x in exp], S(row, "se"), [x[4:8] for x in exp])
        SL.set(row, "z", z)
        SL.set(row, "sig", sig)
        SL.set(row, "sig0", sig)
        SL.set(row, "ff0", S(row, "ff"))
        SL.set(row, "lam_hat", critic(sig, S(row, "ff")))
        out["I2"] = fn("I2", row)
        # F: the actor at the measured state
        row = list(st0)
        SL.set(row, "u0", with_feedforward(actor(S(row, "sig0"), S(row, "ff0"))))
        out["F"] = fn("F", row)
        # A: actor, input barrier, model steps
        row = list(st0)
        u = with_feedforward(actor(S(row, "sig"), S(row, "ff")))  # the input: the row's "u"
        ubv, ubg = maths.input_barrier(u, (p["umax_a"], p["umax_w"]), p["input_mu"], p["input_relax"], CASADI)
        SL.set(row, "u", u)
        SL.set(row, "ubv", [ubv])
        SL.set(row, "ubg", ubg)
        SL.set(row, "Xn", maths.model_step(S(row, "X"), u, dt, off, CASADI))
        SL.set(row, "Ln", maths.model_step(S(row, "L"), UL, dt, p["leader_lookahead"], CASADI))
        out["A"] = fn("A", row)
        # B1: next error, blocks, safe terms at the next point, failure test
        row = list(st0)
        X, Xn, e, u = S(row, "X"), S(row, "Xn"), S(row, "e"), S(row, "u")
        en = _error(Xn, neighbours(4), S(row, "Ln"), a, b, w, d, delta)
        A, B, J = maths.error_space_blocks(X, u, e, en, Xn[2], g, w, dt, off, CASADI)
        SL.set(row, "en", en)
        SL.set(row, "sen", [ca.tanh(v / 2) for v in en])
        SL.set(row, "Atop", A[0] + A[1])
        SL.set(row, "Btop", B[0] + B[1])
        SL.set(row, "J", J[0] + J[1])
        SL.set(row, "normA", [maths.norm_bound(A, True, CASADI)])
        SL.set(row, "normJ", [maths.norm_bound(J, False, CASADI)])
        Et = maths.einv_top(X[2], e, g, w, CASADI)
        SL.set(row, "Etop", Et[0] + Et[1])
        ffn, bvaln, bgradn = _obstacles(p, Xn, obs, omask, self.safe)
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
        lam_c = critic(sign, S(row, "ffn"))
        own = [2 * v for v in _matvec(Pm, en)]
        if self.safe:
            own = [x + y for x, y in zip(own, maths.t2v(maths.einv_top(Xn[2], en, g, w, CASADI), S(row, "bgradn")))]
        last = tp[1]
        term = own + [0] * (nz - 4)
        SL.set(row, "lam", [ca.if_else(last, x, y) for x, y in zip(term, lam_c)])
        out["B2"] = fn("B2", row)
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
        cn, sn = ca.cos(Xn[2]), ca.sin(Xn[2])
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
        WL.set(wrow, "Wa", [Wa[rr][cc] - step_a[rr] * sig[cc] for rr in range(2) for cc in range(nz)])
        WL.set(wrow, "ba", [Wf["ba"][k] - step_a[k] for k in range(2)])
        WL.set(wrow, "Wc", [Wc[rr][cc] - step_c[rr] * sig[cc] for rr in range(nz) for cc in range(nz)])
        WL.set(wrow, "bc", [Wf["bc"][k] - step_c[k] for k in range(nz)])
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
        for dst, src in (("X", "Xn"), ("L", "Ln"), ("e", "en"), ("se", "sen"), ("z", "zn"), ("sig", "sign"),
                         ("ff", "ffn"), ("bval", "bvaln"), ("bgrad", "bgradn")):
            SL.set(row, dst, S(row, src))
        out["C"] = fn("C", row, wrow)
        return out

    # ---- code generation
    def _build(self, phases: dict[str, ca.Function]) -> None:
        gen = ca.CodeGenerator("dlpc_sweep.c", {"with_header": False, "casadi_real": "double",
                                                "casadi_int": "long long int"})
        for f in phases.values():
            gen.add(f)
        SL, CL = self.state_fields, self.const_fields
        fs = list(phases.values())
        puts = []
        for name, segs in self._segments.items():
            body = "".join(f"  memcpy(row + {o}, out + {j}, sizeof(double) * {n});\n" for o, j, n in segs)
            puts.append(f"static void put_{name}(double* row, const double* out) {{\n{body}}}\n")
        source = gen.dump() + _DRIVER.format(PUTS="".join(puts),
            S=SL.total, WN=self.weight_fields.total, C=CL.total, G=self.gather_len, K=max(self.K, 0),
            NIW=max(1, *(f.sz_iw() for f in fs)), NW=max(1, *(f.sz_w() for f in fs)),
            NARG=max(6, *(f.sz_arg() for f in fs)), NRES=max(2, *(f.sz_res() for f in fs)),
            LAME=SL.offset["lam_e"], LAM=SL.offset["lam"], MASK=CL.offset["mask"], OFF_X=SL.offset["X"],
            OFF_E=SL.offset["e"], OFF_XN=SL.offset["Xn"], OFF_EXPORT=SL.offset["en"], LEN_EXPORT=self.export_len,
            MON=SL.offset["mon"], COST=SL.offset["cost"], FAILED=SL.offset["failed"], U0=SL.offset["u0"],
            NP_SUM=NUMPY_SUM_C)
        lib, p = compile_library(source, "dlpc_sweep"), ctypes.c_void_p
        self._sweep = load_c_function(lib, "dlpc_sweep", ctypes.c_int,
                                      [ctypes.c_longlong, ctypes.c_longlong, p, p, p, p, p, p, p, p, ctypes.c_int])
        self._policy = load_c_function(lib, "dlpc_policy", ctypes.c_int,
                                       [ctypes.c_longlong, p, p, p, p, p, p, ctypes.c_int])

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


class BoundSweep:
    """A :class:`SweepKernel` bound to one team: the packed weights ``W`` [n,WN] (updated in place),
    the neighbour indices [n,K], the static constants (``a``, ``mask``, ``b``, ``w``, ``g``, ``P``),
    the parameter vector and the discounts γ^t, t = 0..N; state, constant and gather buffers are
    allocated once and their addresses computed once (small teams are call-overhead bound)."""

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
        self.gat = np.empty((n, kernel.gather_len))
        self.nbr = np.ascontiguousarray(nbr, dtype=np.int64)
        self.prm = np.ascontiguousarray(prm, dtype=np.float64)
        self.disc = np.ascontiguousarray(discounts, dtype=np.float64)
        self.summary = np.zeros(9)  # the sweep's team figures (see the C driver's summarise)
        self._ptr = [x.ctypes.data for x in (self.st, self.W, self.cst, self.gat, self.nbr, self.prm, self.disc,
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
        st, W, cst, gat, nbr, prm, disc, summary = self._ptr
        if self.kernel._sweep(self.n, self.horizon, st, W, cst, gat, nbr, prm, disc, summary, threads):
            raise MemoryError("the compiled DLPC sweep could not allocate its scratch memory")

    def policy(self, threads: int = 1) -> None:
        """The actor at the loaded state into :attr:`u0` (no learning)."""
        st, W, cst, gat, nbr, prm, *_ = self._ptr
        if self.kernel._policy(self.n, st, W, cst, gat, nbr, prm, threads):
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
