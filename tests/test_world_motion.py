"""The imperfect world, continued: moving obstacles, the motor model in the env, the generator's world
axes, and the robustness curves built on them."""

import math

import numpy as np
import pyarrow as pa
import pytest
from pettingzoo.test import parallel_api_test

import formation_env
from baselines.dlpc.controller import DLPCController
from benchmarks.policies import unsupported
from benchmarks.robustness import axis_levels, robustness_curves, robustness_lines
from benchmarks.sweep import spec_from_toml
from controllers.backup import braking_torque
from controllers.nmpc import ConsensusNMPC
from formation_env import Obstacle, make_scenario
from formation_env.generator import generate_scenario
from formation_env.motor import MotorModel
from formation_env.obstacles import ObstacleMotion, waypoint_state
from formation_env.rollout import episode_metrics, run_episode
from formation_env.scenario_io import scenario_from_toml, scenario_to_toml


def _with_obstacle(case, **motion):
    sc = make_scenario(case)
    o = sc.obstacles[0]
    return sc.with_(obstacles=(Obstacle(o.x, o.y, o.radius, **motion),) + sc.obstacles[1:])


# ----------------------------------------------------------------------------------- obstacle paths
def test_constant_velocity_obstacles_follow_their_line():
    sc = _with_obstacle("case3", velocity=(-0.2, 0.1))
    env = formation_env.parallel_env(scenario=sc)
    env.reset(seed=0)
    start = sc.obstacle_array[0, :2]
    for k in range(1, 15):
        env.step({a: np.zeros(2) for a in env.agents})
        np.testing.assert_allclose(env.obstacle_positions[0], start + k * sc.dt * np.array([-0.2, 0.1]), atol=1e-12)
    np.testing.assert_allclose(env.obstacle_velocities[0], [-0.2, 0.1])


def test_waypoint_tours_visit_every_waypoint_at_their_speed():
    o = Obstacle(0.0, 0.0, 0.1, waypoints=((1.0, 0.0), (1.0, 2.0)), speed=0.5)
    tour = 1.0 + 2.0 + math.sqrt(5.0)
    for t, want in ((0.0, (0, 0)), (2.0, (1, 0)), (4.0, (1, 1)), (6.0, (1, 2)), (tour / 0.5, (0, 0)),
                    (tour / 0.5 + 2.0, (1, 0))):
        np.testing.assert_allclose(waypoint_state(o, t)[0], want, atol=1e-12)
    np.testing.assert_allclose(waypoint_state(o, 3.0)[1], [0.0, 0.5])
    assert np.linalg.norm(waypoint_state(o, 7.0)[1]) == pytest.approx(0.5)


def test_random_walks_stay_in_their_disc_and_repeat_with_the_seed():
    obstacles = tuple(Obstacle(float(k), 0.0, 0.1, walk_std=0.3, walk_radius=0.4) for k in range(5))
    motion = ObstacleMotion(obstacles, 0.1)
    paths = []
    for seed in (1, 1, 2):
        motion.reset(np.random.default_rng(seed))
        path = []
        for _ in range(500):
            motion.advance()
            path.append(motion.positions.copy())
        paths.append(np.array(path))
    offsets = paths[0] - np.arange(5.0)[None, :, None] * np.array([1.0, 0.0])
    assert np.hypot(offsets[..., 0], offsets[..., 1]).max() <= 0.4 + 1e-12
    assert offsets.std() > 0.1  # it does move
    assert np.array_equal(paths[0], paths[1]) and not np.array_equal(paths[0], paths[2])


def test_obstacle_motions_are_validated():
    with pytest.raises(ValueError, match="one motion at most"):
        Obstacle(0, 0, 0.1, velocity=(1, 0), walk_std=0.1)
    with pytest.raises(ValueError, match="give a positive speed"):
        Obstacle(0, 0, 0.1, waypoints=((1, 1),))
    with pytest.raises(ValueError, match="obstacle.waypoints must be a finite real array of shape n×2"):
        Obstacle(0, 0, 0.1, waypoints=((1, 2, 3), (4, 5, 6)), speed=1.0)
    with pytest.raises(ValueError, match="obstacle.walk_radius must be a positive"):
        Obstacle(0, 0, 0.1, walk_std=0.1, walk_radius=0.0)


