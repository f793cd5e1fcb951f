"""PPO trained on a scenario family: one shared policy per plant, rollouts collected by lanes on Ray workers.

**One policy per plant.** The kinematic plant acts with (v, ω), the dynamic plant with (τ_r, τ_l), so
:func:`train_ppo_family` trains one policy for each plant of the training scenarios, one after the
other, in ``out/kinematic/`` and ``out/dynamic/``. Every env is built with the run's
``max_neighbours`` and ``obstacle_slots`` (and ``env_options``), so every team gives observations of
one size, and a team whose in-degree exceeds ``max_neighbours`` is refused before training starts.

**Lanes.** stable-baselines3 needs a constant number of sub-envs; with parameter sharing every robot
is one sub-env. A *lane* is one env of a fixed team size: at every episode end it resets to a
scenario drawn, from its own seeded RNG, among the plant's training scenarios of that size, with an
episode seed from the same RNG. :meth:`~baselines.ppo.PPOFamilyConfig.plan` spreads the lanes over
the team sizes; the vectorised env is ``Σ lane team sizes`` sub-envs wide, lane after lane.

**Rollouts on Ray.** :class:`LaneVecEnv` is an SB3 ``VecEnv``. Its lanes are split into
``min(workers, lanes)`` :class:`LaneGroup` s, balanced by robots. With one worker the one group lives
in this process (no Ray). With K workers, K − 1 groups live in Ray actors (one CPU each,
single-threaded, the :mod:`wmr_infra.pool` conventions; started once for every plant) and the first
group in this process, which would otherwise only wait for the actors: ``step_async`` sends each
actor its rows of the action batch, ``step_wait`` steps this process's group and then gathers the
actors' rows, so one round trip carries all the robots of several lanes. The requests go over a
Unix socket to an actor on this node (a Ray call costs far more than the socket's round trip, and
a rollout makes one round trip per step and actor) and as Ray calls to one on another. An ended
episode is reported the SB3 way: ``terminal_observation`` and ``TimeLimit.truncated`` in the infos
of each of its robots, and the lane's next episode's first observation in place. The learner (PPO's
update, the policy forward pass of the rollouts) stays in this process. The global row order does
not depend on the grouping, and every draw is seeded by lane, so a run gives the same numbers with
any number of workers.

**Evaluation.** At t = 0, every ``eval_every`` timesteps (at the next rollout boundary) and at the
end, the deterministic policy runs one episode, from the nominal start poses, on each of ``validation``
training scenarios held out of the lanes (their mean final consensus error chooses
``best_model.zip`` among the trained evaluations, t > 0, the collision-free ones first) and of
``test_curve`` test scenarios (the learning curve only, never a choice); the episodes are spread
over the workers. The zero-action policy is evaluated once on the same scenarios as the reference.

**Files** under ``out``, each written atomically after every evaluation: ``<plant>/best_model.zip``,
``<plant>/last_model.zip`` (the model of the latest evaluation), ``training.json`` (the settings, the
splits by scenario name, content hash and generator parameters where known, the lane plans, every
evaluation, throughput) and ``learning_curve.png``. ``resume=True`` continues each plant from its
``last_model.zip`` up to ``timesteps`` (which may have been raised); the lanes of a resumed segment
draw from seeds of their own (seed, plant, lane, segment), so a resumed run is not the same draw as
an uninterrupted one. ``PPOPolicy.load(out, env=env)`` loads the policy of the env's plant.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import math
import os
import pickle
import secrets
import tempfile
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from formation_env.dynamics import PLANTS
from formation_env.env import EnvConfig, FormationEnv
from formation_env.numbers import check_int
from formation_env.rollout import episode_metrics, run_episode
from formation_env.scenario import Scenario
from wmr_infra.files import atomic_path, atomic_write_json, read_json
from wmr_infra.pool import ray_running, single_threaded

from .ppo import LanePlan, PPOFamilyConfig, PPOPolicy, silence, velocity_torques, zero_action_policy
from .selection import episode_summary, selection_rank

if TYPE_CHECKING:
    from matplotlib.figure import Figure
    from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

__all__ = ["PPOFamilyResult", "EnvSpec", "LaneSpec", "Lane", "LaneGroup", "LaneVecEnv", "UnitActions", "start_actors",
           "stop_actors", "train_ppo_family", "plot_family_curve", "RECORD", "CURVE", "BEST", "LAST"]

logger = logging.getLogger(__name__)

RECORD, CURVE, BEST, LAST = "training.json", "learning_curve.png", "best_model.zip", "last_model.zip"
"""The files of a family training folder (the models under ``<plant>/``)."""
_OWN_OPTIONS = ("max_neighbours", "obstacle_slots", "start_noise", "heading_noise")
"""EnvConfig options that the training run sets itself (not allowed in ``env_options``)."""
POLICY = "FormationPolicy: normalised observations, actions in [-1, 1], normalised rewards"
"""What the learner is (stored in the record: a folder trained otherwise is not resumed)."""


@dataclass(frozen=True)
class PPOFamilyResult:
    """What :func:`train_ppo_family` produced.

    Attributes
    ----------
    folder : the training folder
    models : plant → path of its ``best_model.zip``
    last_models : plant → path of its ``last_model.zip``
    record : the content of ``training.json``
    throughput : ``record["throughput"]``: timesteps per second and episodes per minute, per plant and overall
    """

    folder: Path
    models: Mapping[str, Path]
    last_models: Mapping[str, Path]
    record: dict[str, Any]
    throughput: dict[str, Any]


# ------------------------------------------------------------------------------------------- envs
@dataclass(frozen=True)
class EnvSpec:
    """How every env of a run is built: the fixed observation layout and the extra EnvConfig options.

    ``options``: sorted ``(key, value)`` pairs of :class:`~formation_env.EnvConfig` fields;
    ``interface``: what the learner's actions are (:data:`~baselines.ppo.INTERFACES`): with
    ``"velocity"`` the lanes turn body-velocity set-points into the torque-level plant's torques.
    """

    max_neighbours: int
    obstacle_slots: int
    options: tuple = ()
    interface: str = "direct"

    def make(self, scenario: Scenario, noise: tuple[float, float] = (0.0, 0.0)) -> FormationEnv:
        """An env of ``scenario`` with start noise ``noise`` = (positions [m], headings [rad])."""
        return FormationEnv(scenario, max_neighbours=self.max_neighbours, obstacle_slots=self.obstacle_slots,
                            start_noise=noise[0], heading_noise=noise[1], **dict(self.options))


@dataclass(frozen=True)
class LaneSpec:
    """One lane: the scenarios it draws from (one plant, one team size) and the seed of its RNG."""

    scenarios: tuple[Scenario, ...]
    seed: tuple[int, ...]

    @property
    def n(self) -> int:
        """Robots of the lane's team."""
        return self.scenarios[0].n


