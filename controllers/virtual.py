"""Virtual layer (§4.4.1, fidelity §4 step 4): one virtual offset-point unicycle per robot, driven
by the formation layer's velocity reference.

The reference Ṗ̃ (world frame, m/s) is turned into unicycle commands with the *virtual* heading θ_v,
``v = cos θ_v ẋ + sin θ_v ẏ``, ``ω = (−sin θ_v ẋ + cos θ_v ẏ)/D`` (the inverse of Eq. 28 at the look-ahead
point), and the virtual unicycle is integrated over dt with the simulator's own kinematic step
(:class:`formation_env.dynamics.BatchIntegrator`). On the ``kinematic`` plant the robot is driven
with these (v, ω) and so follows the virtual unicycle exactly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from formation_env._deprecation import RenamedAttribute, renamed_keywords, warn_renamed
from formation_env.dynamics import BatchIntegrator, check_backend, kinematic_rates, native_backend
from formation_env.numbers import check_real
from formation_env.params import RobotParams

__all__ = ["VIRTUAL_LOOKAHEAD", "VirtualUnicycle"]

VIRTUAL_LOOKAHEAD: float = 0.11
"""Look-ahead distance D of the virtual unicycle's point C [m] (fidelity §4 step 4)."""


def __getattr__(name: str) -> Any:
    if name == "VIRTUAL_OFFSET":  # the former name of VIRTUAL_LOOKAHEAD
        warn_renamed("controllers.virtual.VIRTUAL_OFFSET", "VIRTUAL_LOOKAHEAD")
        return VIRTUAL_LOOKAHEAD
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class VirtualUnicycle:
    """The virtual follower of one robot.

    Parameters
    ----------
    dt : step [s]
    lookahead : look-ahead distance D of point C [m]
    backend : the simulator step's backend (:data:`formation_env.dynamics.BACKENDS`): ``"native"``
        (compiled, the CasADi VM where it cannot be built) or ``"casadi"``

    The former keywords ``offset`` (now ``lookahead``) and ``native`` (a bool; now ``backend``) and
    the attribute ``offset`` still work, with a ``DeprecationWarning``.
    """

    @renamed_keywords(offset="lookahead", native=("backend", native_backend))
    def __init__(self, dt: float, lookahead: float = VIRTUAL_LOOKAHEAD, backend: str = "native") -> None:
        self.dt = check_real("VirtualUnicycle", "dt", dt, positive=True)
        self.lookahead = check_real("VirtualUnicycle", "lookahead", lookahead, positive=True)
        self._integrator = BatchIntegrator("kinematic", RobotParams(), self.dt, lookahead=self.lookahead,
                                           backend=check_backend(backend, stacklevel=3), threads=1)
        self._x = np.zeros((1, 3))  # the state, stepped in place
        self._u = np.zeros((1, 2))
        self._step = self._integrator.bind(self._x, self._u, self._x)

    offset = RenamedAttribute("lookahead")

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
        return c * xd + s * yd, (-s * xd + c * yd) / self.lookahead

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
        xd, yd, _ = kinematic_rates(math.cos(self.state[2]), math.sin(self.state[2]), u[0], u[1], self.lookahead)
        return np.array([xd, yd])
