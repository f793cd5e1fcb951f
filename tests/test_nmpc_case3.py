"""Consensus NMPC closed loops on case 3 (kinematic plant): Table 8, safety, DTCBF, solver failures."""

import numpy as np
import pytest

import formation_env
from benchmarks.reproduce import PUBLISHED as TABLES
from controllers.formation import cbf_residuals
from controllers.nmpc import ConsensusNMPC
from formation_env.rollout import episode_metrics, run_episode

PUBLISHED = TABLES["3"]  # Table 8, NMPC: (x, y) per robot


def _run(profile, solver, max_cycles=None, **options):
    sc = formation_env.make_scenario("case3")
    env = formation_env.parallel_env(scenario=sc, max_cycles=max_cycles)
    ctl = ConsensusNMPC(sc, profile=profile, solver=solver, record=True, **options)
    log = run_episode(env, ctl, seed=0)
    return sc, ctl, log, episode_metrics(log)


@pytest.fixture(scope="module")
def seed_run():
    return _run("seed", "ipopt")


@pytest.mark.slow
def test_seed_reproduces_table8(seed_run):
    sc, ctl, log, m = seed_run
    assert log.steps == 180
    for agent, (px, py) in PUBLISHED.items():
        assert abs(m["iae"][agent]["x"] - px) <= 0.002, (agent, m["iae"][agent])
        assert abs(m["iae"][agent]["y"] - py) <= 0.002, (agent, m["iae"][agent])
    assert m["min_obstacle_distance"] >= m["d_safe"] - 1e-3
    assert ctl.failures == 0
    assert m["saturated_steps"] == 0  # the env's ±3 m/s, ±10 rad/s never bind


def _assert_dtcbf_along(ctl, sc, log):
    obstacles = np.column_stack([sc.obstacle_array[:, :2], sc.safe_radii])
    gamma = ctl.config.formation.gamma_hat
    for i, c in enumerate(ctl.controllers):
        assert len(c.history) == log.steps
        for k, rec in enumerate(c.history):
            np.testing.assert_allclose(rec.position, log.poses[k, i, :2], atol=1e-6)  # float32 observation
            # corrected: on the exact path of the unicycle (the robot's heading is its virtual unicycle's)
            heading = log.poses[k, i, 2] if c.formation.exact_arc else None
            res = cbf_residuals(log.poses[k, i, :2], rec.velocity, obstacles, sc.dt, gamma, 5, heading=heading)
            assert res.min() >= -1e-6, (i, k, res.min())


