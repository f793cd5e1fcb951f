"""The imperfect world: communication (loss, delay, range), sensing noise, disturbances, and the
controllers' channel and estimator that follow them."""

import math

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

import formation_env
from controllers.channel import Message, MessageChannel
from controllers.nmpc import ConsensusNMPC
from formation_env import Scenario, make_scenario
from formation_env.comms import CommsModel, LinkState
from formation_env.disturbance import Disturbance, DisturbanceProcess
from formation_env.rollout import episode_metrics, run_episode
from formation_env.scenario_io import scenario_from_toml, scenario_to_toml
from formation_env.sensing import SensingModel
from formation_env.world import world_model

EVERYTHING = dict(comms=dict(loss="gilbert_elliott", burst_enter=0.1, burst_exit=0.5, delay=1, delay_jitter=2,
                             range=4.0, max_age=1.0),
                  sensing=dict(position_std=0.01, heading_std=0.01, velocity_std=0.01, yaw_rate_std=0.02,
                               relative_std=0.01, relative_velocity_std=0.01, position_bias=[0.001, -0.002]),
                  disturbance=dict(kind="random", value=[0.01, 0.01], correlation_time=0.5))


def _links(model, n_links=400, seed=0):
    state = LinkState(model, np.arange(n_links) % 7, np.arange(n_links) % 5, 1, 0.1)
    state.reset(np.random.default_rng(seed))
    return state


def _run(state, steps, payload=None, positions=None):
    """Step ``state`` ``steps`` times; the payload of step k is k (one column)."""
    sent = []
    for k in range(steps):
        p = np.full((5, 1), float(k)) if payload is None else payload(k)
        pos = np.zeros((7, 2)) if positions is None else positions(k)
        state.step(p, pos[:5], pos)
        sent.append(~state.dropped)
    return np.array(sent)


# ------------------------------------------------------------------------------------------ links
def test_bernoulli_loss_matches_its_rate():
    p = 0.2
    sent = _run(_links(CommsModel(loss="bernoulli", loss_rate=p)), 250)
    n = sent.size
    assert abs((1 - sent.mean()) - p) < 4 * math.sqrt(p * (1 - p) / n)


def test_gilbert_elliott_loss_rate_and_burst_length():
    model = CommsModel(loss="gilbert_elliott", burst_enter=0.05, burst_exit=0.25, loss_good=0.0, loss_bad=1.0)
    lost = ~_run(_links(model), 1000)
    assert model.mean_loss == pytest.approx(0.05 / 0.3)
    assert abs(lost.mean() - model.mean_loss) < 0.01
    # loss_bad = 1 and loss_good = 0: a burst of losses is a stay in the bad state, of mean length 1 / exit
    runs = []
    for column in lost.T:
        edges = np.diff(np.concatenate([[0], column.astype(int), [0]]))
        runs += list(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1))
    assert np.mean(runs) == pytest.approx(1 / 0.25, rel=0.05)


def test_delay_arrives_exactly_k_steps_late():
    state = _links(CommsModel(delay=3), n_links=10)
    for k in range(12):
        state.step(np.full((5, 1), float(k)), np.zeros((5, 2)), np.zeros((7, 2)))
        if k < 3:
            assert not state.has.any()
        else:
            assert state.has.all() and (state.held[:, 0] == k - 3).all() and (state.age == 3).all()
            assert state.delivered.all()


def test_jittered_delays_never_replace_a_newer_message():
    state = _links(CommsModel(delay=1, delay_jitter=4), n_links=50)
    last = np.full(50, -1.0)
    ages = set()
    for k in range(200):
        state.step(np.full((5, 1), float(k)), np.zeros((5, 2)), np.zeros((7, 2)))
        held = np.where(state.has, state.held[:, 0], -1.0)
        assert (held >= last).all()  # the held message only gets newer
        assert (state.age[state.has] <= 5).all() and (state.age[state.has] >= 1).all()
        ages |= set(state.age[state.has].tolist())
        last = held
    assert ages == {1, 2, 3, 4, 5}


