"""Sweep results on disk: one row per run, Parquet chunks written atomically as runs finish.

A sweep folder holds ``results/part-*.parquet`` (every chunk with :data:`SCHEMA`), ``spec.toml``
(the spec that was run), ``sweep.json`` (what ran, when, with which code) and the report. A chunk
is written to a temporary file and renamed, so a reader never sees half a chunk and a crash loses
at most the rows not yet flushed. Rows are never rewritten: a rerun of a run (``--retry-failed``)
adds a newer row, and :func:`latest` keeps the newest row of each key.
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from formation_env.generator import check_generator_args
from formation_env.numbers import check_int, check_real
from formation_env.scenario_io import scenario_to_toml
from wmr_infra.files import atomic_path

from .spec import RunTask, ScenarioSource

__all__ = ["SCHEMA", "COLUMNS", "PENETRATION_TOLERANCE", "ResultWriter", "read_results", "latest", "empty_row",
           "scenario_columns"]

PENETRATION_TOLERANCE = 1e-3
"""A run *penetrates* when some robot came closer than d_safe − this [m] to an obstacle centre."""

_F, _I, _S, _B = pa.float64(), pa.int64(), pa.string(), pa.bool_()
COLUMNS: tuple[tuple[str, pa.DataType, str], ...] = (
    ("key", _S, "content hash of (scenario, controller label, name and options, seed, env options, max_cycles, "
                "code version): the resume key"),
    ("code_version", _S, "package version + digest of the project's source"),
    ("source", _S, "`grid`, `case` or `file`"),
    ("scenario", _S, "scenario name"),
    ("scenario_key", _S, "content hash of the scenario (runs of the same scenario share it)"),
    ("n", _I, "robots"),
    ("shape", _S, "formation shape (grid sources)"),
    ("graph", _S, "graph kind (grid sources)"),
    ("edges", _I, "directed edges of the communication graph"),
    ("obstacles", _I, "obstacles"),
    ("leader", _S, "`straight` or `curved`"),
    ("plant", _S, "`dynamic` or `kinematic`"),
    ("speed", _F, "leader speed [m/s]"),
    ("duration", _F, "episode length [s]"),
    ("dt", _F, "step [s]"),
    ("robot_radius", _F, "robot radius [m] (two robots collide closer than twice this)"),
    ("scenario_seed", _I, "generator seed (grid sources)"),
    ("scenario_toml", _S, "the whole scenario as TOML (`formation_env.scenario_io.scenario_from_toml` rebuilds it)"),
    ("controller", _S, "controller label"),
    ("controller_name", _S, "controller name as `compare` takes it"),
    ("controller_options", _S, "option overrides, JSON"),
    ("seed", _I, "episode seed (`env.reset(seed=...)`)"),
    ("iae_x_sum", _F, "IAE of the tables' metric, longitudinal, summed over robots [m·s]"),
    ("iae_y_sum", _F, "the same, lateral [m·s]"),
    ("iae_x_max", _F, "largest robot's longitudinal IAE [m·s]"),
    ("iae_y_max", _F, "largest robot's lateral IAE [m·s]"),
    ("mean_consensus_error", _F, "mean ‖e_i‖ of Eq. 38 over robots and steps [m]"),
    ("final_consensus_error", _F, "mean ‖e_i‖ of Eq. 38 after the last step [m]"),
    ("final_formation_error", _F, "mean ‖p_i − p_L − Δ_i‖ after the last step [m]"),
    ("min_obstacle_distance", _F, "closest approach of a robot's point C to an obstacle centre [m] (inf: none)"),
    ("d_safe", _F, "safe radius of that obstacle [m]"),
    ("min_obstacle_clearance", _F, "smallest distance minus safe radius over robots, obstacles, steps [m]"),
    ("penetration", _B, "min_obstacle_clearance < −1e-3 m"),
    ("obstacle_collisions", _I, "onsets of a robot inside a safe radius, summed over robots"),
    ("robot_collisions", _I, "onsets of a robot pair closer than 2·robot_radius, once per pair"),
    ("min_inter_robot_distance", _F, "smallest distance between two robots [m]"),
    ("steps", _I, "control steps run"),
    ("solves", _I, "solver calls (NMPC: layer solves; DLPC: robot-steps)"),
    ("solver_failures", _I, "failed solves (NMPC) or failed sweeps (DLPC)"),
    ("rescues", _I, "SQP solves of the NMPC that failed and IPOPT then solved"),
    ("fallbacks", _I, "fallback actions used (NMPC) or weight re-initialisations (DLPC)"),
    ("waits", _I, "robot-steps the NMPC held a robot still with nothing heard yet (a communication model)"),
    ("us_median", _F, "median compute per robot-step [µs], first step excluded"),
    ("us_p95", _F, "95th percentile of the same [µs]"),
    ("nonfinite", _B, "the controller returned a NaN or infinite action (the run stopped there)"),
    ("wall_s", _F, "wall time of the run in its worker [s]"),
    ("status", _S, "`ok`, `error` or `timeout`"),
    ("message", _S, "what went wrong (error, timeout)"),
    ("traceback", _S, "the exception's traceback (error)"),
    ("worker", _S, "host:pid of the worker process"),
    ("finished_at", pa.timestamp("us", tz="UTC"), "when the row was made"),
)
"""Every column of a results row: name, Arrow type, meaning (documented in ``docs/sweeps.md``)."""
SCHEMA = pa.schema([(name, kind) for name, kind, _ in COLUMNS])


def _leader_kind(scenario: Any) -> str:
    lead = scenario.leader
    return "straight" if lead.omega == 0 and lead.amplitude == 0 else "curved"


def scenario_columns(src: ScenarioSource) -> dict[str, Any]:
    """The scenario's columns of a row, for any source (from the parameters where it was not built)."""
    sc, params = src.scenario, src.params_dict
    out: dict[str, Any] = {"source": src.source, "scenario_key": src.key}
    if src.source == "grid":
        args = check_generator_args(**params)
        out.update({k: args[k] for k in ("n", "shape", "graph", "obstacles", "leader", "plant", "speed",
                                         "duration", "dt", "robot_radius")}, scenario_seed=int(args["seed"]))
    if sc is not None:
        out.update(scenario=sc.name, n=sc.n, edges=len(sc.adjacency), obstacles=len(sc.obstacles),
                   leader=out.get("leader") or _leader_kind(sc), plant=sc.plant, speed=sc.leader.speed,
                   duration=sc.duration, dt=sc.dt, robot_radius=sc.robot_radius, scenario_toml=scenario_to_toml(sc))
    else:
        out["scenario"] = "unbuilt " + ", ".join(f"{k}={v}" for k, v in params.items())
    return out


