"""The optional motor model of the dynamic plant: torque–speed envelope, viscous friction, integration."""

import math
import pickle

import casadi as ca
import numpy as np
import pytest

from formation_env.dynamics import BatchIntegrator, _native_backend, discrete_step, substeps_for_state
from formation_env.motor import MotorModel
from formation_env.params import RobotParams

P = RobotParams()
TORQUE = 0.25  # the paper's torque bound [N·m]
MOTOR = MotorModel(viscous_friction=2e-3, stall_torque=0.3, no_load_speed=30.0)
M_STRAIGHT = P.m * P.r**2 / 2  # straight-motion row sum of M̄ [kg·m²]


def _held(integ: BatchIntegrator, torque: float, seconds: float) -> np.ndarray:
    """Wheel speeds (steps, 2) from rest under ``torque`` on both wheels."""
    x, u = np.zeros((1, 5)), np.full((1, 2), torque)
    speeds = []
    for _ in range(round(seconds / integ.dt)):
        x = integ.step(x, u)
        speeds.append(x[0, 3:5].copy())
    return np.array(speeds)


@pytest.mark.parametrize("motor, expected", [(MOTOR, 25.0), (MotorModel(stall_torque=0.3, no_load_speed=30.0), 30.0)])
def test_held_torque_speed_is_bounded_and_converges(motor, expected):
    bound = motor.steady_wheel_speed(TORQUE, P.N_g)
    assert bound == pytest.approx(expected, rel=1e-15)  # ω₀ τ_s / (τ_s + b_v ω₀), or ω₀ without friction
    assert bound <= motor.speed_bound
    with_motor = _held(BatchIntegrator("dynamic", P, 0.05, motor=motor), TORQUE, 30.0)
    assert with_motor.max() <= bound * (1 + 1e-12)
    np.testing.assert_allclose(with_motor[-1], bound, rtol=1e-10)
    assert with_motor[20, 0] > 0.5 * bound  # it does spin up (within 1 s), not stall
    without = _held(BatchIntegrator("dynamic", P, 0.05), TORQUE, 30.0)
    np.testing.assert_allclose(without[-1], TORQUE * 30.0 / M_STRAIGHT, rtol=1e-9)  # φ̈ = τ / (m r²/2), for ever
    assert without[-1].min() > 40 * bound


@pytest.mark.parametrize("params", [P, RobotParams(N_g=3.0)])
def test_viscous_friction_decays_exponentially(params):
    b_v, speed0, dt = 4e-3, 20.0, 0.1
    motor = MotorModel(viscous_friction=b_v)
    integ = BatchIntegrator("dynamic", params, dt, motor=motor)
    x = np.array([[0.0, 0.0, 0.0, speed0, speed0]])
    rate = b_v / (params.m * params.r**2 / 2)  # friction at the wheel shaft: independent of N_g
    for k in range(1, 31):
        x = integ.step(x, np.zeros((1, 2)))
        expected = speed0 * math.exp(-rate * k * dt)
        np.testing.assert_allclose(x[0, 3:5], expected, rtol=1e-10)
        # point C travels r φ̇₀ (1 − e^{−rate t}) / rate along x
        assert x[0, 0] == pytest.approx(params.r * speed0 * (1 - math.exp(-rate * k * dt)) / rate, rel=1e-10)
    assert abs(x[0, 2]) < 1e-12 and abs(x[0, 1]) < 1e-12
    assert x[0, 3] < 0.3 * speed0  # it did decay substantially


def test_applied_torque_formula_floats_arrays_and_sx():
    ts, w0 = 0.3, 30.0
    m = MotorModel(stall_torque=ts, no_load_speed=w0)
    # (φ̇, τ_min, τ_max) of the documented envelope
    rows = [(0.0, -ts, ts), (w0 / 2, -ts, ts / 2), (w0, -ts, 0.0), (1.5 * w0, -ts, -ts / 2), (3 * w0, -ts, -ts),
            (-w0 / 2, -ts / 2, ts), (-w0, 0.0, ts), (-3 * w0, ts, ts)]
    phi = np.array([r[0] for r in rows])
    low, high = m.torque_limits(phi)
    np.testing.assert_allclose(low, [r[1] for r in rows], atol=1e-15)
    np.testing.assert_allclose(high, [r[2] for r in rows], atol=1e-15)
    for tau in (-1.0, -0.1, 0.0, 0.2, 1.0):
        want = np.clip(tau, low, high)
        np.testing.assert_array_equal(m.applied_torque(np.full_like(phi, tau), phi), want)
        assert [float(m.applied_torque(tau, float(p))) for p in phi] == list(want)
    friction = MotorModel(viscous_friction=0.01, stall_torque=ts, no_load_speed=w0)
    tau_s, phi_s = ca.SX.sym("tau"), ca.SX.sym("phi")
    f = ca.Function("f", [tau_s, phi_s], [friction.applied_torque(tau_s, phi_s, 2.0)])
    taus = np.linspace(-0.5, 0.5, 11)
    for p in phi:
        num = friction.applied_torque(taus, p, 2.0)
        np.testing.assert_allclose(num, np.clip(taus, *m.torque_limits(p)) - 0.005 * p, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(np.array(f(taus, p)).ravel(), num)


def test_motor_none_is_bit_identical():
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.normal(size=(30, 3)), rng.uniform(-25, 25, size=(30, 2))])
    u = rng.uniform(-0.3, 0.3, size=(30, 2))
    for backend in ("native", "casadi"):
        plain = BatchIntegrator("dynamic", P, 0.1, backend=backend).step(x, u)
        none = BatchIntegrator("dynamic", P, 0.1, backend=backend, motor=None).step(x, u)
        assert plain.tobytes() == none.tobytes()
    assert discrete_step("dynamic", P, 0.1, motor=None).serialize() == discrete_step("dynamic", P, 0.1).serialize()
    counts = substeps_for_state("dynamic", x, u, P, 0.1)
    row = int(np.argmax(counts))
    ref = np.array(discrete_step("dynamic", P, 0.1, int(counts[row]))(x[row], u[row])).ravel()
    assert BatchIntegrator("dynamic", P, 0.1, backend="casadi", motor=None).step(x, u)[row].tobytes() == ref.tobytes()
    assert not np.array_equal(BatchIntegrator("dynamic", P, 0.1, motor=MOTOR).step(x, u), plain)


