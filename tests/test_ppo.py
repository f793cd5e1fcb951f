"""The PPO baseline: training through the CLI, the saved files, the policy wrapper, bad input."""

import dataclasses
import json
import subprocess
import sys
import tempfile
import zipfile

import numpy as np
import pytest

import formation_env
from baselines.cli import main as train_main
from baselines.ppo import PPOConfig, PPOPolicy, _is_better, evaluate, make_env, zero_action_policy

TINY = ["--timesteps", "1024", "--envs", "2", "--eval-every", "512", "--eval-episodes", "2", "--quiet"]
CASE3_OBS = 55  # 10 own + 9 leader + 1 neighbour slot · 8 + 2 obstacle slots · 4 + 4 nearby slots · 5


def _train(out, *extra):
    return train_main(["ppo", "--scenario", "case3", *TINY, "--out", str(out), *extra])


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One tiny training run through the CLI; the output directory's parents do not exist yet."""
    out = tmp_path_factory.mktemp("ppo") / "nested" / "run"
    scratch = out.parent.parent / "tmp"  # the temporary directory during training
    scratch.mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tempfile, "tempdir", str(scratch))
        mp.delenv("SB3_LOGDIR", raising=False)
        assert _train(out) == 0
    return out


def test_training_leaves_no_log_folders_behind(run):
    """SB3 with ``verbose=0`` still creates an empty log folder (``SB3-<date>``) in the temporary
    directory per learn(); torch's own compile cache folder may appear there too (the first model of a
    process creates it) and is not ours to remove."""
    assert [p.name for p in (run.parent.parent / "tmp").iterdir() if p.name.startswith("SB3")] == []


def _record(out):
    return json.loads((out / "evaluations.json").read_text())


def _numbers(record):
    """The evaluations without their wall times (which depend on the machine's load)."""
    return [{k: v for k, v in e.items() if k != "wall_time_s"} for e in record["evaluations"]]


