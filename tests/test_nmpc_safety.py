"""Safety of the corrected consensus NMPC beyond the paper's cases: obstacles under the input bounds,
other robots, and solver failures."""

import math

import numpy as np
import pytest

import formation_env
from benchmarks.compare import closed_loop
from controllers import ConsensusNMPC, NMPCConfig
from controllers.backup import backup_clearance, backup_step, backup_steps, braking_torque
from controllers.solve import Attempt
from formation_env import LeaderProfile, Obstacle, Scenario
from formation_env.dynamics import BatchIntegrator
from formation_env.generator import generate_scenario
from formation_env.params import RobotParams
from formation_env.rollout import episode_metrics, run_episode

TOL = 1e-3  # the acceptance's tolerance on the distance to an obstacle's safe radius [m]


@pytest.mark.slow
def test_the_generated_team_that_entered_an_obstacle_stays_clear():
    sc = generate_scenario(8, shape="circle", graph="random", obstacles=1, leader="straight", plant="dynamic",
                           seed=1020, duration=10.0, speed=0.4)
    result = closed_loop("nmpc", sc, "dynamic", 0)
    m, c = result.metrics, result.counters
    assert m["min_obstacle_clearance"] >= -TOL, m["min_obstacle_clearance"]
    assert m["robot_collisions"] == 0 and m["obstacle_collisions"] == 0
    assert c["failures"] <= 0.001 * c["solves"] + 1


def _head_on(plant):
    return Scenario(name=f"head-on-{plant}", initial_poses=((-2.0, 0.0, 0.0), (2.0, 0.0, math.pi)),
                    offsets=((2.0, 0.0), (-2.0, 0.0)), adjacency=((0, 0), (0, 0)), leader_gains=(1, 1),
                    leader=LeaderProfile(start=(0.0, 0.0, 0.0), speed=0.0), robot_radius=0.05, dt=0.1,
                    duration=25.0, plant=plant)


@pytest.mark.slow
@pytest.mark.parametrize("plant", ["kinematic", "dynamic"])
def test_a_head_on_pair_passes_each_other(plant):
    sc = _head_on(plant)
    ctl = ConsensusNMPC(sc)
    log = run_episode(formation_env.parallel_env(scenario=sc), ctl, seed=0)
    m = episode_metrics(log)
    assert m["min_inter_robot_distance"] >= 2 * sc.robot_radius + 0.5 * ctl.config.robot_margin
    assert m["robot_collisions"] == 0
    np.testing.assert_allclose(log.poses[-1, :, :2], sc.offsets_array, atol=0.05)  # each reached the other side
    assert ctl.failures == 0


class _FailFrom:
    """The NMPC, with every solve of both layers failing from ``step`` on (the fallbacks then act)."""

    def __init__(self, ctl, step):
        self.ctl, self.step, self.k = ctl, step, 0

    def reset(self):
        self.ctl.reset()
        self.k = 0

    def act(self, obs):
        if self.k == self.step:
            failed = Attempt(False, "forced failure", None, None, None, None)
            for c in self.ctl.controllers:
                for layer in (c.formation, c.tracking):
                    if layer is not None:
                        layer._solve_checked = lambda *args, **kwargs: failed
        self.k += 1
        return self.ctl.act(obs)


@pytest.mark.parametrize("plant, speed", [("dynamic", 0.5), pytest.param("dynamic", 1.0, marks=pytest.mark.slow),
                                          ("kinematic", 1.0)])
def test_a_robot_whose_solves_all_fail_from_some_step_on_stays_out(plant, speed):
    # one robot driving straight at an obstacle on the leader's path; every solve fails once it is close
    sc = Scenario(name="doomed", initial_poses=((0.0, 0.0, 0.0),), offsets=((0.0, 0.0),), adjacency=((0,),),
                  leader_gains=(1,), leader=LeaderProfile(start=(0.3, 0.0, 0.0), speed=speed),
                  obstacles=(Obstacle(3.0, 0.0, 0.25),), robot_radius=0.05, dt=0.1, duration=8.0, plant=plant)
    ctl = ConsensusNMPC(sc, batched=False)  # robot by robot: every solve goes through the forced failure
    env = formation_env.parallel_env(scenario=sc)
    probe = run_episode(env, ConsensusNMPC(sc), seed=0)  # where the robot is when it gets close
    dist = np.linalg.norm(probe.poses[:, 0, :2] - [3.0, 0.0], axis=1) - 0.3
    first = int(np.argmax(dist < 0.5))  # 0.5 m from the safe radius, still approaching
    assert 0 < first < probe.steps
    log = run_episode(env, _FailFrom(ctl, first), seed=0)
    m = episode_metrics(log)
    assert ctl.failures >= log.steps - first  # every step from there on fell back
    assert m["min_obstacle_clearance"] >= -TOL, m["min_obstacle_clearance"]
    speed_end = np.linalg.norm(np.diff(log.poses[-3:, 0, :2], axis=0), axis=1) / sc.dt
    assert speed_end.max() < 1e-2  # braked to rest


