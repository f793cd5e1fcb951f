"""Continuous and discrete dynamics of the robots and the virtual leader — defined once.

The rates below are plain arithmetic on their arguments, so the *same* Python functions are
evaluated symbolically (CasADi SX, for the model-based controllers) and numerically (numpy arrays,
batched over robots). The simulator integrates the CasADi expression of these rates, compiled once.

Plants
------
``dynamic``
    Lagrangian torque-level model of Eq. 36: state ``[x_c, y_c, θ, φ̇_r, φ̇_l]`` (point C in m, heading
    in rad, wheel speeds in rad/s), input wheel torques ``[τ_r, τ_l]`` in N·m.
    ``q̇ = S(q)Φ`` (Eq. 31) and ``M̄Φ̇ + C̄Φ = N_g τ`` (Eq. 35) with ``C̄Φ = c̄ ω [φ̇_l, −φ̇_r]``.
``kinematic``
    Offset-point unicycle of Eq. 28 (point C is ``lookahead`` metres ahead of the axle): state
    ``[x_c, y_c, θ]``, input ``[v, ω]`` (m/s, rad/s).

Integration (zero-order hold)
-----------------------------
The simulator steps the ``kinematic`` plant in closed form (:func:`kinematic_exact_step`: under a
held ``(v, ω)`` the axle moves on a circular arc, with no integration error and no sub-steps; a yaw
rate that RK4 would need more than :data:`MAX_SUBSTEPS` sub-steps for is still out of range); it
agrees with RK4 of the rates of Eq. 28 with fine sub-steps to 1e-11 (tested), and with
:func:`discrete_step`'s default sub-steps (what the model-based controllers predict with) to about
1e-8 at |v| = 3 m/s, |ω| = 10 rad/s. The ``dynamic`` plant takes fixed-step RK4 over each step with
the input held. To keep the integrator free of trigonometric
calls the state is lifted with ``(cos θ, sin θ)`` — whose rates follow from the same θ̇. The
sub-step is at most :data:`MAX_SUBSTEP` seconds (one-step error below 1e-8 against a tight
reference for |v| ≤ 1 m/s, |ω| ≤ 2 rad/s and admissible torques) and shorter for robots that move
faster (:func:`substeps_for_state`; tested to |v| ≤ 10 m/s, |ω| ≤ 20 rad/s). A robot that would
need more than :data:`MAX_SUBSTEPS` sub-steps in one step has left the model's range.
The simulator evaluates CasADi's generated C code of that step, compiled once with the system C
compiler and cached (``backend="native"``), several robots at a time in vector lanes
(:mod:`wmr_infra.lanes`; each robot gets the bits it gets alone); without a compiler, or with
``backend="casadi"``, it runs CasADi's virtual machine (same numbers, slower).

Motor model (optional, ``dynamic`` plant only)
----------------------------------------------
``BatchIntegrator("dynamic", ..., motor=MotorModel(...))`` (:mod:`formation_env.motor`) adds a DC
motor's linear torque–speed envelope and viscous wheel friction: inside every RK4 stage each wheel's
``N_g τ`` becomes ``N_g clamp(τ, τ_min(φ̇), τ_max(φ̇)) − b_v φ̇`` at that stage's wheel speed, so a held
torque no longer spins a wheel up without bound. Its fastest rate is added to :func:`stiffness` (the
sub-step). Without it (``motor=None``, the default) the expressions and numbers are exactly those of
Eq. 35. The model-based controllers keep Eq. 35 unless they pass a motor to :func:`discrete_step`
(or :func:`continuous_dynamics`, :func:`dynamic_rates`) themselves.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from wmr_infra.casadi_lock import serialised
from wmr_infra.lanes import LANE_CLONES, LANE_FLAGS, lane_function, lane_type
from wmr_infra.native import compile_library, load_c_function, resolve_threads

from ._deprecation import RenamedAttribute, renamed_keywords, warn_renamed
from .motor import MotorModel
from .numbers import check_choice
from .params import RobotParams

__all__ = [
    "PLANTS",
    "BACKENDS",
    "check_backend",
    "native_backend",
    "MAX_SUBSTEP",
    "state_dim",
    "substeps_for",
    "kinematic_exact_step",
    "check_motor",
    "MotorModel",
    "dynamic_rates",
    "kinematic_rates",
    "continuous_dynamics",
    "discrete_step",
    "BatchIntegrator",
    "body_velocity",
    "point_velocity",
    "inverse_dynamics",
    "setpoint_torques",
    "wheel_speeds",
]

logger = logging.getLogger(__name__)

PLANTS: tuple[str, ...] = ("dynamic", "kinematic")
BACKENDS: tuple[str, ...] = ("native", "casadi")
"""How the simulator (and the NMPC's compiled parts) evaluate CasADi functions: ``"native"`` (CasADi's
generated C, compiled once; the CasADi VM where no C compiler works) or ``"casadi"`` (the CasADi VM)."""
MAX_SUBSTEP: float = 0.004
"""Longest RK4 sub-step [s]; ``substeps_for(dt) = ceil(dt / MAX_SUBSTEP)``."""
REFERENCE_RATE: float = 6.5
"""Fastest rate [1/s] of the envelope validated at MAX_SUBSTEP (|v| ≤ 1 m/s, |ω| ≤ 2 rad/s); faster
robots get proportionally shorter sub-steps (see :func:`substeps_for_state`)."""
SUBSTEP_EXPONENT: float = 1.75
"""Growth of the sub-step count with the rate beyond the envelope."""
MAX_SUBSTEPS: int = 20000
"""A robot that would need more sub-steps in one step has left the model's range (error)."""

