"""Formation layer (Eq. 38–49): per robot, the consensus error and the formation NLP with the
velocity-consensus term, the CLF terminal cost and the DTCBF obstacle constraint.

One :class:`FormationProblem` per robot builds its CasADi solver once (``nlpsol`` with parameters)
and solves it every step from that robot's local data (:class:`LocalData`). The two profiles:

``seed`` (fidelity §4 step 3, bug-compatible)
    e^{k+1} = e^k + dt·z⁰ (the first block at every k); cost
    Σ_{k<M} e^kᵀQ_e e^k + β e^MᵀP_e e^M + Σ_{k≤M−2}[0.5 Δz^kᵀS_e Δz^k + ρ(v^k − v̄)²] with Euclidean
    norms (v⁰ in every speed term on the kinematic plant: the case-3 bug); DTCBF in sub-steps at k = 0
    only; component box on Ṗ̃⁰ only; warm start = previous solution, unshifted; first guess 0 (a
    tiny non-zero guess where the norm would be 0/0).
``corrected``
    e^{k+1} = e^k + dt·z^k; cost Σ_{k<M}[e^kᵀQ_e e^k + Δz^kᵀS_e Δz^k + ρ(v^k − v̄)²] + β e^MᵀP_e e^M
    with the smooth norm √(‖·‖² + ε²); box on every Ṗ̃^k; DTCBF at k = 0 or at every k (sub-steps on
    the straight predicted path P^{k+1} = P^k + dt·Ṗ̃^k); warm start shifted by one node.

Velocity reference: Ṗ̃^k = (−h + z^k)/g (Eq. 41), with h, g of fidelity §4 step 2.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import NamedTuple

import casadi as ca
import numpy as np

from formation_env._deprecation import RenamedAttribute, renamed_keywords
from formation_env.dynamics import check_backend, native_backend
from wmr_infra.casadi_lock import serialised

from .cbf import PAIR_SLOT, arc_positions, dtcbf_chain, dtcbf_path, set_nearby, slot_condition
from .compiled import compile_sqp
from .config import NMPCConfig
from .solve import CheckedSolves, shared
from .virtual import VIRTUAL_LOOKAHEAD

__all__ = ["LocalData", "FormationSolution", "FormationProblem", "consensus_terms", "mixed_drift", "cbf_residuals"]

logger = logging.getLogger(__name__)


class LocalData(NamedTuple):
    """What robot i knows at one step (world frame).

    Attributes
    ----------
    e : (2,) consensus error of Eq. 38 (leader term included) [m]
    h : (2,) drift ``−(Σ_j a_ij ṗ_j + b_i ṗ_L)`` [m/s]
    g : scalar gain ``Σ_j a_ij + b_i`` (> 0)
    position : (2,) own position p_i of point C [m]
    heading : heading θ_v of the robot's virtual unicycle [rad] (used on the kinematic plant)
    nearby : (R, :data:`~controllers.cbf.PAIR_SLOT`) barrier parameters of the robots sensed nearby
        (:func:`controllers.cbf.pair_slots`: mask, p_j − p_i, the pair's reference displacements);
        None: none sensed
    """

    e: np.ndarray
    h: np.ndarray
    g: float
    position: np.ndarray
    heading: float = 0.0
    nearby: np.ndarray | None = None


def consensus_terms(position: Sequence[float], offset: Sequence[float],
                    neighbours: Sequence[tuple[float, Sequence[float], Sequence[float], Sequence[float]]],
                    leader_gain: float, leader_position: Sequence[float] | None,
                    leader_velocity: Sequence[float] | None) -> LocalData:
    """Recipe §4 step 2 for one robot.

    ``neighbours``: ``(a_ij, p_j, Δ_j, ṗ_j)`` per received in-neighbour (pairs: tuples or arrays);
    the leader's position and velocity are used only when ``leader_gain > 0``. Returns e, h, g with
    the robot's own position. Scalar arithmetic in the order of the vector formula (the same numbers).
    """
    px, py = float(position[0]), float(position[1])
    dx, dy = float(offset[0]), float(offset[1])
    ex = ey = hx = hy = g = 0.0
    for a, pj, dj, vj in neighbours:
        ex += a * ((px - pj[0]) - (dx - dj[0]))
        ey += a * ((py - pj[1]) - (dy - dj[1]))
        hx -= a * vj[0]
        hy -= a * vj[1]
        g += a
    if leader_gain > 0:
        ex += leader_gain * ((px - leader_position[0]) - dx)
        ey += leader_gain * ((py - leader_position[1]) - dy)
        hx -= leader_gain * leader_velocity[0]
        hy -= leader_gain * leader_velocity[1]
        g += leader_gain
    return LocalData(e=np.array([ex, ey]), h=np.array([hx, hy]), g=float(g), position=np.array([px, py]))


def mixed_drift(data: LocalData, own_velocity: Sequence[float], mixing: float) -> LocalData:
    """``data`` with the drift of a *lazy* velocity consensus: ``h ← α h − (1 − α) g ṗ_i⁻``.

    The velocity reference Ṗ̃ = (−h + z)/g then follows α × the weighted mean of the in-neighbours'
    (and the leader's) velocities plus (1 − α) × the robot's own previous reference ``own_velocity``
    (2,) [m/s]. With α = ``mixing`` = 1 this is Eq. 41's drift unchanged. Every robot updating from its
    neighbours' previous velocities is a Jacobi iteration whose matrix D⁻¹A has the eigenvalue −1 on a
    bipartite graph (an even ring, a grid): robots of alternate parity then swing in antiphase for
    ever. With α = ½ the iteration's spectrum lies in [0, 1] on every graph, so that mode decays.
    """
    if mixing >= 1.0 or data.g <= 0:
        return data
    keep = (1.0 - mixing) * data.g
    h = data.h
    return data._replace(h=np.array([mixing * float(h[0]) - keep * float(own_velocity[0]),
                                     mixing * float(h[1]) - keep * float(own_velocity[1])]))


@renamed_keywords(offset="lookahead")
def cbf_residuals(position: np.ndarray, velocity: np.ndarray, obstacles: np.ndarray, dt: float, gamma_hat: float,
                  substeps: int, heading: float | None = None, lookahead: float = VIRTUAL_LOOKAHEAD) -> np.ndarray:
    """Sub-step DTCBF residuals ``h(P_s) − (1 − γ̂) h(P_{s−1})`` (substeps, m), ``h(p) = ‖p − c‖ − d_safe``,
    obstacles rows ``[x, y, d_safe]``: along the chord ``P_s = p + (s/substeps)·dt·velocity`` (the
    constraints of :func:`controllers.cbf.dtcbf_chain`, evaluated), or, with ``heading``, along the
    exact path of the offset-point unicycle (point C ``lookahead`` m ahead) driven with that velocity
    reference (the corrected profile's constraint on the kinematic plant, :func:`controllers.cbf.arc_positions`)."""
    start = ca.DM(np.asarray(position, float))
    obs = ca.DM(np.asarray(obstacles, float).T)
    if heading is None:
        end = start + dt * ca.DM(np.asarray(velocity, float))
        conds = dtcbf_chain(start, end, obs, len(obstacles), substeps, gamma_hat)
    else:
        path = arc_positions(start, float(heading), ca.DM(np.asarray(velocity, float)), lookahead, dt, substeps)
        conds = dtcbf_path([start, *path], obs, len(obstacles), gamma_hat)
    return np.array([float(c) for c in conds]).reshape(substeps, len(obstacles))


class FormationSolution(NamedTuple):
    """Result of one formation solve.

    Attributes
    ----------
    z : (M, 2) the plan z⁰ … z^{M−1} used (solved, or the fallback's)
    velocity : (2,) the velocity reference Ṗ̃⁰ = (−h + z⁰)/g applied [m/s]
    success : whether the solver reported success (False: a fallback was used)
    status : the solver's return status (or the exception's text)
    fallback : ``None``, ``"shifted"`` (previous plan shifted) or ``"brake"`` (Ṗ̃⁰ = 0)
    rescued : the SQP solver failed and the IPOPT rescue solve succeeded
    """

    z: np.ndarray
    velocity: np.ndarray
    success: bool
    status: str
    fallback: str | None
    rescued: bool = False


PASSING_BAND = 0.3
"""Distance [m] beyond the inter-robot barrier's within which the passing preference acts."""

_GN_REGULARISATION = 1e-8
"""Multiple of the identity added to the Gauss–Newton Hessian (z^{M−1} is free in ``seed``)."""

# the parameter vector p = [e (2), h (2), g, p_i (2), z_prev⁰ (2), obstacles (3m), θ_v,
# nearby robots (PAIR_SLOT·R, controllers.cbf.pair_slots)]
_P_E, _P_H, _P_G, _P_POS, _P_ZPREV, _P_OBS = slice(0, 2), slice(2, 4), 4, slice(5, 7), 7, 9


def _sqrt_psd(m: np.ndarray) -> np.ndarray:
    """Symmetric square root of a PSD matrix, so that xᵀMx = ‖√M x‖²."""
    w, v = np.linalg.eigh(0.5 * (m + m.T))
    return (v * np.sqrt(np.maximum(w, 0.0))) @ v.T


def _shifted(a: np.ndarray, k: int, out: np.ndarray) -> None:
    """Write ``a`` without its first ``k`` entries (rows), its last ``k`` repeated, into ``out`` (same
    shape, not overlapping ``a``)."""
    out[:-k] = a[k:]
    out[-k:] = a[-k:]


class FormationProblem(CheckedSolves):
    """The formation NLP of one robot, built once, solved every step.

    Parameters
    ----------
    config : the controller configuration (profile, solver, weights)
    obstacles : (m, 3) rows ``[x, y, d_safe]`` of the known obstacles [m]
    dt : control step [s]
    stale_speed_term : v⁰ in every speed term (seed case-3 bug)
    name : solver name (for logs)
    backend : ``"native"``: evaluate the ``sqp`` method's SQP as compiled C (:mod:`controllers.compiled`;
        the algorithm of CasADi's ``sqpmethod`` object, which is used when no C compiler works);
        ``"casadi"``: CasADi's ``sqpmethod`` object (the former ``native`` flag still works, with a
        ``DeprecationWarning``)
    plant : the plant controlled (``"kinematic"``: the exact arc of the step and the unicycle's bounds)
    nearby : nearby-robot slots read (``corrected``: the inter-robot barrier)
    robot_radius : the robots' radius [m]
    unicycle_bounds : bounds of the virtual unicycle's (v, ω) [m/s, rad/s] (kinematic plant)
    lookahead : look-ahead distance D of the virtual unicycle's point C [m] (former keyword and
        attribute ``offset``, with a ``DeprecationWarning``)
    moving : obstacles move: ``obstacles`` rows are ``[x, y, d_safe, ẋ, ẏ]``, set every step with
        :meth:`set_obstacles`, and the DTCBF places each at its predicted position over the horizon.
        On the ``dynamic`` plant the first node's velocity reference then also keeps a non-negative
        component along the virtual unicycle's heading: a reference that backs away from an
        approaching obstacle would drive the offset point in reverse, where its heading dynamics are
        unstable and the virtual follower (and the robot after it) swings round
    """

    @renamed_keywords(offset="lookahead", native=("backend", native_backend))
    @serialised
    def __init__(self, config: NMPCConfig, obstacles: np.ndarray, dt: float, stale_speed_term: bool,
                 name: str = "formation", backend: str = "native", plant: str = "dynamic", nearby: int = 0,
                 robot_radius: float = 0.0, unicycle_bounds: tuple[float, float] | None = None,
                 lookahead: float = VIRTUAL_LOOKAHEAD, moving: bool = False) -> None:
        self.config = config
        self.backend = check_backend(backend, stacklevel=4)
        self.dt = float(dt)
        self.moving = bool(moving)
        self._rows = 5 if self.moving else 3
        self.obstacles = np.asarray(obstacles, dtype=float).reshape(-1, self._rows)
        self.stale = bool(stale_speed_term) and config.profile == "seed"
        self.M = config.formation.horizon
        self.seed = config.profile == "seed"
        safe = config.safety
        # corrected on the kinematic plant: the robot is its virtual unicycle; its exact motion over
        # the step (an arc) and its input bounds enter the NLP
        self.exact_arc = safe and plant == "kinematic"
        self.unicycle_bounds = tuple(float(b) for b in unicycle_bounds) \
            if self.exact_arc and unicycle_bounds is not None \
            else None
        self.lookahead = float(lookahead)
        self.R = int(nearby) if safe else 0
        self.forward_only = self.moving and plant == "dynamic"
        self.pair_distance = 2.0 * float(robot_radius) + config.robot_margin
        self._p_theta = _P_OBS + self._rows * self.obstacles.shape[0]
        self._p_near = slice(self._p_theta + 1, self._p_theta + 1 + PAIR_SLOT * self.R)
        self._build(name)
        self.reset()

    # ------------------------------------------------------------------ construction
    def _build(self, name: str) -> None:
        # the NLP is a function of these alone: robots with the same key share its functions and solvers
        key = (self.config, self.obstacles.shape[0], self.dt, self.stale, self.exact_arc, self.unicycle_bounds,
               self.lookahead, self.R, self.pair_distance) + (("moving", self.forward_only) if self.moving else ())
        built = shared(("formation", self.backend, *key), lambda: self._functions(name, key))
        (self.solver, self.rescue_solver, compiled, self._g_fun, self._norm_args, lbg, ubg, self._block,
         error_on_fail) = built
        self.method = self.config.solver.method
        self.compiled = compiled is not None
        self.n_g = len(lbg)
        self._lbg = np.array(lbg)
        self._ubg = np.array(ubg)
        self._bind_solvers(error_on_fail, compiled, name, lbg=self._lbg, ubg=self._ubg)
        self._obs_vec = self.obstacles.reshape(-1)  # ca.vec of (rows, m) column-major = rows of (m, rows)
        # the warm start lives in the solver's bound input arrays (views, written in place), so a
        # solve copies nothing in: x0 as (M, 2), the multipliers, and z⁰ of the last step inside p
        inp = self._in
        inp["p"][_P_OBS:self._p_theta] = self._obs_vec
        self._near = inp["p"][self._p_near].reshape(self.R, PAIR_SLOT)
        set_nearby(self._near, None)
        self._z_guess = inp["x0"].reshape(self.M, 2)
        self._lam_x, self._lam_g = inp["lam_x0"], inp["lam_g0"]
        self._z_prev0 = inp["p"][_P_ZPREV:_P_OBS]
        # the last accepted plan (M, 2) and [whether there is one, its age in steps], kept for the fallback
        self._plan = np.zeros((self.M, 2))
        self._plan_state = np.zeros(2, dtype=np.int64)

    def _functions(self, name: str, key: tuple) -> tuple:
        """``(solver, rescue solver or None, CompiledSQP or None, g(x, p), the velocity references
        (x, p), lbg, ubg, the shiftable constraint block or None, error_on_fail)``."""
        cfg, w = self.config, self.config.formation
        M, dt, m_obs, R = self.M, self.dt, self.obstacles.shape[0], self.R
        z = ca.SX.sym("z", 2, M)
        e0, hv, pos, zprev = (ca.SX.sym(n, 2) for n in ("e0", "h", "p", "zprev"))
        g = ca.SX.sym("g")
        obs = ca.SX.sym("obs", self._rows, m_obs)
        theta = ca.SX.sym("theta")
        near = ca.SX.sym("near", PAIR_SLOT, R)
        params = ca.vertcat(e0, hv, g, pos, zprev, ca.vec(obs), theta, ca.vec(near))
        eps2 = cfg.norm_epsilon ** 2
        # weights divided by g² (corrected): the same problem in e/g and the velocity for every degree
        scale = 1.0 / g if cfg.degree_scaled else 1.0

        def norm(v: ca.SX) -> ca.SX:
            return ca.norm_2(v) if self.seed else ca.sqrt(ca.sumsqr(v) + eps2)

        vel = [(-hv + z[:, k]) / g for k in range(M)]
        vbar = norm(-hv / g)
        # error prediction
        e = [e0]
        for k in range(M):
            e.append(e[-1] + dt * (z[:, 0] if self.seed else z[:, k]))
        # the cost as a sum of squares Σ r² (exact), which also gives the Gauss–Newton Hessian 2JᵀJ
        rQ, rP, rS = (ca.DM(_sqrt_psd(m)) for m in (np.array(w.Q_e), w.beta * w.P_e, np.array(w.S_e)))
        res = [scale * (rQ @ e[k]) for k in range(M)] + [scale * (rP @ e[M])]
        speed_gaps = []  # (v^k − v̄) of each speed term, for the convex part of its curvature
        n_rate = M - 1 if self.seed else M
        rate_w = math.sqrt(0.5) if self.seed else 1.0
        for k in range(n_rate):
            dz = z[:, k] - (zprev if k == 0 else z[:, k - 1])
            v_k = norm(vel[0] if self.stale else vel[k])
            res += [scale * rate_w * (rS @ dz), math.sqrt(w.rho) * (v_k - vbar)]
            speed_gaps.append((v_k, v_k - vbar))
        residual = ca.vertcat(*res)
        cost = ca.sumsqr(residual) + self._passing_cost(pos, near, vel[0])
        # constraints, node-major blocks: [DTCBF sub-steps × obstacles, box (2)] for each constrained node
        n_cbf_nodes = M if (not self.seed and cfg.cbf == "horizon") else 1
        n_box_nodes = 1 if self.seed else M
        ns = cfg.cbf_substeps
        gam = w.gamma_hat
        blocks, lbg, ubg = [], [], []
        start = pos
        for k in range(max(n_cbf_nodes, n_box_nodes)):
            if k < n_cbf_nodes:
                if k == 0 and self.exact_arc:  # the unicycle's own sub-step positions, not a chord
                    path = arc_positions(pos, theta, vel[0], self.lookahead, dt, ns)
                    conds = dtcbf_path([pos, *path], obs, m_obs, gam, [s * dt / ns for s in range(ns + 1)])
                else:
                    conds = dtcbf_chain(start, start + dt * vel[k], obs, m_obs, ns, gam, k * dt, dt)
                blocks += conds
                lbg += [0.0] * len(conds)
                ubg += [ca.inf] * len(conds)
                start = start + dt * vel[k]
            if k < n_box_nodes:
                blocks.append(vel[k])
                lbg += [-cfg.speed_box] * 2
                ubg += [cfg.speed_box] * 2
        n_nodes = sum(int(b.numel()) for b in blocks)  # node-major part; the step-0 extras follow
        end = arc_positions(pos, theta, vel[0], self.lookahead, dt, 1)[-1] if self.exact_arc else pos + dt * vel[0]
        for j in range(R):  # inter-robot barrier, split between the two robots (each keeps its half)
            blocks.append(slot_condition(pos, end, near[:, j], self.pair_distance, gam))
            lbg.append(0.0)
            ubg.append(ca.inf)
        if self.forward_only:  # no reverse reference (see the class docstring)
            blocks.append(ca.cos(theta) * vel[0][0] + ca.sin(theta) * vel[0][1])
            lbg.append(0.0)
            ubg.append(ca.inf)
        if self.unicycle_bounds is not None:  # the commands (v, ω) of Ṗ̃⁰ within the robot's bounds
            v_max, w_max = self.unicycle_bounds
            c, s_ = ca.cos(theta), ca.sin(theta)
            blocks += [c * vel[0][0] + s_ * vel[0][1], (-s_ * vel[0][0] + c * vel[0][1]) / self.lookahead]
            lbg += [-v_max, -w_max]
            ubg += [v_max, w_max]
        gexpr = ca.vertcat(*blocks)
        block = (ns * m_obs + 2, n_nodes) if n_cbf_nodes > 1 else None  # shiftable block size (horizon CBF)
        nlp = {"x": ca.vec(z), "p": params, "f": cost, "g": gexpr}
        plugin, opts = cfg.solver.nlpsol_options(cfg.profile)
        hess_mode = cfg.solver.hessian if plugin == "sqpmethod" else None
        if hess_mode == "exact-regularised":
            # exact Hessian of the Lagrangian plus a tiny multiple of I (z^{M−1} is free in seed)
            x = ca.vec(z)
            lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", int(gexpr.numel()))
            lag = lam_f * cost + ca.dot(lam_g, gexpr)
            hess = ca.hessian(lag, x)[0] + _GN_REGULARISATION * ca.SX.eye(2 * M)
            opts["hess_lag"] = ca.Function("formation_hess", [x, params, lam_f, lam_g], [ca.densify(hess)],
                                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        elif hess_mode == "gauss-newton":
            # Gauss–Newton Hessian 2JᵀJ of the cost plus the convex part of the speed terms' own
            # curvature, 2ρ·max(v^k − v̄, 0)·∇²v^k (∇²v^k is PSD: the norm is convex); the constraints'
            # curvature is left out. PSD, so every QP is convex.
            x = ca.vec(z)
            jac = ca.jacobian(residual, x)
            lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", int(gexpr.numel()))
            hess = 2.0 * ca.mtimes(jac.T, jac) + _GN_REGULARISATION * ca.SX.eye(2 * M)
            for v_k, gap in speed_gaps:
                hess += 2.0 * w.rho * ca.fmax(gap, 0.0) * ca.hessian(v_k, x)[0]
            hess = lam_f * hess
            opts["hess_lag"] = ca.Function("formation_hess_gn", [x, params, lam_f, lam_g], [ca.densify(hess)],
                                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        solver = ca.nlpsol(name, plugin, nlp, opts)
        rescue = None
        if cfg.solver.method == "sqp" and cfg.solver.rescue:
            rescue_plugin, rescue_opts = cfg.solver.nlpsol_options(cfg.profile, "ipopt")
            rescue = ca.nlpsol(f"{name}_rescue", rescue_plugin, nlp, rescue_opts)
        g_fun = ca.Function(f"{name}_g", [ca.vec(z), params], [gexpr])
        compiled = None
        if self.backend == "native" and plugin == "sqpmethod":
            compiled = compile_sqp(lambda: (nlp, opts), ("formation", *key), dense=cfg.solver.qp == "dense")
        norm_args = ca.Function(f"{name}_vel", [ca.vec(z), params], [ca.horzcat(*vel)])
        return solver, rescue, compiled, g_fun, norm_args, lbg, ubg, block, bool(opts.get("error_on_fail"))

    def _passing_cost(self, pos: ca.SX, near: ca.SX, vel0: ca.SX) -> ca.SX:
        """``−κ Σ_j w_j (r_j · Ṗ̃⁰)``, κ = 2ρ·passing_speed: r_j the unit vector to the right of the
        direction to robot j, w_j rising from 0 at :data:`PASSING_BAND` beyond the barrier's distance
        to 1 at it (a function of the parameters; robots at formation spacing are not touched)."""
        kappa = 2.0 * self.config.formation.rho * self.config.passing_speed
        if not self.R or kappa == 0:
            return 0.0
        out = 0.0
        for j in range(self.R):
            rel = near[1:3, j]
            dist = ca.sqrt(ca.sumsqr(rel) + 1e-12)
            weight = near[0, j] * ca.fmax(0.0, 1.0 - (dist - self.pair_distance) / PASSING_BAND) ** 2
            right = ca.vertcat(rel[1], -rel[0]) / dist
            out -= kappa * weight * ca.dot(right, vel0)
        return out

    # ------------------------------------------------------------------ state
    offset = RenamedAttribute("lookahead")

    def reset(self) -> None:
        """Forget warm starts and the previous plan (start of an episode)."""
        for a in (self._z_guess, self._lam_g, self._lam_x, self._z_prev0, self._plan_state):
            a.fill(0)

    def set_obstacles(self, rows: np.ndarray) -> None:
        """This step's obstacles (m, 5) ``[x, y, d_safe, ẋ, ẏ]`` (a problem built with ``moving``)."""
        if not self.moving:
            raise ValueError("set_obstacles() needs a problem built with moving=True")
        self._obs_vec[:] = np.asarray(rows, dtype=float).reshape(-1)
        self._in["p"][_P_OBS:self._p_theta] = self._obs_vec

    def parameters(self, data: LocalData, out: np.ndarray | None = None) -> np.ndarray:
        """The NLP parameter vector for ``data`` (with the last step's z⁰ and the obstacles), written
        into ``out`` (default: a new array)."""
        p = self._in["p"].copy() if out is None else out
        p[_P_E] = data.e
        p[_P_H] = data.h
        p[_P_G] = data.g
        p[_P_POS] = data.position
        p[self._p_theta] = data.heading
        if self.R:
            set_nearby(self._near if p is self._in["p"] else p[self._p_near].reshape(self.R, PAIR_SLOT), data.nearby)
        return p

    def velocity_of(self, data: LocalData, z0: np.ndarray) -> np.ndarray:
        """Ṗ̃ = (−h + z)/g [m/s] for a node value ``z0`` (2,)."""
        h, g = data.h, data.g
        return np.array([(-float(h[0]) + float(z0[0])) / g, (-float(h[1]) + float(z0[1])) / g])

    # ------------------------------------------------------------------ solve
    def solve(self, data: LocalData) -> FormationSolution:
        """Solve the formation NLP for this step; never raises (failures fall back, see the class doc)."""
        p = self.parameters(data, self._in["p"])  # into the bound parameters (z_prev⁰ is there)
        guess = self._z_guess
        if self.seed:
            # first-step trap (fidelity §4): a zero norm argument at the guess makes IPOPT's first
            # derivative 0/0; start those nodes from a tiny non-zero guess instead.
            args = np.asarray(self._norm_args(guess.ravel(), p)).T  # (M, 2)
            guess[np.linalg.norm(args, axis=1) < 1e-12] += self.config.seed_guess
        if self.method == "sqp" or not self.seed:
            att = self._solve_checked(self._in["x0"], p, self._lam_x, self._lam_g)
        else:
            att = self._solve_checked(self._in["x0"], p)
        if att.ok:
            z = att.x.reshape(self.M, 2)
            self._accept(z, att.lam_x, att.lam_g)
            return FormationSolution(z, self.velocity_of(data, z[0]), True, att.status, None, att.rescued)
        return self._fallback(data, p, att.status)

    def _accept(self, z: np.ndarray, lam_x: np.ndarray, lam_g: np.ndarray) -> None:
        self._z_prev0[:] = z[0]
        self._plan[:] = z
        self._plan_state[:] = (1, 0)
        if self.seed:  # unshifted warm start (fidelity §4 step 3)
            self._z_guess[:], self._lam_g[:], self._lam_x[:] = z, lam_g, lam_x
        else:  # shifted by one node, the last node repeated (written into the input arrays)
            _shifted(z, 1, self._z_guess)
            _shifted(lam_x, 2, self._lam_x)
            if self._block is None:
                self._lam_g[:] = lam_g
            else:  # node blocks shifted by one; the step-0 extras kept
                size, nodes = self._block
                _shifted(lam_g[:nodes], size, self._lam_g[:nodes])
                self._lam_g[nodes:] = lam_g[nodes:]

    def _fallback(self, data: LocalData, p: np.ndarray, status: str) -> FormationSolution:
        """Previous plan shifted if it still satisfies the constraints now, else brake (Ṗ̃⁰ = 0)."""
        kind = "brake"
        z = None
        has_plan, age = self._plan_state.tolist()
        if has_plan and age + 1 < self.M:
            age += 1
            cand = np.vstack([self._plan[age:], np.repeat(self._plan[-1:], age, axis=0)])
            try:
                if np.isfinite(cand).all() and self._feasible(cand, p):
                    z, kind = cand, "shifted"
            except Exception:  # noqa: BLE001
                z = None
        if z is None:
            z = np.repeat(np.asarray(data.h, dtype=float)[None, :], self.M, axis=0)  # Ṗ̃ = 0 at every node
            self._plan_state[:] = (0, 0)  # braking forgets the plan
        else:
            self._plan_state[1] = age
        self._z_prev0[:] = z[0]
        self._z_guess[:] = z
        self._lam_g.fill(0.0)
        self._lam_x.fill(0.0)
        logger.debug("formation solve failed (%s); fallback: %s", status, kind)
        return FormationSolution(z, self.velocity_of(data, z[0]), False, status, kind)
