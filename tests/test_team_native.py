"""The compiled ideal-world frame (formation_env.team_native) against the numpy one of TeamKernel, on
generated teams and random states: consensus errors, the tables' metric, collisions, clearances,
observations and rewards."""

import pickle

import numpy as np
import pytest

import formation_env
from formation_env import make_scenario
from formation_env.generator import generate_scenario

TEAMS = [  # (scenario, plant, env options)
    (make_scenario("case3"), "kinematic", {}),
    (make_scenario("case1.2"), "dynamic", {}),
    (make_scenario("case2.2").with_(offsets_frame="leader"), "dynamic", {"nearby_slots": 0}),
    (generate_scenario(1, seed=1), "kinematic", {}),
    (generate_scenario(2, graph="complete", obstacles=1, seed=2), "dynamic", {"obstacle_slots": 0}),
    (generate_scenario(5, graph="random", obstacles=3, seed=3, mismatch=0.2), "dynamic",
     {"max_neighbours": 8, "obstacle_slots": 2}),
    (generate_scenario(7, graph="ring", obstacles=2, seed=4, leader="curved"), "kinematic",
     {"obstacle_slots": 4, "nearby_slots": 8, "sensing_radius": 0.8}),
    (generate_scenario(16, graph="random", obstacles=1, seed=5), "kinematic", {"nearby_slots": 2}),
    (generate_scenario(17, graph="random", obstacles=2, seed=6, mismatch=0.1), "dynamic", {"nearby_slots": 0}),
    (generate_scenario(40, graph="ring", obstacles=3, seed=7), "kinematic", {"max_neighbours": 4}),
    (generate_scenario(64, graph="random", seed=8), "dynamic", {"sensing_radius": 1.5}),
    (generate_scenario(300, shape="grid", graph="random", obstacles=2, seed=9), "kinematic", {}),  # k-d trees
    (generate_scenario(400, shape="line", graph="ring", seed=10), "dynamic", {"sensing_radius": 0.5}),
]


def _states(env, copies, rng):
    """Random states (E, n, nx), the first copy crowded (contacts), and inputs (E, n, 2) beyond the bounds."""
    n = env.n
    x = np.zeros((copies, n, env._nx))
    spread = np.sqrt(n) * np.where(np.arange(copies) == 0, 0.15, 1.0)[:, None, None]  # the first crowded
    x[..., :2] = rng.uniform(-1.0, 1.0, (copies, n, 2)) * spread
    x[-1, :, 0] *= 0.1  # the last copy a column along y (robots sorted along y)
    x[..., 2] = rng.uniform(-np.pi, np.pi, (copies, n))
    if env._nx == 5:
        x[..., 3:] = rng.normal(0.0, 3.0, (copies, n, 2))
    high = env._kernel.u_high
    u = rng.uniform(-1.5, 1.5, (copies, n, 2)) * high
    return x, u


@pytest.mark.parametrize("team", range(len(TEAMS)))
def test_the_compiled_frame_equals_numpys(team):
    sc, plant, options = TEAMS[team]
    radius = 0.0 if team == 1 else 0.15  # (one team without contacts)
    env = formation_env.parallel_env(scenario=sc.with_(robot_radius=radius), plant=plant, **options)
    kernel = env._kernel
    assert kernel.native is not None  # (else this compares numpy with itself)
    rng = np.random.default_rng(team)
    copies = 3
    x, u = _states(env, copies, rng)
    clipped, _ = kernel.clip(u)
    track = env._leader
    k = rng.integers(0, 50, copies)
    track.extend(int(k.max()))
    offsets = env._offsets0 if track.offsets is None else track.offsets[k]
    lead, message = track.poses[k], track.messages[k]
    expected = kernel.frame(x, clipped, offsets, lead)
    got = kernel.frame(x, clipped, offsets, lead, message=message)
    assert "obs" in got and "obs" not in expected
    for key in ("consensus", "table", "clearance"):
        np.testing.assert_allclose(got[key], expected[key], rtol=1e-12, atol=1e-12, err_msg=key)
    np.testing.assert_array_equal(got["collided"], expected["collided"])
    assert 0 < expected["collided"].sum() < expected["collided"].size or sc.n < 3 or radius == 0  # contacts seen
    obs, want = kernel.observe(got, message), kernel.observe(expected, message)
    assert obs.dtype == want.dtype == np.float32 and obs.shape == want.shape == (copies, sc.n, env.layout.size)
    np.testing.assert_allclose(obs, want, rtol=2e-7, atol=1e-6)
    np.testing.assert_allclose(kernel.reward(got, clipped), kernel.reward(expected, clipped), rtol=1e-12, atol=1e-12)


