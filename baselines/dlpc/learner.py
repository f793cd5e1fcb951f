"""The batched DLPC learner: every robot's actor-critic, one receding-horizon sweep per control step.

All tensors are float64 and shaped ``[robots, …]``; neighbours are reached by index gathers
(``x[nbr]``: robot i reads what its in-neighbours broadcast) and scatters (``index_add_``: the
costates of e_i held by i's out-neighbours flow back to i). There is no Python loop over robots:
one predicted step of the whole team is a fixed handful of batched operations, so the work grows
linearly with the team.

Per robot (the description's notation): state x = (p_x, p_y, θ, v) of point C, input u = (a, ω),
explicit Euler with step ``dt`` and point C ``lookahead`` (D) metres ahead of the axle (0 gives the
paper's unicycle exactly)::

    v⁺ = v + dt·a,  p⁺ = p + dt·(v⁺cosθ − Dω sinθ, v⁺sinθ + Dω cosθ),  θ⁺ = θ + dt·ω

Error of robot i (4-d, body frame), with d_ij = Δ_i − Δ_j, w_i = b_i if b_i > 0 else 1::

    e_i = [R(θ_i)(Σ_j a_ij (p_j − p_i + d_ij) + b_i (p_r + Δ_i − p_i)); w_i wrap(θ_r − θ_i); w_i (v_r − v_i)]

z_i = [e_i; e_j for each of K padded in-neighbour slots] (zeros in empty slots).

Jacobians (``jacobians="exact"``), at every predicted point: by default in closed form
(:func:`error_space_blocks`); with ``autodiff=True`` by torch.func ``jacrev`` of the model
(∂x⁺/∂x, ∂x⁺/∂u) and of the error (∂e_i/∂x_i, ∂e_i/∂x_j), vmapped over robots (tested equal). The
error-space blocks follow by the chain rule through the invertible ∂e/∂x of each robot:
A_i = ∂e_i⁺/∂x_i⁺ · ∂x_i⁺/∂x_i · (∂e_i/∂x_i)⁻¹, B_i = ∂e_i⁺/∂x_i⁺ · ∂x_i⁺/∂u_i,
C_ij = ∂e_i⁺/∂x_j⁺ · ∂x_j⁺/∂x_j · (∂e_j/∂x_j)⁻¹. The neighbourhood Jacobian F_i has the block row
[A_i, C_ij…] for e_i and the neighbours' own A_j on the diagonal of their rows (the coupling of a
neighbour's error to its own, further neighbours lies outside z_i; ``coupling=False`` drops C_ij).
``jacobians="approx"`` evaluates
the Jacobians once at the measured state and holds them over the horizon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch.func import jacrev, vmap

from formation_env._deprecation import RenamedAttribute, renamed_keywords
from formation_env.dynamics import PARALLEL_MIN_BATCH
from wmr_infra.native import resolve_threads

from . import terms
from .config import DLPCConfig
from .kernel import MAX_COMPILED_SLOTS, BoundSweep, SweepKernel, sweep_kernel

__all__ = ["model_step", "local_error", "model_jacobians", "error_jacobians", "local_error_batch", "error_space_blocks",
           "top_tv", "tail_rows_tv", "top_norm_bound", "TeamLearner", "StepMonitor",
           "riccati_solution", "riccati_weights", "linearised_error_model"]

DTYPE = torch.float64
PARALLEL_MIN_ROBOTS = PARALLEL_MIN_BATCH
"""Smallest team whose compiled sweep runs on torch's intra-op thread count (1 thread below; the
simulator's threshold)."""
BACKENDS = ("auto", "torch", "compiled")
"""``"auto"``: the compiled sweep (:mod:`~baselines.dlpc.kernel`) where the options allow it and a C
compiler is found, else torch; ``"torch"``: always the torch code; ``"compiled"``: the compiled sweep
or an error."""


# ------------------------------------------------------------------------------- per-robot maths
_FORMER_KEYWORDS = {"tau": "dt", "offset": "lookahead"}
"""The former keywords of the model functions below (still accepted, with a ``DeprecationWarning``)."""


@renamed_keywords(**_FORMER_KEYWORDS)
def model_step(x: torch.Tensor, u: torch.Tensor, dt: float, lookahead: float) -> torch.Tensor:
    """One Euler step of ``dt`` [s] of the unicycle with a speed state, point C ``lookahead`` [m]
    ahead of the axle (one robot: x (4,), u (2,))."""
    v1 = x[3] + dt * u[0]
    c, s = torch.cos(x[2]), torch.sin(x[2])
    return torch.stack([x[0] + dt * (v1 * c - lookahead * u[1] * s), x[1] + dt * (v1 * s + lookahead * u[1] * c),
                        x[2] + dt * u[1], v1])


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


@renamed_keywords(**_FORMER_KEYWORDS)
def model_jacobians(x: torch.Tensor, u: torch.Tensor, dt: float, lookahead: float):
    """Batched x⁺ [n,4], ∂x⁺/∂x [n,4,4], ∂x⁺/∂u [n,4,2] (torch.func)."""
    f = _with_value(lambda xx, uu: model_step(xx, uu, dt, lookahead))
    (jx, ju), xn = vmap(jacrev(f, argnums=(0, 1), has_aux=True))(x, u)
    return xn, jx, ju


def error_jacobians(xi, xn, xl, a, b, w, d, delta):
    """Batched e [n,4], ∂e_i/∂x_i [n,4,4], ∂e_i/∂x_j [n,K,4,4] (torch.func)."""
    (js, jn), e = vmap(jacrev(_with_value(local_error), argnums=(0, 1), has_aux=True))(xi, xn, xl, a, b, w, d, delta)
    return e, js, jn.permute(0, 2, 1, 3)


