"""The ideal world's per-step computations of :class:`~formation_env.team.TeamKernel` in one compiled call.

For a team with neither a communication nor a sensing model nor moving obstacles, what :meth:`TeamKernel.frame`,
:meth:`TeamKernel.observe` and :meth:`TeamKernel.reward` compute with many small numpy operations
is computed here by one C loop over the copies and robots: the consensus errors, the tables' metric,
collisions, clearances and the observation array. Robots near each other are found by sorting them
into square cells (sized to the team's density, at most the sensing radius or the contact distance)
and looking, for each robot, at rings of cells around its own until no robot further away can be
among its nearest or touch it. The C code follows the numpy code operation by
operation; they agree to round-off (a test holds them equal on generated teams), and since both the
single env and the vector env use it, E copies still give, bit for bit, the numbers of E single envs.
The source is fixed (a team's tables are passed in), so one library serves every team.
"""

from __future__ import annotations

import ctypes
import functools
import threading
from typing import Any

import numpy as np
import scipy.sparse as sp

from wmr_infra.native import load_exact

from .layout import LEADER, NEARBY, NEIGHBOUR, OBS_NEARBY, OBS_NEIGHBOUR, OBS_OBSTACLE, OBSTACLE, OWN

__all__ = ["NativeFrame"]


_HEADER = ("n", "nx", "m", "slots", "nearby", "used", "dim", "dynamic", "full", "metric", "nnz", "metric_nnz",
           "own_pos", "own_head", "own_vel", "own_off", "own_err", "lead", "lead_rel", "lead_shared",
           "nb", "nb_rel", "ob", "ob_rel", "ob_safe", "nr", "nr_mask", "nr_rel")
"""The integer header's fields, in order (the C enum below)."""

_SOURCE = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef long long i64;
enum { %(enum)s, H_COUNT };
#define NB_W %(nb_w)d
#define OB_W %(ob_w)d
#define NR_W %(nr_w)d

/* Put candidate (v, j) into the ascending list (key, idx) of length *len and capacity cap, ordered by
   value and then by index (the order of a stable sort of the values in index order). */
static void insert(i64* idx, double* key, int* len, int cap, i64 j, double v) {
  int p = *len;
  while (p > 0 && (v < key[p - 1] || (v == key[p - 1] && j < idx[p - 1]))) --p;
  if (p >= cap) return;
  int last = *len < cap ? *len : cap - 1;
  for (int q = last; q > p; --q) { idx[q] = idx[q - 1]; key[q] = key[q - 1]; }
  idx[p] = j; key[p] = v;
  if (*len < cap) ++*len;
}

/* (ay, ax) before (by, bx) in row-major cell order */
static int before(double ay, double ax, double by, double bx) { return ay < by || (ay == by && ax < bx); }

/* order[0..n) sorted by cell (row cy, then column cx), stably (bottom-up merge sort; tmp: n entries). */
static void sort_cells(i64* order, i64* tmp, const double* cy, const double* cx, i64 n) {
  for (i64 i = 0; i < n; ++i) order[i] = i;
  for (i64 width = 1; width < n; width *= 2) {
    for (i64 lo = 0; lo < n; lo += 2 * width) {
      i64 mid = lo + width < n ? lo + width : n, hi = lo + 2 * width < n ? lo + 2 * width : n;
      i64 a = lo, b = mid, o = lo;
      while (a < mid && b < hi)
        tmp[o++] = before(cy[order[b]], cx[order[b]], cy[order[a]], cx[order[a]]) ? order[b++] : order[a++];
      while (a < mid) tmp[o++] = order[a++];
      while (b < hi) tmp[o++] = order[b++];
    }
    memcpy(order, tmp, sizeof(i64) * n);
  }
}

