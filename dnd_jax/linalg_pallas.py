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
of the time. Batched it is 2× slower than the library, so "auto" takes a kernel (now the sweep,
below) on a GPU only up to ``linalg.KERNEL_MAX_BATCH`` systems (``linalg.AUTO_KERNEL_ON_GPU``).

``solve_blocked`` (opt-in: ``linalg.spd_solve(kernel="pallas_blocked")``; slower on the H100,
6.04 against 4.09 ms per window in one run, benchmarks/NOTES.md) is the same elimination by ``BLOCK`` × ``BLOCK`` pivot blocks, to cut the sequential
reductions that bound the kernel above. M is padded to n_p = ⌈n / BLOCK⌉ · BLOCK with the
identity (the padded system is still positive definite and the padded unknowns stay zero),
and for each block R of rows and columns

    D⁻¹ ← (A[R, R])⁻¹  (in-place Gauss–Jordan on the BLOCK × BLOCK block: BLOCK small pivots),
    P ← D⁻¹ A[R, :],   A ← A − A[:, R] P,   A[R, :] ← P,

where A[R, :], A[:, R] and the update are products with the 0/1 selection matrices of R
(full float32 ``dot``s: no dynamic indexing, and no reduction across the whole tile). For the
body, 5 blocks: 80 pivots on a 16 × 16 block and 30 products (20 of them over the whole
tile), against 75 pivots that each reduce the 128 × 128 tile twice.

``solve_sweep`` — the route ``linalg.spd_solve``'s "auto" takes on a GPU — is the same
elimination written for the symmetry of M, so that each pivot reads one row of the tile and
updates the tile by one product per element. The tile holds [[M, B], [0, 0]] and each pivot
k = 0 … n−1 is Goodnight's sweep (1979) of the bordered symmetric matrix [[M, B], [Bᵀ, 0]],
with its swept diagonal left stale:

    c ← S[k, :],   g ← (c − e_k) / √c_k,   S ← S − g gᵀ,