def test_range_limited_links_appear_and_vanish_with_the_distance():
    model = CommsModel(range=2.0)
    state = LinkState(model, np.array([0]), np.array([0]), 1, 0.1)
    state.reset(np.random.default_rng(0))
    distance = [1.0, 1.9, 2.1, 3.0, 1.5]
    for k, d in enumerate(distance):
        state.step(np.array([[float(k)]]), np.array([[0.0, 0.0]]), np.array([[d, 0.0]]))
        assert state.in_range[0] == (d <= 2.0)
        assert state.delivered[0] == (d <= 2.0)
    assert state.held[0, 0] == 4 and state.age[0] == 0
    assert state.counts["out_of_range"] == 2


def test_max_age_forgets_old_messages():
    state = LinkState(CommsModel(range=1.0, max_age=0.25), np.array([0]), np.array([0]), 1, 0.1)
    state.reset(np.random.default_rng(0))
    state.step(np.array([[0.0]]), np.zeros((1, 2)), np.zeros((1, 2)))
    for k in range(1, 4):  # out of range: the message ages 1, 2, then is forgotten at 3 steps > 0.25 s
        state.step(np.array([[float(k)]]), np.zeros((1, 2)), np.array([[5.0, 0.0]]))
        assert state.has[0] == (k <= 2)


@pytest.mark.parametrize("table, message", [
    (dict(loss="lossy"), "comms.loss must be one of"),
    (dict(loss_rate=1.5, loss="bernoulli"), "comms.loss_rate must be a finite number in"),
    (dict(loss_rate=0.2), "loss_rate = 0.2 is used only with loss = 'bernoulli'"),
    (dict(delay=-1), "comms.delay must be an integer >= 0"),
    (dict(range=0.0), "comms.range must be a positive"),
    (dict(burst_exit=0.0, loss="gilbert_elliott"), "comms.burst_exit"),
    (dict(burst_enter=0.1), "comms.burst_enter = 0.1 is used only with loss = 'gilbert_elliott'"),
    (dict(dealy=1), "unknown key 'dealy' in"),
])
def test_bad_comms_tables_are_refused_by_name(table, message):
    with pytest.raises(ValueError, match=message):
        world_model("comms", table)


# ------------------------------------------------------------------------------------ env messages
def test_env_neighbour_slots_carry_the_delayed_message_and_its_age():
    env = formation_env.parallel_env(scenario="case1.2", comms=dict(delay=2))
    lay, dt = env.layout, env.scenario.dt
    obs, _ = env.reset(seed=0)
    history = [(env.poses[:, :2], env.offsets)]
    rng = np.random.default_rng(0)
    i = 0
    j = int(env.scenario.neighbours()[0][i, 0])
    for k in range(1, 8):
        obs, *_ = env.step({a: rng.uniform(-0.2, 0.2, 2) for a in env.agents})
        history.append((env.poses[:, :2], env.offsets))
        o = obs[f"robot_{i}"]
        mask = o[lay.field("neighbour", "mask", 0).start]
        if k < 2:
            assert mask == 0 and o[lay.neighbour_ages.start] == 0
            continue
        assert mask == 1
        p_j = history[k - 2][0][j]
        rel = o[lay.field("neighbour", "relative_position", 0)]
        np.testing.assert_allclose(rel, p_j - env.poses[i, :2], atol=1e-5)
        assert o[lay.neighbour_ages.start] == pytest.approx(2 * dt)
        assert o[lay.leader_age] == pytest.approx(2 * dt)


def test_a_comms_model_that_changes_nothing_gives_the_ideal_observations():
    ideal = formation_env.parallel_env(scenario="case3")
    world = formation_env.parallel_env(scenario="case3", comms=CommsModel())
    a, _ = ideal.reset(seed=1)
    b, _ = world.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(20):
        for agent in a:
            np.testing.assert_allclose(b[agent][:ideal.layout.size], a[agent], atol=1e-6)
            assert not b[agent][ideal.layout.size:].any()  # every age 0
        actions = {x: rng.uniform(-0.5, 0.5, 2) for x in ideal.agents}
        a, *_ = ideal.step(actions)
        b, *_ = world.step(actions)


