"""Scenario-family sweeps: thousands of closed-loop runs on Ray, resumable, on one machine or a cluster.

A sweep spec (TOML, :mod:`benchmarks.sweep.spec`) names scenario sources (generator grids,
registered cases, scenario files), controllers with option overrides, and episode seeds.
:func:`run_sweep` runs each (scenario, controller, seed) as one Ray task (:mod:`.engine`), writes
one row per run to Parquet chunks (:mod:`.store`) and builds ``report.md`` with figures
(:mod:`.report`). The user guide is ``docs/sweeps.md``.
"""

from .engine import SweepResult, default_folder, ray_session, run_sweep, spec_rows
from .report import build_report
from .spec import ControllerEntry, RunTask, SweepSpec, load_spec, spec_from_toml
from .store import COLUMNS, SCHEMA, read_results

__all__ = ["COLUMNS", "SCHEMA", "ControllerEntry", "RunTask", "SweepResult", "SweepSpec", "build_report",
           "default_folder", "load_spec", "ray_session", "read_results", "run_sweep", "spec_from_toml", "spec_rows"]
