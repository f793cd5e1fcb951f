"""The summary of a sweep: ``report.md`` and its figures, built from the results table alone.

Per controller: status counts, safety (penetrations, collisions), accuracy (IAE, final error),
solver health and compute; figures of the safety margins, of the accuracy distributions (ECDFs),
of compute against team size (log-log) and of pairwise win rates. A pairwise comparison matches
two controllers' ``ok`` runs on the same scenario and seed; a controller *wins* a run when its
figure is lower (a tie counts one half). Win rates carry 95 % bootstrap confidence intervals
(:func:`scipy.stats.bootstrap`, percentile method, a fixed seed so the report is reproducible).
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from scipy.stats import bootstrap

from formation_env.metrics import pairwise_wins
from formation_env.plots import CONTROLLER_COLORS, new_figure, save_figure
from wmr_infra.files import atomic_write_text

from ..robustness import plot_robustness, robustness_curves, robustness_lines
from .store import PENETRATION_TOLERANCE

__all__ = ["FINAL_ERROR_TARGET", "build_report", "build_reports", "win_rate", "controller_summary", "pairwise",
           "ranking", "rows_of"]

FINAL_ERROR_TARGET = 0.05
"""Final mean consensus error [m] under which a run counts as converged in the report."""
_BOOTSTRAP_SEED = 0


class _Rows:
    """Columns of a results table as numpy arrays (None → NaN for numbers), with row masks."""

    def __init__(self, table: pa.Table) -> None:
        self.n_rows = len(table)
        self.cols: dict[str, np.ndarray] = {}
        for name in table.column_names:
            col = table.column(name)
            if pa.types.is_floating(col.type) or pa.types.is_integer(col.type):
                self.cols[name] = np.array(col.cast(pa.float64()).fill_null(math.nan).to_numpy(), dtype=float)
            elif pa.types.is_boolean(col.type):
                self.cols[name] = np.array(col.fill_null(False).to_numpy(zero_copy_only=False), dtype=bool)
            else:
                self.cols[name] = np.array(col.to_pylist(), dtype=object)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.cols[name]

    def labels(self) -> list[str]:
        return list(dict.fromkeys(self.cols["controller"].tolist()))


def rows_of(table: pa.Table) -> _Rows:
    """A results table's columns as arrays, the input of :func:`pairwise` and :func:`controller_summary`."""
    return _Rows(table)


def win_rate(a: np.ndarray, b: np.ndarray, seed: int = _BOOTSTRAP_SEED) -> dict[str, float]:
    """Share of runs where ``a < b`` (:func:`~formation_env.metrics.pairwise_wins`: ties count ½, a
    non-finite value loses to a finite one) with its 95 % bootstrap interval.

    Returns ``{"n", "rate", "low", "high"}`` (NaN when there are no runs).
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.size == 0:
        return {"n": 0, "rate": math.nan, "low": math.nan, "high": math.nan}
    wins = pairwise_wins(a, b)
    rate = float(wins.mean())
    if a.size < 2 or np.ptp(wins) == 0:
        return {"n": int(a.size), "rate": rate, "low": rate, "high": rate}
    ci = bootstrap((wins,), np.mean, confidence_level=0.95, method="percentile",
                   rng=np.random.default_rng(seed)).confidence_interval
    return {"n": int(a.size), "rate": rate, "low": float(ci.low), "high": float(ci.high)}


def _iae_total(rows: _Rows) -> np.ndarray:
    return rows["iae_x_sum"] + rows["iae_y_sum"]


def controller_summary(rows: _Rows, label: str) -> dict[str, Any]:
    """The report's figures of one controller (counts over all its runs, accuracy over its ok runs)."""
    mine = rows["controller"] == label
    status = rows["status"][mine]
    ok = mine & (rows["status"] == "ok")
    n = rows["n"]
    with_obstacles = ok & (rows["obstacles"] > 0)
    final = rows["final_consensus_error"][ok]
    formation = rows["final_formation_error"][ok]
    solves = float(np.nansum(rows["solves"][ok]))
    failures = float(np.nansum(rows["solver_failures"][ok]))
    return {
        "runs": int(mine.sum()), "ok": int((status == "ok").sum()), "error": int((status == "error").sum()),
        "timeout": int((status == "timeout").sum()), "nonfinite": int(rows["nonfinite"][mine].sum()),
        "penetrations": int(rows["penetration"][ok].sum()),
        "min_clearance": float(np.nanmin(rows["min_obstacle_clearance"][with_obstacles])) if with_obstacles.any()
        else math.inf,
        "obstacle_collisions": int(np.nansum(rows["obstacle_collisions"][ok])),
        "robot_collisions": int(np.nansum(rows["robot_collisions"][ok])),
        "runs_with_robot_collisions": int((rows["robot_collisions"][ok] > 0).sum()),
        "iae_per_robot_median": float(np.median((_iae_total(rows) / n)[ok])) if ok.any() else math.nan,
        "final_error_median": float(np.median(final)) if final.size else math.nan,
        "converged_share": float((final < FINAL_ERROR_TARGET).mean()) if final.size else math.nan,
        "formation_error_median": float(np.median(formation)) if formation.size else math.nan,
        "in_formation_share": float((formation < FINAL_ERROR_TARGET).mean()) if formation.size else math.nan,
        "failure_share": failures / solves if solves else 0.0,
        "rescues": int(np.nansum(rows["rescues"][ok])), "fallbacks": int(np.nansum(rows["fallbacks"][ok])),
        "us_median": float(np.median(rows["us_median"][ok])) if ok.any() else math.nan,
        "us_p95": float(np.median(rows["us_p95"][ok])) if ok.any() else math.nan,
    }


