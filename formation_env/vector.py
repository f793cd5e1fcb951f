"""E copies of one scenario stepped as one batch: a Gymnasium 1.x ``VectorEnv`` of the formation env.

:func:`vector_env` (or :class:`FormationVectorEnv`) takes the arguments of
:class:`~formation_env.env.FormationEnv` plus ``num_envs`` (E) and ``autoreset_mode``. Copy ``e`` is
the env of that scenario with its own random generator; its numbers equal, bit for bit, those of a
``FormationEnv`` with the same options reset with the same seeds and stepped with the same actions
(episode ends and auto-resets included).

Arrays (n robots, D = ``obs_dim``)
---------------------------------
- actions (E, n, 2): each robot's action of the single env (float32 or float64); a wrong shape, a
  non-real dtype or a NaN/inf entry raises ``ValueError`` naming the copy and robot;
- observations (E, n, D) float32; rewards (E, n) float64;
- terminations, truncations (E,) bool: every robot of a copy finishes together;
- infos: a dict of arrays with a leading E, each key with its Gymnasium mask ``_key`` (E,) (all
  True): ``table_error`` (E, n, 2), ``obstacle_clearance``, ``collision``, ``saturated`` and
  ``out_of_range`` (E, n), and, with a communication model, ``messages`` (E, n) (object array of the
  single env's per-robot dicts).

Auto-reset (``autoreset_mode``, :class:`gymnasium.vector.AutoresetMode`)
-------------------------------------------------------------------------
- ``NEXT_STEP`` (default, Gymnasium's): the step after a copy finished resets it, ignores its
  actions and returns its first observation with reward 0 and both flags False;
- ``SAME_STEP``: a copy that finishes is reset in the same step; the returned observation is the new
  episode's, the last one is in ``infos["final_obs"]`` (object array (E,), an (n, D) array where
  ``infos["_final_obs"]``) and the last infos in ``infos["final_info"]`` (arrays (E, …) with masks);
- ``DISABLED``: nothing resets by itself; ``reset(options={"reset_mask": mask})`` resets the copies
  where the boolean (E,) ``mask`` is True, and stepping a finished copy raises ``RuntimeError``.

Seeds and start noise
---------------------
``reset(seed=s)`` seeds copy ``e`` with ``s + e`` (a list gives one seed per copy, Gymnasium's
convention); ``reset()`` and every auto-reset continue each copy's generator, as
``FormationEnv.reset()`` does. The env's ``start_noise`` and ``heading_noise`` are drawn per copy
from its generator at each of its resets. ``options={"initial_poses": poses}`` ((n, 3), or (E, n, 3)
per copy) replaces the start poses of the copies reset.

Batched and per-copy paths
--------------------------
In the ideal world (no ``comms``, ``sensing`` or ``disturbance`` model and no moving obstacles; a
``motor`` model is fine) all copies are one batch: one integrator call over all E·n robots and the
observations, rewards and infos of :class:`~formation_env.team.TeamKernel` over the leading E axis,
the functions the single env calls with E = 1. With any of those models the copies run as E
``FormationEnv`` objects stepped in a loop behind the same API: the same numbers, not the speed.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .env import FormationEnv, check_initial_poses
from .numbers import REAL_KINDS, check_int, real_array
from .scenario import Scenario
from .team import start_poses

__all__ = ["INFO_KEYS", "FormationVectorEnv", "vector_env"]

logger = logging.getLogger(__name__)

INFO_KEYS: tuple[str, ...] = ("table_error", "obstacle_clearance", "collision", "saturated", "out_of_range")
"""The per-robot infos of every step, as arrays with a leading E (``messages`` follows with comms)."""


def _autoreset_mode(value: Any) -> AutoresetMode:
    """``value`` as an :class:`AutoresetMode` (the enum or its value, e.g. ``"SameStep"``), else ``ValueError``."""
    if isinstance(value, AutoresetMode):
        return value
    try:
        return AutoresetMode(value)
    except ValueError:
        known = ", ".join(repr(m.value) for m in AutoresetMode)
        raise ValueError(f"autoreset_mode must be an AutoresetMode or one of {known}, got {value!r}") from None


class _Batched:
    """All copies as one batch (ideal world): states (E, n, nx), one kernel, one leader track."""

    def __init__(self, env: FormationEnv, num_envs: int) -> None:
        self.env, self.kernel, self.track = env, env._kernel, env._leader
        self.scenario, self.config, self.max_cycles = env.scenario, env.config, env.max_cycles
        n, e = env.n, num_envs
        self.x = np.zeros((e, n, env._nx))
        self.last = np.zeros((e, n, 2))  # the clipped inputs held over the last step (zeros after a reset)
        self.k = np.zeros(e, dtype=np.int64)
        self.rngs = [seeding.np_random(None)[0] for _ in range(e)]

    def reset(self, idx: np.ndarray, seeds: list[int | None], poses: np.ndarray | None) -> tuple:
        """Start the copies ``idx`` (seeding those with a seed; ``poses`` (len(idx), n, 3) or their start
        noise); returns their observations and infos."""
        cfg = self.config
        for j, (c, seed) in enumerate(zip(idx.tolist(), seeds)):
            if seed is not None:
                self.rngs[c] = seeding.np_random(seed)[0]
            self.x[c] = 0.0
            self.x[c, :, :3] = start_poses(self.scenario, cfg.start_noise, cfg.heading_noise, self.rngs[c]) \
                if poses is None else poses[j]
        self.last[idx] = 0.0
        self.k[idx] = 0
        x, last, k = self.x[idx], self.last[idx], self.k[idx]
        f = self._frame(x, last, k)
        obs = self.kernel.observe(f, self.track.messages[k])
        none = np.zeros(x.shape[:2], dtype=bool)
        return obs, self._infos(f, none, none)

    def step(self, idx: np.ndarray | slice, u: np.ndarray) -> tuple:
        """Step the copies ``idx`` under actions ``u`` (len(idx), n, 2); returns their observations,
        rewards, terminations, truncations and infos."""
        kernel = self.kernel
        clipped, saturated = kernel.clip(u)
        x = self.x[idx]
        diverged = self._advance(x, clipped)
        self.x[idx] = x
        self.last[idx] = clipped
        self.k[idx] += 1
        k = self.k[idx]
        f = self._frame(x, clipped, k)
        reward = kernel.reward(f, clipped)
        terminate = diverged.copy()
        if self.config.terminate_on_collision:
            terminate |= f["collided"].any(axis=-1)
        truncate = (k >= self.max_cycles) & ~terminate
        obs = kernel.observe(f, self.track.messages[k])
        out_of_range = np.repeat(diverged[:, None], x.shape[1], axis=1)
        return obs, reward, terminate, truncate, self._infos(f, saturated, out_of_range)

    def _advance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Step the copies' states ``x`` (E', n, nx) in place; the copies (E',) that left the model's range
        keep their state (and end their episode), the others step as in one batch."""
        try:
            x_next = self.kernel.integrate(x, u)
            ok = np.isfinite(x_next).all(axis=(1, 2))
        except FloatingPointError:  # some robot is too fast: find its copies one by one
            x_next, ok = np.empty_like(x), np.zeros(len(x), dtype=bool)
            for c in range(len(x)):
                try:
                    x_next[c] = self.kernel.integrate(x[c:c + 1], u[c:c + 1])[0]
                    ok[c] = np.isfinite(x_next[c]).all()
                except FloatingPointError:
                    pass
        if ok.all():
            x[...] = x_next
        else:
            logger.warning("copies %s left the model's range; ending their episodes", np.flatnonzero(~ok).tolist())
            x[ok] = x_next[ok]
        return ~ok

    def _frame(self, x: np.ndarray, applied: np.ndarray, k: np.ndarray) -> dict[str, Any]:
        """The kernel's frame of copies at states ``x`` after step ``k`` (E',) of their episodes."""
        track = self.track
        return self.kernel.frame(x, applied, self._offsets(k), track.poses[k], message=track.messages[k])

    def _offsets(self, k: np.ndarray) -> np.ndarray:
        """The formation offsets after steps ``k`` (E',) of the copies' episodes: (n, 2) when fixed,
        else (E', n, 2); the leader track extended that far."""
        track = self.track
        track.extend(int(k.max(initial=0)))
        return self.env._offsets0 if track.offsets is None else track.offsets[k]

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every copy's poses (E, n, 3), leader pose (E, 3), offsets Δ_i(t) (E, n, 2) and last clipped
        actions (E, n, 2), as :class:`FormationEnv`'s properties of those names give them (copies)."""
        k = self.k
        offsets = np.broadcast_to(self._offsets(k), self.last.shape)
        return self.x[..., :3].copy(), self.track.poses[k].copy(), np.array(offsets), self.last.copy()

    @staticmethod
    def _infos(f: dict[str, Any], saturated: np.ndarray, out_of_range: np.ndarray) -> dict[str, np.ndarray]:
        return {"table_error": f["table"], "obstacle_clearance": np.array(f["clearance"]),
                "collision": f["collided"], "saturated": saturated, "out_of_range": out_of_range}


