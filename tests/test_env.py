"""The PettingZoo environment: API conformance, determinism, pickling, rewards, bad input."""

import pickle
import sys

import numpy as np
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, render_test

import formation_env
from formation_env import FormationEnv, LeaderProfile, Obstacle, Scenario, make_scenario
from formation_env.dynamics import BatchIntegrator
from formation_env.env import OBS_LEADER, OBS_NEIGHBOUR, OBS_OWN


def _random_actions(env, rng):
    return {a: rng.uniform(-1, 1, 2).astype(np.float32) * env.action_space(a).high for a in env.agents}


@pytest.mark.parametrize("name", ["case1.1", "case1.2", "case2.2", "case3"])
def test_parallel_api(name):
    parallel_api_test(formation_env.parallel_env(scenario=name, max_cycles=300), num_cycles=1000)


@pytest.mark.parametrize("plant", ["dynamic", "kinematic"])
def test_aec_api_checks_observations_in_space(plant):
    api_test(formation_env.env(scenario="case1.2", plant=plant, max_cycles=200), num_cycles=1000)


def test_max_cycles():
    max_cycles_test(sys.modules["formation_env"])


def test_render_modes():
    render_test(lambda render_mode=None: formation_env.env(scenario="case3", max_cycles=5, render_mode=render_mode))


def test_rgb_array_frame():
    env = formation_env.parallel_env(scenario="case1.2", render_mode="rgb_array", render_width=320,
                                     render_height=240)
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (240, 320, 3)
    env.close()


def _rollout(env, seed, steps):
    rng = np.random.default_rng(seed)
    record = [env.reset(seed=seed)]
    for _ in range(steps):
        if not env.agents:
            break
        record.append(env.step(_random_actions(env, rng)))
    return record


def _assert_same(a, b):
    assert type(a) is type(b)
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b


@pytest.mark.parametrize("name", ["case1.2", "case3"])
def test_full_episode_determinism(name):
    kw = dict(scenario=name, start_noise=0.05, heading_noise=0.1)
    first = _rollout(formation_env.parallel_env(**kw), 7, 400)
    second = _rollout(formation_env.parallel_env(**kw), 7, 400)
    assert len(first) == make_scenario(name).steps + 1
    _assert_same(first, second)
    other = _rollout(formation_env.parallel_env(**kw), 8, 3)
    assert not np.array_equal(other[0][0]["robot_0"], first[0][0]["robot_0"])


def test_reset_without_seed_continues_the_rng():
    env = formation_env.parallel_env(scenario="case3", start_noise=0.05)
    a, _ = env.reset(seed=3)
    b, _ = env.reset()
    c, _ = env.reset(seed=3)
    assert not np.array_equal(a["robot_0"], b["robot_0"])
    np.testing.assert_array_equal(a["robot_0"], c["robot_0"])


def test_pickle_round_trip_mid_episode():
    env = formation_env.parallel_env(scenario="case1.2", start_noise=0.05)
    rng = np.random.default_rng(0)
    env.reset(seed=1)
    for _ in range(5):
        env.step(_random_actions(env, rng))
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(5):
        act = _random_actions(env, rng)
        _assert_same(env.step(act), clone.step(act))
    np.testing.assert_array_equal(env.plant_state, clone.plant_state)


