"""The vector env: E copies stepped as one batch give, bit for bit, the numbers of E single envs reset with
the same seeds (both plants, start noise, auto-reset in every mode); its spaces, bad input, and PPO
training through the SB3 VecEnv with parameter sharing."""

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import formation_env
from formation_env.vector import INFO_KEYS

WORLD = dict(comms=dict(delay=1, loss="bernoulli", loss_rate=0.2), sensing=dict(position_std=0.01))


def _bits(a) -> bytes:
    return np.ascontiguousarray(a).tobytes()


def _single(env, obs, rewards=None, terms=None, truncs=None, infos=None):
    """One single env's outputs as the vector env's per-copy arrays."""
    agents = env.possible_agents
    out = {"obs": np.stack([obs[a] for a in agents])}
    if rewards is not None:
        out.update(reward=np.array([rewards[a] for a in agents]), term=any(terms.values()), trunc=any(truncs.values()))
    if infos is not None:
        out.update({k: np.array([infos[a][k] for a in agents]) for k in INFO_KEYS})
    return out


def _assert_copy(vec_out: dict, c: int, single: dict, where: str) -> None:
    assert _bits(vec_out["obs"][c]) == _bits(single["obs"]), f"{where}: observations of copy {c}"
    if "reward" in single:
        assert _bits(vec_out["reward"][c]) == _bits(single["reward"]), f"{where}: rewards of copy {c}"
        assert vec_out["term"][c] == single["term"] and vec_out["trunc"][c] == single["trunc"], where
    for key in INFO_KEYS:
        if key in single:
            assert _bits(vec_out["infos"][key][c]) == _bits(single[key]), f"{where}: infos[{key!r}] of copy {c}"


def _run_against_singles(scenario, copies, steps, mode=AutoresetMode.NEXT_STEP, seed=5, action_scale=1.2,
                         **options):
    """Step the vector env and ``copies`` single envs side by side with the same random actions; returns
    the vector env and the number of episode ends seen."""
    venv = formation_env.vector_env(scenario, num_envs=copies, autoreset_mode=mode, **options)
    envs = [formation_env.parallel_env(scenario=scenario, **options) for _ in range(copies)]
    obs, infos = venv.reset(seed=seed)
    for c, env in enumerate(envs):
        o, i = env.reset(seed=seed + c)
        _assert_copy({"obs": obs, "infos": infos}, c, _single(env, o, infos=i), "reset")
    rng = np.random.default_rng(1)
    high = venv.single_action_space.high
    pending = np.zeros(copies, dtype=bool)
    ends = 0
    for t in range(steps):
        actions = (rng.uniform(-action_scale, action_scale, (copies, venv.n, 2)) * high).astype(np.float32)
        obs, rewards, terms, truncs, infos = venv.step(actions)
        out = {"obs": obs, "reward": rewards, "term": terms, "trunc": truncs, "infos": infos}
        for c, env in enumerate(envs):
            if mode is AutoresetMode.NEXT_STEP and pending[c]:  # the vector env resets this copy now
                o, i = env.reset()
                single = _single(env, o, dict.fromkeys(env.possible_agents, 0.0), {"x": False}, {"x": False}, i)
            else:
                single = _single(env, *env.step(dict(zip(env.possible_agents, actions[c]))))
                if mode is AutoresetMode.SAME_STEP and (single["term"] or single["trunc"]):
                    assert infos["_final_obs"][c] and infos["_final_info"][c]
                    assert _bits(infos["final_obs"][c]) == _bits(single["obs"]), f"final_obs of copy {c}"
                    for key in INFO_KEYS:
                        assert _bits(infos["final_info"][key][c]) == _bits(single[key]), key
                    o, i = env.reset()
                    single.update(_single(env, o, infos=i), reward=single["reward"])
            _assert_copy(out, c, single, f"step {t}")
            pending[c] = single["term"] or single["trunc"]
            ends += bool(pending[c])
    return venv, ends