class Lane:
    """One env of a fixed team size that starts a new, drawn scenario at every episode end."""

    def __init__(self, spec: LaneSpec, env: EnvSpec, noise: tuple[float, float]) -> None:
        self.spec, self.n = spec, spec.n
        self._env_spec, self._noise = env, noise
        self._rng = np.random.default_rng(list(spec.seed))
        self._envs: dict[int, FormationEnv] = {}
        self.env: FormationEnv | None = None

    def reset(self) -> np.ndarray:
        """Start the next episode (drawn scenario, drawn seed); its first observations (n, obs_dim) float32."""
        i = int(self._rng.integers(len(self.spec.scenarios)))
        env = self._envs.get(i)
        if env is None:
            env = self._envs[i] = self._env_spec.make(self.spec.scenarios[i], self._noise)
        obs, _ = env.reset(seed=int(self._rng.integers(2**31 - 1)))
        self.env, self._agents = env, env.possible_agents
        self._error = env.layout.field("own", "error")
        self._velocity = env.layout.field("own", "velocity")
        self._return, self._steps, self._collisions = 0.0, 0, 0
        self._obs = np.stack(list(obs.values()))
        return self._obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, Any] | None]:
        """Step with ``actions`` (n, 2); returns observations (n, obs_dim), rewards (n,) and, at an
        episode end, the ended episode (``terminal_observation``, ``truncated``, figures), the
        observations then being the next episode's first ones."""
        env = self.env
        agents = self._agents
        if self._env_spec.interface == "velocity":  # set-points → wheel torques, from the measured (v, ω)
            actions = velocity_torques(self._obs, actions, env.scenario, self._velocity)
        obs, rewards, terminations, _, infos = env.step(dict(zip(agents, actions)))
        o = self._obs = np.stack(list(obs.values()))
        r = np.fromiter(rewards.values(), dtype=np.float32, count=self.n)
        self._return += float(r.mean())
        self._steps += 1
        self._collisions += sum(info["collision"] for info in infos.values())
        if env.agents:
            return o, r, None
        terminated = bool(terminations[agents[0]])
        end = {"terminal_observation": o, "truncated": not terminated, "scenario": env.scenario.name,
               "return": self._return, "steps": self._steps, "collision_steps": int(self._collisions),
               "final_consensus_error": float(np.linalg.norm(o[:, self._error], axis=1).mean())}
        return self.reset(), r, end

    def close(self) -> None:
        for env in self._envs.values():
            env.close()


def _episode(env_spec: EnvSpec, scenario: Scenario, policy: Any) -> dict[str, Any]:
    """One evaluation episode from the nominal start (seed 0) with ``policy`` (None: zero action)."""
    env = env_spec.make(scenario)
    try:
        act = zero_action_policy
        if policy is not None:
            act = PPOPolicy(policy, deterministic=True)
            act.check_env(env)  # the velocity interface takes the robot's model from the env
        log = run_episode(env, act, seed=0)
    finally:
        env.close()
    m = episode_metrics(log)
    return {"scenario": scenario.name, "final_consensus_error": m["final_consensus_error"],
            "mean_consensus_error": m["mean_consensus_error"], "collisions": int(m["collisions"]),
            "min_obstacle_clearance": float(m["min_obstacle_clearance"]), "steps": int(m["steps"]),
            "return": float(log.rewards.sum(axis=0).mean())}


class LaneGroup:
    """Several lanes stepped together, and evaluation episodes: what one worker (a Ray actor) holds.

    Parameters
    ----------
    remote : this group is a Ray actor (it then puts its thread pools at one thread)

    The lanes come with :meth:`configure` (again for each plant: an actor outlives a plant's training).
    """

    def __init__(self, remote: bool = False) -> None:
        if remote:
            single_threaded()
        self.lanes: list[Lane] = []
        self._slices: list[slice] = []
        self.size = 0
        self._env: EnvSpec | None = None
        self._evaluation: tuple[Scenario, ...] = ()
        self._obs: np.ndarray | None = None
        self._listener: Any = None

    def configure(self, lanes: Sequence[LaneSpec], env: EnvSpec | None, noise: tuple[float, float] = (0.0, 0.0),
                  evaluation: Sequence[Scenario] = ()) -> int:
        """Hold ``lanes`` (their rows lane after lane; the previous lanes are closed), built as ``env``
        says with start noise ``noise`` (positions [m], headings [rad]), and the scenarios
        :meth:`evaluate` runs, by index. Returns the group's rows."""
        self.close()
        self.lanes = [Lane(spec, env, noise) for spec in lanes]
        bounds = np.cumsum([0, *(lane.n for lane in self.lanes)])
        self._slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
        self.size = int(bounds[-1])
        self._env, self._evaluation = env, tuple(evaluation)
        self._obs = None
        return self.size

    def reset(self) -> np.ndarray:
        """Start every lane's next episode; observations (rows, obs_dim) float32."""
        self._obs = np.concatenate([lane.reset() for lane in self.lanes])
        return self._obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[int, dict]]]:
        """Step every lane with its rows of ``actions`` (rows, 2); returns observations (rows, obs_dim),
        rewards (rows,), dones (rows,) and the ended episodes as (lane index in the group, episode)."""
        obs = np.empty_like(self._obs)
        rewards = np.empty(self.size, dtype=np.float32)
        dones = np.zeros(self.size, dtype=bool)
        ends = []
        for k, (lane, rows) in enumerate(zip(self.lanes, self._slices)):
            obs[rows], rewards[rows], end = lane.step(actions[rows])
            if end is not None:
                dones[rows] = True
                ends.append((k, end))
        self._obs = obs
        return obs, rewards, dones, ends

    def evaluate(self, policy: Any, indices: Sequence[int]) -> list[dict[str, Any]]:
        """One deterministic episode of ``policy`` (an SB3 policy; None: zero action) on each of the
        evaluation scenarios ``indices``."""
        return [_episode(self._env, self._evaluation[i], policy) for i in indices]

    def close(self) -> None:
        """Close the lanes' envs."""
        for lane in self.lanes:
            lane.close()
        self.lanes = []

    # As a Ray actor: a direct channel to a driver on the same node (see _Remote).
    def node(self) -> str:
        """The Ray node this actor runs on."""
        import ray

        return ray.get_runtime_context().get_node_id()

    def open_channel(self, authkey: bytes) -> str:
        """Listen on a new Unix socket (clients authenticate with ``authkey``); returns its path."""
        from multiprocessing.connection import Listener

        self._listener = Listener(os.path.join(tempfile.mkdtemp(prefix="ppo-lanes-"), "socket"), family="AF_UNIX",
                                  authkey=authkey)
        return self._listener.address

    def serve(self) -> None:
        """Answer the ``(method, args)`` requests of the one client of :meth:`open_channel` with
        ``(True, result)`` or ``(False, error text)`` until it sends None or hangs up."""
        listener, self._listener = self._listener, None
        path = Path(listener.address)
        try:
            with listener.accept() as conn:
                while True:
                    try:
                        request = pickle.loads(conn.recv_bytes())
                    except EOFError:
                        break
                    if request is None:
                        break
                    method, args = request
                    try:
                        reply = (True, getattr(self, method)(*args))
                    except Exception as exc:  # sent back to the driver, which raises it there
                        reply = (False, f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")
                    conn.send_bytes(pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL))
        finally:
            listener.close()  # removes the socket file
            with contextlib.suppress(OSError):
                path.unlink(missing_ok=True)
                path.parent.rmdir()


