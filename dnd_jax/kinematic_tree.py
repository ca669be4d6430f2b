"""Forward kinematics and Jacobians of our fixed 24-body tree, in few fused array operations.

The position-level quantities of MuJoCo's ``mj_kinematics``/``mj_comPos``/``mj_jac`` (and MJX's
passes of those names) for the one tree our MJCF has: a root with three world slides (x, y, z)
and three hinges, 23 bodies with three hinges each, every hinge anchored at its body's origin,
hinges in the order z, y, x so that a body's rotation is ``Rz(γ) Ry(β) Rx(α)`` (DESIGN §3).
The model's numbers (offsets, masses, inertias, inertial frames, sites) are read from the body's
``mjx.Model``; only the tree's structure is fixed, and ``structure`` checks it against the
MuJoCo C model of the template. ``dnd_jax.dynamics`` builds M and C(q, q̇) from these.

Why hand-written (MuJoCo and MJX do all of this): MJX's generic passes lower to ≈ 13 000
StableHLO ops per state (``mjx.kinematics`` alone ≈ 9 900: every joint type, quaternions, scans
over the tree's levels, every field of Data), and at batch 1 each dependent small kernel costs
a launch on the GPU and a dispatch on the CPU (benchmarks/NOTES.md). Here a state is a few
hundred ops:

* **Forward kinematics** (``frames``): every body's local transform at once, then the chain
  product by pointer jumping: ``W_j = W_{a(j)} ∘ A_j`` with ``a(j)`` the ancestor that ``A_j``
  starts below; each round composes ``A_j ← A_{a(j)} ∘ A_j`` and doubles the jump, so
  ⌈log₂ depth⌉ = 4 rounds of one gather and one batched 3×3 product replace the walk over
  the levels.
* **Jacobians** (``point_jacobians``), MuJoCo's ``mj_jac`` for every point at once: a hinge k
  with world axis ``a_k`` anchored at ``x_k`` moves a point p of a body it carries by
  ``a_k × (p − x_k)`` (linear) and ``a_k`` (angular); a slide by its axis. The world axes of a
  body's hinges are ``R_p e_z``, ``R_p Rz(γ) e_y`` and ``R_p Rz(γ) Ry(β) e_x = R e_x``
  (R_p the parent's orientation, R the body's).
* **Sums over the tree** (``subtree_sum``, ``ancestor_sum``, for ``dnd_jax.dynamics``' composite
  inertias, velocities and generalized forces): products with the tree's static 0/1 masks, or
  written out as additions (``SUMS``, an opt-in).

Checked against MuJoCo C (1e-10, float64) and MJX (``dynamics.quantities_mjx``) in
tests/test_dynamics.py. One body and one state in the paper's q layout; callers ``vmap``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dnd_jax import constants as C
from dnd_jax.body import Body, _template
from dnd_jax.rotations import cross3, euler_to_matrix, matmul3, matvec3, quat_to_matrix

N = C.N_JOINTS  # 24 bodies, SMPL order
SLIDE, HINGE = 2, 3  # mjtJoint
_AXIS_ROWS = (2, 1, 0)  # a body's hinges in MJCF order are z, y, x: paper's (α, β, γ) = rows x, y, z


@struct.dataclass
class Tree:
    """Static structure of the tree (numpy; ``structure``).

    ``parent``      (24,)  parent of each SMPL body (−1 for the root), parents first
    ``jump``        rounds × (25,) the ancestor each round composes with (24 = the world)
    ``dof_body``    (75,)  SMPL body a paper dof belongs to (root for the slides)
    ``is_hinge``    (75,)  bool
    ``carries``     (24, 75) bool: dof k moves body b (k's body is b or an ancestor of b)
    ``site_body``   (4,)   SMPL body of each contact site
    """

    parent: np.ndarray = struct.field(pytree_node=False)
    jump: tuple = struct.field(pytree_node=False)
    dof_body: np.ndarray = struct.field(pytree_node=False)
    is_hinge: np.ndarray = struct.field(pytree_node=False)
    carries: np.ndarray = struct.field(pytree_node=False)
    site_body: np.ndarray = struct.field(pytree_node=False)


@functools.lru_cache(maxsize=None)
def structure() -> Tree:
    """The tree of the template MJCF, checked to be the one this module assumes (else a
    ``RuntimeError`` naming what differs)."""
    mj, _, body_id, site_id = _template(jnp.dtype(jnp.result_type(float)).name)  # only the C model and ids are read
    bid = np.asarray(body_id)
    smpl_of = {int(b): j for j, b in enumerate(bid)}
    parent = np.array([smpl_of.get(int(mj.body_parentid[b]), -1) for b in bid])
    if not np.array_equal(parent, np.asarray(C.PARENTS)) or np.any(parent[1:] >= np.arange(1, N)):
        raise RuntimeError("MJCF tree: expected SMPL's parents, parents first")
    if not (np.allclose(mj.body_quat[bid], [1, 0, 0, 0]) and np.allclose(mj.site_quat, [1, 0, 0, 0])):
        raise RuntimeError("MJCF tree: expected identity body_quat and site_quat")
    if not np.allclose(mj.jnt_pos, 0.0):
        raise RuntimeError("MJCF tree: expected every joint anchored at its body's origin")
    eye = np.eye(3)
    for j, b in enumerate(bid):
        adr, num = int(mj.body_jntadr[b]), int(mj.body_jntnum[b])
        want = ([SLIDE] * 3 if j == 0 else []) + [HINGE] * 3
        axes = ([eye[0], eye[1], eye[2]] if j == 0 else []) + [eye[2], eye[1], eye[0]]
        if list(mj.jnt_type[adr:adr + num]) != want or not np.allclose(mj.jnt_axis[adr:adr + num], axes):
            raise RuntimeError(f"MJCF tree: body {C.JOINT_NAMES[j]}: expected joints {want} on axes {axes}")
    dof_body = np.concatenate([[0, 0, 0], np.repeat(np.arange(N), 3)])
    is_hinge = np.arange(C.NQ) >= 3
    ancestor = ancestors(parent)
    site_body = np.array([smpl_of[int(mj.site_bodyid[s])] for s in site_id])
    i32 = lambda a: np.asarray(a, np.int32)  # noqa: E731  static gather indices (int32: also without x64)
    return Tree(parent=i32(parent), jump=tuple(i32(r) for r in _jumps(parent)), dof_body=i32(dof_body),
                is_hinge=is_hinge, carries=ancestor[:, dof_body], site_body=i32(site_body))


def ancestors(parent) -> np.ndarray:
    """``anc[b, a]``: a is b or an ancestor of b, for a tree listed parents first (``parent[0]``,
    the root's, is not read: −1 here, 0 for MuJoCo's world).  (n,) → (n, n) bool"""
    parent = np.asarray(parent)
    anc = np.eye(parent.size, dtype=bool)
    for b in range(1, parent.size):
        anc[b] |= anc[parent[b]]
    return anc


def _jumps(parent) -> tuple:
    """Ancestor indices for each pointer-jumping round: round 0 starts at the parent, each round
    doubles the jump, until every body has reached the world (index 24)."""
    up = np.append(np.where(parent < 0, N, parent), N)
    rounds = []
    while np.any(up[:N] != N):
        rounds.append(up)
        up = up[up]
    return tuple(rounds)


@struct.dataclass
class Frames:
    """Position-level quantities of one state, SMPL body order, q's frame."""

    pos: jax.Array       # (24, 3) body origins = joints
    rot: jax.Array       # (24, 3, 3) body orientations
    axes: jax.Array      # (75, 3) world axis of each paper dof
    anchors: jax.Array   # (75, 3) world anchor of each paper dof (its body's origin)


def frames(body: Body, q) -> Frames:
    """Forward kinematics (module docstring).  q: (75,) paper layout."""
    tree = structure()
    m = body.model
    dt = m.body_mass.dtype
    q = jnp.asarray(q, dt)
    bid = np.asarray(body.body_id, np.int32)
    euler = q[3:].reshape(N, 3)                       # (α, β, γ) per body
    rot_local = euler_to_matrix(euler)                # (24, 3, 3)
    off = m.body_pos[bid].astype(dt).at[0].add(q[:3])  # the root's slides translate it in the world
    # A_j (24 + the world's identity), composed by pointer jumping: W_j = W_{up(j)} ∘ A_j.
    R = jnp.concatenate([rot_local, jnp.eye(3, dtype=dt)[None]])
    t = jnp.concatenate([off, jnp.zeros((1, 3), dt)])
    for up in tree.jump:
        Ru, tu = R[up], t[up]
        R, t = matmul3(Ru, R), tu + matvec3(Ru, t)
    rot, pos = R[:N], t[:N]
    r_parent = jnp.concatenate([jnp.eye(3, dtype=dt)[None], rot[tree.parent[1:]]])  # (24, 3, 3)
    gamma = euler[:, 2]
    rz_ey = jnp.stack([-jnp.sin(gamma), jnp.cos(gamma), jnp.zeros_like(gamma)], -1)  # Rz(γ) e_y
    # Paper dof order per body (α, β, γ): axes R e_x, R_p Rz(γ) e_y, R_p e_z.
    hinge_axes = jnp.stack([rot[:, :, 0], matvec3(r_parent, rz_ey), r_parent[:, :, 2]],
                           axis=1)  # (24, 3, 3)
    axes = jnp.concatenate([jnp.eye(3, dtype=dt), hinge_axes.reshape(-1, 3)])
    anchors = pos[tree.dof_body]
    return Frames(pos=pos, rot=rot, axes=axes, anchors=anchors)


def point_jacobians(fr: Frames, points, bodies):
    """Linear and angular Jacobians of world points on SMPL bodies (MuJoCo's ``mj_jac``).

    points (n, 3); bodies (n,) static SMPL indices.  → 2 × (n, 3, 75), paper columns."""
    tree = structure()
    carry = jnp.asarray(tree.carries[np.asarray(bodies)], points.dtype)[:, :, None]  # (n, 75, 1)
    hinge = tree.is_hinge[None, :, None]
    moment = cross3(fr.axes[None], points[:, None, :] - fr.anchors[None])              # (n, 75, 3)
    jacp = carry * jnp.where(hinge, moment, fr.axes[None])
    jacr = carry * jnp.where(hinge, fr.axes[None], 0.0)
    return jacp.transpose(0, 2, 1), jacr.transpose(0, 2, 1)


@struct.dataclass
class Positions:
    """Every position-level quantity at q, SMPL body order (module docstring).

    ``frames`` (``Frames``); ``com`` (24, 3) body COMs; ``site_pos`` (4, 3) contact sites;
    ``jac_com``, ``jacr_com`` (24, 3, 75) linear and angular COM Jacobians; ``jac_site``
    (4, 3, 75); ``inertia`` (24, 3, 3) each body's inertia about its COM in q's frame
    (``R I Rᵀ``, R the inertial frame, supplement Eq. 15)."""

    frames: Frames
    com: jax.Array
    site_pos: jax.Array
    jac_com: jax.Array
    jacr_com: jax.Array
    jac_site: jax.Array
    inertia: jax.Array


def positions(body: Body, q) -> Positions:
    """Frames, COMs, world inertias, sites and all 28 Jacobians at q (75,)."""
    tree = structure()
    m = body.model
    dt = m.body_mass.dtype
    bid = np.asarray(body.body_id, np.int32)
    sid = np.asarray(body.site_id, np.int32)
    fr = frames(body, q)
    com = fr.pos + matvec3(fr.rot, m.body_ipos[bid].astype(dt))
    site = fr.pos[tree.site_body] + matvec3(fr.rot[tree.site_body], m.site_pos[sid].astype(dt))
    owners = np.concatenate([np.arange(N, dtype=np.int32), tree.site_body])  # 24 COMs, then 4 sites
    jacp, jacr = point_jacobians(fr, jnp.concatenate([com, site]), owners)
    r_inertial = matmul3(fr.rot, quat_to_matrix(m.body_iquat[bid].astype(dt)))
    inertia = matmul3(r_inertial * m.body_inertia[bid].astype(dt)[:, None, :], jnp.swapaxes(r_inertial, -1, -2))
    return Positions(frames=fr, com=com, site_pos=site, jac_com=jacp[:N], jacr_com=jacr[:N],
                     jac_site=jacp[N:], inertia=inertia)


# How the step's short fixed sums are formed: the tree's (``subtree_sum``, ``ancestor_sum``) and,
# in ``dnd_jax.dynamics``, those over a body's three dofs (``_per_body``) and over a 6-vector
# (``Y = I^c s``, the generalized force's last contraction). "products": as products with
# static 0/1 masks, reductions and einsums (XLA's dots); "written": written out as broadcast
# multiply-adds and additions, which XLA fuses with their neighbours, where on a GPU each
# product or reduction is a kernel of its own that also ends the fusions on either side of it.
# "written" is an opt-in, the benchmark's window opt-in ``sums_written``, until a GPU run
# decides: on the 2-core CPU it made the rollout ×1.03–1.13 slower (batch 1 with and without
# the QP, 64 windows; benchmarks/NOTES.md).
SUMS = "products"
SUMS_CHOICES = ("products", "written")


def sums_written() -> bool:
    """Whether ``SUMS`` is "written" (checked: an unknown value is an error, not "products")."""
    if SUMS not in SUMS_CHOICES:
        raise ValueError(f"kinematic_tree.SUMS: expected one of {SUMS_CHOICES}, got {SUMS!r}")
    return SUMS == "written"


def _masked_rows(x, mask):
    """``out[b] = Σ_d mask[b, d] x[d]`` for a static 0/1 ``mask`` (24, 24), written out as
    Σ_d (column d of the mask) ⊙ x[d]: broadcast multiply-adds of whole arrays, no matrix
    product, reduction or concatenation."""
    out = None
    for d in range(N):
        col = mask[:, d]
        if not col.any():
            continue
        term = jnp.asarray(col.reshape((N,) + (1,) * (jnp.ndim(x) - 1)), x.dtype) * x[d][None]
        out = term if out is None else out + term
    return out


@functools.lru_cache(maxsize=None)
def tree_masks():
    """The static 0/1 (24, 24) masks of the tree sums: ``"subtree"`` [b, d] d ∈ subtree(b),
    ``"ancestor"`` [b, a] a is b or an ancestor of b, ``"strict"`` the ancestors without b."""
    anc = ancestors(structure().parent)
    return {"subtree": anc.T, "ancestor": anc, "strict": anc & ~np.eye(N, dtype=bool)}


def _mask_product(x, which: str):
    mask = jnp.asarray(tree_masks()[which], x.dtype)
    return jnp.tensordot(mask, x, axes=1, precision=jax.lax.Precision.HIGHEST)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _written_tree_sum(x, which: str):
    """``_masked_rows`` with the product as its derivative: the transpose of the broadcasts
    would be one reduction per row in reverse mode (on the 2-core CPU the training step then
    compiled in 63.5 against 49.9 s and ran 695 against 368 ms, benchmarks/NOTES.md), where the
    product's transpose is one product."""
    return _masked_rows(x, tree_masks()[which])


@_written_tree_sum.defjvp
def _written_tree_sum_jvp(which, primals, tangents):
    (x,), (dx,) = primals, tangents
    return _written_tree_sum(x, which), _mask_product(dx, which)


def _tree_sum(x, which: str):
    _check_bodies("x", x)
    return _written_tree_sum(x, which) if sums_written() else _mask_product(x, which)


def subtree_sum(x):
    """``out[b] = Σ_{d ∈ subtree(b)} x[d]`` (b itself and its descendants; the composite
    inertias, the bias's and every generalized force's per-body sums): the product with the
    static descendant mask, or written out (``SUMS``).  x (24, ...) → (24, ...)"""
    return _tree_sum(x, "subtree")


def ancestor_sum(x, strict: bool = False):
    """``out[b] = Σ_a x[a]`` over b's ancestors and b itself (``strict``: the ancestors only, 0
    for the root; the bodies' velocities, ``mass_matvec``), as ``subtree_sum`` forms it.
    x (24, ...) → (24, ...)"""
    return _tree_sum(x, "strict" if strict else "ancestor")


def _check_bodies(name, x):
    if jnp.ndim(x) < 1 or jnp.shape(x)[0] != N:
        raise ValueError(f"{name}: expected one row per body, shape ({N}, ...), got {jnp.shape(x)}")
