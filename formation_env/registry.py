"""The dissertation's case studies (fidelity §2–3), by name, and scenario resolution."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from types import MappingProxyType

from .leader import LeaderProfile, leader_trajectory
from .scenario import Bounds, Obstacle, Scenario

__all__ = ["SCENARIOS", "make_scenario", "resolve_scenario", "scenario_names"]

_TRIANGLE_A = ((0, 1, 1), (1, 0, 1), (1, 1, 0))
_CASE12 = dict(
    initial_poses=((0.0, 0.7, 0.0), (-2.5, 2.0, 0.0), (-1.8, -1.2, 0.0)),
    offsets=((-1.5, 0.0), (-3.0, 1.5), (-3.0, -1.5)),
    robot_radius=0.05,
    dt=0.1,
    duration=40.0,
    plant="dynamic",
    offsets_frame="world",
    metric_adjacency=_TRIANGLE_A,
)


def _case12(name: str, curved: bool, consensus: bool) -> Scenario:
    leader = LeaderProfile(start=(1.5, 1.2, 0.0), speed=0.25,
                           amplitude=0.1 if curved else 0.0, frequency=0.05 if curved else 0.0)
    # The obstacle sits at the leader's position at t = 9.9 s plus an offset (fidelity §2).
    poses, _ = leader_trajectory(leader, 0.1, 99)
    dx, dy = (0.0, 1.0) if curved else (0.0, -0.1)
    obstacle = Obstacle(float(poses[99, 0] + dx), float(poses[99, 1] + dy), 0.25)
    if consensus:
        graph = dict(adjacency=_TRIANGLE_A, leader_gains=(1, 0, 0))
    else:
        graph = dict(adjacency=((0, 0, 0),) * 3, leader_gains=(1, 1, 1))
    return Scenario(name=name, leader=leader, obstacles=(obstacle,), **graph, **_CASE12)


def _case3() -> Scenario:
    return Scenario(
        name="case3",
        initial_poses=((0.0, 1.0, 0.0), (0.0, 0.0, 0.0)),
        offsets=((0.0, 0.0), (0.0, -1.0)),
        adjacency=((0, 1), (1, 0)),
        leader_gains=(1, 1),
        leader=LeaderProfile(start=(0.0, 1.0, 0.0), speed=1.0),
        obstacles=(Obstacle(3.0, 1.0, 0.1),),
        robot_radius=0.0,
        dt=0.05,
        duration=9.0,
        plant="kinematic",
        bounds=Bounds(speed=3.0, yaw_rate=10.0),
        initial_broadcast_velocities=((1.0, 0.0), (1.0, 0.0)),
    )


SCENARIOS: Mapping[str, Callable[[], Scenario]] = MappingProxyType({
    "case1.1": lambda: _case12("case1.1", curved=False, consensus=False),
    "case1.2": lambda: _case12("case1.2", curved=False, consensus=True),
    "case2.1": lambda: _case12("case2.1", curved=True, consensus=False),
    "case2.2": lambda: _case12("case2.2", curved=True, consensus=True),
    "case3": _case3,
})
"""Registered scenario factories by name (read-only; scenarios are built on demand)."""


def scenario_names() -> list[str]:
    """Names of the registered scenarios."""
    return sorted(SCENARIOS)


def make_scenario(name: str) -> Scenario:
    """Build a registered scenario by name (``case1.1``, ``case1.2``, ``case2.1``, ``case2.2``, ``case3``)."""
    try:
        factory = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; registered: {', '.join(scenario_names())}") from None
    return factory()


def resolve_scenario(scenario: str | Path | Scenario) -> Scenario:
    """Accept a :class:`Scenario`, a registered name, or the path of a TOML scenario file."""
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, (str, Path)):
        text = str(scenario)
        if text in SCENARIOS:
            return make_scenario(text)
        if text.endswith(".toml") or Path(text).exists():
            from .scenario_io import load_scenario

            return load_scenario(text)
        return make_scenario(text)
    raise ValueError(f"scenario must be a name, a TOML path or a Scenario, got {type(scenario).__name__}")
