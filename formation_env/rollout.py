"""Closed-loop episodes and their summary metrics.

:func:`run_episode` steps an environment with any policy (a callable or an object with
``act(observations) -> actions``) and records an :class:`EpisodeLog`; :func:`run_episodes` records
one per seed on the copies of a vector env under a batched policy; :func:`episode_metrics`
turns a log into the figures reported by the benchmarks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from gymnasium.vector import AutoresetMode

from .env import FormationEnv
from .metrics import (
    consensus_error,
    contact_pairs,
    iae,
    min_inter_robot_distance,
    obstacle_distances,
    onsets,
    table_error,
)
from .scenario import Scenario
from .vector import FormationVectorEnv

__all__ = ["Policy", "EpisodeLog", "run_episode", "run_episodes", "episode_metrics"]


class Policy(Protocol):
    """Anything with ``act(observations) -> actions`` (dicts keyed by agent)."""

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


@dataclass(frozen=True)
class EpisodeLog:
    """One recorded episode of T steps.

    Attributes
    ----------
    scenario : the scenario that was run
    plant : the plant that was simulated
    times : (T + 1,) sample times [s]
    poses : (T + 1, n, 3) robot poses ``[x_c, y_c, θ]`` at each sample
    leader : (T + 1, 3) leader poses
    offsets : (T + 1, n, 2) formation offsets Δ_i(t)
    actions : (T, n, 2) applied (clipped) actions
    rewards : (T, n) rewards
    collided : (T, n) collision flags after each step
    saturated : (T, n) clipping flags of each step
    comms : the env's message counts at the end (:meth:`FormationEnv.comms_statistics`); None
        without a communication model
    obstacles : (T + 1, m, 2) the obstacles' centres at each sample, with moving obstacles; None: the
        scenario's, fixed
    """

    scenario: Scenario
    plant: str
    times: np.ndarray
    poses: np.ndarray
    leader: np.ndarray
    offsets: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    collided: np.ndarray
    saturated: np.ndarray
    comms: dict[str, Any] | None = None
    obstacles: np.ndarray | None = None

    @property
    def steps(self) -> int:
        """Number of steps T."""
        return len(self.actions)


def _as_callable(policy: Policy | Callable) -> Callable[[dict], dict]:
    act = getattr(policy, "act", None)
    if callable(act):
        return act
    if callable(policy):
        return policy
    raise TypeError(f"policy must be callable or have an act() method, got {type(policy).__name__}")


def run_episode(env: FormationEnv, policy: Policy | Callable[[dict], dict], seed: int | None = None,
                options: dict | None = None, progress: bool = False) -> EpisodeLog:
    """Run one episode of ``env`` under ``policy`` and record it (a progress bar if ``progress``).

    ``policy.reset()`` is called first when the policy has one.
    """
    from tqdm.auto import tqdm

    act = _as_callable(policy)
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()  # a stateful policy (warm starts, messages, virtual followers) starts afresh
    obs, _ = env.reset(seed=seed, options=options)
    agents = list(env.possible_agents)
    poses, leader, offsets = [env.poses], [env.leader_pose], [env.offsets]
    moving = env.scenario.moving_obstacles
    centres = [env.obstacle_positions] if moving else None
    actions, rewards, collided, saturated = [], [], [], []
    with tqdm(total=env.max_cycles, desc=env.scenario.name, unit="step", disable=not progress) as bar:
        while env.agents:
            obs, rew, _, _, infos = env.step(act(obs))
            poses.append(env.poses)
            leader.append(env.leader_pose)
            offsets.append(env.offsets)
            if moving:
                centres.append(env.obstacle_positions)
            actions.append(env.last_action)
            rewards.append([rew[a] for a in agents])
            collided.append([infos[a]["collision"] for a in agents])
            saturated.append([infos[a]["saturated"] for a in agents])
            bar.update()
    t = np.arange(len(poses)) * env.scenario.dt
    return EpisodeLog(env.scenario, env.plant, t, np.array(poses), np.array(leader), np.array(offsets),
                      np.array(actions).reshape(-1, env.n, 2), np.array(rewards).reshape(-1, env.n),
                      np.array(collided, dtype=bool).reshape(-1, env.n),
                      np.array(saturated, dtype=bool).reshape(-1, env.n), env.comms_statistics(),
                      None if centres is None else np.array(centres))


def run_episodes(venv: FormationVectorEnv, policy: Callable[[np.ndarray], np.ndarray],
                 seeds: list[int]) -> list[EpisodeLog]:
    """One episode per seed on the copies of a batched vector env (``venv.num_envs == len(seeds)``,
    the ideal world, ``NEXT_STEP`` auto-reset), under a batched ``policy`` (observations (E, n, D) →
    actions (E, n, 2)).

    The logs equal those of :func:`run_episode` on a :class:`FormationEnv` of the same options with
    the same seeds (the vector env's numbers are the single env's), at the cost of one policy call and
    one env step per time step for all episodes. A copy that finishes early is not recorded further.
    """
    if not venv.batched:
        raise ValueError("run_episodes needs the batched (ideal-world) vector env; with a communication, "
                         "sensing or disturbance model or moving obstacles run run_episode per seed")
    if venv.autoreset_mode is not AutoresetMode.NEXT_STEP:
        raise ValueError(f"run_episodes needs autoreset_mode=NEXT_STEP (a finished copy stays put for the step "
                         f"that ends it), got {venv.autoreset_mode}")
    e = venv.num_envs
    if len(seeds) != e:
        raise ValueError(f"run_episodes needs one seed per copy ({e}), got {len(seeds)}")
    obs, _ = venv.reset(seed=[int(s) for s in seeds])
    poses, leader, offsets, _ = venv.state()
    traces: dict[str, list] = {"poses": [poses], "leader": [leader], "offsets": [offsets], "actions": [],
                               "rewards": [], "collided": [], "saturated": []}
    length = np.full(e, venv.max_cycles)
    done = np.zeros(e, dtype=bool)
    for t in range(venv.max_cycles):
        obs, reward, terminated, truncated, infos = venv.step(policy(obs))
        poses, leader, offsets, applied = venv.state()
        for key, value in (("poses", poses), ("leader", leader), ("offsets", offsets), ("actions", applied),
                           ("rewards", reward), ("collided", infos["collision"]), ("saturated", infos["saturated"])):
            traces[key].append(value)
        finished = (terminated | truncated) & ~done
        length[finished] = t + 1
        done |= finished
        if done.all():
            break
    stacked = {key: np.stack(value, axis=1) for key, value in traces.items()}  # (E, T[+1], …)
    t = np.arange(int(length.max()) + 1) * venv.scenario.dt
    return [EpisodeLog(venv.scenario, venv.plant, t[:k + 1], stacked["poses"][c, :k + 1],
                       stacked["leader"][c, :k + 1], stacked["offsets"][c, :k + 1], stacked["actions"][c, :k],
                       stacked["rewards"][c, :k], stacked["collided"][c, :k].astype(bool),
                       stacked["saturated"][c, :k].astype(bool))
            for c, k in enumerate(length.tolist())]


def table_errors(log: EpisodeLog) -> np.ndarray:
    """The tables' metric at the start of each step (t = 0 … T − 1), (T, n, 2) [m] (fidelity §5)."""
    p = log.poses[:-1]
    return table_error(p[..., :2], p[..., 2], log.offsets[:-1], log.scenario.graph_operator(metric=True))


