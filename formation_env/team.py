"""The environment's per-step computations, over a leading batch axis of E copies of one team.

:class:`~formation_env.env.FormationEnv` (E = 1) and :func:`~formation_env.vector.vector_env`
(E copies stepped as one batch) both call :class:`TeamKernel`, so the observations, rewards and
infos of the module docstring of :mod:`formation_env.env` are defined here once.

Shapes: plant states ``x`` (E, n, nx), inputs (E, n, 2), leader poses (E, 3), leader messages (E, 7)
``[p_L, cos θ_L, sin θ_L, ẋ_L, ẏ_L, θ̇_L]``, formation offsets (n, 2) or (E, n, 2), obstacles (m, 3)
rows ``[x, y, radius]`` [m]. Every operation is element-wise over the batch axis or a per-copy product
of the same shape as a single env's, so E copies give, bit for bit, the numbers of E single envs.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from .dynamics import BatchIntegrator, body_velocity, kinematic_rates, state_dim
from .layout import LEADER, NEARBY, NEIGHBOUR, OBS_NEARBY, OBS_NEIGHBOUR, OBS_OBSTACLE, OBSTACLE, OWN, ObsLayout
from .leader import broadcast_velocity, leader_trajectory
from .metrics import CONTACT_DENSE_LIMIT, add_leader_term, body_frame_abs, disagreement, obstacle_offsets
from .scenario import Scenario
from .team_native import NativeFrame

__all__ = ["NEARBY_DENSE_LIMIT", "START_ATTEMPTS", "LeaderTrack", "TeamKernel", "start_poses"]

logger = logging.getLogger(__name__)

NEARBY_DENSE_LIMIT = 64
"""Teams up to this size find their nearby robots from all n² distances; larger ones query a k-d tree."""
START_ATTEMPTS = 100
"""Draws of noisy start poses before :func:`start_poses` gives up (each must clear the obstacles)."""

_POSITION, _HEADING, _VELOCITY, _OFFSET, _ERROR = (OWN[name] for name in ("position", "heading", "velocity", "offset",
                                                                         "error"))
_LEADER_MASK, _LEADER_GAIN = LEADER.index("mask"), LEADER.index("gain")
_LEADER_REL, _LEADER_SHARED = LEADER["relative_position"], LEADER.span("heading", "velocity")
_NB_MASK, _NB_WEIGHT = NEIGHBOUR.index("mask"), NEIGHBOUR.index("weight")
_NB_RELATIVE = NEIGHBOUR.span("relative_position", "relative_offset")
"""A neighbour slot's p_j − p_i, ṗ_j − ṗ_i, Δ_j − Δ_i (6 columns, in this order)."""
_OB_MASK, _OB_REL, _OB_SAFE = OBSTACLE.index("mask"), OBSTACLE["relative_position"], OBSTACLE.index("safe_radius")
_NEAR_MASK, _NEAR_RELATIVE = NEARBY.index("mask"), NEARBY.span("relative_position", "relative_velocity")


def _slots(out: np.ndarray, start: int, count: int, width: int) -> np.ndarray:
    """Columns ``start … start + count·width`` of ``out`` (E, n, D) as a writable view (E, n, count, width)."""
    view = out[..., start:start + count * width]
    return view.reshape(*view.shape[:-1], count, width)  # splits the last axis: always a view


def _graph_sum(xi: np.ndarray, laplacian: Any) -> np.ndarray:
    """``(L ξ)_i`` for ξ (E, n, 2): one product per copy (dense), or one sparse product over all copies
    (each column of a CSR product sums its row in the same order, so both equal E single products)."""
    return laplacian @ xi if isinstance(laplacian, np.ndarray) else disagreement(xi, laplacian)


def start_poses(scenario: Scenario, start_noise: float, heading_noise: float, rng: np.random.Generator) -> np.ndarray:
    """Start poses (n, 3) ``[x_c, y_c, θ]``: the scenario's, plus uniform noise of half-width
    ``start_noise`` [m] on the positions and ``heading_noise`` [rad] on the headings drawn from ``rng``
    (redrawn until clear of the obstacles, :data:`START_ATTEMPTS` times at most; then ``ValueError``)."""
    poses = scenario.poses0
    if start_noise == 0 and heading_noise == 0:
        return poses
    n = scenario.n
    for _ in range(START_ATTEMPTS):
        noisy = poses.copy()
        noisy[:, :2] += rng.uniform(-start_noise, start_noise, (n, 2))
        noisy[:, 2] += rng.uniform(-heading_noise, heading_noise, n)
        try:
            scenario.check_clear_of_obstacles(noisy[:, :2])
        except ValueError:
            continue
        return noisy
    raise ValueError(f"could not draw start poses clear of the obstacles in {START_ATTEMPTS} attempts; "
                     f"reduce start_noise={start_noise}")


