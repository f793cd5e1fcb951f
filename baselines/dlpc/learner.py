"""The batched DLPC learner: every robot's actor-critic, one receding-horizon sweep per control step.

All tensors are float64 and shaped ``[robots, …]``; neighbours are reached by index gathers
(``x[nbr]``: robot i reads what its in-neighbours broadcast) and scatters (``index_add_``: the
costates of e_i held by i's out-neighbours flow back to i). There is no Python loop over robots:
one predicted step of the whole team is a fixed handful of batched operations, so the work grows
linearly with the team. The per-robot maths is :mod:`~baselines.dlpc.maths` (shared with the
compiled sweep of :mod:`~baselines.dlpc.kernel`), called on components of shape [n].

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

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch.func import jacrev, vmap

from formation_env._deprecation import RenamedAttribute, renamed_keywords, warn_renamed
from formation_env.dynamics import PARALLEL_MIN_BATCH
from formation_env.numbers import check_choice
from wmr_infra.native import resolve_threads

from . import maths, terms
from .config import DLPCConfig
from .kernel import MAX_COMPILED_SLOTS, BoundSweep, SweepKernel, sweep_kernel

__all__ = ["model_step", "local_error", "model_jacobians", "error_jacobians", "local_error_batch", "error_space_blocks",
           "top_tv", "tail_rows_tv", "top_norm_bound", "TeamLearner", "StepMonitor",
           "riccati_solution", "riccati_weights", "linearised_error_model", "BACKENDS", "check_backend"]

DTYPE = torch.float64
PARALLEL_MIN_ROBOTS = PARALLEL_MIN_BATCH
"""Smallest team whose compiled sweep runs on torch's intra-op thread count (1 thread below; the
simulator's threshold)."""
BACKENDS = ("native", "torch")
"""``"native"``: the compiled sweep (:mod:`~baselines.dlpc.kernel`, CasADi-generated C compiled once) where
the options allow it (``autodiff=False``, ``jacobians="exact"``, at most :data:`MAX_COMPILED_SLOTS`
neighbour slots) and a C compiler is found, else the torch learner (logged); ``"torch"``: always the
torch learner. Both compute the same numbers (tested to round-off)."""
FORMER_BACKENDS = {"auto": "native", "compiled": "native"}
"""Former values of ``backend`` and their new names (accepted with a ``DeprecationWarning``)."""

logger = logging.getLogger(__name__)


def check_backend(backend: str, *, owner: str | None = None, stacklevel: int = 2) -> str:
    """``backend`` if it is one of :data:`BACKENDS`, else ``ValueError``; a former value
    (:data:`FORMER_BACKENDS`) warns (``DeprecationWarning``, ``stacklevel`` as for
    :func:`~formation_env._deprecation.warn_renamed`) and gives its new name."""
    if isinstance(backend, str) and backend in FORMER_BACKENDS:
        new = FORMER_BACKENDS[backend]
        warn_renamed(f"backend={backend!r}", f"backend={new!r}", stacklevel=stacklevel + 1)
        return new
    return check_choice(owner, "backend", backend, BACKENDS)


# ------------------------------------------------------------------------------- per-robot maths
_FORMER_KEYWORDS = {"tau": "dt", "offset": "lookahead"}
"""The former keywords of the model functions below (still accepted, with a ``DeprecationWarning``)."""


