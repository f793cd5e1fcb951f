"""Virtual leader: an offset-point unicycle driven by a fixed velocity profile (fidelity §2)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._deprecation import RenamedAttribute, renamed_keywords
from .dynamics import BatchIntegrator, check_backend, kinematic_rates, native_backend
from .numbers import check_array, check_int, check_real
from .params import RobotParams

__all__ = ["LeaderProfile", "leader_trajectory", "broadcast_velocity"]


@renamed_keywords(offset="lookahead")
@dataclass(frozen=True)
class LeaderProfile:
    """The leader's start and velocity profile.

    The commanded yaw rate is ``ω(t) = omega + amplitude · sin(frequency · t)``, sampled at the start
    of each step and held over it (a constant ω when ``amplitude`` is 0).

    Attributes
    ----------
    start : initial ``(x, y, θ)`` of the leader's point [m, m, rad]
    speed : constant linear speed v [m/s]
    omega : constant part of the yaw rate [rad/s]
    amplitude : amplitude ``a`` of the sinusoidal yaw rate [rad/s]
    frequency : angular frequency ``f`` of the sinusoidal yaw rate [rad/s]
    lookahead : distance D of the leader's point C ahead of its axle [m] (Eq. 28; the former
        keyword and attribute ``offset`` still work, with a ``DeprecationWarning``)
    """

    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    speed: float = 0.25
    omega: float = 0.0
    amplitude: float = 0.0
    frequency: float = 0.0
    lookahead: float = 0.11

    def __post_init__(self) -> None:
        start = check_array("leader", "start", self.start, (3,), hint=" (x, y, theta)")
        object.__setattr__(self, "start", tuple(start.tolist()))
        for name in ("speed", "omega", "amplitude", "frequency", "lookahead"):
            object.__setattr__(self, name, check_real("leader", name, getattr(self, name),
                                                      non_negative=name == "lookahead"))

    offset = RenamedAttribute("lookahead")

    @property
    def curved(self) -> bool:
        """Whether the leader turns at all."""
        return self.omega != 0.0 or (self.amplitude != 0.0 and self.frequency != 0.0)

    def command(self, t: np.ndarray | float) -> np.ndarray:
        """Commanded ``(v, ω)`` at time(s) ``t``, shape ``t.shape + (2,)``."""
        t = np.asarray(t, dtype=float)
        w = self.omega + self.amplitude * np.sin(self.frequency * t)
        return np.stack([np.full_like(t, self.speed), w], axis=-1)


@renamed_keywords(native=("backend", native_backend))
def leader_trajectory(profile: LeaderProfile, dt: float, steps: int, backend: str = "native",
                      first_step: int = 0, start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Leader poses and commands over ``steps`` steps of ``dt`` seconds.

    Returns ``(poses, commands)``: poses ``(steps + 1, 3)`` at t = 0, dt, …, commands ``(steps, 2)``
    held over each step. Integrated with the kinematic model of :mod:`formation_env.dynamics`
    (``backend``: one of :data:`~formation_env.dynamics.BACKENDS`; the former ``native`` flag still
    works, with a ``DeprecationWarning``). To continue a trajectory, pass the step index
    ``first_step`` and the pose ``start`` reached there.
    """
    owner = "leader_trajectory"
    if not isinstance(profile, LeaderProfile):
        raise ValueError(f"{owner}.profile must be a LeaderProfile, got {type(profile).__name__}")
    dt = check_real(owner, "dt", dt, positive=True)
    steps = check_int(owner, "steps", steps, 0)
    first_step = check_int(owner, "first_step", first_step, 0)
    first = profile.start if start is None else check_array(owner, "start", start, (3,), hint=" (x, y, theta)")
    integ = BatchIntegrator("kinematic", RobotParams(), dt, lookahead=profile.lookahead,
                            backend=check_backend(backend, stacklevel=3))
    commands = profile.command((first_step + np.arange(steps)) * dt)
    poses = np.empty((steps + 1, 3))
    poses[0] = first
    for k in range(steps):
        poses[k + 1] = integ.step(poses[k : k + 1], commands[k : k + 1])[0]
    return poses, commands


def broadcast_velocity(poses: np.ndarray, commands: np.ndarray, profile: LeaderProfile) -> np.ndarray:
    """The leader's broadcast velocity ``R(q_L(l)) · v(l−1)`` at each sample l, shape ``(len(poses), 3)``.

    ``[ẋ, ẏ, θ̇]`` of the leader's point; at l = 0 the previous command is taken as ``(speed, 0)``.
    """
    prev = np.vstack([[profile.speed, 0.0], commands])[: len(poses)]
    th = poses[:, 2]
    rates = kinematic_rates(np.cos(th), np.sin(th), prev[:, 0], prev[:, 1], profile.lookahead)
    return np.stack(rates, axis=-1)
