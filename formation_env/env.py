"""# Formation environment (`formation_v1`)

A PettingZoo `ParallelEnv` of `n` differential-drive robots that must hold a formation around a
virtual leader while avoiding circular obstacles. All robots act at once, every `dt` seconds; the
input is held over the step (ZOH) and the plant is integrated with RK4 (see
`formation_env.dynamics`). Agents are `robot_0 … robot_{n−1}`; all of them finish together.

## Actions (float32 Box (2,), symmetric bounds from the scenario's `bounds`)

| plant | action | bounds |
|---|---|---|
| `dynamic` | wheel torques `[τ_r, τ_l]` [N·m] | `±bounds.torque` (0.25) |
| `kinematic` | forward speed `v` [m/s] and yaw rate `ω` [rad/s] of Eq. 28 | `±bounds.speed`, `±bounds.yaw_rate` |

Out-of-range actions are clipped and flagged (`infos[a]["saturated"]`); NaN/inf, a wrong shape, a
missing or unknown agent raise `ValueError` naming the agent.

## Observation of robot i (float32 Box, world frame, only what robot i can know)

| slice | content |
|---|---|
| 0:2 | own position `p_i` of point C [m] |
| 2:4 | `cos θ_i`, `sin θ_i` |
| 4:6 | own body velocity `v_i` [m/s], `ω_i` [rad/s] |
| 6:8 | own formation offset `Δ_i(t)` [m] |
| 8:10 | consensus error `e_i` of Eq. 38 [m] (computable from the rest) |
| 10:19 | leader block: `mask, b_i, p_L − p_i (2), cos θ_L, sin θ_L, broadcast velocity [ẋ_L, ẏ_L, θ̇_L]`; all zero when `b_i = 0` |
| 19:19+8K | K neighbour slots: `mask, a_ij, p_j − p_i (2), ṗ_j − ṗ_i (2), Δ_j − Δ_i (2)`; in-neighbours in index order, zero-padded |
| …+4M | M obstacle slots, nearest first by clearance: `mask, c_k − p_i (2), d_safe,k` |
| …+5R | R nearby-robot slots, nearest first: `mask, p_j − p_i (2), ṗ_j − ṗ_i (2)` of any other robot within `sensing_radius` (default 2 m), zero-padded |

`K` = `max_neighbours` (default: the largest in-degree of the scenario's graph), `M` =
`obstacle_slots` (default 2) and `R` = `nearby_slots` (default 4); `env.layout` (an
`formation_env.layout.ObsLayout`) gives every block's slice. Velocities `ṗ` are those of point C.
`state()` returns the global state: every robot's plant state, the leader pose and broadcast
velocity, and the time. Version 1 (`formation_v1`) added the nearby-robot slots at the end;
`nearby_slots=0` gives version 0's layout.

## Reward of robot i

`r_i = −(‖e_i‖² + control_weight · ‖u_i / u_max‖²) − collision_penalty · collided_i`, with `e_i` the
consensus error of Eq. 38 after the step. A collision is a robot's point C inside an obstacle's safe
radius (`radius + robot_radius`) or two robots within `2 · robot_radius`. With
`terminate_on_collision=True` a collision ends the episode for every robot. Episodes are truncated
at `max_cycles` steps (default: the scenario's `duration / dt`).

## Infos of robot i

`table_error` (the tables' metric `[|e_x|, |e_y|]`, body frame, metric graph, leader term omitted;
its former key `formation_error` still reads it, with a `DeprecationWarning`),
`obstacle_clearance` (smallest distance to an obstacle centre minus its safe radius; inf without
obstacles), `collision`, `saturated`, `out_of_range` (True on the step where a robot left the
model's range, speeds far beyond any real robot's, which terminates the episode). Every step's infos
and reset()'s have these same keys. The consensus error `e_i` of Eq. 38 is in the observation
(slice 8:10). No wall-clock values.

## An imperfect world (all off by default; `docs/world.md`)

The scenario's `comms`, `sensing`, `disturbance` and `motor` models (or options of the same names,
which replace them) and moving obstacles change what the robots see and how they move: the
neighbour and leader blocks hold the last *delivered* messages, relative to the robot's *measured*
own state, and `e_i` is computed from them; `1 + K` message ages [s] (with `comms`) and the obstacle
slots' velocities `[ẋ, ẏ]` (2M, with moving obstacles) follow the table's blocks, in that order;
`infos[a]["messages"]` reports each in-link's deliveries. The reward keeps the true error. Every draw
comes from the env's generator, one stream per model.
"""  # noqa: E501 (a Markdown document: its table rows are longer than a code line)

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, fields
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec
from scipy.spatial import cKDTree

from ._deprecation import renamed_keywords, warn_renamed
from .comms import CommsModel, LinkState
from .disturbance import DisturbanceProcess
from .dynamics import (
    BACKENDS,
    BatchIntegrator,
    body_velocity,
    check_backend,
    check_plant,
    kinematic_rates,
    native_backend,
    state_dim,
)
from .layout import (
    LEADER,
    NEARBY,
    NEIGHBOUR,
    OBS_LEADER,
    OBS_NEARBY,
    OBS_NEIGHBOUR,
    OBS_OBSTACLE,
    OBS_OWN,
    OBSTACLE,
    OWN,
    ObsLayout,
)
from .leader import broadcast_velocity, leader_trajectory
from .metrics import add_leader_term, body_frame_abs, disagreement, obstacle_offsets, robot_contacts
from .numbers import REAL_KINDS, check_choice, check_int, check_real, real_array
from .obstacles import ObstacleMotion
from .registry import resolve_scenario
from .scenario import Scenario
from .world import WORLD_MODELS, world_model

if TYPE_CHECKING:
    from .render import RenderFrame

