"""``dnd_jax.linalg`` against JAX's own Cholesky and solves, and the CPU hang it avoids; the GPU's
Pallas solve (``dnd_jax.linalg_pallas``, run by Pallas's interpreter here) against MuJoCo C.

References: ``jnp.linalg.cholesky`` and ``jax.scipy.linalg.cho_solve`` (values) and JAX's
derivatives of them (gradients), on random SPD systems, float64, batched and unbatched;
MuJoCo C's own factorisation and solve of the body's mass matrix (``mj_factorM``,
``mj_solveM``) on random states of random bodies."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.linalg import cho_solve as jsl_cho_solve

from dnd_jax import constants as C
from dnd_jax import linalg, linalg_pallas

N, K, BATCH = 7, 3, 5


@pytest.fixture(scope="module")
def systems():
    rng = np.random.default_rng(11)
    X = rng.normal(size=(BATCH, N, N))
    A = X @ np.swapaxes(X, -1, -2) + N * np.eye(N)
    return (jnp.asarray(A), jnp.asarray(rng.normal(size=(BATCH, N, K))), jnp.asarray(rng.normal(size=(BATCH, N))),
            jnp.asarray(rng.normal(size=(N, N))), jnp.asarray(rng.normal(size=(N, K))))


def _loss(chol, solve, A, B, b, wL, wx):
    """A scalar that reads L and both kinds of solves (matrix and vector right-hand sides)."""
    L = chol(A)
    return jnp.sum(wL * L) + jnp.sum(wx * solve(L, B)) + jnp.sum(solve(L, b) ** 2)


OURS = (linalg.cholesky, linalg.cho_solve)
JAX = (jnp.linalg.cholesky, lambda L, B: jsl_cho_solve((L, True), B))


def test_sequential_path_is_taken_on_cpu():
    assert jax.default_backend() == "cpu" and linalg._sequential()


@pytest.mark.parametrize("batched", [False, True])
def test_values_match_jax(systems, batched):
    A, B, b, _, _ = systems
    f = lambda chol, solve: lambda A, B: (chol(A), solve(chol(A), B))  # noqa: E731
    ours, ref = (jax.jit(jax.vmap(f(*p)) if batched else f(*p)) for p in (OURS, JAX))
    args = (A, B) if batched else (A[0], B[0])
    for got, want in zip(ours(*args), ref(*args)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("batched", [False, True])
def test_gradients_match_jax(systems, batched):
    """d/dA and d/dB of a loss through L and both solves = JAX's own derivatives, to 1e-10."""
    A, B, b, wL, wx = systems
    def grad_fn(p):
        g = jax.grad(lambda A, B, b: _loss(*p, A, B, b, wL, wx), argnums=(0, 1, 2))
        return jax.jit(jax.vmap(g) if batched else g)
    args = (A, B, b) if batched else (A[0], B[0], b[0])
    for got, want in zip(grad_fn(OURS)(*args), grad_fn(JAX)(*args)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * max(1.0, float(np.abs(want).max())))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="A: expected 2 dimensions"):
        linalg.cholesky(jnp.ones(3))
    with pytest.raises(ValueError, match="B: expected 1 or 2 dimensions"):
        linalg.cho_solve(jnp.eye(3), jnp.ones((1, 3, 3)))


def test_two_independent_batched_solves_finish():
    """The hang of the module docstring: two independent batched factor-and-solves per loop
    step, under vmap, on the CPU. With ``linalg`` every run must finish (each is ≈ 1 s; a hang
    would hit the timeout). With jaxlib 0.10.2's batched LAPACK calls this hung in 5 of 6 runs
    on the 2-core dev machine."""
    code = textwrap.dedent("""
        import jax, jax.numpy as jnp, numpy as np
        from dnd_jax import linalg
        def f(A, B, b):
            def body(i, x):
                y1 = linalg.cho_solve(linalg.cholesky(A), b + x)
                y2 = linalg.cho_solve(linalg.cholesky(B), b - x)
                return 0.45 * (y1 + y2)
            return jax.lax.fori_loop(0, 50, body, b)
        rng = np.random.default_rng(0)
        X = rng.normal(size=(64, 75, 75))
        A = jnp.asarray(X @ np.swapaxes(X, -1, -2) + 75 * np.eye(75), jnp.float32)
        b = jnp.asarray(rng.normal(size=(64, 75, 12)), jnp.float32)
        g = jax.jit(jax.vmap(f))
        for _ in range(10):
            g(A, A + jnp.eye(75), b).block_until_ready()
        print("finished")
    """)
    for _ in range(3):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0 and "finished" in out.stdout, out.stderr[-2000:]


