"""``formation-train``: training of the learned controllers.

Sub-commands: ``ppo`` (a PPO policy shared by every robot, through stable-baselines3 on the vector env)
and ``dlpc`` (the DLPC online learner run over randomised episodes with shared weights). Bad input
(an unknown scenario, a malformed scenario file, a non-positive budget, …) ends with one
``formation-train: error: …`` line and status 2; numeric options are checked as they are parsed
(:mod:`formation_env.cli_args`).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

from wmr_infra.native import passive_openmp_waits

__all__ = ["main"]

PROG = "formation-train"


def _ppo_defaults() -> dict:
    from .ppo import PPOConfig

    return {f.name: f.default for f in dataclasses.fields(PPOConfig) if f.init}


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one ``formation-train: error: …`` line (status 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{PROG}: error: {' '.join(message.split())}; see {self.prog} --help\n")


def _parser() -> argparse.ArgumentParser:
    from formation_env.cli_args import int_arg

    def ppo_int(minimum: int, name: str) -> Callable[[str], int]:
        """The rule of ``PPOConfig.<name>``, in its words (the option may be named otherwise)."""
        return int_arg(minimum, owner="PPOConfig", name=name)

    parser = _Parser(prog=PROG, description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="trainer", metavar="{ppo,dlpc}")
    d = _ppo_defaults()
    ppo = sub.add_parser("ppo", help="PPO with one policy shared by every robot (stable-baselines3)",
                         description="Train PPO with parameter sharing; writes best_model.zip, last_model.zip, "
                                     "evaluations.json and learning_curve.png under --out.")
    _source_arguments(ppo)
    ppo.add_argument("--timesteps", type=ppo_int(1, "timesteps"), metavar="T",
                     help=f"training budget in robot transitions (default {d['timesteps']:,})")
    ppo.add_argument("--seed", type=ppo_int(0, "seed"), metavar="S", help=f"training seed (default {d['seed']})")
    ppo.add_argument("--envs", type=ppo_int(1, "n_envs"), metavar="K", dest="n_envs",
                     help=f"concatenated env copies (default {d['n_envs']})")
    ppo.add_argument("--out", type=Path, metavar="PATH", help=f"output directory (default {d['out']})")
    ppo.add_argument("--eval-every", type=ppo_int(1, "eval_every"), metavar="N", dest="eval_every",
                     help=f"timesteps between evaluations (default {d['eval_every']:,})")
    ppo.add_argument("--eval-episodes", type=ppo_int(1, "eval_episodes"), metavar="E", dest="eval_episodes",
                     help=f"episodes per evaluation, seeds {d['eval_seed']}… (default {d['eval_episodes']})")
    ppo.add_argument("--resume", type=Path, metavar="DIR", help="--family only: continue this training folder")
    _family_arguments(ppo)
    ppo.add_argument("--quiet", action="store_true", help="no progress bar")
    dl = sub.add_parser("dlpc", help="DLPC: online actor-critic over randomised episodes, shared weights",
                        description="Train shared DLPC weights; writes one checkpoint (atomically, after "
                                    "every episode) to --out.")
    _source_arguments(dl)
    dl.add_argument("--episodes", type=int_arg(1), default=20, metavar="E", help="training episodes (default 20)")
    dl.add_argument("--seed", type=int_arg(0), default=0, metavar="S",
                    help="seed of the weights and episodes (default 0)")
    dl.add_argument("--out", type=Path, metavar="PATH",
                    help="checkpoint path (default out/dlpc/<scenario>.dlpc); with --family the training folder "
                         "(default out/train/<spec name>-dlpc)")
    dl.add_argument("--resume", type=Path, metavar="PATH",
                    help="continue from this checkpoint (with --family: this training folder)")
    _family_arguments(dl)
    dl.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _source_arguments(sub: argparse.ArgumentParser) -> None:
    """``--scenario`` or ``--family`` (one of them)."""
    group = sub.add_mutually_exclusive_group(required=True)
    group.add_argument("--scenario", metavar="NAME|FILE",
                       help="registered scenario name (case1.1 … case3) or TOML scenario file")
    group.add_argument("--family", type=Path, metavar="SPEC",
                       help="a family spec (a sweep spec with a [training] table, docs/sweeps.md): train on its "
                            "training split, then sweep its test split")


def _family_arguments(sub: argparse.ArgumentParser) -> None:
    """The options of family training (``--family``)."""
    from formation_env.cli_args import int_arg

    sub.add_argument("--workers", type=int_arg(1), default=1, metavar="K",
                     help="--family: parallel workers (more than 1: Ray; default 1, in this process)")
    sub.add_argument("--address", metavar="HOST:PORT", help="--family: join this Ray cluster instead of a local Ray")
    sub.add_argument("--no-eval", action="store_true", dest="no_eval",
                     help="--family: skip the test-split sweep after training")
    sub.add_argument("--split", choices=("test", "dev"), default=None,
                     help="--family: the split swept after training: test (default, or the spec's split) or dev "
                          "(the spec's [training] dev_seeds, to tune on; with --resume of a finished training: "
                          "only that sweep)")


def _fmt_iae(summary: dict) -> str:
    return ", ".join(f"{a} x {v['x']:.3f} y {v['y']:.3f}" for a, v in summary["iae"].items())


def _ppo(args: argparse.Namespace) -> int:
    from .ppo import PPOConfig, train

    options = {k: getattr(args, k) for k in ("timesteps", "seed", "n_envs", "out", "eval_every", "eval_episodes")
               if getattr(args, k) is not None}
    cfg = PPOConfig(scenario=args.scenario, **options)
    result = train(cfg, progress=not args.quiet)
    best, zero, last = result.best, result.zero_action, result.last
    zero_error = zero["mean_consensus_error"]
    ratio = best["mean_consensus_error"] / zero_error if zero_error else float("nan")
    seeds = cfg.eval_seeds
    print(f"PPO on {cfg.scenario_name}: {result.timesteps:,} timesteps in {result.wall_time_s:.0f} s; "
          f"evaluation on {len(seeds)} episodes (seeds {seeds[0]}–{seeds[-1]})")
    print(f"  {'policy':<24} {'mean consensus error':>21} {'IAE total':>10} {'collisions':>11} {'return':>10}")
    rows = [("zero action", zero), (f"best (t={best['timesteps']:,})", best), (f"last (t={last['timesteps']:,})", last)]
    for name, r in rows:
        print(f"  {name:<24} {r['mean_consensus_error']:>19.4f} m {r['iae_total']:>10.3f} "
              f"{r['collisions']:>11d} {r['return']:>10.2f}")
    print(f"  best / zero action: {ratio:.3f}; best IAE per robot: {_fmt_iae(best)}")
    for path in (result.best_model, result.last_model, result.log, result.learning_curve):
        print(f"wrote {path}")
    return 0


def _dlpc(args: argparse.Namespace) -> int:
    import torch

    from .dlpc.train import train

    torch.set_num_threads(1)
    result = train(args.scenario, episodes=args.episodes, seed=args.seed, out=args.out, resume=args.resume,
                   progress=not args.quiet)
    print(f"DLPC: {result.episodes} episodes, {result.training_steps:,} control steps; last episode: mean "
          f"consensus error {result.last_mean_consensus_error:.4f} m; Γ_a max {result.gamma_a_max:.3g}, "
          f"Γ_c max {result.gamma_c_max:.3g}; retries {result.retries}, re-initialisations {result.reinitialisations}")
    if result.last_iae:
        print(f"  last IAE per robot: {_fmt_iae({'iae': result.last_iae})}")
    if result.best_evaluation is not None:
        b = result.best_evaluation
        print(f"  best evaluation (scenario's own start, online): after episode {result.best_episode} "
              f"(0 = the initial weights), mean consensus error {b['mean_consensus_error']:.4f} m, "
              f"table IAE total {b['iae_total']:.4f}, {'clean' if b['clean'] else 'NOT clean'}")
    print(f"wrote {result.checkpoint} (the best evaluated weights)")
    return 0


_SINGLE_ONLY = {"ppo": ("timesteps", "n_envs", "eval_every", "eval_episodes", "seed"), "dlpc": ("seed",)}
"""Options of single-scenario training that a family spec sets instead (its [training] tables)."""


def _family(args: argparse.Namespace) -> int:
    from benchmarks.family import train_on_family
    from benchmarks.sweep.report import pairwise, rows_of
    from benchmarks.sweep.store import latest, read_results

    if args.trainer == "dlpc" and args.episodes != 20:
        raise ValueError("--episodes is for --scenario; a family spec sets [training.dlpc] rounds and "
                         "episodes_per_round")
    given = [k for k in _SINGLE_ONLY[args.trainer] if getattr(args, k, None) not in (None, 0)]
    if given:
        raise ValueError(f"--{given[0].replace('_', '-')} is for --scenario; a family spec sets its "
                         f"[training] tables instead")
    if args.no_eval and args.split is not None:
        raise ValueError("--split chooses the sweep after training; it does nothing with --no-eval")
    out = args.out if args.out is not None else args.resume
    if args.resume is not None and args.out is not None and args.resume != args.out:
        raise ValueError("--resume names the training folder to continue; give it alone, or the same as --out")
    run = train_on_family(args.family, args.trainer, out=out, workers=args.workers, address=args.address,
                          resume=args.resume is not None, evaluate=not args.no_eval, progress=not args.quiet,
                          split=args.split)
    record = run.training.record
    tp = record.get("throughput", {})
    print(f"{args.trainer.upper()} on family {args.family.stem}: wrote {run.folder}; "
          f"{tp.get('episodes_per_minute', float('nan')):.1f} training episodes per minute with "
          f"{args.workers} worker(s)")
    if args.trainer == "dlpc":
        t = run.training
        print(f"  chosen round {t.best_round} of {t.rounds}: validation mean final consensus error "
              f"{t.best_validation_error:.4f} m (Riccati start {t.riccati_validation_error:.4f} m)")
    if run.sweep is not None:
        split = run.sweep_split
        rows = rows_of(latest(read_results(run.folder / split)))
        print(f"  {'test' if split == 'test' else 'development'} split ({run.sweep.total} runs): {run.sweep.report}")
        learned = [c for c in rows.labels() if c.endswith(("-learned", "-learned-frozen"))]
        for a in learned:
            for b in rows.labels():
                if b not in learned:
                    w = pairwise(rows, a, b)["final"]
                    print(f"    {a} vs {b}: lower final consensus error in {100 * w['rate']:.0f} % "
                          f"[{100 * w['low']:.0f}, {100 * w['high']:.0f}] of {w['n']} runs")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``formation-train``; returns the exit status."""
    passive_openmp_waits()  # before anything loads OpenMP (torch)
    from formation_env._deprecation import show_renamed_warnings

    show_renamed_warnings()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    parser = _parser()
    try:
        args, extra = parser.parse_known_args(list(sys.argv[1:] if argv is None else argv))
    except SystemExit as exc:  # argparse already printed its one-line usage error (or --help)
        return exc.code if isinstance(exc.code, int) else 2
    if args.trainer is None:
        print(f"{PROG}: error: choose a trainer: ppo or dlpc; see {PROG} --help", file=sys.stderr)
        return 2
    if extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        if args.family is not None:
            return _family(args)
        if args.trainer == "ppo" and args.resume is not None:
            raise ValueError("--resume is for --family (a PPO training folder)")
        if args.workers != 1 or args.address or args.no_eval or args.split is not None:
            raise ValueError("--workers, --address, --no-eval and --split are for --family")
        return _dlpc(args) if args.trainer == "dlpc" else _ppo(args)
    except (ValueError, OSError) as exc:
        message = " ".join(str(exc).split())  # one line, whatever the exception text holds
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; the files written so far are kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
