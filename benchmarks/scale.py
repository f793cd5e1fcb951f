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
from dataclasses import dataclass, replace

import numpy as np

from .contention import SETTINGS, busy_core

__all__ = ["ScaleConfig", "measure_scale", "plot_scale", "CONTROLLERS"]

CONTROLLERS = ("dlpc", "nmpc")
"""``dlpc``: DLPC with its defaults (Riccati initial weights, learning online); ``nmpc``: consensus NMPC,
corrected profile, SQP solver (every robot builds its solvers once, before the timed steps)."""


@dataclass(frozen=True)
class ScaleConfig:
    """Settings: controller, team sizes, graph, timed and warm-up steps, threads, seed, DLPC's
    backend (``"native"``: the compiled sweep; ``"torch"``: the torch learner; the former ``"auto"``
    and ``"compiled"``: ``"native"``, with a ``DeprecationWarning``; see
    :class:`~baselines.dlpc.DLPCController`) and whether the torch learner's Jacobians come from
    torch.func (``autodiff``, torch backend only) or from their closed form.

    ``threads``: torch's thread count and that of DLPC's compiled sweep for teams of ≥ 256 robots;
    None (default): :func:`wmr_infra.native.default_threads` (``OMP_NUM_THREADS``, else 1).
    ``contention``: time every size three ways (:data:`benchmarks.contention.SETTINGS`): on one
    thread, with ``threads``, and with ``threads`` while the benchmark keeps one core busy."""

    controller: str = "dlpc"
    robots: tuple[int, ...] = (100, 1000, 10000)
    graph: str = "ring"
    steps: int = 20
    warmup: int = 2
    threads: int | None = None
    seed: int = 0
    autodiff: bool = False
    backend: str = "native"
    contention: bool = False

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if self.graph not in ("ring", "random"):
            raise ValueError(f"graph must be 'ring' or 'random', got {self.graph!r}")
        if self.steps < 1 or self.warmup < 0 or (self.threads is not None and self.threads < 1):
            raise ValueError("steps and threads must be positive, warmup non-negative")
        from baselines.dlpc.learner import check_backend

        # (stacklevel 3: __post_init__, the dataclass's __init__, its caller)
        object.__setattr__(self, "backend", check_backend(self.backend, owner="ScaleConfig", stacklevel=3))
        from wmr_infra.native import resolve_threads

        object.__setattr__(self, "threads", resolve_threads(self.threads))


def _peak_rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024) if sys.platform == "darwin" else peak / 1024


def _one_size(n: int, cfg: ScaleConfig) -> dict:
    import torch

    import formation_env
    from formation_env.generator import generate_scenario

    torch.set_num_threads(cfg.threads)
    sc = generate_scenario(n, graph=cfg.graph, plant="kinematic", seed=cfg.seed,
                           duration=(cfg.steps + cfg.warmup + 1) * 0.1)
    env = formation_env.parallel_env(scenario=sc, threads=1)
    if cfg.controller == "dlpc":
        from baselines.dlpc import DLPCConfig, DLPCController

        policy = DLPCController(sc, config=DLPCConfig(autodiff=cfg.autodiff), backend=cfg.backend,
                                threads=cfg.threads)
    else:
        from controllers import ConsensusNMPC

        policy = ConsensusNMPC(sc, profile="corrected", solver="sqp")
    error_cols = env.layout.field("own", "error")  # the consensus error e_i (2) [m]
    obs, _ = env.reset(seed=cfg.seed)
    times, errors = [], []
    for k in range(cfg.warmup + cfg.steps):
        t0 = time.perf_counter()
        actions = policy.act(obs)
        dt = time.perf_counter() - t0
        if k >= cfg.warmup:
            times.append(dt)
            errors.append(float(np.mean(np.linalg.norm(np.stack(list(obs.values()))[:, error_cols], axis=1))))
        obs, *_ = env.step(actions)
    env.close()
    per = np.array(times) / n * 1e6
    stats = policy.statistics()
    record = {"robots": n, "us_per_robot_step": {"median": float(np.median(per)), "p95": float(np.percentile(per, 95))},
              "peak_rss_mb": _peak_rss_mb(), "s_per_step_median": float(np.median(times)),
              "mean_consensus_error": float(np.mean(errors))}
    if cfg.controller == "dlpc":
        record.update({k: stats[k] for k in ("gamma_a_max", "gamma_c_max", "retries", "reinitialisations")})
        record["backend"] = policy.team.backend
    else:
        record.update(failures=stats["failures"], rescues=stats["rescues"])
    return record


def _worker(n: int, cfg: ScaleConfig, queue) -> None:
    try:
        queue.put(("ok", _one_size(n, cfg)))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        queue.put(("error", f"{type(exc).__name__}: {exc}"))


def measure_scale(cfg: ScaleConfig, progress: bool = True) -> dict:
    """Run every team size in its own process; returns the ``scale.json`` document."""
    from tqdm.auto import tqdm

    ctx = mp.get_context("spawn")
    settings = SETTINGS if cfg.contention else (("default", False, False),)
    results = []
    for n in tqdm(cfg.robots, desc=f"scale {cfg.controller}", unit="size", disable=not progress):
        for label, single, busy in settings:
            run = replace(cfg, threads=1) if single else cfg
            queue = ctx.Queue()
            with busy_core(busy):
                proc = ctx.Process(target=_worker, args=(n, run, queue))
                proc.start()
                status, value = queue.get()
                proc.join()
            if status != "ok":
                raise RuntimeError(f"{n} robots: {value}")
            value["threads"] = run.threads
            if cfg.contention:
                value.update(setting=label, busy_core=busy)
            results.append(value)
    doc = {"controller": cfg.controller, "graph": cfg.graph, "horizon": 10, "threads": cfg.threads,
           "timed_steps": cfg.steps, "results": results}
    if cfg.controller == "dlpc":
        doc["jacobians"] = "torch.func" if cfg.autodiff else "closed-form"
        doc["backend"] = results[0]["backend"] if results else cfg.backend
    return doc


def plot_scale(docs: list[dict], path) -> None:
    """Log-log plot of µs per robot per step (median, p95 as error bar) against team size, per controller."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from wmr_infra.files import atomic_path

    fig = Figure(figsize=(6.0, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for doc in docs:
        rows = [r for r in doc["results"] if r.get("setting", "default") == "default"]
        n = [r["robots"] for r in rows]
        med = np.array([r["us_per_robot_step"]["median"] for r in rows])
        p95 = np.array([r["us_per_robot_step"]["p95"] for r in rows])
        ax.errorbar(n, med, yerr=[np.zeros_like(med), p95 - med], marker="o", capsize=3, label=doc["controller"])
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("robots")
    ax.set_ylabel("µs per robot per control step")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
