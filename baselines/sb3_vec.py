"""A stable-baselines3 ``VecEnv`` with parameter sharing on top of the formation vector env.

:class:`SharedPolicyVecEnv` turns every robot of every copy of a
:class:`~formation_env.vector.FormationVectorEnv` into one SB3 sub-env, so that one policy acts for
all of them: sub-env ``j = e·n + i`` is robot ``i`` of copy ``e`` (``num_envs = E·n``). SB3 counts one
timestep per robot transition. The copies step as one batch (see :mod:`formation_env.vector`).

SB3's conventions: :meth:`reset` returns the observations (E·n, D) float32 and keeps the infos in
``reset_infos``; ``step_wait`` returns observations, rewards (E·n,) float32, dones (E·n,) bool (a
copy's robots finish together) and one info dict per sub-env, which holds, on the step its episode
ended, ``"terminal_observation"`` (the robot's last observation; the returned one is the new
episode's first) and ``"TimeLimit.truncated"`` (True when the episode hit ``max_cycles``, not a
termination), so that PPO bootstraps the value of truncated episodes. The per-robot env infos of the
last step are the vector env's arrays in :attr:`SharedPolicyVecEnv.last_infos`.

Seeds: :meth:`seed` ``(s)`` makes the next :meth:`reset` seed copy ``e`` with ``s + e`` (SB3 passes
seeds at the next reset); later resets and auto-resets continue each copy's generator.
``get_attr``, ``set_attr`` and ``env_method`` reach the one vector env behind every sub-env (a value
or result for each index); ``env_is_wrapped`` is False for every sub-env.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from formation_env.scenario import Scenario
from formation_env.vector import FormationVectorEnv

__all__ = ["SharedPolicyVecEnv"]


class SharedPolicyVecEnv(VecEnv):
    """Every robot of ``n_envs`` copies of a scenario as one SB3 sub-env (module docstring).

    Parameters
    ----------
    scenario : as :class:`~formation_env.env.FormationEnv`
    n_envs : copies E of the scenario (each contributes one sub-env per robot)
    **options : the env's keyword arguments (``plant``, ``max_cycles`` and the fields of
        :class:`~formation_env.env.EnvConfig`); the vector env auto-resets in ``SAME_STEP`` mode
    """

    def __init__(self, scenario: str | Path | Scenario = "case3", n_envs: int = 1, **options: Any) -> None:
        if "autoreset_mode" in options:
            raise TypeError("SharedPolicyVecEnv resets in SB3's way (AutoresetMode.SAME_STEP); autoreset_mode "
                            "cannot be given")
        self.venv = FormationVectorEnv(scenario, num_envs=n_envs, autoreset_mode=AutoresetMode.SAME_STEP, **options)
        venv = self.venv
        self.n_copies, self.n_robots = venv.num_envs, venv.n
        act = venv.single_action_space
        if not (act.high == act.high[0]).all():
            raise ValueError(f"parameter sharing needs every robot of scenario {venv.scenario.name!r} to have the "
                             f"same action bounds, got {act.high.tolist()}")
        obs = venv.single_observation_space
        super().__init__(self.n_copies * self.n_robots, spaces.Box(obs.low[0], obs.high[0], dtype=np.float32),
                         spaces.Box(act.low[0], act.high[0], dtype=np.float32))
        self._copy_seeds: list[int | None] | None = None
        self._actions: np.ndarray | None = None
        self.last_infos: dict[str, Any] = {}

    # ------------------------------------------------------------------ SB3 API
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed the next :meth:`reset`: copy ``e`` gets ``seed + e``; returns each sub-env's copy seed."""
        if seed is None:
            self._copy_seeds = None
            return [None] * self.num_envs
        self._copy_seeds = [int(seed) + e for e in range(self.n_copies)]
        return [s for s in self._copy_seeds for _ in range(self.n_robots)]

    def reset(self) -> VecEnvObs:
        """Reset every copy (with the seeds of :meth:`seed`, once); observations (E·n, D) float32."""
        obs, infos = self.venv.reset(seed=self._copy_seeds)
        self._copy_seeds = None
        self.last_infos = infos
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        """Hold ``actions`` (E·n, 2) for :meth:`step_wait`."""
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2) (one per sub-env), got {actions.shape}")
        self._actions = actions.reshape(self.n_copies, self.n_robots, 2)

    def step_wait(self) -> VecEnvStepReturn:
        """Step every copy; returns observations, rewards, dones and infos of the E·n sub-envs."""
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        obs, rewards, terminated, truncated, infos = self.venv.step(self._actions)
        self._actions = None
        self.last_infos = infos
        n = self.n_robots
        ended = terminated | truncated
        step_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for e in np.flatnonzero(ended).tolist():
            final = infos["final_obs"][e]
            cut = bool(truncated[e] and not terminated[e])
            for i in range(n):
                step_infos[e * n + i] = {"terminal_observation": final[i], "TimeLimit.truncated": cut}
        return (obs.reshape(self.num_envs, -1), rewards.reshape(-1).astype(np.float32), np.repeat(ended, n),
                step_infos)

    def close(self) -> None:
        """Close the vector env."""
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The vector env's attribute ``attr_name``, once per index."""
        return [getattr(self.venv, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set ``attr_name`` on the vector env (shared by every sub-env, so every index gets it)."""
        self._indices(indices)
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Call ``method_name`` of the vector env once; its result for each index."""
        count = len(self._indices(indices))
        return [getattr(self.venv, method_name)(*method_args, **method_kwargs)] * count

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """False for every sub-env (no Gymnasium wrapper sits between SB3 and the vector env)."""
        return [False] * len(self._indices(indices))

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        """``indices`` (None: all; one int; or several) as a list, or ``ValueError`` for one out of range."""
        if indices is None:
            return list(range(self.num_envs))
        picked = [indices] if isinstance(indices, (int, np.integer)) else list(indices)
        bad = [i for i in picked if not 0 <= int(i) < self.num_envs]
        if bad:
            raise ValueError(f"sub-env indices {bad[:5]} out of range 0 … {self.num_envs - 1}")
        return [int(i) for i in picked]
