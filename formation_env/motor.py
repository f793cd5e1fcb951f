"""Optional motor model of the ``dynamic`` plant: a DC motor's torque–speed envelope and viscous friction.

Without it the plant's wheel torques ``τ`` enter Eq. 35 as commanded, so a held torque spins a wheel up
without bound (in straight motion ``φ̈ = N_g τ / (m r²/2)``, for ever). With a :class:`MotorModel`
(``BatchIntegrator("dynamic", ..., motor=MotorModel(...))``) the simulator replaces the commanded
torque of each wheel, inside every RK4 stage and at that stage's wheel speed, by

    ``N_g τ  →  N_g · clamp(τ, τ_min(φ̇), τ_max(φ̇)) − b_v φ̇``      (the torque at the wheel shaft)

Units and where each term acts
------------------------------
The plant's input ``τ`` is the torque *before* the gear ``N_g`` (Eq. 35: the wheel receives ``N_g τ``;
``N_g = 1`` for the paper's robot). The envelope acts on that torque — ``stall_torque`` is in the same
units as the input and its bound (0.25 N·m for the paper's robot) — but it is written in the *wheel*
speed ``φ̇``: ``no_load_speed`` is the wheel speed at which the motor's torque falls to zero (the motor
shaft's no-load speed divided by ``N_g``). The viscous friction acts at the wheel shaft, after the gear:
``−b_v φ̇`` is added to ``N_g τ``, whatever ``N_g`` is. The friction is *separate* from the envelope: it is
not clipped by it, and acts with or without an envelope.

The envelope (linear DC motor)
------------------------------
At full supply voltage a DC motor gives ``τ_s (1 − φ̇/ω₀)`` (stall torque at rest, zero at the no-load
speed), at full reverse voltage ``−τ_s (1 + φ̇/ω₀)``, and a current limit of the stall current caps
either at ``±τ_s``. The torque it can apply at wheel speed ``φ̇`` is therefore the band

    ``τ_max(φ̇) =  τ_s · clip(1 − φ̇/ω₀, −1, 1)``
    ``τ_min(φ̇) = −τ_s · clip(1 + φ̇/ω₀, −1, 1)``

and the applied torque is the commanded one clamped to ``[τ_min, τ_max]`` (``τ_min ≤ τ_max`` always).
In the direction of motion (``φ̇ ≥ 0``, say) the deliverable torque falls linearly from ``τ_s`` at rest to
0 at ``ω₀``, and above ``ω₀`` it is negative (back-EMF beats the supply: the motor can only brake);
against the motion the motor brakes with up to ``τ_s``. ``|applied| ≤ τ_s`` always.

With the envelope a held torque no longer spins a wheel up without bound. In straight motion from rest
under a held torque ``τ`` on both wheels the wheel speed rises monotonically to
:meth:`MotorModel.steady_wheel_speed`, the root of ``N_g·clamp(τ, φ̇) = b_v φ̇``::

    |φ̇_∞| = min(N_g |τ| / b_v,  ω₀ · N_g τ_s / (N_g τ_s + b_v ω₀))  ≤  ω₀ = MotorModel.speed_bound

(the first term only with friction; ``ω₀`` itself without). In any motion the motor does positive work
on a wheel only while ``|φ̇| < ω₀`` and brakes with ``τ_s`` one that turns faster than ``2ω₀``, so the
wheels' kinetic energy falls whenever a wheel exceeds ``2ω₀``: the speeds stay bounded.

Friction alone (no envelope) gives ``|φ̇_∞| = N_g |τ| / b_v`` and, with zero torque in straight motion,
the exponential decay ``φ̇(t) = φ̇(0)·exp(−b_v t / (m r²/2))`` (``m r²/2`` is the straight-motion row sum
of ``M̄``; the Coriolis term vanishes when ``φ̇_r = φ̇_l``).

The model is part of the simulator only: the model-based controllers keep the plain Eq. 35 unless
they are given it (``formation_env.dynamics.discrete_step(..., motor=...)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .numbers import check_real

__all__ = ["MotorModel"]

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


def _symbolic(*values: Any) -> bool:
    return any(isinstance(v, _CASADI_TYPES) for v in values)


def _fmin(a: Any, b: Any) -> Any:
    """Element-wise minimum of floats, numpy arrays or CasADi expressions."""
    return ca.fmin(a, b) if _symbolic(a, b) else np.minimum(a, b)


def _fmax(a: Any, b: Any) -> Any:
    """Element-wise maximum of floats, numpy arrays or CasADi expressions."""
    return ca.fmax(a, b) if _symbolic(a, b) else np.maximum(a, b)


def _clip(z: Any, low: Any, high: Any) -> Any:
    return _fmin(_fmax(z, low), high)


@dataclass(frozen=True)
class MotorModel:
    """Wheel motors of the ``dynamic`` plant: viscous friction and a linear torque–speed envelope.

    See the module for the formulas and where each term acts. Frozen and hashable (a cache key of the
    compiled simulator; two models with different values never share a library).

    Attributes
    ----------
    viscous_friction : ``b_v`` ≥ 0 [N·m·s/rad]: friction torque ``−b_v φ̇`` on each wheel, at the wheel
        shaft (after the gear); 0: none
    stall_torque : ``τ_s`` > 0 [N·m], or None: the motor's torque at rest and its current limit, in the
        units of the plant's input (before the gear). Given with ``no_load_speed`` or not at all
    no_load_speed : ``ω₀`` > 0 [rad/s], or None: the wheel speed at which the motor's torque falls to 0
    """

    viscous_friction: float = 0.0
    stall_torque: float | None = None
    no_load_speed: float | None = None

    def __post_init__(self) -> None:
        owner = "MotorModel"
        object.__setattr__(self, "viscous_friction",
                           check_real(owner, "viscous_friction", self.viscous_friction, non_negative=True))
        for name in ("stall_torque", "no_load_speed"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, check_real(owner, name, value, positive=True))
        if (self.stall_torque is None) != (self.no_load_speed is None):
            given, missing = (("stall_torque", "no_load_speed") if self.no_load_speed is None
                              else ("no_load_speed", "stall_torque"))
            raise ValueError(f"{owner}.{missing} must be given with {owner}.{given} (the torque–speed envelope "
                             f"needs both), got {owner}.{given}={getattr(self, given)!r} and {missing}=None")

    @property
    def has_envelope(self) -> bool:
        """Whether the torque–speed envelope is on (``stall_torque`` and ``no_load_speed`` given)."""
        return self.stall_torque is not None

    @property
    def speed_bound(self) -> float:
        """``ω₀`` [rad/s]: no held torque drives a wheel in straight motion beyond it (friction lowers the
        steady speed further, :meth:`steady_wheel_speed`); ``inf`` without the envelope."""
        return math.inf if self.no_load_speed is None else self.no_load_speed

    def torque_limits(self, phi_dot: Any) -> tuple[Any, Any]:
        """``(τ_min(φ̇), τ_max(φ̇))`` [N·m] of the envelope at wheel speed ``phi_dot`` [rad/s] (``(−inf, inf)``
        without one); element-wise on floats, numpy arrays or CasADi expressions."""
        if not self.has_envelope:
            return -math.inf, math.inf
        ts, w0 = self.stall_torque, self.no_load_speed
        s = phi_dot / w0
        return -ts * _clip(1.0 + s, -1.0, 1.0), ts * _clip(1.0 - s, -1.0, 1.0)

    def applied_torque(self, tau: Any, phi_dot: Any, gear_ratio: float = 1.0) -> Any:
        """The torque that replaces the commanded ``tau`` in Eq. 35 at wheel speed ``phi_dot``:
        ``clamp(tau, τ_min(φ̇), τ_max(φ̇)) − (b_v / gear_ratio) φ̇``, in the units of the input, so that the
        wheel shaft receives ``gear_ratio ×`` it ``= N_g clamp(τ) − b_v φ̇`` (for ``gear_ratio = 1``:
        ``clamp(tau) − b_v φ̇``). Element-wise on floats, numpy arrays or CasADi expressions; without an
        envelope the clamp, and without friction the friction term, is left out (not multiplied by 0)."""
        out = tau
        if self.has_envelope:
            low, high = self.torque_limits(phi_dot)
            out = _fmin(_fmax(tau, low), high)
        if self.viscous_friction != 0.0:
            out = out - (self.viscous_friction / gear_ratio) * phi_dot
        return out

    def wheel_damping(self, gear_ratio: float = 1.0) -> float:
        """Largest slope ``−d(wheel-shaft torque)/dφ̇`` [N·m·s/rad]: ``b_v + N_g τ_s / ω₀`` (on the envelope's
        sloped part), ``b_v`` without an envelope. Divided by the smallest eigenvalue of ``M̄`` it is the
        fastest rate the motor adds to the wheel dynamics (it sets the RK4 sub-step)."""
        slope = 0.0 if not self.has_envelope else gear_ratio * self.stall_torque / self.no_load_speed
        return self.viscous_friction + slope

    def steady_wheel_speed(self, torque: float, gear_ratio: float = 1.0) -> float:
        """Wheel speed [rad/s] that straight motion from rest settles at under the held ``torque`` [N·m]
        on both wheels: the root of ``N_g clamp(τ, φ̇) = b_v φ̇`` (see the module), with the sign of
        ``torque``; ``inf`` when nothing bounds it (no envelope, no friction, ``torque ≠ 0``)."""
        torque = check_real("steady_wheel_speed", "torque", torque)
        gear_ratio = check_real("steady_wheel_speed", "gear_ratio", gear_ratio, positive=True)
        if torque == 0.0:
            return 0.0
        bounds = []
        if self.viscous_friction > 0.0:
            bounds.append(gear_ratio * abs(torque) / self.viscous_friction)
        if self.has_envelope:
            ts, w0 = gear_ratio * self.stall_torque, self.no_load_speed
            bounds.append(w0 * ts / (ts + self.viscous_friction * w0))
        return math.copysign(min(bounds, default=math.inf), torque)
