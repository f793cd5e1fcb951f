"""The robot model: parameters, the single definition of the dynamics, and the integrator."""

import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from formation_env.dynamics import (
    MAX_SUBSTEPS,
    BatchIntegrator,
    body_velocity,
    continuous_dynamics,
    discrete_step,
    dynamic_rates,
    kinematic_rates,
    setpoint_torques,
    substeps_for,
    substeps_for_state,
)
from formation_env.leader import LeaderProfile, broadcast_velocity, leader_trajectory
from formation_env.motor import MotorModel
from formation_env.params import RobotParams

P = RobotParams()


def test_table1_derived_quantities():
    assert P.m == pytest.approx(4.5)
    assert P.J == pytest.approx(0.0571884, abs=1e-7)
    assert P.r_over_2b == pytest.approx(0.2)
    assert P.c_bar == pytest.approx(0.00495)
    np.testing.assert_allclose(P.M_bar, [[0.0072780, -0.0016530], [-0.0016530, 0.0072780]], atol=5e-8)


def test_params_reject_bad_values():
    with pytest.raises(ValueError, match="RobotParams.b"):
        RobotParams(b=-1.0)
    with pytest.raises(ValueError, match="RobotParams.D"):
        RobotParams(D=float("nan"))


def _textbook_rhs(x, u, p=P):
    """Eq. 31 and Eq. 35 written with explicit matrices (an independent transcription)."""
    _, _, th, wr, wl = x
    k = p.r_over_2b
    S = k * np.array([[p.b * math.cos(th) - p.D * math.sin(th), p.b * math.cos(th) + p.D * math.sin(th)],
                      [p.b * math.sin(th) + p.D * math.cos(th), p.b * math.sin(th) - p.D * math.cos(th)],
                      [1.0, -1.0]])
    phi = np.array([wr, wl])
    omega = k * (wr - wl)
    S_w = omega * np.array([[0.0, -1.0], [1.0, 0.0]])
    C_phi = 2 * p.m * p.b * p.D * k**2 * S_w.T @ phi
    phidot = np.linalg.solve(p.M_bar, np.asarray(u) - C_phi)
    return np.concatenate([S @ phi, phidot])


def _random_states(rng, count, v_max=1.0, w_max=2.0):
    for _ in range(count):
        v, w = rng.uniform(-v_max, v_max), rng.uniform(-w_max, w_max)
        wr, wl = (v + P.b * w) / P.r, (v - P.b * w) / P.r
        x = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi), wr, wl])
        yield x, rng.uniform(-0.25, 0.25, 2)


