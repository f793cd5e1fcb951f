"""How the family trainers summarise evaluation episodes and choose a checkpoint (DLPC and PPO alike)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from formation_env.metrics import pairwise_wins

__all__ = ["episode_summary", "selection_rank"]


def episode_summary(results: Sequence[dict[str, Any]], *, sums: Sequence[str] = (),
                    means: Sequence[str] = ()) -> dict[str, Any]:
    """Figures of a set of episodes (empty: ``{}``): the means of ``mean_consensus_error`` and
    ``final_consensus_error`` [m] (inf if a final error is not finite), the summed ``collisions``,
    the smallest ``min_obstacle_clearance`` [m], ``per_scenario_final`` and ``per_scenario_mean`` (the
    final and the mean consensus errors in order), and the sums of ``sums`` and the means of ``means``
    (further keys of every episode)."""
    if not results:
        return {}
    final = np.array([r["final_consensus_error"] for r in results])
    out: dict[str, Any] = {
        "mean_consensus_error": float(np.mean([r["mean_consensus_error"] for r in results])),
        "final_consensus_error": float(final.mean()) if np.isfinite(final).all() else math.inf,
        "collisions": int(sum(r["collisions"] for r in results)),
        "min_obstacle_clearance": float(min(r["min_obstacle_clearance"] for r in results)),
    }
    out.update({k: int(sum(r[k] for r in results)) for k in sums})
    out.update({k: float(np.mean([r[k] for r in results])) for k in means})
    out["per_scenario_final"] = final.tolist()
    out["per_scenario_mean"] = [float(r["mean_consensus_error"]) for r in results]
    return out


def selection_rank(summary: dict[str, Any], baseline: dict[str, Any] | None = None) -> tuple[bool, float, float]:
    """Sort key of an evaluation (lower is better): runs without a collision first; then, given the
    ``baseline``'s evaluation on the same scenarios, the larger share of scenarios where the final
    consensus error is below the baseline's (:func:`~formation_env.metrics.pairwise_wins`; a
    scale-free figure, where the mean is led by the largest teams' errors); then the lower mean final
    consensus error."""
    e = summary["final_consensus_error"]
    share = 0.0
    if baseline is not None:
        mine, theirs = np.asarray(summary["per_scenario_final"]), np.asarray(baseline["per_scenario_final"])
        if mine.shape != theirs.shape:
            raise ValueError(f"the evaluation has {mine.size} scenarios, its baseline {theirs.size}")
        share = float(pairwise_wins(mine, theirs).mean())
    return summary["collisions"] > 0, -share, e if math.isfinite(e) else math.inf
