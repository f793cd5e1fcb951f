"""Learned controllers on families: the family spec, DLPC family training (rounds, resume, Ray), checkpoints
with K slots on smaller and larger teams, and the learned controllers by path."""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from baselines.dlpc import DLPCController, load_checkpoint
from baselines.dlpc.family import CHECKPOINT, CURVE, LAST, RECORD, FamilyConfig, train_family
from benchmarks.family import evaluation_spec, training_splits
from benchmarks.policies import check_controller, make_controller
from benchmarks.sweep.spec import load_spec, spec_from_toml
from formation_env import FormationEnv, make_scenario
from formation_env.generator import generate_scenario

ROOT = Path(__file__).resolve().parents[1]

FAMILY = """
name = "tiny-family"
seeds = [0]

[training]
train_seeds = [11, 12]
test_seeds = [41]
max_neighbours = 3
obstacle_slots = 2

[training.dlpc]
rounds = 2
episodes_per_round = 2
validation = 1
test_curve = 1

[[grid]]
n = [3, 4]
graph = ["ring", "random"]
plant = ["kinematic", "dynamic"]
duration = 2.0

[[controllers]]
name = "zero"
"""


def _tiny(seeds, n=(3, 4)):
    return [generate_scenario(k, graph=g, plant=p, seed=s, duration=2.0)
            for s in seeds for k in n for g in ("ring", "random") for p in ("kinematic", "dynamic")]


# ------------------------------------------------------------------------------------------ the spec
def test_family_spec_splits_by_generator_seed():
    spec = spec_from_toml(FAMILY, "tiny.toml")
    train, test = training_splits(spec)
    assert len(train) == 2 * len(test) == 16
    assert {sc.name.rsplit("seed", 1)[1] for sc in train} == {"11", "12"}
    assert {sc.name.rsplit("seed", 1)[1] for sc in test} == {"41"}
    assert dict(spec.env) == {"max_neighbours": 3, "obstacle_slots": 2}  # the test sweep sees the trained slots
    assert spec.training.learner("dlpc") == {"rounds": 2, "episodes_per_round": 2, "validation": 1, "test_curve": 1}
    assert len(spec.runs("v")) == len(test)  # a sweep of a family spec runs its test split
    ev = evaluation_spec(spec, "dlpc", Path("out/x"))
    assert ev.labels == ["zero", "dlpc-learned", "dlpc-learned-frozen"]
    assert ("dlpc-learned", "zero") in ev.pairs and ("dlpc-learned", "dlpc-learned-frozen") in ev.pairs
    kept = spec_from_toml(ev.text, "spec.toml")  # what the test sweep's folder keeps reads back as the same sweep
    assert kept.labels == ev.labels and kept.pairs == ev.pairs and kept.controllers == ev.controllers
    assert kept.name == ev.name == "tiny-family-dlpc-test"


def test_a_development_split_by_its_own_seeds():
    """[training] dev_seeds: a third split to tune on; a family spec's sweep runs it with split = "dev"."""
    spec = spec_from_toml(FAMILY.replace("test_seeds = [41]", "test_seeds = [41]\ndev_seeds = [31]"), "tiny.toml")
    dev = [s.scenario for s in spec.scenarios("dev")]
    assert {sc.name.rsplit("seed", 1)[1] for sc in dev} == {"31"} and len(dev) == 8
    assert {s.scenario.name.rsplit("seed", 1)[1] for s in spec.scenarios()} == {"41"}  # a sweep: the test split
    assert spec.training.to_dict()["dev_seeds"] == [31]
    from benchmarks.sweep.engine import default_folder

    assert default_folder(spec) == Path("out/sweeps/tiny-family")  # the splits' sweeps keep apart
    assert default_folder(dataclasses.replace(spec, split="dev")) == Path("out/sweeps/tiny-family-dev")
    ev = evaluation_spec(spec, "dlpc", Path("out/x"), "dev")
    assert ev.name == "tiny-family-dlpc-dev" and ev.split == "dev"
    kept = spec_from_toml(ev.text, "spec.toml")  # the sweep folder's spec.toml runs the same split again
    assert kept.split == "dev" and kept.name == ev.name
    assert {s.scenario.name.rsplit("seed", 1)[1] for s in kept.scenarios()} == {"31"}
    own = spec_from_toml(FAMILY.replace("test_seeds = [41]", "test_seeds = [41]\ndev_seeds = [31]")
                         .replace("seeds = [0]", 'seeds = [0]\nsplit = "dev"'), "own.toml")
    assert own.split == "dev" and evaluation_spec(own, "dlpc", Path("out/x")).split == "dev"  # the spec's own
    assert spec_from_toml(evaluation_spec(own, "dlpc", Path("out/x"), "test").text, "t.toml").split == "test"
    with pytest.raises(ValueError, match="no development split"):
        evaluation_spec(spec_from_toml(FAMILY, "tiny.toml"), "dlpc", Path("out/x"), "dev")
    plain = spec_from_toml('name = "p"\ncases = ["case3"]\n[[controllers]]\nname = "zero"\n', "plain.toml")
    with pytest.raises(ValueError, match="needs a family spec"):
        evaluation_spec(plain, "dlpc", Path("out/x"), "dev")


