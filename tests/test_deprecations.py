"""Former public names: each still works, warns ``DeprecationWarning`` at the caller's line, and gives
the same result as its new name; the new names warn nothing."""

import dataclasses
import logging
import pickle
import warnings

import numpy as np
import pytest
import torch
from test_scenario_io import MINIMAL  # a two-robot scenario file without a [leader] table

import formation_env
from formation_env import FormationEnv, LeaderProfile
from formation_env.dynamics import BatchIntegrator, check_backend, continuous_dynamics, discrete_step, kinematic_rates
from formation_env.leader import leader_trajectory
from formation_env.scenario_io import load_scenario, scenario_from_toml, scenario_to_toml


def _former(match: str):
    """``pytest.warns`` for one former name."""
    return pytest.warns(DeprecationWarning, match=match)


def _here(record) -> None:
    """The warning points at this file (the caller), not at the library."""
    assert [w.filename for w in record if issubclass(w.category, DeprecationWarning)] == [__file__]


# ------------------------------------------------------------------------------ solver "fast" → "sqp"
def test_solver_backend_is_method():
    """``SolverConfig.backend`` (the NLP method) is now ``method``: ``backend`` means compiled-or-not."""
    from controllers import SolverConfig

    with _former(r"SolverConfig\(backend=...\) is deprecated; use method=...") as rec:
        old = SolverConfig(backend="ipopt")
    _here(rec)
    assert old == SolverConfig(method="ipopt")
    with _former(r"SolverConfig\.backend is deprecated; use SolverConfig\.method"):
        assert old.backend == "ipopt"
    with pytest.raises(TypeError, match="both backend="):
        SolverConfig(backend="ipopt", method="sqp")


def test_problem_native_flag_is_backend():
    """The per-robot problems take ``backend="native" | "casadi"`` like the env; ``native=`` warns."""
    from controllers import NMPCConfig
    from controllers.formation import FormationProblem
    from controllers.tracking import TrackingProblem
    from formation_env.params import RobotParams

    cfg = NMPCConfig.build("dynamic", profile="corrected")
    with _former(r"FormationProblem\(native=...\) is deprecated; use backend=...") as rec:
        old = FormationProblem(cfg, np.zeros((0, 3)), 0.1, False, native=False)
    _here(rec)
    assert old.backend == "casadi" and not old.compiled and old.method == "sqp"
    with _former(r"TrackingProblem\(native=...\)"):
        old = TrackingProblem(cfg, RobotParams(), np.zeros((0, 3)), 0.1, 1.0, native=False)
    assert old.backend == "casadi" and not old.compiled
    with pytest.raises(ValueError, match="backend must be one of"):
        FormationProblem(cfg, np.zeros((0, 3)), 0.1, False, backend="fortran")


def test_solver_fast_is_sqp_in_the_config():
    from controllers import NMPCConfig, SolverConfig

    with _former(r"solver 'fast' is deprecated; use solver 'sqp'") as rec:
        old = SolverConfig("fast")
    _here(rec)
    assert old == SolverConfig("sqp") and old.method == "sqp"
    with _former("solver 'fast'") as rec:
        built = NMPCConfig.build("kinematic", solver="fast")
    _here(rec)
    assert built == NMPCConfig.build("kinematic", solver="sqp")
    assert built.solver.hessian == "exact-regularised"  # the sqp default on the kinematic plant


def test_solver_fast_is_sqp_in_the_controller():
    from controllers import ConsensusNMPC

    sc = formation_env.make_scenario("case3")
    with _former("solver 'fast'") as rec:
        old = ConsensusNMPC(sc, solver="fast")
    _here(rec)
    new = ConsensusNMPC(sc, solver="sqp")
    assert old.config == new.config
    obs, _ = formation_env.parallel_env(scenario=sc).reset(seed=0)
    a, b = old.act(obs), new.act(obs)
    for agent in a:
        np.testing.assert_array_equal(a[agent], b[agent])


