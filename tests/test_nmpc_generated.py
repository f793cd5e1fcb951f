"""Consensus NMPC beyond case 3: generated teams (pinned and unpinned robots), obstacle counts."""

import numpy as np
import pytest

import formation_env
from controllers.config import NMPCConfig
from controllers.formation import FormationProblem, LocalData, cbf_residuals
from controllers.nmpc import ConsensusNMPC
from formation_env.generator import generate_scenario
from formation_env.rollout import episode_metrics, run_episode


@pytest.mark.parametrize("n_obstacles", [0, 1, 3])
@pytest.mark.parametrize("solver", ["ipopt", "sqp"])
def test_formation_problem_any_obstacle_count(n_obstacles, solver):
    obstacles = np.array([[0.5, 0.05, 0.2], [0.4, -0.6, 0.1], [-1.0, 1.0, 0.3]])[:n_obstacles]
    cfg = NMPCConfig.build("kinematic", profile="corrected", solver=solver, cbf="horizon")
    prob = FormationProblem(cfg, obstacles, 0.1, stale_speed_term=False)
    data = LocalData(e=np.array([-1.0, 0.0]), h=np.array([-0.5, 0.0]), g=1.0, position=np.zeros(2))
    sol = prob.solve(data)
    assert sol.success, sol.status
    if n_obstacles:
        assert cbf_residuals(data.position, sol.velocity, obstacles, 0.1, 0.2, 5).min() >= -1e-6


def test_generated_team_closed_loop():
    sc = generate_scenario(6, shape="wedge", graph="random", obstacles=2, leader="curved", seed=1,
                           plant="kinematic", dt=0.1, duration=20.0)
    assert (sc.b == 0).any()  # some robots only hear neighbours
    env = formation_env.parallel_env(scenario=sc, max_cycles=60)
    ctl = ConsensusNMPC(sc)  # corrected, sqp
    log = run_episode(env, ctl, seed=0)
    m = episode_metrics(log)
    assert m["collisions"] == 0 and m["min_obstacle_clearance"] >= -1e-3
    assert ctl.failures == 0
    stats = ctl.statistics()
    assert set(stats["robots"]) == set(sc.agents)
    assert ctl.solve_times().shape == (log.steps, sc.n)
