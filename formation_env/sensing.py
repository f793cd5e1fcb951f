"""The sensing model of the world: Gaussian noise, with an optional bias, on what a robot measures.

A :class:`SensingModel` (the scenario's ``[sensing]`` table, off by default) perturbs, at every step
and for every robot, its own position, heading, forward speed and yaw rate (the own block of its
observation, and so the messages it sends), and its relative measurements of obstacles and of the
robots nearby. Each measurement is ``truth + bias + std · N(0, 1)``, drawn independently per robot,
component and step from the env's generator. Offsets, graph weights and the leader's broadcast are
exact; the leader's relative position is the broadcast position minus the robot's measured one.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .numbers import check_array, check_real

__all__ = ["SensingModel"]


@dataclass(frozen=True)
class SensingModel:
    """Noise of each measured quantity (standard deviations and biases; zero: exact).

    Attributes
    ----------
    position_std : of the own position of point C [m] (each axis)
    heading_std : of the own heading [rad]
    velocity_std : of the own forward speed v [m/s]
    yaw_rate_std : of the own yaw rate ω [rad/s]
    relative_std : of relative positions (obstacle centres, nearby robots) [m] (each axis)
    relative_velocity_std : of nearby robots' relative velocities [m/s] (each axis)
    position_bias : (2,) added to the own position [m]
    heading_bias : added to the own heading [rad]
    velocity_bias : added to v [m/s]
    yaw_rate_bias : added to ω [rad/s]
    """

    position_std: float = 0.0
    heading_std: float = 0.0
    velocity_std: float = 0.0
    yaw_rate_std: float = 0.0
    relative_std: float = 0.0
    relative_velocity_std: float = 0.0
    position_bias: tuple[float, float] = (0.0, 0.0)
    heading_bias: float = 0.0
    velocity_bias: float = 0.0
    yaw_rate_bias: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name.endswith("_std"):
                object.__setattr__(self, f.name, check_real("sensing", f.name, getattr(self, f.name),
                                                            non_negative=True))
            elif f.name == "position_bias":
                bias = check_array("sensing", f.name, self.position_bias, (2,))
                object.__setattr__(self, f.name, (float(bias[0]), float(bias[1])))
            else:
                object.__setattr__(self, f.name, check_real("sensing", f.name, getattr(self, f.name)))

    def scaled(self, factor: float) -> "SensingModel":
        """Every standard deviation times ``factor`` (biases unchanged): one level of a noise sweep."""
        factor = check_real("SensingModel.scaled", "factor", factor, non_negative=True)
        return SensingModel(**{f.name: getattr(self, f.name) * factor if f.name.endswith("_std")
                               else getattr(self, f.name) for f in fields(self)})


    def own(self, rng: np.random.Generator, pos: np.ndarray, theta: np.ndarray,
            vel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Measured own position (n, 2), heading (n,) and ``[v, ω]`` (n, 2) from the true ones; the
        draws are always made, in this order: position, heading, velocity."""
        n = pos.shape[0]
        noise = rng.standard_normal((n, 5))
        p = pos + np.asarray(self.position_bias) + self.position_std * noise[:, :2]
        th = theta + self.heading_bias + self.heading_std * noise[:, 2]
        v = vel + np.array([self.velocity_bias, self.yaw_rate_bias]) \
            + np.array([self.velocity_std, self.yaw_rate_std]) * noise[:, 3:]
        return p, th, v

    def relative(self, rng: np.random.Generator, values: np.ndarray, std: float) -> np.ndarray:
        """``values`` (..., 2) plus independent N(0, std²) noise on each component (a draw is made
        even when ``std`` is zero, so that the stream does not depend on it)."""
        return values + std * rng.standard_normal(values.shape)
