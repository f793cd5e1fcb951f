"""The sweep engine: specs, a local Ray, results, resume, failing runs and workers, the report."""

import json
import os
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from benchmarks.cli import main as bench_main
from benchmarks.sweep import COLUMNS, SCHEMA, build_report, load_spec, read_results, run_sweep, spec_from_toml
from benchmarks.sweep.report import win_rate
from benchmarks.sweep.store import latest
from formation_env.scenario_io import scenario_from_toml

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent

_GRID = """
[[grid]]
n = [2, 3]
graph = "ring"
obstacles = 1
plant = "kinematic"
speed = 0.5
duration = 4.0
seed = 0
"""


def _spec(controllers: str, time_limit: float = 60.0, grid: str = _GRID):
    return spec_from_toml(f'name = "t"\nseeds = [0]\ntime_limit = {time_limit}\n{grid}\n{controllers}', "test.toml")


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray instance (2 CPUs) for the module; its workers can import this folder's helpers."""
    import ray

    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(TESTS), old) if p)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR",
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "PYTHONPATH": os.environ["PYTHONPATH"]}})
    yield ray
    ray.shutdown()
    if old is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = old


def _rows(folder):
    return latest(read_results(folder)).to_pylist()


@pytest.mark.slow
def test_smoke_sweep_writes_every_documented_column_resumes_and_reports(ray_local, tmp_path):
    spec = _spec('[[controllers]]\nname = "nmpc"\n[[controllers]]\nname = "dlpc"\n'
                 '[[controllers]]\nlabel = "nmpc-horizon"\nname = "nmpc"\noptions = { cbf = "horizon" }\n')
    first = run_sweep(spec, tmp_path, progress=False)
    assert (first.total, first.skipped, first.ran, first.status["ok"]) == (6, 0, 6, 6)
    chunks = list((tmp_path / "results").glob("part-*.parquet"))
    assert chunks and all(pq.read_schema(c).names == SCHEMA.names for c in chunks)
    rows = _rows(tmp_path)
    assert len(rows) == 6 and {r["status"] for r in rows} == {"ok"}
    assert {r["controller"] for r in rows} == {"nmpc", "dlpc", "nmpc-horizon"}
    for r in rows:
        for column in ("iae_x_sum", "iae_y_max", "mean_consensus_error", "final_consensus_error",
                       "min_obstacle_distance", "d_safe", "min_inter_robot_distance", "us_median", "us_p95", "wall_s"):
            assert r[column] is not None and np.isfinite(r[column]) and r[column] >= 0, column
        assert r["iae_x_max"] <= r["iae_x_sum"] + 1e-12 and r["us_p95"] >= r["us_median"]
        assert r["penetration"] == (r["min_obstacle_clearance"] < -1e-3)
        assert r["steps"] == 40 and r["plant"] == "kinematic" and r["obstacles"] == 1
        assert scenario_from_toml(r["scenario_toml"]).n == r["n"]  # the row holds the whole scenario
        if r["controller_name"] == "nmpc":
            assert r["solves"] == 40 * r["n"] and r["solver_failures"] <= r["solves"]
    assert json.loads([r for r in rows if r["controller"] == "nmpc-horizon"][0]["controller_options"]) == \
        {"cbf": "horizon"}
    # the same spec again: nothing runs; one more seed: only its runs
    again = run_sweep(spec, tmp_path, progress=False, report=False)
    assert (again.skipped, again.ran) == (6, 0) and len(read_results(tmp_path)) == 6
    wider = spec_from_toml(spec.text.replace("seeds = [0]", "seeds = [0, 1]"), "test.toml")
    more = run_sweep(wider, tmp_path, progress=False)
    assert (more.skipped, more.ran) == (6, 6) and len(read_results(tmp_path)) == 12
    report = (tmp_path / "report.md").read_text()
    assert "| nmpc | 4 | 4 | 0 | 0 |" in report and "nmpc | dlpc |" in report
    for name in ("safety.png", "accuracy.png", "compute.png", "pairs.png"):
        assert (tmp_path / name).stat().st_size > 5000
    meta = json.loads((tmp_path / "sweep.json").read_text())
    assert meta["runs"] == 12 and meta["skipped"] == 6 and meta["status"]["ok"] == 6


