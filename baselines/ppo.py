"""PPO with one policy shared by every robot, through stable-baselines3 on the batched vector env.

The file reads top to bottom: the configuration, the environments, the policy wrapper used at
evaluation and benchmark time, evaluation, the training callback (progress bar, periodic evaluation,
best-model checkpoint), the learning-curve figure, and :func:`train`.

Parameter sharing: :class:`baselines.sb3_vec.SharedPolicyVecEnv` steps ``n_envs`` copies of the
scenario as one batch (:func:`formation_env.vector_env`) and makes every robot of every copy one
sub-environment, so one PPO policy acts for all of them. stable-baselines3 counts one *timestep* per
robot transition (``n_envs · n_robots`` per env step); a truncated episode (``max_cycles``) is
bootstrapped (``TimeLimit.truncated``), a terminated one is not.

Seeding: ``set_random_seed(seed)`` seeds Python, numpy and torch before the policy is built, and
``vec.seed(seed)`` seeds the copies at the first reset (copy i gets ``seed + i``); ``PPO(seed=...)``
is not used, so the policy draws from the generators seeded here. Evaluation runs in its own env on
a fixed seed set with the deterministic policy, so it draws from no training RNG: two runs with the
same configuration give the same numbers.

Outputs (under ``out``): ``best_model.zip`` (lowest evaluation mean consensus error among
collision-free evaluations; while none is collision-free, the lowest overall), ``last_model.zip``,
``evaluations.json`` (configuration, zero-action reference, every evaluation, the best one) and
``learning_curve.png``. Every file is written atomically.

Training on a scenario family (one policy per plant, rollouts on Ray workers) is
:func:`baselines.ppo_family.train_ppo_family`; its settings are :class:`PPOFamilyConfig` (the keys
:data:`FAMILY_KEYS` of a family spec's ``[training.ppo]`` table), and :meth:`PPOPolicy.load` reads
its folder too.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from formation_env.dynamics import PLANTS, setpoint_torques
from formation_env.env import FormationEnv
from formation_env.layout import ObsLayout
from formation_env.numbers import check_choice, check_int, check_range, check_real
from formation_env.registry import resolve_scenario
from formation_env.rollout import EpisodeLog, episode_metrics, run_episode, run_episodes
from formation_env.scenario import Scenario
from formation_env.vector import FormationVectorEnv
from wmr_infra.files import atomic_path, atomic_write_json

if TYPE_CHECKING:
    from matplotlib.figure import Figure
    from stable_baselines3.common.vec_env import VecEnv

__all__ = ["FAMILY_KEYS", "INTERFACES", "LanePlan", "PLOT_INTERVAL_S", "PPOConfig", "PPOFamilyConfig",
           "PPOHyperparameters", "PPOPolicy", "TrainResult", "evaluate", "make_env", "make_eval_env", "make_vec_env",
           "plot_learning_curve", "train", "velocity_torques", "zero_action_policy"]

logger = logging.getLogger(__name__)

PLOT_INTERVAL_S = 30.0
"""Least wall time [s] between two redrawings of ``learning_curve.png`` during training (drawing it
costs about as much as an evaluation); ``evaluations.json`` is rewritten at every evaluation and the
figure once more at the end."""

INTERFACES: tuple[str, ...] = ("direct", "velocity")
"""What a policy's actions are: the env's own actions (``"direct"``), or body-velocity set-points
``(v_d, ω_d)`` [m/s, rad/s] of a torque-level robot that the fixed inner loop
:func:`formation_env.dynamics.setpoint_torques` turns into wheel torques (``"velocity"``)."""


# ----------------------------------------------------------------------------------- configuration
@dataclass(frozen=True, kw_only=True)
class PPOHyperparameters:
    """PPO's hyperparameters shared by :class:`PPOConfig` and :class:`PPOFamilyConfig` (keyword-only;
    ``n_steps``, per sub-env and rollout, is each configuration's own)."""

    learning_rate: float = 3e-4
    n_minibatches: int = 8
    n_epochs: int = 10
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    net_arch: tuple[int, ...] = (64, 64)


