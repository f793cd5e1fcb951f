"""Learned controllers on a family spec: train on its training split, then sweep its test split.

A family spec is a sweep spec (``docs/sweeps.md``) with a ``[training]`` table: the generator seeds
of a training and a test split, the neighbour slots K and obstacle slots M of the learned policy,
and each learner's settings (``[training.dlpc]``, ``[training.ppo]``). :func:`train_on_family`
trains the learner on the training split (:func:`baselines.dlpc.family.train_family` or
:func:`baselines.ppo_family.train_ppo_family`), then runs the spec's controllers and the learned
ones on the test split with the sweep engine, whose report compares them run by run (win rates with
confidence intervals). The learned controllers: ``dlpc-learned`` (learning online from the trained
weights), ``dlpc-learned-frozen`` (the trained actor, frozen); ``ppo-learned``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from formation_env.numbers import check_choice, check_int

from .sweep.spec import ControllerEntry, SweepSpec, load_spec

__all__ = ["LEARNERS", "FamilyRun", "train_on_family", "learned_controllers", "evaluation_spec", "training_splits",
           "measure_family_throughput", "parallel_ceiling", "compare_combination", "COMBINATIONS"]

logger = logging.getLogger(__name__)

LEARNERS: tuple[str, ...] = ("dlpc", "ppo")


@dataclass(frozen=True)
class FamilyRun:
    """What :func:`train_on_family` did: the training folder, the learner's result, the sweep after it
    and the split it ran (``"test"`` or ``"dev"``)."""

    folder: Path
    learner: str
    training: Any
    sweep: Any | None
    sweep_split: str = "test"


def training_splits(spec: SweepSpec) -> tuple[list, list]:
    """The training and test scenarios of a family spec (scenarios the generator refused are left out,
    with a warning)."""
    if spec.training is None:
        raise ValueError(f"{spec.source}: not a family spec (no [training] table); see docs/sweeps.md")
    out = []
    for split in ("train", "test"):
        sources = spec.scenarios(split)
        refused = [s for s in sources if s.scenario is None]
        if refused:
            logger.warning("%s: %d %s-split scenario(s) the generator refused are left out (first: %s)",
                           spec.source, len(refused), split, refused[0].error)
        out.append([s.scenario for s in sources if s.scenario is not None])
    if not out[0] or not out[1]:
        raise ValueError(f"{spec.source}: the {'training' if not out[0] else 'test'} split has no scenario")
    return out[0], out[1]


def _env_options(spec: SweepSpec) -> dict[str, Any]:
    """The spec's EnvConfig options without the slots its [training] table sets (the learners set them)."""
    return {k: v for k, v in spec.env if k not in ("max_neighbours", "obstacle_slots")}


def _dlpc_config(spec: SweepSpec, **changes: Any) -> Any:
    """The :class:`~baselines.dlpc.family.FamilyConfig` of the spec's ``[training]`` tables, with ``changes``."""
    from baselines.dlpc.family import FamilyConfig

    tr = spec.training
    return FamilyConfig(max_neighbours=tr.max_neighbours, obstacle_slots=tr.obstacle_slots, seed=tr.seed,
                        env=tuple(_env_options(spec).items()), **{**tr.learner("dlpc"), **changes})


def _train_afresh(spec: SweepSpec, cfg: Any, out: str | Path, progress: bool) -> dict[str, Any]:
    """Train ``cfg`` on the spec's splits in a temporary folder under ``out``; returns the training record."""
    import tempfile

    from baselines.dlpc.family import train_family

    train, test = training_splits(spec)
    Path(out).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out, prefix=".family-") as tmp:
        return train_family(train, test, cfg, tmp, family={"name": spec.name}, progress=progress).record


def learned_controllers(learner: str, folder: Path) -> list[ControllerEntry]:
    """The controllers a trained folder gives to the test sweep."""
    if learner == "dlpc":
        return [ControllerEntry("dlpc-learned", f"dlpc:{folder}"),
                ControllerEntry("dlpc-learned-frozen", f"dlpc:{folder}", (("online", False),))]
    return [ControllerEntry("ppo-learned", f"ppo:{folder}")]


def _toml(value: Any) -> str:
    """A TOML value (a string, number, bool or list of them) as text."""
    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()