def _einv_top(th: torch.Tensor, e: torch.Tensor, g: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Rows 0–1 of (∂e_i/∂x_i)⁻¹ [n,2,4] in closed form (the position rows; see :func:`error_space_blocks`)."""
    c, s = torch.cos(th), torch.sin(th)
    gw = g * w
    z = torch.zeros_like(c)
    return torch.stack([torch.stack([-c / g, s / g, -(c * e[:, 1] + s * e[:, 0]) / gw, z], 1),
                        torch.stack([-s / g, -c / g, (c * e[:, 0] - s * e[:, 1]) / gw, z], 1)], 1)


@renamed_keywords(**_FORMER_KEYWORDS)
def error_space_blocks(X: torch.Tensor, u: torch.Tensor, e: torch.Tensor, en: torch.Tensor, thn: torch.Tensor,
                       g: torch.Tensor, w: torch.Tensor, dt: float, lookahead: float):
    """Rows 0–1 of A_i [n,2,4], of B_i [n,2,2] and of ∂x_i⁺/∂x_i·(∂e_i/∂x_i)⁻¹ [n,2,4], in closed form.

    The same values as the chain rule through :func:`model_jacobians` and :func:`error_jacobians`
    (tested), without a matrix inverse or a product: with ∂e/∂x = [[−gR(θ), h, 0], [0, −w, 0],
    [0, 0, −w]], h = (e_y, −e_x), its inverse is [[−R(θ)ᵀ/g, −R(θ)ᵀh/(gw), 0], [0, −1/w, 0],
    [0, 0, −1/w]]; the heading and speed rows of A are always (0, 0, 1, 0), (0, 0, 0, 1), those of
    B (0, −w·dt), (−w·dt, 0) (see :func:`tail_rows_tv`), so only the position rows are returned.
    ``X`` [n,4] and ``e`` [n,4] at the current point, ``en``, ``thn`` (θ⁺) at the next;
    ``g`` = Σ_j a_ij + b_i, ``w`` the heading/speed weight.
    """
    c, s = torch.cos(X[:, 2]), torch.sin(X[:, 2])
    cn, sn = torch.cos(thn), torch.sin(thn)
    v1 = X[:, 3] + dt * u[:, 0]
    om = u[:, 1]
    E = _einv_top(X[:, 2], e, g, w)
    # ∂x⁺/∂x = I + terms in the θ and v columns of the position rows
    a0 = dt * (-v1 * s - lookahead * om * c)
    a1 = dt * (v1 * c - lookahead * om * s)
    J = E.clone()
    J[:, 0, 2] -= a0 / w
    J[:, 1, 2] -= a1 / w
    J[:, 0, 3] = -dt * c / w
    J[:, 1, 3] = -dt * s / w
    # rows 0–1 of ∂e⁺/∂x⁺: −g R(θ⁺) on the position, h⁺ = (e_y⁺, −e_x⁺) on θ
    p00, p01, p10, p11 = -g * cn, -g * sn, g * sn, -g * cn
    h0, h1 = en[:, 1], -en[:, 0]
    A = torch.stack([p00[:, None] * J[:, 0] + p01[:, None] * J[:, 1],
                     p10[:, None] * J[:, 0] + p11[:, None] * J[:, 1]], 1)
    A[:, 0, 2] -= h0 / w
    A[:, 1, 2] -= h1 / w
    t2 = dt * dt
    B = torch.stack([torch.stack([t2 * (p00 * c + p01 * s), dt * lookahead * (-p00 * s + p01 * c) + dt * h0], 1),
                     torch.stack([t2 * (p10 * c + p11 * s), dt * lookahead * (-p10 * s + p11 * c) + dt * h1], 1)], 1)
    return A, B, J


def _mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched product of small matrices."""
    return a @ b


def _mv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched matrix-vector product a [..., i, j] · v [..., j]."""
    return (a @ v[..., None])[..., 0]


def _mv2(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched a [n, i, 2] · v [n, 2] by components (a batched product of 2-column matrices costs far more)."""
    return a[..., 0] * v[:, 0, None] + a[..., 1] * v[:, 1, None]


def _t2v(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched aᵀ·v for a [n, 2, j], v [n, 2] -> [n, j], by components."""
    return a[:, 0] * v[:, 0, None] + a[:, 1] * v[:, 1, None]


def _mv_stacked(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched a [n, i, j] · v [n, j] for the critic's [n, nz, nz] weights.

    NumPy's stacked ``matmul`` on the same memory (zero copy, CPU float64 tensors without grad)
    is ≈ 1.5–3× faster than torch's batched product for many small matrices; other tensors fall
    back to torch.
    """
    if a.device.type == "cpu" and not a.requires_grad and a.is_contiguous() and v.is_contiguous():
        return torch.from_numpy(np.matmul(a.numpy(), v.numpy()[..., None])[..., 0])
    return _mv(a, v)


def _model_batch(x: torch.Tensor, u: torch.Tensor, dt: float, lookahead: float) -> torch.Tensor:
    v1 = x[:, 3] + dt * u[:, 0]
    c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
    return torch.stack([x[:, 0] + dt * (v1 * c - lookahead * u[:, 1] * s),
                        x[:, 1] + dt * (v1 * s + lookahead * u[:, 1] * c),
                        x[:, 2] + dt * u[:, 1], v1], dim=1)


@renamed_keywords(**_FORMER_KEYWORDS)
def linearised_error_model(dt: float, lookahead: float, degree: float, w: float,
                           speed: float) -> tuple[np.ndarray, np.ndarray]:
    """A (4×4), B (4×2) of robot i's error update e⁺ = Ae + Bu linearised at the formation equilibrium.

    The equilibrium: e = 0, heading 0, speed ``speed`` (the leader's), u = 0, with the neighbours
    and the leader (folded into one slot of weight ``degree``; ``w`` the heading/speed weight)
    moving on with the robot at the same speed, so that e⁺ = 0 as well.
    """
    x = torch.tensor([[0.0, 0.0, 0.0, speed]], dtype=DTYPE)
    u = torch.zeros(1, 2, dtype=DTYPE)
    deg = torch.tensor([[degree]], dtype=DTYPE)
    ww = torch.tensor([w], dtype=DTYPE)
    zb, z2, zd = torch.zeros(1, dtype=DTYPE), torch.zeros(1, 1, 2, dtype=DTYPE), torch.zeros(1, 2, dtype=DTYPE)
    _, js0, _ = error_jacobians(x, x[:, None, :].clone(), x.clone(), deg, zb, ww, z2, zd)
    x1, jx, ju = model_jacobians(x, u, dt, lookahead)
    _, js1, _ = error_jacobians(x1, x1[:, None, :].clone(), x1.clone(), deg, zb, ww, z2, zd)
    A = (js1 @ jx @ torch.linalg.inv(js0))[0].numpy()
    B = (js1 @ ju)[0].numpy()
    return A, B


@renamed_keywords(**_FORMER_KEYWORDS)
def riccati_solution(cfg: DLPCConfig, dt: float, lookahead: float, degree: float, w: float,
                     speed: float) -> tuple[np.ndarray, np.ndarray]:
    """P_i (4×4) and the gain K_i (2×4, u = −K e) of the discounted LQR of :func:`linearised_error_model`.

    Discounted DARE ``solve_discrete_are(√γA, √γB, qI₄, rI₂)``, K = (R + γBᵀPB)⁻¹γBᵀPA. P is the
    terminal weight of every robot's local problem, and with K the ``"riccati"`` initial weights.
    Falls back to P = q·I₄/(1 − γ), K = 0 if the DARE fails.
    """
    from scipy.linalg import solve_discrete_are

    A, B = linearised_error_model(dt, lookahead, degree, w, speed)
    g = math.sqrt(cfg.gamma)
    R = cfg.r * np.eye(2)
    try:
        P = solve_discrete_are(g * A, g * B, cfg.q * np.eye(4), R)
        if not np.all(np.isfinite(P)):
            raise ValueError("non-finite DARE solution")
        P = 0.5 * (P + P.T)
        return P, np.linalg.solve(R + cfg.gamma * B.T @ P @ B, cfg.gamma * B.T @ P @ A)
    except (ValueError, np.linalg.LinAlgError):
        return cfg.q * np.eye(4) / max(1e-6, 1.0 - cfg.gamma), np.zeros((2, 4))


def riccati_weights(cfg: DLPCConfig, P: np.ndarray, K: np.ndarray, mask: np.ndarray) -> dict[str, torch.Tensor]:
    """Per-robot ``"riccati"`` initial weights [n, …] from P [n,4,4], K [n,2,4] and the slot mask [n,K].

    Through σ(z) = tanh(z/2) ≈ z/2: actor own block −2K_i (u ≈ −K_i e_i), critic own block 4P_i
    (λ ≈ 2P_i e_i), critic neighbour blocks 4q·I on real slots (their stage costate 2q e_j), biases 0.
    """
    n, k = mask.shape
    nz = DLPCConfig.feature_size(k)
    Wa = torch.zeros(n, 2, nz, dtype=DTYPE)
    Wc = torch.zeros(n, nz, nz, dtype=DTYPE)
    Wa[:, :, :4] = torch.as_tensor(-2.0 * K, dtype=DTYPE)
    Wc[:, :4, :4] = torch.as_tensor(4.0 * P, dtype=DTYPE)
    eye = 4.0 * cfg.q * torch.eye(4, dtype=DTYPE)
    for s in range(k):
        block = slice(4 * (s + 1), 4 * (s + 2))
        Wc[:, block, block] = torch.as_tensor(mask[:, s], dtype=DTYPE)[:, None, None] * eye
    return {"Wa": Wa, "ba": torch.zeros(n, 2, dtype=DTYPE), "Wc": Wc, "bc": torch.zeros(n, nz, dtype=DTYPE),
            "Wx": torch.tensor(cfg.force_init, dtype=DTYPE).reshape(2, 2).expand(n, 2, 2).clone(),
            "Wcx": torch.zeros(n, 2, 2, dtype=DTYPE)}


# ------------------------------------------------------------------------------- safe terms
def _obstacle_terms(cfg: DLPCConfig, x: torch.Tensor, obstacles: torch.Tensor, omask: torch.Tensor):
    """Force field in the body frame [n,2], stage barrier value [n] and its position gradient [n,2].

    ``obstacles`` [n,M,3]: centre (x, y) [m] and safe radius d_safe,k [m] of each slot; ``omask`` [n,M].
    """
    dc = x[:, None, :2] - obstacles[..., :2]          # [n,M,2], pointing away from the obstacle
    d = torch.linalg.vector_norm(dc, dim=-1).clamp_min(1e-9)
    g = terms.force_gain(d, cfg.force_radius, cfg.force_margin, terms.TORCH)
    active = omask * (d < cfg.barrier_range)
    grad_world = -_slot_sum(dc * (g * active)[..., None])         # ∇B_x, signed directions
    c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
    ff = torch.stack([c * grad_world[:, 0] + s * grad_world[:, 1], -s * grad_world[:, 0] + c * grad_world[:, 1]], 1)
    # stage barrier μ(−log(d − o) + log range), quadratic below barrier_quad, 0 beyond range
    val, der = terms.stage_barrier(d, obstacles[..., 2] + cfg.barrier_margin, cfg.barrier_quad_margin,
                                   cfg.barrier_mu, cfg.barrier_range, terms.TORCH)
    value = _slot_sum(val * active)
    grad = _slot_sum((der * active / d)[..., None] * dc)
    return ff, value, grad


def _slot_sum(x: torch.Tensor) -> torch.Tensor:
    """Sum over the (few) obstacle slots, dim 1, by slices (a reduction over a short middle dim is slow)."""
    if x.shape[1] == 0:
        return x.sum(1)
    out = x[:, 0].clone()
    for k in range(1, x.shape[1]):
        out += x[:, k]
    return out


def _input_barrier(cfg: DLPCConfig, u: torch.Tensor, umax: torch.Tensor):
    """Recentred log barrier −log(1 − s²) per component (s = u/u_max), quadratic beyond input_relax."""
    val, der = terms.input_barrier(u / umax, cfg.input_relax, terms.TORCH)
    return cfg.input_mu * val.sum(1), cfg.input_mu * der / umax


def top_tv(top: torch.Tensor, lam: torch.Tensor, identity_tail: bool) -> torch.Tensor:
    """Mᵀλ [..., 4] for M with position rows ``top`` [..., 2, 4] and heading/speed rows (0, 0, 1, 0),
    (0, 0, 0, 1) (``identity_tail``, the A blocks) or zero (the coupling blocks C); λ [..., 4]."""
    out = top[..., 0, :] * lam[..., 0, None] + top[..., 1, :] * lam[..., 1, None]
    if identity_tail:
        out[..., 2:] += lam[..., 2:]
    return out


@renamed_keywords(tau="dt")
def tail_rows_tv(b_top: torch.Tensor, lam: torch.Tensor, w: torch.Tensor, dt: float) -> torch.Tensor:
    """Bᵀλ [n,2] for B with position rows ``b_top`` [n,2,2] and heading/speed rows (0, −w·dt), (−w·dt, 0)."""
    tail = torch.stack([lam[:, 3], lam[:, 2]], 1) * (-dt * w)[:, None]
    return b_top[:, 0] * lam[:, 0, None] + b_top[:, 1] * lam[:, 1, None] + tail


def top_norm_bound(top: torch.Tensor, identity_tail: bool) -> torch.Tensor:
    """√(‖M‖₁‖M‖∞) ≥ ‖M‖₂ per block (cheap spectral-norm bound) for M as in :func:`top_tv`."""
    a = top.abs()
    col = a[..., 0, :] + a[..., 1, :]
    rows = a[..., 0] + a[..., 1] + a[..., 2] + a[..., 3]
    row = torch.maximum(rows[..., 0], rows[..., 1])
    c01 = torch.maximum(col[..., 0], col[..., 1])
    if identity_tail:
        c23 = torch.maximum(col[..., 2], col[..., 3]) + 1.0
        row = row.clamp_min(1.0)
    else:
        c23 = torch.maximum(col[..., 2], col[..., 3])
    return torch.sqrt(torch.maximum(c01, c23) * row)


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
    dt, lookahead, leader_lookahead : model step [s], look-ahead of point C of the robots and of the leader [m]
        (former keywords and attributes ``tau``, ``offset``, ``leader_offset``: ``DeprecationWarning``)
    umax : [2] input bounds (a_max, ω_max)
    P : [n, 4, 4] terminal weights
    init : initial weights: shared (tensors without the robot axis) or per robot ([n, …]); None:
        :meth:`random_weights` (seeded)
    backend : see :data:`BACKENDS`; :attr:`backend` says which one runs (``"compiled"`` falls back to
        ``"torch"`` at the first call if ``"auto"`` and the C code cannot be built)
    """

    @renamed_keywords(**_FORMER_KEYWORDS, leader_offset="leader_lookahead")
    def __init__(self, cfg: DLPCConfig, nbr: np.ndarray, mask: np.ndarray, a: np.ndarray, b: np.ndarray,
                 dt: float, lookahead: float, leader_lookahead: float, umax: np.ndarray, P: np.ndarray,
                 init: dict[str, torch.Tensor] | None = None, backend: str = "auto",
                 threads: int | None = None) -> None:
        self.threads = threads
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        compilable = not cfg.autodiff and cfg.jacobians == "exact" and nbr.shape[1] <= MAX_COMPILED_SLOTS
        if backend == "compiled" and not compilable:
            raise ValueError("backend='compiled' needs autodiff=False, jacobians='exact' and at most "
                             f"{MAX_COMPILED_SLOTS} neighbour slots (got autodiff={cfg.autodiff}, "
                             f"jacobians={cfg.jacobians!r}, {nbr.shape[1]} slots)")
        self.backend = "compiled" if backend != "torch" and compilable else "torch"
        self._strict = backend == "compiled"
        self.cfg = cfg
        self.n, self.K = nbr.shape
        self.nz = DLPCConfig.feature_size(self.K)
        self.nbr = torch.as_tensor(nbr, dtype=torch.long)
        self.mask = torch.as_tensor(mask, dtype=DTYPE)
        self.a = torch.as_tensor(a, dtype=DTYPE) * self.mask
        self.b = torch.as_tensor(b, dtype=DTYPE)
        self.w = torch.where(self.b > 0, self.b, torch.ones_like(self.b))
        self.g = self.a.sum(1) + self.b
        self._all_slots_real = bool(self.mask.all())
        self.dt, self.lookahead, self.leader_lookahead = float(dt), float(lookahead), float(leader_lookahead)
        self.umax = torch.as_tensor(umax, dtype=DTYPE)
        self.P = torch.as_tensor(P, dtype=DTYPE)
        self.initial = init if init is not None else self.random_weights(cfg, self.K)
        self.failures = torch.zeros(self.n, dtype=torch.long)
        self.steps = 0
        self._packed: np.ndarray | None = None  # the compiled backend's weights [n, WN]; self.W views it
        self._bound: BoundSweep | None = None
        if self.backend == "compiled":
            layout = SweepKernel.weight_layout(self.K)
            self._packed = np.zeros((self.n, layout.total))
            flat = torch.from_numpy(self._packed)
            self.W = {k: flat[:, layout.offset[k]:layout.offset[k] + layout.size[k]].view(self.n, *shape)
                      for k, shape in self._weight_shapes().items()}
        self.load_shared(self.initial)
        # scatter targets of the costate blocks: slot (k, s) of robot k holds a costate of e_{nbr[k,s]}
        self._scatter_index = self.nbr.reshape(-1)

    tau = RenamedAttribute("dt")

    offset = RenamedAttribute("lookahead")

    leader_offset = RenamedAttribute("leader_lookahead")

    # ---- weights
    @staticmethod
    def random_weights(cfg: DLPCConfig, K: int) -> dict[str, torch.Tensor]:
        nz = DLPCConfig.feature_size(K)
        g = torch.Generator().manual_seed(cfg.seed)

        def u(*shape: int) -> torch.Tensor:  # uniform on ±init_scale
            return (torch.rand(*shape, generator=g, dtype=DTYPE) * 2 - 1) * cfg.init_scale

        return {"Wa": u(2, nz), "ba": u(2), "Wc": u(nz, nz), "bc": u(nz),
                "Wx": torch.tensor(cfg.force_init, dtype=DTYPE).reshape(2, 2), "Wcx": torch.zeros(2, 2, dtype=DTYPE)}

    def _weight_shapes(self) -> dict[str, tuple[int, ...]]:
        nz = self.nz
        return {"Wa": (2, nz), "ba": (2,), "Wc": (nz, nz), "bc": (nz,), "Wx": (2, 2), "Wcx": (2, 2)}

    def load_shared(self, weights: dict[str, torch.Tensor]) -> None:
        """Give every robot a copy of the shared weights (or its own row of per-robot weights [n, …])."""
        shapes = self._weight_shapes()
        if set(weights) != set(shapes):
            raise ValueError(f"weights must hold {sorted(shapes)}, got {sorted(weights)}")
        for k, v in weights.items():
            if tuple(v.shape[-len(shapes[k]):]) != shapes[k]:
                raise ValueError(f"weight {k} has shape {tuple(v.shape)}, expected {shapes[k]} per robot")
        if self._packed is not None:  # in place: self.W are views of the packed array
            for k, v in weights.items():
                self.W[k].copy_(self._rows(k, v))
        else:
            self.W = {k: self._rows(k, v).clone() for k, v in weights.items()}

    def _rows(self, name: str, v: torch.Tensor) -> torch.Tensor:
        v = v.to(DTYPE)
        if v.dim() == len(self._weight_shapes()[name]) + 1:  # per robot [n, …]
            return v
        return v.expand(self.n, *v.shape)

    def shared(self) -> dict[str, torch.Tensor]:
        """The team's mean weights (the shared weights after an episode of online learning)."""
        return {k: v.mean(0).clone() for k, v in self.W.items()}

    def _reinit(self, rows: torch.Tensor) -> None:
        for k, v in self.initial.items():
            self.W[k][rows] = self._rows(k, v)[rows]
        self.failures[rows] = 0

    # ---- pieces
    def _errors(self, X, L, d, delta):
        """e [n,4], ∂e_i/∂x_i and ∂e_i/∂x_j by torch.func (the ``autodiff`` path)."""
        return error_jacobians(X, X[self.nbr], L, self.a, self.b, self.w, d, delta)

    def _z(self, e):
        return torch.cat([e, (e[self.nbr] * self.mask[..., None]).reshape(self.n, -1)], 1)

    def _actor(self, sig, ff):
        W = self.W
        return _mv(W["Wa"], sig) + W["ba"] + _mv2(W["Wx"], ff)

    def policy(self, X, L, d, delta, obstacles, omask) -> torch.Tensor:
        """Actor output at the measured state, no learning."""
        bound = self._kernel(obstacles.shape[1])
        if bound is not None:
            bound.load(X, L, None, d, delta, obstacles, omask)
            bound.policy(self._threads())
            return torch.from_numpy(bound.u0.copy())
        X, L, d, delta, obstacles, omask = _tensors(X, L, d, delta, obstacles, omask)
        e = local_error_batch(X, X[self.nbr], L, self.a, self.b, self.w, d, delta)
        ff = self._obstacles(X, obstacles, omask)[0]
        return self._actor(torch.tanh(self._z(e) / 2), ff)

    # ---- the sweep
    def control_step(self, X0, L0, UL, d, delta, obstacles, omask, learn: bool = True, max_restarts: int = 3):
        """One control step: the learning sweep (if ``learn``), then the actor output u_i(0) [n,2].

        Inputs (NumPy arrays or tensors, float64): X0 [n,4] the measured states, L0 [n,4] the leader
        estimates, UL [n,2] the leader's input estimates, d [n,K,2] Δ_i − Δ_j per slot, delta [n,2]
        Δ_i, obstacles [n,M,3] (centre, safe radius) and their mask omask [n,M]."""
        if self._kernel(obstacles.shape[1]) is not None:  # no torch operation on this path
            return self._control_step(X0, L0, UL, d, delta, obstacles, omask, learn, max_restarts)
        with torch.inference_mode():
            return self._control_step(X0, L0, UL, d, delta, obstacles, omask, learn, max_restarts)

    def _control_step(self, X0, L0, UL, d, delta, obstacles, omask, learn, max_restarts):
        if not learn:
            return self.policy(X0, L0, d, delta, obstacles, omask), None
        cfg = self.cfg
        retries = reinits = clamped = 0
        raw_a = raw_c = 0.0
        for attempt in range(max_restarts + 1):
            gmax_a, gmax_c, cost, failed, u0 = self._sweep(X0, L0, UL, d, delta, obstacles, omask)
            raw_a, raw_c = max(raw_a, self._last_raw[0]), max(raw_c, self._last_raw[1])
            clamped += self._last_raw[2]
            broken = self._broken()
            if broken.any():  # a diverged learner is re-initialised at once (counted)
                rows = torch.from_numpy(np.flatnonzero(broken))
                reinits += int(rows.numel())
                self._reinit(rows)
                failed = failed | broken
            if not failed.any():
                break
            u0 = None  # the weights may change again: the actor is evaluated after the loop
            retries += 1
            self.failures += torch.from_numpy(failed).long()
            over = torch.nonzero(self.failures >= cfg.max_failures).reshape(-1)
            if over.numel():
                reinits += int(over.numel())
                self._reinit(over)
        self.steps += 1
        if u0 is None:
            u0 = self.policy(X0, L0, d, delta, obstacles, omask)
        u = u0.numpy()
        if not np.isfinite(u).all():
            u0 = torch.from_numpy(np.where(np.isfinite(u), u, 0.0))
        return u0, StepMonitor(gmax_a, gmax_c, cost if math.isfinite(cost) else math.inf, retries, reinits,
                               raw_a, raw_c, clamped)

    def _broken(self) -> np.ndarray:
        """[n] bool: robots with a non-finite weight (a row is non-finite iff its sum is, barring a
        finite overflow, which is broken anyway)."""
        if self._packed is not None:
            return ~np.isfinite(self._packed.sum(1))
        return ~torch.stack([torch.isfinite(v.reshape(self.n, -1).sum(1)) for v in self.W.values()]).all(0).numpy()

    def _blocks(self, X, u, L, UL, e, Js, d, delta, frozen):
        """One predicted step: x⁺, leader⁺, e⁺, the position rows of A [n,2,4] and B [n,2,2], the
        products λ ↦ C_ijᵀλ [n,K,4] of the coupling blocks, the norm bound of the position rows J of
        ∂x⁺/∂x·(∂e/∂x)⁻¹ [n] (C_ij = a_ij R(θ_i⁺)J_j), rows 0–1 of (∂e/∂x)⁻¹ now [n,2,4] and at the
        next point (a callable), and ∂e⁺/∂x⁺ (torch.func only; None otherwise)."""
        cfg, dt, D = self.cfg, self.dt, self.lookahead
        Ln = _model_batch(L, UL, dt, self.leader_lookahead)
        if frozen is not None:  # jacobians="approx": the blocks of the measured state, held
            Xn = _model_batch(X, u, dt, D)
            en = local_error_batch(Xn, Xn[self.nbr], Ln, self.a, self.b, self.w, d, delta)
            return (Xn, Ln, en, *frozen)
        if cfg.autodiff:
            Xn, jx, ju = model_jacobians(X, u, dt, D)
            en, Jsn, Jnn = self._errors(Xn, Ln, d, delta)
            Einv = torch.linalg.inv(Js)
            JxE = _mm(jx, Einv)
            C = _mm(Jnn, JxE[self.nbr])[:, :, :2]
            return (Xn, Ln, en, _mm(Jsn, JxE)[:, :2], _mm(Jsn, ju)[:, :2],
                    lambda lam: top_tv(C, lam[:, None, :], False), top_norm_bound(JxE[:, :2], False), Einv[:, :2],
                    lambda: torch.linalg.inv(Jsn)[:, :2, :], Jsn)
        Xn = _model_batch(X, u, dt, D)
        en = local_error_batch(Xn, Xn[self.nbr], Ln, self.a, self.b, self.w, d, delta)
        A, B, J = error_space_blocks(X, u, e, en, Xn[:, 2], self.g, self.w, dt, D)
        cn, sn = torch.cos(Xn[:, 2]), torch.sin(Xn[:, 2])
        Jn = J[self.nbr]                                                  # [n,K,2,4]

        def coupling_tv(lam):  # C_ijᵀλ = a_ij J_jᵀ R(θ_i⁺)ᵀλ_pos, never forming C [n,K,4]
            m0 = self.a * (cn * lam[:, 0] - sn * lam[:, 1])[:, None]
            m1 = self.a * (sn * lam[:, 0] + cn * lam[:, 1])[:, None]
            return Jn[:, :, 0] * m0[..., None] + Jn[:, :, 1] * m1[..., None]

        C = coupling_tv
        Etop = _einv_top(X[:, 2], e, self.g, self.w)
        return (Xn, Ln, en, A, B, C, top_norm_bound(J, False), Etop,
                lambda: _einv_top(Xn[:, 2], en, self.g, self.w), None)

    def _critic(self, sigma: torch.Tensor, force: torch.Tensor) -> torch.Tensor:
        """λ̂ [n,nz] at features ``sigma`` [n,nz] and body-frame force ``force`` [n,2]."""
        W = self.W
        lam = _mv_stacked(W["Wc"], sigma) + W["bc"]
        lam[:, :2] += _mv2(W["Wcx"], force)
        return lam

    def _obstacles(self, X, obstacles, omask):
        if self.cfg.safe:
            return _obstacle_terms(self.cfg, X, obstacles, omask)
        z2 = torch.zeros(self.n, 2, dtype=DTYPE)
        return z2, torch.zeros(self.n, dtype=DTYPE), z2

    # ---- the compiled backend
    def _kernel(self, M: int) -> BoundSweep | None:
        """The compiled sweep bound to this team for M obstacle slots, or None (torch) if not in use or
        not buildable."""
        if self.backend != "compiled":
            return None
        bound = self._bound
        if bound is not None and bound.kernel.M == M:
            return bound
        cfg = self.cfg
        kern = sweep_kernel(self.K, int(M), cfg.safe, cfg.coupling, cfg.enforce_monitors)
        if kern is None:
            if self._strict:
                raise RuntimeError("backend='compiled': the DLPC sweep could not be compiled (see the log)")
            self.backend = "torch"
            return None
        statics = {"a": self.a, "mask": self.mask, "b": self.b, "w": self.w, "g": self.g, "P": self.P}
        self._bound = kern.bind(self._packed, self.nbr.numpy(), {k: v.numpy() for k, v in statics.items()},
                                SweepKernel.parameters(cfg, self.dt, self.lookahead, self.leader_lookahead,
                                                       self.umax.numpy()), np.array(cfg.discounts))
        return self._bound

    def _threads(self) -> int:
        """Threads of the compiled sweep: :func:`wmr_infra.native.resolve_threads` of the asked
        count for teams of :data:`PARALLEL_MIN_ROBOTS` or more, 1 below."""
        return resolve_threads(self.threads) if self.n >= PARALLEL_MIN_ROBOTS else 1

    def _compiled_sweep(self, bound: BoundSweep, X0, L0, UL, d, delta, obstacles, omask):
        bound.load(X0, L0, UL, d, delta, obstacles, omask)
        bound.sweep(self._threads())
        mon = bound.mon
        mx = mon.max(0)
        self._last_raw = (float(mx[0]), float(mx[1]), int(round(float(mon[:, 4].sum()))))
        cost = float(bound.cost.sum()) / self.n  # the mean (np.mean costs ≈ 4 µs on small teams)
        return float(mx[2]), float(mx[3]), cost, bound.failed > 0.5, torch.from_numpy(bound.u0.copy())

    def _sweep(self, X0, L0, UL, d, delta, obstacles, omask):
        kern = self._kernel(obstacles.shape[1])
        if kern is not None:
            return self._compiled_sweep(kern, X0, L0, UL, d, delta, obstacles, omask)
        X0, L0, UL, d, delta, obstacles, omask = _tensors(X0, L0, UL, d, delta, obstacles, omask)
        cfg, N = self.cfg, self.cfg.horizon
        X, L = X0, L0
        e, Js, _ = self._errors(X, L, d, delta) if cfg.autodiff else (
            local_error_batch(X, X[self.nbr], L, self.a, self.b, self.w, d, delta), None, None)
        ff, bval, bgrad = self._obstacles(X, obstacles, omask)
        failed = torch.zeros(self.n, dtype=torch.bool)
        cost = torch.zeros(self.n, dtype=DTYPE)
        frozen = None
        z = self._z(e)
        sig = torch.tanh(z / 2)
        lam_hat = self._critic(sig, ff)
        mon = torch.zeros(5, dtype=DTYPE)  # raw Γ_a, raw Γ_c, Γ_a, Γ_c maxima, clamped updates
        step = self._predict_step
        for t in range(N):
            disc = torch.tensor(cfg.discounts[t], dtype=DTYPE)
            (X, L, e, Js, z, sig, ff, bval, bgrad, lam_hat, cost, failed, mon_t, blocks) = step(
                t == N - 1, disc, X, L, UL, e, Js, z, sig, ff, bval, bgrad, lam_hat, cost, failed,
                d, delta, obstacles, omask, frozen)
            if cfg.jacobians == "approx" and frozen is None:
                frozen = blocks
            mon = torch.cat([torch.maximum(mon[:4], mon_t[:4]), mon[4:] + mon_t[4:]])
        cost += cfg.discounts[N] * (e * _mv(self.P, e)).sum(1)
        m = mon.tolist()
        self._last_raw = (m[0], m[1], int(m[4]))
        return m[2], m[3], float(cost.mean()), failed.numpy(), None

    def _predict_step(self, last, disc, X, L, UL, e, Js, z, sig, ff, bval, bgrad, lam_hat, cost, failed,
                      d, delta, obstacles, omask, frozen):
        """One predicted step of the sweep for the whole team: the model step, the exchange, one actor
        and one critic update per robot (in place on ``self.W``). Tensors only in and out (so that it
        can be compiled); ``mon`` = [raw Γ_a, raw Γ_c, Γ_a, Γ_c] maxima and the clamped-update count."""
        cfg, n, K, W = self.cfg, self.n, self.K, self.W
        slot_mask = None if self._all_slots_real else self.mask[..., None, None]
        g = cfg.gamma
        u = self._actor(sig, ff)
        ub_val, ub_grad = _input_barrier(cfg, u, self.umax)
        Xn, Ln, en, A, B, C, normJ, Etop, Etop_next, Jsn = self._blocks(X, u, L, UL, e, Js, d, delta, frozen)
        blocks = (A, B, C, normJ, Etop, lambda: Etop, Jsn)
        failed = failed | (en.abs() > cfg.error_bound).any(1)
        An = A[self.nbr] if slot_mask is None else A[self.nbr] * slot_mask
        ffn, bvaln, bgradn = self._obstacles(Xn, obstacles, omask)
        zn = self._z(en)
        sign = torch.tanh(zn / 2)
        if last:
            lam = torch.zeros(n, K + 1, 4, dtype=DTYPE)
            own = 2 * _mv(self.P, en)
            if cfg.safe:  # the barrier of the terminal state, mapped to e_i(N)
                own = own + _t2v(Etop_next(), bgradn)
            lam[:, 0] = own
            lam_next = None
        else:  # λ̂ at the next point: the costate Λ(t+1)
            lam_next = self._critic(sign, ffn)
            lam = lam_next.reshape(n, K + 1, 4)
        # costates of e_i held by i itself and by every robot that has i in a slot
        lam_e = lam[:, 0].clone()
        slots = lam[:, 1:] if slot_mask is None else lam[:, 1:] * self.mask[..., None]
        lam_e.index_add_(0, self._scatter_index, slots.reshape(-1, 4))
        delta_a = 2 * cfg.r * u + ub_grad + g * tail_rows_tv(B, lam_e, self.w, self.dt)
        # critic target λ^d = 2Qz + γFᵀΛ(t+1) (+ the barrier's gradient on the own block)
        ftl0 = top_tv(A, lam[:, 0], True)
        ftlk = top_tv(An, lam[:, 1:], True)
        if cfg.coupling:  # the neighbour's error acts on e_i⁺ through C_ij (the description's F_i)
            ftlk = ftlk + C(lam[:, 0])
        target = 2 * cfg.q * z + g * torch.cat([ftl0, ftlk.reshape(n, -1)], 1)
        if cfg.safe:
            target[:, :4] += _t2v(Etop, bgrad)
        eps = lam_hat - target
        # monitors (before the updates, with the features they use)
        s2, sn2, cross = (sig * sig).sum(1), (sign * sign).sum(1), (sig * sign).sum(1)
        Fn = normA = top_norm_bound(A, True)
        if K:  # ‖C_ij‖ = a_ij‖R(θ_i⁺)J_j‖ ≤ a_ij·bound(J_j); a neighbour's A_j: its own bound, gathered
            nbr_bound = torch.maximum(self.a * normJ[self.nbr], normA[self.nbr] * self.mask)
            Fn = torch.maximum(Fn, nbr_bound.amax(1))
        Fn = Fn * math.sqrt(K + 1)  # block bound: ‖F‖₂ ≤ √(K+1)·max block bound per block row/col
        gamma_c = cfg.alpha_c * (s2 - 2 * cross.abs() * Fn + sn2 + Fn * Fn)
        gamma_a = cfg.r * cfg.alpha_a * s2
        raw = torch.stack([gamma_a.max(), gamma_c.max()])
        if cfg.enforce_monitors:  # shrink this update's rate where Γ would reach 1
            sa = torch.clamp(cfg.monitor_cap / gamma_a.clamp_min(1e-300), max=1.0)
            sc = torch.clamp(cfg.monitor_cap / gamma_c.clamp_min(1e-300), max=1.0)
            clamped = ((sa < 1).sum() + (sc < 1).sum()).to(DTYPE)
            gamma_a, gamma_c = gamma_a * sa, gamma_c * sc
            la, lc = (cfg.alpha_a * sa)[:, None], (cfg.alpha_c * sc)[:, None]
        else:
            clamped = torch.zeros((), dtype=DTYPE)
            la, lc = cfg.alpha_a, cfg.alpha_c
        mon = torch.stack([raw[0], raw[1], gamma_a.max(), gamma_c.max(), clamped])
        # one actor and one critic update
        step_a = la * delta_a
        W["Wa"] -= step_a[..., None] * sig[:, None, :]
        W["ba"] -= step_a
        step_c = lc * eps
        W["Wc"].addcmul_(step_c[:, :, None], sig[:, None, :], value=-1.0)
        W["bc"] -= step_c
        # λ̂ at the next point after this update: one critic evaluation per predicted step
        lam_hat_next = None if lam_next is None else lam_next - step_c * (1.0 + cross[:, None])
        if cfg.safe:
            W["Wx"] -= cfg.alpha_x * delta_a[..., None] * ff[:, None, :]
            W["Wcx"] -= cfg.alpha_cx * eps[:, :2, None] * ff[:, None, :]
            if lam_hat_next is not None:
                lam_hat_next[:, :2] -= cfg.alpha_cx * eps[:, :2] * (ff * ffn).sum(1, keepdim=True)
        cost = cost + disc * (cfg.q * (z * z).sum(1) + cfg.r * (u * u).sum(1) + ub_val + bval)
        return (Xn, Ln, en, Jsn, zn, sign, ffn, bvaln, bgradn, lam_hat_next, cost, failed, mon, blocks)


def _tensors(*arrays):
    """float64 tensors of NumPy arrays or tensors (no copy where possible)."""
    return tuple(torch.as_tensor(a, dtype=DTYPE) for a in arrays)


def local_error_batch(X, Xn, L, a, b, w, d, delta):
    """Batched e [n,4] without Jacobians."""
    pi = X[:, :2]
    pos = (a[..., None] * (Xn[..., :2] - pi[:, None] + d)).sum(1) + b[:, None] * (L[:, :2] + delta - pi)
    c, s = torch.cos(X[:, 2]), torch.sin(X[:, 2])
    dth = L[:, 2] - X[:, 2]
    return torch.stack([c * pos[:, 0] + s * pos[:, 1], -s * pos[:, 0] + c * pos[:, 1],
                        w * torch.atan2(torch.sin(dth), torch.cos(dth)), w * (L[:, 3] - X[:, 3])], 1)
