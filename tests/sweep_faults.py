"""Controllers that fail on purpose, for the sweep engine's tests (imported by the Ray workers).

Each is a factory ``f(scenario, plant, env, **options) -> policy`` as a spec's ``py:MODULE:ATTR``
controller takes it.
"""

import os
import time
from pathlib import Path

import numpy as np


class _Zero:
    def __init__(self, env, on_step=None):
        self.agents = list(env.possible_agents)
        self.on_step = on_step
        self.step = 0

    def reset(self):
        self.step = 0

    def act(self, observations):
        if self.on_step is not None:
            self.on_step(self.step)
        self.step += 1
        return {a: np.zeros(2) for a in self.agents}


def zero(scenario, plant, env):
    """Zero action: a run that always succeeds."""
    return _Zero(env)


def raises(scenario, plant, env, at_step=2):
    """Raises RuntimeError at step ``at_step``."""
    def boom(step):
        if step == at_step:
            raise RuntimeError(f"deliberate failure at step {step}")
    return _Zero(env, boom)


def nan(scenario, plant, env):
    """Returns NaN actions."""
    policy = _Zero(env)
    policy.act = lambda obs: {a: np.full(2, np.nan) for a in policy.agents}
    return policy


def dies(scenario, plant, env, marker_dir):
    """Leaves a marker file, then ends its worker process with os._exit (like a segfault would)."""
    Path(marker_dir).mkdir(parents=True, exist_ok=True)
    (Path(marker_dir) / f"attempt-{os.getpid()}-{time.time_ns()}").touch()
    os._exit(3)


def slow(scenario, plant, env, seconds=0.2):
    """Sleeps ``seconds`` in every step (meets a time limit between steps)."""
    return _Zero(env, lambda step: time.sleep(seconds))


def hangs(scenario, plant, env):
    """Sleeps far longer than any test's limit inside its first step."""
    return _Zero(env, lambda step: time.sleep(3600))
