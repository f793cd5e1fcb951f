"""Frame rendering for the formation environment: off-screen RGB arrays and an optional window.

:class:`Renderer` draws one :class:`RenderFrame` (robots, leader, communication graph, obstacles,
formation slots, trails) on an explicit Agg canvas, so it touches no global matplotlib state.
Only :meth:`Renderer.show` (``render_mode="human"``) imports :mod:`matplotlib.pyplot`, lazily, and it
degrades to a single logged warning on a headless machine.
"""

from __future__ import annotations

import logging
import os
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection, PatchCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from matplotlib.ticker import MaxNLocator

from .numbers import check_array, check_int, check_real, real_array
from .scenario import Scenario

__all__ = ["RenderFrame", "Renderer", "formation_slots", "robot_colors"]

logger = logging.getLogger(__name__)

#: Above this many robots the communication edges are not drawn (speed).
MAX_ROBOTS_FOR_EDGES = 200
#: Smallest drawn robot radius, as a fraction of the larger side of the view (teams of up to 277;
#: larger teams get ``0.2 / sqrt(n)``).
MIN_RADIUS_FRACTION = 0.012

_COLLIDED_FACE = to_rgba("red")
_COLLIDED_EDGE = to_rgba("darkred")
_ROBOT_EDGE = to_rgba("black")
_OBSTACLE_FACE = to_rgba("0.55")
_OBSTACLE_SAFE = to_rgba("0.35")
# tab10 without its red, which is reserved for collisions.
_PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")
_NON_INTERACTIVE_FALLBACK = ("agg", "cairo", "pdf", "pgf", "ps", "svg", "template")


def robot_colors(n: int) -> np.ndarray:
    """One RGBA colour per robot, shape (n, 4): a qualitative palette (no red) up to 9 robots,
    a sampled colormap beyond."""
    if n <= len(_PALETTE):
        return np.array([to_rgba(c) for c in _PALETTE[:n]]).reshape(n, 4)
    from matplotlib import colormaps

    return np.asarray(colormaps["viridis"](np.linspace(0.0, 0.9, n)))


def formation_slots(scenario: Scenario, leader_pose: np.ndarray) -> np.ndarray:
    """Desired positions (n, 2) [m]: the leader's position plus each offset Δ_i.

    The offsets are rotated by the leader's heading when ``scenario.offsets_frame == "leader"``.
    """
    pose = np.asarray(leader_pose, dtype=float).reshape(3)
    return pose[:2] + scenario.offsets_at(float(pose[2]))


def _as_array(name: str, value: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """A real array of ``shape`` (None: any length); NaN and inf are drawn as missing points."""
    return check_array("RenderFrame", name, value, shape, finite=False)


@dataclass(frozen=True, eq=False)
class RenderFrame:
    """Everything one rendered frame shows.

    Attributes
    ----------
    time : simulation time [s]
    positions : (n, 2) point C of each robot [m]
    headings : (n,) headings [rad]
    leader_pose : (3,) leader ``x, y, θ`` [m, m, rad]
    slots : (n, 2) desired formation positions (leader position + offset) [m]
    trails : (T, n, 2) recent robot positions, oldest first, or None
    leader_trail : (T, 2) recent leader positions, oldest first, or None ((T, 3) poses are accepted)
    collided : (n,) bool, robots drawn in red; all False when None
    obstacle_positions : (m, 2) the obstacles' centres now [m] (moving obstacles); None: the
        scenario's
    """

    time: float
    positions: np.ndarray
    headings: np.ndarray
    leader_pose: np.ndarray
    slots: np.ndarray
    trails: np.ndarray | None = None
    leader_trail: np.ndarray | None = None
    collided: np.ndarray | None = None
    obstacle_positions: np.ndarray | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "time", check_real("RenderFrame", "time", self.time))
        pos = _as_array("positions", self.positions, (None, 2))
        n = pos.shape[0]
        set_(self, "positions", pos)
        set_(self, "headings", _as_array("headings", self.headings, (n,)))
        set_(self, "leader_pose", _as_array("leader_pose", self.leader_pose, (3,)))
        set_(self, "slots", _as_array("slots", self.slots, (n, 2)))
        if self.trails is not None:
            set_(self, "trails", _as_array("trails", self.trails, (None, n, 2)))
        if self.leader_trail is not None:
            trail = real_array(self.leader_trail, "RenderFrame.leader_trail")
            if trail.ndim == 2 and trail.shape[1] == 3:  # leader poses: keep x, y
                trail = trail[:, :2]
            set_(self, "leader_trail", _as_array("leader_trail", trail, (None, 2)))
        collided = np.zeros(n, dtype=bool) if self.collided is None else np.asarray(self.collided)
        if collided.shape != (n,) or collided.dtype.kind not in "biu":
            raise ValueError(f"RenderFrame.collided must be {n} bools (one per robot), got {collided.dtype} "
                             f"of shape {collided.shape}")
        set_(self, "collided", collided.astype(bool))
        if self.obstacle_positions is not None:
            set_(self, "obstacle_positions", _as_array("obstacle_positions", self.obstacle_positions, (None, 2)))

    @property
    def n(self) -> int:
        """Number of robots."""
        return self.positions.shape[0]


