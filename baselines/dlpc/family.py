"""DLPC trained on a scenario family: rounds of parallel episodes from shared weights, their updates combined.

One set of weights with K neighbour slots serves every team whose in-degree is at most K (the
controller pads and masks the empty slots). Training runs in rounds. In round r, E episodes run in
parallel (:func:`wmr_infra.pool.worker_pool`, on Ray with more than one worker), each on a
scenario drawn from the training split and each learning online from the same shared weights W_r
(see below for the own-error gains). Each episode returns its team's mean weights W_r,e (weights
sharing), i.e. its update ΔW_r,e = W_r,e − W_r. How the updates combine (``combine``):

- ``"sum"`` (default): the weight matrices (``Wa``, ``Wc``, ``Wx``, ``Wcx``) move by the sum of the
  episodes' updates, the biases (``ba``, ``bc``) by their mean. A matrix changes slowly within an
  episode (its update is proportional to its input: the features σ(z), small once the team has
  converged, or the obstacle force of the force-field terms, zero away from obstacles) and
  its updates accumulate over episodes, so their sum is, to first order, what the E episodes run one
  after another would give (the serial loop), as data-parallel SGD sums its gradients. A bias is
  updated with the full actor or critic error at every predicted step: within seconds it settles to
  the episode's own leader motion from any start, so its updates do not accumulate and summing them
  would overshoot; it takes their mean.
- ``"mean"``: every weight moves by the mean of the updates, as in federated averaging (W_r+1 =
  mean_e W_r,e). It learns about E times slower per episode than the serial loop.

Under the default ``DLPCConfig.own_gain = "auto"`` the training episodes run under ``"residual"``:
each robot starts its own-error gain from its Riccati gain plus the shared residual, and the
episodes' mean residual is what the rounds learn (a frozen actor uses it). The evaluations run as
deployed (:data:`FAMILY_DLPC`): learning online, each robot's actor from its own Riccati solution and
the critic and force-field weights from the shared ones.

With E = 1 both are the serial loop of :func:`baselines.dlpc.train.train`. Round 0 starts every
robot from its own Riccati weights (the online learner's default start), which are not one shared
set, so W_1 is the mean of the episodes' weights under either rule.

W_r+1 is evaluated, learning online from it as deployed, on V validation scenarios held out of the
training split (they choose the checkpoint) and on T scenarios of the test split (only the learning
curve: the test split never chooses anything), every ``evaluate_every`` rounds. Those episodes start
from W_r+1, as do round r + 1's training episodes, so both go to the workers as one batch (longest
first), and no worker waits at the end of a round for the others' last training episode. The
folder ``out`` holds ``checkpoint.dlpc`` (the round whose validation episodes beat the Riccati start's
final consensus error on the most scenarios, then the lowest mean final error, among rounds without a
collision there if any), ``last.dlpc`` (W after the last
round), ``training.json`` (the configuration, the splits, every round's figures, throughput) and
``learning_curve.png``, each written atomically after every round (a round whose evaluation runs in
the next batch is marked ``pending`` until then; a round's ``wall_s`` and ``evaluation_episodes``
are those of its batch, which holds the previous round's evaluation, and ``evaluation_wall_s`` that
of its own evaluation when it ran alone, after the last round). ``resume=True`` continues from
them; every draw is seeded by (seed, round), so a resumed run draws what an uninterrupted one would.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from formation_env.numbers import check_choice, check_int, check_real
from formation_env.scenario import Scenario
from wmr_infra.files import atomic_path, atomic_write_json, read_json
from wmr_infra.pool import worker_pool

from ..selection import episode_summary, selection_rank
from .config import DLPCConfig

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["FamilyConfig", "FamilyResult", "EpisodeJob", "run_episode_job", "combine_updates", "train_family",
           "plot_family_curve", "training_throughput", "scenario_label", "CHECKPOINT", "LAST", "RECORD",
           "CURVE", "COMBINE", "FAMILY_DLPC"]

logger = logging.getLogger(__name__)

FAMILY_DLPC = DLPCConfig(online_actor="riccati")
"""The DLPC config of family checkpoints: a learner that learns online from the trained weights starts
its actor from each robot's Riccati solution and keeps the trained critic (a value function learned on
many teams carries over to a new team better than one shared actor); the frozen actor is the trained one."""
CHECKPOINT, LAST, RECORD, CURVE = "checkpoint.dlpc", "last.dlpc", "training.json", "learning_curve.png"
"""The files of a training folder."""
COMBINE = ("sum", "mean")
"""The rules that combine a round's per-episode updates (:attr:`FamilyConfig.combine`)."""
BIASES = ("ba", "bc")
"""The weights whose updates ``combine="sum"`` averages rather than sums."""