# ------------------------------------------------------------------------------------------- training
@pytest.mark.slow
def test_smoke_run_writes_models_log_and_curve(run):
    for name in ("best_model.zip", "last_model.zip"):
        assert zipfile.is_zipfile(run / name)
    png = (run / "learning_curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) < 150_000
    assert not list(run.glob(".*")), "temporary files of the atomic writes were left behind"
    record = _record(run)
    assert record["finished"] is True
    assert record["config"]["rollout_size"] == 256 * 2 * 2 and record["config"]["eval_seeds"] == [1000, 1001]
    # evaluations at t = 0 (the initial policy) and after the single 1,024-step rollout
    assert [e["timesteps"] for e in record["evaluations"]] == [0, 1024]
    for e in [*record["evaluations"], record["zero_action"]]:
        assert [ep["seed"] for ep in e["episodes"]] == [1000, 1001]
        assert np.isfinite(e["mean_consensus_error"]) and e["mean_consensus_error"] > 0
        assert set(e["iae"]) == {"robot_0", "robot_1"}
        assert e["iae_total"] == pytest.approx(sum(v["x"] + v["y"] for v in e["iae"].values()))
    # the zero-action reference: the leader drives off at 1 m/s for 9 s, so the error grows to ~9 m
    assert 4.0 < record["zero_action"]["mean_consensus_error"] < 5.0
    assert record["zero_action"]["collisions"] == 0
    best = record["best"]
    errors = {e["timesteps"]: e["mean_consensus_error"] for e in record["evaluations"]}
    assert best["mean_consensus_error"] == min(errors.values()) == errors[best["timesteps"]]


@pytest.mark.slow
def test_cli_prints_a_summary(tmp_path, capsys):
    assert _train(tmp_path / "run", "--eval-episodes", "1") == 0
    out = capsys.readouterr().out
    assert "zero action" in out and "best (t=" in out and "learning_curve.png" in out


@pytest.mark.slow
def test_saved_models_reproduce_their_evaluations(run):
    record = _record(run)
    cfg = PPOConfig(scenario="case3", eval_episodes=2)
    env = make_env(cfg)
    best = evaluate(PPOPolicy.load(run / "best_model.zip", env=env), env, cfg.eval_seeds)
    assert best["mean_consensus_error"] == pytest.approx(record["best"]["mean_consensus_error"], rel=1e-6)
    last = evaluate(PPOPolicy.load(run / "last_model.zip"), env, cfg.eval_seeds)
    assert last["return"] == pytest.approx(record["evaluations"][-1]["return"], rel=1e-6)
    zero = evaluate(zero_action_policy, env, cfg.eval_seeds)
    assert zero["mean_consensus_error"] == pytest.approx(record["zero_action"]["mean_consensus_error"])


@pytest.mark.slow
def test_same_seed_same_numbers_other_seed_other_numbers(run, tmp_path):
    assert _train(tmp_path / "again") == 0
    assert _numbers(_record(tmp_path / "again")) == _numbers(_record(run))
    assert _train(tmp_path / "other", "--seed", "1") == 0
    first = _record(run)["evaluations"][0]["mean_consensus_error"]
    assert _record(tmp_path / "other")["evaluations"][0]["mean_consensus_error"] != first


def test_collision_free_evaluation_is_preferred_as_best():
    clean, crash = {"collisions": 0, "mean_consensus_error": 0.5}, {"collisions": 1, "mean_consensus_error": 0.1}
    assert _is_better(crash, None)
    assert _is_better(clean, crash) and not _is_better(crash, clean)
    assert _is_better({"collisions": 0, "mean_consensus_error": 0.4}, clean)
    assert not _is_better({"collisions": 0, "mean_consensus_error": 0.6}, clean)


# ------------------------------------------------------------------------------------------- policy
@pytest.mark.slow
def test_policy_acts_on_the_observation_dict_and_steps_the_env(run):
    env = formation_env.parallel_env(scenario="case3")
    policy = PPOPolicy.load(run / "last_model.zip", env=env)
    assert policy.obs_dim == CASE3_OBS and policy.deterministic
    obs, _ = env.reset(seed=0)
    policy.reset()
    actions = policy.act(obs)
    assert list(actions) == env.agents
    space = env.action_space("robot_0")
    for a in actions.values():
        assert a.shape == (2,) and a.dtype == np.float32 and space.contains(a)
    assert all(np.array_equal(actions[a], b) for a, b in policy.act(obs).items())  # deterministic
    alone = policy.act({"robot_1": obs["robot_1"]})["robot_1"]  # batching does not mix the robots
    np.testing.assert_allclose(alone, actions["robot_1"], rtol=1e-6, atol=1e-6)
    for _ in range(3):
        obs, rewards, *_ = env.step(policy.act(obs))
    assert set(rewards) == set(env.possible_agents) and all(np.isfinite(list(rewards.values())))


@pytest.mark.slow
def test_stochastic_policy_samples(run):
    obs, _ = formation_env.parallel_env(scenario="case3").reset(seed=0)
    policy = PPOPolicy.load(run / "last_model.zip", deterministic=False)
    draws = np.array([policy.act(obs)["robot_0"] for _ in range(5)])
    assert np.ptp(draws, axis=0).max() > 0


def test_missing_model_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="PPO model file not found.*nope.zip"):
        PPOPolicy.load(tmp_path / "nope.zip")
    with pytest.raises(FileNotFoundError, match="folder without best_model.zip or last_model.zip"):
        PPOPolicy.load(tmp_path)  # a folder without a model


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["garbage", "empty", "other-zip", "truncated"])
def test_corrupt_model_file(run, tmp_path, kind):
    path = tmp_path / "model.zip"
    if kind == "garbage":
        path.write_bytes(b"this is not a zip file at all" * 10)
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "other-zip":
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr("hello.txt", "not a model")
    else:
        data = (run / "best_model.zip").read_bytes()
        path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a readable stable-baselines3 PPO model"):
        PPOPolicy.load(path)