@pytest.mark.parametrize("line", ['  split = "dev"', '"split" = "dev"', "split='dev'"])
def test_the_kept_spec_text_says_the_split_that_ran(line):
    """However the spec writes its own top-level split, the sweep folder's spec.toml says the one run."""
    text = FAMILY.replace("test_seeds = [41]", "test_seeds = [41]\ndev_seeds = [31]").replace(
        "seeds = [0]", f"seeds = [0]\n{line}", 1)
    spec = spec_from_toml(text, "own.toml")
    assert spec.split == "dev"
    for split in ("test", "dev"):
        kept = spec_from_toml(evaluation_spec(spec, "dlpc", Path("out/x"), split).text, "spec.toml")
        assert kept.split == split and kept.description == spec.description
    tricky = spec_from_toml(text.replace('seeds = [0]', 'description = """\nsplit = "dev" here\n"""\nseeds = [0]', 1),
                            "tricky.toml")  # a line of the description looks like the key
    with pytest.raises(ValueError, match="cannot change its top-level split"):
        evaluation_spec(tricky, "dlpc", Path("out/x"), "test")


@pytest.mark.parametrize("change, where", [
    (("test_seeds = [41]", "test_seeds = [12]"), "share the generator seed(s) [12]"),
    (("duration = 2.0", "duration = 2.0\nseed = 3"), "grid[0].seed"),
    (('name = "zero"', 'name = "zero"\n\n[env]\nmax_neighbours = 2'), "env.max_neighbours"),
    (("rounds = 2", "rounds = 2\nepochs = 3"), "unknown key(s) ['epochs']"),
    (("rounds = 2", "rounds = 0"), "FamilyConfig.rounds must be an integer >= 1, got 0"),
    (("rounds = 2", "rounds = 2\nworkers = 2"), "workers belong to [training] or the command line"),
    (("train_seeds = [11, 12]\n", ""), "training.train_seeds: is required"),
    (("seeds = [0]", 'seeds = [0]\ncases = ["case3"]'), "[[grid]] tables only"),
    (("max_neighbours = 3", "max_neighbours = 3\nlearner = 1"), "unknown key 'learner' in [training]"),
    (("test_seeds = [41]", "test_seeds = [41]\ndev_seeds = [41]"), "development and test splits share"),
    (("test_seeds = [41]", "test_seeds = [41]\ndev_seeds = [11, 31]"), "training and development splits share"),
    (("test_seeds = [41]", "test_seeds = [41]\ndev_seeds = []"), "training.dev_seeds: must be a non-empty"),
    (("seeds = [0]", 'seeds = [0]\nsplit = "dev"'), "'dev' needs [training] dev_seeds"),
    (("seeds = [0]", 'seeds = [0]\nsplit = "train"'), "split: must be 'test' or 'dev'"),
])
def test_family_spec_errors_name_the_key(change, where):
    text = FAMILY.replace(*change)
    assert text != FAMILY
    with pytest.raises(ValueError) as info:
        spec_from_toml(text, "bad.toml")
    assert str(info.value).startswith("bad.toml: ") and where in str(info.value), str(info.value)


def test_shipped_family_spec_covers_the_acceptance_family():
    spec = load_spec(ROOT / "sweeps" / "learned-family.toml")
    train, test = training_splits(spec)
    k = spec.training.max_neighbours
    assert k >= 4 and spec.training.obstacle_slots == 2
    for split in (train, test):
        assert {sc.n for sc in split} == {3, 5, 10, 20} and {sc.plant for sc in split} == {"kinematic", "dynamic"}
        assert {len(sc.obstacles) for sc in split} == {0, 1, 2}
        assert max(sc.in_degree for sc in split) <= k
    assert not set(spec.training.train_seeds) & set(spec.training.test_seeds)