@pytest.mark.parametrize("scenario, options", [
    ("case1.2", dict(start_noise=0.2, heading_noise=0.3, max_cycles=25)),                # dynamic plant
    ("case3", dict(start_noise=0.25, heading_noise=0.5, max_cycles=20)),                 # kinematic plant
    ("case1.2", dict(start_noise=0.3, max_cycles=40, terminate_on_collision=True)),     # copies fall out of step
])
def test_copies_equal_single_envs_bit_for_bit_across_auto_resets(scenario, options):
    venv, ends = _run_against_singles(scenario, 4, 60, **options)
    assert venv.batched and ends >= 4


def test_same_step_autoreset_reports_the_final_observation_and_infos():
    venv, ends = _run_against_singles("case3", 3, 45, mode=AutoresetMode.SAME_STEP, start_noise=0.2, max_cycles=20)
    assert ends >= 3 and venv.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP


def test_a_team_of_different_robots_and_leader_frame_offsets_batch_too():
    sc = formation_env.make_scenario("case1.2")
    sc = sc.with_(offsets_frame="leader", robot_params=(sc.robot, formation_env.RobotParams(r=0.05), sc.robot),
                  robot_bounds=(sc.bounds, formation_env.Bounds(torque=0.1), sc.bounds))
    venv, _ = _run_against_singles(sc, 3, 30, start_noise=0.1, max_cycles=15)
    assert venv.batched


def test_an_imperfect_world_runs_per_copy_with_the_same_numbers():
    venv, ends = _run_against_singles("case1.2", 3, 30, start_noise=0.1, max_cycles=12, **WORLD)
    assert not venv.batched and ends >= 3


def test_a_copy_that_leaves_the_model_range_ends_alone():
    """A constant uneven torque spins copy 0 out of the model's range; copy 1 drives on."""
    venv = formation_env.vector_env("case1.2", num_envs=2, autoreset_mode="Disabled", max_cycles=2000)
    venv.reset(seed=0)
    actions = np.zeros((2, venv.n, 2), dtype=np.float32)
    actions[0] = [0.25, 0.2]
    for k in range(2000):
        obs, rewards, terms, truncs, infos = venv.step(actions)
        if terms.any():
            break
    assert terms.tolist() == [True, False] and not truncs.any() and k < 1999
    assert infos["out_of_range"][0].all() and not infos["out_of_range"][1].any()
    with pytest.raises(RuntimeError, match=r"copies \[0\] have finished"):
        venv.step(actions)
    before = obs[1].copy()
    obs, infos = venv.reset(options={"reset_mask": np.array([True, False])})
    assert infos["_collision"].tolist() == [True, False] and not obs[1].any()
    single = formation_env.parallel_env(scenario="case1.2", max_cycles=2000)
    single.reset(seed=1)
    for _ in range(k + 1):
        o, *_ = single.step({a: np.zeros(2) for a in single.agents})
    assert _bits(np.stack(list(o.values()))) == _bits(before)
    venv.step(actions)  # both copies run again


def test_seeds_per_copy_follow_gymnasium():
    venv = formation_env.vector_env("case3", num_envs=3, start_noise=0.3)
    a, _ = venv.reset(seed=10)
    b, _ = venv.reset(seed=[10, 11, 12])
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], a[1])
    c, _ = venv.reset()  # continues each copy's generator
    assert not np.array_equal(a, c)
    single = formation_env.parallel_env(scenario="case3", start_noise=0.3)
    single.reset(seed=12)
    o, _ = single.reset()
    np.testing.assert_array_equal(np.stack(list(o.values())), c[2])


