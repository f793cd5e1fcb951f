"""A dense SQP for small NLPs, generated as C: the default compiled solve of the NMPC's layers.

CasADi can generate C for its ``sqpmethod`` only with the ``qrqp`` QP solver, whose sparse QR of the
whole KKT matrix is refactorised at every active-set change; on the formation NLP (20 variables,
≈ 30 constraints) that is most of a solve. This module generates the NLP's derivatives with CasADi
and solves each QP with a dense dual active-set method instead:

* every iteration evaluates f, g, ∇f, the Jacobian J of g and the Hessian H of the Lagrangian
  (the ``hess_lag`` option's function when given, else the exact one), all from one generated call;
* H + δI is factorised by Cholesky, δ = 0 if H is positive definite, else growing from 1e-6·(1 +
  max |H_ii|) by factors of 10 (a convexified step where the exact Hessian is indefinite);
* the QP ``min ½dᵀHd + ∇fᵀd`` s.t. ``lbx − x ≤ d ≤ ubx − x``, ``lbg − g ≤ J d ≤ ubg − g`` is solved by
  Goldfarb and Idnani's dual method (D. Goldfarb, A. Idnani, *Math. Programming* 27, 1983): from the
  unconstrained minimiser it adds the most violated constraint and drops those whose multiplier
  would turn negative; the active set's projections come from a Householder QR of L⁻¹N (N: active
  constraint normals, L: the Cholesky factor), recomputed at each change (the sets are small);
* the step is taken along an ℓ1 merit function ``f + σ·(constraint violation)`` with σ ≥ 1.1·‖λ‖∞,
  Armijo backtracking (c₁ = 1e-4, factor 0.8, at most 3 reductions, compared with the largest of the
  last 4 merit values; the last trial step is taken when none passes), the multipliers moved by the
  same fraction towards the QP's;
* it stops when ``primal infeasibility < tol_pr`` and ``‖∇f + Jᵀλ_g + λ_x‖∞ < tol_du`` (the test of
  ``sqpmethod``), after ``max_iter`` iterations, when a QP is infeasible, or when a step is shorter
  than 1e-10.

The generated function has the calling convention of a CasADi function with the inputs and outputs of
:class:`controllers.compiled.CompiledSQP` (``x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0`` → ``x, g,
lam_x, lam_g, kkt``), so it is bound and checked the same way. Multipliers follow CasADi's sign
convention (positive at an upper bound). The code keeps no state between calls: each bound robot's
work arrays hold everything.
"""

from __future__ import annotations

import ctypes
from typing import Any

import casadi as ca
import numpy as np

from wmr_infra.native import compile_library, load_c_function

from .compiled import _BoundCompiled

__all__ = ["DenseSQP", "OPTIONS"]

_NAME = "nmpc_dsqp"
_INPUTS = ("x0", "p", "lbx", "ubx", "lbg", "ubg", "lam_x0", "lam_g0")

OPTIONS: tuple[str, ...] = ("max_iter", "tol_pr", "tol_du", "hess_lag")
"""The ``sqpmethod`` options the dense SQP reads; the others concern CasADi's own SQP only."""

