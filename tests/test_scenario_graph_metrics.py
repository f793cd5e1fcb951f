"""Scenarios, the communication graph, the case-study registry and the metrics."""

import math

import numpy as np
import pytest
import scipy.sparse as sp

import formation_env
from formation_env import Bounds, LeaderProfile, Obstacle, Scenario, make_scenario, scenario_names
from formation_env.graph import neighbour_table, reachable_from_leader, validate_graph
from formation_env.metrics import (
    consensus_error,
    disagreement,
    graph_operator,
    iae,
    min_inter_robot_distance,
    robot_contacts,
    table_error,
)
from formation_env.rollout import episode_metrics, run_episode


def _base(**kw):
    args = dict(name="t", initial_poses=[[0, 0, 0], [1, 0, 0], [2, 0, 0]], offsets=[[0, 0], [0, 1], [0, 2]],
                adjacency=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], leader_gains=[1, 0, 0])
    args.update(kw)
    return Scenario(**args)


def test_registry_has_the_case_studies_exactly():
    assert scenario_names() == ["case1.1", "case1.2", "case2.1", "case2.2", "case3"]
    straight, curved = make_scenario("case1.2"), make_scenario("case2.2")
    assert (straight.obstacles[0].x, straight.obstacles[0].y) == pytest.approx((3.975, 1.1), abs=1e-9)
    assert (curved.obstacles[0].x, curved.obstacles[0].y) == pytest.approx((3.95787, 2.42180), abs=1e-5)
    assert straight.safe_radii[0] == pytest.approx(0.30)
    assert straight.steps == 400 and straight.dt == 0.1
    np.testing.assert_array_equal(straight.offsets_array, [[-1.5, 0], [-3, 1.5], [-3, -1.5]])
    no_cons = make_scenario("case1.1")
    assert no_cons.adjacency == () and list(no_cons.b) == [1, 1, 1]
    np.testing.assert_array_equal(sp.csr_matrix.toarray(no_cons.metric_A_sparse), straight.A)
    c3 = make_scenario("case3")
    assert c3.plant == "kinematic" and c3.steps == 180 and c3.dt == 0.05
    assert c3.safe_radii[0] == pytest.approx(0.1)
    np.testing.assert_array_equal(c3.initial_broadcast_velocities, [[1, 0], [1, 0]])
    assert make_scenario("case2.1").leader.curved and not straight.leader.curved


def test_unreachable_robot_is_named():
    with pytest.raises(ValueError, match=r"cannot reach robot_2\b"):
        _base(adjacency=[[0, 0, 0], [1, 0, 0], [0, 0, 0]])
    with pytest.raises(ValueError, match="robot_1, robot_2"):
        _base(adjacency=[[0, 0, 0], [0, 0, 1], [0, 1, 0]])
    # direction matters: robot_0 listening to robot_1 does not let the leader reach robot_1
    with pytest.raises(ValueError, match="robot_1"):
        validate_graph([[0, 1], [0, 0]], [1, 0])
    assert reachable_from_leader([[0, 0], [1, 0]], [1, 0]).all()


@pytest.mark.parametrize("kw, match", [
    (dict(adjacency=[[0, 1], [1, 0]]), "adjacency must be 3×3"),
    (dict(adjacency=[[0, -1, 0], [1, 0, 0], [0, 1, 0]]), "non-negative"),
    (dict(adjacency=[[1, 0, 0], [1, 0, 0], [0, 1, 0]]), "zero diagonal"),
    (dict(adjacency=[[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), "NaN"),
    (dict(leader_gains=[1, 0]), r"Scenario\.leader_gains must be a finite real array of shape 3 "
     r".*, got \[1, 0\] \(shape \(2,\)\)"),
    (dict(leader_gains=[-1, 0, 1]), "non-negative"),
    (dict(offsets=[[0, 0], [0, 1]]), r"offsets must be a finite real array of shape 3×2 "
     r".*, got \[\[0, 0\], \[0, 1\]\]"),
    (dict(initial_poses=[[0, 0], [1, 0], [2, 0]]), r"initial_poses must be a finite real array of shape n×3, "
     r"got \[\[0, 0\], .* \(shape \(3, 2\)\)"),
    (dict(initial_poses=[[0, 0, 0], [1, np.nan, 0], [2, 0, 0]]), r"initial_poses must be a finite real array "
     r"of shape n×3, got \[\[0, 0, 0\], \[1, nan, 0\].* \(NaN or inf\)"),
    (dict(dt=-0.1), r"Scenario\.dt must be a positive finite number, got -0\.1"),
    (dict(duration=0.01, dt=0.1), "at least one step"),
    (dict(robot_radius=-0.1), r"robot_radius must be a non-negative finite number, got -0\.1"),
    (dict(plant="hover"), "plant must be one of"),
    (dict(offsets_frame="body"), "offsets_frame"),
    (dict(obstacles=(Obstacle(1.05, 0.0, 0.1),)), r"robot_1 starts at \(1, 0\), inside the safe radius"),
    (dict(name=""), "name"),
])
def test_invalid_scenarios_name_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        _base(**kw)


def test_component_validation():
    with pytest.raises(ValueError, match="obstacle.radius"):
        Obstacle(0, 0, -1)
    with pytest.raises(ValueError, match="bounds.torque"):
        Bounds(torque=0)
    with pytest.raises(ValueError, match="leader.speed"):
        LeaderProfile(speed=float("nan"))
    with pytest.raises(TypeError, match="no field"):
        make_scenario("case3").with_(dtt=0.1)


def test_scenario_is_immutable_comparable_and_accepts_sparse():
    a = _base()
    b = _base(adjacency=sp.csr_matrix(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]])))
    assert a == b and hash(a) == hash(b)
    with pytest.raises(AttributeError):
        a.dt = 0.2
    assert a.with_(dt=0.05) != a
    np.testing.assert_array_equal(a.gamma, [[1, 0, 0], [-1, 1, 0], [0, -1, 1]])
    np.testing.assert_array_equal(a.laplacian, [[0, 0, 0], [-1, 1, 0], [0, -1, 1]])