# ---------------------------------------------------------------------------------------------
# spd_solve and its Pallas kernel

N_STATES, K_RHS = 4, 13  # the rollout's 13 right-hand sides: q̈ and the QP's M⁻¹ A_qᵀ


@pytest.fixture(scope="module")
def mass_systems():
    """M (S, 75, 75) from MuJoCo C at random states of random bodies, B (S, 75, 13) random, and
    X = M⁻¹ B by MuJoCo C's own sparse L'DL factorisation (``mujoco_reference.mass_systems``)."""
    from mujoco_reference import mass_systems

    return mass_systems(N_STATES, K_RHS, seed=75)


KERNELS = ("interpret", "interpret_blocked", "interpret_sweep")  # the Pallas programs, in Pallas's interpreter


@pytest.mark.parametrize("kernel", KERNELS)
def test_pallas_solve_equals_mujoco_c(mass_systems, kernel):
    """The kernel's program (Gauss–Jordan pivot by pivot or by 16 × 16 blocks; the symmetric
    sweep) on the body's M
    (condition numbers ≈ 1e3) gives MuJoCo C's M⁻¹ B, one state at a time and batched (one
    program per state); so does the Cholesky route."""
    M, B, X = mass_systems
    one = jax.jit(lambda M, B: linalg.spd_solve(M, B, kernel=kernel))
    many = jax.jit(jax.vmap(lambda M, B: linalg.spd_solve(M, B, kernel=kernel)))
    chol = jax.jit(jax.vmap(lambda M, B: linalg.spd_solve(M, B, kernel="xla")))
    scale = np.abs(X).max(axis=(1, 2), keepdims=True)
    got_one = np.stack([np.asarray(one(M[i], B[i])) for i in range(N_STATES)])
    for got in (got_one, np.asarray(many(M, B)), np.asarray(chol(M, B))):
        np.testing.assert_array_less(np.abs(got - X) / scale, 1e-9)
    cond = np.linalg.cond(M)
    assert cond.min() > 1e3  # far from the identity
    vec = np.asarray(linalg.spd_solve(M[0], B[0, :, 0], kernel=kernel))
    np.testing.assert_allclose(vec, X[0, :, 0], rtol=0, atol=1e-9 * np.abs(X[0, :, 0]).max())


@pytest.mark.parametrize("kernel", KERNELS)
def test_pallas_solve_float32_error_is_the_choleskys(mass_systems, kernel):
    """In float32 the kernel's error against MuJoCo C (float64) is no larger than that of the
    float32 Cholesky route (LAPACK here) on the same systems, within a factor of 3."""
    M, B, X = mass_systems
    M32, B32 = jnp.asarray(M, jnp.float32), jnp.asarray(B, jnp.float32)
    err = {}
    for route in (kernel, "xla"):
        got = np.asarray(jax.vmap(lambda M, B: linalg.spd_solve(M, B, kernel=route))(M32, B32), np.float64)
        err[route] = np.abs(got - X).max() / np.abs(X).max()
    assert err[kernel] < max(3 * err["xla"], 1e-6), err


@pytest.mark.parametrize("kernel", KERNELS)
def test_pallas_solve_gradients_match_jax(systems, kernel):
    """∂/∂M and ∂/∂B of a loss through the kernel's solve (its custom VJP solves with the same
    kernel) = JAX's derivatives of ``jnp.linalg.solve`` on sym(M), to 1e-10; batched too."""
    A, B, b, _, wx = systems
    loss = lambda solve: lambda A, B, b: jnp.sum(wx * solve(A, B)) + jnp.sum(jnp.sin(solve(A, b)))  # noqa: E731
    ours = loss(lambda A, B: linalg.spd_solve(A, B, kernel=kernel))
    ref = loss(lambda A, B: jnp.linalg.solve(0.5 * (A + A.T), B))
    A = A + 0.1 * jnp.asarray(np.random.default_rng(2).normal(size=A.shape))  # not symmetric: sym(A) is solved
    for batched in (False, True):
        g = (lambda f: jax.jit(jax.vmap(jax.grad(f, argnums=(0, 1, 2)))) if batched
             else jax.jit(jax.grad(f, argnums=(0, 1, 2))))
        args = (A, B, b) if batched else (A[0], B[0], b[0])
        for got, want in zip(g(ours)(*args), g(ref)(*args)):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * max(1.0, float(np.abs(want).max())))


