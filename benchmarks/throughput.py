"""Environment throughput: env steps per second with random actions, at several team sizes, and the
vector env's robot-steps per second at many copies of a scenario beside the single env's."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from formation_env.dynamics import PARALLEL_MIN_BATCH, PLANTS
from formation_env.env import FormationEnv
from formation_env.generator import generate_scenario
from formation_env.numbers import check_choice, check_int, check_real
from formation_env.registry import resolve_scenario
from formation_env.vector import FormationVectorEnv
from wmr_infra.native import resolve_threads

from .contention import SETTINGS, busy_core

__all__ = ["ThroughputConfig", "VectorThroughputConfig", "measure_throughput", "measure_vector_throughput"]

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
    agents, rng = env.possible_agents, np.random.default_rng(cfg.seed)
    steps, timed = _timed_steps(env.step, (n, 2), env.action_space(agents[0]).high, cfg, rng,
                                convert=lambda a: dict(zip(agents, a)), untimed=lambda: env.agents or env.reset())
    env.close()
    rate = steps / timed
    return {"robots": n, "plant": cfg.plant, "threads": resolve_threads(threads) if n >= PARALLEL_MIN_BATCH else 1,
            "steps_per_s": rate, "robot_steps_per_s": rate * n}


def _timed_steps(step: Callable[[Any], Any], shape: tuple[int, ...], high: np.ndarray, cfg: Any,
                 rng: np.random.Generator, convert: Callable[[np.ndarray], Any] | None = None,
                 untimed: Callable[[], Any] | None = None) -> tuple[int, float]:
    """Steps and seconds [s] inside ``step`` under uniformly random float32 actions of ``shape`` within
    ``±high`` (drawn and passed through ``convert`` 64 steps at a time, outside the timing; ``untimed``
    runs before each step, outside it too), for ``cfg.min_seconds`` and ``cfg.min_steps``."""
    timed, steps = 0.0, 0
    while timed < cfg.min_seconds or steps < cfg.min_steps:
        actions = (rng.uniform(-1.0, 1.0, (64, *shape)) * high).astype(np.float32)
        for a in actions if convert is None else [convert(a) for a in actions]:
            if untimed is not None:
                untimed()
            t0 = time.perf_counter()
            step(a)
            timed += time.perf_counter() - t0
            steps += 1
    return steps, timed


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


@dataclass(frozen=True)
class VectorThroughputConfig:
    """Settings of the vector env's throughput (``formation-bench throughput --vector``).

    Attributes
    ----------
    scenarios : registered names (or TOML paths) of the scenarios, each on its own default plant
    copies : copies E stepped as one batch
    min_seconds : time spent stepping per scenario and env (at least ``min_steps`` steps)
    min_steps : minimum number of timed steps (batch steps for the vector env)
    seed : seed of the envs and the random actions
    episode_seconds : episodes end after at most this long [s] (the scenario's own duration if
        shorter): like the team sizes' 20 s episodes, it keeps randomly driven robots near realistic speeds
    """

    scenarios: tuple[str, ...] = ("case1.2", "case3")
    copies: int = 1024
    min_seconds: float = 2.0
    min_steps: int = 20
    seed: int = 0
    episode_seconds: float = 20.0

    def __post_init__(self) -> None:
        owner = "VectorThroughputConfig"
        if isinstance(self.scenarios, str) or not self.scenarios:
            raise ValueError(f"{owner}.scenarios must be a non-empty sequence of scenario names, "
                             f"got {self.scenarios!r}")
        object.__setattr__(self, "scenarios", tuple(self.scenarios))
        object.__setattr__(self, "copies", check_int(owner, "copies", self.copies, 1))
        object.__setattr__(self, "min_seconds", check_real(owner, "min_seconds", self.min_seconds, positive=True))
        object.__setattr__(self, "min_steps", check_int(owner, "min_steps", self.min_steps, 1))
        object.__setattr__(self, "seed", check_int(owner, "seed", self.seed, 0))
        object.__setattr__(self, "episode_seconds", check_real(owner, "episode_seconds", self.episode_seconds,
                                                               positive=True))


def _vector_record(name: str, cfg: VectorThroughputConfig) -> list[dict]:
    """The single env and the vector env on scenario ``name`` (1 thread; resets counted in both)."""
    scenario = resolve_scenario(name)
    max_cycles = min(scenario.steps, max(1, round(cfg.episode_seconds / scenario.dt)))
    common = {"scenario": scenario.name, "plant": scenario.plant, "robots": scenario.n, "threads": 1,
              "max_cycles": max_cycles}
    rng = np.random.default_rng(cfg.seed)
    env = FormationEnv(scenario, max_cycles=max_cycles, threads=1)
    env.reset(seed=cfg.seed)
    agents = env.possible_agents

    def single_step(actions: dict) -> None:
        if not env.agents:
            env.reset()
        env.step(actions)

    high = np.stack([env.action_space(a).high for a in agents])
    steps, timed = _timed_steps(single_step, (scenario.n, 2), high, cfg, rng, convert=lambda a: dict(zip(agents, a)))
    env.close()
    records = [{"env": "single", **common, "copies": 1, "steps_per_s": steps / timed,
                "robot_steps_per_s": steps * scenario.n / timed}]
    venv = FormationVectorEnv(scenario, num_envs=cfg.copies, max_cycles=max_cycles, threads=1)
    venv.reset(seed=cfg.seed)
    steps, timed = _timed_steps(venv.step, (cfg.copies, scenario.n, 2), high, cfg, rng)
    venv.close()
    records.append({"env": "vector", **common, "copies": cfg.copies, "batched": venv.batched,
                    "steps_per_s": steps / timed, "robot_steps_per_s": steps * cfg.copies * scenario.n / timed})
    return records


def measure_vector_throughput(cfg: VectorThroughputConfig, progress: bool = True) -> list[dict]:
    """Robot-steps/s of the single env and of the vector env (``cfg.copies`` copies, auto-reset, random
    actions, observations, rewards and infos included) on each scenario of ``cfg``, on 1 thread.

    Returns two records per scenario, ``{"env": "single" | "vector", "scenario", "plant", "robots",
    "copies", "threads", "max_cycles", "steps_per_s", "robot_steps_per_s"}`` (``"batched"`` for the
    vector env); ``steps_per_s`` counts batch steps for the vector env.
    """
    from tqdm.auto import tqdm

    results = []
    for name in tqdm(cfg.scenarios, desc="vector throughput", unit="scenario", disable=not progress):
        records = _vector_record(name, cfg)
        for r in records:
            logger.info("%s %s (E=%d): %.3g robot-steps/s", r["env"], r["scenario"], r["copies"],
                        r["robot_steps_per_s"])
        results += records
    return results
