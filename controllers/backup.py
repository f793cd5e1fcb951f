"""The braking backup manoeuvre of the dynamic plant: what keeps a torque-level robot out of the
obstacles when it cannot turn away in time, and when its solver fails.

The backup policy π_b brakes both wheels towards rest as hard as the torque bound allows:
``τ = τ_max · tanh(τ_stop / τ_max)`` with ``τ_stop = M̄(−Φ/dt) + C̄Φ`` the torques that would stop the
wheels within one step (smooth, so the tracking NLP can differentiate through it, and always
admissible). The *backup clearance* of a state x is, per obstacle k,

    h_B,k(x) = min_{i = 1 … J+1} h_k(b^i(x)),   b = one step of dt under π_b held,

over a manoeuvre of J = ceil(backup_horizon / dt) steps. The tracking NLP requires, for the state
x⁺ it steers to, ``h_k(b^i(x⁺)) ≥ (1 − γ) h_B,k(x)`` for i = 0 … J. The constraint is recursively
feasible: the torque π_b(x) itself satisfies it whenever h_B(x) ≥ 0 (the manoeuvre from b(x) is the
tail of the one from x, and a robot at rest stays at rest), and π_b is the tracking layer's braking
fallback. So a robot that starts with h_B ≥ 0 never enters an obstacle's safe radius, even if every
solve fails from some step on, as long as the manoeuvre stops it within J steps (it brakes at ≈ 2 m/s²
with the paper's robot and a 0.25 N·m bound: from up to ≈ 1.6 m/s with the default 0.8 s).
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from formation_env.dynamics import discrete_step, inverse_dynamics
from formation_env.params import RobotParams
from wmr_infra.casadi_lock import serialised

from .cbf import barrier

__all__ = ["BACKUP_SUBSTEP", "backup_steps", "braking_torques", "braking_torque", "backup_step", "backup_clearance"]

BACKUP_SUBSTEP = 0.05
"""Longest RK4 sub-step [s] of the backup manoeuvre's prediction (the simulator's is finer; the two
positions agree to ≈ 1e-5 m over a step)."""


def backup_steps(horizon: float, dt: float) -> int:
    """Steps J of a backup manoeuvre of ``horizon`` seconds at step ``dt``."""
    return max(1, math.ceil(horizon / dt - 1e-9))


def braking_torques(phi_r: Any, phi_l: Any, p: RobotParams, dt: float, bound: float, tanh: Any) -> tuple[Any, Any]:
    """π_b: wheel torques (τ_r, τ_l) [N·m] braking the wheel speeds (φ̇_r, φ̇_l) [rad/s] towards rest,
    smoothly saturated at ``bound``; ``tanh`` is numpy's or CasADi's."""
    t_r, t_l = inverse_dynamics(phi_r, phi_l, -phi_r / dt, -phi_l / dt, p)
    return bound * tanh(t_r / bound), bound * tanh(t_l / bound)


def braking_torque(x: np.ndarray, p: RobotParams, dt: float, bound: float) -> np.ndarray:
    """π_b at the dynamic-plant state ``x`` = [x_c, y_c, θ, φ̇_r, φ̇_l]: torques (2,) [N·m]."""
    x = np.asarray(x, dtype=float)
    return np.array(braking_torques(float(x[3]), float(x[4]), p, dt, bound, math.tanh))


@serialised
def backup_step(params: RobotParams, dt: float, bound: float) -> ca.Function:
    """``b(x) -> x⁺``: one step of ``dt`` under π_b(x) held (SX, callable from SX and MX graphs)."""
    step = discrete_step("dynamic", params, dt, substeps=max(1, math.ceil(dt / BACKUP_SUBSTEP - 1e-9)))
    x = ca.SX.sym("x", 5)
    tau = ca.vertcat(*braking_torques(x[3], x[4], params, dt, bound, ca.tanh))
    return ca.Function("backup_step", [x], [step(x, tau)], ["x"], ["x_next"])


@serialised
def backup_clearance(params: RobotParams, dt: float, bound: float, steps: int, m: int,
                     moving: bool = False) -> ca.Function:
    """``h_B(x, obs) -> (m,)``: per obstacle (columns of obs, 3 × m: x, y, d_safe; 5 × m with the
    velocity ẋ, ẏ of a ``moving`` obstacle, placed where it will be), the smallest clearance of the
    manoeuvre's positions b¹(x) … b^{steps+1}(x) [m]."""
    b = backup_step(params, dt, bound)
    x = ca.SX.sym("x", 5)
    obs = ca.SX.sym("obs", 5 if moving else 3, m)
    xb, mins = x, [ca.inf] * m
    for i in range(steps + 1):
        xb = b(xb)
        mins = [ca.fmin(mins[k], barrier(xb[:2], obs, k, (i + 1) * dt if moving else 0.0)) for k in range(m)]
    return ca.Function("backup_clearance", [x, ca.vec(obs)], [ca.vertcat(*mins)], ["x", "obs"], ["h_b"])
