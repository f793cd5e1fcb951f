"""PPO on a scenario family: settings, lane plan, the lanes' VecEnv, training in this process and on Ray, resume."""

import json
import shutil
import zipfile

import numpy as np
import pytest
import torch

from baselines.ppo import FAMILY_KEYS, PPOFamilyConfig, PPOPolicy
from baselines.ppo_family import (
    BEST,
    CURVE,
    LAST,
    POLICY,
    RECORD,
    EnvSpec,
    LaneSpec,
    LaneVecEnv,
    train_ppo_family,
)
from baselines.ppo_policy import ObservationNormalizer, batch_moments, update_normalizer
from formation_env import FormationEnv
from formation_env.dynamics import setpoint_torques
from formation_env.generator import generate_scenario
from formation_env.rollout import episode_metrics, run_episode

K, M = 2, 1  # neighbour and obstacle slots of every env
SETTINGS = {"timesteps": 448, "lanes": 3, "n_steps": 32, "n_minibatches": 2, "n_epochs": 2, "eval_every": 200,
            "validation": 1, "test_curve": 2}
"""Two rollouts of 7 sub-envs · 32 steps per plant; evaluations at t = 0, 224 and 448."""
PLANTS = ("dynamic", "kinematic")


def _scenario(n, plant, seed, graph="ring", duration=2.0):
    return generate_scenario(n, graph=graph, plant=plant, seed=seed, duration=duration)


def _family():
    train = [_scenario(n, p, s) for p in PLANTS for n, s in ((2, 1), (3, 2), (3, 3))]
    test = [_scenario(n, p, s) for p in PLANTS for n, s in ((2, 11), (4, 12))]
    return train, test


def _train(out, workers=1, settings=SETTINGS, **kwargs):
    train, test = _family()
    return train_ppo_family(train, test, settings, out, max_neighbours=K, obstacle_slots=M, seed=0, workers=workers,
                            progress=False, **kwargs)


def _env(sc):
    return FormationEnv(sc, max_neighbours=K, obstacle_slots=M)


def _figures(record):
    """Every evaluation figure of a record (no timings), to compare runs."""
    return {p: [(e["timesteps"], e["validation"], e["test_curve"], e["train"]) for e in entry["evaluations"]]
            for p, entry in record["plants"].items()}


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """One tiny family run with one worker (no Ray), in a folder whose parents do not exist yet."""
    out = tmp_path_factory.mktemp("family") / "nested" / "run"
    return _train(out)


# ----------------------------------------------------------------------------------------- settings
def test_family_keys_are_the_config_fields_and_the_spec_refuses_others():
    from benchmarks.sweep.spec import spec_from_toml

    assert set(FAMILY_KEYS) == set(PPOFamilyConfig().to_dict())
    assert {"timesteps", "lanes", "validation", "test_curve", "net_arch"} <= set(FAMILY_KEYS)
    text = ('name = "t"\nseeds = [0]\n[training]\ntrain_seeds = [1, 2]\ntest_seeds = [3]\n[training.ppo]\n'
            'timesteps = 100\n{extra}\n[[grid]]\nn = [2]\nduration = 2.0\n[[controllers]]\nname = "zero"\n')
    assert spec_from_toml(text.format(extra=""), "f.toml").training.learner("ppo") == {"timesteps": 100}
    with pytest.raises(ValueError, match=r"\[training\.ppo\].*unknown PPO family setting\(s\) \['n_envs'\]"):
        spec_from_toml(text.format(extra="n_envs = 4"), "f.toml")


