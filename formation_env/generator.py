"""Random scenario generator: formations of any size, graph and obstacle count, reproducible by seed.

:func:`generate_scenario` builds a :class:`~formation_env.scenario.Scenario` from a handful of knobs.
All randomness comes from one ``np.random.default_rng(seed)``, drawn in a fixed order (start
noise, then graph, then obstacles), so a seed always gives the same scenario and the start poses do
not depend on the graph or obstacle choice. The adjacency is built sparse, so a 10,000-robot ring is
cheap; ``graph="complete"`` is dense by nature (n² edges) and only sensible for small teams.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import math
from typing import Any

import numpy as np
import scipy.sparse as sp

from .comms import CommsModel
from .disturbance import Disturbance
from .dynamics import PLANTS
from .leader import LeaderProfile, leader_trajectory
from .motor import MotorModel
from .numbers import check_choice, check_int, check_range, check_real
from .params import RobotParams
from .scenario import Bounds, Obstacle, Scenario
from .sensing import SensingModel

__all__ = ["SHAPES", "GRAPHS", "LEADERS", "MASS_FIELDS", "check_generator_args", "generate_scenario",
           "formation_offsets", "communication_graph"]

logger = logging.getLogger(__name__)

SHAPES: tuple[str, ...] = ("line", "wedge", "circle", "grid")
GRAPHS: tuple[str, ...] = ("ring", "complete", "random")
LEADERS: tuple[str, ...] = ("straight", "curved")

_HEADING_NOISE = 0.1
"""Half-width of the uniform start-heading noise [rad] (applied when ``start_noise > 0``)."""
_START_CLEARANCE = 0.5
"""Extra distance [m] beyond an obstacle's safe radius that every robot start keeps."""
_PATH_WINDOW = (0.2, 0.9)
"""Fraction of the episode within which obstacles are dropped on the leader's path."""
_ATTEMPTS_PER_OBSTACLE = 200


def formation_offsets(n: int, shape: str = "wedge", spacing: float = 1.0) -> np.ndarray:
    """Formation offsets Δ (n, 2) [m] relative to the leader, for a leader heading along +x.

    Shapes: ``"line"`` — side by side, one ``spacing`` behind the leader; ``"wedge"`` — a V with the
    leader at its apex, arms at ±45° behind it, robots alternating left / right; ``"circle"`` — evenly
    on a ring around the leader's point (robot_0 directly behind), radius at least ``spacing``;
    ``"grid"`` — rows of ``ceil(sqrt(n))`` columns behind the leader. No two slots, and no slot and
    the leader's point, are closer than ``spacing``.
    """
    n = check_int("formation_offsets", "n", n, 1)
    check_choice("formation_offsets", "shape", shape, SHAPES)
    s = check_real("formation_offsets", "spacing", spacing, positive=True)
    i = np.arange(n)
    if shape == "line":
        return np.stack([np.full(n, -s), (i - (n - 1) / 2) * s], axis=1)
    if shape == "wedge":
        rank = i // 2 + 1
        side = np.where(i % 2 == 0, 1.0, -1.0)
        arm = rank * s * math.sqrt(0.5)
        return np.stack([-arm, side * arm], axis=1)
    if shape == "circle":
        # Chord between neighbours is 2R sin(π/n) >= s; the factor guards against rounding below s.
        radius = s if n < 3 else max(s, s / (2.0 * math.sin(math.pi / n))) * (1.0 + 1e-12)
        phi = math.pi + 2.0 * math.pi * i / n
        return radius * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    cols = math.isqrt(n - 1) + 1  # ceil(sqrt(n)) for n >= 1
    row, col = np.divmod(i, cols)
    return np.stack([-(row + 1.0) * s, (col - (cols - 1) / 2) * s], axis=1)