def test_failing_runs_become_rows_and_never_stop_the_sweep(ray_local, tmp_path):
    marker = tmp_path / "attempts"
    spec = _spec(f"""
[[controllers]]
label = "ok"
name = "py:sweep_faults:zero"
[[controllers]]
label = "raises"
name = "py:sweep_faults:raises"
options = {{ at_step = 3 }}
[[controllers]]
label = "nan"
name = "py:sweep_faults:nan"
[[controllers]]
label = "dies"
name = "py:sweep_faults:dies"
options = {{ marker_dir = "{marker}" }}
[[controllers]]
label = "slow"
name = "py:sweep_faults:slow"
options = {{ seconds = 0.5 }}
""", time_limit=3.0, grid=_GRID.replace("n = [2, 3]", "n = 2"))
    result = run_sweep(spec, tmp_path, progress=False, retries=1, report=False)
    rows = {r["controller"]: r for r in _rows(tmp_path)}
    assert result.ran == 5 and len(rows) == 5
    assert rows["ok"]["status"] == "ok", rows["ok"]["message"]
    assert rows["raises"]["status"] == "error"
    assert "RuntimeError: deliberate failure at step 3" in rows["raises"]["message"]
    assert "sweep_faults.py" in rows["raises"]["traceback"]
    assert rows["nan"]["status"] == "error" and rows["nan"]["nonfinite"]
    assert rows["dies"]["status"] == "error" and "worker died" in rows["dies"]["message"]
    assert len(list(marker.iterdir())) == 2  # the first attempt and one retry
    assert rows["slow"]["status"] == "timeout" and "limit 3 s" in rows["slow"]["message"]
    assert 3 <= rows["slow"]["wall_s"] < 6


@pytest.mark.slow
def test_a_run_hung_inside_a_step_is_killed_after_its_limit(ray_local, tmp_path):
    spec = _spec('[[controllers]]\nname = "py:sweep_faults:hangs"\n[[controllers]]\nname = "py:sweep_faults:zero"\n',
                 time_limit=5.0, grid=_GRID.replace("n = [2, 3]", "n = 2"))
    result = run_sweep(spec, tmp_path, progress=False, kill_grace=2.0, report=False)
    rows = {r["controller"]: r for r in _rows(tmp_path)}
    assert result.wall_s < 40
    hung = rows["py:sweep_faults:hangs"]
    assert hung["status"] == "timeout" and "killed after" in hung["message"] and "limit 5 s + 2 s" in hung["message"]
    assert rows["py:sweep_faults:zero"]["status"] == "ok", rows["py:sweep_faults:zero"]["message"]
    # --retry-failed runs the timeout again (a new row), the ok run not
    again = run_sweep(spec, tmp_path, progress=False, kill_grace=2.0, report=False, retry_failed=True)
    assert again.ran == 1 and len(read_results(tmp_path)) == 3 and len(_rows(tmp_path)) == 2


def test_unbuildable_grid_points_are_error_rows(tmp_path):
    # obstacles that cannot be placed on a short path: the generator refuses, the sweep records it
    spec = _spec('[[controllers]]\nname = "nmpc"\n',
                 grid=_GRID.replace("obstacles = 1", "obstacles = 3").replace("duration = 4.0", "duration = 0.5")
                 .replace("speed = 0.5", "speed = 0.0"))
    result = run_sweep(spec, tmp_path, progress=False, report=False)
    rows = _rows(tmp_path)
    assert result.status["error"] == 2 and len(rows) == 2
    assert all(r["status"] == "error" and "scenario not generated" in r["message"] for r in rows)
    assert all(r["n"] in (2, 3) and r["obstacles"] == 3 for r in rows)


