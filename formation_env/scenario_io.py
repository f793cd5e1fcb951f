"""Scenario files: read and write a :class:`~formation_env.scenario.Scenario` as TOML.

## Scenario file format

A scenario file is [TOML](https://toml.io). Units are SI (m, s, rad, N·m). Only `name`, the
`[[robots]]` tables and `graph.adjacency` / `graph.leader_gains` are required; every other key may
be left out and then takes the default given in its comment. **Unknown keys are an error at every
level**, so a typo such as `spead` is reported instead of silently ignored.

```toml
name = "my-scenario"          # required, non-empty string
dt = 0.1                      # control / simulation step [s]; default 0.1
duration = 40.0               # episode length [s], default 40; steps = round(duration / dt)
plant = "dynamic"             # "dynamic" (torque inputs, default) | "kinematic" (v, omega)
robot_radius = 0.05           # robot's bounding circle around point C [m]; default 0.05
offsets_frame = "world"       # "world" (default): offsets fixed in the world | "leader": rotating

[leader]                      # the virtual leader; optional table
start = [1.5, 1.2, 0.0]       # initial x [m], y [m], theta [rad]; default [0, 0, 0]
speed = 0.25                  # constant speed v [m/s]; default 0.25
omega = 0.0                   # constant part of the yaw rate [rad/s]; default 0
amplitude = 0.1               # yaw rate = omega + amplitude * sin(frequency * t) [rad/s]; default 0
frequency = 0.05              # [rad/s]; default 0
lookahead = 0.11              # leader's point C ahead of its axle [m]; default 0.11 (former key: offset)

[graph]                       # required
adjacency = [[0, 1, 1], [1, 0, 1], [1, 1, 0]]  # n x n; a_ij > 0: robot i receives robot j
leader_gains = [1, 0, 0]      # n; b_i > 0: robot i receives the leader
# metric_adjacency = [...]    # optional n x n graph of the formation metric; default: adjacency
# A sparse graph may be given as edges = [[i, j, a_ij], ...] instead of adjacency (and
# metric_edges instead of metric_adjacency); save_scenario writes that form when it is smaller.

[bounds]                      # optional input bounds, symmetric; defaults shown
torque = 0.25                 # |tau| <= torque [N·m] (dynamic plant)
speed = 2.0                   # |v| <= speed [m/s] (kinematic plant)
yaw_rate = 6.283185307179586  # |omega| <= yaw_rate [rad/s] (kinematic plant)

[robot]                       # optional physical parameters of every robot; defaults shown
m_p = 4.385                   # platform mass [kg]
m_w = 0.0575                  # mass of one wheel with its actuator [kg]
J_zp = 0.05                   # platform moment of inertia [kg·m²]
J_zw = 0.002                  # wheel moment of inertia [kg·m²]
b = 0.125                     # half the axle length [m]
D = 0.11                      # axle midpoint to point C [m]
r = 0.05                      # wheel radius [m]
N_g = 1.0                     # gear ratio [-]

[[robots]]                    # one table per robot, in order robot_0, robot_1, ...
start = [0.0, 0.7, 0.0]       # initial x, y [m], theta [rad] of point C
offset = [-1.5, 0.0]          # formation offset Delta_i from the leader [m]
broadcast_velocity = [0.0, 0.0]  # optional velocity broadcast before the first step [m/s]
# robot = { m_p = 5.0 }       # optional: this robot's parameters that differ from [robot]
# bounds = { torque = 0.3 }   # optional: this robot's bounds that differ from [bounds]

[[robots]]                    # robot_1
start = [-2.5, 2.0, 0.0]
offset = [-3.0, 1.5]

[[robots]]                    # robot_2
start = [-1.8, -1.2, 0.0]
offset = [-3.0, -1.5]

[[obstacles]]                 # zero or more circular obstacles (default none)
center = [3.975, 1.1]         # [m], at t = 0
radius = 0.25                 # [m]; a robot keeps radius + robot_radius from the centre
# at most one motion (default: static; formation_env.obstacles):
# velocity = [-0.1, 0.0]      # constant velocity [m/s]
# waypoints = [[5, 1], [5, -1]]  # a closed tour from the centre through these [m] ...
# speed = 0.2                 # ... at this speed [m/s]
# walk_std = 0.05             # a random walk [m/√s] ...
# walk_radius = 0.5           # ... that stays within this distance of the centre [m]
```

Four optional tables describe an imperfect world; each is off when left out, and its keys are the
fields of its model (defaults in the model's documentation, unknown keys are errors):

```toml
[comms]                       # formation_env.comms.CommsModel: how messages cross the links
delay = 1                     # [steps]; delay_jitter adds 0 … delay_jitter random steps
loss = "bernoulli"            # "none" | "bernoulli" (loss_rate) | "gilbert_elliott" (burst_enter,
loss_rate = 0.2               #   burst_exit, loss_good, loss_bad)
range = 3.0                   # [m] links only within this distance; max_age [s] forgets old messages

[sensing]                     # formation_env.sensing.SensingModel: Gaussian measurement noise
position_std = 0.01           # [m]; also heading_std, velocity_std, yaw_rate_std, relative_std,
heading_std = 0.01            #   relative_velocity_std, and biases position_bias (2), heading_bias, ...

[disturbance]                 # formation_env.disturbance.Disturbance: added to the applied input
kind = "sinusoidal"           # "constant" | "sinusoidal" | "random" (Ornstein–Uhlenbeck)
value = [0.02, 0.02]          # per input channel, in the plant's input units
frequency = 0.5               # [rad/s]; random: correlation_time [s]

[motor]                       # formation_env.motor.MotorModel (dynamic plant): friction, torque–speed
viscous_friction = 0.001      # [N·m·s/rad]; stall_torque [N·m] with no_load_speed [rad/s]
```

Numbers may be written as integers or floats. A former key name (`offset` under `[leader]`, now
`lookahead`) is still read, with a `DeprecationWarning` that names the file; giving it together with
its new name is an error. Errors (malformed TOML, unknown or missing keys,
wrong types, and anything the `Scenario` constructor rejects, such as a robot starting inside an
obstacle) raise `ValueError` with the file name in the message.
"""

