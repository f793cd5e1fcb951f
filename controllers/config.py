"""Configuration of the consensus NMPC: profiles, solver back-ends, weights (frozen dataclasses).

Derived matrices (the CLF terminal weights ``P_e`` and ``P_c`` from the CARE) are computed on
access, never stored. Defaults are the published code's (``docs/fidelity.md`` §2–4):
:meth:`FormationWeights.for_scenario` picks the case-1/2 weights on the ``dynamic`` plant and the
case-3 weights on the ``kinematic`` plant.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from types import MappingProxyType
from typing import Any

import numpy as np
import scipy.linalg

from formation_env._deprecation import RenamedAttribute, renamed_keywords, warn_renamed
from formation_env.numbers import check_choice, check_int, check_range, check_real

__all__ = [
    "PROFILES",
    "SOLVERS",
    "SOLVER_ALIASES",
    "resolve_solver",
    "CBF_MODES",
    "PREDICTIONS",
    "WEIGHT_SCALINGS",
    "PINNINGS",
    "CVODES_OPTIONS",
    "SPEED_BOX",
    "DYNAMIC_SPEED_BOX",
    "VELOCITY_MIXING",
    "OBSTACLE_MARGIN",
    "FormationWeights",
    "TrackingWeights",
    "SolverConfig",
    "NMPCConfig",
    "care_terminal_weight",
]

PROFILES: tuple[str, ...] = ("seed", "corrected")
SOLVERS: tuple[str, ...] = ("ipopt", "sqp")
"""Numerical back-ends of the NLPs: IPOPT (interior point) or CasADi's ``sqpmethod`` (SQP with ``qrqp``)."""
SOLVER_ALIASES: Mapping[str, str] = MappingProxyType({"fast": "sqp"})
"""Former solver names and their new names: accepted everywhere a solver is named, with a ``DeprecationWarning``."""
CBF_MODES: tuple[str, ...] = ("first", "horizon")
PREDICTIONS: tuple[str, ...] = ("rk4", "cvodes")
"""One-step plant predictions of the tracking NLP's DTCBF: fixed-step RK4 or a CVODES ODE solve."""
CVODES_OPTIONS: Mapping[str, Any] = MappingProxyType({"abstol": 1e-10, "reltol": 1e-8})
"""Tolerances of the CVODES one-step prediction (``prediction="cvodes"``)."""
HESSIANS: tuple[str, ...] = ("gauss-newton", "exact-regularised", "exact")
QPS: tuple[str, ...] = ("dense", "qrqp")
"""QP methods of the layers' compiled SQPs (:attr:`SolverConfig.qp`)."""
WEIGHT_SCALINGS: tuple[str, ...] = ("degree", "none")
PINNINGS: tuple[str, ...] = ("scenario", "degree")
PINNING: str = "degree"
"""``corrected``: the leader term's weight (:attr:`NMPCConfig.pinning`; chosen on the training split
``sweeps/safety-train.toml``, where it keeps every robot of a complete graph near its slot)."""
SPEED_BOX: float = 88.69
"""Bound [m/s] on each Cartesian component of the formation layer's velocity reference (fidelity §1)."""
DYNAMIC_SPEED_BOX: float = 1.0
"""``corrected`` on the ``dynamic`` plant: the bound [m/s] on each component of the velocity reference.
A torque-level robot brakes at ≈ 2 m/s² (the paper's robot, 0.25 N·m), so from this speed it stops in
≈ 0.25 m, and two robots that close head-on at full speed still brake in time once they sense each
other within the default 2 m sensing radius; the published bound (88.69 m/s) never binds."""

OBSTACLE_MARGIN: float = 1e-4
"""``corrected``: margin [m] on every obstacle's safe radius inside the controller
(:attr:`NMPCConfig.obstacle_margin`)."""
VELOCITY_MIXING: float = 0.5
"""``corrected``: share α of the neighbours' velocities in the drift of the velocity reference (the
rest is the robot's own previous reference), :attr:`NMPCConfig.velocity_mixing`."""

