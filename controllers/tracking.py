"""Tracking layer (Eq. 50–64, fidelity §4 step 5): input-output linearisation of the Lagrangian robot
to the double-integrator auxiliary system, and the tracking NMPC-β (:class:`TrackingProblem`).

Building blocks: the output Jacobian ``S_y``, the tracking state ``η = [e; ė]`` with
``e = R(θ)ᵀ(y_d − y)``, and the map ξ → ν → τ that makes ``ë = ξ`` exactly on the real model
(:func:`io_linearising_torque`, and :func:`io_torque_expr` for CasADi expressions).

Derivation (fidelity §4 step 5): with S_w = ω J₂, J₂ = [[0, −1], [1, 0]] and ``ẏ = S_y Φ``,
``ë = ω²e − 2S_w ė − R(θ)ᵀ(S_w S_y Φ − ÿ_d) + T ν`` with ``T = −(R(θ)ᵀS_y + (r/2b) J₂ e [1, −1])``,
so ``ν = T⁻¹(−ω²e + 2S_w ė − R(θ)ᵀ(ÿ_d − S_w S_y Φ) + ξ)`` — the code's sign (Eq. 55 prints −Ĩ, a
slip) — and ``τ = (M̄ν + C̄Φ)/N_g`` with ``C̄Φ = c̄ ω [φ̇_l, −φ̇_r]`` (Eq. 35, 64). The numpy functions take the
model from :mod:`formation_env.dynamics` (not re-derived); :func:`io_torque_expr` is the same map in
plain scalar arithmetic (using R(θ)ᵀS_y = [[r/2, r/2], [D·r/2b, −D·r/2b]]), so it also builds CasADi
expressions for the tracking NLP; the tests check both against each other and against the model.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from formation_env._deprecation import renamed_keywords
from formation_env.dynamics import (
    BatchIntegrator,
    body_velocity,
    check_backend,
    continuous_dynamics,
    discrete_step,
    discrete_step_mx,
    inverse_dynamics,
    kinematic_rates,
    native_backend,
)
from formation_env.params import RobotParams
from wmr_infra.casadi_lock import serialised

from .backup import backup_clearance, backup_step, backup_steps, braking_torque
from .cbf import PAIR_SLOT, barrier, dtcbf_chain, set_nearby, slot_condition
from .compiled import compile_sqp, compiled_function
from .config import CVODES_OPTIONS, PREDICTIONS, NMPCConfig
from .solve import CheckedSolves, dm_vector, shared

__all__ = ["output_jacobian", "tracking_state", "io_linearising_torque", "io_torque_expr", "braking_torque",
           "one_step_prediction", "TrackingProblem", "TrackingSolution", "TRACKING_SQP_MAX_ITER"]

logger = logging.getLogger(__name__)

TRACKING_SQP_MAX_ITER: int = 10
"""SQP iteration cap of the ``sqp`` tracking solve (formation: 50). 99 % of the tracking solves take one
iteration; the ones that fail (``Search_Direction_Becomes_Too_Small`` where the CBF and a torque bound
are active: the QP Hessian leaves out the constraints' curvature) took up to 22 iterations, ≈ 35 ms,
before the IPOPT rescue. With the cap they reach the rescue after ≤ 10 (same closed loop)."""

_DET_FLOOR = 1e-3
"""Smallest |det T| of the input-output map, as a share of its value r·(r/2b)·D at e = 0: where
the reference lies on the axle's line (e_x = −D) T is singular and ν would be infinite."""

EVASIVE_LEVELS: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)
"""Wheel torques of the evasive fallback's candidates, as shares of the bound (every pair of them)."""
EVASIVE_GAIN: float = 0.01
"""Clearance [m] by which an evasive candidate must beat braking to be chosen instead."""

_J2 = np.array([[0.0, -1.0], [1.0, 0.0]])
_J2.setflags(write=False)  # a constant: the rotation by +90°


def _rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def output_jacobian(theta: float, p: RobotParams) -> np.ndarray:
    """``S_y(θ)`` (2, 2): velocity of point C [m/s] per wheel speed [rad/s], columns (φ̇_r, φ̇_l)."""
    c, s = math.cos(theta), math.sin(theta)
    cols = []
    for wheel in ((1.0, 0.0), (0.0, 1.0)):
        v, w = body_velocity(*wheel, p)
        xd, yd, _ = kinematic_rates(c, s, v, w, p.D)
        cols.append((xd, yd))
    return np.array(cols).T


