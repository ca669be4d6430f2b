"""Cholesky factor and solve for the rollout's SPD systems, safe to ``vmap`` on the CPU.

Why not ``jnp.linalg.cholesky`` and ``jax.scipy.linalg.cho_solve`` as they are: jaxlib 0.10's CPU
LAPACK kernels split a batch of matrices over XLA's intra-op thread pool and then block until
the pieces are done. When every thread of that pool is itself inside such a call (two
independent batched solves, on a 2-core machine the pool has two threads), nothing is left to
run the pieces and the process hangs for good, every thread in a futex wait. We met it as a
training run and a benchmark that stopped making progress on the 2-core dev CPU; a two-solve
reproducer (two independent batched triangular solves in a loop under ``vmap``) hung in 5 of 6
runs with jaxlib 0.10.2, and in 0 of 6 when each matrix went to LAPACK on its own. jaxlib 0.11
(the GPU machine's) no longer builds that path; 0.10.2 is the newest jaxlib for Python 3.11.

So on the CPU, under ``vmap``, these functions hand LAPACK one matrix at a time
(``jax.custom_batching.sequential_vmap``, a ``lax.map`` over the batch: on the 2-core CPU it
ran the reproducer no slower than the batched call), and give their reverse-mode derivatives by
``custom_vjp`` (``custom_vmap`` has none of its own), with the standard formulas below. On
other backends they are the ``jnp``/``jax.scipy`` functions themselves.

Derivatives (A = L Lᵀ symmetric positive definite; Φ(X) = the lower triangle of X with its
diagonal halved)::

    cholesky:   Ā = sym(L⁻ᵀ Φ(Lᵀ L̄) L⁻¹)                       (the transpose of dL = L Φ(L⁻¹ dA L⁻ᵀ))
    cho_solve:  x = A⁻¹ B,   B̄ = A⁻¹ x̄,   L̄ = −tril((B̄ xᵀ + x B̄ᵀ) L)

(``sym(X) = ½ (X + Xᵀ)``: A's tangent is symmetric; only L's lower triangle is read.)
tests/test_linalg.py checks values and gradients against JAX's own functions.

``spd_solve`` is the rollout's one call: M⁻¹ B by the Cholesky route above, or (on a GPU in
float32 by default, ``AUTO_KERNEL_ON_GPU``: ``kernel="pallas_sweep"``) by one Pallas kernel
(``dnd_jax.linalg_pallas``: the symmetric sweep, or Gauss–Jordan or its blocked form, on a
register tile), whose reverse mode (``X = M⁻¹ B``: ``B̄ = M⁻¹ X̄``, ``M̄ = −sym(B̄ Xᵀ)``) solves
with the same kernel; under ``vmap`` over more than ``KERNEL_MAX_BATCH`` systems the kernel
routes hand the batch to ``LARGE_BATCH_ROUTE``: the batched Cholesky route, or the block
factorisation over the body's tree (``dnd_jax.tree_ldl``; also a route of its own, ``"tree"``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from dnd_jax import constants as C
from dnd_jax import tree_ldl

__all__ = ["SOLVE_KERNELS", "cho_solve", "cholesky", "resolve_solve_kernel", "solve_with_gram", "spd_solve"]

SOLVE_KERNELS = ("auto", "xla", "tree", "pallas", "interpret", "pallas_blocked", "interpret_blocked",
                 "pallas_sweep", "interpret_sweep")


def _sequential() -> bool:
    """Whether this trace targets the CPU (where batched LAPACK calls can hang, module docstring)."""
    return jax.default_backend() == "cpu"


@jax.custom_batching.sequential_vmap
def _chol_one(A):
    return jnp.linalg.cholesky(A)


@jax.custom_batching.sequential_vmap
def _lower_solve(L, B):  # L⁻¹ B
    return solve_triangular(L, B, lower=True)


@jax.custom_batching.sequential_vmap
def _lower_t_solve(L, B):  # L⁻ᵀ B
    return solve_triangular(L, B, lower=True, trans=1)


def _sym(X):
    return 0.5 * (X + jnp.swapaxes(X, -1, -2))


def _phi(X):
    """Lower triangle with the diagonal halved."""
    return jnp.tril(X) - 0.5 * jnp.diag(jnp.diagonal(X))


@jax.custom_vjp
def _cholesky_seq(A):
    return _chol_one(A)


def _cholesky_fwd(A):
    L = _chol_one(A)
    return L, L


def _cholesky_bwd(L, L_bar):
    P = _phi(L.T @ L_bar)
    G = _lower_t_solve(L, _lower_t_solve(L, P.T).T)  # L⁻ᵀ (L⁻ᵀ Pᵀ)ᵀ = L⁻ᵀ P L⁻¹
    return (_sym(G),)


_cholesky_seq.defvjp(_cholesky_fwd, _cholesky_bwd)


def _solve_seq_raw(L, B):
    return _lower_t_solve(L, _lower_solve(L, B))


@jax.custom_vjp
def _cho_solve_seq(L, B):
    return _solve_seq_raw(L, B)


def _cho_solve_fwd(L, B):
    x = _solve_seq_raw(L, B)
    return x, (L, x)


def _cho_solve_bwd(res, x_bar):
    L, x = res
    B_bar = _solve_seq_raw(L, x_bar)
    b2, x2 = (B_bar[:, None], x[:, None]) if B_bar.ndim == 1 else (B_bar, x)
    outer = b2 @ x2.T
    return -jnp.tril((outer + outer.T) @ L), B_bar


_cho_solve_seq.defvjp(_cho_solve_fwd, _cho_solve_bwd)


def _check(name, X, ndim):
    if jnp.ndim(X) not in ndim:
        raise ValueError(f"{name}: expected {' or '.join(map(str, ndim))} dimensions, got shape {jnp.shape(X)}")


def cholesky(A, symmetric: bool = False):
    """Lower Cholesky factor L of a symmetric positive definite A (n, n) (symmetrised first,
    as ``jnp.linalg.cholesky``; ``symmetric``: A is exactly symmetric, so that pass over it is
    skipped — its lower triangle is what is factorised either way), zeros above the diagonal.
    → (n, n)"""
    _check("A", A, (2,))
    A = jnp.asarray(A)
    if not _sequential():
        return jax.lax.linalg.cholesky(A, symmetrize_input=not symmetric)
    return _cholesky_seq(A if symmetric else _sym(A))


def cho_solve(L, B):
    """A⁻¹ B for A = L Lᵀ, L (n, n) lower (its upper triangle is not read), B (n,) or (n, k)."""
    _check("L", L, (2,))
    _check("B", B, (1, 2))
    L, B = jnp.asarray(L), jnp.asarray(B)
    if not _sequential():
        return jax.scipy.linalg.cho_solve((L, True), B)
    return _cho_solve_seq(jnp.tril(L), B)


# Whether "auto" picks the Pallas kernel on a GPU (float32, when it fits; batches over
# KERNEL_MAX_BATCH go to the library all the same). On: H100, 2026-12-14 (benchmarks/NOTES.md),
# the batch-1 window took 4.51 ms with it against 4.58 ms with cuSOLVER + cuBLAS, and the host
# enqueued it in 0.78 ms against 3.2 ms (the library calls split XLA's CUDA graphs), which is
# what ``infer``'s windows wait on. Since the eighth session the kernel is the symmetric sweep:
# 48 against Gauss–Jordan's 83 µs per solve on the H100, 3.69 against 4.24 ms per window in one
# process (a probe, benchmarks/NOTES.md).
AUTO_KERNEL_ON_GPU = True


def resolve_solve_kernel(kernel: str, n: int, k: int, dtype=jnp.float32) -> str:
    """The route of ``spd_solve`` for an (n, n) system with k right-hand sides in ``dtype``:
    ``"auto"`` → with ``AUTO_KERNEL_ON_GPU`` (on) the symmetric-sweep Pallas kernel
    (``"pallas_sweep"``, ``linalg_pallas.solve_sweep``) on a GPU in float32 when it fits its
    tile (one launch instead of a cuSOLVER factorisation and two cuBLAS solves), else the
    Cholesky route (``"xla"``). Named: ``"pallas"`` Gauss–Jordan (``linalg_pallas.solve``),
    ``"pallas_blocked"`` its blocked form, ``"pallas_sweep"`` the sweep — whatever the dtype
    (they need a GPU); ``"interpret"``, ``"interpret_blocked"``, ``"interpret_sweep"`` run the
    same programs through Pallas's interpreter (tests); ``"tree"`` the block factorisation over
    the body's tree (``dnd_jax.tree_ldl``; only for the body's M, n = 75), any backend."""
    if kernel not in SOLVE_KERNELS:
        raise ValueError(f"kernel: expected one of {SOLVE_KERNELS}, got {kernel!r}")
    from dnd_jax.linalg_pallas import TILE, fits, fits_blocked

    if kernel == "auto":
        gpu32 = jax.default_backend() == "gpu" and jnp.dtype(dtype) == jnp.float32
        return "pallas_sweep" if AUTO_KERNEL_ON_GPU and gpu32 and fits(n, k) else "xla"
    if kernel == "tree" and n != C.NQ:
        raise ValueError(f"M: kernel 'tree' solves the body's mass matrix (n = {C.NQ}), got n = {n}")
    if kernel.endswith("_blocked") and not fits_blocked(n, k):
        raise ValueError(f"B: kernel {kernel!r} needs ⌈n / 16⌉ · 16 + k ≤ {TILE}, got n = {n}, k = {k}")
    if kernel in ("pallas", "interpret", "pallas_sweep", "interpret_sweep") and not fits(n, k):
        raise ValueError(f"B: kernel {kernel!r} needs n + k ≤ {TILE}, got n = {n}, k = {k}")
    return kernel


# Under vmap over more systems than this, spd_solve's Pallas kernel routes hand the batch to
# LARGE_BATCH_ROUTE instead; None: never. H100,
# 2026-12-14 (benchmarks/NOTES.md): the kernel took 0.28 ms for 64 systems against the
# library's 0.47, and 1.00 ms for 1 024 against 0.64 (the library's on a TF32-made M, so
# perhaps low): the switch lies between. (Those are Gauss–Jordan's figures; the sweep's batched
# figures are not measured.)
KERNEL_MAX_BATCH: int | None = 256

# Where a Pallas route's batch over KERNEL_MAX_BATCH goes: "cholesky" (the library route: one
# batched cuSOLVER factorisation and two cuBLAS triangular solves) or "tree" (the block
# factorisation over the body's tree, ``dnd_jax.tree_ldl``: no fill-in, ≈ 5× fewer
# multiply-adds, 1 296 of M's 5 625 entries read). The tree is slower on an H100 (same-run A/B,
# benchmarks/gpu-nvidia-h100-80gb-hbm3-2026-12-15-tree-ab.json and -large.json: batched rollout
# 1.86 against 1.92 M frames/s at 16 384 windows, 1.90 against 1.93 M at 32 768), so it stays opt-in.
LARGE_BATCH_ROUTES = ("cholesky", "tree")
LARGE_BATCH_ROUTE = "cholesky"


# On the CPU, "auto" solves a batch of the body's mass matrices (``spd_solve(tree_sparse=True)``
# under ``vmap``) by the tree (``dnd_jax.tree_ldl``) instead of one LAPACK call per matrix; one
# matrix still goes to LAPACK (one call, where the tree is ≈ 30 small dispatched ops). 2-core
# dev CPU, 2026-12-14, the benchmark's same-run A/B (benchmarks/cpu-2core-2026-12-14-tree.json),
# batched rollout per call, Cholesky → tree: fwd 8 windows 37.8 → 33.7 ms, 64 windows 326 → 240
# ms; fwd+bwd 8 windows 230 → 148 ms, 64 windows 2 054 → 1 121 ms.
CPU_BATCHED_TREE = True


def _kernel_call(route: str, symmetric: bool, M, B):
    """One solve by ``route``: one of SOLVE_KERNELS' kernel routes, "tree", or "lapack" (the
    Cholesky route, whose batches ``_kernel_primal`` hands to the tree); M symmetrised first
    unless ``symmetric``."""
    from dnd_jax.linalg_pallas import solve, solve_blocked, solve_sweep

    if route == "tree":
        return tree_ldl.solve(M, B)  # reads M's lower block triangle: no symmetrising pass
    if route == "lapack":
        return cho_solve(cholesky(M, symmetric), B)
    fn = {"blocked": solve_blocked, "sweep": solve_sweep}.get(route.rpartition("_")[2], solve)
    return fn(M if symmetric else _sym(M), B, interpret=route.startswith("interpret"))


def _broadcast(axis_size, in_batched, *xs):
    """A custom_vmap rule's arguments, each with the batch axis (unbatched ones broadcast)."""
    return tuple(x if bt else jnp.broadcast_to(x, (axis_size,) + x.shape) for x, bt in zip(xs, in_batched))