@pytest.mark.parametrize("settings, message", [
    ({"timesteps": 0}, r"PPOFamilyConfig\.timesteps must be an integer >= 1, got 0"),
    ({"lanes": 1.5}, r"PPOFamilyConfig\.lanes must be an integer >= 1, got 1\.5"),
    ({"gamma": 2.0}, r"PPOFamilyConfig\.gamma must be a finite number in \[0, 1\], got 2\.0"),
    ({"learning_rate": -1e-3}, r"learning_rate must be a positive finite number"),
    ({"net_arch": []}, r"net_arch must be a non-empty sequence"),
    ({"net_arch": [64, 0]}, r"net_arch\[1\] must be an integer >= 1, got 0"),
    ({"validation": 0}, r"PPOFamilyConfig\.validation must be an integer >= 1, got 0"),
    ({"test_curve": -1}, r"test_curve must be an integer >= 0, got -1"),
    ({"start_noise": float("nan")}, r"start_noise must be a non-negative finite number, got nan"),
    ({"n_envs": 4}, r"unknown PPO family setting\(s\) \['n_envs'\]"),
    ({"interface": "torque"}, r"PPOFamilyConfig\.interface must be one of 'direct', 'velocity', got 'torque'"),
    ({"validation": 3}, r"has 3 dynamic-plant scenario\(s\); it needs more than the 3 held out for validation"),
])
def test_bad_settings_are_refused_naming_the_field(settings, message, tmp_path):
    with pytest.raises(ValueError, match=message):
        _train(tmp_path / "run", settings={**SETTINGS, **settings})
    assert not (tmp_path / "run").exists()  # refused before anything was written


@pytest.mark.parametrize("kwargs, message", [
    ({"env_options": {"max_neighbours": 3}}, "env_options must not set max_neighbours"),
    ({"env_options": {"start_noise": 0.1}}, "env_options must not set start_noise"),
    ({"env_options": {"nope": 1}}, r"unknown env option\(s\) \['nope'\]"),
    ({"env_options": {"control_weight": -1.0}}, r"EnvConfig\.control_weight must be a non-negative"),
    ({"workers": 0}, r"train_ppo_family\.workers must be an integer >= 1, got 0"),
])
def test_bad_run_arguments_are_refused(kwargs, message, tmp_path):
    with pytest.raises(ValueError, match=message):
        _train(tmp_path / "run", **kwargs)


def test_a_team_beyond_the_neighbour_slots_is_refused_naming_it(tmp_path):
    train, test = _family()
    dense = _scenario(4, "kinematic", 5, graph="complete")  # in-degree 3 > K = 2
    for split in ("train", "test"):
        args = (train + [dense], test) if split == "train" else (train, test + [dense])
        message = rf"{split}\w* scenario '{dense.name}' \(kinematic plant, 4 robots\) has in-degree 3, more than the 2"
        with pytest.raises(ValueError, match=message):
            train_ppo_family(*args, SETTINGS, tmp_path / "run", max_neighbours=K, obstacle_slots=M, progress=False)
    assert not (tmp_path / "run").exists()


def test_test_scenarios_of_an_untrained_plant_are_refused(tmp_path):
    train, test = _family()
    with pytest.raises(ValueError, match="test split has dynamic-plant scenarios .* the training split none"):
        train_ppo_family([sc for sc in train if sc.plant == "kinematic"], test, SETTINGS, tmp_path, max_neighbours=K,
                         obstacle_slots=M, progress=False)


def test_lane_plan_gives_every_team_size_a_lane_and_shares_the_rest():
    cfg = PPOFamilyConfig(lanes=8, n_steps=16, n_minibatches=4)
    plan = cfg.plan({3: 1, 5: 4})  # 2 lanes fixed, 6 shared 1.2 : 4.8, the remainder to the larger fraction
    assert plan.team_sizes == (3, 3, 5, 5, 5, 5, 5, 5) and plan.lanes_of(3) == 2 and plan.lanes_of(5) == 6
    assert plan.n_sub_envs == 36 and plan.rollout_size == 16 * 36 and plan.minibatch_size == 16 * 36 // 4
    tied = PPOFamilyConfig(lanes=6).plan({9: 1, 4: 1, 3: 1, 2: 1})  # 2 shared 0.5 each: ties go to the smaller teams
    assert tied.team_sizes == (2, 2, 3, 3, 4, 9)
    few = PPOFamilyConfig(lanes=1).plan({2: 5, 4: 1, 6: 1})  # fewer lanes than team sizes: one each
    assert few.team_sizes == (2, 4, 6)
    with pytest.raises(ValueError, match="minibatch size .* is below 2"):
        PPOFamilyConfig(lanes=1, n_steps=1, n_minibatches=2).plan({1: 1})


