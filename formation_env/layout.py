"""The observation layout: one definition of where each block of a robot's observation lies.

An observation is ``own | leader | K neighbour slots | M obstacle slots | R nearby-robot slots``
(widths :data:`OBS_OWN`, :data:`OBS_LEADER`, :data:`OBS_NEIGHBOUR`, :data:`OBS_OBSTACLE`,
:data:`OBS_NEARBY`); the env builds observations from an :class:`ObsLayout` and the controllers read
them through one. The table of fields is the env's module docstring.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["OBS_OWN", "OBS_LEADER", "OBS_NEIGHBOUR", "OBS_OBSTACLE", "OBS_NEARBY", "ObsLayout"]

OBS_OWN = 10
"""Width of the own block: position (2), cos θ, sin θ, v, ω, offset Δ_i (2), consensus error e_i (2)."""
OBS_LEADER = 9
"""Width of the leader block: mask, b_i, p_L − p_i (2), cos θ_L, sin θ_L, broadcast velocity (3)."""
OBS_NEIGHBOUR = 8
"""Width of one neighbour slot: mask, a_ij, p_j − p_i (2), ṗ_j − ṗ_i (2), Δ_j − Δ_i (2)."""
OBS_OBSTACLE = 4
"""Width of one obstacle slot: mask, c_k − p_i (2), d_safe,k."""
OBS_NEARBY = 5
"""Width of one nearby-robot slot: mask, p_j − p_i (2), ṗ_j − ṗ_i (2)."""


@dataclass(frozen=True)
class ObsLayout:
    """Where each block of an observation lies, for K neighbour, M obstacle and R nearby-robot slots.

    Attributes
    ----------
    neighbours : K, neighbour slots (in-neighbours of the communication graph)
    obstacles : M, obstacle slots (nearest first by clearance)
    nearby : R, nearby-robot slots (any robot within the sensing radius, nearest first)
    """

    neighbours: int
    obstacles: int = 2
    nearby: int = 4

    def __post_init__(self) -> None:
        for name in ("neighbours", "obstacles", "nearby"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"ObsLayout.{name} must be a non-negative integer, got {value!r}")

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
    def size(self) -> int:
        """Length of an observation."""
        return self.nearby_start + OBS_NEARBY * self.nearby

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
    def nearby_block(self) -> slice:
        """All R nearby-robot slots."""
        return slice(self.nearby_start, self.size)

    @staticmethod
    def _slot(k: int, count: int, start: int, width: int, what: str) -> slice:
        if not 0 <= k < count:
            raise IndexError(f"{what} slot {k} out of range (the layout has {count})")
        return slice(start + width * k, start + width * (k + 1))
