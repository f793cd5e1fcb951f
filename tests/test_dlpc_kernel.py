"""The compiled DLPC sweep against the torch learner: same actions, weights and monitors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import formation_env as fe
from baselines.dlpc import DLPCConfig, DLPCController
from baselines.dlpc import learner as learner_module
from baselines.dlpc.kernel import MAX_COMPILED_SLOTS
from benchmarks.scale import ScaleConfig
from formation_env.generator import generate_scenario


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """torch on one thread while these tests run (the lockstep comparisons), restored after each."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _lockstep(sc, config, steps, plant=None, threads=None):
    """Run a torch and a compiled controller on the same observations (the torch one drives); the
    compiled one is held under the key ``"compiled"``."""
    pols = {b: DLPCController(sc, config=config, plant=plant, backend=b, threads=threads)
            for b in ("torch", "native")}
    pols["compiled"] = pols.pop("native")
    assert pols["torch"].team.backend == "torch" and pols["compiled"].team.backend == "native"
    env = fe.parallel_env(scenario=sc, plant=plant)
    obs, _ = env.reset(seed=0)
    worst = 0.0
    for _ in range(steps):
        acts = {b: p.act(obs) for b, p in pols.items()}
        for a in obs:
            worst = max(worst, float(np.abs(acts["torch"][a] - acts["compiled"][a]).max()))
        obs, *_ = env.step(acts["torch"])
    return pols, worst


def _assert_same(pols, worst, tol=1e-9):
    assert worst < tol
    wt, wc = pols["torch"].team.W, pols["compiled"].team.W
    for k in wt:
        assert torch.allclose(wt[k], wc[k], rtol=1e-8, atol=1e-10), k
    st, sc = pols["torch"].statistics(), pols["compiled"].statistics()
    for k in ("retries", "reinitialisations", "clamped_updates", "steps"):
        assert st[k] == sc[k], k
    for k in ("gamma_a_max", "gamma_c_max", "raw_gamma_a_max", "raw_gamma_c_max"):
        assert st[k] == pytest.approx(sc[k], rel=1e-8, abs=1e-14), k
    assert np.allclose(st["costs"], sc["costs"], rtol=1e-8)


@pytest.mark.parametrize("changes", [{}, {"coupling": True}, {"safe": False}, {"enforce_monitors": False},
                                     {"init": "random"}])
def test_compiled_sweep_matches_torch_on_case3(changes):
    pols, worst = _lockstep("case3", DLPCConfig(**changes), 25)
    _assert_same(pols, worst)


def test_coupling_blocks_change_what_is_learned():
    # coupling=True adds the neighbours' errors (C_ij) to the critic's target: same start, other weights
    runs = {}
    for coupling in (False, True):
        pols, worst = _lockstep("case3", DLPCConfig(coupling=coupling), 10)
        _assert_same(pols, worst)
        runs[coupling] = pols["compiled"]
    w_off, w_on = runs[False].shared_weights(), runs[True].shared_weights()
    assert all(torch.isfinite(w).all() for w in w_on.values())
    assert not torch.allclose(w_off["Wc"], w_on["Wc"], rtol=1e-6, atol=1e-9)
    assert runs[False].statistics()["costs"] != runs[True].statistics()["costs"]


def test_compiled_sweep_matches_torch_on_random_graph_with_empty_slots_and_obstacles():
    # unequal in-degrees (padded slots), unpinned robots (leader relay), two obstacle slots
    sc = generate_scenario(9, graph="random", obstacles=2, plant="kinematic", seed=4, duration=20.0)
    pols, worst = _lockstep(sc, DLPCConfig(), 15)
    assert pols["compiled"].team.mask.min() == 0  # some slots are padding
    _assert_same(pols, worst)


