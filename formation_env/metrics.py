"""Formation metrics, vectorised over robots and over any leading (time) axes.

Shapes: positions ``(..., n, 2)``, headings ``(..., n)``, offsets ``(..., n, 2)`` or ``(n, 2)``,
leader positions ``(..., 2)``. Graph sums are products with the Laplacian from
:func:`graph_operator` (dense or sparse), so one code path serves 3 and 10,000 robots.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import laplacian as csgraph_laplacian
from scipy.spatial import cKDTree

from .graph import as_csr

__all__ = [
    "graph_operator",
    "disagreement",
    "consensus_error",
    "add_leader_term",
    "obstacle_offsets",
    "body_frame_abs",
    "table_error",
    "iae",
    "obstacle_distances",
    "min_inter_robot_distance",
    "robot_contacts",
    "contact_pairs",
    "onsets",
    "pairwise_wins",
]

DENSE_LIMIT = 256
"""Teams up to this size use dense graph operators (faster for small n); larger ones use CSR."""
CONTACT_DENSE_LIMIT = 16
"""Teams up to this size find robot contacts from all n² distances (cheaper than building a k-d tree);
larger ones query a :class:`scipy.spatial.cKDTree`."""


def graph_operator(adjacency: Any) -> np.ndarray | sp.csr_matrix:
    """The Laplacian ``L = diag(A·1) − A`` as the fastest operator: dense for small teams, CSR otherwise."""
    a = as_csr(adjacency)
    lap = csgraph_laplacian(a, use_out_degree=True)  # row sums: a_ij weighs what robot i receives from j
    return lap.toarray() if a.shape[0] <= DENSE_LIMIT else sp.csr_matrix(lap)


def disagreement(xi: np.ndarray, laplacian: np.ndarray | sp.spmatrix) -> np.ndarray:
    """``Σ_j a_ij (ξ_i − ξ_j) = (L ξ)_i`` for ξ of shape ``(..., n, d)``; returns the same shape."""
    if xi.ndim == 2:
        return laplacian @ xi
    moved = np.moveaxis(xi, -2, 0)
    flat = moved.reshape(moved.shape[0], -1)
    return np.moveaxis((laplacian @ flat).reshape(moved.shape), 0, -2)


def consensus_error(positions: np.ndarray, offsets: np.ndarray, leader_position: np.ndarray,
                    laplacian: np.ndarray | sp.spmatrix, leader_gains: np.ndarray) -> np.ndarray:
    """Distributed formation error of Eq. 38 (world frame, leader term included), ``(..., n, 2)`` [m].

    ``e_i = Σ_j a_ij((p_i − p_j) − (Δ_i − Δ_j)) + b_i((p_i − p_L) − Δ_i)``; ``laplacian`` from
    :func:`graph_operator` of the control graph.
    """
    xi = positions - offsets
    return add_leader_term(disagreement(xi, laplacian), xi, leader_position, leader_gains)


def add_leader_term(dis: np.ndarray, xi: np.ndarray, leader_position: np.ndarray,
                    leader_gains: np.ndarray) -> np.ndarray:
    """``dis_i + b_i (ξ_i − p_L)``: the leader term of Eq. 38 added to a disagreement ``(..., n, 2)``."""
    return dis + leader_gains[:, None] * (xi - np.asarray(leader_position)[..., None, :])


_FLIP = np.array([1.0, -1.0])
_FLIP.flags.writeable = False


def body_frame_abs(d: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """``|R(θ)ᵀ d|`` per component for world vectors d ``(..., n, 2)`` and headings given by cos, sin ``(..., n)``:
    ``[|cos·d_x + sin·d_y|, |cos·d_y − sin·d_x|]`` (the second as ``cos·d_y + sin·(−d_x)``, the same number)."""
    out = cos[..., None] * d
    out += sin[..., None] * (d[..., ::-1] * _FLIP)
    return np.abs(out, out=out)


def table_error(positions: np.ndarray, headings: np.ndarray, offsets: np.ndarray,
                laplacian: np.ndarray | sp.spmatrix) -> np.ndarray:
    """The dissertation tables' metric (fidelity §5): ``|R(θ_i)ᵀ Σ_j a_ij((p_i − p_j) − (Δ_i − Δ_j))|``.

    Per component in robot i's body frame (x longitudinal, y lateral), leader term omitted;
    ``laplacian`` of the *metric* graph. Returns ``(..., n, 2)`` [m].
    """
    d = disagreement(positions - offsets, laplacian)
    return body_frame_abs(d, np.cos(headings), np.sin(headings))


def iae(errors: np.ndarray, dt: float) -> np.ndarray:
    """Integral of absolute error, ``dt · Σ_t |e(t)|`` over the first axis: ``(T, ...)`` → ``(...)``."""
    return dt * np.abs(errors).sum(axis=0)


def obstacle_offsets(positions: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Vectors from each robot's point C to each obstacle centre, ``(..., n, m, 2)`` [m].

    ``obstacles`` has rows ``[x, y, radius]`` (m, 3).
    """
    return obstacles[:, :2] - positions[..., :, None, :]