def test_infos_and_metrics_report_deliveries():
    env = formation_env.parallel_env(scenario="case1.2", comms=dict(loss="bernoulli", loss_rate=0.3))
    obs, infos = env.reset(seed=0)
    rng = np.random.default_rng(0)
    drops = 0
    for _ in range(50):
        obs, _, _, _, infos = env.step({a: rng.uniform(-0.1, 0.1, 2) for a in env.agents})
        for a in env.possible_agents:
            msg = infos[a]["messages"]
            assert len(msg["senders"]) == len(msg["delivered"]) == len(msg["dropped"]) == len(msg["age"])
            drops += sum(msg["dropped"])
    stats = env.comms_statistics()
    assert stats["posted"] == 51 * (env.scenario.A_sparse.nnz + int((env.scenario.b > 0).sum()))
    assert stats["delivery_ratio"] == pytest.approx(stats["delivered"] / stats["posted"])
    assert 0.55 < stats["delivery_ratio"] < 0.85 and drops > 0
    log = run_episode(env, lambda o: {a: np.zeros(2) for a in o}, seed=0)
    m = episode_metrics(log)
    assert 0.55 < m["delivery_ratio"] < 0.85 and m["leader_unreachable_s"] == 0.0
    assert "delivery_ratio" not in episode_metrics(run_episode(formation_env.parallel_env(scenario="case1.2"),
                                                               lambda o: {a: np.zeros(2) for a in o}, seed=0))


def test_a_team_out_of_range_is_cut_off_from_the_leader():
    sc = make_scenario("case3")
    env = formation_env.parallel_env(scenario=sc, comms=dict(range=0.5))
    log = run_episode(env, lambda o: {a: np.zeros(2) for a in o}, seed=0)
    m = episode_metrics(log)
    assert m["leader_unreachable_s"] == pytest.approx(log.steps * sc.dt)  # every step
    wide = episode_metrics(run_episode(formation_env.parallel_env(scenario=sc, comms=dict(range=100.0)),
                                       lambda o: {a: np.zeros(2) for a in o}, seed=0))
    assert wide["leader_unreachable_s"] == 0.0 and wide["delivery_ratio"] == 1.0


# ----------------------------------------------------------------------------------------- sensing
def test_sensing_noise_has_the_configured_moments():
    sens = SensingModel(position_std=0.05, heading_std=0.02, velocity_std=0.03, position_bias=(0.01, -0.02))
    env = formation_env.parallel_env(scenario="case1.2", sensing=sens)
    obs, _ = env.reset(seed=0)
    err = []
    for _ in range(400):
        truth = env.poses
        o = np.array([obs[a] for a in env.possible_agents])
        err.append(np.column_stack([o[:, 0] - truth[:, 0], o[:, 1] - truth[:, 1],
                                    np.arctan2(o[:, 3], o[:, 2]) - truth[:, 2],
                                    o[:, 4] - env.velocities[:, 0]]))
        obs, *_ = env.step({a: np.zeros(2) for a in env.agents})
    err = np.concatenate(err)
    n = len(err)
    for col, mean, std in ((0, 0.01, 0.05), (1, -0.02, 0.05), (2, 0.0, 0.02), (3, 0.0, 0.03)):
        assert abs(err[:, col].mean() - mean) < 4 * std / math.sqrt(n), col
        assert err[:, col].std() == pytest.approx(std, rel=0.05), col