def tracking_state(x: np.ndarray, y_d: np.ndarray, yd_dot: np.ndarray, p: RobotParams) -> np.ndarray:
    """``η = [e; ė]`` (4,) for the dynamic-plant state ``x = [x_c, y_c, θ, φ̇_r, φ̇_l]`` and the desired
    output ``y_d`` [m] with velocity ``ẏ_d`` [m/s]; e = R(θ)ᵀ(y_d − y) in the body frame."""
    x = np.asarray(x, dtype=float)
    rt = _rotation(x[2]).T
    phi = x[3:5]
    _, w = body_velocity(phi[0], phi[1], p)
    e = rt @ (np.asarray(y_d, float) - x[:2])
    e_dot = -w * (_J2 @ e) + rt @ (np.asarray(yd_dot, float) - output_jacobian(x[2], p) @ phi)
    return np.concatenate([e, e_dot])


def io_linearising_torque(x: np.ndarray, eta: np.ndarray, yd_ddot: np.ndarray, xi: np.ndarray,
                          p: RobotParams) -> np.ndarray:
    """Wheel torques τ (2,) [N·m] that give ``ë = ξ`` (2,) [m/s²] at state ``x`` (5,), tracking state
    ``η`` (4,) from :func:`tracking_state` and reference acceleration ``ÿ_d`` (2,) [m/s²].

    Raises ``np.linalg.LinAlgError`` where T is singular (e on the line where the map degenerates).
    """
    x = np.asarray(x, dtype=float)
    e, e_dot = np.asarray(eta[:2], float), np.asarray(eta[2:4], float)
    rt = _rotation(x[2]).T
    phi = x[3:5]
    _, w = body_velocity(phi[0], phi[1], p)
    s_w = w * _J2
    s_y = output_jacobian(x[2], p)
    t = -(rt @ s_y + p.r_over_2b * np.outer(_J2 @ e, [1.0, -1.0]))
    rhs = -w * w * e + 2.0 * s_w @ e_dot - rt @ (np.asarray(yd_ddot, float) - s_w @ s_y @ phi) + np.asarray(xi, float)
    nu = np.linalg.solve(t, rhs)
    return np.array(inverse_dynamics(phi[0], phi[1], nu[0], nu[1], p))


def io_torque_expr(x: Sequence[Any], y_d: Sequence[Any], yd_dot: Sequence[Any], yd_ddot: Sequence[Any],
                   xi: Sequence[Any], p: RobotParams) -> tuple[Any, Any]:
    """τ = (τ_r, τ_l) that gives ``ë = ξ``, from the state x (5 entries), the reference y_d, ẏ_d, ÿ_d and ξ
    (2 entries each) — floats or CasADi SX/MX scalars alike (the 2×2 solve is written out)."""
    symbolic = any(isinstance(v, (ca.SX, ca.MX)) for v in (*x, *xi, *y_d))
    cos, sin = (ca.cos, ca.sin) if symbolic else (math.cos, math.sin)
    k, half_r, D = p.r_over_2b, 0.5 * p.r, p.D
    c, s = cos(x[2]), sin(x[2])
    phr, phl = x[3], x[4]
    v, w = half_r * (phr + phl), k * (phr - phl)
    dx, dy = y_d[0] - x[0], y_d[1] - x[1]
    e0, e1 = c * dx + s * dy, -s * dx + c * dy
    ed0 = w * e1 + (c * yd_dot[0] + s * yd_dot[1]) - v  # ė = −ωJ₂e + Rᵀẏ_d − RᵀS_yΦ
    ed1 = -w * e0 + (-s * yd_dot[0] + c * yd_dot[1]) - D * w
    a0, a1 = c * yd_ddot[0] + s * yd_ddot[1], -s * yd_ddot[0] + c * yd_ddot[1]
    r0 = -w * w * e0 - 2.0 * w * ed1 - a0 - w * D * w + xi[0]
    r1 = -w * w * e1 + 2.0 * w * ed0 - a1 + w * v + xi[1]
    t00, t01 = -(half_r - k * e1), -(half_r + k * e1)
    t10, t11 = -(D * k + k * e0), (D * k + k * e0)
    det = t00 * t11 - t01 * t10  # = −r·(r/2b)·(D + e_x): 0 where y_d lies on the axle's line
    floor = _DET_FLOOR * p.r * k * D  # keeps ν finite there (the torque bounds then reject such ξ)
    if symbolic:
        det = ca.if_else(ca.fabs(det) < floor, ca.if_else(det < 0, -floor, floor), det)
    elif abs(det) < floor:
        det = -floor if det < 0 else floor
    n0, n1 = (t11 * r0 - t01 * r1) / det, (-t10 * r0 + t00 * r1) / det
    return inverse_dynamics(phr, phl, n0, n1, p)