# ------------------------------------------------------------------------------------------ checkpoints
def test_a_k_slot_checkpoint_serves_smaller_teams_and_refuses_larger(tmp_path):
    from baselines.dlpc import save_checkpoint
    from baselines.dlpc.config import DLPCConfig
    from baselines.dlpc.learner import TeamLearner

    cfg = DLPCConfig()
    path = save_checkpoint(tmp_path / "k3.dlpc", TeamLearner.random_weights(cfg, 3), config=cfg, max_neighbours=3,
                           scenario_family="test", training_steps=0)
    small = generate_scenario(5, graph="ring", seed=1)  # in-degree 2 < 3
    assert small.in_degree == 2
    env = FormationEnv(small)
    policy = DLPCController(small, weights=path)
    assert policy.k_model == 3 and policy.k_obs == 2
    obs, _ = env.reset(seed=0)
    act = policy.act(obs)
    assert all(np.isfinite(a).all() for a in act.values())
    big = generate_scenario(10, graph="complete", seed=1)
    with pytest.raises(ValueError, match="has 3 neighbour slots but the scenario needs 9"):
        DLPCController(big, weights=path)


# ------------------------------------------------------------------------------------------ training
def _check_folder(folder: Path, rounds: int, k: int) -> dict:
    record = json.loads((folder / RECORD).read_text())
    assert len(record["rounds"]) == rounds and (folder / CURVE).stat().st_size > 1000
    for name in (CHECKPOINT, LAST):
        doc = load_checkpoint(folder / name)
        assert doc["max_neighbours"] == k and doc["extra"]["round"] == rounds
        assert doc["config"]["online_actor"] == "riccati"  # deployed as FAMILY_DLPC
        assert doc["extra"]["split"] == record["split"] and doc["extra"]["family"]["name"] == "tiny"
    best = record["rounds"][record["best_round"] - 1]["validation"]["final_consensus_error"]
    assert best == min(r["validation"]["final_consensus_error"] for r in record["rounds"]
                       if r["validation"]["collisions"] == 0 or all(x["validation"]["collisions"]
                                                                   for x in record["rounds"]))
    assert all(math.isfinite(r["train"]["mean_consensus_error"]) for r in record["rounds"])
    assert record["throughput"]["episodes"] == rounds * record["config"]["episodes_per_round"]
    return record


def test_family_training_trains_checkpoints_and_resumes(tmp_path):
    train, test = _tiny([11, 12]), _tiny([41], n=(3,))
    cfg = FamilyConfig(max_neighbours=3, rounds=1, episodes_per_round=2, validation=1, test_curve=1)
    first = train_family(train, test, cfg, tmp_path, family={"name": "tiny"}, progress=False)
    rec1 = _check_folder(tmp_path, 1, 3)
    assert first.best_round == 1 and math.isfinite(first.riccati_validation_error)
    w1 = load_checkpoint(tmp_path / LAST)["weights"]
    more = FamilyConfig(max_neighbours=3, rounds=2, episodes_per_round=2, validation=1, test_curve=1)
    train_family(train, test, more, tmp_path, family={"name": "tiny"}, resume=True, progress=False)
    rec2 = _check_folder(tmp_path, 2, 3)
    assert rec2["rounds"][0] == rec1["rounds"][0] and rec2["riccati"] == rec1["riccati"]
    assert not np.allclose(load_checkpoint(tmp_path / LAST)["weights"]["Wa"].numpy(), w1["Wa"].numpy())
    # an uninterrupted run draws the same episodes: the resumed round is the one it would have run
    whole = train_family(train, test, more, tmp_path / "whole", family={"name": "tiny"}, progress=False)
    assert whole.record["rounds"][1]["train"]["scenarios"] == rec2["rounds"][1]["train"]["scenarios"]
    # round 1's evaluation ran in round 2's batch there, alone after the last round here: the same figures
    for key in ("validation", "test_curve"):
        assert whole.record["rounds"][0][key] == rec1["rounds"][0][key]
    assert whole.record["rounds"][1]["evaluation_episodes"] == 2 and "evaluation_wall_s" in whole.record["rounds"][1]
    np.testing.assert_allclose(load_checkpoint(tmp_path / "whole" / LAST)["weights"]["Wc"].numpy(),
                               load_checkpoint(tmp_path / LAST)["weights"]["Wc"].numpy(), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="other settings \\(episodes_per_round\\)"):
        train_family(train, test, FamilyConfig(max_neighbours=3, rounds=3, episodes_per_round=3, validation=1,
                                               test_curve=1), tmp_path, family={"name": "tiny"}, resume=True,
                     progress=False)