@pytest.mark.slow
def test_observation_size_mismatch_names_both_sizes(run):
    wide = formation_env.parallel_env(scenario="case3", obstacle_slots=3)  # 55 + 4 values
    with pytest.raises(ValueError, match=r"expects 55 values per robot, the environment gives 59"):
        PPOPolicy.load(run / "best_model.zip", env=wide)
    policy = PPOPolicy.load(run / "best_model.zip")
    obs, _ = wide.reset(seed=0)
    with pytest.raises(ValueError, match=r"expects 55 values per robot, the observation of robot_0 gives 59"):
        policy.act(obs)
    short = {"robot_0": np.zeros(55, np.float32), "robot_1": np.zeros(54, np.float32)}
    with pytest.raises(ValueError, match=r"expects 55 values per robot, the observation of robot_1 gives 54"):
        policy.act(short)
    bigger, _ = formation_env.parallel_env(scenario="case1.2").reset(seed=0)  # 2 neighbour slots: 63
    with pytest.raises(ValueError, match=r"expects 55 .* gives 63"):
        policy.act(bigger)


@pytest.mark.slow
def test_action_space_mismatch(run):
    torque_env = formation_env.parallel_env(scenario="case3", plant="dynamic")  # same 35 values, torques
    with pytest.raises(ValueError, match="action space mismatch"):
        PPOPolicy.load(run / "best_model.zip", env=torque_env)


# ---------------------------------------------------------------------------------- configuration
def test_config_derives_values_and_is_frozen():
    cfg = PPOConfig(scenario="case1.2", n_envs=3, n_steps=64, n_minibatches=4, eval_episodes=3, eval_seed=7)
    assert (cfg.scenario_name, cfg.n_robots, cfg.n_sub_envs) == ("case1.2", 3, 9)
    assert cfg.rollout_size == 64 * 9 and cfg.minibatch_size == 64 * 9 // 4
    assert cfg.eval_seeds == (7, 8, 9)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.timesteps = 5
    assert json.loads(json.dumps(cfg.to_dict()))["net_arch"] == [64, 64]


@pytest.mark.parametrize("kwargs, message", [
    ({"timesteps": 0}, r"PPOConfig\.timesteps must be an integer >= 1, got 0"),
    ({"timesteps": -5}, r"timesteps must be an integer >= 1, got -5"),
    ({"n_envs": 0}, r"n_envs must be an integer >= 1, got 0"),
    ({"seed": -1}, r"seed must be an integer >= 0, got -1"),
    ({"gamma": 1.5}, r"gamma must be a finite number in \[0, 1\], got 1\.5"),
    ({"learning_rate": 0.0}, r"learning_rate must be a positive finite number, got 0\.0"),
    ({"start_noise": float("nan")}, r"start_noise must be a non-negative finite number, got nan"),
    ({"net_arch": ()}, "net_arch must be a non-empty"),
    ({"n_steps": 1, "n_envs": 1, "n_minibatches": 4}, "minibatch size"),
    ({"scenario": "nope"}, "unknown scenario 'nope'"),
])
def test_config_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PPOConfig(**{"scenario": "case3", **kwargs})


