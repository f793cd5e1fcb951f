"""The dense SQP (controllers.dense_sqp): its QPs and SQP loop on small NLPs with known solutions, and
the formation layer's solves against CasADi's sqpmethod along a closed loop."""

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
from test_nmpc_compiled import _closed_loop_data

from controllers.dense_sqp import DenseSQP
from controllers.formation import FormationProblem


def _bound(nlp, opts, **bounds):
    """A bound DenseSQP with its input and output buffers."""
    nx, ng = int(nlp["x"].numel()), int(nlp["g"].numel())
    sqp = DenseSQP(nlp, opts)
    inp = {"x0": np.zeros(nx), "p": np.zeros(int(nlp["p"].numel())), "lbx": np.full(nx, -np.inf),
           "ubx": np.full(nx, np.inf), "lbg": np.full(ng, -np.inf), "ubg": np.full(ng, np.inf),
           "lam_x0": np.zeros(nx), "lam_g0": np.zeros(ng)}
    for k, v in bounds.items():
        inp[k][:] = v
    out = {"x": np.zeros(nx), "g": np.zeros(ng), "lam_x": np.zeros(nx), "lam_g": np.zeros(ng)}
    return sqp.bind(inp, out), inp, out


def _qp(n_x: int, rows: np.ndarray):
    """min ½‖x − p‖² s.t. rows·x within bounds: the projection of p onto a polyhedron."""
    x, p = ca.SX.sym("x", n_x), ca.SX.sym("p", n_x)
    return {"x": x, "p": p, "f": 0.5 * ca.sumsqr(x - p), "g": ca.mtimes(ca.DM(rows), x)}


def test_projection_onto_a_box_and_a_halfspace_has_the_textbook_multipliers():
    # x ≥ 0 (rows), x_0 + x_1 ≤ 1, x_1 ≤ 0.25 as a variable bound; p = (2, 2)
    rows = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    solve, inp, out = _bound(_qp(2, rows), {"tol_pr": 1e-10, "tol_du": 1e-10},
                             lbg=[0.0, 0.0, -np.inf], ubg=[np.inf, np.inf, 1.0], ubx=[np.inf, 0.25])
    inp["p"][:] = (2.0, 2.0)
    solve.evaluate()
    np.testing.assert_allclose(out["x"], [0.75, 0.25], atol=1e-12)
    # stationarity: x − p + Jᵀλ_g + λ_x = 0 with λ > 0 at an upper bound (CasADi's convention)
    np.testing.assert_allclose(out["lam_g"], [0.0, 0.0, 1.25], atol=1e-12)
    np.testing.assert_allclose(out["lam_x"], [0.0, 0.5], atol=1e-12)
    assert solve.kkt[0] < 1e-10 and solve.kkt[1] < 1e-10
    # a lower bound active: negative multiplier
    inp["p"][:] = (-1.0, 0.1)
    solve.evaluate()
    np.testing.assert_allclose(out["x"], [0.0, 0.1], atol=1e-12)
    np.testing.assert_allclose(out["lam_g"], [-1.0, 0.0, 0.0], atol=1e-12)


def test_equalities_and_duplicate_rows_are_solved():
    """An equality (lbg = ubg) and the same constraint written twice (linearly dependent normals)."""
    rows = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, 0.0], [1.0, -1.0, 0.0]])
    solve, inp, out = _bound(_qp(3, rows), {"tol_pr": 1e-10, "tol_du": 1e-10},
                             lbg=[1.0, 0.5, 0.5], ubg=[1.0, np.inf, np.inf])
    inp["p"][:] = (0.0, 0.0, 3.0)
    solve.evaluate()
    x = ca.SX.sym("x", 3)
    ref = ca.qpsol("ref", "qrqp", {"x": x, "f": 0.5 * ca.sumsqr(x - ca.DM([0.0, 0.0, 3.0])),
                                   "g": ca.mtimes(ca.DM(rows), x)},
                   {"print_iter": False, "print_header": False, "print_info": False})
    r = ref(lbg=[1.0, 0.5, 0.5], ubg=[1.0, np.inf, np.inf])
    np.testing.assert_allclose(out["x"], np.asarray(r["x"]).ravel(), atol=1e-10)
    np.testing.assert_allclose(rows @ out["x"], [1.0, 0.5, 0.5], atol=1e-10)
    # the dual residual holds with whatever split of the multiplier between the two copies
    assert solve.kkt[1] < 1e-10


def test_an_infeasible_linearisation_stops_unconverged():
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    nlp = {"x": x, "p": p, "f": ca.sumsqr(x), "g": ca.vertcat(x[0] + x[1], x[0] + x[1])}
    solve, inp, out = _bound(nlp, {}, lbg=[1.0, -np.inf], ubg=[np.inf, 0.0])
    with pytest.raises(RuntimeError, match="Not_Converged"):
        solve.evaluate()
    assert np.isfinite(out["x"]).all()


