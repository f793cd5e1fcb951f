"""One sweep run in the current process: build the env and the controller, run, turn it into a row.

:func:`execute` never raises for a failing run: an exception becomes an ``error`` row (with its
message and traceback), a run past its time limit a ``timeout`` row. It is what each Ray task runs,
and what the engine's benchmark runs without Ray.
"""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import importlib.metadata
import os
import socket
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from wmr_infra.pool import THREAD_ENV, single_threaded

from ..compare import NonFiniteAction, RunTimeout, closed_loop
from .spec import RunTask
from .store import PENETRATION_TOLERANCE, empty_row

__all__ = ["THREAD_ENV", "code_version", "execute", "single_threaded"]

_PACKAGES = ("formation_env", "controllers", "baselines", "benchmarks", "wmr_infra")


@functools.cache
def code_version() -> str:
    """``<package version>+<digest>``: the digest covers the source (and shipped data) of the project's
    packages, so any change of the code gives another version (and a resumed sweep reruns)."""
    try:
        version = importlib.metadata.version("wmr-formation")
    except importlib.metadata.PackageNotFoundError:
        version = "0"
    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[2]
    for pkg in _PACKAGES:
        for path in sorted((root / pkg).rglob("*")):
            if path.suffix in (".py", ".dlpc") and path.is_file():
                h.update(path.relative_to(root).as_posix().encode())
                h.update(path.read_bytes())
    return f"{version}+{h.hexdigest()[:12]}"


def _metrics_columns(result: Any) -> dict[str, Any]:
    m, c = result.metrics, result.counters
    iae = np.array([[v["x"], v["y"]] for v in m["iae"].values()])
    us = result.record["compute_us_per_robot_step"]
    clearance = m["min_obstacle_clearance"]
    return {
        "iae_x_sum": float(iae[:, 0].sum()), "iae_y_sum": float(iae[:, 1].sum()),
        "iae_x_max": float(iae[:, 0].max()), "iae_y_max": float(iae[:, 1].max()),
        "mean_consensus_error": m["mean_consensus_error"], "final_consensus_error": m["final_consensus_error"],
        "final_formation_error": m["final_formation_error"],
        "min_obstacle_distance": m["min_obstacle_distance"], "d_safe": m["d_safe"],
        "min_obstacle_clearance": clearance, "penetration": bool(clearance < -PENETRATION_TOLERANCE),
        "obstacle_collisions": m["obstacle_collisions"], "robot_collisions": m["robot_collisions"],
        "min_inter_robot_distance": m["min_inter_robot_distance"],
        "steps": m["steps"], "solves": c["solves"], "solver_failures": c["failures"], "rescues": c["rescues"],
        "fallbacks": c["fallbacks"], "waits": c["waits"], "us_median": us["median"], "us_p95": us["p95"],
        "nonfinite": False,
    }


def execute(task: RunTask) -> dict[str, Any]:
    """Run ``task`` here and return its row (never raises for a failing run)."""
    t0 = time.perf_counter()
    row = empty_row(task)
    src = task.scenario
    if src.scenario is None:
        row.update(status="error", message=f"scenario not generated: {src.error}")
    else:
        sc = src.scenario
        env = {**dict(task.env), "threads": dict(task.env).get("threads") or 1}
        try:
            result = closed_loop(task.controller.name, sc, sc.plant, task.seed, max_cycles=task.max_cycles,
                                 options=task.controller.options_dict, env_options=env, time_limit=task.time_limit)
            row.update(_metrics_columns(result), status="ok")
        except RunTimeout as exc:
            row.update(status="timeout", message=f"{exc} (limit {task.time_limit:g} s)")
        except Exception as exc:  # any failure of one run becomes its row; the sweep goes on
            row.update(status="error", message=f"{type(exc).__name__}: {exc}",
                       traceback="".join(traceback.format_exception(exc))[-4000:],
                       nonfinite=isinstance(exc, NonFiniteAction))
    row.update(wall_s=time.perf_counter() - t0, worker=f"{socket.gethostname()}:{os.getpid()}",
               finished_at=_dt.datetime.now(_dt.timezone.utc))
    return row