def ranking(summaries: dict[str, dict[str, Any]]) -> list[str]:
    """Labels best first: fewest unsafe or unfinished runs (penetrations, runs with a robot collision,
    errors, timeouts), then the largest share of converged runs, then the lowest median IAE per robot."""
    def key(label: str) -> tuple[float, float, float]:
        s = summaries[label]
        bad = s["penetrations"] + s["runs_with_robot_collisions"] + s["error"] + s["timeout"]
        conv = s["converged_share"] if math.isfinite(s["converged_share"]) else -1.0
        iae = s["iae_per_robot_median"] if math.isfinite(s["iae_per_robot_median"]) else math.inf
        return (bad, -conv, iae)

    return sorted(summaries, key=key)


def _matched(rows: _Rows, a: str, b: str) -> tuple[np.ndarray, np.ndarray]:
    """Row indices of a's and b's ok runs on the same (scenario, seed), aligned."""
    ok = rows["status"] == "ok"
    keys = [f"{k}|{s:.0f}" for k, s in zip(rows["scenario_key"], rows["seed"])]
    index = {lab: {keys[i]: i for i in np.flatnonzero(ok & (rows["controller"] == lab))} for lab in (a, b)}
    common = sorted(set(index[a]) & set(index[b]))
    return (np.array([index[a][k] for k in common], dtype=int), np.array([index[b][k] for k in common], dtype=int))


def pairwise(rows: _Rows, a: str, b: str, plant: str | None = None) -> dict[str, Any]:
    """Win rates of ``a`` over ``b`` on IAE, on the final consensus error and on the final formation
    error, on matched runs (of ``plant`` only, if given)."""
    ia, ib = _matched(rows, a, b)
    if plant is not None:
        keep = rows["plant"][ia] == plant
        ia, ib = ia[keep], ib[keep]
    iae = _iae_total(rows)
    final = rows["final_consensus_error"]
    with_graph = rows["edges"][ia] > 0
    out = {"a": a, "b": b, "runs": int(ia.size), "iae": win_rate(iae[ia], iae[ib]),
           "final": win_rate(final[ia], final[ib]),
           "formation": win_rate(rows["final_formation_error"][ia], rows["final_formation_error"][ib]),
           "iae_graph": win_rate(iae[ia][with_graph], iae[ib][with_graph])}
    ratio = iae[ia] / np.where(iae[ib] > 0, iae[ib], np.nan)
    out["iae_ratio_median"] = float(np.nanmedian(ratio)) if ia.size and np.isfinite(ratio).any() else math.nan
    return out


# ------------------------------------------------------------------------------------------ figures
def _ecdf(ax: Any, values: np.ndarray, label: str, color: str) -> None:
    v = np.sort(values[np.isfinite(values)])
    if v.size:
        ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", label=f"{label} ({v.size})", color=color)


def _colors(labels: Sequence[str]) -> dict[str, str]:
    return {lab: CONTROLLER_COLORS[i % len(CONTROLLER_COLORS)] for i, lab in enumerate(labels)}


