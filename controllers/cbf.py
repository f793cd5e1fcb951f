"""Discrete-time control barrier functions (Eq. 47–48 and the tracking layer's DTCBF)."""

from __future__ import annotations

from typing import Any

import casadi as ca

__all__ = ["barrier", "dtcbf_chain"]


def barrier(p: Any, obstacles: Any, j: int) -> Any:
    """h(p) = ‖p − c_j‖ − d_safe,j for obstacle column j of ``obstacles`` (3 × m: x, y, d_safe)."""
    return ca.norm_2(p - obstacles[:2, j]) - obstacles[2, j]


def dtcbf_chain(start: Any, end: Any, obstacles: Any, m: int, substeps: int, gamma: Any) -> list[Any]:
    """DTCBF conditions along the straight segment start → end in ``substeps`` equal sub-steps.

    With P_s = start + (s / substeps)(end − start), returns the expressions
    ``h(P_s) − (1 − γ) h(P_{s−1})`` (required ≥ 0) for s = 1 … substeps and each of the m obstacles,
    ordered by sub-step, then obstacle.
    """
    prev = [barrier(start, obstacles, j) for j in range(m)]
    out = []
    for s in range(1, substeps + 1):
        p_s = start + (s / substeps) * (end - start)
        for j in range(m):
            h_s = barrier(p_s, obstacles, j)
            out.append(h_s - (1.0 - gamma) * prev[j])
            prev[j] = h_s
    return out
