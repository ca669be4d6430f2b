"""``dnd_jax.tree_ldl``, the block factorisation of the body's mass matrix over its tree, against
MuJoCo C.

References: MuJoCo C's mass matrix (``mj_fullM``) and its own sparse factorisation and solve
(``mj_factorM``, ``mj_solveM``) at random states of random bodies; Higham's forward-error bound
for a Cholesky solve (float32); central finite differences and JAX's derivatives of
``jnp.linalg.solve`` (gradients); the Cholesky route's rollout (the same motion)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dnd_jax import constants as C
from dnd_jax import linalg, tree_ldl

N_STATES, K_RHS = 4, 14  # the rollout's 14 right-hand sides: q̈ and the QP's 13 columns of M⁻¹ A_qᵀ


@pytest.fixture(scope="module")
def mass_systems():
    from mujoco_reference import mass_systems

    return mass_systems(N_STATES, K_RHS, seed=25)


def _pattern() -> np.ndarray:
    """(75, 75) bool: the dofs of the plan's blocks (and their mirror images)."""
    p = tree_ldl.plan()
    blocks = np.zeros((tree_ldl.N_NODES,) * 2, dtype=bool)
    blocks[p.rows, p.cols] = True
    return np.kron(blocks | blocks.T, np.ones((tree_ldl.NODE,) * 2, dtype=bool))


def test_the_plan_is_the_sparsity_of_mujocos_mass_matrix(mass_systems):
    """MuJoCo C's M is exactly zero outside the blocks the factorisation reads (a dof moves only
    the bodies below it), and every one of those blocks is non-zero at these states."""
    M, _, _ = mass_systems
    inside = _pattern()
    assert np.all(M[:, ~inside] == 0.0)
    p = tree_ldl.plan()
    per_block = np.abs(M).reshape(N_STATES, 25, 3, 25, 3).max(axis=(0, 2, 4))
    assert np.all(per_block[p.rows, p.cols] > 0)
    assert len(p.rows) == 25 + p.n_pairs and p.n_pairs == sum(len(lv["anc"].ravel()) for lv in p.levels)


def test_solve_equals_mujoco_c(mass_systems):
    """M⁻¹ B (14 columns and one) = MuJoCo C's ``mj_solveM``, float64, one state at a time, and
    under ``vmap`` through ``linalg.spd_solve(kernel="tree")``."""
    M, B, X = mass_systems
    scale = np.abs(X).max(axis=(1, 2), keepdims=True)
    one = jax.jit(tree_ldl.solve)
    got_one = np.stack([np.asarray(one(M[i], B[i])) for i in range(N_STATES)])
    routed = np.asarray(jax.jit(jax.vmap(lambda M, B: linalg.spd_solve(M, B, kernel="tree")))(M, B))
    for got in (got_one, routed):
        np.testing.assert_array_less(np.abs(got - X) / scale, 1e-9)
    vec = np.asarray(one(M[0], B[0, :, 0]))
    np.testing.assert_allclose(vec, X[0, :, 0], rtol=0, atol=1e-9 * np.abs(X[0, :, 0]).max())


def test_the_factor_has_no_fill_in(mass_systems):
    """The blocks of the factor (l_k on the diagonal, G_kiᵀ below, in the deepest-first order)
    multiply back to all of M, its zero blocks included: the factor needs no block outside M's
    pattern."""
    M, _, _ = mass_systems
    p = tree_ldl.plan()
    order = np.concatenate([lv["nodes"] for lv in p.levels] + [[0]])  # elimination order
    pos = np.argsort(order)
    factors = jax.jit(jax.vmap(tree_ldl.factor))(jnp.asarray(M))
    for i in range(N_STATES):
        F = jax.tree_util.tree_map(lambda x: x[i], factors)
        L = np.zeros((C.NQ, C.NQ))
        at = lambda r, c: (slice(3 * pos[r], 3 * pos[r] + 3), slice(3 * pos[c], 3 * pos[c] + 3))  # noqa: E731
        for k in range(tree_ldl.N_NODES):
            L[at(k, k)] = np.asarray(F.l[k])
        for (k, a), b in p.pair.items():
            L[at(a, k)] = np.asarray(F.G[b - tree_ldl.N_NODES]).T
        perm = np.concatenate([np.arange(3 * k, 3 * k + 3) for k in order])
        Mp = M[i][np.ix_(perm, perm)]
        np.testing.assert_allclose(L @ L.T, Mp, rtol=0, atol=1e-12 * np.abs(Mp).max())
        assert np.allclose(L, np.tril(L))  # lower triangular in that order