def test_a_non_convex_nlp_converges_with_the_exact_hessian():
    """Rosenbrock inside a disc (the Hessian is indefinite away from the solution: the regularised
    Cholesky convexifies those steps) against IPOPT."""
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 1)
    nlp = {"x": x, "p": p, "f": (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2, "g": ca.sumsqr(x) - p}
    solve, inp, out = _bound(nlp, {"tol_pr": 1e-9, "tol_du": 1e-9, "max_iter": 200}, ubg=[0.0], x0=[-1.0, 0.5])
    inp["p"][:] = 1.5
    solve.evaluate()
    ref = ca.nlpsol("ref", "ipopt", nlp, {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False,
                                          "ipopt.tol": 1e-12})
    r = ref(x0=[-1.0, 0.5], p=1.5, ubg=0.0)
    np.testing.assert_allclose(out["x"], np.asarray(r["x"]).ravel(), atol=1e-6)
    np.testing.assert_allclose(out["lam_g"], np.asarray(r["lam_g"]).ravel(), atol=1e-5)


def test_max_iter_zero_only_checks_the_start():
    rows = np.array([[1.0, 1.0]])
    solve, inp, out = _bound(_qp(2, rows), {"max_iter": 0}, ubg=[1.0])
    inp["p"][:] = (0.2, 0.3)
    inp["x0"][:] = (0.2, 0.3)  # the solution, multipliers 0
    solve.evaluate()
    np.testing.assert_array_equal(out["x"], [0.2, 0.3])
    inp["x0"][:] = (0.0, 0.0)
    with pytest.raises(RuntimeError, match="dual infeasibility"):
        solve.evaluate()
    with pytest.raises(ValueError, match="max_iter"):
        DenseSQP(_qp(2, rows), {"max_iter": -1})


@pytest.mark.parametrize("scenario,max_cycles,options", [
    ("case3", None, {}),
    ("case3", None, {"hessian": "gauss-newton"}),
    pytest.param("case1.2", 60, {}, marks=pytest.mark.slow),
])
def test_dense_formation_solves_reach_the_points_of_sqpmethod(scenario, max_cycles, options):
    """Fed the same local data along a closed loop, the dense SQP and CasADi's sqpmethod + qrqp (built
    with the same options) agree on every solved step to 1e-6 until a knife edge (case 3: robot_0
    meets the obstacle head-on), where one of them may need the IPOPT rescue or pick another local
    optimum of the non-convex barrier constraints; from there their warm starts differ."""
    seen, used = _closed_loop_data(scenario, 0, max_cycles, qp="qrqp", **options)
    dense = replace(used.config, solver=replace(used.config.solver, qp="dense"))
    kw = dict(plant="kinematic" if used.exact_arc else "dynamic", nearby=used.R, unicycle_bounds=used.unicycle_bounds)
    pair = [FormationProblem(used.config, used.obstacles, used.dt, used.stale, **kw),
            FormationProblem(dense, used.obstacles, used.dt, used.stale, **kw)]
    assert pair[1].compiled and type(pair[1]._bound.sqp).__name__ == "DenseSQP"
    agreed = 0
    for data in seen:
        a, b = (p.solve(data) for p in pair)
        if a.rescued or b.rescued or not (a.success and b.success):
            break
        np.testing.assert_allclose(b.z, a.z, rtol=0, atol=1e-6)
        agreed += 1
    assert agreed >= 40


def test_an_equality_held_by_one_side_is_not_taken_for_infeasible():
    """An equality row of large norm (lbg = ubg): once one side is active, round-off on the other
    side must not end the QP as infeasible."""
    x, p = ca.SX.sym("x", 4), ca.SX.sym("p", 4 + 12)  # the target, then the rows (column-major)
    rows_of = ca.reshape(p[4:], 3, 4)
    nlp = {"x": x, "p": p, "f": 0.5 * ca.sumsqr(x - p[:4]), "g": ca.mtimes(rows_of, x)}
    solve, inp, out = _bound(nlp, {"tol_pr": 1e-6, "tol_du": 1e-6})
    rng = np.random.default_rng(3)
    for _ in range(3000):
        rows = rng.normal(size=(3, 4)) * 10.0 ** rng.uniform(0, 6, size=(3, 1))
        b = rows @ rng.normal(size=4)
        inp["p"][:4], inp["p"][4:] = rng.normal(size=4), rows.ravel(order="F")
        inp["lbg"][:], inp["ubg"][:] = b, b
        inp["x0"][:] = inp["lam_x0"][:] = inp["lam_g0"][:] = 0.0
        solve.evaluate()
        np.testing.assert_allclose(rows @ out["x"], b, rtol=0, atol=1e-9 * (1 + np.abs(rows).max()))


def test_a_non_finite_jacobian_stops_the_solve_cleanly():
    """√x at x = 0 has an infinite derivative: the solve stops unconverged, nothing written out of bounds."""
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    nlp = {"x": x, "p": p, "f": ca.sumsqr(x - 1.0), "g": ca.sqrt(x[0]) + x[1]}
    solve, inp, out = _bound(nlp, {}, lbg=[0.5], ubg=[1.0], lam_g0=[-1.0])
    with pytest.raises(RuntimeError, match="Not_Converged|Non_Finite"):
        solve.evaluate()