_STATE_DIM = {"dynamic": 5, "kinematic": 3}


def state_dim(plant: str) -> int:
    """Dimension of the plant state (5 for ``dynamic``, 3 for ``kinematic``)."""
    check_plant(plant)
    return _STATE_DIM[plant]


def check_backend(backend: str, *, stacklevel: int = 2) -> str:
    """``backend`` if it is one of :data:`BACKENDS`, else ``ValueError``. A bool (the former ``native``
    flag) is accepted with a ``DeprecationWarning``: True is ``"native"``, False ``"casadi"``."""
    if isinstance(backend, bool):
        warn_renamed(f"backend={backend!r} (the former native flag)", f"backend={native_backend(backend)!r}",
                     stacklevel=stacklevel + 1)
        return native_backend(backend)
    return check_choice(None, "backend", backend, BACKENDS)


def native_backend(native: Any) -> str:
    """The backend that the former ``native`` flag selects: ``"native"`` for a true value, else ``"casadi"``."""
    return "native" if native else "casadi"


def check_plant(plant: str) -> str:
    """Return ``plant`` if it names a known plant, else raise ``ValueError``."""
    return check_choice(None, "plant", plant, PLANTS)


def substeps_for(dt: float) -> int:
    """Number of RK4 sub-steps used for a step of ``dt`` seconds."""
    return max(1, math.ceil(dt / MAX_SUBSTEP - 1e-9))


def check_motor(plant: str, motor: MotorModel | None) -> MotorModel | None:
    """``motor`` if it is None or a :class:`MotorModel` for the ``dynamic`` plant, else ``ValueError``."""
    if motor is None:
        return None
    if not isinstance(motor, MotorModel):
        raise ValueError(f"motor must be None or a MotorModel, got {motor!r}")
    if plant != "dynamic":
        raise ValueError(f"motor applies to the 'dynamic' plant only (wheel torques), got plant={plant!r}")
    return motor


# --------------------------------------------------------------------------------------------------
# The rates: the single definition of the dynamics. ``c``, ``s`` are cos θ and sin θ.
# --------------------------------------------------------------------------------------------------
def dynamic_rates(c: Any, s: Any, phi_r: Any, phi_l: Any, tau_r: Any, tau_l: Any,
                  p: RobotParams, motor: MotorModel | None = None) -> tuple[Any, Any, Any, Any, Any]:
    """Rates ``(ẋ_c, ẏ_c, θ̇, φ̈_r, φ̈_l)`` of the Lagrangian model (Eq. 36).

    ``motor``: the commanded torques become :meth:`MotorModel.applied_torque` at the wheel speeds
    ``phi_r``, ``phi_l`` (envelope clamp and wheel-shaft friction); None: Eq. 36 as it stands.
    Works element-wise on floats, numpy arrays or CasADi expressions.
    """
    if motor is not None:
        tau_r, tau_l = motor.applied_torque(tau_r, phi_r, p.N_g), motor.applied_torque(tau_l, phi_l, p.N_g)
    v, w = body_velocity(phi_r, phi_l, p)
    xd = v * c - p.D * w * s
    yd = v * s + p.D * w * c
    c_r, c_l = _coriolis(phi_r, phi_l, p)
    g_r, g_l = p.N_g * tau_r - c_r, p.N_g * tau_l - c_l  # N_g τ − C̄Φ
    mi = p.M_bar_inv
    return xd, yd, w, mi[0, 0] * g_r + mi[0, 1] * g_l, mi[1, 0] * g_r + mi[1, 1] * g_l


def _coriolis(phi_r: Any, phi_l: Any, p: RobotParams) -> tuple[Any, Any]:
    """C̄Φ = c̄ S_wᵀ Φ = c̄ ω [φ_l, −φ_r] (Eq. 35), element-wise."""
    w = p.r_over_2b * (phi_r - phi_l)
    return p.c_bar * w * phi_l, -p.c_bar * w * phi_r


def inverse_dynamics(phi_r: Any, phi_l: Any, acc_r: Any, acc_l: Any, p: RobotParams) -> tuple[Any, Any]:
    """Wheel torques ``(τ_r, τ_l)`` [N·m] that give wheel accelerations ``(φ̈_r, φ̈_l)`` [rad/s²] at wheel
    speeds ``(φ̇_r, φ̇_l)``: Eq. 35 solved for τ, ``τ = (M̄Φ̈ + C̄Φ) / N_g``. Element-wise on floats,
    numpy arrays or CasADi expressions."""
    mb = p.M_bar
    c_r, c_l = _coriolis(phi_r, phi_l, p)
    return (mb[0, 0] * acc_r + mb[0, 1] * acc_l + c_r) / p.N_g, (mb[1, 0] * acc_r + mb[1, 1] * acc_l + c_l) / p.N_g


def setpoint_torques(v: np.ndarray, w: np.ndarray, v_d: np.ndarray, w_d: np.ndarray, p: RobotParams, dt: float,
                     bound: float) -> np.ndarray:
    """Wheel torques (n, 2) [N·m] that take body velocities ``(v, ω)`` [m/s, rad/s] (n,) to the set-points
    ``(v_d, ω_d)`` (n,) in one step of ``dt`` [s]: ``τ = (M̄Φ̈ + C̄Φ)/N_g`` with the wheel accelerations
    Φ̈ = (Φ(v_d, ω_d) − Φ(v, ω))/dt held over the step, clipped to ±``bound``. A velocity interface to
    the torque-level plant: exact for the step's start, so the plant follows a reachable set-point
    closely and a far one at the torque bound."""
    phi_r, phi_l = wheel_speeds(v, w, p)
    phi_dr, phi_dl = wheel_speeds(v_d, w_d, p)
    tau = np.stack(inverse_dynamics(phi_r, phi_l, (phi_dr - phi_r) / dt, (phi_dl - phi_l) / dt, p), axis=-1)
    return np.clip(tau, -bound, bound)