@dataclass(frozen=True)
class PPOConfig(PPOHyperparameters):
    """Everything that defines a PPO training run; the defaults are the shipped training setup.

    Attributes
    ----------
    scenario : registered scenario name (``"case3"``, …) or path of a TOML scenario file
    timesteps : training budget in robot transitions (stable-baselines3 timesteps); the run stops at
        the first rollout boundary at or past it
    seed : seed of the policy initialisation, of PPO's sampling and of the training episodes
    n_envs : concatenated copies of the environment (each contributes one sub-env per robot)
    out : output directory (created, parents included)
    eval_every : timesteps between evaluations (taken at the next rollout boundary)
    eval_episodes : episodes per evaluation, on the fixed seeds ``eval_seed … eval_seed + E − 1``
    eval_seed : first seed of the evaluation set (independent of ``seed``, so runs with different
        training seeds are compared on the same episodes)
    start_noise : half-width [m] of the uniform noise on the start positions of every episode,
        training and evaluation alike (the env option of the same name)
    heading_noise : half-width [rad] of the uniform noise on the start headings
    learning_rate, n_steps, n_epochs, gamma, gae_lambda, clip_range, ent_coef, vf_coef, max_grad_norm :
        PPO's hyperparameters (``n_steps`` per sub-env and rollout)
    n_minibatches : minibatches per epoch; the minibatch size is derived
    net_arch : hidden layer sizes of the policy and of the value network (separate networks)
    torch_threads : torch CPU threads during training (restored afterwards)

    Derived (computed, not arguments)
    ---------------------------------
    scenario_name : the scenario's own name
    n_robots : robots in the scenario (sub-envs per copy)
    n_sub_envs : ``n_envs · n_robots``, the width of the vectorised env
    rollout_size : ``n_steps · n_sub_envs`` transitions per policy update
    minibatch_size : ``rollout_size // n_minibatches``
    eval_seeds : the fixed evaluation seeds
    """

    scenario: str = "case3"
    timesteps: int = 2_000_000
    seed: int = 0
    n_envs: int = 8
    out: Path = Path("out/ppo")
    eval_every: int = 50_000
    eval_episodes: int = 10
    eval_seed: int = 1000
    start_noise: float = 0.25
    heading_noise: float = 0.5
    n_steps: int = 256
    torch_threads: int = 1
    # case-study defaults that differ from the shared hyperparameters' (keyword-only like those)
    learning_rate: float = field(default=6e-4, kw_only=True)
    n_epochs: int = field(default=5, kw_only=True)
    gamma: float = field(default=0.95, kw_only=True)

    scenario_name: str = field(init=False)
    n_robots: int = field(init=False)
    n_sub_envs: int = field(init=False)
    rollout_size: int = field(init=False)
    minibatch_size: int = field(init=False)
    eval_seeds: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        owner = "PPOConfig"
        for name in ("n_envs", "eval_episodes", "torch_threads"):
            object.__setattr__(self, name, check_int(owner, name, getattr(self, name), 1))
        for name in ("seed", "eval_seed"):
            object.__setattr__(self, name, check_int(owner, name, getattr(self, name), 0))
        _check_shared_fields(self, owner)
        if not isinstance(self.scenario, (str, Path)) or not str(self.scenario):
            raise ValueError(f"scenario must be a scenario name or a TOML path, got {self.scenario!r}")
        scenario = resolve_scenario(self.scenario)  # ValueError / OSError on a bad name or file
        set_ = object.__setattr__
        set_(self, "scenario", str(self.scenario))
        set_(self, "out", Path(self.out))
        set_(self, "scenario_name", scenario.name)
        set_(self, "n_robots", scenario.n)
        set_(self, "n_sub_envs", self.n_envs * scenario.n)
        set_(self, "rollout_size", self.n_steps * self.n_sub_envs)
        set_(self, "minibatch_size", self.rollout_size // self.n_minibatches)
        set_(self, "eval_seeds", tuple(range(self.eval_seed, self.eval_seed + self.eval_episodes)))
        if self.minibatch_size < 2:
            raise ValueError(f"minibatch size n_steps·n_envs·robots // n_minibatches = {self.minibatch_size} "
                             "is below 2; raise n_steps or n_envs")

    def to_dict(self) -> dict[str, Any]:
        """The configuration, derived values included, as JSON-ready values."""
        out = dataclasses.asdict(self)
        out["out"] = str(self.out)
        out["net_arch"] = list(self.net_arch)
        out["eval_seeds"] = list(self.eval_seeds)
        return out


def _check_shared_fields(cfg: Any, owner: str) -> None:
    """Validate (and convert in place) the fields PPOConfig and PPOFamilyConfig share: the budget,
    the evaluation interval, the start noise and PPO's hyperparameters."""
    set_ = object.__setattr__
    for name in ("timesteps", "eval_every", "n_steps", "n_minibatches", "n_epochs"):
        set_(cfg, name, check_int(owner, name, getattr(cfg, name), 1))
    for name in ("start_noise", "heading_noise", "ent_coef", "vf_coef"):
        set_(cfg, name, check_real(owner, name, getattr(cfg, name), non_negative=True))
    for name in ("learning_rate", "clip_range", "max_grad_norm"):
        set_(cfg, name, check_real(owner, name, getattr(cfg, name), positive=True))
    for name in ("gamma", "gae_lambda"):
        set_(cfg, name, check_range(owner, name, getattr(cfg, name), 0.0, 1.0))
    try:
        arch = () if isinstance(cfg.net_arch, (str, bytes)) else tuple(cfg.net_arch)
    except TypeError:
        arch = ()
    if not arch:
        raise ValueError(f"{owner}.net_arch must be a non-empty sequence of layer widths, got {cfg.net_arch!r}")
    set_(cfg, "net_arch", tuple(check_int(owner, f"net_arch[{i}]", w, 1) for i, w in enumerate(arch)))


@dataclass(frozen=True)
class LanePlan:
    """The lanes of one plant's family training: each lane is one env of a fixed team size.

    Attributes
    ----------
    team_sizes : robots of each lane (ascending); every team size of the training scenarios has a lane
    n_sub_envs : ``sum(team_sizes)``, the width of the vectorised env (one sub-env per robot)
    rollout_size : ``n_steps · n_sub_envs`` transitions per policy update
    minibatch_size : ``rollout_size // n_minibatches``
    """

    team_sizes: tuple[int, ...]
    n_sub_envs: int
    rollout_size: int
    minibatch_size: int

    def lanes_of(self, size: int) -> int:
        """Lanes of team size ``size``."""
        return self.team_sizes.count(size)

    def to_dict(self) -> dict[str, Any]:
        return {"team_sizes": list(self.team_sizes), "n_sub_envs": self.n_sub_envs,
                "rollout_size": self.rollout_size, "minibatch_size": self.minibatch_size}


@dataclass(frozen=True)
class PPOFamilyConfig(PPOHyperparameters):
    """The ``[training.ppo]`` settings of a family training run (:func:`baselines.ppo_family.train_ppo_family`).

    Attributes
    ----------
    timesteps : training budget of each plant's policy in robot transitions; a plant's run stops at
        the first rollout boundary at or past it (a resumed run trains up to it)
    lanes : envs stepped in parallel per plant, spread over the training scenarios' team sizes in
        proportion to their scenario counts, at least one lane per team size (so a plant may get more);
        with Ray, each worker steps ``lanes / workers`` of them per round trip
    learning_rate, n_steps, n_epochs, gamma, gae_lambda, clip_range, ent_coef, vf_coef, max_grad_norm :
        PPO's hyperparameters (``n_steps`` per sub-env and rollout)
    n_minibatches : minibatches per epoch; the minibatch size is derived from the lane plan
    net_arch : hidden layer sizes of the policy and of the value network (separate networks)
    eval_every : timesteps between evaluations (taken at the next rollout boundary)
    validation : V, training scenarios of each plant held out of training to choose the best model
    test_curve : T, test scenarios of each plant evaluated for the learning curve (never for choosing)
    start_noise : half-width [m] of the uniform noise on the training episodes' start positions
    heading_noise : half-width [rad] of the noise on their start headings
    interface : what the torque-level (dynamic-plant) policy outputs. ``"velocity"`` (default): body
        velocity set-points ``(v_d, ω_d)`` within the kinematic bounds, which the fixed one-step
        inverse-dynamics map :func:`formation_env.dynamics.setpoint_torques` (the inner loop DLPC
        uses too) turns into wheel torques, so the policy learns the same task as on the kinematic
        plant; ``"direct"``: the wheel torques themselves. The kinematic plant's actions are
        velocities either way (see :data:`INTERFACES`)

    The derived values depend on the family: :meth:`plan` gives the lanes, the rollout and the
    minibatch size of a plant's training scenarios.
    """

    timesteps: int = 1_000_000
    lanes: int = 32
    n_steps: int = 128
    eval_every: int = 50_000
    validation: int = 4
    test_curve: int = 4
    start_noise: float = 0.25
    heading_noise: float = 0.5
    interface: str = "velocity"

    def __post_init__(self) -> None:
        owner = "PPOFamilyConfig"
        _check_shared_fields(self, owner)
        check_choice(owner, "interface", self.interface, INTERFACES)
        object.__setattr__(self, "lanes", check_int(owner, "lanes", self.lanes, 1))
        object.__setattr__(self, "validation", check_int(owner, "validation", self.validation, 1))
        object.__setattr__(self, "test_curve", check_int(owner, "test_curve", self.test_curve, 0))

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any] | None) -> PPOFamilyConfig:
        """The configuration of a ``[training.ppo]`` table; ``ValueError`` names an unknown key or a bad value."""
        settings = dict(settings or {})
        unknown = sorted(set(settings) - set(FAMILY_KEYS))
        if unknown:
            raise ValueError(f"unknown PPO family setting(s) {unknown}; known: {sorted(FAMILY_KEYS)}")
        return cls(**settings)

    def plan(self, counts: Mapping[int, int]) -> LanePlan:
        """The lanes for training scenarios with ``counts`` (team size → number of scenarios).

        Every team size gets one lane; the other ``lanes − sizes`` lanes go to the sizes in proportion
        to their counts (largest remainder, ties to the smaller team). Raises ``ValueError`` for no
        scenario or a minibatch below 2 transitions.
        """
        sizes = sorted(int(n) for n, c in counts.items() if c > 0)
        if not sizes:
            raise ValueError("no training scenario to plan lanes for")
        total, extra = sum(counts[n] for n in sizes), max(0, self.lanes - len(sizes))
        quota = {n: extra * counts[n] / total for n in sizes}
        lanes = {n: 1 + int(quota[n]) for n in sizes}
        left = extra - sum(int(q) for q in quota.values())
        for n in sorted(sizes, key=lambda n: (-(quota[n] - int(quota[n])), n))[:left]:
            lanes[n] += 1
        team_sizes = tuple(n for n in sizes for _ in range(lanes[n]))
        sub_envs = sum(team_sizes)
        rollout = self.n_steps * sub_envs
        plan = LanePlan(team_sizes, sub_envs, rollout, rollout // self.n_minibatches)
        if plan.minibatch_size < 2:
            raise ValueError(f"minibatch size n_steps·sub-envs // n_minibatches = {plan.minibatch_size} is below 2; "
                             "raise n_steps or lanes")
        return plan

    def to_dict(self) -> dict[str, Any]:
        """The settings as JSON-ready values."""
        out = dataclasses.asdict(self)
        out["net_arch"] = list(self.net_arch)
        return out


FAMILY_KEYS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(PPOFamilyConfig))
"""Keys of a family spec's ``[training.ppo]`` table: the fields of :class:`PPOFamilyConfig`."""