@functools.lru_cache(maxsize=16)
def _kernel_primal(route: str, tree_sparse: bool, symmetric: bool):
    """The route's solve, with a batching rule that picks the route by the batch's size: a
    Pallas route's batch over ``KERNEL_MAX_BATCH`` goes to ``LARGE_BATCH_ROUTE`` (the tree only
    where M has the body's sparsity, ``tree_sparse``), a "lapack" batch to the tree."""

    @jax.custom_batching.custom_vmap
    def primal(M, B):
        return _kernel_call(route, symmetric, M, B)

    @primal.def_vmap
    def _rule(axis_size, in_batched, M, B):
        M, B = _broadcast(axis_size, in_batched, M, B)
        if route == "lapack":
            return jax.vmap(tree_ldl.solve)(M, B), True
        if route != "tree" and KERNEL_MAX_BATCH is not None and axis_size > KERNEL_MAX_BATCH:
            if LARGE_BATCH_ROUTE not in LARGE_BATCH_ROUTES:
                raise ValueError(f"linalg.LARGE_BATCH_ROUTE: expected one of {LARGE_BATCH_ROUTES}, "
                                 f"got {LARGE_BATCH_ROUTE!r}")
            if LARGE_BATCH_ROUTE == "tree" and tree_sparse:
                return jax.vmap(tree_ldl.solve)(M, B), True
            return jax.vmap(lambda M, B: cho_solve(cholesky(M, symmetric), B))(M, B), True
        return jax.vmap(functools.partial(_kernel_call, route, symmetric))(M, B), True

    return primal


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1, 2))
def _kernel_solve(route, tree_sparse, symmetric, M, B):
    return _kernel_primal(route, tree_sparse, symmetric)(M, B)