def wheel_speeds(v: Any, w: Any, p: RobotParams) -> tuple[Any, Any]:
    """Wheel speeds ``(φ̇_r, φ̇_l)`` [rad/s] for a linear and angular velocity (the inverse of Eq. 29–30)."""
    return (v + p.b * w) / p.r, (v - p.b * w) / p.r


@renamed_keywords(offset="lookahead")
def kinematic_rates(c: Any, s: Any, v: Any, w: Any, lookahead: float) -> tuple[Any, Any, Any]:
    """Rates ``(ẋ_c, ẏ_c, θ̇)`` of the offset-point unicycle (Eq. 28) for point C ``lookahead`` m ahead."""
    return v * c - lookahead * w * s, v * s + lookahead * w * c, w


def body_velocity(phi_r: Any, phi_l: Any, p: RobotParams) -> tuple[Any, Any]:
    """Linear and angular velocity ``(v, ω)`` from wheel speeds (Eq. 29–30)."""
    return 0.5 * p.r * (phi_r + phi_l), p.r_over_2b * (phi_r - phi_l)


@renamed_keywords(offset="lookahead")
def point_velocity(theta: np.ndarray, v: np.ndarray, w: np.ndarray, lookahead: float) -> np.ndarray:
    """World-frame velocity of point C ``lookahead`` m ahead of the axle, shape ``theta.shape + (2,)`` [m/s]."""
    xd, yd, _ = kinematic_rates(np.cos(theta), np.sin(theta), v, w, lookahead)
    return np.stack([xd, yd], axis=-1)


def _lifted_rates(plant: str, p: RobotParams, lookahead: float,
                  motor: MotorModel | None = None) -> Callable[[Sequence, Sequence], list]:
    """Rates of the lifted state ``[x, y, θ, c, s, (φ_r, φ_l)]`` for RK4 without trig calls; ``motor``
    (dynamic plant) is applied at each stage's wheel speeds."""
    if plant == "dynamic":
        def rates(z: Sequence, u: Sequence) -> list:
            xd, yd, w, ar, al = dynamic_rates(z[3], z[4], z[5], z[6], u[0], u[1], p, motor)
            return [xd, yd, w, -z[4] * w, z[3] * w, ar, al]
    else:
        def rates(z: Sequence, u: Sequence) -> list:
            xd, yd, w = kinematic_rates(z[3], z[4], u[0], u[1], lookahead)
            return [xd, yd, w, -z[4] * w, z[3] * w]
    return rates


def _rk4(rates: Callable[[Sequence, Sequence], list], z: list, u: Sequence, h: float, n: int) -> list:
    for _ in range(n):
        k1 = rates(z, u)
        k2 = rates([a + 0.5 * h * d for a, d in zip(z, k1)], u)
        k3 = rates([a + 0.5 * h * d for a, d in zip(z, k2)], u)
        k4 = rates([a + h * d for a, d in zip(z, k3)], u)
        z = [a + (h / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4) for a, d1, d2, d3, d4 in zip(z, k1, k2, k3, k4)]
    return z


def kinematic_exact_step(x: Sequence, u: Sequence, h: Any, lookahead: float) -> list:
    """The offset-point unicycle (Eq. 28) ``h`` seconds on from ``x = (x_c, y_c, θ)`` under a held
    ``u = (v, ω)``, in closed form (CasADi SX in, SX out): θ⁺ = θ + ωh, and with a = ωh/2 and the mid
    heading m = θ + a, the axle moves v·h·sinc(a)·(cos m, sin m) and point C, ``lookahead`` [m] ahead
    of it, 2D·sin(a)·(−sin m, cos m) further (sinc by its Taylor series where |a| < 1e-4)."""
    v, w = u[0], u[1]
    a = 0.5 * w * h
    sa, m = ca.sin(a), x[2] + a
    cm, sm = ca.cos(m), ca.sin(m)
    sinc = ca.if_else(ca.fabs(a) < 1e-4, 1.0 - a * a / 6.0 + a ** 4 / 120.0, sa / a)
    arc, turn = v * h * sinc, 2.0 * lookahead * sa
    return [x[0] + arc * cm - turn * sm, x[1] + arc * sm + turn * cm, x[2] + w * h]


def _exact_parts(p: RobotParams, lookahead: float) -> list[ca.Function]:
    """The closed-form kinematic step compiled into the simulator, ``fe_exact(x, u, h)``, and the
    stiffness that bounds its range, ``fe_stiffness(x, u)``."""
    x, u, h = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("h")
    return [ca.Function("fe_exact", [x, u, h], [ca.vertcat(*kinematic_exact_step(x, u, h, lookahead))]),
            ca.Function("fe_stiffness", [x, u], [stiffness("kinematic", [x[i] for i in range(3)], [u[0], u[1]], p)])]


def _lookahead_for(p: RobotParams, lookahead: float | None) -> float:
    """Look-ahead distance of the kinematic model [m]: ``lookahead``, else ``p.D``."""
    return p.D if lookahead is None else float(lookahead)


