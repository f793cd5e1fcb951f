"""Closed-loop comparison of controllers on one scenario and plant: accuracy, safety, compute.

Every controller sees the same initial state, plant and information; compute time is measured
around each controller's ``act`` only (environment stepping and plotting excluded), the first step
is a warm-up and is left out, and it is reported per robot per control step.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from formation_env import Scenario, parallel_env, resolve_scenario
from formation_env.numbers import check_int, check_real
from formation_env.plots import plot_comparison, plot_error_comparison, plot_errors, plot_trajectories, write_animation
from formation_env.rollout import EpisodeLog, episode_metrics, run_episode, table_errors
from wmr_infra.files import atomic_write_text

from .policies import CONTROLLERS, controller_kind, env_scenario, make_controller, solver_counters
from .reproduce import PUBLISHED, PUBLISHED_DLPC_CASE3

__all__ = ["CONTROLLERS", "PUBLISHED_TABLE8", "NonFiniteAction", "RunResult", "RunTimeout", "closed_loop",
           "make_controller", "run_controller", "compare", "write_outputs", "write_run", "parse_controllers",
           "table_lines", "markdown_table", "verdict_lines", "default_controllers"]

logger = logging.getLogger(__name__)

PUBLISHED_TABLE8: Mapping[str, Mapping[str, Mapping[str, float]]] = MappingProxyType({
    name: {agent: {"x": x, "y": y} for agent, (x, y) in rows.items()}
    for name, rows in (("nmpc", PUBLISHED["3"]), ("dlpc", PUBLISHED_DLPC_CASE3))
})
"""Table 8 of the dissertation (case 3): IAE per robot and axis, NMPC and DLPC."""


class RunTimeout(RuntimeError):
    """A run passed its time limit (raised between control steps)."""


class NonFiniteAction(ValueError):
    """A controller returned a NaN or infinite action."""


class _Timed:
    """Wraps a policy: records the wall time of each ``act`` call [s], refuses non-finite actions and
    stops the episode once ``deadline`` (a ``time.perf_counter()`` value) has passed."""

    def __init__(self, policy: Any, deadline: float | None = None) -> None:
        self.policy = policy
        self.deadline = deadline
        self.times: list[float] = []

    def reset(self) -> None:
        reset = getattr(self.policy, "reset", None)
        if callable(reset):
            reset()
        self.times = []

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        t0 = time.perf_counter()
        if self.deadline is not None and t0 > self.deadline:
            raise RunTimeout(f"time limit passed after {len(self.times)} steps")
        actions = self.policy.act(observations) if hasattr(self.policy, "act") else self.policy(observations)
        self.times.append(time.perf_counter() - t0)
        for agent, a in actions.items():
            if not np.isfinite(np.asarray(a, dtype=float)).all():
                raise NonFiniteAction(f"the controller returned a non-finite action for {agent} at step "
                                      f"{len(self.times) - 1}: {np.asarray(a).tolist()}")
        return actions


def default_controllers(scenario: str | Path | Scenario) -> str:
    """``nmpc,nmpc-seed,dlpc``, plus ``dlpc-pretrained`` on the registered ``case3`` (the scenario the
    shipped DLPC checkpoint was trained on)."""
    names = "nmpc,nmpc-seed,dlpc"
    return names + ",dlpc-pretrained" if isinstance(scenario, str) and scenario == "case3" else names


@dataclass(frozen=True)
class RunResult:
    """One closed-loop run.

    Attributes
    ----------
    record : the run's entry of ``compare.json`` (metrics, compute, parameters)
    log : the episode log (its ``scenario`` is the one the metrics were taken on)
    metrics : :func:`~formation_env.rollout.episode_metrics` of the log
    counters : :func:`~benchmarks.policies.solver_counters` of the policy
    """

    record: dict[str, Any]
    log: EpisodeLog
    metrics: dict[str, Any]
    counters: dict[str, int]


def run_controller(name: str, scenario: Scenario, plant: str, seed: int, max_cycles: int | None = None,
                   progress: bool = False, gif: Path | None = None) -> tuple[dict[str, Any], EpisodeLog]:
    """One closed-loop run of a controller with its defaults; returns its record and the log."""
    result = closed_loop(name, scenario, plant, seed, max_cycles=max_cycles, progress=progress, gif=gif)
    return result.record, result.log


def closed_loop(name: str, scenario: Scenario, plant: str, seed: int | None, *, max_cycles: int | None = None,
                progress: bool = False, gif: Path | None = None, options: Mapping[str, Any] | None = None,
                env_options: Mapping[str, Any] | None = None, time_limit: float | None = None) -> RunResult:
    """One closed-loop run of controller ``name`` on ``scenario`` with the env reset to ``seed``.

    ``options`` override the controller's defaults (:mod:`benchmarks.policies`), ``env_options`` are
    :class:`~formation_env.EnvConfig` fields. ``time_limit`` [s] counts from the call (building the
    controller included); passing it raises :class:`RunTimeout` between two control steps. A
    non-finite action raises :class:`NonFiniteAction`. The metrics are taken on ``scenario``'s graph,
    also when the env runs another one (``nmpc-noconsensus``).
    """
    if seed is not None:
        check_int("closed_loop", "seed", seed, 0)
    if time_limit is not None:
        time_limit = check_real("closed_loop", "time_limit", time_limit, positive=True)
    deadline = None if time_limit is None else time.perf_counter() + time_limit
    env = parallel_env(scenario=env_scenario(name, scenario), plant=plant, max_cycles=max_cycles,
                       render_mode="rgb_array" if gif else None, **dict(env_options or {}))
    policy, params = make_controller(name, scenario, plant, env, options)
    timed = _Timed(policy, deadline)
    frames = []
    if gif:
        inner = timed.act

        def act_and_record(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
            frames.append(env.render_frame())
            return inner(obs)
        timed.act = act_and_record  # type: ignore[method-assign]
    log = dataclasses.replace(run_episode(env, timed, seed=seed, progress=progress), scenario=scenario)
    metrics = episode_metrics(log)
    per_robot_us = 1e6 * np.array(timed.times[1:] or timed.times) / scenario.n
    counters = solver_counters(policy)
    record = {
        "iae": metrics["iae"],
        "mean_consensus_error": metrics["mean_consensus_error"],
        "compute_us_per_robot_step": {"median": float(np.median(per_robot_us)),
                                      "p95": float(np.percentile(per_robot_us, 95))},
        "min_obstacle_distance": metrics["min_obstacle_distance"],
        "d_safe": metrics["d_safe"],
        "min_inter_robot_distance": metrics["min_inter_robot_distance"],
        "collisions": metrics["collisions"],
        "failures": counters["failures"],
        "parameters": params,
    }
    if gif:
        frames.append(env.render_frame())
        write_animation(frames, scenario, gif, fps=env.metadata["render_fps"])
    env.close()
    return RunResult(record, log, metrics, counters)


def compare(scenario: str | Path | Scenario, controllers: Sequence[str], plant: str | None = None, seed: int = 0,
            max_cycles: int | None = None, progress: bool = True) -> tuple[dict[str, Any], dict[str, EpisodeLog]]:
    """Run every controller on the same scenario, plant and seed; returns ``compare.json`` and the logs."""
    sc = resolve_scenario(scenario)
    plant = plant or sc.plant
    if not controllers:
        raise ValueError("no controller given")
    doc: dict[str, Any] = {"scenario": sc.name, "plant": plant, "seed": seed, "dt": sc.dt,
                           "steps": max_cycles or sc.steps, "controllers": {}}
    logs = {}
    for name in controllers:
        logger.info("running %s on %s", name, sc.name)
        doc["controllers"][name], logs[name] = run_controller(name, sc, plant, seed, max_cycles, progress)
    if sc.name == "case3":
        doc["published"] = {k: {a: dict(v) for a, v in rows.items()} for k, rows in PUBLISHED_TABLE8.items()}
    return doc, logs


def table_lines(doc: dict[str, Any]) -> list[str]:
    """The comparison as a Markdown table (IAE per robot and axis, errors, compute, safety)."""
    agents = list(next(iter(doc["controllers"].values()))["iae"])
    head = ["controller"] + [f"{a} x" for a in agents] + [f"{a} y" for a in agents] + \
        ["mean e (Eq. 38) [m]", "µs/robot-step med", "p95", "closest obstacle [m]", "min robot dist [m]",
         "collisions", "failures"]
    rows = []
    published = doc.get("published", {})
    for name, rec in doc["controllers"].items():
        rows.append([name] + [f"{rec['iae'][a]['x']:.4f}" for a in agents]
                    + [f"{rec['iae'][a]['y']:.4f}" for a in agents]
                    + [f"{rec['mean_consensus_error']:.4f}", f"{rec['compute_us_per_robot_step']['median']:.0f}",
                       f"{rec['compute_us_per_robot_step']['p95']:.0f}",
                       f"{rec['min_obstacle_distance']:.4f} (d_safe {rec['d_safe']})",
                       f"{rec['min_inter_robot_distance']:.3f}", str(rec["collisions"]), str(rec["failures"])])
    for name, iae in published.items():
        rows.append([f"{name} (published)"] + [f"{iae[a]['x']:.3f}" for a in agents]
                    + [f"{iae[a]['y']:.3f}" for a in agents] + [""] * 7)
    return markdown_table(head, rows)


def markdown_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """A Markdown table's lines: the header, the rule, one line per row of cells."""
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]