def test_family_training_refuses_teams_beyond_its_slots(tmp_path):
    train = _tiny([11]) + [generate_scenario(6, graph="complete", seed=3, duration=2.0)]
    with pytest.raises(ValueError, match="in-degree 5, more than the weights' 3 neighbour slots"):
        train_family(train, _tiny([41]), FamilyConfig(max_neighbours=3, validation=1), tmp_path, progress=False)
    with pytest.raises(ValueError, match="more than the 4 held out"):
        train_family(_tiny([11], n=(3,)), [], FamilyConfig(max_neighbours=3, validation=4), tmp_path,
                     progress=False)


def test_a_finished_training_resumed_for_the_development_split_only_sweeps_it(tmp_path, capsys):
    from baselines.cli import main

    spec = tmp_path / "tiny.toml"
    spec.write_text(FAMILY.replace('name = "tiny-family"', 'name = "tiny"').replace("rounds = 2", "rounds = 1"))
    out = tmp_path / "run"
    assert main(["dlpc", "--family", str(spec), "--out", str(out), "--no-eval", "--quiet"]) == 0
    assert main(["dlpc", "--family", str(spec), "--out", str(tmp_path / "x"), "--no-eval", "--split", "dev"]) == 2
    assert "does nothing with --no-eval" in capsys.readouterr().err
    # a folder trained before online_actor existed (its record lacks the field): sweeping it trains nothing
    record = json.loads((out / RECORD).read_text())
    del record["dlpc"]["online_actor"]
    (out / RECORD).write_text(json.dumps(record))
    before = json.loads((out / RECORD).read_text())
    assert main(["dlpc", "--family", str(spec), "--resume", str(out), "--split", "dev", "--quiet"]) == 2
    assert "no development split" in capsys.readouterr().err
    spec.write_text(spec.read_text().replace("test_seeds = [41]", "test_seeds = [41]\ndev_seeds = [31]"))
    assert main(["dlpc", "--family", str(spec), "--resume", str(out), "--split", "dev", "--quiet"]) == 0
    assert "development split (24 runs)" in capsys.readouterr().out
    assert json.loads((out / RECORD).read_text())["rounds"] == before["rounds"]  # nothing trained again
    assert not (out / "test").exists() and (out / "dev" / "report.md").is_file()
    from benchmarks.sweep.store import latest, read_results

    rows = latest(read_results(out / "dev")).to_pylist()
    assert {r["scenario"].rsplit("seed", 1)[1] for r in rows} == {"31"} and len(rows) == 24
    assert main(["dlpc", "--scenario", "case3", "--split", "dev"]) == 2  # (a family option)
    spec.write_text(spec.read_text().replace("rounds = 1", "rounds = 2"))  # more rounds: the settings must match
    assert main(["dlpc", "--family", str(spec), "--resume", str(out), "--no-eval", "--quiet"]) == 2
    assert "other DLPC hyperparameters (online_actor)" in capsys.readouterr().err


@pytest.mark.slow
def test_family_training_on_two_ray_workers_then_the_test_sweep(tmp_path):
    """The whole command: train on local Ray (2 workers), resume, sweep the test split with dlpc:DIR."""
    from baselines.cli import main

    spec = tmp_path / "tiny.toml"
    spec.write_text(FAMILY.replace('name = "tiny-family"', 'name = "tiny"'))
    out = tmp_path / "run"
    assert main(["dlpc", "--family", str(spec), "--workers", "2", "--out", str(out), "--no-eval", "--quiet"]) == 0
    _check_folder(out, 2, 3)
    spec.write_text(spec.read_text().replace("rounds = 2", "rounds = 3"))
    assert main(["dlpc", "--family", str(spec), "--workers", "2", "--resume", str(out), "--quiet"]) == 0
    record = _check_folder(out, 3, 3)
    assert record["throughput"]["workers"] == 2
    from benchmarks.sweep.store import latest, read_results

    rows = latest(read_results(out / "test")).to_pylist()
    assert {r["controller"] for r in rows} == {"zero", "dlpc-learned", "dlpc-learned-frozen"}
    assert all(r["status"] == "ok" for r in rows) and len(rows) == 3 * 8
    assert (out / "test" / "report.md").is_file()