def _abs(z: Any) -> Any:
    return (z * z) ** 0.5  # |z| for floats, numpy arrays and CasADi expressions alike


def motor_rate(motor: MotorModel, p: RobotParams) -> float:
    """Fastest rate [1/s] that ``motor`` adds to the wheel dynamics: its largest damping slope
    (:meth:`MotorModel.wheel_damping`) over the smallest eigenvalue of ``M̄``."""
    return motor.wheel_damping(p.N_g) / float(np.linalg.eigvalsh(p.M_bar).min())


def stiffness(plant: str, x: Sequence, u: Sequence, p: RobotParams, motor: MotorModel | None = None) -> Any:
    """Fastest rate of the local dynamics [1/s], which sets the RK4 sub-step.

    Dynamic plant: ``|ω| + m D |v| / (J + m D²)`` (yaw rate plus the gyroscopic coupling of the
    wheel speeds), plus :func:`motor_rate` with a motor model; kinematic plant: ``|ω|`` of the input.
    Element-wise on numpy or CasADi values.
    """
    if plant == "dynamic":
        v, w = body_velocity(x[3], x[4], p)
        lam = _abs(w) + (p.m * p.D / (p.J + p.m * p.D**2)) * _abs(v)
        return lam if motor is None else lam + motor_rate(motor, p)
    return _abs(u[1])


def substeps_for_state(plant: str, x: np.ndarray, u: np.ndarray, p: RobotParams, dt: float,
                       motor: MotorModel | None = None) -> np.ndarray:
    """Sub-steps per robot (n,) for states ``x`` (n, nx) and inputs ``u`` (n, 2): the base count of
    :func:`substeps_for`, multiplied by ``(λ / REFERENCE_RATE)^SUBSTEP_EXPONENT`` once the rate λ
    exceeds the validated envelope (RK4's error over a step grows like h⁴λ⁶ when the speeds, and so
    the distances covered, grow with λ; the exponent 1.75 keeps a margin)."""
    lam = np.asarray(stiffness(plant, x.T, u.T, p, motor), dtype=float)
    scale = np.maximum(1.0, lam / REFERENCE_RATE) ** SUBSTEP_EXPONENT
    return np.maximum(substeps_for(dt), np.ceil(dt / MAX_SUBSTEP * scale - 1e-9)).astype(np.int64)


@renamed_keywords(offset="lookahead")
@serialised
def continuous_dynamics(plant: str, params: RobotParams | None = None,
                        lookahead: float | None = None, motor: MotorModel | None = None) -> ca.Function:
    """CasADi function ``f(x, u) -> ẋ`` of the continuous dynamics (Eq. 36 or Eq. 28).

    ``lookahead`` is the look-ahead distance [m] of the kinematic model (default ``params.D``);
    ``motor``: the motor model of the dynamic plant (:mod:`formation_env.motor`), default none.
    """
    check_plant(plant)
    check_motor(plant, motor)
    p = params or RobotParams()
    nx = _STATE_DIM[plant]
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", 2)
    c, s = ca.cos(x[2]), ca.sin(x[2])
    if plant == "dynamic":
        out = dynamic_rates(c, s, x[3], x[4], u[0], u[1], p, motor)
    else:
        out = kinematic_rates(c, s, u[0], u[1], _lookahead_for(p, lookahead))
    return ca.Function(f"{plant}_rates", [x, u], [ca.vertcat(*out)], ["x", "u"], ["xdot"])


@renamed_keywords(offset="lookahead")
@serialised
def discrete_step(plant: str, params: RobotParams | None, dt: float, substeps: int | None = None,
                  lookahead: float | None = None, motor: MotorModel | None = None) -> ca.Function:
    """CasADi function ``F(x, u) -> x⁺``: RK4 over ``dt`` seconds with ``u`` held (uncompiled SX);
    ``lookahead`` [m] and ``motor`` as in :func:`continuous_dynamics`."""
    check_plant(plant)
    check_motor(plant, motor)
    p = params or RobotParams()
    n = substeps or substeps_for(dt)
    nx = _STATE_DIM[plant]
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", 2)
    z = [x[0], x[1], x[2], ca.cos(x[2]), ca.sin(x[2])] + [x[i] for i in range(3, nx)]
    z = _rk4(_lifted_rates(plant, p, _lookahead_for(p, lookahead), motor), z, [u[0], u[1]], dt / n, n)
    out = ca.vertcat(z[0], z[1], z[2], *z[5:])
    return ca.Function(f"{plant}_step", [x, u], [out], ["x", "u"], ["x_next"])


@renamed_keywords(offset="lookahead")
@serialised
def discrete_step_mx(plant: str, params: RobotParams | None, dt: float, substeps: int | None = None,
                     lookahead: float | None = None, motor: MotorModel | None = None) -> ca.Function:
    """:func:`discrete_step` as an MX function that calls one SX RK4 sub-step ``substeps`` times: the
    same arithmetic, but an NLP built on it keeps one sub-step (and its derivatives) in its graph and
    in its generated C code instead of ``substeps`` unrolled copies."""
    check_plant(plant)
    check_motor(plant, motor)
    p = params or RobotParams()
    n = substeps or substeps_for(dt)
    lift, substep, unlift, _ = _native_parts(plant, p, _lookahead_for(p, lookahead), motor)
    x = ca.MX.sym("x", _STATE_DIM[plant])
    u = ca.MX.sym("u", 2)
    z = lift(x)
    for _ in range(n):
        z = substep(z, u, dt / n)
    return ca.Function(f"{plant}_step_mx", [x, u], [unlift(z)], ["x", "u"], ["x_next"])


