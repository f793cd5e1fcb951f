"""Formation control of nonholonomic wheeled mobile robots: a PettingZoo environment.

Quick use::

    import formation_env
    env = formation_env.parallel_env(scenario="case3")
    obs, infos = env.reset(seed=0)
    obs, rewards, terminations, truncations, infos = env.step(
        {a: env.action_space(a).sample() for a in env.agents})

    venv = formation_env.vector_env("case3", num_envs=1024)   # 1024 copies as one batch
    obs, infos = venv.reset(seed=0)                            # obs: (1024, n, obs_dim)
    obs, rewards, terminations, truncations, infos = venv.step(venv.action_space.sample())
"""

from .comms import CommsModel
from .disturbance import Disturbance
from .dynamics import PLANTS, BatchIntegrator, continuous_dynamics, discrete_step
from .env import EnvConfig, FormationEnv, env, parallel_env, raw_env
from .leader import LeaderProfile
from .motor import MotorModel
from .params import RobotParams
from .registry import make_scenario, resolve_scenario, scenario_names
from .scenario import Bounds, Obstacle, Scenario
from .sensing import SensingModel
from .vector import FormationVectorEnv, vector_env

__all__ = [
    "PLANTS",
    "BatchIntegrator",
    "Bounds",
    "CommsModel",
    "Disturbance",
    "EnvConfig",
    "FormationEnv",
    "FormationVectorEnv",
    "LeaderProfile",
    "MotorModel",
    "Obstacle",
    "RobotParams",
    "Scenario",
    "SensingModel",
    "continuous_dynamics",
    "discrete_step",
    "env",
    "make_scenario",
    "parallel_env",
    "raw_env",
    "resolve_scenario",
    "scenario_names",
    "vector_env",
]
