"""Consensus NMPC with IO linearisation and DTCBFs (dissertation §4.2–4.4, Algorithm 1) as a policy.

``ConsensusNMPC(scenario, profile="corrected", solver="sqp")`` holds one controller per robot.
Each step (fidelity §4): every robot posts its position, offset and previous virtual velocity on the
:class:`~controllers.channel.MessageChannel`; the channel delivers one synchronous snapshot; each
robot then computes its consensus error from its own observation, its in-neighbours' messages and
(when ``b_i > 0``) the leader block of its observation, solves its formation NLP, drives its virtual
unicycle and returns the action. Nothing else crosses robots.

Plants: on ``kinematic`` (case 3) the formation and virtual layers run and the action is the virtual
unicycle's (v, ω); on ``dynamic`` (cases 1–2) the tracking NMPC-β (:mod:`controllers.tracking`) turns
the virtual follower's position, velocity and filtered acceleration into wheel torques.
"""

from __future__ import annotations

import functools
import logging
import math
import re
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from formation_env._deprecation import renamed_keywords
from formation_env.dynamics import TOO_FAST, check_backend, native_backend, wheel_speeds
from formation_env.layout import OBS_NEARBY, OBS_OBSTACLE, OBSTACLE, OWN, ObsLayout
from formation_env.registry import resolve_scenario
from formation_env.scenario import Scenario
from wmr_infra.casadi_lock import serialised

from .cbf import TeamPairSlots, pair_slots
from .channel import Message, MessageChannel
from .config import NMPCConfig, resolve_solver
from .formation import FormationProblem, FormationSolution, consensus_terms, mixed_drift
from .leader import relay_estimate
from .solve import SUCCESS_STATUS
from .team_step import SOLVED, VIRTUAL_FAILED, TeamStep
from .tracking import TrackingProblem
from .virtual import VIRTUAL_LOOKAHEAD, VirtualUnicycle

if TYPE_CHECKING:
    from .estimator import OwnStateEKF

__all__ = ["ConsensusNMPC", "RobotController", "StepRecord"]

logger = logging.getLogger(__name__)

# columns of the observation (formation_env.layout) read here: the own block and the leader block
# lie at the same place in every layout
_POS, _OFFSET = OWN["position"], OWN["offset"]
_X, _Y = _POS.start, _POS.start + 1
_COS, _SIN = OWN["heading"].start, OWN["heading"].start + 1
_V, _OMEGA = OWN["velocity"].start, OWN["velocity"].start + 1
_LEADER_MASK = ObsLayout(0).field("leader", "mask").start
_LEADER_REL = ObsLayout(0).field("leader", "relative_position")
_LEADER_VEL = slice(ObsLayout(0).field("leader", "velocity").start, ObsLayout(0).field("leader", "velocity").stop - 1)
"""ẋ_L, ẏ_L of the leader's broadcast velocity (ẋ_L, ẏ_L, θ̇_L)."""
_O_MASK, _O_REL, _O_SAFE = OBSTACLE.index("mask"), OBSTACLE["relative_position"], OBSTACLE.index("safe_radius")
_FAR = 1e4
"""Where an empty obstacle slot's stand-in lies [m]: far enough that no barrier constraint notices it."""


@dataclass(frozen=True)
class StepRecord:
    """Diagnostics of one robot's control step (kept only with ``record=True``).

    Attributes
    ----------
    step : control step index
    position : (2,) own position used [m]
    velocity : (2,) velocity reference Ṗ̃⁰ applied [m/s]
    action : (2,) action returned
    success : solver success
    fallback : ``None``, ``"shifted"`` or ``"brake"``
    solve_s : wall time of this robot's control step [s]
    """

    step: int
    position: np.ndarray
    velocity: np.ndarray
    action: np.ndarray
    success: bool
    fallback: str | None
    solve_s: float


class _LayerResult(NamedTuple):
    """A layer's outcome in the statistics (the virtual layer's; the solvers return their own)."""

    success: bool
    status: str
    fallback: str | None
    rescued: bool = False


@dataclass
class _Stats:
    times: list[float] = field(default_factory=list)
    solves: int = 0
    waits: int = 0
    failures: int = 0
    rescues: int = 0
    layer_failures: dict[str, int] = field(default_factory=lambda: {"formation": 0, "virtual": 0, "tracking": 0})
    fallbacks: dict[str, int] = field(default_factory=lambda: {"shifted": 0, "brake": 0})
    statuses: dict[str, int] = field(default_factory=dict)
    recent: deque = field(default_factory=lambda: deque(maxlen=RECENT_MESSAGES))