def test_obstacle_measurements_are_noisy_around_the_truth():
    env = formation_env.parallel_env(scenario="case3", sensing=dict(relative_std=0.04))
    lay = env.layout
    rel = lay.field("obstacle", "relative_position", 0)
    obs, _ = env.reset(seed=0)
    errs = []
    while env.agents:
        centre = env.scenario.obstacle_array[0, :2]
        errs.append(obs["robot_0"][rel] - (centre - env.poses[0, :2]))
        obs, *_ = env.step({a: np.zeros(2) for a in env.agents})
    errs = np.array(errs)
    assert np.abs(errs.mean(0)).max() < 0.01 and errs.std(0) == pytest.approx([0.04, 0.04], rel=0.12)


# ------------------------------------------------------------------------------------ disturbances
def test_a_constant_disturbance_moves_a_robot_that_stands_still():
    env = formation_env.parallel_env(scenario="case3", disturbance=dict(kind="constant", value=[0.1, 0.0]))
    env.reset(seed=0)
    start = env.poses
    for _ in range(10):
        env.step({a: np.zeros(2) for a in env.agents})
    travelled = np.linalg.norm(env.poses[:, :2] - start[:, :2], axis=1)
    np.testing.assert_allclose(travelled, 0.1 * 10 * env.scenario.dt, rtol=1e-9)
    np.testing.assert_allclose(env.last_action, 0.0)  # the action is the robot's own, the push is not


def test_random_disturbance_is_an_ou_process_of_the_configured_law():
    model = Disturbance(kind="random", value=(0.2, 0.05), correlation_time=0.5)
    proc = DisturbanceProcess(model, 200, 0.1)
    proc.reset(np.random.default_rng(0))
    d = np.array([proc.at(k).copy() for k in range(400)])
    np.testing.assert_allclose(d.std(axis=(0, 1)), [0.2, 0.05], rtol=0.05)
    lag = np.mean(d[1:, :, 0] * d[:-1, :, 0]) / np.mean(d[:, :, 0] ** 2)
    assert lag == pytest.approx(math.exp(-0.1 / 0.5), abs=0.02)


def test_sinusoidal_disturbance_and_its_phases():
    model = Disturbance(kind="sinusoidal", value=(0.1, 0.0), frequency=2.0)
    proc = DisturbanceProcess(model, 3, 0.1)
    proc.reset(np.random.default_rng(0))
    phase = proc._phase
    np.testing.assert_allclose(proc.at(7)[:, 0], 0.1 * np.sin(2.0 * 0.7 + phase))
    assert len(set(np.round(phase, 6))) == 3
    fixed = DisturbanceProcess(Disturbance(kind="sinusoidal", value=(0.1, 0.0), random_phase=False), 3, 0.1)
    np.testing.assert_allclose(fixed.at(0), 0.0)


# ------------------------------------------------------------------------- every feature at once
def _episode(seed, **world):
    env = formation_env.parallel_env(scenario="case1.2", **world)
    rng = np.random.default_rng(5)
    obs, infos = env.reset(seed=seed)
    out = [obs]
    while env.agents:
        obs, rew, *_ = env.step({a: rng.uniform(-0.1, 0.1, 2) for a in env.agents})
        out += [obs, rew]
    return out, env.poses


def test_full_episodes_are_deterministic_with_every_feature_on():
    a, pa = _episode(3, **EVERYTHING)
    b, pb = _episode(3, **EVERYTHING)
    c, pc = _episode(4, **EVERYTHING)
    assert np.array_equal(pa, pb) and not np.array_equal(pa, pc)
    for x, y in zip(a, b):
        for k in x:
            assert np.array_equal(x[k], y[k])


def test_the_world_models_leave_the_start_poses_alone():
    env = formation_env.parallel_env(scenario="case1.2", start_noise=0.05, **EVERYTHING)
    ideal = formation_env.parallel_env(scenario="case1.2", start_noise=0.05)
    env.reset(seed=9)
    ideal.reset(seed=9)
    np.testing.assert_array_equal(env.poses, ideal.poses)


