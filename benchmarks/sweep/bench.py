"""The sweep engine's own benchmark: runs per minute with K workers, and its overhead per run.

The spec's runs are timed bare (:func:`~benchmarks.compare.closed_loop`, one after the other, in a
fresh single-threaded process) and on the engine with each worker count, in turns, after warm-up
passes (imports, compiled solvers, caches). The overhead is the engine with one worker against the
bare runs: Ray's task dispatch, pickling, row building and Parquet writing.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import statistics
import tempfile
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from formation_env.numbers import check_int
from wmr_infra.pool import THREAD_ENV, available_workers, single_threaded

from ..compare import closed_loop
from .engine import ray_session, run_tasks
from .runner import code_version
from .spec import RunTask, SweepSpec
from .store import ResultWriter

__all__ = ["measure_engine", "format_bench"]


def _bare(task: RunTask) -> None:
    sc = task.scenario.scenario
    closed_loop(task.controller.name, sc, sc.plant, task.seed, max_cycles=task.max_cycles,
                options=task.controller.options_dict, env_options={**dict(task.env), "threads": 1},
                time_limit=task.time_limit)


def _bare_pass(tasks: list[RunTask]) -> float:
    single_threaded()
    t0 = time.perf_counter()
    for task in tasks:
        _bare(task)
    return time.perf_counter() - t0


@contextlib.contextmanager
def _bare_process() -> Iterator[ProcessPoolExecutor]:
    """A fresh process that starts single-threaded, like a worker (BLAS reads its thread count when it
    loads), for the bare runs."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update(THREAD_ENV)
    try:
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            yield pool
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def measure_engine(spec: SweepSpec, workers: Sequence[int] = (1, 2), repeats: int = 3,
                   progress: bool = True) -> dict[str, Any]:
    """Time the spec's runs bare and on the engine with each worker count; returns the JSON document.

    After a warm-up pass of each, the bare runs and the engine with each worker count take turns,
    ``repeats`` rounds, so that a drift of the machine's speed touches them alike; each figure is the
    median of its passes. The engine runs on one local Ray instance with ``max(workers)`` CPUs.
    """
    repeats = check_int("measure_engine", "repeats", repeats, 1)
    if isinstance(workers, (str, bytes)) or not isinstance(workers, Sequence) or not workers:
        raise ValueError(f"measure_engine.workers must be a non-empty sequence of worker counts, got {workers!r}")
    counts = sorted({check_int("measure_engine", f"workers[{i}]", k, 1) for i, k in enumerate(workers)})
    tasks = [t for t in spec.runs(code_version()) if t.scenario.scenario is not None]
    if not tasks:
        raise ValueError(f"{spec.source}: the spec has no runnable run")
    passes: dict[str, list[float]] = {"bare": [], **{str(k): [] for k in counts}}
    with _bare_process() as bare, ray_session(counts[-1]) as session, tempfile.TemporaryDirectory() as tmp:
        if session.workers < counts[-1]:
            raise ValueError(f"Ray has {session.workers} CPUs, fewer than the {counts[-1]} workers asked for")

        def engine_pass(k: int, name: str) -> float:
            t0 = time.perf_counter()
            run_tasks(tasks, ResultWriter(Path(tmp) / name), session, progress=progress, desc=f"{k} worker(s)",
                      workers=k)
            return time.perf_counter() - t0

        bare.submit(_bare_pass, tasks).result()  # warm-up passes: imports, compiled solvers, caches
        engine_pass(counts[-1], "warm")
        for rep in range(repeats):
            passes["bare"].append(bare.submit(_bare_pass, tasks).result())
            for k in counts:
                passes[str(k)].append(engine_pass(k, f"{k}-{rep}"))
    median = {name: statistics.median(v) for name, v in passes.items()}
    per_minute = {name: 60.0 * len(tasks) / m for name, m in median.items()}
    doc: dict[str, Any] = {"spec": spec.name, "runs": len(tasks), "cores": available_workers(),
                           "code_version": code_version(), "repeats": repeats, "passes_s": passes, "wall_s": median,
                           "runs_per_minute": per_minute}
    if 1 in counts:
        doc["overhead_vs_bare"] = median["1"] / median["bare"] - 1.0
        doc["speedup_vs_1_worker"] = {str(k): median["1"] / median[str(k)] for k in counts}
    return doc


def format_bench(doc: dict[str, Any]) -> list[str]:
    """The benchmark as printed lines."""
    lines = [f"sweep engine on `{doc['spec']}` ({doc['runs']} runs, {doc['cores']} cores; medians of "
             f"{doc['repeats']} passes):",
             f"{'':>12} {'runs/min':>9} {'wall [s]':>9} {'× 1 worker':>11}"]
    speed = doc.get("speedup_vs_1_worker", {})
    for name, wall in doc["wall_s"].items():
        label = "bare" if name == "bare" else f"{name} worker" + ("s" if name != "1" else "")
        ratio = f"{speed[name]:.2f}" if name in speed else ""
        lines.append(f"{label:>12} {doc['runs_per_minute'][name]:>9.1f} {wall:>9.2f} {ratio:>11}")
    if "overhead_vs_bare" in doc:
        lines.append(f"engine overhead per run with 1 worker: {100 * doc['overhead_vs_bare']:+.1f} % of a bare run")
    return lines