# ------------------------------------------------------------------------------------------ by path
def test_learned_controllers_by_path_and_folder(tmp_path):
    from baselines.dlpc import PRETRAINED_CASE3

    folder = tmp_path / "run"
    folder.mkdir()
    (folder / CHECKPOINT).write_bytes(Path(PRETRAINED_CASE3).read_bytes())
    env = FormationEnv("case3")
    for name in (f"dlpc:{PRETRAINED_CASE3}", f"dlpc:{folder}"):
        check_controller(name)
        policy, params = make_controller(name, env.scenario, "dynamic", env)
        assert policy.checkpoint is not None and policy.k_model == 1
    with pytest.raises(ValueError, match="has no checkpoint.dlpc"):
        make_controller(f"dlpc:{tmp_path}", env.scenario, "dynamic", env)
    zero, params = make_controller("zero", env.scenario, "dynamic", env)
    obs, _ = env.reset(seed=0)
    assert params == {} and all(not a.any() for a in zero(obs).values())
    with pytest.raises(ValueError, match="takes no options"):
        check_controller("zero", {"gain": 1})


def test_compare_runs_a_learned_folder(tmp_path):
    from baselines.dlpc import PRETRAINED_CASE3
    from benchmarks.compare import closed_loop

    (tmp_path / CHECKPOINT).write_bytes(Path(PRETRAINED_CASE3).read_bytes())
    sc = make_scenario("case3")
    result = closed_loop(f"dlpc:{tmp_path}", sc, sc.plant, 0, max_cycles=10, env_options={"obstacle_slots": 3})
    assert result.record["parameters"]["weights"].endswith(CHECKPOINT) and result.metrics["steps"] == 10


def test_the_shipped_general_checkpoint_serves_the_family():
    import json

    from baselines.dlpc import PRETRAINED_FAMILY

    doc = load_checkpoint(PRETRAINED_FAMILY)
    assert doc["max_neighbours"] >= 4 and doc["extra"]["family"]["name"] == "learned-family"
    text = json.dumps(doc["extra"], default=str)
    assert "/tmp" not in text and "/home" not in text and "/work" not in text  # no machine paths in metadata
    spec = spec_from_toml(doc["extra"]["family"]["text"], "from the checkpoint")
    assert spec.training.train_seeds == load_spec(ROOT / "sweeps" / "learned-family.toml").training.train_seeds
    team = generate_scenario(20, graph="random", seed=401, plant="kinematic", duration=1.0)
    env = FormationEnv(team)
    for name in ("dlpc-family", "dlpc-family-frozen"):
        policy, params = make_controller(name, team, team.plant, env)
        assert params["weights"] == "pretrained family" and policy.online == (name == "dlpc-family")
        assert policy.actor_start == ("riccati" if policy.online else "checkpoint")  # the family deployment
        obs, _ = env.reset(seed=0)
        assert all(np.isfinite(a).all() for a in policy.act(obs).values())
    dense = generate_scenario(12, graph="complete", seed=1, duration=1.0)
    with pytest.raises(ValueError, match="neighbour slots but the scenario needs 11"):
        make_controller("dlpc-family", dense, dense.plant, FormationEnv(dense))


def test_family_throughput_times_the_same_rounds(tmp_path):
    from benchmarks.cli import main as bench_main

    spec = tmp_path / "tiny.toml"
    spec.write_text(FAMILY)
    assert bench_main(["family-throughput", "--spec", str(spec), "--workers", "1", "--rounds", "1",
                       "--episodes-per-round", "2", "--repeats", "1", "--out", str(tmp_path), "--quiet"]) == 0
    doc = json.loads((tmp_path / "family-throughput.json").read_text())
    assert doc["rounds"] == 1 and doc["episodes_per_round"] == 2 and doc["speedup"] == 1.0
    (r,) = doc["results"]
    # the timed round's batch evaluates the warm-up round's weights, and its own run alone after it (2 teams each)
    assert r["workers"] == 1 and r["episodes"] == 2 and r["evaluation_episodes"] == 4
    assert r["episodes_per_minute"] == pytest.approx(120 / r["wall_s"])
    assert r["all_episodes_per_minute"] == pytest.approx(3 * r["episodes_per_minute"])
    assert doc["repeats"] == 1 and r["repeats_wall_s"] == [r["wall_s"]]
    c = doc["ceiling"]  # (one process against itself)
    assert c["processes"] == 1 and c["one_s"] > 0 and c["ceiling"] == pytest.approx(c["one_s"] / c["all_s"])
    assert not list(tmp_path.glob(".family-*"))  # the training folders are temporary