def test_moving_obstacles_round_trip_through_toml():
    sc = make_scenario("case1.2")
    o = sc.obstacles[0]
    sc = sc.with_(obstacles=(Obstacle(o.x, o.y, o.radius, waypoints=((5.0, 1.0), (5.0, -1.0)), speed=0.2),
                             Obstacle(8.0, 3.0, 0.2, walk_std=0.05, walk_radius=0.5),
                             Obstacle(9.0, -3.0, 0.2, velocity=(-0.1, 0.0))))
    assert scenario_from_toml(scenario_to_toml(sc)) == sc
    with pytest.raises(ValueError, match=r"unknown key 'spin' in \[\[obstacles\]\] entry 1"):
        scenario_from_toml(scenario_to_toml(sc).replace("walk_std = 0.05", "walk_std = 0.05\nspin = 1"))


def test_observations_carry_the_obstacle_velocities_and_metrics_the_moving_distance():
    sc = _with_obstacle("case1.2", velocity=(-0.1, 0.0))
    env = formation_env.parallel_env(scenario=sc)
    lay = env.layout
    assert lay.obstacle_velocities and lay.size == formation_env.parallel_env(scenario="case1.2").layout.size + 4
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs["robot_0"][lay.obstacle_velocity_block], [-0.1, 0.0, 0.0, 0.0], atol=1e-7)
    log = run_episode(env, lambda o: {a: np.zeros(2) for a in o}, seed=0)
    assert log.obstacles.shape == (log.steps + 1, 1, 2)
    dist = np.linalg.norm(log.poses[:, :, None, :2] - log.obstacles[:, None], axis=-1).min()
    assert episode_metrics(log)["min_obstacle_distance"] == pytest.approx(dist)
    frame = env.render_frame()
    np.testing.assert_allclose(frame.obstacle_positions, env.obstacle_positions)
    parallel_api_test(formation_env.parallel_env(scenario=sc, max_cycles=50), num_cycles=100)


@pytest.mark.parametrize("case", ["case3", "case1.2"])
def test_nmpc_keeps_out_of_a_moving_obstacle(case):
    sc = _with_obstacle(case, velocity=(0.0, -0.05) if case == "case3" else (-0.05, 0.0))
    env = formation_env.parallel_env(scenario=sc)
    policy = ConsensusNMPC(sc)
    m = episode_metrics(run_episode(env, policy, seed=0))
    assert m["min_obstacle_clearance"] >= 0 and m["collisions"] == 0


def test_the_nmpc_predicts_the_obstacle_motion():
    """With the obstacle's velocity hidden (zeroed in the observation) the same NMPC comes closer to it."""
    sc = _with_obstacle("case3", velocity=(-0.4, 0.0))
    clearance = {}
    for hide in (False, True):
        env = formation_env.parallel_env(scenario=sc)
        policy = ConsensusNMPC(sc)
        block = env.layout.obstacle_velocity_block

        def act(obs, policy=policy, hide=hide):
            if hide:
                obs = {a: np.concatenate([o[:block.start], np.zeros(block.stop - block.start, np.float32)])
                       for a, o in obs.items()}
            return policy.act(obs)
        policy.reset()
        clearance[hide] = episode_metrics(run_episode(env, act, seed=0))["min_obstacle_clearance"]
    assert clearance[False] >= 0 and clearance[True] < clearance[False]


def test_dlpc_places_moving_obstacles_where_they_will_be():
    sc = _with_obstacle("case3", velocity=(-0.5, 0.0))
    env = formation_env.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    dlpc = DLPCController(sc)
    parsed = dlpc._parse(obs)
    centres = parsed[6][:, 0, :2]
    np.testing.assert_allclose(centres, np.broadcast_to(env.obstacle_positions[0] + sc.dt * np.array([-0.5, 0.0]),
                                                        centres.shape), atol=1e-5)