# --------------------------------------------------------------------------------------------- lanes
def test_lane_vec_env_ends_episodes_the_sb3_way_and_draws_by_seed():
    a, b = _scenario(2, "kinematic", 1, duration=0.3), _scenario(2, "kinematic", 2, duration=0.3)
    c = _scenario(3, "kinematic", 3, duration=0.3)
    lanes = [LaneSpec((a, b), (0, 0)), LaneSpec((c,), (0, 1))]
    vec = LaneVecEnv(lanes, EnvSpec(K, M), (0.1, 0.1))
    obs = vec.reset()
    assert obs.shape == (5, FormationEnv(a, max_neighbours=K, obstacle_slots=M).obs_dim) and obs.dtype == np.float32
    actions = np.zeros((5, 2), np.float32)
    for _ in range(2):
        obs, rewards, dones, infos = vec.step(actions)
        assert rewards.shape == (5,) and not dones.any() and infos == [{}] * 5
    obs, rewards, dones, infos = vec.step(actions)  # the third step truncates both lanes (3 steps of 0.1 s)
    assert dones.all() and vec.episode_count == 2
    for row, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True and info["terminal_observation"].shape == obs[row].shape
        assert not np.array_equal(info["terminal_observation"], obs[row])  # obs is the next episode's start
    ended = vec.pop_episodes()
    assert [e["lane"] for e in ended] == [0, 1] and ended[1]["scenario"] == c.name
    assert ended[0]["scenario"] in (a.name, b.name) and all(e["steps"] == 3 for e in ended)
    assert vec.pop_episodes() == []
    first, again = (LaneVecEnv(lanes, EnvSpec(K, M), (0.1, 0.1)) for _ in range(2))
    other = LaneVecEnv([LaneSpec((a, b), (1, 0)), LaneSpec((c,), (1, 1))], EnvSpec(K, M), (0.1, 0.1))
    start = first.reset()
    np.testing.assert_array_equal(start, again.reset())  # the same seeds draw the same episodes
    assert not np.array_equal(start, other.reset())
    for v in (vec, first, again, other):
        v.close()


# ------------------------------------------------------------------------------- training, 1 worker
def test_family_run_writes_one_policy_per_plant_and_its_record(local_run):
    folder = local_run.folder
    assert sorted(local_run.models) == sorted(PLANTS)
    for plant in PLANTS:
        for name in (BEST, LAST):
            assert zipfile.is_zipfile(folder / plant / name)
        assert local_run.models[plant] == folder / plant / BEST
    assert (folder / CURVE).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(folder.rglob(".*")), "temporary files of the atomic writes were left behind"
    record = json.loads((folder / RECORD).read_text())
    assert record == json.loads(json.dumps(local_run.record))
    assert record["config"] == PPOFamilyConfig(**SETTINGS).to_dict()
    assert record["run"] == {"max_neighbours": K, "obstacle_slots": M, "seed": 0, "env_options": {}, "policy": POLICY}
    train, test = _family()
    for plant, entry in record["plants"].items():
        split = entry["split"]
        names = {sc.name for sc in train if sc.plant == plant}
        assert len(split["validation"]) == 1 and len(split["train"]) == 2
        assert {s["name"] for s in split["train"] + split["validation"]} == names
        assert {s["name"] for s in split["test_curve"]} == {sc.name for sc in test if sc.plant == plant}
        assert all(s["plant"] == plant for s in split["train"] + split["test_curve"])
        sizes = sorted({s["n"] for s in split["train"]})
        assert sorted(set(entry["plan"]["team_sizes"])) == sizes and len(entry["plan"]["team_sizes"]) == 3
        assert entry["plan"]["n_sub_envs"] == sum(entry["plan"]["team_sizes"]) == 7
        assert [e["timesteps"] for e in entry["evaluations"]] == [0, 224, 448]
        assert entry["timesteps"] == 448 and entry["finished"] is True
        assert entry["evaluations"][0]["train"] == {"episodes": 0}  # nothing trained before t = 0
        assert entry["evaluations"][-1]["train"]["episodes"] > 0
        for e in [*entry["evaluations"], entry["zero_action"]]:
            assert len(e["validation"]["per_scenario_final"]) == 1 and len(e["test_curve"]["per_scenario_final"]) == 2
            assert 0 < e["validation"]["final_consensus_error"] < np.inf
        trained = [e for e in entry["evaluations"] if e["timesteps"] > 0]  # (t = 0 is a reference only)
        ranks = [(e["validation"]["collisions"] > 0, e["validation"]["final_consensus_error"]) for e in trained]
        best = trained[ranks.index(min(ranks))]
        assert entry["best"]["timesteps"] == best["timesteps"] and entry["best"]["validation"] == best["validation"]
        assert len(entry["segments"]) == 1 and entry["segments"][0]["workers"] == 1
    throughput = local_run.throughput
    assert throughput["timesteps"] == 2 * 448 and throughput["workers"] == [1]
    assert throughput["timesteps_per_second"] > 0 and throughput["episodes_per_minute"] > 0
    assert throughput["collect_timesteps_per_second"] > throughput["timesteps_per_second"]  # updates cost time too