def test_symbolic_and_numeric_dynamics_agree_with_textbook_form():
    f = continuous_dynamics("dynamic", P)
    rng = np.random.default_rng(1)
    for x, u in _random_states(rng, 50):
        sym = np.asarray(f(x, u)).ravel()
        num = np.array(dynamic_rates(math.cos(x[2]), math.sin(x[2]), x[3], x[4], u[0], u[1], P))
        ref = _textbook_rhs(x, u)
        np.testing.assert_allclose(sym, ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(num, ref, rtol=0, atol=1e-10)


def test_kinematic_symbolic_matches_eq28():
    f = continuous_dynamics("kinematic", P)
    rng = np.random.default_rng(2)
    for _ in range(20):
        x = rng.uniform(-3, 3, 3)
        u = rng.uniform(-2, 2, 2)
        R = np.array([[math.cos(x[2]), -P.D * math.sin(x[2])], [math.sin(x[2]), P.D * math.cos(x[2])], [0, 1]])
        np.testing.assert_allclose(np.asarray(f(x, u)).ravel(), R @ u, atol=1e-12)


@pytest.mark.parametrize("dt, v_max, w_max, count", [(0.1, 1, 2, 40), (0.05, 1, 2, 40), (0.1, 5, 10, 12),
                                                      (0.1, 10, 20, 8), (0.05, 10, 20, 8)])
def test_dynamic_one_step_error_below_1e8(dt, v_max, w_max, count):
    f = continuous_dynamics("dynamic", P)
    integ = BatchIntegrator("dynamic", P, dt)
    rng = np.random.default_rng(3)
    worst = 0.0
    for x, u in _random_states(rng, count, v_max, w_max):
        ref = solve_ivp(lambda t, z: np.asarray(f(z, u)).ravel(), (0, dt), x, method="DOP853",
                        rtol=1e-12, atol=1e-12).y[:, -1]
        worst = max(worst, np.abs(integ.step(x[None], u[None])[0] - ref).max())
    assert worst < 1e-8


def test_kinematic_step_matches_closed_form():
    """Constant (v, ω): the axle point moves on a circle; point C is D ahead of it."""
    dt = 0.1
    integ = BatchIntegrator("kinematic", P, dt)
    rng = np.random.default_rng(4)
    for _ in range(30):
        x = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-3, 3)])
        v, w = rng.uniform(-2, 2), rng.uniform(-2 * math.pi, 2 * math.pi)
        th1 = x[2] + w * dt
        ax, ay = x[0] - P.D * math.cos(x[2]), x[1] - P.D * math.sin(x[2])
        ax += v / w * (math.sin(th1) - math.sin(x[2]))
        ay -= v / w * (math.cos(th1) - math.cos(x[2]))
        exact = np.array([ax + P.D * math.cos(th1), ay + P.D * math.sin(th1), th1])
        np.testing.assert_allclose(integ.step(x[None], np.array([[v, w]]))[0], exact, atol=1e-9)


@pytest.mark.parametrize("backend", ["native", "casadi"])
def test_kinematic_closed_form_agrees_with_rk4_of_the_rates(backend):
    # the simulator's closed form against RK4 of Eq. 28 (the controllers' model) with fine sub-steps,
    # including straight motion (ω = 0, the series branch of sinc), near it and fast turns; in place too
    rng = np.random.default_rng(12)
    x = np.column_stack([rng.uniform(-3, 3, 40), rng.uniform(-3, 3, 40), rng.uniform(-4, 4, 40)])
    u = np.column_stack([rng.uniform(-3, 3, 40), rng.uniform(-15, 15, 40)])
    u[:4, 1] = [0.0, 1e-7, -2e-3, 1.5e-3]
    integ = BatchIntegrator("kinematic", P, 0.1, backend=backend)
    assert integ.is_native == (backend == "native")
    out = integ.step(x, u)
    F = discrete_step("kinematic", P, 0.1, 400)
    for i in range(len(x)):
        np.testing.assert_allclose(out[i], np.asarray(F(x[i], u[i])).ravel(), rtol=0, atol=1e-11)
    state = x.copy()
    integ.bind(state, u.copy(), state)()
    np.testing.assert_allclose(state, out, rtol=0, atol=1e-15)
    np.testing.assert_allclose(BatchIntegrator("kinematic", P, 0.1, backend="casadi").step(x, u),
                               BatchIntegrator("kinematic", P, 0.1).step(x, u), rtol=0, atol=1e-13)
    # the model's range is the RK4 step's: a yaw rate that would need too many sub-steps is refused
    wild = np.array([[1e7, 3e6]])
    assert substeps_for_state("kinematic", x[:1], wild, P, 0.1)[0] > MAX_SUBSTEPS
    with pytest.raises(FloatingPointError, match="left the model's range"):
        integ.step(x[:1], wild)