class _PerCopy:
    """Every copy as its own :class:`FormationEnv` (the imperfect world), stepped in a loop."""

    def __init__(self, envs: list[FormationEnv]) -> None:
        self.envs = envs
        self.agents = envs[0].possible_agents
        self.keys = INFO_KEYS + (("messages",) if envs[0].scenario.comms is not None else ())

    def reset(self, idx: np.ndarray, seeds: list[int | None], poses: np.ndarray | None) -> tuple:
        """As :meth:`_Batched.reset`, each copy by its own env."""
        results = [self.envs[c].reset(seed=seed, options=None if poses is None else {"initial_poses": poses[j]})
                   for j, (c, seed) in enumerate(zip(idx.tolist(), seeds))]
        return self._stack([r[0] for r in results]), self._infos([r[1] for r in results])

    def step(self, idx: np.ndarray | slice, u: np.ndarray) -> tuple:
        """As :meth:`_Batched.step`, each copy by its own env."""
        copies = np.arange(len(self.envs))[idx].tolist()
        results = [self.envs[c].step(dict(zip(self.agents, a))) for c, a in zip(copies, u)]
        obs = self._stack([r[0] for r in results])
        reward = np.array([list(r[1].values()) for r in results], dtype=np.float64).reshape(len(copies), -1)
        terminate = np.array([any(r[2].values()) for r in results], dtype=bool)
        truncate = np.array([any(r[3].values()) for r in results], dtype=bool)
        return obs, reward, terminate, truncate, self._infos([r[4] for r in results])

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`_Batched.state`, from each copy's env."""
        envs = self.envs
        return (np.stack([e.poses for e in envs]), np.stack([e.leader_pose for e in envs]),
                np.stack([e.offsets for e in envs]), np.stack([e.last_action for e in envs]))

    def _stack(self, observations: list[dict]) -> np.ndarray:
        return np.stack([np.stack([o[a] for a in self.agents]) for o in observations])

    def _infos(self, infos: list[dict]) -> dict[str, np.ndarray]:
        out = {}
        for key in self.keys:
            if key == "messages":
                values = np.empty((len(infos), len(self.agents)), dtype=object)
                for c, info in enumerate(infos):
                    for i, a in enumerate(self.agents):
                        values[c, i] = info[a][key]
            else:
                values = np.array([[info[a][key] for a in self.agents] for info in infos])
            out[key] = values
        return out