@pytest.mark.parametrize("plant", ["dynamic", "kinematic"])
def test_pettingzoo_checks_pass_with_every_feature_on(plant):
    parallel_api_test(formation_env.parallel_env(scenario="case1.2", plant=plant, max_cycles=200, **EVERYTHING),
                      num_cycles=300)
    api_test(formation_env.env(scenario="case1.2", plant=plant, max_cycles=100, **EVERYTHING), num_cycles=200)
    parallel_seed_test(lambda: formation_env.parallel_env(scenario="case1.2", plant=plant, max_cycles=100,
                                                          **EVERYTHING))


def test_world_tables_round_trip_through_toml():
    sc = make_scenario("case1.2").with_(**{k: world_model(k, v) for k, v in EVERYTHING.items()})
    back = scenario_from_toml(scenario_to_toml(sc))
    assert back == sc
    assert back.comms.delay_jitter == 2 and back.sensing.position_bias == (0.001, -0.002)
    text = scenario_to_toml(sc).replace("[comms]", "[comms]\nspeed = 3")
    with pytest.raises(ValueError, match=r"unknown key 'speed' in \[comms\]"):
        scenario_from_toml(text, "bad.toml")
    assert make_scenario("case1.2").ideal_world and not sc.ideal_world


def test_unknown_env_options_still_raise():
    with pytest.raises(TypeError, match="unknown option"):
        formation_env.parallel_env(scenario="case3", comm=dict(delay=1))
    with pytest.raises(ValueError, match="Scenario.sensing must be None or a SensingModel"):
        make_scenario("case3").with_(sensing=dict(position_std=0.1))


# ------------------------------------------------------------------------------ the controllers
def test_channel_hands_out_the_message_of_the_given_age():
    ch = MessageChannel(np.array([[0, 1], [0, 0]]), memory=3)
    for step in range(4):
        ch.post(Message.make(0, step, (step, 0), (0, 0), (0, 0)))
        ch.post(Message.make(1, step, (10 + step, 0), (0, 0), (0, 0)))
        ages = [[2 if step >= 2 else -1], []]
        ch.exchange(ages)
        box = ch.inbox(0)
        if step < 2:
            assert box == {}
        else:
            assert box[1].step == step - 2 and box[1].position == (10 + step - 2, 0)
    with pytest.raises(ValueError, match="no longer has"):
        ch.post(Message.make(0, 4, (0, 0), (0, 0), (0, 0)))
        ch.post(Message.make(1, 4, (0, 0), (0, 0), (0, 0)))
        ch.exchange([[4], []])
    with pytest.raises(ValueError, match="list 2 ages for its 1 in-neighbours"):
        ch.exchange([[0, 0], []])


def test_nmpc_follows_the_env_deliveries():
    env = formation_env.parallel_env(scenario="case3", comms=dict(delay=2, loss="bernoulli", loss_rate=0.3))
    policy = ConsensusNMPC(env.scenario)
    obs, _ = env.reset(seed=0)
    policy.reset()
    for step in range(15):
        actions = policy.act(obs)
        for i in range(env.n):
            box = policy.channel.inbox(i)
            o = obs[f"robot_{i}"]
            for s, j in enumerate(policy.channel.in_neighbours(i)):
                has = o[env.layout.field("neighbour", "mask", s).start] > 0
                assert (j in box) == has
                if has:  # the message posted as many steps ago as the env says
                    age = round(float(o[env.layout.neighbour_ages.start + s]) / env.scenario.dt)
                    assert box[j].step == step - age and age >= 2
        obs, *_ = env.step(actions)


def test_nmpc_stays_safe_with_twenty_percent_loss():
    env = formation_env.parallel_env(scenario="case3", comms=dict(loss="bernoulli", loss_rate=0.2))
    m = episode_metrics(run_episode(env, ConsensusNMPC(env.scenario), seed=0))
    assert m["min_obstacle_clearance"] >= 0 and m["collisions"] == 0
    assert m["final_consensus_error"] < 0.05


