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
its former key `formation_error` is gone),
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

## Many copies (`docs/vector.md`)

Observations, rewards and infos are computed by `formation_env.team.TeamKernel` over a leading batch
axis: this env is its one-copy case, and `formation_env.vector_env(scenario, num_envs=E)` steps E
copies as one batch with, bit for bit, the numbers of E envs reset with seeds `s … s + E − 1`.
"""  # noqa: E501 (a Markdown document: its table rows are longer than a code line)

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from ._deprecation import renamed_keywords, warn_renamed
from .comms import CommsModel, LinkState
from .disturbance import DisturbanceProcess
from .dynamics import (
    BACKENDS,
    PARALLEL_MIN_BATCH,
    check_backend,
    check_plant,
    native_backend,
)
from .layout import (
    OBS_LEADER,
    OBS_NEARBY,
    OBS_NEIGHBOUR,
    OBS_OBSTACLE,
    OBS_OWN,
    ObsLayout,
)
from .numbers import REAL_KINDS, check_choice, check_int, check_real, real_array
from .obstacles import ObstacleMotion
from .registry import resolve_scenario
from .scenario import Scenario
from .team import LeaderTrack, TeamKernel, start_poses
from .world import WORLD_MODELS, world_model

if TYPE_CHECKING:
    from .render import RenderFrame

__all__ = ["EnvConfig", "FormationEnv", "parallel_env", "env", "raw_env", "OBS_OWN", "OBS_LEADER",
           "OBS_NEIGHBOUR", "OBS_OBSTACLE", "OBS_NEARBY", "ObsLayout", "check_initial_poses", "resolve_options"]

logger = logging.getLogger(__name__)

_REAL_KINDS = frozenset(REAL_KINDS)
_INFO_KEYS = ("table_error", "obstacle_clearance", "collision", "saturated", "out_of_range")
"""The keys of every agent's info (with ``messages`` added under a communication model)."""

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
        (default; compiled C, the CasADi VM without a C compiler; with it, in the ideal world, the
        observations and rewards are compiled too) or ``"casadi"`` (the CasADi
        VM, and numpy for the observations). The former ``native`` flag is still accepted (True:
        ``"native"``, False: ``"casadi"``) and readable as :attr:`native`, with a ``DeprecationWarning``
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