def start_actors(workers: int) -> list[Any]:
    """``workers`` Ray actors of :class:`LaneGroup` (one CPU each; Ray must be initialised). Each runs
    two threads: :meth:`LaneGroup.serve` and Ray's calls (the setup of a channel)."""
    import ray

    actor = ray.remote(num_cpus=1, max_concurrency=2)(LaneGroup)
    return [actor.remote(True) for _ in range(check_int("start_actors", "workers", workers, 1))]


def stop_actors(actors: Sequence[Any]) -> None:
    """End the Ray actors of :func:`start_actors`."""
    if not actors:
        return
    import ray

    for a in actors:
        ray.kill(a)


class _Remote:
    """The driver's end of one actor: requests go over a Unix socket when the actor runs on this node
    (a Ray call costs far more than the socket's round trip, and a step makes one per actor), else as
    Ray calls. ``call`` sends a request, ``result`` waits for its answer; one request at a time."""

    def __init__(self, actor: Any, direct: bool = True) -> None:
        import ray

        self.actor, self.conn, self._serving = actor, None, None
        if direct and ray.get(actor.node.remote()) == ray.get_runtime_context().get_node_id():
            from multiprocessing.connection import Client

            key = secrets.token_bytes(32)
            address = ray.get(actor.open_channel.remote(key))
            self._serving = actor.serve.remote()
            self.conn = Client(address, family="AF_UNIX", authkey=key)

    def call(self, method: str, *args: Any) -> Any:
        if self.conn is None:
            return getattr(self.actor, method).remote(*args)
        self.conn.send_bytes(pickle.dumps((method, args), protocol=pickle.HIGHEST_PROTOCOL))
        return None

    def result(self, handle: Any) -> Any:
        import ray

        if self.conn is None:
            return ray.get(handle)
        try:
            ok, value = pickle.loads(self.conn.recv_bytes())
        except (EOFError, OSError):
            ray.get(self._serving)  # raises the actor's error
            raise RuntimeError("a lane worker closed its channel") from None
        if not ok:
            raise RuntimeError(f"a lane worker failed: {value}")
        return value

    def close(self) -> None:
        """Close the channel (the actor stays up)."""
        if self.conn is None:
            return
        import ray

        try:
            self.conn.send_bytes(pickle.dumps(None))
            self.conn.close()
            ray.get(self._serving)
        except (OSError, ray.exceptions.RayError) as exc:  # a dead actor has nothing left to close
            logger.debug("closing a lane worker's channel: %s", exc)
        self.conn = None


def _balance(costs: Sequence[float], bins: int) -> list[list[int]]:
    """Indices of ``costs`` spread over ``bins`` bins, largest first onto the lightest bin (each bin sorted)."""
    load, out = [0.0] * bins, [[] for _ in range(bins)]
    for i in sorted(range(len(costs)), key=lambda i: (-costs[i], i)):
        b = min(range(bins), key=lambda b: (load[b], b))
        load[b] += costs[i]
        out[b].append(i)
    return [sorted(b) for b in out]