# ----------------------------------------------------------------------------------------- motor
def test_the_env_simulates_the_scenarios_motor():
    motor = MotorModel(viscous_friction=0.002, stall_torque=0.3, no_load_speed=20.0)
    env = formation_env.parallel_env(scenario="case1.2", motor=motor)
    free = formation_env.parallel_env(scenario="case1.2")
    for e in (env, free):
        e.reset(seed=0)
        for _ in range(200):
            e.step({a: np.full(2, 0.25) for a in e.agents})
    assert np.abs(env.plant_state[:, 3:]).max() <= motor.speed_bound
    assert np.abs(free.plant_state[:, 3:]).max() > 2 * motor.speed_bound
    assert scenario_from_toml(scenario_to_toml(env.scenario)).motor == motor


def test_a_motor_on_the_kinematic_plant_is_reported_and_left_out(caplog):
    env = formation_env.parallel_env(scenario="case1.2", plant="kinematic", motor=dict(viscous_friction=0.01))
    assert "applies to the dynamic plant only" in caplog.text
    env.reset(seed=0)
    env.step({a: np.ones(2) for a in env.agents})


# ------------------------------------------------------------------------------ axes and curves
def test_generator_world_axes_leave_the_team_alone():
    base = generate_scenario(6, obstacles=2, seed=7, clear_by=0.7, plant="kinematic")
    world = generate_scenario(6, obstacles=2, seed=7, clear_by=0.7, plant="kinematic", loss_rate=0.3, delay=2,
                              noise=0.01, disturbance=0.1)
    assert world.with_(comms=None, sensing=None, disturbance=None) == base
    levels = axis_levels(scenario_to_toml(world))
    assert levels == pytest.approx({"loss_rate": 0.3, "delay": 2.0, "noise": 0.01, "disturbance": 0.1,
                                    "obstacle_speed": 0.0, "mismatch": 0.0, "friction": 0.0})
    moving = generate_scenario(6, obstacles=2, seed=7, clear_by=0.7, plant="kinematic", obstacle_speed=0.2)
    assert [(o.x, o.y, o.radius) for o in moving.obstacles] == [(o.x, o.y, o.radius) for o in base.obstacles]
    assert moving.initial_poses == base.initial_poses and moving.moving_obstacles
    for o in moving.obstacles:  # a shuttle 1 m either side of its place, through it
        a, b = np.array(o.waypoints)
        assert np.linalg.norm(a - b) == pytest.approx(2.0) and np.allclose((a + b) / 2, [o.x, o.y])
    assert axis_levels(scenario_to_toml(moving))["obstacle_speed"] == 0.2
    assert axis_levels(scenario_to_toml(base)) == dict.fromkeys(levels, 0.0)
    with pytest.raises(ValueError, match="generate_scenario.loss_rate"):
        generate_scenario(3, loss_rate=1.0)


@pytest.mark.parametrize("n", [1, 5])
def test_generator_robot_axes_make_mixed_teams_and_friction(n):
    from formation_env.generator import MASS_FIELDS
    from formation_env.params import RobotParams
    from formation_env.scenario import Bounds

    base = generate_scenario(n, obstacles=1, seed=11, clear_by=0.7)
    mixed = generate_scenario(n, obstacles=1, seed=11, clear_by=0.7, mismatch=0.3)
    assert mixed.heterogeneous and not base.heterogeneous
    assert mixed.with_(robot_params=None, robot_bounds=None) == base
    nominal, bounds = RobotParams(), Bounds()
    for field in MASS_FIELDS:  # each robot's masses by one factor, the factors spread over ±0.3
        ratios = np.array([getattr(mixed.params_of(i), field) / getattr(nominal, field) for i in range(n)])
        np.testing.assert_allclose(ratios, [mixed.params_of(i).m_p / nominal.m_p for i in range(n)])
        assert np.abs(ratios - 1).max() == pytest.approx(0.3)
    for i in range(n):  # geometry untouched; torque, speed and yaw-rate bounds by one factor
        p, b = mixed.params_of(i), mixed.bounds_of(i)
        assert (p.b, p.D, p.r, p.N_g) == (nominal.b, nominal.D, nominal.r, nominal.N_g)
        factor = b.torque / bounds.torque
        assert b.speed / bounds.speed == pytest.approx(factor) and b.yaw_rate / bounds.yaw_rate == pytest.approx(factor)
    strengths = sorted(mixed.bounds_of(i).torque / bounds.torque for i in range(n))
    np.testing.assert_allclose(strengths, np.linspace(0.7, 1.3, n) if n > 1 else [1.3])
    assert axis_levels(scenario_to_toml(mixed))["mismatch"] == pytest.approx(0.3)
    rubbing = generate_scenario(n, obstacles=1, seed=11, clear_by=0.7, friction=0.01)
    assert rubbing.motor.viscous_friction == 0.01 and rubbing.with_(motor=None) == base
    assert axis_levels(scenario_to_toml(rubbing)) == pytest.approx(
        {**dict.fromkeys(axis_levels(None)), **axis_levels(scenario_to_toml(base)), "friction": 0.01})
    with pytest.raises(ValueError, match="friction acts on the wheels of the dynamic plant"):
        generate_scenario(n, seed=11, friction=0.01, plant="kinematic")
    with pytest.raises(ValueError, match="generate_scenario.mismatch"):
        generate_scenario(3, mismatch=1.0)
    with pytest.raises(ValueError, match="generate_scenario.friction"):
        generate_scenario(3, friction=-0.1)