_OWN_FIELDS, _LEADER_FIELDS, _OBSTACLE_FIELDS = (tuple(f.name for f in b.fields) for b in (OWN, LEADER, OBSTACLE))
"""Field names of each block in column order: observations are joined in this order."""
_NB_MASK, _NB_WEIGHT = NEIGHBOUR.index("mask"), NEIGHBOUR.index("weight")
_NB_RELATIVE = NEIGHBOUR.span("relative_position", "relative_offset")
"""A neighbour slot's p_j − p_i, ṗ_j − ṗ_i, Δ_j − Δ_i (6 columns, in this order)."""
_NEAR_MASK, _NEAR_RELATIVE = NEARBY.index("mask"), NEARBY.span("relative_position", "relative_velocity")

__all__ = ["AgentInfo", "EnvConfig", "FormationEnv", "parallel_env", "env", "raw_env", "OBS_OWN", "OBS_LEADER",
           "OBS_NEIGHBOUR", "OBS_OBSTACLE", "OBS_NEARBY", "ObsLayout"]

logger = logging.getLogger(__name__)


_START_ATTEMPTS = 100


def _real_action(agent: str, value: Any) -> np.ndarray:
    """``value`` as a float64 (2,) action, or ``ValueError`` naming ``agent`` (:mod:`formation_env.numbers`)."""
    arr = real_array(value, f"action of {agent}")
    if arr.shape != (2,):
        raise ValueError(f"action of {agent} must have shape (2,), got shape {arr.shape}")
    return arr


@renamed_keywords(native=("backend", native_backend))
@dataclass(frozen=True)
class EnvConfig:
    """Options of the environment beyond the scenario (all keyword arguments of the constructor).

    Attributes
    ----------
    control_weight : weight ``w_u`` of the normalised input in the reward
    collision_penalty : reward penalty per step for a robot in collision
    terminate_on_collision : end the episode for all robots at the first collision
    max_neighbours : neighbour slots K in the observation (None: the largest in-degree)
    obstacle_slots : obstacle slots M in the observation
    nearby_slots : nearby-robot slots R in the observation (any robot within ``sensing_radius``,
        nearest first; graph neighbours included)
    sensing_radius : range [m] within which a robot senses another robot's position and velocity
    start_noise : half-width [m] of uniform noise added to the start positions at each reset
    heading_noise : half-width [rad] of uniform noise added to the start headings at each reset
    trail_length : number of past positions drawn by the renderer
    render_width, render_height : size of rendered frames [px]
    backend : how the dynamics run, one of :data:`~formation_env.dynamics.BACKENDS`: ``"native"``
        (default; compiled C, the CasADi VM without a C compiler) or ``"casadi"`` (the CasADi VM). The
        former ``native`` flag is still accepted (True: ``"native"``, False: ``"casadi"``) and readable
        as :attr:`native`, with a ``DeprecationWarning``
    threads : threads of the native dynamics for teams of 256 robots or more (1 below that), capped
        at the process's cores; None: :func:`wmr_infra.native.default_threads` (``OMP_NUM_THREADS``
        if set, else 1, so that environments in parallel processes never oversubscribe the cores)
    """

    control_weight: float = 0.01
    collision_penalty: float = 10.0
    terminate_on_collision: bool = False
    max_neighbours: int | None = None
    obstacle_slots: int = 2
    nearby_slots: int = 4
    sensing_radius: float = 2.0
    start_noise: float = 0.0
    heading_noise: float = 0.0
    trail_length: int = 200
    render_width: int = 640
    render_height: int = 640
    backend: str = "native"
    threads: int | None = None

    def __post_init__(self) -> None:
        for name in ("control_weight", "collision_penalty", "start_noise", "heading_noise"):
            check_real("EnvConfig", name, getattr(self, name), non_negative=True)
        check_real("EnvConfig", "sensing_radius", self.sensing_radius, positive=True)
        for name in ("obstacle_slots", "nearby_slots", "trail_length"):
            check_int("EnvConfig", name, getattr(self, name), 0)
        if self.threads is not None:
            check_int("EnvConfig", "threads", self.threads, 1)
        for name in ("render_width", "render_height"):  # pixels
            check_int("EnvConfig", name, getattr(self, name), 16)
        if self.max_neighbours is not None:
            check_int("EnvConfig", "max_neighbours", self.max_neighbours, 0)
        check_choice("EnvConfig", "backend", self.backend, BACKENDS)

    @property
    def native(self) -> bool:
        """Former flag: whether :attr:`backend` is ``"native"`` (``DeprecationWarning``)."""
        warn_renamed("EnvConfig.native", "EnvConfig.backend")
        return self.backend == "native"


def _former_options(options: dict[str, Any], owner: str, stacklevel: int) -> dict[str, Any]:
    """``options`` with the former ``native`` flag turned into ``backend`` (``DeprecationWarning``,
    ``stacklevel`` as for :func:`~formation_env._deprecation.warn_renamed`); both: ``TypeError``."""
    if "native" in options:
        if "backend" in options:
            raise TypeError(f"{owner}() got both native= (its former name) and backend=; give backend= only")
        options = dict(options)
        backend = native_backend(options.pop("native"))
        warn_renamed(f"{owner}(native=...)", f"backend={backend!r}", stacklevel=stacklevel)
        options["backend"] = backend
    elif isinstance(options.get("backend"), bool):
        options = {**options, "backend": check_backend(options["backend"], stacklevel=stacklevel)}
    return options


class AgentInfo(dict):
    """One agent's ``infos`` entry: a plain ``dict`` whose former key ``"formation_error"`` still reads
    ``"table_error"`` (``info["formation_error"]`` and ``info.get("formation_error")``, with a
    ``DeprecationWarning``). The former key is not listed among the keys, nor ``in`` the dict."""

    __slots__ = ()
    _FORMER_KEYS = MappingProxyType({"formation_error": "table_error"})

    def __missing__(self, key: Any) -> Any:
        new = self._FORMER_KEYS.get(key) if isinstance(key, str) else None
        if new is None or new not in self:
            raise KeyError(key)
        warn_renamed(f"infos[agent][{key!r}]", f"infos[agent][{new!r}]")
        return self[new]

    def get(self, key: Any, default: Any = None) -> Any:
        """``dict.get``, with the former key read as :meth:`__missing__` does."""
        if key in self:
            return self[key]
        new = self._FORMER_KEYS.get(key) if isinstance(key, str) else None
        if new is None or new not in self:
            return default
        warn_renamed(f"infos[agent][{key!r}]", f"infos[agent][{new!r}]")
        return self[new]