def test_neighbour_table_padding():
    idx, w = neighbour_table([[0, 2, 3], [0, 0, 0], [1, 0, 0]], max_neighbours=3)
    np.testing.assert_array_equal(idx, [[1, 2, 0], [0, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(w, [[2, 3, 0], [0, 0, 0], [1, 0, 0]])
    with pytest.raises(ValueError, match="max_neighbours=1"):
        neighbour_table([[0, 2, 3], [0, 0, 0], [1, 0, 0]], max_neighbours=1)


def test_consensus_and_table_errors_match_the_definitions():
    rng = np.random.default_rng(0)
    n = 5
    a = rng.uniform(0, 1, (n, n)) * (rng.uniform(size=(n, n)) > 0.4)
    np.fill_diagonal(a, 0)
    b = rng.uniform(0, 1, n) * (rng.uniform(size=n) > 0.5)
    p, d = rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
    th = rng.uniform(-3, 3, n)
    pl = rng.normal(size=2)
    lap = graph_operator(a)
    e = consensus_error(p, d, pl, lap, b)
    t = table_error(p, th, d, lap)
    big = graph_operator(sp.csr_matrix(a))
    assert isinstance(lap, np.ndarray)
    np.testing.assert_allclose(disagreement(np.stack([p - d, p]), sp.csr_matrix(lap)),
                               np.stack([lap @ (p - d), lap @ p]), atol=1e-12)
    np.testing.assert_allclose(big, lap)
    for i in range(n):
        ref = sum(a[i, j] * ((p[i] - p[j]) - (d[i] - d[j])) for j in range(n))
        R = np.array([[math.cos(th[i]), -math.sin(th[i])], [math.sin(th[i]), math.cos(th[i])]])
        np.testing.assert_allclose(t[i], np.abs(R.T @ ref), atol=1e-12)
        np.testing.assert_allclose(e[i], ref + b[i] * ((p[i] - pl) - d[i]), atol=1e-12)
    # leading time axes broadcast
    e2 = consensus_error(np.stack([p, p]), d, np.stack([pl, pl]), lap, b)
    np.testing.assert_allclose(e2[1], e)
    np.testing.assert_allclose(iae(np.stack([t, 2 * t]), 0.1), 0.3 * t)


def test_inter_robot_distance_paths_agree():
    rng = np.random.default_rng(1)
    big = rng.uniform(0, 30, (2, 100, 2))
    brute = min(np.linalg.norm(big[k, i] - big[k, j]) for k in range(2) for i in range(100) for j in range(i))
    assert min_inter_robot_distance(big) == pytest.approx(brute)
    assert min_inter_robot_distance(big[:, :10]) == pytest.approx(
        min(np.linalg.norm(big[k, i] - big[k, j]) for k in range(2) for i in range(10) for j in range(i)))
    pts = rng.uniform(0, 10, (80, 2))
    dense = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(80) * 1e9
    np.testing.assert_array_equal(robot_contacts(pts, 0.3), (dense <= 0.6).any(axis=1))
    np.testing.assert_array_equal(robot_contacts(pts[:20], 0.3), (dense[:20, :20] <= 0.6).any(axis=1))


def test_episode_metrics_of_a_straight_drive():
    """Both case-3 robots drive with the leader at 1 m/s: formation held, robot_0 hits the obstacle."""
    env = formation_env.parallel_env(scenario="case3")
    log = run_episode(env, lambda obs: {a: np.array([1.0, 0.0]) for a in obs}, seed=0)
    m = episode_metrics(log)
    assert log.steps == 180 and log.poses.shape == (181, 2, 3)
    assert m["iae"]["robot_0"] == {"x": pytest.approx(0.0, abs=1e-12), "y": pytest.approx(0.0, abs=1e-12)}
    assert m["mean_consensus_error"] == pytest.approx(0.0, abs=1e-12)
    assert m["min_obstacle_distance"] == pytest.approx(0.0, abs=0.03)
    assert m["d_safe"] == pytest.approx(0.1)
    assert m["collisions"] == 1
    assert m["min_inter_robot_distance"] == pytest.approx(1.0)
    # standing still: formation error grows linearly, IAE = dt Σ |v t| per axis for robot pairs at rest
    log = run_episode(env, lambda obs: {a: np.zeros(2) for a in obs}, seed=0)
    m = episode_metrics(log)
    assert m["iae"]["robot_0"]["x"] == pytest.approx(0.0, abs=1e-12)
    assert m["mean_consensus_error"] > 1.0


def test_more_validation_edges():
    with pytest.raises(ValueError, match="whole number of steps"):
        _base(dt=0.3, duration=1.0)
    assert LeaderProfile(speed=np.float32(0.5)).speed == 0.5
    with pytest.raises(ValueError, match="leader.speed"):
        LeaderProfile(speed=True)
    with pytest.raises(ValueError, match="RobotParams.r"):
        formation_env.RobotParams(r=True)
    with pytest.raises(ValueError, match="max_neighbours"):
        formation_env.parallel_env(scenario="case3", max_neighbours=True)
    with pytest.raises(ValueError, match="render_width"):
        formation_env.parallel_env(scenario="case3", render_width=0)
    with pytest.raises(ValueError, match="options must be a dict"):
        formation_env.parallel_env(scenario="case3").reset(options="fast")


@pytest.mark.parametrize("radius", [0.01, 0.05, 0.3, 2.0])
def test_robot_contacts_grid_matches_brute_force(radius):
    rng = np.random.default_rng(int(radius * 100))
    pts = np.vstack([rng.uniform(-5, 5, (150, 2)), rng.normal(0.0, 0.05, (30, 2)),
                     np.stack(np.meshgrid(np.arange(6) * 2 * radius, [0.0]), -1).reshape(-1, 2)])
    dense = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts)) * 1e9
    np.testing.assert_array_equal(robot_contacts(pts, radius), (dense <= 2 * radius).any(axis=1))


def test_laplacians_use_row_sums_dense_and_sparse():
    # a directed, weighted graph: row sums (what robot i receives) differ from column sums
    from formation_env.graph import laplacian, pinned_laplacian

    rng = np.random.default_rng(7)
    for n in (4, 300):  # 300: graph_operator's CSR path
        a = rng.uniform(0.5, 2.0, (n, n)) * (rng.uniform(size=(n, n)) < min(0.5, 8 / n))
        np.fill_diagonal(a, 0)
        want = np.diag(a.sum(axis=1)) - a
        assert not np.allclose(a.sum(axis=1), a.sum(axis=0))
        np.testing.assert_allclose(laplacian(a), want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(laplacian(sp.csr_matrix(a)), want, rtol=0, atol=1e-12)
        op = graph_operator(a)
        assert sp.issparse(op) == (n > 256)
        np.testing.assert_allclose(op.toarray() if sp.issparse(op) else op, want, rtol=0, atol=1e-12)
        b = rng.uniform(0, 1, n)
        np.testing.assert_allclose(pinned_laplacian(a, b), want + np.diag(b), rtol=0, atol=1e-12)
    lap = laplacian([[0, 1, 0], [0, 0, 1], [1, 0, 0]])
    assert not np.signbit(lap[lap == 0]).any()  # no −0.0 entries


@pytest.mark.parametrize("n", [2, 3, 16, 17, 40])
def test_robot_contacts_and_pairs_match_brute_force_on_both_paths(n):
    # n ≤ 16: all pairwise distances; n > 16: the k-d tree
    from formation_env.metrics import CONTACT_DENSE_LIMIT, contact_pairs

    assert CONTACT_DENSE_LIMIT == 16
    rng = np.random.default_rng(n)
    pts = rng.uniform(0, 0.4 * np.sqrt(n), (n, 2))
    radius = 0.1
    pts[1] = pts[0] + [0.19, 0.0]  # one contact at least
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    close = (dist <= 2 * radius) & ~np.eye(n, dtype=bool)
    assert close[0, 1] and (n < 16 or not close.any(axis=1).all())
    np.testing.assert_array_equal(robot_contacts(pts, radius), close.any(axis=1))
    assert contact_pairs(pts, radius) == {(i, j) for i in range(n) for j in range(i + 1, n) if close[i, j]}
    assert not robot_contacts(pts, 0.0).any() and contact_pairs(pts, 0.0) == set()
    assert not robot_contacts(pts[:1], radius).any() and contact_pairs(pts[:1], radius) == set()
