"""The batched DLPC learner: every robot's actor-critic, one receding-horizon sweep per control step.

All tensors are float64 and shaped ``[robots, …]``; neighbours are reached by index gathers
(``x[nbr]``: robot i reads what its in-neighbours broadcast) and scatters (``index_add_``: the
costates of e_i held by i's out-neighbours flow back to i). There is no Python loop over robots:
one predicted step of the whole team is a fixed handful of batched operations, so the work grows
linearly with the team.

Per robot (the description's notation): state x = (p_x, p_y, θ, v) of point C, input u = (a, ω),
explicit Euler with step τ and point C ``offset`` metres ahead of the axle (0 gives the paper's
unicycle exactly)::

    v⁺ = v + τa,  p⁺ = p + τ (v⁺cosθ − Dω sinθ, v⁺sinθ + Dω cosθ),  θ⁺ = θ + τω

Error of robot i (4-d, body frame), with d_ij = Δ_i − Δ_j, w_i = b_i if b_i > 0 else 1::

    e_i = [R(θ_i)(Σ_j a_ij (p_j − p_i + d_ij) + b_i (p_r + Δ_i − p_i)); w_i wrap(θ_r − θ_i); w_i (v_r − v_i)]

z_i = [e_i; e_j for each of K padded in-neighbour slots] (zeros in empty slots).

Jacobians (``jacobians="exact"``): torch.func ``jacrev`` of the model (∂x⁺/∂x, ∂x⁺/∂u) and of the
error (∂e_i/∂x_i, ∂e_i/∂x_j), vmapped over robots, at every predicted point. The error-space
blocks follow by the chain rule through the invertible ∂e/∂x of each robot:
A_i = ∂e_i⁺/∂x_i⁺ · ∂x_i⁺/∂x_i · (∂e_i/∂x_i)⁻¹, B_i = ∂e_i⁺/∂x_i⁺ · ∂x_i⁺/∂u_i,
C_ij = ∂e_i⁺/∂x_j⁺ · ∂x_j⁺/∂x_j · (∂e_j/∂x_j)⁻¹. The neighbourhood Jacobian F_i has the block row
[A_i, C_ij…] for e_i and the neighbours' own A_j on the diagonal of their rows (the coupling of a
neighbour's error to its own, further neighbours lies outside z_i). ``jacobians="approx"`` evaluates
the Jacobians once at the measured state and holds them over the horizon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch.func import jacrev, vmap

from .config import DLPCConfig

__all__ = ["model_step", "local_error", "model_jacobians", "error_jacobians", "model_jacobians_closed",
           "error_jacobians_closed", "local_error_batch", "TeamLearner", "StepMonitor",
           "riccati_terminal_weight"]

DTYPE = torch.float64


# ------------------------------------------------------------------------------- per-robot maths
def model_step(x: torch.Tensor, u: torch.Tensor, tau: float, offset: float) -> torch.Tensor:
    """One Euler step of the unicycle with a speed state (one robot: x (4,), u (2,))."""
    v1 = x[3] + tau * u[0]
    c, s = torch.cos(x[2]), torch.sin(x[2])
    return torch.stack([x[0] + tau * (v1 * c - offset * u[1] * s), x[1] + tau * (v1 * s + offset * u[1] * c),
                        x[2] + tau * u[1], v1])


def local_error(xi: torch.Tensor, xn: torch.Tensor, xl: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
                w: torch.Tensor, d: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """e_i (4,) of one robot from its state, its K neighbours' states (K, 4) and its leader estimate (4,)."""
    pi = xi[:2]
    pos = (a[:, None] * (xn[:, :2] - pi + d)).sum(0) + b * (xl[:2] + delta - pi)
    c, s = torch.cos(xi[2]), torch.sin(xi[2])
    dth = xl[2] - xi[2]
    return torch.stack([c * pos[0] + s * pos[1], -s * pos[0] + c * pos[1],
                        w * torch.atan2(torch.sin(dth), torch.cos(dth)), w * (xl[3] - xi[3])])