class LaneVecEnv(VecEnv):
    """An SB3 ``VecEnv`` of lanes (one sub-env per robot), stepped in this process and in Ray actors.

    Parameters
    ----------
    lanes : the lanes, in the order of their rows
    env : how the envs are built
    noise : start noise (positions [m], headings [rad]) of the training episodes
    evaluation : scenarios :meth:`evaluate` may run, by index
    actors : Ray actors of :func:`start_actors` (None or empty: every lane in this process). The lanes
        are split, balanced by robots, into ``min(1 + actors, lanes)`` groups: the first steps in this
        process while the actors step the others (this process would otherwise only wait for them).
        The caller owns the actors: :meth:`close` releases their lanes and leaves them running
    direct : talk to actors on this node over a Unix socket (False: Ray calls only)
    """

    def __init__(self, lanes: Sequence[LaneSpec], env: EnvSpec, noise: tuple[float, float],
                 evaluation: Sequence[Scenario] = (), actors: Sequence[Any] | None = None,
                 direct: bool = True) -> None:
        if not lanes:
            raise ValueError("LaneVecEnv needs at least one lane")
        probe = env.make(lanes[0].scenarios[0])
        agent = probe.possible_agents[0]
        observation_space, action_space = probe.observation_space(agent), probe.action_space(agent)
        if env.interface == "velocity":  # the learner acts in body-velocity set-points
            high = probe.scenario.bounds.action_high("kinematic").astype(np.float32)
            action_space = spaces.Box(-high, high, dtype=np.float32)
        probe.close()
        starts = np.cumsum([0, *(lane.n for lane in lanes)])
        groups = _balance([lane.n for lane in lanes], min(1 + len(actors or ()), len(lanes)))
        self._groups = groups
        self._rows = [np.concatenate([np.arange(starts[i], starts[i + 1]) for i in g]) for g in groups]
        self._lane_start = starts[:-1].tolist()
        self._lane_n = [lane.n for lane in lanes]
        self._evaluation = tuple(evaluation)
        self.episodes: list[dict[str, Any]] = []
        self.episode_count = 0
        self._local = LaneGroup()
        self._local.configure([lanes[i] for i in groups[0]], env, noise, self._evaluation)
        self._actors = [_Remote(a, direct) for a in list(actors or ())[:len(groups) - 1]]
        self._gather(self._remote("configure", [([lanes[i] for i in g], env, noise, self._evaluation)
                                                for g in groups[1:]]))
        self._pending: Any = None
        super().__init__(int(starts[-1]), observation_space, action_space)

    @property
    def workers(self) -> int:
        """Processes stepping the lanes: this one and the actors in use."""
        return 1 + len(self._actors)

    def _remote(self, method: str, args: Sequence[tuple] | None = None) -> list[tuple[_Remote, Any]]:
        """Send ``method`` to the actors in use (``args``: one tuple each, fewer for fewer actors)."""
        args = args if args is not None else [()] * len(self._actors)
        return [(w, w.call(method, *a)) for w, a in zip(self._actors, args)]

    @staticmethod
    def _gather(pending: list[tuple[_Remote, Any]]) -> list[Any]:
        """The answers of :meth:`_remote`'s requests; every one is collected before the first error is
        raised, so that each channel stays in step."""
        out, error = [], None
        for w, handle in pending:
            try:
                out.append(w.result(handle))
            except Exception as exc:  # raised below, once every answer is in
                error = error or exc
        if error is not None:
            raise error
        return out

    def _together(self, method: str, args: Sequence[tuple] | None, local: Any) -> list[Any]:
        """``method`` on the actors (as :meth:`_remote`) while ``local()`` runs here; its result first
        (the actors' are collected even when it fails)."""
        pending = self._remote(method, args)
        try:
            here = local()
        finally:
            there = self._gather(pending)
        return [here, *there]

    def reset(self) -> np.ndarray:
        """Start every lane's next episode; observations (num_envs, obs_dim) float32."""
        parts = self._together("reset", None, self._local.reset)
        obs = np.empty((self.num_envs, *self.observation_space.shape), dtype=np.float32)
        for rows, part in zip(self._rows, parts):
            obs[rows] = part
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Send each actor its rows of ``actions`` (num_envs, 2)."""
        actions = np.asarray(actions, dtype=np.float32)
        self._pending = actions, self._remote("step", [(actions[rows],) for rows in self._rows[1:]])

    def step_wait(self) -> VecEnvStepReturn:
        """Step this process's lanes, then gather the actors' (see the class docstring)."""
        (actions, pending), self._pending = self._pending, None
        try:
            here = self._local.step(actions[self._rows[0]])
        finally:
            there = self._gather(pending)
        parts = [here, *there]
        obs = np.empty((self.num_envs, *self.observation_space.shape), dtype=np.float32)
        rewards = np.empty(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        ended = []
        for group, rows, (o, r, d, ends) in zip(self._groups, self._rows, parts):
            obs[rows], rewards[rows], dones[rows] = o, r, d
            ended += [(group[k], end) for k, end in ends]
        for lane, end in sorted(ended, key=lambda e: e[0]):  # in lane order, whatever the grouping
            terminal = end.pop("terminal_observation")
            start = self._lane_start[lane]
            for j in range(self._lane_n[lane]):
                infos[start + j] = {"terminal_observation": terminal[j], "TimeLimit.truncated": end["truncated"]}
            self.episodes.append({"lane": lane, **end})
            self.episode_count += 1
        return obs, rewards, dones, infos

    def pop_episodes(self) -> list[dict[str, Any]]:
        """The training episodes ended since the last call (scenario, return per robot, steps, …)."""
        out, self.episodes = self.episodes, []
        return out

    def evaluate(self, policy: Any, indices: Sequence[int]) -> list[dict[str, Any]]:
        """Evaluation episodes of ``policy`` (an SB3 policy; None: zero action) on the evaluation scenarios
        ``indices``, spread over this process and the actors; results in the order of ``indices``."""
        indices = list(indices)
        costs = [self._evaluation[i].n * self._evaluation[i].steps for i in indices]
        shares = _balance(costs, min(self.workers, max(1, len(indices))))
        parts = self._together("evaluate", [(policy, [indices[j] for j in share]) for share in shares[1:]],
                               lambda: self._local.evaluate(policy, [indices[j] for j in shares[0]]))
        out: list[Any] = [None] * len(indices)
        for share, results in zip(shares, parts):
            for j, result in zip(share, results):
                out[j] = result
        return out

    def close(self) -> None:
        """Close the lanes (the actors stay up)."""
        self._local.close()
        for w in self._actors:
            try:
                w.result(w.call("close"))
            except (RuntimeError, OSError) as exc:  # a dead actor has nothing left to close
                logger.debug("closing a lane worker's lanes: %s", exc)
            w.close()
        self._actors = []

    # The rest of the VecEnv interface: the lanes are not gym envs; only what SB3 asks for is answered.
    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        if attr_name == "render_mode":
            return [None] * len(self._indices(indices))
        raise AttributeError(f"LaneVecEnv does not expose the attribute {attr_name!r} of its lanes")

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise AttributeError(f"LaneVecEnv cannot set {attr_name!r} on its lanes")

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list:
        raise AttributeError(f"LaneVecEnv cannot call {method_name!r} on its lanes")

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def _indices(self, indices: Any) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)


class UnitActions(VecEnvWrapper):
    """A vectorised env of the formation env as the learner of :class:`~baselines.ppo_policy.FormationPolicy`
    sees it: actions in [−1, 1]², clipped there and scaled by the env's upper bounds before each step."""

    def __init__(self, venv: VecEnv) -> None:
        box = venv.action_space
        self.high = box.high.astype(np.float32)
        super().__init__(venv, action_space=spaces.Box(-1.0, 1.0, shape=box.shape, dtype=np.float32))

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(np.clip(actions, -1.0, 1.0) * self.high)

    def step_wait(self) -> VecEnvStepReturn:
        return self.venv.step_wait()

    def reset(self) -> np.ndarray:
        return self.venv.reset()