def test_float32_error_is_within_the_cholesky_bound(mass_systems):
    """In float32 the error against MuJoCo C (float64) is within Higham's forward-error bound for
    a Cholesky solve, ‖Δx‖ / ‖x‖ ≤ κ₂(M) γ_{3n+1}, γ_m = m u / (1 − m u) (*Accuracy and Stability
    of Numerical Algorithms*, 2nd ed., Thm 10.4 with ‖ΔM‖ ≤ γ_{3n+1} ‖M‖), column by column."""
    M, B, X = mass_systems
    got = np.asarray(jax.jit(jax.vmap(tree_ldl.solve))(jnp.asarray(M, jnp.float32), jnp.asarray(B, jnp.float32)), np.float64)
    u = np.finfo(np.float32).eps / 2
    m = 3 * C.NQ + 1
    bound = np.linalg.cond(M)[:, None] * (m * u / (1 - m * u))  # (S, 1)
    err = np.linalg.norm(got - X, axis=1) / np.linalg.norm(X, axis=1)  # (S, k)
    assert np.all(err < bound), (err.max(), bound.min())
    assert err.max() > 1e-9  # it is float32 arithmetic that was checked


def test_gradients_match_finite_differences_and_jax(mass_systems):
    """∂/∂M (along a symmetric direction) and ∂/∂B of a scalar of the solve = central differences
    (float64, 1e-6 relative); through ``spd_solve(kernel="tree")`` (its custom VJP) under ``vmap``
    = JAX's derivatives of ``jnp.linalg.solve``."""
    M, B, _ = mass_systems
    rng = np.random.default_rng(3)
    W = jnp.asarray(rng.normal(size=(C.NQ, K_RHS)))
    dM = rng.normal(size=(C.NQ, C.NQ)) * _pattern()
    dM = jnp.asarray(dM + dM.T) * 1e-2
    dB = jnp.asarray(rng.normal(size=(C.NQ, K_RHS)))
    f = jax.jit(lambda M, B: jnp.sum(W * jnp.tanh(tree_ldl.solve(M, B))))
    gM, gB = jax.jit(jax.grad(f, argnums=(0, 1)))(jnp.asarray(M[0]), jnp.asarray(B[0]))
    h = 1e-6
    for g, d, args in ((gM, dM, lambda t: (M[0] + t * dM, B[0])), (gB, dB, lambda t: (M[0], B[0] + t * dB))):
        fd = (f(*args(h)) - f(*args(-h))) / (2 * h)
        np.testing.assert_allclose(float(jnp.sum(g * d)), float(fd), rtol=1e-6)
    loss = lambda solve: lambda M, B: jnp.sum(W * jnp.sin(solve(M, B)))  # noqa: E731
    ours = loss(lambda M, B: linalg.spd_solve(M, B, kernel="tree"))
    ref = loss(jnp.linalg.solve)
    g = lambda fn: jax.jit(jax.vmap(jax.grad(fn, argnums=(0, 1))))  # noqa: E731
    (gM, gB), (wM, wB) = g(ours)(jnp.asarray(M), jnp.asarray(B)), g(ref)(jnp.asarray(M), jnp.asarray(B))
    sym = lambda X: 0.5 * (X + jnp.swapaxes(X, -1, -2))  # noqa: E731  (M is symmetric)
    np.testing.assert_allclose(sym(gM), sym(wM), rtol=0, atol=1e-9 * float(np.abs(wM).max()))
    np.testing.assert_allclose(gB, wB, rtol=0, atol=1e-9 * float(np.abs(wB).max()))


def test_large_batches_of_a_kernel_route_can_take_the_tree(mass_systems, monkeypatch):
    """With ``LARGE_BATCH_ROUTE = "tree"``, a Pallas route's batch over ``KERNEL_MAX_BATCH`` of the
    body's M (``tree_sparse=True``) is solved by the tree (no Pallas call and no Cholesky in the
    program): MuJoCo C's M⁻¹ B. A matrix not declared tree-sparse keeps the Cholesky route."""
    M, B, X = mass_systems
    solve = lambda sparse: jax.vmap(lambda M, B: linalg.spd_solve(M, B, "interpret_sweep", tree_sparse=sparse))  # noqa: E731
    monkeypatch.setattr(linalg, "KERNEL_MAX_BATCH", 1)
    monkeypatch.setattr(linalg, "LARGE_BATCH_ROUTE", "tree")
    jax.clear_caches()  # the batching rule's trace is cached
    jaxpr = str(jax.make_jaxpr(solve(True))(M, B))
    assert "pallas_call" not in jaxpr and "cholesky" not in jaxpr
    assert "cholesky" in str(jax.make_jaxpr(solve(False))(M, B))
    np.testing.assert_array_less(np.abs(np.asarray(jax.jit(solve(True))(M, B)) - X) / np.abs(X).max(), 1e-9)
    monkeypatch.setattr(linalg, "LARGE_BATCH_ROUTE", "cholesky")
    jax.clear_caches()
    assert "cholesky" in str(jax.make_jaxpr(solve(True))(M, B))
    monkeypatch.setattr(linalg, "LARGE_BATCH_ROUTE", "cusolver")
    jax.clear_caches()
    with pytest.raises(ValueError, match="LARGE_BATCH_ROUTE: expected one of"):
        jax.make_jaxpr(solve(True))(M, B)
    jax.clear_caches()


