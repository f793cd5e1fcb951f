"""Runs a sweep's tasks on Ray: one task per run, resumable, safe against failing runs and workers.

With no address, :func:`ray_session` starts a local Ray instance with ``workers`` CPUs (default:
the cores this process may use); with ``address`` it joins a running cluster (``ray start --head``
on the head node, ``ray start --address HOST:PORT`` on the others). Each task asks for one CPU and
runs single-threaded (:data:`wmr_infra.pool.THREAD_ENV`, torch at one thread), and the
driver keeps at most ``workers`` tasks running (and as many queued), so K workers never
oversubscribe K cores.

Failures stay inside their run: an exception or a NaN action is an ``error`` row (the runner
catches it), a run past its time limit stops between two steps (``timeout``); a run that hangs
inside one step is killed ``kill_grace`` seconds after its limit (``timeout``); a worker process that
dies (killed, segfault) is retried by Ray ``retries`` times and then recorded as ``error``.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import math
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa

from formation_env.numbers import check_int, check_real
from wmr_infra.files import atomic_write_json, atomic_write_text
from wmr_infra.pool import ray_running

from .report import build_report
from .runner import code_version, execute, single_threaded
from .spec import RunTask, SweepSpec
from .store import ResultWriter, empty_row, latest, read_results

__all__ = ["RaySession", "SweepResult", "run_sweep", "ray_session", "default_folder", "spec_rows", "run_tasks"]

logger = logging.getLogger(__name__)

DEFAULT_RETRIES = 2
"""Ray retries of a run whose worker process died."""
DEFAULT_KILL_GRACE = 30.0
"""Seconds after a run's time limit (counted from the run's start) before its worker is killed."""


@dataclass(frozen=True)
class SweepResult:
    """What a sweep did.

    Attributes
    ----------
    folder : the sweep folder
    total : runs of the spec
    skipped : runs already recorded (resume)
    ran : runs executed now
    status : counts of the statuses of the runs executed now
    penetrations : runs executed now that entered an obstacle's safe radius
    report : path of ``report.md`` (None when not built)
    wall_s : wall time [s]
    """

    folder: Path
    total: int
    skipped: int
    ran: int
    status: dict[str, int] = field(default_factory=dict)
    penetrations: int = 0
    report: Path | None = None
    wall_s: float = 0.0


def default_folder(spec: SweepSpec) -> Path:
    """``out/sweeps/<spec name>`` (``<spec name>-dev`` for a family spec's development split)."""
    return Path("out") / "sweeps" / (spec.name if spec.split == "test" else f"{spec.name}-{spec.split}")


@contextlib.contextmanager
def ray_session(workers: int | None = None, address: str | None = None) -> Iterator[RaySession]:
    """Ray for a sweep; yields a :class:`RaySession`.

    A running Ray (``ray.is_initialized()``) is used as it is and left running; otherwise a local
    instance with ``workers`` CPUs (default all cores), or the cluster at ``address``, is started and
    shut down at the end.
    """
    import ray

    if workers is not None:
        workers = check_int("ray_session", "workers", workers, 1)
    with ray_running(workers, address, resources={SLOTS: 1.0}):
        board = None
        try:
            cpus = int(ray.cluster_resources().get("CPU", 1))
            board = ray.remote(num_cpus=0)(_start_board()).remote()
            slots = ray.cluster_resources().get(SLOTS, 0.0) >= 1.0
            yield RaySession(min(workers, cpus) if workers else cpus, board, slots)
        finally:
            if board is not None:
                ray.kill(board)


def _start_board() -> type:
    """The class of a Ray actor where each task notes that it has started, so that a hard deadline
    counts from the run's start (worker start-up and queueing not included). Defined in a function so
    that Ray ships it by value: the actor's process then imports none of the project."""

    class StartBoard:
        def __init__(self) -> None:
            self.started: list[str] = []

        def start(self, key: str) -> None:
            self.started.append(key)

        def take(self) -> list[str]:
            out, self.started = self.started, []
            return out

    return StartBoard


@dataclass(frozen=True)
class RaySession:
    """A Ray session for sweeps: the number of workers to keep busy, the start board actor, and
    whether the instance has the :data:`SLOTS` resource (a local instance this module started)."""

    workers: int
    board: Any
    slots: bool = False


SLOTS = "sweep_slots"
"""A custom resource of 1.0 on the local Ray instances started here: a run that asks for 1/k of it
lets at most k runs execute at once while more wait queued (so fewer workers than CPUs still find
their next run waiting, without a round trip to the driver)."""


def _remote_execute(task: RunTask, board: Any) -> dict[str, Any]:
    board.start.remote(task.key)
    single_threaded()
    return execute(task)


def _failed_row(task: RunTask, status: str, message: str) -> dict[str, Any]:
    row = empty_row(task)
    row.update(status=status, message=message, finished_at=_dt.datetime.now(_dt.timezone.utc))
    return row


def run_tasks(tasks: list[RunTask], writer: ResultWriter, session: RaySession, *, retries: int = DEFAULT_RETRIES,
              kill_grace: float = DEFAULT_KILL_GRACE, progress: bool = True, desc: str = "sweep",
              workers: int | None = None) -> dict[str, int]:
    """Run ``tasks`` on a Ray session, longest first, ``session.workers`` at a time (and one more
    queued per worker, so a worker starts its next run without waiting for the driver); every row
    goes to ``writer``. Returns the counts of statuses and penetrations.

    ``workers`` below the session's runs that many at a time: on a session with the :data:`SLOTS`
    resource each run asks for 1/``workers`` of it and one more per worker waits queued; elsewhere
    nothing is queued (a queued run would start on a free CPU)."""
    import ray
    from ray.exceptions import RayError, TaskCancelledError
    from tqdm.auto import tqdm

    remote = ray.remote(num_cpus=1, max_retries=retries)(_remote_execute)
    board = session.board
    if workers is None or workers >= session.workers:
        workers, in_flight = session.workers, 2 * session.workers
    elif session.slots:  # at most `workers` at once (1/workers each, rounded down), the rest queued
        remote = remote.options(resources={SLOTS: math.floor(1e4 / workers) / 1e4})
        in_flight = 2 * workers
    else:
        in_flight = workers
    taking = board.take.remote()  # polled without blocking: the actor may still be starting
    queue = deque(sorted(tasks, key=lambda t: -t.cost))
    inflight: dict[Any, RunTask] = {}
    started: dict[str, float] = {}  # key → when the driver learnt that the run started (monotonic)
    counts = {"ok": 0, "error": 0, "timeout": 0, "penetrations": 0}
    with tqdm(total=len(tasks), desc=desc, unit="run", disable=not progress) as bar:
        def record(row: dict[str, Any]) -> None:
            writer.add(row)
            counts[row["status"]] += 1
            counts["penetrations"] += bool(row.get("penetration"))
            bar.update()
            bar.set_postfix(errors=counts["error"], timeouts=counts["timeout"], penetrations=counts["penetrations"])

        try:
            while queue or inflight:
                while queue and len(inflight) < in_flight:
                    task = queue.popleft()
                    inflight[remote.remote(task, board)] = task
                ready, _ = ray.wait(list(inflight), num_returns=1, timeout=0.5)
                for ref in ready:
                    task = inflight.pop(ref)
                    started.pop(task.key, None)
                    try:
                        record(ray.get(ref))
                    except TaskCancelledError:
                        record(_failed_row(task, "timeout", "cancelled"))
                    except RayError as exc:  # the worker died on every attempt (killed, segfault, OOM)
                        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                        record(_failed_row(task, "error", f"worker died ({type(exc).__name__}) on each of "
                                                          f"{retries + 1} attempts: {first}"))
                now = time.monotonic()
                if ray.wait([taking], timeout=0)[0]:
                    for key in ray.get(taking):
                        started[key] = now  # a retried run starts its clock again
                    taking = board.take.remote()
                for ref, task in list(inflight.items()):
                    t0 = started.get(task.key)
                    if t0 is not None and now - t0 > task.time_limit + kill_grace:  # hung in a step: kill it
                        ray.cancel(ref, force=True)
                        del inflight[ref]
                        started.pop(task.key, None)
                        record(_failed_row(task, "timeout", f"killed after {now - t0:.0f} s (limit "
                                                            f"{task.time_limit:g} s + {kill_grace:g} s grace)"))
                writer.maybe_flush()
        finally:
            for ref in inflight:
                ray.cancel(ref, force=True)
            writer.flush()
    return counts


def spec_rows(spec: SweepSpec, folder: str | Path) -> pa.Table:
    """The newest recorded row of every run of ``spec`` (with the current code) in ``folder``."""
    keys = {t.key for t in spec.runs(code_version())}
    table = latest(read_results(folder))
    mask = pa.array([k in keys for k in table.column("key").to_pylist()], type=pa.bool_())
    return table.filter(mask)


def run_sweep(spec: SweepSpec, folder: str | Path | None = None, *, workers: int | None = None,
              address: str | None = None, retries: int = DEFAULT_RETRIES, resume: bool = True,
              retry_failed: bool = False, kill_grace: float = DEFAULT_KILL_GRACE, progress: bool = True,
              report: bool = True, flush_rows: int = 16) -> SweepResult:
    """Run every run of ``spec`` not yet recorded in ``folder`` and (re)build the report.

    Parameters
    ----------
    spec : the sweep
    folder : the sweep folder (default :func:`default_folder`)
    workers : runs in parallel (local Ray: its CPUs; default all cores, or the cluster's CPUs)
    address : ``HOST:PORT`` of a Ray cluster to join; None starts a local instance
    retries : Ray retries of a run whose worker died
    resume : skip runs already recorded (by key); False runs everything again (new rows)
    retry_failed : with ``resume``, run again the recorded runs whose status is not ``ok``
    kill_grace : seconds after a run's limit before a hung worker is killed
    progress : progress bar over finished runs
    report : build ``report.md`` and the figures at the end
    flush_rows : rows per Parquet chunk (a chunk is also written every 15 s)
    """
    retries = check_int("run_sweep", "retries", retries, 0)
    kill_grace = check_real("run_sweep", "kill_grace", kill_grace, non_negative=True)
    flush_rows = check_int("run_sweep", "flush_rows", flush_rows, 1)
    t0 = time.perf_counter()
    folder = Path(folder) if folder is not None else default_folder(spec)
    tasks = spec.runs(code_version())
    for (label, why), count in spec.unsupported().items():
        logger.warning("%s: %s is not run on %d scenario(s): %s", spec.name, label, count, why)
    done: set[str] = set()
    if resume:
        recorded = latest(read_results(folder))
        keep = [s == "ok" or not retry_failed for s in recorded.column("status").to_pylist()]
        done = {k for k, k_ok in zip(recorded.column("key").to_pylist(), keep) if k_ok}
    todo = [t for t in tasks if t.key not in done]
    unbuilt = [t for t in todo if t.scenario.scenario is None]
    runnable = [t for t in todo if t.scenario.scenario is not None]
    if unbuilt:
        logger.warning("%d run(s) of %s have a scenario the generator refused; recorded as errors",
                       len(unbuilt), spec.name)
    started = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    atomic_write_text(folder / "spec.toml", spec.text)
    meta: dict[str, Any] = {"spec": spec.name, "source": spec.source, "code_version": code_version(),
                            "runs": len(tasks), "skipped": len(tasks) - len(todo), "to_run": len(todo),
                            "address": address, "started": started, "finished": None}
    atomic_write_json(folder / "sweep.json", meta)
    writer = ResultWriter(folder, flush_rows=flush_rows)
    counts = {"ok": 0, "error": 0, "timeout": 0, "penetrations": 0}
    for task in unbuilt:
        writer.add(execute(task))
        counts["error"] += 1
    writer.flush()
    used = 0
    if runnable:
        with ray_session(workers, address) as session:
            used = session.workers
            got = run_tasks(runnable, writer, session, retries=retries, kill_grace=kill_grace, progress=progress,
                            desc=spec.name)
        for k, v in got.items():
            counts[k] += v
    penetrations = counts.pop("penetrations")
    meta.update(workers=used, finished=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                status=counts, penetrations=penetrations, wall_s=time.perf_counter() - t0)
    atomic_write_json(folder / "sweep.json", meta)
    path = None
    if report:
        rows = spec_rows(spec, folder)
        if len(rows):
            path = build_report(rows, folder, pairs=spec.pairs, title=spec.name, description=spec.description)
    return SweepResult(folder, len(tasks), len(tasks) - len(todo), len(todo), counts, penetrations, path,
                       time.perf_counter() - t0)
