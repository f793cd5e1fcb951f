"""The environment trains with mainstream tooling: SuperSuit vectorisation + stable-baselines3 PPO."""

import numpy as np
import pytest
import supersuit as ss
from stable_baselines3 import PPO
from stable_baselines3.common.utils import set_random_seed

import formation_env


def _vec_env(copies=2, seed=0):
    par = formation_env.parallel_env(scenario="case3", start_noise=0.05, heading_noise=0.05)
    vec = ss.pettingzoo_env_to_vec_env_v1(par)
    vec = ss.concat_vec_envs_v1(vec, copies, num_cpus=0, base_class="stable_baselines3")
    set_random_seed(seed)
    vec.venv.reset(seed=seed)
    return vec


@pytest.mark.slow
def test_ppo_smoke_run_on_case3():
    vec = _vec_env()
    assert vec.num_envs == 2 * 2  # two robots per copy
    model = PPO("MlpPolicy", vec, n_steps=64, batch_size=64, n_epochs=1, verbose=0, device="cpu")
    model.learn(total_timesteps=300)
    assert model.num_timesteps >= 300
    obs = vec.reset()
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (4, 2) and np.all(np.isfinite(action))
    obs, rewards, dones, infos = vec.step(action)
    assert obs.shape == (4, vec.observation_space.shape[0]) and np.all(np.isfinite(rewards))
    vec.close()


def test_copies_play_different_seeded_episodes():
    vec = _vec_env(copies=2, seed=3)
    obs = vec.reset()
    assert not np.allclose(obs[0], obs[2])  # copy 0 robot_0 vs copy 1 robot_0
    again = _vec_env(copies=2, seed=3).reset()
    np.testing.assert_array_equal(obs, again)
