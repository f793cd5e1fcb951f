"""Configuration fields of the env, the NMPC and DLPC refused with the one wording: owner, field, value."""

import pytest

import formation_env
from baselines.dlpc import DLPCController
from controllers import NMPCConfig, SolverConfig
from controllers.virtual import VirtualUnicycle
from formation_env.layout import ObsLayout


@pytest.mark.parametrize("build, message", [
    (lambda: NMPCConfig.build("dynamic", prediction="euler"),
     r"NMPCConfig\.prediction must be one of 'rk4', 'cvodes', got 'euler'"),
    (lambda: SolverConfig(rescue=1), r"SolverConfig\.rescue must be a bool, got 1"),
    (lambda: VirtualUnicycle(0.1, lookahead=0.0), r"VirtualUnicycle\.lookahead must be a positive finite number"),
    (lambda: VirtualUnicycle(float("nan")), r"VirtualUnicycle\.dt must be a positive finite number, got nan"),
    (lambda: formation_env.EnvConfig(threads=0), r"EnvConfig\.threads must be an integer >= 1, got 0"),
    (lambda: formation_env.EnvConfig(threads=2.0), r"EnvConfig\.threads must be an integer >= 1, got 2\.0"),
    (lambda: formation_env.EnvConfig(max_neighbours=-1), r"EnvConfig\.max_neighbours must be an integer >= 0"),
    (lambda: formation_env.EnvConfig(render_width=8), r"EnvConfig\.render_width must be an integer >= 16, got 8"),
    (lambda: ObsLayout(neighbours=1.5), r"ObsLayout\.neighbours must be an integer >= 0, got 1\.5"),
    (lambda: DLPCController("case3", threads=True), r"DLPCController\.threads must be an integer >= 1, got True"),
    (lambda: DLPCController("case3", obstacle_slots=2.5), r"DLPCController\.obstacle_slots must be an integer"),
    (lambda: DLPCController("case3", max_neighbours="2"), r"max_neighbours must be an integer >= 0, got '2'"),
])
def test_bad_configuration_is_refused_naming_the_field(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_good_values_still_pass():
    assert NMPCConfig.build("dynamic", prediction="rk4").tracking_prediction == "rk4"
    assert formation_env.EnvConfig(threads=2, max_neighbours=0, render_width=16).threads == 2
    assert ObsLayout(neighbours=2).neighbours == 2
