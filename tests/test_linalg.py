"""``dnd_jax.linalg`` against JAX's own Cholesky and solves, and the CPU hang it avoids.

References: ``jnp.linalg.cholesky`` and ``jax.scipy.linalg.cho_solve`` (values) and JAX's
derivatives of them (gradients), on random SPD systems, float64, batched and unbatched."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.linalg import cho_solve as jsl_cho_solve

from dnd_jax import linalg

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
