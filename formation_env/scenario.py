"""Scenario: everything that defines one formation-control task, validated on construction.

A :class:`Scenario` is immutable. Array-like fields are stored as tuples (so a scenario is hashable,
comparable and safe to share) and exposed as numpy arrays through properties; derived values
(robot count, number of steps, safe radii, Laplacian) are computed, never stored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
import scipy.sparse as sp

from .comms import CommsModel
from .disturbance import Disturbance
from .dynamics import PLANTS, check_plant
from .graph import as_csr, laplacian, neighbour_table, pinned_laplacian, validate_graph
from .leader import LeaderProfile
from .motor import MotorModel
from .numbers import check_array, check_choice, check_real
from .params import RobotParams
from .sensing import SensingModel

__all__ = ["Obstacle", "Bounds", "Scenario", "Edges", "OFFSET_FRAMES", "MAX_STEPS", "WORLD_FIELDS"]

OFFSET_FRAMES: tuple[str, ...] = ("world", "leader")
MAX_STEPS: float = 1e9
"""Most control steps an episode may have (``duration / dt``)."""
WORLD_FIELDS: tuple[str, ...] = ("comms", "sensing", "disturbance", "motor")
"""The scenario's optional models of an imperfect world (each None, off, by default)."""


def _table(name: str, value: Any, shape: tuple[int | None, ...]) -> tuple:
    """Validate an array-like of the given shape (None = any length) and return nested tuples."""
    hint = f" (one row per robot; initial_poses lists {shape[0]})" if name != "initial_poses" else ""
    arr = check_array("Scenario", name, value, shape, hint=hint)
    return tuple(map(tuple, arr.tolist())) if arr.ndim == 2 else tuple(arr.tolist())


class Edges(tuple):
    """Canonical, immutable adjacency: the sorted tuple of non-zero ``(i, j, a_ij)`` triples."""

    __slots__ = ()


def _edges(name: str, value: Any, n: int) -> Edges:
    if isinstance(value, Edges):
        value = _edges_to_csr(value, n)
    coo = as_csr(value, n, field=f"Scenario.{name}").tocoo()
    return Edges(zip(coo.row.tolist(), coo.col.tolist(), coo.data.tolist()))


def _edges_to_csr(edges: tuple[tuple[int, int, float], ...], n: int) -> sp.csr_matrix:
    if not edges:
        return sp.csr_matrix((n, n))
    i, j, w = (np.asarray(c) for c in zip(*edges))
    return sp.csr_matrix((w.astype(float), (i.astype(int), j.astype(int))), shape=(n, n))


@dataclass(frozen=True)
class Obstacle:
    """A circular obstacle: centre ``(x, y)`` [m] at t = 0 and ``radius`` [m], static by default.

    At most one motion (:mod:`formation_env.obstacles`): ``velocity`` (2,) [m/s], a constant
    velocity; ``waypoints`` ((k, 2) [m]) visited in turn at ``speed`` [m/s], from the start through
    every waypoint and back to the start, over and over; or a bounded random walk of ``walk_std``
    [m/√s] that stays within ``walk_radius`` [m] of the start (reflected at that circle).
    """

    x: float
    y: float
    radius: float
    velocity: tuple[float, float] = (0.0, 0.0)
    waypoints: tuple[tuple[float, float], ...] = ()
    speed: float = 0.0
    walk_std: float = 0.0
    walk_radius: float = 1.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("x", "y"):
            set_(self, name, check_real("obstacle", name, getattr(self, name)))
        set_(self, "radius", check_real("obstacle", "radius", self.radius, non_negative=True))
        v = check_array("obstacle", "velocity", self.velocity, (2,))
        set_(self, "velocity", (float(v[0]), float(v[1])))
        w = check_array("obstacle", "waypoints", self.waypoints, (None, 2)) if len(self.waypoints) \
            else np.zeros((0, 2))
        set_(self, "waypoints", tuple(map(tuple, w.tolist())))
        for name in ("speed", "walk_std"):
            set_(self, name, check_real("obstacle", name, getattr(self, name), non_negative=True))
        set_(self, "walk_radius", check_real("obstacle", "walk_radius", self.walk_radius, positive=True))
        kinds = [k for k, on in (("velocity", any(self.velocity)), ("waypoints", bool(self.waypoints)),
                                 ("walk_std", self.walk_std > 0)) if on]
        if len(kinds) > 1:
            raise ValueError(f"obstacle at ({self.x:g}, {self.y:g}) gives {' and '.join(kinds)}: one motion at most")
        if self.waypoints and self.speed <= 0:
            raise ValueError(f"obstacle at ({self.x:g}, {self.y:g}) has waypoints but speed = {self.speed}; "
                             "give a positive speed [m/s]")

    @property
    def moving(self) -> bool:
        """Whether the obstacle moves."""
        return any(self.velocity) or bool(self.waypoints) or self.walk_std > 0