# --------------------------------------------------------------------------------------- the family
def _unwrap(item: Any, split: str) -> tuple[Scenario, dict[str, Any] | None]:
    """A scenario and its generator parameters (a ScenarioSource-like item with ``scenario`` and
    ``params_dict``), or a scenario alone."""
    if isinstance(item, Scenario):
        return item, None
    scenario = getattr(item, "scenario", None)
    if isinstance(scenario, Scenario):
        params = getattr(item, "params_dict", None)
        return scenario, (dict(params) if params else None)
    if hasattr(item, "scenario"):
        raise ValueError(f"{split} scenario with parameters {getattr(item, 'params', '?')!r} could not be built: "
                         f"{getattr(item, 'error', None)}")
    raise TypeError(f"the {split} split must hold Scenario objects, got {type(item).__name__}")


def _describe(sc: Scenario, params: dict[str, Any] | None) -> dict[str, Any]:
    """A scenario in the record: name, team size, plant, in-degree, content hash (of its TOML text), and
    generator parameters where known."""
    from formation_env.scenario_io import scenario_to_toml

    key = hashlib.sha256(scenario_to_toml(sc).encode("utf-8")).hexdigest()[:16]
    out: dict[str, Any] = {"name": sc.name, "n": sc.n, "plant": sc.plant, "in_degree": sc.in_degree, "key": key}
    if params is not None:
        out["params"] = params
    return out


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


@dataclass(frozen=True)
class _PlantSetup:
    """One plant's share of the family: its lanes' scenarios, held-out and test-curve scenarios, plan."""

    plant: str
    pool: tuple[Scenario, ...]
    validation: tuple[Scenario, ...]
    curve: tuple[Scenario, ...]
    plan: LanePlan
    split: dict[str, Any]

    def lanes(self, seed: int, segment: int) -> list[LaneSpec]:
        index = PLANTS.index(self.plant)
        by_size = {n: tuple(sc for sc in self.pool if sc.n == n) for n in set(self.plan.team_sizes)}
        return [LaneSpec(by_size[n], (seed, index, lane, segment)) for lane, n in enumerate(self.plan.team_sizes)]


def _setups(train: list[tuple[Scenario, Any]], test: list[tuple[Scenario, Any]], cfg: PPOFamilyConfig,
            max_neighbours: int, seed: int) -> dict[str, _PlantSetup]:
    """Check the teams and split each plant's scenarios (see the module docstring)."""
    for split, items in (("training", train), ("test", test)):
        for sc, _ in items:
            degree = sc.in_degree
            if degree > max_neighbours:
                raise ValueError(f"{split} scenario {sc.name!r} ({sc.plant} plant, {sc.n} robots) has in-degree "
                                 f"{degree}, more than the {max_neighbours} neighbour slots of the observation "
                                 "(max_neighbours); raise max_neighbours or drop the team")
    plants = [p for p in PLANTS if any(sc.plant == p for sc, _ in train)]
    if not plants:
        raise ValueError("the training split holds no scenario")
    untrained = sorted({sc.plant for sc, _ in test} - set(plants))
    if untrained:
        names = [sc.name for sc, _ in test if sc.plant in untrained][:3]
        raise ValueError(f"the test split has {', '.join(untrained)}-plant scenarios (e.g. {', '.join(names)}) but "
                         "the training split none: no policy would be trained for them")
    out = {}
    for plant in plants:
        own = [(sc, p) for sc, p in train if sc.plant == plant]
        tests = [(sc, p) for sc, p in test if sc.plant == plant]
        high = own[0][0].bounds.action_high(plant)
        for sc, _ in own + tests:
            if not np.array_equal(sc.bounds.action_high(plant), high):
                raise ValueError(f"scenario {sc.name!r} has other action bounds than {own[0][0].name!r} "
                                 f"({sc.bounds.action_high(plant).tolist()} vs {high.tolist()}): one {plant}-plant "
                                 "policy acts within one set of bounds")
        if len(own) <= cfg.validation:
            raise ValueError(f"the training split has {len(own)} {plant}-plant scenario(s); it needs more than the "
                             f"{cfg.validation} held out for validation (validation)")
        rng = np.random.default_rng([seed, PLANTS.index(plant)])
        order = rng.permutation(len(own))
        held = set(order[:cfg.validation].tolist())
        validation = [own[i] for i in order[:cfg.validation]]
        pool = [own[i] for i in range(len(own)) if i not in held]
        curve = [tests[i] for i in np.sort(rng.permutation(len(tests))[:cfg.test_curve])] if tests else []
        counts: dict[int, int] = {}
        for sc, _ in pool:
            counts[sc.n] = counts.get(sc.n, 0) + 1
        split = {"train": [_describe(*x) for x in pool], "validation": [_describe(*x) for x in validation],
                 "test_curve": [_describe(*x) for x in curve], "test_size": len(tests)}
        out[plant] = _PlantSetup(plant, tuple(sc for sc, _ in pool), tuple(sc for sc, _ in validation),
                                 tuple(sc for sc, _ in curve), cfg.plan(counts), _jsonable(split))
    return out


def _env_spec(max_neighbours: int, obstacle_slots: int, env_options: Mapping[str, Any] | None) -> EnvSpec:
    options = dict(env_options or {})
    own = sorted(set(options) & set(_OWN_OPTIONS))
    if own:
        raise ValueError(f"env_options must not set {', '.join(own)}: the training run sets them itself")
    known = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"unknown env option(s) {unknown}; known: {sorted(known - set(_OWN_OPTIONS))}")
    EnvConfig(**options)  # ValueError naming a bad value
    return EnvSpec(max_neighbours, obstacle_slots, tuple(sorted(options.items())))