def _plot_safety(rows: _Rows, labels: list[str], path: Path) -> None:
    fig = new_figure(10, 4)
    ax1, ax2 = fig.subplots(1, 2)
    colors = _colors(labels)
    ok = rows["status"] == "ok"
    gap = rows["min_inter_robot_distance"] - 2.0 * rows["robot_radius"]
    for lab in labels:
        mine = ok & (rows["controller"] == lab)
        _ecdf(ax1, rows["min_obstacle_clearance"][mine & (rows["obstacles"] > 0)], lab, colors[lab])
        _ecdf(ax2, gap[mine & (rows["n"] > 1)], lab, colors[lab])
    ax1.axvline(-PENETRATION_TOLERANCE, color="k", lw=0.8, ls="--")
    ax2.axvline(0.0, color="k", lw=0.8, ls="--")
    ax1.set(xlabel="min distance to an obstacle − d_safe [m]", ylabel="share of runs ≤ x",
            title="Obstacle clearance (runs with obstacles)")
    ax2.set(xlabel="min distance between robots − 2·robot radius [m]", title="Inter-robot clearance")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # (a family without obstacles draws no clearance curve)
            ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def _plot_accuracy(rows: _Rows, labels: list[str], path: Path) -> None:
    fig = new_figure(10, 4)
    ax1, ax2 = fig.subplots(1, 2)
    colors = _colors(labels)
    ok = rows["status"] == "ok"
    per_robot = _iae_total(rows) / rows["n"]
    for lab in labels:
        mine = ok & (rows["controller"] == lab)
        _ecdf(ax1, per_robot[mine], lab, colors[lab])
        _ecdf(ax2, rows["final_consensus_error"][mine], lab, colors[lab])
    ax2.axvline(FINAL_ERROR_TARGET, color="k", lw=0.8, ls="--")
    ax1.set(xscale="log", xlabel="IAE per robot, x + y [m·s]", ylabel="share of runs ≤ x", title="IAE")
    ax2.set(xscale="log", xlabel="final mean consensus error [m]", title="Final error (Eq. 38)")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def _plot_compute(rows: _Rows, labels: list[str], path: Path) -> None:
    fig = new_figure(6, 4.5)
    ax = fig.subplots()
    colors = _colors(labels)
    ok = rows["status"] == "ok"
    for lab in labels:
        mine = ok & (rows["controller"] == lab) & np.isfinite(rows["us_median"])
        sizes = np.unique(rows["n"][mine])
        if not sizes.size:
            continue
        med = [np.median(rows["us_median"][mine & (rows["n"] == s)]) for s in sizes]
        lo = [np.percentile(rows["us_median"][mine & (rows["n"] == s)], 25) for s in sizes]
        hi = [np.percentile(rows["us_median"][mine & (rows["n"] == s)], 75) for s in sizes]
        ax.errorbar(sizes, med, yerr=[np.subtract(med, lo), np.subtract(hi, med)], marker="o", capsize=3,
                    label=lab, color=colors[lab])
    ax.set(xscale="log", yscale="log", xlabel="robots", ylabel="µs per robot-step (median; bars: quartiles)",
           title="Compute against team size")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def _plot_pairs(results: list[dict[str, Any]], path: Path) -> None:
    fig = new_figure(7, 1.8 + 0.5 * len(results))
    ax = fig.subplots()
    for y, r in enumerate(results):
        for dy, key, color in ((-0.15, "iae", "#1f77b4"), (0.15, "final", "#d62728")):
            w = r[key]
            if not math.isfinite(w["rate"]):
                continue
            ax.errorbar([w["rate"]], [y + dy], xerr=[[w["rate"] - w["low"]], [w["high"] - w["rate"]]], fmt="o",
                        color=color, capsize=3, label=("IAE" if key == "iae" else "final error") if y == 0 else None)
    ax.axvline(0.5, color="k", lw=0.8, ls="--")
    ax.set_yticks(range(len(results)), [f"{r['a']} vs {r['b']} ({r['runs']})" for r in results])
    ax.set(xlim=(-0.02, 1.02), ylim=(len(results) - 0.5, -0.5),
           xlabel="win rate of the first controller (a win: its figure is lower; 95 % bootstrap CI)",
           title="Pairwise comparisons on the same runs")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    save_figure(fig, path)


