"""The shared field checks of :mod:`formation_env.numbers`: accepted edge cases and the one wording."""

from __future__ import annotations

import re

import numpy as np
import pytest

from formation_env.numbers import check_array, check_choice, check_int, check_range, check_real

NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("value", [0, 1, -2, 2.5, np.float32(1.5), np.int64(3), np.float64(-0.5)])
def test_check_real_accepts_numbers(value: object) -> None:
    out = check_real("Owner", "x", value)
    assert type(out) is float and out == float(value)


@pytest.mark.parametrize("value", [NAN, INF, -INF, True, False, np.bool_(True), "1.0", b"1", None, [1.0],
                                   1 + 2j, 10 ** 400])
def test_check_real_rejects_non_numbers(value: object) -> None:
    with pytest.raises(ValueError, match=r"^Owner\.x must be a finite number, got "):
        check_real("Owner", "x", value)


@pytest.mark.parametrize(("kwargs", "requirement", "rejected", "accepted"), [
    (dict(positive=True), "a positive finite number", [0, 0.0, -1, NAN, INF, True], [1e-300, np.int8(2)]),
    (dict(non_negative=True), "a non-negative finite number", [-1e-300, -1, NAN, INF, False], [0, 0.0, 3]),
    (dict(finite=False), "a number", [NAN, True, "inf"], [INF, -INF, 0]),
    (dict(positive=True, finite=False), "a positive number", [0, -INF, NAN], [INF, 1]),
])
def test_check_real_bounds(kwargs: dict, requirement: str, rejected: list, accepted: list) -> None:
    for value in accepted:
        assert check_real("Owner", "x", value, **kwargs) == float(value)
    for value in rejected:
        with pytest.raises(ValueError, match=f"^Owner\\.x must be {requirement}, got {re.escape(repr(value))}$"):
            check_real("Owner", "x", value, **kwargs)


def test_wording_without_owner_and_long_values_cut() -> None:
    with pytest.raises(ValueError, match=r"^dt must be a positive finite number, got -0\.1$"):
        check_real(None, "dt", -0.1, positive=True)
    with pytest.raises(ValueError, match=r"got 10{199}… \(401 characters\)$"):
        check_real("Owner", "x", 10 ** 400)


def test_check_range() -> None:
    assert check_range("W", "g", 0, 0.0, 1.0, high_open=True) == 0.0
    assert check_range("W", "g", np.float32(1.0), 0.0, 1.0) == 1.0
    for value in (1.0, -0.1, NAN, INF, True, "0.5"):
        pattern = rf"^W\.g must be a finite number in \[0, 1\), got {re.escape(repr(value))}$"
        with pytest.raises(ValueError, match=pattern):
            check_range("W", "g", value, 0.0, 1.0, high_open=True)
    with pytest.raises(ValueError, match=r"^W\.g must be a finite number in \(0, 1\], got 0$"):
        check_range("W", "g", 0, 0.0, 1.0, low_open=True)


@pytest.mark.parametrize("value", [2, 10, np.int64(2), np.uint8(7)])
def test_check_int_accepts(value: object) -> None:
    out = check_int("Owner", "n", value, 2)
    assert type(out) is int and out == int(value)


@pytest.mark.parametrize("value", [1, 0, -3, 2.0, 2.5, NAN, INF, True, np.bool_(True), "3", None])
def test_check_int_rejects(value: object) -> None:
    with pytest.raises(ValueError, match=rf"^Owner\.n must be an integer >= 2, got {re.escape(repr(value))}$"):
        check_int("Owner", "n", value, 2)


def test_check_choice() -> None:
    assert check_choice("Owner", "shape", "line", ("line", "wedge")) == "line"
    for value in ("hexagon", "", "Line", 0, True, None, ["line"]):
        with pytest.raises(ValueError, match=rf"^Owner\.shape must be one of 'line', 'wedge', "
                                             rf"got {re.escape(repr(value))}$"):
            check_choice("Owner", "shape", value, ("line", "wedge"))