def test_solver_fast_in_the_benchmarks():
    from benchmarks.policies import check_controller
    from benchmarks.reproduce import ReproduceConfig, _solver_name

    with _former("solver 'fast'") as rec:
        cfg = ReproduceConfig(profile="corrected", solver="fast", figures=False)
    _here(rec)
    assert cfg.solver_resolved == "sqp" and cfg == ReproduceConfig(profile="corrected", solver="sqp", figures=False)
    assert ReproduceConfig(profile="corrected").solver_resolved == "sqp"
    with _former("solver 'fast'"):
        check_controller("nmpc", {"solver": "fast"})
    with warnings.catch_warnings():  # documents written with the former name stay readable, silently
        warnings.simplefilter("error")
        assert _solver_name("fast") == "sqp" and _solver_name("ipopt") == "ipopt"


def test_cli_solver_fast_is_logged_and_read_as_sqp(caplog):
    from benchmarks.cli import _parser

    with caplog.at_level(logging.WARNING):
        args = _parser().parse_args(["reproduce", "--solver", "fast"])
    assert args.solver == "sqp"
    assert "--solver fast is deprecated; use --solver sqp" in caplog.text
    caplog.clear()
    assert _parser().parse_args(["reproduce", "--solver", "sqp"]).solver == "sqp" and not caplog.text
    with pytest.raises(SystemExit):
        _parser().parse_args(["reproduce", "--solver", "quick"])


# ------------------------------------------------------------------------------ offset → lookahead
def test_leader_profile_offset_is_lookahead():
    with _former(r"LeaderProfile\(offset=...\) is deprecated; use lookahead=...") as rec:
        old = LeaderProfile(speed=0.3, offset=0.2)
    _here(rec)
    new = LeaderProfile(speed=0.3, lookahead=0.2)
    assert old == new
    with _former(r"LeaderProfile.offset is deprecated; use LeaderProfile.lookahead") as rec:
        assert new.offset == 0.2
    _here(rec)
    with pytest.raises(TypeError, match="both offset= .* and lookahead="):
        LeaderProfile(offset=0.2, lookahead=0.2)
    assert [f.name for f in dataclasses.fields(LeaderProfile)][-1] == "lookahead"
    with pytest.raises(ValueError, match=r"leader\.lookahead must be a non-negative finite number, got -1\.0"):
        LeaderProfile(lookahead=-1.0)


