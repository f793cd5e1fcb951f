"""Reproduction of the dissertation's Tables 4, 6 and 8 with the consensus NMPC.

Each case study runs closed loop in the environment with :class:`controllers.ConsensusNMPC`; the
tables' IAE (fidelity §5) is printed beside the published values, with the closest obstacle
approach, solver failures and the control time per robot per step.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from controllers.config import SOLVER_ALIASES, resolve_solver
from formation_env import make_scenario, parallel_env
from formation_env.numbers import check_choice
from formation_env.plots import plot_errors, plot_trajectories
from formation_env.rollout import episode_metrics, run_episode, table_errors

__all__ = ["PUBLISHED", "CASES", "ReproduceConfig", "reproduce"]

logger = logging.getLogger(__name__)

CASES: tuple[str, ...] = ("1.1", "1.2", "2.1", "2.2", "3")
"""Case studies, by the dissertation's numbering (scenario ``case<number>``)."""

PUBLISHED: Mapping[str, Mapping[str, tuple[float, float]]] = MappingProxyType({
    "1.1": {"robot_0": (2.98, 1.34), "robot_1": (2.94, 0.92), "robot_2": (0.91, 1.40)},
    "1.2": {"robot_0": (1.92, 0.67), "robot_1": (1.97, 0.48), "robot_2": (0.49, 0.76)},
    "2.1": {"robot_0": (2.55, 0.81), "robot_1": (2.65, 0.68), "robot_2": (0.62, 1.16)},
    "2.2": {"robot_0": (1.81, 0.81), "robot_1": (1.92, 0.56), "robot_2": (0.44, 0.83)},
    "3": {"robot_0": (0.024, 0.032), "robot_1": (0.026, 0.032)},
})
"""Published IAE (x, y) per robot: Tables 4 (cases 1.x), 6 (2.x) and 8 (case 3, NMPC)."""

PUBLISHED_DLPC_CASE3: Mapping[str, tuple[float, float]] = MappingProxyType({
    "robot_0": (0.067, 0.092), "robot_1": (0.067, 0.092)})
"""Published IAE (x, y) per robot of DLPC on case 3 (Table 8)."""

TOLERANCE: Mapping[str, float] = MappingProxyType({"1.1": 0.02, "1.2": 0.02, "2.1": 0.02, "2.2": 0.02, "3": 0.002})
"""Acceptance tolerance of the `seed` profile per cell (±0.02 for Tables 4 and 6, ±0.002 for Table 8)."""


@dataclass(frozen=True)
class ReproduceConfig:
    """Settings of a reproduction run.

    Attributes
    ----------
    profile : ``"seed"`` (bug-compatible with the published code) or ``"corrected"``
    solver : ``"ipopt"`` or ``"sqp"``; None: IPOPT for ``seed``, SQP for ``corrected``. The former
        name ``"fast"`` is read as ``"sqp"`` (``DeprecationWarning``), and documents that name
        ``"sqp"``
    cases : case numbers to run (subset of :data:`CASES`)
    figures : write the PNG figures per case
    prediction : the tracking NLP's one-step plant prediction (``"cvodes"`` or ``"rk4"``, see
        :class:`controllers.NMPCConfig`); None: the profile's default (CVODES for ``seed``, RK4 for
        ``corrected``). Irrelevant in case 3 (kinematic plant: no tracking layer)
    """

    profile: str = "seed"
    solver: str | None = None
    cases: tuple[str, ...] = CASES
    figures: bool = True
    prediction: str | None = None
    solver_resolved: str = field(init=False)
    prediction_resolved: str = field(init=False)

    def __post_init__(self) -> None:
        owner = "ReproduceConfig"
        check_choice(owner, "profile", self.profile, ("seed", "corrected"))
        object.__setattr__(self, "solver", resolve_solver(self.solver, stacklevel=3))
        if self.solver is not None:
            check_choice(owner, "solver", self.solver, ("ipopt", "sqp"))
        unknown = [c for c in self.cases if c not in CASES]
        if unknown or not self.cases:
            raise ValueError(f"unknown case(s) {unknown or list(self.cases)}; choose from {', '.join(CASES)}")
        default = "ipopt" if self.profile == "seed" else "sqp"
        object.__setattr__(self, "solver_resolved", self.solver or default)
        if self.prediction is not None:
            check_choice(owner, "prediction", self.prediction, ("rk4", "cvodes"))
        object.__setattr__(self, "prediction_resolved",
                           self.prediction or ("cvodes" if self.profile == "seed" else "rk4"))


