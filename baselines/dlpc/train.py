"""Offline DLPC training: the online learner run over many randomised episodes with shared weights.

Each episode starts every robot from the current shared weights, runs the online learner on an
episode of the scenario family (start poses randomised by the env's ``start_noise`` /
``heading_noise``, seeded by ``seed + episode``), and then takes the team's mean weights as the new
shared weights (weights sharing). Before the first episode and after every one, the shared weights
are evaluated: one episode from the scenario's own start, learning online as deployed; the checkpoint
holds the best evaluated weights (the lowest mean consensus error of Eq. 38 among evaluations without
a collision or an obstacle-clearance violation; while none is clean, the lowest overall), written
atomically whenever they improve, with every evaluation in its metadata. ``resume`` continues from a
checkpoint's (best) weights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import formation_env
from formation_env.registry import resolve_scenario
from formation_env.rollout import consensus_errors, episode_metrics, run_episode

from .checkpoint import load_checkpoint, save_checkpoint
from .config import DLPCConfig
from .controller import DLPCController

__all__ = ["TrainResult", "train", "evaluate_weights"]


@dataclass(frozen=True)
class TrainResult:
    """Where the checkpoint went, the last training episode's figures and the best evaluation."""

    checkpoint: Path
    episodes: int
    training_steps: int
    last_mean_consensus_error: float
    last_iae: dict[str, Any]
    gamma_a_max: float
    gamma_c_max: float
    retries: int
    reinitialisations: int
    best_episode: int = 0
    best_evaluation: dict[str, Any] | None = None


def evaluate_weights(scenario, weights: dict, config: DLPCConfig, max_neighbours: int | None) -> dict[str, Any]:
    """One episode from the scenario's own start with ``weights`` (shared), learning online, seed 0:
    mean consensus error [m], summed table IAE, closest obstacle clearance [m], collisions, and
    whether it is clean (no collision, clearance ≥ 0)."""
    env = formation_env.parallel_env(scenario=scenario, max_neighbours=max_neighbours)
    try:
        policy = DLPCController(scenario, weights=weights, config=config)
        m = episode_metrics(run_episode(env, policy, seed=0))
    finally:
        env.close()
    clearance = m["min_obstacle_clearance"]
    return {"mean_consensus_error": m["mean_consensus_error"],
            "iae_total": float(sum(v["x"] + v["y"] for v in m["iae"].values())),
            "min_obstacle_clearance": clearance, "collisions": m["collisions"],
            "clean": bool(m["collisions"] == 0 and clearance >= 0)}


def _rank(ev: dict[str, Any]) -> tuple[bool, float]:
    e = ev["mean_consensus_error"]
    return (not ev["clean"], e if math.isfinite(e) else math.inf)


def train(scenario: str | Path, *, episodes: int = 20, seed: int = 0, out: str | Path | None = None,
          resume: str | Path | None = None, config: DLPCConfig | None = None, start_noise: float = 0.25,
          heading_noise: float = 0.3, progress: bool = True) -> TrainResult:
    """Train shared DLPC weights on ``scenario``; returns where the checkpoint went and the last figures."""
    from tqdm.auto import tqdm

    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    sc = resolve_scenario(scenario)
    family = sc.name
    steps0 = episodes0 = 0
    if resume is not None:
        doc = load_checkpoint(resume)
        if doc["scenario_family"] != family:
            raise ValueError(f"checkpoint {resume} was trained on {doc['scenario_family']!r}, not {family!r}")
        cfg = config or DLPCConfig.from_dict(doc["config"])
        policy = DLPCController(sc, weights=resume, config=cfg.training)
        steps0, episodes0 = doc["training_steps"], doc["episodes"]
    else:
        cfg = config or DLPCConfig()
        if cfg.seed != seed:
            cfg = cfg.with_(seed=seed)
        policy = DLPCController(sc, config=cfg.training)
    out_path = Path(out) if out is not None else Path("out") / "dlpc" / f"{family}.dlpc"
    env = formation_env.parallel_env(scenario=sc, start_noise=start_noise, heading_noise=heading_noise,
                                     max_neighbours=policy.k_obs or None)
    steps = steps0
    running = math.nan
    stats: dict[str, Any] = {}
    metrics: dict[str, Any] = {}
    gamma_a = gamma_c = 0.0
    retries = reinits = 0
    k_obs = policy.k_obs or None

    def save(weights, evaluations, best_episode, episodes_done):
        save_checkpoint(out_path, weights, config=cfg, max_neighbours=policy.k_model, scenario_family=family,
                        training_steps=steps, episodes=episodes_done,
                        extra={"running_formation_error": running, "seed": seed, "best_episode": best_episode,
                               "evaluations": evaluations})

    best_weights = policy.shared_weights()
    evaluations = [dict(evaluate_weights(sc, best_weights, cfg, k_obs), episode=episodes0)]
    best = evaluations[0]
    save(best_weights, evaluations, episodes0, episodes0)
    with tqdm(total=episodes, desc=f"dlpc {family}", unit="ep", disable=not progress) as bar:
        for k in range(episodes):
            log = run_episode(env, policy, seed=seed + episodes0 + k)
            stats = policy.statistics()
            metrics = episode_metrics(log)
            err = float(np.linalg.norm(consensus_errors(log), axis=-1).mean())
            running = err if math.isnan(running) else 0.8 * running + 0.2 * err
            steps += log.steps
            gamma_a, gamma_c = max(gamma_a, stats["gamma_a_max"]), max(gamma_c, stats["gamma_c_max"])
            retries += stats["retries"]
            reinits += stats["reinitialisations"]
            shared = policy.shared_weights()
            policy.set_initial_weights(shared)
            ev = dict(evaluate_weights(sc, shared, cfg, k_obs), episode=episodes0 + k + 1)
            evaluations.append(ev)
            if _rank(ev) < _rank(best):
                best, best_weights = ev, shared
            save(best_weights, evaluations, best["episode"], episodes0 + k + 1)
            bar.set_postfix(err=f"{running:.3f}", eval=f"{ev['mean_consensus_error']:.3f}",
                            best=f"{best['mean_consensus_error']:.3f}", Gc=f"{stats['gamma_c_max']:.2f}")
            bar.update()
    env.close()
    return TrainResult(out_path, episodes0 + episodes, steps, metrics.get("mean_consensus_error", math.nan),
                       metrics.get("iae", {}), gamma_a, gamma_c, retries, reinits, best["episode"], best)
