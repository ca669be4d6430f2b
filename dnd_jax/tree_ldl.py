r"""M⁻¹ B for the body's mass matrix by its block Cholesky factorisation over the kinematic tree.

M (75, 75, paper order) is sparse in a fixed way: group the dofs in **nodes** of three, node 0
the root's three slides (q[0:3]) and node j + 1 SMPL body j's three hinges (q[3 + 3j : 6 + 3j],
``constants.joint_slice``), node j + 1's parent the node of body j's parent, node 1's node 0.
Block (a, b) of M is non-zero only when a is b, an ancestor or a descendant of b: a dof moves
only the bodies below it (Eq. 1). Eliminating the nodes deepest first then creates no fill-in
(Featherstone, "Efficient factorization of the joint-space inertia matrix for branched
kinematic trees", IJRR 24(6), 2005; *Rigid Body Dynamics Algorithms* §6.5: the LTDL
factorisation; here its Cholesky form in 3 × 3 blocks):

    for each node k, deepest first:   l_k l_kᵀ = M_kk  (3 × 3 Cholesky),   G_ki = l_k⁻¹ M_ki  (i ∈ anc(k)),
                                      M_ij ← M_ij − G_kiᵀ G_kj    (i, j ∈ anc(k), j = i or j ∈ anc(i)),

which is the Cholesky factorisation of M with its nodes in that order (the factor's blocks:
l_k on the diagonal, G_kiᵀ in row i of column k), every block in M's own pattern. Then
M X = B is two sweeps over the tree:

    deepest first:   y_k = l_k⁻¹ b_k,   b_i ← b_i − G_kiᵀ y_k   (i ∈ anc(k)),
    root first:      x_k = l_k⁻ᵀ (y_k − Σ_{i ∈ anc(k)} G_ki x_i).

Every node of one depth is eliminated at once (their updates only meet in shared ancestors,
summed first): 9 depths below the root, so the factorisation and each sweep are ≈ 9 gathers and
scatter-adds of 3 × 3 blocks — 144 blocks (1 296 of M's 5 625 entries) read, ≈ 13.6 k
multiply-adds for the factor and ≈ 2.4 k per right-hand side, against ≈ 70 k and 5.6 k for
the dense Cholesky. The 3 × 3 factors and substitutions are written out (elementwise ops that
XLA fuses). Numerically it is a Cholesky factorisation (backward stable for any symmetric
order); in float32 its error is that of a textbook one (tests/test_tree_ldl.py: within
Higham's bound).

Why hand-written: MuJoCo factorises M this way (``mj_factorM``, sparse LᵀDL over the tree; MJX's
sparse path too), but scalar by scalar with a loop over the dofs, which is 75 dependent steps
on a GPU; cuSOLVER's batched dense Cholesky and cuBLAS's triangular solves ignore the
sparsity (on the H100 they were a third of a batched rollout step, benchmarks/NOTES.md).

One M and one B here; callers ``vmap``. ``tests/test_tree_ldl.py`` checks it against MuJoCo C's
``mj_solveM`` and its gradients against finite differences.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dnd_jax import constants as C

NODE = 3  # dofs per node
N_NODES = C.NQ // NODE  # 25: the root's slides, then the 24 bodies' hinges


def node_parents() -> np.ndarray:
    """Parent of each node (−1 for node 0, the root's slides), parents first.  → (25,)"""
    return np.asarray([-1, 0] + [p + 1 for p in C.PARENTS[1:]], dtype=np.int32)


@struct.dataclass
class Plan:
    """The static index tables of the factorisation and sweeps (numpy; ``plan``).

    ``pair``   dict (k, i) → block index of (k, i), i ∈ anc(k), ordered by k's depth, deepest first
    ``rows``, ``cols``  (n_blocks,)  node row and column of each block (rows deeper)
    ``levels``  tuple over depths, deepest first, of per-depth index tables (``plan``)
    ``d_order`` (25,) where node k's factor l_k is in the levels' order (root last)
    """

    pair: dict = struct.field(pytree_node=False)
    rows: np.ndarray = struct.field(pytree_node=False)
    cols: np.ndarray = struct.field(pytree_node=False)
    levels: tuple = struct.field(pytree_node=False)
    n_pairs: int = struct.field(pytree_node=False)
    d_order: np.ndarray = struct.field(pytree_node=False)


def _padded(groups: list[list[int]], fill: int) -> np.ndarray:
    """Lists of indices as one (len(groups), longest) array padded with ``fill``."""
    width = max(len(g) for g in groups)
    return np.asarray([g + [fill] * (width - len(g)) for g in groups], dtype=np.int32)


def _sum_plan(targets_of: list[int], fill: int) -> tuple[np.ndarray, np.ndarray]:
    """For contributions with target ``targets_of[c]``: the distinct targets (sorted) and, per
    target, its contributions' indices padded with ``fill`` (a zero row)."""
    targets = sorted(set(targets_of))
    groups = [[c for c, t in enumerate(targets_of) if t == u] for u in targets]
    return np.asarray(targets, dtype=np.int32), _padded(groups, fill)


@functools.lru_cache(maxsize=None)
def plan() -> Plan:
    """The tables for our tree (``node_parents``)."""
    parent = node_parents()
    anc = [[] for _ in range(N_NODES)]  # nearest first
    depth = np.zeros(N_NODES, dtype=np.int32)
    for k in range(1, N_NODES):
        anc[k] = [parent[k]] + anc[parent[k]]
        depth[k] = depth[parent[k]] + 1
    order = sorted(range(1, N_NODES), key=lambda k: (-depth[k], k))
    pair, rows, cols = {}, list(range(N_NODES)), list(range(N_NODES))
    for k in order:
        for i in anc[k]:
            pair[(k, i)] = len(rows)
            rows.append(k)
            cols.append(i)

    def block(i, j):  # i = j or j ∈ anc(i)
        return i if i == j else pair[(i, j)]

    levels = []
    for d in range(int(depth.max()), 0, -1):
        nodes = [k for k in order if depth[k] == d]
        pairs = [pair[(k, i)] - N_NODES for k in nodes for i in anc[k]]  # this depth's G blocks
        first = pairs[0]
        assert pairs == list(range(first, first + len(pairs)))  # contiguous: G is one concatenation
        owner = np.repeat(np.arange(len(nodes)), d)  # the node (of ``nodes``) of each pair
        # Schur updates M_ij −= G_kiᵀ G_kj over (k, i, j): the two pairs and the target block.
        tri_a, tri_b, tri_t = [], [], []
        for k in nodes:
            for a, i in enumerate(anc[k]):
                for j in anc[k][a:]:  # j = i or an ancestor of i
                    tri_a.append(pair[(k, i)] - N_NODES - first)
                    tri_b.append(pair[(k, j)] - N_NODES - first)
                    tri_t.append(block(i, j))
        upd_targets, upd_sum = _sum_plan(tri_t, len(tri_t))
        # Forward sweep b_i −= G_kiᵀ y_k: per pair, its ancestor i as the target.
        fwd_targets, fwd_sum = _sum_plan([i for k in nodes for i in anc[k]], len(pairs))
        levels.append(dict(
            nodes=np.asarray(nodes, dtype=np.int32), first=first, n=len(pairs), owner=owner,
            anc=np.asarray([anc[k] for k in nodes], dtype=np.int32),  # (|nodes|, d)
            tri_a=np.asarray(tri_a, dtype=np.int32), tri_b=np.asarray(tri_b, dtype=np.int32),
            upd_targets=upd_targets, upd_sum=upd_sum, fwd_targets=fwd_targets, fwd_sum=fwd_sum))
    return Plan(pair=pair, rows=np.asarray(rows, np.int32),
                cols=np.asarray(cols, np.int32), levels=tuple(levels), n_pairs=len(pair),
                d_order=np.argsort(np.concatenate([lv["nodes"] for lv in levels] + [[0]])).astype(np.int32))


def _chol3(D):
    """Lower Cholesky factors of symmetric positive definite 3 × 3 blocks, closed form (D's
    lower triangle is read).  (..., 3, 3) → (..., 3, 3)"""
    l00 = jnp.sqrt(D[..., 0, 0])
    l10, l20 = D[..., 1, 0] / l00, D[..., 2, 0] / l00
    l11 = jnp.sqrt(D[..., 1, 1] - l10 * l10)
    l21 = (D[..., 2, 1] - l20 * l10) / l11
    l22 = jnp.sqrt(D[..., 2, 2] - l20 * l20 - l21 * l21)
    z = jnp.zeros_like(l00)
    return jnp.stack([jnp.stack([l00, z, z], -1), jnp.stack([l10, l11, z], -1),
                      jnp.stack([l20, l21, l22], -1)], -2)


def _lower_solve3(l, R):
    """l⁻¹ R for lower 3 × 3 blocks l (..., 3, 3) and R (..., 3, k), by forward substitution."""
    y0 = R[..., 0, :] / l[..., 0, 0, None]
    y1 = (R[..., 1, :] - l[..., 1, 0, None] * y0) / l[..., 1, 1, None]
    y2 = (R[..., 2, :] - l[..., 2, 0, None] * y0 - l[..., 2, 1, None] * y1) / l[..., 2, 2, None]
    return jnp.stack([y0, y1, y2], -2)


def _lower_t_solve3(l, R):
    """l⁻ᵀ R for lower 3 × 3 blocks l (..., 3, 3) and R (..., 3, k), by back substitution."""
    x2 = R[..., 2, :] / l[..., 2, 2, None]
    x1 = (R[..., 1, :] - l[..., 2, 1, None] * x2) / l[..., 1, 1, None]
    x0 = (R[..., 0, :] - l[..., 1, 0, None] * x1 - l[..., 2, 0, None] * x2) / l[..., 0, 0, None]
    return jnp.stack([x0, x1, x2], -2)


def blocks(M) -> jax.Array:
    """M's non-zero 3 × 3 blocks in ``plan``'s order: the 25 diagonal ones, then (k, i) for
    i ∈ anc(k).  (75, 75) → (n_blocks, 3, 3)"""
    p = plan()
    return M.reshape(N_NODES, NODE, N_NODES, NODE)[p.rows, :, p.cols, :]


@struct.dataclass
class Factor:
    """M's block Cholesky factor in the deepest-first order (module docstring).  ``l`` (25, 3, 3)
    the lower Cholesky factors of the eliminated diagonal blocks (l_k l_kᵀ = D_k); ``G``
    (n_pairs, 3, 3) G_ki = l_k⁻¹ M_ki, in ``plan``'s pair order (block index − 25)."""

    l: jax.Array
    G: jax.Array


def factor(M) -> Factor:
    """The block factor of the body's mass matrix M (75, 75) (module docstring; its lower block
    triangle is read)."""
    p = plan()
    blk = blocks(jnp.asarray(M))  # (25 + n_pairs, 3, 3); the Schur updates land here
    ls, Gs = [], []
    for lv in p.levels:
        lk = _chol3(blk[lv["nodes"]])  # (|nodes|, 3, 3): these diagonal blocks are final
        Mk = blk[N_NODES + lv["first"]:N_NODES + lv["first"] + lv["n"]]  # (n, 3, 3) M_ki, final
        Gk = _lower_solve3(lk[lv["owner"]], Mk)  # G_ki = l_k⁻¹ M_ki
        U = jnp.swapaxes(Gk[lv["tri_a"]], -1, -2) @ Gk[lv["tri_b"]]  # G_kiᵀ G_kj = M_kiᵀ M_kk⁻¹ M_kj (M_kk after its updates)
        U = jnp.concatenate([U, jnp.zeros((1, NODE, NODE), U.dtype)])
        blk = blk.at[lv["upd_targets"]].add(-jnp.sum(U[lv["upd_sum"]], axis=1),
                                           indices_are_sorted=True, unique_indices=True)
        ls.append(lk)
        Gs.append(Gk)
    ls.append(_chol3(blk[0:1]))  # the root's slides, last
    return Factor(l=jnp.concatenate(ls, axis=0)[p.d_order], G=jnp.concatenate(Gs, axis=0))


def solve_factored(F: Factor, B) -> jax.Array:
    """X = M⁻¹ B from M's ``factor``.  B (75,) or (75, k) → B's shape"""
    p = plan()
    B = jnp.asarray(B)
    B2 = B[:, None] if B.ndim == 1 else B
    Y = B2.reshape(N_NODES, NODE, -1)  # (25, 3, k)
    for lv in p.levels:  # the factor's forward sweep, deepest first
        nodes = lv["nodes"]
        Yk = _lower_solve3(F.l[nodes], Y[nodes])  # y_k = l_k⁻¹ (b_k − its descendants' terms)
        Y = Y.at[nodes].set(Yk, indices_are_sorted=False, unique_indices=True)
        Gk = F.G[lv["first"]:lv["first"] + lv["n"]]
        c = jnp.swapaxes(Gk, -1, -2) @ Yk[lv["owner"]]  # G_kiᵀ y_k, (n, 3, k)
        c = jnp.concatenate([c, jnp.zeros((1,) + c.shape[1:], c.dtype)])
        Y = Y.at[lv["fwd_targets"]].add(-jnp.sum(c[lv["fwd_sum"]], axis=1),
                                        indices_are_sorted=True, unique_indices=True)
    X = Y.at[0].set(_lower_solve3(F.l[0], Y[0]))  # the root's y_0, then the backward sweep
    X = X.at[0].set(_lower_t_solve3(F.l[0], X[0]))
    for lv in reversed(p.levels):  # root first: x_k = l_k⁻ᵀ (y_k − Σ_{i ∈ anc(k)} G_ki x_i)
        nodes, anc = lv["nodes"], lv["anc"]
        Gk = F.G[lv["first"]:lv["first"] + lv["n"]].reshape(anc.shape + (NODE, NODE))
        r = X[nodes] - jnp.einsum("ndab,ndbk->nak", Gk, X[anc])
        X = X.at[nodes].set(_lower_t_solve3(F.l[nodes], r), unique_indices=True)
    X = X.reshape(C.NQ, -1)
    return X[:, 0] if B.ndim == 1 else X


def solve(M, B) -> jax.Array:
    """M⁻¹ B for the body's mass matrix M (75, 75) (paper order; positive definite with the
    tree's sparsity, module docstring), B (75,) or (75, k).  → B's shape"""
    if jnp.shape(M) != (C.NQ, C.NQ):
        raise ValueError(f"M: expected the body's mass matrix, shape {(C.NQ, C.NQ)}, got {jnp.shape(M)}")
    if jnp.ndim(B) not in (1, 2) or jnp.shape(B)[0] != C.NQ:
        raise ValueError(f"B: expected shape ({C.NQ},) or ({C.NQ}, k), got {jnp.shape(B)}")
    return solve_factored(factor(M), B)
