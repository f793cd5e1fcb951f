"""The actor-critic of PPO on scenario families: observations normalised inside the policy, actions in [−1, 1].

Two things a family of teams needs that one case does not, both kept inside the saved model so that
``PPOPolicy.load`` and ``ppo:PATH`` need nothing beside the ``.zip``:

- :class:`ObservationNormalizer`, the policy's features extractor, standardises each observation
  column by running statistics (mean and variance over every robot transition seen in training,
  clipped to ±``clip``). The raw columns span metres of position, radians per second and unit-less
  masks; the policy sees them on one scale.
- :class:`FormationPolicy` acts in [−1, 1]² and carries ``action_high``, the bounds by which the
  action is scaled before it reaches the env (the dynamic plant's torques are bounded at a fraction
  of a newton metre: a unit-variance Gaussian in those units saturates nearly always), and its
  ``interface``: ``"direct"`` (the env's own actions) or ``"velocity"`` (torque-level plant: body
  velocity set-points within the kinematic bounds, turned into wheel torques by the fixed inner loop
  :func:`formation_env.dynamics.setpoint_torques`). Its exploration starts at SB3's default, a unit
  standard deviation, in the action's units, capped at the bound.

:func:`update_normalizer` folds a batch of observations into the statistics (Chan et al.'s
parallel update). The family trainer calls it between rollouts, never while a rollout is
collected or trained on, so the policy that collected a rollout is the one PPO's ratio compares with;
a new policy starts from the statistics of the first observations (the starts of every sub-env).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from .ppo import INTERFACES

__all__ = ["ObservationNormalizer", "FormationPolicy", "update_normalizer", "batch_moments"]


class ObservationNormalizer(BaseFeaturesExtractor):
    """(obs − mean) / √(var + ε), clipped to ±``clip``; ``mean``, ``var`` and ``count`` are buffers of
    the policy (saved with it, not trained). Starts as the identity (mean 0, variance 1, count 0).

    ε = 0.01 keeps the scale of a column that barely varies in training (a mask that is always 1, a
    speed that is 0 at every start) at most 10: a value it never took in training then reads as a
    large feature, not as an overflow."""

    def __init__(self, observation_space: spaces.Box, clip: float = 10.0, epsilon: float = 1e-2) -> None:
        size = int(np.prod(observation_space.shape))
        super().__init__(observation_space, features_dim=size)
        self.clip, self.epsilon = float(clip), float(epsilon)
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("var", torch.ones(size))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        x = observations.flatten(1).float()
        return ((x - self.mean) / torch.sqrt(self.var + self.epsilon)).clamp(-self.clip, self.clip)


def batch_moments(observations: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Mean, variance and count of a batch of flat observations (rows: transitions, any leading shape)."""
    x = np.asarray(observations, dtype=np.float64)
    x = x.reshape(-1, x.shape[-1])
    return x.mean(0), x.var(0), x.shape[0]


def update_normalizer(policy: torch.nn.Module, moments: tuple[np.ndarray, np.ndarray, int]) -> None:
    """Fold a batch's (mean, variance, count) into every :class:`ObservationNormalizer` of ``policy``."""
    mean_b, var_b, n_b = moments
    if n_b == 0:
        return
    for module in {id(m): m for m in policy.modules() if isinstance(m, ObservationNormalizer)}.values():
        n_a = float(module.count)
        mean_a, var_a = module.mean.double().numpy(), module.var.double().numpy()
        if n_a == 0:
            mean, var = mean_b, var_b
        else:
            total = n_a + n_b
            delta = mean_b - mean_a
            mean = mean_a + delta * n_b / total
            var = (var_a * n_a + var_b * n_b + delta ** 2 * n_a * n_b / total) / total
        module.mean.copy_(torch.as_tensor(mean, dtype=module.mean.dtype))
        module.var.copy_(torch.as_tensor(var, dtype=module.var.dtype))
        module.count.fill_(n_a + n_b)


class FormationPolicy(ActorCriticPolicy):
    """SB3's MLP actor-critic with :class:`ObservationNormalizer` and actions in [−1, 1]² scaled by
    ``action_high`` (the upper bounds, (2,), of what the actions are: the env's, or the velocity
    set-points' with ``interface="velocity"``, see :data:`baselines.ppo.INTERFACES`); both are constructor
    arguments, so SB3 saves them with the model (``policy_kwargs``)."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Box, lr_schedule: Any, *,
                 action_high: list[float], interface: str = "direct", **kwargs: Any) -> None:
        if interface not in INTERFACES:
            raise ValueError(f"FormationPolicy.interface must be one of {INTERFACES}, got {interface!r}")
        self.interface = interface
        kwargs.setdefault("features_extractor_class", ObservationNormalizer)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
        high = np.asarray(action_high, dtype=np.float64)
        if high.shape != action_space.shape or not np.all(np.isfinite(high)) or np.any(high <= 0):
            raise ValueError(f"FormationPolicy.action_high must be {action_space.shape[0]} positive bounds, "
                             f"got {action_high!r}")
        self.action_high = high
        # SB3's default exploration, a unit standard deviation, in the env's units (capped at the bound):
        # in [-1, 1] a unit deviation would be the whole range, e.g. ±2π rad/s of yaw rate
        if isinstance(getattr(self, "log_std", None), torch.nn.Parameter):
            with torch.no_grad():
                self.log_std.copy_(torch.as_tensor(np.log(np.minimum(1.0, 1.0 / high)), dtype=self.log_std.dtype))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "action_high": self.action_high.tolist(),
                "interface": self.interface}
