"""Virtual layer (§4.4.1, recipe §4 step 4): one virtual offset-point unicycle per robot, driven
by the formation layer's velocity reference.

The reference Ṗ̃ (world frame, m/s) is turned into unicycle commands with the *virtual* heading θ_v,
``v = cos θ_v ẋ + sin θ_v ẏ``, ``ω = (−sin θ_v ẋ + cos θ_v ẏ)/D`` (the inverse of Eq. 28 at the look-ahead
point), and the virtual unicycle is integrated over dt with the simulator's own kinematic step
(:class:`formation_env.dynamics.BatchIntegrator`). On the ``kinematic`` plant the robot is driven
with these (v, ω) and so follows the virtual unicycle exactly.
"""

from __future__ import annotations

import math

import numpy as np

from formation_env.dynamics import BatchIntegrator, kinematic_rates
from formation_env.params import RobotParams

__all__ = ["VIRTUAL_OFFSET", "VirtualUnicycle"]

VIRTUAL_OFFSET: float = 0.11
"""Look-ahead offset D of the virtual unicycle [m] (recipe §4 step 4)."""


class VirtualUnicycle:
    """The virtual follower of one robot.

    Parameters
    ----------
    dt : step [s]
    offset : look-ahead distance D [m]
    native : use the compiled simulator step (falls back to the CasADi VM)
    """

    def __init__(self, dt: float, offset: float = VIRTUAL_OFFSET, native: bool = True) -> None:
        if not offset > 0:
            raise ValueError(f"the virtual unicycle's offset must be positive, got {offset!r}")
        self.dt = float(dt)
        self.offset = float(offset)
        self._integrator = BatchIntegrator("kinematic", RobotParams(), self.dt, offset=self.offset,
                                           native=native, threads=1)
        self._x = np.zeros((1, 3))  # the state, stepped in place
        self._u = np.zeros((1, 2))
        self._step = self._integrator.bind(self._x, self._u, self._x)

    @property
    def state(self) -> np.ndarray:
        """``[x, y, θ]`` of point C [m, m, rad] (3,), a view updated by every :meth:`step`."""
        return self._x[0]

    def reset(self, pose: np.ndarray) -> None:
        """Start at ``pose`` ``[x, y, θ]`` (point C) [m, m, rad]."""
        self._x[0] = np.asarray(pose, dtype=float).reshape(3)

    def commands(self, velocity: np.ndarray) -> np.ndarray:
        """Unicycle commands ``[v, ω]`` [m/s, rad/s] that give point C the world velocity ``velocity`` (2,)."""
        return np.array(self._commands(float(velocity[0]), float(velocity[1])))

    def _commands(self, xd: float, yd: float) -> tuple[float, float]:
        theta = float(self._x[0, 2])
        c, s = math.cos(theta), math.sin(theta)
        return c * xd + s * yd, (-s * xd + c * yd) / self.offset

    def step(self, velocity: np.ndarray, bound: np.ndarray | None = None) -> np.ndarray:
        """Drive the virtual unicycle with reference ``velocity`` (2,) for dt; returns the ``[v, ω]`` used.

        ``bound`` (2,): symmetric limits of (v, ω) — on the kinematic plant the robot's action bounds,
        so that the virtual unicycle and the robot it commands stay identical. Raises
        ``FloatingPointError`` (state unchanged) when the commands are beyond the model's range.
        """
        v, w = self._commands(float(velocity[0]), float(velocity[1]))
        if bound is not None:
            bv, bw = float(bound[0]), float(bound[1])
            v, w = min(max(v, -bv), bv), min(max(w, -bw), bw)
        u = self._u[0]
        u[0], u[1] = v, w
        self._step()
        return u.copy()

    def point_velocity(self, u: np.ndarray) -> np.ndarray:
        """World velocity (2,) of point C under commands ``u`` at the current heading [m/s]."""
        xd, yd, _ = kinematic_rates(math.cos(self.state[2]), math.sin(self.state[2]), u[0], u[1], self.offset)
        return np.array([xd, yd])