def test_sweeps_leave_the_learned_controllers_out_of_mixed_teams():
    spec = spec_from_toml("""
name = "t"
seeds = [0]
[[controllers]]
name = "nmpc"
[[controllers]]
name = "dlpc"
[[grid]]
n = 3
loss_rate = [0.0, 0.2]
""")
    runs = spec.runs("v")
    assert [(r.controller.label, r.scenario.scenario.comms is None) for r in runs] == \
        [("nmpc", True), ("dlpc", True), ("nmpc", False), ("dlpc", False)]
    assert spec.unsupported() == {}
    mixed = _mixed()
    assert unsupported("dlpc", mixed) and unsupported("nmpc", mixed) is None


def _table(rows):
    keys = ["scenario_key", "scenario_toml", "status", "n", "iae_x_sum", "iae_y_sum", "final_consensus_error",
            "penetration", "obstacle_collisions", "robot_collisions", "controller"]
    return pa.table({k: [r[k] for r in rows] for k in keys})


def test_robustness_curves_put_each_run_on_its_axis():
    tomls = {lv: scenario_to_toml(generate_scenario(3, seed=1, loss_rate=lv)) for lv in (0.0, 0.2, 0.4)}
    noisy = scenario_to_toml(generate_scenario(3, seed=1, noise=0.01))
    rows = []
    for lv, toml in [*tomls.items(), (None, noisy)]:
        for k in range(4):
            rows.append(dict(scenario_key=str(lv), scenario_toml=toml, status="ok", n=3,
                             iae_x_sum=3.0 * (1 + (lv or 0)), iae_y_sum=0.0, final_consensus_error=0.01 * (1 + k),
                             penetration=(lv == 0.4 and k == 0),
                             obstacle_collisions=0, robot_collisions=0, controller="nmpc"))
    rows.append(dict(rows[-1], status="error"))
    curves = robustness_curves(_table(rows))
    assert set(curves) == {"loss_rate", "noise"}
    loss = curves["loss_rate"]["nmpc"]
    assert [p["level"] for p in loss] == [0.0, 0.2, 0.4] and [p["runs"] for p in loss] == [4, 4, 4]
    assert [p["iae"][0] for p in loss] == pytest.approx([1.0, 1.2, 1.4])
    assert loss[2]["penetration"][0] == 0.25 and 0 < loss[2]["penetration"][1] < 0.25 < loss[2]["penetration"][2]
    noise = curves["noise"]["nmpc"]
    assert [p["level"] for p in noise] == [0.0, 0.01] and noise[1]["errors"] == 1
    assert noise[1]["final"][0] == pytest.approx(0.025)
    text = "\n".join(robustness_lines(curves, "fig.png"))
    assert "![robustness](fig.png)" in text and "| nmpc | 0.4 | 4 | 0 |" in text