@pytest.mark.parametrize("kernel", ["pallas", "pallas_blocked", "pallas_sweep"])
def test_pallas_solve_lowers_to_triton_for_cuda(kernel):
    """The kernel is accepted by Pallas's Triton lowering (cross-lowered for CUDA here, with no
    GPU), batched too, and its reverse mode lowers to the same kernel."""
    M = jnp.eye(C.NQ, dtype=jnp.float32) * 2.0
    B = jnp.ones((C.NQ, K_RHS), jnp.float32)
    lower = lambda f, *a: jax.jit(f).trace(*a).lower(lowering_platforms=("cuda",)).as_text()  # noqa: E731
    solve = lambda M, B: linalg.spd_solve(M, B, kernel=kernel)  # noqa: E731
    assert "triton" in lower(solve, M, B)
    assert "triton" in lower(jax.vmap(solve), jnp.stack([M] * 3), jnp.stack([B] * 3))
    assert lower(jax.grad(lambda M, B: jnp.sum(solve(M, B)), argnums=(0, 1)), M, B).count("triton") >= 2


def test_auto_solve_kernel_rule(monkeypatch):
    """"auto" takes the sweep kernel once it is switched on for GPUs (``AUTO_KERNEL_ON_GPU``) and
    then only on a GPU, in float32, when n + k fits its 128 tile (never on this CPU)."""
    assert linalg.resolve_solve_kernel("auto", C.NQ, K_RHS, jnp.float32) == "xla"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert linalg.resolve_solve_kernel("auto", C.NQ, K_RHS, jnp.float32) == ("pallas_sweep" if linalg.AUTO_KERNEL_ON_GPU else "xla")
    monkeypatch.setattr(linalg, "AUTO_KERNEL_ON_GPU", True)
    assert linalg.resolve_solve_kernel("auto", C.NQ, K_RHS, jnp.float32) == "pallas_sweep"
    assert linalg.resolve_solve_kernel("auto", C.NQ, K_RHS, jnp.float64) == "xla"
    assert linalg.resolve_solve_kernel("auto", C.NQ, 60, jnp.float32) == "xla"
    assert linalg_pallas.fits(C.NQ, 53) and not linalg_pallas.fits(C.NQ, 54)
    assert linalg_pallas.fits_blocked(C.NQ, 48) and not linalg_pallas.fits_blocked(C.NQ, 49)  # 75 → 80 padded


def test_large_batches_take_the_library_route(systems, monkeypatch):
    """Under ``vmap`` over more than ``KERNEL_MAX_BATCH`` systems the kernel route hands the batch
    to the Cholesky route (no Pallas call left in the program): the same values and gradients."""
    A, B, _, _, wx = systems
    solve = lambda A, B: linalg.spd_solve(A, B, kernel="interpret")  # noqa: E731
    loss = lambda A, B: jnp.sum(wx * jax.vmap(solve)(A, B))  # noqa: E731
    want, want_grad = jax.vmap(solve)(A, B), jax.grad(loss, argnums=(0, 1))(A, B)
    monkeypatch.setattr(linalg, "KERNEL_MAX_BATCH", BATCH - 1)
    assert "pallas_call" not in str(jax.make_jaxpr(jax.vmap(solve))(A, B))
    assert "pallas_call" in str(jax.make_jaxpr(jax.vmap(solve))(A[:BATCH - 1], B[:BATCH - 1]))
    np.testing.assert_allclose(jax.vmap(solve)(A, B), want, rtol=0, atol=1e-12)
    for got, w in zip(jax.grad(loss, argnums=(0, 1))(A, B), want_grad):
        np.testing.assert_allclose(got, w, rtol=0, atol=1e-10 * max(1.0, float(np.abs(w).max())))


def test_solve_with_gram(systems):
    """(M⁻¹ b, Cᵀ M⁻¹ C, M⁻¹ C) — values and gradients equal to the same products through
    ``jnp.linalg.inv``, unbatched and under ``vmap``."""
    A, B, b, _, wx = systems

    def ref(M, b, C):
        Mi = jnp.linalg.inv(M)
        return Mi @ b, C.T @ Mi @ C, Mi @ C

    loss = lambda f: lambda *a: sum(jnp.sum(jnp.sin(x) * w) for x, w in zip(f(*a), (1.0, wx[:K], 2.0)))  # noqa: E731
    sym = lambda X: 0.5 * (X + jnp.swapaxes(X, -1, -2))  # noqa: E731  (M is symmetric: its symmetric part)
    for batched in (False, True):
        f, r = (jax.vmap(linalg.solve_with_gram), jax.vmap(ref)) if batched else (linalg.solve_with_gram, ref)
        args = (A, b, B) if batched else (A[0], b[0], B[0])
        for got, want in zip(f(*args), r(*args)):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        g, gw = (jax.grad(loss(h), argnums=(0, 1, 2))(*args) for h in (f, r))
        np.testing.assert_allclose(sym(g[0]), sym(gw[0]), rtol=0, atol=1e-11)
        for got, want in zip(g[1:], gw[1:]):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-11)
    with pytest.raises(ValueError, match="M, b, C: expected"):
        linalg.solve_with_gram(A[0], b[0][:-1], B[0])