def resolve_options(options: dict[str, Any], owner: str, stacklevel: int) -> tuple[EnvConfig, dict[str, Any]]:
    """The :class:`EnvConfig` and the world models' values (``comms``, ``sensing``, ``disturbance``,
    ``motor``: tables or models, for :func:`~formation_env.world.world_model`) of an env's keyword
    ``options``; an unknown name raises ``TypeError`` naming it and every known one."""
    options = _former_options(options, owner, stacklevel=stacklevel)
    world = {k: options.pop(k) for k in WORLD_MODELS if k in options}
    known = {f.name for f in fields(EnvConfig)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise TypeError(f"unknown option(s) {unknown}; known: {sorted(known | set(WORLD_MODELS))}")
    return EnvConfig(**options), world


def check_initial_poses(scenario: Scenario, poses: Any) -> np.ndarray:
    """``poses`` as finite float64 start poses (n, 3) ``[x_c, y_c, θ]`` clear of the scenario's obstacles,
    else ``ValueError`` naming ``options['initial_poses']``."""
    poses = real_array(poses, "options['initial_poses']")
    if poses.shape != (scenario.n, 3) or not np.isfinite(poses).all():
        raise ValueError(f"options['initial_poses'] must be a finite ({scenario.n}, 3) array, got shape {poses.shape}")
    scenario.check_clear_of_obstacles(poses[:, :2])
    return poses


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
        self.config, world = resolve_options(options, "FormationEnv", stacklevel=4)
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
        # the per-step computations and their read-only tables, shared with the vector env
        self._kernel = kernel = TeamKernel(sc, self.plant, self.config)
        self._n_slots = kernel.n_slots
        self._b = kernel.b
        self._obstacles = sc.obstacle_array
        self._offsets0 = sc.offsets_array
        self._nx = kernel.nx
        self._integrators = kernel.integrators  # (rows, BatchIntegrator) per kind of robot
        self._leader = LeaderTrack(sc, self.config.backend, min(self.max_cycles, 4096))

        self.layout = kernel.layout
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
        u_high = next(iter(act_spaces.values())).high.astype(np.float64) if len(act_spaces) == 1 else \
            np.array([self.action_spaces[a].high for a in self.possible_agents], dtype=np.float64)
        kernel.set_action_bounds(u_high, self.config.control_weight)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        state_len = self.n * self._nx + 7
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(state_len,), dtype=np.float32)

        self.np_random, self._np_random_seed = seeding.np_random(None)
        self._renderer = None
        self._trail: deque = deque(maxlen=max(1, self.config.trail_length))
        # the plant state lives in the integrator's input buffer, stepped in place (see _bind)
        self._x = np.zeros((self.n, self._nx))
        self._x[:, :3] = sc.poses0
        self._u = np.zeros((self.n, 2))
        self._applied = self._u
        self._k = 0
        self._cache: dict[str, Any] = {}
        self._bind()

    def _bind(self) -> None:
        """One compiled call that steps :attr:`_x` under ``_u_in`` into ``_x_out`` (a team of one kind of
        robot below :data:`~formation_env.dynamics.PARALLEL_MIN_BATCH`, which runs on one thread; else
        None, and the kernel's integrators step it)."""
        integrators = self._kernel.integrators
        self._u_in = np.zeros((self.n, 2))
        self._x_out = np.zeros_like(self._x)
        self._step_plant = integrators[0][1].bind(self._x, self._u_in, self._x_out) \
            if len(integrators) == 1 and self.n < PARALLEL_MIN_BATCH else None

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
        """Add the measured own state, this step's deliveries and the perceived error to ``c`` (one copy:
        the frame's arrays have a leading axis of 1; the measured ones are added without it)."""
        n, sens = self.n, self._sensing
        pos, vel, offsets = c["pos"][0], c["vel"][0], c["offsets"]
        theta = self._x[:, 2]
        if sens is not None:
            rng = self._sensing_rng
            pos_m, th_m, vel_m = sens.own(rng, pos, theta, vel)
            cos_m, sin_m = np.cos(th_m), np.sin(th_m)
            if c["obstacle_delta"] is not None:
                c["obstacle_delta"] = sens.relative(rng, c["obstacle_delta"][0], sens.relative_std)[None]
            c["nearby_noise"] = (rng.standard_normal((n, self.layout.nearby, 4))
                                 * np.repeat([sens.relative_std, sens.relative_velocity_std], 2))[None]
        else:
            pos_m, cos_m, sin_m, vel_m = pos, c["cos"][0], c["sin"][0], vel
        own = self._kernel.own_rows(pos_m, cos_m, sin_m, vel_m, offsets)
        lp = c["lead_pose"][0]
        links, lead = self._links, self._leader_links
        links.step(own, pos, pos)
        lead.step(self._leader.messages[self._k][None, :], lp[None, :2], pos)
        # Eq. 38 from what each robot knows: Σ_j a_ij (ξ_i − ξ_j) over held messages, + b_i (ξ_i − p_L)
        xi = pos_m - offsets
        w = self._link_weight * links.has
        term = w[:, None] * (xi[links.receivers] - (links.held[:, :2] - links.held[:, 4:6]))
        err = np.zeros((n, 2))
        np.add.at(err, links.receivers, term)
        rows = self._pinned_rows
        err[rows] += (self._b[rows] * lead.has)[:, None] * (xi[rows] - lead.held[:, :2])
        if self._k > 0 and self.scenario.comms is not None and self.scenario.comms.range is not None:
            self._unreachable_steps += not self._leader_reaches_all()  # once per step taken
        c.update(m_pos=pos_m, m_cos=cos_m, m_sin=sin_m, m_vel=vel_m, m_own=own, m_error=err)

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
    @property
    def leader_pose(self) -> np.ndarray:
        """The leader's current pose ``[x, y, θ]`` (3,)."""
        self._leader.extend(self._k)
        return self._leader.poses[self._k].copy()

    @property
    def leader_velocity(self) -> np.ndarray:
        """The leader's current broadcast velocity ``[ẋ, ẏ, θ̇]`` (3,) (fidelity §2)."""
        self._leader.extend(self._k)
        return self._leader.velocities[self._k].copy()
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
            return self._kernel.body_velocity(self._x)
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
        return self._offsets_at(self._k).copy()

    @property
    def desired_positions(self) -> np.ndarray:
        """Formation slots ``p_L + Δ_i(t)``, (n, 2)."""
        return self.leader_pose[:2] + self.offsets

    def _offsets_at(self, k: int) -> np.ndarray:
        """The offsets (n, 2) at step k (the scenario's own array, or a row of the leader track: read only)."""
        if self._leader.offsets is None:
            return self._offsets0
        self._leader.extend(k)
        return self._leader.offsets[k]

    def state(self) -> np.ndarray:
        """Global state (float32): plant states (n·nx), leader pose (3), leader broadcast velocity (3), time."""
        track = self._leader
        track.extend(self._k)
        return np.concatenate([self._x.ravel(), track.poses[self._k], track.velocities[self._k],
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
            poses = check_initial_poses(self.scenario, poses)
        if seed is not None:
            self.np_random, self._np_random_seed = seeding.np_random(seed)
            for i, space in enumerate({id(s): s for s in self.action_spaces.values()}.values()):
                space.seed(seed + i)  # so that action_space(a).sample() repeats after reset(seed)
        cfg = self.config
        self.agents = list(self.possible_agents)
        self._k = 0
        self._x[...] = 0.0  # in place: the bound integrator reads this buffer
        self._x[:, :3] = start_poses(self.scenario, cfg.start_noise, cfg.heading_noise, self.np_random) \
            if poses is None else poses
        self._u = np.zeros((self.n, 2))
        self._applied = self._u
        self._trail.clear()
        self._reset_world()
        self._compute()
        self._record_trail()
        return self._observations(), self._infos(np.zeros(self.n, dtype=bool))

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Apply every robot's action for one step of ``dt``; returns the five PettingZoo dicts."""
        if not self.agents:
            raise RuntimeError("the episode is over (or reset() was never called); call reset()")
        u = self._parse_actions(actions)
        kernel = self._kernel
        clipped, saturated = kernel.clip(u)
        applied = clipped if self._disturbance is None else clipped + self._disturbance.at(self._k)
        diverged = not self._advance(applied)
        self._u = clipped
        self._applied = applied
        self._k += 1
        if self._motion is not None:
            self._motion.advance()
            self._obstacles[:, :2] = self._motion.positions
        self._compute()
        self._record_trail()

        c = self._cache
        reward = kernel.reward(c, clipped[None])[0]
        terminate = diverged or bool(self.config.terminate_on_collision and c["collided"].any())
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

    def _advance(self, applied: np.ndarray) -> bool:
        """Step the plant state (n, nx) in place under the held inputs ``applied`` (n, 2); False, and the
        state kept, when a robot left the model's range (e.g. unbounded wheel speeds)."""
        try:
            if self._step_plant is not None:
                self._u_in[...] = applied
                self._step_plant()
                x_next = self._x_out
            else:
                x_next = self._kernel.integrate(self._x[None], applied[None])[0]
            ok = bool(np.isfinite(x_next).all())
        except FloatingPointError:
            ok = False
        if ok:
            self._x[...] = x_next
        else:
            logger.warning("step %d: the simulation left the model's range (fastest wheel speed %.3g rad/s); "
                           "ending the episode", self._k, float(np.abs(self._x[:, 3:]).max(initial=0.0)))
        return ok

    def _parse_actions(self, actions: dict[str, Any]) -> np.ndarray:
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict keyed by agent, got {type(actions).__name__}")
        agents = self.agents
        if len(actions) != len(agents) or list(actions) != agents:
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
        try:  # the common case: real numpy arrays of shape (2,)
            fast = {v.dtype.kind for v in values} <= _REAL_KINDS
        except AttributeError:
            fast = False
        if fast:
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
        """Quantities shared by observations, rewards and infos at the current state (the kernel's frame
        of this one copy; see :meth:`formation_env.team.TeamKernel.frame`)."""
        k = self._k
        track = self._leader
        track.extend(k)
        self._cache = self._kernel.frame(self._x[None], self._applied[None], self._offsets_at(k), track.poses[k][None],
                                         None if self._motion is None else self._obstacles, track.messages[k][None])
        if self._messages:
            self._measure_and_deliver(self._cache)

    def _observations(self) -> dict[str, np.ndarray]:
        c, kernel, lay = self._cache, self._kernel, self.layout
        speeds = None if self._motion is None else self._motion.velocities
        if not self._messages:  # the leader's broadcast now, to the pinned robots
            obs = kernel.observe(c, self._leader.messages[self._k][None], obstacle_velocities=speeds)
            return dict(zip(self.agents, obs[0]))
        # measured own state; the leader message each pinned robot holds; the neighbour slots' messages
        n, dt = self.n, self.scenario.dt
        lead, rows, links = self._leader_links, self._pinned_rows, self._links
        held, has = np.zeros((n, lead.width)), np.zeros((n, 1))
        held[rows], has[rows, 0] = lead.held, lead.has
        slot_mask = kernel.nbr_mask * self._by_slot(links.has)
        ages = None
        if lay.ages:
            ages = np.zeros((n, 1 + self._n_slots))
            ages[rows, 0] = lead.age * dt
            if self._n_slots:
                ages[:, 1:] = self._by_slot(links.age) * dt
            ages = ages[None]
        own = tuple(c[key][None] for key in ("m_pos", "m_cos", "m_sin", "m_vel", "m_error", "m_own"))
        obs = kernel.observe(c, held[None], has[None], own=own,
                             links=(slot_mask[None], self._by_slot(links.held)[None]),
                             nearby_noise=c.get("nearby_noise"), ages=ages, obstacle_velocities=speeds)
        return dict(zip(self.agents, obs[0]))

    def _infos(self, saturated: np.ndarray, out_of_range: bool = False) -> dict[str, dict]:
        """Every agent's info, with the same keys at every step and at reset (wrappers such as
        TorchRL's build their specs from reset()'s)."""
        c = self._cache
        # plain dicts of floats, lists and bools: cheap to build, and few objects for the garbage collector
        infos = {a: {"table_error": f, "obstacle_clearance": cl, "collision": co, "saturated": sa,
                     "out_of_range": out_of_range}
                 for a, f, cl, co, sa in zip(self.possible_agents, c["table"][0].tolist(), c["clearance"][0].tolist(),
                                             c["collided"][0].tolist(), saturated.tolist())}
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
            self._trail.append((self._x[:, :2].copy(), self._leader.poses[self._k, :2].copy()))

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
            collided=self._cache["collided"][0].copy() if self._cache else np.zeros(self.n, dtype=bool),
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
        del state["_step_plant"]  # a compiled call bound to this object's buffers
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()


raw_env = FormationEnv
"""The environment class itself (parallel-first: ``env()`` is its AEC conversion)."""


def parallel_env(**kwargs: Any) -> FormationEnv:
    """The parallel environment; keyword arguments as :class:`FormationEnv`."""
    return FormationEnv(**_former_options(kwargs, "parallel_env", stacklevel=3))


def env(**kwargs: Any) -> AECEnv:
    """The AEC form of the environment (``parallel_to_aec`` with the order-enforcing wrapper)."""
    return parallel_to_aec(FormationEnv(**_former_options(kwargs, "env", stacklevel=3)))