def _native_parts(plant: str, p: RobotParams, lookahead: float, motor: MotorModel | None = None) -> list[ca.Function]:
    """CasADi functions compiled into the simulator: lift, one RK4 sub-step, unlift, stiffness."""
    nx = _STATE_DIM[plant]
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", 2)
    nz = nx + 2
    z = ca.SX.sym("z", nz)
    h = ca.SX.sym("h")
    lifted = [x[0], x[1], x[2], ca.cos(x[2]), ca.sin(x[2])] + [x[i] for i in range(3, nx)]
    one = _rk4(_lifted_rates(plant, p, lookahead, motor), [z[i] for i in range(nz)], [u[0], u[1]], h, 1)
    return [
        ca.Function("fe_lift", [x], [ca.vertcat(*lifted)]),
        ca.Function("fe_substep", [z, u, h], [ca.vertcat(*one)]),
        ca.Function("fe_unlift", [z], [ca.vertcat(z[0], z[1], z[2], *[z[i] for i in range(5, nz)])]),
        ca.Function("fe_stiffness", [x, u], [stiffness(plant, [x[i] for i in range(nx)], [u[0], u[1]], p, motor)]),
    ]


_SUBSTEP_RULE = """
/* substeps_for_state: RK4 sub-steps of dt at the fastest local rate lam [1/s] */
static double fe_substeps(double lam, double dt) {{
  const double base = ceil(dt / {max_h} - 1e-9);
  const double scale = lam > {ref} ? pow(lam / {ref}, {expo}) : 1.0;
  const double count = ceil(dt / {max_h} * scale - 1e-9);
  return count < base ? base : count;
}}
"""

_BLOCKS = """
/* One step of dt for each of n robots; returns the robots' flags or-ed. Threads take blocks of 256
   robots; one thread runs one block: no OpenMP region to enter. */
int formation_env_batch(long long int n, const double* x, const double* u, double* out, double dt,
                        int threads) {{
#ifdef _OPENMP
  if (threads > 1) {{
    int err = 0;
    const long long int blocks = (n + 255) / 256;
    #pragma omp parallel for num_threads(threads) reduction(|:err) schedule(static)
    for (long long int b = 0; b < blocks; ++b)
      err |= fe_block(b * 256, b * 256 + 256 < n ? b * 256 + 256 : n, x, u, out, dt);
    return err;
  }}
#endif
  return fe_block(0, n, x, u, out, dt);
}}
"""

_ALONE = """
/* Robots lo … hi − 1 one at a time (fe_robot: the model's step of one robot); their flags or-ed. */
static int fe_alone(long long int lo, long long int hi, const double* x, const double* u, double* out, double dt) {{
  int err = 0;
  for (long long int i = lo; i < hi; ++i) err |= fe_robot(x + i * {nx}, u + i * 2, out + i * {nx}, dt);
  return err;
}}
"""

_BATCH_LOOP = _ALONE + """
static int fe_block(long long int lo, long long int hi, const double* x, const double* u, double* out, double dt) {{
  return fe_alone(lo, hi, x, u, out, dt);
}}
""" + _BLOCKS

_DYNAMIC_ROBOT = _SUBSTEP_RULE + """
/* One robot's step of dt: lift, ns RK4 sub-steps, unlift. Returns 0, or 2 when it needs more than
   {max_sub} sub-steps (it has left the model's range). */
static inline int fe_robot(const double* xi, const double* ui, double* oi, double dt) {{
  const double* arg[4]; double* res[2]; long long int iw[{n_iw}]; double w[{n_w}];
  double z[{nz}], z2[{nz}], lam, count, h;
  arg[0] = xi; arg[1] = ui; res[0] = &lam;
  fe_stiffness(arg, res, iw, w, 0);
  count = fe_substeps(lam, dt);
  if (!(count <= {max_sub})) return 2;
  h = dt / count;
  arg[0] = xi; res[0] = z;
  fe_lift(arg, res, iw, w, 0);
  for (long long int k = 0; k < (long long int)count; ++k) {{
    arg[0] = z; arg[1] = ui; arg[2] = &h; res[0] = z2;
    fe_substep(arg, res, iw, w, 0);
    for (int j = 0; j < {nz}; ++j) z[j] = z2[j];
  }}
  arg[0] = z; res[0] = oi;
  fe_unlift(arg, res, iw, w, 0);
  return 0;
}}
"""
_BATCH_WRAPPER = _DYNAMIC_ROBOT + _BATCH_LOOP


_EXACT_WRAPPER = _SUBSTEP_RULE + """
/* One robot's closed-form kinematic step of dt (its state is copied first: x may be out). Returns 0, or
   2 when its yaw rate is beyond the model's range: the RK4 step's rule, more than {max_sub} sub-steps. */
static inline int fe_robot(const double* x, const double* u, double* out, double dt) {{
  const double* arg[3]; double* res[1]; long long int iw[{n_iw}]; double w[{n_w}]; double xi[3], lam;
  arg[0] = x; arg[1] = u; res[0] = &lam;
  fe_stiffness(arg, res, iw, w, 0);
  if (!(fe_substeps(lam, dt) <= {max_sub})) return 2;
  for (int j = 0; j < 3; ++j) xi[j] = x[j];
  arg[0] = xi; arg[1] = u; arg[2] = &dt; res[0] = out;
  fe_exact(arg, res, iw, w, 0);
  return 0;
}}
""" + _BATCH_LOOP