# ------------------------------------------------------------------------------------ environments
def make_env(cfg: PPOConfig) -> FormationEnv:
    """One parallel env of the configured scenario with randomised start poses."""
    return FormationEnv(cfg.scenario, start_noise=cfg.start_noise, heading_noise=cfg.heading_noise, threads=1)


def make_eval_env(cfg: PPOConfig) -> FormationEnv | FormationVectorEnv:
    """The env of the policy's evaluations: one vector-env copy per evaluation seed stepped as one batch
    in the ideal world (the episodes of :func:`make_env`'s env; see :func:`evaluate` on round-off),
    else that env."""
    venv = FormationVectorEnv(cfg.scenario, num_envs=len(cfg.eval_seeds), start_noise=cfg.start_noise,
                              heading_noise=cfg.heading_noise, threads=1)
    if venv.batched:
        return venv
    venv.close()
    return make_env(cfg)


def make_vec_env(cfg: PPOConfig) -> VecEnv:
    """The seeded, vectorised training env: every robot of ``n_envs`` copies (one batch) is one sub-env."""
    from .sb3_vec import SharedPolicyVecEnv

    vec = SharedPolicyVecEnv(cfg.scenario, cfg.n_envs, start_noise=cfg.start_noise, heading_noise=cfg.heading_noise,
                             threads=1)
    vec.seed(cfg.seed)  # copy i gets seed + i at the first reset; later resets continue each copy's RNG
    return vec