def _run_case(case: str, cfg: ReproduceConfig, out: Path, progress: bool) -> dict[str, Any]:
    from controllers import ConsensusNMPC

    scenario = make_scenario(f"case{case}")
    env = parallel_env(scenario=scenario)
    policy = ConsensusNMPC(scenario, profile=cfg.profile, solver=cfg.solver_resolved,
                           prediction=cfg.prediction_resolved)
    t0 = time.perf_counter()
    log = run_episode(env, policy, seed=0, progress=progress)
    wall = time.perf_counter() - t0
    metrics = episode_metrics(log)
    stats = policy.statistics()
    record = {
        "iae": metrics["iae"],
        "published": {a: {"x": x, "y": y} for a, (x, y) in PUBLISHED[case].items()},
        "min_obstacle_distance": metrics["min_obstacle_distance"],
        "d_safe": metrics["d_safe"],
        "solver_failures": stats["failures"],
        "rescues": stats["rescues"],
        "solve_ms": {"median": stats["solve_ms"]["median"], "p95": stats["solve_ms"]["p95"]},
        "wall_s": wall,
        "tracking_layer": scenario.plant == "dynamic",
        "collisions": metrics["collisions"],
        "mean_consensus_error": metrics["mean_consensus_error"],
    }
    if cfg.figures:
        title = f"case {case} ({cfg.profile}, {cfg.solver_resolved})"
        plot_trajectories(log.poses[..., :2], log.leader[:, :2], scenario, title=title,
                          path=out / f"case{case}_trajectories.png")
        plot_errors(log.times[:-1], table_errors(log), title=title, path=out / f"case{case}_errors.png")
    return record


def reproduce(cfg: ReproduceConfig, out: Path, progress: bool = True) -> dict[str, Any]:
    """Run the selected case studies; returns the ``reproduce.json`` document (see the README)."""
    cases = {}
    for case in cfg.cases:
        cases[case] = _run_case(case, cfg, out, progress)
        logger.info("case %s done in %.1f s", case, cases[case]["wall_s"])
    return {"profile": cfg.profile, "solver": cfg.solver_resolved, "prediction": cfg.prediction_resolved,
            "cases": cases}


def timing_comparison(cases: Sequence[str], out: Path, progress: bool = True,
                      done: dict[str, Any] | None = None) -> dict[str, Any]:
    """Control time per robot per step of every profile × solver on the same cases, in one run.

    ``done``: a :func:`reproduce` document of this run whose configuration need not run again.
    The four ``configs`` use each profile's default tracking prediction (``seed``: CVODES inside the
    NLP, as the published code; ``corrected``: RK4). ``seed`` + IPOPT runs a second time with
    ``prediction="rk4"`` (``seed_ipopt_rk4``), a cheaper but equally accurate baseline; on cases
    without a tracking layer (case 3, kinematic plant) that is the same configuration, so its first
    run is reused (listed in ``seed_ipopt_rk4["same_run"]``).

    Returns ``{"configs": [{"profile", "solver", "prediction", "cases": {case: {"median", "p95"}}}, ...],
    "seed_ipopt_rk4": {..., "same_run": [cases]}, "speedup": {case: median(seed+ipopt, CVODES) /
    median(corrected+sqp)}, "speedup_vs_rk4": {case: median(seed+ipopt, RK4) / median(corrected+sqp)},
    "tracking_layer": {case: bool}}`` (times in ms). A ``done`` document written with the former
    solver name ``"fast"`` is read as ``"sqp"``.
    """
    def run(profile: str, solver: str, prediction: str | None = None,
            only: Sequence[str] = tuple(cases)) -> dict[str, Any]:
        cfg = ReproduceConfig(profile=profile, solver=solver, cases=tuple(only), figures=False, prediction=prediction)
        if done is not None and (done["profile"], _solver_name(done["solver"]), done.get("prediction")) == (
                profile, solver, cfg.prediction_resolved) and set(only) <= set(done["cases"]):
            return {c: done["cases"][c] for c in only}
        return reproduce(cfg, out, progress)["cases"]

    configs, tracking = [], {}
    for profile, solver in (("seed", "ipopt"), ("seed", "sqp"), ("corrected", "ipopt"), ("corrected", "sqp")):
        recs = run(profile, solver)
        tracking.update({c: bool(r.get("tracking_layer", True)) for c, r in recs.items()})
        configs.append({"profile": profile, "solver": solver,
                        "prediction": ReproduceConfig(profile=profile, solver=solver).prediction_resolved,
                        "cases": {c: rec["solve_ms"] for c, rec in recs.items()}})
    dynamic = [c for c in cases if tracking[c]]
    rk4 = run("seed", "ipopt", "rk4", dynamic) if dynamic else {}
    base_rk4 = {c: (rk4[c]["solve_ms"] if c in rk4 else configs[0]["cases"][c]) for c in cases}
    base, sqp = configs[0]["cases"], configs[3]["cases"]
    return {"configs": configs,
            "seed_ipopt_rk4": {"profile": "seed", "solver": "ipopt", "prediction": "rk4", "cases": base_rk4,
                               "same_run": [c for c in cases if not tracking[c]]},
            "speedup": {c: base[c]["median"] / sqp[c]["median"] for c in cases},
            "speedup_vs_rk4": {c: base_rk4[c]["median"] / sqp[c]["median"] for c in cases},
            "tracking_layer": tracking}