which gives S[i, j] − c_i c_j / c_k off row and column k and c_i / c_k on them. The block of
M stays symmetric exactly (g_i g_j = g_j g_i), so row k is also column k there and one masked
sum serves both; rows n … P−1 (the bordered matrix's Bᵀ block and below) are never pivot rows
and never read, so they are left zero rather than filled with a transposed copy of B (on the
H100 that copy was a fusion of its own, ≈ 28 µs per four steps). After the n pivots
S[:n, n:] = M⁻¹ B. (The full sweep would also set S[k, k] to −1 / c_k, a correction of −2 at
(k, k) that no later pivot reads: S[:n, :n] ends as −M⁻¹ but for its diagonal, not used.)
The pivots c_k are Gaussian elimination's, positive for a positive definite M. Per pivot and
element: one multiply-add for the row and one for the update, against the Gauss–Jordan
kernel's two masked sums, a select and a multiply-add. H100 (2026-12-14, benchmarks/NOTES.md):
48 against 83 µs per solve, 3.69 against 4.24 ms per window in one process (with the Bᵀ block
still filled).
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


BLOCK = 16  # pivot block of solve_blocked: Triton's smallest dot operand dimension


def fits_blocked(n: int, k: int) -> bool:
    """Whether an (n, n) system with k right-hand sides fits ``solve_blocked``'s tile."""
    return 1 <= n and 1 <= k and -(-n // BLOCK) * BLOCK + k <= TILE


def _dot(a, b):
    return jnp.dot(a, b, precision=lax.Precision.HIGHEST, preferred_element_type=a.dtype)


def _invert_block(D):
    """D⁻¹ of a pivot block (BLOCK, BLOCK) by in-place Gauss–Jordan without pivoting (D is a
    Schur complement block of a positive definite matrix, so its pivots are positive)."""
    r = lax.broadcasted_iota(jnp.int32, D.shape, 0)
    c = lax.broadcasted_iota(jnp.int32, D.shape, 1)
    i = lax.broadcasted_iota(jnp.int32, (D.shape[0],), 0)

    def pivot(k, D):
        row = jnp.sum(jnp.where(r == k, D, 0.0), axis=0)   # D[k, :]
        col = jnp.sum(jnp.where(c == k, D, 0.0), axis=1)   # D[:, k]
        p = jnp.sum(jnp.where(i == k, row, 0.0))           # D[k, k]
        new_row = jnp.where(i == k, 1.0, row) / p          # row k: D[k, j] / p, and 1 / p at k
        rest = D - col[:, None] * (jnp.where(i == k, 0.0, row) / p)[None, :]
        return jnp.where(r == k, new_row[None, :], jnp.where(c == k, (-col / p)[:, None], rest))

    return lax.fori_loop(0, D.shape[0], pivot, D)


def _blocked_kernel(n_blocks, A_ref, X_ref):
    """Block Gauss–Jordan on the augmented tile (module docstring); blocks 0 … n_blocks−1."""
    A = A_ref[...]
    P = A.shape[0]
    s_r = lax.broadcasted_iota(jnp.int32, (BLOCK, P), 0)
    s_c = lax.broadcasted_iota(jnp.int32, (BLOCK, P), 1)
    t_r = lax.broadcasted_iota(jnp.int32, (P, BLOCK), 0)
    t_c = lax.broadcasted_iota(jnp.int32, (P, BLOCK), 1)
    rows = lax.broadcasted_iota(jnp.int32, (P, P), 0)

    def block(j, A):
        S = jnp.where(s_c == s_r + j * BLOCK, 1.0, 0.0).astype(A.dtype)   # (BLOCK, P): rows R of I
        St = jnp.where(t_r == t_c + j * BLOCK, 1.0, 0.0).astype(A.dtype)  # (P, BLOCK): its transpose
        Rrow = _dot(S, A)                                   # A[R, :]
        Prow = _dot(_invert_block(_dot(Rrow, St)), Rrow)    # D⁻¹ A[R, :]
        A = A - _dot(_dot(A, St), Prow)                     # rows R become 0 here …
        in_R = (rows >= j * BLOCK) & (rows < (j + 1) * BLOCK)
        return jnp.where(in_R, _dot(St, Prow), A)           # … and D⁻¹ A[R, :] here

    X_ref[...] = lax.fori_loop(0, n_blocks, block, A)


def _compiler_params(interpret: bool, num_warps: int) -> dict:
    if interpret:
        return {}
    from jax.experimental.pallas import triton as pl_triton

    return {"compiler_params": pl_triton.CompilerParams(num_warps=num_warps, num_stages=1)}


def _check(M, B, fit) -> tuple[int, int]:
    n, k = B.shape
    if M.shape != (n, n):
        raise ValueError(f"M: expected shape ({n}, {n}) to match B {B.shape}, got {M.shape}")
    if not fit(n, k):
        raise ValueError(f"B: shape {B.shape} does not fit the Pallas kernel's {TILE} × {TILE} tile")
    return n, k


@functools.partial(jax.jit, static_argnames=("interpret", "num_warps"))
def solve_blocked(M, B, *, interpret: bool = False, num_warps: int = NUM_WARPS):
    """M⁻¹ B by the blocked kernel (module docstring): M (n, n) symmetric positive definite
    (used as given), B (n, k), ⌈n / BLOCK⌉ · BLOCK + k ≤ ``TILE``.  → (n, k)"""
    n, k = _check(M, B, fits_blocked)
    n_p = -(-n // BLOCK) * BLOCK
    pad = jnp.arange(n, n_p)
    A = (jnp.zeros((TILE, TILE), M.dtype).at[:n, :n].set(M).at[pad, pad].set(1.0)
         .at[:n, n_p:n_p + k].set(B.astype(M.dtype)))
    X = pl.pallas_call(functools.partial(_blocked_kernel, n_p // BLOCK),
                       out_shape=jax.ShapeDtypeStruct(A.shape, A.dtype), interpret=interpret,
                       **_compiler_params(interpret, num_warps))(A)
    return X[:n, n_p:n_p + k]


def _sweep_kernel(n, S_ref, X_ref):
    """The symmetric sweep of the bordered tile (module docstring); pivots 0 … n−1."""
    S = S_ref[...]
    idx = lax.broadcasted_iota(jnp.int32, (S.shape[0],), 0)

    def pivot(k, S):
        e = jnp.where(idx == k, 1.0, 0.0).astype(S.dtype)
        c = jnp.sum(S * e[:, None], axis=0)        # S[k, :] (= S[:n, k] in M's block, which stays symmetric)
        g = (c - e) * lax.rsqrt(jnp.sum(c * e))    # (c − e_k) / √S[k, k]
        return S - g[:, None] * g[None, :]

    X_ref[...] = lax.fori_loop(0, n, pivot, S)


def _solve_augmented(kernel, M, B, interpret: bool, num_warps: int):
    """Run ``kernel(n, ref, out)`` on the tile [[M, B], [0, 0]] and read M⁻¹ B from its columns
    n … n + k − 1 (the tile that Gauss–Jordan and the sweep share)."""
    n, k = _check(M, B, fits)
    A = jnp.zeros((TILE, TILE), M.dtype).at[:n, :n].set(M).at[:n, n:n + k].set(B.astype(M.dtype))
    X = pl.pallas_call(functools.partial(kernel, n), out_shape=jax.ShapeDtypeStruct(A.shape, A.dtype),
                       interpret=interpret, **_compiler_params(interpret, num_warps))(A)
    return X[:n, n:n + k]


@functools.partial(jax.jit, static_argnames=("interpret", "num_warps"))
def solve_sweep(M, B, *, interpret: bool = False, num_warps: int = NUM_WARPS):
    """M⁻¹ B by the symmetric sweep (module docstring): M (n, n) symmetric positive definite
    (used as given: the sweep reads its rows as its columns), B (n, k), n + k ≤ ``TILE``.
    → (n, k)"""
    return _solve_augmented(_sweep_kernel, M, B, interpret, num_warps)


@functools.partial(jax.jit, static_argnames=("interpret", "num_warps"))
def solve(M, B, *, interpret: bool = False, num_warps: int = NUM_WARPS):
    """M⁻¹ B by the kernel: M (n, n) symmetric positive definite (used as given), B (n, k),
    n + k ≤ ``TILE``.  → (n, k)"""
    return _solve_augmented(_kernel, M, B, interpret, num_warps)


__all__ = ["BLOCK", "NUM_WARPS", "TILE", "fits", "fits_blocked", "solve", "solve_blocked", "solve_sweep"]
