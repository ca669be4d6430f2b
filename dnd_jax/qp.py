r"""Batched dense QP solver in pure JAX with implicit (KKT) derivatives — DESIGN.md §5.

The constrained update of the rollout (main paper Eq. 15 made a QP) solves one small dense QP per
frame. This module solves, for one problem (callers ``vmap``),

    minimise    ½ xᵀ Q x + cᵀ x                                                      (P)
    subject to  l ≤ A x ≤ u

with ``Q (n, n)`` symmetric positive semidefinite, ``c (n,)``, ``A (m, n)``, ``l, u (m,)``,
``l_i = u_i`` for an equality row and ``l_i = −∞`` / ``u_i = +∞`` for a one-sided (or free) row.
``Q`` is symmetrised, ``½(Q + Qᵀ)`` is what is solved, so the gradient with respect to ``Q`` is
symmetric and matches finite differences taken entry by entry. ``m = 0`` is allowed.

KKT conditions
--------------
With one multiplier ``y_i`` per row (``y_i > 0`` pushes on the upper bound, ``y_i < 0`` on the
lower one — OSQP's sign convention), ``x`` solves (P) iff there is ``y`` with

    Q x + c + Aᵀ y = 0                                      stationarity (dual feasibility)   (K1)
    l ≤ A x ≤ u                                             primal feasibility                 (K2)
    y_i > 0 ⇒ a_iᵀx = u_i,   y_i < 0 ⇒ a_iᵀx = l_i          complementarity + sign of y       (K3)

``kkt_residual`` measures the three in the ∞-norm: ``‖Ax − Π(Ax)‖`` for (K2),
``‖Qx + c + Aᵀy‖`` for (K1), and for (K3) the natural-map residual ``‖z − Π(z + y)‖`` at
``z = Π(Ax)``, where ``Π`` clips to ``[l, u]``; it is zero iff ``y`` lies in the normal cone of
the box at ``z``, i.e. iff (K3) holds (a wrong-signed or misplaced multiplier counts by
``min(|y_i|, distance of z_i to the bound it pushes on)``).

Algorithm
---------
1. **Ruiz equilibration** (fixed ``scaling_iters`` sweeps, as OSQP): diagonal ``D (n,)``,
   ``E (m,)`` and a cost scale ``γ`` make the columns of ``[[Q, Aᵀ], [A, 0]]`` of unit ∞-norm:
   ``Q̄ = γ D Q D``, ``c̄ = γ D c``, ``Ā = E A D``, ``l̄ = E l``, ``ū = E u``; then
   ``x = D x̄`` and ``y = E ȳ / γ``. This is what makes the same fixed iteration count work for
   mass-weighted contact problems (weights spanning decades) and for random ones.
2. **ADMM** (OSQP, Stellato et al. 2020, Alg. 1) on the scaled problem, ``iters`` iterations:

       (Q̄ + σI + ĀᵀRĀ) x̃ = σ xᵏ − c̄ + Āᵀ(R zᵏ − yᵏ)           (A1)  Cholesky per ρ stage
       z̃ = Ā x̃
       xᵏ⁺¹ = α x̃ + (1 − α) xᵏ                                   (A2)  over-relaxation α = 1.6
       ẑ = α z̃ + (1 − α) zᵏ
       zᵏ⁺¹ = Π(ẑ + R⁻¹ yᵏ)                                      (A3)
       yᵏ⁺¹ = yᵏ + R (ẑ − zᵏ⁺¹)                                  (A4)

   ``R = diag(ρ_i)`` with ``ρ_i = ρ`` on inequality rows, ``10³ ρ`` on equality rows and ``10⁻⁶``
   on free rows. Every ``adapt_every`` iterations ρ is re-estimated from the ratio of the
   relative primal and dual residuals (OSQP's rule ``ρ ← ρ √(r̂_prim / r̂_dual)``) and the
   matrix of (A1) is factorised again: the loop is a ``lax.fori_loop`` over stages, each a
   ``lax.fori_loop`` over iterations, so the cost and the compiled graph are fixed.
3. **Polish** (``polish_steps`` primal-dual active-set steps, Hintermüller–Ito–Kunisch, started
   from OSQP's active-set guess ``lower = {ȳ_i + z̄_i − l̄_i < 0}``,
   ``upper = {ȳ_i + z̄_i − ū_i > 0}``; equality rows are always active): solve the
   equality-constrained KKT system of the guessed active set ``𝒜`` (mask ``d``, bound ``b_𝒜``)

       K(d) [x; y] = [−c; d ∘ b],   K(d) = [[Q, Aᵀ diag(d)], [diag(d) A, −diag(1 − d)]]   (KKT)

   (the ``−1`` on inactive rows forces ``y_i = 0`` there and keeps the size fixed), then update
   the guess from the new ``(x, y)`` with the same rule. The candidate with the smallest scaled
   KKT residual among the ADMM iterate and the polished ones is returned, so a wrong guess can
   only cost accuracy, never correctness. When the guess is right (the usual case) the answer is
   exact to rounding. Where it fails — a near-degenerate vertex, e.g. an inactive row within
   ~1e-3 of its bound while n rows are active, so that the ADMM multipliers are poorly
   determined and the guess is over-complete — the ADMM iterate is returned (``QPInfo.polished``
   is False), as OSQP does when its polish fails.

   Every solve with ``K(d)`` uses the quasi-definite regularisation
   ``K_δ = K + diag(δ I_n, −δ d)`` (always nonsingular for ``Q ⪰ 0``) with 3 steps of iterative
   refinement against ``K`` itself; ``δ = 1e-9`` in float64 and ``1e-6`` in float32 (scaled
   units). For linearly dependent active rows (a duplicated contact row) ``K`` is singular only
   in the multiplier split ``y``: the regularisation picks the least-norm-like split, refinement
   leaves that null-space component alone, and ``x`` and every gradient below stay finite.

Why ADMM and not an interior-point method: for these sizes (n ≤ ~80, m ≤ ~30) a primal-dual IPM
would need fewer iterations but a new factorisation each time and a barrier schedule whose last
steps are ill-conditioned (a problem in float32); it cannot use a warm start well. ADMM with one
Cholesky per ρ stage is cheap per iteration, stays well-conditioned in float32 (the matrix of
(A1) is ``Q̄ + σI + ĀᵀRĀ`` with bounded ρ), is a fixed point at the solution (so a warm start from
the previous frame's ``(x, z, y)`` converges in a few iterations), and its medium-accuracy
iterate is exactly what the active-set polish needs to finish the job.

Measured (``tests/test_qp.py`` problem sets, default settings; CPU, 2 shared cores):
140 random QPs (n ≤ 20, m ≤ 16; equality, inequality, mixed, box): worst relative error vs daqp
1.1e-13 in float64 (all polished); in float32 median 2e-7, worst 3e-4 (2 of 140 not polished,
the case above). Contact-structured QPs (n = 78, 0–4 points × 3 rows + ≤ 4 one-sided rows):
worst 5e-16 (float64), 3e-7 (float32). Time per contact QP: ~1.2 ms forward, ~1.3 ms forward +
backward (batch 1); ``vmap`` over 64: ~80 ms (CPU gains nothing from batching here).

Derivatives (OptNet, Amos & Kolter 2017; implicit function theorem on (KKT))
-------------------------------------------------------------------------
At the solution with active mask ``d`` (from the returned candidate; ``y_i = 0`` off ``d``),
``b_i = l_i`` for rows active at the lower bound (equality rows with ``y_i < 0``) and ``u_i``
otherwise, differentiating ``Qx + c + Aᵀ diag(d) y = 0``, ``diag(d)(A x − b) = 0`` gives

    K(d) [dx; dy] = [−(dQ x + dc + dAᵀ y); d ∘ (db − dA x)]                             (D1)

``solve_qp_jvp`` (``jax.custom_jvp``) solves (D1) for the tangents. ``solve_qp``
(``jax.custom_vjp``) solves the adjoint system with the same (symmetric) matrix,

    K(d) [w_x; w_y] = [x̄; d ∘ ȳ]                                                       (D2)

and returns

    c̄ = −w_x,   Q̄ = −½ (w_x xᵀ + x w_xᵀ),   Ā = −(y w_xᵀ + (d ∘ w_y) xᵀ),
    l̄_i = (w_y)_i on rows active at l,   ū_i = (w_y)_i on rows active at u,  0 elsewhere.  (D3)

If the polish failed, ``d`` is the ADMM active-set guess and the derivative is that of (KKT) at
the approximate solution. Both rules use the regularised, refined solve above (the refined
operator is symmetric, so the VJP is the exact transpose of the JVP). The warm start gets a zero cotangent: the solution does not
depend on it. Where the active set changes under a perturbation (weakly active rows with
``y_i = 0``) the derivative is the one-sided one of the returned active set.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.scipy.linalg import lu_factor, lu_solve

from dnd_jax import linalg

# ρ bounds and the equality-row detection tolerance are OSQP's defaults (scaled units).
_RHO_MIN = 1e-6
_RHO_MAX = 1e6
_RHO_EQ_TOL = 1e-4
# Ruiz: column norms below / above these are left alone / capped (OSQP's MIN/MAX_SCALING), so that
# an all-zero padding row or column does not blow the scaling up.
_SCALE_MIN = 1e-4
_SCALE_MAX = 1e4
_REFINE_STEPS = 3


@dataclasses.dataclass(frozen=True)
class QPSettings:
    """Static solver settings (hashable: they select the compiled graph)."""

    iters: int = 100            # ADMM iterations, fixed (the polish then makes the answer exact)
    adapt_every: int = 25       # ρ re-estimated and (A1) refactorised every this many iterations
    rho: float = 0.1            # initial ρ on inequality rows (OSQP's default)
    rho_eq_scale: float = 1e3   # ρ_eq = rho_eq_scale · ρ on equality rows (OSQP)
    sigma: float = 1e-6         # proximal weight σ in (A1): keeps it PD for PSD Q
    alpha: float = 1.6          # over-relaxation α in (A2)
    scaling_iters: int = 10     # Ruiz equilibration sweeps
    polish_steps: int = 3       # primal-dual active-set steps after ADMM; 0 turns polishing off
    reg: float | None = None    # KKT regularisation δ (scaled units); None: 1e-9 f64, 1e-6 f32

    def __post_init__(self):
        for name in ("iters", "adapt_every", "scaling_iters", "polish_steps"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{name}: expected a non-negative int, got {v!r}")
        if self.adapt_every < 1:
            raise ValueError(f"adapt_every: expected ≥ 1, got {self.adapt_every}")
        if not self.rho > 0 or not self.sigma > 0 or not self.rho_eq_scale > 0:
            raise ValueError(f"rho, sigma, rho_eq_scale: expected > 0, got {self.rho}, {self.sigma}, "
                             f"{self.rho_eq_scale}")
        if not 0 < self.alpha < 2:
            raise ValueError(f"alpha: expected in (0, 2), got {self.alpha}")
        if self.reg is not None and not self.reg > 0:
            raise ValueError(f"reg: expected > 0 or None, got {self.reg}")


class KKTResidual(NamedTuple):
    """∞-norms of the KKT residuals (module docstring (K1)–(K3)), unscaled units."""

    primal: jax.Array           # ()  ‖Ax − Π(Ax)‖∞                       (K2)
    dual: jax.Array             # ()  ‖Qx + c + Aᵀy‖∞                      (K1)
    complementarity: jax.Array  # ()  ‖Π(Ax) − Π(Π(Ax) + y)‖∞              (K3)


@struct.dataclass
class QPInfo:
    """Solution, multipliers and diagnostics of one QP; pass it back as ``warm_start``."""

    x: jax.Array                # (n,)  primal solution
    y: jax.Array                # (m,)  multipliers, y > 0 at u, y < 0 at l
    z: jax.Array                # (m,)  Π(Ax), the ADMM slack at the solution
    residual: KKTResidual       # ()×3  KKT residuals at (x, y)
    active_lower: jax.Array     # (m,) bool  rows treated as active at l (equality rows with y < 0)
    active_upper: jax.Array     # (m,) bool  rows treated as active at u
    polished: jax.Array         # () bool  the answer came from the active-set polish


# --------------------------------------------------------------------------------------------
# Residuals


def _inf_norm(v):
    """‖v‖∞, 0 for an empty vector (m = 0)."""
    return jnp.max(jnp.abs(v), initial=0.0)


def kkt_residual(Q, c, A, l, u, x, y) -> KKTResidual:
    """KKT residuals (K1)–(K3) of ``(x, y)`` for problem (P); see the module docstring.

    Q (n, n), c (n,), A (m, n), l (m,), u (m,), x (n,), y (m,) → KKTResidual of three scalars.
    ``Q`` is symmetrised as the solver does.
    """
    Qs = 0.5 * (Q + Q.T)
    Ax = A @ x
    z = jnp.clip(Ax, l, u)
    return KKTResidual(
        primal=_inf_norm(Ax - z),
        dual=_inf_norm(Qs @ x + c + A.T @ y),
        complementarity=_inf_norm(z - jnp.clip(z + y, l, u)),
    )


def _merit(Qs, c, As, ls, us, x, y):
    """Largest KKT residual in scaled units: the polish keeps the candidate minimising it."""
    r = kkt_residual(Qs, c, As, ls, us, x, y)
    return jnp.maximum(jnp.maximum(r.primal, r.dual), r.complementarity)


# --------------------------------------------------------------------------------------------
# Scaling


@struct.dataclass
class _Scaled:
    """The Ruiz-scaled problem (step 1): x = D x̄, y = E ȳ / γ, z = z̄ / E."""

    Q: jax.Array      # (n, n)  γ D Q D
    c: jax.Array      # (n,)    γ D c
    A: jax.Array      # (m, n)  E A D
    l: jax.Array      # (m,)    E l
    u: jax.Array      # (m,)    E u
    D: jax.Array      # (n,)
    E: jax.Array      # (m,)
    gamma: jax.Array  # ()


def _limit(norm):
    return jnp.clip(jnp.where(norm < _SCALE_MIN, 1.0, norm), None, _SCALE_MAX)


def _ruiz(Q, c, A, l, u, sweeps: int) -> _Scaled:
    """Ruiz equilibration of ``[[Q, Aᵀ], [A, 0]]`` and cost scaling (OSQP §5.1)."""
    n, m = Q.shape[0], A.shape[0]

    def sweep(_, carry):
        D, E, Qk, Ak = carry
        col_x = jnp.maximum(jnp.max(jnp.abs(Qk), axis=0), jnp.max(jnp.abs(Ak), axis=0, initial=0.0))
        col_z = jnp.max(jnp.abs(Ak), axis=1, initial=0.0)
        dx = 1.0 / jnp.sqrt(_limit(col_x))  # (n,)
        dz = 1.0 / jnp.sqrt(_limit(col_z))  # (m,)
        return D * dx, E * dz, dx[:, None] * Qk * dx[None, :], dz[:, None] * Ak * dx[None, :]

    one = jnp.ones((), Q.dtype)
    D, E, Qk, Ak = jax.lax.fori_loop(
        0, sweeps, sweep, (jnp.ones(n, Q.dtype), jnp.ones(m, Q.dtype), Q, A)
    )
    ck = D * c
    q_norm = jnp.mean(jnp.max(jnp.abs(Qk), axis=0)) if n > 0 else one
    gamma = 1.0 / _limit(jnp.maximum(q_norm, _inf_norm(ck)))
    return _Scaled(Q=gamma * Qk, c=gamma * ck, A=Ak, l=E * l, u=E * u, D=D, E=E, gamma=gamma)


# --------------------------------------------------------------------------------------------
# ADMM (step 2)


def _row_kinds(ls, us):
    """(m,) bool masks: equality rows (for ρ), free rows (both bounds infinite)."""
    free = jnp.isneginf(ls) & jnp.isposinf(us)
    eq = (us - ls) <= _RHO_EQ_TOL
    return eq, free


def _admm(s: _Scaled, x, z, y, st: QPSettings):
    """``st.iters`` ADMM iterations (A1)–(A4) from ``(x̄, z̄, ȳ)``; returns the final iterate."""
    n = s.Q.shape[0]
    dt = s.Q.dtype
    eq, free = _row_kinds(s.l, s.u)
    tiny = jnp.finfo(dt).eps
    eye = jnp.eye(n, dtype=dt)

    def rho_vec(rho):
        r = jnp.where(eq, st.rho_eq_scale * rho, rho)
        return jnp.where(free, _RHO_MIN, jnp.clip(r, _RHO_MIN, _RHO_MAX))

    def run(carry, length):
        x, z, y, rho = carry
        R = rho_vec(rho)  # (m,)
        chol = linalg.cholesky(s.Q + st.sigma * eye + s.A.T @ (R[:, None] * s.A))  # (A1)

        def it(_, xzy):
            x, z, y = xzy
            xt = linalg.cho_solve(chol, st.sigma * x - s.c + s.A.T @ (R * z - y))  # (A1)
            zt = s.A @ xt
            x_new = st.alpha * xt + (1 - st.alpha) * x                               # (A2)
            zh = st.alpha * zt + (1 - st.alpha) * z
            z_new = jnp.clip(zh + y / R, s.l, s.u)                                   # (A3)
            y_new = y + R * (zh - z_new)                                             # (A4)
            return x_new, z_new, y_new

        x, z, y = jax.lax.fori_loop(0, length, it, (x, z, y))
        # OSQP's ρ estimate from the relative residuals; both ≈ 0 (converged) leaves ρ as it is.
        Ax, Qx, ATy = s.A @ x, s.Q @ x, s.A.T @ y
        r_p = _inf_norm(Ax - z) / (jnp.maximum(_inf_norm(Ax), _inf_norm(z)) + tiny)
        r_d = _inf_norm(Qx + s.c + ATy) / (
            jnp.maximum(jnp.maximum(_inf_norm(Qx), _inf_norm(ATy)), _inf_norm(s.c)) + tiny)
        rho = jnp.clip(rho * jnp.sqrt((r_p + tiny) / (r_d + tiny)), _RHO_MIN, _RHO_MAX)
        return x, z, y, rho

    n_stages, rest = divmod(st.iters, st.adapt_every)
    carry = (x, z, y, jnp.asarray(st.rho, dt))
    carry = jax.lax.fori_loop(0, n_stages, lambda _, cr: run(cr, st.adapt_every), carry)
    if rest:
        carry = run(carry, rest)
    return carry[:3]


# --------------------------------------------------------------------------------------------
# Equality-constrained KKT solves (polish and derivatives)


def _reg(st: QPSettings, dtype):
    if st.reg is not None:
        return st.reg
    return 1e-9 if jnp.finfo(dtype).bits >= 64 else 1e-6


def _kkt_solver(Qs, As, d, reg):
    """Solver for ``K(d) s = r`` (KKT), regularised to ``K_δ`` and refined against ``K``.

    Qs (n, n), As (m, n), d (m,) bool. Returns ``solve: (n + m,) → (n + m,)``, linear in ``r``
    and symmetric as an operator (module docstring).
    """
    n, m = Qs.shape[0], As.shape[0]
    Ad = jnp.where(d[:, None], As, 0.0)  # (m, n)
    K = jnp.block([[Qs, Ad.T], [Ad, jnp.diag(jnp.where(d, 0.0, -1.0))]])  # (n+m, n+m)
    shift = jnp.concatenate([jnp.full((n,), reg, Qs.dtype), jnp.where(d, -reg, 0.0)])
    factors = lu_factor(K + jnp.diag(shift))

    def solve(r):
        s = lu_solve(factors, r)
        return jax.lax.fori_loop(0, _REFINE_STEPS, lambda _, s: s + lu_solve(factors, r - K @ s), s)

    return solve


def _masks(s: _Scaled, v, y):
    """Active-set guess from a slack ``v`` and multipliers: OSQP's polish rule / the PDAS update.

    Returns (d, at_lower): d (m,) bool active rows (equality rows always), at_lower (m,) bool the
    active bound is l (equality rows: y < 0).
    """
    eq = s.l == s.u
    lower = y + (v - s.l) < 0
    upper = y + (v - s.u) > 0
    d = lower | upper | eq
    at_lower = jnp.where(eq, y < 0, lower)
    return d, at_lower


def _polish(s: _Scaled, x, z, y, st: QPSettings):
    """``st.polish_steps`` primal-dual active-set steps (step 3); best candidate by KKT merit."""
    n = s.Q.shape[0]
    reg = _reg(st, s.Q.dtype)
    d0, lo0 = _masks(s, z, y)
    merit0 = _merit(s.Q, s.c, s.A, s.l, s.u, x, y)
    merit0 = jnp.where(jnp.isnan(merit0), jnp.inf, merit0)  # a diverged ADMM iterate loses to any polish
    best = (x, y, d0, lo0, merit0, jnp.asarray(False))

    def step(_, carry):
        d, at_lower, best = carry
        b = jnp.where(at_lower, s.l, s.u)
        rhs = jnp.concatenate([-s.c, jnp.where(d, b, 0.0)])  # (KKT); where avoids 0·∞
        sol = _kkt_solver(s.Q, s.A, d, reg)(rhs)
        xp, yp = sol[:n], jnp.where(d, sol[n:], 0.0)
        merit = _merit(s.Q, s.c, s.A, s.l, s.u, xp, yp)
        better = merit < best[4]  # a NaN merit is never better
        best = jax.tree_util.tree_map(
            lambda new, old: jnp.where(better, new, old),
            (xp, yp, d, at_lower, merit, jnp.asarray(True)), best)
        d_next, lo_next = _masks(s, s.A @ xp, yp)
        return d_next, lo_next, best

    _, _, best = jax.lax.fori_loop(0, st.polish_steps, step, (d0, lo0, best))
    x, y, d, at_lower, _, polished = best
    return x, y, d, at_lower, polished


# --------------------------------------------------------------------------------------------
# The primal and its derivative rules


class _Solution(NamedTuple):
    x: jax.Array         # (n,)
    y: jax.Array         # (m,)
    d: jax.Array         # (m,) bool   active rows
    at_lower: jax.Array  # (m,) bool   active bound is l
    polished: jax.Array  # () bool
    scaled: _Scaled


def _solve(st: QPSettings, Q, c, A, l, u, x0, z0, y0) -> _Solution:
    """Scale, ADMM, polish, unscale. Plain JAX: the derivative rules wrap it."""
    Qs = 0.5 * (Q + Q.T)
    s = _ruiz(Qs, c, A, l, u, st.scaling_iters)
    x, z, y = _admm(s, x0 / s.D, z0 * s.E, y0 * s.gamma / s.E, st)
    x, y, d, at_lower, polished = _polish(s, x, z, y, st)
    return _Solution(x=s.D * x, y=s.E * y / s.gamma, d=d, at_lower=at_lower, polished=polished,
                     scaled=s)


def _kkt_apply_inverse(sol: _Solution, reg, r_x, r_y):
    """``K(d)⁻¹ [r_x; r_y]`` in unscaled units via the scaled system: K⁻¹ = T K̄⁻¹ P with
    P = diag(γD, E), T = diag(D, E/γ) (so K⁻¹ is symmetric, = P K̄⁻¹ P / γ)."""
    s = sol.scaled
    n = s.Q.shape[0]
    solve = _kkt_solver(s.Q, s.A, sol.d, reg)
    out = solve(jnp.concatenate([s.gamma * s.D * r_x, s.E * r_y]))
    return s.D * out[:n], jnp.where(sol.d, s.E * out[n:] / s.gamma, 0.0)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _qp_rev(st, Q, c, A, l, u, x0, z0, y0):
    sol = _solve(st, Q, c, A, l, u, x0, z0, y0)
    return sol.x, sol.y, sol.d & sol.at_lower, sol.d & ~sol.at_lower, sol.polished


def _qp_rev_fwd(st, Q, c, A, l, u, x0, z0, y0):
    sol = _solve(st, Q, c, A, l, u, x0, z0, y0)
    out = (sol.x, sol.y, sol.d & sol.at_lower, sol.d & ~sol.at_lower, sol.polished)
    return out, (sol, (x0, z0, y0))


def _qp_rev_bwd(st, res, cts):
    """Adjoint system (D2) and gradients (D3)."""
    sol, warm = res
    x_bar, y_bar = cts[0], cts[1]
    x, y, d = sol.x, sol.y, sol.d
    w_x, w_y = _kkt_apply_inverse(sol, _reg(st, x.dtype), x_bar, jnp.where(d, y_bar, 0.0))  # (D2)
    Q_bar = -0.5 * (jnp.outer(w_x, x) + jnp.outer(x, w_x))                                 # (D3)
    c_bar = -w_x
    A_bar = -(jnp.outer(jnp.where(d, y, 0.0), w_x) + jnp.outer(w_y, x))
    l_bar = jnp.where(d & sol.at_lower, w_y, 0.0)
    u_bar = jnp.where(d & ~sol.at_lower, w_y, 0.0)
    return (Q_bar, c_bar, A_bar, l_bar, u_bar) + tuple(jnp.zeros_like(w) for w in warm)


_qp_rev.defvjp(_qp_rev_fwd, _qp_rev_bwd)


@partial(jax.custom_jvp, nondiff_argnums=(0,))
def _qp_fwd(st, Q, c, A, l, u, x0, z0, y0):
    sol = _solve(st, Q, c, A, l, u, x0, z0, y0)
    return sol.x, sol.y


@_qp_fwd.defjvp
def _qp_fwd_jvp(st, primals, tangents):
    """Tangent system (D1)."""
    Q, c, A, l, u, x0, z0, y0 = primals
    dQ, dc, dA, dl, du = tangents[:5]
    sol = _solve(st, Q, c, A, l, u, x0, z0, y0)
    x, y, d = sol.x, sol.y, sol.d
    r_x = -(0.5 * (dQ + dQ.T) @ x + dc + dA.T @ jnp.where(d, y, 0.0))
    r_y = jnp.where(d, jnp.where(sol.at_lower, dl, du) - dA @ x, 0.0)
    dx, dy = _kkt_apply_inverse(sol, _reg(st, x.dtype), r_x, r_y)
    return (x, y), (dx, dy)


# --------------------------------------------------------------------------------------------
# Public API


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _prepare(Q, c, A, l, u, warm_start, iters, settings):
    """Shape/value checks and the common dtype; returns arrays, warm start and settings."""
    Q, c = jnp.asarray(Q), jnp.asarray(c)
    for name, v in (("Q", Q), ("c", c), ("A", A), ("l", l), ("u", u)):
        if v is not None and jnp.iscomplexobj(v):
            raise TypeError(f"{name}: expected a real array, got dtype {jnp.asarray(v).dtype}")
    if Q.ndim != 2 or Q.shape[0] != Q.shape[1]:
        raise ValueError(f"Q: expected shape (n, n), got {Q.shape}")
    n = Q.shape[0]
    if c.shape != (n,):
        raise ValueError(f"c: expected shape ({n},) to match Q {Q.shape}, got {c.shape}")
    if A is None and l is None and u is None:
        A, l, u = jnp.zeros((0, n)), jnp.zeros((0,)), jnp.zeros((0,))
    for name, v in (("A", A), ("l", l), ("u", u)):
        if v is None:
            raise ValueError(f"{name}: expected an array (A, l, u may only be None together)")
    A, l, u = jnp.asarray(A), jnp.asarray(l), jnp.asarray(u)
    if A.ndim != 2 or A.shape[1] != n:
        raise ValueError(f"A: expected shape (m, {n}) to match Q {Q.shape}, got {A.shape}")
    m = A.shape[0]
    for name, v in (("l", l), ("u", u)):
        if v.shape != (m,):
            raise ValueError(f"{name}: expected shape ({m},) to match A {A.shape}, got {v.shape}")
    dtype = jnp.result_type(Q, c, A, l, u)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    Q, c, A, l, u = (v.astype(dtype) for v in (Q, c, A, l, u))

    for name, v in (("Q", Q), ("c", c), ("A", A)):
        if _is_concrete(v) and not np.all(np.isfinite(np.asarray(v))):
            raise ValueError(f"{name}: expected finite values, got NaN or inf")
    if _is_concrete(l) and _is_concrete(u):
        ln, un = np.asarray(l), np.asarray(u)
        for name, v in (("l", ln), ("u", un)):
            if np.any(np.isnan(v)):
                raise ValueError(f"{name}: expected numbers or ±inf, got NaN at rows "
                                 f"{np.flatnonzero(np.isnan(v)).tolist()}")
        if np.any(np.isposinf(ln)):
            raise ValueError(f"l: +inf makes rows {np.flatnonzero(np.isposinf(ln)).tolist()} infeasible")
        if np.any(np.isneginf(un)):
            raise ValueError(f"u: -inf makes rows {np.flatnonzero(np.isneginf(un)).tolist()} infeasible")
        bad = np.flatnonzero(ln > un)
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"l, u: expected l ≤ u, got l > u at rows {bad.tolist()} "
                             f"(first: l[{i}] = {ln[i]}, u[{i}] = {un[i]})")

    if settings is None:
        settings = QPSettings()
    if not isinstance(settings, QPSettings):
        raise TypeError(f"settings: expected a QPSettings, got {type(settings).__name__}")
    if iters is not None:
        settings = dataclasses.replace(settings, iters=iters)

    if warm_start is None:
        x0, z0, y0 = jnp.zeros(n, dtype), jnp.zeros(m, dtype), jnp.zeros(m, dtype)
    else:
        if isinstance(warm_start, QPInfo):
            warm_start = (warm_start.x, warm_start.z, warm_start.y)
        if not isinstance(warm_start, (tuple, list)) or len(warm_start) != 3:
            raise TypeError("warm_start: expected None, a QPInfo or a tuple (x, z, y), got "
                            f"{type(warm_start).__name__}")
        x0, z0, y0 = (jnp.asarray(v).astype(dtype) for v in warm_start)
        for name, v, size in (("warm_start x", x0, n), ("warm_start z", z0, m), ("warm_start y", y0, m)):
            if v.shape != (size,):
                raise ValueError(f"{name}: expected shape ({size},), got {v.shape}")
            if _is_concrete(v) and not np.all(np.isfinite(np.asarray(v))):
                raise ValueError(f"{name}: expected finite values, got NaN or inf")
    return (Q, c, A, l, u, x0, z0, y0), settings


def solve_qp(Q, c, A, l, u, *, iters: int | None = None, warm_start=None,
             settings: QPSettings | None = None):
    """Solve ``min ½xᵀQx + cᵀx s.t. l ≤ Ax ≤ u`` (module docstring (P)); reverse-mode rule (D2–D3).

    Args:
      Q: (n, n) symmetric PSD (symmetrised if not). c: (n,). A: (m, n), m ≥ 0 (``A = l = u =
        None`` for no constraints). l, u: (m,), ``l ≤ u``, ±inf for one-sided rows, ``l = u`` for
        equalities.
      iters: ADMM iterations (overrides ``settings.iters``).
      warm_start: ``None``, a ``QPInfo`` from ``solve_qp_with_info`` or a tuple ``(x, z, y)``
        of shapes ((n,), (m,), (m,)).
      settings: ``QPSettings`` (static).
    Returns:
      x: (n,), differentiable with respect to Q, c, A, l, u by ``jax.custom_vjp`` (also under
      ``vmap``/``jit``). Use ``solve_qp_jvp`` for forward mode (``jacfwd``).
    """
    args, st = _prepare(Q, c, A, l, u, warm_start, iters, settings)
    return _qp_rev(st, *args)[0]


def solve_qp_jvp(Q, c, A, l, u, *, iters: int | None = None, warm_start=None,
                 settings: QPSettings | None = None):
    """``solve_qp`` with a ``jax.custom_jvp`` rule (D1) instead: use with ``jacfwd``/``jvp``.

    Same arguments and primal as ``solve_qp``. Reverse mode also works (JAX transposes the linear
    tangent solve), but ``solve_qp`` is the cheaper choice for gradients.
    """
    args, st = _prepare(Q, c, A, l, u, warm_start, iters, settings)
    return _qp_fwd(st, *args)[0]


def solve_qp_with_info(Q, c, A, l, u, *, iters: int | None = None, warm_start=None,
                       settings: QPSettings | None = None) -> QPInfo:
    """``solve_qp`` that also returns the multipliers ``y``, ``z = Π(Ax)``, the KKT residuals and
    the active set, as a ``QPInfo`` (pass it back as ``warm_start``). ``x`` and ``y`` are
    differentiable (reverse mode, (D2) with ``ȳ``); the diagnostics are not."""
    args, st = _prepare(Q, c, A, l, u, warm_start, iters, settings)
    x, y, lower, upper, polished = _qp_rev(st, *args)
    Q, c, A, l, u = args[:5]
    xs, ys = jax.lax.stop_gradient(x), jax.lax.stop_gradient(y)
    return QPInfo(
        x=x, y=y, z=jnp.clip(A @ xs, l, u),
        residual=kkt_residual(*(jax.lax.stop_gradient(v) for v in (Q, c, A, l, u)), xs, ys),
        active_lower=lower, active_upper=upper, polished=polished,
    )


__all__ = ["QPInfo", "QPSettings", "KKTResidual", "kkt_residual", "solve_qp", "solve_qp_jvp",
           "solve_qp_with_info"]