def _with_value(f):
    def g(*args):
        out = f(*args)
        return out, out
    return g


def model_jacobians(x: torch.Tensor, u: torch.Tensor, tau: float, offset: float):
    """Batched x⁺ [n,4], ∂x⁺/∂x [n,4,4], ∂x⁺/∂u [n,4,2] (torch.func)."""
    f = _with_value(lambda xx, uu: model_step(xx, uu, tau, offset))
    (jx, ju), xn = vmap(jacrev(f, argnums=(0, 1), has_aux=True))(x, u)
    return xn, jx, ju


def error_jacobians(xi, xn, xl, a, b, w, d, delta):
    """Batched e [n,4], ∂e_i/∂x_i [n,4,4], ∂e_i/∂x_j [n,K,4,4] (torch.func)."""
    (js, jn), e = vmap(jacrev(_with_value(local_error), argnums=(0, 1), has_aux=True))(xi, xn, xl, a, b, w, d, delta)
    return e, js, jn.permute(0, 2, 1, 3)


def model_jacobians_closed(x: torch.Tensor, u: torch.Tensor, tau: float, offset: float):
    """Same as :func:`model_jacobians`, in closed form (tested equal to torch.func)."""
    n = x.shape[0]
    v1 = x[:, 3] + tau * u[:, 0]
    c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
    xn = torch.stack([x[:, 0] + tau * (v1 * c - offset * u[:, 1] * s), x[:, 1] + tau * (v1 * s + offset * u[:, 1] * c),
                      x[:, 2] + tau * u[:, 1], v1], dim=1)
    jx = torch.eye(4, dtype=x.dtype).repeat(n, 1, 1)
    jx[:, 0, 2] = tau * (-v1 * s - offset * u[:, 1] * c)
    jx[:, 0, 3] = tau * c
    jx[:, 1, 2] = tau * (v1 * c - offset * u[:, 1] * s)
    jx[:, 1, 3] = tau * s
    ju = torch.zeros(n, 4, 2, dtype=x.dtype)
    ju[:, 0, 0], ju[:, 0, 1] = tau * tau * c, -tau * offset * s
    ju[:, 1, 0], ju[:, 1, 1] = tau * tau * s, tau * offset * c
    ju[:, 2, 1] = tau
    ju[:, 3, 0] = tau
    return xn, jx, ju


def error_jacobians_closed(xi, xn, xl, a, b, w, d, delta):
    """Same as :func:`error_jacobians`, in closed form (tested equal to torch.func)."""
    n, K = a.shape
    e = local_error_batch(xi, xn, xl, a, b, w, d, delta)
    g = a.sum(1) + b
    c, s = torch.cos(xi[:, 2]), torch.sin(xi[:, 2])
    js = torch.zeros(n, 4, 4, dtype=xi.dtype)
    js[:, 0, 0], js[:, 0, 1], js[:, 0, 2] = -g * c, -g * s, e[:, 1]
    js[:, 1, 0], js[:, 1, 1], js[:, 1, 2] = g * s, -g * c, -e[:, 0]
    js[:, 2, 2] = -w
    js[:, 3, 3] = -w
    rot = torch.zeros(n, 4, 4, dtype=xi.dtype)
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, s, -s, c
    return e, js, a[..., None, None] * rot[:, None]


def _mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched product of small matrices."""
    return a @ b


def _mv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched matrix-vector product a [..., i, j] · v [..., j]."""
    return (a @ v[..., None])[..., 0]