def test_scenario_file_leader_offset_is_read_as_lookahead(tmp_path):
    new_path, old_path, both_path = tmp_path / "new.toml", tmp_path / "old.toml", tmp_path / "both.toml"
    new_path.write_text(MINIMAL + "[leader]\nspeed = 0.3\nlookahead = 0.2\n")
    old_path.write_text(MINIMAL + "[leader]\nspeed = 0.3\noffset = 0.2\n")
    both_path.write_text(MINIMAL + "[leader]\noffset = 0.2\nlookahead = 0.2\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        new = load_scenario(new_path)
    with _former(r"old\.toml: \[leader\] offset is deprecated; use \[leader\] lookahead") as rec:
        old = load_scenario(old_path)
    _here(rec)
    assert old == new and new.leader.lookahead == 0.2
    with _former(r"<string>: \[leader\] offset") as rec:
        assert scenario_from_toml(old_path.read_text()) == new
    _here(rec)
    with pytest.raises(ValueError, match=r"both\.toml: \[leader\] gives both offset .* and lookahead"):
        load_scenario(both_path)
    with _former("offset"), pytest.raises(ValueError, match=r"leader\.offset must be a number"):
        scenario_from_toml(MINIMAL + "[leader]\noffset = 'far'\n", "bad.toml")
    text = scenario_to_toml(new)  # new files are written with the new key
    leader = text.split("[leader]")[1].split("\n[")[0]
    assert "lookahead = 0.2" in leader and "offset" not in leader


def test_integrator_and_rates_take_lookahead_and_backend():
    p = formation_env.RobotParams()
    x, u = np.array([[0.1, 0.2, 0.3]]), np.array([[0.5, 0.4]])
    new = BatchIntegrator("kinematic", p, 0.1, lookahead=0.2, backend="casadi")
    with _former(r"BatchIntegrator\(offset=...\)") as rec:
        old = BatchIntegrator("kinematic", p, 0.1, offset=0.2)
    _here(rec)
    with _former(r"BatchIntegrator\(native=...\) is deprecated; use backend=...") as rec:
        vm = BatchIntegrator("kinematic", p, 0.1, lookahead=0.2, native=False)
    _here(rec)
    assert vm.backend == "casadi" and not vm.is_native and old.backend == "native"
    np.testing.assert_allclose(old.step(x, u), new.step(x, u), atol=1e-12)
    np.testing.assert_array_equal(vm.step(x, u), new.step(x, u))
    with _former("BatchIntegrator.offset"):
        assert old.offset == 0.2
    with _former("BatchIntegrator.native"):
        assert old.native is True and vm.native is False
    with pytest.raises(ValueError, match="backend must be one of"):
        BatchIntegrator("kinematic", p, 0.1, backend="fortran")
    with _former("the former native flag"):
        assert check_backend(False) == "casadi"
    restored = pickle.loads(pickle.dumps(new))
    np.testing.assert_array_equal(restored.step(x, u), new.step(x, u))

    with _former(r"kinematic_rates\(offset=...\)") as rec:
        rates = kinematic_rates(1.0, 0.0, 0.5, 0.4, offset=0.2)
    _here(rec)
    assert rates == kinematic_rates(1.0, 0.0, 0.5, 0.4, lookahead=0.2) == kinematic_rates(1.0, 0.0, 0.5, 0.4, 0.2)
    with _former(r"discrete_step\(offset=...\)") as rec:
        f_old = discrete_step("kinematic", p, 0.1, offset=0.2)
    _here(rec)
    f_new = discrete_step("kinematic", p, 0.1, lookahead=0.2)
    np.testing.assert_array_equal(np.asarray(f_old(x[0], u[0])), np.asarray(f_new(x[0], u[0])))
    with _former(r"continuous_dynamics\(offset=...\)"):
        c_old = continuous_dynamics("kinematic", p, offset=0.2)
    np.testing.assert_array_equal(np.asarray(c_old(x[0], u[0])),
                                  np.asarray(continuous_dynamics("kinematic", p, lookahead=0.2)(x[0], u[0])))
    with pytest.raises(TypeError, match="both offset="):
        kinematic_rates(1.0, 0.0, 0.5, 0.4, offset=0.2, lookahead=0.2)


def test_leader_trajectory_takes_backend():
    prof = LeaderProfile(speed=0.3, omega=0.1)
    new = leader_trajectory(prof, 0.1, 20, backend="casadi")
    with _former(r"leader_trajectory\(native=...\)") as rec:
        old = leader_trajectory(prof, 0.1, 20, native=False)
    _here(rec)
    for a, b in zip(old, new):
        np.testing.assert_array_equal(a, b)


def test_virtual_unicycle_lookahead_and_backend():
    from controllers.virtual import VIRTUAL_LOOKAHEAD, VirtualUnicycle

    with _former(r"VirtualUnicycle\(offset=...\)") as rec:
        old = VirtualUnicycle(0.1, offset=0.2)
    _here(rec)
    with _former(r"VirtualUnicycle\(native=...\)"):
        vm = VirtualUnicycle(0.1, lookahead=0.2, native=False)
    assert not vm._integrator.is_native
    new = VirtualUnicycle(0.1, lookahead=0.2, backend="casadi")
    for v in (old, vm, new):
        v.reset(np.array([0.0, 0.0, 0.5]))
        v.step(np.array([0.3, -0.1]))
    np.testing.assert_allclose(old.state, new.state, atol=1e-12)
    np.testing.assert_array_equal(vm.state, new.state)
    with _former("VirtualUnicycle.offset"):
        assert old.offset == 0.2 == new.lookahead
    with _former(r"controllers\.virtual\.VIRTUAL_OFFSET is deprecated; use VIRTUAL_LOOKAHEAD") as rec:
        from controllers.virtual import VIRTUAL_OFFSET
    _here(rec)
    assert VIRTUAL_OFFSET == VIRTUAL_LOOKAHEAD == 0.11
    import controllers.virtual

    with pytest.raises(AttributeError, match="VIRTUAL_SPEED"):
        controllers.virtual.VIRTUAL_SPEED


def test_nmpc_parts_take_lookahead():
    import casadi as ca

    from controllers import ConsensusNMPC
    from controllers.cbf import arc_positions
    from controllers.formation import cbf_residuals

    args = (np.array([0.0, 0.0]), np.array([0.3, 0.1]), np.array([[1.0, 0.0, 0.3]]), 0.1, 0.2, 5)
    with _former(r"cbf_residuals\(offset=...\)"):
        old = cbf_residuals(*args, heading=0.1, offset=0.2)
    np.testing.assert_array_equal(old, cbf_residuals(*args, heading=0.1, lookahead=0.2))
    with _former(r"arc_positions\(offset=...\)"):
        path = arc_positions(ca.DM([0.0, 0.0]), 0.1, ca.DM([0.3, 0.1]), offset=0.2, dt=0.1, substeps=3)
    new = arc_positions(ca.DM([0.0, 0.0]), 0.1, ca.DM([0.3, 0.1]), lookahead=0.2, dt=0.1, substeps=3)
    np.testing.assert_array_equal(np.hstack([np.asarray(p) for p in path]), np.hstack([np.asarray(p) for p in new]))
    formation = ConsensusNMPC("case3").controllers[0].formation
    with _former("FormationProblem.offset"):
        assert formation.offset == formation.lookahead == 0.11


# ------------------------------------------------------------------------------ env native → backend
def test_env_native_is_backend():
    sc = formation_env.make_scenario("case1.2")
    new = FormationEnv(sc, backend="casadi")
    with _former(r"FormationEnv\(native=...\) is deprecated; use backend='casadi'") as rec:
        old = FormationEnv(sc, native=False)
    _here(rec)
    assert old.config == new.config and old.config.backend == "casadi"
    assert not any(integrator.is_native for _, integrator in old._integrators)
    with _former(r"parallel_env\(native=...\) is deprecated; use backend='casadi'") as rec:
        assert formation_env.parallel_env(scenario=sc, native=False).config == new.config
    _here(rec)
    with _former(r"env\(native=...\)"):
        formation_env.env(scenario=sc, native=False)
    with _former("EnvConfig.native"):
        assert old.config.native is False
    with _former(r"EnvConfig\(native=...\) is deprecated; use backend=...") as rec:
        assert formation_env.EnvConfig(native=False) == formation_env.EnvConfig(backend="casadi")
    _here(rec)
    with pytest.raises(TypeError, match="both native="):
        FormationEnv(sc, native=True, backend="native")
    with pytest.raises(ValueError, match="backend must be one of"):
        FormationEnv(sc, backend="fast")
    actions = {a: np.array([0.1, -0.05]) for a in sc.agents}
    for env in (old, new):
        env.reset(seed=1)
    a, b = old.step(actions), new.step(actions)
    for agent in sc.agents:
        np.testing.assert_array_equal(a[0][agent], b[0][agent])


def test_nmpc_native_is_backend():
    from controllers import ConsensusNMPC

    sc = formation_env.make_scenario("case3")
    with _former(r"ConsensusNMPC\(native=...\) is deprecated; use backend=...") as rec:
        old = ConsensusNMPC(sc, native=False)
    _here(rec)
    new = ConsensusNMPC(sc, backend="casadi")
    for ctl in (old, new):
        assert not any(c.formation.compiled or c.virtual._integrator.is_native for c in ctl.controllers)
    obs, _ = formation_env.parallel_env(scenario=sc).reset(seed=0)
    a, b = old.act(obs), new.act(obs)
    for agent in a:
        np.testing.assert_array_equal(a[agent], b[agent])


# ------------------------------------------------------------------------------ DLPC tau → dt, offset → lookahead
def test_dlpc_model_functions_take_dt_and_lookahead():
    from baselines.dlpc import DLPCConfig
    from baselines.dlpc.kernel import SweepKernel
    from baselines.dlpc.learner import linearised_error_model, model_jacobians, model_step, riccati_solution

    x = torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64)
    u = torch.tensor([0.5, -0.2], dtype=torch.float64)
    with _former(r"model_step\(tau=...\) is deprecated; use dt=...") as rec:
        old = model_step(x, u, tau=0.05, lookahead=0.11)
    _here(rec)
    assert torch.equal(old, model_step(x, u, dt=0.05, lookahead=0.11))
    with _former(r"model_jacobians\(offset=...\)"):
        old = model_jacobians(x[None], u[None], 0.05, offset=0.11)
    for a, b in zip(old, model_jacobians(x[None], u[None], 0.05, 0.11)):
        assert torch.equal(a, b)
    with _former(r"linearised_error_model\(tau=\.\.\., offset=\.\.\.\)") as rec:
        A_old, B_old = linearised_error_model(tau=0.05, offset=0.11, degree=2.0, w=1.0, speed=1.0)
    A, B = linearised_error_model(0.05, 0.11, 2.0, 1.0, 1.0)
    np.testing.assert_array_equal(A_old, A)
    np.testing.assert_array_equal(B_old, B)
    cfg = DLPCConfig()
    with _former("tau"):
        P_old, K_old = riccati_solution(cfg, tau=0.05, offset=0.11, degree=2.0, w=1.0, speed=1.0)
    P, K = riccati_solution(cfg, dt=0.05, lookahead=0.11, degree=2.0, w=1.0, speed=1.0)
    np.testing.assert_array_equal(P_old, P)
    np.testing.assert_array_equal(K_old, K)
    umax = np.array([10.0, 6.0])
    with _former(r"SweepKernel\.parameters\(tau=\.\.\., offset=\.\.\., leader_offset=\.\.\.\) is deprecated; "
                 r"use dt=\.\.\., lookahead=\.\.\., leader_lookahead=\.\.\."):
        old = SweepKernel.parameters(cfg, tau=0.05, offset=0.11, leader_offset=0.12, umax=umax)
    np.testing.assert_array_equal(old, SweepKernel.parameters(cfg, 0.05, 0.11, 0.12, umax))