SEED_IPOPT_OPTIONS: Mapping[str, Any] = MappingProxyType({
    "tol": 1e-8,
    "constr_viol_tol": 1e-8,
    "acceptable_tol": 1e-6,
    "acceptable_constr_viol_tol": 1e-6,
    "max_iter": 120,
    "hessian_approximation": "exact",
})
"""IPOPT options of fidelity §4 step 7 (printing is silenced separately)."""


def resolve_solver(name: str, *, stacklevel: int = 2) -> str:
    """``name`` with a former solver name (:data:`SOLVER_ALIASES`) replaced by its new one, warning
    ``DeprecationWarning`` (``stacklevel`` as for :func:`formation_env._deprecation.warn_renamed`);
    anything else is returned unchanged (validated where it is used)."""
    new = SOLVER_ALIASES.get(name) if isinstance(name, str) else None
    if new is None:
        return name
    warn_renamed(f"solver {name!r}", f"solver {new!r}", stacklevel=stacklevel + 1)
    return new


def _matrix(name: str, value: Any, size: int) -> tuple[tuple[float, ...], ...]:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(size)
    elif arr.ndim == 1:
        arr = np.diag(arr)
    if arr.shape != (size, size) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be a finite scalar, length-{size} diagonal or {size}×{size} matrix, "
                         f"got shape {arr.shape}")
    if not np.allclose(arr, arr.T) or np.linalg.eigvalsh(0.5 * (arr + arr.T)).min() < 0:
        raise ValueError(f"{name} must be symmetric positive semi-definite")
    return tuple(map(tuple, arr.tolist()))