# ------------------------------------------------------------------------------ mixed robots
def _mixed():
    from formation_env import Bounds, RobotParams

    sc = make_scenario("case1.2")
    return sc.with_(robot_params=(RobotParams(), RobotParams(m_p=6.0, r=0.06, b=0.14), RobotParams(D=0.08)),
                    robot_bounds=(Bounds(), Bounds(torque=0.35), Bounds()))


def test_each_robot_of_a_mixed_team_integrates_its_own_parameters():
    from formation_env.dynamics import BatchIntegrator

    sc = _mixed()
    env = formation_env.parallel_env(scenario=sc)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        before = env.plant_state
        actions = {a: rng.uniform(-0.3, 0.3, 2) for a in env.agents}
        env.step(actions)
        for i, a in enumerate(env.possible_agents):
            high = sc.bounds_of(i).torque
            u = np.clip(actions[a], -np.float32(high), np.float32(high))[None, :]
            alone = BatchIntegrator("dynamic", sc.params_of(i), sc.dt).step(before[i:i + 1], u)
            np.testing.assert_allclose(env.plant_state[i], alone[0], rtol=1e-12, atol=1e-12)
    assert env.action_space("robot_1").high[0] == np.float32(0.35) and env.action_space("robot_0").high[0] == 0.25
    assert env.action_space("robot_0") is env.action_space("robot_2")


def test_mixed_teams_round_trip_and_refuse_the_learned_controllers():
    from formation_env import RobotParams

    sc = _mixed()
    text = scenario_to_toml(sc)
    assert "[robots.robot]\nm_p = 6.0\nb = 0.14\nr = 0.06\n\n[robots.bounds]\ntorque = 0.35" in text
    assert text.count("[robots.robot]") == 2  # robot_0 is the team's robot: nothing written
    assert scenario_from_toml(text) == sc
    same = make_scenario("case1.2").with_(robot_params=(RobotParams(),) * 3)
    assert same.robot_params is None and not same.heterogeneous
    bad = text.replace("[robots.bounds]\ntorque = 0.35", "[robots.bounds]\ntorque = -1")
    with pytest.raises(ValueError, match=r"robots\[1\]\.bounds\.torque must be a positive"):
        scenario_from_toml(bad)
    with pytest.raises(ValueError, match="one RobotParams per robot"):
        make_scenario("case1.2").with_(robot_params=(RobotParams(),))
    with pytest.raises(ValueError, match="robots of different parameters"):
        DLPCController(sc)
    assert unsupported("dlpc", sc) and unsupported("ppo:x", sc) and unsupported("nmpc", sc) is None


def test_the_nmpc_drives_a_mixed_team():
    sc = _mixed()
    env = formation_env.parallel_env(scenario=sc)
    policy = ConsensusNMPC(sc)
    assert policy.controllers[1].params == sc.params_of(1) and policy.controllers[1].tracking.torque_bound == 0.35
    m = episode_metrics(run_episode(env, policy, seed=0))
    assert m["min_obstacle_clearance"] >= 0 and m["collisions"] == 0 and m["final_consensus_error"] < 0.05


def test_every_feature_at_once_passes_the_checks_and_repeats():
    from pettingzoo.test import api_test, parallel_seed_test

    sc = _mixed()
    o = sc.obstacles[0]
    sc = sc.with_(obstacles=(Obstacle(o.x, o.y, o.radius, walk_std=0.1, walk_radius=0.3),
                             Obstacle(8.0, 3.0, 0.2, waypoints=((8.0, -3.0),), speed=0.3)))
    world = dict(comms=dict(loss="gilbert_elliott", burst_enter=0.1, burst_exit=0.5, delay=1, delay_jitter=1,
                            range=5.0),
                 sensing=dict(position_std=0.01, heading_std=0.01, relative_std=0.01),
                 disturbance=dict(kind="sinusoidal", value=[0.01, 0.01], frequency=0.5),
                 motor=dict(viscous_friction=0.001, stall_torque=0.4, no_load_speed=30.0))

    def make(**kw):
        return formation_env.parallel_env(scenario=sc, **world, **kw)

    parallel_api_test(make(max_cycles=100), num_cycles=200)
    api_test(formation_env.env(scenario=sc, max_cycles=60, **world), num_cycles=100)
    parallel_seed_test(lambda: make(max_cycles=60))

    def episode(seed):
        env = make()
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        out = [np.array([obs[a] for a in env.possible_agents])]
        while env.agents:
            obs, *_ = env.step({a: rng.uniform(-0.2, 0.2, 2) for a in env.agents})
            out.append(np.array([obs[a] for a in env.possible_agents]))
        return np.array(out), env.obstacle_positions

    (a, pa_), (b, pb), (c, _) = episode(5), episode(5), episode(6)
    assert np.array_equal(a, b) and np.array_equal(pa_, pb) and not np.array_equal(a, c)