def empty_row(task: RunTask) -> dict[str, Any]:
    """A row with the task's identity filled in and every result column empty."""
    row: dict[str, Any] = dict.fromkeys(SCHEMA.names)
    row.update(scenario_columns(task.scenario), key=task.key, code_version=task.code_version,
               controller=task.controller.label, controller_name=task.controller.name,
               controller_options=task.controller.options_json, seed=task.seed)
    return row


class ResultWriter:
    """Buffers rows and writes them as Parquet chunks into ``folder / "results"``.

    A chunk is flushed when ``flush_rows`` rows are waiting or ``flush_seconds`` have passed since
    the last flush (checked on :meth:`add` and :meth:`maybe_flush`), and by :meth:`flush`.
    """

    def __init__(self, folder: Path, flush_rows: int = 16, flush_seconds: float = 15.0) -> None:
        self.folder = Path(folder) / "results"
        self.flush_rows = check_int("ResultWriter", "flush_rows", flush_rows, 1)
        self.flush_seconds = check_real("ResultWriter", "flush_seconds", flush_seconds, non_negative=True)
        self.rows: list[dict[str, Any]] = []
        self.chunks: list[Path] = []
        self._last = time.monotonic()

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        self.maybe_flush()

    def maybe_flush(self) -> None:
        if len(self.rows) >= self.flush_rows or (self.rows and time.monotonic() - self._last >= self.flush_seconds):
            self.flush()

    def flush(self) -> Path | None:
        """Write the waiting rows as one chunk (atomically); returns its path (None if none waited)."""
        self._last = time.monotonic()
        if not self.rows:
            return None
        table = pa.Table.from_pylist(self.rows, schema=SCHEMA)
        path = self.folder / f"part-{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}.parquet"
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
        self.rows = []
        self.chunks.append(path)
        return path


def read_results(folder: str | Path) -> pa.Table:
    """Every row of a sweep folder (or of one Parquet file), with :data:`SCHEMA` (columns a chunk
    lacks are null). An empty table when there is none yet."""
    folder = Path(folder)
    if folder.is_file():
        files = [folder]
    else:
        files = sorted((folder / "results").glob("part-*.parquet")) if (folder / "results").is_dir() else []
    if not files:
        return SCHEMA.empty_table()
    tables = []
    for f in files:
        try:
            t = pq.read_table(f)
        except (OSError, pa.ArrowInvalid) as exc:
            raise ValueError(f"{f}: not a readable Parquet results chunk ({exc})") from exc
        for name in SCHEMA.names:
            if name not in t.column_names:
                t = t.append_column(name, pa.nulls(len(t), SCHEMA.field(name).type))
        tables.append(t.select(SCHEMA.names).cast(SCHEMA))
    return pa.concat_tables(tables)


def latest(table: pa.Table) -> pa.Table:
    """The newest row of each key (a run recorded again after ``--retry-failed`` replaces its old row)."""
    if len(table) == 0:
        return table
    keys = table.column("key").to_pylist()
    when = table.column("finished_at").cast(pa.int64()).fill_null(0).to_numpy()
    last: dict[str, int] = {}
    for i in np.argsort(when, kind="stable"):
        last[keys[i]] = int(i)
    return table.take(sorted(last.values()))