# ------------------------------------------------------------------------------------- evaluation
def _train_summary(episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Means over the training episodes ended since the previous evaluation."""
    if not episodes:
        return {"episodes": 0}
    return {"episodes": len(episodes), "return": float(np.mean([e["return"] for e in episodes])),
            "final_consensus_error": float(np.mean([e["final_consensus_error"] for e in episodes])),
            "collision_steps": int(sum(e["collision_steps"] for e in episodes)),
            "truncated": int(sum(e["truncated"] for e in episodes))}


# --------------------------------------------------------------------------------------- training
@contextlib.contextmanager
def _ray_session(actors: int, address: str | None) -> Iterator[int]:
    """Ray for ``actors`` one-CPU actors, as :func:`wmr_infra.pool.worker_pool` starts it (a running Ray as
    it is, else a local one with ``actors`` CPUs or the cluster at ``address``); yields the actors to
    start, fewer where the cluster has fewer CPUs."""
    import ray

    with ray_running(actors, address):
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if 0 < cpus < actors:
            logger.warning("the Ray cluster has %d CPUs; starting %d actors, not %d", cpus, cpus, actors)
            actors = cpus
        yield max(1, actors)


def _save_model(model: Any, path: Path) -> None:
    with atomic_path(path, suffix=".zip") as tmp:
        model.save(tmp)


def _throughput(record: dict[str, Any]) -> dict[str, Any]:
    """Timesteps per second (wall time without the evaluations; and the rollouts alone) and episodes
    per minute, per plant and over the plants, from the segments of the record."""
    def rates(segments: list[dict[str, Any]]) -> dict[str, Any]:
        steps = sum(s["timesteps"] - s["start_timesteps"] for s in segments)
        wall = sum(s["train_wall_s"] for s in segments)
        collect = sum(s["collect_wall_s"] for s in segments)
        episodes = sum(s["episodes"] for s in segments)
        return {"timesteps": steps, "train_wall_s": wall, "collect_wall_s": collect, "episodes": episodes,
                "timesteps_per_second": steps / wall if wall > 0 else 0.0,
                "collect_timesteps_per_second": steps / collect if collect > 0 else 0.0,
                "episodes_per_minute": 60.0 * episodes / wall if wall > 0 else 0.0,
                "workers": sorted({s["workers"] for s in segments})}

    plants = {p: rates(e["segments"]) for p, e in record["plants"].items()}
    every = [s for e in record["plants"].values() for s in e["segments"]]
    return {**rates(every), "plants": plants}


def _reward_scale(env: Any, saved: dict[str, Any] | None = None) -> dict[str, Any]:
    """The running return statistics of the learner's ``VecNormalize`` (mean, var, count), as JSON;
    with ``saved``, put them back first (a resumed run continues the reward scale its value head saw)."""
    rms = env.ret_rms
    if saved:
        rms.mean, rms.var, rms.count = np.float64(saved["mean"]), np.float64(saved["var"]), float(saved["count"])
    return {"mean": float(np.asarray(rms.mean)), "var": float(np.asarray(rms.var)), "count": float(rms.count)}


def _make_callback(plant: str, cfg: PPOFamilyConfig, vec: LaneVecEnv, setup: _PlantSetup, entry: dict,
                   folder: Path, write: Any, progress: bool):
    """The SB3 callback of one plant: progress bar, evaluations, checkpoints, timings, and the policy's
    observation statistics (:func:`baselines.ppo_policy.update_normalizer`) between rollouts."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    from .ppo_policy import ObservationNormalizer, batch_moments, update_normalizer

    jobs = list(range(len(setup.validation) + len(setup.curve)))
    n_val = len(setup.validation)

    class FamilyCallback(BaseCallback):
        def _on_training_start(self) -> None:
            t = int(self.model.num_timesteps)
            self.bar = tqdm(total=cfg.timesteps, initial=min(t, cfg.timesteps), desc=f"PPO family {plant}",
                            unit="step", disable=not progress, dynamic_ncols=True, mininterval=1.0)
            evals = entry["evaluations"]
            self.next_eval = evals[-1]["timesteps"] + cfg.eval_every if evals else 0
            self.t0, self.eval_s, self.collect_s, self.rollout_t0 = time.perf_counter(), 0.0, 0.0, None
            self.episodes0 = vec.episode_count
            self.segment = {"start_timesteps": t, "timesteps": t, "workers": vec.workers, "train_wall_s": 0.0,
                            "collect_wall_s": 0.0, "eval_wall_s": 0.0, "episodes": 0}
            entry["segments"].append(self.segment)
            entry["finished"] = False
            # a new policy's statistics start from the first observations (a resumed one keeps its own)
            fresh = all(float(m.count) == 0 for m in self.model.policy.modules()
                        if isinstance(m, ObservationNormalizer))
            if fresh:
                update_normalizer(self.model.policy, batch_moments(self.model._last_obs))
            self.moments = (None, None, 0)

        def _on_rollout_start(self) -> None:
            if self.model.num_timesteps >= self.next_eval:
                self.run_evaluation()
            # the previous rollout's observations enter the statistics only now: after PPO trained on
            # that rollout, and after the evaluation, so a saved model is the one that was trained
            update_normalizer(self.model.policy, self.moments)
            self.moments = (None, None, 0)
            self.rollout_t0 = time.perf_counter()

        def _on_rollout_end(self) -> None:
            self.collect_s += time.perf_counter() - self.rollout_t0
            self.moments = batch_moments(self.model.rollout_buffer.observations)

        def _on_step(self) -> bool:
            self.bar.update(min(self.training_env.num_envs, max(0, cfg.timesteps - self.bar.n)))
            return True

        def _on_training_end(self) -> None:
            evals = entry["evaluations"]
            if not evals or evals[-1]["timesteps"] != self.model.num_timesteps:
                self.run_evaluation(final=True)
            else:
                entry["finished"] = True
                self.note_segment()
                write()
            self.bar.close()

        def note_segment(self) -> None:
            s = self.segment
            s["timesteps"] = int(self.model.num_timesteps)
            s["eval_wall_s"] = self.eval_s
            s["train_wall_s"] = time.perf_counter() - self.t0 - self.eval_s
            s["collect_wall_s"] = self.collect_s
            s["episodes"] = vec.episode_count - self.episodes0
            entry["timesteps"] = s["timesteps"]

        def run_evaluation(self, final: bool = False) -> None:
            t0 = time.perf_counter()
            t = int(self.model.num_timesteps)
            results = vec.evaluate(self.model.policy, jobs)
            val, tst = (episode_summary(results[:n_val], means=("return",)),
                        episode_summary(results[n_val:], means=("return",)))
            result = {"timesteps": t, "validation": val, "test_curve": tst, "train": _train_summary(vec.pop_episodes())}
            entry["evaluations"].append(result)
            _save_model(self.model, folder / plant / LAST)
            entry["reward_scale"] = _reward_scale(self.model.get_env())  # (with the last model, for a resume)
            best = entry["best"]
            # the untrained policy (t = 0) is the reference, not a candidate: it holds best_model.zip only
            # until a trained one is evaluated (it would otherwise win as collision-free by barely moving)
            improved = best is None or best["timesteps"] == 0 < t \
                or selection_rank(val) < selection_rank(best["validation"])
            if improved:
                entry["best"] = {"timesteps": t, "validation": val, "test_curve": tst}
                _save_model(self.model, folder / plant / BEST)
            self.eval_s += time.perf_counter() - t0
            self.next_eval = t + cfg.eval_every
            if final:
                entry["finished"] = True
            self.note_segment()
            write()
            best_error = entry["best"]["validation"]["final_consensus_error"]
            self.bar.set_postfix_str(f"val {val['final_consensus_error']:.3f} m, best {best_error:.3f} m")
            logger.info("%s t=%d: validation final consensus error %.4f m (collisions %d), test curve %s%s", plant, t,
                        val["final_consensus_error"], val["collisions"],
                        f"{tst['final_consensus_error']:.4f} m" if tst else "-", " (best)" if improved else "")

    return FamilyCallback()


def _train_plant(setup: _PlantSetup, cfg: PPOFamilyConfig, env_spec: EnvSpec, entry: dict, folder: Path, seed: int,
                 actors: Sequence[Any] | None, write: Any, progress: bool) -> None:
    """Train (or continue) the policy of one plant; updates ``entry`` (its part of the record)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecNormalize

    from .ppo_policy import FormationPolicy

    plant = setup.plant
    last = folder / plant / LAST
    resuming = bool(entry["evaluations"])
    if resuming and not last.is_file():
        raise ValueError(f"cannot resume {folder}: {last} is missing")
    if resuming and entry["timesteps"] >= cfg.timesteps:
        logger.info("%s: %d timesteps trained already (budget %d)", plant, entry["timesteps"], cfg.timesteps)
        return
    segment = len(entry["segments"])
    evaluation = (*setup.validation, *setup.curve)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    interface = cfg.interface if plant == "dynamic" else "direct"
    env_spec = dataclasses.replace(env_spec, interface=interface)
    vec = LaneVecEnv(setup.lanes(seed, segment), env_spec, (cfg.start_noise, cfg.heading_noise), evaluation, actors)
    try:
        if "zero_action" not in entry:
            results = vec.evaluate(None, range(len(evaluation)))
            n_val = len(setup.validation)
            entry["zero_action"] = {"validation": episode_summary(results[:n_val], means=("return",)),
                                    "test_curve": episode_summary(results[n_val:], means=("return",))}
            write()
        set_random_seed(int(np.random.SeedSequence([seed, PLANTS.index(plant), segment]).generate_state(1)[0]))
        # the learner's view: actions in [-1, 1] (scaled to the bounds) and rewards scaled by a running
        # estimate of the return's spread (VecNormalize; its statistics kept in the record for a resume)
        learner_env = VecNormalize(UnitActions(vec), norm_obs=False, norm_reward=True, gamma=cfg.gamma)
        if resuming:
            model = PPO.load(last, env=learner_env, device="cpu")
            _reward_scale(learner_env, entry.get("reward_scale"))
        else:
            model = PPO(FormationPolicy, learner_env, learning_rate=cfg.learning_rate, n_steps=cfg.n_steps,
                        batch_size=setup.plan.minibatch_size, n_epochs=cfg.n_epochs, gamma=cfg.gamma,
                        gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range, ent_coef=cfg.ent_coef,
                        vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm,
                        policy_kwargs={"net_arch": list(cfg.net_arch), "interface": interface,
                                       "action_high": vec.action_space.high.astype(float).tolist()},
                        device="cpu", verbose=0)
        callback = _make_callback(plant, cfg, vec, setup, entry, folder, write, progress)
        silence(model)
        model.learn(total_timesteps=cfg.timesteps - int(model.num_timesteps), callback=callback,
                    reset_num_timesteps=not resuming)
    finally:
        vec.close()
        torch.set_num_threads(threads)


def _load_record(folder: Path, head: dict[str, Any]) -> dict[str, Any]:
    """The record to resume, checked against this run's settings and splits."""
    record = read_json(folder / RECORD, "cannot resume")
    same = {k: v for k, v in head["config"].items() if k != "timesteps"}
    saved = {k: v for k, v in record.get("config", {}).items() if k != "timesteps"}
    diff = sorted(k for k in same if saved.get(k) != same[k])
    diff += sorted(k for k in head["run"] if record.get("run", {}).get(k) != head["run"][k])
    if diff:
        raise ValueError(f"cannot resume {folder}: it was trained with other settings ({', '.join(diff)})")
    plants = record.get("plants", {})
    if sorted(plants) != sorted(head["plants"]):
        raise ValueError(f"cannot resume {folder}: it trained the {', '.join(sorted(plants)) or 'no'} plant(s), this "
                         f"family has {', '.join(sorted(head['plants']))}")
    for plant, entry in head["plants"].items():
        for key in ("split", "plan"):
            if plants[plant].get(key) != entry[key]:
                raise ValueError(f"cannot resume {folder}: the {key} of its {plant}-plant scenarios differs from "
                                 "this family's")
    record["config"] = head["config"]
    return record


def train_ppo_family(train: Sequence[Scenario], test: Sequence[Scenario], settings: Mapping[str, Any], out: str | Path,
                     *, max_neighbours: int, obstacle_slots: int, seed: int = 0, workers: int = 1,
                     address: str | None = None, env_options: Mapping[str, Any] | None = None, resume: bool = False,
                     progress: bool = True) -> PPOFamilyResult:
    """Train one shared PPO policy per plant on the ``train`` scenarios (see the module docstring).

    ``train``, ``test``: the splits (Scenario objects; items with ``scenario`` and ``params_dict``, as
    :class:`benchmarks.sweep.spec.ScenarioSource`, also record their generator parameters). ``test``
    only feeds the learning curve. ``settings``: the ``[training.ppo]`` table (keys
    :data:`baselines.ppo.FAMILY_KEYS`) or a :class:`~baselines.ppo.PPOFamilyConfig`. ``max_neighbours``,
    ``obstacle_slots``: the observation layout of every env. ``workers``: processes stepping the lanes
    and running the evaluations; 1: this process alone (no Ray); K > 1: this process and K − 1 Ray
    actors, on the running Ray, else on a local one with K − 1 CPUs or on the cluster at ``address``.
    ``env_options``: further :class:`~formation_env.EnvConfig` options.

    Raises ``ValueError`` for bad settings (naming the field), a team whose in-degree exceeds
    ``max_neighbours`` (naming the scenario), too few training scenarios of a plant for the held-out
    validation set, test scenarios of a plant without training scenarios, or a resume that does not match.
    """
    import stable_baselines3
    import torch

    owner = "train_ppo_family"
    cfg = settings if isinstance(settings, PPOFamilyConfig) else PPOFamilyConfig.from_settings(settings)
    max_neighbours = check_int(owner, "max_neighbours", max_neighbours, 0)
    obstacle_slots = check_int(owner, "obstacle_slots", obstacle_slots, 0)
    seed = check_int(owner, "seed", seed, 0)
    workers = check_int(owner, "workers", workers, 1)
    env_spec = _env_spec(max_neighbours, obstacle_slots, env_options)
    setups = _setups([_unwrap(x, "training") for x in train], [_unwrap(x, "test") for x in test], cfg,
                     max_neighbours, seed)
    folder = Path(out)
    head = {"config": cfg.to_dict(),
            "run": _jsonable({"max_neighbours": max_neighbours, "obstacle_slots": obstacle_slots, "seed": seed,
                              "env_options": dict(env_spec.options), "policy": POLICY}),
            "plants": {p: {"split": s.split, "plan": s.plan.to_dict()} for p, s in setups.items()}}
    if resume:
        record = _load_record(folder, head)
    else:
        record = {**head, "versions": {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__},
                  "plants": {p: {**e, "evaluations": [], "best": None, "segments": [], "timesteps": 0,
                                 "finished": False, "best_model": f"{p}/{BEST}", "last_model": f"{p}/{LAST}"}
                             for p, e in head["plants"].items()}}
    record["throughput"] = _throughput(record)
    folder.mkdir(parents=True, exist_ok=True)

    def write() -> None:
        record["throughput"] = _throughput(record)
        atomic_write_json(folder / RECORD, record)
        plot_family_curve(record, folder / CURVE)

    remote = workers > 1
    with _ray_session(workers - 1, address) if remote else contextlib.nullcontext(0) as n_actors:
        actors = start_actors(n_actors) if remote else []
        try:
            for plant, setup in setups.items():
                logger.info("%s plant: %d lanes (team sizes %s), %d sub-envs, %d worker(s)", plant,
                            len(setup.plan.team_sizes), list(setup.plan.team_sizes), setup.plan.n_sub_envs,
                            min(1 + n_actors, len(setup.plan.team_sizes)))
                _train_plant(setup, cfg, env_spec, record["plants"][plant], folder, seed, actors, write, progress)
        finally:
            stop_actors(actors)
    write()
    return PPOFamilyResult(folder=folder, models={p: folder / p / BEST for p in setups},
                           last_models={p: folder / p / LAST for p in setups}, record=record,
                           throughput=record["throughput"])


# ------------------------------------------------------------------------------------- the figure
def plot_family_curve(record: dict[str, Any], path: str | Path | None = None) -> Figure:
    """Mean final consensus error against timesteps, one panel per plant: training episodes (since the
    previous evaluation), validation (chooses) and test-curve scenarios, the zero-action policy dashed
    and the chosen model marked. Writes a PNG atomically when ``path`` is given."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import EngFormatter

    plants = list(record["plants"])
    fig = Figure(figsize=(7.0, 3.2 * max(1, len(plants))), dpi=100)
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(max(1, len(plants)), 1, squeeze=False)[:, 0])
    styles = (("train", "training episodes", "#1f77b4"), ("validation", "validation (chooses)", "#2ca02c"),
              ("test_curve", "test split", "#d62728"))
    for ax, plant in zip(axes, plants):
        entry = record["plants"][plant]
        evals = entry["evaluations"]
        t = np.array([e["timesteps"] for e in evals], dtype=float)
        positive = True
        for key, label, color in styles:
            y = np.array([e[key].get("final_consensus_error", np.nan) for e in evals], dtype=float)
            if np.isfinite(y).any():
                ax.plot(t, y, marker="o", markersize=3, linewidth=1.2, color=color, label=label)
                positive &= bool(np.all(y[np.isfinite(y)] > 0))
            base = entry.get("zero_action", {}).get(key, {}).get("final_consensus_error")
            if base is not None and math.isfinite(base):
                ax.axhline(base, color=color, linestyle="--", linewidth=0.9, alpha=0.7)
        best = entry.get("best")
        if best:
            ax.plot([best["timesteps"]], [best["validation"]["final_consensus_error"]], marker="*", markersize=12,
                    color="#ff7f0e", linestyle="none", label=f"chosen: t = {best['timesteps']:,}")
        if evals and positive:
            ax.set_yscale("log")
        ax.set_title(f"{plant} plant (dashed: zero action)", fontsize="medium")
        ax.set_ylabel("mean final consensus error [m]")
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.grid(True, color="0.9", linewidth=0.6)
        ax.set_axisbelow(True)
        if evals:
            ax.legend(fontsize="small")
    axes[-1].set_xlabel("timesteps (robot transitions)")
    fig.suptitle("PPO on a scenario family", fontsize="medium")
    fig.tight_layout()
    if path is not None:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png")
    return fig
