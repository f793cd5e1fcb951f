"""How the corrected consensus carries the leader's motion through a team: the leader relay, the lazy
velocity consensus and the pinning weight (controllers.leader, controllers.formation.mixed_drift)."""

import numpy as np
import pytest

import formation_env
from controllers.config import NMPCConfig
from controllers.formation import LocalData, mixed_drift
from controllers.leader import relay_estimate
from controllers.nmpc import ConsensusNMPC
from formation_env.generator import generate_scenario
from formation_env.rollout import episode_metrics, run_episode


def _path_relay(n: int, steps: int, leader, dt: float = 0.1):
    """Robots 0 … n−1 on a path, robot 0 observing ``leader(t)``; each step every robot reads its
    neighbours' previous estimates. Returns the (hops, estimate) of every robot after ``steps``."""
    known = [None] * n
    for k in range(steps):
        prev = list(known)
        for i in range(n):
            received = [prev[j] for j in (i - 1, i + 1) if 0 <= j < n and prev[j] is not None]
            known[i] = relay_estimate(leader(k * dt) if i == 0 else None, received, prev[i], dt)
    return known


def test_the_relay_delivers_a_constant_velocity_leader_exactly_after_as_many_steps_as_hops():
    n = 12

    def leader(t):
        return (1.0 + 0.4 * t, -2.0 + 0.3 * t, 0.4, 0.3)

    assert _path_relay(n, 5, leader)[8] is None  # 8 hops away: not reached after 5 steps
    steps = 40
    for i, (hops, est) in enumerate(_path_relay(n, steps, leader)):
        assert hops == i
        np.testing.assert_allclose(est, leader((steps - 1) * 0.1), atol=1e-12)


def test_an_accelerating_leader_is_tracked_to_second_order_in_the_delay():
    def leader(t):  # constant acceleration 0.2 m/s² along x
        return (0.1 * t * t, 0.0, 0.2 * t, 0.0)

    hops, est = _path_relay(6, 50, leader)[5]
    truth = leader(4.9)
    delay = hops * 0.1
    assert abs(est[0] - truth[0]) <= 0.5 * 0.2 * delay ** 2 + 1e-9
    assert abs(est[2] - truth[2]) == pytest.approx(0.2 * delay)


def test_the_relay_prefers_fewest_hops_and_averages_ties():
    a, b, c = (0.0, 0.0, 1.0, 0.0), (2.0, 0.0, 1.0, 0.0), (9.0, 9.0, 0.0, 0.0)
    hops, est = relay_estimate(None, [(1, a), (1, b), (3, c)], (2, c), 0.1)
    assert hops == 2
    np.testing.assert_allclose(est, (1.1, 0.0, 1.0, 0.0))
    assert relay_estimate((5.0, 5.0, 0.0, 0.0), [(0, a)], None, 0.1) == (0, (5.0, 5.0, 0.0, 0.0))
    assert relay_estimate(None, [], None, 0.1) is None


def test_mixed_drift_keeps_eq_41_at_one_and_mixes_in_the_own_velocity():
    data = LocalData(e=np.zeros(2), h=np.array([-1.2, 0.6]), g=3.0, position=np.zeros(2))
    assert mixed_drift(data, (0.5, 0.5), 1.0) is data
    mixed = mixed_drift(data, (0.5, -0.1), 0.5)
    # velocity reference (−h + z)/g at z = 0: half the neighbours' mean, half the own velocity
    np.testing.assert_allclose(-mixed.h / data.g, 0.5 * (-data.h / data.g) + 0.5 * np.array([0.5, -0.1]))


def test_the_lazy_velocity_iteration_has_no_antiphase_mode_on_an_even_ring():
    n = 8
    a = np.zeros((n, n))
    for i in range(n):
        a[i, (i + 1) % n] = a[i, (i - 1) % n] = 1.0
    jacobi = a / a.sum(axis=1, keepdims=True)
    assert np.linalg.eigvals(jacobi).real.min() == pytest.approx(-1.0)  # bipartite: v_i alternates for ever
    lazy = 0.5 * jacobi + 0.5 * np.eye(n)
    assert np.linalg.eigvals(lazy).real.min() >= -1e-12


def test_consensus_options_are_validated():
    for bad in ({"velocity_mixing": 0.0}, {"velocity_mixing": 1.5}, {"velocity_mixing": float("nan")},
                {"pinning": "all"}, {"leader_relay": "yes"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            NMPCConfig.build("kinematic", **bad)
    for bad in ({"velocity_mixing": 0.5}, {"pinning": "degree"}, {"leader_relay": True}):
        with pytest.raises(ValueError, match="seed"):
            NMPCConfig.build("kinematic", profile="seed", solver="ipopt", **bad)
    seed = NMPCConfig.build("kinematic", profile="seed", solver="ipopt")
    assert (seed.velocity_mixing, seed.pinning, seed.leader_relay) == (1.0, "scenario", False)


def _final_errors(sc, **options):
    env = formation_env.parallel_env(scenario=sc)
    ctl = ConsensusNMPC(sc, **options)
    m = episode_metrics(run_episode(env, ctl, seed=0))
    assert m["collisions"] == 0 and m["min_obstacle_clearance"] >= -1e-3
    return m["final_consensus_error"], m["final_formation_error"]


@pytest.mark.slow
def test_a_large_ring_with_one_pinned_robot_keeps_up_with_a_fast_leader():
    # 16 robots on a ring, robot_0 alone hears a 1 m/s leader: averaging alone leaves the far side
    # metres behind after 15 s; the default (relay, lazy velocity consensus) is in formation
    sc = generate_scenario(16, shape="wedge", graph="ring", obstacles=0, leader="curved", seed=7,
                           plant="kinematic", speed=1.0, duration=15.0)
    assert int((sc.b > 0).sum()) == 1
    consensus, formation = _final_errors(sc)
    assert consensus < 0.05 and formation < 0.05
    _, averaged = _final_errors(sc, leader_relay=False, velocity_mixing=1.0)
    assert averaged > 10 * formation


def test_corrected_weighs_the_leader_like_all_the_neighbours():
    cfg = NMPCConfig.build("dynamic")
    assert cfg.pinning == "degree" and cfg.pinning_scale(5.0) == 5.0 and cfg.pinning_scale(0.0) == 1.0
    assert NMPCConfig.build("dynamic", pinning="scenario").pinning_scale(5.0) == 1.0


def test_a_complete_graph_stays_on_its_slots_with_degree_pinning():
    # 15 robots, every pair linked, robot_0 pinned: with the leader weighed 1 against 14 neighbours the
    # whole team swings about its slots in shape (Eq. 38's error hides it); degree pinning holds it there
    sc = generate_scenario(15, shape="line", graph="complete", obstacles=0, leader="straight", seed=11,
                           plant="kinematic", speed=0.5, duration=20.0)
    consensus, formation = _final_errors(sc)
    assert consensus < 0.05 and formation < 0.02
    consensus_b, formation_b = _final_errors(sc, pinning="scenario")
    assert consensus_b < 0.05 and formation_b > 2 * formation