def test_check_array() -> None:
    arr = check_array("S", "offsets", [[0, 1], [2, 3]], (None, 2))
    assert arr.dtype == np.float64 and arr.shape == (2, 2)
    assert np.isnan(check_array("S", "v", [NAN], (1,), finite=False)).all()
    with pytest.raises(ValueError, match=r"^S\.offsets must be a finite real array of shape n×2 \(rows\), "
                                         r"got \[\[0, 1, 2\]\] \(shape \(1, 3\)\)$"):
        check_array("S", "offsets", [[0, 1, 2]], (None, 2), hint=" (rows)")
    with pytest.raises(ValueError, match=r"^S\.offsets must be a finite real array of shape n×2, "
                                         r"got \[\[0, nan\]\] \(NaN or inf\)$"):
        check_array("S", "offsets", [[0, NAN]], (None, 2))
    for value in ([[True, 0.0]], "ab", [[1, "x"]]):
        with pytest.raises(ValueError, match=r"^S\.offsets must be real numbers"):
            check_array("S", "offsets", value, (None, 2))


# ------------------------------------------------------------------------------ fields checked with the helper
def test_generator_clear_by_is_a_fraction_of_the_episode() -> None:
    from formation_env.generator import check_generator_args

    assert check_generator_args(n=3, clear_by=1)["clear_by"] == 1.0
    assert check_generator_args(n=3, clear_by=np.float32(0.5))["clear_by"] == 0.5
    assert check_generator_args(n=3)["clear_by"] is None
    for value in (1.5, 0, 0.0, -0.2, NAN, INF, True, "late"):
        with pytest.raises(ValueError, match=rf"^generate_scenario\.clear_by must be a finite number in \(0, 1\], "
                                             rf"got {re.escape(repr(value))}$"):
            check_generator_args(n=3, clear_by=value)


def test_generator_cross_field_and_rng_checks_name_the_field() -> None:
    from formation_env.generator import check_generator_args, communication_graph

    assert type(check_generator_args(n=3, seed=np.int64(4))["seed"]) is int
    with pytest.raises(ValueError, match=r"^generate_scenario\.duration must be at least one step dt = 1\.0, "
                                         r"got 0\.5$"):
        check_generator_args(n=3, dt=1.0, duration=0.5)
    with pytest.raises(ValueError, match=r"^generate_scenario\.start_noise must be below .* got 0\.4$"):
        check_generator_args(n=3, start_noise=0.4)
    with pytest.raises(ValueError, match=r"^communication_graph\.rng must be a numpy Generator for graph='random', "
                                         r"got 7$"):
        communication_graph(5, "random", 7)


def _scenario():
    from formation_env import make_scenario

    return make_scenario("case3")


@pytest.mark.parametrize(("kwargs", "message"), [
    (dict(dpi=0), r"Renderer\.dpi must be an integer >= 1, got 0"),
    (dict(dpi=72.5), r"Renderer\.dpi must be an integer >= 1, got 72\.5"),
    (dict(dpi=True), r"Renderer\.dpi must be an integer >= 1, got True"),
    (dict(width=15), r"Renderer\.width must be an integer >= 16, got 15"),
    (dict(height="480"), r"Renderer\.height must be an integer >= 16, got '480'"),
])
def test_renderer_options(kwargs: dict, message: str) -> None:
    from formation_env.render import Renderer

    with pytest.raises(ValueError, match=f"^{message}$"):
        Renderer(_scenario(), **kwargs)
    r = Renderer(_scenario(), width=np.int64(32), height=20, dpi=np.int32(50))
    assert (r.width, r.height, r.dpi) == (32, 20, 50) and type(r.dpi) is int
    with pytest.raises(ValueError, match=r"^Renderer\.scenario must be a Scenario, got str$"):
        Renderer("case3")