def consensus_errors(log: EpisodeLog) -> np.ndarray:
    """Eq. 38 errors (leader term included) at the start of each step, (T, n, 2) [m]."""
    p = log.poses[:-1]
    return consensus_error(p[..., :2], log.offsets[:-1], log.leader[:-1, :2], log.scenario.graph_operator(),
                           log.scenario.b)


def episode_metrics(log: EpisodeLog) -> dict[str, Any]:
    """Summary figures of an episode.

    Returns a dict with ``iae`` (per robot ``{"x", "y"}``, the tables' metric: body frame, metric
    graph, leader term omitted, sampled at t = 0 … T − 1), ``mean_consensus_error`` (mean of ‖e_i‖
    of Eq. 38 over robots and samples, leader term included) [m], ``min_obstacle_distance``
    (closest approach of a point C to an obstacle centre) [m], ``d_safe`` (safe radius of that
    obstacle) [m], ``min_obstacle_clearance`` (smallest distance minus safe radius) [m],
    ``min_inter_robot_distance`` [m], ``collisions`` (number of collision onsets over all robots, as
    the env flags them), ``obstacle_collisions`` (onsets of a robot inside an obstacle's safe radius,
    summed over robots), ``robot_collisions`` (onsets of a pair of robots closer than
    2 · robot_radius, counted once per pair), ``final_consensus_error`` (mean ‖e_i‖ of Eq. 38 after
    the last step) [m], ``final_formation_error`` (mean ‖p_i − p_L − Δ_i‖ after the last step) [m],
    ``saturated_steps`` (robot-steps with a clipped action) and ``steps``; with a communication
    model also ``delivery_ratio`` (messages neither lost nor out of range, of those posted on every
    link) and ``leader_unreachable_s`` (time [s] with a robot cut off from the leader by the range).

    The samples include the start and the state after the last step (T + 1 samples).
    """
    sc = log.scenario
    errors = iae(table_errors(log), sc.dt)
    out: dict[str, Any] = {
        "iae": {a: {"x": float(errors[i, 0]), "y": float(errors[i, 1])} for i, a in enumerate(sc.agents)},
        "mean_consensus_error": float(np.linalg.norm(consensus_errors(log), axis=-1).mean()),
    }
    pos = log.poses[..., :2]
    final = consensus_error(pos[-1], log.offsets[-1], log.leader[-1, :2], sc.graph_operator(), sc.b)
    out.update(final_consensus_error=float(np.linalg.norm(final, axis=-1).mean()),
               final_formation_error=float(np.linalg.norm(pos[-1] - log.offsets[-1] - log.leader[-1, :2],
                                                          axis=-1).mean()))
    if sc.obstacles:
        if log.obstacles is not None:  # moving obstacles: their centres at each sample
            dist = np.linalg.norm(pos[:, :, None, :] - log.obstacles[:, None, :, :], axis=-1)
        else:
            dist = obstacle_distances(pos, sc.obstacle_array)  # (T+1, n, m)
        clearance = dist - sc.safe_radii
        k = int(np.unravel_index(np.argmin(dist), dist.shape)[-1])
        out.update(min_obstacle_distance=float(dist.min()), d_safe=float(sc.safe_radii[k]),
                   min_obstacle_clearance=float(clearance.min()),
                   obstacle_collisions=onsets((clearance < 0).any(axis=-1)))
    else:
        out.update(min_obstacle_distance=float("inf"), d_safe=None, min_obstacle_clearance=float("inf"),
                   obstacle_collisions=0)
    pairs = [contact_pairs(p, sc.robot_radius) for p in pos]
    pair_onsets = sum(len(now - before) for before, now in zip([set()] + pairs[:-1], pairs))
    out.update(min_inter_robot_distance=min_inter_robot_distance(pos), collisions=onsets(log.collided),
               robot_collisions=pair_onsets, saturated_steps=int(log.saturated.sum()), steps=log.steps)
    if log.comms is not None:
        out.update(delivery_ratio=float(log.comms["delivery_ratio"]),
                   leader_unreachable_s=float(log.comms["leader_unreachable_s"]))
    return out
