"""The observation layout: one definition of where each block of a robot's observation lies, and of
each field inside a block.

An observation is ``own | leader | K neighbour slots | M obstacle slots | R nearby-robot slots``.
Each block is a :class:`Block` of named :class:`Field` s (:data:`OWN`, :data:`LEADER`,
:data:`NEIGHBOUR`, :data:`OBSTACLE`, :data:`NEARBY`): their order gives the columns, their bounds the
observation space. The env writes observations through an :class:`ObsLayout` and the controllers read
them through one. The table of fields is the env's module docstring (a test holds the two equal).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from .numbers import check_int

__all__ = ["Field", "Block", "BLOCKS", "OWN", "LEADER", "NEIGHBOUR", "OBSTACLE", "NEARBY",
           "OBS_OWN", "OBS_LEADER", "OBS_NEIGHBOUR", "OBS_OBSTACLE", "OBS_NEARBY", "ObsLayout"]

_INF = math.inf


@dataclass(frozen=True)
class Field:
    """One named field of a block: ``width`` columns bounded by [``low``, ``high``]."""

    name: str
    width: int = 1
    low: float = -_INF
    high: float = _INF


class Block:
    """The fields of one observation block, in column order.

    ``block["name"]`` is the field's column slice inside the block, ``block.span("a", "b")`` the
    columns of fields a … b, ``block.index("name")`` the column of a one-column field,
    ``block.width`` the block's width.
    """

    __slots__ = ("name", "fields", "width", "_slices")

    def __init__(self, name: str, *fields: Field) -> None:
        slices: dict[str, slice] = {}
        pos = 0
        for f in fields:
            if f.name in slices:
                raise ValueError(f"block {name} has two fields named {f.name!r}")
            slices[f.name] = slice(pos, pos + f.width)
            pos += f.width
        for attr, value in (("name", name), ("fields", fields), ("width", pos), ("_slices", MappingProxyType(slices))):
            object.__setattr__(self, attr, value)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"Block is immutable (setting {name!r})")

    def __getitem__(self, name: str) -> slice:
        try:
            return self._slices[name]
        except KeyError:
            raise KeyError(f"block {self.name} has no field {name!r}; its fields: {', '.join(self._slices)}") from None

    def span(self, first: str, last: str) -> slice:
        """Columns of the fields ``first`` … ``last`` (inclusive, in column order) inside the block."""
        a, b = self[first], self[last]
        if b.stop <= a.start:
            raise ValueError(f"field {self.name}.{last} comes before {self.name}.{first}")
        return slice(a.start, b.stop)

    def index(self, name: str) -> int:
        """Column of the one-column field ``name`` inside the block."""
        s = self[name]
        if s.stop - s.start != 1:
            raise ValueError(f"field {self.name}.{name} has {s.stop - s.start} columns; use block[{name!r}]")
        return s.start

    def bounds(self) -> tuple[list[float], list[float]]:
        """Per-column lower and upper bounds of the block."""
        low = [f.low for f in self.fields for _ in range(f.width)]
        high = [f.high for f in self.fields for _ in range(f.width)]
        return low, high

    def __repr__(self) -> str:
        return f"Block({self.name!r}, {', '.join(f'{f.name}:{f.width}' for f in self.fields)})"


OWN = Block("own",
            Field("position", 2),                       # p_i of point C [m]
            Field("heading", 2, -1.0, 1.0),             # cos θ_i, sin θ_i
            Field("velocity", 2),                       # v_i [m/s], ω_i [rad/s]
            Field("offset", 2),                         # formation offset Δ_i(t) [m]
            Field("error", 2))                          # consensus error e_i of Eq. 38 [m]
"""The own block."""
LEADER = Block("leader",
               Field("mask", 1, 0.0, 1.0),              # 1 if the robot is pinned (b_i > 0)
               Field("gain", 1, 0.0, _INF),             # b_i
               Field("relative_position", 2),           # p_L − p_i [m]
               Field("heading", 2, -1.0, 1.0),          # cos θ_L, sin θ_L
               Field("velocity", 3))                    # broadcast ẋ_L, ẏ_L [m/s], θ̇_L [rad/s]
"""The leader block (all zero when b_i = 0)."""
NEIGHBOUR = Block("neighbour",
                  Field("mask", 1, 0.0, 1.0),
                  Field("weight", 1, 0.0, _INF),        # a_ij
                  Field("relative_position", 2),        # p_j − p_i [m]
                  Field("relative_velocity", 2),        # ṗ_j − ṗ_i [m/s]
                  Field("relative_offset", 2))          # Δ_j − Δ_i [m]
"""One neighbour slot (an in-neighbour of the communication graph)."""
OBSTACLE = Block("obstacle",
                 Field("mask", 1, 0.0, 1.0),
                 Field("relative_position", 2),         # c_k − p_i [m]
                 Field("safe_radius", 1, 0.0, _INF))    # d_safe,k [m]
"""One obstacle slot."""
NEARBY = Block("nearby",
               Field("mask", 1, 0.0, 1.0),
               Field("relative_position", 2),           # p_j − p_i [m]
               Field("relative_velocity", 2))           # ṗ_j − ṗ_i [m/s]
"""One nearby-robot slot."""

OBS_OWN = OWN.width
"""Width of the own block: position (2), cos θ, sin θ, v, ω, offset Δ_i (2), consensus error e_i (2)."""
OBS_LEADER = LEADER.width
"""Width of the leader block: mask, b_i, p_L − p_i (2), cos θ_L, sin θ_L, broadcast velocity (3)."""
OBS_NEIGHBOUR = NEIGHBOUR.width
"""Width of one neighbour slot: mask, a_ij, p_j − p_i (2), ṗ_j − ṗ_i (2), Δ_j − Δ_i (2)."""
OBS_OBSTACLE = OBSTACLE.width
"""Width of one obstacle slot: mask, c_k − p_i (2), d_safe,k."""
OBS_NEARBY = NEARBY.width
"""Width of one nearby-robot slot: mask, p_j − p_i (2), ṗ_j − ṗ_i (2)."""


@dataclass(frozen=True)
class ObsLayout:
    """Where each block of an observation lies, for K neighbour, M obstacle and R nearby-robot slots.

    Attributes
    ----------
    neighbours : K, neighbour slots (in-neighbours of the communication graph)
    obstacles : M, obstacle slots (nearest first by clearance)
    nearby : R, nearby-robot slots (any robot within the sensing radius, nearest first)
    ages : whether the message ages follow (1 + K columns, with a communication model): the age [s]
        of the leader block's message, then of each neighbour slot's
    obstacle_velocities : whether the obstacle slots' velocities follow (2M columns, with moving
        obstacles): ``[ẋ, ẏ]`` [m/s] of each obstacle slot's obstacle, in slot order
    """

    neighbours: int
    obstacles: int = 2
    nearby: int = 4
    ages: bool = False
    obstacle_velocities: bool = False

    def __post_init__(self) -> None:
        for name in ("neighbours", "obstacles", "nearby"):
            object.__setattr__(self, name, check_int("ObsLayout", name, getattr(self, name), 0))
        for name in ("ages", "obstacle_velocities"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"ObsLayout.{name} must be True or False, got {getattr(self, name)!r}")

    @property
    def own(self) -> slice:
        return slice(0, OBS_OWN)

    @property
    def leader(self) -> slice:
        return slice(OBS_OWN, OBS_OWN + OBS_LEADER)

    @property
    def neighbour_start(self) -> int:
        return OBS_OWN + OBS_LEADER

    @property
    def obstacle_start(self) -> int:
        return self.neighbour_start + OBS_NEIGHBOUR * self.neighbours

    @property
    def nearby_start(self) -> int:
        return self.obstacle_start + OBS_OBSTACLE * self.obstacles

    @property
    def ages_start(self) -> int:
        return self.nearby_start + OBS_NEARBY * self.nearby

    @property
    def velocities_start(self) -> int:
        return self.ages_start + (1 + self.neighbours) * self.ages

    @property
    def size(self) -> int:
        """Length of an observation."""
        return self.velocities_start + 2 * self.obstacles * self.obstacle_velocities

    @property
    def obstacle_velocity_block(self) -> slice:
        """Columns of the M obstacle slots' velocities, ``[ẋ, ẏ]`` each (layouts with
        ``obstacle_velocities`` only)."""
        if not self.obstacle_velocities:
            raise ValueError("this layout has no obstacle velocities (the scenario's obstacles do not move)")
        return slice(self.velocities_start, self.size)

    @property
    def leader_age(self) -> int:
        """Column of the leader message's age [s] (layouts with ``ages`` only)."""
        self._need_ages()
        return self.ages_start

    @property
    def neighbour_ages(self) -> slice:
        """Columns of the K neighbour slots' message ages [s] (layouts with ``ages`` only)."""
        self._need_ages()
        return slice(self.ages_start + 1, self.velocities_start)

    def _need_ages(self) -> None:
        if not self.ages:
            raise ValueError("this layout has no message ages (the env has no communication model)")

    def neighbour(self, k: int) -> slice:
        """Neighbour slot k."""
        return self._slot(k, self.neighbours, self.neighbour_start, OBS_NEIGHBOUR, "neighbour")

    def obstacle(self, k: int) -> slice:
        """Obstacle slot k."""
        return self._slot(k, self.obstacles, self.obstacle_start, OBS_OBSTACLE, "obstacle")

    def near(self, k: int) -> slice:
        """Nearby-robot slot k."""
        return self._slot(k, self.nearby, self.nearby_start, OBS_NEARBY, "nearby-robot")

    @property
    def neighbour_block(self) -> slice:
        """All K neighbour slots."""
        return slice(self.neighbour_start, self.obstacle_start)

    @property
    def obstacle_block(self) -> slice:
        """All M obstacle slots."""
        return slice(self.obstacle_start, self.nearby_start)

    @property
    def nearby_block(self) -> slice:
        """All R nearby-robot slots."""
        return slice(self.nearby_start, self.ages_start)

    def field(self, block: str, name: str, slot: int = 0) -> slice:
        """Columns of field ``name`` of ``block`` (``"own"``, ``"leader"``, ``"neighbour"``, ``"obstacle"``,
        ``"nearby"``) in the observation; ``slot`` picks the slot of the slotted blocks."""
        if block == "own":
            base = self.own
        elif block == "leader":
            base = self.leader
        elif block in _SLOTTED:
            base = getattr(self, _SLOTTED[block])(slot)
        else:
            raise ValueError(f"unknown observation block {block!r}; blocks: own, leader, {', '.join(_SLOTTED)}")
        inner = BLOCKS[block][name]
        return slice(base.start + inner.start, base.start + inner.stop)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (size,) float32 of every column (the env's observation space)."""
        low: list[float] = []
        high: list[float] = []
        for block, count in ((OWN, 1), (LEADER, 1), (NEIGHBOUR, self.neighbours), (OBSTACLE, self.obstacles),
                             (NEARBY, self.nearby)):
            lo, hi = block.bounds()
            low += lo * count
            high += hi * count
        if self.ages:
            low += [0.0] * (1 + self.neighbours)
            high += [_INF] * (1 + self.neighbours)
        if self.obstacle_velocities:
            low += [-_INF] * (2 * self.obstacles)
            high += [_INF] * (2 * self.obstacles)
        return np.array(low, dtype=np.float32), np.array(high, dtype=np.float32)

    def slots(self, obs: np.ndarray, block: str) -> np.ndarray:
        """The slots of ``block`` of observations ``obs`` (..., size) as (..., slots, width): a view
        where the memory allows, a copy otherwise (read, do not write through it)."""
        sl = getattr(self, f"{block}_block")
        width = BLOCKS[block].width
        part = obs[..., sl]
        return part.reshape(*part.shape[:-1], (sl.stop - sl.start) // width, width)

    @staticmethod
    def _slot(k: int, count: int, start: int, width: int, what: str) -> slice:
        if not 0 <= k < count:
            raise IndexError(f"{what} slot {k} out of range (the layout has {count})")
        return slice(start + width * k, start + width * (k + 1))


BLOCKS: Mapping[str, Block] = MappingProxyType({b.name: b for b in (OWN, LEADER, NEIGHBOUR, OBSTACLE, NEARBY)})
"""Every block by name."""
_SLOTTED: Mapping[str, str] = MappingProxyType({"neighbour": "neighbour", "obstacle": "obstacle", "nearby": "near"})
"""The slotted blocks and the :class:`ObsLayout` method that gives one slot."""