def test_render_frame_fields() -> None:
    from formation_env.render import RenderFrame

    good = dict(time=0.0, positions=np.zeros((2, 2)), headings=np.zeros(2), leader_pose=np.zeros(3),
                slots=np.zeros((2, 2)))
    assert RenderFrame(**good).time == 0.0
    for change, message in ((dict(time=NAN), r"RenderFrame\.time must be a finite number, got nan"),
                            (dict(time="0"), r"RenderFrame\.time must be a finite number, got '0'"),
                            (dict(headings=np.zeros(3)), r"RenderFrame\.headings must be a real array of shape 2"),
                            (dict(slots=[["a", "b"], ["c", "d"]]), r"RenderFrame\.slots must be real numbers"),
                            (dict(leader_trail=np.zeros((4, 5))), r"RenderFrame\.leader_trail must be a real array "
                                                                  r"of shape n×2"),
                            (dict(collided=np.zeros(3, bool)), r"RenderFrame\.collided must be 2 bools"),
                            (dict(collided=np.array([0.5, 0.0])), r"RenderFrame\.collided must be 2 bools")):
        with pytest.raises(ValueError, match=f"^{message}"):
            RenderFrame(**{**good, **change})
    frame = RenderFrame(**good, leader_trail=np.zeros((4, 3)), collided=[1, 0])  # poses: x, y kept
    assert frame.leader_trail.shape == (4, 2) and frame.collided.tolist() == [True, False]
    assert np.isnan(RenderFrame(**{**good, "positions": [[NAN, 0.0], [0.0, 0.0]]}).positions[0, 0])


def test_plot_options(tmp_path) -> None:
    from formation_env import plots
    from formation_env.render import RenderFrame

    sc = _scenario()
    frame = RenderFrame(0.0, np.zeros((sc.n, 2)), np.zeros(sc.n), np.zeros(3), np.zeros((sc.n, 2)))
    cases = [(dict(fps=0), r"write_animation\.fps must be a positive finite number, got 0"),
             (dict(fps=NAN), r"write_animation\.fps must be a positive finite number, got nan"),
             (dict(fps="10"), r"write_animation\.fps must be a positive finite number, got '10'"),
             (dict(width=8), r"write_animation\.width must be an integer >= 16, got 8"),
             (dict(height=100.0), r"write_animation\.height must be an integer >= 16, got 100\.0")]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=f"^{message}$"):
            plots.write_animation([frame], sc, tmp_path / "x.gif", **kwargs)
    with pytest.raises(ValueError, match=r"^write_animation\.frames\[1\] must be a RenderFrame, got int$"):
        plots.write_animation([frame, 3], sc, tmp_path / "x.gif")
    with pytest.raises(ValueError, match=r"^write_animation\.frames must hold at least one frame"):
        plots.write_animation([], sc, tmp_path / "x.gif")
    assert list(tmp_path.iterdir()) == []
    for kwargs, message in ((dict(width=0), r"new_figure\.width must be a positive finite number, got 0"),
                            (dict(height=INF), r"new_figure\.height must be a positive finite number, got inf"),
                            (dict(dpi=0), r"new_figure\.dpi must be an integer >= 1, got 0")):
        with pytest.raises(ValueError, match=f"^{message}$"):
            plots.new_figure(**{"width": 4, "height": 3, **kwargs})


def test_plot_arrays_name_function_and_field() -> None:
    from formation_env import plots

    sc = _scenario()
    pos = np.zeros((5, sc.n, 2))
    with pytest.raises(ValueError, match=r"^plot_trajectories\.positions must be a real array of shape T×n×2 "
                                         r"\(T >= 1 samples, n robots\), got shape \(5, 2\)$"):
        plots.plot_trajectories(pos[..., 0], np.zeros((5, 2)), sc)
    with pytest.raises(ValueError, match=r"^plot_trajectories\.positions must be a real array of shape T×n×2"):
        plots.plot_trajectories(np.zeros((0, sc.n, 2)), np.zeros((5, 2)), sc)
    with pytest.raises(ValueError, match=r"^plot_comparison\.leader_positions must be a real array of shape T×2 "
                                         r"\(or T×3 poses\), got shape \(5, 4\)$"):
        plots.plot_comparison({"a": pos}, np.zeros((5, 4)), sc)
    with pytest.raises(ValueError, match=r"^plot_errors\.times must be real numbers"):
        plots.plot_errors(["0", "1"], pos)
    with pytest.raises(ValueError, match=r"^plot_error_comparison\.times\['a'\] must be real numbers"):
        plots.plot_error_comparison({"a": [True] * 5}, {"a": pos})