def test_family_folder_loads_the_policy_of_the_envs_plant(local_run):
    record = local_run.record
    _, test = _family()
    for plant in PLANTS:
        sc = next(s for s in test if s.plant == plant)
        env = _env(sc)
        policy = PPOPolicy.load(local_run.folder, env=env)
        best = PPOPolicy.load(local_run.folder / plant / BEST, env=env)
        obs, _ = env.reset(seed=0)
        actions = policy.act(obs)
        space = env.action_space("robot_0")
        assert list(actions) == env.agents and all(space.contains(u) for u in actions.values())
        for a, u in best.act(obs).items():
            np.testing.assert_array_equal(u, actions[a])
        # the policy acts in [-1, 1], scaled by its bounds, and standardises with its training statistics;
        # on the torque-level plant (the default interface) it gives velocity set-points
        high = sc.bounds.action_high("kinematic") if plant == "dynamic" else space.high
        assert policy.interface == ("velocity" if plant == "dynamic" else "direct")
        np.testing.assert_allclose(policy.action_high, high)
        assert np.allclose(policy.model.action_space.high, 1.0)
        if plant == "dynamic":  # the torques are the inner loop's for the policy's set-points
            batch = np.stack([obs[a] for a in env.agents])
            points, _ = policy.model.predict(batch, deterministic=True)
            points = points.astype(np.float32) * policy.action_high
            vel = env.layout.field("own", "velocity")
            expected = setpoint_torques(batch[:, vel][:, 0].astype(float), batch[:, vel][:, 1].astype(float),
                                        points[:, 0].astype(float), points[:, 1].astype(float), sc.robot, sc.dt,
                                        sc.bounds.torque)
            np.testing.assert_allclose(np.stack([actions[a] for a in env.agents]), expected, rtol=1e-6, atol=1e-7)
            with pytest.raises(ValueError, match="needs the env's robot model"):
                PPOPolicy.load(local_run.folder / plant / BEST).act(obs)
        norm = PPOPolicy.load(local_run.folder / plant / LAST).model.policy.features_extractor  # (trained: the last)
        assert isinstance(norm, ObservationNormalizer) and float(norm.count) > 0 and not np.allclose(norm.var, 1.0)
        other = _env(next(s for s in test if s.plant != plant))
        with pytest.raises(ValueError, match="action space mismatch" if plant == "kinematic" else "velocity interface"):
            policy.check_env(other)
        saved = local_run.folder / f"{plant}-policy.pt"  # the policy alone keeps its bounds and interface too
        policy.model.policy.save(saved)
        alone = type(policy.model.policy).load(saved)
        np.testing.assert_allclose(alone.action_high, high)
        assert alone.interface == policy.interface
        # the best model reproduces its recorded validation figure
        name = record["plants"][plant]["split"]["validation"][0]["name"]  # the generator's names omit the plant
        held = next(s for s in _family()[0] if s.name == name and s.plant == plant)
        final = episode_metrics(run_episode(_env(held), policy, seed=0))["final_consensus_error"]
        assert final == pytest.approx(record["plants"][plant]["best"]["validation"]["final_consensus_error"], rel=1e-6)
    with pytest.raises(ValueError, match="one PPO policy per plant .*pass env="):
        PPOPolicy.load(local_run.folder)


