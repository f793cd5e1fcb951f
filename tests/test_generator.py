"""Random scenario generator: determinism, shapes, graphs, obstacle placement, argument checks."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from formation_env.generator import (
    GRAPHS,
    LEADERS,
    SHAPES,
    communication_graph,
    formation_offsets,
    generate_scenario,
)
from formation_env.graph import reachable_from_leader
from formation_env.leader import leader_trajectory
from formation_env.scenario import Scenario
from formation_env.scenario_io import scenario_from_toml, scenario_to_toml

SIZES = (1, 2, 3, 7)


def test_constants() -> None:
    assert SHAPES == ("line", "wedge", "circle", "grid")
    assert GRAPHS == ("ring", "complete", "random")
    assert LEADERS == ("straight", "curved")


# ------------------------------------------------------------------------------ determinism
@pytest.mark.parametrize("graph", GRAPHS)
def test_same_seed_same_scenario(graph: str) -> None:
    kw = dict(shape="wedge", graph=graph, obstacles=2, leader="curved")
    assert generate_scenario(7, seed=5, **kw) == generate_scenario(7, seed=5, **kw)


def test_different_seed_different_scenario() -> None:
    a = generate_scenario(7, graph="random", obstacles=2, seed=1)
    b = generate_scenario(7, graph="random", obstacles=2, seed=2)
    assert a.initial_poses != b.initial_poses
    assert a.obstacles != b.obstacles
    # Names include the seed, so compare the rest too.
    assert a.with_(name="x") != b.with_(name="x")


def test_random_graphs_differ_between_seeds() -> None:
    graphs = {generate_scenario(12, graph="random", seed=s).adjacency for s in range(6)}
    assert len(graphs) > 1


def test_starts_do_not_depend_on_graph_or_obstacles() -> None:
    ring = generate_scenario(7, graph="ring", seed=9)
    rand = generate_scenario(7, graph="random", obstacles=2, seed=9)
    assert ring.initial_poses == rand.initial_poses


def test_global_rng_untouched() -> None:
    saved = np.random.get_state()
    try:
        np.random.seed(1234)
        before = np.random.get_state()
        generate_scenario(7, graph="random", obstacles=2, seed=0)
        after = np.random.get_state()
    finally:
        np.random.set_state(saved)
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2:] == after[2:]


# ------------------------------------------------------------------------------ shapes x graphs
@pytest.mark.parametrize("n, shape, graph", list(itertools.product(SIZES, SHAPES, GRAPHS)))
def test_every_shape_and_graph(n: int, shape: str, graph: str) -> None:
    s = generate_scenario(n, shape=shape, graph=graph, seed=n, spacing=0.8, start_noise=0.05)
    assert isinstance(s, Scenario) and s.n == n
    offsets = s.offsets_array
    # Slots keep the spacing from each other and from the leader's point.
    if n > 1:
        assert pdist(offsets).min() >= 0.8 * (1 - 1e-12)
    assert np.hypot(*offsets.T).min() >= 0.8 * (1 - 1e-12)
    # Starts: slot + bounded noise, leader start at the origin.
    err = s.poses0[:, :2] - offsets
    assert np.all(np.abs(err) <= 0.05)
    assert np.all(np.abs(s.poses0[:, 2]) <= 0.1)
    # Graph: symmetric, unit weights, no self-loops, robot_0 pinned, everyone reached.
    a = s.A
    assert np.array_equal(a, a.T)
    assert set(np.unique(a)) <= {0.0, 1.0}
    assert np.all(np.diag(a) == 0)
    assert s.b[0] == 1.0 and s.b.sum() >= 1
    assert reachable_from_leader(a, s.b).all()
    deg = a.sum(axis=1)
    if graph == "ring":
        assert np.all(deg == min(n - 1, 2))
    elif graph == "complete":
        assert np.all(deg == n - 1)
    else:
        assert a.sum() / 2 >= n - 1


@pytest.mark.parametrize("n", SIZES + (10, 16, 17))
def test_shape_geometry(n: int) -> None:
    line = formation_offsets(n, "line", 1.5)
    assert np.all(line[:, 0] == -1.5)
    assert np.allclose(np.sort(np.diff(np.sort(line[:, 1]))), 1.5)
    wedge = formation_offsets(n, "wedge", 1.0)
    assert np.all(wedge[:, 0] < 0)
    assert np.allclose(np.abs(wedge[:, 1]), -wedge[:, 0])  # arms at ±45°
    circle = formation_offsets(n, "circle", 1.0)
    radii = np.hypot(*circle.T)
    assert np.allclose(radii, radii[0]) and radii[0] >= 1.0
    assert np.allclose(circle[0], [-radii[0], 0.0])  # robot_0 directly behind
    grid = formation_offsets(n, "grid", 1.0)
    assert len(np.unique(grid[:, 1])) == min(n, math.ceil(math.sqrt(n)))
    assert np.all(grid[:, 0] <= -1.0)
    for shape in SHAPES:
        off = formation_offsets(n, shape, 1.0)
        assert off.shape == (n, 2)
        if n > 1:
            assert pdist(off).min() >= 1.0 - 1e-12


def test_circle_radius_grows_with_n() -> None:
    assert np.hypot(*formation_offsets(6, "circle", 1.0)[0]) == pytest.approx(1.0)
    r20 = np.hypot(*formation_offsets(20, "circle", 1.0)[0])
    assert r20 == pytest.approx(1.0 / (2 * math.sin(math.pi / 20)))


def test_ring_structure() -> None:
    a, b = communication_graph(5, "ring")
    dense = a.toarray()
    for i in range(5):
        assert set(np.flatnonzero(dense[i])) == {(i - 1) % 5, (i + 1) % 5}
    assert b.tolist() == [1.0, 0.0, 0.0, 0.0, 0.0]
    assert communication_graph(2, "ring")[0].toarray().tolist() == [[0.0, 1.0], [1.0, 0.0]]
    assert communication_graph(1, "ring")[0].nnz == 0


def test_random_graph_is_connected_for_many_seeds() -> None:
    for seed in range(30):
        rng = np.random.default_rng(seed)
        a, b = communication_graph(25, "random", rng)
        assert reachable_from_leader(a, b).all()
        assert (a != a.T).nnz == 0


def test_leader_profiles() -> None:
    straight = generate_scenario(3, leader="straight", speed=0.4)
    assert not straight.leader.curved and straight.leader.speed == 0.4
    assert straight.leader.start == (0.0, 0.0, 0.0)
    curved = generate_scenario(3, leader="curved")
    assert curved.leader.amplitude == 0.1 and curved.leader.frequency == 0.05 and curved.leader.omega == 0.0


def test_passes_options_through() -> None:
    s = generate_scenario(4, plant="kinematic", dt=0.05, duration=5.0, robot_radius=0.1, name="mine")
    assert (s.plant, s.dt, s.duration, s.robot_radius, s.name) == ("kinematic", 0.05, 5.0, 0.1, "mine")
    assert generate_scenario(4).name != generate_scenario(4, seed=1).name


def test_zero_noise_starts_exactly_on_slots() -> None:
    s = generate_scenario(7, shape="grid", start_noise=0.0)
    assert np.array_equal(s.poses0[:, :2], s.offsets_array)
    assert np.all(s.poses0[:, 2] == 0.0)


# ------------------------------------------------------------------------------ obstacles
@pytest.mark.parametrize("shape, leader, seed", [("wedge", "straight", 0), ("circle", "curved", 1),
                                                 ("grid", "curved", 2), ("line", "straight", 3)])
def test_obstacles_on_path_and_clear_of_starts(shape: str, leader: str, seed: int) -> None:
    s = generate_scenario(7, shape=shape, leader=leader, obstacles=3, seed=seed, duration=30.0)
    assert len(s.obstacles) == 3
    path, _ = leader_trajectory(s.leader, s.dt, s.steps)
    obs = s.obstacle_array
    safe = s.safe_radii
    for (x, y, r), d_safe in zip(obs, safe):
        d = np.hypot(path[:, 0] - x, path[:, 1] - y)
        assert d.min() < 0.5 * r + 1e-9  # on the path, up to the small lateral shift
        k = int(np.argmin(d))
        assert 0.2 * s.steps - 5 <= k <= 0.9 * s.steps + 5  # in the middle of the episode
        starts = s.positions0
        assert np.hypot(starts[:, 0] - x, starts[:, 1] - y).min() > d_safe + 0.5
    assert pdist(obs[:, :2]).min() > 2 * safe[0]


def test_obstacles_clear_of_large_team() -> None:
    s = generate_scenario(200, shape="circle", obstacles=2, seed=4, duration=200.0)
    d = np.hypot(*(s.positions0[:, None, :] - s.obstacle_array[None, :, :2]).transpose(2, 0, 1))
    assert d.min() > s.safe_radii[0] + 0.5


def test_obstacles_keep_the_start_margin_when_robots_are_near_the_path() -> None:
    # A circle puts robots ahead of the leader, next to the start of the obstacle window.
    for seed in range(20):
        s = generate_scenario(7, shape="circle", obstacles=1, seed=seed, duration=20.0)
        (x, y, _), d_safe = s.obstacle_array[0], s.safe_radii[0]
        assert np.hypot(s.positions0[:, 0] - x, s.positions0[:, 1] - y).min() > d_safe + 0.5


@pytest.mark.parametrize("shape, n, clear_by", [("circle", 15, 0.7), ("grid", 30, 0.7), ("line", 8, 0.5)])
def test_clear_by_keeps_every_reference_clear_after_it(shape: str, n: int, clear_by: float) -> None:
    for seed in range(5):
        s = generate_scenario(n, shape=shape, obstacles=2, seed=seed, speed=0.5, duration=25.0, clear_by=clear_by)
        path, _ = leader_trajectory(s.leader, s.dt, s.steps)
        refs = path[:, None, :2] + np.asarray(s.offsets)[None]  # (T + 1, n, 2)
        cut = math.floor(clear_by * s.steps)
        for (x, y, r), d_safe in zip(s.obstacle_array, s.safe_radii):
            d_path = np.hypot(path[:, 0] - x, path[:, 1] - y)
            assert d_path.min() < 0.5 * r + 1e-9 and int(np.argmin(d_path)) <= cut + 5  # on the path, before the cut
            d_ref = np.hypot(refs[cut + 1:, :, 0] - x, refs[cut + 1:, :, 1] - y)
            assert d_ref.min() > d_safe + 0.5
            assert np.hypot(*(s.positions0 - [x, y]).T).min() > d_safe + 0.5


def test_clear_by_that_cannot_be_met_raises() -> None:
    # a 30-robot circle is 9.6 m across: its last reference passes an obstacle long after the leader
    with pytest.raises(ValueError, match="passed by every reference by clear_by.*a later clear_by"):
        generate_scenario(30, shape="circle", obstacles=1, speed=0.5, duration=20.0, clear_by=0.5)


def test_impossible_obstacles_raise() -> None:
    with pytest.raises(ValueError, match=r"obstacles=40: placed only \d+ obstacle"):
        generate_scenario(3, obstacles=40, duration=20.0)


def test_generated_scenarios_round_trip_through_toml() -> None:
    s = generate_scenario(7, shape="circle", graph="random", obstacles=2, leader="curved", seed=11)
    assert scenario_from_toml(scenario_to_toml(s)) == s


# ------------------------------------------------------------------------------ arguments
@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(n=3, shape="hexagon"), r"generate_scenario\.shape must be one of 'line', 'wedge', 'circle', 'grid', "
                                     r"got 'hexagon'"),
        (dict(n=3, graph="star"), r"graph must be one of 'ring', 'complete', 'random'"),
        (dict(n=3, leader="zigzag"), r"leader must be one of 'straight', 'curved'"),
        (dict(n=3, plant="hover"), r"plant must be one of 'dynamic', 'kinematic'"),
        (dict(n=0), r"n must be an integer >= 1, got 0"),
        (dict(n=2.5), r"n must be an integer >= 1"),
        (dict(n=True), r"n must be an integer >= 1"),
        (dict(n=3, obstacles=-1), r"obstacles must be an integer >= 0"),
        (dict(n=3, spacing=0.0), r"spacing must be a positive finite number, got 0\.0"),
        (dict(n=3, dt=-0.1), r"dt must be a positive finite number, got -0\.1"),
        (dict(n=3, dt=1.0, duration=0.5), r"duration .* at least one step"),
        (dict(n=3, speed=float("nan")), r"speed must be a non-negative finite number, got nan"),
        (dict(n=3, speed=-1.0), r"speed must be a non-negative finite number, got -1\.0"),
        (dict(n=3, obstacle_radius=0.0), r"obstacle_radius must be a positive finite number, got 0\.0"),
        (dict(n=3, start_noise=-0.1), r"start_noise must be a non-negative finite number, got -0\.1"),
        (dict(n=3, start_noise=0.4), r"start_noise must be below"),
        (dict(n=3, clear_by=0.0), r"generate_scenario\.clear_by must be a finite number in \(0, 1\], got 0\.0"),
        (dict(n=3, clear_by=1.5), r"clear_by must be a finite number in \(0, 1\], got 1\.5"),
        (dict(n=3, clear_by="late"), r"clear_by must be a finite number in \(0, 1\], got 'late'"),
    ],
)
def test_bad_arguments(kwargs: dict, pattern: str) -> None:
    n = kwargs.pop("n")
    with pytest.raises(ValueError, match=pattern):
        generate_scenario(n, **kwargs)


def test_random_graph_needs_rng() -> None:
    with pytest.raises(ValueError, match="rng"):
        communication_graph(5, "random")


# ------------------------------------------------------------------------------ scale
def test_ten_thousand_robot_ring_is_fast() -> None:
    generate_scenario(10, graph="ring", obstacles=1, duration=60.0)  # warm-up: imports, CasADi function
    t0 = time.perf_counter()
    s = generate_scenario(10_000, graph="ring", shape="grid", obstacles=2, duration=60.0)
    elapsed = time.perf_counter() - t0
    assert s.n == 10_000 and s.A_sparse.nnz == 20_000
    assert elapsed < 1.0, f"generating 10,000 robots took {elapsed:.2f} s"


def test_obstacles_keep_clear_of_the_leader_start() -> None:
    with pytest.raises(ValueError, match="obstacles=1"):
        generate_scenario(3, speed=0.0, obstacles=1)
    sc = generate_scenario(3, obstacles=2, seed=4, duration=30.0)
    start = np.array(sc.leader.start[:2])
    for obs in sc.obstacles:
        assert np.hypot(obs.x - start[0], obs.y - start[1]) > obs.radius + sc.robot_radius