def test_delay_compensation_removes_the_lag_of_a_delayed_team():
    sc = make_scenario("case3").with_(comms=CommsModel(delay=2))
    errors, stats = {}, {}
    for on in (True, False):
        env = formation_env.parallel_env(scenario=sc)
        policy = ConsensusNMPC(sc, delay_compensation=on)
        errors[on] = episode_metrics(run_episode(env, policy, seed=0))["final_consensus_error"]
        stats[on] = policy.statistics()
    assert errors[True] < 0.01 < errors[False]
    # until the first messages arrive the robots hold still: waits, not failed solves
    assert stats[True]["waits"] == 2 * sc.n and stats[True]["failures"] == 0
    assert stats[True]["solves"] == env.max_cycles * sc.n - stats[True]["waits"]


def test_the_ekf_estimator_beats_the_raw_measurement_in_closed_loop():
    sens = SensingModel(position_std=0.02, heading_std=0.03, velocity_std=0.02, yaw_rate_std=0.05)
    sc: Scenario = make_scenario("case1.2").with_(sensing=sens)
    final = {}
    for est in ("none", "ekf"):
        env = formation_env.parallel_env(scenario=sc)
        final[est] = episode_metrics(run_episode(env, ConsensusNMPC(sc, estimator=est), seed=0))
    assert final["ekf"]["final_consensus_error"] < 0.5 * final["none"]["final_consensus_error"]
    with pytest.raises(ValueError, match="NMPCConfig.estimator must be one of"):
        ConsensusNMPC(sc, estimator="kalman")


def test_a_max_age_shorter_than_the_delay_is_refused():
    with pytest.raises(ValueError, match="comms.max_age = 0.1 s is shorter than the delay of 3 steps"):
        formation_env.parallel_env(scenario="case3", comms=dict(delay=3, max_age=0.1))


def test_teams_without_links_run_in_an_imperfect_world():
    from benchmarks.policies import no_consensus

    sc = no_consensus(make_scenario("case3"))
    for world in (dict(comms=dict(delay=1)), dict(sensing=dict(position_std=0.01))):
        env = formation_env.parallel_env(scenario=sc, max_neighbours=2, **world)
        obs, _ = env.reset(seed=0)
        obs, *_ = env.step({a: np.zeros(2) for a in env.agents})
        lay = env.layout
        assert all(o[lay.neighbour_block].sum() == 0 for o in obs.values())


def test_dlpc_exchanges_only_what_the_env_delivers_this_step():
    from baselines.dlpc.controller import DLPCController

    ideal, perfect = (make_scenario("case1.2").with_(comms=c) for c in (None, CommsModel()))
    poses = []
    for sc in (ideal, perfect):  # a model that delivers everything at once changes nothing, bit for bit
        poses.append(run_episode(formation_env.parallel_env(scenario=sc), DLPCController(sc), seed=0).poses)
    assert np.array_equal(poses[0], poses[1])
    sc = make_scenario("case1.2").with_(comms=CommsModel(loss="bernoulli", loss_rate=0.4))
    env = formation_env.parallel_env(scenario=sc)
    policies = {b: DLPCController(sc, backend=b) for b in ("native", "torch")}
    obs, _ = env.reset(seed=0)
    dropped = 0
    for _ in range(30):
        actions = {b: p.act(obs) for b, p in policies.items()}
        team = policies["native"].team
        for i in range(env.n):  # the learner's links this step: the slots whose message arrived now
            o = obs[f"robot_{i}"]
            order = policies["native"]._slot_mask_cols[i]
            fresh = (o[order] > 0) & (o[policies["native"]._slot_age_cols[i]] == 0)
            graph = team._graph[0].numpy()[i, :len(fresh)]
            np.testing.assert_array_equal(team.mask.numpy()[i, :len(fresh)], fresh * graph)
            dropped += int((graph > fresh).sum())
        for a in env.agents:
            np.testing.assert_allclose(actions["native"][a], actions["torch"][a], atol=1e-9)
        obs, *_ = env.step(actions["native"])
    assert dropped > 10  # links did go down, and the learner followed
