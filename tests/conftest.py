"""Shared fixtures."""

from collections.abc import Callable

import numpy as np
import pytest


@pytest.fixture
def record_tracking_inputs() -> Callable:
    """``record(scenario_name, max_cycles) -> (scenario, robot_0's TrackingProblem, inputs)``: runs a
    closed loop (corrected, sqp) and returns the arguments of every tracking solve of robot_0, as
    float arrays, in order."""
    import formation_env
    from controllers import ConsensusNMPC
    from formation_env.rollout import run_episode

    def record(name: str, max_cycles: int):
        sc = formation_env.make_scenario(name)
        ctl = ConsensusNMPC(sc)
        used = ctl.controllers[0].tracking
        seen = []
        solve = used.solve

        def spy(*args):
            seen.append(tuple(np.array(a, dtype=float) for a in args))
            return solve(*args)

        used.solve = spy
        run_episode(formation_env.parallel_env(scenario=sc, max_cycles=max_cycles), ctl, seed=0)
        return sc, used, seen

    return record