def _kernel_solve_fwd(route, tree_sparse, symmetric, M, B):
    X = _kernel_solve(route, tree_sparse, symmetric, M, B)
    return X, (M, X)


def _kernel_solve_bwd(route, tree_sparse, symmetric, res, X_bar):
    M, X = res
    B_bar = _kernel_solve(route, tree_sparse, symmetric, M, X_bar)  # M symmetric: M⁻ᵀ X̄ = M⁻¹ X̄
    return -_sym(B_bar @ X.T), B_bar


_kernel_solve.defvjp(_kernel_solve_fwd, _kernel_solve_bwd)


def spd_solve(M, B, kernel: str = "auto", tree_sparse: bool = False, symmetric: bool = False):
    """M⁻¹ B for a symmetric positive definite M (n, n) (symmetrised first, or its lower
    triangle read), B (n,) or (n, k), by the route ``resolve_solve_kernel`` picks (module
    docstring). ``tree_sparse``: M is the body's mass matrix (75, 75, paper order: the tree's
    sparsity, ``dnd_jax.tree_ldl``), so that batches may be solved by the tree — on the CPU with
    ``CPU_BATCHED_TREE``, on a GPU over ``KERNEL_MAX_BATCH`` with ``LARGE_BATCH_ROUTE = "tree"``.
    ``symmetric``: M is exactly symmetric (``dynamics``' M is), so no route symmetrises it first
    (a pass over M that reads it twice, once transposed; its result is M itself then).
    → B's shape"""
    _check("M", M, (2,))
    _check("B", B, (1, 2))
    M, B = jnp.asarray(M), jnp.asarray(B)
    if M.shape[0] != M.shape[1]:
        raise ValueError(f"M: expected a square matrix, got shape {M.shape}")
    if B.shape[0] != M.shape[0]:
        raise ValueError(f"B: expected {M.shape[0]} rows to match M {M.shape}, got shape {B.shape}")
    if tree_sparse and M.shape[0] != C.NQ:
        raise ValueError(f"M: tree_sparse=True means the body's mass matrix (n = {C.NQ}), got n = {M.shape[0]}")
    B2 = B[:, None] if B.ndim == 1 else B
    dtype = jnp.result_type(M, B)
    route = resolve_solve_kernel(kernel, M.shape[0], B2.shape[1], dtype)
    if route == "xla":
        if not (kernel == "auto" and tree_sparse and CPU_BATCHED_TREE and _sequential()):
            return cho_solve(cholesky(M, symmetric), B)
        route = "lapack"  # one matrix: LAPACK; a batch: the tree
    X = _kernel_solve(route, tree_sparse, symmetric, M.astype(dtype), B2.astype(dtype))
    return X[:, 0] if B.ndim == 1 else X