_SOURCE = r"""
#include <math.h>
#include <string.h>

#define NX %(nx)d
#define NG %(ng)d
#define NC (NX + NG)                 /* constraints: the variable bounds, then the rows of g */
#define MAX_ITER %(max_iter)d
#define E_ARG %(e_arg)d
#define E_RES %(e_res)d
#define F_ARG %(f_arg)d
#define F_RES %(f_res)d
#define FN_IW %(fn_iw)d
#define FN_W %(fn_w)d
static const double TOL_PR = %(tol_pr)r, TOL_DU = %(tol_du)r;

/* scratch: doubles */
#define W_X 0
#define W_LG (W_X + NX)
#define W_LX (W_LG + NG)
#define W_G (W_LX + NX)
#define W_GF (W_G + NG)
#define W_J (W_GF + NX)
#define W_H (W_J + NG * NX)
#define W_L (W_H + NX * NX)
#define W_D (W_L + NX * NX)
#define W_LAM (W_D + NX)
#define W_LO (W_LAM + NC)
#define W_HI (W_LO + NC)
#define W_B (W_HI + NC)
#define W_QR (W_B + NX * NX)
#define W_U (W_QR + NX * NX)
#define W_V (W_U + NX + 1)
#define W_Z (W_V + NX)
#define W_T (W_Z + NX)
#define W_RD (W_T + NX)
#define W_BETA (W_RD + NX)
#define W_R (W_BETA + NX)
#define W_XT (W_R + NX)
#define W_GT (W_XT + NX)
#define W_FN (W_GT + NG)
#define W_SIZE (W_FN + FN_W)
/* scratch: integers (the active set), then the generated functions' */
#define IW_ACT 0
#define IW_FN (IW_ACT + NX)
#define IW_SIZE (IW_FN + FN_IW)

int dsqp_work(long long* sz_arg, long long* sz_res, long long* sz_iw, long long* sz_w) {
  *sz_arg = 8; *sz_res = 5; *sz_iw = IW_SIZE; *sz_w = W_SIZE;
  return 0;
}

/* a_c . v for constraint c (a variable bound or a row of the column-major NG x NX Jacobian J) */
static double dsqp_dot(const double* J, int c, const double* v) {
  if (c < NX) return v[c];
  double s = 0.0;
  for (int j = 0; j < NX; ++j) s += J[(c - NX) + NG * j] * v[j];
  return s;
}

/* y = L^-1 b (L lower triangular, column-major) and x = L^-T y, in place */
static void dsqp_lsolve(const double* L, double* b) {
  for (int j = 0; j < NX; ++j) {
    b[j] /= L[j + NX * j];
    for (int i = j + 1; i < NX; ++i) b[i] -= L[i + NX * j] * b[j];
  }
}
static void dsqp_ltsolve(const double* L, double* b) {
  for (int j = NX - 1; j >= 0; --j) {
    double s = b[j];
    for (int i = j + 1; i < NX; ++i) s -= L[i + NX * j] * b[i];
    b[j] = s / L[j + NX * j];
  }
}

/* Cholesky H + delta I = L L^T; 0 on success, 1 when a pivot is not positive */
static int dsqp_chol(const double* H, double delta, double* L) {
  for (int j = 0; j < NX; ++j) {
    for (int i = j; i < NX; ++i) L[i + NX * j] = H[i + NX * j] + (i == j ? delta : 0.0);
  }
  for (int j = 0; j < NX; ++j) {
    double d = L[j + NX * j];
    for (int k = 0; k < j; ++k) d -= L[j + NX * k] * L[j + NX * k];
    if (!(d > 1e-14)) return 1;
    d = sqrt(d);
    L[j + NX * j] = d;
    for (int i = j + 1; i < NX; ++i) {
      double s = L[i + NX * j];
      for (int k = 0; k < j; ++k) s -= L[i + NX * k] * L[j + NX * k];
      L[i + NX * j] = s / d;
    }
  }
  return 0;
}

/* the normal n = sign * a_c of active constraint k = 2c + side (side 1: the upper bound, sign -1), as L^-1 n */
static void dsqp_normal(const double* J, const double* L, long long k, double* out) {
  int c = (int)(k / 2);
  double sign = (k %% 2) ? -1.0 : 1.0;
  if (c < NX) {
    memset(out, 0, NX * sizeof(double));
    out[c] = sign;
  } else {
    for (int j = 0; j < NX; ++j) out[j] = sign * J[(c - NX) + NG * j];
  }
  dsqp_lsolve(L, out);
}

/* slack of active-set candidate k at d: a_c d - lo (lower) or hi - a_c d (upper) */
static double dsqp_slack(const double* J, const double* lo, const double* hi, long long k, const double* d) {
  int c = (int)(k / 2);
  double v = dsqp_dot(J, c, d);
  return (k %% 2) ? hi[c] - v : v - lo[c];
}

/* Goldfarb-Idnani dual active set for min 1/2 d'Hd + q'd, lo <= a_c d <= hi (H = L L^T).
   Writes d and the multipliers lam (NC, CasADi's signs); 0: solved, 1: infeasible, 2: iteration limit. */
static int dsqp_qp(const double* L, const double* q, const double* J, const double* lo, const double* hi,
                   double* d, double* lam, double* w, long long* act) {
  double *B = w + W_B, *A = w + W_QR, *u = w + W_U, *v = w + W_V, *z = w + W_Z, *t = w + W_T;
  double *rd = w + W_RD, *beta = w + W_BETA, *r = w + W_R;
  int na = 0;
  for (int i = 0; i < NX; ++i) d[i] = -q[i];
  dsqp_lsolve(L, d);
  dsqp_ltsolve(L, d);
  for (int iter = 0; iter < 10 * NC + 10; ++iter) {
    /* the most violated constraint not in the active set */
    long long p = -1;
    double worst = 0.0;
    for (long long k = 0; k < 2 * NC; ++k) {
      int c = (int)(k / 2);
      double bound = (k %% 2) ? hi[c] : lo[c];
      if (isinf(bound)) continue;
      int in = 0;
      for (int j = 0; j < na; ++j) in |= (act[j] / 2 == k / 2);  /* (an active side rules out its opposite) */
      if (in) continue;
      double s = dsqp_slack(J, lo, hi, k, d);
      if (s < -1e-12 * (1.0 + fabs(bound)) && s < worst) { worst = s; p = k; }
    }
    if (p < 0) {
      memset(lam, 0, NC * sizeof(double));
      for (int j = 0; j < na; ++j) lam[act[j] / 2] = (act[j] %% 2) ? u[j] : -u[j];
      return 0;
    }
    double up = 0.0;
    dsqp_normal(J, L, p, v);  /* v = L^-1 n+ */
    for (;;) {
      /* QR of B = L^-1 N; t = the part of v orthogonal to range(B), r = B^+ v */
      memcpy(A, B, (size_t)na * NX * sizeof(double));
      for (int k = 0; k < na; ++k) {
        double* a = A + NX * k;
        double s = 0.0;
        for (int i = k; i < NX; ++i) s += a[i] * a[i];
        double nrm = sqrt(s), alpha = a[k] > 0 ? -nrm : nrm;
        rd[k] = alpha;
        if (nrm == 0.0) { beta[k] = 0.0; continue; }
        a[k] -= alpha;
        double vv = s - 2.0 * alpha * (a[k] + alpha) + alpha * alpha;
        /* vv = |x - alpha e1|^2 = s - 2 alpha x_k + alpha^2 with x_k = a[k] + alpha */
        beta[k] = vv > 0.0 ? 2.0 / vv : 0.0;
        for (int j = k + 1; j < na; ++j) {
          double* b = A + NX * j;
          double tau = 0.0;
          for (int i = k; i < NX; ++i) tau += a[i] * b[i];
          tau *= beta[k];
          for (int i = k; i < NX; ++i) b[i] -= tau * a[i];
        }
      }
      memcpy(t, v, NX * sizeof(double));
      for (int k = 0; k < na; ++k) {
        const double* a = A + NX * k;
        double tau = 0.0;
        for (int i = k; i < NX; ++i) tau += a[i] * t[i];
        tau *= beta[k];
        for (int i = k; i < NX; ++i) t[i] -= tau * a[i];
      }
      for (int k = na - 1; k >= 0; --k) {  /* R r = (Q^T v)[0:na] */
        double s = t[k];
        for (int j = k + 1; j < na; ++j) s -= A[k + NX * j] * r[j];
        r[k] = s / rd[k];
      }
      for (int k = 0; k < na; ++k) t[k] = 0.0;
      for (int k = na - 1; k >= 0; --k) {
        const double* a = A + NX * k;
        double tau = 0.0;
        for (int i = k; i < NX; ++i) tau += a[i] * t[i];
        tau *= beta[k];
        for (int i = k; i < NX; ++i) t[i] -= tau * a[i];
      }
      double tt = 0.0, vv = 0.0;
      for (int i = 0; i < NX; ++i) { tt += t[i] * t[i]; vv += v[i] * v[i]; }
      int dependent = tt <= 1e-20 * vv;
      memcpy(z, t, NX * sizeof(double));
      dsqp_ltsolve(L, z);  /* primal step direction z = L^-T t */
      double t1 = INFINITY, t2 = INFINITY;
      int drop = -1;
      for (int j = 0; j < na; ++j) {
        if (r[j] > 0.0 && u[j] / r[j] < t1) { t1 = u[j] / r[j]; drop = j; }
      }
      if (!dependent) t2 = -dsqp_slack(J, lo, hi, p, d) / tt;
      if (!(t1 < INFINITY) && !(t2 < INFINITY)) return 1;  /* (NaN normals included) */
      double step = t2 <= t1 ? t2 : t1;
      if (!dependent) for (int i = 0; i < NX; ++i) d[i] += step * z[i];
      for (int j = 0; j < na; ++j) u[j] -= step * r[j];
      up += step;
      if (!dependent && t2 <= t1) {
        act[na] = p;
        memcpy(B + NX * na, v, NX * sizeof(double));
        u[na] = up;
        ++na;
        break;
      }
      if (drop < 0) return 1;
      for (int j = drop; j + 1 < na; ++j) {
        act[j] = act[j + 1];
        u[j] = u[j + 1];
        memcpy(B + NX * j, B + NX * (j + 1), NX * sizeof(double));
      }
      --na;
    }
  }
  return 2;
}

/* the l1 constraint violation of x (bounds) and g (rows) */
static double dsqp_violation(const double* x, const double* g, const double* lbx, const double* ubx,
                             const double* lbg, const double* ubg, int max_norm) {
  double s = 0.0;
  for (int i = 0; i < NX + NG; ++i) {
    double v = i < NX ? x[i] : g[i - NX];
    double lo = i < NX ? lbx[i] : lbg[i - NX], hi = i < NX ? ubx[i] : ubg[i - NX];
    double e = lo - v > v - hi ? lo - v : v - hi;
    if (e > 0.0) s = max_norm ? (e > s ? e : s) : s + e;
  }
  return s;
}

int %(name)s(const double** arg, double** res, long long* iw, double* w, int mem) {
  const double *x0 = arg[0], *p = arg[1], *lbx = arg[2], *ubx = arg[3], *lbg = arg[4], *ubg = arg[5];
  const double *lx0 = arg[6], *lg0 = arg[7];
  double *x = w + W_X, *lg = w + W_LG, *lx = w + W_LX, *g = w + W_G, *gf = w + W_GF, *J = w + W_J, *H = w + W_H;
  double *L = w + W_L, *d = w + W_D, *lam = w + W_LAM, *lo = w + W_LO, *hi = w + W_HI;
  double *xt = w + W_XT, *gt = w + W_GT, *fw = w + W_FN;
  long long* fiw = iw + IW_FN;
  double f = 0.0, sigma = 0.0, merits[4];
  int n_merits = 0, short_step = 0;
  const double* ea[E_ARG > F_ARG ? E_ARG : F_ARG];
  double* er[E_RES > F_RES ? E_RES : F_RES];
  (void)mem;
  memcpy(x, x0, NX * sizeof(double));
  memcpy(lx, lx0, NX * sizeof(double));
  memcpy(lg, lg0, NG * sizeof(double));
  double pr = INFINITY, du = INFINITY;
  for (int it = 0;; ++it) {
    ea[0] = x; ea[1] = p; ea[2] = lg;
    er[0] = &f; er[1] = g; er[2] = gf; er[3] = J; er[4] = H;
    if (dsqp_eval(ea, er, fiw, fw, 0)) return 1;
    pr = dsqp_violation(x, g, lbx, ubx, lbg, ubg, 1);
    du = 0.0;
    for (int j = 0; j < NX; ++j) {
      double s = gf[j] + lx[j];
      for (int i = 0; i < NG; ++i) s += J[i + NG * j] * lg[i];
      if (fabs(s) > du || s != s) du = s != s ? NAN : fabs(s);
    }
    if ((pr < TOL_PR && du < TOL_DU) || it >= MAX_ITER || short_step || !isfinite(f) || !isfinite(du)) break;
    double scale = 1.0;
    for (int j = 0; j < NX; ++j) if (fabs(H[j + NX * j]) > scale - 1.0) scale = 1.0 + fabs(H[j + NX * j]);
    int factored = !dsqp_chol(H, 0.0, L);
    for (double delta = 1e-6 * scale; !factored && delta < 1e12 * scale; delta *= 10.0)
      factored = !dsqp_chol(H, delta, L);
    if (!factored) break;  /* no finite regularisation (a non-finite H): stop unconverged */
    for (int c = 0; c < NC; ++c) {
      double v = c < NX ? x[c] : g[c - NX];
      lo[c] = (c < NX ? lbx[c] : lbg[c - NX]) - v;
      hi[c] = (c < NX ? ubx[c] : ubg[c - NX]) - v;
    }
    if (dsqp_qp(L, gf, J, lo, hi, d, lam, w, iw + IW_ACT)) break;  /* infeasible QP: stop unconverged */
    /* l1 merit line search */
    double lmax = 0.0, dmax = 0.0, slope = 0.0;
    for (int c = 0; c < NC; ++c) if (fabs(lam[c]) > lmax) lmax = fabs(lam[c]);
    for (int j = 0; j < NX; ++j) { slope += gf[j] * d[j]; if (fabs(d[j]) > dmax) dmax = fabs(d[j]); }
    if (1.1 * lmax > sigma) sigma = 1.1 * lmax;
    double viol = dsqp_violation(x, g, lbx, ubx, lbg, ubg, 0);
    double merit = f + sigma * viol;
    merits[n_merits %% 4] = merit;
    ++n_merits;
    double ref = merit;
    for (int k = 0; k < (n_merits < 4 ? n_merits : 4); ++k) if (merits[k] > ref) ref = merits[k];
    slope -= sigma * viol;
    double step = 1.0;
    for (int ls = 0;; ++ls) {
      for (int j = 0; j < NX; ++j) xt[j] = x[j] + step * d[j];
      double ft = 0.0;
      ea[0] = xt; ea[1] = p;
      er[0] = &ft; er[1] = gt;
      if (dsqp_fg(ea, er, fiw, fw, 0)) return 1;
      double mt = ft + sigma * dsqp_violation(xt, gt, lbx, ubx, lbg, ubg, 0);
      if (mt <= ref + 1e-4 * step * slope || ls >= 3) break;
      step *= 0.8;
    }
    for (int j = 0; j < NX; ++j) {
      x[j] += step * d[j];
      lx[j] += step * (lam[j] - lx[j]);
    }
    for (int i = 0; i < NG; ++i) lg[i] += step * (lam[NX + i] - lg[i]);
    short_step = step * dmax < 1e-10;
  }
  double total = f;
  for (int j = 0; j < NX; ++j) total += x[j] + lx[j];
  for (int i = 0; i < NG; ++i) total += g[i] + lg[i];
  total += du;
  if (res[0]) memcpy(res[0], x, NX * sizeof(double));
  if (res[1]) memcpy(res[1], g, NG * sizeof(double));
  if (res[2]) memcpy(res[2], lx, NX * sizeof(double));
  if (res[3]) memcpy(res[3], lg, NG * sizeof(double));
  if (res[4]) { res[4][0] = pr; res[4][1] = du; res[4][2] = total; }
  return 0;
}
"""