_LANE_LOOP = _ALONE + """
/* Robots stepped {lanes} at a time (fe_substep_lanes), each lane with its own sub-step h and count:
   a lane does fe_robot's operations in fe_robot's order, so every robot gets the same bits as alone.
   The robots of a block are sorted by sub-step count (few lanes then idle while the slowest of a
   group finishes); a lane's state is taken when its own count is done. */
#include <stdlib.h>
#include <string.h>

static int fe_cmp(const void* a, const void* b) {{
  const double* p = (const double*)a; const double* q = (const double*)b;
  return p[0] < q[0] ? -1 : p[0] > q[0] ? 1 : (p[1] < q[1] ? -1 : p[1] > q[1]);
}}

{clones}
static void fe_run_lanes(const double* group, int fill, const double* x, const double* u, double* out, double dt) {{
  {vec} z[{nz}], z2[{nz}], ul[2], hl;
  const double* arg[1]; double* res[1]; long long int iw[{n_iw}]; double w[{n_w}]; double zi[{nz}];
  long long int idx[{lanes}], steps[{lanes}], most = 0;
  for (int l = 0; l < {lanes}; ++l) {{
    const int g = l < fill ? l : 0;  /* padding lanes repeat the first robot */
    idx[l] = (long long int)group[2 * g + 1];
    steps[l] = l < fill ? (long long int)group[2 * g] : 0;
    if (steps[l] > most) most = steps[l];
    const long long int i = idx[l];
    arg[0] = x + i * {nx}; res[0] = zi;
    fe_lift(arg, res, iw, w, 0);
    for (int j = 0; j < {nz}; ++j) z[j][l] = zi[j];
    ul[0][l] = u[2 * i]; ul[1][l] = u[2 * i + 1]; hl[l] = dt / group[2 * g];
  }}
  const {vec}* larg[3] = {{z, ul, &hl}}; {vec}* lres[1] = {{z2}};
  for (long long int k = 1; k <= most; ++k) {{
    fe_substep_lanes(larg, lres);
    for (int j = 0; j < {nz}; ++j) z[j] = z2[j];
    for (int l = 0; l < fill; ++l) {{
      if (steps[l] != k) continue;
      for (int j = 0; j < {nz}; ++j) zi[j] = z[j][l];
      arg[0] = zi; res[0] = out + idx[l] * {nx};
      fe_unlift(arg, res, iw, w, 0);
    }}
  }}
}}

static int fe_block(long long int lo, long long int hi, const double* x, const double* u, double* out, double dt) {{
  const long long int n = hi - lo;
  double* pairs = malloc(sizeof(double) * 2 * (n > 0 ? n : 1));  /* (count, robot) */
  if (!pairs) return fe_alone(lo, hi, x, u, out, dt);
  const double* arg[2]; double* res[1]; long long int iw[{n_iw}]; double w[{n_w}]; double lam;
  long long int m = 0; int err = 0;
  for (long long int i = lo; i < hi; ++i) {{
    arg[0] = x + i * {nx}; arg[1] = u + i * 2; res[0] = &lam;
    fe_stiffness(arg, res, iw, w, 0);
    const double count = fe_substeps(lam, dt);
    if (!(count <= {max_sub})) {{ err |= 2; continue; }}
    if (count < 1) {{ err |= fe_robot(x + i * {nx}, u + i * 2, out + i * {nx}, dt); continue; }}  /* no sub-step */
    pairs[2 * m] = count; pairs[2 * m + 1] = (double)i; ++m;
  }}
  int sorted = 1;
  double lo_count = m > 0 ? pairs[0] : 0.0, hi_count = lo_count;
  for (long long int r = 1; r < m; ++r) {{
    sorted = sorted && pairs[2 * r - 2] <= pairs[2 * r];
    lo_count = fmin(lo_count, pairs[2 * r]); hi_count = fmax(hi_count, pairs[2 * r]);
  }}
  if (!sorted) {{  /* a counting sort where the counts span a short range (stable: robots in index order) */
    const long long int span = (long long int)(hi_count - lo_count) + 1;
    long long int* bins = span <= 4 * m + 64 ? calloc((size_t)span + 1, sizeof(long long int)) : NULL;
    double* tmp = bins ? malloc(sizeof(double) * 2 * m) : NULL;
    if (tmp) {{
      for (long long int r = 0; r < m; ++r) ++bins[(long long int)(pairs[2 * r] - lo_count) + 1];
      for (long long int q = 1; q <= span; ++q) bins[q] += bins[q - 1];
      for (long long int r = 0; r < m; ++r) {{
        const long long int at = bins[(long long int)(pairs[2 * r] - lo_count)]++;
        tmp[2 * at] = pairs[2 * r]; tmp[2 * at + 1] = pairs[2 * r + 1];
      }}
      memcpy(pairs, tmp, sizeof(double) * 2 * m);
    }} else {{
      qsort(pairs, (size_t)m, sizeof(double) * 2, fe_cmp);
    }}
    free(bins); free(tmp);
  }}
  for (long long int r = 0; r < m; r += {lanes}) {{
    const int fill = m - r < {lanes} ? (int)(m - r) : {lanes};
    if (fill == 1) {{
      const long long int i = (long long int)pairs[2 * r + 1];
      fe_robot(x + i * {nx}, u + i * 2, out + i * {nx}, dt);
    }} else {{
      fe_run_lanes(pairs + 2 * r, fill, x, u, out, dt);
    }}
  }}
  free(pairs);
  return err;
}}
""" + _BLOCKS