def _display_available(environ: Any = None, platform: str | None = None) -> bool:
    """Whether a window can plausibly be opened: always on macOS/Windows, on other systems only
    with ``DISPLAY`` or ``WAYLAND_DISPLAY`` set."""
    environ = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    if platform == "darwin" or platform.startswith(("win", "cygwin")):
        return True
    return bool(environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))


def _backend_is_interactive(name: str) -> bool:
    try:
        from matplotlib.backends import BackendFilter, backend_registry

        non_interactive = {b.lower() for b in backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE)}
    except ImportError:  # matplotlib < 3.9
        non_interactive = set(_NON_INTERACTIVE_FALLBACK)
    return name.lower() not in non_interactive


def _finite_rows(*arrays: np.ndarray | None) -> np.ndarray:
    pts = [a.reshape(-1, 2) for a in arrays if a is not None and a.size]
    if not pts:
        return np.zeros((0, 2))
    pts = np.concatenate(pts)
    return pts[np.all(np.isfinite(pts), axis=1)]


class Renderer:
    """Draws :class:`RenderFrame` objects of one scenario.

    Parameters
    ----------
    scenario : the scenario (obstacles, graph, robot radius, name)
    width, height : image size [px], integers >= 16
    dpi : resolution of the figure (font sizes scale with it), an integer >= 1

    Notes
    -----
    Artists are created on the first call and updated afterwards; the view is refitted every frame.
    Not picklable (holds matplotlib objects): an environment should drop it when pickled.
    """

    def __init__(self, scenario: Scenario, *, width: int = 640, height: int = 640, dpi: int = 100) -> None:
        if not isinstance(scenario, Scenario):
            raise ValueError(f"Renderer.scenario must be a Scenario, got {type(scenario).__name__}")
        self.scenario = scenario
        self.width = check_int("Renderer", "width", width, 16)
        self.height = check_int("Renderer", "height", height, 16)
        self.dpi = check_int("Renderer", "dpi", dpi, 1)
        self._n = scenario.n
        self._colors = robot_colors(self._n)
        self._obstacles = scenario.obstacle_array
        self._safe = scenario.safe_radii
        self._draw_edges = self._n <= MAX_ROBOTS_FOR_EDGES
        coo = scenario.A_sparse.tocoo()
        keep = (coo.data > 0) & (coo.row != coo.col)
        pairs = {(min(i, j), max(i, j)) for i, j in zip(coo.row[keep].tolist(), coo.col[keep].tolist())}
        pairs_arr = np.array(sorted(pairs), dtype=int).reshape(-1, 2)
        self._edge_i, self._edge_j = pairs_arr[:, 0], pairs_arr[:, 1]
        self._pinned = np.flatnonzero(scenario.b > 0)
        self._fig: Figure | None = None
        self._art: dict[str, Any] = {}
        self._window: Any = None  # (pyplot figure, image artist) of show()
        self._show_disabled = False

    # ------------------------------------------------------------------ off-screen drawing
    def _setup(self) -> None:
        w, h = self.width, self.height
        # A hair over the exact size so that int() truncation in matplotlib gives w × h.
        fig = Figure(figsize=((w + 1e-3) / self.dpi, (h + 1e-3) / self.dpi), dpi=self.dpi)
        FigureCanvasAgg(fig)
        # Sizes in points grow gently with the image; margins in pixels follow the text (and dpi).
        scale = float(np.clip(np.sqrt(min(w, h) / 640.0), 0.5, 2.0))
        fs = 9.0 * scale
        px = scale * self.dpi / 100.0
        left, right = min(52 * px, 0.3 * w), min(12 * px, 0.1 * w)
        bottom, top = min(34 * px, 0.2 * h), min(28 * px, 0.15 * h)
        ax = fig.add_axes((left / w, bottom / h, 1 - (left + right) / w, 1 - (bottom + top) / h))
        ax.set_aspect("auto")  # limits are fitted to the axes' pixel aspect by hand: equal scale
        ax.tick_params(labelsize=fs * 0.9, length=3 * scale, pad=2 * scale)
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_locator(MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10]))
        # Labels and title as figure texts at fixed places: matplotlib's automatic placement of
        # axis labels and titles costs more than drawing the whole scene.
        fig.text(1 - (right + 2 * px) / w, 2 * px / h, "x [m]", fontsize=fs, ha="right", va="bottom")
        fig.text(2 * px / w, 1 - (top + 2 * px) / h, "y [m]", fontsize=fs, ha="left", va="top",
                 rotation=90)
        ax.grid(True, color="0.9", linewidth=0.6, zorder=0)
        ax.set_axisbelow(True)
        self._axes_px = (w - left - right, h - bottom - top)
        self._px_ratio = self._axes_px[0] / self._axes_px[1]
        lw = max(0.5, 1.0 * scale)

        art: dict[str, Any] = {}
        if len(self._obstacles):
            obs = self._obstacles
            art["obstacles"] = ax.add_collection(PatchCollection(
                [Circle((x, y), r) for x, y, r in obs], facecolor=_OBSTACLE_FACE, edgecolor="0.3",
                linewidth=lw * 0.6, zorder=1))
            art["safe_discs"] = ax.add_collection(PatchCollection(
                [Circle((x, y), r) for (x, y, _), r in zip(obs, self._safe)], facecolor="none",
                edgecolor=_OBSTACLE_SAFE, linestyle=(0, (4, 3)), linewidth=lw * 0.8, zorder=1))
        art["trails"] = ax.add_collection(LineCollection(
            [], colors=self._colors, linewidths=lw, alpha=0.6, zorder=2))
        (art["leader_trail"],) = ax.plot([], [], color="black", linestyle="--", linewidth=lw * 0.9,
                                         alpha=0.7, zorder=2)
        if self._draw_edges:
            art["edges"] = ax.add_collection(LineCollection(
                [], colors="0.45", linewidths=lw * 0.6, alpha=0.8, zorder=2.5))
            art["pins"] = ax.add_collection(LineCollection(
                [], colors="0.2", linewidths=lw * 0.6, linestyles=(0, (3, 3)), alpha=0.8, zorder=2.5))
        art["slots"] = ax.scatter(np.zeros(self._n), np.zeros(self._n), s=1.0, marker="s",
                                  facecolors="none", edgecolors=self._colors, linewidths=lw * 0.8,
                                  zorder=4.5)
        zeros = np.zeros(self._n)
        art["robots"] = ax.add_collection(EllipseCollection(
            zeros + 0.1, zeros + 0.1, zeros, units="xy", offsets=np.zeros((self._n, 2)),
            offset_transform=ax.transData, facecolors=self._colors, edgecolors=_ROBOT_EDGE,
            linewidths=lw * 0.6, zorder=4))
        art["headings"] = ax.add_collection(LineCollection(
            [], colors="black", linewidths=lw * 1.2, zorder=5, capstyle="round"))
        (art["leader"],) = ax.plot([], [], marker="*", markersize=13 * scale, color="black",
                                   markeredgecolor="white", markeredgewidth=0.5 * scale, linestyle="none",
                                   zorder=6)
        (art["leader_heading"],) = ax.plot([], [], color="black", linewidth=lw * 1.4, zorder=6,
                                           solid_capstyle="round")
        art["title"] = fig.text(0.5, 1 - 0.5 * top / h, "", fontsize=fs * 1.1, ha="center", va="center")
        self._fig, self._ax, self._art = fig, ax, art

    def _view(self, frame: RenderFrame) -> tuple[np.ndarray, np.ndarray]:
        """Lower-left and upper-right corners of an equal-scale view around the frame [m]."""
        pts = _finite_rows(frame.positions, frame.leader_pose[:2], frame.slots)
        if not len(pts):
            pts = np.zeros((1, 2))
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        span = max(float((hi - lo).max()), 1.0)
        if len(self._obstacles):
            near = 0.5 * span + 0.5
            c, r = self._obstacles[:, :2], self._safe
            close = np.all((c + r[:, None] > lo - near) & (c - r[:, None] < hi + near), axis=1)
            if close.any():
                lo = np.minimum(lo, (c[close] - r[close, None]).min(axis=0))
                hi = np.maximum(hi, (c[close] + r[close, None]).max(axis=0))
        span = max(float((hi - lo).max()), 1.0)
        pad = max(0.1 * span, 0.3)
        lo, hi = lo - pad, hi + pad
        size = hi - lo
        centre = 0.5 * (lo + hi)
        if size[0] / size[1] < self._px_ratio:
            size[0] = size[1] * self._px_ratio
        else:
            size[1] = size[0] / self._px_ratio
        return centre - size / 2, centre + size / 2

    def rgb_array(self, frame: RenderFrame) -> np.ndarray:
        """Draw ``frame`` and return the image, uint8 of shape (height, width, 3)."""
        if frame.n != self._n:
            raise ValueError(f"frame has {frame.n} robots, scenario {self.scenario.name!r} has {self._n}")
        if self._fig is None:
            self._setup()
        art, ax = self._art, self._ax
        if frame.obstacle_positions is not None and len(self._obstacles):  # moving obstacles: where they are now
            centres = frame.obstacle_positions
            if centres.shape != (len(self._obstacles), 2):
                raise ValueError(f"frame has {len(centres)} obstacle positions, the scenario {len(self._obstacles)} "
                                 "obstacles")
            self._obstacles = np.column_stack([centres, self._obstacles[:, 2]])
            art["obstacles"].set_paths([Circle(tuple(c), r) for c, r in zip(centres, self._obstacles[:, 2])])
            art["safe_discs"].set_paths([Circle(tuple(c), r) for c, r in zip(centres, self._safe)])
        lo, hi = self._view(frame)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        view = float((hi - lo).max())
        # Visible minimum size, smaller for large teams so that neighbours do not overlap on screen.
        radius = max(self.scenario.robot_radius,
                     view * min(MIN_RADIUS_FRACTION, 0.2 / np.sqrt(self._n)))

        pos = frame.positions
        diam = np.full(self._n, 2.0 * radius)
        robots: EllipseCollection = art["robots"]
        robots.set_offsets(pos)
        if hasattr(robots, "set_widths"):
            robots.set_widths(diam)
            robots.set_heights(diam)
        else:  # matplotlib < 3.8
            robots._widths = 0.5 * diam  # noqa: SLF001
            robots._heights = 0.5 * diam  # noqa: SLF001
            robots.stale = True
        hit = frame.collided
        robots.set_facecolors(np.where(hit[:, None], _COLLIDED_FACE, self._colors))
        robots.set_edgecolors(np.where(hit[:, None], _COLLIDED_EDGE, _ROBOT_EDGE))

        tip = pos + 1.9 * radius * np.stack([np.cos(frame.headings), np.sin(frame.headings)], axis=1)
        art["headings"].set_segments(np.stack([pos, tip], axis=1))

        lx, ly, lth = frame.leader_pose
        art["leader"].set_data([lx], [ly])
        ltip = (lx + 2.6 * radius * np.cos(lth), ly + 2.6 * radius * np.sin(lth))
        art["leader_heading"].set_data([lx, ltip[0]], [ly, ltip[1]])

        # Hollow squares a little larger than the robots, so a robot on its slot stays visible.
        side_pt = 3.0 * radius * self._axes_px[0] / float(hi[0] - lo[0]) * 72.0 / self.dpi
        art["slots"].set_offsets(frame.slots)
        art["slots"].set_sizes([side_pt ** 2])

        if self._draw_edges:
            art["edges"].set_segments(np.stack([pos[self._edge_i], pos[self._edge_j]], axis=1))
            lead = np.broadcast_to(frame.leader_pose[:2], (len(self._pinned), 2))
            art["pins"].set_segments(np.stack([lead, pos[self._pinned]], axis=1))

        if frame.trails is not None and len(frame.trails) >= 2:
            art["trails"].set_segments(np.transpose(frame.trails, (1, 0, 2)))
        else:
            art["trails"].set_segments([])
        if frame.leader_trail is not None:
            art["leader_trail"].set_data(frame.leader_trail[:, 0], frame.leader_trail[:, 1])
        else:
            art["leader_trail"].set_data([], [])

        title = f"{self.scenario.name}   t = {frame.time:.2f} s"
        if hit.any():
            title += f"   collision: {int(hit.sum())}"
        art["title"].set_text(title)

        canvas = self._fig.canvas
        canvas.draw()
        img = np.asarray(canvas.buffer_rgba())[..., :3]
        if img.shape[:2] != (self.height, self.width):  # guard against rounding of the figure size
            fixed = np.full((self.height, self.width, 3), 255, dtype=np.uint8)
            h, w = min(self.height, img.shape[0]), min(self.width, img.shape[1])
            fixed[:h, :w] = img[:h, :w]
            return fixed
        return np.array(img, dtype=np.uint8, copy=True)

    # ------------------------------------------------------------------ window
    def _disable_show(self, message: str) -> None:
        if not self._show_disabled:
            logger.warning(message)
        self._show_disabled = True

    def show(self, frame: RenderFrame) -> None:
        """Draw ``frame`` in an interactive window (``render_mode="human"``).

        On a machine without a display, or without an interactive matplotlib backend, logs one
        warning and draws nothing; it never raises for that reason.
        """
        if self._show_disabled:
            return None
        if not _display_available():
            self._disable_show("no display; render_mode='human' draws nothing")
            return None
        try:
            import matplotlib.pyplot as plt

            backend = plt.get_backend()
            if not _backend_is_interactive(backend):
                self._disable_show(f"non-interactive matplotlib backend {backend!r}; "
                                   "render_mode='human' draws nothing")
                return None
            image = self.rgb_array(frame)
            if self._window is None or not plt.fignum_exists(self._window[0].number):
                fig = plt.figure(figsize=(self.width / self.dpi, self.height / self.dpi), dpi=self.dpi)
                if getattr(fig.canvas, "manager", None) is not None:
                    fig.canvas.manager.set_window_title(f"formation_env: {self.scenario.name}")
                ax = fig.add_axes((0, 0, 1, 1))
                ax.set_axis_off()
                self._window = (fig, ax.imshow(image, interpolation="antialiased"))
            else:
                self._window[1].set_data(image)
                self._window[0].canvas.draw_idle()
            plt.pause(1e-3)
        except Exception as exc:  # a broken GUI toolkit must not crash a rollout
            self._disable_show(f"human rendering failed ({type(exc).__name__}: {exc}); "
                               "render_mode='human' draws nothing")
        return None

    def close(self) -> None:
        """Close the window (if any) and release the figure. The renderer can be used again."""
        if self._window is not None:
            try:
                import matplotlib.pyplot as plt

                plt.close(self._window[0])
            except Exception:  # pragma: no cover - closing must not fail
                logger.debug("closing the render window failed", exc_info=True)
            self._window = None
        if self._fig is not None:
            self._fig.clear()
        self._fig = None
        self._art = {}
