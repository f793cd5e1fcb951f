"""``DLPCController``: the DLPC team as a policy of the formation env (``act(observations) -> actions``).

What each robot uses: its own observation (position, heading, own (v, ω), offset Δ_i, the leader
block when b_i > 0, the obstacle slots), its row of A and b_i, and what its in-neighbours broadcast:
their measured and predicted states and errors and, back from its out-neighbours, the costates of
its error (all inside :class:`~baselines.dlpc.learner.TeamLearner`, by index gathers / scatters
along A). With a communication model these exchanges follow the env's deliveries: a control step's
sweep uses an in-neighbour only if that step's message from it arrived (message age 0 in the
observation; the sweep's predictions and costates are exchanged within the step), and a pinned robot
uses the leader term only while it holds a leader message, moved on by the message's age
(:meth:`TeamLearner.set_links`). Robots with b_i = 0 learn the leader's heading, speed and yaw rate by a one-hop relay:
every control step each takes the mean of its in-neighbours' previous estimates (circular mean for
the heading); pinned robots read theirs from the leader block.

Neighbour slots are put in a canonical order, by the angle (then length) of the desired offset
Δ_j − Δ_i, so the features do not depend on how the robots are numbered.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from formation_env.dynamics import setpoint_torques
from formation_env.layout import LEADER, NEARBY, NEIGHBOUR, OBS_NEARBY, OBS_OBSTACLE, OBSTACLE, OWN, ObsLayout
from formation_env.numbers import check_int
from formation_env.registry import resolve_scenario
from formation_env.scenario import Scenario

from .checkpoint import load_checkpoint
from .config import DLPCConfig
from .learner import DTYPE, StepMonitor, TeamLearner, check_backend, own_gain_weights, riccati_solution, riccati_weights
from .native_act import DONE, CompiledAct
from .native_parse import CompiledParse

__all__ = ["DLPCController"]

# Columns inside the blocks of :class:`~formation_env.layout.ObsLayout` read here
_POS, _OFFSET = OWN["position"], OWN["offset"]
_COS, _SIN = OWN["heading"].start, OWN["heading"].start + 1
_V, _OMEGA = OWN["velocity"].start, OWN["velocity"].start + 1
_L_REL, _L_MASK = LEADER["relative_position"], LEADER.index("mask")
_L_COS, _L_SIN = LEADER["heading"].start, LEADER["heading"].start + 1
_L_VX, _L_VY, _L_OMEGA = range(LEADER["velocity"].start, LEADER["velocity"].stop)  # ṗ_L, θ̇_L
_N_OFFSET = np.arange(NEIGHBOUR["relative_offset"].start, NEIGHBOUR["relative_offset"].stop)  # Δ_j − Δ_i
_O_MASK, _O_REL, _O_SAFE = OBSTACLE.index("mask"), OBSTACLE["relative_position"], OBSTACLE["safe_radius"]
_R_MASK, _R_REL = NEARBY.index("mask"), NEARBY["relative_position"]


class DLPCController:
    """Distributed learning-based predictive control of a team (every robot at once, batched).

    Parameters
    ----------
    scenario : a ``Scenario``, a registered name or a TOML path (the one the env runs)
    weights : None (``config.init``: the Riccati initial weights of each robot, or random ones seeded
        by ``config.seed``), a checkpoint path, or a dict of shared weights; loaded weights are
        shared by every robot (weights sharing), the own-error gain as ``config.own_gain`` says, the
        actor of an online learner as ``config.online_actor`` says (``"riccati"``: each robot's
        Riccati actor, the loaded critic)
        (a checkpoint's own block is read as it was saved; a dict's in the form of
        :meth:`shared_weights` under ``config``)
    online : learn online (the sweep at every control step); False: the actor only, frozen
    plant : the env's plant; None: the scenario's
    config : a ``DLPCConfig``; default: the checkpoint's, else the paper's defaults
    max_neighbours : neighbour slots K of the env's observation (None: the largest in-degree)
    obstacle_slots : obstacle slots M of the env's observation (the env's default 2)
    nearby_slots : nearby-robot slots R of the env's observation (the env's default 4)
    robot_barrier : treat the robots sensed nearby like obstacles of radius 2·robot_radius +
        ``robot_margin`` [m] at their sensed positions (the same force field and stage barrier as the
        obstacles, in extra slots), so that DLPC avoids other robots in the spirit of its obstacle
        barrier; a robot counts only while it is closer than ``robot_range`` [m] beyond that radius
    max_restarts : sweep restarts per control step after a failure (the failure rule)
    backend : ``"native"`` (default): the compiled sweep of :mod:`~baselines.dlpc.kernel` (the same
        maths as the torch code, C generated from CasADi expressions and compiled once, one native
        call per control step) where the options allow it (closed-form Jacobians, at most 32
        neighbour slots) and a C compiler is found, else the torch learner (logged); ``"torch"``:
        always the torch learner. The former values ``"auto"`` and ``"compiled"`` mean ``"native"``
        (``DeprecationWarning``); ``policy.team.backend`` says which one runs
    threads : threads of the compiled sweep for teams of 256 robots or more, capped at the process's
        cores; None: :func:`wmr_infra.native.default_threads` (``OMP_NUM_THREADS``, else 1). The
        torch learner uses torch's own thread setting
    """

    def __init__(self, scenario: Scenario | str | Path, weights: None | str | Path | dict = None,
                 online: bool = True, plant: str | None = None, config: DLPCConfig | None = None,
                 max_neighbours: int | None = None, obstacle_slots: int = 2, nearby_slots: int = 4,
                 max_restarts: int = 3, backend: str = "native", robot_barrier: bool = True,
                 robot_margin: float = 0.05, robot_range: float = 0.5, threads: int | None = None) -> None:
        backend = check_backend(backend, owner="DLPCController")
        self.scenario = sc = resolve_scenario(scenario)
        if sc.heterogeneous:
            raise ValueError(f"scenario {sc.name!r} has robots of different parameters or bounds; DLPC's team learner "
                             "takes one set for the whole team")
        self._agents = tuple(sc.agents)  # (the scenario builds the list on every call)
        self.plant = plant or sc.plant
        if self.plant not in ("kinematic", "dynamic"):
            raise ValueError(f"plant must be 'kinematic' or 'dynamic', got {self.plant!r}")
        self.online = bool(online)
        self.max_restarts = int(max_restarts)
        nbr_obs, a_obs = sc.neighbours(max_neighbours)
        self.k_obs = nbr_obs.shape[1]
        self.m_obs = check_int("DLPCController", "obstacle_slots", obstacle_slots, 0)
        self.layout = ObsLayout(self.k_obs, self.m_obs, nearby_slots, ages=sc.comms is not None,
                                obstacle_velocities=sc.moving_obstacles)
        self._robot_barrier = bool(robot_barrier) and self.layout.nearby > 0
        lay = self.layout  # (the observation columns read at every step, looked up once)
        self._obs_size = lay.size
        self._cols = {"own": lay.own, "leader": lay.leader, "obstacle": lay.obstacle_block,
                      "nearby": lay.nearby_block,
                      "obstacle_velocity": lay.obstacle_velocity_block if lay.obstacle_velocities else None}
        self._robot_distance = 2.0 * sc.robot_radius + float(robot_margin)
        self._robot_range = float(robot_range)
        self.checkpoint: dict[str, Any] | None = None
        init = None
        k_model = max(self.k_obs, 0)
        saved: DLPCConfig | None = None  # the config the loaded weights were saved with
        if isinstance(weights, (str, Path)):
            self.checkpoint = load_checkpoint(weights, max_neighbours=self.k_obs)
            k_model = self.checkpoint["max_neighbours"]
            init = dict(self.checkpoint["weights"])
            saved = DLPCConfig.from_dict(self.checkpoint["config"])
            if config is None:
                config = saved
        elif isinstance(weights, dict):
            init = {k: torch.as_tensor(v, dtype=DTYPE) for k, v in weights.items()}
            k_model = (init["Wa"].shape[1] // 4) - 1
            if k_model < self.k_obs:
                raise ValueError(f"weights have {k_model} neighbour slots, the scenario needs {self.k_obs}")
        elif weights is not None:
            raise TypeError(f"weights must be None, a path or a dict, got {type(weights).__name__}")
        self.config = cfg = config or DLPCConfig()
        self.k_model = k_model
        # how the own block of W_a is held in the loaded weights: a checkpoint's as it was saved, a
        # dict's as this config's own_gain says (the form shared_weights gives)
        self._loaded_form = _own_block_form((saved or cfg).own_gain)
        n = sc.n
        # canonical slot order (by desired offset angle), padded to k_model; padded slots point to self
        offs = sc.offsets_array
        valid = a_obs > 0
        rel = offs[nbr_obs] - offs[:, None, :]                       # Δ_j − Δ_i
        ang = np.where(valid, np.arctan2(rel[..., 1], rel[..., 0]), np.inf)
        length = np.where(valid, np.linalg.norm(rel, axis=-1), np.inf)
        order = np.lexsort((length, ang), axis=-1) if self.k_obs else np.zeros((n, 0), dtype=int)
        nbr = np.tile(np.arange(n)[:, None], (1, k_model))
        mask = np.zeros((n, k_model))
        aw = np.zeros((n, k_model))
        rows = np.arange(n)[:, None]
        nbr[:, :self.k_obs] = np.where(valid[rows, order], nbr_obs[rows, order], np.arange(n)[:, None])
        mask[:, :self.k_obs] = valid[rows, order]
        aw[:, :self.k_obs] = a_obs[rows, order]
        # observation columns of Δ_j − Δ_i of each model slot (negated into d = Δ_i − Δ_j; 0 if empty)
        slot_start = np.array([self.layout.neighbour(k).start for k in range(self.k_obs)], dtype=int)
        cols = slot_start[order][..., None] + _N_OFFSET
        self._slot_cols = cols.reshape(n, -1)
        self._slot_rows = np.arange(n)[:, None]  # with _slot_cols: fancy indexing, cheaper than take_along_axis
        self._slot_sign = -np.repeat(valid[rows, order].astype(float), 2, axis=1)
        # with a communication model: the observation columns of each model slot's mask and message age
        self._slot_mask_cols = (slot_start[order] + NEIGHBOUR.index("mask")) if self.k_obs else None
        self._slot_age_cols = (self.layout.neighbour_ages.start + order) if sc.comms is not None and self.k_obs \
            else None
        self._pinned = sc.b > 0
        self._relay_nbr, self._relay_mask = nbr, mask
        self.b = sc.b
        dt = sc.dt
        p = sc.robot
        self._bounds = sc.bounds
        yaw = sc.bounds.yaw_rate
        umax = np.array([cfg.accel_max, yaw])
        self._u_low, self._u_high = -umax, umax
        degree = aw.sum(1) + self.b
        w = np.where(self.b > 0, self.b, 1.0)
        cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        P, K = np.empty((n, 4, 4)), np.empty((n, 2, 4))
        for i, key in enumerate(zip(np.round(degree, 12), np.round(w, 12))):
            if key not in cache:
                cache[key] = riccati_solution(cfg, dt, p.D, key[0], key[1], sc.leader.speed)
            P[i], K[i] = cache[key]
        self.terminal_weights = P
        self.riccati_gains = K
        if init is None and cfg.init == "riccati":
            init = riccati_weights(cfg, P, K, mask)
        elif init is not None:
            init = self._own_gains(init, self._loaded_form)
        if threads is not None:
            check_int("DLPCController", "threads", threads, 1)
        self.team = TeamLearner(cfg, nbr, mask, aw, self.b, dt, p.D, sc.leader.lookahead, umax, P, init, backend,
                                threads=threads)
        self._init = {k: v.clone() for k, v in self.team.initial.items()}
        # the ideal world's parse compiled, beside the native sweep (the torch learner keeps numpy's)
        self._compiled_parse = None if self.team.backend != "native" else CompiledParse.build(
            self.layout, self.plant == "kinematic", self._robot_barrier, self._slot_cols, self._slot_sign,
            self._pinned, nbr, mask, self._robot_distance, self._robot_range,
            (self._u_low, self._u_high, sc.dt, sc.bounds.speed))
        # the one-call act: built at the first step that has the compiled parse and sweep (False: none)
        self._fused: CompiledAct | bool | None = None
        self.reset()

    # ------------------------------------------------------------------ episode state
    def reset(self, keep_weights: bool = False) -> None:
        """Start a new episode: speed states, leader estimates and monitors; the weights go back to
        the initial (shared) ones unless ``keep_weights``."""
        if not keep_weights:
            self.team.load_shared(self._init)
            self.team.failures.zero_()
        self._speed: np.ndarray | None = None
        self._leader_est: np.ndarray | None = None
        self._links: tuple[np.ndarray, np.ndarray] | None = None  # this step's links (a communication model)
        self.monitors: list[StepMonitor] = []

    def set_initial_weights(self, weights: dict[str, torch.Tensor]) -> None:
        """Use ``weights`` (shared) as the initial weights of every later episode (each robot's own
        actor gain from its Riccati solution with ``config.own_gain = "riccati"``, its whole actor with
        :attr:`actor_start` ``"riccati"``)."""
        self._init = self._own_gains({k: v.detach().to(DTYPE).clone() for k, v in weights.items()},
                                     _own_block_form(self.own_gain))
        self.team.initial = {k: v.clone() for k, v in self._init.items()}

    @property
    def own_gain(self) -> str:
        """How the own block of W_a comes from shared weights: ``DLPCConfig.own_gain`` with ``"auto"``
        resolved (``"riccati"`` online, ``"residual"`` frozen)."""
        mode = self.config.own_gain
        return ("riccati" if self.online else "residual") if mode == "auto" else mode

    @property
    def actor_start(self) -> str:
        """Where the actor of a learner started from shared weights comes from: ``"riccati"`` (each
        robot's Riccati actor) when learning online under ``DLPCConfig.online_actor = "riccati"``,
        else ``"checkpoint"`` (the shared actor, its own block as :attr:`own_gain` says)."""
        return "riccati" if self.online and self.config.online_actor == "riccati" else "checkpoint"

    def _own_gains(self, weights: dict[str, torch.Tensor], form: str) -> dict[str, torch.Tensor]:
        """Shared ``weights``, whose own block of W_a is the ``form`` ``"gain"`` or ``"residual"`` (over
        each robot's Riccati block), as the team starts from them (:attr:`own_gain`): ``"riccati"``
        drops the stored block, the other modes use it; under :attr:`actor_start` ``"riccati"`` the
        actor (W_a, b_a) is each robot's Riccati actor."""
        if self.actor_start == "riccati":
            out = own_gain_weights(weights, self.riccati_gains)  # (a row per robot; the actor replaced)
            riccati = riccati_weights(self.config, self.terminal_weights, self.riccati_gains, self._relay_mask)
            out["Wa"], out["ba"] = riccati["Wa"], riccati["ba"]
            return out
        if self.own_gain == "riccati":
            weights = dict(weights, Wa=torch.as_tensor(weights["Wa"], dtype=DTYPE).clone())
            weights["Wa"][..., :4] = 0.0
        elif form == "gain":
            return weights
        return own_gain_weights(weights, self.riccati_gains)

    # ------------------------------------------------------------------ observations
    def _stacked(self, observations: dict[str, np.ndarray]) -> np.ndarray:
        """The team's observations (n, size), float64, checked (missing, wrong length, NaN or inf)."""
        try:
            obs = np.array([observations[a] for a in self._agents], dtype=np.float64)  # ≈ 2.5× np.stack
        except KeyError as exc:
            raise ValueError(f"missing observation of {exc.args[0]}") from None
        except ValueError:
            raise ValueError("observations must all have the same length") from None
        layout = self.layout
        if obs.ndim != 2 or obs.shape[1] != self._obs_size:
            raise ValueError(f"observations of shape {obs.shape[1:]} do not match the layout of {layout.neighbours} "
                             f"neighbour, {layout.obstacles} obstacle and {layout.nearby} nearby-robot slots "
                             f"({layout.size} values); pass the env's max_neighbours, obstacle_slots and "
                             "nearby_slots")
        if not np.isfinite(obs).all():
            finite = np.isfinite(obs).all(1)
            raise ValueError(f"observation of {self._agents[int(np.argmin(finite))]} contains NaN or inf")
        return obs

    def _parse(self, observations: dict[str, np.ndarray]):
        """The learner's inputs from the observations (NumPy, float64): X [n,4], L [n,4], UL [n,2],
        d [n,K,2], Δ [n,2], obstacles [n,M,3], their mask [n,M], and the measured (v, ω)."""
        obs = self._stacked(observations)
        layout = self.layout
        if self._compiled_parse is not None:
            kinematic = self.plant == "kinematic"
            est, speed, X, L, UL, d, delta, obstacles, omask, v, om = self._compiled_parse(
                obs, self._leader_est, self._speed if kinematic else None)
            self._leader_est = est
            if kinematic:
                self._speed = speed
            return obs, X, L, UL, d, delta, obstacles, omask, v, om
        n, cols = obs.shape[0], self._cols
        own, lb = obs[:, cols["own"]], obs[:, cols["leader"]]
        pos = own[:, _POS]
        th = np.arctan2(own[:, _SIN], own[:, _COS])
        v, om = own[:, _V], own[:, _OMEGA]
        d = np.zeros((n, 2 * self.k_model))
        if self.k_obs:  # Δ_i − Δ_j of each model slot, read from the neighbour slots
            d[:, :2 * self.k_obs] = obs[self._slot_rows, self._slot_cols] * self._slot_sign
        m, r = layout.obstacles, layout.nearby if self._robot_barrier else 0
        ob = obs[:, cols["obstacle"]].reshape(n, m, OBS_OBSTACLE)
        obstacles, omask = np.empty((n, m + r, 3)), np.empty((n, m + r))  # obstacle slots, then robot slots
        centres = obstacles[:, :m, :2]
        np.add(pos[:, None, :], ob[..., _O_REL], out=centres)
        if layout.obstacle_velocities:  # moving obstacles: the barrier acts where they will be after the step
            centres += self.scenario.dt * obs[:, cols["obstacle_velocity"]].reshape(n, -1, 2)
        obstacles[:, :m, 2] = ob[..., _O_SAFE.start]
        omask[:, :m] = ob[..., _O_MASK]
        if r:  # robots sensed nearby: barrier slots of radius 2·robot_radius + margin
            near = obs[:, cols["nearby"]].reshape(n, r, OBS_NEARBY)
            rel = near[..., _R_REL]
            np.add(pos[:, None, :], rel, out=obstacles[:, m:, :2])
            obstacles[:, m:, 2] = self._robot_distance
            # only robots closer than robot_range beyond that radius count: formation neighbours at
            # their spacing are left alone
            close = np.hypot(rel[..., 0], rel[..., 1]) < self._robot_distance + self._robot_range
            np.multiply(near[..., _R_MASK], close, out=omask[:, m:])
        # leader: pinned robots measure it, the others relay their in-neighbours' estimates
        # (columns written into fresh arrays: np.column_stack costs ≈ 3 µs a call on small teams)
        th_l = np.arctan2(lb[:, _L_SIN], lb[:, _L_COS])
        est = np.empty((n, 3))
        est[:, 0] = th_l
        est[:, 1] = lb[:, _L_VX] * np.cos(th_l) + lb[:, _L_VY] * np.sin(th_l)
        est[:, 2] = lb[:, _L_OMEGA]
        pinned = self._pinned
        relay_mask = self._relay_mask
        if self._slot_age_cols is not None:  # a communication model: only this step's messages take part
            rows = self._slot_rows
            fresh = np.zeros((n, self.k_model))
            fresh[:, :self.k_obs] = (obs[rows, self._slot_mask_cols] > 0) & (obs[rows, self._slot_age_cols] == 0)
            pinned = pinned & (lb[:, _L_MASK] > 0)  # the leader's message held (its age is compensated below)
            relay_mask = relay_mask * fresh
            self._links = (fresh, pinned.astype(float))
        if not pinned.all():
            relay = np.empty((n, 3))
            if self._leader_est is None:
                relay[:, 0], relay[:, 1], relay[:, 2] = th, v, 0.0
            else:
                prev, nbr, mk = self._leader_est, self._relay_nbr, relay_mask
                cnt = np.maximum(mk.sum(1), 1)
                relay[:, 0] = np.arctan2((np.sin(prev[nbr, 0]) * mk).sum(1), (np.cos(prev[nbr, 0]) * mk).sum(1))
                relay[:, 1] = (prev[nbr, 1] * mk).sum(1) / cnt
                relay[:, 2] = (prev[nbr, 2] * mk).sum(1) / cnt
                lonely = mk.sum(1) == 0
                relay[lonely] = prev[lonely]
            est = np.where(pinned[:, None], est, relay)
        self._leader_est = est
        L = np.empty((n, 4))
        seen = pos + lb[:, _L_REL]
        if self._slot_age_cols is not None:  # the leader's message moved on by its age
            seen = seen + obs[:, self.layout.leader_age, None] * lb[:, [_L_VX, _L_VY]]
        L[:, :2] = np.where(pinned[:, None], seen, pos)
        L[:, 2:] = est[:, :2]
        UL = np.zeros((n, 2))
        UL[:, 1] = est[:, 2]
        if self.plant == "kinematic":
            if self._speed is None:
                self._speed = v.copy()
            speed = self._speed
        else:
            speed = v
        X = np.empty((n, 4))
        X[:, :2], X[:, 2], X[:, 3] = pos, th, speed
        return obs, X, L, UL, d.reshape(n, self.k_model, 2), own[:, _OFFSET], obstacles, omask, v, om

    # ------------------------------------------------------------------ acting
    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Actions of every robot (float64 (2,) each): (v, ω) on ``kinematic``, (τ_r, τ_l) on ``dynamic``."""
        fused = self._compiled_act()
        if fused is not None:
            return self._act_compiled(fused, observations)
        _, X, L, UL, d, delta, obstacles, omask, v, om = self._parse(observations)
        if self._links is not None:
            self.team.set_links(*self._links)
        return self._act_parsed(X, L, UL, d, delta, obstacles, omask, v, om)

    def _compiled_act(self) -> CompiledAct | None:
        """The one-call act (:mod:`baselines.dlpc.native_act`) once the compiled parse and the compiled
        sweep are both bound (after the first step), None where it does not apply."""
        fused, bound = self._fused, self.team._bound
        if fused is False or bound is None or self._compiled_parse is None or self._links is not None:
            return None
        if fused is None or fused.bound is not bound or fused.learn != self.online:  # (built again when they change)
            fused = self._fused = CompiledAct.build(self._compiled_parse, bound, self.online, self.team._threads()) \
                or False
        return fused or None

    def _act_compiled(self, fused: CompiledAct, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """:meth:`act` in one compiled call (the same numbers); a sweep that needs retries goes on in
        the learner from its results."""
        cp = self._compiled_parse
        kinematic = self.plant == "kinematic"
        parity = cp.prepare(self._stacked(observations), self._leader_est, self._speed if kinematic else None)
        status = fused(parity)
        self._leader_est = cp.estimates(parity)
        if kinematic:
            self._speed = cp.speed
        X, L, UL, d, delta, obstacles, omask, v, om = cp.outputs
        if status != DONE:
            return self._act_parsed(X, L, UL, d, delta, obstacles, omask, v, om, swept=True)
        if self.online:
            self.monitors.append(self.team.swept_monitor())
        out = cp.actions.copy()
        if not kinematic:
            out = self.wheel_torques(v, om, v + self.scenario.dt * out[:, 0], out[:, 1])
        return dict(zip(self._agents, out))

    def _act_parsed(self, X, L, UL, d, delta, obstacles, omask, v, om, swept: bool = False) -> dict[str, np.ndarray]:
        """The control step and the actions from the parsed observations (``swept``: the compiled sweep
        of this step has run)."""
        u, mon = self.team.control_step(X, L, UL, d, delta, obstacles, omask, learn=self.online,
                                        max_restarts=self.max_restarts, swept=swept)
        if mon is not None:
            self.monitors.append(mon)
        # (a, ω) clipped to the bounds, in place (ufuncs: np.clip costs more than the rest on small teams)
        u = u.numpy()
        dt = self.scenario.dt
        if self._compiled_parse is not None:  # the same steps, compiled, on the parse's speed state
            out = self._compiled_parse.finish(u)
            if self.plant == "dynamic":
                out = self.wheel_torques(v, om, v + dt * out[:, 0], out[:, 1])
            return dict(zip(self._agents, out))
        np.minimum(np.maximum(u, self._u_low, out=u), self._u_high, out=u)
        bd = self._bounds
        if self.plant == "kinematic":
            speed = self._speed + dt * u[:, 0]
            self._speed = np.minimum(np.maximum(speed, -bd.speed, out=speed), bd.speed, out=speed)
            u[:, 0] = speed
            out = u
        else:
            out = self.wheel_torques(v, om, v + dt * u[:, 0], u[:, 1])
        return dict(zip(self._agents, out))  # rows of a fresh array (no copies: 10,000 cost ≈ 3 ms)

    def wheel_torques(self, v: np.ndarray, om: np.ndarray, v_d: np.ndarray, om_d: np.ndarray) -> np.ndarray:
        """τ = (M̄Φ̇_d + C̄Φ)/N_g for the wheel speeds reaching (v_d, ω_d) in one step, clipped [n,2]."""
        return setpoint_torques(v, om, v_d, om_d, self.scenario.robot, self.scenario.dt, self._bounds.torque)

    __call__ = act

    # ------------------------------------------------------------------ monitors
    def statistics(self) -> dict[str, Any]:
        """Monitors of the episode so far: Γ_a, Γ_c maxima, closed-loop cost (first, last), retries, re-inits."""
        m = self.monitors
        if not m:
            return {"steps": 0, "gamma_a_max": 0.0, "gamma_c_max": 0.0, "cost_first": math.nan,
                    "cost_last": math.nan, "raw_gamma_a_max": 0.0, "raw_gamma_c_max": 0.0, "clamped_updates": 0,
                    "retries": 0, "reinitialisations": 0}
        return {"steps": len(m), "gamma_a_max": max(x.gamma_a for x in m), "gamma_c_max": max(x.gamma_c for x in m),
                "cost_first": m[0].cost, "cost_last": m[-1].cost, "costs": [x.cost for x in m],
                "raw_gamma_a_max": max(x.raw_gamma_a for x in m), "raw_gamma_c_max": max(x.raw_gamma_c for x in m),
                "clamped_updates": sum(x.clamped for x in m),
                "retries": sum(x.retries for x in m), "reinitialisations": sum(x.reinitialisations for x in m)}

    def shared_weights(self) -> dict[str, torch.Tensor]:  # (the form of _own_block_form(self.own_gain))
        """The team's mean weights now, as shared weights: the own block of W_a as the mean residual
        over each robot's Riccati block, except under ``own_gain="shared"``."""
        if self.own_gain == "shared":
            return self.team.shared()
        return {k: v.mean(0) for k, v in own_gain_weights(self.team.W, self.riccati_gains, sign=-1.0).items()}


def _own_block_form(own_gain: str) -> str:
    """How weights saved under ``own_gain`` hold the own block of W_a: the gain itself (``"shared"``)
    or a residual over each robot's Riccati block."""
    return "gain" if own_gain == "shared" else "residual"