# ------------------------------------------------------------------------------------------ report
def _fmt(x: float, spec: str = ".3g") -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _ci(w: dict[str, float]) -> str:
    if not math.isfinite(w["rate"]):
        return "—"
    return f"{100 * w['rate']:.0f} % [{100 * w['low']:.0f}, {100 * w['high']:.0f}] (n={w['n']})"


def _team_lines(rows: _Rows, labels: list[str], pairs: Sequence[tuple[str, str]]) -> list[str]:
    """The "By team" section: per (plant, graph), each controller's shares of runs under the final-error
    target (Eq. 38 / formation error) and each pair's IAE win rate."""
    ok = rows["status"] == "ok"
    teams = sorted({(str(p), str(g)) for p, g in zip(rows["plant"].tolist(), rows["graph"].tolist())})
    if len(teams) < 2:
        return []
    head = [f"{lab}: Eq. 38 / formation < {FINAL_ERROR_TARGET:g} m" for lab in labels] + \
        [f"IAE win rate {a} vs {b}" for a, b in pairs]
    lines = ["## By team", "", "Shares of runs under the final-error target and pairwise IAE win rates (as above, "
             "without intervals) per plant and graph.", "",
             "| plant | graph | runs | " + " | ".join(head) + " |", "|---|---|---|" + "---|" * len(head)]
    iae = _iae_total(rows)
    for plant, graph in teams:
        team = ok & (rows["plant"] == plant) & (rows["graph"] == graph)
        cells = []
        for lab in labels:
            mine = team & (rows["controller"] == lab)
            if not mine.any():
                cells.append("–")
                continue
            final = (rows["final_consensus_error"][mine] < FINAL_ERROR_TARGET).mean()
            formation = (rows["final_formation_error"][mine] < FINAL_ERROR_TARGET).mean()
            cells.append(f"{100 * final:.0f} % / {100 * formation:.0f} %")
        for a, b in pairs:
            ia, ib = _matched(rows, a, b)
            keep = team[ia]
            wins = win_rate(iae[ia][keep], iae[ib][keep]) if keep.any() else None
            cells.append(f"{100 * wins['rate']:.0f} % (n={int(keep.sum())})" if wins else "–")
        runs = int(len(set(rows["scenario_key"][team].tolist())))
        lines.append(f"| {plant} | {graph} | {runs} | " + " | ".join(cells) + " |")
    return lines + [""]


def _worst_lines(rows: _Rows, limit: int = 10) -> list[str]:
    ok = rows["status"] == "ok"
    bad = np.flatnonzero(ok & (rows["penetration"] | (rows["robot_collisions"] > 0)))
    if not bad.size:
        return []
    order = bad[np.lexsort((-rows["robot_collisions"][bad], rows["min_obstacle_clearance"][bad]))][:limit]
    out = ["## Least safe runs", "", "| controller | scenario | plant | seed | clearance [m] | robot collisions |",
           "|---|---|---|---|---|---|"]
    for i in order:
        out.append(f"| {rows['controller'][i]} | `{rows['scenario'][i]}` (n={rows['n'][i]:.0f}, "
                   f"speed {rows['speed'][i]:g}) | {rows['plant'][i]} | {rows['seed'][i]:.0f} | "
                   f"{_fmt(rows['min_obstacle_clearance'][i], '.4f')} | {rows['robot_collisions'][i]:.0f} |")
    return out + [""]


def _error_lines(rows: _Rows, limit: int = 10) -> list[str]:
    failed = np.flatnonzero(rows["status"] != "ok")
    if not failed.size:
        return []
    groups: dict[tuple[str, str, str], int] = {}
    for i in failed:
        msg = str(rows["message"][i] or "").splitlines()[0][:160]
        k = (str(rows["controller"][i]), str(rows["status"][i]), msg)
        groups[k] = groups.get(k, 0) + 1
    out = ["## Runs that did not finish", "", "| controller | status | runs | message |", "|---|---|---|---|"]
    for (lab, status, msg), count in sorted(groups.items(), key=lambda kv: -kv[1])[:limit]:
        out.append(f"| {lab} | {status} | {count} | {msg.replace('|', '/')} |")
    return out + [""]


