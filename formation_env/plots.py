"""Publication-style figures of formation runs: trajectories, tracking errors, comparisons, GIFs.

Every function builds its own :class:`matplotlib.figure.Figure` on an explicit Agg canvas (no pyplot,
no global state), returns it and, when ``path`` is given, writes a PNG atomically.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from wmr_infra.files import atomic_path

from .numbers import check_int, check_real, real_array
from .render import Renderer, RenderFrame, robot_colors
from .scenario import Scenario

__all__ = ["CONTROLLER_COLORS", "new_figure", "save_figure", "plot_trajectories", "plot_errors", "plot_comparison",
           "plot_error_comparison", "write_animation"]

logger = logging.getLogger(__name__)

PathLike = str | os.PathLike
_ROBOT_STYLES = ("-", "--", ":", "-.")
CONTROLLER_COLORS: tuple[str, ...] = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b",
                                      "#e377c2", "#17becf", "#bcbd22", "#7f7f7f")
"""Colours of controllers in comparison figures, in order."""
#: Above this many robots the per-robot legend entries and the formation polygon are left out.
_MAX_LEGEND_ROBOTS = 10


def new_figure(width: float, height: float, dpi: int = 120) -> Figure:
    """A figure of ``width`` × ``height`` inches (positive) at ``dpi`` (an integer >= 1) on its own Agg
    canvas (no pyplot state)."""
    owner = "new_figure"
    fig = Figure(figsize=(check_real(owner, "width", width, positive=True),
                          check_real(owner, "height", height, positive=True)), dpi=check_int(owner, "dpi", dpi, 1))
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: PathLike | None) -> None:
    """Write ``fig`` as a PNG to ``path`` atomically (nothing when ``path`` is None)."""
    if path is None:
        return
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    logger.debug("wrote %s", path)


def _positions(owner: str, name: str, value: np.ndarray) -> np.ndarray:
    """(T, n, 2) real values, T >= 1 (NaN and inf are left out of the drawing)."""
    arr = real_array(value, f"{owner}.{name}")
    if arr.ndim != 3 or arr.shape[2] != 2 or arr.shape[0] == 0:
        raise ValueError(f"{owner}.{name} must be a real array of shape T×n×2 (T >= 1 samples, n robots), "
                         f"got shape {arr.shape}")
    return arr


def _times(owner: str, name: str, value: np.ndarray) -> np.ndarray:
    """(T,) real times."""
    return real_array(value, f"{owner}.{name}").reshape(-1)


def _leader(owner: str, value: np.ndarray) -> np.ndarray:
    """(T, 2) leader positions of (T, 2) positions or (T, 3) poses."""
    arr = real_array(value, f"{owner}.leader_positions")
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise ValueError(f"{owner}.leader_positions must be a real array of shape T×2 (or T×3 poses), "
                         f"got shape {arr.shape}")
    return arr[:, :2]


def _robot_labels(labels: Sequence[str] | None, n: int) -> list[str]:
    if labels is None:
        return [f"robot {i}" for i in range(n)]
    labels = list(labels)
    if len(labels) != n:
        raise ValueError(f"labels must name all {n} robots, got {len(labels)}")
    return labels


def _draw_obstacles(ax: Axes, scenario: Scenario, *, label: bool = True, centres: np.ndarray | None = None) -> None:
    """The obstacles and their safe circles; moving obstacles (``centres`` (T, m, 2)): their paths
    (dotted) and the obstacles where they end."""
    obstacles = scenario.obstacle_array
    if centres is not None:
        for k in range(centres.shape[1]):
            ax.plot(centres[:, k, 0], centres[:, k, 1], color="0.4", linestyle=":", linewidth=1.0, zorder=1,
                    label="obstacle path" if label and k == 0 else None)
        obstacles = np.column_stack([centres[-1], obstacles[:, 2]])
    for k, ((x, y, r), safe) in enumerate(zip(obstacles, scenario.safe_radii)):
        ax.add_patch(Circle((x, y), r, facecolor="0.6", edgecolor="0.3", linewidth=0.8, zorder=1,
                            label="obstacle" if label and k == 0 else None))
        ax.add_patch(Circle((x, y), safe, facecolor="none", edgecolor="0.3", linestyle="--",
                            linewidth=0.8, zorder=1, label="safe radius" if label and k == 0 else None))


def _draw_leader(ax: Axes, leader: np.ndarray) -> None:
    ax.plot(leader[:, 0], leader[:, 1], color="black", linestyle="--", linewidth=1.2, zorder=3, label="leader")
    ax.plot(leader[0, 0], leader[0, 1], marker="o", color="black", markersize=5, linestyle="none", zorder=4)
    ax.plot(leader[-1, 0], leader[-1, 1], marker="*", color="black", markersize=10, linestyle="none", zorder=4)


def _xy_figure(arrays: Sequence[np.ndarray], scenario: Scenario) -> Figure:
    """A figure for one equal-aspect x–y axes, its height fitted to the data's aspect ratio, with
    room on the right for the legend."""
    pts = [a.reshape(-1, 2) for a in arrays]
    obs = scenario.obstacle_array
    if len(obs):
        r = scenario.safe_radii[:, None]
        pts += [obs[:, :2] - r, obs[:, :2] + r]
    pts = np.concatenate(pts)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    dx, dy = (np.ptp(pts, axis=0) if len(pts) else np.ones(2)) + 1e-9
    axes_w = 6.0
    height = float(np.clip(axes_w * dy / dx * 1.1 + 1.0, 3.8, 8.0))
    return new_figure(axes_w + 2.2, height)


def _legend_outside(ax: Axes, handles: list, texts: list[str]) -> None:
    ax.legend(handles, texts, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
              fontsize="small", framealpha=0.9)


def _finish_xy(ax: Axes, title: str | None) -> None:
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, color="0.9", linewidth=0.6)
    ax.set_axisbelow(True)
    ax.margins(0.05)
    if title:
        ax.set_title(title)


def _centres(owner: str, obstacle_positions: np.ndarray | None, scenario: Scenario) -> np.ndarray | None:
    """The obstacles' centres (T, m, 2) checked against the scenario (None stays None)."""
    if obstacle_positions is None:
        return None
    centres = real_array(obstacle_positions, f"{owner}: obstacle_positions")
    if centres.ndim != 3 or centres.shape[1:] != (len(scenario.obstacles), 2):
        raise ValueError(f"{owner}: obstacle_positions must be (T, {len(scenario.obstacles)}, 2), got {centres.shape}")
    return centres