@dataclass(frozen=True)
class FamilyConfig:
    """One family training run of DLPC.

    Attributes
    ----------
    max_neighbours : neighbour slots K of the weights (every team's in-degree must be ≤ K)
    obstacle_slots : obstacle slots M of the observations
    rounds : training rounds
    episodes_per_round : E, episodes run in parallel from the same weights in a round
    validation : V, training-split scenarios held out to choose the checkpoint
    test_curve : T, test-split scenarios evaluated after every round (learning curve only)
    evaluate_every : rounds between evaluations (the last round is always evaluated; the checkpoint
        is chosen among the evaluated rounds)
    seed : seed of every draw (episodes, start noise, held-out scenarios)
    start_noise : half-width [m] of the uniform noise on the training episodes' start positions
    heading_noise : half-width [rad] of the noise on their start headings
    combine : how a round's per-episode updates combine, ``"sum"`` (the weight matrices' updates
        summed, the biases' averaged) or ``"mean"`` (all averaged); see the module docstring
    workers : parallel workers (1: in this process; more: Ray)
    address : a Ray cluster's address (None: a local Ray when workers > 1)
    env : :class:`~formation_env.EnvConfig` options of every episode (e.g. ``nearby_slots``), as
        ``(key, value)`` pairs

    Derived: ``episodes`` (rounds · E).
    """

    max_neighbours: int = 4
    obstacle_slots: int = 2
    rounds: int = 10
    episodes_per_round: int = 8
    validation: int = 8
    test_curve: int = 8
    evaluate_every: int = 1
    seed: int = 0
    start_noise: float = 0.25
    heading_noise: float = 0.3
    combine: str = "sum"
    workers: int = 1
    address: str | None = None
    env: tuple = ()
    episodes: int = field(init=False)

    def __post_init__(self) -> None:
        owner = "FamilyConfig"
        for name, low in (("max_neighbours", 1), ("obstacle_slots", 0), ("rounds", 1), ("episodes_per_round", 1),
                          ("validation", 1), ("test_curve", 0), ("evaluate_every", 1), ("seed", 0),
                          ("workers", 1)):
            object.__setattr__(self, name, check_int(owner, name, getattr(self, name), low))
        for name in ("start_noise", "heading_noise"):
            object.__setattr__(self, name, check_real(owner, name, getattr(self, name), non_negative=True))
        check_choice(owner, "combine", self.combine, COMBINE)
        env = dict(self.env)
        for key in ("max_neighbours", "obstacle_slots", "start_noise", "heading_noise"):
            if key in env:
                raise ValueError(f"FamilyConfig.env must not set {key!r}: it is the training run's own field")
        object.__setattr__(self, "env", tuple(sorted(env.items())))
        object.__setattr__(self, "episodes", self.rounds * self.episodes_per_round)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) if f.name != "env" else dict(self.env)
                for f in dataclasses.fields(self) if f.init}


@dataclass(frozen=True)
class FamilyResult:
    """Where the files went and the figures of the best round."""

    folder: Path
    checkpoint: Path
    rounds: int
    best_round: int
    best_validation_error: float
    riccati_validation_error: float
    episodes_per_minute: float
    record: dict[str, Any]


# ------------------------------------------------------------------------------------- one episode
@dataclass(frozen=True)
class EpisodeJob:
    """One episode of DLPC learning online on a scenario, from shared weights (None: Riccati per robot).

    ``weights``: name → float64 array of the shared weights, or None. ``noise``: (start, heading)
    half-widths of the start-pose noise. ``env``: extra EnvConfig options.
    """

    scenario: Scenario
    weights: dict[str, np.ndarray] | None
    config: dict[str, Any]
    max_neighbours: int
    obstacle_slots: int
    seed: int
    noise: tuple[float, float] = (0.0, 0.0)
    env: tuple = ()


