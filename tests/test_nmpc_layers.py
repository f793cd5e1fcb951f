"""Consensus NMPC: configuration (CARE weights), channel, consensus terms, virtual layer, formation NLP."""

import math

import numpy as np
import pytest

import formation_env
from controllers.channel import Message, MessageChannel
from controllers.config import FormationWeights, NMPCConfig, SolverConfig, TrackingWeights
from controllers.formation import FormationProblem, LocalData, cbf_residuals, consensus_terms
from controllers.nmpc import RECENT_MESSAGES, ConsensusNMPC, status_category
from controllers.virtual import VirtualUnicycle
from formation_env.dynamics import kinematic_rates
from formation_env.rollout import run_episode


def test_formation_terminal_weight_from_care():
    np.testing.assert_allclose(FormationWeights.case12().P_e, 7.0711 * np.eye(2), atol=1e-4)
    np.testing.assert_allclose(FormationWeights.case3().P_e, np.diag([10.0, 4.4721]), atol=1e-4)
    w = FormationWeights(Q_e=[[4.0, 1.0], [1.0, 3.0]], R_e=2.0)
    p = w.P_e  # CARE of ė = z: P R⁻¹ P = Q
    np.testing.assert_allclose(p @ np.linalg.inv(np.array(w.R_e)) @ p, np.array(w.Q_e), atol=1e-10)


def test_tracking_terminal_weight_from_care():
    i2 = np.eye(2)
    expected = np.block([[7.76887 * i2, 3.53553 * i2], [3.53553 * i2, 5.49342 * i2]])
    np.testing.assert_allclose(TrackingWeights().P_c, expected, atol=1e-5)


def test_config_validation():
    with pytest.raises(TypeError, match="unknown option"):
        NMPCConfig.build("kinematic", bogus=1)
    with pytest.raises(TypeError, match="unknown"):
        ConsensusNMPC("case3", nonsense=True)
    with pytest.raises(ValueError, match=r"NMPCConfig\.profile must be one of .*, got 'faithful'"):
        NMPCConfig(profile="faithful")
    with pytest.raises(ValueError, match=r"SolverConfig\.method must be one of .*, got 'osqp'"):
        SolverConfig("osqp")
    with pytest.raises(ValueError, match="k = 0 only"):
        NMPCConfig(profile="seed", cbf="horizon")
    with pytest.raises(ValueError, match=r"FormationWeights\.gamma_hat must be a finite number in \[0, 1\), got 1\.0"):
        FormationWeights(gamma_hat=1.0)
    assert NMPCConfig.build("kinematic", profile="seed").uses_stale_speed_term("kinematic")
    assert not NMPCConfig.build("dynamic", profile="seed").uses_stale_speed_term("dynamic")
    assert not NMPCConfig.build("kinematic").uses_stale_speed_term("kinematic")
    with pytest.raises(ValueError, match="prediction.*'euler'"):
        NMPCConfig(prediction="euler")
    assert NMPCConfig.build("dynamic", profile="seed").tracking_prediction == "cvodes"
    assert NMPCConfig.build("dynamic").tracking_prediction == "rk4"
    assert NMPCConfig.build("dynamic", profile="seed", prediction="rk4").tracking_prediction == "rk4"
    assert NMPCConfig.build("dynamic", prediction="cvodes").tracking_prediction == "cvodes"


def test_unknown_plant_is_an_error():
    with pytest.raises(ValueError, match="plant"):
        ConsensusNMPC("case1.2", plant="hover")


def test_channel_delivers_only_in_neighbours_snapshot():
    a = np.array([[0, 1, 0, 1], [0, 0, 0, 0], [1, 1, 0, 0], [0, 0, 1, 0]], dtype=float)  # directed
    ch = MessageChannel(a)
    for step in range(3):
        for j in range(4):
            ch.post(Message.make(j, step, [j, step], [0, 0], [10 * j + step, 0]))
        ch.exchange()
        ch.post(Message.make(0, step + 1, [99, 99], [0, 0], [99, 99]))  # next step's: not visible yet
        for i in range(4):
            inbox = ch.inbox(i)
            assert sorted(inbox) == np.flatnonzero(a[i]).tolist()
            for j, m in inbox.items():
                assert m.sender == j and m.step == step and m.velocity == (10 * j + step, 0.0)
        ch._outbox.clear()
    with pytest.raises(ValueError, match="already posted"):
        ch.post(Message.make(1, 3, [0, 0], [0, 0], [0, 0]))
        ch.post(Message.make(1, 3, [0, 0], [0, 0], [0, 0]))


