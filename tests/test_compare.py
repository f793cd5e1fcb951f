"""`formation-bench compare` and `run` on a shortened scenario."""

import json
import subprocess
import sys

import numpy as np
import pytest

from benchmarks.cli import main as bench_main
from benchmarks.reproduce import PUBLISHED_DLPC_CASE3

_KEYS = {"iae", "mean_consensus_error", "compute_us_per_robot_step", "min_obstacle_distance", "d_safe",
         "min_inter_robot_distance", "collisions", "failures", "parameters"}


@pytest.mark.slow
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
    assert doc["published"]["dlpc"]["robot_0"] == dict(zip("xy", PUBLISHED_DLPC_CASE3["robot_0"]))
    csv_lines = (tmp_path / "compare.csv").read_text().strip().splitlines()
    assert len(csv_lines) == 3 and csv_lines[0].startswith("controller,iae_robot_0_x")
    report = (tmp_path / "report.md").read_text()
    assert "| nmpc |" in report and "trajectories.png" in report
    for name in ("trajectories.png", "errors.png"):
        assert (tmp_path / name).stat().st_size > 1000
    assert "nmpc (published)" in capsys.readouterr().out


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_no_consensus_runs_the_env_without_a_graph_too():
    import formation_env
    from benchmarks.compare import closed_loop
    from benchmarks.policies import env_scenario

    sc = formation_env.make_scenario("case1.2")
    twin = env_scenario("nmpc-noconsensus", sc)
    assert not twin.A.any() and (twin.b == 1).all() and (twin.metric_A_sparse != sc.A_sparse).nnz == 0
    result = closed_loop("nmpc-noconsensus", sc, "dynamic", 0, max_cycles=30)
    moved = np.linalg.norm(result.log.poses[-1, :, :2] - result.log.poses[0, :, :2], axis=1)
    assert (moved > 0.1).all(), moved  # robots 1 and 2 (b_i = 0 in case 1.2) hear the leader too
    assert result.log.scenario is sc  # the metrics are taken on the family's scenario


def test_controllers_by_path_and_factory_and_their_options():
    import formation_env
    from baselines.dlpc import PRETRAINED_CASE3
    from benchmarks.compare import closed_loop
    from benchmarks.policies import check_controller

    sc = formation_env.make_scenario("case3")
    result = closed_loop(f"dlpc:{PRETRAINED_CASE3}", sc, "kinematic", 0, max_cycles=5, options={"online": False})
    assert result.record["parameters"]["online"] is False and result.metrics["steps"] == 5
    result = closed_loop("py:sweep_faults:zero", sc, "kinematic", 0, max_cycles=3)
    assert np.allclose(result.log.actions, 0.0)
    result = closed_loop("nmpc", sc, "kinematic", 0, max_cycles=3, options={"formation": {"S_e": 50.0}})
    assert result.record["parameters"]["formation"] == {"S_e": 50.0}
    for name, options, message in [("nmpc", {"cbff": "horizon"}, "cbff"), ("nmpc", {"formation": {"S_x": 1}}, "S_x"),
                                   ("dlpc", {"alpha": 1.0}, "alpha"), ("dlpc", {"backend": "gpu"}, "backend"),
                                   ("ppo:m.zip", {"greedy": True}, "greedy"), ("mpc", {}, "unknown controller"),
                                   ("py:nowhere:f", {}, "cannot import"), ("ppo:", {}, "needs a path")]:
        with pytest.raises(ValueError, match=message):
            check_controller(name, options)