def test_auto_on_the_cpu_solves_batches_of_the_body_by_the_tree(mass_systems, monkeypatch):
    """On this CPU "auto" (``CPU_BATCHED_TREE``) hands a batch of the body's M to the tree and one
    matrix to LAPACK, both MuJoCo C's M⁻¹ B; their gradients = JAX's of ``jnp.linalg.solve``."""
    M, B, X = mass_systems
    solve = lambda M, B: linalg.spd_solve(M, B, tree_sparse=True)  # noqa: E731
    assert linalg.CPU_BATCHED_TREE and "cholesky" not in str(jax.make_jaxpr(jax.vmap(solve))(M, B))
    assert "cholesky" in str(jax.make_jaxpr(solve)(M[0], B[0]))
    assert "cholesky" in str(jax.make_jaxpr(jax.vmap(linalg.spd_solve))(M, B))  # not declared: LAPACK
    scale = np.abs(X).max()
    np.testing.assert_array_less(np.abs(np.asarray(jax.jit(jax.vmap(solve))(M, B)) - X) / scale, 1e-9)
    np.testing.assert_array_less(np.abs(np.asarray(jax.jit(solve)(M[0], B[0])) - X[0]) / scale, 1e-9)
    W = jnp.asarray(np.random.default_rng(4).normal(size=B.shape[1:]))
    loss = lambda f: lambda M, B: jnp.sum(W * jnp.sin(f(M, B)))  # noqa: E731
    g = lambda f: jax.jit(jax.vmap(jax.grad(loss(f), argnums=(0, 1))))  # noqa: E731
    (gM, gB), (wM, wB) = g(solve)(M, B), g(jnp.linalg.solve)(M, B)
    sym = lambda X: 0.5 * (X + jnp.swapaxes(X, -1, -2))  # noqa: E731
    np.testing.assert_allclose(sym(gM), sym(wM), rtol=0, atol=1e-9 * float(np.abs(wM).max()))
    np.testing.assert_allclose(gB, wB, rtol=0, atol=1e-9 * float(np.abs(wB).max()))


def test_the_rollout_moves_the_same_with_the_tree_route():
    """The rollout with Eq. 9 solved by the tree (``solve_kernel="tree"``) = with the Cholesky
    route, float64, over a 4-frame window of the benchmark's stance (contacts, QP active)."""
    from dnd_jax import body as B
    from dnd_jax import rollout as R
    from dnd_jax.bench import timing

    win = timing.stance_window(timing.template_mj_model(), T=4)
    body = B.load(dtype=jnp.float64)
    inputs, init = timing.to_device(win[0], jnp.float64), timing.to_device(win[1], jnp.float64)
    run = lambda k: jax.jit(lambda i, s: R.rollout(body, i, s, R.RolloutConfig(solve_kernel=k))[1])(inputs, init)  # noqa: E731
    tree, chol = run("tree"), run("xla")
    assert float(jnp.max(jnp.abs(chol.q - chol.q[0]))) > 1e-4  # the body moves
    for name in ("q", "qd", "q_trans", "torque", "constraint_force_world"):
        a, b = np.asarray(getattr(tree, name)), np.asarray(getattr(chol, name))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * max(1.0, np.abs(b).max()), err_msg=name)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="M: expected the body's mass matrix"):
        tree_ldl.solve(jnp.eye(7), jnp.ones(7))
    with pytest.raises(ValueError, match="B: expected shape"):
        tree_ldl.solve(jnp.eye(C.NQ), jnp.ones((C.NQ + 1, 2)))
    with pytest.raises(ValueError, match="kernel 'tree' solves the body's mass matrix"):
        linalg.spd_solve(jnp.eye(7), jnp.ones(7), kernel="tree")
    with pytest.raises(ValueError, match="tree_sparse=True means the body's mass matrix"):
        linalg.spd_solve(jnp.eye(7), jnp.ones(7), tree_sparse=True)
