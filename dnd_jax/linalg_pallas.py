r"""M⁻¹ B for the rollout's 75 × 75 mass matrix as one Pallas kernel, for the GPU.

Why a kernel: at batch 1 on an H100 the library route for Eq. 9 — cuSOLVER's Cholesky of M and
two cuBLAS triangular solves for the 13 right-hand sides (q̈ and the contact QP's M⁻¹ A_qᵀ,
``contact.shares_mass_solve``) — took ≈ 39 + 2 × 24 µs per step (benchmarks/NOTES.md), the
largest single costs of a step whose arithmetic is ≈ 0.3 MFLOP. Here the whole solve is one
program on a (P, P) register tile, P = 128: the augmented matrix [M | B] (n + k ≤ P columns,
rows n..P−1 zero) is reduced by Gauss–Jordan elimination without pivoting,

    for k = 0 … n−1:   r ← A[k, :] / A[k, k],   A[i, :] ← A[i, :] − A[i, k] r  (i ≠ k),   A[k, :] ← r,

after which the first n columns are I and the next k are M⁻¹ B. Each pivot is a rank-one update
of the whole tile; row k and column k are taken by masked sums, so no row or column is
addressed by a dynamic index (which Triton cannot do). The pivots are those of Gaussian
elimination, M's Schur complements, all positive for a symmetric positive definite M, so no
pivoting is needed. No refinement step: the library route has none either. Accuracy, measured:
float32 error against float64 within 3× of the float32 Cholesky route's on MuJoCo's M
(``tests/test_linalg.py``); 1.8e-6 relative on the H100.

Under ``vmap`` the kernel runs one program per state of the batch. Reverse mode by
``linalg.spd_solve``'s custom VJP, whose cotangent solve is this same kernel.
``tests/test_linalg.py`` checks it (``interpret=True`` on the CPU, where CI runs) against
MuJoCo C's ``mj_solveM`` on the body's M, and that it lowers to Triton for CUDA.

Measured on an H100 (2026-12-14, benchmarks/NOTES.md): ≈ 80 µs per solve at batch 1 — each
pivot waits on two block-wide reductions, ≈ 1 µs — about the library route's ≈ 87 µs. The
window is still faster with it (4.17 against 4.88 ms in one run): one kernel where the library
route's three calls also split XLA's CUDA graphs, so the host enqueues the window in a quarter
of the time. Batched it is 2× slower than the library, so "auto" takes it on a GPU only up to
``linalg.KERNEL_MAX_BATCH`` systems (``linalg.AUTO_KERNEL_ON_GPU``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

TILE = 128  # n + k ≤ 128: the body's 75 dofs and up to 53 right-hand sides
NUM_WARPS = 8  # 128 × 128 fp32 = 64 registers a thread for the tile at 256 threads


def fits(n: int, k: int) -> bool:
    """Whether an (n, n) system with k right-hand sides fits the kernel's tile."""
    return 1 <= n and 1 <= k and n + k <= TILE


def _kernel(n, A_ref, X_ref):
    """Gauss–Jordan on the augmented tile (module docstring); pivots 0 … n−1."""
    A = A_ref[...]
    P = A.shape[0]
    rows = lax.broadcasted_iota(jnp.int32, (P, P), 0)
    cols = lax.broadcasted_iota(jnp.int32, (P, P), 1)
    idx = lax.broadcasted_iota(jnp.int32, (P,), 0)

    def pivot(k, A):
        row = jnp.sum(jnp.where(rows == k, A, 0.0), axis=0)  # A[k, :]
        col = jnp.sum(jnp.where(cols == k, A, 0.0), axis=1)  # A[:, k]
        r = row / jnp.sum(jnp.where(idx == k, row, 0.0))     # A[k, :] / A[k, k]
        return jnp.where(rows == k, r[None, :], A - col[:, None] * r[None, :])

    X_ref[...] = lax.fori_loop(0, n, pivot, A)


@functools.partial(jax.jit, static_argnames=("interpret", "num_warps"))
def solve(M, B, *, interpret: bool = False, num_warps: int = NUM_WARPS):
    """M⁻¹ B by the kernel: M (n, n) symmetric positive definite (used as given), B (n, k),
    n + k ≤ ``TILE``.  → (n, k)"""
    n, k = B.shape
    if M.shape != (n, n):
        raise ValueError(f"M: expected shape ({n}, {n}) to match B {B.shape}, got {M.shape}")
    if not fits(n, k):
        raise ValueError(f"B: expected n + k ≤ {TILE} for the Pallas kernel, got shape {B.shape}")
    A = jnp.zeros((TILE, TILE), M.dtype).at[:n, :n].set(M).at[:n, n:n + k].set(B.astype(M.dtype))
    kwargs = {}
    if not interpret:
        from jax.experimental.pallas import triton as pl_triton

        kwargs["compiler_params"] = pl_triton.CompilerParams(num_warps=num_warps, num_stages=1)
    X = pl.pallas_call(functools.partial(_kernel, n), out_shape=jax.ShapeDtypeStruct(A.shape, A.dtype),
                       interpret=interpret, **kwargs)(A)
    return X[:n, n:n + k]


__all__ = ["NUM_WARPS", "TILE", "fits", "solve"]