def test_leader_profile_start_and_trajectory_arguments() -> None:
    from formation_env import LeaderProfile
    from formation_env.leader import leader_trajectory

    assert LeaderProfile(start=np.array([1, 2, 0.5])).start == (1.0, 2.0, 0.5)
    for start, detail in (((0.0, 0.0), r"of shape 3 \(x, y, theta\), got \(0\.0, 0\.0\) \(shape \(2,\)\)"),
                          ([[0.0, 0.0, 0.0]], r"of shape 3 \(x, y, theta\), got \[\[0\.0, 0\.0, 0\.0\]\]"),
                          ((0.0, NAN, 0.0), r"of shape 3 \(x, y, theta\), got \(0\.0, nan, 0\.0\) \(NaN or inf\)")):
        with pytest.raises(ValueError, match=rf"^leader\.start must be a finite real array {detail}"):
            LeaderProfile(start=start)
    with pytest.raises(ValueError, match=r"^leader\.start must be real numbers"):
        LeaderProfile(start=(0.0, True, 0.0))
    prof = LeaderProfile()
    poses, commands = leader_trajectory(prof, 0.1, 0)
    assert poses.shape == (1, 3) and commands.shape == (0, 2)
    for args, kwargs, message in (((prof, 0.0, 5), {}, r"leader_trajectory\.dt must be a positive finite number, "
                                                       r"got 0\.0"),
                                  ((prof, 0.1, -1), {}, r"leader_trajectory\.steps must be an integer >= 0, got -1"),
                                  ((prof, 0.1, 2.0), {}, r"leader_trajectory\.steps must be an integer >= 0, got 2\.0"),
                                  ((prof, 0.1, 2), dict(first_step=-3),
                                   r"leader_trajectory\.first_step must be an integer >= 0, got -3"),
                                  ((prof, 0.1, 2), dict(start=np.zeros(2)),
                                   r"leader_trajectory\.start must be a finite real array of shape 3"),
                                  (("case3", 0.1, 2), {}, r"leader_trajectory\.profile must be a LeaderProfile, "
                                                          r"got str")):
        with pytest.raises(ValueError, match=f"^{message}"):
            leader_trajectory(*args, **kwargs)


def test_benchmark_configs() -> None:
    from benchmarks.reproduce import ReproduceConfig
    from benchmarks.throughput import ThroughputConfig

    cfg = ThroughputConfig(robots=[3, np.int64(5)], threads=2)
    assert cfg.robots == (3, 5) and type(cfg.robots[1]) is int
    for kwargs, message in ((dict(robots=(3, 0)), r"ThroughputConfig\.robots\[1\] must be an integer >= 1, got 0"),
                            (dict(robots=()), r"ThroughputConfig\.robots must be a non-empty sequence"),
                            (dict(robots=5), r"ThroughputConfig\.robots must be a non-empty sequence"),
                            (dict(plant="hover"), r"ThroughputConfig\.plant must be one of 'dynamic', 'kinematic'"),
                            (dict(min_seconds=0), r"ThroughputConfig\.min_seconds must be a positive finite number"),
                            (dict(min_steps=0), r"ThroughputConfig\.min_steps must be an integer >= 1, got 0"),
                            (dict(seed=-1), r"ThroughputConfig\.seed must be an integer >= 0, got -1"),
                            (dict(threads=0), r"ThroughputConfig\.threads must be an integer >= 1, got 0")):
        with pytest.raises(ValueError, match=f"^{message}"):
            ThroughputConfig(**kwargs)
    for kwargs, message in ((dict(profile="fast"), r"ReproduceConfig\.profile must be one of 'seed', 'corrected', "
                                                   r"got 'fast'"),
                            (dict(solver="cvx"), r"ReproduceConfig\.solver must be one of 'ipopt', 'sqp', got 'cvx'"),
                            (dict(prediction="euler"), r"ReproduceConfig\.prediction must be one of 'rk4', 'cvodes', "
                                                       r"got 'euler'")):
        with pytest.raises(ValueError, match=f"^{message}$"):
            ReproduceConfig(**kwargs)