def _with_split(text: str, split: str, source: str) -> str:
    """A spec's TOML ``text`` whose top-level ``split`` is ``split`` (a ``split = "dev"`` line first, the
    spec's own line dropped), or ``ValueError`` naming ``source`` where its line cannot be found."""
    data = tomllib.loads(text)
    if data.get("split", "test") == split:
        return text
    out = text
    if "split" in data:  # the spec's own top-level line
        out = re.sub(r"""^[ \t]*(split|"split"|'split')[ \t]*=.*\n?""", "", out, count=1, flags=re.MULTILINE)
    if split != "test":
        out = f"split = {_toml(split)}\n" + out
    try:
        again = tomllib.loads(out)
    except tomllib.TOMLDecodeError:
        again = None
    if again is None or again.get("split", "test") != split or \
            {k: v for k, v in again.items() if k != "split"} != {k: v for k, v in data.items() if k != "split"}:
        raise ValueError(f"{source}: cannot change its top-level split; write it as one line `split = \"...\"` "
                         "before the first table")
    return out


def evaluation_spec(spec: SweepSpec, learner: str, folder: Path, split: str | None = None) -> SweepSpec:
    """The sweep after training on ``split`` (``"test"`` or ``"dev"``; None: the spec's own ``split``):
    the spec's controllers and the learned ones; pairs: every learned controller against every other
    controller (a family spec's own ``[report] pairs`` replace them). Its text (kept as the sweep
    folder's ``spec.toml``) is the family spec's with the learned controllers and the split."""
    split = spec.split if split is None else split
    check_choice(None, "split", split, ("test", "dev"))
    if spec.training is None:
        if split == "dev":
            raise ValueError(f"{spec.source}: a development split needs a family spec ([training] dev_seeds)")
    else:
        spec.training.seeds(split)  # (ValueError for a development split the spec lacks)
    learned = learned_controllers(learner, folder)
    taken = set(spec.labels)
    clash = [c.label for c in learned if c.label in taken]
    if clash:
        raise ValueError(f"{spec.source}: controller label(s) {clash} are the learned controllers' own; rename them")
    controllers = (*spec.controllers, *learned)
    pairs = [(a.label, b.label) for i, a in enumerate(learned) for b in (*learned[i + 1:], *spec.controllers)]
    # the text the sweep folder keeps (spec.toml): the family spec with the learned controllers and pairs
    lines = ["", "# added by formation-train: the learned controllers"]
    for c in learned:
        lines += ["[[controllers]]", f"label = {_toml(c.label)}", f"name = {_toml(c.name)}"]
        if c.options:
            lines.append("options = { " + ", ".join(f"{k} = {_toml(v)}" for k, v in c.options_dict.items()) + " }")
    if "report" not in tomllib.loads(spec.text):
        lines += ["[report]", f"pairs = {_toml([list(p) for p in pairs])}"]
    else:
        pairs = list(spec.pairs)
    name = f"{spec.name}-{learner}-{split}"
    text = _with_split(spec.text.rstrip() + "\n" + "\n".join(lines) + "\n", split, spec.source)
    renamed = re.sub(r"^name\s*=.*$", f"name = {_toml(name)}", text, count=1, flags=re.MULTILINE)
    if tomllib.loads(renamed).get("name") == name:  # (the top-level name line, as TOML reads it)
        text = renamed
    return dataclasses.replace(spec, name=name, controllers=controllers, pairs=tuple(pairs),
                               text=text, split=split)


def train_on_family(spec_path: str | Path, learner: str, *, out: str | Path | None = None, workers: int = 1,
                    address: str | None = None, resume: bool = False, evaluate: bool = True,
                    progress: bool = True, split: str | None = None) -> FamilyRun:
    """Train ``learner`` (``"dlpc"`` or ``"ppo"``) on the family spec at ``spec_path``, then sweep the test split.

    ``out``: the training folder (default ``out/train/<spec name>-<learner>``); the sweep goes to its
    ``<split>/`` subfolder (``report.md`` there). ``split``: ``"test"`` or ``"dev"`` (the spec's
    ``[training] dev_seeds``, to tune on without choosing anything on the test split); None: the spec's own
    ``split`` (default ``"test"``). ``resume`` on a finished training trains no more and only sweeps.
    ``workers`` / ``address``: Ray, for training and for the sweep alike.
    """
    check_choice(None, "learner", learner, LEARNERS)
    spec = load_spec(spec_path)
    if split is not None and not evaluate:
        raise ValueError("split chooses the sweep after training; there is none without the evaluation")
    split = spec.split if split is None else split
    folder = Path(out) if out is not None else Path("out") / "train" / f"{spec.name}-{learner}"
    # (before training: a split the spec lacks, a label taken, a text that cannot say the split)
    evaluated = evaluation_spec(spec, learner, folder, split) if evaluate else None
    train, test = training_splits(spec)
    tr = spec.training
    family = {"name": spec.name, "source": Path(spec.source).name, "text": spec.text, "training": tr.to_dict()}
    settings = tr.learner(learner)
    if learner == "dlpc":
        from baselines.dlpc.family import train_family

        cfg = _dlpc_config(spec, workers=workers, address=address)
        result = train_family(train, test, cfg, folder, family=family, resume=resume, progress=progress)
    else:
        from baselines.ppo_family import train_ppo_family

        result = train_ppo_family(train, test, settings, folder, max_neighbours=tr.max_neighbours,
                                  obstacle_slots=tr.obstacle_slots, seed=tr.seed, workers=workers, address=address,
                                  env_options=_env_options(spec), resume=resume, progress=progress)
    sweep = None
    if evaluated is not None:
        from .sweep.engine import run_sweep

        sweep = run_sweep(evaluated, folder / split, workers=workers, address=address, resume=False,
                          progress=progress)
    return FamilyRun(folder, learner, result, sweep, split)


