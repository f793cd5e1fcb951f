"""DLPC's compiled observation parsing against the numpy parse it replaces, on generated teams."""

from __future__ import annotations

import numpy as np
import pytest

import formation_env as fe
from baselines.dlpc import PRETRAINED_FAMILY, DLPCController
from formation_env.generator import generate_scenario


def _both(ctl: DLPCController, obs: dict) -> tuple[tuple, tuple]:
    """The numpy and the compiled parse of ``obs`` from the controller's same state (the compiled
    one's state is kept)."""
    assert ctl._compiled_parse is not None
    keep = (None if ctl._leader_est is None else ctl._leader_est.copy(),
            None if ctl._speed is None else ctl._speed.copy())
    compiled, ctl._compiled_parse = ctl._compiled_parse, None
    try:
        ref = ctl._parse(obs) + (ctl._leader_est.copy(), None if ctl._speed is None else ctl._speed.copy())
    finally:
        ctl._compiled_parse = compiled
    ctl._leader_est, ctl._speed = keep
    got = ctl._parse(obs) + (ctl._leader_est, ctl._speed)
    return ref, got


TEAMS = [
    ("case3", {}),
    ("line-ring-kinematic", dict(n=4, shape="line", graph="ring", plant="kinematic", obstacles=1, seed=3)),
    ("crowded-random-dynamic", dict(n=9, shape="grid", graph="random", plant="dynamic", spacing=0.3,
                                    obstacles=2, seed=5, start_noise=0.05)),
    ("wedge-complete-curved", dict(n=6, shape="wedge", graph="complete", leader="curved", plant="kinematic",
                                   obstacles=3, seed=8)),
    ("one-robot", dict(n=1, plant="kinematic", obstacles=1, seed=2)),
    ("circle-random-20", dict(n=20, shape="circle", graph="random", plant="kinematic", spacing=0.4, seed=11,
                              obstacles=2)),
]


@pytest.mark.parametrize("name, kwargs", TEAMS, ids=[t[0] for t in TEAMS])
@pytest.mark.parametrize("weights", [None, PRETRAINED_FAMILY], ids=["riccati", "family-checkpoint"])
def test_compiled_parse_equals_numpy_along_an_episode(name, kwargs, weights):
    sc = "case3" if not kwargs else generate_scenario(**{"speed": 0.8, "duration": 10.0, **kwargs}, name=name)
    env = fe.parallel_env(scenario=sc)
    ctl = DLPCController(sc, weights=weights, plant=env.plant)
    obs, _ = env.reset(seed=4)
    steps = 0
    while env.agents and steps < 40:
        ref, got = _both(ctl, obs)
        assert len(ref) == len(got)
        for k, (a, b) in enumerate(zip(ref, got)):
            if a is None:
                assert b is None, k
                continue
            assert a.shape == b.shape, (k, a.shape, b.shape)
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-12, err_msg=f"output {k} at step {steps}")
        obs, *_ = env.step(ctl.act(obs))
        steps += 1
    assert steps >= 20


def test_compiled_parse_relays_the_leader_through_unpinned_robots():
    # a line graph: only robot_0 measures the leader, the others take their in-neighbours' previous
    # estimates (the first step their own heading and speed)
    sc = generate_scenario(5, shape="line", graph="ring", plant="kinematic", seed=1, duration=4.0)
    env = fe.parallel_env(scenario=sc)
    ctl = DLPCController(sc)
    assert (sc.b > 0).sum() == 1 and ctl._compiled_parse is not None
    obs, _ = env.reset(seed=0)
    first = ctl._parse(obs)
    X, L = first[1], first[2]
    unpinned = sc.b == 0
    np.testing.assert_array_equal(L[unpinned, 2], X[unpinned, 2])  # own heading at the first step
    ref, got = _both(ctl, obs)
    np.testing.assert_allclose(got[2], ref[2], rtol=0, atol=1e-12)


def test_communication_model_keeps_the_numpy_parse():
    sc = generate_scenario(3, plant="kinematic", seed=1, loss_rate=0.2, delay=1)
    assert DLPCController(sc)._compiled_parse is None
    assert DLPCController("case3", backend="torch")._compiled_parse is None
    assert DLPCController("case3")._compiled_parse is not None


def test_compiled_parse_pickles_with_its_controller_state():
    import pickle

    sc = generate_scenario(4, shape="line", graph="ring", plant="kinematic", seed=1, duration=4.0)
    env = fe.parallel_env(scenario=sc)
    ctl = DLPCController(sc)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(ctl.act(obs))
    parse = pickle.loads(pickle.dumps(ctl._compiled_parse))
    assert parse is not None
    args = (np.array([obs[a] for a in env.possible_agents]), ctl._leader_est.copy(), ctl._speed.copy())
    for got, want in zip(parse(*args), ctl._compiled_parse(*args)):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("plant", ["kinematic", "dynamic"])
def test_compiled_act_equals_numpys_along_an_episode(plant):
    # parse and output step compiled against the numpy ones: the same actions while both learn online
    # from the same observations (bit for bit where numpy's and the C library's sin, cos and atan2
    # agree, as on CPUs without AVX-512; to round-off elsewhere)
    sc = generate_scenario(5, shape="wedge", graph="random", plant=plant, seed=3, obstacles=2, speed=0.8,
                           duration=8.0)
    env = fe.parallel_env(scenario=sc)
    compiled, plain = DLPCController(sc), DLPCController(sc)
    plain._compiled_parse = None
    assert compiled._compiled_parse is not None
    obs, _ = env.reset(seed=2)
    while env.agents:
        a, b = compiled.act(obs), plain.act(obs)
        for agent in obs:
            np.testing.assert_allclose(a[agent], b[agent], rtol=0, atol=1e-9, err_msg=agent)
        obs, *_ = env.step(a)
    assert compiled.team.steps == plain.team.steps > 50
