r"""A small box-constrained QP, solved exactly by primal active-set steps, with KKT derivatives.

The contact QP of the rollout (``dnd_jax.contact``) has n = 78 variables but only m = 12 rows,

    min_x ½ (x − x₀)ᵀ W (x − x₀)   s.t.  l ≤ A x ≤ u,         W ≻ 0 (n, n), A (m, n)       (P)

and reduces exactly to m variables in the rows' space. For a feasible z = A x the cheapest x
with A x = z is ``x = x₀ + W⁻¹Aᵀ S⁻¹ (z − c)``, ``S = A W⁻¹ Aᵀ`` (m, m), ``c = A x₀``, at cost
``½ (z − c)ᵀ S⁻¹ (z − c)``; so (P) is

    min_z ½ (z − c)ᵀ S⁻¹ (z − c)   s.t.  l ≤ z ≤ u                                          (B)

(S ≻ 0 when A has full row rank). This module solves (B) for one problem (callers ``vmap``) in
the variable ``y = S⁻¹ (z − c)`` (m,), the gradient of (B)'s cost at z. Then
``x* = x₀ + W⁻¹Aᵀ y`` and ``A x* = c + S y``; in ``dnd_jax.qp``'s sign convention (multiplier of
(P) positive at u) the multiplier of (P) is ``−y``.

KKT conditions of (B), in y (with z = c + S y):

    y_i = 0           where l_i < z_i < u_i        (free)
    y_i ≥ 0, z_i = l_i                               (active at the lower bound)             (K)
    y_i ≤ 0, z_i = u_i                               (active at the upper bound)

Algorithm (primal active set, Nocedal & Wright 2006 Alg. 16.3, on the box; static shapes)
-----------------------------------------------------------------------------------------------
A feasible iterate z (with its y = S⁻¹ (z − c)) and a working set 𝓦 = 𝓛 ∪ 𝓤 of rows held at
l (𝓛) or u (𝓤). Start: z = Π(c) (Π clips to [l, u]), 𝓛 = {c_i < l_i}, 𝓤 = {c_i > u_i}, and
y = S⁻¹ (z − c) by one Cholesky of S. Then at most ``iters`` steps (a ``lax.while_loop`` that
stops at the first step that proves (K), below; under ``vmap`` it runs until every problem of
the batch has, the finished ones' steps being the identity):

1. the minimiser of (B) on the face of 𝓦 (d = mask of 𝓦, b = l on 𝓛, u on 𝓤):

       S_dd y*_d = b_d − c_d,  y*_f = 0,   z* = c + S y*                                    (A1)

   solved as ``K(d) y* = d ∘ (b − c)`` with ``K(d) = diag(d) S diag(d) + diag(1 − d)`` (SPD,
   one m × m Cholesky of ``K(d) + δ diag(d)``, δ = 1e-12 (float64) / 1e-6 (float32) × max
   diag(S), and one step of iterative refinement against K(d): exact for S ≻ 0 to
   O((δ/λ_min(S))²), and still finite if two rows coincide);
2. the ratio test: the largest α ≤ 1 with z + α (z* − z) feasible; step
   ``z ← z + α (z* − z)``, ``y ← y + α (y* − y)`` (z = c + S y is linear in y);
3. α < 1: add the blocking row(s) to 𝓦 at the bound they hit. α = 1 (z = z* is the face's
   minimiser): drop from 𝓦 every row whose multiplier has the wrong sign (y*_i < 0 on 𝓛,
   y*_i > 0 on 𝓤; never a row with l_i = u_i). No wrong sign: (K) holds, every further
   step is the identity, and the loop stops.

Every iterate is feasible and the cost never increases, so a step budget that runs out leaves
a feasible, suboptimal point, never an infeasible one. At the solution y is that of (A1) for
the final 𝓦: exact to rounding. On 2000 random contact states (random poses, cameras, soft
and hard contacts, points below the ground) every problem reached (K) within 20 steps with the
mass metric and 24 with the identity metric (99 % within 12 / 16); hence the default
``iters = 24``. ``tests/test_boxqp.py`` checks convergence at the default and non-convergence
at 2 steps. ``BoxQPInfo.residual`` is the natural
residual ``‖z − Π(z − κ ∘ y)‖∞`` (κ = diag(S)), zero iff (K) holds. (The faster primal-dual
active-set / semismooth-Newton iteration, all rows switched at once, cycles on ~40 % of these
problems: their S is far from an M-matrix.)

On a GPU the forward solve runs as one Pallas kernel per problem (``dnd_jax.boxqp_pallas``:
the same steps, the face systems by the sweep operator on a register tile instead of library
Cholesky calls, no trip to the host per step); ``kernel="auto"`` picks it there and this
module's XLA path elsewhere. The derivative below serves both.

Derivatives (implicit function theorem on (A1) at the returned active set; ``jax.custom_vjp``)
-----------------------------------------------------------------------------------------------
With the active set fixed, ``S_dd y_d = b_d − c_d`` and ``y_f = 0`` give
``dy = K(d)⁻¹ d ∘ (db − dc − dS y)``. For a cotangent ȳ, with ``w = K(d)⁻¹ (d ∘ ȳ)`` (zero on
free rows; K symmetric, so this is the transpose):

    c̄ = −w,   S̄ = −½ (w yᵀ + y wᵀ),   l̄ = w on 𝓛 (0 elsewhere),   ū = w on 𝓤                  (D)

(``solve_box_qp_with_info`` also returns z = c + S y; its cotangent z̄ adds z̄ to c̄,
½ (z̄ yᵀ + y z̄ᵀ) to S̄ and S z̄ to ȳ before the solve.) S is symmetrised before the solve (``½ (S + Sᵀ)`` is what is solved), so S̄ is symmetric and
matches finite differences taken entry by entry. A bound that binds gets its gradient (the
soft-contact box ε/b̂ of ``dnd_jax.contact`` passes ∂/∂b̂ through l̄, ū); a bound that does not
bind gets 0. Where the active set changes under the perturbation (a weakly active row, y_i = 0
and z_i at its bound) this is the one-sided derivative of the returned active set. Reverse mode
only (no JVP rule: nothing in the package differentiates the QP forward).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dnd_jax import linalg

DEFAULT_ITERS = 24
REG_REL_F64, REG_REL_F32 = 1e-12, 1e-6  # δ / max diag(S) of the factorisations (_refined_solve)


class BoxQPInfo(NamedTuple):
    """The solution of (B) and its diagnostics (module docstring)."""

    y: jax.Array         # (m,)  y = S⁻¹ (z − c): ≥ 0 at l, ≤ 0 at u, 0 on free rows
    z: jax.Array         # (m,)  z = c + S y, the rows' values at the solution (feasible)
    lower: jax.Array     # (m,) bool  rows active at l
    upper: jax.Array     # (m,) bool  rows active at u
    residual: jax.Array  # ()  ‖z − Π(z − κ ∘ y)‖∞, κ = diag(S): 0 iff (K) holds (no gradient)
    steps: jax.Array     # ()  int32, active-set steps taken (≤ iters; the last one proved (K))


def _face_matrix(S, d):
    """K(d) = diag(d) S diag(d) + diag(1 − d), d (m,) bool.  → (m, m)"""
    return jnp.where(d[:, None] & d[None, :], S, 0.0) + jnp.diag(jnp.where(d, 0.0, 1.0))


def _refined_solve(K, d, reg, r):
    """K⁻¹ r by the Cholesky factor of K + diag(δ d) and one refinement step against K itself:
    the error is O((δ/λ_min)²), and an exactly singular active block (two coincident rows)
    still factorises (its null-space split of y stays bounded; z and x do not see it)."""
    L = linalg.cholesky(K + jnp.diag(jnp.where(d, reg, 0.0)))
    s = linalg.cho_solve(L, r)
    return s + linalg.cho_solve(L, r - K @ s)


def _face_solve(S, c, l, u, lower, upper, reg):
    """(A1) for the working set (lower, upper) (m,) bool.  → y* (m,)"""
    d = lower | upper
    b = jnp.where(lower, l, u)
    y = _refined_solve(_face_matrix(S, d), d, reg, jnp.where(d, b - c, 0.0))  # where: no ±inf − c
    return jnp.where(d, y, 0.0)


def _residual(S, l, u, y, z):
    """Natural residual ‖z − Π(z − κ ∘ y)‖∞, κ = diag(S): 0 iff (K) holds.  → ()"""
    return jnp.max(jnp.abs(z - jnp.clip(z - jnp.diagonal(S) * y, l, u)), initial=0.0)


def _regulariser_rel(dtype) -> float:
    """REG_REL for ``dtype``: δ / max diag(S)."""
    return REG_REL_F64 if jnp.finfo(dtype).bits >= 64 else REG_REL_F32


def _regulariser(S):
    """δ = REG_REL × max diag(S) (a constant for the derivative).  → ()"""
    return _regulariser_rel(S.dtype) * jax.lax.stop_gradient(jnp.max(jnp.diagonal(S)))


def _solve(iters, kernel, S, c, l, u):
    """Steps 1–3 from z = Π(c), until (K) or ``iters`` steps.  → (y, z, lower, upper, steps)

    ``kernel`` (static, resolved by ``resolve_kernel``): "xla" (below) or "pallas" / "interpret"
    (the same steps in one Pallas kernel, ``dnd_jax.boxqp_pallas``)."""
    if kernel != "xla":
        from dnd_jax import boxqp_pallas

        return boxqp_pallas.solve(S, c, l, u, iters=iters, rel=_regulariser_rel(S.dtype),
                                  interpret=kernel == "interpret")
    reg = _regulariser(S)
    fixed = l == u  # never dropped: any multiplier sign is right
    lower, upper = c < l, c > u
    z = jnp.where(lower, l, jnp.where(upper, u, c))
    every = jnp.ones_like(fixed)
    y = _refined_solve(S, every, reg, z - c)  # S⁻¹ (z − c)

    def step(carry):
        z, y, lower, upper, k, _ = carry
        face = lambda lower, upper: _face_solve(S, c, l, u, lower, upper, reg)  # noqa: E731
        z, y, lower, upper, done = active_set_step(lambda v: S @ v, face, c, l, u, fixed, z, y, lower, upper)
        return z, y, lower, upper, k + 1, done

    def more(carry):
        return (carry[4] < iters) & ~carry[5]

    start = (z, y, lower, upper, jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    z, y, lower, upper, steps, _ = jax.lax.while_loop(more, step, start)
    return y, z, lower, upper, steps


def active_set_step(S_times, face_solve, c, l, u, fixed, z, y, lower, upper):
    """Steps 1–3 once (module docstring), for the XLA path and the Pallas kernel alike.

    ``S_times(v)`` = S v; ``face_solve(lower, upper)`` = y* of (A1) for that working set; c, l,
    u, z, y (m,); fixed, lower, upper (m,) bool. Only operations with a Triton rule (no
    ``jnp.any``, no ``initial=``).  → (z, y, lower, upper, done: () bool, (K) proved)"""
    d = lower | upper
    y_f = face_solve(lower, upper)  # (A1)
    z_f = c + S_times(y_f)
    dz = z_f - z
    over_u, under_l = ~d & (z_f > u), ~d & (z_f < l)
    # Ratio test; z is feasible, so each ratio is ≥ 0 up to rounding (clipped).
    ratio = jnp.where(over_u, (u - z) / jnp.where(over_u, dz, 1.0),
                      jnp.where(under_l, (l - z) / jnp.where(under_l, dz, 1.0), jnp.inf))
    ratio = jnp.maximum(ratio, 0.0)
    alpha = jnp.minimum(1.0, jnp.min(ratio))
    full = alpha >= 1.0
    block = ~full & (ratio <= alpha)
    z = jnp.where(block & under_l, l, jnp.where(block & over_u, u, z + alpha * dz))
    y = y + alpha * (y_f - y)
    drop_l, drop_u = full & lower & (y_f < 0) & ~fixed, full & upper & (y_f > 0) & ~fixed
    lower = (lower & ~drop_l) | (block & under_l)
    upper = (upper & ~drop_u) | (block & over_u)
    dropped = jnp.max(jnp.where(drop_l | drop_u, 1.0, 0.0))
    return z, y, lower, upper, full & (dropped == 0.0)  # the face's minimiser with right signs: (K)


@partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _box_qp(iters, kernel, S, c, l, u):
    return _solve(iters, kernel, S, c, l, u)


def _box_qp_fwd(iters, kernel, S, c, l, u):
    out = _solve(iters, kernel, S, c, l, u)
    y, _, lower, upper, _ = out
    return out, (S, y, lower, upper)


def _box_qp_bwd(iters, kernel, saved, cts):
    """(D): one solve with K(d) of the returned working set (z's cotangent: z = c + S y)."""
    S, y, lower, upper = saved
    y_bar = cts[0] + S @ cts[1]  # z = c + S y
    d = lower | upper
    w = jnp.where(d, _refined_solve(_face_matrix(S, d), d, _regulariser(S), jnp.where(d, y_bar, 0.0)), 0.0)
    S_bar = -0.5 * (jnp.outer(w, y) + jnp.outer(y, w)) + 0.5 * (jnp.outer(cts[1], y) + jnp.outer(y, cts[1]))
    return S_bar, cts[1] - w, jnp.where(lower, w, 0.0), jnp.where(upper, w, 0.0)


_box_qp.defvjp(_box_qp_fwd, _box_qp_bwd)


KERNELS = ("auto", "xla", "pallas", "interpret")


def resolve_kernel(kernel: str, m: int, dtype=jnp.float32) -> str:
    """The forward solver for an (m, m) problem in ``dtype``: ``"auto"`` → the Pallas kernel on a
    GPU in float32 (one launch per problem instead of library calls per step,
    ``dnd_jax.boxqp_pallas``; float32 is what was run there), the XLA path otherwise;
    ``"pallas"`` asks for the kernel whatever the dtype (it needs a GPU: Pallas's Triton
    backend); ``"interpret"`` runs the kernel's program through Pallas's interpreter (tests on
    the CPU)."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel: expected one of {KERNELS}, got {kernel!r}")
    if kernel == "auto":
        from dnd_jax.boxqp_pallas import MAX_TILE, tile_size

        gpu32 = jax.default_backend() == "gpu" and jnp.dtype(dtype) == jnp.float32
        return "pallas" if gpu32 and tile_size(m) <= MAX_TILE else "xla"
    return kernel


def _prepare(S, c, l, u, iters):
    S, c, l, u = (jnp.asarray(v) for v in (S, c, l, u))
    if S.ndim != 2 or S.shape[0] != S.shape[1]:
        raise ValueError(f"S: expected shape (m, m), got {S.shape}")
    m = S.shape[0]
    for name, v in (("c", c), ("l", l), ("u", u)):
        if v.shape != (m,):
            raise ValueError(f"{name}: expected shape ({m},) to match S {S.shape}, got {v.shape}")
    if not isinstance(iters, (int, np.integer)) or isinstance(iters, bool) or iters < 1:
        raise ValueError(f"iters: expected an int ≥ 1, got {iters!r}")
    dtype = jnp.result_type(S, c, l, u)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    S, c, l, u = (v.astype(dtype) for v in (S, c, l, u))
    if not any(isinstance(v, jax.core.Tracer) for v in (l, u)):
        bad = np.flatnonzero(np.asarray(l) > np.asarray(u))
        if bad.size:
            raise ValueError(f"l, u: expected l ≤ u, got l > u at rows {bad.tolist()}")
    return 0.5 * (S + S.T), c, l, u, int(iters)


def solve_box_qp(S, c, l, u, *, iters: int = DEFAULT_ITERS, kernel: str = "auto"):
    """Solve (B) ``min_z ½ (z − c)ᵀ S⁻¹ (z − c) s.t. l ≤ z ≤ u``; returns ``y = S⁻¹ (z* − c)``.

    Args:
      S: (m, m) symmetric positive definite (symmetrised if not). c: (m,). l, u: (m,), l ≤ u,
        ±inf allowed for open sides.
      iters: active-set steps (1–3 of the module docstring), static.
      kernel: the forward solver, static: "auto" (the Pallas kernel on a GPU in float32, else "xla"),
        "xla", "pallas" or "interpret" (``resolve_kernel``). The derivative is rule (D) for all.
    Returns:
      y: (m,), differentiable w.r.t. S, c, l, u (reverse mode, rule (D)); ``z* = c + S y``.
    """
    S, c, l, u, iters = _prepare(S, c, l, u, iters)
    return _box_qp(iters, resolve_kernel(kernel, S.shape[0], S.dtype), S, c, l, u)[0]


def solve_box_qp_with_info(S, c, l, u, *, iters: int = DEFAULT_ITERS, kernel: str = "auto") -> BoxQPInfo:
    """``solve_box_qp`` with z, the active set and the KKT residual (a ``BoxQPInfo``)."""
    S, c, l, u, iters = _prepare(S, c, l, u, iters)
    y, z, lower, upper, steps = _box_qp(iters, resolve_kernel(kernel, S.shape[0], S.dtype), S, c, l, u)
    res = _residual(*(jax.lax.stop_gradient(v) for v in (S, l, u, y, z)))
    return BoxQPInfo(y=y, z=z, lower=lower, upper=upper, residual=res, steps=steps)


__all__ = ["BoxQPInfo", "DEFAULT_ITERS", "KERNELS", "resolve_kernel", "solve_box_qp", "solve_box_qp_with_info"]