def format_timing(doc: dict[str, Any]) -> list[str]:
    """Lines of the timing table (median / p95 ms per robot per step) and both speed-ups."""
    cases = list(doc["speedup"])
    lines = ["control time per robot per step, ms (median / p95), formation + tracking layers",
             f"  {'profile':<10} {'solver':<6} {'predict.':<8} " + " ".join(f"{'case ' + c:>15}" for c in cases)]
    rows = list(doc["configs"])
    if "seed_ipopt_rk4" in doc:
        rows.insert(1, doc["seed_ipopt_rk4"])
    for cfg in rows:
        cells = " ".join(f"{cfg['cases'][c]['median']:>7.2f} / {cfg['cases'][c]['p95']:<5.2f}" for c in cases)
        lines.append(f"  {cfg['profile']:<10} {cfg['solver']:<6} {cfg.get('prediction', ''):<8} {cells}")
    lines.append("  speed-up corrected+sqp vs seed+ipopt (CVODES inside the tracking NLP, as published): " +
                 ", ".join(f"case {c} {r:.1f}×" for c, r in doc["speedup"].items()))
    if "speedup_vs_rk4" in doc:
        lines.append("  speed-up corrected+sqp vs seed+ipopt with prediction=rk4 (cheaper baseline): " +
                     ", ".join(f"case {c} {r:.1f}×" for c, r in doc["speedup_vs_rk4"].items()))
    plain = [c for c, t in doc.get("tracking_layer", {}).items() if not t]
    if plain:
        lines.append(f"  case {', '.join(plain)}: kinematic plant, no tracking layer (formation + virtual layer "
                     "only): both baselines are the same run")
    return lines


def format_report(doc: dict[str, Any]) -> list[str]:
    """Human-readable lines: per case, IAE beside the published values and the run's figures."""
    lines = [f"profile {doc['profile']}, solver {doc['solver']}, tracking prediction {doc.get('prediction', '?')}"]
    for case, rec in doc["cases"].items():
        tol = TOLERANCE[case] if doc["profile"] == "seed" else None
        lines.append("")
        lines.append(f"case {case}: closest obstacle approach {rec['min_obstacle_distance']:.4f} m "
                     f"(d_safe {rec['d_safe']:.2f}), solver failures {rec['solver_failures']}, "
                     f"control {rec['solve_ms']['median']:.2f} / {rec['solve_ms']['p95']:.2f} ms per robot-step "
                     f"(median / p95), {rec['wall_s']:.1f} s")
        lines.append(f"  {'robot':<8} {'IAE x':>8} {'pub.':>6} {'IAE y':>8} {'pub.':>6}" + ("   within ±" + str(tol)
                                                                                         if tol else ""))
        for agent, iae in rec["iae"].items():
            px, py = rec["published"][agent]["x"], rec["published"][agent]["y"]
            ok = ""
            if tol is not None:
                ok = "   yes" if abs(iae["x"] - px) <= tol and abs(iae["y"] - py) <= tol else "   NO"
            lines.append(f"  {agent:<8} {iae['x']:>8.4f} {px:>6.3f} {iae['y']:>8.4f} {py:>6.3f}{ok}")
    return lines


def _solver_name(name: str) -> str:
    """A solver name read from a document: a former name (``"fast"``) as its new one, silently (old
    documents stay readable; new ones are written with the new names)."""
    return SOLVER_ALIASES.get(name, name)


def parse_cases(text: str) -> Sequence[str]:
    """``"1.1,3"`` → ``("1.1", "3")``."""
    return tuple(c.strip() for c in text.split(",") if c.strip())
