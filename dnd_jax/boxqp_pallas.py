r"""The box QP's active-set loop (``dnd_jax.boxqp``, steps 1–3) as one Pallas kernel, for the GPU.

Why a kernel: on a GPU at batch 1 each active-set step of the XLA path is a cuSOLVER Cholesky,
four cuBLAS triangular solves, a dozen small fusions and the ``while_loop``'s trip to the host
for its predicate — about 150 µs for a 12 × 12 problem whose arithmetic takes well under 1 µs
(benchmarks/NOTES.md, H100). Here the whole solve — the start, every step, the stopping test —
runs inside one program on a (P, P) tile held in registers (P = the next power of two ≥ m, at
least 16; rows beyond m are padded so that they stay free at zero and change nothing):
one kernel launch per problem, and under ``vmap`` one program per problem of the batch.

Same algorithm, same iterates as ``boxqp._solve`` up to rounding — both run
``boxqp.active_set_step`` — only the linear solve differs.
The face systems ``(K + δ diag(d)) s = r`` are solved with the matrix's inverse formed by the
sweep operator (Goodnight 1979: pivoting on every diagonal entry of a symmetric positive
definite matrix in turn maps A to −A⁻¹, each pivot a rank-one update of the whole tile — no
row or column of the tile is addressed by a dynamic index, which Triton cannot do), followed, as
in the XLA path, by one step of iterative refinement against K itself. Gaussian elimination
without pivoting is backward stable on symmetric positive definite matrices (Higham 2002,
Thm 10.5; the pivots are the Schur complements, all positive), like the Cholesky factorisation
it replaces. ``tests/test_boxqp.py`` checks the kernel (``interpret=True`` on the CPU, where CI
runs) against the XLA path and ``qpsolvers``.

The kernel computes the forward solve only; ``boxqp``'s custom VJP (rule (D)) is unchanged.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

from dnd_jax import boxqp

MIN_TILE = 16  # Triton tiles: powers of two; 16 keeps a 12-row contact problem in one warp's registers
MAX_TILE = 64  # larger problems take the XLA path (a 64 × 64 tile is already 4096 registers' worth)


def tile_size(m: int) -> int:
    """P: the next power of two ≥ m, at least ``MIN_TILE``."""
    P = MIN_TILE
    while P < m:
        P *= 2
    return P


def _matvec(A, x):
    """A x for a tile A (P, P) and x (P,) by broadcast and row sums (Triton's dot wants ≥ 16 × 16
    operands in both dimensions; this is exact and as fast at this size)."""
    return jnp.sum(A * x[None, :], axis=1)


def _inverse_spd(A, rows, cols, idx):
    """A⁻¹ of a symmetric positive definite tile (P, P) by the sweep operator (module docstring):
    sweeping pivot k maps a_kk → −1/a_kk, a_ik → a_ik/a_kk, a_kj → a_kj/a_kk and
    a_ij → a_ij − a_ik a_kj / a_kk (i, j ≠ k); all P pivots give −A⁻¹."""

    def sweep(k, B):
        col = jnp.sum(jnp.where(cols == k, B, 0.0), axis=1)  # B[:, k]
        row = jnp.sum(jnp.where(rows == k, B, 0.0), axis=0)  # B[k, :]
        inv_d = 1.0 / jnp.sum(jnp.where(idx == k, col, 0.0))
        out = B - (col[:, None] * inv_d) * row[None, :]
        out = jnp.where(cols == k, col[:, None] * inv_d, out)
        out = jnp.where(rows == k, row[None, :] * inv_d, out)
        return jnp.where((rows == k) & (cols == k), -inv_d, out)

    return -lax.fori_loop(0, A.shape[0], sweep, A)


def _refined_solve(K, d, reg, r, rows, cols, idx):
    """(K + δ diag(d))⁻¹ r plus one refinement step against K (``boxqp._refined_solve``)."""
    H = _inverse_spd(K + jnp.where((rows == cols) & (d[:, None] > 0), reg, 0.0), rows, cols, idx)
    s = _matvec(H, r)
    return s + _matvec(H, r - _matvec(K, s))


def _kernel(iters, rel, S_ref, c_ref, l_ref, u_ref, y_ref, z_ref, flags_ref):
    """``boxqp._solve`` on one padded problem. Outputs y, z (P,) and flags (P,) int32 =
    lower + 2 upper + 4 steps."""
    S, c, l, u = S_ref[...], c_ref[...], l_ref[...], u_ref[...]
    P = S.shape[0]
    rows = lax.broadcasted_iota(jnp.int32, (P, P), 0)
    cols = lax.broadcasted_iota(jnp.int32, (P, P), 1)
    idx = lax.broadcasted_iota(jnp.int32, (P,), 0)
    diag = jnp.sum(jnp.where(rows == cols, S, 0.0), axis=1)
    reg = rel * jnp.max(diag)
    one, zero = jnp.ones_like(c), jnp.zeros_like(c)
    fixed = l == u
    lower = jnp.where(c < l, one, zero)
    upper = jnp.where(c > u, one, zero)
    z = jnp.where(c < l, l, jnp.where(c > u, u, c))
    y = _refined_solve(S, one, reg, z - c, rows, cols, idx)  # S⁻¹ (z − c)

    def face(on_l, on_u):  # (A1) by the sweep operator on K(d)
        d = on_l | on_u
        K = jnp.where(d[:, None] & d[None, :], S, 0.0) + jnp.where((rows == cols) & ~d[:, None], 1.0, 0.0)
        b = jnp.where(on_l, l, u)
        return jnp.where(d, _refined_solve(K, jnp.where(d, one, zero), reg, jnp.where(d, b - c, 0.0),
                                           rows, cols, idx), 0.0)

    def step(carry):  # the masks travel as 0/1 floats in the loop's carry
        z, y, lower, upper, k, _ = carry
        z, y, on_l, on_u, done = boxqp.active_set_step(lambda v: _matvec(S, v), face, c, l, u, fixed,
                                                       z, y, lower > 0, upper > 0)
        return (z, y, jnp.where(on_l, one, zero), jnp.where(on_u, one, zero), k + 1,
                jnp.where(done, jnp.int32(1), jnp.int32(0)))

    def more(carry):
        return (carry[4] < iters) & (carry[5] == 0)

    start = (z, y, lower, upper, jnp.int32(0), jnp.int32(0))
    z, y, lower, upper, steps, _ = lax.while_loop(more, step, start)
    y_ref[...] = y
    z_ref[...] = z
    flags_ref[...] = lower.astype(jnp.int32) + 2 * upper.astype(jnp.int32) + 4 * steps


def _pad(S, c, l, u, P):
    """Rows m..P−1: S = I there (zero coupling), c = l = u = 0: free at z = 0, y = 0."""
    m = S.shape[0]
    if m == P:
        return S, c, l, u
    Sp = jnp.eye(P, dtype=S.dtype).at[:m, :m].set(S)
    pad = lambda v: jnp.zeros((P,), v.dtype).at[:m].set(v)  # noqa: E731
    return Sp, pad(c), pad(l), pad(u)


@functools.partial(jax.jit, static_argnames=("iters", "rel", "interpret"))
def solve(S, c, l, u, *, iters: int, rel: float, interpret: bool = False):
    """``boxqp._solve(iters, S, c, l, u)`` by the kernel: S (m, m) symmetric positive definite,
    c, l, u (m,), m ≤ ``MAX_TILE``; ``rel`` the regulariser δ / max diag(S).
    → (y, z, lower, upper, steps) as ``boxqp._solve``."""
    m = S.shape[0]
    P = tile_size(m)
    if P > MAX_TILE:
        raise ValueError(f"S: expected at most {MAX_TILE} rows for the Pallas kernel, got {m}")
    Sp, cp, lp, up = _pad(S, c, l, u, P)
    vec = jax.ShapeDtypeStruct((P,), S.dtype)
    kwargs = {}
    if not interpret:
        from jax.experimental.pallas import triton as pl_triton

        kwargs["compiler_params"] = pl_triton.CompilerParams(num_warps=1, num_stages=1)
    y, z, flags = pl.pallas_call(
        functools.partial(_kernel, iters, rel),
        out_shape=(vec, vec, jax.ShapeDtypeStruct((P,), jnp.int32)),
        interpret=interpret, **kwargs)(Sp, cp, lp, up)
    flags = flags[:m]
    return y[:m], z[:m], (flags & 1) > 0, (flags & 2) > 0, flags[0] // 4


__all__ = ["MAX_TILE", "solve", "tile_size"]