@pytest.mark.slow
def test_ppo_family_command_trains_and_sweeps_the_test_split(tmp_path, capsys):
    """formation-train ppo --family: one policy per plant, then the test sweep with ppo:DIR beside the zero action."""
    from baselines.cli import main
    from benchmarks.sweep.store import latest, read_results

    ppo = ('[training.ppo]\ntimesteps = 448\nlanes = 3\nn_steps = 32\nn_minibatches = 2\nn_epochs = 2\n'
           'eval_every = 200\nvalidation = 1\ntest_curve = 1\n')
    spec = tmp_path / "tiny.toml"
    spec.write_text(FAMILY.replace("[[grid]]", ppo + "\n[[grid]]", 1))
    out = tmp_path / "ppo"
    assert main(["ppo", "--family", str(spec), "--out", str(out), "--quiet"]) == 0
    assert "PPO on family tiny" in capsys.readouterr().out
    for plant in ("kinematic", "dynamic"):
        assert (out / plant / "best_model.zip").is_file()
    rows = latest(read_results(out / "test")).to_pylist()
    assert {r["controller"] for r in rows} == {"zero", "ppo-learned"}
    assert [r["message"] for r in rows if r["status"] != "ok"] == []


def test_parallel_rounds_against_the_serial_loop_on_the_same_episodes(tmp_path):
    from benchmarks.cli import main as bench_main

    spec = tmp_path / "tiny.toml"
    spec.write_text(FAMILY)
    assert bench_main(["family-combination", "--spec", str(spec), "--episodes", "4", "--workers", "1",
                       "--out", str(tmp_path), "--quiet"]) == 0
    doc = json.loads((tmp_path / "family-combination.json").read_text())
    assert doc["sum"]["episodes"] == doc["mean"]["episodes"] == doc["serial"]["episodes"] == 4
    assert (doc["sum"]["rounds"], doc["mean"]["rounds"], doc["serial"]["rounds"]) == (2, 2, 4)
    assert (doc["sum"]["combine"], doc["mean"]["combine"]) == ("sum", "mean")
    for key in ("validation", "test_curve"):
        for label in ("sum", "mean"):
            for metric in ("final", "mean"):
                c = doc["against_serial"][label][key][metric]
                a = np.array(doc[label][key][f"per_scenario_{metric}"])
                b = np.array(doc["serial"][key][f"per_scenario_{metric}"])
                assert c["teams"] == a.size and c["relative_difference"] == pytest.approx(np.mean((a - b) / b))
                assert c["low"] <= c["relative_difference"] <= c["high"]
        assert math.isfinite(doc["sum"][key]["final_consensus_error"])


def test_combine_updates_sums_the_matrices_and_averages_the_biases():
    from baselines.dlpc.family import combine_updates

    start = {"Wa": np.zeros((2, 3)), "ba": np.ones(2)}
    ends = [{"Wa": np.full((2, 3), 1.0), "ba": np.full(2, 2.0)}, {"Wa": np.full((2, 3), 3.0), "ba": np.full(2, 4.0)}]
    out = combine_updates(start, ends, "sum")
    np.testing.assert_allclose(out["Wa"], 4.0)  # 0 + (1 − 0) + (3 − 0)
    np.testing.assert_allclose(out["ba"], 3.0)  # the mean of the ends
    np.testing.assert_allclose(combine_updates(start, ends, "mean")["Wa"], 2.0)
    np.testing.assert_allclose(combine_updates(None, ends, "sum")["Wa"], 2.0)  # the Riccati start: the mean
    np.testing.assert_allclose(combine_updates(start, ends[:1], "sum")["Wa"], 1.0)  # E = 1: the serial loop
    with pytest.raises(ValueError, match="rule must be one of"):  # (the validation helper's wording)
        combine_updates(start, ends, "median")
    with pytest.raises(ValueError, match="FamilyConfig.combine"):
        FamilyConfig(combine="median")