def test_the_backup_manoeuvre_is_the_braking_fallback_and_stops_the_robot():
    p, dt, bound = RobotParams(), 0.1, 0.25
    step = backup_step(p, dt, bound)
    sim = BatchIntegrator("dynamic", p, dt)
    x = np.array([0.0, 0.0, 0.3, 28.0, 30.0])  # ≈ 1.45 m/s, turning
    for _ in range(backup_steps(0.8, dt)):
        tau = braking_torque(x, p, dt, bound)
        assert np.all(np.abs(tau) <= bound)
        x_env = sim.step(x[None, :], tau[None, :])[0]
        x_backup = np.asarray(step(x)).ravel()
        np.testing.assert_allclose(x_backup, x_env, atol=1e-4)  # the prediction is the plant's step
        x = x_env
    assert np.abs(x[3:]).max() < 1e-3  # at rest within the default horizon
    # the clearance of the manoeuvre is the smallest along it
    obs = np.array([[1.2, 0.0, 0.3]])
    h = float(backup_clearance(p, dt, bound, 8, 1)(np.array([0.0, 0.0, 0.0, 20.0, 20.0]), obs.T.ravel()))
    assert 0.0 < h < 1.2 - 0.3


def test_safety_options_are_validated_and_the_seed_profile_ignores_them():
    with pytest.raises(ValueError, match="weight_scaling"):
        NMPCConfig.build("dynamic", weight_scaling="sqrt")
    with pytest.raises(ValueError, match="robot_margin"):
        NMPCConfig.build("dynamic", robot_margin=-0.1)
    seed = NMPCConfig.build("dynamic", profile="seed", solver="ipopt")
    assert not seed.safety and not seed.degree_scaled and seed.speed_box == 88.69
    corrected = NMPCConfig.build("dynamic")
    assert corrected.safety and corrected.degree_scaled and corrected.speed_box == 1.0


def test_compiled_pair_slots_equal_numpys_bit_for_bit():
    # the nearby-robot slot parameters: the compiled loop against the numpy operations it replaces,
    # on slots of every scale, robots on top of each other, and one or per-slot own velocities
    from controllers.cbf import PAIR_SLOT, _compiled_pair_slots, pair_slots

    assert _compiled_pair_slots() is not None
    rng = np.random.default_rng(0)
    for trial in range(300):
        rows = int(rng.integers(1, 30))
        slots = rng.normal(size=(rows, 5)) * rng.choice([1e-12, 1e-3, 1.0, 10.0], size=(rows, 5))
        slots[:, 0] = rng.integers(0, 2, rows)
        if trial % 7 == 0:
            slots[:, 1:3] = 0.0
        velocity = rng.normal(size=2) if trial % 2 else rng.normal(size=(rows, 2))
        native, numpy_ = pair_slots(slots, velocity, 0.05), pair_slots(slots, velocity, 0.05, native=False)
        assert native.shape == (rows, PAIR_SLOT) and native.tobytes() == numpy_.tobytes(), trial


def test_team_pair_slots_equal_nearby_barriers_bit_for_bit():
    # the team's slot parameters in one compiled call (velocities from the observations included) against
    # the per-robot numpy velocities and pair_slots, on random observations of a generated team
    from controllers.cbf import TeamPairSlots
    from controllers.nmpc import _COS, _SIN, _V, nearby_barriers
    from formation_env.generator import generate_scenario

    ctrl = ConsensusNMPC(generate_scenario(6, graph="ring", seed=2), nearby_slots=3)
    team = ctrl._pair_slots
    assert isinstance(team, TeamPairSlots) and team.available
    cols = ctrl.controllers[0]._near
    rng = np.random.default_rng(3)
    for trial in range(50):
        obs = rng.normal(size=(6, ctrl.layout.size)) * rng.choice([1e-3, 1.0, 10.0])
        heading = rng.uniform(-np.pi, np.pi, 6)
        obs[:, _COS], obs[:, _SIN] = np.cos(heading), np.sin(heading)
        obs[:, _V:_V + 2] *= 3.0
        obs[:, cols.start::5][:, :3] = rng.integers(0, 2, (6, 3))  # the slots' masks
        want = nearby_barriers(obs, cols, ctrl._lookaheads, ctrl.scenario.dt)
        got = team(list(obs))
        assert got.shape == want.shape == (6, 3, 7) and got.tobytes() == want.tobytes(), trial
        assert got is not team(obs)  # a new array each call


def test_a_small_team_reads_only_the_nearby_slots_a_robot_can_fill():
    # at most n − 1 robots are ever nearby (nearest first): the slots beyond stay empty and are not read
    from formation_env.generator import generate_scenario

    small = ConsensusNMPC("case3")  # two robots, four slots in the observation
    assert small.layout.nearby == 4
    assert all(c.formation.R == 1 for c in small.controllers) and small._pair_slots.out.shape == (2, 1, 7)
    big = ConsensusNMPC(generate_scenario(6, graph="ring", seed=2), nearby_slots=8)
    assert all(c.formation.R == 5 for c in big.controllers)
    one = ConsensusNMPC(generate_scenario(1, seed=1))
    assert one.controllers[0].formation.R == 0 and one._pair_slots is None
