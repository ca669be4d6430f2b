"""The constrained update (main paper Eq. 15; DESIGN.md §5): contact projection as a QP.

The paper solves, per step, with a cvxpylayers SOCP,

    min ‖q̇* − q̇'‖ + ‖q̇*_trans − q̇'_trans‖
    s.t. ‖R_camᵀ (J_{v,j} q̇* − q̇*[0:3]) + q̇*_trans‖ ≤ ε   for every contact j with p_j > 0.5,

i.e. an in-contact point's *world* velocity stays within ε = 0.01 m/s of zero. (J_{v,j} q̇* is the
point's camera-frame velocity; subtracting the camera-frame root velocity q̇*[0:3] leaves its
velocity relative to the root, which R_camᵀ turns into world axes; adding the world root velocity
q̇*_trans gives its world velocity.)

We solve the QP with x = (q̇*, q̇*_trans) ∈ R^78:

    min_x ½ (x − x')ᵀ W (x − x')                               (Q = W, c = −W x')
    s.t.  −ε_j ≤ A_j x ≤ ε_j    (3 rows per contact, the ε-ball as a box)
          e_zᵀ A_j x ≥ −h_j / dt  (optional: non-penetration at the next step)

with A_j = [R_camᵀ (J_{v,j} − S) , I₃], S = [I₃ 0] the root-translation columns, h_j the
point's world height above the ground z = 0, and W = I (the paper's objective, squared) or the
kinetic-energy metric blockdiag(M, m I₃)/m ("mass", Gauss's principle of least constraint).

The non-penetration bound is merged into the vertical row of the box, so each contact has
exactly three rows: ``max(−ε_j, −h_j/dt) ≤ e_zᵀ A_j x ≤ max(ε_j, −h_j/dt)``. A point already
below the ground may rise out of it faster than ε even while in contact; kept as separate rows,
the two constraints would be infeasible together whenever an in-contact point is deeper than
ε·dt (0.3 mm at 30 fps).

**Soft contacts stay differentiable in p.** All four contacts always have their rows (static
shapes); contact j's box half-width is ``ε_j = ε / max(b̂_j, b_min)``. At b̂_j = 1 this is the
paper's constraint; as b̂_j → 0 the box widens to ε / b_min (10 m/s at the default b_min =
1e-3), which no realistic motion reaches, so the row is inactive. For b̂ ∈ (0, 1) the box is
finite and, where it binds, ∂x*/∂b̂_j flows through the bound u_j = ε_j(b̂_j) by the QP's
KKT-based VJP (``dnd_jax.boxqp``; ``dnd_jax.qp`` with ``solver="admm"``). With hard
b̂ ∈ {0, 1} this is exactly the paper's rule.

**Solved in the rows' space** (``ContactQPConfig.solver = "box"``, the default). The QP has 78
variables but only m = 3 n_c = 12 rows, and its only constraints are the box on A x, so it is
exactly the 12-variable box QP of ``dnd_jax.boxqp`` (its docstring derives it):

    S = A W⁻¹ Aᵀ (m, m),   c = A x',   y = argmin (B) of (S, c, l, u),
    x* = x' + W⁻¹ Aᵀ y,    A x* = c + S y: the contact points' world velocities.

With the mass metric W⁻¹ Aᵀ = [m_tot M⁻¹ A_qᵀ; A_tᵀ] (A_q, A_t: the q̇ and q̇_trans columns)
costs one solve with M, which the rollout does together with Eq. 9's (``mass_solve``,
``shares_mass_solve``, ``linalg.solve_with_gram``). S is only positive semidefinite if two rows coincide (two sites on one
spot); ``dnd_jax.boxqp`` factorises with a tiny regulariser and refines against S itself.
``solver = "admm"`` solves the full 78-variable QP with ``dnd_jax.qp`` instead (Ruiz + ADMM +
polish): the same solution, kept for comparison.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from dnd_jax import linalg
from dnd_jax.boxqp import DEFAULT_ITERS, solve_box_qp
from dnd_jax.precision import physics
from dnd_jax.qp import solve_qp
from dnd_jax.rotations import matmul3, matvec3

ROOT_TRANS_COLS = slice(0, 3)
N_TRAJ = 3  # q̇_trans
SOLVERS = ("box", "admm")


@struct.dataclass
class ContactQPConfig:
    """Settings of the constrained update (all static)."""

    eps: float = struct.field(pytree_node=False, default=0.01)        # m/s, the paper's ε
    b_min: float = struct.field(pytree_node=False, default=1e-3)      # widest box: ε / b_min
    nonpenetration: bool = struct.field(pytree_node=False, default=True)
    # "mass" (default): the kinetic-energy metric. With "identity" (the paper's ‖·‖) the cheapest
    # way to stop a stance foot is to spin the lightest dofs, and the free foot then flies at the
    # box limit (measured: 10 m/s vs 0.1–3 m/s with "mass" on the same window).
    weight: str = struct.field(pytree_node=False, default="mass")  # or "identity"
    w_identity: float = struct.field(pytree_node=False, default=0.0)
    iters: int = struct.field(pytree_node=False, default=60)           # ADMM iterations ("admm")
    # "box" (default): the 12-variable box QP in the rows' space (dnd_jax.boxqp); "admm": the
    # full 78-variable QP by dnd_jax.qp (the old path, same solution).
    solver: str = struct.field(pytree_node=False, default="box")
    box_iters: int = struct.field(pytree_node=False, default=DEFAULT_ITERS)  # active-set steps ("box")
    # the box QP's forward solver ("box"): "auto" = one Pallas kernel per problem on a GPU in
    # float32 (dnd_jax.boxqp_pallas), the XLA path otherwise; or "xla", "pallas", "interpret"
    box_kernel: str = struct.field(pytree_node=False, default="auto")


def world_velocity_rows(jac_site, R_cam):
    """A_j = [R_camᵀ (J_{v,j} − S), I₃] for each contact.  (nc, 3, nv), (3, 3) → (nc, 3, nv + 3)."""
    nc, _, nv = jac_site.shape
    S = jnp.zeros((3, nv), jac_site.dtype).at[:, ROOT_TRANS_COLS].set(jnp.eye(3, dtype=jac_site.dtype))
    rel = matmul3(R_cam.T, jac_site - S[None])  # R_camᵀ (J_j − S)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=jac_site.dtype), (nc, 3, 3))
    return jnp.concatenate([rel, eye], axis=-1)


def world_points(site_pos, q_root, q_trans, R_cam):
    """World positions of camera-frame points: R_camᵀ (p − q[0:3]) + q_trans.  (nc, 3) → (nc, 3)."""
    return matvec3(R_cam.T, site_pos - q_root) + q_trans


def _total_mass(M, cfg: ContactQPConfig):
    """The metric's scale m_tot = M[0, 0] for ``weight="mass"`` (the root-translation block of M
    is m_total · I), None for ``"identity"``; checks ``cfg.weight`` and that M is given."""
    if cfg.weight == "identity":
        return None
    if cfg.weight != "mass":
        raise ValueError(f"weight: expected 'identity' or 'mass', got {cfg.weight!r}")
    if M is None:
        raise ValueError("M: weight 'mass' needs the mass matrix, got None")
    return M[0, 0]


def _metric(M, nv, dtype, cfg: ContactQPConfig):
    """W (n, n) of the objective (module docstring), n = nv + 3."""
    m_tot = _total_mass(M, cfg)
    if m_tot is None:
        return jnp.eye(nv + N_TRAJ, dtype=dtype)
    W = jnp.zeros((nv + N_TRAJ, nv + N_TRAJ), dtype).at[:nv, :nv].set(M / m_tot)
    W = W.at[nv:, nv:].set(jnp.eye(N_TRAJ, dtype=dtype))
    return W + cfg.w_identity * jnp.eye(nv + N_TRAJ, dtype=dtype)


def _bounds(height, b, dt, cfg: ContactQPConfig):
    """The box l ≤ A x ≤ u: ±ε/max(b̂, b_min) per contact, the vertical row's lower bound raised
    to −h/dt with non-penetration (module docstring).  height, b (nc,) → l, u (nc, 3)."""
    nc = b.shape[0]
    half = cfg.eps / jnp.maximum(b, cfg.b_min)  # (nc,)
    lo = -jnp.broadcast_to(half[:, None], (nc, 3))
    hi = jnp.broadcast_to(half[:, None], (nc, 3))
    if cfg.nonpenetration:
        lo_z = jnp.maximum(lo[:, 2], -height / dt)
        lo = lo.at[:, 2].set(lo_z)
        hi = hi.at[:, 2].set(jnp.maximum(hi[:, 2], lo_z))
    return lo, hi


@physics
def build_qp(jac_site, height, R_cam, qd, qd_trans, b, dt, M=None,
             cfg: ContactQPConfig = ContactQPConfig()):
    """The QP (Q, c, A, l, u) of the constrained update for one step (module docstring).

    jac_site (nc, 3, nv) at q_t; height (nc,) the points' world heights at t (``world_points``
    with the camera of time t); R_cam (3, 3) the updated world→camera rotation (the pseudocode
    updates it before ``cvx_layer``); qd (nv,) unconstrained q̇', qd_trans (3,) world; b (nc,)
    contact states; M (nv, nv) for the "mass" weight. Returns Q (n, n), c (n,), A (m, n), l, u (m,),
    n = nv + 3, m = 3 nc (non-penetration is merged into the vertical rows)."""
    nc, _, nv = jac_site.shape
    x0 = jnp.concatenate([qd, qd_trans])
    W = _metric(M, nv, jac_site.dtype, cfg)
    A = world_velocity_rows(jac_site, R_cam).reshape(nc * 3, nv + N_TRAJ)
    lo, hi = _bounds(height, b, dt, cfg)
    return W, -W @ x0, A, lo.reshape(-1), hi.reshape(-1)


def shares_mass_solve(cfg: ContactQPConfig) -> bool:
    """Whether the box solver needs M⁻¹ A_qᵀ (mass metric, ``w_identity = 0``): then a caller that
    solves with M anyway (the rollout's Eq. 9) can solve for these 12 columns in the same pass
    and hand ``project`` the result (``mass_solve``)."""
    return cfg.solver == "box" and cfg.weight == "mass" and cfg.w_identity == 0.0


def _metric_inv_rows(A, M, nv, cfg: ContactQPConfig):
    """W⁻¹ Aᵀ (n, m) without forming W⁻¹: the q̇ block by a solve with W_q, the q̇_trans block
    (a multiple of I₃) by a division (module docstring)."""
    A_q, A_t = A[:, :nv], A[:, nv:]  # (m, nv), (m, 3)
    m_tot = _total_mass(M, cfg)
    if m_tot is None:
        return A.T
    if cfg.w_identity == 0.0:
        top = m_tot * linalg.spd_solve(M, A_q.T)  # W_q = M / m_tot: W_q⁻¹ A_qᵀ = m_tot M⁻¹ A_qᵀ
    else:
        W_q = M / m_tot + cfg.w_identity * jnp.eye(nv, dtype=M.dtype)
        top = linalg.cho_solve(linalg.cholesky(W_q), A_q.T)
    return jnp.concatenate([top, A_t.T / (1.0 + cfg.w_identity)], axis=0)


class Projection(NamedTuple):
    """The constrained update's result (main paper Eq. 15)."""

    qd: jax.Array         # (nv,)    q̇*, camera frame
    qd_trans: jax.Array   # (3,)     q̇*_trans, world
    vel_world: jax.Array  # (nc, 3)  A_j x*: the contact points' world velocities after the update
    impulse: jax.Array    # (nc, 3)  y_j: the multipliers, W (x* − x') = Σ_j A_jᵀ y_j (world axes, m/s)


@physics
def project(jac_site, height, R_cam, qd, qd_trans, b, dt, M=None,
            cfg: ContactQPConfig = ContactQPConfig(), mass_solve=None) -> Projection:
    """Main paper Eq. 15 as a QP: (q̇', q̇'_trans) → (q̇*, q̇*_trans, A x*).

    Shapes as ``build_qp``. ``mass_solve``, optional, where ``shares_mass_solve(cfg)``: a pair
    (A_q M⁻¹ A_qᵀ (m, m), y ↦ M⁻¹ A_qᵀ y (m,) → (nv,)), A_q the q̇ columns of
    ``world_velocity_rows(jac_site, R_cam)`` (rows j·3 + axis), from a solve the caller does
    anyway (the rollout's Eq. 9, ``linalg.solve_with_gram``), sparing one here. Returns a
    ``Projection``."""
    if cfg.solver not in SOLVERS:
        raise ValueError(f"cfg.solver: expected one of {SOLVERS}, got {cfg.solver!r}")
    if mass_solve is not None and not shares_mass_solve(cfg):
        raise ValueError("mass_solve: only for the box solver with the mass metric and w_identity = 0 "
                         f"(shares_mass_solve), got solver {cfg.solver!r}, weight {cfg.weight!r}, "
                         f"w_identity {cfg.w_identity}")
    nc, _, nv = jac_site.shape
    x0 = jnp.concatenate([qd, qd_trans])  # (n,)
    A = world_velocity_rows(jac_site, R_cam).reshape(nc * 3, nv + N_TRAJ)  # (m, n)
    lo, hi = (z.reshape(-1) for z in _bounds(height, b, dt, cfg))
    if cfg.solver == "admm":
        Q = _metric(M, nv, jac_site.dtype, cfg)
        x = solve_qp(Q, -Q @ x0, A, lo, hi, iters=cfg.iters)
        # x* − x' = W⁻¹ Aᵀ y, so A (x* − x') = S y with S = A W⁻¹ Aᵀ (full row rank A).
        y = jnp.linalg.solve(A @ jnp.linalg.solve(Q, A.T), A @ (x - x0))
    elif mass_solve is not None:
        # W⁻¹ Aᵀ = [m_tot M⁻¹ A_qᵀ; A_tᵀ]: S = m_tot A_q M⁻¹ A_qᵀ + A_t A_tᵀ, x* = x' + W⁻¹ Aᵀ y.
        gram_q, apply_q = mass_solve
        m_tot, A_t = _total_mass(M, cfg), A[:, nv:]
        y = solve_box_qp(m_tot * gram_q + A_t @ A_t.T, A @ x0, lo, hi, iters=cfg.box_iters,
                         kernel=cfg.box_kernel)
        x = x0 + jnp.concatenate([m_tot * apply_q(y), A_t.T @ y])
    else:
        WiAt = _metric_inv_rows(A, M, nv, cfg)  # (n, m)
        y = solve_box_qp(A @ WiAt, A @ x0, lo, hi, iters=cfg.box_iters, kernel=cfg.box_kernel)
        x = x0 + WiAt @ y
    return Projection(qd=x[:nv], qd_trans=x[nv:], vel_world=(A @ x).reshape(nc, 3), impulse=y.reshape(nc, 3))


def constraint_force(impulse, total_mass, dt):
    """The contact projection's reaction as world forces at the contact points (N).  (nc, 3) → (nc, 3).

    With the kinetic-energy metric W = blockdiag(M, m I₃)/m (``weight="mass"``), the update
    W (x* − x') = Σ_j A_jᵀ y_j reads M Δq̇ = Σ_j (J_j − S)ᵀ R_cam (m y_j) and m Δq̇_trans =
    Σ_j m y_j: the impulse of a world force m y_j at contact point j, applied over one step.
    So F_j = m y_j / dt is the constraint force that holds the in-contact points (Gauss's
    principle); DyNet's λ (Eq. 5) plus F_j is the whole ground reaction the motion implies.
    Only physical for the mass metric (with ``"identity"`` the multipliers weigh dofs alike)."""
    return impulse * (total_mass / dt)