_BATCH_SOLVED = [("formation", _LayerResult(True, SUCCESS_STATUS, None))]
"""The layer results of a robot that the batched team step solved."""
_BATCH_VIRTUAL_FAILED = _BATCH_SOLVED + [("virtual", _LayerResult(False, f"integration failed ({TOO_FAST})", "brake"))]
"""… and of one whose virtual unicycle then could not be stepped (as in :meth:`RobotController.act`)."""

NO_INFORMATION = "no information"
"""The formation layer's status at a step where a robot has heard nothing yet (no neighbour message
and no leader term: under a delay, the first steps): it holds still and solves nothing."""

RECENT_MESSAGES = 8
"""Full messages of the latest failed or rescued solves kept per robot (``statistics()["robots"][a]["recent"]``)."""

_DETAIL = re.compile(r" \(|: ")


@functools.lru_cache(maxsize=512)  # called per layer and step; statuses repeat
def status_category(status: str) -> str:
    """A solver status without its details (the numbers, the exception's text), so that the counts of
    ``statistics()`` have a bounded set of keys: the text up to the first `` (`` or ``: ``, digits
    replaced by ``#``, at most 80 characters."""
    head = _DETAIL.split(status, maxsplit=1)[0]
    return re.sub(r"\d+", "#", head)[:80]


def nearby_barriers(obs: np.ndarray, columns: slice, lookahead: np.ndarray, dt: float) -> np.ndarray:
    """The nearby-robot barrier parameters (k, R, :data:`~controllers.cbf.PAIR_SLOT`) of k robots from
    their observations (k, size): the slots in ``columns`` and each robot's own point-C velocity, from
    its heading, (v, ω) and look-ahead ``lookahead`` (k,) [m] (:func:`~controllers.cbf.pair_slots`)."""
    c, s, v, w = obs[:, _COS], obs[:, _SIN], obs[:, _V], obs[:, _OMEGA]
    slots = obs[:, columns].reshape(-1, OBS_NEARBY)
    per_robot = slots.shape[0] // len(obs)
    velocity = np.empty((len(obs), per_robot, 2))  # each slot's row holds its robot's velocity
    velocity[..., 0] = (v * c - lookahead * w * s)[:, None]
    velocity[..., 1] = (v * s + lookahead * w * c)[:, None]
    return pair_slots(slots, velocity.reshape(-1, 2), dt).reshape(len(obs), per_robot, -1)


def _own_state_filter(scenario: Scenario, plant: str) -> list[tuple[np.ndarray, OwnStateEKF]]:
    """The team's own-state EKFs, ``(rows, filter)`` per kind of robot, tuned to the scenario's sensing
    noise (a floor of 1e-3 in each unit where a quantity is exact or there is no ``[sensing]`` table:
    a filter needs a positive variance)."""
    from .estimator import EKFConfig, OwnStateEKF

    sens = scenario.sensing
    floor = 1e-3

    def std(name: str) -> float:
        return max(floor, getattr(sens, name) if sens is not None else 0.0)

    cfg = EKFConfig(position_std=std("position_std"), heading_std=std("heading_std"),
                    velocity_std=std("velocity_std"), yaw_rate_std=std("yaw_rate_std"))
    return [(rows, OwnStateEKF(plant, p, scenario.dt, len(rows), cfg)) for p, rows in scenario.robot_kinds()]


def _message(index: int, step: int, obs: np.ndarray, velocity: np.ndarray,
             leader: tuple[int, tuple[float, float, float, float]] | None) -> Message:
    """Robot ``index``'s message of ``step``: its position and offset from its observation ``obs``, the
    velocity reference it broadcast last (2,) [m/s] and its leader-relay estimate."""
    o, b = obs.tolist(), velocity.tolist()
    return Message(index, step, (o[_X], o[_Y]), (o[_OFFSET.start], o[_OFFSET.start + 1]), (b[0], b[1]), leader)


def _extrapolated(position: tuple[float, float], velocity: Any, lag: float) -> tuple[float, float]:
    """``position`` moved ``lag`` seconds ahead at ``velocity`` (unchanged when ``lag`` is 0)."""
    if not lag:
        return position
    return position[0] + lag * velocity[0], position[1] + lag * velocity[1]


