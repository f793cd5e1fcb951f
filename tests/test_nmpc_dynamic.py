"""Consensus NMPC on the dynamic (Lagrangian) plant: formation + virtual + tracking NMPC-β → torques."""

import numpy as np
import pytest

import formation_env
from controllers.nmpc import ConsensusNMPC
from controllers.tracking import braking_torque
from formation_env.params import RobotParams
from formation_env.rollout import episode_metrics, run_episode

# Case 1.2 over its first 180 steps (through the first-step trap and the closest approach at step 149),
# as computed by this implementation, whose full 400-step run gives 1.920, 0.665 | 1.973, 0.484 |
# 0.489, 0.759 (fidelity §6 reimplementation: 1.920, 0.665 | 1.973, 0.484 | 0.490, 0.759; Table 4:
# 1.92, 0.67 | 1.97, 0.48 | 0.49, 0.76). The full reproduction is the benchmark's (formation-bench reproduce).
SHORT_12 = [1.88278, 0.62679, 1.95397, 0.46485, 0.47094, 0.74012]


def _run(name, profile, solver, max_cycles=None, **options):
    sc = formation_env.make_scenario(name)
    env = formation_env.parallel_env(scenario=sc, max_cycles=max_cycles)
    ctl = ConsensusNMPC(sc, profile=profile, solver=solver, **options)
    log = run_episode(env, ctl, seed=0)
    return sc, ctl, log, episode_metrics(log)


def _cells(m):
    return [m["iae"][a][axis] for a in ("robot_0", "robot_1", "robot_2") for axis in ("x", "y")]


@pytest.mark.slow
def test_seed_case12_shortened_closed_loop():
    """Consensus case with the first-step 0/0 trap (robots 2, 3 start with b = 0 and zero velocities).

    RK4 one-step prediction for speed (≈ 3 s instead of ≈ 10 s); the seed default, CVODES, gives the same
    cells (checked when it was introduced; the benchmark runs it in full)."""
    sc, ctl, log, m = _run("case1.2", "seed", "ipopt", max_cycles=180, prediction="rk4")
    np.testing.assert_allclose(_cells(m), SHORT_12, atol=2e-3)
    assert abs(m["min_obstacle_distance"] - 0.3006) < 5e-4 and m["min_obstacle_distance"] >= m["d_safe"] - 1e-3
    assert ctl.failures == 0
    assert np.abs(log.actions).max() <= sc.bounds.torque * (1 + 1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["sqp", "ipopt"])
def test_corrected_dynamic_short_run_is_safe(solver):
    sc, ctl, log, m = _run("case1.1", "corrected", solver, max_cycles=200)  # robot_0 passes the obstacle
    assert m["d_safe"] - 1e-3 <= m["min_obstacle_distance"] < m["d_safe"] + 0.01  # the CBF was active
    stats = ctl.statistics()
    assert stats["failures"] == sum(sum(r["layer_failures"].values()) for r in stats["robots"].values())
    assert np.isfinite(log.poses).all()


@pytest.mark.slow
def test_corrected_consensus_beats_no_consensus_on_the_straight_path():
    """Issue acceptance on full runs (≈ 1.5 s each with `sqp`): case 1.2 (consensus) has a strictly
    lower summed IAE than case 1.1 (leader tracking only), both safe, with the retuned weights."""
    totals = {}
    for name in ("case1.1", "case1.2"):
        sc, ctl, log, m = _run(name, "corrected", "sqp")
        assert m["min_obstacle_distance"] >= m["d_safe"] - 1e-3 and ctl.failures == 0
        totals[name] = sum(_cells(m))
    assert totals["case1.2"] < totals["case1.1"]


def test_corrected_formation_weights_are_retuned():
    from controllers.config import FormationWeights, NMPCConfig

    assert np.allclose(NMPCConfig.build("dynamic", profile="corrected").formation.Q_e, 20 * np.eye(2))
    assert np.allclose(NMPCConfig.build("dynamic", profile="seed", solver="ipopt").formation.Q_e, 5 * np.eye(2))
    kinematic = NMPCConfig.build("kinematic", profile="corrected").formation
    assert np.allclose(kinematic.Q_e, np.diag([400.0, 80.0])) and np.allclose(kinematic.S_e, 50 * np.eye(2))
    assert NMPCConfig.build("kinematic", profile="seed", solver="ipopt").formation == FormationWeights.case3()


def test_tracking_failures_fall_back_to_braking():
    sc, ctl, log, m = _run("case1.1", "seed", "ipopt", max_cycles=10, solver_options={"ipopt.max_iter": 0})
    stats = ctl.statistics()
    assert all(r["layer_failures"] == {"formation": 10, "virtual": 0, "tracking": 10} for r in stats["robots"].values())
    assert ctl.failures == 2 * 10 * sc.n
    np.testing.assert_array_equal(log.poses[-1], log.poses[0])  # at rest: braking keeps it at rest


def test_braking_torque_slows_the_wheels():
    p = RobotParams()
    x = np.array([0.0, 0.0, 0.3, 4.0, 2.0])
    tau = braking_torque(x, p, 0.1, 0.25)
    assert np.all(np.abs(tau) <= 0.25) and tau[0] < 0 and tau[1] < 0


def test_a_velocity_reference_out_of_the_unicycles_range_brakes_instead_of_raising():
    # a (mis-tuned) formation layer can demand tens of m/s; the virtual unicycle's integrator then
    # refuses the step: the robot brakes, the failure is counted, nothing is raised out of the episode
    from controllers.formation import FormationSolution

    env = formation_env.parallel_env(scenario="case1.1", max_cycles=3)
    ctl = ConsensusNMPC("case1.1")
    robot = ctl.controllers[0]
    def wild(data):
        return FormationSolution(np.zeros((robot.formation.M, 2)), np.array([1e7, 3e6]), True, "forced", None)

    robot.formation.solve = wild
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        actions = ctl.act(obs)
        assert all(np.isfinite(a).all() for a in actions.values())
        obs, *_ = env.step(actions)
    stats = ctl.statistics()
    assert stats["robots"]["robot_0"]["layer_failures"]["virtual"] == 3
    assert stats["robots"]["robot_1"]["layer_failures"]["virtual"] == 0
    assert stats["fallbacks"]["brake"] >= 3 and np.allclose(robot.broadcast, 0.0)