def communication_graph(n: int, graph: str = "ring",
                        rng: np.random.Generator | None = None) -> tuple[sp.csr_matrix, np.ndarray]:
    """Symmetric unit-weight adjacency (sparse, n×n) and leader gains (n,) with robot_0 pinned.

    ``"ring"``: ``a_{i,i±1} = 1`` (indices mod n) for n ≥ 3, both ways for n = 2, no edge for n = 1;
    ``"complete"``: every pair; ``"random"``: a random spanning tree plus about n/2 random extra
    edges (needs ``rng``). Every graph is connected, so the leader reaches every robot.
    """
    n = check_int("communication_graph", "n", n, 1)
    check_choice("communication_graph", "graph", graph, GRAPHS)
    idx = np.arange(n)
    if graph == "ring":
        if n == 1:
            rows = cols = np.empty(0, dtype=np.intp)
        elif n == 2:
            rows, cols = np.array([0, 1]), np.array([1, 0])
        else:
            rows = np.concatenate([idx, idx])
            cols = np.concatenate([(idx - 1) % n, (idx + 1) % n])
    elif graph == "complete":
        rows, cols = np.nonzero(~np.eye(n, dtype=bool))
    else:
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"communication_graph.rng must be a numpy Generator for graph='random', got {rng!r}")
        order = rng.permutation(n)
        # Attach the k-th node of a random order to a uniformly chosen earlier one: a random tree.
        parent = order[(rng.random(n - 1) * np.arange(1, n)).astype(np.intp)]
        extra = rng.integers(0, n, size=(2, n // 2)) if n >= 3 else np.empty((2, 0), dtype=np.intp)
        u = np.concatenate([order[1:], extra[0]])
        v = np.concatenate([parent, extra[1]])
        keep = u != v
        u, v = u[keep], v[keep]
        rows, cols = np.concatenate([u, v]), np.concatenate([v, u])
    adjacency = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    adjacency.data[:] = 1.0  # duplicate random edges were summed
    gains = np.zeros(n)
    gains[0] = 1.0
    return adjacency, gains


def _place_obstacles(k: int, path: np.ndarray, starts: np.ndarray, radius: float, safe: float,
                     rng: np.random.Generator, offsets: np.ndarray, clear_by: float | None) -> list[Obstacle]:
    steps = len(path) - 1
    if clear_by is None:
        lo = math.ceil(_PATH_WINDOW[0] * steps)
        hi = max(lo, math.floor(_PATH_WINDOW[1] * steps))
        late = np.empty((0, 2))
    else:
        # Obstacles anywhere on the leader's path before `clear_by` that no robot's reference
        # (leader position + Δ_i) comes near after it.
        lo, hi = min(1, steps), max(min(1, steps), math.floor(clear_by * steps))
        late = (path[hi + 1:, None, :2] + offsets[None]).reshape(-1, 2)
    centres: list[np.ndarray] = []
    budget = _ATTEMPTS_PER_OBSTACLE * k
    attempts = 0
    while len(centres) < k:
        if attempts >= budget:
            raise ValueError(
                f"obstacles={k}: placed only {len(centres)} obstacle(s) on the leader's path clear of the "
                f"robot starts and of each other{'' if clear_by is None else ', passed by every reference by clear_by'}"
                f" after {budget} attempts; use fewer obstacles, a longer duration, a faster leader"
                f"{'' if clear_by is None else ', a later clear_by'} or a smaller obstacle_radius"
            )
        attempts += 1
        x, y, theta = path[rng.integers(lo, hi + 1)]
        lateral = rng.uniform(-0.5, 0.5) * radius
        c = np.array([x - lateral * math.sin(theta), y + lateral * math.cos(theta)])
        if np.min(np.hypot(*(starts - c).T)) <= safe + _START_CLEARANCE:
            continue
        if any(math.hypot(*(c - other)) <= 2.0 * safe for other in centres):
            continue
        if len(late) and np.min(np.hypot(*(late - c).T)) <= safe + _START_CLEARANCE:
            continue
        centres.append(c)
    return [Obstacle(float(c[0]), float(c[1]), radius) for c in centres]


def check_generator_args(**kwargs: Any) -> dict[str, Any]:
    """Validate :func:`generate_scenario`'s arguments (all but ``name``) without generating anything.

    Missing arguments take their defaults; ``n`` is required. Returns the arguments, numbers
    converted to ``int`` / ``float``. Raises ``ValueError`` naming the argument (``TypeError`` for an
    unknown one). Obstacles that cannot be placed are found only by generating.
    """
    defaults = {k: p.default for k, p in inspect.signature(generate_scenario).parameters.items()
                if k not in ("n", "name")}
    unknown = sorted(set(kwargs) - set(defaults) - {"n"})
    if unknown:
        raise TypeError(f"unknown generator argument(s) {unknown}; known: {['n', *defaults]}")
    if "n" not in kwargs:
        raise ValueError("n (the number of robots) is required")
    a = {**defaults, **kwargs}
    owner = "generate_scenario"
    out = dict(a, n=check_int(owner, "n", a["n"], 1), obstacles=check_int(owner, "obstacles", a["obstacles"], 0))
    check_choice(owner, "shape", a["shape"], SHAPES)
    check_choice(owner, "graph", a["graph"], GRAPHS)
    check_choice(owner, "leader", a["leader"], LEADERS)
    check_choice(owner, "plant", a["plant"], PLANTS)
    out["seed"] = check_int(owner, "seed", a["seed"], 0)
    for key in ("dt", "duration", "spacing", "obstacle_radius"):
        out[key] = check_real(owner, key, a[key], positive=True)
    for key in ("speed", "robot_radius", "start_noise"):
        out[key] = check_real(owner, key, a[key], non_negative=True)
    if a["clear_by"] is not None:  # a fraction of the episode
        out["clear_by"] = check_range(owner, "clear_by", a["clear_by"], 0.0, 1.0, low_open=True)
    out["loss_rate"] = check_range(owner, "loss_rate", a["loss_rate"], 0.0, 1.0, high_open=True)
    out["delay"] = check_int(owner, "delay", a["delay"], 0)
    for key in ("noise", "disturbance", "obstacle_speed", "friction"):
        out[key] = check_real(owner, key, a[key], non_negative=True)
    out["mismatch"] = check_range(owner, "mismatch", a["mismatch"], 0.0, 1.0, high_open=True)
    if out["friction"] and a["plant"] == "kinematic":
        raise ValueError(f"{owner}.friction acts on the wheels of the dynamic plant; got {a['friction']!r} with "
                         "plant='kinematic' (the run would be the ideal world's)")
    if out["duration"] < out["dt"]:
        raise ValueError(f"{owner}.duration must be at least one step dt = {out['dt']}, got {a['duration']!r}")
    # Two starts move by at most 2·√2·start_noise towards each other; keep their discs apart.
    limit = (out["spacing"] - 2.0 * out["robot_radius"]) / (2.0 * math.sqrt(2.0))
    if out["n"] > 1 and out["start_noise"] >= limit:
        raise ValueError(f"{owner}.start_noise must be below (spacing - 2*robot_radius) / (2*sqrt(2)) = {limit:.4g} m "
                         f"so that robots cannot start overlapping, got {a['start_noise']!r}")
    return out


def generate_scenario(
    n: int,
    *,
    shape: str = "wedge",
    graph: str = "ring",
    obstacles: int = 0,
    leader: str = "straight",
    seed: int = 0,
    plant: str = "dynamic",
    dt: float = 0.1,
    duration: float = 20.0,
    spacing: float = 1.0,
    speed: float = 0.25,
    robot_radius: float = 0.05,
    obstacle_radius: float = 0.25,
    start_noise: float = 0.1,
    clear_by: float | None = None,
    loss_rate: float = 0.0,
    delay: int = 0,
    noise: float = 0.0,
    disturbance: float = 0.0,
    obstacle_speed: float = 0.0,
    mismatch: float = 0.0,
    friction: float = 0.0,
    name: str | None = None,
) -> Scenario:
    """A random formation scenario, deterministic for a given ``seed``.

    Parameters
    ----------
    n : number of robots, ≥ 1
    shape : formation, one of :data:`SHAPES` (see :func:`formation_offsets`)
    graph : communication graph, one of :data:`GRAPHS` (see :func:`communication_graph`); robot_0 is
        pinned to the leader
    obstacles : number k ≥ 0 of circular obstacles dropped on the leader's path at random times in
        20–90 % of the episode, shifted sideways by less than half their radius; their safe discs
        (radius + ``robot_radius``) do not overlap and every robot starts more than 0.5 m outside them
    leader : ``"straight"`` (constant heading) or ``"curved"`` (yaw rate 0.1 sin(0.05 t) rad/s); the
        leader starts at (0, 0, 0)
    seed : seed of ``np.random.default_rng``
    plant : ``"dynamic"`` or ``"kinematic"``
    dt, duration : step and episode length [s]
    spacing : minimum distance between formation slots [m]
    speed : leader speed [m/s], ≥ 0
    robot_radius, obstacle_radius : [m]
    start_noise : half-width of the uniform noise on each start coordinate [m]; when positive the
        start headings also get uniform noise of ±0.1 rad
    clear_by : None, or a fraction in (0, 1] of the episode: the obstacles are then dropped anywhere on
        the leader's path before it, and only where no robot's reference (leader position + Δ_i) comes
        within 0.5 m of their safe discs after it, so the team has the rest of the episode to re-form
        and the final error measures settling, not an avoidance under way
    loss_rate, delay : a communication model (:mod:`formation_env.comms`) with Bernoulli loss of
        this probability and a fixed delay [steps]; both 0: none
    noise : a sensing model (:mod:`formation_env.sensing`) whose every standard deviation is ``noise``
        in its own unit (m, rad, m/s), the yaw rate's twice that [rad/s]; 0: none
    disturbance : a random (Ornstein–Uhlenbeck, correlation time 1 s) input disturbance
        (:mod:`formation_env.disturbance`) of standard deviation ``disturbance`` times the plant's
        action bound on each channel; 0: none
    obstacle_speed : [m/s]; each obstacle then shuttles at this speed across its place, between two
        points ``OBSTACLE_SWING`` m either side of it along a random direction (its own generator,
        seeded by ``seed``); 0: static (moving, they may come back near the references after
        ``clear_by``)
    mismatch : in [0, 1): a team of different robots. Robot i's masses and inertias (``m_p``, ``m_w``,
        ``J_zp``, ``J_zw``) are the paper robot's times a factor, and its action bounds (torque, speed,
        yaw rate) the default bounds times another; each set of factors is spread evenly over
        [1 − mismatch, 1 + mismatch] across the team and shuffled (its own generator, seeded by
        ``seed``), so the heaviest and the lightest robot, the strongest and the weakest, differ
        from the nominal one by exactly ``mismatch``. 0: every robot the same
    friction : viscous friction b_v [N·m·s/rad] of every wheel (a :class:`~formation_env.motor.MotorModel`,
        ``dynamic`` plant only, refused on the kinematic one; the controllers' models do not have it);
        0: none. These seven
        (``loss_rate`` … ``friction``) are the robustness sweeps' axes; the robots' starts, slots and
        graph and the obstacle places do not depend on them
    name : scenario name (default: built from the arguments)

    Returns
    -------
    Scenario
        Offsets in the world frame; robot i starts at its slot Δ_i plus noise.

    Raises
    ------
    ValueError
        An invalid argument (the message names it and the allowed values), a ``start_noise`` so large
        that robots could start overlapping, or obstacles that cannot be placed.
    """
    args = check_generator_args(n=n, shape=shape, graph=graph, obstacles=obstacles, leader=leader, seed=seed,
                                plant=plant, dt=dt, duration=duration, spacing=spacing, speed=speed,
                                robot_radius=robot_radius, obstacle_radius=obstacle_radius,
                                start_noise=start_noise, clear_by=clear_by, loss_rate=loss_rate, delay=delay,
                                noise=noise, disturbance=disturbance, obstacle_speed=obstacle_speed,
                                mismatch=mismatch, friction=friction)
    n, k, dt, duration, spacing, speed = (args[a] for a in ("n", "obstacles", "dt", "duration", "spacing", "speed"))
    robot_radius, obstacle_radius, start_noise = args["robot_radius"], args["obstacle_radius"], args["start_noise"]
    if name is None:
        name = f"gen-{shape}-{graph}-{leader}-n{n}-k{k}-seed{seed}"

    rng = np.random.default_rng(seed)
    offsets = formation_offsets(n, shape, spacing)
    poses = np.zeros((n, 3))
    poses[:, :2] = offsets + rng.uniform(-start_noise, start_noise, size=(n, 2))
    heading_noise = _HEADING_NOISE if start_noise > 0 else 0.0
    poses[:, 2] = rng.uniform(-heading_noise, heading_noise, size=n)
    adjacency, gains = communication_graph(n, graph, rng)

    profile = LeaderProfile(start=(0.0, 0.0, 0.0), speed=speed,
                            amplitude=0.1 if leader == "curved" else 0.0,
                            frequency=0.05 if leader == "curved" else 0.0)
    placed: list[Obstacle] = []
    if k:
        steps = max(1, round(duration / dt))
        path, _ = leader_trajectory(profile, dt, steps)
        # keep clear of the robots' starts and of the leader's start
        starts = np.vstack([poses[:, :2], path[:1, :2]])
        placed = _place_obstacles(k, path, starts, obstacle_radius, obstacle_radius + robot_radius, rng,
                                  offsets, args["clear_by"])
        if args["obstacle_speed"]:
            placed = _shuttling(placed, args["obstacle_speed"], seed)

    scenario = Scenario(
        name=name, initial_poses=poses, offsets=offsets, adjacency=adjacency, leader_gains=gains,
        leader=profile, obstacles=tuple(placed), robot_radius=robot_radius, dt=dt, duration=duration,
        plant=plant, **_world(args, plant), **_robots(n, args["mismatch"], seed),
    )
    logger.debug("generated scenario %r: %d robots, %d obstacles", name, n, k)
    return scenario


OBSTACLE_SWING: float = 1.0
"""Half the span [m] of an obstacle's shuttle (``obstacle_speed``)."""


def _shuttling(obstacles: list[Obstacle], speed: float, seed: int) -> list[Obstacle]:
    """The obstacles shuttling at ``speed`` between ±OBSTACLE_SWING along random directions."""
    rng = np.random.default_rng([seed, 1])  # a stream apart from the team's, so that nothing else changes
    out = []
    for o in obstacles:
        angle = rng.uniform(0.0, math.pi)
        d = OBSTACLE_SWING * np.array([math.cos(angle), math.sin(angle)])
        ends = ((o.x + d[0], o.y + d[1]), (o.x - d[0], o.y - d[1]))
        out.append(Obstacle(o.x, o.y, o.radius, waypoints=tuple(tuple(map(float, e)) for e in ends), speed=speed))
    return out


def _world(args: dict[str, Any], plant: str) -> dict[str, Any]:
    """The world models of the robustness axes (:func:`generate_scenario`), only those switched on."""
    out: dict[str, Any] = {}
    if args["loss_rate"] or args["delay"]:
        out["comms"] = CommsModel(delay=args["delay"], loss="bernoulli" if args["loss_rate"] else "none",
                                  loss_rate=args["loss_rate"])
    if args["noise"]:
        s = args["noise"]
        out["sensing"] = SensingModel(position_std=s, heading_std=s, velocity_std=s, yaw_rate_std=2 * s,
                                      relative_std=s, relative_velocity_std=s)
    if args["disturbance"]:
        high = Bounds().action_high(plant) * args["disturbance"]
        out["disturbance"] = Disturbance(kind="random", value=(float(high[0]), float(high[1])), correlation_time=1.0)
    if args["friction"]:
        out["motor"] = MotorModel(viscous_friction=args["friction"])
    return out


def _robots(n: int, mismatch: float, seed: int) -> dict[str, Any]:
    """Per-robot parameters and bounds of a team of different robots (``mismatch``, see
    :func:`generate_scenario`); nothing when ``mismatch`` is 0."""
    if not mismatch:
        return {}
    rng = np.random.default_rng([seed, 2])  # a stream apart from the team's and the obstacles'
    spread = np.linspace(1.0 - mismatch, 1.0 + mismatch, n) if n > 1 else np.array([1.0 + mismatch])
    mass, strength = rng.permutation(spread), rng.permutation(spread)
    base, bounds = RobotParams(), Bounds()
    params = tuple(dataclasses.replace(base, **{f: getattr(base, f) * float(m) for f in MASS_FIELDS}) for m in mass)
    limits = tuple(Bounds(torque=bounds.torque * float(g), speed=bounds.speed * float(g),
                          yaw_rate=bounds.yaw_rate * float(g)) for g in strength)
    return {"robot_params": params, "robot_bounds": limits}


MASS_FIELDS: tuple[str, ...] = ("m_p", "m_w", "J_zp", "J_zw")
"""The :class:`~formation_env.params.RobotParams` fields that ``mismatch`` scales."""