@dataclass(frozen=True)
class Bounds:
    """Input bounds, symmetric: ``|τ| ≤ torque`` [N·m] (dynamic), ``|v| ≤ speed`` [m/s] and
    ``|ω| ≤ yaw_rate`` [rad/s] (kinematic)."""

    torque: float = 0.25
    speed: float = 2.0
    yaw_rate: float = 2.0 * math.pi

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, check_real("bounds", f.name, getattr(self, f.name), positive=True))

    def action_high(self, plant: str) -> np.ndarray:
        """Upper action bound (2,) for the plant; the lower bound is its negative."""
        check_plant(plant)
        if plant == "dynamic":
            return np.array([self.torque, self.torque])
        return np.array([self.speed, self.yaw_rate])


@dataclass(frozen=True)
class Scenario:
    """A formation-control task.

    Attributes
    ----------
    name : identifier
    initial_poses : (n, 3) start poses ``[x_c, y_c, θ]`` of point C [m, m, rad]; wheels at rest
    offsets : (n, 2) desired displacement Δ_i of each robot from the leader [m]
    adjacency : (n, n) communication weights, dense array-like or scipy sparse; ``a_ij > 0``: robot i
        receives robot j. Stored as the sorted tuple of non-zero ``(i, j, a_ij)`` triples; use
        :attr:`A` (dense) or :attr:`A_sparse` for matrices
    leader_gains : (n,) pinning gains; ``b_i > 0``: robot i receives the leader
    leader : the virtual leader's start and velocity profile
    obstacles : circular obstacles
    robot_radius : radius of a robot's bounding circle around C [m]; safe radius of an obstacle is
        ``obstacle.radius + robot_radius``
    dt : control / simulation step [s]
    duration : episode length [s]; ``steps = round(duration / dt)``
    plant : default plant, ``"dynamic"`` or ``"kinematic"``
    offsets_frame : ``"world"`` (Δ fixed in the world frame, as in the dissertation's code) or
        ``"leader"`` (Δ rotates with the leader's heading)
    bounds : input bounds
    robot : physical parameters of every robot
    initial_broadcast_velocities : (n, 2) velocities the robots broadcast before the first step
        (used by the consensus controllers); zeros when not given
    metric_adjacency : (n, n) adjacency of the tables' formation metric (fidelity §5); defaults to
        ``adjacency`` (the no-consensus cases keep the consensus graph here)
    comms : how messages cross the links (:class:`~formation_env.comms.CommsModel`); None: at once,
        always
    sensing : measurement noise (:class:`~formation_env.sensing.SensingModel`); None: exact
    disturbance : an input disturbance (:class:`~formation_env.disturbance.Disturbance`); None: none
    motor : the wheels' motor model, ``dynamic`` plant (:class:`~formation_env.motor.MotorModel`); None:
        ideal torque sources
    robot_params : (n,) :class:`RobotParams`, one per robot, for a team of different robots; None:
        every robot is ``robot`` (a tuple whose entries all equal ``robot`` is stored as None)
    robot_bounds : (n,) :class:`Bounds`, one per robot; None: every robot has ``bounds`` (likewise)
    """

    name: str
    initial_poses: Any
    offsets: Any
    adjacency: Any
    leader_gains: Any
    leader: LeaderProfile = field(default_factory=LeaderProfile)
    obstacles: tuple[Obstacle, ...] = ()
    robot_radius: float = 0.05
    dt: float = 0.1
    duration: float = 40.0
    plant: str = "dynamic"
    offsets_frame: str = "world"
    bounds: Bounds = field(default_factory=Bounds)
    robot: RobotParams = field(default_factory=RobotParams)
    initial_broadcast_velocities: Any = None
    metric_adjacency: Any = None
    comms: CommsModel | None = None
    sensing: SensingModel | None = None
    disturbance: Disturbance | None = None
    motor: MotorModel | None = None
    robot_params: tuple[RobotParams, ...] | None = None
    robot_bounds: tuple[Bounds, ...] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Scenario.name must be a non-empty string, got {self.name!r}")
        poses = _table("initial_poses", self.initial_poses, (None, 3))
        n = len(poses)
        if n == 0:
            raise ValueError("Scenario.initial_poses must list at least one robot")
        set_ = object.__setattr__
        set_(self, "initial_poses", poses)
        set_(self, "offsets", _table("offsets", self.offsets, (n, 2)))
        set_(self, "adjacency", _edges("adjacency", self.adjacency, n))
        set_(self, "leader_gains", _table("leader_gains", self.leader_gains, (n,)))
        validate_graph(self.A_sparse, self.leader_gains, n)
        ibv = np.zeros((n, 2)) if self.initial_broadcast_velocities is None else self.initial_broadcast_velocities
        set_(self, "initial_broadcast_velocities", _table("initial_broadcast_velocities", ibv, (n, 2)))
        if self.metric_adjacency is None:
            set_(self, "metric_adjacency", self.adjacency)
        else:
            set_(self, "metric_adjacency", _edges("metric_adjacency", self.metric_adjacency, n))
        for i, j, w in self.metric_adjacency:
            if w < 0 or i == j:
                raise ValueError(f"Scenario.metric_adjacency must be non-negative with a zero diagonal, "
                                 f"got a[{i}][{j}] = {w}")
        if not isinstance(self.leader, LeaderProfile):
            raise ValueError(f"Scenario.leader must be a LeaderProfile, got {type(self.leader).__name__}")
        if not isinstance(self.bounds, Bounds):
            raise ValueError(f"Scenario.bounds must be a Bounds, got {type(self.bounds).__name__}")
        if not isinstance(self.robot, RobotParams):
            raise ValueError(f"Scenario.robot must be a RobotParams, got {type(self.robot).__name__}")
        if isinstance(self.obstacles, (Obstacle, str, bytes)) or not hasattr(self.obstacles, "__iter__"):
            raise ValueError(f"Scenario.obstacles must be a sequence of Obstacle, got {self.obstacles!r}")
        obstacles = tuple(self.obstacles)
        for k, obs in enumerate(obstacles):
            if not isinstance(obs, Obstacle):
                raise ValueError(f"Scenario.obstacles[{k}] must be an Obstacle, got {obs!r}")
        set_(self, "obstacles", obstacles)
        set_(self, "robot_radius", check_real("Scenario", "robot_radius", self.robot_radius, non_negative=True))
        set_(self, "dt", check_real("Scenario", "dt", self.dt, positive=True))
        set_(self, "duration", check_real("Scenario", "duration", self.duration, positive=True))
        if self.duration < self.dt:
            raise ValueError(f"Scenario.duration ({self.duration}) must be at least one step dt ({self.dt})")
        ratio = self.duration / self.dt
        if not ratio <= MAX_STEPS:
            raise ValueError(f"Scenario.duration / dt = {self.duration:g} / {self.dt:g} gives {ratio:.3g} steps; "
                             f"at most {MAX_STEPS:g}")
        if abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise ValueError(f"Scenario.duration ({self.duration}) must be a whole number of steps dt ({self.dt})")
        check_choice("Scenario", "plant", self.plant, PLANTS)
        check_choice("Scenario", "offsets_frame", self.offsets_frame, OFFSET_FRAMES)
        for name, cls in (("comms", CommsModel), ("sensing", SensingModel), ("disturbance", Disturbance),
                          ("motor", MotorModel)):
            value = getattr(self, name)
            if value is not None and not isinstance(value, cls):
                raise ValueError(f"Scenario.{name} must be None or a {cls.__name__}, got {value!r}")
        for name, cls, team in (("robot_params", RobotParams, self.robot), ("robot_bounds", Bounds, self.bounds)):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, (str, bytes, cls)) or not hasattr(value, "__iter__"):
                raise ValueError(f"Scenario.{name} must be None or a sequence of {n} {cls.__name__}, got {value!r}")
            value = tuple(value)
            if len(value) != n:
                raise ValueError(f"Scenario.{name} must list one {cls.__name__} per robot ({n}), got {len(value)}")
            for i, v in enumerate(value):
                if not isinstance(v, cls):
                    raise ValueError(f"Scenario.{name}[{i}] must be a {cls.__name__}, got {v!r}")
            set_(self, name, None if all(v == team for v in value) else value)
        self.check_clear_of_obstacles(self.positions0)

    # ---------------------------------------------------------------- derived values
    def params_of(self, i: int) -> RobotParams:
        """Physical parameters of robot i."""
        return self.robot if self.robot_params is None else self.robot_params[i]

    def bounds_of(self, i: int) -> Bounds:
        """Input bounds of robot i."""
        return self.bounds if self.robot_bounds is None else self.robot_bounds[i]

    def robot_kinds(self) -> list[tuple[RobotParams, np.ndarray]]:
        """The distinct robot parameters and the indices (k,) of the robots that have them, in order of
        first appearance (one kind for a team of identical robots)."""
        kinds: dict[RobotParams, list[int]] = {}
        for i in range(self.n):
            kinds.setdefault(self.params_of(i), []).append(i)
        return [(p, np.array(rows)) for p, rows in kinds.items()]

    @property
    def heterogeneous(self) -> bool:
        """Whether the robots differ in parameters or bounds."""
        return self.robot_params is not None or self.robot_bounds is not None

    def action_high(self, plant: str) -> np.ndarray:
        """Upper action bounds of every robot, (n, 2) (the lower bounds are their negatives)."""
        return np.array([self.bounds_of(i).action_high(plant) for i in range(self.n)])

    @property
    def ideal_world(self) -> bool:
        """Whether every model of :data:`WORLD_FIELDS` is off (the dissertation's world)."""
        return all(getattr(self, name) is None for name in WORLD_FIELDS)

    @property
    def n(self) -> int:
        """Number of robots."""
        return len(self.initial_poses)

    @property
    def agents(self) -> list[str]:
        """Agent names ``robot_0 … robot_{n−1}``."""
        return [f"robot_{i}" for i in range(self.n)]

    @property
    def steps(self) -> int:
        """Number of control steps of one episode, ``round(duration / dt)``."""
        return max(1, round(self.duration / self.dt))

    @property
    def poses0(self) -> np.ndarray:
        """Initial poses, shape (n, 3)."""
        return np.array(self.initial_poses, dtype=float)

    @property
    def positions0(self) -> np.ndarray:
        """Initial positions of point C, shape (n, 2)."""
        return self.poses0[:, :2]

    @property
    def offsets_array(self) -> np.ndarray:
        """Formation offsets Δ, shape (n, 2)."""
        return np.array(self.offsets, dtype=float)

    def offsets_at(self, leader_heading: float) -> np.ndarray:
        """Formation offsets Δ_i(t), (n, 2) [m], for the leader's heading θ_L [rad]: as given in the
        ``"world"`` frame, rotated by θ_L in the ``"leader"`` frame."""
        if self.offsets_frame == "world":
            return self.offsets_array
        c, s = math.cos(leader_heading), math.sin(leader_heading)
        return self.offsets_array @ np.array([[c, s], [-s, c]])

    @property
    def A_sparse(self) -> sp.csr_matrix:
        """Adjacency matrix, sparse CSR, shape (n, n)."""
        return _edges_to_csr(self.adjacency, self.n)

    @property
    def A(self) -> np.ndarray:
        """Adjacency matrix, dense, shape (n, n)."""
        return self.A_sparse.toarray()

    @property
    def metric_A_sparse(self) -> sp.csr_matrix:
        """Adjacency of the tables' metric, sparse CSR, shape (n, n)."""
        return _edges_to_csr(self.metric_adjacency, self.n)

    def graph_operator(self, metric: bool = False) -> np.ndarray | sp.csr_matrix:
        """Laplacian of the control (or metric) graph as used by :mod:`formation_env.metrics`."""
        from .metrics import graph_operator

        return graph_operator(self.metric_A_sparse if metric else self.A_sparse)

    @property
    def in_degree(self) -> int:
        """Largest in-degree of the control graph (the neighbour slots a policy needs)."""
        return int(self.neighbours()[0].shape[1])

    def neighbours(self, max_neighbours: int | None = None,
                   metric: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Padded in-neighbour ``(index, weight)`` tables (n, K) of the control (or metric) graph."""
        return neighbour_table(self.metric_A_sparse if metric else self.A_sparse, max_neighbours)

    @property
    def b(self) -> np.ndarray:
        """Leader gains, shape (n,)."""
        return np.array(self.leader_gains, dtype=float)

    @property
    def laplacian(self) -> np.ndarray:
        """Graph Laplacian L, shape (n, n)."""
        return laplacian(self.A_sparse)

    @property
    def gamma(self) -> np.ndarray:
        """Γ = L + diag(b), shape (n, n)."""
        return pinned_laplacian(self.A_sparse, self.b)

    @property
    def obstacle_array(self) -> np.ndarray:
        """Obstacles as rows ``[x, y, radius]`` (their positions at t = 0), shape (m, 3)."""
        return np.array([[o.x, o.y, o.radius] for o in self.obstacles], dtype=float).reshape(-1, 3)

    @property
    def moving_obstacles(self) -> bool:
        """Whether any obstacle moves."""
        return any(o.moving for o in self.obstacles)

    @property
    def safe_radii(self) -> np.ndarray:
        """Safe distance ``d_safe = obstacle radius + robot_radius`` per obstacle, shape (m,)."""
        return self.obstacle_array[:, 2] + self.robot_radius

    # ---------------------------------------------------------------- helpers
    def check_clear_of_obstacles(self, positions: np.ndarray) -> None:
        """Raise ``ValueError`` if any position (n, 2) lies inside an obstacle's safe radius."""
        if not self.obstacles:
            return
        obs = self.obstacle_array
        d = np.linalg.norm(positions[:, None, :] - obs[None, :, :2], axis=-1)
        inside = d < self.safe_radii[None, :]
        if inside.any():
            i, k = np.argwhere(inside)[0]
            raise ValueError(
                f"robot_{i} starts at ({positions[i, 0]:.4g}, {positions[i, 1]:.4g}), inside the safe radius "
                f"{self.safe_radii[k]:.4g} m (its radius {obs[k, 2]:.4g} + robot_radius {self.robot_radius:.4g}) "
                f"of obstacle {k} at ({obs[k, 0]:.4g}, {obs[k, 1]:.4g})"
            )

    def with_(self, **changes: Any) -> "Scenario":
        """A copy with some fields replaced (validated again); unknown field names raise."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise TypeError(f"Scenario has no field(s) {unknown}; known fields: {sorted(known)}")
        return replace(self, **changes)
