"""The formation layer's compiled SQP (controllers.compiled) against CasADi's sqpmethod object."""

from dataclasses import replace

import numpy as np
import pytest

import controllers.compiled as compiled_module
import controllers.dense_sqp as dense_module
import formation_env
from controllers.config import NMPCConfig
from controllers.formation import FormationProblem, LocalData
from controllers.nmpc import ConsensusNMPC
from controllers.solve import clear_shared
from controllers.tracking import TrackingProblem
from formation_env.rollout import run_episode

OBSTACLES = np.array([[3.0, 1.05, 0.1]])


def _closed_loop_data(scenario: str, robot: int, max_cycles: int | None = None, **options) -> list[LocalData]:
    """The LocalData robot ``robot`` solved for along a closed loop (corrected, sqp)."""
    sc = formation_env.make_scenario(scenario)
    ctl = ConsensusNMPC(sc, batched=False, **options)  # robot by robot: every solve goes through the spy
    seen: list[LocalData] = []
    problem = ctl.controllers[robot].formation
    solve = problem.solve

    def spy(data):
        seen.append(data)
        return solve(data)

    problem.solve = spy
    run_episode(formation_env.parallel_env(scenario=sc, max_cycles=max_cycles), ctl, seed=0)
    return seen, ctl.controllers[robot].formation


@pytest.mark.parametrize("scenario,max_cycles,options", [
    # the Gauss–Newton QPs are convex, so both loops must reach the same point; with the exact Hessian
    # (the kinematic default) a QP may be indefinite and the two may end at different local optima
    ("case3", None, {"hessian": "gauss-newton", "qp": "qrqp"}),
    pytest.param("case3", None, {"cbf": "horizon", "hessian": "gauss-newton", "qp": "qrqp"}, marks=pytest.mark.slow),
    ("case3", 60, {"profile": "seed", "solver": "sqp", "qp": "qrqp"}),
    pytest.param("case1.2", 40, {"prediction": "rk4", "qp": "qrqp"}, marks=pytest.mark.slow),
])
def test_compiled_sqp_gives_the_iterates_of_sqpmethod(scenario, max_cycles, options):
    """Fed the same local data, a compiled and a CasADi-object formation problem keep the same plans,
    warm starts and outcomes step after step (the generated SQP loop is CasADi's own; its second-order
    correction is coded apart from the object's, so iterates may differ in the last digits: both stop
    within the KKT tolerance 1e-8 of the same point)."""
    seen, used = _closed_loop_data(scenario, 0, max_cycles, **options)
    assert used.compiled
    obstacles = used.obstacles
    pair = [FormationProblem(used.config, obstacles, used.dt, used.stale, backend=b) for b in ("native", "casadi")]
    assert [p.compiled for p in pair] == [True, False]
    assert len(seen) >= 40
    rescued_apart = 0
    for k, data in enumerate(seen):
        a, b = (p.solve(data) for p in pair)
        assert (a.success, a.fallback) == (b.success, b.fallback)
        if a.success and not rescued_apart and np.abs(a.z - b.z).max() > 1e-3:
            # a knife edge (case 3: robot_0 meets the obstacle head-on): last-digit differences send
            # the two loops to different local optima of the non-convex DTCBF constraints, both
            # solved; from there on their warm starts differ. Both must have agreed until then.
            assert k >= 40, f"the loops parted at step {k}"
            break
        # the loops may part in the last digits and one of them stop just short of the tolerance:
        # the IPOPT rescue then finds the same point, to IPOPT's tolerance
        rescued_apart += a.rescued != b.rescued  # from then on their warm starts differ a little too
        tol = 1e-5 if rescued_apart else 1e-7
        np.testing.assert_allclose(a.z, b.z, rtol=0, atol=tol)
        np.testing.assert_allclose(a.velocity, b.velocity, rtol=0, atol=tol)
        if not rescued_apart:  # (an IPOPT rescue leaves interior-point multipliers behind)
            np.testing.assert_allclose(pair[0]._lam_g, pair[1]._lam_g, rtol=1e-6, atol=1e-6)
    assert rescued_apart <= 3


@pytest.mark.slow
@pytest.mark.parametrize("qp", ["dense", "qrqp"])
def test_compiled_tracking_sqp_gives_the_torques_of_sqpmethod(record_tracking_inputs, qp):
    """The tracking SQP is generated from the same NLP written in MX (one RK4 sub-step called 25
    times instead of 25 unrolled copies), as the dense SQP or as sqpmethod + qrqp: fed the same
    states and references along a closed loop of case 1.2, it gives the object's torques and outcomes."""
    sc, used, seen = record_tracking_inputs("case1.2", 150)
    assert used.compiled
    config = replace(used.config, solver=replace(used.config.solver, qp=qp))
    pair = [TrackingProblem(config, sc.robot, used.obstacles, sc.dt, sc.bounds.torque, backend=b)
            for b in ("native", "casadi")]
    assert [p.compiled for p in pair] == [True, False]
    assert type(pair[0]._bound.sqp).__name__ == ("DenseSQP" if qp == "dense" else "CompiledSQP")
    stalled = 0
    for args in seen:
        a, b = (p.solve(*args) for p in pair)
        assert (a.success, a.fallback) == (b.success, b.fallback)
        if a.rescued != b.rescued:
            # the object's step-size test stopped it just short of the tolerance (the generated loop
            # has no such test and converged), one of them stepped, through the braking manoeuvre's
            # prediction, to where the model overflows, or the two loops' second-order corrections
            # (coded apart) took one of them to its iteration limit: the IPOPT rescue then finds the
            # same point (checked below, to IPOPT's tolerance)
            status = b.status if b.rescued else a.status
            assert any(s in status for s in ("Search_Direction_Becomes_Too_Small", "Non_Finite_Result",
                                             "Not_Converged")), status
            stalled += 1
        # IPOPT's tolerance (1e-8) where one of them was rescued, else the same SQP to round-off
        np.testing.assert_allclose(a.torque, b.torque, rtol=0, atol=1e-7 if a.rescued != b.rescued else 1e-9)
        np.testing.assert_allclose(a.xi, b.xi, rtol=0, atol=1e-7)
    assert stalled <= 3
    # CVODES inside the NLP cannot be generated: the object is used
    cvodes = NMPCConfig.build("dynamic", prediction="cvodes")
    assert not TrackingProblem(cvodes, sc.robot, used.obstacles, sc.dt, sc.bounds.torque).compiled