class LeaderTrack:
    """The virtual leader by step index: poses (K, 3), commands, broadcast velocities (K, 3), the
    message it broadcasts (K, 7) and, with ``offsets_frame="leader"``, the formation offsets (K, n, 2).

    The trajectory is computed for ``steps`` steps at construction and extended on demand
    (:meth:`extend`, doubling the horizon); every copy of a team shares it.
    """

    def __init__(self, scenario: Scenario, backend: str, steps: int) -> None:
        self.scenario = scenario
        self.backend = backend
        self.poses = np.empty((0, 3))
        self.commands = np.empty((0, 2))
        self.velocities = np.empty((0, 3))
        self.messages = np.empty((0, 7))
        self.offsets: np.ndarray | None = None
        self.extend(steps)

    def extend(self, steps: int) -> None:
        """Make sample indices 0 … ``steps`` available."""
        have = len(self.poses)
        if steps < have:
            return
        sc = self.scenario
        if have == 0:
            poses, commands = leader_trajectory(sc.leader, sc.dt, steps, backend=self.backend)
        else:  # continue from the last known pose, doubling the horizon
            more = max(steps + 1 - have, have)
            tail, new_cmds = leader_trajectory(sc.leader, sc.dt, more, backend=self.backend,
                                               first_step=have - 1, start=self.poses[-1])
            poses = np.vstack([self.poses, tail[1:]])
            commands = np.vstack([self.commands, new_cmds])
        self.poses, self.commands = poses, commands
        self.velocities = broadcast_velocity(poses, commands, sc.leader)
        headings = poses[:, 2].tolist()
        messages = np.empty((len(poses), 7))
        messages[:, :2] = poses[:, :2]
        messages[:, 2] = [math.cos(h) for h in headings]
        messages[:, 3] = [math.sin(h) for h in headings]
        messages[:, 4:] = self.velocities
        self.messages = messages
        if sc.offsets_frame != "world":
            self.offsets = np.stack([sc.offsets_at(h) for h in poses[:, 2]])