def test_native_and_casadi_agree_with_motor():
    rng = np.random.default_rng(5)
    # wheel speeds beyond ±2ω₀ (full braking), torques beyond the stall torque, several sub-step counts
    # (a short step: the VM builds one unrolled RK4 per sub-step count)
    speeds = np.array([[70.0, 68.0], [-66.0, 5.0], [45.0, 40.0], [-28.0, -31.0], [12.0, -9.0], [0.0, 0.5]])
    x = np.column_stack([rng.normal(size=(6, 3)), speeds])
    u = rng.uniform(-0.4, 0.4, size=(6, 2))
    dt = 0.02
    for params in (P, RobotParams(N_g=2.0)):
        native = BatchIntegrator("dynamic", params, dt, motor=MOTOR)
        vm = BatchIntegrator("dynamic", params, dt, motor=MOTOR, backend="casadi")
        assert native.is_native and not vm.is_native
        assert len(np.unique(substeps_for_state("dynamic", x, u, params, dt, MOTOR))) > 3
        a, b = native.step(x, u), vm.step(x, u)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
        assert not np.allclose(a, BatchIntegrator("dynamic", params, dt).step(x, u))


def test_motor_is_part_of_the_native_library_identity():
    a = _native_backend("dynamic", P, P.D, MOTOR)
    b = _native_backend("dynamic", P, P.D, MotorModel(2e-3, 0.3, 30.0 + 1e-9))
    c = _native_backend("dynamic", P, P.D, MotorModel(2e-3, 0.3, 30.0))
    none = _native_backend("dynamic", P, P.D)
    assert len({a.library, b.library, none.library}) == 3
    assert c is a  # equal models share the memoised build


def test_motor_rejects_bad_values():
    for kwargs, field in [({"viscous_friction": -1e-3}, "viscous_friction"),
                          ({"viscous_friction": float("nan")}, "viscous_friction"),
                          ({"viscous_friction": True}, "viscous_friction"),
                          ({"stall_torque": 0.0, "no_load_speed": 30.0}, "stall_torque"),
                          ({"stall_torque": 0.3, "no_load_speed": -1.0}, "no_load_speed"),
                          ({"stall_torque": 0.3, "no_load_speed": math.inf}, "no_load_speed"),
                          ({"stall_torque": "0.3", "no_load_speed": 30.0}, "stall_torque"),
                          ({"stall_torque": 0.3}, "no_load_speed"),
                          ({"no_load_speed": 30.0}, "stall_torque")]:
        with pytest.raises(ValueError, match=rf"MotorModel\.{field}"):
            MotorModel(**kwargs)
    with pytest.raises(ValueError, match="dynamic"):
        BatchIntegrator("kinematic", P, 0.1, motor=MOTOR)
    with pytest.raises(ValueError, match="dynamic"):
        discrete_step("kinematic", P, 0.1, motor=MOTOR)
    with pytest.raises(ValueError, match="MotorModel"):
        BatchIntegrator("dynamic", P, 0.1, motor={"viscous_friction": 1e-3})
    assert MotorModel(viscous_friction=1).viscous_friction == 1.0 and MotorModel().speed_bound == math.inf


def test_pickled_integrator_keeps_its_motor():
    rng = np.random.default_rng(9)
    x = np.column_stack([rng.normal(size=(4, 3)), rng.uniform(-20, 20, size=(4, 2))])
    u = rng.uniform(-0.3, 0.3, size=(4, 2))
    for backend in ("native", "casadi"):
        integ = BatchIntegrator("dynamic", P, 0.1, backend=backend, motor=MOTOR)
        copy = pickle.loads(pickle.dumps(integ))
        assert copy.motor == MOTOR and copy.is_native == integ.is_native
        assert copy.step(x, u).tobytes() == integ.step(x, u).tobytes()
    old = BatchIntegrator("dynamic", P, 0.1)  # a pickle from before the motor model has no "motor"
    state = old.__getstate__()
    del state["motor"]
    revived = BatchIntegrator.__new__(BatchIntegrator)
    revived.__setstate__(state)
    assert revived.motor is None and revived.step(x, u).tobytes() == old.step(x, u).tobytes()