def test_sweep_numbers(tmp_path) -> None:
    from benchmarks.compare import closed_loop
    from benchmarks.sweep.bench import measure_engine
    from benchmarks.sweep.engine import ray_session, run_sweep
    from benchmarks.sweep.spec import spec_from_toml
    from benchmarks.sweep.store import ResultWriter

    text = 'name = "t"\nseeds = [0]\n[[grid]]\nn = 2\nduration = 1.0\n[[controllers]]\nname = "dlpc"\n'
    spec = spec_from_toml(text, "t.toml")
    for kwargs, message in ((dict(repeats=0), r"measure_engine\.repeats must be an integer >= 1, got 0"),
                            (dict(workers=(1, 0)), r"measure_engine\.workers\[1\] must be an integer >= 1, got 0"),
                            (dict(workers=()), r"measure_engine\.workers must be a non-empty sequence"),
                            (dict(workers=2), r"measure_engine\.workers must be a non-empty sequence")):
        with pytest.raises(ValueError, match=f"^{message}"):
            measure_engine(spec, **kwargs)
    with pytest.raises(ValueError, match=r"^ray_session\.workers must be an integer >= 1, got 0$"):
        with ray_session(0):
            pass
    for kwargs, message in ((dict(retries=-1), r"run_sweep\.retries must be an integer >= 0, got -1"),
                            (dict(kill_grace=-1.0), r"run_sweep\.kill_grace must be a non-negative finite number"),
                            (dict(flush_rows=0), r"run_sweep\.flush_rows must be an integer >= 1, got 0")):
        with pytest.raises(ValueError, match=f"^{message}"):
            run_sweep(spec, tmp_path / "s", **kwargs)
    assert not (tmp_path / "s").exists()
    with pytest.raises(ValueError, match=r"^ResultWriter\.flush_rows must be an integer >= 1, got 0$"):
        ResultWriter(tmp_path, flush_rows=0)
    sc = _scenario()
    with pytest.raises(ValueError, match=r"^closed_loop\.seed must be an integer >= 0, got -1$"):
        closed_loop("dlpc", sc, "kinematic", -1)
    with pytest.raises(ValueError, match=r"^closed_loop\.time_limit must be a positive finite number, got 0$"):
        closed_loop("dlpc", sc, "kinematic", 0, time_limit=0)
    for key, value, message in (("seeds", "[-1]", r"seeds\[0\] must be an integer >= 0, got -1"),
                                ("max_cycles", "0", r"max_cycles must be an integer >= 1, got 0"),
                                ("time_limit", "nan", r"time_limit must be a positive finite number, got nan")):
        with pytest.raises(ValueError, match=f"^bad\\.toml: {message}$"):
            spec_from_toml(text.replace('seeds = [0]\n', f"{key} = {value}\n"), "bad.toml")


def test_ppo_net_arch_entries() -> None:
    from baselines.ppo import PPOConfig

    assert PPOConfig(net_arch=[32, np.int64(16)]).net_arch == (32, 16)
    with pytest.raises(ValueError, match=r"^PPOConfig\.net_arch\[1\] must be an integer >= 1, got 0$"):
        PPOConfig(net_arch=(64, 0))
    for value in ((), "64", 64):
        with pytest.raises(ValueError, match=r"^PPOConfig\.net_arch must be a non-empty sequence of layer widths"):
            PPOConfig(net_arch=value)