def obstacle_distances(positions: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Distances from each robot's point C to each obstacle centre, ``(..., n, m)`` [m]."""
    return np.linalg.norm(obstacle_offsets(positions, obstacles), axis=-1)


def min_inter_robot_distance(positions: np.ndarray) -> float:
    """Smallest distance between two robots' points C over all leading axes [m] (inf for n < 2)."""
    pos = np.asarray(positions, dtype=float)
    n = pos.shape[-2]
    if n < 2:
        return float("inf")
    flat = pos.reshape(-1, n, 2)
    if n <= 64:
        d = np.linalg.norm(flat[:, :, None, :] - flat[:, None, :, :], axis=-1)
        d[:, np.arange(n), np.arange(n)] = np.inf
        return float(d.min())
    return float(min(cKDTree(p).query(p, k=2)[0][:, 1].min() for p in flat))


def robot_contacts(positions: np.ndarray, radius: float) -> np.ndarray:
    """Boolean (n,) flags of robots within ``2 · radius`` of another robot (positions (n, 2) [m])."""
    n = positions.shape[0]
    hit = np.zeros(n, dtype=bool)
    if radius <= 0 or n < 2:
        return hit
    reach = 2.0 * radius
    if n <= CONTACT_DENSE_LIMIT:
        diff = positions[:, None, :] - positions[None, :, :]
        close = np.square(diff).sum(axis=2) <= reach**2
        return close.sum(axis=1) > 1  # every robot is within range of itself
    hit[cKDTree(positions).query_pairs(reach, output_type="ndarray").ravel()] = True
    return hit


def contact_pairs(positions: np.ndarray, radius: float) -> set[tuple[int, int]]:
    """Pairs ``(i, j)``, i < j, of robots within ``2 · radius`` of each other (positions (n, 2) [m])."""
    n = positions.shape[0]
    if radius <= 0 or n < 2:
        return set()
    return {(int(i), int(j)) for i, j in cKDTree(positions).query_pairs(2.0 * radius, output_type="ndarray")}


def onsets(flags: np.ndarray) -> int:
    """Number of False → True transitions along the first (time) axis of boolean ``flags`` (T, ...),
    a flag already True at t = 0 counting as one."""
    flags = np.asarray(flags, dtype=bool)
    if flags.shape[0] == 0:
        return 0
    return int(flags[0].sum() + (flags[1:] & ~flags[:-1]).sum())


def pairwise_wins(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per matched run, 1 where ``a`` is lower than ``b``, 0 where higher, ½ on a tie (equal to a
    relative 1e-12); a non-finite value loses to a finite one and ties with another non-finite one."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    fa, fb = np.isfinite(a), np.isfinite(b)
    scale = np.maximum(np.abs(a), np.abs(b))
    with np.errstate(invalid="ignore"):
        tie = np.abs(a - b) <= 1e-12 * np.where(scale > 0, scale, 1.0)
        wins = np.where(tie, 0.5, (a < b).astype(float))
    return np.where(fa & fb, wins, np.where(fa == fb, 0.5, fa.astype(float)))