def _functions(nlp: dict[str, Any], hess_lag: ca.Function | None) -> tuple[ca.Function, ca.Function]:
    """``dsqp_eval(x, p, λ_g) → f, g, ∇f, J (dense), H (dense)`` and ``dsqp_fg(x, p) → f, g``."""
    x, p, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
    sym = ca.MX if isinstance(x, ca.MX) else ca.SX
    lam_g = sym.sym("lam_g", int(g.numel()))
    if hess_lag is not None:
        hess = hess_lag(x, p, 1.0, lam_g)
    else:
        hess = ca.hessian(f + ca.dot(lam_g, g), x)[0]
    evaluate = ca.Function("dsqp_eval", [x, p, lam_g],
                           [f, g, ca.gradient(f, x), ca.densify(ca.jacobian(g, x)), ca.densify(hess)])
    return evaluate, ca.Function("dsqp_fg", [x, p], [f, g])


class DenseSQP:
    """An NLP's dense SQP solve (module doc) as compiled C, interchangeable with
    :class:`controllers.compiled.CompiledSQP`.

    Parameters
    ----------
    nlp : ``{"x", "p", "f", "g"}`` expressions (SX or MX)
    opts : ``sqpmethod`` options: :data:`OPTIONS` are read (defaults: ``max_iter`` 50, ``tol_pr`` and
        ``tol_du`` 1e-6, the exact Hessian); the others are ``sqpmethod``'s own and do not apply

    Raises ``RuntimeError`` when the code cannot be built (no C compiler).
    """

    def __init__(self, nlp: dict[str, Any], opts: dict[str, Any]) -> None:
        self.tol_pr = float(opts.get("tol_pr", 1e-6))
        self.tol_du = float(opts.get("tol_du", 1e-6))
        self.max_iter = int(opts.get("max_iter", 50))
        if self.max_iter < 0:
            raise ValueError(f"max_iter must be >= 0, got {self.max_iter}")
        evaluate, fg = _functions(nlp, opts.get("hess_lag"))
        self.inputs: tuple[str, ...] = _INPUTS
        gen = ca.CodeGenerator(f"{_NAME}.c", {"with_header": False, "casadi_real": "double",
                                              "casadi_int": "long long int"})
        gen.add(evaluate)
        gen.add(fg)
        nx, ng = int(nlp["x"].numel()), int(nlp["g"].numel())
        source = gen.dump() + _SOURCE % {
            "name": _NAME, "nx": nx, "ng": ng, "max_iter": self.max_iter, "tol_pr": self.tol_pr,
            "tol_du": self.tol_du, "e_arg": evaluate.sz_arg(), "e_res": evaluate.sz_res(), "f_arg": fg.sz_arg(),
            "f_res": fg.sz_res(), "fn_iw": max(evaluate.sz_iw(), fg.sz_iw(), 1),
            "fn_w": max(evaluate.sz_w(), fg.sz_w(), 1)}
        self.path = compile_library(source, _NAME, (("-O2",),))
        self.function = load_c_function(self.path, _NAME, ctypes.c_int, [ctypes.c_void_p] * 4 + [ctypes.c_int],
                                        hold_gil=True)
        sizes = [ctypes.c_longlong() for _ in range(4)]
        work = load_c_function(self.path, "dsqp_work", ctypes.c_int, [ctypes.c_void_p] * 4)
        work(*[ctypes.byref(s) for s in sizes])
        self.work = tuple(s.value for s in sizes)

    def bind(self, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray],
             name: str = _NAME) -> _BoundCompiled:
        """An evaluator on the solver-shaped buffers ``inputs`` (x0, p, lbx, …) and ``outputs`` (x, g, …);
        ``name`` is used in logs."""
        return _BoundCompiled(self, inputs, outputs, name)
