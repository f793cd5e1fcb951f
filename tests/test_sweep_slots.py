"""Fewer sweep workers than the local Ray instance's CPUs: runs wait queued but never overlap."""

from pathlib import Path

import pytest

from benchmarks.sweep import load_spec
from benchmarks.sweep.engine import ray_session, run_tasks
from benchmarks.sweep.runner import code_version
from benchmarks.sweep.store import ResultWriter, read_results

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_one_worker_on_a_two_cpu_instance_runs_one_run_at_a_time(tmp_path):
    tasks = load_spec(ROOT / "sweeps" / "smoke.toml").runs(code_version())[:6]
    with ray_session(2) as session:  # a local instance started here has the slot resource
        assert session.slots and session.workers == 2
        writer = ResultWriter(tmp_path)
        counts = run_tasks(tasks, writer, session, progress=False, workers=1)
        writer.flush()
    assert counts["ok"] == len(tasks)
    rows = read_results(tmp_path).to_pylist()
    spans = sorted((r["finished_at"].timestamp() - r["wall_s"], r["finished_at"].timestamp()) for r in rows)
    assert all(later[0] >= earlier[1] - 1e-3 for earlier, later in zip(spans, spans[1:]))  # never two at once