def plot_trajectories(positions: np.ndarray, leader_positions: np.ndarray, scenario: Scenario, *,
                      labels: Sequence[str] | None = None, title: str | None = None,
                      path: PathLike | None = None, obstacle_positions: np.ndarray | None = None) -> Figure:
    """Robot and leader paths in the plane, with obstacles and the final formation.

    Parameters
    ----------
    positions : (T, n, 2) robot positions (point C) [m]
    leader_positions : (T, 2) leader positions [m] ((T, 3) poses are accepted)
    scenario : supplies the obstacles and their safe radii
    labels : n legend names; ``robot 0 … robot n−1`` by default
    title : axes title
    path : if given, the figure is saved there as PNG (atomically)
    obstacle_positions : (T, m, 2) the obstacles' centres at each sample (moving obstacles, as
        :class:`~formation_env.rollout.EpisodeLog` records them); None: the scenario's, fixed

    Returns
    -------
    The figure: paths (solid, one colour per robot), starts (○), ends (■), leader (dashed black,
    start ●, end ★), obstacles with dashed safe circles (moving ones where they end, their paths
    dotted), the formation at the last time (thin polygon).
    """
    pos = _positions("plot_trajectories", "positions", positions)
    leader = _leader("plot_trajectories", leader_positions)
    n = pos.shape[1]
    names = _robot_labels(labels, n)
    colors = robot_colors(n)
    few = n <= _MAX_LEGEND_ROBOTS

    centres = _centres("plot_trajectories", obstacle_positions, scenario)
    fig = _xy_figure([pos, leader] + ([centres] if centres is not None else []), scenario)
    ax = fig.add_subplot()
    _draw_obstacles(ax, scenario, centres=centres)
    for i in range(n):
        ax.plot(pos[:, i, 0], pos[:, i, 1], color=colors[i], linewidth=1.4, zorder=2,
                label=names[i] if few else ("robots" if i == 0 else None))
    ax.scatter(pos[0, :, 0], pos[0, :, 1], s=36, facecolors="white", edgecolors=colors, linewidths=1.4,
               zorder=5)
    ax.scatter(pos[-1, :, 0], pos[-1, :, 1], s=36, marker="s", color=colors, edgecolors="black",
               linewidths=0.6, zorder=5)
    if 2 <= n <= 20:
        ring = np.vstack([pos[-1], pos[-1, :1]]) if n >= 3 else pos[-1]
        ax.plot(ring[:, 0], ring[:, 1], color="0.35", linewidth=0.7, zorder=2.5, label="final formation")
    _draw_leader(ax, leader)
    # Proxy entries for the start / end markers.
    handles, texts = ax.get_legend_handles_labels()
    handles += [Line2D([], [], marker="o", color="0.3", markerfacecolor="white", linestyle="none"),
                Line2D([], [], marker="s", color="0.3", markeredgecolor="black", linestyle="none")]
    texts += ["start", "end"]
    _finish_xy(ax, title)
    _legend_outside(ax, handles, texts)
    fig.tight_layout()
    save_figure(fig, path)
    return fig


