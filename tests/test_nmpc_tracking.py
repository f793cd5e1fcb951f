"""Tracking-layer building blocks: the IO-linearising map makes the auxiliary system a double integrator."""

import numpy as np
import pytest

from controllers.tracking import io_linearising_torque, output_jacobian, tracking_state
from formation_env.dynamics import continuous_dynamics, discrete_step
from formation_env.params import RobotParams


def test_output_jacobian_matches_the_model():
    p = RobotParams()
    f = continuous_dynamics("dynamic", p)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = np.concatenate([rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi, 1), rng.uniform(-10, 10, 2)])
        xdot = np.asarray(f(x, [0.0, 0.0])).ravel()
        np.testing.assert_allclose(output_jacobian(x[2], p) @ x[3:5], xdot[:2], atol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_io_linearisation_gives_a_double_integrator(seed):
    """ë of e(t) = R(θ(t))ᵀ(y_d(t) − y(t)) on the real (Lagrangian) model equals ξ, by central differences."""
    p = RobotParams()
    rng = np.random.default_rng(seed)
    x0 = np.concatenate([rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi, 1), rng.uniform(-8, 8, 2)])
    y0, yd0, ydd = rng.uniform(-1, 1, 2) + x0[:2], rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.3, 0.3, 2)
    xi = rng.uniform(-1, 1, 2)
    eta = tracking_state(x0, y0, yd0, p)
    tau = io_linearising_torque(x0, eta, ydd, xi, p)
    h = 1e-4
    fwd, bwd = discrete_step("dynamic", p, h, substeps=1), discrete_step("dynamic", p, -h, substeps=1)

    def e_at(x, t):
        c, s = np.cos(x[2]), np.sin(x[2])
        d = y0 + yd0 * t + 0.5 * ydd * t * t - x[:2]
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])

    xp = np.asarray(fwd(x0, tau)).ravel()
    xm = np.asarray(bwd(x0, tau)).ravel()
    e0, ep, em = e_at(x0, 0.0), e_at(xp, h), e_at(xm, -h)
    np.testing.assert_allclose(e0, eta[:2], atol=1e-12)
    np.testing.assert_allclose((ep - em) / (2 * h), eta[2:], atol=1e-6)
    np.testing.assert_allclose((ep - 2 * e0 + em) / h**2, xi, atol=1e-6)


def test_scalar_expression_matches_numpy_and_casadi():
    import casadi as ca

    from controllers.tracking import io_torque_expr

    p = RobotParams()
    rng = np.random.default_rng(7)
    xs, yd, xis = ca.SX.sym("x", 5), ca.SX.sym("yd", 2), ca.SX.sym("xi", 2)
    ydd_, ydd2 = ca.SX.sym("v", 2), ca.SX.sym("a", 2)
    sym = ca.Function("tau", [xs, yd, ydd_, ydd2, xis], [ca.vertcat(*io_torque_expr(
        [xs[i] for i in range(5)], [yd[0], yd[1]], [ydd_[0], ydd_[1]], [ydd2[0], ydd2[1]], [xis[0], xis[1]], p))])
    for _ in range(5):
        x = np.concatenate([rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi, 1), rng.uniform(-8, 8, 2)])
        y_d, v_d, a_d, xi = (rng.uniform(-1, 1, 2) for _ in range(4))
        ref = io_linearising_torque(x, tracking_state(x, y_d, v_d, p), a_d, xi, p)
        np.testing.assert_allclose(io_torque_expr(x, y_d, v_d, a_d, xi, p), ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(sym(x, y_d, v_d, a_d, xi)).ravel(), ref, rtol=1e-10, atol=1e-12)


def test_torque_map_stays_finite_where_the_reference_is_on_the_axle_line():
    import casadi as ca

    from controllers.tracking import io_torque_expr

    p = RobotParams()
    x = np.array([0.0, 0.0, 0.0, 4.0, 2.0])  # heading 0: the error below is exact, and det T = 0 exactly
    for lateral in (0.0, 0.4):  # y_d with body-frame error e = (−D, lateral)
        y_d = np.array([-p.D, lateral])
        args = (x, y_d, np.array([0.2, 0.1]), np.zeros(2), np.array([0.5, -0.3]), p)
        e = tracking_state(x, y_d, args[2], p)[:2]
        np.testing.assert_allclose(e, [-p.D, lateral], atol=1e-12)
        tau = np.array(io_torque_expr(*args))
        assert np.isfinite(tau).all()
        xs, ys = ca.SX.sym("x", 5), ca.SX.sym("y", 2)
        sym = ca.Function("tau", [xs, ys], [ca.vertcat(*io_torque_expr(
            [xs[i] for i in range(5)], [ys[0], ys[1]], *[list(a) for a in args[2:5]], p))])
        np.testing.assert_allclose(np.asarray(sym(x, y_d)).ravel(), tau, rtol=1e-12)
    # away from the line the guard changes nothing
    y_d = x[:2] + np.array([0.1, 0.05])
    ref = io_linearising_torque(x, tracking_state(x, y_d, np.zeros(2), p), np.zeros(2), np.ones(2), p)
    np.testing.assert_allclose(io_torque_expr(x, y_d, np.zeros(2), np.zeros(2), np.ones(2), p), ref, rtol=1e-10)


