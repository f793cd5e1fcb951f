"""Controller scaling: µs per robot per control step and peak memory at several team sizes.

Each team size runs in a fresh process (``spawn``), so its peak RSS is its own: a generated
scenario (ring graph, kinematic plant, 0.1 s steps), the controller in closed loop with the env,
``warmup`` untimed control steps, then ``steps`` timed calls of ``act`` (the env step is not
timed). Reported: median and p95 over the timed steps of (wall time of one ``act``) / robots, and the
process's peak resident set size.
"""

from __future__ import annotations

import multiprocessing as mp
import resource
import sys
import time
from dataclasses import dataclass

import numpy as np

__all__ = ["ScaleConfig", "measure_scale", "CONTROLLERS"]

CONTROLLERS = ("dlpc",)


@dataclass(frozen=True)
class ScaleConfig:
    """Settings: controller, team sizes, graph, timed and warm-up steps, torch threads, seed, and
    whether the Jacobians come from torch.func (``autodiff``) or from their closed form."""

    controller: str = "dlpc"
    robots: tuple[int, ...] = (100, 1000, 10000)
    graph: str = "ring"
    steps: int = 20
    warmup: int = 2
    threads: int = 1
    seed: int = 0
    autodiff: bool = True

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if self.graph not in ("ring", "random"):
            raise ValueError(f"graph must be 'ring' or 'random', got {self.graph!r}")
        if self.steps < 1 or self.warmup < 0 or self.threads < 1:
            raise ValueError("steps and threads must be positive, warmup non-negative")


def _peak_rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024) if sys.platform == "darwin" else peak / 1024


def _one_size(n: int, cfg: ScaleConfig) -> dict:
    import torch

    import formation_env
    from baselines.dlpc import DLPCConfig, DLPCController
    from formation_env.generator import generate_scenario

    torch.set_num_threads(cfg.threads)
    sc = generate_scenario(n, graph=cfg.graph, plant="kinematic", seed=cfg.seed,
                           duration=(cfg.steps + cfg.warmup + 1) * 0.1)
    env = formation_env.parallel_env(scenario=sc, threads=1)
    policy = DLPCController(sc, config=DLPCConfig(autodiff=cfg.autodiff))
    obs, _ = env.reset(seed=cfg.seed)
    times = []
    for k in range(cfg.warmup + cfg.steps):
        t0 = time.perf_counter()
        actions = policy.act(obs)
        dt = time.perf_counter() - t0
        if k >= cfg.warmup:
            times.append(dt)
        obs, *_ = env.step(actions)
    env.close()
    per = np.array(times) / n * 1e6
    stats = policy.statistics()
    return {"robots": n, "us_per_robot_step": {"median": float(np.median(per)), "p95": float(np.percentile(per, 95))},
            "peak_rss_mb": _peak_rss_mb(), "s_per_step_median": float(np.median(times)),
            "gamma_a_max": stats["gamma_a_max"], "gamma_c_max": stats["gamma_c_max"], "retries": stats["retries"],
            "reinitialisations": stats["reinitialisations"]}


def _worker(n: int, cfg: ScaleConfig, queue) -> None:
    try:
        queue.put(("ok", _one_size(n, cfg)))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        queue.put(("error", f"{type(exc).__name__}: {exc}"))


def measure_scale(cfg: ScaleConfig, progress: bool = True) -> dict:
    """Run every team size in its own process; returns the ``scale.json`` document."""
    from tqdm.auto import tqdm

    ctx = mp.get_context("spawn")
    results = []
    for n in tqdm(cfg.robots, desc=f"scale {cfg.controller}", unit="size", disable=not progress):
        queue = ctx.Queue()
        proc = ctx.Process(target=_worker, args=(n, cfg, queue))
        proc.start()
        status, value = queue.get()
        proc.join()
        if status != "ok":
            raise RuntimeError(f"{n} robots: {value}")
        results.append(value)
    return {"controller": cfg.controller, "graph": cfg.graph, "horizon": 10, "threads": cfg.threads,
            "jacobians": "torch.func" if cfg.autodiff else "closed-form",
            "timed_steps": cfg.steps, "results": results}