def test_spaces_infos_and_dtypes():
    venv = formation_env.vector_env("case1.2", num_envs=5)
    n, d = venv.n, venv.obs_dim
    assert venv.observation_space.shape == (5, n, d) and venv.single_observation_space.shape == (n, d)
    assert venv.action_space.shape == (5, n, 2) and venv.single_action_space.shape == (n, 2)
    obs, infos = venv.reset(seed=0)
    assert obs.dtype == np.float32 and venv.observation_space.contains(obs)
    venv.action_space.seed(0)
    obs, rewards, terms, truncs, infos = venv.step(venv.action_space.sample())
    assert venv.observation_space.contains(obs)
    assert rewards.shape == (5, n) and rewards.dtype == np.float64
    assert terms.shape == truncs.shape == (5,) and terms.dtype == truncs.dtype == np.bool_
    assert infos["table_error"].shape == (5, n, 2)
    for key in INFO_KEYS[1:]:
        assert infos[key].shape == (5, n) and infos[f"_{key}"].all()


@pytest.mark.parametrize("bad, match", [
    (np.zeros((3, 3, 2)), r"actions must have shape \(2, 3, 2\) \(copies, robots, 2\), got shape \(3, 3, 2\)"),
    (np.zeros((2, 3)), r"actions must have shape \(2, 3, 2\)"),
    ("left", r"actions must be real numbers"),
    (np.ones((2, 3, 2), dtype=bool), r"actions must be real numbers"),
])
def test_bad_actions_are_refused(bad, match):
    venv = formation_env.vector_env("case1.2", num_envs=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        venv.step(bad)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_actions_name_the_copy_and_robot(value):
    venv = formation_env.vector_env("case1.2", num_envs=2)
    venv.reset(seed=0)
    actions = np.zeros((2, 3, 2))
    actions[1, 2, 0] = value
    with pytest.raises(ValueError, match=r"action of copy 1 robot_2 contains NaN or inf"):
        venv.step(actions)


def test_bad_construction_and_reset_arguments():
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['colour'\]"):
        formation_env.vector_env("case3", num_envs=2, colour="red")
    with pytest.raises(ValueError, match=r"FormationVectorEnv\.num_envs must be an integer >= 1, got 0"):
        formation_env.vector_env("case3", num_envs=0)
    with pytest.raises(ValueError, match=r"autoreset_mode must be an AutoresetMode or one of"):
        formation_env.vector_env("case3", num_envs=2, autoreset_mode="sometimes")
    with pytest.raises(TypeError, match="does not render"):
        formation_env.vector_env("case3", num_envs=2, render_mode="rgb_array")
    venv = formation_env.vector_env("case3", num_envs=2)
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        venv.step(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="a list of 2 seeds"):
        venv.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match=r"options\['reset_mask'\] must be a boolean numpy array of shape \(2,\)"):
        venv.reset(options={"reset_mask": [True, False]})
    with pytest.raises(ValueError, match=r"options\['initial_poses'\] must be a finite \(2, 3\) array"):
        venv.reset(options={"initial_poses": np.zeros((3, 3))})


def test_initial_poses_replace_the_start_of_the_copies_reset():
    venv = formation_env.vector_env("case3", num_envs=2)
    poses = np.array([[0.0, 0.5, 0.1], [0.0, 1.5, -0.1]])
    obs, _ = venv.reset(seed=0, options={"initial_poses": poses})
    np.testing.assert_allclose(obs[:, :, :2], np.broadcast_to(poses[:, :2], (2, 2, 2)), rtol=1e-6)