_LANES = 8
"""Robots stepped at once by the compiled dynamic plant's lane code."""


TOO_FAST = f"a robot needs more than {MAX_SUBSTEPS} RK4 sub-steps in one step: its speed has left the model's range"
"""The message of the ``FloatingPointError`` of a step that a robot's speed takes beyond the model's range."""

PARALLEL_MIN_BATCH = 256
"""Smallest batch that is split over several threads by default."""


class _NativeStep:
    """A step function compiled to a shared library from CasADi's generated C, called through ctypes.

    The library is cached on disk under ``$XDG_CACHE_HOME/wmr-formation`` keyed by the hash of its
    source, so each distinct model is compiled once per machine (≈1 s). ``tag`` (the motor model's
    repr) is written into the source as a comment, so a model's identity is part of that hash even
    beyond the constants CasADi prints into the code. Large batches may be split over several
    threads (OpenMP); the results do not depend on the thread count.
    """

    def __init__(self, parts: list[ca.Function], nx: int, tag: str | None = None) -> None:
        gen = ca.CodeGenerator("formation_env_step.c", {"with_header": False, "casadi_real": "double",
                                                        "casadi_int": "long long int"})
        for f in parts:
            gen.add(f)
        code = gen.dump()
        if tag is not None:
            code = f"/* model: {tag.replace('*/', '* /')} */\n" + code
        sizes = {"n_iw": max(1, *(f.sz_iw() for f in parts)), "n_w": max(1, *(f.sz_w() for f in parts)), "nx": nx,
                 "nz": nx + 2, "max_h": repr(MAX_SUBSTEP), "ref": repr(REFERENCE_RATE),
                 "expo": repr(SUBSTEP_EXPONENT), "max_sub": MAX_SUBSTEPS, "lanes": _LANES, "clones": LANE_CLONES,
                 "vec": lane_type(_LANES)}
        self.lanes = 1
        self.library = self._fn = None
        if parts[0].name() != "fe_exact":
            try:  # robots with equal sub-step counts in lanes (the same bits); else one at a time
                source = code + _DYNAMIC_ROBOT.format(**sizes) + lane_function(parts[1], _LANES) + \
                    _LANE_LOOP.format(**sizes)
                self._load(compile_library(source, "step", LANE_FLAGS))
                self.lanes = _LANES
            except (ValueError, RuntimeError, OSError) as exc:
                logger.debug("no lane code for the dynamic plant (%s); stepping one robot at a time", exc)
        if self._fn is None:
            wrapper = _EXACT_WRAPPER if parts[0].name() == "fe_exact" else _BATCH_WRAPPER
            self._load(compile_library(code + wrapper.format(**sizes), "step"))

    def _load(self, library: Path) -> None:
        self._fn = load_c_function(library, "formation_env_batch", ctypes.c_int,
                                   [ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                    ctypes.c_double, ctypes.c_int])
        self.library = library

    def __call__(self, x: np.ndarray, u: np.ndarray, dt: float, threads: int = 1) -> np.ndarray:
        out = np.empty_like(x)
        if self._fn(x.shape[0], x.ctypes.data, u.ctypes.data, out.ctypes.data, dt, threads):
            raise FloatingPointError(TOO_FAST)
        return out

    def bound(self, x: np.ndarray, u: np.ndarray, out: np.ndarray, dt: float) -> Callable[[], None]:
        """A call that steps the rows of ``x`` under ``u`` into ``out`` (C-contiguous float64; one thread)."""
        fn = self._fn
        args = (ctypes.c_longlong(x.shape[0]), ctypes.c_void_p(x.ctypes.data), ctypes.c_void_p(u.ctypes.data),
                ctypes.c_void_p(out.ctypes.data), ctypes.c_double(dt), ctypes.c_int(1))

        def step(_buffers: tuple = (x, u, out)) -> None:  # (the arrays live as long as the call into them)
            if fn(*args):
                raise FloatingPointError(TOO_FAST)
        return step


@functools.lru_cache(maxsize=64)
@serialised
def _native_backend(plant: str, params: RobotParams, lookahead: float,
                    motor: MotorModel | None = None) -> _NativeStep | None:
    """Memoised compiled simulator for the model, or None (with a warning) if it cannot be built."""
    try:
        parts = (_exact_parts(params, lookahead) if plant == "kinematic"
                 else _native_parts(plant, params, lookahead, motor))
        return _NativeStep(parts, _STATE_DIM[plant], None if motor is None else repr(motor))
    except (RuntimeError, OSError) as exc:
        logger.warning("could not compile the %s dynamics to native code (%s); using the CasADi VM", plant, exc)
        return None


@functools.lru_cache(maxsize=64)
@serialised
def _vm_exact(dt: float, lookahead: float, n: int) -> ca.Function:
    """Memoised CasADi-VM closed-form kinematic step for ``n`` robots."""
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    f = ca.Function("exact_step", [x, u], [ca.vertcat(*kinematic_exact_step(x, u, dt, lookahead))])
    return f.map(n) if n > 1 else f


@functools.lru_cache(maxsize=256)
@serialised
def _vm_step(plant: str, params: RobotParams, dt: float, substeps: int, lookahead: float, n: int,
             motor: MotorModel | None = None) -> ca.Function:
    """Memoised CasADi-VM step for ``n`` robots with a fixed sub-step count."""
    f = discrete_step(plant, params, dt, substeps, lookahead, motor)
    return f.map(n) if n > 1 else f


