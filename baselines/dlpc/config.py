"""Hyperparameters of DLPC: one frozen dataclass, the paper's defaults, derived values computed."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formation_env.numbers import check_choice, check_int, check_range, check_real

__all__ = ["DLPCConfig"]

JACOBIANS = ("exact", "approx")
INITS = ("riccati", "random")
OWN_GAINS = ("auto", "riccati", "residual", "shared")
ONLINE_ACTORS = ("checkpoint", "riccati")
LEGACY = {"feedforward": False, "own_gain": "shared", "online_actor": "checkpoint"}
"""Fields added after checkpoints were first saved, with the values those checkpoints ran with
(:meth:`DLPCConfig.from_dict` fills them in where a saved config lacks them)."""


@dataclass(frozen=True)
class DLPCConfig:
    """Everything that defines the DLPC learner (defaults: the paper's multi-robot example).

    Attributes
    ----------
    horizon : prediction horizon N (predicted steps per control step)
    gamma : discount γ
    q, r : stage weights Q = q·I (on z_i), R = r·I₂ (on u_i − u_L, see ``feedforward``)
    feedforward : True (default, a deviation from the paper): the robot's input is the leader's input
        estimate u_L = (0, ω_L) plus the actor's output, and R weighs the actor's output u_i − u_L, as
        in tracking MPC; a robot that turns with a curving leader then pays nothing for the yaw rate it
        shares with it (without this the stage cost holds every robot of a turning team off its slot
        by an error of order r·ω_L/q). False: the paper's form, R on u_i; the two agree for a leader
        that drives straight, like the paper's
    alpha_a, alpha_c : actor and critic learning rates
    init : initial weights without a checkpoint. ``"riccati"`` (default, a deviation from the
        paper): the actor's own block is the discounted LQR gain and the critic's own block the
        costate 2P_i e_i of the DARE that also gives the terminal weight (both through
        σ(z) ≈ z/2), the critic's neighbour blocks the stage costate 2q e_j, biases 0 — online
        learning then adapts a stabilising policy. ``"random"``: the paper's U(−init_scale,
        init_scale), one draw shared by every robot (on case3 it does not learn a stabilising
        policy within the episode)
    init_scale : half-width of the ``"random"`` initial weights
    own_gain : how a robot's actor gain on its own error e_i (the own block of W_a) comes from
        shared weights (a checkpoint), where the gain of each robot's own Riccati solution depends on
        its degree g_i and leader weight (one shared gain cannot suit robots of in-degree 1 and 7
        alike). ``"residual"``: the shared own block is a residual that each robot adds to its Riccati
        gain; ``"riccati"``: each robot starts from its Riccati gain, the shared own block unused;
        ``"auto"`` (default): ``"riccati"`` while learning online (the learner adapts that gain
        itself: started from the learned residual it adapts on beyond it and ends an episode further
        from its slot), ``"residual"`` for a frozen actor; ``"shared"``: the shared own block as it is
        (the paper's weights sharing). The other weights (neighbour blocks, biases, critic, force
        terms) are shared as they are in every mode; :meth:`DLPCController.shared_weights` gives the
        own block back as a residual except under ``"shared"``. Family and single-scenario training
        run their episodes under ``"residual"`` when this is ``"auto"``
    online_actor : how a learner that learns online from loaded weights starts its actor (W_a, b_a):
        ``"checkpoint"`` (default): the loaded actor, its own block as ``own_gain`` says;
        ``"riccati"``: each robot's own Riccati actor (every block: the ``init="riccati"`` start),
        learning on with the loaded critic and force-field weights. A value function learned on many teams
        carries over to a new one better than one shared actor does (family training saves its
        checkpoints with ``"riccati"``). A frozen actor is always the loaded one; training episodes
        always start from the loaded actor (they learn it)
    error_bound : a predicted error with a component beyond ±error_bound fails the sweep
    max_failures : failures after which a robot's weights are re-initialised
    jacobians : ``"exact"`` (at every predicted point) or ``"approx"`` (those of the measured state,
        held over the horizon: our stand-in for the paper's hand-derived approximations, which the
        description does not spell out)
    autodiff : False (default): the exact Jacobians in closed form, tested equal to torch.func,
        and several times faster (no autograd, no matrix inverse); True: by torch.func (``jacrev``
        under ``vmap``) and the chain rule
    coupling : include the coupling blocks C_ij (a neighbour's error acting on e_i⁺) in the critic's
        target, as the description's neighbourhood Jacobian F_i does. Default False (a deviation):
        the neighbour blocks evolve by the neighbour's own A_j only. With the blocks (True) the slot
        costate of a neighbour's error turns negative (robot i's error falls when that neighbour
        lags) and offsets the neighbour's own costate in its actor: two robots on a straight line
        without obstacles fall steadily behind the leader (1.1 m after 9 s, 1.8 m after 30 s;
        without the blocks they catch up to 5 mm), and on complete graphs with unpinned robots
        (cases 1.2, 2.2) the team drives backwards (mean error ≈ 1.5 m against 0.15–0.19 m). The
        blocks give the lower case-3 table IAE (both robots lag alike, which that metric, without
        the leader, does not see)
    safe : force-field and barrier terms on/off
    force_radius : r_s of the force field [m]; ``force_margin``: linear extension inside r_s + margin
    force_init : initial W_x (2×2, row-major, rows (a, ω), columns the body-frame force (ahead,
        left)) of the actor's force-field term. With signed directions the default
        [[0, 0], [−0.02, −0.1]] turns right for an obstacle dead ahead and away from one at the side
        (the published absolute-value field always turned right; the description's example
        [[0, 0], [0.1, 0.1]] with signed directions steers into an obstacle at the side)
    alpha_x, alpha_cx : learning rates of the actor's and the critic's force-field terms
    barrier_mu, barrier_margin, barrier_range, barrier_quad_margin : stage barrier
        μ(−log(d − r_k − margin) + log range) for d < range (0 beyond), quadratic below
        d = r_k + margin + quad_margin, with r_k the obstacle's safe radius d_safe,k (from the
        observation; the paper's example used a fixed 0.5 m offset, which on case3 keeps the robots
        five safe radii away and breaks the formation)
    input_mu : weight of the recentred input log barrier; ``input_relax``: fraction of the bound
        beyond which it is extended quadratically
    accel_max : bound on the acceleration input a [m/s²] (the yaw-rate bound is the scenario's)
    enforce_monitors : shrink an update's learning rate, per robot, so that Γ_a, Γ_c ≤ monitor_cap
        (not in the description: without it the one-sample critic diverges on case3 whenever the
        bootstrapped target's gain γ‖F‖ exceeds 1); False: the plain rates, monitors only observed
    monitor_cap : the bound used by ``enforce_monitors``
    seed : seed of the weight initialisation

    Derived: ``features`` is not known here (it depends on the neighbour slots K:
    ``4 (K + 1)``); see :meth:`feature_size` and :meth:`weight_shapes`.
    """

    horizon: int = 10
    gamma: float = 0.95
    q: float = 0.01
    r: float = 0.005
    feedforward: bool = True
    alpha_a: float = 0.2
    alpha_c: float = 0.4
    init: str = "riccati"
    init_scale: float = 0.5
    own_gain: str = "auto"
    online_actor: str = "checkpoint"
    error_bound: float = 5.0
    max_failures: int = 30
    jacobians: str = "exact"
    autodiff: bool = False
    coupling: bool = False
    safe: bool = True
    force_radius: float = 1.0
    force_margin: float = 0.1
    force_init: tuple[float, float, float, float] = (0.0, 0.0, -0.02, -0.1)
    alpha_x: float = 2e-6
    alpha_cx: float = 1e-5
    barrier_mu: float = 0.02
    barrier_margin: float = 0.0
    barrier_range: float = 10.0
    barrier_quad_margin: float = 0.05
    input_mu: float = 1e-3
    input_relax: float = 0.9
    accel_max: float = 10.0
    enforce_monitors: bool = True
    monitor_cap: float = 0.99
    seed: int = 0
    discounts: tuple[float, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        owner = "DLPCConfig"
        for name in ("horizon", "max_failures", "seed"):
            object.__setattr__(self, name, check_int(owner, name, getattr(self, name), 0 if name == "seed" else 1))
        for name in ("q", "alpha_a", "alpha_c", "init_scale", "error_bound", "force_radius", "force_margin",
                     "alpha_x", "alpha_cx", "barrier_mu", "barrier_margin", "barrier_range", "input_mu", "accel_max"):
            object.__setattr__(self, name, check_real(owner, name, getattr(self, name), non_negative=True))
        for name in ("r", "barrier_quad_margin"):
            object.__setattr__(self, name, check_real(owner, name, getattr(self, name), positive=True))
        object.__setattr__(self, "gamma", check_range(owner, "gamma", self.gamma, 0.0, 1.0, low_open=True))
        for name in ("monitor_cap", "input_relax"):
            object.__setattr__(self, name, check_range(owner, name, getattr(self, name), 0.0, 1.0,
                                                       low_open=True, high_open=True))
        check_choice(owner, "init", self.init, INITS)
        check_choice(owner, "own_gain", self.own_gain, OWN_GAINS)
        check_choice(owner, "online_actor", self.online_actor, ONLINE_ACTORS)
        for name in ("feedforward", "autodiff", "coupling", "safe", "enforce_monitors"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{owner}.{name} must be true or false, got {getattr(self, name)!r}")
            object.__setattr__(self, name, bool(getattr(self, name)))
        check_choice(owner, "jacobians", self.jacobians, JACOBIANS)
        if len(self.force_init) != 4:
            raise ValueError("force_init must hold 4 numbers (W_x row-major)")
        object.__setattr__(self, "force_init", tuple(float(v) for v in self.force_init))
        object.__setattr__(self, "discounts", tuple(self.gamma ** t for t in range(self.horizon + 1)))

    @staticmethod
    def feature_size(max_neighbours: int) -> int:
        """Size of z_i (and of the features σ(z_i)) with K padded neighbour slots."""
        return 4 * (max_neighbours + 1)

    @staticmethod
    def weight_shapes(max_neighbours: int) -> dict[str, tuple[int, ...]]:
        """The shapes of one robot's weights with K padded neighbour slots (nz = :meth:`feature_size`): the
        actor's ``Wa`` (2, nz) and ``ba`` (2,), the critic's ``Wc`` (nz, nz) and ``bc`` (nz,), and the
        force-field terms ``Wx`` of the actor and ``Wcx`` of the critic (2, 2), in this order."""
        nz = DLPCConfig.feature_size(max_neighbours)
        return {"Wa": (2, nz), "ba": (2,), "Wc": (nz, nz), "bc": (nz,), "Wx": (2, 2), "Wcx": (2, 2)}

    def to_dict(self) -> dict[str, Any]:
        """The init fields as plain values (JSON-able)."""
        return {f.name: (list(getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple)
                         else getattr(self, f.name)) for f in dataclasses.fields(self) if f.init}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "DLPCConfig":
        """The config of a saved :meth:`to_dict` (a checkpoint's): unknown keys are refused, and the
        fields of :data:`LEGACY` that it lacks (saved before they existed) take the values it ran with."""
        names = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown DLPC hyperparameters: {sorted(unknown)}")
        values = {**LEGACY, **data}
        if "force_init" in values:
            values["force_init"] = tuple(values["force_init"])
        return cls(**values)

    @property
    def training(self) -> "DLPCConfig":
        """The config of training episodes: ``own_gain="residual"`` in place of ``"auto"``, and the
        loaded actor (``online_actor="checkpoint"``: the episodes learn it)."""
        return self.with_(own_gain="residual" if self.own_gain == "auto" else self.own_gain,
                          online_actor="checkpoint")

    def with_(self, **changes: Any) -> "DLPCConfig":
        return dataclasses.replace(self, **changes)