def test_the_nmpc_reference_does_not_reverse_near_moving_obstacles():
    """On the torque-level plant with moving obstacles the first node's reference keeps a non-negative
    component along the virtual unicycle's heading (the offset point's heading dynamics are unstable
    backwards); static obstacles keep the published formulation."""
    sc = _with_obstacle("case1.2", velocity=(-0.05, 0.0))
    env = formation_env.parallel_env(scenario=sc)
    policy = ConsensusNMPC(sc, record=True)
    obs, _ = env.reset(seed=0)
    policy.reset()
    for _ in range(150):
        headings = [c.virtual.state[2] for c in policy.controllers]
        obs, *_ = env.step(policy.act(obs))
        for c, th in zip(policy.controllers, headings):
            v = c.history[-1].velocity
            assert math.cos(th) * v[0] + math.sin(th) * v[1] >= -1e-6
    assert env.obstacle_positions[0, 0] < sc.obstacle_array[0, 0]  # the obstacle did come at the team
    assert not ConsensusNMPC("case1.2").controllers[0].formation.forward_only


@pytest.mark.parametrize("coming", [True, False])
def test_a_robot_whose_solve_fails_evades_an_obstacle_that_comes_at_it(coming):
    """Braking to rest is no refuge from an obstacle that comes at the robot: the tracking layer's
    fallback then drives out of its way; from one that moves away it still brakes."""
    from controllers import NMPCConfig
    from controllers.tracking import TrackingProblem
    from formation_env.dynamics import BatchIntegrator
    from formation_env.params import RobotParams

    p = RobotParams()
    tp = TrackingProblem(NMPCConfig.build("dynamic"), p, np.zeros((1, 5)), 0.1, 0.25, moving=True)
    tp.set_obstacles(np.array([[0.0, -0.5, 0.3, 0.0, 0.4 if coming else -0.4]]))  # below, moving up (or away)
    x = np.array([0.0, 0.0, 0.0, 2.0, 2.0])  # heading +x at 0.1 m/s
    sol = tp._fallback(x, tp._in["p"], "test")
    assert sol.fallback == ("evade" if coming else "brake") and not sol.success
    integ = BatchIntegrator("dynamic", p, 0.1)

    def clearance(torque_of):  # the closest approach over the next second, the torque rule held
        state, worst = x[None].copy(), np.inf
        for k in range(1, 11):
            state = integ.step(state, torque_of(state[0])[None])
            centre = np.array([0.0, -0.5 + k * 0.1 * (0.4 if coming else -0.4)])
            worst = min(worst, float(np.linalg.norm(state[0, :2] - centre)) - 0.3)
        return worst

    brake = clearance(lambda s: braking_torque(s, p, 0.1, 0.25))
    if coming:
        assert brake < 0 < clearance(lambda s: sol.torque)
    else:
        assert brake > 0
        np.testing.assert_allclose(sol.torque, braking_torque(x, p, 0.1, 0.25))


