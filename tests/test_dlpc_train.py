"""``formation-train dlpc``: a tiny training run, resume, and one-line errors."""

from __future__ import annotations

import subprocess
import sys

import pytest

from baselines.cli import main as train_main
from baselines.dlpc import PRETRAINED_CASE3, DLPCController, load_checkpoint
from formation_env import make_scenario
from formation_env.scenario_io import save_scenario


@pytest.mark.slow
def test_tiny_training_run_and_resume(tmp_path, capsys):
    scen = tmp_path / "short.toml"
    save_scenario(make_scenario("case3").with_(duration=0.5, name="case3"), scen)
    out = tmp_path / "w.dlpc"
    assert train_main(["dlpc", "--scenario", str(scen), "--episodes", "2", "--seed", "3", "--out", str(out),
                       "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "wrote" in text and "Γ_c max" in text
    doc = load_checkpoint(out)
    assert doc["episodes"] == 2 and doc["training_steps"] == 20 and doc["scenario_family"] == "case3"
    assert doc["config"]["seed"] == 3
    # the checkpoint holds the best evaluated weights: the initial ones and one per episode
    evals = doc["extra"]["evaluations"]
    assert [e["episode"] for e in evals] == [0, 1, 2]
    clean = [e for e in evals if e["clean"]] or evals
    best = min(clean, key=lambda e: e["mean_consensus_error"])
    assert doc["extra"]["best_episode"] == best["episode"]
    assert "best evaluation" in text
    assert train_main(["dlpc", "--scenario", str(scen), "--episodes", "1", "--resume", str(out), "--out",
                       str(out), "--quiet"]) == 0
    doc2 = load_checkpoint(out)
    assert doc2["episodes"] == 3 and doc2["training_steps"] == 30
    DLPCController(str(scen), weights=out)


@pytest.mark.slow
def test_cli_errors_are_one_line(tmp_path):
    bad = tmp_path / "bad.dlpc"
    bad.write_bytes(b"nope")
    for args in (["dlpc", "--scenario", "nope"], ["dlpc", "--scenario", "case3", "--episodes", "0"],
                 ["dlpc", "--scenario", "case3", "--resume", str(bad)]):
        proc = subprocess.run([sys.executable, "-m", "baselines.cli", *args, "--out", str(tmp_path / "o.dlpc")],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, args
        assert "Traceback" not in proc.stderr
        last = proc.stderr.strip().splitlines()[-1]
        assert last.startswith("formation-train: error: ")


def test_pretrained_case3_ships_and_loads():
    assert PRETRAINED_CASE3.is_file()
    doc = load_checkpoint(PRETRAINED_CASE3)
    assert doc["scenario_family"] == "case3" and doc["training_steps"] > 0
    assert PRETRAINED_CASE3.stat().st_size < 100_000
    # it is a training result: better than the initial weights, re-evaluated here (not read back)
    from baselines.dlpc import DLPCConfig
    from baselines.dlpc.train import evaluate_weights

    assert doc["extra"]["best_episode"] > 0
    cfg = DLPCConfig.from_dict(doc["config"])
    trained = evaluate_weights("case3", doc["weights"], cfg, None)
    initial = evaluate_weights("case3", DLPCController("case3", config=cfg).shared_weights(), cfg, None)
    assert trained["clean"] and trained["mean_consensus_error"] < 0.8 * initial["mean_consensus_error"]
    best = [e for e in doc["extra"]["evaluations"] if e["episode"] == doc["extra"]["best_episode"]][0]
    assert trained["mean_consensus_error"] == pytest.approx(best["mean_consensus_error"], rel=1e-6)
    DLPCController("case3", weights=PRETRAINED_CASE3, online=False)


@pytest.mark.slow
def test_scale_benchmark_writes_json(tmp_path, capsys):
    import json

    from benchmarks.cli import main as bench_main

    assert bench_main(["scale", "--controller", "dlpc", "--robots", "4,8", "--steps", "2", "--quiet",
                       "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "scale.json").read_text())
    assert doc["controller"] == "dlpc" and [r["robots"] for r in doc["results"]] == [4, 8]
    for r in doc["results"]:
        us = r["us_per_robot_step"]
        assert us["median"] > 0 and us["p95"] >= us["median"]
        assert r["peak_rss_mb"] > 0
    assert "µs/robot/step" in capsys.readouterr().out
    assert doc["backend"] == "native" and doc["threads"] >= 1
    # the torch learner on the same teams: same closed loop (same mean error), its backend recorded
    assert bench_main(["scale", "--controller", "dlpc", "--robots", "4,8", "--steps", "2", "--quiet",
                       "--backend", "torch", "--threads", "1", "--out", str(tmp_path / "torch")]) == 0
    ref = json.loads((tmp_path / "torch" / "scale.json").read_text())
    assert ref["backend"] == "torch" and ref["threads"] == 1
    for a, b in zip(doc["results"], ref["results"]):
        assert a["mean_consensus_error"] == pytest.approx(b["mean_consensus_error"], rel=1e-9)
