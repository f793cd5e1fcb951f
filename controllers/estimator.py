"""Extended Kalman filter of each robot's own state, batched over a team of ``n`` robots.

The filter uses the robot's own model as defined once in :mod:`formation_env.dynamics`: the
prediction is :func:`formation_env.dynamics.discrete_step` (RK4 over one step with the input held)
and its Jacobians, the measurement model uses :func:`formation_env.dynamics.body_velocity`. All
CasADi functions are built once, at construction, and evaluated for the whole team in one call
(``Function.map(n)``); the covariance algebra is batched numpy.

Plants and measurements
-----------------------
Every measurement row is ``z = [x_c, y_c, θ, v, ω]`` (m, m, rad, m/s, rad/s), shape ``(n, 5)``.

``dynamic``
    State ``[x_c, y_c, θ, φ̇_r, φ̇_l]``, input wheel torques ``[τ_r, τ_l]`` [N·m]. The whole of ``z``
    is fused: ``h(x) = [x_c, y_c, θ, body_velocity(φ̇_r, φ̇_l)]``.
``kinematic``
    State ``[x_c, y_c, θ]``, input ``[v, ω]``. The correction uses the measured pose ``z[:, :3]``.
    The measured ``(v, ω)`` is a measurement of the *input* that was realised over the last step, so
    it is fused with the commanded input before the prediction: the realised input is modelled as
    the command plus noise of std ``(command_speed_std, command_yaw_rate_std)``; its posterior given
    the measurement (inverse-variance weighting with ``(velocity_std, yaw_rate_std)``) is the input
    of the prediction, and its remaining variance enters the process noise through ``∂F/∂u``. With
    ``command_*_std = 0`` the command is trusted and the measured velocity is ignored.

Process noise
-------------
Additive white noise on the continuous state, given as densities (std per √s) so that the
per-step covariance ``Q = diag(q²)·dt`` does not depend on the step length: ``process_position_std``
on ``x_c, y_c`` (unmodelled motion, e.g. wheel slip), ``process_heading_std`` on ``θ`` and, on the
``dynamic`` plant, ``process_wheel_speed_std`` on ``φ̇_r, φ̇_l`` (torque disturbances, friction).

Heading
-------
The estimated ``θ`` and the heading innovation are wrapped to ``(−π, π]``. The covariance update
is Joseph's form, symmetrised.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields

import casadi as ca
import numpy as np

from formation_env.dynamics import body_velocity, check_plant, discrete_step, state_dim
from formation_env.numbers import check_array, check_int, check_real
from formation_env.params import RobotParams
from wmr_infra.casadi_lock import serialised

__all__ = ["MEASUREMENT_DIM", "EKFConfig", "OwnStateEKF", "wrap_angle"]

logger = logging.getLogger(__name__)

MEASUREMENT_DIM: int = 5
"""Columns of a measurement row: ``[x_c, y_c, θ, v, ω]``."""

_HEADING = 2
"""Index of θ in the state and in the measurement."""


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """``angle`` [rad] wrapped to ``(−π, π]``, element-wise (float64 array)."""
    a = math.pi - np.mod(math.pi - np.asarray(angle, dtype=np.float64), 2.0 * math.pi)
    return np.where(a <= -math.pi, a + 2.0 * math.pi, a)


@dataclass(frozen=True)
class EKFConfig:
    """Noise model of :class:`OwnStateEKF` (SI units).

    Attributes
    ----------
    position_std : measurement noise std of ``x_c`` and ``y_c`` [m] (> 0)
    heading_std : measurement noise std of ``θ`` [rad] (> 0)
    velocity_std : measurement noise std of ``v`` [m/s] (> 0)
    yaw_rate_std : measurement noise std of ``ω`` [rad/s] (> 0)
    process_position_std : process noise density on ``x_c, y_c`` [m/√s] (≥ 0)
    process_heading_std : process noise density on ``θ`` [rad/√s] (≥ 0)
    process_wheel_speed_std : process noise density on ``φ̇_r, φ̇_l`` [(rad/s)/√s] (≥ 0; ``dynamic``
        plant only)
    command_speed_std : std of the realised ``v`` about the commanded one [m/s] (≥ 0; ``kinematic``
        plant only, see the module)
    command_yaw_rate_std : std of the realised ``ω`` about the commanded one [rad/s] (≥ 0;
        ``kinematic`` plant only)
    """

    position_std: float
    heading_std: float
    velocity_std: float
    yaw_rate_std: float
    process_position_std: float = 0.005
    process_heading_std: float = 0.005
    process_wheel_speed_std: float = 0.5
    command_speed_std: float = 0.02
    command_yaw_rate_std: float = 0.05

    def __post_init__(self) -> None:
        measured = {"position_std", "heading_std", "velocity_std", "yaw_rate_std"}
        for f in fields(self):
            value = check_real("EKFConfig", f.name, getattr(self, f.name),
                               positive=f.name in measured, non_negative=f.name not in measured)
            object.__setattr__(self, f.name, value)

    @property
    def measurement_variance(self) -> np.ndarray:
        """Variances of ``[x_c, y_c, θ, v, ω]``, shape (5,)."""
        return np.array([self.position_std, self.position_std, self.heading_std,
                         self.velocity_std, self.yaw_rate_std]) ** 2

    def process_density(self, plant: str) -> np.ndarray:
        """Variance densities of the state's process noise, shape (nx,) [unit²/s]."""
        q = [self.process_position_std, self.process_position_std, self.process_heading_std]
        if check_plant(plant) == "dynamic":
            q += [self.process_wheel_speed_std] * 2
        return np.asarray(q) ** 2


