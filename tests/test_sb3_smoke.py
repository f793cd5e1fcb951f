"""The environment trains with mainstream tooling: stable-baselines3 PPO on the batched vector env, one
policy shared by every robot (``baselines.sb3_vec.SharedPolicyVecEnv``)."""

import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.utils import set_random_seed

from baselines.ppo import silence
from baselines.sb3_vec import SharedPolicyVecEnv


def _vec_env(copies=2, seed=0):
    vec = SharedPolicyVecEnv("case3", copies, start_noise=0.05, heading_noise=0.05)
    set_random_seed(seed)
    vec.seed(seed)
    return vec


@pytest.mark.slow
def test_ppo_smoke_run_on_case3():
    vec = _vec_env()
    assert vec.num_envs == 2 * 2  # two robots per copy
    model = silence(PPO("MlpPolicy", vec, n_steps=64, batch_size=64, n_epochs=1, verbose=0, device="cpu"))
    model.learn(total_timesteps=300)
    assert model.num_timesteps >= 300
    obs = vec.reset()
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (4, 2) and np.all(np.isfinite(action))
    obs, rewards, dones, infos = vec.step(action)
    assert obs.shape == (4, vec.observation_space.shape[0]) and np.all(np.isfinite(rewards))
    vec.close()


def test_copies_play_different_seeded_episodes():
    obs = _vec_env(copies=2, seed=3).reset()
    assert not np.allclose(obs[0], obs[2])  # copy 0 robot_0 vs copy 1 robot_0
    again = _vec_env(copies=2, seed=3).reset()
    np.testing.assert_array_equal(obs, again)
