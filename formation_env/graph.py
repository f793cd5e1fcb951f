"""Communication graph: weighted adjacency between robots and leader gains (pinning).

Convention: ``a_ij > 0`` means robot *i* receives robot *j*'s messages (j is an in-neighbour of i);
``b_i > 0`` means robot *i* receives the virtual leader. Assumptions 6/8 of the dissertation require
every robot to be reachable from the leader along such edges.

Adjacencies are handled as sparse matrices so that teams of 10,000 robots stay cheap; dense
array-likes are accepted everywhere.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order
from scipy.sparse.csgraph import laplacian as _csgraph_laplacian

from .numbers import REAL_KINDS, check_int, real_array

__all__ = [
    "as_csr",
    "validate_graph",
    "reachable_from_leader",
    "laplacian",
    "pinned_laplacian",
    "neighbour_table",
]


def as_csr(adjacency: Any, n: int | None = None, field: str = "adjacency") -> sp.csr_matrix:
    """Adjacency as a canonical CSR matrix (float, explicit zeros removed, sorted indices).

    Accepts a dense array-like ``(n, n)`` or a scipy sparse matrix. Raises ``ValueError`` on a
    non-square shape, a size other than ``n``, or NaN/inf entries.
    """
    if sp.issparse(adjacency):
        if adjacency.dtype.kind not in REAL_KINDS + "b":
            raise ValueError(f"{field} must be real numbers (float or integer), got dtype {adjacency.dtype}")
        a = sp.csr_matrix(adjacency, dtype=float)
    else:
        dense = real_array(adjacency, field, allow_bool=True)
        if dense.ndim != 2:
            raise ValueError(f"{field} must be a square n×n matrix, got shape {dense.shape}")
        a = sp.csr_matrix(dense)
    if a.shape[0] != a.shape[1]:
        raise ValueError(f"{field} must be a square n×n matrix, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{field} must be {n}×{n} for {n} robots, got shape {a.shape}")
    if not np.all(np.isfinite(a.data)):
        raise ValueError(f"{field} contains NaN or inf")
    a.eliminate_zeros()
    a.sort_indices()
    return a


def reachable_from_leader(adjacency: Any, leader_gains: Any) -> np.ndarray:
    """Boolean mask (n,) of robots that receive the leader's information, directly or through others."""
    a = as_csr(adjacency).tocoo()
    b = np.asarray(leader_gains, dtype=float)
    n = a.shape[0]
    # Information flows j -> i when a_ij > 0; node n is the leader, linked to every pinned robot.
    pinned = np.flatnonzero(b > 0)
    src = np.concatenate([a.col, np.full(pinned.size, n)])
    dst = np.concatenate([a.row, pinned])
    flow = sp.csr_matrix((np.ones(src.size), (src, dst)), shape=(n + 1, n + 1))
    order = breadth_first_order(flow, n, directed=True, return_predecessors=False)
    reached = np.zeros(n + 1, dtype=bool)
    reached[order] = True
    return reached[:n]


def validate_graph(adjacency: Any, leader_gains: Any, n: int | None = None) -> None:
    """Raise ``ValueError`` unless (A, b) is a valid leader-rooted communication graph.

    Checks: A square, finite, non-negative with a zero diagonal; b of length n, finite, non-negative;
    every robot reachable from the leader (the error names the unreachable robots).
    """
    a = as_csr(adjacency, n)
    b = np.asarray(leader_gains, dtype=float)
    if b.shape != (a.shape[0],):
        raise ValueError(f"leader_gains must have length {a.shape[0]}, got shape {b.shape}")
    if not np.all(np.isfinite(b)):
        raise ValueError("leader_gains contains NaN or inf")
    coo = a.tocoo()
    neg = coo.data < 0
    if neg.any():
        k = int(np.flatnonzero(neg)[0])
        raise ValueError(f"adjacency must be non-negative, got a[{coo.row[k]}][{coo.col[k]}] = {coo.data[k]}")
    if np.any(b < 0):
        i = int(np.flatnonzero(b < 0)[0])
        raise ValueError(f"leader_gains must be non-negative, got b[{i}] = {b[i]}")
    diag = coo.row == coo.col
    if diag.any():
        k = int(np.flatnonzero(diag)[0])
        raise ValueError(f"adjacency must have a zero diagonal, got a[{coo.row[k]}][{coo.row[k]}] = {coo.data[k]}")
    reached = reachable_from_leader(a, b)
    if not reached.all():
        missing = np.flatnonzero(~reached)
        names = ", ".join(f"robot_{i}" for i in missing[:20]) + (" …" if missing.size > 20 else "")
        raise ValueError(
            f"the leader cannot reach {names} through the communication graph "
            "(Assumptions 6/8: every robot needs a directed path from the leader)"
        )


def laplacian(adjacency: Any) -> np.ndarray:
    """Graph Laplacian L = diag(A·1) − A, dense, shape (n, n).

    Row sums (out-degree in scipy's terms: ``a_ij`` is an edge i → j there), since ``a_ij`` weighs
    what robot i receives from j.
    """
    lap = _csgraph_laplacian(as_csr(adjacency).toarray(), use_out_degree=True)
    return np.add(lap, 0.0, out=lap)  # the negated zeros off the diagonal: −0.0 → 0.0


def pinned_laplacian(adjacency: Any, leader_gains: Any) -> np.ndarray:
    """Γ = L + diag(b), dense, shape (n, n); non-singular iff every robot is reachable from the leader."""
    return laplacian(adjacency) + np.diag(np.asarray(leader_gains, dtype=float))


def neighbour_table(adjacency: Any, max_neighbours: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Padded in-neighbour table of the graph.

    Returns ``(index, weight)``, both shape ``(n, K)`` with K = ``max_neighbours`` (default: the
    largest in-degree); padded slots have index 0 and weight 0. In-neighbours are listed in index order.
    """
    a = as_csr(adjacency)
    n = a.shape[0]
    deg = np.diff(a.indptr)
    kmax = int(deg.max(initial=0))
    k = kmax if max_neighbours is None else check_int(None, "max_neighbours", max_neighbours, 0)
    if kmax > k:
        worst = int(np.argmax(deg))
        raise ValueError(f"max_neighbours={k} is smaller than the in-degree {deg[worst]} of robot_{worst}")
    index = np.zeros((n, k), dtype=np.intp)
    weight = np.zeros((n, k), dtype=float)
    rows = np.repeat(np.arange(n), deg)
    slots = np.arange(a.nnz) - np.repeat(a.indptr[:-1], deg)
    index[rows, slots] = a.indices
    weight[rows, slots] = a.data
    return index, weight