@serialised
def one_step_prediction(prediction: str, params: RobotParams, dt: float, name: str = "plant_step") -> ca.Function:
    """``F(x, u) -> x⁺``: the dynamic plant's state (5,) after ``dt`` [s] with the torques ``u`` (2,) [N·m]
    held (ZOH).

    ``"rk4"``: :func:`formation_env.dynamics.discrete_step` (SX, the simulator's RK4 and sub-steps);
    ``"cvodes"``: a CasADi CVODES integrator of :func:`formation_env.dynamics.continuous_dynamics`
    (tolerances :data:`controllers.config.CVODES_OPTIONS`) wrapped in an MX function, so that an NLP
    that calls it has the ODE solve inside (CasADi supplies its first- and second-order sensitivities).
    """
    if prediction not in PREDICTIONS:
        raise ValueError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")
    if prediction == "rk4":
        return discrete_step("dynamic", params, dt)
    f = continuous_dynamics("dynamic", params)
    xs, us = ca.SX.sym("x", 5), ca.SX.sym("u", 2)
    ode = ca.integrator(f"{name}_cvodes", "cvodes", {"x": xs, "p": us, "ode": f(xs, us)}, 0.0, float(dt),
                        dict(CVODES_OPTIONS))
    x, u = ca.MX.sym("x", 5), ca.MX.sym("u", 2)
    return ca.Function(name, [x, u], [ode(x0=x, p=u)["xf"]], ["x", "u"], ["x_next"])


class TrackingSolution(NamedTuple):
    """Result of one tracking solve.

    Attributes
    ----------
    torque : (2,) wheel torques τ applied [N·m]
    xi : (N, 2) the plan ξ⁰ … ξ^{N−1} [m/s²] (solved, or the fallback's)
    gamma : the relaxed CBF decay γ
    success : whether the solve succeeded (False: a fallback was used)
    status : the solver's return status
    fallback : ``None``, ``"shifted"`` or ``"brake"``
    rescued : the SQP solver failed and the IPOPT rescue solve succeeded
    """

    torque: np.ndarray
    xi: np.ndarray
    gamma: float
    success: bool
    status: str
    fallback: str | None
    rescued: bool = False


# the parameter vector p = [x (5), y_d (2), ẏ_d (2), ÿ_d (2), obstacles (3m), backup clearance h_B (m),
# nearby robots (PAIR_SLOT·R)] (h_B and the nearby robots: corrected only)
_P_X, _P_YD, _P_VD, _P_AD, _P_OBS = slice(0, 5), slice(5, 7), slice(7, 9), slice(9, 11), 11