def test_compiled_sweep_matches_torch_on_a_dense_graph():
    # a complete graph of 17 robots: 16 neighbour slots, nz = 68 (the critic's products in the driver's loops)
    sc = generate_scenario(17, graph="complete", obstacles=1, plant="kinematic", seed=1, duration=10.0)
    pols, worst = _lockstep(sc, DLPCConfig(), 6)
    assert pols["compiled"].team.K == 16
    _assert_same(pols, worst)


def test_compiled_sweep_matches_torch_on_the_dynamic_plant():
    pols, worst = _lockstep("case1.2", DLPCConfig(), 10, plant="dynamic")
    _assert_same(pols, worst, tol=1e-7)  # torques are ≈100× the accelerations


def test_compiled_sweep_matches_torch_through_failures_and_reinitialisations():
    # a tiny error bound fails every sweep: retries, failure counts and re-initialisations
    pols, worst = _lockstep("case3", DLPCConfig(error_bound=0.05, max_failures=2), 6)
    assert pols["torch"].statistics()["retries"] > 0 and pols["torch"].statistics()["reinitialisations"] > 0
    _assert_same(pols, worst)


def test_compiled_policy_without_learning_matches_torch():
    pols = {b: DLPCController("case3", online=False, backend=b) for b in ("torch", "native")}
    env = fe.parallel_env(scenario="case3")
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        acts = {b: p.act(obs) for b, p in pols.items()}
        for a in obs:
            assert np.allclose(acts["torch"][a], acts["native"][a], atol=1e-12)
        obs, *_ = env.step(acts["native"])


def test_backend_choice_and_fallbacks(monkeypatch, caplog):
    assert learner_module.BACKENDS == ("native", "torch")
    assert DLPCController("case3").team.backend == "native"  # the default where it applies
    assert DLPCController("case3", backend="torch").team.backend == "torch"
    with caplog.at_level("INFO", logger=learner_module.__name__):
        assert DLPCController("case3", config=DLPCConfig(autodiff=True)).team.backend == "torch"
    assert "autodiff=True" in caplog.text  # why the torch learner runs
    assert DLPCController("case3", config=DLPCConfig(jacobians="approx")).team.backend == "torch"
    with pytest.raises(ValueError, match="backend must be one of 'native', 'torch'"):
        DLPCController("case3", backend="gpu")
    big = generate_scenario(MAX_COMPILED_SLOTS + 3, graph="complete", plant="kinematic", seed=0, duration=1.0)
    assert DLPCController(big).team.backend == "torch"
    # no compiler: "native" falls back to torch at the first call, and still acts
    monkeypatch.setattr(learner_module, "sweep_kernel", lambda *args: None)
    env = fe.parallel_env(scenario="case3")
    obs, _ = env.reset(seed=0)
    policy = DLPCController("case3")
    assert policy.team.backend == "native"
    act = policy.act(obs)
    assert policy.team.backend == "torch" and all(np.isfinite(v).all() for v in act.values())


@pytest.mark.parametrize("former", ["auto", "compiled"])
def test_former_backend_values_warn_and_run_the_native_sweep(former):
    env = fe.parallel_env(scenario="case3")
    obs, _ = env.reset(seed=0)
    with pytest.warns(DeprecationWarning, match=f"backend='{former}' is deprecated; use backend='native'") as rec:
        old = DLPCController("case3", backend=former)
    assert len(rec) == 1 and rec[0].filename == __file__  # pointed at the caller
    new = DLPCController("case3")
    assert old.team.backend == new.team.backend == "native"
    acts_old, acts_new = old.act(obs), new.act(obs)
    for a in obs:
        np.testing.assert_array_equal(acts_old[a], acts_new[a])
    with pytest.warns(DeprecationWarning, match=f"backend='{former}' is deprecated") as rec:
        team = learner_module.TeamLearner(DLPCConfig(), np.zeros((1, 1), dtype=int), np.zeros((1, 1)),
                                          np.zeros((1, 1)), np.ones(1), 0.1, 0.1, 0.1, np.array([10.0, 6.0]),
                                          np.eye(4)[None], backend=former)
    assert rec[0].filename == __file__ and team.backend == "native"
    with pytest.warns(DeprecationWarning, match=f"backend='{former}' is deprecated") as rec:
        assert ScaleConfig(backend=former).backend == "native"
    assert rec[0].filename == __file__