def care_terminal_weight(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Solution P of the CARE ``AᵀP + PA − PBR⁻¹BᵀP + Q = 0`` (scipy), symmetrised."""
    p = scipy.linalg.solve_continuous_are(np.asarray(a, float), np.asarray(b, float),
                                          np.asarray(q, float), np.asarray(r, float))
    return 0.5 * (p + p.T)


@dataclass(frozen=True)
class FormationWeights:
    """Weights of the formation layer (Eq. 42–49).

    Attributes
    ----------
    Q_e : stage weight on the consensus error (2×2; scalar or diagonal accepted)
    R_e : input weight of the CARE (2×2), used only to compute ``P_e``
    S_e : weight on the input rate Δz (2×2)
    beta : terminal-cost scale β
    rho : velocity-consensus weight ρ
    gamma_hat : DTCBF decay γ̂ ∈ [0, 1)
    horizon : prediction horizon M (nodes z⁰ … z^{M−1})
    """

    Q_e: Any = 5.0
    R_e: Any = 10.0
    S_e: Any = 50.0
    beta: float = 10.0
    rho: float = 50.0
    gamma_hat: float = 0.2
    horizon: int = 10

    def __post_init__(self) -> None:
        for name in ("Q_e", "R_e", "S_e"):
            object.__setattr__(self, name, _matrix(f"FormationWeights.{name}", getattr(self, name), 2))
        object.__setattr__(self, "beta", check_real("FormationWeights", "beta", self.beta, non_negative=True))
        object.__setattr__(self, "rho", check_real("FormationWeights", "rho", self.rho, non_negative=True))
        object.__setattr__(self, "gamma_hat", check_range("FormationWeights", "gamma_hat", self.gamma_hat, 0.0, 1.0,
                                                          high_open=True))
        object.__setattr__(self, "horizon", check_int("FormationWeights", "horizon", self.horizon, 2))
        if np.linalg.eigvalsh(np.array(self.R_e)).min() <= 0:
            raise ValueError("FormationWeights.R_e must be positive definite")

    @property
    def P_e(self) -> np.ndarray:
        """CLF terminal weight (2, 2): CARE of the auxiliary system ė = z (A = 0, B = I), = √(Q_e R_e)."""
        return care_terminal_weight(np.zeros((2, 2)), np.eye(2), np.array(self.Q_e), np.array(self.R_e))

    @classmethod
    def case12(cls) -> "FormationWeights":
        """Recipe §2 (cases 1 and 2): Q_e = 5I, R_e = 10I, S_e = 50I, β = 10, ρ = 50, γ̂ = 0.2, M = 10."""
        return cls()

    @classmethod
    def case3(cls) -> "FormationWeights":
        """Recipe §3: Q_e = diag(100, 20), R_e = I, S_e = 50I, β = 80, ρ = 50, γ̂ = 0.2, M = 10."""
        return cls(Q_e=(100.0, 20.0), R_e=1.0, S_e=50.0, beta=80.0, rho=50.0, gamma_hat=0.2, horizon=10)

    @classmethod
    def for_scenario(cls, plant: str, profile: str = "seed") -> "FormationWeights":
        """The weights for a plant: the published code's (case 3 on ``kinematic``, cases 1/2 on ``dynamic``)
        for ``profile="seed"``; for ``"corrected"`` the ones tuned on the training families
        ``sweeps/tune-kinematic.toml`` and ``sweeps/tune-dynamic.toml`` for the corrected error
        prediction and the degree-normalised weights (``NMPCConfig.weight_scaling``): Q_e =
        diag(400, 80), S_e = 50I on ``kinematic`` (the published Q_e ×4); Q_e = 20I on ``dynamic``
        (the published ×4). Stiffer dynamic-plant candidates that the family ranks first (it starts
        every robot near its slot) are not the default: from the large initial offsets of cases
        1.1–2.2 their virtual followers outrun the torque-limited robots until the tracking problems
        turn infeasible (docs/nmpc.md, "Weights that carry over")."""
        if plant == "kinematic":
            base = cls.case3()
            return replace(base, Q_e=(400.0, 80.0)) if profile == "corrected" else base
        return cls(Q_e=20.0) if profile == "corrected" else cls.case12()


@dataclass(frozen=True)
class TrackingWeights:
    """Weights of the tracking NMPC-β (Eq. 50–64; fidelity §2).

    Attributes
    ----------
    Q_c : stage weight on η = [e; ė] (4×4)
    R_c : input weight on ξ (2×2)
    beta : terminal-cost scale β
    zeta : weight ζ of the relaxed CBF decay γ
    gamma_bar : nominal CBF decay γ̄
    horizon : prediction horizon N
    """

    Q_c: Any = 5.0
    R_c: Any = 2.5
    beta: float = 10.0
    zeta: float = 100.0
    gamma_bar: float = 0.5
    horizon: int = 10

    def __post_init__(self) -> None:
        object.__setattr__(self, "Q_c", _matrix("TrackingWeights.Q_c", self.Q_c, 4))
        object.__setattr__(self, "R_c", _matrix("TrackingWeights.R_c", self.R_c, 2))
        for name in ("beta", "zeta"):
            object.__setattr__(self, name, check_real("TrackingWeights", name, getattr(self, name), non_negative=True))
        object.__setattr__(self, "gamma_bar", check_range("TrackingWeights", "gamma_bar", self.gamma_bar, 0.0, 1.0,
                                                          low_open=True, high_open=True))
        object.__setattr__(self, "horizon", check_int("TrackingWeights", "horizon", self.horizon, 2))

    @property
    def P_c(self) -> np.ndarray:
        """CLF terminal weight (4, 4): CARE of the double integrator η̇ = [[0, I], [0, 0]]η + [0; I]ξ."""
        a = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), np.zeros((2, 2))]])
        b = np.vstack([np.zeros((2, 2)), np.eye(2)])
        return care_terminal_weight(a, b, np.array(self.Q_c), np.array(self.R_c))


@renamed_keywords(backend="method")
@dataclass(frozen=True)
class SolverConfig:
    """Numerical back-end of every per-robot NLP.

    Attributes
    ----------
    method : ``"ipopt"`` (interior point, the faithful choice) or ``"sqp"`` (CasADi ``sqpmethod``
        with the ``qrqp`` QP solver, warm-started with primal and dual values); the former name
        ``"fast"`` is accepted for ``"sqp"``, and the former keyword and attribute ``backend`` for
        ``method``, with a ``DeprecationWarning`` (``backend`` now means compiled-or-not everywhere)
    hessian : Hessian of the ``sqp`` back-end's QPs: ``"gauss-newton"`` (default; 2JᵀJ of the cost
        written as a sum of squares, constraint curvature left out: every QP is convex),
        ``"exact-regularised"`` (exact Hessian of the Lagrangian + 1e-8·I, no convexification), or
        ``"exact"`` (CasADi's own, combine with ``convexify_strategy`` in ``options``)
    qp : ``sqp`` with the ``native`` backend only: how the layers' compiled SQPs solve their QPs:
        ``"dense"`` (default; :mod:`controllers.dense_sqp`: Cholesky and a dual active-set method on
        the dense QP, an ℓ1 merit line search) or ``"qrqp"`` (CasADi's ``sqpmethod`` with ``qrqp``
        generated as C: its iterates, to round-off). The ``casadi`` backend uses the ``sqpmethod``
        object
    rescue : ``sqp`` only: when an SQP solve fails, solve the same NLP again with IPOPT (built once,
        the published options) before falling back; cold starts and sharp turns are where SQP fails
    options : extra CasADi ``nlpsol`` options merged over the defaults (plugin options nested as
        CasADi expects, e.g. ``{"ipopt.max_iter": 0}`` or ``{"max_iter": 0}`` for ``sqpmethod``);
        meant for experiments and tests (e.g. forcing failures)
    """

    method: str = "sqp"
    hessian: str = "gauss-newton"
    options: Any = None
    rescue: bool = True
    qp: str = "dense"

    backend = RenamedAttribute("method")

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", resolve_solver(self.method, stacklevel=4))
        check_choice("SolverConfig", "method", self.method, SOLVERS)
        check_choice("SolverConfig", "hessian", self.hessian, HESSIANS)
        check_choice("SolverConfig", "qp", self.qp, QPS)
        opts = dict(self.options or {})
        object.__setattr__(self, "options", tuple(sorted(opts.items())))
        if not isinstance(self.rescue, bool):
            raise ValueError(f"SolverConfig.rescue must be a bool, got {self.rescue!r}")

    def nlpsol_options(self, profile: str, method: str | None = None) -> tuple[str, dict[str, Any]]:
        """``(plugin, options)`` for ``casadi.nlpsol``: silent; IPOPT never raises on a failed solve,
        ``sqpmethod`` does (``error_on_fail``, caught by :mod:`controllers.solve`).

        ``method`` overrides :attr:`method` (the rescue solver is IPOPT without the extra options).
        """
        rescue = method is not None and method != self.method
        if (method or self.method) == "ipopt":
            opts: dict[str, Any] = {f"ipopt.{k}": v for k, v in SEED_IPOPT_OPTIONS.items()}
            opts.update({"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False,
                         "error_on_fail": False, "calc_lam_p": False, "show_eval_warnings": False})
            if profile == "corrected":
                opts["ipopt.warm_start_init_point"] = "yes"
            plugin = "ipopt"
        else:
            opts = {
                "qpsol": "qrqp",
                "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False, "max_iter": 100,
                                  "error_on_fail": False},
                "print_header": False, "print_iteration": False, "print_status": False, "print_time": False,
                "hessian_approximation": "exact",
                "convexify_strategy": "none",
                "convexify_margin": 1e-7,
                "second_order_corrections": True,
                "max_iter": 50,
                "tol_pr": 1e-8,
                "tol_du": 1e-8,
                # a failed SQP solve raises (caught by the layer): a successful one then needs no
                # stats() call, which costs ≈ 10 µs (see controllers.solve)
                "error_on_fail": True,
                "calc_lam_p": False,
                "show_eval_warnings": False,
            }
            plugin = "sqpmethod"
        if not rescue:
            opts.update(dict(self.options))
        return plugin, opts


ESTIMATORS: tuple[str, ...] = ("none", "ekf")
"""Own-state estimators of :attr:`NMPCConfig.estimator`."""


@dataclass(frozen=True)
class NMPCConfig:
    """Everything that configures a :class:`controllers.nmpc.ConsensusNMPC`.

    Attributes
    ----------
    profile : ``"seed"`` (bug-compatible with the published code, fidelity §4) or ``"corrected"``
    solver : the numerical back-end
    formation : formation-layer weights
    tracking : tracking-layer weights (``dynamic`` plant)
    cbf : ``"first"`` (DTCBF at k = 0 only, in ``cbf_substeps`` sub-steps) or ``"horizon"`` (every k;
        ``corrected`` only — ``seed`` always uses ``"first"``)
    cbf_substeps : sub-steps of the DTCBF over one step (published: 5)
    speed_box : bound [m/s] on each component of the velocity reference (seed: k = 0 only); None:
        :data:`SPEED_BOX` (the published bound), or :data:`DYNAMIC_SPEED_BOX` for ``corrected`` on the
        ``dynamic`` plant (:meth:`build` resolves it)
    stale_speed_term : use v⁰ in every speed term of the horizon (the case-3 bug of the published
        code); None: on for ``seed`` on the ``kinematic`` plant, off otherwise. Always off for ``corrected``
    norm_epsilon : smoothing ε [m/s] of the speed norm ``√(‖x‖² + ε²)`` in ``corrected``
    seed_guess : tiny non-zero start of the ``seed`` solves whose speed norm is 0/0 at the guess
        (the first-step trap of fidelity §4)
    prediction : one-step plant prediction p⁺ under τ(ξ⁰) inside the tracking NLP (``dynamic`` plant):
        ``"cvodes"`` (a CasADi CVODES integrator of ``formation_env.dynamics.continuous_dynamics`` over
        dt, :data:`CVODES_OPTIONS`, the ODE solve inside the NLP as in the published code; IPOPT then
        uses its second-order sensitivities and is several times slower), ``"rk4"``
        (``formation_env.dynamics.discrete_step``, the simulator's RK4 and sub-steps; p⁺ agrees with
        CVODES's to within 1e-6 m, tested), or None: ``"cvodes"`` for ``seed``, ``"rk4"`` for ``corrected`` (see
        :attr:`tracking_prediction`)
    weight_scaling : ``corrected`` only. ``"degree"`` (default): each robot's Q_e, R_e (so P_e) and
        S_e are divided by g_i², where g_i = Σ_j a_ij + b_i, so that every robot solves the same
        problem in its *normalised* error e_i/g_i (a weighted mean of its disagreements) and its
        velocity, whatever its degree; ``"none"``: the weights as given
    robot_margin : ``corrected`` only: distance [m] kept between two robots' safe discs (pairs closer
        than 2·robot_radius + robot_margin are what the inter-robot barrier keeps out); the barrier is
        on with ``nearby_slots > 0`` in the observation
    passing_speed : ``corrected`` only: near another robot the formation cost gains a linear term
        that prefers a velocity to the right of the direction to it, of weight 2ρ·passing_speed, so
        that on its own it asks for about this sideways speed [m/s]; two robots that meet head-on
        then pass each other instead of stopping face to face (0 switches it off)
    backup_horizon : ``corrected``, ``dynamic`` plant only: length [s] of the braking manoeuvre whose
        whole path the tracking layer keeps out of every obstacle's safe radius (0 switches the
        backup barrier off; the one-step DTCBF remains)
    velocity_mixing : α ∈ (0, 1], the share of the in-neighbours' (and the leader's) velocities in the
        drift h of the velocity reference; the rest is the robot's own previous reference (a lazy
        Jacobi velocity consensus, :func:`controllers.formation.mixed_drift`). None: ½ for
        ``corrected`` (no antiphase oscillation on bipartite graphs: even rings, grids; tuned on
        ``sweeps/tune-consensus.toml``), 1 for ``seed`` (Eq. 41 as published; ``seed`` accepts only 1)
    obstacle_margin : ``corrected`` only: distance [m] added to every obstacle's safe radius inside
        the controller, so that the few-µm mismatch between the controller's prediction of the step
        and the simulator's integration never takes a robot that rides the barrier's boundary inside
        the true safe radius. None: :data:`OBSTACLE_MARGIN` for ``corrected``, 0 for ``seed``
    pinning : the weight of the leader term in each robot's error and drift. ``"scenario"``: b_i as
        given (Eq. 38; the only choice of ``seed``); ``"degree"``: b_i · max(1, Σ_j a_ij), so that a
        robot that hears the leader weighs it as much as all its in-neighbours together. With b_i
        alone the team's common motion answers the leader with a gain of about 1/n on a complete
        graph and keeps its own momentum through the velocity consensus, so the whole team swings
        slowly about its slots. None: :data:`PINNING` for ``corrected``, ``"scenario"`` for ``seed``
    leader_relay : ``corrected`` only: every robot also broadcasts its estimate of the leader's state,
        relayed along the graph by fewest hops (:mod:`controllers.leader`), and a robot that does not
        hear the leader adds the leader term of Eq. 38 with that estimate and the weight b = 1 (×
        :meth:`pinning_scale`). ``False``: the leader reaches the team only through Eq. 38's averaging.
        None: on for ``corrected`` (tuned on ``sweeps/tune-consensus.toml``), off for ``seed``
    delay_compensation : with a communication model, move each held message's position (and the
        leader's) forward by its age times the velocity it carries, so that a delayed or lost message
        does not become a lag of the formation (a message of age 0, every message of an ideal world,
        is used as it is)
    virtual_resync : restart each robot's virtual unicycle from its observed (or estimated) pose at
        every step; None: on in a world with a disturbance, sensing noise, a motor model or moving
        obstacles, off otherwise. There the robot no longer follows its virtual unicycle exactly (an
        obstacle that comes at it forces it off its plan): left to itself the virtual unicycle runs
        open-loop, its heading drifts from the robot's (the kinematic plant's commands then no longer
        move the robot as planned) and the tracking layer chases a reference that has run away
        (dynamic plant), at full torque, in reverse, spinning round
    estimator : ``"none"`` (default: the measured own state is used as it is) or ``"ekf"``: each robot
        filters its measured position, heading and velocity with an extended Kalman filter on its own
        model (:class:`controllers.estimator.OwnStateEKF`), tuned to the scenario's ``[sensing]`` noise
    """

    profile: str = "corrected"
    solver: SolverConfig = field(default_factory=SolverConfig)
    formation: FormationWeights = field(default_factory=FormationWeights)
    tracking: TrackingWeights = field(default_factory=TrackingWeights)
    cbf: str = "first"
    cbf_substeps: int = 5
    speed_box: float | None = None
    stale_speed_term: bool | None = None
    norm_epsilon: float = 1e-4
    seed_guess: float = 1e-6
    prediction: str | None = None
    weight_scaling: str = "degree"
    robot_margin: float = 0.05
    passing_speed: float = 0.2
    backup_horizon: float = 0.8
    velocity_mixing: float | None = None
    pinning: str | None = None
    obstacle_margin: float | None = None
    leader_relay: bool | None = None
    delay_compensation: bool = True
    estimator: str = "none"
    virtual_resync: bool | None = None

    def __post_init__(self) -> None:
        check_choice("NMPCConfig", "profile", self.profile, PROFILES)
        if not isinstance(self.solver, SolverConfig):
            raise ValueError(f"solver must be a SolverConfig, got {type(self.solver).__name__}")
        if not isinstance(self.formation, FormationWeights):
            raise ValueError(f"formation must be a FormationWeights, got {type(self.formation).__name__}")
        if not isinstance(self.tracking, TrackingWeights):
            raise ValueError(f"tracking must be a TrackingWeights, got {type(self.tracking).__name__}")
        check_choice("NMPCConfig", "cbf", self.cbf, CBF_MODES)
        if self.profile == "seed" and self.cbf != "first":
            raise ValueError("the seed profile enforces the DTCBF at k = 0 only (cbf='first')")
        object.__setattr__(self, "cbf_substeps", check_int("NMPCConfig", "cbf_substeps", self.cbf_substeps, 1))
        if self.speed_box is None:
            object.__setattr__(self, "speed_box", SPEED_BOX)
        for name in ("speed_box", "norm_epsilon", "seed_guess"):
            object.__setattr__(self, name, check_real("NMPCConfig", name, getattr(self, name), positive=True))
        if self.stale_speed_term is not None and not isinstance(self.stale_speed_term, bool):
            raise ValueError(f"NMPCConfig.stale_speed_term must be None or a bool, got {self.stale_speed_term!r}")
        if self.prediction is not None:
            check_choice("NMPCConfig", "prediction", self.prediction, PREDICTIONS)
        check_choice("NMPCConfig", "weight_scaling", self.weight_scaling, WEIGHT_SCALINGS)
        for name in ("robot_margin", "passing_speed", "backup_horizon"):
            object.__setattr__(self, name, check_real("NMPCConfig", name, getattr(self, name), non_negative=True))
        mixing = self.velocity_mixing
        if mixing is None:
            mixing = 1.0 if self.profile == "seed" else VELOCITY_MIXING
        mixing = check_range("NMPCConfig", "velocity_mixing", mixing, 0.0, 1.0, low_open=True)
        if self.profile == "seed" and mixing != 1.0:
            raise ValueError(f"the seed profile uses Eq. 41's drift as published (velocity_mixing = 1), got {mixing}")
        object.__setattr__(self, "velocity_mixing", mixing)
        margin = self.obstacle_margin
        if margin is None:
            margin = 0.0 if self.profile == "seed" else OBSTACLE_MARGIN
        margin = check_real("NMPCConfig", "obstacle_margin", margin, non_negative=True)
        object.__setattr__(self, "obstacle_margin", margin)
        if self.profile == "seed" and self.obstacle_margin != 0.0:
            raise ValueError("the seed profile keeps the published safe radii (obstacle_margin = 0)")
        if self.pinning is None:
            object.__setattr__(self, "pinning", "scenario" if self.profile == "seed" else PINNING)
        check_choice("NMPCConfig", "pinning", self.pinning, PINNINGS)
        if self.profile == "seed" and self.pinning != "scenario":
            raise ValueError("the seed profile weighs the leader by b_i as published (pinning='scenario')")
        if self.leader_relay is None:
            object.__setattr__(self, "leader_relay", self.profile == "corrected")
        if not isinstance(self.leader_relay, bool):
            raise ValueError(f"leader_relay must be a bool, got {self.leader_relay!r}")
        if self.profile == "seed" and self.leader_relay:
            raise ValueError("the seed profile has no leader relay (leader_relay applies to corrected only)")
        check_choice("NMPCConfig", "estimator", self.estimator, ESTIMATORS)
        if self.virtual_resync is not None and not isinstance(self.virtual_resync, bool):
            raise ValueError(f"virtual_resync must be None or a bool, got {self.virtual_resync!r}")
        if not isinstance(self.delay_compensation, bool):
            raise ValueError(f"delay_compensation must be a bool, got {self.delay_compensation!r}")

    def pinning_scale(self, in_degree: float) -> float:
        """Factor on b_i for a robot of in-degree Σ_j a_ij (:attr:`pinning`)."""
        return max(1.0, float(in_degree)) if self.pinning == "degree" else 1.0

    @property
    def safety(self) -> bool:
        """Whether the layers add the safety constraints of the ``corrected`` profile (the exact
        kinematic DTCBF and input bounds, the inter-robot barrier, the braking backup barrier)."""
        return self.profile == "corrected"

    @property
    def degree_scaled(self) -> bool:
        """Whether the formation weights are divided by g_i² (``weight_scaling="degree"``, corrected)."""
        return self.profile == "corrected" and self.weight_scaling == "degree"

    @property
    def tracking_prediction(self) -> str:
        """The tracking NLP's one-step prediction: :attr:`prediction`, or the profile's default
        (``"cvodes"`` for ``seed``, ``"rk4"`` for ``corrected``)."""
        if self.prediction is not None:
            return self.prediction
        return "cvodes" if self.profile == "seed" else "rk4"

    def uses_stale_speed_term(self, plant: str) -> bool:
        """Whether the speed term of every node uses v⁰ (seed case-3 bug)."""
        if self.profile != "seed":
            return False
        return plant == "kinematic" if self.stale_speed_term is None else self.stale_speed_term

    @classmethod
    def build(cls, plant: str, profile: str = "corrected", solver: str = "sqp",
              **overrides: Any) -> "NMPCConfig":
        """Config with the published weights for ``plant``; ``overrides`` are fields of this class
        (``hessian``, ``rescue``, ``qp`` and ``solver_options`` set those of :class:`SolverConfig`; ``hessian``
        defaults to ``"exact-regularised"`` for ``corrected`` + ``sqp`` on the kinematic plant, where the
        SQP converges in fewer iterations with it, else ``"gauss-newton"``; ``formation``
        and ``tracking`` take weights objects or mappings of the fields to change in the plant's
        default weights, e.g. ``formation={"S_e": 50.0}``). Unknown names raise ``TypeError``; the
        former solver name ``"fast"`` is read as ``"sqp"`` (``DeprecationWarning``)."""
        solver = resolve_solver(solver)
        known = {f.name for f in fields(cls)} - {"profile", "solver"}
        solver_options = overrides.pop("solver_options", None)
        hessian = overrides.pop("hessian", None)
        if hessian is None:  # corrected on the kinematic plant: the constraints' curvature helps the SQP
            hessian = "exact-regularised" if profile == "corrected" and plant == "kinematic" and solver == "sqp" \
                else "gauss-newton"
        rescue = overrides.pop("rescue", True)
        qp = overrides.pop("qp", "dense")
        unknown = sorted(set(overrides) - known)
        if unknown:
            extra = {"solver_options", "hessian", "rescue", "qp"}
            raise TypeError(f"unknown option(s) {unknown}; known: {sorted(known | extra)}")
        if profile != "seed" and overrides.get("stale_speed_term"):
            raise ValueError("stale_speed_term=True applies to the 'seed' profile only")
        if solver == "ipopt" and hessian != "gauss-newton":
            raise ValueError(f"hessian={hessian!r} applies to the 'sqp' solver only (IPOPT uses the exact Hessian)")
        if overrides.get("speed_box") is None:
            overrides["speed_box"] = DYNAMIC_SPEED_BOX if profile == "corrected" and plant == "dynamic" else SPEED_BOX
        base = cls(profile=profile, solver=SolverConfig(solver, hessian, solver_options, rescue, qp),
                   formation=FormationWeights.for_scenario(plant, profile))
        for name in ("formation", "tracking"):  # a mapping overrides some fields of the default weights
            value = overrides.get(name)
            if isinstance(value, Mapping):
                overrides[name] = _replace_fields(getattr(base, name), value, name)
        return replace(base, **overrides)


def _replace_fields(obj: Any, changes: Mapping[str, Any], owner: str) -> Any:
    """``replace(obj, **changes)`` with unknown field names reported as ``ValueError`` naming them."""
    known = {f.name for f in fields(obj)}
    unknown = sorted(set(changes) - known)
    if unknown:
        raise ValueError(f"{owner}: unknown field(s) {unknown}; known: {sorted(known)}")
    return replace(obj, **changes)