def plot_errors(times: np.ndarray, errors: np.ndarray, *, labels: Sequence[str] | None = None,
                title: str | None = None, path: PathLike | None = None) -> Figure:
    """Absolute formation-tracking errors against time.

    Parameters
    ----------
    times : (T,) times [s]
    errors : (T, n, 2) errors ``(e_x, e_y)`` of each robot [m]
    labels : n legend names; ``robot 0 … robot n−1`` by default
    title : figure title
    path : if given, the figure is saved there as PNG (atomically)

    Returns
    -------
    The figure: two stacked axes, ``|e_x|`` above ``|e_y|``, one line per robot.
    """
    t = _times("plot_errors", "times", times)
    err = _positions("plot_errors", "errors", errors)
    if err.shape[0] != t.shape[0]:
        raise ValueError(f"plot_errors: times has {t.shape[0]} samples, errors has {err.shape[0]}")
    n = err.shape[1]
    names = _robot_labels(labels, n)
    colors = robot_colors(n)
    fig = new_figure(7.0, 5.0)
    axes = fig.subplots(2, 1, sharex=True)
    for k, (ax, comp) in enumerate(zip(axes, ("x", "y"))):
        for i in range(n):
            ax.plot(t, np.abs(err[:, i, k]), color=colors[i], linewidth=1.2,
                    label=names[i] if n <= _MAX_LEGEND_ROBOTS else None)
        ax.set_ylabel(f"$|e_{comp}|$ [m]")
        ax.grid(True, color="0.9", linewidth=0.6)
        ax.set_ylim(bottom=0.0)
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
    if n <= _MAX_LEGEND_ROBOTS:
        axes[0].legend(loc="upper right", fontsize="small", framealpha=0.85)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)
    return fig


def plot_comparison(runs: Mapping[str, np.ndarray], leader_positions: np.ndarray, scenario: Scenario, *,
                    title: str | None = None, path: PathLike | None = None,
                    obstacle_positions: np.ndarray | None = None) -> Figure:
    """Trajectories of several controllers on one axes.

    Parameters
    ----------
    runs : controller name → (T, n, 2) robot positions [m]; T may differ between runs
    leader_positions : (T, 2) leader positions [m]
    scenario : supplies the obstacles and their safe radii
    title : axes title
    path : if given, the figure is saved there as PNG (atomically)
    obstacle_positions : (T, m, 2) the obstacles' centres at each sample (moving obstacles: their
        paths do not depend on the robots, so one run's record serves all); None: the scenario's, fixed

    Returns
    -------
    The figure: one colour per controller, one line style per robot, the leader dashed black,
    moving obstacles where they end with their paths dotted.
    """
    if not runs:
        raise ValueError("runs is empty")
    arrays = {name: _positions("plot_comparison", f"runs[{name!r}]", p) for name, p in runs.items()}
    n = next(iter(arrays.values())).shape[1]
    for name, p in arrays.items():
        if p.shape[1] != n:
            raise ValueError(f"runs[{name!r}] has {p.shape[1]} robots, expected {n}")
    leader = _leader("plot_comparison", leader_positions)
    centres = _centres("plot_comparison", obstacle_positions, scenario)
    fig = _xy_figure([*arrays.values(), leader] + ([centres] if centres is not None else []), scenario)
    ax = fig.add_subplot()
    _draw_obstacles(ax, scenario, centres=centres)
    handles: list = []
    texts: list[str] = []
    for c, (name, p) in enumerate(arrays.items()):
        color = CONTROLLER_COLORS[c % len(CONTROLLER_COLORS)]
        for i in range(n):
            ax.plot(p[:, i, 0], p[:, i, 1], color=color, linestyle=_ROBOT_STYLES[i % len(_ROBOT_STYLES)],
                    linewidth=1.3, alpha=0.9, zorder=2)
        ax.scatter(p[-1, :, 0], p[-1, :, 1], s=22, marker="s", color=color, edgecolors="black",
                   linewidths=0.5, zorder=5)
        handles.append(Line2D([], [], color=color, linewidth=2.0))
        texts.append(name)
    first = next(iter(arrays.values()))
    ax.scatter(first[0, :, 0], first[0, :, 1], s=30, facecolors="white", edgecolors="black", linewidths=1.0,
               zorder=5)
    _draw_leader(ax, leader)
    if n <= _MAX_LEGEND_ROBOTS:
        for i in range(n):
            handles.append(Line2D([], [], color="0.4", linestyle=_ROBOT_STYLES[i % len(_ROBOT_STYLES)]))
            texts.append(f"robot {i}")
    h, t = ax.get_legend_handles_labels()
    _finish_xy(ax, title)
    _legend_outside(ax, handles + h, texts + t)
    fig.tight_layout()
    save_figure(fig, path)
    return fig


