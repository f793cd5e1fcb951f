"""The env inside other RL libraries' own adapters (pinned in the dev extra): TorchRL's PettingZooWrapper and
RLlib's ParallelPettingZooEnv."""

import warnings

import pytest
import torch

import formation_env

with warnings.catch_warnings():  # torchrl warns that its C++ extension does not load with this torch
    warnings.simplefilter("ignore")
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs


def _spinning(td):
    """A policy that holds an uneven torque on every robot: the robots spin up until they leave the
    model's range and the episode terminates with ``out_of_range``."""
    td.set(("robot", "action"), torch.tensor([0.25, 0.2]).expand(3, 2).clone())
    return td


@pytest.mark.parametrize("plant", ["dynamic", "kinematic"])
def test_torchrl_wrapper_passes_its_spec_check_and_rolls_across_episode_ends(plant):
    env = PettingZooWrapper(env=formation_env.parallel_env(scenario="case1.2", plant=plant, max_cycles=5))
    assert env.group_map == {"robot": ["robot_0", "robot_1", "robot_2"]}
    check_env_specs(env)
    td = env.rollout(12, break_when_any_done=False)  # across two episode ends (auto-reset)
    assert td.batch_size == torch.Size([12])
    assert int(td["next", "truncated"].sum()) == 2
    assert torch.isfinite(td["next", "robot", "observation"]).all()


def test_torchrl_rollout_to_an_out_of_range_end():
    env = PettingZooWrapper(env=formation_env.parallel_env(scenario="case1.2", max_cycles=2000))
    td = env.rollout(2000, policy=_spinning, break_when_any_done=True)
    assert td.batch_size[0] < 2000  # ended by the model's range, not by the step limit
    assert bool(td["next", "terminated"][-1]) and not bool(td["next", "truncated"][-1])
    assert bool(td["next", "robot", "info", "out_of_range"][-1].all())
    assert not bool(td["next", "robot", "info", "out_of_range"][:-1].any())
    after = env.rollout(3, policy=_spinning, break_when_any_done=False)  # the wrapper resets and goes on
    assert after.batch_size == torch.Size([3])


@pytest.mark.parametrize("plant", ["dynamic", "kinematic"])
def test_batched_torchrl_env_passes_its_spec_check_and_resets_finished_copies(plant):
    from formation_env.torchrl_env import FormationTorchRLEnv

    env = FormationTorchRLEnv("case1.2", num_envs=3, plant=plant, max_cycles=5)
    assert env.batch_size == torch.Size([3])
    check_env_specs(env)
    td = env.rollout(12, break_when_any_done=False)  # every copy across two episode ends
    assert td.batch_size == torch.Size([3, 12])
    assert td["next", "robot", "observation"].shape == (3, 12, 3, env.vector.obs_dim)
    assert td["next", "robot", "reward"].shape == (3, 12, 3, 1)
    assert torch.equal(td["next", "truncated"][..., 0].sum(1), torch.tensor([2, 2, 2]))
    with pytest.raises(ValueError, match="autoreset_mode"):
        FormationTorchRLEnv("case1.2", num_envs=2, autoreset_mode="SameStep")


def test_batched_torchrl_env_gives_the_vector_envs_numbers():
    import numpy as np

    from formation_env.torchrl_env import FormationTorchRLEnv

    kw = dict(max_cycles=4, start_noise=0.2)
    env = FormationTorchRLEnv("case3", num_envs=2, **kw)
    vec = formation_env.vector_env("case3", num_envs=2, autoreset_mode="Disabled", **kw)
    env.set_seed(7)
    td = env.reset()
    obs, _ = vec.reset(seed=7)
    np.testing.assert_array_equal(td["robot", "observation"].numpy(), obs)
    rng = np.random.default_rng(0)
    for t in range(4):
        action = rng.uniform(-0.3, 0.3, (2, 2, 2)).astype(np.float32)
        td = env.step(td.set(("robot", "action"), torch.as_tensor(action)))["next"]
        obs, reward, _, truncated, info = vec.step(action)
        np.testing.assert_array_equal(td["robot", "observation"].numpy(), obs)
        np.testing.assert_allclose(td["robot", "reward"].numpy()[..., 0], reward, rtol=1e-6)
        np.testing.assert_array_equal(td["robot", "collision"].numpy(), info["collision"])
        np.testing.assert_array_equal(td["truncated"].numpy()[:, 0], truncated)
    assert td["done"].all()
    # one copy started again: its observation is a new episode's, the other's is kept
    kept = td["robot", "observation"][1].clone()
    td = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
    obs, _ = vec.reset(options={"reset_mask": np.array([True, False])})
    np.testing.assert_array_equal(td["robot", "observation"][0].numpy(), obs[0])
    assert torch.equal(td["robot", "observation"][1], kept)
    with pytest.raises(ValueError):
        env.step(td.set(("robot", "action"), torch.full((2, 2, 2), float("nan"))))


@pytest.mark.slow
def test_rllib_runs_one_ppo_iteration_with_one_shared_policy():
    import math

    import ray
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
    from ray.tune.registry import register_env

    def make(_config):
        return ParallelPettingZooEnv(formation_env.parallel_env(scenario="case3", max_cycles=20))

    register_env("formation_case3", make)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    try:
        config = (PPOConfig().environment("formation_case3").framework("torch")
                  .env_runners(num_env_runners=0)  # sample in the driver: one process
                  .training(train_batch_size=40, minibatch_size=20, num_epochs=1)
                  .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent, *args, **kwargs: "shared"))
        algo = config.build_algo()
        result = algo.train()
        algo.stop()
    finally:
        ray.shutdown()
    assert result["training_iteration"] == 1
    assert result["env_runners"]["num_env_steps_sampled_lifetime"] >= 40  # across episode ends (20 steps each)
    losses = result["learners"]["shared"]
    assert math.isfinite(losses["total_loss"]) and math.isfinite(losses["policy_loss"])