class RobotController:
    """The controller of robot i: formation problem, virtual unicycle, tracking problem (dynamic plant),
    broadcast velocity, statistics.

    Parameters
    ----------
    index : robot index i
    scenario : the task (its row i of A, b_i, the obstacle map, dt)
    config : controller configuration
    plant : the plant being controlled
    backend : ``"native"`` (compiled C: the virtual unicycle's step and the SQP solves; the CasADi VM
        where no C compiler works) or ``"casadi"`` (:data:`formation_env.dynamics.BACKENDS`; the
        former ``native`` flag still works, with a ``DeprecationWarning``)
    record : keep a :class:`StepRecord` per step
    layout : the observation layout (where the nearby-robot slots are); None: no nearby robots read
    """

    @renamed_keywords(native=("backend", native_backend))
    def __init__(self, index: int, scenario: Scenario, config: NMPCConfig, plant: str, backend: str = "native",
                 record: bool = False, layout: ObsLayout | None = None) -> None:
        backend = check_backend(backend, stacklevel=3)
        self.index = index
        self.config = config
        self.dt = scenario.dt
        a = scenario.A_sparse
        row = slice(a.indptr[index], a.indptr[index + 1])
        self.weights = dict(zip(a.indices[row].tolist(), a.data[row].tolist()))
        scale = config.pinning_scale(sum(self.weights.values()))
        self.leader_gain = float(scenario.b[index]) * scale
        # the leader relay: robots that do not hear the leader weigh its relayed estimate like b_i = 1
        self._relay_gain = (self.leader_gain or scale) if config.leader_relay else 0.0
        self._moving = scenario.moving_obstacles
        if self._moving:  # sensed every step: the observation's obstacle slots, with their velocities
            if layout is None or not layout.obstacle_velocities or not layout.obstacles:
                raise ValueError("moving obstacles need the observation's obstacle slots and velocities: pass the "
                                 "env's layout (obstacle_slots > 0)")
            self._slots = layout.obstacle_block
            self._slot_velocities = layout.obstacle_velocity_block
            self._margin = config.obstacle_margin
            obstacles = np.zeros((layout.obstacles, 5))
            obstacles[:, :2] = _FAR
        elif scenario.obstacles:
            obstacles = np.column_stack([scenario.obstacle_array[:, :2], scenario.safe_radii + config.obstacle_margin])
        else:
            obstacles = np.zeros((0, 3))
        # kinematic plant: the robot *is* its virtual unicycle, so the latter obeys the action bounds too
        bounds = scenario.bounds_of(index)
        self._virtual_bound = bounds.action_high("kinematic") if plant == "kinematic" else None
        # the nearby-robot slots read: at most n − 1 of them can ever hold a robot (nearest first)
        slots = min(layout.nearby, scenario.n - 1) if layout is not None else 0
        self._near = slice(layout.nearby_start, layout.nearby_start + OBS_NEARBY * slots) if slots > 0 else None
        self._leader_age = layout.leader_age if layout is not None and layout.ages else None
        resync = config.virtual_resync
        if resync is None:
            resync = scenario.moving_obstacles or any(getattr(scenario, m) is not None
                                                      for m in ("disturbance", "sensing", "motor"))
        self._resync = resync
        self.formation = FormationProblem(config, obstacles, scenario.dt, config.uses_stale_speed_term(plant),
                                          name=f"formation_{index}", backend=backend, plant=plant,
                                          nearby=slots if self._near is not None else 0,
                                          robot_radius=scenario.robot_radius, unicycle_bounds=self._virtual_bound,
                                          lookahead=VIRTUAL_LOOKAHEAD, moving=self._moving)
        self.virtual = VirtualUnicycle(scenario.dt, VIRTUAL_LOOKAHEAD, backend=backend)
        self.plant = plant
        self.params = scenario.params_of(index)
        self.tracking = TrackingProblem(config, self.params, obstacles, scenario.dt, bounds.torque,
                                        name=f"tracking_{index}", backend=backend,
                                        nearby=slots if self._near is not None else 0,
                                        robot_radius=scenario.robot_radius, moving=self._moving) \
            if plant == "dynamic" else None
        self._initial_broadcast = np.array(scenario.initial_broadcast_velocities[index], dtype=float)
        self.broadcast = self._initial_broadcast.copy()
        """The velocity reference broadcast last (2,) [m/s], updated in place (a batched team step writes it)."""
        self.record = record
        self.reset()

    def reset(self) -> None:
        """Forget everything of the last episode (statistics included)."""
        self.formation.reset()
        if self.tracking is not None:
            self.tracking.reset()
        self.broadcast[:] = self._initial_broadcast
        self._acceleration = np.zeros(2)  # filtered ÿ_d; ẏ_d before step 0 = the initial broadcast velocity
        self._started = False
        self.stats = _Stats()
        self.history: list[StepRecord] = []
        self.leader_estimate: tuple[int, tuple[float, float, float, float]] | None = None

    def message(self, obs: np.ndarray, step: int) -> Message:
        """This step's message: own position and offset (from the observation), previous broadcast."""
        if not self._started or self._resync:  # the virtual follower starts at the robot's pose (fidelity §2)
            c, s = float(obs[_COS]), float(obs[_SIN])
            self.virtual.reset(np.array([obs[_X], obs[_Y], math.atan2(s, c)], dtype=float))
            self._started = True
        return _message(self.index, step, obs, self.broadcast, self.leader_estimate)

    def _nearby(self, obs: np.ndarray) -> np.ndarray | None:
        """The barrier parameters (R, :data:`~controllers.cbf.PAIR_SLOT`) of the robots sensed nearby,
        from the observation (:func:`nearby_barriers`)."""
        if self._near is None:
            return None
        return nearby_barriers(obs[None], self._near, np.array([self.params.D]), self.dt)[0]

    def _sense_obstacles(self, obs: np.ndarray, o: list[float]) -> None:
        """The obstacle rows ``[x, y, d_safe + margin + |ċ|·dt, ẋ, ẏ]`` of the observation's slots, for
        both layers (an empty slot: a far, still obstacle that no constraint notices). The predictions
        hold an obstacle's velocity; the distance it covers in one step is added to its safe radius,
        for a change of its velocity within the step (a tour that turns round)."""
        slots = obs[self._slots].reshape(-1, OBS_OBSTACLE)
        rows = np.zeros((slots.shape[0], 5))
        seen = slots[:, _O_MASK] > 0
        rows[:, :2] = np.where(seen[:, None], slots[:, _O_REL] + (o[_X], o[_Y]), _FAR)
        rows[:, 3:] = obs[self._slot_velocities].reshape(-1, 2) * seen[:, None]
        speed = np.hypot(rows[:, 3], rows[:, 4])
        rows[:, 2] = np.where(seen, slots[:, _O_SAFE] + self._margin + speed * self.dt, 0.0)
        self.formation.set_obstacles(rows)
        if self.tracking is not None:
            self.tracking.set_obstacles(rows)

    def act(self, obs: np.ndarray, inbox: dict[int, Message], step: int,
            nearby: np.ndarray | None = None) -> np.ndarray:
        """One control step from the own observation and the in-neighbours' messages; returns (v, ω).
        ``nearby``: the nearby robots' barrier parameters if the caller computed them for the whole
        team (:meth:`ConsensusNMPC.act`), else they are computed here from ``obs``."""
        t0 = time.perf_counter()
        o = obs.tolist()  # Python floats: cheaper to index than the array
        weights = self.weights
        compensate, dt = self.config.delay_compensation, self.dt
        neighbours = [(weights[j], _extrapolated(m.position, m.velocity, (step - m.step) * dt * compensate),
                       m.offset, m.velocity) for j, m in inbox.items() if j in weights]
        leader_pos = leader_vel = None
        gain = 0.0
        if self.leader_gain > 0 and o[_LEADER_MASK] > 0:
            rel = o[_LEADER_REL]
            leader_vel = o[_LEADER_VEL]
            lag = o[self._leader_age] * compensate if self._leader_age is not None else 0.0
            leader_pos = _extrapolated((o[_X] + rel[0], o[_Y] + rel[1]), leader_vel, lag)
            gain = self.leader_gain
        if self._relay_gain > 0:
            observed = None if leader_pos is None else (*leader_pos, *leader_vel)
            received = [m.leader for m in inbox.values() if m.leader is not None]
            self.leader_estimate = known = relay_estimate(observed, received, self.leader_estimate, self.dt)
            if known is not None and leader_pos is None:
                x, y, u, v = known[1]
                leader_pos, leader_vel, gain = (x, y), (u, v), self._relay_gain
        if self._moving:
            self._sense_obstacles(obs, o)
        data = mixed_drift(consensus_terms(o[_POS], o[_OFFSET], neighbours, gain, leader_pos, leader_vel),
                           self.broadcast, self.config.velocity_mixing)
        if nearby is None:
            nearby = self._nearby(obs)
        data = data._replace(heading=float(self.virtual.state[2]), nearby=nearby)
        position = data.position
        waiting = data.g <= 0
        if waiting:  # nothing received: hold still (a decision, not a failed solve)
            sol = FormationSolution(np.zeros((self.formation.M, 2)), np.zeros(2), True, NO_INFORMATION, None)
        else:
            sol = self.formation.solve(data)
        velocity = sol.velocity
        results: list[tuple[str, Any]] = [("formation", sol)]
        try:
            u = self.virtual.step(velocity, self._virtual_bound)
        except FloatingPointError as exc:  # a reference far outside the unicycle's range: hold it, brake
            velocity = np.zeros(2)
            u = np.zeros(2)
            results.append(("virtual", _LayerResult(False, f"integration failed ({exc})", "brake")))
        if self.tracking is not None:
            # reference acceleration: a_k = 0.8·(ẏ_d,k − ẏ_d,k−1)/dt + 0.2·a_{k−1} (fidelity §2)
            self._acceleration = 0.8 * (velocity - self.broadcast) / self.dt + 0.2 * self._acceleration
            phi = wheel_speeds(o[_V], o[_OMEGA], self.params)  # from the observed (v, ω)
            x = np.array([position[0], position[1], math.atan2(o[_SIN], o[_COS]), phi[0], phi[1]])
            tsol = self.tracking.solve(x, self.virtual.state[:2], velocity, self._acceleration, data.nearby)
            u = tsol.torque
            results.append(("tracking", tsol))
        self.broadcast[:] = velocity
        elapsed = time.perf_counter() - t0
        self._record(step, results, waiting, elapsed)
        if self.record:
            self.history.append(StepRecord(step, position, velocity, u, sol.success, sol.fallback, elapsed))
        return u

    def _record(self, step: int, results: list[tuple[str, Any]], waiting: bool, elapsed: float) -> None:
        """Count one control step's layer outcomes ``(layer, result)`` and its wall time [s] in the statistics."""
        st = self.stats
        st.times.append(elapsed)
        statuses = st.statuses
        st.solves += (not waiting) + (self.tracking is not None)  # formation, and tracking on the dynamic plant
        st.waits += waiting
        for layer, res in results:
            category = status_category(res.status)
            key = category if layer == "formation" else f"{layer}: {category}"
            statuses[key] = statuses.get(key, 0) + 1
            if res.rescued or not res.success:
                st.recent.append((step, layer, res.status))
            if res.rescued:
                st.rescues += 1
            if not res.success:
                if st.failures == 0:
                    logger.warning("robot_%d, step %d: %s layer failed (%s); fallback %s (further failures "
                                   "of this robot are counted in statistics())", self.index, step, layer,
                                   res.status, res.fallback)
                st.failures += 1
                st.layer_failures[layer] += 1
                if res.fallback:
                    st.fallbacks[res.fallback] = st.fallbacks.get(res.fallback, 0) + 1