/* The first position of the sorted order whose cell is not before (row, col). */
static i64 first_cell(const i64* order, const double* cy, const double* cx, i64 n, double row, double col) {
  i64 lo = 0, hi = n;
  while (lo < hi) {
    i64 mid = lo + (hi - lo) / 2;
    if (before(cy[order[mid]], cx[order[mid]], row, col)) lo = mid + 1; else hi = mid;
  }
  return lo;
}

/* (L xi)_i of the CSR Laplacian (indptr, indices, data), summed in index order as scipy's product. */
static void graph_sum(const i64* indptr, const i64* indices, const double* data, const double* xi, i64 i,
                      double* s0, double* s1) {
  double a = 0.0, b = 0.0;
  for (i64 q = indptr[i]; q < indptr[i + 1]; ++q) {
    a += data[q] * xi[2 * indices[q]];
    b += data[q] * xi[2 * indices[q] + 1];
  }
  *s0 = a; *s1 = b;
}

int team_frame(i64 E, const i64* h, const double* c, const i64* ix, const float* tmpl,
               const double* x, const double* applied, const double* offsets, i64 off_stride,
               const double* lead, const double* msg, const double* obst,
               float* obs, double* cons, double* table, unsigned char* coll, double* clear) {
  const i64 n = h[H_n], nx = h[H_nx], m = h[H_m], K = h[H_slots], k = h[H_nearby], used = h[H_used];
  const i64 D = h[H_dim], nnz = h[H_nnz], mnnz = h[H_metric_nnz];
  const double radius = c[0], sensing = c[1];
  const double* d = c + 2;
  const double* w2b = d + n;
  const double* b = w2b + 4 * n;
  const double* lap = b + n;
  const double* mlap = lap + nnz;
  const double* mask = mlap + mnnz;
  const double* safe = mask + n * K;
  const i64* nbr = ix;
  const i64* indptr = nbr + n * K;
  const i64* indices = indptr + n + 1;
  const i64* mindptr = indices + nnz;
  const i64* mindices = mindptr + n + 1;
  const i64 kk = k > 0 ? k : 1, mm = m > 0 ? m : 1;
  double* fw = malloc(sizeof(double) * (n * 6 + n * 2 + n * 2 + 2 * n + n * mm + n * kk + mm));
  i64* iw = malloc(sizeof(i64) * (3 * n + n * kk + mm));
  if (!fw || !iw) { free(fw); free(iw); return 1; }
  double *own = fw, *cs = own + n * 6, *xi = cs + n * 2, *cx = xi + n * 2, *cy = cx + n, *clr = cy + n;
  double *near_key = clr + n * mm, *ob_key = near_key + n * kk;
  i64 *order = iw, *tmp = order + n, *near_idx = tmp + 2 * n, *ob_idx = near_idx + n * kk;
  const double reach2 = (2.0 * radius) * (2.0 * radius);
  const double reach_all = sensing > 2.0 * radius ? sensing : 2.0 * radius;
  const double seen2 = sensing * sensing * (1.0 + 1e-9);  /* (a bound: the test is on the distance) */
  for (i64 e = 0; e < E; ++e) {
    const double* xe = x + e * n * nx;
    const double* off = offsets + e * off_stride;
    const double* pl = lead + e * 3;
    const double* me = msg + e * 7;
    float* oe = obs + e * n * D;
    double* ce = cons + e * n * 2;
    double* te = table + e * n * 2;
    unsigned char* ke = coll + e * n;
    double* le = clear + e * n;
    memcpy(oe, tmpl, sizeof(float) * n * D);
    double lo0 = INFINITY, lo1 = INFINITY, hi0 = -INFINITY, hi1 = -INFINITY;
    for (i64 i = 0; i < n; ++i) {
      const double* xr = xe + i * nx;
      double co = cos(xr[2]), si = sin(xr[2]), v, w;
      if (h[H_dynamic]) {
        const double* W = w2b + 4 * i;
        v = xr[3] * W[0] + xr[4] * W[2];
        w = xr[3] * W[1] + xr[4] * W[3];
      } else {
        v = applied[(e * n + i) * 2]; w = applied[(e * n + i) * 2 + 1];
      }
      cs[2 * i] = co; cs[2 * i + 1] = si;
      own[6 * i] = xr[0]; own[6 * i + 1] = xr[1];
      own[6 * i + 2] = v * co - d[i] * w * si;
      own[6 * i + 3] = v * si + d[i] * w * co;
      own[6 * i + 4] = off[2 * i]; own[6 * i + 5] = off[2 * i + 1];
      xi[2 * i] = xr[0] - off[2 * i]; xi[2 * i + 1] = xr[1] - off[2 * i + 1];
      lo0 = fmin(lo0, xr[0]); lo1 = fmin(lo1, xr[1]); hi0 = fmax(hi0, xr[0]); hi1 = fmax(hi1, xr[1]);
      float* o = oe + i * D;
      o[h[H_own_pos]] = (float)xr[0]; o[h[H_own_pos] + 1] = (float)xr[1];
      o[h[H_own_head]] = (float)co; o[h[H_own_head] + 1] = (float)si;
      o[h[H_own_vel]] = (float)v; o[h[H_own_vel] + 1] = (float)w;
      o[h[H_own_off]] = (float)off[2 * i]; o[h[H_own_off] + 1] = (float)off[2 * i + 1];
    }
    for (i64 i = 0; i < n; ++i) {  /* (L xi)_i, then e_i = (L xi)_i + b_i (xi_i - p_L) */
      double s0, s1;
      graph_sum(indptr, indices, lap, xi, i, &s0, &s1);
      ce[2 * i] = s0 + b[i] * (xi[2 * i] - pl[0]);
      ce[2 * i + 1] = s1 + b[i] * (xi[2 * i + 1] - pl[1]);
      if (h[H_metric]) graph_sum(mindptr, mindices, mlap, xi, i, &s0, &s1);
      double co = cs[2 * i], si = cs[2 * i + 1];
      te[2 * i] = fabs(co * s0 + si * s1);
      te[2 * i + 1] = fabs(co * s1 + si * (-s0));
      float* o = oe + i * D;
      o[h[H_own_err]] = (float)ce[2 * i]; o[h[H_own_err] + 1] = (float)ce[2 * i + 1];
      /* the leader block: its message relative to the own position (zeros unless pinned) */
      double has = b[i] > 0 ? 1.0 : 0.0;
      float* lb = o + h[H_lead];
      lb[h[H_lead_rel]] = (float)(has * (me[0] - xe[i * nx]));
      lb[h[H_lead_rel] + 1] = (float)(has * (me[1] - xe[i * nx + 1]));
      for (int q = 0; q < 5; ++q) lb[h[H_lead_shared] + q] = (float)(has * me[2 + q]);
      /* the neighbour slots: p_j - p_i, pdot_j - pdot_i, Delta_j - Delta_i (x the slot mask) */
      for (i64 s = 0; s < K; ++s) {
        const double* oj = own + 6 * nbr[i * K + s];
        float* slot = o + h[H_nb] + s * NB_W + h[H_nb_rel];
        for (int q = 0; q < 6; ++q) {
          double rel = oj[q] - own[6 * i + q];
          slot[q] = (float)(h[H_full] ? rel : rel * mask[i * K + s]);
        }
      }
    }
    /* robots within reach of each other (contacts within 2 r, nearby robots within the sensing
       radius): robots sorted into square cells (about four robots to a cell where they are spread
       evenly, between 1/8 of that reach and all of it), each robot looking at rings of cells around
       its own until nothing further away can matter */
    double area = (hi0 - lo0) * (hi1 - lo1), cell = reach_all * (1.0 + 1e-6);
    if (n > 1 && area > 0 && isfinite(area)) cell = fmin(cell, fmax(2.0 * sqrt(area / (double)n), cell / 8.0));
    double cols = 0.0, rows = 0.0;
    int finite = 1;
    for (i64 i = 0; i < n; ++i) {
      cx[i] = floor((own[6 * i] - lo0) / cell);
      cy[i] = floor((own[6 * i + 1] - lo1) / cell);
      finite = finite && isfinite(cx[i]) && isfinite(cy[i]);
      cols = fmax(cols, cx[i] + 1.0); rows = fmax(rows, cy[i] + 1.0);
    }
    /* where the cells are few (robots spread evenly, every position finite), a table of where each cell
       starts in the sorted order (a counting sort, as stable as the merge sort); else binary searches */
    i64 W = (i64)cols, *start = NULL;
    if (finite && n > 0 && rows * cols <= 4.0 * (double)n + 64.0)
      start = calloc((size_t)((i64)rows * W + 2), sizeof(i64));
    if (start) {
      for (i64 i = 0; i < n; ++i) ++start[(i64)cy[i] * W + (i64)cx[i] + 2];
      for (i64 q = 2; q <= (i64)rows * W + 1; ++q) start[q] += start[q - 1];
      for (i64 i = 0; i < n; ++i) order[start[(i64)cy[i] * W + (i64)cx[i] + 1]++] = i;
    } else {
      sort_cells(order, tmp, cy, cx, n);
    }
    for (i64 i = 0; i < n; ++i) {
      int len = 0, hit = 0;
      i64* ni = near_idx + i * kk;
      double* nk = near_key + i * kk;
      for (i64 ring = 0;; ++ring) {
        for (i64 dr = -ring; dr <= ring; ++dr) {
          double row = cy[i] + (double)dr;
          int edge = dr == -ring || dr == ring;  /* a whole row of the ring, else its two end cells */
          for (int side = 0; side < (edge ? 1 : 2); ++side) {
            double c0 = edge || side == 0 ? cx[i] - (double)ring : cx[i] + (double)ring;
            double c1 = edge ? cx[i] + (double)ring : c0;
            i64 r = 0, stop = 0;
            if (start) {  /* the cells (row, c0..c1) inside the table */
              if (row >= 0 && row < rows && c1 >= 0 && c0 < cols) {
                r = start[(i64)row * W + (i64)fmax(c0, 0.0)];
                stop = start[(i64)row * W + (i64)fmin(c1, cols - 1.0) + 1];
              }
            } else {
              r = first_cell(order, cy, cx, n, row, c0);
              stop = r;
              while (stop < n && cy[order[stop]] == row && cx[order[stop]] <= c1) ++stop;
            }
            for (; r < stop; ++r) {
              i64 j = order[r];
              if (j == i) continue;
              double dx = own[6 * j] - own[6 * i], dy = own[6 * j + 1] - own[6 * i + 1];
              double d2 = dx * dx + dy * dy;
              if (radius > 0 && d2 <= reach2) hit = 1;
              if (k > 0 && d2 <= seen2 && sqrt(d2) <= sensing) insert(ni, nk, &len, (int)k, j, d2);
            }
          }
        }
        double beyond = (double)ring * cell * (1.0 - 1e-9);  /* every robot not looked at is farther */
        int contacts_done = hit || !(radius > 0) || beyond >= 2.0 * radius;
        int nearby_done = k == 0 || beyond >= sensing || (len == k && nk[k - 1] < beyond * beyond);
        if (contacts_done && nearby_done) break;
      }
      double lo = INFINITY;
      for (i64 q = 0; q < m; ++q) {
        double dx = obst[3 * q] - own[6 * i], dy = obst[3 * q + 1] - own[6 * i + 1];
        clr[i * mm + q] = sqrt(dx * dx + dy * dy) - safe[q];
        if (q == 0 || clr[i * mm + q] < lo) lo = clr[i * mm + q];
      }
      if (m > 0 && lo < 0) hit = 1;
      ke[i] = (unsigned char)hit;
      le[i] = lo;
      float* o = oe + i * D;
      if (used > 0) {  /* the obstacle slots, nearest first by clearance */
        int olen = 0;
        for (i64 q = 0; q < m; ++q) insert(ob_idx, ob_key, &olen, (int)used, q, clr[i * mm + q]);
        for (i64 s = 0; s < used; ++s) {
          i64 q = m == 1 ? 0 : ob_idx[s];
          float* slot = o + h[H_ob] + s * OB_W;
          slot[h[H_ob_rel]] = (float)(obst[3 * q] - own[6 * i]);
          slot[h[H_ob_rel] + 1] = (float)(obst[3 * q + 1] - own[6 * i + 1]);
          if (m > 1) slot[h[H_ob_safe]] = (float)safe[q];
        }
      }
      for (int s = 0; s < len; ++s) {  /* the nearby robots within the sensing radius, nearest first */
        i64 j = ni[s];
        float* slot = o + h[H_nr] + s * NR_W;
        slot[h[H_nr_mask]] = 1.0f;
        for (int q = 0; q < 4; ++q) slot[h[H_nr_rel] + q] = (float)(own[6 * j + q] - own[6 * i + q]);
      }
    }
    free(start);
  }
  free(fw); free(iw);
  return 0;
}