class TeamKernel:
    """Read-only tables of one team and its per-step computations over a leading batch axis.

    Parameters
    ----------
    scenario : the team's scenario (its world models included: they set the observation layout)
    plant : ``"dynamic"`` or ``"kinematic"``
    config : the env's :class:`~formation_env.env.EnvConfig`

    Attributes
    ----------
    layout : the observation layout; ``obs_dim`` its size
    u_high : upper action bounds [(2,) or (n, 2)] (float64 of the float32 action spaces; the lower
        bounds are their negatives)
    integrators : ``(rows, BatchIntegrator)`` per kind of robot
    native : the compiled ideal-world frame (:class:`~formation_env.team_native.NativeFrame`), or None
        where the team has none (see :meth:`NativeFrame.build`)
    """

    def __init__(self, scenario: Scenario, plant: str, config: Any) -> None:
        sc = scenario
        self.scenario, self.plant, self.n = sc, plant, sc.n
        self.nx = state_dim(plant)
        self.robot_radius = float(sc.robot_radius)
        self.sensing_radius = config.sensing_radius
        self.collision_penalty = config.collision_penalty
        self.nbr_index, self.nbr_weight = sc.neighbours(config.max_neighbours)
        self.n_slots = self.nbr_index.shape[1]
        self.nbr_mask = (self.nbr_weight > 0).astype(float)
        self.nbr_mask3 = self.nbr_mask[:, :, None]
        self._slots_full = bool(self.nbr_mask.all())
        self.lap = sc.graph_operator()
        self.metric_lap = None if sc.metric_adjacency == sc.adjacency else sc.graph_operator(metric=True)
        self.b = sc.b
        self.pinned_col = (self.b > 0).astype(float)[:, None]
        # [v, ω] = [φ̇_r, φ̇_l] @ W, rows taken from the model's own map (Eq. 29–30); a team of different
        # robots has one W and one look-ahead D per robot
        params = [sc.params_of(i) for i in range(self.n)]
        wheel_to_body = np.array([[body_velocity(1.0, 0.0, p), body_velocity(0.0, 1.0, p)] for p in params])
        if sc.robot_params is None:
            self.d, self.wheel_to_body = sc.robot.D, wheel_to_body[0]
        else:
            self.d, self.wheel_to_body = np.array([p.D for p in params]), wheel_to_body
        self.obstacles = sc.obstacle_array
        self.safe = sc.safe_radii
        self.no_clearance = np.full(self.n, np.inf)
        motor = sc.motor
        if motor is not None and plant != "dynamic":
            logger.warning("scenario %r: its [motor] model applies to the dynamic plant only; not used on the %s "
                           "plant", sc.name, plant)
            motor = None
        self.integrators = [(rows, BatchIntegrator(plant, p, sc.dt, backend=config.backend, threads=config.threads,
                                                   motor=motor))
                            for p, rows in sc.robot_kinds()]
        self.layout = ObsLayout(self.n_slots, config.obstacle_slots, config.nearby_slots, ages=sc.comms is not None,
                                obstacle_velocities=sc.moving_obstacles)
        self.obs_dim = self.layout.size
        self.obstacle_slots_used = min(config.obstacle_slots, len(self.obstacles))
        self.nearby_k = min(self.layout.nearby, self.n - 1)
        self._inf_diagonal = np.where(np.eye(self.n, dtype=bool), np.inf, 0.0)
        self._index_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._other = np.array([[[1], [0]]])
        self._template = self._constant_columns()
        self.native = NativeFrame.build(self, config)

    def set_action_bounds(self, u_high: np.ndarray, control_weight: float) -> None:
        """Clip to ``±u_high`` [(2,) or (n, 2)] and weigh the effort by ``control_weight / u_high²``."""
        self.u_high = u_high
        self.u_low = -u_high
        self.effort_weight = control_weight / np.square(u_high)

    def _constant_columns(self) -> np.ndarray:
        """(n, D) float32: the columns that do not change in the ideal world (leader mask and gain,
        neighbour masks and weights, obstacle masks), zeros elsewhere."""
        lay, n = self.layout, self.n
        out = np.zeros((1, n, self.obs_dim), dtype=np.float32)
        out[..., lay.leader.start + _LEADER_GAIN] = self.b
        out[..., lay.leader.start + _LEADER_MASK] = self.pinned_col[:, 0]
        if self.n_slots:
            nb = _slots(out, lay.neighbour_start, self.n_slots, OBS_NEIGHBOUR)
            nb[..., _NB_WEIGHT] = self.nbr_weight
            nb[..., _NB_MASK] = self.nbr_mask
        used = self.obstacle_slots_used
        if used:
            ob = _slots(out, lay.obstacle_start, used, OBS_OBSTACLE)
            ob[..., _OB_MASK] = 1.0
            if len(self.obstacles) == 1:
                ob[..., _OB_SAFE] = self.safe[0]
        return out[0]

    # ------------------------------------------------------------------ dynamics
    def clip(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inputs (…, n, 2) clipped to the bounds, and whether each robot's was (…, n)."""
        clipped = np.minimum(np.maximum(u, self.u_low), self.u_high)
        return clipped, (clipped != u).any(axis=-1)

    def integrate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Plant states (E, n, nx) one step on under held inputs ``u`` (E, n, 2), each kind of robot by
        its own integrator; ``FloatingPointError`` when a robot leaves the model's range."""
        e, n, nx = x.shape
        if len(self.integrators) == 1:
            return self.integrators[0][1].step(x.reshape(e * n, nx), u.reshape(e * n, 2)).reshape(e, n, nx)
        out = np.empty_like(x)
        for rows, integrator in self.integrators:
            k = len(rows)
            step = integrator.step(x[:, rows].reshape(e * k, nx), u[:, rows].reshape(e * k, 2))
            out[:, rows] = step.reshape(e, k, nx)
        return out

    def body_velocity(self, x: np.ndarray) -> np.ndarray:
        """``[v, ω]`` (…, n, 2) of the wheel speeds of dynamic-plant states ``x`` (…, n, 5)."""
        if self.wheel_to_body.ndim == 2:
            return x[..., 3:] @ self.wheel_to_body
        return np.einsum("...ni,nij->...nj", x[..., 3:], self.wheel_to_body)

    # ------------------------------------------------------------------ the shared quantities
    def frame(self, x: np.ndarray, applied: np.ndarray, offsets: np.ndarray, lead_pose: np.ndarray,
              obstacles: np.ndarray | None = None, message: np.ndarray | None = None) -> dict[str, Any]:
        """What observations, rewards and infos share at states ``x`` (E, n, nx).

        With the leader ``message`` (E, 7) every pinned robot hears now, the frame comes from the
        compiled :class:`~formation_env.team_native.NativeFrame` where the team has one (:attr:`native`:
        the ideal world; not with moving ``obstacles``): only ``consensus``, ``table``, ``collided``,
        ``clearance`` and the observations ``obs`` (E, n, D) that :meth:`observe` then returns (for that
        message).

        ``applied`` (E, n, 2): the inputs held over the last step (the kinematic plant's velocity);
        ``offsets`` (n, 2) or (E, n, 2) [m]; ``lead_pose`` (E, 3); ``obstacles`` (m, 3) now (default the
        scenario's). Returns arrays with a leading E: ``pos``, ``cos``, ``sin`` (of θ), ``vel`` ([v, ω]),
        ``offsets``, ``lead_pose``, ``consensus`` (e_i of Eq. 38), ``table`` (the tables' metric),
        ``collided``, ``clearance`` (E, n), ``clearance_all`` (E, n, m), ``obstacle_delta`` (E, n, m, 2)
        ``c_k − p_i``, ``own`` (E, n, 6) ``[p, ṗ, Δ]`` of point C, and the nearby robots: ``near``
        (E, n, k) their indices, nearest first, ``near_seen`` whether within the sensing radius.
        """
        if message is not None and self.native is not None and obstacles is None:
            return self.native.frame(x, applied, offsets, lead_pose, message)
        pos = x[..., :2]
        e, n = pos.shape[:2]
        theta = x[..., 2]
        cos, sin = np.cos(theta), np.sin(theta)
        vel = self.body_velocity(x) if self.plant == "dynamic" else applied
        xi = pos - offsets
        dis = _graph_sum(xi, self.lap)
        consensus = add_leader_term(dis, xi, lead_pose[..., :2], self.b)
        table = body_frame_abs(dis if self.metric_lap is None else _graph_sum(xi, self.metric_lap), cos, sin)
        own = np.empty((e, n, 6))
        own[..., :2] = pos
        own[..., 2], own[..., 3], _ = kinematic_rates(cos, sin, vel[..., 0], vel[..., 1], self.d)
        own[..., 4:] = offsets
        obstacles = self.obstacles if obstacles is None else obstacles
        m, k = len(obstacles), self.nearby_k
        dense = n <= NEARBY_DENSE_LIMIT
        d2 = delta = clearance_all = None
        if dense and (m or k or n <= CONTACT_DENSE_LIMIT):
            # one difference for every robot-robot (p_j − p_i) and robot-obstacle (c_k − p_i) vector, laid
            # out copy-last, (n, n + m, 2, E), so that its loops run over the copies however small the team
            points = np.empty((n + m, 2, e))
            points[:n] = pos.transpose(1, 2, 0)
            points[n:] = obstacles[:, :2, None]
            diff = points[None] - points[:n, None]
            square = np.square(diff)
            sq = square[:, :, 0] + square[:, :, 1]  # ‖·‖², as a sum over the last axis gives it
            d2 = (sq[:, :n] + self._inf_diagonal[:, :, None]).transpose(2, 0, 1)  # (E, n, n); none to itself
            if m:
                delta = diff[:, n:].transpose(3, 0, 1, 2)
                clearance_all = (np.sqrt(sq[:, n:]) - self.safe[:, None]).transpose(2, 0, 1)
        elif m:
            delta = obstacle_offsets(pos, obstacles)
            clearance_all = np.sqrt(np.square(delta).sum(axis=-1)) - self.safe
        near = near_d2 = trees = None
        if n > CONTACT_DENSE_LIMIT or (k and not dense):
            trees = [cKDTree(p) for p in pos]
        if k:
            copy, robot = self._index(e)
            if dense:  # nearest first, ties by index (a stable sort); two robots: the other one
                near = self._other if n == 2 else d2.argsort(axis=-1, kind="stable")[..., :k]
                near_d2 = d2[copy, robot, near]
                dist = np.sqrt(near_d2)
            else:  # robots beyond the sensing radius come back at distance inf (index n): never seen
                bound = self.sensing_radius * (1.0 + 1e-9)
                found = [tree.query(p, k=k + 1, distance_upper_bound=bound) for tree, p in zip(trees, pos)]
                dd = np.stack([d.reshape(n, k + 1) for d, _ in found])
                ii = np.stack([i.reshape(n, k + 1) for _, i in found])
                # without the robot itself (a robot at the same place may come before it), then nearest
                # first with ties by index, as the dense path orders them
                itself = ii == np.arange(n)[:, None]
                keep = np.arange(k + 1) != np.where(itself.any(-1), itself.argmax(-1), k)[..., None]
                dd, ii = dd[keep].reshape(e, n, k), ii[keep].reshape(e, n, k)
                order = np.lexsort((ii, dd), axis=-1)
                dist = np.take_along_axis(dd, order, -1)
                near = np.minimum(np.take_along_axis(ii, order, -1), n - 1)
            near_seen = dist <= self.sensing_radius
        else:
            near_seen = None
        collided = self._contacts(pos, d2, near_d2, trees)
        if m:
            clearance = clearance_all[..., 0] if m == 1 else clearance_all.min(axis=-1)
            collided |= clearance < 0
        else:
            clearance = np.full((e, n), np.inf)
        return dict(pos=pos, cos=cos, sin=sin, vel=vel, offsets=offsets, lead_pose=lead_pose, consensus=consensus,
                    table=table, collided=collided, clearance=clearance, clearance_all=clearance_all,
                    obstacle_delta=delta, own=own, near=near, near_seen=near_seen)

    def _contacts(self, pos: np.ndarray, d2: np.ndarray | None, near_d2: np.ndarray | None,
                  trees: list | None) -> np.ndarray:
        """Robots (E, n) within ``2 · robot_radius`` of another: from the squared distances between robots
        (``d2``, or ``near_d2`` (E, n, k) of the nearest ones) for teams up to
        :data:`~formation_env.metrics.CONTACT_DENSE_LIMIT`, else from the copies' k-d trees."""
        e, n = pos.shape[:2]
        radius = self.robot_radius
        if radius <= 0 or n < 2:
            return np.zeros((e, n), dtype=bool)
        reach = 2.0 * radius
        if n <= CONTACT_DENSE_LIMIT:
            return near_d2[..., 0] <= reach**2 if near_d2 is not None else (d2 <= reach**2).any(axis=-1)
        hit = np.zeros((e, n), dtype=bool)
        for row, tree in zip(hit, trees):
            row[tree.query_pairs(reach, output_type="ndarray").ravel()] = True
        return hit

    def _index(self, e: int) -> tuple[np.ndarray, np.ndarray]:
        """Index arrays ``(copy (E, 1, 1), robot (1, n, 1))`` (cached per E) to gather one entry per robot."""
        index = self._index_cache.get(e)
        if index is None:
            index = self._index_cache[e] = (np.arange(e)[:, None, None], np.arange(self.n)[None, :, None])
        return index

    def own_rows(self, pos: np.ndarray, cos: np.ndarray, sin: np.ndarray, vel: np.ndarray,
                 offsets: np.ndarray) -> np.ndarray:
        """``[p, ṗ, Δ]`` (…, n, 6) of point C: what a robot sends its neighbours (the neighbour slots'
        relative fields, in their column order: position, velocity, offset)."""
        own = np.empty((*pos.shape[:-1], 6))
        own[..., :2] = pos
        own[..., 2], own[..., 3], _ = kinematic_rates(cos, sin, vel[..., 0], vel[..., 1], self.d)
        own[..., 4:] = offsets
        return own

    # ------------------------------------------------------------------ rewards and observations
    def reward(self, f: dict[str, Any], clipped: np.ndarray) -> np.ndarray:
        """``−(‖e_i‖² + w_u ‖u_i / u_max‖²) − penalty · collided_i`` (E, n) for clipped inputs (E, n, 2)."""
        if "obs" in f:  # a compiled frame
            return self.native.reward(f, clipped, self.effort_weight, self.collision_penalty)
        sq = np.square(clipped)
        effort = sq @ self.effort_weight if self.effort_weight.ndim == 1 else (sq * self.effort_weight).sum(axis=-1)
        return -(np.square(f["consensus"]).sum(axis=-1) + effort) - self.collision_penalty * f["collided"]

    def observe(self, f: dict[str, Any], leader_held: np.ndarray, leader_has: np.ndarray | None = None, *,
                own: tuple[np.ndarray, ...] | None = None, links: tuple[np.ndarray, np.ndarray] | None = None,
                nearby_noise: np.ndarray | None = None, ages: np.ndarray | None = None,
                obstacle_velocities: np.ndarray | None = None) -> np.ndarray:
        """Observations (E, n, D) float32 of the frame ``f`` (:meth:`frame`), laid out by :attr:`layout`.

        ``leader_held``: the leader message (E, 7) every pinned robot hears now, or (E, n, 7) the one each
        robot holds, with ``leader_has`` (E, n, 1) 1 where it holds one. The imperfect world adds:
        ``own`` ``(p, cos θ, sin θ, [v, ω], e, [p, ṗ, Δ])`` measured; ``links`` the neighbour slots'
        delivered-message mask (E, n, K) and held messages (E, n, K, 6); ``nearby_noise`` (E, n, R, 4);
        ``ages`` (E, n, 1 + K) [s]; ``obstacle_velocities`` (m, 2) [m/s].
        """
        if "obs" in f:  # a compiled frame: its observations (of the message it was given)
            if own is not None or links is not None or nearby_noise is not None or ages is not None \
                    or obstacle_velocities is not None or leader_has is not None:
                raise ValueError("a compiled frame (frame(..., message=...)) has the ideal world's observations only")
            return f["obs"]
        lay, n = self.layout, self.n
        e = f["pos"].shape[0]
        out = np.empty((e, n, self.obs_dim), dtype=np.float32)
        out[...] = self._template
        if own is None:
            pos, cos, sin, vel, error, own6 = f["pos"], f["cos"], f["sin"], f["vel"], f["consensus"], f["own"]
        else:
            pos, cos, sin, vel, error, own6 = own
        out[..., _POSITION] = pos
        out[..., _HEADING.start] = cos
        out[..., _HEADING.start + 1] = sin
        out[..., _VELOCITY] = vel
        out[..., _OFFSET] = f["offsets"]
        out[..., _ERROR] = error
        # the leader block: its message relative to the own position, where the robot holds one
        held = leader_held[:, None, :] if leader_held.ndim == 2 else leader_held
        lead = out[..., lay.leader]
        if leader_has is None:  # the pinned robots (the mask is a constant column)
            has = self.pinned_col
        else:
            has = leader_has
            lead[..., _LEADER_MASK] = has[..., 0]
        lead[..., _LEADER_REL] = has * (held[..., :2] - pos)
        lead[..., _LEADER_SHARED] = has * held[..., 2:]
        if self.n_slots:
            nb = _slots(out, lay.neighbour_start, self.n_slots, OBS_NEIGHBOUR)
            if links is None:  # × the slot masks (× 1 changes no number: skipped when every slot is used)
                rel = own6[:, self.nbr_index] - own6[:, :, None, :]
                nb[..., _NB_RELATIVE] = rel if self._slots_full else rel * self.nbr_mask3
            else:  # the held message of each slot's link, relative to the own measured state
                mask, slot_held = links
                nb[..., _NB_MASK] = mask
                nb[..., _NB_RELATIVE] = (slot_held - own6[:, :, None, :]) * mask[..., None]
        used = self.obstacle_slots_used
        near = None
        if used:
            delta = f["obstacle_delta"]
            if len(self.obstacles) == 1:
                rel = delta[:, :, :1]
            else:  # nearest first by clearance
                near = f["clearance_all"].argsort(axis=-1, kind="stable")[..., :used]
                copy, robot = self._index(e)
                rel = delta[copy, robot, near]
            ob = _slots(out, lay.obstacle_start, used, OBS_OBSTACLE)
            ob[..., _OB_REL] = rel
            if near is not None:
                ob[..., _OB_SAFE] = self.safe[near]
        k = self.nearby_k
        if k:  # the R nearest other robots within the sensing radius, nearest first: [1, p_j − p_i, ṗ_j − ṗ_i]
            true6, seen = f["own"], f["near_seen"]
            copy, _ = self._index(e)
            rel = true6[copy, f["near"], :4] - true6[:, :, None, :4]
            if nearby_noise is not None:
                rel = rel + nearby_noise[:, :, :k]
            slots = _slots(out, lay.nearby_start, lay.nearby, OBS_NEARBY)
            slots[:, :, :k, _NEAR_MASK] = seen
            slots[:, :, :k, _NEAR_RELATIVE] = np.where(seen[..., None], rel, 0.0)
        if ages is not None:
            out[..., lay.ages_start:lay.velocities_start] = ages
        if obstacle_velocities is not None and used:
            if near is None:
                near = np.zeros((e, n, 1), dtype=np.intp)
            _slots(out, lay.velocities_start, lay.obstacles, 2)[:, :, :used] = obstacle_velocities[near]
        return out
