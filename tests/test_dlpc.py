"""DLPC comparator: Jacobians, convergence, safety, permutation invariance, determinism, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import formation_env as fe
from baselines.dlpc import DLPCConfig, DLPCController, load_checkpoint, save_checkpoint
from baselines.dlpc.checkpoint import MAGIC
from baselines.dlpc.learner import error_jacobians, local_error, model_jacobians, model_step
from formation_env import make_scenario
from formation_env.generator import generate_scenario
from formation_env.rollout import episode_metrics, run_episode, table_errors

torch.set_num_threads(1)


def _fd(f, x, eps=1e-6):
    cols = []
    for k in range(x.numel()):
        dx = torch.zeros_like(x).reshape(-1)
        dx[k] = eps
        dx = dx.reshape(x.shape)
        cols.append((f(x + dx) - f(x - dx)) / (2 * eps))
    return torch.stack(cols, -1).reshape(*cols[0].shape, *x.shape)


@pytest.mark.slow
def test_autograd_jacobians_match_finite_differences():
    g = torch.Generator().manual_seed(3)
    n, K = 5, 3

    def r(*s):
        return torch.randn(*s, generator=g, dtype=torch.float64)

    x, u = r(n, 4), r(n, 2)
    xn, jx, ju = model_jacobians(x, u, 0.05, 0.11)
    for i in range(n):
        assert torch.allclose(xn[i], model_step(x[i], u[i], 0.05, 0.11))
        assert torch.allclose(jx[i], _fd(lambda xx: model_step(xx, u[i], 0.05, 0.11), x[i]), atol=1e-8)
        assert torch.allclose(ju[i], _fd(lambda uu: model_step(x[i], uu, 0.05, 0.11), u[i]), atol=1e-8)
    xs, xnb, xl = r(n, 4), r(n, K, 4), r(n, 4)
    a, b, w = r(n, K).abs(), r(n).abs(), r(n).abs() + 0.5
    d, delta = r(n, K, 2), r(n, 2)
    e, js, jn = error_jacobians(xs, xnb, xl, a, b, w, d, delta)
    assert js.shape == (n, 4, 4) and jn.shape == (n, K, 4, 4)
    for i in range(n):
        def f_self(xx, i=i):
            return local_error(xx, xnb[i], xl[i], a[i], b[i], w[i], d[i], delta[i])

        def f_nbr(xx, i=i):
            return local_error(xs[i], xx, xl[i], a[i], b[i], w[i], d[i], delta[i])

        assert torch.allclose(e[i], f_self(xs[i]))
        assert torch.allclose(js[i], _fd(f_self, xs[i]), atol=1e-7)
        assert torch.allclose(jn[i], _fd(f_nbr, xnb[i]).permute(1, 0, 2), atol=1e-7)


def _two_robot():
    return make_scenario("case3").with_(obstacles=(), initial_poses=((0.0, 1.0, 0.0), (-0.4, -0.3, 0.2)),
                                        duration=4.0)


@pytest.mark.parametrize("jacobians", ["exact", pytest.param("approx", marks=pytest.mark.slow)])  # approx: torch
def test_two_robots_converge_with_monitors_below_one(jacobians):
    sc = _two_robot()
    policy = DLPCController(sc, config=DLPCConfig(jacobians=jacobians))
    log = run_episode(fe.parallel_env(scenario=sc), policy, seed=0)
    err = np.linalg.norm(table_errors(log), axis=-1).mean(1)
    assert err[-10:].mean() < 0.3 * err[0]
    stats = policy.statistics()
    assert stats["steps"] == sc.steps
    assert 0 < stats["gamma_a_max"] < 1 and 0 < stats["gamma_c_max"] < 1
    assert stats["reinitialisations"] == 0


def test_case3_keeps_clear_of_the_obstacle_and_the_formation():
    # the defaults (Riccati initial weights; the paper's random ones violate d_safe for some seeds
    # with or without the coupling blocks, see docs/dlpc.md)
    sc = make_scenario("case3")
    policy = DLPCController(sc)
    log = run_episode(fe.parallel_env(scenario=sc), policy, seed=0)
    m = episode_metrics(log)
    assert m["min_obstacle_distance"] > m["d_safe"] and m["collisions"] == 0
    # the formation survives the obstacle: summed table IAE well below the 5–6 of a broken formation,
    # and the team stays with the leader
    total = sum(v["x"] + v["y"] for v in m["iae"].values())
    assert total < 2.0, m["iae"]
    assert m["mean_consensus_error"] < 0.35
    assert policy.statistics()["reinitialisations"] == 0


def test_linearised_error_model_and_riccati_gain():
    from baselines.dlpc.learner import linearised_error_model, riccati_solution

    tau, D, g, w, v = 0.05, 0.11, 2.0, 1.0, 1.0
    A, B = linearised_error_model(tau, D, g, w, v)
    A_expected = np.eye(4)
    A_expected[0, 3] = g * tau / w          # a speed error opens a longitudinal gap
    A_expected[1, 2] = g * tau * v / w      # a heading error opens a lateral gap
    B_expected = np.array([[-g * tau ** 2, 0.0], [0.0, -g * tau * D], [0.0, -w * tau], [-w * tau, 0.0]])
    np.testing.assert_allclose(A, A_expected, atol=1e-12)
    np.testing.assert_allclose(B, B_expected, atol=1e-12)
    cfg = DLPCConfig()
    P, K = riccati_solution(cfg, tau, D, g, w, v)
    assert np.all(np.linalg.eigvalsh(P) > 0)
    assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1.0   # the LQR gain stabilises every mode
    # the Riccati initial actor is that gain near e = 0
    sc = make_scenario("case3")
    pol = DLPCController(sc)
    e = torch.tensor([0.01, -0.02, 0.015, 0.01], dtype=torch.float64)
    z = torch.cat([e, torch.zeros(4, dtype=torch.float64)])
    u = pol.team.initial["Wa"][0] @ torch.tanh(z / 2)
    np.testing.assert_allclose(u.numpy(), -pol.riccati_gains[0] @ e.numpy(), rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("jacobians", ["exact", "approx"])
def test_closed_form_blocks_match_torch_func(jacobians):
    from baselines.dlpc.learner import error_space_blocks

    # the closed-form error-space blocks against the chain rule through torch.func Jacobians
    g = torch.Generator().manual_seed(7)
    n, K = 6, 2

    def r(*s):
        return torch.randn(*s, generator=g, dtype=torch.float64)

    X, u = r(n, 4), r(n, 2)
    nbr = torch.tensor([[(i + 1) % n, (i + 2) % n] for i in range(n)])
    a, b = r(n, K).abs() + 0.1, r(n).abs()
    w = torch.where(b > 0.5, b, torch.ones_like(b))
    d, delta, L = r(n, K, 2), r(n, 2), r(n, 4)
    e, Js, _ = error_jacobians(X, X[nbr], L, a, b, w, d, delta)
    Xn, jx, ju = model_jacobians(X, u, 0.05, 0.11)
    en, Jsn, _ = error_jacobians(Xn, Xn[nbr], L, a, b, w, d, delta)
    JxE = jx @ torch.linalg.inv(Js)
    A_ref, B_ref = Jsn @ JxE, Jsn @ ju
    A, B, J = error_space_blocks(X, u, e, en, Xn[:, 2], a.sum(1) + b, w, 0.05, 0.11)
    assert torch.allclose(A, A_ref[:, :2], atol=1e-10) and torch.allclose(B, B_ref[:, :2], atol=1e-10)
    assert torch.allclose(J, JxE[:, :2], atol=1e-10)
    # the heading and speed rows the closed form leaves implicit
    tail_A = torch.zeros(n, 2, 4, dtype=torch.float64)
    tail_A[:, 0, 2] = tail_A[:, 1, 3] = 1.0
    assert torch.allclose(A_ref[:, 2:], tail_A, atol=1e-12)
    assert torch.allclose(B_ref[:, 2:, :], torch.stack([torch.stack([0 * w, -0.05 * w], 1),
                                                         torch.stack([-0.05 * w, 0 * w], 1)], 1), atol=1e-12)
    # whole controllers: the closed form and torch.func give the same actions
    sc = generate_scenario(8, graph="random", plant="kinematic", seed=1, duration=1.0)
    runs = []
    for autodiff in (True, False):
        env = fe.parallel_env(scenario=sc)
        pol = DLPCController(sc, config=DLPCConfig(autodiff=autodiff, jacobians=jacobians))
        obs, _ = env.reset(seed=0)
        acts = []
        for _ in range(5):
            act = pol.act(obs)
            acts.append(np.stack([act[k] for k in sc.agents]))
            obs, *_ = env.step(act)
        runs.append(np.array(acts))
    np.testing.assert_allclose(runs[0], runs[1], rtol=1e-10, atol=1e-12)


def _permuted(sc, perm):
    inv = np.argsort(perm)
    A = sc.A[np.ix_(perm, perm)]
    return sc.with_(initial_poses=np.asarray(sc.initial_poses)[perm], offsets=sc.offsets_array[perm],
                    adjacency=A, leader_gains=sc.b[perm], metric_adjacency=A,
                    initial_broadcast_velocities=None if sc.initial_broadcast_velocities is None
                    else np.asarray(sc.initial_broadcast_velocities)[perm]), inv


def _actions(sc, steps):
    env = fe.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    pol = DLPCController(sc)
    out = []
    for _ in range(steps):
        act = pol.act(obs)
        out.append(np.stack([act[a] for a in sc.agents]))
        obs, *_ = env.step(act)
    return np.array(out)


def test_results_do_not_depend_on_robot_order():
    sc = generate_scenario(6, graph="ring", plant="kinematic", shape="circle", seed=2, duration=1.0)
    perm = np.array([3, 0, 5, 1, 4, 2])
    scp, _ = _permuted(sc, perm)
    a = _actions(sc, 6)
    b = _actions(scp, 6)
    np.testing.assert_allclose(b, a[:, perm], rtol=1e-9, atol=1e-9)


def test_deterministic_for_a_seed_and_seed_matters():
    sc = generate_scenario(4, graph="ring", plant="dynamic", seed=1, duration=1.0)
    a1, a2 = _actions(sc, 5), _actions(sc, 5)
    assert np.array_equal(a1, a2)
    assert np.all(np.abs(a1) <= sc.bounds.torque + 1e-12)
    w0 = DLPCController(sc, config=DLPCConfig(init="random", seed=0)).team.initial["Wa"]
    w1 = DLPCController(sc, config=DLPCConfig(init="random", seed=1)).team.initial["Wa"]
    assert not torch.equal(w0, w1)
    # the Riccati initial weights do not depend on the seed
    r0 = DLPCController(sc, config=DLPCConfig(seed=0)).team.initial["Wa"]
    r1 = DLPCController(sc, config=DLPCConfig(seed=1)).team.initial["Wa"]
    assert torch.equal(r0, r1)


def test_own_gain_modes_build_each_robots_own_block_from_its_riccati_gain():
    sc = generate_scenario(6, graph="random", seed=3, plant="kinematic")
    ric = DLPCController(sc, max_neighbours=4)
    ric_own = ric.team.initial["Wa"][:, :, :4]
    assert not torch.allclose(ric_own[0], ric_own[1:].mean(0))  # robots of different degree differ
    shared = {k: v.mean(0) + 0.01 for k, v in ric.team.initial.items()}  # one set for every robot

    def team(mode, online=True):
        return DLPCController(sc, weights=shared, online=online, max_neighbours=4,
                              config=DLPCConfig(own_gain=mode))

    res = team("residual")
    init = res.team.initial
    # "residual": each robot's own actor block is its Riccati gain plus the shared residual ...
    torch.testing.assert_close(init["Wa"][:, :, :4], ric_own + shared["Wa"][:, :4])
    # ... and every other weight the shared one
    torch.testing.assert_close(init["Wa"][:, :, 4:], shared["Wa"][None, :, 4:].expand(sc.n, -1, -1))
    for k in ("ba", "Wc", "bc", "Wx", "Wcx"):
        torch.testing.assert_close(init[k], shared[k].expand(sc.n, *shared[k].shape))
    for k, v in res.shared_weights().items():  # the team's weights come back in the same form
        torch.testing.assert_close(v, shared[k])
    # "riccati": the Riccati gain alone; "shared": the shared block as it is
    torch.testing.assert_close(team("riccati").team.W["Wa"][:, :, :4], ric_own)
    torch.testing.assert_close(team("riccati").team.W["Wc"], init["Wc"])
    torch.testing.assert_close(team("shared").team.W["Wa"], shared["Wa"].expand(sc.n, -1, -1))
    # "auto" (the default): Riccati while learning online, the residual for a frozen actor
    assert DLPCController(sc, weights=shared, max_neighbours=4).own_gain == "riccati"
    torch.testing.assert_close(team("auto").team.W["Wa"], team("riccati").team.W["Wa"])
    torch.testing.assert_close(team("auto", online=False).team.W["Wa"], init["Wa"])
    assert DLPCConfig().training.own_gain == "residual"
    assert DLPCConfig(own_gain="shared").training.own_gain == "shared"
    # a new start after set_initial_weights follows the same rule
    res.set_initial_weights({k: v + 0.02 for k, v in shared.items()})
    res.reset()
    torch.testing.assert_close(res.team.W["Wa"][:, :, :4], ric_own + shared["Wa"][:, :4] + 0.02)
    torch.testing.assert_close(res.team.W["bc"], (shared["bc"] + 0.02).expand(sc.n, -1))


def test_online_actor_riccati_keeps_the_loaded_critic_and_each_robots_riccati_actor():
    sc = generate_scenario(6, graph="random", seed=3, plant="kinematic")
    ric = DLPCController(sc, max_neighbours=4)
    shared = {k: v.mean(0) + 0.01 for k, v in ric.team.initial.items()}
    cfg = DLPCConfig(online_actor="riccati")
    online = DLPCController(sc, weights=shared, max_neighbours=4, config=cfg)
    assert online.actor_start == "riccati"
    for k in ("Wa", "ba"):  # the actor: each robot's Riccati start
        torch.testing.assert_close(online.team.W[k], ric.team.initial[k])
    checkpoint_actor = DLPCController(sc, weights=shared, max_neighbours=4)  # the default: the loaded actor
    assert checkpoint_actor.actor_start == "checkpoint"
    assert not torch.allclose(checkpoint_actor.team.W["ba"], ric.team.initial["ba"])
    for k in ("Wc", "bc", "Wx", "Wcx"):  # the critic and force-field weights: the loaded ones
        torch.testing.assert_close(online.team.W[k], checkpoint_actor.team.W[k])
    frozen = DLPCController(sc, weights=shared, max_neighbours=4, config=cfg, online=False)
    assert frozen.actor_start == "checkpoint"  # a frozen actor is always the loaded one
    torch.testing.assert_close(frozen.team.W["Wa"],
                               DLPCController(sc, weights=shared, max_neighbours=4, online=False).team.W["Wa"])
    assert cfg.training.online_actor == "checkpoint" and cfg.training.own_gain == "residual"  # episodes learn it
    with pytest.raises(ValueError, match="online_actor"):
        DLPCConfig(online_actor="learned")


def test_a_checkpoints_own_block_is_read_as_it_was_saved(tmp_path):
    from baselines.dlpc import PRETRAINED_CASE3

    doc = load_checkpoint(PRETRAINED_CASE3)  # saved before own_gain existed: the gain itself
    assert DLPCConfig.from_dict(doc["config"]).own_gain == "shared"
    for config in (None, DLPCConfig(), DLPCConfig(own_gain="residual")):
        frozen = DLPCController("case3", weights=PRETRAINED_CASE3, online=False, config=config)
        torch.testing.assert_close(frozen.team.W["Wa"], doc["weights"]["Wa"].expand(2, -1, -1))
    # saved as a residual (the default): read as one under any config but "riccati"
    sc = generate_scenario(5, graph="random", seed=2, plant="kinematic")
    pol = DLPCController(sc, max_neighbours=4)
    path = save_checkpoint(tmp_path / "r.dlpc", pol.shared_weights(), config=pol.config, max_neighbours=4,
                           scenario_family="x", training_steps=1)
    ric_own = pol.team.initial["Wa"][:, :, :4]
    for config in (None, DLPCConfig(own_gain="shared"), DLPCConfig(own_gain="residual")):
        again = DLPCController(sc, weights=path, online=False, config=config, max_neighbours=4)
        torch.testing.assert_close(again.team.W["Wa"][:, :, :4], ric_own)


def test_feedforward_learns_nothing_from_a_team_that_turns_with_its_leader_on_its_slots():
    # every robot on its slot with the leader's heading, speed and yaw rate: with the feedforward the
    # predicted errors stay zero and the learning sweep changes no weight; without it the actor's zero
    # output (no yaw rate) makes errors to learn from (no input barrier: its gradient at u_L ≠ 0 is
    # not zero)
    sc = generate_scenario(3, graph="ring", plant="kinematic", seed=1)
    n = sc.n
    pose_l = np.array([1.0, -0.5, 0.4, 0.6])  # leader (p, θ, v)
    delta = sc.offsets_array
    X = np.column_stack([pose_l[:2] + delta, np.full(n, pose_l[2]), np.full(n, pose_l[3])])
    L = np.tile(pose_l, (n, 1))
    L[~(sc.b > 0), :2] = X[~(sc.b > 0), :2]  # (the unpinned robots' leader term is zero)
    UL = np.tile([0.0, 0.1], (n, 1))
    pol = DLPCController(sc, config=DLPCConfig(feedforward=True, safe=False, input_mu=0.0))
    nbr = pol.team.nbr.numpy()
    d = (delta[:, None, :] - delta[nbr]) * pol.team.mask.numpy()[..., None]
    empty = np.zeros((n, 0, 3)), np.zeros((n, 0))
    assert sc.leader.lookahead == sc.robot.D  # the leader's point C moves as the robots' do
    for ff in (True, False):
        pol = DLPCController(sc, config=DLPCConfig(feedforward=ff, safe=False, input_mu=0.0))
        before = {k: v.clone() for k, v in pol.team.W.items()}
        u, _ = pol.team.control_step(X, L, UL, d, delta, *empty)
        change = max(float((pol.team.W[k] - before[k]).abs().max()) for k in before)
        if ff:
            assert change < 1e-12
            np.testing.assert_allclose(u.numpy(), UL, atol=1e-12)
        else:
            assert change > 1e-6


def test_saved_configs_without_the_new_fields_run_as_they_were_saved():
    data = DLPCConfig().to_dict()
    for key in ("feedforward", "own_gain"):
        data.pop(key)
    old = DLPCConfig.from_dict(data)
    assert old.feedforward is False and old.own_gain == "shared"
    assert DLPCConfig().feedforward is True and DLPCConfig().own_gain == "auto"
    with pytest.raises(ValueError, match="own_gain"):
        DLPCConfig(own_gain="mean")
    with pytest.raises(ValueError, match="feedforward must be true or false"):
        DLPCConfig(feedforward=0.5)


def test_frozen_policy_acts_without_learning():
    sc = make_scenario("case3")
    pol = DLPCController(sc, online=False)
    env = fe.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    w = pol.team.W["Wa"].clone()
    pol.act(obs)
    assert torch.equal(w, pol.team.W["Wa"]) and pol.statistics()["steps"] == 0


def test_checkpoint_round_trip_and_errors(tmp_path):
    sc = make_scenario("case3")
    pol = DLPCController(sc, config=DLPCConfig(seed=5, own_gain="shared"))
    path = save_checkpoint(tmp_path / "c.dlpc", pol.shared_weights(), config=pol.config, max_neighbours=pol.k_model,
                           scenario_family="case3", training_steps=7)
    doc = load_checkpoint(path)
    assert doc["training_steps"] == 7 and doc["scenario_family"] == "case3" and doc["feature_size"] == 8
    again = DLPCController(sc, weights=path)
    assert again.config == pol.config
    for k, v in pol.shared_weights().items():
        assert torch.equal(again.team.initial[k], v)
    env = fe.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    a1, a2 = pol.act(obs), again.act(obs)
    for agent in sc.agents:
        np.testing.assert_array_equal(a1[agent], a2[agent])
    raw = path.read_bytes()
    (tmp_path / "t.dlpc").write_bytes(raw[:len(raw) // 2])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        load_checkpoint(tmp_path / "t.dlpc")
    bad = bytearray(raw)
    bad[-20] ^= 0xFF
    (tmp_path / "x.dlpc").write_bytes(bytes(bad))
    with pytest.raises(ValueError, match="corrupt"):
        DLPCController(sc, weights=tmp_path / "x.dlpc")
    (tmp_path / "h.dlpc").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a DLPC checkpoint"):
        load_checkpoint(tmp_path / "h.dlpc")
    (tmp_path / "e.dlpc").write_bytes(MAGIC)
    with pytest.raises(ValueError, match="truncated"):
        load_checkpoint(tmp_path / "e.dlpc")
    with pytest.raises(ValueError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.dlpc")
    # mismatched: a ring of 5 needs 2 neighbour slots, the case3 checkpoint has 1
    ring = generate_scenario(5, graph="ring", plant="kinematic", seed=0)
    with pytest.raises(ValueError, match="neighbour slots"):
        DLPCController(ring, weights=path)
    w = pol.shared_weights()
    w["Wc"] = torch.zeros(3, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="Wc"):
        save_checkpoint(tmp_path / "w.dlpc", w, config=pol.config, max_neighbours=1, scenario_family="case3",
                        training_steps=0)
    assert not (tmp_path / "w.dlpc").exists()


def test_padded_checkpoint_serves_smaller_neighbourhoods(tmp_path):
    ring = generate_scenario(5, graph="ring", plant="kinematic", seed=0)
    big = DLPCController(ring)
    path = save_checkpoint(tmp_path / "r.dlpc", big.shared_weights(), config=big.config, max_neighbours=2,
                           scenario_family=ring.name, training_steps=0)
    small = DLPCController(make_scenario("case3"), weights=path)
    assert small.k_obs == 1 and small.k_model == 2
    env = fe.parallel_env(scenario="case3")
    obs, _ = env.reset(seed=0)
    assert all(np.all(np.isfinite(v)) for v in small.act(obs).values())


def test_bad_config_values():
    with pytest.raises(ValueError, match="jacobians"):
        DLPCConfig(jacobians="hand")
    with pytest.raises(ValueError, match="horizon"):
        DLPCConfig(horizon=0)
    with pytest.raises(ValueError, match="unknown"):
        DLPCConfig.from_dict({"horizon": 3, "nope": 1})


def test_a_complete_graph_with_unpinned_robots_keeps_up():
    # case 1.2: complete graph, only robot_0 pinned; the default (coupling-free) critic target keeps
    # the team with the leader (with the coupling blocks it drives backwards; see DLPCConfig.coupling)
    sc = make_scenario("case1.2")
    log = run_episode(fe.parallel_env(scenario=sc, plant="kinematic"),
                      DLPCController(sc, plant="kinematic"), seed=0)
    m = episode_metrics(log)
    assert m["mean_consensus_error"] < 0.3 and m["collisions"] == 0
    advance = log.poses[-1, :, 0] - log.poses[0, :, 0]
    leader_advance = log.leader[-1][0] - log.leader[0][0]
    assert np.all(advance > 0.8 * leader_advance), (advance, leader_advance)


def test_two_robots_learning_online_catch_up_with_the_leader():
    # case 3 without the obstacle: both robots start at rest in formation, the leader at 1 m/s; the
    # online learner must close the initial lag (not drift behind), in x and in y
    sc = make_scenario("case3").with_(obstacles=(), duration=12.0)
    log = run_episode(fe.parallel_env(scenario=sc), DLPCController(sc), seed=0)
    from formation_env.rollout import consensus_errors

    err = np.linalg.norm(consensus_errors(log), axis=-1)      # [T, robots]
    assert err[:40].max() > 0.2                                # the start transient
    assert np.all(err[-20:] < 0.05), err[-20:]


def test_bad_observations_get_a_clear_error():
    env = fe.parallel_env(scenario="case3")
    obs, _ = env.reset(seed=0)
    policy = DLPCController("case3")
    with pytest.raises(ValueError, match="missing observation of robot_1"):
        policy.act({"robot_0": obs["robot_0"]})
    with pytest.raises(ValueError, match="same length"):
        policy.act({"robot_0": obs["robot_0"], "robot_1": obs["robot_1"][:-1]})
    with pytest.raises(ValueError, match="do not match"):
        policy.act({a: o[:-1] for a, o in obs.items()})
    bad = dict(obs)
    bad["robot_1"] = obs["robot_1"].copy()
    bad["robot_1"][3] = np.nan
    with pytest.raises(ValueError, match="robot_1 contains NaN"):
        policy.act(bad)
    assert all(np.isfinite(v).all() for v in policy.act(obs).values())  # still usable


def test_robots_sensed_nearby_become_barrier_slots_only_when_close():
    sc = make_scenario("case3").with_(initial_poses=((0.0, 1.0, 0.0), (0.3, 0.8, 0.0)), robot_radius=0.05)
    env = fe.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    policy = DLPCController(sc)
    _, X, _, _, _, _, obstacles, omask, _, _ = policy._parse(obs)
    m = policy.layout.obstacles
    assert obstacles.shape == (2, m + policy.layout.nearby, 3) and omask.shape == (2, m + policy.layout.nearby)
    # robot_1 is 0.36 m from robot_0: inside 2·0.05 + 0.05 + 0.5 m, so each is the other's barrier slot
    np.testing.assert_allclose(obstacles[0, m, :2], X[1, :2], atol=1e-6)
    np.testing.assert_allclose(obstacles[0, m, 2], 2 * 0.05 + 0.05)
    assert omask[0, m] == 1 and omask[1, m] == 1 and not omask[:, m + 1:].any()
    far = sc.with_(initial_poses=((0.0, 1.0, 0.0), (0.0, 0.0, 0.0)))  # 1 m apart: left alone
    _, _, _, _, _, _, _, omask, _, _ = DLPCController(far)._parse(fe.parallel_env(scenario=far).reset(seed=0)[0])
    assert not omask[:, m:].any()
    off = DLPCController(sc, robot_barrier=False)
    assert off._parse(obs)[6].shape[1] == m


def test_feedforward_brings_a_turning_team_closer_to_its_slots():
    # a curving leader: with R on u_i itself every robot pays for the yaw rate it shares with the leader
    # and holds an error against it; with the feedforward R weighs only u_i − u_L
    from formation_env.rollout import episode_metrics, run_episode

    sc = generate_scenario(3, graph="ring", leader="curved", plant="kinematic", seed=5, duration=20.0)
    final = {}
    for ff in (True, False):
        env = fe.parallel_env(scenario=sc)
        final[ff] = episode_metrics(run_episode(env, DLPCController(sc, config=DLPCConfig(feedforward=ff)),
                                                seed=0))["final_consensus_error"]
    assert final[True] < 0.7 * final[False]