class ConsensusNMPC:
    """Distributed consensus NMPC for a robot team, usable in any loop around ``env.step``.

    Parameters
    ----------
    scenario : a :class:`~formation_env.scenario.Scenario`, a registered name or a TOML path
    profile : ``"corrected"`` (default) or ``"seed"`` (bug-compatible with the published code)
    solver : ``"sqp"`` (sqpmethod + qrqp, warm-started) or ``"ipopt"``; the former name ``"fast"``
        is read as ``"sqp"``, with a ``DeprecationWarning``
    plant : the env's plant (``"kinematic"``: actions (v, ω); ``"dynamic"``: wheel torques); None: the
        scenario's default
    backend : ``"native"`` (default: the virtual unicycles' steps and the SQP solves run as compiled
        C, the CasADi VM where no C compiler works) or ``"casadi"`` (everything in CasADi's VM); the
        former ``native=True/False`` still works, with a ``DeprecationWarning``
    record : keep per-step diagnostics in ``controllers[i].history``
    batched : step the whole team in one compiled call where the configuration allows
        (:mod:`controllers.team_step`: the same numbers as robot by robot; :attr:`batched` says whether
        it is used); False: robot by robot in Python
    max_neighbours, obstacle_slots, nearby_slots : the env's observation layout (its options of the
        same names; defaults: the env's); observations of another length are refused
    **options : fields of :class:`~controllers.config.NMPCConfig` (``formation``, ``cbf``,
        ``cbf_substeps``, ``speed_box``, ``stale_speed_term``, ``norm_epsilon``, ``seed_guess``,
        ``tracking``, ``prediction``: the tracking NLP's one-step plant prediction, ``"cvodes"`` or
        ``"rk4"``, default CVODES for ``seed``, RK4 for ``corrected``) and ``solver_options`` (extra
        ``nlpsol`` options); unknown names raise ``TypeError``

    Observations must use the layout of :mod:`formation_env.env`; actions are returned as float64
    ``(2,)`` arrays keyed by agent.
    """

    @renamed_keywords(native=("backend", native_backend))
    @serialised  # CasADi's symbolic layer is not thread-safe (wmr_infra.casadi_lock)
    def __init__(self, scenario: str | Path | Scenario, profile: str = "corrected", solver: str = "sqp",
                 plant: str | None = None, backend: str = "native", record: bool = False, batched: bool = True,
                 max_neighbours: int | None = None, obstacle_slots: int = 2, nearby_slots: int = 4,
                 **options: Any) -> None:
        solver = resolve_solver(solver, stacklevel=4)
        backend = check_backend(backend, stacklevel=4)
        self.scenario = resolve_scenario(scenario)
        comms = self.scenario.comms
        self.layout = ObsLayout(self.scenario.neighbours(max_neighbours)[0].shape[1], obstacle_slots, nearby_slots,
                                ages=comms is not None, obstacle_velocities=self.scenario.moving_obstacles)
        self.plant = plant if plant is not None else self.scenario.plant
        if self.plant not in ("dynamic", "kinematic"):
            raise ValueError(f"plant must be 'dynamic' or 'kinematic', got {self.plant!r}")
        self.config = NMPCConfig.build(self.plant, profile=profile, solver=solver, **options)
        if self.config.profile == "seed" and self.config.solver.method == "sqp":
            logger.warning("profile 'seed' with the 'sqp' solver is not faithful to the published code (its "
                           "non-smooth norm and free last node defeat SQP; in case 3 robot_0 deadlocks at the "
                           "obstacle); use solver='ipopt' to reproduce the tables")
        looks = {self.scenario.params_of(i).D for i in range(self.scenario.n)}
        if self.plant == "kinematic" and any(abs(d - VIRTUAL_LOOKAHEAD) > 1e-12 for d in looks):
            logger.warning("the robots' look-ahead D = %s differs from the virtual unicycle's %g: on the kinematic "
                           "plant the robots will not follow their virtual unicycles exactly",
                           ", ".join(f"{d:g}" for d in sorted(looks)), VIRTUAL_LOOKAHEAD)
        self.agents = self.scenario.agents
        self.channel = MessageChannel(self.scenario.A_sparse, memory=1 if comms is None else comms.max_delay + 1)
        # with a communication model, the columns of each robot's neighbour masks and message ages (its
        # in-neighbours fill the first slots, in index order)
        self._deliveries = None if comms is None else [
            ([self.layout.field("neighbour", "mask", k).start for k in range(len(self.channel.in_neighbours(i)))],
             [self.layout.neighbour_ages.start + k for k in range(len(self.channel.in_neighbours(i)))])
            for i in range(self.scenario.n)]
        self.controllers = [RobotController(i, self.scenario, self.config, self.plant, backend=backend, record=record,
                                            layout=self.layout) for i in range(self.scenario.n)]
        self._action_high = self.scenario.action_high(self.plant)  # (n, 2)
        self._lookaheads = np.array([c.params.D for c in self.controllers])  # point C of each robot [m]
        near = self.controllers[0]._near if self.controllers else None
        team = None if near is None else TeamPairSlots(self._lookaheads, self.layout.size,
                                                       (_COS, _SIN, _V, _OMEGA, near.start),
                                                       (near.stop - near.start) // OBS_NEARBY,
                                                       self.scenario.dt)
        self._pair_slots = team if team is not None and team.available else None
        self._ekf = _own_state_filter(self.scenario, self.plant) if self.config.estimator == "ekf" else None
        self._team_step: TeamStep | None = None
        if batched:
            self._team_step, why = TeamStep.build(self)
            if why:
                logger.debug("the team is stepped robot by robot: %s", why)
        self.batched = self._team_step is not None
        """Whether :meth:`act` steps the team in one compiled call (:mod:`controllers.team_step`)."""
        self.reset()

    def reset(self) -> None:
        """Start a new episode (warm starts, virtual followers, channel and statistics are cleared)."""
        self.channel.reset()
        for c in self.controllers:
            c.reset()
        if self._team_step is not None:
            self._team_step.reset()
        self._step = 0
        self._last_actions: np.ndarray | None = None

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Actions ``{agent: (v, ω)}`` for one step from the observations ``{agent: obs}``.

        The first call after :meth:`reset` starts the virtual followers at the observed poses.
        """
        missing = [a for a in self.agents if a not in observations]
        if missing:
            raise ValueError(f"missing observation(s) for {missing[:5]}")
        obs = [np.asarray(observations[a], dtype=float) for a in self.agents]
        size = self.layout.size
        # validate everything before any message is posted: the stacked team at once, and where that
        # fails, robot by robot to name the first bad observation
        team = np.array(obs) if all(o.shape == (size,) for o in obs) else None
        if team is None or not np.isfinite(team).all():
            for a, o in zip(self.agents, obs):
                if o.shape != (size,):
                    raise ValueError(f"observation of {a} must be a vector of {size} values (the env's layout "
                                     f"with {self.layout.neighbours} neighbour, {self.layout.obstacles} obstacle "
                                     f"and {self.layout.nearby} nearby-robot slots), got shape {o.shape}; pass the "
                                     "env's max_neighbours, obstacle_slots and nearby_slots")
                if not np.isfinite(o).all():
                    raise ValueError(f"observation of {a} contains NaN or inf")
        step = self._step
        if self._team_step is not None:
            u = self._act_batched(team, obs, step)
        else:
            if self._ekf is not None:
                obs = self._estimated(obs)
                team = np.array(obs)
            for c, o in zip(self.controllers, obs):
                self.channel.post(c.message(o, step))
            self.channel.exchange(None if self._deliveries is None else self._delivered(obs))
            near = self._team_nearby(team)
            u = np.array([c.act(o, self.channel.inbox(c.index), step, nr)
                          for c, o, nr in zip(self.controllers, obs, near)])
        # the tracking solver meets the torque bounds to its constraint tolerance (~1e-8): clip that round-off
        high = self._action_high
        u = np.minimum(np.maximum(u, -high), high)  # (ufuncs: np.clip ≈ 2×)
        self._step += 1
        if self._ekf is not None:
            self._last_actions = u.copy()
        return dict(zip(self.agents, u))

    def _act_batched(self, team: np.ndarray, obs: list[np.ndarray], step: int) -> np.ndarray:
        """The team's actions (n, 2) from one compiled team step (:mod:`controllers.team_step`); the
        robots it hands back act on their own, with the messages they heard."""
        ts = self._team_step
        ts.observations[...] = team
        ts()
        u = ts.actions.copy()
        times = ts.times.tolist()
        for i, outcome in enumerate(ts.outcomes.tolist()):
            c = self.controllers[i]
            if outcome == SOLVED:
                c._record(step, _BATCH_SOLVED, False, times[i])
            elif outcome == VIRTUAL_FAILED:
                c._record(step, _BATCH_VIRTUAL_FAILED, False, times[i])
            else:
                c.leader_estimate = ts.estimate(ts.previous_estimates[i])
                u[i] = c.act(obs[i], self._heard(i, team, step), step, None if ts.nearby is None else ts.nearby[i])
                c.stats.times[-1] += times[i]  # (the compiled attempt before the hand-back counts too)
                ts.set_estimate(i, c.leader_estimate)
        return u

    def _heard(self, i: int, team: np.ndarray, step: int) -> dict[int, Message]:
        """Robot i's inbox of a batched step: its in-neighbours' positions and offsets from the
        observations (n, size), their broadcasts of the last step."""
        ts = self._team_step
        return {j: _message(j, step, team[j], ts.previous[j], ts.estimate(ts.previous_estimates[j]))
                for j in self.channel.in_neighbours(i)}

    def _team_nearby(self, obs: np.ndarray) -> np.ndarray | list[None]:
        """Every robot's nearby-robot barrier parameters (n, R, :data:`~controllers.cbf.PAIR_SLOT`) from the
        team's observations (n, size) in one batched call (the same numbers as each robot's own
        :meth:`RobotController._nearby`); a list of None without nearby-robot slots."""
        cols = self.controllers[0]._near if self.controllers else None
        if cols is None:
            return [None] * len(self.controllers)
        if self._pair_slots is not None:  # one compiled call on bound buffers
            return self._pair_slots(obs)
        return nearby_barriers(obs, cols, self._lookaheads, self.scenario.dt)

    def _estimated(self, obs: list[np.ndarray]) -> list[np.ndarray]:
        """The observations with the own position, heading and velocity replaced by the filter's
        estimate; the leader's relative position is shifted so that it still gives the broadcast one."""
        o = np.array(obs)
        z = np.column_stack([o[:, _X], o[:, _Y], np.arctan2(o[:, _SIN], o[:, _COS]), o[:, _V], o[:, _OMEGA]])
        est, vel = np.empty((len(obs), 3)), np.empty((len(obs), 2))
        for rows, ekf in self._ekf:
            x = ekf.reset(z[rows]) if self._last_actions is None else ekf.update(self._last_actions[rows], z[rows])
            est[rows], vel[rows] = x[:, :3], ekf.velocity
        shift = z[:, :2] - est[:, :2]
        o[:, _X], o[:, _Y] = est[:, 0], est[:, 1]
        o[:, _COS], o[:, _SIN] = np.cos(est[:, 2]), np.sin(est[:, 2])
        o[:, _V:_OMEGA + 1] = vel
        pinned = o[:, _LEADER_MASK] > 0
        o[:, _LEADER_REL] += shift * pinned[:, None]
        return list(o)

    __call__ = act

    def _delivered(self, obs: list[np.ndarray]) -> list[list[int]]:
        """Per robot, the age [steps] of the message held from each in-neighbour (−1: none), read from
        the neighbour slots' masks and the message ages of the observations."""
        dt = self.scenario.dt
        return [[round(float(o[a]) / dt) if o[m] > 0 else -1 for m, a in zip(masks, ages)]
                for o, (masks, ages) in zip(obs, self._deliveries)]

    # ------------------------------------------------------------------ statistics
    @property
    def failures(self) -> int:
        """Failed solves (fallbacks used) since the last reset, all robots."""
        return sum(c.stats.failures for c in self.controllers)

    def solve_times(self) -> np.ndarray:
        """Wall time of every robot's control step since the reset, (steps, n) [s]."""
        lists = [c.stats.times for c in self.controllers]
        k = min((len(t) for t in lists), default=0)
        return np.array([t[:k] for t in lists]).T.reshape(k, len(lists))

    def statistics(self) -> dict[str, Any]:
        """Per-robot control-time statistics (ms) and failure counts since the last reset.

        Returns ``{"solve_ms": {"median", "p95", "max"}, "solves", "waits", "failures", "rescues",
        "fallbacks", "robots": {agent: {...}}}`` (``solves``: layer solves, formation and tracking;
        ``waits``: robot-steps held still with nothing heard yet (:data:`NO_INFORMATION`); ``rescues``:
        SQP solves that failed and IPOPT then solved); per robot also ``statuses`` (solves counted
        by :func:`status_category`) and ``recent`` (``(step, layer, full status)`` of the last
        :data:`RECENT_MESSAGES` failed or rescued solves);
        the time is one robot's whole control step (formation solve, virtual layer and, on the
        dynamic plant, the tracking solve).
        """
        def summary(t: np.ndarray) -> dict[str, float]:
            if t.size == 0:
                return {"median": float("nan"), "p95": float("nan"), "max": float("nan")}
            ms = 1e3 * t
            return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}

        robots = {}
        for a, c in zip(self.agents, self.controllers):
            robots[a] = {"solve_ms": summary(np.array(c.stats.times)), "solves": c.stats.solves,
                         "waits": c.stats.waits, "failures": c.stats.failures,
                         "layer_failures": dict(c.stats.layer_failures), "rescues": c.stats.rescues,
                         "fallbacks": dict(c.stats.fallbacks), "statuses": dict(c.stats.statuses),
                         "recent": list(c.stats.recent)}
        all_t = np.concatenate([np.array(c.stats.times) for c in self.controllers]) if self.controllers else np.zeros(0)
        fallbacks: dict[str, int] = {}
        for c in self.controllers:
            for k, v in c.stats.fallbacks.items():
                fallbacks[k] = fallbacks.get(k, 0) + v
        return {"solve_ms": summary(all_t), "solves": sum(c.stats.solves for c in self.controllers),
                "waits": sum(c.stats.waits for c in self.controllers), "failures": self.failures,
                "rescues": sum(c.stats.rescues for c in self.controllers), "fallbacks": fallbacks, "robots": robots}