class TrackingProblem(CheckedSolves):
    """Tracking NMPC-β of one robot (fidelity §4 step 5), built once, solved every step.

    Variables ξ⁰ … ξ^{N−1} ∈ ℝ² and γ ∈ [1e-9, 1 − 1e-9]; cost Σ_{k<N} η^kᵀQ_cη^k + β η^NᵀP_cη^N
    + 0.5·ΞᵀR_cΞ + 0.5·ζ(γ − γ̄)² on the double-integrator prediction η^{k+1} = A_dη^k + B_dξ^k;
    constraints at k = 0: torque bounds on τ(ξ⁰) (:func:`io_torque_expr`) and the DTCBF with the
    decision variable γ at 5 sub-step positions interpolated between p and the exact one-step
    prediction p⁺ of the Lagrangian model under τ(ξ⁰), inside the NLP (:func:`one_step_prediction`:
    a CVODES ODE solve, the ``seed`` default as in the published code, or the simulator's RK4, the
    ``corrected`` default; ``NMPCConfig.prediction``): P_s = p + (s/5)(p⁺ − p). Warm start: the
    previous solution, unshifted (``seed``) or shifted by one node (``corrected``); first guess
    Ξ = 0, γ = 0.5. The ``sqp`` back-end stops SQP after :data:`TRACKING_SQP_MAX_ITER` iterations
    (then the IPOPT rescue).

    Condensed form (``condensed``, the ``sqp`` back-end's default): only ξ⁰ and γ enter the
    constraints, and the cost is an unconstrained convex quadratic in ξ¹ … ξ^{N−1} (R_c ≻ 0). Those
    are eliminated exactly: with the cost ½vᵀWv in v = [η⁰; ξ⁰; ξ¹ … ξ^{N−1}] (W constant), the
    minimiser over the rest is ``K [η⁰; ξ⁰]`` with K = −W_rr⁻¹W_r0, and the NLP keeps the variables
    (ξ⁰, γ) with the cost ½[η⁰; ξ⁰]ᵀ(W_00 − W_0r W_rr⁻¹ W_r0)[η⁰; ξ⁰] + ½ζ(γ − γ̄)², the same
    constraints and the same optimum (each QP is 3 variables instead of 2N + 1). The whole plan Ξ is
    recovered from K. Tested against the full NLP.

    Parameters
    ----------
    config : controller configuration (profile, solver, ``tracking`` weights, ``cbf_substeps``)
    params : robot parameters
    obstacles : (m, 3) rows ``[x, y, d_safe]`` [m]
    dt : control step [s]
    torque_bound : |τ| bound [N·m]
    name : solver name
    backend : ``"native"``: evaluate the ``sqp`` method's SQP as compiled C (:mod:`controllers.compiled`)
        when the prediction is RK4 (CVODES cannot be generated); ``"casadi"``: CasADi's ``sqpmethod``
        object (the former ``native`` flag still works, with a ``DeprecationWarning``)
    condensed : solve the condensed NLP in (ξ⁰, γ) (see above); None: for the ``sqp`` back-end only
        (IPOPT solves the NLP as published)
    """

    @renamed_keywords(native=("backend", native_backend))
    @serialised
    def __init__(self, config: NMPCConfig, params: RobotParams, obstacles: np.ndarray, dt: float, torque_bound: float,
                 name: str = "tracking", backend: str = "native", condensed: bool | None = None, nearby: int = 0,
                 robot_radius: float = 0.0, moving: bool = False) -> None:
        self.config, self.p, self.dt = config, params, float(dt)
        self.torque_bound = float(torque_bound)
        self.moving = bool(moving)
        self._rows = 5 if self.moving else 3
        self.obstacles = np.asarray(obstacles, dtype=float).reshape(-1, self._rows)
        m_obs = self.obstacles.shape[0]
        self.seed = config.profile == "seed"
        self.N = N = config.tracking.horizon
        self.R = int(nearby) if config.safety else 0
        self.pair_distance = 2.0 * float(robot_radius) + config.robot_margin
        # the braking backup barrier (corrected): J steps of the manoeuvre after the step
        self.backup = backup_steps(config.backup_horizon, self.dt) \
            if config.safety and config.backup_horizon > 0 and (m_obs or self.R) else 0
        n_hb = m_obs if self.backup else 0
        n_obs = self._rows * m_obs
        self._p_hb = slice(_P_OBS + n_obs, _P_OBS + n_obs + n_hb)
        self._p_near = slice(self._p_hb.stop, self._p_hb.stop + PAIR_SLOT * self.R)
        self.prediction = config.tracking_prediction
        self.backend = check_backend(backend, stacklevel=4)
        native = self.backend == "native"
        self.condensed = config.solver.method == "sqp" if condensed is None else bool(condensed)
        # decision vector: [vec(Ξ), γ] (2N + 1), or [ξ⁰, γ] (3) condensed
        self.n_z = 3 if self.condensed else 2 * N + 1
        if self.condensed:
            self._reduced_hessian, self._plan_gain = _condensation(config.tracking, self.dt)
        self.method = config.solver.method
        # the NLP is a function of these alone: robots with the same key share its functions and solvers
        key = (config, params, m_obs, self.dt, self.torque_bound, self.condensed, self.R, self.pair_distance) \
            + (("moving",) if self.moving else ())
        self.solver, self.rescue_solver, compiled, self._g_fun, lbg, ubg, error_on_fail = shared(
            ("tracking", native, *key), lambda: self._functions(name, native, key))
        self.compiled = compiled is not None
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._lbx = np.r_[np.full(self.n_z - 1, -np.inf), 1e-9]
        self._ubx = np.r_[np.full(self.n_z - 1, np.inf), 1.0 - 1e-9]
        self._bind_solvers(error_on_fail, compiled, name, lbg=self._lbg, ubg=self._ubg, lbx=self._lbx, ubx=self._ubx)
        self.n_g = len(lbg)
        self._obs_vec = self.obstacles.reshape(-1)
        # the warm start lives in the solver's bound input arrays (written in place): a solve copies
        # nothing in
        self._in["p"][_P_OBS:self._p_hb.start] = self._obs_vec
        self._hb = self._in["p"][self._p_hb]  # the backup clearance h_B(x), written before each solve
        self._near = self._in["p"][self._p_near].reshape(self.R, PAIR_SLOT)  # the nearby robots' barriers
        if self.backup and m_obs:
            def build() -> ca.Function:
                fn = backup_clearance(params, self.dt, self.torque_bound, self.backup, m_obs, self.moving)
                return compiled_function(fn) if native else fn

            clearance = shared(("backup_clearance", native, params, self.dt, self.torque_bound, self.backup, m_obs,
                                self.moving), build)
            self._hb_x = np.zeros(5)
            self._hb_buffer, self._hb_eval = clearance.buffer()
            self._hb_buffer.set_arg(0, memoryview(self._hb_x))
            self._hb_buffer.set_arg(1, memoryview(self._obs_vec))
            self._hb_out = np.zeros(m_obs)
            self._hb_buffer.set_res(0, memoryview(self._hb_out))
        self._guess, self._lam_x, self._lam_g = self._in["x0"], self._in["lam_x0"], self._in["lam_g0"]
        self._evade: tuple[BatchIntegrator, np.ndarray] | None = None  # built at the first evasive fallback
        self.reset()

    def _functions(self, name: str, native: bool, key: tuple) -> tuple:
        """``(solver, rescue solver or None, CompiledSQP or None, g(x, p), lbg, ubg, error_on_fail)``."""
        config, params, dt = self.config, self.p, self.dt
        # the CVODES integrator can only be called from MX graphs; RK4 keeps the (faster) SX graph
        sym = ca.MX if self.prediction == "cvodes" else ca.SX
        nlp, hess, lbg, ubg = self._nlp(sym, one_step_prediction(self.prediction, params, dt, name=f"{name}_plant"))
        plugin, opts = config.solver.nlpsol_options(config.profile)
        if plugin == "sqpmethod" and "max_iter" not in dict(config.solver.options):
            opts["max_iter"] = TRACKING_SQP_MAX_ITER
        if plugin == "sqpmethod":
            opts["hess_lag"] = hess
        solver = ca.nlpsol(name, plugin, nlp, opts)
        rescue = None
        if self.method == "sqp" and config.solver.rescue:
            rp, ro = config.solver.nlpsol_options(config.profile, "ipopt")
            rescue = ca.nlpsol(f"{name}_rescue", rp, nlp, ro)
        compiled = None
        if native and plugin == "sqpmethod" and self.prediction == "rk4":
            # generated from the same NLP in MX with the RK4 sub-step as one called function: the
            # unrolled SX graph would make C code that takes minutes to compile
            def build() -> tuple[dict[str, Any], dict[str, Any]]:
                mx_nlp, mx_hess, _, _ = self._nlp(ca.MX, discrete_step_mx("dynamic", params, dt))
                return mx_nlp, {**opts, "hess_lag": mx_hess}

            compiled = compile_sqp(build, ("tracking", *key), dense=config.solver.qp == "dense")
        g_fun = ca.Function(f"{name}_g", [nlp["x"], nlp["p"]], [nlp["g"]])
        return solver, rescue, compiled, g_fun, lbg, ubg, bool(opts.get("error_on_fail"))

    def _nlp(self, sym: Any, predict: ca.Function) -> tuple[dict[str, Any], ca.Function, list[float], list[float]]:
        """The tracking NLP in ``sym`` (SX or MX) with the one-step plant prediction ``predict``:
        ``({"x", "p", "f", "g"}, the QPs' Hessian function, lbg, ubg)``."""
        params, dt, w, N = self.p, self.dt, self.config.tracking, self.N
        m_obs = self.obstacles.shape[0]
        xi = sym.sym("xi", 2, 1 if self.condensed else N)
        gam = sym.sym("gamma")
        x, y_d, v_d, a_d = sym.sym("x", 5), sym.sym("y_d", 2), sym.sym("v_d", 2), sym.sym("a_d", 2)
        obs = sym.sym("obs", self._rows, m_obs)
        hb = sym.sym("h_b", self._p_hb.stop - self._p_hb.start)
        near = sym.sym("near", PAIR_SLOT, self.R)
        par = ca.vertcat(x, y_d, v_d, a_d, ca.vec(obs), hb, ca.vec(near))
        xs = [x[i] for i in range(5)]
        eta = ca.vertcat(*_tracking_state_terms(xs, [y_d[0], y_d[1]], [v_d[0], v_d[1]], params, ca.cos, ca.sin))
        gamma_cost = 0.5 * w.zeta * (gam - w.gamma_bar) ** 2
        if self.condensed:
            head = ca.vertcat(eta, xi)
            cost = 0.5 * ca.bilin(ca.DM(self._reduced_hessian), head, head) + gamma_cost
        else:
            cost = _horizon_cost(w, dt, eta, xi, gamma_cost)
        tau = ca.vertcat(*io_torque_expr(xs, [y_d[0], y_d[1]], [v_d[0], v_d[1]], [a_d[0], a_d[1]],
                                         [xi[0, 0], xi[1, 0]], params))
        x_next = predict(x, tau)
        g, lbg, ubg = [tau], [-self.torque_bound] * 2, [self.torque_bound] * 2
        conds = dtcbf_chain(x[:2], x_next[:2], obs, m_obs, self.config.cbf_substeps, gam, 0.0, dt)
        xb = x_next
        if self.backup:  # the braking manoeuvre from x⁺ keeps out of every safe radius (see controllers.backup)
            brake = backup_step(params, dt, self.torque_bound)
            for i in range(self.backup + 1):
                if i:
                    xb = brake(xb)
                if self._p_hb.stop > self._p_hb.start:
                    conds += [barrier(xb[:2], obs, k, (i + 1) * dt) - (1.0 - gam) * hb[k] for k in range(m_obs)]
        for j in range(self.R):  # robot i's half of each pair barrier at x⁺, and (γ = 1) where braking stops it
            conds.append(slot_condition(x[:2], x_next[:2], near[:, j], self.pair_distance, gam))
            if self.backup:
                conds.append(slot_condition(x[:2], xb[:2], near[:, j], self.pair_distance, 1.0, stop=True))
        g += conds
        lbg += [0.0] * len(conds)
        ubg += [ca.inf] * len(conds)
        z = ca.vertcat(ca.vec(xi), gam)
        gexpr = ca.vertcat(*g)
        # the cost is quadratic in (Ξ, γ): its exact Hessian (constant, PSD) without the constraints'
        # curvature keeps every QP convex (used by the sqpmethod back-end)
        lam_f, lam_g = sym.sym("lam_f"), sym.sym("lam_g", int(gexpr.numel()))
        hess = lam_f * (ca.hessian(cost, z)[0] + 1e-8 * sym.eye(self.n_z))
        hess_fn = ca.Function("tracking_hess", [z, par, lam_f, lam_g], [ca.densify(hess)],
                              ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        return {"x": z, "p": par, "f": cost, "g": gexpr}, hess_fn, lbg, ubg

    def set_obstacles(self, rows: np.ndarray) -> None:
        """This step's obstacles (m, 5) ``[x, y, d_safe, ẋ, ẏ]`` (a problem built with ``moving``)."""
        if not self.moving:
            raise ValueError("set_obstacles() needs a problem built with moving=True")
        self._obs_vec[:] = np.asarray(rows, dtype=float).reshape(-1)
        self._in["p"][_P_OBS:self._p_hb.start] = self._obs_vec

    def reset(self) -> None:
        """Forget warm starts (start of an episode): first guess Ξ = 0, γ = 0.5."""
        self._cold_start()
        self._last: np.ndarray | None = None  # the last plan [vec(Ξ), γ] (2N + 1)
        self._age = 0

    def _cold_start(self) -> None:
        """Guess Ξ = 0, γ = 0.5 and zero multipliers."""
        for a in (self._guess, self._lam_g, self._lam_x):
            a.fill(0.0)
        self._guess[-1] = 0.5

    def _decision(self, plan: np.ndarray) -> np.ndarray:
        """The NLP's decision vector for a whole plan ``[vec(Ξ), γ]`` (2N + 1,)."""
        return np.array([plan[0], plan[1], plan[-1]]) if self.condensed else plan

    def _plan(self, sol: np.ndarray, x: Sequence[float], y_d: Sequence[float], v_d: Sequence[float]) -> np.ndarray:
        """The whole plan ``[vec(Ξ), γ]`` (2N + 1,) of a solution ``sol`` = [ξ⁰, γ] of the condensed NLP
        (ξ¹ … ξ^{N−1} recovered from η⁰ and ξ⁰)."""
        eta = _tracking_state_terms(x, y_d, v_d, self.p, math.cos, math.sin)
        rest = self._plan_gain @ np.array([*eta, sol[0], sol[1]])
        return np.concatenate((sol[:2], rest, sol[2:]))

    def solve(self, x: np.ndarray, y_d: np.ndarray, v_d: np.ndarray, a_d: np.ndarray,
              nearby: np.ndarray | None = None) -> TrackingSolution:
        """Torques for the state ``x`` (5,) and the reference y_d, ẏ_d, ÿ_d (2,) each; ``nearby``: the
        barrier parameters (R, :data:`~controllers.cbf.PAIR_SLOT`) of the robots sensed nearby (None:
        none). Never raises."""
        par = self._in["p"]  # written in place
        par[_P_X] = x
        par[_P_YD] = y_d
        par[_P_VD] = v_d
        par[_P_AD] = a_d
        if self._hb.size:
            self._hb_x[:] = x
            self._hb_eval()
            self._hb[:] = self._hb_out
        if self.R:
            set_nearby(self._near, nearby)
        if self.method == "sqp" or not self.seed:
            att = self._solve_checked(self._guess, par, self._lam_x, self._lam_g)
        else:
            att = self._solve_checked(self._guess, par)
        if att.ok:
            sol, lam_g, lam_x, status = att.x, att.lam_g, att.lam_x, att.status
            if self.condensed:
                data = par[:_P_AD.start].tolist()  # x, y_d, ẏ_d as Python floats
                plan = self._plan(sol, data[_P_X], data[_P_YD], data[_P_VD])
            else:
                plan = sol.copy()
            self._last, self._age = plan, 0
            guess = self._guess
            self._lam_g[:] = lam_g
            if self.seed:
                guess[:], self._lam_x[:] = sol, lam_x
            elif self.condensed:  # the next guess is the plan's ξ¹ (ξ⁰ has no bounds: λ_x of γ only)
                guess[0], guess[1], guess[2] = plan[2], plan[3], sol[-1]
                self._lam_x[:] = lam_x
            else:  # shift by one node
                n2 = 2 * self.N
                guess[:n2 - 2], guess[n2 - 2:n2], guess[-1] = sol[2:n2], sol[n2 - 2:n2], sol[-1]
                self._lam_x[:n2 - 2], self._lam_x[n2 - 2:] = lam_x[2:n2], lam_x[n2 - 2:]
            # τ(ξ⁰) is the first block of g, which the solver returns at its solution
            return TrackingSolution(att.g[:2].copy(), plan[:-1].reshape(self.N, 2), float(sol[-1]), True,
                                    status, None, att.rescued)
        return self._fallback(x, par, att.status)

    def _fallback(self, x: np.ndarray, par: np.ndarray, status: str) -> TrackingSolution:
        """Previous plan shifted if its first torque and CBF still hold now, else brake the wheels."""
        if self._last is not None and self._age + 1 < self.N:
            age = self._age + 1
            xi = self._last[:-1].reshape(self.N, 2)
            cand = np.r_[np.vstack([xi[age:], np.repeat(xi[-1:], age, axis=0)]).ravel(), self._last[-1]]
            try:
                gval = dm_vector(self._g_fun(self._decision(cand), par))  # τ(ξ⁰) first, then the CBF conditions
                if self._within_bounds(gval):
                    self._age = age
                    self._guess[:] = self._decision(cand)
                    return TrackingSolution(gval[:2], cand[:-1].reshape(self.N, 2), float(cand[-1]),
                                            False, status, "shifted")
            except Exception:  # noqa: BLE001
                pass
        self._last, self._age = None, 0
        self._cold_start()
        brake = braking_torque(x, self.p, self.dt, self.torque_bound)
        if self.moving and self.config.safety:  # braking to rest is no refuge from an obstacle that comes at it
            torque = self._evasive(x)
            if torque is not None:
                return TrackingSolution(torque, np.zeros((self.N, 2)), 0.5, False, status, "evade")
        return TrackingSolution(brake, np.zeros((self.N, 2)), 0.5, False, status, "brake")

    def _evasive(self, x: np.ndarray) -> np.ndarray | None:
        """Where braking (π_b closed loop) would take the robot into a moving obstacle's safe radius
        over the backup manoeuvre's steps: the held torque pair, of :data:`EVASIVE_LEVELS` times the
        bound on each wheel, whose predicted motion keeps the largest smallest clearance from the
        obstacles (each where its velocity takes it), if that beats braking's by :data:`EVASIVE_GAIN`
        and the pair comes no closer to a robot sensed nearby (held where it is) than 2·robot radius +
        margin, or than it already is. None: brake (also if the prediction fails)."""
        try:
            return self._evasive_torque(x)
        except Exception as exc:  # noqa: BLE001 - a fallback must never end an episode
            logger.debug("evasive fallback not available: %s", exc)
            return None

    def _evasive_torque(self, x: np.ndarray) -> np.ndarray | None:
        if self._evade is None:
            levels = np.array(EVASIVE_LEVELS) * self.torque_bound
            grid = np.array(np.meshgrid(levels, levels, indexing="ij")).reshape(2, -1).T
            self._evade = (BatchIntegrator("dynamic", self.p, self.dt, backend=self.backend, threads=1), grid)
        integrator, grid = self._evade
        obs = self._obs_vec.reshape(-1, 5)
        seen = obs[:, 2] > 0
        if not seen.any():
            return None
        centre, radius, velocity = obs[seen, :2], obs[seen, 2], obs[seen, 3:5]
        x = np.asarray(x, dtype=float)
        mates = x[:2] + self._near[self._near[:, 0] > 0, 1:3] if self.R else np.zeros((0, 2))
        states = np.repeat(x[None], len(grid) + 1, axis=0)
        worst = np.full(len(states), np.inf)
        closest = np.full(len(states), np.inf)
        for step in range(1, max(self.backup, 1) + 2):
            torques = np.vstack([grid, braking_torque(states[-1], self.p, self.dt, self.torque_bound)[None]])
            states = integrator.step(states, torques)
            gap = np.linalg.norm(states[:, None, :2] - (centre + step * self.dt * velocity)[None], axis=2) - radius
            worst = np.minimum(worst, gap.min(axis=1))
            if len(mates):
                near = np.linalg.norm(states[:, None, :2] - mates[None], axis=2) - self.pair_distance
                closest = np.minimum(closest, near.min(axis=1))
        if not np.isfinite(worst).all() or worst[-1] >= 0:
            return None  # braking keeps clear
        now = float((np.linalg.norm(x[:2] - mates, axis=1) - self.pair_distance).min()) if len(mates) else np.inf
        allowed = closest[:-1] >= min(0.0, now)
        if not allowed.any():
            return None
        best = int(np.argmax(np.where(allowed, worst[:-1], -np.inf)))
        return grid[best].copy() if worst[best] > worst[-1] + EVASIVE_GAIN else None


def _tracking_state_terms(x: Sequence[Any], y_d: Sequence[Any], yd_dot: Sequence[Any], p: RobotParams,
                          cos: Any, sin: Any) -> tuple[Any, Any, Any, Any]:
    """(e_x, e_y, ė_x, ė_y) in plain scalar arithmetic (floats or CasADi)."""
    k, half_r, D = p.r_over_2b, 0.5 * p.r, p.D
    c, s = cos(x[2]), sin(x[2])
    v, w = half_r * (x[3] + x[4]), k * (x[3] - x[4])
    dx, dy = y_d[0] - x[0], y_d[1] - x[1]
    e0, e1 = c * dx + s * dy, -s * dx + c * dy
    return e0, e1, w * e1 + (c * yd_dot[0] + s * yd_dot[1]) - v, -w * e0 + (-s * yd_dot[0] + c * yd_dot[1]) - D * w


def _horizon_cost(w: Any, dt: float, eta: Any, xi: Any, extra: Any = 0.0) -> Any:
    """Σ_{k<N}[η^kᵀQ_cη^k + ½ξ^kᵀR_cξ^k] + (βη^NᵀP_cη^N + ``extra``) on the double-integrator
    prediction η^{k+1} = A_dη^k + B_dξ^k from η⁰ = ``eta`` (4,) with ``xi`` (2, N) (CasADi expressions)."""
    ad = ca.DM(np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]]))
    bd = ca.DM(np.vstack([0.5 * dt * dt * np.eye(2), dt * np.eye(2)]))
    q, r, pc = ca.DM(np.array(w.Q_c)), ca.DM(np.array(w.R_c)), ca.DM(w.P_c)
    cost = 0
    e_k = eta
    for k in range(xi.shape[1]):
        cost += ca.bilin(q, e_k, e_k)
        e_k = ca.mtimes(ad, e_k) + ca.mtimes(bd, xi[:, k])
        cost += 0.5 * ca.bilin(r, xi[:, k], xi[:, k])
    return cost + (w.beta * ca.bilin(pc, e_k, e_k) + extra)


def _condensation(w: Any, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(S, K)`` of the condensed tracking cost (see :class:`TrackingProblem`): the reduced Hessian S
    (6, 6) in [η⁰; ξ⁰] and the gain K (2N − 2, 6) with [ξ¹; …; ξ^{N−1}] = K [η⁰; ξ⁰]."""
    n = w.horizon
    eta, xi = ca.SX.sym("eta", 4), ca.SX.sym("xi", 2, n)
    v = ca.vertcat(eta, ca.vec(xi))
    hess = np.array(ca.evalf(ca.hessian(_horizon_cost(w, dt, eta, xi), v)[0]))  # cost = ½vᵀWv exactly
    head, rest = slice(0, 6), slice(6, 4 + 2 * n)
    gain = -np.linalg.solve(hess[rest, rest], hess[rest, head])
    reduced = hess[head, head] + hess[head, rest] @ gain
    return 0.5 * (reduced + reduced.T), gain
