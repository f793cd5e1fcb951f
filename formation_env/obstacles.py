"""How the obstacles move: one episode's obstacle positions and velocities, step by step.

Each :class:`~formation_env.scenario.Obstacle` is static, or moves in one of three ways (its fields):
at a constant ``velocity``; along its ``waypoints`` at ``speed`` (start → waypoint 1 → … → last →
start, repeated; the velocity is that of the current leg); or by a bounded random walk, a Gaussian
step of standard deviation ``walk_std · √dt`` per step, reflected at the circle of ``walk_radius``
around the start (its velocity is the last step's displacement over dt). :class:`ObstacleMotion`
gives the positions and velocities at every sample k (t = k·dt); the random walks draw from the
env's generator.
"""

from __future__ import annotations

import math

import numpy as np

from .scenario import Obstacle

__all__ = ["ObstacleMotion", "waypoint_state"]


def waypoint_state(obstacle: Obstacle, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Position (2,) and velocity (2,) at time ``t`` [s] of an obstacle on its closed waypoint tour."""
    points = np.vstack([[obstacle.x, obstacle.y], np.array(obstacle.waypoints), [obstacle.x, obstacle.y]])
    legs = np.diff(points, axis=0)
    lengths = np.hypot(legs[:, 0], legs[:, 1])
    tour = lengths.sum()
    if tour == 0:
        return points[0].copy(), np.zeros(2)
    s = (obstacle.speed * t) % tour
    k = int(np.searchsorted(np.cumsum(lengths), s, side="right"))
    k = min(k, len(lengths) - 1)
    start = lengths[:k].sum()
    direction = legs[k] / lengths[k] if lengths[k] > 0 else np.zeros(2)
    return points[k] + (s - start) * direction, obstacle.speed * direction


class ObstacleMotion:
    """The obstacles' positions ``(m, 2)`` and velocities ``(m, 2)`` over an episode of step ``dt``."""

    def __init__(self, obstacles: tuple[Obstacle, ...], dt: float) -> None:
        self.obstacles = obstacles
        self.dt = float(dt)
        self._start = np.array([[o.x, o.y] for o in obstacles], dtype=float).reshape(-1, 2)
        self._velocity = np.array([o.velocity for o in obstacles], dtype=float).reshape(-1, 2)
        self._walk = np.array([o.walk_std for o in obstacles], dtype=float)
        self._walk_radius = np.array([o.walk_radius for o in obstacles], dtype=float)
        self._tour = [k for k, o in enumerate(obstacles) if o.waypoints]
        self._walkers = np.flatnonzero(self._walk > 0)
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        """Back to t = 0 (the random walks restart from their starts)."""
        self.rng = rng
        self.k = 0
        self.positions = self._start.copy()
        self.velocities = self._velocity.copy()
        self._set_tours(0.0)
        self._walked = self._start[self._walkers].copy()
        self.velocities[self._walkers] = 0.0

    def _set_tours(self, t: float) -> None:
        for k in self._tour:
            self.positions[k], self.velocities[k] = waypoint_state(self.obstacles[k], t)

    def advance(self) -> None:
        """Move to the next sample (t += dt)."""
        self.k += 1
        t = self.k * self.dt
        self.positions = self._start + t * self._velocity
        self.velocities = self._velocity.copy()
        self._set_tours(t)
        if self._walkers.size:
            rows = self._walkers
            step = self.rng.standard_normal((rows.size, 2)) * (self._walk[rows] * math.sqrt(self.dt))[:, None]
            new = self._walked + step
            off = new - self._start[rows]
            dist = np.hypot(off[:, 0], off[:, 1])
            radius = self._walk_radius[rows]
            out = dist > radius
            if out.any():  # reflected at the circle: as far inside as the step went beyond it
                scale = np.where(out, (2 * radius - dist) / np.maximum(dist, 1e-300), 1.0)
                new = self._start[rows] + off * np.maximum(scale, 0.0)[:, None]
            self.velocities[rows] = (new - self._walked) / self.dt
            self._walked = new
            self.positions[rows] = new
