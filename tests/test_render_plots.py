"""Tests of the frame renderer and the figure / animation writers."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from formation_env import plots
from formation_env.registry import make_scenario
from formation_env.render import Renderer, RenderFrame, _display_available, formation_slots


def _straight_run(name: str, steps: int = 40):
    """Synthetic run: the leader and every robot move on straight lines along +x."""
    sc = make_scenario(name)
    t = np.arange(steps + 1) * sc.dt
    speed = 0.5
    leader = np.column_stack([sc.leader.start[0] + speed * t, np.full_like(t, sc.leader.start[1])])
    positions = sc.positions0[None, :, :] + np.stack([speed * t, np.zeros_like(t)], axis=1)[:, None, :]
    slots = np.array([formation_slots(sc, (*p, 0.0)) for p in leader])
    return sc, t, positions, leader, slots


def _frame(sc, t, positions, leader, slots, k: int, trail: int = 10, collided=None) -> RenderFrame:
    lo = max(0, k - trail + 1)
    return RenderFrame(time=float(t[k]), positions=positions[k], headings=np.zeros(sc.n),
                       leader_pose=np.array([*leader[k], 0.0]), slots=slots[k],
                       trails=positions[lo:k + 1], leader_trail=leader[lo:k + 1], collided=collided)


@pytest.fixture(params=["case1.2", "case3"])
def run(request):
    return _straight_run(request.param)


def _no_temp_files(directory: Path) -> bool:
    return not [p for p in directory.iterdir() if p.name.startswith(".")]


# ---------------------------------------------------------------------------- renderer
def test_rgb_array_shape_dtype_and_content(run):
    sc, t, positions, leader, slots = run
    renderer = Renderer(sc, width=320, height=240)
    try:
        img = renderer.rgb_array(_frame(sc, t, positions, leader, slots, 5))
    finally:
        renderer.close()
    assert img.dtype == np.uint8
    assert img.shape == (240, 320, 3)
    assert img.reshape(-1, 3).var(axis=0).sum() > 0
    # Not only grey: the coloured robots are drawn.
    assert (np.ptp(img.astype(int), axis=2) > 60).sum() > 20


def test_rgb_array_changes_when_robots_move(run):
    sc, t, positions, leader, slots = run
    renderer = Renderer(sc, width=200, height=200)
    a = renderer.rgb_array(_frame(sc, t, positions, leader, slots, 0))
    b = renderer.rgb_array(_frame(sc, t, positions, leader, slots, 30))
    # Same state drawn again gives the same image: artists are updated, not accumulated.
    a2 = renderer.rgb_array(_frame(sc, t, positions, leader, slots, 0))
    renderer.close()
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(a, a2)


def test_rgb_array_marks_collisions_in_red():
    sc, t, positions, leader, slots = _straight_run("case1.2")
    renderer = Renderer(sc, width=300, height=300)
    ok = renderer.rgb_array(_frame(sc, t, positions, leader, slots, 3))
    hit = renderer.rgb_array(_frame(sc, t, positions, leader, slots, 3, collided=[False, True, False]))
    renderer.close()

    def red(img):
        r, g, b = (img[..., c].astype(int) for c in range(3))
        return int(((r > 200) & (g < 60) & (b < 60)).sum())

    assert red(hit) > red(ok) + 20


def test_default_size_and_odd_size():
    sc, t, positions, leader, slots = _straight_run("case1.2")
    frame = _frame(sc, t, positions, leader, slots, 2)
    assert Renderer(sc).rgb_array(frame).shape == (640, 640, 3)
    assert Renderer(sc, width=333, height=171, dpi=72).rgb_array(frame).shape == (171, 333, 3)


def test_frame_validation():
    sc, t, positions, leader, slots = _straight_run("case1.2")
    with pytest.raises(ValueError, match="headings"):
        RenderFrame(0.0, positions[0], np.zeros(2), np.zeros(3), slots[0], None, None, np.zeros(3, bool))
    frame = RenderFrame(0.0, positions[0], np.zeros(3), np.zeros(3), slots[0], None, None, None)
    assert frame.collided.dtype == bool and not frame.collided.any()
    other = make_scenario("case3")
    with pytest.raises(ValueError, match="robots"):
        Renderer(other).rgb_array(frame)


def test_formation_slots_world_and_leader_frame():
    sc = make_scenario("case1.2")
    np.testing.assert_allclose(formation_slots(sc, (1.0, 2.0, np.pi / 2)), sc.offsets_array + [1.0, 2.0])
    rot = sc.with_(offsets_frame="leader")
    # Δ = (−1.5, 0) rotated by +90° is (0, −1.5).
    np.testing.assert_allclose(formation_slots(rot, (1.0, 2.0, np.pi / 2))[0], [1.0, 0.5], atol=1e-12)


def test_large_team_skips_edges_and_renders():
    import scipy.sparse as sp

    from formation_env.scenario import Scenario

    n = 250
    xs = np.arange(n) % 25 * 0.5
    ys = np.arange(n) // 25 * 0.5
    ring = sp.diags([np.ones(n - 1), np.ones(n - 1)], [1, -1], shape=(n, n), format="csr")
    sc = Scenario(name="big", initial_poses=np.column_stack([xs, ys, np.zeros(n)]),
                  offsets=np.column_stack([xs, ys]) - 20.0, adjacency=ring,
                  leader_gains=np.r_[1.0, np.zeros(n - 1)])
    renderer = Renderer(sc, width=200, height=200)
    frame = RenderFrame(0.0, sc.positions0, np.zeros(n), np.array([20.0, 20.0, 0.0]),
                        sc.positions0, None, None, None)
    img = renderer.rgb_array(frame)
    assert img.shape == (200, 200, 3) and img.var() > 0
    assert "edges" not in renderer._art


def test_display_detection():
    assert _display_available({}, "linux") is False
    assert _display_available({"DISPLAY": ":0"}, "linux") is True
    assert _display_available({"WAYLAND_DISPLAY": "wayland-0"}, "linux") is True
    assert _display_available({}, "darwin") is True
    assert _display_available({}, "win32") is True


def test_show_headless_returns_none_and_warns_once(monkeypatch, caplog):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    sc, t, positions, leader, slots = _straight_run("case3")
    renderer = Renderer(sc, width=100, height=100)
    with caplog.at_level(logging.WARNING, logger="formation_env.render"):
        assert renderer.show(_frame(sc, t, positions, leader, slots, 1)) is None
        assert renderer.show(_frame(sc, t, positions, leader, slots, 2)) is None
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING and "no display" in r.getMessage()]
    assert len(warnings) == 1
    renderer.close()
    renderer.close()  # idempotent


def test_show_with_non_interactive_backend_does_not_raise(monkeypatch, caplog):
    plt = pytest.importorskip("matplotlib.pyplot")
    if plt.get_backend().lower() != "agg":
        pytest.skip("needs the Agg backend (MPLBACKEND=Agg)")
    monkeypatch.setenv("DISPLAY", ":99")
    sc, t, positions, leader, slots = _straight_run("case3")
    renderer = Renderer(sc, width=100, height=100)
    with caplog.at_level(logging.WARNING, logger="formation_env.render"):
        assert renderer.show(_frame(sc, t, positions, leader, slots, 1)) is None
    assert any("draws nothing" in r.getMessage() for r in caplog.records)
    renderer.close()


# ---------------------------------------------------------------------------- figures
def _check_png(path: Path) -> None:
    assert path.is_file() and path.stat().st_size > 0
    with Image.open(path) as im:
        assert im.format == "PNG"
        assert im.size[0] > 100 and im.size[1] > 100
        assert np.asarray(im.convert("L")).var() > 0


def test_plot_functions_write_pngs(tmp_path, run):
    sc, t, positions, leader, slots = run
    errors = positions - slots
    other = positions + 0.1 * np.sin(t)[:, None, None]
    figs = {
        "traj.png": plots.plot_trajectories(positions, leader, sc, title="straight", path=tmp_path / "traj.png"),
        "err.png": plots.plot_errors(t, errors, title="errors", path=tmp_path / "err.png"),
        "cmp.png": plots.plot_comparison({"A": positions, "B": other}, leader, sc, path=tmp_path / "cmp.png"),
        "ecmp.png": plots.plot_error_comparison(t, {"A": errors, "B": other - slots},
                                                path=tmp_path / "ecmp.png"),
    }
    for name, fig in figs.items():
        _check_png(tmp_path / name)
        assert fig.axes, name
    assert len(figs["err.png"].axes) == 2
    assert len(figs["ecmp.png"].axes) == 4
    assert _no_temp_files(tmp_path)


def test_plots_without_path_write_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sc, t, positions, leader, slots = _straight_run("case1.2")
    fig = plots.plot_trajectories(positions, leader, sc, labels=["a", "b", "c"])
    texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert {"a", "b", "c", "leader", "obstacle"} <= set(texts)
    assert list(tmp_path.iterdir()) == []


def test_plot_input_validation():
    sc, t, positions, leader, slots = _straight_run("case1.2")
    with pytest.raises(ValueError):
        plots.plot_errors(t[:-1], positions - slots)
    with pytest.raises(ValueError):
        plots.plot_trajectories(positions[..., 0], leader, sc)
    with pytest.raises(ValueError):
        plots.plot_trajectories(positions, leader, sc, labels=["only one"])
    with pytest.raises(ValueError):
        plots.plot_comparison({}, leader, sc)


def test_png_write_replaces_existing_file_atomically(tmp_path):
    sc, t, positions, leader, slots = _straight_run("case1.2")
    target = tmp_path / "traj.png"
    target.write_bytes(b"old contents")
    plots.plot_trajectories(positions, leader, sc, path=target)
    _check_png(target)
    assert target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["traj.png"]


def test_failed_write_keeps_old_file(tmp_path, monkeypatch):
    sc, t, positions, leader, slots = _straight_run("case1.2")
    target = tmp_path / "err.png"
    target.write_bytes(b"old contents")

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    from matplotlib.figure import Figure

    monkeypatch.setattr(Figure, "savefig", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        plots.plot_errors(t, positions - slots, path=target)
    assert target.read_bytes() == b"old contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["err.png"]


# ---------------------------------------------------------------------------- animation
def test_write_animation_gif_frames(tmp_path, run):
    sc, t, positions, leader, slots = run
    frames = [_frame(sc, t, positions, leader, slots, k) for k in range(0, 35, 5)]
    target = tmp_path / "anim.gif"
    target.write_bytes(b"stale")
    out = plots.write_animation(frames, sc, target, fps=5, width=160, height=120)
    assert out == target
    with Image.open(target) as im:
        assert im.format == "GIF"
        assert im.n_frames == len(frames)
        assert im.size == (160, 120)
        assert im.info.get("duration") == 200
    assert sorted(p.name for p in tmp_path.iterdir()) == ["anim.gif"]


def test_write_animation_rejects_empty(tmp_path):
    sc = make_scenario("case3")
    with pytest.raises(ValueError):
        plots.write_animation([], sc, tmp_path / "x.gif")
    assert list(tmp_path.iterdir()) == []