@pytest.mark.parametrize("text, where", [
    ('name = "x"\nspead = 1\n[[grid]]\nn = 3\n[[controllers]]\nname = "nmpc"', "'spead'"),
    ('name = "x"\n[[grid]]\nn = 3\nshap = "line"\n[[controllers]]\nname = "nmpc"', "'shap' in grid[0]"),
    ('name = "x"\n[[grid]]\nn = [3, 0]\n[[controllers]]\nname = "nmpc"', "grid[0]"),
    ('name = "x"\n[[grid]]\nn = 3\nshape = "hexagon"\n[[controllers]]\nname = "nmpc"', "shape must be one of"),
    ('name = "x"\n[[grid]]\nn = 3\n[[controllers]]\nname = "mpc2"', "controllers[0].name"),
    ('name = "x"\n[[grid]]\nn = 3\n[[controllers]]\nname = "nmpc"\noptions = { cbff = "horizon" }',
     "controllers[0].options"),
    ('name = "x"\n[[grid]]\nn = 3\n[[controllers]]\nname = "nmpc"\noptions = { formation = { S_x = 1 } }',
     "S_x"),
    ('name = "x"\n[[grid]]\nn = 3\n[[controllers]]\nname = "dlpc"\noptions = { alpha = 1 }', "alpha"),
    ('name = "x"\n[[grid]]\nn = 3\n[[controllers]]\nname = "nmpc"\n[[controllers]]\nname = "nmpc"',
     "controllers[1].label"),
    ('name = "x"\n[[grid]]\nn = 3\n[[controllers]]\nname = "nmpc"\n[report]\npairs = [["nmpc", "dlpc"]]',
     "report.pairs[0]"),
    ('name = "x"\n[env]\nstart_nois = 0.1\n[[grid]]\nn = 3\n[[controllers]]\nname = "nmpc"', "'start_nois' in [env]"),
    ('name = "x"\nseeds = [-1]\n[[grid]]\nn = 3\n[[controllers]]\nname = "nmpc"', "seeds[0]"),
    ('name = "x"\ntime_limit = 0\n[[grid]]\nn = 3\n[[controllers]]\nname = "nmpc"', "time_limit"),
    ('name = "x"\ncases = ["case9"]\n[[controllers]]\nname = "nmpc"', "cases[0]"),
    ('name = "x"\nfiles = ["nowhere.toml"]\n[[controllers]]\nname = "nmpc"', "files[0]"),
    ('name = "x"\n[[controllers]]\nname = "nmpc"', "names no scenario"),
    ('name = "x"\n[[grid]]\nn = 3', "controllers"),
    ('[[grid]]\nn = 3\n[[controllers]]\nname = "nmpc"', "name: is required"),
    ('name = "x"\n[[grid]\n', "malformed TOML"),
])
def test_spec_errors_name_the_key(text, where):
    with pytest.raises(ValueError) as info:
        spec_from_toml(text, "bad.toml")
    assert str(info.value).startswith("bad.toml: ") and where in str(info.value), str(info.value)


def test_shipped_specs_are_valid_and_the_family_is_large():
    sizes = {}
    for path in sorted((ROOT / "sweeps").glob("*.toml")):
        spec = load_spec(path)
        runs = spec.runs("test")
        assert len({t.key for t in runs}) == len(runs), path  # every run has its own key
        sizes[path.stem] = len(runs)
    assert "smoke" in sizes and max(sizes.values()) >= 200


def test_report_builds_from_a_parquet_file(tmp_path):
    rng = np.random.default_rng(0)
    rows = []
    for i in range(40):
        for label, scale in (("a", 1.0), ("b", 2.0)):
            row = dict.fromkeys(SCHEMA.names)
            row.update(key=f"{label}{i}", controller=label, controller_name=label, scenario=f"s{i}",
                       scenario_key=f"s{i}", seed=0, n=3 + i % 3, edges=4, obstacles=1, plant="dynamic", speed=0.25,
                       graph=("ring", "complete")[i % 2],
                       robot_radius=0.05, status="ok", iae_x_sum=scale * (1 + rng.random()), iae_y_sum=0.0,
                       final_consensus_error=scale * 0.01, final_formation_error=scale ** 3 * 0.01,
                       min_obstacle_clearance=0.1, penetration=False,
                       min_inter_robot_distance=0.5, obstacle_collisions=0, robot_collisions=0, solves=100,
                       solver_failures=0, rescues=0, fallbacks=0, us_median=100.0 * scale, us_p95=150.0 * scale,
                       nonfinite=False)
            rows.append(row)
    rows[0].update(status="error", message="ValueError: boom")
    path = tmp_path / "results.parquet"
    pq.write_table(pa.Table.from_pylist(rows, schema=SCHEMA), path)
    assert bench_main(["sweep", "report", str(path), "--out", str(tmp_path / "rep")]) == 0
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "| a | 40 | 39 | 1 | 0 |" in report and "ValueError: boom" in report
    assert re.search(r"\| a \| b \| 39 \| 100 % \[100, 100\]", report)  # a is better on every matched run
    # by team: a's runs all within 0.05 m of their slots, b's (0.08 m) none; a wins every matched run
    assert "| dynamic | ring | 20 | 100 % / 100 % | 100 % / 0 % | 100 % (n=19) |" in report
    assert "| dynamic | complete | 20 | 100 % / 100 % | 100 % / 0 % | 100 % (n=20) |" in report
    for name in ("safety.png", "accuracy.png", "compute.png", "pairs.png"):
        assert (tmp_path / "rep" / name).stat().st_size > 5000
    assert "by plant" not in report  # (one plant)
    # two plants: a wins on the dynamic runs and loses on the kinematic ones, shown plant by plant
    mixed = [dict(r, plant="kinematic", final_consensus_error=0.03 - r["final_consensus_error"])
             if int(r["scenario"][1:]) % 2 else r for r in rows]
    pq.write_table(pa.Table.from_pylist(mixed, schema=SCHEMA), path)
    assert bench_main(["sweep", "report", str(path), "--out", str(tmp_path / "mixed")]) == 0
    text = (tmp_path / "mixed" / "report.md").read_text()
    assert "### Pairwise comparisons by plant" in text
    assert re.search(r"\| a \| b \| dynamic \| 19 \| [^|]+ \| 100 % \[100, 100\] \(n=19\) \|", text)
    # (the formation error, unchanged, still has a ahead on the kinematic runs)
    assert re.search(r"\| a \| b \| kinematic \| 20 \| [^|]+ \| 0 % \[0, 0\] \(n=20\) \| 100 % \[100, 100\] "
                     r"\(n=20\) \|", text)
    with pytest.raises(ValueError, match="no results"):
        build_report(SCHEMA.empty_table(), tmp_path)
    # two sweeps in one document: a section each, the second's figures under their own prefix
    other = tmp_path / "other.parquet"
    pq.write_table(pa.Table.from_pylist([dict(r, controller="c" if r["controller"] == "a" else "d") for r in rows],
                                        schema=SCHEMA), other)
    assert bench_main(["sweep", "report", str(path), str(other), "--out", str(tmp_path / "both"),
                       "--name", "results"]) == 0
    both = (tmp_path / "both" / "results.md").read_text()
    assert both.startswith("# Results\n") and both.count("\n## Sweep `") == 2 and "\n### Safety and status" in both
    assert "![pairs](results_pairs.png)" in both and "![pairs](results_other_pairs.png)" in both
    assert "| c | 40 | 39 | 1 | 0 |" in both and (tmp_path / "both" / "results_other_safety.png").is_file()