@pytest.mark.parametrize("kernel", ["xla", "interpret_sweep", "tree"])
def test_symmetric_m_skips_the_symmetrising_pass(mass_systems, kernel):
    """``symmetric=True`` (M exactly symmetric, as ``dynamics`` forms it) solves as symmetrising
    first does — values and gradients, one system and batched — with one transpose of M fewer in
    its program (the tree reads M's lower block triangle either way: no transpose in both)."""
    M, B, X = mass_systems
    M = 0.5 * (M + np.swapaxes(M, -1, -2))  # exactly symmetric (a + b = b + a)
    w = np.random.default_rng(3).normal(size=B.shape[1:])
    for batched in (False, True):
        solve = {sym: (lambda s: lambda M, B: linalg.spd_solve(M, B, kernel=kernel, tree_sparse=True, symmetric=s))(sym)
                 for sym in (False, True)}
        f = {sym: jax.vmap(fn) if batched else fn for sym, fn in solve.items()}
        args = (M, B) if batched else (M[0], B[0])
        got, want = (np.asarray(jax.jit(f[sym])(*args)) for sym in (True, False))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
        grads = [jax.jit(jax.grad(lambda M, B, s=sym: jnp.sum(w * f[s](M, B)), argnums=(0, 1)))(*args) for sym in (True, False)]
        for g, gw in zip(*grads):
            np.testing.assert_allclose(g, gw, rtol=0, atol=1e-10 * max(1.0, float(np.abs(gw).max())))
        n_t = {sym: str(jax.make_jaxpr(f[sym])(*args)).count("transpose[") for sym in (False, True)}
        assert n_t[True] == n_t[False] - (kernel != "tree"), n_t


def test_symmetric_m_reaches_cusolver_unsymmetrised(monkeypatch):
    """Lowered for CUDA (cross-lowered: the GPU route forced), a batch of solves over
    ``KERNEL_MAX_BATCH`` hands cuSOLVER's potrf M itself when ``symmetric``: the program's
    transposes drop by the symmetrising pass's one, and the factorisation is still cuSOLVER's."""
    monkeypatch.setattr(linalg, "_sequential", lambda: False)
    n_batch = (linalg.KERNEL_MAX_BATCH or 256) + 1
    M = jnp.broadcast_to(jnp.eye(C.NQ, dtype=jnp.float32), (n_batch, C.NQ, C.NQ))
    B = jnp.ones((n_batch, C.NQ, K_RHS), jnp.float32)
    text = {}
    for sym in (False, True):
        fn = jax.vmap(lambda M, B, s=sym: linalg.spd_solve(M, B, kernel="xla", tree_sparse=True, symmetric=s))
        text[sym] = jax.jit(fn).trace(M, B).lower(lowering_platforms=("cuda",)).as_text()
    assert all("cusolver_potrf" in t for t in text.values())
    assert text[True].count("stablehlo.transpose") == text[False].count("stablehlo.transpose") - 1


def test_spd_solve_bad_arguments_raise():
    with pytest.raises(ValueError, match="kernel: expected one of"):
        linalg.spd_solve(jnp.eye(3), jnp.ones(3), kernel="cusolver")
    with pytest.raises(ValueError, match="B: expected 3 rows"):
        linalg.spd_solve(jnp.eye(3), jnp.ones((4, 2)))
    with pytest.raises(ValueError, match="n \\+ k ≤ 128"):
        linalg.spd_solve(jnp.eye(100), jnp.ones((100, 40)), kernel="interpret")
    with pytest.raises(ValueError, match="16 \\+ k ≤ 128"):
        linalg.spd_solve(jnp.eye(75), jnp.ones((75, 49)), kernel="interpret_blocked")
    with pytest.raises(ValueError, match="M: expected a square matrix"):
        linalg.spd_solve(jnp.ones((3, 4)), jnp.ones(3))
    with pytest.raises(ValueError, match="M: expected 2 dimensions"):
        linalg.spd_solve(jnp.ones(3), jnp.ones(3))