@pytest.mark.slow
def test_seed_dtcbf_holds_step_by_step(seed_run):
    sc, ctl, log, _ = seed_run
    _assert_dtcbf_along(ctl, sc, log)
    # on the kinematic plant the robot is its virtual unicycle: applied action = virtual command
    for i, c in enumerate(ctl.controllers):
        np.testing.assert_allclose(np.array([r.action for r in c.history]), log.actions[:, i], atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("solver,cbf", [("ipopt", "first"), ("sqp", "first"), ("sqp", "horizon")])
def test_corrected_is_safe(solver, cbf):
    sc, ctl, log, m = _run("corrected", solver, cbf=cbf)
    assert m["min_obstacle_distance"] >= m["d_safe"] - 1e-3
    assert m["collisions"] == 0
    _assert_dtcbf_along(ctl, sc, log)
    stats = ctl.statistics()
    assert stats["failures"] == ctl.failures
    assert sum(r["failures"] for r in stats["robots"].values()) == ctl.failures
    assert np.isfinite(stats["solve_ms"]["median"]) and stats["solve_ms"]["p95"] >= stats["solve_ms"]["median"]


@pytest.mark.parametrize("profile,solver,options", [
    ("seed", "ipopt", {"ipopt.max_iter": 0}),
    ("corrected", "sqp", {"max_iter": 0, "tol_pr": -1.0, "tol_du": -1.0}),
])
def test_forced_failures_fall_back_without_raising(profile, solver, options):
    extra = {"rescue": False} if solver == "sqp" else {}
    sc, ctl, log, m = _run(profile, solver, max_cycles=15, solver_options=options, **extra)
    assert log.steps == 15
    assert ctl.failures == 15 * sc.n
    stats = ctl.statistics()
    assert stats["fallbacks"]["brake"] + stats["fallbacks"]["shifted"] == ctl.failures
    np.testing.assert_array_equal(log.actions, 0.0)  # no plan ever: brake
    assert m["min_obstacle_distance"] >= m["d_safe"]


def test_reset_clears_statistics_and_repeats(seed_run):
    sc, _, log, m = seed_run
    env = formation_env.parallel_env(scenario=sc, max_cycles=20)
    ctl = ConsensusNMPC(sc, profile="seed", solver="ipopt")
    a = run_episode(env, ctl, seed=0)
    ctl.reset()
    assert ctl.statistics()["solve_ms"]["median"] != ctl.statistics()["solve_ms"]["median"]  # NaN: no solves
    b = run_episode(env, ctl, seed=0)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_allclose(a.poses, log.poses[:21])


def test_sqp_failures_are_rescued_by_ipopt():
    sc, ctl, log, m = _run("corrected", "sqp", max_cycles=10,
                           solver_options={"max_iter": 0, "tol_pr": -1.0, "tol_du": -1.0})
    stats = ctl.statistics()
    assert ctl.failures == 0 and stats["rescues"] == 10 * sc.n
    assert np.abs(log.actions).max() > 0.5  # real plans, not braking


@pytest.mark.slow
def test_seed_without_the_case3_bug_matches_the_reference_values():
    # fidelity §6, "reimplementation (bug fixed)": 0.0272, 0.0322 | 0.0298, 0.0312
    _, ctl, _, m = _run("seed", "ipopt", stale_speed_term=False)
    got = [m["iae"][a][axis] for a in ("robot_0", "robot_1") for axis in ("x", "y")]
    np.testing.assert_allclose(got, [0.0272, 0.0322, 0.0298, 0.0312], atol=1e-4)
    assert ctl.failures == 0 and m["min_obstacle_distance"] >= m["d_safe"] - 1e-3


def test_kinematic_commands_respect_the_bounds_and_the_robot_follows_its_virtual_unicycle():
    """A start far off the formation asks for more than ±10 rad/s: the virtual unicycle is bounded
    like the robot, so both stay identical (no silent clipping by the env)."""
    from controllers import ConsensusNMPC
    from formation_env import FormationEnv
    from formation_env.rollout import run_episode

    env = FormationEnv("case3", start_noise=1.0, heading_noise=1.5, max_cycles=60)
    policy = ConsensusNMPC("case3", profile="corrected", solver="sqp", record=True)
    log = run_episode(env, policy, seed=0)
    assert not log.saturated.any()
    gap = np.abs(log.poses[-1, :, :2] - np.array([c.virtual.state[:2] for c in policy.controllers])).max()
    assert gap < 1e-6  # the virtual unicycle starts at the float32 observation of the pose


def test_bad_observation_raises_cleanly_and_the_policy_keeps_working():
    from controllers import ConsensusNMPC
    from formation_env import FormationEnv

    env = FormationEnv("case3")
    obs, _ = env.reset(seed=0)
    policy = ConsensusNMPC("case3", profile="corrected", solver="sqp")
    bad = dict(obs, robot_1=obs["robot_1"][:1])
    with pytest.raises(ValueError, match="robot_1"):
        policy.act(bad)
    with pytest.raises(ValueError, match="NaN"):
        policy.act(dict(obs, robot_0=np.full_like(obs["robot_0"], np.nan)))
    one_inf = obs["robot_1"].copy()
    one_inf[3] = np.inf
    with pytest.raises(ValueError, match="observation of robot_1 contains NaN or inf"):
        policy.act(dict(obs, robot_1=one_inf))
    with pytest.raises(ValueError, match=r"observation of robot_0 must be a vector .* got shape \(1, "):
        policy.act(dict(obs, robot_0=obs["robot_0"][None]))
    actions = policy.act(obs)
    assert set(actions) == {"robot_0", "robot_1"}