def test_win_rate_and_its_interval():
    a, b = np.arange(100.0), np.arange(100.0)[::-1]
    w = win_rate(a, b)
    assert w["n"] == 100 and w["rate"] == 0.5 and w["low"] < 0.5 < w["high"]
    assert win_rate(a, a + 1)["rate"] == 1.0 and win_rate(a, a)["rate"] == 0.5
    assert np.isnan(win_rate(np.zeros(0), np.zeros(0))["rate"])
    # a non-finite value loses to a finite one on either side, and ties with another
    x, y = np.array([np.nan, 1.0, np.inf, np.nan]), np.array([1.0, np.nan, 2.0, np.inf])
    assert win_rate(x, y)["rate"] == (0 + 1 + 0 + 0.5) / 4
    assert win_rate(y, x)["rate"] == (1 + 0 + 1 + 0.5) / 4


def test_documented_columns_match_the_schema():
    doc = (ROOT / "docs" / "sweeps.md").read_text()
    documented = re.findall(r"^\| `([a-z_0-9]+)` \|", doc, flags=re.M)
    assert documented == [name for name, _, _ in COLUMNS]


@pytest.mark.slow
def test_cli_sweep_run_and_report(ray_local, tmp_path, capsys):
    spec = tmp_path / "s.toml"
    spec.write_text('name = "cli"\ntime_limit = 60\n' + _GRID.replace("n = [2, 3]", "n = 2") +
                    '[[controllers]]\nname = "dlpc"\n')
    out = tmp_path / "out"
    assert bench_main(["sweep", "--spec", str(spec), "--out", str(out), "--quiet"]) == 0
    assert "1 run now (1 ok" in capsys.readouterr().out
    (out / "report.md").unlink()
    assert bench_main(["sweep", "report", str(out)]) == 0
    assert "Sweep `cli`" in (out / "report.md").read_text()
    assert bench_main(["sweep", "report", str(tmp_path / "nothing")]) == 2
    assert bench_main(["sweep", "--spec", str(tmp_path / "missing.toml")]) == 2


def test_grid_keys_are_the_generator_arguments() -> None:
    import inspect

    from benchmarks.sweep.spec import GRID_KEYS
    from formation_env.generator import generate_scenario

    assert set(GRID_KEYS) == set(inspect.signature(generate_scenario).parameters) - {"name"}
    spec = spec_from_toml('name = "g"\n[[grid]]\nn = 4\nobstacles = 1\nclear_by = 0.6\nduration = 20.0\n'
                          '[[controllers]]\nname = "nmpc"\n')
    (src,) = spec.scenarios()
    assert src.params_dict["clear_by"] == 0.6 and len(src.scenario.obstacles) == 1


def test_a_record_counts_the_nmpcs_waits_for_a_first_message():
    """Under a message delay the NMPC holds a robot still until it hears its neighbours: counted."""
    from benchmarks.sweep.runner import execute

    grid = _GRID.replace("n = [2, 3]", "n = 3").replace("seed = 0", "seed = 0\ndelay = [0, 2]")
    rows = [execute(task) for task in _spec('[[controllers]]\nname = "nmpc"\n', grid=grid).runs("v")]
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert sorted(r["waits"] for r in rows) == [0, 2 * 3]  # each of 3 robots, for the 2 steps of the delay
