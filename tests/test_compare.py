"""`formation-bench compare` and `run` on a shortened scenario."""

import json
import subprocess
import sys

from benchmarks.cli import main as bench_main

_KEYS = {"iae", "mean_consensus_error", "compute_us_per_robot_step", "min_obstacle_distance", "d_safe",
         "min_inter_robot_distance", "collisions", "failures", "parameters"}


def test_compare_writes_schema_report_and_figures(tmp_path, capsys):
    args = ["compare", "--scenario", "case3", "--controllers", "nmpc,dlpc-frozen", "--max-cycles", "20",
            "--quiet", "--out", str(tmp_path)]
    assert bench_main(args) == 0
    doc = json.loads((tmp_path / "compare.json").read_text())
    assert {k: doc[k] for k in ("scenario", "plant", "seed", "dt", "steps")} == \
        {"scenario": "case3", "plant": "kinematic", "seed": 0, "dt": 0.05, "steps": 20}
    assert list(doc["controllers"]) == ["nmpc", "dlpc-frozen"]
    for rec in doc["controllers"].values():
        assert set(rec) == _KEYS
        assert set(rec["iae"]) == {"robot_0", "robot_1"} and set(rec["iae"]["robot_0"]) == {"x", "y"}
        assert rec["compute_us_per_robot_step"]["p95"] >= rec["compute_us_per_robot_step"]["median"] > 0
        assert rec["min_obstacle_distance"] >= rec["d_safe"] - 1e-3 and rec["collisions"] == 0
    assert doc["published"]["dlpc"]["robot_0"] == {"x": 0.067, "y": 0.092}
    csv_lines = (tmp_path / "compare.csv").read_text().strip().splitlines()
    assert len(csv_lines) == 3 and csv_lines[0].startswith("controller,iae_robot_0_x")
    report = (tmp_path / "report.md").read_text()
    assert "| nmpc |" in report and "trajectories.png" in report
    for name in ("trajectories.png", "errors.png"):
        assert (tmp_path / name).stat().st_size > 1000
    assert "nmpc (published)" in capsys.readouterr().out


def test_run_writes_json_figures_and_gif(tmp_path):
    args = ["run", "--scenario", "case3", "--controller", "nmpc", "--max-cycles", "10", "--gif", "--quiet",
            "--out", str(tmp_path)]
    assert bench_main(args) == 0
    doc = json.loads((tmp_path / "run.json").read_text())
    assert doc["controller"] == "nmpc" and doc["steps"] == 10 and _KEYS <= set(doc)
    for name in ("trajectories.png", "errors.png", "run.gif"):
        assert (tmp_path / name).stat().st_size > 1000


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "benchmarks.cli", *args], capture_output=True, text=True)


def test_bad_arguments_end_with_one_line(tmp_path):
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("name = 'x'\n[graph\n")
    cases = [
        (["compare", "--controllers", "nmpc,mpc2"], "unknown controller 'mpc2'"),
        (["compare", "--scenario", "case9"], "unknown scenario 'case9'"),
        (["run", "--controller", "ppo:/nonexistent/model.zip"], "no PPO model"),
        (["compare", "--scenario", str(bad_toml)], "bad.toml"),
    ]
    for args, message in cases:
        proc = _cli(*args, "--out", str(tmp_path / "o"))
        assert proc.returncode == 2, (args, proc.stderr)
        assert "Traceback" not in proc.stderr and message in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1


def test_scale_with_both_controllers_writes_each_json_and_the_plot(tmp_path):
    args = ["scale", "--controller", "nmpc,dlpc", "--robots", "3,6", "--nmpc-robots", "3", "--steps", "2", "--quiet",
            "--out", str(tmp_path)]
    assert bench_main(args) == 0
    for name, sizes in (("nmpc", [3]), ("dlpc", [3, 6])):
        doc = json.loads((tmp_path / f"scale_{name}.json").read_text())
        assert doc["controller"] == name and [r["robots"] for r in doc["results"]] == sizes
        for r in doc["results"]:
            assert r["us_per_robot_step"]["p95"] >= r["us_per_robot_step"]["median"] > 0
            assert r["peak_rss_mb"] > 0 and r["mean_consensus_error"] >= 0
    assert (tmp_path / "scale.png").stat().st_size > 1000
    assert bench_main(["scale", "--controller", "mpc", "--robots", "3", "--out", str(tmp_path)]) == 2