def _timed_jobs(jobs: Sequence[Any], barrier: Any) -> float:
    """Run ``jobs`` single-threaded after a warm-up job and ``barrier``; returns their wall time [s]."""
    import time

    from baselines.dlpc.family import run_episode_job
    from wmr_infra.pool import single_threaded

    single_threaded()
    run_episode_job(jobs[0])
    barrier.wait()
    t0 = time.perf_counter()
    for job in jobs:
        run_episode_job(job)
    return time.perf_counter() - t0


def parallel_ceiling(jobs: Sequence[Any], processes: int) -> dict[str, float]:
    """What the machine gives ``processes`` independent single-threaded processes on this work: each runs
    the same episode ``jobs`` (:class:`~baselines.dlpc.family.EpisodeJob`), all at once, started
    together; returns ``{"processes", "one_s", "all_s", "ceiling"}``, ceiling = processes · one / all
    (``processes`` on perfectly parallel cores; less where they share a core's resources or the host
    is busy). No coordination and no data exchange: what the hardware gives this work at that
    moment, a reference for a worker pool's speed-up measured beside it (on a shared machine either
    figure varies with the neighbours' load)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    def wall(k: int) -> float:
        ctx = mp.get_context("spawn")
        with ctx.Manager() as manager, ProcessPoolExecutor(k, mp_context=ctx) as pool:
            barrier = manager.Barrier(k)
            return max(pool.map(_timed_jobs, [list(jobs)] * k, [barrier] * k))

    processes = check_int(None, "processes", processes, 1)
    one, together = wall(1), wall(processes)
    return {"processes": processes, "one_s": one, "all_s": together, "ceiling": processes * one / together}


def measure_family_throughput(spec_path: str | Path, workers: Sequence[int] = (1, 2), *, rounds: int = 4,
                              episodes_per_round: int | None = None, repeats: int = 2, out: str | Path = "out",
                              progress: bool = True) -> dict[str, Any]:
    """Training episodes per minute of DLPC family training with each worker count, on the same draws.

    Each count trains one warm-up round and then ``rounds`` timed rounds of the spec's DLPC settings
    (its evaluations included; ``episodes_per_round`` overriding the spec's) afresh in a temporary
    folder under ``out``, ``repeats`` times with the counts interleaved; each count keeps its fastest
    repeat (the machines are shared: slower repeats measure the neighbours). The figure is the timed
    rounds' training episodes per minute of the training loop's wall time, their evaluations
    included (they run in the same batches); the workers' start-up and the warm-up round do not
    count. Beside it, the machine's own :func:`parallel_ceiling` for the largest count (the highest
    of ``repeats``), on the family's validation and test-curve episodes. Returns ``{"spec", "rounds",
    "episodes_per_round", "evaluate_every", "evaluation_teams", "repeats", "results": [{"workers", "episodes",
    "evaluation_episodes", "wall_s", "episodes_per_minute", "all_episodes_per_minute",
    "repeats_wall_s"}], "speedup", "ceiling"}`` (speed-up: the last count against the first).
    """
    from baselines.dlpc.family import EpisodeJob, scenario_label, training_throughput

    spec = load_spec(spec_path)
    rounds = check_int(None, "rounds", rounds, 1)
    repeats = check_int(None, "repeats", repeats, 1)
    changes: dict[str, Any] = {"rounds": rounds + 1}
    if episodes_per_round is not None:
        changes["episodes_per_round"] = check_int(None, "episodes_per_round", episodes_per_round, 1)
    best: dict[int, dict[str, Any]] = {}
    walls: dict[int, list[float]] = {}
    for _ in range(repeats):
        for k in workers:
            cfg = _dlpc_config(spec, workers=check_int(None, "workers", k, 1), **changes)
            record = _train_afresh(spec, cfg, out, progress)
            timed = training_throughput({**record, "rounds": record["rounds"][1:]})  # after the warm-up round
            walls.setdefault(k, []).append(timed["wall_s"])
            if k not in best or timed["wall_s"] < best[k]["wall_s"]:
                best[k] = {"workers": k, **{key: timed[key] for key in (
                    "episodes", "evaluation_episodes", "wall_s", "episodes_per_minute", "all_episodes_per_minute")}}
    results = [{**best[k], "repeats_wall_s": walls[k]} for k in workers]
    first, last = results[0]["episodes_per_minute"], results[-1]["episodes_per_minute"]
    train, test = training_splits(spec)
    by_label = {scenario_label(sc): sc for sc in [*train, *test]}
    jobs = [EpisodeJob(by_label[label], None, {}, cfg.max_neighbours, cfg.obstacle_slots, 0, env=cfg.env)
            for label in [*record["split"]["validation"], *record["split"]["test_curve"]]]
    return {"spec": spec.name, "learner": "dlpc", "rounds": rounds, "episodes_per_round": cfg.episodes_per_round,
            "evaluate_every": cfg.evaluate_every, "evaluation_teams": cfg.validation + cfg.test_curve,
            "repeats": repeats, "results": results, "speedup": last / first if first else math.nan,
            "ceiling": max((parallel_ceiling(jobs, max(workers)) for _ in range(repeats)),
                           key=lambda c: c["ceiling"])}


COMBINATIONS: tuple[tuple[str, str, bool], ...] = (("sum", "sum", True), ("mean", "mean", True),
                                                    ("serial", "sum", False))
"""The trainings of :func:`compare_combination`: (label, combine rule, parallel rounds of E episodes)."""


def _paired(a: Sequence[float], b: Sequence[float], seed: int = 0) -> dict[str, float]:
    """``a`` against ``b`` team by team: the mean relative difference (a − b)/b with its 95 % bootstrap
    interval, and the share of teams where ``a`` is lower."""
    from scipy.stats import bootstrap

    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    rel = (a - b) / np.maximum(np.abs(b), 1e-12)
    out = {"teams": int(a.size), "relative_difference": float(rel.mean()) if a.size else math.nan,
           "lower_share": float(np.mean(a < b)) if a.size else math.nan}
    if a.size >= 2 and np.ptp(rel) > 0:
        ci = bootstrap((rel,), np.mean, confidence_level=0.95, method="percentile",
                       rng=np.random.default_rng(seed)).confidence_interval
        out["low"], out["high"] = float(ci.low), float(ci.high)
    else:
        out["low"] = out["high"] = out["relative_difference"]
    return out


def compare_combination(spec_path: str | Path, episodes: int = 48, *, teams: int = 24, workers: int = 2,
                        out: str | Path = "out", progress: bool = True) -> dict[str, Any]:
    """The combination rules of parallel rounds against the serial loop, on the same training episodes.

    ``sum`` and ``mean``: the spec's ``episodes_per_round`` E per round, ``episodes // E`` rounds,
    the round's per-episode updates combined by that rule (:data:`baselines.dlpc.family.COMBINE`);
    ``serial``: one episode per round, ``episodes`` rounds (each episode starts from the previous
    one's weights). Each is evaluated once, after its last round, learning online as deployed, on the
    spec's held-out validation teams and on ``teams`` test-split teams. Returns each training's
    summaries, the Riccati start's, and, for ``sum`` and ``mean`` against ``serial``, team by team
    (:func:`_paired`), the mean final and the mean consensus error.
    """
    spec = load_spec(spec_path)
    per_round = _dlpc_config(spec).episodes_per_round
    episodes = check_int(None, "episodes", episodes, per_round) // per_round * per_round  # both train as many
    teams = check_int(None, "teams", teams, 1)
    doc: dict[str, Any] = {"spec": spec.name, "episodes": episodes, "episodes_per_round": per_round}
    for label, rule, parallel in COMBINATIONS:
        e = per_round if parallel else 1
        rounds = episodes // e
        rec = _train_afresh(spec, _dlpc_config(spec, workers=workers, episodes_per_round=e, rounds=rounds,
                                               evaluate_every=rounds, combine=rule, test_curve=teams), out, progress)
        last = rec["rounds"][-1]
        doc[label] = {"combine": rule, "rounds": rounds, "episodes": episodes, "validation": last["validation"],
                      "test_curve": last["test_curve"]}
        doc.setdefault("riccati", rec["riccati"])
    doc["against_serial"] = {
        label: {key: {metric: _paired(doc[label][key][f"per_scenario_{metric}"],
                                      doc["serial"][key][f"per_scenario_{metric}"])
                      for metric in ("final", "mean")}
                for key in ("validation", "test_curve")}
        for label, _, parallel in COMBINATIONS if parallel}
    return doc