def run_episode_job(job: EpisodeJob) -> dict[str, Any]:
    """Run ``job``; returns the episode's figures and the team's mean weights after it (``weights``).

    The figures: ``mean_consensus_error``, ``final_consensus_error`` [m], ``collisions``,
    ``min_obstacle_clearance`` [m], ``steps``, ``wall_s``, ``reinitialisations``.
    """
    import torch

    import formation_env
    from formation_env.rollout import episode_metrics, run_episode

    from .controller import DLPCController

    t0 = time.perf_counter()
    sc = job.scenario
    env = formation_env.parallel_env(scenario=sc, max_neighbours=job.max_neighbours,
                                     obstacle_slots=job.obstacle_slots, start_noise=job.noise[0],
                                     heading_noise=job.noise[1], **dict(job.env))
    try:
        weights = None if job.weights is None else {k: torch.as_tensor(v) for k, v in job.weights.items()}
        policy = DLPCController(sc, weights=weights, config=DLPCConfig.from_dict(job.config),
                                max_neighbours=job.max_neighbours, obstacle_slots=job.obstacle_slots,
                                nearby_slots=env.config.nearby_slots)
        m = episode_metrics(run_episode(env, policy, seed=job.seed))
        stats = policy.statistics()
        learned = {k: v.numpy().copy() for k, v in policy.shared_weights().items()}
    finally:
        env.close()
    return {"weights": learned, "mean_consensus_error": m["mean_consensus_error"],
            "final_consensus_error": m["final_consensus_error"], "collisions": int(m["collisions"]),
            "min_obstacle_clearance": float(m["min_obstacle_clearance"]), "steps": int(m["steps"]),
            "reinitialisations": int(stats.get("reinitialisations", 0)), "wall_s": time.perf_counter() - t0}


# ------------------------------------------------------------------------------------- training
def _longest_first(run: Any, jobs: Sequence[EpisodeJob]) -> list[dict[str, Any]]:
    """``run`` the episodes, the longest submitted first (robot-steps, the dynamic plant's heavier), so
    that workers finish a round together; the results come back in the jobs' order."""
    def cost(job: EpisodeJob) -> float:
        return job.scenario.n * job.scenario.steps * (1.5 if job.scenario.plant == "dynamic" else 1.0)

    order = sorted(range(len(jobs)), key=lambda i: -cost(jobs[i]))
    done = run(run_episode_job, [jobs[i] for i in order])
    results: list[dict[str, Any]] = [{}] * len(jobs)
    for i, r in zip(order, done):
        results[i] = r
    return results


def combine_updates(start: dict[str, np.ndarray] | None, ends: Sequence[dict[str, np.ndarray]],
                    rule: str = "sum") -> dict[str, np.ndarray]:
    """The next shared weights from a round's ``start`` weights and its episodes' end weights ``ends``.

    ``rule="sum"``: start + Σ_e (end_e − start) for the weight matrices, the mean of ``ends`` for the
    biases (:data:`BIASES`); ``"mean"``: the mean of ``ends`` for all. ``start=None`` (the Riccati
    start, one set per robot): the mean of ``ends`` under either rule.
    """
    check_choice("combine_updates", "rule", rule, COMBINE)
    out = {k: np.mean([w[k] for w in ends], axis=0) for k in ends[0]}
    if start is not None and rule == "sum":
        e = len(ends)
        for k in out:
            if k not in BIASES:
                out[k] = start[k] + e * (out[k] - start[k])
    return out


_SUMS = ("reinitialisations",)
"""Episode figures summed in a round's summary besides the common ones."""


def scenario_label(sc: Scenario) -> str:
    """How the record's splits name a scenario: ``name/plant``."""
    return f"{sc.name}/{sc.plant}"


def _check_team(sc: Scenario, k: int, split: str) -> None:
    degree = sc.in_degree
    if degree > k:
        raise ValueError(f"{split} scenario {sc.name!r} has in-degree {degree}, more than the weights' "
                         f"{k} neighbour slots (max_neighbours); raise max_neighbours or drop the team")


