"""The consensus NMPC's batched team step (controllers.team_step) against the robot-by-robot path."""

import ctypes

import numpy as np
import pytest

import controllers.team_step as team_module
import formation_env
from controllers.nmpc import ConsensusNMPC
from formation_env.dynamics import TOO_FAST
from formation_env.generator import generate_scenario

TEAMS = [
    # only robot_0 hears the leader: the others need the relay; nearby robots and obstacles on the path
    dict(n=8, graph="random", obstacles=2, leader="curved", shape="line", speed=0.5, seed=11, duration=8.0),
    dict(n=5, graph="complete", obstacles=1, leader="straight", shape="wedge", speed=1.0, seed=5, duration=8.0),
    dict(n=6, graph="ring", obstacles=3, leader="curved", shape="grid", speed=0.5, seed=3, duration=8.0,
         start_noise=0.3),
]


def _lockstep(scenario, steps: int | None = None, **options) -> tuple[ConsensusNMPC, ConsensusNMPC]:
    """A batched and a robot-by-robot controller driven by the same observations (the batched one's
    actions are applied); every action must be bit for bit the same."""
    env = formation_env.parallel_env(scenario=scenario)
    pair = [ConsensusNMPC(scenario, batched=b, **options) for b in (True, False)]
    assert [p.batched for p in pair] == [True, False]
    obs, _ = env.reset(seed=0)
    k = 0
    while env.agents and (steps is None or k < steps):
        acts = [p.act(obs) for p in pair]
        for a in env.agents:
            np.testing.assert_array_equal(acts[0][a], acts[1][a], err_msg=f"step {k}, {a}")
        obs, *_ = env.step(acts[0])
        k += 1
    return pair


def _same_statistics(pair) -> dict:
    a, b = (p.statistics() for p in pair)
    for key in ("solves", "waits", "failures", "rescues", "fallbacks"):
        assert a[key] == b[key], key
    for ra, rb in zip(a["robots"].values(), b["robots"].values()):
        for key in ("statuses", "recent", "layer_failures", "fallbacks", "solves"):
            assert ra[key] == rb[key], key
    assert pair[0].solve_times().shape == pair[1].solve_times().shape
    return a


@pytest.mark.parametrize("team", TEAMS, ids=["relay-random", "complete", "ring-noisy"])
def test_batched_team_step_gives_the_robot_by_robot_actions(team):
    sc = generate_scenario(plant="kinematic", **team)
    pair = _lockstep(sc)
    stats = _same_statistics(pair)
    assert stats["solves"] == sc.n * int(round(team["duration"] / sc.dt))
    # and the warm starts they carry on with
    for a, b in zip(*(p.controllers for p in pair)):
        for name in ("x0", "lam_x0", "lam_g0", "p"):
            np.testing.assert_array_equal(a.formation._in[name], b.formation._in[name])
        np.testing.assert_array_equal(a.virtual.state, b.virtual.state)


def test_case3_with_its_rescue_and_a_reset():
    """Case 3 needs one IPOPT rescue (robot_0 at the obstacle): that robot is handed back to its own
    ``act`` for that step. A second episode after ``reset`` is the same again."""
    pair = _lockstep(formation_env.make_scenario("case3"))
    assert _same_statistics(pair)["rescues"] >= 1
    for p in pair:
        p.reset()
    _lockstep(formation_env.make_scenario("case3"), steps=30)


def test_failed_solves_are_handed_back_and_fall_back_alike():
    """Three SQP iterations and no rescue: solves fail, the fallbacks (shifted plan, brake) run in the
    robots' own ``act`` with the messages they heard."""
    sc = generate_scenario(plant="kinematic", **TEAMS[0])
    pair = _lockstep(sc, steps=40, rescue=False, solver_options={"max_iter": 3})
    stats = _same_statistics(pair)
    assert 0 < stats["failures"] < stats["solves"]
    assert stats["fallbacks"]["shifted"] > 0 and stats["fallbacks"]["brake"] > 0


def test_a_handed_back_robot_counts_the_compiled_attempt_in_its_time(monkeypatch):
    """A robot whose compiled solve failed is solved again in its own ``act``; its step's time is both."""
    sc = generate_scenario(plant="kinematic", **TEAMS[0])
    marked = []
    call = team_module.TeamStep.__call__

    def marking(self):  # the compiled attempt of each handed-back robot "took" 10 s
        call(self)
        back = self.outcomes == team_module.HANDED_BACK
        self.times[back] += 10.0
        marked.append(back.copy())

    monkeypatch.setattr(team_module.TeamStep, "__call__", marking)
    nmpc = ConsensusNMPC(sc, rescue=False, solver_options={"max_iter": 3})
    env = formation_env.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        obs, *_ = env.step(nmpc.act(obs))
    back = np.array(marked)
    times = np.array([c.stats.times for c in nmpc.controllers]).T  # (steps, robots) [s]
    assert back.any() and (~back).any()
    assert (times[back] >= 10.0).all() and (times[~back] < 10.0).all()


def test_a_failed_virtual_step_brakes_like_the_robot_by_robot_path(monkeypatch):
    """The virtual unicycle's step refusing a command (a speed beyond the model's range): both paths
    brake, count a virtual-layer failure and go on."""
    sc = formation_env.make_scenario("case3")
    env = formation_env.parallel_env(scenario=sc)
    pair = [ConsensusNMPC(sc, batched=b) for b in (True, False)]
    refuse = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                              ctypes.c_double, ctypes.c_int)(lambda *args: 2)
    ts = pair[0]._team_step
    call = list(ts._call)
    call[10] = ctypes.c_void_p(ctypes.cast(refuse, ctypes.c_void_p).value)  # the integrator's entry point
    ts._call = tuple(call)

    def raise_too_fast():
        raise FloatingPointError(TOO_FAST)

    for c in pair[1].controllers:
        c.virtual._step = raise_too_fast
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        acts = [p.act(obs) for p in pair]
        for a in env.agents:
            np.testing.assert_array_equal(acts[0][a], acts[1][a])
            np.testing.assert_array_equal(acts[0][a], np.zeros(2))
        obs, *_ = env.step(acts[0])
    stats = _same_statistics(pair)
    assert stats["failures"] == 5 * sc.n and stats["fallbacks"]["brake"] == 5 * sc.n
    assert "virtual: integration failed" in stats["robots"]["robot_0"]["statuses"]


@pytest.mark.parametrize("scenario,options,reason", [
    ("case1.2", {}, "dynamic plant"),
    ("case3", {"record": True}, "per-step records"),
    ("case3", {"profile": "seed", "solver": "ipopt"}, "profile 'seed'"),
    ("case3", {"backend": "casadi"}, "no compiled solver"),
])
def test_configurations_the_team_step_does_not_cover_run_robot_by_robot(scenario, options, reason, caplog):
    import logging

    with caplog.at_level(logging.DEBUG, logger="controllers.nmpc"):
        ctl = ConsensusNMPC(scenario, **options)
    assert not ctl.batched
    assert reason in caplog.text
    assert ConsensusNMPC("case3").batched


def test_without_a_compiler_the_team_is_stepped_robot_by_robot(monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("no C compiler found (set CC)")

    monkeypatch.setattr(team_module, "compile_library", broken)
    ctl = ConsensusNMPC("case3")
    assert not ctl.batched
    env = formation_env.parallel_env(scenario="case3")
    obs, _ = env.reset(seed=0)
    assert set(ctl.act(obs)) == set(env.agents)