# ---------------------------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("args, message", [
    (["--scenario", "no-such-case"], "unknown scenario 'no-such-case'"),
    (["--scenario", "case3", "--timesteps", "0"], "timesteps must be an integer >= 1, got 0"),
    (["--scenario", "case3", "--timesteps", "-100"], "timesteps must be an integer >= 1, got -100"),
    (["--scenario", "case3", "--envs", "0"], "n_envs must be an integer >= 1, got 0"),
    (["--scenario", "case3", "--eval-episodes", "0"], "eval_episodes must be an integer >= 1, got 0"),
])
def test_bad_input_is_one_error_line_and_status_2(args, message, capsys, tmp_path):
    assert train_main(["ppo", *args, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("formation-train: error: ") and message in err and "\n" not in err
    assert not (tmp_path / "x").exists()  # failed before anything was written


def test_malformed_and_missing_scenario_files(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n[graph\nadjacency = [[0]]\n")
    assert train_main(["ppo", "--scenario", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("formation-train: error: ") and "bad.toml" in err and "\n" not in err
    assert train_main(["ppo", "--scenario", str(tmp_path / "absent.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("formation-train: error: ") and "absent.toml" in err


def test_output_path_blocked_by_a_file(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert train_main(["ppo", "--scenario", "case3", *TINY, "--out", str(blocker / "run")]) == 2
    assert capsys.readouterr().err.startswith("formation-train: error: ")


@pytest.mark.parametrize("args, needle", [
    (["ppo", "--scenario", "nope"], "unknown scenario"),
    (["ppo", "--scenario", "case3", "--timesteps", "ten"], "--timesteps"),
    (["ppo"], "--scenario"),
    (["ppo", "--scenario", "case3", "--bogus"], "unrecognized arguments: --bogus"),
])
def test_bad_arguments_exit_2_without_traceback(args, needle, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "baselines.cli", *args, "--out", str(tmp_path / "o")],
                          check=False, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and needle in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("formation-train") and ": error: " in last


def test_trainer_choice(capsys):
    assert train_main([]) == 2
    assert "choose a trainer" in capsys.readouterr().err
    assert train_main(["dlpc", "--anything"]) == 2
    assert "--scenario" in capsys.readouterr().err


@pytest.mark.slow
def test_a_training_folder_loads_its_best_model(run, tmp_path):
    policy = PPOPolicy.load(run)  # the folder formation-train ppo --out wrote
    best = PPOPolicy.load(run / "best_model.zip")
    obs = {"robot_0": np.full(policy.obs_dim, 0.1, np.float32), "robot_1": np.zeros(policy.obs_dim, np.float32)}
    for a, u in policy.act(obs).items():
        np.testing.assert_array_equal(u, best.act(obs)[a])


def test_batched_evaluation_matches_episode_by_episode(run):
    # make_eval_env steps one copy per seed as one batch; the policy's float32 matrix products differ
    # with the batch's size in the last bits only
    from baselines.ppo import make_eval_env
    from formation_env.vector import FormationVectorEnv

    cfg = PPOConfig(scenario="case3", eval_episodes=3)
    env, venv = make_env(cfg), make_eval_env(cfg)
    assert isinstance(venv, FormationVectorEnv) and venv.num_envs == 3
    policy = PPOPolicy.load(run / "best_model.zip", env=env)
    one, batched = evaluate(policy, env, cfg.eval_seeds), evaluate(policy, venv, cfg.eval_seeds)
    assert batched["collisions"] == one["collisions"]
    for key in ("mean_consensus_error", "iae_total", "return", "min_obstacle_clearance"):
        assert batched[key] == pytest.approx(one[key], rel=1e-5, abs=1e-9), key
    obs, _ = env.reset(seed=0)
    rows = policy.act_batch(np.stack([obs[a] for a in env.possible_agents])[None])
    assert rows.shape == (1, env.n, 2)
    acts = policy.act(obs)
    np.testing.assert_allclose(rows[0], np.stack([acts[a] for a in env.possible_agents]), rtol=1e-5, atol=1e-7)
    with pytest.raises(TypeError, match="PPOPolicy"):
        evaluate(zero_action_policy, venv, cfg.eval_seeds)
    imperfect = make_eval_env(PPOConfig(scenario=str(_world_scenario(run.parent))))
    assert not isinstance(imperfect, FormationVectorEnv)  # the imperfect world evaluates episode by episode


def _world_scenario(folder):
    """Case 3 with a lossy channel, as a scenario file."""
    from formation_env.comms import CommsModel
    from formation_env.registry import resolve_scenario
    from formation_env.scenario_io import save_scenario

    path = folder / "lossy-case3.toml"
    save_scenario(dataclasses.replace(resolve_scenario("case3"), name="lossy-case3",
                                      comms=CommsModel(loss="bernoulli", loss_rate=0.2)), path)
    return path


def test_the_policy_reads_deterministic_and_its_model_at_every_call(run):
    env = make_env(PPOConfig(scenario="case3"))
    obs, _ = env.reset(seed=0)
    policy = PPOPolicy.load(run / "best_model.zip", env=env)
    rows = np.stack([obs[a] for a in env.possible_agents]).astype(np.float32)
    mean = policy.model.predict(rows, deterministic=True)[0]
    assert np.array_equal(np.stack(list(policy.act(obs).values())), mean)  # the direct mean is predict's
    policy.deterministic = False
    first, second = policy.act(obs), policy.act(obs)
    assert any(not np.array_equal(first[a], second[a]) for a in obs)  # sampling now
    policy.deterministic = True
    other = PPOPolicy.load(run / "last_model.zip", env=env).model
    policy.model = other
    assert np.array_equal(np.stack(list(policy.act(obs).values())), other.predict(rows, deterministic=True)[0])