# ---------------------------------------------------------------------------------- SB3 VecEnv
def test_sb3_vec_env_ends_episodes_in_sb3s_way():
    from baselines.sb3_vec import SharedPolicyVecEnv

    vec = SharedPolicyVecEnv("case3", 2, start_noise=0.1, max_cycles=5)
    assert vec.num_envs == 4 and vec.observation_space.shape == (vec.venv.obs_dim,)
    assert vec.seed(7) == [7, 7, 8, 8]
    obs = vec.reset()
    single = formation_env.parallel_env(scenario="case3", start_noise=0.1, max_cycles=5)
    first, _ = single.reset(seed=8)
    np.testing.assert_array_equal(obs[2:], np.stack(list(first.values())))
    actions = np.zeros((4, 2), dtype=np.float32)
    for _ in range(4):
        obs, rewards, dones, infos = vec.step(actions)
        assert not dones.any() and infos == [{}] * 4 and rewards.dtype == np.float32
    obs, rewards, dones, infos = vec.step(actions)
    assert dones.all() and all(info["TimeLimit.truncated"] for info in infos)
    assert all(info["terminal_observation"].shape == obs[0].shape for info in infos)
    assert not np.array_equal(infos[0]["terminal_observation"], obs[0])  # obs is the next episode's first
    assert vec.get_attr("render_mode") == [None] * 4 and vec.env_is_wrapped(object, indices=[1]) == [False]
    with pytest.raises(ValueError, match=r"sub-env indices \[9\] out of range 0 … 3"):
        vec.get_attr("n", indices=[9])
    with pytest.raises(ValueError, match=r"actions must have shape \(4, 2\)"):
        vec.step(np.zeros((2, 2)))


def test_ppo_trains_through_the_sb3_vec_env():
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    from baselines.ppo import silence
    from baselines.sb3_vec import SharedPolicyVecEnv

    set_random_seed(0)
    vec = SharedPolicyVecEnv("case3", 2, start_noise=0.05, heading_noise=0.05, max_cycles=50, threads=1)
    vec.seed(0)
    model = silence(PPO("MlpPolicy", vec, n_steps=64, batch_size=64, n_epochs=1, verbose=0, device="cpu"))
    model.learn(total_timesteps=300)
    assert model.num_timesteps >= 300
    action, _ = model.predict(vec.reset(), deterministic=True)
    obs, rewards, dones, infos = vec.step(action)
    assert action.shape == (4, 2) and np.isfinite(obs).all() and np.isfinite(rewards).all()
    vec.close()


# ---------------------------------------------------------------------------------- benchmark
def test_throughput_vector_writes_both_envs_per_scenario(tmp_path, capsys):
    import json

    from benchmarks.cli import main

    argv = ["throughput", "--robots", "2", "--seconds", "0.01", "--vector", "--copies", "3", "--quiet",
            "--out", str(tmp_path)]
    assert main(argv) == 0
    records = json.loads((tmp_path / "throughput.json").read_text())
    assert [r["robots"] for r in records if "env" not in r] == [2]
    pairs = [(r["env"], r["scenario"], r["plant"], r["copies"]) for r in records if "env" in r]
    assert pairs == [("single", "case1.2", "dynamic", 1), ("vector", "case1.2", "dynamic", 3),
                     ("single", "case3", "kinematic", 1), ("vector", "case3", "kinematic", 3)]
    for r in records[1:]:
        assert r["threads"] == 1 and r["robot_steps_per_s"] > 0 and r["max_cycles"] <= 200
    assert "vector robot-steps/s" in capsys.readouterr().out


def test_vector_throughput_config_names_bad_fields():
    from benchmarks.throughput import VectorThroughputConfig

    for kwargs, message in ((dict(copies=0), r"copies must be an integer >= 1, got 0"),
                            (dict(scenarios="case3"), r"scenarios must be a non-empty"),
                            (dict(episode_seconds=-1.0), r"episode_seconds must be a positive")):
        with pytest.raises(ValueError, match=rf"^VectorThroughputConfig\.{message}"):
            VectorThroughputConfig(**kwargs)


def _feedback(layout):
    """A deterministic row-wise policy (the same numbers whatever the batch): drive along the consensus error."""
    err = layout.field("own", "error")

    def act(obs):
        e = np.asarray(obs, dtype=np.float64)[..., err]
        return np.stack([1.0 - 2.0 * e[..., 0], -4.0 * e[..., 1]], axis=-1)
    return act