from __future__ import annotations

import itertools
import logging
import os
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
import tomli_w

from wmr_infra.files import atomic_write_text

from ._deprecation import warn_renamed
from .leader import LeaderProfile
from .params import RobotParams
from .scenario import Bounds, Obstacle, Scenario
from .world import WORLD_MODELS, world_model, world_table

__all__ = ["load_scenario", "scenario_from_toml", "scenario_to_toml", "save_scenario"]

logger = logging.getLogger(__name__)

_TOP_KEYS = ("name", "dt", "duration", "plant", "robot_radius", "offsets_frame",
             "leader", "graph", "bounds", "robot", "robots", "obstacles", *WORLD_MODELS)
_TOP_NUMBERS = ("dt", "duration", "robot_radius")
_TOP_STRINGS = ("name", "plant", "offsets_frame")
_LEADER_KEYS = tuple(f.name for f in fields(LeaderProfile))
_LEADER_FORMER_KEYS = {"offset": "lookahead"}
"""Former ``[leader]`` keys and their new names (read with a ``DeprecationWarning``)."""
_GRAPH_KEYS = ("adjacency", "edges", "leader_gains", "metric_adjacency", "metric_edges")
_BOUNDS_KEYS = tuple(f.name for f in fields(Bounds))
_ROBOT_PARAM_KEYS = tuple(f.name for f in fields(RobotParams))
_ROBOTS_KEYS = ("start", "offset", "broadcast_velocity", "robot", "bounds")
_OBSTACLE_KEYS = ("center", "radius", "velocity", "waypoints", "speed", "walk_std", "walk_radius")
_OBSTACLE_REQUIRED = ("center", "radius")
_FILE_KEYS = {"initial_broadcast_velocities": "robots[].broadcast_velocity", "initial_poses": "robots[].start",
              "offsets": "robots[].offset", "metric_adjacency": "graph.metric_adjacency",
              "adjacency": "graph.adjacency", "leader_gains": "graph.leader_gains"}
"""Scenario fields and the scenario file's keys that give them (for error messages)."""


# ---------------------------------------------------------------------------------------- reading
def _check_keys(src: str, table: Mapping[str, Any], known: Sequence[str], where: str) -> None:
    unknown = [k for k in table if k not in known]
    if unknown:
        names = ", ".join(repr(k) for k in unknown)
        noun = "key" if len(unknown) == 1 else "keys"
        raise ValueError(f"{src}: unknown {noun} {names} in {where}; known: {', '.join(known)}")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _float(src: str, value: Any, field: str) -> float:
    try:
        return float(value)
    except OverflowError:
        raise ValueError(f"{src}: {field} is beyond float range (an integer of {len(str(value))} digits)") from None