def test_family_folder_without_the_envs_plant(local_run, tmp_path):
    shutil.copytree(local_run.folder / "kinematic", tmp_path / "kinematic")
    dynamic = _env(_scenario(2, "dynamic", 11))
    with pytest.raises(FileNotFoundError, match="no PPO policy for the dynamic plant .* trained kinematic only"):
        PPOPolicy.load(tmp_path, env=dynamic)
    assert PPOPolicy.load(tmp_path, env=_env(_scenario(2, "kinematic", 11))).obs_dim == dynamic.obs_dim


def test_resume_refuses_other_settings_or_splits(local_run, tmp_path):
    folder = tmp_path / "copy"
    shutil.copytree(local_run.folder, folder)
    with pytest.raises(ValueError, match=r"other settings \(learning_rate\)"):
        _train(folder, settings={**SETTINGS, "learning_rate": 1e-3}, resume=True)
    train, test = _family()
    with pytest.raises(ValueError, match=r"other settings \(obstacle_slots\)"):
        train_ppo_family(train, test, SETTINGS, folder, max_neighbours=K, obstacle_slots=2, resume=True,
                         progress=False)
    with pytest.raises(ValueError, match="the split of its dynamic-plant scenarios differs"):
        train_ppo_family(train + [_scenario(3, "dynamic", 9)], test, SETTINGS, folder, max_neighbours=K,
                         obstacle_slots=M, resume=True, progress=False)
    with pytest.raises(ValueError, match="cannot resume: .* does not exist"):
        _train(tmp_path / "empty", resume=True)
    assert json.loads((folder / RECORD).read_text()) == json.loads((local_run.folder / RECORD).read_text())


# ---------------------------------------------------------------------------------- training on Ray
@pytest.mark.slow
def test_ray_workers_give_the_same_run_and_resume_continues_it(local_run, tmp_path):
    from stable_baselines3 import PPO

    out = tmp_path / "ray"
    first = _train(out, workers=2)
    assert _figures(first.record) == _figures(local_run.record)  # lanes in 2 actors: the same draws and updates
    assert first.throughput["workers"] == [2]
    before = json.loads((out / RECORD).read_text())

    scales = {p: e["reward_scale"] for p, e in before["plants"].items()}
    assert all(s["count"] > 0 and s["var"] > 0 for s in scales.values())
    more = _train(out, workers=2, settings={**SETTINGS, "timesteps": 896}, resume=True)
    for plant, entry in more.record["plants"].items():
        assert entry["reward_scale"]["count"] > scales[plant]["count"]  # continued, not restarted
        times = [e["timesteps"] for e in entry["evaluations"]]
        assert times[:3] == [0, 224, 448] and times[-1] >= 896 and times == sorted(set(times))
        assert entry["evaluations"][:3] == before["plants"][plant]["evaluations"]  # kept, then continued
        assert [s["start_timesteps"] for s in entry["segments"]] == [0, 448]
        assert entry["segments"][1]["timesteps"] == times[-1] and entry["finished"] is True
        assert PPO.load(out / plant / LAST, device="cpu").num_timesteps == times[-1]
    assert more.record["config"]["timesteps"] == 896
    assert more.throughput["timesteps"] == sum(e["timesteps"] for e in more.record["plants"].values())
    _, test = _family()
    for plant in PLANTS:
        env = _env(next(s for s in test if s.plant == plant and s.n == 4))
        obs, _ = env.reset(seed=0)
        actions = PPOPolicy.load(out, env=env).act(obs)
        assert len(actions) == 4 and all(env.action_space("robot_0").contains(u) for u in actions.values())