@pytest.mark.parametrize("qp", ["dense", "qrqp"])
def test_compiled_sqp_reports_non_convergence_and_non_finite_results(qp):
    cfg = NMPCConfig.build("kinematic", rescue=False, solver_options={"max_iter": 0}, qp=qp)
    prob = FormationProblem(cfg, OBSTACLES, 0.05, stale_speed_term=False)
    assert prob.compiled
    data = LocalData(e=np.array([0.3, 0.0]), h=np.array([-2.0, 0.0]), g=2.0, position=np.array([2.0, 1.0]))
    sol = prob.solve(data)
    assert not sol.success and sol.fallback == "brake"
    assert sol.status.startswith("Not_Converged (primal infeasibility")
    np.testing.assert_array_equal(sol.velocity, np.zeros(2))
    # NaN in the data: the solve must not pass as converged (fmax-based norms skip NaN)
    prob = FormationProblem(NMPCConfig.build("kinematic", rescue=False, hessian="gauss-newton", qp=qp), OBSTACLES,
                            0.05, stale_speed_term=False)
    bad = data._replace(e=np.array([np.nan, 0.0]))
    sol = prob.solve(bad)
    assert not sol.success and sol.status == "Non_Finite_Result"
    assert prob.solve(data).success  # and the problem is still usable


def test_robots_share_one_library_and_keep_their_own_buffers():
    sc = formation_env.make_scenario("case3")
    ctl = ConsensusNMPC(sc)
    shared = {id(c.formation._bound.sqp) for c in ctl.controllers}
    assert len(shared) == 1  # generated and loaded once
    assert ConsensusNMPC(sc).controllers[0].formation._bound.sqp is ctl.controllers[0].formation._bound.sqp
    assert {c.formation._bound.name for c in ctl.controllers} == {"formation_0", "formation_1"}
    a, b = (c.formation for c in ctl.controllers)
    assert a._in["x0"].ctypes.data != b._in["x0"].ctypes.data


def test_without_a_compiler_the_sqpmethod_object_is_used(monkeypatch, caplog):
    def broken(*args, **kwargs):
        raise RuntimeError("no C compiler found (set CC)")

    monkeypatch.setattr(compiled_module, "compile_library", broken)
    monkeypatch.setattr(dense_module, "compile_library", broken)
    clear_shared()  # problems built by earlier tests are memoised
    try:
        prob = FormationProblem(NMPCConfig.build("kinematic"), OBSTACLES, 0.05, stale_speed_term=False)
    finally:
        clear_shared()  # do not leave the failure memoised for later tests
    assert not prob.compiled
    assert "could not compile the SQP solver" in caplog.text
    data = LocalData(e=np.array([0.3, 0.0]), h=np.array([-2.0, 0.0]), g=2.0, position=np.array([2.0, 1.0]))
    assert prob.solve(data).success


def test_casadi_backend_uses_no_compiled_code():
    sc = formation_env.make_scenario("case3")
    ctl = ConsensusNMPC(sc, backend="casadi")
    assert not any(c.formation.compiled for c in ctl.controllers)
    dyn = ConsensusNMPC("case1.1", backend="casadi")
    assert not any(c.tracking.compiled or c.formation.compiled for c in dyn.controllers)
    assert not any(c.virtual._integrator.is_native for c in ctl.controllers)


@pytest.mark.parametrize("solver", ["sqp", pytest.param("ipopt", marks=pytest.mark.slow)])
def test_controllers_in_threads_do_not_share_the_solver_scratch(solver):
    """Two teams solving at once in two threads get what each gets alone (the compiled library's
    static SQP scratch is used under the GIL; IPOPT keeps its state per solver)."""
    from concurrent.futures import ThreadPoolExecutor

    sc = formation_env.make_scenario("case3")

    def episode(seed_offset: float) -> np.ndarray:
        start = np.array(sc.initial_poses, dtype=float)
        start[:, 1] += seed_offset
        scn = sc.with_(initial_poses=start.tolist())
        return run_episode(formation_env.parallel_env(scenario=scn), ConsensusNMPC(scn, solver=solver), seed=0).poses

    offsets = (0.0, 0.03)
    alone = [episode(o) for o in offsets]
    with ThreadPoolExecutor(max_workers=2) as pool:
        together = list(pool.map(episode, offsets))
    for a, b in zip(alone, together):
        np.testing.assert_array_equal(a, b)


def test_teams_can_be_built_in_threads_at_once():
    """CasADi's symbolic layer is not thread-safe and its bindings release the GIL: without
    ``wmr_infra.casadi_lock`` two threads building controllers at once crashed the interpreter
    in about one run in three of this size."""
    import threading

    sc = formation_env.make_scenario("case3")
    ConsensusNMPC(sc)  # compiled code built and loaded once
    barrier = threading.Barrier(2)
    built: list[int] = []

    def build() -> None:
        barrier.wait()
        for _ in range(40):
            built.append(len(ConsensusNMPC(sc).controllers))

    threads = [threading.Thread(target=build) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert built == [sc.n] * 80