# ---------------------------------------------------------------------------------- policy wrapper
class PPOPolicy:
    """A trained PPO model acting on the env's observation dict (all robots in one batched call).

    Parameters
    ----------
    model : a stable-baselines3 ``PPO`` model or policy (see :meth:`load` to read one from a file); a
        :class:`~baselines.ppo_policy.FormationPolicy` (family training) acts in [−1, 1], scaled here
        by its ``action_high`` to the env's bounds, or with its ``interface = "velocity"`` to body
        velocity set-points that :func:`formation_env.dynamics.setpoint_torques` turns into the
        torque-level plant's wheel torques (:meth:`check_env` gives it the robot's model)
    deterministic : act with the mean of the Gaussian policy (default) instead of sampling
    """

    def __init__(self, model: Any, deterministic: bool = True) -> None:
        space = model.observation_space
        if getattr(space, "shape", None) is None or len(space.shape) != 1:
            raise ValueError(f"the PPO model's observation space must be a flat Box, got {space}")
        self.model = model
        self.deterministic = bool(deterministic)
        self.obs_dim = int(space.shape[0])
        self.action_space = model.action_space
        # a FormationPolicy (family training) acts in [-1, 1] and carries the env's bounds
        net = getattr(model, "policy", model)
        high = getattr(net, "action_high", None)
        self.action_high = None if high is None else np.asarray(high, dtype=np.float32)
        self.interface = getattr(net, "interface", "direct")
        self._inner: tuple[Scenario, slice] | None = None  # the env's scenario and own-velocity columns
        self._extra = 0  # trailing columns of the env's observation the model was not trained with
        self._mean: tuple[Any, tuple | None] = (None, None)  # (the policy network, _mean_action_net of it)

    def _mean_actions(self, batch: np.ndarray) -> np.ndarray | None:
        """The deterministic actions of a diagonal-Gaussian policy on the CPU, (N, 2), as ``predict``
        computes them (the mean, clipped to the model's action space), without its per-call checks and
        distribution; None where that does not apply (sampling, another policy, another device)."""
        if not self.deterministic:
            return None
        net = getattr(self.model, "policy", self.model)
        if net is not self._mean[0]:  # (looked up once per network)
            self._mean = (net, _mean_action_net(net))
        if self._mean[1] is None:
            return None
        import torch

        low, high = self._mean[1]
        net.set_training_mode(False)  # as predict does (dropout, batch norm)
        with torch.inference_mode():
            features = net.extract_features(torch.as_tensor(batch), net.pi_features_extractor)
            mean = net.action_net(net.mlp_extractor.forward_actor(features)).numpy()
        return np.clip(mean, low, high)

    @classmethod
    def load(cls, path: str | Path, env: FormationEnv | None = None, deterministic: bool = True) -> PPOPolicy:
        """Load a model saved by :func:`train` (or any SB3 ``PPO.save``); ``path`` may be the training
        folder, whose ``best_model.zip`` (else ``last_model.zip``) is then loaded, or the folder of a
        family run (:func:`baselines.ppo_family.train_ppo_family`), whose ``<env.plant>/`` policy is
        then loaded (``env`` required: it picks the plant).

        Raises ``FileNotFoundError`` for a missing file or a plant the family run did not train,
        ``ValueError`` for a file that is not a readable PPO model, a family folder without ``env`` and,
        when ``env`` is given, for observation or action spaces that do not match the env's.
        """
        from stable_baselines3 import PPO

        path = Path(path)
        if path.is_dir():  # a training folder (formation-train ppo --out DIR): its best model, else its last
            found = [path / f for f in ("best_model.zip", "last_model.zip") if (path / f).is_file()]
            trained = [p for p in PLANTS if any((path / p / f).is_file() for f in ("best_model.zip", "last_model.zip"))]
            if not found and trained:  # a family folder: one policy per plant
                if env is None:
                    raise ValueError(f"{path} holds one PPO policy per plant ({', '.join(trained)}); pass env= to "
                                     "pick the policy of its plant")
                if env.plant not in trained:
                    raise FileNotFoundError(f"{path}: no PPO policy for the {env.plant} plant (no "
                                            f"{env.plant}/best_model.zip); this family run trained "
                                            f"{', '.join(trained)} only")
                return cls.load(path / env.plant, env=env, deterministic=deterministic)
            if not found:
                raise FileNotFoundError(f"{path}: a folder without best_model.zip or last_model.zip")
            path = found[0]
        if not path.exists() and path.with_suffix(".zip").is_file():
            path = path.with_suffix(".zip")  # SB3 saves "name" as "name.zip"
        if not path.exists():
            raise FileNotFoundError(f"PPO model file not found: {path}")
        if not path.is_file():
            raise ValueError(f"{path}: not a readable stable-baselines3 PPO model (not a file)")
        try:
            model = PPO.load(path, device="cpu")
        except Exception as exc:  # SB3 raises zip, pickle, torch and key errors alike for a bad file
            raise ValueError(f"{path}: not a readable stable-baselines3 PPO model "
                             f"({type(exc).__name__}: {exc})") from exc
        policy = cls(model, deterministic=deterministic)
        if env is not None:
            policy.check_env(env)
        logger.debug("loaded PPO model %s (observation size %d)", path, policy.obs_dim)
        return policy

    def check_env(self, env: FormationEnv) -> None:
        """Raise ``ValueError`` if ``env``'s observation size or action bounds differ from the model's."""
        if env.scenario.heterogeneous:
            raise ValueError(f"scenario {env.scenario.name!r} has robots of different parameters or bounds; a PPO "
                             "policy acts for identical robots")
        agent = env.possible_agents[0]
        size = int(env.observation_space(agent).shape[0])
        lay = env.layout
        base = ObsLayout(lay.neighbours, lay.obstacles, lay.nearby).size
        if size != self.obs_dim and base == self.obs_dim:  # an imperfect world's extra blocks follow the rest
            logger.info("the PPO model was trained without the env's message ages / obstacle velocities; it acts "
                        "on the first %d values of each observation", base)
            self._extra = size - base
        else:
            self._check_obs_dim(size, "the environment")
        ours, theirs = self.action_space, env.action_space(agent)
        low, high = (ours.low, ours.high) if self.action_high is None else (-self.action_high, self.action_high)
        their_low, their_high, what = theirs.low, theirs.high, "the environment"
        if self.interface == "velocity":  # set-points within the kinematic bounds, torques by the inner loop
            if env.plant != "dynamic":
                raise ValueError("the PPO model acts through the velocity interface of the torque-level plant; the "
                                 f"environment's plant is {env.plant!r}")
            sc = env.scenario
            self._inner = (sc, lay.field("own", "velocity"))
            their_high = sc.bounds.action_high("kinematic")
            their_low, what = -their_high, "the environment's velocity set-points"
        same = ours.shape == their_low.shape and np.allclose(low, their_low) and np.allclose(high, their_high)
        if not same:
            raise ValueError(f"action space mismatch: the PPO model acts in [{low.tolist()}, "
                             f"{high.tolist()}], {what} in [{their_low.tolist()}, "
                             f"{their_high.tolist()}] (trained on another plant or bounds?)")

    def _check_obs_dim(self, size: int, source: str) -> None:
        if size != self.obs_dim:
            raise ValueError(f"observation size mismatch: the PPO model expects {self.obs_dim} values per "
                             f"robot, {source} gives {size} (trained on a scenario with other "
                             "neighbour/obstacle slots?)")

    def reset(self) -> None:
        """Start of an episode: nothing to clear (the MLP policy has no memory)."""

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Actions for every robot in ``observations`` (float32, shape (2,), inside the action space)."""
        agents = list(observations)
        if not agents:
            return {}
        rows = [np.asarray(observations[a], dtype=np.float32).reshape(-1) for a in agents]
        if self._extra:
            rows = [row[:row.size - self._extra] if row.size == self.obs_dim + self._extra else row for row in rows]
        for agent, row in zip(agents, rows):
            self._check_obs_dim(row.size, f"the observation of {agent}")
        actions = self._actions(np.stack(rows))
        return {a: actions[i] for i, a in enumerate(agents)}

    def act_batch(self, observations: np.ndarray) -> np.ndarray:
        """Actions (…, 2) float32 of observations (…, D) (e.g. a vector env's (E, n, D)): what :meth:`act`
        gives each robot, in one call."""
        obs = np.asarray(observations, dtype=np.float32)
        if obs.ndim < 1:
            raise ValueError(f"observations must end with the observation axis, got shape {obs.shape}")
        if self._extra and obs.shape[-1] == self.obs_dim + self._extra:
            obs = obs[..., :self.obs_dim]
        self._check_obs_dim(obs.shape[-1], "the observations")
        lead = obs.shape[:-1]
        return self._actions(np.ascontiguousarray(obs.reshape(-1, self.obs_dim))).reshape(*lead, 2)

    def _actions(self, batch: np.ndarray) -> np.ndarray:
        """Actions (N, 2) float32 of the checked observations (N, D) float32."""
        actions = self._mean_actions(batch)
        if actions is None:
            actions, _ = self.model.predict(batch, deterministic=self.deterministic)
        actions = np.asarray(actions, dtype=np.float32)
        if self.action_high is not None:
            actions = actions * self.action_high
        if self.interface == "velocity":
            if self._inner is None:
                raise ValueError("a PPO model of the velocity interface needs the env's robot model: load it with "
                                 "PPOPolicy.load(path, env=env) or call check_env(env) first")
            actions = velocity_torques(batch, actions, *self._inner).astype(np.float32)
        return actions

    __call__ = act


def _mean_action_net(net: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """The action bounds (low, high) when ``net`` is an SB3 actor-critic on the CPU whose deterministic
    action is the mean of a diagonal Gaussian (no squashing), so :meth:`PPOPolicy.act` may compute it
    directly; else None."""
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy

    if not isinstance(net, ActorCriticPolicy) or getattr(net, "squash_output", False) \
            or type(net.action_dist) is not DiagGaussianDistribution or net.device.type != "cpu":
        return None
    space = net.action_space
    return space.low, space.high


def velocity_torques(observations: np.ndarray, setpoints: np.ndarray, scenario: Scenario,
                     velocity: slice) -> np.ndarray:
    """The velocity interface (:data:`INTERFACES`): wheel torques (n, 2) [N·m] that take each robot from
    its observed (v, ω) (the ``velocity`` columns of ``observations`` (n, D)) to its set-point
    ``setpoints`` (n, 2) [m/s, rad/s] (:func:`formation_env.dynamics.setpoint_torques` with the
    scenario's robot, step and torque bound)."""
    now = np.asarray(observations)[:, velocity].astype(np.float64)
    points = np.asarray(setpoints, dtype=np.float64)
    return setpoint_torques(now[:, 0], now[:, 1], points[:, 0], points[:, 1], scenario.robot, scenario.dt,
                            scenario.bounds.torque)


def zero_action_policy(observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The reference policy of the acceptance test: every robot stands still (zero action)."""
    return {a: np.zeros(2, dtype=np.float32) for a in observations}


# -------------------------------------------------------------------------------------- evaluation
def _episode_return(log: EpisodeLog) -> float:
    """Undiscounted return of one robot, averaged over the robots."""
    return float(log.rewards.sum(axis=0).mean())


def evaluate(policy: Any, env: FormationEnv | FormationVectorEnv, seeds: tuple[int, ...]) -> dict[str, Any]:
    """Run one episode per seed with ``run_episode`` and summarise ``episode_metrics``; with a batched
    :class:`~formation_env.vector.FormationVectorEnv` of one copy per seed and a :class:`PPOPolicy`,
    all episodes at once (:func:`~formation_env.rollout.run_episodes`). The env's numbers are the
    single env's, but the policy's float32 matrix products over a batch of E·n rows may round
    differently from those over one episode's n rows, so the figures agree with episode-by-episode
    evaluation to round-off, amplified by however sensitive the closed loop is, not bit for bit.

    Returns ``mean_consensus_error`` (Eq. 38, leader term included; mean over episodes) [m],
    ``iae`` (the tables' metric per robot and axis, mean over episodes), ``iae_total`` (its sum over
    robots and axes), ``collisions`` (onsets, summed over episodes), ``return`` (per-robot return,
    mean over episodes), ``min_obstacle_clearance`` (over all episodes) [m] and ``episodes`` (seed,
    mean consensus error, collisions and return of each episode).
    """
    episodes, metrics = [], []
    if isinstance(env, FormationVectorEnv):
        if not isinstance(policy, PPOPolicy):
            raise TypeError(f"a vector env evaluates a PPOPolicy (its act_batch), got {type(policy).__name__}")
        logs = run_episodes(env, policy.act_batch, [int(s) for s in seeds])
    else:
        logs = (run_episode(env, policy, seed=int(seed)) for seed in seeds)
    for seed, log in zip(seeds, logs):
        m = episode_metrics(log)
        metrics.append(m)
        episodes.append({"seed": int(seed), "mean_consensus_error": m["mean_consensus_error"],
                         "collisions": m["collisions"], "return": _episode_return(log)})
    agents = list(metrics[0]["iae"])
    iae = {a: {ax: float(np.mean([m["iae"][a][ax] for m in metrics])) for ax in ("x", "y")} for a in agents}
    return {
        "mean_consensus_error": float(np.mean([e["mean_consensus_error"] for e in episodes])),
        "iae": iae,
        "iae_total": float(sum(v["x"] + v["y"] for v in iae.values())),
        "collisions": int(sum(e["collisions"] for e in episodes)),
        "return": float(np.mean([e["return"] for e in episodes])),
        "min_obstacle_clearance": float(min(m["min_obstacle_clearance"] for m in metrics)),
        "episodes": episodes,
    }


def _is_better(candidate: dict, best: dict | None) -> bool:
    """Collision-free beats colliding; then the lower mean consensus error wins."""
    if best is None:
        return True
    return _rank(candidate) < _rank(best)


def _rank(result: dict) -> tuple[bool, float]:
    return result["collisions"] > 0, result["mean_consensus_error"]


# ----------------------------------------------------------------------------------------- training
def silence(model: Any) -> Any:
    """Give an SB3 model a logger with no output (``verbose=0`` alone still makes SB3 create an empty
    log folder in the temporary directory at every ``learn``); returns the model."""
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def _save_model(model: Any, path: Path) -> None:
    with atomic_path(path, suffix=".zip") as tmp:
        model.save(tmp)


def _make_callback(cfg: PPOConfig, eval_env: FormationEnv | FormationVectorEnv, record: dict, progress: bool,
                   t0: float):
    """The SB3 callback of a run: progress bar, evaluation at rollout boundaries, best checkpoint."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class EvalCallback(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=cfg.timesteps, desc=f"PPO {cfg.scenario_name}", unit="step",
                            disable=not progress, dynamic_ncols=True, mininterval=1.0)
            self.next_eval = 0
            self.plotted = -PLOT_INTERVAL_S  # wall time [s] of the last learning-curve figure

        def _on_rollout_start(self) -> None:
            if self.model.num_timesteps >= self.next_eval:
                self.run_evaluation()

        def _on_step(self) -> bool:
            self.bar.update(min(self.training_env.num_envs, max(0, cfg.timesteps - self.bar.n)))
            return True

        def _on_training_end(self) -> None:
            evaluations = record["evaluations"]
            if not evaluations or evaluations[-1]["timesteps"] != self.model.num_timesteps:
                self.run_evaluation()
            self.bar.close()

        def run_evaluation(self) -> None:
            t = int(self.model.num_timesteps)
            # wall time [s] of the run when the policy evaluated had trained t timesteps (the curve's time axis)
            result = {"timesteps": t, "wall_time_s": time.perf_counter() - t0,
                      **evaluate(PPOPolicy(self.model), eval_env, cfg.eval_seeds)}
            record["evaluations"].append(result)
            improved = _is_better(result, record["best"])
            if improved:
                record["best"] = {k: v for k, v in result.items() if k != "episodes"}
                _save_model(self.model, cfg.out / "best_model.zip")
            record["wall_time_s"] = now = time.perf_counter() - t0
            plot = now - self.plotted >= PLOT_INTERVAL_S
            _write_record(cfg, record, plot=plot)
            if plot:
                self.plotted = now
            best = record["best"]
            self.next_eval = t + cfg.eval_every
            self.bar.set_postfix_str(f"eval error {result['mean_consensus_error']:.3f} m, "
                                     f"collisions {result['collisions']}, "
                                     f"best {best['mean_consensus_error']:.3f} m @ {best['timesteps']:,}")
            logger.info("t=%d: eval mean consensus error %.4f m, IAE %.3f, collisions %d, return %.2f%s", t,
                        result["mean_consensus_error"], result["iae_total"], result["collisions"],
                        result["return"], " (best)" if improved else "")

    return EvalCallback()


def _write_record(cfg: PPOConfig, record: dict, plot: bool = True) -> None:
    atomic_write_json(cfg.out / "evaluations.json", record)
    if plot:
        plot_learning_curve(record, cfg.out / "learning_curve.png")


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` produced.

    Attributes
    ----------
    config : the run's configuration
    best_model, last_model, log, learning_curve : paths of the written files
    best : the best evaluation (timesteps and summary figures, no per-episode list)
    last : the final evaluation
    zero_action : the zero-action policy on the same evaluation seeds
    timesteps : timesteps actually trained (a whole number of rollouts)
    wall_time_s : wall-clock duration of the run [s]
    """

    config: PPOConfig
    best_model: Path
    last_model: Path
    log: Path
    learning_curve: Path
    best: dict
    last: dict
    zero_action: dict
    timesteps: int
    wall_time_s: float


def train(cfg: PPOConfig, progress: bool = True) -> TrainResult:
    """Train a shared PPO policy as configured by ``cfg`` and write the outputs under ``cfg.out``."""
    import stable_baselines3
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    t0 = time.perf_counter()
    cfg.out.mkdir(parents=True, exist_ok=True)
    eval_env = make_env(cfg)
    record: dict[str, Any] = {
        "config": cfg.to_dict(),
        "versions": {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__},
        "zero_action": evaluate(zero_action_policy, eval_env, cfg.eval_seeds),
        "evaluations": [],
        "best": None,
        "finished": False,
        "wall_time_s": 0.0,
    }
    logger.info("zero-action policy: mean consensus error %.4f m on seeds %s",
                record["zero_action"]["mean_consensus_error"], list(cfg.eval_seeds))

    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.torch_threads)
    vec = policy_env = None
    try:
        policy_env = make_eval_env(cfg)
        set_random_seed(cfg.seed)  # Python, numpy and torch
        vec = make_vec_env(cfg)
        model = PPO("MlpPolicy", vec, learning_rate=cfg.learning_rate, n_steps=cfg.n_steps,
                    batch_size=cfg.minibatch_size, n_epochs=cfg.n_epochs, gamma=cfg.gamma,
                    gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range, ent_coef=cfg.ent_coef,
                    vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm,
                    policy_kwargs={"net_arch": list(cfg.net_arch)}, device="cpu", verbose=0)
        silence(model)
        model.learn(total_timesteps=cfg.timesteps, callback=_make_callback(cfg, policy_env, record, progress, t0))
        _save_model(model, cfg.out / "last_model.zip")
    finally:
        torch.set_num_threads(threads)
        if vec is not None:
            vec.close()
        if policy_env is not None:
            policy_env.close()
        eval_env.close()

    record["wall_time_s"] = time.perf_counter() - t0
    record["finished"] = True
    _write_record(cfg, record)
    last = {k: v for k, v in record["evaluations"][-1].items() if k != "episodes"}
    zero = {k: v for k, v in record["zero_action"].items() if k != "episodes"}
    return TrainResult(config=cfg, best_model=cfg.out / "best_model.zip", last_model=cfg.out / "last_model.zip",
                       log=cfg.out / "evaluations.json", learning_curve=cfg.out / "learning_curve.png",
                       best=record["best"], last=last, zero_action=zero, timesteps=int(model.num_timesteps),
                       wall_time_s=record["wall_time_s"])


# ---------------------------------------------------------------------------------- learning curve
def plot_learning_curve(record: dict, path: str | Path | None = None) -> Figure:
    """Two panels against timesteps: evaluation mean consensus error and evaluation return.

    ``record`` is the content of ``evaluations.json``; the zero-action reference is drawn dashed and
    the best evaluation marked. Returns the Figure and writes a PNG atomically when ``path`` is given.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import EngFormatter

    evals = record["evaluations"]
    t = np.array([e["timesteps"] for e in evals], dtype=float)
    err = np.array([e["mean_consensus_error"] for e in evals])
    ret = np.array([e["return"] for e in evals])
    hit = np.array([e["collisions"] > 0 for e in evals], dtype=bool)
    zero = record.get("zero_action")
    best = record.get("best")
    cfg = record.get("config", {})

    fig = Figure(figsize=(7.0, 5.0), dpi=100)
    FigureCanvasAgg(fig)
    ax_err, ax_ret = fig.subplots(2, 1, sharex=True)
    ax_err.plot(t, err, color="#1f77b4", marker="o", markersize=3, linewidth=1.2, label="PPO (deterministic)")
    if hit.any():
        ax_err.plot(t[hit], err[hit], linestyle="none", marker="x", color="#d62728", markersize=6,
                    label="evaluation with a collision")
    if zero is not None:
        ax_err.axhline(zero["mean_consensus_error"], color="0.4", linestyle="--", linewidth=1.0, label="zero action")
        ax_ret.axhline(zero["return"], color="0.4", linestyle="--", linewidth=1.0, label="zero action")
    if best is not None:
        ax_err.plot([best["timesteps"]], [best["mean_consensus_error"]], marker="*", color="#ff7f0e",
                    markersize=11, linestyle="none", label=f"best: {best['mean_consensus_error']:.3f} m")
    if len(err) and np.all(err > 0):
        ax_err.set_yscale("log")
    ax_err.set_ylabel("mean consensus error [m]\n(Eq. 38, leader term)")
    ax_err.legend(fontsize="small", loc="upper right")
    ax_ret.plot(t, ret, color="#2ca02c", marker="o", markersize=3, linewidth=1.2, label="PPO (deterministic)")
    ax_ret.set_yscale("symlog", linthresh=1.0)
    ax_ret.set_ylabel("return per robot")
    ax_ret.set_xlabel("timesteps (robot transitions)")
    ax_ret.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax_ret.legend(fontsize="small", loc="lower right")
    for ax in (ax_err, ax_ret):
        ax.grid(True, color="0.9", linewidth=0.6)
        ax.set_axisbelow(True)
    seeds = cfg.get("eval_seeds", [])
    seed_text = f"seeds {seeds[0]}–{seeds[-1]}" if seeds else ""
    fig.suptitle(f"PPO on {cfg.get('scenario_name', '?')}: evaluation on {len(seeds)} episodes ({seed_text})",
                 fontsize="medium")
    fig.tight_layout()
    if path is not None:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png")
    return fig