def build_report(table: pa.Table, folder: str | Path, pairs: Sequence[tuple[str, str]] | None = None,
                 title: str = "sweep", description: str = "", name: str = "report") -> Path:
    """Write ``<name>.md`` and its figures (``safety.png``, ``accuracy.png``, ``compute.png``,
    ``pairs.png``, prefixed ``<name>_`` unless ``name`` is ``"report"``) into ``folder`` from a
    results table; returns the report's path.

    ``pairs``: controller labels compared pairwise (default every pair); pairs naming a label
    without runs are left out.
    """
    folder = Path(folder)
    lines = _report_lines(table, folder, "" if name == "report" else f"{name}_", pairs, title, description)
    return atomic_write_text(folder / f"{name}.md", "\n".join(lines))


def build_reports(parts: Sequence[tuple[pa.Table, Sequence[tuple[str, str]] | None, str, str]],
                  folder: str | Path, name: str = "report", title: str = "Results") -> Path:
    """One document ``<name>.md`` of several sweeps' reports, each a section under ``# title``;
    ``parts``: ``(table, pairs, sweep title, description)`` per sweep. The figures of sweep k are
    prefixed ``<name>_`` (the first) or ``<name>_<sweep title>_``."""
    folder = Path(folder)
    lines = [f"# {title}", ""]
    used: set[str] = set()
    for k, (table, pairs, sweep, description) in enumerate(parts):
        prefix = f"{name}_" if k == 0 else f"{name}_{re.sub(r'[^A-Za-z0-9_-]+', '-', sweep)}_"
        if prefix in used:  # two sweeps of one title: their figures apart
            prefix = f"{prefix}{k + 1}_"
        used.add(prefix)
        lines += [("#" + line) if line.startswith("#") else line
                  for line in _report_lines(table, folder, prefix, pairs, sweep, description)]
    return atomic_write_text(folder / f"{name}.md", "\n".join(lines))