@pytest.mark.slow
def test_lanes_on_two_actors_step_and_evaluate_as_in_this_process():
    from baselines.ppo_family import _ray_session, start_actors, stop_actors

    scenarios = [_scenario(n, "dynamic", s, duration=0.5) for n, s in ((2, 1), (3, 2), (3, 3), (4, 4))]
    lanes = [LaneSpec(tuple(sc for sc in scenarios if sc.n == n), (7, i)) for i, n in enumerate((2, 3, 3, 4, 4))]
    evaluation = scenarios[:3]
    with _ray_session(2, None) as n_actors:
        actors = start_actors(n_actors)
        try:
            for direct in (True, False):  # a Unix socket to actors on this node, or Ray calls
                local = LaneVecEnv(lanes, EnvSpec(K, M), (0.1, 0.1), evaluation)
                remote = LaneVecEnv(lanes, EnvSpec(K, M), (0.1, 0.1), evaluation, actors, direct=direct)
                assert remote.workers == 3 and remote.num_envs == local.num_envs == 16
                assert all((w.conn is not None) == direct for w in remote._actors)
                np.testing.assert_array_equal(remote.reset(), local.reset())
                rng = np.random.default_rng(0)
                for _ in range(12):  # two episode ends of 5 steps
                    actions = rng.uniform(-0.25, 0.25, (16, 2)).astype(np.float32)
                    ours, theirs = local.step(actions), remote.step(actions)
                    for a, b in zip(ours[:3], theirs[:3]):
                        np.testing.assert_array_equal(a, b)
                    assert [sorted(i) for i in ours[3]] == [sorted(i) for i in theirs[3]]
                    for a, b in zip(ours[3], theirs[3]):
                        if a:
                            np.testing.assert_array_equal(a["terminal_observation"], b["terminal_observation"])
                assert remote.episode_count == local.episode_count == 10
                assert remote.pop_episodes() == local.pop_episodes()
                assert remote.evaluate(None, [2, 0, 1]) == local.evaluate(None, [2, 0, 1])
                with pytest.raises(RuntimeError if direct else Exception, match="IndexError"):
                    remote._gather(remote._remote("evaluate", [(None, [0]), (None, [9])]))  # an actor's error
                assert remote.evaluate(None, [1]) == local.evaluate(None, [1])  # and the channels work on
                remote.close()
                local.close()
        finally:
            stop_actors(actors)


def test_the_observation_statistics_merge_batches_exactly():
    from gymnasium import spaces

    rng = np.random.default_rng(3)
    norm = ObservationNormalizer(spaces.Box(-np.inf, np.inf, shape=(4,)))
    batches = [rng.normal(2.0, 3.0, size=(n, 4)) for n in (5, 17, 40)]
    for b in batches:
        update_normalizer(norm, batch_moments(b))
    whole = np.concatenate(batches)
    np.testing.assert_allclose(norm.mean.numpy(), whole.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.var.numpy(), whole.var(0), rtol=1e-5)
    assert float(norm.count) == len(whole)
    x = torch.as_tensor(whole[:3], dtype=torch.float32)
    expected = (whole[:3] - whole.mean(0)) / np.sqrt(whole.var(0) + 1e-2)
    np.testing.assert_allclose(norm(x).numpy(), np.clip(expected, -10, 10), rtol=1e-4, atol=1e-5)
    update_normalizer(norm, (None, None, 0))  # an empty batch changes nothing
    assert float(norm.count) == len(whole)


def test_formation_policy_explores_with_a_unit_deviation_in_the_envs_units():
    from gymnasium import spaces

    from baselines.ppo_policy import FormationPolicy

    obs = spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float32)
    act = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    policy = FormationPolicy(obs, act, lambda _: 3e-4, action_high=[2.0, 0.25])
    std = torch.exp(policy.log_std).detach().numpy()
    np.testing.assert_allclose(std, [0.5, 1.0], rtol=1e-6)  # 1 m/s of a 2 m/s bound; the 0.25 bound capped
    with pytest.raises(ValueError, match="action_high must be 2 positive bounds"):
        FormationPolicy(obs, act, lambda _: 3e-4, action_high=[2.0, 0.0])
