"""Environment throughput: env steps per second with random actions, at several team sizes."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from formation_env.dynamics import PARALLEL_MIN_BATCH, PLANTS
from formation_env.env import FormationEnv
from formation_env.generator import generate_scenario
from formation_env.numbers import check_choice, check_int, check_real
from wmr_infra.native import resolve_threads

from .contention import SETTINGS, busy_core

__all__ = ["ThroughputConfig", "measure_throughput"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ThroughputConfig:
    """Settings of the throughput benchmark.

    Attributes
    ----------
    robots : team sizes to measure
    plant : ``"dynamic"`` or ``"kinematic"``
    min_seconds : time spent in ``env.step`` per team size (at least ``min_steps`` steps)
    min_steps : minimum number of timed steps per team size
    seed : seed of the scenario generator, the env and the random actions
    threads : the env's ``threads`` (None: its default, :func:`wmr_infra.native.default_threads`)
    contention : measure every size three ways (:data:`benchmarks.contention.SETTINGS`): on one
        thread, with ``threads``, and with ``threads`` while the benchmark keeps one core busy
    """

    robots: tuple[int, ...] = (3, 100, 1000)
    plant: str = "dynamic"
    min_seconds: float = 2.0
    min_steps: int = 50
    seed: int = 0
    threads: int | None = None
    contention: bool = False

    def __post_init__(self) -> None:
        owner = "ThroughputConfig"
        try:
            robots = tuple(self.robots)
        except TypeError:
            robots = ()
        if not robots:
            raise ValueError(f"{owner}.robots must be a non-empty sequence of team sizes, got {self.robots!r}")
        object.__setattr__(self, "robots", tuple(check_int(owner, f"robots[{i}]", n, 1) for i, n in enumerate(robots)))
        check_choice(owner, "plant", self.plant, PLANTS)
        object.__setattr__(self, "min_seconds", check_real(owner, "min_seconds", self.min_seconds, positive=True))
        object.__setattr__(self, "min_steps", check_int(owner, "min_steps", self.min_steps, 1))
        object.__setattr__(self, "seed", check_int(owner, "seed", self.seed, 0))
        if self.threads is not None:
            object.__setattr__(self, "threads", check_int(owner, "threads", self.threads, 1))


def _one_size(n: int, cfg: ThroughputConfig, threads: int | None = None) -> dict:
    # 20 s episodes (200 steps): random torques random-walk the speeds, so longer episodes would
    # measure robots far outside any realistic speed range (which the integrator sub-steps finely).
    scenario = generate_scenario(n, shape="grid", graph="ring", obstacles=2, seed=cfg.seed, plant=cfg.plant,
                                 duration=20.0)
    env = FormationEnv(scenario, plant=cfg.plant, threads=threads)
    env.reset(seed=cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    high = env.action_space(env.possible_agents[0]).high
    batch = 64
    timed, steps = 0.0, 0
    while timed < cfg.min_seconds or steps < cfg.min_steps:
        actions = (rng.uniform(-1.0, 1.0, (batch, n, 2)) * high).astype(np.float32)
        dicts = [dict(zip(env.possible_agents, a)) for a in actions]
        for act in dicts:
            if not env.agents:
                env.reset()  # not timed
            t0 = time.perf_counter()
            env.step(act)
            timed += time.perf_counter() - t0
            steps += 1
    env.close()
    rate = steps / timed
    return {"robots": n, "plant": cfg.plant, "threads": resolve_threads(threads) if n >= PARALLEL_MIN_BATCH else 1,
            "steps_per_s": rate, "robot_steps_per_s": rate * n}


def measure_throughput(cfg: ThroughputConfig, progress: bool = True) -> list[dict]:
    """Measure env steps/s (time inside ``env.step`` only) for each team size of ``cfg``.

    Returns one record per size (and setting, with ``contention``): ``{"robots", "plant", "threads",
    "steps_per_s", "robot_steps_per_s"}``, plus ``"setting"`` and ``"busy_core"`` with ``contention``.
    """
    from tqdm.auto import tqdm

    settings = SETTINGS if cfg.contention else (("default", False, False),)
    results = []
    for n in tqdm(cfg.robots, desc="throughput", unit="size", disable=not progress):
        for label, single, busy in settings:
            with busy_core(busy):
                record = _one_size(int(n), cfg, 1 if single else cfg.threads)
            if cfg.contention:
                record.update(setting=label, busy_core=busy)
            results.append(record)
            logger.info("n=%d (%s): %.0f steps/s", n, label, record["steps_per_s"])
    return results
