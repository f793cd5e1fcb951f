"""The compiled DLPC sweep against the torch learner: same actions, weights and monitors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import formation_env as fe
from baselines.dlpc import DLPCConfig, DLPCController
from baselines.dlpc import learner as learner_module
from baselines.dlpc.kernel import MAX_COMPILED_SLOTS
from formation_env.generator import generate_scenario


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """torch on one thread while these tests run (the lockstep comparisons), restored after each."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _lockstep(sc, config, steps, plant=None, threads=None):
    """Run a torch and a compiled controller on the same observations (the torch one drives)."""
    pols = {b: DLPCController(sc, config=config, plant=plant, backend=b, threads=threads)
            for b in ("torch", "compiled")}
    assert pols["torch"].team.backend == "torch" and pols["compiled"].team.backend == "compiled"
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


def test_compiled_sweep_matches_torch_on_the_dynamic_plant():
    pols, worst = _lockstep("case1.2", DLPCConfig(), 10, plant="dynamic")
    _assert_same(pols, worst, tol=1e-7)  # torques are ≈100× the accelerations


def test_compiled_sweep_matches_torch_through_failures_and_reinitialisations():
    # a tiny error bound fails every sweep: retries, failure counts and re-initialisations
    pols, worst = _lockstep("case3", DLPCConfig(error_bound=0.05, max_failures=2), 6)
    assert pols["torch"].statistics()["retries"] > 0 and pols["torch"].statistics()["reinitialisations"] > 0
    _assert_same(pols, worst)


def test_compiled_policy_without_learning_matches_torch():
    pols = {b: DLPCController("case3", online=False, backend=b) for b in ("torch", "compiled")}
    env = fe.parallel_env(scenario="case3")
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        acts = {b: p.act(obs) for b, p in pols.items()}
        for a in obs:
            assert np.allclose(acts["torch"][a], acts["compiled"][a], atol=1e-12)
        obs, *_ = env.step(acts["compiled"])


def test_backend_choice_and_errors(monkeypatch):
    assert DLPCController("case3").team.backend == "compiled"  # the default where it applies
    assert DLPCController("case3", config=DLPCConfig(autodiff=True)).team.backend == "torch"
    assert DLPCController("case3", config=DLPCConfig(jacobians="approx")).team.backend == "torch"
    with pytest.raises(ValueError, match="autodiff=False"):
        DLPCController("case3", config=DLPCConfig(autodiff=True), backend="compiled")
    with pytest.raises(ValueError, match="backend must be one of"):
        DLPCController("case3", backend="gpu")
    big = generate_scenario(MAX_COMPILED_SLOTS + 3, graph="complete", plant="kinematic", seed=0, duration=1.0)
    assert DLPCController(big).team.backend == "torch"
    # no compiler: "auto" falls back to torch (and still acts), "compiled" raises
    monkeypatch.setattr(learner_module, "sweep_kernel", lambda *args: None)
    env = fe.parallel_env(scenario="case3")
    obs, _ = env.reset(seed=0)
    auto = DLPCController("case3")
    act = auto.act(obs)
    assert auto.team.backend == "torch" and all(np.isfinite(v).all() for v in act.values())
    with pytest.raises(RuntimeError, match="could not be compiled"):
        DLPCController("case3", backend="compiled").act(obs)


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