def test_observation_layout():
    env = formation_env.parallel_env(scenario="case1.2")
    obs, infos = env.reset(seed=0)
    sc = env.scenario
    pos = sc.positions0
    o0, o1 = obs["robot_0"], obs["robot_1"]
    assert env.obs_dim == OBS_OWN + OBS_LEADER + 2 * OBS_NEIGHBOUR + 2 * 4 + 4 * 5 == env.layout.size
    np.testing.assert_allclose(o0[0:2], pos[0], atol=1e-6)
    np.testing.assert_allclose(o0[2:4], [1.0, 0.0])
    np.testing.assert_allclose(o0[6:8], sc.offsets_array[0])
    # robot_0 is pinned: it sees the leader; robot_1 is not.
    np.testing.assert_allclose(o0[10:14], [1, 1, *(np.array(sc.leader.start[:2]) - pos[0])], atol=1e-6)
    np.testing.assert_allclose(o0[16:19], [0.25, 0.0, 0.0])
    assert np.all(o1[10:19] == 0)
    # robot_1's first neighbour slot is robot_0.
    s = OBS_OWN + OBS_LEADER
    np.testing.assert_allclose(o1[s:s + 4], [1, 1, *(pos[0] - pos[1])], atol=1e-6)
    np.testing.assert_allclose(o1[s + 6:s + 8], sc.offsets_array[0] - sc.offsets_array[1], atol=1e-6)
    # Eq. 38 error of robot_1 from what it observes.
    e = (2 * (pos[1] - sc.offsets_array[1]) - (pos[0] - sc.offsets_array[0]) - (pos[2] - sc.offsets_array[2]))
    np.testing.assert_allclose(o1[8:10], e, atol=1e-6)
    assert infos["robot_1"]["table_error"] == pytest.approx(np.abs(e).tolist())  # heading 0: world = body
    # nearest obstacle slot
    o = s + 2 * OBS_NEIGHBOUR
    obst = sc.obstacles[0]
    np.testing.assert_allclose(o0[o:o + 4], [1, obst.x - pos[0, 0], obst.y - pos[0, 1], 0.30], atol=1e-6)
    assert np.all(o0[o + 4:o + 8] == 0)
    # nearby robots within 2 m of robot_0, nearest first: robot_2 (2.04 m) is out of range, robot_1 too
    near = o0[env.layout.nearby_block].reshape(4, 5)
    dist = np.linalg.norm(pos[1:] - pos[0], axis=1)
    assert (dist > 2.0).all() and np.all(near == 0)
    o2 = obs["robot_2"]  # robot_2's nearest is robot_0 (2.04 m > 2): none sensed either
    assert np.all(o2[env.layout.nearby_block] == 0)
    assert env.state().shape == env.state_space.shape


@pytest.mark.parametrize("n", [5, 80])
def test_nearby_slots_hold_the_nearest_robots_within_range(n):
    from formation_env.generator import generate_scenario

    sc = generate_scenario(n, shape="grid", graph="ring", spacing=0.8, seed=2)
    env = formation_env.parallel_env(scenario=sc, nearby_slots=3, sensing_radius=1.0, plant="kinematic")
    env.reset(seed=0)
    act = {a: np.array([0.3, 0.2 * i / n]) for i, a in enumerate(env.agents)}
    obs = env.step(act)[0]
    pos, vel = env.poses[:, :2], env.velocities
    theta = env.poses[:, 2]
    pdot = np.column_stack([vel[:, 0] * np.cos(theta) - sc.robot.D * vel[:, 1] * np.sin(theta),
                            vel[:, 0] * np.sin(theta) + sc.robot.D * vel[:, 1] * np.cos(theta)])
    for i in range(n):
        near = obs[f"robot_{i}"][env.layout.nearby_block].reshape(3, 5)
        d = np.linalg.norm(pos - pos[i], axis=1)
        d[i] = np.inf
        order = [j for j in np.argsort(d, kind="stable")[:3] if d[j] <= 1.0]
        assert near[:, 0].sum() == len(order)
        for slot, j in enumerate(order):
            np.testing.assert_allclose(near[slot, 1:3], pos[j] - pos[i], atol=1e-5)
            np.testing.assert_allclose(near[slot, 3:5], pdot[j] - pdot[i], atol=1e-5)
        assert np.all(near[len(order):] == 0)


def test_nearby_slots_zero_is_the_version_0_layout():
    env = formation_env.parallel_env(scenario="case3", nearby_slots=0)
    assert env.obs_dim == OBS_OWN + OBS_LEADER + OBS_NEIGHBOUR + 2 * 4
    with pytest.raises(ValueError, match="sensing_radius"):
        formation_env.parallel_env(scenario="case3", sensing_radius=0.0)


def test_step_matches_the_model_and_reward_formula():
    env = formation_env.parallel_env(scenario="case1.2", control_weight=0.5)
    env.reset(seed=0)
    x0 = env.plant_state
    act = {"robot_0": np.array([0.1, 0.2]), "robot_1": np.array([-0.25, 0.0]), "robot_2": np.array([0.05, 0.05])}
    obs, rewards, _, _, infos = env.step(act)
    u = np.array(list(act.values()))
    expected = BatchIntegrator("dynamic", env.scenario.robot, 0.1, backend="casadi").step(x0, u)
    np.testing.assert_allclose(env.plant_state, expected, atol=1e-12)
    for i, a in enumerate(env.possible_agents):
        e = obs[a][8:10].astype(float)
        r = -(e @ e + 0.5 * np.sum((u[i] / 0.25) ** 2))
        assert rewards[a] == pytest.approx(r, rel=1e-5)


