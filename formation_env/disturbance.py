"""Disturbances of the world: an input added to every robot's applied action.

A :class:`Disturbance` (the scenario's ``[disturbance]`` table, off by default) adds ``d_i(t)`` to
robot i's clipped action before the plant integrates it: wheel torques [N·m] on the ``dynamic``
plant (equal torques push a robot along its heading, opposite ones turn it), ``[v, ω]`` [m/s, rad/s]
on the ``kinematic`` one. ``kind``:

- ``"constant"``: ``d_i = value``;
- ``"sinusoidal"``: ``d_i(t) = value · sin(frequency · t + φ_i)``, with ``φ_i`` drawn uniformly per
  robot at each reset when ``random_phase`` (else 0);
- ``"random"``: an Ornstein–Uhlenbeck process per robot and channel with stationary standard
  deviation ``value`` and correlation time ``correlation_time`` [s], started from its stationary law
  and sampled exactly at every step.

The disturbance is held over a step like the action. Draws come from the env's generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .numbers import check_array, check_choice, check_real

__all__ = ["DISTURBANCE_KINDS", "Disturbance", "DisturbanceProcess"]

DISTURBANCE_KINDS: tuple[str, ...] = ("constant", "sinusoidal", "random")


@dataclass(frozen=True)
class Disturbance:
    """An additive input disturbance (module docstring).

    Attributes
    ----------
    kind : ``"constant"``, ``"sinusoidal"`` or ``"random"``
    value : (2,) its size per input channel, in the plant's input units (the constant, the amplitude
        or the standard deviation)
    frequency : [rad/s] of ``"sinusoidal"``
    random_phase : draw each robot's phase at reset (``"sinusoidal"``)
    correlation_time : [s] of ``"random"``
    """

    kind: str = "constant"
    value: tuple[float, float] = (0.0, 0.0)
    frequency: float = 1.0
    random_phase: bool = True
    correlation_time: float = 1.0

    def __post_init__(self) -> None:
        check_choice("disturbance", "kind", self.kind, DISTURBANCE_KINDS)
        v = check_array("disturbance", "value", self.value, (2,))
        object.__setattr__(self, "value", (float(v[0]), float(v[1])))
        for name in ("frequency", "correlation_time"):
            object.__setattr__(self, name, check_real("disturbance", name, getattr(self, name), positive=True))
        if not isinstance(self.random_phase, bool):
            raise ValueError(f"disturbance.random_phase must be true or false, got {self.random_phase!r}")

    def scaled(self, factor: float) -> "Disturbance":
        """The same disturbance with ``value`` times ``factor`` (one level of a sweep)."""
        factor = check_real("Disturbance.scaled", "factor", factor, non_negative=True)
        return Disturbance(self.kind, (self.value[0] * factor, self.value[1] * factor), self.frequency,
                           self.random_phase, self.correlation_time)


class DisturbanceProcess:
    """One episode's realisation of a :class:`Disturbance` for ``n`` robots stepped every ``dt`` s."""

    def __init__(self, model: Disturbance, n: int, dt: float) -> None:
        self.model, self.n, self.dt = model, n, float(dt)
        self._value = np.asarray(model.value, dtype=float)
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        """Start an episode (phases or the random process drawn from ``rng``)."""
        self.rng = rng
        m = self.model
        self._phase = rng.uniform(0.0, 2.0 * math.pi, self.n) if m.kind == "sinusoidal" and m.random_phase \
            else np.zeros(self.n)
        self._state = rng.standard_normal((self.n, 2)) * self._value if m.kind == "random" else None

    def at(self, k: int) -> np.ndarray:
        """The disturbance (n, 2) held over step k (from t = k·dt); call once per step, in order."""
        m = self.model
        if m.kind == "constant":
            return np.broadcast_to(self._value, (self.n, 2))
        if m.kind == "sinusoidal":
            return np.sin(m.frequency * k * self.dt + self._phase)[:, None] * self._value
        if k > 0:  # the exact OU transition over dt
            a = math.exp(-self.dt / m.correlation_time)
            self._state = a * self._state + math.sqrt(1.0 - a * a) * self._value \
                * self.rng.standard_normal((self.n, 2))
        return self._state
