"""The vector env as a batched TorchRL environment: E copies of a scenario as one ``EnvBase`` of batch [E].

``FormationTorchRLEnv(scenario, num_envs=E, **options)`` wraps :class:`~formation_env.vector.FormationVectorEnv`
(the same options, numbers and seeds; TorchRL is an optional dependency, in the ``dev`` extra) in
TorchRL's multi-agent layout, one group ``robot`` of the n robots, as VMAS does:

- ``("robot", "action")`` (E, n, 2) float32, bounded by each robot's action bounds;
- ``("robot", "observation")`` (E, n, D) float32; ``("robot", "reward")`` (E, n, 1) float32;
- ``("robot", "collision")`` (E, n) bool and ``("robot", "obstacle_clearance")`` (E, n) float32 [m], the
  infos of the step;
- ``done``, ``terminated``, ``truncated`` (E, 1) bool: the robots of a copy finish together.

Resets follow TorchRL's convention: ``reset()`` starts every copy, and a ``"_reset"`` entry (E, 1)
starts only the copies it marks (``rollout(..., break_when_any_done=False)`` and the collectors do
this for the copies that finished); the others keep their state. ``set_seed(s)`` seeds copy ``e``
with ``s + e`` at the next full reset (the vector env's convention; later resets continue each
copy's generator). Everything runs on the CPU in NumPy.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .scenario import Scenario
from .vector import FormationVectorEnv

try:
    with warnings.catch_warnings():  # torchrl warns when its optional C++ extension does not load
        warnings.simplefilter("ignore")
        from tensordict import TensorDict, TensorDictBase
        from torchrl.data import Bounded, Categorical, Composite, Unbounded
        from torchrl.envs import EnvBase
except ImportError as exc:  # pragma: no cover - depends on the installation
    raise ImportError("formation_env.torchrl_env needs torchrl and tensordict (pip install -e '.[dev]', or "
                      "pip install torchrl tensordict)") from exc

__all__ = ["GROUP", "FormationTorchRLEnv"]

GROUP = "robot"
"""The group key of the robots' entries."""


class FormationTorchRLEnv(EnvBase):
    """E copies of a scenario as one TorchRL env of batch size [E] (see the module docstring).

    Parameters
    ----------
    scenario : a ``Scenario``, a registered name or a TOML path
    num_envs : E, the copies (≥ 1)
    device : the tensors' device (the simulation runs on the CPU either way)
    **options : the options of :class:`~formation_env.vector.FormationVectorEnv` (``plant``,
        ``max_cycles``, ``start_noise``, …; ``autoreset_mode`` is TorchRL's and cannot be given)
    """

    batch_locked = True

    def __init__(self, scenario: Scenario | str | Path, num_envs: int, *, device: str | torch.device = "cpu",
                 **options: Any) -> None:
        if "autoreset_mode" in options:
            raise ValueError("FormationTorchRLEnv resets the copies itself (TorchRL's '_reset'); do not pass "
                             "autoreset_mode")
        vec = FormationVectorEnv(scenario, num_envs=num_envs, autoreset_mode="Disabled", **options)
        super().__init__(device=device, batch_size=torch.Size([vec.num_envs]))
        self.vector = vec
        e, n, d = vec.num_envs, vec.n, vec.obs_dim
        box = vec.single_action_space
        low = torch.as_tensor(np.broadcast_to(box.low, (e, n, 2)).copy(), device=self.device)
        high = torch.as_tensor(np.broadcast_to(box.high, (e, n, 2)).copy(), device=self.device)

        def group(**specs: Any) -> Composite:
            return Composite({GROUP: Composite(specs, shape=(e, n), device=self.device)}, shape=(e,),
                             device=self.device)

        self.action_spec = group(action=Bounded(low, high, shape=(e, n, 2), dtype=torch.float32,
                                                device=self.device))
        self.observation_spec = group(
            observation=Unbounded(shape=(e, n, d), dtype=torch.float32, device=self.device),
            collision=Categorical(2, shape=(e, n), dtype=torch.bool, device=self.device),
            obstacle_clearance=Unbounded(shape=(e, n), dtype=torch.float32, device=self.device))
        self.reward_spec = group(reward=Unbounded(shape=(e, n, 1), dtype=torch.float32, device=self.device))
        flag = Categorical(2, shape=(e, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(e,),
                                   device=self.device)
        self._seed: int | None = None
        # the latest observation and infos of every copy (arrays never written after they are returned)
        self._obs = np.zeros((e, n, d), dtype=np.float32)
        self._collision = np.zeros((e, n), dtype=bool)
        self._clearance = np.zeros((e, n), dtype=np.float32)

    def _keep(self, obs: np.ndarray, info: dict[str, Any], rows: np.ndarray | None = None) -> None:
        """Hold the vector env's ``obs`` and infos, of every copy or (``rows``) of those marked (into
        fresh arrays: the tensors of earlier outputs share the old ones' memory)."""
        collision, clearance = info["collision"], info["obstacle_clearance"].astype(np.float32)
        if rows is None:
            self._obs, self._collision, self._clearance = obs, collision, clearance
            return
        self._obs, self._collision, self._clearance = (
            np.where(rows.reshape(-1, *[1] * (old.ndim - 1)), new, old)
            for new, old in ((obs, self._obs), (collision, self._collision), (clearance, self._clearance)))

    # ------------------------------------------------------------------ TorchRL's hooks
    def _set_seed(self, seed: int | None) -> None:
        self._seed = None if seed is None else int(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        e = self.vector.num_envs
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(e).cpu().numpy().astype(bool)
        if mask is None or mask.all():
            self._keep(*self.vector.reset(seed=self._seed))
            self._seed = None  # a seed starts one run of episodes; later resets continue the generators
        elif mask.any():
            self._keep(*self.vector.reset(options={"reset_mask": mask}), rows=mask)
        flags = torch.zeros((e, 1), dtype=torch.bool, device=self.device)
        return self._out(None, flags, flags.clone())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action")).detach().cpu().numpy()
        obs, reward, terminated, truncated, info = self.vector.step(action)
        self._keep(obs, info)
        return self._out(reward, torch.as_tensor(terminated, device=self.device)[:, None],
                         torch.as_tensor(truncated, device=self.device)[:, None])

    def _out(self, reward: np.ndarray | None, terminated: torch.Tensor, truncated: torch.Tensor) -> TensorDictBase:
        entries = {"observation": torch.as_tensor(self._obs, device=self.device),
                   "collision": torch.as_tensor(self._collision, device=self.device),
                   "obstacle_clearance": torch.as_tensor(self._clearance, device=self.device)}
        if reward is not None:
            entries["reward"] = torch.as_tensor(reward[..., None], dtype=torch.float32, device=self.device)
        return TensorDict({GROUP: TensorDict(entries, batch_size=(self.vector.num_envs, self.vector.n)),
                           "done": terminated | truncated, "terminated": terminated, "truncated": truncated},
                          batch_size=self.batch_size, device=self.device)

    def _close(self, *args: Any, **kwargs: Any) -> None:
        self.vector.close()