def plot_error_comparison(times: np.ndarray | Mapping[str, np.ndarray], runs: Mapping[str, np.ndarray], *,
                          path: PathLike | None = None) -> Figure:
    """Tracking errors of several controllers side by side.

    Parameters
    ----------
    times : (T,) times [s] shared by all runs, or controller name → (T,) times
    runs : controller name → (T, n, 2) errors ``(e_x, e_y)`` [m]
    path : if given, the figure is saved there as PNG (atomically)

    Returns
    -------
    The figure: a 2 × k grid, rows ``|e_x|`` and ``|e_y|``, one column per controller; the y axis
    is shared along each row (so controllers compare directly), the time axis along each column.
    """
    if not runs:
        raise ValueError("runs is empty")
    k = len(runs)
    fig = new_figure(max(4.0, 3.2 * k), 5.0)
    axes = np.asarray(fig.subplots(2, k, sharex="col", sharey="row", squeeze=False))
    for c, (name, e) in enumerate(runs.items()):
        err = _positions("plot_error_comparison", f"runs[{name!r}]", e)
        t = _times("plot_error_comparison", f"times[{name!r}]" if isinstance(times, Mapping) else "times",
                   times[name] if isinstance(times, Mapping) else times)
        if t.shape[0] != err.shape[0]:
            raise ValueError(f"runs[{name!r}] has {err.shape[0]} samples, times has {t.shape[0]}")
        n = err.shape[1]
        colors = robot_colors(n)
        for r, comp in enumerate(("x", "y")):
            ax = axes[r, c]
            for i in range(n):
                ax.plot(t, np.abs(err[:, i, r]), color=colors[i], linewidth=1.1,
                        label=f"robot {i}" if n <= _MAX_LEGEND_ROBOTS else None)
            ax.grid(True, color="0.9", linewidth=0.6)
            ax.set_ylim(bottom=0.0)
            if c == 0:
                ax.set_ylabel(f"$|e_{comp}|$ [m]")
        axes[0, c].set_title(name)
        axes[1, c].set_xlabel("time [s]")
    if axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, -1].legend(loc="upper right", fontsize="small", framealpha=0.85)
    fig.tight_layout()
    save_figure(fig, path)
    return fig


def write_animation(frames: Sequence[RenderFrame], scenario: Scenario, path: PathLike, *, fps: float = 10,
                    width: int = 480, height: int = 480) -> Path:
    """Render ``frames`` with :class:`Renderer` and write an animated, looping GIF atomically.

    Parameters
    ----------
    frames : the frames, in order (at least one)
    scenario : the scenario the frames belong to
    path : output file (GIF whatever its suffix)
    fps : frames per second, a positive number (GIF delays are whole milliseconds)
    width, height : frame size [px], integers >= 16

    Returns
    -------
    ``Path(path)``. Note that GIF writers merge identical consecutive frames.
    """
    from matplotlib.animation import PillowWriter

    owner = "write_animation"
    frames = list(frames)
    if not frames:
        raise ValueError(f"{owner}.frames must hold at least one frame, got none")
    bad = next((k for k, f in enumerate(frames) if not isinstance(f, RenderFrame)), None)
    if bad is not None:
        raise ValueError(f"{owner}.frames[{bad}] must be a RenderFrame, got {type(frames[bad]).__name__}")
    fps = check_real(owner, "fps", fps, positive=True)
    width, height = check_int(owner, "width", width, 16), check_int(owner, "height", height, 16)
    renderer = Renderer(scenario, width=width, height=height)
    dpi = 100
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_axis_off()
    target = Path(path)
    try:
        image = ax.imshow(renderer.rgb_array(frames[0]), interpolation="none", aspect="auto")
        writer = PillowWriter(fps=fps)
        with atomic_path(target, suffix=".gif") as tmp:
            with writer.saving(fig, str(tmp), dpi):
                for k, frame in enumerate(frames):
                    if k:
                        image.set_data(renderer.rgb_array(frame))
                    writer.grab_frame()
    finally:
        renderer.close()
    logger.debug("wrote %d frames to %s", len(frames), target)
    return target