def test_closed_loop_messages_are_previous_step_broadcasts():
    sc = formation_env.make_scenario("case3")
    env = formation_env.parallel_env(scenario=sc, max_cycles=8)
    ctl = ConsensusNMPC(sc, profile="corrected", solver="sqp", record=True)
    obs, _ = env.reset(seed=0)
    for k in range(8):
        actions = ctl.act(obs)
        for i, c in enumerate(ctl.controllers):
            inbox = ctl.channel.inbox(i)
            assert sorted(inbox) == list(ctl.channel.in_neighbours(i)) == [1 - i]
            m = inbox[1 - i]
            other = ctl.controllers[1 - i]
            prev = sc.initial_broadcast_velocities[1 - i] if k == 0 else other.history[k - 1].velocity
            np.testing.assert_array_equal(m.velocity, prev)
            np.testing.assert_array_equal(m.position, obs[f"robot_{1 - i}"][:2].astype(float))
            assert m.step == k
        obs, *_ = env.step(actions)


def test_consensus_terms_match_env_error():
    sc = formation_env.make_scenario("case3")
    env = formation_env.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, *_ = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
    for i, a in enumerate(env.agents):
        o = obs[a].astype(float)
        j = 1 - i
        oj = obs[f"robot_{j}"].astype(float)
        data = consensus_terms(o[:2], o[6:8], [(1.0, oj[:2], oj[6:8], np.array([0.3, -0.2]))], 1.0,
                               o[:2] + o[12:14], o[16:18])
        np.testing.assert_allclose(data.e, o[8:10], atol=1e-5)
        np.testing.assert_allclose(data.h, -(np.array([0.3, -0.2]) + o[16:18]))
        assert data.g == 2.0


def test_virtual_unicycle_inverts_the_kinematic_model():
    vu = VirtualUnicycle(0.05)
    vu.reset(np.array([0.3, -0.2, 0.7]))
    for vel in ([1.0, 0.0], [0.2, -0.5], [-0.3, 0.4]):
        u = vu.commands(np.array(vel))
        c, s = math.cos(vu.state[2]), math.sin(vu.state[2])
        xd, yd, _ = kinematic_rates(c, s, u[0], u[1], 0.11)
        np.testing.assert_allclose([xd, yd], vel, atol=1e-12)
        vu.step(np.array(vel))


@pytest.mark.parametrize("backend", ["ipopt"])
def test_seed_first_step_trap_is_solved(backend):
    # b_i = 0 with neighbours at rest and a zero guess: the speed norm is 0/0 at the guess (fidelity §4)
    cfg = NMPCConfig.build("dynamic", profile="seed", solver=backend)
    prob = FormationProblem(cfg, np.array([[10.0, 10.0, 0.3]]), 0.1, stale_speed_term=False)
    data = LocalData(e=np.array([0.7, -1.2]), h=np.zeros(2), g=2.0, position=np.zeros(2))
    sol = prob.solve(data)
    assert sol.success and np.isfinite(sol.z).all()
    assert np.linalg.norm(sol.z[0]) > 1e-3  # the true optimum, not the returned guess


@pytest.mark.parametrize("profile,backend,cbf", [("seed", "ipopt", "first"), ("corrected", "sqp", "first"),
                                                 ("corrected", "sqp", "horizon"), ("corrected", "ipopt", "horizon")])
def test_formation_solution_satisfies_dtcbf(profile, backend, cbf):
    cfg = NMPCConfig.build("kinematic", profile=profile, solver=backend, cbf=cbf)
    obstacles = np.array([[3.0, 1.05, 0.1]])
    prob = FormationProblem(cfg, obstacles, 0.05, stale_speed_term=profile == "seed")
    data = LocalData(e=np.array([0.0, 0.0]), h=np.array([-2.0, 0.0]), g=2.0, position=np.array([2.85, 1.0]))
    sol = prob.solve(data)
    assert sol.success
    res = cbf_residuals(data.position, sol.velocity, obstacles, 0.05, cfg.formation.gamma_hat, 5)
    assert res.min() >= -1e-6
    assert np.all(np.abs(sol.velocity) <= 88.69 + 1e-9)


