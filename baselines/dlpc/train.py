"""Offline DLPC training: the online learner run over many randomised episodes with shared weights.

Each episode starts every robot from the current shared weights, runs the online learner on an
episode of the scenario family (start poses randomised by the env's ``start_noise`` /
``heading_noise``, seeded by ``seed + episode``), and then takes the team's mean weights as the new
shared weights (weights sharing). The checkpoint is written atomically after every episode, so an
interrupted run can be resumed with ``resume``.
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

__all__ = ["TrainResult", "train"]


@dataclass(frozen=True)
class TrainResult:
    checkpoint: Path
    episodes: int
    training_steps: int
    last_mean_consensus_error: float
    last_iae: dict[str, Any]
    gamma_a_max: float
    gamma_c_max: float
    retries: int
    reinitialisations: int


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
        policy = DLPCController(sc, weights=resume, config=cfg)
        steps0, episodes0 = doc["training_steps"], doc["episodes"]
    else:
        cfg = config or DLPCConfig()
        if cfg.seed != seed:
            cfg = cfg.with_(seed=seed)
        policy = DLPCController(sc, config=cfg)
    out_path = Path(out) if out is not None else Path("out") / "dlpc" / f"{family}.dlpc"
    env = formation_env.parallel_env(scenario=sc, start_noise=start_noise, heading_noise=heading_noise,
                                     max_neighbours=policy.k_obs or None)
    steps = steps0
    running = math.nan
    stats: dict[str, Any] = {}
    metrics: dict[str, Any] = {}
    gamma_a = gamma_c = 0.0
    retries = reinits = 0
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
            policy.set_initial_weights(policy.shared_weights())
            save_checkpoint(out_path, policy.shared_weights(), config=cfg, max_neighbours=policy.k_model,
                            scenario_family=family, training_steps=steps, episodes=episodes0 + k + 1,
                            extra={"running_formation_error": running, "seed": seed})
            bar.set_postfix(err=f"{running:.3f}", Gc=f"{stats['gamma_c_max']:.2f}")
            bar.update()
    env.close()
    return TrainResult(out_path, episodes0 + episodes, steps, metrics.get("mean_consensus_error", math.nan),
                       metrics.get("iae", {}), gamma_a, gamma_c, retries, reinits)