def test_an_evaluation_left_pending_is_run_on_resume(tmp_path):
    """Interrupted after a round was written but before its evaluation ran: the resumed run evaluates it."""
    train, test = _tiny([11, 12]), _tiny([41], n=(3,))
    cfg = FamilyConfig(max_neighbours=3, rounds=1, episodes_per_round=1, validation=1, test_curve=1)
    done = train_family(train, test, cfg, tmp_path, progress=False).record
    record = json.loads((tmp_path / RECORD).read_text())
    entry = record["rounds"][0]
    entry.update(validation={}, test_curve={}, pending=True)
    del entry["evaluation_wall_s"]
    record["best_round"] = None
    (tmp_path / RECORD).write_text(json.dumps(record))
    again = train_family(train, test, cfg, tmp_path, resume=True, progress=False).record
    assert again["best_round"] == 1 and "pending" not in again["rounds"][0]
    assert again["rounds"][0]["validation"] == done["rounds"][0]["validation"]
    # the common case: round 1 pending, resumed for more rounds, so its evaluation runs in round 2's batch
    (tmp_path / RECORD).write_text(json.dumps(record))
    two = FamilyConfig(max_neighbours=3, rounds=2, episodes_per_round=1, validation=1, test_curve=1)
    resumed = train_family(train, test, two, tmp_path, resume=True, progress=False).record
    whole = train_family(train, test, two, tmp_path / "whole", progress=False).record
    assert resumed["rounds"][1]["evaluation_episodes"] == 2
    for r in (0, 1):
        for key in ("validation", "test_curve"):
            assert resumed["rounds"][r][key] == whole["rounds"][r][key]
    assert resumed["best_round"] == whole["best_round"]


def test_resume_refuses_a_last_checkpoint_ahead_of_the_record(tmp_path):
    train, test = _tiny([11, 12]), _tiny([41], n=(3,))
    cfg = FamilyConfig(max_neighbours=3, rounds=2, episodes_per_round=1, validation=1, test_curve=1)
    train_family(train, test, cfg, tmp_path, progress=False)
    record = json.loads((tmp_path / RECORD).read_text())
    record["rounds"] = record["rounds"][:1]  # as if interrupted after last.dlpc of round 2 was written
    (tmp_path / RECORD).write_text(json.dumps(record))
    with pytest.raises(ValueError, match="holds round 2 but training.json records 1"):
        train_family(train, test, cfg, tmp_path, resume=True, progress=False)


def test_evaluations_every_k_rounds_choose_among_the_evaluated(tmp_path):
    train, test = _tiny([11, 12]), _tiny([41], n=(3,))
    cfg = FamilyConfig(max_neighbours=3, rounds=3, episodes_per_round=1, validation=1, test_curve=1,
                       evaluate_every=2)
    result = train_family(train, test, cfg, tmp_path, progress=False)
    evaluated = [bool(r["validation"]) for r in result.record["rounds"]]
    assert evaluated == [False, True, True] and result.best_round in (2, 3)


def test_parallel_ceiling_runs_the_same_episodes_in_each_process():
    from baselines.dlpc.family import EpisodeJob
    from benchmarks.family import parallel_ceiling

    jobs = [EpisodeJob(sc, None, {}, 3, 2, 0) for sc in _tiny([11], n=(3,))[:2]]
    c = parallel_ceiling(jobs, 2)
    assert c["processes"] == 2 and c["one_s"] > 0 and c["all_s"] > 0
    assert c["ceiling"] == pytest.approx(2 * c["one_s"] / c["all_s"])


def test_the_checkpoint_rank_prefers_beating_the_baseline_on_more_teams_to_a_lower_mean():
    from baselines.selection import selection_rank

    def ev(finals, collisions=0):
        return {"final_consensus_error": float(np.mean(finals)), "collisions": collisions,
                "per_scenario_final": list(finals)}

    base = ev([0.01, 0.02, 0.50])
    broad = ev([0.009, 0.019, 0.49])  # below the baseline on every team
    big_win = ev([0.011, 0.021, 0.10])  # a far lower mean, from the largest team alone
    assert selection_rank(broad, base) < selection_rank(big_win, base)
    assert selection_rank(big_win) < selection_rank(broad)  # without a baseline: the mean decides
    assert selection_rank(ev([0.001] * 3, collisions=1), base) > selection_rank(big_win, base)
    with pytest.raises(ValueError, match="scenarios"):
        selection_rank(ev([0.01, 0.02]), base)