def test_compiled_sweep_on_two_threads_matches_torch(monkeypatch):
    # from PARALLEL_MIN_ROBOTS robots on, the sweep's robot loops run on the asked threads (OpenMP)
    from baselines.dlpc.learner import PARALLEL_MIN_ROBOTS
    from wmr_infra.native import available_cores

    sc = generate_scenario(PARALLEL_MIN_ROBOTS + 44, graph="ring", obstacles=1, plant="kinematic", seed=1,
                           duration=20.0)
    pols, worst = _lockstep(sc, DLPCConfig(), 4, threads=2)
    assert pols["compiled"].team._threads() == min(2, available_cores())
    _assert_same(pols, worst)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert DLPCController(sc).team._threads() == 1  # one thread unless asked


def test_shared_maths_gives_the_same_values_in_sx_and_torch():
    # the per-robot maths of baselines.dlpc.maths, evaluated once on SX symbols (one robot, as the
    # kernel does) and once on tensors [n] (as the learner does), at the same random points
    import casadi as ca

    from baselines.dlpc import maths
    from baselines.dlpc.terms import CASADI, TORCH

    p = {k: getattr(DLPCConfig(), k) for k in maths.OBSTACLE_PARAMS}

    def pieces(v, ops):
        x, u, e, en, thn, g, w, dx, dy, rad = v[0:4], v[4:6], v[6:10], v[10:14], v[14], v[15], v[16], *v[17:20]
        A, B, J = maths.error_space_blocks(x, u, e, en, thn, g, w, 0.1, 0.11, ops)
        f, val, grad = maths.obstacle_slot(dx, dy, rad, 1.0, p, ops)
        ub, ug = maths.input_barrier(u, (10.0, 6.0), 1e-3, 0.9, ops)
        out = [*A[0], *A[1], *B[0], *B[1], *J[0], *J[1], maths.norm_bound(A, True, ops),
               maths.norm_bound(J, False, ops), *maths.local_error(x, e[:2], en, g, w, u, ops),
               *maths.model_step(x, u, 0.1, 0.11, ops), *maths.top_tv(A, e, True), *maths.tail_rows_tv(B, e, w, 0.1),
               *maths.einv_top(thn, e, g, w, ops)[0], *f, val, *grad, ub, *ug]
        return [o if not isinstance(o, (int, float)) else o + 0 * v[0] for o in out]

    sym = ca.SX.sym("v", 20)
    f_sx = ca.Function("pieces", [sym], [ca.vertcat(*pieces(ca.vertsplit(sym), CASADI))])
    rng = np.random.default_rng(3)
    pts = rng.uniform(-2.0, 2.0, size=(64, 20))
    pts[:, 15:17] = rng.uniform(0.5, 3.0, size=(64, 2))  # g, w > 0
    pts[:, 19] = rng.uniform(0.1, 1.0, size=64)          # safe radius
    pts[:, 4:6] *= np.array([6.0, 3.5])                  # inputs inside and beyond the barrier's quadratic part
    via_torch = torch.stack(pieces(list(torch.from_numpy(pts).unbind(1)), TORCH), 1).numpy()
    via_sx = np.array([np.asarray(f_sx(row)).ravel() for row in pts])
    np.testing.assert_allclose(via_torch, via_sx, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("feedforward", [True, False])
def test_compiled_sweep_matches_torch_with_a_turning_leader(feedforward):
    # a curving leader: u_L = (0, ω_L) ≠ 0, relayed to the unpinned robots, enters the input
    sc = generate_scenario(5, graph="random", leader="curved", plant="kinematic", seed=2, duration=20.0)
    pols, worst = _lockstep(sc, DLPCConfig(feedforward=feedforward), 15)
    _assert_same(pols, worst)
    frozen = {b: DLPCController(sc, online=False, backend=b, config=DLPCConfig(feedforward=feedforward))
              for b in ("torch", "native")}
    env = fe.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    for _ in range(40):  # the leader's yaw rate grows from 0
        acts = {b: p.act(obs) for b, p in frozen.items()}
        for a in obs:
            assert np.allclose(acts["torch"][a], acts["native"][a], atol=1e-12)
        obs, *_ = env.step(acts["native"])


def test_feedforward_shares_the_leaders_yaw_rate():
    # the same measured state and leader input estimate u_L: with feedforward the input is the
    # actor's output plus u_L (frozen, and in the first step of the learning sweep's prediction)
    sc = generate_scenario(3, graph="ring", leader="curved", plant="kinematic", seed=1, duration=20.0)
    env = fe.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    for backend in ("torch", "native"):
        pols = {ff: DLPCController(sc, online=False, backend=backend, config=DLPCConfig(feedforward=ff))
                for ff in (True, False)}
        _, X, L, UL, d, delta, obstacles, omask, *_ = pols[True]._parse(obs)
        UL = np.array([[0.3, 0.05], [-0.2, 0.1], [0.0, -0.07]])
        u = {ff: p.team.control_step(X, L, UL, d, delta, obstacles, omask, learn=False)[0].numpy()
             for ff, p in pols.items()}
        np.testing.assert_allclose(u[True] - u[False], UL, atol=1e-12)


@pytest.mark.parametrize("n, graph", [(3, "random"), (12, "random"), (150, "ring")])
def test_sweep_summary_equals_numpy_reductions(n, graph):
    # the team figures the C driver reduces after a sweep are numpy's reductions of the rows, bit for bit
    sc = generate_scenario(n, graph=graph, plant="kinematic", seed=n, obstacles=1, speed=0.8, duration=10.0)
    env = fe.parallel_env(scenario=sc)
    ctl = DLPCController(sc)
    obs, _ = env.reset(seed=1)
    for _ in range(3):
        obs, *_ = env.step(ctl.act(obs))
    bound = ctl.team._bound
    assert bound is not None
    mon, cost, failed = bound.mon, bound.cost, bound.failed
    expected = [*mon.max(0)[:4], mon[:, 4].sum(), cost.sum(), float((failed > 0.5).sum()),
                float((~np.isfinite(bound.W.sum(1))).sum()), float((~np.isfinite(bound.u0)).sum())]
    assert bound.summary.tolist() == [float(v) for v in expected]
    bound.W[1, 0] = np.nan  # a diverged learner is counted, and its non-finite actions
    bound.sweep(1)
    assert bound.summary[7] >= 1 and bound.summary[8] == float((~np.isfinite(bound.u0)).sum())


@pytest.mark.parametrize("setup", ["case3", "failures", "dynamic", "random-graph", "frozen"])
def test_the_one_call_act_gives_the_step_by_step_numbers(setup):
    """The compiled act (parse, sweep, output step in one call: baselines.dlpc.native_act) against the
    same pieces called one by one: the same actions, weights and monitors, bit for bit, through
    retries and re-initialisations too."""
    sc, plant, kw, steps = {
        "case3": ("case3", None, {}, 60),
        "failures": ("case3", None, {"config": DLPCConfig(error_bound=0.05, max_failures=2)}, 12),
        "dynamic": ("case1.2", "dynamic", {}, 20),
        "random-graph": (generate_scenario(9, graph="random", obstacles=2, plant="kinematic", seed=4, duration=20.0),
                         None, {}, 30),
        "frozen": ("case3", None, {"online": False}, 20),
    }[setup]
    pols = [DLPCController(sc, plant=plant, **kw) for _ in range(2)]
    pols[1]._fused = False  # step by step
    env = fe.parallel_env(scenario=sc, plant=plant)
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        acts = [p.act(obs) for p in pols]
        for a in obs:
            np.testing.assert_array_equal(acts[0][a], acts[1][a])
        obs, *_ = env.step(acts[0])
    assert pols[0]._fused not in (None, False)  # the one-call act was used
    assert pols[0].statistics() == pols[1].statistics()
    if setup == "failures":
        assert pols[0].statistics()["retries"] > 0
    for k, w in pols[0].team.W.items():
        assert torch.equal(w, pols[1].team.W[k]), k
    pols[0].reset()  # a new episode (weights back to the start) acts alike again, and so it does
    pols[1].reset()  # after learning is switched off or on
    obs, _ = env.reset(seed=1)
    for k in range(4):
        if k == 2:
            for p in pols:
                p.online = not p.online
        acts = [p.act(obs) for p in pols]
        for a in obs:
            np.testing.assert_array_equal(acts[0][a], acts[1][a])
        obs, *_ = env.step(acts[0])
    assert pols[0]._fused.learn == pols[0].online


def _bound_after(n, graph, seed, steps=3, **config):
    sc = generate_scenario(n, graph=graph, plant="kinematic", seed=seed, obstacles=3, speed=0.8, duration=10.0)
    env = fe.parallel_env(scenario=sc)
    ctl = DLPCController(sc, config=DLPCConfig(**config))
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        obs, *_ = env.step(ctl.act(obs))
    assert ctl.team._bound is not None
    return ctl.team._bound


@pytest.mark.parametrize("n, graph", [(1, "ring"), (2, "ring"), (37, "random"), (64, "ring")])
def test_the_wavefront_gives_the_stage_by_stage_numbers(n, graph):
    """One thread runs the sweep as a wavefront (stage s of group u at iteration u + s·L); with a lag as
    long as the team it runs stage by stage, and on two or three threads as a pipeline: the same
    weights, monitors, costs and actions, bit for bit (an odd team leaves a lane unused)."""
    bound = _bound_after(n, graph, seed=n)
    st, W = bound.st.copy(), bound.W.copy()
    runs = []
    for lag, threads in ((None, 1), (10 ** 6, 1), (None, 2), (None, 3), (10 ** 6, 2)):
        bound.st[:], bound.W[:] = st, W
        saved = int(bound.graph[0])
        if lag is not None:
            bound.graph[0] = lag
        bound.sweep(threads)
        bound.graph[0] = saved
        runs.append((bound.W.copy(), bound.st.copy(), bound.summary.copy()))
    assert np.isfinite(runs[0][0]).all() and not np.array_equal(runs[0][0], W)  # it learned
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("n, graph", [(5, "ring"), (40, "random"), (200, "ring")])
def test_the_schedule_keeps_linked_robots_within_the_lag(n, graph):
    from baselines.dlpc.kernel import LANES, _graph

    nbr = _bound_after(n, graph, seed=3, steps=1).nbr
    K = nbr.shape[1]
    buf = _graph(nbr, LANES)
    lag, flat = int(buf[0]), buf[1:1 + n * K]
    order, rptr, codes = buf[1 + n * K:1 + n * K + n], buf[1 + n * K + n:2 + n * K + 2 * n], buf[2 + n * K + 2 * n:]
    np.testing.assert_array_equal(flat, nbr.reshape(-1))
    assert sorted(order.tolist()) == list(range(n))
    group = np.empty(n, dtype=np.int64)
    group[order] = np.arange(n) // LANES
    assert lag >= 1 and np.abs(group[:, None] - group[nbr]).max() <= lag
    if graph == "ring":  # the reverse Cuthill–McKee order folds the ring: neighbours stay close
        assert lag <= 2
    for i in range(n):  # the reverse links: every slot that reads i, in the order of a scatter over (j, s)
        expected = [j * K + s for j in range(n) for s in range(K) if nbr[j, s] == i]
        assert codes[rptr[i]:rptr[i + 1]].tolist() == expected
    with pytest.raises(ValueError, match="neighbour indices"):
        _graph(np.full((3, 1), 5), LANES)