def test_the_compiled_frame_serves_only_the_ideal_world():
    """The imperfect world and the CasADi backend keep the numpy frame."""
    assert formation_env.parallel_env(scenario="case3", backend="casadi")._kernel.native is None
    lossy = generate_scenario(5, seed=0, loss_rate=0.2)
    assert formation_env.parallel_env(scenario=lossy)._kernel.native is None
    moving = generate_scenario(5, obstacles=1, seed=0, obstacle_speed=0.2)
    assert formation_env.parallel_env(scenario=moving)._kernel.native is None


@pytest.mark.parametrize("plant", ["kinematic", "dynamic"])
def test_an_episode_is_the_same_with_either_frame(plant):
    """The env stepped with the compiled frame and with numpy's (and the CasADi integrator) agree."""
    sc = generate_scenario(6, graph="random", obstacles=2, seed=11)
    envs = [formation_env.parallel_env(scenario=sc, plant=plant, backend=b) for b in ("native", "casadi")]
    assert envs[0]._kernel.native is not None and envs[1]._kernel.native is None
    rng = np.random.default_rng(0)
    obs = [e.reset(seed=3)[0] for e in envs]
    for _ in range(30):
        action = {a: rng.uniform(-1, 1, 2) * envs[0].action_space(a).high for a in envs[0].agents}
        steps = [e.step(action) for e in envs]
        obs = [s[0] for s in steps]
        for a in envs[0].agents:
            np.testing.assert_allclose(obs[0][a], obs[1][a], rtol=1e-5, atol=1e-5)
            assert steps[0][1][a] == pytest.approx(steps[1][1][a], rel=1e-9, abs=1e-9)
            assert steps[0][4][a]["collision"] == steps[1][4][a]["collision"]


def test_returned_arrays_are_the_callers():
    """Observations handed out are not overwritten by the next step (the compiled frame reuses buffers)."""
    env = formation_env.parallel_env(scenario="case3")
    obs, _ = env.reset(seed=0)
    first = {a: o.copy() for a, o in obs.items()}
    env.step({a: env.action_space(a).high for a in env.agents})
    for a in env.agents:
        np.testing.assert_array_equal(obs[a], first[a])


def test_a_pickled_env_keeps_its_compiled_frame():
    env = formation_env.parallel_env(scenario="case3")
    env.reset(seed=0)
    copy = pickle.loads(pickle.dumps(env))
    assert copy._kernel.native is not None
    action = {a: np.array([0.1, 0.2]) for a in env.agents}
    a, b = env.step(action), copy.step(action)
    for agent in env.agents:
        np.testing.assert_array_equal(a[0][agent], b[0][agent])


def _both(env, x, u, copies=1):
    """The compiled and the numpy frame's observations, collisions and clearances of states ``x``."""
    kernel, track = env._kernel, env._leader
    clipped, _ = kernel.clip(u)
    offsets, lead, message = env._offsets0, track.poses[[0] * copies], track.messages[[0] * copies]
    got = kernel.frame(x, clipped, offsets, lead, message=message)
    want = kernel.frame(x, clipped, offsets, lead)
    return got, want, kernel.observe(got, message), kernel.observe(want, message)


@pytest.mark.parametrize("spread", [3.0, 400.0])
def test_dense_and_sparse_teams_agree(spread):
    """Robots within a few metres (the frame's table of cells, 1 m cells: the sensing radius) and
    clusters hundreds of metres apart (far more cells than robots: binary searches of the sorted
    cells) give numpy's observations and collisions."""
    n = 40
    sc = generate_scenario(n, graph="ring", obstacles=2, seed=3).with_(robot_radius=0.15)
    env = formation_env.parallel_env(scenario=sc, plant="kinematic", nearby_slots=3, sensing_radius=1.0)
    rng = np.random.default_rng(7)
    x = np.zeros((1, n, 3))
    centres = rng.uniform(-spread, spread, (8, 2))  # clusters of five robots, within reach of each other
    x[0, :, :2] = np.repeat(centres, 5, axis=0) + rng.uniform(-0.6, 0.6, (n, 2))
    x[0, :, 2] = rng.uniform(-np.pi, np.pi, n)
    u = rng.uniform(-1, 1, (1, n, 2)) * env._kernel.u_high
    got, want, obs, expected = _both(env, x, u)
    np.testing.assert_allclose(obs, expected, rtol=2e-7, atol=1e-6)
    np.testing.assert_array_equal(got["collided"], want["collided"])
    first = env.layout.nearby_start
    assert (expected[0, :, first] == 1).all()  # every robot senses some of its cluster
    assert got["collided"].any()