def _parts(x: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The components of ``x`` along its last axis (the entries of :mod:`~baselines.dlpc.maths`)."""
    return x.unbind(-1)


def _block_rows(m: torch.Tensor) -> list[tuple[torch.Tensor, ...]]:
    """The entries of blocks ``m`` [..., r, c] as r rows of c components [...]."""
    return [r.unbind(-1) for r in m.unbind(-2)]


def _stack(parts) -> torch.Tensor:
    """A vector [..., c] from its components [...] (the inverse of :func:`_parts`)."""
    return torch.stack(tuple(parts), -1)


def _block(rows) -> torch.Tensor:
    """Blocks [..., r, c] from r rows of c components [...] (a plain number: that entry for every robot)."""
    like = next(v for r in rows for v in r if isinstance(v, torch.Tensor))
    flat = [v if isinstance(v, torch.Tensor) else torch.full_like(like, v) for r in rows for v in r]
    return torch.stack(flat, -1).unflatten(-1, (len(rows), len(rows[0])))


@renamed_keywords(**_FORMER_KEYWORDS)
def model_step(x: torch.Tensor, u: torch.Tensor, dt: float, lookahead: float) -> torch.Tensor:
    """One Euler step of ``dt`` [s] of the unicycle with a speed state, point C ``lookahead`` [m]
    ahead of the axle (:func:`~baselines.dlpc.maths.model_step`): one robot, x (4,), u (2,), or a batch,
    x [n,4], u [n,2]."""
    return _stack(maths.model_step(_parts(x), _parts(u), dt, lookahead, terms.TORCH))


def local_error(xi: torch.Tensor, xn: torch.Tensor, xl: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
                w: torch.Tensor, d: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """e_i (4,) of one robot from its state (4,), its K neighbours' states (K, 4) and its leader estimate (4,)
    (:func:`~baselines.dlpc.maths.local_error`); batched: [n,4] from xi [n,4], xn [n,K,4], xl [n,4],
    a [n,K], b and w [n], d [n,K,2], delta [n,2]."""
    consensus = (a[..., None] * (xn[..., :2] - xi[..., None, :2] + d)).sum(-2)
    return _stack(maths.local_error(_parts(xi), _parts(consensus), _parts(xl), b, w, _parts(delta), terms.TORCH))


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
    """Rows 0–1 of (∂e_i/∂x_i)⁻¹ [n,2,4] in closed form (:func:`~baselines.dlpc.maths.einv_top`)."""
    return _block(maths.einv_top(th, _parts(e), g, w, terms.TORCH))


@renamed_keywords(**_FORMER_KEYWORDS)
def error_space_blocks(X: torch.Tensor, u: torch.Tensor, e: torch.Tensor, en: torch.Tensor, thn: torch.Tensor,
                       g: torch.Tensor, w: torch.Tensor, dt: float, lookahead: float):
    """Rows 0–1 of A_i [n,2,4], of B_i [n,2,2] and of ∂x_i⁺/∂x_i·(∂e_i/∂x_i)⁻¹ [n,2,4], in closed form
    (:func:`~baselines.dlpc.maths.error_space_blocks`).

    The same values as the chain rule through :func:`model_jacobians` and :func:`error_jacobians`
    (tested), without a matrix inverse or a product; the heading and speed rows of A and B are
    constant (see :func:`top_tv`, :func:`tail_rows_tv`), so only the position rows are returned.
    ``X`` [n,4], ``u`` [n,2] and ``e`` [n,4] at the current point, ``en`` [n,4], ``thn`` (θ⁺) [n] at
    the next; ``g`` = Σ_j a_ij + b_i, ``w`` the heading/speed weight [n]; ``dt`` [s], ``lookahead`` [m].
    """
    A, B, J = maths.error_space_blocks(_parts(X), _parts(u), _parts(e), _parts(en), thn, g, w, dt, lookahead,
                                       terms.TORCH)
    return _block(A), _block(B), _block(J)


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
    W = {name: torch.zeros(n, *shape, dtype=DTYPE) for name, shape in DLPCConfig.weight_shapes(k).items()}
    W["Wa"][:, :, :4] = _own_actor_block(K)
    W["Wc"][:, :4, :4] = torch.as_tensor(4.0 * P, dtype=DTYPE)
    eye = 4.0 * cfg.q * torch.eye(4, dtype=DTYPE)
    for s in range(k):
        block = slice(4 * (s + 1), 4 * (s + 2))
        W["Wc"][:, block, block] = torch.as_tensor(mask[:, s], dtype=DTYPE)[:, None, None] * eye
    W["Wx"][:] = torch.tensor(cfg.force_init, dtype=DTYPE).reshape(2, 2)
    return W


def _own_actor_block(K: np.ndarray) -> torch.Tensor:
    """The actor's own block [n,2,4] for u ≈ −K_i e_i through σ(z) ≈ z/2, from the gains K [n,2,4]."""
    return torch.as_tensor(-2.0 * K, dtype=DTYPE)


def own_gain_weights(shared: dict[str, torch.Tensor], K: np.ndarray, sign: float = 1.0) -> dict[str, torch.Tensor]:
    """Per-robot weights [n, …] from ``shared`` (one set, or a row per robot) whose own block of W_a
    is a residual over each robot's Riccati block (from its gains K [n,2,4]): that block added;
    ``sign=-1``: the inverse (per-robot weights to residuals)."""
    n, dims = K.shape[0], {k: len(shape) for k, shape in DLPCConfig.weight_shapes(0).items()}
    W = {}
    for name, v in shared.items():
        v = torch.as_tensor(v, dtype=DTYPE)
        W[name] = (v if v.ndim > dims[name] else v.expand(n, *v.shape)).clone()
    W["Wa"][:, :, :4] += sign * _own_actor_block(K)
    return W


# ------------------------------------------------------------------------------- safe terms
def _obstacle_terms(cfg: DLPCConfig, x: torch.Tensor, obstacles: torch.Tensor, omask: torch.Tensor):
    """Force field in the body frame [n,2], stage barrier value [n] and its position gradient [n,2]
    (:func:`~baselines.dlpc.maths.obstacle_slot`, summed over the slots).

    ``obstacles`` [n,M,3]: centre (x, y) [m] and safe radius d_safe,k [m] of each slot; ``omask`` [n,M].
    """
    p = {k: getattr(cfg, k) for k in maths.OBSTACLE_PARAMS}
    f, val, grad = maths.obstacle_slot(x[:, None, 0] - obstacles[..., 0], x[:, None, 1] - obstacles[..., 1],
                                       obstacles[..., 2], omask, p, terms.TORCH)
    fx, fy, value, gx, gy = _parts(_slot_sum(_stack([*f, val, *grad])))  # one sum over the slots [n,M,5]
    ff = _stack(maths.body_frame(torch.cos(x[:, 2]), torch.sin(x[:, 2]), (-fx, -fy)))
    return ff, value, _stack((gx, gy))


def _slot_sum(x: torch.Tensor) -> torch.Tensor:
    """Sum over the (few) obstacle slots, dim 1, by slices (a reduction over a short middle dim is slow)."""
    if x.shape[1] == 0:
        return x.sum(1)
    out = x[:, 0].clone()
    for k in range(1, x.shape[1]):
        out += x[:, k]
    return out


def _input_barrier(cfg: DLPCConfig, u: torch.Tensor, umax: torch.Tensor):
    """Input barrier [n] and its gradient [n,2] (:func:`~baselines.dlpc.maths.input_barrier`); u [n,2], umax [2]."""
    val, grad = maths.input_barrier(_parts(u), _parts(umax), cfg.input_mu, cfg.input_relax, terms.TORCH)
    return val, _stack(grad)


def top_tv(top: torch.Tensor, lam: torch.Tensor, identity_tail: bool) -> torch.Tensor:
    """Mᵀλ [..., 4] for M with position rows ``top`` [..., 2, 4] and heading/speed rows (0, 0, 1, 0),
    (0, 0, 0, 1) (``identity_tail``, the A blocks) or zero (the coupling blocks C); λ [..., 4]
    (:func:`~baselines.dlpc.maths.top_tv`)."""
    return _stack(maths.top_tv(_block_rows(top), _parts(lam), identity_tail))


@renamed_keywords(tau="dt")
def tail_rows_tv(b_top: torch.Tensor, lam: torch.Tensor, w: torch.Tensor, dt: float) -> torch.Tensor:
    """Bᵀλ [n,2] for B with position rows ``b_top`` [n,2,2] and heading/speed rows (0, −w·dt), (−w·dt, 0)
    (:func:`~baselines.dlpc.maths.tail_rows_tv`); λ [n,4], w [n], dt [s]."""
    return _stack(maths.tail_rows_tv(_block_rows(b_top), _parts(lam), w, dt))


def top_norm_bound(top: torch.Tensor, identity_tail: bool) -> torch.Tensor:
    """√(‖M‖₁‖M‖∞) ≥ ‖M‖₂ per block [...] (cheap spectral-norm bound) for M as in :func:`top_tv`
    (:func:`~baselines.dlpc.maths.norm_bound`)."""
    return maths.norm_bound(_block_rows(top), identity_tail, terms.TORCH)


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


@dataclass
class SweepState:
    """The torch sweep at one predicted point t, every robot at once (n robots, nz = 4(K + 1) features).

    ``states``, ``leaders`` [n,4]: the predicted x_i(t) = (p_x, p_y, θ, v) and leader estimates;
    ``errors`` [n,4]: e_i(t); ``error_jacobians`` [n,4,4]: ∂e_i/∂x_i (``autodiff`` only, else None);
    ``z``, ``sigma`` [n,nz]: the features z_i(t) and σ(z_i) = tanh(z_i/2); ``force`` [n,2]: the
    body-frame force field; ``barrier`` [n], ``barrier_grad`` [n,2]: the stage barrier and its position
    gradient; ``lam_hat`` [n,nz]: the critic's λ̂_i(t) (None after the last step); ``cost`` [n]: the
    discounted cost so far; ``failed`` [n] bool: a predicted error left ±``error_bound``; ``monitors`` [5]:
    the maxima so far of raw Γ_a, raw Γ_c, Γ_a, Γ_c and the count of rate-shrunk updates; ``frozen``: with
    ``jacobians="approx"`` the blocks of the measured state (:meth:`TeamLearner._blocks`), held, else None.
    """

    states: torch.Tensor
    leaders: torch.Tensor
    errors: torch.Tensor
    error_jacobians: torch.Tensor | None
    z: torch.Tensor
    sigma: torch.Tensor
    force: torch.Tensor
    barrier: torch.Tensor
    barrier_grad: torch.Tensor
    lam_hat: torch.Tensor | None
    cost: torch.Tensor
    failed: torch.Tensor
    monitors: torch.Tensor
    frozen: tuple | None = None


@dataclass(frozen=True)
class SweepInputs:
    """What a control step's sweep holds fixed over the horizon: the leader's input estimates ``UL``
    [n,2], the offsets d_ij = Δ_i − Δ_j per slot ``d`` [n,K,2] and Δ_i ``delta`` [n,2] [m], the obstacle
    slots ``obstacles`` [n,M,3] (centre [m], safe radius [m]) and their mask ``omask`` [n,M]."""

    UL: torch.Tensor
    d: torch.Tensor
    delta: torch.Tensor
    obstacles: torch.Tensor
    omask: torch.Tensor


# ------------------------------------------------------------------------------- the team
def _monitor(gmax_a: float, gmax_c: float, cost: float, retries: int, reinits: int, raw_a: float, raw_c: float,
             clamped: int) -> StepMonitor:
    """A control step's monitor (a non-finite mean cost counted as inf)."""
    return StepMonitor(gmax_a, gmax_c, cost if math.isfinite(cost) else math.inf, retries, reinits, raw_a, raw_c,
                       clamped)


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
    backend : ``"native"`` (default) or ``"torch"``, see :data:`BACKENDS` (former values ``"auto"``,
        ``"compiled"``: ``"native"``, with a ``DeprecationWarning``); :attr:`backend` says which one runs
        (``"native"`` becomes ``"torch"`` where the options rule the compiled sweep out, or at the first
        call if the C code cannot be built)
    threads : threads of the compiled sweep for teams of :data:`PARALLEL_MIN_ROBOTS` robots or more (None:
        :func:`wmr_infra.native.default_threads`)
    """

    @renamed_keywords(**_FORMER_KEYWORDS, leader_offset="leader_lookahead")
    def __init__(self, cfg: DLPCConfig, nbr: np.ndarray, mask: np.ndarray, a: np.ndarray, b: np.ndarray,
                 dt: float, lookahead: float, leader_lookahead: float, umax: np.ndarray, P: np.ndarray,
                 init: dict[str, torch.Tensor] | None = None, backend: str = "native",
                 threads: int | None = None) -> None:
        self.threads = threads
        backend = check_backend(backend, owner="TeamLearner", stacklevel=3)  # (1: here, 2: renamed_keywords)
        compilable = not cfg.autodiff and cfg.jacobians == "exact" and nbr.shape[1] <= MAX_COMPILED_SLOTS
        if backend == "native" and not compilable:
            logger.info("DLPC: the torch learner runs: the compiled sweep needs autodiff=False, jacobians='exact' "
                        "and at most %d neighbour slots (got autodiff=%s, jacobians=%r, %d slots)",
                        MAX_COMPILED_SLOTS, cfg.autodiff, cfg.jacobians, nbr.shape[1])
        self.backend = "native" if backend == "native" and compilable else "torch"
        self.cfg = cfg
        self.n, self.K = nbr.shape
        self.nz = DLPCConfig.feature_size(self.K)
        self._shapes = DLPCConfig.weight_shapes(self.K)
        self.nbr = torch.as_tensor(nbr, dtype=torch.long)
        self.mask = torch.as_tensor(mask, dtype=DTYPE)
        self.a = torch.as_tensor(a, dtype=DTYPE) * self.mask
        self.b = torch.as_tensor(b, dtype=DTYPE)
        self.w = torch.where(self.b > 0, self.b, torch.ones_like(self.b))
        self.g = self.a.sum(1) + self.b
        self._all_slots_real = bool(self.mask.all())
        self._graph = (self.mask, self.a, self.b, self.g)  # the links of the graph, all up
        self.dt, self.lookahead, self.leader_lookahead = float(dt), float(lookahead), float(leader_lookahead)
        self.umax = torch.as_tensor(umax, dtype=DTYPE)
        self.P = torch.as_tensor(P, dtype=DTYPE)
        self.initial = init if init is not None else self.random_weights(cfg, self.K)
        self.failures = torch.zeros(self.n, dtype=torch.long)
        self.steps = 0
        self._packed: np.ndarray | None = None  # the compiled sweep's weights [n, WN]; self.W views it
        self._bound: BoundSweep | None = None
        if self.backend == "native":
            layout = SweepKernel.weight_layout(self.K)
            self._packed = np.zeros((self.n, layout.total))
            flat = torch.from_numpy(self._packed)
            self.W = {k: flat[:, layout.offset[k]:layout.offset[k] + layout.size[k]].view(self.n, *shape)
                      for k, shape in self._shapes.items()}
        self.load_shared(self.initial)
        # scatter targets of the costate blocks: slot (k, s) of robot k holds a costate of e_{nbr[k,s]}
        self._scatter_index = self.nbr.reshape(-1)

    tau = RenamedAttribute("dt")

    offset = RenamedAttribute("lookahead")

    leader_offset = RenamedAttribute("leader_lookahead")

    # ---- weights
    @staticmethod
    def random_weights(cfg: DLPCConfig, K: int) -> dict[str, torch.Tensor]:
        """Shared weights for K neighbour slots: actor and critic U(−init_scale, init_scale) (seeded by
        ``cfg.seed``), W_x = ``cfg.force_init``, W_cx = 0."""
        shapes = DLPCConfig.weight_shapes(K)
        g = torch.Generator().manual_seed(cfg.seed)
        weights = {k: (torch.rand(*shapes[k], generator=g, dtype=DTYPE) * 2 - 1) * cfg.init_scale
                   for k in ("Wa", "ba", "Wc", "bc")}  # (drawn in this order)
        weights["Wx"] = torch.tensor(cfg.force_init, dtype=DTYPE).reshape(shapes["Wx"])
        weights["Wcx"] = torch.zeros(shapes["Wcx"], dtype=DTYPE)
        return weights

    def load_shared(self, weights: dict[str, torch.Tensor]) -> None:
        """Give every robot a copy of the shared weights (or its own row of per-robot weights [n, …])."""
        shapes = self._shapes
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
        if v.dim() == len(self._shapes[name]) + 1:  # per robot [n, …]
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

    def _feedforward(self, UL: torch.Tensor) -> torch.Tensor | float:
        """The part u_L of the input that the actor does not give (``DLPCConfig.feedforward``)."""
        return UL if self.cfg.feedforward else 0.0

    def policy(self, X, L, UL, d, delta, obstacles, omask) -> torch.Tensor:
        """The input at the measured state (the actor's output plus the leader's input estimate ``UL``
        [n,2] with ``DLPCConfig.feedforward``), no learning."""
        bound = self._kernel(obstacles.shape[1])
        if bound is not None:
            bound.load(X, L, UL, d, delta, obstacles, omask)
            bound.policy(self._threads())
            return torch.from_numpy(bound.u0.copy())
        X, L, UL, d, delta, obstacles, omask = _tensors(X, L, UL, d, delta, obstacles, omask)
        e = local_error_batch(X, X[self.nbr], L, self.a, self.b, self.w, d, delta)
        ff = self._obstacles(X, obstacles, omask)[0]
        return self._actor(torch.tanh(self._z(e) / 2), ff) + self._feedforward(UL)

    # ---- the sweep
    def control_step(self, X0, L0, UL, d, delta, obstacles, omask, learn: bool = True, max_restarts: int = 3,
                     swept: bool = False):
        """One control step: the learning sweep (if ``learn``), then the actor output u_i(0) [n,2].

        Inputs (NumPy arrays or tensors, float64): X0 [n,4] the measured states, L0 [n,4] the leader
        estimates, UL [n,2] the leader's input estimates, d [n,K,2] Δ_i − Δ_j per slot, delta [n,2]
        Δ_i, obstacles [n,M,3] (centre, safe radius) and their mask omask [n,M]. ``swept``: the
        compiled sweep of these inputs has run already (:mod:`baselines.dlpc.native_act`): its results
        stand for the first attempt."""
        if self._kernel(obstacles.shape[1]) is not None:  # no torch operation on this path
            return self._control_step(X0, L0, UL, d, delta, obstacles, omask, learn, max_restarts, swept)
        with torch.inference_mode():
            return self._control_step(X0, L0, UL, d, delta, obstacles, omask, learn, max_restarts)

    def swept_monitor(self) -> StepMonitor:
        """The monitor of a control step whose compiled sweep (run already, on the bound buffers)
        succeeded at its first attempt, counted as :meth:`control_step` counts it."""
        gmax_a, gmax_c, cost = self._compiled_summary()[:3]
        self.steps += 1
        raw_a, raw_c, clamped = self._last_raw
        return _monitor(gmax_a, gmax_c, cost, 0, 0, max(0.0, raw_a), max(0.0, raw_c), clamped)

    def _control_step(self, X0, L0, UL, d, delta, obstacles, omask, learn, max_restarts, swept=False):
        if not learn:
            return self.policy(X0, L0, UL, d, delta, obstacles, omask), None
        cfg = self.cfg
        retries = reinits = clamped = 0
        raw_a = raw_c = 0.0
        for attempt in range(max_restarts + 1):
            # failed, broken: [n] bool, None where no robot failed / has a non-finite weight
            if swept and attempt == 0:
                gmax_a, gmax_c, cost, failed, u0, broken = self._compiled_result(self._bound)
            else:
                gmax_a, gmax_c, cost, failed, u0, broken = self._sweep(X0, L0, UL, d, delta, obstacles, omask)
            raw_a, raw_c = max(raw_a, self._last_raw[0]), max(raw_c, self._last_raw[1])
            clamped += self._last_raw[2]
            if broken is not None:  # a diverged learner is re-initialised at once (counted)
                rows = torch.from_numpy(np.flatnonzero(broken))
                reinits += int(rows.numel())
                self._reinit(rows)
                failed = broken if failed is None else failed | broken
            if failed is None:
                break
            u0 = None  # the weights may change again: the actor is evaluated after the loop
            retries += 1
            self.failures += torch.from_numpy(failed).long()
            over = torch.nonzero(self.failures >= cfg.max_failures).reshape(-1)
            if over.numel():
                reinits += int(over.numel())
                self._reinit(over)
        self.steps += 1
        if u0 is None:  # (a sweep's u0 comes with its non-finite entries zeroed)
            u0 = self.policy(X0, L0, UL, d, delta, obstacles, omask)
            u = u0.numpy()
            if not math.isfinite(u.sum()):  # (a sum of finite inputs this large is not finite only by overflow)
                u0 = torch.from_numpy(np.where(np.isfinite(u), u, 0.0))
        return u0, _monitor(gmax_a, gmax_c, cost, retries, reinits, raw_a, raw_c, clamped)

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
        Ln = model_step(L, UL, dt, self.leader_lookahead)
        if frozen is not None:  # jacobians="approx": the blocks of the measured state, held
            Xn = model_step(X, u, dt, D)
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
        Xn = model_step(X, u, dt, D)
        en = local_error_batch(Xn, Xn[self.nbr], Ln, self.a, self.b, self.w, d, delta)
        A, B, J = error_space_blocks(X, u, e, en, Xn[:, 2], self.g, self.w, dt, D)
        cn, sn = torch.cos(Xn[:, 2]), torch.sin(Xn[:, 2])
        Jn = J[self.nbr]                                                  # [n,K,2,4]

        def coupling_tv(lam):  # C_ijᵀλ = a_ij J_jᵀ R(θ_i⁺)ᵀλ_pos, never forming C [n,K,4]
            m = maths.world_frame(cn, sn, (lam[:, 0], lam[:, 1]))
            return _stack(maths.t2v(_block_rows(Jn), [self.a * v[:, None] for v in m]))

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

    # ---- the native backend (the compiled sweep)
    def set_links(self, slots: np.ndarray, leader: np.ndarray) -> None:
        """This control step's links (a communication model): ``slots`` [n,K] 1 where the in-neighbour's
        message of this step arrived, ``leader`` [n] 1 where the leader's did. A link that is down drops
        out of the error, the features and the coupling for the step; a robot left with no link keeps its
        degree g (its error is then zero). The terminal weights P stay those of the graph."""
        mask0, a0, b0, g0 = self._graph
        self.mask = mask0 * torch.as_tensor(np.asarray(slots, dtype=np.float64))
        self.a = a0 * self.mask
        self.b = b0 * torch.as_tensor(np.asarray(leader, dtype=np.float64))
        g = self.a.sum(1) + self.b
        self.g = torch.where(g > 0, g, g0)
        self._all_slots_real = bool(self.mask.all())
        if self._bound is not None:
            self._bound.set_statics(a=self.a.numpy(), mask=self.mask.numpy(), b=self.b.numpy(), g=self.g.numpy())

    def _kernel(self, M: int) -> BoundSweep | None:
        """The compiled sweep bound to this team for M obstacle slots, or None (torch) if not in use or
        not buildable."""
        if self.backend != "native":
            return None
        bound = self._bound
        if bound is not None and bound.kernel.M == M:
            return bound
        cfg = self.cfg
        kern = sweep_kernel(self.K, int(M), cfg.safe, cfg.coupling, cfg.enforce_monitors)
        if kern is None:  # (logged by sweep_kernel)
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
        return self._compiled_result(bound)

    def _compiled_summary(self) -> tuple[float, float, float, float, float, float]:
        """``(Γ_a max, Γ_c max, mean cost, failed, broken, non-finite u0 entries)`` of the last compiled
        sweep, reduced in C (its raw maxima and clamped count kept for the monitor)."""
        gmax_raw_a, gmax_raw_c, gmax_a, gmax_c, clamped, cost, failed, broken, wild = self._bound.summary.tolist()
        self._last_raw = (gmax_raw_a, gmax_raw_c, int(round(clamped)))
        return gmax_a, gmax_c, cost / self.n, failed, broken, wild

    def _compiled_result(self, bound: BoundSweep):
        """The last compiled sweep's results as :meth:`_sweep` returns them."""
        gmax_a, gmax_c, cost, failed, broken, wild = self._compiled_summary()
        u0 = bound.u0.copy()
        if wild:
            u0[~np.isfinite(u0)] = 0.0
        return (gmax_a, gmax_c, cost, bound.failed > 0.5 if failed else None,
                torch.from_numpy(u0), self._broken() if broken else None)

    def _sweep(self, X0, L0, UL, d, delta, obstacles, omask):
        kern = self._kernel(obstacles.shape[1])
        if kern is not None:
            return self._compiled_sweep(kern, X0, L0, UL, d, delta, obstacles, omask)
        X0, L0, UL, d, delta, obstacles, omask = _tensors(X0, L0, UL, d, delta, obstacles, omask)
        cfg, N = self.cfg, self.cfg.horizon
        e, Js, _ = self._errors(X0, L0, d, delta) if cfg.autodiff else (
            local_error_batch(X0, X0[self.nbr], L0, self.a, self.b, self.w, d, delta), None, None)
        ff, bval, bgrad = self._obstacles(X0, obstacles, omask)
        z = self._z(e)
        sig = torch.tanh(z / 2)
        state = SweepState(states=X0, leaders=L0, errors=e, error_jacobians=Js, z=z, sigma=sig, force=ff,
                           barrier=bval, barrier_grad=bgrad, lam_hat=self._critic(sig, ff),
                           cost=torch.zeros(self.n, dtype=DTYPE), failed=torch.zeros(self.n, dtype=torch.bool),
                           monitors=torch.zeros(5, dtype=DTYPE))
        inputs = SweepInputs(UL, d, delta, obstacles, omask)
        for t in range(N):
            state = self._predict_step(state, inputs, torch.tensor(cfg.discounts[t], dtype=DTYPE), last=t == N - 1)
        e = state.errors
        cost = state.cost + cfg.discounts[N] * (e * _mv(self.P, e)).sum(1)
        m = state.monitors.tolist()
        self._last_raw = (m[0], m[1], int(m[4]))
        failed, broken = state.failed.numpy(), self._broken()
        return m[2], m[3], float(cost.mean()), failed if failed.any() else None, None, broken if broken.any() else None

    def _predict_step(self, state: SweepState, inputs: SweepInputs, discount: torch.Tensor, last: bool) -> SweepState:
        """One predicted step of the sweep for the whole team from ``state`` (at point t, with the discount
        γ^t): the model step, the exchange, one actor and one critic update per robot (in place on
        ``self.W``); returns the state at t + 1 (``lam_hat`` None after the ``last`` step)."""
        cfg, n, K, W = self.cfg, self.n, self.K, self.W
        X, e, z, sig, ff = state.states, state.errors, state.z, state.sigma, state.force
        slot_mask = None if self._all_slots_real else self.mask[..., None, None]
        g = cfg.gamma
        ua = self._actor(sig, ff)  # the actor's output, weighed by R
        u = ua + self._feedforward(inputs.UL)
        ub_val, ub_grad = _input_barrier(cfg, u, self.umax)
        Xn, Ln, en, A, B, C, normJ, Etop, Etop_next, Jsn = self._blocks(
            X, u, state.leaders, inputs.UL, e, state.error_jacobians, inputs.d, inputs.delta, state.frozen)
        frozen = state.frozen
        if cfg.jacobians == "approx" and frozen is None:
            frozen = (A, B, C, normJ, Etop, lambda: Etop, Jsn)
        failed = state.failed | (en.abs() > cfg.error_bound).any(1)
        An = A[self.nbr] if slot_mask is None else A[self.nbr] * slot_mask
        ffn, bvaln, bgradn = self._obstacles(Xn, inputs.obstacles, inputs.omask)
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
        delta_a = 2 * cfg.r * ua + ub_grad + g * tail_rows_tv(B, lam_e, self.w, self.dt)
        # critic target λ^d = 2Qz + γFᵀΛ(t+1) (+ the barrier's gradient on the own block)
        ftl0 = top_tv(A, lam[:, 0], True)
        ftlk = top_tv(An, lam[:, 1:], True)
        if cfg.coupling:  # the neighbour's error acts on e_i⁺ through C_ij (the description's F_i)
            ftlk = ftlk + C(lam[:, 0])
        target = 2 * cfg.q * z + g * torch.cat([ftl0, ftlk.reshape(n, -1)], 1)
        if cfg.safe:
            target[:, :4] += _t2v(Etop, state.barrier_grad)
        eps = state.lam_hat - target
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
        mon, mon_t = state.monitors, torch.stack([raw[0], raw[1], gamma_a.max(), gamma_c.max(), clamped])
        mon = torch.cat([torch.maximum(mon[:4], mon_t[:4]), mon[4:] + mon_t[4:]])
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
        cost = state.cost + discount * (cfg.q * (z * z).sum(1) + cfg.r * (ua * ua).sum(1) + ub_val + state.barrier)
        return SweepState(states=Xn, leaders=Ln, errors=en, error_jacobians=Jsn, z=zn, sigma=sign, force=ffn,
                          barrier=bvaln, barrier_grad=bgradn, lam_hat=lam_hat_next, cost=cost, failed=failed,
                          monitors=mon, frozen=frozen)


def _tensors(*arrays):
    """float64 tensors of NumPy arrays or tensors (no copy where possible)."""
    return tuple(torch.as_tensor(a, dtype=DTYPE) for a in arrays)


def local_error_batch(X: torch.Tensor, Xn: torch.Tensor, L: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
                      w: torch.Tensor, d: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Batched e [n,4] without Jacobians (:func:`local_error` of every robot at once)."""
    return local_error(X, Xn, L, a, b, w, d, delta)
