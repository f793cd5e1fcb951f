"""``formation-bench``: the project's benchmarks.

Sub-commands: ``compare`` (controllers side by side on one scenario), ``run`` (one closed-loop run),
``reproduce`` (the dissertation's tables with the consensus NMPC), ``scale`` (a controller's time per
robot and memory at growing team sizes), ``throughput`` (environment speed; ``--vector`` adds the
vector env's) and ``sweep`` (scenario families on Ray: ``sweep --spec FILE``, ``sweep report DIR``,
``sweep bench``), ``family-throughput`` (DLPC family training with 1 and 2 workers),
``family-combination`` (its parallel rounds against the serial loop) and ``docs`` (the measured
figures of README.md and docs/*.md, regenerated from the benchmarks' JSON). With no sub-command
(options alone included) it runs ``compare``, by default on case3 (NMPC against DLPC, Table 8 beside ours).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from wmr_infra.files import atomic_write_json
from wmr_infra.native import passive_openmp_waits

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    from formation_env.cli_args import int_arg, int_list_arg, real_arg

    parser = argparse.ArgumentParser(prog="formation-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command")
    tp = sub.add_parser("throughput", help="env steps/s with random actions at several team sizes")
    tp.add_argument("--robots", type=int_list_arg(1), default=(3, 100, 1000), help="team sizes (default 3,100,1000)")
    tp.add_argument("--plant", choices=("dynamic", "kinematic"), default="dynamic")
    tp.add_argument("--seconds", type=real_arg(positive=True), default=2.0, help="timed seconds per size (default 2)")
    tp.add_argument("--seed", type=int_arg(0), default=0)
    tp.add_argument("--threads", type=int_arg(1), default=None,
                    help="the env's threads for >= 256 robots (default: OMP_NUM_THREADS, else 1)")
    tp.add_argument("--contention", action="store_true",
                    help="measure on 1 thread, with --threads, and with --threads while one core is kept busy")
    tp.add_argument("--vector", action="store_true",
                    help="also the vector env's robot-steps/s (1 thread, auto-reset included) at --copies copies of "
                         "case 1.2 and case 3, beside the single env's on the same scenarios")
    tp.add_argument("--copies", type=int_arg(1), default=1024, help="copies of the vector env (default 1024)")
    tp.add_argument("--out", type=Path, default=Path("out"), help="output directory (default ./out)")
    tp.add_argument("--quiet", action="store_true", help="no progress bar")

    cp = sub.add_parser("compare", help="several controllers on one scenario: accuracy, safety, compute")
    cp.add_argument("--scenario", default="case3", help="registered name or TOML file (default case3)")
    cp.add_argument("--plant", choices=("dynamic", "kinematic"), default=None)
    cp.add_argument("--controllers", default=None,
                    help="comma-separated: nmpc, nmpc-seed, nmpc-noconsensus, dlpc, dlpc-pretrained, dlpc-frozen, "
                         "ppo:PATH (default nmpc,nmpc-seed,dlpc, and dlpc-pretrained on case3)")
    cp.add_argument("--seed", type=int_arg(0), default=0)
    cp.add_argument("--max-cycles", type=int_arg(1), default=None, help="shorten the episode (steps)")
    cp.add_argument("--out", type=Path, default=Path("out/compare"))
    cp.add_argument("--quiet", action="store_true", help="no progress bars")

    rn = sub.add_parser("run", help="one closed-loop run: run.json, figures, optional GIF")
    rn.add_argument("--scenario", default="case3")
    rn.add_argument("--plant", choices=("dynamic", "kinematic"), default=None)
    rn.add_argument("--controller", default="nmpc")
    rn.add_argument("--seed", type=int_arg(0), default=0)
    rn.add_argument("--max-cycles", type=int_arg(1), default=None, help="shorten the episode (steps)")
    rn.add_argument("--gif", action="store_true", help="also write run.gif")
    rn.add_argument("--out", type=Path, default=Path("out/run"))
    rn.add_argument("--quiet", action="store_true")

    rp = sub.add_parser("reproduce", help="Tables 4, 6 and 8 with the consensus NMPC")
    rp.add_argument("--profile", choices=("seed", "corrected"), default="seed")
    from formation_env._deprecation import renamed_choice  # --solver fast: the former name of sqp
    rp.add_argument("--solver", choices=("ipopt", "sqp"), default=None,
                    type=renamed_choice("--solver", {"fast": "sqp"}, logging.getLogger(__name__)),
                    help="default: ipopt for seed, sqp for corrected (fast: the former name of sqp)")
    rp.add_argument("--prediction", choices=("rk4", "cvodes"), default=None,
                    help="tracking NLP's one-step plant prediction (default: cvodes for seed, rk4 for corrected)")
    rp.add_argument("--cases", default="1.1,1.2,2.1,2.2,3", help="comma-separated (default: all five)")
    rp.add_argument("--out", type=Path, default=Path("out/reproduce"), help="output directory")
    rp.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    rp.add_argument("--timing", action="store_true",
                    help="also time every profile × solver on the same cases and write timing.json")
    rp.add_argument("--quiet", action="store_true", help="no progress bars")

    sc = sub.add_parser("scale", help="µs per robot per control step and peak RSS of a controller")
    sc.add_argument("--controller", default="dlpc",
                    help="dlpc, nmpc, or both as nmpc,dlpc (default dlpc)")
    sc.add_argument("--robots", type=int_list_arg(1), default=(100, 1000, 10000),
                    help="team sizes (default 100,1000,10000)")
    sc.add_argument("--nmpc-robots", type=int_list_arg(1), default=None,
                    help="team sizes for nmpc when both controllers run (default: --robots); NMPC builds "
                         "solvers per robot, so 10,000 robots take very long")
    sc.add_argument("--graph", choices=("ring", "random"), default="ring")
    sc.add_argument("--steps", type=int_arg(1), default=20, help="timed control steps per size (default 20)")
    sc.add_argument("--threads", type=int_arg(1), default=None,
                    help="threads (torch's, and DLPC's compiled sweep for >= 256 robots); default: OMP_NUM_THREADS, "
                         "else 1")
    sc.add_argument("--backend", choices=("native", "torch"), default="native",
                    type=renamed_choice("--backend", {"auto": "native", "compiled": "native"},
                                        logging.getLogger(__name__)),
                    help="DLPC: the compiled sweep (native, default; falls back to torch without a C compiler) or "
                         "the torch learner (auto, compiled: former names of native)")
    sc.add_argument("--seed", type=int_arg(0), default=0)
    sc.add_argument("--autodiff", action="store_true",
                    help="DLPC Jacobians by torch.func instead of the closed form (torch learner; same values, slower)")
    sc.add_argument("--contention", action="store_true",
                    help="time on 1 thread, with --threads, and with --threads while one core is kept busy")
    sc.add_argument("--out", type=Path, default=Path("out"), help="output directory (default ./out)")
    sc.add_argument("--quiet", action="store_true", help="no progress bar")
    sw = sub.add_parser("sweep", help="a scenario family on Ray: `sweep --spec FILE`, `sweep report DIR`, "
                                      "`sweep bench --spec FILE`")
    sw_sub = sw.add_subparsers(dest="sweep_command")
    swr = sw_sub.add_parser("run", help="run a sweep spec (the default: `formation-bench sweep --spec FILE`)")
    swr.add_argument("--spec", type=Path, required=True, help="sweep spec (TOML; format in docs/sweeps.md)")
    swr.add_argument("--out", type=Path, default=None,
                     help="sweep folder (default out/sweeps/<spec name>; <spec name>-dev for split = \"dev\")")
    swr.add_argument("--workers", type=int_arg(1), default=None,
                     help="runs in parallel (default: all cores, or the cluster's CPUs)")
    swr.add_argument("--address", default=None, help="HOST:PORT of a Ray cluster (`ray start --head`); "
                                                     "default: a local Ray instance")
    swr.add_argument("--retries", type=int_arg(0), default=2,
                     help="retries of a run whose worker process died (default 2)")
    swr.add_argument("--no-resume", action="store_true", help="run every run again, even those already recorded")
    swr.add_argument("--retry-failed", action="store_true", help="run again the recorded runs that did not end ok")
    swr.add_argument("--quiet", action="store_true", help="no progress bar")
    swp = sw_sub.add_parser("report", help="rebuild report.md and the figures from a sweep folder's Parquet")
    swp.add_argument("folder", type=Path, nargs="+",
                     help="sweep folder (or one Parquet file); several: one document, a section per sweep")
    swp.add_argument("--pairs", default=None,
                     help="comma-separated label pairs A:B to compare (default: the spec's, else every pair)")
    swp.add_argument("--out", type=Path, default=None, help="where to write the report (default: the folder)")
    swp.add_argument("--name", default="report",
                     help="the report's file name without .md; figures get it as a prefix (default report)")
    rb = sub.add_parser("robustness", help="robustness curves: IAE, final error, penetrations and collisions "
                                           "against message loss, delay, sensing noise and disturbance")
    rb.add_argument("--spec", type=Path, default=Path("sweeps/robustness.toml"),
                    help="a sweep spec varying the generator's world axes (default sweeps/robustness.toml)")
    rb.add_argument("--out", type=Path, default=None, help="sweep folder (default out/sweeps/<spec name>)")
    rb.add_argument("--ppo", default=None, metavar="PATH",
                    help="a PPO model (or a formation-train folder) run as one more controller, label ppo")
    rb.add_argument("--workers", type=int_arg(1), default=None, help="runs in parallel (default: all cores)")
    rb.add_argument("--quiet", action="store_true", help="no progress bar")
    swb = sw_sub.add_parser("bench", help="runs per minute of the engine with 1 and 2 workers, and its overhead "
                                          "over bare closed-loop runs")
    swb.add_argument("--spec", type=Path, default=Path("sweeps/smoke.toml"), help="default sweeps/smoke.toml")
    swb.add_argument("--workers", type=int_list_arg(1), default=(1, 2), help="worker counts to time (default 1,2)")
    swb.add_argument("--repeats", type=int_arg(1), default=3,
                     help="timed passes of each configuration, the best reported (default 3)")
    swb.add_argument("--out", type=Path, default=Path("out"), help="output directory (default ./out)")
    swb.add_argument("--quiet", action="store_true", help="no progress bars")
    ft = sub.add_parser("family-throughput", help="training episodes per minute of DLPC family training with 1 "
                                                  "and 2 workers (the same episodes)")
    ft.add_argument("--workers", type=int_list_arg(1), default=(1, 2), help="worker counts (default 1,2)")
    ft.add_argument("--rounds", type=int_arg(1), default=4, help="timed training rounds per count, after one warm-up "
                                                               "round (default 4)")
    ft.add_argument("--episodes-per-round", type=int_arg(1), default=None, dest="episodes_per_round",
                    help="episodes per round (default: the spec's)")
    ft.add_argument("--repeats", type=int_arg(1), default=2,
                    help="trainings per count, interleaved, the fastest kept (default 2)")
    _family_spec_options(ft)
    fc = sub.add_parser("family-combination", help="DLPC family training: parallel rounds (updates summed or "
                                                   "averaged) against the serial loop on the same number of episodes")
    fc.add_argument("--episodes", type=int_arg(1), default=48, help="training episodes of each (default 48)")
    fc.add_argument("--teams", type=int_arg(1), default=24, help="test-split teams they are compared on, besides "
                                                                "the held-out validation teams (default 24)")
    fc.add_argument("--workers", type=int_arg(1), default=2, help="workers (default 2)")
    _family_spec_options(fc)
    dc = sub.add_parser("docs", help="regenerate the measured figures of README.md and docs/*.md from the "
                                     "benchmarks' JSON (docs/data), or check them")
    dc_mode = dc.add_mutually_exclusive_group()
    dc_mode.add_argument("--from", dest="source", type=Path, default=None, metavar="DIR",
                         help="read the benchmark outputs under DIR (e.g. out), copy them to docs/data, then rewrite")
    dc_mode.add_argument("--check", action="store_true",
                         help="write nothing; exit 1 naming every block that differs from what docs/data gives")
    dc.add_argument("--root", type=Path, default=None, help="the checkout (default: the one this package runs from)")
    return parser


def _docs(args: argparse.Namespace) -> int:
    from .docs import ROOT, check_docs, update_docs

    root = args.root or ROOT
    if args.check:
        problems = check_docs(root)
        for line in problems:
            print(f"formation-bench docs: {line}", file=sys.stderr)
        if not problems:
            print("docs: every generated block matches docs/data")
        return 1 if problems else 0
    written = update_docs(root, out=args.source)
    for path in written:
        print(f"wrote {path}")
    if not written:
        print("docs: every generated block is up to date")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from .sweep import load_spec

    if args.sweep_command == "report":
        return _sweep_report(args)
    if args.sweep_command == "bench":
        from .sweep.bench import format_bench, measure_engine

        doc = measure_engine(load_spec(args.spec), args.workers, repeats=args.repeats, progress=not args.quiet)
        print("\n".join(format_bench(doc)))
        print(f"wrote {atomic_write_json(args.out / 'sweep_bench.json', doc)}")
        return 0
    from .sweep import run_sweep

    spec = load_spec(args.spec)
    result = run_sweep(spec, args.out, workers=args.workers, address=args.address, retries=args.retries,
                       resume=not args.no_resume, retry_failed=args.retry_failed, progress=not args.quiet)
    st = result.status
    print(f"{spec.name}: {result.total} runs, {result.skipped} already recorded, {result.ran} run now "
          f"({st.get('ok', 0)} ok, {st.get('error', 0)} error, {st.get('timeout', 0)} timeout; "
          f"{result.penetrations} with a penetration) in {result.wall_s:.0f} s")
    print(f"wrote {result.folder / 'results'}" + (f" and {result.report}" if result.report else ""))
    return 0


def _robustness(args: argparse.Namespace) -> int:
    import dataclasses

    from .robustness import AXES, robustness_curves
    from .sweep import load_spec, run_sweep, spec_rows
    from .sweep.spec import ControllerEntry

    spec = load_spec(args.spec)
    if args.ppo is not None:
        spec = dataclasses.replace(spec, controllers=(*spec.controllers, ControllerEntry("ppo", f"ppo:{args.ppo}")))
    result = run_sweep(spec, args.out, workers=args.workers, progress=not args.quiet)
    curves = robustness_curves(spec_rows(spec, result.folder))
    if not curves:
        raise ValueError(f"{args.spec}: no run varies a world axis ({', '.join(AXES)}); nothing to draw")
    for axis, by_label in curves.items():
        print(f"{AXES[axis]}:")
        for label, points in by_label.items():
            cells = ", ".join(f"{p['level']:g}: IAE {p['iae'][0]:.3g}, pen. {100 * p['penetration'][0]:.0f} %"
                              for p in points)
            print(f"  {label}: {cells}")
    print(f"wrote {result.report}")
    return 0


def _sweep_report(args: argparse.Namespace) -> int:
    from .sweep import build_report
    from .sweep.report import build_reports

    if not args.name or "/" in args.name or args.name.startswith("."):
        raise ValueError(f"--name must be a plain file name, got {args.name!r}")
    if args.pairs is not None and len(args.folder) > 1:
        raise ValueError("--pairs applies to one sweep folder; give the folders one at a time")
    parts = [_report_part(folder, args.pairs) for folder in args.folder]
    first = args.folder[0]
    out = args.out or (first if first.is_dir() else first.parent)
    if len(parts) == 1:
        table, pairs, title, description = parts[0]
        path = build_report(table, out, pairs=pairs, title=title, description=description, name=args.name)
    else:
        path = build_reports(parts, out, name=args.name)
    print(f"wrote {path}")
    return 0


def _report_part(folder: Path, pairs_arg: str | None) -> tuple:
    """``(table, pairs, title, description)`` of one sweep folder (or Parquet file) for its report."""
    from .sweep import load_spec, read_results
    from .sweep.store import latest

    table = latest(read_results(folder))
    if len(table) == 0:
        raise ValueError(f"{folder}: no sweep results (expected results/part-*.parquet or a Parquet file)")
    spec_file = folder / "spec.toml" if folder.is_dir() else None
    spec = load_spec(spec_file) if spec_file is not None and spec_file.is_file() else None
    if pairs_arg is not None:
        pairs = []
        for item in pairs_arg.split(","):
            a, sep, b = item.strip().partition(":")
            if not sep or not a or not b:
                raise ValueError(f"--pairs: expected LABEL:LABEL items, got {item!r}")
            pairs.append((a, b))
    else:
        pairs = list(spec.pairs) if spec is not None else None
    if spec is not None:  # the rows of the spec's runs with the current code (as the sweep's own report)
        from .sweep import spec_rows

        current = spec_rows(spec, folder)
        table = current if len(current) else table
    title = spec.name if spec else (folder.name if folder.is_dir() else folder.stem)
    return table, pairs, title, spec.description if spec else ""


def _scale(args: argparse.Namespace) -> int:
    from .scale import ScaleConfig, measure_scale, plot_scale

    names = [c.strip() for c in args.controller.split(",") if c.strip()]
    sizes = {c: (args.nmpc_robots if c == "nmpc" and args.nmpc_robots else args.robots) for c in names}
    cfgs = [ScaleConfig(controller=c, robots=sizes[c], graph=args.graph, steps=args.steps,
                        threads=args.threads, seed=args.seed, autodiff=args.autodiff, backend=args.backend,
                        contention=args.contention)
            for c in names]
    docs = []
    for cfg in cfgs:
        doc = measure_scale(cfg, progress=not args.quiet)
        docs.append(doc)
        how = f"{doc['backend']} backend, " if "backend" in doc else ""
        print(f"{cfg.controller} ({how}{cfg.threads} thread{'s' if cfg.threads > 1 else ''}):")
        print(f"{'robots':>8} {'setting':>20} {'threads':>8} {'µs/robot/step median':>21} {'p95':>9} {'s/step':>8} "
              f"{'peak RSS MB':>12} {'mean e [m]':>11}")
        for r in doc["results"]:
            u = r["us_per_robot_step"]
            print(f"{r['robots']:>8} {r.get('setting', 'default'):>20} {r['threads']:>8} {u['median']:>21.2f} "
                  f"{u['p95']:>9.2f} {r['s_per_step_median']:>8.3f} {r['peak_rss_mb']:>12.0f} "
                  f"{r['mean_consensus_error']:>11.4f}")
        for line in _contention_lines(doc["results"], "us_per_robot_step", higher_is_better=False):
            print(line)
        name = "scale.json" if len(cfgs) == 1 else f"scale_{cfg.controller}.json"
        print(f"wrote {atomic_write_json(args.out / name, doc)}")
    plot_scale(docs, args.out / "scale.png")
    print(f"wrote {args.out / 'scale.png'}")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from .compare import compare, default_controllers, parse_controllers, table_lines, verdict_lines, write_outputs

    names = args.controllers if args.controllers is not None else default_controllers(args.scenario)
    doc, logs = compare(args.scenario, parse_controllers(names), plant=args.plant, seed=args.seed,
                        max_cycles=args.max_cycles, progress=not args.quiet)
    print("\n".join(table_lines(doc) + [""] + verdict_lines(doc)))
    for path in write_outputs(doc, logs, args.out):
        print(f"wrote {path}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from formation_env import resolve_scenario

    from .compare import parse_controllers, run_controller, write_run

    names = parse_controllers(args.controller)
    if len(names) != 1:
        raise ValueError(f"run takes one controller, got {len(names)} ({', '.join(names)}); "
                         "use `formation-bench compare --controllers ...` for several")
    (name,) = names
    sc = resolve_scenario(args.scenario)
    gif = args.out / "run.gif" if args.gif else None
    record, log = run_controller(name, sc, args.plant or sc.plant, args.seed, args.max_cycles,
                                 progress=not args.quiet, gif=gif)
    for path in write_run(record, log, args.out, name) + ([gif] if gif else []):
        print(f"wrote {path}")
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from .reproduce import ReproduceConfig, format_report, parse_cases, reproduce

    cfg = ReproduceConfig(profile=args.profile, solver=args.solver, cases=tuple(parse_cases(args.cases)),
                          figures=not args.no_figures, prediction=args.prediction)
    doc = reproduce(cfg, args.out, progress=not args.quiet)
    print("\n".join(format_report(doc)))
    path = atomic_write_json(args.out / "reproduce.json", doc)
    print(f"wrote {path}" + (" and the figures" if cfg.figures else ""))
    if args.timing:
        from .reproduce import format_timing, timing_comparison

        timing = timing_comparison(cfg.cases, args.out, progress=not args.quiet, done=doc)
        print("\n".join(format_timing(timing)))
        print(f"wrote {atomic_write_json(args.out / 'timing.json', timing)}")
    return 0


def _contention_lines(records: list[dict], key: str, higher_is_better: bool) -> list[str]:
    """Per size, how much slower the default is than 1 thread, idle and with a busy core."""
    lines = []
    by_size: dict[int, dict[str, float]] = {}
    for r in records:
        if "setting" in r:
            value = r[key] if not isinstance(r[key], dict) else r[key]["median"]
            by_size.setdefault(r["robots"], {})[r["setting"]] = value
    for n, v in by_size.items():
        one = v.get("1 thread")
        if not one:
            continue
        def slowdown(x: float) -> float:
            return one / x if higher_is_better else x / one
        lines.append(f"{n} robots: default {slowdown(v['default']):.2f}× the time of 1 thread; with a busy core "
                     f"{slowdown(v['default, busy core']):.2f}×")
    return lines


def _throughput(args: argparse.Namespace) -> int:
    from .throughput import ThroughputConfig, VectorThroughputConfig, measure_throughput, measure_vector_throughput

    cfg = ThroughputConfig(robots=args.robots, plant=args.plant, min_seconds=args.seconds, seed=args.seed,
                           threads=args.threads, contention=args.contention)
    results = measure_throughput(cfg, progress=not args.quiet)
    print(f"{'robots':>8} {'plant':>10} {'setting':>20} {'threads':>8} {'env steps/s':>14} {'robot-steps/s':>15}")
    for r in results:
        print(f"{r['robots']:>8} {r['plant']:>10} {r.get('setting', 'default'):>20} {r['threads']:>8} "
              f"{r['steps_per_s']:>14,.0f} {r['robot_steps_per_s']:>15,.0f}")
    for line in _contention_lines(results, "steps_per_s", higher_is_better=True):
        print(line)
    if args.vector:
        vector = measure_vector_throughput(VectorThroughputConfig(copies=args.copies, min_seconds=args.seconds,
                                                                  seed=args.seed), progress=not args.quiet)
        print(f"\n{'scenario':>10} {'plant':>10} {'robots':>7} {'copies':>7} {'single robot-steps/s':>21} "
              f"{'vector robot-steps/s':>21} {'speed-up':>9}")
        for single, batch in zip(vector[::2], vector[1::2]):
            print(f"{batch['scenario']:>10} {batch['plant']:>10} {batch['robots']:>7} {batch['copies']:>7} "
                  f"{single['robot_steps_per_s']:>21,.0f} {batch['robot_steps_per_s']:>21,.0f} "
                  f"{batch['robot_steps_per_s'] / single['robot_steps_per_s']:>8.1f}×")
        results = results + vector
    path = atomic_write_json(args.out / "throughput.json", results)
    print(f"wrote {path}")
    return 0


def _family_spec_options(sub: argparse.ArgumentParser) -> None:
    """``--spec`` (a family spec), ``--out`` and ``--quiet`` of the family benchmarks."""
    sub.add_argument("--spec", type=Path, default=Path("sweeps/learned-family.toml"),
                     help="a family spec (default sweeps/learned-family.toml)")
    sub.add_argument("--out", type=Path, default=Path("out"), help="output directory (default ./out)")
    sub.add_argument("--quiet", action="store_true", help="no progress bars")


def _family_throughput(args: argparse.Namespace) -> int:
    from .family import measure_family_throughput

    doc = measure_family_throughput(args.spec, args.workers, rounds=args.rounds,
                                    episodes_per_round=args.episodes_per_round, repeats=args.repeats, out=args.out,
                                    progress=not args.quiet)
    print(f"DLPC family training on {doc['spec']}: {doc['rounds']} round(s) of {doc['episodes_per_round']} episodes, "
          f"each evaluated on {doc['evaluation_teams']} teams every {doc['evaluate_every']} round(s)")
    for r in doc["results"]:
        print(f"  {r['workers']} worker(s): {r['episodes_per_minute']:.1f} training episodes per minute "
              f"({r['episodes']} episodes and {r['evaluation_episodes']} evaluation episodes in {r['wall_s']:.1f} s)")
    c = doc["ceiling"]
    print(f"  speed-up {doc['results'][-1]['workers']} against {doc['results'][0]['workers']} worker(s): "
          f"{doc['speedup']:.2f}× (fastest of {doc['repeats']} repeats); this machine runs {c['processes']} "
          f"independent single-threaded processes of these episodes at {c['ceiling']:.2f}× one")
    print(f"wrote {atomic_write_json(args.out / 'family-throughput.json', doc)}")
    return 0


def _family_combination(args: argparse.Namespace) -> int:
    from .family import compare_combination

    doc = compare_combination(args.spec, args.episodes, teams=args.teams, workers=args.workers, out=args.out,
                              progress=not args.quiet)
    print(f"DLPC family training on {doc['spec']}, {doc['episodes']} training episodes each (sum, mean: "
          f"{doc['episodes_per_round']} per round, their updates combined by that rule; serial: one per round)")
    for key, what in (("validation", "validation (held-out training-split teams)"),
                      ("test_curve", "test-split teams")):
        print(f"  {what}, mean final / mean consensus error [m]:")
        for label in ("riccati", "sum", "mean", "serial"):
            s = doc[label][key]
            line = f"    {label:8s} {s['final_consensus_error']:.4f} / {s['mean_consensus_error']:.4f}"
            if label in doc["against_serial"]:
                c = doc["against_serial"][label][key]
                line += "   against serial: " + ", ".join(
                    f"{m} {100 * c[m]['relative_difference']:+.1f} % "
                    f"[{100 * c[m]['low']:+.1f}, {100 * c[m]['high']:+.1f}]" for m in ("final", "mean"))
            print(line)
    print(f"wrote {atomic_write_json(args.out / 'family-combination.json', doc)}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``formation-bench``; returns the exit status."""
    passive_openmp_waits()  # before anything loads OpenMP (torch)
    from formation_env._deprecation import show_renamed_warnings

    show_renamed_warnings()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help")):
        argv = ["compare", *argv]  # no sub-command: `compare` (default scenario case3) with these options
    if argv[0] == "sweep" and (len(argv) == 1 or argv[1] not in ("run", "report", "bench", "-h", "--help")):
        argv.insert(1, "run")  # `formation-bench sweep --spec FILE` runs the spec
    args = _parser().parse_args(argv)
    try:
        if args.command == "scale":
            return _scale(args)
        handlers = {"reproduce": _reproduce, "compare": _compare, "run": _run, "sweep": _sweep, "docs": _docs,
                    "family-throughput": _family_throughput, "family-combination": _family_combination,
                    "robustness": _robustness}
        return handlers.get(args.command, _throughput)(args)
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"formation-bench: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