def test_non_finite_positions_take_the_binary_searches():
    """Positions that are not finite (a state the env never steps into, but a caller may pass) skip the
    table of cells; the frame still runs and, with every position NaN, gives numpy's observations."""
    sc = generate_scenario(6, graph="ring", obstacles=1, seed=3).with_(robot_radius=0.15)
    env = formation_env.parallel_env(scenario=sc, plant="kinematic")
    x = np.zeros((2, 6, 3))
    x[0, :, :2] = np.nan
    x[1, :, :2] = np.random.default_rng(0).uniform(-2, 2, (6, 2))
    x[1, 2, 0], x[1, 4, 1] = np.nan, np.inf
    with np.errstate(invalid="ignore"):
        got, want, obs, expected = _both(env, x, np.zeros((2, 6, 2)), copies=2)
    np.testing.assert_array_equal(np.nan_to_num(obs[0]), np.nan_to_num(expected[0]))
    assert np.isfinite(obs[1][[0, 1, 3, 5], :4]).all()  # the finite robots' own position and heading


@pytest.mark.parametrize("case", ["grid-ties", "coincident-pairs", "equidistant-obstacles"])
def test_ties_and_coincident_robots_are_ordered_alike(case):
    """Exact ties order by index in both frames (nearby robots; obstacle slots), and a robot that shares
    its place with another never takes a nearby slot of its own."""
    rng = np.random.default_rng(1)
    if case == "equidistant-obstacles":
        from formation_env import Obstacle

        sc = generate_scenario(3, seed=0).with_(obstacles=tuple(
            Obstacle(x, y, 0.2) for x, y in ((3, 4), (-3, 4), (3, -4), (-3, -4), (4, 3))))
        env = formation_env.parallel_env(scenario=sc, plant="kinematic", obstacle_slots=6)
        x = np.zeros((1, 3, 3))
        x[0, :, 1] = [0.0, 10.0, -10.0]
    else:
        n = 100 if case == "grid-ties" else 66
        sc = generate_scenario(n, shape="grid", seed=0)
        # (one slot with coincident pairs: robots at the same place tie, and ties at the slots' end are the
        # k-d tree's to order)
        env = formation_env.parallel_env(scenario=sc, plant="kinematic", nearby_slots=6 if case == "grid-ties" else 1)
        x = np.zeros((1, n, 3))
        x[0, :, :2] = sc.poses0[:, :2]
        if case == "coincident-pairs":
            x[0, 1::2, :2] = x[0, ::2, :2]  # robot 2i + 1 where robot 2i is
    u = rng.uniform(-1, 1, (1, sc.n, 2)) * env._kernel.u_high
    got, want, obs, expected = _both(env, x, u)
    np.testing.assert_allclose(obs, expected, rtol=2e-7, atol=1e-6)
    np.testing.assert_array_equal(got["collided"], want["collided"])
    if case == "coincident-pairs":  # each robot's first nearby slot is its partner (same place, its own velocity)
        first = env.layout.nearby_start
        rel_velocity = expected[0, :, first + 3:first + 5]
        partner = np.arange(sc.n) ^ 1
        own_rates = expected[0, :, 4:6]  # (v, ω): they differ between the partners
        assert np.all(expected[0, :, first] == 1) and np.allclose(expected[0, :, first + 1:first + 3], 0.0)
        assert np.all(np.abs(rel_velocity).sum(-1) > 0) and not np.array_equal(own_rates, own_rates[partner])


def test_one_kernel_serves_two_threads():
    """The compiled frame's buffers are shared and its calls release the GIL: threads take turns."""
    from concurrent.futures import ThreadPoolExecutor

    env = formation_env.parallel_env(scenario=generate_scenario(20, graph="random", obstacles=2, seed=4))
    kernel, track = env._kernel, env._leader
    rng = np.random.default_rng(0)
    states = [_states(env, 2, rng)[0] for _ in range(2)]
    zero, lead, message = np.zeros((2, env.n, 2)), track.poses[[0, 0]], track.messages[[0, 0]]
    want = [kernel.observe(kernel.frame(x, zero, env._offsets0, lead), message) for x in states]

    def run(which):
        return all(np.allclose(kernel.frame(states[which], zero, env._offsets0, lead, message=message)["obs"],
                               want[which], atol=1e-6) for _ in range(300))

    with ThreadPoolExecutor(2) as pool:
        assert all(pool.map(run, [0, 1, 0, 1]))
