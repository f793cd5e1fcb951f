"""``formation-bench docs``: every measured figure of README.md and docs/*.md, generated from JSON.

A figure in the documentation is never typed by hand. It lives in a *block*::

    <!-- generated: NAME (formation-bench docs) -->
    ... text made by BLOCKS[NAME] ...
    <!-- end generated -->

and the block's text is a function of the JSON files under ``docs/data/`` (copies of what the
benchmarks wrote) and of the code's published constants (Tables 1, 4, 6 and 8). Three uses:

- ``formation-bench docs --from out``: reads the benchmarks' outputs under ``out/`` (the layout of
  :data:`SOURCES`; a missing file is named with the command that makes it), checks them, copies them
  to ``docs/data/`` and rewrites every block and the figures made from the same data;
- ``formation-bench docs``: rewrites every block from ``docs/data/`` (after editing a renderer);
- ``formation-bench docs --check``: exits 1 naming every block whose committed text differs from what
  ``docs/data/`` gives, every registered block that no document holds, and every disagreement between
  the observation tables of ``docs/env.md`` / ``formation_env.env`` and
  :class:`formation_env.layout.ObsLayout`; nothing is written.

Nothing is written before every input has been read, checked and rendered; each file is written
atomically (:mod:`wmr_infra.files`). A missing or malformed input raises :class:`DocsError` naming
the file.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from controllers.config import SOLVER_ALIASES
from wmr_infra.files import atomic_write_json, atomic_write_text

from .compare import PUBLISHED_TABLE8, markdown_table

__all__ = [
    "BLOCKS",
    "INDEPENDENT_REFERENCE",
    "SOURCES",
    "Block",
    "DocsError",
    "Source",
    "check_docs",
    "check_observation_table",
    "load_data",
    "obs_dim_problems",
    "observation_table_problems",
    "read_sources",
    "render_blocks",
    "update_docs",
]

ROOT = Path(__file__).resolve().parents[1]
"""The project's checkout (README.md, docs/)."""
DATA = Path("docs") / "data"
"""Where the JSON the documentation is generated from lives, relative to the checkout."""
BEGIN = re.compile(r"<!-- generated: (?P<name>[A-Za-z0-9_.-]+) \(formation-bench docs\) -->")
END = "<!-- end generated -->"


class DocsError(ValueError):
    """An input of the documentation is missing or malformed, or a document's markers are broken."""


# --------------------------------------------------------------------------------------- references
INDEPENDENT_REFERENCE: Mapping[str, Any] = MappingProxyType({
    "seed": {
        "1.1": {"robot_0": (2.977, 1.343), "robot_1": (2.939, 0.916), "robot_2": (0.908, 1.399)},
        "1.2": {"robot_0": (1.920, 0.665), "robot_1": (1.973, 0.484), "robot_2": (0.490, 0.759)},
        "2.1": {"robot_0": (2.547, 0.807), "robot_1": (2.645, 0.676), "robot_2": (0.621, 1.157)},
        "2.2": {"robot_0": (1.820, 0.819), "robot_1": (1.925, 0.559), "robot_2": (0.442, 0.833)},
        "3": {"robot_0": (0.0236, 0.0321), "robot_1": (0.0257, 0.0318)},
    },
    "case3_bug_fixed": {"robot_0": (0.0272, 0.0322), "robot_1": (0.0298, 0.0312)},
    "closest_approach": {"straight": 0.3006, "curved": 0.3002},
})
"""IAE (x, y) per robot that an independent Python + CasADi + IPOPT reimplementation of the published
code reported (fidelity §6): ``seed`` with every published bug, ``case3_bug_fixed`` with the case-3
speed-term bug removed, and robot_0's closest approach to the obstacle centre [m] with the straight
(cases 1.x) and the curved leader (cases 2.x).
External reference values beside the published tables, not this project's measurements."""


# ------------------------------------------------------------------------------------------ sources
def _fail(where: str, what: str) -> DocsError:
    return DocsError(f"{where}: {what}")


def _need(doc: Any, keys: Sequence[str], where: str, what: str = "document") -> None:
    if not isinstance(doc, dict):
        raise _fail(where, f"expected a JSON object as the {what}, got {type(doc).__name__}")
    missing = [k for k in keys if k not in doc]
    if missing:
        raise _fail(where, f"the {what} lacks {', '.join(repr(k) for k in missing)}")