def test_cvodes_and_rk4_one_step_predictions_agree():
    """The tracking NLP's one-step plant map: CVODES (fidelity §1) against the simulator's RK4."""
    from controllers.tracking import one_step_prediction

    p = RobotParams()
    rk4, cvodes = one_step_prediction("rk4", p, 0.1), one_step_prediction("cvodes", p, 0.1)
    rng = np.random.default_rng(3)
    for _ in range(10):
        x = np.concatenate([rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi, 1), rng.uniform(-15, 15, 2)])
        u = rng.uniform(-0.25, 0.25, 2)
        a, b = np.asarray(rk4(x, u)).ravel(), np.asarray(cvodes(x, u)).ravel()
        np.testing.assert_allclose(b[:3], a[:3], atol=1e-6)  # pose [m, m, rad]
        np.testing.assert_allclose(b[3:], a[3:], atol=1e-5)  # wheel speeds [rad/s]
    with pytest.raises(ValueError, match="prediction"):
        one_step_prediction("euler", p, 0.1)


@pytest.mark.parametrize("solver", ["ipopt", "sqp"])
def test_cvodes_and_rk4_tracking_solves_agree_with_an_active_cbf(solver):
    """The CVODES ODE solve inside the NLP (IPOPT: exact Hessian with second-order sensitivities; sqp:
    first-order) gives the RK4 NLP's solution where the DTCBF binds."""
    from controllers.config import NMPCConfig
    from controllers.tracking import TrackingProblem

    obs = np.array([[1.0, 0.0, 0.3]])
    x = np.array([0.665, 0.02, 0.0, 8.0, 8.0])  # 0.035 m from the safe set's edge, driving at it at 0.4 m/s
    sols, lams = {}, {}
    for pred in ("rk4", "cvodes"):
        cfg = NMPCConfig.build("dynamic", "seed", solver, prediction=pred)
        assert cfg.tracking_prediction == pred
        tp = TrackingProblem(cfg, RobotParams(), obs, 0.1, 0.25)
        assert tp.prediction == pred
        sols[pred] = tp.solve(x, np.array([0.9, 0.02]), np.array([0.6, 0.0]), np.zeros(2))
        lams[pred] = tp._lam_g.copy()
        assert sols[pred].success, sols[pred].status
    assert np.abs(lams["rk4"][2:]).max() > 1.0  # a CBF condition is active
    np.testing.assert_allclose(sols["cvodes"].torque, sols["rk4"].torque, atol=1e-5)
    np.testing.assert_allclose(sols["cvodes"].xi, sols["rk4"].xi, atol=1e-4)
    assert abs(sols["cvodes"].gamma - sols["rk4"].gamma) < 1e-5


def test_condensed_cost_is_the_horizon_cost_minimised_over_the_later_inputs():
    """S and K of the condensed tracking NLP: at ξ¹…ξ^{N−1} = K[η⁰; ξ⁰] the horizon cost equals
    ½[η⁰; ξ⁰]ᵀS[η⁰; ξ⁰], its gradient in those inputs is zero, and moving them only costs more."""
    import casadi as ca

    from controllers.config import NMPCConfig
    from controllers.tracking import _condensation, _horizon_cost

    w, dt = NMPCConfig.build("dynamic").tracking, 0.1
    n = w.horizon
    reduced, gain = _condensation(w, dt)
    assert reduced.shape == (6, 6) and gain.shape == (2 * n - 2, 6)
    eta, xi = ca.SX.sym("eta", 4), ca.SX.sym("xi", 2, n)
    cost = _horizon_cost(w, dt, eta, xi)
    f = ca.Function("f", [eta, ca.vec(xi)], [cost, ca.gradient(cost, ca.vec(xi))])
    rng = np.random.default_rng(3)
    for _ in range(5):
        head = rng.normal(size=6)
        plan = np.r_[head[4:], gain @ head]
        value, grad = (np.asarray(v).ravel() for v in f(head[:4], plan))
        np.testing.assert_allclose(value, 0.5 * head @ reduced @ head, rtol=1e-12)
        np.testing.assert_allclose(grad[2:], 0.0, atol=1e-10)
        moved = plan + np.r_[0.0, 0.0, 0.1 * rng.normal(size=2 * n - 2)]
        assert float(f(head[:4], moved)[0]) > value[0]


@pytest.mark.slow
def test_condensed_and_full_tracking_nlps_agree_along_a_closed_loop(record_tracking_inputs):
    """The sqp back-end's condensed NLP in (ξ⁰, γ) and the full NLP in (Ξ, γ), fed the states and
    references of a closed loop of case 2.1 (robot_0 passes the obstacle, its DTCBF active), give the
    same torques and plans."""
    from controllers.tracking import TrackingProblem

    sc, used, seen = record_tracking_inputs("case2.1", 200)
    assert used.condensed and used.n_z == 3
    full = TrackingProblem(used.config, sc.robot, used.obstacles, sc.dt, sc.bounds.torque, condensed=False)
    cond = TrackingProblem(used.config, sc.robot, used.obstacles, sc.dt, sc.bounds.torque)
    assert not full.condensed and full.n_z == 2 * full.N + 1
    active = 0
    for args in seen:
        a, b = cond.solve(*args), full.solve(*args)
        assert a.success and b.success, (a.status, b.status)
        np.testing.assert_allclose(a.torque, b.torque, rtol=0, atol=1e-6)
        np.testing.assert_allclose(a.xi, b.xi, rtol=0, atol=1e-5)
        assert abs(a.gamma - b.gamma) < 1e-6
        active += bool(np.abs(cond._lam_g[2:]).max() > 1e-6)
    assert len(seen) == 200 and active >= 3