@pytest.mark.parametrize("backend", ["sqp", "ipopt"])
def test_buffered_solves_match_a_plain_solver_call(backend):
    """The solvers run through a ``casadi.FunctionBuffer`` bound to numpy arrays (no argument
    conversion); the result must be that of an ordinary call with the same arguments, twice in a row
    (warm start) and for both layers."""
    from controllers.tracking import TrackingProblem
    from formation_env.params import RobotParams

    obstacles = np.array([[1.0, 0.0, 0.3]])
    cfg = NMPCConfig.build("dynamic", solver=backend, qp="qrqp")  # (the dense SQP is not the object's loop)
    prob = FormationProblem(cfg, obstacles, 0.1, stale_speed_term=False)
    for e in ([0.5, -0.2], [0.45, -0.18]):
        data = LocalData(e=np.array(e), h=np.array([-0.25, 0.0]), g=1.0, position=np.array([0.4, 0.05]))
        p, x0 = prob.parameters(data), prob._z_guess.ravel().copy()
        lam_x, lam_g = prob._lam_x.copy(), prob._lam_g.copy()
        sol = prob.solve(data)
        ref = prob.solver(x0=x0, p=p, lbg=prob._lbg, ubg=prob._ubg, lam_x0=lam_x, lam_g0=lam_g)
        assert sol.success
        np.testing.assert_allclose(sol.z.ravel(), np.asarray(ref["x"]).ravel(), rtol=0, atol=1e-12)
    tp = TrackingProblem(cfg, RobotParams(), obstacles, 0.1, 0.25)
    x = np.array([0.665, 0.02, 0.0, 6.0, 6.0])  # 0.3 m/s, 0.035 m from the safe radius: can still stop
    for y_d in ([0.9, 0.02], [0.92, 0.03]):
        x0, lam_x, lam_g = tp._guess.copy(), tp._lam_x.copy(), tp._lam_g.copy()
        sol = tp.solve(x, np.array(y_d), np.array([0.6, 0.0]), np.zeros(2))
        par = tp._in["p"].copy()  # the parameters of that solve (with the backup clearance h_B of x)
        np.testing.assert_array_equal(par[:14], np.concatenate([x, y_d, [0.6, 0.0], [0.0, 0.0], obstacles.ravel()]))
        assert sol.success
        # at this state (CBF and a torque bound active) the SQP stops at its cap and IPOPT rescues
        solver = tp.rescue_solver if sol.rescued else tp.solver
        ref = solver(x0=x0, p=par, lbg=tp._lbg, ubg=tp._ubg, lbx=tp._lbx, ubx=tp._ubx, lam_x0=lam_x, lam_g0=lam_g)
        # the sqp back-end solves the condensed NLP in (ξ⁰, γ)
        assert tp.condensed == (backend == "sqp")
        np.testing.assert_allclose(tp._decision(np.r_[sol.xi.ravel(), sol.gamma]), np.asarray(ref["x"]).ravel(),
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(sol.torque, np.asarray(ref["g"]).ravel()[:2], rtol=0, atol=1e-12)


def test_statistics_count_statuses_by_category_and_keep_the_latest_messages():
    assert status_category("rescued by ipopt after Not_Converged (primal infeasibility 0.00e+00, dual "
                           "infeasibility 2.67e-05)") == "rescued by ipopt after Not_Converged"
    assert status_category("Error in Function::call at f.cpp:1458: boom") == "Error in Function::call at f.cpp:#"
    sc = formation_env.make_scenario("case3")
    ctl = ConsensusNMPC(sc, solver_options={"max_iter": 1})  # SQP stops early: rescues with varied details
    run_episode(formation_env.parallel_env(scenario=sc, max_cycles=60), ctl, seed=0)
    stats = ctl.statistics()
    assert stats["rescues"] > 0
    for robot in stats["robots"].values():
        assert sum(robot["statuses"].values()) == robot["solves"]
        assert len(robot["statuses"]) <= 4 and not any(ch.isdigit() for key in robot["statuses"] for ch in key)
        assert len(robot["recent"]) <= RECENT_MESSAGES
    recent = [m for r in stats["robots"].values() for m in r["recent"]]
    assert recent and all(layer == "formation" and "ipopt" in text for _, layer, text in recent)


@pytest.mark.parametrize("plant", ["kinematic", "dynamic"])
def test_the_teams_nearby_robot_barriers_are_each_robots_own(plant):
    """ConsensusNMPC computes every robot's nearby-robot barrier parameters in one batched call: the
    same numbers, bit for bit, as each robot's own computation from its observation."""
    from formation_env.generator import generate_scenario

    sc = generate_scenario(6, graph="random", leader="curved", plant=plant, speed=0.5, seed=5, start_noise=0.2)
    env = formation_env.parallel_env(scenario=sc, nearby_slots=3, sensing_radius=3.0)
    policy = ConsensusNMPC(sc, plant=plant, nearby_slots=3)
    obs, _ = env.reset(seed=1)
    for _ in range(5):
        rows = [np.asarray(obs[a], dtype=float) for a in env.agents]
        team = policy._team_nearby(np.array(rows))
        assert team.shape == (6, 3, 7) and (team[..., 0] > 0).any()
        for c, o, got in zip(policy.controllers, rows, team):
            np.testing.assert_array_equal(got, c._nearby(o))
        obs, *_ = env.step(policy.act(obs))