def _number(value: Any, where: str, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _fail(where, f"{what} must be a finite number, got {value!r}")
    return float(value)


def _iae(iae: Any, where: str, what: str) -> None:
    if not isinstance(iae, dict) or not iae:
        raise _fail(where, f"{what} must map robots to {{'x', 'y'}}, got {iae!r}")
    for agent, cell in iae.items():
        _need(cell, ("x", "y"), where, f"{what}[{agent!r}]")
        for ax in ("x", "y"):
            _number(cell[ax], where, f"{what}[{agent!r}][{ax!r}]")


def _check_reproduce(profile: str, solver: str, prediction: str) -> Callable[[Any, str], None]:
    def check(doc: Any, where: str) -> None:
        from .reproduce import CASES

        _need(doc, ("profile", "solver", "prediction", "cases"), where)
        got = (doc["profile"], SOLVER_ALIASES.get(doc["solver"], doc["solver"]), doc["prediction"])
        if got != (profile, solver, prediction):
            raise _fail(where, f"expected a reproduction with profile {profile}, solver {solver} and prediction "
                               f"{prediction}, got {', '.join(map(str, got))}")
        missing = [c for c in CASES if c not in doc["cases"]]
        if missing:
            raise _fail(where, f"cases {', '.join(missing)} are missing (every case study is needed)")
        for case, rec in doc["cases"].items():
            _need(rec, ("iae", "min_obstacle_distance", "d_safe", "solver_failures", "solve_ms"), where,
                  f"record of case {case}")
            _iae(rec["iae"], where, f"cases[{case!r}]['iae']")
            _number(rec["min_obstacle_distance"], where, f"cases[{case!r}]['min_obstacle_distance']")
    return check


def _check_timing(doc: Any, where: str) -> None:
    from .reproduce import CASES

    _need(doc, ("configs", "seed_ipopt_rk4", "speedup", "speedup_vs_rk4"), where)
    if not isinstance(doc["configs"], list) or len(doc["configs"]) != 4:
        raise _fail(where, "'configs' must list the four profile × solver configurations")
    for cfg in [*doc["configs"], doc["seed_ipopt_rk4"]]:
        _need(cfg, ("profile", "solver", "prediction", "cases"), where, "configuration")
        missing = [c for c in CASES if c not in cfg["cases"]]
        if missing:
            raise _fail(where, f"{cfg['profile']} + {cfg['solver']}: cases {', '.join(missing)} are missing")
        for case, t in cfg["cases"].items():
            _need(t, ("median", "p95"), where, f"time of case {case}")
            _number(t["median"], where, f"case {case} median")


COMPARE_CONTROLLERS: tuple[str, ...] = ("nmpc", "nmpc-seed", "dlpc", "dlpc-pretrained", "dlpc-frozen")
"""The controllers the documentation compares on case 3."""


def _check_compare(doc: Any, where: str) -> None:
    _need(doc, ("scenario", "controllers"), where)
    if doc["scenario"] != "case3":
        raise _fail(where, f"expected a comparison on case3, got {doc['scenario']!r}")
    missing = [c for c in COMPARE_CONTROLLERS if c not in doc["controllers"]]
    if missing:
        raise _fail(where, f"controllers {', '.join(missing)} are missing")
    for name, rec in doc["controllers"].items():
        _need(rec, ("iae", "mean_consensus_error", "compute_us_per_robot_step", "min_obstacle_distance", "d_safe",
                    "collisions", "failures"), where, f"record of {name}")
        _iae(rec["iae"], where, f"controllers[{name!r}]['iae']")
        _need(rec["compute_us_per_robot_step"], ("median", "p95"), where, f"compute of {name}")


def _check_scale(controller: str) -> Callable[[Any, str], None]:
    def check(doc: Any, where: str) -> None:
        _need(doc, ("controller", "results"), where)
        if doc["controller"] != controller:
            raise _fail(where, f"expected the {controller} scale benchmark, got {doc['controller']!r}")
        if not isinstance(doc["results"], list) or not doc["results"]:
            raise _fail(where, "'results' must be a non-empty list")
        for r in doc["results"]:
            _need(r, ("robots", "us_per_robot_step", "peak_rss_mb"), where, "result")
            _need(r["us_per_robot_step"], ("median", "p95"), where, f"time of {r['robots']} robots")
    return check


def _check_ppo(doc: Any, where: str) -> None:
    _need(doc, ("config", "zero_action", "evaluations", "best", "finished", "wall_time_s"), where)
    if doc["finished"] is not True:
        raise _fail(where, "the training run did not finish ('finished' is not true)")
    if not isinstance(doc["evaluations"], list) or not doc["evaluations"]:
        raise _fail(where, "'evaluations' must be a non-empty list")
    for what, ev in (("zero_action", doc["zero_action"]), ("best", doc["best"]),
                     ("last evaluation", doc["evaluations"][-1])):
        _need(ev, ("mean_consensus_error", "iae_total", "collisions", "return"), where, what)


def _trim_ppo(doc: dict) -> dict:
    """The training record without the per-episode lists (the documentation uses the summaries)."""
    out = dict(doc)
    out["zero_action"] = {k: v for k, v in doc["zero_action"].items() if k != "episodes"}
    out["evaluations"] = [{k: v for k, v in ev.items() if k != "episodes"} for ev in doc["evaluations"]]
    return out


def _check_family(doc: Any, where: str) -> None:
    _need(doc, ("family", "split", "config", "rounds", "best_round", "riccati", "throughput"), where)
    if not isinstance(doc["rounds"], list) or not doc["rounds"] or not doc["best_round"]:
        raise _fail(where, "the training record has no finished round")
    best = doc["rounds"][doc["best_round"] - 1]
    for r in (best, doc["rounds"][-1], doc["riccati"]):  # (rounds between evaluations have no figures)
        for key in ("validation", "test_curve"):
            _need(r.get(key, {}), ("final_consensus_error", "collisions"), where, f"{key} figures")


def _trim_family(doc: dict) -> dict:
    """The training record without the per-scenario lists and the spec's text."""
    def summary(x: dict) -> dict:
        return {k: v for k, v in x.items() if k not in ("per_scenario_final", "scenarios")}

    out = {k: v for k, v in doc.items() if k not in ("split", "family", "rounds", "riccati")}
    out["family"] = {k: v for k, v in doc["family"].items() if k not in ("text", "source")}  # (source: a path)
    out["split"] = {k: len(v) if isinstance(v, list) else v for k, v in doc["split"].items()}
    out["riccati"] = {k: summary(v) for k, v in doc["riccati"].items()}
    out["rounds"] = [{k: summary(v) if isinstance(v, dict) else v for k, v in r.items()} for r in doc["rounds"]]
    return out


def _check_family_throughput(doc: Any, where: str) -> None:
    _need(doc, ("spec", "rounds", "episodes_per_round", "evaluate_every", "evaluation_teams", "repeats", "results",
                "speedup", "ceiling"), where)
    _need(doc["ceiling"], ("processes", "ceiling"), where, "ceiling")
    for r in doc["results"]:
        _need(r, ("workers", "episodes", "evaluation_episodes", "wall_s", "episodes_per_minute"), where, "result")


def _check_family_combination(doc: Any, where: str) -> None:
    _need(doc, ("episodes", "episodes_per_round", "sum", "mean", "serial", "riccati", "against_serial"), where)
    for label in ("sum", "mean", "serial", "riccati"):
        for key in ("validation", "test_curve"):
            _need(doc[label].get(key, {}), ("final_consensus_error", "mean_consensus_error"), where,
                  f"{label} {key} figures")
    for label in ("sum", "mean"):
        for key in ("validation", "test_curve"):
            for metric in ("final", "mean"):
                _need(doc["against_serial"].get(label, {}).get(key, {}).get(metric, {}),
                      ("teams", "relative_difference", "low", "high"), where, f"{label} against serial")


def _check_training(doc: Any, where: str) -> None:
    _need(doc, ("checkpoint", "scenario_family", "episodes", "seed", "best_episode", "evaluations"), where)
    evs = doc["evaluations"]
    if not isinstance(evs, list) or not evs:
        raise _fail(where, "'evaluations' must be a non-empty list")
    for ev in evs:
        _need(ev, ("episode", "mean_consensus_error", "iae_total", "clean"), where, "evaluation")
    if not any(ev["episode"] == doc["best_episode"] for ev in evs):
        raise _fail(where, f"no evaluation of the best episode {doc['best_episode']}")


def _read_checkpoint(path: Path) -> dict:
    """The training record of a DLPC checkpoint (its metadata), as the documentation stores it."""
    from baselines.dlpc.checkpoint import load_checkpoint

    doc = load_checkpoint(path)
    extra = doc.get("extra", {})
    try:
        rel = str(path.resolve().relative_to(ROOT))
    except ValueError:
        rel = str(path)
    return {"checkpoint": rel, "scenario_family": doc["scenario_family"], "episodes": doc["episodes"],
            "training_steps": doc["training_steps"], "seed": extra.get("seed"),
            "best_episode": extra.get("best_episode"), "evaluations": extra.get("evaluations")}


@dataclass(frozen=True)
class Source:
    """One input of the documentation: ``docs/data/<name>.json``, copied from ``path`` under the
    benchmarks' output folder (``checkpoint``: read from a DLPC checkpoint of the checkout instead).

    ``command`` makes the file (``{out}``: the output folder); ``check`` raises :class:`DocsError`
    naming the file when the document lacks what the blocks use; ``trim`` drops what they do not."""

    name: str
    path: str
    command: str
    check: Callable[[Any, str], None]
    trim: Callable[[dict], dict] | None = None
    checkpoint: bool = False


SOURCES: tuple[Source, ...] = (
    Source("reproduce-seed", "reproduce/reproduce.json", "formation-bench reproduce --timing --out {out}/reproduce",
           _check_reproduce("seed", "ipopt", "cvodes")),
    Source("timing", "reproduce/timing.json", "formation-bench reproduce --timing --out {out}/reproduce",
           _check_timing),
    Source("reproduce-corrected", "reproduce-corrected/reproduce.json",
           "formation-bench reproduce --profile corrected --out {out}/reproduce-corrected",
           _check_reproduce("corrected", "sqp", "rk4")),
    Source("compare-case3", "compare/compare.json",
           "formation-bench compare --scenario case3 --controllers " + ",".join(COMPARE_CONTROLLERS) +
           " --out {out}/compare", _check_compare),
    Source("scale-nmpc", "scale/scale_nmpc.json",
           "formation-bench scale --controller nmpc,dlpc --robots 10,100,1000,10000 --nmpc-robots 10,20,100 "
           "--out {out}/scale", _check_scale("nmpc")),
    Source("scale-dlpc", "scale/scale_dlpc.json",
           "formation-bench scale --controller nmpc,dlpc --robots 10,100,1000,10000 --nmpc-robots 10,20,100 "
           "--out {out}/scale", _check_scale("dlpc")),
    Source("ppo-case3", "ppo/evaluations.json", "formation-train ppo --scenario case3 --out {out}/ppo", _check_ppo,
           trim=_trim_ppo),
    Source("dlpc-family", "train/learned-family-dlpc/training.json",
           "formation-train dlpc --family sweeps/learned-family.toml --workers 2 --out {out}/train/learned-family-dlpc",
           _check_family, trim=_trim_family),
    Source("family-throughput", "family-throughput.json", "formation-bench family-throughput --out {out}",
           _check_family_throughput),
    Source("family-combination", "family-combination.json", "formation-bench family-combination --out {out}",
           _check_family_combination),
    Source("dlpc-training", "baselines/dlpc/pretrained/case3.dlpc",
           "formation-train dlpc --scenario case3 --episodes 100 --seed 0 --out baselines/dlpc/pretrained/case3.dlpc",
           _check_training, checkpoint=True),
)
"""Every input, in the order they are read. ``formation-bench docs --from out`` expects the layout
of the commands above (run from the checkout)."""
_SOURCE = {s.name: s for s in SOURCES}


def _load_json(path: Path) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DocsError(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DocsError(f"{path}: cannot be read ({exc})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise DocsError(f"{path}: not valid JSON ({exc})") from None


def read_sources(out: Path) -> dict[str, Any]:
    """Read and check every source from a benchmark output folder (a checkpoint source: from this
    package's checkout); returns ``{name: document}``."""
    docs = {}
    for src in SOURCES:
        path = (ROOT / src.path) if src.checkpoint else (out / src.path)  # a checkpoint belongs to the code
        make = src.command.format(out=out)
        if not path.is_file():
            raise DocsError(f"{path}: missing; make it with `{make}`")
        if src.checkpoint:
            try:
                doc = _read_checkpoint(path)
            except ValueError as exc:
                raise DocsError(f"{path}: {exc}") from None
        else:
            doc = _load_json(path)
        try:
            src.check(doc, str(path))
        except DocsError as exc:
            raise DocsError(f"{exc}; make it again with `{make}`") from None
        docs[src.name] = src.trim(doc) if src.trim else doc
    return docs


def load_data(data: Path) -> dict[str, Any]:
    """Read and check every ``docs/data/<name>.json``; returns ``{name: document}``."""
    docs = {}
    for src in SOURCES:
        path = data / f"{src.name}.json"
        if not path.is_file():
            raise DocsError(f"{path}: missing; `{src.command.format(out='out')}`, then "
                            "`formation-bench docs --from out` makes it")
        doc = _load_json(path)
        src.check(doc, str(path))
        docs[src.name] = doc
    return docs


# ------------------------------------------------------------------------------------------ helpers
def _f(x: float, digits: int) -> str:
    return f"{x:.{digits}f}"


def _cells(iae: Mapping[str, Mapping[str, float]], digits: int) -> str:
    """``x, y · x, y · …`` per robot."""
    return " · ".join(f"{_f(v['x'], digits)}, {_f(v['y'], digits)}" for v in iae.values())


def _published(case: str) -> dict[str, dict[str, float]]:
    from .reproduce import PUBLISHED

    return {a: {"x": x, "y": y} for a, (x, y) in PUBLISHED[case].items()}




def _max_dev(iae: Mapping[str, Mapping[str, float]], pub: Mapping[str, Mapping[str, float]]) -> float:
    return max(abs(iae[a][ax] - pub[a][ax]) for a in pub for ax in ("x", "y"))


def _digits(case: str) -> int:
    return 4 if case == "3" else 3


# ------------------------------------------------------------------------------------------- blocks
def _readme_results(d: Mapping[str, Any]) -> list[str]:
    seed = d["reproduce-seed"]["cases"]
    rows = []
    for case, rec in seed.items():
        pub = _published(case)
        a = next(iter(pub))
        rows.append([case, f"{_f(pub[a]['x'], _digits(case) - 1)}, {_f(pub[a]['y'], _digits(case) - 1)}",
                     f"{_f(rec['iae'][a]['x'], _digits(case))}, {_f(rec['iae'][a]['y'], _digits(case))}",
                     f"{_max_dev(rec['iae'], pub):.4f}"])
    out = ["The dissertation's tables (IAE per axis, x and y; `formation-bench reproduce`, the `seed` profile "
           "with IPOPT):", "",
           *markdown_table(["case", "published, robot_0", "reproduced, robot_0", "largest deviation, every cell"],
                           rows), ""]
    c = d["compare-case3"]["controllers"]
    rows = []
    for name, what in (("nmpc", "consensus NMPC, `corrected` + sqp"), ("nmpc-seed", "consensus NMPC, `seed` + IPOPT"),
                       ("dlpc", "DLPC, defaults"), ("dlpc-pretrained", "DLPC, shipped checkpoint")):
        rec = c[name]
        rows.append([f"`{name}` ({what})", _cells(rec["iae"], 4), _f(rec["mean_consensus_error"], 3),
                     f"{rec['compute_us_per_robot_step']['median']:.0f}", str(rec["collisions"])])
    for name in ("nmpc", "dlpc"):
        rows.append([f"published {name.upper()} (Table 8)", _cells(PUBLISHED_TABLE8[name], 3), "", "", ""])
    out += ["Case study 3, NMPC against DLPC (`formation-bench compare --scenario case3`):", "",
            *markdown_table(["controller", "IAE x, y per robot", "mean e [m]", "µs per robot-step (median)",
                             "collisions"], rows)]
    return out


def _benchmarks_reproduce(d: Mapping[str, Any]) -> list[str]:
    seed, corr = d["reproduce-seed"]["cases"], d["reproduce-corrected"]["cases"]
    rows = []
    for case, rec in seed.items():
        k = _digits(case)
        rows.append([case, _cells(_published(case), k - 1), _cells(rec["iae"], k), _cells(corr[case]["iae"], k)])
    out = markdown_table(["case", "published (robot_0 x, y · robot_1 · robot_2)", "`seed` + IPOPT",
                          "`corrected` + sqp"], rows)
    rows = []
    for case, rec in seed.items():
        rows.append([case, f"{rec['d_safe']:.2f}", f"{rec['min_obstacle_distance']:.4f}",
                     f"{corr[case]['min_obstacle_distance']:.4f}",
                     f"{rec['solver_failures']} / {corr[case]['solver_failures']}"])
    out += ["", "Closest approach of a robot's point C to the obstacle centre and failed solves:", "",
            *markdown_table(["case", "d_safe [m]", "`seed` closest [m]", "`corrected` closest [m]",
                     "failed solves (`seed` / `corrected`)"], rows)]
    return out


def _nmpc_timing(d: Mapping[str, Any]) -> list[str]:
    t = d["timing"]
    cases = list(t["speedup"])
    configs = [t["configs"][0], t["seed_ipopt_rk4"], *t["configs"][1:]]
    rows = [[f"`{c['profile']}`", c["solver"], c["prediction"]] +
            [f"{c['cases'][k]['median']:.2f} / {c['cases'][k]['p95']:.2f}" for k in cases] for c in configs]
    out = ["Control time per robot-step, ms (median / p95; formation and tracking layers, "
           "`formation-bench reproduce --timing`):", "",
           *markdown_table(["profile", "solver", "prediction"] + [f"case {k}" for k in cases], rows), "",
           "Speed-up of `corrected` + sqp over `seed` + IPOPT (CVODES): " +
           ", ".join(f"case {k} {t['speedup'][k]:.1f}×" for k in cases) +
           "; over `seed` + IPOPT with RK4: " + ", ".join(f"case {k} {t['speedup_vs_rk4'][k]:.1f}×" for k in cases) +
           "."]
    plain = [k for k, v in t.get("tracking_layer", {}).items() if not v]
    if plain:
        out[-1] += (f" Case {', '.join(plain)} runs on the kinematic plant (no tracking layer), where both `seed` "
                    "+ IPOPT rows are the same run.")
    return out


def _dlpc_case3(d: Mapping[str, Any]) -> list[str]:
    c = d["compare-case3"]["controllers"]
    rows = [["published DLPC (Table 8)", *(f"{v['x']:.3f}, {v['y']:.3f}" for v in PUBLISHED_TABLE8["dlpc"].values()),
             "", "", "", ""]]
    what = {"dlpc-pretrained": "the shipped checkpoint, learning online",
            "dlpc": "defaults: Riccati start, no coupling blocks, online",
            "dlpc-frozen": "the shipped weights, frozen",
            "nmpc": "NMPC `corrected` + sqp, for reference"}
    for name, text in what.items():
        rec = c[name]
        rows.append([f"`{name}` ({text})", *(f"{v['x']:.3f}, {v['y']:.3f}" for v in rec["iae"].values()),
                     f"{rec['mean_consensus_error']:.3f}", f"{rec['min_obstacle_distance']:.3f}",
                     str(rec["collisions"]), str(rec["failures"])])
    agents = list(next(iter(c.values()))["iae"])
    out = markdown_table(["controller", *agents, "mean e [m]", f"closest approach [m] (d_safe {c['dlpc']['d_safe']:g})",
                  "collisions", "failed sweeps"], rows)
    pre, pub = c["dlpc-pretrained"]["iae"], PUBLISHED_TABLE8["dlpc"]
    ratio = {ax: max(pre[a][ax] / pub[a][ax] for a in pub) for ax in ("x", "y")}
    hits = c["dlpc-pretrained"]["collisions"]
    out += ["", f"- Against Table 8, the shipped checkpoint (learning online) has at most {ratio['x']:.2f}× the "
                f"published IAE in x and {ratio['y']:.2f}× in y, and "
                + (f"{hits} collision(s)." if hits else "no collision.")]
    frozen = c["dlpc-frozen"]
    if frozen["collisions"]:
        out.append(f"- Frozen, the same weights come within {frozen['min_obstacle_distance']:.3f} m of the obstacle "
                   f"centre (d_safe {frozen['d_safe']:g}): online learning is what keeps them clear.")
    else:
        out.append("- Frozen, the same weights keep clear of the obstacle as well.")
    return out


def _dlpc_training(d: Mapping[str, Any]) -> list[str]:
    t = d["dlpc-training"]
    evs = t["evaluations"]
    start = evs[0]
    best = next(ev for ev in evs if ev["episode"] == t["best_episode"])
    clean = sum(bool(ev["clean"]) for ev in evs)
    clean_text = "every evaluation is clean" if clean == len(evs) else f"{clean} of {len(evs)} evaluations are clean"
    return [f"The shipped `{t['checkpoint']}` was made by `formation-train dlpc --scenario {t['scenario_family']} "
            f"--episodes {t['episodes']} --seed {t['seed']} --out {t['checkpoint']}`. Its {len(evs)} evaluations "
            f"(episode 0: the Riccati start) take the mean error of Eq. 38 from "
            f"{start['mean_consensus_error']:.3f} m to {best['mean_consensus_error']:.3f} m, best after episode "
            f"{t['best_episode']}, and the table IAE summed over robots and axes from {start['iae_total']:.2f} "
            f"to {best['iae_total']:.2f}; {clean_text} "
            "(no collision, no clearance violation)."]


def _dlpc_family(d: Mapping[str, Any]) -> list[str]:
    t, tp = d["dlpc-family"], d["family-throughput"]  # (and d["family-combination"], below)
    cfg, split = t["config"], t["split"]
    best = t["rounds"][t["best_round"] - 1]
    ric = t["riccati"]
    speed = {r["workers"]: r["episodes_per_minute"] for r in tp["results"]}
    lines = [f"The shipped `baselines/dlpc/pretrained/family.dlpc` is the checkpoint of `formation-train dlpc "
             f"--family sweeps/{t['family']['name']}.toml --workers {cfg['workers']}`: "
             f"K = {cfg['max_neighbours']} neighbour slots, {len(t['rounds'])} rounds of "
             f"{cfg['episodes_per_round']} episodes on {split['train']} training teams, chosen on "
             f"{split['validation']} held-out ones (round {t['best_round']}).", "",
             "| mean final consensus error [m] | Riccati start | chosen round | last round |", "|---|---|---|---|"]
    last = t["rounds"][-1]
    for key, label in (("validation", f"validation ({split['validation']} training-split teams)"),
                       ("test_curve", f"test curve ({split['test_curve']} test-split teams)")):
        cells = [f"{x[key]['final_consensus_error']:.4f}" for x in (ric, best, last)]
        lines.append(f"| {label} | {' | '.join(cells)} |")
    c = d["family-combination"]
    lines += ["", f"The combination rules against the serial loop (`formation-bench family-combination`), each "
              f"on the same {c['episodes']} training episodes ({c['episodes_per_round']} per round, or one), "
              f"evaluated on {len(c['sum']['validation']['per_scenario_final'])} "
              f"validation and {len(c['sum']['test_curve']['per_scenario_final'])} test-split teams, learning "
              "online as deployed; the relative difference from the serial loop is the mean over teams, with a "
              "95 % bootstrap interval:", "",
              "| training | validation: final / mean error [m] | test split: final / mean error [m] | "
              "mean error against serial (validation; test) |", "|---|---|---|---|"]

    def rel(label: str, key: str) -> str:
        x = c["against_serial"][label][key]["mean"]
        return f"{100 * x['relative_difference']:+.1f} % [{100 * x['low']:+.1f}, {100 * x['high']:+.1f}]"

    for label, what in (("riccati", "Riccati start (no training)"), ("sum", "rounds, updates summed (default)"),
                        ("mean", "rounds, updates averaged"), ("serial", "serial loop")):
        cells = [f"{c[label][k]['final_consensus_error']:.4f} / {c[label][k]['mean_consensus_error']:.4f}"
                 for k in ("validation", "test_curve")]
        versus = f"{rel(label, 'validation')}; {rel(label, 'test_curve')}" if label in c["against_serial"] else "—"
        lines.append(f"| {what} | {' | '.join(cells)} | {versus} |")
    lines += ["", f"Family training ran {speed.get(2, math.nan):.0f} training episodes per minute on 2 workers and "
              f"{speed.get(1, math.nan):.0f} on 1: {tp['speedup']:.2f}× (`formation-bench family-throughput`, "
              f"{tp['rounds']} rounds of {tp['episodes_per_round']} episodes after a warm-up round, each evaluated "
              f"on {tp['evaluation_teams']} teams, the evaluations counted in the wall time; the fastest of "
              f"{tp['repeats']} repeats). For reference, {tp['ceiling']['processes']} independent single-threaded "
              f"processes running the same episodes at once reached {tp['ceiling']['ceiling']:.2f}× the throughput "
              f"of one in the same run (no coordination at all: the most {tp['ceiling']['processes']} workers "
              "could reach; both figures vary with the host's load)."]
    return lines


def _dlpc_scale(d: Mapping[str, Any]) -> list[str]:
    by = {}
    for name in ("scale-nmpc", "scale-dlpc"):
        doc = d[name]
        for r in doc["results"]:
            if r.get("setting", "default") == "default":
                by.setdefault(r["robots"], {})[doc["controller"]] = r
    rows = []
    for n in sorted(by):
        cells = [f"{n:,}"]
        for ctrl in ("nmpc", "dlpc"):
            r = by[n].get(ctrl)
            cells += [f"{r['us_per_robot_step']['median']:.1f} / {r['us_per_robot_step']['p95']:.1f}",
                      f"{r['peak_rss_mb']:.0f}"] if r else ["—", "—"]
        rows.append(cells)
    backend = d["scale-dlpc"].get("backend", "?")
    threads = d["scale-dlpc"].get("threads", "?")
    return [f"µs per robot per control step (median / p95) and peak RSS, ring graphs, kinematic plant "
            f"(DLPC: {backend} backend; {threads} thread{'' if threads == 1 else 's'}):", "",
            *markdown_table(["robots", "NMPC µs", "NMPC MB", "DLPC µs", "DLPC MB"], rows)]


def _ppo_case3(d: Mapping[str, Any]) -> list[str]:
    p = d["ppo-case3"]
    cfg = p["config"]
    seeds = cfg.get("eval_seeds", [])
    last = p["evaluations"][-1]
    rows = []
    for what, ev in (("zero action", p["zero_action"]),
                     (f"PPO, best model (t = {p['best']['timesteps']:,})", p["best"]),
                     (f"PPO, last model (t = {last['timesteps']:,})", last)):
        rows.append([what, f"{ev['mean_consensus_error']:.4f} m", f"{ev['iae_total']:.3f}", str(ev["collisions"]),
                     f"{ev['min_obstacle_clearance']:.4f} m" if "min_obstacle_clearance" in ev else "—",
                     f"{ev['return']:,.2f}"])
    share = p["best"]["mean_consensus_error"] / p["zero_action"]["mean_consensus_error"]
    span = f"seeds {seeds[0]}–{seeds[-1]}" if seeds else "the evaluation seeds"
    return [f"`formation-train ppo --scenario {cfg.get('scenario_name', 'case3')}` (defaults, seed {cfg.get('seed')}):",
            "",
            *markdown_table([f"policy ({len(seeds)} episodes, {span}, noisy starts)", "mean consensus error (Eq. 38)",
                     "IAE total (tables)", "collisions", "closest clearance", "return per robot"], rows), "",
            f"The best model's error is {100 * share:.1f} % of the zero-action policy's (the acceptance asks for at "
            "most 50 %). The run is seeded, so these figures do not depend on how loaded the training machine was; "
            "its wall times do.", *_ppo_pace(p)]


PPO_LEVEL = 0.02
"""The mean consensus error [m] whose first (collision-free) evaluation the PPO docs time."""


def _ppo_pace(p: Mapping[str, Any]) -> list[str]:
    """How fast the run got there: the first collision-free evaluation at or below :data:`PPO_LEVEL`, and
    the run's whole wall time (records with per-evaluation wall times only)."""
    evals = p["evaluations"]
    if not all("wall_time_s" in ev for ev in evals):
        return []
    hit = next((ev for ev in evals if ev["mean_consensus_error"] <= PPO_LEVEL and not ev["collisions"]), None)
    total = f"the whole run took {p['wall_time_s']:.0f} s"
    if hit is None:
        return ["", f"No evaluation reached {PPO_LEVEL} m; {total}."]
    return ["", f"The first evaluation at or below {PPO_LEVEL} m (collision-free) came at t = {hit['timesteps']:,}, "
                f"{hit['wall_time_s']:.0f} s into the run (evaluations included); {total}."]


def _fidelity_robot(d: Mapping[str, Any]) -> list[str]:
    from formation_env.params import RobotParams

    p = RobotParams()
    m = p.M_bar
    rows = [["m_p, m_w; m = m_p + 2m_w", f"{p.m_p:g}, {p.m_w:g}; {p.m:g} kg"],
            ["J_zp, J_zw", f"{p.J_zp:g}, {p.J_zw:g} kg·m²"],
            ["J = J_zp + 2J_zw + m_w(2D² + 2b²)", f"{p.J:.7f} kg·m²"],
            ["b (half axle), D (axle centre to C), r (wheel)", f"{p.b:g}, {p.D:g}, {p.r:g} m"],
            ["N_g (gear ratio)", f"{p.N_g:g}"],
            ["r/(2b)", f"{p.r_over_2b:g}"],
            ["M̄ = (r/2b)²(m[[b²+D², b²−D²], [b²−D², b²+D²]] + J[[1, −1], [−1, 1]])",
             f"[[{m[0, 0]:.7f}, {m[0, 1]:.7f}], [{m[1, 0]:.7f}, {m[1, 1]:.7f}]] kg·m²"],
            ["c̄ = 2mbD(r/2b)² (C̄Φ = c̄·S_wᵀΦ)", f"{p.c_bar:.5f} kg·m²"]]
    return ["Table 1 (`formation_env.params.RobotParams`) and what follows from it:", "",
            *markdown_table(["quantity", "value"], rows)]


def _fidelity_reference(d: Mapping[str, Any]) -> list[str]:
    from .reproduce import CASES

    ref = INDEPENDENT_REFERENCE
    rows = []
    for case in CASES:
        k = _digits(case)
        rows.append([case, "published", _cells(_published(case), k - 1)])
        rows.append([case, "independent reimplementation", _cells({a: {"x": x, "y": y} for a, (x, y) in
                                                                   ref["seed"][case].items()}, k)])
    rows.append(["3", "independent reimplementation, case-3 bug fixed",
                 _cells({a: {"x": x, "y": y} for a, (x, y) in ref["case3_bug_fixed"].items()}, 4)])
    dlpc = PUBLISHED_TABLE8["dlpc"]
    rows.append(["3", "published DLPC (Table 8)", _cells(dlpc, 3)])
    near = ", ".join(f"{v:.4f} m with the {c} leader" for c, v in ref["closest_approach"].items())
    return [*markdown_table(["case", "source", "IAE x, y per robot (robot_0 · robot_1 · robot_2)"], rows), "",
            f"The same reimplementation's closest approach of robot_0 to the obstacle centre: {near} (d_safe 0.30): "
            "the barrier is active there, with the torques at their bound."]


@dataclass(frozen=True)
class Block:
    """A generated block: its name, the sources it reads and the function that writes its lines."""

    name: str
    sources: tuple[str, ...]
    render: Callable[[Mapping[str, Any]], list[str]]


BLOCKS: Mapping[str, Block] = MappingProxyType({b.name: b for b in (
    Block("readme-results", ("reproduce-seed", "compare-case3"), _readme_results),
    Block("benchmarks-reproduce", ("reproduce-seed", "reproduce-corrected"), _benchmarks_reproduce),
    Block("nmpc-timing", ("timing",), _nmpc_timing),
    Block("dlpc-case3", ("compare-case3",), _dlpc_case3),
    Block("dlpc-training", ("dlpc-training",), _dlpc_training),
    Block("dlpc-family", ("dlpc-family", "family-throughput", "family-combination"), _dlpc_family),
    Block("dlpc-scale", ("scale-nmpc", "scale-dlpc"), _dlpc_scale),
    Block("ppo-case3", ("ppo-case3",), _ppo_case3),
    Block("fidelity-robot", (), _fidelity_robot),
    Block("fidelity-reference", (), _fidelity_reference),
)})
"""Every generated block by name (the NAME of its begin marker)."""


def render_blocks(data: Mapping[str, Any], where: str = str(DATA)) -> dict[str, str]:
    """The text of every block from the loaded sources; a renderer that trips on the data raises
    :class:`DocsError` naming the block and its files."""
    out = {}
    for block in BLOCKS.values():
        try:
            out[block.name] = "\n".join(block.render(data))
        except DocsError:
            raise
        except (KeyError, TypeError, ValueError, IndexError, ZeroDivisionError, StopIteration) as exc:
            files = ", ".join(f"{where}/{s}.json" for s in block.sources) or "the code's constants"
            raise DocsError(f"block {block.name!r}: cannot be made from {files} "
                            f"({type(exc).__name__}: {exc})") from None
    return out


# ---------------------------------------------------------------------------------------- documents
def documents(root: Path = ROOT) -> list[Path]:
    """README.md and docs/*.md of a checkout."""
    return [p for p in [root / "README.md", *sorted((root / "docs").glob("*.md"))] if p.is_file()]


def _spans(text: str, where: str) -> list[tuple[str, int, int]]:
    """``(name, start, end)`` of every block's inner text in a document (the lines between its
    markers). Markers stand alone on their lines; inside fenced code they are text, not markers."""
    spans: list[tuple[str, int, int]] = []
    offset, fence = 0, False
    current: tuple[str, int, int] | None = None  # name, line, start offset
    for number, line in enumerate(text.splitlines(keepends=True), start=1):
        s = line.strip()
        begin = BEGIN.fullmatch(s)
        if s.startswith(("```", "~~~")):
            fence = not fence
        elif fence:
            pass
        elif begin:
            name = begin.group("name")
            if current is not None:
                raise DocsError(f"{where}:{current[1]}: block {current[0]!r} is not closed before the next "
                                f"begin marker (line {number})")
            if name not in BLOCKS:
                raise DocsError(f"{where}:{number}: unknown block {name!r} (known: {', '.join(BLOCKS)})")
            current = (name, number, offset + len(line))
        elif s == END:
            if current is None:
                raise DocsError(f"{where}:{number}: '{END}' without a begin marker")
            spans.append((current[0], current[2], offset))
            current = None
        elif BEGIN.search(s) or END in s:
            raise DocsError(f"{where}:{number}: a block marker must stand alone on its line")
        offset += len(line)
    if current is not None:
        raise DocsError(f"{where}:{current[1]}: block {current[0]!r} has no '{END}'")
    return spans


def _rewrite(text: str, where: str, rendered: Mapping[str, str]) -> tuple[str, list[str]]:
    """The document with every block's text replaced; and the names of the blocks that changed."""
    parts, changed, pos = [], [], 0
    for name, start, end in _spans(text, where):
        new = "\n" + rendered[name] + "\n\n"  # blank lines: Markdown sees the text apart from the markers
        if text[start:end] != new:
            changed.append(name)
        parts += [text[pos:start], new]
        pos = end
    parts.append(text[pos:])
    return "".join(parts), changed


# ------------------------------------------------------------------------------ observation tables
_SLICE = re.compile(r"^(?P<start>[^:]+):(?P<end>.+)$")
_TERM = re.compile(r"^(?P<coef>\d*)(?P<sym>[KMR]?)$")
_BLOCK_WORDS = (("leader", "leader block"), ("neighbours", "neighbour slot"), ("obstacles", "obstacle slot"),
                ("nearby", "nearby-robot slot"))


def _eval_slice_end(expr: str, sizes: Mapping[str, int], where: str) -> int:
    total = 0
    for term in expr.replace(" ", "").split("+"):
        m = _TERM.match(term)
        if not term or m is None or (not m["coef"] and not m["sym"]):
            raise DocsError(f"{where}: cannot read the slice bound {expr!r}")
        coef = int(m["coef"]) if m["coef"] else 1
        total += coef * (sizes[m["sym"]] if m["sym"] else 1)
    return total


def _field_count(content: str) -> int | None:
    """Values listed in the first backticked span of a table cell: ``a, b (2), c [x, y, z]`` → 6."""
    m = re.search(r"`([^`]*)`", content)
    if m is None:
        return None
    items, depth, cur = [], 0, ""
    text = m.group(1)
    i = 0
    while i < len(text):
        ch = text[i]
        depth += ch == "["
        depth -= ch == "]"
        if depth == 0 and text.startswith(", ", i):
            items.append(cur)
            cur = ""
            i += 2
            continue
        cur += ch
        i += 1
    items.append(cur)
    count = 0
    for item in items:
        rep = re.search(r"\((\d+)\)\s*$", item)
        inner = re.search(r"\[([^\]]*)\]", item)
        count += int(rep.group(1)) if rep else (len(inner.group(1).split(",")) if inner else 1)
    return count


def _observation_rows(text: str, where: str) -> list[tuple[str, str]]:
    lines = text.splitlines()
    heading = next((k for k, line in enumerate(lines) if line.startswith("## Observation")), None)
    if heading is None:
        raise DocsError(f"{where}: no '## Observation' section")
    rows, seen = [], False
    for line in lines[heading + 1:]:
        s = line.strip()
        if s.startswith("|"):
            seen = True
            cells = [c.strip() for c in s.strip("|").split("|")]
            if len(cells) < 2 or set(cells[0]) <= set("-: ") or cells[0] == "slice":
                continue
            rows.append((cells[0].strip("`"), cells[1]))
        elif seen:
            break
    if not rows:
        raise DocsError(f"{where}: the Observation section has no table")
    return rows


def observation_table_problems(text: str, where: str, layouts: Sequence[Any] | None = None) -> list[str]:
    """How the observation table of a document (``| slice | content |`` rows under its
    ``## Observation`` heading) disagrees with :class:`~formation_env.layout.ObsLayout`; empty: it agrees.

    Each row's slice (``8:10``, ``19:19+8K``, ``…+4M``: from the previous row's end) is evaluated for
    several layouts (K, M, R slots) and must tile the observation in the layout's order: own rows
    over ``layout.own``, then the leader block, the K neighbour, M obstacle and R nearby-robot slots
    on the layout's slices; the values listed for the leader block and for one slot must number the
    block's or slot's width; the own rows must be the fields of :data:`~formation_env.layout.OWN`."""
    from formation_env.layout import OBS_LEADER, OBS_NEARBY, OBS_NEIGHBOUR, OBS_OBSTACLE, OWN, ObsLayout

    try:
        rows = _observation_rows(text, where)
    except DocsError as exc:
        return [str(exc)]
    layouts = layouts or [ObsLayout(neighbours=1), ObsLayout(neighbours=3, obstacles=2, nearby=4),
                          ObsLayout(neighbours=2, obstacles=5, nearby=0)]
    widths = {"leader": OBS_LEADER, "neighbours": OBS_NEIGHBOUR, "obstacles": OBS_OBSTACLE, "nearby": OBS_NEARBY}
    problems: list[str] = []
    kinds = []
    for sl, content in rows:
        kind = next((k for k, word in _BLOCK_WORDS if word in content), "own")
        kinds.append(kind)
        count = _field_count(content)
        if kind in widths and count != widths[kind]:
            problems.append(f"{where}: row {sl!r} ({kind}) lists {count} values, the layout's width is {widths[kind]}")
    own_rows = [sl for (sl, _), kind in zip(rows, kinds) if kind == "own"]
    own_fields = [f"{OWN[f.name].start}:{OWN[f.name].stop}" for f in OWN.fields]
    if own_rows != own_fields:
        problems.append(f"{where}: the own rows are {own_rows}, the fields of layout.OWN "
                        f"({', '.join(f.name for f in OWN.fields)}) lie at {own_fields}")
    order = ["own", "leader", "neighbours", "obstacles", "nearby"]
    blocks = [k for i, k in enumerate(kinds) if i == 0 or kinds[i - 1] != k]
    if blocks != order:
        problems.append(f"{where}: blocks in the order {blocks}, the layout's order is {order}")
        return problems
    for layout in layouts:
        sizes = {"K": layout.neighbours, "M": layout.obstacles, "R": layout.nearby, "": 1}
        expect = {"own": (layout.own.start, layout.own.stop), "leader": (layout.leader.start, layout.leader.stop),
                  "neighbours": (layout.neighbour_start, layout.obstacle_start),
                  "obstacles": (layout.obstacle_start, layout.nearby_start),
                  "nearby": (layout.nearby_start, layout.size)}
        got: dict[str, list[int]] = {}
        prev = 0
        tag = f"K={layout.neighbours}, M={layout.obstacles}, R={layout.nearby}"
        try:
            for (sl, _), kind in zip(rows, kinds, strict=True):
                m = _SLICE.match(sl)
                if m is not None:
                    start, end = (_eval_slice_end(m[g], sizes, f"{where}: row {sl!r}") for g in ("start", "end"))
                elif sl.startswith(("…+", "...+")):
                    start = prev
                    end = prev + _eval_slice_end(sl.split("+", 1)[1], sizes, f"{where}: row {sl!r}")
                else:
                    raise DocsError(f"{where}: cannot read the slice {sl!r}")
                if start != prev:
                    problems.append(f"{where}: row {sl!r} starts at {start} ({tag}), the previous row ends at {prev}")
                if end < start:
                    problems.append(f"{where}: row {sl!r} ends before it starts ({tag})")
                span = got.setdefault(kind, [start, end])
                span[1] = end
                prev = end
        except DocsError as exc:
            problems.append(str(exc))
            break
        for kind, (a, b) in expect.items():
            if tuple(got[kind]) != (a, b):
                problems.append(f"{where}: the {kind} rows cover {got[kind][0]}:{got[kind][1]} ({tag}), "
                                f"ObsLayout has {a}:{b}")
    return sorted(set(problems), key=problems.index)


_OBS_DIM = re.compile(r"`env\.obs_dim = (\d+) \+ (\d+)K \+ (\d+)M \+ (\d+)R`, (\d+) on `case3`")


def obs_dim_problems(text: str, where: str) -> list[str]:
    """How the sentence ``env.obs_dim = a + bK + cM + dR, N on case3`` disagrees with the layout
    (case 3: K = 1, M = 2, R = 4); a document without the sentence is a problem too."""
    from formation_env.layout import OBS_LEADER, OBS_NEARBY, OBS_NEIGHBOUR, OBS_OBSTACLE, OBS_OWN, ObsLayout

    m = _OBS_DIM.search(" ".join(text.split()))
    if m is None:
        return [f"{where}: no sentence '`env.obs_dim = a + bK + cM + dR`, N on `case3`'"]
    got = tuple(int(g) for g in m.groups())
    want = (OBS_OWN + OBS_LEADER, OBS_NEIGHBOUR, OBS_OBSTACLE, OBS_NEARBY, ObsLayout(neighbours=1).size)
    if got != want:
        return [f"{where}: obs_dim written as {got[0]} + {got[1]}K + {got[2]}M + {got[3]}R, {got[4]} on case3; "
                f"the layout gives {want[0]} + {want[1]}K + {want[2]}M + {want[3]}R, {want[4]}"]
    return []


def check_observation_table(root: Path = ROOT) -> list[str]:
    """:func:`observation_table_problems` of ``docs/env.md`` and of ``formation_env.env``'s docstring."""
    import ast

    problems = []
    env_md = root / "docs" / "env.md"
    if env_md.is_file():
        text = env_md.read_text(encoding="utf-8")
        problems += observation_table_problems(text, "docs/env.md") + obs_dim_problems(text, "docs/env.md")
    env_py = root / "formation_env" / "env.py"
    if env_py.is_file():
        doc = ast.get_docstring(ast.parse(env_py.read_text(encoding="utf-8"))) or ""
        problems += observation_table_problems(doc, "formation_env/env.py (module docstring)")
    return problems


# -------------------------------------------------------------------------------------- entry points
def check_docs(root: Path = ROOT, data: Path | None = None) -> list[str]:
    """Every way the committed documents differ from what ``docs/data`` gives; empty: they agree."""
    data = data or root / DATA
    rendered = render_blocks(load_data(data), str(data))
    problems, used = [], set()
    for path in documents(root):
        rel = path.relative_to(root)
        text = path.read_text(encoding="utf-8")
        _, changed = _rewrite(text, str(rel), rendered)
        used.update(name for name, _, _ in _spans(text, str(rel)))
        problems += [f"{rel}: block {name!r} differs from what {DATA} gives (run `formation-bench docs`)"
                     for name in changed]
    problems += [f"block {name!r} is in no document (README.md, docs/*.md)" for name in BLOCKS if name not in used]
    problems += check_observation_table(root)
    return problems


def update_docs(root: Path = ROOT, out: Path | None = None, figures: bool = True) -> list[Path]:
    """Rewrite every block from ``docs/data`` or, with ``out``, from the benchmark outputs under it
    (copied to ``docs/data`` first, with the figures made from them when ``figures``). Returns the
    files written. Everything is read, checked and rendered before the first write."""
    data_dir = root / DATA
    if out is not None:
        data = read_sources(Path(out))
    else:
        data = load_data(data_dir)
    rendered = render_blocks(data, str(data_dir if out is None else out))
    new_docs = []
    for path in documents(root):
        text = path.read_text(encoding="utf-8")
        new, _ = _rewrite(text, str(path.relative_to(root)), rendered)
        if new != text:
            new_docs.append((path, new))
    written = []
    if out is not None:
        for src in SOURCES:
            written.append(atomic_write_json(data_dir / f"{src.name}.json", data[src.name]))
        if figures:
            written += _figures(data, root)
    for path, text in new_docs:
        written.append(atomic_write_text(path, text))
    return written


def _figures(data: Mapping[str, Any], root: Path) -> list[Path]:
    """The figures made from the same data: ``docs/scale.png`` and ``docs/ppo_learning_curve.png``."""
    from baselines.ppo import plot_learning_curve

    from .scale import plot_scale

    scale = root / "docs" / "scale.png"
    plot_scale([data["scale-nmpc"], data["scale-dlpc"]], scale)
    curve = root / "docs" / "ppo_learning_curve.png"
    plot_learning_curve(data["ppo-case3"], curve)
    return [scale, curve]
