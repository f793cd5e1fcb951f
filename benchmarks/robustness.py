"""Robustness curves: accuracy and safety of each controller against the size of one imperfection.

A robustness sweep is a sweep (:mod:`benchmarks.sweep`) whose grids vary the generator's world axes
(:func:`formation_env.generator.generate_scenario`'s ``loss_rate``, ``delay``, ``noise``,
``disturbance``, ``obstacle_speed``, ``mismatch`` and ``friction``), one at a time, on the same
teams. Each run's level on every axis is read back from its scenario; a run belongs to the curve of
the one axis it varies, and the runs with every axis at 0 (the ideal world) start every curve. Per
axis, level and controller the curves give the mean IAE per robot and the median final error (95 %
bootstrap intervals), and the share of runs with a penetration of a safe radius and of runs with any
collision (95 % Wilson intervals).

``formation-bench robustness`` runs ``sweeps/robustness.toml`` (with a PPO model as one more
controller if given) and writes the sweep's report, these curves included.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import pyarrow as pa
from scipy.stats import bootstrap

from formation_env.generator import MASS_FIELDS
from formation_env.plots import CONTROLLER_COLORS, new_figure, save_figure
from formation_env.scenario_io import scenario_from_toml

__all__ = ["AXES", "axis_levels", "robustness_curves", "robustness_lines", "plot_robustness"]

AXES: Mapping[str, str] = MappingProxyType({
    "loss_rate": "Bernoulli loss rate",
    "delay": "message delay [steps]",
    "noise": "sensing noise σ [m, rad, m/s]",
    "disturbance": "input disturbance σ / action bound",
    "obstacle_speed": "obstacle speed [m/s]",
    "mismatch": "robot mismatch (masses and bounds ± share)",
    "friction": "wheel friction b_v [N·m·s/rad]",
})
"""The world axes of the generator and their plot labels."""
_BOOTSTRAP_SEED = 0
_Z95 = 1.959963984540054


def axis_levels(toml: str | None) -> dict[str, float]:
    """Each axis's level (:data:`AXES`) in the scenario written as ``toml`` (NaN for every axis when
    there is none: a run whose scenario the generator refused)."""
    if toml is None:
        return dict.fromkeys(AXES, math.nan)
    sc = scenario_from_toml(toml)
    comms, sens, dist = sc.comms, sc.sensing, sc.disturbance
    high = sc.bounds.action_high(sc.plant)
    return {"loss_rate": comms.loss_rate if comms is not None and comms.loss == "bernoulli" else 0.0,
            "delay": float(comms.delay) if comms is not None else 0.0,
            "noise": sens.position_std if sens is not None else 0.0,
            "disturbance": float(dist.value[0] / high[0]) if dist is not None else 0.0,
            "obstacle_speed": max((o.speed for o in sc.obstacles if o.waypoints), default=0.0),
            "mismatch": _mismatch(sc),
            "friction": sc.motor.viscous_friction if sc.motor is not None else 0.0}


def _mismatch(sc: Any) -> float:
    """The largest relative departure of a robot's masses or bounds from the team's nominal ones."""
    if not sc.heterogeneous:
        return 0.0
    share = [abs(getattr(sc.params_of(i), f) / getattr(sc.robot, f) - 1.0) for i in range(sc.n) for f in MASS_FIELDS]
    share += [abs(getattr(sc.bounds_of(i), f) / getattr(sc.bounds, f) - 1.0) for i in range(sc.n)
              for f in ("torque", "speed", "yaw_rate")]
    return round(max(share), 9)


def _mean_ci(values: np.ndarray, statistic: Any) -> tuple[float, float, float]:
    values = values[np.isfinite(values)]
    if values.size == 0:
        return math.nan, math.nan, math.nan
    est = float(statistic(values))
    if values.size < 2 or np.ptp(values) == 0:
        return est, est, est
    ci = bootstrap((values,), statistic, confidence_level=0.95, method="percentile",
                   rng=np.random.default_rng(_BOOTSTRAP_SEED)).confidence_interval
    return est, float(ci.low), float(ci.high)


def _share_ci(flags: np.ndarray) -> tuple[float, float, float]:
    """Share of True with its 95 % Wilson interval."""
    n = flags.size
    if n == 0:
        return math.nan, math.nan, math.nan
    p = float(flags.mean())
    z2 = _Z95 ** 2
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = _Z95 * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return p, max(0.0, centre - half), min(1.0, centre + half)


def robustness_curves(table: pa.Table) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """``{axis: {controller: [point per level, ascending]}}`` of a sweep's results; an axis appears
    only if some run varies it. A point: ``level``, ``runs`` (finished), ``errors`` (runs that raised
    or timed out), ``iae`` / ``final`` / ``penetration`` / ``collision`` as ``(value, low, high)``."""
    cols = table.to_pydict()
    keys = cols["scenario_key"]
    levels_of: dict[str, dict[str, float]] = {}
    for key, toml in zip(keys, cols["scenario_toml"]):
        if key not in levels_of:
            levels_of[key] = axis_levels(toml)
    level = {a: np.array([levels_of[k][a] for k in keys]) for a in AXES}
    varied = np.vstack([level[a] > 0 for a in AXES])  # (axes, rows)
    ideal = np.vstack([level[a] == 0 for a in AXES]).all(axis=0)
    status = np.array(cols["status"], dtype=object)
    ok = status == "ok"
    n = np.array(cols["n"], dtype=float)
    iae = (np.array(cols["iae_x_sum"], dtype=float) + np.array(cols["iae_y_sum"], dtype=float)) / n
    final = np.array([math.nan if v is None else v for v in cols["final_consensus_error"]], dtype=float)
    pen = np.array([bool(v) for v in cols["penetration"]])
    collided = (np.nan_to_num(np.array(cols["obstacle_collisions"], dtype=float))
                + np.nan_to_num(np.array(cols["robot_collisions"], dtype=float))) > 0
    controller = np.array(cols["controller"], dtype=object)
    out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for a_idx, axis in enumerate(AXES):
        only = varied[a_idx] & (varied.sum(axis=0) == 1)
        if not only.any():
            continue
        member = only | ideal
        curves: dict[str, list[dict[str, Any]]] = {}
        for lab in dict.fromkeys(controller[member].tolist()):
            points = []
            mine = member & (controller == lab)
            for lv in sorted(set(level[axis][mine].tolist())):
                at = mine & (level[axis] == lv)
                done = at & ok
                points.append({"level": lv, "runs": int(done.sum()), "errors": int((at & ~ok).sum()),
                               "iae": _mean_ci(iae[done], np.mean), "final": _mean_ci(final[done], np.median),
                               "penetration": _share_ci(pen[done]), "collision": _share_ci(collided[done])})
            curves[lab] = points
        out[axis] = curves
    return out


_METRICS: tuple[tuple[str, str, bool], ...] = (
    ("iae", "IAE per robot, mean [m·s]", True), ("final", "final error, median [m]", True),
    ("penetration", "runs with a penetration", False), ("collision", "runs with a collision", False))


def plot_robustness(curves: Mapping[str, Mapping[str, Sequence[Mapping[str, Any]]]], path: str | Path) -> Path:
    """One row of panels per axis (IAE, final error, penetrations, collisions against the level), a
    line per controller with its 95 % band; written to ``path`` (PNG)."""
    axes_names = list(curves)
    fig = new_figure(3.4 * len(_METRICS), 2.7 * len(axes_names), dpi=110)
    grid = fig.subplots(len(axes_names), len(_METRICS), squeeze=False)
    labels = list(dict.fromkeys(lab for c in curves.values() for lab in c))
    colors = {lab: CONTROLLER_COLORS[k % len(CONTROLLER_COLORS)] for k, lab in enumerate(labels)}
    for r, axis in enumerate(axes_names):
        for c, (metric, title, log) in enumerate(_METRICS):
            ax = grid[r][c]
            for lab, points in curves[axis].items():
                x = np.array([p["level"] for p in points])
                v, lo, hi = (np.array([p[metric][k] for p in points]) for k in range(3))
                ax.plot(x, v, marker="o", markersize=3, color=colors[lab], label=lab)
                ax.fill_between(x, lo, hi, color=colors[lab], alpha=0.2, linewidth=0)
            if log:
                ax.set_yscale("log")
            else:
                ax.set_ylim(-0.03, 1.03)
            ax.set_xlabel(AXES[axis])
            if r == 0:
                ax.set_title(title, fontsize=9)
            ax.grid(True, color="0.9")
    grid[0][0].legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path)
    return path


def _cell(v: tuple[float, float, float], spec: str, percent: bool = False) -> str:
    if not math.isfinite(v[0]):
        return "–"
    if percent:
        return f"{100 * v[0]:.0f} % [{100 * v[1]:.0f}, {100 * v[2]:.0f}]"
    return f"{v[0]:{spec}} [{v[1]:{spec}}, {v[2]:{spec}}]"


def robustness_lines(curves: Mapping[str, Mapping[str, Sequence[Mapping[str, Any]]]], figure: str) -> list[str]:
    """The report's section on the curves (Markdown lines), the figure ``figure`` included."""
    lines = ["## Robustness curves", "",
             "Each axis varies one imperfection of the world on the same teams (the runs of the ideal world, "
             "every axis at 0, start every curve). Mean IAE per robot and median final error with 95 % "
             "bootstrap intervals; shares of runs with a penetration (closer than d_safe − 1 mm to an obstacle) "
             "and with any collision, with 95 % Wilson intervals. Made by `formation-bench robustness --spec SPEC` "
             "(the shipped specs: `sweeps/robustness.toml`, `sweeps/robustness-obstacles.toml`, "
             "`sweeps/robustness-robots.toml`).", "",
             f"![robustness]({figure})", ""]
    for axis, by_label in curves.items():
        lines += [f"### {AXES[axis]}", "",
                  "| controller | level | runs | errors | IAE per robot [m·s] | final error [m] | penetrations | "
                  "collisions |", "|---|---|---|---|---|---|---|---|"]
        for lab, points in by_label.items():
            for p in points:
                lines.append(f"| {lab} | {p['level']:g} | {p['runs']} | {p['errors']} | {_cell(p['iae'], '.3g')} | "
                             f"{_cell(p['final'], '.3g')} | {_cell(p['penetration'], '', True)} | "
                             f"{_cell(p['collision'], '', True)} |")
        lines.append("")
    return lines