@pytest.mark.slow
def test_native_and_casadi_vm_agree():
    rng = np.random.default_rng(5)
    x = np.array([s for s, _ in _random_states(rng, 7)] + [s for s, _ in _random_states(rng, 3, 6.0, 12.0)])
    u = rng.uniform(-0.25, 0.25, (10, 2))
    counts = substeps_for_state("dynamic", x, u, P, 0.1)
    assert counts[:7].max() == 25 and counts[7:].min() > 25  # both the base and the adaptive regime
    native = BatchIntegrator("dynamic", P, 0.1, backend="native")
    vm = BatchIntegrator("dynamic", P, 0.1, backend="casadi")
    assert native.is_native and not vm.is_native
    np.testing.assert_allclose(native.step(x, u), vm.step(x, u), rtol=0, atol=1e-12)
    F = discrete_step("dynamic", P, 0.1)
    np.testing.assert_allclose(native.step(x, u)[3], np.asarray(F(x[3], u[3])).ravel(), atol=1e-12)
    F9 = discrete_step("dynamic", P, 0.1, int(counts[9]))
    np.testing.assert_allclose(native.step(x, u)[9], np.asarray(F9(x[9], u[9])).ravel(), atol=1e-11)


def test_nonholonomic_constraint_along_trajectory():
    """The simulated trajectory matches one integrated in axle-point coordinates, where Eq. 24 holds by
    construction (ẋ_A sinθ − ẏ_A cosθ = 0), and the model's velocities satisfy Eq. 24 along it."""
    k, p = P.r_over_2b, P
    lam_v = 1.0 / (p.r * p.m)  # v̇ = (τ_r + τ_l)/(r m) + D ω²  (Eq. 35 in (v, ω) coordinates)
    inertia = p.J + p.m * p.D**2  # ω̇ = ((τ_r − τ_l) b/r − m D v ω)/(J + m D²)

    def axle_rhs(_t, z, tau):
        xa, ya, th, v, w = z
        return [v * math.cos(th), v * math.sin(th), w, lam_v * (tau[0] + tau[1]) + p.D * w * w,
                ((tau[0] - tau[1]) * p.b / p.r - p.m * p.D * v * w) / inertia]

    integ = BatchIntegrator("dynamic", P, 0.1)
    f = continuous_dynamics("dynamic", P)
    rng = np.random.default_rng(6)
    x = np.array([[0.0, 0.0, 0.3, 0.0, 0.0]])
    za = np.array([-p.D * math.cos(0.3), -p.D * math.sin(0.3), 0.3, 0.0, 0.0])
    worst_track, worst_eq24 = 0.0, 0.0
    for _ in range(100):
        u = rng.uniform(-0.25, 0.25, 2)
        x = integ.step(x, u[None])
        za = solve_ivp(axle_rhs, (0, 0.1), za, args=(u,), method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
        c_point = za[:2] + p.D * np.array([math.cos(za[2]), math.sin(za[2])])
        wheels = [(za[3] + p.b * za[4]) / p.r, (za[3] - p.b * za[4]) / p.r]
        worst_track = max(worst_track, np.abs(x[0] - [*c_point, za[2], *wheels]).max())
        xd = np.asarray(f(x[0], u)).ravel()
        th = x[0, 2]
        worst_eq24 = max(worst_eq24, abs(xd[0] * math.sin(th) - xd[1] * math.cos(th) + P.D * xd[2]))
    assert worst_track < 1e-7  # 100 steps: one-step errors < 1e-9 accumulate
    assert worst_eq24 < 1e-9
    assert np.abs(x[0, 3:]).max() > 1.0 and k > 0  # the robot really moved


def test_zero_torque_from_rest_stays_at_rest():
    integ = BatchIntegrator("dynamic", P, 0.1)
    x0 = np.array([[1.0, -2.0, 0.7, 0.0, 0.0], [0.0, 0.0, -3.0, 0.0, 0.0]])
    x = x0
    for _ in range(100):
        x = integ.step(x, np.zeros((2, 2)))
    np.testing.assert_array_equal(x, x0)


def test_setpoint_torques_take_the_robot_to_its_velocity_set_point_in_a_step():
    integ = BatchIntegrator("dynamic", P, 0.1)
    rng = np.random.default_rng(3)
    v, w = rng.uniform(-0.5, 0.5, 6), rng.uniform(-1.0, 1.0, 6)
    v_d, w_d = v + rng.uniform(-0.05, 0.05, 6), w + rng.uniform(-0.2, 0.2, 6)  # reachable within the bound
    x = np.zeros((6, 5))
    x[:, 2] = rng.uniform(-np.pi, np.pi, 6)
    x[:, 3], x[:, 4] = (v + P.b * w) / P.r, (v - P.b * w) / P.r
    tau = setpoint_torques(v, w, v_d, w_d, P, 0.1, 0.25)
    assert np.abs(tau).max() < 0.25
    v1, w1 = body_velocity(*integ.step(x, tau)[:, 3:].T, P)
    np.testing.assert_allclose(v1, v_d, atol=2e-3)  # exact at the step's start; the Coriolis term drifts
    np.testing.assert_allclose(w1, w_d, atol=2e-2)
    far = setpoint_torques(v, w, v + 5.0, w, P, 0.1, 0.25)  # out of reach: both wheels at the bound
    np.testing.assert_allclose(far, 0.25)


def test_free_motion_conserves_kinetic_energy():
    """C̄ is skew-symmetric (gyroscopic): with zero torque ½ΦᵀM̄Φ is constant."""
    integ = BatchIntegrator("dynamic", P, 0.1)
    x = np.array([[0.0, 0.0, 0.0, 12.0, 4.0]])
    energy = lambda z: 0.5 * z[0, 3:] @ P.M_bar @ z[0, 3:]  # noqa: E731
    e0 = energy(x)
    for _ in range(200):
        x = integ.step(x, np.zeros((1, 2)))
    assert energy(x) == pytest.approx(e0, rel=1e-9)
    assert not np.allclose(x[0, 3:], [12.0, 4.0])  # the wheel speeds did exchange energy


def test_substeps_rule():
    assert substeps_for(0.1) == 25
    assert substeps_for(0.05) == 13
    assert substeps_for(1e-4) == 1


def test_batch_integrator_validates_shapes():
    integ = BatchIntegrator("kinematic", P, 0.05)
    with pytest.raises(ValueError, match="expected x of shape"):
        integ.step(np.zeros((2, 5)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="plant must be one of"):
        BatchIntegrator("hover", P, 0.1)


def test_curved_leader_matches_reference_checkpoints():
    prof = LeaderProfile(start=(1.5, 1.2, 0.0), speed=0.25, amplitude=0.1, frequency=0.05)
    poses, commands = leader_trajectory(prof, 0.1, 399)
    np.testing.assert_allclose(poses[99], [3.95787, 1.42180, 0.2377], atol=6e-5)
    np.testing.assert_allclose(poses[399], [4.6816, 6.7796, 2.8186], atol=6e-5)
    vel = broadcast_velocity(poses, commands, prof)
    np.testing.assert_allclose(vel[0], [0.25, 0.0, 0.0])
    th, w = poses[5, 2], commands[4, 1]
    np.testing.assert_allclose(vel[5], [0.25 * math.cos(th) - 0.11 * w * math.sin(th),
                                        0.25 * math.sin(th) + 0.11 * w * math.cos(th), w])


def test_rates_are_symbolic_and_numeric():
    c, s = ca.SX.sym("c"), ca.SX.sym("s")
    out = kinematic_rates(c, s, 1.0, 0.5, 0.11)
    assert all(isinstance(o, ca.SX) for o in out[:2])
    arr = kinematic_rates(np.ones(4), np.zeros(4), np.ones(4), np.zeros(4), 0.11)
    assert arr[0].shape == (4,)


def test_threaded_batches_match_single_thread():
    rng = np.random.default_rng(8)
    x = np.array([s for s, _ in _random_states(rng, 600)])
    u = rng.uniform(-0.25, 0.25, (600, 2))
    one = BatchIntegrator("dynamic", P, 0.1, threads=1).step(x, u)
    two = BatchIntegrator("dynamic", P, 0.1, threads=2).step(x, u)
    auto = BatchIntegrator("dynamic", P, 0.1).step(x, u)
    np.testing.assert_array_equal(one, two)
    np.testing.assert_array_equal(one, auto)
    with pytest.raises(ValueError, match="threads"):
        BatchIntegrator("dynamic", P, 0.1, threads=0)


@pytest.mark.parametrize("motor", [None, MotorModel()])
def test_lanes_give_every_robot_its_own_bits(motor):
    """The compiled dynamic plant steps robots in lanes (groups sorted by sub-step count): each robot's
    next state is bit for bit the one it gets stepped alone, whatever its neighbours' speeds, on one
    thread and on two, and a robot out of range still fails the whole step."""
    rng = np.random.default_rng(11)
    slow = [s for s, _ in _random_states(rng, 21)]
    fast = [s for s, _ in _random_states(rng, 16, 6.0, 15.0)]
    spinning = np.array([[0.0, 0.0, 0.0, 200.0, -200.0]])  # ≈ 2000 sub-steps: counts far apart (no counting sort)
    x = np.vstack([np.array(slow + fast)[rng.permutation(37)], spinning])  # 38 robots: no whole number of lanes
    u = rng.uniform(-0.25, 0.25, (38, 2))
    counts = substeps_for_state("dynamic", x, u, P, 0.1, motor)
    assert len(np.unique(counts)) > 4 and counts.max() - counts.min() > 4 * len(x) + 64
    integ = BatchIntegrator("dynamic", P, 0.1, motor=motor, threads=1)
    assert integ._f.lanes > 1
    alone = np.vstack([integ.step(x[i:i + 1], u[i:i + 1]) for i in range(len(x))])
    np.testing.assert_array_equal(integ.step(x, u), alone)
    big = np.repeat(x, 10, axis=0)  # beyond one thread's block
    two = BatchIntegrator("dynamic", P, 0.1, motor=motor, threads=2)
    np.testing.assert_array_equal(two.step(big, np.repeat(u, 10, axis=0)), np.repeat(alone, 10, axis=0))
    wild = x.copy()
    wild[5, 3:] = [5e4, -5e4]
    np.testing.assert_array_equal(integ.step(x[:37], u[:37]), alone[:37])  # counts close: a counting sort
    instant = BatchIntegrator("dynamic", P, 1e-13, motor=motor)  # no sub-step: the slow robots unchanged
    moved = instant.step(x, u)
    np.testing.assert_array_equal(moved[:37], x[:37])
    np.testing.assert_array_equal(moved, np.vstack([instant.step(x[i:i + 1], u[i:i + 1]) for i in range(len(x))]))
    with pytest.raises(FloatingPointError, match="left the model's range"):
        integ.step(wild, u)


def test_without_lane_code_the_robots_step_one_at_a_time_with_the_same_bits(monkeypatch):
    """Where the lane rewrite does not apply (or the compiler lacks vector types), the scalar library
    steps the same numbers, on one thread and on two."""
    import formation_env.dynamics as dynamics

    rng = np.random.default_rng(12)
    x = np.array([s for s, _ in _random_states(rng, 300, 4.0, 10.0)])
    u = rng.uniform(-0.25, 0.25, (300, 2))
    want = BatchIntegrator("dynamic", P, 0.1, threads=1).step(x, u)

    def refuse(*args, **kwargs):
        raise ValueError("no lane code")

    monkeypatch.setattr(dynamics, "lane_function", refuse)
    dynamics._native_backend.cache_clear()
    try:
        for threads in (1, 2):
            scalar = BatchIntegrator("dynamic", P, 0.1, threads=threads)
            assert scalar.is_native and scalar._f.lanes == 1
            np.testing.assert_array_equal(scalar.step(x, u), want)
    finally:
        dynamics._native_backend.cache_clear()  # (the lane library again for the tests after)


def test_out_of_range_speeds_raise_clearly():
    integ = BatchIntegrator("dynamic", P, 0.1)
    x = np.array([[0.0, 0.0, 0.0, 5e4, -5e4]])
    assert substeps_for_state("dynamic", x, np.zeros((1, 2)), P, 0.1)[0] > MAX_SUBSTEPS
    with pytest.raises(FloatingPointError, match="left the model's range"):
        integ.step(x, np.zeros((1, 2)))
    with pytest.raises(FloatingPointError, match="left the model's range"):
        BatchIntegrator("dynamic", P, 0.1, backend="casadi").step(x, np.zeros((1, 2)))


def test_inverse_dynamics_inverts_the_model():
    from formation_env.dynamics import body_velocity, inverse_dynamics, wheel_speeds

    rng = np.random.default_rng(9)
    for x, u in _random_states(rng, 20, 2.0, 4.0):
        acc = np.asarray(continuous_dynamics("dynamic", P)(x, u)).ravel()[3:]
        np.testing.assert_allclose(inverse_dynamics(x[3], x[4], acc[0], acc[1], P), u, atol=1e-12)
    v, w = 0.7, -1.3
    np.testing.assert_allclose(body_velocity(*wheel_speeds(v, w, P), P), (v, w), atol=1e-12)


@pytest.mark.parametrize("backend", ["native", "casadi"])
def test_bound_step_matches_step_in_place_and_refuses_bad_buffers(backend):
    rng = np.random.default_rng(8)
    x = np.array([s for s, _ in _random_states(rng, 4)])
    u = rng.uniform(-0.25, 0.25, (4, 2))
    integ = BatchIntegrator("dynamic", P, 0.1, backend=backend)
    expected = integ.step(x, u)
    state, inputs = x.copy(), u.copy()
    step = integ.bind(state, inputs, state)  # in place: the buffer is read before it is written
    step()
    np.testing.assert_array_equal(state, expected)
    inputs[:] = 0.0
    step()  # the bound call reads the buffers' current values
    np.testing.assert_array_equal(state, integ.step(expected, np.zeros((4, 2))))
    fast = np.array([[0.0, 0.0, 0.0, 5e4, -5e4]])
    before = fast.copy()
    with pytest.raises(FloatingPointError, match="left the model's range"):
        integ.bind(fast, np.zeros((1, 2)), fast)()
    np.testing.assert_array_equal(fast, before)
    with pytest.raises(ValueError, match="u must be a C-contiguous float64 array of shape"):
        integ.bind(state, np.zeros((4, 3)), state)
    with pytest.raises(ValueError, match="x must be"):
        integ.bind(state.astype(np.float32), inputs, state)


def test_thread_defaults_are_one_unless_asked_and_never_exceed_the_cores(monkeypatch):
    from wmr_infra.native import available_cores, default_threads, resolve_threads

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert default_threads() == 1 and resolve_threads(None) == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "64,2")
    assert default_threads() == min(64, available_cores())
    monkeypatch.setenv("OMP_NUM_THREADS", "many")
    assert default_threads() == 1
    assert resolve_threads(10 ** 6) == available_cores() and resolve_threads(1) == 1


def test_the_command_line_tools_ask_for_passive_openmp_waits_unless_the_user_chose(monkeypatch):
    import os

    from wmr_infra.native import passive_openmp_waits

    for var in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT"):
        monkeypatch.delenv(var, raising=False)
    passive_openmp_waits()
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    passive_openmp_waits()
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"
    monkeypatch.delenv("OMP_WAIT_POLICY")
    monkeypatch.setenv("GOMP_SPINCOUNT", "1000")
    passive_openmp_waits()
    assert "OMP_WAIT_POLICY" not in os.environ