def test_the_evasive_fallback_keeps_off_teammates_and_never_raises():
    from controllers import NMPCConfig
    from controllers.tracking import TrackingProblem
    from formation_env.dynamics import BatchIntegrator
    from formation_env.params import RobotParams

    p = RobotParams()
    x = np.array([0.0, 0.0, 0.0, 2.0, 2.0])
    coming = np.array([[0.0, -0.5, 0.3, 0.0, 0.4]])
    alone = TrackingProblem(NMPCConfig.build("dynamic"), p, np.zeros((1, 5)), 0.1, 0.25, moving=True)
    alone.set_obstacles(coming)
    free = alone._fallback(x, alone._in["p"], "test").torque
    integ = BatchIntegrator("dynamic", p, 0.1)

    def path(torque):
        state, out = x[None].copy(), []
        for _ in range(9):
            state = integ.step(state, np.asarray(torque)[None])
            out.append(state[0, :2].copy())
        return np.array(out)

    ahead = path(free)[-1]  # a teammate where the free choice would take the robot
    tp = TrackingProblem(NMPCConfig.build("dynamic"), p, np.zeros((1, 5)), 0.1, 0.25, moving=True, nearby=1,
                         robot_radius=0.05)
    tp.set_obstacles(coming)
    tp._near[0] = [1.0, *ahead, 0.0, 0.0, 0.0, 0.0]
    sol = tp._fallback(x, tp._in["p"], "test")
    if sol.fallback == "evade":
        assert not np.allclose(sol.torque, free)
        assert (np.linalg.norm(path(sol.torque) - ahead, axis=1) >= tp.pair_distance).all()
    else:
        assert sol.fallback == "brake"
    broken = x.copy()
    broken[3:] = 1e4  # a state far outside the model's range: the prediction fails, the robot brakes
    assert tp._fallback(broken, tp._in["p"], "test").fallback == "brake"


@pytest.mark.parametrize("plant", ["kinematic", "dynamic"])
def test_the_virtual_unicycle_follows_a_disturbed_robot(plant):
    """Under a disturbance the robots no longer follow their virtual unicycles exactly; restarting them
    from the observed poses every step (the default there) keeps the team in formation."""
    sc = generate_scenario(4, graph="ring", obstacles=2, leader="curved", plant=plant, speed=0.5, duration=25.0,
                           clear_by=0.7, seed=503, disturbance=0.1)
    final = {}
    for resync in (None, False):
        env = formation_env.parallel_env(scenario=sc)
        policy = ConsensusNMPC(sc, virtual_resync=resync)
        assert policy.controllers[0]._resync is (resync is None)
        m = episode_metrics(run_episode(env, policy, seed=0))
        final[resync] = m
    assert final[None]["min_obstacle_clearance"] >= 0 and final[None]["final_consensus_error"] < 0.3
    assert final[False]["final_consensus_error"] > 3 * final[None]["final_consensus_error"]
    assert not ConsensusNMPC("case3").controllers[0]._resync  # off in the ideal world
    assert ConsensusNMPC(_with_obstacle("case3", velocity=(-0.1, 0.0))).controllers[0]._resync  # on: moving obstacles


@pytest.mark.parametrize("kind", ["trajectories", "comparison"])
def test_trajectory_plots_draw_moving_obstacles_where_they_went(tmp_path, kind):
    from formation_env.plots import plot_comparison, plot_trajectories

    sc = _with_obstacle("case3", velocity=(-0.3, 0.0))
    log = run_episode(formation_env.parallel_env(scenario=sc), lambda o: {a: np.zeros(2) for a in o}, seed=0)

    def plot(centres, path=None):
        if kind == "trajectories":
            return plot_trajectories(log.poses[..., :2], log.leader[:, :2], sc, obstacle_positions=centres, path=path)
        return plot_comparison({"a": log.poses[..., :2], "b": log.poses[::2, :, :2]}, log.leader[:, :2], sc,
                               obstacle_positions=centres, path=path)

    ax = plot(log.obstacles, tmp_path / "t.png").axes[0]
    path = [line for line in ax.lines if line.get_label() == "obstacle path"][0]
    np.testing.assert_allclose(path.get_xydata(), log.obstacles[:, 0])
    centres = [p.center for p in ax.patches]
    assert np.allclose(centres[0], log.obstacles[-1, 0])  # the obstacle drawn where it ended
    assert (tmp_path / "t.png").stat().st_size > 1000
    still = [p.center for p in plot(None).axes[0].patches]
    assert np.allclose(still[0], sc.obstacle_array[0, :2])  # without the record: where it started
    with pytest.raises(ValueError, match="obstacle_positions must be"):
        plot(log.obstacles[:, :, :1])