def solve_with_gram(M, b, C, kernel: str = "auto", tree_sparse: bool = False, symmetric: bool = False):
    """For a symmetric positive definite M (n, n), b (n,), C (n, k): (M⁻¹ b, Cᵀ M⁻¹ C (k, k),
    X = M⁻¹ C (n, k)) from one ``spd_solve`` with 1 + k columns (Eq. 9's q̈ and the contact QP's
    A_q M⁻¹ A_qᵀ in one pass; X y is the QP's update M⁻¹ A_qᵀ y), differentiated by JAX
    through it.

    (A variant that shared the Cholesky factor's half solve above the kernel batch — L⁻¹ C, Wᵀ W,
    single-column backward solves — was measured slower on an H200 and an H100, same runs, and
    removed: benchmarks/NOTES.md.)"""
    _check("M", M, (2,))
    _check("b", b, (1,))
    _check("C", C, (2,))
    M, b, C = jnp.asarray(M), jnp.asarray(b), jnp.asarray(C)
    n = M.shape[0]
    if M.shape != (n, n) or b.shape != (n,) or C.shape[0] != n:
        raise ValueError(f"M, b, C: expected (n, n), (n,), (n, k), got {M.shape}, {b.shape}, {C.shape}")
    dtype = jnp.result_type(M, b, C)
    M, b, C = M.astype(dtype), b.astype(dtype), C.astype(dtype)
    X = spd_solve(M, jnp.concatenate([b[:, None], C], axis=1), kernel, tree_sparse, symmetric)
    return X[:, 0], C.T @ X[:, 1:], X[:, 1:]