@renamed_keywords(offset="lookahead", native=("backend", native_backend))
class BatchIntegrator:
    """Integrates a team of robots of one plant over one step of ``dt`` seconds (ZOH), in one call.

    Parameters
    ----------
    plant : ``"dynamic"`` or ``"kinematic"``
    params : robot parameters
    dt : step length [s]
    lookahead : look-ahead of the kinematic model [m] (default ``params.D``)
    backend : ``"native"`` (default): CasADi's generated C code, compiled once (the CasADi VM where it
        cannot be built); ``"casadi"``: the CasADi VM. Both take ``substeps_for_state`` RK4 sub-steps
        per robot of the dynamic plant and the closed form (:func:`kinematic_exact_step`) on the
        kinematic plant, and agree to round-off (:data:`BACKENDS`)
    threads : threads for batches of at least :data:`PARALLEL_MIN_BATCH` robots (native backend
        only; 1 below that), capped at the process's cores; None:
        :func:`wmr_infra.native.default_threads` (``OMP_NUM_THREADS``, else 1)
    motor : :class:`~formation_env.motor.MotorModel` of the ``dynamic`` plant (torque–speed envelope
        and viscous friction, applied in every RK4 stage), or None (default): Eq. 36 exactly.
        ``ValueError`` for the kinematic plant

    The former keywords ``offset`` (now ``lookahead``) and ``native`` (a bool; now ``backend``) still
    work, with a ``DeprecationWarning``.
    """

    def __init__(self, plant: str, params: RobotParams, dt: float,
                 lookahead: float | None = None, backend: str = "native", threads: int | None = None,
                 motor: MotorModel | None = None) -> None:
        check_plant(plant)
        self.motor = check_motor(plant, motor)
        if threads is not None and (not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads must be None or a positive integer, got {threads!r}")
        self.plant, self.params, self.dt = plant, params, float(dt)
        self.lookahead = _lookahead_for(params, lookahead)
        self.backend = check_backend(backend, stacklevel=3)
        self.threads = threads
        self.nx = _STATE_DIM[plant]
        self._build()

    def _build(self) -> None:
        self._f = (_native_backend(self.plant, self.params, self.lookahead, self.motor)
                   if self.backend == "native" else None)

    @property
    def is_native(self) -> bool:
        """Whether the compiled native code is in use (``backend="native"`` and it could be built)."""
        return self._f is not None

    offset = RenamedAttribute("lookahead")

    @property
    def native(self) -> bool:
        """Former flag: whether :attr:`backend` is ``"native"`` (``DeprecationWarning``)."""
        warn_renamed("BatchIntegrator.native", "BatchIntegrator.backend")
        return self.backend == "native"

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next states ``(n, nx)`` from states ``x`` ``(n, nx)`` and held inputs ``u`` ``(n, 2)`` (float64)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.ascontiguousarray(u, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.nx or u.shape != (x.shape[0], 2):
            raise ValueError(f"expected x of shape (n, {self.nx}) and u of shape (n, 2), got {x.shape} and {u.shape}")
        if self._f is not None:
            threads = resolve_threads(self.threads) if x.shape[0] >= PARALLEL_MIN_BATCH else 1
            return self._f(x, u, self.dt, threads)
        counts = substeps_for_state(self.plant, x, u, self.params, self.dt, self.motor)
        if counts.max(initial=0) > MAX_SUBSTEPS:
            raise FloatingPointError(TOO_FAST)
        if self.plant == "kinematic":  # (the closed form: the sub-step rule only bounds its range)
            if not x.shape[0]:
                return np.empty_like(x)
            res = _vm_exact(self.dt, self.lookahead, x.shape[0])(ca.DM(x.T), ca.DM(u.T)).full()
            return np.asarray(res).reshape(self.nx, x.shape[0]).T.copy()
        out = np.empty_like(x)
        for count in np.unique(counts):
            rows = np.flatnonzero(counts == count)
            f = _vm_step(self.plant, self.params, self.dt, int(count), self.lookahead, rows.size, self.motor)
            res = f(ca.DM(x[rows].T), ca.DM(u[rows].T)).full()
            out[rows] = np.asarray(res).reshape(self.nx, rows.size).T
        return out

    def bind(self, x: np.ndarray, u: np.ndarray, out: np.ndarray) -> Callable[[], None]:
        """A call without arguments that writes the step of ``x`` ``(n, nx)`` under ``u`` ``(n, 2)`` into
        ``out`` ``(n, nx)``, for a caller that steps the same buffers many times (C-contiguous float64,
        kept alive by the caller). Single-threaded; raises like :meth:`step`."""
        for name, arr, shape in (("x", x, (x.shape[0], self.nx)), ("u", u, (x.shape[0], 2)),
                                 ("out", out, (x.shape[0], self.nx))):
            if arr.dtype != np.float64 or not arr.flags.c_contiguous or arr.shape != shape:
                raise ValueError(f"{name} must be a C-contiguous float64 array of shape {shape}, got "
                                 f"{arr.dtype} {arr.shape}")
        if self._f is not None:
            return self._f.bound(x, u, out, self.dt)

        def step() -> None:
            out[:] = self.step(x, u)
        return step

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_f"]
        return state

    def __setstate__(self, state: dict) -> None:
        if "offset" in state:  # pickled before the renames
            state["lookahead"] = state.pop("offset")
        if "native" in state:
            state["backend"] = native_backend(state.pop("native"))
        state.setdefault("motor", None)  # pickled before the motor model
        self.__dict__.update(state)
        self._build()