def _report_lines(table: pa.Table, folder: Path, prefix: str, pairs: Sequence[tuple[str, str]] | None,
                  title: str, description: str) -> list[str]:
    """The report's Markdown lines; its figures are written into ``folder`` as ``<prefix><kind>.png``."""
    fig = {k: f"{prefix}{k}.png" for k in ("safety", "accuracy", "compute", "pairs", "robustness")}
    rows = _Rows(table)
    if rows.n_rows == 0:
        raise ValueError(f"{folder}: no results to report on")
    labels = rows.labels()
    pairs = list(itertools.combinations(labels, 2)) if pairs is None else \
        [p for p in pairs if p[0] in labels and p[1] in labels]
    summaries = {lab: controller_summary(rows, lab) for lab in labels}
    scenarios = len(set(rows["scenario_key"].tolist()))
    lines = [f"# Sweep `{title}`", ""]
    if description:
        lines += [description.strip(), ""]
    plants = ", ".join(sorted(set(map(str, rows["plant"].tolist()))))
    sizes = rows["n"][np.isfinite(rows["n"])]
    lines += [f"{rows.n_rows} runs: {scenarios} scenarios ({plants}; {sizes.min():.0f}–{sizes.max():.0f} robots) × "
              f"{len(labels)} controllers × {len(set(rows['seed'].tolist()))} seed(s).", "",
              "## Safety and status", "",
              "| controller | runs | ok | error | timeout | NaN | penetrations | min clearance [m] | "
              "obstacle collisions | robot collisions (runs) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for lab, s in summaries.items():
        lines.append(f"| {lab} | {s['runs']} | {s['ok']} | {s['error']} | {s['timeout']} | {s['nonfinite']} | "
                     f"{s['penetrations']} | {_fmt(s['min_clearance'], '.4f')} | {s['obstacle_collisions']} | "
                     f"{s['robot_collisions']} ({s['runs_with_robot_collisions']}) |")
    lines += ["", f"Penetration: closer than d_safe − {PENETRATION_TOLERANCE:g} m to an obstacle at some step. "
              "Collision counts are onsets (a robot entering a safe disc; a pair of robots coming closer than "
              "twice the robot radius).", "", f"![safety]({fig['safety']})", "",
              "## Accuracy, solver health and compute", "",
              f"| controller | IAE per robot, median [m·s] | final error, median [m] | final error < "
              f"{FINAL_ERROR_TARGET:g} m | formation error, median [m] | formation error < {FINAL_ERROR_TARGET:g} m | "
              "solver failures | rescues | fallbacks | µs/robot-step median | p95 |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for lab, s in summaries.items():
        lines.append(f"| {lab} | {_fmt(s['iae_per_robot_median'])} | {_fmt(s['final_error_median'])} | "
                     f"{_fmt(100 * s['converged_share'], '.0f')} % | {_fmt(s['formation_error_median'])} | "
                     f"{_fmt(100 * s['in_formation_share'], '.0f')} % | {_fmt(100 * s['failure_share'], '.3f')} % | "
                     f"{s['rescues']} | {s['fallbacks']} | {_fmt(s['us_median'], '.0f')} | "
                     f"{_fmt(s['us_p95'], '.0f')} |")
    lines += ["", "IAE: the tables' metric (body frame, leader term omitted), x + y, summed over robots and "
              "divided by n. Final error: mean ‖e_i‖ of Eq. 38 after the last step. Formation error: mean "
              "‖p_i − p_L − Δ_i‖ after the last step, each robot's distance from its slot (Eq. 38's e_i sums "
              "g_i disagreements: on a complete graph it magnifies small residuals about n-fold, and a team "
              "that lags its leader together shows only in the pinned robots' terms). Solver failures: share "
              "of solves. Compute: wall time of `act` per robot-step, first step excluded.", "",
              f"![accuracy]({fig['accuracy']})", "", f"![compute]({fig['compute']})", ""]
    results = [pairwise(rows, a, b) for a, b in pairs]
    if results:
        lines += ["## Pairwise comparisons", "",
                  "Win rate of the first controller on the runs both finished (same scenario and seed; lower "
                  "is better, ties count ½), with 95 % bootstrap confidence intervals. Final error: Eq. 38's; "
                  "formation error: the distance from the slot, which also counts a team that does not follow "
                  "its leader (standing still, it keeps small Eq. 38 disagreements).", "",
                  "| first | second | runs | IAE win rate | IAE win rate, runs with a graph | final-error win rate | "
                  "formation-error win rate | median IAE ratio |", "|---|---|---|---|---|---|---|---|"]
        for r in results:
            lines.append(f"| {r['a']} | {r['b']} | {r['runs']} | {_ci(r['iae'])} | {_ci(r['iae_graph'])} | "
                         f"{_ci(r['final'])} | {_ci(r['formation'])} | {_fmt(r['iae_ratio_median'])} |")
        lines += ["", f"![pairs]({fig['pairs']})", ""]
        _plot_pairs(results, folder / fig["pairs"])
        plants = sorted(set(rows["plant"].tolist()))
        if len(plants) > 1:
            lines += ["### Pairwise comparisons by plant", "", "The same win rates on each plant's runs.", "",
                      "| first | second | plant | runs | IAE win rate | final-error win rate | "
                      "formation-error win rate |",
                      "|---|---|---|---|---|---|---|"]
            for a, b in pairs:
                for plant in plants:
                    r = pairwise(rows, a, b, plant)
                    lines.append(f"| {a} | {b} | {plant} | {r['runs']} | {_ci(r['iae'])} | {_ci(r['final'])} | "
                                 f"{_ci(r['formation'])} |")
            lines.append("")
    lines += _team_lines(rows, labels, pairs)
    options = {lab: opt for lab, opt in zip(rows["controller"].tolist(), rows["controller_options"].tolist())}
    lines += ["## Ranking", "", "Best first: fewest unsafe or unfinished runs (penetrations, runs with a robot "
              f"collision, errors, timeouts), then the largest share of runs with a final error under "
              f"{FINAL_ERROR_TARGET:g} m, then the lowest median IAE per robot.", "",
              "| rank | controller | unsafe or unfinished runs | final error < target | IAE per robot | options |",
              "|---|---|---|---|---|---|"]
    for rank, lab in enumerate(ranking(summaries), 1):
        sm = summaries[lab]
        bad = sm["penetrations"] + sm["runs_with_robot_collisions"] + sm["error"] + sm["timeout"]
        lines.append(f"| {rank} | {lab} | {bad} | {_fmt(100 * sm['converged_share'], '.0f')} % | "
                     f"{_fmt(sm['iae_per_robot_median'])} | `{options.get(lab) or '{}'}` |")
    lines += [""]
    curves = robustness_curves(table)
    if curves:  # the sweep varies an imperfection of the world
        lines += robustness_lines(curves, fig["robustness"])
        plot_robustness(curves, folder / fig["robustness"])
    lines += _worst_lines(rows) + _error_lines(rows)
    _plot_safety(rows, labels, folder / fig["safety"])
    _plot_accuracy(rows, labels, folder / fig["accuracy"])
    _plot_compute(rows, labels, folder / fig["compute"])
    return lines