def test_dlpc_team_learner_dt_and_lookahead():
    from baselines.dlpc import DLPCConfig
    from baselines.dlpc.learner import TeamLearner

    args = (DLPCConfig(), np.zeros((1, 1), dtype=int), np.zeros((1, 1)), np.zeros((1, 1)), np.ones(1))
    tail = dict(umax=np.array([10.0, 6.0]), P=np.eye(4)[None], backend="torch")
    new = TeamLearner(*args, dt=0.1, lookahead=0.11, leader_lookahead=0.12, **tail)
    with _former(r"TeamLearner\(tau=\.\.\., offset=\.\.\., leader_offset=\.\.\.\)") as rec:
        old = TeamLearner(*args, tau=0.1, offset=0.11, leader_offset=0.12, **tail)
    _here(rec)
    assert (old.dt, old.lookahead, old.leader_lookahead) == (new.dt, new.lookahead, new.leader_lookahead) \
        == (0.1, 0.11, 0.12)
    with _former("TeamLearner.tau"):
        assert old.tau == 0.1
    with _former("TeamLearner.offset"):
        assert old.offset == 0.11
    with _former("TeamLearner.leader_offset"):
        assert old.leader_offset == 0.12


def test_shipped_dlpc_checkpoint_loads_without_warnings():
    from baselines.dlpc import PRETRAINED_CASE3, DLPCController, load_checkpoint

    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        doc = load_checkpoint(PRETRAINED_CASE3)
        policy = DLPCController("case3", weights=PRETRAINED_CASE3, online=False)
    assert "tau" not in doc["config"] and "dt" not in doc["config"]  # the step comes from the scenario
    assert policy.team.dt == policy.scenario.dt


# ------------------------------------------------------------------------------ the new names are silent
def test_new_names_warn_nothing():
    from baselines.dlpc import DLPCController
    from controllers import ConsensusNMPC
    from controllers.virtual import VirtualUnicycle
    from formation_env.rollout import run_episode

    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        sc = formation_env.make_scenario("case3")
        for backend in ("native", "casadi"):
            env = formation_env.parallel_env(scenario=sc, max_cycles=3, backend=backend)
            run_episode(env, ConsensusNMPC(sc, solver="sqp", backend=backend), seed=0)
            _, infos = env.reset(seed=0)
            assert len(infos["robot_0"]["table_error"]) == 2
        run_episode(formation_env.parallel_env(scenario=sc, max_cycles=3), DLPCController(sc), seed=0)
        VirtualUnicycle(0.1, lookahead=0.11, backend="native").step(np.array([0.1, 0.0]))
        assert scenario_from_toml(scenario_to_toml(sc)) == sc
        assert LeaderProfile(lookahead=0.2).lookahead == 0.2