def verdict_lines(doc: dict[str, Any]) -> list[str]:
    """Plain statements of the dissertation's claims on this run (NMPC vs DLPC), where both ran."""
    c = doc["controllers"]
    if "nmpc" not in c or "dlpc" not in c:
        return []
    lines = []
    worse = [f"{a} {ax}" for a, v in c["nmpc"]["iae"].items() for ax in ("x", "y") if v[ax] >= c["dlpc"]["iae"][a][ax]]
    lines.append("NMPC's IAE is below DLPC's in every cell." if not worse else
                 f"NMPC's IAE is NOT below DLPC's in: {', '.join(worse)}.")
    n_us, d_us = (c[k]["compute_us_per_robot_step"]["median"] for k in ("nmpc", "dlpc"))
    lines.append(f"DLPC's compute per robot-step ({d_us:.0f} µs) is " +
                 ("below" if d_us < n_us else "NOT below") + f" the NMPC's ({n_us:.0f} µs).")
    return lines


def write_outputs(doc: dict[str, Any], logs: dict[str, EpisodeLog], out: Path) -> list[Path]:
    """``compare.json``, ``compare.csv``, ``report.md`` and the PNG figures in ``out``; returns the paths."""
    from wmr_infra.files import atomic_write_json

    written = [atomic_write_json(out / "compare.json", doc)]
    buf = io.StringIO()
    writer = csv.writer(buf)
    agents = list(next(iter(doc["controllers"].values()))["iae"])
    writer.writerow(["controller"] + [f"iae_{a}_{ax}" for a in agents for ax in ("x", "y")] +
                    ["mean_consensus_error", "us_median", "us_p95", "min_obstacle_distance", "d_safe",
                     "min_inter_robot_distance", "collisions", "failures"])
    for name, rec in doc["controllers"].items():
        writer.writerow([name] + [rec["iae"][a][ax] for a in agents for ax in ("x", "y")] +
                        [rec["mean_consensus_error"], rec["compute_us_per_robot_step"]["median"],
                         rec["compute_us_per_robot_step"]["p95"], rec["min_obstacle_distance"], rec["d_safe"],
                         rec["min_inter_robot_distance"], rec["collisions"], rec["failures"]])
    written.append(atomic_write_text(out / "compare.csv", buf.getvalue()))
    longest = max(logs.values(), key=lambda log: len(log.times))  # a run may have ended early
    sc = longest.scenario
    plot_comparison({k: v.poses[..., :2] for k, v in logs.items()}, longest.leader[:, :2], sc,
                    title=f"{doc['scenario']} ({doc['plant']})", path=out / "trajectories.png",
                    obstacle_positions=longest.obstacles)
    plot_error_comparison({k: v.times[:-1] for k, v in logs.items()}, {k: table_errors(v) for k, v in logs.items()},
                          path=out / "errors.png")
    written += [out / "trajectories.png", out / "errors.png"]
    report = [f"# Comparison on `{doc['scenario']}` ({doc['plant']} plant, seed {doc['seed']}, "
              f"{doc['steps']} steps of {doc['dt']} s)", "", *table_lines(doc), "", *verdict_lines(doc), "",
              "IAE: the tables' metric (body frame, leader term omitted); mean e: Eq. 38 with the leader term; "
              "compute: wall time of `act` per robot per step, first step excluded.", "",
              "![trajectories](trajectories.png)", "", "![errors](errors.png)", ""]
    written.append(atomic_write_text(out / "report.md", "\n".join(report)))
    return written


def write_run(record: dict[str, Any], log: EpisodeLog, out: Path, name: str) -> list[Path]:
    """``run.json`` and the figures of one run."""
    from wmr_infra.files import atomic_write_json

    doc = {"scenario": log.scenario.name, "plant": log.plant, "dt": log.scenario.dt, "steps": log.steps,
           "controller": name, **record}
    title = f"{log.scenario.name}: {name}"
    plot_trajectories(log.poses[..., :2], log.leader[:, :2], log.scenario, title=title, path=out / "trajectories.png",
                      obstacle_positions=log.obstacles)
    plot_errors(log.times[:-1], table_errors(log), title=title, path=out / "errors.png")
    return [atomic_write_json(out / "run.json", doc), out / "trajectories.png", out / "errors.png"]


def parse_controllers(text: str) -> list[str]:
    """``"nmpc,dlpc,ppo:out/m.zip"`` → names; unknown names raise ``ValueError``."""
    names = [c.strip() for c in text.split(",") if c.strip()]
    for c in names:
        controller_kind(c)
    if not names:
        raise ValueError("no controller given")
    return names