def _unstack(matrix: ca.DM, rows: int, n: int) -> np.ndarray:
    """The ``n`` blocks ``(rows, cols)`` of a horizontally concatenated ``(rows, n·cols)`` DM, as
    an array ``(n, rows, cols)``."""
    full = np.asarray(matrix.full(), dtype=np.float64)
    return full.reshape(rows, n, -1).transpose(1, 0, 2)


class OwnStateEKF:
    """Extended Kalman filter of the own state of ``n`` robots of one plant (see the module).

    Parameters
    ----------
    plant : ``"dynamic"`` or ``"kinematic"``
    params : robot parameters (the model of the prediction)
    dt : step length [s]: the time between two measurements, over which the input is held
    n : number of robots
    config : noise model

    Call :meth:`reset` with the first measurements, then :meth:`update` once per step.
    """

    def __init__(self, plant: str, params: RobotParams, dt: float, n: int, config: EKFConfig) -> None:
        self.plant = check_plant(plant)
        if not isinstance(params, RobotParams):
            raise ValueError(f"OwnStateEKF.params must be a RobotParams, got {type(params).__name__}")
        if not isinstance(config, EKFConfig):
            raise ValueError(f"OwnStateEKF.config must be an EKFConfig, got {type(config).__name__}")
        self.params = params
        self.dt = check_real("OwnStateEKF", "dt", dt, positive=True)
        self.n = check_int("OwnStateEKF", "n", n, 1)
        self.config = config
        self.nx = state_dim(self.plant)
        observed = MEASUREMENT_DIM if self.plant == "dynamic" else 3
        self._observed = observed
        self._R = np.diag(config.measurement_variance[:observed])
        self._Q = np.diag(config.process_density(self.plant) * self.dt)
        self._step, self._measure = self._build()
        self._x: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._velocity: np.ndarray | None = None

    @serialised
    def _build(self) -> tuple[ca.Function, ca.Function]:
        """The batched CasADi functions ``step(x, u) -> (x⁺, ∂F/∂x, ∂F/∂u)`` and ``measure(x) -> (h, ∂h/∂x)``."""
        F = discrete_step(self.plant, self.params, self.dt)
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", 2)
        x_next = F(x, u)
        step = ca.Function("ekf_step", [x, u], [x_next, ca.jacobian(x_next, x), ca.jacobian(x_next, u)],
                           ["x", "u"], ["x_next", "A", "B"], {"cse": True})
        pose = [x[0], x[1], x[2]]
        if self.plant == "dynamic":
            pose += list(body_velocity(x[3], x[4], self.params))
        h = ca.vertcat(*pose)
        measure = ca.Function("ekf_measure", [x], [h, ca.jacobian(h, x)], ["x"], ["z", "H"])
        if self.n > 1:
            step, measure = step.map(self.n), measure.map(self.n)
        return step, measure

    # ----------------------------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """Current estimate, shape ``(n, nx)`` (a copy; θ in ``(−π, π]``)."""
        return self._require("state")[0].copy()

    @property
    def covariance(self) -> np.ndarray:
        """Covariance of the estimate, shape ``(n, nx, nx)`` (a copy)."""
        return self._require("covariance")[1].copy()

    @property
    def velocity(self) -> np.ndarray:
        """Estimated ``(v, ω)`` [m/s, rad/s], shape ``(n, 2)``: from the estimated wheel speeds on the
        ``dynamic`` plant; on the ``kinematic`` plant the fused input of the last step (the measured
        velocity after :meth:`reset`)."""
        x, _ = self._require("velocity")
        if self.plant == "dynamic":
            return np.stack(body_velocity(x[:, 3], x[:, 4], self.params), axis=1)
        return self._velocity.copy()

    def _require(self, what: str) -> tuple[np.ndarray, np.ndarray]:
        if self._x is None or self._P is None:
            raise RuntimeError(f"OwnStateEKF.{what} is not available before reset()")
        return self._x, self._P

    def _check(self, name: str, value: np.ndarray, cols: int, hint: str) -> np.ndarray:
        return check_array("OwnStateEKF", name, value, (self.n, cols), hint=hint)

    # ----------------------------------------------------------------------------------------------
    def reset(self, z0: np.ndarray) -> np.ndarray:
        """Initialise the filter from the first measurements.

        Parameters
        ----------
        z0 : ``(n, 5)`` measurements ``[x_c, y_c, θ, v, ω]``

        Returns
        -------
        The estimate ``(n, nx)``: the measured pose (θ wrapped) and, on the ``dynamic`` plant, the
        wheel speeds of the measured ``(v, ω)``; the covariance is the measurement's, mapped to the
        wheel speeds on the ``dynamic`` plant.
        """
        z0 = self._check("z0", z0, MEASUREMENT_DIM, " (rows [x_c, y_c, θ, v, ω])")
        var = self.config.measurement_variance
        x = np.empty((self.n, self.nx))
        x[:, :3] = z0[:, :3]
        x[:, _HEADING] = wrap_angle(z0[:, _HEADING])
        P = np.zeros((self.n, self.nx, self.nx))
        P[:, [0, 1, 2], [0, 1, 2]] = var[:3]
        if self.plant == "dynamic":
            p = self.params
            W = np.array([[1.0 / p.r, p.b / p.r], [1.0 / p.r, -p.b / p.r]])  # ∂(φ̇_r, φ̇_l)/∂(v, ω)
            x[:, 3:] = z0[:, 3:] @ W.T
            P[:, 3:, 3:] = W @ np.diag(var[3:]) @ W.T
        self._x, self._P = x, P
        self._velocity = z0[:, 3:].copy()
        return x.copy()

    def update(self, u: np.ndarray, z: np.ndarray) -> np.ndarray:
        """One filter step: predict with the input of the last step, correct with the new measurement.

        Parameters
        ----------
        u : ``(n, 2)`` input held over the last step (torques [N·m] on ``dynamic``, ``(v, ω)`` on
            ``kinematic``)
        z : ``(n, 5)`` measurements ``[x_c, y_c, θ, v, ω]`` at the end of that step

        Returns
        -------
        The estimate ``(n, nx)``.
        """
        x, P = self._require("update")
        u = self._check("u", u, 2, " (one input row per robot)")
        z = self._check("z", z, MEASUREMENT_DIM, " (rows [x_c, y_c, θ, v, ω])")
        n, nx = self.n, self.nx

        # Prediction (for the kinematic plant with the commanded input fused with the measured one).
        Q = np.broadcast_to(self._Q, (n, nx, nx))
        u_var = None
        if self.plant == "kinematic":
            cmd_var = np.array([self.config.command_speed_std, self.config.command_yaw_rate_std]) ** 2
            meas_var = self.config.measurement_variance[3:]
            gain = cmd_var / (cmd_var + meas_var)
            u = u + gain * (z[:, 3:] - u)
            u_var = cmd_var * meas_var / (cmd_var + meas_var)
        x_next, A, B = self._step(ca.DM(x.T), ca.DM(u.T))
        x_pred = np.asarray(x_next.full(), dtype=np.float64).reshape(nx, n).T.copy()
        A = _unstack(A, nx, n)
        P_pred = A @ P @ A.transpose(0, 2, 1) + Q
        if u_var is not None:
            B = _unstack(B, nx, n)
            P_pred += (B * u_var) @ B.transpose(0, 2, 1)
        if not (np.all(np.isfinite(x_pred)) and np.all(np.isfinite(P_pred))):
            raise FloatingPointError("OwnStateEKF prediction is not finite (the input drove the model "
                                     "out of its range)")
        x_pred[:, _HEADING] = wrap_angle(x_pred[:, _HEADING])

        # Correction.
        m = self._observed
        h, H = self._measure(ca.DM(x_pred.T))
        h = np.asarray(h.full(), dtype=np.float64).reshape(m, n).T
        H = _unstack(H, m, n)
        innovation = z[:, :m] - h
        innovation[:, _HEADING] = wrap_angle(innovation[:, _HEADING])
        PHt = P_pred @ H.transpose(0, 2, 1)
        S = H @ PHt + self._R
        S = 0.5 * (S + S.transpose(0, 2, 1))
        K = np.linalg.solve(S, PHt.transpose(0, 2, 1)).transpose(0, 2, 1)  # P Hᵀ S⁻¹ (S symmetric)
        x_new = x_pred + np.einsum("nij,nj->ni", K, innovation)
        x_new[:, _HEADING] = wrap_angle(x_new[:, _HEADING])
        I_KH = np.eye(nx) - K @ H
        P_new = I_KH @ P_pred @ I_KH.transpose(0, 2, 1) + K @ self._R @ K.transpose(0, 2, 1)
        self._x = x_new
        self._P = 0.5 * (P_new + P_new.transpose(0, 2, 1))
        if self.plant == "kinematic":
            self._velocity = u.copy()
        return x_new.copy()

    def __repr__(self) -> str:
        return f"OwnStateEKF(plant={self.plant!r}, n={self.n}, dt={self.dt!r})"

