"""The command-line entry points."""

import json
import subprocess
import sys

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


def test_train_has_no_trainer_yet(capsys):
    assert train_main(["dlpc"]) == 2
    assert "not available yet" in capsys.readouterr().err
