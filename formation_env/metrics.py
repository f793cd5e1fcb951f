"""Formation metrics, vectorised over robots and over any leading (time) axes.

Shapes: positions ``(..., n, 2)``, headings ``(..., n)``, offsets ``(..., n, 2)`` or ``(n, 2)``,
leader positions ``(..., 2)``; neighbour tables ``index``/``weight`` of shape ``(n, K)`` from
:meth:`Scenario.neighbours`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "neighbour_sum",
    "consensus_error",
    "table_error",
    "iae",
    "obstacle_distances",
    "min_inter_robot_distance",
    "robot_contacts",
]


def neighbour_sum(values: np.ndarray, index: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """``Σ_j a_ij · values_j`` for every robot i: ``(..., n, d)`` → ``(..., n, d)``."""
    return np.einsum("nk,...nkd->...nd", weight, values[..., index, :])


def _disagreement(xi: np.ndarray, index: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """``Σ_j a_ij (ξ_i − ξ_j)`` for ξ = p − Δ."""
    return weight.sum(axis=1)[:, None] * xi - neighbour_sum(xi, index, weight)


def consensus_error(positions: np.ndarray, offsets: np.ndarray, leader_position: np.ndarray,
                    index: np.ndarray, weight: np.ndarray, leader_gains: np.ndarray) -> np.ndarray:
    """Distributed formation error of Eq. 38 (world frame, leader term included), ``(..., n, 2)`` [m].

    ``e_i = Σ_j a_ij((p_i − p_j) − (Δ_i − Δ_j)) + b_i((p_i − p_L) − Δ_i)``.
    """
    xi = positions - offsets
    lead = leader_gains[:, None] * (xi - np.asarray(leader_position)[..., None, :])
    return _disagreement(xi, index, weight) + lead


def table_error(positions: np.ndarray, headings: np.ndarray, offsets: np.ndarray,
                index: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """The dissertation tables' metric (recipe §5): ``|R(θ_i)ᵀ Σ_j a_ij((p_i − p_j) − (Δ_i − Δ_j))|``.

    Per component in robot i's body frame (x longitudinal, y lateral), leader term omitted;
    pass the *metric* neighbour tables. Returns ``(..., n, 2)`` [m].
    """
    d = _disagreement(positions - offsets, index, weight)
    c, s = np.cos(headings), np.sin(headings)
    out = np.empty_like(d)
    out[..., 0] = c * d[..., 0] + s * d[..., 1]
    out[..., 1] = c * d[..., 1] - s * d[..., 0]
    return np.abs(out, out=out)


def iae(errors: np.ndarray, dt: float) -> np.ndarray:
    """Integral of absolute error, ``dt · Σ_t |e(t)|`` over the first axis: ``(T, ...)`` → ``(...)``."""
    return dt * np.abs(errors).sum(axis=0)


def obstacle_distances(positions: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Distances from each robot's point C to each obstacle centre, ``(..., n, m)`` [m].

    ``obstacles`` has rows ``[x, y, radius]`` (m, 3).
    """
    return np.linalg.norm(positions[..., :, None, :] - obstacles[:, :2], axis=-1)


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
    """Boolean (n,) flags of robots within ``2 · radius`` of another robot (positions (n, 2))."""
    n = positions.shape[0]
    hit = np.zeros(n, dtype=bool)
    if radius <= 0 or n < 2:
        return hit
    if n <= 32:
        d2 = np.square(positions[:, None, :] - positions[None, :, :]).sum(axis=-1)
        np.fill_diagonal(d2, np.inf)
        return (d2 <= (2.0 * radius) ** 2).any(axis=1)
    pairs = cKDTree(positions).query_pairs(2.0 * radius, output_type="ndarray")
    hit[pairs.ravel()] = True
    return hit
