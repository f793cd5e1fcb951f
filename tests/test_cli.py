"""The command-line entry points."""

import json
import subprocess
import sys

import pytest

from baselines.cli import main as train_main
from benchmarks.cli import main as bench_main


def test_throughput_writes_json(tmp_path, capsys):
    assert bench_main(["throughput", "--robots", "2,5", "--seconds", "0.05", "--quiet", "--out", str(tmp_path)]) == 0
    records = json.loads((tmp_path / "throughput.json").read_text())
    assert [r["robots"] for r in records] == [2, 5]
    for r in records:
        assert r["plant"] == "dynamic" and r["steps_per_s"] > 0
        assert abs(r["robot_steps_per_s"] - r["robots"] * r["steps_per_s"]) < 1e-6 * r["robot_steps_per_s"]
    out = capsys.readouterr().out
    assert "env steps/s" in out and "throughput.json" in out


def test_bad_arguments_exit_nonzero_without_traceback():
    proc = subprocess.run([sys.executable, "-m", "benchmarks.cli", "throughput", "--robots", "three"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "--robots" in proc.stderr


def test_train_dlpc_requires_a_scenario(capsys):
    assert train_main(["dlpc"]) == 2
    assert "--scenario" in capsys.readouterr().err


@pytest.mark.slow
def test_reproduce_case3_writes_json_and_figures(tmp_path, capsys):
    assert bench_main(["reproduce", "--cases", "3", "--quiet", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "reproduce.json").read_text())
    assert doc["profile"] == "seed" and doc["solver"] == "ipopt" and list(doc["cases"]) == ["3"]
    rec = doc["cases"]["3"]
    for key in ("iae", "published", "min_obstacle_distance", "d_safe", "solver_failures", "solve_ms", "wall_s"):
        assert key in rec
    for robot in ("robot_0", "robot_1"):
        for axis in ("x", "y"):
            assert abs(rec["iae"][robot][axis] - rec["published"][robot][axis]) <= 0.002
    assert rec["min_obstacle_distance"] >= rec["d_safe"] - 1e-3 and rec["solver_failures"] == 0
    assert rec["solve_ms"]["p95"] >= rec["solve_ms"]["median"] > 0
    for name in ("case3_trajectories.png", "case3_errors.png"):
        assert (tmp_path / name).stat().st_size > 1000
    assert "within ±0.002" in capsys.readouterr().out


def test_reproduce_rejects_unknown_cases(capsys):
    assert bench_main(["reproduce", "--cases", "4", "--out", "/tmp/unused"]) == 2
    assert "unknown case" in capsys.readouterr().err


@pytest.mark.slow
def test_reproduce_timing_compares_all_configurations(tmp_path, capsys):
    assert bench_main(["reproduce", "--cases", "3", "--quiet", "--no-figures", "--timing", "--out", str(tmp_path)]) == 0
    timing = json.loads((tmp_path / "timing.json").read_text())
    assert [(c["profile"], c["solver"]) for c in timing["configs"]] == [
        ("seed", "ipopt"), ("seed", "sqp"), ("corrected", "ipopt"), ("corrected", "sqp")]
    medians = {(c["profile"], c["solver"]): c["cases"]["3"]["median"] for c in timing["configs"]}
    for c in timing["configs"]:
        assert 0 < c["cases"]["3"]["median"] <= c["cases"]["3"]["p95"] < 1e4, c  # ms per robot-step
    base, sqp = medians["seed", "ipopt"], medians["corrected", "sqp"]
    assert timing["speedup"]["3"] == pytest.approx(base / sqp, rel=1e-12)
    # case 3 has no tracking layer: the RK4 baseline is the same run as seed+ipopt, the same speed-up
    assert timing["seed_ipopt_rk4"]["same_run"] == ["3"] and timing["tracking_layer"] == {"3": False}
    assert timing["seed_ipopt_rk4"]["cases"]["3"] == timing["configs"][0]["cases"]["3"]
    assert timing["speedup_vs_rk4"]["3"] == pytest.approx(base / sqp, rel=1e-12)
    assert not list(tmp_path.glob("*.png"))
    out = capsys.readouterr().out
    assert f"speed-up corrected+sqp vs seed+ipopt (CVODES inside the tracking NLP, as published): case 3 " \
           f"{base / sqp:.1f}×" in out


def test_no_arguments_run_the_case3_comparison(monkeypatch):
    import benchmarks.cli as cli

    seen = {}

    def fake_compare(args):
        seen.update(vars(args))
        return 0

    monkeypatch.setattr(cli, "_compare", fake_compare)
    assert cli.main([]) == 0
    assert seen["command"] == "compare" and seen["scenario"] == "case3"
    assert seen["controllers"] is None  # resolved per scenario:
    from benchmarks.compare import default_controllers

    assert default_controllers("case3") == "nmpc,nmpc-seed,dlpc,dlpc-pretrained"
    assert default_controllers("case1.1") == "nmpc,nmpc-seed,dlpc"


@pytest.mark.parametrize("argv, option", [
    (["compare", "--seed", "-1"], "--seed"),
    (["run", "--seed", "-1"], "--seed"),
    (["throughput", "--seed", "-3"], "--seed"),
    (["throughput", "--seconds", "-1"], "--seconds"),
    (["throughput", "--seconds", "nan"], "--seconds"),
    (["compare", "--max-cycles", "0"], "--max-cycles"),
    (["scale", "--steps", "0"], "--steps"),
    (["scale", "--threads", "-2"], "--threads"),
])
def test_bad_options_are_refused_naming_the_option(argv, option, capsys):
    with pytest.raises(SystemExit) as exc:
        bench_main(argv)
    assert exc.value.code == 2
    assert option in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["run", "--controller", "nmpc,dlpc"], "run takes one controller, got 2"),
    (["compare", "--controllers", "ppo:"], "ppo: needs a path"),
    (["compare", "--controllers", "ppo:/nonexistent/model"], "no PPO model at /nonexistent/model"),
])
def test_bad_controllers_are_refused_with_a_message(argv, message, capsys):
    assert bench_main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_options_without_a_sub_command_go_to_compare(monkeypatch, tmp_path):
    seen = {}

    def fake_compare(args):
        seen.update(vars(args))
        return 0

    monkeypatch.setattr("benchmarks.cli._compare", fake_compare)
    assert bench_main(["--out", str(tmp_path), "--max-cycles", "3"]) == 0
    assert seen["command"] == "compare" and seen["out"] == tmp_path and seen["max_cycles"] == 3
    assert seen["scenario"] == "case3"


def test_throughput_contention_measures_three_settings(tmp_path, capsys):
    argv = ["throughput", "--robots", "3", "--seconds", "0.05", "--contention", "--quiet", "--out", str(tmp_path)]
    assert bench_main(argv) == 0
    records = json.loads((tmp_path / "throughput.json").read_text())
    assert [(r["setting"], r["busy_core"], r["threads"]) for r in records] == \
        [("1 thread", False, 1), ("default", False, 1), ("default, busy core", True, 1)]
    assert "with a busy core" in capsys.readouterr().out