def _tv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched aᵀ·v for a [..., i, j], v [..., i] -> [..., j]."""
    return (a.transpose(-1, -2) @ v[..., None])[..., 0]


def _model_batch(x: torch.Tensor, u: torch.Tensor, tau: float, offset: float) -> torch.Tensor:
    v1 = x[:, 3] + tau * u[:, 0]
    c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
    return torch.stack([x[:, 0] + tau * (v1 * c - offset * u[:, 1] * s), x[:, 1] + tau * (v1 * s + offset * u[:, 1] * c),
                        x[:, 2] + tau * u[:, 1], v1], dim=1)


def riccati_terminal_weight(cfg: DLPCConfig, tau: float, offset: float, degree: float, w: float,
                            speed: float) -> np.ndarray:
    """P_i (4×4) of the terminal cost: discounted DARE of the error dynamics linearised at e = 0.

    Linearisation of robot i's error update with its neighbours and the leader held on their
    slots, heading 0 and speed ``speed`` (the leader's), u = 0; Q = q·I₄, R = r·I₂, discount γ
    through √γ·A, √γ·B. Falls back to the Lyapunov-free choice P = q·I₄/(1 − γ) if the DARE fails.
    """
    from scipy.linalg import solve_discrete_are

    x = torch.tensor([[0.0, 0.0, 0.0, speed]], dtype=DTYPE)
    u = torch.zeros(1, 2, dtype=DTYPE)
    deg = torch.tensor([degree], dtype=DTYPE)
    args = lambda xx: (xx, xx[:, None, :].clone(), xx.clone(), deg[:, None], torch.zeros(1, dtype=DTYPE),
                       torch.tensor([w], dtype=DTYPE), torch.zeros(1, 1, 2, dtype=DTYPE), torch.zeros(1, 2, dtype=DTYPE))
    # the leader term is folded into the degree (b = 0, one neighbour of weight g on the slot)
    _, js0, _ = error_jacobians(*args(x))
    x1, jx, ju = model_jacobians(x, u, tau, offset)
    _, js1, _ = error_jacobians(x1, x[:, None, :], x, deg[:, None], torch.zeros(1, dtype=DTYPE),
                                torch.tensor([w], dtype=DTYPE), torch.zeros(1, 1, 2, dtype=DTYPE),
                                torch.zeros(1, 2, dtype=DTYPE))
    A = (js1 @ jx @ torch.linalg.inv(js0))[0].numpy()
    B = (js1 @ ju)[0].numpy()
    g = math.sqrt(cfg.gamma)
    try:
        P = solve_discrete_are(g * A, g * B, cfg.q * np.eye(4), cfg.r * np.eye(2))
        if not np.all(np.isfinite(P)):
            raise ValueError("non-finite DARE solution")
        return 0.5 * (P + P.T)
    except (ValueError, np.linalg.LinAlgError):
        return cfg.q * np.eye(4) / max(1e-6, 1.0 - cfg.gamma)


# ------------------------------------------------------------------------------- safe terms
def _obstacle_terms(cfg: DLPCConfig, x: torch.Tensor, centres: torch.Tensor, omask: torch.Tensor):
    """Force field in the body frame [n,2], stage barrier value [n] and its position gradient [n,2]."""
    dc = x[:, None, :2] - centres                     # [n,M,2], pointing away from the obstacle
    d = torch.linalg.vector_norm(dc, dim=-1).clamp_min(1e-9)
    rs, d0 = cfg.force_radius, cfg.force_radius + cfg.force_margin
    g0 = 1.0 / (d0 * (d0 - rs))
    g0p = -(2 * d0 - rs) / (d0 * (d0 - rs)) ** 2
    far = d >= d0
    g = torch.where(far, 1.0 / (d * (torch.where(far, d, d0 + 1.0) - rs)), g0 + g0p * (d - d0))
    active = omask * (d < cfg.barrier_range)
    grad_world = -(dc * (g * active)[..., None]).sum(1)          # ∇B_x, signed directions
    c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
    ff = torch.stack([c * grad_world[:, 0] + s * grad_world[:, 1], -s * grad_world[:, 0] + c * grad_world[:, 1]], 1)
    # stage barrier μ(−log(d − o) + log range), quadratic below barrier_quad, 0 beyond range
    mu, o, q0, rng = cfg.barrier_mu, cfg.barrier_offset, cfg.barrier_quad, cfg.barrier_range
    inner = d < q0
    dd = torch.where(inner, torch.full_like(d, q0), d)
    val = mu * (-torch.log((dd - o).clamp_min(1e-12)) + math.log(rng))
    der = -mu / (dd - o)
    der2 = mu / (q0 - o) ** 2
    h = d - q0
    val = torch.where(inner, val + der * h + 0.5 * der2 * h * h, val)
    der = torch.where(inner, der + der2 * h, der)
    on = active
    value = (val * on).sum(1)
    grad = ((der * on / d)[..., None] * dc).sum(1)
    return ff, value, grad


def _input_barrier(cfg: DLPCConfig, u: torch.Tensor, umax: torch.Tensor):
    """Recentred log barrier −log(1 − s²) per component (s = u/u_max), quadratic beyond input_relax."""
    s = u / umax
    s0 = cfg.input_relax
    inside = s.abs() <= s0
    sc = torch.where(inside, s, torch.sign(s) * s0)
    val = -torch.log1p(-sc * sc)
    der = 2 * sc / (1 - sc * sc)
    der2 = (2 + 2 * s0 * s0) / (1 - s0 * s0) ** 2
    h = s - sc
    val = val + der * h + 0.5 * der2 * h * h
    der = der + der2 * h
    return cfg.input_mu * val.sum(1), cfg.input_mu * der / umax


def _inf_one_bound(m: torch.Tensor) -> torch.Tensor:
    """√(‖M‖₁‖M‖∞) ≥ ‖M‖₂ per batch element (cheap upper bound of the spectral norm)."""
    a = m.abs()
    return torch.sqrt(a.sum(-2).amax(-1) * a.sum(-1).amax(-1))


@dataclass
class StepMonitor:
    """Monitors of one control step (team-wide maxima over robots and predicted steps).

    ``gamma_a``/``gamma_c``: Γ of the updates as made (after the rate shrink of
    ``enforce_monitors``); ``raw_gamma_a``/``raw_gamma_c``: Γ at the nominal rates;
    ``clamped``: robot-updates whose rate was shrunk.
    """

    gamma_a: float
    gamma_c: float
    cost: float
    retries: int
    reinitialisations: int
    raw_gamma_a: float = 0.0
    raw_gamma_c: float = 0.0
    clamped: int = 0


# ------------------------------------------------------------------------------- the team
class TeamLearner:
    """Actor-critic weights of every robot and the batched receding-horizon sweep.

    Parameters
    ----------
    cfg : hyperparameters
    nbr : [n, K] in-neighbour indices (padded slots: the robot itself), ``mask`` [n, K] 1 on real slots
    a, b : [n, K] edge weights a_ij, [n] leader gains
    tau, offset, leader_offset : model step [s], look-ahead of point C of the robots and of the leader [m]
    umax : [2] input bounds (a_max, ω_max)
    P : [n, 4, 4] terminal weights
    init : shared initial weights (dict of tensors without the robot axis) or None (random, seeded)
    """

    def __init__(self, cfg: DLPCConfig, nbr: np.ndarray, mask: np.ndarray, a: np.ndarray, b: np.ndarray,
                 tau: float, offset: float, leader_offset: float, umax: np.ndarray, P: np.ndarray,
                 init: dict[str, torch.Tensor] | None = None) -> None:
        self.cfg = cfg
        self.n, self.K = nbr.shape
        self.nz = DLPCConfig.feature_size(self.K)
        self.nbr = torch.as_tensor(nbr, dtype=torch.long)
        self.mask = torch.as_tensor(mask, dtype=DTYPE)
        self.a = torch.as_tensor(a, dtype=DTYPE) * self.mask
        self.b = torch.as_tensor(b, dtype=DTYPE)
        self.w = torch.where(self.b > 0, self.b, torch.ones_like(self.b))
        self.tau, self.offset, self.leader_offset = float(tau), float(offset), float(leader_offset)
        self.umax = torch.as_tensor(umax, dtype=DTYPE)
        self.P = torch.as_tensor(P, dtype=DTYPE)
        self.initial = init if init is not None else self.random_weights(cfg, self.K)
        self.failures = torch.zeros(self.n, dtype=torch.long)
        self.steps = 0
        self.load_shared(self.initial)
        # scatter targets of the costate blocks: slot (k, s) of robot k holds a costate of e_{nbr[k,s]}
        self._scatter_index = self.nbr.reshape(-1)

    # ---- weights
    @staticmethod
    def random_weights(cfg: DLPCConfig, K: int) -> dict[str, torch.Tensor]:
        nz = DLPCConfig.feature_size(K)
        g = torch.Generator().manual_seed(cfg.seed)
        u = lambda *shape: (torch.rand(*shape, generator=g, dtype=DTYPE) * 2 - 1) * cfg.init_scale
        return {"Wa": u(2, nz), "ba": u(2), "Wc": u(nz, nz), "bc": u(nz),
                "Wx": torch.tensor(cfg.force_init, dtype=DTYPE).reshape(2, 2), "Wcx": torch.zeros(2, 2, dtype=DTYPE)}

    def load_shared(self, weights: dict[str, torch.Tensor]) -> None:
        """Give every robot a copy of the shared weights."""
        self.W = {k: v.to(DTYPE).expand(self.n, *v.shape).clone() for k, v in weights.items()}

    def shared(self) -> dict[str, torch.Tensor]:
        """The team's mean weights (the shared weights after an episode of online learning)."""
        return {k: v.mean(0).clone() for k, v in self.W.items()}

    def _reinit(self, rows: torch.Tensor) -> None:
        for k, v in self.initial.items():
            self.W[k][rows] = v.to(DTYPE)
        self.failures[rows] = 0

    # ---- pieces
    def _errors(self, X, L, d, delta):
        f = error_jacobians if self.cfg.autodiff else error_jacobians_closed
        return f(X, X[self.nbr], L, self.a, self.b, self.w, d, delta)

    def _z(self, e):
        return torch.cat([e, (e[self.nbr] * self.mask[..., None]).reshape(self.n, -1)], 1)

    def _actor(self, sig, ff):
        W = self.W
        return _mv(W["Wa"], sig) + W["ba"] + _mv(W["Wx"], ff)

    def _critic(self, sig, ff):
        W = self.W
        lam = _mv(W["Wc"], sig) + W["bc"]
        return torch.cat([lam[:, :2] + _mv(W["Wcx"], ff), lam[:, 2:]], 1)

    def policy(self, X, L, d, delta, centres, omask) -> torch.Tensor:
        """Actor output at the measured state, no learning."""
        e = local_error_batch(X, X[self.nbr], L, self.a, self.b, self.w, d, delta)
        ff = _obstacle_terms(self.cfg, X, centres, omask)[0] if self.cfg.safe else torch.zeros(self.n, 2, dtype=DTYPE)
        return self._actor(torch.tanh(self._z(e) / 2), ff)

    # ---- the sweep
    @torch.no_grad()
    def control_step(self, X0, L0, UL, d, delta, centres, omask, learn: bool = True, max_restarts: int = 3):
        """One control step: the learning sweep (if ``learn``), then the actor output u_i(0) [n,2]."""
        if not learn:
            return self.policy(X0, L0, d, delta, centres, omask), None
        cfg, n = self.cfg, self.n
        zeros2 = torch.zeros(n, 2, dtype=DTYPE)
        retries = reinits = clamped = 0
        raw_a = raw_c = 0.0
        for attempt in range(max_restarts + 1):
            gmax_a, gmax_c, cost, failed = self._sweep(X0, L0, UL, d, delta, centres, omask, zeros2)
            raw_a, raw_c = max(raw_a, self._last_raw[0]), max(raw_c, self._last_raw[1])
            clamped += self._last_raw[2]
            broken = ~torch.stack([torch.isfinite(v).reshape(n, -1).all(1) for v in self.W.values()]).all(0)
            if bool(broken.any()):  # a diverged learner is re-initialised at once (counted)
                rows = torch.nonzero(broken).reshape(-1)
                reinits += int(rows.numel())
                self._reinit(rows)
                failed = failed | broken
            if not bool(failed.any()):
                break
            retries += 1
            self.failures += failed.long()
            over = torch.nonzero(self.failures >= cfg.max_failures).reshape(-1)
            if over.numel():
                reinits += int(over.numel())
                self._reinit(over)
        self.steps += 1
        u0 = self.policy(X0, L0, d, delta, centres, omask)
        u0 = torch.where(torch.isfinite(u0), u0, torch.zeros_like(u0))
        return u0, StepMonitor(gmax_a, gmax_c, cost if math.isfinite(cost) else math.inf, retries, reinits,
                               raw_a, raw_c, clamped)

    def _sweep(self, X0, L0, UL, d, delta, centres, omask, zeros2):
        cfg, n, K, tau, W = self.cfg, self.n, self.K, self.tau, self.W
        mask4 = self.mask[..., None, None]
        X, L = X0, L0
        e, Js, Jn = self._errors(X, L, d, delta)
        if cfg.safe:
            ff, bval, bgrad = _obstacle_terms(cfg, X, centres, omask)
        else:
            ff, bval, bgrad = zeros2, torch.zeros(n, dtype=DTYPE), zeros2
        failed = torch.zeros(n, dtype=torch.bool)
        gmax_a = gmax_c = raw_a = raw_c = 0.0
        clamped = 0
        cost = torch.zeros(n, dtype=DTYPE)
        approx = cfg.jacobians == "approx"
        frozen = None
        for t in range(cfg.horizon):
            z = self._z(e)
            sig = torch.tanh(z / 2)
            u = self._actor(sig, ff)
            ub_val, ub_grad = _input_barrier(cfg, u, self.umax)
            if approx and frozen is not None:
                Xn = _model_batch(X, u, tau, self.offset)
                jx, ju = frozen[0], frozen[1]
            else:
                Xn, jx, ju = (model_jacobians if cfg.autodiff else model_jacobians_closed)(X, u, tau, self.offset)
            Ln = _model_batch(L, UL, tau, self.leader_offset)
            if approx and frozen is not None:
                en = local_error_batch(Xn, Xn[self.nbr], Ln, self.a, self.b, self.w, d, delta)
                Jsn, Jnn = frozen[2], frozen[3]
                Einv = frozen[4]
            else:
                en, Jsn, Jnn = self._errors(Xn, Ln, d, delta)
                Einv = torch.linalg.inv(Js)
                if approx:
                    frozen = (jx, ju, Jsn, Jnn, Einv)
            failed |= (en.abs() > cfg.error_bound).any(1)
            B = _mm(Jsn, ju)                                  # [n,4,2]
            JxE = _mm(jx, Einv)                               # [n,4,4]
            A = _mm(Jsn, JxE)
            C = _mm(Jnn, JxE[self.nbr]) * mask4               # [n,K,4,4]
            An = A[self.nbr] * mask4
            if cfg.safe:
                ffn, bvaln, bgradn = _obstacle_terms(cfg, Xn, centres, omask)
            else:
                ffn, bvaln, bgradn = zeros2, torch.zeros(n, dtype=DTYPE), zeros2
            zn = self._z(en)
            sign = torch.tanh(zn / 2)
            if t == cfg.horizon - 1:
                lam = torch.zeros(n, K + 1, 4, dtype=DTYPE)
                own = 2 * _mv(self.P, en)
                if cfg.safe:  # the barrier of the terminal state, mapped to e_i(N)
                    own = own + _tv(torch.linalg.inv(Jsn)[:, :2, :], bgradn)
                lam[:, 0] = own
            else:
                lam = self._critic(sign, ffn).reshape(n, K + 1, 4)
            # costates of e_i held by i itself and by every robot that has i in a slot
            lam_e = lam[:, 0].clone()
            lam_e.index_add_(0, self._scatter_index, (lam[:, 1:] * self.mask[..., None]).reshape(-1, 4))
            g = cfg.gamma
            delta_a = 2 * cfg.r * u + ub_grad + g * _tv(B, lam_e)
            # critic target λ^d = 2Qz + γFᵀΛ(t+1) (+ the barrier's gradient on the own block)
            lam_hat = self._critic(sig, ff)
            ftl0 = _tv(A, lam[:, 0])
            ftlk = _tv(C, lam[:, 0, None, :]) + _tv(An, lam[:, 1:])
            target = 2 * cfg.q * z + g * torch.cat([ftl0, ftlk.reshape(n, -1)], 1)
            if cfg.safe:
                target[:, :4] += _tv(Einv[:, :2, :], bgrad)
            eps = lam_hat - target
            # monitors (before the updates, with the features they use)
            s2, sn2 = (sig * sig).sum(1), (sign * sign).sum(1)
            Fn = torch.maximum(_inf_one_bound(A), torch.zeros(n, dtype=DTYPE))
            if K:
                Fn = torch.maximum(Fn, torch.maximum(_inf_one_bound(C).amax(1), _inf_one_bound(An).amax(1)))
            Fn = Fn * math.sqrt(K + 1)  # block bound: ‖F‖₂ ≤ √(K+1)·max block bound per block row/col
            gamma_c = cfg.alpha_c * (s2 - 2 * (sig * sign).sum(1).abs() * Fn + sn2 + Fn * Fn)
            gamma_a = cfg.r * cfg.alpha_a * s2
            raw_a = max(raw_a, float(gamma_a.max()))
            raw_c = max(raw_c, float(gamma_c.max()))
            if cfg.enforce_monitors:  # shrink this update's rate where Γ would reach 1
                sa = torch.clamp(cfg.monitor_cap / gamma_a.clamp_min(1e-300), max=1.0)
                sc = torch.clamp(cfg.monitor_cap / gamma_c.clamp_min(1e-300), max=1.0)
                clamped += int((sa < 1).sum() + (sc < 1).sum())
                gamma_a, gamma_c = gamma_a * sa, gamma_c * sc
            else:
                sa = sc = torch.ones(n, dtype=DTYPE)
            gmax_a = max(gmax_a, float(gamma_a.max()))
            gmax_c = max(gmax_c, float(gamma_c.max()))
            # one actor and one critic update
            la, lc = (cfg.alpha_a * sa)[:, None], (cfg.alpha_c * sc)[:, None]
            W["Wa"] -= (la * delta_a)[..., None] * sig[:, None, :]
            W["ba"] -= la * delta_a
            W["Wc"] -= (lc * eps)[..., None] * sig[:, None, :]
            W["bc"] -= lc * eps
            if cfg.safe:
                W["Wx"] -= cfg.alpha_x * delta_a[..., None] * ff[:, None, :]
                W["Wcx"] -= cfg.alpha_cx * eps[:, :2, None] * ff[:, None, :]
            cost += cfg.discounts[t] * (cfg.q * (z * z).sum(1) + cfg.r * (u * u).sum(1) + ub_val + bval)
            X, L, e, Js, ff, bval, bgrad = Xn, Ln, en, Jsn, ffn, bvaln, bgradn
        cost += cfg.discounts[cfg.horizon] * (e * _mv(self.P, e)).sum(1)
        self._last_raw = (raw_a, raw_c, clamped)
        return gmax_a, gmax_c, float(cost.mean()), failed


def local_error_batch(X, Xn, L, a, b, w, d, delta):
    """Batched e [n,4] without Jacobians."""
    pi = X[:, :2]
    pos = (a[..., None] * (Xn[..., :2] - pi[:, None] + d)).sum(1) + b[:, None] * (L[:, :2] + delta - pi)
    c, s = torch.cos(X[:, 2]), torch.sin(X[:, 2])
    dth = L[:, 2] - X[:, 2]
    return torch.stack([c * pos[:, 0] + s * pos[:, 1], -s * pos[:, 0] + c * pos[:, 1],
                        w * torch.atan2(torch.sin(dth), torch.cos(dth)), w * (L[:, 3] - X[:, 3])], 1)