def test_clipping_is_flagged_and_equivalent():
    a = formation_env.parallel_env(scenario="case3")
    b = formation_env.parallel_env(scenario="case3")
    a.reset(seed=0)
    b.reset(seed=0)
    high = a.action_space("robot_0").high
    _, _, _, _, ia = a.step({"robot_0": 10 * high, "robot_1": np.zeros(2)})
    _, _, _, _, ib = b.step({"robot_0": high, "robot_1": np.zeros(2)})
    assert ia["robot_0"]["saturated"] and not ia["robot_1"]["saturated"]
    assert not ib["robot_0"]["saturated"]
    np.testing.assert_array_equal(a.plant_state, b.plant_state)


def test_kinematic_plant_drives_at_the_commanded_speed():
    env = formation_env.parallel_env(scenario="case3")
    env.reset(seed=0)
    env.step({"robot_0": np.array([1.0, 0.0]), "robot_1": np.array([0.5, 0.0])})
    np.testing.assert_allclose(env.poses, [[0.05, 1.0, 0.0], [0.025, 0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(env.leader_pose, [0.05, 1.0, 0.0], atol=1e-12)


def _collision_scenario():
    return Scenario(name="crash", initial_poses=[[0.0, 0.0, 0.0], [0.0, 2.0, 0.0]], offsets=[[0, 0], [0, 2]],
                    adjacency=[[0, 1], [1, 0]], leader_gains=[1, 0], leader=LeaderProfile(speed=1.0),
                    obstacles=(Obstacle(1.0, 0.0, 0.2),), robot_radius=0.05, dt=0.05, duration=3.0,
                    plant="kinematic")


def test_collision_is_recorded_penalised_and_can_terminate():
    go = {"robot_0": np.array([1.0, 0.0]), "robot_1": np.array([1.0, 0.0])}
    env = formation_env.parallel_env(scenario=_collision_scenario(), collision_penalty=100.0)
    env.reset(seed=0)
    hits = []
    for _ in range(30):
        _, rew, term, trunc, infos = env.step(go)
        hits.append(infos["robot_0"]["collision"])
        assert not any(term.values())
        assert not infos["robot_1"]["collision"]
    assert any(hits) and not hits[0]
    first = hits.index(True)
    assert infos["robot_0"]["obstacle_clearance"] < 0 or not hits[-1]

    env = formation_env.parallel_env(scenario=_collision_scenario(), terminate_on_collision=True)
    env.reset(seed=0)
    for k in range(first + 1):
        _, rew, term, trunc, infos = env.step(go)
    assert all(term.values()) and not any(trunc.values())
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step(go)


def test_robot_robot_contact_counts_as_collision():
    sc = Scenario(name="pair", initial_poses=[[0.0, 0.0, 0.0], [0.5, 0.0, np.pi]], offsets=[[0, 0], [0, 0]],
                  adjacency=[[0, 1], [1, 0]], leader_gains=[1, 1], robot_radius=0.1, dt=0.1, duration=2.0,
                  plant="kinematic")
    env = formation_env.parallel_env(scenario=sc)
    env.reset(seed=0)
    flags = []
    for _ in range(5):
        _, _, _, _, infos = env.step({"robot_0": np.array([1.0, 0.0]), "robot_1": np.array([1.0, 0.0])})
        flags.append(infos["robot_0"]["collision"] and infos["robot_1"]["collision"])
    assert not flags[0] and flags[2]


def test_truncation_at_max_cycles_for_all_robots():
    env = formation_env.parallel_env(scenario="case3", max_cycles=4)
    env.reset(seed=0)
    for k in range(4):
        _, _, term, trunc, _ = env.step({a: np.zeros(2) for a in env.agents})
    assert all(trunc.values()) and not any(term.values()) and env.agents == []
    assert formation_env.parallel_env(scenario="case1.2").max_cycles == 400


@pytest.mark.parametrize("bad, match", [
    ({"robot_0": [np.nan, 0.0], "robot_1": [0.0, 0.0]}, "robot_0 contains NaN"),
    ({"robot_0": [0.0, 0.0], "robot_1": [np.inf, 0.0]}, "robot_1 contains NaN or inf"),
    ({"robot_0": [0.0, 0.0, 0.0], "robot_1": [0.0, 0.0]}, "robot_0 must have shape"),
    ({"robot_0": 1.0, "robot_1": [0.0, 0.0]}, "robot_0 must have shape"),
    ({"robot_0": "fast", "robot_1": [0.0, 0.0]}, "robot_0 must be real numbers"),
    ({"robot_0": np.array(["0.1", "0.2"]), "robot_1": [0.0, 0.0]}, "robot_0 must be real numbers"),
    ({"robot_0": [0.0, 0.0], "robot_1": [b"1", b"2"]}, "robot_1 must be real numbers"),
    ({"robot_0": np.array([0.1 + 1e-3j, 0.0]), "robot_1": [0.0, 0.0]}, "robot_0 must be real numbers"),
    ({"robot_0": np.array([1, 2], dtype="datetime64[s]"), "robot_1": [0.0, 0.0]}, "robot_0 must be real"),
    ({"robot_0": np.array([1, 2], dtype="timedelta64[s]"), "robot_1": [0.0, 0.0]}, "robot_0 must be real"),
    ({"robot_0": [10 ** 400, 0], "robot_1": [0.0, 0.0]}, "robot_0 has a value beyond float range"),
    ({"robot_0": np.zeros(2), "robot_1": np.array([True, False])}, "robot_1 must be real numbers.*bool"),
    ({"robot_0": [0.0, 0.0], "robot_1": [None, 0.0]}, "robot_1 must be real numbers"),
    ({"robot_0": [0.0, 0.0], "robot_1": [0.0, 0.0], "robot_7": [0.0, 0.0]}, "unknown agent.*robot_7"),
    ({"robot_0": [0.0, 0.0]}, "missing action.*robot_1"),
    ([[0.0, 0.0], [0.0, 0.0]], "dict keyed by agent"),
])
def test_bad_actions_raise_clear_errors(bad, match):
    env = formation_env.parallel_env(scenario="case3")
    env.reset(seed=0)
    before = env.plant_state.copy()
    with pytest.raises(ValueError, match=match):
        env.step(bad)
    np.testing.assert_array_equal(env.plant_state, before)  # a rejected step changes nothing
    assert env.step_count == 0


@pytest.mark.parametrize("action", [[1, 0], (np.float32(0.1), 2), np.array([1, 0], dtype=np.int8), [10 ** 20, 0]])
def test_real_actions_of_any_numeric_type_are_taken(action):
    env = formation_env.parallel_env(scenario="case3")
    env.reset(seed=0)
    env.step({a: action for a in env.agents})
    assert env.step_count == 1


def test_bad_construction_arguments():
    with pytest.raises(TypeError, match="unknown option.*colision_penalty"):
        formation_env.parallel_env(scenario="case3", colision_penalty=1.0)
    with pytest.raises(ValueError, match="plant must be one of"):
        formation_env.parallel_env(scenario="case3", plant="legged")
    with pytest.raises(ValueError, match="render_mode"):
        formation_env.parallel_env(scenario="case3", render_mode="ascii")
    with pytest.raises(ValueError, match="max_cycles"):
        formation_env.parallel_env(scenario="case3", max_cycles=0)
    with pytest.raises(ValueError, match="unknown scenario 'case9'"):
        formation_env.parallel_env(scenario="case9")
    with pytest.raises(ValueError, match="control_weight"):
        formation_env.parallel_env(scenario="case3", control_weight=-1.0)
    env = formation_env.parallel_env(scenario="case3")
    with pytest.raises(ValueError, match="unknown agent 'robot_5'"):
        env.observation_space("robot_5")


def test_spaces_are_cached_objects():
    env = FormationEnv("case1.2")
    assert env.observation_space("robot_1") is env.observation_space("robot_1")
    assert env.action_space("robot_2") is env.action_spaces["robot_2"]
    np.testing.assert_allclose(env.action_space("robot_0").high, [0.25, 0.25])
    kin = FormationEnv("case1.2", plant="kinematic")
    np.testing.assert_allclose(kin.action_space("robot_0").high, [2.0, 2 * np.pi], rtol=1e-6)


def test_leader_frame_offsets_rotate_with_the_leader():
    sc = make_scenario("case2.2").with_(offsets_frame="leader")
    env = formation_env.parallel_env(scenario=sc)
    env.reset(seed=0)
    for _ in range(100):
        env.step({a: np.zeros(2) for a in env.agents})
    th = env.leader_pose[2]
    assert th > 0.2
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    np.testing.assert_allclose(env.offsets, sc.offsets_array @ rot.T, atol=1e-12)


def test_long_episode_beyond_precomputed_leader():
    env = formation_env.parallel_env(scenario="case3", max_cycles=5000)
    env.reset(seed=0)
    for _ in range(5000):
        env.step({"robot_0": np.array([1.0, 0.0]), "robot_1": np.array([1.0, 0.0])})
    assert env.leader_pose[0] == pytest.approx(250.0, rel=1e-9)
    assert env.agents == []


def test_reset_options_initial_poses():
    env = formation_env.parallel_env(scenario="case3")
    poses = [[0.5, 1.5, 0.1], [0.0, -0.5, 0.0]]
    obs, _ = env.reset(seed=0, options={"initial_poses": poses})
    np.testing.assert_allclose(env.poses, poses)
    with pytest.raises(ValueError, match="initial_poses"):
        env.reset(options={"initial_poses": [[0.0, 0.0, 0.0]]})
    with pytest.raises(ValueError, match="robot_0 starts at"):
        env.reset(options={"initial_poses": [[3.0, 1.0, 0.0], [0.0, 0.0, 0.0]]})


@pytest.mark.parametrize("name, plant", [("case1.2", "dynamic"), ("case2.1", "kinematic"), ("case3", "kinematic")])
def test_observations_stay_in_space_under_extreme_actions(name, plant):
    env = formation_env.parallel_env(scenario=name, plant=plant, max_cycles=300, start_noise=0.2)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    space = env.observation_space("robot_0")
    while env.agents:
        acts = {a: rng.uniform(-50, 50, 2) * env.action_space(a).high for a in env.agents}
        obs, *_ = env.step(acts)
        for a, o in obs.items():
            assert o.dtype == np.float32 and o.shape == space.shape
            assert space.contains(o), (a, o)
    assert env.state_space.contains(env.state())


def test_unbounded_acceleration_ends_the_episode_cleanly():
    """No friction in the model: a constant uneven torque spins the robot up until it leaves the
    model's range; the episode then terminates with a flag instead of raising."""
    env = formation_env.parallel_env(scenario="case1.2", max_cycles=2000)
    _, first = env.reset(seed=0)
    keys = {a: set(info) for a, info in first.items()}
    assert not any(info["out_of_range"] for info in first.values())
    for k in range(2000):
        _, _, term, trunc, infos = env.step({a: np.array([0.25, 0.2]) for a in env.agents})
        assert {a: set(info) for a, info in infos.items()} == keys  # the same keys at every step (TorchRL)
        if not env.agents:
            break
    assert all(term.values()) and not any(trunc.values()) and k < 1999
    assert all(info["out_of_range"] for info in infos.values())
    assert np.isfinite(env.plant_state).all()


@pytest.mark.parametrize("plant", ["dynamic", "kinematic"])
def test_actions_at_the_bound_are_not_saturated(plant):
    env = formation_env.parallel_env(scenario="case1.2", plant=plant)
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: env.action_space(a).high for a in env.agents})
    assert not any(info["saturated"] for info in infos.values())
    _, _, _, _, infos = env.step({a: env.action_space(a).low * 1.01 for a in env.agents})
    assert all(info["saturated"] for info in infos.values())


def test_reset_seed_also_seeds_action_sampling():
    env = formation_env.parallel_env(scenario="case3")
    env.reset(seed=5)
    a = [env.action_space(x).sample() for x in env.agents]
    env.reset(seed=5)
    b = [env.action_space(x).sample() for x in env.agents]
    np.testing.assert_array_equal(a, b)