class FormationVectorEnv(VectorEnv):
    """E copies of a formation scenario as one Gymnasium vector env (see the module docstring).

    Parameters
    ----------
    scenario, plant, max_cycles, **options : as :class:`~formation_env.env.FormationEnv` (an unknown
        option raises ``TypeError`` naming it); ``render_mode`` is not supported
    num_envs : number of copies E, ≥ 1
    autoreset_mode : an :class:`~gymnasium.vector.AutoresetMode` or its value (default ``NEXT_STEP``)

    Attributes
    ----------
    n, obs_dim : robots per copy and the length of one robot's observation
    batched : whether the copies run as one batch (the ideal world) or as E single envs
    single_observation_space : Box (n, D) float32 of one copy; ``observation_space`` (E, n, D)
    single_action_space : Box (n, 2) float32 of one copy; ``action_space`` (E, n, 2)
    """

    def __init__(self, scenario: str | Path | Scenario = "case3", num_envs: int = 1, plant: str | None = None,
                 max_cycles: int | None = None, autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 **options: Any) -> None:
        if "render_mode" in options:
            raise TypeError("FormationVectorEnv does not render; render a FormationEnv of the same scenario")
        self.num_envs = check_int("FormationVectorEnv", "num_envs", num_envs, 1)
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        first = FormationEnv(scenario, plant=plant, max_cycles=max_cycles, **options)
        sc = self.scenario = first.scenario
        self.plant, self.max_cycles, self.config = first.plant, first.max_cycles, first.config
        self.n, self.obs_dim, self.layout = first.n, first.obs_dim, first.layout
        self.possible_agents = first.possible_agents
        self.batched = sc.comms is None and sc.sensing is None and sc.disturbance is None and not sc.moving_obstacles
        if self.batched:
            self._copies: _Batched | _PerCopy = _Batched(first, self.num_envs)
        else:
            self._copies = _PerCopy([first] + [FormationEnv(sc, plant=self.plant, max_cycles=self.max_cycles,
                                                             **options) for _ in range(self.num_envs - 1)])
        low, high = first.layout.bounds()
        self.single_observation_space = spaces.Box(np.tile(low, (self.n, 1)), np.tile(high, (self.n, 1)),
                                                   dtype=np.float32)
        act_high = np.stack([first.action_space(a).high for a in self.possible_agents])
        self.single_action_space = spaces.Box(-act_high, act_high, dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**FormationEnv.metadata, "render_modes": [], "autoreset_mode": self.autoreset_mode}
        self.render_mode = None
        self._done = np.zeros(self.num_envs, dtype=bool)  # copies whose episode is over
        self._started = False

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every copy (or those of ``options["reset_mask"]``); ``seed`` as in the module docstring.
        Returns observations (E, n, D) and infos (arrays (E, …); with a mask, rows of the copies not
        reset are zero and their masks False)."""
        e = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * e
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + c for c in range(e)]
        elif isinstance(seed, (list, tuple)) and len(seed) == e:
            seeds = [None if s is None else check_int("reset", f"seed[{c}]", s, 0) for c, s in enumerate(seed)]
        else:
            raise ValueError(f"seed must be None, an integer or a list of {e} seeds (one per copy), got {seed!r}")
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"reset() options must be a dict, got {type(options).__name__}")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        poses = options.pop("initial_poses", None)
        if options:
            logger.warning("reset(): ignoring unknown option(s) %s; known: ['initial_poses', 'reset_mask']",
                           sorted(map(str, options)))
        if mask is None:
            mask = np.ones(e, dtype=bool)
        elif not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (e,) and mask.any()):
            raise ValueError(f"options['reset_mask'] must be a boolean numpy array of shape ({e},) with a True "
                             f"entry, got {mask!r}")
        idx = np.flatnonzero(mask)
        if poses is not None:
            poses = self._check_poses(poses, idx)
        obs_part, info_part = self._copies.reset(idx, [seeds[c] for c in idx], poses)
        self._done[idx] = False
        self._started = True
        if len(idx) == e:
            return obs_part, self._with_masks(info_part, mask)
        obs = np.zeros((e, self.n, self.obs_dim), dtype=np.float32)
        obs[idx] = obs_part
        return obs, self._with_masks(self._scatter(info_part, idx), mask)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every copy with ``actions`` (E, n, 2); returns observations (E, n, D), rewards (E, n),
        terminations (E,), truncations (E,) and infos (module docstring)."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        u = self._check_actions(actions)
        mode, done = self.autoreset_mode, self._done
        if not done.any():
            out = self._copies.step(slice(None), u)
        elif mode is AutoresetMode.DISABLED:
            raise RuntimeError(f"copies {np.flatnonzero(done).tolist()[:10]} have finished (autoreset_mode=DISABLED); "
                               "reset them with reset(options={'reset_mask': mask})")
        else:  # NEXT_STEP: the finished copies start again and ignore their actions
            out = self._step_and_reset(u, done)
        obs, reward, terminate, truncate, info = out
        finished = terminate | truncate
        infos = self._with_masks(info, np.ones(self.num_envs, dtype=bool))
        if mode is AutoresetMode.SAME_STEP and finished.any():
            idx = np.flatnonzero(finished)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for c in idx.tolist():
                final_obs[c] = obs[c]
            final_info = self._with_masks({k: v.copy() for k, v in info.items()}, finished)
            obs = obs.copy()
            obs[idx], reset_info = self._copies.reset(idx, [None] * len(idx), None)
            for key, value in reset_info.items():
                infos[key][idx] = value
            infos.update(final_obs=final_obs, _final_obs=finished.copy(), final_info=final_info,
                         _final_info=finished.copy())
            finished = np.zeros_like(finished)
        self._done = finished
        return obs, reward, terminate, truncate, infos

    def _step_and_reset(self, u: np.ndarray, done: np.ndarray) -> tuple:
        """NEXT_STEP with some copies finished: step the others, reset those (reward 0, flags False)."""
        e = self.num_envs
        obs = np.zeros((e, self.n, self.obs_dim), dtype=np.float32)
        reward = np.zeros((e, self.n))
        terminate, truncate = np.zeros(e, dtype=bool), np.zeros(e, dtype=bool)
        reset_idx, step_idx = np.flatnonzero(done), np.flatnonzero(~done)
        obs[reset_idx], reset_info = self._copies.reset(reset_idx, [None] * len(reset_idx), None)
        info = self._scatter(reset_info, reset_idx)
        if len(step_idx):
            obs[step_idx], reward[step_idx], terminate[step_idx], truncate[step_idx], step_info = \
                self._copies.step(step_idx, u[step_idx])
            for key, value in step_info.items():
                info[key][step_idx] = value
        return obs, reward, terminate, truncate, info

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every copy's robot poses ``[x_c, y_c, θ]`` (E, n, 3), leader pose (E, 3), formation offsets
        Δ_i(t) (E, n, 2) and the clipped actions of its last step (E, n, 2): the properties ``poses``,
        ``leader_pose``, ``offsets`` and ``last_action`` of E single envs, stacked (fresh arrays)."""
        if not self._started:
            raise RuntimeError("call reset() before state()")
        return self._copies.state()

    # ------------------------------------------------------------------ checks
    def _check_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as float64 (E, n, 2), or ``ValueError`` naming what is wrong."""
        if type(actions) is np.ndarray and actions.dtype.kind in REAL_KINDS:
            u = actions.astype(np.float64)
        else:
            u = real_array(actions, "actions")
        shape = (self.num_envs, self.n, 2)
        if u.shape != shape:
            raise ValueError(f"actions must have shape {shape} (copies, robots, 2), got shape {u.shape}")
        finite = np.isfinite(u).all(axis=-1)
        if not finite.all():
            c, i = np.argwhere(~finite)[0].tolist()
            raise ValueError(f"action of copy {c} robot_{i} contains NaN or inf: {u[c, i]!r}")
        return u

    def _check_poses(self, poses: Any, idx: np.ndarray) -> np.ndarray:
        """``options["initial_poses"]`` ((n, 3) for every copy, or (E, n, 3)) as (len(idx), n, 3)."""
        arr = real_array(poses, "options['initial_poses']")
        if arr.shape == (self.num_envs, self.n, 3):
            return np.stack([check_initial_poses(self.scenario, arr[c]) for c in idx.tolist()])
        return np.repeat(check_initial_poses(self.scenario, arr)[None], len(idx), axis=0)

    # ------------------------------------------------------------------ infos
    def _scatter(self, part: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, np.ndarray]:
        """Infos of the copies ``idx`` laid into zero arrays of all E copies."""
        out = {}
        for key, value in part.items():
            full = np.zeros((self.num_envs, *value.shape[1:]), dtype=value.dtype)
            if value.dtype == object:
                full[...] = None
            full[idx] = value
            out[key] = full
        return out

    @staticmethod
    def _with_masks(info: dict[str, Any], mask: np.ndarray) -> dict[str, Any]:
        """``info`` with Gymnasium's mask ``_key`` (E,) beside every key."""
        out: dict[str, Any] = {}
        for key, value in info.items():
            out[key] = value
            out[f"_{key}"] = mask.copy()
        return out

    def close_extras(self, **kwargs: Any) -> None:
        """Close the per-copy envs (nothing to release on the batched path)."""
        if isinstance(self._copies, _PerCopy):
            for env in self._copies.envs:
                env.close()


def vector_env(scenario: str | Path | Scenario = "case3", num_envs: int = 1, **kwargs: Any) -> FormationVectorEnv:
    """E = ``num_envs`` copies of ``scenario`` stepped as one batch; keyword arguments as
    :class:`FormationVectorEnv` (those of :class:`~formation_env.env.FormationEnv`, ``autoreset_mode``)."""
    return FormationVectorEnv(scenario, num_envs=num_envs, **kwargs)