@pytest.mark.parametrize("scenario, options", [
    ("case3", dict(start_noise=0.25, heading_noise=0.5)),
    ("case1.2", dict(start_noise=0.1)),
    # robots driven into each other end their episodes at different steps
    (dict(n=4, shape="grid", spacing=0.6, plant="kinematic", seed=2, start_noise=0.05),
     dict(start_noise=0.05, heading_noise=1.5, terminate_on_collision=True)),
])
def test_run_episodes_equals_run_episode_bit_for_bit(scenario, options):
    from formation_env.generator import generate_scenario
    from formation_env.rollout import run_episode, run_episodes

    sc = generate_scenario(**scenario, duration=6.0) if isinstance(scenario, dict) else scenario
    seeds = [3, 4, 5, 6]
    venv = formation_env.vector_env(sc, num_envs=len(seeds), **options)
    act = _feedback(venv.layout)
    if isinstance(scenario, dict):  # towards the team's centre: contacts
        pos = venv.layout.field("own", "position")

        def act(obs, base=act):
            p = np.asarray(obs, dtype=np.float64)[..., pos]
            towards = p.mean(axis=-2, keepdims=True) - p
            return np.stack([np.full(p.shape[:-1], 1.0), 0.5 * towards[..., 1]], axis=-1)
    logs = run_episodes(venv, act, seeds)
    env = formation_env.parallel_env(scenario=sc, **options)
    agents = env.possible_agents

    def single(observations):
        actions = act(np.stack([observations[a] for a in agents]))
        return dict(zip(agents, actions))
    lengths = set()
    for seed, log in zip(seeds, logs):
        ref = run_episode(env, single, seed=seed)
        lengths.add(ref.steps)
        for field in ("times", "poses", "leader", "offsets", "actions", "rewards", "collided", "saturated"):
            a, b = getattr(ref, field), getattr(log, field)
            assert a.shape == b.shape and _bits(a) == _bits(b), (seed, field)
    if isinstance(scenario, dict):
        assert len(lengths) > 1, lengths  # the early ends were exercised


def test_state_is_the_single_envs_properties():
    venv = formation_env.vector_env("case1.2", num_envs=2, start_noise=0.2)
    envs = [formation_env.parallel_env(scenario="case1.2", start_noise=0.2) for _ in range(2)]
    obs, _ = venv.reset(seed=[7, 8])
    for env, seed in zip(envs, (7, 8)):
        env.reset(seed=seed)
    rng = np.random.default_rng(0)
    for _ in range(3):
        u = rng.uniform(-0.2, 0.2, size=(2, venv.n, 2))
        venv.step(u)
        for c, env in enumerate(envs):
            env.step(dict(zip(env.possible_agents, u[c])))
        poses, leader, offsets, applied = venv.state()
        for c, env in enumerate(envs):
            for got, want in ((poses[c], env.poses), (leader[c], env.leader_pose), (offsets[c], env.offsets),
                              (applied[c], env.last_action)):
                assert _bits(got) == _bits(want)
    with pytest.raises(RuntimeError, match="reset"):
        formation_env.vector_env("case3", num_envs=1).state()


def test_run_episodes_refuses_what_it_cannot_batch():
    from formation_env.rollout import run_episodes

    with pytest.raises(ValueError, match="one seed per copy"):
        run_episodes(formation_env.vector_env("case3", num_envs=2), lambda o: np.zeros((*o.shape[:-1], 2)), [1])
    for mode in (AutoresetMode.SAME_STEP, AutoresetMode.DISABLED):
        with pytest.raises(ValueError, match="NEXT_STEP"):
            run_episodes(formation_env.vector_env("case3", num_envs=1, autoreset_mode=mode),
                         lambda o: np.zeros((*o.shape[:-1], 2)), [1])
    with pytest.raises(ValueError, match="batched"):
        run_episodes(formation_env.vector_env("case3", num_envs=1, **WORLD), lambda o: np.zeros((*o.shape[:-1], 2)),
                     [1])