def _save(folder: Path, name: str, weights: dict[str, np.ndarray], dlpc: DLPCConfig, cfg: FamilyConfig,
          family: str, record: dict[str, Any]) -> Path:
    import torch

    from .checkpoint import save_checkpoint

    rounds = record["rounds"]
    return save_checkpoint(folder / name, {k: torch.as_tensor(v) for k, v in weights.items()}, config=dlpc,
                           max_neighbours=cfg.max_neighbours, scenario_family=family,
                           training_steps=int(sum(r["train"]["steps"] for r in rounds)),
                           episodes=len(rounds) * cfg.episodes_per_round,
                           extra={"family": record["family"], "split": record["split"],
                                  "training": cfg.to_dict(), "round": len(rounds),
                                  "best_round": record.get("best_round")})


def train_family(train: Sequence[Scenario], test: Sequence[Scenario], cfg: FamilyConfig, out: str | Path, *,
                 dlpc: DLPCConfig | None = None, family: dict[str, Any] | None = None, resume: bool = False,
                 progress: bool = True) -> FamilyResult:
    """Train shared DLPC weights on the ``train`` scenarios (see the module docstring).

    ``test``: the test split (the learning curve only). ``dlpc``: the DLPC config the checkpoint is
    deployed with (default :data:`FAMILY_DLPC`); the evaluations run under it, the training episodes
    under its :attr:`~baselines.dlpc.config.DLPCConfig.training`. ``family``: what the splits came
    from (the spec's name, text and split seeds), stored in the record and the checkpoints' metadata.
    Raises ``ValueError`` for a team whose in-degree exceeds ``cfg.max_neighbours``, too few
    training scenarios for the held-out validation set, or a resume that does not match.
    """
    from tqdm.auto import tqdm

    from .checkpoint import load_checkpoint

    dlpc = dlpc or FAMILY_DLPC
    folder = Path(out)
    train, test = list(train), list(test)
    if len(train) <= cfg.validation:
        raise ValueError(f"the training split has {len(train)} scenarios; it needs more than the "
                         f"{cfg.validation} held out for validation")
    for sc in train:
        _check_team(sc, cfg.max_neighbours, "training")
    for sc in test:
        _check_team(sc, cfg.max_neighbours, "test")
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(len(train))
    validation = [train[i] for i in order[:cfg.validation]]
    pool = [train[i] for i in order[cfg.validation:]]
    curve = [test[i] for i in np.sort(rng.permutation(len(test))[:cfg.test_curve])] if test else []
    family = dict(family or {})
    family_name = str(family.get("name", "family"))
    split = {"train": [scenario_label(sc) for sc in pool],
             "validation": [scenario_label(sc) for sc in validation],
             "test_curve": [scenario_label(sc) for sc in curve], "test_size": len(test)}
    record: dict[str, Any]
    if resume:
        record = _load_record(folder, cfg, dlpc, split)
        last = load_checkpoint(folder / LAST)
        if last["extra"].get("round") != len(record["rounds"]):
            raise ValueError(f"cannot resume {folder}: {LAST} holds round {last['extra'].get('round')} but "
                             f"{RECORD} records {len(record['rounds'])} (interrupted while writing them); "
                             "retrain, or resume from a copy of the folder whose files agree")
        weights = {k: v.numpy() for k, v in last["weights"].items()}
        best = {k: v.numpy() for k, v in load_checkpoint(folder / CHECKPOINT)["weights"].items()}
    else:
        record = {"family": family, "split": split, "config": cfg.to_dict(), "dlpc": dlpc.to_dict(),
                  "rounds": [], "best_round": None}
        weights = best = None
    env = cfg.env
    evaluation = [*validation, *curve]

    def eval_jobs(w: dict[str, np.ndarray] | None) -> list[EpisodeJob]:
        return [EpisodeJob(sc, w, dlpc.to_dict(), cfg.max_neighbours, cfg.obstacle_slots, 0, env=env)
                for sc in evaluation]

    def split_eval(results: list[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
        return (episode_summary(results[:len(validation)], sums=_SUMS),
                episode_summary(results[len(validation):], sums=_SUMS))

    def finish(entry: dict[str, Any], w: dict[str, np.ndarray], results: list[dict[str, Any]]) -> None:
        """Record the evaluation of round ``entry`` (weights ``w``) and keep ``w`` if it is the best yet."""
        nonlocal best
        val, tst = split_eval(results)
        entry["validation"], entry["test_curve"] = val, tst
        entry.pop("pending", None)
        chosen = record["best_round"]
        ric = record["riccati"]["validation"]  # (the scale-free share of teams where the round beats it)
        if chosen is None or selection_rank(val, ric) < selection_rank(record["rounds"][chosen - 1]["validation"], ric):
            record["best_round"], best = entry["round"], w
        bar.set_postfix(val=f"{val['final_consensus_error']:.3f}",
                        ric=f"{record['riccati']['validation']['final_consensus_error']:.3f}")

    def save() -> None:
        _save(folder, LAST, weights, dlpc, cfg, family_name, record)
        chosen = best if record["best_round"] is not None else weights  # (none evaluated yet: the latest)
        _save(folder, CHECKPOINT, chosen, dlpc, cfg, family_name, record)
        record["throughput"] = training_throughput(record)
        atomic_write_json(folder / RECORD, record)
        plot_family_curve(record, folder / CURVE)

    with worker_pool(cfg.workers, cfg.address) as run, \
            tqdm(total=cfg.rounds, initial=len(record["rounds"]), desc=f"dlpc {family_name}", unit="round",
                 disable=not progress) as bar:
        for r in range(len(record["rounds"]), cfg.rounds):
            draws = np.random.default_rng([cfg.seed, r]).integers(len(pool), size=cfg.episodes_per_round)
            jobs = [EpisodeJob(pool[int(i)], weights, dlpc.training.to_dict(), cfg.max_neighbours, cfg.obstacle_slots,
                               seed=cfg.seed * 100_003 + r * cfg.episodes_per_round + e,
                               noise=(cfg.start_noise, cfg.heading_noise), env=env)
                    for e, i in enumerate(draws)]
            # the evaluation of the weights these episodes start from, in the same batch
            pending = record["rounds"][-1] if record["rounds"] and record["rounds"][-1].get("pending") else None
            evaluate = "riccati" not in record or pending is not None
            extra = eval_jobs(weights) if evaluate else []
            t0 = time.perf_counter()
            results = _longest_first(run, [*jobs, *extra])
            wall = time.perf_counter() - t0
            results, evaluated = results[:len(jobs)], results[len(jobs):]
            if "riccati" not in record:
                val, tst = split_eval(evaluated)
                record["riccati"] = {"validation": val, "test_curve": tst}
            elif pending is not None:
                finish(pending, weights, evaluated)
            weights = combine_updates(weights, [x["weights"] for x in results], cfg.combine)
            summary = episode_summary(results, sums=_SUMS)
            summary["steps"] = int(sum(x["steps"] for x in results))
            summary["scenarios"] = [scenario_label(pool[int(i)]) for i in draws]
            entry: dict[str, Any] = {"round": r + 1, "train": summary, "validation": {}, "test_curve": {},
                                     "wall_s": wall, "evaluation_episodes": len(extra)}
            if (r + 1) % cfg.evaluate_every == 0 or r + 1 == cfg.rounds:
                entry["pending"] = True  # (evaluated with the next round's episodes, or alone after the last)
            record["rounds"].append(entry)
            save()
            bar.update()
        last = record["rounds"][-1]
        if last.get("pending"):
            t0 = time.perf_counter()
            finish(last, weights, _longest_first(run, eval_jobs(weights)))
            last["evaluation_wall_s"] = time.perf_counter() - t0
            save()
    b = record["rounds"][record["best_round"] - 1]
    return FamilyResult(folder, folder / CHECKPOINT, len(record["rounds"]), record["best_round"],
                        b["validation"]["final_consensus_error"],
                        record["riccati"]["validation"]["final_consensus_error"],
                        record["throughput"]["episodes_per_minute"], record)


def training_throughput(record: dict[str, Any]) -> dict[str, Any]:
    """Training episodes per minute of the loop's wall time, the evaluations (run in the same batches) included."""
    rounds = record["rounds"]
    wall = sum(r["wall_s"] + r.get("evaluation_wall_s", 0.0) for r in rounds)
    episodes = record["config"]["episodes_per_round"] * len(rounds)
    evaluations = sum(r.get("evaluation_episodes", 0) for r in rounds) \
        + sum(len(record["split"]["validation"]) + len(record["split"]["test_curve"])
              for r in rounds if "evaluation_wall_s" in r)
    return {"workers": record["config"]["workers"], "episodes": episodes, "evaluation_episodes": evaluations,
            "wall_s": wall, "episodes_per_minute": 60.0 * episodes / max(wall, 1e-9),
            "all_episodes_per_minute": 60.0 * (episodes + evaluations) / max(wall, 1e-9)}


def _load_record(folder: Path, cfg: FamilyConfig, dlpc: DLPCConfig, split: dict[str, Any]) -> dict[str, Any]:
    record = read_json(folder / RECORD, "cannot resume")
    same = {k: v for k, v in cfg.to_dict().items() if k not in ("rounds", "workers", "address")}
    saved = {k: v for k, v in record.get("config", {}).items() if k not in ("rounds", "workers", "address")}
    if saved != same:
        diff = sorted(k for k in same if saved.get(k) != same[k])
        raise ValueError(f"cannot resume {folder}: it was trained with other settings ({', '.join(diff)})")
    if record.get("split") != split:
        raise ValueError(f"cannot resume {folder}: its training and test splits differ from this family's")
    try:
        saved_dlpc = DLPCConfig.from_dict(record.get("dlpc", {})).to_dict()
    except (TypeError, ValueError):
        saved_dlpc = {}
    if not record.get("rounds"):
        raise ValueError(f"cannot resume {folder}: it has no finished round")
    if saved_dlpc != dlpc.to_dict():
        diff = sorted(k for k, v in dlpc.to_dict().items() if saved_dlpc.get(k) != v)
        rounds = record["rounds"]
        if len(rounds) >= cfg.rounds and not rounds[-1].get("pending"):  # nothing left to train or save
            logger.info("%s: a finished training with other DLPC settings (%s); its checkpoints keep theirs",
                        folder, ", ".join(diff))
        else:
            raise ValueError(f"cannot resume {folder}: it was trained with other DLPC hyperparameters "
                             f"({', '.join(diff)})")
    record["config"] = cfg.to_dict()
    return record


# ------------------------------------------------------------------------------------- the figure
def plot_family_curve(record: dict[str, Any], path: str | Path | None = None) -> Figure:
    """Mean final consensus error per round: training episodes, validation and test-curve scenarios,
    with the Riccati start dashed and the chosen round marked. Writes a PNG atomically when ``path``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rounds = record["rounds"]
    x = np.array([r["round"] for r in rounds])
    fig = Figure(figsize=(7.0, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    styles = (("train", "training episodes", "#1f77b4"), ("validation", "validation (chooses)", "#2ca02c"),
              ("test_curve", "test split", "#d62728"))
    for key, label, color in styles:
        y = np.array([r[key].get("final_consensus_error", np.nan) for r in rounds], dtype=float)  # NaN: not evaluated
        seen = np.isfinite(y)
        if seen.any():
            ax.plot(x[seen], y[seen], marker="o", markersize=3, linewidth=1.2, color=color, label=label)
        base = record.get("riccati", {}).get(key, {}).get("final_consensus_error")
        if base is not None and math.isfinite(base):
            ax.axhline(base, color=color, linestyle="--", linewidth=0.9, alpha=0.7)
    best = record.get("best_round")
    if best:
        y = rounds[best - 1]["validation"]["final_consensus_error"]
        ax.plot([best], [y], marker="*", markersize=12, color="#ff7f0e", linestyle="none",
                label=f"chosen: round {best}")
    ax.set_xlabel("round")
    ax.set_ylabel("mean final consensus error [m]")
    ax.set_title("DLPC on a family (dashed: each set's Riccati start)", fontsize="medium")
    ax.legend(fontsize="small")
    fig.tight_layout()
    if path is not None:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png")
    return fig