def _number(src: str, value: Any, field: str) -> float:
    if not _is_number(value):
        raise ValueError(f"{src}: {field} must be a number, got {value!r}")
    return _float(src, value, field)


def _string(src: str, value: Any, field: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{src}: {field} must be a string, got {value!r}")
    return value


def _table(src: str, value: Any, field: str) -> Mapping[str, Any]:
    if not isinstance(value, dict):
        raise ValueError(f"{src}: {field} must be a table ([{field}]), got {value!r}")
    return value


def _vector(src: str, value: Any, field: str, length: int | None = None) -> list[float]:
    want = "a list of numbers" if length is None else f"a list of {length} numbers"
    if not isinstance(value, list) or (length is not None and len(value) != length):
        raise ValueError(f"{src}: {field} must be {want}, got {value!r}")
    for k, v in enumerate(value):
        if not _is_number(v):
            raise ValueError(f"{src}: {field}[{k}] must be a number, got {v!r}")
    return [_float(src, v, f"{field}[{k}]") for k, v in enumerate(value)]


def _matrix(src: str, value: Any, field: str) -> list[list[float]]:
    if not isinstance(value, list):
        raise ValueError(f"{src}: {field} must be a list of rows (lists of numbers), got {value!r}")
    return [_vector(src, row, f"{field}[{k}]") for k, row in enumerate(value)]


def _edge_list(src: str, value: Any, field: str, n: int) -> sp.csr_matrix:
    """``[[i, j, a_ij], ...]`` (robot indices, a weight) as an n×n sparse adjacency."""
    if not isinstance(value, list):
        raise ValueError(f"{src}: {field} must be a list of [i, j, weight] triples, got {value!r}")
    rows, cols, weights = [], [], []
    for k, edge in enumerate(value):
        where = f"{field}[{k}]"
        if not isinstance(edge, list) or len(edge) != 3:
            raise ValueError(f"{src}: {where} must be [i, j, weight], got {edge!r}")
        for name, index in (("i", edge[0]), ("j", edge[1])):
            if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < n:
                raise ValueError(f"{src}: {where}: {name} must be a robot index 0 … {n - 1}, got {index!r}")
        rows.append(edge[0])
        cols.append(edge[1])
        weights.append(_number(src, edge[2], f"{where} weight"))
    if len(set(zip(rows, cols))) != len(rows):
        raise ValueError(f"{src}: {field} lists an edge (i, j) more than once")
    return sp.csr_matrix((weights, (rows, cols)), shape=(n, n))


def _array_of_tables(src: str, value: Any, field: str) -> list[Mapping[str, Any]]:
    if not isinstance(value, list) or not all(isinstance(t, dict) for t in value):
        raise ValueError(f"{src}: {field} must be an array of tables ([[{field}]]), got {value!r}")
    return value


def _build(cls: type, src: str, kwargs: dict[str, Any]) -> Any:
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{src}: {exc}") from exc


def _missing(src: str, names: list[str]) -> None:
    if names:
        noun = "key" if len(names) == 1 else "keys"
        raise ValueError(f"{src}: missing required {noun}: {', '.join(names)}")


def _leader_table(src: str, value: Any, stacklevel: int) -> tuple[dict[str, Any], dict[str, str]]:
    """The ``[leader]`` table with former keys renamed (each warned about, ``stacklevel`` as for
    :func:`~formation_env._deprecation.warn_renamed`), and the key the file wrote for each entry."""
    table = dict(_table(src, value, "leader"))
    written = {k: k for k in table}
    for old, new in _LEADER_FORMER_KEYS.items():
        if old in table:
            if new in table:
                raise ValueError(f"{src}: [leader] gives both {old} (the former name of {new}) and {new}; "
                                 f"keep {new} only")
            warn_renamed(f"{src}: [leader] {old}", f"[leader] {new}", stacklevel=stacklevel)
            table[new] = table.pop(old)
            written[new] = written.pop(old)
    _check_keys(src, table, _LEADER_KEYS, "[leader]")
    return table, written


def _scenario_from_dict(data: Mapping[str, Any], src: str, stacklevel: int) -> Scenario:
    _check_keys(src, data, _TOP_KEYS, "the top level")
    missing = [k for k in ("name", "robots") if k not in data]
    graph = data.get("graph")
    if graph is None:
        missing += ["graph.adjacency", "graph.leader_gains"]
    else:
        graph = _table(src, graph, "graph")
        missing += ["graph.leader_gains"] if "leader_gains" not in graph else []
        if "adjacency" not in graph and "edges" not in graph:
            missing.append("graph.adjacency (or graph.edges)")
    _missing(src, missing)
    _check_keys(src, graph, _GRAPH_KEYS, "[graph]")
    for dense, sparse in (("adjacency", "edges"), ("metric_adjacency", "metric_edges")):
        if dense in graph and sparse in graph:
            raise ValueError(f"{src}: give graph.{dense} or graph.{sparse}, not both")

    kwargs: dict[str, Any] = {}
    for key in _TOP_STRINGS:
        if key in data:
            kwargs[key] = _string(src, data[key], key)
    for key in _TOP_NUMBERS:
        if key in data:
            kwargs[key] = _number(src, data[key], key)

    n_robots = len(data["robots"]) if isinstance(data["robots"], list) else 0
    for dense, sparse in (("adjacency", "edges"), ("metric_adjacency", "metric_edges")):
        if dense in graph:
            kwargs[dense] = _matrix(src, graph[dense], f"graph.{dense}")
        elif sparse in graph:
            kwargs[dense] = _edge_list(src, graph[sparse], f"graph.{sparse}", n_robots)
    kwargs["leader_gains"] = _vector(src, graph["leader_gains"], "graph.leader_gains")

    if "leader" in data:
        table, written = _leader_table(src, data["leader"], stacklevel + 1)
        lk: dict[str, Any] = {}
        for key, value in table.items():
            if key == "start":
                lk[key] = tuple(_vector(src, value, "leader.start", 3))
            else:
                lk[key] = _number(src, value, f"leader.{written[key]}")
        kwargs["leader"] = _build(LeaderProfile, src, lk)

    for key, cls, known in (("bounds", Bounds, _BOUNDS_KEYS), ("robot", RobotParams, _ROBOT_PARAM_KEYS)):
        if key in data:
            table = _table(src, data[key], key)
            _check_keys(src, table, known, f"[{key}]")
            try:
                kwargs[key] = _build(cls, src, {k: _number(src, v, f"{key}.{k}") for k, v in table.items()})
            except ValueError as exc:  # name the file's key ([robot] m_p), not the class's field
                raise ValueError(str(exc).replace(f"{cls.__name__}.", f"{key}.")) from None

    robots = _array_of_tables(src, data["robots"], "robots")
    if not robots:
        raise ValueError(f"{src}: robots must list at least one robot ([[robots]] table)")
    poses, offsets, velocities = [], [], []
    own: dict[str, list[Any]] = {"robot": [], "bounds": []}  # each robot's parameters and bounds
    any_velocity = False
    for i, table in enumerate(robots):
        where = f"[[robots]] entry {i} (robot_{i})"
        _check_keys(src, table, _ROBOTS_KEYS, where)
        for key, cls, known in (("robot", RobotParams, _ROBOT_PARAM_KEYS), ("bounds", Bounds, _BOUNDS_KEYS)):
            team = kwargs.get(key, cls())
            if key not in table:
                own[key].append(team)
                continue
            sub = _table(src, table[key], f"robots[{i}].{key}")
            _check_keys(src, sub, known, f"robots[{i}].{key}")
            values = {f.name: getattr(team, f.name) for f in fields(cls)}
            values.update({k: _number(src, v, f"robots[{i}].{key}.{k}") for k, v in sub.items()})
            try:
                own[key].append(_build(cls, src, values))
            except ValueError as exc:
                message = str(exc).replace(f"{cls.__name__}.", f"robots[{i}].{key}.")
                raise ValueError(re.sub(rf"(?<![\w.\[]){key}\.", f"robots[{i}].{key}.", message)) from None
        _missing(src, [f"robots[{i}].{k}" for k in ("start", "offset") if k not in table])
        poses.append(_vector(src, table["start"], f"robots[{i}].start", 3))
        offsets.append(_vector(src, table["offset"], f"robots[{i}].offset", 2))
        if "broadcast_velocity" in table:
            any_velocity = True
            velocities.append(_vector(src, table["broadcast_velocity"], f"robots[{i}].broadcast_velocity", 2))
        else:
            velocities.append([0.0, 0.0])
    kwargs["initial_poses"] = poses
    kwargs["offsets"] = offsets
    kwargs["robot_params"], kwargs["robot_bounds"] = tuple(own["robot"]), tuple(own["bounds"])
    if any_velocity:
        kwargs["initial_broadcast_velocities"] = velocities

    obstacles = []
    for k, table in enumerate(_array_of_tables(src, data.get("obstacles", []), "obstacles")):
        _check_keys(src, table, _OBSTACLE_KEYS, f"[[obstacles]] entry {k}")
        _missing(src, [f"obstacles[{k}].{key}" for key in _OBSTACLE_REQUIRED if key not in table])
        x, y = _vector(src, table["center"], f"obstacles[{k}].center", 2)
        motion: dict[str, Any] = {}
        if "velocity" in table:
            motion["velocity"] = tuple(_vector(src, table["velocity"], f"obstacles[{k}].velocity", 2))
        if "waypoints" in table:
            motion["waypoints"] = tuple(tuple(w) for w in _matrix(src, table["waypoints"], f"obstacles[{k}].waypoints"))
        for key in ("speed", "walk_std", "walk_radius"):
            if key in table:
                motion[key] = _number(src, table[key], f"obstacles[{k}].{key}")
        radius = _number(src, table["radius"], f"obstacles[{k}].radius")
        try:
            obstacles.append(_build(Obstacle, src, dict(x=x, y=y, radius=radius, **motion)))
        except ValueError as exc:  # name the file's entry
            raise ValueError(str(exc).replace("obstacle.", f"obstacles[{k}].")) from None
    kwargs["obstacles"] = tuple(obstacles)
    for key in WORLD_MODELS:
        if key in data:
            try:
                kwargs[key] = world_model(key, _table(src, data[key], key))
            except ValueError as exc:
                raise ValueError(f"{src}: {exc}") from None

    try:
        return _build(Scenario, src, kwargs)
    except ValueError as exc:  # name the file's keys, not the class's fields
        message = str(exc)
        for name, key in _FILE_KEYS.items():
            message = re.sub(rf"\bScenario\.{name}\b", key, message)
        raise ValueError(message) from None


def scenario_from_toml(text: str, source: str = "<string>") -> Scenario:
    """Parse a scenario from TOML text (format: see the module docstring).

    Parameters
    ----------
    text : the TOML document
    source : name used in error messages and warnings (a file name)

    Raises
    ------
    ValueError
        Malformed TOML, unknown / missing keys, wrong types, or an invalid scenario.
    """
    return _from_text(text, source, stacklevel=3)


def _from_text(text: str, source: str, stacklevel: int) -> Scenario:
    """:func:`scenario_from_toml`; ``stacklevel`` of a former key's warning as for
    :func:`~formation_env._deprecation.warn_renamed`, counted from here."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{source}: malformed TOML: {exc}") from exc
    return _scenario_from_dict(data, source, stacklevel + 1)


def load_scenario(path: str | os.PathLike[str]) -> Scenario:
    """Read a scenario from a TOML file (format: see the module docstring).

    Raises
    ------
    ValueError
        Malformed TOML or invalid UTF-8, unknown / missing keys, wrong types, or an invalid
        scenario; the message starts with the file name.
    OSError
        The file cannot be read.
    """
    src = os.fspath(path)
    raw = Path(src).read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{src}: not valid UTF-8: {exc}") from exc
    scenario = _from_text(text, src, stacklevel=3)
    logger.debug("loaded scenario %r (%d robots) from %s", scenario.name, scenario.n, src)
    return scenario


# ---------------------------------------------------------------------------------------- writing
def _floats(values: Sequence[float]) -> list[float]:
    return [float(v) for v in values]


_NUMBER_ARRAY = re.compile(r"\[\n((?:[ ]+[-+0-9.a-z]+,\n)+)[ ]*\]")
"""An array of bare numbers as ``tomli_w`` writes it, one element per line (strings never span lines)."""


def _inline_number_arrays(text: str) -> str:
    """Write every array of numbers on one line (vectors inline, a matrix one row per line)."""
    return _NUMBER_ARRAY.sub(lambda m: "[" + ", ".join(v.strip().rstrip(",") for v in m.group(1).splitlines()) + "]",
                             text)


def _label_robots(text: str) -> str:
    """``[[robots]]  # robot_i``: the i-th robot table names its agent."""
    count = itertools.count()
    return re.sub(r"^\[\[robots\]\]$", lambda _: f"[[robots]]  # robot_{next(count)}", text, flags=re.M)


def _graph_entry(dense: str, sparse: str, edges: Sequence[tuple[int, int, float]], n: int) -> dict[str, list]:
    """The graph as an n×n matrix, or as its ``[i, j, a_ij]`` list where that has fewer numbers."""
    if 3 * len(edges) < n * n:
        return {sparse: [[int(i), int(j), float(w)] for i, j, w in edges]}
    matrix = np.zeros((n, n))
    for i, j, w in edges:
        matrix[i, j] = w
    return {dense: matrix.tolist()}


def _obstacle_entry(o: Obstacle) -> dict[str, Any]:
    """An ``[[obstacles]]`` table: centre and radius, and the motion's keys where they differ from a
    static obstacle's."""
    entry: dict[str, Any] = {"center": [float(o.x), float(o.y)], "radius": float(o.radius)}
    if any(o.velocity):
        entry["velocity"] = _floats(o.velocity)
    if o.waypoints:
        entry["waypoints"] = [_floats(w) for w in o.waypoints]
    for key, default in (("speed", 0.0), ("walk_std", 0.0), ("walk_radius", 1.0)):
        if getattr(o, key) != default:
            entry[key] = float(getattr(o, key))
    return entry


def scenario_to_toml(scenario: Scenario) -> str:
    """Serialise a scenario as a TOML document that :func:`scenario_from_toml` reads back equal.

    Every leader, bounds and robot parameter is written explicitly (so the file does not depend on
    the code's defaults); ``metric_adjacency`` and the robots' ``broadcast_velocity`` are written only
    where they differ from their defaults. The document is written by ``tomli_w`` below a one-line
    comment, with arrays of numbers folded onto one line (a matrix: one row per line) and each
    ``[[robots]]`` table labelled with its agent; its floats (Python's shortest ``repr``) round-trip
    exactly.
    """
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario_to_toml expects a Scenario, got {type(scenario).__name__}")
    s = scenario
    leader = {name: getattr(s.leader, name) for name in _LEADER_KEYS}
    graph = _graph_entry("adjacency", "edges", s.adjacency, s.n)
    graph["leader_gains"] = _floats(s.leader_gains)
    if s.metric_adjacency != s.adjacency:
        graph.update(_graph_entry("metric_adjacency", "metric_edges", s.metric_adjacency, s.n))
    robots = []
    for i, (pose, offset, velocity) in enumerate(zip(s.initial_poses, s.offsets, s.initial_broadcast_velocities)):
        robot: dict[str, Any] = {"start": _floats(pose), "offset": _floats(offset)}
        if any(v != 0.0 for v in velocity):
            robot["broadcast_velocity"] = _floats(velocity)
        for key, mine, team in (("robot", s.params_of(i), s.robot), ("bounds", s.bounds_of(i), s.bounds)):
            differ = {f.name: float(getattr(mine, f.name)) for f in fields(mine)
                      if getattr(mine, f.name) != getattr(team, f.name)}
            if differ:
                robot[key] = differ
        robots.append(robot)
    doc: dict[str, Any] = {
        "name": s.name, "dt": float(s.dt), "duration": float(s.duration), "plant": s.plant,
        "robot_radius": float(s.robot_radius), "offsets_frame": s.offsets_frame,
        "leader": {k: _floats(v) if k == "start" else float(v) for k, v in leader.items()},
        "graph": graph,
        "bounds": {k: float(getattr(s.bounds, k)) for k in _BOUNDS_KEYS},
        "robot": {k: float(getattr(s.robot, k)) for k in _ROBOT_PARAM_KEYS},
        "robots": robots,
    }
    if s.obstacles:
        doc["obstacles"] = [_obstacle_entry(o) for o in s.obstacles]
    for key in WORLD_MODELS:
        if getattr(s, key) is not None:
            doc[key] = world_table(getattr(s, key))
    header = (f"# Formation scenario: {s.n} robot{'s' * (s.n != 1)}, {len(s.obstacles)} "
              f"obstacle{'s' * (len(s.obstacles) != 1)} (written by formation_env.scenario_io)\n")
    return header + _label_robots(_inline_number_arrays(tomli_w.dumps(doc)))


def save_scenario(scenario: Scenario, path: str | os.PathLike[str]) -> None:
    """Write a scenario to a TOML file atomically (see :func:`wmr_infra.files.atomic_path`)."""
    atomic_write_text(path, scenario_to_toml(scenario))
    logger.debug("saved scenario %r to %s", scenario.name, path)