class FormationEnv(ParallelEnv):
    """Parallel PettingZoo environment of a robot team in formation (see the module docstring).

    Parameters
    ----------
    scenario : a registered name (``"case3"``, ``"case1.2"``, …), a TOML path or a :class:`Scenario`
    plant : ``"dynamic"`` or ``"kinematic"``; None uses the scenario's default
    max_cycles : episode length in steps; None uses ``scenario.steps``
    render_mode : None, ``"human"`` or ``"rgb_array"``
    **options : fields of :class:`EnvConfig` (and its former ``native=True/False``, now ``backend``,
        with a ``DeprecationWarning``); an unknown name raises ``TypeError``
    """

    metadata = {
        "render_modes": ["human", "rgb_array"],
        "name": "formation_v1",
        "is_parallelizable": True,
        "render_fps": 10,
    }

    def __init__(self, scenario: str | Path | Scenario = "case3", plant: str | None = None,
                 max_cycles: int | None = None, render_mode: str | None = None, **options: Any) -> None:
        options = _former_options(options, "FormationEnv", stacklevel=3)
        world = {k: options.pop(k) for k in WORLD_MODELS if k in options}
        known = {f.name for f in fields(EnvConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise TypeError(f"unknown option(s) {unknown}; known: {sorted(known | set(WORLD_MODELS))}")
        self.config = EnvConfig(**options)
        self.scenario = resolve_scenario(scenario)
        if world:  # the world's models given as options replace the scenario's
            self.scenario = self.scenario.with_(**{k: world_model(k, v, f"{k}=") for k, v in world.items()})
        self.plant = check_plant(plant if plant is not None else self.scenario.plant)
        if max_cycles is None:
            max_cycles = self.scenario.steps
        if isinstance(max_cycles, bool) or not isinstance(max_cycles, (int, np.integer)) or max_cycles < 1:
            raise ValueError(f"max_cycles must be a positive integer, got {max_cycles!r}")
        self.max_cycles = int(max_cycles)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": max(1, round(1.0 / self.scenario.dt))}

        sc = self.scenario
        self.n = sc.n
        self.possible_agents = sc.agents
        self.agents: list[str] = []
        self._agent_index = {a: i for i, a in enumerate(self.possible_agents)}
        # Precomputed, read-only helpers of the per-step computation.
        self._nbr_index, self._nbr_weight = sc.neighbours(self.config.max_neighbours)
        self._n_slots = self._nbr_index.shape[1]
        nbr_mask = (self._nbr_weight > 0).astype(float)
        self._nbr_mask3 = nbr_mask[:, :, None]
        self._nbr_mask = nbr_mask
        self._lap = sc.graph_operator()
        self._metric_is_control = sc.metric_adjacency == sc.adjacency
        self._metric_lap = self._lap if self._metric_is_control else sc.graph_operator(metric=True)
        self._b = sc.b
        self._pinned_col = (self._b > 0).astype(float)[:, None]
        self._b_col = self._b[:, None]
        self._rows = np.arange(self.n)[:, None]
        # [v, ω] = [φ̇_r, φ̇_l] @ W, rows taken from the model's own map (Eq. 29–30); a team of different
        # robots has one W and one look-ahead D per robot
        params = [sc.params_of(i) for i in range(self.n)]
        wheel_to_body = np.array([[body_velocity(1.0, 0.0, p), body_velocity(0.0, 1.0, p)] for p in params])
        if sc.robot_params is None:
            self._d, self._wheel_to_body = sc.robot.D, wheel_to_body[0]
        else:
            self._d, self._wheel_to_body = np.array([p.D for p in params]), wheel_to_body
        self._obstacles = sc.obstacle_array
        self._safe = sc.safe_radii
        self._no_clearance = np.full(self.n, np.inf)
        m_slots = self.config.obstacle_slots
        self._obstacle_slots_used = min(m_slots, len(self._obstacles))
        self._obstacle_mask = np.ones((self.n, self._obstacle_slots_used, 1))
        unused = m_slots - self._obstacle_slots_used
        self._obstacle_padding = np.zeros((self.n, OBS_OBSTACLE * unused)) if unused else None
        self._single_obstacle = np.zeros((self.n, 1), dtype=np.intp)
        self._offsets0 = sc.offsets_array
        motor = sc.motor
        if motor is not None and self.plant != "dynamic":
            logger.warning("scenario %r: its [motor] model applies to the dynamic plant only; not used on the %s "
                           "plant", sc.name, self.plant)
            motor = None
        # one integrator per kind of robot: (rows, integrator)
        self._integrators = [(rows, BatchIntegrator(self.plant, p, sc.dt, backend=self.config.backend,
                                                    threads=self.config.threads, motor=motor))
                             for p, rows in sc.robot_kinds()]
        self._nx = state_dim(self.plant)
        self._leader_poses = np.empty((0, 3))
        self._leader_commands = np.empty((0, 2))
        self._leader_vel = np.empty((0, 3))
        self._extend_leader(min(self.max_cycles, 4096))

        self.layout = ObsLayout(self._nbr_index.shape[1], self.config.obstacle_slots, self.config.nearby_slots,
                                ages=sc.comms is not None, obstacle_velocities=sc.moving_obstacles)
        self._setup_world()
        self.obs_dim = self.layout.size
        low, high = self.layout.bounds()
        obs_space = spaces.Box(low, high, dtype=np.float32)
        act_spaces: dict[tuple, spaces.Box] = {}  # one space object per distinct bound
        self.action_spaces = {}
        for a, high in zip(self.possible_agents, sc.action_high(self.plant).astype(np.float32)):
            key = tuple(high.tolist())
            self.action_spaces[a] = act_spaces.setdefault(key, spaces.Box(-high, high, dtype=np.float32))
        # clip to the float32 bounds of the space, so an action exactly at the bound is not "saturated"
        self._u_high = next(iter(act_spaces.values())).high.astype(np.float64) if len(act_spaces) == 1 else \
            np.array([self.action_spaces[a].high for a in self.possible_agents], dtype=np.float64)
        self._effort_weight = self.config.control_weight / np.square(self._u_high)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        state_len = self.n * self._nx + 7
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(state_len,), dtype=np.float32)

        self.np_random, self._np_random_seed = seeding.np_random(None)
        self._renderer = None
        self._trail: deque = deque(maxlen=max(1, self.config.trail_length))
        self._x = np.zeros((self.n, self._nx))
        self._x[:, :3] = sc.poses0
        self._u = np.zeros((self.n, 2))
        self._applied = self._u
        self._k = 0
        self._cache: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ the imperfect world
    def _setup_world(self) -> None:
        """The realisations of the scenario's comms, sensing and disturbance models (None when off).

        With comms or sensing, observations are built from messages: every robot posts its measured
        ``[p, ṗ, Δ]`` (6 values) on each out-link of the graph, the leader its ``[p_L, cos θ_L, sin θ_L,
        ẋ_L, ẏ_L, θ̇_L]`` on each leader link, and :class:`~formation_env.comms.LinkState` delivers them.
        """
        sc, n = self.scenario, self.n
        self._motion = ObstacleMotion(sc.obstacles, sc.dt) if sc.moving_obstacles else None
        self._sensing = sc.sensing
        self._messages = sc.comms is not None or sc.sensing is not None
        self._disturbance = DisturbanceProcess(sc.disturbance, n, sc.dt) if sc.disturbance is not None else None
        self._links = self._leader_links = None
        if not self._messages:
            return
        model = sc.comms if sc.comms is not None else CommsModel()
        a = sc.A_sparse
        receivers = np.repeat(np.arange(n), np.diff(a.indptr))
        self._links = LinkState(model, receivers, a.indices, 6, sc.dt)
        self._link_weight = a.data.astype(float)
        pinned = np.flatnonzero(self._b > 0)
        self._leader_links = LinkState(model, pinned, np.zeros(pinned.size, dtype=np.intp), 7, sc.dt,
                                       always=np.full(pinned.size, not model.leader))
        self._pinned_rows = pinned
        self._link_indptr = a.indptr.tolist()  # robot i's in-links: indptr[i] … indptr[i + 1] − 1
        deg = np.diff(a.indptr)
        slots = np.arange(self._n_slots)[None, :]
        # link of each neighbour slot (slots list the in-neighbours in index order); an empty slot
        # reads the extra row that _by_slot appends
        self._slot_link = np.where(slots < deg[:, None], a.indptr[:-1, None] + slots, a.nnz)
        self._unreachable_steps = 0

    def _by_slot(self, values: np.ndarray) -> np.ndarray:
        """Per-link ``values`` (L, …) laid out by neighbour slot (n, K, …); empty slots get zeros."""
        return np.concatenate([values, np.zeros((1, *values.shape[1:]), dtype=values.dtype)])[self._slot_link]

    def _reset_world(self) -> None:
        """Fresh realisations, each on its own generator drawn from the env's (only with a model on)."""
        if self._motion is not None:
            self._obstacles = self.scenario.obstacle_array
        if not self._messages and self._disturbance is None and self._motion is None:
            return
        seeds = self.np_random.integers(0, 2**63 - 1, size=5)
        streams = [np.random.default_rng(int(x)) for x in seeds]
        if self._messages:
            self._links.reset(streams[0])
            self._leader_links.reset(streams[1])
            self._sensing_rng = streams[2]
            self._unreachable_steps = 0
        if self._disturbance is not None:
            self._disturbance.reset(streams[3])
        if self._motion is not None:
            self._motion.reset(streams[4])

    def _measure_and_deliver(self, c: dict[str, Any]) -> None:
        """Add the measured own state, this step's deliveries and the perceived error to ``c``."""
        n, sens = self.n, self._sensing
        pos, vel = c["pos"], c["vel"]
        theta = self._x[:, 2]
        if sens is not None:
            rng = self._sensing_rng
            pos_m, th_m, vel_m = sens.own(rng, pos, theta, vel)
            cs_m = np.column_stack([np.cos(th_m), np.sin(th_m)])
            if c["obstacle_delta"] is not None:
                c["obstacle_delta"] = sens.relative(rng, c["obstacle_delta"], sens.relative_std)
            c["nearby_noise"] = rng.standard_normal((n, self.layout.nearby, 4)) \
                * np.repeat([sens.relative_std, sens.relative_velocity_std], 2)
        else:
            pos_m, cs_m, vel_m = pos, c["cs"], vel
        xd, yd, _ = kinematic_rates(cs_m[:, 0], cs_m[:, 1], vel_m[:, 0], vel_m[:, 1], self._d)
        own = np.column_stack([pos_m, xd, yd, c["offsets"]])
        lp = c["lead_pose"]
        links, lead = self._links, self._leader_links
        links.step(own, pos, pos)
        lead.step(self._leader_message()[None, :], lp[None, :2], pos)
        # Eq. 38 from what each robot knows: Σ_j a_ij (ξ_i − ξ_j) over held messages, + b_i (ξ_i − p_L)
        xi = pos_m - c["offsets"]
        w = self._link_weight * links.has
        term = w[:, None] * (xi[links.receivers] - (links.held[:, :2] - links.held[:, 4:6]))
        err = np.zeros((n, 2))
        np.add.at(err, links.receivers, term)
        rows = self._pinned_rows
        err[rows] += (self._b[rows] * lead.has)[:, None] * (xi[rows] - lead.held[:, :2])
        if self._k > 0 and self.scenario.comms is not None and self.scenario.comms.range is not None:
            self._unreachable_steps += not self._leader_reaches_all()  # once per step taken
        c.update(m_pos=pos_m, m_cs=cs_m, m_vel=vel_m, m_own=own, m_error=err)

    def _leader_reaches_all(self) -> bool:
        """Whether every robot has a path from the leader over the links in range now."""
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import breadth_first_order

        links, lead, n = self._links, self._leader_links, self.n
        up, lup = links.in_range, lead.in_range
        src = np.concatenate([links.senders[up], np.full(int(lup.sum()), n)])
        dst = np.concatenate([links.receivers[up], lead.receivers[lup]])
        graph = csr_matrix((np.ones(src.size), (src, dst)), shape=(n + 1, n + 1))
        return breadth_first_order(graph, n, directed=True, return_predecessors=False).size == n + 1

    def comms_statistics(self) -> dict[str, Any] | None:
        """The episode's message counts so far (None without a communication model): ``posted``,
        ``delivered`` (neither lost nor out of range), ``lost``, ``out_of_range`` (robot and leader links
        together), ``delivery_ratio`` and ``leader_unreachable_s`` (time [s] with some robot cut off
        from the leader over the links in range; 0 without ``range``)."""
        if self.scenario.comms is None:
            return None
        counts = {k: self._links.counts[k] + self._leader_links.counts[k] for k in self._links.counts}
        counts["delivery_ratio"] = counts["delivered"] / counts["posted"] if counts["posted"] else 1.0
        counts["leader_unreachable_s"] = self._unreachable_steps * self.scenario.dt
        return counts

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        """The (cached) observation space of ``agent``."""
        self._index_of(agent)
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        """The (cached) action space of ``agent``."""
        self._index_of(agent)
        return self.action_spaces[agent]

    def _index_of(self, agent: str) -> int:
        try:
            return self._agent_index[agent]
        except (KeyError, TypeError):
            raise ValueError(f"unknown agent {agent!r}; agents are robot_0 … robot_{self.n - 1}") from None

    # ------------------------------------------------------------------ leader
    def _extend_leader(self, steps: int) -> None:
        """Make the leader's trajectory available for sample indices 0 … steps."""
        have = len(self._leader_poses)
        if steps < have:
            return
        sc = self.scenario
        if have == 0:
            poses, commands = leader_trajectory(sc.leader, sc.dt, steps, backend=self.config.backend)
        else:  # continue from the last known pose, doubling the horizon
            more = max(steps + 1 - have, have)
            tail, new_cmds = leader_trajectory(sc.leader, sc.dt, more, backend=self.config.backend,
                                               first_step=have - 1, start=self._leader_poses[-1])
            poses = np.vstack([self._leader_poses, tail[1:]])
            commands = np.vstack([self._leader_commands, new_cmds])
        self._leader_poses = poses
        self._leader_commands = commands
        self._leader_vel = broadcast_velocity(poses, commands, sc.leader)

    @property
    def leader_pose(self) -> np.ndarray:
        """The leader's current pose ``[x, y, θ]`` (3,)."""
        self._extend_leader(self._k)
        return self._leader_poses[self._k].copy()

    @property
    def leader_velocity(self) -> np.ndarray:
        """The leader's current broadcast velocity ``[ẋ, ẏ, θ̇]`` (3,) (fidelity §2)."""
        self._extend_leader(self._k)
        return self._leader_vel[self._k].copy()

    # ------------------------------------------------------------------ public state
    @property
    def time(self) -> float:
        """Simulated time since the reset [s]."""
        return self._k * self.scenario.dt

    @property
    def step_count(self) -> int:
        """Steps taken since the reset."""
        return self._k

    @property
    def plant_state(self) -> np.ndarray:
        """Copy of every robot's plant state, (n, 5) dynamic or (n, 3) kinematic."""
        return self._x.copy()

    @property
    def poses(self) -> np.ndarray:
        """Copy of every robot's pose ``[x_c, y_c, θ]``, (n, 3)."""
        return self._x[:, :3].copy()

    @property
    def last_action(self) -> np.ndarray:
        """The (clipped) actions applied in the last step, (n, 2); zeros after a reset."""
        return self._u.copy()

    @property
    def velocities(self) -> np.ndarray:
        """Body velocities ``[v, ω]`` of every robot, (n, 2) (kinematic plant: the applied input, the
        disturbance included)."""
        if self.plant == "dynamic":
            return self._body_velocity(self._x)
        return np.array(self._applied, dtype=float)

    @property
    def obstacle_positions(self) -> np.ndarray:
        """The obstacles' centres now, (m, 2) [m] (they move with moving obstacles)."""
        return self._obstacles[:, :2].copy()

    @property
    def obstacle_velocities(self) -> np.ndarray:
        """The obstacles' velocities now, (m, 2) [m/s] (zero for static ones)."""
        return np.zeros((len(self._obstacles), 2)) if self._motion is None else self._motion.velocities.copy()

    @property
    def offsets(self) -> np.ndarray:
        """Current formation offsets Δ_i(t), (n, 2) (rotated with the leader if ``offsets_frame='leader'``)."""
        return self._offsets_at(self._k)

    @property
    def desired_positions(self) -> np.ndarray:
        """Formation slots ``p_L + Δ_i(t)``, (n, 2)."""
        return self.leader_pose[:2] + self.offsets

    def _offsets_at(self, k: int) -> np.ndarray:
        if self.scenario.offsets_frame == "world":
            return self._offsets0
        self._extend_leader(k)
        return self.scenario.offsets_at(self._leader_poses[k, 2])

    def state(self) -> np.ndarray:
        """Global state (float32): plant states (n·nx), leader pose (3), leader broadcast velocity (3), time."""
        self._extend_leader(self._k)
        return np.concatenate([self._x.ravel(), self._leader_poses[self._k], self._leader_vel[self._k],
                               [self.time]]).astype(np.float32)

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode; ``seed`` re-seeds the env's own RNG (None continues it).

        ``options`` may hold ``"initial_poses"``: (n, 3) start poses ``[x_c, y_c, θ]`` that replace the
        scenario's (and its start noise) for this episode. Other keys are ignored with a warning, not
        refused: PettingZoo's API checks pass an arbitrary option and expect ``reset`` to take it. A
        rejected call (bad ``initial_poses``) changes nothing, not even the RNG.
        """
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"reset() options must be a dict, got {type(options).__name__}")
        options = dict(options or {})
        poses = options.pop("initial_poses", None)
        if options:
            logger.warning("reset(): ignoring unknown option(s) %s; known: ['initial_poses']",
                           sorted(map(str, options)))
        if poses is not None:
            poses = real_array(poses, "options['initial_poses']")
            if poses.shape != (self.n, 3) or not np.isfinite(poses).all():
                raise ValueError(f"options['initial_poses'] must be a finite ({self.n}, 3) array, "
                                 f"got shape {poses.shape}")
            self.scenario.check_clear_of_obstacles(poses[:, :2])
        if seed is not None:
            self.np_random, self._np_random_seed = seeding.np_random(seed)
            for i, space in enumerate({id(s): s for s in self.action_spaces.values()}.values()):
                space.seed(seed + i)  # so that action_space(a).sample() repeats after reset(seed)
        self.agents = list(self.possible_agents)
        self._k = 0
        self._x = np.zeros((self.n, self._nx))
        self._x[:, :3] = self._start_poses() if poses is None else poses
        self._u = np.zeros((self.n, 2))
        self._applied = self._u
        self._trail.clear()
        self._reset_world()
        self._compute()
        self._record_trail()
        return self._observations(), self._infos(np.zeros(self.n, dtype=bool))

    def _start_poses(self) -> np.ndarray:
        sc, cfg = self.scenario, self.config
        poses = sc.poses0
        if cfg.start_noise == 0 and cfg.heading_noise == 0:
            return poses
        for _ in range(_START_ATTEMPTS):
            noisy = poses.copy()
            noisy[:, :2] += self.np_random.uniform(-cfg.start_noise, cfg.start_noise, (self.n, 2))
            noisy[:, 2] += self.np_random.uniform(-cfg.heading_noise, cfg.heading_noise, self.n)
            try:
                sc.check_clear_of_obstacles(noisy[:, :2])
            except ValueError:
                continue
            return noisy
        raise ValueError(f"could not draw start poses clear of the obstacles in {_START_ATTEMPTS} attempts; "
                         f"reduce start_noise={cfg.start_noise}")

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Apply every robot's action for one step of ``dt``; returns the five PettingZoo dicts."""
        if not self.agents:
            raise RuntimeError("the episode is over (or reset() was never called); call reset()")
        u = self._parse_actions(actions)
        clipped = np.minimum(np.maximum(u, -self._u_high), self._u_high)
        saturated = (clipped != u).any(axis=1)
        applied = clipped if self._disturbance is None else clipped + self._disturbance.at(self._k)
        try:
            x_next = self._integrate(self._x, applied)
            diverged = not np.isfinite(x_next).all()
        except FloatingPointError:
            diverged = True
        if diverged:  # a robot left the model's range (e.g. unbounded wheel speeds): end the episode
            logger.warning("step %d: the simulation left the model's range (fastest wheel speed %.3g rad/s); "
                           "ending the episode", self._k, float(np.abs(self._x[:, 3:]).max(initial=0.0)))
            x_next = self._x
        self._x = x_next
        self._u = clipped
        self._applied = applied
        self._k += 1
        if self._motion is not None:
            self._motion.advance()
            self._obstacles[:, :2] = self._motion.positions
        self._compute()
        self._record_trail()

        c = self._cache
        collided = c["collided"]
        e = c["consensus"]
        # −(‖e‖² + w_u ‖u/u_max‖²) − penalty · collided
        effort = np.square(clipped) @ self._effort_weight if self._effort_weight.ndim == 1 else \
            (np.square(clipped) * self._effort_weight).sum(axis=1)
        reward = -(np.square(e).sum(axis=1) + effort) \
            - self.config.collision_penalty * collided
        terminate = diverged or bool(self.config.terminate_on_collision and collided.any())
        truncate = self._k >= self.max_cycles
        agents = self.agents
        observations = self._observations()
        infos = self._infos(saturated, diverged)
        rewards = dict(zip(agents, reward.tolist()))
        terminations = dict.fromkeys(agents, terminate)
        truncations = dict.fromkeys(agents, truncate and not terminate)
        if terminate or truncate:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def _integrate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The plant states (n, nx) one step on, each kind of robot by its own integrator."""
        if len(self._integrators) == 1:
            return self._integrators[0][1].step(x, u)
        out = np.empty_like(x)
        for rows, integrator in self._integrators:
            out[rows] = integrator.step(x[rows], u[rows])
        return out

    def _body_velocity(self, x: np.ndarray) -> np.ndarray:
        """``[v, ω]`` (n, 2) of the wheel speeds of dynamic-plant states ``x`` (n, 5)."""
        if self._wheel_to_body.ndim == 2:
            return x[:, 3:] @ self._wheel_to_body
        return np.einsum("ni,nij->nj", x[:, 3:], self._wheel_to_body)

    def _parse_actions(self, actions: dict[str, Any]) -> np.ndarray:
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict keyed by agent, got {type(actions).__name__}")
        agents = self.agents
        if list(actions) != agents:
            unknown = [a for a in actions if a not in self._agent_index or a not in agents]
            if unknown:
                raise ValueError(f"actions for unknown agent(s) {unknown[:5]}; live agents are "
                                 f"robot_0 … robot_{self.n - 1}")
            missing = [a for a in agents if a not in actions]
            if missing:
                raise ValueError(f"missing action(s) for {missing[:5]}")
            actions = {a: actions[a] for a in agents}
        values = list(actions.values())
        u = None
        if all(type(v) is np.ndarray and v.dtype.kind in REAL_KINDS for v in values):  # the common case
            try:
                u = np.array(values, dtype=np.float64)
            except ValueError:
                u = None
        if u is None or u.shape != (len(agents), 2):
            u = np.stack([_real_action(a, value) for a, value in actions.items()])
        if not np.isfinite(u).all():
            bad = agents[int(np.flatnonzero(~np.isfinite(u).all(axis=1))[0])]
            raise ValueError(f"action of {bad} contains NaN or inf: {actions[bad]!r}")
        return u

    # ------------------------------------------------------------------ observation
    def _compute(self) -> None:
        """Quantities shared by observations, rewards and infos at the current state."""
        k = self._k
        self._extend_leader(k)
        x = self._x
        pos = x[:, :2]
        cs = np.empty((self.n, 2))  # [cos θ, sin θ]
        np.cos(x[:, 2], out=cs[:, 0])
        np.sin(x[:, 2], out=cs[:, 1])
        vel = self._body_velocity(x) if self.plant == "dynamic" else self._applied
        offsets = self._offsets_at(k)
        lead_pose = self._leader_poses[k]
        xi = pos - offsets
        dis = disagreement(xi, self._lap)
        consensus = add_leader_term(dis, xi, lead_pose[:2], self._b)
        table = body_frame_abs(dis if self._metric_is_control else disagreement(xi, self._metric_lap),
                               cs[:, 0], cs[:, 1])
        collided = robot_contacts(pos, self.scenario.robot_radius)
        if self._obstacles.size:
            delta = obstacle_offsets(pos, self._obstacles)
            clearance_all = np.sqrt(np.square(delta).sum(axis=2)) - self._safe
            clearance = clearance_all.min(axis=1)
            collided |= clearance < 0
        else:
            delta = clearance_all = None
            clearance = self._no_clearance
        self._cache = dict(pos=pos, cs=cs, vel=vel, offsets=offsets, lead_pose=lead_pose,
                           consensus=consensus, table=table, collided=collided, clearance=clearance,
                           clearance_all=clearance_all, obstacle_delta=delta)
        if self._messages:
            self._measure_and_deliver(self._cache)

    def _observations(self) -> dict[str, np.ndarray]:
        # every block is its fields' values joined in the layout's field order
        c, lay, n = self._cache, self.layout, self.n
        world = self._messages
        if world:  # measured own state, delivered messages
            pos, cs, vel, error = c["m_pos"], c["m_cs"], c["m_vel"], c["m_error"]
        else:
            pos, cs, vel, error = c["pos"], c["cs"], c["vel"], c["consensus"]
        offsets = c["offsets"]
        values = {"position": pos, "heading": cs, "velocity": vel, "offset": offsets, "error": error}
        parts = [values[f] for f in _OWN_FIELDS]
        if world:  # the leader message each pinned robot holds
            lead, rows = self._leader_links, self._pinned_rows
            held, has = np.zeros((n, lead.width)), np.zeros((n, 1))
            held[rows], has[rows, 0] = lead.held, lead.has
        else:  # the leader's broadcast now, to the pinned robots
            held, has = self._leader_message(), self._pinned_col
        parts.append(self._leader_block(pos, held, has))
        if self._n_slots or lay.nearby:
            if world:
                own = c["m_own"]
            else:
                xd, yd, _ = kinematic_rates(cs[:, 0], cs[:, 1], vel[:, 0], vel[:, 1], self._d)  # velocity of C
                # the neighbour slots' relative fields, in their column order: position, velocity, offset
                own = np.empty((n, 6))
                own[:, :2], own[:, 2], own[:, 3], own[:, 4:] = pos, xd, yd, offsets
        if self._n_slots:
            block = np.empty((n, self._n_slots, OBS_NEIGHBOUR))
            block[..., _NB_WEIGHT] = self._nbr_weight
            if world:  # the held message of each slot's link, relative to the own measured state
                links = self._links
                mask = self._nbr_mask * self._by_slot(links.has)
                block[..., _NB_MASK] = mask
                block[..., _NB_RELATIVE] = (self._by_slot(links.held) - own[:, None, :]) * mask[:, :, None]
            else:
                block[..., _NB_MASK] = self._nbr_mask
                block[..., _NB_RELATIVE] = (own[self._nbr_index] - own[:, None, :]) * self._nbr_mask3
            parts.append(block.reshape(n, -1))
        used = self._obstacle_slots_used
        if used:
            near = self._single_obstacle if self._obstacles.shape[0] == 1 else \
                np.argsort(c["clearance_all"], axis=1)[:, :used]
            values = {"mask": self._obstacle_mask, "relative_position": c["obstacle_delta"][self._rows, near],
                      "safe_radius": self._safe[near][:, :, None]}
            parts.append(np.concatenate([values[f] for f in _OBSTACLE_FIELDS], axis=2).reshape(n, -1))
        if self._obstacle_padding is not None:
            parts.append(self._obstacle_padding)
        if lay.obstacle_velocities:  # appended last, after the message ages
            speeds = np.zeros((n, lay.obstacles, 2))
            if used:
                speeds[:, :used] = self._motion.velocities[near]
        if lay.nearby:
            true_pv = np.column_stack([c["pos"], *kinematic_rates(c["cs"][:, 0], c["cs"][:, 1], c["vel"][:, 0],
                                                                  c["vel"][:, 1], self._d)[:2]]) \
                if world else own[:, :4]
            parts.append(self._nearby_block(true_pv, c.get("nearby_noise")))
        if lay.ages:
            dt = self.scenario.dt
            ages = np.zeros((n, 1 + self._n_slots))
            ages[self._pinned_rows, 0] = self._leader_links.age * dt
            if self._n_slots:
                ages[:, 1:] = self._by_slot(self._links.age) * dt
            parts.append(ages)
        if lay.obstacle_velocities:
            parts.append(speeds.reshape(n, -1))
        obs = np.concatenate(parts, axis=1, dtype=np.float32)
        return dict(zip(self.agents, obs))

    def _leader_message(self) -> np.ndarray:
        """What the leader broadcasts now (7,): ``[p_L, cos θ_L, sin θ_L, ẋ_L, ẏ_L, θ̇_L]``."""
        lp = self._cache["lead_pose"]
        return np.array([lp[0], lp[1], math.cos(lp[2]), math.sin(lp[2]), *self._leader_vel[self._k]])

    def _leader_block(self, pos: np.ndarray, held: np.ndarray, has: np.ndarray) -> np.ndarray:
        """The leader block (n, 9): the leader message ``held`` ((n, 7) or (7,) for all,
        ``[p_L, cos θ_L, sin θ_L, ẋ_L, ẏ_L, θ̇_L]``) relative to the own position ``pos`` (n, 2), where
        ``has`` (n, 1) is 1 (the robot holds it), zeros elsewhere."""
        shared = has * held[..., 2:]
        values = {"mask": has, "gain": self._b_col, "relative_position": has * (held[..., :2] - pos),
                  "heading": shared[:, :2], "velocity": shared[:, 2:]}
        return np.concatenate([values[f] for f in _LEADER_FIELDS], axis=1)

    def _nearby_block(self, pv: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Nearby-robot slots (n, 5R) from positions and velocities of point C ``pv`` (n, 4): the R
        nearest other robots within the sensing radius, nearest first, ``[1, p_j − p_i, ṗ_j − ṗ_i]``
        (plus ``noise`` (n, R, 4) on the relative values, with a sensing model); empty slots are zero."""
        n, r = self.n, self.layout.nearby
        block = np.zeros((n, r, OBS_NEARBY))
        if n < 2:
            return block.reshape(n, -1)
        k = min(r, n - 1)
        pos = pv[:, :2]
        if n <= 64:
            d2 = np.square(pos[:, None, :] - pos[None, :, :]).sum(axis=2)
            np.fill_diagonal(d2, np.inf)
            idx = np.argsort(d2, axis=1, kind="stable")[:, :k]
            dist = np.sqrt(np.take_along_axis(d2, idx, axis=1))
        else:
            dist, idx = cKDTree(pos).query(pos, k=k + 1)
            dist, idx = dist[:, 1:].reshape(n, k), idx[:, 1:].reshape(n, k)  # without the robot itself
        seen = dist <= self.config.sensing_radius
        block[:, :k, _NEAR_MASK] = seen
        rel = pv[idx] - pv[:, None, :]
        if noise is not None:
            rel = rel + noise[:, :k]
        block[:, :k, _NEAR_RELATIVE] = np.where(seen[:, :, None], rel, 0.0)
        return block.reshape(n, -1)

    def _infos(self, saturated: np.ndarray, out_of_range: bool = False) -> dict[str, dict]:
        """Every agent's info, with the same keys at every step and at reset (wrappers such as
        TorchRL's build their specs from reset()'s)."""
        c = self._cache
        infos = {a: AgentInfo(table_error=f, obstacle_clearance=cl, collision=co, saturated=sa,
                              out_of_range=out_of_range)
                 for a, f, cl, co, sa in zip(self.possible_agents, c["table"].tolist(), c["clearance"].tolist(),
                                             c["collided"].tolist(), saturated.tolist())}
        if self.scenario.comms is not None:
            for a, messages in zip(self.possible_agents, self._message_infos()):
                infos[a]["messages"] = messages
        return infos

    def _message_infos(self) -> list[dict[str, Any]]:
        """Per robot: its in-links' ``senders``, whether each ``delivered`` a message this step, whether
        the message posted on it this step was ``dropped`` (lost or out of range), the held message's
        ``age`` [s] (None: none held), and the same of the leader link (``leader_*``; None when b_i = 0)."""
        links, lead, dt = self._links, self._leader_links, self.scenario.dt
        age = [a if h else None for a, h in zip((links.age * dt).tolist(), links.has.tolist())]
        delivered, dropped, senders = links.delivered.tolist(), links.dropped.tolist(), links.senders.tolist()
        lead_of = dict(zip(self._pinned_rows.tolist(), range(len(self._pinned_rows))))
        lead_age = [a if h else None for a, h in zip((lead.age * dt).tolist(), lead.has.tolist())]
        out = []
        indptr = self._link_indptr
        for i in range(self.n):
            span = slice(indptr[i], indptr[i + 1])
            k = lead_of.get(i)
            out.append({"senders": senders[span], "delivered": delivered[span], "dropped": dropped[span],
                        "age": age[span],
                        "leader_delivered": None if k is None else bool(lead.delivered[k]),
                        "leader_dropped": None if k is None else bool(lead.dropped[k]),
                        "leader_age": None if k is None else lead_age[k]})
        return out

    # ------------------------------------------------------------------ rendering
    def _record_trail(self) -> None:
        if self.render_mode is not None:
            self._trail.append((self._x[:, :2].copy(), self._leader_poses[self._k, :2].copy()))

    def render_frame(self) -> "RenderFrame":
        """The current scene as a :class:`formation_env.render.RenderFrame`."""
        from .render import RenderFrame

        trail = list(self._trail)
        return RenderFrame(
            time=self.time,
            positions=self._x[:, :2].copy(),
            headings=self._x[:, 2].copy(),
            leader_pose=self.leader_pose,
            slots=self.desired_positions,
            trails=np.array([t[0] for t in trail]) if trail else None,
            leader_trail=np.array([t[1] for t in trail]) if trail else None,
            collided=self._cache.get("collided", np.zeros(self.n, dtype=bool)).copy(),
            obstacle_positions=self._obstacles[:, :2].copy() if self._motion is not None else None,
        )

    def render(self) -> np.ndarray | None:
        """``rgb_array``: uint8 (H, W, 3) frame; ``human``: draw in a window (nothing when headless)."""
        if self.render_mode is None:
            logger.warning("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if self._renderer is None:
            from .render import Renderer

            self._renderer = Renderer(self.scenario, width=self.config.render_width,
                                      height=self.config.render_height)
        frame = self.render_frame()
        if self.render_mode == "rgb_array":
            return self._renderer.rgb_array(frame)
        self._renderer.show(frame)
        return None

    def close(self) -> None:
        """Release the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)


raw_env = FormationEnv
"""The environment class itself (parallel-first: ``env()`` is its AEC conversion)."""


def parallel_env(**kwargs: Any) -> FormationEnv:
    """The parallel environment; keyword arguments as :class:`FormationEnv`."""
    return FormationEnv(**_former_options(kwargs, "parallel_env", stacklevel=3))


def env(**kwargs: Any) -> AECEnv:
    """The AEC form of the environment (``parallel_to_aec`` with the order-enforcing wrapper)."""
    return parallel_to_aec(FormationEnv(**_former_options(kwargs, "env", stacklevel=3)))