void team_reward(i64 E, i64 n, const double* effort, double penalty, const double* cons,
                 const unsigned char* coll, const double* u, double* out) {
  for (i64 r = 0; r < E * n; ++r) {
    const double* w = effort + 2 * (r %% n);
    double e2 = cons[2 * r] * cons[2 * r] + cons[2 * r + 1] * cons[2 * r + 1];
    double ef = u[2 * r] * u[2 * r] * w[0] + u[2 * r + 1] * u[2 * r + 1] * w[1];
    out[r] = -(e2 + ef) - penalty * (double)coll[r];
  }
}
"""


@functools.lru_cache(maxsize=1)
def _library() -> tuple[Any, Any] | None:
    """The compiled ``team_frame`` and ``team_reward`` (once per process), or None when there is no compiler."""
    source = _SOURCE % {"enum": ", ".join(f"H_{name}" for name in _HEADER), "nb_w": OBS_NEIGHBOUR,
                        "ob_w": OBS_OBSTACLE, "nr_w": OBS_NEARBY}
    p, i64, dbl = ctypes.c_void_p, ctypes.c_longlong, ctypes.c_double
    frame = ("team_frame", ctypes.c_int, [i64, p, p, p, p, p, p, p, i64, p, p, p, p, p, p, p, p])
    return load_exact(source, "team", [frame, ("team_reward", None, [i64, i64, p, dbl, p, p, p, p])],
                      "the env's frame to native code")


class _Buffers:
    """Fixed input and output arrays of one batch size E, with their addresses bound into the calls'
    arguments once: a call copies its inputs in and its outputs out (cheaper than taking the
    addresses of fresh arrays: the caller keeps what it is given)."""

    def __init__(self, e: int, n: int, nx: int, dim: int, per_copy_offsets: bool) -> None:
        self.x, self.applied = np.zeros((e, n, nx)), np.zeros((e, n, 2))
        self.offsets = np.zeros((e, n, 2) if per_copy_offsets else (n, 2))
        self.lead, self.message, self.clipped = np.zeros((e, 3)), np.zeros((e, 7)), np.zeros((e, n, 2))
        self.obs = np.zeros((e, n, dim), dtype=np.float32)
        self.consensus, self.table = np.zeros((e, n, 2)), np.zeros((e, n, 2))
        self.collided, self.clearance, self.reward = np.zeros((e, n), dtype=bool), np.zeros((e, n)), np.zeros((e, n))
        self.stride = 2 * n if per_copy_offsets else 0

    def address(self, name: str) -> ctypes.c_void_p:
        return ctypes.c_void_p(getattr(self, name).ctypes.data)


class NativeFrame:
    """One team's tables for the compiled frame; :meth:`build` gives None where it does not apply."""

    def __init__(self, arrays: tuple[np.ndarray, ...], functions: tuple[Any, Any]) -> None:
        self._frame, self._reward = functions
        self._keep = arrays  # header, tables, neighbour indices, template, obstacles (the addresses point here)
        header = arrays[0]
        self.n, self.nx, self.dim = (int(header[_HEADER.index(key)]) for key in ("n", "nx", "dim"))
        self._constants = tuple(ctypes.c_void_p(a.ctypes.data) for a in arrays)
        self._buffers: dict[tuple[int, bool], tuple[_Buffers, tuple, tuple]] = {}
        self._effort = np.zeros((self.n, 2))  # the effort weights of every robot (copied in at each call)
        self._lock = threading.Lock()  # (the buffers are shared and the calls release the GIL)

    def __reduce__(self) -> tuple:  # (ctypes pointers do not pickle: rebuilt from the tables)
        return _restore, (self._keep,)

    @staticmethod
    def tables(kernel: Any) -> tuple[np.ndarray, ...]:
        """The C code's inputs that do not change: the integer header, the float tables (radii, look-
        aheads, wheel maps, leader gains, the Laplacians' entries, slot masks, safe radii), the integer
        tables (neighbour indices, the Laplacians' CSR structure), the observation template and the
        obstacles."""
        kr, lay, n = kernel, kernel.layout, kernel.n
        m = len(kr.obstacles)
        fields = {
            "n": n, "nx": kr.nx, "m": m, "slots": kr.n_slots, "nearby": kr.nearby_k, "used": kr.obstacle_slots_used,
            "dim": kr.obs_dim, "dynamic": kr.plant == "dynamic", "full": kr._slots_full,
            "metric": kr.metric_lap is not None,
            "own_pos": OWN["position"].start, "own_head": OWN["heading"].start, "own_vel": OWN["velocity"].start,
            "own_off": OWN["offset"].start, "own_err": OWN["error"].start, "lead": lay.leader.start,
            "lead_rel": LEADER["relative_position"].start, "lead_shared": LEADER["heading"].start,
            "nb": lay.neighbour_start, "nb_rel": NEIGHBOUR["relative_position"].start, "ob": lay.obstacle_start,
            "ob_rel": OBSTACLE["relative_position"].start, "ob_safe": OBSTACLE.index("safe_radius"),
            "nr": lay.nearby_start, "nr_mask": NEARBY.index("mask"), "nr_rel": NEARBY["relative_position"].start}
        d = np.broadcast_to(np.asarray(kr.d, dtype=float), (n,))
        w2b = np.broadcast_to(kr.wheel_to_body, (n, 2, 2))
        graphs = [sp.csr_matrix(lap) for lap in (kr.lap, kr.lap if kr.metric_lap is None else kr.metric_lap)]
        for g in graphs:
            g.sort_indices()  # (summed in index order, as scipy's product)
        fields.update(nnz=graphs[0].nnz, metric_nnz=graphs[1].nnz)
        header = np.array([int(fields[name]) for name in _HEADER], dtype=np.int64)
        tables = np.concatenate([[kr.robot_radius, kr.sensing_radius], d, w2b.ravel(), kr.b.ravel(), graphs[0].data,
                                 graphs[1].data, kr.nbr_mask.ravel(), np.asarray(kr.safe, dtype=float).ravel()])
        ints = np.concatenate([np.asarray(kr.nbr_index).ravel(), graphs[0].indptr, graphs[0].indices,
                               graphs[1].indptr, graphs[1].indices]).astype(np.int64)
        template = np.ascontiguousarray(kr._template, dtype=np.float32)
        obstacles = np.ascontiguousarray(kr.obstacles.reshape(-1, 3), dtype=np.float64) if m else np.zeros((1, 3))
        return header, tables, ints, template, obstacles

    @classmethod
    def build(cls, kernel: Any, config: Any) -> NativeFrame | None:
        """The compiled frame of ``kernel``'s team, or None: a world with communication, sensing or
        moving obstacles, ``config.backend == "casadi"``, or no C compiler."""
        sc = kernel.scenario
        if sc.comms is not None or sc.sensing is not None or sc.moving_obstacles or config.backend != "native":
            return None
        functions = _library()
        return None if functions is None else cls(cls.tables(kernel), functions)

    def _bound(self, e: int, per_copy_offsets: bool) -> tuple[_Buffers, tuple, tuple]:
        """The buffers of batch size ``e`` and the two calls' arguments (kept for the last few sizes)."""
        key = (e, per_copy_offsets)
        hit = self._buffers.pop(key, None)  # (re-inserted last: the least recently used go first)
        if hit is None:
            if len(self._buffers) >= _KEEP_SIZES:
                self._buffers.pop(next(iter(self._buffers)))
            b = _Buffers(e, self.n, self.nx, self.dim, per_copy_offsets)
            header, tables, nbr, template, obstacles = self._constants
            frame_args = (ctypes.c_longlong(e), header, tables, nbr, template, b.address("x"), b.address("applied"),
                          b.address("offsets"), ctypes.c_longlong(b.stride), b.address("lead"),
                          b.address("message"), obstacles, b.address("obs"), b.address("consensus"),
                          b.address("table"), b.address("collided"), b.address("clearance"))
            reward_args = (ctypes.c_longlong(e), ctypes.c_longlong(self.n), ctypes.c_void_p(self._effort.ctypes.data),
                           b.address("consensus"), b.address("collided"), b.address("clipped"), b.address("reward"))
            hit = (b, frame_args, reward_args)
        self._buffers[key] = hit
        return hit

    def frame(self, x: np.ndarray, applied: np.ndarray, offsets: np.ndarray, lead_pose: np.ndarray,
              message: np.ndarray) -> dict[str, Any]:
        """The frame of :meth:`TeamKernel.frame` that rewards and infos use (``consensus``, ``table``,
        ``collided``, ``clearance``), with the observations ``obs`` (E, n, D) of :meth:`TeamKernel.observe`
        for the leader ``message`` (E, 7); shapes as there."""
        with self._lock:
            b, args, _ = self._bound(x.shape[0], offsets.ndim == 3)
            b.x[...], b.applied[...], b.offsets[...], b.lead[...], b.message[...] = (x, applied, offsets, lead_pose,
                                                                                     message)
            if self._frame(*args):
                raise MemoryError(f"the compiled frame could not allocate its scratch memory for {x.shape[0]} copies")
            return {"consensus": b.consensus.copy(), "table": b.table.copy(), "collided": b.collided.copy(),
                    "clearance": b.clearance.copy(), "obs": b.obs.copy()}

    def reward(self, f: dict[str, Any], clipped: np.ndarray, effort_weight: np.ndarray, penalty: float) -> np.ndarray:
        """:meth:`TeamKernel.reward` (E, n) of a frame of :meth:`frame` for clipped inputs (E, n, 2)."""
        e = clipped.shape[0]
        with self._lock:
            self._effort[...] = effort_weight
            b, _, args = self._bound(e, (e, True) in self._buffers)  # (the frame's buffers of this size)
            b.consensus[...], b.collided[...], b.clipped[...] = f["consensus"], f["collided"], clipped
            self._reward(*args[:3], ctypes.c_double(penalty), *args[3:])
            return b.reward.copy()


_KEEP_SIZES = 8
"""Batch sizes whose buffers a :class:`NativeFrame` keeps (the least recently used go first)."""


def _restore(arrays: tuple[np.ndarray, ...]) -> NativeFrame | None:
    """A :class:`NativeFrame` from its tables (unpickling; None where this machine cannot compile it)."""
    functions = _library()
    return None if functions is None else NativeFrame(arrays, functions)
